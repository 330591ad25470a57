//! How closely a bus run matches the offline simulation of the same config,
//! and the statistics of the delays the daemons measured.

use std::collections::HashMap;
use std::io::BufRead;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

use crate::closedloop::trace::TraceRow;
use crate::config::LoopConfig;
use crate::sim::metrics::Metrics;
use crate::sim::summary::trace_metrics;

/// Tracking figures of one run over the compared window.
#[derive(Debug, Clone, Serialize)]
pub struct RunFigures {
    pub periods: usize,
    /// Half-width of the settling band (2 % of the step).
    pub settling_band: f64,
    pub iae: Option<f64>,
    /// Worst settling time over the reference steps, each measured from its step.
    pub settling_time: Option<f64>,
    /// When the last reference step settled (s from t₀).
    pub settled_at: Option<f64>,
    pub overshoot_percent: Option<f64>,
    pub max_abs_u: Option<f64>,
    pub max_abs_u_a: Option<f64>,
    pub s_band: Option<f64>,
    pub final_error: Option<f64>,
    pub stable: bool,
    pub verdict: String,
}

impl RunFigures {
    fn of(rows: &[TraceRow], cfg: &LoopConfig) -> anyhow::Result<RunFigures> {
        let m: Metrics = trace_metrics(cfg, rows).context("tracking metrics")?;
        Ok(RunFigures {
            periods: rows.len(),
            settling_band: m.band,
            iae: m.iae,
            settling_time: m.settling_time,
            settled_at: m
                .settling_steps
                .last()
                .and_then(|st| st.settling.map(|v| st.at + v)),
            overshoot_percent: m.overshoot_percent,
            max_abs_u: m.max_abs_u,
            max_abs_u_a: m.max_abs_u_a,
            s_band: m.s_band,
            final_error: m.final_error,
            stable: m.verdict.stable,
            verdict: m.verdict.reason.clone(),
        })
    }
}

/// Bus run vs simulation on the common grid t = k·h.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Periods present in both traces (k = 0 ..).
    pub common_periods: usize,
    pub window_s: f64,
    pub bus: RunFigures,
    pub sim: RunFigures,
    /// IAE(bus) / IAE(sim).
    pub iae_ratio: Option<f64>,
    /// Settling time difference bus − sim (s).
    pub settling_diff: Option<f64>,
    pub max_abs_dy: f64,
    pub t_max_abs_dy: f64,
    pub rms_dy: f64,
    /// max |Δy| after both runs settled (from the later settling time on).
    pub max_abs_dy_settled: Option<f64>,
    pub max_abs_du: f64,
    pub rms_du: f64,
}

/// Compare `bus` and `sim` rows with k < `periods` (both truncated to it).
pub fn compare(
    bus: &[TraceRow],
    sim: &[TraceRow],
    periods: usize,
    cfg: &LoopConfig,
) -> anyhow::Result<Comparison> {
    let by_k: HashMap<u64, &TraceRow> = sim.iter().map(|r| (r.k, r)).collect();
    let bus_w: Vec<TraceRow> = bus
        .iter()
        .filter(|r| (r.k as usize) < periods && by_k.contains_key(&r.k))
        .copied()
        .collect();
    anyhow::ensure!(
        bus_w.len() >= 2,
        "the bus trace has {} periods in common with the simulation (need >= 2)",
        bus_w.len()
    );
    let sim_w: Vec<TraceRow> = bus_w.iter().map(|r| *by_k[&r.k]).collect();
    let bus_f = RunFigures::of(&bus_w, cfg)?;
    let sim_f = RunFigures::of(&sim_w, cfg)?;
    let settled_from = match (bus_f.settled_at, sim_f.settled_at) {
        (Some(a), Some(b)) => Some(a.max(b)),
        _ => None,
    };
    let (mut max_dy, mut t_max, mut ss_dy, mut max_du, mut ss_du, mut n_du) =
        (0.0f64, 0.0, 0.0, 0.0f64, 0.0, 0usize);
    let mut max_settled: Option<f64> = None;
    for (b, s) in bus_w.iter().zip(&sim_w) {
        let dy = (b.y - s.y).abs();
        if dy.is_finite() {
            if dy > max_dy {
                max_dy = dy;
                t_max = b.t;
            }
            ss_dy += dy * dy;
            if let Some(t0) = settled_from
                && b.t >= t0
            {
                max_settled = Some(max_settled.map_or(dy, |m: f64| m.max(dy)));
            }
        }
        let du = (b.u - s.u).abs();
        if du.is_finite() {
            max_du = max_du.max(du);
            ss_du += du * du;
            n_du += 1;
        }
    }
    let n = bus_w.len();
    Ok(Comparison {
        common_periods: n,
        window_s: n as f64 * cfg.timing.h,
        iae_ratio: match (bus_f.iae, sim_f.iae) {
            (Some(b), Some(s)) if s > 0.0 => Some(b / s),
            _ => None,
        },
        settling_diff: match (bus_f.settling_time, sim_f.settling_time) {
            (Some(b), Some(s)) => Some(b - s),
            _ => None,
        },
        bus: bus_f,
        sim: sim_f,
        max_abs_dy: max_dy,
        t_max_abs_dy: t_max,
        rms_dy: (ss_dy / n as f64).sqrt(),
        max_abs_dy_settled: max_settled,
        max_abs_du: max_du,
        rms_du: if n_du > 0 {
            (ss_du / n_du as f64).sqrt()
        } else {
            f64::NAN
        },
    })
}

/// Summary statistics of measured delays, in milliseconds.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct DelayStats {
    pub count: usize,
    pub mean_ms: f64,
    pub std_ms: f64,
    pub min_ms: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// Statistics of the finite values of `delays_s` (seconds); None if there are none.
pub fn delay_stats(delays_s: &[f64]) -> Option<DelayStats> {
    let mut v: Vec<f64> = delays_s
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .map(|d| d * 1e3)
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
    let q = |p: f64| v[((p * n as f64).ceil() as usize).clamp(1, n) - 1];
    Some(DelayStats {
        count: n,
        mean_ms: mean,
        std_ms: var.sqrt(),
        min_ms: v[0],
        p50_ms: q(0.5),
        p99_ms: q(0.99),
        max_ms: v[n - 1],
    })
}

/// The controller's per-period CSV log (`controller.log_csv`), read by column
/// name so added columns do not break it.
#[derive(Debug, Clone, Default)]
pub struct ControllerLog {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

impl ControllerLog {
    pub fn read(path: &Path) -> anyhow::Result<ControllerLog> {
        let f = std::fs::File::open(path)
            .with_context(|| format!("opening the controller log {}", path.display()))?;
        let mut lines = std::io::BufReader::new(f).lines();
        let header = match lines.next() {
            Some(h) => h.with_context(|| format!("reading {}", path.display()))?,
            None => anyhow::bail!("the controller log {} is empty (no header)", path.display()),
        };
        let columns: Vec<String> = header.trim().split(',').map(str::to_string).collect();
        let mut rows = Vec::new();
        for (i, l) in lines.enumerate() {
            let l = l.with_context(|| format!("reading {}", path.display()))?;
            if l.trim().is_empty() {
                continue;
            }
            let f: Vec<String> = l.trim().split(',').map(str::to_string).collect();
            anyhow::ensure!(
                f.len() == columns.len(),
                "{} line {}: {} fields, header has {}",
                path.display(),
                i + 2,
                f.len(),
                columns.len()
            );
            rows.push(f);
        }
        Ok(ControllerLog { columns, rows })
    }

    fn index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Column `name` as numbers (NaN where not a number); None if absent.
    pub fn f64s(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.index(name)?;
        Some(
            self.rows
                .iter()
                .map(|r| r[i].parse().unwrap_or(f64::NAN))
                .collect(),
        )
    }

    /// Column `name` as text; None if absent.
    pub fn strs(&self, name: &str) -> Option<Vec<&str>> {
        let i = self.index(name)?;
        Some(self.rows.iter().map(|r| r[i].as_str()).collect())
    }

    /// Last value of a numeric column.
    pub fn last(&self, name: &str) -> Option<f64> {
        self.f64s(name)?.last().copied()
    }
}
