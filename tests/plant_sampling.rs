#![allow(clippy::needless_range_loop)] // index loops read like the equations
//! Host tests of sampling ahead (`dsmc plant --sample-lead`, issue 13 item 3;
//! `daemon/plant/sampling.rs`): the core computes x(kh) before kh, and a
//! command received in the window (compute instant, kh] still acts exactly at
//! its RX time: the sample equals scipy's split-input propagation
//! (tests/data/references.json, scripts/gen-references.py) and the core that
//! sampled the usual way; when the core itself could switch the input in the
//! window (hold timeout, playout) the sample is not computed ahead.

use dsmc_can::daemon::plant::{ActuatorMode, CommandOutcome, PlantCore};

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/plant_core.rs"]
mod plant_core;
use plant_core::*;

#[test]
fn a_command_after_the_sample_was_computed_acts_at_its_rx_time_exactly() {
    let mut p = PlantCore::new(&cfg(""), None).expect("plant");
    let (_, x0) = p.sample(0, 0.0).expect("sample 0");
    close(&x0[..2], &[0.3, -0.2], 1e-12);
    // Sample 1 computed 1 ms after sample 0, long before h, with u = 0 held.
    let ahead = p
        .prepare_sample(H)
        .expect("prepare")
        .expect("computed ahead");
    close(&ahead[..2], &reference().step([0.3, -0.2], 0.0, 0.0), 1e-9);
    // The command for sample 0 arrives τ after it: inside the window.
    let out = p.on_command(&cmd(0, 0, 0.75), TAU, TAU).expect("cmd");
    assert!(matches!(out, CommandOutcome::Applied { .. }), "{out:?}");
    let (row0, x1) = p.sample(1, H).expect("sample 1");
    let want = reference().step([0.3, -0.2], 0.75, 0.0);
    close(&x1[..2], &want, 1e-9);
    assert!(
        (x1[0] - ahead[0]).abs() > 1e-4,
        "the command changed the sample: {x1:?} vs {ahead:?}"
    );
    // The row of sample 0 got its command, as when sampled the usual way.
    let row0 = row0.expect("row 0");
    assert!(
        !row0.lost_ca && row0.u == 0.75 && row0.tau_ca == TAU,
        "{row0:?}"
    );
    assert_eq!(p.ahead_counts(), (1, 1, 0));
    assert_eq!(p.stats().events_reordered, 0, "nothing applied late");
}

#[test]
fn sampling_ahead_gives_the_same_loop_as_sampling_on_time() {
    // Two cores, the same commands: one computes each sample 2 ms before kh
    // and gets its command in the window, the other samples the usual way.
    let mut on_time = PlantCore::new(&cfg(""), None).expect("plant");
    let mut ahead = PlantCore::new(&cfg(""), None).expect("plant");
    let us = [0.5, -0.25, 1.5, 0.0, -0.7, 0.3];
    let mut rows = (Vec::new(), Vec::new());
    for (k, &u) in us.iter().enumerate() {
        let t_k = k as f64 * H;
        let (r1, x1) = on_time.sample(k as u64, t_k).expect("sample");
        let (r2, x2) = ahead.sample(k as u64, t_k).expect("sample");
        close(&x2[..2], &x1[..2], 1e-12);
        rows.0.extend(r1);
        rows.1.extend(r2);
        // The command for sample k arrives 1 ms before sample k + 1 is due.
        let t_cmd = t_k + H - 0.001;
        let c = cmd(k as u8, k as u64, u as f32);
        on_time.on_command(&c, t_cmd, H - 0.001).expect("cmd");
        assert!(ahead.prepare_sample(t_k + H).expect("prepare").is_some());
        ahead.on_command(&c, t_cmd, H - 0.001).expect("cmd");
    }
    let (r1, x1) = on_time.sample(6, 6.0 * H).expect("sample");
    let (r2, x2) = ahead.sample(6, 6.0 * H).expect("sample");
    close(&x2[..2], &x1[..2], 1e-12);
    rows.0.extend(r1);
    rows.1.extend(r2);
    assert_eq!(rows.0.len(), 6);
    for (a, b) in rows.0.iter().zip(&rows.1) {
        close(&b.x[..2], &a.x[..2], 1e-12);
        assert_eq!((a.u, a.u_a, a.lost_ca), (b.u, b.u_a, b.lost_ca));
    }
    assert_eq!(ahead.ahead_counts(), (6, 6, 0));
    assert_eq!(ahead.stats().commands_applied, 6);
}

#[test]
fn a_command_in_the_window_starts_the_hold_timer_at_its_rx_time() {
    let c = cfg("[plant_daemon]\nhold_timeout_periods = 3\nsafe_input = 0.7");
    let mut p = PlantCore::new(&c, None).expect("plant");
    p.sample(0, 0.0).expect("sample 0");
    assert!(p.prepare_sample(H).expect("prepare").is_some());
    p.on_command(&cmd(0, 0, 0.5), H - 0.002, 0.001)
        .expect("cmd");
    p.sample(1, H).expect("sample 1");
    // Safe exactly 3 h after the command's RX time, not after the sampling instant.
    let t_safe = H - 0.002 + 3.0 * H;
    assert_eq!(
        p.check_timeout(t_safe - 1e-6).expect("timeout"),
        Some(ActuatorMode::Hold)
    );
    assert_eq!(
        p.check_timeout(t_safe + 1e-6).expect("timeout"),
        Some(ActuatorMode::Safe)
    );
}

#[test]
fn not_ahead_when_the_core_could_switch_the_input_in_the_window() {
    // The hold timeout (3 h after the last command) falls before sample 4.
    let c = cfg("[plant_daemon]\nhold_timeout_periods = 3\nsafe_input = 0.7");
    let mut p = PlantCore::new(&c, None).expect("plant");
    p.sample(0, 0.0).expect("sample 0");
    p.on_command(&cmd(0, 0, 0.5), TAU, TAU).expect("cmd");
    for k in 1..4u64 {
        assert!(
            p.prepare_sample(k as f64 * H).expect("prepare").is_some(),
            "{k}"
        );
        p.sample(k, k as f64 * H).expect("sample");
    }
    assert!(p.prepare_sample(4.0 * H).expect("prepare").is_none());
    // taken the usual way: the safe input from exactly TAU + 3 h
    p.check_timeout(4.0 * H).expect("timeout");
    assert_eq!(p.mode(), ActuatorMode::Safe);
    assert_eq!(p.applied_input(), 0.7);
    p.sample(4, 4.0 * H).expect("sample 4");
    // With [playout] commands act at k h + τ_max: never ahead.
    let mut q = PlantCore::new(&cfg("[playout]\ntau_max = 0.0064\n"), None).expect("plant");
    q.sample(0, 0.0).expect("sample 0");
    assert!(q.prepare_sample(H).expect("prepare").is_none());
    assert_eq!(q.ahead_counts(), (0, 0, 1));
    assert_eq!(p.ahead_counts(), (3, 0, 1));
}

#[test]
fn a_command_older_than_the_window_is_not_corrected_backwards() {
    // A command stamped before the instant the state was computed from is
    // reordered as before (applied at the current emulated time, counted).
    let mut p = PlantCore::new(&cfg(""), None).expect("plant");
    p.sample(0, 0.0).expect("sample 0");
    p.on_command(&cmd(0, 0, 0.5), 0.010, 0.001).expect("cmd");
    assert!(p.prepare_sample(H).expect("prepare").is_some());
    p.on_command(&cmd(1, 0, 0.6), 0.005, 0.001).expect("cmd");
    assert_eq!(p.stats().events_reordered, 1);
    assert_eq!(p.ahead_counts(), (1, 0, 0));
}
