//! Multirate output sampling (thesis ch.5, 5.3) shared by the runners: when
//! the Λ outputs of a period are taken, and the stack of what arrived that
//! the law (estimator 5.6, law 5.16) is given one period later.
//!
//! Output sample j of period k is y(kh + jζ), ζ = h/Λ, j = 0..Λ−1. The law
//! steps period k on the outputs of period k−1, oldest first (5.6), as error
//! values y − r(t) at their own instants ([`crate::closedloop::TrackingLaw`]).
//! The plant emulator samples at [`output_instant`], the controller daemon
//! stacks the frames in [`OutputStacks`]; the simulator (`sim::engine`) takes
//! its sub-samples at the same instants with the same formula.

use super::signals::ReferenceGen;
use crate::control::model::MAX_STATES;

/// Largest Λ on the bus: output sample j of a period travels on SENSOR_j,
/// and a loop has 8 sensor identifiers (docs/protocol.md).
pub const MAX_LAMBDA_BUS: usize = MAX_STATES;

/// Λ of a loop config's multirate law as the daemons run it (None: another
/// law), or why the bus cannot carry it: Λ ≤ [`MAX_LAMBDA_BUS`], classic
/// frames (can.fd = false), the plant's own timer (not SYNC).
pub fn bus_lambda(cfg: &crate::config::LoopConfig) -> Result<Option<usize>, String> {
    let crate::control::law::LawSpec::Multirate { lambda, .. } = cfg.law else {
        return Ok(None);
    };
    if lambda > MAX_LAMBDA_BUS {
        return Err(format!(
            "law.lambda = {lambda}: the daemons take at most {MAX_LAMBDA_BUS} (output sample j travels on \
                SENSOR_j; `dsmc sim` takes up to {})",
            crate::control::limits::MAX_LAMBDA
        ));
    }
    if cfg.can.fd {
        return Err(
            "law.kind = \"multirate\" sends its outputs as classic SENSOR_j frames: set can.fd = \
            false"
                .into(),
        );
    }
    if cfg.plant_daemon.sample_on_sync {
        return Err(
            "law.kind = \"multirate\" samples on the plant's timer: set \
            plant_daemon.sample_on_sync = false"
                .into(),
        );
    }
    Ok(Some(lambda))
}

/// Time of output sample `j` of period `k` (s): k h + j (h/Λ), the
/// simulator's formula, bit for bit.
pub fn output_instant(k: u64, j: usize, h: f64, lambda: usize) -> f64 {
    k as f64 * h + j as f64 * (h / lambda as f64)
}

/// Offset j ζ of output sample `j` from its period's start, ns (rounded down).
pub fn output_offset_ns(j: usize, h_ns: i64, lambda: usize) -> i64 {
    h_ns * j as i64 / lambda.max(1) as i64
}

/// The outputs of one period received so far.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputStack {
    /// Period these outputs belong to.
    pub k: u64,
    pub y: [f64; MAX_LAMBDA_BUS],
    /// Bit j: output j arrived.
    pub have: u8,
}

impl OutputStack {
    /// Outputs present.
    pub fn count(&self) -> u32 {
        self.have.count_ones()
    }
}

/// The output stacks of the last two periods (the one the law uses next and
/// the one filling meanwhile), Λ ≤ [`MAX_LAMBDA_BUS`].
#[derive(Debug, Clone)]
pub struct OutputStacks {
    lambda: usize,
    h: f64,
    slots: [Option<OutputStack>; 2],
}

impl OutputStacks {
    /// For Λ = `lambda` (clamped to 1..=[`MAX_LAMBDA_BUS`]) at period `h`.
    pub fn new(lambda: usize, h: f64) -> Self {
        OutputStacks {
            lambda: lambda.clamp(1, MAX_LAMBDA_BUS),
            h,
            slots: [None; 2],
        }
    }

    pub fn lambda(&self) -> usize {
        self.lambda
    }

    /// Output `j` of period `k`: stored unless `j` ≥ Λ or the slot holds a
    /// newer period (false then). An older period in the slot is replaced.
    pub fn push(&mut self, k: u64, j: usize, y: f64) -> bool {
        if j >= self.lambda {
            return false;
        }
        let slot = &mut self.slots[(k % 2) as usize];
        match slot {
            Some(s) if s.k == k => {}
            Some(s) if s.k > k => return false,
            _ => {
                *slot = Some(OutputStack {
                    k,
                    y: [0.0; MAX_LAMBDA_BUS],
                    have: 0,
                })
            }
        }
        let s = slot.as_mut().expect("set above");
        s.y[j] = y;
        s.have |= 1 << j;
        true
    }

    /// The outputs of period `k` received so far.
    pub fn get(&self, k: u64) -> Option<&OutputStack> {
        self.slots[(k % 2) as usize].as_ref().filter(|s| s.k == k)
    }

    /// Whether all Λ outputs of period `k` arrived.
    pub fn complete(&self, k: u64) -> bool {
        self.get(k)
            .is_some_and(|s| s.count() as usize == self.lambda)
    }

    /// The law's observation for period `k` into `out[..Λ]`: the error values
    /// y_j − r(t_j) of period k − 1, oldest first, when all Λ arrived (true);
    /// otherwise zeros (false: the stack is lost for the law).
    pub fn errors_for(&self, k: u64, reference: &ReferenceGen, out: &mut [f64]) -> bool {
        let n = self.lambda.min(out.len());
        out[..n].fill(0.0);
        let Some(prev) = k.checked_sub(1) else {
            return false;
        };
        if !self.complete(prev) {
            return false;
        }
        let s = self.get(prev).expect("complete");
        for (j, o) in out[..n].iter_mut().enumerate() {
            *o = s.y[j] - reference.at(output_instant(prev, j, self.h, self.lambda));
        }
        true
    }

    /// Forget every stack.
    pub fn clear(&mut self) {
        self.slots = [None; 2];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instants_match_the_simulator_formula() {
        let h = 0.03;
        // sim::engine: tk + j as f64 * zeta with zeta = h / Λ
        let zeta = h / 3.0;
        assert_eq!(output_instant(7, 2, h, 3), 7.0 * h + 2.0 * zeta);
        assert_eq!(output_offset_ns(2, 30_000_000, 3), 20_000_000);
        assert_eq!(output_offset_ns(1, 10_000_001, 2), 5_000_000);
    }

    #[test]
    fn stacks_fill_per_period_and_older_pushes_never_overwrite_newer() {
        let r = ReferenceGen::new(&crate::config::Reference::default(), None).unwrap();
        let mut st = OutputStacks::new(3, 0.03);
        let mut e = [9.0; 3];
        assert!(!st.errors_for(5, &r, &mut e), "nothing yet");
        assert_eq!(e, [0.0; 3]);
        assert!(st.push(4, 2, 0.3));
        assert!(st.push(4, 0, 0.1));
        assert!(!st.complete(4));
        assert!(!st.push(4, 3, 1.0), "j >= lambda");
        assert!(st.push(4, 1, 0.2));
        assert!(st.push(5, 0, 0.4), "the next period fills the other slot");
        assert!(st.errors_for(5, &r, &mut e));
        assert_eq!(e, [0.1, 0.2, 0.3]);
        assert!(st.push(6, 0, 0.5), "period 6 replaces period 4");
        assert!(!st.push(4, 1, 0.2), "period 4 is older than the slot's 6");
        assert!(st.get(4).is_none());
        assert!(!st.errors_for(5, &r, &mut e), "period 4's stack is gone");
        st.clear();
        assert!(st.get(6).is_none());
    }
}
