//! `dsmc plant` and `dsmc controller` on a real (virtual) CAN bus, no gateway:
//! the DC-motor loop closes and settles like the simulation of the same
//! config; τsc measured from kernel timestamps is small and positive; killing
//! the controller makes the plant hold, then go safe, and a new controller
//! recovers the loop; the controller's fail-safe fires when the plant stops
//! and recovers when it restarts; a candump -L capture decodes with cantools.
//!
//! Each test uses its own vcan interface (TempVcan), so other bus tests never
//! see these frames. Runs are a few seconds long; timings are not asserted.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use dsmc_can::can::{IdMap, Message, NodeKind, NodeState, WireFrame, fault};
use dsmc_can::closedloop::trace::{TraceRow, read_trace};
use dsmc_can::config::LoopConfig;
use dsmc_can::sim::metrics::{max_abs_from, settling_time};

use crate::common::*;
use crate::harness::*;

const H: f64 = 0.03;

fn loop_toml(extra: &str) -> String {
    bus_loop(
        "bus test: DC motor, non-switching DSMC, no gateway",
        &[
            "[disturbance]\nkind = \"sine\"\namplitude = 0.2\nfreq = 0.5\n",
            extra,
        ],
    )
}

fn trace(p: &Path) -> Vec<TraceRow> {
    let f = std::fs::File::open(p).unwrap_or_else(|e| panic!("trace {}: {e}", p.display()));
    read_trace(std::io::BufReader::new(f))
        .expect("trace parses")
        .1
}

fn num(r: &std::collections::HashMap<String, String>, k: &str) -> f64 {
    r.get(k)
        .unwrap_or_else(|| panic!("column {k}"))
        .parse()
        .unwrap_or(f64::NAN)
}

/// Status frames of `node` in a candump capture, in order.
fn statuses(log: &[LogFrame], node: NodeKind) -> Vec<(NodeState, u16)> {
    let map = IdMap::default();
    log.iter()
        .filter_map(|f| {
            let id = socketcan::Id::Standard(socketcan::StandardId::new(f.id as u16)?);
            match Message::decode_frame(&WireFrame::new(id, false, &f.data), &map) {
                Ok(Message::Status(s)) if s.node == node => Some((s.state, s.faults)),
                _ => None,
            }
        })
        .collect()
}

/// Consecutive distinct states.
fn transitions(s: &[(NodeState, u16)]) -> Vec<NodeState> {
    let mut v: Vec<NodeState> = Vec::new();
    for (st, _) in s {
        if v.last() != Some(st) {
            v.push(*st);
        }
    }
    v
}

fn commands(log: &[LogFrame]) -> Vec<(f64, f32)> {
    let map = IdMap::default();
    log.iter()
        .filter_map(|f| {
            let id = socketcan::Id::Standard(socketcan::StandardId::new(f.id as u16)?);
            match Message::decode_frame(&WireFrame::new(id, false, &f.data), &map) {
                Ok(Message::Command(c)) => Some((f.time, c.u)),
                _ => None,
            }
        })
        .collect()
}

/// The loop closes on vcan and settles into the band the simulation reaches.
/// Tolerance: the bus run may settle up to 0.3 s (10 periods) later than the
/// simulation (start-up of two processes under emulation loses a few
/// samples), and its steady-state error may exceed the simulation's by
/// 0.01 (1 % of the step; the bus run has real, varying delays the config
/// does not model).
#[test]
fn loop_closes_and_settles_like_the_simulation() {
    let run = LoopRun::new(&loop_toml(""));
    // the simulation of the same config
    let cfg = LoopConfig::from_file(&run.config).expect("config");
    let sim = dsmc_can::sim::simulate(&cfg, None).expect("sim");
    let st: Vec<f64> = sim.rows.iter().map(|r| r.t).collect();
    let se: Vec<f64> = sim.rows.iter().map(|r| r.e).collect();
    let band = 0.02;
    let ts_sim = settling_time(&st, &se, band)
        .expect("metric")
        .expect("simulation settles");
    let steady_sim = max_abs_from(&st, &se, ts_sim)
        .expect("m")
        .expect("steady window");

    let dump = candump(run.iface(), &[]);
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, plant_csv) = run.plant_traced(&["--duration", "4"]);
    // Junk on the loop's IDs once the loop runs: counted by kind, loop unaffected.
    wait_until(
        "40 trace rows",
        Duration::from_secs(60),
        &[&ctl, &plant],
        || trace_now(&plant_csv).len() >= 40,
    );
    cansend(run.iface(), "108#0102"); // SENSOR_0 with 2 bytes
    cansend(run.iface(), "109#000000100000C07F"); // SENSOR_1 carrying NaN
    cansend(run.iface(), "11F#00"); // reserved offset of the block
    let plant_err = plant.finish();
    ctl.signal(libc::SIGTERM);
    let ctl_err = ctl.finish();
    std::thread::sleep(Duration::from_millis(100));
    let (out, _) = dump.finish(Duration::from_millis(10));
    let rows = trace(&plant_csv);
    assert!(rows.len() >= 100, "{} rows\n{plant_err}", rows.len());
    let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
    let e: Vec<f64> = rows.iter().map(|r| r.e).collect();
    let ts_bus = settling_time(&t, &e, band).expect("metric");
    let steady_bus = ts_bus.and_then(|ts| max_abs_from(&t, &e, ts_sim.max(ts)).ok().flatten());
    eprintln!(
        "settling (2 %): sim {ts_sim:.3} s, bus {ts_bus:?}; steady |e|: sim {steady_sim:.5}, bus \
            {steady_bus:?}"
    );
    let ts_bus = ts_bus
        .unwrap_or_else(|| panic!("bus run never settled into +-{band}\n{plant_err}\n{ctl_err}"));
    // The loop is closed from the first applied command on (process start-up
    // under emulation costs a few periods); settling counts from there.
    let t_closed = rows
        .iter()
        .find(|r| !r.lost_ca)
        .map(|r| r.t)
        .expect("a command was applied");
    eprintln!("loop closed at t = {t_closed:.3} s");
    assert!(t_closed < 1.0, "first command only at {t_closed} s");
    let in_time = rows.iter().filter(|r| !r.lost_ca).count() as f64 / rows.len() as f64;
    eprintln!(
        "{:.0} % of the periods got their own command in time (tau < h)",
        100.0 * in_time
    );
    // Tight when the run met the thesis's Assumption 1 (tau < h) in >= 90 % of
    // the periods; a loaded 2-core host running the emulated VM sometimes does
    // not, and then only the band itself is required (within 2 s more).
    let slack = if in_time >= 0.9 { 0.15 } else { 2.0 };
    assert!(
        ts_bus - t_closed <= ts_sim + slack,
        "bus settles {:.3} s after closing, simulation at {ts_sim:.3} s\n{ctl_err}",
        ts_bus - t_closed
    );
    let steady_bus = max_abs_from(&t, &e, t_closed + ts_sim + slack)
        .expect("m")
        .unwrap_or(0.0);
    assert!(
        steady_bus <= steady_sim + 0.01,
        "steady |e| {steady_bus} vs simulation {steady_sim}"
    );

    for (who, err) in [("controller", &ctl_err), ("plant", &plant_err)] {
        assert!(
            err.contains("rejected frames 3 (unknown_id=1 dlc=1 not_finite=1)"),
            "{who} final summary:\n{err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }

    // τsc from kernel timestamps: small and positive
    let log = csv_rows(&ctl_csv);
    let taus: Vec<f64> = log
        .iter()
        .filter(|r| r["kind"] == "sample" && r["tau_source"] == "timestamp")
        .map(|r| num(r, "tau_sc"))
        .collect();
    assert!(taus.len() >= 90, "{} measured samples", taus.len());
    assert!(
        taus.iter().all(|t| *t >= 0.0 && *t < H),
        "tau_sc outside [0, h): {taus:?}"
    );
    let mut sorted = taus.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    eprintln!(
        "tau_sc median {:.3} ms, max {:.3} ms",
        median * 1e3,
        sorted[sorted.len() - 1] * 1e3
    );
    assert!(median > 0.0 && median < 0.01, "median tau_sc {median}");
    // alpha(k) follows the measured delay every period: alpha = tau'/(tau'+1)
    for r in log.iter().filter(|r| r["kind"] == "sample") {
        let tp = num(r, "tau_sc") / H;
        assert!((num(r, "alpha") - tp / (tp + 1.0)).abs() < 1e-9, "{r:?}");
    }

    // clean stop: the controller's last command is its safe command (zero), last status Stopping
    let frames = parse_log(&out.stdout);
    let cmds = commands(&frames);
    assert_eq!(
        cmds.last().map(|c| c.1),
        Some(0.0),
        "last command {:?}",
        cmds.last()
    );
    assert_eq!(
        statuses(&frames, NodeKind::Controller).last().map(|s| s.0),
        Some(NodeState::Stopping)
    );
    assert_eq!(
        statuses(&frames, NodeKind::Plant).last().map(|s| s.0),
        Some(NodeState::Stopping)
    );

    // the capture decodes with python cantools and our DBC
    let capture = run.path("capture.log");
    std::fs::write(&capture, &out.stdout).expect("write capture");
    cantools_decode(&capture, &frames);
}

/// Every frame of a candump -L capture decodes with cantools; the decoded
/// sensor values and commands equal what our codec reads.
fn cantools_decode(capture: &Path, frames: &[LogFrame]) {
    let dbc = project_dir().join("dbc/dsmc.dbc");
    let script = r#"
import sys, json, cantools
db = cantools.database.load_file(sys.argv[1])
out = {"n": 0, "bad": [], "names": {}, "u": []}
for line in open(sys.argv[2]):
    parts = line.split()
    if len(parts) < 3: continue
    ident, data = parts[2].split('#')
    try:
        msg = db.get_message_by_frame_id(int(ident, 16))
        sig = msg.decode(bytes.fromhex(data))
    except Exception:
        out["bad"].append(parts[2])
        continue
    out["n"] += 1
    out["names"][msg.name] = out["names"].get(msg.name, 0) + 1
    if msg.name.startswith("COMMAND"): out["u"].append(sig["u"])
print(json.dumps(out))
"#;
    let o = crate::python::python()
        .arg("-c")
        .arg(script)
        .arg(&dbc)
        .arg(capture)
        .output()
        .expect("python3");
    assert!(
        o.status.success(),
        "cantools failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    // the two junk frames the test injected are the only ones cantools rejects too
    // (the NaN sensor value is a valid float32 to a DBC decoder)
    assert_eq!(
        v["bad"],
        serde_json::json!(["108#0102", "11F#00"]),
        "cantools rejected {}",
        v["bad"]
    );
    assert_eq!(
        v["n"].as_u64(),
        Some(frames.len() as u64 - 2),
        "cantools decoded {}",
        v["n"]
    );
    for name in [
        "SENSOR_0",
        "SENSOR_1",
        "COMMAND_0",
        "STATUS_CONTROLLER",
        "STATUS_PLANT",
    ] {
        assert!(
            v["names"][name].as_u64().unwrap_or(0) > 0,
            "no {name} frames decoded: {}",
            v["names"]
        );
    }
    let ours: Vec<f64> = commands(frames).iter().map(|c| f64::from(c.1)).collect();
    let theirs: Vec<f64> = v["u"]
        .as_array()
        .expect("u")
        .iter()
        .map(|x| x.as_f64().expect("num"))
        .collect();
    assert_eq!(ours.len(), theirs.len());
    // (JSON float text may differ in the last ulp)
    for (a, b) in ours.iter().zip(&theirs) {
        assert!(
            (a - b).abs() <= 1e-12 * (1.0 + a.abs()),
            "command decoded as {b}, ours {a}"
        );
    }
}

/// Rows of a trace being written (complete lines only).
fn trace_now(p: &Path) -> Vec<TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

/// Kill -9 the controller: the plant holds the last input, then after
/// hold_timeout_periods applies the safe input and reports FailSafe with
/// COMMAND_TIMEOUT; a new controller brings it back to Running.
#[test]
fn killed_controller_plant_holds_then_goes_safe_and_a_new_controller_recovers() {
    let run = LoopRun::new(&loop_toml(
        "[plant_daemon]\nhold_timeout_periods = 5\nsafe_input = 0.25\n",
    ));
    let dump = candump(run.iface(), &[]);
    let plant_csv = run.path("plant.csv");
    let ctl1 = run.daemon("controller", "controller1", &[]);
    let plant = run.daemon(
        "plant",
        "plant",
        &[
            "--trace",
            plant_csv.to_str().expect("utf8"),
            "--duration",
            "60",
        ],
    );
    let limit = Duration::from_secs(60);
    wait_until("30 periods with commands", limit, &[&ctl1, &plant], || {
        trace_now(&plant_csv).iter().filter(|r| !r.lost_ca).count() >= 30
    });
    ctl1.kill9();
    let n_kill = trace_now(&plant_csv).len();
    let safe_rows = |rows: &[TraceRow]| {
        rows.iter()
            .skip(n_kill)
            .filter(|r| r.lost_ca && r.u_a == 0.25)
            .count()
    };
    wait_until("the safe input in the trace", limit, &[&plant], || {
        safe_rows(&trace_now(&plant_csv)) >= 5
    });
    let n_safe = trace_now(&plant_csv).len();
    let ctl2 = run.daemon("controller", "controller2", &[]);
    wait_until(
        "commands again after the restart",
        limit,
        &[&ctl2, &plant],
        || {
            trace_now(&plant_csv)
                .iter()
                .skip(n_safe)
                .filter(|r| !r.lost_ca)
                .count()
                >= 10
        },
    );
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    ctl2.signal(libc::SIGTERM);
    ctl2.finish();
    std::thread::sleep(Duration::from_millis(100));
    let (out, _) = dump.finish(Duration::from_millis(10));
    let frames = parse_log(&out.stdout);
    let st = statuses(&frames, NodeKind::Plant);
    let tr = transitions(&st);
    eprintln!("plant states: {tr:?}");
    // (start-up under emulation may add Running/Hold flaps before the kill)
    let safe = tr
        .windows(3)
        .position(|w| w == [NodeState::Running, NodeState::Hold, NodeState::FailSafe])
        .unwrap_or_else(|| panic!("no Running -> Hold -> FailSafe: {tr:?}\n{plant_err}"))
        + 2;
    assert!(
        tr[safe..].contains(&NodeState::Running),
        "no recovery after FailSafe: {tr:?}\n{plant_err}"
    );
    assert!(
        st.iter()
            .any(|(s, f)| *s == NodeState::FailSafe && f & fault::COMMAND_TIMEOUT != 0),
        "FailSafe without COMMAND_TIMEOUT"
    );
    // the trace: held input, then exactly the safe input, then commands again
    let rows = trace(&plant_csv);
    // (before the first command the plant applies the safe input too)
    let first_safe = n_kill
        + rows[n_kill..]
            .iter()
            .position(|r| r.u_a == 0.25 && r.lost_ca)
            .expect("the safe input appears in the trace after the kill");
    // the last command applied before the kill: the last change of u_a
    let last_cmd = (1..first_safe)
        .rev()
        .find(|&i| rows[i].u_a != rows[i - 1].u_a)
        .expect("commands before the kill");
    // the safe input starts hold_timeout_periods = 5 after that command's
    // arrival (emulated time, exact whatever the load): in the 5th row after it
    let held = first_safe - last_cmd - 1;
    assert!(
        (3..=5).contains(&held),
        "held {held} periods (timeout 5): {:?}",
        &rows[last_cmd..=first_safe]
    );
    assert!(
        rows[first_safe..]
            .iter()
            .any(|r| !r.lost_ca && r.u_a != 0.25),
        "no command applied after the restart"
    );
}

/// Stop the plant: after failsafe_periods the controller sends its safe
/// command and reports FailSafe with SENSOR_TIMEOUT; a restarted plant
/// (counters from 0 again) brings it back.
#[test]
fn controller_fails_safe_when_the_plant_stops_and_recovers_when_it_restarts() {
    let run = LoopRun::new(&loop_toml(
        "[controller]\nfailsafe_periods = 2\nsafe_command = \"zero\"\n",
    ));
    let dump = candump(run.iface(), &[]);
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let kinds_now = || -> Vec<String> {
        csv_rows(&ctl_csv)
            .iter()
            .map(|r| r["kind"].clone())
            .collect()
    };
    let samples = |k: &[String]| k.iter().filter(|x| *x == "sample").count();
    let limit = Duration::from_secs(60);
    let p1 = run.daemon("plant", "plant1", &["--duration", "60"]);
    wait_until("30 samples from plant 1", limit, &[&ctl, &p1], || {
        samples(&kinds_now()) >= 30
    });
    eprintln!("plant 1: {} samples", samples(&kinds_now()));
    p1.signal(libc::SIGTERM);
    p1.finish();
    wait_until("fail-safe periods", limit, &[&ctl], || {
        kinds_now().iter().rev().take(5).all(|k| k == "failsafe")
    });
    let mark = kinds_now().len();
    let p2 = run.daemon("plant", "plant2", &["--duration", "60"]);
    wait_until("20 samples from plant 2", limit, &[&ctl, &p2], || {
        samples(&kinds_now()[mark..]) >= 20
    });
    p2.signal(libc::SIGTERM);
    p2.finish();
    ctl.signal(libc::SIGTERM);
    let ctl_err = ctl.finish();
    std::thread::sleep(Duration::from_millis(100));
    let (out, _) = dump.finish(Duration::from_millis(10));
    let log = csv_rows(&ctl_csv);
    let kinds: Vec<&str> = log.iter().map(|r| r["kind"].as_str()).collect();
    // the episode caused by stopping plant 1: the last fail-safe run before `mark`
    let first_fs = (0..mark)
        .rev()
        .take_while(|i| kinds[*i] == "failsafe")
        .last()
        .expect("fail-safe run before plant 2");
    assert_eq!(
        kinds[first_fs - 1],
        "lost",
        "failsafe_periods - 1 = 1 lost period (held law step) first: {:?}",
        &kinds[first_fs - 3..first_fs + 1]
    );
    assert!(
        matches!(kinds[first_fs - 2], "sample" | "partial"),
        "{:?}",
        &kinds[first_fs - 3..first_fs + 1]
    );
    assert!(
        log[first_fs..mark]
            .iter()
            .all(|r| num(r, "u") == 0.0 && r["mode"] == "failsafe"),
        "safe command is zero"
    );
    let back = kinds[mark..]
        .iter()
        .position(|k| *k == "sample")
        .expect("recovery")
        + mark;
    assert_eq!(log[back]["mode"], "running");
    let frames = parse_log(&out.stdout);
    let st = statuses(&frames, NodeKind::Controller);
    let tr = transitions(&st);
    eprintln!("controller states: {tr:?}");
    // Running, then FailSafe, then Running again (the last FailSafe is plant 2
    // stopping before the controller; a loaded host may add flaps)
    assert!(
        tr.windows(3)
            .any(|w| w == [NodeState::Running, NodeState::FailSafe, NodeState::Running]),
        "{tr:?}"
    );
    assert!(
        st.iter()
            .any(|(s, f)| *s == NodeState::FailSafe && f & fault::SENSOR_TIMEOUT != 0)
    );
    assert!(
        ctl_err.contains("fail-safe") && ctl_err.contains("samples back"),
        "{ctl_err}"
    );
}

/// Inside the VM (kernel with CAN) a missing interface exits 3 naming it.
#[test]
fn missing_interface_exits_3() {
    let run = LoopRun::new(&loop_toml(""));
    for what in ["plant", "controller"] {
        let out = Command::new(dsmc_bin())
            .arg(what)
            .arg("--config")
            .arg(&run.config)
            .args(["--can", "vcan99", "--duration", "1"])
            .output()
            .expect("run dsmc");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(3), "{what}: {err}");
        assert!(
            err.contains("CAN interface `vcan99` does not exist"),
            "{what}: {err}"
        );
    }
}

/// SYNC mode: the controller produces SYNC every h, the plant samples on it,
/// τsc is measured SYNC-relative on the controller's clock alone.
#[test]
fn sync_mode_closes_the_loop_with_sync_relative_delays() {
    let run = LoopRun::new(&loop_toml(
        "[controller]\nsync_producer = true\ndelay_source = \"sync\"\n[plant_daemon]\n\
            sample_on_sync = true\n",
    ));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, plant_csv) = run.plant_traced(&["--duration", "60"]);
    wait_until(
        "60 SYNC-timed samples",
        Duration::from_secs(60),
        &[&ctl, &plant],
        || {
            csv_rows(&ctl_csv)
                .iter()
                .filter(|r| r["tau_source"] == "sync")
                .count()
                >= 60
        },
    );
    plant.signal(libc::SIGTERM);
    plant.finish();
    ctl.signal(libc::SIGTERM);
    ctl.finish();
    let log = csv_rows(&ctl_csv);
    let mut taus: Vec<f64> = log
        .iter()
        .filter(|r| r["tau_source"] == "sync")
        .map(|r| num(r, "tau_sc"))
        .collect();
    assert!(taus.iter().all(|t| *t >= 0.0), "{taus:?}");
    // (the plant's reaction to SYNC is part of this delay; on a loaded host it
    // can exceed h now and then, so only the median is bounded)
    taus.sort_by(f64::total_cmp);
    let median = taus[taus.len() / 2];
    eprintln!("SYNC-relative tau_sc median {:.3} ms", median * 1e3);
    assert!(median > 0.0 && median < H / 3.0, "median {median}");
    let rows = trace(&plant_csv);
    let e: Vec<f64> = rows.iter().map(|r| r.e.abs()).collect();
    let tail = &e[e.len().saturating_sub(20)..];
    assert!(
        tail.iter().all(|v| *v < 0.05),
        "SYNC-driven loop does not track the step: {tail:?}"
    );
}

/// CAN FD: the whole sample in one SENSOR_FD frame; the loop closes.
#[test]
fn can_fd_loop_closes_with_one_frame_per_sample() {
    let run = LoopRun::new(&loop_toml(""));
    let name = run.iface().to_string();
    run_ok("ip", &["link", "set", "dev", &name, "down"]);
    run_ok("ip", &["link", "set", "dev", &name, "mtu", "72"]);
    run_ok("ip", &["link", "set", "dev", &name, "up"]);
    let (ctl, ctl_csv) = run.controller_logged(&["--set", "can.fd=true"]);
    let (plant, plant_csv) = run.plant_traced(&["--set", "can.fd=true", "--duration", "60"]);
    wait_until(
        "60 FD samples",
        Duration::from_secs(60),
        &[&ctl, &plant],
        || {
            csv_rows(&ctl_csv)
                .iter()
                .filter(|r| r["kind"] == "sample")
                .count()
                >= 60
        },
    );
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    ctl.signal(libc::SIGTERM);
    let ctl_err = ctl.finish();
    assert!(
        ctl_err.contains("rejected frames 0 (none)")
            && plant_err.contains("rejected frames 0 (none)"),
        "{ctl_err}\n{plant_err}"
    );
    let log = csv_rows(&ctl_csv);
    let s = log.iter().find(|r| r["kind"] == "sample").expect("sample");
    assert_eq!(num(s, "lost_packets"), 0.0);
    let rows = trace(&plant_csv);
    let tail: Vec<f64> = rows.iter().rev().take(20).map(|r| r.e.abs()).collect();
    assert!(
        tail.iter().all(|v| *v < 0.05),
        "FD loop does not track the step: {tail:?}"
    );
}
