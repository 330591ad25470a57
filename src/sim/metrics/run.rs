//! The metrics of one run ([`Metrics::compute`] and the structs it fills):
//! per-step settling, tail windows, the inter-sample grid.

use serde::{Deserialize, Serialize};

use super::signals::{maxabs, tail_windows};
use super::verdict::{Judge, stability_rule};
use super::*;

/// Stability verdict together with the rule that produced it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// True iff every clause of `rule` holds.
    pub stable: bool,
    /// The rule, with its numbers filled in.
    pub rule: String,
    /// Which clause failed (or "all clauses hold").
    pub reason: String,
}

/// Settling after one reference step (or from t₀ for the first segment).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepSettling {
    /// Start of the segment (s from t₀): t₀ or the step instant.
    pub at: f64,
    /// Scale of its band: the error scale for the first segment, |Δr| for a step.
    pub step: f64,
    /// Time from `at` after which |e| stays within band_fraction × step until the
    /// next step; `None` if it does not within the segment.
    pub settling: Option<f64>,
}

/// Metrics on the inter-sample grid (the exact plant between samples).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InterSample {
    /// Grid points per period and in all.
    pub per_period: usize,
    pub points: usize,
    pub iae: f64,
    /// Worst per-step settling time on the grid.
    pub settling_time: Option<f64>,
    pub settling_steps: Vec<StepSettling>,
    pub max_abs_e: f64,
    /// max |e| over the stability rule's tail (the ripple the samples may hide).
    pub tail_max_abs_e: f64,
    /// max |x̃_i| over the tail, per state.
    pub tail_max_abs_x: Vec<f64>,
}

/// All metrics of one run (the body of `summary.json`). Times are seconds from t₀.
///
/// Numeric fields are `None` when undefined (e.g. never settles, e₀ = 0 for overshoot)
/// or when the run diverged to a non-finite value (then `verdict.stable` is false).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub samples: usize,
    pub duration: f64,
    /// Scale of the settling band and of the stability rule.
    pub scale: f64,
    /// Settling band = band_fraction × scale.
    pub band: f64,
    /// Scale of the state errors in the stability rule.
    pub state_scale: f64,
    /// Tolerance on |s| over the tail in the stability rule (None: not judged).
    pub s_tol: Option<f64>,
    pub iae: Option<f64>,
    pub ise: Option<f64>,
    pub itae: Option<f64>,
    /// Worst settling time over the reference steps (per step in `settling_steps`),
    /// at the sampling instants.
    pub settling_time: Option<f64>,
    pub settling_steps: Vec<StepSettling>,
    pub overshoot_percent: Option<f64>,
    /// max |u|, the controller's command.
    pub max_abs_u: Option<f64>,
    /// max |u_a|, the input the actuator applied.
    pub max_abs_u_a: Option<f64>,
    /// Chattering index Σ|Δu| per second over the whole run.
    pub chattering: Option<f64>,
    /// Chattering index over the steady state.
    pub chattering_steady: Option<f64>,
    /// Start of the steady state (s from t₀) and how it was chosen.
    pub steady_start: f64,
    pub steady_rule: String,
    /// |s| band: the disturbance band (see `s_band_rule`).
    pub s_band: Option<f64>,
    pub s_band_rule: String,
    /// max |s| from the settling time on (what the band used to be; it includes the
    /// tail of the reaching phase).
    pub s_after_settling: Option<f64>,
    /// max |e| and max |x̃_i| over the stability rule's tail, at the samples.
    pub tail_max_abs_e: Option<f64>,
    pub tail_max_abs_x: Vec<f64>,
    pub final_error: Option<f64>,
    /// The same run between the samples, when the grid was computed.
    pub intersample: Option<InterSample>,
    pub verdict: Verdict,
}

/// Segments of a reference: maximal runs starting at t₀ or at a step, where a
/// step is a change of r after which r stays constant for a sample (or a change
/// at the last sample). A sine or ramp has no steps: one segment. Returns
/// (start, end exclusive) index pairs.
fn segments(r: &[f64], n: usize) -> Vec<(usize, usize)> {
    let mut starts = vec![0];
    if r.len() == n {
        for i in 1..n {
            if r[i] != r[i - 1] && (i + 1 == n || r[i + 1] == r[i]) {
                starts.push(i);
            }
        }
    }
    let mut v: Vec<(usize, usize)> = starts.windows(2).map(|w| (w[0], w[1])).collect();
    v.push((*starts.last().unwrap_or(&0), n));
    v
}

/// Per-segment settling (see [`StepSettling`]).
fn step_settling(
    t: &[f64],
    e: &[f64],
    r: &[f64],
    scale: f64,
    band_fraction: f64,
) -> Result<Vec<StepSettling>> {
    let mut out = Vec::new();
    let segs = segments(r, t.len());
    let only = segs.len() == 1;
    for (a, b) in segs {
        // a step on the last sample (or one sample before the next) has no time to settle
        if b - a < 2 && !only {
            continue;
        }
        let step = if a == 0 {
            scale
        } else {
            (r[a] - r[a - 1]).abs()
        };
        let settling = settling_time(&t[a..b], &e[a..b], band_fraction * step)?;
        out.push(StepSettling {
            at: t[a] - t[0],
            step,
            settling,
        });
    }
    Ok(out)
}

/// The worst of the per-step settling times (None if any step does not settle).
fn worst_settling(steps: &[StepSettling]) -> Option<f64> {
    steps
        .iter()
        .try_fold(0.0_f64, |m, s| s.settling.map(|v| m.max(v)))
}

impl Metrics {
    /// Gathers every metric from one run.
    ///
    /// Errors on structural problems (empty or too short, mismatched lengths, bad `t`,
    /// invalid options, zero scale). Non-finite samples are *not* an error: a
    /// diverged run is a result, so it gets `stable = false`, a reason naming the
    /// first bad sample, and `None` metrics.
    pub fn from_signals(tr: &Signals<'_>, opts: &MetricsOptions) -> Result<Metrics> {
        opts.validate()?;
        let t = tr.t;
        check_time(t, 2)?;
        for (what, x) in [("e", tr.e), ("u", tr.u), ("s", tr.s)] {
            if x.len() != t.len() {
                return Err(MetricsError::LengthMismatch {
                    what,
                    expected: t.len(),
                    got: x.len(),
                });
            }
        }
        for (what, x) in [("u_a", tr.u_a), ("r", tr.r)] {
            if !x.is_empty() && x.len() != t.len() {
                return Err(MetricsError::LengthMismatch {
                    what,
                    expected: t.len(),
                    got: x.len(),
                });
            }
        }
        if tr.x.iter().any(|x| x.len() != t.len()) {
            return Err(MetricsError::LengthMismatch {
                what: "x",
                expected: t.len(),
                got: tr
                    .x
                    .iter()
                    .map(Vec::len)
                    .find(|l| *l != t.len())
                    .unwrap_or(0),
            });
        }
        if let Some(f) = &tr.fine {
            check_time(f.t, 2)?;
            for (what, x) in [("fine.e", f.e), ("fine.r", f.r)] {
                if x.len() != f.t.len() {
                    return Err(MetricsError::LengthMismatch {
                        what,
                        expected: f.t.len(),
                        got: x.len(),
                    });
                }
            }
            if f.x.len() != tr.x.len() || f.x.iter().any(|x| x.len() != f.t.len()) {
                return Err(MetricsError::LengthMismatch {
                    what: "fine.x",
                    expected: f.t.len(),
                    got: f.x.first().map_or(0, Vec::len),
                });
            }
        }
        let n = t.len();
        let duration = t[n - 1] - t[0];
        let scale = match opts.scale {
            BandScale::Given(s) => s,
            BandScale::InitialError => {
                let e0 = tr.e[0];
                if !e0.is_finite() {
                    return Err(MetricsError::NonFinite {
                        what: "e",
                        index: 0,
                        value: e0,
                    });
                }
                if e0 == 0.0 {
                    return Err(MetricsError::InvalidParameter {
                        name: "e[0]",
                        value: e0,
                        allowed: "initial error is 0: give an explicit scale (BandScale::Given)",
                    });
                }
                e0.abs()
            }
        };
        let band = opts.band_fraction * scale;
        let x0 =
            tr.x.iter()
                .map(|x| x[0])
                .filter(|v| v.is_finite())
                .fold(0.0_f64, |m, v| m.max(v.abs()));
        let state_scale = opts.state_scale.unwrap_or(x0.max(scale));
        let s_tol = opts
            .s_gain
            .map(|g| (opts.final_tol_fraction * g * state_scale).max(opts.s_floor.unwrap_or(0.0)));
        let rule = stability_rule(opts, scale, band, state_scale, s_tol, tr);

        // (a): every signal finite (a diverged run is a result, not an error).
        let mut sampled: Vec<(String, &[f64])> =
            vec![("e".into(), tr.e), ("u".into(), tr.u), ("s".into(), tr.s)];
        sampled.extend(
            tr.x.iter()
                .enumerate()
                .map(|(i, x)| (format!("x{i}"), &x[..])),
        );
        let mut bad = sampled.iter().find_map(|(w, x)| {
            x.iter()
                .position(|v| !v.is_finite())
                .map(|i| (w.clone(), i, x[i], t[i]))
        });
        if bad.is_none()
            && let Some(f) = &tr.fine
        {
            let mut fs: Vec<(String, &[f64])> = vec![("e".into(), f.e)];
            fs.extend(
                f.x.iter()
                    .enumerate()
                    .map(|(i, x)| (format!("x{i}"), &x[..])),
            );
            bad = fs.iter().find_map(|(w, x)| {
                x.iter()
                    .position(|v| !v.is_finite())
                    .map(|i| (format!("{w} (between samples)"), i, x[i], f.t[i]))
            });
        }
        if let Some((what, index, value, at)) = bad {
            return Ok(Metrics {
                samples: n,
                duration,
                scale,
                band,
                state_scale,
                s_tol,
                iae: None,
                ise: None,
                itae: None,
                settling_time: None,
                settling_steps: Vec::new(),
                overshoot_percent: None,
                max_abs_u: None,
                max_abs_u_a: None,
                chattering: None,
                chattering_steady: None,
                steady_start: duration,
                steady_rule: "undefined: run diverged".into(),
                s_band: None,
                s_band_rule: "undefined: run diverged".into(),
                s_after_settling: None,
                tail_max_abs_e: None,
                tail_max_abs_x: Vec::new(),
                final_error: None,
                intersample: None,
                verdict: Verdict {
                    stable: false,
                    rule,
                    reason: format!(
                        "(a) fails: {what}[{index}] = {value} at t = {:.6} s",
                        at - t[0]
                    ),
                },
            });
        }

        let (e, u, s) = (tr.e, tr.u, tr.s);
        let steps = step_settling(t, e, tr.r, scale, opts.band_fraction)?;
        let settle = worst_settling(&steps);
        let overshoot = if e[0] != 0.0 {
            Some(overshoot_percent(e)?)
        } else {
            None
        };
        // The last segment's settling instant (absolute, from t₀) starts the steady state.
        let last_settle = steps.last().and_then(|st| st.settling.map(|v| st.at + v));
        let (steady_start, steady_rule) = match (opts.steady, last_settle) {
            (SteadyState::AfterSettling { .. }, Some(ts)) => (
                ts,
                "after the settling time (of the last reference step)".to_string(),
            ),
            (
                SteadyState::AfterSettling {
                    fallback_fraction: f,
                },
                None,
            ) => (
                f * duration,
                format!("never settles: after {:.0}% of the run", 100.0 * f),
            ),
            (SteadyState::Fraction(f), _) => {
                (f * duration, format!("after {:.0}% of the run", 100.0 * f))
            }
        };
        let s_after_settling = settle.and(max_abs_from(t, s, t[0] + steady_start)?);
        let (s_band, s_band_rule) = match (opts.s_reach_band, opts.steady) {
            (Some(b), _) => (
                s_band_after_reaching(t, s, b)?.map(|r| r.max_abs_s),
                format!("max|s| after |s| first enters {b:.4e}"),
            ),
            (None, SteadyState::Fraction(_)) => (
                max_abs_from(t, s, t[0] + steady_start)?,
                format!("max|s| in steady state ({steady_rule})"),
            ),
            (None, SteadyState::AfterSettling { .. }) => {
                let halves: Vec<f64> = segments(tr.r, n)
                    .into_iter()
                    .filter(|(a, b)| b - a >= 2)
                    .map(|(a, b)| maxabs(&s[a + (b - a) / 2..b]))
                    .collect();
                (
                    halves.into_iter().reduce(f64::max),
                    "disturbance band: max|s| over the second half of each reference segment \
                     (the reaching phase and its tail excluded)"
                        .to_string(),
                )
            }
        };
        let (i_tail, _) = tail_windows(t, opts.tail_fraction);
        let intersample = match &tr.fine {
            Some(f) => {
                let fsteps = step_settling(f.t, f.e, f.r, scale, opts.band_fraction)?;
                let (fi, _) = tail_windows(f.t, opts.tail_fraction);
                Some(InterSample {
                    per_period: f.per_period,
                    points: f.t.len(),
                    iae: iae(f.t, f.e)?,
                    settling_time: worst_settling(&fsteps),
                    settling_steps: fsteps,
                    max_abs_e: maxabs(f.e),
                    tail_max_abs_e: maxabs(&f.e[fi..]),
                    tail_max_abs_x: f.x.iter().map(|x| maxabs(&x[fi..])).collect(),
                })
            }
            None => None,
        };
        let judge = Judge {
            band,
            final_tol: opts.final_tol_fraction * scale,
            bound: opts.bound_factor * scale,
            x_band: opts.band_fraction * state_scale,
            x_final: opts.final_tol_fraction * state_scale,
            x_bound: opts.bound_factor * state_scale,
            s_tol,
            tail_fraction: opts.tail_fraction,
        };
        let verdict = judge.verdict(tr, rule);
        Ok(Metrics {
            samples: n,
            duration,
            scale,
            band,
            state_scale,
            s_tol,
            iae: Some(iae(t, e)?),
            ise: Some(ise(t, e)?),
            itae: Some(itae(t, e)?),
            settling_time: settle,
            settling_steps: steps,
            overshoot_percent: overshoot,
            max_abs_u: Some(max_abs(u)?),
            max_abs_u_a: if tr.u_a.is_empty() {
                None
            } else {
                tr.u_a
                    .iter()
                    .filter(|v| v.is_finite())
                    .fold(None, |m: Option<f64>, v| {
                        Some(m.unwrap_or(0.0).max(v.abs()))
                    })
            },
            chattering: Some(chattering_index(t, u)?),
            chattering_steady: chattering_index_from(t, u, t[0] + steady_start)?,
            steady_start,
            steady_rule,
            s_band,
            s_band_rule,
            s_after_settling,
            tail_max_abs_e: Some(maxabs(&e[i_tail..])),
            tail_max_abs_x: tr.x.iter().map(|x| maxabs(&x[i_tail..])).collect(),
            final_error: Some(final_error(e)?),
            intersample,
            verdict,
        })
    }
}
