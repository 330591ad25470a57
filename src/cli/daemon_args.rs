//! Flags shared by `dsmc plant` and `dsmc controller`, and their translation
//! into config overrides.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::cli::CliError;
use crate::config::LoopConfig;
use crate::daemon::common::RtArgs;

#[derive(clap::Args, Debug)]
pub struct DaemonArgs {
    /// Loop configuration (TOML, the same file `dsmc sim` runs). Not needed with --canopen.
    #[arg(long, value_name = "FILE", required_unless_present = "canopen")]
    pub config: Option<PathBuf>,
    /// CAN interface (overrides can.interface).
    #[arg(long, value_name = "IFACE")]
    pub can: Option<String>,
    /// Stop after this many seconds (default: until Ctrl-C / SIGTERM).
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// candump -L log of every frame sent and received (overrides can.log).
    #[arg(long, value_name = "FILE")]
    pub candump_log: Option<String>,
    /// Seconds between summary log lines.
    #[arg(
        long,
        default_value_t = 5.0,
        value_name = "S",
        allow_negative_numbers = true
    )]
    pub summary_every: f64,
    /// Override a config key, e.g. --set controller.failsafe_periods=3 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    #[command(flatten)]
    pub rt: RtArgs,
}

/// What [`DaemonArgs::load`] resolves: the validated config and the timing flags.
pub struct Loaded {
    pub cfg: LoopConfig,
    /// The config file (relative paths in it resolve against its directory).
    pub path: PathBuf,
    pub duration: Option<Duration>,
    pub summary_every: Duration,
}

impl DaemonArgs {
    /// Load the config with `--set`, `--can`, `--candump-log` and the caller's
    /// `extra` overrides applied (in that order), and check the timing flags.
    pub fn load(&self, extra: &[String]) -> anyhow::Result<Loaded> {
        let Some(path) = self.config.clone() else {
            return Err(CliError::Config(
                "--config FILE is required (or --canopen FILE for CANopen mode)".into(),
            )
            .into());
        };
        let mut overrides = self.set.clone();
        if let Some(i) = &self.can {
            overrides.push(format!("can.interface={}", toml_str(i)));
        }
        if let Some(l) = &self.candump_log {
            overrides.push(format!("can.log={}", toml_str(l)));
        }
        overrides.extend_from_slice(extra);
        let cfg = load_config(&path, &overrides)?;
        let duration = duration_arg("--duration", self.duration)?;
        let summary_every = duration_arg("--summary-every", Some(self.summary_every))?
            .unwrap_or(Duration::from_secs(5));
        Ok(Loaded {
            cfg,
            path,
            duration,
            summary_every,
        })
    }
}

impl Loaded {
    /// Directory that relative paths in the config resolve against.
    pub fn base(&self) -> Option<&Path> {
        self.path.parent()
    }
}

/// A string as a TOML string literal (for `--set` style overrides).
pub fn toml_str(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

/// Load and validate a config; errors become exit code 2 with the key path.
pub fn load_config(path: &Path, overrides: &[String]) -> anyhow::Result<LoopConfig> {
    LoopConfig::load(path, overrides).map_err(|e| CliError::Config(e.to_string()).into())
}

/// Largest value of a seconds flag (about 31 years).
pub const MAX_SECONDS: f64 = 1e9;

/// A seconds flag such as `--duration`: finite, > 0 and < [`MAX_SECONDS`]
/// (exit code 2 otherwise, the message names `flag`).
pub fn duration_arg(flag: &str, s: Option<f64>) -> anyhow::Result<Option<Duration>> {
    match s {
        None => Ok(None),
        Some(v) if v.is_finite() && v > 0.0 && v < MAX_SECONDS => {
            Ok(Some(Duration::from_secs_f64(v)))
        }
        Some(v) => Err(CliError::Config(format!(
            "{flag} {v} is out of range: must be > 0 and < {MAX_SECONDS:e} seconds"
        ))
        .into()),
    }
}

/// A config error (exit code 2) with `e`'s message.
pub fn cfg_err(e: impl std::fmt::Display) -> anyhow::Error {
    CliError::Config(e.to_string()).into()
}

/// A time flag of the gateway and the bus emulator: `6.4ms`, `500us`, `0.01s`
/// or plain seconds (`parse_seconds`); the message names `--flag`.
pub fn time_flag(flag: &str, v: &str) -> anyhow::Result<Duration> {
    let s =
        crate::daemon::gateway::parse_seconds(v).map_err(|e| cfg_err(format!("--{flag}: {e}")))?;
    Duration::try_from_secs_f64(s).map_err(|e| cfg_err(format!("--{flag}: {e}")))
}
