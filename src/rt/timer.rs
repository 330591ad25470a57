//! Absolute-time sleeping and the drift-free periodic timer.

use super::{MonoTime, RtError};
use nix::errno::Errno;
use nix::sys::time::TimeSpec;
use nix::time::{ClockId, ClockNanosleepFlags, clock_nanosleep};
use std::time::Duration;

/// Sleep until the CLOCK_MONOTONIC instant `t` (returns at once if it has passed), with
/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`; restarted on EINTR, so a signal
/// never shortens the sleep and restarting cannot accumulate error.
pub fn sleep_until(t: MonoTime) -> Result<(), RtError> {
    let ts = TimeSpec::new(
        (t.0 / 1_000_000_000) as libc::time_t,
        (t.0 % 1_000_000_000) as libc::c_long,
    );
    loop {
        match clock_nanosleep(
            ClockId::CLOCK_MONOTONIC,
            ClockNanosleepFlags::TIMER_ABSTIME,
            &ts,
        ) {
            Ok(_) => return Ok(()),
            Err(Errno::EINTR) => continue,
            Err(e) => return Err(RtError::Sleep(e)),
        }
    }
}

/// One tick of a [`PeriodicTimer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Period index: this tick's deadline is exactly `start + k·h`.
    pub k: u64,
    /// `start + k·h`.
    pub scheduled: MonoTime,
    /// When the thread actually resumed.
    pub woke: MonoTime,
    /// `woke − scheduled` (always < h).
    pub lateness: Duration,
    /// Deadlines skipped before this tick because the caller overran (0 normally).
    pub missed_periods: u64,
}

/// Periodic timer on absolute deadlines `start + k·h` (never accumulates drift).
///
/// If the caller overruns so that one or more deadlines have already passed when `wait`
/// is called, `wait` returns at once with the *latest* passed deadline, and
/// `missed_periods` says how many earlier deadlines got no tick (k jumps by that much + 1).
#[derive(Debug, Clone)]
pub struct PeriodicTimer {
    start: MonoTime,
    period_ns: u64,
    next_k: u64,
}

impl PeriodicTimer {
    /// Ticks at `now + h`, `now + 2h`, …: tick k = 0 falls one period from now.
    pub fn new(period: Duration) -> Result<Self, RtError> {
        let t = Self::starting_at(MonoTime::now(), period)?;
        Ok(PeriodicTimer {
            start: t.start.plus(period),
            ..t
        })
    }

    /// Ticks at `start + k·h`, k = 0, 1, … (`start` may be in the past: then the first
    /// `wait` returns the latest passed deadline and counts the others as missed).
    pub fn starting_at(start: MonoTime, period: Duration) -> Result<Self, RtError> {
        let period_ns =
            u64::try_from(period.as_nanos()).map_err(|_| RtError::InvalidPeriod(period))?;
        if period_ns == 0 {
            return Err(RtError::InvalidPeriod(period));
        }
        Ok(PeriodicTimer {
            start,
            period_ns,
            next_k: 0,
        })
    }

    pub fn start(&self) -> MonoTime {
        self.start
    }
    pub fn period(&self) -> Duration {
        Duration::from_nanos(self.period_ns)
    }
    /// Deadline of period k: `start + k·h` (saturating).
    pub fn deadline(&self, k: u64) -> MonoTime {
        MonoTime(
            self.start
                .0
                .saturating_add(k.saturating_mul(self.period_ns)),
        )
    }
    /// Index of the next tick `wait` will aim for.
    pub fn next_k(&self) -> u64 {
        self.next_k
    }

    /// Sleep until the next deadline and describe the tick.
    pub fn wait(&mut self) -> Result<Tick, RtError> {
        let target = self.next_k;
        let sched = self.deadline(target);
        if MonoTime::now() < sched {
            super::sleep_until(sched)?;
        }
        let woke = MonoTime::now();
        // Latest deadline ≤ woke; > target if we (or a preemption) overran whole periods.
        let latest = woke.0.saturating_sub(self.start.0) / self.period_ns;
        let k = latest.max(target);
        let scheduled = self.deadline(k);
        self.next_k = k + 1;
        Ok(Tick {
            k,
            scheduled,
            woke,
            lateness: woke.saturating_since(scheduled),
            missed_periods: k - target,
        })
    }
}
