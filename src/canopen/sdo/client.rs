//! The SDO client steps a master needs: expedited download, expedited or
//! segmented upload.

use super::server::MAX_SEGMENTED;
use super::{AbortCode, SdoRequest, SdoResponse};

/// Client-side errors.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    #[error("SDO {op} 0x{index:04X}:{sub:02X} aborted by the server: {code}")]
    Aborted {
        op: &'static str,
        index: u16,
        sub: u8,
        code: AbortCode,
    },
    #[error("SDO {op} 0x{index:04X}:{sub:02X}: no response within {timeout_ms} ms")]
    Timeout {
        op: &'static str,
        index: u16,
        sub: u8,
        timeout_ms: u64,
    },
    #[error("SDO {op} 0x{index:04X}:{sub:02X}: {what}")]
    Protocol {
        op: &'static str,
        index: u16,
        sub: u8,
        what: String,
    },
    #[error(
        "SDO download 0x{index:04X}:{sub:02X}: {len} bytes; only expedited (1..=4 bytes) downloads are \
            implemented"
    )]
    TooLong { index: u16, sub: u8, len: usize },
}

/// Expedited download request (1..=4 bytes).
pub fn download_request(index: u16, sub: u8, value: &[u8]) -> Result<[u8; 8], SdoError> {
    if value.is_empty() || value.len() > 4 {
        return Err(SdoError::TooLong {
            index,
            sub,
            len: value.len(),
        });
    }
    let mut data = [0u8; 4];
    data[..value.len()].copy_from_slice(value);
    Ok(SdoRequest::InitDownload {
        index,
        sub,
        expedited: true,
        size: Some(value.len() as u32),
        data,
    }
    .encode())
}

/// Check the server's answer to [`download_request`].
pub fn check_download_response(index: u16, sub: u8, resp: &[u8]) -> Result<(), SdoError> {
    let op = "download";
    match SdoResponse::decode(resp) {
        Ok(SdoResponse::DownloadAck { index: i, sub: s }) if (i, s) == (index, sub) => Ok(()),
        Ok(SdoResponse::Abort { code, .. }) => Err(SdoError::Aborted {
            op,
            index,
            sub,
            code,
        }),
        Ok(other) => Err(SdoError::Protocol {
            op,
            index,
            sub,
            what: format!("unexpected response {other:?}"),
        }),
        Err(e) => Err(SdoError::Protocol {
            op,
            index,
            sub,
            what: e.to_string(),
        }),
    }
}

/// Client side of one upload (expedited or segmented).
#[derive(Clone, Debug)]
pub struct Upload {
    index: u16,
    sub: u8,
    buf: Vec<u8>,
    size: Option<u32>,
    toggle: bool,
    started: bool,
}

/// What to do after feeding a response to [`Upload::on_response`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum UploadStep {
    /// Send this request and wait for the next response.
    Send([u8; 8]),
    /// Transfer complete.
    Done(Vec<u8>),
}

impl Upload {
    /// Start an upload: send the returned request.
    pub fn start(index: u16, sub: u8) -> (Self, [u8; 8]) {
        let u = Upload {
            index,
            sub,
            buf: Vec::new(),
            size: None,
            toggle: false,
            started: false,
        };
        (u, SdoRequest::InitUpload { index, sub }.encode())
    }

    pub fn index(&self) -> (u16, u8) {
        (self.index, self.sub)
    }

    pub fn on_response(&mut self, resp: &[u8]) -> Result<UploadStep, SdoError> {
        let (op, index, sub) = ("upload", self.index, self.sub);
        let proto = |what: String| SdoError::Protocol {
            op,
            index,
            sub,
            what,
        };
        let r = SdoResponse::decode(resp).map_err(|e| proto(e.to_string()))?;
        if let SdoResponse::Abort { code, .. } = r {
            return Err(SdoError::Aborted {
                op,
                index,
                sub,
                code,
            });
        }
        if !self.started {
            self.started = true;
            return match r {
                SdoResponse::UploadExpedited {
                    index: i,
                    sub: s,
                    len,
                    data,
                } if (i, s) == (index, sub) => {
                    Ok(UploadStep::Done(data[..usize::from(len)].to_vec()))
                }
                SdoResponse::UploadSegmented {
                    index: i,
                    sub: s,
                    size,
                } if (i, s) == (index, sub) => {
                    self.size = Some(size);
                    Ok(UploadStep::Send(
                        SdoRequest::UploadSegment { toggle: false }.encode(),
                    ))
                }
                other => Err(proto(format!("unexpected response {other:?}"))),
            };
        }
        match r {
            SdoResponse::UploadSegment {
                toggle,
                last,
                len,
                data,
            } => {
                if toggle != self.toggle {
                    return Err(proto("toggle bit not alternated".into()));
                }
                self.buf.extend_from_slice(&data[..usize::from(len)]);
                if self.buf.len() > MAX_SEGMENTED {
                    return Err(proto(format!("more than {MAX_SEGMENTED} bytes")));
                }
                if last {
                    if let Some(s) = self.size
                        && s != 0
                        && s as usize != self.buf.len()
                    {
                        return Err(proto(format!(
                            "size {s} announced, {} received",
                            self.buf.len()
                        )));
                    }
                    return Ok(UploadStep::Done(std::mem::take(&mut self.buf)));
                }
                self.toggle = !self.toggle;
                Ok(UploadStep::Send(
                    SdoRequest::UploadSegment {
                        toggle: self.toggle,
                    }
                    .encode(),
                ))
            }
            other => Err(proto(format!("unexpected response {other:?}"))),
        }
    }
}
