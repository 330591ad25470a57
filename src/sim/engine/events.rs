//! The simulator's events and the frames and commands in flight.

use std::cmp::Ordering;

use super::MAX_LAMBDA;
use crate::control::model::MAX_STATES;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Sample,
    SubSample(u8),
    SensorArrive,
    CommandArrive,
    /// Playout: the actuation instant k h + τ_max.
    Actuate,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Event {
    pub(super) t: f64,
    pub(super) seq: u64,
    pub(super) k: u64,
    pub(super) kind: Kind,
}

impl PartialEq for Event {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Event {}
impl PartialOrd for Event {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Event {
    fn cmp(&self, o: &Self) -> Ordering {
        self.t.total_cmp(&o.t).then(self.seq.cmp(&o.seq))
    }
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Frame {
    /// Law input: error state (n) or stacked output errors (Λ).
    pub(super) x: [f64; MAX_LAMBDA],
    pub(super) lost: [bool; MAX_STATES],
    pub(super) tau: f64,
}

#[derive(Debug, Clone, Copy)]
pub(super) struct Command {
    pub(super) u: f64,
    pub(super) tau: f64,
    pub(super) lost: bool,
}
