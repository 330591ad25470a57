//! Zero-order-hold discretisation and exact propagation (thesis eq. 3.3:
//! F = e^{Ah}, G = ∫₀ʰ e^{At} B dt).
//!
//! * [`expm`]: matrix exponential, scaling and squaring with Padé degree 3…13
//!   (Higham 2005, "The scaling and squaring method for the matrix exponential
//!   revisited"); relative accuracy ≈ 1e-15 for well-scaled matrices.
//! * [`c2d`]: F, G and G_d (disturbance) from one exponential of the augmented matrix
//!   [[A, B, D], [0, 0, 0], [0, 0, 0]]·h (Van Loan's block trick, as python-control's
//!   `c2d(sys, h, 'zoh')`).
//! * [`split_input`]: the input switches inside the period (actuation delay τ).
//! * [`Propagator`]: exact x(t+Δt) for constant u and d over any Δt, without heap
//!   allocation per call (for the simulator and the real-time plant emulator).

use super::model::{MAX_STATES, StateSpace};
use nalgebra::{DMatrix, DVector};

/// Why a discretisation or propagation was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DiscretizeError {
    #[error("sampling period h must be finite and > 0; got {0}")]
    Period(f64),
    #[error("delay tau must be finite and >= 0; got {0}")]
    Delay(f64),
    #[error(
        "delay tau = {tau} is not below the period h = {h}; write tau = l*h + tau_f \
         (l whole periods, 0 <= tau_f < h) and split at tau_f with inputs u(k-l), u(k-l-1)"
    )]
    DelayNotBelowPeriod { tau: f64, h: f64 },
    #[error("interval dt must be finite and >= 0; got {0}")]
    Interval(f64),
    #[error("matrix must be square and finite (got {rows} x {cols}, finite = {finite})")]
    BadMatrix {
        rows: usize,
        cols: usize,
        finite: bool,
    },
    #[error("state vector has {got} entries; the model has {expected}")]
    StateLen { expected: usize, got: usize },
    #[error("input u = {u} or disturbance d = {d} is not finite")]
    Input { u: f64, d: f64 },
    #[error("Padé denominator is singular (matrix too badly scaled)")]
    Singular,
    #[error("propagator horizon max_dt must be finite and > 0; got {0}")]
    Horizon(f64),
    #[error("plant too stiff for the propagator table: ||M|| max_dt = {0:e}; use a smaller max_dt")]
    TooStiff(f64),
    #[error("interval dt = {dt} s is more than {MAX_CHUNKS} x max_dt = {max_dt} s")]
    IntervalTooLong { dt: f64, max_dt: f64 },
}

// Padé coefficients b_0..b_m of the [m/m] approximant of e^x (Higham 2005, Table 2.3).
const PADE3: [f64; 4] = [120.0, 60.0, 12.0, 1.0];
const PADE5: [f64; 6] = [30240.0, 15120.0, 3360.0, 420.0, 30.0, 1.0];
const PADE7: [f64; 8] = [
    17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0, 1.0,
];
const PADE9: [f64; 10] = [
    17643225600.0,
    8821612800.0,
    2075673600.0,
    302702400.0,
    30270240.0,
    2162160.0,
    110880.0,
    3960.0,
    90.0,
    1.0,
];
const PADE13: [f64; 14] = [
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
];
// Largest 1-norm for which degree m needs no scaling (Higham 2005, Table 2.3).
const THETA: [(usize, f64); 4] = [
    (3, 1.495585217958292e-2),
    (5, 2.539_398_330_063_23e-1),
    (7, 9.504178996162932e-1),
    (9, 2.097847961257068e0),
];
const THETA13: f64 = 5.371920351148152e0;

fn norm1(a: &DMatrix<f64>) -> f64 {
    a.column_iter()
        .map(|c| c.iter().map(|x| x.abs()).sum::<f64>())
        .fold(0.0, f64::max)
}

/// Matrix exponential e^A of a square finite matrix.
///
/// Scaling and squaring with a Padé approximant of degree 3, 5, 7, 9 or 13 chosen
/// from ‖A‖₁ (Higham 2005, Algorithm 2.3, the one behind MATLAB `expm` and
/// scipy's pre-2023 `expm`). Errors on a non-square or non-finite matrix.
pub fn expm(a: &DMatrix<f64>) -> Result<DMatrix<f64>, DiscretizeError> {
    let (rows, cols) = a.shape();
    let finite = a.iter().all(|x| x.is_finite());
    if rows != cols || !finite || rows == 0 {
        return Err(DiscretizeError::BadMatrix { rows, cols, finite });
    }
    let n = rows;
    let id = DMatrix::<f64>::identity(n, n);
    let nrm = norm1(a);
    for &(m, theta) in &THETA {
        if nrm <= theta {
            let coeffs: &[f64] = match m {
                3 => &PADE3,
                5 => &PADE5,
                7 => &PADE7,
                _ => &PADE9,
            };
            return pade_low(a, coeffs, &id);
        }
    }
    // Degree 13 with scaling A / 2^s.
    let s = if nrm > THETA13 {
        (nrm / THETA13).log2().ceil().max(0.0) as i32
    } else {
        0
    };
    let a = a * 2f64.powi(-s);
    let b = &PADE13;
    let a2 = &a * &a;
    let a4 = &a2 * &a2;
    let a6 = &a4 * &a2;
    let u_inner = &a6 * (&a6 * b[13] + &a4 * b[11] + &a2 * b[9]);
    let u = &a * (u_inner + &a6 * b[7] + &a4 * b[5] + &a2 * b[3] + &id * b[1]);
    let v_inner = &a6 * (&a6 * b[12] + &a4 * b[10] + &a2 * b[8]);
    let v = v_inner + &a6 * b[6] + &a4 * b[4] + &a2 * b[2] + &id * b[0];
    let mut r = solve_pade(&u, &v)?;
    for _ in 0..s {
        r = &r * &r;
    }
    Ok(r)
}

fn pade_low(
    a: &DMatrix<f64>,
    b: &[f64],
    id: &DMatrix<f64>,
) -> Result<DMatrix<f64>, DiscretizeError> {
    let a2 = a * a;
    let mut pow = id.clone();
    let mut u_even = id * b[1];
    let mut v = id * b[0];
    let m = b.len() - 1;
    let mut k = 2;
    while k <= m {
        pow = &pow * &a2;
        v += &pow * b[k];
        u_even += &pow * b[k + 1];
        k += 2;
    }
    let u = a * u_even;
    solve_pade(&u, &v)
}

/// r = (V − U)⁻¹ (V + U).
fn solve_pade(u: &DMatrix<f64>, v: &DMatrix<f64>) -> Result<DMatrix<f64>, DiscretizeError> {
    let lu = (v - u).lu();
    lu.solve(&(v + u)).ok_or(DiscretizeError::Singular)
}

/// A ZOH-discretised model x(k+1) = F x(k) + G u(k) + G_d d(k), y = C x.
#[derive(Debug, Clone, PartialEq)]
pub struct Discrete {
    /// F = e^{Ah}.
    pub f: DMatrix<f64>,
    /// G = ∫₀ʰ e^{As} ds B.
    pub g: DVector<f64>,
    /// G_d = ∫₀ʰ e^{As} ds D (equals G for a matched disturbance).
    pub gd: DVector<f64>,
    /// C, copied from the continuous model.
    pub c: nalgebra::RowDVector<f64>,
    /// Sampling period h (s).
    pub h: f64,
}

impl Discrete {
    /// One period with constant u and d: F x + G u + G_d d.
    /// Errors if `x` has the wrong length.
    pub fn step(&self, x: &DVector<f64>, u: f64, d: f64) -> Result<DVector<f64>, DiscretizeError> {
        if x.len() != self.f.nrows() {
            return Err(DiscretizeError::StateLen {
                expected: self.f.nrows(),
                got: x.len(),
            });
        }
        Ok(&self.f * x + &self.g * u + &self.gd * d)
    }
}

/// Augmented generator [[A, B, D], [0, 0, 0], [0, 0, 0]] ((n+2)×(n+2)).
fn augmented(sys: &StateSpace) -> DMatrix<f64> {
    let n = sys.n();
    let mut m = DMatrix::zeros(n + 2, n + 2);
    m.view_mut((0, 0), (n, n)).copy_from(&sys.a);
    m.view_mut((0, n), (n, 1)).copy_from(&sys.b);
    m.view_mut((0, n + 1), (n, 1)).copy_from(&sys.d);
    m
}

/// (e^{At}, Γ_B(t), Γ_D(t)).
type PhiGamma = (DMatrix<f64>, DVector<f64>, DVector<f64>);

/// (e^{At}, Γ_B(t), Γ_D(t)) for t ≥ 0 from one exponential.
fn phi_gamma(sys: &StateSpace, t: f64) -> Result<PhiGamma, DiscretizeError> {
    let n = sys.n();
    let e = expm(&(augmented(sys) * t))?;
    Ok((
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, 1)).column(0).into_owned(),
        e.view((0, n + 1), (n, 1)).column(0).into_owned(),
    ))
}

fn check_period(h: f64) -> Result<(), DiscretizeError> {
    if h.is_finite() && h > 0.0 {
        Ok(())
    } else {
        Err(DiscretizeError::Period(h))
    }
}

/// ZOH discretisation at period `h` (python-control `c2d(sys, h, 'zoh')`).
///
/// Errors: h not finite or ≤ 0.
pub fn c2d(sys: &StateSpace, h: f64) -> Result<Discrete, DiscretizeError> {
    check_period(h)?;
    let (f, g, gd) = phi_gamma(sys, h)?;
    Ok(Discrete {
        f,
        g,
        gd,
        c: sys.c.clone(),
        h,
    })
}

/// Input matrices for an actuation instant τ inside the period.
///
/// The input applied over [kh, kh+τ) is the previous one `u_old`, over [kh+τ, (k+1)h)
/// the new one `u_new` (Åström & Wittenmark, "Computer-Controlled Systems", §2.3):
///
/// ```text
/// x(k+1) = F x(k) + G0(τ) u_new + G1(τ) u_old
/// G0(τ) = ∫₀^{h−τ} e^{As} ds B              (multiplies the NEW input)
/// G1(τ) = e^{A(h−τ)} ∫₀^τ e^{As} ds B       (multiplies the OLD input)
/// G0 + G1 = G
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct InputSplit {
    /// Actuation instant τ within the period (s).
    pub tau: f64,
    /// Multiplies the new input u(k) (applied from τ to h).
    pub g0: DVector<f64>,
    /// Multiplies the old input u(k−1) (applied from 0 to τ).
    pub g1: DVector<f64>,
}

/// G0(τ), G1(τ) for 0 ≤ τ < h (see [`InputSplit`]).
///
/// Errors: h ≤ 0, τ negative or not finite, and τ ≥ h ([`DiscretizeError::DelayNotBelowPeriod`]):
/// then the new input does not arrive within this period at all; reduce τ modulo h and
/// shift the input indices instead.
pub fn split_input(sys: &StateSpace, h: f64, tau: f64) -> Result<InputSplit, DiscretizeError> {
    check_period(h)?;
    if !tau.is_finite() || tau < 0.0 {
        return Err(DiscretizeError::Delay(tau));
    }
    if tau >= h {
        return Err(DiscretizeError::DelayNotBelowPeriod { tau, h });
    }
    let (phi_rest, g0, _) = phi_gamma(sys, h - tau)?;
    let (_, gamma_tau, _) = phi_gamma(sys, tau)?;
    Ok(InputSplit {
        tau,
        g0,
        g1: phi_rest * gamma_tau,
    })
}

/// Largest augmented size (n + 2) handled on the stack.
const MAX_AUG: usize = MAX_STATES + 2;
/// Target Taylor truncation error per call (relative to ‖[x; u; d]‖).
const TAYLOR_TOL: f64 = 1e-17;
/// Table spacing δ is chosen so that ‖M‖₁ δ/2 ≤ this.
const STEP_NORM: f64 = 0.05;
/// Cap on table entries (memory ≤ 4097 · 100 · 8 B ≈ 3.3 MB at n = 8).
const MAX_TABLE: usize = 4096;
/// Longest interval accepted by [`Propagator::advance`], in units of max_dt.
pub const MAX_CHUNKS: f64 = 1e6;

/// Exact propagation x(t+Δt) = e^{AΔt} x + Γ_B(Δt) u + Γ_D(Δt) d for constant u, d.
///
/// Built once per plant: a table E_k = exp(M kδ), k = 0..K, of the augmented generator
/// M = [[A, B, D], 0] on [0, max_dt] (δ = max_dt/K with ‖M‖₁δ/2 ≤ 0.05, K ≤ 4096).
/// A call with Δt = kδ + ε (|ε| ≤ δ/2) applies a Taylor series of exp(Mε) to the
/// vector [x; u; d] (Horner, p terms, p chosen so the truncation error is ≤ 1e-17) and
/// then E_k. Δt > max_dt is done in chunks of max_dt.
///
/// Cost per call (Δt ≤ max_dt): (p + 1)·n·(n+2) multiply-adds, p ≈ 9; 80 for n = 2,
/// about 0.1 µs optimised (≈ 4 M periods/s at two calls per period on the dev machine),
/// no heap allocation. Setup: about K + 1 small exponentials;
/// memory (K+1)·n·(n+2) doubles (DC motor, max_dt = 30 ms: ‖M‖₁ = 202, K = 61, 4 KB).
/// Accuracy: that of [`expm`] plus ~1e-16 per call.
#[derive(Debug, Clone)]
pub struct Propagator {
    n: usize,
    delta: f64,
    max_dt: f64,
    /// Top n rows of M, row-major n × m.
    generator: [[f64; MAX_AUG]; MAX_STATES],
    /// Top n rows of E_k, row-major, k-th block at k·n·m.
    table: Vec<f64>,
    terms: usize,
}

impl Propagator {
    /// Build for intervals up to `max_dt` per table lookup (typically the period h;
    /// longer intervals are allowed but cost one extra matrix-vector product per max_dt).
    pub fn new(sys: &StateSpace, max_dt: f64) -> Result<Self, DiscretizeError> {
        if !max_dt.is_finite() || max_dt <= 0.0 {
            return Err(DiscretizeError::Horizon(max_dt));
        }
        let n = sys.n();
        let m = n + 2;
        let aug = augmented(sys);
        let nrm = norm1(&aug);
        let k_count = ((nrm * max_dt / (2.0 * STEP_NORM)).ceil() as usize).clamp(1, MAX_TABLE);
        let delta = max_dt / k_count as f64;
        // Smallest p with x^{p+1}/(p+1)! · e^x ≤ tol, x = ‖M‖δ/2.
        let x = nrm * delta / 2.0;
        if x > 1.0 {
            return Err(DiscretizeError::TooStiff(nrm * max_dt));
        }
        let mut terms = 1;
        let mut term = x;
        while term * x.exp() > TAYLOR_TOL && terms < 30 {
            terms += 1;
            term *= x / terms as f64;
        }
        let mut generator = [[0.0; MAX_AUG]; MAX_STATES];
        for (i, row) in generator.iter_mut().enumerate().take(n) {
            for (j, v) in row.iter_mut().enumerate().take(m) {
                *v = aug[(i, j)];
            }
        }
        let mut table = Vec::with_capacity((k_count + 1) * n * m);
        let e_delta = expm(&(&aug * delta))?;
        let mut e = DMatrix::<f64>::identity(m, m);
        for k in 0..=k_count {
            if k > 0 {
                // Direct exponential every 16 steps keeps the products from drifting.
                e = if k % 16 == 0 {
                    expm(&(&aug * (delta * k as f64)))?
                } else {
                    &e * &e_delta
                };
            }
            for i in 0..n {
                for j in 0..m {
                    table.push(e[(i, j)]);
                }
            }
        }
        Ok(Self {
            n,
            delta,
            max_dt,
            generator,
            table,
            terms,
        })
    }

    /// Number of states.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Largest Δt served by one table lookup.
    pub fn max_dt(&self) -> f64 {
        self.max_dt
    }

    /// Advance `x` (length n) in place over `dt` ≥ 0 with constant `u` and `d`.
    ///
    /// Errors (state unchanged): wrong length, dt negative or not finite, u or d not finite.
    pub fn advance(&self, x: &mut [f64], u: f64, d: f64, dt: f64) -> Result<(), DiscretizeError> {
        if x.len() != self.n {
            return Err(DiscretizeError::StateLen {
                expected: self.n,
                got: x.len(),
            });
        }
        if !dt.is_finite() || dt < 0.0 {
            return Err(DiscretizeError::Interval(dt));
        }
        if dt > MAX_CHUNKS * self.max_dt {
            return Err(DiscretizeError::IntervalTooLong {
                dt,
                max_dt: self.max_dt,
            });
        }
        if !u.is_finite() || !d.is_finite() {
            return Err(DiscretizeError::Input { u, d });
        }
        let mut remaining = dt;
        while remaining > self.max_dt {
            self.chunk(x, u, d, self.max_dt);
            remaining -= self.max_dt;
        }
        self.chunk(x, u, d, remaining);
        Ok(())
    }

    /// Convenience: propagate an nalgebra vector (allocates the result).
    pub fn propagate(
        &self,
        x: &DVector<f64>,
        u: f64,
        d: f64,
        dt: f64,
    ) -> Result<DVector<f64>, DiscretizeError> {
        let mut out = x.clone();
        self.advance(out.as_mut_slice(), u, d, dt)?;
        Ok(out)
    }

    /// One table lookup plus a Taylor correction. Dispatches on n so that every
    /// loop and copy has a compile-time length (the runtime-length version spent
    /// ~30 % of its time in loop overhead and memcpy calls; docs/performance.md).
    #[inline]
    fn chunk(&self, x: &mut [f64], u: f64, d: f64, dt: f64) {
        match self.n {
            1 => self.chunk_n::<1>(x, u, d, dt),
            2 => self.chunk_n::<2>(x, u, d, dt),
            3 => self.chunk_n::<3>(x, u, d, dt),
            4 => self.chunk_n::<4>(x, u, d, dt),
            5 => self.chunk_n::<5>(x, u, d, dt),
            6 => self.chunk_n::<6>(x, u, d, dt),
            7 => self.chunk_n::<7>(x, u, d, dt),
            _ => self.chunk_n::<MAX_STATES>(x, u, d, dt),
        }
    }

    #[inline(always)]
    fn chunk_n<const N: usize>(&self, x: &mut [f64], u: f64, d: f64, dt: f64) {
        let m = N + 2;
        let x: &mut [f64; N] = match x.try_into() {
            Ok(x) => x,
            Err(_) => unreachable!("advance checked x.len() == n"),
        };
        let k = ((dt / self.delta).round() as usize).min(self.table.len() / (N * m) - 1);
        let eps = dt - k as f64 * self.delta;
        // z = [x; u; d]; v ← z + (ε/j) M v for j = p..1 (Horner for exp(Mε) z).
        let mut z = [0.0; MAX_AUG];
        z[..N].copy_from_slice(x);
        z[N] = u;
        z[N + 1] = d;
        let mut v = z;
        if eps != 0.0 {
            for j in (1..=self.terms).rev() {
                let c = eps / j as f64;
                let mut w = [0.0; N];
                for (i, wi) in w.iter_mut().enumerate() {
                    let row = &self.generator[i];
                    let mut acc = 0.0;
                    for l in 0..m {
                        acc += row[l] * v[l];
                    }
                    *wi = z[i] + c * acc;
                }
                v[..N].copy_from_slice(&w);
            }
        }
        let block = &self.table[k * N * m..(k + 1) * N * m];
        for (i, xi) in x.iter_mut().enumerate() {
            let row = &block[i * m..(i + 1) * m];
            let mut acc = 0.0;
            for l in 0..m {
                acc += row[l] * v[l];
            }
            *xi = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::model::Preset;

    #[test]
    fn expm_scalar_and_nilpotent() {
        for t in [-30.0, -1e-3, 0.0, 1e-9, 0.5, 3.0, 40.0] {
            let e = expm(&DMatrix::from_element(1, 1, t)).unwrap();
            let rel = (e[(0, 0)] - f64::exp(t)).abs() / f64::exp(t);
            // Squaring amplifies the relative error of tiny results (e^-30: ~3e-14).
            assert!(rel <= 1e-13, "t={t} rel={rel}");
        }
        // exp([[0, t], [0, 0]]) = [[1, t], [0, 1]] exactly.
        let e = expm(&DMatrix::from_row_slice(2, 2, &[0.0, 7.0, 0.0, 0.0])).unwrap();
        assert_eq!(e, DMatrix::from_row_slice(2, 2, &[1.0, 7.0, 0.0, 1.0]));
    }

    #[test]
    fn expm_rejects_bad_input() {
        assert!(matches!(
            expm(&DMatrix::zeros(2, 3)),
            Err(DiscretizeError::BadMatrix { .. })
        ));
        let nan = DMatrix::from_element(2, 2, f64::NAN);
        assert!(matches!(
            expm(&nan),
            Err(DiscretizeError::BadMatrix { finite: false, .. })
        ));
        assert!(expm(&DMatrix::zeros(0, 0)).is_err());
    }

    #[test]
    fn c2d_rejects_bad_period() {
        let m = Preset::WuChen.state_space();
        for h in [0.0, -0.03, f64::NAN, f64::INFINITY] {
            assert!(
                matches!(c2d(&m, h), Err(DiscretizeError::Period(_))),
                "h={h}"
            );
        }
    }

    #[test]
    fn split_sums_to_g_and_checks_tau() {
        let m = Preset::DcMotor.state_space();
        let d = c2d(&m, 0.03).unwrap();
        let s = split_input(&m, 0.03, 0.0064).unwrap();
        assert!((&s.g0 + &s.g1 - &d.g).norm() < 1e-15 * d.g.norm() * 10.0);
        let s0 = split_input(&m, 0.03, 0.0).unwrap();
        assert!((s0.g0 - &d.g).norm() < 1e-17 && s0.g1.norm() == 0.0);
        assert!(matches!(
            split_input(&m, 0.03, 0.03),
            Err(DiscretizeError::DelayNotBelowPeriod { .. })
        ));
        assert!(matches!(
            split_input(&m, 0.03, -1e-3),
            Err(DiscretizeError::Delay(_))
        ));
        assert!(matches!(
            split_input(&m, 0.03, f64::NAN),
            Err(DiscretizeError::Delay(_))
        ));
    }

    #[test]
    fn propagator_agrees_with_c2d_and_composes() {
        for p in Preset::ALL {
            let m = p.state_space();
            let h = 0.03;
            let prop = Propagator::new(&m, h).unwrap();
            let x0 = DVector::from_column_slice(&[0.7, -1.3]);
            for dt in [0.0, 1e-7, 0.0064, 0.0123456, h, 0.071] {
                let dd = if dt > 0.0 {
                    c2d(&m, dt).unwrap()
                } else {
                    c2d(&m, 1e-300).unwrap()
                };
                let want = dd.step(&x0, 2.5, -0.4).unwrap();
                let got = prop.propagate(&x0, 2.5, -0.4, dt).unwrap();
                let tol = 1e-13 * want.norm().max(1.0);
                assert!((&got - &want).norm() < tol, "{p} dt={dt}: {got} vs {want}");
            }
        }
    }

    #[test]
    fn propagator_rejects_bad_input() {
        let m = Preset::WuChen.state_space();
        assert!(matches!(
            Propagator::new(&m, 0.0),
            Err(DiscretizeError::Horizon(_))
        ));
        let p = Propagator::new(&m, 0.03).unwrap();
        let mut x = [1.0, 2.0];
        assert!(matches!(
            p.advance(&mut x, 0.0, 0.0, -1.0),
            Err(DiscretizeError::Interval(_))
        ));
        assert!(matches!(
            p.advance(&mut x, f64::NAN, 0.0, 0.01),
            Err(DiscretizeError::Input { .. })
        ));
        assert!(matches!(
            p.advance(&mut [1.0], 0.0, 0.0, 0.01),
            Err(DiscretizeError::StateLen { .. })
        ));
        assert!(matches!(
            p.advance(&mut x, 0.0, 0.0, 1e5),
            Err(DiscretizeError::IntervalTooLong { .. })
        ));
        assert_eq!(x, [1.0, 2.0]);
    }

    proptest::proptest! {
        /// Random 3-state plants: propagating dt1 then dt2 equals propagating dt1 + dt2,
        /// and e^{A t} e^{-A t} = I.
        #[test]
        fn propagation_composes(
            a in proptest::collection::vec(-5.0f64..5.0, 9),
            x in proptest::collection::vec(-1.0f64..1.0, 3),
            dt1 in 0.0f64..0.05,
            dt2 in 0.0f64..0.05,
            u in -2.0f64..2.0,
        ) {
            let sys = StateSpace::from_rows(
                &[a[0..3].to_vec(), a[3..6].to_vec(), a[6..9].to_vec()],
                &[0.0, 0.5, 1.0],
                &[1.0, 0.0, 0.0],
                &[1.0, 0.0, 0.0],
            ).unwrap();
            let p = Propagator::new(&sys, 0.03).unwrap();
            let x0 = DVector::from_vec(x);
            let two = p.propagate(&p.propagate(&x0, u, 0.3, dt1).unwrap(), u, 0.3, dt2).unwrap();
            let one = p.propagate(&x0, u, 0.3, dt1 + dt2).unwrap();
            proptest::prop_assert!((&two - &one).norm() <= 1e-12 * (1.0 + one.norm()));
            let at = &sys.a * (dt1 + dt2) * 10.0;
            let (ep, em) = (expm(&at).unwrap(), expm(&(-at)).unwrap());
            let err = (&ep * &em - DMatrix::<f64>::identity(3, 3)).norm();
            // Relative to the conditioning of the product.
            proptest::prop_assert!(err <= 1e-13 * ep.norm() * em.norm(), "err {}", err);
        }
    }
}
