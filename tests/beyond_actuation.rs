//! Issue 17 items 12 and 13: the playout buffer (fixed actuation instant
//! k h + τ_max) and packetized predictive control, as pure pieces and in the
//! simulator, checked against independent step-by-step computations.

use dsmc_can::closedloop::{Design, TrackingLaw};
use dsmc_can::config::LoopConfig;
use dsmc_can::control::discretize::{c2d, split_input};
use dsmc_can::control::law::Observation;
use dsmc_can::control::model::Preset;
use dsmc_can::control::playout::{PlayoutBuffer, Receipt};
use dsmc_can::control::ppc::{PacketBuffer, Play};
use dsmc_can::sim::simulate;
use nalgebra::DVector;

const H: f64 = 0.03;

#[test]
fn playout_applies_at_k_h_plus_tau_max_and_holds_otherwise() {
    let mut p = PlayoutBuffer::new(H, 0.02).unwrap();
    assert_eq!(p.instant(7), 7.0 * H + 0.02);
    // in time: buffered for its own instant, applied exactly once
    assert_eq!(
        p.receive(3, 1.25, 3.0 * H + 0.019),
        Receipt::Buffered {
            apply_at: 3.0 * H + 0.02
        }
    );
    assert_eq!(p.step(3), Some(1.25));
    assert_eq!(p.step(3), None);
    // arriving exactly at the instant is in time, a hair later is late
    assert!(matches!(
        p.receive(4, 2.0, 4.0 * H + 0.02),
        Receipt::Buffered { .. }
    ));
    assert_eq!(p.step(4), Some(2.0));
    assert_eq!(
        p.receive(5, 3.0, 5.0 * H + 0.020001),
        Receipt::Late {
            deadline: 5.0 * H + 0.02
        }
    );
    assert_eq!(p.step(5), None, "late: hold");
    // nothing received (lost): hold
    assert_eq!(p.step(6), None);
    // older than one applied: stale; non-finite: refused
    assert_eq!(p.receive(4, 9.0, 4.0 * H + 0.001), Receipt::Stale);
    assert_eq!(p.receive(8, f64::NAN, 8.0 * H), Receipt::NotFinite);
    assert_eq!(p.step(8), None);
    // a command whose instant was skipped is dropped, not applied later
    assert!(matches!(
        p.receive(9, 4.0, 9.0 * H + 0.001),
        Receipt::Buffered { .. }
    ));
    assert_eq!(p.step(10), None);
    // bad construction is an error naming the key
    for bad in [0.0, H, 0.05, f64::NAN, -0.01] {
        let e = PlayoutBuffer::new(H, bad).unwrap_err().to_string();
        assert!(e.contains("playout.tau_max"), "{e}");
    }
}

#[test]
fn packet_buffer_plays_the_buffered_entries_in_order() {
    let mut b = PacketBuffer::new(3).unwrap();
    assert_eq!(b.step(0), Play::Hold(0.0), "nothing yet");
    assert!(b.receive(1, &[1.0, 2.0, 3.0]));
    assert_eq!(b.step(1), Play::Fresh(1.0));
    assert_eq!(b.step(2), Play::Buffered { u: 2.0, index: 1 });
    assert!(b.receive(3, &[10.0, 20.0, 30.0]));
    assert_eq!(b.step(3), Play::Fresh(10.0));
    assert!(!b.receive(2, &[5.0, 5.0, 5.0]), "older packet");
    assert!(!b.receive(4, &[5.0, 5.0]), "wrong length");
    assert!(!b.receive(4, &[5.0, f64::INFINITY, 5.0]), "not finite");
    assert_eq!(b.step(4), Play::Buffered { u: 20.0, index: 1 });
    assert_eq!(b.step(5), Play::Buffered { u: 30.0, index: 2 });
    assert_eq!(b.step(6), Play::Hold(30.0), "horizon exhausted");
    assert!(PacketBuffer::new(0).is_err());
    assert!(PacketBuffer::new(15).is_err());
}

fn dc_motor(extra: &[&str]) -> LoopConfig {
    let src = r#"
[plant]
preset = "dc-motor"
x0 = [0.5, -1.0]
[timing]
h = 0.03
[design]
cs = [2.5156, 31.6288]
[law]
kind = "bartoszewicz"
psi = 1500.0
compensator = "thesis-thiran"
[actuator]
kind = "thesis-3.33"
[reference]
kind = "step"
value = 1.0
[sim]
duration = 3.0
seed = 7
"#;
    let o: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    LoopConfig::parse_with(src, None, &o).unwrap()
}

/// With τ_max at least every sensor-to-actuator delay, random delays below it
/// give the loop of the constant delay τ_max (τ_sc, τ_ca the playout split),
/// to 1e-12; and the trace obeys the Åström–Wittenmark recursion of the
/// constant delay τ_max, x(k+1) = F x + G0(τ_max) u_a(k) + G1(τ_max) u_a(k−1),
/// computed here from c2d/split_input, not by the simulator's propagation.
#[test]
fn playout_with_every_delay_below_tau_max_is_the_constant_delay_loop() {
    let tau_max = 0.02;
    let random = dc_motor(&[
        "network.sc.delay={kind=\"uniform\",min=0.0,max=0.009}",
        "network.ca.delay={kind=\"uniform\",min=0.0,max=0.011}",
        "playout={tau_max=0.02,tau_sc=0.008}",
    ]);
    let constant = dc_motor(&[
        "network.sc.delay={kind=\"constant\",value=0.008}",
        "network.ca.delay={kind=\"constant\",value=0.012}",
    ]);
    let a = simulate(&random, None).unwrap();
    let b = simulate(&constant, None).unwrap();
    assert_eq!(a.rows.len(), b.rows.len());
    assert!(!a.stats.diverged && !b.stats.diverged);
    assert_eq!(a.stats.commands_after_playout, 0);
    // the delays really varied
    let spread = a
        .rows
        .iter()
        .map(|r| r.tau_sc + r.tau_ca)
        .fold(0.0, f64::max)
        - a.rows
            .iter()
            .map(|r| r.tau_sc + r.tau_ca)
            .fold(1.0, f64::min);
    assert!(spread > 0.01, "delays did not vary: {spread}");
    let mut worst = 0.0f64;
    for (ra, rb) in a.rows.iter().zip(&b.rows) {
        for v in [
            ra.x[0] - rb.x[0],
            ra.x[1] - rb.x[1],
            ra.u - rb.u,
            ra.u_a - rb.u_a,
            ra.s - rb.s,
        ] {
            worst = worst.max(v.abs());
        }
        assert!(!ra.lost_ca);
    }
    assert!(worst < 1e-12, "playout vs constant delay: {worst:e}");
    // independent recursion with the constant delay tau_max
    let sys = Preset::DcMotor.state_space();
    let d = c2d(&sys, H).unwrap();
    let s = split_input(&sys, H, tau_max).unwrap();
    let mut dev = 0.0f64;
    for k in 0..a.rows.len() - 1 {
        let x = DVector::from_column_slice(&a.rows[k].x[..2]);
        let u_old = if k == 0 { 0.0 } else { a.rows[k - 1].u_a };
        let next = &d.f * &x + &s.g0 * a.rows[k].u_a + &s.g1 * u_old;
        let sim = DVector::from_column_slice(&a.rows[k + 1].x[..2]);
        dev = dev.max((next - sim).amax());
    }
    assert!(dev < 1e-12, "recursion with tau_max: {dev:e}");
}

/// A command later than k h + τ_max is not applied: the actuator holds u_a,
/// the row says lost, and the recursion of τ_max still holds. (With no
/// actuator compensator, so that a hold is visible as u_a(k) = u_a(k−1).)
#[test]
fn playout_holds_a_command_later_than_tau_max() {
    let cfg = dc_motor(&[
        "network.sc.delay={kind=\"constant\",value=0.004}",
        "network.ca.delay={kind=\"trace\",values=[0.004,0.004,0.004,0.004,0.004,0.025,0.004,0.016],on_end=\"loop\"}",
        "playout={tau_max=0.015}",
        "sim.late_policy=\"deliver-late\"",
        "actuator={kind=\"none\"}",
    ]);
    let r = simulate(&cfg, None).unwrap();
    assert!(r.stats.commands_after_playout > 0);
    let mut held = 0;
    for (k, row) in r.rows.iter().enumerate().skip(1) {
        let late = row.tau_sc + row.tau_ca > 0.015;
        assert_eq!(row.lost_ca, late, "k = {k}");
        if late {
            held += 1;
            assert_eq!(row.u_a, r.rows[k - 1].u_a, "k = {k}: hold");
        }
    }
    assert_eq!(held as u64, r.stats.commands_after_playout);
    let sys = Preset::DcMotor.state_space();
    let d = c2d(&sys, H).unwrap();
    let s = split_input(&sys, H, 0.015).unwrap();
    for k in 1..r.rows.len() - 1 {
        let x = DVector::from_column_slice(&r.rows[k].x[..2]);
        let next = &d.f * &x + &s.g0 * r.rows[k].u_a + &s.g1 * r.rows[k - 1].u_a;
        let sim = DVector::from_column_slice(&r.rows[k + 1].x[..2]);
        assert!((next - sim).amax() < 1e-12, "k = {k}");
    }
}

#[test]
fn playout_config_is_checked() {
    let bad = |o: &str| {
        let src = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/ch4_dc_motor_tau12.8.toml"
        ))
        .unwrap();
        LoopConfig::parse_with(&src, None, &[o.to_string()])
            .unwrap_err()
            .to_string()
    };
    assert!(bad("playout={tau_max=0.03}").contains("playout.tau_max"));
    assert!(bad("playout={tau_max=0.02,tau_sc=0.021}").contains("playout.tau_sc"));
    assert!(bad("packetized={horizon=0}").contains("packetized.horizon"));
    assert!(bad("packetized={horizon=15}").contains("packetized.horizon"));
}

fn zero_delay(extra: &[&str]) -> LoopConfig {
    let mut o = vec![
        "network.sc.delay={kind=\"constant\",value=0.0}",
        "network.ca.delay={kind=\"constant\",value=0.0}",
        "actuator={kind=\"none\"}",
    ];
    o.extend_from_slice(extra);
    dc_motor(&o)
}

/// With no loss, packetized predictive control plays u(k) of every packet:
/// the loop equals the plain law's, bit for bit.
#[test]
fn ppc_without_loss_is_the_plain_law() {
    let plain = simulate(&zero_delay(&[]), None).unwrap();
    let ppc = simulate(&zero_delay(&["packetized={horizon=5}"]), None).unwrap();
    for (a, b) in plain.rows.iter().zip(&ppc.rows) {
        assert_eq!(a.x, b.x);
        assert_eq!(a.u_a, b.u_a);
    }
}

/// Packets 20 and 21 are lost: the actuator plays entries 1 and 2 of packet
/// 19. The test predicts them itself: a second copy of the law, stepped on the
/// simulated samples 0..=19, then on x̂(k+1) = F x̂ + G û with F, G from c2d.
#[test]
fn ppc_bridges_lost_packets_with_the_predicted_inputs() {
    let cfg = zero_delay(&[
        "packetized={horizon=4}",
        "network.ca.loss={kind=\"lost_indices\",lost=[20,21]}",
    ]);
    let r = simulate(&cfg, None).unwrap();
    assert!(r.rows[20].lost_ca && r.rows[21].lost_ca && !r.rows[22].lost_ca);
    let design = Design::new(&cfg).unwrap();
    let mut law = TrackingLaw::new(&design, cfg.build_law(&design.law_context()).unwrap());
    let d = c2d(&Preset::DcMotor.state_space(), H).unwrap();
    let step = |law: &mut TrackingLaw, k: u64, x: &[f64], rr: f64| {
        let obs = Observation {
            k,
            x,
            u_prev: None,
            tau_sc: 0.0,
            tau_ca: 0.0,
            lost: &[false],
        };
        law.step(&obs, rr).unwrap().u
    };
    let mut u19 = 0.0;
    for k in 0..20 {
        let row = &r.rows[k];
        let e: Vec<f64> = (0..2).map(|i| law.error(i, row.x[i], row.r)).collect();
        u19 = step(&mut law, k as u64, &e, row.r);
        assert!((u19 - row.u).abs() < 1e-12, "k = {k}");
    }
    // predict from sample 19
    let rr = r.rows[19].r;
    let u_ref = design.u_ref;
    let mut x = DVector::from_iterator(2, (0..2).map(|i| law.error(i, r.rows[19].x[i], rr)));
    let mut u = u19;
    let mut predicted = Vec::new();
    for i in 1..=2u64 {
        x = &d.f * &x + &d.g * (u - u_ref * rr);
        u = step(&mut law, 19 + i, x.as_slice(), rr);
        predicted.push(u);
    }
    assert!((r.rows[20].u_a - predicted[0]).abs() < 1e-12);
    assert!((r.rows[21].u_a - predicted[1]).abs() < 1e-12);
    assert_ne!(r.rows[20].u_a, r.rows[19].u_a, "not a hold");
    // the plain law holds instead
    let plain = simulate(
        &zero_delay(&["network.ca.loss={kind=\"lost_indices\",lost=[20,21]}"]),
        None,
    )
    .unwrap();
    assert_eq!(plain.rows[21].u_a, plain.rows[19].u_a);
}
