//! The authenticated command mode (`can.auth_key`, src/can/auth.rs) with the
//! real daemons on real vcan: the loop closes over CAN FD with signed
//! commands; forged (wrong MAC), replayed, stale/future and classic
//! (unsigned) commands sent with `cansend` or a raw socket are rejected,
//! counted by kind and never applied; a controller without the key or with
//! another key cannot drive the plant, whose hold → safe fail-safe still
//! works (issue 7). SENSOR_FD samples are signed by the plant and verified
//! by the controller; a recorded sequence replayed with `canplayer` is
//! rejected (issue 16). Counters are read from the final summary lines
//! ("rejected frames N (kind=count ...)"); timings are never asserted.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use dsmc_can::can::auth::{AuthError, Authenticator, Key};
use dsmc_can::can::{self, BusOptions, CanBus, CommandFrame, IdMap, Received, RxEvent};
use dsmc_can::closedloop::trace::{TraceRow, read_trace};

use crate::common::*;
use crate::harness::*;

const LIMIT: Duration = Duration::from_secs(60);
const KEY_HEX: &str = "8d3b6f0e2a71c5d9e4f8a0b1c2d3e4f5061728394a5b6c7d8e9fa0b1c2d3e4f5";
const OTHER_HEX: &str = "1f2e3d4c5b6a79880716253443526170f0e1d2c3b4a5968778695a4b3c2d1e0f";
/// The u every injected command carries: never applied if the mode works.
const FORGED_U: f32 = 777.0;

/// The loop of tests/bus/robustness.rs on CAN FD; `auth_key` (relative to
/// the config file) when given.
fn loop_toml(auth_key: Option<&str>, extra: &str) -> String {
    let key = auth_key.map_or(String::new(), |k| format!("auth_key = {k:?}\n"));
    bus_loop(
        "bus auth: DC motor",
        &[
            &format!("[can]\nfd = true\n{key}{extra}"),
            "[plant_daemon]\nhold_timeout_periods = 5\nsafe_input = 0.25\n",
        ],
    )
}

fn write_key(dir: &Path, name: &str, hex: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join(name);
    std::fs::write(&p, format!("{hex}\n")).expect("write key");
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).expect("chmod 600");
    p
}

/// An authenticated loop: `cmd.key` next to loop.toml, FD MTU on the interface.
fn auth_run(extra: &str) -> LoopRun {
    let run = LoopRun::new(&loop_toml(Some("cmd.key"), extra));
    write_key(run.dir.path(), "cmd.key", KEY_HEX);
    let name = run.iface().to_string();
    run_ok("ip", &["link", "set", "dev", &name, "down"]);
    run_ok("ip", &["link", "set", "dev", &name, "mtu", "72"]);
    run_ok("ip", &["link", "set", "dev", &name, "up"]);
    run
}

fn fd_socket(iface: &str) -> CanBus {
    CanBus::open(
        iface,
        BusOptions {
            fd: true,
            ..BusOptions::default()
        },
    )
    .expect("FD raw socket")
}

/// The next frame with this raw ID (and its kernel RX time).
fn capture(rx: &CanBus, raw: u32) -> Received {
    let t = Instant::now();
    loop {
        assert!(t.elapsed() < LIMIT, "no frame 0x{raw:X} on the bus");
        if let Ok(Some(RxEvent::Frame(r))) = rx.recv(Some(Duration::from_millis(200)))
            && r.frame.raw_id() == raw
        {
            return r;
        }
    }
}

/// Complete rows of a trace being written.
fn trace_now(p: &Path) -> Vec<TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

fn key(hex: &str) -> Key {
    Key::from_hex(hex).expect("key")
}

fn forged_cmd(seq: u8) -> CommandFrame {
    CommandFrame {
        seq,
        index: 0,
        sample_ref: seq & 0x0F,
        t_us: can::stamp_us(can::now_realtime_ns()),
        u: FORGED_U,
    }
}

fn kind(k: &std::collections::HashMap<String, u64>, name: &str) -> u64 {
    k.get(name).copied().unwrap_or(0)
}

fn no_forged_u(rows: &[TraceRow]) {
    for r in rows {
        // (u is NaN in rows without a command)
        let near = |v: f64| (v - f64::from(FORGED_U)).abs() <= 1e-3;
        assert!(!near(r.u) && !near(r.u_a), "a forged command acted: {r:?}");
        assert!(r.u_a.is_finite(), "{r:?}");
    }
}

/// Tracking error |e| of the last 20 trace rows and the share of periods
/// with an applied command in the second half.
fn tail_e_and_applied(rows: &[TraceRow]) -> (Vec<f64>, f64) {
    let tail: Vec<f64> = rows.iter().rev().take(20).map(|r| r.e.abs()).collect();
    let half = &rows[rows.len() / 2..];
    let applied = half.iter().filter(|r| !r.lost_ca).count() as f64 / half.len().max(1) as f64;
    let mut tau: Vec<f64> = half
        .iter()
        .filter(|r| !r.lost_ca)
        .map(|r| r.tau_ca)
        .collect();
    tau.sort_by(f64::total_cmp);
    eprintln!(
        "second half: {} rows, tau_ca of commands in time: median {:.2} ms, max {:.2} ms",
        half.len(),
        tau.get(tau.len() / 2).copied().unwrap_or(f64::NAN) * 1e3,
        tau.last().copied().unwrap_or(f64::NAN) * 1e3
    );
    (tail, applied)
}

/// The same FD loop without auth, for comparison: trace rows after 60 samples.
fn unauthenticated_fd_rows() -> Vec<TraceRow> {
    let run = LoopRun::new(&loop_toml(None, ""));
    let name = run.iface().to_string();
    run_ok("ip", &["link", "set", "dev", &name, "down"]);
    run_ok("ip", &["link", "set", "dev", &name, "mtu", "72"]);
    run_ok("ip", &["link", "set", "dev", &name, "up"]);
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, plant_csv) = run.plant_traced(&[]);
    wait_until("60 samples without auth", LIMIT, &[&ctl, &plant], || {
        count_kind(&csv_rows(&ctl_csv), "sample") >= 60
    });
    let err = plant.stop();
    ctl.stop();
    assert!(!err.contains("authenticated commands on"), "{err}");
    trace_now(&plant_csv)
}

/// With `can.auth_key` on both daemons the loop closes over CAN FD: every
/// command on the bus is a 20-byte FD frame that verifies with the key (and
/// not with another), the plant rejects nothing and the trace tracks the step
/// as the same FD loop without auth does (run first, same criterion as
/// tests/bus/daemons.rs). Neither daemon prints the key.
#[test]
fn auth_loop_closes_over_fd_with_signed_commands() {
    let plain = unauthenticated_fd_rows();
    let (plain_tail, plain_applied) = tail_e_and_applied(&plain);
    assert!(
        plain_tail.iter().all(|v| *v < 0.05),
        "the FD loop without auth does not track: {plain_tail:?}"
    );
    let run = auth_run("");
    let ctl_csv = run.path("ctl.csv");
    let rx = fd_socket(run.iface());
    let ctl = run.daemon(
        "controller",
        "controller",
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let (plant, plant_csv) = run.plant_traced(&[]);
    wait_until(
        "60 samples with signed commands",
        LIMIT,
        &[&ctl, &plant],
        || count_kind(&csv_rows(&ctl_csv), "sample") >= 60,
    );
    let map = IdMap::default();
    let mut mine = Authenticator::new(&key(KEY_HEX));
    let mut other = Authenticator::new(&key(OTHER_HEX));
    for _ in 0..5 {
        let r = capture(&rx, 0x104);
        assert!(
            r.frame.fd && r.frame.data().len() == 20,
            "command is not a 20-byte FD frame: {}",
            r.frame.candump_body()
        );
        let v = mine
            .verify(&r.frame, &map, r.t_rx_ns)
            .unwrap_or_else(|e| panic!("signed command does not verify: {e}"));
        assert!(v.command.u.is_finite());
        let e = other
            .verify(&r.frame, &map, r.t_rx_ns)
            .expect_err("verifies with another key");
        assert!(matches!(e, AuthError::BadMac { .. }), "{e}");
        // ... and every sample a signed FD frame (issue 16), verified by the controller.
        let s = capture(&rx, 0x110);
        assert_eq!(s.frame.data().len(), can::auth::sensor_fd_len(2));
        mine.verify_message(&s.frame, &map, s.t_rx_ns)
            .unwrap_or_else(|e| panic!("signed sample does not verify: {e}"));
    }
    let plant_err = plant.stop();
    let ctl_err = ctl.stop();
    assert!(
        ctl_err.contains("rejected frames 0 (none)"),
        "controller rejected genuine samples:\n{ctl_err}"
    );
    for (who, err) in [("controller", &ctl_err), ("plant", &plant_err)] {
        assert!(
            err.contains("authenticated commands on"),
            "{who} did not log the mode:\n{err}"
        );
        assert!(
            !err.to_lowercase().contains(KEY_HEX) && !err.contains(&KEY_HEX[..16]),
            "{who} printed the key"
        );
    }
    assert!(
        plant_err.contains("rejected frames 0 (none)"),
        "plant rejected genuine commands:\n{plant_err}"
    );
    let rows = trace_now(&plant_csv);
    assert!(rows.len() > 60, "trace rows {}", rows.len());
    let (tail, applied) = tail_e_and_applied(&rows);
    // The share of periods whose command arrived before the next sample depends
    // on emulator load (printed, not asserted); tracking does not.
    eprintln!(
        "max |e| of the last 20 rows: auth {:.2e}, without {:.2e}; periods with a command in time: auth \
            {:.0} %, without {:.0} %",
        tail.iter().cloned().fold(0.0, f64::max),
        plain_tail.iter().cloned().fold(0.0, f64::max),
        applied * 100.0,
        plain_applied * 100.0
    );
    assert!(
        tail.iter().all(|v| *v < 0.05),
        "authenticated FD loop does not track the step: {tail:?}"
    );
    assert!(rows.iter().any(|r| !r.lost_ca), "no command applied");
}

/// Injected while the authenticated loop runs, 5 rounds: a command with a
/// garbage MAC (`cansend 104##0…`), one signed with another key, a captured
/// signed command replayed with `cansend`, own-key commands with freshness
/// 40 s old and 40 s ahead (window 20 s), and a classic unsigned command.
/// All carry u = 777. The plant rejects each, counted by kind (auth_bad_mac,
/// auth_replay, auth_stale, auth_format), rate-limits the warnings, never
/// applies u = 777, and keeps applying the real commands.
#[test]
fn auth_forged_replayed_stale_and_classic_commands_rejected_by_kind() {
    let run = auth_run("auth_window = 20.0\n");
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, plant_csv) = run.plant_traced(&[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    let map = IdMap::default();
    let rx = fd_socket(run.iface());
    let tx = fd_socket(run.iface());
    let mine = Authenticator::new(&key(KEY_HEX));
    let mut other = Authenticator::new(&key(OTHER_HEX));
    const N: u64 = 5;
    let t_inject = Instant::now();
    for i in 0..N as u8 {
        // A genuine signed command just seen (older ones drained first: each
        // cansend takes ~1 s in the VM, the replay must stay inside the window).
        while let Ok(Some(_)) = rx.try_recv() {}
        let genuine = capture(&rx, 0x104);
        assert!(genuine.frame.fd, "{}", genuine.frame.candump_body());
        let c = forged_cmd(i);
        let classic = c.encode(&map).expect("classic");
        // 1. the genuine signed command again (replay), by can-utils.
        cansend(run.iface(), &genuine.frame.candump_body());
        // 2. right layout, garbage freshness + MAC, by can-utils.
        let payload: String = classic.data().iter().map(|b| format!("{b:02X}")).collect();
        cansend(run.iface(), &format!("104##0{payload}{}", "A5".repeat(12)));
        // 3. fresh, but signed with another key.
        tx.send(&other.sign(&c, &map, can::now_realtime_ns()).expect("sign"))
            .expect("inject");
        // 4. the right key, freshness outside the window (old and in the future).
        let now_us = (can::now_realtime_ns() / 1000) as u64;
        tx.send(&mine.sign_with(&c, &map, now_us - 40_000_000).expect("sign"))
            .expect("inject");
        tx.send(&mine.sign_with(&c, &map, now_us + 40_000_000).expect("sign"))
            .expect("inject");
        // 5. a classic (unsigned) command, by can-utils.
        cansend(run.iface(), &classic.candump_body());
        std::thread::sleep(Duration::from_millis(20));
    }
    let inject_s = t_inject.elapsed().as_secs();
    let mark = count_kind(&csv_rows(&ctl_csv), "sample");
    wait_until(
        "30 more samples after the injection",
        LIMIT,
        &[&ctl, &plant],
        || count_kind(&csv_rows(&ctl_csv), "sample") >= mark + 30,
    );
    let plant_err = plant.stop();
    ctl.stop();
    let (total, k) = rejected_by_kind(&plant_err);
    eprintln!("plant rejected {total}: {k:?}");
    assert!(
        kind(&k, "auth_bad_mac") >= 2 * N,
        "bad MAC: {k:?}\n{plant_err}"
    );
    assert!(kind(&k, "auth_replay") >= N, "replay: {k:?}\n{plant_err}");
    assert!(
        kind(&k, "auth_stale") >= 2 * N,
        "stale/future: {k:?}\n{plant_err}"
    );
    assert!(
        kind(&k, "auth_format") >= N,
        "classic command: {k:?}\n{plant_err}"
    );
    assert!(total >= 6 * N, "total {total}");
    // Rate limited to one line per second (the injection took inject_s seconds).
    let warn_lines = plant_err
        .lines()
        .filter(|l| l.contains("rejected command"))
        .count() as u64;
    assert!(
        warn_lines <= inject_s + 2 && warn_lines < total,
        "{warn_lines} warning lines for {total} rejections in {inject_s} s"
    );
    let rows = trace_now(&plant_csv);
    no_forged_u(&rows);
    // The genuine commands kept acting (how many arrive before the next sample
    // depends on emulator load: at least half).
    let half = &rows[rows.len() / 2..];
    let applied = half.iter().filter(|r| !r.lost_ca).count();
    assert!(
        applied * 2 >= half.len(),
        "genuine commands applied in {applied} of the last {} periods",
        half.len()
    );
}

/// The plant has the key; a genuine controller drives it, then is killed.
/// A controller without `auth_key`, then one with another key, each run ≥ 30
/// periods. Since the samples are signed too (issue 16) neither gets a
/// sample it accepts (the keyless one rejects the signed SENSOR_FD as `dlc`,
/// the other-key one as `auth_bad_mac`), so neither computes a command; the
/// plant goes hold → safe and stays at the safe input; a genuine controller
/// started again recovers the loop. (Commands sent without or with a wrong
/// key are rejected by the plant: the injection test above.)
#[test]
fn auth_controller_without_or_with_another_key_cannot_drive_the_plant() {
    let run = auth_run("");
    let dir = run.dir.path().to_path_buf();
    write_key(&dir, "other.key", OTHER_HEX);
    let nokey_cfg = dir.join("nokey.toml");
    std::fs::write(&nokey_cfg, loop_toml(None, "")).expect("config");
    let other_cfg = dir.join("otherkey.toml");
    std::fs::write(&other_cfg, loop_toml(Some("other.key"), "")).expect("config");
    let (plant, plant_csv) = run.plant_traced(&[]);
    let good_csv = run.path("good.csv");
    let good = run.daemon(
        "controller",
        "controller",
        &["--log-csv", good_csv.to_str().expect("utf8")],
    );
    wait_until("genuine commands applied", LIMIT, &[&good, &plant], || {
        trace_now(&plant_csv).iter().filter(|r| !r.lost_ca).count() >= 20
    });
    good.kill9();
    let iface = run.iface().to_string();
    for (name, cfg, want) in [
        ("no-key controller", &nokey_cfg, "dlc"),
        ("other-key controller", &other_cfg, "auth_bad_mac"),
    ] {
        let csv = dir.join(format!("{want}.csv"));
        let bad = start_daemon(
            cfg,
            &dir.join(format!("{want}.err")),
            "controller",
            name,
            &["--can", &iface],
            &["--log-csv", csv.to_str().expect("utf8")],
            &iface,
        );
        // It cannot accept a single signed sample.
        wait_until(
            "the rogue controller rejecting the samples",
            LIMIT,
            &[&bad, &plant],
            || bad.stderr().contains("rejected frame 110##"),
        );
        wait_until("plant at the safe input", LIMIT, &[&bad, &plant], || {
            plant.stderr().contains("applying the safe input")
                && trace_now(&plant_csv)
                    .last()
                    .is_some_and(|r| r.lost_ca && r.u_a == 0.25)
        });
        let mark = trace_now(&plant_csv).len();
        wait_until("30 periods of the rogue", LIMIT, &[&bad, &plant], || {
            trace_now(&plant_csv).len() >= mark + 30
        });
        let rows = trace_now(&plant_csv);
        let acted: Vec<String> = rows[mark..]
            .iter()
            .filter(|r| !r.lost_ca || r.u_a != 0.25)
            .map(|r| format!("k={} u={} u_a={}", r.k, r.u, r.u_a))
            .collect();
        assert!(acted.is_empty(), "{name} drove the plant: {acted:?}");
        let err = bad.stop();
        assert!(!err.contains("panicked"), "{err}");
        let (_, k) = rejected_by_kind(&err);
        assert!(kind(&k, want) >= 30, "{name} rejected samples: {k:?}");
        assert_eq!(
            count_kind(&csv_rows(&csv), "sample"),
            0,
            "{name} stepped on a sample"
        );
    }
    // The genuine controller again: the loop recovers.
    let mark = trace_now(&plant_csv).len();
    let good2_csv = run.path("good2.csv");
    let good2 = run.daemon(
        "controller",
        "controller2",
        &["--log-csv", good2_csv.to_str().expect("utf8")],
    );
    wait_until("recovery with the key", LIMIT, &[&good2, &plant], || {
        trace_now(&plant_csv)[mark..]
            .iter()
            .filter(|r| !r.lost_ca)
            .count()
            >= 20
    });
    good2.stop();
    let plant_err = plant.stop();
    let (_, k) = rejected_by_kind(&plant_err);
    eprintln!("plant rejected: {k:?}");
    assert!(plant_err.contains("commands arriving"), "{plant_err}");
}

/// Sensor frames resist replay (issue 16, item 7). With the key on both
/// daemons every SENSOR_FD on the bus is a signed 24-byte FD frame (n = 2)
/// that verifies with the key; `candump` records 10 of them while the loop
/// runs. The plant is stopped, the controller goes fail-safe, and the
/// recording is played back with `canplayer` (original spacing h, consecutive
/// counters: without the MAC's freshness only the stamp check would stand
/// between it and the two-in-order recovery), together with a sample with a
/// garbage MAC (`cansend`), one signed 40 s in the past and an unsigned plain
/// SENSOR_FD. Every one is rejected and counted by kind (`auth_replay` or
/// `auth_stale` for the recording, by its age against the window),
/// the controller stays in fail-safe with k advancing one period per row and
/// never logs "samples back".
#[test]
fn auth_recorded_sensor_frames_replayed_with_canplayer_rejected() {
    let run = auth_run("");
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let plant = run.daemon("plant", "plant", &[]);
    wait_samples(&ctl_csv, 30, LIMIT, &[&ctl, &plant]);
    const N: usize = 10;
    // candump -L with a kernel filter on SENSOR_FD, exiting after N frames.
    let before = receivers(run.iface());
    let dump = ChildGuard::spawn(
        std::process::Command::new("candump")
            .args(["-L", "-n", &N.to_string()])
            .arg(format!("{},110:7FF", run.iface()))
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped()),
    );
    wait_for_receivers(run.iface(), before, "candump");
    let (out, done) = dump.finish(LIMIT);
    assert!(done, "candump did not see {N} SENSOR_FD frames");
    let log_text = String::from_utf8_lossy(&out.stdout).into_owned();
    // `(time) iface 110##<flags><hex>`: the FD form of candump -L
    let recorded: Vec<(f64, Vec<u8>)> = log_text
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            let t: f64 = w
                .next()?
                .trim_matches(|c| c == '(' || c == ')')
                .parse()
                .ok()?;
            let hex = w.nth(1)?.strip_prefix("110##")?.get(1..)?;
            let data = (0..hex.len() / 2)
                .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok())
                .collect::<Option<Vec<u8>>>()?;
            Some((t, data))
        })
        .collect();
    assert_eq!(recorded.len(), N, "{log_text}");
    // The loop closes with signed samples: each verifies with the key.
    let map = IdMap::default();
    let mut check = Authenticator::new(&key(KEY_HEX));
    for (time, data) in &recorded {
        assert_eq!(data.len(), can::auth::sensor_fd_len(2), "{log_text}");
        let f = can::WireFrame::new(map.id(can::FrameKind::SensorFd), true, data);
        let v = check
            .verify_message(&f, &map, (time * 1e9) as i64)
            .unwrap_or_else(|e| panic!("a sample on the bus does not verify: {e}"));
        assert!(matches!(v.message, can::Message::SensorFd(s) if s.count == 2));
    }
    let log_path = run.path("sensor.log");
    std::fs::write(&log_path, &log_text).expect("write log");
    let plant_err = plant.stop();
    assert!(
        plant_err.contains("SENSOR_FD frames are signed"),
        "{plant_err}"
    );
    wait_until("fail-safe", LIMIT, &[&ctl], || {
        csv_rows(&ctl_csv)
            .iter()
            .rev()
            .take(3)
            .all(|r| r["mode"] == "failsafe")
    });
    let n_replay = csv_rows(&ctl_csv).len();
    run_ok("canplayer", &["-I", log_path.to_str().expect("utf8")]);
    // A forged sample (garbage MAC), one 40 s old, an unsigned plain one.
    let body = &recorded[N - 1].1;
    let head: String = body[..12].iter().map(|b| format!("{b:02X}")).collect();
    cansend(run.iface(), &format!("110##0{head}{}", "5A".repeat(12)));
    let tx = fd_socket(run.iface());
    let last = match can::Message::decode(map.id(can::FrameKind::SensorFd), &body[..12], &map) {
        Ok(can::Message::SensorFd(s)) => s,
        other => panic!("recorded sample does not decode: {other:?}"),
    };
    let now_us = (can::now_realtime_ns() / 1000) as u64;
    let old = check
        .sign_message_with(&can::Message::SensorFd(last), &map, now_us - 40_000_000)
        .expect("sign");
    tx.send(&old).expect("inject");
    tx.send(&last.encode(&map).expect("plain")).expect("inject");
    std::thread::sleep(Duration::from_millis(300));
    let rows = csv_rows(&ctl_csv);
    let err = ctl.stop();
    let after = &rows[n_replay..];
    let shown: Vec<String> = after
        .iter()
        .map(|r| format!("k={} {}:{}", r["k"], r["kind"], r["mode"]))
        .collect();
    assert!(after.len() >= 5, "controller stopped logging: {shown:?}");
    assert!(
        after
            .iter()
            .all(|r| r["mode"] == "failsafe" && r["kind"] == "failsafe"),
        "a replayed sample ended the fail-safe: {shown:?}"
    );
    let ks: Vec<u64> = rows[n_replay - 1..]
        .iter()
        .map(|r| r["k"].parse().expect("k"))
        .collect();
    assert!(
        ks.windows(2).all(|w| w[1] == w[0] + 1),
        "k moved other than one period per row: {shown:?}"
    );
    // (a fail-safe before the replay, by emulator load, may have recovered)
    let since_replay = err.find("rejected frame 110##").map_or("", |i| &err[i..]);
    assert!(
        !since_replay.contains("samples back"),
        "recovered on the replay: {err}"
    );
    let (total, k) = rejected_by_kind(&err);
    eprintln!("controller rejected {total}: {k:?}");
    let replayed = kind(&k, "auth_replay") + kind(&k, "auth_stale");
    assert!(replayed > N as u64, "replayed/stale samples: {k:?}\n{err}");
    assert!(kind(&k, "auth_bad_mac") >= 1, "forged: {k:?}");
    assert!(kind(&k, "auth_format") >= 1, "unsigned: {k:?}");
    assert!(kind(&k, "auth_stale") >= 1, "40 s old: {k:?}");
    assert!(
        err.contains("rejected frame 110##"),
        "no rejection warning: {err}"
    );
}
