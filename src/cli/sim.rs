//! `dsmc sim`: run the offline closed-loop simulation of one config.

/// println! that ignores a closed stdout (e.g. `| head`) instead of panicking.
macro_rules! say {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($t)*);
    }};
}

use std::path::PathBuf;

use anyhow::Context;

use crate::cli::CliError;
use crate::config::LoopConfig;

/// Simulate one loop config: exact plant propagation between events, the
/// configured network delays/losses, the same law and actuator code as the
/// daemons.
///
/// Writes into --out: trace.csv (one row per period; columns documented in
/// docs/config.md and `closedloop::trace`), summary.json (IAE, ISE, ITAE, 2 %
/// settling per reference step, overshoot, max |u| and max |u_a|, chattering,
/// |s| disturbance band, final error, the same between the samples, stability
/// verdict with its rule, seed, design and the config echoed) and
/// response.png (output vs reference, s(k) with its band, u and u_a, delays
/// and losses, each with a magnified view of the first ten periods).
#[derive(clap::Args, Debug)]
#[command(after_help = "Writes into --out: trace.csv (one row per period: \
        k,t,r,x0..,y,e,s,u,u_a,d,tau_sc,tau_ca,alpha,alpha_p,lost_sc,lost_ca,saturated; docs/config.md), \
            summary.json (IAE, ISE, ITAE, 2 % settling per reference step, overshoot, max |u| and max |u_a|, \
                chattering whole run and steady state, |s| disturbance band, final error, the same between \
                    the samples (sim.intersample points per period, exact plant), stability verdict with its \
                        rule (all states and s), seed, Cs, theoretical band, counters, the config echoed) and \
                            response.png (output vs reference, s(k) with its band, u and u_a, delays and \
                                losses; magnified first ten periods); with --intersample-trace also \
                                    intersample.csv (k,j,t,r,x0..,y,e,u_a,d every h/M).

The plant is propagated exactly between events (sample, arrival, actuation); the law and actuator \
    compensator are the daemons' own code.\n\nWith a [bus] section the network is the CAN bus model \
    (docs/config.md, docs/can-bus.md): trace.csv, summary.json and response.png are loop 0's, \
    loopN/ holds the same for the other loops, frames.csv one line per frame (queueing, wire and \
    response time, attempts, outcome) and bus.json the bus load and per-ID response times beside \
    the Davis et al. (2007) bound; intersample metrics are not computed on the bus.\n\nExamples:\n  dsmc sim --config \
        examples/ch4_dc_motor_tau12.8.toml --out out/ch4\n  dsmc sim --config \
            examples/ch6_random_delay_loss.toml --out out/ch6 --seed 7 --set network.sc.loss.p=0.5")]
pub struct Args {
    /// Loop config (TOML).
    #[arg(long, short)]
    pub config: PathBuf,
    /// Output directory (created if missing).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Master seed of every random stream (overrides sim.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override a config key by dotted path, value parsed as TOML (repeatable),
    /// e.g. --set law.psi=100 --set 'network.sc.delay={kind="constant",value=0.01}'.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Skip the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Also write intersample.csv: the exact plant every h/M between the samples
    /// (M = sim.intersample, default 10): k,j,t,r,x0..,y,e,u_a,d.
    #[arg(long)]
    pub intersample_trace: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut sets = args.set.clone();
    if let Some(s) = args.seed {
        sets.push(format!("sim.seed={s}"));
    }
    let cfg = LoopConfig::load(&args.config, &sets).map_err(|e| CliError::Config(e.to_string()))?;
    let base = args.config.parent().map(|p| p.to_path_buf());
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    tracing::info!(
        seed = cfg.sim.seed,
        periods = cfg.periods(),
        "simulating {}",
        args.config.display()
    );
    if cfg.bus.is_some() {
        return run_bus(&args, &cfg, base.as_deref());
    }
    let res = crate::sim::simulate(&cfg, base.as_deref())
        .map_err(|e| crate::cli::locate_config_error(e, &args.config))?;
    let trace_path = args.out.join("trace.csv");
    let f = std::fs::File::create(&trace_path)
        .with_context(|| format!("creating {}", trace_path.display()))?;
    let mut w = crate::closedloop::TraceWriter::new(std::io::BufWriter::new(f), res.n)?;
    for r in &res.rows {
        w.write(r)?;
    }
    w.flush()
        .with_context(|| format!("writing {}", trace_path.display()))?;
    if args.intersample_trace {
        let p = args.out.join("intersample.csv");
        let f = std::fs::File::create(&p).with_context(|| format!("creating {}", p.display()))?;
        let mut w = crate::closedloop::trace::FineWriter::new(std::io::BufWriter::new(f), res.n)?;
        for r in &res.fine {
            w.write(r)?;
        }
        w.flush()
            .with_context(|| format!("writing {}", p.display()))?;
    }
    let summary = crate::sim::summary::summarize(&cfg, &res)?;
    let sp = args.out.join("summary.json");
    std::fs::write(&sp, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", sp.display()))?;
    if !args.no_plots {
        let mut title = if cfg.title.is_empty() {
            args.config.display().to_string()
        } else {
            cfg.title.clone()
        };
        if !args.set.is_empty() {
            title = format!("{title} [{}]", args.set.join(" "));
        }
        crate::sim::plots::write_plots(
            &args.out,
            &title,
            &res.rows,
            cfg.timing.h,
            summary.band.guaranteed,
        )?;
    }
    let m = &summary.metrics;
    let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
    say!(
        "{}: seed {} | {} | IAE {} | settling {} s | overshoot {} % | max|u| {} | max|u_a| {} | |s| band {} \
            | lost sc {} ca {}",
        args.config.display(),
        cfg.sim.seed,
        if m.verdict.stable {
            "STABLE"
        } else {
            "UNSTABLE"
        },
        fmt(m.iae),
        fmt(m.settling_time),
        fmt(m.overshoot_percent),
        fmt(m.max_abs_u),
        fmt(m.max_abs_u_a),
        fmt(m.s_band),
        summary.stats.sensor_samples_lost,
        summary.stats.commands_lost
    );
    say!("  verdict: {}", m.verdict.reason);
    if let Some(i) = &m.intersample {
        say!(
            "  between samples (h/{}): settling {} s | max|e| over the tail {:.4} (at the samples {}) | IAE {:.4}",
            i.per_period,
            fmt(i.settling_time),
            i.tail_max_abs_e,
            fmt(m.tail_max_abs_e),
            i.iae
        );
    }
    for w in &summary.warnings {
        say!("  warning: {w}");
    }
    say!(
        "  wrote {}/{{trace.csv,summary.json{}{}}}",
        args.out.display(),
        if args.intersample_trace {
            ",intersample.csv"
        } else {
            ""
        },
        if args.no_plots { "" } else { ",response.png" }
    );
    Ok(())
}

/// `dsmc sim` of a config with `[bus]`: every loop's trace and summary, frames.csv, bus.json.
fn run_bus(args: &Args, cfg: &LoopConfig, base: Option<&std::path::Path>) -> anyhow::Result<()> {
    let run = crate::sim::busnet::simulate_bus(cfg, base)
        .map_err(|e| crate::cli::locate_config_error(e, &args.config))?;
    for (i, l) in run.loops.iter().enumerate() {
        let dir = if i == 0 {
            args.out.clone()
        } else {
            args.out.join(&l.name)
        };
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let tp = dir.join("trace.csv");
        let f = std::fs::File::create(&tp).with_context(|| format!("creating {}", tp.display()))?;
        let mut w = crate::closedloop::TraceWriter::new(std::io::BufWriter::new(f), l.result.n)?;
        for r in &l.result.rows {
            w.write(r)?;
        }
        w.flush()
            .with_context(|| format!("writing {}", tp.display()))?;
        let summary = crate::sim::summary::summarize(&l.cfg, &l.result)?;
        let sp = dir.join("summary.json");
        let mut v = serde_json::to_value(&summary)?;
        v["bus"] = serde_json::to_value(l.bus)?;
        v["base_id"] = format!("{:#x}", l.base_id).into();
        std::fs::write(&sp, serde_json::to_string_pretty(&v)? + "\n")
            .with_context(|| format!("writing {}", sp.display()))?;
        if !args.no_plots {
            let title = format!(
                "{} [{} on the bus, base {:#x}]",
                if cfg.title.is_empty() {
                    args.config.display().to_string()
                } else {
                    cfg.title.clone()
                },
                l.name,
                l.base_id
            );
            crate::sim::plots::write_plots(
                &dir,
                &title,
                &l.result.rows,
                l.cfg.timing.h,
                summary.band.guaranteed,
            )?;
        }
        let m = &summary.metrics;
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        say!(
            "{} (base {:#x}): {} | IAE {} | settling {} s | lost sc {} ca {} | refused sc {} ca {} | dropped sc {} ca {}",
            l.name,
            l.base_id,
            if m.verdict.stable {
                "STABLE"
            } else {
                "UNSTABLE"
            },
            fmt(m.iae),
            fmt(m.settling_time),
            l.result.stats.sensor_samples_lost,
            l.result.stats.commands_lost,
            l.bus.sensor_refused,
            l.bus.commands_refused,
            l.bus.sensor_dropped,
            l.bus.commands_dropped
        );
    }
    let fp = args.out.join("frames.csv");
    let f = std::fs::File::create(&fp).with_context(|| format!("creating {}", fp.display()))?;
    crate::sim::busnet::write_frames(std::io::BufWriter::new(f), &run.frames)
        .with_context(|| format!("writing {}", fp.display()))?;
    let bp = args.out.join("bus.json");
    std::fs::write(&bp, serde_json::to_string_pretty(&run.summary)? + "\n")
        .with_context(|| format!("writing {}", bp.display()))?;
    let s = &run.summary;
    say!(
        "bus {} bit/s: {} loops | load {:.3} (worst-case utilisation {:.3}) | {} frames | {} error frames",
        s.bitrate,
        s.loops,
        s.load,
        s.utilisation_worst_case,
        s.frames,
        s.error_frames
    );
    for id in &s.ids {
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        say!(
            "  {} {:<18} n {:>6} | mean {} p99 {} max {} us | bound {} us{}",
            id.id,
            id.name,
            id.delivered,
            f(id.mean_us),
            f(id.p99_us),
            f(id.max_us),
            f(id.bound_us),
            if id.dropped + id.refused > 0 {
                format!(" | dropped {} refused {}", id.dropped, id.refused)
            } else {
                String::new()
            }
        );
    }
    say!("  bound: {}", s.bound_note);
    say!(
        "  wrote {}/{{trace.csv,summary.json,frames.csv,bus.json{}}}{}",
        args.out.display(),
        if args.no_plots { "" } else { ",response.png" },
        if run.loops.len() > 1 {
            " and loop1.. subfolders"
        } else {
            ""
        }
    );
    Ok(())
}
