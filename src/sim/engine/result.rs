//! The counters and results of a simulation run.

use std::path::Path;

use super::Simulation;
use crate::closedloop::{FineRow, TraceRow};
use crate::config::LoopConfig;

/// Counters of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct RunStats {
    pub periods: u64,
    pub sensor_frames_lost: u64,
    pub sensor_samples_lost: u64,
    pub sensor_late: u64,
    pub sensor_stale: u64,
    pub commands_lost: u64,
    pub commands_late: u64,
    pub commands_stale: u64,
    pub saturated: u64,
    /// Playout: commands that arrived after their actuation instant k h + τ_max.
    #[serde(skip_serializing_if = "is_zero")]
    pub commands_after_playout: u64,
    /// The run stopped early because the state became non-finite or too large.
    pub diverged: bool,
    /// Period at which it diverged.
    pub diverged_at: Option<u64>,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct SimResult {
    pub n: usize,
    pub rows: Vec<TraceRow>,
    /// The inter-sample grid (empty when `sim.intersample` = 1).
    pub fine: Vec<FineRow>,
    /// Points per period of `fine`.
    pub intersample: usize,
    pub stats: RunStats,
    pub cs: Vec<f64>,
    pub cs_rule: String,
    /// CsG, the control gain the laws divide by.
    pub cs_g: f64,
    /// Steady state per unit reference (x_ref of [`Design`](crate::closedloop::Design)), length n.
    pub x_ref: Vec<f64>,
}

/// Build and run `cfg`, collecting the trace and the inter-sample grid.
pub fn simulate(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<SimResult> {
    let mut sim = Simulation::new(cfg, base)?;
    let mut rows = Vec::with_capacity(sim.periods as usize);
    let mut fine = Vec::new();
    if sim.fine.m > 1 {
        fine.reserve((sim.fine.last + 1) as usize);
    }
    let stats = sim.run_with(|r| rows.push(*r), |f| fine.push(*f))?;
    let d = &sim.design;
    Ok(SimResult {
        n: sim.n,
        rows,
        fine,
        intersample: sim.fine.m as usize,
        stats,
        cs: d.cs.iter().copied().collect(),
        cs_rule: d.cs_rule.clone(),
        cs_g: (&d.cs * &d.disc.g)[0],
        x_ref: d.x_ref[..sim.n].to_vec(),
    })
}
