//! The SDO server: expedited and segmented upload and download over an
//! [`ObjectAccess`]; block transfer is answered with an abort.

use super::{AbortCode, SdoRequest, SdoResponse, mux};

/// What an SDO server reads and writes (the device decides what a write means).
pub trait ObjectAccess {
    fn sdo_read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, AbortCode>;
    fn sdo_write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode>;
}

/// Largest segmented download the server accepts.
pub const MAX_SEGMENTED: usize = 1024;

#[derive(Clone, Debug, PartialEq, Eq)]
enum Transfer {
    Idle,
    Upload {
        index: u16,
        sub: u8,
        data: Vec<u8>,
        pos: usize,
        toggle: bool,
    },
    Download {
        index: u16,
        sub: u8,
        buf: Vec<u8>,
        size: Option<u32>,
        toggle: bool,
    },
}

/// SDO server for one channel (one client at a time, as CiA 301 has it).
#[derive(Clone, Debug)]
pub struct SdoServer {
    transfer: Transfer,
    /// Requests that were answered with an abort (counted for logs).
    pub aborts: u64,
    /// Frames that could not be decoded at all.
    pub malformed: u64,
}

impl Default for SdoServer {
    fn default() -> Self {
        Self::new()
    }
}

impl SdoServer {
    pub fn new() -> Self {
        SdoServer {
            transfer: Transfer::Idle,
            aborts: 0,
            malformed: 0,
        }
    }

    /// True while a segmented transfer is in progress.
    pub fn busy(&self) -> bool {
        self.transfer != Transfer::Idle
    }

    /// Forget a transfer in progress (timeout, NMT reset).
    pub fn reset(&mut self) {
        self.transfer = Transfer::Idle;
    }

    /// Handle one request frame; returns the response payload (none for a
    /// client abort). A frame that is not 8 bytes long is answered with an
    /// abort, since the client is waiting for something.
    pub fn handle(&mut self, frame: &[u8], od: &mut dyn ObjectAccess) -> Option<[u8; 8]> {
        let req = match SdoRequest::decode(frame) {
            Ok(r) => r,
            Err(_) => {
                self.malformed += 1;
                self.transfer = Transfer::Idle;
                let (index, sub) = if frame.len() >= 4 { mux(frame) } else { (0, 0) };
                return Some(self.abort(index, sub, AbortCode::BAD_COMMAND));
            }
        };
        let resp = match req {
            SdoRequest::Abort { .. } => {
                self.transfer = Transfer::Idle;
                return None;
            }
            SdoRequest::InitUpload { index, sub } => {
                self.transfer = Transfer::Idle;
                match od.sdo_read(index, sub) {
                    Err(code) => return Some(self.abort(index, sub, code)),
                    Ok(data) if data.is_empty() => {
                        // zero-length: segmented with size 0, one empty last segment
                        self.transfer = Transfer::Upload {
                            index,
                            sub,
                            data,
                            pos: 0,
                            toggle: false,
                        };
                        SdoResponse::UploadSegmented {
                            index,
                            sub,
                            size: 0,
                        }
                    }
                    Ok(data) if data.len() <= 4 => {
                        let mut d = [0u8; 4];
                        d[..data.len()].copy_from_slice(&data);
                        SdoResponse::UploadExpedited {
                            index,
                            sub,
                            len: data.len() as u8,
                            data: d,
                        }
                    }
                    Ok(data) => {
                        let size = data.len() as u32;
                        self.transfer = Transfer::Upload {
                            index,
                            sub,
                            data,
                            pos: 0,
                            toggle: false,
                        };
                        SdoResponse::UploadSegmented { index, sub, size }
                    }
                }
            }
            SdoRequest::UploadSegment { toggle } => match &mut self.transfer {
                Transfer::Upload {
                    index,
                    sub,
                    data,
                    pos,
                    toggle: expected,
                } => {
                    let (index, sub) = (*index, *sub);
                    if toggle != *expected {
                        self.transfer = Transfer::Idle;
                        return Some(self.abort(index, sub, AbortCode::TOGGLE));
                    }
                    let n = (data.len() - *pos).min(7);
                    let mut seg = [0u8; 7];
                    seg[..n].copy_from_slice(&data[*pos..*pos + n]);
                    *pos += n;
                    *expected = !*expected;
                    let last = *pos >= data.len();
                    if last {
                        self.transfer = Transfer::Idle;
                    }
                    SdoResponse::UploadSegment {
                        toggle,
                        last,
                        len: n as u8,
                        data: seg,
                    }
                }
                _ => return Some(self.abort(0, 0, AbortCode::BAD_COMMAND)),
            },
            SdoRequest::InitDownload {
                index,
                sub,
                expedited: true,
                size,
                data,
            } => {
                self.transfer = Transfer::Idle;
                let n = size.unwrap_or(4) as usize;
                match od.sdo_write(index, sub, &data[..n]) {
                    Ok(()) => SdoResponse::DownloadAck { index, sub },
                    Err(code) => return Some(self.abort(index, sub, code)),
                }
            }
            SdoRequest::InitDownload {
                index,
                sub,
                expedited: false,
                size,
                ..
            } => {
                if size.is_some_and(|s| s as usize > MAX_SEGMENTED) {
                    self.transfer = Transfer::Idle;
                    return Some(self.abort(index, sub, AbortCode::OUT_OF_MEMORY));
                }
                self.transfer = Transfer::Download {
                    index,
                    sub,
                    buf: Vec::new(),
                    size,
                    toggle: false,
                };
                SdoResponse::DownloadAck { index, sub }
            }
            SdoRequest::DownloadSegment {
                toggle,
                last,
                len,
                data,
            } => match &mut self.transfer {
                Transfer::Download {
                    index,
                    sub,
                    buf,
                    size,
                    toggle: expected,
                } => {
                    let (index, sub) = (*index, *sub);
                    if toggle != *expected {
                        self.transfer = Transfer::Idle;
                        return Some(self.abort(index, sub, AbortCode::TOGGLE));
                    }
                    buf.extend_from_slice(&data[..usize::from(len)]);
                    *expected = !*expected;
                    if buf.len() > MAX_SEGMENTED {
                        self.transfer = Transfer::Idle;
                        return Some(self.abort(index, sub, AbortCode::OUT_OF_MEMORY));
                    }
                    if last {
                        let buf = std::mem::take(buf);
                        let size = *size;
                        self.transfer = Transfer::Idle;
                        if size.is_some_and(|s| s as usize != buf.len()) {
                            return Some(self.abort(index, sub, AbortCode::LENGTH_MISMATCH));
                        }
                        if let Err(code) = od.sdo_write(index, sub, &buf) {
                            return Some(self.abort(index, sub, code));
                        }
                    }
                    SdoResponse::DownloadSegmentAck { toggle }
                }
                _ => return Some(self.abort(0, 0, AbortCode::BAD_COMMAND)),
            },
        };
        Some(resp.encode())
    }

    fn abort(&mut self, index: u16, sub: u8, code: AbortCode) -> [u8; 8] {
        self.aborts += 1;
        SdoResponse::Abort { index, sub, code }.encode()
    }
}
