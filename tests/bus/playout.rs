//! The plant's playout buffer on a real (virtual) CAN bus (issue 17 item 12):
//! with `[playout] tau_max`, `dsmc plant` applies each command at exactly
//! k h + τ_max of the sample k it answers, whatever its RX instant. Checked
//! from the plant's trace alone, by behaviour: every pair of consecutive rows
//! obeys the recursion of the constant delay τ_max,
//! x(k+1) = F x(k) + G0(τ_max) u_a(k) + G1(τ_max) u_a(k−1),
//! while the recursion of the delays the commands really had (a few ms on
//! vcan) does not hold. No time is asserted: a command later than τ_max is a
//! hold, which the recursion covers too.

use std::path::Path;
use std::time::Duration;

use dsmc_can::closedloop::trace::{TraceRow, read_trace};
use dsmc_can::control::discretize::{c2d, split_input};
use dsmc_can::control::model::Preset;
use nalgebra::DVector;

use crate::harness::*;

const H: f64 = 0.03;
const TAU_MAX: f64 = 0.02;

fn trace(p: &Path) -> Vec<TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

/// A period whose input changed without a command: the hold timeout put the
/// actuator in its safe state (an instant of its own, not k h + τ_max). A
/// loaded VM delays commands past τ_max now and then, so this happens.
fn safe_entry(rows: &[TraceRow], i: usize) -> bool {
    i > 0 && rows[i].lost_ca && rows[i].u_a != rows[i - 1].u_a
}

/// Largest deviation of consecutive trace rows from the recursion of delay
/// `tau`, relative to the state's size; and the number of pairs checked
/// (pairs around a safe entry are not: the input switched at another instant).
fn recursion_error(rows: &[TraceRow], tau: f64) -> (f64, usize) {
    let sys = Preset::DcMotor.state_space();
    let d = c2d(&sys, H).expect("c2d");
    let s = split_input(&sys, H, tau).expect("split");
    let (mut worst, mut pairs) = (0.0f64, 0);
    for (i, w) in rows.windows(3).enumerate() {
        let (prev, now, next) = (&w[0], &w[1], &w[2]);
        if now.k != prev.k + 1 || next.k != now.k + 1 {
            continue; // a skipped sample: no pair
        }
        if safe_entry(rows, i + 1) || safe_entry(rows, i + 2) {
            continue;
        }
        let x = DVector::from_column_slice(&now.x[..2]);
        let want = &d.f * &x + &s.g0 * now.u_a + &s.g1 * prev.u_a;
        let got = DVector::from_column_slice(&next.x[..2]);
        let dev = (want - got).amax() / (1.0 + x.amax());
        if dev > 1e-9 && tau == TAU_MAX {
            eprintln!(
                "k = {}: deviation {dev:e}; rows {prev:?}\n{now:?}\n{next:?}",
                now.k
            );
        }
        worst = worst.max(dev);
        pairs += 1;
    }
    (worst, pairs)
}

#[test]
fn plant_applies_each_command_at_k_h_plus_tau_max() {
    let run = LoopRun::new(&bus_loop(
        "bus test: DC motor, playout buffer tau_max = 20 ms",
        &["[playout]\ntau_max = 0.02\n"],
    ));
    let ctl = run.daemon("controller", "controller", &[]);
    let (plant, plant_csv) = run.plant_traced(&["--duration", "60"]);
    wait_until(
        "60 rows with an applied command",
        Duration::from_secs(90),
        &[&ctl, &plant],
        || trace(&plant_csv).iter().filter(|r| !r.lost_ca).count() >= 60,
    );
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    ctl.signal(libc::SIGTERM);
    let ctl_err = ctl.finish();
    let rows = trace(&plant_csv);
    let applied = rows.iter().filter(|r| !r.lost_ca).count();
    assert!(applied >= 60, "{applied} applied\n{plant_err}\n{ctl_err}");
    // the loop moved: the transient is in the trace
    let moved = rows.iter().map(|r| r.u_a.abs()).fold(0.0, f64::max);
    assert!(moved > 0.1, "the input never moved: {moved}");
    let (err_max, pairs) = recursion_error(&rows, TAU_MAX);
    eprintln!("recursion with tau_max: {err_max:e} over {pairs} pairs; {applied} commands applied");
    assert!(pairs >= 60, "{pairs} pairs");
    assert!(
        err_max < 1e-9,
        "the trace does not follow the constant delay tau_max: {err_max:e}\n{plant_err}"
    );
    // the delays the commands really had on vcan (well below tau_max) do not fit
    let (err_real, _) = recursion_error(&rows, 0.002);
    assert!(
        err_real > 1e3 * err_max.max(1e-13),
        "the check cannot tell tau_max from 2 ms: {err_real:e} vs {err_max:e}"
    );
    // the stop summary counts the commands held for their instant
    let line = plant_err
        .lines()
        .find(|l| l.contains("playout at k h + 0.020000 s"))
        .unwrap_or_else(|| panic!("no playout summary\n{plant_err}"));
    assert!(line.contains("commands buffered"), "{line}");
    assert!(!plant_err.contains("panicked") && !ctl_err.contains("panicked"));
}

/// The whole loop under playout, as `dsmc demo` runs it (plant, gateway with
/// 6.4 ms each way, controller) against `dsmc sim` of the same config: the
/// controller compensates the fixed split of τ_max, the plant applies at
/// k h + τ_max, and the simulation does both, so the runs settle alike.
#[test]
fn playout_loop_over_the_gateway_settles_like_the_simulation() {
    let _g = crate::e2e::lock();
    let (a, b) = (
        crate::common::TempVcan::new(),
        crate::common::TempVcan::new(),
    );
    let tmp = tempfile::tempdir().unwrap();
    let mut o = dsmc_can::demo::DemoOptions::new(tmp.path(), crate::common::dsmc_bin());
    o.seconds = Some(3.0);
    o.no_plots = true;
    o.rt = true;
    o.set = vec![
        format!("gateway.a={:?}", a.name),
        format!("gateway.b={:?}", b.name),
        "playout={tau_max=0.025}".into(),
    ];
    let r = dsmc_can::demo::run(&o).unwrap_or_else(|e| panic!("dsmc demo failed: {e:#}"));
    crate::e2e::assert_settles_like_the_simulation(&r);
    let plant_log = std::fs::read_to_string(&r.files.logs[0]).unwrap_or_default();
    assert!(
        plant_log.contains("playout at k h + 0.025000 s"),
        "the plant did not run the playout buffer:\n{plant_log}"
    );
}
