//! What a CAN socket returns: received frames with their stamps, error
//! reports, send results and the socket's counters.

use super::error::CanError;
use super::frame::WireFrame;
use super::stamp::{StampBookStats, StampClock};

/// A received data frame with its kernel RX timestamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    pub frame: WireFrame,
    /// Kernel software RX timestamp, CLOCK_REALTIME ns (user-space time when
    /// the kernel gave none: then `clock` is [`StampClock::User`]).
    pub t_rx_ns: i64,
    /// The clock of `t_rx_ns`: [`StampClock::Kernel`] or [`StampClock::User`].
    pub clock: StampClock,
    /// Hardware RX stamp, in the adapter's clock, when the adapter gives one.
    pub hw_ns: Option<i64>,
    /// Our own frame received back (`recv_own`, MSG_CONFIRM). On an adapter
    /// with hardware stamps, its `hw_ns` is the frame's hardware TX time.
    pub own: bool,
}

impl Received {
    /// A frame with a kernel software stamp and nothing else (for tests and replays).
    pub fn new(frame: WireFrame, t_rx_ns: i64) -> Self {
        Received {
            frame,
            t_rx_ns,
            clock: StampClock::Kernel,
            hw_ns: None,
            own: false,
        }
    }
}

/// A received CAN error frame: the raw class and data (for the candump log)
/// and the decoded causes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ErrorReport {
    /// Error class bits (CAN_ERR_* of linux/can/error.h).
    pub class: u32,
    pub data: [u8; 8],
    pub t_rx_ns: i64,
    pub error: CanError,
}

impl ErrorReport {
    pub fn new(class: u32, data: [u8; 8], t_rx_ns: i64) -> Self {
        ErrorReport {
            class,
            data,
            t_rx_ns,
            error: CanError::decode(class, &data),
        }
    }
}

/// What a read returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RxEvent {
    Frame(Received),
    Error(ErrorReport),
}

/// Result of a successful send.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TxInfo {
    /// CLOCK_REALTIME ns taken just before the write(2) that succeeded.
    pub t_tx_ns: i64,
    /// ENOBUFS/EAGAIN retries this frame needed.
    pub retries: u32,
    /// The id its kernel TX stamps will carry ([`TxStamp::id`](super::stamp::TxStamp::id)); `None`
    /// unless the socket has [`BusOptions::tx_stamps`](super::socket::BusOptions::tx_stamps).
    pub stamp_id: Option<u32>,
}

/// Counters of one socket.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BusStats {
    pub rx_frames: u64,
    pub rx_error_frames: u64,
    /// Frames whose kernel timestamp was missing (user-space time used instead).
    pub rx_no_timestamp: u64,
    /// Frames that came with a hardware RX stamp.
    pub rx_hw_stamps: u64,
    /// Frames whose kernel stamp was a sender's SO_TXTIME, not their arrival
    /// (replaced by the read instant: [`super::rxtime`]).
    pub rx_txtime_stamps: u64,
    /// Frames the kernel dropped for this socket because its receive queue was
    /// full (SO_RXQ_OVFL / SO_MEMINFO: the count `candump -d` shows).
    pub rx_kernel_drops: u64,
    /// Reads that were not a CAN or CAN FD frame (skipped).
    pub rx_malformed: u64,
    pub tx_frames: u64,
    /// Write attempts that hit a full queue (ENOBUFS/EAGAIN).
    pub tx_enobufs: u64,
    /// Frames given up after `tx_attempts`.
    pub tx_dropped: u64,
    /// TX stamps read from the error queue, and how they matched.
    pub tx_stamps: StampBookStats,
    /// TX stamps thrown away because nobody polled (buffer of 4096 full).
    pub tx_stamps_lost: u64,
}
