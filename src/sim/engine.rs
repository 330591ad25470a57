//! The event-driven closed-loop simulator.
//!
//! Physics (exact between events): the plant dx/dt = A x + B u_a + D_d d is
//! propagated with [`Propagator`] (exponential of the augmented plant) over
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

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;
use std::path::Path;

use anyhow::{Context, bail};
use nalgebra::{DMatrix, DVector, RowDVector};

use super::signals::{DisturbanceGen, ReferenceGen};
use super::trace::{FineRow, TraceRow};
use crate::config::{Channel, LatePolicy, LoopConfig};
use crate::control::actuator::ActuatorCompensator;
use crate::control::discretize::{Discrete, Propagator, c2d};
use crate::control::law::{Law, LawContext, LawSpec, Observation};
use crate::control::lqr::{GainMethod, q_diag, sliding_gain};
use crate::control::model::{MAX_STATES, StateSpace};
use crate::net::{Link, STREAM_CA, STREAM_SC};

/// Ring sizes (power of two); a row must complete within RING periods.
const RING: usize = 512;
/// Largest Λ of the multirate law handled.
pub use crate::control::limits::MAX_LAMBDA;

/// Everything derived from a config that does not change during a run:
/// plant, discretisation, sliding gain, reference steady state.
#[derive(Debug, Clone)]
pub struct Design {
    /// The plant as configured (D as configured).
    pub plant: StateSpace,
    /// The plant the simulator propagates: disturbance column = B (matched) or D.
    pub sim_plant: StateSpace,
    pub disc: Discrete,
    /// Sliding gain Cs.
    pub cs: RowDVector<f64>,
    /// How Cs was obtained (for summaries).
    pub cs_rule: String,
    /// Steady state per unit reference: A x_ref + B u_ref = 0, C x_ref = 1.
    pub x_ref: [f64; MAX_STATES],
    pub u_ref: f64,
    pub h: f64,
}

impl Design {
    /// Plant, ZOH model and Cs from the config's `[plant]`, `[timing]`, `[design]`.
    pub fn new(cfg: &LoopConfig) -> anyhow::Result<Design> {
        let plant = cfg.plant.spec().build().context("plant")?;
        let n = plant.n();
        let h = cfg.timing.h;
        let dcol = match cfg.disturbance.channel() {
            Channel::B => plant.b.clone(),
            Channel::D => plant.d.clone(),
        };
        let sim_plant = StateSpace::new(plant.a.clone(), plant.b.clone(), plant.c.clone(), dcol)
            .context("plant")?;
        let disc = c2d(&plant, h).context("discretising the plant")?;
        let (cs, cs_rule) = match (&cfg.design.cs, cfg.design.method) {
            (Some(cs), _) => (
                RowDVector::from_row_slice(cs),
                format!("explicit design.cs = {cs:?}"),
            ),
            (None, m) => {
                let m = m.unwrap_or(GainMethod::Dlqr);
                let q = match &cfg.design.q {
                    Some(w) => {
                        let rows = w.to_rows();
                        DMatrix::from_fn(n, n, |i, j| rows[i][j])
                    }
                    None => q_diag(&vec![1.0; n]),
                };
                let cs =
                    sliding_gain(&plant, h, &q, cfg.design.r, m).context("design: sliding gain")?;
                let q_text = match &cfg.design.q {
                    Some(crate::config::Weight::Diag(d)) => format!("diag({d:?})"),
                    Some(crate::config::Weight::Full(r)) => format!("{r:?}"),
                    None => "identity".to_string(),
                };
                let rule = format!(
                    "{} with Q = {q_text}, R = {}",
                    format!("{m:?}").to_lowercase(),
                    cfg.design.r
                );
                (cs, rule)
            }
        };
        let (x_ref, u_ref) = if matches!(cfg.reference, crate::config::Reference::None) {
            ([0.0; MAX_STATES], 0.0)
        } else {
            steady_state(&plant).context(
                "reference: no steady state with C x = r (the plant cannot hold a constant output)",
            )?
        };
        Ok(Design {
            plant,
            sim_plant,
            disc,
            cs,
            cs_rule,
            x_ref,
            u_ref,
            h,
        })
    }

    /// The context a law is built for.
    pub fn law_context(&self) -> LawContext {
        LawContext {
            f: self.disc.f.clone(),
            g: self.disc.g.clone(),
            cs: self.cs.clone(),
            h: self.h,
            a: Some(self.plant.a.clone()),
            b: Some(self.plant.b.clone()),
            c: Some(self.plant.c.clone()),
        }
    }
}

/// Solve [A B; C 0] [x; u] = [0; 1].
fn steady_state(p: &StateSpace) -> anyhow::Result<([f64; MAX_STATES], f64)> {
    let n = p.n();
    let mut m = DMatrix::zeros(n + 1, n + 1);
    m.view_mut((0, 0), (n, n)).copy_from(&p.a);
    m.view_mut((0, n), (n, 1)).copy_from(&p.b);
    m.view_mut((n, 0), (1, n)).copy_from(&p.c);
    let mut rhs = DVector::zeros(n + 1);
    rhs[n] = 1.0;
    let sol = m
        .lu()
        .solve(&rhs)
        .ok_or_else(|| anyhow::anyhow!("[A B; C 0] is singular"))?;
    let mut x = [0.0; MAX_STATES];
    x[..n].copy_from_slice(&sol.as_slice()[..n]);
    Ok((x, sol[n]))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Sample,
    SubSample(u8),
    SensorArrive,
    CommandArrive,
}

#[derive(Debug, Clone, Copy)]
struct Event {
    t: f64,
    seq: u64,
    k: u64,
    kind: Kind,
}

impl PartialEq for Event {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Event {}
impl PartialOrd for Event {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Event {
    fn cmp(&self, o: &Self) -> Ordering {
        self.t.total_cmp(&o.t).then(self.seq.cmp(&o.seq))
    }
}

#[derive(Debug, Clone, Copy)]
struct Frame {
    /// Law input: error state (n) or stacked output errors (Λ).
    x: [f64; MAX_LAMBDA],
    lost: [bool; MAX_STATES],
    tau: f64,
}

#[derive(Debug, Clone, Copy)]
struct Command {
    u: f64,
    tau: f64,
    lost: bool,
}

/// Counters of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RunStats {
    pub periods: u64,
    pub sensor_frames_lost: u64,
    pub sensor_samples_lost: u64,
    pub sensor_late: u64,
    pub sensor_stale: u64,
    pub commands_lost: u64,
    pub commands_late: u64,
    pub commands_stale: u64,
    pub saturated: u64,
    /// The run stopped early because the state became non-finite or too large.
    pub diverged: bool,
    /// Period at which it diverged.
    pub diverged_at: Option<u64>,
}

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
    prop: Propagator,
    c: [f64; MAX_STATES],
    law: Box<dyn Law>,
    act: Box<dyn ActuatorCompensator>,
    sc: Link,
    ca: Link,
    total: Option<Box<dyn crate::net::DelayModel>>,
    split: f64,
    tau_ca_pending: Box<[f64]>,
    dist: DisturbanceGen,
    max_hold: f64,
    /// Propagated dimension: n, or n + 2 with the sine oscillator states.
    n_prop: usize,
    /// Sine disturbance inside the propagator: the held `d` is then its offset only.
    sine_exact: Option<f64>,
    /// Periodic particular solution of the sine disturbance (x = z + x_p).
    particular: Option<Particular>,
    /// Scratch: the true state x at the last read.
    xs: [f64; MAX_STATES],
    reference: ReferenceGen,
    // dynamic state
    t: f64,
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
    /// Inter-sample grid: points per period (1 = off), next index, last index,
    /// whether this run records it, and the points not yet handed out.
    fine_m: u64,
    fine_next: u64,
    fine_last: u64,
    fine_on: bool,
    fine_buf: Vec<FineRow>,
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
        let law = cfg.build_law(&design.law_context())?;
        let act = cfg.actuator.build(h).context("actuator")?;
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
        let dist = DisturbanceGen::new(&cfg.disturbance, h, seed, base)?;
        let reference = ReferenceGen::new(&cfg.reference, base)?;
        // A sine disturbance a·sin(ωt + φ) + c is handled exactly. Preferred:
        // superposition x = z + x_p(t) with the periodic particular solution
        // x_p = X_r sin θ + X_i cos θ, (iωI − A)(X_r + iX_i) = a D, θ = ωt + φ;
        // z obeys the plant with constant disturbance c, propagated in n dims.
        // If iω is (nearly) an eigenvalue of A, two oscillator states
        // [cos θ, sin θ] join the plant instead (n + 2 ≤ MAX_STATES).
        let mut particular = None;
        let (prop, n_prop, sine_exact, max_hold, x_osc) = match &cfg.disturbance {
            crate::config::Disturbance::Sine {
                amplitude,
                freq,
                phase,
                offset,
                ..
            } => {
                let w = 2.0 * std::f64::consts::PI * freq;
                let sp = &design.sim_plant;
                if let Some(pp) = Particular::new(&sp.a, &sp.d, *amplitude, w, *phase) {
                    particular = Some(pp);
                    (
                        Propagator::new(sp, h).context("propagator")?,
                        n,
                        Some(*offset),
                        f64::INFINITY,
                        None,
                    )
                } else if n + 2 <= MAX_STATES {
                    let m = n + 2;
                    let mut a = DMatrix::zeros(m, m);
                    a.view_mut((0, 0), (n, n)).copy_from(&sp.a);
                    for i in 0..n {
                        a[(i, n + 1)] = amplitude * sp.d[i];
                    }
                    a[(n, n + 1)] = -w;
                    a[(n + 1, n)] = w;
                    let mut b = DVector::zeros(m);
                    b.rows_mut(0, n).copy_from(&sp.b);
                    let mut dd = DVector::zeros(m);
                    dd.rows_mut(0, n).copy_from(&sp.d);
                    let mut c = RowDVector::zeros(m);
                    c.columns_mut(0, n).copy_from(&sp.c);
                    let aug = StateSpace::new(a, b, c, dd).context("augmented plant")?;
                    let prop = Propagator::new(&aug, h).context("propagator")?;
                    (
                        prop,
                        m,
                        Some(*offset),
                        f64::INFINITY,
                        Some((phase.cos(), phase.sin())),
                    )
                } else {
                    (
                        Propagator::new(sp, h).context("propagator")?,
                        n,
                        None,
                        dist.max_hold(h),
                        None,
                    )
                }
            }
            _ => (
                Propagator::new(&design.sim_plant, h).context("propagator")?,
                n,
                None,
                dist.max_hold(h),
                None,
            ),
        };
        let mut c = [0.0; MAX_STATES];
        c[..n].copy_from_slice(design.plant.c.as_slice());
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
        let scale = cfg.plant.x0.iter().fold(1.0f64, |a, v| a.max(v.abs())) * 1e12;
        let mut sim = Simulation {
            design,
            n,
            h,
            periods: cfg.periods() as u64,
            packets,
            lambda,
            late_lost: cfg.sim.late_policy == LatePolicy::Lost,
            compute_time: cfg.sim.compute_time,
            prop,
            c,
            law,
            act,
            sc,
            ca,
            total,
            split,
            tau_ca_pending: vec![0.0; RING].into_boxed_slice(),
            dist,
            max_hold,
            n_prop,
            sine_exact,
            particular,
            xs: [0.0; MAX_STATES],
            reference,
            t: 0.0,
            x: [0.0; MAX_STATES],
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
            fine_m: cfg.sim.intersample.max(1) as u64,
            fine_next: 0,
            fine_last: (cfg.periods() as u64 - 1) * cfg.sim.intersample.max(1) as u64,
            fine_on: false,
            fine_buf: Vec::new(),
        };
        sim.x[..n].copy_from_slice(&cfg.plant.x0);
        if let Some(p) = &sim.particular {
            // z(0) = x0 − x_p(0)
            p.add(0.0, &mut sim.x[..n], -1.0);
        }
        if let Some((c, sn)) = x_osc {
            sim.x[n] = c;
            sim.x[n + 1] = sn;
        }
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
        self.fine_m as usize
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
        self.fine_on = fine.is_some() && self.fine_m > 1;
        if self.fine_on {
            self.fine_buf.reserve(4 * self.fine_m as usize + 16);
        }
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
            }
            self.emit(&mut sink)?;
            if let Some(f) = fine.as_mut() {
                self.fine_buf.iter().for_each(&mut *f);
                self.fine_buf.clear();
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

    /// Exact propagation from self.t to `t` with the held u_a and d.
    fn advance_to(&mut self, t: f64) {
        while self.t < t {
            let end = t
                .min(self.t + self.max_hold)
                .min(self.dist.next_break(self.t));
            let end = if end <= self.t { t } else { end };
            let d = match self.sine_exact {
                Some(offset) => offset,
                None => self.dist.at(0.5 * (self.t + end)),
            };
            if self.fine_on {
                self.record_fine(end, d);
            }
            // Propagator errors only on bad lengths / non-finite inputs: treat as divergence.
            if self
                .prop
                .advance(&mut self.x[..self.n_prop], self.u_a, d, end - self.t)
                .is_err()
            {
                self.mark_diverged();
                return;
            }
            self.t = end;
        }
    }

    /// Time of inter-sample point i: k·h + j·(h/M), so that j = 0 is exactly k·h.
    fn fine_time(&self, i: u64) -> f64 {
        (i / self.fine_m) as f64 * self.h + (i % self.fine_m) as f64 * (self.h / self.fine_m as f64)
    }

    /// Record the grid points in [self.t, end]: a copy of the state propagated
    /// from self.t with the u_a and d of this sub-interval (the trajectory itself
    /// is not split, so it stays bit-identical to a run without the grid).
    fn record_fine(&mut self, end: f64, d: f64) {
        while self.fine_next <= self.fine_last {
            let tf = self.fine_time(self.fine_next);
            if tf > end {
                break;
            }
            let np = self.n_prop;
            let mut z = self.x;
            let dt = (tf - self.t).max(0.0);
            if dt > 0.0 && self.prop.advance(&mut z[..np], self.u_a, d, dt).is_err() {
                return;
            }
            let n = self.n;
            let mut x = [0.0; MAX_STATES];
            x[..n].copy_from_slice(&z[..n]);
            if let Some(p) = &self.particular {
                p.add(tf, &mut x[..n], 1.0);
            }
            let y: f64 = (0..n).map(|i| self.c[i] * x[i]).sum();
            let r = self.reference.at(tf);
            self.fine_buf.push(FineRow {
                k: self.fine_next / self.fine_m,
                j: (self.fine_next % self.fine_m) as u32,
                t: tf,
                r,
                x,
                y,
                e: r - y,
                u_a: self.u_a,
                d: self.dist.at(tf),
            });
            self.fine_next += 1;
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
        let n = self.n;
        self.xs[..n].copy_from_slice(&self.x[..n]);
        if let Some(p) = &self.particular {
            p.add(self.t, &mut self.xs[..n], 1.0);
        }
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
        let y: f64 = (0..n).map(|i| self.c[i] * self.xs[i]).sum();
        let i = (k as usize) % RING;
        let mut row = TraceRow::empty(k, tk);
        row.r = r;
        row.x[..n].copy_from_slice(&self.xs[..n]);
        row.y = y;
        row.e = r - y;
        row.d = self.dist.at(tk);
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
                frame.x[j] = self.xs[j] - self.design.x_ref[j] * r;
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
            self.done[i] = true;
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
        let obs = Observation {
            k,
            x: &frame.x[..len],
            u_prev: None,
            tau_sc: self.tau_sc_known,
            tau_ca: self.tau_ca_known,
            lost,
        };
        let out = match self.law.step(&obs) {
            Ok(o) => o,
            Err(e) => {
                if frame.x[..len].iter().any(|v| !v.is_finite()) {
                    self.mark_diverged();
                    return Ok(());
                }
                return Err(anyhow::anyhow!("law step at k = {k}: {e}"));
            }
        };
        let row = &mut self.rows[i];
        let u = out.u + self.design.u_ref * row.r;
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
        Ok(())
    }

    fn on_command(&mut self, k: u64, t: f64) {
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
        let out = self
            .act
            .apply(if cmd.lost { None } else { Some(cmd.u) }, self.tau_ca_known);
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

/// A finished run.
#[derive(Debug, Clone)]
pub struct SimResult {
    pub n: usize,
    pub rows: Vec<TraceRow>,
    /// The inter-sample grid (empty when `sim.intersample` = 1).
    pub fine: Vec<FineRow>,
    /// Points per period of `fine`.
    pub intersample: usize,
    pub stats: RunStats,
    pub cs: Vec<f64>,
    pub cs_rule: String,
    /// CsG, the control gain the laws divide by.
    pub cs_g: f64,
    /// Steady state per unit reference (x_ref of [`Design`]), length n.
    pub x_ref: Vec<f64>,
}

/// Build and run `cfg`, collecting the trace and the inter-sample grid.
pub fn simulate(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<SimResult> {
    let mut sim = Simulation::new(cfg, base)?;
    let mut rows = Vec::with_capacity(sim.periods as usize);
    let mut fine = Vec::new();
    if sim.fine_m > 1 {
        fine.reserve((sim.fine_last + 1) as usize);
    }
    let stats = sim.run_with(|r| rows.push(*r), |f| fine.push(*f))?;
    let d = &sim.design;
    Ok(SimResult {
        n: sim.n,
        rows,
        fine,
        intersample: sim.fine_m as usize,
        stats,
        cs: d.cs.iter().copied().collect(),
        cs_rule: d.cs_rule.clone(),
        cs_g: (&d.cs * &d.disc.g)[0],
        x_ref: d.x_ref[..sim.n].to_vec(),
    })
}

/// Periodic particular solution x_p(t) = X_r sin(ωt+φ) + X_i cos(ωt+φ) of
/// dx/dt = A x + D a sin(ωt + φ).
#[derive(Debug, Clone)]
struct Particular {
    xr: [f64; MAX_STATES],
    xi: [f64; MAX_STATES],
    n: usize,
    w: f64,
    phase: f64,
}

/// Iteration bound of the SVDs here (they converge in tens on finite input).
const SVD_MAX_ITER: usize = 10_000;

impl Particular {
    /// None if (iωI − A) is (nearly) singular.
    fn new(a: &DMatrix<f64>, d: &DVector<f64>, amp: f64, w: f64, phase: f64) -> Option<Particular> {
        let n = a.nrows();
        let mut m = DMatrix::zeros(2 * n, 2 * n);
        // [−A, −ωI; ωI, −A] [Xr; Xi] = [a D; 0]
        for i in 0..n {
            for j in 0..n {
                m[(i, j)] = -a[(i, j)];
                m[(n + i, n + j)] = -a[(i, j)];
            }
            m[(i, n + i)] = -w;
            m[(n + i, i)] = w;
        }
        let mut rhs = DVector::zeros(2 * n);
        for i in 0..n {
            rhs[i] = amp * d[i];
        }
        // Bounded: nalgebra's unbounded SVD never returns on a non-finite matrix.
        let svd = m
            .clone()
            .try_svd(false, false, f64::EPSILON, SVD_MAX_ITER)?;
        let smin = svd.singular_values.min();
        let smax = svd.singular_values.max();
        if smin.is_nan() || smin <= 1e-9 * smax.max(1.0) {
            return None;
        }
        let sol = m.lu().solve(&rhs)?;
        let mut p = Particular {
            xr: [0.0; MAX_STATES],
            xi: [0.0; MAX_STATES],
            n,
            w,
            phase,
        };
        p.xr[..n].copy_from_slice(&sol.as_slice()[..n]);
        p.xi[..n].copy_from_slice(&sol.as_slice()[n..]);
        Some(p)
    }

    /// x += sign · x_p(t)
    fn add(&self, t: f64, x: &mut [f64], sign: f64) {
        let (s, c) = (self.w * t + self.phase).sin_cos();
        for ((xi, r), im) in x.iter_mut().zip(&self.xr[..self.n]).zip(&self.xi[..self.n]) {
            *xi += sign * (r * s + im * c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_disturbance_frequency_has_no_particular_solution_and_returns() {
        // DC motor (thesis 3.35); ω = 2π·1e308 overflows to inf. The unbounded
        // SVD never returned on this matrix: `dsmc sim` hung.
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, -36.0]);
        let d = DVector::from_column_slice(&[0.0, 1.0]);
        assert!(Particular::new(&a, &d, 0.2, f64::INFINITY, 0.0).is_none());
        assert!(Particular::new(&a, &d, 0.2, f64::NAN, 0.0).is_none());
        assert!(
            Particular::new(&a, &d, 0.2, 2.0 * std::f64::consts::PI * 0.5, 0.0).is_some(),
            "a normal sine has one"
        );
    }
}
