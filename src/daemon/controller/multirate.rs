//! Multirate output feedback (thesis ch.5): output frames in, the stack of
//! the previous period out to the law (estimator 5.6, law 5.16, the
//! simulator's [`TrackingLaw`]).
//!
//! On the wire (docs/protocol.md) output sample j of period k is SENSOR_j
//! with kind = output, count = Λ, seq = k mod 256 and the stamp of the
//! instant it was taken, kh + jζ. Frame j = 0 of period k (y(kh)) is the
//! period's trigger: it steps period k, as the simulator steps on the frame
//! sent at kh, with τsc measured from it; its value is the first output of
//! period k's stack. Frames j ≥ 1 of period k only fill the stack, which
//! period k + 1 uses.
//!
//! Loss policy: a period whose previous stack misses any output (lost,
//! late, implausible) is stepped with `lost = true`: the estimate is not
//! updated from the outputs, the law predicts x̂(k) = F x̂(k−1) + G u(k−1)
//! (its own model step, as for a lost sample in `dsmc sim`); counted in
//! `outputs_missing` and `samples_partial`. A missing trigger with a
//! complete stack steps at the deadline on the stack (τsc held). The first
//! step after start or a fail-safe uses the trigger's y(kh) Λ times unless
//! the previous stack is complete, as the simulator does at k = 0.

use super::*;
use crate::closedloop::multirate::{OutputStacks, bus_lambda, output_offset_ns};

/// The multirate part of the controller's state.
#[derive(Debug, Clone)]
pub(super) struct Multirate {
    pub(super) stacks: OutputStacks,
    /// Whether the law has stepped on outputs since start / the last reset.
    pub(super) started: bool,
    /// |y| of a state within ±`limits.x_max` (`Bounds::output_max`): a
    /// sample beyond it is implausible (`y_range`), never stacked.
    pub(super) y_max: f64,
}

impl Multirate {
    /// For the config's law on a bus (None: not multirate), or why not
    /// ([`bus_lambda`]).
    pub(super) fn for_config(
        cfg: &LoopConfig,
        design: &Design,
    ) -> anyhow::Result<Option<Multirate>> {
        let lambda = bus_lambda(cfg).map_err(crate::daemon::error::DaemonError::Config)?;
        let n = design.plant.n();
        let y_max = Bounds::new(cfg, n).output_max(design.plant.c.as_slice());
        Ok(lambda.map(|lambda| Multirate {
            stacks: OutputStacks::new(lambda, cfg.timing.h),
            started: false,
            y_max,
        }))
    }
}

impl ControllerCore {
    /// Λ of the multirate law (None: state feedback).
    pub fn lambda(&self) -> Option<usize> {
        self.multirate.as_ref().map(|m| m.stacks.lambda())
    }

    /// An output frame (kind = output): classified like a state packet on
    /// the grid of its period's start (stamp − jζ), stored in its period's
    /// stack; j = 0 also steps its period.
    pub(super) fn on_output(
        &mut self,
        p: &SensorFrame,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> Option<Step> {
        let lambda = self.lambda()?;
        let j = usize::from(p.index);
        if usize::from(p.count) != lambda || j >= lambda {
            rejects.unexpected += 1;
            return None;
        }
        // The grid sees the period's start kh = stamp − jζ; the future and
        // age checks the instant itself.
        let off = output_offset_ns(j, self.h_ns, lambda);
        let y_max = self.multirate.as_ref().map_or(f64::INFINITY, |m| m.y_max);
        if let Err(e) = Bounds::check_output(y_max, p.value) {
            self.stats.packets += 1; // classified: as implausible
            self.implausible(e, p.seq, rx_ns, rejects);
            return None;
        }
        // Outputs of period k serve period k + 1: late only once k + 1 is decided.
        let k = self.classify_for(j, p.seq, (p.t_us, off), rx_ns, &[], 1, rejects)?;
        let t_us = can::stamp_us(can::unwrap_stamp_ns(p.t_us, rx_ns) - off);
        if j == 0 || self.mode != CtlMode::Init {
            self.rebase(k, t_us, rx_ns);
        }
        let m = self.multirate.as_mut()?;
        m.stacks.push(k, j, f64::from(p.value));
        let trigger = j == 0 && self.last_decided.is_none_or(|l| k > l);
        if !trigger {
            return None;
        }
        let mut values = [0f32; MAX_STATES];
        values[0] = p.value;
        let s = Sample {
            seq: p.seq,
            count: p.count,
            kind: p.kind,
            t_us: p.t_us,
            values,
            have: 1,
        };
        self.complete(k, s, rx_ns)
    }

    /// The multirate observation of period k into `x[..Λ]`: (lost for the
    /// law, outputs of the previous period present).
    pub(super) fn output_observation(
        &mut self,
        k: u64,
        trigger: Option<&Sample>,
        x: &mut [f64],
    ) -> (bool, u32) {
        let Some(m) = self.multirate.as_mut() else {
            return (true, 0);
        };
        let lambda = m.stacks.lambda();
        let have = k
            .checked_sub(1)
            .and_then(|p| m.stacks.get(p))
            .map_or(0, |s| s.count());
        let mut complete = m.stacks.errors_for(k, &self.reference, x);
        if !complete
            && !m.started
            && let Some(s) = trigger
        {
            // start: y(kh) for the whole stack, as the simulator at k = 0
            let e = f64::from(s.values[0]) - self.reference.at(k as f64 * self.h);
            x[..lambda].fill(e);
            complete = true;
        }
        if complete {
            m.started = true;
        } else {
            self.stats.outputs_missing += (lambda as u32 - have) as u64;
        }
        (!complete, have)
    }

    /// Whether anything of period k's observation arrived (multirate: the
    /// trigger or an output of period k − 1).
    pub(super) fn output_got_any(&self, k: u64, trigger: Option<&Sample>) -> bool {
        trigger.is_some()
            || self.multirate.as_ref().is_some_and(|m| {
                k.checked_sub(1)
                    .and_then(|p| m.stacks.get(p))
                    .is_some_and(|s| s.have != 0)
            })
    }

    /// Forget the stacks (fail-safe) and start again on the next trigger.
    pub(super) fn reset_outputs(&mut self) {
        if let Some(m) = self.multirate.as_mut() {
            m.stacks.clear();
            m.started = false;
        }
    }
}
