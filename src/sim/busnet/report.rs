//! What a bus run reports: one record per frame (frames.csv), per-ID response-time
//! statistics beside the Davis et al. (2007) bound of the same frame set, bus load.

use std::collections::BTreeMap;
use std::io::Write;

use serde::Serialize;

use crate::net::canbus::rta::{RtaMessage, response_times};
use crate::net::canbus::timing::worst_case_bits;
use crate::net::canbus::{BitTiming, Frame, IdStats, Release, SourceSpec};

/// Which frame of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameRole {
    Sensor,
    Command,
    Background,
}

/// How a frame left the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Delivered,
    /// Dropped from its queue (bus-off, a full queue for a background frame, one-shot).
    Dropped,
    /// Refused at submission (node bus-off, queue full): never queued.
    Refused,
}

/// One frame of a bus run. Times in ns of virtual time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FrameRecord {
    pub role: FrameRole,
    /// Loop index (None for background frames).
    pub loop_index: Option<u16>,
    /// Period k (background: instance number).
    pub k: u64,
    /// Packet (sensor component) index.
    pub packet: u8,
    pub id: u32,
    pub extended: bool,
    pub dlc: u8,
    pub node: u16,
    pub queued_ns: u64,
    /// SOF of the successful transmission.
    pub start_ns: Option<u64>,
    /// End of EOF (delivered), or the drop / refusal instant.
    pub end_ns: u64,
    /// Transmissions (1 + error frames met).
    pub attempts: u32,
    pub outcome: Outcome,
}

impl FrameRecord {
    /// Queueing time start − queued (delivered frames); 0 for a frame queued within the
    /// SOF bit of its own transmission (it still takes part in that arbitration).
    pub fn queueing_ns(&self) -> Option<u64> {
        self.start_ns.map(|s| s.saturating_sub(self.queued_ns))
    }
    /// Wire time end of EOF − SOF (delivered frames; retransmissions not included).
    pub fn wire_ns(&self) -> Option<u64> {
        self.start_ns.map(|s| self.end_ns - s)
    }
    /// Response time end of EOF − queued (delivered frames).
    pub fn response_ns(&self) -> Option<u64> {
        (self.outcome == Outcome::Delivered).then(|| self.end_ns - self.queued_ns)
    }
}

/// frames.csv header.
pub const FRAMES_HEADER: &str = "role,loop,k,packet,id,dlc,node,queued_ns,start_ns,end_ns,queueing_us,wire_us,response_us,attempts,outcome";

/// Write the frame records as CSV (one line per frame, in order of their end).
pub fn write_frames<W: Write>(mut w: W, frames: &[FrameRecord]) -> std::io::Result<()> {
    writeln!(w, "{FRAMES_HEADER}")?;
    let us = |v: Option<u64>| v.map_or("NaN".to_string(), |v| format!("{:.3}", v as f64 / 1e3));
    for f in frames {
        let role = match f.role {
            FrameRole::Sensor => "sensor",
            FrameRole::Command => "command",
            FrameRole::Background => "background",
        };
        let outcome = match f.outcome {
            Outcome::Delivered => "delivered",
            Outcome::Dropped => "dropped",
            Outcome::Refused => "refused",
        };
        writeln!(
            w,
            "{role},{},{},{},{:#x},{},{},{},{},{},{},{},{},{},{outcome}",
            f.loop_index.map_or("-".to_string(), |l| l.to_string()),
            f.k,
            f.packet,
            f.id,
            f.dlc,
            f.node,
            f.queued_ns,
            f.start_ns.map_or("NaN".to_string(), |v| v.to_string()),
            f.end_ns,
            us(f.queueing_ns()),
            us(f.wire_ns()),
            us(f.response_ns()),
            f.attempts,
        )?;
    }
    w.flush()
}

/// A stream of frames of one ID for the analysis: its template frame (worst-case length
/// from its ID, format and DLC), period or minimum gap, jitter.
#[derive(Debug, Clone)]
pub struct Stream {
    pub name: String,
    pub frame: Frame,
    pub t_ns: u64,
    pub j_ns: u64,
    /// Jitter = the response bound of this stream index + `j_extra_ns` (a command is
    /// queued when its sample's last frame arrived, plus the compute time).
    pub jitter_from: Option<(usize, u64)>,
}

impl Stream {
    /// The stream of a background source (sporadic: its minimum gap).
    pub fn of_source(name: String, s: &SourceSpec, frame: Frame) -> Stream {
        let (t_ns, j_ns) = match s.release {
            Release::Periodic {
                period_ns,
                jitter_ns,
                ..
            } => (period_ns, jitter_ns),
            Release::Sporadic { min_gap_ns, .. } => (min_gap_ns, 0),
        };
        Stream {
            name,
            frame,
            t_ns,
            j_ns,
            jitter_from: None,
        }
    }
}

/// Bounds (ns, to the end of EOF) per stream: the revised analysis of Davis, Burns, Bril &
/// Lukkien (2007), iterated over the commands' jitter (holistic: a command's jitter is its
/// sample's response bound plus the compute time) until nothing changes.
pub fn stream_bounds(streams: &[Stream], timing: &BitTiming) -> Vec<Option<u64>> {
    let bit = timing.nominal_ns(1);
    let limit = streams
        .iter()
        .map(|s| s.t_ns)
        .max()
        .unwrap_or(0)
        .saturating_mul(64)
        .max(1_000_000_000);
    let mut jitter: Vec<u64> = streams.iter().map(|s| s.j_ns).collect();
    let mut out = vec![None; streams.len()];
    for _ in 0..32 {
        let msgs: Vec<RtaMessage> = streams
            .iter()
            .zip(&jitter)
            .map(|(s, j)| RtaMessage {
                key: s.frame.arbitration_key(),
                c_ns: timing.frame_ns(worst_case_bits(&s.frame)),
                t_ns: s.t_ns,
                j_ns: *j,
            })
            .collect();
        let Ok(res) = response_times(&msgs, bit, limit) else {
            return vec![None; streams.len()];
        };
        let eof = timing.nominal_ns(3);
        out = res.iter().map(|r| r.r_ns.map(|r| r - eof)).collect();
        let mut changed = false;
        for (i, s) in streams.iter().enumerate() {
            if let Some((from, extra)) = s.jitter_from {
                let j = res[from]
                    .r_ns
                    .map_or(s.t_ns, |r| (r - eof + extra).min(s.t_ns * 16));
                if j != jitter[i] {
                    jitter[i] = j;
                    changed = true;
                }
            }
        }
        if !changed {
            break;
        }
    }
    out
}

/// Worst-case utilisation Σ C/T of the streams.
pub fn worst_case_utilisation(streams: &[Stream], timing: &BitTiming) -> f64 {
    streams
        .iter()
        .map(|s| timing.frame_ns(worst_case_bits(&s.frame)) as f64 / s.t_ns as f64)
        .sum()
}

fn percentile(sorted: &[u64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let i = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    Some(sorted[i] as f64)
}

/// Per-ID statistics of `frames`, named and bounded by `streams` where an ID has one.
pub fn id_stats(
    frames: &[FrameRecord],
    streams: &[Stream],
    bounds: &[Option<u64>],
) -> Vec<IdStats> {
    let mut by: BTreeMap<(bool, u32), Vec<&FrameRecord>> = BTreeMap::new();
    for f in frames {
        by.entry((f.extended, f.id)).or_default().push(f);
    }
    by.into_iter()
        .map(|((ext, id), fs)| {
            let mut r: Vec<u64> = fs.iter().filter_map(|f| f.response_ns()).collect();
            r.sort_unstable();
            let q = fs.iter().filter_map(|f| f.queueing_ns()).max();
            let stream = streams
                .iter()
                .position(|s| s.frame.id().raw() == id && s.frame.id().is_extended() == ext);
            let bound = stream.and_then(|i| bounds[i]);
            let max = r.last().copied();
            IdStats {
                id: format!("{id:#x}"),
                name: stream.map_or_else(String::new, |i| streams[i].name.clone()),
                delivered: r.len() as u64,
                dropped: fs.iter().filter(|f| f.outcome == Outcome::Dropped).count() as u64,
                refused: fs.iter().filter(|f| f.outcome == Outcome::Refused).count() as u64,
                mean_us: (!r.is_empty())
                    .then(|| r.iter().map(|v| *v as f64).sum::<f64>() / r.len() as f64 / 1e3),
                p99_us: percentile(&r, 0.99).map(|v| v / 1e3),
                max_us: max.map(|v| v as f64 / 1e3),
                max_queueing_us: q.map(|v| v as f64 / 1e3),
                bound_us: bound.map(|b| b as f64 / 1e3),
                within_bound: bound.zip(max).map(|(b, m)| m <= b),
                period_us: None,
                jitter_us: None,
            }
        })
        .collect()
}
