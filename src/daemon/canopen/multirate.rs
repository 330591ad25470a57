//! The shell's part of the multirate CANopen master
//! ([`crate::canopen::multirate`]): what it logs. The SYNC thread runs at
//! [`MasterCore::sync_period`] (h/Λ); everything else is the core's.

use std::time::Instant;

use crate::canopen::master::MasterCore;
use crate::canopen::multirate::OutputStats;
use crate::daemon::common::RateLimit;

/// A position the core rejected since the last call: one warning a second at most.
pub(super) fn log_rejected(core: &mut MasterCore, node: u8, rate: &mut RateLimit) {
    let Some(r) = core.outputs().and_then(|o| o.take_rejected()) else {
        return;
    };
    if let Some(n) = rate.ready(Instant::now()) {
        tracing::warn!(
            "drive {node}: position actual {} counts ({:.6e} rad) at k = {}, SYNC {} of the period is \
             beyond +-{} rad (loop.x_max): rejected, the period steps on an incomplete stack; {n} \
             similar warnings suppressed",
            r.counts,
            r.y,
            r.k,
            r.j,
            r.bound
        );
    }
}

/// The multirate part of the start-up line ("" for state feedback).
pub(super) fn describe(core: &MasterCore) -> String {
    match core.sync_period_lambda() {
        Some((zeta, lambda)) => format!(
            ", multirate output feedback: SYNC every {:.3} ms (h / {lambda}), the law on the drive's \
             positions",
            zeta * 1e3
        ),
        None => String::new(),
    }
}

/// The SYNC thread woke more than ζ late and skipped `missed` SYNCs: the
/// core takes each SYNC's place from its tick index, so the periods stay on
/// the k h grid; the SYNCs' outputs are missing (their periods step lost, a
/// skipped period start is an incomplete period). One warning a second at most.
pub(super) fn log_overrun(missed: u64, rate: &mut RateLimit) {
    if let Some(n) = rate.ready(Instant::now()) {
        tracing::warn!(
            "master: the SYNC timer overran {missed} SYNC period(s): their outputs are missing (the \
             periods stay on the k h grid); {n} similar warnings suppressed"
        );
    }
}

/// The multirate counters for the stop summary (`sync_missed`: SYNCs the
/// timer skipped, see [`log_overrun`]).
pub(super) fn log_summary(o: &OutputStats, sync_missed: u64) {
    tracing::info!(
        "master: multirate: {} SYNCs, {} positions stored, {} rejected (beyond loop.x_max), {} \
         duplicate; {} periods stepped with lost = true ({} outputs missing); {sync_missed} SYNCs \
         skipped by timer overruns ({} period starts)",
        o.syncs,
        o.outputs,
        o.outputs_rejected,
        o.outputs_duplicate,
        o.periods_lost,
        o.outputs_missing,
        o.periods_skipped
    );
}
