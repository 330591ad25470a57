//! Options of [`Metrics`](super::Metrics): the settling band, the steady-state
//! start and the stability thresholds.

use serde::{Deserialize, Serialize};

use super::*;

/// How the settling band's scale is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BandScale {
    /// |e(t₀)|: the reference step (tracking from rest) or the initial output (regulation).
    InitialError,
    /// An explicit positive scale (e.g. |x₀| or the step size when e(t₀) = 0).
    Given(f64),
}

/// Where the steady state starts, for the steady-state chattering index and the |s| band.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SteadyState {
    /// At the settling time; at `fallback_fraction` of the run if it never settles.
    /// The |s| band is then taken over the second half of each reference segment.
    AfterSettling { fallback_fraction: f64 },
    /// Always at this fraction (0..1) of the run (chattering and |s| band alike).
    Fraction(f64),
}

/// Options for [`Metrics::from_signals`]; `Default` gives the values documented per field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MetricsOptions {
    /// Settling band as a fraction of the scale (default 0.02).
    pub band_fraction: f64,
    /// Scale of the band (default [`BandScale::InitialError`]).
    pub scale: BandScale,
    /// Steady-state start (default after settling, falling back to half the run).
    pub steady: SteadyState,
    /// If set, the |s| band is max |s| after |s| first enters this band; otherwise
    /// the disturbance band of [`SteadyState`] (default `None`).
    pub s_reach_band: Option<f64>,
    /// Fraction of the run, at its end, examined by the stability rule (default 0.1).
    pub tail_fraction: f64,
    /// Final tolerance as a fraction of the scale: stable needs max |e| over the tail
    /// ≤ this × scale, and likewise for each state error and s (default 0.05).
    pub final_tol_fraction: f64,
    /// Bound as a multiple of the scale: stable needs max |e| ≤ this × scale over the
    /// whole run, and likewise for each state error (default 100).
    pub bound_factor: f64,
    /// Scale of the state errors (default: max(‖x̃(t₀)‖∞, the error scale)).
    pub state_scale: Option<f64>,
    /// ‖Cs‖₁: s is judged against final_tol_fraction × ‖Cs‖₁ × state scale, the s a
    /// state error at the final tolerance can produce (default `None`: s is judged
    /// for finiteness and growth only).
    pub s_gain: Option<f64>,
    /// The band the reaching law guarantees: the s tolerance is at least this.
    pub s_floor: Option<f64>,
}

impl Default for MetricsOptions {
    fn default() -> Self {
        Self {
            band_fraction: 0.02,
            scale: BandScale::InitialError,
            steady: SteadyState::AfterSettling {
                fallback_fraction: 0.5,
            },
            s_reach_band: None,
            tail_fraction: 0.1,
            final_tol_fraction: 0.05,
            bound_factor: 100.0,
            state_scale: None,
            s_gain: None,
            s_floor: None,
        }
    }
}

impl MetricsOptions {
    pub(super) fn validate(&self) -> Result<()> {
        let frac = |name, v: f64, lo_open: bool| {
            let ok = v.is_finite() && v < 1.0 && if lo_open { v > 0.0 } else { v >= 0.0 };
            if ok {
                Ok(())
            } else {
                Err(MetricsError::InvalidParameter {
                    name,
                    value: v,
                    allowed: if lo_open {
                        "must be in (0, 1)"
                    } else {
                        "must be in [0, 1)"
                    },
                })
            }
        };
        let pos = |name, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(MetricsError::InvalidParameter {
                    name,
                    value: v,
                    allowed: "must be finite and > 0",
                })
            }
        };
        frac("band_fraction", self.band_fraction, true)?;
        frac("tail_fraction", self.tail_fraction, true)?;
        if self.tail_fraction > 0.5 {
            return Err(MetricsError::InvalidParameter {
                name: "tail_fraction",
                value: self.tail_fraction,
                allowed: "must be <= 0.5 (the rule compares the tail with the window before it)",
            });
        }
        pos("final_tol_fraction", self.final_tol_fraction)?;
        pos("bound_factor", self.bound_factor)?;
        if let BandScale::Given(s) = self.scale {
            pos("scale", s)?;
        }
        match self.steady {
            SteadyState::AfterSettling {
                fallback_fraction: f,
            } => frac("steady.fallback_fraction", f, false)?,
            SteadyState::Fraction(f) => frac("steady.fraction", f, false)?,
        }
        if let Some(b) = self.s_reach_band {
            pos("s_reach_band", b)?;
        }
        if let Some(v) = self.state_scale {
            pos("state_scale", v)?;
        }
        if let Some(v) = self.s_gain {
            pos("s_gain", v)?;
        }
        if let Some(v) = self.s_floor
            && !(v.is_finite() && v >= 0.0)
        {
            return Err(MetricsError::InvalidParameter {
                name: "s_floor",
                value: v,
                allowed: "must be finite and >= 0",
            });
        }
        Ok(())
    }
}
