//! Errors of the control laws and their parts (surface, predictor, estimator,
//! actuator compensators): one type, so a law reports its parts' errors as its own.

use thiserror::Error;

/// Errors from building or stepping a law. Messages name key, value and range.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LawError {
    #[error("observation: {field} has length {got}, expected {expected}")]
    Length {
        field: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("observation: {field}[{index}] = {value} is not finite")]
    NotFinite {
        field: &'static str,
        index: usize,
        value: f64,
    },
    #[error("observation: {field} = {value} is out of range: must be {allowed}")]
    Observation {
        field: &'static str,
        value: f64,
        allowed: &'static str,
    },
    /// u(k) overflowed (inputs of absurd magnitude). The surface history has
    /// advanced with the bad sample: call [`Law::reset`](crate::control::law::Law::reset).
    #[error(
        "law output is not finite (s = {s}, u = {u}): inputs of absurd magnitude; reset the law"
    )]
    NonFiniteOutput { s: f64, u: f64 },
    #[error("config: {key} = {value} is out of range: must be {allowed}")]
    Config {
        key: String,
        value: String,
        allowed: String,
    },
    #[error("design: {0}")]
    Design(String),
}

impl LawError {
    pub fn config(key: &str, value: impl std::fmt::Display, allowed: &str) -> Self {
        LawError::Config {
            key: key.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }
}
