//! A small object dictionary: entries keyed by (index, sub-index) holding
//! little-endian bytes, with the CiA 301 data type, access and PDO mappability.
//! Writes from the bus ([`ObjectDictionary::write`]) check access and length;
//! the device itself updates read-only values with the `set_*` methods.

use std::collections::BTreeMap;

use super::sdo::AbortCode;

/// CiA 301 basic data types (the index in the object dictionary's 0x0001..).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataType {
    Boolean = 0x01,
    Integer8 = 0x02,
    Integer16 = 0x03,
    Integer32 = 0x04,
    Unsigned8 = 0x05,
    Unsigned16 = 0x06,
    Unsigned32 = 0x07,
    VisibleString = 0x09,
}

impl DataType {
    /// Size in bytes (`None`: variable, strings).
    pub fn size(self) -> Option<usize> {
        match self {
            Self::Boolean | Self::Integer8 | Self::Unsigned8 => Some(1),
            Self::Integer16 | Self::Unsigned16 => Some(2),
            Self::Integer32 | Self::Unsigned32 => Some(4),
            Self::VisibleString => None,
        }
    }

    pub fn is_signed(self) -> bool {
        matches!(self, Self::Integer8 | Self::Integer16 | Self::Integer32)
    }
}

/// Access type as in EDS files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Ro,
    Wo,
    Rw,
    Const,
}

impl Access {
    pub fn readable(self) -> bool {
        !matches!(self, Self::Wo)
    }
    pub fn writable(self) -> bool {
        matches!(self, Self::Wo | Self::Rw)
    }
    /// EDS spelling.
    pub fn eds(self) -> &'static str {
        match self {
            Self::Ro => "ro",
            Self::Wo => "wo",
            Self::Rw => "rw",
            Self::Const => "const",
        }
    }
}

/// One sub-object.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    pub name: &'static str,
    pub dtype: DataType,
    pub access: Access,
    pub pdo_mappable: bool,
    /// Little-endian value; exactly `dtype.size()` bytes for numeric types.
    pub data: Vec<u8>,
    /// Optional inclusive limits for integer writes from the bus.
    pub limits: Option<(i64, i64)>,
}

impl Entry {
    /// Numeric value (sign-extended for signed types); `None` for strings.
    pub fn as_i64(&self) -> Option<i64> {
        let d = &self.data;
        Some(match (self.dtype, d.len()) {
            (DataType::Integer8, 1) => i64::from(d[0] as i8),
            (DataType::Integer16, 2) => i64::from(i16::from_le_bytes([d[0], d[1]])),
            (DataType::Integer32, 4) => i64::from(i32::from_le_bytes([d[0], d[1], d[2], d[3]])),
            (DataType::Boolean | DataType::Unsigned8, 1) => i64::from(d[0]),
            (DataType::Unsigned16, 2) => i64::from(u16::from_le_bytes([d[0], d[1]])),
            (DataType::Unsigned32, 4) => i64::from(u32::from_le_bytes([d[0], d[1], d[2], d[3]])),
            _ => return None,
        })
    }
}

/// Encode `v` as `dtype` (truncating to the type's width).
pub fn encode(dtype: DataType, v: i64) -> Vec<u8> {
    match dtype.size() {
        Some(1) => vec![v as u8],
        Some(2) => (v as u16).to_le_bytes().to_vec(),
        Some(4) => (v as u32).to_le_bytes().to_vec(),
        _ => Vec::new(),
    }
}

/// The dictionary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ObjectDictionary {
    entries: BTreeMap<(u16, u8), Entry>,
}

impl ObjectDictionary {
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a numeric entry.
    #[allow(clippy::too_many_arguments)]
    pub fn add(
        &mut self,
        index: u16,
        sub: u8,
        name: &'static str,
        dtype: DataType,
        access: Access,
        pdo: bool,
        value: i64,
    ) {
        self.entries.insert(
            (index, sub),
            Entry {
                name,
                dtype,
                access,
                pdo_mappable: pdo,
                data: encode(dtype, value),
                limits: None,
            },
        );
    }

    /// Add a visible string (read-only).
    pub fn add_string(&mut self, index: u16, sub: u8, name: &'static str, value: &str) {
        self.entries.insert(
            (index, sub),
            Entry {
                name,
                dtype: DataType::VisibleString,
                access: Access::Const,
                pdo_mappable: false,
                data: value.as_bytes().to_vec(),
                limits: None,
            },
        );
    }

    /// Restrict bus writes of an integer entry to `lo..=hi`.
    pub fn limit(&mut self, index: u16, sub: u8, lo: i64, hi: i64) {
        if let Some(e) = self.entries.get_mut(&(index, sub)) {
            e.limits = Some((lo, hi));
        }
    }

    pub fn get(&self, index: u16, sub: u8) -> Option<&Entry> {
        self.entries.get(&(index, sub))
    }

    pub fn has_index(&self, index: u16) -> bool {
        self.entries
            .range((index, 0)..=(index, 255))
            .next()
            .is_some()
    }

    pub fn iter(&self) -> impl Iterator<Item = (&(u16, u8), &Entry)> {
        self.entries.iter()
    }

    /// Abort code for a missing (index, sub).
    pub fn missing(&self, index: u16) -> AbortCode {
        if self.has_index(index) {
            AbortCode::NO_SUB_INDEX
        } else {
            AbortCode::NO_OBJECT
        }
    }

    /// Bus read (SDO upload): checks existence and access.
    pub fn read(&self, index: u16, sub: u8) -> Result<&[u8], AbortCode> {
        let e = self.get(index, sub).ok_or_else(|| self.missing(index))?;
        if !e.access.readable() {
            return Err(AbortCode::WRITE_ONLY);
        }
        Ok(&e.data)
    }

    /// Bus write (SDO download, RPDO): checks existence, access, length, limits.
    pub fn write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        let missing = self.missing(index);
        let e = self.entries.get_mut(&(index, sub)).ok_or(missing)?;
        if !e.access.writable() {
            return Err(AbortCode::READ_ONLY);
        }
        match e.dtype.size() {
            Some(n) if data.len() > n => return Err(AbortCode::LENGTH_TOO_HIGH),
            Some(n) if data.len() < n => return Err(AbortCode::LENGTH_TOO_LOW),
            _ => {}
        }
        if let Some((lo, hi)) = e.limits {
            let probe = Entry {
                data: data.to_vec(),
                ..e.clone()
            };
            if let Some(v) = probe.as_i64() {
                if v > hi {
                    return Err(AbortCode::VALUE_TOO_HIGH);
                }
                if v < lo {
                    return Err(AbortCode::VALUE_TOO_LOW);
                }
            }
        }
        e.data.clear();
        e.data.extend_from_slice(data);
        Ok(())
    }

    /// Device-side write of a numeric value (ignores access); false if absent.
    pub fn set(&mut self, index: u16, sub: u8, v: i64) -> bool {
        match self.entries.get_mut(&(index, sub)) {
            Some(e) if e.dtype.size().is_some() => {
                let n = e.data.len();
                let bytes = encode(e.dtype, v);
                if n == bytes.len() {
                    e.data.copy_from_slice(&bytes);
                } else {
                    e.data = bytes;
                }
                true
            }
            _ => false,
        }
    }

    /// Numeric value, or `None` if absent / a string.
    pub fn value(&self, index: u16, sub: u8) -> Option<i64> {
        self.get(index, sub).and_then(Entry::as_i64)
    }

    /// Numeric value, 0 if absent (for entries the device itself created).
    pub fn value_or_zero(&self, index: u16, sub: u8) -> i64 {
        self.value(index, sub).unwrap_or(0)
    }
}
