//! The inter-sample grid (`sim.intersample` = M > 1): the plant evaluated at
//! t = k·h + j·h/M by propagating a copy of the state from the last event with
//! the input held then (exact, not interpolated). The copy leaves the
//! simulated trajectory untouched.

use crate::closedloop::{FineRow, PlantPhysics, ReferenceGen};
use crate::control::model::MAX_STATES;

/// Points per period (1 = off), next index, last index, whether this run
/// records it, and the points not yet handed out.
#[derive(Debug)]
pub(super) struct FineGrid {
    pub(super) m: u64,
    next: u64,
    pub(super) last: u64,
    pub(super) on: bool,
    buf: Vec<FineRow>,
    h: f64,
}

impl FineGrid {
    pub(super) fn new(intersample: usize, periods: u64, h: f64) -> FineGrid {
        let m = intersample.max(1) as u64;
        FineGrid {
            m,
            next: 0,
            last: (periods - 1) * m,
            on: false,
            buf: Vec::new(),
            h,
        }
    }

    /// Record this run's grid if `wanted` and M > 1.
    pub(super) fn start(&mut self, wanted: bool) {
        self.on = wanted && self.m > 1;
        if self.on {
            self.buf.reserve(4 * self.m as usize + 16);
        }
    }

    /// Hand the recorded points to `f`.
    pub(super) fn drain<G: FnMut(&FineRow)>(&mut self, f: G) {
        self.buf.iter().for_each(f);
        self.buf.clear();
    }

    /// Time of point i: k·h + j·(h/M), so that j = 0 is exactly k·h.
    fn time(&self, i: u64) -> f64 {
        (i / self.m) as f64 * self.h + (i % self.m) as f64 * (self.h / self.m as f64)
    }

    /// Record the grid points in [from, end]: a copy of the state `x`
    /// propagated from `from` with the u_a and d of this sub-interval (the
    /// trajectory itself is not split, so it stays bit-identical to a run
    /// without the grid).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn record(
        &mut self,
        ph: &mut PlantPhysics,
        x: &[f64; MAX_STATES],
        from: f64,
        end: f64,
        d: f64,
        c: &[f64; MAX_STATES],
        reference: &ReferenceGen,
        u_a: f64,
    ) {
        while self.next <= self.last {
            let tf = self.time(self.next);
            if tf > end {
                break;
            }
            let Some(x) = ph.state_at(x, from, u_a, tf, d) else {
                return;
            };
            let n = ph.n();
            let y: f64 = (0..n).map(|i| c[i] * x[i]).sum();
            let r = reference.at(tf);
            self.buf.push(FineRow {
                k: self.next / self.m,
                j: (self.next % self.m) as u32,
                t: tf,
                r,
                x,
                y,
                e: r - y,
                u_a,
                d: ph.disturbance(tf),
            });
            self.next += 1;
        }
    }
}
