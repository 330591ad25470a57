//! Frame lengths on the wire, in bits, and bit times.
//!
//! The one home of CAN frame timing in this crate (the bench's bus-load table uses it).
//!
//! **Fields** (ISO 11898-1:2015, clause 10.4; the Linux kernel's `include/linux/can/length.h`
//! lists the same):
//!
//! | format | stuffed by dynamic stuffing | then |
//! |---|---|---|
//! | classic base (CBFF) | SOF 1, ID 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15 | CRC del 1, ACK 1, ACK del 1, EOF 7 |
//! | classic extended (CEFF) | SOF 1, ID 11, SRR 1, IDE 1, ID 18, RTR 1, r1 1, r0 1, DLC 4, data 8n, CRC 15 | same |
//! | FD base (FBFF) | SOF 1, ID 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4, data 8n | stuff count 4 + CRC 17 (n ≤ 16) or 21, with 6 or 7 fixed stuff bits; CRC del 1, ACK 1, ACK del 1, EOF 7 |
//! | FD extended (FEFF) | SOF 1, ID 11, SRR 1, IDE 1, ID 18, RRS 1, FDF 1, res 1, BRS 1, ESI 1, DLC 4, data 8n | same |
//!
//! Every frame is followed by the 3-bit intermission (interframe space); a length here
//! *includes* it, as Davis et al. (2007) count it, so back-to-back frames start every
//! `total()` bits.
//!
//! **Stuffing rules** (ISO 11898-1:2015, 10.5):
//! * dynamic stuffing: after five consecutive bits of equal value the transmitter inserts
//!   one bit of the opposite value; the stuff bit counts towards the next run. Classic
//!   frames are stuffed from SOF to the end of the CRC sequence (a stuff bit due after the
//!   last CRC bit is sent); FD frames from SOF to the end of the data field;
//! * FD only: the CRC field (stuff count + CRC) has fixed stuff bits, one before the stuff
//!   count and one after every fourth bit, each the complement of the bit before: 6 with
//!   CRC-17, 7 with CRC-21. A dynamic stuff bit due after the last data bit is *not* sent:
//!   the first fixed stuff bit takes its place, and the stuff count does not count it;
//! * the stuff count is the number of dynamic stuff bits modulo 8, Gray-coded, plus parity;
//!   it does not change the length.
//!
//! So the classic length depends on the CRC-15 (computed here; polynomial 0x4599, initial
//! value 0, over the unstuffed bits SOF..data), the FD length does not (its CRC field is
//! fixed-stuffed) but depends on ESI, which is recessive when the transmitter is error
//! passive.
//!
//! **Bit rates.** FD frames with BRS send the bits after BRS up to the end of the CRC
//! sequence at the data bit rate; the switch happens at the sample points of BRS and of the
//! CRC delimiter, which this model counts at the nominal rate (an error below one nominal
//! bit per frame). A stuff bit after BRS is in the data phase.
//!
//! **Worst case** (for analysis): dynamic stuffing of an L-bit region adds at most
//! ⌊(L − 1)/4⌋ bits (alternating runs of four after the first bit). Classic:
//! C = 47 + 8n + ⌊(34 + 8n − 1)/4⌋ bits with 11-bit IDs and 67 + 8n + ⌊(54 + 8n − 1)/4⌋ with
//! 29-bit IDs (Davis, Burns, Bril, Lukkien, *Controller Area Network (CAN) schedulability
//! analysis: Refuted, revisited and revised*, Real-Time Systems 35(3), 2007, section 2).
//! FD: the same bound over header + data (L = 22 + 8n or 41 + 8n), plus the fixed-length
//! CRC field, as Linux's `can_frame_bits(is_fd, …, bitstuffing = true, intermission = true)`.
//!
//! | file | job |
//! |---|---|
//! | `mod.rs` | field sizes, the exact, worst-case and unstuffed lengths |
//! | `stuffing.rs` | table-driven dynamic stuffing and CRC-15 |
//! | `field.rs` | the field a bit belongs to (error reports) |
//! | `bittime.rs` | bit times: durations and bit positions in ns |

mod bittime;
mod field;
mod stuffing;

pub use bittime::BitTiming;
pub use field::{Field, field_of_bit};
pub use stuffing::crc15;

use super::frame::{Format, Frame, Id};
use stuffing::{Stuffer, crc15_of};

/// Interframe space (intermission) after every frame, in nominal bits.
pub const INTERMISSION_BITS: u32 = 3;
/// End of frame.
pub const EOF_BITS: u32 = 7;
/// CRC delimiter, ACK slot, ACK delimiter, EOF, intermission: the fixed tail of every frame.
pub const TAIL_BITS: u32 = 3 + EOF_BITS + INTERMISSION_BITS;

/// A frame's length in bits, split by bit rate. Includes the 3-bit intermission.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct FrameBits {
    /// Bits at the nominal (arbitration) bit rate.
    pub nominal: u32,
    /// Bits at the data bit rate (CAN FD with BRS only, else 0).
    pub data: u32,
    /// Stuff bits included in the two counts (dynamic, and for FD the fixed ones).
    pub stuff: u32,
}

impl FrameBits {
    pub fn total(&self) -> u32 {
        self.nominal + self.data
    }
    /// Nominal bits before the data phase (the whole frame if there is no data phase).
    pub fn head(&self) -> u32 {
        if self.data == 0 {
            self.nominal
        } else {
            self.nominal - TAIL_BITS
        }
    }
}

/// Which length the bus model gives a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LengthMode {
    /// The exact stuffed length of the frame's actual bits.
    #[default]
    Exact,
    /// The worst-case stuffed length (what response-time analysis assumes).
    WorstCase,
    /// No dynamic stuff bits (the shortest frame of that ID/DLC; FD fixed stuff bits stay).
    NoStuffing,
}

/// The length of `frame` under `mode`; `esi_passive`: the transmitter is error passive
/// (its FD frames carry ESI recessive).
pub fn frame_bits(frame: &Frame, mode: LengthMode, esi_passive: bool) -> FrameBits {
    match mode {
        LengthMode::Exact => exact_bits(frame, esi_passive),
        LengthMode::WorstCase => worst_case_bits(frame),
        LengthMode::NoStuffing => unstuffed_bits(frame),
    }
}

// ---------- fixed field sizes ----------

/// Bits of the header (SOF .. DLC), unstuffed.
pub(super) fn header_len(id: Id, fd: bool) -> u32 {
    match (id.is_extended(), fd) {
        (false, false) => 19,
        (true, false) => 39,
        (false, true) => 22,
        (true, true) => 41,
    }
}

/// FD: bits SOF .. BRS (sent at the nominal rate).
fn fd_arbitration_len(id: Id) -> u32 {
    if id.is_extended() { 36 } else { 17 }
}

/// FD CRC field: stuff count 4 + CRC + fixed stuff bits, without the CRC delimiter.
fn fd_crc_field(len: usize) -> (u32, u32) {
    // (bits without fixed stuff, fixed stuff bits)
    if len <= 16 { (4 + 17, 6) } else { (4 + 21, 7) }
}

/// The header bits SOF .. DLC as an integer, MSB first, and their count.
pub(super) fn header(frame: &Frame, esi_passive: bool) -> (u64, u32) {
    let dlc = u64::from(frame.dlc());
    let rtr = u64::from(frame.format() == Format::Remote);
    match (frame.id(), frame.format()) {
        (Id::Standard(b), Format::Data | Format::Remote) => {
            // SOF, ID, RTR, IDE=0, r0=0, DLC
            ((u64::from(b) << 7) | (rtr << 6) | dlc, 19)
        }
        (Id::Extended(v), Format::Data | Format::Remote) => {
            let v = u64::from(v);
            // SOF, base, SRR=1, IDE=1, ext, RTR, r1=0, r0=0, DLC
            let h = ((v >> 18) << 27) | (0b11 << 25) | ((v & 0x3_FFFF) << 7) | (rtr << 6) | dlc;
            (h, 39)
        }
        (Id::Standard(b), Format::Fd { brs }) => {
            // SOF, ID, RRS=0, IDE=0, FDF=1, res=0, BRS, ESI, DLC
            let h = (u64::from(b) << 10)
                | (1 << 7)
                | (u64::from(brs) << 5)
                | (u64::from(esi_passive) << 4)
                | dlc;
            (h, 22)
        }
        (Id::Extended(v), Format::Fd { brs }) => {
            let v = u64::from(v);
            // SOF, base, SRR=1, IDE=1, ext, RRS=0, FDF=1, res=0, BRS, ESI, DLC
            let h = ((v >> 18) << 29)
                | (0b11 << 27)
                | ((v & 0x3_FFFF) << 9)
                | (1 << 7)
                | (u64::from(brs) << 5)
                | (u64::from(esi_passive) << 4)
                | dlc;
            (h, 41)
        }
    }
}

/// The exact length of `frame` on the wire (its actual stuff bits).
pub fn exact_bits(frame: &Frame, esi_passive: bool) -> FrameBits {
    let (h, hn) = header(frame, esi_passive);
    let data = frame.payload();
    let mut s = Stuffer::new();
    match frame.format() {
        Format::Data | Format::Remote => {
            // the CRC (independent look-ups) and the stuffing (one chain) overlap
            let crc = crc15_of(h, hn, data);
            s.field(h, hn, 0, hn);
            s.bytes(data);
            s.byte((crc >> 7) as u8);
            s.bits(u64::from(crc), 7);
            let unstuffed = hn + 8 * data.len() as u32 + 15 + TAIL_BITS;
            FrameBits {
                nominal: unstuffed + s.stuffs,
                data: 0,
                stuff: s.stuffs,
            }
        }
        Format::Fd { brs } => {
            let a = fd_arbitration_len(frame.id());
            s.field(h, hn, 0, a);
            // a stuff bit right after BRS is sent at the data rate
            let arb_stuff = s.stuffs - u32::from(s.last);
            s.bits(h, hn - a);
            s.bytes(data);
            // a stuff bit due after the last data bit is replaced by the first fixed one
            let dynamic = s.stuffs - u32::from(s.last);
            let (crc_field, fixed) = fd_crc_field(data.len());
            fd_split(
                brs,
                a + arb_stuff,
                (hn - a) + 8 * data.len() as u32 + (dynamic - arb_stuff) + crc_field + fixed,
                dynamic + fixed,
            )
        }
    }
}

/// FD frame from its head (nominal bits SOF..BRS with their stuff bits) and its middle
/// (ESI .. end of CRC field): the tail is always nominal.
fn fd_split(brs: bool, head: u32, middle: u32, stuff: u32) -> FrameBits {
    if brs {
        FrameBits {
            nominal: head + TAIL_BITS,
            data: middle,
            stuff,
        }
    } else {
        FrameBits {
            nominal: head + middle + TAIL_BITS,
            data: 0,
            stuff,
        }
    }
}

/// At most this many dynamic stuff bits in an `l`-bit stuffed region.
pub fn worst_case_stuff(l: u32) -> u32 {
    l.saturating_sub(1) / 4
}

/// The worst-case length of a frame with this ID format, format and DLC.
pub fn worst_case_bits(frame: &Frame) -> FrameBits {
    let n = frame.len() as u32;
    let hn = header_len(frame.id(), frame.is_fd());
    match frame.format() {
        Format::Data | Format::Remote => {
            let region = hn + 8 * n + 15;
            let stuff = worst_case_stuff(region);
            FrameBits {
                nominal: region + stuff + TAIL_BITS,
                data: 0,
                stuff,
            }
        }
        Format::Fd { brs } => {
            let a = fd_arbitration_len(frame.id());
            let region = hn + 8 * n;
            let stuff = worst_case_stuff(region);
            let arb_stuff = worst_case_stuff(a);
            let (crc_field, fixed) = fd_crc_field(frame.len());
            fd_split(
                brs,
                a + arb_stuff,
                region - a + stuff - arb_stuff + crc_field + fixed,
                stuff + fixed,
            )
        }
    }
}

/// The length without dynamic stuff bits (FD fixed stuff bits included).
pub fn unstuffed_bits(frame: &Frame) -> FrameBits {
    let n = frame.len() as u32;
    let hn = header_len(frame.id(), frame.is_fd());
    match frame.format() {
        Format::Data | Format::Remote => FrameBits {
            nominal: hn + 8 * n + 15 + TAIL_BITS,
            data: 0,
            stuff: 0,
        },
        Format::Fd { brs } => {
            let a = fd_arbitration_len(frame.id());
            let (crc_field, fixed) = fd_crc_field(frame.len());
            fd_split(brs, a, hn - a + 8 * n + crc_field + fixed, fixed)
        }
    }
}

/// Worst-case bits of a classic data frame with `bytes` data bytes (Davis et al. 2007):
/// 47 + 8n + ⌊(34 + 8n − 1)/4⌋ (11-bit ID), 67 + 8n + ⌊(54 + 8n − 1)/4⌋ (29-bit).
pub fn classic_worst_case_bits(bytes: u32, extended: bool) -> u32 {
    let g = if extended { 54 } else { 34 };
    g + 8 * bytes + 13 + (g + 8 * bytes - 1) / 4
}

/// Bits of a classic data frame without any stuff bit (47 + 8n or 67 + 8n).
pub fn classic_unstuffed_bits(bytes: u32, extended: bool) -> u32 {
    (if extended { 54 } else { 34 }) + 8 * bytes + 13
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worst_case_matches_davis_and_the_kernel() {
        for n in 0..=8u32 {
            let d = vec![0u8; n as usize];
            let f = Frame::data(Id::Standard(0), &d).unwrap();
            assert_eq!(
                worst_case_bits(&f).total(),
                classic_worst_case_bits(n, false)
            );
            let f = Frame::data(Id::Extended(0), &d).unwrap();
            assert_eq!(
                worst_case_bits(&f).total(),
                classic_worst_case_bits(n, true)
            );
        }
        assert_eq!(classic_worst_case_bits(8, false), 135);
        assert_eq!(classic_worst_case_bits(0, false), 55);
        assert_eq!(classic_worst_case_bits(8, true), 160);
        assert_eq!(classic_unstuffed_bits(8, false), 111);
    }
}
