//! "Beyond the thesis" (issue 17 items 12, 13): the thesis's compensator
//! (Thiran surface 3.15 with the measured τsc, actuator term 3.33 with the
//! measured τca) beside the playout buffer (`[playout]`, fixed actuation
//! instant) and packetized predictive control (`[packetized]`), as stability
//! maps of delay × loss on the DC motor loops of ch.3 and ch.4; and PPC
//! beside ch.7's multiple-packet-loss law at 10–70 % loss. Every number and
//! every sentence of the verdict is computed here; `dsmc reproduce` renders
//! it into docs/results.md and draws the maps (docs/img/beyond-*.png).

use std::path::Path;

use rayon::prelude::*;

use super::median;
use crate::config::LoopConfig;
use crate::sim::engine::simulate;
use crate::sim::summary::run_metrics;

/// Seeds per map cell and per loss level of the ch.7 comparison.
pub const BEYOND_SEEDS: u64 = 10;
/// Delay axis of the maps: τ̄ (s); each direction's delay is uniform on
/// [0, τ̄/2] per frame, so the total is in [0, τ̄]; above h = 30 ms some
/// commands are late (lost, thesis Assumption 4).
pub const MAP_DELAYS: [f64; 6] = [0.0, 0.01, 0.02, 0.03, 0.04, 0.05];
/// Loss axis of the maps: Bernoulli loss on both links, every frame.
pub const MAP_LOSSES: [f64; 6] = [0.0, 0.2, 0.4, 0.6, 0.8, 0.9];
/// Largest playout offset used: τ_max must stay below h.
const TAU_MAX_CAP: f64 = 0.029;
/// Loss levels of the PPC vs ch.7 comparison.
pub const CH7_LOSSES: [f64; 7] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7];
/// PPC horizon N used throughout.
pub const HORIZON: usize = 5;

/// The actuation schemes compared on the maps: (slug, label).
pub const SCHEMES: [(&str, &str); 4] = [
    (
        "thesis",
        "thesis compensator (3.15)/(3.33), measured delays",
    ),
    ("playout", "playout buffer, tau_max = min(tau-bar, 29 ms)"),
    ("ppc", "PPC, N = 5"),
    ("playout-ppc", "playout buffer + PPC"),
];

/// One cell: stable fraction and median IAE over the seeds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Cell {
    pub stable: f64,
    pub iae: Option<f64>,
}

/// A delay × loss map of one scheme on one loop.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StabilityMap {
    /// "ch3" or "ch4".
    pub chapter: &'static str,
    pub scheme: &'static str,
    /// cells[loss index][delay index]
    pub cells: Vec<Vec<Cell>>,
}

/// Everything of the section.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Beyond {
    pub maps: Vec<StabilityMap>,
    /// Per loss of `CH7_LOSSES`: (ch.7 law, ch.7 law + PPC).
    pub ch7: Vec<(Cell, Cell)>,
}

fn map_overrides(scheme: &str, tau_bar: f64, loss: f64) -> Vec<String> {
    let delay = if tau_bar > 0.0 {
        format!("{{kind=\"uniform\",min=0.0,max={}}}", tau_bar / 2.0)
    } else {
        "{kind=\"constant\",value=0.0}".to_string()
    };
    let mut o = vec![
        format!("network.sc.delay={delay}"),
        format!("network.ca.delay={delay}"),
    ];
    if loss > 0.0 {
        o.push(format!("network.sc.loss={{kind=\"bernoulli\",p={loss}}}"));
        o.push(format!("network.ca.loss={{kind=\"bernoulli\",p={loss}}}"));
    }
    // τ_max = τ̄ (≥ every delay) below h; 1 ms at τ̄ = 0
    let playout = format!("playout={{tau_max={}}}", tau_bar.clamp(0.001, TAU_MAX_CAP));
    let ppc = format!("packetized={{horizon={HORIZON}}}");
    match scheme {
        "playout" => o.push(playout),
        "ppc" => o.push(ppc),
        "playout-ppc" => o.extend([playout, ppc]),
        _ => {}
    }
    o
}

/// Run `config` with `overrides` over the seeds.
fn run_cell(config: &str, overrides: &[String]) -> anyhow::Result<Cell> {
    let base =
        LoopConfig::parse_with(config, None, overrides).map_err(|e| anyhow::anyhow!("{e}"))?;
    let runs: Vec<(bool, f64)> = (0..BEYOND_SEEDS)
        .into_par_iter()
        .map(|i| -> anyhow::Result<(bool, f64)> {
            let mut cfg = base.clone();
            cfg.sim.seed = base.sim.seed.wrapping_add(i);
            let r = simulate(&cfg, None)?;
            let m = run_metrics(&cfg, &r)?;
            Ok((m.verdict.stable, m.iae.unwrap_or(f64::NAN)))
        })
        .collect::<anyhow::Result<_>>()?;
    let n = runs.len();
    Ok(Cell {
        stable: runs.iter().filter(|r| r.0).count() as f64 / n as f64,
        iae: median(
            runs.iter().map(|r| r.1).filter(|v| v.is_finite()).collect(),
            n,
        ),
    })
}

/// Run the maps and the ch.7 comparison.
pub fn run_beyond() -> anyhow::Result<Beyond> {
    let loops = [
        (
            "ch3",
            include_str!("../../../examples/ch3_dc_motor_gao.toml"),
        ),
        (
            "ch4",
            include_str!("../../../examples/ch4_dc_motor_bartoszewicz.toml"),
        ),
    ];
    let mut jobs = Vec::new();
    for (ch, cfg) in &loops {
        for (scheme, _) in SCHEMES {
            for loss in MAP_LOSSES {
                for tau in MAP_DELAYS {
                    jobs.push((*ch, *cfg, scheme, tau, loss));
                }
            }
        }
    }
    let cells: Vec<Cell> = jobs
        .par_iter()
        .map(|(_, cfg, scheme, tau, loss)| run_cell(cfg, &map_overrides(scheme, *tau, *loss)))
        .collect::<anyhow::Result<_>>()?;
    let mut maps = Vec::new();
    let per_map = MAP_DELAYS.len() * MAP_LOSSES.len();
    for (m, chunk) in cells.chunks(per_map).enumerate() {
        let (ch, _) = loops[m / SCHEMES.len()];
        maps.push(StabilityMap {
            chapter: ch,
            scheme: SCHEMES[m % SCHEMES.len()].0,
            cells: chunk
                .chunks(MAP_DELAYS.len())
                .map(<[Cell]>::to_vec)
                .collect(),
        });
    }
    let ch7 = include_str!("../../../examples/ch7_multi_packet.toml");
    let ch7: Vec<(Cell, Cell)> = CH7_LOSSES
        .par_iter()
        .map(|&p| -> anyhow::Result<(Cell, Cell)> {
            let o = vec![
                format!("network.sc.loss={{kind=\"bernoulli\",p={p}}}"),
                format!("network.ca.loss={{kind=\"bernoulli\",p={p}}}"),
            ];
            let mut with = o.clone();
            with.push(format!("packetized={{horizon={HORIZON}}}"));
            Ok((run_cell(ch7, &o)?, run_cell(ch7, &with)?))
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(Beyond { maps, ch7 })
}

fn stable_cells(m: &StabilityMap) -> usize {
    m.cells.iter().flatten().filter(|c| c.stable >= 0.8).count()
}

fn pct(v: f64) -> String {
    format!("{:.0} %", 100.0 * v)
}

fn iae(c: &Cell) -> String {
    c.iae.map_or("–".into(), |v| format!("{v:.3}"))
}

fn scheme_label(slug: &str) -> &'static str {
    SCHEMES.iter().find(|s| s.0 == slug).map_or("?", |s| s.1)
}

/// The image file of a map (relative to docs/).
pub fn map_image(m: &StabilityMap) -> String {
    format!("img/beyond-{}-{}.png", m.chapter, m.scheme)
}

/// The markdown section (starts with `## Beyond the thesis`).
pub fn render_beyond(b: &Beyond) -> String {
    let mut md = String::from("## Beyond the thesis\n\n");
    md.push_str(&format!(
        "Two compensators from the networked-control literature beside the thesis's (issue 17, items 12 and \
         13), run by the same simulator and law code. *Playout buffer* (Lozoya et al. 2011; `[playout]`, \
         docs/config.md): each command acts at exactly k·h + τ_max, so the delay the compensator sees is the \
         constant τ_max; a command lost or later than τ_max is a hold. *Packetized predictive control* \
         (Quevedo & Nešić 2011; `[packetized]`): each command carries u(k) and the law's predictions \
         û(k+1) … û(k+{}) over the nominal model; the actuator bridges a lost or late command with the \
         prediction for that period. Both are ours, not the thesis's; the maps use the ch.3 (Gao, \
         `examples/ch3_dc_motor_gao.toml`) and ch.4 (Bartoszewicz, `examples/ch4_dc_motor_bartoszewicz.toml`) DC \
         motor loops with their thesis compensator (3.15)/(3.33) in every scheme.\n\n\
         **Maps.** Delay axis τ̄: each direction's delay is uniform on [0, τ̄/2] per frame, so the total is in \
         [0, τ̄]; above h = 30 ms some commands would act after the next sample and are lost (late = lost, \
         Assumption 4). The playout buffer uses τ_max = τ̄ (1 ms at τ̄ = 0; at most 29 ms, as τ_max < h: \
         beyond that the commands later than τ_max are holds) and gives the law τ_sc = τ_ca = τ_max/2. Loss \
         axis: Bernoulli loss p on both links, every frame. A cell is the fraction of {} seeds stable by the \
         rule above (≥ 80 % counts as a stable cell).\n\n",
        HORIZON - 1,
        BEYOND_SEEDS
    ));
    md.push_str("| loop | scheme | stable cells (of 36) | stable fraction per loss (rows) × τ̄ (columns, ms: ");
    md.push_str(
        &MAP_DELAYS
            .iter()
            .map(|t| format!("{:.0}", t * 1e3))
            .collect::<Vec<_>>()
            .join(", "),
    );
    md.push_str(") | map |\n|---|---|---|---|---|\n");
    for m in &b.maps {
        let rows: Vec<String> = m
            .cells
            .iter()
            .zip(MAP_LOSSES)
            .map(|(row, p)| {
                format!(
                    "{:.0} %: {}",
                    100.0 * p,
                    row.iter()
                        .map(|c| format!("{:.1}", c.stable))
                        .collect::<Vec<_>>()
                        .join(" ")
                )
            })
            .collect();
        md.push_str(&format!(
            "| {} | {} | {} | {} | [png]({}) |\n",
            m.chapter,
            scheme_label(m.scheme),
            stable_cells(m),
            rows.join("<br>"),
            map_image(m)
        ));
    }
    md.push('\n');
    for ch in ["ch3", "ch4"] {
        let imgs: Vec<String> = b
            .maps
            .iter()
            .filter(|m| m.chapter == ch)
            .map(|m| format!("![{ch}: {}]({})", scheme_label(m.scheme), map_image(m)))
            .collect();
        md.push_str(&imgs.join(" "));
        md.push_str("\n\n");
    }
    // median IAE at the worst delay without loss: what the fixed instant buys
    md.push_str(
        "Median IAE without loss, per τ̄ (ms): the cost of the delay itself (the playout buffer always waits \
         for τ_max):\n\n",
    );
    md.push_str("| loop | scheme | ");
    md.push_str(
        &MAP_DELAYS
            .iter()
            .map(|t| format!("{:.0}", t * 1e3))
            .collect::<Vec<_>>()
            .join(" | "),
    );
    md.push_str(" |\n|---|---|");
    md.push_str(&"---|".repeat(MAP_DELAYS.len()));
    md.push('\n');
    for m in &b.maps {
        md.push_str(&format!(
            "| {} | {} | {} |\n",
            m.chapter,
            scheme_label(m.scheme),
            m.cells[0].iter().map(iae).collect::<Vec<_>>().join(" | ")
        ));
    }
    md.push_str(&format!(
        "\n**PPC against ch.7's multiple-packet-loss law.** `examples/ch7_multi_packet.toml` (Wu-Chen, state \
         in two packets, thesis Poisson delay 3–55 ms, late = lost, law 7.13–7.18 with actuator 7.20) at \
         loss p on every frame of both links, {} seeds; \"+ PPC\" is the same law and actuator with \
         `packetized.horizon = {}`, so a lost or late command is bridged by its prediction.\n\n\
         | loss | ch.7 law: stable | median IAE | ch.7 law + PPC: stable | median IAE |\n|---|---|---|---|---|\n",
        BEYOND_SEEDS, HORIZON
    ));
    for (p, (a, c)) in CH7_LOSSES.iter().zip(&b.ch7) {
        md.push_str(&format!(
            "| {:.0} % | {} | {} | {} | {} |\n",
            100.0 * p,
            pct(a.stable),
            iae(a),
            pct(c.stable),
            iae(c)
        ));
    }
    md.push('\n');
    md.push_str(&verdict(b));
    md
}

/// The verdict sentences, from the numbers.
fn verdict(b: &Beyond) -> String {
    let mut v = String::from("**Verdict (computed).** ");
    for ch in ["ch3", "ch4"] {
        let count = |s: &str| {
            b.maps
                .iter()
                .find(|m| m.chapter == ch && m.scheme == s)
                .map_or(0, stable_cells)
        };
        let (t, p, q, pq) = (
            count("thesis"),
            count("playout"),
            count("ppc"),
            count("playout-ppc"),
        );
        let cmp = |a: usize, b: usize| match a.cmp(&b) {
            std::cmp::Ordering::Greater => "more than the thesis's",
            std::cmp::Ordering::Less => "fewer than the thesis's",
            std::cmp::Ordering::Equal => "as many as the thesis's",
        };
        v.push_str(&format!(
            "{ch}: stable cells of 36 — thesis compensator {t}, playout buffer {p} ({}), PPC {q} ({}), \
             playout + PPC {pq} ({}). ",
            cmp(p, t),
            cmp(q, t),
            cmp(pq, t)
        ));
        if let (Some(th), Some(po)) = (
            b.maps
                .iter()
                .find(|m| m.chapter == ch && m.scheme == "thesis"),
            b.maps
                .iter()
                .find(|m| m.chapter == ch && m.scheme == "playout"),
        ) {
            let lower = th.cells[0]
                .iter()
                .zip(&po.cells[0])
                .skip(1)
                .filter(|(a, c)| matches!((a.iae, c.iae), (Some(x), Some(y)) if y < x))
                .count();
            v.push_str(&format!(
                "Without loss the playout buffer's median IAE is lower than the thesis compensator's at \
                 {lower} of {} delays τ̄ > 0. ",
                MAP_DELAYS.len() - 1
            ));
        }
        if t + p + q + pq == 0 {
            v.push_str(&format!(
                "No {ch} cell meets the stability rule in any scheme, not even without delay and loss: the \
                 rule judges the inter-sample ripple, which the switching (Gao) law's chattering exceeds \
                 (see ch3 Table 3.2); compare the schemes there by the IAE table. "
            ));
        }
    }
    let better_stable = b.ch7.iter().filter(|(a, c)| c.stable > a.stable).count();
    let worse_stable = b.ch7.iter().filter(|(a, c)| c.stable < a.stable).count();
    let lower_iae = b
        .ch7
        .iter()
        .filter(|(a, c)| matches!((a.iae, c.iae), (Some(x), Some(y)) if y < x))
        .count();
    let highest = |sel: fn(&(Cell, Cell)) -> f64| {
        CH7_LOSSES
            .iter()
            .zip(&b.ch7)
            .filter(|(_, c)| sel(c) >= 0.8)
            .map(|(p, _)| *p)
            .fold(None, |m: Option<f64>, p| Some(m.map_or(p, |m| m.max(p))))
            .map_or("none".to_string(), |p| format!("{:.0} %", 100.0 * p))
    };
    v.push_str(&format!(
        "ch.7 at 10–70 % loss: PPC is stable in more seeds than the ch.7 law at {better_stable} of {} loss \
         levels and in fewer at {worse_stable}; its median IAE is lower at {lower_iae}. Highest loss with ≥ 80 % \
         stable seeds: ch.7 law {}, with PPC {}.\n",
        b.ch7.len(),
        highest(|c| c.0.stable),
        highest(|c| c.1.stable)
    ));
    v
}

/// Draw the maps as heatmaps into `dir` (docs/img/beyond-*.png).
pub fn write_beyond_plots(b: &Beyond, docs: &Path) -> anyhow::Result<()> {
    for m in &b.maps {
        let xs: Vec<f64> = MAP_DELAYS.iter().map(|t| t * 1e3).collect();
        let ys: Vec<f64> = MAP_LOSSES.iter().map(|p| p * 100.0).collect();
        let values: Vec<f64> = m.cells.iter().flatten().map(|c| c.stable).collect();
        let path = docs.join(map_image(m));
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        crate::plot::Heatmap::new(
            format!(
                "{} DC motor, {}: stable fraction over {} seeds",
                m.chapter,
                scheme_label(m.scheme),
                BEYOND_SEEDS
            ),
            xs,
            ys,
            values,
        )
        .labels("tau-bar [ms] (uniform delay)", "loss [%] (both links)")
        .colorbar_label("stable fraction")
        .value_range(0.0, 1.0)
        .save_png(&path)?;
    }
    Ok(())
}

/// docs/results.md: the thesis claims, then the section beyond the thesis.
pub fn render_report(results: &[super::ClaimResult], beyond: &Beyond) -> String {
    let mut md = super::render_markdown(results);
    md.push_str(&render_beyond(beyond));
    md
}
