//! Host tests of `dsmc demo`'s analysis: the bus-vs-simulation comparison,
//! the delay statistics and the comparison figures, on real simulator runs
//! (the bus runs themselves are in tests/bus/e2e.rs).

use dsmc_can::config::LoopConfig;
use dsmc_can::demo::{self, compare, figures};

fn cfg(sets: &[&str]) -> LoopConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    LoopConfig::parse_with(demo::DEFAULT_CONFIG, None, &sets).expect("built-in demo config")
}

#[test]
fn identical_runs_match_exactly_and_a_longer_delay_does_not() {
    let c = cfg(&["sim.duration=3.0"]);
    let a = dsmc_can::sim::simulate(&c, None).unwrap();
    let same = compare::compare(&a.rows, &a.rows, 100, &c).unwrap();
    assert_eq!(same.common_periods, 100);
    assert_eq!(same.max_abs_dy, 0.0);
    assert_eq!(same.iae_ratio, Some(1.0));
    assert_eq!(same.settling_diff, Some(0.0));
    // 2 × 12 ms instead of 2 × 6.4 ms: a slower, different response.
    let slow = cfg(&[
        "sim.duration=3.0",
        "network.sc.delay.value=0.012",
        "network.ca.delay.value=0.012",
    ]);
    let b = dsmc_can::sim::simulate(&slow, None).unwrap();
    let d = compare::compare(&b.rows, &a.rows, 100, &c).unwrap();
    assert!(d.max_abs_dy > 1e-3, "max |dy| = {}", d.max_abs_dy);
    assert!(d.iae_ratio.unwrap() > 1.0, "IAE ratio {:?}", d.iae_ratio);
    // Only the common periods are compared.
    let short = compare::compare(&b.rows[..40], &a.rows, 100, &c).unwrap();
    assert_eq!(short.common_periods, 40);
    assert!(
        compare::compare(&b.rows[..1], &a.rows, 100, &c).is_err(),
        "one common period is not a comparison"
    );
}

#[test]
fn delay_statistics_by_hand() {
    // 1..=100 ms: mean 50.5, population std sqrt((100²−1)/12), p50 = 50, p99 = 99.
    let v: Vec<f64> = (1..=100)
        .map(|i| i as f64 * 1e-3)
        .chain([f64::NAN])
        .collect();
    let s = compare::delay_stats(&v).unwrap();
    assert_eq!(s.count, 100);
    assert!((s.mean_ms - 50.5).abs() < 1e-9);
    assert!((s.std_ms - ((100.0f64 * 100.0 - 1.0) / 12.0).sqrt()).abs() < 1e-9);
    assert_eq!(
        (s.min_ms, s.p50_ms, s.p99_ms, s.max_ms),
        (1.0, 50.0, 99.0, 100.0)
    );
    assert!(compare::delay_stats(&[f64::NAN]).is_none());
}

#[test]
fn comparison_and_delay_figures_are_written() {
    let c = cfg(&["sim.duration=2.0"]);
    let a = dsmc_can::sim::simulate(&c, None).unwrap();
    let slow = cfg(&["sim.duration=2.0", "network.sc.delay.value=0.012"]);
    let b = dsmc_can::sim::simulate(&slow, None).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = figures::write_compare(
        &dir.path().join("compare.png"),
        "test",
        &b.rows,
        &a.rows,
        Some(0.1),
    )
    .unwrap();
    let tsc: Vec<f64> = b.rows.iter().map(|r| r.tau_sc).collect();
    let tca: Vec<f64> = b.rows.iter().map(|r| r.tau_ca).collect();
    let q = figures::write_delays(
        &dir.path().join("delays.png"),
        "test",
        &tsc,
        &tca,
        Some(0.012),
        Some(0.0064),
    )
    .unwrap();
    for f in [p, q] {
        let bytes = std::fs::read(&f).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000,
            "{}: {} bytes",
            f.display(),
            bytes.len()
        );
    }
}

#[test]
fn demo_config_is_the_thesis_ch4_loop() {
    let c = cfg(&[]);
    assert_eq!(c.timing.h, 0.03);
    assert_eq!(c.law.kind(), "bartoszewicz");
    assert_eq!(demo::configured_mean(&c.network.sc.delay), Some(0.0064));
    assert_eq!(demo::configured_mean(&c.network.ca.delay), Some(0.0064));
    assert_eq!(c.sim.duration, 10.0);
    assert_ne!(c.gateway.a, c.gateway.b);
}
