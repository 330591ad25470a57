//! One direction of the gateway (a→b or b→a), the I/O shell around its
//! [`Shaper`]: receive on the ingress socket, hand frames to the shaper, send
//! what it releases when it is due, send the delay reports it asks for.
//! Each direction runs in its own thread and waits in one call for a frame
//! or its release alarm ([`Bus::wait_or_alarm`]). Frames are read and
//! written in batches ([`Bus::recv_batch`], [`Bus::try_send_batch`]:
//! `recvmmsg` / `sendmmsg` on a socket); a frame with no delay is sent in
//! the wake-up that read it.

use super::log::{LogEv, LogRec, LogTx};
use super::shaper::{FrameClass, Ingress, Pending, Shaper, ShaperConfig, classify};
use super::stats::DirCounters;
use crate::can::socket::BATCH;
use crate::can::{DelayReport, ErrorReport, IdMap, Received, RxEvent, SocketError, WireFrame};
use crate::daemon::bus::{Alarm, Bus};
use crate::daemon::common::{RateLimit, StopFlag};
use crate::net::Released;
use crate::rt::release::Mechanism;
use crate::rt::{ClockOffset, MonoTime, RealTime, set_timer_slack_1ns};
use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::{Duration, Instant};

/// Batch rounds per wake-up ([`BATCH`] frames each) before the alarm is
/// re-armed and the wait polled again.
const ROUNDS: usize = 4;

/// The sockets and shared state one direction works with.
pub(super) struct DirIo<'a, B: Bus> {
    pub rx: &'a B,
    pub tx: &'a B,
    /// Index (0 = a, 1 = b) of rx / tx, for the log.
    pub rx_ix: u8,
    pub tx_ix: u8,
    pub report_both: bool,
    pub ids: IdMap,
    pub log: Option<LogTx>,
    pub stop: &'a StopFlag,
    pub label: &'static str,
    /// ENETDOWN errors seen per interface (0 = a, 1 = b), for the main
    /// thread's [`LinkWatch`](crate::daemon::link::LinkWatch).
    pub down: &'a [AtomicU64; 2],
    /// How frames leave at their due instant: our timer, or the egress
    /// interface's fq qdisc (handed over at once with SO_TXTIME).
    pub release: Mechanism,
}

impl<B: Bus> DirIo<'_, B> {
    /// Counts an interface-down error for the main thread; whether it was one.
    fn note_down(&self, ix: u8, e: &SocketError) -> bool {
        let down = e.is_interface_down();
        if down {
            self.down[usize::from(ix & 1)].fetch_add(1, Relaxed);
        }
        down
    }

    fn log_frame(&self, t_ns: i64, ix: u8, f: &WireFrame) {
        if let Some(l) = &self.log {
            l.frame(t_ns, ix, f);
        }
    }
}

/// One direction's forwarding loop: the shaper, its sockets, the clock
/// offset for RX stamps and the rate limits of its warnings.
pub(super) struct Forwarder<'a, 's, B: Bus> {
    io: DirIo<'a, B>,
    sh: &'s mut Shaper,
    counters: Arc<DirCounters>,
    offset: ClockOffset,
    /// Monotonic ns the offset was measured at.
    offset_at: u64,
    /// Reused buffers of one round (nothing is allocated per frame).
    rx_buf: Vec<RxEvent>,
    due: Vec<Released<Pending>>,
    frames: Vec<WireFrame>,
    warn_tx: RateLimit,
    warn_rx: RateLimit,
    warn_model: RateLimit,
    warn_bad: RateLimit,
    warn_err: RateLimit,
}

impl<'a, 's, B: Bus> Forwarder<'a, 's, B> {
    pub fn new(io: DirIo<'a, B>, sh: &'s mut Shaper) -> Self {
        let counters = Arc::clone(sh.counters());
        Forwarder {
            io,
            sh,
            counters,
            offset: ClockOffset::measure(),
            offset_at: MonoTime::now().0,
            rx_buf: Vec::with_capacity(BATCH),
            due: Vec::with_capacity(BATCH),
            frames: Vec::with_capacity(BATCH),
            warn_tx: RateLimit::new(Duration::from_secs(5)),
            warn_rx: RateLimit::new(Duration::from_secs(5)),
            warn_model: RateLimit::new(Duration::from_secs(5)),
            warn_bad: RateLimit::new(Duration::from_secs(1)),
            warn_err: RateLimit::new(Duration::from_secs(1)),
        }
    }

    /// Forward until the stop flag is set; `ready` gets one message after the
    /// first full pass. Frames still queued at stop are discarded (logged).
    pub fn run(
        &mut self,
        warm: &ShaperConfig,
        ready: std::sync::mpsc::Sender<()>,
    ) -> io::Result<()> {
        set_timer_slack_1ns();
        warm_up(warm, &self.io.ids);
        let mut alarm = self.io.rx.alarm()?;
        self.offset = ClockOffset::measure();
        self.offset_at = MonoTime::now().0;
        let mut ready = Some(ready);
        while !self.io.stop.is_stopped() {
            // The 100 ms cap only bounds how long a stop request waits.
            if let Some(t) = self
                .io
                .rx
                .wait_or_alarm(&mut alarm, Duration::from_millis(100))?
            {
                self.sh.record_wakeup(MonoTime::now().0.saturating_sub(t));
            }
            // Rounds of one batch read, then every due release: a frame with
            // no delay leaves in the wake-up that read it, never through the
            // alarm. Bounded, so a flood cannot hold up the alarm's releases.
            // Always read (non-blocking): a frame that arrived after the wait
            // ended for the alarm must still be queued before the due releases go out.
            for _ in 0..ROUNDS {
                let read = self.drain_ingress();
                let now = self.release_due();
                if now.saturating_sub(self.offset_at) >= 1_000_000_000 {
                    self.offset = ClockOffset::measure();
                    self.offset_at = now;
                }
                if read < BATCH {
                    break;
                }
            }
            alarm.arm(self.sh.next_release())?;
            // After one full pass (receive, release and timer paths touched).
            if let Some(r) = ready.take() {
                let _ = r.send(());
            }
        }
        let left = self.sh.discard_pending();
        if left > 0 {
            tracing::info!(
                "{}: {left} queued frame(s) discarded at stop",
                self.io.label
            );
        }
        Ok(())
    }

    /// Read one batch of what is queued ([`Bus::recv_batch`]: one
    /// `recvmmsg` on a socket) and hand it to the shaper; returns how many
    /// events were read. Frames read together then leave in release-time
    /// order even when the thread was descheduled for a while.
    fn drain_ingress(&mut self) -> usize {
        let mut evs = std::mem::take(&mut self.rx_buf);
        evs.clear();
        let r = self.io.rx.recv_batch(&mut evs, BATCH);
        let n = evs.len();
        for ev in evs.drain(..) {
            match ev {
                RxEvent::Frame(f) => self.on_frame(f),
                RxEvent::Error(e) => self.on_error_frame(e),
            }
        }
        self.rx_buf = evs;
        if let Err(e) = r {
            self.counters.rx_errors.fetch_add(1, Relaxed);
            let down = self.io.note_down(self.io.rx_ix, &e);
            if !down && let Some(n) = self.warn_rx.ready(Instant::now()) {
                tracing::warn!("{}: receive failed: {e} ({n} suppressed)", self.io.label);
            }
            // e.g. interface down: do not spin.
            std::thread::sleep(Duration::from_millis(20));
            return 0;
        }
        n
    }

    fn on_frame(&mut self, r: Received) {
        let io = &self.io;
        io.log_frame(r.t_rx_ns, io.rx_ix, &r.frame);
        let mono = self.offset.to_mono(RealTime(r.t_rx_ns.max(0) as u64)).0;
        let bad_before = self.counters.malformed.load(Relaxed);
        let fate = self.sh.ingress(r.frame, r.t_rx_ns, mono);
        if self.counters.malformed.load(Relaxed) != bad_before
            && let Some(n) = self.warn_bad.ready(Instant::now())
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
        let report = match fate {
            Ingress::Queued { .. } => None,
            Ingress::Dropped { report, .. } | Ingress::Overflow { report, .. } => report,
            Ingress::ModelError {
                lane,
                error,
                report,
            } => {
                if let Some(n) = self.warn_model.ready(Instant::now()) {
                    tracing::warn!(
                        "{}: delay model of {} failed, frame dropped: {error} ({n} \
                            suppressed)",
                        io.label,
                        self.sh.lane_label(lane)
                    );
                }
                report
            }
        };
        if let Some(rep) = report {
            self.send_report(rep);
        }
    }

    fn on_error_frame(&mut self, e: ErrorReport) {
        self.counters.error_frames.fetch_add(1, Relaxed);
        if let Some(n) = self.warn_err.ready(Instant::now()) {
            tracing::warn!(
                "{}: CAN error frame (class 0x{:X}) on the ingress interface; counted, not \
                    forwarded ({n} similar suppressed)",
                self.io.label,
                e.class
            );
        }
        if let Some(l) = &self.io.log {
            l.put(LogRec {
                t_ns: e.t_rx_ns,
                iface: self.io.rx_ix,
                ev: LogEv::Error {
                    class: e.class,
                    data: e.data,
                },
            });
        }
    }

    /// Timer: send every frame whose release time has come, in batches
    /// ([`send_due`](Self::send_due)). Txtime: hand every queued frame to the
    /// kernel at once with its release time; the frame counts as sent at that
    /// time (or at the hand-over, if later), as fq never sends early. Its
    /// delay report carries the same txtime, so it follows the frame onto the
    /// bus. Returns the monotonic instant the due frames were taken at.
    fn release_due(&mut self) -> u64 {
        let now = MonoTime::now().0;
        if self.io.release != Mechanism::Txtime {
            loop {
                let mut due = std::mem::take(&mut self.due);
                due.clear();
                while due.len() < BATCH {
                    match self.sh.pop_due(now) {
                        Some(r) => due.push(r),
                        None => break,
                    }
                }
                let full = due.len() == BATCH;
                self.send_due(&due);
                self.due = due;
                if !full {
                    return now;
                }
            }
        }
        while let Some(r) = self.sh.pop_due(u64::MAX) {
            match self.io.tx.send_at(&r.item.frame, r.release) {
                Ok(info) => {
                    let due = self.offset.to_real(MonoTime(r.release)).0 as i64;
                    self.on_sent(&r, due.max(info.t_tx_ns), Some(r.release));
                }
                Err(e) => self.on_send_failed(&r, &e),
            }
        }
        now
    }

    /// Send frames due now in order, a batch per call
    /// ([`Bus::try_send_batch`]: one `sendmmsg` on a socket). Where a batch
    /// stops (transmit queue full, an error), that frame goes the one-frame
    /// way ([`Bus::send`]: bounded ENOBUFS retry), and is sent or counted
    /// `tx_err` with its warning; then the rest is batched again. No frame is
    /// skipped and the order holds.
    fn send_due(&mut self, due: &[Released<Pending>]) {
        let mut frames = std::mem::take(&mut self.frames);
        frames.clear();
        frames.extend(due.iter().map(|r| r.item.frame));
        let mut i = 0;
        while i < due.len() {
            if let Ok(b) = self.io.tx.try_send_batch(&frames[i..]) {
                for r in &due[i..i + b.sent] {
                    self.on_sent(r, b.t_tx_ns, None);
                }
                i += b.sent;
            }
            if let Some(r) = due.get(i) {
                match self.io.tx.send(&r.item.frame) {
                    Ok(info) => self.on_sent(r, info.t_tx_ns, None),
                    Err(e) => self.on_send_failed(r, &e),
                }
                i += 1;
            }
        }
        self.frames = frames;
    }

    /// Book a frame written at `t_tx_ns` (realtime) and send its delay report
    /// (with the frame's txtime, if it had one).
    fn on_sent(&mut self, r: &Released<Pending>, t_tx_ns: i64, txtime: Option<u64>) {
        let s = self.sh.sent(r, t_tx_ns);
        self.io.log_frame(t_tx_ns, self.io.tx_ix, &r.item.frame);
        if let Some(rep) = s.report {
            self.send_report_at(rep, txtime);
        }
    }

    fn on_send_failed(&mut self, r: &Released<Pending>, e: &SocketError) {
        let io = &self.io;
        // An interface down is logged once by the main thread (LinkWatch).
        let down = io.note_down(io.tx_ix, e);
        if !down && let Some(n) = self.warn_tx.ready(Instant::now()) {
            tracing::warn!(
                "{}: frame {} not sent: {e} ({n} similar warnings suppressed)",
                io.label,
                r.item.frame.candump_body()
            );
        }
        if let Some(rep) = self.sh.send_failed(r) {
            self.send_report(rep);
        }
    }

    /// A delay report on the egress interface (and the ingress one with
    /// `report_on = both`).
    fn send_report(&self, rep: DelayReport) {
        self.send_report_at(rep, None);
    }

    /// [`send_report`](Self::send_report), on the egress interface with this
    /// txtime (the reported frame's) when given.
    fn send_report_at(&self, rep: DelayReport, txtime: Option<u64>) {
        let io = &self.io;
        let c = &self.counters;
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
            let r = match txtime {
                Some(t) if *ix == io.tx_ix => bus.send_at(&frame, t),
                _ => bus.send(&frame),
            };
            match r {
                Ok(info) => {
                    c.reports.fetch_add(1, Relaxed);
                    io.log_frame(info.t_tx_ns, *ix, &frame);
                }
                Err(e) => {
                    c.report_errors.fetch_add(1, Relaxed);
                    io.note_down(*ix, &e);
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
