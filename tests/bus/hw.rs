//! What a physical adapter needs from the socket layer, on real vcan:
//! error frames written by an independent raw socket (python) decoded to
//! their causes and driving the bus-health machine; latest-wins sending into
//! a full transmit queue (a `plug` qdisc on a txqueuelen-1 interface holds
//! frames until released); kernel TX timestamps matched to every frame, also
//! across ENOBUFS drops and an interface going down; kernel RX drop counts.
//! Every check is on counts and order, never on durations.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dsmc_can::can::error::{CanError, ErrorLevel, ProtocolLocation, Transceiver};
use dsmc_can::can::health::{BusHealth, Health};
use dsmc_can::can::*;
use socketcan::{Id, StandardId};

use crate::common::*;

fn bus(iface: &str, opts: BusOptions) -> CanBus {
    require_iface(iface);
    CanBus::open(iface, opts).unwrap_or_else(|e| panic!("open {iface}: {e}"))
}

fn data(id: u16, payload: &[u8]) -> WireFrame {
    WireFrame::new(
        Id::Standard(StandardId::new(id).expect("11-bit id")),
        false,
        payload,
    )
}

/// Writes error frames (and then two data frames 0x321) with a plain AF_CAN
/// raw socket: `can_id` with CAN_ERR_FLAG, 8 data bytes, as a driver would.
const PY_ERR_WRITER: &str = r#"
import json, socket, struct, sys
iface, frames = sys.argv[1], json.loads(sys.argv[2])
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
s.bind((iface,))
for can_id, data in frames:
    b = bytes.fromhex(data)
    s.send(struct.pack("=IB3x8s", 0x20000000 | can_id, len(b), b))
for k in range(2):
    s.send(struct.pack("=IB3x8s", 0x321, 1, bytes([k])))
"#;

fn py_write(iface: &str, frames: &[(u32, [u8; 8])]) {
    let list: Vec<(u32, String)> = frames
        .iter()
        .map(|(c, d)| (*c, d.iter().map(|b| format!("{b:02x}")).collect()))
        .collect();
    let out = crate::python::python()
        .args([
            "-c",
            PY_ERR_WRITER,
            iface,
            &serde_json::to_string(&list).expect("json"),
        ])
        .stdin(Stdio::null())
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "python error-frame writer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn next(b: &CanBus) -> RxEvent {
    b.recv(Some(PATIENCE))
        .unwrap_or_else(|e| panic!("recv: {e}"))
        .unwrap_or_else(|| panic!("nothing within {PATIENCE:?}"))
}

#[test]
fn hw_error_frames_from_a_raw_socket_decode_to_their_causes_and_drive_bus_health() {
    let v = TempVcan::new();
    let rx = bus(&v.name, BusOptions::default());
    let blind = bus(
        &v.name,
        BusOptions {
            error_frames: false,
            ..BusOptions::default()
        },
    );
    // (class, data) as the kernel's CAN device layer and drivers build them
    let frames: [(u32, [u8; 8]); 10] = [
        (0x204, [0, 0x08, 0, 0, 0, 0, 97, 3]), // CRTL|CNT: TX warning, TEC 97
        (0x004, [0, 0x10, 0, 0, 0, 0, 0, 0]),  // CRTL: RX passive
        (0x0A8, [0, 0, 0, 0x19, 0, 0, 0, 0]),  // PROT|BUSERROR|ACK at the ACK slot
        (0x088, [0, 0, 0x84, 0x0A, 0, 0, 0, 0]), // PROT|BUSERROR: stuff error on TX, data section
        (0x002, [13, 0, 0, 0, 0, 0, 0, 0]),    // LOSTARB at bit 13
        (0x040, [0; 8]),                       // BUSOFF
        (0x100, [0; 8]),                       // RESTARTED
        (0x004, [0, 0x01, 0, 0, 0, 0, 0, 0]),  // CRTL: RX overflow
        (0x010, [0, 0, 0, 0, 0x70, 0, 0, 0]),  // TRX: CANL short to GND
        (0x001, [0; 8]),                       // TX timeout
    ];
    py_write(&v.name, &frames);
    let mut health = BusHealth::new(2);
    let mut states = vec![health.state()];
    let mut decoded = Vec::new();
    for (class, d) in &frames {
        let RxEvent::Error(e) = next(&rx) else {
            panic!("expected error frame 0x{class:X}");
        };
        assert_eq!(
            (e.class, e.data),
            (*class, *d),
            "raw frame kept for the log"
        );
        assert_eq!(e.error, CanError::decode(*class, d));
        assert!(e.t_rx_ns > 0);
        if let Some(c) = health.on_error(&e.error, e.t_rx_ns) {
            states.push(c.to);
        }
        decoded.push(e.error);
    }
    assert_eq!(decoded[0].reported_level(), Some(ErrorLevel::Warning));
    assert_eq!(decoded[0].counters.map(|c| (c.tec, c.rec)), Some((97, 3)));
    assert_eq!(decoded[1].reported_level(), Some(ErrorLevel::Passive));
    assert!(decoded[2].no_ack && decoded[2].bus_error);
    let p = decoded[3].protocol.expect("protocol violation");
    assert!(p.kinds.on_tx() && p.location == ProtocolLocation::Data);
    assert_eq!(decoded[4].lost_arbitration, Some(Some(13)));
    assert!(decoded[5].bus_off && decoded[6].restarted);
    assert!(decoded[7].controller.is_some_and(|c| c.overflow()));
    assert_eq!(decoded[8].transceiver, Some(Transceiver::CanLShortToGnd));
    assert!(decoded[9].tx_timeout);
    // the two data frames after the restart confirm the bus
    for k in 0..2u8 {
        let RxEvent::Frame(r) = next(&rx) else {
            panic!("expected data frame {k}")
        };
        assert_eq!((r.frame.raw_id(), r.frame.data()), (0x321, &[k][..]));
        if let Some(c) = health.on_good(r.t_rx_ns) {
            states.push(c.to);
        }
    }
    assert_eq!(
        states,
        [
            Health::Active,
            Health::Warning,
            Health::Passive,
            Health::BusOff,
            Health::Recovering,
            Health::Active
        ]
    );
    let c = health.counts();
    assert_eq!((c.error_frames, c.no_ack, c.lost_arbitration), (10, 1, 1));
    assert_eq!(rx.stats().rx_error_frames, 10);
    // a socket without the error mask sees only the data frames
    for k in 0..2u8 {
        let RxEvent::Frame(r) = next(&blind) else {
            panic!("error frame reached a socket without CAN_RAW_ERR_FILTER")
        };
        assert_eq!(r.frame.data(), &[k]);
    }
    assert_eq!(blind.stats().rx_error_frames, 0);
}

/// Random error frames (any class bits, any bytes, any length 0..=8) from the
/// python writer: every one arrives decoded, none is taken for data, no panic.
#[test]
fn hw_random_error_frames_are_all_decoded_never_data() {
    let v = TempVcan::new();
    // (300 frames unread: a buffer that holds them all)
    let rx = bus(
        &v.name,
        BusOptions {
            rcvbuf: Some(8 << 20),
            ..BusOptions::default()
        },
    );
    let script = r#"
import json, random, socket, struct, sys
random.seed(int(sys.argv[2]))
s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
s.bind((sys.argv[1],))
sent = []
for _ in range(300):
    cls = random.getrandbits(29)
    n = random.randint(0, 8)
    b = bytes(random.getrandbits(8) for _ in range(n))
    s.send(struct.pack("=IB3x8s", 0x20000000 | cls, n, b))
    sent.append([cls, b.hex()])
print(json.dumps(sent))
"#;
    let out = crate::python::python()
        .args(["-c", script, &v.name, "16"])
        .stdin(Stdio::null())
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sent: Vec<(u32, String)> = serde_json::from_slice(&out.stdout).expect("json");
    assert_eq!(sent.len(), 300);
    for (cls, hex) in &sent {
        let bytes: Vec<u8> = (0..hex.len() / 2)
            .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
            .collect();
        match next(&rx) {
            RxEvent::Error(e) => {
                assert_eq!(e.class, *cls);
                assert_eq!(e.error, CanError::decode(*cls, &bytes));
                assert_eq!(e.error.short, bytes.len() < 8);
                let _ = e.error.to_string();
            }
            RxEvent::Frame(r) => panic!("error frame 0x{cls:X} came out as data {r:?}"),
        }
    }
    let st = rx.stats();
    assert_eq!(
        (st.rx_error_frames, st.rx_frames, st.rx_malformed),
        (300, 0, 0)
    );
}

/// `tc qdisc add … plug` holds every frame until released; with txqueuelen 1
/// its limit is one MTU (72 bytes on vcan: 4 classic frames). 50 commands
/// submitted while it is plugged: the queue takes the first few, the rest
/// replace each other in the slot, nothing blocks; after the release the
/// pump sends only the newest.
#[test]
fn hw_full_tx_queue_latest_command_wins_and_the_loop_never_blocks() {
    let v = TempVcan::new();
    run_ok("ip", &["link", "set", "dev", &v.name, "txqueuelen", "1"]);
    run_ok("tc", &["qdisc", "add", "dev", &v.name, "root", "plug"]);
    let rx = bus(&v.name, BusOptions::default());
    let tx = bus(
        &v.name,
        BusOptions {
            tx_attempts: 1,
            ..BusOptions::default()
        },
    );
    let mut latest = LatestTx::new(4);
    let n = 50u8;
    let mut accepted = 0u8;
    let mut pending_seen = 0;
    for k in 1..=n {
        let out = latest
            .submit(&tx, data(0x210, &[k]))
            .expect("submit never fails");
        accepted += out.sent as u8;
        if out.pending > 0 {
            pending_seen += 1;
            assert_eq!(latest.pending_frame(0x210).map(|f| f.data()[0]), Some(k));
        }
        // another ID keeps its own slot: not replaced by 0x210
        if k == 10 {
            latest.submit(&tx, data(0x211, &[0xAA])).expect("submit");
        }
    }
    let st = latest.stats();
    assert!(accepted >= 1, "the plug qdisc took no frame at all");
    assert!(pending_seen > 0, "the queue never filled: {st:?}");
    assert_eq!(st.submitted, u64::from(n) + 1);
    assert_eq!(st.sent, u64::from(accepted));
    // every command the kernel did not take was replaced, except the newest (still pending)
    assert_eq!(st.replaced, u64::from(n - accepted) - 1);
    assert_eq!(latest.pending(), 2, "the newest 0x210 and the 0x211 wait");
    assert!(tx.stats().tx_enobufs >= st.queue_full);
    // pumping while still plugged changes nothing
    let p = latest.pump(&tx).expect("pump");
    assert_eq!((p.sent, p.pending), (0, 2));
    run_ok(
        "tc",
        &[
            "qdisc",
            "change",
            "dev",
            &v.name,
            "root",
            "plug",
            "release_indefinite",
        ],
    );
    // the qdisc drains in a softirq after the release: pump until both are out
    let (mut sent, deadline) = (0, Instant::now() + PATIENCE);
    while latest.pending() > 0 {
        sent += latest.pump(&tx).expect("pump after release").sent;
        assert!(Instant::now() < deadline, "still pending after the release");
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(sent, 2);
    let mut got = Vec::new();
    while let Some(RxEvent::Frame(r)) = rx.recv(Some(Duration::from_millis(500))).expect("recv") {
        got.push((r.frame.raw_id(), r.frame.data()[0]));
    }
    let mut want: Vec<(u32, u8)> = (1..=accepted).map(|k| (0x210, k)).collect();
    want.push((0x210, n));
    want.push((0x211, 0xAA));
    assert_eq!(got, want, "the queued commands, then only the newest");
    // bus-off: discard drops a pending command instead of sending it later
    run_ok("tc", &["qdisc", "del", "dev", &v.name, "root"]);
    run_ok("tc", &["qdisc", "add", "dev", &v.name, "root", "plug"]);
    let mut k = 100u8;
    while latest
        .submit(&tx, data(0x210, &[k]))
        .expect("submit")
        .pending
        == 0
    {
        k += 1;
        assert!(k < 150, "the re-plugged queue never filled");
    }
    assert_eq!(latest.discard(), 1);
    assert_eq!(latest.stats().discarded, 1);
    assert_eq!(
        latest.pump(&tx).expect("pump").sent,
        0,
        "nothing left to send"
    );
}

fn wait_stamps(tx: &CanBus, want_sent: usize, into: &mut Vec<TxStamp>) {
    let deadline = Instant::now() + PATIENCE;
    loop {
        tx.poll_tx_stamps(into).expect("poll TX stamps");
        let sent = into.iter().filter(|s| s.kind == TxStampKind::Sent).count();
        if sent >= want_sent {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "only {sent} of {want_sent} SND stamps: {into:?}"
        );
        // a receive wait drains the error queue too
        let _ = tx.wait_readable(Some(Duration::from_millis(20)));
    }
}

/// Every frame sent with `send_stamped` gets exactly one SCHED and one SND
/// kernel stamp, matched to it by id and checked against the frame the
/// kernel returns; causal order with the receiver's RX stamps proves the
/// matching (a shift by one frame would break it): SCHED(k) ≤ SND(k) ≤ RX(k)
/// ≤ SCHED(k+1), with vcan echo=1 (the driver delivers after its SND stamp)
/// and echo=0 alike (can_send() loops the frame back after dev_queue_xmit()).
#[test]
fn hw_tx_stamps_match_every_frame_in_causal_order() {
    let v = TempVcan::new();
    let rx = bus(&v.name, BusOptions::default());
    let tx = bus(
        &v.name,
        BusOptions {
            tx_stamps: true,
            ..BusOptions::default()
        },
    );
    let caps = tx.ts_caps().expect("vcan reports its timestamping caps");
    assert!(caps.sw_tx() && !caps.hw_rx() && !caps.hw_tx(), "{caps:?}");
    let n = 30usize;
    let mut ids = Vec::new();
    for k in 0..n {
        let (id, info) = tx
            .send_stamped(&data(0x300 + k as u16, &[k as u8]))
            .expect("send_stamped");
        assert_eq!(info.stamp_id, Some(id));
        ids.push(id);
    }
    assert_eq!(
        ids,
        (0..n as u32).collect::<Vec<_>>(),
        "ids count the socket's sends"
    );
    let mut stamps = Vec::new();
    wait_stamps(&tx, n, &mut stamps);
    let mut rx_t = Vec::new();
    for k in 0..n {
        let RxEvent::Frame(r) = next(&rx) else {
            panic!()
        };
        assert_eq!(r.frame.raw_id(), 0x300 + k as u32);
        assert_eq!(
            (r.clock, r.hw_ns),
            (StampClock::Kernel, None),
            "vcan: software RX stamps only"
        );
        rx_t.push(r.t_rx_ns);
    }
    let get = |id: u32, kind| {
        let v: Vec<&TxStamp> = stamps
            .iter()
            .filter(|s| s.id == id && s.kind == kind)
            .collect();
        assert_eq!(v.len(), 1, "one {kind:?} stamp for id {id}: {stamps:?}");
        *v[0]
    };
    let mut chain = Vec::new();
    for (k, id) in ids.iter().enumerate() {
        let (sched, snd) = (
            get(*id, TxStampKind::Scheduled),
            get(*id, TxStampKind::Sent),
        );
        for s in [sched, snd] {
            assert!(s.verified && !s.dropped, "{s:?}");
            assert_eq!(s.can_id, Some(0x300 + k as u32));
            assert_eq!(s.clock, StampClock::Kernel);
            assert!(
                s.t_user_ns.is_some_and(|u| u <= s.t_ns),
                "stamp before the write: {s:?}"
            );
        }
        chain.extend([sched.t_ns, snd.t_ns, rx_t[k]]);
    }
    assert!(
        chain.windows(2).all(|w| w[0] <= w[1]),
        "stamps out of causal order (echo={}): {chain:?}",
        vcan_echo()
    );
    let st = tx.stats();
    assert_eq!(
        (
            st.tx_stamps.unmatched,
            st.tx_stamps.resyncs,
            st.tx_stamps_lost
        ),
        (0, 0, 0)
    );
    assert!(!stamps.iter().any(|s| s.clock == StampClock::Hardware));
    // figures for docs/hardware.md (printed, never asserted)
    let mut d: Vec<i64> = ids
        .iter()
        .map(|id| get(*id, TxStampKind::Sent).t_ns - get(*id, TxStampKind::Scheduled).t_ns)
        .collect();
    let mut r: Vec<i64> = ids
        .iter()
        .zip(&rx_t)
        .map(|(id, t)| t - get(*id, TxStampKind::Sent).t_ns)
        .collect();
    d.sort_unstable();
    r.sort_unstable();
    eprintln!(
        "vcan echo={}: SCHED->SND median {} ns (max {}), SND->RX median {} ns (max {}) over {n} frames",
        vcan_echo(),
        d[n / 2],
        d[n - 1],
        r[n / 2],
        r[n - 1]
    );
}

/// Sends that fail still use up kernel ids (ENOBUFS from a full qdisc, and
/// ENETDOWN on a downed interface, where the kernel sometimes fails before
/// numbering the frame): the stamps of the frames after them are still
/// matched and verified.
#[test]
fn hw_tx_stamps_stay_matched_across_enobufs_and_interface_down() {
    let v = TempVcan::new();
    run_ok("ip", &["link", "set", "dev", &v.name, "txqueuelen", "1"]);
    run_ok("tc", &["qdisc", "add", "dev", &v.name, "root", "plug"]);
    let tx = bus(
        &v.name,
        BusOptions {
            tx_stamps: true,
            tx_attempts: 1,
            ..BusOptions::default()
        },
    );
    let mut sent_ids = Vec::new();
    let mut dropped = 0;
    for k in 0..12u8 {
        match tx.try_send(&data(0x400, &[k])).expect("try_send") {
            Some(info) => sent_ids.push((info.stamp_id.expect("id"), k)),
            None => dropped += 1,
        }
    }
    assert!(
        dropped > 0 && !sent_ids.is_empty(),
        "sent {sent_ids:?}, dropped {dropped}"
    );
    run_ok(
        "tc",
        &[
            "qdisc",
            "change",
            "dev",
            &v.name,
            "root",
            "plug",
            "release_indefinite",
        ],
    );
    let mut stamps = Vec::new();
    wait_stamps(&tx, sent_ids.len(), &mut stamps);
    // the interface goes down: sends fail (ENETDOWN), then it comes back
    run_ok("ip", &["link", "set", "dev", &v.name, "down"]);
    let mut down_errors = 0;
    for k in 0..3u8 {
        match tx.try_send(&data(0x401, &[k])) {
            Err(e) if e.is_interface_down() => down_errors += 1,
            other => panic!("expected interface down, got {other:?}"),
        }
    }
    assert_eq!(down_errors, 3);
    run_ok("ip", &["link", "set", "dev", &v.name, "up"]);
    run_ok("tc", &["qdisc", "replace", "dev", &v.name, "root", "pfifo"]);
    for k in 0..5u8 {
        let (id, _) = tx.send_stamped(&data(0x402, &[k])).expect("send after up");
        sent_ids.push((id, 100 + k));
    }
    wait_stamps(&tx, sent_ids.len(), &mut stamps);
    for (id, k) in &sent_ids {
        let snd: Vec<&TxStamp> = stamps
            .iter()
            .filter(|s| s.id == *id && s.kind == TxStampKind::Sent)
            .collect();
        assert_eq!(
            snd.len(),
            1,
            "one SND stamp for id {id} (frame {k}): {stamps:?}"
        );
        let want = if *k >= 100 { 0x402 } else { 0x400 };
        assert!(snd[0].verified && !snd[0].dropped, "{:?}", snd[0]);
        assert_eq!(snd[0].can_id, Some(want));
    }
    // the frames the full qdisc refused: SCHED stamps marked dropped, never a SND
    let refused: Vec<&TxStamp> = stamps.iter().filter(|s| s.dropped).collect();
    assert_eq!(refused.len(), dropped, "{stamps:?}");
    assert!(
        refused
            .iter()
            .all(|s| s.kind == TxStampKind::Scheduled && s.verified)
    );
    let st = tx.stats().tx_stamps;
    assert_eq!(st.unmatched, 0, "{st:?}");
    eprintln!("TX stamps across ENOBUFS and link down: {st:?}");
}

/// A receiver that does not read while 200 frames arrive keeps only what its
/// minimal receive buffer holds; the kernel counts the rest and reports the
/// count (SO_RXQ_OVFL) on the next frame queued: received + dropped = sent.
#[test]
fn hw_kernel_rx_drops_are_counted_as_candump_shows_them() {
    let v = TempVcan::new();
    let slow = bus(
        &v.name,
        BusOptions {
            rcvbuf: Some(0),
            ..BusOptions::default()
        },
    );
    let n = 200;
    run_ok(
        "cangen",
        &[
            &v.name,
            "-n",
            &n.to_string(),
            "-g",
            "0",
            "-I",
            "123",
            "-L",
            "8",
            "-D",
            "i",
        ],
    );
    let mut got = 0u64;
    while slow.recv(Some(Duration::ZERO)).expect("recv").is_some() {
        got += 1;
    }
    let drops_meminfo = slow.kernel_drops().expect("SO_MEMINFO");
    assert!(got < n, "a minimal buffer held all {n} frames");
    assert_eq!(
        got + drops_meminfo,
        n,
        "received {got} + dropped {drops_meminfo}"
    );
    // the next frame carries the drop count, as candump -d prints it
    cansend(&v.name, "7FF#01");
    let RxEvent::Frame(r) = next(&slow) else {
        panic!()
    };
    assert_eq!(r.frame.raw_id(), 0x7FF);
    let st = slow.stats();
    assert_eq!(st.rx_kernel_drops, drops_meminfo);
    assert_eq!(st.rx_frames, got + 1);
    // a reader with the default buffer loses nothing
    let fast = bus(&v.name, BusOptions::default());
    run_ok(
        "cangen",
        &[&v.name, "-n", "50", "-g", "0", "-I", "124", "-L", "1"],
    );
    let mut k = 0;
    while fast
        .recv(Some(Duration::from_millis(200)))
        .expect("recv")
        .is_some()
    {
        k += 1;
    }
    assert_eq!((k, fast.stats().rx_kernel_drops), (50, 0));
}

/// `scripts/can-up` on vcan in the VM: what applies to a virtual bus (MTU for
/// CAN FD, txqueuelen), the note that bit timing does not, and the errors for a
/// missing or non-CAN interface.
#[test]
fn hw_can_up_on_vcan_sets_what_applies_and_refuses_what_is_not_can() {
    let v = TempVcan::new();
    let script = project_dir().join("scripts/can-up");
    let run = |args: &[&str]| {
        let out = Command::new(&script)
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("run scripts/can-up");
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let sys = |attr: &str| {
        std::fs::read_to_string(format!("/sys/class/net/{}/{attr}", v.name))
            .expect("sysfs")
            .trim()
            .to_string()
    };
    let (code, out, err) = run(&[&v.name, "--fd", "--txqueuelen", "7"]);
    assert_eq!(code, 0, "{out}{err}");
    assert_eq!((sys("mtu"), sys("tx_queue_len")), ("72".into(), "7".into()));
    assert!(
        out.contains(&format!("+ ip link set dev {} mtu 72", v.name)),
        "{out}"
    );
    assert!(
        out.contains("vcan up, mtu 72 (CAN FD), txqueuelen 7"),
        "{out}"
    );
    require_iface(&v.name);
    let (code, out, err) = run(&[&v.name, "--bitrate", "500000", "--txqueuelen", "3"]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("virtual bus): no bit timing"), "{out}");
    assert_eq!((sys("mtu"), sys("tx_queue_len")), ("16".into(), "3".into()));
    // the bus works after it
    let b = bus(&v.name, BusOptions::default());
    cansend(&v.name, "123#01");
    assert!(matches!(next(&b), RxEvent::Frame(r) if r.frame.raw_id() == 0x123));
    let (code, _, err) = run(&["dsmcnone7", "--bitrate", "500000"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("modprobe gs_usb") && err.contains("peak_usb"),
        "{err}"
    );
    let (code, _, err) = run(&["lo", "--bitrate", "500000"]);
    assert_eq!(code, 1);
    assert!(err.contains("not a CAN interface"), "{err}");
}

/// The plant and controller daemons on vcan; a python raw socket writes a
/// bus-off error frame while the loop runs and a "restarted" one 0.6 s later.
/// A loop whose bus reports trouble: `candump -L` on its interface (and a
/// raw socket receiving only error frames, for their kernel RX times: candump
/// cannot log them with `-L`), controller and plant (trace, at most 60 s)
/// running 30 periods, then each error frame of `steps` written by a raw
/// socket (python) with `rows` more trace rows waited for after it; then both
/// daemons stopped and the capture decoded.
struct ErrorRun {
    /// (time, message) of every loop frame in the capture.
    decoded: Vec<(f64, Message)>,
    /// (kernel RX time, error class) of every error frame written.
    errors: Vec<(f64, u32)>,
    plant_err: String,
    ctl_err: String,
}

impl ErrorRun {
    fn new(title: &str, steps: &[(u32, [u8; 8], usize)]) -> ErrorRun {
        use crate::harness::*;
        let run = LoopRun::new(&bus_loop(title, &[]));
        let dump = candump(run.iface(), &[]);
        let err_rx = bus(
            run.iface(),
            BusOptions {
                filters: Some(vec![]),
                ..BusOptions::default()
            },
        );
        let mut errors = Vec::new();
        let ctl = run.daemon("controller", "controller", &[]);
        let (plant, plant_csv) = run.plant_traced(&["--duration", "60"]);
        wait_until(
            "30 trace rows",
            Duration::from_secs(60),
            &[&ctl, &plant],
            || csv_rows(&plant_csv).len() >= 30,
        );
        for (class, data, rows) in steps {
            py_write(run.iface(), &[(*class, *data)]);
            let RxEvent::Error(e) = next(&err_rx) else {
                panic!("a data frame through an empty filter");
            };
            errors.push((e.t_rx_ns as f64 * 1e-9, e.class));
            // python starts slowly under TCG: count periods after it is done
            let mark = csv_rows(&plant_csv).len();
            wait_until(
                "trace rows after an error frame",
                Duration::from_secs(60),
                &[&ctl, &plant],
                || csv_rows(&plant_csv).len() >= mark + rows,
            );
        }
        let plant_err = plant.stop();
        ctl.signal(libc::SIGTERM);
        let ctl_err = ctl.finish();
        std::thread::sleep(Duration::from_millis(100));
        // SIGTERM: candump flushes its (block-buffered, piped) output and exits
        run_ok("kill", &["-TERM", &dump.pid().to_string()]);
        let (out, _) = dump.finish(Duration::from_secs(10));
        let log = parse_log(&out.stdout);
        let map = IdMap::default();
        let decoded = log
            .iter()
            .filter_map(|f| {
                let id = Id::Standard(StandardId::new(f.id as u16)?);
                let m = Message::decode_frame(&WireFrame::new(id, f.data.len() > 8, &f.data), &map);
                m.ok().map(|m| (f.time, m))
            })
            .collect();
        ErrorRun {
            decoded,
            errors,
            plant_err,
            ctl_err,
        }
    }

    fn diag(&self) -> String {
        format!(
            "--- plant ---\n{}\n--- controller ---\n{}",
            self.plant_err, self.ctl_err
        )
    }

    /// When the first error frame of `class` was on the bus.
    fn error_at(&self, class: u32) -> f64 {
        self.errors
            .iter()
            .find(|(_, c)| c & class != 0)
            .unwrap_or_else(|| panic!("no error frame 0x{class:X} captured\n{}", self.diag()))
            .0
    }

    /// STATUS frames of `node` (time, status).
    fn status_of(&self, node: NodeKind) -> Vec<(f64, Status)> {
        self.decoded
            .iter()
            .filter_map(|(t, m)| match m {
                Message::Status(s) if s.node == node => Some((*t, *s)),
                _ => None,
            })
            .collect()
    }
}

/// From a candump capture (STATUS decoded with our codec), the error
/// frames' kernel RX times and the daemons' stop summaries: at the bus-off each daemon
/// sends exactly one STATUS, flagged BUS_OFF, and then nothing at all (no
/// sample, command or STATUS) until the restart; each went fail-safe once by
/// the bus-off, and both are running again, unflagged, at the end.
#[test]
fn hw_daemons_on_bus_off_go_safe_send_nothing_until_the_restart_then_resume() {
    let r = ErrorRun::new(
        "bus test: bus-off and restart",
        &[
            (error::class::BUSOFF, [0; 8], 20),
            (error::class::RESTARTED, [0; 8], 30),
        ],
    );
    let diag = r.diag();
    let restart = r.error_at(error::class::RESTARTED);
    for (node, sends) in [
        (NodeKind::Plant, "SENSOR"),
        (NodeKind::Controller, "COMMAND"),
    ] {
        let status = r.status_of(node);
        let flagged: Vec<f64> = status
            .iter()
            .filter(|(_, s)| s.faults & fault::BUS_OFF != 0)
            .map(|(t, _)| *t)
            .collect();
        assert_eq!(
            flagged.len(),
            1,
            "{node:?}: one STATUS reports the bus-off\n{diag}"
        );
        let from = flagged[0];
        assert!(from < restart, "{node:?}: bus-off STATUS after the restart");
        let sent_meanwhile: Vec<String> = r
            .decoded
            .iter()
            .filter(|(t, m)| {
                *t > from
                    && *t < restart
                    && (m.kind().name().starts_with(sends)
                        || matches!(m, Message::Status(s) if s.node == node))
            })
            .map(|(t, m)| format!("{t:.6} {m:?}"))
            .collect();
        assert!(
            sent_meanwhile.is_empty(),
            "{node:?} sent while bus-off: {sent_meanwhile:?}\n{diag}"
        );
        let running_after = status.iter().any(|(t, s)| {
            *t > restart && s.state == NodeState::Running && s.faults & fault::BUS_OFF == 0
        });
        assert!(
            running_after,
            "{node:?} running again after the restart\n{diag}"
        );
    }
    assert_eq!(
        crate::harness::number_after(
            &r.ctl_err,
            "controller: stopped",
            "fail-safe entries by bus-off "
        ),
        Some(1),
        "{diag}"
    );
    assert_eq!(
        crate::harness::number_after(&r.plant_err, "plant: stopped", "safe entries by bus-off "),
        Some(1),
        "{diag}"
    );
    for l in [&r.ctl_err, &r.plant_err] {
        assert!(l.contains("1 bus-off, 1 restart, 1 recovery"), "{diag}");
    }
}

/// An error-passive controller state (CAN_ERR_CRTL, RX and TX passive) and
/// later error-active again, written by a raw socket: both daemons warn
/// "… is error-passive", flag STATUS bit 9 (decoded from the candump
/// capture) while the loop keeps running — samples and commands keep going
/// out, STATUS stays `running`, no fail-safe by the bus — and clear the bit
/// once error-active again.
#[test]
fn hw_daemons_on_error_passive_warn_flag_status_bit_9_and_keep_running() {
    use dsmc_can::can::error::ctrl;
    let r = ErrorRun::new(
        "bus test: error-passive",
        &[
            (
                error::class::CRTL,
                [0, ctrl::RX_PASSIVE | ctrl::TX_PASSIVE, 0, 0, 0, 0, 0, 0],
                30,
            ),
            (error::class::CRTL, [0, ctrl::ACTIVE, 0, 0, 0, 0, 0, 0], 30),
        ],
    );
    let diag = r.diag();
    let passive = r.error_at(error::class::CRTL);
    let active = r
        .errors
        .iter()
        .filter(|(_, c)| c & error::class::CRTL != 0)
        .nth(1)
        .expect("second CRTL error frame")
        .0;
    for (node, who, sends) in [
        (NodeKind::Plant, "plant", "SENSOR"),
        (NodeKind::Controller, "controller", "COMMAND"),
    ] {
        let log = if node == NodeKind::Plant {
            &r.plant_err
        } else {
            &r.ctl_err
        };
        assert!(
            log.contains(&format!("{who}: ")) && log.contains("is error-passive"),
            "{who}: no error-passive warning\n{diag}"
        );
        let status = r.status_of(node);
        let flagged: Vec<&(f64, Status)> = status
            .iter()
            .filter(|(_, s)| s.faults & fault::ERROR_PASSIVE != 0)
            .collect();
        assert!(
            flagged.len() >= 3,
            "{node:?}: STATUS bit 9 while passive\n{diag}"
        );
        let early: Vec<_> = flagged.iter().filter(|(t, _)| *t <= passive).collect();
        assert!(
            early.is_empty(),
            "{node:?}: flagged before the error frame at {passive:.6}: {early:?}"
        );
        // running with the bit (a period's hold, or a sensor timeout when the
        // emulator stalls a process, is load, not the bus: the summaries show
        // no fail-safe by the bus, below)
        let running = flagged
            .iter()
            .filter(|(_, s)| s.state == NodeState::Running)
            .count();
        assert!(
            running * 2 >= flagged.len(),
            "{node:?}: {running} of {} flagged STATUS running: {flagged:?}",
            flagged.len()
        );
        let (first, last) = (flagged[0].0, flagged[flagged.len() - 1].0);
        assert!(
            last < active + 1.0,
            "{node:?}: bit 9 kept after error-active"
        );
        let sent_while_passive = r
            .decoded
            .iter()
            .filter(|(t, m)| (first..=last).contains(t) && m.kind().name().starts_with(sends))
            .count();
        assert!(
            sent_while_passive >= 10,
            "{node:?} sent {sent_while_passive} {sends} frames while error-passive\n{diag}"
        );
        assert!(
            status
                .iter()
                .any(|(t, s)| *t > active && s.faults & fault::ERROR_PASSIVE == 0),
            "{node:?}: bit 9 cleared once error-active\n{diag}"
        );
    }
    assert_eq!(
        crate::harness::number_after(
            &r.ctl_err,
            "controller: stopped",
            "fail-safe entries by bus-off "
        ),
        Some(0),
        "{diag}"
    );
    assert_eq!(
        crate::harness::number_after(&r.plant_err, "plant: stopped", "safe entries by bus-off "),
        Some(0),
        "{diag}"
    );
}
