//! `dsmc plant`: the plant emulator daemon (sensor + actuator + exact real-time physics).

use crate::cli::daemon_args::DaemonArgs;
use crate::daemon::common::StopFlag;
use crate::daemon::plant::{self, PlantOptions};

/// Emulate the configured plant on a CAN interface: sample every h, apply
/// commands at their kernel RX instant through the actuator compensator,
/// hold then go safe when commands stop, write the simulator's trace CSV.
/// Only plausible commands act (counter window, a sample taken at most
/// plant_daemon.max_sample_lag periods ago, |u| <= limits.u_max; implausible
/// ones in a row put the actuator safe); a state beyond limits.x_max stops
/// the plant with a fault (exit 1). docs/daemons.md, "Plausibility".
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Plausibility (docs/daemons.md): a command acts only if its counter is at most \
        plant_daemon.max_delta_counter ahead, it refers to a sample taken at most \
        plant_daemon.max_sample_lag periods ago and |u| <= limits.u_max; \
        plant_daemon.implausible_failsafe rejections in a row apply the safe input until two \
        consecutive in-order commands arrive. The applied input is clipped to +-limits.u_max; a state \
        beyond +-limits.x_max stops the plant with a fault (exit 1). Every rejection is counted by kind \
        in the summary and the STATUS frames."
)]
pub struct Args {
    #[command(flatten)]
    pub daemon: DaemonArgs,
    /// Trace CSV (overrides plant_daemon.trace); one row per period, flushed per row;
    /// an existing file is kept as FILE.1 (up to .5).
    #[arg(long, value_name = "FILE")]
    pub trace: Option<String>,
    /// Sample ahead: wake this long before each sampling instant kh, compute x(kh) and encode
    /// it, then spin to kh and send, so the frames leave at kh (a command arriving in between
    /// still acts at its RX time: the state is corrected and re-encoded). `auto` calibrates the
    /// lead from the measured wake lateness + compute time (95th percentile + 100 us, at most
    /// h/4; reported at the stop); a number is microseconds. Timer mode only, not with
    /// `[playout]`. docs/daemons.md, "Sampling on time".
    #[arg(long, value_name = "off|auto|US", default_value = "off")]
    pub sample_lead: plant::SampleLead,
    /// CANopen (CiA 402) mode: see docs/canopen.md.
    #[command(flatten, next_help_heading = "CANopen (CiA 402) mode")]
    pub canopen: crate::daemon::canopen::DriveArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.canopen.config.is_some() {
        super::daemon_args::duration_arg("--canopen-duration", args.canopen.duration)?;
        args.daemon.rt.apply()?;
        return crate::daemon::canopen::run_drive(&args.canopen, StopFlag::from_signals());
    }
    let loaded = args.daemon.load(&[])?;
    args.daemon.rt.apply()?;
    let stop = StopFlag::from_signals();
    let opts = PlantOptions {
        duration: loaded.duration,
        trace: args.trace.clone(),
        summary_every: loaded.summary_every,
        sample_lead: args.sample_lead,
    };
    plant::run(&loaded.cfg, loaded.base(), &opts, &stop)?;
    Ok(())
}
