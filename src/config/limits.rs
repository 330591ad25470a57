//! `[limits]`: the physical range of the loop (actuator and state bounds),
//! shared by the plant and controller daemons.

use serde::{Deserialize, Serialize};

use super::error::ConfigError;

/// Default actuator limit when neither `limits.u_max` nor `law.u_max` is set.
pub const DEFAULT_U_MAX: f64 = 1e4;
/// Default bound of every state component.
pub const DEFAULT_X_MAX: f64 = 1e6;

/// `[limits]`: the physical range of the loop, one home for both daemons.
/// The plant's actuator rejects commands outside ±`u_max` and applies at
/// most ±`u_max`; the emulated state must stay inside ±`x_max` (crossing it
/// ends the plant's run with a fault); the controller sends at most ±`u_max`
/// and rejects sensor values outside ±`x_max` or outside what the model
/// allows in one period with inputs within ±`u_max`. The simulator ignores it.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// |u| the actuator can apply (model input units), > 0. None: `law.u_max`
    /// if the law saturates above [`DEFAULT_U_MAX`], else [`DEFAULT_U_MAX`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u_max: Option<f64>,
    /// |x_i| bound per state component (length n), each > 0. None:
    /// [`DEFAULT_X_MAX`] for every component.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x_max: Option<Vec<f64>>,
}

impl Limits {
    /// The actuator limit: `u_max`, or the derived default given the law's saturation.
    pub fn u_max(&self, law_u_max: Option<f64>) -> f64 {
        self.u_max
            .unwrap_or_else(|| law_u_max.map_or(DEFAULT_U_MAX, |u| u.max(DEFAULT_U_MAX)))
    }
    /// Bound of state component i.
    pub fn x_max(&self, i: usize) -> f64 {
        self.x_max
            .as_ref()
            .and_then(|v| v.get(i).copied())
            .unwrap_or(DEFAULT_X_MAX)
    }

    /// Checks: finite, positive, one bound per state, x0 and the safe input inside.
    pub fn validate(
        &self,
        n: usize,
        law_u_max: Option<f64>,
        x0: &[f64],
        safe_input: f64,
    ) -> Result<(), ConfigError> {
        if let Some(u) = self.u_max
            && !(u.is_finite() && u > 0.0)
        {
            return Err(ConfigError::range("limits.u_max", u, "finite and > 0"));
        }
        if let Some(x) = &self.x_max {
            if x.len() != n {
                return Err(ConfigError::range(
                    "limits.x_max",
                    format!("{x:?} (length {})", x.len()),
                    format!("a list of length n = {n}"),
                ));
            }
            if let Some(v) = x.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
                return Err(ConfigError::range("limits.x_max", v, "finite and > 0 each"));
            }
        }
        for (i, v) in x0.iter().enumerate() {
            if v.abs() > self.x_max(i) {
                return Err(ConfigError::invalid(
                    "limits.x_max",
                    format!(
                        "plant.x0[{i}] = {v} lies outside ±{} (limits.x_max[{i}]): the plant would start \
                            outside its physical range",
                        self.x_max(i)
                    ),
                ));
            }
        }
        let u_max = self.u_max(law_u_max);
        if safe_input.abs() > u_max {
            return Err(ConfigError::invalid(
                "plant_daemon.safe_input",
                format!(
                    "{safe_input} lies outside the actuator limit ±{u_max} (limits.u_max): the actuator \
                        cannot apply it"
                ),
            ));
        }
        Ok(())
    }
}
