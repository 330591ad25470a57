//! Frame types of docs/protocol.md and dbc/dsmc.dbc, the encoded [`WireFrame`] and
//! the 20-bit µs timestamps control frames carry. Their byte layouts (encode and
//! decode) are in [`super::codec`].
//!
//! All multi-byte fields are little-endian (Intel in DBC terms); values that
//! control depends on (state, input) are IEEE-754 f32. Encoding and decoding
//! never allocate and never panic: every malformed input is a [`WireError`].

use super::ids::{FrameKind, MAX_STATES, NodeKind, split_id};
use super::wire_error::WireError;
use socketcan::id::FdFlags;
use socketcan::{CanAnyFrame, CanDataFrame, CanFdFrame, CanRemoteFrame, EmbeddedFrame, Id};

const FDF: u8 = 0x04;

/// Width of the µs timestamps carried in control frames.
pub const STAMP_BITS: u32 = 20;
/// Timestamps wrap every 2^20 µs = 1.048576 s.
pub const STAMP_WRAP_US: i64 = 1 << STAMP_BITS;
/// Unwrapping tolerates a stamp up to this far *after* the reference
/// (clock offset between hosts, or a reference taken slightly early).
pub const STAMP_GUARD_US: i64 = STAMP_WRAP_US / 16;
pub(super) const STAMP_MASK: u32 = (1 << STAMP_BITS) - 1;

/// Whether a sensor sample is the full state x(k) or the measured output y(k).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum SampleKind {
    #[default]
    State = 0,
    Output = 1,
}

/// Classic sensor packet: component `index` of sample `seq` (thesis ch.7 packet).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorFrame {
    /// Sample counter k mod 256; in SYNC mode the counter of the triggering SYNC.
    pub seq: u8,
    /// Component index, `index < count`; selects the CAN ID.
    pub index: u8,
    /// Packets (components) in this sample, 1..=8.
    pub count: u8,
    pub kind: SampleKind,
    /// Sample instant, CLOCK_REALTIME µs mod 2^20 (see [`stamp_us`]).
    pub t_us: u32,
    pub value: f32,
}

/// CAN FD sensor frame: the whole sample in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorFdFrame {
    pub seq: u8,
    /// Components, 1..=8; `values[count..]` are zero after decoding and ignored when encoding.
    pub count: u8,
    pub kind: SampleKind,
    pub t_us: u32,
    pub values: [f32; MAX_STATES],
}

impl SensorFrame {
    /// The state `x` (n ≤ 8 components, f32 on the wire) of sample `seq`, one
    /// classic frame per component.
    pub fn state(seq: u8, t_us: u32, x: &[f64]) -> impl Iterator<Item = SensorFrame> + '_ {
        x.iter().enumerate().map(move |(i, v)| SensorFrame {
            seq,
            index: i as u8,
            count: x.len() as u8,
            kind: SampleKind::State,
            t_us,
            value: *v as f32,
        })
    }
}

impl SensorFdFrame {
    /// The state `x` (n ≤ [`MAX_STATES`] components, f32 on the wire) of sample
    /// `seq` in one CAN FD frame.
    pub fn state(seq: u8, t_us: u32, x: &[f64]) -> Self {
        let mut values = [0f32; MAX_STATES];
        for (v, x) in values.iter_mut().zip(x) {
            *v = *x as f32;
        }
        SensorFdFrame {
            seq,
            count: x.len() as u8,
            kind: SampleKind::State,
            t_us,
            values,
        }
    }
}

/// Control command packet `index` (input `index`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandFrame {
    /// Command counter mod 256.
    pub seq: u8,
    /// Input index, `< MAX_INPUTS`; selects the CAN ID.
    pub index: u8,
    /// Low 4 bits of the `seq` of the sample this command was computed from.
    pub sample_ref: u8,
    /// Controller transmit time, CLOCK_REALTIME µs mod 2^20.
    pub t_us: u32,
    pub u: f32,
}

/// Largest lag, in samples, a receiver can accept between a command's
/// `sample_ref` and its newest sample: `sample_ref` has 4 bits, so at least
/// one of the 16 values must stay "not taken yet" (lag 15 = one ahead).
pub const MAX_SAMPLE_LAG: u8 = 14;

impl CommandFrame {
    /// Samples between the newest sample taken (counter `newest_seq`) and the
    /// one this command refers to, 0..=15 (mod 16: 15 is also "one ahead").
    pub fn sample_lag(&self, newest_seq: u8) -> u8 {
        newest_seq.wrapping_sub(self.sample_ref) & 0x0F
    }

    /// Whether this command was computed from the sample with counter `sample_seq`
    /// (only the low 4 bits are on the wire: unambiguous within 16 samples).
    pub fn refers_to(&self, sample_seq: u8) -> bool {
        self.sample_ref == sample_seq & 0x0F
    }
}

/// Sample trigger (SYNC), optional: sensors sample on it and echo its counter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SyncFrame {
    pub counter: u8,
    /// Producer transmit time, CLOCK_REALTIME µs mod 2^20.
    pub t_us: u32,
}

/// Gateway forwarding direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Direction {
    /// From interface A to interface B (e.g. sensor -> controller).
    #[default]
    AtoB = 0,
    BtoA = 1,
}

/// Gateway report on one forwarded (or dropped) control frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DelayReport {
    /// Report counter mod 256.
    pub seq: u8,
    /// Which frame was forwarded; must be a control frame kind.
    pub frame: FrameKind,
    pub direction: Direction,
    /// The `seq` (SYNC: counter) of that frame.
    pub frame_seq: u8,
    /// Measured delay ingress kernel RX -> egress transmit, µs (< 2^24); `None` = dropped.
    pub delay_us: Option<u32>,
    /// Cumulative drops in this direction, mod 2^16.
    pub drops: u16,
}

/// Node state in a status frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum NodeState {
    #[default]
    Init = 0,
    Running = 1,
    /// Inputs missing, holding the last value.
    Hold = 2,
    /// Applying/sending the safe command.
    FailSafe = 3,
    Fault = 4,
    Stopping = 5,
}

impl NodeState {
    pub fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            0 => Self::Init,
            1 => Self::Running,
            2 => Self::Hold,
            3 => Self::FailSafe,
            4 => Self::Fault,
            5 => Self::Stopping,
            _ => return None,
        })
    }
}

/// Fault bits of [`Status::faults`].
pub mod fault {
    pub const SENSOR_TIMEOUT: u16 = 1 << 0;
    pub const COMMAND_TIMEOUT: u16 = 1 << 1;
    pub const BAD_FRAMES: u16 = 1 << 2;
    pub const TX_OVERFLOW: u16 = 1 << 3;
    pub const BUS_ERROR: u16 = 1 << 4;
    pub const DEADLINE_MISS: u16 = 1 << 5;
    pub const INTERFACE_DOWN: u16 = 1 << 6;
    pub const SEQ_ANOMALY: u16 = 1 << 7;
    pub const PEER_LOST: u16 = 1 << 8;
    /// The CAN controller is error-passive (an error counter reached 128).
    pub const ERROR_PASSIVE: u16 = 1 << 9;
    /// The CAN controller is (or just was) bus-off.
    pub const BUS_OFF: u16 = 1 << 10;
    /// Well-formed frames rejected as implausible (counter jump, sample ↔
    /// time, limits, physics envelope; `daemon::plausibility`).
    pub const IMPLAUSIBLE: u16 = 1 << 11;
    /// The emulated plant's state crossed `limits.x_max`: sent with state
    /// `Fault` just before the plant stops.
    pub const STATE_LIMIT: u16 = 1 << 12;
}

/// Heartbeat/status of one node, sent periodically.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Status {
    /// Sender; selects the CAN ID.
    pub node: NodeKind,
    pub seq: u8,
    pub state: NodeState,
    pub faults: u16,
    /// Frames rejected (malformed, unknown, stale...), mod 2^16.
    pub rejected: u16,
    /// Frames detected lost (sequence gaps, drops), mod 2^16.
    pub lost: u16,
}

/// Any decoded frame of the protocol.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Message {
    Sync(SyncFrame),
    Command(CommandFrame),
    Sensor(SensorFrame),
    SensorFd(SensorFdFrame),
    DelayReport(DelayReport),
    Status(Status),
}

/// An encoded frame, ready to send; no allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WireFrame {
    pub id: Id,
    /// CAN FD frame (else classic).
    pub fd: bool,
    /// Remote request (only ever produced when receiving).
    pub rtr: bool,
    /// CAN FD flags (BRS 0x1, ESI 0x2, FDF 0x4); FD frames are built with FDF,
    /// as Linux (>= 5.14) marks every FD frame. Not part of the protocol.
    pub fd_flags: u8,
    pub len: u8,
    pub data: [u8; 64],
}

impl WireFrame {
    pub fn new(id: Id, fd: bool, payload: &[u8]) -> Self {
        let mut data = [0u8; 64];
        let n = payload.len().min(64);
        data[..n].copy_from_slice(&payload[..n]);
        let fd_flags = if fd { FDF } else { 0 };
        Self {
            id,
            fd,
            rtr: false,
            fd_flags,
            len: n as u8,
            data,
        }
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len).min(64)]
    }

    pub fn raw_id(&self) -> u32 {
        split_id(self.id).0
    }

    pub fn is_extended(&self) -> bool {
        split_id(self.id).1
    }

    /// Convert to a socketcan frame. `None` only for impossible lengths.
    pub fn to_can(&self) -> Option<CanAnyFrame> {
        if self.rtr {
            return CanRemoteFrame::new_remote(self.id, usize::from(self.len))
                .map(CanAnyFrame::Remote);
        }
        if self.fd {
            CanFdFrame::with_flags(
                self.id,
                self.data(),
                FdFlags::from_bits_truncate(self.fd_flags),
            )
            .map(CanAnyFrame::Fd)
        } else {
            CanDataFrame::new(self.id, self.data()).map(CanAnyFrame::Normal)
        }
    }

    /// The frame as the bus model (`net::canbus`) sees it: ID, format (remote, classic, CAN FD
    /// with its BRS flag), DLC and data. An FD length between valid DLC lengths is padded.
    pub fn to_bus_frame(
        &self,
    ) -> Result<crate::net::canbus::Frame, crate::net::canbus::FrameError> {
        use crate::net::canbus::{Frame, Id};
        let (raw, ext) = split_id(self.id);
        let id = Id::new(raw, ext)?;
        if self.rtr {
            Frame::remote(id, self.len)
        } else if self.fd {
            Frame::fd(id, self.data(), self.fd_flags & 0x01 != 0)
        } else {
            Frame::data(id, self.data())
        }
    }

    /// Convert from a socketcan frame; error frames are rejected.
    pub fn from_can(frame: &CanAnyFrame) -> Result<Self, WireError> {
        match frame {
            CanAnyFrame::Normal(f) => Ok(Self::new(f.id(), false, f.data())),
            CanAnyFrame::Fd(f) => {
                let mut w = Self::new(f.id(), true, f.data());
                w.fd_flags = f.flags().bits();
                Ok(w)
            }
            CanAnyFrame::Remote(f) => {
                let mut w = Self::new(f.id(), false, &[]);
                w.rtr = true;
                w.len = f.dlc() as u8;
                Ok(w)
            }
            CanAnyFrame::Error(f) => Err(WireError::ErrorFrame {
                class: f.error_bits(),
            }),
        }
    }

    /// candump `-L` spelling of the frame body, e.g. `123#DEADBEEF`, `123##0...`.
    pub fn candump_body(&self) -> String {
        use std::fmt::Write;
        let (raw, ext) = split_id(self.id);
        let mut s = if ext {
            format!("{raw:08X}")
        } else {
            format!("{raw:03X}")
        };
        if self.rtr {
            s.push_str("#R");
            return s;
        }
        if self.fd {
            let _ = write!(s, "##{:X}", self.fd_flags & 0x0F);
        } else {
            s.push('#');
        }
        for b in self.data() {
            let _ = write!(s, "{b:02X}");
        }
        s
    }
}

// ---------- time stamps ----------

/// The 20-bit µs stamp of a CLOCK_REALTIME instant in ns.
pub fn stamp_us(t_ns: i64) -> u32 {
    (t_ns.div_euclid(1000).rem_euclid(STAMP_WRAP_US)) as u32
}

/// Full CLOCK_REALTIME ns of a stamp, taken as the instant with these low bits
/// in `(reference - WRAP + GUARD, reference + GUARD]` µs. Valid for a stamp at
/// most ~983 ms before, or 65 ms after, the reference (e.g. the RX time).
pub fn unwrap_stamp_ns(stamp: u32, reference_ns: i64) -> i64 {
    let ref_us = reference_ns.div_euclid(1000);
    let stamp = i64::from(stamp & STAMP_MASK);
    // age in [0, WRAP): how far the stamp lies before the reference, modulo the wrap.
    let mut age = (ref_us - stamp).rem_euclid(STAMP_WRAP_US);
    if age >= STAMP_WRAP_US - STAMP_GUARD_US {
        age -= STAMP_WRAP_US;
    }
    (ref_us - age) * 1000
}

/// Delay in ns from a stamped instant to `rx_ns` (kernel RX timestamp), same clock.
/// The stamp truncates to µs, so the result may exceed the true delay by < 1 µs.
pub fn stamp_delay_ns(stamp: u32, rx_ns: i64) -> i64 {
    rx_ns - unwrap_stamp_ns(stamp, rx_ns)
}

/// Smallest CAN FD data length holding `n` bytes.
pub fn fd_len(n: usize) -> usize {
    match n {
        0..=8 => n,
        9..=12 => 12,
        13..=16 => 16,
        17..=20 => 20,
        21..=24 => 24,
        25..=32 => 32,
        33..=48 => 48,
        _ => 64,
    }
}
