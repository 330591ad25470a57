//! `dsmc demo`: the closed loop on a real bus. Starts the plant emulator on
//! interface A, the delay/loss gateway between A and B, and the controller on
//! B, all as child processes of this same binary with configs generated from
//! one [`LoopConfig`]; lets the loop run, stops it (controller first, so the
//! plant sees the safe command, holds and goes safe), then compares the plant's
//! trace with the offline simulation of the same config and writes plots.
//!
//! Layout of `--out DIR`:
//!
//! ```text
//! DIR/summary.txt  DIR/demo.json          what `dsmc demo` printed / the same as JSON
//! DIR/config/{plant,controller,gateway,demo}.toml   generated configs
//! DIR/bus/plant_trace.csv                  plant trace (sim::trace columns)
//! DIR/bus/controller.csv                   controller per-period log
//! DIR/bus/gateway_stats.json  DIR/bus/bus.log   gateway statistics, candump -L log (both interfaces)
//! DIR/sim/trace.csv                        offline simulation of the same config
//! DIR/plots/{bus_response,sim_response,compare,delays}.png
//! DIR/logs/{plant,controller,gateway}.log  the daemons' stdout+stderr
//! ```

pub mod children;
pub mod compare;
pub mod figures;
pub mod vcan;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;
use serde::Serialize;

use crate::cli::CliError;
use crate::config::{Disturbance, LoopConfig, Reference};
use crate::net::{DelaySpec, LinkSpec, LossSpec};
use crate::closedloop::trace::{TraceRow, read_trace};

use children::Daemon;
use compare::{Comparison, ControllerLog, DelayStats};

/// The built-in default config (examples/demo.toml), used without `--config`.
pub const DEFAULT_CONFIG: &str = include_str!("../../examples/demo.toml");

/// What to run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Loop config; None = [`DEFAULT_CONFIG`].
    pub config: Option<PathBuf>,
    /// `key=value` overrides (as `dsmc sim --set`).
    pub set: Vec<String>,
    /// Run length (overrides `sim.duration`).
    pub seconds: Option<f64>,
    pub out: PathBuf,
    /// The `dsmc` binary to start the daemons from.
    pub exe: PathBuf,
    /// Pass `--rt` to the daemons.
    pub rt: bool,
    pub no_plots: bool,
    /// Create missing vcan interfaces (when root).
    pub create_interfaces: bool,
    /// How long a daemon may take to open its sockets / to stop.
    pub patience: Duration,
}

impl DemoOptions {
    pub fn new(out: impl Into<PathBuf>, exe: impl Into<PathBuf>) -> Self {
        DemoOptions {
            config: None,
            set: Vec::new(),
            seconds: None,
            out: out.into(),
            exe: exe.into(),
            rt: false,
            no_plots: false,
            create_interfaces: true,
            patience: Duration::from_secs(10),
        }
    }
}

/// Load the config the demo runs: file or built-in, overrides, `--seconds`.
pub fn load_config(opts: &DemoOptions) -> anyhow::Result<(LoopConfig, Option<PathBuf>)> {
    let mut sets = opts.set.clone();
    if let Some(s) = opts.seconds {
        if !(s.is_finite() && s > 0.0 && s <= 3600.0) {
            return Err(CliError::Config(format!("--seconds {s}: must be > 0 and <= 3600")).into());
        }
        sets.push(format!("sim.duration={s:?}"));
    }
    let (cfg, base) = match &opts.config {
        Some(p) => {
            let cfg = LoopConfig::load(p, &sets).map_err(|e| CliError::Config(e.to_string()))?;
            let base = p.parent().map(|d| {
                if d.as_os_str().is_empty() {
                    PathBuf::from(".")
                } else {
                    d.to_path_buf()
                }
            });
            (cfg, base.map(|b| std::fs::canonicalize(&b).unwrap_or(b)))
        }
        None => (
            LoopConfig::parse_with(
                DEFAULT_CONFIG,
                Some(Path::new("examples/demo.toml (built in)")),
                &sets,
            )
            .map_err(|e| CliError::Config(e.to_string()))?,
            None,
        ),
    };
    Ok((cfg, base))
}

/// Relative file paths in the config, made absolute against `base` (the
/// generated configs live elsewhere).
fn absolutize(cfg: &mut LoopConfig, base: &Path) {
    let abs = |p: &str| {
        if Path::new(p).is_absolute() {
            p.to_string()
        } else {
            base.join(p).display().to_string()
        }
    };
    if let Disturbance::Csv { path, .. } = &mut cfg.disturbance {
        *path = abs(path);
    }
    if let Reference::Csv { path } = &mut cfg.reference {
        *path = abs(path);
    }
    let fix = |l: &mut LinkSpec| {
        if let DelaySpec::Trace { path: Some(p), .. } = &mut l.delay
            && p.is_relative()
        {
            *p = base.join(&*p);
        }
    };
    fix(&mut cfg.network.sc);
    fix(&mut cfg.network.ca);
    for r in &mut cfg.gateway.rules {
        fix(&mut r.link);
    }
    if let Some(k) = &mut cfg.can.auth_key {
        *k = abs(k);
    }
}

/// The gateway applies τsc on a→b and τca on b→a: a `network.total` that is
/// constant is split into those; a random total has no per-direction form.
fn split_total(cfg: &mut LoopConfig) -> anyhow::Result<()> {
    if let Some(total) = cfg.network.total.take() {
        match total {
            DelaySpec::Constant { value } => {
                cfg.network.sc.delay = DelaySpec::Constant {
                    value: value * cfg.network.split,
                };
                cfg.network.ca.delay = DelaySpec::Constant {
                    value: value * (1.0 - cfg.network.split),
                };
            }
            other => {
                return Err(CliError::Config(format!(
                    "network.total = {other:?}: the gateway delays each direction on its own; give \
                        network.sc.delay and network.ca.delay instead"
                ))
                .into());
            }
        }
    }
    Ok(())
}

/// Mean of a delay model where it has a closed form (seconds).
pub fn configured_mean(d: &DelaySpec) -> Option<f64> {
    match d {
        DelaySpec::Constant { value } => Some(*value),
        DelaySpec::Uniform { min, max } => Some(0.5 * (min + max)),
        DelaySpec::Normal {
            mean,
            min: None,
            max: None,
            ..
        } => Some(*mean),
        DelaySpec::Exponential {
            mean,
            shift,
            max: None,
        } => Some(mean + shift),
        _ => None,
    }
}

/// Short text of a delay model ("constant 6.400 ms").
pub fn describe_delay(d: &DelaySpec) -> String {
    match d {
        DelaySpec::Constant { value } => format!("constant {:.3} ms", value * 1e3),
        DelaySpec::Uniform { min, max } => format!("uniform {:.3}..{:.3} ms", min * 1e3, max * 1e3),
        other => serde_json::to_string(other).unwrap_or_else(|_| format!("{other:?}")),
    }
}

/// Short text of a loss model.
pub fn describe_loss(l: &LossSpec) -> String {
    match l {
        LossSpec::None => "none".into(),
        other => serde_json::to_string(other).unwrap_or_else(|_| format!("{other:?}")),
    }
}

/// Write `cfg` with extra `key=value` settings (applied like `--set`, so keys
/// that only the daemons define need no field here).
fn write_toml(path: &Path, cfg: &LoopConfig, what: &str, extra: &[String]) -> anyhow::Result<()> {
    let mut table: toml::Table =
        toml::Table::try_from(cfg).with_context(|| format!("serialising the {what} config"))?;
    for e in extra {
        crate::config::apply_override(&mut table, e)
            .map_err(|e| anyhow::anyhow!("{what} config: {e}"))?;
    }
    let text = toml::to_string(&table).with_context(|| format!("serialising the {what} config"))?;
    // The generated file must load exactly as the daemon will load it.
    LoopConfig::parse_with(&text, Some(path), &[])
        .map_err(|e| anyhow::anyhow!("generated {what} config does not load back: {e}"))?;
    std::fs::write(
        path,
        format!("# generated by dsmc demo for the {what}\n{text}"),
    )
    .with_context(|| format!("writing {}", path.display()))
}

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
    fn new(out: &Path) -> DemoFiles {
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

/// Run the demo. Errors name the daemon that failed and show its log tail.
pub fn run(opts: &DemoOptions) -> anyhow::Result<DemoReport> {
    let t0 = Instant::now();
    let (mut cfg, base) = load_config(opts)?;
    split_total(&mut cfg)?;
    let base_dir = base
        .clone()
        .unwrap_or_else(|| std::env::current_dir().unwrap_or_else(|_| PathBuf::from(".")));
    absolutize(&mut cfg, &base_dir);
    let h = cfg.timing.h;
    let seconds = cfg.sim.duration;
    let periods = cfg.periods();
    let (a, b) = (cfg.gateway.a.clone(), cfg.gateway.b.clone());

    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let out = std::fs::canonicalize(&opts.out).unwrap_or_else(|_| opts.out.clone());
    for d in ["config", "bus", "sim", "plots", "logs"] {
        std::fs::create_dir_all(out.join(d))
            .with_context(|| format!("creating {}", out.join(d).display()))?;
    }
    let mut files = DemoFiles::new(&out);
    for f in [
        &files.plant_trace,
        &files.controller_log,
        &files.gateway_stats,
        &files.bus_log,
    ] {
        let _ = std::fs::remove_file(f); // never analyse a previous run's files
    }

    // Per-daemon configs: the same loop, each on its own side of the gateway.
    let mut plant_cfg = cfg.clone();
    plant_cfg.can.interface = a.clone();
    plant_cfg.can.log = None;
    plant_cfg.plant_daemon.trace = Some(files.plant_trace.display().to_string());
    let mut ctl_cfg = cfg.clone();
    ctl_cfg.can.interface = b.clone();
    ctl_cfg.can.log = None;
    ctl_cfg.controller.log_csv = Some(files.controller_log.display().to_string());
    let gw_cfg = cfg.clone();
    write_toml(&files.plant_config, &plant_cfg, "plant", &[])?;
    write_toml(&files.controller_config, &ctl_cfg, "controller", &[])?;
    write_toml(&files.gateway_config, &gw_cfg, "gateway", &[])?;
    write_toml(
        &out.join("config/demo.toml"),
        &cfg,
        "demo (whole loop)",
        &[],
    )?;

    let vcan = vcan::ensure(&[&a, &b], opts.create_interfaces)?;

    let exe = children::staged_exe(&opts.exe);
    let rt: Vec<String> = if opts.rt {
        vec!["--rt".into()]
    } else {
        Vec::new()
    };
    let arg = |v: &[&str]| {
        v.iter()
            .map(|s| s.to_string())
            .chain(rt.iter().cloned())
            .collect::<Vec<String>>()
    };
    let p = |x: &Path| x.display().to_string();

    let (ra, rb) = (children::receivers(&a), children::receivers(&b));
    let mut gateway = Daemon::spawn(
        "gateway",
        &exe,
        &arg(&[
            "gateway",
            "--config",
            &p(&files.gateway_config),
            "--a",
            &a,
            "--b",
            &b,
            "--stats-json",
            &p(&files.gateway_stats),
            "--log",
            &p(&files.bus_log),
        ]),
        &files.logs[2],
    )?;
    children::wait_listening(&mut gateway, &[(&a, ra), (&b, rb)], opts.patience)?;
    let rb = children::receivers(&b);
    let mut controller = Daemon::spawn(
        "controller",
        &exe,
        &arg(&["controller", "--config", &p(&files.controller_config)]),
        &files.logs[1],
    )?;
    children::wait_listening(&mut controller, &[(&b, rb)], opts.patience)?;
    let ra = children::receivers(&a);
    let mut plant = Daemon::spawn(
        "plant",
        &exe,
        &arg(&["plant", "--config", &p(&files.plant_config)]),
        &files.logs[0],
    )?;
    children::wait_listening(&mut plant, &[(&a, ra)], opts.patience)?;
    eprintln!(
        "dsmc demo: plant on {a}, gateway {a} <-> {b}, controller on {b} (started in {:.1} s); running \
            {seconds} s ({periods} periods of h = {} ms)...",
        t0.elapsed().as_secs_f64(),
        h * 1e3
    );

    // Run until the plant has recorded the whole window.
    let deadline = Instant::now() + Duration::from_secs_f64(seconds) + opts.patience;
    let mut rows = RowCounter::default();
    loop {
        for d in [&mut gateway, &mut controller, &mut plant] {
            d.check_running()?;
        }
        if rows.update(&files.plant_trace) > periods {
            break;
        }
        if Instant::now() >= deadline {
            return Err(plant.failure(&format!(
                "recorded only {} of {periods} periods in {seconds} s + {} s",
                rows.rows(),
                opts.patience.as_secs()
            )));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // Controller first: it sends its safe command, which must still cross the
    // gateway; then the plant holds and goes safe after hold_timeout_periods.
    let mut statuses = Vec::new();
    let st = controller.terminate(opts.patience)?;
    statuses.push(("controller".to_string(), st.to_string()));
    let settle = (f64::from(cfg.plant_daemon.hold_timeout_periods) + 3.0) * h;
    std::thread::sleep(Duration::from_secs_f64(settle.max(0.2)));
    plant.check_running()?;
    let st = plant.terminate(opts.patience)?;
    statuses.push(("plant".to_string(), st.to_string()));
    let st = gateway.terminate(opts.patience)?;
    statuses.push(("gateway".to_string(), st.to_string()));
    for d in [&mut controller, &mut plant, &mut gateway] {
        if let Some(st) = d.poll()
            && !st.success()
        {
            return Err(d.failure(&format!("failed ({st})")));
        }
    }

    tracing::info!(
        "demo: loop run and stopped after {:.1} s; analysing",
        t0.elapsed().as_secs_f64()
    );
    analyse(
        &cfg,
        base.as_deref(),
        &out,
        files.clone(),
        periods,
        vcan,
        statuses,
        opts.no_plots,
    )
    .map(|mut r| {
        tracing::info!("demo: done after {:.1} s", t0.elapsed().as_secs_f64());
        files.plots = r.files.plots.clone();
        r.files = files;
        r
    })
}

/// Counts the complete data rows of a growing trace file, reading only what
/// was appended since the last call (the file may be on a slow 9p share).
#[derive(Default)]
struct RowCounter {
    file: Option<std::fs::File>,
    lines: usize,
}

impl RowCounter {
    fn update(&mut self, p: &Path) -> usize {
        use std::io::Read;
        if self.file.is_none() {
            self.file = std::fs::File::open(p).ok();
        }
        if let Some(f) = self.file.as_mut() {
            let mut buf = [0u8; 16384];
            while let Ok(n) = f.read(&mut buf) {
                if n == 0 {
                    break;
                }
                self.lines += buf[..n].iter().filter(|c| **c == b'\n').count();
            }
        }
        self.rows()
    }

    /// Data rows (lines after the header).
    fn rows(&self) -> usize {
        self.lines.saturating_sub(1)
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_file_paths_follow_the_config_directory() {
        let mut cfg = LoopConfig::from_toml_str(
            "[plant]\npreset = \"dc-motor\"\nx0 = [0.0, 0.0]\n[timing]\nh = 0.03\n[design]\n\
                cs = [2.5156, 31.6288]\n[law]\nkind = \"bartoszewicz\"\npsi = 1500.0\n",
        )
        .expect("config");
        cfg.can.auth_key = Some("keys/cmd.key".into());
        absolutize(&mut cfg, Path::new("/etc/dsmc"));
        assert_eq!(cfg.can.auth_key.as_deref(), Some("/etc/dsmc/keys/cmd.key"));
        cfg.can.auth_key = Some("/abs/cmd.key".into());
        absolutize(&mut cfg, Path::new("/etc/dsmc"));
        assert_eq!(cfg.can.auth_key.as_deref(), Some("/abs/cmd.key"));
    }
}
