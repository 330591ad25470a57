//! Model-based delay predictor (beyond the thesis): advance the received state
//! x(k_s h) over the measured delay to the instant the new input will act,
//! using the continuous model (A, B) and the inputs already sent.
//!
//! Timing model (the thesis's, 3.1–3.6): the sensor samples at k h; the
//! controller computes u(k) when the sample arrives, at k h + τ_sc, and the
//! actuator applies it at t_k = k h + τ_sc + τ_ca, holding it until the next
//! input acts. The predictor returns x̂(t_k) = x(t_k) exactly (for a perfect
//! model and no disturbance), so that with a constant delay
//! x̂(k+1) = F x̂(k) + G u(k) and the delay-free design applies unchanged.
//!
//! The hot path does no heap allocation: each segment is propagated with the
//! plant's table-based [`Propagator`] (built once, max_dt = h), which is 3–13×
//! cheaper than an exponential per segment (docs/performance.md, profile).
//! [`zoh_fixed`], a stack-array matrix exponential, stays for the multirate
//! estimator's design-time matrices.

#![allow(clippy::needless_range_loop)] // index loops read like the equations

use crate::control::discretize::{DiscretizeError, Propagator};
use crate::control::model::StateSpace;

use crate::control::limits::{MAX_DELAY_PERIODS, MAX_STATES};
const M: usize = MAX_STATES + 1;
/// Inputs remembered: one per period of the longest delay a law accepts.
const HIST: usize = MAX_DELAY_PERIODS as usize;

/// ZOH over `dt` of ẋ = A x + B u with A (n×n, row-major in `a`) and B (`b`):
/// writes Φ = e^{A dt} (row-major n×n into `phi`) and Γ = ∫_0^dt e^{A s} B ds
/// into `gam`, from the exponential of [[A, B], [0, 0]] dt.
/// Panics if the slices are shorter than n·n / n (programming error).
pub fn zoh_fixed(a: &[f64], b: &[f64], n: usize, dt: f64, phi: &mut [f64], gam: &mut [f64]) {
    debug_assert!(n <= MAX_STATES && a.len() >= n * n && b.len() >= n);
    let m = n + 1;
    let mut e = [0.0; M * M];
    for i in 0..n {
        for j in 0..n {
            e[i * m + j] = a[i * n + j] * dt;
        }
        e[i * m + n] = b[i] * dt;
    }
    // scale so that the 1-norm is ≤ 0.5
    let mut norm: f64 = 0.0;
    for j in 0..m {
        let c: f64 = (0..m).map(|i| e[i * m + j].abs()).sum();
        norm = norm.max(c);
    }
    let mut squarings = 0u32;
    if norm > 0.5 {
        squarings = (norm / 0.5).log2().ceil() as u32;
        let sc = 0.5f64.powi(squarings as i32);
        for v in e.iter_mut().take(m * m) {
            *v *= sc;
        }
    }
    // Taylor series to degree 14: error < 0.5^15/15! ≈ 2e-17 relative
    let mut r = [0.0; M * M];
    let mut term = [0.0; M * M];
    let mut tmp = [0.0; M * M];
    for i in 0..m {
        r[i * m + i] = 1.0;
        term[i * m + i] = 1.0;
    }
    for kk in 1..=14 {
        matmul(&term, &e, &mut tmp, m);
        let inv = 1.0 / kk as f64;
        for idx in 0..m * m {
            term[idx] = tmp[idx] * inv;
            r[idx] += term[idx];
        }
    }
    for _ in 0..squarings {
        matmul(&r, &r, &mut tmp, m);
        r[..m * m].copy_from_slice(&tmp[..m * m]);
    }
    for i in 0..n {
        for j in 0..n {
            phi[i * n + j] = r[i * m + j];
        }
        gam[i] = r[i * m + n];
    }
}

fn matmul(x: &[f64], y: &[f64], out: &mut [f64], m: usize) {
    for i in 0..m {
        for j in 0..m {
            let mut acc = 0.0;
            for l in 0..m {
                acc += x[i * m + l] * y[l * m + j];
            }
            out[i * m + j] = acc;
        }
    }
}

/// Advances received samples over the network delay with the model (A, B).
#[derive(Debug, Clone)]
pub struct Predictor {
    n: usize,
    h: f64,
    prop: Propagator,
    /// ring of (period j, u(j), actuation offset τ_sc(j) + τ_ca(j) after j h)
    hist: [(u64, f64, f64); HIST],
    len: usize,
    head: usize,
}

impl Predictor {
    /// `a` row-major n×n, `b` length n, control period `h` (s).
    pub fn new(
        a: &[f64],
        b: &[f64],
        n: usize,
        h: f64,
    ) -> Result<Self, crate::control::error::LawError> {
        use crate::control::error::LawError;
        if n == 0 || n > MAX_STATES || a.len() != n * n || b.len() != n {
            return Err(LawError::Design(format!(
                "predictor: need 1 <= n <= {MAX_STATES}, A n×n, B n×1"
            )));
        }
        if !(h.is_finite() && h > 0.0) {
            return Err(LawError::config("h", h, "finite and > 0 (seconds)"));
        }
        if a.iter().chain(b).any(|v| !v.is_finite()) {
            return Err(LawError::Design(
                "predictor: A or B contains a non-finite entry".into(),
            ));
        }
        let rows: Vec<Vec<f64>> = a.chunks(n).map(<[f64]>::to_vec).collect();
        let zeros = vec![0.0; n];
        let sys = StateSpace::from_rows(&rows, b, &zeros, &zeros)
            .map_err(|e| LawError::Design(format!("predictor: {e}")))?;
        let prop =
            Propagator::new(&sys, h).map_err(|e| LawError::Design(format!("predictor: {e}")))?;
        Ok(Predictor {
            n,
            h,
            prop,
            hist: [(0, 0.0, 0.0); HIST],
            len: 0,
            head: 0,
        })
    }

    /// Forget the inputs sent.
    pub fn reset(&mut self) {
        self.len = 0;
        self.head = 0;
    }

    /// Record that u(k) was sent at period k and will act `offset` s after k h.
    pub fn push(&mut self, k: u64, u: f64, offset: f64) {
        self.hist[self.head] = (k, u, offset);
        self.head = (self.head + 1) % HIST;
        self.len = (self.len + 1).min(HIST);
    }

    /// Predict the state at `horizon` seconds after the sample instant
    /// `sample_k` h, from the sampled state `x`, writing it into `out`.
    /// The input in effect at each instant is the one that arrived last
    /// (0 before the first); arrival = j h + offset(j).
    /// Panics if `x` or `out` is shorter than n. Errors only for a horizon or an
    /// input the propagator refuses (not finite, or > 10^6 h).
    pub fn advance(
        &self,
        x: &[f64],
        sample_k: u64,
        horizon: f64,
        out: &mut [f64],
    ) -> Result<(), DiscretizeError> {
        let n = self.n;
        out[..n].copy_from_slice(&x[..n]);
        if horizon.is_nan() || horizon <= 0.0 {
            return Ok(());
        }
        // (arrival time relative to the sample, value), sorted by arrival
        let mut ev = [(0.0f64, 0.0f64); HIST];
        for i in 0..self.len {
            let idx = (self.head + HIST - self.len + i) % HIST;
            let (j, u, off) = self.hist[idx];
            ev[i] = ((j as f64 - sample_k as f64) * self.h + off, u);
        }
        let ev = &mut ev[..self.len];
        for i in 1..ev.len() {
            let mut j = i;
            while j > 0 && ev[j - 1].0 > ev[j].0 {
                ev.swap(j - 1, j);
                j -= 1;
            }
        }
        let mut u_now = 0.0;
        let mut t = 0.0;
        let out = &mut out[..n];
        for &(te, u) in ev.iter() {
            if te <= 0.0 {
                u_now = u;
                continue;
            }
            if te >= horizon {
                break;
            }
            self.prop.advance(out, u_now, 0.0, te - t)?;
            t = te;
            u_now = u;
        }
        if horizon > t {
            self.prop.advance(out, u_now, 0.0, horizon - t)?;
        }
        Ok(())
    }
}
