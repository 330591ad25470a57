//! The loop design (closed-loop floor): everything derived from a config that
//! stays fixed during a run (plant, ZOH model, sliding gain Cs, the reference's
//! steady state). The simulator, the controller daemon and the CANopen master
//! all build their law from one [`Design`].

use anyhow::Context;
use nalgebra::{DMatrix, DVector, RowDVector};

use crate::config::{Channel, LoopConfig};
use crate::control::discretize::{Discrete, c2d};
use crate::control::law::LawContext;
use crate::control::lqr::{GainMethod, q_diag, sliding_gain};
use crate::control::model::{MAX_STATES, StateSpace};

/// Everything derived from a config that does not change during a run:
/// plant, discretisation, sliding gain, reference steady state.
#[derive(Debug, Clone)]
pub struct Design {
    /// The plant as configured (D as configured).
    pub plant: StateSpace,
    /// The plant the simulator propagates: disturbance column = B (matched) or D.
    pub sim_plant: StateSpace,
    pub disc: Discrete,
    /// Sliding gain Cs.
    pub cs: RowDVector<f64>,
    /// How Cs was obtained (for summaries).
    pub cs_rule: String,
    /// Steady state per unit reference: A x_ref + B u_ref = 0, C x_ref = 1.
    pub x_ref: [f64; MAX_STATES],
    pub u_ref: f64,
    pub h: f64,
}

impl Design {
    /// Plant, ZOH model and Cs from the config's `[plant]`, `[timing]`, `[design]`.
    pub fn new(cfg: &LoopConfig) -> anyhow::Result<Design> {
        let (plant, sim_plant) = plant_models(cfg)?;
        let n = plant.n();
        let h = cfg.timing.h;
        let disc = c2d(&plant, h).context("discretising the plant")?;
        let (cs, cs_rule) = match (&cfg.design.cs, cfg.design.method) {
            (Some(cs), _) => (
                RowDVector::from_row_slice(cs),
                format!("explicit design.cs = {cs:?}"),
            ),
            (None, m) => {
                let m = m.unwrap_or(GainMethod::Dlqr);
                let q = match &cfg.design.q {
                    Some(w) => {
                        let rows = w.to_rows();
                        DMatrix::from_fn(n, n, |i, j| rows[i][j])
                    }
                    None => q_diag(&vec![1.0; n]),
                };
                let cs =
                    sliding_gain(&plant, h, &q, cfg.design.r, m).context("design: sliding gain")?;
                let q_text = match &cfg.design.q {
                    Some(crate::config::Weight::Diag(d)) => format!("diag({d:?})"),
                    Some(crate::config::Weight::Full(r)) => format!("{r:?}"),
                    None => "identity".to_string(),
                };
                let rule = format!(
                    "{} with Q = {q_text}, R = {}",
                    format!("{m:?}").to_lowercase(),
                    cfg.design.r
                );
                (cs, rule)
            }
        };
        let (x_ref, u_ref) = if matches!(cfg.reference, crate::config::Reference::None) {
            ([0.0; MAX_STATES], 0.0)
        } else {
            steady_state(&plant).context(
                "reference: no steady state with C x = r (the plant cannot hold a constant output)",
            )?
        };
        Ok(Design {
            plant,
            sim_plant,
            disc,
            cs,
            cs_rule,
            x_ref,
            u_ref,
            h,
        })
    }

    /// The context a law is built for.
    pub fn law_context(&self) -> LawContext {
        LawContext {
            f: self.disc.f.clone(),
            g: self.disc.g.clone(),
            cs: self.cs.clone(),
            h: self.h,
            a: Some(self.plant.a.clone()),
            b: Some(self.plant.b.clone()),
            c: Some(self.plant.c.clone()),
        }
    }
}

/// The plant as configured and the plant that is propagated: its
/// disturbance column is B (matched, `disturbance.channel = "b"`) or D.
pub fn plant_models(cfg: &LoopConfig) -> anyhow::Result<(StateSpace, StateSpace)> {
    let plant = cfg.plant.spec().build().context("plant")?;
    let dcol = match cfg.disturbance.channel() {
        Channel::B => plant.b.clone(),
        Channel::D => plant.d.clone(),
    };
    let sim_plant = StateSpace::new(plant.a.clone(), plant.b.clone(), plant.c.clone(), dcol)
        .context("plant")?;
    Ok((plant, sim_plant))
}

/// Solve [A B; C 0] [x; u] = [0; 1].
fn steady_state(p: &StateSpace) -> anyhow::Result<([f64; MAX_STATES], f64)> {
    let n = p.n();
    let mut m = DMatrix::zeros(n + 1, n + 1);
    m.view_mut((0, 0), (n, n)).copy_from(&p.a);
    m.view_mut((0, n), (n, 1)).copy_from(&p.b);
    m.view_mut((n, 0), (1, n)).copy_from(&p.c);
    let mut rhs = DVector::zeros(n + 1);
    rhs[n] = 1.0;
    let sol = m
        .lu()
        .solve(&rhs)
        .ok_or_else(|| anyhow::anyhow!("[A B; C 0] is singular"))?;
    let mut x = [0.0; MAX_STATES];
    x[..n].copy_from_slice(&sol.as_slice()[..n]);
    Ok((x, sol[n]))
}
