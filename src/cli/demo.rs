//! `dsmc demo`: the closed loop on vcan (plant, gateway, controller), with
//! summary, plots and the offline simulation beside it. Logic: `crate::demo`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;

use crate::demo::{self, DemoError, DemoOptions};

/// Run plant (interface A), gateway (A <-> B) and controller (B) as child
/// processes for N seconds, stop them (controller first, so the plant sees
/// the safe command), then print tracking metrics, measured delays vs
/// configured, frame counters, and how closely the bus run matches the
/// offline simulation of the same config. Needs vcan0/vcan1 (created when
/// run as root) or run it through `scripts/demo`, which uses a VM when the
/// host kernel has no SocketCAN.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Default config: examples/demo.toml (built in): DC motor, h = 30 ms, tau = 12.8 ms split \
        6.4/6.4 ms, \
Bartoszewicz law, psi = 1500, 10 s.\n\nExamples:\n  dsmc demo --out out/demo\n  dsmc demo --seconds 3 --set \
    network.sc.loss='{kind=\"bernoulli\",p=0.2}'\n  \
dsmc demo --config examples/ch4_dc_motor_tau12.8.toml --set network.sc.delay.value=0.012"
)]
pub struct Args {
    /// Loop config (TOML); default: the built-in examples/demo.toml.
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// Run length in seconds (overrides sim.duration).
    #[arg(long, allow_negative_numbers = true)]
    pub seconds: Option<f64>,
    /// Output directory (created; previous results in it are replaced).
    #[arg(long, short, default_value = "out/demo")]
    pub out: PathBuf,
    /// Override a config key, value parsed as TOML (repeatable), as in `dsmc sim`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Pass --rt to the daemons (SCHED_FIFO, mlockall; falls back with a warning).
    #[arg(long)]
    pub rt: bool,
    /// Skip the PNG plots.
    #[arg(long)]
    pub no_plots: bool,
    /// Never create the vcan interfaces (fail with a hint if they are missing).
    #[arg(long)]
    pub no_create: bool,
    /// Seconds a daemon may take to start listening or to stop.
    #[arg(
        long,
        default_value_t = 10.0,
        value_name = "SECS",
        allow_negative_numbers = true
    )]
    pub patience: f64,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let exe =
        std::env::current_exe().context("cannot find the dsmc binary to start the daemons from")?;
    // In the VM the binary is on 9p, where first-touch page faults make the
    // analysis and plots many times slower: run the demo from a local copy.
    if std::env::var_os("DSMC_DEMO_STAGED").is_none() {
        let staged = demo::children::staged_exe(&exe);
        if staged != exe {
            let status = std::process::Command::new(&staged)
                .args(std::env::args_os().skip(1))
                .env("DSMC_DEMO_STAGED", "1")
                .status()
                .with_context(|| format!("running the staged copy {}", staged.display()));
            if let Some(dir) = staged.parent() {
                let _ = std::fs::remove_dir_all(dir);
            }
            std::process::exit(status?.code().unwrap_or(1));
        }
    }
    let mut opts = DemoOptions::new(args.out, exe);
    opts.config = args.config;
    opts.seconds = args.seconds;
    opts.set = args.set;
    opts.rt = args.rt;
    opts.no_plots = args.no_plots;
    opts.create_interfaces = !args.no_create;
    opts.patience = Duration::try_from_secs_f64(args.patience)
        .map_err(|e| crate::cli::CliError::Config(format!("--patience {}: {e}", args.patience)))?;
    let report = demo::run(&opts).map_err(exit_class)?;
    print!("{}", report.text());
    Ok(())
}

/// A [`DemoError`] anywhere in the chain decides the exit code: the same
/// message (the whole chain) as a [`CliError`](crate::cli::CliError).
fn exit_class(err: anyhow::Error) -> anyhow::Error {
    use crate::cli::CliError;
    let Some(kind) = err.chain().find_map(|c| c.downcast_ref::<DemoError>()) else {
        return err;
    };
    let text = format!("{err:#}");
    match kind {
        DemoError::Config(_) => CliError::Config(text).into(),
        DemoError::NoCan(_) => CliError::NoCan(text).into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_demo_error_under_context_keeps_its_message_and_sets_the_exit_code() {
        let e = anyhow::Error::from(DemoError::NoCan("no vcan0".into())).context("setting up");
        let mapped = exit_class(e);
        assert_eq!(format!("{mapped:#}"), "setting up: no vcan0");
        assert_eq!(
            super::super::exit_code_of(&mapped),
            crate::cli::exit::NO_CAN
        );
        let e = anyhow::Error::from(DemoError::Config("--seconds -1".into()));
        assert_eq!(
            super::super::exit_code_of(&exit_class(e)),
            crate::cli::exit::CONFIG
        );
        let plain = exit_class(anyhow::anyhow!("the plant died"));
        assert_eq!(
            super::super::exit_code_of(&plain),
            crate::cli::exit::FAILURE
        );
    }
}
