//! The tracking wrapper (closed-loop floor): error state → law → feed-forward,
//! the one place where a reference r enters the loop, shared by the simulator
//! and the controller daemon.
//!
//! The laws regulate to zero. To follow r(t) the law is given the error state
//! e(k) = x(k) − x_ref·r(kh) (x_ref, u_ref: the steady state per unit
//! reference of [`Design`]) and the command is u(k) = u_law(k) + u_ref·r(kh).

use crate::control::law::{Law, LawError, LawOutput, Observation};
use crate::control::model::MAX_STATES;

use super::design::Design;

/// A law wrapped for tracking a reference.
#[derive(Debug)]
pub struct TrackingLaw {
    law: Box<dyn Law>,
    x_ref: [f64; MAX_STATES],
    u_ref: f64,
}

impl TrackingLaw {
    /// `law` tracking with the steady state of `design`.
    pub fn new(design: &Design, law: Box<dyn Law>) -> TrackingLaw {
        TrackingLaw {
            law,
            x_ref: design.x_ref,
            u_ref: design.u_ref,
        }
    }

    /// Component i of the error state: x_i − x_ref,i · r.
    pub fn error(&self, i: usize, x_i: f64, r: f64) -> f64 {
        x_i - self.x_ref[i] * r
    }

    /// One law step on `obs` (its `x` the error state, or the stacked output
    /// errors of the multirate law) with reference value `r`: the law's output
    /// with u and u_unsat shifted by the feed-forward u_ref · r.
    pub fn step(&mut self, obs: &Observation<'_>, r: f64) -> Result<LawOutput, LawError> {
        let mut out = self.law.step(obs)?;
        out.u += self.u_ref * r;
        out.u_unsat += self.u_ref * r;
        Ok(out)
    }

    /// Forget the law's history (as at k = 0).
    pub fn reset(&mut self) {
        self.law.reset();
    }

    /// A copy with the same history (see [`Law::fork`]); `None` if the law
    /// cannot be copied.
    pub fn fork(&self) -> Option<TrackingLaw> {
        Some(TrackingLaw {
            law: self.law.fork()?,
            x_ref: self.x_ref,
            u_ref: self.u_ref,
        })
    }

    /// The feed-forward u_ref · r of reference value `r`.
    pub fn feed_forward(&self, r: f64) -> f64 {
        self.u_ref * r
    }

    /// The wrapped law.
    pub fn law(&self) -> &dyn Law {
        &*self.law
    }
}
