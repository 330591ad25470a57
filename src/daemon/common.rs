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
        RtRequest {
            priority: Some(self.rt_priority),
            lock_memory: true,
            cpu: self.cpu,
        }
    }

    /// Apply the request to the calling thread, logging what took effect and what did not.
    /// Errors (invalid values, or strict mode with a setting refused) map to exit code 4.
    pub fn apply(&self) -> anyhow::Result<()> {
        let req = self.request();
        if req.is_empty() {
            return Ok(());
        }
        let result = if self.rt_strict {
            req.apply_strict()
        } else {
            req.apply()
        };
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
            Err(e) => Err(super::error::DaemonError::Rt(e).into()),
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

/// A point on a clock [`RateLimit`] can measure intervals on.
pub trait TimePoint: Copy {
    /// Time from `earlier` to `self` (zero if `self` is earlier).
    fn since(self, earlier: Self) -> Duration;
}

impl TimePoint for Instant {
    fn since(self, earlier: Self) -> Duration {
        self.saturating_duration_since(earlier)
    }
}

/// Nanoseconds on one clock, e.g. kernel RX time stamps (the pure daemon
/// cores rate-limit on those, never reading a clock themselves).
impl TimePoint for i64 {
    fn since(self, earlier: Self) -> Duration {
        Duration::from_nanos(u64::try_from(self.saturating_sub(earlier)).unwrap_or(0))
    }
}

/// Lets an action through at most once per interval (summaries, repeated warnings).
#[derive(Debug, Clone)]
pub struct RateLimit<T = Instant> {
    every: Duration,
    last: Option<T>,
    suppressed: u64,
}

impl<T: TimePoint> RateLimit<T> {
    /// `const`, so a free function's warnings can be limited by a `static`
    /// (in a `Mutex`).
    pub const fn new(every: Duration) -> Self {
        RateLimit {
            every,
            last: None,
            suppressed: 0,
        }
    }

    /// `Some(n)` when the action may run now, with `n` = how many calls were
    /// suppressed since the last one; `None` otherwise.
    pub fn ready(&mut self, now: T) -> Option<u64> {
        match self.last {
            Some(t) if now.since(t) < self.every => {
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

/// The authenticated command mode's authenticator of a daemon (`None` when
/// `can.auth_key` is not set), logged as on with what it does for `who`.
/// A bad key file is a config error (exit code 2) naming `can.auth_key`.
pub fn load_authenticator(
    cfg: &crate::config::LoopConfig,
    base: Option<&std::path::Path>,
    who: &str,
    effect: &str,
) -> anyhow::Result<Option<crate::can::auth::Authenticator>> {
    let auth = cfg
        .can
        .authenticator(base)
        .map_err(super::error::DaemonError::config)?;
    if let Some(a) = &auth {
        tracing::info!(
            "{who}: authenticated commands on (key file {}, freshness window {} us): {effect}",
            cfg.can
                .auth_key_path(base)
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            a.window_us()
        );
    }
    Ok(auth)
}

/// How many earlier versions of an output file [`create_output`] keeps.
pub const KEEP_PREVIOUS: usize = 5;

/// Create an output file (trace, CSV log, candump log) for a daemon. A
/// non-empty file already there is kept as `<path>.1` (older ones shift to
/// `.2` … `.5`, the oldest is dropped), like savelog: a daemon restarted by
/// systemd after a crash must not overwrite the rows of the run that crashed.
pub fn create_output(path: &std::path::Path, what: &str) -> anyhow::Result<std::fs::File> {
    use anyhow::Context;
    let numbered = |i: usize| {
        let mut s = path.as_os_str().to_owned();
        s.push(format!(".{i}"));
        std::path::PathBuf::from(s)
    };
    let old = std::fs::symlink_metadata(path)
        .ok()
        .filter(|m| m.is_file() && m.len() > 0);
    if old.is_some() {
        for i in (1..KEEP_PREVIOUS).rev() {
            let from = numbered(i);
            if from.exists() {
                std::fs::rename(&from, numbered(i + 1)).with_context(|| {
                    format!("{what}: cannot rename {} to keep it", from.display())
                })?;
            }
        }
        let kept = numbered(1);
        std::fs::rename(path, &kept).with_context(|| {
            format!("{what}: {} exists and cannot be kept as {} (a restart must not overwrite it): check the \
                directory's permissions", path.display(), kept.display())
        })?;
        tracing::info!(
            "{what}: the previous {} is kept as {}",
            path.display(),
            kept.display()
        );
    }
    std::fs::File::create(path).with_context(|| format!("{what}: cannot create {}", path.display()))
}

/// `[packetized]` on the bus: the horizon N (None when off), or a config
/// error naming what the loop lacks. The horizon is one CAN FD frame
/// (`can::packet`); we chose not to split it over classic frames, so classic
/// CAN is refused, as are the combinations the daemons do not implement.
pub fn packetized_horizon(
    cfg: &crate::config::LoopConfig,
) -> Result<Option<usize>, super::error::DaemonError> {
    let Some(p) = cfg.packetized else {
        return Ok(None);
    };
    let refuse = |why: String| Err(super::error::DaemonError::Config(why));
    let len = crate::can::packet::CommandPacket::len_for(p.horizon);
    if !cfg.can.fd {
        return refuse(format!(
            "packetized.horizon = {}: the horizon is sent as one CAN FD frame of {len} bytes; set \
             can.fd = true on an FD-capable interface (vcan: `ip link set DEV mtu 72`); classic CAN \
             carries one input per command",
            p.horizon
        ));
    }
    if cfg.can.auth_key.is_some() {
        return refuse(
            "packetized = { ... } with can.auth_key: authenticated commands are 20-byte frames of \
             one input; the daemons do not sign packetized commands"
                .into(),
        );
    }
    if cfg.playout.is_some() {
        return refuse(
            "packetized = { ... } with [playout]: the daemons do not combine them (dsmc sim does)"
                .into(),
        );
    }
    Ok(Some(p.horizon))
}

#[cfg(test)]
mod tests {

    #[test]
    fn create_output_keeps_earlier_runs_numbered() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("trace.csv");
        let read = |q: &std::path::Path| std::fs::read_to_string(q).unwrap_or_default();
        let num = |i: usize| dir.path().join(format!("trace.csv.{i}"));
        for run in 1..=KEEP_PREVIOUS + 2 {
            use std::io::Write;
            let mut f = create_output(&p, "trace").unwrap();
            writeln!(f, "run {run}").unwrap();
        }
        let last = KEEP_PREVIOUS + 2;
        assert_eq!(read(&p), format!("run {last}\n"));
        for i in 1..=KEEP_PREVIOUS {
            assert_eq!(
                read(&num(i)),
                format!("run {}\n", last - i),
                "trace.csv.{i}"
            );
        }
        assert!(
            !num(KEEP_PREVIOUS + 1).exists(),
            "only {KEEP_PREVIOUS} earlier runs are kept"
        );
        // an empty file (a run that wrote nothing) is simply replaced
        std::fs::write(&p, "").unwrap();
        create_output(&p, "trace").unwrap();
        assert_eq!(read(&num(1)), format!("run {}\n", last - 1));
        // a directory where the file should be: an error naming the path
        let d = dir.path().join("sub");
        std::fs::create_dir(&d).unwrap();
        let e = create_output(&d, "trace").unwrap_err();
        assert!(format!("{e:#}").contains("sub"), "{e:#}");
    }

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
        let args = RtArgs {
            rt: false,
            rt_priority: 50,
            cpu: Some(0),
            rt_strict: false,
        };
        assert!(args.request().is_empty());
        let args = RtArgs { rt: true, ..args };
        let req = args.request();
        assert_eq!(req.priority, Some(50));
        assert!(req.lock_memory);
    }
}
