//! End-to-end: the three daemons (`dsmc plant`, `dsmc gateway`, `dsmc
//! controller`) as separate processes on real vcan interfaces, driven through
//! `dsmc demo` (CLI and library) or started by hand. Each test uses its own
//! pair of private vcan interfaces, so it cannot see another test's frames.
//!
//! Tolerances (stated once, used below):
//! * settling: the bus run's 2 % settling time is within `SETTLE_TOL` = 3 h of
//!   the simulation's, and |e| stays inside the same 2 % band from
//!   t_sim + 3 h to the end;
//! * constant delay, measured independently by candump on both interfaces
//!   (kernel RX stamps): the gateway hop of each sensor and command frame has
//!   a median within [configured − 0.2 ms, configured + 3 ms] (the gateway
//!   never releases early; its timer wakes late by 0.5–3.6 ms in the emulated
//!   VM on a loaded host, docs/gateway.md), and the gateway's own statistics
//!   agree with candump's median within 0.5 ms; the controller's τsc(k) equals the on-wire delay of sample k (its
//!   arrival on the controller side minus the sample instant in the frame)
//!   within 0.5 ms for 90 % of the samples; the actuator's τca median lies
//!   within [configured − 0.2 ms, configured + 3 ms]. The end-to-end τsc is
//!   the configured delay plus the plant's own send latency (wake-up after
//!   the sample instant), which candump shows and the test reports;
//! * Bernoulli loss p: dropped count within the two-sided 99.9 % normal
//!   approximation of Binomial(n, p), n·p ± 3.29·sqrt(n·p·(1−p)).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use dsmc_can::closedloop::trace::{TraceRow, read_trace};
use dsmc_can::demo::{self, DemoOptions, DemoReport};

use crate::common::{ChildGuard, TempVcan, candump, dsmc_bin, parse_log, project_dir};

/// The daemons are timing-sensitive: one end-to-end loop at a time.
static ONE_LOOP: Mutex<()> = Mutex::new(());

const H: f64 = 0.03;
const SETTLE_TOL: f64 = 3.0 * H;
const TAU: f64 = 0.0064;

pub(crate) fn lock() -> std::sync::MutexGuard<'static, ()> {
    ONE_LOOP.lock().unwrap_or_else(|e| e.into_inner())
}

fn pair() -> (TempVcan, TempVcan) {
    (TempVcan::new(), TempVcan::new())
}

/// `dsmc demo` through the library on private interfaces a, b.
fn run_demo(a: &str, b: &str, out: &Path, seconds: f64, sets: &[&str]) -> DemoReport {
    let mut o = DemoOptions::new(out, dsmc_bin());
    o.seconds = Some(seconds);
    o.no_plots = true;
    // SCHED_FIFO in the VM (root): the daemons preempt candump and the tests.
    o.rt = true;
    o.set = vec![format!("gateway.a={a:?}"), format!("gateway.b={b:?}")];
    o.set.extend(sets.iter().map(|s| s.to_string()));
    match demo::run(&o) {
        Ok(r) => r,
        Err(e) => panic!("dsmc demo failed: {e:#}"),
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Delays (s) measured on the bus: finite values only.
fn finite(v: impl Iterator<Item = f64>) -> Vec<f64> {
    v.filter(|x| x.is_finite()).collect()
}

/// Median of `d` within [configured − 0.2 ms, configured + `slack`].
fn assert_constant_delay(what: &str, mut d: Vec<f64>, configured: f64, slack: f64) -> f64 {
    assert!(d.len() >= 20, "{what}: only {} measured delays", d.len());
    let m = median(&mut d);
    assert!(
        m >= configured - 2e-4 && m <= configured + slack,
        "{what}: median {:.3} ms vs configured {:.3} ms (+{:.1} ms allowed)",
        m * 1e3,
        configured * 1e3,
        slack * 1e3
    );
    m
}

/// Kernel RX time (ns) of a candump line.
fn t_ns(f: &crate::common::LogFrame) -> i64 {
    (f.time * 1e9).round() as i64
}

/// Per frame kind: (on-wire hop delay a→b of each frame, matched by ID and
/// payload; for sensor frames also (seq, arrival on b − sample instant)).
fn hops(
    from: &[crate::common::LogFrame],
    to: &[crate::common::LogFrame],
    ids: std::ops::RangeInclusive<u32>,
) -> (Vec<f64>, Vec<(u8, f64)>) {
    use std::collections::HashMap;
    let mut sent: HashMap<(u32, Vec<u8>), i64> = HashMap::new();
    for f in from.iter().filter(|f| ids.contains(&f.id)) {
        sent.entry((f.id, f.data.clone())).or_insert(t_ns(f));
    }
    let (mut hop, mut age) = (Vec::new(), Vec::new());
    for f in to.iter().filter(|f| ids.contains(&f.id)) {
        if let Some(t0) = sent.get(&(f.id, f.data.clone())) {
            hop.push((t_ns(f) - t0) as f64 * 1e-9);
        }
        if (0x108..=0x10F).contains(&f.id) && f.data.len() == 8 {
            // byte 0 = seq, bytes 1..4 = 20-bit µs stamp of the sample instant (docs/protocol.md)
            let map = dsmc_can::can::IdMap::default();
            let id = socketcan::Id::Standard(socketcan::StandardId::new(f.id as u16).unwrap());
            if let Ok(dsmc_can::can::Message::Sensor(sf)) = dsmc_can::can::Message::decode_frame(
                &dsmc_can::can::WireFrame::new(id, false, &f.data),
                &map,
            ) {
                age.push((
                    sf.seq,
                    dsmc_can::can::frame::stamp_delay_ns(sf.t_us, t_ns(f)) as f64 * 1e-9,
                ));
            }
        }
    }
    (hop, age)
}

/// The bus run of a `dsmc demo` against its `dsmc sim` (the comparison this
/// file's header describes): both stable, settling within `SETTLE_TOL`, and
/// |e| inside the simulation's band once it settled. The bus rows of the
/// periods both runs have.
pub(crate) fn assert_settles_like_the_simulation(r: &DemoReport) -> Vec<&TraceRow> {
    let c = r
        .comparison
        .as_ref()
        .unwrap_or_else(|| panic!("no comparison: {:?}", r.warnings));
    assert!(
        c.sim.stable && c.bus.stable,
        "verdicts: bus {} / sim {}\n{}",
        c.bus.verdict,
        c.sim.verdict,
        r.text()
    );
    let (tb, ts) = (
        c.bus.settling_time.expect("bus run never settles"),
        c.sim.settling_time.expect("simulation never settles"),
    );
    assert!(
        (tb - ts).abs() <= SETTLE_TOL,
        "settling bus {tb:.3} s vs sim {ts:.3} s (tolerance {SETTLE_TOL} s)\n{}",
        r.text()
    );
    let band = c.sim.settling_band;
    // settling times count from the step; the window starts when the sim settled
    let settled_at = c.sim.settled_at.expect("simulation settles");
    let window: Vec<&TraceRow> = r
        .bus_rows
        .iter()
        .filter(|row| (row.k as usize) < c.common_periods)
        .collect();
    for row in window.iter().filter(|row| row.t >= settled_at + SETTLE_TOL) {
        assert!(
            row.e.abs() <= band,
            "bus |e| = {} > band {band} at t = {} (sim settled at {settled_at})",
            row.e.abs(),
            row.t
        );
    }
    window
}

#[test]
fn e2e_dc_motor_loop_over_the_gateway_settles_like_the_simulation() {
    let _g = lock();
    let (a, b) = pair();
    let tmp = tempfile::tempdir().unwrap();
    // Independent witnesses of the traffic: candump on both sides.
    let dump_a = candump(&a.name, &[]);
    let dump_b = candump(&b.name, &[]);
    let r = run_demo(&a.name, &b.name, tmp.path(), 3.0, &[]);
    let window = assert_settles_like_the_simulation(&r);
    // The actuator's τca (plant trace); τsc is checked against candump below.
    let tca = finite(window.iter().filter(|r| !r.lost_ca).map(|r| r.tau_ca));
    assert_constant_delay("actuator tau_ca", tca, TAU, 3e-3);
    let ab = r.frames.gateway_ab.expect("gateway a->b counters");
    assert_eq!(ab.dropped, 0, "no loss configured");
    assert!(
        r.stop.plant_went_safe,
        "plant did not end at its safe input: {:?}",
        r.stop
    );

    // candump saw the same traffic on both sides; cantools decodes all of it.
    std::thread::sleep(Duration::from_millis(100));
    let mut logs = String::new();
    let mut counts = Vec::new();
    let mut caps = Vec::new();
    for d in [dump_a, dump_b] {
        let pid = d.pid();
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(pid as i32),
            nix::sys::signal::Signal::SIGINT,
        );
        let (out, _) = d.finish(Duration::from_secs(5));
        let frames = parse_log(&out.stdout);
        counts.push(
            frames
                .iter()
                .filter(|f| (0x108..=0x10F).contains(&f.id))
                .count(),
        );
        logs += &String::from_utf8_lossy(&out.stdout);
        caps.push(frames);
    }
    // Delays seen on the wire by candump: the gateway hop per direction ...
    let (hop_sc, age_b) = hops(&caps[0], &caps[1], 0x108..=0x10F);
    let (hop_ca, _) = hops(&caps[1], &caps[0], 0x104..=0x107);
    let m_sc = assert_constant_delay("gateway hop a->b (candump)", hop_sc, TAU, 3e-3);
    let m_ca = assert_constant_delay("gateway hop b->a (candump)", hop_ca, TAU, 3e-3);
    for (own, wire, dir) in [
        (&r.delays.gateway_ab, m_sc, "a->b"),
        (&r.delays.gateway_ba, m_ca, "b->a"),
    ] {
        let p50 = own
            .as_ref()
            .and_then(|v| v.get("p50_ms"))
            .and_then(|v| v.as_f64())
            .expect("gateway delay stats");
        assert!(
            (p50 - wire * 1e3).abs() <= 0.5,
            "gateway {dir}: its own p50 {p50:.3} ms vs candump {:.3} ms",
            wire * 1e3
        );
    }
    let mut send_latency: Vec<f64> = caps[0]
        .iter()
        .filter(|f| (0x108..=0x10F).contains(&f.id))
        .filter_map(|f| {
            let id = socketcan::Id::Standard(socketcan::StandardId::new(f.id as u16)?);
            match dsmc_can::can::Message::decode_frame(
                &dsmc_can::can::WireFrame::new(id, false, &f.data),
                &dsmc_can::can::IdMap::default(),
            ) {
                Ok(dsmc_can::can::Message::Sensor(sf)) => {
                    Some(dsmc_can::can::frame::stamp_delay_ns(sf.t_us, t_ns(f)) as f64 * 1e-9)
                }
                _ => None,
            }
        })
        .collect();
    let lat = median(&mut send_latency);
    eprintln!(
        "on the wire: gateway hop a->b p50 {:.3} ms, b->a p50 {:.3} ms; plant send latency p50 {:.3} ms",
        m_sc * 1e3,
        m_ca * 1e3,
        lat * 1e3
    );
    // ... and the controller's τsc(k) is the on-wire age of sample k on its side.
    let mut age_by_seq: std::collections::HashMap<u8, Vec<f64>> = std::collections::HashMap::new();
    for (q, a) in age_b {
        age_by_seq.entry(q).or_default().push(a);
    }
    let (mut ok, mut n) = (0, 0);
    for row in window.iter().filter(|r| r.tau_sc.is_finite()) {
        // seq repeats every 256 periods: a 3 s run has each at most once.
        if let Some(ages) = age_by_seq.get(&(row.k as u8)) {
            n += 1;
            if ages.iter().any(|a| (a - row.tau_sc).abs() <= 5e-4) {
                ok += 1;
            }
        }
    }
    assert!(
        n >= 50 && ok * 10 >= n * 9,
        "controller tau_sc equals the on-wire delay (±0.5 ms) for only {ok} of {n} samples"
    );
    assert!(
        counts[0] >= 2 * 90,
        "candump saw {} sensor frames on {}",
        counts[0],
        a.name
    );
    assert_eq!(
        counts[0], counts[1],
        "sensor frames on {} vs forwarded to {}",
        a.name, b.name
    );
    let decoded = cantools_decode(&logs);
    let names: Vec<&str> = decoded
        .iter()
        .filter_map(|v| v.get("name").and_then(|n| n.as_str()))
        .collect();
    for want in [
        "SENSOR_0",
        "SENSOR_1",
        "COMMAND_0",
        "STATUS_PLANT",
        "STATUS_CONTROLLER",
        "DELAY_REPORT",
    ] {
        assert!(
            names.contains(&want),
            "cantools decoded no {want} (got {} frames)",
            names.len()
        );
    }
    let unknown: Vec<&serde_json::Value> = decoded
        .iter()
        .filter(|v| v.get("error").is_some())
        .collect();
    assert!(
        unknown.is_empty(),
        "frames cantools could not decode: {unknown:?}"
    );
    // The decoded commands are the controller's: every u it logged was on the bus.
    let bus_u: Vec<f64> = decoded
        .iter()
        .filter(|v| v["name"] == "COMMAND_0")
        .filter_map(|v| {
            v["signals"]
                .get("U")
                .or_else(|| v["signals"].get("u"))
                .and_then(|x| x.as_f64())
        })
        .collect();
    assert!(
        !bus_u.is_empty(),
        "no u signal in decoded COMMAND_0 frames: {:?}",
        decoded.iter().find(|v| v["name"] == "COMMAND_0")
    );
    let logged_u = finite(window.iter().map(|r| r.u));
    let on_bus = logged_u
        .iter()
        .filter(|u| bus_u.iter().any(|b| (*b as f32) == (**u as f32)))
        .count();
    assert!(
        on_bus * 10 >= logged_u.len() * 9,
        "only {on_bus} of {} logged u values were decoded from the bus",
        logged_u.len()
    );
}

/// Decode a candump -L log with cantools + dbc/dsmc.dbc: one JSON object per
/// frame: {"name", "signals"} or {"id", "error"}.
pub(crate) fn cantools_decode(log: &str) -> Vec<serde_json::Value> {
    const SCRIPT: &str = r###"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for line in sys.stdin:
    p = line.split()
    if len(p) != 3:
        continue
    fid, _, data = p[2].partition("#")
    if data.startswith("#"):
        data = data[2:]
    try:
        m = db.get_message_by_frame_id(int(fid, 16))
        out.append({"name": m.name, "signals": m.decode(bytes.fromhex(data), decode_choices=False)})
    except Exception as e:
        out.append({"id": fid, "error": repr(e)})
json.dump(out, sys.stdout)
"###;
    let dbc = project_dir().join("dbc/dsmc.dbc");
    let out = crate::python::run_script(SCRIPT, &[dbc.as_os_str()], log);
    serde_json::from_slice(&out).expect("cantools JSON")
}

#[test]
fn e2e_bernoulli_loss_drop_count_is_binomial() {
    let _g = lock();
    let (a, b) = pair();
    let tmp = tempfile::tempdir().unwrap();
    let p = 0.2;
    let dump_a = candump(&a.name, &[]);
    let dump_b = candump(&b.name, &[]);
    let r = run_demo(
        &a.name,
        &b.name,
        tmp.path(),
        3.0,
        &[&format!("network.sc.loss={{kind=\"bernoulli\",p={p}}}")],
    );
    std::thread::sleep(Duration::from_millis(100));
    let mut sensor = Vec::new();
    for d in [dump_a, dump_b] {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(d.pid() as i32),
            nix::sys::signal::Signal::SIGINT,
        );
        let (out, _) = d.finish(Duration::from_secs(5));
        sensor.push(
            parse_log(&out.stdout)
                .iter()
                .filter(|f| (0x108..=0x10F).contains(&f.id))
                .count() as f64,
        );
    }
    // Counted by candump on both sides: sent by the plant vs forwarded by the gateway.
    let (n, fwd) = (sensor[0], sensor[1]);
    let dropped = n - fwd;
    let (mean, sd) = (n * p, (n * p * (1.0 - p)).sqrt());
    assert!(n >= 150.0, "only {n} sensor frames sent");
    assert!(
        (dropped - mean).abs() <= 3.29 * sd,
        "dropped {dropped} of {n} sensor frames; Binomial(n, {p}) 99.9 % interval {:.0} ± {:.0}",
        mean,
        3.29 * sd
    );
    // The gateway's own counters agree with what it did to all a->b frames.
    let ab = r.frames.gateway_ab.expect("gateway a->b counters");
    let (na, pa) = (ab.received as f64, ab.dropped as f64);
    assert!(
        (pa - na * p).abs() <= 3.29 * (na * p * (1.0 - p)).sqrt(),
        "gateway dropped {pa} of {na}"
    );
    assert_eq!(
        ab.received,
        ab.forwarded + ab.dropped,
        "gateway a->b: received = forwarded + dropped"
    );
    // The controller noticed: incomplete or lost samples.
    let lost: usize = r.bus_rows.iter().filter(|row| row.lost_sc > 0).count();
    let ctl_lost = r.frames.controller_samples_lost.unwrap_or(0.0);
    assert!(
        lost > 0 || ctl_lost > 0.0,
        "the controller saw no loss at p = {p}"
    );
}

#[test]
fn e2e_controller_alpha_follows_a_changing_delay() {
    let _g = lock();
    let (a, b) = pair();
    let tmp = tempfile::tempdir().unwrap();
    // Replayed per sample: 3 ms for 30 samples, then 15 ms for 30, looping.
    let mut values = vec![0.003; 30];
    values.extend(vec![0.015; 30]);
    let trace = format!("network.sc.delay={{kind=\"trace\",values={values:?}}}");
    let r = run_demo(
        &a.name,
        &b.name,
        tmp.path(),
        3.0,
        &[&trace, "gateway.granularity=\"sample\""],
    );
    let ctl = demo::compare::ControllerLog::read(&r.files.controller_log).expect("controller log");
    let (tsc, alpha, src) = (
        ctl.f64s("tau_sc").unwrap(),
        ctl.f64s("alpha").unwrap(),
        ctl.strs("tau_source").unwrap(),
    );
    let (mut low, mut high) = (Vec::new(), Vec::new());
    for i in 0..tsc.len() {
        if src[i] != "timestamp" || !alpha[i].is_finite() {
            continue;
        }
        // α(k) is recomputed every period from the τsc measured for that sample.
        let tp = tsc[i] / H;
        assert!(
            (alpha[i] - tp / (tp + 1.0)).abs() < 1e-9,
            "row {i}: alpha {} but tau_sc {} gives {}",
            alpha[i],
            tsc[i],
            tp / (tp + 1.0)
        );
        if tsc[i] < 0.009 {
            low.push(alpha[i]);
        } else {
            high.push(alpha[i]);
        }
    }
    assert!(
        low.len() >= 15 && high.len() >= 15,
        "delay did not switch: {} samples near 3 ms, {} near 15 ms",
        low.len(),
        high.len()
    );
    let (ml, mh) = (median(&mut low), median(&mut high));
    let a3 = 0.1 / 1.1; // τ' = 3/30
    let a15 = 0.5 / 1.5; // τ' = 15/30
    // The measured τsc adds the plant's send latency and the gateway's
    // release latency (1–4 ms in the emulated VM) to the replayed value:
    // allow up to +6 ms, and the two levels must stay well apart.
    let a = |ms: f64| (ms / 30.0) / (ms / 30.0 + 1.0);
    assert!(
        ml >= a3 - 0.005 && ml <= a(9.0),
        "alpha at 3 ms: median {ml} (expected {a3:.4} .. {:.4})",
        a(9.0)
    );
    assert!(
        mh >= a15 - 0.005 && mh <= a(21.0),
        "alpha at 15 ms: median {mh} (expected {a15:.4} .. {:.4})",
        a(21.0)
    );
    assert!(
        mh - ml >= 0.15,
        "alpha levels {ml:.4} and {mh:.4} too close (expected a step of {:.4})",
        a15 - a3
    );
    // The switches happen during the run, several times.
    let switches = tsc
        .windows(2)
        .filter(|w| (w[0] < 0.009) != (w[1] < 0.009))
        .count();
    assert!(switches >= 2, "tau_sc switched {switches} times");
}

/// Start `dsmc ARGS`, output to `log`; returns once it has opened its CAN
/// sockets on every interface in `ifaces`.
fn spawn(args: &[&str], log: &Path, ifaces: &[&str]) -> ChildGuard {
    let before: Vec<usize> = ifaces.iter().map(|i| crate::common::receivers(i)).collect();
    let f = std::fs::File::create(log).unwrap();
    let g = ChildGuard::spawn(
        Command::new(dsmc_bin())
            .args(args)
            .stdin(Stdio::null())
            .stdout(f.try_clone().unwrap())
            .stderr(f),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while ifaces
        .iter()
        .zip(&before)
        .any(|(i, b)| crate::common::receivers(i) <= *b)
    {
        assert!(
            Instant::now() < deadline,
            "{args:?} never opened its sockets:\n{}",
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    g
}

fn rows(p: &Path) -> Vec<TraceRow> {
    match std::fs::File::open(p) {
        Ok(f) => read_trace(std::io::BufReader::new(f))
            .map(|(_, r)| r)
            .unwrap_or_default(),
        Err(_) => Vec::new(),
    }
}

fn wait_rows(p: &Path, n: usize, what: &str) -> Vec<TraceRow> {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let r = rows(p);
        if r.len() >= n {
            return r;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: plant trace has {} of {n} rows",
            r.len()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn e2e_killed_controller_plant_holds_then_goes_safe_and_restart_recovers() {
    let _g = lock();
    let (a, b) = pair();
    let tmp = tempfile::tempdir().unwrap();
    let cfg = project_dir().join("examples/demo.toml");
    let cfg = cfg.to_str().unwrap();
    let p = |n: &str| -> PathBuf { tmp.path().join(n) };
    let trace = p("plant.csv");
    let gw = spawn(
        &[
            "gateway", "--config", cfg, "--a", &a.name, "--b", &b.name, "--rt",
        ],
        &p("gateway.log"),
        &[&a.name, &b.name],
    );
    let ctl_cmd = ["controller", "--config", cfg, "--can", &b.name, "--rt"];
    let ctl = spawn(&ctl_cmd, &p("controller1.log"), &[&b.name]);
    let plant = spawn(
        &[
            "plant",
            "--config",
            cfg,
            "--can",
            &a.name,
            "--trace",
            trace.to_str().unwrap(),
            "--rt",
        ],
        &p("plant.log"),
        &[&a.name],
    );
    // 1.5 s of closed loop, then SIGKILL: no safe command, the plant is on its own.
    let before = wait_rows(&trace, 50, "closed loop").len();
    drop(ctl);
    let killed_at = rows(&trace).len();
    // hold_timeout_periods = 5: wait well past it, then restart the controller.
    wait_rows(&trace, killed_at + 15, "controller dead");
    let restarted_at = rows(&trace).len();
    let ctl2 = spawn(&ctl_cmd, &p("controller2.log"), &[&b.name]);
    // Wait for commands to come back (process start-up may take seconds
    // under emulation), then 1.5 s more of closed loop.
    let deadline = Instant::now() + Duration::from_secs(30);
    let all = loop {
        let r = rows(&trace);
        if let Some(back) = (restarted_at.min(r.len())..r.len()).find(|&i| !r[i].lost_ca)
            && r.len() >= back + 50
        {
            break r;
        }
        assert!(
            Instant::now() < deadline,
            "no command reached the plant within 30 s of the restart"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    drop(ctl2);
    drop(plant);
    drop(gw);
    let log = std::fs::read_to_string(p("plant.log")).unwrap_or_default();
    let others = || {
        ["controller1.log", "gateway.log"]
            .iter()
            .map(|n| {
                format!(
                    "--- {n}:\n{}",
                    std::fs::read_to_string(p(n)).unwrap_or_default()
                )
            })
            .collect::<Vec<_>>()
            .join("\n")
    };

    // A hiccup of the emulated machine may cost a period or two; not more.
    let missing = all[..before].iter().skip(2).filter(|r| r.lost_ca).count();
    assert!(
        missing * 100 <= before * 15,
        "{missing} of {before} periods without a command for their sample while the controller \
         ran:\n--- plant.log:\n{log}\n{}",
        others()
    );
    // The outage: a run of periods without a command, starting near the kill.
    let start = (before.saturating_sub(2)..restarted_at + 5)
        .find(|&i| all[i].lost_ca)
        .expect("no period without a command after the kill");
    let end = (start..all.len())
        .find(|&i| !all[i].lost_ca)
        .expect("commands never came back after the restart");
    assert!(end - start >= 10, "outage of only {} periods", end - start);
    let held = all[start - 1].u_a;
    let out = &all[start..end];
    // First: the last input is held (1.5 .. 5 periods), then the safe input 0.
    assert!(
        out[0].u_a == held,
        "first period without a command applies {} (held input was {held})",
        out[0].u_a
    );
    let safe_from = out
        .iter()
        .position(|r| r.u_a == 0.0)
        .expect("the plant never applied the safe input");
    assert!(
        (1..=6).contains(&safe_from),
        "safe input after {safe_from} periods without a command (hold_timeout_periods = 5)"
    );
    // Kept while no controller runs. Once the restarted one sends, its first
    // commands may name an older sample (the row then stays lost_ca, but
    // u_a changes), so the rows from the restart on do not tell.
    let left_safe = out[safe_from..]
        .iter()
        .position(|r| r.u_a != 0.0)
        .map_or(end, |i| start + safe_from + i);
    assert!(
        left_safe >= restarted_at,
        "safe input left at row {left_safe}, before the controller was restarted (row {restarted_at})"
    );
    assert!(
        log.contains("holding") && log.contains("safe input"),
        "plant log lacks the hold/safe messages:\n{log}"
    );
    // Recovery: commands every period again and the output back at the reference.
    let rec = &all[end..];
    let missing = rec.iter().skip(3).filter(|r| r.lost_ca).count();
    assert!(
        missing * 10 <= rec.len(),
        "{missing} of {} periods without a command after the restart",
        rec.len()
    );
    let last = rec.last().unwrap();
    assert!(
        last.e.abs() <= 0.02 * last.r.abs().max(1.0),
        "not back at the reference 1.5 s after the restart: e = {}",
        last.e
    );
}

#[test]
fn e2e_dsmc_demo_cli_three_seconds() {
    let _g = lock();
    let (a, b) = pair();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = Command::new(dsmc_bin())
        // Plots are left out here: PNG rendering of a debug build takes minutes
        // under emulation (tests/demo_figures.rs draws them on the host).
        .args([
            "demo",
            "--seconds",
            "3",
            "--no-plots",
            "--rt",
            "--out",
            out.to_str().unwrap(),
        ])
        .args([
            "--set",
            &format!("gateway.a={:?}", a.name),
            "--set",
            &format!("gateway.b={:?}", b.name),
        ])
        .stdin(Stdio::null())
        .output()
        .expect("run dsmc demo");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "dsmc demo failed ({}):\n{stdout}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    for want in [
        "tracking",
        "IAE ratio bus/sim",
        "tau_sc configured constant 6.400 ms",
        "gateway a->b: received",
        "went safe",
    ] {
        assert!(stdout.contains(want), "summary lacks {want:?}:\n{stdout}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("demo.json")).unwrap()).unwrap();
    assert_eq!(json["comparison"]["bus"]["stable"], true, "{stdout}");
    for f in [
        "bus/plant_trace.csv",
        "bus/controller.csv",
        "bus/gateway_stats.json",
        "bus/bus.log",
        "sim/trace.csv",
        "summary.txt",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
}

#[test]
fn e2e_demo_reports_a_missing_interface_clearly() {
    let _g = lock();
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(dsmc_bin())
        .args([
            "demo",
            "--seconds",
            "1",
            "--out",
            tmp.path().to_str().unwrap(),
            "--set",
            "gateway.a=\"nosuch0\"",
            "--set",
            "gateway.b=\"nosuch1\"",
            "--no-create",
        ])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    if o.status.success() {
        let _ = Command::new("ip").args(["link", "del", "nosuch0"]).status();
        let _ = Command::new("ip").args(["link", "del", "nosuch1"]).status();
        panic!("--no-create must not create interfaces:\n{err}");
    }
    assert_eq!(
        o.status.code(),
        Some(3),
        "exit code for a missing interface: {err}"
    );
    assert!(
        err.contains("nosuch0") && err.contains("vcan-up"),
        "unhelpful error: {err}"
    );
}
