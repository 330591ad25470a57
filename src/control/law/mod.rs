//! Discrete-time sliding mode control laws of the thesis (chapters 3–7), plus
//! the conventional baseline and two compensators beyond the thesis.
//!
//! A law is a pure struct: [`Law::step`] takes what the controller has at
//! period k ([`Observation`]) and returns u(k) with its internals
//! ([`LawOutput`]). It knows nothing about transport; build one from config
//! with [`LawSpec::build`].
//!
//! All laws share one structure: a state source (the received state, held per
//! packet when lost; or the multirate estimate 5.6), an optional model-based
//! predictor, a sliding surface (see [`crate::control::surface`]) and a
//! reaching law. With s(k+1) = c·Cs x(k+1) + r(k) (surface split) the
//! equivalent control solving the reaching law s(k+1) = ρ(s(k)) is
//!
//! u(k) = (ρ(s(k)) − r(k) − c Cs F x(k)) / (c Cs G) − d̄,
//!
//! where d̄ (`d_mean`) is the known mean of the matched disturbance (the d1 of
//! 4.2 expressed in input units; default 0). The unknown part of d(k) is not
//! compensated: the printed laws' "− d(k)" and "d_s(k)" terms assume the
//! disturbance is measured; a controller cannot do that, and the band
//! functions in [`crate::control::band`] bound its effect instead.
//!
//! | kind            | surface                     | reaching ρ(s)                    | eqs.                |
//! |-----------------|-----------------------------|----------------------------------|---------------------|
//! | `conventional`  | s = Cs x(k−τ') (plain)      | Gao (1−qh)s − εh sgn s           | §3.6 comparison law |
//! | `gao`           | 3.10 (or `compensator`)     | Gao                              | 3.10, 3.19–3.20     |
//! | `bartoszewicz`  | 3.10 (or `compensator`)     | (1 − ψ/(ψ+|s|)) s                | 4.1–4.3             |
//! | `random-delay`  | 6.23 with ς, ᾱ              | Bartoszewicz                     | 6.7, 6.21–6.24/6.31 |
//! | `multi-packet`  | 7.13 on the packet-held x   | Bartoszewicz                     | 7.3–7.18            |
//! | `multirate`     | 5.7 on x̂ = H_y y + H_u u    | Bartoszewicz                     | 5.6, 5.16           |
//!
//! # Corrections to the printed equations
//! - **(3.24)** flips the signs of the reaching terms: substituting (3.22) into
//!   (3.20) gives u = −(CsG)⁻¹[CsF x − αCs x − (1−qh)s + εh sgn s], which is
//!   (3.19); (3.24) prints "+ (1−qh)s − εh sgn s". We implement (3.19).
//! - **(4.2), (5.17), (6.25), (7.15)** omit the factor s(k): the reaching law is
//!   s(k+1) = (1 − q[s(k)]) s(k) + …, as (4.13), (5.30) and Bartoszewicz &
//!   Leśniewski (2014) have it; (4.1)'s J s(k) already carries the factor.
//! - **Disturbance sign in (4.2)**: "− d_s(k) + d1" has the disturbance
//!   entering with a minus sign; physically it enters as + Cs G d(k) (3.22),
//!   and Bartoszewicz's law is s(k+1) = (1−q)s + d(k) − d1. With d unknown the
//!   sign only matters for the mean d̄, which we subtract from u.
//! - **Conventional SMC (§3.6)** prints u = −(CsG)⁻¹[Cs x(k−τ') − …]: the first
//!   term must be Cs F x(k−τ') for the reaching law to hold even at τ' = 0.
//! - **(6.31)** is the correct solution of (6.29) ((1−ᾱ)⁻¹ factors out);
//!   the stability proof's Γ then wrongly keeps a (1−ᾱ)⁻¹ on [1−q]s.
//! - **(7.14)** writes I = Σ αⁱ Cs Z_i (a power, typo for α) and G' = Σ Z_i G,
//!   H = Σ Cs Z_i F, which equal G and Cs F because Σ Z_i = I: the ch. 7 law
//!   is the ch. 4 law applied to the state reassembled from held packets.
//! - **(3.19)/(3.24) with delay**: the law is derived for x(k+1) = F x + G u,
//!   i.e. it treats the received sample as the current state. It is exact only
//!   at zero delay; that is why the closed-loop tests use zero delay.

mod smc;
mod spec;

pub use crate::control::error::LawError;
pub use crate::control::limits::MAX_DELAY_PERIODS;
pub use smc::{Law, LawOutput, Observation, SmcLaw};
pub use spec::{Compensator, LawContext, LawSpec};
