//! One loop of a bus run: the sampler, controller and actuator of [`crate::sim::engine`]
//! with the same `closedloop` parts, but frames on the bus instead of drawn delays.
//!
//! Per period k (the engine's rules, with arrivals from the bus):
//!
//! 1. at t_k = k·h the plant samples x(t_k) and submits the sample's frames with the loop's
//!    IDs (one classic SENSOR frame per component, or one SENSOR_FD frame with `can.fd`),
//!    carrying the true state as f32, the counter k mod 256 and the µs stamp;
//! 2. the controller steps when every frame of the sample is delivered or dropped (at the
//!    last one's instant); frames still queued at t_k + h are late (with `late_policy =
//!    "lost"` lost then, with `deliver-late` waited for up to 16 h); a sample with no frame
//!    delivered is noticed at t_k + h. The law gets τsc = last delivery − t_k;
//! 3. the command is submitted `sim.compute_time` later; its delivery is the actuation
//!    instant (τca = delivery − send), a refused or dropped command, or one still queued at
//!    t_k + h under `late_policy = "lost"`, is lost (the compensator holds); a command
//!    delivered after its loss was decided is ignored (counted).

use crate::can::frame::stamp_us;
use crate::can::ids::IdMap;
use crate::can::{CommandFrame, SensorFdFrame, SensorFrame};
use crate::closedloop::{Design, LoopParts, PlantPhysics, ReferenceGen, TraceRow, TrackingLaw};
use crate::config::{LatePolicy, LoopConfig};
use crate::control::actuator::ActuatorCompensator;
use crate::control::law::Observation;
use crate::control::model::MAX_STATES;
use crate::net::canbus::{Frame, NodeId};
use crate::sim::RunStats;

/// Counters of one loop's frames on the bus.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LoopBusStats {
    pub sensor_frames: u64,
    /// Sensor frames refused at submission (node bus-off, queue full).
    pub sensor_refused: u64,
    /// Sensor frames dropped from the queue (bus-off).
    pub sensor_dropped: u64,
    pub commands: u64,
    pub commands_refused: u64,
    pub commands_dropped: u64,
    /// Frames delivered after the controller or actuator had given them up.
    pub delivered_too_late: u64,
}

#[derive(Clone, Copy)]
struct Sample {
    /// Law input (error state).
    e: [f64; MAX_STATES],
    frames: u8,
    pending: u8,
    lost: [bool; MAX_STATES],
    delivered: [bool; MAX_STATES],
    /// Last delivery, s (NaN: none).
    last: f64,
    stepped: bool,
    /// Decided late (pending frames counted lost).
    given_up: bool,
}

#[derive(Clone, Copy, PartialEq)]
enum CmdState {
    None,
    Scheduled,
    Pending,
    Done,
}

#[derive(Clone, Copy)]
struct Cmd {
    u: f64,
    t_send: f64,
    state: CmdState,
}

/// What a sample's resolution asks the driver to do.
pub(super) enum Next {
    Nothing,
    /// Step the controller now.
    Step,
}

pub(super) struct LoopSim {
    pub(super) cfg: LoopConfig,
    pub(super) design: Design,
    pub(super) n: usize,
    pub(super) h: f64,
    pub(super) periods: u64,
    pub(super) map: IdMap,
    pub(super) base_id: u32,
    pub(super) plant: NodeId,
    pub(super) ctrl: NodeId,
    packets: usize,
    fd: bool,
    late_lost: bool,
    compute_time: f64,
    c: [f64; MAX_STATES],
    law: TrackingLaw,
    act: Box<dyn ActuatorCompensator>,
    phys: PlantPhysics,
    reference: ReferenceGen,
    t: f64,
    x: [f64; MAX_STATES],
    xs: [f64; MAX_STATES],
    u_a: f64,
    pub(super) rows: Vec<TraceRow>,
    samples: Vec<Sample>,
    cmds: Vec<Cmd>,
    created: u64,
    last_used: Option<u64>,
    last_applied: Option<u64>,
    tau_ca_known: f64,
    tau_sc_known: f64,
    pub(super) stats: RunStats,
    pub(super) bus: LoopBusStats,
    diverge_limit: f64,
}

impl LoopSim {
    /// Build loop `cfg` at `base_id`; `nominal` gives the idle-bus delivery time (s) of a
    /// list of frames (the first τsc/τca estimates, as the engine starts from the mean).
    pub(super) fn new(
        cfg: &LoopConfig,
        base_id: u32,
        plant: NodeId,
        ctrl: NodeId,
        base: Option<&std::path::Path>,
        nominal: &dyn Fn(&[Frame]) -> f64,
    ) -> anyhow::Result<LoopSim> {
        let design = Design::new(cfg)?;
        let n = design.plant.n();
        let h = cfg.timing.h;
        let LoopParts {
            law,
            act,
            phys,
            reference,
            c,
        } = LoopParts::new(cfg, &design, base)?;
        let fd = cfg.can.fd;
        let packets = cfg.network.packets;
        let frames = if fd { 1 } else { n };
        if packets != 1 && packets != frames {
            anyhow::bail!(
                "network.packets = {packets}: on the bus a sample is {frames} frame(s) ({}), so packets must be 1 or {frames}",
                if fd {
                    "one SENSOR_FD frame"
                } else {
                    "one classic SENSOR frame per state"
                }
            );
        }
        let map = IdMap::new(base_id).map_err(|e| anyhow::anyhow!("base ID {base_id:#x}: {e}"))?;
        let periods = cfg.periods() as u64;
        let scale = cfg.plant.x0.iter().fold(1.0f64, |a, v| a.max(v.abs())) * 1e12;
        let mut sim = LoopSim {
            cfg: cfg.clone(),
            n,
            h,
            periods,
            map,
            base_id,
            plant,
            ctrl,
            packets,
            fd,
            late_lost: cfg.sim.late_policy == LatePolicy::Lost,
            compute_time: cfg.sim.compute_time,
            c,
            law,
            act,
            x: phys.initial_state(&cfg.plant.x0),
            phys,
            reference,
            t: 0.0,
            xs: [0.0; MAX_STATES],
            u_a: 0.0,
            rows: Vec::with_capacity(periods as usize),
            samples: Vec::with_capacity(periods as usize),
            cmds: Vec::with_capacity(periods as usize),
            created: 0,
            last_used: None,
            last_applied: None,
            tau_ca_known: 0.0,
            tau_sc_known: 0.0,
            stats: RunStats::default(),
            bus: LoopBusStats::default(),
            diverge_limit: scale.max(1e12),
            design,
        };
        let zero = [0.0; MAX_STATES];
        let sensor = sim.sample_frames(0, 0, &zero)?;
        sim.tau_sc_known = nominal(&sensor);
        sim.tau_ca_known = nominal(&[sim.command_frame_for(0, 0, 0.0)?]);
        Ok(sim)
    }

    /// The frames of a sample and a command (zero values): the frame set of the analysis.
    pub(super) fn templates(&self) -> anyhow::Result<(Vec<Frame>, Frame)> {
        Ok((
            self.sample_frames(0, 0, &[0.0; MAX_STATES])?,
            self.command_frame_for(0, 0, 0.0)?,
        ))
    }

    /// Sample time of k, s (the engine's k·h).
    pub(super) fn tk(&self, k: u64) -> f64 {
        k as f64 * self.h
    }

    /// How long the controller and actuator wait for a period's frames: h under
    /// `late_policy = "lost"`, else up to the laws' limit of 16 h.
    pub(super) fn patience(&self) -> f64 {
        if self.late_lost {
            self.h
        } else {
            crate::control::limits::max_delay(self.h)
        }
    }

    pub(super) fn diverged(&self) -> bool {
        self.stats.diverged
    }

    fn mark_diverged(&mut self) {
        if !self.stats.diverged {
            self.stats.diverged = true;
            self.stats.diverged_at = Some(self.created.saturating_sub(1));
        }
    }

    fn advance_to(&mut self, t: f64) {
        let t = t.max(self.t);
        if self
            .phys
            .advance_to(&mut self.x, &mut self.t, self.u_a, t)
            .is_err()
        {
            self.mark_diverged();
        }
    }

    fn sample_frames(
        &self,
        k: u64,
        t_ns: u64,
        x: &[f64; MAX_STATES],
    ) -> anyhow::Result<Vec<Frame>> {
        let seq = k as u8;
        let t_us = stamp_us(t_ns as i64);
        let n = self.n;
        let wire = if self.fd {
            vec![SensorFdFrame::state(seq, t_us, &x[..n]).encode(&self.map)?]
        } else {
            SensorFrame::state(seq, t_us, &x[..n])
                .map(|f| f.encode(&self.map))
                .collect::<Result<Vec<_>, _>>()?
        };
        Ok(wire
            .iter()
            .map(|w| w.to_bus_frame())
            .collect::<Result<Vec<_>, _>>()?)
    }

    fn command_frame_for(&self, k: u64, t_ns: u64, u: f64) -> anyhow::Result<Frame> {
        let w = CommandFrame {
            seq: k as u8,
            index: 0,
            sample_ref: (k & 0x0F) as u8,
            t_us: stamp_us(t_ns as i64),
            u: u as f32,
        }
        .encode(&self.map)?;
        Ok(w.to_bus_frame()?)
    }

    /// Sampling instant k (`t_ns` = t_k on the bus clock): the row, and the frames to
    /// submit (empty when the loop has diverged).
    pub(super) fn on_sample(&mut self, k: u64, t_ns: u64) -> anyhow::Result<Vec<Frame>> {
        let tk = self.tk(k);
        self.advance_to(tk);
        let n = self.n;
        self.xs = self.phys.true_state(&self.x, self.t);
        if self.xs[..n]
            .iter()
            .any(|v| !v.is_finite() || v.abs() > self.diverge_limit || v.abs() > f32::MAX as f64)
        {
            self.mark_diverged();
            return Ok(Vec::new());
        }
        let r = self.reference.at(tk);
        let d = self.phys.disturbance(tk);
        let mut row = TraceRow::sampled(k, tk, &self.xs[..n], &self.c[..n], r, d);
        row.lost_ca = true;
        let mut e = [0.0; MAX_STATES];
        for (j, v) in e.iter_mut().enumerate().take(n) {
            *v = self.law.error(j, self.xs[j], r);
        }
        let frames = self.sample_frames(k, t_ns, &self.xs)?;
        self.rows.push(row);
        self.samples.push(Sample {
            e,
            frames: frames.len() as u8,
            pending: frames.len() as u8,
            lost: [false; MAX_STATES],
            delivered: [false; MAX_STATES],
            last: f64::NAN,
            stepped: false,
            given_up: false,
        });
        self.cmds.push(Cmd {
            u: f64::NAN,
            t_send: f64::NAN,
            state: CmdState::None,
        });
        self.created = k + 1;
        self.bus.sensor_frames += frames.len() as u64;
        Ok(frames)
    }

    /// Frame `packet` of sample k was delivered (`delivered`) or lost at `t` (s).
    pub(super) fn sensor_resolved(
        &mut self,
        k: u64,
        packet: usize,
        delivered: bool,
        t: f64,
    ) -> Next {
        let Some(s) = self.samples.get_mut(k as usize) else {
            return Next::Nothing;
        };
        if s.given_up || s.stepped {
            if delivered {
                self.bus.delivered_too_late += 1;
            }
            return Next::Nothing;
        }
        s.pending = s.pending.saturating_sub(1);
        if packet < MAX_STATES {
            if delivered {
                s.delivered[packet] = true;
            } else {
                s.lost[packet] = true;
            }
        }
        if delivered {
            s.last = t;
        }
        if s.pending == 0 && s.last.is_finite() {
            Next::Step
        } else {
            Next::Nothing
        }
    }

    /// t_k + h: a sample not stepped yet is late; `true`: step now (else wait for the
    /// laws' limit, `deliver-late` with frames still queued).
    pub(super) fn sensor_deadline(&mut self, k: u64, hopeless: bool) -> bool {
        let late_lost = self.late_lost;
        let Some(s) = self.samples.get_mut(k as usize) else {
            return false;
        };
        if s.stepped || s.given_up {
            return false;
        }
        if s.pending > 0 && !hopeless {
            self.stats.sensor_late += 1;
            if !late_lost {
                return false;
            }
        }
        s.given_up = s.pending > 0 || !s.last.is_finite();
        if s.pending > 0 {
            for p in 0..usize::from(s.frames) {
                s.lost[p] |= !s.delivered[p];
            }
            s.pending = 0;
        }
        true
    }

    /// The controller steps on sample k at `t` (s); `Some(t_send)`: a command goes out then.
    pub(super) fn step(&mut self, k: u64, t: f64) -> anyhow::Result<Option<f64>> {
        let ki = k as usize;
        let s = &mut self.samples[ki];
        if s.stepped {
            return Ok(None);
        }
        s.stepped = true;
        let s = *s;
        let frames = usize::from(s.frames);
        let any_lost = s.lost[..frames].iter().any(|l| *l);
        let law_lost: [bool; MAX_STATES] = if self.packets > 1 {
            s.lost
        } else {
            let mut l = [false; MAX_STATES];
            l[0] = any_lost || s.given_up;
            l
        };
        let lost = &law_lost[..self.packets];
        let lost_count = lost.iter().filter(|l| **l).count() as u32;
        let lost_frames = s.lost[..frames].iter().filter(|l| **l).count() as u64;
        self.stats.sensor_frames_lost += lost_frames;
        let all_lost = lost.iter().all(|l| *l);
        if all_lost {
            self.stats.sensor_samples_lost += 1;
        }
        let tk = self.tk(k);
        let tau = s.last - tk;
        self.rows[ki].tau_sc = tau;
        self.rows[ki].lost_sc = lost_count;
        if self.last_used.is_some_and(|l| k <= l) {
            self.stats.sensor_stale += 1;
            self.rows[ki].lost_sc = self.packets as u32;
            return Ok(None);
        }
        self.last_used = Some(k);
        if !all_lost && tau.is_finite() {
            self.tau_sc_known = tau;
        }
        let obs = Observation {
            k,
            x: &s.e[..self.n],
            u_prev: None,
            tau_sc: self.tau_sc_known,
            tau_ca: self.tau_ca_known,
            lost,
        };
        let r = self.rows[ki].r;
        let out = match self.law.step(&obs, r) {
            Ok(o) => o,
            Err(e) => {
                if s.e[..self.n].iter().any(|v| !v.is_finite()) {
                    self.mark_diverged();
                    return Ok(None);
                }
                anyhow::bail!("law step at k = {k}: {e}");
            }
        };
        let row = &mut self.rows[ki];
        row.s = out.s;
        row.u = out.u;
        row.alpha = out.alpha;
        row.saturated = out.saturated;
        if out.saturated {
            self.stats.saturated += 1;
        }
        let t_send = t + self.compute_time;
        self.cmds[ki] = Cmd {
            u: out.u,
            t_send,
            state: CmdState::Scheduled,
        };
        Ok(Some(t_send))
    }

    /// At the send instant of command k: its frame, or `None` when it is lost already
    /// (late under `late_policy = "lost"`, or not encodable: the loop diverged).
    pub(super) fn command_frame(&mut self, k: u64, t_ns: u64) -> anyhow::Result<Option<Frame>> {
        let cmd = self.cmds[k as usize];
        if cmd.state != CmdState::Scheduled {
            return Ok(None);
        }
        if self.late_lost && cmd.t_send - self.tk(k) >= self.h {
            self.stats.commands_late += 1;
            self.apply(k, cmd.t_send, None);
            return Ok(None);
        }
        if !cmd.u.is_finite() || cmd.u.abs() > f32::MAX as f64 {
            self.mark_diverged();
            return Ok(None);
        }
        self.cmds[k as usize].state = CmdState::Pending;
        self.bus.commands += 1;
        Ok(Some(self.command_frame_for(k, t_ns, cmd.u)?))
    }

    /// Command k delivered at `t` (s).
    pub(super) fn command_delivered(&mut self, k: u64, t: f64) {
        let cmd = self.cmds[k as usize];
        if cmd.state != CmdState::Pending {
            self.bus.delivered_too_late += 1;
            return;
        }
        if t - self.tk(k) >= self.h {
            self.stats.commands_late += 1;
        }
        self.apply(k, t, Some(t - cmd.t_send));
    }

    /// Command k lost at `t` (refused, dropped, or given up at its deadline).
    pub(super) fn command_lost(&mut self, k: u64, t: f64, deadline: bool) {
        if self.cmds[k as usize].state != CmdState::Pending {
            return;
        }
        if deadline && self.late_lost {
            self.stats.commands_late += 1;
        }
        self.apply(k, t, None);
    }

    /// The actuator acts on command k at `t`: `tau` = Some(τca) if it arrived, None if lost.
    fn apply(&mut self, k: u64, t: f64, tau: Option<f64>) {
        let ki = k as usize;
        let cmd = self.cmds[ki];
        self.cmds[ki].state = CmdState::Done;
        if tau.is_some() && self.last_applied.is_some_and(|l| k <= l) {
            self.stats.commands_stale += 1;
            self.rows[ki].lost_ca = true;
            self.rows[ki].u_a = self.u_a;
            return;
        }
        self.advance_to(t);
        match tau {
            None => self.stats.commands_lost += 1,
            Some(tau) => {
                self.tau_ca_known = tau;
                self.last_applied = Some(k);
                self.rows[ki].tau_ca = tau;
            }
        }
        let out = self.act.apply(tau.map(|_| cmd.u), self.tau_ca_known);
        if out.u_a.is_finite() {
            self.u_a = out.u_a;
        } else {
            self.mark_diverged();
        }
        let row = &mut self.rows[ki];
        row.u_a = self.u_a;
        row.alpha_p = out.alpha;
        row.lost_ca = tau.is_none();
    }

    /// The rows, with NaN rows to the end after a divergence (as the engine writes them).
    pub(super) fn finish(&mut self) -> Vec<TraceRow> {
        let mut rows = std::mem::take(&mut self.rows);
        if self.stats.diverged {
            rows.truncate(self.created as usize);
        }
        for k in rows.len() as u64..self.periods {
            let mut r = TraceRow::empty(k, self.tk(k));
            for v in &mut r.x[..self.n] {
                *v = f64::NAN;
            }
            rows.push(r);
        }
        self.stats.periods = self.periods;
        rows
    }
}
