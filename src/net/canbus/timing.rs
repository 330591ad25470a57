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

use super::frame::{Format, Frame, Id};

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
fn header_len(id: Id, fd: bool) -> u32 {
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
fn header(frame: &Frame, esi_passive: bool) -> (u64, u32) {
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

// ---------- table-driven stuffing and CRC-15 ----------

/// Stuffing state: bit 2 = level of the current run, bits 0..1 = run length − 1 (1..=4).
/// Returns (new state, stuff bit inserted) after one bit.
const fn stuff_step(state: u8, bit: u8) -> (u8, bool) {
    let level = state >> 2;
    let run = (state & 3) + 1;
    if bit == level {
        if run + 1 == 5 {
            // stuff bit of the opposite level starts a new run of length 1
            (((bit ^ 1) << 2), true)
        } else {
            ((level << 2) | run, false)
        }
    } else {
        (bit << 2, false)
    }
}

/// The stuffing of one byte from every state at once: byte `8·s` of entry `b` is, for a run
/// in state `s` before byte `b`, the state after it times 8 (bits 3..5), the stuff bits
/// inserted (bits 0..1) and whether the byte's last bit was followed by a stuff bit (bit 2).
/// The look-up does not wait for the state, which then costs a shift and a mask per byte
/// instead of a dependent load (the chain of states is the length of a frame's cost).
const STUFF_BYTE: [u64; 256] = {
    let mut t = [0u64; 256];
    let mut b = 0;
    while b < 256 {
        let mut s = 0;
        while s < 8 {
            let mut st = s as u8;
            let mut n = 0u64;
            let mut last = false;
            let mut i = 0;
            while i < 8 {
                let (ns, stuffed) = stuff_step(st, ((b >> (7 - i)) & 1) as u8);
                st = ns;
                if stuffed {
                    n += 1;
                }
                last = stuffed;
                i += 1;
            }
            t[b] |= ((st as u64) << 3 | (last as u64) << 2 | n) << (8 * s);
            s += 1;
        }
        b += 1;
    }
    t
};

const CRC15_POLY: u16 = 0x4599;

const CRC15_TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut r = (i as u16) << 7;
        let mut k = 0;
        while k < 8 {
            r = if r & 0x4000 != 0 {
                ((r << 1) ^ CRC15_POLY) & 0x7FFF
            } else {
                (r << 1) & 0x7FFF
            };
            k += 1;
        }
        t[i] = r;
        i += 1;
    }
    t
};

/// Slicing by 8 of CRC-15 kept left-aligned in 16 bits (polynomial 0x4599 << 1): table `j`
/// is the register after a byte followed by `j` zero bytes, so 8 bytes cost 8 independent
/// look-ups instead of a chain of 8.
const CRC15_SLICE: [[u16; 256]; 8] = {
    let mut t = [[0u16; 256]; 8];
    let mut i = 0;
    while i < 256 {
        t[0][i] = CRC15_TABLE[i] << 1;
        i += 1;
    }
    let mut j = 1;
    while j < 8 {
        let mut i = 0;
        while i < 256 {
            let r = t[j - 1][i];
            t[j][i] = (r << 8) ^ t[0][(r >> 8) as usize];
            i += 1;
        }
        j += 1;
    }
    t
};

#[cfg(test)]
fn crc15_bit(crc: u16, bit: u8) -> u16 {
    let nxt = u16::from(bit) ^ ((crc >> 14) & 1);
    let c = (crc << 1) & 0x7FFF;
    if nxt != 0 { c ^ CRC15_POLY } else { c }
}

/// Per (k, state, k-bit value), k = 1..=7: new state (bits 0..2), stuff bits inserted (bits
/// 3..4), last bit followed by a stuff bit (bit 5); the entries of k
/// start at 8·(2^k − 2).
const STUFF_SMALL: [u8; 8 * 254] = {
    let mut t = [0u8; 8 * 254];
    let mut k = 1;
    while k < 8 {
        let base = 8 * ((1 << k) - 2);
        let mut s = 0;
        while s < 8 {
            let mut v = 0;
            while v < (1 << k) {
                let mut st = s as u8;
                let mut n = 0u8;
                let mut last = false;
                let mut i = 0;
                while i < k {
                    let (ns, stuffed) = stuff_step(st, ((v >> (k - 1 - i)) & 1) as u8);
                    st = ns;
                    if stuffed {
                        n += 1;
                    }
                    last = stuffed;
                    i += 1;
                }
                t[base + s * (1 << k) + v] = st | (n << 3) | ((last as u8) << 5);
                v += 1;
            }
            s += 1;
        }
        k += 1;
    }
    t
};

/// Dynamic stuffing of a bit stream fed MSB-first in chunks of 1..=8 bits, by table.
#[derive(Clone, Copy)]
struct Stuffer {
    /// The state (bit 2 level, bits 0..1 run length − 1) times 8: a shift into [`STUFF_BYTE`].
    shift: u32,
    stuffs: u32,
    /// The last bit fed was followed by a stuff bit.
    last: bool,
}

impl Stuffer {
    /// Before SOF the bus is recessive: SOF (dominant) starts the first run.
    fn new() -> Self {
        Stuffer {
            shift: 8 * (1 << 2),
            stuffs: 0,
            last: false,
        }
    }
    #[inline]
    fn byte(&mut self, b: u8) {
        let e = (STUFF_BYTE[usize::from(b)] >> self.shift) as u32;
        self.shift = e & 0x38;
        self.stuffs += e & 3;
        self.last = e & 4 != 0;
    }
    /// Bytes in a row: the running state is the only chain (counts and flag off it).
    #[inline]
    fn bytes(&mut self, data: &[u8]) {
        let mut shift = self.shift;
        let mut stuffs = self.stuffs;
        let mut e = 0;
        for &b in data {
            e = (STUFF_BYTE[usize::from(b)] >> shift) as u32;
            shift = e & 0x38;
            stuffs += e & 3;
        }
        if !data.is_empty() {
            self.last = e & 4 != 0;
        }
        self.shift = shift;
        self.stuffs = stuffs;
    }
    /// The `k` low bits of `v`, 0 ≤ k ≤ 8.
    #[inline]
    fn bits(&mut self, v: u64, k: u32) {
        match k {
            0 => {}
            8 => self.byte(v as u8),
            _ => {
                let width = 1usize << k;
                let state = (self.shift >> 3) as usize;
                let i = 8 * (width - 2) + state * width + (v as usize & (width - 1));
                let e = STUFF_SMALL[i];
                self.shift = u32::from(e & 7) << 3;
                self.stuffs += u32::from((e >> 3) & 3);
                self.last = e & 0x20 != 0;
            }
        }
    }
    /// The bits `[from, to)` (counted from the MSB) of the `n`-bit value `h`, with `to − from`
    /// a multiple of 8 after the first `(to − from) % 8` bits.
    #[inline]
    fn field(&mut self, h: u64, n: u32, from: u32, to: u32) {
        let k0 = (to - from) % 8;
        self.bits(h >> (n - from - k0), k0);
        let mut at = from + k0;
        while at < to {
            self.byte((h >> (n - at - 8)) as u8);
            at += 8;
        }
    }
}

#[cfg(test)]
fn crc15_byte(crc: u16, byte: u8) -> u16 {
    ((crc << 8) & 0x7FFF) ^ CRC15_TABLE[usize::from((crc >> 7) as u8 ^ byte)]
}

/// CRC-15 of the header `h` (`hn` ≤ 64 bits) and `data`. The register starts at 0 and SOF
/// is dominant, so zero bits in front change nothing: the header is fed as whole bytes.
#[inline]
fn crc15_of(h: u64, hn: u32, data: &[u8]) -> u16 {
    let mut buf = [0u8; 8 + 64];
    let hb = hn.div_ceil(8) as usize;
    buf[..8].copy_from_slice(&h.to_be_bytes());
    let n = 8 + data.len();
    buf[8..n].copy_from_slice(data);
    // 16-bit left-aligned register
    let mut r = 0u16;
    let mut m = &buf[8 - hb..n];
    while m.len() >= 8 {
        let [a, b] = r.to_be_bytes();
        let s = &CRC15_SLICE;
        r = s[7][usize::from(m[0] ^ a)]
            ^ s[6][usize::from(m[1] ^ b)]
            ^ s[5][usize::from(m[2])]
            ^ s[4][usize::from(m[3])]
            ^ s[3][usize::from(m[4])]
            ^ s[2][usize::from(m[5])]
            ^ s[1][usize::from(m[6])]
            ^ s[0][usize::from(m[7])];
        m = &m[8..];
    }
    if m.len() >= 4 {
        let [a, b] = r.to_be_bytes();
        let s = &CRC15_SLICE;
        r = s[3][usize::from(m[0] ^ a)]
            ^ s[2][usize::from(m[1] ^ b)]
            ^ s[1][usize::from(m[2])]
            ^ s[0][usize::from(m[3])];
        m = &m[4..];
    }
    for &byte in m {
        r = (r << 8) ^ CRC15_SLICE[0][usize::from((r >> 8) as u8 ^ byte)];
    }
    r >> 1
}

/// CRC-15 of a classic frame (over SOF .. data, unstuffed), as sent in its CRC field.
pub fn crc15(frame: &Frame) -> u16 {
    let (h, hn) = header(frame, false);
    crc15_of(h, hn, frame.payload())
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

// ---------- where a bit is ----------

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

// ---------- bit times ----------

/// Bit times of a bus: nominal and data phase, in picoseconds (so that bit rates whose
/// bit time is not a whole number of ns, e.g. 3 Mbit/s, stay exact to 1 ps per bit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BitTiming {
    nominal_ps: u64,
    data_ps: u64,
}

impl BitTiming {
    /// From bit rates in bit/s (both > 0; checked by the caller's spec validation).
    pub fn new(nominal_bitrate: u32, data_bitrate: u32) -> BitTiming {
        let ps = |r: u32| (1_000_000_000_000u64 + u64::from(r) / 2) / u64::from(r.max(1));
        BitTiming {
            nominal_ps: ps(nominal_bitrate),
            data_ps: ps(data_bitrate),
        }
    }

    /// Nominal bit time τ_bit in ns (may be fractional).
    pub fn bit_ns(&self) -> f64 {
        self.nominal_ps as f64 / 1000.0
    }
    pub fn nominal_ps(&self) -> u64 {
        self.nominal_ps
    }
    pub fn data_ps(&self) -> u64 {
        self.data_ps
    }

    /// Duration of `n` nominal bits, ns (rounded to the nearest ns).
    #[inline]
    pub fn nominal_ns(&self, n: u32) -> u64 {
        (u64::from(n) * self.nominal_ps + 500) / 1000
    }

    /// Duration of a whole frame (including the intermission), ns.
    #[inline]
    pub fn frame_ns(&self, b: FrameBits) -> u64 {
        (u64::from(b.nominal) * self.nominal_ps + u64::from(b.data) * self.data_ps + 500) / 1000
    }

    /// Time from SOF to the start of bit `k` (0 = SOF) of a frame, ns.
    pub fn offset_of_bit(&self, b: FrameBits, k: u32) -> u64 {
        let head = b.head();
        let ps = if k <= head {
            u64::from(k) * self.nominal_ps
        } else if k <= head + b.data {
            u64::from(head) * self.nominal_ps + u64::from(k - head) * self.data_ps
        } else {
            u64::from(head) * self.nominal_ps
                + u64::from(b.data) * self.data_ps
                + u64::from(k - head - b.data) * self.nominal_ps
        };
        (ps + 500) / 1000
    }

    /// The bit of a frame that is on the wire `dt` ns after its SOF (saturates at the last).
    pub fn bit_at(&self, b: FrameBits, dt: u64) -> u32 {
        let ps = dt * 1000;
        let head = b.head();
        let head_ps = u64::from(head) * self.nominal_ps;
        let k = if ps < head_ps {
            ps / self.nominal_ps
        } else if ps < head_ps + u64::from(b.data) * self.data_ps {
            u64::from(head) + (ps - head_ps) / self.data_ps
        } else {
            let rest = ps - head_ps - u64::from(b.data) * self.data_ps;
            u64::from(head + b.data) + rest / self.nominal_ps
        };
        (k.min(u64::from(b.total().saturating_sub(1)))) as u32
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stuff_count_slow(bits: &[u8]) -> u32 {
        let mut n = 0;
        let mut run = 0;
        let mut last = 2;
        for &b in bits {
            if b == last {
                run += 1;
            } else {
                last = b;
                run = 1;
            }
            if run == 5 {
                n += 1;
                last ^= 1;
                run = 1;
            }
        }
        n
    }

    #[test]
    fn chunked_tables_match_bitwise_stuffing_and_crc() {
        let mut x = 0x1234_5678_9ABC_DEF0u64;
        for len in 1..200usize {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            // every frame starts with SOF (dominant) after recessive idle
            let bits: Vec<u8> = (0..len)
                .map(|i| {
                    if i == 0 {
                        0
                    } else {
                        ((x >> (i % 61)) & 1) as u8
                    }
                })
                .collect();
            let mut s = Stuffer::new();
            let mut i = 0;
            let mut k = 1 + (x % 8) as usize;
            while i < len {
                let n = k.min(len - i);
                let v = bits[i..i + n]
                    .iter()
                    .fold(0u64, |a, &b| (a << 1) | u64::from(b));
                s.bits(v, n as u32);
                i += n;
                k = 1 + (k * 5 + 3) % 8;
            }
            assert_eq!(s.stuffs, stuff_count_slow(&bits), "len {len}");
            // CRC: pad to whole bytes with leading zeros (harmless after a zero register)
            let pad = (8 - len % 8) % 8;
            let padded: Vec<u8> = std::iter::repeat_n(0, pad)
                .chain(bits.iter().copied())
                .collect();
            let bytes: Vec<u8> = padded
                .chunks(8)
                .map(|c| c.iter().fold(0u8, |a, &b| (a << 1) | b))
                .collect();
            let crc = bytes.iter().fold(0u16, |c, &b| crc15_byte(c, b));
            assert_eq!(crc, bits.iter().fold(0u16, |c, &b| crc15_bit(c, b)));
            // sliced, with up to 8 bytes of it as a header
            let split = bytes.len().min((x % 9) as usize);
            let h = bytes[..split]
                .iter()
                .fold(0u64, |a, &b| (a << 8) | u64::from(b));
            assert_eq!(crc15_of(h, 8 * split as u32, &bytes[split..]), crc);
            // whole bytes in a row give what byte by byte gives
            let (mut one, mut row) = (Stuffer::new(), Stuffer::new());
            for &b in &bytes {
                one.byte(b);
            }
            row.bytes(&bytes);
            assert_eq!(
                (one.shift, one.stuffs, one.last),
                (row.shift, row.stuffs, row.last)
            );
        }
    }

    #[test]
    fn crc15_catalogue_check_value() {
        // CRC-15/CAN of the ASCII bytes "123456789" is 0x059E (RevEng CRC catalogue)
        assert_eq!(
            b"123456789".iter().fold(0, |c, &b| crc15_byte(c, b)),
            0x059E
        );
    }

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

    #[test]
    fn timing_offsets() {
        let t = BitTiming::new(500_000, 2_000_000);
        assert_eq!(t.nominal_ns(1), 2000);
        let b = FrameBits {
            nominal: 17 + 13,
            data: 100,
            stuff: 0,
        };
        assert_eq!(t.frame_ns(b), 30 * 2000 + 100 * 500);
        assert_eq!(t.offset_of_bit(b, 17), 34_000);
        assert_eq!(t.offset_of_bit(b, 18), 34_500);
        assert_eq!(t.offset_of_bit(b, 117), 84_000);
        assert_eq!(t.offset_of_bit(b, 118), 86_000);
        assert_eq!(t.bit_at(b, 34_499), 17);
        assert_eq!(t.bit_at(b, 34_500), 18);
        assert_eq!(t.bit_at(b, 84_000), 117);
        assert_eq!(t.bit_at(b, 1_000_000), 129);
        let t3 = BitTiming::new(1_000_000, 3_000_000);
        assert_eq!(t3.data_ps(), 333_333);
    }
}
