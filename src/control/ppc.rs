//! Packetized predictive control, the actuator's side (Quevedo, Nešić 2011;
//! Quevedo, Østergaard, Nešić 2011; beyond the thesis): each control packet
//! computed from sample k carries a horizon of N inputs u(k), û(k+1), …,
//! û(k+N−1) (the controller's prediction with the nominal model and the law,
//! `closedloop::ppc`). The actuator buffers the newest packet; in period k it
//! plays entry k − j of the newest packet j ≤ k, so a packet that is lost or
//! late is bridged by the input predicted for that period. Only when N
//! consecutive packets are missing does it hold the last input, as the
//! thesis's laws do (7.3–7.6).
//!
//! Pure: no clock, no I/O.
//!
//! ```
//! use dsmc_can::control::ppc::{PacketBuffer, Play};
//! let mut b = PacketBuffer::new(3).unwrap();
//! assert!(b.receive(4, &[1.0, 2.0, 3.0]));
//! assert_eq!(b.step(4), Play::Fresh(1.0));
//! assert_eq!(b.step(5), Play::Buffered { u: 2.0, index: 1 }); // packet 5 lost
//! assert_eq!(b.step(6), Play::Buffered { u: 3.0, index: 2 });
//! assert_eq!(b.step(7), Play::Hold(3.0)); // the horizon ran out
//! ```

use crate::control::error::LawError;

/// Largest horizon N: 14 f32 inputs fit a 64-byte CAN FD frame beside the
/// 8-byte header (docs/protocol.md, "Packetized commands").
pub const MAX_HORIZON: usize = 14;

/// What the actuator plays in one period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Play {
    /// The packet of this period arrived: its first entry.
    Fresh(f64),
    /// Entry `index` ≥ 1 of an older packet.
    Buffered { u: f64, index: usize },
    /// Nothing covers this period: the last input played (0 before any).
    Hold(f64),
}

impl Play {
    /// The input played.
    pub fn u(self) -> f64 {
        match self {
            Play::Fresh(u) | Play::Buffered { u, .. } | Play::Hold(u) => u,
        }
    }
}

/// The actuator's buffer of the newest control packet.
#[derive(Debug, Clone)]
pub struct PacketBuffer {
    n: usize,
    inputs: [f64; MAX_HORIZON],
    /// Sample index of the buffered packet.
    k: Option<u64>,
    last: f64,
}

impl PacketBuffer {
    /// A buffer for packets of `horizon` N ∈ 1..=[`MAX_HORIZON`] inputs.
    pub fn new(horizon: usize) -> Result<PacketBuffer, LawError> {
        if horizon == 0 || horizon > MAX_HORIZON {
            return Err(LawError::config(
                "packetized.horizon",
                horizon,
                "1 ..= 14 (inputs per CAN FD frame)",
            ));
        }
        Ok(PacketBuffer {
            n: horizon,
            inputs: [0.0; MAX_HORIZON],
            k: None,
            last: 0.0,
        })
    }

    /// The horizon N.
    pub fn horizon(&self) -> usize {
        self.n
    }

    /// Packet of sample `k` with its N inputs. Returns false (packet dropped)
    /// if it is older than the buffered one, has the wrong length, or holds a
    /// non-finite input.
    pub fn receive(&mut self, k: u64, inputs: &[f64]) -> bool {
        if inputs.len() != self.n
            || inputs.iter().any(|v| !v.is_finite())
            || self.k.is_some_and(|b| k <= b)
        {
            return false;
        }
        self.inputs[..self.n].copy_from_slice(inputs);
        self.k = Some(k);
        true
    }

    /// The input for period `k`: entry k − j of the newest packet j ≤ k.
    pub fn step(&mut self, k: u64) -> Play {
        let play = match self.k {
            Some(j) if j <= k && ((k - j) as usize) < self.n => {
                let i = (k - j) as usize;
                if i == 0 {
                    Play::Fresh(self.inputs[0])
                } else {
                    Play::Buffered {
                        u: self.inputs[i],
                        index: i,
                    }
                }
            }
            _ => Play::Hold(self.last),
        };
        self.last = play.u();
        play
    }

    /// Forget everything (as at k = 0).
    pub fn reset(&mut self) {
        self.k = None;
        self.last = 0.0;
    }
}
