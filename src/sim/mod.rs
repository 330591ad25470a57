//! Offline closed-loop simulation that runs the same law types as the controller daemon.
//!
//! * [`engine`]: the event-driven simulator ([`Simulation`], [`simulate`]).
//! * [`metrics`]: IAE, settling, chattering, verdict.
//!
//! The design, signals, trace rows, tracking wrapper and plant physics it
//! shares with the daemons live one floor below, in [`crate::closedloop`].

pub mod engine;
pub mod metrics;

pub use engine::{RunStats, SimResult, Simulation, simulate};
pub mod bench;
pub mod plots;
pub mod summary;

pub use bench::bench_throughput;
pub mod reproduce;
pub mod sweep;
