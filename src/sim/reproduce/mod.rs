//! Every thesis experiment as data: the claim, the config, the cases run, and
//! the checks that decide the verdict. `dsmc reproduce` runs them all and
//! renders docs/results.md; the verdicts are computed here, never typed.
//!
//! Verdict rule (stated in the generated document too): each check is either
//! part of the claim's **central** assertion (what the thesis shows: the
//! comparison, the limit, the robustness) or a **baseline** (what any working
//! controller shows, e.g. stability without loss). A claim is **reproduced** if
//! every check holds; **partly reproduced** if some but not all central checks
//! hold, or all central ones hold and a baseline fails (said so); **not
//! reproduced (only the baseline holds)** if no central check holds but a
//! baseline does; **not reproduced** if nothing holds. The label always comes
//! with the checks held / total. A check on a case with random delays or losses
//! is evaluated over [`SEEDS`] seeds: "stable" holds if at least 80 % of the
//! seeds are stable, "unstable" if at most 20 % are; numeric checks use the
//! median over the seeds.

use rayon::prelude::*;

use super::engine::simulate;
use super::summary::run_metrics;
use crate::config::LoopConfig;

mod beyond;
mod claims;
mod markdown;

pub use beyond::{
    Beyond, StabilityMap, render_beyond, render_report, run_beyond, write_beyond_plots,
};
pub use claims::thesis_claims;
pub use markdown::{fill_notes, render_markdown};

/// Gao band (3.21) εh/(2 − qh) for the thesis's q = 30, ε = 2000, h = 0.03.
const GAO_BAND: f64 = 2000.0 * 0.03 / (2.0 - 30.0 * 0.03);

/// Seeds per random case.
pub const SEEDS: u64 = 10;

/// One run variant of a claim: a label and `--set` overrides on the claim's config.
#[derive(Debug, Clone)]
pub struct Case {
    pub label: &'static str,
    pub overrides: Vec<String>,
}

/// What the thesis says about a case.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Expect {
    Stable,
    Unstable,
    /// Unstable while case `stable` is stable: a comparison ("the conventional
    /// SMC is unstable where the proposed one is stable") holds only if both halves do.
    UnstableWhile {
        stable: usize,
    },
    /// 2 % settling time ≤ this (s).
    SettlesBy(f64),
    /// |s| band after reaching ≤ this.
    SBandWithin(f64),
    /// Steady-state chattering index smaller than that of case `than`.
    ChatterLessThan {
        than: usize,
    },
}

/// A check: case index, expectation, and whether it is part of the claim's
/// central assertion (else a baseline).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Check {
    pub case: usize,
    pub expect: Expect,
    pub central: bool,
}

/// One claim of the thesis.
#[derive(Debug, Clone)]
pub struct Claim {
    pub id: &'static str,
    /// Where the thesis states it.
    pub source: &'static str,
    pub statement: &'static str,
    /// Example file name under examples/.
    pub config_name: &'static str,
    pub config: &'static str,
    pub cases: Vec<Case>,
    pub checks: Vec<Check>,
    /// Also run the alternative compensators on these cases.
    pub alternatives: Vec<usize>,
    /// Our explanation of what we see (mechanisms). Numbers are never typed:
    /// `{ripple:i}`, `{ripple_samples:i}`, `{stable:i}`, `{s_band:i}` are filled
    /// in from the outcome of case i when the report is rendered.
    pub notes: &'static str,
    /// The design the text says produced its printed Cs (run as an extra alternative).
    pub stated_design: Option<&'static str>,
}

/// Measured outcome of one case (over its seeds).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Outcome {
    pub label: String,
    pub seeds: u64,
    pub stable_fraction: f64,
    /// Medians over seeds (None if undefined for more than half of them).
    /// Settling: worst 2 % step settling of the continuous output (inter-sample grid).
    pub settling: Option<f64>,
    pub iae: Option<f64>,
    /// The |s| disturbance band (second half of each reference segment).
    pub s_band: Option<f64>,
    pub chattering: Option<f64>,
    /// max |u| (command) and max |u_a| (applied).
    pub max_u: Option<f64>,
    pub max_u_a: Option<f64>,
    /// max |e| over the last 10 % of the run in % of the error scale, at the
    /// samples and between them.
    pub ripple_samples: Option<f64>,
    pub ripple: Option<f64>,
    pub lost_sc: f64,
    pub lost_ca: f64,
}

/// Verdict of a claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Verdict {
    /// Every check holds.
    Reproduced,
    /// Some but not all central checks hold.
    Partly,
    /// Every central check holds, a baseline fails.
    CentralOnly,
    /// No central check holds; a baseline does.
    OnlyBaseline,
    /// Nothing holds.
    NotReproduced,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Reproduced => "reproduced",
            Verdict::Partly => "partly reproduced",
            Verdict::CentralOnly => {
                "partly reproduced (the central assertion holds, a baseline fails)"
            }
            Verdict::OnlyBaseline => "not reproduced (only the baseline holds)",
            Verdict::NotReproduced => "not reproduced",
        }
    }
}

/// Does `o` (with `all` the claim's outcomes) satisfy `e`? Returns (holds, measured text).
pub fn check_holds(e: Expect, o: &Outcome, all: &[Outcome]) -> (bool, String) {
    let f = |v: Option<f64>| v.map_or("undefined".to_string(), |v| format!("{v:.3}"));
    match e {
        Expect::Stable => (
            o.stable_fraction >= 0.8,
            format!("stable in {:.0} % of runs", 100.0 * o.stable_fraction),
        ),
        Expect::Unstable => (
            o.stable_fraction <= 0.2,
            format!("stable in {:.0} % of runs", 100.0 * o.stable_fraction),
        ),
        Expect::UnstableWhile { stable } => {
            let other = all.get(stable).map_or(0.0, |x| x.stable_fraction);
            (
                o.stable_fraction <= 0.2 && other >= 0.8,
                format!(
                    "stable in {:.0} % of runs, '{}' in {:.0} %",
                    100.0 * o.stable_fraction,
                    all.get(stable).map_or("?", |x| x.label.as_str()),
                    100.0 * other
                ),
            )
        }
        Expect::SettlesBy(t) => (
            o.settling.is_some_and(|s| s <= t),
            o.settling.map_or(
                "never settles into the 2 % band within the run".to_string(),
                |s| format!("settling {s:.3} s"),
            ),
        ),
        Expect::SBandWithin(b) => (
            o.s_band.is_some_and(|s| s <= b),
            format!("|s| disturbance band {}", f(o.s_band)),
        ),
        Expect::ChatterLessThan { than } => {
            let other = all.get(than).and_then(|x| x.chattering);
            (
                matches!((o.chattering, other), (Some(a), Some(b)) if a < b),
                format!("chattering {} vs {}", f(o.chattering), f(other)),
            )
        }
    }
}

/// The verdict rule applied to check results: (central, holds) per check.
pub fn verdict_of(checks: &[(bool, bool)]) -> Verdict {
    let count = |central: bool| {
        let sel: Vec<bool> = checks
            .iter()
            .filter(|c| c.0 == central)
            .map(|c| c.1)
            .collect();
        (sel.iter().filter(|h| **h).count(), sel.len())
    };
    let (ch, ct) = count(true);
    let (bh, bt) = count(false);
    if checks.is_empty() {
        Verdict::NotReproduced
    } else if ch == ct && bh == bt {
        Verdict::Reproduced
    } else if ch == ct && ct > 0 {
        Verdict::CentralOnly
    } else if ch > 0 {
        Verdict::Partly
    } else if bh > 0 {
        Verdict::OnlyBaseline
    } else {
        Verdict::NotReproduced
    }
}

/// "k of n checks hold (central k′ of n′)".
pub fn held_text(checks: &[(Check, bool, String)]) -> String {
    let held = checks.iter().filter(|c| c.1).count();
    let central: Vec<&(Check, bool, String)> = checks.iter().filter(|c| c.0.central).collect();
    format!(
        "{held} of {} checks hold; central {} of {}",
        checks.len(),
        central.iter().filter(|c| c.1).count(),
        central.len()
    )
}

fn median(mut v: Vec<f64>, of: usize) -> Option<f64> {
    if v.len() * 2 <= of {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

fn is_random(cfg: &LoopConfig) -> bool {
    use crate::net::{DelaySpec, LossSpec};
    let rd = |d: &DelaySpec| !matches!(d, DelaySpec::Constant { .. } | DelaySpec::Trace { .. });
    let rl = |l: &LossSpec| {
        !matches!(
            l,
            LossSpec::None | LossSpec::Pattern { .. } | LossSpec::LostIndices { .. }
        )
    };
    let n = &cfg.network;
    rd(&n.sc.delay)
        || rd(&n.ca.delay)
        || n.total.as_ref().is_some_and(rd)
        || rl(&n.sc.loss)
        || rl(&n.ca.loss)
        || matches!(cfg.disturbance, crate::config::Disturbance::Noise { .. })
}

/// (stable, [settling, iae, s_band, chattering, max_u, max_u_a, ripple at the
/// samples, ripple between them], lost_sc, lost_ca) of one run.
type RunSummary = (bool, [Option<f64>; 8], f64, f64);

/// Run one case over its seeds.
pub fn run_case(config: &str, case: &Case) -> anyhow::Result<Outcome> {
    let base = LoopConfig::parse_with(config, None, &case.overrides)
        .map_err(|e| anyhow::anyhow!("case {}: {e}", case.label))?;
    let seeds = if is_random(&base) { SEEDS } else { 1 };
    let runs: Vec<anyhow::Result<RunSummary>> = (0..seeds)
        .into_par_iter()
        .map(|i| {
            let mut cfg = base.clone();
            cfg.sim.seed = base.sim.seed.wrapping_add(i);
            let r = simulate(&cfg, None)?;
            let m = run_metrics(&cfg, &r)?;
            let p = r.stats.periods.max(1) as f64;
            let inter = m.intersample.as_ref();
            let pct = |v: Option<f64>| v.map(|v| 100.0 * v / m.scale);
            Ok((
                m.verdict.stable,
                [
                    inter.map_or(m.settling_time, |i| i.settling_time),
                    m.iae,
                    m.s_band,
                    m.chattering_steady,
                    m.max_abs_u,
                    m.max_abs_u_a,
                    pct(m.tail_max_abs_e),
                    pct(inter.map(|i| i.tail_max_abs_e)),
                ],
                r.stats.sensor_samples_lost as f64 / p,
                r.stats.commands_lost as f64 / p,
            ))
        })
        .collect();
    let runs: Vec<_> = runs.into_iter().collect::<anyhow::Result<_>>()?;
    let n = runs.len();
    let col = |j: usize| {
        median(
            runs.iter()
                .filter_map(|r| r.1[j])
                .filter(|v| v.is_finite())
                .collect(),
            n,
        )
    };
    Ok(Outcome {
        label: case.label.to_string(),
        seeds: n as u64,
        stable_fraction: runs.iter().filter(|r| r.0).count() as f64 / n as f64,
        settling: col(0),
        iae: col(1),
        s_band: col(2),
        chattering: col(3),
        max_u: col(4),
        max_u_a: col(5),
        ripple_samples: col(6),
        ripple: col(7),
        lost_sc: runs.iter().map(|r| r.2).sum::<f64>() / n as f64,
        lost_ca: runs.iter().map(|r| r.3).sum::<f64>() / n as f64,
    })
}

/// Alternative compensators shown beside each claim: (label, overrides).
pub fn alternatives_for(config: &str) -> Vec<(&'static str, Vec<String>)> {
    let law_kind = LoopConfig::parse_with(config, None, &[])
        .map(|c| c.law.kind())
        .unwrap_or("");
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<String>>();
    match law_kind {
        "random-delay" => vec![
            (
                "bartoszewicz, thesis Thiran 1-alpha z^-1 + (3.33)",
                s(&[
                    "law={kind=\"bartoszewicz\",psi=10.0,compensator=\"thesis-thiran\"}",
                    "actuator={kind=\"thesis-3.33\"}",
                ]),
            ),
            (
                "bartoszewicz, Thiran allpass",
                s(&[
                    "law={kind=\"bartoszewicz\",psi=10.0,compensator=\"thiran-allpass\"}",
                    "actuator={kind=\"none\"}",
                ]),
            ),
            (
                "bartoszewicz, model predictor",
                s(&[
                    "law={kind=\"bartoszewicz\",psi=10.0,compensator=\"predictor\"}",
                    "actuator={kind=\"none\"}",
                ]),
            ),
            (
                "bartoszewicz, no compensation",
                s(&[
                    "law={kind=\"bartoszewicz\",psi=10.0,compensator=\"none\"}",
                    "actuator={kind=\"none\"}",
                ]),
            ),
        ],
        _ => vec![
            (
                "thesis surface, no actuator compensation",
                s(&["actuator={kind=\"none\"}"]),
            ),
            (
                "Thiran allpass surface",
                s(&[
                    "law.compensator=\"thiran-allpass\"",
                    "actuator={kind=\"none\"}",
                ]),
            ),
            (
                "model predictor",
                s(&["law.compensator=\"predictor\"", "actuator={kind=\"none\"}"]),
            ),
            (
                "no compensation",
                s(&["law.compensator=\"none\"", "actuator={kind=\"none\"}"]),
            ),
        ],
    }
}

/// A claim with its outcomes and verdict.
#[derive(Debug, Clone)]
pub struct ClaimResult {
    pub claim: Claim,
    pub outcomes: Vec<Outcome>,
    /// (check, holds, measured)
    pub checks: Vec<(Check, bool, String)>,
    pub verdict: Verdict,
    /// (case label, alternative label, outcome)
    pub alternatives: Vec<(String, String, Outcome)>,
}

/// Run one claim.
pub fn run_claim(claim: &Claim) -> anyhow::Result<ClaimResult> {
    let outcomes: Vec<Outcome> = claim
        .cases
        .iter()
        .map(|c| run_case(claim.config, c))
        .collect::<anyhow::Result<_>>()?;
    let checks: Vec<(Check, bool, String)> = claim
        .checks
        .iter()
        .map(|c| {
            let (h, m) = check_holds(c.expect, &outcomes[c.case], &outcomes);
            (*c, h, m)
        })
        .collect();
    let verdict = verdict_of(
        &checks
            .iter()
            .map(|c| (c.0.central, c.1))
            .collect::<Vec<_>>(),
    );
    let mut alternatives = Vec::new();
    for &ci in &claim.alternatives {
        let case = &claim.cases[ci];
        let mut alts = alternatives_for(claim.config);
        if let Some(d) = claim.stated_design {
            alts.push((
                "thesis law, Cs from the design the text states",
                vec![d.to_string()],
            ));
        }
        for (label, extra) in alts {
            let mut o = case.overrides.clone();
            o.extend(extra);
            let out = run_case(
                claim.config,
                &Case {
                    label,
                    overrides: o,
                },
            )?;
            alternatives.push((case.label.to_string(), label.to_string(), out));
        }
    }
    Ok(ClaimResult {
        claim: claim.clone(),
        outcomes,
        checks,
        verdict,
        alternatives,
    })
}

/// Run every claim (claims in parallel).
pub fn run_all(claims: &[Claim]) -> anyhow::Result<Vec<ClaimResult>> {
    claims.par_iter().map(run_claim).collect()
}
