//! Frame codec: the byte layouts of docs/protocol.md and dbc/dsmc.dbc, one
//! `encode`/`decode` pair per frame type of [`super::frame`].

use super::frame::{
    CommandFrame, DelayReport, Direction, Message, NodeState, STAMP_MASK, SampleKind,
    SensorFdFrame, SensorFrame, Status, SyncFrame, WireFrame, fd_len,
};
use super::ids::{FrameKind, IdMap, MAX_INPUTS, MAX_STATES, NodeKind, split_id};
use super::wire_error::WireError;
use socketcan::{CanAnyFrame, Id};

// ---------- helpers ----------

fn check_len(frame: &'static str, data: &[u8], expected: usize) -> Result<(), WireError> {
    if data.len() != expected {
        return Err(WireError::Dlc {
            frame,
            expected: expected as u8,
            got: data.len().min(255) as u8,
        });
    }
    Ok(())
}

fn finite(frame: &'static str, field: &'static str, v: f32) -> Result<f32, WireError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(WireError::NotFinite { frame, field })
    }
}

fn range(
    frame: &'static str,
    field: &'static str,
    v: u64,
    min: u64,
    max: u64,
) -> Result<(), WireError> {
    if v < min || v > max {
        return Err(WireError::OutOfRange {
            frame,
            field,
            value: v,
            min,
            max,
        });
    }
    Ok(())
}

fn get_u24(d: &[u8], at: usize) -> u32 {
    u32::from(d[at]) | u32::from(d[at + 1]) << 8 | u32::from(d[at + 2]) << 16
}

fn put_u24(d: &mut [u8], at: usize, v: u32) {
    d[at] = v as u8;
    d[at + 1] = (v >> 8) as u8;
    d[at + 2] = (v >> 16) as u8;
}

fn get_f32(d: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}

fn get_u16(d: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([d[at], d[at + 1]])
}

/// Header of control frames: byte 0 counter, bytes 1..3 = t_us (20 bits) | aux << 20.
fn header(seq: u8, t_us: u32, aux: u8) -> [u8; 4] {
    let mut h = [seq, 0, 0, 0];
    put_u24(&mut h, 1, (t_us & STAMP_MASK) | u32::from(aux & 0x0F) << 20);
    h
}

fn check_stamp(frame: &'static str, t_us: u32) -> Result<(), WireError> {
    range(frame, "t_us", u64::from(t_us), 0, u64::from(STAMP_MASK))
}

const SENSOR: &str = "SENSOR";
const SENSOR_FD: &str = "SENSOR_FD";
const COMMAND: &str = "COMMAND";
const SYNC: &str = "SYNC";
const DELAY_REPORT: &str = "DELAY_REPORT";
const STATUS: &str = "STATUS";

fn sample_aux(count: u8, kind: SampleKind) -> u8 {
    (count - 1) & 0x07 | (kind as u8) << 3
}

fn parse_sample_aux(aux: u32) -> (u8, SampleKind) {
    let count = (aux & 0x07) as u8 + 1;
    let kind = if aux & 0x08 != 0 {
        SampleKind::Output
    } else {
        SampleKind::State
    };
    (count, kind)
}

// ---------- per-frame codecs ----------

impl SensorFrame {
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        range(SENSOR, "count", u64::from(self.count), 1, MAX_STATES as u64)?;
        if self.index >= self.count {
            return Err(WireError::IndexNotBelowCount {
                frame: SENSOR,
                index: self.index,
                count: self.count,
            });
        }
        check_stamp(SENSOR, self.t_us)?;
        let v = finite(SENSOR, "value", self.value)?;
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&header(
            self.seq,
            self.t_us,
            sample_aux(self.count, self.kind),
        ));
        d[4..].copy_from_slice(&v.to_le_bytes());
        Ok(WireFrame::new(
            map.id(FrameKind::Sensor(self.index)),
            false,
            &d,
        ))
    }

    fn decode(index: u8, d: &[u8]) -> Result<Self, WireError> {
        check_len(SENSOR, d, 8)?;
        let h = get_u24(d, 1);
        let (count, kind) = parse_sample_aux(h >> 20);
        if index >= count {
            return Err(WireError::IndexNotBelowCount {
                frame: SENSOR,
                index,
                count,
            });
        }
        let value = finite(SENSOR, "value", get_f32(d, 4))?;
        Ok(Self {
            seq: d[0],
            index,
            count,
            kind,
            t_us: h & STAMP_MASK,
            value,
        })
    }
}

impl SensorFdFrame {
    /// Data length of a frame with `count` components.
    pub fn len_for(count: u8) -> usize {
        fd_len(4 + 4 * usize::from(count))
    }

    /// Bytes of a SENSOR_FD payload `d` that carry the header and the values,
    /// 4 + 4·count with count read from the header (the rest of a frame is
    /// padding, or the authenticated mode's trailer); `None` without a header.
    pub fn content_len(d: &[u8]) -> Option<usize> {
        let aux = u32::from(*d.get(3)?) >> 4;
        Some(4 + 4 * usize::from(parse_sample_aux(aux).0))
    }

    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        range(
            SENSOR_FD,
            "count",
            u64::from(self.count),
            1,
            MAX_STATES as u64,
        )?;
        check_stamp(SENSOR_FD, self.t_us)?;
        let n = usize::from(self.count);
        let mut d = [0u8; 64];
        d[..4].copy_from_slice(&header(
            self.seq,
            self.t_us,
            sample_aux(self.count, self.kind),
        ));
        for (i, v) in self.values[..n].iter().enumerate() {
            let v = finite(SENSOR_FD, "value", *v)?;
            d[4 + 4 * i..8 + 4 * i].copy_from_slice(&v.to_le_bytes());
        }
        Ok(WireFrame::new(
            map.id(FrameKind::SensorFd),
            true,
            &d[..Self::len_for(self.count)],
        ))
    }

    fn decode(d: &[u8]) -> Result<Self, WireError> {
        if d.len() < 4 {
            return Err(WireError::Dlc {
                frame: SENSOR_FD,
                expected: 8,
                got: d.len() as u8,
            });
        }
        let h = get_u24(d, 1);
        let (count, kind) = parse_sample_aux(h >> 20);
        check_len(SENSOR_FD, d, Self::len_for(count))?;
        let n = usize::from(count);
        let mut values = [0f32; MAX_STATES];
        for (i, v) in values[..n].iter_mut().enumerate() {
            *v = finite(SENSOR_FD, "value", get_f32(d, 4 + 4 * i))?;
        }
        if let Some(pos) = d[4 + 4 * n..].iter().position(|b| *b != 0) {
            return Err(WireError::Reserved {
                frame: SENSOR_FD,
                byte: (4 + 4 * n + pos) as u8,
            });
        }
        Ok(Self {
            seq: d[0],
            count,
            kind,
            t_us: h & STAMP_MASK,
            values,
        })
    }
}

impl CommandFrame {
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        range(
            COMMAND,
            "index",
            u64::from(self.index),
            0,
            MAX_INPUTS as u64 - 1,
        )?;
        range(COMMAND, "sample_ref", u64::from(self.sample_ref), 0, 15)?;
        check_stamp(COMMAND, self.t_us)?;
        let u = finite(COMMAND, "u", self.u)?;
        let mut d = [0u8; 8];
        d[..4].copy_from_slice(&header(self.seq, self.t_us, self.sample_ref));
        d[4..].copy_from_slice(&u.to_le_bytes());
        Ok(WireFrame::new(
            map.id(FrameKind::Command(self.index)),
            false,
            &d,
        ))
    }

    fn decode(index: u8, d: &[u8]) -> Result<Self, WireError> {
        check_len(COMMAND, d, 8)?;
        let h = get_u24(d, 1);
        let u = finite(COMMAND, "u", get_f32(d, 4))?;
        Ok(Self {
            seq: d[0],
            index,
            sample_ref: (h >> 20) as u8,
            t_us: h & STAMP_MASK,
            u,
        })
    }
}

impl SyncFrame {
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        check_stamp(SYNC, self.t_us)?;
        Ok(WireFrame::new(
            map.id(FrameKind::Sync),
            false,
            &header(self.counter, self.t_us, 0),
        ))
    }

    fn decode(d: &[u8]) -> Result<Self, WireError> {
        check_len(SYNC, d, 4)?;
        if d[3] & 0xF0 != 0 {
            return Err(WireError::Reserved {
                frame: SYNC,
                byte: 3,
            });
        }
        Ok(Self {
            counter: d[0],
            t_us: get_u24(d, 1) & STAMP_MASK,
        })
    }
}

impl DelayReport {
    pub const MAX_DELAY_US: u32 = (1 << 24) - 1;

    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        if !self.frame.is_control() {
            return Err(WireError::OutOfRange {
                frame: DELAY_REPORT,
                field: "frame",
                value: u64::from(self.frame.offset()),
                min: 0,
                max: 0x10,
            });
        }
        let mut d = [0u8; 8];
        d[0] = self.seq;
        d[1] = self.frame.offset() as u8
            | (self.direction as u8) << 5
            | u8::from(self.delay_us.is_none()) << 6;
        d[2] = self.frame_seq;
        let delay = self.delay_us.unwrap_or(0);
        range(
            DELAY_REPORT,
            "delay_us",
            u64::from(delay),
            0,
            u64::from(Self::MAX_DELAY_US),
        )?;
        put_u24(&mut d, 3, delay);
        d[6..8].copy_from_slice(&self.drops.to_le_bytes());
        Ok(WireFrame::new(map.id(FrameKind::DelayReport), false, &d))
    }

    fn decode(d: &[u8]) -> Result<Self, WireError> {
        check_len(DELAY_REPORT, d, 8)?;
        if d[1] & 0x80 != 0 {
            return Err(WireError::Reserved {
                frame: DELAY_REPORT,
                byte: 1,
            });
        }
        let off = u32::from(d[1] & 0x1F);
        let frame = match FrameKind::from_offset(off) {
            Some(k) if k.is_control() => k,
            _ => {
                return Err(WireError::OutOfRange {
                    frame: DELAY_REPORT,
                    field: "frame",
                    value: u64::from(off),
                    min: 0,
                    max: 0x10,
                });
            }
        };
        let direction = if d[1] & 0x20 != 0 {
            Direction::BtoA
        } else {
            Direction::AtoB
        };
        let dropped = d[1] & 0x40 != 0;
        let delay = get_u24(d, 3);
        if dropped && delay != 0 {
            return Err(WireError::Inconsistent {
                frame: DELAY_REPORT,
            });
        }
        Ok(Self {
            seq: d[0],
            frame,
            direction,
            frame_seq: d[2],
            delay_us: if dropped { None } else { Some(delay) },
            drops: get_u16(d, 6),
        })
    }
}

impl Status {
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        let mut d = [0u8; 8];
        d[0] = self.seq;
        d[1] = self.state as u8;
        d[2..4].copy_from_slice(&self.faults.to_le_bytes());
        d[4..6].copy_from_slice(&self.rejected.to_le_bytes());
        d[6..8].copy_from_slice(&self.lost.to_le_bytes());
        Ok(WireFrame::new(
            map.id(FrameKind::Status(self.node)),
            false,
            &d,
        ))
    }

    fn decode(node: NodeKind, d: &[u8]) -> Result<Self, WireError> {
        check_len(STATUS, d, 8)?;
        let state = NodeState::from_u8(d[1]).ok_or(WireError::OutOfRange {
            frame: STATUS,
            field: "state",
            value: u64::from(d[1]),
            min: 0,
            max: NodeState::Stopping as u64,
        })?;
        Ok(Self {
            node,
            seq: d[0],
            state,
            faults: get_u16(d, 2),
            rejected: get_u16(d, 4),
            lost: get_u16(d, 6),
        })
    }
}

impl Message {
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        match self {
            Self::Sync(m) => m.encode(map),
            Self::Command(m) => m.encode(map),
            Self::Sensor(m) => m.encode(map),
            Self::SensorFd(m) => m.encode(map),
            Self::DelayReport(m) => m.encode(map),
            Self::Status(m) => m.encode(map),
        }
    }

    /// Decode a data payload received with identifier `id`. Does not know
    /// whether the frame was FD; use [`decode_frame`](Self::decode_frame) for that check.
    pub fn decode(id: Id, data: &[u8], map: &IdMap) -> Result<Self, WireError> {
        let kind = map.kind_of(id).ok_or_else(|| {
            let (raw, extended) = split_id(id);
            WireError::UnknownId {
                id: raw,
                extended,
                base: map.base(),
            }
        })?;
        Ok(match kind {
            FrameKind::Sync => Self::Sync(SyncFrame::decode(data)?),
            FrameKind::Command(j) => Self::Command(CommandFrame::decode(j, data)?),
            FrameKind::Sensor(i) => Self::Sensor(SensorFrame::decode(i, data)?),
            FrameKind::SensorFd => Self::SensorFd(SensorFdFrame::decode(data)?),
            FrameKind::DelayReport => Self::DelayReport(DelayReport::decode(data)?),
            FrameKind::Status(n) => Self::Status(Status::decode(n, data)?),
        })
    }

    /// Decode a received frame, also checking RTR and classic/FD format.
    pub fn decode_frame(frame: &WireFrame, map: &IdMap) -> Result<Self, WireError> {
        if frame.rtr {
            return Err(WireError::Remote { id: frame.raw_id() });
        }
        let msg = Self::decode(frame.id, frame.data(), map)?;
        let want_fd = matches!(msg, Self::SensorFd(_));
        if frame.fd != want_fd {
            return Err(WireError::Format {
                frame: msg.kind().name(),
                fd: want_fd,
            });
        }
        Ok(msg)
    }

    /// Decode a socketcan frame (error frames are rejected).
    pub fn decode_can(frame: &CanAnyFrame, map: &IdMap) -> Result<Self, WireError> {
        Self::decode_frame(&WireFrame::from_can(frame)?, map)
    }

    pub fn kind(&self) -> FrameKind {
        match self {
            Self::Sync(_) => FrameKind::Sync,
            Self::Command(c) => FrameKind::Command(c.index),
            Self::Sensor(s) => FrameKind::Sensor(s.index),
            Self::SensorFd(_) => FrameKind::SensorFd,
            Self::DelayReport(_) => FrameKind::DelayReport,
            Self::Status(s) => FrameKind::Status(s.node),
        }
    }
}
