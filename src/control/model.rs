//! Continuous-time LTI plant models (thesis eq. 3.1–3.2):
//!
//! ```text
//! dx/dt = A x + B u(t − τ) + D d(t),    y = C x
//! ```
//!
//! Single input `u`, single matched-or-not disturbance `d`, single output `y`, and
//! `n ≤ MAX_STATES` states. Models come from a preset (`dc-motor`, `wu-chen`) or from
//! explicit matrices in TOML ([`PlantSpec`]). Everything is validated on construction:
//! dimensions, finiteness, size limits — bad input is an error, never a panic.

use nalgebra::{DMatrix, DVector, RowDVector};
use serde::{Deserialize, Serialize};
use std::fmt;

pub use crate::control::limits::MAX_STATES;

/// Why a model could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("plant has {0} states; 1 to {MAX_STATES} are supported")]
    StateCount(usize),
    #[error("matrix `a` must be square n x n; got {rows} x {cols}")]
    NotSquare { rows: usize, cols: usize },
    #[error("`{key}` must have {expected} entries (one per state); got {got}")]
    Length {
        key: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("`a` row {row} has {got} entries; every row needs {expected}")]
    RaggedRow {
        row: usize,
        expected: usize,
        got: usize,
    },
    #[error("`{key}` contains a non-finite value ({value}) at index {index}")]
    NonFinite {
        key: &'static str,
        index: usize,
        value: f64,
    },
    #[error("unknown plant preset `{0}`; allowed: dc-motor, wu-chen")]
    UnknownPreset(String),
    #[error(
        "plant spec: {0}; give either `preset = \"dc-motor\"|\"wu-chen\"` alone, \
         or `a = [[..],..]`, `b = [..]`, `c = [..]` and optionally `d = [..]`"
    )]
    Spec(String),
    #[error("plant TOML: {0}")]
    Toml(String),
    #[error("cannot read plant file {path}: {reason}")]
    Io { path: String, reason: String },
}

/// Continuous-time single-input LTI model `dx/dt = A x + B u + D d`, `y = C x`.
///
/// Invariants (checked by [`StateSpace::new`]): `a` is n×n with 1 ≤ n ≤ [`MAX_STATES`],
/// `b`, `d` have n entries, `c` has n entries, every value is finite. The fields are
/// public for reading; build through `new` so the invariants hold.
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    /// State matrix A (n×n).
    pub a: DMatrix<f64>,
    /// Control input matrix B (n×1).
    pub b: DVector<f64>,
    /// Output matrix C (1×n).
    pub c: RowDVector<f64>,
    /// Disturbance input matrix D (n×1). `d == b` means the disturbance is matched.
    pub d: DVector<f64>,
}

fn check_finite(key: &'static str, v: &[f64]) -> Result<(), ModelError> {
    match v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
        Some((index, &value)) => Err(ModelError::NonFinite { key, index, value }),
        None => Ok(()),
    }
}

impl StateSpace {
    /// Validated constructor. Errors on non-square `a`, wrong vector lengths,
    /// more than [`MAX_STATES`] states, or NaN/inf anywhere.
    pub fn new(
        a: DMatrix<f64>,
        b: DVector<f64>,
        c: RowDVector<f64>,
        d: DVector<f64>,
    ) -> Result<Self, ModelError> {
        let (rows, cols) = a.shape();
        if rows != cols {
            return Err(ModelError::NotSquare { rows, cols });
        }
        let n = rows;
        if n == 0 || n > MAX_STATES {
            return Err(ModelError::StateCount(n));
        }
        for (key, len) in [("b", b.len()), ("c", c.len()), ("d", d.len())] {
            if len != n {
                return Err(ModelError::Length {
                    key,
                    expected: n,
                    got: len,
                });
            }
        }
        // Row-major index in the error is what a user reading their TOML expects.
        let a_rows: Vec<f64> = a.transpose().iter().copied().collect();
        check_finite("a", &a_rows)?;
        check_finite("b", b.as_slice())?;
        check_finite("c", c.iter().copied().collect::<Vec<_>>().as_slice())?;
        check_finite("d", d.as_slice())?;
        Ok(Self { a, b, c, d })
    }

    /// Build from row-major nested vectors (the TOML shape).
    pub fn from_rows(a: &[Vec<f64>], b: &[f64], c: &[f64], d: &[f64]) -> Result<Self, ModelError> {
        let n = a.len();
        if n == 0 || n > MAX_STATES {
            return Err(ModelError::StateCount(n));
        }
        for (row, r) in a.iter().enumerate() {
            if r.len() != n {
                if row == 0 {
                    return Err(ModelError::NotSquare {
                        rows: n,
                        cols: r.len(),
                    });
                }
                return Err(ModelError::RaggedRow {
                    row,
                    expected: n,
                    got: r.len(),
                });
            }
        }
        let am = DMatrix::from_fn(n, n, |i, j| a[i][j]);
        Self::new(
            am,
            DVector::from_column_slice(b),
            RowDVector::from_row_slice(c),
            DVector::from_column_slice(d),
        )
    }

    /// Number of states n.
    pub fn n(&self) -> usize {
        self.a.nrows()
    }

    /// True when the disturbance enters through the input channel (D = B), the
    /// "matched" case the thesis's laws assume when they write G(u(k) + d(k)) (3.22).
    pub fn is_matched(&self) -> bool {
        self.d == self.b
    }
}

/// Motor constants printed in thesis §3.6.1 for the Quanser QNET 2.0 DC motor (3.34):
/// θ(s)/V(s) = K / (J R s² + K² s).
///
/// They do **not** give the printed A = [[−201, 0], [1, 0]], B = [1, 0]ᵀ: with
/// x = [ω, θ] they give A₁₁ = −K²/(J R) = −52.5 s⁻¹ and B₁ = K/(J R) = 1250. The
/// printed F, G (§3.6.1) match neither −201 nor −52.5 but A₁₁ = −210
/// (e^{−210·0.03} = 0.001836); see docs/thesis-notes.md.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DcMotorConstants {
    /// Rotor inertia J_m (kg m²).
    pub j: f64,
    /// Terminal resistance R_m (Ω).
    pub r: f64,
    /// Back-emf / torque constant K_m (V/(rad/s)).
    pub k: f64,
}

/// The thesis's printed motor constants.
pub const DC_MOTOR_CONSTANTS: DcMotorConstants = DcMotorConstants {
    j: 4e-6,
    r: 8.4,
    k: 0.042,
};

impl DcMotorConstants {
    /// The model these constants imply, x = [ω, θ], y = θ:
    /// A = [[−K²/(JR), 0], [1, 0]], B = [K/(JR), 0]ᵀ, D = B.
    pub fn state_space(&self) -> Result<StateSpace, ModelError> {
        let jr = self.j * self.r;
        let a11 = -self.k * self.k / jr;
        let b1 = self.k / jr;
        StateSpace::from_rows(
            &[vec![a11, 0.0], vec![1.0, 0.0]],
            &[b1, 0.0],
            &[0.0, 1.0],
            &[b1, 0.0],
        )
    }
}

/// Plant presets from the thesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Quanser DC servo as printed in §3.6.1 (3.35): A = [[−201, 0], [1, 0]], B = [1, 0]ᵀ,
    /// C = [0, 1] (x = [speed, position], y = position).
    DcMotor,
    /// Wu & Chen (2007) example of §4.4.1 (4.15): A = [[−0.7, 2], [0, −1.5]],
    /// B = [−0.03, −1]ᵀ, C = [1, 0].
    WuChen,
}

impl Preset {
    /// All presets, for help texts.
    pub const ALL: [Preset; 2] = [Preset::DcMotor, Preset::WuChen];

    /// Parse `dc-motor` / `wu-chen`.
    pub fn from_name(name: &str) -> Result<Self, ModelError> {
        match name {
            "dc-motor" => Ok(Preset::DcMotor),
            "wu-chen" => Ok(Preset::WuChen),
            other => Err(ModelError::UnknownPreset(other.to_string())),
        }
    }

    /// Kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Preset::DcMotor => "dc-motor",
            Preset::WuChen => "wu-chen",
        }
    }

    /// The model. The thesis prints D = [1, 1]ᵀ for both plants, but every law it
    /// derives treats d as matched, x(k+1) = F x + G(u + d) (3.22, 4.5); [1, 1]ᵀ is not
    /// in the range of B for either plant, so the presets use D = B (matched).
    pub fn state_space(self) -> StateSpace {
        let (a, b, c): ([[f64; 2]; 2], [f64; 2], [f64; 2]) = match self {
            Preset::DcMotor => ([[-201.0, 0.0], [1.0, 0.0]], [1.0, 0.0], [0.0, 1.0]),
            Preset::WuChen => ([[-0.7, 2.0], [0.0, -1.5]], [-0.03, -1.0], [1.0, 0.0]),
        };
        StateSpace {
            a: DMatrix::from_fn(2, 2, |i, j| a[i][j]),
            b: DVector::from_column_slice(&b),
            c: RowDVector::from_row_slice(&c),
            d: DVector::from_column_slice(&b),
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A plant as written in TOML: either a preset or explicit matrices.
///
/// ```toml
/// preset = "dc-motor"
/// ```
/// or
/// ```toml
/// a = [[-0.7, 2.0], [0.0, -1.5]]
/// b = [-0.03, -1.0]
/// c = [1.0, 0.0]
/// d = [-0.03, -1.0]   # optional; defaults to b (matched disturbance)
/// ```
/// Unknown keys are rejected. A standalone plant file may also wrap these keys
/// in a `[plant]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub b: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub c: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub d: Option<Vec<f64>>,
}

impl PlantSpec {
    /// Spec for a preset.
    pub fn preset(p: Preset) -> Self {
        Self {
            preset: Some(p),
            ..Self::default()
        }
    }

    /// Parse a standalone plant TOML document (top-level keys or a `[plant]` table).
    pub fn parse(text: &str) -> Result<Self, ModelError> {
        let value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ModelError::Toml(e.message().to_string()))?;
        let inner = match (value.len(), value.get("plant")) {
            (1, Some(toml::Value::Table(t))) => t.clone(),
            _ => value,
        };
        let spec: PlantSpec = inner
            .try_into()
            .map_err(|e: toml::de::Error| ModelError::Toml(e.message().to_string()))?;
        spec.validate()?;
        Ok(spec)
    }

    /// Read and parse a plant file (the only I/O in this module; used by `--plant FILE`).
    pub fn from_file(path: &std::path::Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::parse(&text)
    }

    /// Check the combination of keys (not the numbers; [`PlantSpec::build`] does that).
    pub fn validate(&self) -> Result<(), ModelError> {
        let explicit = [
            ("a", self.a.is_some()),
            ("b", self.b.is_some()),
            ("c", self.c.is_some()),
            ("d", self.d.is_some()),
        ];
        if self.preset.is_some() {
            if let Some((k, _)) = explicit.iter().find(|(_, present)| *present) {
                return Err(ModelError::Spec(format!(
                    "`preset` cannot be combined with `{k}`"
                )));
            }
            return Ok(());
        }
        for (k, present) in &explicit[..3] {
            if !present {
                return Err(ModelError::Spec(format!("missing `{k}`")));
            }
        }
        Ok(())
    }

    /// Build the validated model.
    pub fn build(&self) -> Result<StateSpace, ModelError> {
        self.validate()?;
        if let Some(p) = self.preset {
            return Ok(p.state_space());
        }
        // validate() guarantees a, b, c are present.
        let (Some(a), Some(b), Some(c)) = (&self.a, &self.b, &self.c) else {
            return Err(ModelError::Spec("missing `a`, `b` or `c`".into()));
        };
        let d = self.d.as_ref().unwrap_or(b);
        StateSpace::from_rows(a, b, c, d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_match_thesis() {
        let m = Preset::DcMotor.state_space();
        assert_eq!(m.a[(0, 0)], -201.0);
        assert_eq!(m.c[1], 1.0);
        assert!(m.is_matched());
        let w = Preset::WuChen.state_space();
        assert_eq!(w.b[0], -0.03);
        assert_eq!(w.a[(0, 1)], 2.0);
    }

    #[test]
    fn motor_constants_do_not_give_printed_a() {
        let m = DC_MOTOR_CONSTANTS.state_space().unwrap();
        assert!((m.a[(0, 0)] + 52.5).abs() < 1e-9);
        assert!((m.b[0] - 1250.0).abs() < 1e-9);
    }

    #[test]
    fn rejects_bad_shapes_and_values() {
        let e = StateSpace::new(
            DMatrix::zeros(2, 3),
            DVector::zeros(2),
            RowDVector::zeros(2),
            DVector::zeros(2),
        );
        assert_eq!(e, Err(ModelError::NotSquare { rows: 2, cols: 3 }));
        let e = StateSpace::from_rows(
            &[vec![0.0, 1.0], vec![0.0]],
            &[0.0, 1.0],
            &[1.0, 0.0],
            &[0.0, 1.0],
        );
        assert!(matches!(e, Err(ModelError::RaggedRow { row: 1, .. })));
        let e = StateSpace::from_rows(&[vec![f64::NAN]], &[1.0], &[1.0], &[1.0]);
        assert!(matches!(e, Err(ModelError::NonFinite { key: "a", .. })));
        let e = StateSpace::from_rows(&[vec![0.0]], &[1.0, 2.0], &[1.0], &[1.0]);
        assert!(matches!(
            e,
            Err(ModelError::Length {
                key: "b",
                expected: 1,
                got: 2
            })
        ));
        let e = StateSpace::from_rows(&[], &[], &[], &[]);
        assert_eq!(e, Err(ModelError::StateCount(0)));
        let big = vec![vec![0.0; 9]; 9];
        assert_eq!(
            StateSpace::from_rows(&big, &[0.0; 9], &[0.0; 9], &[0.0; 9]),
            Err(ModelError::StateCount(9))
        );
        let e = StateSpace::from_rows(&[vec![0.0]], &[1.0], &[f64::INFINITY], &[1.0]);
        assert!(matches!(
            e,
            Err(ModelError::NonFinite {
                key: "c",
                index: 0,
                ..
            })
        ));
    }

    #[test]
    fn plant_spec_toml() {
        let p = PlantSpec::parse("preset = \"wu-chen\"").unwrap();
        assert_eq!(p.build().unwrap(), Preset::WuChen.state_space());
        let p = PlantSpec::parse("[plant]\npreset = \"dc-motor\"").unwrap();
        assert_eq!(p.preset, Some(Preset::DcMotor));
        let p = PlantSpec::parse("a = [[0.0, 1.0], [-2.0, -3.0]]\nb = [0.0, 1.0]\nc = [1.0, 0.0]")
            .unwrap();
        let m = p.build().unwrap();
        assert_eq!(m.a[(1, 0)], -2.0);
        assert!(m.is_matched());
        // Errors name the key.
        let e = PlantSpec::parse("preset = \"pendulum\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("pendulum") && e.contains("dc-motor"), "{e}");
        let e = PlantSpec::parse("preset = \"dc-motor\"\nx = 1")
            .unwrap_err()
            .to_string();
        assert!(e.contains("unknown field `x`"), "{e}");
        let e = PlantSpec::parse("a = [[1.0]]\nb = [1.0]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing `c`"), "{e}");
        let e = PlantSpec::parse("preset = \"dc-motor\"\na = [[1.0]]")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`a`"), "{e}");
        let e = PlantSpec::parse("a = [[1.0, 2.0]]\nb = [1.0]\nc=[1.0]").unwrap();
        assert!(matches!(e.build(), Err(ModelError::NotSquare { .. })));
        assert!(matches!(PlantSpec::parse("a = "), Err(ModelError::Toml(_))));
    }
}
