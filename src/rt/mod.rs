//! Real-time helpers: clocks, absolute-time periodic timer, SCHED_FIFO, mlockall, CPU affinity.
//!
//! * [`MonoTime`] / [`RealTime`]: nanosecond instants on CLOCK_MONOTONIC / CLOCK_REALTIME, and
//!   [`ClockOffset`] to convert between them (the kernel stamps CAN RX frames with
//!   CLOCK_REALTIME, while timers run on CLOCK_MONOTONIC).
//! * [`sleep_until`]: `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`, restarted on EINTR.
//! * [`PeriodicTimer`]: ticks at exactly `start + k·h` (no drift), reports overruns.
//! * [`AbsTimer`]: a timerfd armed with absolute monotonic times, to `poll` on with a socket.
//! * [`RtRequest`]: the daemons' `--rt` flag, degrading to warnings when not permitted.
//! * [`release`]: how the gateway releases a delayed frame (timer or SO_TXTIME + fq) and what
//!   `--release auto` decides (pure; the socket side is `can::txtime`).

mod abstimer;
mod clock;
pub mod release;
mod sched;
mod timer;

pub use abstimer::{AbsTimer, set_timer_slack_1ns};
pub use clock::{ClockOffset, MonoTime, RealTime, thread_cpu_ns};
pub use sched::{RtReport, RtRequest, RtStep, RtWarning};
pub use timer::{PeriodicTimer, Tick, sleep_until};

/// Errors of the real-time helpers.
#[derive(Debug, thiserror::Error)]
pub enum RtError {
    /// The requested SCHED_FIFO priority is outside the kernel's range.
    #[error("invalid real-time priority {value}: SCHED_FIFO allows {min}..={max}")]
    InvalidPriority { value: i32, min: i32, max: i32 },
    /// The requested CPU index cannot be represented or does not exist.
    #[error("invalid CPU {cpu}: this machine has CPUs 0..{available}")]
    InvalidCpu { cpu: usize, available: usize },
    /// A timer period of zero (or too large to represent in ns).
    #[error("invalid timer period {0:?}: must be > 0 and < 2^64 ns")]
    InvalidPeriod(std::time::Duration),
    /// `clock_nanosleep` failed with something other than EINTR.
    #[error("clock_nanosleep failed: {0}")]
    Sleep(nix::errno::Errno),
    /// Strict mode: some real-time settings could not be applied.
    #[error("real-time settings not applied (strict mode): \
        {}", .0.iter().map(|w| w.to_string()).collect::<Vec<_>>().join("; "))]
    NotApplied(Vec<RtWarning>),
}
