//! `dsmc controller`: reads sensor frames, measures τsc, runs the configured
//! law (the same [`SmcLaw`](crate::control::law::SmcLaw) the simulator runs)
//! and sends commands.
//!
//! [`ControllerCore`] holds every decision without sockets or clocks: packet
//! classification (per-component [`SeqTracker`]), reassembly
//! ([`SampleAssembler`], ch.7), the delay measurement (timestamp, gateway
//! report or SYNC), loss deadlines, the fail-safe state machine and the law
//! step. Times are CLOCK_REALTIME ns (the kernel's CAN RX clock). [`run`] is
//! the shell: socket, timers, CSV log, status frames.
//!
//! # Sample timeline
//! The controller numbers samples k with k ≡ sequence counter (mod 256): when
//! it starts within 256 periods of the plant, its k equals the plant's. The
//! sample instant of k is extrapolated from the newest received stamp,
//! t(k) = t(k₀) + (k − k₀)·h. Thesis Assumption 1 (τ < h) gives the loss
//! deadline: sample k not complete by t(k) + h is stepped as it is
//! (multi-packet: per-packet hold; otherwise lost = true, the law holds) and
//! its packets arriving later are counted late and never acted on.
//! After `failsafe_periods` consecutive periods without any packet the
//! controller sends the safe command every period until samples return, then
//! resets the law (its history is stale) and resumes. Samples "return" only
//! as [`RECOVER_SAMPLES`] consecutive in-order fresh samples: one replayed
//! frame, whose 20-bit stamp looks fresh again at every 2^20 µs wrap, cannot
//! end the fail-safe (issue 7). A stamp later than its reception (beyond
//! [`FUTURE_TOLERANCE_NS`]) is rejected in every mode.
//!
//! Plausibility (issue 18, [`super::plausibility`]): while running, a sample
//! counts only if its counter is within `max_delta_counter` of the newest,
//! its period has begun by its RX time, its stamp falls in that period, and
//! its state is inside `limits.x_max` and the physics envelope from the
//! previous sample; `implausible_failsafe` rejections in a row enter the
//! fail-safe. Commands are clipped to `limits.u_max`.

#![allow(clippy::needless_range_loop)] // index loops over components read like the protocol

use std::io::{LineWriter, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::can::{
    self, CommandFrame, DelayReport, FrameKind, IdMap, Message, NodeKind, NodeState, RxEvent,
    Sample, SampleAssembler, SampleKind, SensorFdFrame, SensorFrame, SeqClass, SeqTracker,
    SyncFrame, WireError, fault,
};
use crate::closedloop::{
    Design, DisturbanceGen, MeasuredDelay, ReferenceGen, TrackingLaw, check_measured_delay,
};
use crate::config::LoopConfig;
use crate::config::daemon::{DelaySource, SafeCommand};
use crate::control::law::{LawSpec, Observation};
use crate::control::model::MAX_STATES;
use crate::rt::{MonoTime, PeriodicTimer};

use super::bus::{Bus, BusLog, BusRole, loop_ids, open_bus};
use super::common::{RateLimit, StopFlag};
use super::plausibility::{Bounds, Envelope, ErrorRun, Implausible, timing};

/// Consecutive in-order fresh samples (counter + 1, stamp + h ± h/2 each)
/// that end the fail-safe; the loop resumes on the last of them. One is not
/// enough: a replayed sample looks fresh at every multiple of the stamp wrap.
pub const RECOVER_SAMPLES: u32 = 2;

/// How far a sample stamp may lie after its kernel RX time (same host, one
/// CLOCK_REALTIME: only by the µs truncation). Later stamps are rejected
/// (`packets_future`): a replay at a multiple of the 2^20 µs wrap unwraps to
/// such a stamp. With `delay_source` `sync` or `gateway-report` (clocks need
/// not be synchronised) the tolerance is one period h instead.
pub const FUTURE_TOLERANCE_NS: i64 = 2_000_000;

/// Rejected frames, counted by kind (issue 7: every rejection is counted).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RejectCounts {
    /// ID inside the loop's block but at a reserved offset.
    pub unknown_id: u64,
    /// Wrong data length.
    pub dlc: u64,
    /// NaN / infinite value.
    pub not_finite: u64,
    /// Field out of range, index ≥ count, reserved bits, inconsistent report.
    pub out_of_range: u64,
    /// Classic frame where FD expected or vice versa, remote frames.
    pub format: u64,
    /// CAN error frames.
    pub error_frames: u64,
    /// Valid frame this node does not consume from that sender (e.g. a second
    /// sensor), or a sample whose shape differs from the plant's (count, kind).
    pub unexpected: u64,
    /// A frame on this node's own STATUS identifier: another node uses our ID
    /// (a node never receives its own frames).
    pub id_conflict: u64,
    /// Authenticated mode (`can.auth_key`), by [`AuthError::kind`](crate::can::auth::AuthError::kind):
    /// MAC does not verify (forged, wrong key).
    pub auth_bad_mac: u64,
    /// Freshness not newer than the last accepted (replayed or reordered).
    pub auth_replay: u64,
    /// Freshness outside the window of this clock (an old recording, clock skew).
    pub auth_stale: u64,
    /// Not an authenticated frame: a classic (unsigned) COMMAND, wrong FD length.
    pub auth_format: u64,
    /// MAC verified but the payload is invalid (e.g. NaN u from a key holder).
    pub auth_malformed: u64,
    /// Implausible well-formed frames ([`Implausible::kind`](super::plausibility::Implausible::kind)):
    /// counter more than `max_delta_counter` ahead.
    pub counter_jump: u64,
    /// Command for a sample not taken yet or older than `max_sample_lag`.
    pub sample_ref: u64,
    /// Command outside ±`limits.u_max`.
    pub u_range: u64,
    /// Sample whose counter does not name the period of its stamp.
    pub stamp_period: u64,
    /// Sample whose period had not started by its reception.
    pub sample_ahead: u64,
    /// State component outside ±`limits.x_max`.
    pub x_range: u64,
    /// State outside the physics envelope from the previous sample.
    pub x_jump: u64,
    /// SYNC earlier than its counter step allows.
    pub sync_timing: u64,
}

impl RejectCounts {
    pub fn record(&mut self, e: &WireError) {
        match e {
            WireError::UnknownId { .. } | WireError::BadIdMap { .. } => self.unknown_id += 1,
            WireError::Dlc { .. } => self.dlc += 1,
            WireError::NotFinite { .. } => self.not_finite += 1,
            WireError::OutOfRange { .. }
            | WireError::IndexNotBelowCount { .. }
            | WireError::Reserved { .. }
            | WireError::Inconsistent { .. } => self.out_of_range += 1,
            WireError::Format { .. } | WireError::Remote { .. } => self.format += 1,
            WireError::ErrorFrame { .. } => self.error_frames += 1,
        }
    }
    /// Count an implausible frame by its kind.
    pub fn record_implausible(&mut self, e: &super::plausibility::Implausible) {
        use super::plausibility::Implausible as I;
        match e {
            I::CounterJump { .. } => self.counter_jump += 1,
            I::SampleRef { .. } => self.sample_ref += 1,
            I::CommandRange { .. } => self.u_range += 1,
            I::StampPeriod { .. } => self.stamp_period += 1,
            I::SampleAhead { .. } => self.sample_ahead += 1,
            I::StateRange { .. } => self.x_range += 1,
            I::StateJump { .. } => self.x_jump += 1,
            I::SyncTiming { .. } => self.sync_timing += 1,
        }
    }
    /// Implausible frames of every kind.
    pub fn implausible(&self) -> u64 {
        self.counter_jump
            + self.sample_ref
            + self.u_range
            + self.stamp_period
            + self.sample_ahead
            + self.x_range
            + self.x_jump
            + self.sync_timing
    }
    /// Count a rejected authenticated COMMAND by its kind.
    pub fn record_auth(&mut self, e: &crate::can::auth::AuthError) {
        match e.kind() {
            "bad_mac" => self.auth_bad_mac += 1,
            "replay" => self.auth_replay += 1,
            "stale" => self.auth_stale += 1,
            "malformed" => self.auth_malformed += 1,
            _ => self.auth_format += 1,
        }
    }
    pub fn total(&self) -> u64 {
        self.unknown_id
            + self.dlc
            + self.not_finite
            + self.out_of_range
            + self.format
            + self.error_frames
            + self.unexpected
            + self.id_conflict
            + self.auth_bad_mac
            + self.auth_replay
            + self.auth_stale
            + self.auth_format
            + self.auth_malformed
            + self.implausible()
    }
    /// `kind=count` pairs of the non-zero counters.
    pub fn summary(&self) -> String {
        let v = [
            ("unknown_id", self.unknown_id),
            ("dlc", self.dlc),
            ("not_finite", self.not_finite),
            ("out_of_range", self.out_of_range),
            ("format", self.format),
            ("error_frames", self.error_frames),
            ("unexpected", self.unexpected),
            ("id_conflict", self.id_conflict),
            ("auth_bad_mac", self.auth_bad_mac),
            ("auth_replay", self.auth_replay),
            ("auth_stale", self.auth_stale),
            ("auth_format", self.auth_format),
            ("auth_malformed", self.auth_malformed),
            ("counter_jump", self.counter_jump),
            ("sample_ref", self.sample_ref),
            ("u_range", self.u_range),
            ("stamp_period", self.stamp_period),
            ("sample_ahead", self.sample_ahead),
            ("x_range", self.x_range),
            ("x_jump", self.x_jump),
            ("sync_timing", self.sync_timing),
        ];
        let s: Vec<String> = v
            .iter()
            .filter(|(_, c)| *c > 0)
            .map(|(k, c)| format!("{k}={c}"))
            .collect();
        if s.is_empty() {
            "none".into()
        } else {
            s.join(" ")
        }
    }
}

/// Controller state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum CtlMode {
    /// No sample yet.
    Init,
    Running,
    /// No valid sample for `failsafe_periods`: sending the safe command.
    FailSafe,
}

impl CtlMode {
    pub fn node_state(self) -> NodeState {
        match self {
            CtlMode::Init => NodeState::Init,
            CtlMode::Running => NodeState::Running,
            CtlMode::FailSafe => NodeState::FailSafe,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            CtlMode::Init => "init",
            CtlMode::Running => "running",
            CtlMode::FailSafe => "failsafe",
        }
    }
}

/// What a period's command was computed from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum StepKind {
    /// Every packet of the sample arrived.
    Sample,
    /// Some packets arrived (missing ones held, per the law's model).
    Partial,
    /// No packet arrived by the deadline: the law steps with lost = true.
    Lost,
    /// The safe command.
    FailSafe,
}

impl StepKind {
    pub fn name(self) -> &'static str {
        match self {
            StepKind::Sample => "sample",
            StepKind::Partial => "partial",
            StepKind::Lost => "lost",
            StepKind::FailSafe => "failsafe",
        }
    }
}

/// Where τsc came from this period.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum TauSource {
    /// Kernel RX time − sample stamp.
    Timestamp,
    /// Gateway report for this very sample.
    Report,
    /// The latest gateway report (none yet for this sample).
    ReportLatest,
    /// RX time − time of the SYNC with the sample's counter.
    Sync,
    /// No measurement this period (lost sample, or the configured source had
    /// none yet): the last value.
    Held,
}

impl TauSource {
    pub fn name(self) -> &'static str {
        match self {
            TauSource::Timestamp => "timestamp",
            TauSource::Report => "report",
            TauSource::ReportLatest => "report-latest",
            TauSource::Sync => "sync",
            TauSource::Held => "held",
        }
    }
}

/// One period's decision: the command to send and what it came from.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Step {
    pub k: u64,
    /// Sensor counter of sample k (k mod 256 unless a restarted sensor moved
    /// the counter against the period count): commands carry its low 4 bits.
    pub seq: u8,
    pub kind: StepKind,
    pub mode: CtlMode,
    /// Command value to send.
    pub u: f64,
    pub u_unsat: f64,
    pub s: f64,
    pub alpha: f64,
    pub saturated: bool,
    /// τsc given to the law (s) and its source.
    pub tau_sc: f64,
    pub tau_source: TauSource,
    /// τca given to the law (s).
    pub tau_ca: f64,
    /// Sensor components (frames) of this sample missing.
    pub lost_packets: u32,
    /// Kernel RX time of the packet that completed the sample (0 for deadline steps).
    pub rx_ns: i64,
    /// The law refused the observation: u is the previous command.
    pub law_error: bool,
}

/// Counters of the controller.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct CtlStats {
    /// Sensor packets of the right shape classified; each ends in exactly one
    /// of `packets_used`, `_duplicate`, `_out_of_order`, `_stale` (which
    /// includes `_future`), `_unconfirmed`, `_late`, `_implausible`.
    pub packets: u64,
    /// Packets that went into a sample.
    pub packets_used: u64,
    /// Per-packet classes from the sequence trackers.
    pub packets_duplicate: u64,
    pub packets_out_of_order: u64,
    /// Includes `packets_future`.
    pub packets_stale: u64,
    /// Stamped more than the tolerance after their reception (replayed at a
    /// stamp wrap, or an unsynchronised clock): rejected, also counted stale.
    pub packets_future: u64,
    /// Fresh packets received in fail-safe before [`RECOVER_SAMPLES`]
    /// consecutive samples confirmed the sensor is back: never acted on.
    pub packets_unconfirmed: u64,
    pub packets_lost: u64,
    /// Packets of a sample already decided (arrived after its deadline).
    pub packets_late: u64,
    pub samples_complete: u64,
    pub samples_partial: u64,
    pub samples_lost: u64,
    pub failsafe_periods: u64,
    pub failsafe_entries: u64,
    pub recoveries: u64,
    pub law_errors: u64,
    /// Measured τsc < 0 (clamped to 0) / ≥ 16 h (last value kept).
    pub delay_negative: u64,
    pub delay_implausible: u64,
    /// The configured delay source had no value: the timestamp was used.
    pub delay_fallback: u64,
    pub commands: u64,
    /// Well-formed packets not believed (counted by kind in [`RejectCounts`]):
    /// never acted on.
    pub packets_implausible: u64,
    /// Fail-safe entries caused by `implausible_failsafe` implausible packets
    /// in a row (also in `failsafe_entries`).
    pub failsafe_implausible: u64,
    /// Commands clipped to ±`limits.u_max` before sending.
    pub commands_clipped: u64,
}

/// The controller's per-period logic.
pub struct ControllerCore {
    n: usize,
    h: f64,
    h_ns: i64,
    fd: bool,
    /// The law with the reference's error state and feed-forward.
    law: TrackingLaw,
    /// Law packet p covers components bounds[p]..bounds[p+1].
    bounds: [usize; MAX_STATES + 1],
    packets: usize,
    reference: ReferenceGen,
    delay_source: DelaySource,
    failsafe_periods: u32,
    safe_command: SafeCommand,
    time_triggered: bool,
    /// This controller sends the SYNC frames (a received one is an ID conflict).
    sync_producer: bool,
    trackers: [SeqTracker; MAX_STATES + 1],
    assembler: SampleAssembler,
    pending: Option<(u64, i64)>,
    /// Time-triggered: newest complete/partial sample not yet used.
    ready: Option<(u64, Sample, i64)>,
    newest_k: Option<u64>,
    last_decided: Option<u64>,
    /// (k, stamp ns) of the newest received sample: the time grid.
    base: Option<(u64, i64)>,
    missing: u32,
    mode: CtlMode,
    /// Fail-safe: (seq, stamp ns) of the newest fresh sample and how many
    /// consecutive in-order samples end with it.
    recover: Option<(u8, i64, u32)>,
    /// Largest accepted lead of a stamp over its RX time.
    future_tol_ns: i64,
    /// Core warnings [future stamp, held in fail-safe, implausible], rate
    /// limited on RX time.
    warn: [RateLimit<i64>; 3],
    /// `[limits]`: commands clipped to ±u_max, sensor values within ±x_max.
    limits: Bounds,
    /// What the state can do in m periods (sensor plausibility).
    envelope: Envelope,
    /// The sample counter across the sensor's IDs, with `max_delta_counter`.
    stream: SeqTracker,
    /// Implausible packets in a row → fail-safe.
    run: ErrorRun,
    /// (k, state) of the newest complete sample used: the envelope's start.
    prev_x: Option<(u64, [f64; MAX_STATES])>,
    /// Sensor counter − k (mod 256): 0 unless a restarted sensor's counter
    /// disagreed with the time (the period count follows the time, not it).
    seq_offset: u8,
    last_u: f64,
    tau_sc: f64,
    tau_ca: f64,
    report_sc: [(u8, f64); 16],
    report_sc_valid: u16,
    report_latest: Option<f64>,
    sync_times: [(u8, i64); 16],
    sync_valid: u16,
    stats: CtlStats,
}

impl std::fmt::Debug for ControllerCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControllerCore")
            .field("mode", &self.mode)
            .field("last_decided", &self.last_decided)
            .finish_non_exhaustive()
    }
}

impl ControllerCore {
    /// Build from a validated config (law, design, reference, `[controller]`).
    pub fn new(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<ControllerCore> {
        if let LawSpec::Multirate { .. } = cfg.law {
            return Err(super::error::DaemonError::Config(
                "law.kind = \"multirate\" needs output samples between periods; the daemons carry full-state \
                    samples only (use `dsmc sim`)".into(),
            )
            .into());
        }
        let design = Design::new(cfg)?;
        let n = design.plant.n();
        let h = cfg.timing.h;
        let law = TrackingLaw::new(&design, cfg.build_law(&design.law_context())?);
        let mut bounds = [0usize; MAX_STATES + 1];
        let mut packets = 1;
        bounds[1] = n;
        if let LawSpec::MultiPacket { packets: sizes, .. } = &cfg.law {
            packets = sizes.len();
            for (i, s) in sizes.iter().enumerate() {
                bounds[i + 1] = bounds[i] + s;
            }
        }
        let reference = ReferenceGen::new(&cfg.reference, base)?;
        let ca = cfg
            .network
            .ca
            .build(cfg.sim.seed, crate::net::STREAM_CA, "network.ca")?;
        let tau_ca = ca
            .delay
            .mean()
            .filter(|m| m.is_finite() && *m >= 0.0 && *m < 16.0 * h)
            .unwrap_or(0.0);
        let ctl = &cfg.controller;
        let w = ctl.seq_window;
        let h_ns = (h * 1e9).round() as i64;
        let future_tol_ns = if ctl.delay_source == DelaySource::Timestamp {
            FUTURE_TOLERANCE_NS
        } else {
            h_ns.max(FUTURE_TOLERANCE_NS)
        };
        let limits = Bounds::new(cfg, n);
        let d_max = DisturbanceGen::new(&cfg.disturbance, h, cfg.sim.seed, base)?.bound();
        let envelope = Envelope::new(
            &design.sim_plant,
            h,
            limits.u_max(),
            d_max,
            ctl.state_jump_margin,
        )
        .context("physics envelope of the sensor plausibility check")?;
        Ok(ControllerCore {
            n,
            h,
            h_ns,
            fd: cfg.can.fd,
            law,
            bounds,
            packets,
            reference,
            delay_source: ctl.delay_source,
            failsafe_periods: ctl.failsafe_periods,
            safe_command: ctl.safe_command,
            time_triggered: ctl.time_triggered,
            sync_producer: ctl.sync_producer,
            trackers: std::array::from_fn(|_| SeqTracker::new(w)),
            assembler: SampleAssembler::new(),
            pending: None,
            ready: None,
            newest_k: None,
            last_decided: None,
            base: None,
            missing: 0,
            mode: CtlMode::Init,
            recover: None,
            future_tol_ns,
            warn: std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1))),
            limits,
            envelope,
            stream: SeqTracker::with_max_delta(128, ctl.max_delta()),
            run: ErrorRun::new(ctl.implausible_failsafe),
            prev_x: None,
            seq_offset: 0,
            last_u: 0.0,
            tau_sc: 0.0,
            tau_ca,
            report_sc: [(0, 0.0); 16],
            report_sc_valid: 0,
            report_latest: None,
            sync_times: [(0, 0); 16],
            sync_valid: 0,
            stats: CtlStats::default(),
        })
    }

    pub fn mode(&self) -> CtlMode {
        self.mode
    }
    pub fn stats(&self) -> CtlStats {
        self.stats
    }
    pub fn h(&self) -> f64 {
        self.h
    }
    pub fn n(&self) -> usize {
        self.n
    }
    /// τca the law is given (configured mean until a gateway report arrives).
    pub fn tau_ca(&self) -> f64 {
        self.tau_ca
    }
    /// The command sent on a clean stop / in fail-safe.
    pub fn safe_u(&self) -> f64 {
        match self.safe_command {
            SafeCommand::Zero => 0.0,
            SafeCommand::Hold => self.last_u,
        }
    }
    /// Sequence-tracker counts summed over the components.
    pub fn seq_counts(&self) -> can::SeqCounts {
        let mut c = can::SeqCounts::default();
        for t in &self.trackers {
            let s = t.counts();
            c.in_order += s.in_order;
            c.gaps += s.gaps;
            c.lost += s.lost;
            c.late += s.late;
            c.duplicate += s.duplicate;
            c.stale += s.stale;
        }
        c
    }

    /// Sample instant of k on the newest time grid (realtime ns).
    fn t_of(&self, k: u64) -> Option<i64> {
        self.base
            .map(|(k0, t0)| t0 + (k as i64 - k0 as i64) * self.h_ns)
    }

    /// When the next undecided sample is due at the latest (event-driven mode).
    pub fn next_deadline(&self) -> Option<i64> {
        if self.time_triggered || self.mode == CtlMode::Init {
            return None;
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        self.t_of(k).map(|t| t + self.h_ns)
    }

    /// k of a packet and the counter offset it implies. Normally k ≡ seq −
    /// offset (mod 256), the one nearest the period its stamp falls in on the
    /// current time grid (robust to silences longer than 128 periods); without
    /// a grid, the one nearest the newest k. In fail-safe a counter that
    /// disagrees with its stamp's period by more than 2 is a restarted sensor:
    /// its k is the period of its stamp (the caller counts it late if that
    /// period is decided already) and the offset becomes its counter − k, so
    /// that no counter value can move the period count away from the time.
    fn unwrap_k(&self, seq: u8, stamp_ns: i64) -> (u64, u8) {
        let c = seq.wrapping_sub(self.seq_offset);
        let near = |est: i64| -> u64 {
            let d = c.wrapping_sub(est as u8) as i8;
            (est + i64::from(d)).max(0) as u64
        };
        let k_time = self.base.map(|b| timing::period_of(b, self.h_ns, stamp_ns));
        let on_grid = match (k_time, self.newest_k) {
            (Some(kt), _) => near(kt),
            (None, Some(nk)) => near(nk as i64),
            (None, None) => u64::from(c),
        };
        if self.mode == CtlMode::FailSafe
            && let Some(kt) = k_time
            && (on_grid as i64 - kt).abs() > 2
        {
            let k = kt.max(0) as u64;
            return (k, seq.wrapping_sub(k as u8));
        }
        // The same sensor (possibly only late: the caller counts it).
        (on_grid, self.seq_offset)
    }

    /// Deadline steps due at `now_ns` (call until it returns None).
    pub fn poll_deadline(&mut self, now_ns: i64) -> Option<Step> {
        let due = self.next_deadline()?;
        if now_ns < due {
            return None;
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        if let Some((pk, _)) = self.pending
            && pk == k
            && let Some(s) = self.assembler.take()
        {
            let rx = self.pending_rx(k, due);
            self.pending = None;
            return Some(self.decide(k, Some(&s), rx));
        }
        Some(self.decide(k, None, 0))
    }

    fn pending_rx(&self, _k: u64, fallback: i64) -> i64 {
        self.pending.map_or(fallback, |(_, rx)| rx)
    }

    /// Time-triggered mode: one step per local tick at `now_ns`.
    pub fn on_tick(&mut self, _now_ns: i64) -> Option<Step> {
        if !self.time_triggered || self.mode == CtlMode::Init {
            return None;
        }
        if let Some((k, s, rx)) = self.ready.take() {
            return Some(self.decide(k, Some(&s), rx));
        }
        if let Some((k, rx)) = self.pending
            && let Some(s) = self.assembler.take()
        {
            self.pending = None;
            return Some(self.decide(k, Some(&s), rx));
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        Some(self.decide(k, None, 0))
    }

    /// A gateway delay report.
    pub fn on_report(&mut self, r: &DelayReport) {
        let Some(d) = r.delay_us else { return };
        let d = f64::from(d) * 1e-6;
        match r.frame {
            FrameKind::Sensor(_) | FrameKind::SensorFd => {
                let i = usize::from(r.frame_seq & 0x0F);
                self.report_sc[i] = (r.frame_seq, d);
                self.report_sc_valid |= 1 << i;
                self.report_latest = Some(d);
            }
            FrameKind::Command(_) if d < 16.0 * self.h => self.tau_ca = d,
            _ => {}
        }
    }

    /// A SYNC frame seen (received, or sent by us) at `t_ns`.
    pub fn on_sync(&mut self, s: &SyncFrame, t_ns: i64) {
        let i = usize::from(s.counter & 0x0F);
        self.sync_times[i] = (s.counter, t_ns);
        self.sync_valid |= 1 << i;
    }

    /// A decoded frame received at `rx_ns`: the steps it triggers (at most
    /// two: an older partial sample it supersedes, and its own).
    pub fn on_message(
        &mut self,
        msg: &Message,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> [Option<Step>; 2] {
        match msg {
            Message::Sensor(p) => self.on_sensor(p, rx_ns, rejects),
            Message::SensorFd(p) => [self.on_sensor_fd(p, rx_ns, rejects), None],
            Message::DelayReport(r) => {
                self.on_report(r);
                [None, None]
            }
            Message::Sync(s) => {
                if self.sync_producer {
                    // We send the loop's SYNC and never receive our own
                    // frames: another node uses our ID (it must not move the
                    // SYNC-relative delay measurement).
                    rejects.id_conflict += 1;
                } else {
                    self.on_sync(s, rx_ns);
                }
                [None, None]
            }
            Message::Status(st) => {
                if st.node == NodeKind::Controller {
                    rejects.id_conflict += 1;
                }
                [None, None]
            }
            Message::Command(_) => {
                // Another controller on this loop's IDs.
                rejects.unexpected += 1;
                [None, None]
            }
        }
    }

    /// Classify one sensor packet (its state components `values`): the k it
    /// belongs to when it is fresh, in order and plausible; None otherwise
    /// (counted). A packet rejected as implausible changes no tracker, grid
    /// or counter state: one forged frame cannot become the reference that
    /// the real sensor is measured against.
    fn classify(
        &mut self,
        slot: usize,
        seq: u8,
        t_us: u32,
        rx_ns: i64,
        values: &[(usize, f32)],
        rejects: &mut RejectCounts,
    ) -> Option<u64> {
        self.stats.packets += 1;
        let stamp_ns = can::unwrap_stamp_ns(t_us, rx_ns);
        if stamp_ns - rx_ns > self.future_tol_ns {
            // Stamped after its reception: not a sample of our clock, e.g. an old
            // frame replayed at a multiple of the 2^20 µs stamp wrap.
            self.stats.packets_future += 1;
            self.stats.packets_stale += 1;
            if let Some(n) = self.warn[0].ready(rx_ns) {
                tracing::warn!(
                    "controller: sensor packet seq {seq} stamped {:.1} ms after its reception rejected \
                        (replayed?); {n} similar suppressed",
                    (stamp_ns - rx_ns) as f64 * 1e-6
                );
            }
            return None;
        }
        if self.mode != CtlMode::Running && rx_ns - stamp_ns >= self.h_ns {
            // Starting or recovering: a packet older than h (Assumption 1) is a
            // leftover, not the start of a fresh sample stream.
            self.stats.packets_late += 1;
            return None;
        }
        // A state no plant inside its bounds can have, in every mode.
        if let Some(e) = values
            .iter()
            .find_map(|&(i, v)| self.limits.check_component(i, v).err())
        {
            self.implausible(e, seq, rx_ns, rejects);
            return None;
        }
        if self.mode == CtlMode::FailSafe && !self.confirms_recovery(seq, stamp_ns, rx_ns) {
            return None;
        }
        if self.mode == CtlMode::Running
            && let SeqClass::Jump { ahead } = self.stream.classify(seq)
        {
            self.implausible(Implausible::CounterJump { ahead }, seq, rx_ns, rejects);
            return None;
        }
        match self.trackers[slot].classify(seq) {
            SeqClass::First | SeqClass::InOrder | SeqClass::Gap { .. } => {}
            _ => {
                match self.trackers[slot].observe(seq) {
                    SeqClass::Duplicate => self.stats.packets_duplicate += 1,
                    SeqClass::Late { .. } => self.stats.packets_out_of_order += 1,
                    _ => self.stats.packets_stale += 1,
                }
                return None;
            }
        }
        let (k, offset) = self.unwrap_k(seq, stamp_ns);
        if self.last_decided.is_some_and(|l| k <= l) {
            // Its deadline passed: decided already (lost/partial), never twice.
            self.trackers[slot].observe(seq);
            self.stats.packets_late += 1;
            return None;
        }
        if self.mode == CtlMode::Running {
            // Its period must have begun by its RX time, its counter must name
            // the period its stamp falls in ...
            if let Some(base) = self.base
                && let Err(e) =
                    timing::check_taken_by(k, base, self.h_ns, rx_ns, self.future_tol_ns)
                        .and_then(|_| timing::check_stamp_period(k, base, self.h_ns, stamp_ns))
            {
                self.implausible(e, seq, rx_ns, rejects);
                return None;
            }
            // ... and its state be reachable from the previous sample.
            if let Some((kp, xp)) = self.prev_x
                && let Some(e) = values
                    .iter()
                    .find_map(|&(i, v)| self.envelope.check(i, v, &xp, k.saturating_sub(kp)).err())
            {
                self.implausible(e, seq, rx_ns, rejects);
                return None;
            }
        }
        if let SeqClass::Gap { lost } = self.trackers[slot].observe(seq) {
            self.stats.packets_lost += u64::from(lost);
        }
        if self.stream.classify(seq).is_new() {
            self.stream.observe(seq);
        }
        self.run.ok();
        self.stats.packets_used += 1;
        self.seq_offset = offset;
        if self.newest_k.is_none_or(|nk| k > nk) || self.mode == CtlMode::FailSafe {
            self.newest_k = Some(k);
        }
        Some(k)
    }

    /// A well-formed packet not believed: counted by kind, warned about at most
    /// once a second; `implausible_failsafe` of them in a row while running
    /// put the controller in fail-safe.
    fn implausible(&mut self, e: Implausible, seq: u8, rx_ns: i64, rejects: &mut RejectCounts) {
        rejects.record_implausible(&e);
        self.stats.packets_implausible += 1;
        if let Some(n) = self.warn[2].ready(rx_ns) {
            tracing::warn!(
                "controller: sensor packet seq {seq} rejected as implausible ({}): {e}; {n} similar \
                    suppressed",
                e.kind()
            );
        }
        if self.mode == CtlMode::Running && self.run.error() {
            self.stats.failsafe_implausible += 1;
            self.enter_failsafe();
        }
    }

    /// Fail-safe from now on: the counters, the partial sample and the
    /// envelope's start are forgotten (a restarted sensor counts from 0 again).
    fn enter_failsafe(&mut self) {
        self.mode = CtlMode::FailSafe;
        self.stats.failsafe_entries += 1;
        for t in &mut self.trackers {
            t.reset();
        }
        self.stream.reset();
        self.recover = None;
        self.assembler.take();
        self.pending = None;
        self.ready = None;
        self.prev_x = None;
    }

    /// Fail-safe: whether this fresh packet belongs to the [`RECOVER_SAMPLES`]-th
    /// of consecutive in-order samples (counter + 1 and stamp + h ± h/2 each).
    /// Earlier ones are held: counted, never acted on, not seen by the
    /// sequence trackers (a replayed counter must not make a restarted
    /// sensor's counters look old).
    fn confirms_recovery(&mut self, seq: u8, stamp_ns: i64, rx_ns: i64) -> bool {
        let tol = self.h_ns / 2;
        let run = match self.recover {
            // another packet (component) of the same sample
            Some((s, t, n)) if s == seq && (stamp_ns - t).abs() <= tol => n,
            Some((s, t, n))
                if seq == s.wrapping_add(1) && (stamp_ns - t - self.h_ns).abs() <= tol =>
            {
                n.saturating_add(1)
            }
            _ => 1,
        };
        self.recover = Some((seq, stamp_ns, run));
        if run >= RECOVER_SAMPLES {
            return true;
        }
        self.stats.packets_unconfirmed += 1;
        if let Some(n) = self.warn[1].ready(rx_ns) {
            tracing::info!(
                "controller: fail-safe: sensor packet seq {seq} held until {RECOVER_SAMPLES} consecutive \
                    in-order samples confirm the sensor is back; {n} similar suppressed"
            );
        }
        false
    }

    /// A classic sensor packet.
    pub fn on_sensor(
        &mut self,
        p: &SensorFrame,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> [Option<Step>; 2] {
        if self.fd || usize::from(p.count) != self.n || p.kind != SampleKind::State {
            rejects.unexpected += 1;
            return [None, None];
        }
        let values = [(usize::from(p.index), p.value)];
        let Some(k) = self.classify(usize::from(p.index), p.seq, p.t_us, rx_ns, &values, rejects)
        else {
            return [None, None];
        };
        self.rebase(k, p.t_us, rx_ns);
        let mut out = [None, None];
        match self.assembler.push(p) {
            can::Assembly::Partial => self.pending = Some((k, rx_ns)),
            can::Assembly::Complete(s) => {
                self.pending = None;
                out[1] = self.complete(k, s, rx_ns);
            }
            can::Assembly::Superseded(old) => {
                let (ok, _) = self.unwrap_k(old.seq, can::unwrap_stamp_ns(old.t_us, rx_ns));
                let old_rx = self.pending_rx(ok, rx_ns);
                self.pending = Some((k, rx_ns));
                if self.last_decided.is_none_or(|l| ok > l) {
                    out[0] = self.complete(ok, old, old_rx);
                }
            }
            can::Assembly::Ignored => {}
        }
        out
    }

    /// A CAN FD sensor frame (the whole sample).
    pub fn on_sensor_fd(
        &mut self,
        p: &SensorFdFrame,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> Option<Step> {
        if !self.fd || usize::from(p.count) != self.n || p.kind != SampleKind::State {
            rejects.unexpected += 1;
            return None;
        }
        let mut values = [(0usize, 0f32); MAX_STATES];
        for (i, v) in values.iter_mut().enumerate() {
            *v = (i, p.values[i]);
        }
        let values = &values[..usize::from(p.count).min(MAX_STATES)];
        let k = self.classify(MAX_STATES, p.seq, p.t_us, rx_ns, values, rejects)?;
        self.rebase(k, p.t_us, rx_ns);
        let have = if p.count >= 8 {
            0xFF
        } else {
            (1u8 << p.count) - 1
        };
        let s = Sample {
            seq: p.seq,
            count: p.count,
            kind: p.kind,
            t_us: p.t_us,
            values: p.values,
            have,
        };
        self.complete(k, s, rx_ns)
    }

    fn rebase(&mut self, k: u64, t_us: u32, rx_ns: i64) {
        if self.base.is_none_or(|(k0, _)| k >= k0) || self.mode == CtlMode::FailSafe {
            self.base = Some((k, can::unwrap_stamp_ns(t_us, rx_ns)));
        }
        if self.mode == CtlMode::Init {
            // First sample: decisions start here.
            self.last_decided = k.checked_sub(1);
            self.mode = CtlMode::Running;
        } else if self.mode == CtlMode::FailSafe {
            // Samples are back: the periods in between are not stepped one by one.
            self.last_decided = k.checked_sub(1).max(self.last_decided);
            self.missing = 0;
        }
    }

    fn complete(&mut self, k: u64, s: Sample, rx_ns: i64) -> Option<Step> {
        if self.time_triggered {
            self.ready = Some((k, s, rx_ns));
            return None;
        }
        Some(self.decide(k, Some(&s), rx_ns))
    }

    fn measure_tau(&mut self, s: &Sample, rx_ns: i64) -> (f64, TauSource) {
        let stamp = can::stamp_delay_ns(s.t_us, rx_ns) as f64 * 1e-9;
        let (raw, src) = match self.delay_source {
            DelaySource::Timestamp => (stamp, TauSource::Timestamp),
            DelaySource::GatewayReport => {
                let i = usize::from(s.seq & 0x0F);
                if self.report_sc_valid & (1 << i) != 0 && self.report_sc[i].0 == s.seq {
                    (self.report_sc[i].1, TauSource::Report)
                } else if let Some(d) = self.report_latest {
                    (d, TauSource::ReportLatest)
                } else {
                    self.stats.delay_fallback += 1;
                    (stamp, TauSource::Timestamp)
                }
            }
            DelaySource::Sync => {
                let i = usize::from(s.seq & 0x0F);
                if self.sync_valid & (1 << i) != 0 && self.sync_times[i].0 == s.seq {
                    (
                        (rx_ns - self.sync_times[i].1) as f64 * 1e-9,
                        TauSource::Sync,
                    )
                } else {
                    self.stats.delay_fallback += 1;
                    (stamp, TauSource::Timestamp)
                }
            }
        };
        match check_measured_delay(raw, self.h) {
            MeasuredDelay::Valid(v) => (v, src),
            MeasuredDelay::Negative => {
                self.stats.delay_negative += 1;
                (0.0, src)
            }
            MeasuredDelay::Implausible => {
                self.stats.delay_implausible += 1;
                (self.tau_sc, TauSource::Held)
            }
        }
    }

    /// Decide period k from what arrived of its sample (None: nothing).
    fn decide(&mut self, k: u64, s: Option<&Sample>, rx_ns: i64) -> Step {
        self.last_decided = Some(k);
        let got_any = s.is_some_and(|s| s.have != 0);
        let mut step = Step {
            k,
            seq: (k as u8).wrapping_add(self.seq_offset),
            kind: StepKind::Lost,
            mode: self.mode,
            u: self.last_u,
            u_unsat: f64::NAN,
            s: f64::NAN,
            alpha: f64::NAN,
            saturated: false,
            tau_sc: self.tau_sc,
            tau_source: TauSource::Held,
            tau_ca: self.tau_ca,
            lost_packets: self.n as u32,
            rx_ns,
            law_error: false,
        };
        if !got_any {
            self.missing = self.missing.saturating_add(1);
            self.stats.samples_lost += 1;
            if self.mode == CtlMode::FailSafe || self.missing >= self.failsafe_periods {
                if self.mode != CtlMode::FailSafe {
                    self.enter_failsafe();
                }
                self.stats.failsafe_periods += 1;
                step.kind = StepKind::FailSafe;
                step.mode = self.mode;
                step.u = self.safe_u();
                self.last_u = step.u;
                return step;
            }
        } else {
            self.missing = 0;
            if self.mode == CtlMode::FailSafe {
                self.mode = CtlMode::Running;
                self.stats.recoveries += 1;
                self.law.reset();
            }
        }
        step.mode = self.mode;
        // Observation: error state x − x_ref r(kh), lost flags per law packet.
        let t = k as f64 * self.h;
        let r = self.reference.at(t);
        let mut x = [0.0; MAX_STATES];
        let mut lost = [true; MAX_STATES];
        let mut lost_packets = self.n as u32;
        if let Some(s) = s.filter(|s| s.have != 0) {
            lost_packets = 0;
            for i in 0..self.n {
                if s.have & (1 << i) != 0 {
                    x[i] = self.law.error(i, f64::from(s.values[i]), r);
                } else {
                    lost_packets += 1;
                }
            }
            for p in 0..self.packets {
                lost[p] = (self.bounds[p]..self.bounds[p + 1]).any(|i| s.have & (1 << i) == 0);
            }
            if self.packets == 1 && lost[0] {
                x = [0.0; MAX_STATES];
            }
            if s.is_complete() {
                step.kind = StepKind::Sample;
                self.stats.samples_complete += 1;
                let mut xs = [0.0; MAX_STATES];
                for i in 0..self.n {
                    xs[i] = f64::from(s.values[i]);
                }
                self.prev_x = Some((k, xs));
            } else {
                step.kind = StepKind::Partial;
                self.stats.samples_partial += 1;
            }
            let (tau, src) = self.measure_tau(s, rx_ns);
            self.tau_sc = tau;
            step.tau_sc = tau;
            step.tau_source = src;
        }
        step.lost_packets = lost_packets;
        let obs = Observation {
            k,
            x: &x[..self.n],
            u_prev: None,
            tau_sc: self.tau_sc,
            tau_ca: self.tau_ca,
            lost: &lost[..self.packets],
        };
        match self.law.step(&obs, r) {
            Ok(o) => {
                step.u = o.u;
                step.u_unsat = o.u_unsat;
                step.s = o.s;
                step.alpha = o.alpha;
                step.saturated = o.saturated;
            }
            Err(e) => {
                self.stats.law_errors += 1;
                step.law_error = true;
                tracing::debug!("law refused period {k}: {e}");
                if matches!(e, crate::control::law::LawError::NonFiniteOutput { .. }) {
                    self.law.reset();
                }
            }
        }
        if !step.u.is_finite() {
            step.u = self.last_u;
            step.law_error = true;
        }
        // The actuator's range (`limits.u_max`): the plant rejects anything beyond.
        let (u, clipped) = self.limits.clip(step.u);
        if clipped {
            step.u = u;
            step.saturated = true;
            self.stats.commands_clipped += 1;
        }
        self.last_u = step.u;
        step
    }
}

/// Options of [`run`] beyond the config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct ControllerOptions {
    pub duration: Option<Duration>,
    /// Per-period CSV (overrides `controller.log_csv`).
    pub log_csv: Option<String>,
    pub summary_every: Duration,
}

/// Columns of the controller's per-period CSV log.
pub const LOG_COLUMNS: &[&str] = &[
    "k",
    "seq",
    "t",
    "kind",
    "mode",
    "tau_sc",
    "tau_source",
    "tau_ca",
    "alpha",
    "s",
    "u",
    "u_unsat",
    "saturated",
    "lost_packets",
    "compute_us",
    "cmd_seq",
    "packets",
    "duplicate",
    "out_of_order",
    "stale",
    "late",
    "gap_lost",
    "samples_lost",
    "failsafe_entries",
    "rejected",
];

/// Per-period CSV writer (line-buffered: complete rows survive a crash).
pub struct StepLog<W: Write> {
    w: W,
    h: f64,
}

impl<W: Write> StepLog<W> {
    /// Header first; `h` turns k into the `t` column (k·h).
    pub fn new(mut w: W, h: f64) -> std::io::Result<Self> {
        writeln!(w, "{}", LOG_COLUMNS.join(","))?;
        Ok(StepLog { w, h })
    }
    pub fn write(
        &mut self,
        st: &Step,
        compute_us: f64,
        cmd_seq: u8,
        c: &CtlStats,
        rejected: u64,
    ) -> std::io::Result<()> {
        writeln!(
            self.w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            st.k,
            st.seq,
            st.k as f64 * self.h,
            st.kind.name(),
            st.mode.name(),
            st.tau_sc,
            st.tau_source.name(),
            st.tau_ca,
            st.alpha,
            st.s,
            st.u,
            st.u_unsat,
            u8::from(st.saturated),
            st.lost_packets,
            compute_us,
            cmd_seq,
            c.packets,
            c.packets_duplicate,
            c.packets_out_of_order,
            c.packets_stale,
            c.packets_late,
            c.packets_lost,
            c.samples_lost,
            c.failsafe_entries,
            rejected
        )
    }
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }
}

/// Run the controller until `stop` or the duration ends.
pub fn run(
    cfg: &LoopConfig,
    base: Option<&Path>,
    opts: &ControllerOptions,
    stop: &StopFlag,
) -> anyhow::Result<CtlStats> {
    let mut core = ControllerCore::new(cfg, base)?;
    let h = cfg.timing.h;
    let h_ns = (h * 1e9).round() as u64;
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
    // Authenticated mode: commands are signed CAN FD frames (src/can/auth.rs).
    let mut auth = super::common::load_authenticator(
        cfg,
        base,
        "controller",
        "COMMAND frames are signed 20-byte CAN FD frames",
    )?;
    let csv_path = opts
        .log_csv
        .clone()
        .or_else(|| cfg.controller.log_csv.clone());
    let mut csv = match &csv_path {
        Some(p) => {
            let f = super::common::create_output(Path::new(p), "--log-csv")?;
            Some(StepLog::new(LineWriter::new(f), h).with_context(|| format!("--log-csv {p}"))?)
        }
        None => None,
    };
    let ctl = &cfg.controller;
    tracing::info!(
        "controller: {} on {iface} (base 0x{:03X}), law {} ({}), h = {h} s, tau_sc from {:?}, tau_ca {} s \
            until reported, {}, fail-safe after {} periods -> {:?}{}",
        cfg.title,
        map.base(),
        cfg.law.kind(),
        match &cfg.law {
            LawSpec::MultiPacket { .. } => "per-packet hold (ch.7)",
            LawSpec::RandomDelay { .. } => "loss weighting (ch.6)",
            _ => "hold last sample on loss",
        },
        ctl.delay_source,
        core.tau_ca(),
        if ctl.time_triggered {
            "time-triggered"
        } else {
            "event-driven"
        },
        ctl.failsafe_periods,
        ctl.safe_command,
        if ctl.sync_producer {
            ", SYNC producer"
        } else {
            ""
        },
    );
    if ctl.delay_source == DelaySource::Sync && !ctl.sync_producer {
        tracing::info!(
            "controller: delay_source = sync: tau_sc = sample RX - RX time of the SYNC with the same counter \
                (another node produces SYNC)"
        );
    }

    let mut rejects = RejectCounts::default();
    let mut warn = RateLimit::new(Duration::from_secs(1));
    // Send-side warnings (command not sent / not encodable) and mode changes,
    // each at most once a second with the number suppressed.
    let send_warn = std::cell::RefCell::new(RateLimit::new(Duration::from_secs(1)));
    // [fail-safe entries, recoveries]
    let mut mode_warn: [RateLimit; 2] =
        std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1)));
    // Frames other than sensor packets used (reports, SYNC, other nodes'
    // STATUS): with the packet and reject counters they account for every frame.
    let frames_rx = std::cell::Cell::new(0u64);
    let frames_other = std::cell::Cell::new(0u64);
    let mut summary = RateLimit::new(opts.summary_every.max(Duration::from_millis(100)));
    let _ = summary.ready(Instant::now());
    let mut hb = super::heartbeat::Heartbeat::new(NodeKind::Controller, cfg.can.heartbeat);
    let mut cmd_seq = 0u8;
    let tx_failed = std::cell::Cell::new(0u64);
    // Deadline steps superseded in the same pass (the controller fell behind):
    // the law steps for each, only the newest command goes on the bus.
    let superseded = std::cell::Cell::new(0u64);
    let mut link = super::link::LinkWatch::new("controller");
    let start = MonoTime::now();
    let end = opts.duration.map(|d| start.plus(d));
    let mut timer = PeriodicTimer::starting_at(
        start.plus(Duration::from_nanos(h_ns)),
        Duration::from_nanos(h_ns),
    )?;
    let ticking = ctl.time_triggered || ctl.sync_producer;
    let mut sync_counter = 0u8;

    let mut send_cmd = |core: &mut ControllerCore,
                        log: &mut BusLog,
                        csv: &mut Option<StepLog<LineWriter<std::fs::File>>>,
                        rejects: &RejectCounts,
                        st: &Step,
                        transmit: bool|
     -> anyhow::Result<()> {
        if !transmit {
            superseded.set(superseded.get() + 1);
            if let Some(w) = csv.as_mut() {
                w.write(st, f64::NAN, cmd_seq, &core.stats(), rejects.total())
                    .context("writing --log-csv")?;
            }
            return Ok(());
        }
        let t_ns = can::now_realtime_ns();
        let cmd = CommandFrame {
            seq: cmd_seq,
            index: 0,
            sample_ref: st.seq & 0x0F,
            t_us: can::stamp_us(t_ns),
            u: st.u as f32,
        };
        let mut compute_us = f64::NAN;
        match command_frame(&cmd, &map, auth.as_mut(), t_ns) {
            Ok(f) => match bus.send(&f) {
                Ok(info) => {
                    log.tx(info.t_tx_ns, &f);
                    if st.rx_ns > 0 {
                        compute_us = (info.t_tx_ns - st.rx_ns) as f64 * 1e-3;
                    }
                }
                Err(e) => {
                    tx_failed.set(tx_failed.get() + 1);
                    if e.is_no_can() && !e.is_interface_down() {
                        return Err(super::error::socket_error(e));
                    }
                    if let Some(n) = send_warn.borrow_mut().ready(Instant::now()) {
                        tracing::warn!(
                            "controller: command not sent: {e}; {n} similar warnings suppressed"
                        );
                    }
                }
            },
            Err(e) => {
                if let Some(n) = send_warn.borrow_mut().ready(Instant::now()) {
                    tracing::warn!(
                        "controller: command u = {} not encodable: {e}; {n} similar warnings suppressed",
                        st.u
                    );
                }
            }
        }
        core.stats.commands += 1;
        if let Some(w) = csv.as_mut() {
            w.write(st, compute_us, cmd_seq, &core.stats(), rejects.total())
                .context("writing --log-csv")?;
        }
        cmd_seq = cmd_seq.wrapping_add(1);
        Ok(())
    };

    // One received event: deadlines due by its RX time, then the frame.
    #[allow(clippy::type_complexity)]
    let on_event = |core: &mut ControllerCore,
                    log: &mut BusLog,
                    csv: &mut Option<StepLog<LineWriter<std::fs::File>>>,
                    rejects: &mut RejectCounts,
                    warn: &mut RateLimit,
                    send_cmd: &mut dyn FnMut(
        &mut ControllerCore,
        &mut BusLog,
        &mut Option<StepLog<LineWriter<std::fs::File>>>,
        &RejectCounts,
        &Step,
        bool,
    ) -> anyhow::Result<()>,
                    ev: RxEvent|
     -> anyhow::Result<()> {
        match ev {
            RxEvent::Frame(rx) => {
                log.rx(&RxEvent::Frame(rx));
                frames_rx.set(frames_rx.get() + 1);
                let mut due = None;
                while let Some(st) = core.poll_deadline(rx.t_rx_ns) {
                    if let Some(prev) = due.replace(st) {
                        send_cmd(core, log, csv, rejects, &prev, false)?;
                    }
                }
                if let Some(st) = due {
                    send_cmd(core, log, csv, rejects, &st, true)?;
                }
                match Message::decode_frame(&rx.frame, &map) {
                    Ok(msg) => {
                        if matches!(msg, Message::DelayReport(_))
                            || matches!(msg, Message::Sync(_) if !ctl.sync_producer)
                            || matches!(msg, Message::Status(s) if s.node != NodeKind::Controller)
                        {
                            frames_other.set(frames_other.get() + 1);
                        }
                        for st in core
                            .on_message(&msg, rx.t_rx_ns, rejects)
                            .into_iter()
                            .flatten()
                        {
                            send_cmd(core, log, csv, rejects, &st, true)?;
                        }
                    }
                    Err(e) => {
                        rejects.record(&e);
                        if let Some(s) = warn.ready(Instant::now()) {
                            tracing::warn!(
                                "controller: rejected frame {}: {e}; {s} similar warnings suppressed",
                                rx.frame.candump_body()
                            );
                        }
                    }
                }
            }
            RxEvent::Error(_) => {
                rejects.error_frames += 1;
                frames_rx.set(frames_rx.get() + 1);
                log.rx(&ev);
                if let Some(s) = warn.ready(Instant::now()) {
                    tracing::warn!("controller: CAN error frame on {iface}; {s} suppressed");
                }
            }
        }
        Ok(())
    };

    let result: anyhow::Result<()> = (|| {
        let mut prev_mode = core.mode();
        let mut fs_implausible_seen = 0;
        loop {
            if stop.is_stopped() || end.is_some_and(|e| MonoTime::now() >= e) {
                return Ok(());
            }
            // Frames already queued first (by their RX time), so that a period
            // whose packets sit in our queue is not declared lost by "now".
            while let Some(ev) = link.recv(bus.try_recv(), Duration::from_millis(5))? {
                on_event(
                    &mut core,
                    &mut log,
                    &mut csv,
                    &mut rejects,
                    &mut warn,
                    &mut send_cmd,
                    ev,
                )?;
            }
            let now_ns = can::now_realtime_ns();
            let mut due = None;
            while let Some(st) = core.poll_deadline(now_ns) {
                if let Some(prev) = due.replace(st) {
                    send_cmd(&mut core, &mut log, &mut csv, &rejects, &prev, false)?;
                }
            }
            if let Some(st) = due {
                send_cmd(&mut core, &mut log, &mut csv, &rejects, &st, true)?;
            }
            if ticking && MonoTime::now() >= timer.deadline(timer.next_k()) {
                let tick = timer.wait()?;
                // The counter follows the periods, also those the timer skipped
                // after an overrun: the plant's period count follows the time.
                sync_counter = sync_counter.wrapping_add(tick.missed_periods as u8);
                if ctl.sync_producer {
                    let t_ns = can::now_realtime_ns();
                    let s = SyncFrame {
                        counter: sync_counter,
                        t_us: can::stamp_us(t_ns),
                    };
                    if let Ok(f) = s.encode(&map) {
                        match bus.send(&f) {
                            Ok(info) => {
                                log.tx(info.t_tx_ns, &f);
                                core.on_sync(&s, info.t_tx_ns);
                            }
                            Err(_) => tx_failed.set(tx_failed.get() + 1),
                        }
                    }
                    sync_counter = sync_counter.wrapping_add(1);
                }
                if let Some(st) = core.on_tick(can::now_realtime_ns()) {
                    send_cmd(&mut core, &mut log, &mut csv, &rejects, &st, true)?;
                }
            }
            if core.mode() != prev_mode {
                let s = core.stats();
                match core.mode() {
                    CtlMode::FailSafe => {
                        if let Some(n) = mode_warn[0].ready(Instant::now()) {
                            let why = if s.failsafe_implausible > fs_implausible_seen {
                                format!(
                                    "{} implausible sensor packets in a row",
                                    ctl.implausible_failsafe
                                )
                            } else {
                                format!("no valid sample for {} periods", ctl.failsafe_periods)
                            };
                            tracing::warn!(
                                "controller: {why}: fail-safe, sending {:?} command (entry {}; {n} more \
                                    entries not logged since the last message)",
                                ctl.safe_command,
                                s.failsafe_entries
                            );
                        }
                        fs_implausible_seen = s.failsafe_implausible;
                    }
                    CtlMode::Running if prev_mode == CtlMode::FailSafe => {
                        if let Some(n) = mode_warn[1].ready(Instant::now()) {
                            tracing::info!(
                                "controller: samples back, law reset, loop resumed (recovery {}; {n} more \
                                    recoveries not logged since the last message)",
                                s.recoveries
                            )
                        }
                    }
                    CtlMode::Running => tracing::info!("controller: first sample, loop running"),
                    CtlMode::Init => {}
                }
                prev_mode = core.mode();
            }
            heartbeat(&mut hb, &bus, &map, &core, &rejects, &mut log, &mut link);
            if summary.ready(Instant::now()).is_some() {
                let s = core.stats();
                tracing::info!(
                    "controller: {:?}, tau_sc {:.3} ms, samples complete {} partial {} lost {}; packets dup \
                        {} out-of-order {} late {} stale {} lost {}; fail-safe entries {}; law errors {}; \
                            rejected {} ({})",
                    core.mode(),
                    core.tau_sc * 1e3,
                    s.samples_complete,
                    s.samples_partial,
                    s.samples_lost,
                    s.packets_duplicate,
                    s.packets_out_of_order,
                    s.packets_late,
                    s.packets_stale,
                    s.packets_lost,
                    s.failsafe_entries,
                    s.law_errors,
                    rejects.total(),
                    rejects.summary()
                );
            }
            // Sleep until a frame, the next deadline/tick or heartbeat.
            let mut wait_ns = (hb.every().as_nanos() as u64).min(h_ns) as i64;
            if let Some(d) = core.next_deadline() {
                wait_ns = wait_ns.min(d - can::now_realtime_ns());
            }
            if ticking {
                wait_ns = wait_ns.min(timer.deadline(timer.next_k()).signed_since(MonoTime::now()));
            }
            let wait = Duration::from_nanos(wait_ns.max(0) as u64);
            if let Some(ev) =
                link.recv(bus.recv(Some(wait)), wait.min(Duration::from_millis(20)))?
            {
                on_event(
                    &mut core,
                    &mut log,
                    &mut csv,
                    &mut rejects,
                    &mut warn,
                    &mut send_cmd,
                    ev,
                )?;
            }
        }
    })();
    // Clean stop: the safe command first, then the stopping status.
    let safe = core.safe_u();
    let t_ns = can::now_realtime_ns();
    let k_ref = core
        .last_decided
        .map_or(0, |k| (k as u8).wrapping_add(core.seq_offset) & 0x0F);
    let safe_cmd = CommandFrame {
        seq: cmd_seq,
        index: 0,
        sample_ref: k_ref,
        t_us: can::stamp_us(t_ns),
        u: safe as f32,
    };
    if let Ok(f) = command_frame(&safe_cmd, &map, auth.as_mut(), t_ns)
        && let Ok(info) = bus.send(&f)
    {
        log.tx(info.t_tx_ns, &f);
    }
    let s = core.stats();
    hb.send(
        &bus,
        &map,
        &mut log,
        &mut link,
        NodeState::Stopping,
        0,
        rejects.total(),
        s.samples_lost,
    );
    if let Some(w) = csv.as_mut() {
        let _ = w.flush();
    }
    log.flush();
    tracing::info!(
        "controller: stopped (sent safe command u = {safe}); commands {} (clipped at u_max = {}: {}), \
            samples complete {} partial {} lost {}; packets {} (used {}, dup {}, out-of-order {}, late {}, \
            stale {} of which future-stamped {}, implausible {}, lost {}); fail-safe entries {} (by \
            implausible packets {}), recoveries {} (packets held in fail-safe awaiting a confirming sample \
            {}); law errors {}; frames received {} (other {}); rejected frames {} ({}); tx failures {}; \
            missed deadlines whose command was superseded {}; interface outages {}",
        s.commands,
        core.limits.u_max(),
        s.commands_clipped,
        s.samples_complete,
        s.samples_partial,
        s.samples_lost,
        s.packets,
        s.packets_used,
        s.packets_duplicate,
        s.packets_out_of_order,
        s.packets_late,
        s.packets_stale,
        s.packets_future,
        s.packets_implausible,
        s.packets_lost,
        s.failsafe_entries,
        s.failsafe_implausible,
        s.recoveries,
        s.packets_unconfirmed,
        s.law_errors,
        frames_rx.get(),
        frames_other.get(),
        rejects.total(),
        rejects.summary(),
        tx_failed.get(),
        superseded.get(),
        link.outages
    );
    result.map(|_| s)
}

/// The COMMAND frame for `cmd`: classic, or signed CAN FD in the
/// authenticated mode (`can.auth_key`, src/can/auth.rs).
fn command_frame(
    cmd: &CommandFrame,
    map: &IdMap,
    auth: Option<&mut crate::can::auth::Authenticator>,
    t_ns: i64,
) -> Result<can::WireFrame, crate::can::auth::AuthError> {
    match auth {
        Some(a) => a.sign(cmd, map, t_ns),
        None => cmd.encode(map).map_err(crate::can::auth::AuthError::from),
    }
}

/// STATUS when due: fail-safe → SENSOR_TIMEOUT, rejected frames → BAD_FRAMES,
/// sequence anomalies → SEQ_ANOMALY (plus INTERFACE_DOWN from the link).
fn heartbeat(
    hb: &mut super::heartbeat::Heartbeat,
    bus: &impl Bus,
    map: &IdMap,
    core: &ControllerCore,
    rejects: &RejectCounts,
    log: &mut BusLog,
    link: &mut super::link::LinkWatch,
) {
    let state = core.mode().node_state();
    if !hb.due(state) {
        return;
    }
    let s = core.stats();
    let mut faults = 0;
    if core.mode() == CtlMode::FailSafe {
        faults |= fault::SENSOR_TIMEOUT;
    }
    if rejects.total() > 0 {
        faults |= fault::BAD_FRAMES;
    }
    if rejects.implausible() > 0 {
        faults |= fault::IMPLAUSIBLE;
    }
    if s.packets_duplicate + s.packets_out_of_order + s.packets_stale > 0 {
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
        s.samples_lost,
    );
}
