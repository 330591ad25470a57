//! Offline closed-loop simulation that runs the same law types as the controller daemon.
//! Floor: beside [`crate::daemon`], above [`crate::closedloop`]; below the
//! demo and the command line.
//!
//! * [`engine`]: the event-driven simulator ([`Simulation`], [`simulate`]).
//! * [`metrics`]: IAE, settling, chattering, verdict.
//! * [`busnet`]: the CAN bus model as the network, several loops on one bus.
//!
//! The design, signals, trace rows, tracking wrapper and plant physics it
//! shares with the daemons live one floor below, in [`crate::closedloop`].

pub mod engine;
pub mod metrics;

pub use engine::{RunStats, SimResult, Simulation, simulate};
pub mod bench;
pub mod busnet;
pub mod plots;
pub mod summary;

pub use bench::bench_throughput;
pub mod reproduce;
pub mod sweep;
