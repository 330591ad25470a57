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
//!
//! | file | job |
//! |---|---|
//! | [`spec`] | bus and node configuration, with validation |
//! | [`event`] | what the bus reports: events, refusals, counters |
//! | `mod.rs` | the [`Bus`], its state and the caller's API |
//! | `engine.rs` | the event loop: releases, queueing, arbitration, transmission, delivery |
//! | `confinement.rs` | error frames, fault-confinement states, bus-off and recovery |

mod confinement;
mod engine;
pub mod event;
pub mod spec;
#[cfg(test)]
mod tests;

use std::cell::Cell;
use std::collections::VecDeque;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub use event::{
    BusStats, DropReason, ErrorCause, Event, EventKind, NodeId, NodeStats, SubmitError,
};
pub use spec::{
    BusOffQueue, BusSpec, MAX_BITRATE, MAX_DATA_BITRATE, MAX_NODES, MIN_BITRATE, NodeSpec,
};

use super::fault::{Counters, ErrorState, RECOVERY_SEQUENCE_BITS};
use super::frame::{Frame, Id};
use super::inject::Injector;
use super::queue::TxQueue;
use super::timing::{BitTiming, FrameBits, LengthMode, frame_bits};
use super::traffic::{SourceSpec, TimedFrame, Traffic};
use crate::net::{NetError, substream_seed};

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
}
