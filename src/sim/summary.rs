//! `summary.json`: metrics of one run with the seed, the design, the
//! theoretical quasi-sliding band and the whole config echoed.

use serde::Serialize;

use super::engine::SimResult;
use super::metrics::{BandScale, FineSignals, Metrics, MetricsOptions, Signals, SteadyState};
use crate::closedloop::trace::{FineRow, TraceRow};
use crate::config::{Disturbance, LoopConfig};
use crate::control::band;
use crate::control::law::LawSpec;

/// The band the reaching law promises, with the rule used.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TheoryBand {
    /// Half-width of the band on |s| as the thesis states it (3.21 or 4.4).
    pub thesis: Option<f64>,
    /// Band that holds under the disturbance bound (Gao: εh + δ; Bartoszewicz: = thesis).
    pub guaranteed: Option<f64>,
    pub rule: String,
}

/// Body of summary.json.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub title: String,
    pub seed: u64,
    pub periods: u64,
    pub h: f64,
    pub law: String,
    pub cs: Vec<f64>,
    pub cs_rule: String,
    /// CsG, the control gain the laws divide by.
    pub cs_g: f64,
    /// Disturbance bound |d| ≤ d_max (input units) and in s units |CsG| d_max.
    pub d_max: f64,
    pub d2_s: f64,
    pub band: TheoryBand,
    pub stats: super::engine::RunStats,
    pub metrics: Metrics,
    pub warnings: Vec<String>,
    pub config: LoopConfig,
}

/// Bound on |d(t)| implied by the disturbance config (CSV: not known → 0 with a warning).
pub fn disturbance_bound(d: &Disturbance) -> Option<f64> {
    match d {
        Disturbance::None => Some(0.0),
        Disturbance::Constant { value, .. } | Disturbance::Step { value, .. } => Some(value.abs()),
        Disturbance::Sine {
            amplitude, offset, ..
        } => Some(amplitude.abs() + offset.abs()),
        Disturbance::Noise { std, .. } => Some(3.0 * std),
        Disturbance::Csv { .. } => None,
    }
}

/// Metrics options used everywhere (summary, sweeps, reproduce): the metric
/// module's defaults; the scale is |e(0)|, or max(|x0|∞, 1) when e(0) = 0;
/// `sim.steady_from`, when set, starts the steady state.
pub fn metrics_options(rows: &[TraceRow], cfg: &LoopConfig) -> MetricsOptions {
    let mut o = MetricsOptions::default();
    let e0 = rows.first().map_or(0.0, |r| r.e);
    if e0.is_nan() || e0.abs() <= 1e-12 {
        let s = cfg.plant.x0.iter().fold(1.0f64, |a, v| a.max(v.abs()));
        o.scale = BandScale::Given(s);
    }
    if let (Some(sf), Some(first), Some(last)) = (cfg.sim.steady_from, rows.first(), rows.last()) {
        let dur = last.t - first.t;
        if dur > 0.0 {
            o.steady = SteadyState::Fraction((sf / dur).clamp(0.0, 0.999));
        }
    }
    o
}

/// What the metrics need from the design besides the trace.
#[derive(Debug, Clone, Copy)]
pub struct LoopDesign<'a> {
    /// Steady state per unit reference, length n (the state errors are x − x_ref·r).
    pub x_ref: &'a [f64],
    /// Sliding gain Cs and CsG (the s tolerance of the stability rule).
    pub cs: &'a [f64],
    pub cs_g: f64,
}

/// Metrics of a simulated run: the trace, the inter-sample grid, the design.
pub fn run_metrics(cfg: &LoopConfig, res: &SimResult) -> anyhow::Result<Metrics> {
    loop_metrics(
        cfg,
        &res.rows,
        &res.fine,
        res.intersample,
        LoopDesign {
            x_ref: &res.x_ref,
            cs: &res.cs,
            cs_g: res.cs_g,
        },
    )
}

/// Metrics of a trace without an inter-sample grid (e.g. a bus run), judged
/// by the same rule with the design of `cfg`.
pub fn trace_metrics(cfg: &LoopConfig, rows: &[TraceRow]) -> anyhow::Result<Metrics> {
    let design = crate::closedloop::Design::new(cfg)?;
    let n = design.plant.n();
    let cs: Vec<f64> = design.cs.iter().copied().collect();
    let cs_g = (&design.cs * &design.disc.g)[0];
    loop_metrics(
        cfg,
        rows,
        &[],
        1,
        LoopDesign {
            x_ref: &design.x_ref[..n],
            cs: &cs,
            cs_g,
        },
    )
}

/// Metrics of a trace (and its inter-sample grid, possibly empty). `u`, `s`
/// and `u_a` of periods without a computed command are held from the previous
/// period (the actuator held too).
pub fn loop_metrics(
    cfg: &LoopConfig,
    rows: &[TraceRow],
    fine: &[FineRow],
    per_period: usize,
    design: LoopDesign<'_>,
) -> anyhow::Result<Metrics> {
    let mut opts = metrics_options(rows, cfg);
    let n = design.x_ref.len();
    let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
    let e: Vec<f64> = rows.iter().map(|r| r.e).collect();
    let r: Vec<f64> = rows.iter().map(|r| r.r).collect();
    let hold = |f: fn(&TraceRow) -> f64| {
        let mut last = 0.0;
        rows.iter()
            .map(|r| {
                let v = f(r);
                if v.is_nan() && r.x.iter().all(|x| x.is_finite()) {
                    last
                } else {
                    last = v;
                    v
                }
            })
            .collect::<Vec<f64>>()
    };
    let u = hold(|r| r.u);
    let s = hold(|r| r.s);
    let u_a = hold(|r| r.u_a);
    let x: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            rows.iter()
                .map(|r| r.x[i] - design.x_ref[i] * r.r)
                .collect()
        })
        .collect();
    let ft: Vec<f64> = fine.iter().map(|f| f.t).collect();
    let fe: Vec<f64> = fine.iter().map(|f| f.e).collect();
    let fr: Vec<f64> = fine.iter().map(|f| f.r).collect();
    let fx: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            fine.iter()
                .map(|f| f.x[i] - design.x_ref[i] * f.r)
                .collect()
        })
        .collect();
    opts.s_gain = Some(design.cs.iter().map(|c| c.abs()).sum::<f64>()).filter(|g| *g > 0.0);
    let d2_s =
        disturbance_bound(&cfg.disturbance).map_or(0.0, |d| band::disturbance_in_s(design.cs_g, d));
    opts.s_floor = theory_band(cfg, d2_s).guaranteed.filter(|b| b.is_finite());
    Ok(Metrics::from_signals(
        &Signals {
            t: &t,
            e: &e,
            u: &u,
            s: &s,
            u_a: &u_a,
            r: &r,
            x: &x,
            fine: (fine.len() >= 2).then_some(FineSignals {
                t: &ft,
                e: &fe,
                r: &fr,
                x: &fx,
                per_period,
            }),
        },
        &opts,
    )?)
}

/// The theoretical band for the configured law.
pub fn theory_band(cfg: &LoopConfig, d2_s: f64) -> TheoryBand {
    let h = cfg.timing.h;
    match &cfg.law {
        LawSpec::Conventional { q, epsilon, .. } | LawSpec::Gao { q, epsilon, .. } => {
            match band::gao(*q, *epsilon, h, d2_s) {
                Ok(b) => TheoryBand {
                    thesis: Some(b.thesis),
                    guaranteed: Some(b.guaranteed),
                    rule: format!(
                        "Gao: thesis (3.21) eps*h/(2-qh) = {:.4}; with |delta| <= {d2_s:.4}: eps*h + delta = \
                            {:.4}",
                        b.thesis, b.guaranteed
                    ),
                },
                Err(e) => TheoryBand {
                    thesis: Some(epsilon * h / (2.0 - q * h)),
                    guaranteed: None,
                    rule: format!("Gao: {e}"),
                },
            }
        }
        LawSpec::Bartoszewicz { psi, .. }
        | LawSpec::MultiPacket { psi, .. }
        | LawSpec::Multirate { psi, .. }
        | LawSpec::RandomDelay { psi, .. } => match band::bartoszewicz(*psi, d2_s) {
            Ok(b) => TheoryBand {
                thesis: Some(b),
                guaranteed: Some(b),
                rule: format!("Bartoszewicz (4.4): psi*d2/(psi-d2) with d2 = {d2_s:.4} (s units)"),
            },
            Err(e) => TheoryBand {
                thesis: None,
                guaranteed: None,
                rule: format!("Bartoszewicz: {e}"),
            },
        },
    }
}

/// Summarise a finished run.
pub fn summarize(cfg: &LoopConfig, res: &SimResult) -> anyhow::Result<Summary> {
    let metrics = run_metrics(cfg, res)?;
    let design = crate::closedloop::Design::new(cfg)?;
    let cs_g = (&design.cs * &design.disc.g)[0];
    let mut warnings = Vec::new();
    let d_max = disturbance_bound(&cfg.disturbance).unwrap_or_else(|| {
        warnings
            .push("disturbance bound unknown (CSV profile): band computed with d_max = 0".into());
        0.0
    });
    let d2_s = band::disturbance_in_s(cs_g, d_max);
    let band = theory_band(cfg, d2_s);
    if band.guaranteed.is_none() {
        warnings.push(format!("no guaranteed band: {}", band.rule));
    }
    if res.stats.diverged {
        warnings.push(format!(
            "run diverged at period {:?}",
            res.stats.diverged_at
        ));
    }
    Ok(Summary {
        title: cfg.title.clone(),
        seed: cfg.sim.seed,
        periods: res.stats.periods,
        h: cfg.timing.h,
        law: cfg.law.kind().to_string(),
        cs: res.cs.clone(),
        cs_rule: res.cs_rule.clone(),
        cs_g,
        d_max,
        d2_s,
        band,
        stats: res.stats,
        metrics,
        warnings,
        config: cfg.clone(),
    })
}
