//! The CAN bus model as the simulator's network: one or several loops on one
//! [`crate::net::canbus::Bus`], with background traffic (`[bus]` of the config,
//! [`crate::config::bus`]). Delays and losses are not drawn: they emerge from arbitration,
//! frame lengths, queues, errors and bus-off.
//!
//! Co-simulation: the loops' events (sampling instants, send instants, deadlines) are in
//! one heap in virtual time; before an event at t the bus runs through everything due
//! before t (`Bus::advance_until`, stopping at each instant that produced an event of the
//! loops' frames, so a delivery at t' < t is acted on at t'); events of the loops at t are
//! handled before the bus's own events at t, so frames submitted at t take part in an
//! arbitration at t. Each loop follows `loopsim`'s rules (the engine's, with arrivals
//! from the bus). Tags: loop, role, packet and k in the low 63 bits (bit 63 is the bus's
//! background tag).
//!
//! Nodes: loop i has the controller node 2i and the plant node 2i + 1 (the indices
//! `bus.errors.bursts[].node` names); the background node, if any, comes last.

mod loopsim;
pub mod report;

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

pub use crate::net::canbus::IdStats;
pub use loopsim::LoopBusStats;
use loopsim::{LoopSim, Next};
pub use report::{FrameRecord, FrameRole, Outcome, Stream, write_frames};

use crate::config::LoopConfig;
use crate::config::bus::BusSection;
use crate::net::canbus::{
    Bus, ErrorState, Event, EventKind, Frame, NodeId, NodeSummary, StateChange, TRAFFIC_TAG,
    traffic_source,
};
use crate::sim::SimResult;

const ROLE_SENSOR: u64 = 0;
const ROLE_COMMAND: u64 = 1;

fn tag(lp: usize, role: u64, packet: usize, k: u64) -> u64 {
    ((lp as u64) << 48) | (role << 46) | ((packet as u64) << 40) | (k & ((1 << 40) - 1))
}

fn untag(tag: u64) -> (usize, u64, usize, u64) {
    (
        ((tag >> 48) & 0x7FFF) as usize,
        (tag >> 46) & 0x3,
        ((tag >> 40) & 0x3F) as usize,
        tag & ((1 << 40) - 1),
    )
}

fn to_ns(t: f64) -> u64 {
    (t * 1e9).round().max(0.0) as u64
}

fn to_s(t: u64) -> f64 {
    t as f64 * 1e-9
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    Sample,
    SensorDeadline,
    SensorHopeless,
    Send,
    CommandDeadline,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Ev {
    t: u64,
    seq: u64,
    lp: usize,
    k: u64,
    kind: Kind,
}

/// One loop of a finished bus run.
#[derive(Debug, Clone)]
pub struct LoopRun {
    /// `loop0` (this config), `loop1`, ...
    pub name: String,
    pub base_id: u32,
    pub cfg: LoopConfig,
    pub result: SimResult,
    pub bus: LoopBusStats,
}

/// bus.json: the bus side of a run.
#[derive(Debug, Clone, Serialize)]
pub struct BusSummary {
    pub bitrate: u32,
    pub data_bitrate: Option<u32>,
    pub duration_s: f64,
    pub loops: usize,
    pub frames: u64,
    pub error_frames: u64,
    /// Busy time / duration (frames with intermission, error frames).
    pub load: f64,
    /// Σ C/T of the analysed frame set with worst-case lengths.
    pub utilisation_worst_case: f64,
    /// Whether the bound applies: priority queues everywhere and no injected errors.
    pub bound_applies: bool,
    pub bound_note: String,
    pub ids: Vec<IdStats>,
    pub nodes: Vec<NodeSummary>,
    pub state_changes: Vec<StateChange>,
}

/// A finished bus run.
#[derive(Debug, Clone)]
pub struct BusRun {
    pub loops: Vec<LoopRun>,
    pub frames: Vec<FrameRecord>,
    pub summary: BusSummary,
}

struct Driver {
    bus: Bus,
    loops: Vec<LoopSim>,
    heap: BinaryHeap<Reverse<Ev>>,
    seq: u64,
    frames: Vec<FrameRecord>,
    attempts: HashMap<u64, u32>,
    states: Vec<StateChange>,
}

/// The loop configs of `cfg`'s `[bus]`: (config, base ID), this loop's copies first.
pub fn bus_loops(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<Vec<(LoopConfig, u32)>> {
    let b = cfg
        .bus
        .as_ref()
        .context("the config has no [bus] section")?;
    let mut out = Vec::new();
    for i in 0..b.copies {
        let mut c = cfg.clone();
        c.bus = None;
        c.sim.seed = cfg.sim.seed.wrapping_add(i as u64);
        out.push((c, cfg.can.base_id + i as u32 * crate::can::ids::BLOCK));
    }
    for (i, l) in b.loops.iter().enumerate() {
        let path = b.loop_path(i, base).expect("index in range");
        let mut c = LoopConfig::load(&path, &l.set)
            .map_err(|e| anyhow::anyhow!("bus.loops[{i}].config: {e}"))?;
        if c.bus.is_some() {
            c.bus = None;
        }
        let id = l.base_id.unwrap_or(c.can.base_id);
        out.push((c, id));
    }
    for (i, (_, a)) in out.iter().enumerate() {
        if let Some(j) = out[..i].iter().position(|(_, b)| b == a) {
            anyhow::bail!(
                "loops {j} and {i} on the bus both use base ID {a:#x} (set bus.loops[].base_id)"
            );
        }
    }
    Ok(out)
}

/// Run `cfg` with its `[bus]` as the network. Relative paths resolve against `base`.
pub fn simulate_bus(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<BusRun> {
    cfg.validate()?;
    let section: &BusSection = cfg
        .bus
        .as_ref()
        .context("the config has no [bus] section")?;
    let spec = section.spec();
    let mut bus = Bus::new(&spec, cfg.sim.seed).map_err(|e| anyhow::anyhow!("{e}"))?;
    let loop_cfgs = bus_loops(cfg, base)?;
    let mut loops = Vec::with_capacity(loop_cfgs.len());
    let mut roles = Vec::new();
    for (i, (c, id)) in loop_cfgs.iter().enumerate() {
        let ctrl = bus
            .add_node(&section.controller_node)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let plant = bus
            .add_node(&section.plant_node)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        roles.push(format!("loop{i}.controller"));
        roles.push(format!("loop{i}.plant"));
        let timing = *bus.timing();
        let probe = &bus;
        let nominal = |fs: &[Frame]| -> f64 {
            let eof = timing.nominal_ns(3);
            let total: u64 = fs
                .iter()
                .map(|f| timing.frame_ns(probe.frame_bits(f)))
                .sum();
            to_s(total - eof)
        };
        let lp = LoopSim::new(c, *id, plant, ctrl, base, &nominal)
            .with_context(|| format!("loop {i} (base ID {id:#x})"))?;
        loops.push(lp);
    }
    let sources = section.scaled_sources();
    let mut streams = Vec::new();
    for (i, lp) in loops.iter().enumerate() {
        let (sensor, command) = lp.templates()?;
        let t_ns = to_ns(lp.h);
        let last_sensor = streams.len() + sensor.len();
        streams.push(Stream {
            name: format!("loop{i}.COMMAND"),
            frame: command,
            t_ns,
            j_ns: 0,
            jitter_from: Some((last_sensor, to_ns(lp.cfg.sim.compute_time))),
        });
        let fd = sensor.len() == 1 && lp.cfg.can.fd;
        for (p, frame) in sensor.into_iter().enumerate() {
            streams.push(Stream {
                name: if fd {
                    format!("loop{i}.SENSOR_FD")
                } else {
                    format!("loop{i}.SENSOR{p}")
                },
                frame,
                t_ns,
                j_ns: 0,
                jitter_from: None,
            });
        }
    }
    if !sources.is_empty() {
        let node = match section.sources_node {
            Some(n) => NodeId(n),
            None => {
                roles.push("background".into());
                bus.add_node(&section.background_node)
                    .map_err(|e| anyhow::anyhow!("{e}"))?
            }
        };
        for (i, s) in sources.iter().enumerate() {
            let frame = s
                .validate(&format!("bus.sources[{i}]"))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            bus.add_source(node, s)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            streams.push(Stream::of_source(format!("source{i}"), s, frame));
        }
    }
    let mut d = Driver {
        bus,
        loops,
        heap: BinaryHeap::new(),
        seq: 0,
        frames: Vec::new(),
        attempts: HashMap::new(),
        states: Vec::new(),
    };
    for i in 0..d.loops.len() {
        d.push(0, i, 0, Kind::Sample);
    }
    let end = d.run()?;
    let timing = *d.bus.timing();
    let bounds = report::stream_bounds(&streams, &timing);
    let ids = report::id_stats(&d.frames, &streams, &bounds);
    let stats = d.bus.stats();
    let fifo = [&section.plant_node, &section.controller_node]
        .iter()
        .any(|n| n.queue == crate::net::canbus::QueueOrder::Fifo)
        || (!sources.is_empty()
            && section.sources_node.is_none()
            && section.background_node.queue == crate::net::canbus::QueueOrder::Fifo);
    let errors = section.errors.ber > 0.0 || !section.errors.bursts.is_empty();
    let bound_applies = !fifo && !errors;
    let bound_note = match (fifo, errors) {
        (false, false) => "Davis et al. (2007) revised analysis, worst-case lengths; commands' jitter = their sample's bound + compute time".into(),
        (true, _) => "not a bound here: a FIFO-queued node breaks the analysis (priority inversion)".into(),
        (false, true) => "not a bound here: the analysis assumes no errors".into(),
    };
    let nodes = (0..d.bus.node_count())
        .map(|i| {
            let id = NodeId(i as u16);
            let c = d.bus.counters(id).unwrap_or_default();
            NodeSummary {
                node: i as u16,
                role: roles.get(i).cloned().unwrap_or_default(),
                state: d.bus.state(id).unwrap_or(ErrorState::Active),
                tec: c.tec,
                rec: c.rec,
                stats: d.bus.node_stats(id).unwrap_or_default(),
            }
        })
        .collect();
    let summary = BusSummary {
        bitrate: spec.bitrate,
        data_bitrate: spec.data_bitrate,
        duration_s: to_s(end),
        loops: d.loops.len(),
        frames: stats.frames,
        error_frames: stats.error_frames,
        load: if end > 0 {
            stats.busy_ns as f64 / end as f64
        } else {
            0.0
        },
        utilisation_worst_case: report::worst_case_utilisation(&streams, &timing),
        bound_applies,
        bound_note,
        ids,
        nodes,
        state_changes: d.states.clone(),
    };
    let mut runs = Vec::with_capacity(d.loops.len());
    for (i, mut lp) in d.loops.into_iter().enumerate() {
        let rows = lp.finish();
        let n = lp.n;
        let dsg = &lp.design;
        let result = SimResult {
            n,
            rows,
            fine: Vec::new(),
            intersample: 1,
            stats: lp.stats,
            cs: dsg.cs.iter().copied().collect(),
            cs_rule: dsg.cs_rule.clone(),
            cs_g: (&dsg.cs * &dsg.disc.g)[0],
            x_ref: dsg.x_ref[..n].to_vec(),
        };
        runs.push(LoopRun {
            name: format!("loop{i}"),
            base_id: lp.base_id,
            cfg: lp.cfg.clone(),
            result,
            bus: lp.bus,
        });
    }
    Ok(BusRun {
        loops: runs,
        frames: d.frames,
        summary,
    })
}

impl Driver {
    fn push(&mut self, t: u64, lp: usize, k: u64, kind: Kind) {
        self.seq += 1;
        self.heap.push(Reverse(Ev {
            t,
            seq: self.seq,
            lp,
            k,
            kind,
        }));
    }

    /// Run to the last event of the loops; returns its time (ns).
    fn run(&mut self) -> anyhow::Result<u64> {
        let mut last = 0;
        let mut buf: Vec<Event> = Vec::with_capacity(1024);
        while let Some(Reverse(top)) = self.heap.peek() {
            let ts = top.t;
            if let Some(tb) = self.bus.next_event_time()
                && tb < ts
            {
                self.bus.advance_until(ts - 1, |e| {
                    event_tag(e).is_none_or(|t| t & TRAFFIC_TAG == 0)
                });
                buf.extend(self.bus.events());
                for ev in buf.drain(..) {
                    self.on_bus(ev)?;
                }
                continue;
            }
            let Some(Reverse(ev)) = self.heap.pop() else {
                break;
            };
            last = ev.t;
            self.on_event(ev)?;
        }
        Ok(last.max(self.bus.now()))
    }

    fn on_event(&mut self, ev: Ev) -> anyhow::Result<()> {
        let lp = ev.lp;
        let k = ev.k;
        match ev.kind {
            Kind::Sample => {
                if self.loops[lp].diverged() {
                    return Ok(());
                }
                let frames = self.loops[lp].on_sample(k, ev.t)?;
                let node = self.loops[lp].plant;
                for (p, f) in frames.into_iter().enumerate() {
                    let tg = tag(lp, ROLE_SENSOR, p, k);
                    if let Err(e) = self.bus.submit(ev.t, node, f, tg) {
                        tracing::debug!(loop_index = lp, k, "sensor frame refused: {e}");
                        self.refused(ev.t, node, &f, tg);
                        self.loops[lp].bus.sensor_refused += 1;
                        self.sensor(lp, k, p, false, ev.t)?;
                    }
                }
                let l = &self.loops[lp];
                let (tk, h, periods) = (l.tk(k), l.h, l.periods);
                self.push(to_ns(tk + h), lp, k, Kind::SensorDeadline);
                if k + 1 < periods {
                    self.push(to_ns((k + 1) as f64 * h), lp, k + 1, Kind::Sample);
                }
            }
            Kind::SensorDeadline | Kind::SensorHopeless => {
                let hopeless = ev.kind == Kind::SensorHopeless;
                let l = &mut self.loops[lp];
                let (tk, wait) = (l.tk(k), l.patience());
                if l.sensor_deadline(k, hopeless) {
                    let t = if hopeless { tk + wait } else { tk + l.h };
                    self.step(lp, k, t)?;
                } else if !hopeless && wait > l.h {
                    self.push(to_ns(tk + wait), lp, k, Kind::SensorHopeless);
                }
            }
            Kind::Send => {
                let t = ev.t.max(self.bus.now());
                let Some(f) = self.loops[lp].command_frame(k, t)? else {
                    return Ok(());
                };
                let node = self.loops[lp].ctrl;
                let tg = tag(lp, ROLE_COMMAND, 0, k);
                if let Err(e) = self.bus.submit(t, node, f, tg) {
                    tracing::debug!(loop_index = lp, k, "command refused: {e}");
                    self.refused(t, node, &f, tg);
                    let l = &mut self.loops[lp];
                    l.bus.commands_refused += 1;
                    l.command_lost(k, to_s(t), false);
                } else {
                    let l = &self.loops[lp];
                    let dl = to_ns(l.tk(k) + l.patience());
                    self.push(dl.max(t), lp, k, Kind::CommandDeadline);
                }
            }
            Kind::CommandDeadline => self.loops[lp].command_lost(k, to_s(ev.t), true),
        }
        Ok(())
    }

    fn step(&mut self, lp: usize, k: u64, t: f64) -> anyhow::Result<()> {
        if let Some(t_send) = self.loops[lp].step(k, t)? {
            let at = to_ns(t_send).max(self.bus.now());
            self.push(at, lp, k, Kind::Send);
        }
        Ok(())
    }

    fn sensor(
        &mut self,
        lp: usize,
        k: u64,
        p: usize,
        delivered: bool,
        t_ns: u64,
    ) -> anyhow::Result<()> {
        let t = to_s(t_ns);
        if let Next::Step = self.loops[lp].sensor_resolved(k, p, delivered, t) {
            self.step(lp, k, t)?;
        }
        Ok(())
    }

    fn refused(&mut self, t: u64, node: NodeId, f: &Frame, tg: u64) {
        let (lp, role, packet, k) = untag(tg);
        self.frames.push(FrameRecord {
            role: if role == ROLE_SENSOR {
                FrameRole::Sensor
            } else {
                FrameRole::Command
            },
            loop_index: Some(lp as u16),
            k,
            packet: packet as u8,
            id: f.id().raw(),
            extended: f.id().is_extended(),
            dlc: f.len() as u8,
            node: node.0,
            queued_ns: t,
            start_ns: None,
            end_ns: t,
            attempts: 0,
            outcome: Outcome::Refused,
        });
    }

    /// A frame record of a `Delivered` or `Dropped` event (no-op for the others).
    fn record(&mut self, ev: &Event) {
        let (t, node, tg, id, dlc, queued, start, outcome) = match ev.kind {
            EventKind::Delivered {
                node,
                tag,
                frame,
                queued,
                start,
            } => (
                ev.t,
                node,
                tag,
                frame.id(),
                frame.len() as u8,
                queued,
                Some(start),
                Outcome::Delivered,
            ),
            // the drop event carries no frame: its length is unknown (0), queued = dropped
            EventKind::Dropped { node, tag, id, .. } => {
                (ev.t, node, tag, id, 0, ev.t, None, Outcome::Dropped)
            }
            _ => return,
        };
        let errors = self.attempts.remove(&tg).unwrap_or(0);
        let (role, lp, k, packet) = if traffic_source(tg).is_some() {
            (FrameRole::Background, None, tg & 0xFFFF_FFFF, 0)
        } else {
            let (lp, role, packet, k) = untag(tg);
            let r = if role == ROLE_SENSOR {
                FrameRole::Sensor
            } else {
                FrameRole::Command
            };
            (r, Some(lp as u16), k, packet as u8)
        };
        self.frames.push(FrameRecord {
            role,
            loop_index: lp,
            k,
            packet,
            id: id.raw(),
            extended: id.is_extended(),
            dlc,
            node: node.0,
            queued_ns: queued,
            start_ns: start,
            end_ns: t,
            attempts: errors + u32::from(start.is_some()),
            outcome,
        });
    }

    fn on_bus(&mut self, ev: Event) -> anyhow::Result<()> {
        match ev.kind {
            EventKind::Delivered { tag: tg, .. } => {
                self.record(&ev);
                if tg & TRAFFIC_TAG == 0 {
                    let (lp, role, p, k) = untag(tg);
                    if role == ROLE_SENSOR {
                        self.sensor(lp, k, p, true, ev.t)?;
                    } else {
                        self.loops[lp].command_delivered(k, to_s(ev.t));
                    }
                }
            }
            EventKind::Dropped { tag: tg, .. } => {
                self.record(&ev);
                if tg & TRAFFIC_TAG == 0 {
                    let (lp, role, p, k) = untag(tg);
                    if role == ROLE_SENSOR {
                        self.loops[lp].bus.sensor_dropped += 1;
                        self.sensor(lp, k, p, false, ev.t)?;
                    } else {
                        self.loops[lp].bus.commands_dropped += 1;
                        self.loops[lp].command_lost(k, to_s(ev.t), false);
                    }
                }
            }
            EventKind::Error { tag: tg, .. } => *self.attempts.entry(tg).or_default() += 1,
            EventKind::State {
                node,
                state,
                tec,
                rec,
            } => self.states.push(StateChange {
                t_ns: ev.t,
                node: node.0,
                state,
                tec,
                rec,
            }),
            EventKind::Start { .. } => {}
        }
        Ok(())
    }
}

fn event_tag(e: &Event) -> Option<u64> {
    match e.kind {
        EventKind::Delivered { tag, .. }
        | EventKind::Dropped { tag, .. }
        | EventKind::Error { tag, .. }
        | EventKind::Start { tag, .. } => Some(tag),
        EventKind::State { .. } => None,
    }
}

/// For a sweep point: the loop that did worst (unstable before stable, then the largest
/// IAE), with its config, from a bus run of `cfg`.
pub fn worst_loop(
    cfg: &LoopConfig,
    base: Option<&Path>,
) -> anyhow::Result<(LoopConfig, SimResult)> {
    let run = simulate_bus(cfg, base)?;
    let mut worst: Option<(bool, f64, LoopRun)> = None;
    for l in run.loops {
        let m = crate::sim::summary::run_metrics(&l.cfg, &l.result)?;
        let key = (m.verdict.stable, m.iae.unwrap_or(f64::INFINITY));
        let better = worst.as_ref().is_none_or(|(s, iae, _)| {
            (key.0, -key.1).partial_cmp(&(*s, -*iae)) == Some(std::cmp::Ordering::Less)
        });
        if better {
            worst = Some((key.0, key.1, l));
        }
    }
    let (_, _, l) = worst.context("no loop on the bus")?;
    Ok((l.cfg, l.result))
}
