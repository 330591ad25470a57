//! Statistics of the live bus: per ID (count, response time = delivery − queue entry:
//! mean, p99, max, beside the Davis et al. 2007 bound), per node, bus load, state changes.
//! The JSON uses the field names of the simulator's `bus.json` (`sim::busnet`), so the
//! two compare key by key.
//!
//! The bound needs each ID's period and jitter, which a live bus does not know: they are
//! estimated from the arrivals, T = the mean gap between queue entries, J = T − the smallest
//! gap (a periodic stream released with jitter J has gaps down to T − J). Worst-case lengths
//! of the longest frame seen per ID. As in the simulator, the bound does not apply when a
//! node queues FIFO or errors are injected, and it is absent for an ID seen fewer than
//! three times.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::net::canbus::rta::{RtaMessage, response_times};
use crate::net::canbus::timing::worst_case_bits;
use crate::net::canbus::{
    BitTiming, Bus, BusSpec, ErrorState, Frame, Id, IdStats, NodeId, NodeSummary, QueueOrder,
    StateChange,
};

/// Response-time samples kept per ID for the p99 (the mean and max count every frame).
pub const MAX_SAMPLES_PER_ID: usize = 1 << 20;

#[derive(Debug, Clone)]
struct IdAcc {
    template: Frame,
    delivered: u64,
    dropped: u64,
    refused: u64,
    sum_ns: u128,
    max_ns: u64,
    max_queueing_ns: u64,
    samples: Vec<u64>,
    queued: u64,
    first_q: u64,
    last_q: u64,
    min_gap: u64,
}

impl IdAcc {
    fn new(f: &Frame) -> IdAcc {
        IdAcc {
            template: *f,
            delivered: 0,
            dropped: 0,
            refused: 0,
            sum_ns: 0,
            max_ns: 0,
            max_queueing_ns: 0,
            samples: Vec::new(),
            queued: 0,
            first_q: 0,
            last_q: 0,
            min_gap: u64::MAX,
        }
    }
}

/// Accumulates the live bus's statistics.
#[derive(Debug)]
pub struct LiveStats {
    ids: BTreeMap<(bool, u32), IdAcc>,
    states: Vec<StateChange>,
    roles: Vec<String>,
    timing: BitTiming,
    bound_applies: bool,
    bound_note: String,
}

fn key(id: Id) -> (bool, u32) {
    (id.is_extended(), id.raw())
}

fn percentile(sorted: &[u64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    Some(sorted[i] as f64)
}

/// State changes kept (a flapping node must not grow memory without end).
const MAX_STATE_CHANGES: usize = 10_000;

impl LiveStats {
    /// `nodes`: each node's name and queue order, in bus order.
    pub fn new(nodes: &[(String, QueueOrder)], spec: &BusSpec) -> LiveStats {
        let fifo = nodes.iter().any(|n| n.1 == QueueOrder::Fifo);
        let errors = spec.errors.ber > 0.0 || !spec.errors.bursts.is_empty();
        let bound_note = match (fifo, errors) {
            (false, false) => "priority queues, no injected errors: the bound applies".into(),
            (true, _) => "a node queues FIFO: priority inversion is outside the analysis".into(),
            (false, true) => "errors are injected: retransmissions are outside the analysis".into(),
        };
        LiveStats {
            ids: BTreeMap::new(),
            states: Vec::new(),
            roles: nodes.iter().map(|n| n.0.clone()).collect(),
            timing: BitTiming::new(spec.bitrate, spec.data_bitrate.unwrap_or(spec.bitrate)),
            bound_applies: !fifo && !errors,
            bound_note,
        }
    }

    fn acc(&mut self, f: &Frame) -> &mut IdAcc {
        let a = self.ids.entry(key(f.id())).or_insert_with(|| IdAcc::new(f));
        if f.len() > a.template.len() {
            a.template = *f;
        }
        a
    }

    pub(super) fn queued(&mut self, f: &Frame, t: u64) {
        let a = self.acc(f);
        if a.queued > 0 {
            a.min_gap = a.min_gap.min(t.saturating_sub(a.last_q));
        } else {
            a.first_q = t;
        }
        a.last_q = t;
        a.queued += 1;
    }

    pub(super) fn refused(&mut self, f: &Frame) {
        self.acc(f).refused += 1;
    }

    pub(super) fn dropped(&mut self, id: Id) {
        if let Some(a) = self.ids.get_mut(&key(id)) {
            a.dropped += 1;
        }
    }

    pub(super) fn delivered(&mut self, f: &Frame, queued: u64, start: u64, end: u64) {
        let a = self.acc(f);
        let r = end.saturating_sub(queued);
        a.delivered += 1;
        a.sum_ns += u128::from(r);
        a.max_ns = a.max_ns.max(r);
        a.max_queueing_ns = a.max_queueing_ns.max(start.saturating_sub(queued));
        if a.samples.len() < MAX_SAMPLES_PER_ID {
            a.samples.push(r);
        }
    }

    pub(super) fn state_change(
        &mut self,
        t: u64,
        node: u16,
        state: ErrorState,
        tec: u16,
        rec: u16,
    ) {
        if self.states.len() < MAX_STATE_CHANGES {
            self.states.push(StateChange {
                t_ns: t,
                node,
                state,
                tec,
                rec,
            });
        }
    }

    pub fn state_changes(&self) -> &[StateChange] {
        &self.states
    }

    /// (T, J) estimated from the queue entries of an ID seen at least 3 times.
    fn period_jitter(a: &IdAcc) -> Option<(u64, u64)> {
        if a.queued < 3 || a.last_q <= a.first_q {
            return None;
        }
        let t = (a.last_q - a.first_q) / (a.queued - 1);
        (t > 0).then(|| (t, t.saturating_sub(a.min_gap)))
    }

    /// Per-ID statistics, in arbitration order of the IDs (standard before extended).
    pub fn id_stats(&self) -> Vec<IdStats> {
        let accs: Vec<(&(bool, u32), &IdAcc)> = self.ids.iter().collect();
        let streams: Vec<(usize, RtaMessage)> = accs
            .iter()
            .enumerate()
            .filter_map(|(i, (_, a))| {
                let (t, j) = Self::period_jitter(a)?;
                Some((
                    i,
                    RtaMessage {
                        key: a.template.arbitration_key(),
                        c_ns: self.timing.frame_ns(worst_case_bits(&a.template)),
                        t_ns: t,
                        j_ns: j.min(t.saturating_mul(16)),
                    },
                ))
            })
            .collect();
        let msgs: Vec<RtaMessage> = streams.iter().map(|(_, m)| *m).collect();
        let limit = msgs
            .iter()
            .map(|m| m.t_ns)
            .max()
            .unwrap_or(0)
            .saturating_mul(64)
            .max(1_000_000_000);
        let eof = self.timing.nominal_ns(3);
        let bounds: Vec<Option<u64>> = response_times(&msgs, self.timing.nominal_ns(1), limit)
            .map(|res| res.iter().map(|r| r.r_ns.map(|r| r - eof)).collect())
            .unwrap_or_else(|_| vec![None; msgs.len()]);
        accs.iter()
            .enumerate()
            .map(|(i, ((ext, id), a))| {
                let mut s = a.samples.clone();
                s.sort_unstable();
                let at = streams.iter().position(|(j, _)| *j == i);
                let bound = at.and_then(|k| bounds[k]);
                let us = |v: u64| v as f64 / 1e3;
                let seen = a.delivered > 0;
                IdStats {
                    id: if *ext {
                        format!("{id:#010x}")
                    } else {
                        format!("{id:#x}")
                    },
                    name: String::new(),
                    delivered: a.delivered,
                    dropped: a.dropped,
                    refused: a.refused,
                    mean_us: seen.then(|| a.sum_ns as f64 / a.delivered as f64 / 1e3),
                    p99_us: percentile(&s, 0.99).map(|v| v / 1e3),
                    max_us: seen.then(|| us(a.max_ns)),
                    max_queueing_us: seen.then(|| us(a.max_queueing_ns)),
                    bound_us: bound.map(us),
                    within_bound: bound.filter(|_| seen).map(|b| a.max_ns <= b),
                    period_us: at.map(|k| us(streams[k].1.t_ns)),
                    jitter_us: at.map(|k| us(streams[k].1.j_ns)),
                }
            })
            .collect()
    }

    /// The whole summary at bus time `now`.
    pub fn summary(&self, bus: &Bus, spec: &BusSpec, now: u64) -> LiveSummary {
        let st = bus.stats();
        let nodes = (0..bus.node_count())
            .map(|i| {
                let id = NodeId(i as u16);
                let c = bus.counters(id).unwrap_or_default();
                NodeSummary {
                    node: i as u16,
                    role: self.roles.get(i).cloned().unwrap_or_default(),
                    state: c.state(),
                    tec: c.tec,
                    rec: c.rec,
                    stats: bus.node_stats(id).unwrap_or_default(),
                }
            })
            .collect();
        LiveSummary {
            bitrate: spec.bitrate,
            data_bitrate: spec.data_bitrate,
            duration_s: now as f64 * 1e-9,
            frames: st.frames,
            error_frames: st.error_frames,
            load: if now > 0 {
                st.busy_ns as f64 / now as f64
            } else {
                0.0
            },
            bound_applies: self.bound_applies,
            bound_note: self.bound_note.clone(),
            ids: self.id_stats(),
            nodes,
            state_changes: self.states.clone(),
        }
    }
}

/// The bus side of a live run (`--stats-json`): the simulator's `bus.json` fields.
#[derive(Debug, Clone, Serialize)]
pub struct LiveSummary {
    pub bitrate: u32,
    pub data_bitrate: Option<u32>,
    pub duration_s: f64,
    pub frames: u64,
    pub error_frames: u64,
    /// Busy time / duration (frames with intermission, error frames).
    pub load: f64,
    pub bound_applies: bool,
    pub bound_note: String,
    pub ids: Vec<IdStats>,
    pub nodes: Vec<NodeSummary>,
    pub state_changes: Vec<StateChange>,
}

impl LiveSummary {
    /// The text printed at stop.
    pub fn text(&self) -> String {
        let o = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        let mut s = format!(
            "bus: {} bit/s{}, {:.2} s, {} frames, {} error frames, load {:.1} %\n",
            self.bitrate,
            self.data_bitrate
                .map_or(String::new(), |d| format!(" (data {d} bit/s)")),
            self.duration_s,
            self.frames,
            self.error_frames,
            self.load * 100.0
        );
        s += &format!("bound: {}\n", self.bound_note);
        s += "id          delivered dropped refused  mean_us   p99_us   max_us bound_us\n";
        for i in &self.ids {
            s += &format!(
                "{:<11} {:>9} {:>7} {:>7} {:>8} {:>8} {:>8} {:>8}\n",
                i.id,
                i.delivered,
                i.dropped,
                i.refused,
                o(i.mean_us),
                o(i.p99_us),
                o(i.max_us),
                o(i.bound_us)
            );
        }
        for n in &self.nodes {
            s += &format!(
                "node {} {}: {:?} TEC {} REC {}, queued {} sent {} tx_errors {} rx_errors {} \
                 queue_full {} bus_off_drops {} bus_offs {}\n",
                n.node,
                n.role,
                n.state,
                n.tec,
                n.rec,
                n.stats.queued,
                n.stats.sent,
                n.stats.tx_errors,
                n.stats.rx_errors,
                n.stats.queue_full,
                n.stats.bus_off_drops,
                n.stats.bus_offs
            );
        }
        s
    }
}
