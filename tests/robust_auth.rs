//! Authenticated command mode (src/can/auth.rs): round trip, every tampered
//! bit, wrong key/ID, replay, stale and future freshness, wrap of the 32 wire
//! bits, key-file permission/ownership/length checks, and the MAC layout
//! checked against Python's `hmac` module (an independent implementation).

#[path = "support/python.rs"]
mod python;

use dsmc_can::can::auth::*;
use dsmc_can::can::*;
use proptest::prelude::*;
use socketcan::{ExtendedId, Id, StandardId};
use std::io::Write;
use std::os::unix::fs::PermissionsExt;
use std::process::Stdio;

const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
/// A fixed "now": 2026-12-15 in ns, CLOCK_REALTIME.
const NOW_NS: i64 = 1_797_292_800_000_000_000;

fn key() -> Key {
    Key::from_hex(KEY_HEX).unwrap()
}

fn map() -> IdMap {
    IdMap::default()
}

fn cmd(seq: u8, index: u8, u: f32) -> CommandFrame {
    CommandFrame {
        seq,
        index,
        sample_ref: seq & 0x0F,
        t_us: 4242,
        u,
    }
}

fn auth() -> Authenticator {
    Authenticator::new(&key())
}

#[test]
fn auth_round_trip_is_fd_20_bytes_on_the_command_id() {
    let mut tx = auth();
    let mut rx = auth();
    let c = cmd(9, 1, -3.25);
    let f = tx.sign(&c, &map(), NOW_NS).unwrap();
    assert!(f.fd);
    assert_eq!(f.data().len(), AUTH_LEN);
    assert_eq!(AUTH_LEN, 20);
    assert_eq!(f.raw_id(), 0x105);
    // The first 8 bytes are the classic COMMAND payload, unchanged.
    assert_eq!(&f.data()[..8], c.encode(&map()).unwrap().data());
    let v = rx.verify(&f, &map(), NOW_NS + 2_000_000).unwrap();
    assert_eq!(v.command, c);
    assert_eq!(v.freshness, (NOW_NS / 1000) as u64);
    assert_eq!(rx.counts().accepted, 1);
}

#[test]
fn auth_every_flipped_bit_is_rejected() {
    let tx = auth();
    let f = tx
        .sign_with(&cmd(1, 0, 1.0), &map(), (NOW_NS / 1000) as u64)
        .unwrap();
    for bit in 0..AUTH_LEN * 8 {
        let mut g = f;
        g.data[bit / 8] ^= 1 << (bit % 8);
        let mut rx = auth();
        let e = rx.verify(&g, &map(), NOW_NS).unwrap_err();
        assert!(
            matches!(e, AuthError::BadMac { id: 0x104, .. }),
            "bit {bit}: {e}"
        );
        assert_eq!(rx.counts().bad_mac, 1);
    }
}

#[test]
fn auth_wrong_key_and_moved_id_fail_the_mac() {
    let f = auth()
        .sign_with(&cmd(1, 0, 1.0), &map(), (NOW_NS / 1000) as u64)
        .unwrap();
    let other = Key::from_hex(&KEY_HEX.replace("1f", "20")).unwrap();
    let e = Authenticator::new(&other)
        .verify(&f, &map(), NOW_NS)
        .unwrap_err();
    assert!(matches!(e, AuthError::BadMac { .. }), "{e}");
    // Same bytes on COMMAND_1: the ID is under the MAC.
    let mut g = f;
    g.id = Id::Standard(StandardId::new(0x105).unwrap());
    let e = auth().verify(&g, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::BadMac { id: 0x105, .. }), "{e}");
    // Same raw ID as a 29-bit frame on a 29-bit loop: the EFF flag is under the MAC too.
    let emap = IdMap::new_extended(0x100).unwrap();
    let mut g = f;
    g.id = Id::Extended(ExtendedId::new(0x104).unwrap());
    let e = auth().verify(&g, &emap, NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::BadMac { .. }), "{e}");
}

#[test]
fn auth_replay_and_reordering_rejected_per_id() {
    let mut tx = auth();
    let mut rx = auth();
    let a = tx.sign(&cmd(1, 0, 1.0), &map(), NOW_NS).unwrap();
    // Same clock reading: freshness still strictly increases.
    let b = tx.sign(&cmd(2, 0, 2.0), &map(), NOW_NS).unwrap();
    let c1 = tx.sign(&cmd(2, 1, 5.0), &map(), NOW_NS).unwrap();
    assert!(rx.verify(&b, &map(), NOW_NS).is_ok());
    let e = rx.verify(&b, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::Replay { .. }), "duplicate: {e}");
    let e = rx.verify(&a, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::Replay { .. }), "older: {e}");
    assert!(e.to_string().contains("not newer"), "{e}");
    // Another command index has its own history.
    assert!(rx.verify(&c1, &map(), NOW_NS).is_ok());
    assert_eq!(rx.counts().replay, 2);
    assert_eq!(rx.counts().accepted, 2);
    // A rejected frame did not move the history: the next genuine one passes.
    let d = tx
        .sign(&cmd(3, 0, 3.0), &map(), NOW_NS + 30_000_000)
        .unwrap();
    assert!(rx.verify(&d, &map(), NOW_NS + 30_000_000).is_ok());
    // After reset (receiver restart) an old frame inside the window is accepted
    // once: the documented limit of time-based freshness.
    rx.reset_rx();
    assert!(rx.verify(&b, &map(), NOW_NS).is_ok());
}

#[test]
fn auth_stale_and_future_freshness_rejected() {
    let mut rx = Authenticator::with_window(&key(), 500_000).unwrap();
    let f = auth()
        .sign_with(&cmd(1, 0, 1.0), &map(), (NOW_NS / 1000) as u64)
        .unwrap();
    let e = rx.verify(&f, &map(), NOW_NS + 600_000_000).unwrap_err();
    assert!(
        matches!(
            e,
            AuthError::Stale {
                offset_us: -600_000,
                window_us: 500_000,
                ..
            }
        ),
        "{e}"
    );
    let e = rx.verify(&f, &map(), NOW_NS - 600_000_000).unwrap_err();
    assert!(
        matches!(
            e,
            AuthError::Stale {
                offset_us: 600_000,
                ..
            }
        ),
        "{e}"
    );
    assert!(rx.verify(&f, &map(), NOW_NS + 499_000_000).is_ok());
    assert_eq!(rx.counts().stale, 2);
    // An hour later the 32 low bits alias to another value: the MAC then fails.
    let e = auth()
        .verify(&f, &map(), NOW_NS + 3_600_000_000_000 * 2)
        .unwrap_err();
    assert!(
        matches!(e, AuthError::BadMac { .. } | AuthError::Stale { .. }),
        "{e}"
    );
}

#[test]
fn auth_freshness_survives_the_32_bit_wrap() {
    let wrap = 1i64 << 32;
    let t_us = (NOW_NS / 1000 / wrap + 1) * wrap - 5; // 5 µs before a wrap of the low bits
    let mut tx = auth();
    let mut rx = auth();
    for k in 0..10i64 {
        let now = (t_us + k) * 1000;
        let f = tx.sign(&cmd(k as u8, 0, k as f32), &map(), now).unwrap();
        let v = rx.verify(&f, &map(), now + 100_000).unwrap();
        assert_eq!(v.freshness as i64, t_us + k);
    }
    assert_eq!(unwrap_freshness(3, wrap * 7 - 2), wrap * 7 + 3);
    assert_eq!(unwrap_freshness(u32::MAX, wrap * 7 + 2), wrap * 7 - 1);
}

#[test]
fn auth_format_errors() {
    let tx = auth();
    let good = tx
        .sign_with(&cmd(1, 0, 1.0), &map(), (NOW_NS / 1000) as u64)
        .unwrap();
    // Classic (unauthenticated) command: refused in authenticated mode.
    let classic = cmd(1, 0, 1.0).encode(&map()).unwrap();
    let mut rx = auth();
    let e = rx.verify(&classic, &map(), NOW_NS).unwrap_err();
    assert!(matches!(e, AuthError::NotFd { id: 0x104, .. }), "{e}");
    // Wrong FD lengths.
    for len in [8usize, 12, 16, 24, 64] {
        let g = WireFrame::new(good.id, true, &[0u8; 64][..len]);
        let e = rx.verify(&g, &map(), NOW_NS).unwrap_err();
        assert!(
            matches!(e, AuthError::Length { got, .. } if got == len),
            "{len}: {e}"
        );
    }
    // Not a command / not our block / remote frame.
    let mut s = good;
    s.id = Id::Standard(StandardId::new(0x108).unwrap());
    assert!(matches!(
        rx.verify(&s, &map(), NOW_NS),
        Err(AuthError::NotCommand { id: 0x108 })
    ));
    s.id = Id::Standard(StandardId::new(0x001).unwrap());
    assert!(matches!(
        rx.verify(&s, &map(), NOW_NS),
        Err(AuthError::Wire(WireError::UnknownId { id: 1, .. }))
    ));
    let mut r = good;
    r.rtr = true;
    assert!(matches!(
        rx.verify(&r, &map(), NOW_NS),
        Err(AuthError::Wire(WireError::Remote { .. }))
    ));
    assert_eq!(rx.counts().format, 1 + 5 + 1);
    assert_eq!(rx.counts().malformed, 2);
    // Signing refuses what the codec refuses (NaN u, index out of range).
    assert!(matches!(
        tx.sign_with(&cmd(1, 0, f32::NAN), &map(), 1),
        Err(AuthError::Wire(WireError::NotFinite { .. }))
    ));
    assert!(matches!(
        tx.sign_with(&cmd(1, 4, 1.0), &map(), 1),
        Err(AuthError::Wire(WireError::OutOfRange { .. }))
    ));
}

/// The MAC of a frame equals Python's `hmac.new(key, msg, sha256).digest()[:8]`
/// over the documented message, and Python-built tags verify in Rust.
#[test]
fn auth_mac_matches_python_hmac() {
    let tx = auth();
    let mut frames = Vec::new();
    for (i, (seq, index, u, fv)) in [
        (1u8, 0u8, 1.5f32, 1u64),
        (200, 3, -7.0, 0x1234_5678_9ABC),
        (255, 1, 0.0, u64::MAX >> 2),
    ]
    .into_iter()
    .enumerate()
    {
        let f = tx.sign_with(&cmd(seq, index, u), &map(), fv).unwrap();
        frames.push(format!("{} {} {} {}", i, f.raw_id(), fv, hex(f.data())));
    }
    let script = r#"
import hmac, hashlib, struct, sys
key = bytes.fromhex(sys.argv[1])
for line in sys.stdin:
    i, cid, fv, data = line.split()
    data = bytes.fromhex(data)
    msg = b"dsmc-can cmd v1\0" + struct.pack("<I", int(cid)) + data[:8] + struct.pack("<Q", int(fv))
    tag = hmac.new(key, msg, hashlib.sha256).digest()[:8]
    assert data[8:12] == struct.pack("<I", int(fv) & 0xFFFFFFFF), ("freshness", i)
    print(i, "ok" if tag == data[12:20] else "MISMATCH", tag.hex())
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
        .write_all(frames.join("\n").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.lines().count(), 3, "{text}");
    for l in text.lines() {
        assert!(l.contains(" ok "), "python disagrees: {l}");
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn write_key(dir: &tempfile::TempDir, name: &str, content: &[u8], mode: u32) -> std::path::PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, content).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    p
}

#[test]
fn auth_key_file_permissions_checked() {
    let dir = tempfile::tempdir().unwrap();
    for mode in [0o644, 0o640, 0o604, 0o660, 0o606, 0o610] {
        let p = write_key(&dir, &format!("k{mode:o}"), KEY_HEX.as_bytes(), mode);
        let e = Key::load(&p).unwrap_err();
        assert!(
            matches!(e, AuthError::KeyPermissions { mode: m, .. } if m == mode),
            "{mode:o}: {e}"
        );
        let m = e.to_string();
        assert!(
            m.contains(&format!("{mode:03o}")) && m.contains("chmod 600"),
            "{m}"
        );
    }
    for mode in [0o600, 0o400] {
        let p = write_key(
            &dir,
            &format!("ok{mode:o}"),
            format!("{KEY_HEX}\n").as_bytes(),
            mode,
        );
        Key::load(&p).unwrap_or_else(|e| panic!("{mode:o}: {e}"));
    }
}

#[test]
fn auth_key_file_content_checked() {
    let dir = tempfile::tempdir().unwrap();
    // 32 raw bytes are a key too, and sign/verify like the hex form.
    let raw: Vec<u8> = (0u8..32).collect();
    let p = write_key(&dir, "raw", &raw, 0o600);
    let k = Key::load(&p).unwrap();
    let f = Authenticator::new(&k)
        .sign_with(&cmd(1, 0, 1.0), &map(), (NOW_NS / 1000) as u64)
        .unwrap();
    assert!(auth().verify(&f, &map(), NOW_NS).is_ok());
    // Too short (128-bit key in hex), too long, not hex, all zero, empty.
    let cases: [(&str, Vec<u8>); 5] = [
        ("short", KEY_HEX.as_bytes()[..32].to_vec()),
        ("long", format!("{KEY_HEX}00").into_bytes()),
        ("nothex", "zz".repeat(32).into_bytes()),
        ("zero", "00".repeat(32).into_bytes()),
        ("empty", Vec::new()),
    ];
    for (name, content) in cases {
        let p = write_key(&dir, name, &content, 0o600);
        let e = Key::load(&p).unwrap_err();
        let ok = match name {
            "short" => matches!(
                e,
                AuthError::KeyLength {
                    expected: 32,
                    got: 16
                }
            ),
            "long" => matches!(
                e,
                AuthError::KeyLength {
                    expected: 32,
                    got: 33
                }
            ),
            "nothex" => matches!(e, AuthError::KeyFormat { .. }),
            "zero" => matches!(e, AuthError::WeakKey),
            _ => matches!(e, AuthError::KeyLength { got: 0, .. }),
        };
        assert!(ok, "{name}: {e}");
    }
    assert!(
        Key::load(dir.path())
            .unwrap_err()
            .to_string()
            .contains("not a regular file")
    );
    let e = Key::load(dir.path().join("missing")).unwrap_err();
    assert!(
        matches!(e, AuthError::KeyIo { .. }) && e.to_string().contains("missing"),
        "{e}"
    );
    assert!(matches!(
        Key::from_bytes(&[1u8; 16]),
        Err(AuthError::KeyLength { got: 16, .. })
    ));
    assert_eq!(format!("{:?}", key()), "Key(<redacted>)");
    assert!(!format!("{:?}", auth()).contains("0102"));
}

#[test]
fn auth_key_file_owner_checked() {
    // Running as root (the VM and this host): a key owned by another uid is refused.
    if !nix::unistd::geteuid().is_root() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = write_key(&dir, "theirs", KEY_HEX.as_bytes(), 0o600);
    std::os::unix::fs::chown(&p, Some(12345), None).unwrap();
    let e = Key::load(&p).unwrap_err();
    assert!(
        matches!(
            e,
            AuthError::KeyOwner {
                owner: 12345,
                euid: 0,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn auth_generate_writes_0600_and_refuses_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("new.key");
    let k = Key::generate(&p).unwrap();
    let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600);
    let k2 = Key::load(&p).unwrap();
    let f = Authenticator::new(&k)
        .sign_with(&cmd(1, 0, 1.0), &map(), 5)
        .unwrap();
    assert!(Authenticator::new(&k2).verify(&f, &map(), 0).is_ok());
    assert!(Authenticator::new(&key()).verify(&f, &map(), 0).is_err());
    assert!(matches!(Key::generate(&p), Err(AuthError::KeyIo { .. })));
}

#[test]
fn auth_window_validated() {
    assert!(matches!(
        Authenticator::with_window(&key(), 0),
        Err(AuthError::BadWindow { .. })
    ));
    assert!(matches!(
        Authenticator::with_window(&key(), MAX_WINDOW_US + 1),
        Err(AuthError::BadWindow { .. })
    ));
    assert_eq!(
        Authenticator::with_window(&key(), MAX_WINDOW_US)
            .unwrap()
            .window_us(),
        MAX_WINDOW_US
    );
}

proptest! {
    /// Arbitrary frames never panic and never verify (a forged 64-bit MAC
    /// passes with probability 2^-64); nothing but acceptance moves the state.
    #[test]
    fn auth_fuzz_verify_never_accepts_garbage(
        raw in 0u32..0x800, fd: bool, rtr: bool, data in proptest::collection::vec(any::<u8>(), 0..=64),
        now in any::<i64>(),
    ) {
        let mut f = WireFrame::new(Id::Standard(StandardId::new(raw as u16).unwrap()), fd, &data);
        f.rtr = rtr;
        let mut rx = auth();
        prop_assert!(rx.verify(&f, &map(), now).is_err());
        prop_assert_eq!(rx.counts().accepted, 0);
    }

    /// Any valid command signs and verifies back to itself.
    #[test]
    fn auth_fuzz_round_trip(seq: u8, index in 0u8..4, sref in 0u8..16, t_us in 0u32..(1 << 20),
                            u in any::<u32>().prop_map(f32::from_bits).prop_filter("finit\
                                e", |v| v.is_finite()),
                            now_us in 0i64..(1 << 53)) {
        let c = CommandFrame { seq, index, sample_ref: sref, t_us, u };
        let f = auth().sign(&c, &map(), now_us * 1000).unwrap();
        let v = auth().verify(&f, &map(), now_us * 1000).unwrap();
        prop_assert_eq!(v.command.u.to_bits(), u.to_bits());
        prop_assert_eq!(v.command, c);
    }
}
