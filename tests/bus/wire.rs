//! The wire format and socket layer on a real vcan bus: our encoder/decoder
//! through kernel sockets, can-utils (`cansend`, `candump -L`) as peers,
//! python `cantools` with dbc/dsmc.dbc as independent decoder, kernel RX
//! timestamps, filters, error frames, ENOBUFS retry, documented errors.

use std::io::Write;
use std::process::Stdio;
use std::time::Duration;

use dsmc_can::can::dump::{DumpEvent, DumpWriter, read_log};
use dsmc_can::can::*;
use socketcan::{CanAnyFrame, CanErrorFrame};

use crate::common::*;

// ---------- small helpers (this file only) ----------

const WAIT: Option<Duration> = Some(PATIENCE);

fn bus(iface: &str, opts: BusOptions) -> CanBus {
    require_iface(iface);
    CanBus::open(iface, opts).unwrap_or_else(|e| panic!("open {iface}: {e}"))
}

fn classic(iface: &str) -> CanBus {
    bus(iface, BusOptions::default())
}

fn fd(iface: &str) -> CanBus {
    bus(
        iface,
        BusOptions {
            fd: true,
            ..BusOptions::default()
        },
    )
}

/// Next data frame (error frames are not expected here).
fn next_frame(b: &CanBus) -> Received {
    match b.recv(WAIT).unwrap_or_else(|e| panic!("recv: {e}")) {
        Some(RxEvent::Frame(r)) => r,
        Some(RxEvent::Error(e)) => panic!("unexpected error frame {e:?}"),
        None => panic!("no frame within {PATIENCE:?}"),
    }
}

fn nothing_within(b: &CanBus, ms: u64) -> bool {
    b.recv(Some(Duration::from_millis(ms))).unwrap().is_none()
}

/// One message of every classic kind (with varied values) for sample `k`.
fn classic_messages(k: u32, t_ns: i64) -> Vec<Message> {
    let seq = k as u8;
    let t_us = stamp_us(t_ns);
    let x = (k as f32) * 0.37 - 5.0;
    let mut v = vec![
        Message::Sync(SyncFrame { counter: seq, t_us }),
        Message::Command(CommandFrame {
            seq,
            index: (k % 4) as u8,
            sample_ref: seq & 0xF,
            t_us,
            u: -x * 1e3,
        }),
        Message::DelayReport(DelayReport {
            seq,
            frame: FrameKind::Sensor((k % 8) as u8),
            direction: if k.is_multiple_of(2) {
                Direction::AtoB
            } else {
                Direction::BtoA
            },
            frame_seq: seq.wrapping_sub(1),
            delay_us: if k.is_multiple_of(5) {
                None
            } else {
                Some(6400 + k)
            },
            drops: k as u16,
        }),
        Message::Status(Status {
            node: NodeKind::from_index((k % 4) as u8).unwrap(),
            seq,
            state: NodeState::from_u8((k % 6) as u8).unwrap(),
            faults: (k as u16).rotate_left(3),
            rejected: k as u16 * 3,
            lost: k as u16 * 7,
        }),
    ];
    let count = (k % 8) as u8 + 1;
    for index in 0..count {
        v.push(Message::Sensor(SensorFrame {
            seq,
            index,
            count,
            kind: if k.is_multiple_of(3) {
                SampleKind::Output
            } else {
                SampleKind::State
            },
            t_us,
            value: x + f32::from(index) * 1e-3,
        }));
    }
    v
}

fn fd_message(k: u32, t_ns: i64) -> Message {
    let count = (k % 8) as u8 + 1;
    let mut values = [0f32; 8];
    for (i, x) in values.iter_mut().take(usize::from(count)).enumerate() {
        *x = (k as f32) * 1.5 - i as f32 * 0.25;
    }
    Message::SensorFd(SensorFdFrame {
        seq: k as u8,
        count,
        kind: SampleKind::State,
        t_us: stamp_us(t_ns),
        values,
    })
}

/// DBC message name and physical signal values cantools must report.
fn expected_signals(msg: &Message) -> (String, Vec<(String, f64)>) {
    let mut s: Vec<(String, f64)> = Vec::new();
    let mut put = |k: &str, v: f64| s.push((k.to_string(), v));
    let name = match msg {
        Message::Sync(f) => {
            put("counter", f.counter.into());
            put("t_us", f.t_us.into());
            "SYNC".to_string()
        }
        Message::Command(f) => {
            put("seq", f.seq.into());
            put("t_us", f.t_us.into());
            put("sample_ref", f.sample_ref.into());
            put("u", f.u.into());
            format!("COMMAND_{}", f.index)
        }
        Message::Sensor(f) => {
            put("seq", f.seq.into());
            put("t_us", f.t_us.into());
            put("count", f.count.into());
            put("kind", (f.kind as u8).into());
            put("value", f.value.into());
            format!("SENSOR_{}", f.index)
        }
        Message::SensorFd(f) => {
            put("seq", f.seq.into());
            put("t_us", f.t_us.into());
            put("count", f.count.into());
            put("kind", (f.kind as u8).into());
            for i in 0..usize::from(f.count) {
                put(&format!("x{i}"), f.values[i].into());
            }
            "SENSOR_FD".to_string()
        }
        Message::DelayReport(f) => {
            put("seq", f.seq.into());
            put("frame", f.frame.offset().into());
            put("direction", (f.direction as u8).into());
            put("dropped", u8::from(f.delay_us.is_none()).into());
            put("frame_seq", f.frame_seq.into());
            put("delay", f.delay_us.unwrap_or(0).into());
            put("drops", f.drops.into());
            "DELAY_REPORT".to_string()
        }
        Message::Status(f) => {
            put("seq", f.seq.into());
            put("state", (f.state as u8).into());
            put("faults", f.faults.into());
            put("rejected", f.rejected.into());
            put("lost", f.lost.into());
            format!(
                "STATUS_{}",
                ["CONTROLLER", "PLANT", "GATEWAY", "MONITOR"][f.node as usize]
            )
        }
    };
    (name, s)
}

/// Decode a candump `-L` log with python cantools and dbc/dsmc.dbc:
/// one JSON object per frame line: {"name": .., "signals": {..}}.
fn cantools_decode_log(log: &str) -> Vec<serde_json::Value> {
    const SCRIPT: &str = r###"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for line in sys.stdin:
    line = line.strip()
    if not line:
        continue
    ts, iface, frame = line.split()
    if "##" in frame:
        fid, rest = frame.split("##")
        data = bytes.fromhex(rest[1:])
    else:
        fid, rest = frame.split("#")
        data = bytes.fromhex(rest)
    m = db.get_message_by_frame_id(int(fid, 16))
    sig = m.decode(data, decode_choices=False, allow_truncated=True)
    out.append({"name": m.name, "signals": sig})
json.dump(out, sys.stdout)
"###;
    let dbc = project_dir().join("dbc/dsmc.dbc");
    let mut child = crate::python::python()
        .arg("-c")
        .arg(SCRIPT)
        .arg(&dbc)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 with cantools");
    let _ = child.stdin.take().unwrap().write_all(log.as_bytes());
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cantools: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<Vec<serde_json::Value>>(&out.stdout).unwrap()
}

fn f32_eq(a: f64, b: f64) -> bool {
    (a as f32).to_bits() == (b as f32).to_bits()
}

// ---------- tests ----------

#[test]
fn wire_encode_send_receive_decode_on_vcan() {
    let iface = vcan0();
    let map = IdMap::default();
    let tx = classic(iface);
    let rx = bus(
        iface,
        BusOptions {
            filters: Some(vec![map.block_filter()]),
            ..BusOptions::default()
        },
    );
    let t_begin = now_realtime_ns();
    let mut last_rx = i64::MIN;
    let mut n = 0;
    for k in 0..300u32 {
        let t_sample = now_realtime_ns();
        for msg in classic_messages(k, t_sample) {
            let f = msg.encode(&map).unwrap();
            let info = tx.send(&f).unwrap();
            let r = next_frame(&rx);
            assert_eq!(r.frame, f, "frame changed on the bus");
            let back = Message::decode_frame(&r.frame, &map).unwrap();
            assert_eq!(back, msg);
            // Kernel RX stamp: same clock as our TX time, after it, before now, monotonic.
            assert!(
                r.t_rx_ns >= info.t_tx_ns,
                "rx {} before tx {}",
                r.t_rx_ns,
                info.t_tx_ns
            );
            assert!(r.t_rx_ns <= now_realtime_ns());
            assert!(r.t_rx_ns >= last_rx, "RX timestamps went backwards");
            assert!(
                r.t_rx_ns - info.t_tx_ns < 1_000_000_000,
                "implausible one-way time"
            );
            last_rx = r.t_rx_ns;
            // Delay from the 20-bit sample stamp to the kernel RX time.
            if let Message::Sensor(s) = back {
                let d = stamp_delay_ns(s.t_us, r.t_rx_ns);
                assert!((0..1_000_000_000).contains(&d), "sample-to-rx delay {d} ns");
                assert!(d >= r.t_rx_ns - t_sample - 1000 && d <= r.t_rx_ns - t_sample + 1000);
            }
            n += 1;
        }
    }
    assert!(last_rx >= t_begin);
    let (st, sr) = (tx.stats(), rx.stats());
    assert_eq!(st.tx_frames, n);
    assert_eq!(sr.rx_frames, n);
    assert_eq!(sr.rx_no_timestamp, 0, "kernel RX timestamps missing");
    assert_eq!(st.tx_dropped, 0);
}

#[test]
fn wire_fd_frames_carry_the_whole_state() {
    let v = TempVcan::new();
    let map = IdMap::default();
    let tx = fd(&v.name);
    let rx = fd(&v.name);
    let classic_rx = classic(&v.name);
    for k in 0..64u32 {
        let msg = fd_message(k, now_realtime_ns());
        let f = msg.encode(&map).unwrap();
        assert!(f.fd);
        tx.send(&f).unwrap();
        let r = next_frame(&rx);
        assert!(r.frame.fd);
        assert_eq!(Message::decode_frame(&r.frame, &map).unwrap(), msg);
    }
    // A classic socket never sees FD frames (the kernel drops them for it);
    // it does see the classic frame sent after them.
    let c = CommandFrame {
        seq: 1,
        index: 0,
        sample_ref: 1,
        t_us: 1,
        u: 2.0,
    }
    .encode(&map)
    .unwrap();
    tx.send(&c).unwrap();
    assert_eq!(next_frame(&classic_rx).frame, c);
    assert_eq!(next_frame(&rx).frame, c);
    // FD frame on a classic socket: a clear error, not a kernel EINVAL.
    let e = classic_rx
        .send(&fd_message(3, 0).encode(&map).unwrap())
        .unwrap_err();
    assert!(matches!(e, SocketError::BadFrame { .. }), "{e}");
}

#[test]
fn wire_cansend_frames_are_decoded() {
    let iface = vcan0();
    let map = IdMap::default();
    let rx = bus(
        iface,
        BusOptions {
            fd: true,
            filters: Some(vec![map.block_filter()]),
            ..BusOptions::default()
        },
    );
    // Bytes written by hand from docs/protocol.md.
    // COMMAND_0: seq 7, t_us 999 (0x3E7), sample_ref 3, u = -1.25 (0xBFA00000).
    cansend(iface, "104#07E703300000A0BF");
    // SENSOR_2: seq 200, t_us 0xFFFFF, count 3 (raw 2), kind output (bit 31), value 0.5 (0x3F000000).
    cansend(iface, "10A#C8FFFFAF0000003F");
    // SYNC: counter 9, t_us 0x12345.
    cansend(iface, "100#09452301");
    // DELAY_REPORT: seq 1, frame SENSOR_0 (8), b_to_a, frame_seq 42, delay 6400 us, drops 2.
    cansend(iface, "114#01282A0019000200");
    // STATUS_GATEWAY: seq 5, failsafe, faults 0x0101, rejected 2, lost 3.
    cansend(iface, "11A#0503010102000300");
    // SENSOR_FD (FD, 12 bytes): seq 4, count 2, t_us 16, values 1.0, -2.0.
    cansend(iface, "110##0041000100000803F000000C0");
    // Malformed: COMMAND_0 with 2 bytes; unknown offset 0x101; NaN value.
    cansend(iface, "104#0102");
    cansend(iface, "101#0000000000000000");
    cansend(iface, "108#000000000000C07F");

    let want = [
        Message::Command(CommandFrame {
            seq: 7,
            index: 0,
            sample_ref: 3,
            t_us: 999,
            u: -1.25,
        }),
        Message::Sensor(SensorFrame {
            seq: 200,
            index: 2,
            count: 3,
            kind: SampleKind::Output,
            t_us: 0xFFFFF,
            value: 0.5,
        }),
        Message::Sync(SyncFrame {
            counter: 9,
            t_us: 0x12345,
        }),
        Message::DelayReport(DelayReport {
            seq: 1,
            frame: FrameKind::Sensor(0),
            direction: Direction::BtoA,
            frame_seq: 42,
            delay_us: Some(6400),
            drops: 2,
        }),
        Message::Status(Status {
            node: NodeKind::Gateway,
            seq: 5,
            state: NodeState::FailSafe,
            faults: 0x0101,
            rejected: 2,
            lost: 3,
        }),
        Message::SensorFd(SensorFdFrame {
            seq: 4,
            count: 2,
            kind: SampleKind::State,
            t_us: 16,
            values: [1.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        }),
    ];
    for w in &want {
        let r = next_frame(&rx);
        assert_eq!(Message::decode_frame(&r.frame, &map).unwrap(), *w);
    }
    let e = Message::decode_frame(&next_frame(&rx).frame, &map).unwrap_err();
    assert_eq!(
        e,
        WireError::Dlc {
            frame: "COMMAND",
            expected: 8,
            got: 2
        }
    );
    let e = Message::decode_frame(&next_frame(&rx).frame, &map).unwrap_err();
    assert_eq!(
        e,
        WireError::UnknownId {
            id: 0x101,
            extended: false,
            base: 0x100
        }
    );
    let e = Message::decode_frame(&next_frame(&rx).frame, &map).unwrap_err();
    assert_eq!(
        e,
        WireError::NotFinite {
            frame: "SENSOR",
            field: "value"
        }
    );
}

#[test]
fn wire_candump_capture_decodes_with_cantools_to_the_same_values() {
    let iface = vcan0();
    let map = IdMap::default();
    let tx = fd(iface);
    let mut msgs = Vec::new();
    for k in 0..40u32 {
        msgs.extend(classic_messages(
            k,
            now_realtime_ns() - i64::from(k) * 7_000_000,
        ));
        msgs.push(fd_message(k, now_realtime_ns()));
    }
    // Our own receiver logs what it sees in the same format as candump.
    let rx = bus(
        iface,
        BusOptions {
            fd: true,
            ..BusOptions::default()
        },
    );
    let dump = candump(iface, &["-n", &msgs.len().to_string()]);
    let mut ours = DumpWriter::new(Vec::new());
    for m in &msgs {
        tx.send(&m.encode(&map).unwrap()).unwrap();
        // Read as we go: a burst of ~400 frames would overflow the receive buffer.
        let r = next_frame(&rx);
        ours.write_frame(r.t_rx_ns, iface, &r.frame).unwrap();
    }
    let (out, exited) = dump.finish(PATIENCE);
    let log = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        exited,
        "candump did not see all {} frames: {log}",
        msgs.len()
    );
    let ours = String::from_utf8(ours.into_inner()).unwrap();
    // Same frames, same text: the kernel stamps a frame once for all receivers.
    assert_eq!(ours, log, "our -L log differs from candump's");

    // Our reader parses candump's log back into the frames we sent.
    let recs = read_log(log.as_bytes()).unwrap();
    assert_eq!(recs.len(), msgs.len());
    for (r, m) in recs.iter().zip(&msgs) {
        let DumpEvent::Frame(f) = r.event else {
            panic!("error frame in log")
        };
        assert_eq!(Message::decode_frame(&f, &map).unwrap(), *m);
    }

    // cantools + our DBC decode candump's capture to the values we encoded.
    let dec = cantools_decode_log(&log);
    assert_eq!(dec.len(), msgs.len());
    for (d, m) in dec.iter().zip(&msgs) {
        let (name, want) = expected_signals(m);
        assert_eq!(d["name"].as_str(), Some(name.as_str()), "{m:?}");
        for (k, v) in want {
            let g = d["signals"][&k]
                .as_f64()
                .unwrap_or_else(|| panic!("{name}: no signal {k}"));
            assert!(f32_eq(g, v), "{name}.{k}: cantools {g}, ours {v}");
        }
    }
}

#[test]
fn wire_filters_select_frames() {
    let iface = vcan0();
    let map = IdMap::default();
    let other = IdMap::new(0x200).unwrap();
    let ext = IdMap::new_extended(0x100).unwrap();
    let tx = classic(iface);
    let rx = bus(
        iface,
        BusOptions {
            filters: Some(vec![map.sensor_filter()]),
            ..BusOptions::default()
        },
    );
    let s = |seq, index| SensorFrame {
        seq,
        index,
        count: 8,
        kind: SampleKind::State,
        t_us: 0,
        value: 1.0,
    };
    let cmd = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 0.0,
    };
    let status = Status {
        node: NodeKind::Plant,
        seq: 0,
        state: NodeState::Running,
        faults: 0,
        rejected: 0,
        lost: 0,
    };
    let frames = [
        cmd.encode(&map).unwrap(),
        s(1, 0).encode(&other).unwrap(), // another loop
        s(2, 3).encode(&ext).unwrap(),   // same number, 29-bit
        status.encode(&map).unwrap(),
        s(3, 0).encode(&map).unwrap(),
        s(4, 7).encode(&map).unwrap(),
    ];
    for f in &frames {
        tx.send(f).unwrap();
    }
    assert_eq!(next_frame(&rx).frame, frames[4]);
    assert_eq!(next_frame(&rx).frame, frames[5]);
    assert!(nothing_within(&rx, 100), "filtered frames got through");
    // Re-filter at run time: status frames of this loop only.
    rx.set_filters(&[map.status_filter()]).unwrap();
    for f in &frames {
        tx.send(f).unwrap();
    }
    assert_eq!(next_frame(&rx).frame, frames[3]);
    assert!(nothing_within(&rx, 100));
    // No filters = no data frames at all (a send-only socket).
    rx.set_filters(&[]).unwrap();
    tx.send(&frames[3]).unwrap();
    assert!(nothing_within(&rx, 100));
    assert!(
        rx.try_recv().unwrap().is_none(),
        "non-blocking read of an empty queue"
    );
}

#[test]
fn wire_error_frames_are_counted_decoded_and_never_data() {
    let iface = vcan0();
    let tx = classic(iface);
    let with = classic(iface);
    let without = bus(
        iface,
        BusOptions {
            error_frames: false,
            ..BusOptions::default()
        },
    );
    // CAN_ERR_CRTL (0x4) with data[1] = CAN_ERR_CRTL_RX_WARNING (0x04).
    let ef = CanErrorFrame::new_error(0x4, &[0, 0x04, 0, 0, 0, 0, 0, 0]).unwrap();
    tx.send_can(&CanAnyFrame::Error(ef)).unwrap();
    let data = CommandFrame {
        seq: 9,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 1.0,
    }
    .encode(&IdMap::default())
    .unwrap();
    tx.send(&data).unwrap();
    match with.recv(WAIT).unwrap() {
        Some(RxEvent::Error(e)) => {
            assert_eq!(e.class, 0x4);
            assert_eq!(e.data[1], 0x04);
            assert_eq!(
                e.error.reported_level(),
                Some(dsmc_can::can::ErrorLevel::Warning)
            );
            assert!(e.t_rx_ns > 0);
        }
        other => panic!("expected the error frame, got {other:?}"),
    }
    assert_eq!(next_frame(&with).frame, data);
    assert_eq!(with.stats().rx_error_frames, 1);
    assert_eq!(with.stats().rx_frames, 1);
    // Without the error mask the error frame never shows up.
    assert_eq!(next_frame(&without).frame, data);
    assert_eq!(without.stats().rx_error_frames, 0);
}

#[test]
fn wire_full_tx_queue_is_retried_and_counted() {
    assert!(
        vcan_echo(),
        "this test needs vcan loaded with echo=1 (scripts/vm-run --echo does it) so a qdisc can hold frames"
    );
    let v = TempVcan::new();
    // A qdisc that holds 4 frames for 20 ms: the 5th write in a burst gets ENOBUFS.
    run_ok(
        "tc",
        &[
            "qdisc", "add", "dev", &v.name, "root", "netem", "delay", "20ms", "limit", "4",
        ],
    );
    let map = IdMap::default();
    let rx = classic(&v.name);
    let patient = bus(
        &v.name,
        BusOptions {
            tx_attempts: 1000,
            tx_retry_wait: Duration::from_micros(200),
            ..BusOptions::default()
        },
    );
    let n = 40u32;
    for k in 0..n {
        let f = SyncFrame {
            counter: k as u8,
            t_us: 0,
        }
        .encode(&map)
        .unwrap();
        patient
            .send(&f)
            .unwrap_or_else(|e| panic!("frame {k}: {e}"));
    }
    let st = patient.stats();
    assert_eq!(st.tx_frames, u64::from(n));
    assert_eq!(st.tx_dropped, 0);
    assert!(
        st.tx_enobufs > 0,
        "the burst never hit a full queue: {st:?}"
    );
    for k in 0..n {
        let Message::Sync(s) = Message::decode_frame(&next_frame(&rx).frame, &map).unwrap() else {
            panic!()
        };
        assert_eq!(s.counter, k as u8, "frames lost or reordered by the retry");
    }
    // One attempt only: the burst overflows, the error says so and is counted.
    let hasty = bus(
        &v.name,
        BusOptions {
            tx_attempts: 1,
            ..BusOptions::default()
        },
    );
    let mut full = 0;
    for k in 0..20u8 {
        match hasty.send(
            &SyncFrame {
                counter: k,
                t_us: 0,
            }
            .encode(&map)
            .unwrap(),
        ) {
            Ok(_) => {}
            Err(SocketError::TxQueueFull { attempts: 1, .. }) => full += 1,
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(full > 0);
    assert_eq!(hasty.stats().tx_dropped, full);
}

#[test]
fn wire_missing_or_down_interface_gives_the_documented_error() {
    let e = dsmc_can::can::open("dsmcnone0").unwrap_err();
    assert!(
        matches!(e, SocketError::NoInterface { ref ifname } if ifname == "dsmcnone0"),
        "{e:?}"
    );
    assert!(e.is_no_can());
    assert!(e.to_string().contains("scripts/vcan-up"), "{e}");
    assert_eq!(
        dsmc_can::cli::exit_code_of(&e.into_anyhow()),
        dsmc_can::cli::exit::NO_CAN
    );
    // Not a CAN interface.
    let e = dsmc_can::can::open("lo").unwrap_err();
    assert!(matches!(e, SocketError::NotCan { .. }), "{e:?}");
    // Down at open time, and going down under an open socket.
    let v = TempVcan::new();
    let b = classic(&v.name);
    run_ok("ip", &["link", "set", "dev", &v.name, "down"]);
    let e = dsmc_can::can::open(&v.name).unwrap_err();
    assert!(matches!(e, SocketError::InterfaceDown { .. }), "{e:?}");
    assert!(e.to_string().contains("ip link set up"), "{e}");
    let f = SyncFrame {
        counter: 0,
        t_us: 0,
    }
    .encode(&IdMap::default())
    .unwrap();
    let e = b.send(&f).unwrap_err();
    assert!(matches!(e, SocketError::InterfaceDown { .. }), "{e:?}");
    // And back up: the same socket works again.
    run_ok("ip", &["link", "set", "dev", &v.name, "up"]);
    let rx = classic(&v.name);
    // The down event may be reported once on the old socket's next read.
    let _ = b.try_recv();
    b.send(&f).unwrap();
    assert_eq!(next_frame(&rx).frame, f);
}

#[test]
fn wire_raw_fd_polls_and_timeouts() {
    let iface = vcan0();
    let map = IdMap::default();
    let tx = classic(iface);
    let rx = bus(
        iface,
        BusOptions {
            filters: Some(vec![map.filter(FrameKind::Sync)]),
            ..BusOptions::default()
        },
    );
    assert!(rx.recv(Some(Duration::from_millis(20))).unwrap().is_none());
    assert!(!rx.wait_readable(Some(Duration::ZERO)).unwrap());
    let f = SyncFrame {
        counter: 1,
        t_us: 2,
    }
    .encode(&map)
    .unwrap();
    tx.send(&f).unwrap();
    // poll(2) on the raw fd, as an event loop would.
    use std::os::fd::AsRawFd;
    let mut p = libc::pollfd {
        fd: rx.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let n = unsafe { libc::poll(&mut p, 1, PATIENCE.as_millis() as i32) };
    assert_eq!(n, 1);
    assert!(p.revents & libc::POLLIN != 0);
    match rx.try_recv().unwrap() {
        Some(RxEvent::Frame(r)) => assert_eq!(r.frame, f),
        other => panic!("{other:?}"),
    }
}

#[test]
fn wire_large_receive_buffer_holds_a_burst() {
    let v = TempVcan::new();
    let map = IdMap::default();
    let tx = classic(&v.name);
    let rx = bus(
        &v.name,
        BusOptions {
            rcvbuf: Some(8 << 20),
            ..BusOptions::default()
        },
    );
    let n = 3000u32;
    for k in 0..n {
        tx.send(
            &SyncFrame {
                counter: k as u8,
                t_us: k,
            }
            .encode(&map)
            .unwrap(),
        )
        .unwrap();
    }
    // Nothing was read during the burst; every frame must still be queued, in order.
    for k in 0..n {
        let f = next_frame(&rx).frame;
        assert_eq!(
            Message::decode_frame(&f, &map).unwrap(),
            Message::Sync(SyncFrame {
                counter: k as u8,
                t_us: k
            }),
            "frame {k}"
        );
    }
    assert!(rx.try_recv().unwrap().is_none());
}
