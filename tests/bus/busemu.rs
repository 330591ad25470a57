//! `dsmc bus` live on vcan (issue 14 item 3): every node on its own private vcan
//! interface, the emulator between them. Peers are real: the test's raw sockets, cangen,
//! cansend and candump. Checked by behaviour, never by a time: the order and count of frames
//! against the bus model fed with the writers' kernel stamps (candump on the writing
//! interface), error frames and bus-off as candump sees them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dsmc_can::net::canbus::timing::{INTERMISSION_BITS, exact_bits};
use dsmc_can::net::canbus::{Bus, BusSpec, EventKind, Frame, Id, NodeId, NodeSpec};
use socketcan::{CanFrame, EmbeddedFrame, Socket, StandardId};

use crate::common::*;
use crate::harness::{STARTUP, fast_dsmc};

/// A running `dsmc bus`.
struct Emulator {
    g: Option<ChildGuard>,
    err: PathBuf,
    json: PathBuf,
}

impl Emulator {
    /// `dsmc bus --node N=IF ... <args> --stats-json` in `dir`, listening on every interface.
    fn start(dir: &Path, nodes: &[(&str, &str)], args: &[&str]) -> Emulator {
        let err = dir.join("bus.err");
        let json = dir.join("bus.json");
        let before: Vec<usize> = nodes.iter().map(|(_, i)| receivers(i)).collect();
        let mut cmd = Command::new(fast_dsmc());
        cmd.arg("bus");
        for (n, i) in nodes {
            cmd.arg("--node").arg(format!("{n}={i}"));
        }
        cmd.args(args)
            .arg("--stats-json")
            .arg(&json)
            .args(["--summary-every", "1s"])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(dir.join("bus.out")).unwrap())
            .stderr(std::fs::File::create(&err).unwrap());
        let e = Emulator {
            g: Some(ChildGuard::spawn(&mut cmd)),
            err,
            json,
        };
        let t = Instant::now();
        while !(nodes
            .iter()
            .zip(&before)
            .all(|((_, i), b)| receivers(i) > *b)
            && e.stderr().contains("(ready)"))
        {
            assert!(
                t.elapsed() < STARTUP,
                "dsmc bus never started:\n{}",
                e.stderr()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        e
    }
    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }
    /// SIGTERM; its `--stats-json`.
    fn stop(mut self) -> serde_json::Value {
        let g = self.g.take().unwrap();
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(g.pid() as i32, libc::SIGTERM) };
        let (out, exited) = g.finish(PATIENCE);
        assert!(
            exited && out.status.success(),
            "dsmc bus: {}",
            self.stderr()
        );
        let text = std::fs::read_to_string(&self.json)
            .unwrap_or_else(|e| panic!("no {}: {e}\n{}", self.json.display(), self.stderr()));
        serde_json::from_str(&text).unwrap()
    }
}

fn t_ns(f: &LogFrame) -> u64 {
    (f.time * 1e9).round() as u64
}

/// The delivery order of the model for frames submitted by node 0 (priority queue, or
/// `queue`) at the candump stamps of `written`, with one listening node.
fn model_order(bitrate: u32, queue: &NodeSpec, written: &[LogFrame]) -> Vec<(u32, Vec<u8>)> {
    let mut bus = Bus::new(&BusSpec::classic(bitrate), 0).unwrap();
    bus.add_node(queue).unwrap();
    bus.add_node(&NodeSpec::default()).unwrap();
    let t0 = written.first().map_or(0, t_ns);
    let mut order = Vec::new();
    for (i, f) in written.iter().enumerate() {
        let frame = Frame::data(Id::standard(f.id).unwrap(), &f.data).unwrap();
        bus.submit(t_ns(f) - t0 + 1_000, NodeId(0), frame, i as u64)
            .unwrap();
    }
    bus.advance_to(u64::MAX / 2);
    for e in bus.events() {
        if let EventKind::Delivered { frame, .. } = e.kind {
            order.push((frame.id().raw(), frame.payload().to_vec()));
        }
    }
    order
}

fn counts(frames: &[(u32, Vec<u8>)]) -> BTreeMap<u32, usize> {
    let mut m = BTreeMap::new();
    for (id, _) in frames {
        *m.entry(*id).or_default() += 1;
    }
    m
}

#[test]
fn busemu_a_burst_arrives_in_arbitration_order_none_lost() {
    let _g = crate::e2e::lock();
    let (a, b) = (TempVcan::new(), TempVcan::new());
    let dir = tempfile::tempdir().unwrap();
    // 10 kbit/s: an 8-byte frame is on the wire 11-13.5 ms, so a burst written in a tight
    // loop is queued while its first frame is sent
    let emu = Emulator::start(
        dir.path(),
        &[("tx", &a.name), ("rx", &b.name)],
        &["--bitrate", "10000", "--queue", "priority", "--depth", "64"],
    );
    let (dump_a, dump_b) = (
        candump(&a.name, &["-n", "24"]),
        candump(&b.name, &["-n", "24"]),
    );
    // 8 IDs written highest first, three rounds (the round in byte 0)
    let sock = socketcan::CanSocket::open(&a.name).unwrap();
    let mut written_order = Vec::new();
    for round in 0..3u8 {
        for id in (0..8u16).rev().map(|i| 0x100 + 0x40 * i) {
            let f = CanFrame::new(
                StandardId::new(id).unwrap(),
                &[round, 0x5A, 0xA5, 3, 4, 5, 6, 7],
            )
            .unwrap();
            sock.write_frame(&f).unwrap();
            written_order.push(u32::from(id));
        }
    }
    let (out_a, _) = dump_a.finish(PATIENCE);
    let (out_b, done) = dump_b.finish(Duration::from_secs(30));
    let written = parse_log(&out_a.stdout);
    let got: Vec<(u32, Vec<u8>)> = parse_log(&out_b.stdout)
        .into_iter()
        .map(|f| (f.id, f.data))
        .collect();
    let stats = emu.stop();
    assert!(done, "rx saw {} of 24 frames: {got:?}", got.len());
    assert_eq!(written.len(), 24);
    let want = model_order(10_000, &NodeSpec::default(), &written);
    eprintln!(
        "written {written_order:x?}\ndelivered {:x?}",
        got.iter().map(|g| g.0).collect::<Vec<_>>()
    );
    assert_eq!(
        got, want,
        "delivery order vs the model fed with the write stamps"
    );
    assert_ne!(
        got.iter().map(|g| g.0).collect::<Vec<_>>(),
        written_order,
        "arbitration reordered nothing"
    );
    assert_eq!(
        counts(&got).values().copied().collect::<Vec<_>>(),
        vec![3; 8]
    );
    assert_eq!(stats["frames"], 24);
    assert_eq!(stats["emulator"]["refused_queue_full"], 0);
    for id in &stats["ids"].as_array().unwrap()[..] {
        assert_eq!(id["delivered"], 3, "{id}");
    }
}

#[test]
fn busemu_cangen_frames_all_arrive_counts_per_id_match() {
    let _g = crate::e2e::lock();
    let (a, b) = (TempVcan::new(), TempVcan::new());
    let dir = tempfile::tempdir().unwrap();
    let emu = Emulator::start(
        dir.path(),
        &[("gen", &a.name), ("rx", &b.name)],
        &[
            "--bitrate",
            "500000",
            "--queue",
            "priority",
            "--depth",
            "256",
        ],
    );
    let n = 200;
    let (dump_a, dump_b) = (
        candump(&a.name, &["-n", &n.to_string()]),
        candump(&b.name, &["-n", &n.to_string()]),
    );
    // random IDs and lengths, 1 ms apart, from can-utils
    run_ok(
        "cangen",
        &[
            &a.name,
            "-I",
            "r",
            "-L",
            "r",
            "-D",
            "r",
            "-g",
            "1",
            "-n",
            &n.to_string(),
        ],
    );
    let (out_a, _) = dump_a.finish(PATIENCE);
    let (out_b, done) = dump_b.finish(Duration::from_secs(30));
    let written: Vec<(u32, Vec<u8>)> = parse_log(&out_a.stdout)
        .into_iter()
        .map(|f| (f.id, f.data))
        .collect();
    let got: Vec<(u32, Vec<u8>)> = parse_log(&out_b.stdout)
        .into_iter()
        .map(|f| (f.id, f.data))
        .collect();
    let stats = emu.stop();
    assert!(done, "rx saw {} of {n}", got.len());
    assert_eq!(written.len(), n);
    assert_eq!(counts(&got), counts(&written), "frames per ID");
    let mut a_sorted = written.clone();
    let mut b_sorted = got.clone();
    a_sorted.sort();
    b_sorted.sort();
    assert_eq!(a_sorted, b_sorted, "every frame, payload and all");
    assert_eq!(stats["frames"], n);
    eprintln!(
        "cangen {n} frames: bus load {:.3}, release late {}",
        stats["load"], stats["release_late"]
    );
}

/// `candump -L -n N IFACE,0:0,#FFFFFFFF`: data and error frames (candump's `-e` does not go
/// with `-L`), listening when this returns.
fn candump_errors(iface: &str, n: usize) -> ChildGuard {
    let before = receivers(iface);
    let g = ChildGuard::spawn(
        Command::new("candump")
            .args([
                "-L",
                "-n",
                &n.to_string(),
                &format!("{iface},0:0,#FFFFFFFF"),
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    wait_for_receivers(iface, before, "candump");
    g
}

fn count_errors(frames: &[LogFrame]) -> (usize, usize) {
    let err: Vec<&LogFrame> = frames
        .iter()
        .filter(|f| f.extended && f.id & libc::CAN_ERR_FLAG != 0)
        .collect();
    (err.len(), frames.len() - err.len())
}

#[test]
fn busemu_an_error_burst_gives_error_frames_and_bus_off_takes_the_node_off() {
    let _g = crate::e2e::lock();
    let (p, c, o) = (TempVcan::new(), TempVcan::new(), TempVcan::new());
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bus.toml");
    // every transmission of node 0 (plant) fails for 100 s: a local fault; no recovery
    std::fs::write(
        &cfg,
        "[bus]\nbitrate = 125000\n\
         plant_node = { queue = \"priority\", depth = 16, recovery = { kind = \"manual\" } }\n\
         errors = { bursts = [{ from_ns = 0, to_ns = 100000000000, node = 0 }] }\n",
    )
    .unwrap();
    let emu = Emulator::start(
        dir.path(),
        &[("plant", &p.name), ("ctrl", &c.name), ("other", &o.name)],
        &["--config", cfg.to_str().unwrap()],
    );
    // plant: its own frame, 31 bit errors, warning, passive, bus-off; ctrl: 32 error
    // flags, then the other node's 5 frames
    let dump_p = candump_errors(&p.name, 35);
    let dump_c = candump_errors(&c.name, 37);
    cansend(&p.name, "123#11");
    let (out_p, done_p) = dump_p.finish(Duration::from_secs(30));
    assert!(
        done_p,
        "plant side:\n{}",
        String::from_utf8_lossy(&out_p.stdout)
    );
    let seen_p = parse_log(&out_p.stdout);
    // after bus-off: the plant's write is refused, the other node's frames reach ctrl only
    cansend(&p.name, "124#22");
    let late_p = candump_errors(&p.name, 1);
    for i in 0..5 {
        cansend(&o.name, &format!("400#{i:02X}"));
    }
    let (out_c, done_c) = dump_c.finish(Duration::from_secs(30));
    let (late, late_exit) = late_p.finish(Duration::from_secs(2));
    let stats = emu.stop();
    assert!(
        done_c,
        "ctrl side:\n{}",
        String::from_utf8_lossy(&out_c.stdout)
    );
    let seen_c = parse_log(&out_c.stdout);
    assert_eq!(
        count_errors(&seen_p),
        (34, 1),
        "plant: 34 error frames + its own 0x123"
    );
    // the plant's view: TX bit errors, then CAN_ERR_BUSOFF last
    let last = seen_p.last().unwrap();
    assert!(last.id & libc::CAN_ERR_BUSOFF != 0, "{last:?}");
    let first_err = seen_p.iter().find(|f| f.extended).unwrap();
    assert!(first_err.id & libc::CAN_ERR_PROT != 0);
    assert_eq!(
        first_err.data[2],
        (libc::CAN_ERR_PROT_BIT | libc::CAN_ERR_PROT_TX) as u8
    );
    assert_eq!(count_errors(&seen_c), (32, 5), "ctrl: {seen_c:?}");
    let data_c: Vec<u32> = seen_c
        .iter()
        .filter(|f| !f.extended)
        .map(|f| f.id)
        .collect();
    assert_eq!(
        data_c,
        vec![0x400; 5],
        "nothing of the bus-off plant reached ctrl"
    );
    assert!(
        !late_exit,
        "the bus-off plant received something: {}",
        String::from_utf8_lossy(&late.stdout)
    );
    let plant = &stats["nodes"][0];
    assert_eq!(plant["state"], "bus_off", "{plant}");
    assert_eq!(plant["stats"]["bus_offs"], 1);
    assert_eq!(stats["emulator"]["refused_bus_off"], 1);
    assert_eq!(stats["error_frames"], 32);
}

/// The trace's complete rows.
fn trace_rows(p: &Path) -> Vec<dsmc_can::closedloop::trace::TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    dsmc_can::closedloop::trace::read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

/// SIGTERM to a candump started by [`candump`], then its frames.
fn stop_candump(g: ChildGuard) -> Vec<LogFrame> {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(g.pid() as i32, libc::SIGTERM) };
    let (out, _) = g.finish(PATIENCE);
    parse_log(&out.stdout)
}

/// `loops` DC-motor loops (`dsmc plant`, `dsmc controller`; loop i at base ID
/// 0x100 + 0x20·i) closed through one `dsmc bus` at 125 kbit/s, each daemon on its own
/// interface, against `dsmc sim` of the same `[bus]` (`copies = loops`). Checked by
/// behaviour, per loop:
/// * no sensor or command frame reaches the other side before the end of its frame on
///   the bus: every hop (candump on the writer's interface → candump on the reader's) is
///   at least the frame's exact stuffed length to the end of EOF at the bit rate (on
///   plain vcan it would be microseconds), less 50 µs for the two clocks' mapping;
/// * none is lost: the reader's side gets every loop frame the writer's side carried
///   (but the last few in flight at the stop), and the emulator refused none;
/// * the loop settles into the 2 % band; its settling after the loop closed is within
///   the simulation's + 0.15 s when at least 90 % of the periods got their command within
///   h (the thesis's Assumption 1), else within 2 s more, as
///   `daemons::loop_closes_and_settles_like_the_simulation` states it: the emulator's
///   wake-ups in the emulated VM are late by up to tens of ms under host load
///   (docs/can-bus.md), delays the model does not have.
fn loops_through_the_emulated_bus(loops: usize) {
    let _g = crate::e2e::lock();
    const BITRATE: u32 = 125_000;
    let run = crate::harness::LoopRun::new(&crate::harness::bus_loop(
        "dc motors through dsmc bus",
        &[&format!("[bus]\nbitrate = {BITRATE}\ncopies = {loops}\n")],
    ));
    let cfg = dsmc_can::config::LoopConfig::from_file(&run.config).expect("config");
    let sim = dsmc_can::sim::busnet::simulate_bus(&cfg, None).expect("dsmc sim of [bus]");
    let band = 0.02;
    // (plant's, controller's) interface per loop; nodes in the simulator's order
    let ifs: Vec<(TempVcan, TempVcan)> = (0..loops)
        .map(|_| (TempVcan::new(), TempVcan::new()))
        .collect();
    let names: Vec<(String, String)> = (0..loops)
        .map(|i| (format!("ctrl{i}"), format!("plant{i}")))
        .collect();
    let mut nodes: Vec<(&str, &str)> = Vec::new();
    for ((c, p), (pi, ci)) in names.iter().zip(&ifs) {
        nodes.push((c, &ci.name));
        nodes.push((p, &pi.name));
    }
    let emu = Emulator::start(
        run.dir.path(),
        &nodes,
        &["--config", run.config.to_str().unwrap(), "--rt"],
    );
    let dumps: Vec<(ChildGuard, ChildGuard)> = ifs
        .iter()
        .map(|(pi, ci)| (candump(&pi.name, &[]), candump(&ci.name, &[])))
        .collect();
    let mut daemons = Vec::new();
    for (i, (pi, ci)) in ifs.iter().enumerate() {
        let base = format!("can.base_id={}", 0x100 + 0x20 * i);
        let csv = run.path(&format!("plant{i}.csv"));
        let ctl = run.daemon_on(
            "controller",
            &format!("controller{i}"),
            &ci.name,
            &["--rt", "--set", &base],
        );
        let plant = run.daemon_on(
            "plant",
            &format!("plant{i}"),
            &pi.name,
            &[
                "--rt",
                "--set",
                &base,
                "--trace",
                csv.to_str().unwrap(),
                "--duration",
                "4",
            ],
        );
        daemons.push((ctl, plant, csv));
    }
    let mut ended = Vec::new();
    for (ctl, plant, csv) in daemons {
        let plant_err = plant.finish();
        ctl.signal(libc::SIGTERM);
        ended.push((ctl.finish(), plant_err, csv));
    }
    std::thread::sleep(Duration::from_millis(200));
    let logs: Vec<(Vec<LogFrame>, Vec<LogFrame>)> = dumps
        .into_iter()
        .map(|(p, c)| (stop_candump(p), stop_candump(c)))
        .collect();
    let stats = emu.stop();
    eprintln!(
        "release late {}; load live {}, simulated {:.4}",
        stats["release_late"], stats["load"], sim.summary.load
    );
    assert_eq!(
        stats["emulator"]["refused_bus_off"].as_u64().unwrap_or(0)
            + stats["emulator"]["refused_queue_full"]
                .as_u64()
                .unwrap_or(0),
        0,
        "refused frames\n{}",
        emu_text(&stats)
    );
    // Live and simulated response times per ID, side by side (information).
    for id in stats["ids"].as_array().into_iter().flatten() {
        let s = sim.summary.ids.iter().find(|s| s.id == id["id"]);
        eprintln!(
            "{}: live mean {} µs p99 {} µs, simulated mean {:?} µs p99 {:?} µs",
            id["id"],
            id["mean_us"],
            id["p99_us"],
            s.and_then(|s| s.mean_us),
            s.and_then(|s| s.p99_us)
        );
    }

    for (i, ((on_p, on_c), (ctl_err, plant_err, csv))) in logs.iter().zip(&ended).enumerate() {
        let base = 0x100 + 0x20 * i as u32;
        // Hops, matched by ID and payload (each carries a counter and a µs stamp).
        let first_seen = |log: &[LogFrame]| {
            let mut m: BTreeMap<(u32, Vec<u8>), f64> = BTreeMap::new();
            for f in log
                .iter()
                .filter(|f| !f.extended && (base + 4..=base + 0xF).contains(&f.id))
            {
                m.entry((f.id, f.data.clone())).or_insert(f.time);
            }
            m
        };
        let (seen_p, seen_c) = (first_seen(on_p), first_seen(on_c));
        let (mut hops, mut short, mut lost) = (0usize, Vec::new(), Vec::new());
        let mut per_id: BTreeMap<u32, Vec<f64>> = BTreeMap::new();
        // sensor frames plant → controller, commands controller → plant
        for (from, to, sensor) in [(&seen_p, &seen_c, true), (&seen_c, &seen_p, false)] {
            for ((id, data), t_w) in from
                .iter()
                .filter(|((id, _), _)| (*id >= base + 8) == sensor)
            {
                let Some(t_r) = to.get(&(*id, data.clone())) else {
                    lost.push(*id);
                    continue;
                };
                hops += 1;
                per_id.entry(*id).or_default().push(t_r - t_w);
                let frame = Frame::data(Id::standard(*id).unwrap(), data).unwrap();
                let bits = exact_bits(&frame, false).total() - INTERMISSION_BITS;
                let wire = f64::from(bits) / f64::from(BITRATE);
                if t_r - t_w < wire - 50e-6 {
                    short.push((*id, t_r - t_w, wire));
                }
            }
        }
        eprintln!("loop {i}: {hops} frames crossed the emulated bus");
        // The hop as candump sees it (kernel RX stamps on both sides): the bus's
        // response time plus the emulator's release lateness (information).
        for (id, mut v) in per_id {
            v.sort_by(f64::total_cmp);
            let sim_mean = sim
                .summary
                .ids
                .iter()
                .find(|s| s.id == format!("{id:#x}"))
                .and_then(|s| s.mean_us);
            eprintln!(
                "loop {i} {id:#x}: candump hop p50 {:.0} µs, p90 {:.0} µs; simulated response \
                 mean {sim_mean:?} µs",
                v[v.len() / 2] * 1e6,
                v[v.len() * 9 / 10] * 1e6
            );
        }
        assert!(
            hops >= 200,
            "loop {i}: only {hops} frames crossed\n{}",
            emu_text(&stats)
        );
        assert!(
            short.is_empty(),
            "loop {i}: frames delivered before their end of frame (id, hop s, wire s): {short:?}"
        );
        assert!(
            lost.len() <= 3,
            "loop {i}: frames lost on the emulated bus: {lost:x?}"
        );

        let (st, se): (Vec<f64>, Vec<f64>) =
            sim.loops[i].result.rows.iter().map(|r| (r.t, r.e)).unzip();
        let ts_sim = dsmc_can::sim::metrics::settling_time(&st, &se, band)
            .expect("metric")
            .expect("the simulation settles");
        let rows = trace_rows(csv);
        assert!(
            rows.len() >= 100,
            "loop {i}: {} rows\n{plant_err}",
            rows.len()
        );
        let t_closed = rows
            .iter()
            .find(|r| !r.lost_ca)
            .map(|r| r.t)
            .unwrap_or_else(|| panic!("loop {i}: no command applied\n{plant_err}\n{ctl_err}"));
        let (t, e): (Vec<f64>, Vec<f64>) = rows.iter().map(|r| (r.t, r.e)).unzip();
        let ts_bus = dsmc_can::sim::metrics::settling_time(&t, &e, band)
            .expect("metric")
            .unwrap_or_else(|| {
                panic!("loop {i}: never settled into ±{band}\n{plant_err}\n{ctl_err}")
            });
        let in_time = rows.iter().filter(|r| !r.lost_ca).count() as f64 / rows.len() as f64;
        let slack = if in_time >= 0.9 { 0.15 } else { 2.0 };
        eprintln!(
            "loop {i}: settling (2 %) simulated {ts_sim:.3} s, live {:.3} s after the loop \
             closed at {t_closed:.3} s; {:.0} % of the periods had their command in time",
            ts_bus - t_closed,
            100.0 * in_time
        );
        assert!(
            ts_bus - t_closed <= ts_sim + slack,
            "loop {i} settles {:.3} s after closing, simulated {ts_sim:.3} s (+{slack} s)\n{ctl_err}",
            ts_bus - t_closed
        );
        for (who, err) in [("controller", ctl_err), ("plant", plant_err)] {
            assert!(!err.contains("panicked"), "loop {i} {who}: {err}");
        }
    }
}

#[test]
fn busemu_a_loop_closes_through_the_emulated_bus_like_the_simulation() {
    loops_through_the_emulated_bus(1);
}

#[test]
fn busemu_two_loops_share_the_emulated_bus_like_the_simulation() {
    loops_through_the_emulated_bus(2);
}

fn emu_text(stats: &serde_json::Value) -> String {
    serde_json::to_string_pretty(stats).unwrap_or_default()
}
