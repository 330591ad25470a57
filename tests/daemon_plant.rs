#![allow(clippy::needless_range_loop)] // index loops read like the equations
//! Host tests of the plant emulator's logic (`PlantCore`), no sockets:
//! exact propagation between events against scipy's c2d / split-input
//! matrices (tests/data/references.json, scripts/gen-references.py), the
//! actuator compensator with the measured τca, command classification, the
//! hold → safe → recover state machine, and the trace format.

use dsmc_can::can::SeqClass;
use dsmc_can::closedloop::trace::{TraceWriter, columns, read_trace};
use dsmc_can::daemon::plant::{ActuatorMode, CommandOutcome, PlantCore};

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/plant_core.rs"]
mod plant_core;
use plant_core::*;

#[test]
fn commands_act_at_their_arrival_instant_exactly() {
    let r = reference();
    let mut p = PlantCore::new(&cfg(""), None).expect("plant");
    let us = [0.5, -0.25, 1.5, 0.0];
    let mut x = [0.3, -0.2];
    let mut u_old = 0.0;
    for (k, &u) in us.iter().enumerate() {
        let (_, s) = p.sample(k as u64, k as f64 * H).expect("sample");
        close(&s[..2], &x, 1e-9);
        let out = p
            .on_command(&cmd(k as u8, k as u64, u as f32), k as f64 * H + TAU, TAU)
            .expect("cmd");
        assert!(matches!(out, CommandOutcome::Applied { .. }), "{out:?}");
        x = r.step(x, u, u_old);
        u_old = u;
    }
    // A whole period with a constant input is F x + G u.
    let (_, s) = p.sample(4, 4.0 * H).expect("sample");
    close(&s[..2], &x, 1e-9);
    let (_, s5) = p.sample(5, 5.0 * H).expect("sample");
    let want = [
        r.f[0][0] * x[0] + r.f[0][1] * x[1] + r.g[0] * 0.0,
        r.f[1][0] * x[0] + r.f[1][1] * x[1] + r.g[1] * 0.0,
    ];
    close(&s5[..2], &want, 1e-9);
    assert_eq!(p.stats().commands_applied, 4);
}

#[test]
fn actuator_333_uses_the_measured_delay_of_each_frame() {
    let mut p = PlantCore::new(&cfg("[actuator]\nkind = \"thesis-3.33\""), None).expect("plant");
    p.sample(0, 0.0).expect("sample");
    // τ' = 6.4/30, α' = τ'/(1 + τ') = 6.4/36.4
    let a1 = 6.4 / 36.4;
    match p.on_command(&cmd(0, 0, 0.5), TAU, TAU).expect("cmd") {
        CommandOutcome::Applied {
            u_a,
            alpha_p,
            tau_ca,
            ..
        } => {
            assert!((alpha_p - a1).abs() < 1e-12, "{alpha_p}");
            assert!((u_a - 0.5).abs() < 1e-12, "u_a = u - a' * 0 = {u_a}");
            assert_eq!(tau_ca, TAU);
        }
        o => panic!("{o:?}"),
    }
    let (row0, _) = p.sample(1, H).expect("sample");
    let row0 = row0.expect("row 0");
    assert!(
        !row0.lost_ca && (row0.alpha_p - a1).abs() < 1e-12 && row0.u == 0.5 && row0.tau_ca == TAU
    );
    // Next command measured at 3 ms: α' = 3/33.
    let a2 = 3.0 / 33.0;
    match p
        .on_command(&cmd(1, 1, -0.25), H + 0.003, 0.003)
        .expect("cmd")
    {
        CommandOutcome::Applied { u_a, alpha_p, .. } => {
            assert!((alpha_p - a2).abs() < 1e-12);
            assert!((u_a - (-0.25 - a2 * 0.5)).abs() < 1e-7, "{u_a}");
        }
        o => panic!("{o:?}"),
    }
}

#[test]
fn tau_ca_from_gateway_reports_when_configured_and_validated() {
    let mut p = PlantCore::new(
        &cfg(
            "[actuator]\nkind = \"thesis-3.33\"\n[plant_daemon]\ndelay_source = \"gateway-report\"",
        ),
        None,
    )
    .expect("plant");
    p.sample(0, 0.0).expect("sample");
    // no report yet: falls back to the timestamp
    let CommandOutcome::Applied { tau_ca, .. } =
        p.on_command(&cmd(0, 0, 1.0), 0.005, 0.005).expect("cmd")
    else {
        panic!()
    };
    assert_eq!(tau_ca, 0.005);
    p.on_report(0.004);
    let CommandOutcome::Applied {
        tau_ca, alpha_p, ..
    } = p.on_command(&cmd(1, 0, 1.0), 0.01, 0.0064).expect("cmd")
    else {
        panic!()
    };
    assert_eq!(tau_ca, 0.004);
    assert!((alpha_p - 4.0 / 34.0).abs() < 1e-12);
    let s = p.stats();
    assert_eq!((s.delay_from_stamp, s.delay_from_report), (1, 1));

    // timestamp source: negative clamps to 0, implausible keeps the last value
    let mut p = PlantCore::new(&cfg("[actuator]\nkind = \"thesis-3.33\""), None).expect("plant");
    p.sample(0, 0.0).expect("sample");
    let CommandOutcome::Applied {
        tau_ca, alpha_p, ..
    } = p.on_command(&cmd(0, 0, 1.0), 0.001, -0.002).expect("cmd")
    else {
        panic!()
    };
    assert_eq!((tau_ca, alpha_p), (0.0, 0.0));
    let CommandOutcome::Applied { tau_ca, .. } =
        p.on_command(&cmd(1, 0, 1.0), 0.002, 0.003).expect("cmd")
    else {
        panic!()
    };
    assert_eq!(tau_ca, 0.003);
    let CommandOutcome::Applied { tau_ca, .. } =
        p.on_command(&cmd(2, 0, 1.0), 0.003, 5.0).expect("cmd")
    else {
        panic!()
    };
    assert_eq!(tau_ca, 0.003, "a 5 s delay is a bad stamp: last good value");
    assert_eq!(
        (p.stats().delay_negative, p.stats().delay_implausible),
        (1, 1)
    );
}

#[test]
fn duplicate_and_out_of_order_commands_are_never_applied() {
    let mut p = PlantCore::new(&cfg(""), None).expect("plant");
    p.sample(0, 0.0).expect("sample");
    assert!(matches!(
        p.on_command(&cmd(5, 0, 1.0), 0.001, 0.001).expect("c"),
        CommandOutcome::Applied { .. }
    ));
    assert!(matches!(
        p.on_command(&cmd(7, 0, 2.0), 0.002, 0.001).expect("c"),
        CommandOutcome::Applied { .. }
    ));
    assert_eq!(p.applied_input(), 2.0);
    assert_eq!(
        p.on_command(&cmd(7, 0, 9.0), 0.003, 0.001).expect("c"),
        CommandOutcome::Rejected(SeqClass::Duplicate)
    );
    assert_eq!(
        p.on_command(&cmd(6, 0, 9.0), 0.004, 0.001).expect("c"),
        CommandOutcome::Rejected(SeqClass::Late { behind: 1 })
    );
    assert_eq!(
        p.applied_input(),
        2.0,
        "rejected commands must not change the input"
    );
    let s = p.stats();
    assert_eq!(
        (
            s.commands_applied,
            s.commands_duplicate,
            s.commands_out_of_order,
            s.commands_lost
        ),
        (2, 1, 1, 1)
    );
    // a command for an older sample is applied (newest) but counted late, not traced as command 1
    p.sample(1, H).expect("sample");
    p.on_command(&cmd(8, 0, 3.0), H + 0.001, 0.001).expect("c");
    assert_eq!(p.stats().commands_late_sample, 1);
    let (row1, _) = p.sample(2, 2.0 * H).expect("sample");
    let row1 = row1.expect("row");
    assert!(
        row1.lost_ca && row1.u.is_nan() && row1.u_a == 3.0,
        "{row1:?}"
    );
}

#[test]
fn holds_then_goes_safe_at_the_timeout_instant_then_recovers() {
    let r = reference();
    let c = cfg("[plant_daemon]\nhold_timeout_periods = 3\nsafe_input = 0.7");
    let mut p = PlantCore::new(&c, None).expect("plant");
    assert_eq!(p.mode(), ActuatorMode::Init);
    assert_eq!(
        p.applied_input(),
        0.7,
        "before any command the safe input is applied"
    );
    let mut x = [0.3, -0.2];
    p.sample(0, 0.0).expect("s");
    p.on_command(&cmd(0, 0, 1.0), TAU, TAU).expect("c");
    x = r.step(x, 1.0, 0.7);
    assert_eq!(p.mode(), ActuatorMode::Running);
    // no more commands: hold at 1.5 h, safe at last + 3 h = 3 h + τ (inside period 3)
    let mut modes = Vec::new();
    for k in 1..=4u64 {
        let t = k as f64 * H;
        if let Some(m) = p.check_timeout(t).expect("t") {
            modes.push((k, m));
        }
        let (_, s) = p.sample(k, t).expect("s");
        close(&s[..2], &x, 1e-9);
        x = if k == 3 {
            r.step(x, 0.7, 1.0)
        } else {
            r.step(x, 1.0, 1.0)
        };
        if k < 3 {
            assert_eq!(p.applied_input(), 1.0, "holding the last input");
        }
    }
    assert_eq!(
        modes,
        vec![(2, ActuatorMode::Hold), (4, ActuatorMode::Safe)]
    );
    assert_eq!(p.applied_input(), 0.7);
    // sample 4 was taken after the switch at 3h + τ: exact split propagation
    // a restarted controller counts from 0 again: its first command is held
    // (one frame could be random or replayed), the second in order resumes
    let out = p
        .on_command(&cmd(0, 4, -0.5), 4.0 * H + 0.001, 0.001)
        .expect("c");
    assert_eq!(out, CommandOutcome::Held);
    assert_eq!(p.mode(), ActuatorMode::Safe);
    assert_eq!(p.applied_input(), 0.7, "a held command is not applied");
    p.sample(5, 5.0 * H).expect("s");
    let out = p
        .on_command(&cmd(1, 5, -0.5), 5.0 * H + 0.001, 0.001)
        .expect("c");
    assert!(
        matches!(
            out,
            CommandOutcome::Applied {
                recovered: true,
                ..
            }
        ),
        "{out:?}"
    );
    assert_eq!(p.mode(), ActuatorMode::Running);
    let s = p.stats();
    assert_eq!((s.hold_entries, s.safe_entries, s.recoveries), (1, 1, 1));
    assert_eq!(s.commands_unconfirmed, 1);
}

#[test]
fn trace_rows_use_the_simulator_columns_and_read_back() {
    let mut p =
        PlantCore::new(&cfg("[reference]\nkind = \"step\"\nvalue = 1.0"), None).expect("plant");
    let mut rows = Vec::new();
    for k in 0..5u64 {
        let (done, _) = p.sample(k, k as f64 * H).expect("s");
        rows.extend(done);
        if k != 2 {
            p.on_command(
                &cmd(k as u8, k, 0.1 * k as f32),
                k as f64 * H + 0.002,
                0.002,
            )
            .expect("c");
        }
    }
    rows.extend(p.close_row());
    assert_eq!(rows.len(), 5);
    let mut buf = Vec::new();
    {
        let mut w = TraceWriter::new(&mut buf, 2).expect("w");
        for r in &rows {
            w.write(r).expect("row");
        }
    }
    let text = String::from_utf8(buf).expect("utf8");
    assert_eq!(text.lines().next().expect("header"), columns(2).join(","));
    let (n, back) = read_trace(text.as_bytes()).expect("read");
    assert_eq!(n, 2);
    assert_eq!(back.len(), 5);
    assert!(back[2].lost_ca && !back[3].lost_ca);
    assert_eq!(back[0].r, 1.0);
    assert!((back[0].e - (1.0 - back[0].y)).abs() < 1e-15);
    assert!(
        back[1].s.is_nan() && back[1].tau_sc.is_nan(),
        "the plant does not know s or tau_sc"
    );
    assert_eq!(back[4].tau_ca, 0.002);
}
