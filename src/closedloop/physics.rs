//! Plant physics (closed-loop floor): the continuous plant
//! dx/dt = A x + B u_a + D_d d propagated exactly between events, shared by the
//! simulator and the plant emulator daemon so that the two cannot drift apart.
//!
//! Over every interval on which the applied input u_a and the disturbance d
//! are constant, the state is advanced with [`Propagator`] (exponential of
//! the augmented plant, the ZOH solution behind thesis eq. 2.3). The interval
//! ends at the next disturbance breakpoint or after the disturbance's
//! [`max_hold`](DisturbanceGen::max_hold); d is held at its midpoint value.
//!
//! A sine disturbance a·sin(ωt + φ) + c can be handled exactly
//! ([`SineHandling::Exact`], what the simulator does): superposition
//! x = z + x_p(t) with the periodic particular solution
//! x_p = X_r sin θ + X_i cos θ, (iωI − A)(X_r + iX_i) = a D, θ = ωt + φ,
//! z obeying the plant with the constant disturbance c. If iω is (nearly) an
//! eigenvalue of A, two oscillator states [cos θ, sin θ] join the plant
//! instead (n + 2 ≤ MAX_STATES). [`SineHandling::Held`] (the plant daemon)
//! holds the sine on sub-intervals like any other profile.
//!
//! The state itself (x, its time, the held input) belongs to the runner; the
//! propagated vector is z (exact sine) or x, and [`PlantPhysics::true_state`]
//! turns it into the plant state.

use anyhow::Context;
use nalgebra::{DMatrix, DVector, RowDVector};

use super::signals::DisturbanceGen;
use crate::config::Disturbance;
use crate::control::discretize::{DiscretizeError, Propagator};
use crate::control::model::{MAX_STATES, StateSpace};

/// How a sine disturbance is propagated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SineHandling {
    /// Exactly: particular solution or oscillator states (the simulator).
    Exact,
    /// Held at sub-interval midpoints like a CSV profile (the plant daemon).
    Held,
}

/// The propagator failed (non-finite input or state) at time `t`.
#[derive(Debug, Clone, thiserror::Error)]
#[error("plant propagation at t = {t:.6} s: {error}")]
pub struct PropagationError {
    pub t: f64,
    pub error: DiscretizeError,
}

/// The plant's dynamics and disturbance, without its state.
pub struct PlantPhysics {
    n: usize,
    /// Propagated dimension: n, or n + 2 with the sine oscillator states.
    n_prop: usize,
    prop: Propagator,
    dist: DisturbanceGen,
    /// Longest interval d is held on.
    max_hold: f64,
    /// Sine inside the propagator: the held `d` is then its offset only.
    sine_offset: Option<f64>,
    /// Periodic particular solution of the sine disturbance (x = z + x_p).
    particular: Option<Particular>,
    /// Initial oscillator states (cos φ, sin φ).
    x_osc: Option<(f64, f64)>,
}

impl std::fmt::Debug for PlantPhysics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlantPhysics")
            .field("n", &self.n)
            .field("n_prop", &self.n_prop)
            .field("sine_offset", &self.sine_offset)
            .finish_non_exhaustive()
    }
}

impl PlantPhysics {
    /// The physics of `plant` (its D column the disturbance input, see
    /// [`plant_models`](super::design::plant_models)) with disturbance `dist`
    /// built from `spec`, propagated on intervals of at most `h`.
    pub fn new(
        plant: &StateSpace,
        h: f64,
        spec: &Disturbance,
        dist: DisturbanceGen,
        sine: SineHandling,
    ) -> anyhow::Result<PlantPhysics> {
        let n = plant.n();
        let mut particular = None;
        let (prop, n_prop, sine_offset, max_hold, x_osc) = match spec {
            Disturbance::Sine {
                amplitude,
                freq,
                phase,
                offset,
                ..
            } if sine == SineHandling::Exact => {
                let w = 2.0 * std::f64::consts::PI * freq;
                let sp = plant;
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
                Propagator::new(plant, h).context("propagator")?,
                n,
                None,
                dist.max_hold(h),
                None,
            ),
        };
        Ok(PlantPhysics {
            n,
            n_prop,
            prop,
            dist,
            max_hold,
            sine_offset,
            particular,
            x_osc,
        })
    }

    /// State dimension n of the plant.
    pub fn n(&self) -> usize {
        self.n
    }

    /// The propagated vector at t = 0 for the plant state `x0`
    /// (z(0) = x0 − x_p(0), oscillator states appended).
    pub fn initial_state(&self, x0: &[f64]) -> [f64; MAX_STATES] {
        let n = self.n;
        let mut x = [0.0; MAX_STATES];
        x[..n].copy_from_slice(x0);
        if let Some(p) = &self.particular {
            p.add(0.0, &mut x[..n], -1.0);
        }
        if let Some((c, sn)) = self.x_osc {
            x[n] = c;
            x[n + 1] = sn;
        }
        x
    }

    /// The plant state at time `t` from the propagated vector `x`.
    pub fn true_state(&self, x: &[f64; MAX_STATES], t: f64) -> [f64; MAX_STATES] {
        let n = self.n;
        let mut xs = [0.0; MAX_STATES];
        xs[..n].copy_from_slice(&x[..n]);
        if let Some(p) = &self.particular {
            p.add(t, &mut xs[..n], 1.0);
        }
        xs
    }

    /// The disturbance d(t) (random profiles draw in time order).
    pub fn disturbance(&mut self, t: f64) -> f64 {
        self.dist.at(t)
    }

    /// Propagate `x` from `*now` to `t` with the held input `u_a` (nothing if
    /// `t` ≤ `*now`); `*now` ends at `t`. Before each sub-interval [from, end]
    /// with held disturbance d, `on_interval(self, x, from, end, d)` is called
    /// (the simulator's inter-sample grid). On error `*now` is the start of the
    /// failing interval.
    pub fn advance<F>(
        &mut self,
        x: &mut [f64; MAX_STATES],
        now: &mut f64,
        u_a: f64,
        t: f64,
        mut on_interval: F,
    ) -> Result<(), PropagationError>
    where
        F: FnMut(&mut Self, &[f64; MAX_STATES], f64, f64, f64),
    {
        while *now < t {
            let end = t.min(*now + self.max_hold).min(self.dist.next_break(*now));
            let end = if end <= *now { t } else { end };
            let d = match self.sine_offset {
                Some(offset) => offset,
                None => self.dist.at(0.5 * (*now + end)),
            };
            on_interval(self, x, *now, end, d);
            self.prop
                .advance(&mut x[..self.n_prop], u_a, d, end - *now)
                .map_err(|error| PropagationError { t: *now, error })?;
            *now = end;
        }
        Ok(())
    }

    /// As [`advance`](Self::advance) without the per-interval hook.
    pub fn advance_to(
        &mut self,
        x: &mut [f64; MAX_STATES],
        now: &mut f64,
        u_a: f64,
        t: f64,
    ) -> Result<(), PropagationError> {
        self.advance(x, now, u_a, t, |_, _, _, _, _| {})
    }

    /// The plant state at `tf` ≥ `from` without moving `x`: a copy propagated
    /// from `from` with the held `u_a` and `d` (None if the propagator fails).
    pub fn state_at(
        &self,
        x: &[f64; MAX_STATES],
        from: f64,
        u_a: f64,
        tf: f64,
        d: f64,
    ) -> Option<[f64; MAX_STATES]> {
        let mut z = *x;
        let dt = (tf - from).max(0.0);
        if dt > 0.0
            && self
                .prop
                .advance(&mut z[..self.n_prop], u_a, d, dt)
                .is_err()
        {
            return None;
        }
        Some(self.true_state(&z, tf))
    }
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
