//! Authenticated SENSOR_FD frames (src/can/auth.rs, issue 16 item 7): the
//! plant signs each sample with its own freshness, the controller verifies it
//! before decoding. Round trip for every count, every flipped bit, wrong key,
//! a frame moved to another ID, replay and reordering, stale and future
//! freshness, truncated and unsigned frames, the count of each rejection kind
//! in the daemons' `RejectCounts` (`daemon::reject::decode_received`), the
//! layout and MAC checked against Python's `hmac` (an independent
//! implementation, which also builds frames for Rust to verify), and the
//! signed frames read with `cantools` and dbc/dsmc.dbc.

#[path = "support/python.rs"]
mod python;

use dsmc_can::can::auth::*;
use dsmc_can::can::*;
use dsmc_can::daemon::reject::{FrameRejection, RejectCounts, decode_received};
use socketcan::{Id, StandardId};
use std::io::Write;
use std::process::Stdio;

const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
const OTHER_HEX: &str = "ff0102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
/// A fixed "now": 2026-12-15 in ns, CLOCK_REALTIME.
const NOW_NS: i64 = 1_797_292_800_000_000_000;
const NOW_US: u64 = (NOW_NS / 1000) as u64;

fn auth() -> Authenticator {
    Authenticator::new(&Key::from_hex(KEY_HEX).unwrap())
}

fn map() -> IdMap {
    IdMap::default()
}

fn sample(seq: u8, count: u8) -> SensorFdFrame {
    let mut values = [0f32; MAX_STATES];
    for (i, v) in values[..usize::from(count)].iter_mut().enumerate() {
        *v = 0.25 * i as f32 - 1.0 + f32::from(seq) * 1e-3;
    }
    SensorFdFrame {
        seq,
        count,
        kind: SampleKind::State,
        t_us: 0x5_4321,
        values,
    }
}

fn received(frame: WireFrame, t_rx_ns: i64) -> Received {
    Received {
        frame,
        t_rx_ns,
        clock: StampClock::Kernel,
        hw_ns: None,
        own: false,
    }
}

fn sensor_of(v: &VerifiedMessage) -> SensorFdFrame {
    match v.message {
        Message::SensorFd(s) => s,
        m => panic!("not a SENSOR_FD: {m:?}"),
    }
}

/// Lengths 20, 24, 32, 32, 48, 48, 48, 48 for count 1..8 (docs/protocol.md):
/// the plain content unchanged in front, freshness and MAC in the last 12
/// bytes, zeros between; verifies to the same sample.
#[test]
fn auth_sensor_round_trip_for_every_count() {
    let want = [20usize, 24, 32, 32, 48, 48, 48, 48];
    let mut tx = auth();
    let mut rx = auth();
    for count in 1..=8u8 {
        let s = sample(count, count);
        let now = NOW_NS + i64::from(count) * 1_000_000;
        let f = tx.sign_sensor(&s, &map(), now).unwrap();
        let len = want[usize::from(count) - 1];
        assert!(f.fd, "count {count}");
        assert_eq!(f.raw_id(), 0x110);
        assert_eq!(f.data().len(), len, "count {count}");
        assert_eq!(sensor_fd_len(count), len);
        let content = 4 + 4 * usize::from(count);
        let plain = s.encode(&map()).unwrap();
        assert_eq!(&f.data()[..content], &plain.data()[..content]);
        assert!(f.data()[content..len - 12].iter().all(|b| *b == 0));
        let fv = (now / 1000) as u32;
        assert_eq!(&f.data()[len - 12..len - 8], &fv.to_le_bytes());
        let v = rx.verify_message(&f, &map(), now + 3_000_000).unwrap();
        assert_eq!(sensor_of(&v), s);
        assert_eq!(v.freshness, (now / 1000) as u64);
        // The command-only check refuses it without touching its history.
        assert!(matches!(
            rx.verify(&f, &map(), now),
            Err(AuthError::NotCommand { id: 0x110 })
        ));
    }
    assert_eq!(rx.counts().accepted, 8);
}

#[test]
fn auth_sensor_every_flipped_bit_is_rejected() {
    // count 3: 16 bytes of content, 4 of padding, 12 of trailer
    let f = auth()
        .sign_message_with(&Message::SensorFd(sample(7, 3)), &map(), NOW_US)
        .unwrap();
    assert_eq!(f.data().len(), 32);
    for bit in 0..f.data().len() * 8 {
        let mut g = f;
        g.data[bit / 8] ^= 1 << (bit % 8);
        let e = auth().verify_message(&g, &map(), NOW_NS).unwrap_err();
        // Flipping the count bits changes the expected length: a format error.
        assert!(
            matches!(e, AuthError::BadMac { .. } | AuthError::Length { .. }),
            "bit {bit}: {e}"
        );
        if !(28..31).contains(&bit) {
            assert!(matches!(e, AuthError::BadMac { .. }), "bit {bit}: {e}");
        }
    }
}

/// Another key fails the MAC; a count-1 sample (20 bytes, like a signed
/// COMMAND) moved to a COMMAND ID fails it too (the ID and the kind's domain
/// are signed), and a signed COMMAND moved to the SENSOR_FD ID is refused.
#[test]
fn auth_sensor_wrong_key_and_moved_id_fail() {
    let f = auth().sign_sensor(&sample(1, 2), &map(), NOW_NS).unwrap();
    let mut other = Authenticator::new(&Key::from_hex(OTHER_HEX).unwrap());
    let e = other.verify_message(&f, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::BadMac { id: 0x110, .. }), "{e}");
    assert!(e.to_string().contains("SENSOR_FD 0x110"), "{e}");
    let one = auth().sign_sensor(&sample(1, 1), &map(), NOW_NS).unwrap();
    assert_eq!(one.data().len(), AUTH_LEN);
    let mut moved = one;
    moved.id = Id::Standard(StandardId::new(0x104).unwrap());
    let e = auth().verify_message(&moved, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::BadMac { id: 0x104, .. }), "{e}");
    let c = CommandFrame {
        seq: 1,
        index: 0,
        sample_ref: 1,
        t_us: 17,
        u: 0.5,
    };
    let mut cmd = auth().sign(&c, &map(), NOW_NS).unwrap();
    cmd.id = Id::Standard(StandardId::new(0x110).unwrap());
    let e = auth().verify_message(&cmd, &map(), NOW_NS).unwrap_err();
    assert!(
        matches!(e, AuthError::BadMac { .. } | AuthError::Length { .. }),
        "{e}"
    );
}

/// A recorded sequence replayed: each frame again is a replay, an older one
/// too; SENSOR_FD and COMMAND keep separate histories in one authenticator;
/// outside the window (either way) is stale; rejections move no history.
#[test]
fn auth_sensor_replay_window_and_stale() {
    let mut plant = auth();
    let recorded: Vec<WireFrame> = (0..5u8)
        .map(|k| {
            plant
                .sign_sensor(&sample(k, 2), &map(), NOW_NS + i64::from(k) * 30_000_000)
                .unwrap()
        })
        .collect();
    let mut ctl = Authenticator::with_window(&auth_key(), 500_000).unwrap();
    for (k, f) in recorded.iter().enumerate() {
        let t = NOW_NS + k as i64 * 30_000_000 + 2_000_000;
        assert_eq!(
            sensor_of(&ctl.verify_message(f, &map(), t).unwrap()).seq,
            k as u8
        );
    }
    // A command accepted on 0x104 with a newer freshness does not block sensor frames.
    let c = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 1,
        u: 0.0,
    };
    let late = NOW_NS + 200_000_000;
    let cf = auth().sign(&c, &map(), late).unwrap();
    assert!(ctl.verify(&cf, &map(), late).is_ok());
    let t_end = NOW_NS + 130_000_000;
    for f in &recorded {
        let e = ctl.verify_message(f, &map(), t_end).unwrap_err();
        assert!(matches!(e, AuthError::Replay { id: 0x110, .. }), "{e}");
    }
    let next = plant.sign_sensor(&sample(5, 2), &map(), t_end).unwrap();
    assert!(ctl.verify_message(&next, &map(), t_end).is_ok());
    // The same recording a minute later: outside the window.
    for f in &recorded {
        let e = ctl
            .verify_message(f, &map(), NOW_NS + 60_000_000_000)
            .unwrap_err();
        assert!(matches!(e, AuthError::Stale { .. }), "{e}");
    }
    // ... and from the future.
    let ahead = plant
        .sign_sensor(&sample(6, 2), &map(), NOW_NS + 90_000_000_000)
        .unwrap();
    let e = ctl.verify_message(&ahead, &map(), t_end).unwrap_err();
    assert!(
        matches!(e, AuthError::Stale { offset_us, .. } if offset_us > 0),
        "{e}"
    );
    let n = ctl.counts();
    assert_eq!((n.accepted, n.replay, n.stale), (5 + 1 + 1, 5, 5 + 1));
}

fn auth_key() -> Key {
    Key::from_hex(KEY_HEX).unwrap()
}

/// Truncated (every shorter length), padded, classic and unsigned frames on
/// the SENSOR_FD ID, and classic SENSOR_i: format errors, never decoded.
#[test]
fn auth_sensor_truncated_and_unsigned_frames_rejected() {
    let f = auth().sign_sensor(&sample(3, 4), &map(), NOW_NS).unwrap();
    assert_eq!(f.data().len(), 32);
    let mut rx = auth();
    for len in 0..f.data().len() {
        let g = WireFrame::new(f.id, true, &f.data()[..len]);
        let e = rx.verify_message(&g, &map(), NOW_NS).unwrap_err();
        assert!(
            matches!(e, AuthError::Length { got, .. } if got == len),
            "{len}: {e}"
        );
    }
    let mut long = [0u8; 48];
    long[..32].copy_from_slice(f.data());
    let e = rx
        .verify_message(&WireFrame::new(f.id, true, &long), &map(), NOW_NS)
        .unwrap_err();
    assert!(
        matches!(
            e,
            AuthError::Length {
                got: 48,
                expected: 32,
                ..
            }
        ),
        "{e}"
    );
    let mut classic = f;
    classic.fd = false;
    let e = rx.verify_message(&classic, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::NotFd { id: 0x110, .. }), "{e}");
    // The plain (unsigned) SENSOR_FD of the non-authenticated mode.
    let plain = sample(3, 4).encode(&map()).unwrap();
    let e = rx.verify_message(&plain, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::Length { .. }), "{e}");
    let c = SensorFrame {
        seq: 3,
        index: 0,
        count: 2,
        kind: SampleKind::State,
        t_us: 5,
        value: 1.0,
    }
    .encode(&map())
    .unwrap();
    let e = rx.verify_message(&c, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::NotSigned { id: 0x108, .. }), "{e}");
    assert_eq!(e.kind(), "format");
    assert_eq!(rx.counts().format, 32 + 1 + 1 + 1 + 1);
    assert_eq!(rx.counts().accepted, 0);
    // Signing refuses what the codec refuses.
    let mut bad = sample(1, 2);
    bad.values[1] = f32::NAN;
    assert!(matches!(
        auth().sign_sensor(&bad, &map(), NOW_NS),
        Err(AuthError::Wire(WireError::NotFinite { .. }))
    ));
}

/// What the controller does with a received frame (`decode_received`, sensor
/// kinds signed): genuine → the sample; its replay, another key, unsigned
/// SENSOR_FD and classic SENSOR_i → counted in `RejectCounts` by kind; other
/// kinds decode as before; without a key nothing is verified.
#[test]
fn auth_sensor_rejections_counted_by_kind_at_the_controller() {
    let sensor = |k| matches!(k, FrameKind::Sensor(_) | FrameKind::SensorFd);
    let mut plant = auth();
    let mut ctl = auth();
    let mut counts = RejectCounts::default();
    let genuine = received(
        plant.sign_sensor(&sample(9, 2), &map(), NOW_NS).unwrap(),
        NOW_NS,
    );
    let m = decode_received(Some(&mut ctl), sensor, &genuine, &map()).unwrap();
    assert!(matches!(m, Message::SensorFd(s) if s.seq == 9));
    let mut other = Authenticator::new(&Key::from_hex(OTHER_HEX).unwrap());
    let forged = received(
        other.sign_sensor(&sample(10, 2), &map(), NOW_NS).unwrap(),
        NOW_NS,
    );
    let unsigned = received(sample(11, 2).encode(&map()).unwrap(), NOW_NS);
    let status = Status {
        node: NodeKind::Plant,
        seq: 1,
        state: NodeState::Running,
        faults: 0,
        rejected: 0,
        lost: 0,
    };
    let st = received(status.encode(&map()).unwrap(), NOW_NS);
    for rx in [&genuine, &forged, &unsigned] {
        let e = decode_received(Some(&mut ctl), sensor, rx, &map()).unwrap_err();
        assert!(matches!(e, FrameRejection::Auth(_)), "{e}");
        counts.record_frame(&e);
    }
    assert_eq!(
        (counts.auth_replay, counts.auth_bad_mac, counts.auth_format),
        (1, 1, 1)
    );
    assert_eq!(counts.total(), 3);
    assert!(counts.summary().contains("auth_replay=1"));
    assert!(matches!(
        decode_received(Some(&mut ctl), sensor, &st, &map()),
        Ok(Message::Status(_))
    ));
    // Without the mode: the unsigned frame is the normal one, a signed one is
    // a wrong length for the plain layout.
    assert!(decode_received(None, sensor, &unsigned, &map()).is_ok());
    let e = decode_received(None, sensor, &forged, &map()).unwrap_err();
    counts.record_frame(&e);
    assert_eq!(counts.dlc, 1, "{e}");
}

/// Rust-signed frames carry Python's `hmac.new(key, msg, sha256).digest()[:8]`
/// over the documented message (domain "dsmc-can sfd v1\0" ‖ ID word ‖ bytes
/// before the trailer ‖ 64-bit freshness) at the documented place and length;
/// frames Python builds from the documentation verify in Rust, and one with a
/// nonzero padding byte (validly signed) is rejected as malformed.
#[test]
fn auth_sensor_mac_and_layout_match_python_hmac() {
    let tx = auth();
    let mut lines = Vec::new();
    for count in 1..=8u8 {
        let fv = 0x1234_5678_9A00 + u64::from(count);
        let f = tx
            .sign_message_with(&Message::SensorFd(sample(count, count)), &map(), fv)
            .unwrap();
        let hex: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
        lines.push(format!("{count} {} {fv} {hex}", f.raw_id()));
    }
    let script = r#"
import hmac, hashlib, struct, sys
key = bytes.fromhex(sys.argv[1])
FD = [8, 12, 16, 20, 24, 32, 48, 64]
def flen(n): return next(l for l in FD if l >= n)
def sign(cid, content, fv, pad=0):
    L = flen(len(content) + 12)
    body = content + bytes([pad]) * (L - 12 - len(content))
    tag = hmac.new(key, b"dsmc-can sfd v1\0" + struct.pack("<I", cid) + body + struct.pack("<Q", fv), hashlib.sha256).digest()[:8]
    return body + struct.pack("<I", fv & 0xFFFFFFFF) + tag
for line in sys.stdin:
    count, cid, fv, data = line.split()
    count, cid, fv, data = int(count), int(cid), int(fv), bytes.fromhex(data)
    content = data[:4 + 4 * count]
    ok = sign(cid, content, fv) == data
    print("check", count, "ok" if ok else "MISMATCH")
    # a frame of Python's own: same content, another freshness; and one with padding 0x01
    print("frame", count, fv + 7, sign(cid, content, fv + 7).hex())
    if flen(len(content) + 12) - 12 > len(content):
        print("padded", count, fv + 9, sign(cid, content, fv + 9, pad=1).hex())
"#;
    let mut child = python::python()
        .args(["-c", script, KEY_HEX])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(lines.join("\n").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let (mut checks, mut frames, mut padded) = (0, 0, 0);
    for l in text.lines() {
        let w: Vec<&str> = l.split_whitespace().collect();
        let count: u8 = w[1].parse().unwrap();
        match w[0] {
            "check" => {
                assert_eq!(w[2], "ok", "python disagrees: {l}");
                checks += 1;
            }
            kind => {
                let fv: u64 = w[2].parse().unwrap();
                let data: Vec<u8> = (0..w[3].len() / 2)
                    .map(|i| u8::from_str_radix(&w[3][2 * i..2 * i + 2], 16).unwrap())
                    .collect();
                let f = WireFrame::new(map().id(FrameKind::SensorFd), true, &data);
                let now = (fv * 1000) as i64;
                let r = auth().verify_message(&f, &map(), now);
                if kind == "frame" {
                    let s = sensor_of(&r.unwrap_or_else(|e| panic!("{l}: {e}")));
                    assert_eq!(s, sample(count, count));
                    frames += 1;
                } else {
                    let e = r.unwrap_err();
                    assert!(
                        matches!(e, AuthError::Wire(WireError::Reserved { .. })),
                        "{l}: {e}"
                    );
                    assert_eq!(e.kind(), "malformed");
                    padded += 1;
                }
            }
        }
    }
    // counts 3, 5, 6, 7 have padding before the trailer
    assert_eq!((checks, frames, padded), (8, 8, 4), "{text}");
}

/// cantools with dbc/dsmc.dbc reads a signed SENSOR_FD as SENSOR_FD: the
/// header and x0 … x(count−1) as signed (the trailer lies beyond them).
#[test]
fn auth_sensor_signed_frames_decode_with_cantools_and_the_dbc() {
    const SCRIPT: &str = r#"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for line in sys.stdin:
    fid, data = line.split()
    m = db.get_message_by_frame_id(int(fid, 16))
    data = bytes.fromhex(data)
    sig = m.decode(data, decode_choices=False, allow_truncated=True)
    out.append({"name": m.name, **{k: v for k, v in sig.items()}})
json.dump(out, sys.stdout)
"#;
    let mut tx = auth();
    let samples: Vec<SensorFdFrame> = (1..=8u8).map(|c| sample(100 + c, c)).collect();
    let mut input = String::new();
    for (i, s) in samples.iter().enumerate() {
        let f = tx.sign_sensor(s, &map(), NOW_NS + i as i64 * 1000).unwrap();
        let hex: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
        input.push_str(&format!("{:X} {hex}\n", f.raw_id()));
    }
    let mut child = python::python()
        .args([
            "-c",
            SCRIPT,
            concat!(env!("CARGO_MANIFEST_DIR"), "/dbc/dsmc.dbc"),
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3 with cantools");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cantools: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let got = v.as_array().unwrap();
    assert_eq!(got.len(), samples.len());
    for (s, g) in samples.iter().zip(got) {
        assert_eq!(g["name"], "SENSOR_FD", "{g}");
        assert_eq!(g["seq"].as_u64(), Some(u64::from(s.seq)), "{g}");
        assert_eq!(g["t_us"].as_u64(), Some(u64::from(s.t_us)), "{g}");
        assert_eq!(g["count"].as_u64(), Some(u64::from(s.count)), "{g}");
        for i in 0..usize::from(s.count) {
            // as f32 bit patterns (the JSON text of the double may round in its last digit)
            assert_eq!(
                g[format!("x{i}")].as_f64().map(|x| (x as f32).to_bits()),
                Some(s.values[i].to_bits()),
                "x{i}: {g}"
            );
        }
    }
}
