#![allow(clippy::needless_range_loop)] // index loops read like the equations
//! Host tests of the plant emulator's playout buffer (`[playout]`, issue 17
//! item 12; `daemon/plant/playout.rs`): a command received before k h + τ_max
//! acts from exactly k h + τ_max, checked against scipy's split-input
//! matrices for τ = 6.4 ms (tests/data/references.json,
//! scripts/gen-references.py); a later one is held; `packetized` on classic CAN is refused.

use dsmc_can::daemon::plant::{CommandOutcome, PlantCore};

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/plant_core.rs"]
mod plant_core;
use plant_core::*;

/// The playout delay: the reference's split τ.
const TAU_MAX: f64 = TAU;

#[test]
fn commands_act_from_k_h_plus_tau_max_whenever_they_arrive_before() {
    let Ref { f, g0, g1, .. } = reference();
    let mut p = PlantCore::new(&cfg("[playout]\ntau_max = 0.0064\n"), None).expect("plant");
    let us = [0.5f32, -0.25, 1.5, 0.75, 0.0];
    // arrival offsets after k h: all before τ_max, each different
    let arrive = [0.0005, 0.006, 0.0031, 0.0064, 0.0012];
    let mut x = [0.3, -0.2];
    let mut u_old = 0.0;
    for (k, &u) in us.iter().enumerate() {
        let (row, s) = p.sample(k as u64, k as f64 * H).expect("sample");
        for i in 0..2 {
            assert!((s[i] - x[i]).abs() < 1e-12 * (1.0 + x[i].abs()), "k = {k}");
        }
        if let Some(row) = row {
            assert!(!row.lost_ca && row.u_a == u_old, "{row:?}");
        }
        let out = p
            .on_command(
                &cmd(k as u8, k as u64, u),
                k as f64 * H + arrive[k],
                arrive[k],
            )
            .expect("cmd");
        match out {
            CommandOutcome::Scheduled { at } => {
                assert_eq!(at, k as f64 * H + TAU_MAX)
            }
            o => panic!("{o:?}"),
        }
        assert_eq!(p.applied_input(), u_old, "held until k h + tau_max");
        let u = f64::from(u);
        let mut next = [0.0; 2];
        for i in 0..2 {
            next[i] = f[i][0] * x[0] + f[i][1] * x[1] + g0[i] * u + g1[i] * u_old;
        }
        x = next;
        u_old = u;
    }
    p.sample(5, 5.0 * H).expect("sample");
    assert_eq!(p.applied_input(), 0.0);
    assert_eq!(p.stats().commands_applied, 5);
    let summary = p.playout_summary().expect("playout on");
    assert!(
        summary.contains("buffered 5, applied at their instant 5"),
        "{summary}"
    );
}

#[test]
fn a_command_after_its_instant_is_held() {
    let mut p = PlantCore::new(&cfg("[playout]\ntau_max = 0.0064\n"), None).expect("plant");
    p.sample(0, 0.0).expect("sample");
    assert!(matches!(
        p.on_command(&cmd(0, 0, 0.5), 0.002, 0.002).expect("cmd"),
        CommandOutcome::Scheduled { .. }
    ));
    let (row, _) = p.sample(1, H).expect("sample");
    assert!(!row.expect("row 0").lost_ca);
    let late = p
        .on_command(&cmd(1, 1, 2.0), H + 0.0065, 0.0065)
        .expect("cmd");
    assert_eq!(late, CommandOutcome::Held);
    let (row, _) = p.sample(2, 2.0 * H).expect("sample");
    let row = row.expect("row 1");
    assert!(row.lost_ca && row.u_a == 0.5, "{row:?}");
    assert_eq!(p.applied_input(), 0.5);
    assert!(
        p.playout_summary()
            .expect("on")
            .contains("later than their instant (held) 1")
    );
}

#[test]
fn the_plant_refuses_packetized_commands_on_classic_can() {
    let e = PlantCore::new(&cfg("[packetized]\nhorizon = 4\n"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("one CAN FD frame of 24 bytes"), "{e}");
}
