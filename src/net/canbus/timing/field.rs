//! Where a bit of a frame is: its field, counting stuff bits (for error reports).

use super::stuffing::stuff_step;
use super::{FrameBits, crc15, header};
use crate::net::canbus::frame::Frame;

/// The field a bit of a frame belongs to (a stuff bit belongs to the field of the bit before).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Field {
    Sof,
    /// Identifier bit, numbered as in ISO 11898-1 (ID28 is the first bit sent; an 11-bit ID
    /// is ID28..ID18).
    Id(u8),
    /// Substitute remote request (extended frames).
    Srr,
    Ide,
    /// RTR (classic) or RRS (CAN FD).
    Rtr,
    /// r0, r1, FDF, res.
    Reserved,
    Brs,
    Esi,
    Dlc,
    Data,
    /// CAN FD stuff count with its parity and first two fixed stuff bits.
    StuffCount,
    /// CRC sequence (and, for CAN FD, its fixed stuff bits).
    Crc,
    CrcDelimiter,
    AckSlot,
    AckDelimiter,
    Eof,
    Intermission,
}

fn header_field(extended: bool, fd: bool, i: u32) -> Field {
    let id_base = |i: u32| Field::Id((29 - i) as u8);
    match (extended, i) {
        (_, 0) => Field::Sof,
        (_, 1..=11) => id_base(i),
        (false, 12) => Field::Rtr,
        (false, 13) => Field::Ide,
        (false, _) if !fd => {
            if i == 14 {
                Field::Reserved
            } else {
                Field::Dlc
            }
        }
        (false, 14 | 15) => Field::Reserved,
        (false, 16) => Field::Brs,
        (false, 17) => Field::Esi,
        (false, _) => Field::Dlc,
        (true, 12) => Field::Srr,
        (true, 13) => Field::Ide,
        (true, 14..=31) => Field::Id((31 - i) as u8),
        (true, 32) => Field::Rtr,
        (true, 33 | 34) => Field::Reserved,
        (true, 35) if fd => Field::Brs,
        (true, 36) if fd => Field::Esi,
        (true, _) => Field::Dlc,
    }
}

/// The field of bit `k` (0 = SOF) of `frame` as sent with its exact stuff bits and a
/// length of `bits` (bits past the stuffed region are placed by counting from the end).
/// Bit-by-bit: meant for the rare error path, not per frame.
pub fn field_of_bit(frame: &Frame, esi_passive: bool, bits: FrameBits, k: u32) -> Field {
    let total = bits.total();
    let from_end = total.saturating_sub(k);
    match from_end {
        0..=3 => return Field::Intermission,
        4..=10 => return Field::Eof,
        11 => return Field::AckDelimiter,
        12 => return Field::AckSlot,
        13 => return Field::CrcDelimiter,
        _ => {}
    }
    let (h, hn) = header(frame, esi_passive);
    let fd = frame.is_fd();
    let ext = frame.id().is_extended();
    let data = frame.payload();
    let crc = if fd { 0 } else { crc15(frame) };
    let raw_len = hn + 8 * data.len() as u32 + if fd { 0 } else { 15 };
    let raw_bit = |i: u32| -> (u8, Field) {
        if i < hn {
            (((h >> (hn - 1 - i)) & 1) as u8, header_field(ext, fd, i))
        } else if i < hn + 8 * data.len() as u32 {
            let j = i - hn;
            ((data[(j / 8) as usize] >> (7 - j % 8)) & 1, Field::Data)
        } else {
            let j = i - hn - 8 * data.len() as u32;
            (((crc >> (14 - j)) & 1) as u8, Field::Crc)
        }
    };
    let mut state = 1u8 << 2;
    let mut idx = 0u32;
    for i in 0..raw_len {
        let (b, f) = raw_bit(i);
        if idx == k {
            return f;
        }
        idx += 1;
        let (s, stuffed) = stuff_step(state, b);
        state = s;
        // FD: a stuff bit due after the last data bit is the first fixed stuff bit instead
        if stuffed && !(fd && i + 1 == raw_len) {
            if idx == k {
                return f;
            }
            idx += 1;
        }
    }
    if fd {
        if k - idx <= 5 {
            Field::StuffCount
        } else {
            Field::Crc
        }
    } else {
        Field::Crc
    }
}

#[cfg(test)]
mod tests {
    use super::super::exact_bits;
    use super::*;
    use crate::net::canbus::Id;

    #[test]
    fn fields_of_bits() {
        let f = Frame::data(Id::Standard(0x7FF), &[0xAA; 2]).unwrap();
        let b = exact_bits(&f, false);
        assert_eq!(field_of_bit(&f, false, b, 0), Field::Sof);
        assert_eq!(field_of_bit(&f, false, b, 1), Field::Id(28));
        assert_eq!(field_of_bit(&f, false, b, 5), Field::Id(24));
        // ID 0x7FF: five recessive bits, then a stuff bit (still "ID24"), then ID23
        assert_eq!(field_of_bit(&f, false, b, 6), Field::Id(24));
        assert_eq!(field_of_bit(&f, false, b, 7), Field::Id(23));
        let t = b.total();
        assert_eq!(field_of_bit(&f, false, b, t - 1), Field::Intermission);
        assert_eq!(field_of_bit(&f, false, b, t - 4), Field::Eof);
        assert_eq!(field_of_bit(&f, false, b, t - 12), Field::AckSlot);
        assert_eq!(field_of_bit(&f, false, b, t - 13), Field::CrcDelimiter);
        assert_eq!(field_of_bit(&f, false, b, t - 14), Field::Crc);
        assert_eq!(field_of_bit(&f, false, b, 25), Field::Data);
        let e = Frame::fd(Id::Extended(0x1234_5678), &[0; 20], true).unwrap();
        let eb = exact_bits(&e, false);
        // base 0x48D = 100 1000 1101: no run of five before SRR
        assert_eq!(field_of_bit(&e, false, eb, 12), Field::Srr);
        assert_eq!(field_of_bit(&e, false, eb, 13), Field::Ide);
        let t = eb.total();
        assert_eq!(field_of_bit(&e, false, eb, t - 14), Field::Crc);
    }
}
