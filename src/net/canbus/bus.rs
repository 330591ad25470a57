//! The event-driven bus: nodes with TX queues, arbitration, transmission, error frames,
//! fault confinement, background sources. Pure: the caller supplies every time (u64 ns on
//! its clock: virtual time in the simulator, CLOCK_MONOTONIC or REALTIME in a daemon).
//!
//! The caller's loop:
//!
//! ```text
//! bus.submit(t, node, frame, tag)?        // frames written by a node at t
//! while let Some(t) = bus.next_event_time() { … sleep or jump to t …; bus.advance_to(t); }
//! for ev in bus.events() { … }            // Start / Delivered / Error / Dropped / State
//! ```
//!
//! `submit(t, …)` first runs the bus up to, but not including, `t`; `advance_to(t)` runs
//! everything due at or before `t`.
//!
//! Arbitration: when the bus is idle and a frame is pending, SOF starts at once (at the
//! end of the intermission, or at the submission on an idle bus). Every frame queued before
//! the end of the SOF bit, t < SOF + τ_bit, takes part (a controller that sees SOF while it
//! has a frame pending joins the arbitration with the first ID bit; this is the +τ_bit of
//! Davis et al.'s analysis): the winner is picked at SOF and replaced if a frame queued
//! within the bit beats it. Its `Start` event (whose time is the SOF instant) is emitted once
//! that bit is over, with the next event the bus processes after it, so it can follow events
//! of that one bit.

use std::cell::Cell;
use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::fault::{Counters, ErrorState, RECOVERY_SEQUENCE_BITS, RECOVERY_SEQUENCES, Recovery};
use super::frame::{Frame, Id};
use super::inject::{ERROR_DELIMITER_BITS, ErrorSpec, Injector, SUSPEND_BITS};
use super::queue::{MAX_DEPTH, QueueOrder, TxQueue};
use super::timing::{
    BitTiming, EOF_BITS, Field, FrameBits, INTERMISSION_BITS, LengthMode, field_of_bit, frame_bits,
};
use super::traffic::{SourceSpec, TimedFrame, Traffic};
use crate::net::{NetError, substream_seed};

/// Largest nominal (arbitration) bit rate, bit/s (ISO 11898-2).
pub const MAX_BITRATE: u32 = 1_000_000;
/// Smallest bit rate accepted, bit/s.
pub const MIN_BITRATE: u32 = 1_000;
/// Largest CAN FD data bit rate accepted, bit/s.
pub const MAX_DATA_BITRATE: u32 = 16_000_000;
/// Most nodes on one bus.
pub const MAX_NODES: usize = 1024;

fn default_depth() -> usize {
    32
}

/// The bus: bit rates, frame length mode, errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusSpec {
    /// Nominal (classic, or CAN FD arbitration phase) bit rate, bit/s.
    pub bitrate: u32,
    /// CAN FD data-phase bit rate, bit/s; `None`: a classic bus (FD frames are refused).
    #[serde(default)]
    pub data_bitrate: Option<u32>,
    #[serde(default)]
    pub length: LengthMode,
    #[serde(default)]
    pub errors: ErrorSpec,
}

impl BusSpec {
    /// A classic CAN bus without errors.
    pub fn classic(bitrate: u32) -> BusSpec {
        BusSpec {
            bitrate,
            data_bitrate: None,
            length: LengthMode::Exact,
            errors: ErrorSpec::default(),
        }
    }

    /// A CAN FD bus without errors.
    pub fn fd(bitrate: u32, data_bitrate: u32) -> BusSpec {
        BusSpec {
            data_bitrate: Some(data_bitrate),
            ..BusSpec::classic(bitrate)
        }
    }

    /// Check every value; `key` is the config path of the bus, e.g. `"bus"`.
    pub fn validate(&self, key: &str) -> Result<(), NetError> {
        if !(MIN_BITRATE..=MAX_BITRATE).contains(&self.bitrate) {
            return Err(NetError::invalid(
                &format!("{key}.bitrate"),
                self.bitrate,
                format!("{MIN_BITRATE} ≤ bitrate ≤ {MAX_BITRATE} bit/s"),
            ));
        }
        if let Some(d) = self.data_bitrate
            && !(self.bitrate..=MAX_DATA_BITRATE).contains(&d)
        {
            return Err(NetError::invalid(
                &format!("{key}.data_bitrate"),
                d,
                format!("bitrate ≤ data_bitrate ≤ {MAX_DATA_BITRATE} bit/s"),
            ));
        }
        self.errors.validate(&format!("{key}.errors"))
    }
}

/// What happens to a node's queue when it goes bus-off.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BusOffQueue {
    /// Every queued frame is dropped ([`DropReason::BusOff`]), as Linux drops the frames in
    /// flight; frames submitted while bus-off are refused.
    #[default]
    Drop,
    /// The queue is kept and sent after recovery (submissions are still refused).
    Keep,
}

/// One node (one CAN controller).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    #[serde(default)]
    pub queue: QueueOrder,
    /// Frames the TX queue holds (1..=65536).
    #[serde(default = "default_depth")]
    pub depth: usize,
    #[serde(default)]
    pub recovery: Recovery,
    #[serde(default)]
    pub on_bus_off: BusOffQueue,
    /// No automatic retransmission: a frame that meets an error is dropped (Linux
    /// `one-shot on`).
    #[serde(default)]
    pub one_shot: bool,
}

impl Default for NodeSpec {
    fn default() -> Self {
        NodeSpec {
            queue: QueueOrder::Priority,
            depth: default_depth(),
            recovery: Recovery::Auto,
            on_bus_off: BusOffQueue::Drop,
            one_shot: false,
        }
    }
}

impl NodeSpec {
    pub fn fifo(depth: usize) -> NodeSpec {
        NodeSpec {
            queue: QueueOrder::Fifo,
            depth,
            ..NodeSpec::default()
        }
    }

    pub fn validate(&self, key: &str) -> Result<(), NetError> {
        if !(1..=MAX_DEPTH).contains(&self.depth) {
            return Err(NetError::invalid(
                &format!("{key}.depth"),
                self.depth,
                format!("1 ≤ depth ≤ {MAX_DEPTH}"),
            ));
        }
        Ok(())
    }
}

/// A node of a bus, in the order nodes were added.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct NodeId(pub u16);

/// Why a submission was refused (nothing was queued).
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SubmitError {
    #[error("submit at {t} ns is before the bus time {now} ns")]
    TimeWentBack { t: u64, now: u64 },
    #[error("no node {0} on this bus")]
    UnknownNode(u16),
    #[error("CAN FD frame on a classic bus (no data_bitrate)")]
    FdOnClassicBus,
    #[error("node {0} is bus-off")]
    BusOff(u16),
    #[error("TX queue of node {node} full ({depth} frames)")]
    QueueFull { node: u16, depth: usize },
}

/// Why a queued frame left the queue unsent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DropReason {
    /// A background frame found its node's queue full.
    QueueFull,
    /// Its node went bus-off (or was bus-off when a background frame was released).
    BusOff,
    /// It met an error on a one-shot node.
    OneShot,
}

/// How the transmitter detected an error.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCause {
    /// A corrupted bit (injected by the bit-error rate or a burst): the transmitter reads
    /// back another level than it sent; the receivers detect the error by its error flag
    /// (a stuff or form error).
    Bit,
    /// No other node on the bus acknowledged the frame.
    Ack,
}

/// What happened.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EventKind {
    /// `node` won arbitration; its frame's SOF is at the event time. Only with
    /// [`Bus::report_starts`].
    Start {
        node: NodeId,
        tag: u64,
        id: Id,
        /// 1 for the first transmission, 2.. for retransmissions after errors.
        attempt: u32,
    },
    /// The frame's EOF ended at the event time: every other node on the bus has received
    /// it and the transmitter counts it sent. The bus is idle again 3 bits later.
    Delivered {
        node: NodeId,
        tag: u64,
        frame: Frame,
        /// When it was submitted, ns.
        queued: u64,
        /// SOF of the successful transmission, ns.
        start: u64,
    },
    /// The transmission by `node` failed at `bit` (0 = SOF, stuff bits counted); its error
    /// flag starts at the event time. The frame stays queued for retransmission (unless
    /// the node is one-shot or went bus-off).
    Error {
        node: NodeId,
        tag: u64,
        id: Id,
        bit: u32,
        field: Field,
        cause: ErrorCause,
    },
    /// A queued frame was discarded.
    Dropped {
        node: NodeId,
        tag: u64,
        id: Id,
        reason: DropReason,
    },
    /// `node`'s fault-confinement state changed.
    State {
        node: NodeId,
        state: ErrorState,
        tec: u16,
        rec: u16,
    },
}

/// An event at time `t` (ns).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Event {
    pub t: u64,
    pub kind: EventKind,
}

/// Counters of the whole bus.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct BusStats {
    /// Frames delivered.
    pub frames: u64,
    /// Transmissions ended by an error frame.
    pub error_frames: u64,
    /// Time the bus was not idle, ns: delivered frames with their intermission, failed
    /// transmissions with their error frame.
    pub busy_ns: u64,
    /// The part of `busy_ns` spent on failed transmissions and error frames.
    pub error_ns: u64,
    /// Arbitrations won by one of two frames with the same arbitration key (a real bus
    /// would see a bit error unless both are bit-identical); the lower node index wins.
    pub collisions: u64,
}

/// Counters of one node.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct NodeStats {
    /// Frames queued (submitted or released by a source of the node).
    pub queued: u64,
    pub sent: u64,
    pub tx_errors: u64,
    pub rx_errors: u64,
    /// Submissions refused, and background frames dropped, because the queue was full.
    pub queue_full: u64,
    /// Frames dropped, or refused, because the node was bus-off.
    pub bus_off_drops: u64,
    pub one_shot_drops: u64,
    pub bus_offs: u64,
}

#[derive(Debug)]
struct Node {
    spec: NodeSpec,
    queue: TxQueue,
    counters: Counters,
    /// Last reported state.
    state: ErrorState,
    /// Auto recovery: 11-bit recessive sequences still to see.
    recover_need: u64,
    /// RestartMs recovery: restart time (u64::MAX: none).
    restart_at: u64,
    stats: NodeStats,
}

#[derive(Clone, Copy, Debug)]
struct Tx {
    node: u16,
    slot: u32,
    start: u64,
    bits: FrameBits,
    /// End of EOF (delivery).
    eof: u64,
    /// End of the intermission.
    idle_at: u64,
    /// (failing bit, time its error flag starts, cause).
    error: Option<(u32, u64, ErrorCause)>,
    /// Last instant a newly queued frame can still take part in this arbitration.
    window_end: u64,
    /// The `Start` event was emitted (the arbitration is over).
    confirmed: bool,
}

#[derive(Clone, Copy, Debug)]
enum Activity {
    Idle {
        since: u64,
    },
    Tx(Tx),
    /// Intermission after a frame, or an error frame.
    Busy {
        until: u64,
    },
}

/// A CAN bus with its nodes. See the module documentation for the driving loop.
#[derive(Debug)]
pub struct Bus {
    timing: BitTiming,
    fd: bool,
    length: LengthMode,
    flag_bits: u32,
    nodes: Vec<Node>,
    /// Per node: arbitration key of the frame it offers, u64::MAX if none (empty or bus-off).
    heads: Vec<u64>,
    /// Per node: earliest time it may start a frame (queue non-empty and suspend over),
    /// u64::MAX if it has nothing to send or is bus-off.
    ready: Vec<u64>,
    /// A frame to release background frames into (its contents do not matter).
    scratch: Frame,
    /// Per node: an error-passive transmitter may not start before this time.
    suspend: Vec<u64>,
    /// What [`Bus::next_event_time`] last returned, valid until the state changes
    /// ([`Bus::touch`]): the driving loop asks for it, then `advance_to` asks again.
    next_cache: Cell<Option<Option<u64>>>,
    activity: Activity,
    now: u64,
    events: VecDeque<Event>,
    injector: Injector,
    traffic: Traffic,
    seed: u64,
    /// Start of the current run of recessive bits (None while a frame or flag is sent).
    recessive_since: Option<u64>,
    /// 11 nominal bits in ps.
    sequence_ps: u64,
    /// Nodes bus-off with automatic recovery.
    auto_recovering: u32,
    /// Earliest `restart_at` of any node.
    restart_due: u64,
    /// Nodes not bus-off.
    on_bus: u32,
    /// Some node may have REC > 0.
    rec_dirty: bool,
    /// Emit `Start` events.
    report_starts: bool,
    stats: BusStats,
}

impl Bus {
    /// A bus without nodes. `seed` seeds every random stream of the bus (substreams
    /// `"bus.errors"` and `"bus.source.<i>"`).
    pub fn new(spec: &BusSpec, seed: u64) -> Result<Bus, NetError> {
        spec.validate("bus")?;
        let timing = BitTiming::new(spec.bitrate, spec.data_bitrate.unwrap_or(spec.bitrate));
        Ok(Bus {
            timing,
            fd: spec.data_bitrate.is_some(),
            length: spec.length,
            flag_bits: spec.errors.flag_bits,
            nodes: Vec::new(),
            heads: Vec::new(),
            ready: Vec::new(),
            suspend: Vec::new(),
            scratch: Frame::data(Id::Standard(0), &[]).expect("empty frame"),
            next_cache: Cell::new(None),
            activity: Activity::Idle { since: 0 },
            now: 0,
            events: VecDeque::with_capacity(1024),
            injector: Injector::new(
                &spec.errors,
                ChaCha8Rng::seed_from_u64(substream_seed(seed, "bus.errors")),
            ),
            traffic: Traffic::default(),
            seed,
            recessive_since: Some(0),
            sequence_ps: u64::from(RECOVERY_SEQUENCE_BITS) * timing.nominal_ps(),
            auto_recovering: 0,
            restart_due: u64::MAX,
            on_bus: 0,
            rec_dirty: false,
            report_starts: false,
            stats: BusStats::default(),
        })
    }

    /// Add a node (error active, counters 0); nodes are numbered from 0 in this order.
    pub fn add_node(&mut self, spec: &NodeSpec) -> Result<NodeId, NetError> {
        let key = format!("bus.nodes[{}]", self.nodes.len());
        spec.validate(&key)?;
        if self.nodes.len() >= MAX_NODES {
            return Err(NetError::invalid(
                "bus.nodes",
                self.nodes.len() + 1,
                format!("at most {MAX_NODES} nodes"),
            ));
        }
        self.nodes.push(Node {
            spec: spec.clone(),
            queue: TxQueue::new(spec.queue, spec.depth),
            counters: Counters::default(),
            state: ErrorState::Active,
            recover_need: 0,
            restart_at: u64::MAX,
            stats: NodeStats::default(),
        });
        self.heads.push(u64::MAX);
        self.ready.push(u64::MAX);
        self.suspend.push(0);
        self.touch();
        self.on_bus += 1;
        Ok(NodeId((self.nodes.len() - 1) as u16))
    }

    fn check_node(&self, node: NodeId, key: &str) -> Result<(), NetError> {
        if usize::from(node.0) >= self.nodes.len() {
            return Err(NetError::invalid(
                &format!("{key}.node"),
                node.0,
                format!("a node of the bus (0..{})", self.nodes.len()),
            ));
        }
        Ok(())
    }

    /// Add a background source sending from `node`; returns its index (in its tags).
    pub fn add_source(&mut self, node: NodeId, spec: &SourceSpec) -> Result<usize, NetError> {
        let i = self.traffic.len();
        let key = format!("bus.sources[{i}]");
        self.check_node(node, &key)?;
        let frame = spec.validate(&key)?;
        if frame.is_fd() && !self.fd {
            return Err(NetError::invalid(
                &format!("{key}.fd"),
                "true",
                "CAN FD sources need a bus with data_bitrate",
            ));
        }
        let rng = ChaCha8Rng::seed_from_u64(substream_seed(self.seed, &format!("bus.source.{i}")));
        self.traffic.add(node.0, spec, frame, rng);
        self.touch();
        Ok(i)
    }

    /// Replay `frames` from `node`, the first at `start_ns` (later ones keep their spacing;
    /// frames are sorted by time first). With `repeat_ns`, the log starts again every
    /// `repeat_ns`, which must exceed its span.
    pub fn add_replay(
        &mut self,
        node: NodeId,
        mut frames: Vec<TimedFrame>,
        start_ns: u64,
        repeat_ns: Option<u64>,
    ) -> Result<usize, NetError> {
        let i = self.traffic.len();
        let key = format!("bus.sources[{i}]");
        self.check_node(node, &key)?;
        frames.sort_by_key(|f| f.t_ns);
        if let Some(f) = frames.iter().find(|f| f.frame.is_fd())
            && !self.fd
        {
            return Err(NetError::invalid(
                &format!("{key}.frames"),
                format!("{:?}", f.frame),
                "CAN FD frames need a bus with data_bitrate",
            ));
        }
        if let (Some(r), Some(a), Some(b)) = (repeat_ns, frames.first(), frames.last())
            && r <= b.t_ns - a.t_ns
        {
            return Err(NetError::invalid(
                &format!("{key}.repeat_ns"),
                r,
                format!("> the log's span, {} ns", b.t_ns - a.t_ns),
            ));
        }
        self.traffic.add_replay(node.0, frames, start_ns, repeat_ns);
        self.touch();
        Ok(i)
    }

    // ---------- driving ----------

    /// Queue `frame` at node `node` at time `t` (≥ the bus time). `tag` is the caller's
    /// and comes back in the frame's events.
    pub fn submit(
        &mut self,
        t: u64,
        node: NodeId,
        frame: Frame,
        tag: u64,
    ) -> Result<(), SubmitError> {
        if t < self.now {
            return Err(SubmitError::TimeWentBack { t, now: self.now });
        }
        if usize::from(node.0) >= self.nodes.len() {
            return Err(SubmitError::UnknownNode(node.0));
        }
        if frame.is_fd() && !self.fd {
            return Err(SubmitError::FdOnClassicBus);
        }
        self.run(t, false);
        self.now = t;
        self.enqueue(node.0, &frame, tag, t)
    }

    /// Run the bus through every event due at or before `t` (no-op if `t` is before the bus
    /// time).
    pub fn advance_to(&mut self, t: u64) {
        if t < self.now {
            return;
        }
        self.run(t, true);
        self.now = t;
    }

    /// When the bus state next changes by itself (a frame starts, ends or fails, a source
    /// releases a frame, a node recovers), if ever.
    pub fn next_event_time(&self) -> Option<u64> {
        if let Some(t) = self.next_cache.get() {
            return t;
        }
        let t = self.compute_next_event_time();
        self.next_cache.set(Some(t));
        t
    }

    /// Forget the cached [`Bus::next_event_time`]: called by everything that changes the state.
    #[inline]
    fn touch(&self) {
        self.next_cache.set(None);
    }

    fn compute_next_event_time(&self) -> Option<u64> {
        let mut t = self
            .traffic
            .next_time()
            .unwrap_or(u64::MAX)
            .min(self.restart_due);
        if self.auto_recovering > 0
            && let Some(r) = self.recessive_since
        {
            for n in &self.nodes {
                if n.recover_need > 0 {
                    t = t.min(self.recovery_time(r, n.recover_need));
                }
            }
        }
        let a = match &self.activity {
            Activity::Tx(tx) => tx.error.map_or(tx.eof, |e| e.1),
            Activity::Busy { until } => *until,
            Activity::Idle { since } => self.ready_at(*since).unwrap_or(u64::MAX),
        };
        let t = t.min(a);
        (t != u64::MAX).then_some(t)
    }

    /// Restart a bus-off node now (Linux `ip link set … type can restart`): error active,
    /// counters 0. No-op for a node that is not bus-off.
    pub fn restart(&mut self, t: u64, node: NodeId) -> Result<(), SubmitError> {
        if t < self.now {
            return Err(SubmitError::TimeWentBack { t, now: self.now });
        }
        let n = usize::from(node.0);
        if n >= self.nodes.len() {
            return Err(SubmitError::UnknownNode(node.0));
        }
        self.run(t, false);
        self.now = t;
        if self.nodes[n].counters.is_bus_off() {
            self.recover(n, t);
        }
        Ok(())
    }

    /// Also emit a `Start` event per transmission attempt (off by default: `Delivered` carries
    /// the queuing and start times, `Error` the failed attempts).
    pub fn report_starts(&mut self, on: bool) {
        self.report_starts = on;
    }

    /// Take the events produced so far, oldest first. Drain them regularly: the buffer
    /// holds 1024 events before it grows (allocates).
    pub fn events(&mut self) -> std::collections::vec_deque::Drain<'_, Event> {
        self.events.drain(..)
    }

    /// The oldest pending event.
    pub fn pop_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    // ---------- inspection ----------

    /// The bus time, ns: everything before it has happened.
    pub fn now(&self) -> u64 {
        self.now
    }
    pub fn timing(&self) -> &BitTiming {
        &self.timing
    }
    pub fn stats(&self) -> BusStats {
        self.stats
    }
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }
    pub fn node_stats(&self, node: NodeId) -> Option<NodeStats> {
        self.nodes.get(usize::from(node.0)).map(|n| n.stats)
    }
    pub fn counters(&self, node: NodeId) -> Option<Counters> {
        self.nodes.get(usize::from(node.0)).map(|n| n.counters)
    }
    pub fn state(&self, node: NodeId) -> Option<ErrorState> {
        self.nodes
            .get(usize::from(node.0))
            .map(|n| n.counters.state())
    }
    /// Frames queued at `node` (including one being sent).
    pub fn queue_len(&self, node: NodeId) -> Option<usize> {
        self.nodes.get(usize::from(node.0)).map(|n| n.queue.len())
    }
    /// The length this bus gives `frame` from an error-active transmitter.
    pub fn frame_bits(&self, frame: &Frame) -> FrameBits {
        frame_bits(frame, self.length, false)
    }
    /// Whether the bus is between frames.
    pub fn is_idle(&self) -> bool {
        matches!(self.activity, Activity::Idle { .. })
    }

    // ---------- the engine ----------

    fn run(&mut self, limit: u64, inclusive: bool) {
        while let Some(e) = self.next_event_time() {
            if e > limit || (!inclusive && e == limit) {
                break;
            }
            self.step(e);
        }
        self.confirm_before(limit);
    }

    /// Run like [`Bus::advance_to`], but stop after the first processed instant that produced
    /// an event for which `stop` is true; returns that instant (the bus time then), or `None`
    /// if it reached `t`. A simulator that only reacts to its own frames lets background
    /// traffic run through in one call: `advance_until(t, |e| !is_background(e))`.
    pub fn advance_until(&mut self, t: u64, mut stop: impl FnMut(&Event) -> bool) -> Option<u64> {
        if t < self.now {
            return None;
        }
        while let Some(e) = self.next_event_time() {
            if e > t {
                break;
            }
            let mark = self.events.len();
            self.step(e);
            if self.events.range(mark..).any(&mut stop) {
                self.now = e;
                return Some(e);
            }
        }
        self.confirm_before(t);
        self.now = t;
        None
    }

    /// Emit the `Start` event of the current transmission if its arbitration window ended
    /// before `t`.
    #[inline]
    fn confirm_before(&mut self, t: u64) {
        if let Activity::Tx(tx) = &mut self.activity
            && !tx.confirmed
            && tx.window_end < t
        {
            tx.confirmed = true;
            if !self.report_starts {
                return;
            }
            let (n, slot, start) = (tx.node, tx.slot, tx.start);
            let e = self.nodes[usize::from(n)].queue.get(slot);
            self.events.push_back(Event {
                t: start,
                kind: EventKind::Start {
                    node: NodeId(n),
                    tag: e.tag,
                    id: e.id(),
                    attempt: e.attempts,
                },
            });
        }
    }

    /// Everything due at `e`, in a fixed order: background releases, restarts, the end of
    /// the current activity, recoveries, then a SOF if the bus is idle.
    fn step(&mut self, e: u64) {
        self.touch();
        self.confirm_before(e);
        while self.traffic.next_time() == Some(e) {
            let mut frame = self.scratch;
            if let Some((node, tag)) = self.traffic.pop_into(&mut frame) {
                let _ = self.enqueue(node, &frame, tag, e);
            }
        }
        if self.restart_due <= e {
            for n in 0..self.nodes.len() {
                if self.nodes[n].restart_at <= e {
                    self.recover(n, e);
                }
            }
        }
        match self.activity {
            Activity::Tx(tx) => match tx.error {
                Some((bit, te, cause)) if te <= e => self.on_error(tx, bit, te, cause),
                None if tx.eof <= e => self.on_delivered(tx),
                _ => {}
            },
            Activity::Busy { until } if until <= e => {
                self.activity = Activity::Idle { since: until };
            }
            _ => {}
        }
        if self.auto_recovering > 0
            && let Some(r) = self.recessive_since
        {
            for n in 0..self.nodes.len() {
                let need = self.nodes[n].recover_need;
                if need > 0 && self.recovery_time(r, need) <= e {
                    self.recover(n, e);
                }
            }
        }
        if let Activity::Idle { since } = self.activity
            && self.ready_at(since).is_some_and(|a| a <= e)
        {
            self.close_recessive(e);
            self.arbitrate(e);
        }
    }

    /// When an idle bus (idle since `since`) next starts a frame, with the queues as they are.
    #[inline]
    fn ready_at(&self, since: u64) -> Option<u64> {
        let r = self.ready.iter().copied().min().unwrap_or(u64::MAX);
        (r != u64::MAX).then(|| r.max(since))
    }

    /// Refresh what node `n` offers to arbitration and when.
    #[inline]
    fn refresh_head(&mut self, n: usize) {
        let node = &self.nodes[n];
        (self.heads[n], self.ready[n]) = match node.queue.head() {
            Some(slot) if !node.counters.is_bus_off() => (
                node.queue.get(slot).key,
                self.suspend[n].max(node.queue.nonempty_since()),
            ),
            _ => (u64::MAX, u64::MAX),
        };
    }

    fn recovery_time(&self, run_start: u64, need: u64) -> u64 {
        let ps = need.saturating_mul(self.sequence_ps);
        run_start.saturating_add(ps.div_ceil(1000))
    }

    /// The recessive run ends at `t` (a SOF): count its 11-bit sequences for recovering nodes.
    fn close_recessive(&mut self, t: u64) {
        if let Some(r) = self.recessive_since.take()
            && self.auto_recovering > 0
        {
            let seqs = (t - r).saturating_mul(1000) / self.sequence_ps;
            for n in &mut self.nodes {
                if n.recover_need > 0 {
                    n.recover_need = n.recover_need.saturating_sub(seqs).max(1);
                }
            }
        }
    }

    fn drop_event(&mut self, t: u64, n: u16, tag: u64, id: Id, reason: DropReason) {
        self.events.push_back(Event {
            t,
            kind: EventKind::Dropped {
                node: NodeId(n),
                tag,
                id,
                reason,
            },
        });
    }

    fn enqueue(&mut self, n: u16, frame: &Frame, tag: u64, t: u64) -> Result<(), SubmitError> {
        self.touch();
        let node = &mut self.nodes[usize::from(n)];
        let id = frame.id();
        let background = super::traffic::traffic_source(tag).is_some();
        if node.counters.is_bus_off() {
            node.stats.bus_off_drops += 1;
            if background {
                self.drop_event(t, n, tag, id, DropReason::BusOff);
            }
            return Err(SubmitError::BusOff(n));
        }
        let depth = node.queue.depth();
        let pushed = if node.queue.len() < depth {
            let passive = node.counters.state() == ErrorState::Passive;
            let bits = frame_bits(frame, self.length, passive);
            node.queue.push(frame, tag, t, bits, passive)
        } else {
            None
        };
        match pushed {
            Some(_) => {
                node.stats.queued += 1;
                let key = frame.arbitration_key();
                let h = &mut self.heads[usize::from(n)];
                if node.queue.order() == QueueOrder::Priority {
                    *h = (*h).min(key);
                } else if node.queue.len() == 1 {
                    *h = key;
                }
                if node.queue.len() == 1 {
                    self.ready[usize::from(n)] = self.suspend[usize::from(n)].max(t);
                }
                if let Activity::Tx(tx) = self.activity
                    && !tx.confirmed
                    && t <= tx.window_end
                {
                    // queued during the SOF bit: it takes part in this arbitration
                    self.arbitrate(tx.start);
                }
                Ok(())
            }
            None => {
                node.stats.queue_full += 1;
                if background {
                    self.drop_event(t, n, tag, id, DropReason::QueueFull);
                }
                Err(SubmitError::QueueFull { node: n, depth })
            }
        }
    }

    /// Choose the winner among the frames pending now for the SOF sent at `e` (again, if a
    /// frame was queued during the SOF bit: then the current pick may be replaced).
    fn arbitrate(&mut self, e: u64) {
        // lowest key, then lowest node index: one minimum over key·2^11 + index, without
        // branches (keys < 2^35, nodes ≤ 1024); a second pass finds a tie
        const NONE: u64 = u64::MAX >> 11;
        let eligible = |(&k, &s): (&u64, &u64)| if s <= e { k.min(NONE) } else { NONE };
        let pick = self
            .heads
            .iter()
            .zip(&self.suspend)
            .map(eligible)
            .enumerate()
            .map(|(i, k)| (k << 11) | i as u64)
            .min()
            .unwrap_or(u64::MAX);
        let best = pick >> 11;
        let win = if best >= NONE {
            usize::MAX
        } else {
            (pick & 0x7FF) as usize
        };
        let tie = || {
            self.heads
                .iter()
                .zip(&self.suspend)
                .map(eligible)
                .filter(|&k| k == best)
                .count()
                > 1
        };
        let Some(slot) = self.nodes.get(win).and_then(|n| n.queue.head()) else {
            // cannot happen (the node that started SOF still has its frame); stay consistent
            if !matches!(self.activity, Activity::Tx(_)) {
                self.activity = Activity::Idle { since: e };
            }
            return;
        };
        if let Activity::Tx(tx) = self.activity {
            if (usize::from(tx.node), tx.slot) == (win, slot) {
                return;
            }
            // the earlier pick lost after all: this was not an attempt
            self.nodes[usize::from(tx.node)]
                .queue
                .get_mut(tx.slot)
                .attempts -= 1;
        } else if tie() {
            self.stats.collisions += 1;
        }
        self.start_tx(win, slot, e);
    }

    fn start_tx(&mut self, n: usize, slot: u32, e: u64) {
        let length = self.length;
        let node = &mut self.nodes[n];
        let passive = node.counters.state() == ErrorState::Passive;
        let entry = node.queue.get_mut(slot);
        if entry.frame.is_fd() && entry.bits_passive != passive {
            entry.bits = frame_bits(&entry.frame, length, passive);
            entry.bits_passive = passive;
        }
        entry.attempts += 1;
        let bits = entry.bits;
        let total = bits.total();
        let eof = e + self.timing.offset_of_bit(bits, total - INTERMISSION_BITS);
        let idle_at = e + self.timing.frame_ns(bits);
        let mut error = self
            .injector
            .first_error(n as u16, e, bits, &self.timing)
            .map(|k| (k, ErrorCause::Bit));
        if self.on_bus <= 1 {
            // nobody acknowledges: ACK error at the ACK slot
            let ack_slot = total - INTERMISSION_BITS - EOF_BITS - 2;
            if error.is_none_or(|(k, _)| k > ack_slot) {
                error = Some((ack_slot, ErrorCause::Ack));
            }
        }
        let error = error.map(|(k, c)| (k, e + self.timing.offset_of_bit(bits, k + 1), c));
        self.activity = Activity::Tx(Tx {
            node: n as u16,
            slot,
            start: e,
            bits,
            eof,
            idle_at,
            error,
            window_end: e + self.timing.nominal_ns(1).max(1) - 1,
            confirmed: false,
        });
    }

    fn on_delivered(&mut self, tx: Tx) {
        let n = usize::from(tx.node);
        let entry = self.nodes[n].queue.remove(tx.slot);
        {
            let node = &mut self.nodes[n];
            node.counters.tx_ok();
            node.stats.sent += 1;
            if node.counters.state() == ErrorState::Passive {
                self.suspend[n] = tx.idle_at + self.timing.nominal_ns(SUSPEND_BITS);
            }
        }
        self.refresh_head(n);
        self.events.push_back(Event {
            t: tx.eof,
            kind: EventKind::Delivered {
                node: NodeId(tx.node),
                tag: entry.tag,
                frame: entry.frame,
                queued: entry.queued,
                start: tx.start,
            },
        });
        self.note_state(n, tx.eof);
        if self.rec_dirty {
            let mut dirty = false;
            for r in 0..self.nodes.len() {
                if r == n || self.nodes[r].counters.is_bus_off() {
                    continue;
                }
                self.nodes[r].counters.rx_ok();
                dirty |= self.nodes[r].counters.rec > 0;
                self.note_state(r, tx.eof);
            }
            self.rec_dirty = dirty;
        }
        self.stats.frames += 1;
        self.stats.busy_ns += tx.idle_at - tx.start;
        // ACK delimiter, EOF and intermission are recessive
        self.recessive_since = Some(tx.eof - self.timing.nominal_ns(EOF_BITS + 1));
        self.activity = Activity::Busy { until: tx.idle_at };
    }

    fn on_error(&mut self, tx: Tx, bit: u32, te: u64, cause: ErrorCause) {
        let n = usize::from(tx.node);
        let flag = self.timing.nominal_ns(self.flag_bits);
        let until = te
            + self
                .timing
                .nominal_ns(self.flag_bits + ERROR_DELIMITER_BITS + INTERMISSION_BITS);
        let (tag, id, frame, esi) = {
            let e = self.nodes[n].queue.get(tx.slot);
            (e.tag, e.id(), e.frame, e.bits_passive)
        };
        self.events.push_back(Event {
            t: te,
            kind: EventKind::Error {
                node: NodeId(tx.node),
                tag,
                id,
                bit,
                field: field_of_bit(&frame, esi, tx.bits, bit),
                cause,
            },
        });
        self.nodes[n].counters.tx_error(cause == ErrorCause::Ack);
        self.nodes[n].stats.tx_errors += 1;
        for r in 0..self.nodes.len() {
            if r != n && !self.nodes[r].counters.is_bus_off() {
                self.nodes[r].counters.rx_error();
                self.nodes[r].stats.rx_errors += 1;
                self.rec_dirty = true;
                self.note_state(r, te);
            }
        }
        if self.nodes[n].spec.one_shot {
            self.nodes[n].queue.remove(tx.slot);
            self.refresh_head(n);
            self.nodes[n].stats.one_shot_drops += 1;
            self.drop_event(te, tx.node, tag, id, DropReason::OneShot);
        }
        self.note_state(n, te);
        if self.nodes[n].counters.state() == ErrorState::Passive {
            self.suspend[n] = until + self.timing.nominal_ns(SUSPEND_BITS);
        }
        self.refresh_head(n);
        self.stats.error_frames += 1;
        self.stats.busy_ns += until - tx.start;
        self.stats.error_ns += until - tx.start;
        self.recessive_since = Some(te + flag);
        self.activity = Activity::Busy { until };
    }

    /// Report a state change of node `n` at `t`, and go bus-off if it did.
    fn note_state(&mut self, n: usize, t: u64) {
        let s = self.nodes[n].counters.state();
        if s == self.nodes[n].state {
            return;
        }
        self.nodes[n].state = s;
        let c = self.nodes[n].counters;
        self.events.push_back(Event {
            t,
            kind: EventKind::State {
                node: NodeId(n as u16),
                state: s,
                tec: c.tec,
                rec: c.rec,
            },
        });
        if s == ErrorState::BusOff {
            self.enter_bus_off(n, t);
        }
    }

    fn enter_bus_off(&mut self, n: usize, t: u64) {
        self.on_bus -= 1;
        self.heads[n] = u64::MAX;
        self.ready[n] = u64::MAX;
        let node = &mut self.nodes[n];
        node.stats.bus_offs += 1;
        match node.spec.recovery {
            Recovery::Auto => {
                node.recover_need = RECOVERY_SEQUENCES;
                self.auto_recovering += 1;
            }
            Recovery::RestartMs { ms } => {
                node.restart_at = t.saturating_add(u64::from(ms) * 1_000_000);
                self.restart_due = self.restart_due.min(node.restart_at);
            }
            Recovery::Manual => {}
        }
        if node.spec.on_bus_off == BusOffQueue::Drop {
            let events = &mut self.events;
            let stats = &mut node.stats;
            node.queue.drain(|e| {
                stats.bus_off_drops += 1;
                events.push_back(Event {
                    t,
                    kind: EventKind::Dropped {
                        node: NodeId(n as u16),
                        tag: e.tag,
                        id: e.id(),
                        reason: DropReason::BusOff,
                    },
                });
            });
        }
    }

    fn recover(&mut self, n: usize, t: u64) {
        self.touch();
        let node = &mut self.nodes[n];
        if !node.counters.is_bus_off() {
            return;
        }
        if node.recover_need > 0 {
            self.auto_recovering -= 1;
        }
        node.recover_need = 0;
        node.restart_at = u64::MAX;
        self.suspend[n] = 0;
        node.counters.reset();
        self.on_bus += 1;
        self.refresh_head(n);
        self.restart_due = self
            .nodes
            .iter()
            .map(|n| n.restart_at)
            .min()
            .unwrap_or(u64::MAX);
        self.note_state(n, t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::canbus::Burst;
    use crate::net::canbus::timing::exact_bits;

    fn std(id: u16) -> Id {
        Id::Standard(id)
    }

    fn two_nodes(spec: &BusSpec) -> (Bus, NodeId, NodeId) {
        let mut bus = Bus::new(spec, 1).unwrap();
        let a = bus.add_node(&NodeSpec::default()).unwrap();
        let b = bus.add_node(&NodeSpec::default()).unwrap();
        (bus, a, b)
    }

    fn drain_all(bus: &mut Bus) -> Vec<Event> {
        let mut v = vec![];
        while let Some(t) = bus.next_event_time() {
            bus.advance_to(t);
            v.extend(bus.events());
        }
        v
    }

    #[test]
    fn specs_are_validated_with_their_keys() {
        let e = |s: BusSpec| Bus::new(&s, 0).unwrap_err().to_string();
        assert!(e(BusSpec::classic(0)).contains("bus.bitrate"));
        assert!(e(BusSpec::classic(2_000_000)).contains("bus.bitrate"));
        assert!(e(BusSpec::fd(500_000, 250_000)).contains("bus.data_bitrate"));
        let mut s = BusSpec::classic(500_000);
        s.errors.ber = 1.5;
        assert!(e(s.clone()).contains("bus.errors.ber"));
        s.errors.ber = 0.0;
        s.errors.flag_bits = 13;
        assert!(e(s.clone()).contains("bus.errors.flag_bits"));
        s.errors.flag_bits = 6;
        s.errors.bursts = vec![Burst {
            from_ns: 5,
            to_ns: 5,
            node: None,
        }];
        assert!(e(s).contains("bus.errors.bursts[0]"));
        let mut bus = Bus::new(&BusSpec::classic(500_000), 0).unwrap();
        let err = bus
            .add_node(&NodeSpec {
                depth: 0,
                ..NodeSpec::default()
            })
            .unwrap_err();
        assert!(err.to_string().contains("bus.nodes[0].depth"), "{err}");
        let src = SourceSpec::periodic(std(1), 1, 10, 0);
        let err = bus.add_source(NodeId(3), &src).unwrap_err();
        assert!(err.to_string().contains("bus.sources[0].node"), "{err}");
    }

    #[test]
    fn submissions_are_refused_with_a_reason() {
        let (mut bus, a, _) = two_nodes(&BusSpec::classic(500_000));
        let f = Frame::data(std(1), &[1]).unwrap();
        bus.submit(100, a, f, 0).unwrap();
        assert_eq!(
            bus.submit(99, a, f, 0),
            Err(SubmitError::TimeWentBack { t: 99, now: 100 })
        );
        assert_eq!(
            bus.submit(100, NodeId(9), f, 0),
            Err(SubmitError::UnknownNode(9))
        );
        let fd = Frame::fd(std(1), &[1; 20], true).unwrap();
        assert_eq!(bus.submit(100, a, fd, 0), Err(SubmitError::FdOnClassicBus));
        let mut small = Bus::new(&BusSpec::classic(500_000), 0).unwrap();
        let n = small
            .add_node(&NodeSpec {
                depth: 2,
                ..NodeSpec::default()
            })
            .unwrap();
        small.submit(0, n, f, 0).unwrap();
        small.submit(0, n, f, 1).unwrap();
        assert_eq!(
            small.submit(0, n, f, 2),
            Err(SubmitError::QueueFull { node: 0, depth: 2 })
        );
        assert_eq!(small.node_stats(n).unwrap().queue_full, 1);
    }

    #[test]
    fn the_event_clock() {
        // 1 Mbit/s: SOF at the submission, winner decided at the end of the SOF bit
        let (mut bus, a, _) = two_nodes(&BusSpec::classic(1_000_000));
        bus.report_starts(true);
        assert_eq!(bus.next_event_time(), None);
        let f = Frame::data(std(0x10), &[0x55; 4]).unwrap();
        bus.submit(5_000, a, f, 42).unwrap();
        assert_eq!(bus.next_event_time(), Some(5_000));
        bus.advance_to(5_000);
        assert!(!bus.is_idle());
        // the SOF bit (5.000 .. 5.999 µs) is still open to other frames: no Start yet
        bus.advance_to(5_999);
        assert!(bus.pop_event().is_none());
        bus.advance_to(6_000);
        let ev = bus.pop_event().unwrap();
        assert_eq!(ev.t, 5_000);
        assert!(matches!(
            ev.kind,
            EventKind::Start {
                tag: 42,
                attempt: 1,
                ..
            }
        ));
        let bits = exact_bits(&f, false);
        let eof = 5_000 + 1000 * u64::from(bits.total() - 3);
        assert_eq!(bus.next_event_time(), Some(eof));
        bus.advance_to(eof - 1);
        assert!(bus.pop_event().is_none());
        bus.advance_to(eof);
        let ev = bus.pop_event().unwrap();
        assert!(
            matches!(
                ev.kind,
                EventKind::Delivered {
                    tag: 42,
                    queued: 5_000,
                    start: 5_000,
                    ..
                }
            ),
            "{ev:?}"
        );
        assert_eq!(bus.next_event_time(), Some(eof + 3_000));
        bus.advance_to(eof + 3_000);
        assert!(bus.is_idle());
        assert_eq!(bus.next_event_time(), None);
        // advancing backwards is a no-op
        bus.advance_to(0);
        assert_eq!(bus.now(), eof + 3_000);
    }

    #[test]
    fn one_shot_drops_a_failed_frame() {
        let mut spec = BusSpec::classic(500_000);
        spec.errors.bursts = vec![Burst {
            from_ns: 0,
            to_ns: 1_000,
            node: None,
        }];
        let mut bus = Bus::new(&spec, 1).unwrap();
        let a = bus
            .add_node(&NodeSpec {
                one_shot: true,
                ..NodeSpec::default()
            })
            .unwrap();
        bus.add_node(&NodeSpec::default()).unwrap();
        bus.submit(0, a, Frame::data(std(1), &[]).unwrap(), 3)
            .unwrap();
        let evs = drain_all(&mut bus);
        assert!(evs.iter().any(|e| matches!(
            e.kind,
            EventKind::Dropped {
                tag: 3,
                reason: DropReason::OneShot,
                ..
            }
        )));
        assert!(
            !evs.iter()
                .any(|e| matches!(e.kind, EventKind::Delivered { .. }))
        );
        assert_eq!(bus.node_stats(a).unwrap().one_shot_drops, 1);
        assert_eq!(bus.counters(a).unwrap().tec, 8);
    }

    #[test]
    fn an_error_passive_fd_transmitter_sends_esi_recessive() {
        // ESI is a stuffed bit: the length of a passive node's FD frame is that with ESI = 1.
        // Without BRS and with DLC 1, res BRS ESI DLC = 0 0 0 0001: six zeros, one stuff bit;
        // with ESI = 1 none.
        let (mut bus, a, _) = two_nodes(&BusSpec::fd(500_000, 2_000_000));
        let f = Frame::fd(std(0x555), &[0xAA], false).unwrap();
        assert_eq!(exact_bits(&f, false).stuff, exact_bits(&f, true).stuff + 1);
        // make the node passive
        for _ in 0..16 {
            bus.nodes[0].counters.tx_error(false);
        }
        bus.nodes[0].state = ErrorState::Passive;
        bus.submit(10_000, a, f, 1).unwrap();
        let evs = drain_all(&mut bus);
        let (start, eof) = evs
            .iter()
            .find_map(|e| match e.kind {
                EventKind::Delivered { start, .. } => Some((start, e.t)),
                _ => None,
            })
            .unwrap();
        let b = exact_bits(&f, true);
        let want = bus.timing.offset_of_bit(b, b.total() - 3);
        assert_eq!(eof - start, want);
    }
}
