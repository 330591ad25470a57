//! The simulator's plant propagation against the discrete recursions:
//! zero delay → x(k+1) = F x + G (u + d); constant delay τ inside the period →
//! x(k+1) = F x + G0(τ) u(k) + G1(τ) u(k−1) + G d (Åström–Wittenmark split).

use dsmc_can::config::LoopConfig;
use dsmc_can::control::discretize::{c2d, split_input};
use dsmc_can::control::model::Preset;
use dsmc_can::sim::simulate;
use nalgebra::DVector;

fn cfg(preset: &str, x0: &str, tau_sc: f64, tau_ca: f64, extra: &[&str]) -> LoopConfig {
    let src = format!(
        r#"
[plant]
preset = "{preset}"
x0 = {x0}
[timing]
h = 0.03
[design]
method = "dlqr"
q = [1000.0, 1000.0]
[law]
kind = "bartoszewicz"
psi = 10.0
[network.sc]
delay = {{ kind = "constant", value = {tau_sc} }}
[network.ca]
delay = {{ kind = "constant", value = {tau_ca} }}
[disturbance]
kind = "constant"
value = 0.05
[sim]
duration = 3.0
"#
    );
    let o: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    LoopConfig::parse_with(&src, None, &o).unwrap()
}

fn max_dev(preset: Preset, c: &LoopConfig, tau: f64) -> (f64, usize) {
    let r = simulate(c, None).unwrap();
    assert!(!r.stats.diverged);
    let sys = preset.state_space();
    let d = c2d(&sys, 0.03).unwrap();
    let split = if tau > 0.0 { Some(split_input(&sys, 0.03, tau).unwrap()) } else { None };
    let n = sys.n();
    let mut worst = 0.0f64;
    let mut x = DVector::from_column_slice(&r.rows[0].x[..n]);
    let mut u_old = 0.0;
    for k in 0..r.rows.len() - 1 {
        let u_new = r.rows[k].u_a;
        let dk = 0.05;
        let next = match &split {
            None => &d.f * &x + &d.g * (u_new + dk),
            Some(s) => &d.f * &x + &s.g0 * u_new + &s.g1 * u_old + &d.g * dk,
        };
        let sim = DVector::from_column_slice(&r.rows[k + 1].x[..n]);
        worst = worst.max((&next - &sim).amax());
        // compare against the simulator's own state so errors do not accumulate
        x = sim;
        u_old = u_new;
    }
    (worst, r.rows.len())
}

#[test]
fn zero_delay_equals_discrete_recursion() {
    for (p, name, x0) in [(Preset::DcMotor, "dc-motor", "[0.5, -1.0]"), (Preset::WuChen, "wu-chen", "[1.0, 1.0]")] {
        let c = cfg(name, x0, 0.0, 0.0, &[]);
        let (dev, rows) = max_dev(p, &c, 0.0);
        assert_eq!(rows, 100);
        assert!(dev < 1e-12, "{name}: max deviation {dev:e}");
    }
}

#[test]
fn constant_delay_equals_split_recursion() {
    for (p, name, x0) in [(Preset::DcMotor, "dc-motor", "[0.5, -1.0]"), (Preset::WuChen, "wu-chen", "[1.0, 1.0]")] {
        for (sc, ca) in [(0.0064, 0.0064), (0.0, 0.021), (0.014, 0.0)] {
            let c = cfg(name, x0, sc, ca, &["actuator={kind=\"thesis-3.33\"}"]);
            let (dev, _) = max_dev(p, &c, sc + ca);
            assert!(dev < 1e-12, "{name} tau_sc={sc} tau_ca={ca}: max deviation {dev:e}");
        }
    }
}

#[test]
fn the_check_can_fail() {
    // Same run checked against the wrong τ: the deviation must be visible.
    let c = cfg("dc-motor", "[0.5, -1.0]", 0.0064, 0.0064, &[]);
    let (dev, _) = max_dev(Preset::DcMotor, &c, 0.010);
    assert!(dev > 1e-6, "wrong split not detected ({dev:e})");
}
