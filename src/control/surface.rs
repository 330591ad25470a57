//! Sliding surfaces, evaluated on the scalar sequence σ(k) = Cs x(k).
//!
//! Every surface here is a linear filter of σ, so a law only needs, for the
//! next period, the split s(k+1) = c · Cs x(k+1) + r(k) into the coefficient
//! `c` of the new sample and the part `r` already known at k. The equivalent
//! control then solves c (Cs F x(k) + Cs G u(k)) + r = s_target.
//!
//! | kind                | s(k)                                                        | eq.          |
//! |---------------------|-------------------------------------------------------------|--------------|
//! | [`SurfaceKind::Plain`]       | σ(k)                                               | 3.11 (conventional) |
//! | [`SurfaceKind::ThesisThiran`]| σ(k) − α σ(k−1), α = τ'/(τ'+1)                     | 3.10, 3.18, 5.7, 7.13 |
//! | [`SurfaceKind::RandomLoss`]  | (1−ᾱ) x'c(k) + ᾱ x'c(k−1), x'c = σ(k) − ς σ(k−1)   | 6.7, 6.23    |
//! | [`SurfaceKind::ThiranAllpass`]| 2σ(k) − T_N(z) σ(k)                               | ours         |
//!
//! History starts at zero (σ(−1) = σ(−2) = 0), as the z-transform derivation assumes.
//!
//! # Corrections to the printed equations
//! - (3.18) prints "α Cs s x(k−1)"; the stray `s` is a typo for (3.10).
//! - What (3.10) really is: 1 − α z⁻¹ has DC gain 1/(1+τ') and DC group delay
//!   **−τ'**, i.e. s = Cs[x(k) + τ'(x(k) − x(k−1))]/(1+τ'): a first-order
//!   linear *extrapolation* of the delayed state by τ' samples, scaled by
//!   1/(1+τ'). (3.8) is Thiran's all-pole formula with D = τ', whose filter
//!   (1 − α)/(1 − α z⁻¹) delays by τ'; (3.15) uses its denominator 1 − α z⁻¹
//!   alone, the inverse of that delay up to the gain 1 − α, hence the advance.
//! - (6.23) has the root −ᾱ/(1−ᾱ): keeping s in its band makes
//!   x'c(k+1) ≈ −ᾱ/(1−ᾱ) x'c(k), oscillatory for any ᾱ > 0 and unstable for
//!   ᾱ ≥ 1/2 (the thesis reports failure at 50 % loss without naming the cause).
//! - The `ThiranAllpass` surface is not in the thesis. T_N is the order-N
//!   Thiran allpass for D = τ'_sc samples (unity DC gain, maximally flat group
//!   delay D); 2 − T_N(z) then has DC gain 1 and DC group delay −D, a fractional
//!   advance of the delayed sample, like (3.10) but without the 1/(1+τ') gain
//!   error. T_N is stable only for D > N − 1, so with τ' < 1 only N = 1 is
//!   usable; higher orders are for delays longer than N − 1 periods.

#![allow(clippy::needless_range_loop)] // index loops read like the equations

use crate::control::thiran::thiran_into;

pub use crate::control::limits::MAX_THIRAN_ORDER;

/// Which surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfaceKind {
    /// s = Cs x(k − τ'): the received state, uncompensated.
    Plain,
    /// s = Cs x(k) − α Cs x(k−1) (3.10).
    ThesisThiran,
    /// (6.23) with loss probability ᾱ ∈ [0, 0.5).
    RandomLoss { alpha_bar: f64 },
    /// 2σ − T_N σ, order N in 1..=MAX_THIRAN_ORDER.
    ThiranAllpass { order: usize },
}

/// The thesis's compensation parameter α(τ') = τ'/(τ'+1) (3.15); also ς (6.14),
/// α' (3.33), γ' (6.32), β' (7.20).
pub fn alpha(tau_frac: f64) -> f64 {
    tau_frac / (tau_frac + 1.0)
}

/// Result of one surface evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceEval {
    /// s(k)
    pub s: f64,
    /// coefficient of Cs x(k+1) in s(k+1)
    pub c_next: f64,
    /// known part of s(k+1)
    pub r_next: f64,
    /// α, ς or the Thiran a_N used this period
    pub alpha: f64,
}

/// A surface with its history. No allocation after construction.
#[derive(Debug, Clone)]
pub struct Surface {
    kind: SurfaceKind,
    /// σ(k−1), σ(k−2), … (index 0 = newest)
    sig: [f64; MAX_THIRAN_ORDER + 1],
    /// allpass outputs y(k−1), … (index 0 = newest)
    y: [f64; MAX_THIRAN_ORDER + 1],
}

/// Why a surface could not be evaluated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SurfaceError {
    /// Thiran order N needs D > N − 1 (stability); carries D.
    ThiranUnstable { d: f64, order: usize },
}

impl Surface {
    pub fn new(kind: SurfaceKind) -> Self {
        Surface {
            kind,
            sig: [0.0; MAX_THIRAN_ORDER + 1],
            y: [0.0; MAX_THIRAN_ORDER + 1],
        }
    }

    pub fn kind(&self) -> SurfaceKind {
        self.kind
    }

    pub fn reset(&mut self) {
        self.sig = [0.0; MAX_THIRAN_ORDER + 1];
        self.y = [0.0; MAX_THIRAN_ORDER + 1];
    }

    fn push(buf: &mut [f64; MAX_THIRAN_ORDER + 1], v: f64) {
        for i in (1..buf.len()).rev() {
            buf[i] = buf[i - 1];
        }
        buf[0] = v;
    }

    /// Evaluate s(k) for σ(k) = `sigma` and fractional delay `tau_frac` = τ_sc/h,
    /// and advance the history.
    pub fn step(&mut self, sigma: f64, tau_frac: f64) -> Result<SurfaceEval, SurfaceError> {
        let ev = match self.kind {
            SurfaceKind::Plain => SurfaceEval {
                s: sigma,
                c_next: 1.0,
                r_next: 0.0,
                alpha: 0.0,
            },
            SurfaceKind::ThesisThiran => {
                let a = alpha(tau_frac);
                // (3.10); next: σ(k+1) − α σ(k)
                SurfaceEval {
                    s: sigma - a * self.sig[0],
                    c_next: 1.0,
                    r_next: -a * sigma,
                    alpha: a,
                }
            }
            SurfaceKind::RandomLoss { alpha_bar: ab } => {
                let c = alpha(tau_frac); // ς (6.14)
                let xc = sigma - c * self.sig[0];
                let xc1 = self.sig[0] - c * self.sig[1];
                // (6.23); next: (1−ᾱ)(σ(k+1) − ς σ(k)) + ᾱ x'c(k)
                SurfaceEval {
                    s: (1.0 - ab) * xc + ab * xc1,
                    c_next: 1.0 - ab,
                    r_next: -(1.0 - ab) * c * sigma + ab * xc,
                    alpha: c,
                }
            }
            SurfaceKind::ThiranAllpass { order: n } => {
                let d = tau_frac;
                let mut a = [0.0; MAX_THIRAN_ORDER + 1];
                if n > MAX_THIRAN_ORDER || thiran_into(d, n, &mut a).is_err() {
                    return Err(SurfaceError::ThiranUnstable { d, order: n });
                }
                // y(k) = Σ_{j=0..N} a_{N−j} σ(k−j) − Σ_{j=1..N} a_j y(k−j)
                let mut yk = a[n] * sigma;
                for j in 1..=n {
                    yk += a[n - j] * self.sig[j - 1] - a[j] * self.y[j - 1];
                }
                // next: y(k+1) = a_N σ(k+1) + Σ_{j=1..N} a_{N−j} σ(k+1−j) − a_j y(k+1−j)
                // with σ(k+1−1) = σ(k) and y(k) the values just computed.
                let mut r = 0.0;
                for j in 1..=n {
                    let sj = if j == 1 { sigma } else { self.sig[j - 2] };
                    let yj = if j == 1 { yk } else { self.y[j - 2] };
                    r += a[n - j] * sj - a[j] * yj;
                }
                Self::push(&mut self.y, yk);
                SurfaceEval {
                    s: 2.0 * sigma - yk,
                    c_next: 2.0 - a[n],
                    r_next: -r,
                    alpha: a[n],
                }
            }
        };
        Self::push(&mut self.sig, sigma);
        Ok(ev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_alpha_is_thiran_a1_for_d_1_plus_2tau() {
        let tp = 0.213;
        let a = crate::control::thiran::thiran(1.0 + 2.0 * tp, 1).unwrap();
        assert!((a[1] + alpha(tp)).abs() < 1e-15);
    }

    #[test]
    fn allpass_surface_at_a_whole_period_is_the_pure_delay() {
        // D = N = 1: T_1(z) = z⁻¹ exactly, so s(k) = 2σ(k) − σ(k−1). The product
        // form of the coefficients is 0/0 here; this used to be refused as unstable.
        let mut sf = Surface::new(SurfaceKind::ThiranAllpass { order: 1 });
        let sig = [0.3, -1.2, 2.5, 0.7];
        let mut prev = 0.0;
        for &x in &sig {
            let ev = sf.step(x, 1.0).expect("D = 1 is stable for N = 1");
            assert!(
                (ev.s - (2.0 * x - prev)).abs() < 1e-15,
                "s = {} for sigma {x}, prev {prev}",
                ev.s
            );
            prev = x;
        }
        assert!(
            sf.step(0.0, 0.0).is_err(),
            "D = 0 (pole on the unit circle) is refused"
        );
    }
}
