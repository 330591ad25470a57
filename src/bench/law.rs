//! Section 1: cost of one [`Law::step`] (and one actuator compensator `apply`) for
//! every law kind and compensator, on the 2-state DC motor (thesis 3.35) and an
//! 8-state plant (four masses on springs), Cs from `dlqr` (Q = I, R = 1).
//!
//! Each figure is the distribution over batches of the mean ns per step of a batch
//! (so p99 is a batch statistic, not a single step's). Anchor: the cheapest state
//! feedback, u = −K x (a dot product of n terms), timed the same way.

use std::hint::black_box;
use std::time::Instant;

use super::{Machine, Options, Row, Section, Summary};
use crate::control::actuator::ActuatorSpec;
use crate::control::discretize::c2d;
use crate::control::law::{Compensator, Law, LawContext, LawSpec, Observation};
use crate::control::lqr::{GainMethod, q_diag, sliding_gain};
use crate::control::model::{Preset, StateSpace};

/// One test plant for the law benchmarks.
pub struct BenchPlant {
    pub name: &'static str,
    pub sys: StateSpace,
    pub h: f64,
    pub ctx: LawContext,
}

/// The 8-state plant: four unit masses in a chain, the first tied to a wall; unit
/// springs, dampers 0.1; force on mass 1, output position of mass 4.
/// x = [p1, v1, p2, v2, p3, v3, p4, v4].
pub fn mass_chain8() -> StateSpace {
    let (k, c) = (1.0, 0.1);
    let mut a = vec![vec![0.0; 8]; 8];
    for i in 0..4 {
        let (p, v) = (2 * i, 2 * i + 1);
        a[p][v] = 1.0;
        // left neighbour (wall for i = 0)
        a[v][p] -= k;
        a[v][v] -= c;
        if i > 0 {
            a[v][p - 2] += k;
            a[v][v - 2] += c;
        }
        if i < 3 {
            a[v][p] -= k;
            a[v][v] -= c;
            a[v][p + 2] += k;
            a[v][v + 2] += c;
        }
    }
    let mut b = vec![0.0; 8];
    b[1] = 1.0;
    let mut cr = vec![0.0; 8];
    cr[6] = 1.0;
    StateSpace::from_rows(&a, &b, &cr, &b).expect("static 8-state model is valid")
}

impl BenchPlant {
    pub fn new(name: &'static str, sys: StateSpace, h: f64) -> anyhow::Result<BenchPlant> {
        let n = sys.n();
        let disc = c2d(&sys, h)?;
        let cs = sliding_gain(&sys, h, &q_diag(&vec![1.0; n]), 1.0, GainMethod::Dlqr)?;
        let ctx = LawContext {
            f: disc.f.clone(),
            g: disc.g.clone(),
            cs,
            h,
            a: Some(sys.a.clone()),
            b: Some(sys.b.clone()),
            c: Some(sys.c.clone()),
        };
        Ok(BenchPlant { name, sys, h, ctx })
    }

    pub fn dc_motor() -> anyhow::Result<BenchPlant> {
        Self::new("dc-motor n=2", Preset::DcMotor.state_space(), 0.03)
    }

    pub fn chain8() -> anyhow::Result<BenchPlant> {
        Self::new("mass-chain n=8", mass_chain8(), 0.01)
    }
}

/// The law configurations benchmarked for an n-state plant, with the delay (in
/// periods) each needs (Thiran order N needs τ' > N − 1).
pub fn law_specs(n: usize) -> Vec<(String, LawSpec, f64)> {
    let mut v = Vec::new();
    let comps: [(&str, Compensator, usize, f64); 5] = [
        ("thesis-thiran", Compensator::ThesisThiran, 1, 0.4),
        ("thiran-allpass N=1", Compensator::ThiranAllpass, 1, 0.4),
        ("thiran-allpass N=3", Compensator::ThiranAllpass, 3, 2.4),
        ("predictor", Compensator::Predictor, 1, 0.4),
        ("none", Compensator::None, 1, 0.4),
    ];
    v.push((
        "conventional".to_string(),
        LawSpec::Conventional {
            q: 10.0,
            epsilon: 1.0,
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::None,
            thiran_order: 1,
        },
        0.4,
    ));
    for (cn, c, order, tau) in comps {
        v.push((
            format!("gao / {cn}"),
            LawSpec::Gao {
                q: 10.0,
                epsilon: 1.0,
                u_max: Some(1e6),
                d_mean: 0.0,
                compensator: c,
                thiran_order: order,
            },
            tau,
        ));
    }
    for (cn, c, order, tau) in comps {
        v.push((
            format!("bartoszewicz / {cn}"),
            LawSpec::Bartoszewicz {
                psi: 1500.0,
                u_max: Some(1e6),
                d_mean: 0.0,
                compensator: c,
                thiran_order: order,
            },
            tau,
        ));
    }
    v.push((
        "random-delay".to_string(),
        LawSpec::RandomDelay {
            psi: 1500.0,
            alpha_bar: 0.2,
            u_max: None,
            d_mean: 0.0,
        },
        0.4,
    ));
    v.push((
        format!("multi-packet ({n} packets) / thesis-thiran"),
        LawSpec::MultiPacket {
            psi: 1500.0,
            packets: vec![1; n],
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::ThesisThiran,
            thiran_order: 1,
        },
        0.4,
    ));
    let lambda = (2 * n).min(crate::control::limits::MAX_LAMBDA);
    v.push((
        format!("multirate (Λ={lambda}) / thesis-thiran"),
        LawSpec::Multirate {
            psi: 1500.0,
            lambda,
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::ThesisThiran,
            thiran_order: 1,
        },
        0.4,
    ));
    v
}

/// Deterministic small pseudo-random inputs (xorshift), so the branch
/// predictor cannot learn a constant input.
pub fn inputs(count: usize, len: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut s = seed | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    (0..count)
        .map(|_| (0..len).map(|_| 0.1 * next()).collect())
        .collect()
}

/// Batches and steps per batch.
fn sizes(quick: bool) -> (usize, usize) {
    if quick { (40, 500) } else { (400, 2000) }
}

/// Time `steps` calls of `f` per batch, `batches` times; ns per call per batch.
pub fn time_batches(batches: usize, steps: usize, mut f: impl FnMut(usize)) -> Vec<f64> {
    // warm-up
    for i in 0..steps.min(1000) {
        f(i);
    }
    let mut out = Vec::with_capacity(batches);
    let mut i = 0usize;
    for _ in 0..batches {
        let t0 = Instant::now();
        for _ in 0..steps {
            f(i);
            i = i.wrapping_add(1);
        }
        out.push(t0.elapsed().as_nanos() as f64 / steps as f64);
    }
    out
}

/// Benchmark one built law on `plant`; returns the per-batch ns/step and the error count.
fn bench_law(
    law: &mut dyn Law,
    spec: &LawSpec,
    n: usize,
    tau_periods: f64,
    h: f64,
    quick: bool,
) -> (Vec<f64>, u64) {
    let (batches, steps) = sizes(quick);
    let (xlen, packets) = match spec {
        LawSpec::Multirate { lambda, .. } => (*lambda, 1),
        LawSpec::MultiPacket { packets, .. } => (n, packets.len()),
        _ => (n, 1),
    };
    let xs = inputs(256, xlen, 0x9e37_79b9_7f4a_7c15);
    let lost_patterns: Vec<Vec<bool>> = (0..16)
        .map(|j| (0..packets).map(|p| (j * 7 + p * 3) % 10 == 0).collect())
        .collect();
    let mut errors = 0u64;
    let mut k = 0u64;
    let tau_sc = tau_periods * h;
    let tau_ca = 0.3 * h;
    let ns = time_batches(batches, steps, |i| {
        let obs = Observation {
            k,
            x: &xs[i % 256],
            u_prev: None,
            tau_sc,
            tau_ca,
            lost: &lost_patterns[i % 16],
        };
        k += 1;
        match law.step(black_box(&obs)) {
            Ok(o) => {
                black_box(o);
            }
            Err(_) => {
                errors += 1;
                law.reset();
            }
        }
    });
    (ns, errors)
}

pub fn run(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("law", super::title_of("law"), machine);
    if super::is_debug_build() {
        sec.notes.push(
            "WARNING: debug build; these figures are not representative (use `cargo run --release \
            -- bench`)."
                .into(),
        );
    }
    let (batches, steps) = sizes(opts.quick);
    sec.notes.push(format!(
        "Distribution over {batches} batches of the mean cost of {steps} consecutive `Law::step` calls \
            through `Box<dyn Law>` \
         (observations cycle through 256 pseudo-random states; τsc = 0.4 h, or 2.4 h for Thiran order 3; \
         multi-packet: 10 % of packets lost). Anchor: u = −K x, the cheapest state feedback, timed the same \
             way."
    ));
    let plants = [BenchPlant::dc_motor(), BenchPlant::chain8()];
    for p in plants {
        let p = match p {
            Ok(p) => p,
            Err(e) => {
                sec.notes
                    .push(format!("plant could not be designed: {e:#}"));
                continue;
            }
        };
        let n = p.sys.n();
        // anchor: dot product
        let k: Vec<f64> = p.ctx.cs.iter().copied().collect();
        let xs = inputs(256, n, 7);
        let anchor_ns = time_batches(batches, steps, |i| {
            let x = black_box(&xs[i % 256]);
            let u: f64 = -k.iter().zip(x).map(|(a, b)| a * b).sum::<f64>();
            black_box(u);
        });
        let anchor = Summary::of(&anchor_ns);
        let anchor_name = format!("u = −K x (n = {n})");
        sec.rows.push(Row::dist(
            format!("{}: anchor u = −K x", p.name),
            "ns/call",
            anchor,
        ));
        for (name, spec, tau) in law_specs(n) {
            let label = format!("{}: {name}", p.name);
            match spec.build(&p.ctx) {
                Ok(mut law) => {
                    let (ns, errs) = bench_law(law.as_mut(), &spec, n, tau, p.h, opts.quick);
                    let mut row = Row::dist(label, "ns/step", Summary::of(&ns)).against(
                        anchor_name.clone(),
                        anchor.map(|a| a.p50),
                        "p50",
                    );
                    if errs > 0 {
                        row = row.note(format!("{errs} steps returned an error (law reset)"));
                    }
                    sec.rows.push(row);
                }
                Err(e) => sec.rows.push(
                    Row::dist(label, "ns/step", None)
                        .note(format!("not buildable for this plant: {e}")),
                ),
            }
        }
        // actuator compensators (independent of n)
        if n == 2 {
            let specs = [
                ("actuator none", ActuatorSpec::None),
                (
                    "actuator thesis-3.33",
                    ActuatorSpec::Thesis333 { scaled: false },
                ),
                (
                    "actuator thesis-6.32 (β̄ = 0.2)",
                    ActuatorSpec::Thesis632 { beta_bar: 0.2 },
                ),
                (
                    "actuator thesis-7.20",
                    ActuatorSpec::Thesis720 { scaled: true },
                ),
            ];
            let us = inputs(256, 1, 11);
            for (name, spec) in specs {
                match spec.build(p.h) {
                    Ok(mut act) => {
                        let ns = time_batches(batches, steps, |i| {
                            let u = if i % 10 == 3 {
                                None
                            } else {
                                Some(us[i % 256][0])
                            };
                            black_box(act.apply(black_box(u), black_box(0.0064)));
                        });
                        sec.rows.push(Row::dist(name, "ns/apply", Summary::of(&ns)));
                    }
                    Err(e) => sec.rows.push(
                        Row::dist(name, "ns/apply", None).note(format!("not buildable: {e}")),
                    ),
                }
            }
            command_codec_rows(&mut sec, batches, steps);
        }
    }
    sec
}

/// The COMMAND frame's cost per period: classic encode + decode (anchor) against
/// the authenticated mode's sign (controller) and sign + verify (controller + plant).
fn command_codec_rows(sec: &mut Section, batches: usize, steps: usize) {
    use crate::can::auth::{Authenticator, Key};
    use crate::can::{CommandFrame, IdMap, Message};
    let map = IdMap::default();
    let cmd = |i: usize| CommandFrame {
        seq: i as u8,
        index: 0,
        sample_ref: (i & 0x0F) as u8,
        t_us: (i as u32) & 0xF_FFFF,
        u: i as f32 * 1e-3,
    };
    let classic = time_batches(batches, steps, |i| {
        if let Ok(f) = black_box(cmd(i)).encode(&map) {
            black_box(Message::decode_frame(black_box(&f), &map).is_ok());
        }
    });
    let anchor = Summary::of(&classic);
    sec.rows.push(Row::dist(
        "COMMAND: classic encode + decode",
        "ns/frame",
        anchor,
    ));
    let key_bytes: Vec<u8> = (1..=32).collect();
    let Ok(key) = Key::from_bytes(&key_bytes) else {
        sec.notes
            .push("authenticated COMMAND not measured: the bench key was refused".into());
        return;
    };
    let t0 = 1_800_000_000_000_000_000i64;
    let mut tx = Authenticator::new(&key);
    let sign = time_batches(batches, steps, |i| {
        black_box(
            tx.sign(black_box(&cmd(i)), &map, t0 + i as i64 * 1000)
                .is_ok(),
        );
    });
    let (mut tx, mut rx) = (Authenticator::new(&key), Authenticator::new(&key));
    let mut rejected = 0u64;
    let both = time_batches(batches, steps, |i| {
        let now = t0 + i as i64 * 1000;
        match tx.sign(&cmd(i), &map, now) {
            Ok(f) if rx.verify(black_box(&f), &map, now).is_ok() => {}
            _ => rejected += 1,
        }
    });
    let name = "COMMAND: classic encode + decode".to_string();
    sec.rows.push(
        Row::dist(
            "COMMAND: authenticated sign (HMAC-SHA256/64, CAN FD)",
            "ns/frame",
            Summary::of(&sign),
        )
        .against(name.clone(), anchor.map(|a| a.p50), "p50"),
    );
    let mut row = Row::dist(
        "COMMAND: authenticated sign + verify",
        "ns/frame",
        Summary::of(&both),
    )
    .against(name, anchor.map(|a| a.p50), "p50");
    if rejected > 0 {
        row = row.note(format!(
            "{rejected} frames did not verify (a bug: report it)"
        ));
    }
    sec.rows.push(row);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain8_designs() {
        let p = BenchPlant::chain8().unwrap();
        assert_eq!(p.ctx.cs.len(), 8);
        assert!((&p.ctx.cs * &p.ctx.g)[0].abs() > 0.0);
    }
}
