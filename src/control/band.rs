//! Quasi-sliding-mode (QSM) bands promised by each reaching law, with the
//! parameter checks the thesis states (or omits) for each one.
//!
//! Every function returns the band as a half-width on |s(k)|, in the units of
//! s (i.e. of `Cs x`). Disturbance bounds are likewise in s units: the matched
//! disturbance d(k) enters the surface dynamics as `Cs G d(k)`, so pass
//! `|Cs G| * d_max` (see [`disturbance_in_s`]).
//!
//! # Corrections to the printed equations
//! - **(3.21), Gao.** The thesis writes |s(k)| ≤ εh/(2 − qh). That is the
//!   amplitude of the stable two-cycle s* → −s* of the *disturbance-free*
//!   reaching law (3.20): −s* = (1 − qh)s* − εh ⇒ s* = εh/(2 − qh). It is not
//!   an invariant set under a disturbance. We return it as [`GaoBand::thesis`]
//!   and also the band that holds after the first crossing with a disturbance
//!   |δ| ≤ δ_max in s units: once s changes sign, |s| ≤ εh + δ_max and that set
//!   is invariant ([`GaoBand::guaranteed`]); reaching requires εh > δ_max.
//!   The thesis's own DC-motor numbers (q = 30, ε = 2000, h = 0.03) give
//!   εh/(2 − qh) = 60/1.1 = 54.5, not the printed "|s(k)| ≤ 5".
//! - **(4.4)/(6.27), Bartoszewicz.** ψ d2/(ψ − d2) is the fixed point of
//!   |s| = |s|²/(ψ + |s|) + d2, i.e. the ultimate band of
//!   s(k+1) = (1 − q[s(k)]) s(k) + (d(k) − d1) with |d − d1| ≤ d2 and
//!   q\[s\] = ψ/(ψ + |s|). The thesis allows ψ ≥ d2; at ψ = d2 the band is
//!   infinite, so we require ψ > d2 strictly.
//! - **(6.23), random delay + loss.** The surface s = (1 − ᾱ)x'c(k) + ᾱ x'c(k−1)
//!   is a filter of x'c = Cs x − ς Cs x(k−1) with root −ᾱ/(1 − ᾱ): holding s in
//!   its band makes x'c(k+1) ≈ −ᾱ/(1 − ᾱ) x'c(k), which is stable only for
//!   ᾱ < 1/2 (matches the thesis's observation that 50 % loss fails). The band
//!   on x'c is then |s|_band / (1 − 2ᾱ) ([`RandomLossBand::xc`]).
use thiserror::Error;

/// A band parameter outside the range where the band exists.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BandError {
    /// `name` = `value` is outside `allowed`.
    #[error("{name} = {value} is out of range: must be {allowed}")]
    OutOfRange {
        name: &'static str,
        value: f64,
        allowed: &'static str,
    },
    /// A relation between parameters fails (e.g. ψ ≤ d2, 1 − qh ∉ (0,1)).
    #[error("{what}: {detail}")]
    Condition { what: &'static str, detail: String },
}

fn finite_pos(name: &'static str, v: f64) -> Result<f64, BandError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(BandError::OutOfRange {
            name,
            value: v,
            allowed: "finite and > 0",
        })
    }
}

fn finite_nonneg(name: &'static str, v: f64) -> Result<f64, BandError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(BandError::OutOfRange {
            name,
            value: v,
            allowed: "finite and >= 0",
        })
    }
}

/// Matched disturbance bound expressed in s units: |Cs G| d_max.
pub fn disturbance_in_s(cs_g: f64, d_max: f64) -> f64 {
    cs_g.abs() * d_max.abs()
}

/// Band of Gao's switching reaching law (3.20): s(k+1) = (1 − qh)s(k) − εh sgn s(k).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GaoBand {
    /// εh/(2 − qh), eq. (3.21) as printed: the disturbance-free two-cycle amplitude.
    pub thesis: f64,
    /// εh + δ_max: invariant after the first sign change of s, with disturbance.
    pub guaranteed: f64,
    /// 1 − qh, the contraction factor (must lie in (0, 1)).
    pub contraction: f64,
}

/// Gao band for q, ε, h and a disturbance bound `delta_max` in s units (0 for none).
///
/// Errors: q, ε, h not finite positive; 1 − qh ∉ (0, 1) (condition under 3.20);
/// εh ≤ δ_max (the switching term cannot dominate the disturbance, no reaching).
pub fn gao(q: f64, eps: f64, h: f64, delta_max: f64) -> Result<GaoBand, BandError> {
    let q = finite_pos("q", q)?;
    let eps = finite_pos("epsilon", eps)?;
    let h = finite_pos("h", h)?;
    let delta_max = finite_nonneg("delta_max", delta_max)?;
    let c = 1.0 - q * h;
    if !(c > 0.0 && c < 1.0) {
        return Err(BandError::Condition {
            what: "Gao reaching law needs 0 < 1 - q h < 1",
            detail: format!("q = {q}, h = {h} give 1 - q h = {c}"),
        });
    }
    if eps * h <= delta_max {
        return Err(BandError::Condition {
            what: "Gao reaching law needs epsilon h > disturbance bound",
            detail: format!("epsilon h = {} <= {delta_max}", eps * h),
        });
    }
    Ok(GaoBand {
        thesis: eps * h / (2.0 - q * h),
        guaranteed: eps * h + delta_max,
        contraction: c,
    })
}

/// Bartoszewicz's non-switching band ψ d2/(ψ − d2), eqs. (4.4), (6.27).
///
/// `d2` is the disturbance deviation from its mean d1, in s units.
/// Errors: ψ not finite positive, d2 negative/NaN, ψ ≤ d2.
pub fn bartoszewicz(psi: f64, d2: f64) -> Result<f64, BandError> {
    let psi = finite_pos("psi", psi)?;
    let d2 = finite_nonneg("d2", d2)?;
    if psi <= d2 {
        return Err(BandError::Condition {
            what: "Bartoszewicz reaching law needs psi > d2",
            detail: format!("psi = {psi}, d2 = {d2}"),
        });
    }
    Ok(psi * d2 / (psi - d2))
}

/// Band of the chapter-6 law (random delay + Bernoulli loss, 6.23–6.27).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RandomLossBand {
    /// Band on s, eq. (6.27): ψ d2/(ψ − d2).
    pub s: f64,
    /// Band on x'c = Cs x(k) − ς Cs x(k−1): s band/(1 − 2ᾱ).
    pub xc: f64,
    /// Root of the surface filter, −ᾱ/(1 − ᾱ) (see module doc).
    pub surface_root: f64,
}

/// The allowed range of ᾱ (`law.alpha_bar`), one text for the law and the config.
pub const ALPHA_BAR_RANGE: &str =
    "in [0, 0.5): the surface root -a/(1-a) of (6.23) leaves the unit disc at 0.5";

/// True iff ᾱ is in [`ALPHA_BAR_RANGE`].
pub fn alpha_bar_ok(alpha_bar: f64) -> bool {
    alpha_bar.is_finite() && (0.0..0.5).contains(&alpha_bar)
}

/// Chapter-6 band for ψ, d2 (s units) and the loss probability ᾱ.
///
/// Errors: as [`bartoszewicz`], and ᾱ ∉ [0, 0.5) (the surface root leaves the unit disc at 0.5).
pub fn random_loss(psi: f64, d2: f64, alpha_bar: f64) -> Result<RandomLossBand, BandError> {
    let s = bartoszewicz(psi, d2)?;
    if !alpha_bar_ok(alpha_bar) {
        return Err(BandError::OutOfRange {
            name: "alpha_bar",
            value: alpha_bar,
            allowed: ALPHA_BAR_RANGE,
        });
    }
    Ok(RandomLossBand {
        s,
        xc: s / (1.0 - 2.0 * alpha_bar),
        surface_root: -alpha_bar / (1.0 - alpha_bar),
    })
}

/// First-order Thiran/thesis parameter validity: τ' = τ/h must be in [0, 1) (3.5).
pub fn check_fractional_delay(name: &'static str, tau: f64, h: f64) -> Result<f64, BandError> {
    let h = finite_pos("h", h)?;
    let tau = finite_nonneg(name, tau)?;
    let tp = tau / h;
    if tp >= 1.0 {
        return Err(BandError::Condition {
            what: "fractional delay needs tau < h (3.5)",
            detail: format!("{name} = {tau} s, h = {h} s, tau/h = {tp}"),
        });
    }
    Ok(tp)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gao_thesis_numbers() {
        // q = 30, eps = 2000, h = 0.03: eps h = 60, 2 - qh = 1.1.
        let b = gao(30.0, 2000.0, 0.03, 0.0).unwrap();
        assert!((b.thesis - 60.0 / 1.1).abs() < 1e-12);
        assert!((b.contraction - 0.1).abs() < 1e-12);
        assert!(gao(40.0, 1.0, 0.03, 0.0).is_err()); // 1 - qh = -0.2
        assert!(gao(1.0, 1.0, 0.03, 0.5).is_err()); // eps h = 0.03 < 0.5
        assert!(gao(f64::NAN, 1.0, 0.03, 0.0).is_err());
    }

    #[test]
    fn bartoszewicz_fixed_point() {
        let b = bartoszewicz(100.0, 0.2).unwrap();
        // fixed point of |s| = s^2/(psi+|s|) + d2
        assert!((b * b / (100.0 + b) + 0.2 - b).abs() < 1e-12);
        assert!(bartoszewicz(0.2, 0.2).is_err());
        assert!(bartoszewicz(1.0, -0.1).is_err());
    }

    #[test]
    fn random_loss_limits() {
        assert!(random_loss(10.0, 0.1, 0.5).is_err());
        let b = random_loss(10.0, 0.1, 0.25).unwrap();
        assert!((b.xc - 2.0 * b.s).abs() < 1e-12);
        assert!((b.surface_root + 1.0 / 3.0).abs() < 1e-12);
    }
}
