//! A CAN bus model: frame timing with exact bit stuffing, arbitration, TX queues, error
//! frames and fault confinement, background traffic. Pure (no sockets, no clocks): every
//! time is an argument, in integer ns, so the offline simulator (virtual time) and a live
//! emulator (real time, releasing each frame at its end-of-frame instant) drive the same
//! code. docs/can-bus.md has the model, its equations and sources, and its limits.
//!
//! | module | job |
//! |---|---|
//! | [`frame`] | identifiers, formats (classic data/remote, CAN FD), DLC, arbitration key |
//! | [`timing`] | exact and worst-case frame lengths (ISO 11898-1:2015 stuffing, CRC-15), bit times |
//! | [`queue`] | a node's TX queue: priority-ordered or FIFO, fixed depth |
//! | [`fault`] | TEC/REC, error active / passive / bus-off, recovery |
//! | [`inject`] | bit-error rate and scripted error bursts |
//! | [`traffic`] | periodic, sporadic and replayed background frames; DBC cycle times |
//! | [`bus`] | the event-driven engine: [`Bus::submit`], [`Bus::next_event_time`], [`Bus::advance_to`] (spec, events, event loop, fault confinement) |
//! | [`rta`] | worst-case response times (Davis, Burns, Bril & Lukkien 2007) |
//! | [`summary`] | per-ID and per-node statistics of a run, one layout for the simulator and the live emulator |
//!
//! Steady-state operation allocates nothing: queues, the event buffer and the source heap
//! are sized when nodes and sources are added (the event buffer holds 1024 events; drain
//! it with [`Bus::events`]).

pub mod bus;
pub mod fault;
pub mod frame;
pub mod inject;
pub mod queue;
pub mod rta;
pub mod summary;
pub mod timing;
pub mod traffic;

pub use bus::{
    Bus, BusOffQueue, BusSpec, BusStats, DropReason, ErrorCause, Event, EventKind, NodeId,
    NodeSpec, NodeStats, SubmitError,
};
pub use fault::{Counters, ErrorState, Recovery};
pub use frame::{Format, Frame, FrameError, Id};
pub use inject::{Burst, ErrorSpec};
pub use queue::QueueOrder;
pub use rta::{RtaMessage, RtaResult, response_times, utilisation};
pub use summary::{IdStats, NodeSummary, StateChange};
pub use timing::{BitTiming, Field, FrameBits, LengthMode};
pub use traffic::{
    DbcMessage, Payload, Release, SourceSpec, TRAFFIC_TAG, TimedFrame, parse_dbc, traffic_source,
};
