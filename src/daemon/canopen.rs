//! CANopen mode of the daemons: `dsmc plant --canopen FILE` runs the emulated
//! CiA 402 drive ([`run_drive`]), `dsmc controller --canopen FILE` the master
//! ([`run_master`]). The protocol logic is in [`crate::canopen`]; here are the
//! sockets, the SYNC thread and the start-up/shutdown sequences.
//!
//! The callers apply `--rt` ([`super::common::RtArgs`]) and install the stop
//! flag; these functions only need the flattened arg structs.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use socketcan::{Id, StandardId};

use super::bus::{Bus, BusRole, open_bus};
use super::common::{RateLimit, StopFlag};
use super::error::{DaemonError, socket_error};
use crate::can::{RxEvent, WireFrame, now_realtime_ns};
use crate::canopen::cia402::{Goal, State, Statusword};
use crate::canopen::config::CanopenFile;
use crate::canopen::drive::{DriveCore, DriveEvent};
use crate::canopen::master::{MasterCore, Step, configuration_writes, law_from_config};
use crate::canopen::nmt::{
    HeartbeatConsumer, HeartbeatEvent, NmtCommand, NmtState, nmt_frame, parse_heartbeat,
};
use crate::canopen::sdo::{
    SdoError, Upload, UploadStep, check_download_response, download_request,
};
use crate::canopen::{
    CoFrame, Emcy, SyncCounter, cob, emcy_code, error_register_names, parse_emcy, sync_frame,
};
use crate::rt::PeriodicTimer;

/// The CANopen flags of `dsmc plant` (the emulated CiA 402 drive) and
/// `dsmc controller` (its master, which adds [`MasterArgs::nmt_stop`]).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct DriveArgs {
    /// CANopen config ([canopen] + [loop], see examples/canopen/drive.toml):
    /// `dsmc plant` runs as an emulated CiA 402 drive, `dsmc controller` as its master.
    #[arg(id = "canopen", long = "canopen", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// CAN interface (default: canopen.iface from the file).
    #[arg(id = "canopen-iface", long = "canopen-iface", value_name = "IFACE")]
    pub iface: Option<String>,
    /// Take plant, h, design, law, reference and x0 from this loop config (the
    /// simulator's TOML) instead of the CANopen file's [loop].
    #[arg(id = "canopen-loop", long = "canopen-loop", value_name = "LOOP_TOML")]
    pub loop_config: Option<PathBuf>,
    /// Node id of the drive (default: canopen.node_id).
    #[arg(id = "canopen-node", long = "canopen-node", value_name = "ID")]
    pub node_id: Option<u8>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(
        id = "canopen-duration",
        long = "canopen-duration",
        value_name = "SECS",
        allow_negative_numbers = true
    )]
    pub duration: Option<f64>,
    /// CSV trace: the drive writes the true plant state at every SYNC, the
    /// master one row per control period.
    #[arg(id = "canopen-trace", long = "canopen-trace", value_name = "FILE")]
    pub trace: Option<PathBuf>,
}

/// `dsmc controller --canopen FILE`: the CANopen master.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct MasterArgs {
    #[command(flatten)]
    pub common: DriveArgs,
    /// At shutdown send NMT Stop instead of Enter pre-operational.
    #[arg(id = "canopen-nmt-stop", long = "canopen-nmt-stop")]
    pub nmt_stop: bool,
}

/// The CANopen file, with `[loop]` replaced by the loop config when one is given.
/// (The one place that decides where the plant and law come from.)
fn load(
    config: &Option<PathBuf>,
    loop_config: &Option<PathBuf>,
    node: Option<u8>,
) -> anyhow::Result<CanopenFile> {
    let Some(path) = config else {
        return Err(
            DaemonError::Config("--canopen FILE is required for the CANopen mode".into()).into(),
        );
    };
    // ([loop] may be absent from the file when a loop config is given)
    let mut cfg = CanopenFile::load(path).map_err(|e| DaemonError::Config(e.to_string()))?;
    if let Some(lp) = loop_config {
        let lc = crate::config::LoopConfig::from_file(lp)
            .map_err(|e| DaemonError::Config(e.to_string()))?;
        cfg.use_loop_config(&lc).map_err(|e| {
            DaemonError::Config(format!("{} with {}: {e}", path.display(), lp.display()))
        })?;
    }
    if let Some(n) = node {
        cfg.canopen.node_id = n;
        cfg.validate()
            .map_err(|e| DaemonError::Config(format!("--canopen-node: {e}")))?;
    }
    cfg.loop_section()
        .map_err(|e| DaemonError::Config(format!("{}: {e}", path.display())))?;
    Ok(cfg)
}

fn to_wire(f: &CoFrame) -> WireFrame {
    // cob_id is masked to 11 bits by CoFrame::new
    let id = StandardId::new(f.cob_id).unwrap_or(StandardId::ZERO);
    WireFrame::new(Id::Standard(id), false, f.data())
}

fn from_wire(w: &WireFrame) -> Option<CoFrame> {
    if w.is_extended() || w.fd || w.rtr || w.len > 8 {
        return None;
    }
    Some(CoFrame::new(w.raw_id() as u16, w.data()))
}

/// Failed sends (an interface down fails every SYNC and RPDO): one warning a
/// second for the whole process (the SYNC thread sends too).
static SEND_WARN: std::sync::Mutex<RateLimit> =
    std::sync::Mutex::new(RateLimit::new(Duration::from_secs(1)));

fn send(bus: &impl Bus, f: &CoFrame) -> anyhow::Result<i64> {
    match bus.send(&to_wire(f)) {
        Ok(info) => Ok(info.t_tx_ns),
        Err(e) if e.is_no_can() => Err(socket_error(e)),
        Err(e) => {
            let ready = SEND_WARN
                .lock()
                .map_or(Some(0), |mut w| w.ready(Instant::now()));
            if let Some(n) = ready {
                tracing::warn!(
                    "send {}: {e}; {n} similar warnings suppressed",
                    f.candump_body()
                );
            }
            Ok(now_realtime_ns())
        }
    }
}

// ---------------------------------------------------------------- drive

/// What the emulated drive did (returned by [`run_drive_with`], logged by [`run_drive`]).
#[derive(Clone, Debug, Default)]
pub struct DriveSummary {
    pub stats: crate::canopen::drive::DriveStats,
    pub final_state: Option<State>,
    pub final_x: Vec<f64>,
    pub transitions: Vec<(State, State, u8)>,
    pub faults: Vec<u16>,
}

/// Run the emulated CiA 402 drive until `stop` (or `--canopen-duration`).
pub fn run_drive(args: &DriveArgs, stop: StopFlag) -> anyhow::Result<()> {
    let s = run_drive_with(args, stop)?;
    tracing::info!(
        "drive: {} SYNC, {} TPDO, {} RPDO, {} SDO ({} aborted), {} faults, {} rejected; final state {:?}, x \
            = {:?}",
        s.stats.syncs,
        s.stats.tpdos,
        s.stats.rpdos,
        s.stats.sdo_requests,
        s.stats.sdo_aborts,
        s.stats.faults,
        s.stats.rejected,
        s.final_state,
        s.final_x
    );
    Ok(())
}

/// [`run_drive`], returning the summary (for tests and embedding).
pub fn run_drive_with(args: &DriveArgs, stop: StopFlag) -> anyhow::Result<DriveSummary> {
    let cfg = load(&args.config, &args.loop_config, args.node_id)?;
    let iface = args
        .iface
        .clone()
        .unwrap_or_else(|| cfg.canopen.iface.clone());
    let mut core = DriveCore::from_config(&cfg).map_err(|e| DaemonError::Config(e.to_string()))?;
    let bus = open_bus(
        &iface,
        &BusRole::Canopen {
            recv_own: false,
            filters: None,
        },
    )?;
    let node = core.node();
    tracing::info!("CiA 402 drive emulator: node {node} on {iface}");
    let mut trace = match &args.trace {
        Some(p) => {
            let f = std::fs::File::create(p)
                .with_context(|| format!("create trace {}", p.display()))?;
            let mut w = std::io::BufWriter::new(f);
            let n = core.x().len();
            let xs: Vec<String> = (0..n).map(|i| format!("x{i}")).collect();
            writeln!(w, "t_ns,{},u,statusword,state", xs.join(","))?;
            Some(w)
        }
        None => None,
    };
    let end = args
        .duration
        .map(|d| Instant::now() + Duration::from_secs_f64(d.max(0.0)));
    let mut summary = DriveSummary::default();
    let (mut out, mut ev) = (Vec::new(), Vec::new());
    core.boot(now_realtime_ns(), &mut out, &mut ev);
    let mut warn = RateLimit::new(Duration::from_secs(2));
    loop {
        for f in out.drain(..) {
            send(&bus, &f)?;
        }
        for e in ev.drain(..) {
            log_drive_event(node, &e, &mut summary, &mut warn);
        }
        if stop.is_stopped() || end.is_some_and(|t| Instant::now() >= t) {
            break;
        }
        let now = now_realtime_ns();
        let wait_ns = core
            .next_deadline()
            .map_or(50_000_000, |d| (d - now).clamp(0, 50_000_000));
        let syncs = core.stats.syncs;
        match bus.recv(Some(Duration::from_nanos(wait_ns as u64))) {
            Ok(Some(RxEvent::Frame(r))) => match from_wire(&r.frame) {
                Some(f) => core.handle(&f, r.t_rx_ns, &mut out, &mut ev),
                None => core.stats.rejected += 1,
            },
            Ok(_) => {}
            Err(e) => return Err(socket_error(e)),
        }
        // timeouts only with the socket drained: frames already queued (stamped
        // before `now`) must count, or a scheduling hiccup would look like a lost SYNC
        if !bus.wait_readable(Some(Duration::ZERO)).unwrap_or(false) {
            core.poll(now_realtime_ns(), &mut out, &mut ev);
        }
        if core.stats.syncs != syncs
            && let Some(w) = trace.as_mut()
        {
            let xs: Vec<String> = core.x().iter().map(|v| format!("{v:.9e}")).collect();
            let st = core.state();
            writeln!(
                w,
                "{},{},{:.6e},{},{st:?}",
                core.state_time().unwrap_or(0),
                xs.join(","),
                core.applied_input(),
                core.statusword()
            )?;
        }
    }
    if let Some(mut w) = trace {
        w.flush()?;
    }
    summary.stats = core.stats;
    summary.final_state = Some(core.state());
    summary.final_x = core.x().to_vec();
    Ok(summary)
}

fn log_drive_event(node: u8, e: &DriveEvent, s: &mut DriveSummary, warn: &mut RateLimit) {
    match e {
        DriveEvent::Nmt { from, to } => tracing::info!("drive {node}: NMT {from} -> {to}"),
        DriveEvent::Reset(c) => tracing::info!("drive {node}: NMT {c:?}"),
        DriveEvent::Transition(t) => {
            s.transitions.push((t.from, t.to, t.number));
            tracing::info!("drive {node}: CiA 402 {t}");
        }
        DriveEvent::Fault { code } => {
            s.faults.push(*code);
            tracing::warn!(
                "drive {node}: FAULT 0x{code:04X} {}",
                emcy_code::describe(*code)
            );
        }
        DriveEvent::ModeChanged(m) => tracing::info!("drive {node}: mode of operation {m}"),
        DriveEvent::Rejected(why) => {
            if let Some(n) = warn.ready(Instant::now()) {
                tracing::warn!("drive {node}: rejected {why} (+{n} more)");
            }
        }
        DriveEvent::SdoAbort { index, sub, code } => {
            tracing::info!("drive {node}: SDO 0x{index:04X}:{sub:02X} aborted: {code}")
        }
    }
}

// ---------------------------------------------------------------- master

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
    Ok(())
}

/// Which clock the τ_sc figures came from, for the summary.
fn tau_clocks(s: &crate::canopen::master::MasterStats) -> String {
    use crate::can::StampClock;
    match (s.tau_hw, s.steps) {
        (0, _) => StampClock::Kernel.name().to_string(),
        (h, n) if h == n => StampClock::Hardware.name().to_string(),
        (h, n) => format!(
            "{h} of {n} periods from the {}, the rest from {}",
            StampClock::Hardware.name(),
            StampClock::Kernel.name()
        ),
    }
}

struct Master<'a, B: Bus> {
    bus: &'a B,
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
    let law = law_from_config(&cfg).map_err(|e| DaemonError::Config(e.to_string()))?;
    let mut core = MasterCore::new(&cfg, law).map_err(|e| DaemonError::Config(e.to_string()))?;
    let mut ids: Vec<(u32, u32)> = vec![
        (u32::from(cob::SYNC), 0x7FF),
        (u32::from(cob::emcy(node)), 0x7FF),
        (u32::from(cob::sdo_tx(node)), 0x7FF),
        (u32::from(cob::heartbeat(node)), 0x7FF),
    ];
    ids.extend(core.tpdos().iter().map(|p| (u32::from(p.cob_id), 0x7FF)));
    // our own SYNC comes back with its kernel timestamp: the delay reference
    let bus = open_bus(
        &iface,
        &BusRole::Canopen {
            recv_own: true,
            filters: Some(ids),
        },
    )?;
    tracing::info!(
        "CANopen master: drive node {node} on {iface}, h = {} ms, {:?}",
        h * 1e3,
        cfg.canopen.mode
    );
    let hb_timeout = cfg.canopen.heartbeat_timeout_ms;
    let mut m = Master {
        bus: &bus,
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
    let mut trace = match &args.common.trace {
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
    let counter = m.cfg.canopen.sync_counter;
    let period = Duration::from_secs_f64(h);
    let end = args
        .common
        .duration
        .map(|d| Instant::now() + Duration::from_secs_f64(d.max(0.0)));
    let enable_deadline =
        Instant::now() + Duration::from_millis(u64::from(m.cfg.canopen.enable_timeout_ms));
    let mut enable_warned = false;
    let result: anyhow::Result<()> = std::thread::scope(|s| {
        let sync = s.spawn(|| -> anyhow::Result<()> {
            let mut timer = PeriodicTimer::new(period)?;
            let mut c = (counter > 0).then(|| SyncCounter::new(counter));
            while !sync_stop.load(Ordering::SeqCst) {
                let tick = timer.wait()?;
                sync_missed.fetch_add(tick.missed_periods, Ordering::Relaxed);
                send(&bus, &sync_frame(c.as_mut().map(SyncCounter::next_value)))?;
            }
            Ok(())
        });
        let run = control_loop(
            &mut m,
            &mut core,
            &stop,
            end,
            &mut trace,
            enable_deadline,
            &mut enable_warned,
        );
        // shutdown: walk the drive back while SYNC still runs
        core.set_goal(Goal::Disabled);
        // (at least 10 control periods, so a stalled machine still gets its steps; at most 5 s)
        let walk_start = Instant::now();
        let steps0 = core.stats.steps;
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
        while run.is_ok() && !safe(core.drive_state()) && walking(&core) {
            let t = Instant::now() + period * 2;
            let _ = control_loop(
                &mut m,
                &mut core,
                &quiet,
                Some(t),
                &mut trace,
                enable_deadline,
                &mut true,
            );
        }
        if !safe(core.drive_state()) {
            tracing::warn!(
                "drive {}: still {:?} at shutdown; sending disable voltage",
                m.node,
                core.drive_state()
            );
        }
        for f in core.safe_frames(crate::canopen::cia402::cw::DISABLE_VOLTAGE) {
            let _ = send(&bus, &f);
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
        let _ = send(&bus, &nmt_frame(cmd, m.node));
        tracing::info!("drive {}: NMT {cmd:?}", m.node);
        run.and(sync_result)
    });
    if let Some(mut w) = trace {
        w.flush()?;
    }
    m.summary.stats = core.stats;
    m.summary.sync_missed = sync_missed.load(Ordering::Relaxed);
    m.summary.final_state = core.drive_state();
    result?;
    Ok(m.summary)
}

#[allow(clippy::too_many_arguments)]
fn control_loop<B: Bus>(
    m: &mut Master<'_, B>,
    core: &mut MasterCore,
    stop: &StopFlag,
    end: Option<Instant>,
    trace: &mut Option<std::io::BufWriter<std::fs::File>>,
    enable_deadline: Instant,
    enable_warned: &mut bool,
) -> anyhow::Result<()> {
    let node = m.node;
    loop {
        if stop.is_stopped() || end.is_some_and(|t| Instant::now() >= t) {
            return Ok(());
        }
        let now = now_realtime_ns();
        // (only with the socket drained: a queued heartbeat is not a lost one)
        let drained = || !m.bus.wait_readable(Some(Duration::ZERO)).unwrap_or(false);
        if m.hb.as_ref().is_some_and(|hb| now > hb.deadline())
            && drained()
            && let Some(hb) = m.hb.as_mut()
            && let Some(HeartbeatEvent::Timeout {
                last_state,
                silent_ns,
            }) = hb.check(now)
        {
            m.summary.heartbeat_timeouts += 1;
            core.failsafe.heartbeat_lost = true;
            tracing::error!(
                "drive {node}: no heartbeat for {:.0} ms (last state {last_state:?}): fail-safe (zero \
                    command, disable voltage)",
                silent_ns as f64 * 1e-6
            );
        }
        if !*enable_warned
            && core.goal() == Goal::Enabled
            && Instant::now() > enable_deadline
            && !m.summary.enabled
        {
            *enable_warned = true;
            tracing::warn!(
                "drive {node}: not in Operation enabled after {} ms (state {:?})",
                m.cfg.canopen.enable_timeout_ms,
                core.drive_state()
            );
        }
        let wait = m.hb.as_ref().map_or(Duration::from_millis(50), |hb| {
            Duration::from_nanos((hb.deadline() - now).clamp(1_000_000, 50_000_000) as u64)
        });
        let r = match m.bus.recv(Some(wait)) {
            Ok(Some(RxEvent::Frame(r))) => r,
            Ok(_) => continue,
            Err(e) => return Err(socket_error(e)),
        };
        let Some(f) = from_wire(&r.frame) else {
            core.stats.rejected += 1;
            continue;
        };
        let t = r.t_rx_ns;
        if f.cob_id == cob::SYNC {
            for out in core.on_sync_stamped(t, r.hw_ns) {
                send(m.bus, &out)?;
            }
        } else if let Some(i) = core.tpdo_index(f.cob_id) {
            if let Some((step, frames, change)) = core.on_tpdo_stamped(i, f.data(), t, r.hw_ns) {
                for out in &frames {
                    send(m.bus, out)?;
                }
                if let Some(c) = change {
                    m.summary.states.push(c.to);
                    if c.to == Some(State::OperationEnabled) {
                        m.summary.enabled = true;
                    }
                    log_status(node, c.from, c.to, c.statusword);
                    if c.to == Some(State::Fault) {
                        let why = m.last_emcy.filter(|e| e.code != 0).map_or_else(
                            || "no EMCY received".to_string(),
                            |e| format!("EMCY 0x{:04X} {}", e.code, emcy_code::describe(e.code)),
                        );
                        if core.goal() == Goal::Enabled && core.resets_exhausted() {
                            bail!(
                                "drive {node}: fault {} ({why}) after {} fault resets \
                                 (canopen.max_fault_resets): giving up",
                                core.stats.faults,
                                core.stats.faults - 1
                            );
                        }
                        tracing::warn!("drive {node}: fault ({why})");
                    }
                }
                m.summary.final_x.clone_from(&step.x);
                if let Some(w) = trace.as_mut() {
                    write_step(w, &step)?;
                }
                if core.stats.steps > 1 && m.every.ready(Instant::now()).is_some() {
                    let st = core.stats;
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
                core.stats.rejected += 1;
                continue;
            };
            let ev = m.hb.as_mut().and_then(|hb| hb.on_heartbeat(st, t));
            match ev {
                Some(HeartbeatEvent::Alive(s)) if core.failsafe.heartbeat_lost => {
                    core.failsafe.heartbeat_lost = false;
                    tracing::info!("drive {node}: heartbeat back ({s}); leaving fail-safe");
                    if s != NmtState::Operational {
                        send(m.bus, &nmt_frame(NmtCommand::Start, node))?;
                    }
                }
                Some(HeartbeatEvent::BootUp) => {
                    tracing::warn!(
                        "drive {node}: boot-up message (the drive restarted); reconfiguring"
                    );
                    core.failsafe.heartbeat_lost = true;
                    m.bring_up(stop)?;
                    core.failsafe.heartbeat_lost = false;
                }
                Some(HeartbeatEvent::StateChanged { from, to }) => {
                    if let Some(n) = m.bus_warn.ready(Instant::now()) {
                        tracing::warn!(
                            "drive {node}: NMT {from} -> {to}; {n} similar warnings suppressed"
                        );
                    }
                    if to != NmtState::Operational && core.goal() == Goal::Enabled {
                        send(m.bus, &nmt_frame(NmtCommand::Start, node))?;
                    }
                }
                _ => {}
            }
        } else {
            m.background(&f, t);
        }
    }
}

fn log_status(node: u8, from: Option<State>, to: Option<State>, sw: Statusword) {
    let name = |s: Option<State>| s.map_or("(undefined)", State::name);
    if to == Some(State::Fault) || to == Some(State::FaultReactionActive) {
        tracing::warn!(
            "drive {node}: {} -> {}: statusword {sw}",
            name(from),
            name(to)
        );
    } else {
        tracing::info!(
            "drive {node}: {} -> {}: statusword {sw}",
            name(from),
            name(to)
        );
    }
}

fn write_step(w: &mut impl Write, s: &Step) -> std::io::Result<()> {
    let xs: Vec<String> = s.x.iter().map(|v| format!("{v:.9e}")).collect();
    let (sv, alpha) = s.law.map_or((f64::NAN, f64::NAN), |o| (o.s, o.alpha));
    writeln!(
        w,
        "{},{},{:.9},{},{:?},{},{sv:.6e},{alpha:.6},{:.6e},{},{},{}",
        s.k,
        s.t_sync_ns,
        s.tau_sc,
        s.statusword,
        s.state,
        xs.join(","),
        s.u,
        s.controlword,
        s.target,
        s.tau_clock.short()
    )
}
