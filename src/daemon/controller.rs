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
//!
//! Multirate output feedback (`law.kind = "multirate"`, thesis ch.5): the
//! sensor frames are the Λ outputs of each period; the step of period k uses
//! those of period k − 1 (multirate.rs, docs/daemons.md).

#![allow(clippy::needless_range_loop)] // index loops over components read like the protocol

use std::io::{LineWriter, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::can::{
    self, CommandFrame, DelayReport, FrameKind, IdMap, Message, NodeKind, NodeState, RxEvent,
    Sample, SampleAssembler, SampleKind, SensorFdFrame, SensorFrame, SeqClass, SeqTracker,
    SyncFrame, fault,
};
use crate::closedloop::{
    Design, DisturbanceGen, MeasuredDelay, ReferenceGen, TrackingLaw, check_measured_delay,
};
use crate::config::LoopConfig;
use crate::config::daemon::{DelaySource, SafeCommand};
use crate::control::law::{LawSpec, Observation};
use crate::control::model::MAX_STATES;
use crate::rt::{MonoTime, PeriodicTimer};

use super::bus::{Bus, BusLog, loop_ids, open_loop_bus};
use super::common::{RateLimit, StopFlag};
use super::plausibility::{Bounds, Envelope, ErrorRun, Implausible, timing};
use super::reject::RejectCounts;

mod core;
mod decide;
mod multirate;
mod ppc;
mod reception;
mod shell;
mod steplog;

pub use shell::{Controller, ControllerOptions, run};
pub use steplog::{LOG_COLUMNS, StepLog};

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
    /// includes `_future`), `_unconfirmed`, `_late`, `_implausible`, `_bus_off`.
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
    /// Fail-safe entries because the bus went off (also in `failsafe_entries`
    /// when the controller was not fail-safe already).
    pub failsafe_bus_off: u64,
    /// Packets received while the bus is off or not yet confirmed after a
    /// restart: never acted on.
    pub packets_bus_off: u64,
    /// Commands computed while the bus was off: never queued, never sent.
    pub commands_withheld: u64,
    /// Full transmit queue (ENOBUFS/EAGAIN): write attempts that found it
    /// full, pending commands a newer one replaced, pending commands dropped
    /// at a bus-off (never sent).
    pub tx_queue_full: u64,
    pub commands_replaced: u64,
    pub commands_discarded: u64,
    /// Multirate: outputs missing from the stacks of the periods stepped
    /// without them (the law predicted instead of estimating).
    pub outputs_missing: u64,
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
    /// `[playout]`: the (τ_sc, τ_ca) the law compensates, fixed by the
    /// plant's actuation at k h + τ_max (the measured τsc is still logged).
    fixed_tau: Option<(f64, f64)>,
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
    /// The bus is off or not yet confirmed after a restart
    /// ([`crate::can::health::BusHealth::fail_safe`]): fail-safe, packets ignored.
    bus_hold: bool,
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
    /// `law.kind = "multirate"`: the output stacks (multirate.rs).
    multirate: Option<multirate::Multirate>,
    /// `[packetized]`: the horizon sent with each command (ppc.rs).
    ppc: Option<ppc::ControllerPpc>,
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
