//! Nanosecond instants on CLOCK_MONOTONIC and CLOCK_REALTIME, and conversion between them.

use std::time::{Duration, SystemTime};

use nix::time::{ClockId, clock_gettime};

fn read(clock: ClockId) -> u64 {
    // These clocks always exist on Linux, so the call cannot fail (EINVAL is impossible).
    let ts = clock_gettime(clock).expect("clock_gettime on a clock Linux always has");
    (ts.tv_sec() as u64) * 1_000_000_000 + ts.tv_nsec() as u64
}

/// CPU time consumed by the calling thread, ns (CLOCK_THREAD_CPUTIME_ID): what a
/// single-core benchmark costs, whatever else the machine runs.
pub fn thread_cpu_ns() -> u64 {
    read(ClockId::CLOCK_THREAD_CPUTIME_ID)
}

/// An instant on CLOCK_MONOTONIC, in ns since the clock's (boot-time) origin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct MonoTime(pub u64);

/// An instant on CLOCK_REALTIME, in ns since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct RealTime(pub u64);

impl MonoTime {
    /// Current CLOCK_MONOTONIC time.
    pub fn now() -> Self {
        MonoTime(read(ClockId::CLOCK_MONOTONIC))
    }
    pub const fn from_nanos(ns: u64) -> Self {
        MonoTime(ns)
    }
    pub const fn as_nanos(self) -> u64 {
        self.0
    }
    /// `self + d` (saturating).
    pub fn plus(self, d: Duration) -> Self {
        MonoTime(
            self.0
                .saturating_add(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)),
        )
    }
    /// `self − earlier`, or zero if `earlier` is later.
    pub fn saturating_since(self, earlier: MonoTime) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }
    /// `self − other` in signed ns.
    pub fn signed_since(self, other: MonoTime) -> i64 {
        (i128::from(self.0) - i128::from(other.0)) as i64
    }
}

impl RealTime {
    /// Current CLOCK_REALTIME time.
    pub fn now() -> Self {
        RealTime(read(ClockId::CLOCK_REALTIME))
    }
    pub const fn from_nanos(ns: u64) -> Self {
        RealTime(ns)
    }
    pub const fn as_nanos(self) -> u64 {
        self.0
    }
    /// From a `SystemTime` (what socketcan returns for kernel RX timestamps); `None` before
    /// 1970 or after year 2554.
    pub fn from_system_time(t: SystemTime) -> Option<Self> {
        let d = t.duration_since(SystemTime::UNIX_EPOCH).ok()?;
        u64::try_from(d.as_nanos()).ok().map(RealTime)
    }
    /// From a `timeval`/`timespec`-style pair (seconds, nanoseconds); `None` if negative.
    pub fn from_secs_nanos(sec: i64, nsec: i64) -> Option<Self> {
        if sec < 0 || !(0..1_000_000_000).contains(&nsec) {
            return None;
        }
        (sec as u64)
            .checked_mul(1_000_000_000)?
            .checked_add(nsec as u64)
            .map(RealTime)
    }
}

/// Offset between CLOCK_REALTIME and CLOCK_MONOTONIC, measured by a bracketed read
/// (mono₁, real, mono₂): offset = real − (mono₁ + mono₂)/2, uncertainty = (mono₂ − mono₁)/2.
///
/// The offset changes when the wall clock is stepped (settimeofday, NTP step) and drifts
/// slowly while NTP slews it; re-measure periodically (e.g. once a second) in long runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockOffset {
    /// realtime − monotonic, ns.
    pub real_minus_mono_ns: i64,
    /// Half-width of the tightest bracket, ns: the conversion error bound at measurement time.
    pub uncertainty_ns: u64,
    /// When it was measured.
    pub measured_at: MonoTime,
}

impl ClockOffset {
    /// Best (narrowest) of 16 bracketed reads.
    pub fn measure() -> Self {
        Self::measure_best_of(16)
    }

    /// Best (narrowest bracket) of `n` (≥ 1) bracketed reads.
    pub fn measure_best_of(n: usize) -> Self {
        let mut best: Option<ClockOffset> = None;
        for _ in 0..n.max(1) {
            let m1 = read(ClockId::CLOCK_MONOTONIC);
            let r = read(ClockId::CLOCK_REALTIME);
            let m2 = read(ClockId::CLOCK_MONOTONIC);
            let half = (m2 - m1) / 2;
            let mid = m1 + half;
            let c = ClockOffset {
                real_minus_mono_ns: (i128::from(r) - i128::from(mid)) as i64,
                uncertainty_ns: half + (m2 - m1) % 2,
                measured_at: MonoTime(mid),
            };
            if best.is_none_or(|b| c.uncertainty_ns < b.uncertainty_ns) {
                best = Some(c);
            }
        }
        best.unwrap_or(ClockOffset {
            real_minus_mono_ns: 0,
            uncertainty_ns: u64::MAX,
            measured_at: MonoTime(0),
        })
    }

    /// The monotonic instant of a realtime instant (saturating at 0).
    pub fn to_mono(&self, t: RealTime) -> MonoTime {
        let v = i128::from(t.0) - i128::from(self.real_minus_mono_ns);
        MonoTime(v.clamp(0, i128::from(u64::MAX)) as u64)
    }

    /// The realtime instant of a monotonic instant (saturating at 0).
    pub fn to_real(&self, t: MonoTime) -> RealTime {
        let v = i128::from(t.0) + i128::from(self.real_minus_mono_ns);
        RealTime(v.clamp(0, i128::from(u64::MAX)) as u64)
    }
}
