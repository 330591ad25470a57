//! Control laws, surfaces, actuator compensators, multirate estimator and
//! predictor against hand-derived values and scipy / python-control
//! references (tests/data/laws_reference.json, scripts/gen-law-references.py).
#![allow(clippy::needless_range_loop)]
use dsmc_can::control::actuator::{ActuatorCompensator, ActuatorSpec, RandomLoss632, Thiran333};
use dsmc_can::control::band;
use dsmc_can::control::estimator::MultirateEstimator;
use dsmc_can::control::law::{
    Compensator, Law, LawContext, LawError, LawOutput, LawSpec, Observation,
};
use dsmc_can::control::predictor::Predictor;
use nalgebra::{DMatrix, DVector, RowDVector};
use serde_json::Value;

fn reference() -> Value {
    let s = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/laws_reference.json"
    ))
    .expect("tests/data/laws_reference.json");
    serde_json::from_str(&s).unwrap()
}

fn vecf(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn matf(v: &Value) -> DMatrix<f64> {
    let rows: Vec<Vec<f64>> = v.as_array().unwrap().iter().map(vecf).collect();
    DMatrix::from_fn(rows.len(), rows[0].len(), |i, j| rows[i][j])
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * (1.0 + b.abs())
}

/// Context for a preset from the reference file.
fn plant_ctx(r: &Value, name: &str) -> LawContext {
    let p = &r["plants"][name];
    LawContext {
        f: matf(&p["F"]),
        g: DVector::from_vec(vecf(&p["G"])),
        cs: RowDVector::from_vec(vecf(&p["Cs"])),
        h: p["h"].as_f64().unwrap(),
        a: Some(matf(&p["A"])),
        b: Some(DVector::from_vec(vecf(&p["B"]))),
        c: Some(RowDVector::from_vec(vecf(&p["C"]))),
    }
}

/// Toy system for hand derivations: F = [[1, 0], [0, 0.9]]... see each test.
/// F = [[1, 0.1], [0, 0.9]], G = [0, 0.1], Cs = [1, 1], h = 0.1, so
/// Cs F = [1, 1.0], Cs G = 0.1.
fn toy() -> LawContext {
    LawContext {
        f: DMatrix::from_row_slice(2, 2, &[1.0, 0.1, 0.0, 0.9]),
        g: DVector::from_vec(vec![0.0, 0.1]),
        cs: RowDVector::from_vec(vec![1.0, 1.0]),
        h: 0.1,
        a: None,
        b: None,
        c: None,
    }
}

fn obs<'a>(k: u64, x: &'a [f64], tau_sc: f64, lost: &'a [bool]) -> Observation<'a> {
    Observation {
        k,
        x,
        u_prev: None,
        tau_sc,
        tau_ca: 0.0,
        lost,
    }
}

const NOLOSS: [bool; 1] = [false];

fn gao_spec(q: f64, epsilon: f64) -> LawSpec {
    LawSpec::Gao {
        q,
        epsilon,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    }
}

fn bart_spec(psi: f64, d_mean: f64) -> LawSpec {
    LawSpec::Bartoszewicz {
        psi,
        u_max: None,
        d_mean,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    }
}

// ---------------------------------------------------------------- one step, by hand

#[test]
fn gao_two_steps_hand_derived() {
    // q = 5, eps = 2, h = 0.1: 1 - qh = 0.5, eps h = 0.2.
    // k=0: x = [1, 0], tau_sc = 0 -> alpha = 0, s = Cs x = 1, Cs F x = 1.
    //      target = 0.5*1 - 0.2 = 0.3; u = (0.3 - 0 - 1)/0.1 = -7.
    // k=1: x = [1, 0.5], tau_sc = 0.05 -> tau' = 0.5, alpha = 1/3.
    //      sigma = 1.5, s = 1.5 - (1/3)*1 = 7/6; Cs F x = 1.5; r = -alpha*sigma = -0.5.
    //      target = 0.5*7/6 - 0.2 = 23/60; u = (23/60 + 0.5 - 1.5)/0.1 = -37/6.
    let mut law = gao_spec(5.0, 2.0).build(&toy()).unwrap();
    let o = law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap();
    assert!(
        close(o.u, -7.0, 1e-12) && close(o.s, 1.0, 1e-12) && close(o.s_target, 0.3, 1e-12),
        "{o:?}"
    );
    let o = law.step(&obs(1, &[1.0, 0.5], 0.05, &NOLOSS)).unwrap();
    assert!(close(o.s, 7.0 / 6.0, 1e-12), "{o:?}");
    assert!(close(o.alpha, 1.0 / 3.0, 1e-12));
    assert!(close(o.u, -37.0 / 6.0, 1e-12), "{o:?}");
}

#[test]
fn conventional_ignores_delay_hand_derived() {
    // Same as Gao k=0, then k=1 with tau_sc = 0.05 but plain surface:
    // s = sigma = 1.5, target = 0.5*1.5 - 0.2 = 0.55, u = (0.55 - 1.5)/0.1 = -9.5.
    let spec = LawSpec::Conventional {
        q: 5.0,
        epsilon: 2.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::None,
        thiran_order: 1,
    };
    let mut law = spec.build(&toy()).unwrap();
    assert!(close(
        law.step(&obs(0, &[1.0, 0.0], 0.05, &NOLOSS)).unwrap().u,
        -7.0,
        1e-12
    ));
    let o = law.step(&obs(1, &[1.0, 0.5], 0.05, &NOLOSS)).unwrap();
    assert!(
        close(o.s, 1.5, 1e-12) && close(o.u, -9.5, 1e-12) && o.alpha == 0.0,
        "{o:?}"
    );
}

#[test]
fn bartoszewicz_one_step_hand_derived() {
    // psi = 1, x = [1, 0]: s = 1, q[s] = 1/(1+1) = 0.5, target = 0.5*1 = 0.5,
    // u = (0.5 - 1)/0.1 = -5; with d_mean = 0.2 the mean is cancelled: -5.2.
    let mut law = bart_spec(1.0, 0.0).build(&toy()).unwrap();
    let o = law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap();
    assert!(
        close(o.u, -5.0, 1e-12) && close(o.gain, 0.5, 1e-12),
        "{o:?}"
    );
    let mut law = bart_spec(1.0, 0.2).build(&toy()).unwrap();
    assert!(close(
        law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap().u,
        -5.2,
        1e-12
    ));
}

#[test]
fn random_delay_one_step_hand_derived() {
    // alpha_bar = 0.25, psi = 1, x = [1, 0], tau = 0 (varsigma = 0), empty history:
    // x'c(0) = 1, x'c(-1) = 0, s = 0.75*1 + 0.25*0 = 0.75.
    // q = 1/1.75, 1 - q = 3/7, target = (3/7)*0.75 = 9/28.
    // 6.31: u = -(1/CsG)(1/(1-ab)) [ (1-ab) CsF x + ab Cs x - J s ]
    //         = -10 * (4/3) * (0.75 + 0.25 - 9/28) = -(40/3)(19/28) = -190/21.
    let spec = LawSpec::RandomDelay {
        psi: 1.0,
        alpha_bar: 0.25,
        u_max: None,
        d_mean: 0.0,
    };
    let mut law = spec.build(&toy()).unwrap();
    let o = law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap();
    assert!(
        close(o.s, 0.75, 1e-12) && close(o.u, -190.0 / 21.0, 1e-12),
        "{o:?}"
    );
}

#[test]
fn multi_packet_holds_lost_packet_hand_derived() {
    // packets [1, 1], psi = 1. k=0: both received, as Bartoszewicz: u = -5.
    // k=1: packet 1 lost (its entry NaN, ignored), packet 2 = 0.5 -> x = [1, 0.5] (7.3).
    //      tau = 0: s = 1.5, q = 1/2.5, 1 - q = 0.6, target = 0.9, Cs F x = 1.5,
    //      u = (0.9 - 1.5)/0.1 = -6.
    let spec = LawSpec::MultiPacket {
        psi: 1.0,
        packets: vec![1, 1],
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let mut law = spec.build(&toy()).unwrap();
    assert!(close(
        law.step(&obs(0, &[1.0, 0.0], 0.0, &[false, false]))
            .unwrap()
            .u,
        -5.0,
        1e-12
    ));
    let o = law
        .step(&obs(1, &[f64::NAN, 0.5], 0.0, &[true, false]))
        .unwrap();
    assert_eq!(o.held, 1);
    assert!(close(o.s, 1.5, 1e-12) && close(o.u, -6.0, 1e-12), "{o:?}");
}

#[test]
fn thiran_allpass_surface_one_step_hand_derived() {
    // Order 1, tau' = 0.5: a1 = (1 - D)/(1 + D) = 1/3. T(z) = (a1 + z^-1)/(1 + a1 z^-1).
    // k=0, sigma = 1, zero history: y0 = a1*1 = 1/3, s = 2*1 - 1/3 = 5/3.
    // s(1) = (2 - a1) sigma(1) - (sigma(0) - a1 y0) = (5/3) sigma(1) - 8/9.
    // Gao (q=5, eps=2, h=0.1): target = 0.5*5/3 - 0.2 = 19/30.
    // u = (19/30 + 8/9 - (5/3)*1) / ((5/3)*0.1) = -13/15.
    let spec = LawSpec::Gao {
        q: 5.0,
        epsilon: 2.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThiranAllpass,
        thiran_order: 1,
    };
    let mut law = spec.build(&toy()).unwrap();
    let o = law.step(&obs(0, &[1.0, 0.0], 0.05, &NOLOSS)).unwrap();
    assert!(
        close(o.s, 5.0 / 3.0, 1e-12) && close(o.u, -13.0 / 15.0, 1e-12),
        "{o:?}"
    );
}

#[test]
fn saturation_clips_and_reports() {
    let spec = LawSpec::Gao {
        q: 5.0,
        epsilon: 2.0,
        u_max: Some(3.0),
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let mut law = spec.build(&toy()).unwrap();
    let o = law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap();
    assert_eq!((o.u, o.saturated), (-3.0, true));
    assert!(close(o.u_unsat, -7.0, 1e-12));
    // x = [0, 0.001]: s = 0.001, target = 0.0005 - 0.2, u = (-0.1995 - 0.001)/0.1 = -2.005
    let o = law.step(&obs(1, &[0.0, 0.001], 0.0, &NOLOSS)).unwrap();
    assert!(!o.saturated && close(o.u, -2.005, 1e-12), "{o:?}");
}

// ---------------------------------------------------------------- against python sequences

fn check_sequence(law: &mut Box<dyn Law>, xs: &[Vec<f64>], taus: &[f64], want: &Value, what: &str) {
    for (k, (x, t)) in xs.iter().zip(taus).enumerate() {
        let o = law.step(&obs(k as u64, x, *t, &NOLOSS)).unwrap();
        let w = vecf(&want[k]);
        assert!(
            close(o.u, w[0], 1e-9) && close(o.s, w[1], 1e-9),
            "{what} k={k}: got u={} s={}, want {w:?}",
            o.u,
            o.s
        );
    }
}

#[test]
fn laws_match_printed_matrix_forms() {
    let r = reference();
    let seq = &r["sequences"];
    let xs: Vec<Vec<f64>> = seq["xs"].as_array().unwrap().iter().map(vecf).collect();
    let taus = vecf(&seq["taus"]);
    let dc = plant_ctx(&r, "dc-motor");
    let wc = plant_ctx(&r, "wu-chen");
    check_sequence(
        &mut gao_spec(30.0, 2000.0).build(&dc).unwrap(),
        &xs,
        &taus,
        &seq["gao_dc_q30_eps2000"],
        "gao 3.19",
    );
    let conv = LawSpec::Conventional {
        q: 30.0,
        epsilon: 2000.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::None,
        thiran_order: 1,
    };
    check_sequence(
        &mut conv.build(&dc).unwrap(),
        &xs,
        &taus,
        &seq["conventional_dc_q30_eps2000"],
        "conventional",
    );
    check_sequence(
        &mut bart_spec(100.0, 0.0).build(&wc).unwrap(),
        &xs,
        &taus,
        &seq["bart_wc_psi100"],
        "bartoszewicz 4.1",
    );
    check_sequence(
        &mut bart_spec(100.0, 0.25).build(&wc).unwrap(),
        &xs,
        &taus,
        &seq["bart_wc_psi100_d1"],
        "bartoszewicz d1",
    );
    let rd = LawSpec::RandomDelay {
        psi: 10.0,
        alpha_bar: 0.3,
        u_max: None,
        d_mean: 0.0,
    };
    check_sequence(
        &mut rd.build(&wc).unwrap(),
        &xs,
        &taus,
        &seq["random_wc_psi10_abar03"],
        "random-delay 6.31",
    );
    let mr = LawSpec::Multirate {
        psi: 100.0,
        lambda: 3,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let ys: Vec<Vec<f64>> = seq["ys"].as_array().unwrap().iter().map(vecf).collect();
    check_sequence(
        &mut mr.build(&wc).unwrap(),
        &ys,
        &taus,
        &seq["multirate_wc_psi100"],
        "multirate 5.16",
    );
}

#[test]
fn multirate_gains_match_scipy() {
    let r = reference();
    for name in ["dc-motor", "wu-chen"] {
        let c = plant_ctx(&r, name);
        let p = &r["plants"][name];
        let est = MultirateEstimator::new(
            c.a.as_ref().unwrap(),
            c.b.as_ref().unwrap(),
            c.c.as_ref().unwrap(),
            &c.f,
            &c.g,
            c.h,
            3,
        )
        .unwrap();
        let hy = matf(&p["H_y"]);
        let hu = vecf(&p["H_u"]);
        let scale = hy.abs().max();
        assert!(
            (est.h_y() - &hy).abs().max() <= 1e-9 * scale,
            "{name} H_y {} vs {hy}",
            est.h_y()
        );
        for i in 0..2 {
            assert!(close(est.h_u()[i], hu[i], 1e-9), "{name} H_u");
        }
    }
}

#[test]
fn predictor_matches_expm_propagation() {
    // u = 2 acts from before the sample, -3 from 0.004 s, 5 from 0.02 s; horizon 0.025 s.
    let r = reference();
    let p = &r["propagation"];
    let a = matf(&r["plants"]["dc-motor"]["A"]);
    let b = vecf(&r["plants"]["dc-motor"]["B"]);
    let af: Vec<f64> = (0..4).map(|i| a[(i / 2, i % 2)]).collect();
    let mut pr = Predictor::new(&af, &b, 2, 0.03).unwrap();
    pr.push(9, 2.0, 0.01); // arrives at -0.02 s
    pr.push(10, -3.0, 0.004); // at 0.004 s
    pr.push(11, 5.0, -0.01); // at 0.02 s
    let mut out = [0.0; 2];
    pr.advance(&vecf(&p["x0"]), 10, 0.025, &mut out).unwrap();
    let want = vecf(&p["x"]);
    for i in 0..2 {
        assert!(
            close(out[i], want[i], 1e-11),
            "x[{i}] = {} want {}",
            out[i],
            want[i]
        );
    }
}

#[test]
fn thiran_coefficients_match_reference() {
    let r = reference();
    let want = vecf(&r["thiran_2_4_order3"]);
    let mut a = [0.0; 4];
    dsmc_can::control::thiran::thiran_into(2.4, 3, &mut a).expect("D = 2.4 > N - 1");
    for k in 0..4 {
        assert!(close(a[k], want[k], 1e-12));
    }
}

// ---------------------------------------------------------------- closed loops, zero delay

struct Run {
    s: Vec<f64>,
    target: Vec<f64>,
    x: Vec<[f64; 2]>,
}

/// x(k+1) = F x + G (u + d(k)), full state received with zero delay.
fn closed_loop(
    law: &mut Box<dyn Law>,
    ctx: &LawContext,
    x0: [f64; 2],
    d: impl Fn(usize) -> f64,
    steps: usize,
) -> Run {
    let mut x = x0;
    let mut run = Run {
        s: vec![],
        target: vec![],
        x: vec![],
    };
    for k in 0..steps {
        let o: LawOutput = law.step(&obs(k as u64, &x, 0.0, &NOLOSS)).unwrap();
        run.s.push(o.s);
        run.target.push(o.s_target);
        run.x.push(x);
        let w = o.u + d(k);
        let f = &ctx.f;
        x = [
            f[(0, 0)] * x[0] + f[(0, 1)] * x[1] + ctx.g[0] * w,
            f[(1, 0)] * x[0] + f[(1, 1)] * x[1] + ctx.g[1] * w,
        ];
    }
    run
}

#[test]
fn gao_closed_loop_dc_motor_reaches_thesis_band() {
    // Thesis ch. 3 parameters: h = 0.03, q = 30, eps = 2000 (Cs from dlqr Q = 1000 I, R = 1).
    let r = reference();
    let ctx = plant_ctx(&r, "dc-motor");
    let b = band::gao(30.0, 2000.0, 0.03, 0.0).unwrap();
    let mut law = gao_spec(30.0, 2000.0).build(&ctx).unwrap();
    let run = closed_loop(&mut law, &ctx, [0.0, 10.0], |_| 0.0, 300);
    // no disturbance: s follows the reaching law exactly ...
    for k in 0..299 {
        assert!(
            close(run.s[k + 1], run.target[k], 1e-9),
            "k={k}: s={} target={}",
            run.s[k + 1],
            run.target[k]
        );
    }
    // ... stays within eps h after its first sign change, and ends on the 2-cycle eps h/(2 - qh)
    let first = (1..300)
        .find(|&k| run.s[k].signum() != run.s[0].signum())
        .expect("s never crossed");
    assert!(first < 50, "reaching took {first} periods");
    assert!(
        run.s[first..]
            .iter()
            .all(|s| s.abs() <= b.guaranteed * (1.0 + 1e-12))
    );
    for s in &run.s[250..] {
        assert!(
            close(s.abs(), b.thesis, 1e-6),
            "|s| = {} vs {}",
            s.abs(),
            b.thesis
        );
    }
}

#[test]
fn gao_closed_loop_with_unknown_disturbance_stays_in_guaranteed_band() {
    let r = reference();
    let ctx = plant_ctx(&r, "dc-motor");
    let mut law = gao_spec(30.0, 2000.0).build(&ctx).unwrap();
    let csg = (&ctx.cs * &ctx.g)[0];
    let dmax = 50.0; // input units; |Cs G| dmax = ~37 < eps h = 60
    let delta = band::disturbance_in_s(csg, dmax);
    let b = band::gao(30.0, 2000.0, 0.03, delta).unwrap();
    let run = closed_loop(
        &mut law,
        &ctx,
        [0.0, 10.0],
        |k| dmax * (0.3 * k as f64).sin(),
        400,
    );
    let first = (1..400)
        .find(|&k| run.s[k].signum() != run.s[0].signum())
        .unwrap();
    let worst = run.s[first..].iter().fold(0.0f64, |m, s| m.max(s.abs()));
    assert!(
        worst <= b.guaranteed,
        "max |s| = {worst} > {}",
        b.guaranteed
    );
    assert!(
        worst > b.thesis,
        "the disturbance should push |s| past the printed band {}: {worst}",
        b.thesis
    );
}

#[test]
fn bartoszewicz_closed_loop_wu_chen_within_band() {
    // Thesis ch. 4: psi = 100. Disturbance d = 0.3 + 0.2 sin(0.1 k) in input units,
    // mean 0.3 compensated (d_mean), deviation d2 = |Cs G| * 0.2 in s units.
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let csg = (&ctx.cs * &ctx.g)[0];
    let d2 = band::disturbance_in_s(csg, 0.2);
    let b = band::bartoszewicz(100.0, d2).unwrap();
    let mut law = bart_spec(100.0, 0.3).build(&ctx).unwrap();
    let run = closed_loop(
        &mut law,
        &ctx,
        [1.0, 1.0],
        |k| 0.3 + 0.2 * (0.1 * k as f64).sin(),
        600,
    );
    let worst = run.s[100..].iter().fold(0.0f64, |m, s| m.max(s.abs()));
    assert!(worst <= b * (1.0 + 1e-9), "max |s| = {worst} > band {b}");
    assert!(
        worst > 0.2 * b,
        "band should be nearly attained: {worst} vs {b}"
    );
    // without the mean compensation the band is exceeded
    let mut law = bart_spec(100.0, 0.0).build(&ctx).unwrap();
    let run = closed_loop(
        &mut law,
        &ctx,
        [1.0, 1.0],
        |k| 0.3 + 0.2 * (0.1 * k as f64).sin(),
        600,
    );
    assert!(run.s[100..].iter().any(|s| s.abs() > b));
}

#[test]
fn random_delay_closed_loop_band_and_surface_root() {
    // ch. 6: psi = 10, alpha_bar = 0.3; zero delay, no loss, d = 0.2 sin(0.1k).
    // The control term enters s(k+1) with (1 - ab) Cs G, so d2 = (1 - ab)|Cs G| 0.2.
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let ab = 0.3;
    let csg = (&ctx.cs * &ctx.g)[0];
    let b = band::random_loss(10.0, (1.0 - ab) * band::disturbance_in_s(csg, 0.2), ab).unwrap();
    let spec = LawSpec::RandomDelay {
        psi: 10.0,
        alpha_bar: ab,
        u_max: None,
        d_mean: 0.0,
    };
    let mut law = spec.build(&ctx).unwrap();
    let run = closed_loop(
        &mut law,
        &ctx,
        [1.0, 1.0],
        |k| 0.2 * (0.1 * k as f64).sin(),
        800,
    );
    let worst_s = run.s[200..].iter().fold(0.0f64, |m, s| m.max(s.abs()));
    assert!(
        worst_s <= b.s * (1.0 + 1e-9),
        "max |s| = {worst_s} > {}",
        b.s
    );
    // sigma = Cs x obeys (1-ab) sigma(k+1) + ab sigma(k) = s(k+1): band s/(1 - 2 ab)
    let sig: Vec<f64> = run
        .x
        .iter()
        .map(|x| ctx.cs[0] * x[0] + ctx.cs[1] * x[1])
        .collect();
    let worst_sig = sig[300..].iter().fold(0.0f64, |m, s| m.max(s.abs()));
    assert!(
        worst_sig <= b.xc * (1.0 + 1e-6),
        "max |Cs x| = {worst_sig} > {}",
        b.xc
    );
    // alpha_bar = 0.5 puts the root on the unit circle: rejected
    let bad = LawSpec::RandomDelay {
        psi: 10.0,
        alpha_bar: 0.5,
        u_max: None,
        d_mean: 0.0,
    };
    assert!(matches!(bad.build(&ctx), Err(LawError::Config { ref key, .. }) if key == "alpha_bar"));
}

#[test]
fn multi_packet_without_loss_is_bartoszewicz_and_converges_with_loss() {
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let mp = LawSpec::MultiPacket {
        psi: 100.0,
        packets: vec![1, 1],
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let mut a = mp.build(&ctx).unwrap();
    let mut b = bart_spec(100.0, 0.0).build(&ctx).unwrap();
    let xs = [[1.0, 1.0], [0.8, 0.5], [0.3, -0.2]];
    for (k, x) in xs.iter().enumerate() {
        let oa = a.step(&obs(k as u64, x, 0.004, &[false, false])).unwrap();
        let ob = b.step(&obs(k as u64, x, 0.004, &NOLOSS)).unwrap();
        assert!(
            close(oa.u, ob.u, 1e-14),
            "7.18 should equal 4.1 on the reassembled state"
        );
    }
    // closed loop, packet 2 lost every third period, packet 1 every fifth
    let mut law = mp.build(&ctx).unwrap();
    let mut x = [1.0, 1.0];
    let mut held = 0;
    for k in 0..1500usize {
        let lost = [k % 5 == 4, k % 3 == 2];
        let o = law.step(&obs(k as u64, &x, 0.0, &lost)).unwrap();
        held += o.held;
        let f = &ctx.f;
        x = [
            f[(0, 0)] * x[0] + f[(0, 1)] * x[1] + ctx.g[0] * o.u,
            f[(1, 0)] * x[0] + f[(1, 1)] * x[1] + ctx.g[1] * o.u,
        ];
    }
    assert!(held > 700);
    assert!(x[0].abs() < 1e-6 && x[1].abs() < 1e-6, "x = {x:?}");
}

#[test]
fn multirate_closed_loop_reaching_law_exact_after_first_period() {
    // Wu-Chen, Lambda = 3: plant simulated at zeta = h/3 with scipy's F_zeta, G_zeta.
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let p = &r["plants"]["wu-chen"];
    let fz = matf(&p["F_zeta"]);
    let gz = vecf(&p["G_zeta"]);
    let c = vecf(&p["C"]);
    let spec = LawSpec::Multirate {
        psi: 100.0,
        lambda: 3,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let mut law = spec.build(&ctx).unwrap();
    let mut x = [0.5, 0.5];
    let mut u = 0.0;
    let mut y = [0.0; 3];
    let (mut s, mut t) = (vec![], vec![]);
    // period -1 with u = 0 fills the first stack
    for k in 0..400u64 {
        for yj in y.iter_mut() {
            *yj = c[0] * x[0] + c[1] * x[1];
            x = [
                fz[(0, 0)] * x[0] + fz[(0, 1)] * x[1] + gz[0] * u,
                fz[(1, 0)] * x[0] + fz[(1, 1)] * x[1] + gz[1] * u,
            ];
        }
        let o = law.step(&obs(k, &y, 0.0, &NOLOSS)).unwrap();
        s.push(o.s);
        t.push(o.s_target);
        u = o.u;
    }
    for k in 1..399 {
        assert!(
            close(s[k + 1], t[k], 1e-9),
            "k={k}: s={} target={}",
            s[k + 1],
            t[k]
        );
    }
    assert!(x[0].abs() < 1e-3 && x[1].abs() < 1e-3, "x = {x:?}");
}

#[test]
fn predictor_restores_delay_free_reaching_law() {
    // Total delay 0.4 h (tau_sc = tau_ca = 0.2 h), actuator switches inside the period:
    // x(k+1) = F x + G_old u(k-1) + G_new u(k) (scipy). With the predictor the
    // reaching law holds exactly; the thesis surface does not achieve it.
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let p = &r["plants"]["wu-chen"];
    let tau = p["split_tau"].as_f64().unwrap();
    let (go, gn) = (vecf(&p["G_old"]), vecf(&p["G_new"]));
    let run = |comp: Compensator| {
        let spec = LawSpec::Bartoszewicz {
            psi: 100.0,
            u_max: None,
            d_mean: 0.0,
            compensator: comp,
            thiran_order: 1,
        };
        let mut law = spec.build(&ctx).unwrap();
        let (mut x, mut u_old) = ([1.0, 1.0], 0.0);
        let mut worst = 0.0f64;
        let mut prev_target: Option<f64> = None;
        for k in 0..200u64 {
            let o = law
                .step(&Observation {
                    k,
                    x: &x,
                    u_prev: None,
                    tau_sc: tau / 2.0,
                    tau_ca: tau / 2.0,
                    lost: &NOLOSS,
                })
                .unwrap();
            if let Some(tg) = prev_target {
                worst = worst.max((o.s - tg).abs());
            }
            prev_target = Some(o.s_target);
            let f = &ctx.f;
            x = [
                f[(0, 0)] * x[0] + f[(0, 1)] * x[1] + go[0] * u_old + gn[0] * o.u,
                f[(1, 0)] * x[0] + f[(1, 1)] * x[1] + go[1] * u_old + gn[1] * o.u,
            ];
            u_old = o.u;
        }
        worst
    };
    let pred = run(Compensator::Predictor);
    let thesis = run(Compensator::ThesisThiran);
    assert!(pred < 1e-9, "predictor: max |s(k+1) - target| = {pred}");
    assert!(thesis > 1e-6, "thesis surface unexpectedly exact: {thesis}");
}

// ---------------------------------------------------------------- bad input

#[test]
fn bad_observations_are_errors_and_leave_state_alone() {
    let mut law = gao_spec(5.0, 2.0).build(&toy()).unwrap();
    assert!(matches!(
        law.step(&obs(0, &[1.0], 0.0, &NOLOSS)),
        Err(LawError::Length {
            field: "x",
            got: 1,
            expected: 2
        })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1.0, f64::NAN], 0.0, &NOLOSS)),
        Err(LawError::NotFinite {
            field: "x",
            index: 1,
            ..
        })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1.0, 0.0], 0.0, &[])),
        Err(LawError::Length { field: "lost", .. })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1.0, 0.0], -0.001, &NOLOSS)),
        Err(LawError::Observation {
            field: "tau_sc",
            ..
        })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1.0, 0.0], f64::INFINITY, &NOLOSS)),
        Err(LawError::Observation { .. })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1.0, 0.0], 1.6, &NOLOSS)),
        Err(LawError::Observation {
            field: "tau_sc",
            ..
        })
    ));
    assert!(matches!(
        law.step(&obs(0, &[1e308, 1e308], 0.0, &NOLOSS)),
        Err(LawError::NonFiniteOutput { .. })
    ));
    law.reset();
    let bad_ca = Observation {
        k: 0,
        x: &[1.0, 0.0],
        u_prev: None,
        tau_sc: 0.0,
        tau_ca: f64::NAN,
        lost: &NOLOSS,
    };
    assert!(law.step(&bad_ca).is_err());
    let bad_u = Observation {
        k: 0,
        x: &[1.0, 0.0],
        u_prev: Some(f64::NAN),
        tau_sc: 0.0,
        tau_ca: 0.0,
        lost: &NOLOSS,
    };
    assert!(law.step(&bad_u).is_err());
    // after all the rejected calls the law behaves as fresh (hand-derived k=0 value)
    assert!(close(
        law.step(&obs(0, &[1.0, 0.0], 0.0, &NOLOSS)).unwrap().u,
        -7.0,
        1e-12
    ));
    // error messages read well
    let e = law
        .step(&obs(1, &[1.0, f64::NAN], 0.0, &NOLOSS))
        .unwrap_err()
        .to_string();
    assert_eq!(e, "observation: x[1] = NaN is not finite");
}

#[test]
fn thiran_allpass_order_needs_enough_delay() {
    let spec = LawSpec::Bartoszewicz {
        psi: 1.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThiranAllpass,
        thiran_order: 2,
    };
    let mut law = spec.build(&toy()).unwrap();
    // order 2 needs tau' > 1; 0.05/0.1 = 0.5
    assert!(matches!(
        law.step(&obs(0, &[1.0, 0.0], 0.05, &NOLOSS)),
        Err(LawError::Observation { .. })
    ));
    assert!(law.step(&obs(0, &[1.0, 0.0], 0.15, &NOLOSS)).is_ok());
}

fn config_key(r: Result<Box<dyn Law>, LawError>) -> String {
    match r {
        Err(LawError::Config { key, .. }) => key,
        other => panic!("expected a config error, got {other:?}"),
    }
}

#[test]
fn config_validation() {
    let ctx = toy();
    // 1 - qh must be in (0, 1): q = 20, h = 0.1 gives -1
    let e = gao_spec(20.0, 2.0).build(&ctx).unwrap_err();
    assert_eq!(
        e.to_string(),
        "config: q = 20 is out of range: must be in (0, 1/h) = (0, 10) so that 0 < 1 - q*h < 1"
    );
    assert_eq!(config_key(gao_spec(5.0, -1.0).build(&ctx)), "epsilon");
    assert_eq!(config_key(bart_spec(0.0, 0.0).build(&ctx)), "psi");
    assert_eq!(config_key(bart_spec(1.0, f64::NAN).build(&ctx)), "d_mean");
    let s = LawSpec::Gao {
        q: 5.0,
        epsilon: 2.0,
        u_max: Some(0.0),
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    assert_eq!(config_key(s.build(&ctx)), "u_max");
    let s = LawSpec::Gao {
        q: 5.0,
        epsilon: 2.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThiranAllpass,
        thiran_order: 9,
    };
    assert_eq!(config_key(s.build(&ctx)), "thiran_order");
    let s = LawSpec::MultiPacket {
        psi: 1.0,
        packets: vec![1, 2],
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    assert_eq!(config_key(s.build(&ctx)), "packets");
    // predictor and multirate need the continuous model
    let s = LawSpec::Gao {
        q: 5.0,
        epsilon: 2.0,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::Predictor,
        thiran_order: 1,
    };
    assert!(matches!(s.build(&ctx), Err(LawError::Design(_))));
    // Lambda = 1 cannot observe a 2-state plant from one output
    let r = reference();
    let wc = plant_ctx(&r, "wu-chen");
    let s = LawSpec::Multirate {
        psi: 1.0,
        lambda: 1,
        u_max: None,
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    assert_eq!(config_key(s.build(&wc)), "lambda");
    // Cs G = 0
    let mut c0 = toy();
    c0.cs = RowDVector::from_vec(vec![1.0, 0.0]);
    assert!(matches!(
        bart_spec(1.0, 0.0).build(&c0),
        Err(LawError::Design(_))
    ));
    // wrong dimensions
    let mut c1 = toy();
    c1.g = DVector::from_vec(vec![0.0, 0.1, 0.0]);
    assert!(matches!(
        bart_spec(1.0, 0.0).build(&c1),
        Err(LawError::Design(_))
    ));
}

#[test]
fn law_spec_from_toml() {
    let s: LawSpec =
        toml::from_str("kind = \"gao\"\nq = 30\nepsilon = 2000\nu_max = 24\n").unwrap();
    assert_eq!(
        s,
        LawSpec::Gao {
            q: 30.0,
            epsilon: 2000.0,
            u_max: Some(24.0),
            d_mean: 0.0,
            compensator: Compensator::ThesisThiran,
            thiran_order: 1
        }
    );
    let s: LawSpec = toml::from_str(
        "kind = \"bartoszewicz\"\npsi = 1500\ncompensator = \"thiran-allpass\"\nthiran_order = 1\n",
    )
    .unwrap();
    assert_eq!(s.kind(), "bartoszewicz");
    let s: LawSpec =
        toml::from_str("kind = \"multi-packet\"\npsi = 10\npackets = [1, 1]\n").unwrap();
    assert!(s.build(&toy()).is_ok());
    let s: LawSpec = toml::from_str("kind = \"conventional\"\nq = 30\nepsilon = 2000\n").unwrap();
    assert!(matches!(
        s,
        LawSpec::Conventional {
            compensator: Compensator::None,
            ..
        }
    ));
    // unknown field, unknown kind, unknown compensator, missing field
    let e = toml::from_str::<LawSpec>("kind = \"gao\"\nq = 30\nepsilon = 2000\nepsilom = 1\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("epsilom"), "{e}");
    assert!(toml::from_str::<LawSpec>("kind = \"pid\"\n").is_err());
    assert!(
        toml::from_str::<LawSpec>("kind = \"gao\"\nq = 1\nepsilon = 1\ncompensator = \"smith\"\n")
            .is_err()
    );
    let e = toml::from_str::<LawSpec>("kind = \"random-delay\"\npsi = 10\n")
        .unwrap_err()
        .to_string();
    assert!(e.contains("alpha_bar"), "{e}");
}

// ---------------------------------------------------------------- actuator side

#[test]
fn actuator_333_hand_derived_with_hold() {
    // h = 0.1, tau_ca = 0.05: alpha' = 0.5/1.5 = 1/3.
    // u = 3: u_a = 3 - 0 = 3; u = 6: 6 - 1 = 5; lost: holds 6: 6 - 2 = 4.
    let mut a = Thiran333::new(0.1, false);
    assert!(close(a.apply(Some(3.0), 0.05).u_a, 3.0, 1e-15));
    let o = a.apply(Some(6.0), 0.05);
    assert!(close(o.u_a, 5.0, 1e-15) && close(o.alpha, 1.0 / 3.0, 1e-15) && !o.held);
    let o = a.apply(None, 0.05);
    assert!(close(o.u_a, 4.0, 1e-15) && o.held);
    // scaled: DC gain 1 (constant input 6 -> 6)
    let mut s = Thiran333::new(0.1, true);
    s.apply(Some(6.0), 0.05);
    assert!(close(s.apply(Some(6.0), 0.05).u_a, 6.0, 1e-14));
}

#[test]
fn actuator_632_hand_derived() {
    // beta_bar = 0.2, gamma' = 1/3. u = 3: u_c = 3, u_c(k-1) = 0 -> 0.8*3 = 2.4.
    // u = 6: u_c = 6 - 1 = 5, u_c(k-1) = 3 - 0 = 3 -> 0.8*5 + 0.2*3 = 4.6.
    let mut a = RandomLoss632::new(0.1, 0.2);
    assert!(close(a.apply(Some(3.0), 0.05).u_a, 2.4, 1e-14));
    assert!(close(a.apply(Some(6.0), 0.05).u_a, 4.6, 1e-14));
    a.reset();
    assert!(close(a.apply(Some(3.0), 0.05).u_a, 2.4, 1e-14));
}

#[test]
fn actuator_spec_parse_and_validate() {
    let s: ActuatorSpec = toml::from_str("kind = \"thesis-6.32\"\nbeta_bar = 0.1\n").unwrap();
    assert_eq!(s.build(0.03).unwrap().name(), "thesis-6.32");
    let s: ActuatorSpec = toml::from_str("kind = \"thesis-7.20\"\n").unwrap();
    assert_eq!(s.build(0.03).unwrap().name(), "thesis-7.20");
    let s: ActuatorSpec = toml::from_str("kind = \"none\"\n").unwrap();
    let mut c = s.build(0.03).unwrap();
    assert_eq!(c.apply(Some(2.0), 0.01).u_a, 2.0);
    let e = ActuatorSpec::Thesis632 { beta_bar: 1.0 }
        .build(0.03)
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "config: actuator.beta_bar = 1 is out of range: must be in [0, 1)"
    );
    assert!(ActuatorSpec::None.build(0.0).is_err());
    assert!(toml::from_str::<ActuatorSpec>("kind = \"thesis-3.33\"\nalpha = 1\n").is_err());
}

// ---------------------------------------------------------------- no allocation per step

/// Counts heap allocations made by the current thread (tests run in parallel threads).
struct Counting;
thread_local! {
    static ALLOCS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}
unsafe impl std::alloc::GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: std::alloc::Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { std::alloc::System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(p, l) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn step_does_not_allocate() {
    let r = reference();
    let ctx = plant_ctx(&r, "wu-chen");
    let specs = [
        gao_spec(30.0, 2000.0),
        bart_spec(100.0, 0.0),
        LawSpec::Bartoszewicz {
            psi: 100.0,
            u_max: Some(5.0),
            d_mean: 0.0,
            compensator: Compensator::Predictor,
            thiran_order: 1,
        },
        LawSpec::Bartoszewicz {
            psi: 100.0,
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::ThiranAllpass,
            thiran_order: 1,
        },
        LawSpec::RandomDelay {
            psi: 10.0,
            alpha_bar: 0.3,
            u_max: None,
            d_mean: 0.0,
        },
        LawSpec::MultiPacket {
            psi: 10.0,
            packets: vec![1, 1],
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::ThesisThiran,
            thiran_order: 1,
        },
        LawSpec::Multirate {
            psi: 10.0,
            lambda: 3,
            u_max: None,
            d_mean: 0.0,
            compensator: Compensator::ThesisThiran,
            thiran_order: 1,
        },
    ];
    for spec in specs {
        let mut law = spec.build(&ctx).unwrap();
        let x3 = [0.5, 0.4, 0.3];
        let lost2 = [false, true];
        let (x, lost): (&[f64], &[bool]) = match spec {
            LawSpec::Multirate { .. } => (&x3, &NOLOSS),
            LawSpec::MultiPacket { .. } => (&x3[..2], &lost2),
            _ => (&x3[..2], &NOLOSS),
        };
        let before = ALLOCS.with(|c| c.get());
        for k in 0..50 {
            let o = Observation {
                k,
                x,
                u_prev: None,
                tau_sc: 0.006,
                tau_ca: 0.004,
                lost,
            };
            std::hint::black_box(law.step(&o).unwrap());
        }
        let after = ALLOCS.with(|c| c.get());
        assert_eq!(
            after - before,
            0,
            "{} allocated {} times in 50 steps",
            law.name(),
            after - before
        );
    }
}

proptest::proptest! {
    /// Arbitrary observations (NaN, infinities, wrong lengths, odd delays, any k)
    /// give Ok or Err, never a panic, and Ok outputs are finite.
    #[test]
    fn step_never_panics(
        xs in proptest::collection::vec(proptest::prop_oneof![proptest::num::f64::ANY, -10.0..10.0f64], 0..5),
        lost in proptest::collection::vec(proptest::bool::ANY, 0..3),
        tau_sc in proptest::prop_oneof![proptest::num::f64::ANY, 0.0..0.1f64],
        tau_ca in proptest::prop_oneof![proptest::num::f64::ANY, 0.0..0.1f64],
        k in proptest::num::u64::ANY,
        which in 0usize..7,
    ) {
        let r = reference();
        let ctx = plant_ctx(&r, "wu-chen");
        let spec = match which {
            0 => gao_spec(30.0, 2000.0),
            1 => bart_spec(100.0, 0.0),
            2 => LawSpec::Bartoszewicz {
                psi: 100.0,
                u_max: None,
                d_mean: 0.0,
                compensator: Compensator::Predictor,
                thiran_order: 1,
            },
            3 => LawSpec::Bartoszewicz {
                psi: 100.0,
                u_max: None,
                d_mean: 0.0,
                compensator: Compensator::ThiranAllpass,
                thiran_order: 2,
            },
            4 => LawSpec::RandomDelay { psi: 10.0, alpha_bar: 0.3, u_max: None, d_mean: 0.0 },
            5 => LawSpec::MultiPacket {
                psi: 10.0,
                packets: vec![1, 1],
                u_max: None,
                d_mean: 0.0,
                compensator: Compensator::ThesisThiran,
                thiran_order: 1,
            },
            _ => LawSpec::Multirate {
                psi: 10.0,
                lambda: 3,
                u_max: Some(10.0),
                d_mean: 0.0,
                compensator: Compensator::ThesisThiran,
                thiran_order: 1,
            },
        };
        let mut law = spec.build(&ctx).unwrap();
        for _ in 0..3 {
            let o = Observation { k, x: &xs, u_prev: None, tau_sc, tau_ca, lost: &lost };
            if let Ok(out) = law.step(&o) {
                proptest::prop_assert!(out.u.is_finite() && out.u_unsat.is_finite() && out.s.is_finite(), "{out:?}");
            }
        }
    }
}
