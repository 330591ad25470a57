//! What the bus reports: events, refused submissions, drop reasons, counters.

use serde::{Deserialize, Serialize};

use crate::net::canbus::fault::ErrorState;
use crate::net::canbus::frame::{Frame, Id};
use crate::net::canbus::timing::Field;

/// A node of a bus, in the order nodes were added.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(pub u16);

/// Why a submission was refused (nothing was queued).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    #[error("submit at {t} ns is before the bus time {now} ns")]
    TimeWentBack { t: u64, now: u64 },
    #[error("no node {0} on this bus")]
    UnknownNode(u16),
    #[error("CAN FD frame on a classic bus (no data_bitrate)")]
    FdOnClassicBus,
    #[error("node {0} is bus-off")]
    BusOff(u16),
    #[error("TX queue of node {node} full ({depth} frames)")]
    QueueFull { node: u16, depth: usize },
}

/// Why a queued frame left the queue unsent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    /// A background frame found its node's queue full.
    QueueFull,
    /// Its node went bus-off (or was bus-off when a background frame was released).
    BusOff,
    /// It met an error on a one-shot node.
    OneShot,
}

/// How the transmitter detected an error.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCause {
    /// A corrupted bit (injected by the bit-error rate or a burst): the transmitter reads
    /// back another level than it sent; the receivers detect the error by its error flag
    /// (a stuff or form error).
    Bit,
    /// No other node on the bus acknowledged the frame.
    Ack,
}

/// What happened.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EventKind {
    /// `node` won arbitration; its frame's SOF is at the event time. Only with
    /// [`Bus::report_starts`](super::Bus::report_starts).
    Start {
        node: NodeId,
        tag: u64,
        id: Id,
        /// 1 for the first transmission, 2.. for retransmissions after errors.
        attempt: u32,
    },
    /// The frame's EOF ended at the event time: every other node on the bus has received
    /// it and the transmitter counts it sent. The bus is idle again 3 bits later.
    Delivered {
        node: NodeId,
        tag: u64,
        frame: Frame,
        /// When it was submitted, ns.
        queued: u64,
        /// SOF of the successful transmission, ns.
        start: u64,
    },
    /// The transmission by `node` failed at `bit` (0 = SOF, stuff bits counted); its error
    /// flag starts at the event time. The frame stays queued for retransmission (unless
    /// the node is one-shot or went bus-off).
    Error {
        node: NodeId,
        tag: u64,
        id: Id,
        bit: u32,
        field: Field,
        cause: ErrorCause,
    },
    /// A queued frame was discarded.
    Dropped {
        node: NodeId,
        tag: u64,
        id: Id,
        reason: DropReason,
    },
    /// `node`'s fault-confinement state changed.
    State {
        node: NodeId,
        state: ErrorState,
        tec: u16,
        rec: u16,
    },
}

/// An event at time `t` (ns).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Event {
    pub t: u64,
    pub kind: EventKind,
}

/// Counters of the whole bus.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct BusStats {
    /// Frames delivered.
    pub frames: u64,
    /// Transmissions ended by an error frame.
    pub error_frames: u64,
    /// Time the bus was not idle, ns: delivered frames with their intermission, failed
    /// transmissions with their error frame.
    pub busy_ns: u64,
    /// The part of `busy_ns` spent on failed transmissions and error frames.
    pub error_ns: u64,
    /// Arbitrations won by one of two frames with the same arbitration key (a real bus
    /// would see a bit error unless both are bit-identical); the lower node index wins.
    pub collisions: u64,
}

/// Counters of one node.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct NodeStats {
    /// Frames queued (submitted or released by a source of the node).
    pub queued: u64,
    pub sent: u64,
    pub tx_errors: u64,
    pub rx_errors: u64,
    /// Submissions refused, and background frames dropped, because the queue was full.
    pub queue_full: u64,
    /// Frames dropped, or refused, because the node was bus-off.
    pub bus_off_drops: u64,
    pub one_shot_drops: u64,
    pub bus_offs: u64,
}
