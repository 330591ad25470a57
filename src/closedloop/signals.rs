//! Disturbance d(t) and reference r(t) generators built from the config
//! (closed-loop floor: the simulator and the daemons draw the same signals).
//!
//! Exactness: between events the simulator propagates the plant exactly
//! (matrix exponential of the augmented plant). A sine disturbance is exact:
//! the engine adds its periodic particular solution x_p(t) to the propagated
//! state or, when iω is (nearly) an eigenvalue of A, the oscillator states
//! [cos(ωt+φ), sin(ωt+φ)] to the plant (for n ≤ 6). Constant and step
//! disturbances are exact (the step instant is a breakpoint); band-limited noise
//! is piecewise constant by construction (regenerated every `dt`), so it is exact
//! too. A CSV profile (and a resonant sine on a plant with n > 6) is held at the
//! sub-interval midpoint with sub-intervals of at most h/4 (sine: also ≤ 1/32 of
//! its period), a midpoint rule with error O(Δt²).

use std::path::Path;

use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{Disturbance, Reference};

/// Piecewise-linear profile from a two-column CSV (header line, then `t,value`).
#[derive(Debug, Clone)]
pub struct Profile {
    t: Vec<f64>,
    v: Vec<f64>,
}

impl Profile {
    pub fn load(path: &Path) -> anyhow::Result<Profile> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read profile {}: {e}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parse `t,value` rows; the first line may be a header; `#` starts a comment.
    pub fn parse(text: &str, name: &str) -> anyhow::Result<Profile> {
        let (mut t, mut v) = (Vec::new(), Vec::new());
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let mut it = line.split(',').map(str::trim);
            let (a, b) = (it.next().unwrap_or(""), it.next().unwrap_or(""));
            match (a.parse::<f64>(), b.parse::<f64>()) {
                (Ok(a), Ok(b)) if a.is_finite() && b.is_finite() => {
                    if t.last().is_some_and(|l: &f64| a <= *l) {
                        anyhow::bail!("{name}:{}: time {a} is not increasing", i + 1);
                    }
                    t.push(a);
                    v.push(b);
                }
                _ if t.is_empty() && i == 0 => {} // header
                _ => anyhow::bail!("{name}:{}: expected `t,value` numbers, got {line:?}", i + 1),
            }
        }
        if t.is_empty() {
            anyhow::bail!("{name}: no data rows");
        }
        Ok(Profile { t, v })
    }

    /// Linear interpolation, constant beyond the ends.
    pub fn at(&self, x: f64) -> f64 {
        let n = self.t.len();
        if x <= self.t[0] {
            return self.v[0];
        }
        if x >= self.t[n - 1] {
            return self.v[n - 1];
        }
        let i = self.t.partition_point(|&ti| ti <= x);
        let (t0, t1) = (self.t[i - 1], self.t[i]);
        self.v[i - 1] + (self.v[i] - self.v[i - 1]) * (x - t0) / (t1 - t0)
    }
}

/// How many standard deviations [`DisturbanceGen::bound`] allows Gaussian noise
/// (P(|z| > 8) ≈ 1e-15 per draw).
pub const NOISE_SIGMAS: f64 = 8.0;

/// A disturbance generator. Queries must come with non-decreasing `t` for noise.
#[derive(Debug, Clone)]
pub enum DisturbanceGen {
    Zero,
    Constant(f64),
    Step {
        at: f64,
        value: f64,
    },
    Sine {
        a: f64,
        w: f64,
        phase: f64,
        offset: f64,
    },
    Noise {
        std: f64,
        dt: f64,
        coef: f64,
        innov: f64,
        cell: u64,
        w: f64,
        rng: Box<ChaCha8Rng>,
    },
    Profile(Profile),
}

impl DisturbanceGen {
    /// Build from config; `seed` feeds the noise stream; relative CSV paths
    /// resolve against `base` (the config file's directory).
    pub fn new(spec: &Disturbance, h: f64, seed: u64, base: Option<&Path>) -> anyhow::Result<Self> {
        Ok(match spec {
            Disturbance::None => DisturbanceGen::Zero,
            Disturbance::Constant { value, .. } => DisturbanceGen::Constant(*value),
            Disturbance::Step { at, value, .. } => DisturbanceGen::Step {
                at: *at,
                value: *value,
            },
            Disturbance::Sine {
                amplitude,
                freq,
                phase,
                offset,
                ..
            } => DisturbanceGen::Sine {
                a: *amplitude,
                w: 2.0 * std::f64::consts::PI * freq,
                phase: *phase,
                offset: *offset,
            },
            Disturbance::Noise {
                std, bandwidth, dt, ..
            } => {
                let dt = dt.unwrap_or(h / 10.0);
                let coef = (-2.0 * std::f64::consts::PI * bandwidth * dt).exp();
                let innov = std * (1.0 - coef * coef).sqrt();
                let mut rng = Box::new(crate::net::stream_rng(seed, "disturbance.noise"));
                let z: f64 = StandardNormal.sample(&mut *rng);
                DisturbanceGen::Noise {
                    std: *std,
                    dt,
                    coef,
                    innov,
                    cell: 0,
                    w: std * z,
                    rng,
                }
            }
            Disturbance::Csv { path, .. } => {
                DisturbanceGen::Profile(Profile::load(&resolve(path, base))?)
            }
        })
    }

    /// d(t).
    pub fn at(&mut self, t: f64) -> f64 {
        match self {
            DisturbanceGen::Zero => 0.0,
            DisturbanceGen::Constant(v) => *v,
            DisturbanceGen::Step { at, value } => {
                if t >= *at {
                    *value
                } else {
                    0.0
                }
            }
            DisturbanceGen::Sine {
                a,
                w,
                phase,
                offset,
            } => *a * (*w * t + *phase).sin() + *offset,
            DisturbanceGen::Noise {
                dt,
                coef,
                innov,
                cell,
                w,
                rng,
                ..
            } => {
                let target = (t / *dt).floor().max(0.0) as u64;
                while *cell < target {
                    let z: f64 = StandardNormal.sample(&mut **rng);
                    *w = *coef * *w + *innov * z;
                    *cell += 1;
                }
                *w
            }
            DisturbanceGen::Profile(p) => p.at(t),
        }
    }

    /// A bound on |d(t)| for all t: exact for constant, step, sine
    /// (|amplitude| + |offset|) and CSV profiles (largest |value|; linear
    /// interpolation stays inside); for Gaussian noise [`NOISE_SIGMAS`] standard
    /// deviations (the filtered noise has the std of its innovations' process).
    pub fn bound(&self) -> f64 {
        match self {
            DisturbanceGen::Zero => 0.0,
            DisturbanceGen::Constant(v) => v.abs(),
            DisturbanceGen::Step { value, .. } => value.abs(),
            DisturbanceGen::Sine { a, offset, .. } => a.abs() + offset.abs(),
            DisturbanceGen::Noise { std, .. } => NOISE_SIGMAS * std.abs(),
            DisturbanceGen::Profile(p) => p.v.iter().fold(0.0, |m, v| m.max(v.abs())),
        }
    }

    /// Longest sub-interval over which d may be held (∞ = exact when held).
    pub fn max_hold(&self, h: f64) -> f64 {
        match self {
            DisturbanceGen::Zero
            | DisturbanceGen::Constant(_)
            | DisturbanceGen::Step { .. }
            | DisturbanceGen::Noise { .. } => f64::INFINITY,
            DisturbanceGen::Sine { w, .. } => {
                if *w > 0.0 {
                    (2.0 * std::f64::consts::PI / w / 32.0).min(h / 4.0)
                } else {
                    f64::INFINITY
                }
            }
            DisturbanceGen::Profile(_) => h / 4.0,
        }
    }

    /// First discontinuity strictly after `t` (step instant, noise cell edge).
    pub fn next_break(&self, t: f64) -> f64 {
        match self {
            DisturbanceGen::Step { at, .. } if *at > t => *at,
            DisturbanceGen::Noise { dt, .. } => ((t / dt).floor() + 1.0) * dt,
            _ => f64::INFINITY,
        }
    }

    /// A reproducible generator is re-seeded by rebuilding it; this only tells
    /// whether it depends on the seed.
    pub fn is_random(&self) -> bool {
        matches!(self, DisturbanceGen::Noise { .. })
    }
}

/// Reference generator r(t).
#[derive(Debug, Clone)]
pub enum ReferenceGen {
    Zero,
    Step { at: f64, value: f64 },
    Square { a: f64, period: f64, offset: f64 },
    Sine { a: f64, w: f64, offset: f64 },
    Profile(Profile),
}

impl ReferenceGen {
    pub fn new(spec: &Reference, base: Option<&Path>) -> anyhow::Result<Self> {
        Ok(match spec {
            Reference::None => ReferenceGen::Zero,
            Reference::Step { at, value } => ReferenceGen::Step {
                at: *at,
                value: *value,
            },
            Reference::Square {
                amplitude,
                period,
                offset,
            } => ReferenceGen::Square {
                a: *amplitude,
                period: *period,
                offset: *offset,
            },
            Reference::Sine {
                amplitude,
                freq,
                offset,
            } => ReferenceGen::Sine {
                a: *amplitude,
                w: 2.0 * std::f64::consts::PI * freq,
                offset: *offset,
            },
            Reference::Csv { path } => ReferenceGen::Profile(Profile::load(&resolve(path, base))?),
        })
    }

    pub fn at(&self, t: f64) -> f64 {
        match self {
            ReferenceGen::Zero => 0.0,
            ReferenceGen::Step { at, value } => {
                if t >= *at {
                    *value
                } else {
                    0.0
                }
            }
            ReferenceGen::Square { a, period, offset } => {
                let ph = (t / period).rem_euclid(1.0);
                offset + if ph < 0.5 { *a } else { -*a }
            }
            ReferenceGen::Sine { a, w, offset } => a * (w * t).sin() + offset,
            ReferenceGen::Profile(p) => p.at(t),
        }
    }

    pub fn is_zero(&self) -> bool {
        matches!(self, ReferenceGen::Zero)
    }
}

fn resolve(path: &str, base: Option<&Path>) -> std::path::PathBuf {
    let p = Path::new(path);
    match base {
        Some(b) if p.is_relative() => b.join(p),
        _ => p.to_path_buf(),
    }
}
