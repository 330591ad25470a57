//! Dynamic bit stuffing and CRC-15 by table (ISO 11898-1:2015, 10.5 and 10.4.2.6), for the
//! exact frame lengths of [`super::exact_bits`].

use super::header;
use crate::net::canbus::frame::Frame;

/// Stuffing state: bit 2 = level of the current run, bits 0..1 = run length − 1 (1..=4).
/// Returns (new state, stuff bit inserted) after one bit.
pub(super) const fn stuff_step(state: u8, bit: u8) -> (u8, bool) {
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
pub(super) struct Stuffer {
    /// The state (bit 2 level, bits 0..1 run length − 1) times 8: a shift into [`STUFF_BYTE`].
    pub(super) shift: u32,
    pub(super) stuffs: u32,
    /// The last bit fed was followed by a stuff bit.
    pub(super) last: bool,
}

impl Stuffer {
    /// Before SOF the bus is recessive: SOF (dominant) starts the first run.
    pub(super) fn new() -> Self {
        Stuffer {
            shift: 8 * (1 << 2),
            stuffs: 0,
            last: false,
        }
    }
    #[inline]
    pub(super) fn byte(&mut self, b: u8) {
        let e = (STUFF_BYTE[usize::from(b)] >> self.shift) as u32;
        self.shift = e & 0x38;
        self.stuffs += e & 3;
        self.last = e & 4 != 0;
    }
    /// Bytes in a row: the running state is the only chain (counts and flag off it).
    #[inline]
    pub(super) fn bytes(&mut self, data: &[u8]) {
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
    pub(super) fn bits(&mut self, v: u64, k: u32) {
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
    pub(super) fn field(&mut self, h: u64, n: u32, from: u32, to: u32) {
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
pub(super) fn crc15_of(h: u64, hn: u32, data: &[u8]) -> u16 {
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
/// CRC-15 of a classic frame (over SOF .. data, unstuffed), as sent in its CRC field.
pub fn crc15(frame: &Frame) -> u16 {
    let (h, hn) = header(frame, false);
    crc15_of(h, hn, frame.payload())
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
}
