//! End-to-end plausibility of the loop's own frames (issue 18): what a
//! receiver on classic CAN can check about a well-formed frame it cannot
//! authenticate, in the spirit of the AUTOSAR E2E profiles and of every
//! drive's limits. Pure decisions, no sockets or clocks; the daemon cores
//! ([`ControllerCore`](super::controller::ControllerCore),
//! [`PlantCore`](super::plant::PlantCore)) call them and count the result.
//!
//! * Counter windows ([`SeqTracker::with_max_delta`](crate::can::SeqTracker::with_max_delta)):
//!   a counter more than `max_delta_counter` ahead is an error
//!   ([`Implausible::CounterJump`]), never "new", and changes no state.
//! * Sample index ↔ time ([`timing`]): the plant accepts a command only for a
//!   sample it has taken, at most `plant_daemon.max_sample_lag` periods back;
//!   it advances its SYNC-driven period count only by a counter step its RX
//!   times allow. The controller accepts a sample only if its period has
//!   begun by its RX time and its counter names the period its stamp falls in
//!   on the current time grid (|stamp − t(k)| < h/2), so no frame moves
//!   either period count.
//! * Limits ([`limits`]): commands within ±`limits.u_max` (the controller
//!   clips to it, the plant rejects beyond it and applies at most it); states
//!   within ±`limits.x_max` (the plant's run ends with a fault beyond it, the
//!   controller rejects such a sample).
//! * Physics ([`envelope`]): a sample no input within the limits and no
//!   disturbance within its bound can produce from the previous one does not
//!   reach the law.
//! * Persistence ([`ErrorRun`]): `implausible_failsafe` consecutive
//!   implausible frames with no plausible one between put the node in its
//!   fail-safe; leaving it needs two consecutive in-order frames
//!   ([`InOrderRun`]).

pub mod envelope;
pub mod limits;
pub mod timing;

pub use envelope::Envelope;
pub use limits::{Bounds, LimitFault};

/// Why a well-formed frame was not believed. Each kind has its own counter
/// ([`RejectCounts`](super::reject::RejectCounts)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Implausible {
    /// Counter ahead of the newest by more than the configured maximum step.
    CounterJump { ahead: u8 },
    /// A command referring to a sample not taken yet, or older than the window
    /// (lag in samples, mod 16; none taken yet: 16).
    SampleRef { lag: u8 },
    /// A command outside the actuator's range.
    CommandRange { u: f32 },
    /// A sample whose counter does not name the period its stamp falls in
    /// (`periods_off` = counter's period − stamp's period on the grid).
    StampPeriod { periods_off: i64 },
    /// A sample whose period starts after its reception (beyond the clock
    /// tolerance) on the grid: not taken yet when it arrived.
    SampleAhead { ahead_ns: i64 },
    /// A state component outside its bound.
    StateRange { index: u8, value: f32 },
    /// An output sample y outside what a state within the bounds gives.
    OutputRange { value: f32, bound: f64 },
    /// A state component outside the physics envelope around the prediction
    /// from the previous sample.
    StateJump {
        index: u8,
        value: f32,
        predicted: f64,
        bound: f64,
    },
    /// A SYNC earlier than its counter step allows.
    SyncTiming { step: u8, early_ns: i64 },
}

impl Implausible {
    /// Counter name (also used in summaries: `kind=count`).
    pub fn kind(&self) -> &'static str {
        match self {
            Implausible::CounterJump { .. } => "counter_jump",
            Implausible::SampleRef { .. } => "sample_ref",
            Implausible::CommandRange { .. } => "u_range",
            Implausible::StampPeriod { .. } => "stamp_period",
            Implausible::SampleAhead { .. } => "sample_ahead",
            Implausible::StateRange { .. } => "x_range",
            Implausible::OutputRange { .. } => "y_range",
            Implausible::StateJump { .. } => "x_jump",
            Implausible::SyncTiming { .. } => "sync_timing",
        }
    }
}

impl std::fmt::Display for Implausible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Implausible::CounterJump { ahead } => {
                write!(
                    f,
                    "counter {ahead} ahead of the newest (max_delta_counter exceeded)"
                )
            }
            Implausible::SampleRef { lag: 16 } => {
                write!(f, "refers to a sample before any was taken")
            }
            Implausible::SampleRef { lag } => write!(
                f,
                "refers to a sample {} (lag {lag} mod 16)",
                if lag >= 8 {
                    "not taken yet"
                } else {
                    "older than max_sample_lag"
                }
            ),
            Implausible::CommandRange { u } => write!(f, "u = {u} outside ±limits.u_max"),
            Implausible::StampPeriod { periods_off } => write!(
                f,
                "counter names a period {periods_off:+} from the one its stamp falls in"
            ),
            Implausible::SampleAhead { ahead_ns } => write!(
                f,
                "names a period that starts {:.1} ms after its reception (a sample not taken yet)",
                ahead_ns as f64 * 1e-6
            ),
            Implausible::StateRange { index, value } => {
                write!(f, "x[{index}] = {value} outside ±limits.x_max[{index}]")
            }
            Implausible::OutputRange { value, bound } => write!(
                f,
                "output y = {value} outside ±{bound:e} (C x with |x_i| ≤ limits.x_max[i])"
            ),
            Implausible::StateJump {
                index,
                value,
                predicted,
                bound,
            } => write!(
                f,
                "x[{index}] = {value}, but the model allows {predicted:.6} ± {bound:.3e} from the previous \
                    sample"
            ),
            Implausible::SyncTiming { step, early_ns } => write!(
                f,
                "SYNC counter step {step} arrived {:.1} ms earlier than {step} periods",
                early_ns as f64 * 1e-6
            ),
        }
    }
}

/// Consecutive implausible frames with no plausible one between; reaching
/// `limit` trips the fail-safe.
#[derive(Debug, Clone)]
pub struct ErrorRun {
    limit: u32,
    run: u32,
}

impl ErrorRun {
    /// `limit` ≥ 1 (clamped).
    pub fn new(limit: u32) -> Self {
        ErrorRun {
            limit: limit.max(1),
            run: 0,
        }
    }
    /// One more implausible frame: true when this one reaches the limit (the
    /// run then starts again, so a continuing attack trips again only after
    /// another `limit` frames).
    pub fn error(&mut self) -> bool {
        self.run += 1;
        if self.run >= self.limit {
            self.run = 0;
            return true;
        }
        false
    }
    /// A plausible frame ends the run.
    pub fn ok(&mut self) {
        self.run = 0;
    }
    pub fn run(&self) -> u32 {
        self.run
    }
}

/// Consecutive in-order frames (counter + 1 each) that end a fail-safe: one
/// frame is not enough (a random or replayed counter would do); two
/// consecutive ones are what a sender following the protocol produces every
/// period.
#[derive(Debug, Clone, Default)]
pub struct InOrderRun {
    last: Option<(u8, u32)>,
}

/// Frames [`InOrderRun`] needs (the plant's actuator; the controller's
/// [`RECOVER_SAMPLES`](super::controller::RECOVER_SAMPLES) also checks stamps).
pub const RECOVER_FRAMES: u32 = 2;

impl InOrderRun {
    /// Counter `seq` seen: true when it completes [`RECOVER_FRAMES`] in order.
    pub fn push(&mut self, seq: u8) -> bool {
        let run = match self.last {
            Some((s, n)) if seq == s.wrapping_add(1) => n.saturating_add(1),
            _ => 1,
        };
        self.last = Some((seq, run));
        run >= RECOVER_FRAMES
    }
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_run_trips_at_the_limit_and_a_plausible_frame_resets_it() {
        let mut r = ErrorRun::new(3);
        assert!(!r.error());
        assert!(!r.error());
        r.ok();
        assert!(!r.error());
        assert!(!r.error());
        assert!(r.error(), "third in a row");
        assert_eq!(r.run(), 0, "starts again after tripping");
        assert!(!r.error());
        let mut one = ErrorRun::new(0);
        assert!(one.error(), "a limit of 0 is 1");
    }

    #[test]
    fn in_order_run_needs_two_consecutive_counters() {
        let mut r = InOrderRun::default();
        assert!(!r.push(7));
        assert!(!r.push(9), "gap");
        assert!(!r.push(9), "repeat");
        assert!(r.push(10));
        assert!(r.push(11), "and stays confirmed while in order");
        r.reset();
        assert!(!r.push(12));
        assert!(!r.push(200));
        assert!(!r.push(255));
        assert!(r.push(0), "across the wrap");
    }

    #[test]
    fn every_kind_has_a_distinct_name_and_reads_well() {
        let all = [
            Implausible::CounterJump { ahead: 9 },
            Implausible::SampleRef { lag: 12 },
            Implausible::CommandRange { u: 3.4e38 },
            Implausible::StampPeriod { periods_off: 127 },
            Implausible::SampleAhead {
                ahead_ns: 20_000_000,
            },
            Implausible::StateRange {
                index: 1,
                value: 1e9,
            },
            Implausible::OutputRange {
                value: 3e7,
                bound: 1e6,
            },
            Implausible::StateJump {
                index: 0,
                value: 5.0,
                predicted: 1.0,
                bound: 0.5,
            },
            Implausible::SyncTiming {
                step: 1,
                early_ns: 25_000_000,
            },
        ];
        let names: std::collections::BTreeSet<_> = all.iter().map(|e| e.kind()).collect();
        assert_eq!(names.len(), all.len());
        assert!(all[1].to_string().contains("not taken yet"));
        assert!(
            Implausible::SampleRef { lag: 4 }
                .to_string()
                .contains("older")
        );
        assert!(all[8].to_string().contains("25.0 ms"), "{}", all[8]);
    }
}
