//! `dsmc controller --canopen FILE`: the CANopen master's I/O shell around
//! [`MasterCore`]: bring-up over SDO, the SYNC thread, the control loop on
//! the drive's TPDOs, heartbeat supervision and the shutdown sequence.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use super::report::{log_status, tau_clocks, write_step};
use super::{MasterArgs, from_wire, load, send};
use crate::can::{RxEvent, now_realtime_ns};
use crate::canopen::cia402::{Goal, State};
use crate::canopen::config::CanopenFile;
use crate::canopen::master::{MasterCore, configuration_writes, law_from_config};
use crate::canopen::nmt::{
    HeartbeatConsumer, HeartbeatEvent, NmtCommand, NmtState, nmt_frame, parse_heartbeat,
};
use crate::canopen::sdo::{
    SdoError, Upload, UploadStep, check_download_response, download_request,
};
use crate::canopen::{
    CoFrame, Emcy, SyncCounter, cob, emcy_code, error_register_names, parse_emcy, sync_frame,
};
use crate::daemon::bus::{Bus, BusRole, open_bus};
use crate::daemon::common::{RateLimit, StopFlag};
use crate::daemon::error::{DaemonError, socket_error};
use crate::rt::PeriodicTimer;

/// What the master saw (returned by [`run_master_with`]).
#[derive(Clone, Debug, Default)]
pub struct MasterSummary {
    pub stats: crate::canopen::master::MasterStats,
    /// Identity 0x1018:1..4 of the drive.
    pub identity: [u32; 4],
    pub device_name: String,
    /// Decoded drive states in the order seen.
    pub states: Vec<Option<State>>,
    pub emcy: Vec<u16>,
    /// The drive's error is active: the last EMCY had a non-zero code (cleared by EMCY 0x0000).
    pub emcy_active: Option<u16>,
    pub heartbeat_timeouts: u64,
    /// SYNC periods the SYNC thread could not keep (timer overruns).
    pub sync_missed: u64,
    /// Last state the master saw (SI units).
    pub final_x: Vec<f64>,
    pub final_state: Option<State>,
    pub enabled: bool,
    /// The multirate master's counters (None: state feedback).
    pub outputs: Option<crate::canopen::multirate::OutputStats>,
}

/// Run the master until `stop` (or `--canopen-duration`); at the end the
/// drive is walked back to Switch on disabled, SYNC stops and the node is
/// sent to pre-operational (or stopped with `--canopen-nmt-stop`).
pub fn run_master(args: &MasterArgs, stop: StopFlag) -> anyhow::Result<()> {
    let s = run_master_with(args, stop)?;
    tracing::info!(
        "master: {} SYNC periods: {} stepped (every TPDO in), {} incomplete (a TPDO missing by the next \
            SYNC: no step), {} in fail-safe; tau_sc min/mean/max = {:.3}/{:.3}/{:.3} ms ({}), {} faults, {} \
                fault resets, {} EMCY, {} heartbeat timeouts, final x = {:?}",
        s.stats.syncs,
        s.stats.steps,
        s.stats.incomplete,
        s.stats.failsafe_periods,
        s.stats.tau_min * 1e3,
        s.stats.tau_mean() * 1e3,
        s.stats.tau_max * 1e3,
        tau_clocks(&s.stats),
        s.stats.faults,
        s.stats.fault_resets,
        s.emcy.len(),
        s.heartbeat_timeouts,
        s.final_x
    );
    if let Some(o) = &s.outputs {
        super::multirate::log_summary(o, s.sync_missed);
    }
    Ok(())
}

/// The master on a bus: its core, the drive's heartbeat, the trace and
/// what it reports.
struct Master<'a, B: Bus> {
    bus: &'a B,
    core: MasterCore,
    trace: Option<std::io::BufWriter<std::fs::File>>,
    /// When the drive should be in Operation enabled, and whether the warning
    /// that it is not was given.
    enable_deadline: Instant,
    enable_warned: bool,
    cfg: CanopenFile,
    node: u8,
    hb: Option<HeartbeatConsumer>,
    summary: MasterSummary,
    every: RateLimit,
    last_emcy: Option<Emcy>,
    /// EMCY and NMT-state warnings (frames from the bus: a flood of them must
    /// not flood the log), at most one a second.
    bus_warn: RateLimit,
}

impl<B: Bus> Master<'_, B> {
    fn sdo_timeout(&self) -> Duration {
        Duration::from_millis(u64::from(self.cfg.canopen.sdo_timeout_ms))
    }

    /// Background frames seen while waiting for something else.
    fn background(&mut self, f: &CoFrame, t: i64) {
        if f.cob_id == cob::heartbeat(self.node) {
            if let (Ok(st), Some(hb)) = (parse_heartbeat(f.data()), self.hb.as_mut())
                && let Some(e) = hb.on_heartbeat(st, t)
            {
                tracing::info!("drive {}: heartbeat {e:?}", self.node);
            }
        } else if f.cob_id == cob::emcy(self.node)
            && let Some(e) = parse_emcy(f.data())
        {
            self.summary.emcy.push(e.code);
            self.last_emcy = Some(e);
            if e.code == emcy_code::NO_ERROR {
                self.summary.emcy_active = None;
                tracing::info!("drive {}: EMCY 0x0000: error reset", self.node);
            } else {
                // a warning keeps the loop running; a fault shows in the statusword
                // and is handled there (fault reset, give up after max_fault_resets)
                self.summary.emcy_active = Some(e.code);
                if let Some(n) = self.bus_warn.ready(Instant::now()) {
                    tracing::warn!(
                        "drive {}: EMCY 0x{:04X} ({}), error register 0x{:02X} ({}); {n} similar \
                         warnings suppressed",
                        self.node,
                        e.code,
                        emcy_code::describe(e.code),
                        e.register,
                        error_register_names(e.register)
                    );
                }
            }
        }
    }

    /// One SDO request/response exchange.
    fn exchange(
        &mut self,
        req: [u8; 8],
        op: &'static str,
        index: u16,
        sub: u8,
    ) -> Result<[u8; 8], SdoError> {
        send(self.bus, &CoFrame::new(cob::sdo_rx(self.node), &req)).map_err(|e| {
            SdoError::Protocol {
                op,
                index,
                sub,
                what: e.to_string(),
            }
        })?;
        let deadline = Instant::now() + self.sdo_timeout();
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(SdoError::Timeout {
                    op,
                    index,
                    sub,
                    timeout_ms: self.sdo_timeout().as_millis() as u64,
                });
            }
            match self.bus.recv(Some(left)) {
                Ok(Some(RxEvent::Frame(r))) => {
                    let Some(f) = from_wire(&r.frame) else {
                        continue;
                    };
                    if f.cob_id == cob::sdo_tx(self.node) && f.len == 8 {
                        return Ok(f.data);
                    }
                    self.background(&f, r.t_rx_ns);
                }
                Ok(_) => {}
                Err(e) => {
                    return Err(SdoError::Protocol {
                        op,
                        index,
                        sub,
                        what: e.to_string(),
                    });
                }
            }
        }
    }

    fn sdo_write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), SdoError> {
        let req = download_request(index, sub, data)?;
        let resp = self.exchange(req, "download", index, sub)?;
        check_download_response(index, sub, &resp)
    }

    fn sdo_read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, SdoError> {
        let (mut up, mut req) = Upload::start(index, sub);
        loop {
            let resp = self.exchange(req, "upload", index, sub)?;
            match up.on_response(&resp)? {
                UploadStep::Done(v) => return Ok(v),
                UploadStep::Send(r) => req = r,
            }
        }
    }

    fn sdo_read_u32(&mut self, index: u16, sub: u8) -> Result<u32, SdoError> {
        let v = self.sdo_read(index, sub)?;
        let mut b = [0u8; 4];
        b[..v.len().min(4)].copy_from_slice(&v[..v.len().min(4)]);
        Ok(u32::from_le_bytes(b))
    }

    /// Find the drive (device type), log its identity, configure it, start it.
    fn bring_up(&mut self, stop: &StopFlag) -> anyhow::Result<()> {
        let node = self.node;
        let tries = 5;
        let mut device_type = None;
        for i in 0..tries {
            if stop.is_stopped() {
                bail!("stopped before the drive answered");
            }
            match self.sdo_read_u32(0x1000, 0) {
                Ok(v) => {
                    device_type = Some(v);
                    break;
                }
                Err(e) if i + 1 < tries => tracing::info!("drive {node}: {e}; retrying"),
                Err(e) => bail!(
                    "drive {node} does not answer SDO on {} (node id, bit rate, wiring?): {e}",
                    self.bus.ifname()
                ),
            }
        }
        let dt = device_type.unwrap_or(0);
        if dt & 0xFFFF != 402 {
            tracing::warn!(
                "drive {node}: device type 0x{dt:08X} is not a CiA 402 drive (profile {})",
                dt & 0xFFFF
            );
        }
        for s in 1..=4u8 {
            self.summary.identity[usize::from(s) - 1] = self.sdo_read_u32(0x1018, s).unwrap_or(0);
        }
        self.summary.device_name = match self.sdo_read(0x1008, 0) {
            Ok(v) => String::from_utf8_lossy(&v)
                .trim_end_matches('\0')
                .to_string(),
            Err(e) => format!("(unreadable: {e})"),
        };
        let id = self.summary.identity;
        tracing::info!(
            "drive {node}: \"{}\", device type 0x{dt:08X}, vendor 0x{:08X}, product 0x{:08X}, revision \
                0x{:08X}, serial {}",
            self.summary.device_name,
            id[0],
            id[1],
            id[2],
            id[3]
        );
        send(self.bus, &nmt_frame(NmtCommand::EnterPreOperational, node))?;
        if self.cfg.canopen.configure {
            for w in
                configuration_writes(&self.cfg).map_err(|e| DaemonError::Config(e.to_string()))?
            {
                self.sdo_write(w.index, w.sub, &w.data)
                    .with_context(|| format!("configuring drive {node}: {}", w.what))?;
                tracing::debug!("drive {node}: {}", w.what);
            }
            let shown = self
                .sdo_read(0x6061, 0)
                .ok()
                .and_then(|v| v.first().copied())
                .map(|b| b as i8);
            let want = self.cfg.canopen.mode.mode();
            if shown != Some(want as i8) {
                tracing::warn!(
                    "drive {node}: modes of operation display is {shown:?}, expected {}",
                    want as i8
                );
            }
            tracing::info!(
                "drive {node}: configured ({}, PDOs, heartbeat {} ms)",
                want.name(),
                self.cfg.canopen.heartbeat_ms
            );
        }
        send(self.bus, &nmt_frame(NmtCommand::Start, node))?;
        tracing::info!("drive {node}: NMT start");
        Ok(())
    }

    /// Serve SYNC, TPDOs and heartbeats until `stop` or `end`. `ticks`: the
    /// SYNC thread's tick index of each SYNC it sent, in order (one per echo).
    fn control(
        &mut self,
        stop: &StopFlag,
        end: Option<Instant>,
        ticks: &Receiver<u64>,
    ) -> anyhow::Result<()> {
        let node = self.node;
        loop {
            if stop.is_stopped() || end.is_some_and(|t| Instant::now() >= t) {
                return Ok(());
            }
            let now = now_realtime_ns();
            // (only with the socket drained: a queued heartbeat is not a lost one)
            let drained = || {
                !self
                    .bus
                    .wait_readable(Some(Duration::ZERO))
                    .unwrap_or(false)
            };
            if self.hb.as_ref().is_some_and(|hb| now > hb.deadline())
                && drained()
                && let Some(hb) = self.hb.as_mut()
                && let Some(HeartbeatEvent::Timeout {
                    last_state,
                    silent_ns,
                }) = hb.check(now)
            {
                self.summary.heartbeat_timeouts += 1;
                self.core.failsafe.heartbeat_lost = true;
                tracing::error!(
                    "drive {node}: no heartbeat for {:.0} ms (last state {last_state:?}): fail-safe (zero \
                        command, disable voltage)",
                    silent_ns as f64 * 1e-6
                );
            }
            if !self.enable_warned
                && self.core.goal() == Goal::Enabled
                && Instant::now() > self.enable_deadline
                && !self.summary.enabled
            {
                self.enable_warned = true;
                tracing::warn!(
                    "drive {node}: not in Operation enabled after {} ms (state {:?})",
                    self.cfg.canopen.enable_timeout_ms,
                    self.core.drive_state()
                );
            }
            let wait = self.hb.as_ref().map_or(Duration::from_millis(50), |hb| {
                Duration::from_nanos((hb.deadline() - now).clamp(1_000_000, 50_000_000) as u64)
            });
            let r = match self.bus.recv(Some(wait)) {
                Ok(Some(RxEvent::Frame(r))) => r,
                Ok(_) => continue,
                Err(e) => return Err(socket_error(e)),
            };
            let Some(f) = from_wire(&r.frame) else {
                self.core.stats.rejected += 1;
                continue;
            };
            let t = r.t_rx_ns;
            if f.cob_id == cob::SYNC {
                // (our SYNCs echo in the order they were sent; None: counted)
                let tick = ticks.try_recv().ok();
                for out in self.core.on_sync_tick(t, r.hw_ns, tick) {
                    send(self.bus, &out)?;
                }
            } else if let Some(i) = self.core.tpdo_index(f.cob_id) {
                let stepped = self.core.on_tpdo_stamped(i, f.data(), t, r.hw_ns);
                super::multirate::log_rejected(&mut self.core, node, &mut self.bus_warn);
                if let Some((step, frames, change)) = stepped {
                    for out in &frames {
                        send(self.bus, out)?;
                    }
                    if let Some(c) = change {
                        self.summary.states.push(c.to);
                        if c.to == Some(State::OperationEnabled) {
                            self.summary.enabled = true;
                        }
                        log_status(node, c.from, c.to, c.statusword);
                        if c.to == Some(State::Fault) {
                            let why = self.last_emcy.filter(|e| e.code != 0).map_or_else(
                                || "no EMCY received".to_string(),
                                |e| {
                                    format!("EMCY 0x{:04X} {}", e.code, emcy_code::describe(e.code))
                                },
                            );
                            if self.core.goal() == Goal::Enabled && self.core.resets_exhausted() {
                                bail!(
                                    "drive {node}: fault {} ({why}) after {} fault resets \
                                     (canopen.max_fault_resets): giving up",
                                    self.core.stats.faults,
                                    self.core.stats.faults - 1
                                );
                            }
                            tracing::warn!("drive {node}: fault ({why})");
                        }
                    }
                    self.summary.final_x.clone_from(&step.x);
                    if let Some(w) = self.trace.as_mut() {
                        write_step(w, &step)?;
                    }
                    if self.core.stats.steps > 1 && self.every.ready(Instant::now()).is_some() {
                        let st = self.core.stats;
                        tracing::info!(
                            "k = {}: x = {:?}, u = {:.3}, tau_sc mean {:.3} ms (max {:.3}), {} incomplete \
                                periods",
                            step.k,
                            step.x,
                            step.u,
                            st.tau_mean() * 1e3,
                            st.tau_max * 1e3,
                            st.incomplete
                        );
                    }
                }
            } else if f.cob_id == cob::heartbeat(node) {
                let Ok(st) = parse_heartbeat(f.data()) else {
                    self.core.stats.rejected += 1;
                    continue;
                };
                let ev = self.hb.as_mut().and_then(|hb| hb.on_heartbeat(st, t));
                match ev {
                    Some(HeartbeatEvent::Alive(s)) if self.core.failsafe.heartbeat_lost => {
                        self.core.failsafe.heartbeat_lost = false;
                        tracing::info!("drive {node}: heartbeat back ({s}); leaving fail-safe");
                        if s != NmtState::Operational {
                            send(self.bus, &nmt_frame(NmtCommand::Start, node))?;
                        }
                    }
                    Some(HeartbeatEvent::BootUp) => {
                        tracing::warn!(
                            "drive {node}: boot-up message (the drive restarted); reconfiguring"
                        );
                        self.core.failsafe.heartbeat_lost = true;
                        self.bring_up(stop)?;
                        self.core.failsafe.heartbeat_lost = false;
                    }
                    Some(HeartbeatEvent::StateChanged { from, to }) => {
                        if let Some(n) = self.bus_warn.ready(Instant::now()) {
                            tracing::warn!(
                                "drive {node}: NMT {from} -> {to}; {n} similar warnings suppressed"
                            );
                        }
                        if to != NmtState::Operational && self.core.goal() == Goal::Enabled {
                            send(self.bus, &nmt_frame(NmtCommand::Start, node))?;
                        }
                    }
                    _ => {}
                }
            } else {
                self.background(&f, t);
            }
        }
    }
}

/// [`run_master`], returning the summary (for tests and embedding).
pub fn run_master_with(args: &MasterArgs, stop: StopFlag) -> anyhow::Result<MasterSummary> {
    let cfg = load(
        &args.common.config,
        &args.common.loop_config,
        args.common.node_id,
    )?;
    let iface = args
        .common
        .iface
        .clone()
        .unwrap_or_else(|| cfg.canopen.iface.clone());
    let node = cfg.canopen.node_id;
    let h = cfg
        .loop_section()
        .map_err(|e| DaemonError::Config(e.to_string()))?
        .h;
    let core = master_core(&cfg)?;
    // our own SYNC comes back with its kernel timestamp: the delay reference
    let bus = open_bus(&iface, &master_role(&core, node))?;
    tracing::info!(
        "CANopen master: drive node {node} on {iface}, h = {} ms, {:?}{}",
        h * 1e3,
        cfg.canopen.mode,
        super::multirate::describe(&core)
    );
    run_master_on(&bus, cfg, core, args, stop)
}

/// The master's law and core for `cfg`; errors are config errors.
pub fn master_core(cfg: &CanopenFile) -> Result<MasterCore, DaemonError> {
    let law = law_from_config(cfg).map_err(DaemonError::config)?;
    MasterCore::new(cfg, law).map_err(DaemonError::config)
}

/// The master's socket: SYNC, the drive's EMCY, SDO responses, heartbeat and
/// TPDOs, and our own frames back (our SYNC's RX stamp is the delay reference).
pub fn master_role(core: &MasterCore, node: u8) -> BusRole {
    let mut ids: Vec<(u32, u32)> = vec![
        (u32::from(cob::SYNC), 0x7FF),
        (u32::from(cob::emcy(node)), 0x7FF),
        (u32::from(cob::sdo_tx(node)), 0x7FF),
        (u32::from(cob::heartbeat(node)), 0x7FF),
    ];
    ids.extend(core.tpdos().iter().map(|p| (u32::from(p.cob_id), 0x7FF)));
    BusRole::Canopen {
        recv_own: true,
        filters: Some(ids),
    }
}

/// [`run_master_with`] on a given socket (opened with [`master_role`]).
pub fn run_master_on<B: Bus>(
    bus: &B,
    cfg: CanopenFile,
    core: MasterCore,
    args: &MasterArgs,
    stop: StopFlag,
) -> anyhow::Result<MasterSummary> {
    let node = cfg.canopen.node_id;
    let hb_timeout = cfg.canopen.heartbeat_timeout_ms;
    let mut m = Master {
        bus,
        core,
        trace: None,
        enable_deadline: Instant::now(),
        enable_warned: false,
        node,
        hb: (hb_timeout > 0).then(|| HeartbeatConsumer::start(hb_timeout, now_realtime_ns())),
        cfg,
        summary: MasterSummary::default(),
        every: RateLimit::new(Duration::from_secs(5)),
        last_emcy: None,
        bus_warn: RateLimit::new(Duration::from_secs(1)),
    };
    m.bring_up(&stop)?;
    if let Some(hb) = m.hb.as_mut() {
        // give the drive a fresh timeout from now on
        *hb = HeartbeatConsumer::start(hb_timeout, now_realtime_ns());
    }
    m.trace = match &args.common.trace {
        Some(p) => {
            let f = std::fs::File::create(p)
                .with_context(|| format!("create trace {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            let n = m.cfg.canopen.scaling.state.len();
            let xs: Vec<String> = (0..n).map(|i| format!("x{i}")).collect();
            writeln!(
                w,
                "k,t_sync_ns,tau_sc,statusword,state,{},s,alpha,u,controlword,target,tau_clock",
                xs.join(",")
            )?;
            Some(w)
        }
        None => None,
    };
    let sync_stop = AtomicBool::new(false);
    let sync_missed = AtomicU64::new(0);
    // the tick index of each SYNC sent: the multirate period phase (k = tick div Λ)
    let (tick_tx, tick_rx) = std::sync::mpsc::channel::<u64>();
    let counter = m.cfg.canopen.sync_counter;
    // (SYNC every h, or h/Λ for the multirate law)
    let period = Duration::from_secs_f64(m.core.sync_period());
    let multirate = m.core.sync_period_lambda().is_some();
    let end = args
        .common
        .duration
        .map(|d| Instant::now() + Duration::from_secs_f64(d.max(0.0)));
    m.enable_deadline =
        Instant::now() + Duration::from_millis(u64::from(m.cfg.canopen.enable_timeout_ms));
    let result: anyhow::Result<()> = std::thread::scope(|s| {
        let sync = s.spawn(|| -> anyhow::Result<()> {
            let mut timer = PeriodicTimer::new(period)?;
            let mut c = (counter > 0).then(|| SyncCounter::new(counter));
            let mut warn = RateLimit::new(Duration::from_secs(1));
            while !sync_stop.load(Ordering::SeqCst) {
                let tick = timer.wait()?;
                sync_missed.fetch_add(tick.missed_periods, Ordering::Relaxed);
                if multirate && tick.missed_periods > 0 {
                    super::multirate::log_overrun(tick.missed_periods, &mut warn);
                }
                // (queued before the send: the echo cannot overtake it)
                let _ = tick_tx.send(tick.k);
                send(bus, &sync_frame(c.as_mut().map(SyncCounter::next_value)))?;
            }
            Ok(())
        });
        let run = m.control(&stop, end, &tick_rx);
        // shutdown: walk the drive back while SYNC still runs
        m.core.set_goal(Goal::Disabled);
        // (no "not enabled" warning while walking back)
        m.enable_warned = true;
        // (at least 10 control periods, so a stalled machine still gets its steps; at most 5 s)
        let walk_start = Instant::now();
        let steps0 = m.core.stats.steps;
        let safe = |st: Option<State>| {
            matches!(
                st,
                Some(State::SwitchOnDisabled | State::NotReadyToSwitchOn | State::Fault) | None
            )
        };
        let quiet = StopFlag::new();
        let walking = |core: &MasterCore| {
            let t = walk_start.elapsed();
            t < Duration::from_secs(5)
                && (t < Duration::from_secs(1).max(period * 10) || core.stats.steps < steps0 + 10)
        };
        while run.is_ok() && !safe(m.core.drive_state()) && walking(&m.core) {
            let t = Instant::now() + period * 2;
            let _ = m.control(&quiet, Some(t), &tick_rx);
        }
        if !safe(m.core.drive_state()) {
            tracing::warn!(
                "drive {}: still {:?} at shutdown; sending disable voltage",
                m.node,
                m.core.drive_state()
            );
        }
        for f in m
            .core
            .safe_frames(crate::canopen::cia402::cw::DISABLE_VOLTAGE)
        {
            let _ = send(bus, &f);
        }
        sync_stop.store(true, Ordering::SeqCst);
        let sync_result = sync
            .join()
            .map_err(|_| anyhow::anyhow!("SYNC thread panicked"))?;
        let cmd = if args.nmt_stop {
            NmtCommand::Stop
        } else {
            NmtCommand::EnterPreOperational
        };
        let _ = send(bus, &nmt_frame(cmd, m.node));
        tracing::info!("drive {}: NMT {cmd:?}", m.node);
        run.and(sync_result)
    });
    if let Some(mut w) = m.trace.take() {
        w.flush()?;
    }
    m.summary.stats = m.core.stats;
    m.summary.sync_missed = sync_missed.load(Ordering::Relaxed);
    m.summary.final_state = m.core.drive_state();
    m.summary.outputs = m.core.outputs().map(|o| o.stats);
    result?;
    Ok(m.summary)
}
