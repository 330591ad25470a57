//! TOML configuration shared by the simulator and the daemons, validated key by key.
//!
//! One [`LoopConfig`] describes a closed loop: plant, sampling, sliding-gain
//! design, control law, actuator compensator, both network directions,
//! disturbance, reference, run control, and (for the daemons) CAN, controller,
//! plant-emulator and gateway settings. Every table rejects unknown keys;
//! every value is range-checked by [`LoopConfig::validate`], whose errors name
//! the full dotted key, the value and the allowed range, with file and line
//! when the config came from a file. See docs/config.md for every key.
//!
//! ```text
//! let cfg = LoopConfig::load("examples/ch4_dc_motor_tau12.8.toml", &["law.psi=100".into()])?;
//! ```

mod actuation;
pub mod bus;
pub mod daemon;
mod error;
pub mod limits;
pub mod sections;
mod source;
pub mod specs;
mod validate;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use actuation::{Packetized, Playout};
pub use error::{ConfigError, ConfigErrorKind};
pub use sections::*;
use source::from_toml_error;
pub use source::{apply_override, line_of_key};
pub use specs::*;
use validate::law_error;
pub use validate::validate_link;

/// The whole loop: one file for `dsmc sim` and for the three daemons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Free text shown in plots and summaries.
    #[serde(default)]
    pub title: String,
    pub plant: PlantSection,
    pub timing: Timing,
    #[serde(default)]
    pub design: Design,
    pub law: LawSpec,
    /// Actuator-side compensator; absent = `none` (apply what is received).
    #[serde(default = "no_actuator_compensation")]
    pub actuator: ActuatorSpec,
    /// Fixed actuation instant k h + τ_max (beyond the thesis); absent = off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub playout: Option<Playout>,
    /// Packetized predictive control (beyond the thesis); absent = off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub packetized: Option<Packetized>,
    #[serde(default)]
    pub network: Network,
    #[serde(default)]
    pub disturbance: Disturbance,
    #[serde(default)]
    pub reference: Reference,
    #[serde(default)]
    pub sim: Sim,
    #[serde(default)]
    pub can: daemon::Can,
    #[serde(default)]
    pub controller: daemon::Controller,
    #[serde(default)]
    pub plant_daemon: daemon::PlantDaemon,
    #[serde(default)]
    pub gateway: daemon::Gateway,
    #[serde(default)]
    pub limits: daemon::Limits,
    /// The network is the CAN bus model (several loops, background traffic); absent:
    /// the drawn delays and losses of `[network]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bus: Option<bus::BusSection>,
}

fn no_actuator_compensation() -> ActuatorSpec {
    ActuatorSpec::None
}

impl LoopConfig {
    /// Read, apply `--set` overrides, parse and validate a config file.
    pub fn load(path: impl AsRef<Path>, overrides: &[String]) -> Result<LoopConfig, ConfigError> {
        let path = path.as_ref();
        let src = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: Some(path.to_path_buf()),
            line: None,
            key: String::new(),
            kind: ConfigErrorKind::Io(format!("cannot read config: {e}")),
        })?;
        Self::parse_with(&src, Some(path), overrides)
    }

    /// [`load`](Self::load) without overrides.
    pub fn from_file(path: impl AsRef<Path>) -> Result<LoopConfig, ConfigError> {
        Self::load(path, &[])
    }

    /// Parse and validate TOML text (no file name in errors).
    pub fn from_toml_str(src: &str) -> Result<LoopConfig, ConfigError> {
        Self::parse_with(src, None, &[])
    }

    /// Parse TOML text, apply `key=value` overrides (value parsed as TOML, bare
    /// words as strings), then validate. Errors carry `file` and a line.
    pub fn parse_with(
        src: &str,
        file: Option<&Path>,
        overrides: &[String],
    ) -> Result<LoopConfig, ConfigError> {
        let file_buf: Option<PathBuf> = file.map(Path::to_path_buf);
        // First pass on the text itself: syntax and unknown keys get spans.
        let parsed: Result<LoopConfig, toml::de::Error> = toml::from_str(src);
        let cfg = match parsed {
            Ok(c) if overrides.is_empty() => c,
            Err(e) if overrides.is_empty() => {
                return Err(from_toml_error(&e, src).with_file(file_buf));
            }
            first => {
                // Overrides may fix what the file lacks: rebuild from the table.
                let mut table: toml::Table = match toml::from_str(src) {
                    Ok(t) => t,
                    Err(e) => return Err(from_toml_error(&e, src).with_file(file_buf)),
                };
                for o in overrides {
                    apply_override(&mut table, o)?;
                }
                let table_for_errors = table.clone();
                match toml::Value::Table(table).try_into::<LoopConfig>() {
                    Ok(c) => c,
                    Err(e) => {
                        // Report against the file when the file alone was already bad.
                        if let Err(fe) = first {
                            return Err(from_toml_error(&fe, src).with_file(file_buf));
                        }
                        // No span after overrides: re-parse the merged table as text to
                        // find the key (its line is not the file's, so drop it). (robust)
                        let mut err = from_toml_error(&e, "");
                        if err.key.is_empty()
                            && let Ok(text) = toml::to_string(&table_for_errors)
                            && let Err(te) = toml::from_str::<LoopConfig>(&text)
                        {
                            err = from_toml_error(&te, &text);
                            err.line = None;
                        }
                        err.file = file_buf;
                        return Err(err);
                    }
                }
            }
        };
        // The key file is checked here, where the config's directory is known.
        let base = file.and_then(Path::parent);
        cfg.validate()
            .and_then(|_| cfg.can.authenticator(base).map(|_| ()))
            .map_err(|mut e| {
                if e.line.is_none() && !e.key.is_empty() {
                    e.line = line_of_key(src, &e.key);
                }
                e.with_file(file_buf)
            })?;
        Ok(cfg)
    }

    /// Build the law for `ctx`. An error names the full dotted key (`law.psi`,
    /// `timing.h`), as a config error does; [`ConfigError::locate`] adds the line.
    pub fn build_law(
        &self,
        ctx: &crate::control::law::LawContext,
    ) -> Result<Box<dyn crate::control::law::Law>, ConfigError> {
        self.law.build(ctx).map_err(law_error)
    }

    /// State dimension n of the plant (from the preset or `plant.a`).
    pub fn state_dim(&self) -> Option<usize> {
        self.plant.spec().build().ok().map(|m| m.n())
    }

    /// Number of simulated periods, ceil(duration / h).
    pub fn periods(&self) -> usize {
        (self.sim.duration / self.timing.h - 1e-9).ceil().max(1.0) as usize
    }
}
