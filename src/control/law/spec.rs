//! Law configuration ([`LawSpec`], tagged by `kind`), the design it is built
//! for ([`LawContext`]), and the checks of every parameter's range: the one
//! place these ranges live (config reports them with the key's file and line).
#![allow(clippy::needless_range_loop)] // index loops read like the equations

use nalgebra::{DMatrix, DVector, RowDVector};

use super::smc::{Law, Reaching, SmcLaw, Source};
use crate::control::band;
use crate::control::error::LawError;
use crate::control::estimator::MultirateEstimator;
use crate::control::limits::{MAX_LAMBDA, MAX_STATES, MAX_THIRAN_ORDER};
use crate::control::predictor::Predictor;
use crate::control::surface::{Surface, SurfaceKind};

/// Delay compensation used in the surface (or before it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Compensator {
    /// s = Cs x(k) − α Cs x(k−1) (3.10).
    ThesisThiran,
    /// s = 2σ − T_N σ with the order-N Thiran allpass (`thiran_order`), ours.
    ThiranAllpass,
    /// Model-based predictor over τ_sc + τ_ca, plain surface (ours; needs A, B).
    Predictor,
    /// s = Cs x(k−τ') uncompensated.
    None,
}

fn comp_thesis() -> Compensator {
    Compensator::ThesisThiran
}
fn comp_none() -> Compensator {
    Compensator::None
}
fn one() -> usize {
    1
}

/// Law configuration (TOML/JSON), tagged by `kind`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LawSpec {
    /// Conventional SMC baseline: Gao reaching law on the uncompensated surface.
    Conventional {
        q: f64,
        epsilon: f64,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
        #[serde(default = "comp_none")]
        compensator: Compensator,
        #[serde(default = "one")]
        thiran_order: usize,
    },
    /// Switching DSMC, Gao's reaching law (3.19–3.20).
    Gao {
        q: f64,
        epsilon: f64,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
        #[serde(default = "comp_thesis")]
        compensator: Compensator,
        #[serde(default = "one")]
        thiran_order: usize,
    },
    /// Non-switching DSMC, Bartoszewicz's reaching law (4.1–4.3).
    Bartoszewicz {
        psi: f64,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
        #[serde(default = "comp_thesis")]
        compensator: Compensator,
        #[serde(default = "one")]
        thiran_order: usize,
    },
    /// Random delay + Bernoulli single-packet loss (6.23, 6.31); `alpha_bar` = loss probability.
    RandomDelay {
        psi: f64,
        alpha_bar: f64,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
    },
    /// State split into packets of the given sizes (sum n), each held when lost (7.3–7.18).
    MultiPacket {
        psi: f64,
        packets: Vec<usize>,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
        #[serde(default = "comp_thesis")]
        compensator: Compensator,
        #[serde(default = "one")]
        thiran_order: usize,
    },
    /// Multirate output feedback (5.6, 5.16) with `lambda` output samples per period.
    Multirate {
        psi: f64,
        lambda: usize,
        #[serde(default)]
        u_max: Option<f64>,
        #[serde(default)]
        d_mean: f64,
        #[serde(default = "comp_thesis")]
        compensator: Compensator,
        #[serde(default = "one")]
        thiran_order: usize,
    },
}

/// The design a law is built for: discrete (F, G) at period h, sliding gain
/// Cs, and (for the predictor and multirate) the continuous (A, B, C).
#[derive(Debug, Clone)]
pub struct LawContext {
    pub f: DMatrix<f64>,
    pub g: DVector<f64>,
    pub cs: RowDVector<f64>,
    pub h: f64,
    pub a: Option<DMatrix<f64>>,
    pub b: Option<DVector<f64>>,
    pub c: Option<RowDVector<f64>>,
}

fn check_ctx(ctx: &LawContext) -> Result<usize, LawError> {
    let n = ctx.f.nrows();
    if n == 0 || n > MAX_STATES || ctx.f.ncols() != n || ctx.g.len() != n || ctx.cs.len() != n {
        return Err(LawError::Design(format!(
            "F must be n×n with n in 1..={MAX_STATES}, G n×1, Cs 1×n (got F {}×{}, G {}, Cs {})",
            ctx.f.nrows(),
            ctx.f.ncols(),
            ctx.g.len(),
            ctx.cs.len()
        )));
    }
    if !(ctx.h.is_finite() && ctx.h > 0.0) {
        return Err(LawError::config("h", ctx.h, "finite and > 0 (seconds)"));
    }
    if ctx
        .f
        .iter()
        .chain(ctx.g.iter())
        .chain(ctx.cs.iter())
        .any(|v| !v.is_finite())
    {
        return Err(LawError::Design(
            "F, G or Cs contains a non-finite entry".into(),
        ));
    }
    Ok(n)
}

fn check_psi(psi: f64) -> Result<Reaching, LawError> {
    if psi.is_finite() && psi > 0.0 {
        Ok(Reaching::Bartoszewicz { psi })
    } else {
        Err(LawError::config("psi", psi, "finite and > 0"))
    }
}

fn check_gao(q: f64, eps: f64, h: f64) -> Result<Reaching, LawError> {
    if !(q.is_finite() && q > 0.0) {
        return Err(LawError::config("q", q, "finite and > 0"));
    }
    if !(eps.is_finite() && eps > 0.0) {
        return Err(LawError::config("epsilon", eps, "finite and > 0"));
    }
    match band::gao(q, eps, h, 0.0) {
        Ok(b) => Ok(Reaching::Gao {
            c: b.contraction,
            eh: eps * h,
        }),
        Err(_) => Err(LawError::config(
            "q",
            q,
            &format!("in (0, 1/h) = (0, {}) so that 0 < 1 - q*h < 1", 1.0 / h),
        )),
    }
}

impl LawSpec {
    /// The `kind` string.
    pub fn kind(&self) -> &'static str {
        match self {
            LawSpec::Conventional { .. } => "conventional",
            LawSpec::Gao { .. } => "gao",
            LawSpec::Bartoszewicz { .. } => "bartoszewicz",
            LawSpec::RandomDelay { .. } => "random-delay",
            LawSpec::MultiPacket { .. } => "multi-packet",
            LawSpec::Multirate { .. } => "multirate",
        }
    }

    /// The law's own saturation |u| ≤ u_max, if it has one.
    pub fn u_max(&self) -> Option<f64> {
        match *self {
            LawSpec::Conventional { u_max, .. }
            | LawSpec::Gao { u_max, .. }
            | LawSpec::Bartoszewicz { u_max, .. }
            | LawSpec::RandomDelay { u_max, .. }
            | LawSpec::MultiPacket { u_max, .. }
            | LawSpec::Multirate { u_max, .. } => u_max,
        }
    }

    /// Validate and build the law for `ctx`.
    pub fn build(&self, ctx: &LawContext) -> Result<Box<dyn Law>, LawError> {
        Ok(Box::new(self.build_smc(ctx)?))
    }

    /// The reaching law with its checked parameters, and the common
    /// parameters (u_max, d_mean, compensator, Thiran order).
    fn parts(&self, h: f64) -> Result<(Reaching, Option<f64>, f64, Compensator, usize), LawError> {
        Ok(match *self {
            LawSpec::Conventional {
                q,
                epsilon,
                u_max,
                d_mean,
                compensator,
                thiran_order,
            }
            | LawSpec::Gao {
                q,
                epsilon,
                u_max,
                d_mean,
                compensator,
                thiran_order,
            } => (
                check_gao(q, epsilon, h)?,
                u_max,
                d_mean,
                compensator,
                thiran_order,
            ),
            LawSpec::Bartoszewicz {
                psi,
                u_max,
                d_mean,
                compensator,
                thiran_order,
            }
            | LawSpec::MultiPacket {
                psi,
                u_max,
                d_mean,
                compensator,
                thiran_order,
                ..
            }
            | LawSpec::Multirate {
                psi,
                u_max,
                d_mean,
                compensator,
                thiran_order,
                ..
            } => (check_psi(psi)?, u_max, d_mean, compensator, thiran_order),
            LawSpec::RandomDelay {
                psi, u_max, d_mean, ..
            } => (check_psi(psi)?, u_max, d_mean, Compensator::ThesisThiran, 1),
        })
    }

    /// Check every parameter against its range for period `h` (s) and state
    /// dimension `n`, without a design: the one home of these ranges (the
    /// config validates a file with it before the design exists; `build` runs
    /// it too). The error names the key without the `law.` prefix (`h` for the period).
    pub fn check(&self, h: f64, n: usize) -> Result<(), LawError> {
        let (_, u_max, d_mean, _, order) = self.parts(h)?;
        if let Some(um) = u_max
            && !(um.is_finite() && um > 0.0)
        {
            return Err(LawError::config("u_max", um, "finite and > 0"));
        }
        if !d_mean.is_finite() {
            return Err(LawError::config("d_mean", d_mean, "finite"));
        }
        if !(1..=MAX_THIRAN_ORDER).contains(&order) {
            return Err(LawError::config(
                "thiran_order",
                order,
                &format!("an integer in 1 ..= {MAX_THIRAN_ORDER}"),
            ));
        }
        match self {
            LawSpec::RandomDelay { alpha_bar, .. } if !band::alpha_bar_ok(*alpha_bar) => Err(
                LawError::config("alpha_bar", alpha_bar, band::ALPHA_BAR_RANGE),
            ),
            LawSpec::MultiPacket { packets: sizes, .. }
                if sizes.is_empty() || sizes.contains(&0) || sizes.iter().sum::<usize>() != n =>
            {
                Err(LawError::config(
                    "packets",
                    format!("{sizes:?}"),
                    &format!("a list of positive packet sizes summing to n = {n}"),
                ))
            }
            LawSpec::Multirate { lambda, .. } if !(n..=MAX_LAMBDA).contains(lambda) => {
                Err(LawError::config(
                    "lambda",
                    lambda,
                    &format!("n = {n} ..= {MAX_LAMBDA} (at least the observability index)"),
                ))
            }
            _ => Ok(()),
        }
    }

    /// As [`LawSpec::build`], returning the concrete type.
    pub fn build_smc(&self, ctx: &LawContext) -> Result<SmcLaw, LawError> {
        let n = check_ctx(ctx)?;
        let h = ctx.h;
        self.check(h, n)?;
        let (reaching, u_max, d_mean, comp, order) = self.parts(h)?;
        let mut surface_kind = match comp {
            Compensator::ThesisThiran => SurfaceKind::ThesisThiran,
            Compensator::None | Compensator::Predictor => SurfaceKind::Plain,
            Compensator::ThiranAllpass => SurfaceKind::ThiranAllpass { order },
        };
        if let LawSpec::RandomDelay { alpha_bar, .. } = *self {
            surface_kind = SurfaceKind::RandomLoss { alpha_bar };
        }
        let mut bounds = [0usize; MAX_STATES + 1];
        let mut packets = 1;
        bounds[1] = n;
        if let LawSpec::MultiPacket {
            packets: ref sizes, ..
        } = *self
        {
            packets = sizes.len();
            for (i, s) in sizes.iter().enumerate() {
                bounds[i + 1] = bounds[i] + s;
            }
        }
        let source = if let LawSpec::Multirate { lambda, .. } = *self {
            let (Some(a), Some(b), Some(c)) = (&ctx.a, &ctx.b, &ctx.c) else {
                return Err(LawError::Design(
                    "multirate law needs the continuous A, B, C in the context".into(),
                ));
            };
            Source::Multirate(Box::new(MultirateEstimator::new(
                a, b, c, &ctx.f, &ctx.g, h, lambda,
            )?))
        } else {
            Source::State { bounds, packets }
        };
        let predictor = if comp == Compensator::Predictor {
            let (Some(a), Some(b)) = (&ctx.a, &ctx.b) else {
                return Err(LawError::Design(
                    "compensator = \"predictor\" needs the continuous A, B in the context".into(),
                ));
            };
            if a.shape() != (n, n) || b.len() != n {
                return Err(LawError::Design(
                    "predictor: A must be n×n and B n×1".into(),
                ));
            }
            let af: Vec<f64> = (0..n * n).map(|i| a[(i / n, i % n)]).collect();
            let bf: Vec<f64> = b.iter().copied().collect();
            Some(Predictor::new(&af, &bf, n, h)?)
        } else {
            None
        };
        let csf_v = &ctx.cs * &ctx.f;
        let csg = (&ctx.cs * &ctx.g)[0];
        if csg.is_nan()
            || csg.abs() <= 1e-12 * (ctx.cs.norm() * ctx.g.norm()).max(f64::MIN_POSITIVE)
        {
            return Err(LawError::Design(format!(
                "Cs G = {csg} is (numerically) zero: the equivalent control does not exist"
            )));
        }
        let mut cs = [0.0; MAX_STATES];
        let mut csf = [0.0; MAX_STATES];
        for i in 0..n {
            cs[i] = ctx.cs[i];
            csf[i] = csf_v[i];
        }
        let name = match self {
            LawSpec::Conventional { .. } => "conventional",
            LawSpec::Gao { .. } => "gao",
            LawSpec::Bartoszewicz { .. } => "bartoszewicz",
            LawSpec::RandomDelay { .. } => "random-delay",
            LawSpec::MultiPacket { .. } => "multi-packet",
            LawSpec::Multirate { .. } => "multirate",
        };
        Ok(SmcLaw {
            name,
            n,
            h,
            cs,
            csf,
            csg,
            reaching,
            surface: Surface::new(surface_kind),
            source,
            predictor,
            u_max,
            d_mean,
            x: [0.0; MAX_STATES],
            sample_k: 0,
            u_last: 0.0,
        })
    }
}
