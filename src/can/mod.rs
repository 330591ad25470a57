//! CAN wire format (frames described by `dbc/dsmc.dbc`), SocketCAN sockets with kernel
//! timestamps, and the candump-compatible log.
//!
//! * [`frame`]: frame types ([`Message`], [`WireFrame`]) and µs timestamps.
//! * [`codec`]: their byte layouts, the strict encoder and decoder.
//! * [`wire_error`]: why a frame or an ID map is rejected ([`WireError`]).
//! * [`ids`]: the identifier map of a loop ([`IdMap`]), priorities.
//! * [`seq`]: sequence-counter classification ([`SeqTracker`]) and multi-packet
//!   reassembly ([`SampleAssembler`], thesis ch.7).
//! * [`socket`]: [`CanBus`], kernel RX/TX timestamps in CLOCK_REALTIME ns (and
//!   hardware stamps where the adapter has them), kernel RX drop counts.
//! * [`event`]: what a socket returns ([`RxEvent`], [`TxInfo`], [`BusStats`]).
//! * [`kernel`]: CAN_RAW's byte layouts and `recvmsg(2)` with stamps; probes.
//! * [`socket_error`]: why a socket operation failed ([`SocketError`]).
//! * [`error`]: error frames decoded into typed causes ([`CanError`]).
//! * [`errframe`]: bus-model events as Linux CAN error frames (`linux/can/error.h`).
//! * [`health`]: the node's bus health state machine ([`BusHealth`]).
//! * [`stamp`]: timestamp clocks, TX stamp matching ([`TxStamp`]), `ethtool -T` caps.
//! * [`txq`]: latest-wins transmission for a full TX queue ([`LatestTx`]).
//! * [`packet`]: the packetized command of `[packetized]` ([`packet::CommandPacket`]).
//! * [`dump`]: candump `-L` log writer and reader (and its frames for the bus model's
//!   replay).
//!
//! The protocol is documented in docs/protocol.md.

pub mod auth;
mod auth_key;
pub mod codec;
pub mod dump;
pub mod errframe;
pub mod error;
pub mod event;
pub mod frame;
pub mod health;
pub mod ids;
pub mod kernel;
pub mod packet;
pub mod rxtime;
pub mod seq;
pub mod socket;
pub mod socket_error;
pub mod stamp;
pub mod txq;
pub mod txtime;
pub mod wire_error;

pub use error::{CanError, ErrorLevel};
pub use frame::{
    CommandFrame, DelayReport, Direction, MAX_SAMPLE_LAG, Message, NodeState, SampleKind,
    SensorFdFrame, SensorFrame, Status, SyncFrame, WireFrame, fault, stamp_delay_ns, stamp_us,
    unwrap_stamp_ns,
};
pub use health::{BusHealth, Health, HealthChange};
pub use ids::{FrameKind, IdMap, MAX_INPUTS, MAX_STATES, NodeKind};
pub use seq::{
    Assembly, MAX_DELTA_LIMIT, Sample, SampleAssembler, SeqClass, SeqCounts, SeqTracker,
};
pub use socket::{
    BusOptions, BusStats, CanBus, ErrorReport, Received, RxEvent, SocketError, TxInfo,
    now_realtime_ns, open, probe_can_support,
};
pub use stamp::{StampClock, TsCaps, TxStamp, TxStampKind};
pub use txq::{LatestSlot, LatestTx};
pub use wire_error::WireError;
