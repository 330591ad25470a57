//! The pure core of one forwarding direction: rule matching, loss and delay
//! decisions (per frame or per sample), the release queue, measured delays,
//! counters and delay reports. No sockets and no clocks: the caller passes
//! every time in, so the logic is tested on the host (tests/gateway_*.rs).
//!
//! Times: `t_rx_ns` / `t_tx_ns` are CLOCK_REALTIME ns (kernel RX stamp, time
//! of the egress write); queue times are CLOCK_MONOTONIC ns (the timer clock).

use super::stats::{DirCounters, Histogram};
use crate::can::packet::CommandPacket;
use crate::can::{DelayReport, Direction, FrameKind, IdMap, Message, WireError, WireFrame};
use crate::config::daemon::{Direction as RuleDir, GatewayRule, Granularity};
use crate::net::{
    Link, LinkSpec, NetError, OrderPolicy, QueueFull, ReleaseQueue, Released, delay_to_ns,
};
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;

/// Everything one direction needs to be built.
#[derive(Debug, Clone)]
pub struct ShaperConfig {
    pub direction: Direction,
    /// Link for frames no rule matches.
    pub default_link: LinkSpec,
    /// Config key of the default link in errors (`network.sc`) and its random
    /// stream name (`sc`, as in the simulator, so both draw the same numbers).
    pub default_key: String,
    pub default_stream: String,
    /// Rules in precedence order (first match wins), each with a label that
    /// names it in errors, summaries and its random stream (`{label}.ab`).
    pub rules: Vec<(String, GatewayRule)>,
    pub seed: u64,
    pub granularity: Granularity,
    pub order: OrderPolicy,
    /// ID block of the loop, to read sequence counters and address reports.
    pub ids: IdMap,
    /// Produce delay reports for control frames.
    pub reports: bool,
    pub queue_capacity: usize,
    /// Sent later than scheduled by more than this (ns) = late.
    pub late_threshold_ns: u64,
}

/// A frame waiting in the release queue.
#[derive(Debug, Clone, Copy)]
pub struct Pending {
    pub frame: WireFrame,
    /// Kernel RX timestamp on ingress, CLOCK_REALTIME ns.
    pub t_rx_ns: i64,
    /// Delay the model asked for (ns).
    pub requested_ns: u64,
    /// Index of the lane (rule) that decided it.
    pub lane: usize,
    /// Kind and sequence counter, for protocol control frames that decoded.
    pub control: Option<(FrameKind, u8)>,
}

/// What happened to a frame on ingress.
#[derive(Debug)]
pub enum Ingress {
    /// Queued; `release` is its scheduled release time (monotonic ns).
    Queued { release: u64, lane: usize },
    /// Lost by the loss model.
    Dropped {
        lane: usize,
        report: Option<DelayReport>,
    },
    /// The release queue was full.
    Overflow {
        lane: usize,
        report: Option<DelayReport>,
    },
    /// The delay model failed (an exhausted trace); the frame is dropped.
    ModelError {
        lane: usize,
        error: NetError,
        report: Option<DelayReport>,
    },
}

/// Result of [`Shaper::sent`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    /// Egress write time − ingress kernel RX time (ns).
    pub measured_ns: i64,
    /// `measured − scheduled` (ns): how late the gateway sent it.
    pub lateness_ns: i64,
    pub late: bool,
    pub report: Option<DelayReport>,
}

/// Per-lane counters (for the final summary and the stats JSON).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LaneCounts {
    pub matched: u64,
    pub forwarded: u64,
    pub dropped: u64,
}

#[derive(Debug)]
struct Lane {
    label: String,
    id: u32,
    mask: u32,
    link: Link,
    /// Per-sample mode: (group, seq, lost, delay) of the last sample seen.
    cache: Option<(u8, u8, bool, Result<u64, ()>)>,
    counts: LaneCounts,
}

/// One direction's forwarding logic.
#[derive(Debug)]
pub struct Shaper {
    direction: Direction,
    lanes: Vec<Lane>,
    granularity: Granularity,
    ids: IdMap,
    reports: bool,
    report_seq: u8,
    late_threshold_ns: u64,
    queue: ReleaseQueue<Pending>,
    counters: Arc<DirCounters>,
    delays: Histogram,
    lateness: Histogram,
    lateness_min_ns: i64,
    wakeups: Histogram,
}

fn dir_suffix(d: Direction) -> &'static str {
    match d {
        Direction::AtoB => "ab",
        Direction::BtoA => "ba",
    }
}

fn applies(rule: RuleDir, d: Direction) -> bool {
    matches!(
        (rule, d),
        (RuleDir::Both, _) | (RuleDir::AToB, Direction::AtoB) | (RuleDir::BToA, Direction::BtoA)
    )
}

/// Sequence-counter group of a control frame: packets of one sample share it.
fn group(kind: FrameKind) -> u8 {
    match kind {
        FrameKind::Sensor(_) | FrameKind::SensorFd => 0,
        FrameKind::Command(_) => 1,
        _ => 2,
    }
}

/// Queue key: raw ID with the EFF flag, so 11- and 29-bit IDs never share FIFO order.
fn queue_key(f: &WireFrame) -> u32 {
    f.raw_id() | if f.is_extended() { 0x8000_0000 } else { 0 }
}

/// Classification of a frame by the protocol codec.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameClass {
    /// A control frame of the loop (kind, sequence counter).
    Control(FrameKind, u8),
    /// A valid non-control frame of the loop (status, delay report).
    Other(FrameKind),
    /// In the loop's ID block but not decodable.
    Malformed(WireError),
    /// Outside the loop's ID block (or a reserved offset).
    Foreign,
    Remote,
}

/// Classify a received frame (never panics).
pub fn classify(frame: &WireFrame, ids: &IdMap) -> FrameClass {
    if frame.rtr {
        return FrameClass::Remote;
    }
    match Message::decode_frame(frame, ids) {
        Ok(m) => {
            let kind = m.kind();
            let seq = match m {
                Message::Sync(s) => s.counter,
                Message::Command(c) => c.seq,
                Message::Sensor(s) => s.seq,
                Message::SensorFd(s) => s.seq,
                Message::DelayReport(_) | Message::Status(_) => return FrameClass::Other(kind),
            };
            FrameClass::Control(kind, seq)
        }
        Err(WireError::UnknownId { .. }) => FrameClass::Foreign,
        // A CAN FD frame on a COMMAND ID may be a packetized command
        // (`[packetized]`, can::packet): a command like any other.
        Err(e) => match CommandPacket::decode(frame, ids) {
            Ok(p) => FrameClass::Control(FrameKind::Command(p.index), p.seq),
            _ => FrameClass::Malformed(e),
        },
    }
}

impl Shaper {
    /// Build the models of every lane. Errors name the rule or link key.
    pub fn new(cfg: &ShaperConfig, counters: Arc<DirCounters>) -> Result<Self, NetError> {
        let suffix = dir_suffix(cfg.direction);
        let mut lanes = Vec::new();
        for (label, r) in &cfg.rules {
            if !applies(r.direction, cfg.direction) {
                continue;
            }
            let link = r.link.build(
                cfg.seed,
                &format!("{label}.{suffix}"),
                &format!("{label}.link"),
            )?;
            lanes.push(Lane {
                label: label.clone(),
                id: r.id,
                mask: r.mask,
                link,
                cache: None,
                counts: LaneCounts::default(),
            });
        }
        let link = cfg
            .default_link
            .build(cfg.seed, &cfg.default_stream, &cfg.default_key)?;
        lanes.push(Lane {
            label: cfg.default_key.clone(),
            id: 0,
            mask: 0,
            link,
            cache: None,
            counts: LaneCounts::default(),
        });
        Ok(Shaper {
            direction: cfg.direction,
            lanes,
            granularity: cfg.granularity,
            ids: cfg.ids,
            reports: cfg.reports,
            report_seq: 0,
            late_threshold_ns: cfg.late_threshold_ns,
            queue: ReleaseQueue::new(cfg.queue_capacity, cfg.order),
            counters,
            delays: Histogram::new(),
            lateness: Histogram::new(),
            lateness_min_ns: i64::MAX,
            wakeups: Histogram::new(),
        })
    }

    pub fn direction(&self) -> Direction {
        self.direction
    }

    /// Lane (rule) of a raw CAN ID: the first matching rule, else the default lane (last).
    pub fn lane_of(&self, raw_id: u32) -> usize {
        let last = self.lanes.len() - 1;
        self.lanes[..last]
            .iter()
            .position(|l| raw_id & l.mask == l.id & l.mask)
            .unwrap_or(last)
    }

    /// Label of a lane (`gateway.rules[0]`, `--rule #1`, `network.sc` ...).
    pub fn lane_label(&self, lane: usize) -> &str {
        self.lanes.get(lane).map_or("?", |l| l.label.as_str())
    }

    pub fn lanes(&self) -> usize {
        self.lanes.len()
    }

    /// (label, counts) of every lane, rules first, the default lane last.
    pub fn lane_counts(&self) -> Vec<(String, LaneCounts)> {
        self.lanes
            .iter()
            .map(|l| (l.label.clone(), l.counts))
            .collect()
    }

    fn next_report_seq(&mut self) -> u8 {
        let s = self.report_seq;
        self.report_seq = s.wrapping_add(1);
        s
    }

    fn drops(&self) -> u16 {
        let c = &self.counters;
        let d = c.dropped_model.load(Relaxed)
            + c.dropped_overflow.load(Relaxed)
            + c.dropped_model_error.load(Relaxed)
            + c.tx_errors.load(Relaxed);
        d as u16
    }

    fn drop_report(&mut self, control: Option<(FrameKind, u8)>) -> Option<DelayReport> {
        let (frame, frame_seq) = control.filter(|_| self.reports)?;
        Some(DelayReport {
            seq: self.next_report_seq(),
            frame,
            direction: self.direction,
            frame_seq,
            delay_us: None,
            drops: self.drops(),
        })
    }

    /// Decide the fate of a frame received at `t_rx_ns` (realtime) = `t_rx_mono` (monotonic).
    pub fn ingress(&mut self, frame: WireFrame, t_rx_ns: i64, t_rx_mono: u64) -> Ingress {
        let c = Arc::clone(&self.counters);
        c.received.fetch_add(1, Relaxed);
        let class = classify(&frame, &self.ids);
        let control = match class {
            FrameClass::Control(k, s) => Some((k, s)),
            FrameClass::Other(_) => None,
            FrameClass::Malformed(_) => {
                c.malformed.fetch_add(1, Relaxed);
                None
            }
            FrameClass::Foreign => {
                c.foreign.fetch_add(1, Relaxed);
                None
            }
            FrameClass::Remote => {
                c.remote.fetch_add(1, Relaxed);
                None
            }
        };
        let lane_ix = self.lane_of(frame.raw_id());
        let per_sample = self.granularity == Granularity::Sample;
        let lane = &mut self.lanes[lane_ix];
        lane.counts.matched += 1;
        // One loss draw and one delay draw per decision, always both, so the
        // streams stay aligned with the number of decisions whatever is lost.
        let key = control.filter(|_| per_sample).map(|(k, s)| (group(k), s));
        let (lost, delay) = match (key, lane.cache) {
            (Some((g, s)), Some((cg, cs, lost, delay))) if g == cg && s == cs => (lost, delay),
            _ => {
                let lost = lane.link.loss.next_lost();
                let delay = lane.link.delay.next_delay();
                let delay_ns = match delay {
                    Ok(d) => delay_to_ns(d).ok_or(()),
                    Err(e) => {
                        if let Some((g, s)) = key {
                            lane.cache = Some((g, s, lost, Err(())));
                        }
                        lane.counts.dropped += 1;
                        c.dropped_model_error.fetch_add(1, Relaxed);
                        let report = self.drop_report(control);
                        return Ingress::ModelError {
                            lane: lane_ix,
                            error: e,
                            report,
                        };
                    }
                };
                if let Some((g, s)) = key {
                    lane.cache = Some((g, s, lost, delay_ns));
                }
                (lost, delay_ns)
            }
        };
        if lost {
            lane.counts.dropped += 1;
            c.dropped_model.fetch_add(1, Relaxed);
            let report = self.drop_report(control);
            return Ingress::Dropped {
                lane: lane_ix,
                report,
            };
        }
        let Ok(delay_ns) = delay else {
            lane.counts.dropped += 1;
            c.dropped_model_error.fetch_add(1, Relaxed);
            let error = NetError::Invalid {
                key: format!("{}.delay", lane.label),
                value: "a drawn delay".into(),
                allowed: "a finite delay in 0 ..= 1.8e10 s".into(),
            };
            let report = self.drop_report(control);
            return Ingress::ModelError {
                lane: lane_ix,
                error,
                report,
            };
        };
        let item = Pending {
            frame,
            t_rx_ns,
            requested_ns: delay_ns,
            lane: lane_ix,
            control,
        };
        match self
            .queue
            .push(queue_key(&frame), t_rx_mono, delay_ns, item)
        {
            Ok(release) => {
                if release > t_rx_mono.saturating_add(delay_ns) {
                    c.fifo_held.fetch_add(1, Relaxed);
                }
                Ingress::Queued {
                    release,
                    lane: lane_ix,
                }
            }
            Err(QueueFull { .. }) => {
                self.lanes[lane_ix].counts.dropped += 1;
                c.dropped_overflow.fetch_add(1, Relaxed);
                let report = self.drop_report(control);
                Ingress::Overflow {
                    lane: lane_ix,
                    report,
                }
            }
        }
    }

    /// Earliest scheduled release (monotonic ns), if any frame waits.
    pub fn next_release(&self) -> Option<u64> {
        self.queue.next_release_time()
    }

    /// The next frame due at `now` (monotonic ns), earliest first.
    pub fn pop_due(&mut self, now: u64) -> Option<Released<Pending>> {
        self.queue.pop_due(now)
    }

    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Record that `r` was written to the egress interface at `t_tx_ns` (realtime).
    pub fn sent(&mut self, r: &Released<Pending>, t_tx_ns: i64) -> Sent {
        let c = &self.counters;
        let measured = t_tx_ns - r.item.t_rx_ns;
        let scheduled = r.release.saturating_sub(r.arrival) as i64;
        let lateness = measured - scheduled;
        let late = lateness > self.late_threshold_ns as i64;
        c.forwarded.fetch_add(1, Relaxed);
        c.delay_sum_ns.fetch_add(measured.max(0) as u64, Relaxed);
        c.delay_max_ns.fetch_max(measured.max(0) as u64, Relaxed);
        if late {
            c.late.fetch_add(1, Relaxed);
        }
        self.delays.record(measured.max(0) as u64);
        self.lateness.record(lateness.max(0) as u64);
        self.lateness_min_ns = self.lateness_min_ns.min(lateness);
        if let Some(l) = self.lanes.get_mut(r.item.lane) {
            l.counts.forwarded += 1;
        }
        let report = match r.item.control.filter(|_| self.reports) {
            Some((frame, frame_seq)) => {
                let us = ((measured.max(0) + 500) / 1000).min(i64::from(DelayReport::MAX_DELAY_US))
                    as u32;
                Some(DelayReport {
                    seq: self.next_report_seq(),
                    frame,
                    direction: self.direction,
                    frame_seq,
                    delay_us: Some(us),
                    drops: self.drops(),
                })
            }
            None => None,
        };
        Sent {
            measured_ns: measured,
            lateness_ns: lateness,
            late,
            report,
        }
    }

    /// Record that `r` could not be sent; returns the drop report, if any.
    pub fn send_failed(&mut self, r: &Released<Pending>) -> Option<DelayReport> {
        self.counters.tx_errors.fetch_add(1, Relaxed);
        if let Some(l) = self.lanes.get_mut(r.item.lane) {
            l.counts.dropped += 1;
        }
        self.drop_report(r.item.control)
    }

    /// Discard everything still queued (at stop); returns how many.
    pub fn discard_pending(&mut self) -> usize {
        let mut n = 0;
        while self.queue.pop_due(u64::MAX).is_some() {
            n += 1;
        }
        self.counters.pending_at_stop.fetch_add(n as u64, Relaxed);
        n
    }

    /// Histogram of measured delays (ns).
    pub fn delays(&self) -> &Histogram {
        &self.delays
    }

    /// Histogram of `measured − scheduled` (ns, negatives recorded as 0).
    pub fn lateness(&self) -> &Histogram {
        &self.lateness
    }

    /// Smallest `measured − scheduled` seen (ns; negative when the RX stamp →
    /// monotonic conversion put the release slightly early). None before any send.
    pub fn lateness_min_ns(&self) -> Option<i64> {
        (self.lateness_min_ns != i64::MAX).then_some(self.lateness_min_ns)
    }

    /// Record one release-timer wake-up latency (ns), measured by the I/O loop.
    pub fn record_wakeup(&mut self, ns: u64) {
        self.wakeups.record(ns);
    }

    /// Histogram of release-timer wake-up latencies (ns).
    pub fn wakeups(&self) -> &Histogram {
        &self.wakeups
    }

    pub fn counters(&self) -> &Arc<DirCounters> {
        &self.counters
    }
}
