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

/// STATUS frames keep [`fault::INTERFACE_DOWN`](crate::can::fault::INTERFACE_DOWN)
/// set after the link is back for at least this long ...
pub const DOWN_REPORT_FOR: Duration = Duration::from_secs(1);
/// ... and in at least this many STATUS frames (so a slow heartbeat shows it too).
pub const DOWN_REPORT_MIN_STATUS: u32 = 3;
/// While down, the interface flags are read at most this often to see it come back.
const PROBE_EVERY: Duration = Duration::from_millis(50);

/// Turns "interface down" into a reported, temporary state instead of an exit:
/// receive results pass through [`LinkWatch::recv`], which logs the outage
/// (once, then rate-limited), waits `backoff` so a down link does not spin the
/// loop, and reports recovery on the next good receive or when the interface
/// flags (sysfs) say it is up again. The socket itself keeps working once the
/// link is up again (tests/bus/wire.rs).
///
/// While the link is down nothing can be sent, so the outage is reported after
/// it: [`LinkWatch::status_faults`] gives `INTERFACE_DOWN` while down and for
/// [`DOWN_REPORT_FOR`] and at least [`DOWN_REPORT_MIN_STATUS`] STATUS frames
/// after recovery.
#[derive(Debug)]
pub struct LinkWatch {
    who: &'static str,
    /// What the daemon does meanwhile, for the outage message.
    meanwhile: &'static str,
    ifname: String,
    down_since: Option<Instant>,
    /// CLOCK_REALTIME ns when the outage was seen: a frame the kernel received
    /// before it (still queued in the socket) does not show the link is back.
    down_since_rt: i64,
    /// When the link came back and how many STATUS frames reported the outage since.
    recovered: Option<(Instant, u32)>,
    /// While down, how often the interface flags are read.
    probe: RateLimit,
    warn: RateLimit,
    /// Outages seen.
    pub outages: u64,
}

impl LinkWatch {
    pub fn new(who: &'static str) -> Self {
        Self::with_meanwhile(who, "holding the fail-safe logic")
    }

    /// `meanwhile` says what the daemon keeps doing while the link is down.
    pub fn with_meanwhile(who: &'static str, meanwhile: &'static str) -> Self {
        LinkWatch {
            who,
            meanwhile,
            ifname: String::new(),
            down_since: None,
            down_since_rt: i64::MIN,
            recovered: None,
            probe: RateLimit::new(PROBE_EVERY),
            warn: RateLimit::new(Duration::from_secs(1)),
            outages: 0,
        }
    }

    /// True while the interface is down.
    pub fn is_down(&self) -> bool {
        self.down_since.is_some()
    }

    /// The link is down (an ENETDOWN, or its flags): logged and counted once
    /// per outage, then rate limited. True when this starts a new outage.
    pub fn went_down(&mut self, ifname: &str, now: Instant) -> bool {
        if self.down_since.is_some() {
            if let Some(n) = self.warn.ready(now) {
                tracing::warn!(
                    "{}: interface {ifname} still down ({n} retries since the last message)",
                    self.who
                );
            }
            return false;
        }
        self.down_since = Some(now);
        self.down_since_rt = crate::can::now_realtime_ns();
        self.recovered = None;
        self.outages += 1;
        self.ifname = ifname.to_string();
        let _ = self.warn.ready(now);
        tracing::warn!(
            "{}: interface {ifname} is down: {}, waiting for it to come back (`ip link set {ifname} up`)",
            self.who,
            self.meanwhile
        );
        true
    }

    /// The link works again: logs the recovery and starts the report window.
    /// True when it was down.
    pub fn came_up(&mut self, now: Instant) -> bool {
        let Some(t) = self.down_since.take() else {
            return false;
        };
        self.recovered = Some((now, 0));
        tracing::info!(
            "{}: interface {} up again after {:.1} s: resuming (outage {})",
            self.who,
            self.ifname,
            now.saturating_duration_since(t).as_secs_f64(),
            self.outages
        );
        true
    }

    /// While down, read the interface flags (at most every 50 ms): recovery is
    /// seen even when no frame arrives. `up` overrides the sysfs read (tests).
    fn probe(&mut self, now: Instant, up: Option<bool>) {
        if self.down_since.is_none() || self.probe.ready(now).is_none() {
            return;
        }
        if up.or_else(|| crate::can::socket::is_up(&self.ifname)) == Some(true) {
            self.came_up(now);
        }
    }

    /// Fault bits for a STATUS frame about to be sent at `now`; each call
    /// counts as one frame reporting the outage.
    pub fn status_faults(&mut self, now: Instant) -> u16 {
        if self.down_since.is_some() {
            return crate::can::fault::INTERFACE_DOWN;
        }
        match &mut self.recovered {
            Some((t, n))
                if *n < DOWN_REPORT_MIN_STATUS
                    || now.saturating_duration_since(*t) < DOWN_REPORT_FOR =>
            {
                *n += 1;
                crate::can::fault::INTERFACE_DOWN
            }
            Some(_) => {
                self.recovered = None;
                0
            }
            None => 0,
        }
    }

    /// A send result: a frame sent means the link is up, `InterfaceDown`
    /// means it is down (seen even when no receive reports it).
    pub fn on_send<T>(&mut self, r: &Result<T, crate::can::SocketError>) {
        self.on_send_at(r, Instant::now());
    }

    fn on_send_at<T>(&mut self, r: &Result<T, crate::can::SocketError>, now: Instant) {
        match r {
            Ok(_) => {
                self.came_up(now);
            }
            Err(crate::can::SocketError::InterfaceDown { ifname }) => {
                self.went_down(ifname, now);
            }
            Err(_) => {}
        }
    }

    /// A receive result: frames and timeouts pass; `InterfaceDown` is logged,
    /// waited out for `backoff` and turned into `Ok(None)`; other errors stay errors.
    pub fn recv(
        &mut self,
        r: Result<Option<crate::can::RxEvent>, crate::can::SocketError>,
        backoff: Duration,
    ) -> anyhow::Result<Option<crate::can::RxEvent>> {
        self.recv_at(r, backoff, Instant::now(), None)
    }

    fn recv_at(
        &mut self,
        r: Result<Option<crate::can::RxEvent>, crate::can::SocketError>,
        backoff: Duration,
        now: Instant,
        up: Option<bool>,
    ) -> anyhow::Result<Option<crate::can::RxEvent>> {
        match r {
            Ok(ev) => {
                let rx_ns = match &ev {
                    Some(crate::can::RxEvent::Frame(r)) => Some(r.t_rx_ns),
                    Some(crate::can::RxEvent::Error(e)) => Some(e.t_rx_ns),
                    None => None,
                };
                match rx_ns {
                    // received after the outage began: the link is up
                    Some(t) if t >= self.down_since_rt => {
                        self.came_up(now);
                    }
                    // a frame queued before it, or no frame: ask the flags
                    _ => self.probe(now, up),
                }
                Ok(ev)
            }
            Err(crate::can::SocketError::InterfaceDown { ifname }) => {
                self.went_down(&ifname, now);
                std::thread::sleep(backoff.max(Duration::from_millis(1)));
                Ok(None)
            }
            Err(e) => Err(e.into_anyhow()),
        }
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
        .map_err(|e| crate::cli::CliError::Config(e.to_string()))?;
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

/// A node's STATUS heartbeat: sent every `can.heartbeat` and at once when the
/// node's state changes; the counters go on the wire mod 2^16 (docs/protocol.md).
pub struct Heartbeat {
    node: crate::can::NodeKind,
    every: Duration,
    next: crate::rt::MonoTime,
    seq: u8,
    last: crate::can::NodeState,
}

impl Heartbeat {
    /// The first STATUS is due at once.
    pub fn new(node: crate::can::NodeKind, every_s: f64) -> Self {
        Heartbeat {
            node,
            every: Duration::from_secs_f64(every_s.max(0.0)),
            next: crate::rt::MonoTime::now(),
            seq: 0,
            last: crate::can::NodeState::Init,
        }
    }

    pub fn every(&self) -> Duration {
        self.every
    }

    /// The state the last STATUS carried (`Init` before the first).
    pub fn last_state(&self) -> crate::can::NodeState {
        self.last
    }

    /// A STATUS is due: the period is over or the state changed.
    pub fn due(&self, state: crate::can::NodeState) -> bool {
        crate::rt::MonoTime::now() >= self.next || state != self.last
    }

    /// Send one STATUS now, with the link's INTERFACE_DOWN added to `faults`, into
    /// the candump log; the send result goes to `link` (a failed send can be the
    /// first sign of an outage). Starts the next period.
    #[allow(clippy::too_many_arguments)]
    pub fn send(
        &mut self,
        bus: &crate::can::CanBus,
        map: &crate::can::IdMap,
        log: &mut super::plant::BusLog,
        link: &mut LinkWatch,
        state: crate::can::NodeState,
        faults: u16,
        rejected: u64,
        lost: u64,
    ) {
        let faults = faults | link.status_faults(Instant::now());
        let st = crate::can::Status {
            node: self.node,
            seq: self.seq,
            state,
            faults,
            rejected: rejected as u16,
            lost: lost as u16,
        };
        if let Ok(f) = st.encode(map) {
            let r = bus.send(&f);
            link.on_send(&r);
            if let Ok(info) = r {
                log.tx(info.t_tx_ns, &f);
            }
        }
        self.seq = self.seq.wrapping_add(1);
        self.last = state;
        self.next = crate::rt::MonoTime::now().plus(self.every);
    }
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

    use crate::can::{Received, RxEvent, SocketError, WireFrame, fault::INTERFACE_DOWN};

    fn down() -> Result<Option<RxEvent>, SocketError> {
        Err(SocketError::InterfaceDown {
            ifname: "vcanX".into(),
        })
    }
    fn frame() -> Result<Option<RxEvent>, SocketError> {
        let f = WireFrame::new(
            socketcan::Id::Standard(socketcan::StandardId::ZERO),
            false,
            &[1],
        );
        Ok(Some(RxEvent::Frame(Received::new(
            f,
            crate::can::now_realtime_ns(),
        ))))
    }
    /// A frame the kernel received long before (queued in the socket).
    fn queued_frame() -> Result<Option<RxEvent>, SocketError> {
        match frame() {
            Ok(Some(RxEvent::Frame(mut r))) => {
                r.t_rx_ns -= 10_000_000_000;
                Ok(Some(RxEvent::Frame(r)))
            }
            other => other,
        }
    }
    const B: Duration = Duration::from_millis(1);
    fn ms(t0: Instant, v: u64) -> Instant {
        t0 + Duration::from_millis(v)
    }

    #[test]
    fn link_watch_counts_one_outage_per_down_period() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        assert!(!w.is_down());
        assert_eq!(w.status_faults(t0), 0);
        assert!(w.recv_at(down(), B, t0, None).unwrap().is_none());
        assert!(w.is_down());
        // More errors and timeouts while down (flags still down): the same outage.
        assert!(w.recv_at(down(), B, ms(t0, 10), None).unwrap().is_none());
        assert!(
            w.recv_at(Ok(None), B, ms(t0, 20), Some(false))
                .unwrap()
                .is_none()
        );
        assert!(w.is_down());
        assert_eq!(w.outages, 1);
        assert_eq!(w.status_faults(ms(t0, 30)), INTERFACE_DOWN);
        // A frame ends it and passes through.
        assert!(matches!(
            w.recv_at(frame(), B, ms(t0, 40), None).unwrap(),
            Some(RxEvent::Frame(_))
        ));
        assert!(!w.is_down());
        // A second outage counts again.
        w.recv_at(down(), B, ms(t0, 5000), None).unwrap();
        assert_eq!(w.outages, 2);
        assert!(w.is_down());
    }

    #[test]
    fn link_watch_reports_down_for_a_second_and_three_status_frames_after_recovery() {
        let t0 = Instant::now();
        // Fast heartbeat (50 ms): the bit stays for 1 s after recovery, then clears.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, None).unwrap();
        w.recv_at(frame(), B, ms(t0, 500), None).unwrap();
        let up = ms(t0, 500);
        let bits: Vec<u16> = (0..30)
            .map(|i| w.status_faults(up + Duration::from_millis(50 * i)))
            .collect();
        let set = bits.iter().take_while(|b| **b == INTERFACE_DOWN).count();
        assert_eq!(set, 20, "{bits:?}"); // t = 0, 50, ..., 950 ms after recovery
        assert!(bits[set..].iter().all(|b| *b == 0), "{bits:?}");
        // Slow heartbeat (2 s): still three frames carry it.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, None).unwrap();
        w.recv_at(frame(), B, ms(t0, 100), None).unwrap();
        let bits: Vec<u16> = (0..5)
            .map(|i| w.status_faults(ms(t0, 100 + 2000 * i)))
            .collect();
        assert_eq!(bits, [INTERFACE_DOWN, INTERFACE_DOWN, INTERFACE_DOWN, 0, 0]);
        // A new outage inside the window restarts it.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, None).unwrap();
        w.recv_at(frame(), B, ms(t0, 100), None).unwrap();
        assert_eq!(w.status_faults(ms(t0, 900)), INTERFACE_DOWN);
        w.recv_at(down(), B, ms(t0, 950), None).unwrap();
        w.recv_at(frame(), B, ms(t0, 1000), None).unwrap();
        assert_eq!(w.outages, 2);
        for t in [1000, 1500, 1990] {
            assert_eq!(w.status_faults(ms(t0, t)), INTERFACE_DOWN, "at {t} ms");
        }
        assert_eq!(w.status_faults(ms(t0, 2010)), 0);
    }

    #[test]
    fn link_watch_a_frame_queued_before_the_outage_does_not_end_it() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, None).unwrap();
        // read after the link went down, received before: still down
        assert!(
            w.recv_at(queued_frame(), B, ms(t0, 5), Some(false))
                .unwrap()
                .is_some()
        );
        assert!(w.is_down());
        // one received after it ends the outage
        w.recv_at(frame(), B, ms(t0, 10), None).unwrap();
        assert!(!w.is_down());
        assert_eq!(w.outages, 1);
    }

    #[test]
    fn link_watch_sees_recovery_from_the_flags_without_traffic() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, None).unwrap();
        w.recv_at(Ok(None), B, ms(t0, 10), Some(false)).unwrap();
        assert!(w.is_down());
        // Up now, but the flags are read at most every 50 ms.
        w.recv_at(Ok(None), B, ms(t0, 30), Some(true)).unwrap();
        assert!(w.is_down());
        w.recv_at(Ok(None), B, ms(t0, 70), Some(true)).unwrap();
        assert!(!w.is_down());
        assert_eq!(w.status_faults(ms(t0, 80)), INTERFACE_DOWN);
        assert_eq!(w.outages, 1);
        // Direct transitions (the gateway's main thread uses these).
        let mut g = LinkWatch::with_meanwhile("gw", "forwarding the other direction");
        assert!(!g.came_up(t0));
        assert!(g.went_down("vcanY", t0));
        assert!(!g.went_down("vcanY", ms(t0, 5)));
        assert!(g.came_up(ms(t0, 10)));
        assert_eq!(g.outages, 1);
    }

    #[test]
    fn link_watch_follows_send_results() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.on_send_at(&Ok::<(), SocketError>(()), t0);
        assert!(!w.is_down());
        w.on_send_at(
            &Err::<(), _>(SocketError::TxQueueFull {
                ifname: "vcanX".into(),
                attempts: 1,
            }),
            t0,
        );
        assert!(!w.is_down(), "a full queue is not an outage");
        w.on_send_at(
            &Err::<(), _>(SocketError::InterfaceDown {
                ifname: "vcanX".into(),
            }),
            ms(t0, 1),
        );
        w.on_send_at(
            &Err::<(), _>(SocketError::InterfaceDown {
                ifname: "vcanX".into(),
            }),
            ms(t0, 2),
        );
        assert!(w.is_down());
        assert_eq!(w.outages, 1);
        w.on_send_at(&Ok::<(), SocketError>(()), ms(t0, 300));
        assert!(!w.is_down());
        assert_eq!(w.status_faults(ms(t0, 300)), INTERFACE_DOWN);
    }

    #[test]
    fn link_watch_passes_other_errors_through() {
        let mut w = LinkWatch::new("test");
        let e = w
            .recv(
                Err(SocketError::TxQueueFull {
                    ifname: "vcanX".into(),
                    attempts: 3,
                }),
                B,
            )
            .unwrap_err();
        assert!(e.to_string().contains("transmit queue"), "{e}");
        let e = w
            .recv(
                Err(SocketError::NoInterface {
                    ifname: "vcanX".into(),
                }),
                B,
            )
            .unwrap_err();
        assert!(
            e.downcast_ref::<SocketError>()
                .is_some_and(SocketError::is_no_can),
            "{e}"
        );
        assert!(!w.is_down());
        assert_eq!(w.outages, 0);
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
