//! A one-shot timer armed with absolute CLOCK_MONOTONIC expiry times (timerfd,
//! `TFD_TIMER_ABSTIME`), to wait in `poll` on a socket and a deadline at once,
//! and the per-thread timer slack that makes its wake-ups precise.

use nix::sys::time::TimeSpec;
use nix::sys::timerfd::{ClockId, Expiration, TimerFd, TimerFlags, TimerSetTimeFlags};
use std::io;
use std::os::fd::{AsFd, BorrowedFd};

/// A timerfd on CLOCK_MONOTONIC armed with absolute expiry times (ns).
pub struct AbsTimer {
    fd: TimerFd,
    armed: Option<u64>,
}

impl std::fmt::Debug for AbsTimer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AbsTimer")
            .field("armed", &self.armed)
            .finish()
    }
}

impl AbsTimer {
    /// A disarmed, non-blocking timer.
    pub fn new() -> io::Result<Self> {
        let fd = TimerFd::new(
            ClockId::CLOCK_MONOTONIC,
            TimerFlags::TFD_NONBLOCK | TimerFlags::TFD_CLOEXEC,
        )?;
        Ok(AbsTimer { fd, armed: None })
    }

    /// The expiry time it is armed with (monotonic ns), if any.
    pub fn armed(&self) -> Option<u64> {
        self.armed
    }

    /// Fire at monotonic `t` ns (`None`: disarm). A time in the past fires at once.
    pub fn arm(&mut self, t: Option<u64>) -> io::Result<()> {
        if t == self.armed {
            return Ok(());
        }
        match t {
            // 0 would disarm: the earliest expiry is 1 ns
            Some(t) => {
                let t = t.max(1);
                let spec = TimeSpec::new(
                    (t / 1_000_000_000) as libc::time_t,
                    (t % 1_000_000_000) as libc::c_long,
                );
                self.fd.set(
                    Expiration::OneShot(spec),
                    TimerSetTimeFlags::TFD_TIMER_ABSTIME,
                )?;
            }
            None => self.fd.unset()?,
        }
        self.armed = t;
        Ok(())
    }

    /// Consume an expiry (non-blocking); the timer is disarmed after firing.
    pub fn clear(&mut self) {
        let mut buf = [0u8; 8];
        if nix::unistd::read(&self.fd, &mut buf) == Ok(8) {
            self.armed = None;
        }
    }
}

impl AsFd for AbsTimer {
    fn as_fd(&self) -> BorrowedFd<'_> {
        self.fd.as_fd()
    }
}

/// Timer slack of 1 ns for the calling thread (the default 50 µs would delay
/// every timed wake-up by up to that much); harmless if refused.
pub fn set_timer_slack_1ns() {
    let _ = nix::sys::prctl::set_timerslack(1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rt::MonoTime;
    use nix::poll::{PollFd, PollFlags, PollTimeout, poll};

    fn fired_within(t: &AbsTimer, ms: u16) -> bool {
        let mut fds = [PollFd::new(t.as_fd(), PollFlags::POLLIN)];
        poll(&mut fds, PollTimeout::from(ms)).unwrap() == 1
    }

    #[test]
    fn abs_timer_fires_at_its_time_and_not_when_disarmed() {
        set_timer_slack_1ns();
        let mut t = AbsTimer::new().unwrap();
        assert!(!fired_within(&t, 0), "a new timer is disarmed");
        let due = MonoTime::now().0 + 20_000_000;
        t.arm(Some(due)).unwrap();
        assert_eq!(t.armed(), Some(due));
        assert!(fired_within(&t, 5_000), "armed 20 ms ahead: fires");
        assert!(MonoTime::now().0 >= due, "not before its time");
        t.clear();
        assert_eq!(t.armed(), None);
        assert!(!fired_within(&t, 0), "consumed");
        // in the past: at once; then disarmed before it is read: silent
        t.arm(Some(1)).unwrap();
        assert!(fired_within(&t, 1_000));
        t.clear();
        t.arm(Some(MonoTime::now().0 + 30_000_000)).unwrap();
        t.arm(None).unwrap();
        assert!(!fired_within(&t, 60), "disarmed");
    }
}
