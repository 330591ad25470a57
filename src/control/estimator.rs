//! Multirate output-feedback state estimate (chapter 5, eq. 5.6).
//!
//! The output is sampled Λ times per control period φ = h (ζ = h/Λ, 5.3),
//! the input is held over the period. Over period k−1,
//! y_k = [y((k−1)h), y((k−1)h+ζ), …, y(kh−ζ)]ᵀ = Z0 x(k−1) + X0 u(k−1), so
//!
//! x̂(k) = F x(k−1) + G u(k−1) = H_y y_k + H_u u(k−1),
//! H_y = F (Z0ᵀZ0)⁻¹Z0ᵀ, H_u = G − H_y X0,
//!
//! exact (for no disturbance) one period after the first full stack.
//!
//! # Corrections to the printed equations
//! - (5.6) writes A_φ, B_φ for the discrete F_φ = e^{Ah}, G_φ; and the last
//!   row of X0 as C Σ_{i=0}^{N−1} A_ζ^i B_ζ: row j (j = 0..Λ−1) is
//!   C Σ_{i=0}^{j−1} F_ζ^i G_ζ, so the last row sums to Λ−2, and N means Λ.
//! - H_d d(k−1) needs the past disturbance, which a controller does not
//!   measure; we omit it (its effect is bounded like any matched disturbance).
//! - Section 5.5 uses ζ = 2 ms, φ = 6 ms (Λ = 3) but also "h = 30 ms" and the
//!   30 ms F, G: inconsistent; we take φ = h, the control period.
#![allow(clippy::needless_range_loop)] // index loops read like the equations
use nalgebra::{DMatrix, DVector, RowDVector};

use crate::control::error::LawError;
use crate::control::limits::MAX_STATES;
use crate::control::predictor::zoh_fixed;

pub use crate::control::limits::MAX_LAMBDA;

/// The estimator x̂(k) = H_y y_k + H_u u(k−1) (5.6).
#[derive(Debug, Clone)]
pub struct MultirateEstimator {
    n: usize,
    lambda: usize,
    /// n×Λ row-major
    hy: Vec<f64>,
    hu: Vec<f64>,
    f: Vec<f64>,
    g: Vec<f64>,
}

impl MultirateEstimator {
    /// From the continuous (A, B, C), the period h and Λ. F, G are the ZOH
    /// matrices at h; they are recomputed from (A, B) and must agree with the
    /// given ones to 1e-9 (guards against a mismatched context).
    pub fn new(
        a: &DMatrix<f64>,
        b: &DVector<f64>,
        c: &RowDVector<f64>,
        f: &DMatrix<f64>,
        g: &DVector<f64>,
        h: f64,
        lambda: usize,
    ) -> Result<Self, LawError> {
        let n = a.nrows();
        if n == 0 || n > MAX_STATES || a.ncols() != n || b.len() != n || c.len() != n {
            return Err(LawError::Design(format!(
                "multirate: A must be n×n with n in 1..={MAX_STATES}, B n×1, C 1×n (got A {}×{}, B {}, C {})",
                a.nrows(),
                a.ncols(),
                b.len(),
                c.len()
            )));
        }
        if !(1..=MAX_LAMBDA).contains(&lambda) {
            return Err(LawError::config(
                "lambda",
                lambda as f64,
                &format!("an integer in 1..={MAX_LAMBDA}"),
            ));
        }
        let af: Vec<f64> = (0..n * n).map(|i| a[(i / n, i % n)]).collect();
        let bf: Vec<f64> = b.iter().copied().collect();
        let mut phi = [0.0; MAX_STATES * MAX_STATES];
        let mut gam = [0.0; MAX_STATES];
        zoh_fixed(&af, &bf, n, h, &mut phi, &mut gam);
        let f_chk = DMatrix::from_row_slice(n, n, &phi[..n * n]);
        let g_chk = DVector::from_row_slice(&gam[..n]);
        let scale = 1.0 + f.abs().max() + g.abs().max();
        if f.shape() != (n, n)
            || g.len() != n
            || (&f_chk - f).abs().max() > 1e-9 * scale
            || (&g_chk - g).abs().max() > 1e-9 * scale
        {
            return Err(LawError::Design(
                "multirate: F, G are not the ZOH discretisation of (A, B) at h".into(),
            ));
        }
        zoh_fixed(&af, &bf, n, h / lambda as f64, &mut phi, &mut gam);
        let fz = DMatrix::from_row_slice(n, n, &phi[..n * n]);
        let gz = DVector::from_row_slice(&gam[..n]);
        let mut z0 = DMatrix::zeros(lambda, n);
        let mut x0 = DVector::zeros(lambda);
        let mut fpow = DMatrix::identity(n, n);
        let mut sum = DVector::zeros(n); // Σ_{i<j} Fζ^i Gζ
        for j in 0..lambda {
            let row = c * &fpow;
            z0.set_row(j, &row);
            x0[j] = (c * &sum)[0];
            sum += &fpow * &gz;
            fpow = &fz * fpow;
        }
        let gram = z0.transpose() * &z0;
        let inv = gram.clone().try_inverse().filter(|_| {
            let s = gram.singular_values();
            s.min() > 1e-12 * s.max()
        });
        let Some(inv) = inv else {
            return Err(LawError::config(
                "lambda",
                lambda as f64,
                "at least the observability index of (F_zeta, C): Z0 has rank < n",
            ));
        };
        let hy = f * inv * z0.transpose();
        let hu = g - &hy * &x0;
        Ok(MultirateEstimator {
            n,
            lambda,
            hy: (0..n * lambda)
                .map(|i| hy[(i / lambda, i % lambda)])
                .collect(),
            hu: hu.iter().copied().collect(),
            f: (0..n * n).map(|i| f[(i / n, i % n)]).collect(),
            g: g.iter().copied().collect(),
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn lambda(&self) -> usize {
        self.lambda
    }

    /// H_y (n×Λ).
    pub fn h_y(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(self.n, self.lambda, &self.hy)
    }

    /// H_u (n).
    pub fn h_u(&self) -> DVector<f64> {
        DVector::from_row_slice(&self.hu)
    }

    /// x̂(k) = H_y y_k + H_u u(k−1) into `out` (len ≥ n); `y` holds Λ samples
    /// (extra entries ignored, missing ones treated as absent terms).
    pub fn estimate(&self, y: &[f64], u_prev: f64, out: &mut [f64]) {
        for (r, o) in out.iter_mut().enumerate().take(self.n) {
            let mut acc = self.hu[r] * u_prev;
            for (j, yj) in y.iter().enumerate().take(self.lambda) {
                acc += self.hy[r * self.lambda + j] * yj;
            }
            *o = acc;
        }
    }

    /// Open-loop step x̂ ← F x̂ + G u, used when the output stack is lost.
    pub fn predict(&self, x: &mut [f64], u_prev: f64) {
        let n = self.n;
        let mut t = [0.0; MAX_STATES];
        for (r, tr) in t.iter_mut().enumerate().take(n) {
            let mut acc = self.g[r] * u_prev;
            for c in 0..n {
                acc += self.f[r * n + c] * x[c];
            }
            *tr = acc;
        }
        x[..n].copy_from_slice(&t[..n]);
    }
}
