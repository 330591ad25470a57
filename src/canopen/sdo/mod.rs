//! SDO (CiA 301 §7.2.4): abort codes, frame codec, a server over an
//! [`ObjectAccess`] (expedited and segmented upload and download; block
//! transfer is answered with an abort) and the client steps a master needs
//! (expedited download, expedited or segmented upload). Every SDO frame has
//! 8 data bytes; byte 0 is the command specifier.

use std::fmt;

mod client;
mod server;

pub use client::{SdoError, Upload, UploadStep, check_download_response, download_request};
pub use server::{MAX_SEGMENTED, ObjectAccess, SdoServer};

/// SDO abort code (CiA 301 Table 22).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct AbortCode(pub u32);

impl AbortCode {
    pub const TOGGLE: Self = Self(0x0503_0000);
    pub const TIMEOUT: Self = Self(0x0504_0000);
    pub const BAD_COMMAND: Self = Self(0x0504_0001);
    pub const OUT_OF_MEMORY: Self = Self(0x0504_0005);
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    pub const READ_ONLY: Self = Self(0x0601_0002);
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    pub const NOT_MAPPABLE: Self = Self(0x0604_0041);
    pub const PDO_TOO_LONG: Self = Self(0x0604_0042);
    pub const INCOMPATIBLE: Self = Self(0x0604_0043);
    pub const HARDWARE: Self = Self(0x0606_0000);
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    pub const LENGTH_TOO_HIGH: Self = Self(0x0607_0012);
    pub const LENGTH_TOO_LOW: Self = Self(0x0607_0013);
    pub const NO_SUB_INDEX: Self = Self(0x0609_0011);
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    pub const VALUE_TOO_HIGH: Self = Self(0x0609_0031);
    pub const VALUE_TOO_LOW: Self = Self(0x0609_0032);
    pub const GENERAL: Self = Self(0x0800_0000);
    pub const CANNOT_STORE: Self = Self(0x0800_0020);
    pub const LOCAL_CONTROL: Self = Self(0x0800_0021);
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    /// The standard's wording.
    pub fn describe(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write only object",
            0x0601_0002 => "attempt to write a read only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "the number and length of the objects to be mapped would exceed PDO length"
            }
            0x0604_0043 => "general parameter incompatibility reason",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed due to a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter (download only)",
            0x0609_0031 => "value of parameter written too high (download only)",
            0x0609_0032 => "value of parameter written too low (download only)",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060A_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => {
                "data cannot be transferred or stored to the application because of local control"
            }
            0x0800_0022 => {
                "data cannot be transferred or stored to the application because of the present device state"
            }
            0x0800_0023 => {
                "object dictionary dynamic generation fails or no object dictionary is present"
            }
            0x0800_0024 => "no data available",
            _ => "unknown abort code",
        }
    }
}

impl fmt::Debug for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "AbortCode(0x{:08X})", self.0)
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "0x{:08X} ({})", self.0, self.describe())
    }
}

// Command specifier layouts (byte 0).
const CCS_DOWNLOAD_SEGMENT: u8 = 0;
const CCS_INIT_DOWNLOAD: u8 = 1;
const CCS_INIT_UPLOAD: u8 = 2;
const CCS_UPLOAD_SEGMENT: u8 = 3;
const CS_ABORT: u8 = 4;
const SCS_UPLOAD_SEGMENT: u8 = 0;
const SCS_DOWNLOAD_SEGMENT: u8 = 1;
const SCS_INIT_UPLOAD: u8 = 2;
const SCS_INIT_DOWNLOAD: u8 = 3;

/// What an SDO client sends.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoRequest {
    /// Initiate download; expedited when `len` ≤ 4 bytes are inline (`size` = Some(len)),
    /// segmented otherwise (`data` unused, `size` = total if indicated).
    InitDownload {
        index: u16,
        sub: u8,
        expedited: bool,
        size: Option<u32>,
        data: [u8; 4],
    },
    DownloadSegment {
        toggle: bool,
        last: bool,
        len: u8,
        data: [u8; 7],
    },
    InitUpload {
        index: u16,
        sub: u8,
    },
    UploadSegment {
        toggle: bool,
    },
    Abort {
        index: u16,
        sub: u8,
        code: AbortCode,
    },
}

/// What an SDO server answers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SdoResponse {
    DownloadAck {
        index: u16,
        sub: u8,
    },
    DownloadSegmentAck {
        toggle: bool,
    },
    /// Expedited upload with `len` (1..=4) valid bytes.
    UploadExpedited {
        index: u16,
        sub: u8,
        len: u8,
        data: [u8; 4],
    },
    /// Segmented upload follows; `size` = total bytes.
    UploadSegmented {
        index: u16,
        sub: u8,
        size: u32,
    },
    UploadSegment {
        toggle: bool,
        last: bool,
        len: u8,
        data: [u8; 7],
    },
    Abort {
        index: u16,
        sub: u8,
        code: AbortCode,
    },
}

/// Frame-level SDO decoding errors.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoFrameError {
    #[error("SDO frame has {0} data bytes, expected 8")]
    Length(usize),
    #[error("unknown SDO command specifier 0x{0:02X}")]
    Command(u8),
}

fn mux(b: &[u8]) -> (u16, u8) {
    (u16::from_le_bytes([b[1], b[2]]), b[3])
}

fn put_mux(out: &mut [u8; 8], index: u16, sub: u8) {
    out[1..3].copy_from_slice(&index.to_le_bytes());
    out[3] = sub;
}

impl SdoRequest {
    pub fn encode(&self) -> [u8; 8] {
        let mut o = [0u8; 8];
        match *self {
            SdoRequest::InitDownload {
                index,
                sub,
                expedited,
                size,
                data,
            } => {
                let mut cs = CCS_INIT_DOWNLOAD << 5;
                if expedited {
                    cs |= 0x02;
                    if let Some(n) = size {
                        cs |= 0x01 | (((4 - n.clamp(1, 4)) as u8) << 2);
                    }
                    o[4..8].copy_from_slice(&data);
                } else if let Some(n) = size {
                    cs |= 0x01;
                    o[4..8].copy_from_slice(&n.to_le_bytes());
                }
                o[0] = cs;
                put_mux(&mut o, index, sub);
            }
            SdoRequest::DownloadSegment {
                toggle,
                last,
                len,
                data,
            } => {
                o[0] = (CCS_DOWNLOAD_SEGMENT << 5)
                    | (u8::from(toggle) << 4)
                    | ((7 - len.min(7)) << 1)
                    | u8::from(last);
                o[1..8].copy_from_slice(&data);
            }
            SdoRequest::InitUpload { index, sub } => {
                o[0] = CCS_INIT_UPLOAD << 5;
                put_mux(&mut o, index, sub);
            }
            SdoRequest::UploadSegment { toggle } => {
                o[0] = (CCS_UPLOAD_SEGMENT << 5) | (u8::from(toggle) << 4)
            }
            SdoRequest::Abort { index, sub, code } => {
                o[0] = CS_ABORT << 5;
                put_mux(&mut o, index, sub);
                o[4..8].copy_from_slice(&code.0.to_le_bytes());
            }
        }
        o
    }

    pub fn decode(b: &[u8]) -> Result<Self, SdoFrameError> {
        if b.len() != 8 {
            return Err(SdoFrameError::Length(b.len()));
        }
        let (index, sub) = mux(b);
        let d4 = [b[4], b[5], b[6], b[7]];
        Ok(match b[0] >> 5 {
            CCS_INIT_DOWNLOAD => {
                let e = b[0] & 0x02 != 0;
                let s = b[0] & 0x01 != 0;
                let size = match (e, s) {
                    (true, true) => Some(4 - u32::from((b[0] >> 2) & 3)),
                    (false, true) => Some(u32::from_le_bytes(d4)),
                    _ => None,
                };
                SdoRequest::InitDownload {
                    index,
                    sub,
                    expedited: e,
                    size,
                    data: d4,
                }
            }
            CCS_DOWNLOAD_SEGMENT => {
                let mut data = [0u8; 7];
                data.copy_from_slice(&b[1..8]);
                SdoRequest::DownloadSegment {
                    toggle: b[0] & 0x10 != 0,
                    last: b[0] & 0x01 != 0,
                    len: 7 - ((b[0] >> 1) & 7),
                    data,
                }
            }
            CCS_INIT_UPLOAD => SdoRequest::InitUpload { index, sub },
            CCS_UPLOAD_SEGMENT => SdoRequest::UploadSegment {
                toggle: b[0] & 0x10 != 0,
            },
            CS_ABORT => SdoRequest::Abort {
                index,
                sub,
                code: AbortCode(u32::from_le_bytes(d4)),
            },
            _ => return Err(SdoFrameError::Command(b[0])),
        })
    }
}

impl SdoResponse {
    pub fn encode(&self) -> [u8; 8] {
        let mut o = [0u8; 8];
        match *self {
            SdoResponse::DownloadAck { index, sub } => {
                o[0] = SCS_INIT_DOWNLOAD << 5;
                put_mux(&mut o, index, sub);
            }
            SdoResponse::DownloadSegmentAck { toggle } => {
                o[0] = (SCS_DOWNLOAD_SEGMENT << 5) | (u8::from(toggle) << 4)
            }
            SdoResponse::UploadExpedited {
                index,
                sub,
                len,
                data,
            } => {
                o[0] = (SCS_INIT_UPLOAD << 5) | ((4 - len.clamp(1, 4)) << 2) | 0x03;
                put_mux(&mut o, index, sub);
                o[4..8].copy_from_slice(&data);
            }
            SdoResponse::UploadSegmented { index, sub, size } => {
                o[0] = (SCS_INIT_UPLOAD << 5) | 0x01;
                put_mux(&mut o, index, sub);
                o[4..8].copy_from_slice(&size.to_le_bytes());
            }
            SdoResponse::UploadSegment {
                toggle,
                last,
                len,
                data,
            } => {
                o[0] = (SCS_UPLOAD_SEGMENT << 5)
                    | (u8::from(toggle) << 4)
                    | ((7 - len.min(7)) << 1)
                    | u8::from(last);
                o[1..8].copy_from_slice(&data);
            }
            SdoResponse::Abort { index, sub, code } => {
                o[0] = CS_ABORT << 5;
                put_mux(&mut o, index, sub);
                o[4..8].copy_from_slice(&code.0.to_le_bytes());
            }
        }
        o
    }

    /// Decode a server response. Segment responses carry no multiplexer,
    /// so they are told apart from initiate responses by the specifier only.
    pub fn decode(b: &[u8]) -> Result<Self, SdoFrameError> {
        if b.len() != 8 {
            return Err(SdoFrameError::Length(b.len()));
        }
        let (index, sub) = mux(b);
        let d4 = [b[4], b[5], b[6], b[7]];
        Ok(match b[0] >> 5 {
            SCS_INIT_DOWNLOAD => SdoResponse::DownloadAck { index, sub },
            SCS_DOWNLOAD_SEGMENT => SdoResponse::DownloadSegmentAck {
                toggle: b[0] & 0x10 != 0,
            },
            SCS_INIT_UPLOAD => {
                let e = b[0] & 0x02 != 0;
                let s = b[0] & 0x01 != 0;
                if e {
                    let len = if s { 4 - ((b[0] >> 2) & 3) } else { 4 };
                    SdoResponse::UploadExpedited {
                        index,
                        sub,
                        len,
                        data: d4,
                    }
                } else {
                    SdoResponse::UploadSegmented {
                        index,
                        sub,
                        size: if s { u32::from_le_bytes(d4) } else { 0 },
                    }
                }
            }
            SCS_UPLOAD_SEGMENT => {
                let mut data = [0u8; 7];
                data.copy_from_slice(&b[1..8]);
                SdoResponse::UploadSegment {
                    toggle: b[0] & 0x10 != 0,
                    last: b[0] & 0x01 != 0,
                    len: 7 - ((b[0] >> 1) & 7),
                    data,
                }
            }
            CS_ABORT => SdoResponse::Abort {
                index,
                sub,
                code: AbortCode(u32::from_le_bytes(d4)),
            },
            _ => return Err(SdoFrameError::Command(b[0])),
        })
    }
}
