//! `dsmc controller`: the controller daemon.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::cli::CliError;
use crate::config::LoopConfig;
use crate::daemon::common::{RtArgs, StopFlag};
use crate::daemon::controller::{self, ControllerOptions};

/// Run the configured DSMC law on sensor frames from a CAN interface:
/// measure τsc per sample, step the law, send commands; fail-safe when
/// samples stop; per-period CSV log.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Loop configuration (TOML, the same file `dsmc sim` runs). Not needed with --canopen.
    #[arg(long, value_name = "FILE", required_unless_present = "canopen")]
    pub config: Option<PathBuf>,
    /// CAN interface (overrides can.interface).
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// Per-period CSV log (overrides controller.log_csv).
    #[arg(long, value_name = "FILE")]
    pub log_csv: Option<String>,
    /// Where τsc comes from: timestamp, gateway-report or sync (overrides controller.delay_source).
    #[arg(long, value_name = "SOURCE")]
    pub delay_source: Option<String>,
    /// Also step on a local timer (overrides controller.time_triggered).
    #[arg(long)]
    pub time_triggered: bool,
    /// Stop after this many seconds (default: until Ctrl-C / SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// candump -L log of every frame sent and received (overrides can.log).
    #[arg(long, value_name = "FILE")]
    pub candump_log: Option<String>,
    /// Seconds between summary log lines.
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    pub summary_every: f64,
    /// Override a config key, e.g. --set controller.failsafe_periods=3 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub rt: RtArgs,
    /// CANopen (CiA 402) mode: see docs/canopen.md.
    #[command(flatten, next_help_heading = "CANopen (CiA 402) mode")]
    pub canopen: crate::daemon::canopen::MasterArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.canopen.config.is_some() {
        args.rt.apply()?;
        return crate::daemon::canopen::run_master(&args.canopen, StopFlag::from_signals());
    }
    let Some(config) = args.config.clone() else {
        return Err(CliError::Config("--config FILE is required (or --canopen FILE for CANopen mode)".into()).into());
    };
    use super::plant::toml_str;
    let mut overrides = args.set.clone();
    if let Some(i) = &args.can {
        overrides.push(format!("can.interface={}", toml_str(i)));
    }
    if let Some(l) = &args.candump_log {
        overrides.push(format!("can.log={}", toml_str(l)));
    }
    if let Some(d) = &args.delay_source {
        overrides.push(format!("controller.delay_source={}", toml_str(d)));
    }
    if args.time_triggered {
        overrides.push("controller.time_triggered=true".into());
    }
    let cfg = load_config(&config, &overrides)?;
    let duration = duration_arg(args.duration)?;
    let summary_every = duration_arg(Some(args.summary_every))?.unwrap_or(Duration::from_secs(5));
    args.rt.apply()?;
    let stop = StopFlag::from_signals();
    let opts = ControllerOptions { duration, log_csv: args.log_csv.clone(), summary_every };
    controller::run(&cfg, config.parent(), &opts, &stop)?;
    Ok(())
}

/// Load and validate a config; errors become exit code 2 with the key path.
pub fn load_config(path: &Path, overrides: &[String]) -> anyhow::Result<LoopConfig> {
    LoopConfig::load(path, overrides).map_err(|e| CliError::Config(e.to_string()).into())
}

/// `--duration`-style seconds: finite and > 0 (exit code 2 otherwise).
pub fn duration_arg(s: Option<f64>) -> anyhow::Result<Option<Duration>> {
    match s {
        None => Ok(None),
        Some(v) if v.is_finite() && v > 0.0 && v < 1e9 => Ok(Some(Duration::from_secs_f64(v))),
        Some(v) => Err(CliError::Config(format!("duration {v} is out of range: must be > 0 seconds")).into()),
    }
}
