//! `dsmc demo`: the closed loop on a real bus. Starts the plant emulator on
//! interface A, the delay/loss gateway between A and B, and the controller on
//! B, all as child processes of this same binary with configs generated from
//! one [`LoopConfig`]; lets the loop run, stops it (controller first, so the
//! plant sees the safe command, holds and goes safe), then compares the plant's
//! trace with the offline simulation of the same config and writes plots.
//!
//! Floor: a runner above both [`crate::sim`] and [`crate::daemon`] (it runs
//! the simulator and starts the daemons), below the command line (src/cli); its
//! [`DemoError`] is turned into an exit code there.
//!
//! Layout of `--out DIR`:
//!
//! ```text
//! DIR/summary.txt  DIR/demo.json          what `dsmc demo` printed / the same as JSON
//! DIR/config/{plant,controller,gateway,demo}.toml   generated configs
//! DIR/bus/plant_trace.csv                  plant trace (closedloop::trace columns)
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

mod analyse;
mod report;

pub use analyse::analyse;
pub use report::{DelayReport, DemoFiles, DemoReport, DirFrames, FrameReport, StopReport};

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::{Disturbance, LoopConfig, Reference};
use crate::net::{DelaySpec, LinkSpec, LossSpec};

use children::Daemon;

/// A demo error that decides how `dsmc demo` exits (the command line maps
/// it to its exit code; anything else is a plain failure).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DemoError {
    /// Bad config or option.
    #[error("{0}")]
    Config(String),
    /// No SocketCAN, or the vcan interfaces cannot be set up.
    #[error("{0}")]
    NoCan(String),
}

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
            return Err(
                DemoError::Config(format!("--seconds {s}: must be > 0 and <= 3600")).into(),
            );
        }
        sets.push(format!("sim.duration={s:?}"));
    }
    let (cfg, base) = match &opts.config {
        Some(p) => {
            let cfg = LoopConfig::load(p, &sets).map_err(|e| DemoError::Config(e.to_string()))?;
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
            .map_err(|e| DemoError::Config(e.to_string()))?,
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
                return Err(DemoError::Config(format!(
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
