//! `dsmc gateway`: forwards CAN frames between two interfaces with modelled
//! delay and loss, measures the delay each frame really got, and reports it.
//!
//! Design (docs/gateway.md):
//! * One thread per direction (a→b, b→a), each with its own [`Shaper`] (rules,
//!   models, release queue) and its own absolute-time timer (timerfd on
//!   CLOCK_MONOTONIC, `TFD_TIMER_ABSTIME`). A thread sleeps in `poll` on its
//!   ingress socket and its timer ([`Bus::wait_or_alarm`]): a frame is handled as soon as it arrives,
//!   and a release happens when its time comes, never after a per-frame
//!   sleep. The two directions never wait for each other.
//! * One socket per interface, shared by both threads (receive on it in one
//!   direction, send on it in the other): a socket never receives its own
//!   frames, so forwarded frames and our reports never loop back in.
//! * Delay = egress write time (CLOCK_REALTIME, just before `write(2)`) −
//!   ingress kernel RX timestamp (CLOCK_REALTIME). Releases are scheduled from
//!   the RX timestamp, so the time spent before the gateway read the frame
//!   counts against the delay, not on top of it.
//! * The main thread sends the heartbeat (status frame, [`NodeKind::Gateway`](crate::can::NodeKind::Gateway))
//!   on both interfaces, prints a summary line every few seconds and the final
//!   summary, and writes the stats JSON.

mod forward;
mod log;
pub mod release;
pub mod shaper;
pub mod spec;
pub mod stats;
pub mod status;

use super::bus::{Bus, BusRole, open_bus};
use super::error::DaemonError;
use crate::can::{Direction, IdMap, NodeState};
use crate::config::daemon::{GatewayRule, Granularity, ReportOn};
use crate::daemon::common::{RateLimit, RtArgs, StopFlag};
use crate::daemon::link::LinkWatch;
use crate::net::{LinkSpec, OrderPolicy, STREAM_CA, STREAM_SC};
use crate::rt::release::{Mechanism, ReleaseChoice};
use anyhow::Context;
use forward::{DirIo, Forwarder};
use log::{LogRec, LogTx, logger};
use shaper::{LaneCounts, Shaper, ShaperConfig};
use stats::{DelayStats, DirCounters, DirSnapshot};
use status::status_frame;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::sync_channel;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub use shaper::{FrameClass, Pending, Sent, classify};
pub use spec::{parse_can_id, parse_delay, parse_loss, parse_rule, parse_seconds};

/// Everything the gateway needs, resolved from the config file and the flags.
#[derive(Debug, Clone)]
pub struct GatewaySettings {
    /// Interface A (plant side: sensor and actuator) and B (controller side).
    pub a: String,
    pub b: String,
    /// Links for frames no rule matches: a→b (`network.sc`) and b→a (`network.ca`).
    pub link_ab: LinkSpec,
    pub link_ba: LinkSpec,
    /// Rules in precedence order (first match wins) with their labels.
    pub rules: Vec<(String, GatewayRule)>,
    pub seed: u64,
    pub granularity: Granularity,
    pub order: OrderPolicy,
    /// ID block of the loop (sequence counters, reports, status frame).
    pub ids: IdMap,
    pub reports: bool,
    pub report_on: ReportOn,
    /// Heartbeat period; zero = no status frames.
    pub status_period: Duration,
    pub summary_every: Duration,
    pub late_threshold: Duration,
    pub queue_capacity: usize,
    /// candump `-L` log of every frame received and sent.
    pub log: Option<PathBuf>,
    /// Statistics written as JSON at stop.
    pub stats_json: Option<PathBuf>,
    /// Stop by itself after this long.
    pub duration: Option<Duration>,
    pub rt: RtArgs,
    /// How delayed frames leave: `--release timer|txtime|auto` ([`release`]).
    pub release: ReleaseChoice,
}

impl Default for GatewaySettings {
    fn default() -> Self {
        GatewaySettings {
            a: "vcan0".into(),
            b: "vcan1".into(),
            link_ab: LinkSpec::default(),
            link_ba: LinkSpec::default(),
            rules: Vec::new(),
            seed: 0,
            granularity: Granularity::Frame,
            order: OrderPolicy::FifoPerId,
            ids: IdMap::default(),
            reports: true,
            report_on: ReportOn::Egress,
            status_period: Duration::from_millis(500),
            summary_every: Duration::from_secs(5),
            late_threshold: Duration::from_millis(1),
            queue_capacity: 4096,
            log: None,
            stats_json: None,
            duration: None,
            rt: RtArgs::default(),
            release: ReleaseChoice::default(),
        }
    }
}

impl GatewaySettings {
    /// The shaper configuration of one direction.
    pub fn shaper_config(&self, direction: Direction) -> ShaperConfig {
        let (link, key, stream) = match direction {
            Direction::AtoB => (&self.link_ab, "network.sc", STREAM_SC),
            Direction::BtoA => (&self.link_ba, "network.ca", STREAM_CA),
        };
        ShaperConfig {
            direction,
            default_link: link.clone(),
            default_key: key.into(),
            default_stream: stream.into(),
            rules: self.rules.clone(),
            seed: self.seed,
            granularity: self.granularity,
            order: self.order,
            ids: self.ids,
            reports: self.reports,
            queue_capacity: self.queue_capacity,
            late_threshold_ns: self.late_threshold.as_nanos().min(u128::from(u64::MAX)) as u64,
        }
    }
}

/// Final figures of one direction.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DirSummary {
    pub direction: &'static str,
    pub from: String,
    pub to: String,
    pub counters: DirSnapshot,
    /// Measured delay (egress write − ingress kernel RX stamp).
    pub delay: Option<DelayStats>,
    /// Measured − scheduled delay (how late the gateway sent); negatives as 0.
    pub lateness: Option<DelayStats>,
    /// Release timer wake-up latency (poll return − timer expiry).
    pub timer_wakeup: Option<DelayStats>,
    pub lateness_min_ms: Option<f64>,
    pub lanes: Vec<LaneSummary>,
    /// Release mechanism: `timer`, or `txtime` (then the delay is the txtime
    /// handed to fq, which never sends early; the true instant is measured
    /// from outside, `dsmc bench`).
    pub release: &'static str,
    /// Frames the kernel dropped on `from`'s socket before the gateway read
    /// them (its receive queue was full); `None` where no kernel says.
    pub rx_kernel_drops: Option<u64>,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct LaneSummary {
    pub lane: String,
    #[serde(flatten)]
    pub counts: LaneCounts,
}

/// What a run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GatewaySummary {
    pub seed: u64,
    pub runtime_s: f64,
    pub ab: DirSummary,
    pub ba: DirSummary,
    pub status_sent: u64,
    pub log_lines: u64,
    /// Log records lost because the logger fell behind.
    pub log_dropped: u64,
    /// Times interface a / b went down (`ip link set … down`) while running.
    pub outages: [u64; 2],
}

impl GatewaySummary {
    /// Human-readable final summary (several lines).
    pub fn text(&self) -> String {
        let mut s = format!(
            "dsmc gateway: final summary after {:.1} s (seed {})\n",
            self.runtime_s, self.seed
        );
        for d in [&self.ab, &self.ba] {
            s += &format!(
                "  {} {}->{}: {}\n",
                d.direction,
                d.from,
                d.to,
                d.counters.line()
            );
            s += &format!("  {} release: {}\n", d.direction, d.release);
            if let Some(n) = d.rx_kernel_drops.filter(|n| *n > 0) {
                s += &format!(
                    "  {} {n} frames dropped by the kernel on {} before the gateway read them \
                     (receive queue full: the gateway fell behind)\n",
                    d.direction, d.from
                );
            }
            if let Some(x) = d.delay {
                s += &format!(
                    "  {} delay ms: n={} min={:.3} p50={:.3} p99={:.3} max={:.3} mean={:.3}\n",
                    d.direction, x.count, x.min_ms, x.p50_ms, x.p99_ms, x.max_ms, x.mean_ms
                );
            }
            if let Some(x) = d.lateness {
                s += &format!(
                    "  {} lateness ms (measured - scheduled): p50={:.3} p99={:.3} max={:.3}\n",
                    d.direction, x.p50_ms, x.p99_ms, x.max_ms
                );
            }
            if let Some(x) = d.timer_wakeup {
                s += &format!(
                    "  {} timer wake-up ms: n={} p50={:.3} p99={:.3} max={:.3}\n",
                    d.direction, x.count, x.p50_ms, x.p99_ms, x.max_ms
                );
            }
            for l in &d.lanes {
                if l.counts.matched > 0 {
                    s += &format!(
                        "  {} lane {}: matched={} forwarded={} dropped={}\n",
                        d.direction, l.lane, l.counts.matched, l.counts.forwarded, l.counts.dropped
                    );
                }
            }
        }
        s += &format!(
            "  status frames sent={} log lines={} log dropped={} interface outages {}={} {}={}",
            self.status_sent,
            self.log_lines,
            self.log_dropped,
            self.ab.from,
            self.outages[0],
            self.ab.to,
            self.outages[1]
        );
        s
    }
}

fn dir_summary(
    sh: &Shaper,
    label: &'static str,
    (from, to): (&str, &str),
    release: Mechanism,
    rx_kernel_drops: Option<u64>,
) -> DirSummary {
    DirSummary {
        rx_kernel_drops,
        release: release.name(),
        direction: label,
        from: from.into(),
        to: to.into(),
        counters: sh.counters().snapshot(),
        delay: sh.delays().summary_ms(),
        lateness: sh.lateness().summary_ms(),
        timer_wakeup: sh.wakeups().summary_ms(),
        lateness_min_ms: sh.lateness_min_ns().map(|v| v as f64 / 1e6),
        lanes: sh
            .lane_counts()
            .into_iter()
            .map(|(lane, counts)| LaneSummary { lane, counts })
            .collect(),
    }
}

/// Run the gateway on SocketCAN until `stop` is set (or `settings.duration`
/// has passed). Errors: bad models ([`DaemonError::Config`]), `--rt` refused
/// in strict mode ([`DaemonError::Rt`]), missing interface / no SocketCAN
/// ([`DaemonError::NoCan`]), files that cannot be written.
pub fn run(s: &GatewaySettings, stop: &StopFlag) -> anyhow::Result<GatewaySummary> {
    let gw = Gateway::new(s)?;
    // Before the sockets exist: mlockall can take long (it faults in every
    // mapping), and frames arriving meanwhile would wait in the socket buffers.
    s.rt.apply()?;
    // a->b leaves on b, b->a on a. Before the sockets exist: `tc` takes a
    // while (seconds in the VM), and frames would pile up meanwhile.
    let mut mech = [Mechanism::Timer; 2];
    for (m, name) in mech.iter_mut().zip([&s.b, &s.a]) {
        *m = release::resolve(s.release, name).map_err(DaemonError::config)?;
    }
    let bus_a = open_bus(&s.a, &BusRole::Gateway)?;
    let bus_b = open_bus(&s.b, &BusRole::Gateway)?;
    for (m, (name, bus)) in mech.iter_mut().zip([(&s.b, &bus_b), (&s.a, &bus_a)]) {
        if *m == Mechanism::Txtime
            && let Err(e) = bus.enable_txtime()
        {
            if s.release == ReleaseChoice::Txtime {
                return Err(e.into());
            }
            tracing::warn!("release on {name}: SO_TXTIME refused ({e}); falling back to the timer");
            *m = Mechanism::Timer;
        }
    }
    gw.with_release(mech).run(&bus_a, &bus_b, stop)
}

/// The gateway before it runs: its settings and one [`Shaper`] (the pure
/// core: rules, models, release queue, counters) per direction.
pub struct Gateway {
    s: GatewaySettings,
    started: Instant,
    counters: [Arc<DirCounters>; 2],
    sh_ab: Shaper,
    sh_ba: Shaper,
    /// Release mechanism of a->b and b->a.
    release: [Mechanism; 2],
}

/// The candump log's writer thread and its hand-off.
struct LogThread {
    tx: LogTx,
    dropped: Arc<AtomicU64>,
    thread: JoinHandle<std::io::Result<u64>>,
}

impl LogThread {
    fn start(path: &std::path::Path, names: [String; 2]) -> anyhow::Result<LogThread> {
        let f = super::common::create_output(path, "gateway log")?;
        // 20 ms of a saturated 1 Mbit/s bus is ~200 frames; 16k leaves ample room.
        let (tx, rx) = sync_channel::<LogRec>(1 << 14);
        let thread = std::thread::Builder::new()
            .name("gw-log".into())
            .spawn(move || logger(rx, f, names))?;
        let dropped = Arc::new(AtomicU64::new(0));
        Ok(LogThread {
            tx: LogTx {
                tx,
                dropped: Arc::clone(&dropped),
            },
            dropped,
            thread,
        })
    }
}

impl Gateway {
    /// Build both directions' shapers; a bad model or rule is a config error.
    pub fn new(s: &GatewaySettings) -> Result<Gateway, DaemonError> {
        let started = Instant::now();
        let counters = [
            Arc::new(DirCounters::default()),
            Arc::new(DirCounters::default()),
        ];
        let sh_ab = Shaper::new(&s.shaper_config(Direction::AtoB), Arc::clone(&counters[0]))
            .map_err(DaemonError::config)?;
        let sh_ba = Shaper::new(&s.shaper_config(Direction::BtoA), Arc::clone(&counters[1]))
            .map_err(DaemonError::config)?;
        Ok(Gateway {
            s: s.clone(),
            started,
            counters,
            sh_ab,
            sh_ba,
            release: [Mechanism::Timer; 2],
        })
    }

    /// The release mechanisms of a->b and b->a (default: the timer for both).
    pub fn with_release(mut self, release: [Mechanism; 2]) -> Self {
        self.release = release;
        self
    }

    /// Forward between `bus_a` (interface a) and `bus_b` until `stop` is set
    /// or the duration has passed: one thread per direction, this thread
    /// watches the links, sends the heartbeat and the periodic summary.
    pub fn run<B: Bus>(
        mut self,
        bus_a: &B,
        bus_b: &B,
        stop: &StopFlag,
    ) -> anyhow::Result<GatewaySummary> {
        let s = &self.s;
        let log = match &s.log {
            Some(p) => Some(LogThread::start(p, [s.a.clone(), s.b.clone()])?),
            None => None,
        };
        let log_tx = log.as_ref().map(|l| l.tx.clone());
        tracing::info!(
            "gateway {} <-> {}: seed {}, {} rule(s), {:?}, {:?} granularity, reports {}, a->b default {:?}, b->a \
                default {:?}",
            s.a,
            s.b,
            s.seed,
            s.rules.len(),
            s.order,
            s.granularity,
            if s.reports {
                format!("{:?}", s.report_on).to_lowercase()
            } else {
                "off".into()
            },
            s.link_ab,
            s.link_ba
        );
        let down = [AtomicU64::new(0), AtomicU64::new(0)];
        let dir = |rx, tx, rx_ix: u8, tx_ix, label| DirIo {
            rx,
            tx,
            rx_ix,
            tx_ix,
            report_both: s.report_on == ReportOn::Both,
            ids: s.ids,
            log: log_tx.clone(),
            stop,
            label,
            down: &down,
            release: self.release[usize::from(rx_ix)],
        };
        let mut fwd_ab = Forwarder::new(dir(bus_a, bus_b, 0, 1, "a->b"), &mut self.sh_ab);
        let mut fwd_ba = Forwarder::new(dir(bus_b, bus_a, 1, 0, "b->a"), &mut self.sh_ba);
        let mut sup = Supervisor::new(s, [bus_a, bus_b], log_tx.clone(), &down);
        let (warm_ab, warm_ba) = (
            s.shaper_config(Direction::AtoB),
            s.shaper_config(Direction::BtoA),
        );
        let (ready_ab, ready_rx) = std::sync::mpsc::channel();
        let ready_ba = ready_ab.clone();
        let deadline = s.duration.map(|d| self.started + d);
        let counters = &self.counters;
        let result: anyhow::Result<()> = std::thread::scope(|scope| {
            let t_ab = std::thread::Builder::new()
                .name("gw-a2b".into())
                .spawn_scoped(scope, || fwd_ab.run(&warm_ab, ready_ab))?;
            let t_ba = std::thread::Builder::new()
                .name("gw-b2a".into())
                .spawn_scoped(scope, || fwd_ba.run(&warm_ba, ready_ba))?;
            // Both threads are in their loops (or gone: then recv fails at once).
            let _ = ready_rx.recv_timeout(Duration::from_secs(30));
            let _ = ready_rx.recv_timeout(Duration::from_secs(30));
            tracing::info!("forwarding started");
            let mut summary = RateLimit::new(s.summary_every);
            summary.ready(Instant::now());
            while !stop.is_stopped() {
                std::thread::sleep(Duration::from_millis(20));
                let now = Instant::now();
                if deadline.is_some_and(|d| now >= d) || t_ab.is_finished() || t_ba.is_finished() {
                    stop.stop();
                    break;
                }
                sup.check_links();
                let cur = [counters[0].snapshot(), counters[1].snapshot()];
                sup.status_if_due(now, cur);
                if summary.ready(now).is_some() {
                    tracing::info!("a->b {} | b->a {}", cur[0].short(), cur[1].short());
                }
            }
            let r_ab = t_ab.join();
            let r_ba = t_ba.join();
            if !s.status_period.is_zero() {
                let cur = [counters[0].snapshot(), counters[1].snapshot()];
                sup.send_status(NodeState::Stopping, cur);
            }
            for (label, r) in [("a->b", r_ab), ("b->a", r_ba)] {
                match r {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => anyhow::bail!("{label} forwarding failed: {e}"),
                    Err(_) => anyhow::bail!("{label} forwarding thread panicked"),
                }
            }
            Ok(())
        });
        drop(fwd_ab);
        drop(fwd_ba);
        let (status_sent, outages) = (
            sup.status_sent,
            [sup.watch[0].outages, sup.watch[1].outages],
        );
        drop(sup);
        drop(log_tx);
        let (log_lines, log_dropped) = match log {
            Some(l) => {
                drop(l.tx);
                match l.thread.join() {
                    Ok(Ok(n)) => (n, l.dropped.load(Relaxed)),
                    Ok(Err(e)) => return Err(anyhow::anyhow!("writing the log failed: {e}")),
                    Err(_) => anyhow::bail!("log thread panicked"),
                }
            }
            None => (0, 0),
        };
        result?;
        let s = &self.s;
        let summary = GatewaySummary {
            seed: s.seed,
            runtime_s: self.started.elapsed().as_secs_f64(),
            ab: dir_summary(
                &self.sh_ab,
                "a->b",
                (&s.a, &s.b),
                self.release[0],
                bus_a.rx_kernel_drops(),
            ),
            ba: dir_summary(
                &self.sh_ba,
                "b->a",
                (&s.b, &s.a),
                self.release[1],
                bus_b.rx_kernel_drops(),
            ),
            status_sent,
            log_lines,
            log_dropped,
            outages,
        };
        if let Some(p) = &s.stats_json {
            let text = serde_json::to_string_pretty(&summary)?;
            std::fs::write(p, text + "\n")
                .with_context(|| format!("cannot write stats JSON {}", p.display()))?;
        }
        Ok(summary)
    }
}

/// The main thread's part: interface state for both sockets (their flags
/// and the ENETDOWN errors the forwarding threads saw) and the heartbeat.
struct Supervisor<'a, B: Bus> {
    buses: [&'a B; 2],
    names: [&'a str; 2],
    ids: IdMap,
    status_period: Duration,
    log: Option<LogTx>,
    /// ENETDOWN errors the forwarding threads counted, and how many were seen.
    down: &'a [AtomicU64; 2],
    down_seen: [u64; 2],
    watch: [LinkWatch; 2],
    seq: u8,
    prev: [DirSnapshot; 2],
    next_status: Instant,
    status_sent: u64,
}

impl<'a, B: Bus> Supervisor<'a, B> {
    fn new(
        s: &'a GatewaySettings,
        buses: [&'a B; 2],
        log: Option<LogTx>,
        down: &'a [AtomicU64; 2],
    ) -> Self {
        let meanwhile =
            "frames due on it meanwhile are dropped (counted `tx_err`), the rest keeps forwarding";
        Supervisor {
            buses,
            names: [&s.a, &s.b],
            ids: s.ids,
            status_period: s.status_period,
            log,
            down,
            down_seen: [0; 2],
            watch: [
                LinkWatch::with_meanwhile("gateway", meanwhile),
                LinkWatch::with_meanwhile("gateway", meanwhile),
            ],
            seq: 0,
            prev: [DirSnapshot::default(); 2],
            next_status: Instant::now(),
            status_sent: 0,
        }
    }

    /// Interface state, every pass: the flags and the ENETDOWN errors the
    /// forwarding threads saw (a bounce shorter than a pass).
    fn check_links(&mut self) {
        let now = Instant::now();
        for i in 0..2 {
            let name = self.names[i];
            let n = self.down[i].load(Relaxed);
            if n != self.down_seen[i] {
                self.down_seen[i] = n;
                self.watch[i].went_down(name, now);
            }
            match self.buses[i].is_up() {
                Some(true) => {
                    self.watch[i].came_up(now);
                }
                // Down, or gone (deleted): nothing can pass until it is back.
                Some(false) | None => {
                    self.watch[i].went_down(name, now);
                }
            }
        }
    }

    /// The heartbeat when its period is over (never with a zero period).
    fn status_if_due(&mut self, now: Instant, cur: [DirSnapshot; 2]) {
        if self.status_period.is_zero() || now < self.next_status {
            return;
        }
        self.send_status(NodeState::Running, cur);
        self.next_status += self.status_period;
        if self.next_status < now {
            self.next_status = now + self.status_period;
        }
    }

    /// One STATUS on both interfaces, its faults from the counters' change.
    fn send_status(&mut self, state: NodeState, cur: [DirSnapshot; 2]) {
        let now = Instant::now();
        let link_faults = self.watch[0].status_faults(now) | self.watch[1].status_faults(now);
        if let Some(f) = status_frame(&self.ids, self.seq, state, cur, self.prev, link_faults) {
            for (ix, bus) in self.buses.iter().enumerate() {
                let r = bus.send(&f);
                self.watch[ix].on_send(&r);
                if let Ok(info) = r {
                    self.status_sent += 1;
                    if let Some(l) = &self.log {
                        l.frame(info.t_tx_ns, ix as u8, &f);
                    }
                }
            }
        }
        self.seq = self.seq.wrapping_add(1);
        self.prev = cur;
    }
}
