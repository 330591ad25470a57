//! What a run on the bus reports per ID and per node: one layout for the
//! simulator's bus.json (`sim::busnet`) and the live emulator's stats JSON
//! (`daemon::busemu`), so the two compare field by field.

use serde::Serialize;

use super::{ErrorState, NodeStats};

/// Response-time statistics of one ID beside its bound.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct IdStats {
    pub id: String,
    pub name: String,
    pub delivered: u64,
    pub dropped: u64,
    pub refused: u64,
    /// Response times, µs (queued → end of EOF).
    pub mean_us: Option<f64>,
    pub p99_us: Option<f64>,
    pub max_us: Option<f64>,
    pub max_queueing_us: Option<f64>,
    /// Davis et al. (2007) bound on the same instant (R − 3 τ_bit: to the end of EOF), µs;
    /// None when the analysis found the level overloaded or the ID has no period.
    pub bound_us: Option<f64>,
    pub within_bound: Option<bool>,
    /// Live only: the period and jitter behind the bound, estimated from the arrivals, µs
    /// (left out of the JSON where the sources' own periods are known).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub period_us: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub jitter_us: Option<f64>,
}

/// A node's state at the end and its counters.
#[derive(Debug, Clone, Serialize)]
pub struct NodeSummary {
    pub node: u16,
    /// `loop0.controller`, `loop0.plant`, `background` in the simulator; the node's name
    /// (`--node NAME=IFACE`) live.
    pub role: String,
    pub state: ErrorState,
    pub tec: u16,
    pub rec: u16,
    pub stats: NodeStats,
}

/// A node's fault-confinement state change at bus time `t_ns`, with its error
/// counters after it.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct StateChange {
    pub t_ns: u64,
    pub node: u16,
    pub state: ErrorState,
    pub tec: u16,
    pub rec: u16,
}
