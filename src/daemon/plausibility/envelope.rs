//! The physics envelope of a sample: how far the state can move in m periods.
//!
//! Between two samples m periods apart the plant integrates
//! x(k+m) = Φᵐ x(k) + ∫₀^{mh} e^{A(mh−s)} (B u(s) + D d(s)) ds, whatever
//! commands, holds, safe inputs or delays happened in between. With every
//! applied input within ±u_max (the plant's actuator clips to it) and every
//! disturbance within ±d_max ([`DisturbanceGen::bound`](crate::closedloop::signals::DisturbanceGen::bound)),
//! component i obeys
//!
//! |x_i(k+m) − (Φᵐ x(k))_i| ≤ Σ_{j<m} (|Φʲ| b)_i, with
//! b_i = u_max ∫₀ʰ |(e^{As}B)_i| ds + d_max ∫₀ʰ |(e^{As}D)_i| ds
//!
//! (|·| elementwise). A sample outside this bound, times (1 + margin) plus
//! 1e-5·(1 + |x|) for the f32 wire values, comes from no plant this model
//! describes: it is rejected before it reaches the law. Checked for m up to
//! [`MAX_PERIODS`]; after a longer gap only the bounds of [`Bounds`](super::Bounds) apply.

use nalgebra::{DMatrix, DVector};

use crate::control::discretize::expm;
use crate::control::model::{MAX_STATES, StateSpace};

use super::Implausible;

/// Longest gap (periods) between two samples the envelope is checked over.
pub const MAX_PERIODS: usize = 16;
/// Steps per period of the upper sum for ∫|e^{As}B|.
const STEPS: usize = 512;

type Mat = [[f64; MAX_STATES]; MAX_STATES];

/// Φᵐ and the bound for m = 1..=[`MAX_PERIODS`].
#[derive(Debug, Clone)]
pub struct Envelope {
    n: usize,
    margin: f64,
    /// phi[m-1] = Φᵐ.
    phi: Vec<Mat>,
    /// bound[m-1][i].
    bound: Vec<[f64; MAX_STATES]>,
}

impl Envelope {
    /// For `plant` (its `d` = the disturbance column the plant applies),
    /// period `h`, inputs within ±`u_max`, disturbances within ±`d_max` and a
    /// relative `margin`.
    pub fn new(
        plant: &StateSpace,
        h: f64,
        u_max: f64,
        d_max: f64,
        margin: f64,
    ) -> anyhow::Result<Envelope> {
        let n = plant.n();
        let phi1 = expm(&(&plant.a * h))?;
        let step = expm(&(&plant.a * (h / STEPS as f64)))?;
        // ∫₀ʰ |e^{As} v| ds per component, from above: each step contributes
        // the larger end value (exact bound where |f| is monotonic on a step,
        // ~1/STEPS too much otherwise).
        let integral = |v: &DVector<f64>| -> Vec<f64> {
            let mut acc = vec![0.0; n];
            let mut f = v.clone();
            for _ in 0..STEPS {
                let g = &step * &f;
                for i in 0..n {
                    acc[i] += f[i].abs().max(g[i].abs());
                }
                f = g;
            }
            acc.iter().map(|a| a * h / STEPS as f64).collect()
        };
        let gu = integral(&plant.b);
        let gd = integral(&plant.d);
        let mut b1 = [0.0; MAX_STATES];
        for i in 0..n {
            b1[i] = u_max * gu[i] + d_max * gd[i];
        }
        let to_arr = |m: &DMatrix<f64>| {
            let mut a = [[0.0; MAX_STATES]; MAX_STATES];
            for i in 0..n {
                for j in 0..n {
                    a[i][j] = m[(i, j)];
                }
            }
            a
        };
        let mut phi = Vec::with_capacity(MAX_PERIODS);
        let mut bound = Vec::with_capacity(MAX_PERIODS);
        // pow = Φʲ for j = 0, 1, ...; sum = Σ_{j<m} |Φʲ| b1
        let mut pow = DMatrix::<f64>::identity(n, n);
        let mut sum = [0.0; MAX_STATES];
        for _ in 0..MAX_PERIODS {
            for i in 0..n {
                sum[i] += (0..n).map(|j| pow[(i, j)].abs() * b1[j]).sum::<f64>();
            }
            pow = &phi1 * &pow;
            phi.push(to_arr(&pow));
            bound.push(sum);
        }
        if bound.iter().flatten().any(|b| !b.is_finite()) {
            anyhow::bail!("the physics envelope over {MAX_PERIODS} periods is not finite");
        }
        Ok(Envelope {
            n,
            margin,
            phi,
            bound,
        })
    }

    /// Bound on |x_i(k+m) − (Φᵐx(k))_i| before margins (None: m not checked).
    pub fn raw_bound(&self, m: u64, i: usize) -> Option<f64> {
        let m = usize::try_from(m)
            .ok()
            .filter(|m| (1..=MAX_PERIODS).contains(m))?;
        Some(self.bound[m - 1][i])
    }

    /// Component `i` of a sample m periods after the complete sample `prev`:
    /// inside the envelope, or implausible. m = 0 or m > [`MAX_PERIODS`]: not checked.
    pub fn check(&self, i: usize, value: f32, prev: &[f64], m: u64) -> Result<(), Implausible> {
        let Some(b) = self.raw_bound(m, i) else {
            return Ok(());
        };
        let phi = &self.phi[m as usize - 1];
        let predicted: f64 = (0..self.n).map(|j| phi[i][j] * prev[j]).sum();
        let v = f64::from(value);
        let bound = b * (1.0 + self.margin) + 1e-5 * (1.0 + v.abs() + predicted.abs());
        if (v - predicted).abs() <= bound {
            Ok(())
        } else {
            Err(Implausible::StateJump {
                index: i as u8,
                value,
                predicted,
                bound,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::discretize::Propagator;

    /// The DC motor preset with the disturbance on B (matched).
    fn motor() -> StateSpace {
        let src = "[plant]\npreset = \"dc-motor\"\nx0 = [0.0, 0.0]\n[timing]\nh = 0.03\n[law]\nkind = \
            \"bartoszewicz\"\npsi = 1500.0\n";
        let cfg = crate::config::LoopConfig::from_toml_str(src).expect("config");
        let p = cfg.plant.spec().build().expect("plant");
        StateSpace::new(p.a.clone(), p.b.clone(), p.c.clone(), p.b.clone()).expect("matched")
    }

    /// Any input sequence within the limits (bang-bang switching inside the
    /// period, the worst case for the bound) stays inside; a state beyond
    /// the bound is rejected.
    #[test]
    fn every_input_within_the_limits_stays_inside_and_more_is_rejected() {
        let p = motor();
        let (h, u_max, d_max) = (0.03, 10.0, 0.0);
        let env = Envelope::new(&p, h, u_max, d_max, 0.0).expect("envelope");
        let prop = Propagator::new(&p, h).expect("propagator");
        let x0 = [0.3, -2.0];
        for m in 1..=4u64 {
            for pattern in 0..16u32 {
                let mut x = x0;
                // m periods, each split in 4 quarters of ±u_max per the pattern bits
                for q in 0..(4 * m) {
                    let u = if pattern >> (q % 4) & 1 == 1 {
                        u_max
                    } else {
                        -u_max
                    };
                    prop.advance(&mut x, u, 0.0, h / 4.0).expect("advance");
                }
                for (i, xi) in x.iter().enumerate() {
                    env.check(i, *xi as f32, &x0, m)
                        .unwrap_or_else(|e| panic!("m {m} pattern {pattern}: {e}"));
                }
            }
            // the constant extreme input reaches the bound within a few per cent
            let mut x = x0;
            prop.advance(&mut x, u_max, 0.0, m as f64 * h)
                .expect("advance");
            let phi = &env.phi[m as usize - 1];
            let pred: f64 = phi[1][0] * x0[0] + phi[1][1] * x0[1];
            let b = env.raw_bound(m, 1).expect("bound");
            assert!(
                (x[1] - pred).abs() <= b && (x[1] - pred).abs() > 0.9 * b,
                "m {m}: |Δ| {} vs bound {b}",
                (x[1] - pred).abs()
            );
            let beyond = pred + 1.1 * b + 1e-3;
            assert!(matches!(
                env.check(1, beyond as f32, &x0, m),
                Err(Implausible::StateJump { index: 1, .. })
            ));
        }
        assert!(env.check(0, 1e30, &x0, 0).is_ok(), "m = 0 is not checked");
        assert!(
            env.check(0, 1e30, &x0, MAX_PERIODS as u64 + 1).is_ok(),
            "beyond the table: not checked"
        );
    }

    #[test]
    fn the_disturbance_bound_widens_the_envelope_and_the_margin_too() {
        let p = motor();
        let a = Envelope::new(&p, 0.03, 10.0, 0.0, 0.0).expect("envelope");
        let b = Envelope::new(&p, 0.03, 10.0, 2.0, 0.0).expect("envelope");
        let c = Envelope::new(&p, 0.03, 10.0, 0.0, 1.0).expect("envelope");
        let (ra, rb) = (a.raw_bound(1, 1).unwrap(), b.raw_bound(1, 1).unwrap());
        assert!(
            (rb / ra - 1.2).abs() < 1e-9,
            "matched disturbance adds d/u: {ra} {rb}"
        );
        let x0 = [0.0, 0.0];
        let just_out = (1.5 * ra) as f32;
        assert!(a.check(1, just_out, &x0, 1).is_err());
        assert!(c.check(1, just_out, &x0, 1).is_ok(), "margin 1 doubles it");
    }
}
