//! Parameter sweeps: a grid of parameters × laws × seeds, run in parallel.
//!
//! Grid parameters (`name=start:stop:step`, inclusive, or `name=v1,v2,...`):
//! - `tau`: total constant delay τ (s), split evenly (τsc = τca = τ/2); with
//!   `network.total` set, the total becomes constant τ split by `network.split`;
//! - `loss`: Bernoulli loss probability on both links. With
//!   [`LossDesign::Coupled`] (the default) the design follows it: a
//!   `random-delay` law gets `law.alpha_bar` = min(loss, 0.49) (the law needs
//!   ᾱ < 0.5) and a `thesis-6.32` actuator `actuator.beta_bar` = loss; with
//!   [`LossDesign::Fixed`] both keep their config values. Each row records the
//!   values used;
//! - any dotted config key, e.g. `law.psi=10:100:10`, value set as a number.
//!   With a `[bus]` section: `bus.bitrate` (bit/s), `bus.copies` (the number of
//!   copies of the loop on the bus) and `bus.load` (background traffic scale); the
//!   row is then the worst loop on the bus (unstable first, then the largest IAE).
//!
//! Laws (`--laws`): a kind (`conventional`, `gao`, `bartoszewicz`,
//! `random-delay`, `multi-packet`, `multirate`) optionally with a compensator
//! (`bartoszewicz+predictor`), or `label=<inline TOML table>` for full control.
//! Parameters missing for a kind come from the config's law when it has them,
//! else the thesis's (q = 30, ε = 2000, ψ = 100).
//!
//! Seeds are deterministic per point: run i of a point uses `sim.seed + i`,
//! whatever else runs. A sweep can therefore be split into shards
//! ([`Shard`]: job j belongs to shard j mod N + 1) that run anywhere, in any
//! order; [`merge_shards`] puts their rows back in job order, so the merged
//! sweep.csv is byte for byte the one a single run writes.

use std::path::Path;

use rayon::prelude::*;

use super::engine::simulate;
use super::summary::run_metrics;
use crate::config::LoopConfig;
use crate::control::actuator::ActuatorSpec;
use crate::control::law::LawSpec;

mod csv;
mod shard;

pub use csv::to_csv;
pub use shard::{Merged, SHARD_FORMAT, Shard, ShardManifest, merge_shards, shard_csv};

/// Whether the design ᾱ, β̄ follow a swept `loss`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LossDesign {
    /// `law.alpha_bar` = min(loss, 0.49), `actuator.beta_bar` = loss.
    Coupled,
    /// Keep the config's `law.alpha_bar` and `actuator.beta_bar`.
    Fixed,
}

impl LossDesign {
    pub fn as_str(self) -> &'static str {
        match self {
            LossDesign::Coupled => "coupled",
            LossDesign::Fixed => "fixed",
        }
    }

    /// One line for the output.
    pub fn describe(self) -> &'static str {
        match self {
            LossDesign::Coupled => {
                "loss design: coupled (a swept loss sets law.alpha_bar = min(loss, 0.49) for \
                 random-delay laws and actuator.beta_bar = loss for thesis-6.32 actuators)"
            }
            LossDesign::Fixed => {
                "loss design: fixed (law.alpha_bar and actuator.beta_bar keep their config values)"
            }
        }
    }
}

/// Largest ᾱ a coupled sweep sets (the ch.6 law needs ᾱ < 0.5).
pub const COUPLED_ALPHA_BAR_MAX: f64 = 0.49;

/// One grid axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    pub name: String,
    pub values: Vec<f64>,
}

/// Parse `name=start:stop:step` or `name=v1,v2,...`.
pub fn parse_axis(s: &str) -> anyhow::Result<Axis> {
    let (name, spec) = s.split_once('=').ok_or_else(|| {
        anyhow::anyhow!("--grid {s:?}: expected name=start:stop:step or name=v1,v2,...")
    })?;
    let name = name.trim().to_string();
    if name.is_empty() {
        anyhow::bail!("--grid {s:?}: empty parameter name");
    }
    let num = |t: &str| -> anyhow::Result<f64> {
        let v: f64 = t
            .trim()
            .parse()
            .map_err(|_| anyhow::anyhow!("--grid {s:?}: {t:?} is not a number"))?;
        if !v.is_finite() {
            anyhow::bail!("--grid {s:?}: {t:?} is not finite");
        }
        Ok(v)
    };
    let values = if spec.contains(':') {
        let p: Vec<&str> = spec.split(':').collect();
        if p.len() != 3 {
            anyhow::bail!("--grid {s:?}: range must be start:stop:step");
        }
        let (a, b, st) = (num(p[0])?, num(p[1])?, num(p[2])?);
        if st.is_nan() || st <= 0.0 || b < a {
            anyhow::bail!("--grid {s:?}: need step > 0 and stop >= start");
        }
        let n = ((b - a) / st + 1e-9).floor() as usize + 1;
        if n > 10_000 {
            anyhow::bail!("--grid {s:?}: {n} points is too many (max 10000)");
        }
        (0..n).map(|i| a + i as f64 * st).collect()
    } else {
        spec.split(',')
            .map(num)
            .collect::<anyhow::Result<Vec<f64>>>()?
    };
    if values.is_empty() {
        anyhow::bail!("--grid {s:?}: no values");
    }
    Ok(Axis { name, values })
}

/// One law of a sweep: label and the overrides that install it.
#[derive(Debug, Clone, PartialEq)]
pub struct LawVariant {
    pub label: String,
    pub overrides: Vec<String>,
}

/// Parse one `--laws` entry against the base config.
pub fn parse_law(entry: &str, base: &LoopConfig) -> anyhow::Result<LawVariant> {
    let entry = entry.trim();
    if let Some((label, table)) = entry.split_once('=') {
        return Ok(LawVariant {
            label: label.trim().into(),
            overrides: vec![format!("law={}", table.trim())],
        });
    }
    let (kind, comp) = match entry.split_once('+') {
        Some((k, c)) => (k.trim(), Some(c.trim())),
        None => (entry, None),
    };
    let (q, eps, psi, u_max) = match &base.law {
        LawSpec::Conventional {
            q, epsilon, u_max, ..
        }
        | LawSpec::Gao {
            q, epsilon, u_max, ..
        } => (*q, *epsilon, 100.0, *u_max),
        LawSpec::Bartoszewicz { psi, u_max, .. }
        | LawSpec::RandomDelay { psi, u_max, .. }
        | LawSpec::MultiPacket { psi, u_max, .. }
        | LawSpec::Multirate { psi, u_max, .. } => (30.0, 2000.0, *psi, *u_max),
    };
    let umax = u_max.map_or(String::new(), |u| format!(",u_max={u}"));
    let compk = comp.map_or(String::new(), |c| format!(",compensator=\"{c}\""));
    let table = match kind {
        "conventional" | "gao" => format!("{{kind=\"{kind}\",q={q},epsilon={eps}{umax}{compk}}}"),
        "bartoszewicz" => format!("{{kind=\"bartoszewicz\",psi={psi}{umax}{compk}}}"),
        "random-delay" => {
            if comp.is_some() {
                anyhow::bail!("--laws {entry:?}: random-delay has no compensator option");
            }
            let a = match &base.law {
                LawSpec::RandomDelay { alpha_bar, .. } => *alpha_bar,
                _ => 0.0,
            };
            format!("{{kind=\"random-delay\",psi={psi},alpha_bar={a}{umax}}}")
        }
        "multi-packet" => {
            let n = base.state_dim().unwrap_or(2);
            let packets = vec!["1"; n].join(",");
            format!("{{kind=\"multi-packet\",psi={psi},packets=[{packets}]{umax}{compk}}}")
        }
        "multirate" => {
            let n = base.state_dim().unwrap_or(2).max(3);
            format!("{{kind=\"multirate\",psi={psi},lambda={n}{umax}{compk}}}")
        }
        other => anyhow::bail!(
            "--laws: unknown law {other:?} (conventional, gao, bartoszewicz, random-delay, multi-packet, \
                multirate, or label=<TOML table>)"
        ),
    };
    let mut overrides = vec![format!("law={table}")];
    if kind == "multi-packet" {
        overrides.push(format!("network.packets={}", base.state_dim().unwrap_or(2)));
    } else if base.network.packets > 1 {
        overrides.push("network.packets=1".into());
    }
    Ok(LawVariant {
        label: entry.to_string(),
        overrides,
    })
}

/// Overrides for one grid point.
pub fn point_overrides(base: &LoopConfig, axes: &[Axis], point: &[f64]) -> Vec<String> {
    let mut o = Vec::new();
    for (a, v) in axes.iter().zip(point) {
        match a.name.as_str() {
            "tau" => {
                if base.network.total.is_some() {
                    o.push(format!("network.total={{kind=\"constant\",value={v}}}"));
                } else {
                    o.push(format!(
                        "network.sc.delay={{kind=\"constant\",value={}}}",
                        v / 2.0
                    ));
                    o.push(format!(
                        "network.ca.delay={{kind=\"constant\",value={}}}",
                        v / 2.0
                    ));
                }
            }
            "loss" => {
                o.push(format!("network.sc.loss={{kind=\"bernoulli\",p={v}}}"));
                o.push(format!("network.ca.loss={{kind=\"bernoulli\",p={v}}}"));
            }
            key => o.push(format!("{key}={v}")),
        }
    }
    o
}

/// One run of a sweep.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SweepRow {
    pub law: String,
    pub point: Vec<f64>,
    pub seed: u64,
    /// None: the combination is not a valid config (error text in `error`).
    pub stable: Option<bool>,
    pub iae: Option<f64>,
    pub settling: Option<f64>,
    pub s_band: Option<f64>,
    pub chattering: Option<f64>,
    pub max_u: Option<f64>,
    pub max_u_a: Option<f64>,
    /// Design ᾱ and β̄ of the run (None when the law / actuator has none).
    pub alpha_bar: Option<f64>,
    pub beta_bar: Option<f64>,
    pub lost_sc: f64,
    pub lost_ca: f64,
    pub error: Option<String>,
}

/// A sweep job list: (law index, point index, seed).
pub fn jobs(n_laws: usize, n_points: usize, seeds: u64) -> Vec<(usize, usize, u64)> {
    let mut v = Vec::with_capacity(n_laws * n_points * seeds as usize);
    for l in 0..n_laws {
        for p in 0..n_points {
            for s in 0..seeds {
                v.push((l, p, s));
            }
        }
    }
    v
}

/// All grid points (cartesian product, first axis varying fastest).
pub fn grid_points(axes: &[Axis]) -> Vec<Vec<f64>> {
    let mut pts = vec![Vec::new()];
    for a in axes {
        let mut next = Vec::with_capacity(pts.len() * a.values.len());
        for v in &a.values {
            for p in &pts {
                let mut q = p.clone();
                q.push(*v);
                next.push(q);
            }
        }
        pts = next;
    }
    // first axis fastest
    pts.sort_by(|a, b| {
        for i in (0..a.len()).rev() {
            match a[i].total_cmp(&b[i]) {
                std::cmp::Ordering::Equal => continue,
                o => return o,
            }
        }
        std::cmp::Ordering::Equal
    });
    pts
}

/// Everything a sweep runs: base config, overrides, laws, grid, seeds.
#[derive(Debug, Clone)]
pub struct Sweep<'a> {
    /// Config text and the directory relative paths in it resolve against.
    pub src: &'a str,
    pub base_dir: Option<&'a Path>,
    /// `--set` overrides applied before the law and the grid point.
    pub base_overrides: &'a [String],
    pub laws: &'a [LawVariant],
    pub axes: &'a [Axis],
    pub seeds: u64,
    pub loss_design: LossDesign,
}

impl Sweep<'_> {
    /// The job list: (law index, point index, seed), law slowest, seed fastest.
    pub fn jobs(&self) -> Vec<(usize, usize, u64)> {
        jobs(self.laws.len(), grid_points(self.axes).len(), self.seeds)
    }

    /// Run the jobs of `shard` (all with None) in parallel; rows with their job
    /// index, in job order. `tick` is called after each run (progress bar).
    pub fn run<F: Fn() + Sync>(&self, shard: Option<Shard>, tick: F) -> Vec<(usize, SweepRow)> {
        let points = grid_points(self.axes);
        let jobs = self.jobs();
        let mine: Vec<usize> = (0..jobs.len())
            .filter(|j| shard.is_none_or(|s| s.owns(*j)))
            .collect();
        mine.par_iter()
            .map(|&j| {
                let (l, p, s) = jobs[j];
                let r = self.run_one(&self.laws[l], &points[p], s);
                tick();
                (j, r)
            })
            .collect()
    }

    /// Run one (law, point, seed). Invalid combinations are rows with an error, not failures.
    pub fn run_one(&self, law: &LawVariant, point: &[f64], seed: u64) -> SweepRow {
        let mut row = SweepRow {
            law: law.label.clone(),
            point: point.to_vec(),
            seed,
            stable: None,
            iae: None,
            settling: None,
            s_band: None,
            chattering: None,
            max_u: None,
            max_u_a: None,
            alpha_bar: None,
            beta_bar: None,
            lost_sc: 0.0,
            lost_ca: 0.0,
            error: None,
        };
        let result = (|| -> anyhow::Result<()> {
            let parse = |o: &[String]| {
                LoopConfig::parse_with(self.src, None, o).map_err(|e| anyhow::anyhow!("{e}"))
            };
            let base = parse(self.base_overrides)?;
            let mut o = self.base_overrides.to_vec();
            o.extend(law.overrides.iter().cloned());
            o.extend(point_overrides(&base, self.axes, point));
            let loss = self.axes.iter().position(|a| a.name == "loss");
            if let (LossDesign::Coupled, Some(i)) = (self.loss_design, loss) {
                let p = point[i];
                let cfg = parse(&o)?;
                if matches!(cfg.law, LawSpec::RandomDelay { .. }) {
                    o.push(format!("law.alpha_bar={}", p.min(COUPLED_ALPHA_BAR_MAX)));
                }
                if matches!(cfg.actuator, ActuatorSpec::Thesis632 { .. }) {
                    o.push(format!("actuator.beta_bar={p}"));
                }
            }
            o.push(format!("sim.seed={}", base.sim.seed.wrapping_add(seed)));
            let cfg = parse(&o)?;
            if let LawSpec::RandomDelay { alpha_bar, .. } = cfg.law {
                row.alpha_bar = Some(alpha_bar);
            }
            if let ActuatorSpec::Thesis632 { beta_bar } = cfg.actuator {
                row.beta_bar = Some(beta_bar);
            }
            let (r, m) = if cfg.bus.is_some() {
                // bus runs: the worst loop on the bus stands for the point
                let (lc, r) = super::busnet::worst_loop(&cfg, self.base_dir)?;
                let m = run_metrics(&lc, &r)?;
                (r, m)
            } else {
                let r = simulate(&cfg, self.base_dir)?;
                let m = run_metrics(&cfg, &r)?;
                (r, m)
            };
            let p = r.stats.periods.max(1) as f64;
            row.stable = Some(m.verdict.stable);
            row.iae = m.iae;
            row.settling = m
                .intersample
                .as_ref()
                .map_or(m.settling_time, |i| i.settling_time);
            row.s_band = m.s_band;
            row.chattering = m.chattering_steady;
            row.max_u = m.max_abs_u;
            row.max_u_a = m.max_abs_u_a;
            row.lost_sc = r.stats.sensor_samples_lost as f64 / p;
            row.lost_ca = r.stats.commands_lost as f64 / p;
            Ok(())
        })();
        if let Err(e) = result {
            row.error = Some(format!("{e:#}"));
        }
        row
    }

    /// Identifies the sweep (config text, overrides, grid, laws, seeds, loss
    /// design): shards of one sweep share it, and the merge checks it.
    pub fn fingerprint(&self, grid: &[String]) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        let mut put = |s: &str| {
            h.update((s.len() as u64).to_le_bytes());
            h.update(s.as_bytes());
        };
        put(SHARD_FORMAT);
        put(self.src);
        self.base_overrides.iter().for_each(|o| put(o));
        put("grid");
        grid.iter().for_each(|g| put(g));
        for l in self.laws {
            put(&l.label);
            l.overrides.iter().for_each(|o| put(o));
        }
        put(&self.seeds.to_string());
        put(self.loss_design.as_str());
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Run everything in parallel (coupled loss design); `tick` is called after each run.
pub fn run_sweep<F: Fn() + Sync>(
    src: &str,
    base_dir: Option<&std::path::Path>,
    base_overrides: &[String],
    laws: &[LawVariant],
    axes: &[Axis],
    seeds: u64,
    tick: F,
) -> Vec<SweepRow> {
    Sweep {
        src,
        base_dir,
        base_overrides,
        laws,
        axes,
        seeds,
        loss_design: LossDesign::Coupled,
    }
    .run(None, tick)
    .into_iter()
    .map(|(_, r)| r)
    .collect()
}

/// Per law and grid point: (stable fraction, median IAE) over seeds; NaN when no valid run.
pub fn aggregate(rows: &[SweepRow], law: &str, points: &[Vec<f64>]) -> Vec<(f64, f64)> {
    points
        .iter()
        .map(|p| {
            let sel: Vec<&SweepRow> = rows
                .iter()
                .filter(|r| r.law == law && &r.point == p && r.stable.is_some())
                .collect();
            if sel.is_empty() {
                return (f64::NAN, f64::NAN);
            }
            let frac =
                sel.iter().filter(|r| r.stable == Some(true)).count() as f64 / sel.len() as f64;
            let mut iae: Vec<f64> = sel
                .iter()
                .filter_map(|r| r.iae)
                .filter(|v| v.is_finite())
                .collect();
            iae.sort_by(f64::total_cmp);
            let med = if iae.len() * 2 > sel.len() {
                iae[iae.len() / 2]
            } else {
                f64::NAN
            };
            (frac, med)
        })
        .collect()
}
