//! Performance metrics over sampled closed-loop signals.
//!
//! Every function takes plain slices: sample times `t` (seconds, strictly increasing,
//! possibly non-uniform), an error signal `e` (reference minus output when tracking,
//! or the regulated output/state itself when regulating to 0), the control `u` and the
//! sliding variable `s`. Bad input (empty, mismatched lengths, NaN/inf, non-increasing
//! time) is a [`MetricsError`], never a panic.
//!
//! Conventions, used consistently everywhere:
//! - **Integrals** (IAE, ISE, ITAE) use the trapezoidal rule on the integrand samples
//!   (|e_k|, e_k², (t_k − t_0)|e_k|), which is valid for non-uniform `t`. Time is
//!   measured from `t[0]`.
//! - **Settling band** is `band_fraction × scale`, where `scale` is |e(t_0)| (the
//!   initial error: for a step from rest this *is* the reference step; when regulating
//!   to 0 it is the initial output) unless a scale is given explicitly.
//! - **Settling time** ([`settling_time`]) is the last time |e| leaves the band, found
//!   by linear interpolation between the last sample outside and the next one; `None`
//!   if the last sample is still outside ("never settles" within the run). In
//!   [`Metrics`] it is taken **per reference step**: the run is cut at every step of r
//!   (a change after which r stays constant), each segment settles from its start in
//!   a band of `band_fraction` × its step |Δr| (the first segment: × the scale), and
//!   the worst step is reported.
//! - **Chattering index** is Σ|u_k − u_{k−1}| divided by the time spanned (per second).
//! - **Steady state** starts when the last step settled, or at a fraction of the run
//!   when the signal never settles or when asked to.
//! - **|s| band** (default): the disturbance band, max |s| over the second half of
//!   each reference segment, where the reaching phase and its tail are over.
//! - **Stability** ([`Verdict`]): (a) e, u, s and the state errors x̃_i = x_i − x_ref,i·r
//!   are finite; (b) max |e| ≤ `bound_factor` × scale and max |x̃_i| ≤ `bound_factor`
//!   × state scale; (c) over the last `tail_fraction` of the run, max |e| ≤
//!   `final_tol_fraction` × scale, max |x̃_i| ≤ `final_tol_fraction` × state scale
//!   and, when `s_gain` = ‖Cs‖₁ is given, max |s| ≤ max(`final_tol_fraction` × ‖Cs‖₁
//!   × state scale, `s_floor`); (d) none of them grows (tail max ≤ max of the window
//!   before and its band). The state scale is max(‖x̃(t₀)‖∞, scale). With an
//!   inter-sample grid ([`FineSignals`]) e and the states are judged on it (it holds
//!   the sampling instants too): a ripple between the samples fails (c).

use serde::{Deserialize, Serialize};
use thiserror::Error;

mod options;
mod run;
mod signals;
mod verdict;

pub use options::{BandScale, MetricsOptions, SteadyState};
pub use run::{InterSample, Metrics, StepSettling, Verdict};
pub use signals::{FineSignals, Signals};

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MetricsError {
    /// A signal has no samples (or fewer than a metric needs).
    #[error("signal `{what}` has {got} samples, at least {need} needed")]
    TooShort {
        what: &'static str,
        got: usize,
        need: usize,
    },
    /// Two signals that must be sampled together have different lengths.
    #[error("signal `{what}` has {got} samples but `t` has {expected}")]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A NaN or infinite sample.
    #[error("signal `{what}` has a non-finite value ({value}) at sample {index}")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f64,
    },
    /// `t` is not strictly increasing.
    #[error(
        "time is not strictly increasing at sample {index} (t[{prev}] = {t_prev}, t[{index}] = {t_here})"
    )]
    NotIncreasing {
        index: usize,
        prev: usize,
        t_prev: f64,
        t_here: f64,
    },
    /// An option or argument is outside its allowed range.
    #[error("`{name}` = {value} is invalid: {allowed}")]
    InvalidParameter {
        name: &'static str,
        value: f64,
        allowed: &'static str,
    },
}

type Result<T> = std::result::Result<T, MetricsError>;

fn check_finite(what: &'static str, x: &[f64]) -> Result<()> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(MetricsError::NonFinite {
            what,
            index,
            value: x[index],
        }),
        None => Ok(()),
    }
}

fn check_len(what: &'static str, x: &[f64], need: usize) -> Result<()> {
    if x.len() < need {
        return Err(MetricsError::TooShort {
            what,
            got: x.len(),
            need,
        });
    }
    Ok(())
}

/// Checks that `t` is finite, strictly increasing and has at least `need` samples.
fn check_time(t: &[f64], need: usize) -> Result<()> {
    check_len("t", t, need)?;
    check_finite("t", t)?;
    for i in 1..t.len() {
        if t[i] <= t[i - 1] {
            return Err(MetricsError::NotIncreasing {
                index: i,
                prev: i - 1,
                t_prev: t[i - 1],
                t_here: t[i],
            });
        }
    }
    Ok(())
}

/// Checks a signal sampled at `t`: same length, finite.
fn check_signal(what: &'static str, t: &[f64], x: &[f64]) -> Result<()> {
    if x.len() != t.len() {
        return Err(MetricsError::LengthMismatch {
            what,
            expected: t.len(),
            got: x.len(),
        });
    }
    check_finite(what, x)
}

fn check_pair(t: &[f64], e: &[f64], need: usize) -> Result<()> {
    check_time(t, need)?;
    check_signal("e", t, e)
}

/// Trapezoidal integral of samples `f` over `t` (already validated).
fn trapz(t: &[f64], f: impl Fn(usize) -> f64) -> f64 {
    (1..t.len())
        .map(|k| 0.5 * (t[k] - t[k - 1]) * (f(k) + f(k - 1)))
        .sum()
}

/// Integral of absolute error, IAE = ∫ |e(t)| dt (trapezoidal rule).
pub fn iae(t: &[f64], e: &[f64]) -> Result<f64> {
    check_pair(t, e, 2)?;
    Ok(trapz(t, |k| e[k].abs()))
}

/// Integral of squared error, ISE = ∫ e(t)² dt (trapezoidal rule).
pub fn ise(t: &[f64], e: &[f64]) -> Result<f64> {
    check_pair(t, e, 2)?;
    Ok(trapz(t, |k| e[k] * e[k]))
}

/// Integral of time-weighted absolute error, ITAE = ∫ (t − t₀)|e(t)| dt (trapezoidal rule).
pub fn itae(t: &[f64], e: &[f64]) -> Result<f64> {
    check_pair(t, e, 2)?;
    let t0 = t[0];
    Ok(trapz(t, |k| (t[k] - t0) * e[k].abs()))
}

/// Settling time for an absolute band: the time (from `t[0]`) after which |e| ≤ `band`
/// for the rest of the run.
///
/// With j the last sample where |e_j| > band, the result is the linearly interpolated
/// instant between t_j and t_{j+1} where e crosses ±band; 0 if |e| never exceeds the
/// band; `None` if the last sample is outside the band (never settles in this run).
pub fn settling_time(t: &[f64], e: &[f64], band: f64) -> Result<Option<f64>> {
    check_pair(t, e, 1)?;
    if !(band.is_finite() && band > 0.0) {
        return Err(MetricsError::InvalidParameter {
            name: "band",
            value: band,
            allowed: "must be finite and > 0",
        });
    }
    let Some(j) = e.iter().rposition(|v| v.abs() > band) else {
        return Ok(Some(0.0));
    };
    if j + 1 == e.len() {
        return Ok(None);
    }
    let b = band.copysign(e[j]);
    // |e_j| > band ≥ |e_{j+1}|, so e_j ≠ e_{j+1} and the fraction lies in (0, 1].
    let frac = (e[j] - b) / (e[j] - e[j + 1]);
    Ok(Some(t[j] + frac * (t[j + 1] - t[j]) - t[0]))
}

/// The 2 % settling time relative to the initial error: band = 0.02·|e(t₀)|.
///
/// Errors if e(t₀) = 0 (the band would be empty); pass an explicit band to
/// [`settling_time`] in that case.
pub fn settling_time_2pct(t: &[f64], e: &[f64]) -> Result<Option<f64>> {
    check_pair(t, e, 1)?;
    let band = 0.02 * e[0].abs();
    if band == 0.0 {
        return Err(MetricsError::InvalidParameter {
            name: "e[0]",
            value: e[0],
            allowed: "initial error must be non-zero to define a relative band",
        });
    }
    settling_time(t, e, band)
}

/// Overshoot in percent of the initial error: 100 · max(0, max_k(−e_k·sign e₀)) / |e₀|.
///
/// For a step of the reference from rest (e = r − y, e₀ = the step) this is the usual
/// overshoot of y beyond r; when regulating to 0 it is how far the signal swings past
/// 0 relative to where it started. Errors if e₀ = 0.
pub fn overshoot_percent(e: &[f64]) -> Result<f64> {
    check_len("e", e, 1)?;
    check_finite("e", e)?;
    let e0 = e[0];
    if e0 == 0.0 {
        return Err(MetricsError::InvalidParameter {
            name: "e[0]",
            value: e0,
            allowed: "initial error must be non-zero to define overshoot",
        });
    }
    let beyond = e.iter().map(|v| -v * e0.signum()).fold(0.0_f64, f64::max);
    Ok(100.0 * beyond / e0.abs())
}

/// max_k |x_k|.
pub fn max_abs(x: &[f64]) -> Result<f64> {
    check_len("x", x, 1)?;
    check_finite("x", x)?;
    Ok(x.iter().fold(0.0_f64, |m, v| m.max(v.abs())))
}

/// Chattering index: Σ_k |u_k − u_{k−1}| / (t_last − t_first), in units of u per second.
///
/// A ±A square wave of frequency f gives 4·A·f; a constant gives 0.
pub fn chattering_index(t: &[f64], u: &[f64]) -> Result<f64> {
    check_time(t, 2)?;
    check_signal("u", t, u)?;
    let total: f64 = u.windows(2).map(|w| (w[1] - w[0]).abs()).sum();
    Ok(total / (t[t.len() - 1] - t[0]))
}

/// Index of the first sample with t_k ≥ `t_from` (absolute time), if any.
fn first_at_or_after(t: &[f64], t_from: f64) -> Option<usize> {
    t.iter().position(|&v| v >= t_from)
}

/// Chattering index over the samples with t ≥ `t_from` (absolute time); `None` if fewer
/// than two samples remain.
pub fn chattering_index_from(t: &[f64], u: &[f64], t_from: f64) -> Result<Option<f64>> {
    check_time(t, 2)?;
    check_signal("u", t, u)?;
    match first_at_or_after(t, t_from) {
        Some(i) if t.len() - i >= 2 => chattering_index(&t[i..], &u[i..]).map(Some),
        _ => Ok(None),
    }
}

/// max |x| over the samples with t ≥ `t_from` (absolute time); `None` if none remain.
pub fn max_abs_from(t: &[f64], x: &[f64], t_from: f64) -> Result<Option<f64>> {
    check_time(t, 1)?;
    check_signal("x", t, x)?;
    match first_at_or_after(t, t_from) {
        Some(i) => max_abs(&x[i..]).map(Some),
        None => Ok(None),
    }
}

/// Reaching and the |s| band after it: the first time (from `t[0]`) at which
/// |s| ≤ `reach_band`, and max |s| from that sample to the end.
///
/// `None` if |s| never enters the band. The returned max may exceed `reach_band`
/// when s leaves the band again (e.g. after a disturbance or lost frames).
pub fn s_band_after_reaching(t: &[f64], s: &[f64], reach_band: f64) -> Result<Option<SReach>> {
    check_time(t, 1)?;
    check_signal("s", t, s)?;
    if !(reach_band.is_finite() && reach_band >= 0.0) {
        return Err(MetricsError::InvalidParameter {
            name: "reach_band",
            value: reach_band,
            allowed: "must be finite and >= 0",
        });
    }
    Ok(s.iter()
        .position(|v| v.abs() <= reach_band)
        .map(|i| SReach {
            reach_time: t[i] - t[0],
            max_abs_s: s[i..].iter().fold(0.0_f64, |m, v| m.max(v.abs())),
        }))
}

/// Result of [`s_band_after_reaching`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SReach {
    /// First time (from t₀) with |s| ≤ the reaching band.
    pub reach_time: f64,
    /// max |s| from then on.
    pub max_abs_s: f64,
}

/// Final error: the last sample of `e` (signed).
pub fn final_error(e: &[f64]) -> Result<f64> {
    check_len("e", e, 1)?;
    check_finite("e", e)?;
    Ok(e[e.len() - 1])
}
