//! `dsmc gateway` on real vcan: the real binary between vcan0 (a) and vcan1 (b),
//! driven by cansend and raw sockets, observed with our own receive-side
//! kernel timestamps. Timing checks are loose: the VM is software-emulated on a
//! shared 2-core host (load averages of 10 were seen while these tests ran, and
//! the binary is a debug build), so a frame is never allowed to be early (that
//! is exact), but lateness is only bounded by generous medians (+15 ms) and
//! maxima against gross failure (+250 ms and more). Accuracy figures belong in `dsmc bench`.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dsmc_can::can::{
    BusOptions, CanBus, DelayReport, Direction, FrameKind, IdMap, Message, NodeKind, Received,
    RxEvent, SampleKind, SensorFrame, WireFrame, now_realtime_ns, stamp_us,
};
use socketcan::{ExtendedId, Id, StandardId};

use crate::common::*;

/// A running `dsmc gateway --a vcan0 --b vcan1`, stopped with SIGTERM.
struct Gw {
    guard: ChildGuard,
    dir: tempfile::TempDir,
    stderr: Arc<Mutex<String>>,
    stderr_thread: JoinHandle<()>,
}

struct Stopped {
    stdout: String,
    stderr: String,
    stats: serde_json::Value,
    dir: tempfile::TempDir,
}

impl Gw {
    fn start(extra: &[&str]) -> Gw {
        Self::start_with(extra, false)
    }

    /// Also writes a candump log (`Stopped::log_path`).
    fn start_logged(extra: &[&str]) -> Gw {
        Self::start_with(extra, true)
    }

    fn start_with(extra: &[&str], with_log: bool) -> Gw {
        let t0 = Instant::now();
        let (a, b) = (vcan0(), vcan1());
        let dir = tempfile::tempdir().expect("tempdir");
        let stats = dir.path().join("stats.json");
        let log = dir.path().join("gw.log");
        let (ra, rb) = (receivers(a), receivers(b));
        let guard = ChildGuard::spawn(
            Command::new(dsmc_bin())
                .args(["gateway", "--a", a, "--b", b, "--summary-every", "1s"])
                .arg("--stats-json")
                .arg(&stats)
                .args(if with_log {
                    vec!["--log".into(), log.into_os_string()]
                } else {
                    vec![]
                })
                .args(extra)
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped()),
        );
        let mut guard = guard;
        // Ready when it says so on stderr (threads running); keep the rest.
        let err = guard
            .child
            .as_mut()
            .and_then(|c| c.stderr.take())
            .expect("gateway stderr");
        let stderr = Arc::new(Mutex::new(String::new()));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let buf = Arc::clone(&stderr);
        let stderr_thread = std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                if line.contains("forwarding started") {
                    let _ = ready_tx.send(());
                }
                let mut b = buf.lock().expect("stderr buffer");
                b.push_str(&line);
                b.push('\n');
            }
        });
        // Start-up of the debug binary over 9p in the emulated VM takes seconds.
        if ready_rx.recv_timeout(Duration::from_secs(60)).is_err() {
            let (_, _) = guard.finish(Duration::from_millis(100));
            panic!(
                "gateway never started forwarding:\n{}",
                stderr.lock().expect("stderr")
            );
        }
        assert!(
            receivers(a) > ra && receivers(b) > rb,
            "gateway sockets not bound"
        );
        eprintln!(
            "gateway {extra:?} ready after {:.2} s",
            t0.elapsed().as_secs_f64()
        );
        Gw {
            guard,
            dir,
            stderr,
            stderr_thread,
        }
    }

    /// SIGTERM, then require a clean exit (status 0, final summary, stats JSON).
    fn stop(self) -> Stopped {
        // SAFETY: kill(2) on our own child's pid.
        let r = unsafe { libc::kill(self.guard.pid() as libc::pid_t, libc::SIGTERM) };
        assert_eq!(r, 0, "kill -TERM failed");
        let (out, exited) = self.guard.finish(PATIENCE);
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let _ = self.stderr_thread.join();
        let stderr = self.stderr.lock().expect("stderr").clone();
        assert!(
            exited,
            "gateway did not exit within {PATIENCE:?} of SIGTERM\n{stderr}"
        );
        assert!(
            out.status.success(),
            "gateway exit status {}\n{stderr}",
            out.status
        );
        assert!(
            stdout.contains("dsmc gateway: final summary"),
            "no final summary on stdout:\n{stdout}\n{stderr}"
        );
        let path = self.dir.path().join("stats.json");
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("stats JSON {}: {e}\n{stderr}", path.display()));
        let stats = serde_json::from_str(&text)
            .unwrap_or_else(|e| panic!("stats JSON does not parse: {e}\n{text}"));
        Stopped {
            stdout,
            stderr,
            stats,
            dir: self.dir,
        }
    }
}

impl Stopped {
    fn counter(&self, dir: &str, name: &str) -> u64 {
        self.stats[dir]["counters"][name]
            .as_u64()
            .unwrap_or_else(|| panic!("stats {dir}.counters.{name} missing: {}", self.stats))
    }
    fn log_path(&self) -> PathBuf {
        self.dir.path().join("gw.log")
    }
}

fn bus(iface: &str) -> CanBus {
    CanBus::open(iface, BusOptions::default()).unwrap_or_else(|e| panic!("open {iface}: {e}"))
}

/// Collects every data frame on `iface` until `done` is set and the bus has
/// been quiet for `quiet`.
fn collector(iface: &str, quiet: Duration) -> (Arc<AtomicBool>, JoinHandle<Vec<Received>>) {
    let b = bus(iface);
    let done = Arc::new(AtomicBool::new(false));
    let d = Arc::clone(&done);
    let h = std::thread::spawn(move || {
        let mut got = Vec::new();
        let mut last = Instant::now();
        let hard_stop = Instant::now() + Duration::from_secs(30);
        loop {
            match b.recv(Some(Duration::from_millis(20))) {
                Ok(Some(RxEvent::Frame(r))) => {
                    got.push(r);
                    last = Instant::now();
                }
                Ok(_) => {}
                Err(e) => panic!("receive: {e}"),
            }
            if (d.load(Ordering::SeqCst) && last.elapsed() >= quiet) || Instant::now() > hard_stop {
                return got;
            }
        }
    });
    (done, h)
}

fn finish(c: (Arc<AtomicBool>, JoinHandle<Vec<Received>>)) -> Vec<Received> {
    c.0.store(true, Ordering::SeqCst);
    c.1.join().expect("collector panicked")
}

fn std_frame(id: u16, data: &[u8]) -> WireFrame {
    WireFrame::new(Id::Standard(StandardId::new(id).expect("id")), false, data)
}

fn sensor(seq: u8, value: f32) -> WireFrame {
    SensorFrame {
        seq,
        index: 0,
        count: 1,
        kind: SampleKind::State,
        t_us: stamp_us(now_realtime_ns()),
        value,
    }
    .encode(&IdMap::default())
    .expect("encode sensor frame")
}

fn median(v: &mut [f64]) -> f64 {
    assert!(!v.is_empty(), "no samples");
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Frames with this ID, in arrival order.
fn with_id(frames: &[Received], id: u32) -> Vec<Received> {
    frames
        .iter()
        .filter(|r| r.frame.raw_id() == id)
        .copied()
        .collect()
}

fn key(f: &WireFrame) -> (u32, bool, bool, Vec<u8>) {
    (f.raw_id(), f.is_extended(), f.rtr, f.data().to_vec())
}

#[test]
fn gateway_forwards_frames_unchanged_both_ways_and_sends_heartbeats() {
    let gw = Gw::start_logged(&["--status-period", "100ms"]);
    let on_a = collector(VCAN0, Duration::from_millis(300));
    let on_b = collector(VCAN1, Duration::from_millis(300));
    // a -> b with can-utils: standard, extended, empty, remote, and a frame of the loop's block.
    let sent_ab = [
        "123#DEADBEEF",
        "1ABCDEF0#0102030405060708",
        "7FF#",
        "321#R",
        "108#01",
    ];
    for f in sent_ab {
        cansend(VCAN0, f);
    }
    // b -> a with a raw socket.
    let tx_b = bus(VCAN1);
    let sent_ba = [
        std_frame(0x0A5, &[0x11, 0x22, 0x33]),
        WireFrame::new(
            Id::Extended(ExtendedId::new(0x18FF_00AA).expect("id")),
            false,
            &[0, 1, 2, 3, 0xFC, 0xFD, 0xFE, 0xFF],
        ),
        std_frame(0x104, &[9; 8]),
    ];
    for f in &sent_ba {
        tx_b.send(f).expect("send on vcan1");
    }
    std::thread::sleep(Duration::from_millis(400));
    let a = finish(on_a);
    let b = finish(on_b);
    let st = gw.stop();
    let status_id = IdMap::default().raw_id(FrameKind::Status(NodeKind::Gateway));
    let report_id = IdMap::default().raw_id(FrameKind::DelayReport);
    // What vcan1 saw besides gateway status/report frames: exactly the a->b frames, in order.
    let fwd_b: Vec<_> = b
        .iter()
        .filter(|r| {
            r.frame.raw_id() != status_id
                && r.frame.raw_id() != report_id
                && !sent_ba.iter().any(|s| key(s) == key(&r.frame))
        })
        .map(|r| key(&r.frame))
        .collect();
    let want_b: Vec<_> = [
        (0x123, false, false, vec![0xDE, 0xAD, 0xBE, 0xEF]),
        (0x1ABC_DEF0, true, false, vec![1, 2, 3, 4, 5, 6, 7, 8]),
        (0x7FF, false, false, vec![]),
        (0x321, false, true, vec![]),
        (0x108, false, false, vec![1]),
    ]
    .into_iter()
    .collect();
    assert_eq!(fwd_b, want_b, "frames forwarded a->b");
    let fwd_a: Vec<_> = a
        .iter()
        .filter(|r| {
            r.frame.raw_id() != status_id
                && r.frame.raw_id() != report_id
                && !want_b.contains(&key(&r.frame))
        })
        .map(|r| key(&r.frame))
        .collect();
    assert_eq!(
        fwd_a,
        sent_ba.iter().map(key).collect::<Vec<_>>(),
        "frames forwarded b->a"
    );
    // Heartbeats: status frames of NodeKind::Gateway on both interfaces, counters increasing.
    for (name, frames) in [(VCAN0, &a), (VCAN1, &b)] {
        let sts: Vec<_> = with_id(frames, status_id)
            .iter()
            .map(
                |r| match Message::decode_frame(&r.frame, &IdMap::default()) {
                    Ok(Message::Status(s)) => s,
                    other => panic!("bad status frame on {name}: {other:?}"),
                },
            )
            .collect();
        assert!(
            sts.len() >= 3,
            "expected >= 3 heartbeats in ~0.6 s on {name}, got {}",
            sts.len()
        );
        assert!(sts.iter().all(|s| s.node == NodeKind::Gateway));
        assert!(
            sts.windows(2).all(|w| w[1].seq == w[0].seq.wrapping_add(1)),
            "status seq gaps on {name}: {sts:?}"
        );
    }
    // 108#01 is a sensor frame ID of the loop with a 1-byte payload (8 expected):
    // forwarded anyway and counted as malformed.
    assert_eq!(st.counter("ab", "forwarded"), 5, "{}", st.stdout);
    assert_eq!(st.counter("ab", "malformed"), 1);
    assert_eq!(
        st.counter("ab", "foreign"),
        4 - 1 /* 321#R is counted as remote */
    );
    assert_eq!(st.counter("ab", "remote"), 1);
    assert_eq!(st.counter("ba", "forwarded"), 3);
    assert_eq!(
        st.counter("ab", "dropped_model") + st.counter("ba", "dropped_model"),
        0
    );
    // The candump log has the frames on both interfaces.
    let log = std::fs::read_to_string(st.log_path()).expect("read gateway log");
    assert!(
        log.lines().any(|l| l.ends_with(" vcan1 321#R")),
        "remote frame missing from the log:\n{log}"
    );
    // common::parse_log does not know remote frames (`#R`); skip those lines.
    let log: String = log
        .lines()
        .filter(|l| !l.ends_with("#R"))
        .map(|l| format!("{l}\n"))
        .collect();
    let log = parse_log(log.as_bytes());
    for want in ["vcan0", "vcan1"] {
        assert!(
            log.iter()
                .any(|f| f.iface == want && f.id == 0x123 && f.data == [0xDE, 0xAD, 0xBE, 0xEF]),
            "123#DEADBEEF on {want} missing from the gateway log"
        );
    }
    assert!(
        st.stderr.contains("gateway vcan0 <-> vcan1"),
        "{}",
        st.stderr
    );
}

#[test]
fn constant_delay_12_8ms_is_measured_and_reported() {
    const N: u8 = 60;
    const TAU: f64 = 12.8;
    let gw = Gw::start(&["--delay-ab", "12.8ms", "--status-period", "0"]);
    let on_a = collector(VCAN0, Duration::from_millis(200));
    let on_b = collector(VCAN1, Duration::from_millis(200));
    let tx = bus(VCAN0);
    for k in 0..N {
        tx.send(&sensor(k, f32::from(k)))
            .expect("send sensor frame");
        std::thread::sleep(Duration::from_millis(4));
    }
    std::thread::sleep(Duration::from_millis(100));
    let a = finish(on_a);
    let b = finish(on_b);
    let st = gw.stop();
    let ids = IdMap::default();
    let sensor_id = ids.raw_id(FrameKind::Sensor(0));
    let (ing, eg) = (with_id(&a, sensor_id), with_id(&b, sensor_id));
    assert_eq!(ing.len(), N as usize, "ingress frames seen on vcan0");
    assert_eq!(eg.len(), N as usize, "frames forwarded to vcan1");
    // Receiver-side delay: vcan1 kernel RX stamp − vcan0 kernel RX stamp, per frame.
    let mut measured = Vec::new();
    for (i, e) in ing.iter().zip(&eg) {
        assert_eq!(i.frame, e.frame, "forwarded frame changed");
        measured.push((e.frame.data[0], (e.t_rx_ns - i.t_rx_ns) as f64 / 1e6));
    }
    let mut d: Vec<f64> = measured.iter().map(|m| m.1).collect();
    let min = d.iter().copied().fold(f64::INFINITY, f64::min);
    let max = d.iter().copied().fold(0.0, f64::max);
    let med = median(&mut d);
    eprintln!(
        "12.8 ms constant delay, receiver-measured: min {min:.3} median {med:.3} max {max:.3} ms"
    );
    // Never early (release is scheduled from the ingress RX stamp; 0.1 ms for
    // the realtime->monotonic conversion), median within +15 ms, max only gross.
    assert!(min >= TAU - 0.1, "a frame arrived early: {min} ms");
    assert!(
        med <= TAU + 10.0,
        "median delay {med} ms, configured {TAU} ms"
    );
    assert!(max <= TAU + 250.0, "max delay {max} ms");
    // Delay reports on vcan1 (egress of a->b), one per sensor frame, matching
    // the receiver's measurement: the report is taken just before write(2),
    // the receiver's stamp just after, so report <= measured (+1 µs rounding).
    let reports: Vec<DelayReport> = with_id(&b, ids.raw_id(FrameKind::DelayReport))
        .iter()
        .map(|r| match Message::decode_frame(&r.frame, &ids) {
            Ok(Message::DelayReport(d)) => d,
            other => panic!("bad delay report: {other:?}"),
        })
        .collect();
    assert_eq!(
        reports.len(),
        N as usize,
        "one delay report per forwarded sensor frame"
    );
    let mut gap = Vec::new();
    for (k, rep) in reports.iter().enumerate() {
        assert_eq!(rep.frame, FrameKind::Sensor(0));
        assert_eq!(rep.direction, Direction::AtoB);
        assert_eq!(rep.seq, k as u8, "report counter");
        assert_eq!(rep.drops, 0);
        let (seq, m_ms) = measured[k];
        assert_eq!(rep.frame_seq, seq, "report {k} refers to the wrong frame");
        let rep_ms = f64::from(rep.delay_us.expect("not a drop report")) / 1e3;
        assert!(
            rep_ms <= m_ms + 0.001,
            "report {rep_ms} ms > receiver-measured {m_ms} ms"
        );
        assert!(rep_ms >= TAU - 0.1, "reported {rep_ms} ms < configured");
        gap.push(m_ms - rep_ms);
    }
    let g = median(&mut gap);
    eprintln!("receiver-measured minus reported delay: median {g:.3} ms");
    assert!(
        g < 2.0,
        "reports differ from the receiver's measurement by {g} ms (median)"
    );
    // No reports on vcan0 by default (egress only), and the stats agree.
    assert!(
        with_id(&a, ids.raw_id(FrameKind::DelayReport)).is_empty(),
        "delay reports leaked onto vcan0"
    );
    assert_eq!(st.counter("ab", "reports"), N as u64);
    let p50 = st.stats["ab"]["delay"]["p50_ms"]
        .as_f64()
        .expect("delay p50");
    assert!(
        (TAU - 0.1..=TAU + 10.0).contains(&p50),
        "gateway's own p50 {p50} ms"
    );
}

#[test]
fn bernoulli_20_percent_loss_stays_in_the_binomial_interval() {
    const N: u32 = 1000;
    let gw = Gw::start(&[
        "--loss-ab",
        "bernoulli:0.2",
        "--seed",
        "7",
        "--status-period",
        "0",
        "--reports",
        "none",
    ]);
    let on_b = collector(VCAN1, Duration::from_millis(300));
    let tx = bus(VCAN0);
    for k in 0..N {
        tx.send(&std_frame(0x2A0, &k.to_le_bytes())).expect("send");
        if k % 20 == 19 {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    let b = finish(on_b);
    let st = gw.stop();
    let got = with_id(&b, 0x2A0).len() as u64;
    let dropped = st.counter("ab", "dropped_model");
    // Binomial(1000, 0.2): mean 200, sd 12.65; the 99.9 % interval (normal
    // approximation, z = 3.29) is [158, 242].
    assert!(
        (158..=242).contains(&dropped),
        "dropped {dropped} of {N}, outside [158, 242]"
    );
    assert_eq!(
        st.counter("ab", "received"),
        u64::from(N),
        "the gateway did not read every frame"
    );
    assert_eq!(
        got + dropped,
        u64::from(N),
        "received {got} + dropped {dropped} != sent"
    );
    assert_eq!(
        st.counter("ab", "dropped_overflow") + st.counter("ab", "tx_errors"),
        0
    );
    // Survivors keep their order.
    let seqs: Vec<u32> = with_id(&b, 0x2A0)
        .iter()
        .map(|r| u32::from_le_bytes(r.frame.data[..4].try_into().expect("4 bytes")))
        .collect();
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "survivors out of order"
    );
}

#[test]
fn per_id_rules_apply_only_to_their_ids_and_direction() {
    let gw = Gw::start(&[
        "--rule",
        "ab,0x200,loss=bernoulli:1",
        "--rule",
        "ab,0x400/0x700,delay=30ms",
        "--status-period",
        "0",
    ]);
    let on_a = collector(VCAN0, Duration::from_millis(200));
    let on_b = collector(VCAN1, Duration::from_millis(200));
    let tx_a = bus(VCAN0);
    let tx_b = bus(VCAN1);
    // Per round the delayed IDs go first: only their rule can make 0x201/0x300
    // overtake them, and it must (a load-independent check: even when the VM
    // stalls and frames leave in a batch, they leave in release-time order).
    for k in 0..10u8 {
        for id in [0x400, 0x4FF, 0x200, 0x201, 0x300] {
            tx_a.send(&std_frame(id, &[k])).expect("send on vcan0");
        }
        tx_b.send(&std_frame(0x200, &[k])).expect("send on vcan1");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(150));
    let a_frames = finish(on_a);
    let b_frames = finish(on_b);
    let st = gw.stop();
    // 0x200 a->b is dropped by its rule: vcan1 shows only the 10 we sent there
    // ourselves, and those reach vcan0 (the rule is ab only).
    assert_eq!(
        with_id(&b_frames, 0x200).len(),
        10,
        "0x200 on vcan1: only our own sends"
    );
    assert_eq!(
        with_id(&a_frames, 0x200).len(),
        10 + 10,
        "0x200: 10 sent on vcan0 + 10 forwarded b->a"
    );
    assert_eq!(st.counter("ab", "dropped_model"), 10);
    assert_eq!(st.counter("ba", "forwarded"), 10);
    for id in [0x201, 0x300, 0x400, 0x4FF] {
        assert_eq!(with_id(&b_frames, id).len(), 10, "ID {id:#x} on vcan1");
    }
    // 0x400/0x700 matches 0x400 and 0x4FF: never less than 30 ms (exact), and
    // 0x201/0x300 of the same round arrive before them on vcan1.
    let delays = |id: u32| -> Vec<f64> {
        let ing = with_id(&a_frames, id);
        let eg = with_id(&b_frames, id);
        ing.iter()
            .zip(&eg)
            .map(|(i, e)| (e.t_rx_ns - i.t_rx_ns) as f64 / 1e6)
            .collect()
    };
    for id in [0x400, 0x4FF] {
        let d = delays(id);
        let min = d.iter().copied().fold(f64::INFINITY, f64::min);
        let max = d.iter().copied().fold(0.0, f64::max);
        eprintln!("ID {id:#x} (rule 30 ms): min {min:.3} max {max:.3} ms");
        assert!(
            min >= 29.9,
            "ID {id:#x}: a frame left after {min} ms, rule says 30 ms"
        );
        assert!(max <= 30.0 + 2000.0, "ID {id:#x}: max delay {max} ms");
    }
    let find = |frames: &[Received], id: u32, k: u8| {
        frames
            .iter()
            .position(|r| r.frame.raw_id() == id && r.frame.data[0] == k)
            .expect("frame")
    };
    // Overtaking is due whenever the fast frame reached the gateway more than
    // 1 ms before the slow one's release (it is then queued or read before
    // that release); a test sender stalled for 29 ms between two sends
    // legitimately loses that round.
    let mut checked = 0;
    for k in 0..10u8 {
        for fast in [0x201, 0x300] {
            for slow in [0x400, 0x4FF] {
                let rx_fast = a_frames[find(&a_frames, fast, k)].t_rx_ns;
                let rx_slow = a_frames[find(&a_frames, slow, k)].t_rx_ns;
                if rx_fast < rx_slow + 29_000_000 {
                    checked += 1;
                    assert!(
                        find(&b_frames, fast, k) < find(&b_frames, slow, k),
                        "round {k}: {fast:#x} (sent {:.3} ms after {slow:#x}) did not overtake it",
                        (rx_fast - rx_slow) as f64 / 1e6
                    );
                }
            }
        }
    }
    assert!(
        checked >= 20,
        "only {checked} of 40 overtaking checks applied: the sender stalled"
    );
    let d = delays(0x300);
    eprintln!(
        "ID 0x300 (no rule): min {:.3} ms",
        d.iter().copied().fold(f64::INFINITY, f64::min)
    );
    let lanes = st.stats["ab"]["lanes"].as_array().expect("lanes").clone();
    let lane = |name: &str| {
        lanes
            .iter()
            .find(|l| l["lane"] == name)
            .unwrap_or_else(|| panic!("lane {name}: {lanes:?}"))
            .clone()
    };
    assert_eq!(lane("--rule #0")["matched"], 10);
    assert_eq!(lane("--rule #1")["matched"], 20);
    assert_eq!(lane("network.sc")["matched"], 20);
}

/// Sends 40 frames of one ID 5 ms apart through a uniform 0–50 ms delay and
/// returns the order they arrived in.
fn arrival_order(extra: &[&str]) -> Vec<u8> {
    let mut args = vec![
        "--delay-ab",
        "uniform:0ms:50ms",
        "--seed",
        "3",
        "--status-period",
        "0",
    ];
    args.extend_from_slice(extra);
    let gw = Gw::start(&args);
    let on_b = collector(VCAN1, Duration::from_millis(200));
    let tx = bus(VCAN0);
    for k in 0..40u8 {
        tx.send(&std_frame(0x123, &[k])).expect("send");
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(100));
    let b = finish(on_b);
    let st = gw.stop();
    assert_eq!(st.counter("ab", "forwarded"), 40);
    eprintln!(
        "{extra:?}: delay {} lateness {}\n{}",
        st.stats["ab"]["delay"],
        st.stats["ab"]["lateness"],
        st.stderr
            .lines()
            .find(|l| l.contains("gateway vcan0"))
            .unwrap_or("")
    );
    with_id(&b, 0x123).iter().map(|r| r.frame.data[0]).collect()
}

#[test]
fn fifo_per_id_holds_under_random_delay_and_reorder_breaks_it() {
    let fifo = arrival_order(&[]);
    assert_eq!(
        fifo,
        (0..40).collect::<Vec<u8>>(),
        "FIFO per ID (the default) reordered frames"
    );
    // Control: the same delays without FIFO do reorder (delays 0–50 ms on a
    // 5 ms spacing), so the check above can fail.
    let free = arrival_order(&["--reorder"]);
    assert_eq!(free.len(), 40);
    let inversions = free.windows(2).filter(|w| w[0] > w[1]).count();
    assert!(
        inversions > 5,
        "--reorder produced only {inversions} inversions: {free:?}"
    );
}

#[test]
fn drop_reports_and_sigterm_flush() {
    // Every sensor frame lost by pattern 01 (every second one): drop reports
    // with the frame's counter, cumulative drops, on vcan1.
    let gw = Gw::start_logged(&["--loss-ab", "pattern:01", "--status-period", "0"]);
    let on_b = collector(VCAN1, Duration::from_millis(200));
    let tx = bus(VCAN0);
    for k in 0..10u8 {
        tx.send(&sensor(k, 1.0)).expect("send");
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(100));
    let b = finish(on_b);
    let st = gw.stop();
    let ids = IdMap::default();
    let reports: Vec<DelayReport> = with_id(&b, ids.raw_id(FrameKind::DelayReport))
        .iter()
        .filter_map(|r| match Message::decode_frame(&r.frame, &ids) {
            Ok(Message::DelayReport(d)) => Some(d),
            _ => None,
        })
        .collect();
    let seen: Vec<String> = b.iter().map(|r| r.frame.candump_body()).collect();
    assert_eq!(
        reports.len(),
        10,
        "delay reports on vcan1; saw {seen:?}\n{}\n{}",
        st.stdout,
        st.stderr
    );
    // A drop report leaves at ingress, a delivery report at release: when the
    // gateway reads several frames in one batch, a drop report can overtake
    // the report of an earlier frame. Order by the frame's counter.
    let mut reports = reports;
    reports.sort_by_key(|r| r.frame_seq);
    for (k, r) in reports.iter().enumerate() {
        assert_eq!(r.frame_seq, k as u8);
        assert_eq!(r.delay_us.is_none(), k % 2 == 1, "report {k}: {r:?}");
        // Drops counted so far: exactly k/2 rounded up at the drop decision,
        // at least k/2 when a delivered frame is released.
        if k % 2 == 1 {
            assert_eq!(
                r.drops as usize,
                k.div_ceil(2),
                "cumulative drops in report {k}"
            );
        } else {
            assert!(
                (k / 2..=5).contains(&(r.drops as usize)),
                "cumulative drops in report {k}: {r:?}"
            );
        }
    }
    assert_eq!(with_id(&b, ids.raw_id(FrameKind::Sensor(0))).len(), 5);
    // The log was flushed at SIGTERM: every frame on both sides is in it.
    let log = parse_log(&std::fs::read(st.log_path()).expect("log"));
    assert_eq!(
        log.iter()
            .filter(|f| f.iface == "vcan0" && f.id == 0x108)
            .count(),
        10
    );
    assert_eq!(
        log.iter()
            .filter(|f| f.iface == "vcan1" && f.id == 0x108)
            .count(),
        5
    );
    assert_eq!(
        log.iter()
            .filter(|f| f.iface == "vcan1" && f.id == 0x114)
            .count(),
        10
    );
    assert!(
        st.stdout.contains("a->b vcan0->vcan1: rx=10 fwd=5 drop=5"),
        "{}",
        st.stdout
    );
}

#[test]
fn missing_interface_exits_with_code_3() {
    let out = Command::new(dsmc_bin())
        .args([
            "gateway",
            "--a",
            "vcan0",
            "--b",
            "nosuchcan9",
            "--duration",
            "1s",
        ])
        .stdin(Stdio::null())
        .output()
        .expect("run dsmc gateway");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(3), "{err}");
    assert!(
        err.contains("nosuchcan9") && err.contains("does not exist"),
        "{err}"
    );
}
