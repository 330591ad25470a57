//! Spec types of the sections owned by other modules: re-exports where they
//! have landed (`net::LinkSpec`, `control::model::PlantSpec`), provisional
//! definitions for the law and actuator until `control::law` lands.

use serde::{Deserialize, Serialize};

pub use crate::control::model::{PlantSpec, Preset};

/// `[plant]`: the keys of [`PlantSpec`] (a preset, or matrices a, b, c and
/// optional d) plus the initial state x0. (Spelled out rather than flattened
/// because serde cannot combine `flatten` with `deny_unknown_fields`.)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSection {
    /// `dc-motor` (thesis 3.35) or `wu-chen` (thesis 4.15). Exclusive with `a`..`d`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    /// A, n×n rows.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<Vec<Vec<f64>>>,
    /// B, n entries.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<Vec<f64>>,
    /// C, n entries (single output).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c: Option<Vec<f64>>,
    /// D, n entries (default: B, matched).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d: Option<Vec<f64>>,
    /// Initial state, length n.
    pub x0: Vec<f64>,
}

impl PlantSection {
    /// The plant part as the control module's spec.
    pub fn spec(&self) -> PlantSpec {
        PlantSpec { preset: self.preset, a: self.a.clone(), b: self.b.clone(), c: self.c.clone(), d: self.d.clone() }
    }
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

pub use crate::net::{DelaySpec, LinkSpec, LossSpec};
