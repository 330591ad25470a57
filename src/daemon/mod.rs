//! The daemons: thin I/O shells around the control core.
//!
//! * [`plant`]: plant emulator (sensor + actuator + exact real-time physics).
//! * [`controller`]: reads sensor frames, measures delays, runs the DSMC law, sends commands.
//! * [`gateway`]: forwards frames between two interfaces with modelled delay and loss.
//! * [`common`]: what every daemon shares (stop flag, `--rt`, periodic summaries).
//! * [`plausibility`]: end-to-end checks of well-formed frames (counter windows,
//!   sample index ↔ time, limits, physics envelope), pure.

pub mod canopen;
pub mod common;
pub mod controller;
pub mod gateway;
pub mod plant;
pub mod plausibility;
