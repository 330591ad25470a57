//! `dsmc sweep`: a grid of delay × loss (or any config keys) × laws × seeds, in parallel.

/// println! that ignores a closed stdout (e.g. `| head`) instead of panicking.
macro_rules! say {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($t)*);
    }};
}

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::cli::CliError;
use crate::config::LoopConfig;
use crate::sim::sweep::{
    Axis, LossDesign, SHARD_FORMAT, Shard, ShardManifest, Sweep, SweepRow, aggregate, grid_points,
    merge_shards, parse_axis, parse_law, shard_csv, to_csv,
};

/// Run a parameter sweep of one config on all cores (rayon), or one shard of
/// it, or merge the shards.
///
/// Grid parameters: `tau` (total constant delay in s, split evenly between
/// the two links), `loss` (Bernoulli loss on both links; with the default
/// `--loss-design coupled` the ch.6 design ᾱ and β̄ follow it), or any dotted
/// config key (e.g. `law.psi`). Writes sweep.csv (one row per law × point ×
/// seed: stable, IAE, settling, |s| band, chattering, max |u|, max |u_a|, the
/// design ᾱ / β̄ used, lost fractions, error for invalid combinations) and,
/// per law, heatmaps of the stability fraction and the median IAE over the
/// first two grid axes. `--shard K/N` runs every N-th job only and writes
/// shard-K-of-N.{csv,json}; `--merge DIR...` turns the shards into the same
/// sweep.csv and heatmaps, byte for byte, as one run.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Grid parameters: tau (total constant delay in s, split evenly between the links), loss \
        (Bernoulli loss on both links), or any dotted config key (e.g. law.psi). With a [bus] section (docs/config.md): bus.bitrate \
        (bit/s), bus.copies (number of copies of the loop on the bus) and bus.load (background traffic \
            scale, 0 = none); each row is then the worst loop on the bus. Laws: KIND[+COMPENSATOR] \
            (conventional, gao, bartoszewicz, random-delay, multi-packet, multirate; compensator \
                thesis-thiran, thiran-allpass, predictor, none) or LABEL=<TOML table>. Writes sweep.csv (one \
                    row per law x point x seed) and per law stability_<law>.png (stable fraction) and \
                        iae_<law>.png (median IAE) over the first two axes. The progress bar shows only on a \
                            terminal.\n\n\
        --loss-design coupled (default): a swept loss also sets law.alpha_bar = min(loss, 0.49) of a \
            random-delay law and actuator.beta_bar = loss of a thesis-6.32 actuator; fixed: both keep \
                their config values. The output states which, and sweep.csv has the values used.\n\n\
        Seeds are deterministic per point (run i uses sim.seed + i). --shard K/N runs only the jobs j with \
            j mod N = K - 1 and writes shard-K-of-N.csv and .json into --out; shards run anywhere and in \
                any order; --merge DIR... (with --out) checks that all N shards of one sweep are there and \
                    writes the sweep.csv and heatmaps a single run writes, byte for byte.\n\n\
        Examples:\n  dsmc sweep --config examples/ch4_dc_motor_bartoszewicz.toml \\\n      --grid \
            tau=0.0:0.03:0.002 --grid loss=0:0.5:0.05 \\\n      --laws \
                conventional,gao,bartoszewicz,bartoszewicz+predictor --seeds 20 --out out/sweep\n  \
                    parallel dsmc sweep --config c.toml --grid loss=0:0.5:0.05 --shard {}/8 --out \
                        out/shards ::: $(seq 8)\n  dsmc sweep --merge out/shards --out out/sweep"
)]
pub struct Args {
    /// Base loop config (TOML).
    #[arg(long, short, required_unless_present = "merge")]
    pub config: Option<PathBuf>,
    /// Grid axis NAME=START:STOP:STEP (inclusive) or NAME=V1,V2,... (repeatable).
    #[arg(long, value_name = "NAME=RANGE")]
    pub grid: Vec<String>,
    /// Comma-separated laws: KIND[+COMPENSATOR] or `LABEL=<TOML table>` (commas inside the
    /// table's braces or quotes do not separate); repeatable; default: the config's law.
    #[arg(long)]
    pub laws: Vec<String>,
    /// Seeds per grid point (seed = sim.seed + i).
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Output directory.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Override a config key before sweeping (repeatable), as in `dsmc sim`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Whether the design ᾱ (law.alpha_bar) and β̄ (actuator.beta_bar) follow a swept loss.
    #[arg(long, value_enum, default_value_t = LossDesign::Coupled)]
    pub loss_design: LossDesign,
    /// Run shard K of N only (jobs j with j mod N = K - 1); writes shard-K-of-N.{csv,json}.
    #[arg(long, value_name = "K/N", conflicts_with = "merge")]
    pub shard: Option<String>,
    /// Merge the shards found in these directories into --out (no simulation).
    #[arg(long, value_name = "DIR", num_args = 1.., conflicts_with_all = ["config", "grid", "laws", "set"])]
    pub merge: Vec<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if !args.merge.is_empty() {
        return merge(&args);
    }
    let Some(config) = args.config.as_ref() else {
        return Err(CliError::Config("--config is required".into()).into());
    };
    let src = std::fs::read_to_string(config)
        .map_err(|e| CliError::Config(format!("{}: cannot read config: {e}", config.display())))?;
    let base = LoopConfig::parse_with(&src, Some(config), &args.set)
        .map_err(|e| CliError::Config(e.to_string()))?;
    let axes: Vec<Axis> = args
        .grid
        .iter()
        .map(|g| parse_axis(g))
        .collect::<anyhow::Result<_>>()
        .map_err(|e| CliError::Config(format!("{e:#}")))?;
    let laws = if args.laws.is_empty() {
        vec![crate::sim::sweep::LawVariant {
            label: base.law.kind().to_string(),
            overrides: vec![],
        }]
    } else {
        args.laws
            .iter()
            .flat_map(|l| split_laws(l))
            .map(|l| parse_law(&l, &base))
            .collect::<anyhow::Result<_>>()
            .map_err(|e| CliError::Config(format!("{e:#}")))?
    };
    if args.seeds == 0 {
        return Err(CliError::Config("--seeds must be >= 1".into()).into());
    }
    let shard = args
        .shard
        .as_deref()
        .map(Shard::parse)
        .transpose()
        .map_err(|e| CliError::Config(format!("{e:#}")))?;
    let base_dir = config.parent().map(|p| p.to_path_buf());
    let sweep = Sweep {
        src: &src,
        base_dir: base_dir.as_deref(),
        base_overrides: &args.set,
        laws: &laws,
        axes: &axes,
        seeds: args.seeds,
        loss_design: args.loss_design,
    };
    let n_jobs = sweep.jobs().len();
    let total = shard.map_or(n_jobs, |s| (0..n_jobs).filter(|j| s.owns(*j)).count()) as u64;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if let Some(j) = args.jobs {
        rayon::ThreadPoolBuilder::new()
            .num_threads(j.max(1))
            .build_global()
            .ok();
    }
    let bar = if std::io::stderr().is_terminal() {
        let b = indicatif::ProgressBar::new(total);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} runs ({per_sec}, eta {eta})",
        ) {
            b.set_style(style.progress_chars("=> "));
        }
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    tracing::info!(
        runs = total,
        laws = laws.len(),
        points = grid_points(&axes).len(),
        seeds = args.seeds,
        "sweeping {}{}",
        config.display(),
        shard.map_or(String::new(), |s| format!(" (shard {} of {})", s.k, s.n))
    );
    let start = std::time::Instant::now();
    let rows = sweep.run(shard, || bar.inc(1));
    bar.finish_and_clear();
    if axes.iter().any(|a| a.name == "loss") {
        say!("{}", args.loss_design.describe());
    }
    if let Some(s) = shard {
        let stem = args.out.join(s.stem());
        let csv = stem.with_extension("csv");
        std::fs::write(&csv, shard_csv(&rows, &axes))
            .with_context(|| format!("writing {}", csv.display()))?;
        let manifest = ShardManifest {
            format: SHARD_FORMAT.into(),
            fingerprint: sweep.fingerprint(&args.grid),
            shard: s.k,
            of: s.n,
            jobs: n_jobs,
            config: config.display().to_string(),
            grid: args.grid.clone(),
            laws: laws.iter().map(|l| l.label.clone()).collect(),
            seeds: args.seeds,
            loss_design: args.loss_design.as_str().into(),
        };
        // the manifest last: a shard without one is not picked up by the merge
        let json = stem.with_extension("json");
        std::fs::write(&json, serde_json::to_string_pretty(&manifest)? + "\n")
            .with_context(|| format!("writing {}", json.display()))?;
        say!(
            "shard {} of {}: {} of {n_jobs} runs in {:.2} s; {} invalid combinations; wrote {} and {}",
            s.k,
            s.n,
            rows.len(),
            start.elapsed().as_secs_f64(),
            rows.iter().filter(|r| r.1.error.is_some()).count(),
            csv.display(),
            json.display()
        );
        return Ok(());
    }
    let rows: Vec<SweepRow> = rows.into_iter().map(|(_, r)| r).collect();
    let labels: Vec<String> = laws.iter().map(|l| l.label.clone()).collect();
    say!(
        "{} runs in {:.2} s; {} invalid combinations",
        rows.len(),
        start.elapsed().as_secs_f64(),
        rows.iter().filter(|r| r.error.is_some()).count()
    );
    write_outputs(&args.out, &rows, &axes, &labels, args.seeds)
}

/// Split a `--laws` value at the commas outside braces, brackets and quotes.
fn split_laws(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth, mut quoted) = (Vec::new(), String::new(), 0i32, false);
    for c in s.chars() {
        match c {
            '"' => quoted = !quoted,
            '{' | '[' if !quoted => depth += 1,
            '}' | ']' if !quoted => depth -= 1,
            ',' if !quoted && depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur);
    out.into_iter().filter(|l| !l.trim().is_empty()).collect()
}

/// `--merge`: shards back into one sweep.
fn merge(args: &Args) -> anyhow::Result<()> {
    let m = merge_shards(&args.merge).map_err(|e| CliError::Config(format!("{e:#}")))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    if m.axes.iter().any(|a| a.name == "loss") {
        let d = if m.manifest.loss_design == LossDesign::Fixed.as_str() {
            LossDesign::Fixed
        } else {
            LossDesign::Coupled
        };
        say!("{}", d.describe());
    }
    say!(
        "merged {} shards of {} ({} runs); {} invalid combinations",
        m.shards,
        m.manifest.config,
        m.rows.len(),
        m.rows.iter().filter(|r| r.error.is_some()).count()
    );
    write_outputs(
        &args.out,
        &m.rows,
        &m.axes,
        &m.manifest.laws,
        m.manifest.seeds,
    )
}

/// sweep.csv and the heatmaps: the same for a single run and a merge.
fn write_outputs(
    out: &Path,
    rows: &[SweepRow],
    axes: &[Axis],
    laws: &[String],
    seeds: u64,
) -> anyhow::Result<()> {
    let csv = out.join("sweep.csv");
    std::fs::write(&csv, to_csv(rows, axes))
        .with_context(|| format!("writing {}", csv.display()))?;
    say!("  wrote {}", csv.display());
    if let Some(e) = rows.iter().find_map(|r| r.error.as_ref()) {
        say!("  first error: {e}");
    }
    let points = grid_points(axes);
    // heatmaps over the first two axes (others must be single-valued to map cleanly)
    if !axes.is_empty() && axes.iter().skip(2).all(|a| a.values.len() == 1) {
        let xa = &axes[0];
        let ya = axes.get(1).cloned().unwrap_or(Axis {
            name: String::new(),
            values: vec![0.0],
        });
        for law in laws {
            let agg = aggregate(rows, law, &points);
            let (frac, iae): (Vec<f64>, Vec<f64>) = agg.into_iter().unzip();
            if frac.iter().all(|v| v.is_nan()) {
                say!("  {law}: no valid run, no heatmap");
                continue;
            }
            let slug: String = law
                .chars()
                .map(|c| if c.is_alphanumeric() { c } else { '_' })
                .collect();
            let scale = |a: &Axis| if a.name == "tau" { 1e3 } else { 1.0 };
            let label = |a: &Axis| {
                if a.name == "tau" {
                    "tau [ms]".to_string()
                } else {
                    a.name.clone()
                }
            };
            let xs: Vec<f64> = xa.values.iter().map(|v| v * scale(xa)).collect();
            let ys: Vec<f64> = ya.values.iter().map(|v| v * scale(&ya)).collect();
            let h = crate::plot::Heatmap::new(
                format!("{law}: stable fraction over {seeds} seeds"),
                xs.clone(),
                ys.clone(),
                frac,
            )
            .labels(label(xa), label(&ya))
            .colorbar_label("stable fraction")
            .value_range(0.0, 1.0);
            h.save_png(out.join(format!("stability_{slug}.png")))?;
            if iae.iter().all(|v| v.is_nan()) {
                say!("  {law}: no median IAE anywhere, no IAE heatmap");
                continue;
            }
            let h = crate::plot::Heatmap::new(format!("{law}: median IAE"), xs, ys, iae)
                .labels(label(xa), label(&ya))
                .colorbar_label("median IAE");
            h.save_png(out.join(format!("iae_{slug}.png")))?;
        }
        say!("  heatmaps: {}/{{stability,iae}}_<law>.png", out.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn laws_split_outside_tables() {
        assert_eq!(
            super::split_laws("gao,mine={kind=\"gao\",q=30.0,epsilon=2000.0},bartoszewicz+none"),
            [
                "gao",
                "mine={kind=\"gao\",q=30.0,epsilon=2000.0}",
                "bartoszewicz+none"
            ]
        );
        assert_eq!(super::split_laws("a,,b"), ["a", "b"]);
    }
}
