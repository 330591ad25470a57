//! Bit times of a bus, and where in a frame a time falls.

use super::FrameBits;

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
