//! The pure core of `dsmc bus`: given stamped arrivals and the clock, it decides what to
//! write where and when. No sockets, no clocks: every time is an argument, in ns of bus time
//! (the shell's CLOCK_MONOTONIC minus the instant the bus started).
//!
//! One [`Bus`] (`net::canbus`) holds every node. An attached node is one interface: each
//! frame read from it is submitted to that node's TX queue at its kernel RX stamp (the
//! instant it entered the node's TX queue); a node without interface sends the background
//! traffic. [`BusEmuCore::advance`] runs the bus to `now` and returns
//!
//! * for each delivered frame, one [`Output::Frame`] per *other* attached node that is not
//!   bus-off, due at the frame's end of EOF (the sender's own echo is its vcan's business);
//! * for each error and fault-confinement event, the Linux error frame every attached node
//!   would report ([`crate::can::errframe::error_frame`]), as [`Output::Error`].
//!
//! An arrival stamped before the bus time (read after the bus already ran past it) is
//! queued at the bus time and counted ([`CoreCounters::clamped`]); a refused one (node
//! bus-off, queue full) is counted per node and per ID, never silent.

use crate::can::WireFrame;
use crate::can::errframe::error_frame;
use crate::net::NetError;
use crate::net::canbus::{
    Bus, BusSpec, ErrorState, Event, EventKind, Format, Frame, NodeId, NodeSpec, SourceSpec,
    SubmitError, TimedFrame,
};

use super::stats::LiveStats;

/// One node of the emulated bus.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeSetup {
    /// Its name in logs and statistics (`plant`, `ctrl`, `background`).
    pub name: String,
    pub spec: NodeSpec,
    /// The node is an interface (its frames come from there, others' frames go there);
    /// `false`: the emulator's own background node.
    pub attached: bool,
}

/// Everything the core needs to build its bus.
#[derive(Clone, Debug)]
pub struct CoreSetup {
    pub bus: BusSpec,
    /// Nodes in bus order (`bus.errors.bursts[].node` indexes this list).
    pub nodes: Vec<NodeSetup>,
    /// Background sources and their node (an index into `nodes`).
    pub sources: Vec<(usize, SourceSpec)>,
    /// A replayed log: node, frames, repeat period (ns).
    pub replay: Option<(usize, Vec<TimedFrame>, Option<u64>)>,
    pub seed: u64,
}

/// What the shell must write.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Output {
    /// Write `frame` to node `node`'s interface at bus time `t` (end of EOF).
    Frame {
        node: usize,
        frame: WireFrame,
        t: u64,
    },
    /// Write a CAN_ERR_FLAG frame with `class` and `data` to node `node`'s interface.
    Error {
        node: usize,
        class: u32,
        data: [u8; 8],
        t: u64,
    },
}

impl Output {
    pub fn node(&self) -> usize {
        match self {
            Output::Frame { node, .. } | Output::Error { node, .. } => *node,
        }
    }
    pub fn t(&self) -> u64 {
        match self {
            Output::Frame { t, .. } | Output::Error { t, .. } => *t,
        }
    }
}

/// What became of an arrival.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arrival {
    Queued,
    /// Queued at the bus time, later than its stamp.
    Clamped,
    Refused(SubmitError),
    /// Not a frame the model can carry (an FD length on a classic bus and the like).
    Malformed,
    /// The node has no interface (a programming error of the shell).
    NotAttached,
}

/// Counters of the core's own decisions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct CoreCounters {
    /// Frames read from the interfaces.
    pub arrivals: u64,
    /// Arrivals stamped before the bus time, queued at the bus time.
    pub clamped: u64,
    /// Largest such lag, ns.
    pub max_clamp_ns: u64,
    pub refused_bus_off: u64,
    pub refused_queue_full: u64,
    /// Frames the model cannot carry (e.g. CAN FD on a classic bus).
    pub malformed: u64,
    /// Frames written to interfaces (deliveries × receivers).
    pub frames_out: u64,
    /// Error frames written to interfaces.
    pub error_frames_out: u64,
}

/// The emulator's decisions. See the module documentation.
#[derive(Debug)]
pub struct BusEmuCore {
    bus: Bus,
    nodes: Vec<NodeSetup>,
    next_tag: u64,
    counters: CoreCounters,
    stats: LiveStats,
    /// Outputs of events the bus produced while running up to an arrival.
    pending: Vec<Output>,
}

/// The interface frame of a model frame (classic, remote, or FD with its BRS flag).
pub fn wire_frame(f: &Frame) -> WireFrame {
    let id = match f.id() {
        crate::net::canbus::Id::Standard(r) => {
            socketcan::Id::Standard(socketcan::StandardId::new(r).expect("the model's 11-bit ID"))
        }
        crate::net::canbus::Id::Extended(r) => {
            socketcan::Id::Extended(socketcan::ExtendedId::new(r).expect("the model's 29-bit ID"))
        }
    };
    match f.format() {
        Format::Data => WireFrame::new(id, false, f.payload()),
        Format::Remote => {
            let mut w = WireFrame::new(id, false, &[]);
            w.rtr = true;
            w.len = f.dlc();
            w
        }
        Format::Fd { brs } => {
            let mut w = WireFrame::new(id, true, f.payload());
            if brs {
                w.fd_flags |= 0x01;
            }
            w
        }
    }
}

impl BusEmuCore {
    pub fn new(setup: &CoreSetup) -> Result<BusEmuCore, NetError> {
        let mut bus = Bus::new(&setup.bus, setup.seed)?;
        for n in &setup.nodes {
            bus.add_node(&n.spec)?;
        }
        for (node, s) in &setup.sources {
            bus.add_source(NodeId(*node as u16), s)?;
        }
        if let Some((node, frames, repeat)) = &setup.replay {
            bus.add_replay(NodeId(*node as u16), frames.clone(), 0, *repeat)?;
        }
        let roles: Vec<_> = setup
            .nodes
            .iter()
            .map(|n| (n.name.clone(), n.spec.queue))
            .collect();
        let stats = LiveStats::new(&roles, &setup.bus);
        Ok(BusEmuCore {
            bus,
            nodes: setup.nodes.clone(),
            next_tag: 0,
            counters: CoreCounters::default(),
            stats,
            pending: Vec::with_capacity(256),
        })
    }

    /// A frame read from node `node`'s interface, stamped `t` (bus time).
    pub fn arrive(&mut self, t: u64, node: usize, frame: &WireFrame) -> Arrival {
        self.counters.arrivals += 1;
        if !self.nodes.get(node).is_some_and(|n| n.attached) {
            return Arrival::NotAttached;
        }
        let Ok(f) = frame.to_bus_frame() else {
            self.counters.malformed += 1;
            return Arrival::Malformed;
        };
        let now = self.bus.now();
        let clamped = t < now;
        if clamped {
            self.counters.clamped += 1;
            self.counters.max_clamp_ns = self.counters.max_clamp_ns.max(now - t);
        }
        let t = t.max(now);
        if t > now {
            // everything before t, instant by instant (the counters of each error frame)
            let mut pending = std::mem::take(&mut self.pending);
            self.run_to(t - 1, &mut pending);
            self.pending = pending;
        }
        self.next_tag += 1;
        match self.bus.submit(t, NodeId(node as u16), f, self.next_tag) {
            Ok(()) => {
                self.stats.queued(&f, t);
                if clamped {
                    Arrival::Clamped
                } else {
                    Arrival::Queued
                }
            }
            Err(e) => {
                match e {
                    SubmitError::BusOff(_) => self.counters.refused_bus_off += 1,
                    SubmitError::QueueFull { .. } => self.counters.refused_queue_full += 1,
                    SubmitError::FdOnClassicBus => self.counters.malformed += 1,
                    SubmitError::TimeWentBack { .. } | SubmitError::UnknownNode(_) => {}
                }
                self.stats.refused(&f);
                Arrival::Refused(e)
            }
        }
    }

    /// When the bus next changes by itself (bus time), if ever: the shell's next wake-up.
    pub fn next_event_time(&self) -> Option<u64> {
        self.bus.next_event_time()
    }

    /// Run the bus through `now` and append what to write to `out` (in time order).
    pub fn advance(&mut self, now: u64, out: &mut Vec<Output>) {
        out.append(&mut self.pending);
        self.run_to(now, out);
    }

    /// Run to `t`, stopping at every instant with an event a node sees, so that the
    /// counters and states read for its outputs are those right after that instant.
    fn run_to(&mut self, t: u64, out: &mut Vec<Output>) {
        loop {
            let stopped = self.bus.advance_until(t, |e| {
                !matches!(e.kind, EventKind::Start { .. } | EventKind::Dropped { .. })
            });
            while let Some(ev) = self.bus.pop_event() {
                self.on_event(&ev, out);
            }
            if stopped.is_none() {
                break;
            }
        }
    }

    fn on_event(&mut self, ev: &Event, out: &mut Vec<Output>) {
        match ev.kind {
            EventKind::Delivered {
                node,
                frame,
                queued,
                start,
                ..
            } => {
                self.stats.delivered(&frame, queued, start, ev.t);
                let wire = wire_frame(&frame);
                for (i, n) in self.nodes.iter().enumerate() {
                    if i == usize::from(node.0) || !n.attached || self.is_bus_off(i) {
                        continue;
                    }
                    out.push(Output::Frame {
                        node: i,
                        frame: wire,
                        t: ev.t,
                    });
                    self.counters.frames_out += 1;
                }
            }
            EventKind::Dropped { id, .. } => self.stats.dropped(id),
            EventKind::State {
                node,
                state,
                tec,
                rec,
            } => self.stats.state_change(ev.t, node.0, state, tec, rec),
            EventKind::Error { .. } | EventKind::Start { .. } => {}
        }
        if matches!(ev.kind, EventKind::Error { .. } | EventKind::State { .. }) {
            for (i, n) in self.nodes.iter().enumerate() {
                if !n.attached {
                    continue;
                }
                let id = NodeId(i as u16);
                let Some(c) = self.bus.counters(id) else {
                    continue;
                };
                if let Some(e) = error_frame(ev, id, c) {
                    out.push(Output::Error {
                        node: i,
                        class: e.class,
                        data: e.data,
                        t: ev.t,
                    });
                    self.counters.error_frames_out += 1;
                }
            }
        }
    }

    fn is_bus_off(&self, node: usize) -> bool {
        self.bus.state(NodeId(node as u16)) == Some(ErrorState::BusOff)
    }

    pub fn bus(&self) -> &Bus {
        &self.bus
    }
    pub fn nodes(&self) -> &[NodeSetup] {
        &self.nodes
    }
    pub fn counters(&self) -> CoreCounters {
        self.counters
    }
    pub fn stats(&self) -> &LiveStats {
        &self.stats
    }
}
