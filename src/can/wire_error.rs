//! Why a frame could not be encoded or decoded: the wire layer's error, shared
//! by the ID map ([`super::ids`]) and the codec ([`super::codec`]).

/// Why a frame could not be encoded or decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    #[error("CAN ID 0x{id:X}{} is not a frame of the loop with base 0x{base:X}", if *.extended { " \
        (29-bit)" } else { "" })]
    UnknownId { id: u32, extended: bool, base: u32 },
    #[error("{frame}: data length {got}, expected {expected}")]
    Dlc {
        frame: &'static str,
        expected: u8,
        got: u8,
    },
    #[error("{frame}: {field} is NaN or infinite")]
    NotFinite {
        frame: &'static str,
        field: &'static str,
    },
    #[error("{frame}: {field} = {value} out of range {min}..={max}")]
    OutOfRange {
        frame: &'static str,
        field: &'static str,
        value: u64,
        min: u64,
        max: u64,
    },
    #[error("{frame}: packet index {index} not below packet count {count}")]
    IndexNotBelowCount {
        frame: &'static str,
        index: u8,
        count: u8,
    },
    #[error("{frame}: reserved bits set in byte {byte}")]
    Reserved { frame: &'static str, byte: u8 },
    #[error("{frame}: dropped report must carry delay 0")]
    Inconsistent { frame: &'static str },
    #[error("{frame}: must be sent as a {} frame", if *.fd { "CAN FD" } else { "classic CAN" })]
    Format { frame: &'static str, fd: bool },
    #[error("remote (RTR) frame with ID 0x{id:X}: this protocol uses no remote frames")]
    Remote { id: u32 },
    #[error("CAN error frame (class 0x{class:X}) is not a data frame")]
    ErrorFrame { class: u32 },
    #[error("invalid CAN ID map base 0x{base:X}: {reason}")]
    BadIdMap { base: u32, reason: &'static str },
}
