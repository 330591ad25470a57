//! `dsmc plant`: the plant emulator (sensor + actuator + exact real-time physics).
//!
//! [`PlantCore`] is the whole decision logic without sockets or clocks: exact
//! propagation between events, sampling, command classification (sequence
//! counter), the actuator compensator with the *measured* τca, and the
//! hold → safe state machine. [`run`] is the thin shell around it: the
//! absolute-time period loop, CAN I/O, status frames, trace file.
//!
//! Time: plant time `t` is seconds since the ideal instant of sample 0;
//! sample k is taken at exactly t_k = k·h (the timer wakes at most a little
//! late, but the emulated state is computed at t_k itself). A command is
//! applied at its kernel RX timestamp converted to plant time.
//!
//! Plausibility (issue 18, [`super::plausibility`]): a command acts only if
//! its counter is within `max_delta_counter`, it refers to a sample taken at
//! most `max_sample_lag` periods ago and |u| ≤ `limits.u_max`;
//! `implausible_failsafe` rejections in a row put the actuator in its safe
//! state, left on two consecutive in-order commands. The applied input is
//! clipped to ±u_max; a state beyond `limits.x_max` ends the run
//! ([`LimitFault`](super::plausibility::LimitFault)).

#![allow(clippy::needless_range_loop)] // index loops over components read like the protocol

use std::io::LineWriter;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::can::{
    self, CommandFrame, FrameKind, IdMap, Message, NodeKind, NodeState, RxEvent, SensorFdFrame,
    SensorFrame, SeqClass, SeqTracker, WireFrame, fault,
};
use crate::closedloop::{
    DisturbanceGen, MeasuredDelay, PlantPhysics, ReferenceGen, SineHandling, TraceRow, TraceWriter,
    check_measured_delay, plant_models,
};
use crate::config::LoopConfig;
use crate::config::daemon::DelaySource;
use crate::control::actuator::ActuatorCompensator;
use crate::control::model::MAX_STATES;
use crate::rt::{ClockOffset, MonoTime, PeriodicTimer, sleep_until};

use super::bus::{Bus, BusLog, BusRole, SocketBus, loop_ids, open_bus};
use super::common::{RateLimit, StopFlag};
use super::plausibility::timing::{self, SyncClock, SyncStep};
use super::plausibility::{Bounds, ErrorRun, Implausible, InOrderRun};
use super::reject::RejectCounts;

/// What the actuator is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActuatorMode {
    /// No command received yet: the safe input is applied.
    Init,
    /// Commands arrive every period.
    Running,
    /// No command for more than 1.5 periods: the last input is held.
    Hold,
    /// No command for `hold_timeout_periods`, or `implausible_failsafe`
    /// implausible commands in a row: the safe input is applied until two
    /// consecutive in-order plausible commands arrive.
    Safe,
}

impl ActuatorMode {
    pub fn node_state(self) -> NodeState {
        match self {
            ActuatorMode::Init => NodeState::Init,
            ActuatorMode::Running => NodeState::Running,
            ActuatorMode::Hold => NodeState::Hold,
            ActuatorMode::Safe => NodeState::FailSafe,
        }
    }
}

/// Counters of the plant emulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PlantStats {
    pub samples: u64,
    pub sensor_frames_sent: u64,
    /// Samples not sent because the loop woke more than a period late.
    pub samples_skipped: u64,
    pub commands_applied: u64,
    /// Commands applied that referred to an older sample than the current one.
    pub commands_late_sample: u64,
    pub commands_duplicate: u64,
    /// Older than the newest command (out of order): never applied.
    pub commands_out_of_order: u64,
    pub commands_stale: u64,
    /// Command counters skipped (commands lost or not sent).
    pub commands_lost: u64,
    /// Measured τca < 0 (clock error): clamped to 0.
    pub delay_negative: u64,
    /// Measured τca ≥ 16 h (bad stamp): the last good value used.
    pub delay_implausible: u64,
    /// τca taken from a gateway report / from the command timestamp.
    pub delay_from_report: u64,
    pub delay_from_stamp: u64,
    pub hold_entries: u64,
    pub safe_entries: u64,
    pub recoveries: u64,
    /// Events whose timestamp was before the emulated time (applied at once).
    pub events_reordered: u64,
    /// Well-formed commands not believed (counted by kind in
    /// [`RejectCounts`]): never applied.
    pub commands_implausible: u64,
    /// Plausible commands received in the safe state before two consecutive
    /// in-order ones confirmed a controller is back: never applied.
    pub commands_unconfirmed: u64,
    /// Safe entries caused by `implausible_failsafe` implausible commands in
    /// a row (also in `safe_entries`).
    pub safe_implausible: u64,
    /// Actuator outputs (after the compensator) clipped to ±`limits.u_max`.
    pub inputs_limited: u64,
    /// Largest sample lag of an applied command (periods between the newest
    /// sample and the one the command refers to).
    pub sample_lag_max: u8,
    /// SYNC frames that took a sample / repeated or behind (ignored) /
    /// implausible (ignored, counted by kind).
    pub syncs: u64,
    pub syncs_repeated: u64,
    pub syncs_implausible: u64,
}

/// Result of handing a command to [`PlantCore::on_command`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandOutcome {
    /// Applied from `t` on: u_a and α′, and the τca used.
    Applied {
        u_a: f64,
        alpha_p: f64,
        tau_ca: f64,
        recovered: bool,
    },
    /// Not applied (duplicate, out of order, stale).
    Rejected(SeqClass),
    /// Not applied: not believed. `failsafe`: this one put the actuator in
    /// its safe state (`implausible_failsafe` in a row).
    Implausible { why: Implausible, failsafe: bool },
    /// Not applied: the first of the two in-order commands that end the safe
    /// state.
    Held,
}

/// The plant emulator's logic, transport-free.
pub struct PlantCore {
    n: usize,
    h: f64,
    /// Exact propagation between events, shared with the simulator.
    phys: PlantPhysics,
    reference: ReferenceGen,
    c: [f64; MAX_STATES],
    x: [f64; MAX_STATES],
    t: f64,
    u_a: f64,
    act: Box<dyn ActuatorCompensator>,
    cmd_seq: SeqTracker,
    mode: ActuatorMode,
    last_cmd_t: f64,
    hold_timeout: f64,
    safe_input: f64,
    delay_source: DelaySource,
    report_tau_ca: Option<f64>,
    last_tau_ca: f64,
    row: Option<TraceRow>,
    row_has_cmd: bool,
    /// `[limits]`: commands within ±u_max, u_a clipped to it, state within ±x_max.
    limits: Bounds,
    max_sample_lag: u8,
    /// Implausible commands in a row → safe.
    run: ErrorRun,
    /// Safe: consecutive in-order commands towards resuming.
    confirm: InOrderRun,
    /// The newest sample taken (commands must refer to it or a few before).
    newest_sample: Option<u64>,
    /// SYNC mode: the period count from SYNC counters and RX times.
    sync: SyncClock,
    stats: PlantStats,
}

impl std::fmt::Debug for PlantCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlantCore")
            .field("n", &self.n)
            .field("t", &self.t)
            .field("mode", &self.mode)
            .finish_non_exhaustive()
    }
}

impl PlantCore {
    /// Build from a validated config. Relative CSV paths resolve against `base`.
    pub fn new(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<PlantCore> {
        let h = cfg.timing.h;
        let (plant, sim_plant) = plant_models(cfg)?;
        let n = plant.n();
        let dist = DisturbanceGen::new(&cfg.disturbance, h, cfg.sim.seed, base)?;
        let phys = PlantPhysics::new(&sim_plant, h, &cfg.disturbance, dist, SineHandling::Held)?;
        let reference = ReferenceGen::new(&cfg.reference, base)?;
        let act = cfg.actuator.build(h).context("actuator")?;
        let mut c = [0.0; MAX_STATES];
        c[..n].copy_from_slice(plant.c.as_slice());
        let x = phys.initial_state(&cfg.plant.x0);
        let pd = &cfg.plant_daemon;
        let h_ns = (h * 1e9).round() as i64;
        Ok(PlantCore {
            n,
            h,
            phys,
            reference,
            c,
            x,
            t: 0.0,
            u_a: pd.safe_input,
            act,
            cmd_seq: SeqTracker::with_max_delta(64, pd.max_delta()),
            mode: ActuatorMode::Init,
            last_cmd_t: 0.0,
            hold_timeout: f64::from(pd.hold_timeout_periods) * h,
            safe_input: pd.safe_input,
            delay_source: pd.delay_source,
            report_tau_ca: None,
            last_tau_ca: 0.0,
            row: None,
            row_has_cmd: false,
            limits: Bounds::new(cfg, n),
            max_sample_lag: pd.sample_lag(),
            run: ErrorRun::new(pd.implausible_failsafe),
            confirm: InOrderRun::default(),
            newest_sample: None,
            sync: SyncClock::new(pd.max_delta(), h_ns),
            stats: PlantStats::default(),
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }
    pub fn h(&self) -> f64 {
        self.h
    }
    /// Emulated time (s since sample 0).
    pub fn time(&self) -> f64 {
        self.t
    }
    /// True state now.
    pub fn state(&self) -> &[f64] {
        &self.x[..self.n]
    }
    /// Input applied now.
    pub fn applied_input(&self) -> f64 {
        self.u_a
    }
    pub fn mode(&self) -> ActuatorMode {
        self.mode
    }
    pub fn stats(&self) -> PlantStats {
        self.stats
    }
    pub fn command_counts(&self) -> can::SeqCounts {
        self.cmd_seq.counts()
    }

    /// Exact propagation to `t` with the held input and the disturbance held on
    /// sub-intervals (as the simulator does). Earlier `t`: nothing (counted).
    pub fn advance_to(&mut self, t: f64) -> anyhow::Result<()> {
        if t < self.t {
            if self.t - t > 1e-9 {
                self.stats.events_reordered += 1;
            }
            return Ok(());
        }
        self.phys
            .advance_to(&mut self.x, &mut self.t, self.u_a, t)?;
        if self.x[..self.n].iter().any(|v| !v.is_finite()) {
            anyhow::bail!(
                "emulated plant state became non-finite at t = {:.6} s",
                self.t
            );
        }
        if let Some(f) = self.limits.state_fault(&self.x[..self.n], self.t) {
            return Err(f.into());
        }
        Ok(())
    }

    /// `[limits]` of this plant.
    pub fn limits(&self) -> &Bounds {
        &self.limits
    }

    /// SYNC mode: a SYNC with `counter` received at `rx_ns`: the sample to take
    /// now, if any (repeated, early and jumping SYNCs take none; counted).
    pub fn on_sync(&mut self, counter: u8, rx_ns: i64) -> Result<Option<u64>, Implausible> {
        match self.sync.on_sync(counter, rx_ns) {
            SyncStep::Sample { k } => {
                self.stats.syncs += 1;
                Ok(Some(k))
            }
            SyncStep::Repeat => {
                self.stats.syncs_repeated += 1;
                Ok(None)
            }
            SyncStep::Implausible(e) => {
                self.stats.syncs_implausible += 1;
                Err(e)
            }
        }
    }

    /// Take sample `k` at `t_k` (propagating to it): returns the finished row of
    /// the previous sample (if any) and the state to send.
    pub fn sample(
        &mut self,
        k: u64,
        t_k: f64,
    ) -> anyhow::Result<(Option<TraceRow>, [f64; MAX_STATES])> {
        self.advance_to(t_k)?;
        let done = self.close_row();
        let n = self.n;
        // The row is labelled with the ideal instant; x is exact at max(t_k, t)
        // (later only if an event was applied past t_k after an overrun).
        let tk = t_k;
        let r = self.reference.at(tk);
        let d = self.phys.disturbance(tk);
        let mut row = TraceRow::sampled(k, tk, &self.x[..n], &self.c[..n], r, d);
        row.lost_sc = 0;
        self.row = Some(row);
        self.row_has_cmd = false;
        self.newest_sample = Some(k);
        self.stats.samples += 1;
        Ok((done, self.x))
    }

    /// Finish the open row (at shutdown or before the next sample).
    pub fn close_row(&mut self) -> Option<TraceRow> {
        let mut row = self.row.take()?;
        if !self.row_has_cmd {
            row.lost_ca = true;
            row.u_a = self.u_a;
        }
        Some(row)
    }

    /// A gateway delay report for a command frame (controller → actuator).
    pub fn on_report(&mut self, delay_s: f64) {
        if delay_s.is_finite() && delay_s >= 0.0 {
            self.report_tau_ca = Some(delay_s);
        }
    }

    /// Measured τca for a command: per `delay_source`, validated.
    fn tau_ca(&mut self, stamp_delay: f64) -> f64 {
        let raw = match (self.delay_source, self.report_tau_ca) {
            (DelaySource::GatewayReport, Some(d)) => {
                self.stats.delay_from_report += 1;
                d
            }
            _ => {
                self.stats.delay_from_stamp += 1;
                stamp_delay
            }
        };
        let v = match check_measured_delay(raw, self.h) {
            MeasuredDelay::Valid(v) => v,
            MeasuredDelay::Negative => {
                self.stats.delay_negative += 1;
                0.0
            }
            MeasuredDelay::Implausible => {
                self.stats.delay_implausible += 1;
                return self.last_tau_ca;
            }
        };
        self.last_tau_ca = v;
        v
    }

    /// A command received at plant time `t` (its kernel RX timestamp);
    /// `stamp_delay` = RX time − the command's TX stamp, seconds.
    ///
    /// Applied only when it is new by its counter (at most `max_delta_counter`
    /// ahead), refers to a sample taken at most `max_sample_lag` periods ago
    /// and lies within ±`limits.u_max`. In the safe state the counter history
    /// is not used (a restarted controller counts from 0): two consecutive
    /// in-order plausible commands resume, the first is held.
    pub fn on_command(
        &mut self,
        cmd: &CommandFrame,
        t: f64,
        stamp_delay: f64,
    ) -> anyhow::Result<CommandOutcome> {
        let safe = self.mode == ActuatorMode::Safe;
        if !safe {
            match self.cmd_seq.classify(cmd.seq) {
                SeqClass::First | SeqClass::InOrder | SeqClass::Gap { .. } => {}
                SeqClass::Jump { ahead } => {
                    return self.implausible(Implausible::CounterJump { ahead }, t);
                }
                _ => {
                    let class = self.cmd_seq.observe(cmd.seq);
                    match class {
                        SeqClass::Duplicate => self.stats.commands_duplicate += 1,
                        SeqClass::Late { .. } => self.stats.commands_out_of_order += 1,
                        _ => self.stats.commands_stale += 1,
                    }
                    return Ok(CommandOutcome::Rejected(class));
                }
            }
        }
        let lag = match timing::check_sample_ref(self.newest_sample, cmd, self.max_sample_lag) {
            Ok(lag) => lag,
            Err(e) => return self.implausible(e, t),
        };
        if let Err(e) = self.limits.check_command(cmd.u) {
            return self.implausible(e, t);
        }
        if safe {
            if !self.confirm.push(cmd.seq) {
                self.stats.commands_unconfirmed += 1;
                return Ok(CommandOutcome::Held);
            }
            // A controller is back: its counter is the reference from now on.
            self.cmd_seq.reset();
        }
        if let SeqClass::Gap { lost } = self.cmd_seq.observe(cmd.seq) {
            self.stats.commands_lost += u64::from(lost);
        }
        self.run.ok();
        self.stats.sample_lag_max = self.stats.sample_lag_max.max(lag);
        self.advance_to(t)?;
        let recovered = safe;
        if recovered {
            self.stats.recoveries += 1;
        }
        let tau_ca = self.tau_ca(stamp_delay);
        let out = self.act.apply(Some(f64::from(cmd.u)), tau_ca);
        if out.u_a.is_finite() {
            let (u_a, limited) = self.limits.clip(out.u_a);
            self.stats.inputs_limited += u64::from(limited);
            self.u_a = u_a;
        }
        self.mode = ActuatorMode::Running;
        self.last_cmd_t = self.t;
        self.stats.commands_applied += 1;
        if let Some(row) = self.row.as_mut() {
            if lag == 0 && !self.row_has_cmd {
                row.u = f64::from(cmd.u);
                row.u_a = self.u_a;
                row.tau_ca = tau_ca;
                row.alpha_p = out.alpha;
                row.lost_ca = false;
                self.row_has_cmd = true;
            } else if lag != 0 {
                self.stats.commands_late_sample += 1;
            }
        }
        Ok(CommandOutcome::Applied {
            u_a: self.u_a,
            alpha_p: out.alpha,
            tau_ca,
            recovered,
        })
    }

    /// A well-formed command not believed: counted; `implausible_failsafe` of
    /// them in a row while the actuator acts on commands put it in its safe
    /// state at `t`.
    fn implausible(&mut self, why: Implausible, t: f64) -> anyhow::Result<CommandOutcome> {
        self.stats.commands_implausible += 1;
        let acting = matches!(self.mode, ActuatorMode::Running | ActuatorMode::Hold);
        let failsafe = acting && self.run.error();
        if failsafe {
            self.advance_to(t)?;
            self.enter_safe();
            self.stats.safe_implausible += 1;
        }
        Ok(CommandOutcome::Implausible { why, failsafe })
    }

    /// The safe input from now on (the emulated time), the compensator reset.
    fn enter_safe(&mut self) {
        self.u_a = self.safe_input;
        self.act.reset();
        self.confirm.reset();
        self.mode = ActuatorMode::Safe;
        self.stats.safe_entries += 1;
    }

    /// Hold / safe transitions at time `t` (call at least once a period).
    /// Returns the new mode when it changed.
    pub fn check_timeout(&mut self, t: f64) -> anyhow::Result<Option<ActuatorMode>> {
        let before = self.mode;
        if matches!(self.mode, ActuatorMode::Running | ActuatorMode::Hold) {
            let since = t - self.last_cmd_t;
            if since >= self.hold_timeout {
                // The safe input starts exactly at the timeout instant.
                self.advance_to(self.last_cmd_t + self.hold_timeout)?;
                self.enter_safe();
            } else if since > 1.5 * self.h && self.mode == ActuatorMode::Running {
                self.mode = ActuatorMode::Hold;
                self.stats.hold_entries += 1;
            }
        }
        Ok((self.mode != before).then_some(self.mode))
    }
}

/// Options of [`run`] beyond the config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
    /// Stop after this long (None: until Ctrl-C / SIGTERM).
    pub duration: Option<Duration>,
    /// Trace CSV path (overrides `plant_daemon.trace`).
    pub trace: Option<String>,
    /// Seconds between summary log lines.
    pub summary_every: Duration,
}

/// Run the plant emulator until `stop` or the duration ends.
pub fn run(
    cfg: &LoopConfig,
    base: Option<&Path>,
    opts: &PlantOptions,
    stop: &StopFlag,
) -> anyhow::Result<PlantStats> {
    let mut core = PlantCore::new(cfg, base)?;
    let n = core.n();
    let h = cfg.timing.h;
    let h_ns = (h * 1e9).round() as i64;
    let iface = cfg.can.interface.clone();
    let map = loop_ids(cfg)?;
    let bus = open_bus(
        &iface,
        &BusRole::Loop {
            fd: cfg.can.fd,
            ids: map,
        },
    )?;
    let mut log = BusLog::open(cfg.can.log.as_deref(), &iface)?;
    let trace_path = opts
        .trace
        .clone()
        .or_else(|| cfg.plant_daemon.trace.clone());
    let mut trace = match &trace_path {
        Some(p) => {
            let f = super::common::create_output(Path::new(p), "trace")?;
            // Line-buffered: every completed row is on disk even after a crash.
            Some(TraceWriter::new(LineWriter::new(f), n).with_context(|| format!("trace {p}"))?)
        }
        None => None,
    };
    let fd = cfg.can.fd;
    let on_sync = cfg.plant_daemon.sample_on_sync;
    // Authenticated mode: only signed FD COMMAND frames act (src/can/auth.rs).
    let auth = std::cell::RefCell::new(super::common::load_authenticator(
        cfg,
        base,
        "plant",
        "unsigned, forged, replayed and stale COMMAND frames are rejected",
    )?);
    tracing::info!(
        "plant: {} on {iface} (base 0x{:03X}, {}), h = {h} s, n = {n}, actuator {:?}, tau_ca from {:?}, hold \
            {} periods then u = {}, sampling on {}",
        cfg.title,
        map.base(),
        if fd {
            "CAN FD, 1 frame/sample"
        } else {
            "classic CAN, 1 frame/component"
        },
        cfg.actuator,
        cfg.plant_daemon.delay_source,
        cfg.plant_daemon.hold_timeout_periods,
        cfg.plant_daemon.safe_input,
        if on_sync {
            "SYNC frames"
        } else {
            "the local timer"
        },
    );

    let mut rejects = RejectCounts::default();
    let mut warn_limit = RateLimit::new(Duration::from_secs(1));
    let mut summary = RateLimit::new(opts.summary_every.max(Duration::from_millis(100)));
    let _ = summary.ready(Instant::now());
    let mut hb = super::heartbeat::Heartbeat::new(NodeKind::Plant, cfg.can.heartbeat);

    let start = MonoTime::now().plus(Duration::from_millis(20));
    let mut link = super::link::LinkWatch::new("plant");
    let timer = PeriodicTimer::starting_at(start, Duration::from_nanos(h_ns as u64))?;
    let offset = ClockOffset::measure();
    let t0_real = offset.to_real(timer.deadline(0)).as_nanos() as i64;
    let to_plant = |t_ns: i64| (t_ns - t0_real) as f64 * 1e-9;
    let end = opts.duration.map(|d| start.plus(d));
    let mut pending: Vec<can::Received> = Vec::with_capacity(64);
    // Timer mode, plant thread behind schedule: frames read from the socket
    // that were received after the next sampling instant wait here for the
    // period they belong to (a command for sample k + 1 must not meet sample k).
    let mut backlog: std::collections::VecDeque<can::Received> = std::collections::VecDeque::new();
    // Every frame received, and those used for something other than a command
    // (delay reports, SYNC in timer mode, other nodes' STATUS): with the
    // outcome counters they account for every frame (final summary).
    let frames_rx = std::cell::Cell::new(0u64);
    let frames_other = std::cell::Cell::new(0u64);
    // Changes to each actuator mode are logged at most once a second (a flood
    // of implausible commands can flip the mode every period).
    let mode_log: std::cell::RefCell<[RateLimit; 4]> =
        std::cell::RefCell::new(std::array::from_fn(|_| {
            RateLimit::new(Duration::from_secs(1))
        }));
    let mode_logged = |to: ActuatorMode, what: &str| -> Option<String> {
        mode_log.borrow_mut()[to as usize]
            .ready(Instant::now())
            .map(|n| format!("{what} ({n} more such changes not logged since the last message)"))
    };

    // One received frame: commands applied at their RX instant (never before `floor`).
    let handle = |core: &mut PlantCore,
                  rejects: &mut RejectCounts,
                  log: &mut BusLog,
                  warn: &mut RateLimit,
                  rx: &can::Received,
                  floor: f64,
                  ceil: f64|
     -> anyhow::Result<Option<(u64, i64)>> {
        log.rx(&RxEvent::Frame(*rx));
        frames_rx.set(frames_rx.get() + 1);
        // With auth on, a COMMAND is verified (MAC, freshness) before it is decoded.
        let msg = match auth.borrow_mut().as_mut() {
            Some(a) if matches!(map.kind_of(rx.frame.id), Some(FrameKind::Command(_))) => {
                match a.verify(&rx.frame, &map, rx.t_rx_ns) {
                    Ok(v) => Ok(Message::Command(v.command)),
                    Err(e) => {
                        rejects.record_auth(&e);
                        if let Some(s) = warn.ready(Instant::now()) {
                            tracing::warn!(
                                "plant: rejected command {}: {e} ({}); {s} similar warnings suppressed",
                                rx.frame.candump_body(),
                                e.kind()
                            );
                        }
                        return Ok(None);
                    }
                }
            }
            _ => Message::decode_frame(&rx.frame, &map),
        };
        match msg {
            Ok(Message::Command(c)) => {
                let t = to_plant(rx.t_rx_ns).clamp(floor, ceil);
                let stamp_delay = can::stamp_delay_ns(c.t_us, rx.t_rx_ns) as f64 * 1e-9;
                match core.on_command(&c, t, stamp_delay)? {
                    CommandOutcome::Rejected(class) => {
                        if let Some(s) = warn.ready(Instant::now()) {
                            tracing::warn!(
                                "plant: command seq {} rejected ({class:?}); {s} similar warnings suppressed",
                                c.seq
                            );
                        }
                    }
                    CommandOutcome::Implausible { why, failsafe } => {
                        rejects.record_implausible(&why);
                        if failsafe {
                            if let Some(m) = mode_logged(
                                ActuatorMode::Safe,
                                &format!(
                                    "plant: {} implausible commands in a row (the last: {why}): \
                                    applying the safe input {} until two consecutive in-order commands \
                                    arrive",
                                    cfg.plant_daemon.implausible_failsafe,
                                    cfg.plant_daemon.safe_input
                                ),
                            ) {
                                tracing::warn!("{m}");
                            }
                        } else if let Some(s) = warn.ready(Instant::now()) {
                            tracing::warn!(
                                "plant: command seq {} u = {} rejected as implausible ({}): {why}; {s} \
                                    similar warnings suppressed",
                                c.seq,
                                c.u,
                                why.kind()
                            );
                        }
                    }
                    CommandOutcome::Applied { .. } | CommandOutcome::Held => {}
                }
            }
            Ok(Message::DelayReport(r)) => {
                frames_other.set(frames_other.get() + 1);
                if matches!(r.frame, FrameKind::Command(_))
                    && let Some(d) = r.delay_us
                {
                    core.on_report(f64::from(d) * 1e-6);
                }
            }
            Ok(Message::Sync(s)) if on_sync => match core.on_sync(s.counter, rx.t_rx_ns) {
                Ok(Some(k)) => return Ok(Some((k, rx.t_rx_ns))),
                Ok(None) => {}
                Err(e) => {
                    rejects.record_implausible(&e);
                    if let Some(n) = warn.ready(Instant::now()) {
                        tracing::warn!(
                            "plant: SYNC counter {} rejected as implausible ({}): {e}; {n} similar warnings \
                                suppressed",
                            s.counter,
                            e.kind()
                        );
                    }
                }
            },
            Ok(Message::Sync(_)) => frames_other.set(frames_other.get() + 1),
            Ok(Message::Status(st)) => {
                if st.node != NodeKind::Plant {
                    frames_other.set(frames_other.get() + 1);
                } else {
                    rejects.id_conflict += 1;
                    if let Some(s) = warn.ready(Instant::now()) {
                        tracing::warn!(
                            "plant: a STATUS frame on this plant's own ID: another node uses it (ID \
                                conflict); {s} suppressed"
                        );
                    }
                }
            }
            Ok(other) => {
                rejects.unexpected += 1;
                if let Some(s) = warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: unexpected {} frame (another sensor on this loop's IDs?); {s} suppressed",
                        other.kind().name()
                    );
                }
            }
            Err(e) => {
                rejects.record(&e);
                if let Some(s) = warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: rejected frame {}: {e}; {s} similar warnings suppressed",
                        rx.frame.candump_body()
                    );
                }
            }
        }
        Ok(None)
    };

    let send_sample = |bus: &SocketBus,
                       log: &mut BusLog,
                       seq: u8,
                       t_us: u32,
                       x: &[f64; MAX_STATES]|
     -> (u64, u64) {
        let (mut sent, mut failed) = (0u64, 0u64);
        let mut tx = |f: Result<WireFrame, can::WireError>| match f {
            Ok(f) => match bus.send(&f) {
                Ok(info) => {
                    log.tx(info.t_tx_ns, &f);
                    sent += 1;
                }
                Err(_) => failed += 1,
            },
            Err(_) => failed += 1,
        };
        if fd {
            let mut values = [0f32; MAX_STATES];
            for i in 0..n {
                values[i] = x[i] as f32;
            }
            tx(SensorFdFrame {
                seq,
                count: n as u8,
                kind: can::SampleKind::State,
                t_us,
                values,
            }
            .encode(&map));
        } else {
            for i in 0..n {
                tx(SensorFrame {
                    seq,
                    index: i as u8,
                    count: n as u8,
                    kind: can::SampleKind::State,
                    t_us,
                    value: x[i] as f32,
                }
                .encode(&map));
            }
        }
        (sent, failed)
    };

    let mut k: u64 = 0;
    let mut tx_failed = 0u64;
    let result: anyhow::Result<()> = (|| {
        loop {
            if stop.is_stopped() || end.is_some_and(|e| MonoTime::now() >= e) {
                return Ok(());
            }
            // When (and as what k) the next sample is taken.
            let (sample_k, t_k, t_k_ns) = if on_sync {
                // wait for a SYNC frame (heartbeats keep going meanwhile)
                let mut got = None;
                let wait_until = MonoTime::now().plus(Duration::from_nanos(h_ns as u64));
                while got.is_none() && MonoTime::now() < wait_until && !stop.is_stopped() {
                    let left = wait_until.saturating_since(MonoTime::now());
                    match link.recv(bus.recv(Some(left)), left.min(Duration::from_millis(20)))? {
                        Some(RxEvent::Frame(rx)) => {
                            got = handle(
                                &mut core,
                                &mut rejects,
                                &mut log,
                                &mut warn_limit,
                                &rx,
                                f64::NEG_INFINITY,
                                f64::INFINITY,
                            )?;
                        }
                        Some(ev @ RxEvent::Error(_)) => {
                            rejects.error_frames += 1;
                            log.rx(&ev);
                        }
                        None => {}
                    }
                }
                match got {
                    Some((kk, t_ns)) => (kk, to_plant(t_ns), t_ns),
                    None => {
                        let t = to_plant(can::now_realtime_ns());
                        if let Some(m) = core.check_timeout(t)?
                            && let Some(line) =
                                mode_logged(m, &format!("plant: actuator {m:?} at t = {t:.3} s"))
                        {
                            tracing::warn!("{line}");
                        }
                        heartbeat(&mut hb, &bus, &map, &core, &rejects, &mut log, &mut link);
                        continue;
                    }
                }
            } else {
                let deadline = timer.deadline(k);
                let t_k_ns = t0_real + k as i64 * h_ns;
                // Apply commands as they arrive until the sampling instant. A
                // frame received after it (this thread was late) acts after
                // sample k, like the queued ones below: a command for sample k
                // must not be judged before sample k is taken.
                loop {
                    let now = MonoTime::now();
                    if now >= deadline {
                        break;
                    }
                    let left = deadline.saturating_since(now);
                    match link.recv(bus.recv(Some(left)), left.min(Duration::from_millis(20)))? {
                        Some(RxEvent::Frame(rx)) if rx.t_rx_ns > t_k_ns => {
                            backlog.push_back(rx);
                            break;
                        }
                        Some(RxEvent::Frame(rx)) => {
                            let t_k = k as f64 * h;
                            handle(
                                &mut core,
                                &mut rejects,
                                &mut log,
                                &mut warn_limit,
                                &rx,
                                f64::NEG_INFINITY,
                                t_k,
                            )?;
                        }
                        Some(ev @ RxEvent::Error(_)) => {
                            rejects.error_frames += 1;
                            log.rx(&ev);
                        }
                        None => {}
                    }
                }
                sleep_until(deadline)?;
                (k, k as f64 * h, t_k_ns)
            };
            // Frames already queued (the backlog first, it is older): those
            // received up to t_k act before the sample, those up to the next
            // sampling instant after it; later ones (timer mode) wait.
            let mut incoming: Vec<can::Received> = backlog.drain(..).collect();
            while let Some(ev) = link.recv(bus.try_recv(), Duration::from_millis(1))? {
                match ev {
                    RxEvent::Frame(rx) => incoming.push(rx),
                    RxEvent::Error(_) => {
                        rejects.error_frames += 1;
                        log.rx(&ev);
                    }
                }
            }
            for rx in incoming {
                if rx.t_rx_ns <= t_k_ns {
                    handle(
                        &mut core,
                        &mut rejects,
                        &mut log,
                        &mut warn_limit,
                        &rx,
                        f64::NEG_INFINITY,
                        t_k,
                    )?;
                } else if !on_sync && rx.t_rx_ns > t_k_ns + h_ns {
                    backlog.push_back(rx);
                } else if pending.len() < pending.capacity() {
                    pending.push(rx);
                } else {
                    handle(
                        &mut core,
                        &mut rejects,
                        &mut log,
                        &mut warn_limit,
                        &rx,
                        t_k,
                        t_k + h,
                    )?;
                }
            }
            if let Some(m) = core.check_timeout(t_k)? {
                let line = match m {
                    ActuatorMode::Hold => mode_logged(
                        m,
                        &format!(
                            "plant: no command for {:.1} periods: holding u_a = {}",
                            1.5,
                            core.applied_input()
                        ),
                    ),
                    ActuatorMode::Safe => mode_logged(
                        m,
                        &format!(
                            "plant: no command for {} periods: applying the safe input {}",
                            cfg.plant_daemon.hold_timeout_periods, cfg.plant_daemon.safe_input
                        ),
                    ),
                    _ => None,
                };
                if let Some(line) = line {
                    tracing::warn!("{line}");
                }
            }
            let (done, x) = core.sample(sample_k, t_k)?;
            let late = MonoTime::now().saturating_since(timer.deadline(k));
            if on_sync || late < Duration::from_nanos(h_ns as u64) {
                let (_, failed) =
                    send_sample(&bus, &mut log, sample_k as u8, can::stamp_us(t_k_ns), &x);
                tx_failed += failed;
                core.stats.sensor_frames_sent += if fd { 1 } else { n as u64 };
            } else {
                core.stats.samples_skipped += 1;
            }
            // After an overrun, late-read frames are applied by the next sample instant.
            for rx in pending.drain(..) {
                handle(
                    &mut core,
                    &mut rejects,
                    &mut log,
                    &mut warn_limit,
                    &rx,
                    t_k,
                    t_k + h,
                )?;
            }
            if let (Some(row), Some(w)) = (done, trace.as_mut()) {
                w.write(&row).context("writing the trace")?;
            }
            let was = core.mode();
            if was == ActuatorMode::Running
                && hb.last_state() != NodeState::Running
                && let Some(line) = mode_logged(
                    ActuatorMode::Running,
                    "plant: commands arriving, actuator running",
                )
            {
                tracing::info!("{line}");
            }
            heartbeat(&mut hb, &bus, &map, &core, &rejects, &mut log, &mut link);
            if let Some(sup) = summary.ready(Instant::now()) {
                let _ = sup;
                let s = core.stats();
                tracing::info!(
                    "plant: k = {sample_k}, t = {:.2} s, x = {:?}, u_a = {:.4}, {:?}; commands applied {} \
                        (lost {}, dup {}, out-of-order {}), rejected frames {}",
                    core.time(),
                    &x[..n],
                    core.applied_input(),
                    core.mode(),
                    s.commands_applied,
                    s.commands_lost,
                    s.commands_duplicate,
                    s.commands_out_of_order,
                    rejects.total()
                );
            }
            if !on_sync {
                k += 1;
            }
        }
    })();
    // Clean stop: last row, stopping status, files flushed.
    if let (Some(row), Some(w)) = (core.close_row(), trace.as_mut()) {
        let _ = w.write(&row);
    }
    if let Some(w) = trace.as_mut() {
        let _ = w.flush();
    }
    // A state limit ends the run as a fault: STATUS `Fault` with STATE_LIMIT.
    let limit_fault = result
        .as_ref()
        .err()
        .and_then(|e| e.downcast_ref::<super::plausibility::LimitFault>())
        .copied();
    let (last_state, last_faults) = match limit_fault {
        Some(_) => (NodeState::Fault, fault::STATE_LIMIT),
        None => (NodeState::Stopping, 0),
    };
    hb.send(
        &bus,
        &map,
        &mut log,
        &mut link,
        last_state,
        last_faults,
        rejects.total(),
        core.stats().commands_lost,
    );
    log.flush();
    if let Some(f) = limit_fault {
        tracing::error!("{f}");
    }
    let s = core.stats();
    tracing::info!(
        "plant: stopped after {} samples; commands applied {} (for an older sample {}, largest lag {}), \
            lost {}, duplicate {}, out of order {}, stale {}, implausible {} (held awaiting a second \
            in-order command {}; safe entries by implausible commands {}); actuator outputs clipped at \
            u_max = {}: {}; tau_ca from stamps {} / gateway reports {} (negative {}, implausible {}); holds \
            {}, safe {}, recoveries {}; SYNC taken {} repeated {} implausible {}; frames received {} (other \
            {}); rejected frames {} ({}); tx failures {tx_failed}; interface outages {}",
        s.samples,
        s.commands_applied,
        s.commands_late_sample,
        s.sample_lag_max,
        s.commands_lost,
        s.commands_duplicate,
        s.commands_out_of_order,
        s.commands_stale,
        s.commands_implausible,
        s.commands_unconfirmed,
        s.safe_implausible,
        core.limits().u_max(),
        s.inputs_limited,
        s.delay_from_stamp,
        s.delay_from_report,
        s.delay_negative,
        s.delay_implausible,
        s.hold_entries,
        s.safe_entries,
        s.recoveries,
        s.syncs,
        s.syncs_repeated,
        s.syncs_implausible,
        frames_rx.get() + rejects.error_frames,
        frames_other.get(),
        rejects.total(),
        rejects.summary(),
        link.outages
    );
    result.map(|_| s)
}

/// STATUS when due: safe input → COMMAND_TIMEOUT, rejected frames → BAD_FRAMES,
/// sequence anomalies → SEQ_ANOMALY (plus INTERFACE_DOWN from the link).
fn heartbeat(
    hb: &mut super::heartbeat::Heartbeat,
    bus: &impl Bus,
    map: &IdMap,
    core: &PlantCore,
    rejects: &RejectCounts,
    log: &mut BusLog,
    link: &mut super::link::LinkWatch,
) {
    let state = core.mode().node_state();
    if !hb.due(state) {
        return;
    }
    let mut faults = 0;
    if core.mode() == ActuatorMode::Safe {
        faults |= fault::COMMAND_TIMEOUT;
    }
    if rejects.total() > 0 {
        faults |= fault::BAD_FRAMES;
    }
    if rejects.implausible() > 0 {
        faults |= fault::IMPLAUSIBLE;
    }
    let s = core.stats();
    if s.commands_duplicate + s.commands_out_of_order + s.commands_stale > 0 {
        faults |= fault::SEQ_ANOMALY;
    }
    hb.send(
        bus,
        map,
        log,
        link,
        state,
        faults,
        rejects.total(),
        s.commands_lost,
    );
}
