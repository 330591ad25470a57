//! Loss models: one decision per frame (packet).

use super::NetError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// A stream of per-frame loss decisions.
pub trait LossModel: Send + std::fmt::Debug {
    /// `true` if the next frame is lost.
    fn next_lost(&mut self) -> bool;
    /// Long-run (stationary) fraction of lost frames, if known.
    fn loss_rate(&self) -> Option<f64>;
}

/// Initial state of a Gilbert–Elliott chain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GeStart {
    /// Drawn from the stationary distribution (π_bad = p / (p + r)).
    #[default]
    Stationary,
    Good,
    Bad,
}

fn one() -> f64 {
    1.0
}
fn default_true() -> bool {
    true
}

/// Loss model configuration, tagged by `kind`.
///
/// ```toml
/// loss = { kind = "bernoulli", p = 0.2 }
/// loss = { kind = "gilbert_elliott", p = 0.05, r = 0.5 }          # bursts of mean 2
/// loss = { kind = "per_packet", p = [0.1, 0.1] }                  # ch.7, 2 frames/sample
/// loss = { kind = "pattern", pattern = "0010110" }                # 1 = lost, cyclic
/// loss = { kind = "lost_indices", lost = [3, 4, 10] }             # 0-based frame indices
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LossSpec {
    /// Nothing is lost.
    #[default]
    None,
    /// Each frame lost independently with probability `p` (thesis ch.6, eqs. 6.19–6.20).
    Bernoulli { p: f64 },
    /// Two-state Markov chain: good→bad with probability `p`, bad→good with `r` (per
    /// frame); a frame is lost with `loss_good` (default 0) in the good state and
    /// `loss_bad` (default 1) in the bad one.
    GilbertElliott {
        p: f64,
        r: f64,
        #[serde(default)]
        loss_good: f64,
        #[serde(default = "one")]
        loss_bad: f64,
        #[serde(default)]
        start: GeStart,
    },
    /// Thesis ch.7 multiple-packet model: the sample is split into `p.len()` frames sent in
    /// order; frame i (cycling i = 0, 1, …, len−1) is lost iff r_i < p\[i\], r_i ~ U[0,1)
    /// independent: one decision per packet.
    PerPacket { p: Vec<f64> },
    /// Deterministic pattern of `0` (delivered) and `1` (lost); `repeat` (default true)
    /// cycles it, otherwise frames after the pattern are delivered.
    Pattern {
        pattern: String,
        #[serde(default = "default_true")]
        repeat: bool,
    },
    /// The frames with these 0-based indices are lost, all others delivered.
    LostIndices { lost: Vec<u64> },
}

fn check_prob(key: &str, v: f64, allowed: &str, ok: bool) -> Result<(), NetError> {
    if v.is_finite() && ok {
        Ok(())
    } else {
        Err(NetError::invalid(key, v, allowed))
    }
}

impl LossSpec {
    /// Check every parameter; `key` is this spec's config path (e.g. `"network.sc.loss"`).
    pub fn validate(&self, key: &str) -> Result<(), NetError> {
        match self {
            LossSpec::None => Ok(()),
            LossSpec::Bernoulli { p } => check_prob(
                &format!("{key}.p"),
                *p,
                "0 ≤ p ≤ 1",
                (0.0..=1.0).contains(p),
            ),
            LossSpec::GilbertElliott {
                p,
                r,
                loss_good,
                loss_bad,
                ..
            } => {
                check_prob(&format!("{key}.p"), *p, "0 < p ≤ 1", *p > 0.0 && *p <= 1.0)?;
                check_prob(&format!("{key}.r"), *r, "0 < r ≤ 1", *r > 0.0 && *r <= 1.0)?;
                check_prob(
                    &format!("{key}.loss_good"),
                    *loss_good,
                    "0 ≤ loss_good ≤ 1",
                    (0.0..=1.0).contains(loss_good),
                )?;
                check_prob(
                    &format!("{key}.loss_bad"),
                    *loss_bad,
                    "0 ≤ loss_bad ≤ 1",
                    (0.0..=1.0).contains(loss_bad),
                )
            }
            LossSpec::PerPacket { p } => {
                if p.is_empty() {
                    return Err(NetError::invalid(
                        &format!("{key}.p"),
                        "[]",
                        "a non-empty list, one probability per frame",
                    ));
                }
                for (i, v) in p.iter().enumerate() {
                    check_prob(
                        &format!("{key}.p[{i}]"),
                        *v,
                        "0 ≤ p ≤ 1",
                        (0.0..=1.0).contains(v),
                    )?;
                }
                Ok(())
            }
            LossSpec::Pattern { pattern, .. } => {
                if pattern.is_empty() {
                    return Err(NetError::invalid(
                        &format!("{key}.pattern"),
                        "\"\"",
                        "a non-empty string of 0 and 1",
                    ));
                }
                if let Some((i, c)) = pattern
                    .chars()
                    .enumerate()
                    .find(|(_, c)| *c != '0' && *c != '1')
                {
                    return Err(NetError::invalid(
                        &format!("{key}.pattern"),
                        format!("{pattern:?} (character {c:?} at position {i})"),
                        "only '0' (delivered) and '1' (lost)",
                    ));
                }
                Ok(())
            }
            LossSpec::LostIndices { .. } => Ok(()),
        }
    }

    /// Frames per sample this model expects (`p.len()` for `per_packet`, else 1).
    pub fn packets(&self) -> usize {
        match self {
            LossSpec::PerPacket { p } => p.len(),
            _ => 1,
        }
    }

    /// Validate (errors keyed `loss.*`) and build the model seeded with `seed`.
    pub fn build(&self, seed: u64) -> Result<Box<dyn LossModel>, NetError> {
        self.build_at(seed, "loss")
    }

    /// As [`build`](Self::build), naming keys under `key` in errors.
    pub fn build_at(&self, seed: u64, key: &str) -> Result<Box<dyn LossModel>, NetError> {
        self.validate(key)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        Ok(match self {
            LossSpec::None => Box::new(NoLoss),
            LossSpec::Bernoulli { p } => Box::new(Bernoulli { rng, p: *p }),
            LossSpec::GilbertElliott {
                p,
                r,
                loss_good,
                loss_bad,
                start,
            } => {
                let pi_bad = p / (p + r);
                let bad = match start {
                    GeStart::Good => false,
                    GeStart::Bad => true,
                    GeStart::Stationary => rng.random::<f64>() < pi_bad,
                };
                Box::new(GilbertElliott {
                    rng,
                    p: *p,
                    r: *r,
                    lg: *loss_good,
                    lb: *loss_bad,
                    bad,
                })
            }
            LossSpec::PerPacket { p } => Box::new(PerPacket {
                rng,
                p: p.clone(),
                i: 0,
            }),
            LossSpec::Pattern { pattern, repeat } => Box::new(Pattern {
                bits: pattern.chars().map(|c| c == '1').collect(),
                repeat: *repeat,
                i: 0,
            }),
            LossSpec::LostIndices { lost } => {
                let mut l = lost.clone();
                l.sort_unstable();
                l.dedup();
                Box::new(LostIndices {
                    lost: l,
                    next: 0,
                    i: 0,
                })
            }
        })
    }
}

#[derive(Debug)]
struct NoLoss;
impl LossModel for NoLoss {
    fn next_lost(&mut self) -> bool {
        false
    }
    fn loss_rate(&self) -> Option<f64> {
        Some(0.0)
    }
}

#[derive(Debug)]
struct Bernoulli {
    rng: ChaCha8Rng,
    p: f64,
}
impl LossModel for Bernoulli {
    fn next_lost(&mut self) -> bool {
        self.rng.random::<f64>() < self.p
    }
    fn loss_rate(&self) -> Option<f64> {
        Some(self.p)
    }
}

#[derive(Debug)]
struct GilbertElliott {
    rng: ChaCha8Rng,
    p: f64,
    r: f64,
    lg: f64,
    lb: f64,
    bad: bool,
}
impl LossModel for GilbertElliott {
    fn next_lost(&mut self) -> bool {
        // Loss in the current state, then the transition for the next frame.
        let lost = self.rng.random::<f64>() < if self.bad { self.lb } else { self.lg };
        let u: f64 = self.rng.random();
        self.bad = if self.bad { u >= self.r } else { u < self.p };
        lost
    }
    fn loss_rate(&self) -> Option<f64> {
        let pi_bad = self.p / (self.p + self.r);
        Some((1.0 - pi_bad) * self.lg + pi_bad * self.lb)
    }
}

#[derive(Debug)]
struct PerPacket {
    rng: ChaCha8Rng,
    p: Vec<f64>,
    i: usize,
}
impl LossModel for PerPacket {
    fn next_lost(&mut self) -> bool {
        let p = self.p[self.i];
        self.i = (self.i + 1) % self.p.len();
        self.rng.random::<f64>() < p
    }
    fn loss_rate(&self) -> Option<f64> {
        Some(self.p.iter().sum::<f64>() / self.p.len() as f64)
    }
}

#[derive(Debug)]
struct Pattern {
    bits: Vec<bool>,
    repeat: bool,
    i: usize,
}
impl LossModel for Pattern {
    fn next_lost(&mut self) -> bool {
        if self.i == self.bits.len() {
            if !self.repeat {
                return false;
            }
            self.i = 0;
        }
        let b = self.bits[self.i];
        self.i += 1;
        b
    }
    fn loss_rate(&self) -> Option<f64> {
        if self.repeat {
            Some(self.bits.iter().filter(|b| **b).count() as f64 / self.bits.len() as f64)
        } else {
            Some(0.0)
        }
    }
}

#[derive(Debug)]
struct LostIndices {
    lost: Vec<u64>,
    next: usize,
    i: u64,
}
impl LossModel for LostIndices {
    fn next_lost(&mut self) -> bool {
        let lost = self.lost.get(self.next) == Some(&self.i);
        if lost {
            self.next += 1;
        }
        self.i += 1;
        lost
    }
    fn loss_rate(&self) -> Option<f64> {
        Some(0.0)
    }
}
