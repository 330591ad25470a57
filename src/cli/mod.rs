//! The `dsmc` command line: one clap subcommand per tool. Each subcommand's
//! arguments and `run` live in their own file; this file only dispatches.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

pub mod bench;
pub mod bus;
pub mod controller;
pub mod daemon_args;
pub mod demo;
pub mod design;
pub mod gateway;
pub mod plant;
pub mod reproduce;
pub mod sim;
pub mod sweep;

/// Discrete-time sliding mode control for networked control over SocketCAN.
#[derive(Parser, Debug)]
#[command(name = "dsmc", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// More log output (-v debug, -vv trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Design a controller: discretise a plant, compute LQR sliding gains, print bands and warnings.
    Design(design::Args),
    /// Run the offline closed-loop simulation of one config.
    Sim(sim::Args),
    /// Run a parameter sweep (delay x loss x law x seed) in parallel.
    Sweep(sweep::Args),
    /// Re-run every thesis experiment and regenerate docs/results.md.
    Reproduce(reproduce::Args),
    /// Plant emulator daemon: sensor + actuator + real-time physics on a CAN interface.
    Plant(plant::Args),
    /// Controller daemon: reads state frames, measures delays, runs the DSMC law, sends commands.
    Controller(controller::Args),
    /// Gateway daemon: forwards frames between two CAN interfaces with modelled delay and loss.
    Gateway(Box<gateway::Args>),
    /// The CAN bus emulated live: nodes on their own vcan interfaces, arbitration, bit rate, errors.
    Bus(Box<bus::Args>),
    /// Closed loop on vcan: plant, gateway and controller together, with summary and plots.
    Demo(demo::Args),
    /// Benchmarks that print figures and write docs/performance.md.
    Bench(bench::Args),
}

/// Exit codes shared by all subcommands (documented in README).
pub mod exit {
    /// Generic failure.
    pub const FAILURE: u8 = 1;
    /// Bad command line or configuration.
    pub const CONFIG: u8 = 2;
    /// CAN interface missing or kernel without SocketCAN.
    pub const NO_CAN: u8 = 3;
    /// Permission denied (e.g. --rt without CAP_SYS_NICE).
    pub const PERMISSION: u8 = 4;
}

/// Errors that map to a specific exit code. Wrap them in `anyhow` as usual.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("{0}")]
    Config(String),
    #[error("{0}")]
    NoCan(String),
    #[error("{0}")]
    Permission(String),
}

/// A config error raised after parsing (e.g. while building the law) gets the
/// file and line of its key, and the config exit code.
pub fn locate_config_error(err: anyhow::Error, path: &std::path::Path) -> anyhow::Error {
    let Some(ce) = err
        .chain()
        .find_map(|c| c.downcast_ref::<crate::config::ConfigError>())
    else {
        return err;
    };
    let src = std::fs::read_to_string(path).unwrap_or_default();
    CliError::Config(ce.clone().locate(&src, Some(path)).to_string()).into()
}

/// The exit code of a daemon error (the daemons only say what went wrong).
fn daemon_exit_code(e: &crate::daemon::error::DaemonError) -> u8 {
    use crate::daemon::error::DaemonError;
    match e {
        DaemonError::Config(_) => exit::CONFIG,
        DaemonError::NoCan(_) => exit::NO_CAN,
        DaemonError::SocketPermission(_) | DaemonError::Rt(_) => exit::PERMISSION,
        DaemonError::Socket(_) => exit::FAILURE,
    }
}

/// The exit code for an error: the first [`CliError`],
/// [`DaemonError`](crate::daemon::error::DaemonError) or no-CAN/permission
/// [`SocketError`](crate::can::SocketError) in its chain, else [`exit::FAILURE`].
pub fn exit_code_of(err: &anyhow::Error) -> u8 {
    for cause in err.chain() {
        if let Some(e) = cause.downcast_ref::<CliError>() {
            return match e {
                CliError::Config(_) => exit::CONFIG,
                CliError::NoCan(_) => exit::NO_CAN,
                CliError::Permission(_) => exit::PERMISSION,
            };
        }
        if let Some(e) = cause.downcast_ref::<crate::daemon::error::DaemonError>() {
            return daemon_exit_code(e);
        }
        if let Some(e) = cause.downcast_ref::<crate::can::SocketError>() {
            if e.is_no_can() {
                return exit::NO_CAN;
            }
            if e.is_permission() {
                return exit::PERMISSION;
            }
        }
    }
    exit::FAILURE
}

/// Set up logging: `RUST_LOG` wins, else `-v` count picks the level.
pub fn init_logging(verbose: u8) {
    use tracing_subscriber::EnvFilter;
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let result = match cli.command {
        Command::Design(a) => design::run(a),
        Command::Sim(a) => sim::run(a),
        Command::Sweep(a) => sweep::run(a),
        Command::Reproduce(a) => reproduce::run(a),
        Command::Plant(a) => plant::run(a),
        Command::Controller(a) => controller::run(a),
        Command::Gateway(a) => gateway::run(*a),
        Command::Bus(a) => bus::run(*a),
        Command::Demo(a) => demo::run(a),
        Command::Bench(a) => bench::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("dsmc: error: {e:#}");
            ExitCode::from(exit_code_of(&e))
        }
    }
}

#[cfg(test)]
mod tests {
    /// clap's own consistency checks (unique argument ids across flattened
    /// structs, valid defaults) for every subcommand.
    #[test]
    fn daemon_errors_get_their_exit_codes() {
        use crate::can::SocketError;
        use crate::daemon::error::DaemonError;
        let code =
            |e: DaemonError| super::exit_code_of(&anyhow::Error::new(e).context("while running"));
        assert_eq!(code(DaemonError::config("bad")), super::exit::CONFIG);
        let missing = SocketError::NoInterface {
            ifname: "vcan9".into(),
        };
        assert_eq!(code(missing.into()), super::exit::NO_CAN);
        let denied = SocketError::Permission {
            ifname: "vcan0".into(),
            error: std::io::Error::from_raw_os_error(libc::EACCES),
        };
        assert_eq!(code(denied.into()), super::exit::PERMISSION);
        let rt = crate::rt::RtError::InvalidPriority {
            value: 0,
            min: 1,
            max: 99,
        };
        assert_eq!(code(DaemonError::Rt(rt)), super::exit::PERMISSION);
        let full = SocketError::TxQueueFull {
            ifname: "vcan0".into(),
            attempts: 2,
        };
        assert_eq!(code(full.into()), super::exit::FAILURE);
    }

    #[test]
    fn command_line_definition_is_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
