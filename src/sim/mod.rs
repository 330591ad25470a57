//! Offline closed-loop simulation that runs the same law types as the controller daemon.

pub mod metrics;
