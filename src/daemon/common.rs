//! Plumbing shared by the daemons: the stop flag (Ctrl-C / SIGTERM), `--rt` flags,
//! and a rate limiter for periodic summaries and repeated warnings.

use crate::rt::RtRequest;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Real-time flags every daemon accepts (`#[command(flatten)]` them into `Args`).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RtArgs {
    /// Request real-time scheduling: SCHED_FIFO, mlockall. Falls back with a warning
    /// when not permitted (run as root, or give CAP_SYS_NICE / LimitRTPRIO= in systemd).
    #[arg(long)]
    pub rt: bool,
    /// SCHED_FIFO priority used with --rt (1..=99).
    #[arg(long, default_value_t = 50, value_name = "PRIO")]
    pub rt_priority: i32,
    /// Pin the daemon's control thread to this CPU (with --rt).
    #[arg(long, value_name = "CPU")]
    pub cpu: Option<usize>,
    /// With --rt: fail (exit code 4) instead of warning when a setting cannot be applied.
    #[arg(long)]
    pub rt_strict: bool,
}

impl RtArgs {
    /// The request these flags describe; empty when `--rt` is not given.
    pub fn request(&self) -> RtRequest {
        if !self.rt {
            return RtRequest::default();
        }
        RtRequest { priority: Some(self.rt_priority), lock_memory: true, cpu: self.cpu }
    }

    /// Apply the request to the calling thread, logging what took effect and what did not.
    /// Errors (invalid values, or strict mode with a setting refused) map to exit code 4.
    pub fn apply(&self) -> anyhow::Result<()> {
        let req = self.request();
        if req.is_empty() {
            return Ok(());
        }
        let result = if self.rt_strict { req.apply_strict() } else { req.apply() };
        match result {
            Ok(report) => {
                for w in &report.warnings {
                    tracing::warn!("--rt: {w}");
                }
                if !report.applied.is_empty() {
                    tracing::info!("--rt: applied {:?}", report.applied);
                }
                Ok(())
            }
            Err(e) => Err(crate::cli::CliError::Permission(format!("--rt: {e}")).into()),
        }
    }
}

/// Set when the process receives Ctrl-C or SIGTERM; loops poll it each period.
#[derive(Clone, Debug)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    /// A flag that only [`StopFlag::stop`] sets (tests, embedded use).
    pub fn new() -> Self {
        StopFlag(Arc::new(AtomicBool::new(false)))
    }

    /// A flag set by SIGINT/SIGTERM. Only one handler can exist per process: a second
    /// call returns a flag that is still settable by [`StopFlag::stop`] and warns.
    pub fn from_signals() -> Self {
        let flag = StopFlag::new();
        let f = flag.clone();
        if let Err(e) = ctrlc::set_handler(move || f.stop()) {
            tracing::warn!("could not install the Ctrl-C/SIGTERM handler: {e}");
        }
        flag
    }

    pub fn stop(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_stopped(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

impl Default for StopFlag {
    fn default() -> Self {
        Self::new()
    }
}

/// Turns "interface down" into a reported, temporary state instead of an exit:
/// receive results pass through [`LinkWatch::recv`], which logs the outage
/// (once, then rate-limited), waits `backoff` so a down link does not spin the
/// loop, and reports recovery on the next good receive. The socket itself
/// keeps working once the link is up again (tests/bus/wire.rs).
#[derive(Debug)]
pub struct LinkWatch {
    who: &'static str,
    down_since: Option<Instant>,
    warn: RateLimit,
    /// Outages seen.
    pub outages: u64,
}

impl LinkWatch {
    pub fn new(who: &'static str) -> Self {
        LinkWatch { who, down_since: None, warn: RateLimit::new(Duration::from_secs(1)), outages: 0 }
    }

    /// True while the interface is down (drives the INTERFACE_DOWN fault bit).
    pub fn is_down(&self) -> bool {
        self.down_since.is_some()
    }

    /// A receive result: frames and timeouts pass; `InterfaceDown` is logged,
    /// waited out for `backoff` and turned into `Ok(None)`; other errors stay errors.
    pub fn recv(
        &mut self,
        r: Result<Option<crate::can::RxEvent>, crate::can::SocketError>,
        backoff: Duration,
    ) -> anyhow::Result<Option<crate::can::RxEvent>> {
        match r {
            Ok(ev) => {
                if ev.is_some() && let Some(t) = self.down_since.take() {
                    tracing::info!("{}: interface up again after {:.1} s: resuming", self.who, t.elapsed().as_secs_f64());
                }
                Ok(ev)
            }
            Err(crate::can::SocketError::InterfaceDown { ifname }) => {
                let now = Instant::now();
                if self.down_since.is_none() {
                    self.down_since = Some(now);
                    self.outages += 1;
                    tracing::warn!("{}: interface {ifname} is down: holding the fail-safe logic, waiting for it to come back (`ip link set {ifname} up`)", self.who);
                } else if let Some(n) = self.warn.ready(now) {
                    tracing::warn!("{}: interface {ifname} still down ({n} retries since the last message)", self.who);
                }
                std::thread::sleep(backoff.max(Duration::from_millis(1)));
                Ok(None)
            }
            Err(e) => Err(e.into_anyhow()),
        }
    }
}

/// Lets an action through at most once per interval (summaries, repeated warnings).
#[derive(Debug, Clone)]
pub struct RateLimit {
    every: Duration,
    last: Option<Instant>,
    suppressed: u64,
}

impl RateLimit {
    pub fn new(every: Duration) -> Self {
        RateLimit { every, last: None, suppressed: 0 }
    }

    /// `Some(n)` when the action may run now, with `n` = how many calls were
    /// suppressed since the last one; `None` otherwise.
    pub fn ready(&mut self, now: Instant) -> Option<u64> {
        match self.last {
            Some(t) if now.duration_since(t) < self.every => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_limit_counts_suppressed_calls() {
        let t0 = Instant::now();
        let mut r = RateLimit::new(Duration::from_secs(1));
        assert_eq!(r.ready(t0), Some(0));
        assert_eq!(r.ready(t0 + Duration::from_millis(10)), None);
        assert_eq!(r.ready(t0 + Duration::from_millis(20)), None);
        assert_eq!(r.ready(t0 + Duration::from_millis(1001)), Some(2));
    }

    #[test]
    fn stop_flag_is_shared_between_clones() {
        let a = StopFlag::new();
        let b = a.clone();
        assert!(!b.is_stopped());
        a.stop();
        assert!(b.is_stopped());
    }

    #[test]
    fn rt_request_is_empty_without_flag() {
        let args = RtArgs { rt: false, rt_priority: 50, cpu: Some(0), rt_strict: false };
        assert!(args.request().is_empty());
        let args = RtArgs { rt: true, ..args };
        let req = args.request();
        assert_eq!(req.priority, Some(50));
        assert!(req.lock_memory);
    }
}
