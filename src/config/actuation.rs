//! The config sections of the two actuation schemes beyond the thesis:
//! `[playout]` (fixed actuation instant, `control::playout`) and
//! `[packetized]` (packetized predictive control, `control::ppc`), and their
//! checks. Both are absent by default: the loop then acts as the thesis has it.

use serde::{Deserialize, Serialize};

use super::{ConfigError, LoopConfig};
use crate::control::law::LawSpec;
use crate::control::ppc::MAX_HORIZON;

/// `[playout]`: apply the command of sample k at exactly k h + `tau_max`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Playout {
    /// Actuation offset τ_max after the sampling instant, seconds, in (0, h).
    pub tau_max: f64,
    /// The part of τ_max the law's surface compensates as τ_sc (the actuator
    /// compensator gets τ_ca = τ_max − tau_sc); default τ_max / 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau_sc: Option<f64>,
}

impl Playout {
    /// (τ_sc, τ_ca) the law and the actuator compensate.
    pub fn split(&self) -> (f64, f64) {
        let sc = self.tau_sc.unwrap_or(0.5 * self.tau_max);
        (sc, self.tau_max - sc)
    }
}

/// `[packetized]`: each command carries `horizon` predicted inputs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Packetized {
    /// N inputs per packet: u(k) and the predicted û(k+1) … û(k+N−1).
    pub horizon: usize,
}

impl LoopConfig {
    /// Check `[playout]` and `[packetized]`.
    pub(super) fn validate_actuation(&self) -> Result<(), ConfigError> {
        let h = self.timing.h;
        if let Some(p) = &self.playout {
            if !(p.tau_max.is_finite() && p.tau_max > 0.0 && p.tau_max < h) {
                return Err(ConfigError::range(
                    "playout.tau_max",
                    p.tau_max,
                    format!("> 0 and < timing.h = {h} (seconds)"),
                ));
            }
            if let Some(sc) = p.tau_sc
                && !(sc.is_finite() && (0.0..=p.tau_max).contains(&sc))
            {
                return Err(ConfigError::range(
                    "playout.tau_sc",
                    sc,
                    format!("in [0, playout.tau_max = {}] (seconds)", p.tau_max),
                ));
            }
        }
        if let Some(p) = &self.packetized {
            if !(1..=MAX_HORIZON).contains(&p.horizon) {
                return Err(ConfigError::range(
                    "packetized.horizon",
                    p.horizon,
                    format!("an integer in 1 ..= {MAX_HORIZON} (inputs per CAN FD frame)"),
                ));
            }
            if matches!(self.law, LawSpec::Multirate { .. }) {
                return Err(ConfigError::invalid(
                    "packetized",
                    "needs a state-feedback law (the multirate law's samples are outputs, the \
                     horizon is predicted from the state)",
                ));
            }
        }
        Ok(())
    }
}
