//! The playout buffer (fixed actuation instant; Lozoya, Martí, Velasco, Fuertes
//! 2011; beyond the thesis): every command carries the index k of the sample
//! it was computed from, and the actuator applies it at exactly k·h + τ_max,
//! never at its arrival instant. The sensor-to-actuator delay is then the
//! constant τ_max whatever the network did below τ_max, so a compensator
//! designed for τ_max (the thesis's Thiran surface (3.15) with τ_sc and the
//! actuator term (3.33) with τ_ca = τ_max − τ_sc) sees the constant delay it
//! was designed for. A command that is lost, or arrives after k·h + τ_max,
//! is not applied: the actuator holds (7.3–7.6 style).
//!
//! Pure: times are passed in (seconds on the plant's clock, sample k taken at
//! k·h); the simulator and the plant daemon drive it.
//!
//! ```
//! use dsmc_can::control::playout::{PlayoutBuffer, Receipt};
//! let mut p = PlayoutBuffer::new(0.03, 0.02).unwrap();
//! assert_eq!(p.receive(0, 1.5, 0.011), Receipt::Buffered { apply_at: 0.02 });
//! assert_eq!(p.step(0), Some(1.5)); // at 0 h + τ_max
//! assert_eq!(p.receive(1, 2.0, 0.0501), Receipt::Late { deadline: 0.05 });
//! assert_eq!(p.step(1), None); // hold
//! ```

use crate::control::error::LawError;

/// What the buffer did with a received command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Receipt {
    /// Kept; applied at `apply_at` = k h + τ_max.
    Buffered { apply_at: f64 },
    /// Arrived after its actuation instant `deadline` = k h + τ_max: dropped.
    Late { deadline: f64 },
    /// For a sample older than one already buffered or applied: dropped.
    Stale,
    /// u is not finite: dropped.
    NotFinite,
}

/// Per-command buffer of the fixed actuation instant k·h + τ_max (τ_max < h:
/// at most one command is waiting at any time).
#[derive(Debug, Clone)]
pub struct PlayoutBuffer {
    h: f64,
    tau_max: f64,
    /// (k, u) waiting for k h + τ_max.
    waiting: Option<(u64, f64)>,
    /// Newest k applied.
    applied: Option<u64>,
}

impl PlayoutBuffer {
    /// For period `h` and actuation offset `tau_max` ∈ (0, h) (seconds).
    pub fn new(h: f64, tau_max: f64) -> Result<PlayoutBuffer, LawError> {
        if !(h.is_finite() && h > 0.0) {
            return Err(LawError::config("timing.h", h, "finite and > 0 (seconds)"));
        }
        if !(tau_max.is_finite() && tau_max > 0.0 && tau_max < h) {
            return Err(LawError::config(
                "playout.tau_max",
                tau_max,
                "> 0 and < timing.h (seconds)",
            ));
        }
        Ok(PlayoutBuffer {
            h,
            tau_max,
            waiting: None,
            applied: None,
        })
    }

    /// The offset τ_max.
    pub fn tau_max(&self) -> f64 {
        self.tau_max
    }

    /// The actuation instant of sample k: k h + τ_max.
    pub fn instant(&self, k: u64) -> f64 {
        k as f64 * self.h + self.tau_max
    }

    /// A command u for sample `k` received at `t_rx`.
    pub fn receive(&mut self, k: u64, u: f64, t_rx: f64) -> Receipt {
        if !u.is_finite() {
            return Receipt::NotFinite;
        }
        let newest = match (self.waiting, self.applied) {
            (Some((w, _)), Some(a)) => Some(w.max(a)),
            (Some((w, _)), None) => Some(w),
            (None, a) => a,
        };
        if newest.is_some_and(|n| k <= n) {
            return Receipt::Stale;
        }
        let deadline = self.instant(k);
        if t_rx > deadline {
            return Receipt::Late { deadline };
        }
        self.waiting = Some((k, u));
        Receipt::Buffered { apply_at: deadline }
    }

    /// The actuation instant of sample `k` has come: the command for k if one
    /// is buffered (taken out), else `None` (hold the previous input).
    pub fn step(&mut self, k: u64) -> Option<f64> {
        match self.waiting {
            Some((w, u)) if w == k => {
                self.waiting = None;
                self.applied = Some(k);
                Some(u)
            }
            Some((w, _)) if w < k => {
                // its instant passed without a step (caller skipped it): drop
                self.waiting = None;
                None
            }
            _ => None,
        }
    }

    /// Forget everything (as at k = 0).
    pub fn reset(&mut self) {
        self.waiting = None;
        self.applied = None;
    }
}
