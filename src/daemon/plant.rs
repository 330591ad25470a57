//! `dsmc plant`: the plant emulator (sensor + actuator + exact real-time physics).
//!
//! [`PlantCore`] is the whole decision logic without sockets or clocks: exact
//! propagation between events, sampling, command classification (sequence
//! counter), the actuator compensator with the *measured* τca, and the
//! hold → safe state machine. [`Plant`] is the thin shell around it over a
//! [`Bus`]: the absolute-time period loop, CAN I/O, status frames, trace file.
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
//!
//! Multirate output feedback (`law.kind = "multirate"`, thesis ch.5): the
//! plant sends y = C x Λ times per period instead of the state (output.rs).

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

use super::bus::{Bus, BusLog, loop_ids, open_loop_bus};
use super::common::{RateLimit, StopFlag};
use super::plausibility::timing::{self, SyncClock, SyncStep};
use super::plausibility::{Bounds, ErrorRun, Implausible, InOrderRun};
use super::reject::RejectCounts;

mod lead;
mod output;
mod playout;
mod ppc;
mod reception;
mod sampling;
mod shell;

pub use lead::{LeadCalibrator, SampleLead};
pub use ppc::{LATE_MARGIN, PpcCounts};
pub use shell::{Plant, PlantOptions, run};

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
    /// Safe entries because the bus went off (also in `safe_entries` when the
    /// actuator was not safe already).
    pub safe_bus_off: u64,
    /// Commands received while the bus is off or not yet confirmed after a
    /// restart: never applied.
    pub commands_bus_off: u64,
    /// Samples not sent because the bus was off.
    pub samples_withheld: u64,
    /// Multirate: output samples not sent because the thread reached them
    /// after the next sampling instant.
    pub outputs_skipped: u64,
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
    /// state; or, with `[playout]`, later than its instant k h + τ_max.
    Held,
    /// `[playout]`: buffered, applied at plant time `at` = k h + τ_max.
    Scheduled { at: f64 },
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
    /// The bus is off or not yet confirmed after a restart
    /// ([`crate::can::health::BusHealth::fail_safe`]): safe input, commands ignored.
    bus_hold: bool,
    /// The newest sample taken (commands must refer to it or a few before).
    newest_sample: Option<u64>,
    /// SYNC mode: the period count from SYNC counters and RX times.
    sync: SyncClock,
    stats: PlantStats,
    /// `[playout]`: commands held until k h + τ_max (`plant/playout.rs`).
    playout: Option<playout::PlantPlayout>,
    /// The coming sample computed ahead (`plant/sampling.rs`).
    ahead: sampling::Ahead,
    /// `[packetized]`: the newest packet of N inputs (`plant/ppc.rs`).
    ppc: Option<ppc::PlantPpc>,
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
            bus_hold: false,
            newest_sample: None,
            sync: SyncClock::new(pd.max_delta(), h_ns),
            stats: PlantStats::default(),
            playout: playout::PlantPlayout::new(cfg)?,
            ahead: sampling::Ahead::default(),
            ppc: ppc::PlantPpc::new(cfg)?,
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
    /// One sample went out in `frames` frames (the shell counts what it sends).
    pub fn count_sample_sent(&mut self, frames: u64) {
        self.stats.sensor_frames_sent += frames;
    }

    /// A sample not sent: the thread woke a period or more late.
    pub fn count_sample_skipped(&mut self) {
        self.stats.samples_skipped += 1;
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
        self.play_due(t)?;
        self.play_buffered_due(t)?;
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
        self.ahead.from = None;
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
        if self.bus_hold {
            self.stats.commands_bus_off += 1;
            return Ok(CommandOutcome::Held);
        }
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
        if let Err(e) = self.check_packet_entries() {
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
        if self.playout.is_some() {
            return self.schedule_command(cmd, lag, t);
        }
        if self.ppc.is_some() {
            // never sampled ahead (plant/sampling.rs): the state is at most at t
            return self.accept_packet(lag, t, stamp_delay, safe);
        }
        // Sampled ahead: the state is past t already (plant/sampling.rs).
        let retro = self.reach(t)?;
        let u_before = self.u_a;
        let recovered = safe;
        if recovered {
            self.stats.recoveries += 1;
        }
        let tau_ca = self.tau_ca(stamp_delay);
        let alpha_p = self.actuate(f64::from(cmd.u), tau_ca);
        self.last_cmd_t = self.t;
        if let Some(at) = retro {
            self.last_cmd_t = at;
            self.correct_since(at, u_before)?;
        }
        if lag == 0 {
            self.record_command(f64::from(cmd.u), tau_ca, alpha_p);
        } else if self.row.is_some() {
            self.stats.commands_late_sample += 1;
        }
        Ok(CommandOutcome::Applied {
            u_a: self.u_a,
            alpha_p,
            tau_ca,
            recovered,
        })
    }

    /// `u` through the actuator compensator with τca (3.33 and kin): the clipped
    /// result is the new u_a (a non-finite one keeps the last) and the actuator
    /// runs. Every applying path ends here. Returns α′.
    fn actuate(&mut self, u: f64, tau_ca: f64) -> f64 {
        let out = self.act.apply(Some(u), tau_ca);
        if out.u_a.is_finite() {
            let (u_a, limited) = self.limits.clip(out.u_a);
            self.stats.inputs_limited += u64::from(limited);
            self.u_a = u_a;
        }
        self.mode = ActuatorMode::Running;
        self.stats.commands_applied += 1;
        out.alpha
    }

    /// The open trace row takes the first command applied for its own sample.
    fn record_command(&mut self, u: f64, tau_ca: f64, alpha_p: f64) {
        if let Some(row) = self.row.as_mut()
            && !self.row_has_cmd
        {
            row.u = u;
            row.u_a = self.u_a;
            row.tau_ca = tau_ca;
            row.alpha_p = alpha_p;
            row.lost_ca = false;
            self.row_has_cmd = true;
        }
    }

    /// A well-formed command not believed: counted; `implausible_failsafe` of
    /// them in a row while the actuator acts on commands put it in its safe
    /// state at `t`.
    fn implausible(&mut self, why: Implausible, t: f64) -> anyhow::Result<CommandOutcome> {
        self.stats.commands_implausible += 1;
        let acting = matches!(self.mode, ActuatorMode::Running | ActuatorMode::Hold);
        let failsafe = acting && self.run.error();
        if failsafe {
            let (retro, u_before) = (self.reach(t)?, self.u_a);
            self.enter_safe();
            if let Some(at) = retro {
                self.correct_since(at, u_before)?;
            }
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

    /// The bus went off at plant time `t`: the safe input from then on (if
    /// not safe already), and every command is ignored until [`bus_back`](Self::bus_back).
    pub fn bus_off(&mut self, t: f64) -> anyhow::Result<()> {
        if self.bus_hold {
            return Ok(());
        }
        self.bus_hold = true;
        self.stats.safe_bus_off += 1;
        if self.mode != ActuatorMode::Safe {
            let retro = match self.ahead.from {
                Some(_) => self.reach(t)?,
                None => self.advance_to(t.max(self.t)).map(|_| None)?,
            };
            let u_before = self.u_a;
            self.enter_safe();
            if let Some(at) = retro {
                self.correct_since(at, u_before)?;
            }
        }
        Ok(())
    }

    /// The bus is trusted again (restart confirmed): two consecutive in-order
    /// commands resume, as after any safe state.
    pub fn bus_back(&mut self) {
        self.bus_hold = false;
        self.confirm.reset();
    }

    /// Whether the bus holds the actuator in its safe state.
    pub fn bus_held(&self) -> bool {
        self.bus_hold
    }

    /// A sample not sent because the bus is off.
    pub fn count_sample_withheld(&mut self) {
        self.stats.samples_withheld += 1;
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
