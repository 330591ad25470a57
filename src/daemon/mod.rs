//! The daemons: thin I/O shells around the control core.
//!
//! * [`plant`]: plant emulator (sensor + actuator + exact real-time physics).
//! * [`controller`]: reads sensor frames, measures delays, runs the DSMC law, sends commands.
//! * [`gateway`]: forwards frames between two interfaces with modelled delay and loss.
//! * [`busemu`]: `dsmc bus`, the CAN bus model live between interfaces.
//! * [`bus`]: the [`bus::Bus`] trait the shells run over: SocketCAN, and in memory for host tests.
//! * [`error`]: [`error::DaemonError`], what went wrong (the CLI picks the exit code).
//! * [`common`]: what every daemon shares (stop flag, `--rt`, periodic summaries).
//! * [`link`]: an interface going down and up, logged and reported ([`link::LinkWatch`]).
//! * [`heartbeat`]: the STATUS frame every node sends.
//! * [`clocks`]: which clock each delay came from, for the summaries.
//! * [`health`]: error frames into the bus state (error-passive, bus-off, restart), logged.
//! * [`reject`]: rejected frames counted by kind.
//! * [`plausibility`]: end-to-end checks of well-formed frames (counter windows,
//!   sample index ↔ time, limits, physics envelope), pure.

pub mod bus;
pub mod busemu;
pub mod canopen;
pub mod clocks;
pub mod common;
pub mod controller;
pub mod error;
pub mod gateway;
pub mod health;
pub mod heartbeat;
pub mod link;
pub mod plant;
pub mod plausibility;
pub mod reject;
pub mod txstamps;
