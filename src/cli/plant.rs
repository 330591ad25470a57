//! `dsmc plant`: the plant emulator daemon (sensor + actuator + exact real-time physics).

use std::path::PathBuf;
use std::time::Duration;

use crate::cli::CliError;
use crate::daemon::common::{RtArgs, StopFlag};
use crate::daemon::plant::{self, PlantOptions};

/// Emulate the configured plant on a CAN interface: sample every h, apply
/// commands at their kernel RX instant through the actuator compensator,
/// hold then go safe when commands stop, write the simulator's trace CSV.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Loop configuration (TOML, the same file `dsmc sim` runs). Not needed with --canopen.
    #[arg(long, value_name = "FILE", required_unless_present = "canopen")]
    pub config: Option<PathBuf>,
    /// CAN interface (overrides can.interface).
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// Trace CSV (overrides plant_daemon.trace); one row per period, flushed per row.
    #[arg(long, value_name = "FILE")]
    pub trace: Option<String>,
    /// Stop after this many seconds (default: until Ctrl-C / SIGTERM).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// candump -L log of every frame sent and received (overrides can.log).
    #[arg(long, value_name = "FILE")]
    pub candump_log: Option<String>,
    /// Seconds between summary log lines.
    #[arg(long, default_value_t = 5.0, value_name = "S")]
    pub summary_every: f64,
    /// Override a config key, e.g. --set plant_daemon.hold_timeout_periods=10 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub rt: RtArgs,
    /// CANopen (CiA 402) mode: see docs/canopen.md.
    #[command(flatten, next_help_heading = "CANopen (CiA 402) mode")]
    pub canopen: crate::daemon::canopen::DriveArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.canopen.config.is_some() {
        args.rt.apply()?;
        return crate::daemon::canopen::run_drive(&args.canopen, StopFlag::from_signals());
    }
    let Some(config) = args.config.clone() else {
        return Err(CliError::Config("--config FILE is required (or --canopen FILE for CANopen mode)".into()).into());
    };
    let mut overrides = args.set.clone();
    if let Some(i) = &args.can {
        overrides.push(format!("can.interface={}", toml_str(i)));
    }
    if let Some(l) = &args.candump_log {
        overrides.push(format!("can.log={}", toml_str(l)));
    }
    let cfg = super::controller::load_config(&config, &overrides)?;
    let duration = super::controller::duration_arg(args.duration)?;
    let summary_every = super::controller::duration_arg(Some(args.summary_every))?.unwrap_or(Duration::from_secs(5));
    args.rt.apply()?;
    let stop = StopFlag::from_signals();
    let opts = PlantOptions { duration, trace: args.trace.clone(), summary_every };
    plant::run(&cfg, config.parent(), &opts, &stop)?;
    Ok(())
}

/// A string as a TOML string literal (for `--set` style overrides).
pub fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}
