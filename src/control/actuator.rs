//! Actuator-side compensators: what the actuator applies, given the input it
//! received from the controller and the controller→actuator delay τ_ca.
//!
//! | type                 | u_a(k)                                                       | eq.  |
//! |----------------------|--------------------------------------------------------------|------|
//! | [`NoCompensation`]   | u(k)                                                         |      |
//! | [`Thiran333`]        | u(k) − α' u(k−1), α' = τ'_ca/(1+τ'_ca)                       | 3.33 |
//! | [`RandomLoss632`]    | (1−β̄) u_c(k) + β̄ u_c(k−1), u_c(k) = u(k) − γ' u(k−1)         | 6.32 |
//! | [`MultiPacket720`]   | Σ_j D_j u_j(k) − β' D_j u_j(k−1), each packet held when lost | 7.20 |
//!
//! The caller passes the input as received; when a packet is lost it passes
//! `None` and the compensator holds the last received value (7.3–7.6, 6.18).
//!
//! # Corrections to the printed equations
//! - (3.33) has DC gain 1 − α' = 1/(1+τ'_ca): in steady state the plant gets
//!   only u/(1+τ'_ca). Like (3.10), u(k) − α'u(k−1) is a scaled first-order
//!   extrapolation, not a delay inverse; we implement it as printed and the
//!   `scaled` option divides by (1 − α') to restore unity DC gain (ours).
//! - (7.20) for the thesis's single-input plants has one control packet
//!   (s = 1), so it reduces to (3.33) with β' in place of α' applied to the
//!   held input; (6.32) likewise with the hold weighted by β̄ instead of the
//!   actual loss indicator.
//! - In (6.32) u_c(k−1) is computed with the *current* γ' (as printed).

use crate::control::error::LawError;

/// What the actuator applies and the compensation parameter it used.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct ActuatorOutput {
    /// applied input u_a(k)
    pub u_a: f64,
    /// α', γ' or β' used this period (0 for none)
    pub alpha: f64,
    /// true when the input was held because the packet was lost
    pub held: bool,
}

/// Actuator-side compensation. `u = None`: packet lost, hold the last value.
/// Non-finite or negative `tau_ca` is treated as 0 (the actuator cannot stop
/// for a bad timestamp); callers validate measurements upstream.
pub trait ActuatorCompensator: Send + std::fmt::Debug {
    fn name(&self) -> &'static str;
    fn apply(&mut self, u: Option<f64>, tau_ca: f64) -> ActuatorOutput;
    fn reset(&mut self);
}

fn frac(tau: f64, h: f64) -> f64 {
    if tau.is_finite() && tau > 0.0 {
        tau / h
    } else {
        0.0
    }
}

/// Holds the last received input (shared by all compensators).
#[derive(Debug, Clone, Copy, Default)]
struct Hold {
    last: f64,
}

impl Hold {
    fn take(&mut self, u: Option<f64>) -> (f64, bool) {
        match u {
            Some(v) if v.is_finite() => {
                self.last = v;
                (v, false)
            }
            _ => (self.last, true),
        }
    }
}

/// u_a = u (with hold on loss).
#[derive(Debug, Clone, Default)]
pub struct NoCompensation {
    hold: Hold,
}

impl NoCompensation {
    pub fn new() -> Self {
        Self::default()
    }
}

impl ActuatorCompensator for NoCompensation {
    fn name(&self) -> &'static str {
        "none"
    }
    fn apply(&mut self, u: Option<f64>, _tau_ca: f64) -> ActuatorOutput {
        let (u, held) = self.hold.take(u);
        ActuatorOutput {
            u_a: u,
            alpha: 0.0,
            held,
        }
    }
    fn reset(&mut self) {
        self.hold = Hold::default();
    }
}

/// Eq. (3.33): u_a(k) = u(k) − α' u(k−1), α' = τ'_ca/(1+τ'_ca).
#[derive(Debug, Clone)]
pub struct Thiran333 {
    h: f64,
    scaled: bool,
    name: &'static str,
    hold: Hold,
    u1: f64,
}

impl Thiran333 {
    /// `scaled`: divide by (1 − α') for unity DC gain (not in the thesis).
    pub fn new(h: f64, scaled: bool) -> Self {
        Thiran333 {
            h,
            scaled,
            name: "thesis-3.33",
            hold: Hold::default(),
            u1: 0.0,
        }
    }
}

impl ActuatorCompensator for Thiran333 {
    fn name(&self) -> &'static str {
        self.name
    }
    fn apply(&mut self, u: Option<f64>, tau_ca: f64) -> ActuatorOutput {
        let (u, held) = self.hold.take(u);
        let a = crate::control::surface::alpha(frac(tau_ca, self.h));
        let mut ua = u - a * self.u1;
        if self.scaled {
            ua /= 1.0 - a;
        }
        self.u1 = u;
        ActuatorOutput {
            u_a: ua,
            alpha: a,
            held,
        }
    }
    fn reset(&mut self) {
        self.hold = Hold::default();
        self.u1 = 0.0;
    }
}

/// Eq. (7.20) for one control packet: (3.33) with β' on the held input.
#[derive(Debug, Clone)]
pub struct MultiPacket720(Thiran333);

impl MultiPacket720 {
    pub fn new(h: f64, scaled: bool) -> Self {
        let mut t = Thiran333::new(h, scaled);
        t.name = "thesis-7.20";
        MultiPacket720(t)
    }
}

impl ActuatorCompensator for MultiPacket720 {
    fn name(&self) -> &'static str {
        self.0.name
    }
    fn apply(&mut self, u: Option<f64>, tau_ca: f64) -> ActuatorOutput {
        self.0.apply(u, tau_ca)
    }
    fn reset(&mut self) {
        self.0.reset()
    }
}

/// Eq. (6.32): u_a = (1−β̄)u_c(k) + β̄ u_c(k−1), u_c(k) = u(k) − γ'u(k−1).
#[derive(Debug, Clone)]
pub struct RandomLoss632 {
    h: f64,
    beta_bar: f64,
    hold: Hold,
    u1: f64,
    u2: f64,
}

impl RandomLoss632 {
    /// `beta_bar` ∈ [0, 1): probability of losing a control packet.
    pub fn new(h: f64, beta_bar: f64) -> Self {
        RandomLoss632 {
            h,
            beta_bar,
            hold: Hold::default(),
            u1: 0.0,
            u2: 0.0,
        }
    }
}

impl ActuatorCompensator for RandomLoss632 {
    fn name(&self) -> &'static str {
        "thesis-6.32"
    }
    fn apply(&mut self, u: Option<f64>, tau_ca: f64) -> ActuatorOutput {
        let (u, held) = self.hold.take(u);
        let g = crate::control::surface::alpha(frac(tau_ca, self.h));
        let uc = u - g * self.u1;
        let uc1 = self.u1 - g * self.u2;
        let ua = (1.0 - self.beta_bar) * uc + self.beta_bar * uc1;
        self.u2 = self.u1;
        self.u1 = u;
        ActuatorOutput {
            u_a: ua,
            alpha: g,
            held,
        }
    }
    fn reset(&mut self) {
        self.hold = Hold::default();
        self.u1 = 0.0;
        self.u2 = 0.0;
    }
}

/// Config for an actuator-side compensator.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ActuatorSpec {
    /// Apply what is received.
    None,
    /// (3.33). `scaled = true` restores unity DC gain (ours; default false).
    #[serde(rename = "thesis-3.33")]
    Thesis333 {
        #[serde(default)]
        scaled: bool,
    },
    /// (6.32) with control-packet loss probability `beta_bar` ∈ [0, 1).
    #[serde(rename = "thesis-6.32")]
    Thesis632 { beta_bar: f64 },
    /// (7.20).
    #[serde(rename = "thesis-7.20")]
    Thesis720 {
        #[serde(default)]
        scaled: bool,
    },
}

impl ActuatorSpec {
    /// Build for control period `h` (s).
    pub fn build(&self, h: f64) -> Result<Box<dyn ActuatorCompensator>, LawError> {
        if !(h.is_finite() && h > 0.0) {
            return Err(LawError::config("h", h, "finite and > 0 (seconds)"));
        }
        self.check()?;
        Ok(match *self {
            ActuatorSpec::None => Box::new(NoCompensation::new()),
            ActuatorSpec::Thesis333 { scaled } => Box::new(Thiran333::new(h, scaled)),
            ActuatorSpec::Thesis720 { scaled } => Box::new(MultiPacket720::new(h, scaled)),
            ActuatorSpec::Thesis632 { beta_bar } => Box::new(RandomLoss632::new(h, beta_bar)),
        })
    }

    /// Check the parameters' ranges (the one home of them; the config uses it too).
    pub fn check(&self) -> Result<(), LawError> {
        match *self {
            ActuatorSpec::Thesis632 { beta_bar }
                if !(beta_bar.is_finite() && (0.0..1.0).contains(&beta_bar)) =>
            {
                Err(LawError::config("actuator.beta_bar", beta_bar, "in [0, 1)"))
            }
            _ => Ok(()),
        }
    }
}
