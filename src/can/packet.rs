//! The packetized command (packetized predictive control, `[packetized]`;
//! docs/protocol.md, "Packetized commands"): one CAN FD frame on the
//! COMMAND_j identifier carrying a horizon of N inputs u(k), û(k+1), …,
//! û(k+N−1) computed from sample k.
//!
//! | bytes | field |
//! |---|---|
//! | 0–3 | the COMMAND header: seq (8 bits), t_us (20 bits), sample_ref (4 bits) |
//! | 4 | N − 1 in bits 0–3 (N = 1 … 14); bits 4–7 reserved, 0 |
//! | 5–7 | reserved, 0 |
//! | 8 … 8+4·N−1 | the N inputs, f32, finite |
//! | rest | padding, 0 |
//!
//! Length = the smallest CAN FD length ≥ 8 + 4·N ([`CommandPacket::len_for`]).
//! Decoding is strict: every malformed frame is a [`WireError`] naming why.
//!
//! ```
//! use dsmc_can::can::{IdMap, packet::CommandPacket};
//! let map = IdMap::default();
//! let p = CommandPacket::new(7, 0, 3, 0x12345, &[1.0, 0.5, 0.25]).unwrap();
//! let f = p.encode(&map).unwrap();
//! assert_eq!((f.raw_id(), f.len, f.fd), (0x104, 20, true));
//! assert_eq!(CommandPacket::decode(&f, &map).unwrap(), p);
//! ```

use super::frame::{CommandFrame, STAMP_MASK, WireFrame, fd_len};
use super::ids::{FrameKind, IdMap, MAX_INPUTS};
use super::wire_error::WireError;
use crate::control::ppc::MAX_HORIZON;

const NAME: &str = "COMMAND packet";

/// One packetized command: the COMMAND header and N inputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandPacket {
    /// Command counter mod 256.
    pub seq: u8,
    /// Input index j (< [`MAX_INPUTS`]): selects the COMMAND_j identifier.
    pub index: u8,
    /// Low 4 bits of the `seq` of the sample the horizon was computed from.
    pub sample_ref: u8,
    /// Controller transmit time, CLOCK_REALTIME µs mod 2^20.
    pub t_us: u32,
    /// N, 1 ..= [`MAX_HORIZON`].
    pub n: u8,
    /// u(k), û(k+1), …; entries from `n` on are 0.
    pub inputs: [f32; MAX_HORIZON],
}

impl CommandPacket {
    /// A packet of `inputs` (1 ..= 14 of them, checked when encoding).
    pub fn new(
        seq: u8,
        index: u8,
        sample_ref: u8,
        t_us: u32,
        inputs: &[f32],
    ) -> Result<CommandPacket, WireError> {
        range("N", inputs.len() as u64, 1, MAX_HORIZON as u64)?;
        let mut v = [0f32; MAX_HORIZON];
        v[..inputs.len()].copy_from_slice(inputs);
        Ok(CommandPacket {
            seq,
            index,
            sample_ref,
            t_us,
            n: inputs.len() as u8,
            inputs: v,
        })
    }

    /// Data length of a packet of `n` inputs: the smallest CAN FD length ≥ 8 + 4·n
    /// (12, 16, 20, 24, 32, 32, 48, 48, 48, 48, 64, 64, 64, 64 for n = 1 … 14).
    pub fn len_for(n: usize) -> usize {
        fd_len(8 + 4 * n)
    }

    /// The N inputs.
    pub fn horizon(&self) -> &[f32] {
        &self.inputs[..usize::from(self.n)]
    }

    /// The header as a classic command carrying u(k), the first input.
    pub fn command(&self) -> CommandFrame {
        CommandFrame {
            seq: self.seq,
            index: self.index,
            sample_ref: self.sample_ref,
            t_us: self.t_us,
            u: self.inputs[0],
        }
    }

    /// The CAN FD frame (with the FDF flag, as Linux marks FD frames).
    pub fn encode(&self, map: &IdMap) -> Result<WireFrame, WireError> {
        range("index", u64::from(self.index), 0, MAX_INPUTS as u64 - 1)?;
        range("sample_ref", u64::from(self.sample_ref), 0, 15)?;
        range("t_us", u64::from(self.t_us), 0, u64::from(STAMP_MASK))?;
        let n = usize::from(self.n);
        range("N", n as u64, 1, MAX_HORIZON as u64)?;
        let mut d = [0u8; 64];
        d[0] = self.seq;
        let h = (self.t_us & STAMP_MASK) | u32::from(self.sample_ref) << 20;
        d[1..4].copy_from_slice(&h.to_le_bytes()[..3]);
        d[4] = self.n - 1;
        for (i, v) in self.horizon().iter().enumerate() {
            if !v.is_finite() {
                return Err(WireError::NotFinite {
                    frame: NAME,
                    field: "input",
                });
            }
            d[8 + 4 * i..12 + 4 * i].copy_from_slice(&v.to_le_bytes());
        }
        Ok(WireFrame::new(
            map.id(FrameKind::Command(self.index)),
            true,
            &d[..Self::len_for(n)],
        ))
    }

    /// Decode a received frame: a CAN FD data frame on a COMMAND_j identifier
    /// of `map`, its length the one its N implies, reserved bits and padding
    /// zero, every input finite.
    pub fn decode(frame: &WireFrame, map: &IdMap) -> Result<CommandPacket, WireError> {
        if frame.rtr {
            return Err(WireError::Remote { id: frame.raw_id() });
        }
        let Some(FrameKind::Command(index)) = map.kind_of(frame.id) else {
            let (id, extended) = (frame.raw_id(), frame.is_extended());
            return Err(WireError::UnknownId {
                id,
                extended,
                base: map.base(),
            });
        };
        if !frame.fd {
            return Err(WireError::Format {
                frame: NAME,
                fd: true,
            });
        }
        let d = frame.data();
        if d.len() < 8 {
            return Err(WireError::Dlc {
                frame: NAME,
                expected: Self::len_for(1) as u8,
                got: d.len() as u8,
            });
        }
        if d[4] & 0xF0 != 0 {
            return Err(WireError::Reserved {
                frame: NAME,
                byte: 4,
            });
        }
        let n = usize::from(d[4] & 0x0F) + 1;
        range("N", n as u64, 1, MAX_HORIZON as u64)?;
        if d.len() != Self::len_for(n) {
            return Err(WireError::Dlc {
                frame: NAME,
                expected: Self::len_for(n) as u8,
                got: d.len() as u8,
            });
        }
        let end = 8 + 4 * n;
        if let Some(pos) = d[5..8]
            .iter()
            .position(|b| *b != 0)
            .map(|p| p + 5)
            .or_else(|| d[end..].iter().position(|b| *b != 0).map(|p| p + end))
        {
            return Err(WireError::Reserved {
                frame: NAME,
                byte: pos as u8,
            });
        }
        let mut inputs = [0f32; MAX_HORIZON];
        for (i, v) in inputs[..n].iter_mut().enumerate() {
            let at = 8 + 4 * i;
            *v = f32::from_le_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]]);
            if !v.is_finite() {
                return Err(WireError::NotFinite {
                    frame: NAME,
                    field: "input",
                });
            }
        }
        let h = u32::from_le_bytes([d[1], d[2], d[3], 0]);
        Ok(CommandPacket {
            seq: d[0],
            index,
            sample_ref: (h >> 20) as u8,
            t_us: h & STAMP_MASK,
            n: n as u8,
            inputs,
        })
    }
}

fn range(field: &'static str, v: u64, min: u64, max: u64) -> Result<(), WireError> {
    if v < min || v > max {
        return Err(WireError::OutOfRange {
            frame: NAME,
            field,
            value: v,
            min,
            max,
        });
    }
    Ok(())
}
