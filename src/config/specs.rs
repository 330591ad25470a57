//! Spec types of the sections owned by other modules, re-exported so that a
//! config user needs only `crate::config`: the law (`control::law::LawSpec`),
//! the actuator compensator (`control::actuator::ActuatorSpec`), the network
//! links (`net::LinkSpec`) and the plant (`control::model::PlantSpec`).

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
        PlantSpec {
            preset: self.preset,
            a: self.a.clone(),
            b: self.b.clone(),
            c: self.c.clone(),
            d: self.d.clone(),
        }
    }
}

pub use crate::control::actuator::ActuatorSpec;
pub use crate::control::law::{Compensator, LawSpec};
pub use crate::net::{DelaySpec, LinkSpec, LossSpec};
