//! CAN identifier map of one control loop (see docs/protocol.md, "ID map").
//!
//! A loop owns a block of 32 identifiers starting at `base` (a multiple of
//! 0x20). Offsets are ordered by priority (lower ID wins arbitration):
//! SYNC, commands, sensor samples, then delay reports, then status.

use super::wire_error::WireError;
use socketcan::{ExtendedId, Id, StandardId};

/// Number of identifiers one loop owns.
pub const BLOCK: u32 = 0x20;
/// Default base: loop 0 uses 0x100..=0x11F (this is the base in dbc/dsmc.dbc).
pub const DEFAULT_BASE: u32 = 0x100;
/// Most state components one sample can carry (classic packets or one FD frame).
pub use crate::control::limits::MAX_STATES;
/// Most command packets (inputs) per command.
pub const MAX_INPUTS: usize = 4;

/// Offsets inside the block.
pub mod offset {
    pub const SYNC: u32 = 0x00;
    pub const COMMAND0: u32 = 0x04;
    pub const SENSOR0: u32 = 0x08;
    pub const SENSOR_FD: u32 = 0x10;
    pub const DELAY_REPORT: u32 = 0x14;
    pub const STATUS0: u32 = 0x18;
}

/// Which node sent a status/heartbeat frame (part of its ID, so no two nodes
/// ever transmit the same identifier).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum NodeKind {
    Controller = 0,
    Plant = 1,
    Gateway = 2,
    /// A monitor/tool (e.g. a test peer).
    Monitor = 3,
}

impl NodeKind {
    pub fn from_index(i: u8) -> Option<Self> {
        Some(match i {
            0 => Self::Controller,
            1 => Self::Plant,
            2 => Self::Gateway,
            3 => Self::Monitor,
            _ => return None,
        })
    }
}

/// The kind of frame an identifier carries, with its packet index where frames
/// of one kind use several IDs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FrameKind {
    Sync,
    /// Command packet `j` (input `j`), `j < MAX_INPUTS`.
    Command(u8),
    /// Classic sensor packet `i` (state/output component `i`), `i < MAX_STATES`.
    Sensor(u8),
    /// CAN FD sensor frame carrying the whole sample.
    SensorFd,
    DelayReport,
    Status(NodeKind),
}

impl FrameKind {
    /// Offset of this kind inside the loop's block.
    pub fn offset(self) -> u32 {
        match self {
            Self::Sync => offset::SYNC,
            Self::Command(j) => offset::COMMAND0 + u32::from(j),
            Self::Sensor(i) => offset::SENSOR0 + u32::from(i),
            Self::SensorFd => offset::SENSOR_FD,
            Self::DelayReport => offset::DELAY_REPORT,
            Self::Status(n) => offset::STATUS0 + n as u32,
        }
    }

    /// Inverse of [`offset`](Self::offset); `None` for reserved offsets.
    pub fn from_offset(off: u32) -> Option<Self> {
        Some(match off {
            offset::SYNC => Self::Sync,
            0x04..=0x07 => Self::Command((off - offset::COMMAND0) as u8),
            0x08..=0x0F => Self::Sensor((off - offset::SENSOR0) as u8),
            offset::SENSOR_FD => Self::SensorFd,
            offset::DELAY_REPORT => Self::DelayReport,
            0x18..=0x1B => Self::Status(NodeKind::from_index((off - offset::STATUS0) as u8)?),
            _ => return None,
        })
    }

    /// Message name as in dbc/dsmc.dbc.
    pub fn name(self) -> &'static str {
        match self {
            Self::Sync => "SYNC",
            Self::Command(_) => "COMMAND",
            Self::Sensor(_) => "SENSOR",
            Self::SensorFd => "SENSOR_FD",
            Self::DelayReport => "DELAY_REPORT",
            Self::Status(_) => "STATUS",
        }
    }

    /// Control-relevant frames (the ones a gateway delays and that carry a
    /// sample/command sequence counter); reports and status are not.
    pub fn is_control(self) -> bool {
        matches!(
            self,
            Self::Sync | Self::Command(_) | Self::Sensor(_) | Self::SensorFd
        )
    }
}

/// The identifiers of one loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct IdMap {
    base: u32,
    extended: bool,
}

impl Default for IdMap {
    fn default() -> Self {
        Self {
            base: DEFAULT_BASE,
            extended: false,
        }
    }
}

impl IdMap {
    /// 11-bit identifiers from `base` (multiple of 0x20, at most 0x7E0).
    pub fn new(base: u32) -> Result<Self, WireError> {
        Self::build(base, false)
    }

    /// 29-bit identifiers from `base` (multiple of 0x20, block within 0x1FFFFFFF).
    pub fn new_extended(base: u32) -> Result<Self, WireError> {
        Self::build(base, true)
    }

    fn build(base: u32, extended: bool) -> Result<Self, WireError> {
        let max = if extended { 0x1FFF_FFFF } else { 0x7FF };
        if !base.is_multiple_of(BLOCK) {
            return Err(WireError::BadIdMap {
                base,
                reason: "base must be a multiple of 0x20",
            });
        }
        if base + BLOCK - 1 > max {
            return Err(WireError::BadIdMap {
                base,
                reason: if extended {
                    "block base..base+0x1F exceeds 0x1FFFFFFF"
                } else {
                    "block base..base+0x1F exceeds the 11-bit range 0x7FF"
                },
            });
        }
        Ok(Self { base, extended })
    }

    pub fn base(&self) -> u32 {
        self.base
    }

    pub fn is_extended(&self) -> bool {
        self.extended
    }

    /// Raw identifier (without flags) of a frame kind.
    pub fn raw_id(&self, kind: FrameKind) -> u32 {
        self.base + kind.offset()
    }

    /// Identifier of a frame kind.
    pub fn id(&self, kind: FrameKind) -> Id {
        let raw = self.raw_id(kind);
        // In range by construction (checked in `build`).
        if self.extended {
            Id::Extended(ExtendedId::new(raw).unwrap_or(ExtendedId::ZERO))
        } else {
            Id::Standard(StandardId::new(raw as u16).unwrap_or(StandardId::ZERO))
        }
    }

    /// Frame kind of an identifier, if it belongs to this loop.
    pub fn kind_of(&self, id: Id) -> Option<FrameKind> {
        let (raw, ext) = split_id(id);
        if ext != self.extended || raw < self.base || raw >= self.base + BLOCK {
            return None;
        }
        FrameKind::from_offset(raw - self.base)
    }

    /// `(id, mask)` kernel filter matching exactly one frame kind.
    pub fn filter(&self, kind: FrameKind) -> (u32, u32) {
        self.mask_filter(self.raw_id(kind), 0)
    }

    /// `(id, mask)` filter for all classic sensor packets (offsets 0x08..0x0F).
    pub fn sensor_filter(&self) -> (u32, u32) {
        self.mask_filter(self.base + offset::SENSOR0, 0x7)
    }

    /// `(id, mask)` filter for all command packets (offsets 0x04..0x07).
    pub fn command_filter(&self) -> (u32, u32) {
        self.mask_filter(self.base + offset::COMMAND0, 0x3)
    }

    /// `(id, mask)` filter for all status frames (offsets 0x18..0x1B).
    pub fn status_filter(&self) -> (u32, u32) {
        self.mask_filter(self.base + offset::STATUS0, 0x3)
    }

    /// `(id, mask)` filter for the whole block of this loop.
    pub fn block_filter(&self) -> (u32, u32) {
        self.mask_filter(self.base, BLOCK - 1)
    }

    /// SocketCAN filter words: the EFF flag is part of id and mask so that
    /// 11-bit filters never match 29-bit frames and vice versa.
    fn mask_filter(&self, id: u32, dont_care: u32) -> (u32, u32) {
        const EFF: u32 = 0x8000_0000;
        const RTR: u32 = 0x4000_0000;
        if self.extended {
            (id | EFF, (0x1FFF_FFFF & !dont_care) | EFF | RTR)
        } else {
            (id, (0x7FF & !dont_care) | EFF | RTR)
        }
    }
}

/// `(raw id, is_extended)` of an identifier.
pub fn split_id(id: Id) -> (u32, bool) {
    match id {
        Id::Standard(s) => (u32::from(s.as_raw()), false),
        Id::Extended(e) => (e.as_raw(), true),
    }
}
