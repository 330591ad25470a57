//! Provisional spec types for the sections whose real types live in other
//! modules that have not landed yet (`control::model::PlantSpec`,
//! `control::law::LawSpec`, `control::actuator::ActuatorSpec`,
//! `net::LinkSpec`). When those land, these become re-exports of the real
//! types; the TOML layout documented in docs/config.md is what stays stable.

use serde::{Deserialize, Serialize};

/// `[plant]`: a preset or explicit continuous-time matrices, plus x0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSection {
    /// `dc-motor` (thesis 3.35) or `wu-chen` (thesis 4.15). Exclusive with `a`..`d`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d: Option<Vec<Vec<f64>>>,
    /// Initial state, length n.
    pub x0: Vec<f64>,
}

/// Reaching law family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LawKind {
    /// Uncompensated surface Cs x(k − τsc) with Gao's law (thesis §3.6 comparison).
    Conventional,
    /// Gao switching reaching law (3.20) on the Thiran surface (3.18).
    Gao,
    /// Bartoszewicz non-switching law (4.2) on the Thiran surface.
    Bartoszewicz,
    /// Random delay + Bernoulli loss (ch.6, 6.23/6.31).
    RandomDelay,
    /// Multiple packet loss (ch.7, 7.13/7.14).
    MultiPacket,
    /// Multirate output feedback (ch.5, 5.16).
    Multirate,
}

/// Sensor-side delay compensator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Compensator {
    /// The thesis's first-order term 1 − αz⁻¹ (3.15).
    ThesisThiran,
    /// A true first-order Thiran allpass.
    ThiranAllpass,
    /// Model-based state predictor over τsc.
    Predictor,
    None,
}

/// `[law]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LawSpec {
    pub kind: LawKind,
    /// Gao: q (1/s), 0 < 1 − qh < 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<f64>,
    /// Gao: ε > 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eps: Option<f64>,
    /// Bartoszewicz: ψ > d2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub psi: Option<f64>,
    /// Disturbance mean d1 (s units).
    #[serde(default)]
    pub d1: f64,
    /// Disturbance deviation d2 ≥ 0 (s units).
    #[serde(default)]
    pub d2: f64,
    /// ch.6: design loss probability ᾱ in [0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha_bar: Option<f64>,
    #[serde(default = "default_compensator")]
    pub compensator: Compensator,
    /// Saturation |u| ≤ u_max (> 0); absent = unsaturated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub u_max: Option<f64>,
}

fn default_compensator() -> Compensator {
    Compensator::ThesisThiran
}

/// Actuator-side compensator kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActuatorKind {
    /// Apply u as received.
    None,
    /// u_a = u(k) − α′ u(k−1) (3.33).
    Thiran,
    /// u_a = (1 − β̄) u_c(k) + β̄ u_c(k−1) (6.32).
    RandomLoss,
    /// Per-part hold for split commands (7.20).
    MultiPacket,
}

/// `[actuator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorSpec {
    pub kind: ActuatorKind,
    /// ch.6 β̄ in [0, 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta_bar: Option<f64>,
}

impl Default for ActuatorSpec {
    fn default() -> Self {
        ActuatorSpec { kind: ActuatorKind::Thiran, beta_bar: None }
    }
}

/// One-way delay model (seconds).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DelaySpec {
    Constant { value: f64 },
    Uniform { min: f64, max: f64 },
    Normal { mean: f64, std: f64, min: f64, max: f64 },
    Exponential { mean: f64, #[serde(default)] min: f64, max: f64 },
    /// Thesis ch.6 Poisson-based fractional delay on [min, max].
    ThesisPoisson { min: f64, max: f64, #[serde(default = "one")] lambda: f64 },
    /// Replay a CSV column of delays (seconds), cycling.
    Trace { path: String, #[serde(default)] column: Option<String> },
}

fn one() -> f64 {
    1.0
}

impl Default for DelaySpec {
    fn default() -> Self {
        DelaySpec::Constant { value: 0.0 }
    }
}

/// Loss model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LossSpec {
    #[default]
    None,
    Bernoulli { p: f64 },
    GilbertElliott { p_gb: f64, p_bg: f64, #[serde(default)] loss_good: f64, #[serde(default = "one")] loss_bad: f64 },
    /// Deterministic pattern, `1` = lost, repeated.
    Pattern { pattern: Vec<u8> },
}


/// `[network.sc]` / `[network.ca]`: one direction of the network.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkSpec {
    #[serde(default)]
    pub delay: DelaySpec,
    #[serde(default)]
    pub loss: LossSpec,
}
