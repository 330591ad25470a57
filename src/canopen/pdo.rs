//! PDOs (CiA 301 §7.2.2): mapping entries (0x1600/0x1A00 sub-objects),
//! packing/unpacking against an object dictionary, communication parameters
//! (0x1400/0x1800). Only byte-aligned mappings are supported (every CiA 402
//! object a loop needs is 8, 16 or 32 bits).

use super::od::ObjectDictionary;
use super::sdo::AbortCode;

/// One mapping entry: `index << 16 | sub << 8 | bits`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct MapEntry {
    pub index: u16,
    pub sub: u8,
    pub bits: u8,
}

impl MapEntry {
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        MapEntry { index, sub, bits }
    }
    pub fn from_u32(v: u32) -> Self {
        MapEntry {
            index: (v >> 16) as u16,
            sub: (v >> 8) as u8,
            bits: v as u8,
        }
    }
    pub fn to_u32(self) -> u32 {
        (u32::from(self.index) << 16) | (u32::from(self.sub) << 8) | u32::from(self.bits)
    }
    pub fn bytes(self) -> usize {
        usize::from(self.bits) / 8
    }
}

impl std::fmt::Display for MapEntry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "0x{:04X}:{:02X}/{}", self.index, self.sub, self.bits)
    }
}

/// A PDO's mapping: up to 8 entries, at most 64 bits in total.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PdoMap {
    pub entries: Vec<MapEntry>,
}

/// Why a mapping is not valid.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MapError {
    #[error("mapping {0} is not byte aligned (bits must be 8, 16 or 32)")]
    Unaligned(MapEntry),
    #[error("mapping needs {0} bits, a PDO carries at most 64")]
    TooLong(usize),
    #[error("mapping has {0} entries, at most 8")]
    TooMany(usize),
    #[error("mapped object {0} does not exist")]
    Missing(MapEntry),
    #[error("object {0} cannot be mapped into a PDO")]
    NotMappable(MapEntry),
    #[error("mapping {entry} has {bits} bits but the object has {size}")]
    Size {
        entry: MapEntry,
        bits: usize,
        size: usize,
    },
}

impl MapError {
    /// The SDO abort code a device answers with (CiA 301).
    pub fn abort_code(&self) -> AbortCode {
        match self {
            MapError::TooLong(_) | MapError::TooMany(_) => AbortCode::PDO_TOO_LONG,
            MapError::Missing(_) => AbortCode::NO_OBJECT,
            MapError::NotMappable(_) => AbortCode::NOT_MAPPABLE,
            MapError::Unaligned(_) | MapError::Size { .. } => AbortCode::INCOMPATIBLE,
        }
    }
}

/// Whether a PDO is received (RPDO) or transmitted (TPDO) by the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    Rpdo,
    Tpdo,
}

impl PdoMap {
    pub fn new(entries: &[MapEntry]) -> Self {
        PdoMap {
            entries: entries.to_vec(),
        }
    }

    /// Total length in bytes.
    pub fn len_bytes(&self) -> usize {
        self.entries.iter().map(|e| e.bytes()).sum()
    }

    /// Check the mapping against a dictionary (existence, mappability, size, length).
    pub fn validate(&self, od: &ObjectDictionary) -> Result<(), MapError> {
        if self.entries.len() > 8 {
            return Err(MapError::TooMany(self.entries.len()));
        }
        let mut bits = 0usize;
        for &e in &self.entries {
            if e.bits == 0 || e.bits % 8 != 0 {
                return Err(MapError::Unaligned(e));
            }
            bits += usize::from(e.bits);
            let obj = od.get(e.index, e.sub).ok_or(MapError::Missing(e))?;
            if !obj.pdo_mappable {
                return Err(MapError::NotMappable(e));
            }
            let size = obj.dtype.size().unwrap_or(0);
            if size != e.bytes() {
                return Err(MapError::Size {
                    entry: e,
                    bits: usize::from(e.bits),
                    size: size * 8,
                });
            }
        }
        if bits > 64 {
            return Err(MapError::TooLong(bits));
        }
        Ok(())
    }

    /// Pack the mapped objects of `od` (TPDO). Missing objects give zeros
    /// (the mapping was validated when it was set).
    pub fn pack(&self, od: &ObjectDictionary) -> ([u8; 8], usize) {
        let mut out = [0u8; 8];
        let mut pos = 0;
        for &e in &self.entries {
            let n = e.bytes();
            if pos + n > 8 {
                break;
            }
            if let Some(obj) = od.get(e.index, e.sub) {
                let m = n.min(obj.data.len());
                out[pos..pos + m].copy_from_slice(&obj.data[..m]);
            }
            pos += n;
        }
        (out, pos)
    }

    /// Pack from values given by a lookup (master side: its own mirror).
    pub fn pack_with(&self, mut value: impl FnMut(MapEntry) -> i64) -> ([u8; 8], usize) {
        let mut out = [0u8; 8];
        let mut pos = 0;
        for &e in &self.entries {
            let n = e.bytes();
            if pos + n > 8 {
                break;
            }
            let v = value(e).to_le_bytes();
            out[pos..pos + n].copy_from_slice(&v[..n]);
            pos += n;
        }
        (out, pos)
    }

    /// Split a received payload into (entry, bytes). Errors when the payload
    /// is shorter than the mapping (CiA 301: the PDO is not processed).
    pub fn unpack<'a>(&self, data: &'a [u8]) -> Result<Vec<(MapEntry, &'a [u8])>, PdoLengthError> {
        let need = self.len_bytes();
        if data.len() < need {
            return Err(PdoLengthError {
                got: data.len(),
                need,
            });
        }
        let mut out = Vec::with_capacity(self.entries.len());
        let mut pos = 0;
        for &e in &self.entries {
            let n = e.bytes();
            out.push((e, &data[pos..pos + n]));
            pos += n;
        }
        Ok(out)
    }
}

/// A received PDO shorter than its mapping.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("PDO has {got} data bytes, its mapping needs {need}")]
pub struct PdoLengthError {
    pub got: usize,
    pub need: usize,
}

/// Decode `bytes` (little endian) as a signed (`signed`) or unsigned integer.
pub fn le_value(bytes: &[u8], signed: bool) -> i64 {
    let mut b = [0u8; 8];
    let n = bytes.len().min(8);
    b[..n].copy_from_slice(&bytes[..n]);
    let u = u64::from_le_bytes(b);
    if signed && n > 0 && n < 8 {
        let shift = 64 - 8 * n as u32;
        ((u << shift) as i64) >> shift
    } else {
        u as i64
    }
}

/// COB-ID entry (sub 1 of 0x1400/0x1800): bit 31 set = PDO not valid,
/// bit 30 = no RTR, bit 29 = 29-bit id (not supported here).
/// PDOs per direction of a node in the predefined connection set (numbers 1..=4).
pub const PDOS: u8 = 4;

pub const COB_INVALID: u32 = 1 << 31;
pub const COB_NO_RTR: u32 = 1 << 30;
pub const COB_EXTENDED: u32 = 1 << 29;

/// Transmission types (sub 2): 0 acyclic synchronous, 1..=240 every n-th SYNC,
/// 254/255 event-driven.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transmission {
    /// 0: synchronous, acyclic (this crate: treated as every SYNC).
    SyncAcyclic,
    /// 1..=240: every n-th SYNC.
    SyncEvery(u8),
    /// 254/255: event-driven (TPDO: event timer; RPDO: applied at once).
    Event(u8),
}

impl Transmission {
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::SyncAcyclic),
            1..=240 => Some(Self::SyncEvery(v)),
            254 | 255 => Some(Self::Event(v)),
            _ => None,
        }
    }
    pub fn to_u8(self) -> u8 {
        match self {
            Self::SyncAcyclic => 0,
            Self::SyncEvery(n) | Self::Event(n) => n,
        }
    }
    pub fn is_sync(self) -> bool {
        !matches!(self, Self::Event(_))
    }
}
