//! The law type behind every kind: state source, optional predictor, sliding
//! surface and reaching law, one [`Law::step`] per period.
#![allow(clippy::needless_range_loop)] // index loops read like the equations

use crate::control::error::LawError;
use crate::control::estimator::MultirateEstimator;
use crate::control::limits::{MAX_STATES, max_delay};
use crate::control::predictor::Predictor;
use crate::control::surface::{Surface, SurfaceError};

/// What the controller has at period k (transport-agnostic).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Period index.
    pub k: u64,
    /// Latest received state x(k), sampled at k h (the error state when
    /// tracking: the caller forms it), length n. Multirate: the Λ stacked outputs of period k−1,
    /// oldest first. Entries of lost packets are ignored (may be NaN).
    pub x: &'a [f64],
    /// Input the plant actually received over the last period, if known; used
    /// by the multirate estimator (5.6). `None`: the law's own last u. (The
    /// predictor always uses the inputs this law sent, so pair it with
    /// `ActuatorSpec::None`.)
    pub u_prev: Option<f64>,
    /// Measured sensor→controller delay of the sample in `x`, seconds.
    pub tau_sc: f64,
    /// Controller→actuator delay to compensate (last measured or configured), s.
    pub tau_ca: f64,
    /// Per packet: true = not received this period. Length 1, except
    /// multi-packet laws (one per packet).
    pub lost: &'a [bool],
}

/// u(k) and the law's internals, for logging.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct LawOutput {
    /// Input sent (after saturation).
    pub u: f64,
    /// Input before saturation.
    pub u_unsat: f64,
    /// Sliding variable s(k).
    pub s: f64,
    /// Compensation parameter of the surface this period (α, ς; Thiran a_N; 0 if none).
    pub alpha: f64,
    /// |u_unsat| > u_max.
    pub saturated: bool,
    /// Reaching-law target ρ(s(k)) for s(k+1).
    pub s_target: f64,
    /// Reaching gain: 1 − qh (Gao) or 1 − q[s(k)] (Bartoszewicz).
    pub gain: f64,
    /// Number of packets held (lost) this period.
    pub held: u32,
}

/// A control law.
pub trait Law: Send + std::fmt::Debug {
    fn name(&self) -> &'static str;
    /// One period. NaN / wrong lengths / negative or ≥ 16 h delays → error,
    /// state unchanged (except [`LawError::NonFiniteOutput`]).
    fn step(&mut self, obs: &Observation<'_>) -> Result<LawOutput, LawError>;
    /// Forget all history (as at k = 0).
    fn reset(&mut self);
    /// A copy with the same history, to step on predicted states (packetized
    /// predictive control); `None` if the law cannot be copied.
    fn fork(&self) -> Option<Box<dyn Law>> {
        None
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Reaching {
    /// 1 − qh, εh
    Gao {
        c: f64,
        eh: f64,
    },
    Bartoszewicz {
        psi: f64,
    },
}

impl Reaching {
    /// (target, gain)
    fn target(&self, s: f64) -> (f64, f64) {
        match *self {
            Reaching::Gao { c, eh } => {
                let sg = if s > 0.0 {
                    1.0
                } else if s < 0.0 {
                    -1.0
                } else {
                    0.0
                };
                (c * s - eh * sg, c)
            }
            Reaching::Bartoszewicz { psi } => {
                let g = 1.0 - psi / (psi + s.abs());
                (g * s, g)
            }
        }
    }
}

#[derive(Debug, Clone)]
pub(super) enum Source {
    /// packet boundaries: packet i covers x[bounds[i]..bounds[i+1]]
    State {
        bounds: [usize; MAX_STATES + 1],
        packets: usize,
    },
    Multirate(Box<MultirateEstimator>),
}

/// The one law type behind every [`LawSpec`](super::LawSpec) kind.
#[derive(Debug, Clone)]
pub struct SmcLaw {
    pub(super) name: &'static str,
    pub(super) n: usize,
    pub(super) h: f64,
    pub(super) cs: [f64; MAX_STATES],
    pub(super) csf: [f64; MAX_STATES],
    pub(super) csg: f64,
    pub(super) reaching: Reaching,
    pub(super) surface: Surface,
    pub(super) source: Source,
    pub(super) predictor: Option<Predictor>,
    pub(super) u_max: Option<f64>,
    pub(super) d_mean: f64,
    /// current (held / estimated) state at the sample instant
    pub(super) x: [f64; MAX_STATES],
    /// period of the newest sample in x
    pub(super) sample_k: u64,
    pub(super) u_last: f64,
}

fn check_finite(field: &'static str, v: &[f64]) -> Result<(), LawError> {
    for (i, &x) in v.iter().enumerate() {
        if !x.is_finite() {
            return Err(LawError::NotFinite {
                field,
                index: i,
                value: x,
            });
        }
    }
    Ok(())
}

// the message below spells the limit out (a static str)
const _: () = assert!(crate::control::limits::MAX_DELAY_PERIODS == 16.0);

fn check_delay(field: &'static str, v: f64, h: f64) -> Result<(), LawError> {
    if v.is_finite() && v >= 0.0 && v < max_delay(h) {
        Ok(())
    } else {
        Err(LawError::Observation {
            field,
            value: v,
            allowed: ">= 0 and < 16 h (seconds)",
        })
    }
}

impl Law for SmcLaw {
    fn name(&self) -> &'static str {
        self.name
    }

    fn step(&mut self, obs: &Observation<'_>) -> Result<LawOutput, LawError> {
        check_delay("tau_sc", obs.tau_sc, self.h)?;
        check_delay("tau_ca", obs.tau_ca, self.h)?;
        if let Some(u) = obs.u_prev
            && !u.is_finite()
        {
            return Err(LawError::NotFinite {
                field: "u_prev",
                index: 0,
                value: u,
            });
        }
        let n = self.n;
        let u_prev = obs.u_prev.unwrap_or(self.u_last);
        let mut held = 0u32;
        // 1. state at the sample instant (validate everything before mutating)
        match &self.source {
            Source::State { bounds, packets } => {
                if obs.x.len() != n {
                    return Err(LawError::Length {
                        field: "x",
                        got: obs.x.len(),
                        expected: n,
                    });
                }
                if obs.lost.len() != *packets {
                    return Err(LawError::Length {
                        field: "lost",
                        got: obs.lost.len(),
                        expected: *packets,
                    });
                }
                for p in 0..*packets {
                    if !obs.lost[p] {
                        for i in bounds[p]..bounds[p + 1] {
                            if !obs.x[i].is_finite() {
                                return Err(LawError::NotFinite {
                                    field: "x",
                                    index: i,
                                    value: obs.x[i],
                                });
                            }
                        }
                    }
                }
                let mut fresh = false;
                for p in 0..*packets {
                    if obs.lost[p] {
                        held += 1; // (7.3): X_ci(k) = x_i(k−1)
                    } else {
                        fresh = true;
                        self.x[bounds[p]..bounds[p + 1]]
                            .copy_from_slice(&obs.x[bounds[p]..bounds[p + 1]]);
                    }
                }
                if fresh {
                    self.sample_k = obs.k;
                }
            }
            Source::Multirate(est) => {
                if obs.x.len() != est.lambda() {
                    return Err(LawError::Length {
                        field: "x",
                        got: obs.x.len(),
                        expected: est.lambda(),
                    });
                }
                if obs.lost.len() != 1 {
                    return Err(LawError::Length {
                        field: "lost",
                        got: obs.lost.len(),
                        expected: 1,
                    });
                }
                if obs.lost[0] {
                    held = 1;
                    est.predict(&mut self.x, u_prev); // ours: open-loop model step
                } else {
                    check_finite("x", obs.x)?;
                    est.estimate(obs.x, u_prev, &mut self.x);
                }
                self.sample_k = obs.k;
            }
        }
        // 2. optional prediction to the actuation instant
        let mut xp = [0.0; MAX_STATES];
        if let Some(p) = &self.predictor {
            let horizon =
                (obs.k.saturating_sub(self.sample_k)) as f64 * self.h + obs.tau_sc + obs.tau_ca;
            p.advance(&self.x, self.sample_k, horizon, &mut xp)
                .map_err(|e| LawError::Design(format!("predictor: {e}")))?;
        } else {
            xp[..n].copy_from_slice(&self.x[..n]);
        }
        // 3. surface and reaching law
        let mut sigma = 0.0;
        let mut m = 0.0;
        for i in 0..n {
            sigma += self.cs[i] * xp[i];
            m += self.csf[i] * xp[i];
        }
        let ev = match self.surface.step(sigma, obs.tau_sc / self.h) {
            Ok(e) => e,
            Err(SurfaceError::ThiranUnstable { d, order }) => {
                return Err(LawError::Observation {
                    field: "tau_sc/h",
                    value: d,
                    allowed: if order == 1 {
                        "> 0 or = 0 for Thiran order 1"
                    } else {
                        "> order - 1 for a stable Thiran allpass"
                    },
                });
            }
        };
        let (target, gain) = self.reaching.target(ev.s);
        let u_unsat = (target - ev.r_next - ev.c_next * m) / (ev.c_next * self.csg) - self.d_mean;
        if !u_unsat.is_finite() {
            // overflow from absurd magnitudes: refuse rather than send it
            return Err(LawError::NonFiniteOutput {
                s: ev.s,
                u: u_unsat,
            });
        }
        let (u, saturated) = match self.u_max {
            Some(um) if u_unsat.abs() > um => (um.copysign(u_unsat), true),
            _ => (u_unsat, false),
        };
        self.u_last = u;
        if let Some(p) = &mut self.predictor {
            p.push(obs.k, u, obs.tau_sc + obs.tau_ca);
        }
        Ok(LawOutput {
            u,
            u_unsat,
            s: ev.s,
            alpha: ev.alpha,
            saturated,
            s_target: target,
            gain,
            held,
        })
    }

    fn fork(&self) -> Option<Box<dyn Law>> {
        Some(Box::new(self.clone()))
    }

    fn reset(&mut self) {
        self.surface.reset();
        if let Some(p) = &mut self.predictor {
            p.reset();
        }
        self.x = [0.0; MAX_STATES];
        self.sample_k = 0;
        self.u_last = 0.0;
    }
}

impl SmcLaw {
    /// Dimension n of the state.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Cs G, the scalar the equivalent control divides by.
    pub fn cs_g(&self) -> f64 {
        self.csg
    }
}
