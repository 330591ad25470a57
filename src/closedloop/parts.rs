//! The pieces of one simulated loop, built from its config the same way by
//! every simulator (the event-driven engine and the bus co-simulator).

use std::path::Path;

use anyhow::Context;

use super::{Design, DisturbanceGen, PlantPhysics, ReferenceGen, SineHandling, TrackingLaw};
use crate::config::LoopConfig;
use crate::control::actuator::ActuatorCompensator;
use crate::control::model::MAX_STATES;

/// Law (with tracking), actuator compensator, exact plant physics (sine
/// disturbance propagated exactly), reference and output row of one loop.
pub struct LoopParts {
    pub law: TrackingLaw,
    pub act: Box<dyn ActuatorCompensator>,
    pub phys: PlantPhysics,
    pub reference: ReferenceGen,
    /// The plant's output row C, zero-padded to `MAX_STATES`.
    pub c: [f64; MAX_STATES],
}

impl LoopParts {
    /// Build them for `cfg` with `design`; relative file names resolve
    /// against `base` (the config's directory); the disturbance uses `sim.seed`.
    pub fn new(cfg: &LoopConfig, design: &Design, base: Option<&Path>) -> anyhow::Result<Self> {
        let h = cfg.timing.h;
        let law = cfg.build_law(&design.law_context())?;
        let act = cfg.actuator.build(h).context("actuator")?;
        let dist = DisturbanceGen::new(&cfg.disturbance, h, cfg.sim.seed, base)?;
        let reference = ReferenceGen::new(&cfg.reference, base)?;
        let phys = PlantPhysics::new(
            &design.sim_plant,
            h,
            &cfg.disturbance,
            dist,
            SineHandling::Exact,
        )?;
        let mut c = [0.0; MAX_STATES];
        c[..design.plant.n()].copy_from_slice(design.plant.c.as_slice());
        Ok(LoopParts {
            law: TrackingLaw::new(design, law),
            act,
            phys,
            reference,
            c,
        })
    }
}
