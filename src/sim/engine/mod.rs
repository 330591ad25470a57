//! The event-driven closed-loop simulator.
//!
//! Physics (exact between events): the plant dx/dt = A x + B u_a + D_d d is
//! propagated with [`Propagator`](crate::control::discretize::Propagator) (exponential of the augmented plant) over
//! every interval on which the applied input u_a and the disturbance d are
//! constant. Per period k:
//!
//! 1. at t_k = k·h the sensor samples x(t_k) (multirate: the outputs y at
//!    t_{k−1} + jζ, ζ = h/Λ, j = 0..Λ−1) and sends it, split over
//!    `network.packets` frames; τsc(k) is drawn once per sample, loss once per
//!    frame;
//! 2. the sample reaches the controller at t_k + τsc(k); the law steps at once
//!    (plus `sim.compute_time`); lost packets are passed as `lost = true` and
//!    the law holds them (its own loss model). A fully lost sample is noticed
//!    at the instant it would have arrived (a frame later than h under
//!    `late_policy = "lost"` is noticed at t_k + h): the controller steps once per
//!    sample, as the thesis's discrete model has it;
//! 3. the command reaches the actuator τca(k) later; the actuator compensator
//!    turns it into u_a, applied from that instant on; until then the previous
//!    u_a holds. A lost command is passed as `None` (the compensator holds);
//! 4. with `late_policy = "deliver-late"` frames may arrive in later periods and
//!    out of order; a sample or command older than one already used is stale
//!    and discarded (as the daemons do by sequence counter).
//!
//! The controller is given τsc of the sample it uses (what a timestamped frame
//! tells it) and, as τca, the last delay measured at the actuator (what a
//! gateway report tells it); before the first report, the delay model's mean.
//!
//! Per-period work allocates nothing: fixed-size rings for frames, commands
//! and trace rows, a pre-sized event heap.
//!
//! Inter-sample grid ([`Simulation::run_with`], `sim.intersample` = M > 1): the
//! plant is also evaluated at t = k·h + j·h/M, by propagating a copy of the
//! state from the last event with the input held then (exact, not
//! interpolated). The copy leaves the simulated trajectory untouched: the
//! sampled rows are bit-identical with and without the grid.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::path::Path;

use anyhow::bail;

use crate::closedloop::{
    Design, FineRow, LoopParts, PlantPhysics, ReferenceGen, TraceRow, TrackingLaw,
};
use crate::config::{LatePolicy, LoopConfig};
use crate::control::actuator::ActuatorCompensator;
use crate::control::law::{LawSpec, Observation};
use crate::control::model::MAX_STATES;
use crate::net::{Link, STREAM_CA, STREAM_SC};

mod actuation;
mod events;
mod fine;
mod result;

use events::{Command, Event, Frame, Kind};
use fine::FineGrid;
pub use result::{RunStats, SimResult, simulate};

/// Ring sizes (power of two); a row must complete within RING periods.
const RING: usize = 512;
/// Largest Λ of the multirate law handled.
pub use crate::control::limits::MAX_LAMBDA;

/// One closed loop, ready to run.
pub struct Simulation {
    pub design: Design,
    n: usize,
    h: f64,
    periods: u64,
    packets: usize,
    lambda: usize,
    late_lost: bool,
    compute_time: f64,
    c: [f64; MAX_STATES],
    law: TrackingLaw,
    act: Box<dyn ActuatorCompensator>,
    sc: Link,
    ca: Link,
    total: Option<Box<dyn crate::net::DelayModel>>,
    split: f64,
    tau_ca_pending: Box<[f64]>,
    /// The plant and its disturbance (exact propagation between events).
    phys: PlantPhysics,
    /// Scratch: the true state x at the last read.
    xs: [f64; MAX_STATES],
    reference: ReferenceGen,
    // dynamic state
    t: f64,
    /// The propagated vector (z with the exact sine, see [`PlantPhysics`]).
    x: [f64; MAX_STATES],
    u_a: f64,
    seq: u64,
    heap: BinaryHeap<Reverse<Event>>,
    frames: Box<[Frame]>,
    cmds: Box<[Command]>,
    rows: Box<[TraceRow]>,
    done: Box<[bool]>,
    ystack: [f64; MAX_LAMBDA],
    next_emit: u64,
    created: u64,
    last_used: Option<u64>,
    last_applied: Option<u64>,
    tau_ca_known: f64,
    tau_sc_known: f64,
    stats: RunStats,
    diverge_limit: f64,
    ran: bool,
    /// The inter-sample grid.
    fine: FineGrid,
    /// Playout buffer and packetized predictive control (beyond the thesis).
    actuation: actuation::Actuation,
}

impl std::fmt::Debug for Simulation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Simulation")
            .field("n", &self.n)
            .field("h", &self.h)
            .field("periods", &self.periods)
            .finish_non_exhaustive()
    }
}

impl Simulation {
    /// Build a simulation of `cfg` (validated here too). Relative CSV paths in
    /// the config resolve against `base` (the config file's directory).
    pub fn new(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<Simulation> {
        cfg.validate()?;
        let design = Design::new(cfg)?;
        Self::with_design(cfg, design, base)
    }

    /// As [`new`](Self::new) with a precomputed [`Design`] (sweeps reuse it).
    pub fn with_design(
        cfg: &LoopConfig,
        design: Design,
        base: Option<&Path>,
    ) -> anyhow::Result<Simulation> {
        let n = design.plant.n();
        let h = cfg.timing.h;
        let LoopParts {
            law,
            act,
            phys,
            reference,
            c,
        } = LoopParts::new(cfg, &design, base)?;
        let seed = cfg.sim.seed;
        let resolve_trace = |l: &crate::net::LinkSpec| -> crate::net::LinkSpec {
            let mut l = l.clone();
            if let (crate::net::DelaySpec::Trace { path: Some(p), .. }, Some(b)) =
                (&mut l.delay, base)
                && p.is_relative()
            {
                *p = b.join(&*p);
            }
            l
        };
        let sc = resolve_trace(&cfg.network.sc).build(seed, STREAM_SC, "network.sc")?;
        let ca = resolve_trace(&cfg.network.ca).build(seed, STREAM_CA, "network.ca")?;
        let total = match &cfg.network.total {
            Some(t) => Some(t.build_at(
                crate::net::substream_seed(seed, "total.delay"),
                "network.total",
            )?),
            None => None,
        };
        let lambda = match &cfg.law {
            LawSpec::Multirate { lambda, .. } => *lambda,
            _ => 0,
        };
        if lambda > MAX_LAMBDA {
            bail!("law.lambda = {lambda} is out of range: must be <= {MAX_LAMBDA}");
        }
        let packets = cfg.network.packets;
        let mean_or = |l: &Link| l.delay.mean().filter(|m| m.is_finite()).unwrap_or(0.0);
        let split = cfg.network.split;
        let total_mean = total
            .as_ref()
            .and_then(|t| t.mean())
            .filter(|m| m.is_finite());
        let tau_ca_known = total_mean.map_or_else(|| mean_or(&ca), |m| (1.0 - split) * m);
        let tau_sc_known = total_mean.map_or_else(|| mean_or(&sc), |m| split * m);
        let empty_frame = Frame {
            x: [0.0; MAX_LAMBDA],
            lost: [false; MAX_STATES],
            tau: 0.0,
        };
        let actuation = actuation::Actuation::new(cfg, &design)?;
        let scale = cfg.plant.x0.iter().fold(1.0f64, |a, v| a.max(v.abs())) * 1e12;
        let sim = Simulation {
            design,
            n,
            h,
            periods: cfg.periods() as u64,
            packets,
            lambda,
            late_lost: cfg.sim.late_policy == LatePolicy::Lost,
            compute_time: cfg.sim.compute_time,
            c,
            law,
            act,
            sc,
            ca,
            total,
            split,
            tau_ca_pending: vec![0.0; RING].into_boxed_slice(),
            xs: [0.0; MAX_STATES],
            reference,
            t: 0.0,
            x: phys.initial_state(&cfg.plant.x0),
            phys,
            u_a: 0.0,
            seq: 0,
            heap: BinaryHeap::with_capacity(4 * RING + 16),
            frames: vec![empty_frame; RING].into_boxed_slice(),
            cmds: vec![
                Command {
                    u: 0.0,
                    tau: 0.0,
                    lost: true
                };
                RING
            ]
            .into_boxed_slice(),
            rows: vec![TraceRow::empty(0, 0.0); RING].into_boxed_slice(),
            done: vec![false; RING].into_boxed_slice(),
            ystack: [0.0; MAX_LAMBDA],
            next_emit: 0,
            created: 0,
            last_used: None,
            last_applied: None,
            tau_ca_known,
            tau_sc_known,
            stats: RunStats::default(),
            diverge_limit: scale.max(1e12),
            ran: false,
            fine: FineGrid::new(cfg.sim.intersample, cfg.periods() as u64, h),
            actuation,
        };
        Ok(sim)
    }

    /// State dimension.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Number of periods a run produces.
    pub fn periods(&self) -> u64 {
        self.periods
    }

    fn push(&mut self, t: f64, k: u64, kind: Kind) {
        self.seq += 1;
        self.heap.push(Reverse(Event {
            t,
            seq: self.seq,
            k,
            kind,
        }));
    }

    /// Points per period of the inter-sample grid (`sim.intersample`).
    pub fn intersample(&self) -> usize {
        self.fine.m as usize
    }

    /// Run to the end, handing every finished row (in order of k) to `sink`.
    /// A diverging run stops early: the remaining rows are emitted with NaN
    /// state and `stats.diverged = true`. Errors only on internal faults
    /// (e.g. a delay trace that ran out with `on_end = "error"`).
    /// The inter-sample grid is not evaluated ([`run_with`](Self::run_with) does).
    pub fn run<F: FnMut(&TraceRow)>(&mut self, sink: F) -> anyhow::Result<RunStats> {
        self.run_inner(sink, None::<fn(&FineRow)>)
    }

    /// As [`run`](Self::run), and also hand every point of the inter-sample grid
    /// (in time order, up to the last sampling instant) to `fine`. With
    /// `sim.intersample` = 1 `fine` gets nothing (the grid is the samples).
    pub fn run_with<F: FnMut(&TraceRow), G: FnMut(&FineRow)>(
        &mut self,
        sink: F,
        fine: G,
    ) -> anyhow::Result<RunStats> {
        self.run_inner(sink, Some(fine))
    }

    fn run_inner<F: FnMut(&TraceRow), G: FnMut(&FineRow)>(
        &mut self,
        mut sink: F,
        mut fine: Option<G>,
    ) -> anyhow::Result<RunStats> {
        if self.ran {
            bail!("a Simulation runs once; build a new one (Simulation::new) for another run");
        }
        self.ran = true;
        self.fine.start(fine.is_some());
        self.push(0.0, 0, Kind::Sample);
        while let Some(Reverse(ev)) = self.heap.pop() {
            if self.stats.diverged {
                break;
            }
            match ev.kind {
                Kind::Sample => self.on_sample(ev.k)?,
                Kind::SubSample(j) => {
                    self.advance_to(ev.t);
                    self.ystack[j as usize] = self.output_error(ev.t);
                }
                Kind::SensorArrive => self.on_sensor(ev.k, ev.t)?,
                Kind::CommandArrive => self.on_command(ev.k, ev.t),
                Kind::Actuate => self.on_actuate(ev.k, ev.t),
            }
            self.emit(&mut sink)?;
            if let Some(f) = fine.as_mut() {
                self.fine.drain(&mut *f);
            }
        }
        if self.stats.diverged {
            // flush what is there, then NaN rows to the end
            while self.next_emit < self.created {
                let i = (self.next_emit as usize) % RING;
                sink(&self.rows[i]);
                self.next_emit += 1;
            }
            for k in self.next_emit..self.periods {
                let mut r = TraceRow::empty(k, k as f64 * self.h);
                for v in &mut r.x[..self.n] {
                    *v = f64::NAN;
                }
                sink(&r);
            }
            self.next_emit = self.periods;
        }
        self.stats.periods = self.periods;
        Ok(self.stats)
    }

    /// Run and collect all rows.
    pub fn run_collect(&mut self) -> anyhow::Result<(Vec<TraceRow>, RunStats)> {
        let mut rows = Vec::with_capacity(self.periods as usize);
        let stats = self.run(|r| rows.push(*r))?;
        Ok((rows, stats))
    }

    fn emit<F: FnMut(&TraceRow)>(&mut self, sink: &mut F) -> anyhow::Result<()> {
        while self.next_emit < self.created {
            let i = (self.next_emit as usize) % RING;
            if !self.done[i] {
                if self.created - self.next_emit >= RING as u64 {
                    bail!(
                        "internal: period {} still open after {} periods (delays too long for the ring)",
                        self.next_emit,
                        RING
                    );
                }
                break;
            }
            sink(&self.rows[i]);
            self.next_emit += 1;
        }
        Ok(())
    }

    /// Exact propagation from self.t to `t` with the held u_a and d
    /// (recording the inter-sample grid on the way when it is on).
    fn advance_to(&mut self, t: f64) {
        let res = if self.fine.on {
            let (fine, c, reference) = (&mut self.fine, &self.c, &self.reference);
            self.phys.advance(
                &mut self.x,
                &mut self.t,
                self.u_a,
                t,
                |ph, x, from, end, d| fine.record(ph, x, from, end, d, c, reference, self.u_a),
            )
        } else {
            self.phys.advance_to(&mut self.x, &mut self.t, self.u_a, t)
        };
        // Propagator errors only on bad lengths / non-finite inputs: treat as divergence.
        if res.is_err() {
            self.mark_diverged();
        }
    }

    fn mark_diverged(&mut self) {
        if !self.stats.diverged {
            self.stats.diverged = true;
            self.stats.diverged_at = Some(self.created.saturating_sub(1));
        }
    }

    /// The true plant state at the current time self.t into self.xs.
    fn read_state(&mut self) {
        self.xs = self.phys.true_state(&self.x, self.t);
    }

    fn output_error(&mut self, t: f64) -> f64 {
        self.read_state();
        let y: f64 = (0..self.n).map(|i| self.c[i] * self.xs[i]).sum();
        y - self.reference.at(t)
    }

    fn on_sample(&mut self, k: u64) -> anyhow::Result<()> {
        let tk = k as f64 * self.h;
        self.advance_to(tk);
        let n = self.n;
        self.read_state();
        if self.xs[..n]
            .iter()
            .any(|v| !v.is_finite() || v.abs() > self.diverge_limit)
        {
            self.mark_diverged();
            return Ok(());
        }
        let r = self.reference.at(tk);
        let i = (k as usize) % RING;
        let d = self.phys.disturbance(tk);
        let mut row = TraceRow::sampled(k, tk, &self.xs[..n], &self.c[..n], r, d);
        let y = row.y;
        // the frame
        let tau = match &mut self.total {
            Some(m) => {
                let t = m.next_delay()?;
                self.tau_ca_pending[i] = (1.0 - self.split) * t;
                self.split * t
            }
            None => self.sc.delay.next_delay()?,
        };
        // ≥ 16 h is lost whatever the policy (the laws refuse such delays)
        let late = tau >= self.h;
        let hopeless = tau >= crate::control::law::MAX_DELAY_PERIODS * self.h;
        if late {
            self.stats.sensor_late += 1;
        }
        let mut frame = Frame {
            x: [0.0; MAX_LAMBDA],
            lost: [false; MAX_STATES],
            tau,
        };
        let mut lost_count = 0u32;
        for p in 0..self.packets {
            let l = self.sc.loss.next_lost() || (late && self.late_lost) || hopeless;
            frame.lost[p] = l;
            lost_count += u32::from(l);
        }
        self.stats.sensor_frames_lost += u64::from(lost_count);
        if lost_count as usize == self.packets {
            self.stats.sensor_samples_lost += 1;
        }
        if self.lambda > 0 {
            // stacked output errors of the previous period (k = 0: y(0) repeated)
            if k == 0 {
                let e0 = y - r;
                for j in 0..self.lambda {
                    self.ystack[j] = e0;
                }
            }
            frame.x[..self.lambda].copy_from_slice(&self.ystack[..self.lambda]);
            self.ystack[0] = y - r;
            let zeta = self.h / self.lambda as f64;
            for j in 1..self.lambda {
                self.push(tk + j as f64 * zeta, k, Kind::SubSample(j as u8));
            }
        } else {
            for j in 0..n {
                frame.x[j] = self.law.error(j, self.xs[j], r);
            }
        }
        row.tau_sc = tau;
        row.lost_sc = lost_count;
        self.frames[i] = frame;
        self.rows[i] = row;
        self.done[i] = false;
        self.created = k + 1;
        let arrive = if (late && self.late_lost) || hopeless {
            tk + self.h
        } else {
            tk + tau
        };
        self.push(arrive, k, Kind::SensorArrive);
        self.schedule_actuation(k);
        if k + 1 < self.periods {
            self.push((k + 1) as f64 * self.h, k + 1, Kind::Sample);
        }
        Ok(())
    }

    fn on_sensor(&mut self, k: u64, t: f64) -> anyhow::Result<()> {
        let i = (k as usize) % RING;
        if self.last_used.is_some_and(|l| k <= l) {
            // stale (out of order): discarded, no command for k
            self.stats.sensor_stale += 1;
            self.rows[i].lost_sc = self.packets as u32;
            self.rows[i].lost_ca = true;
            self.row_step_done(k);
            return Ok(());
        }
        self.last_used = Some(k);
        let frame = self.frames[i];
        let all_lost = frame.lost[..self.packets].iter().all(|l| *l);
        if !all_lost {
            self.tau_sc_known = frame.tau;
        }
        let lost1 = [all_lost];
        let lost: &[bool] = if self.packets > 1 {
            &frame.lost[..self.packets]
        } else {
            &lost1
        };
        let len = if self.lambda > 0 { self.lambda } else { self.n };
        let (tau_sc, tau_ca) = match self.actuation.playout {
            Some(_) => self.actuation.fixed_tau,
            None => (self.tau_sc_known, self.tau_ca_known),
        };
        let obs = Observation {
            k,
            x: &frame.x[..len],
            u_prev: None,
            tau_sc,
            tau_ca,
            lost,
        };
        let r = self.rows[i].r;
        let out = match self.law.step(&obs, r) {
            Ok(o) => o,
            Err(e) => {
                if frame.x[..len].iter().any(|v| !v.is_finite()) {
                    self.mark_diverged();
                    return Ok(());
                }
                return Err(anyhow::anyhow!("law step at k = {k}: {e}"));
            }
        };
        self.make_packet(&obs, out.u, r)?;
        let row = &mut self.rows[i];
        let u = out.u;
        row.s = out.s;
        row.u = u;
        row.alpha = out.alpha;
        row.saturated = out.saturated;
        if out.saturated {
            self.stats.saturated += 1;
        }
        let t_send = t + self.compute_time;
        let tau = if self.total.is_some() {
            self.tau_ca_pending[i]
        } else {
            self.ca.delay.next_delay()?
        };
        // Late (Assumption 4): the command would act after the next sampling instant.
        let late = t_send + tau - k as f64 * self.h >= self.h;
        let hopeless = tau >= crate::control::law::MAX_DELAY_PERIODS * self.h;
        if late {
            self.stats.commands_late += 1;
        }
        let lost = self.ca.loss.next_lost() || (late && self.late_lost) || hopeless;
        self.cmds[i] = Command { u, tau, lost };
        row.tau_ca = tau;
        let arrive = if (late && self.late_lost) || hopeless {
            t_send.max(k as f64 * self.h + self.h)
        } else {
            t_send + tau
        };
        self.push(arrive, k, Kind::CommandArrive);
        if self.actuation.playout.is_some() {
            self.row_step_done(k);
        }
        Ok(())
    }

    fn on_command(&mut self, k: u64, t: f64) {
        if self.actuation.playout.is_some() {
            return self.on_command_playout(k, t);
        }
        let i = (k as usize) % RING;
        let cmd = self.cmds[i];
        if !cmd.lost && self.last_applied.is_some_and(|l| k <= l) {
            self.stats.commands_stale += 1;
            self.rows[i].lost_ca = true;
            self.rows[i].u_a = self.u_a;
            self.done[i] = true;
            return;
        }
        self.advance_to(t);
        if cmd.lost {
            self.stats.commands_lost += 1;
        } else {
            self.tau_ca_known = cmd.tau;
            self.last_applied = Some(k);
        }
        let received = if cmd.lost { None } else { Some(cmd.u) };
        let u_in = self.ppc_play(k, received);
        let out = self.act.apply(u_in, self.tau_ca_known);
        if out.u_a.is_finite() {
            self.u_a = out.u_a;
        } else {
            self.mark_diverged();
        }
        let row = &mut self.rows[i];
        row.u_a = self.u_a;
        row.alpha_p = out.alpha;
        row.lost_ca = cmd.lost;
        self.done[i] = true;
    }
}
