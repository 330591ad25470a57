//! `dsmc reproduce`: re-run every thesis experiment and regenerate docs/results.md.

/// println! that ignores a closed stdout (e.g. `| head`) instead of panicking.
macro_rules! say {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($t)*);
    }};
}

use std::path::PathBuf;

use anyhow::Context;

/// Re-run every experiment of the thesis (chapters 3–7, configs in examples/)
/// with the verdict computed by code, and write the report.
///
/// Each claim of the thesis is a set of cases (config + overrides) and checks
/// (stable / unstable / settles by T / |s| within band / less chattering);
/// verdict: reproduced (all checks hold), partly (some central checks hold, or
/// all central ones and not every baseline), not reproduced (only the
/// baseline holds), not reproduced (none); always with checks held / total.
/// Random cases run over 10 seeds. Alternative compensators (true Thiran
/// allpass, model predictor, none) are run on the same cases for comparison.
/// A last section, beyond the thesis, maps delay × loss stability of the
/// thesis compensator, the playout buffer and packetized predictive control
/// on the ch.3/ch.4 DC motor loops, compares PPC with the ch.7 law at
/// 10–70 % loss, and draws the maps (docs/img/beyond-*.png).
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Runs every thesis experiment (examples/ch3_* .. ch7_*), evaluates each claim's checks \
        (stable / unstable / settles by T / |s| within band / less chattering; random cases over 10 seeds) \
            and writes docs/results.md with our numbers beside the thesis's, the alternative compensators \
                (Thiran allpass, model predictor, none) and a verdict computed by code from each claim's \
                    central and baseline checks: reproduced (all hold), partly reproduced (some central \
                        ones), not reproduced (only the baseline holds), not reproduced (none); with checks \
                            held / total. A last section, \"Beyond the thesis\", maps delay x loss stability of the \
                thesis compensator, the playout buffer ([playout]) and packetized predictive control \
                ([packetized]) on the ch.3/ch.4 DC motor loops (10 seeds a cell), compares PPC with the ch.7 \
                law at 10-70 % loss, and writes the maps as img/beyond-*.png beside the report.\n\n\
                        Example:\n  dsmc reproduce                       # rewrites docs/results.md\n  dsmc \
                            reproduce --out out/repro       # also writes one response.png per claim"
)]
pub struct Args {
    /// Where to write the markdown report.
    #[arg(long, default_value = "docs/results.md")]
    pub results: PathBuf,
    /// Also write, per claim, the trace, summary and plots of its first case here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only print the summary; do not write the report.
    #[arg(long)]
    pub check: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let start = std::time::Instant::now();
    let claims = crate::sim::reproduce::thesis_claims();
    let results = crate::sim::reproduce::run_all(&claims)?;
    for r in &results {
        say!(
            "{:<28} {} ({})",
            r.claim.id,
            r.verdict.as_str(),
            crate::sim::reproduce::held_text(&r.checks)
        );
    }
    let beyond = crate::sim::reproduce::run_beyond()?;
    let md = crate::sim::reproduce::render_report(&results, &beyond);
    if !args.check {
        if let Some(dir) = args.results.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        std::fs::write(&args.results, &md)
            .with_context(|| format!("writing {}", args.results.display()))?;
        say!("wrote {}", args.results.display());
        let docs = args.results.parent().unwrap_or(std::path::Path::new(""));
        crate::sim::reproduce::write_beyond_plots(&beyond, docs)?;
        say!(
            "wrote the beyond-the-thesis maps under {}",
            docs.join("img").display()
        );
    }
    if let Some(out) = &args.out {
        use rayon::prelude::*;
        claims.par_iter().try_for_each(|c| -> anyhow::Result<()> {
            let dir = out.join(c.id.replace([' ', '.'], "_"));
            std::fs::create_dir_all(&dir)?;
            let cfg = crate::config::LoopConfig::parse_with(c.config, None, &c.cases[0].overrides)
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let res = crate::sim::simulate(&cfg, None)?;
            let summary = crate::sim::summary::summarize(&cfg, &res)?;
            std::fs::write(
                dir.join("summary.json"),
                serde_json::to_string_pretty(&summary)? + "\n",
            )?;
            let title = format!("{} — {}", c.id, c.cases[0].label);
            crate::sim::plots::write_plots(
                &dir,
                &title,
                &res.rows,
                cfg.timing.h,
                summary.band.guaranteed,
            )?;
            std::fs::write(dir.join("trace.csv"), {
                let mut w = crate::closedloop::TraceWriter::new(Vec::new(), res.n)?;
                for r in &res.rows {
                    w.write(r)?;
                }
                w.into_inner()
            })?;
            Ok(())
        })?;
        say!(
            "wrote trace, summary and plots per claim under {}",
            out.display()
        );
    }
    say!("reproduce took {:.2} s", start.elapsed().as_secs_f64());
    Ok(())
}
