//! Receive stamps that stay true when senders use SO_TXTIME.
//!
//! On vcan (and in the local echo of a real adapter) a frame sent with
//! `SCM_TXTIME` keeps `skb->tstamp` = its txtime through the echo, so every
//! local receiver's kernel RX stamp (SO_TIMESTAMPNS and SO_TIMESTAMPING
//! software alike: both read `skb->tstamp`; measured in the VM, Debian 6.1) is
//! the *scheduled* instant in the qdisc's clock, not the delivery instant:
//! * fq: CLOCK_MONOTONIC, which read as CLOCK_REALTIME is a date in 1970;
//! * etf: CLOCK_TAI, which is CLOCK_REALTIME + the kernel's TAI offset (37 s
//!   where NTP set it, **0** where nothing did, as in the VM), and the frame
//!   leaves up to `delta` *before* it.
//!
//! A true kernel stamp is taken before `recvmsg` returns, on the reader's own
//! clock, so it can never be later than CLOCK_REALTIME read right after the
//! read, nor decades earlier. [`check`] tells the two apart with nothing but
//! that read: a stamp after the read (a TAI txtime, an etf frame that left
//! early, a clock stepped back) or more than [`MAX_AGE_NS`] before it (another
//! clock's epoch) is replaced by the read instant, the delivery's honest
//! upper bound; the replacement is counted ([`super::BusStats::rx_txtime_stamps`])
//! and the frame's clock is [`super::StampClock::User`].
//!
//! What cannot be detected: a txtime in CLOCK_TAI with a TAI offset of 0 that
//! is already past when the frame is read (it reads like a true stamp, at
//! most the etf `delta` early). fq, the default release qdisc, never has that
//! problem: its stamps are always in CLOCK_MONOTONIC.

/// A kernel RX stamp older than this (relative to the read) is from another
/// clock (CLOCK_MONOTONIC counts from boot: decades before any CLOCK_REALTIME
/// of this century); a frame that waited a year in a socket buffer is not.
pub const MAX_AGE_NS: i64 = 365 * 86_400 * 1_000_000_000;

/// What [`check`] made of a kernel RX stamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RxCheck {
    /// A true kernel stamp of the frame's arrival.
    Kernel(i64),
    /// The stamp was the sender's txtime, not the arrival; `t_ns` is the read
    /// instant that replaces it.
    Replaced { t_ns: i64, why: Foreign },
}

/// Why a kernel stamp is not an arrival time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Foreign {
    /// Later than the read that returned it: a txtime in CLOCK_TAI, or an etf
    /// frame released before its txtime (or CLOCK_REALTIME was stepped back).
    AfterRead,
    /// Far earlier than any plausible wait: a txtime in CLOCK_MONOTONIC (fq).
    OtherClock,
}

impl RxCheck {
    /// The instant to use as the frame's arrival.
    pub fn t_ns(self) -> i64 {
        match self {
            RxCheck::Kernel(t) | RxCheck::Replaced { t_ns: t, .. } => t,
        }
    }
    pub fn replaced(self) -> bool {
        matches!(self, RxCheck::Replaced { .. })
    }
}

/// Check kernel stamp `stamp_ns` against CLOCK_REALTIME `read_ns` taken right
/// after the read that returned it (both ns since the epoch).
pub fn check(stamp_ns: i64, read_ns: i64) -> RxCheck {
    if stamp_ns > read_ns {
        RxCheck::Replaced {
            t_ns: read_ns,
            why: Foreign::AfterRead,
        }
    } else if read_ns.saturating_sub(stamp_ns) > MAX_AGE_NS {
        RxCheck::Replaced {
            t_ns: read_ns,
            why: Foreign::OtherClock,
        }
    } else {
        RxCheck::Kernel(stamp_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: i64 = 1_765_000_000_000_000_000; // December 2025, CLOCK_REALTIME

    #[test]
    fn a_true_stamp_is_kept() {
        assert_eq!(check(NOW - 40_000, NOW), RxCheck::Kernel(NOW - 40_000));
        assert_eq!(check(NOW, NOW), RxCheck::Kernel(NOW));
        // a frame left unread for a day (a stopped process) is still a true stamp
        let day = 86_400 * 1_000_000_000;
        assert_eq!(check(NOW - day, NOW), RxCheck::Kernel(NOW - day));
    }

    #[test]
    fn an_fq_txtime_in_clock_monotonic_is_replaced() {
        // 3 h after boot, or 300 days of uptime: both read as 1970
        for mono in [3 * 3_600 * 1_000_000_000i64, 300 * 86_400 * 1_000_000_000] {
            let c = check(mono, NOW);
            assert_eq!(
                c,
                RxCheck::Replaced {
                    t_ns: NOW,
                    why: Foreign::OtherClock
                }
            );
            assert_eq!(c.t_ns(), NOW);
            assert!(c.replaced());
        }
    }

    #[test]
    fn a_txtime_after_the_read_is_replaced() {
        // CLOCK_TAI with the 37 s offset, and an etf frame 300 µs early
        for s in [NOW + 37_000_000_000, NOW + 300_000, NOW + 1] {
            assert_eq!(
                check(s, NOW),
                RxCheck::Replaced {
                    t_ns: NOW,
                    why: Foreign::AfterRead
                }
            );
        }
    }

    #[test]
    fn extreme_values_do_not_overflow() {
        assert!(check(i64::MIN, NOW).replaced());
        assert!(check(i64::MAX, NOW).replaced());
        assert_eq!(check(0, 0), RxCheck::Kernel(0));
    }
}
