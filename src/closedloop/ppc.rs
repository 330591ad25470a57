//! Packetized predictive control, the controller's side (Quevedo, Nešić 2011;
//! beyond the thesis): after the law has computed u(k) from sample k, the
//! controller predicts the next N − 1 inputs by running a copy of the law
//! ([`TrackingLaw::fork`]) on the states its nominal model predicts,
//!
//! x̂(k) = e(k),  x̂(k+i+1) = F x̂(k+i) + G (û(k+i) − u_ref r),  û(k+i) = law(x̂(k+i)),
//!
//! (F, G the ZOH model the law is designed for, error coordinates of the
//! tracking wrapper, r held at r(kh), disturbance 0), and sends all N in one
//! packet. The actuator side is [`crate::control::ppc::PacketBuffer`].

use nalgebra::{DMatrix, DVector};

use super::design::Design;
use super::tracking::TrackingLaw;
use crate::control::law::{LawError, Observation};
use crate::control::model::MAX_STATES;
use crate::control::ppc::MAX_HORIZON;

/// The horizon predictor of one loop.
#[derive(Debug, Clone)]
pub struct PacketizedLaw {
    horizon: usize,
    f: DMatrix<f64>,
    g: DVector<f64>,
}

impl PacketizedLaw {
    /// For `design`'s model, `horizon` N ∈ 1..=[`MAX_HORIZON`] inputs per packet.
    pub fn new(design: &Design, horizon: usize) -> Result<PacketizedLaw, LawError> {
        if horizon == 0 || horizon > MAX_HORIZON {
            return Err(LawError::config(
                "packetized.horizon",
                horizon,
                "1 ..= 14 (inputs per CAN FD frame)",
            ));
        }
        Ok(PacketizedLaw {
            horizon,
            f: design.disc.f.clone(),
            g: design.disc.g.column(0).into_owned(),
        })
    }

    /// The horizon N.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Fill `out[..N]` with u(k) = `u` (what `law` just returned for `obs`,
    /// feed-forward included) and the predicted û(k+1), …, û(k+N−1). `law`
    /// is not changed; `r` is the reference value the step used.
    pub fn horizon_of(
        &self,
        law: &TrackingLaw,
        obs: &Observation<'_>,
        u: f64,
        r: f64,
        out: &mut [f64],
    ) -> Result<(), LawError> {
        let n = self.f.nrows();
        if obs.x.len() != n {
            return Err(LawError::Design(
                "packetized predictive control needs the full state (not the multirate law)".into(),
            ));
        }
        out[0] = u;
        if self.horizon == 1 {
            return Ok(());
        }
        let mut fork = law.fork().ok_or_else(|| {
            LawError::Design("packetized predictive control: this law cannot be copied".into())
        })?;
        let ff = law.feed_forward(r);
        let lost = [false; MAX_STATES];
        let mut x = [0.0; MAX_STATES];
        x[..n].copy_from_slice(obs.x);
        let mut u_law = u - ff;
        for (i, slot) in out.iter_mut().enumerate().take(self.horizon).skip(1) {
            let mut next = [0.0; MAX_STATES];
            for (r_i, v) in next.iter_mut().enumerate().take(n) {
                *v = (0..n).map(|j| self.f[(r_i, j)] * x[j]).sum::<f64>() + self.g[r_i] * u_law;
            }
            x = next;
            let o = Observation {
                k: obs.k + i as u64,
                x: &x[..n],
                u_prev: None,
                tau_sc: obs.tau_sc,
                tau_ca: obs.tau_ca,
                lost: &lost[..obs.lost.len()],
            };
            let step = fork.step(&o, r)?;
            *slot = step.u;
            u_law = step.u - ff;
        }
        Ok(())
    }
}
