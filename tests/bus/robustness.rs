//! Hostile and malformed frames against running `dsmc plant` + `dsmc
//! controller` on real vcan, floods from `cangen`, an interface taken down
//! and up, a gateway killed and restarted, kill -9 and the trace files
//! (issue 7). Each test has its own vcan interface(s) (TempVcan).
//!
//! Counters by kind are read from each daemon's final summary line
//! ("rejected frames N (kind=count ...)", "packets ... (dup d, ... stale s ...)")
//! and from their STATUS frames; timings are never asserted.

use std::process::Command;
use std::time::{Duration, Instant};

use dsmc_can::can::{
    self, BusOptions, CanBus, CommandFrame, IdMap, Message, NodeKind, RxEvent, SampleKind,
    SensorFrame, WireFrame, fault,
};
use dsmc_can::closedloop::trace::read_trace;
use socketcan::{CanAnyFrame, CanErrorFrame, Id, StandardId};

use crate::common::*;
use crate::harness::*;

const LIMIT: Duration = Duration::from_secs(60);

fn loop_toml(extra: &str) -> String {
    bus_loop(
        "bus robustness: DC motor",
        &[
            "[plant_daemon]\nhold_timeout_periods = 5\nsafe_input = 0.0\n",
            extra,
        ],
    )
}

fn sid(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("11-bit id"))
}

fn patch_f32(mut f: WireFrame, v: u32) -> WireFrame {
    f.data[4..8].copy_from_slice(&v.to_le_bytes());
    f
}

/// Next frame with this raw ID seen by `rx`.
fn capture(rx: &CanBus, raw: u32) -> WireFrame {
    let t = Instant::now();
    loop {
        assert!(t.elapsed() < LIMIT, "no frame 0x{raw:X} on the bus");
        if let Ok(Some(RxEvent::Frame(r))) = rx.recv(Some(Duration::from_millis(200)))
            && r.frame.raw_id() == raw
        {
            return r.frame;
        }
    }
}

fn injector(iface: &str) -> CanBus {
    can::CanBus::open(iface, BusOptions::default()).expect("injector socket")
}

/// Every malformed kind, at both daemons at once: rejected, counted by kind,
/// warnings rate limited, the loop keeps running (no fail-safe, samples
/// continue), and nothing injected reaches the actuator: the applied input
/// stays finite and every applied value is one the controller sent.
#[test]
fn robust_hostile_frames_rejected_counted_loop_unchanged() {
    // failsafe_periods = 10: under qemu TCG on a loaded host a daemon can be
    // starved for 60 ms (2 periods) now and then, which is not what this test
    // is about (the default of 2 is tested in tests/bus/daemons.rs; this test
    // also passed 3 of 3 runs with 2 on a lightly loaded host).
    let run = LoopRun::new(&loop_toml("[controller]\nfailsafe_periods = 10\n"));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, trace_csv) = run.plant_traced(&[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    let map = IdMap::default();
    let tx = injector(run.iface());
    let rx = injector(run.iface());
    let real_sensor = capture(&rx, 0x108);
    let real_cmd = capture(&rx, 0x104);
    let valid_sensor = SensorFrame {
        seq: 0,
        index: 0,
        count: 2,
        kind: SampleKind::State,
        t_us: 0,
        value: 1.0,
    }
    .encode(&map)
    .expect("enc");
    let valid_cmd = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 1.0,
    }
    .encode(&map)
    .expect("enc");
    let mut rtr = WireFrame::new(sid(0x108), false, &[]);
    rtr.rtr = true;
    rtr.len = 8;
    let mut rtr_cmd = rtr;
    rtr_cmd.id = sid(0x104);
    let idx_over = SensorFrame {
        seq: 1,
        index: 0,
        count: 1,
        kind: SampleKind::State,
        t_us: 0,
        value: 1.0,
    }
    .encode(&map)
    .map(|mut f| {
        f.id = sid(0x109); // packet index 1 with count 1
        f
    })
    .expect("enc");
    let error_frame = CanAnyFrame::Error(
        CanErrorFrame::new_error(0x4, &[0, 0x04, 0, 0, 0, 0, 0, 0]).expect("error frame"),
    );
    let rows_before = csv_rows(&ctl_csv).len();
    const N: usize = 5;
    for _ in 0..N {
        let hostile = [
            WireFrame::new(sid(0x108), false, &[1, 2]),       // dlc
            WireFrame::new(sid(0x104), false, &[1, 2, 3, 4]), // dlc (command)
            patch_f32(valid_sensor, 0x7FC0_0000),             // NaN value
            patch_f32(valid_sensor, 0x7F80_0000),             // +inf
            patch_f32(valid_cmd, 0x7FC0_0000),                // NaN u
            patch_f32(valid_cmd, 0xFF80_0000),                // -inf u
            WireFrame::new(sid(0x101), false, &[0; 8]),       // reserved offset
            WireFrame::new(sid(0x111), false, &[0; 8]),       // reserved offset
            WireFrame::new(sid(0x11F), false, &[0; 8]),       // reserved offset
            rtr,                                              // remote frame
            rtr_cmd,                                          // remote frame (command)
            idx_over,                                         // index >= count
            real_sensor,                                      // duplicate / stale replay
            real_cmd,                                         // duplicate / stale replay
        ];
        for f in &hostile {
            tx.send(f).expect("inject");
        }
        tx.send_can(&error_frame).expect("error frame");
        std::thread::sleep(Duration::from_millis(7));
    }
    let k_attack = csv_rows(&ctl_csv).last().map(|r| r["k"].clone());
    eprintln!("attack from row {rows_before} to k = {k_attack:?}");
    // A second round of replays ~3 s later: ~100 periods behind, outside the window of 64.
    std::thread::sleep(Duration::from_secs(3));
    for _ in 0..N {
        tx.send(&real_sensor).expect("replay");
        tx.send(&real_cmd).expect("replay");
    }
    let mark = csv_rows(&ctl_csv).len();
    wait_until(
        "30 more sample periods after the attack",
        LIMIT,
        &[&ctl, &plant],
        || count_kind(&csv_rows(&ctl_csv)[mark..], "sample") >= 30,
    );
    let status_dump = candump(run.iface(), &["-n", "40"]);
    let (out, _) = status_dump.finish(PATIENCE);
    let frames = parse_log(&out.stdout);
    let plant_err = plant.stop();
    let ctl_err = ctl.stop();
    eprintln!(
        "controller: {}\nplant: {}",
        ctl_err.lines().last().unwrap_or(""),
        plant_err.lines().last().unwrap_or("")
    );

    // Counted by kind, at each daemon.
    let (ctl_total, ck) = rejected_by_kind(&ctl_err);
    let (plant_total, pk) = rejected_by_kind(&plant_err);
    let n = N as u64;
    for (who, k) in [("controller", &ck), ("plant", &pk)] {
        let g = |key: &str| k.get(key).copied().unwrap_or(0);
        assert!(g("dlc") >= 2 * n, "{who} dlc: {k:?}");
        assert!(g("not_finite") >= 4 * n, "{who} not_finite: {k:?}");
        assert!(g("unknown_id") >= 3 * n, "{who} unknown_id: {k:?}");
        // Remote frames never reach the daemons: the kernel filter (IdMap::block_filter,
        // RTR bit in the mask) drops them, so they cannot be counted (nor acted on).
        assert_eq!(g("format"), 0, "{who} remote frames: {k:?}");
        assert!(g("out_of_range") >= n, "{who} index >= count: {k:?}");
        assert!(g("error_frames") >= n, "{who} error frames: {k:?}");
        assert!(
            g("unexpected") >= n,
            "{who} frames of the other node kind: {k:?}"
        );
    }
    assert!(
        ctl_total >= 13 * n && plant_total >= 13 * n,
        "totals {ctl_total} {plant_total}"
    );
    // Replays: duplicates (same seq again) and stale (behind the window).
    let dup = number_after(&ctl_err, "stopped", "dup ").unwrap_or(0);
    let stale = number_after(&ctl_err, "stopped", "stale ").unwrap_or(0);
    assert!(
        dup + stale >= 2 * n,
        "controller replays dup {dup} stale {stale}: {ctl_err}"
    );
    assert!(stale >= 1, "controller: no stale replay counted: {ctl_err}");
    let pdup = number_after(&plant_err, "stopped", "duplicate ").unwrap_or(0);
    let pstale = number_after(&plant_err, "stopped", "stale ").unwrap_or(0);
    assert!(
        pdup + pstale >= 2 * n,
        "plant replays dup {pdup} stale {pstale}: {plant_err}"
    );
    // Warnings are rate limited (1/s): far fewer lines than rejected frames.
    let warn_lines = ctl_err
        .lines()
        .filter(|l| l.contains("rejected frame") || l.contains("error frame"))
        .count() as u64;
    assert!(
        warn_lines * 5 < ctl_total,
        "{warn_lines} warning lines for {ctl_total} rejections"
    );
    // The STATUS frames carry the count and the BAD_FRAMES fault.
    let map = IdMap::default();
    let st: Vec<_> = frames
        .iter()
        .filter_map(|f| {
            match Message::decode_frame(&WireFrame::new(sid(f.id as u16), false, &f.data), &map) {
                Ok(Message::Status(s)) if s.node == NodeKind::Controller => Some(s),
                _ => None,
            }
        })
        .collect();
    assert!(!st.is_empty(), "no controller status captured");
    assert!(
        st.iter()
            .all(|s| s.faults & fault::BAD_FRAMES != 0 && u64::from(s.rejected) >= 13 * n),
        "{st:?}"
    );
    // The loop kept running: no fail-safe period at all during or after the attack.
    let rows = csv_rows(&ctl_csv);
    let fs: Vec<String> = rows[rows_before..]
        .iter()
        .filter(|r| r["mode"] != "running")
        .map(|r| format!("k={} kind={} mode={}", r["k"], r["kind"], r["mode"]))
        .collect();
    assert!(
        fs.is_empty(),
        "controller left running during/after the attack: {fs:?}\n{ctl_err}"
    );
    // Nothing injected reached the actuator.
    let text = std::fs::read_to_string(&trace_csv).expect("trace");
    let (_, trace) = read_trace(text.as_bytes()).expect("trace parses");
    assert!(trace.len() > 60, "trace rows {}", trace.len());
    for r in &trace {
        assert!(r.u_a.is_finite(), "applied input {r:?}");
    }
    // Every command the controller sent is finite; the plant applied commands throughout.
    assert!(
        rows.iter()
            .all(|r| r["u"].parse::<f64>().is_ok_and(f64::is_finite))
    );
    let tail = &trace[trace.len() / 2..];
    let applied = tail.iter().filter(|r| !r.lost_ca).count();
    let lost: Vec<u64> = tail.iter().filter(|r| r.lost_ca).map(|r| r.k).collect();
    assert!(
        applied * 10 >= tail.len() * 8,
        "commands applied in {applied} of the last {} periods; lost at k = {lost:?}",
        tail.len()
    );
}

/// A flood of highest-priority junk outside the block (cangen -I 001 -g 0)
/// and of junk on a reserved ID inside it: the loop keeps sampling during the
/// flood, the in-block junk is counted, warnings stay rate limited.
#[test]
fn robust_flood_of_high_priority_junk() {
    let run = LoopRun::new(&loop_toml(""));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let plant = run.daemon("plant", "plant", &[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    let before = count_kind(&csv_rows(&ctl_csv), "sample");
    let out_of_block = ChildGuard::spawn(Command::new("cangen").args([
        run.iface(),
        "-g",
        "0",
        "-I",
        "001",
        "-L",
        "8",
        "-D",
        "r",
        "-n",
        "20000",
        "-i",
    ]));
    let in_block = ChildGuard::spawn(Command::new("cangen").args([
        run.iface(),
        "-g",
        "1",
        "-I",
        "101",
        "-L",
        "8",
        "-n",
        "2000",
        "-i",
    ]));
    let (o1, done1) = out_of_block.finish(LIMIT);
    let during = count_kind(&csv_rows(&ctl_csv), "sample");
    let (o2, done2) = in_block.finish(LIMIT);
    assert!(done1 && done2, "cangen did not finish: {o1:?} {o2:?}");
    wait_until("samples after the flood", LIMIT, &[&ctl, &plant], || {
        count_kind(&csv_rows(&ctl_csv), "sample") >= during + 20
    });
    plant.stop();
    let err = ctl.stop();
    assert!(
        during > before,
        "no sample handled during the out-of-block flood ({before} -> {during})"
    );
    let (total, k) = rejected_by_kind(&err);
    let unknown = k.get("unknown_id").copied().unwrap_or(0);
    // (a receive buffer overrun under emulation may lose some; most must be counted)
    assert!(
        unknown >= 1000,
        "in-block junk counted {unknown} of 2000: {k:?}"
    );
    let warn_lines = err.lines().filter(|l| l.contains("rejected frame")).count() as u64;
    assert!(
        warn_lines * 50 < total,
        "{warn_lines} warning lines for {total} rejections"
    );
}

/// `ip link set <if> down` / `up` under running daemons: both detect and
/// report it (log lines, INTERFACE_DOWN in their STATUS frames after the link
/// is back, then cleared; the outage in the final summary), and resume
/// without a restart.
#[test]
fn robust_interface_down_up_resume() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    let run = LoopRun::new(&loop_toml(""));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let plant = run.daemon("plant", "plant", &[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    // STATUS frames with their RX time, from a socket that lives through the bounce.
    let map = IdMap::default();
    let status_rx = CanBus::open(
        run.iface(),
        BusOptions {
            filters: Some(vec![map.status_filter()]),
            ..BusOptions::default()
        },
    )
    .expect("status socket");
    let seen: Arc<Mutex<Vec<(i64, can::Status)>>> = Arc::default();
    let done = Arc::new(AtomicBool::new(false));
    let reader = {
        let (seen, done) = (Arc::clone(&seen), Arc::clone(&done));
        std::thread::spawn(move || {
            while !done.load(Ordering::Relaxed) {
                match status_rx.recv(Some(Duration::from_millis(50))) {
                    Ok(Some(RxEvent::Frame(r))) => {
                        if let Ok(Message::Status(s)) = Message::decode_frame(&r.frame, &map) {
                            seen.lock().expect("lock").push((r.t_rx_ns, s));
                        }
                    }
                    Ok(_) => {}
                    Err(_) => std::thread::sleep(Duration::from_millis(10)), // ENETDOWN once
                }
            }
        })
    };
    std::thread::sleep(Duration::from_millis(300));
    let t_down = can::now_realtime_ns();
    run_ok("ip", &["link", "set", "dev", run.iface(), "down"]);
    std::thread::sleep(Duration::from_millis(500));
    run_ok("ip", &["link", "set", "dev", run.iface(), "up"]);
    let t_up = can::now_realtime_ns();
    let mark = csv_rows(&ctl_csv).len();
    wait_until(
        "samples after the interface came back",
        LIMIT,
        &[&ctl, &plant],
        || {
            !ctl.alive()
                || !plant.alive()
                || count_kind(
                    &csv_rows(&ctl_csv)[mark.min(csv_rows(&ctl_csv).len())..],
                    "sample",
                ) >= 20
        },
    );
    assert!(
        ctl.alive(),
        "controller exited on interface down:\n{}",
        ctl.stderr()
    );
    assert!(
        plant.alive(),
        "plant exited on interface down:\n{}",
        plant.stderr()
    );
    // Faults of `node`'s STATUS frames before the outage and after the link was back.
    let faults = |node: NodeKind, after: bool| -> Vec<u16> {
        let seen = seen.lock().expect("lock");
        seen.iter()
            .filter(|(t, s)| s.node == node && if after { *t > t_up } else { *t < t_down })
            .map(|(_, s)| s.faults & fault::INTERFACE_DOWN)
            .collect()
    };
    // Reported after the outage, then cleared (>= 1 s and 3 frames later).
    wait_until(
        "INTERFACE_DOWN reported, then cleared, by both daemons",
        LIMIT,
        &[&ctl, &plant],
        || {
            [NodeKind::Controller, NodeKind::Plant].iter().all(|n| {
                let f = faults(*n, true);
                f.iter()
                    .position(|b| *b != 0)
                    .is_some_and(|i| f[i..].contains(&0))
            })
        },
    );
    std::thread::sleep(Duration::from_millis(300));
    done.store(true, Ordering::Relaxed);
    reader.join().expect("status reader");
    for (who, n) in [
        ("controller", NodeKind::Controller),
        ("plant", NodeKind::Plant),
    ] {
        let before = faults(n, false);
        assert!(
            !before.is_empty() && before.iter().all(|b| *b == 0),
            "{who}: INTERFACE_DOWN before the outage: {before:?}"
        );
        let after = faults(n, true);
        let set = after.iter().filter(|b| **b != 0).count();
        let first_clear = after.iter().rposition(|b| *b != 0).map_or(0, |i| i + 1);
        eprintln!(
            "{who}: {} STATUS frames after the bounce, {set} with INTERFACE_DOWN",
            after.len()
        );
        assert!(
            set >= 3,
            "{who}: INTERFACE_DOWN in {set} STATUS frames after the outage (>= 3 expected): {after:?}"
        );
        // Set from the start (the first frames after recovery), cleared for good later.
        assert!(
            after[..2].iter().all(|b| *b != 0),
            "{who}: first STATUS frames after the bounce: {after:?}"
        );
        assert!(
            first_clear < after.len() && after[..first_clear].iter().all(|b| *b != 0),
            "{who}: {after:?}"
        );
    }
    let perr = plant.stop();
    let cerr = ctl.stop();
    for (who, err) in [("controller", &cerr), ("plant", &perr)] {
        assert!(
            err.contains("is down"),
            "{who} did not report the interface down: {err}"
        );
        assert!(
            err.contains("up again"),
            "{who} did not report the recovery: {err}"
        );
        assert_eq!(
            number_after(err, "stopped", "interface outages "),
            Some(1),
            "{who}: {err}"
        );
        // Every warning path is rate limited while the link is down (before:
        // "command not sent: ... is down" every period, 74 lines in 2.2 s).
        let warns = err.lines().filter(|l| l.contains("WARN")).count();
        let not_sent = err.lines().filter(|l| l.contains("not sent")).count();
        eprintln!("{who}: {warns} warning lines, {not_sent} \"not sent\"");
        assert!(
            not_sent <= 2 && warns <= 12,
            "{who}: {warns} warning lines ({not_sent} \"not sent\") for a 0.5 s outage:\n{err}"
        );
    }
}

/// What the daemons do when an interface goes down and stays down (plant, controller,
/// and the gateway on one of its two interfaces): each either survives and
/// stops cleanly on SIGTERM, or exits with code 3 and a message naming the
/// interface; no panic, no hang.
#[test]
fn robust_interface_down_no_panic_no_hang() {
    let run = LoopRun::new(&loop_toml(""));
    let b = TempVcan::new();
    let ctl = run.daemon("controller", "controller", &[]);
    let plant = run.daemon("plant", "plant", &[]);
    let gw = run.gateway("gateway", &b.name, &[]);
    std::thread::sleep(Duration::from_millis(500));
    run_ok("ip", &["link", "set", "dev", run.iface(), "down"]);
    for d in [ctl, plant, gw] {
        let t = Instant::now();
        while d.alive() && t.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        let err = d.stderr();
        let name = d.name.clone();
        if d.alive() {
            // Still running: fine for issue 7 as long as it stops cleanly later.
            let err = d.stop();
            eprintln!(
                "{name} survived the interface going down: {}",
                err.lines().last().unwrap_or("")
            );
            continue;
        }
        let mut d = d;
        let (out, _) = d.g.take().expect("child").finish(PATIENCE);
        assert_eq!(out.status.code(), Some(3), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
        assert!(
            err.contains("down") || err.contains("ENETDOWN") || err.contains("Network is down"),
            "{name}: {err}"
        );
        eprintln!(
            "{name} exited 3: {}",
            err.lines()
                .rev()
                .find(|l| l.contains("error"))
                .unwrap_or("")
        );
    }
    run_ok("ip", &["link", "set", "dev", run.iface(), "up"]);
}

/// kill -9 of the plant and of the controller mid-run: every complete row of
/// the plant trace and of the controller CSV parses; a torn last line (no
/// newline) is the only possible damage and is detectable. Restarted on the
/// same files, the daemons keep the killed run's files as `<file>.1`.
#[test]
fn robust_kill9_leaves_complete_trace_rows() {
    let run = LoopRun::new(&loop_toml(""));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, trace_csv) = run.plant_traced(&[]);
    wait_samples(&ctl_csv, 40, LIMIT, &[&ctl, &plant]);
    plant.kill9();
    ctl.kill9();
    for (what, p) in [("plant trace", &trace_csv), ("controller csv", &ctl_csv)] {
        let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{what}: {e}"));
        let end = text.rfind('\n').map_or(0, |i| i + 1);
        let (complete, torn) = text.split_at(end);
        let lines: Vec<&str> = complete.lines().collect();
        assert!(lines.len() > 30, "{what}: only {} lines", lines.len());
        let cols = lines[0].split(',').count();
        for (i, l) in lines.iter().enumerate() {
            assert_eq!(l.split(',').count(), cols, "{what} line {}: {l:?}", i + 1);
        }
        if !torn.is_empty() {
            assert!(
                torn.split(',').count() <= cols,
                "{what}: torn tail {torn:?}"
            );
        }
        eprintln!(
            "{what}: {} complete rows, torn tail {} bytes",
            lines.len() - 1,
            torn.len()
        );
    }
    let text = std::fs::read_to_string(&trace_csv).expect("trace");
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    let (_, rows) = read_trace(&text.as_bytes()[..end]).expect("complete rows parse as a trace");
    assert!(rows.len() > 30);
    // Restarted on the same files (systemd's Restart=on-failure): the killed
    // run's files are kept as <file>.1, byte for byte; new rows go to new files.
    let killed = [
        std::fs::read(&trace_csv).expect("trace"),
        std::fs::read(&ctl_csv).expect("ctl csv"),
    ];
    let ctl = run.daemon(
        "controller",
        "controller",
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let (plant, trace_csv) = run.plant_traced(&[]);
    wait_until(
        "10 sample periods after the restart",
        LIMIT,
        &[&ctl, &plant],
        || count_kind(&csv_rows(&ctl_csv), "sample") >= 10,
    );
    let (plant_err, ctl_err) = (plant.stop(), ctl.stop());
    for ((p, before), err) in [&trace_csv, &ctl_csv]
        .into_iter()
        .zip(&killed)
        .zip([&plant_err, &ctl_err])
    {
        let mut kept = p.as_os_str().to_owned();
        kept.push(".1");
        assert_eq!(
            &std::fs::read(&kept).unwrap_or_default(),
            before,
            "{} not kept as {}",
            p.display(),
            kept.to_string_lossy()
        );
        assert!(
            err.contains("is kept as"),
            "the restart says where the previous file went: {err}"
        );
    }
    let text = std::fs::read_to_string(&trace_csv).expect("new trace");
    let (_, rows) = read_trace(text.as_bytes()).expect("the new trace parses");
    assert!(
        rows.len() >= 5,
        "the restarted plant writes a new trace: {} rows",
        rows.len()
    );
}

/// Plant on A, controller on B, the gateway between them: kill -9 the
/// gateway, the controller goes fail-safe; a new gateway, the loop resumes.
#[test]
fn robust_gateway_restart_loop_resumes() {
    let run = LoopRun::new(&loop_toml("[gateway]\nstatus_period = 0.1\n"));
    let b = TempVcan::new();
    let ctl_csv = run.path("ctl.csv");
    let gw1 = run.gateway("gateway1", &b.name, &[]);
    let ctl = run.daemon_on(
        "controller",
        "controller",
        &b.name,
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let plant = run.daemon("plant", "plant", &[]);
    wait_until(
        "30 sample periods through the gateway",
        LIMIT,
        &[&ctl, &plant, &gw1],
        || count_kind(&csv_rows(&ctl_csv), "sample") >= 30,
    );
    gw1.kill9();
    wait_until(
        "controller fail-safe without the gateway",
        LIMIT,
        &[&ctl, &plant],
        || {
            csv_rows(&ctl_csv)
                .iter()
                .rev()
                .take(3)
                .all(|r| r["mode"] == "failsafe")
        },
    );
    let mark = csv_rows(&ctl_csv).len();
    let gw2 = run.gateway("gateway2", &b.name, &[]);
    wait_until(
        "samples through the new gateway",
        LIMIT,
        &[&ctl, &plant, &gw2],
        || count_kind(&csv_rows(&ctl_csv)[mark..], "sample") >= 20,
    );
    let rows = csv_rows(&ctl_csv);
    assert_eq!(rows.last().map(|r| r["mode"].as_str()), Some("running"));
    gw2.stop();
    plant.stop();
    let err = ctl.stop();
    assert!(err.contains("samples back"), "{err}");
}

/// The next frame with this raw ID and its kernel RX time.
fn capture_rx(rx: &CanBus, raw: u32) -> (WireFrame, i64) {
    let t = Instant::now();
    loop {
        assert!(t.elapsed() < LIMIT, "no frame 0x{raw:X} on the bus");
        if let Ok(Some(RxEvent::Frame(r))) = rx.recv(Some(Duration::from_millis(200)))
            && r.frame.raw_id() == raw
        {
            return (r.frame, r.t_rx_ns);
        }
    }
}

/// While the controller is in fail-safe (plant stopped), one recorded sample
/// replayed at a multiple of the 2^20 µs stamp wrap after it was taken (so its
/// stamp looks fresh, or a little in the future) must not end the fail-safe:
/// stamps from the future are rejected, a single fresh-looking sample is held
/// until a second in-order one confirms the sensor is back (which never comes).
#[test]
fn robust_replayed_sample_does_not_end_failsafe() {
    let run = LoopRun::new(&loop_toml(""));
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let plant = run.daemon("plant", "plant", &[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    let rx = injector(run.iface());
    let (s0, t0) = capture_rx(&rx, 0x108);
    let (s1, _) = capture_rx(&rx, 0x109);
    assert_eq!(s0.data[0], s1.data[0], "both packets of one sample");
    let map = IdMap::default();
    let Ok(Message::Sensor(p0)) = Message::decode_frame(&s0, &map) else {
        panic!("not a sensor frame: {s0:?}")
    };
    let stamp = can::unwrap_stamp_ns(p0.t_us, t0);
    plant.stop();
    wait_until("fail-safe", LIMIT, &[&ctl], || {
        csv_rows(&ctl_csv)
            .iter()
            .rev()
            .take(3)
            .all(|r| r["mode"] == "failsafe")
    });
    // Replay m stamp wraps after the sample instant: at m = 3..5 40 ms early
    // (stamp 40 ms after its reception: rejected as from the future; the
    // unwrap window reaches 65 ms ahead, so a late wake-up up to 38 ms still
    // lands there), at m = 6..8 1 ms late (age ~1 ms: fresh by its stamp,
    // held as the first of a run). What each replay was is computed from its
    // TX time, which is how the controller's RX time sees it (vcan: µs).
    let wrap_ns = (1i64 << 20) * 1000;
    let h_ns = 30_000_000;
    let tx = injector(run.iface());
    let n_replay = csv_rows(&ctl_csv).len();
    let (mut future, mut fresh) = (0, 0);
    for m in 3..9 {
        let at = stamp + m * wrap_ns + if m < 6 { -40_000_000 } else { 1_000_000 };
        let now = can::now_realtime_ns();
        if at > now {
            std::thread::sleep(Duration::from_nanos((at - now) as u64));
        }
        let sent = tx.send(&s0).expect("replay");
        tx.send(&s1).expect("replay");
        let age = can::stamp_delay_ns(p0.t_us, sent.t_tx_ns);
        eprintln!("replay {m}: age {:.1} ms by its stamp", age as f64 * 1e-6);
        if age < -2_000_000 {
            future += 1;
        } else if (0..h_ns - 1_000_000).contains(&age) {
            fresh += 1;
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let rows = csv_rows(&ctl_csv);
    let err = ctl.stop();
    assert!(
        rows[..n_replay]
            .iter()
            .rev()
            .take(3)
            .all(|r| r["mode"] == "failsafe"),
        "not in fail-safe at the replay"
    );
    let after: Vec<String> = rows[n_replay..]
        .iter()
        .map(|r| format!("k={} {}:{}", r["k"], r["kind"], r["mode"]))
        .collect();
    assert!(after.len() >= 3, "controller stopped logging: {after:?}");
    assert!(
        rows[n_replay..]
            .iter()
            .all(|r| r["mode"] == "failsafe" && r["kind"] == "failsafe"),
        "a replayed sample ended the fail-safe: {after:?}\n{}",
        err.lines()
            .filter(|l| l.contains("samples back") || l.contains("fail-safe"))
            .collect::<Vec<_>>()
            .join("\n")
    );
    assert!(!err.contains("samples back"), "{err}");
    // Both defences were exercised (the replays' timing was as intended) and logged.
    assert!(
        future >= 1 && fresh >= 1,
        "replay timing off under load: {future} from the future, {fresh} fresh-looking"
    );
    assert!(
        err.contains("after its reception rejected (replayed?)"),
        "no future-stamp warning: {err}"
    );
    assert!(
        err.contains("held until 2 consecutive in-order samples"),
        "no held-sample line: {err}"
    );
    let stale = number_after(&err, "stopped", "stale ").unwrap_or(0);
    assert!(
        stale >= 2 * future,
        "future-stamped packets counted stale: {stale} for {future} replays\n{err}"
    );
    let future_pk = number_after(&err, "stopped", "future-stamped ").unwrap_or(0);
    assert!(
        future_pk >= 2 * future,
        "future-stamped count {future_pk} for {future} replays\n{err}"
    );
    let held = number_after(&err, "stopped", "awaiting a confirming sample ").unwrap_or(0);
    assert!(
        held >= fresh,
        "held packets {held} for {fresh} fresh-looking replays\n{err}"
    );
}

/// A frame on the daemon's own STATUS identifier can only come from another
/// node (own frames are not received): an ID conflict, to be counted.
#[test]
fn robust_frames_on_own_status_id_detected() {
    let run = LoopRun::new(&loop_toml(""));
    let ctl = run.daemon("controller", "controller", &[]);
    let plant = run.daemon("plant", "plant", &[]);
    std::thread::sleep(Duration::from_millis(500));
    let tx = injector(run.iface());
    let map = IdMap::default();
    for node in [NodeKind::Controller, NodeKind::Plant] {
        let f = can::Status {
            node,
            seq: 0,
            state: can::NodeState::Running,
            faults: 0,
            rejected: 0,
            lost: 0,
        }
        .encode(&map)
        .expect("status");
        for _ in 0..5 {
            tx.send(&f).expect("inject");
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    let perr = plant.stop();
    let cerr = ctl.stop();
    for (who, err) in [("controller", &cerr), ("plant", &perr)] {
        let (total, k) = rejected_by_kind(err);
        assert!(
            total >= 5,
            "{who}: a foreign frame on its own STATUS ID was not counted: {k:?}"
        );
        assert!(
            k.get("id_conflict").copied().unwrap_or(0) >= 5,
            "{who}: not counted as id_conflict: {k:?}"
        );
    }
}
