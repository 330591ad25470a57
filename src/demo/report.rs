//! What `dsmc demo` reports: files, delays, frames, the stop, and the
//! summary text it prints.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::compare::{Comparison, DelayStats};
use super::vcan;
use crate::closedloop::TraceRow;

/// Files of one demo run.
#[derive(Debug, Clone, Serialize)]
pub struct DemoFiles {
    pub plant_config: PathBuf,
    pub controller_config: PathBuf,
    pub gateway_config: PathBuf,
    pub plant_trace: PathBuf,
    pub controller_log: PathBuf,
    pub gateway_stats: PathBuf,
    pub bus_log: PathBuf,
    pub sim_trace: PathBuf,
    pub plots: Vec<PathBuf>,
    pub logs: Vec<PathBuf>,
}

impl DemoFiles {
    pub(super) fn new(out: &Path) -> DemoFiles {
        DemoFiles {
            plant_config: out.join("config/plant.toml"),
            controller_config: out.join("config/controller.toml"),
            gateway_config: out.join("config/gateway.toml"),
            plant_trace: out.join("bus/plant_trace.csv"),
            controller_log: out.join("bus/controller.csv"),
            gateway_stats: out.join("bus/gateway_stats.json"),
            bus_log: out.join("bus/bus.log"),
            sim_trace: out.join("sim/trace.csv"),
            plots: Vec::new(),
            logs: ["plant", "controller", "gateway"]
                .iter()
                .map(|n| out.join(format!("logs/{n}.log")))
                .collect(),
        }
    }
}

/// Delays measured on the bus vs configured.
#[derive(Debug, Clone, Serialize)]
pub struct DelayReport {
    pub configured_sc: String,
    pub configured_ca: String,
    pub configured_sc_mean_ms: Option<f64>,
    pub configured_ca_mean_ms: Option<f64>,
    /// τsc per period as the controller measured it (its log), and which source it used.
    pub controller_tau_sc: Option<DelayStats>,
    pub tau_sources: Vec<(String, usize)>,
    /// τca per command as the actuator measured it (plant trace).
    pub plant_tau_ca: Option<DelayStats>,
    /// The gateway's own measurement per direction (ingress RX stamp → egress TX).
    pub gateway_ab: Option<serde_json::Value>,
    pub gateway_ba: Option<serde_json::Value>,
}

/// Frame counters of one gateway direction.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct DirFrames {
    pub received: u64,
    pub forwarded: u64,
    pub dropped: u64,
    pub late: u64,
}

/// Frames forwarded/dropped/late.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FrameReport {
    pub configured_loss_sc: String,
    pub configured_loss_ca: String,
    pub gateway_ab: Option<DirFrames>,
    pub gateway_ba: Option<DirFrames>,
    /// Controller counters at its last logged period.
    pub controller_samples_lost: Option<f64>,
    pub controller_packets_late: Option<f64>,
    pub controller_failsafe_entries: Option<f64>,
    pub controller_rejected: Option<f64>,
    /// Periods of the plant trace whose command never arrived (lost_ca).
    pub plant_commands_lost: usize,
}

/// What happened after the controller was stopped.
#[derive(Debug, Clone, Serialize)]
pub struct StopReport {
    /// Plant periods recorded after the compared window (controller stopped).
    pub periods_after_stop: usize,
    pub last_u_a: Option<f64>,
    pub safe_input: f64,
    /// The plant's final input equals its configured safe input.
    pub plant_went_safe: bool,
    pub exit_status: Vec<(String, String)>,
}

/// Everything `dsmc demo` reports (also written as demo.json).
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    pub title: String,
    pub seconds: f64,
    pub h: f64,
    pub law: String,
    pub interfaces: (String, String),
    pub vcan: vcan::VcanSetup,
    pub comparison: Option<Comparison>,
    pub delays: DelayReport,
    pub frames: FrameReport,
    pub stop: StopReport,
    pub warnings: Vec<String>,
    pub files: DemoFiles,
    #[serde(skip)]
    pub bus_rows: Vec<TraceRow>,
}

fn o(v: Option<f64>, prec: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.prec$}"))
}

fn gw_delay_line(v: &Option<serde_json::Value>) -> String {
    let Some(v) = v else { return "-".into() };
    let g = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
    format!(
        "n {} mean {} p50 {} p99 {} max {} ms",
        v.get("count")
            .and_then(serde_json::Value::as_u64)
            .unwrap_or(0),
        o(g("mean_ms"), 3),
        o(g("p50_ms"), 3),
        o(g("p99_ms"), 3),
        o(g("max_ms"), 3)
    )
}

fn stats_line(s: &Option<DelayStats>) -> String {
    match s {
        Some(s) => format!(
            "n {} mean {:.3} std {:.3} min {:.3} p50 {:.3} p99 {:.3} max {:.3} ms",
            s.count, s.mean_ms, s.std_ms, s.min_ms, s.p50_ms, s.p99_ms, s.max_ms
        ),
        None => "-".into(),
    }
}

impl DemoReport {
    /// The summary `dsmc demo` prints.
    pub fn text(&self) -> String {
        let mut t = String::new();
        let (a, b) = &self.interfaces;
        t += &format!("dsmc demo: {}\n", self.title);
        t += &format!(
            "  loop: plant on {a} <-> gateway <-> controller on {b}; law {}; h = {} ms; {} s\n",
            self.law,
            self.h * 1e3,
            self.seconds
        );
        if let Some(c) = &self.comparison {
            t += "\ntracking (plant trace on the bus vs offline simulation, same config):\n";
            t += &format!("  {:<28} {:>12} {:>12}\n", "", "bus", "simulation");
            let row = |name: &str, b: Option<f64>, s: Option<f64>, p: usize| {
                format!("  {:<28} {:>12} {:>12}\n", name, o(b, p), o(s, p))
            };
            t += &row("IAE", c.bus.iae, c.sim.iae, 4);
            t += &row(
                &format!("settling (2 % = {:.3}) s", c.bus.settling_band),
                c.bus.settling_time,
                c.sim.settling_time,
                3,
            );
            t += &row(
                "overshoot %",
                c.bus.overshoot_percent,
                c.sim.overshoot_percent,
                3,
            );
            t += &row("max |u|", c.bus.max_abs_u, c.sim.max_abs_u, 2);
            t += &row("max |u_a|", c.bus.max_abs_u_a, c.sim.max_abs_u_a, 2);
            t += &row("|s| disturbance band", c.bus.s_band, c.sim.s_band, 4);
            t += &row("final error", c.bus.final_error, c.sim.final_error, 5);
            t += &format!(
                "  {:<28} {:>12} {:>12}\n",
                "verdict",
                if c.bus.stable { "STABLE" } else { "UNSTABLE" },
                if c.sim.stable { "STABLE" } else { "UNSTABLE" }
            );
            t += &format!(
                "  match: IAE ratio bus/sim {} | settling diff {} s | max|dy| {:.5} at t = {:.3} s | rms dy \
                    {:.5} | max|dy| after settling {} | max|du| {:.3}  ({} common periods)\n",
                o(c.iae_ratio, 4),
                o(c.settling_diff, 3),
                c.max_abs_dy,
                c.t_max_abs_dy,
                c.rms_dy,
                o(c.max_abs_dy_settled, 5),
                c.max_abs_du,
                c.common_periods
            );
        }
        let d = &self.delays;
        t += "\ndelays (measured vs configured):\n";
        t += &format!("  tau_sc configured {}\n", d.configured_sc);
        t += &format!(
            "    controller measured  {}\n",
            stats_line(&d.controller_tau_sc)
        );
        if !d.tau_sources.is_empty() {
            t += &format!(
                "    source: {}\n",
                d.tau_sources
                    .iter()
                    .map(|(s, n)| format!("{s} x{n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        t += &format!(
            "    gateway a->b         {}\n",
            gw_delay_line(&d.gateway_ab)
        );
        t += &format!("  tau_ca configured {}\n", d.configured_ca);
        t += &format!("    actuator measured    {}\n", stats_line(&d.plant_tau_ca));
        t += &format!(
            "    gateway b->a         {}\n",
            gw_delay_line(&d.gateway_ba)
        );
        let f = &self.frames;
        t += "\nframes:\n";
        let dir = |n: &str, x: &Option<DirFrames>, loss: &str| match x {
            Some(x) => format!(
                "  gateway {n}: received {} forwarded {} dropped {} late {} (configured loss {loss})\n",
                x.received, x.forwarded, x.dropped, x.late
            ),
            None => format!("  gateway {n}: -\n"),
        };
        t += &dir("a->b", &f.gateway_ab, &f.configured_loss_sc);
        t += &dir("b->a", &f.gateway_ba, &f.configured_loss_ca);
        t += &format!(
            "  controller: samples lost {} | late packets {} | fail-safe entries {} | rejected frames {}\n",
            o(f.controller_samples_lost, 0),
            o(f.controller_packets_late, 0),
            o(f.controller_failsafe_entries, 0),
            o(f.controller_rejected, 0)
        );
        t += &format!(
            "  plant: periods without a command {}\n",
            f.plant_commands_lost
        );
        let s = &self.stop;
        t += &format!(
            "\nstop: controller first; plant recorded {} more periods, final input u_a = {} ({}; safe input \
                {})\n",
            s.periods_after_stop,
            o(s.last_u_a, 4),
            if s.plant_went_safe {
                "went safe"
            } else {
                "NOT at the safe input"
            },
            s.safe_input
        );
        t += &format!(
            "  exit: {}\n",
            s.exit_status
                .iter()
                .map(|(n, st)| format!("{n} {st}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for w in &self.warnings {
            t += &format!("warning: {w}\n");
        }
        let out = self
            .files
            .plant_trace
            .parent()
            .and_then(Path::parent)
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        t += &format!("\nresults in {out}/: summary.txt demo.json bus/ sim/ config/ logs/\n");
        for p in &self.files.plots {
            t += &format!("  plot {}\n", p.display());
        }
        t
    }
}
