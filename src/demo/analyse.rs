//! After the run: read what the daemons wrote, run the offline simulation of
//! the same config, compare, plot, and write the report.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use super::compare::{self, ControllerLog};
use super::report::{DelayReport, DemoFiles, DemoReport, DirFrames, FrameReport, StopReport};
use super::{configured_mean, describe_delay, describe_loss, figures, vcan};
use crate::closedloop::{TraceRow, read_trace};
use crate::config::LoopConfig;

/// Read what the daemons wrote, run the simulation, compare, plot.
#[allow(clippy::too_many_arguments)]
pub fn analyse(
    cfg: &LoopConfig,
    base: Option<&Path>,
    out: &Path,
    mut files: DemoFiles,
    periods: usize,
    vcan: vcan::VcanSetup,
    exit_status: Vec<(String, String)>,
    no_plots: bool,
) -> anyhow::Result<DemoReport> {
    let mut warnings = Vec::new();
    let f = std::fs::File::open(&files.plant_trace).with_context(|| {
        format!(
            "the plant wrote no trace at {}",
            files.plant_trace.display()
        )
    })?;
    let (_, mut rows) = read_trace(std::io::BufReader::new(f))
        .with_context(|| format!("reading {}", files.plant_trace.display()))?;
    let ctl = match ControllerLog::read(&files.controller_log) {
        Ok(l) => Some(l),
        Err(e) => {
            warnings.push(format!("controller log: {e:#}"));
            None
        }
    };
    // The plant does not know s, α, τsc: take them (and u) from the controller's log by k.
    if let Some(l) = &ctl
        && let (Some(k), Some(s), Some(u), Some(al), Some(mut tsc)) = (
            l.f64s("k"),
            l.f64s("s"),
            l.f64s("u"),
            l.f64s("alpha"),
            l.f64s("tau_sc"),
        )
    {
        // A "held" τsc repeats an older measurement: not a delay of this sample.
        if let Some(src) = l.strs("tau_source") {
            for (t, s) in tsc.iter_mut().zip(src) {
                if s == "held" {
                    *t = f64::NAN;
                }
            }
        }
        let by_k: std::collections::HashMap<u64, usize> = k
            .iter()
            .enumerate()
            .filter(|(_, k)| k.is_finite())
            .map(|(i, k)| (*k as u64, i))
            .collect();
        for r in &mut rows {
            if let Some(&i) = by_k.get(&r.k) {
                if r.s.is_nan() {
                    r.s = s[i];
                }
                if r.u.is_nan() {
                    r.u = u[i];
                }
                if r.alpha.is_nan() {
                    r.alpha = al[i];
                }
                if r.tau_sc.is_nan() {
                    r.tau_sc = tsc[i];
                }
            }
        }
    }
    // One row per k on the grid t = k·h. A plant that wakes late may record a
    // sample after a command already moved its state past t_k: counted, shown.
    rows.sort_by_key(|r| r.k);
    rows.dedup_by_key(|r| r.k);
    let h = cfg.timing.h;
    let off_grid = rows
        .iter()
        .filter(|r| (r.t - r.k as f64 * h).abs() > 1e-6)
        .count();
    if off_grid > 0 {
        warnings.push(format!(
            "{off_grid} plant samples were taken off their instant k·h (the plant woke late, e.g. an \
                overloaded machine); compared on k·h"
        ));
    }
    for r in &mut rows {
        r.t = r.k as f64 * h;
    }
    let window: Vec<TraceRow> = rows
        .iter()
        .filter(|r| (r.k as usize) < periods)
        .copied()
        .collect();
    let after: Vec<&TraceRow> = rows.iter().filter(|r| (r.k as usize) >= periods).collect();

    // The same loop, offline.
    let t_sim = Instant::now();
    let sim = crate::sim::simulate(cfg, base).context("offline simulation of the demo config")?;
    let sf = std::fs::File::create(&files.sim_trace)
        .with_context(|| format!("creating {}", files.sim_trace.display()))?;
    let mut w = crate::closedloop::TraceWriter::new(std::io::BufWriter::new(sf), sim.n)?;
    for r in &sim.rows {
        w.write(r)?;
    }
    w.flush()?;
    tracing::info!(
        "demo: simulation took {:.2} s",
        t_sim.elapsed().as_secs_f64()
    );
    let comparison = match compare::compare(&window, &sim.rows, periods, cfg) {
        Ok(c) => Some(c),
        Err(e) => {
            warnings.push(format!("no comparison with the simulation: {e:#}"));
            None
        }
    };

    // Delays.
    // Measured delays of the compared window: τsc of samples the controller
    // measured (not held), τca of commands that arrived.
    let tau_sc: Vec<f64> = window.iter().map(|r| r.tau_sc).collect();
    let mut sources: Vec<(String, usize)> = Vec::new();
    if let Some(src) = ctl.as_ref().and_then(|l| l.strs("tau_source")) {
        for s in src {
            match sources.iter_mut().find(|(n, _)| n == s) {
                Some(e) => e.1 += 1,
                None => sources.push((s.to_string(), 1)),
            }
        }
    }
    let tau_ca: Vec<f64> = window
        .iter()
        .filter(|r| !r.lost_ca)
        .map(|r| r.tau_ca)
        .collect();
    let gw: Option<serde_json::Value> = std::fs::read_to_string(&files.gateway_stats)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok());
    if gw.is_none() {
        warnings.push(format!(
            "no gateway statistics at {}",
            files.gateway_stats.display()
        ));
    }
    let dir_delay = |d: &str| {
        gw.as_ref()
            .and_then(|g| g.get(d))
            .and_then(|d| d.get("delay"))
            .filter(|v| !v.is_null())
            .cloned()
    };
    let dir_frames = |d: &str| {
        let c = gw.as_ref()?.get(d)?.get("counters")?;
        let g = |k: &str| c.get(k).and_then(serde_json::Value::as_u64).unwrap_or(0);
        Some(DirFrames {
            received: g("received"),
            forwarded: g("forwarded"),
            dropped: g("dropped_model")
                + g("dropped_overflow")
                + g("dropped_model_error")
                + g("tx_errors"),
            late: g("late"),
        })
    };
    let delays = DelayReport {
        configured_sc: describe_delay(&cfg.network.sc.delay),
        configured_ca: describe_delay(&cfg.network.ca.delay),
        configured_sc_mean_ms: configured_mean(&cfg.network.sc.delay).map(|v| v * 1e3),
        configured_ca_mean_ms: configured_mean(&cfg.network.ca.delay).map(|v| v * 1e3),
        controller_tau_sc: compare::delay_stats(&tau_sc),
        tau_sources: sources,
        plant_tau_ca: compare::delay_stats(&tau_ca),
        gateway_ab: dir_delay("ab"),
        gateway_ba: dir_delay("ba"),
    };
    let frames = FrameReport {
        configured_loss_sc: describe_loss(&cfg.network.sc.loss),
        configured_loss_ca: describe_loss(&cfg.network.ca.loss),
        gateway_ab: dir_frames("ab"),
        gateway_ba: dir_frames("ba"),
        controller_samples_lost: ctl.as_ref().and_then(|l| l.last("samples_lost")),
        controller_packets_late: ctl.as_ref().and_then(|l| l.last("late")),
        controller_failsafe_entries: ctl.as_ref().and_then(|l| l.last("failsafe_entries")),
        controller_rejected: ctl.as_ref().and_then(|l| l.last("rejected")),
        plant_commands_lost: window.iter().filter(|r| r.lost_ca).count(),
    };
    let last_u_a = after.last().map(|r| r.u_a);
    let safe = cfg.plant_daemon.safe_input;
    let stop = StopReport {
        periods_after_stop: after.len(),
        last_u_a,
        safe_input: safe,
        plant_went_safe: last_u_a.is_some_and(|u| (u - safe).abs() <= 1e-9 * (1.0 + safe.abs())),
        exit_status,
    };
    if window.len() < periods {
        warnings.push(format!(
            "the plant trace has {} of {periods} periods",
            window.len()
        ));
    }

    if !no_plots {
        let t_plot = Instant::now();
        let title = if cfg.title.is_empty() {
            "dsmc demo".to_string()
        } else {
            cfg.title.clone()
        };
        let band = crate::sim::summary::summarize(cfg, &sim)
            .ok()
            .and_then(|s| s.band.guaranteed);
        let mut plot = |r: Result<Vec<String>, crate::plot::PlotError>,
                        name: &str,
                        warnings: &mut Vec<String>| match r {
            Ok(v) => {
                for p in v {
                    let from = PathBuf::from(p);
                    let to = out.join("plots").join(name);
                    if std::fs::rename(&from, &to).is_ok() {
                        files.plots.push(to);
                    }
                }
            }
            Err(e) => warnings.push(format!("plot {name}: {e}")),
        };
        plot(
            crate::sim::plots::write_plots(
                &out.join("bus"),
                &format!("{title} — bus run"),
                &window,
                cfg.timing.h,
                band,
            ),
            "bus_response.png",
            &mut warnings,
        );
        let sim_rows: Vec<TraceRow> = sim
            .rows
            .iter()
            .filter(|r| (r.k as usize) < periods)
            .copied()
            .collect();
        plot(
            crate::sim::plots::write_plots(
                &out.join("sim"),
                &format!("{title} — offline simulation"),
                &sim_rows,
                cfg.timing.h,
                band,
            ),
            "sim_response.png",
            &mut warnings,
        );
        match figures::write_compare(
            &out.join("plots/compare.png"),
            &format!("{title}: bus run vs simulation"),
            &window,
            &sim_rows,
            band,
        ) {
            Ok(p) => files.plots.push(p),
            Err(e) => warnings.push(format!("plot compare.png: {e}")),
        }
        match figures::write_delays(
            &out.join("plots/delays.png"),
            "measured delays vs configured",
            &tau_sc,
            &tau_ca,
            configured_mean(&cfg.network.sc.delay),
            configured_mean(&cfg.network.ca.delay),
        ) {
            Ok(p) => files.plots.push(p),
            Err(e) => warnings.push(format!("plot delays.png: {e}")),
        }
        tracing::info!("demo: plots took {:.2} s", t_plot.elapsed().as_secs_f64());
    }

    let report = DemoReport {
        title: cfg.title.clone(),
        seconds: cfg.sim.duration,
        h: cfg.timing.h,
        law: cfg.law.kind().to_string(),
        interfaces: (cfg.gateway.a.clone(), cfg.gateway.b.clone()),
        vcan,
        comparison,
        delays,
        frames,
        stop,
        warnings,
        files,
        bus_rows: rows,
    };
    std::fs::write(
        out.join("demo.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )
    .context("writing demo.json")?;
    std::fs::write(out.join("summary.txt"), report.text()).context("writing summary.txt")?;
    Ok(report)
}
