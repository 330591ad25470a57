//! `dsmc gateway`: forwards CAN frames between two interfaces with modelled
//! delay and loss, measures the delay each frame really got, and reports it.
//!
//! Design (docs/gateway.md):
//! * One thread per direction (a→b, b→a), each with its own [`Shaper`] (rules,
//!   models, release queue) and its own absolute-time timer (timerfd on
//!   CLOCK_MONOTONIC, `TFD_TIMER_ABSTIME`). A thread sleeps in `poll` on its
//!   ingress socket and its timer: a frame is handled as soon as it arrives,
//!   and a release happens when its time comes, never after a per-frame
//!   sleep. The two directions never wait for each other.
//! * One socket per interface, shared by both threads (receive on it in one
//!   direction, send on it in the other): a socket never receives its own
//!   frames, so forwarded frames and our reports never loop back in.
//! * Delay = egress write time (CLOCK_REALTIME, just before `write(2)`) −
//!   ingress kernel RX timestamp (CLOCK_REALTIME). Releases are scheduled from
//!   the RX timestamp, so the time spent before the gateway read the frame
//!   counts against the delay, not on top of it.
//! * The main thread sends the heartbeat (status frame, [`NodeKind::Gateway`])
//!   on both interfaces, prints a summary line every few seconds and the final
//!   summary, and writes the stats JSON.

pub mod shaper;
pub mod spec;
pub mod stats;

use super::bus::{Alarm, Bus, BusRole, open_bus};
use super::error::DaemonError;
use crate::can::dump::DumpWriter;
use crate::can::{
    DelayReport, Direction, IdMap, NodeKind, NodeState, RxEvent, Status, WireFrame, fault,
};
use crate::config::daemon::{GatewayRule, Granularity, ReportOn};
use crate::daemon::common::{LinkWatch, RateLimit, RtArgs, StopFlag};
use crate::net::{LinkSpec, OrderPolicy, STREAM_CA, STREAM_SC};
use crate::rt::{ClockOffset, MonoTime, RealTime, set_timer_slack_1ns};
use anyhow::Context;
use shaper::{Ingress, LaneCounts, Shaper, ShaperConfig};
use stats::{DelayStats, DirCounters, DirSnapshot};
use std::io::{self, BufWriter, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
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

// ---------- logging (candump -L) ----------

#[derive(Clone, Copy)]
enum LogEv {
    Frame(WireFrame),
    Error { class: u32, data: [u8; 8] },
}

#[derive(Clone, Copy)]
struct LogRec {
    t_ns: i64,
    iface: u8,
    ev: LogEv,
}

/// Non-blocking hand-off to the logger thread: a full channel drops the record (counted).
#[derive(Clone)]
struct LogTx {
    tx: SyncSender<LogRec>,
    dropped: Arc<AtomicU64>,
}

impl LogTx {
    fn frame(&self, t_ns: i64, iface: u8, f: &WireFrame) {
        self.put(LogRec {
            t_ns,
            iface,
            ev: LogEv::Frame(*f),
        });
    }
    fn put(&self, r: LogRec) {
        if let Err(TrySendError::Full(_)) = self.tx.try_send(r) {
            self.dropped.fetch_add(1, Relaxed);
        }
    }
}

/// Drains the channel every 20 ms instead of blocking on it: a blocked
/// receiver would make every forwarded frame pay a futex wake-up and a
/// context switch in the forwarding thread.
fn logger(rx: Receiver<LogRec>, file: std::fs::File, names: [String; 2]) -> io::Result<u64> {
    let mut w = DumpWriter::new(BufWriter::with_capacity(1 << 16, file));
    loop {
        let mut closed = false;
        loop {
            match rx.try_recv() {
                Ok(r) => {
                    let name = &names[usize::from(r.iface & 1)];
                    match r.ev {
                        LogEv::Frame(f) => w.write_frame(r.t_ns, name, &f)?,
                        LogEv::Error { class, data } => {
                            w.write_error(name, &crate::can::ErrorReport::new(class, data, r.t_ns))?
                        }
                    }
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    closed = true;
                    break;
                }
            }
        }
        if closed {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    w.flush()?;
    let n = w.lines();
    let mut inner = w.into_inner();
    inner.flush()?;
    inner.get_ref().sync_all()?;
    Ok(n)
}

// ---------- one direction ----------

struct DirIo<'a, B: Bus> {
    rx: &'a B,
    tx: &'a B,
    /// Index (0 = a, 1 = b) of rx / tx, for the log.
    rx_ix: u8,
    tx_ix: u8,
    report_both: bool,
    ids: IdMap,
    log: Option<LogTx>,
    stop: &'a StopFlag,
    label: &'static str,
    /// ENETDOWN errors seen per interface (0 = a, 1 = b), for the main thread's [`LinkWatch`].
    down: &'a [AtomicU64; 2],
}

impl<B: Bus> DirIo<'_, B> {
    /// Counts an interface-down error for the main thread; whether it was one.
    fn note_down(&self, ix: u8, e: &crate::can::SocketError) -> bool {
        let down = e.is_interface_down();
        if down {
            self.down[usize::from(ix & 1)].fetch_add(1, Relaxed);
        }
        down
    }
}

fn send_report<B: Bus>(io: &DirIo<'_, B>, sh: &Shaper, rep: DelayReport) {
    let c = sh.counters();
    let frame = match rep.encode(&io.ids) {
        Ok(f) => f,
        Err(e) => {
            c.report_errors.fetch_add(1, Relaxed);
            tracing::debug!("{}: cannot encode delay report: {e}", io.label);
            return;
        }
    };
    let targets: &[(&B, u8)] = if io.report_both {
        &[(io.tx, io.tx_ix), (io.rx, io.rx_ix)]
    } else {
        &[(io.tx, io.tx_ix)]
    };
    for (bus, ix) in targets {
        match bus.send(&frame) {
            Ok(info) => {
                c.reports.fetch_add(1, Relaxed);
                if let Some(l) = &io.log {
                    l.frame(info.t_tx_ns, *ix, &frame);
                }
            }
            Err(e) => {
                c.report_errors.fetch_add(1, Relaxed);
                io.note_down(*ix, &e);
            }
        }
    }
}

fn release_due<B: Bus>(io: &DirIo<'_, B>, sh: &mut Shaper, warn: &mut RateLimit) {
    let now = MonoTime::now().0;
    while let Some(r) = sh.pop_due(now) {
        match io.tx.send(&r.item.frame) {
            Ok(info) => {
                let s = sh.sent(&r, info.t_tx_ns);
                if let Some(l) = &io.log {
                    l.frame(info.t_tx_ns, io.tx_ix, &r.item.frame);
                }
                if let Some(rep) = s.report {
                    send_report(io, sh, rep);
                }
            }
            Err(e) => {
                // An interface down is logged once by the main thread (LinkWatch).
                let down = io.note_down(io.tx_ix, &e);
                if !down && let Some(n) = warn.ready(Instant::now()) {
                    tracing::warn!(
                        "{}: frame {} not sent: {e} ({n} similar warnings suppressed)",
                        io.label,
                        r.item.frame.candump_body()
                    );
                }
                if let Some(rep) = sh.send_failed(&r) {
                    send_report(io, sh, rep);
                }
            }
        }
    }
}

/// Runs the forwarding path once on a throwaway shaper (its own counters,
/// another seed), so the first real frames do not pay for first-touch page
/// faults and, in the emulated VM, code translation (measured: the first
/// frames after start-up were ~250 ms late without this).
fn warm_up(cfg: &ShaperConfig, ids: &IdMap) {
    let mut cfg = cfg.clone();
    cfg.seed ^= 0x005E_ED0F_57A2_7EA5;
    let Ok(mut sh) = Shaper::new(&cfg, Arc::new(DirCounters::default())) else {
        return;
    };
    let mut frames = vec![WireFrame::new(
        socketcan::Id::Standard(socketcan::StandardId::ZERO),
        false,
        &[0; 8],
    )];
    let sensor = crate::can::SensorFrame {
        seq: 0,
        index: 0,
        count: 1,
        kind: crate::can::SampleKind::State,
        t_us: 0,
        value: 0.0,
    };
    let command = crate::can::CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 0.0,
    };
    frames.extend(sensor.encode(ids).ok());
    frames.extend(command.encode(ids).ok());
    let t0 = MonoTime::now().0;
    let r0 = crate::can::now_realtime_ns();
    for (k, f) in frames.iter().cycle().take(16).enumerate() {
        let _ = sh.ingress(*f, r0 + k as i64, t0 + k as u64);
    }
    while let Some(r) = sh.pop_due(u64::MAX) {
        if let Some(rep) = sh.sent(&r, r0).report {
            let _ = rep.encode(ids);
        }
    }
    let _ = sh.delays().summary_ms();
}

fn forward_loop<B: Bus>(
    io: &DirIo<'_, B>,
    sh: &mut Shaper,
    warm: &ShaperConfig,
    ready: std::sync::mpsc::Sender<()>,
) -> io::Result<()> {
    set_timer_slack_1ns();
    warm_up(warm, &io.ids);
    let mut timer = io.rx.alarm()?;
    let mut offset = ClockOffset::measure();
    let mut offset_at = Instant::now();
    let mut warn_tx = RateLimit::new(Duration::from_secs(5));
    let mut warn_rx = RateLimit::new(Duration::from_secs(5));
    let mut warn_model = RateLimit::new(Duration::from_secs(5));
    let mut warn_bad = RateLimit::new(Duration::from_secs(1));
    let mut warn_err = RateLimit::new(Duration::from_secs(1));
    let c = Arc::clone(sh.counters());
    let mut ready = Some(ready);
    while !io.stop.is_stopped() {
        // The 100 ms cap only bounds how long a stop request waits.
        if let Some(t) = io
            .rx
            .wait_or_alarm(&mut timer, Duration::from_millis(100))?
        {
            sh.record_wakeup(MonoTime::now().0.saturating_sub(t));
        }
        if offset_at.elapsed() >= Duration::from_secs(1) {
            offset = ClockOffset::measure();
            offset_at = Instant::now();
        }
        // Always try (non-blocking): a frame that arrived after poll returned
        // for the timer must still be queued before the due releases go out.
        {
            // Drain (bounded, so a flood cannot hold up due releases) before
            // releasing: frames read in one batch then leave in release-time
            // order even when the thread was descheduled for a while.
            for _ in 0..64 {
                match io.rx.try_recv() {
                    Ok(Some(RxEvent::Frame(r))) => {
                        if let Some(l) = &io.log {
                            l.frame(r.t_rx_ns, io.rx_ix, &r.frame);
                        }
                        let mono = offset.to_mono(RealTime(r.t_rx_ns.max(0) as u64)).0;
                        let bad_before = c.malformed.load(Relaxed);
                        let fate = sh.ingress(r.frame, r.t_rx_ns, mono);
                        if c.malformed.load(Relaxed) != bad_before
                            && let Some(n) = warn_bad.ready(Instant::now())
                        {
                            let why = match classify(&r.frame, &io.ids) {
                                FrameClass::Malformed(e) => e.to_string(),
                                _ => "?".into(),
                            };
                            tracing::warn!(
                                "{}: frame {} in the loop's ID block does not decode ({why}); forwarded as \
                                    is, counted `malformed` ({n} similar suppressed)",
                                io.label,
                                r.frame.candump_body()
                            );
                        }
                        match fate {
                            Ingress::Queued { .. } => {}
                            Ingress::Dropped { report, .. } | Ingress::Overflow { report, .. } => {
                                if let Some(rep) = report {
                                    send_report(io, sh, rep);
                                }
                            }
                            Ingress::ModelError {
                                lane,
                                error,
                                report,
                            } => {
                                if let Some(n) = warn_model.ready(Instant::now()) {
                                    tracing::warn!(
                                        "{}: delay model of {} failed, frame dropped: {error} ({n} \
                                            suppressed)",
                                        io.label,
                                        sh.lane_label(lane)
                                    );
                                }
                                if let Some(rep) = report {
                                    send_report(io, sh, rep);
                                }
                            }
                        }
                    }
                    Ok(Some(RxEvent::Error(e))) => {
                        c.error_frames.fetch_add(1, Relaxed);
                        if let Some(n) = warn_err.ready(Instant::now()) {
                            tracing::warn!(
                                "{}: CAN error frame (class 0x{:X}) on the ingress interface; counted, not \
                                    forwarded ({n} similar suppressed)",
                                io.label,
                                e.class
                            );
                        }
                        if let Some(l) = &io.log {
                            l.put(LogRec {
                                t_ns: e.t_rx_ns,
                                iface: io.rx_ix,
                                ev: LogEv::Error {
                                    class: e.class,
                                    data: e.data,
                                },
                            });
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        c.rx_errors.fetch_add(1, Relaxed);
                        let down = io.note_down(io.rx_ix, &e);
                        if !down && let Some(n) = warn_rx.ready(Instant::now()) {
                            tracing::warn!("{}: receive failed: {e} ({n} suppressed)", io.label);
                        }
                        // e.g. interface down: do not spin.
                        std::thread::sleep(Duration::from_millis(20));
                        break;
                    }
                }
            }
        }
        release_due(io, sh, &mut warn_tx);
        timer.arm(sh.next_release())?;
        // After one full pass (receive, release and timer paths touched).
        if let Some(r) = ready.take() {
            let _ = r.send(());
        }
    }
    let left = sh.discard_pending();
    if left > 0 {
        tracing::info!("{}: {left} queued frame(s) discarded at stop", io.label);
    }
    Ok(())
}

fn dir_summary(sh: &Shaper, label: &'static str, from: &str, to: &str) -> DirSummary {
    DirSummary {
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

fn status_frame(
    ids: &IdMap,
    seq: u8,
    state: NodeState,
    cur: [DirSnapshot; 2],
    prev: [DirSnapshot; 2],
    link_faults: u16,
) -> Option<WireFrame> {
    let d = |f: fn(&DirSnapshot) -> u64| {
        (0..2)
            .map(|i| f(&cur[i]).saturating_sub(f(&prev[i])))
            .sum::<u64>()
    };
    // INTERFACE_DOWN from the interfaces' LinkWatch: while one is down and
    // for 1 s / 3 heartbeats after it is back.
    let mut faults = link_faults & fault::INTERFACE_DOWN;
    if d(|s| s.malformed) > 0 {
        faults |= fault::BAD_FRAMES;
    }
    if d(|s| s.dropped_overflow + s.tx_errors) > 0 {
        faults |= fault::TX_OVERFLOW;
    }
    if d(|s| s.error_frames) > 0 {
        faults |= fault::BUS_ERROR;
    }
    if d(|s| s.late) > 0 {
        faults |= fault::DEADLINE_MISS;
    }
    let st = Status {
        node: NodeKind::Gateway,
        seq,
        state,
        faults,
        rejected: (cur[0].malformed + cur[1].malformed) as u16,
        lost: (cur[0].dropped() + cur[1].dropped()) as u16,
    };
    st.encode(ids).ok()
}

/// Run the gateway until `stop` is set (or `settings.duration` has passed).
/// Errors: missing interface / no SocketCAN (`DaemonError::NoCan`), bad models
/// (`DaemonError::Config`), files that cannot be written.
pub fn run(s: &GatewaySettings, stop: &StopFlag) -> anyhow::Result<GatewaySummary> {
    let started = Instant::now();
    let counters = [
        Arc::new(DirCounters::default()),
        Arc::new(DirCounters::default()),
    ];
    let mut sh_ab = Shaper::new(&s.shaper_config(Direction::AtoB), Arc::clone(&counters[0]))
        .map_err(DaemonError::config)?;
    let mut sh_ba = Shaper::new(&s.shaper_config(Direction::BtoA), Arc::clone(&counters[1]))
        .map_err(DaemonError::config)?;
    // Before the sockets exist: mlockall can take long (it faults in every
    // mapping), and frames arriving meanwhile would wait in the socket buffers.
    s.rt.apply()?;
    let bus_a = open_bus(&s.a, &BusRole::Gateway)?;
    let bus_b = open_bus(&s.b, &BusRole::Gateway)?;
    let log_dropped = Arc::new(AtomicU64::new(0));
    let (log_tx, log_thread) = match &s.log {
        Some(p) => {
            let f = super::common::create_output(p, "gateway log")?;
            // 20 ms of a saturated 1 Mbit/s bus is ~200 frames; 16k leaves ample room.
            let (tx, rx) = sync_channel::<LogRec>(1 << 14);
            let names = [s.a.clone(), s.b.clone()];
            let h = std::thread::Builder::new()
                .name("gw-log".into())
                .spawn(move || logger(rx, f, names))?;
            (
                Some(LogTx {
                    tx,
                    dropped: Arc::clone(&log_dropped),
                }),
                Some(h),
            )
        }
        None => (None, None),
    };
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
    let report_both = s.report_on == ReportOn::Both;
    let down = [AtomicU64::new(0), AtomicU64::new(0)];
    let meanwhile =
        "frames due on it meanwhile are dropped (counted `tx_err`), the rest keeps forwarding";
    let mut watch = [
        LinkWatch::with_meanwhile("gateway", meanwhile),
        LinkWatch::with_meanwhile("gateway", meanwhile),
    ];
    let io_ab = DirIo {
        rx: &bus_a,
        tx: &bus_b,
        rx_ix: 0,
        tx_ix: 1,
        report_both,
        ids: s.ids,
        log: log_tx.clone(),
        stop,
        label: "a->b",
        down: &down,
    };
    let io_ba = DirIo {
        rx: &bus_b,
        tx: &bus_a,
        rx_ix: 1,
        tx_ix: 0,
        report_both,
        ids: s.ids,
        log: log_tx.clone(),
        stop,
        label: "b->a",
        down: &down,
    };
    let mut status_sent = 0u64;
    let (warm_ab, warm_ba) = (
        s.shaper_config(Direction::AtoB),
        s.shaper_config(Direction::BtoA),
    );
    let (ready_ab, ready_rx) = std::sync::mpsc::channel();
    let ready_ba = ready_ab.clone();
    let result: anyhow::Result<()> = std::thread::scope(|scope| {
        let t_ab = std::thread::Builder::new()
            .name("gw-a2b".into())
            .spawn_scoped(scope, || {
                forward_loop(&io_ab, &mut sh_ab, &warm_ab, ready_ab)
            })?;
        let t_ba = std::thread::Builder::new()
            .name("gw-b2a".into())
            .spawn_scoped(scope, || {
                forward_loop(&io_ba, &mut sh_ba, &warm_ba, ready_ba)
            })?;
        // Both threads are in their loops (or gone: then recv fails at once).
        let _ = ready_rx.recv_timeout(Duration::from_secs(30));
        let _ = ready_rx.recv_timeout(Duration::from_secs(30));
        tracing::info!("forwarding started");
        let mut summary = RateLimit::new(s.summary_every);
        summary.ready(Instant::now());
        let mut prev = [DirSnapshot::default(); 2];
        let mut seq = 0u8;
        let mut next_status = Instant::now();
        let deadline = s.duration.map(|d| started + d);
        let send_status =
            |state: NodeState, seq: u8, cur, prev, sent: &mut u64, watch: &mut [LinkWatch; 2]| {
                let now = Instant::now();
                let link_faults = watch[0].status_faults(now) | watch[1].status_faults(now);
                if let Some(f) = status_frame(&s.ids, seq, state, cur, prev, link_faults) {
                    for (bus, ix) in [(&bus_a, 0u8), (&bus_b, 1u8)] {
                        let r = bus.send(&f);
                        watch[usize::from(ix)].on_send(&r);
                        if let Ok(info) = r {
                            *sent += 1;
                            if let Some(l) = &log_tx {
                                l.frame(info.t_tx_ns, ix, &f);
                            }
                        }
                    }
                }
            };
        // Interface state, every pass: the flags (sysfs) and the ENETDOWN
        // errors the forwarding threads saw (a bounce shorter than a pass).
        let mut down_seen = [0u64; 2];
        let mut check_links = |watch: &mut [LinkWatch; 2]| {
            let now = Instant::now();
            for (i, name) in [&s.a, &s.b].into_iter().enumerate() {
                let n = down[i].load(Relaxed);
                if n != down_seen[i] {
                    down_seen[i] = n;
                    watch[i].went_down(name, now);
                }
                match crate::can::socket::is_up(name) {
                    Some(true) => {
                        watch[i].came_up(now);
                    }
                    // Down, or gone (deleted): nothing can pass until it is back.
                    Some(false) | None => {
                        watch[i].went_down(name, now);
                    }
                }
            }
        };
        while !stop.is_stopped() {
            std::thread::sleep(Duration::from_millis(20));
            let now = Instant::now();
            if deadline.is_some_and(|d| now >= d) || t_ab.is_finished() || t_ba.is_finished() {
                stop.stop();
                break;
            }
            check_links(&mut watch);
            let cur = [counters[0].snapshot(), counters[1].snapshot()];
            if !s.status_period.is_zero() && now >= next_status {
                send_status(
                    NodeState::Running,
                    seq,
                    cur,
                    prev,
                    &mut status_sent,
                    &mut watch,
                );
                seq = seq.wrapping_add(1);
                prev = cur;
                next_status += s.status_period;
                if next_status < now {
                    next_status = now + s.status_period;
                }
            }
            if summary.ready(now).is_some() {
                tracing::info!("a->b {} | b->a {}", cur[0].short(), cur[1].short());
            }
        }
        let r_ab = t_ab.join();
        let r_ba = t_ba.join();
        if !s.status_period.is_zero() {
            let cur = [counters[0].snapshot(), counters[1].snapshot()];
            send_status(
                NodeState::Stopping,
                seq,
                cur,
                prev,
                &mut status_sent,
                &mut watch,
            );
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
    drop(io_ab);
    drop(io_ba);
    drop(log_tx);
    let log_lines = match log_thread {
        Some(h) => match h.join() {
            Ok(Ok(n)) => n,
            Ok(Err(e)) => return Err(anyhow::anyhow!("writing the log failed: {e}")),
            Err(_) => anyhow::bail!("log thread panicked"),
        },
        None => 0,
    };
    result?;
    let summary = GatewaySummary {
        seed: s.seed,
        runtime_s: started.elapsed().as_secs_f64(),
        ab: dir_summary(&sh_ab, "a->b", &s.a, &s.b),
        ba: dir_summary(&sh_ba, "b->a", &s.b, &s.a),
        status_sent,
        log_lines,
        log_dropped: log_dropped.load(Relaxed),
        outages: [watch[0].outages, watch[1].outages],
    };
    if let Some(p) = &s.stats_json {
        let text = serde_json::to_string_pretty(&summary)?;
        std::fs::write(p, text + "\n")
            .with_context(|| format!("cannot write stats JSON {}", p.display()))?;
    }
    Ok(summary)
}
