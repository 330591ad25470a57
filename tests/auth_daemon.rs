//! Host tests of the authenticated command mode as the daemons use it, no
//! sockets: the key made with the command docs/config.md shows, two daemon
//! configs in different directories naming one key file, the controller's
//! authenticator signing and the plant's verifying (`Can::authenticator`),
//! `auth_window` in seconds reaching the verifier in µs, rejections counted
//! in `RejectCounts` by `AuthError::kind`, and the plant's hold → safe
//! fail-safe when only rejected commands arrive. The real daemons on vcan:
//! tests/bus/auth.rs.

#[path = "support/python.rs"]
mod python;

use std::path::Path;

use dsmc_can::can::auth::{AuthError, Authenticator, Key};
use dsmc_can::can::{CommandFrame, IdMap, WireFrame};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::plant::{ActuatorMode, PlantCore};
use dsmc_can::daemon::reject::RejectCounts;

#[path = "support/loop_toml.rs"]
mod loop_toml;

const H: f64 = 0.03;
/// A fixed CLOCK_REALTIME instant (ns).
const NOW_NS: i64 = 1_797_292_800_000_000_000;

/// The DC motor loop on CAN FD; `can` adds keys to `[can]`.
fn auth_loop(can: &str) -> String {
    loop_toml::dc_motor_loop(&format!(
        "[plant]\nx0 = [0.3, -0.2]\n[can]\nfd = true\n{can}\n[plant_daemon]\nhold_timeout_periods = 5\n\
            safe_input = 0.25\n"
    ))
}

/// Run the key-making command of docs/config.md (the ```sh block after
/// "A new key:") in `dir`; returns the file it wrote.
fn make_key_as_documented(dir: &Path) -> std::path::PathBuf {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/config.md"))
        .expect("docs/config.md");
    let after = doc
        .split_once("A new key:")
        .expect("docs/config.md shows how to make a key")
        .1;
    let block = after
        .split_once("```sh\n")
        .expect("sh block")
        .1
        .split_once("```")
        .expect("block end")
        .0;
    let out = std::process::Command::new("sh")
        .arg("-c")
        .arg(block)
        .current_dir(dir)
        .output()
        .expect("sh");
    assert!(
        out.status.success(),
        "{block}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let p = dir.join("cmd.key");
    assert!(
        p.exists(),
        "the documented command did not write cmd.key: {block}"
    );
    p
}

fn cmd(seq: u8, u: f32) -> CommandFrame {
    CommandFrame {
        seq,
        index: 0,
        sample_ref: seq & 0x0F,
        t_us: 1234,
        u,
    }
}

/// Controller and plant configs in two directories name one key file
/// (`../keys/cmd.key`, resolved against each config's own directory): what
/// one signs the other verifies; the key made as docs/config.md shows loads;
/// `auth_window = 0.25` s is 250 000 µs at the verifier.
#[test]
fn auth_daemon_controller_signs_plant_verifies_with_one_key_file() {
    let root = tempfile::tempdir().expect("tempdir");
    for d in ["keys", "ctl", "plant"] {
        std::fs::create_dir(root.path().join(d)).expect("mkdir");
    }
    let key_path = make_key_as_documented(&root.path().join("keys"));
    use std::os::unix::fs::MetadataExt;
    assert_eq!(
        std::fs::metadata(&key_path).expect("key").mode() & 0o077,
        0,
        "the documented command makes a group/world-readable key"
    );
    let write = |d: &str| {
        let p = root.path().join(d).join("loop.toml");
        std::fs::write(
            &p,
            auth_loop("auth_key = \"../keys/cmd.key\"\nauth_window = 0.25"),
        )
        .expect("config");
        p
    };
    let (cp, pp) = (write("ctl"), write("plant"));
    let ccfg = LoopConfig::from_file(&cp).unwrap_or_else(|e| panic!("{e}"));
    let pcfg = LoopConfig::from_file(&pp).unwrap_or_else(|e| panic!("{e}"));
    let mut tx = ccfg
        .can
        .authenticator(cp.parent())
        .expect("controller key")
        .expect("auth on");
    let mut rx = pcfg
        .can
        .authenticator(pp.parent())
        .expect("plant key")
        .expect("auth on");
    assert_eq!(rx.window_us(), 250_000);
    let map = IdMap::default();
    let f = tx.sign(&cmd(3, -1.5), &map, NOW_NS).expect("sign");
    assert!(f.fd && f.data().len() == 20);
    let v = rx
        .verify(&f, &map, NOW_NS + 3_000_000)
        .expect("verifies at the plant");
    assert_eq!(v.command, cmd(3, -1.5));
    // 0.25 s window: 0.3 s later is stale (the window is seconds in the config, µs here).
    let g = tx
        .sign(&cmd(4, -1.0), &map, NOW_NS + 10_000_000)
        .expect("sign");
    assert!(matches!(
        rx.verify(&g, &map, NOW_NS + 310_000_000),
        Err(AuthError::Stale { .. })
    ));
    // Another key in a third config: its commands fail the MAC at the plant.
    std::fs::write(
        root.path().join("keys/other.key"),
        format!("{}\n", "5a".repeat(32)),
    )
    .expect("key");
    std::fs::set_permissions(
        root.path().join("keys/other.key"),
        std::os::unix::fs::PermissionsExt::from_mode(0o600),
    )
    .expect("chmod");
    let op = root.path().join("ctl/other.toml");
    std::fs::write(&op, auth_loop("auth_key = \"../keys/other.key\"")).expect("config");
    let ocfg = LoopConfig::from_file(&op).unwrap_or_else(|e| panic!("{e}"));
    let mut rogue = ocfg
        .can
        .authenticator(op.parent())
        .expect("key")
        .expect("auth on");
    let f = rogue
        .sign(&cmd(5, 9.0), &map, NOW_NS + 20_000_000)
        .expect("sign");
    assert!(matches!(
        rx.verify(&f, &map, NOW_NS + 21_000_000),
        Err(AuthError::BadMac { .. })
    ));
    // No auth_key: no authenticator.
    let plain = LoopConfig::from_toml_str(&auth_loop("")).expect("config");
    assert!(plain.can.authenticator(None).expect("no key").is_none());
}

/// Each rejection kind lands in its own `RejectCounts` field, named in the
/// summary the daemons print (`auth_bad_mac=…`), and in the total.
#[test]
fn auth_daemon_rejections_counted_by_kind() {
    let key = Key::from_hex(&"c3".repeat(32)).expect("key");
    let other = Key::from_hex(&"3c".repeat(32)).expect("key");
    let map = IdMap::default();
    let mut tx = Authenticator::new(&key);
    let mut rx = Authenticator::new(&key);
    let mut rogue = Authenticator::new(&other);
    let mut rej = RejectCounts::default();
    let mut feed = |rx: &mut Authenticator, f: &WireFrame, now: i64| {
        if let Err(e) = rx.verify(f, &map, now) {
            rej.record_auth(&e);
        }
    };
    let good = tx.sign(&cmd(1, 0.5), &map, NOW_NS).expect("sign");
    feed(&mut rx, &good, NOW_NS); // accepted
    feed(&mut rx, &good, NOW_NS); // replay
    feed(
        &mut rx,
        &rogue.sign(&cmd(2, 0.5), &map, NOW_NS).expect("sign"),
        NOW_NS,
    ); // bad MAC
    feed(
        &mut rx,
        &tx.sign_with(&cmd(3, 0.5), &map, (NOW_NS / 1000) as u64 - 5_000_000)
            .expect("sign"),
        NOW_NS,
    ); // stale
    feed(&mut rx, &cmd(4, 0.5).encode(&map).expect("classic"), NOW_NS); // classic = format
    let mut short = good;
    short.len = 16;
    feed(&mut rx, &short, NOW_NS); // FD, wrong length = format
    assert_eq!(
        (
            rej.auth_bad_mac,
            rej.auth_replay,
            rej.auth_stale,
            rej.auth_format,
            rej.auth_malformed
        ),
        (1, 1, 1, 2, 0),
        "{rej:?}"
    );
    assert_eq!(rej.total(), 5);
    assert_eq!(
        rej.summary(),
        "auth_bad_mac=1 auth_replay=1 auth_stale=1 auth_format=2"
    );
    assert_eq!(rx.counts().accepted, 1);
}

/// The plant's logic when, after genuine commands, only commands that fail
/// verification arrive (as `dsmc plant` does: a rejected frame never reaches
/// `PlantCore::on_command`): hold after 1.5 periods, the safe input after
/// `hold_timeout_periods`, and a genuine command recovers.
#[test]
fn auth_daemon_plant_fails_safe_when_only_forged_commands_arrive() {
    let dir = tempfile::tempdir().expect("tempdir");
    let key_path = make_key_as_documented(dir.path());
    let cfg_path = dir.path().join("loop.toml");
    std::fs::write(&cfg_path, auth_loop("auth_key = \"cmd.key\"")).expect("config");
    let cfg = LoopConfig::from_file(&cfg_path).unwrap_or_else(|e| panic!("{e}"));
    let mut verifier = cfg
        .can
        .authenticator(cfg_path.parent())
        .expect("key")
        .expect("auth on");
    let mut ctl = Authenticator::new(&Key::load(&key_path).expect("key"));
    let mut forger = Authenticator::new(&Key::from_hex(&"77".repeat(32)).expect("key"));
    let mut core = PlantCore::new(&cfg, None).expect("plant");
    let map = IdMap::default();
    let mut rej = RejectCounts::default();
    let mut modes = Vec::new();
    for k in 0..20u64 {
        let t = k as f64 * H;
        core.sample(k, t).expect("sample");
        let now = NOW_NS + (t * 1e9) as i64 + 5_000_000;
        // Genuine commands for 5 periods, forged ones after.
        let signer = if k < 5 { &mut ctl } else { &mut forger };
        let f = signer.sign(&cmd(k as u8, 2.0), &map, now).expect("sign");
        match verifier.verify(&f, &map, now) {
            Ok(v) => {
                core.on_command(&v.command, t + 0.005, 0.005)
                    .expect("apply");
            }
            Err(e) => rej.record_auth(&e),
        }
        if let Some(m) = core.check_timeout(t + H).expect("timeout") {
            modes.push((k, m));
        }
    }
    assert_eq!(rej.auth_bad_mac, 15, "{rej:?}");
    assert_eq!(core.mode(), ActuatorMode::Safe, "{modes:?}");
    assert_eq!(core.applied_input(), 0.25);
    assert!(
        modes.iter().any(|(_, m)| *m == ActuatorMode::Hold),
        "{modes:?}"
    );
    // Genuine commands again: the first is held, the second in order resumes.
    for k in 20..22u64 {
        let t = k as f64 * H;
        core.sample(k, t).expect("sample");
        let now = NOW_NS + (t * 1e9) as i64;
        let f = ctl.sign(&cmd(k as u8, 1.0), &map, now).expect("sign");
        let v = verifier.verify(&f, &map, now).expect("genuine");
        core.on_command(&v.command, t + 0.001, 0.001)
            .expect("apply");
        let want = if k == 20 {
            ActuatorMode::Safe
        } else {
            ActuatorMode::Running
        };
        assert_eq!(core.mode(), want, "after genuine command {k}");
    }
}

/// Python `cantools` with dbc/dsmc.dbc (an independent decoder) reads an
/// authenticated 20-byte COMMAND frame as COMMAND_j from its first 8 bytes
/// (docs/protocol.md): the same seq, t_us, sample_ref and u as signed.
#[test]
fn auth_daemon_signed_command_decodes_with_cantools_and_the_dbc() {
    use std::io::Write;
    const SCRIPT: &str = r#"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for line in sys.stdin:
    fid, data = line.split()
    m = db.get_message_by_frame_id(int(fid, 16))
    sig = m.decode(bytes.fromhex(data), decode_choices=False)
    out.append({"name": m.name, "seq": sig["seq"], "t_us": sig["t_us"], "sample_ref": sig["sample_ref"], "u": sig["u"]})
json.dump(out, sys.stdout)
"#;
    let mut tx = Authenticator::new(&Key::from_hex(&"a1".repeat(32)).expect("key"));
    let map = IdMap::default();
    let cmds: Vec<CommandFrame> = (0..4u8)
        .map(|j| CommandFrame {
            seq: 200 + j,
            index: j,
            sample_ref: (7 + j) & 0x0F,
            t_us: 0xABCDE - u32::from(j),
            u: -2.5 + f32::from(j) * 1.25,
        })
        .collect();
    let mut input = String::new();
    for (i, c) in cmds.iter().enumerate() {
        let f = tx.sign(c, &map, NOW_NS + i as i64 * 1000).expect("sign");
        assert_eq!(f.data().len(), 20);
        input.push_str(&format!(
            "{:X} {}\n",
            f.raw_id(),
            f.data()
                .iter()
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        ));
    }
    let mut child = python::python()
        .args([
            "-c",
            SCRIPT,
            concat!(env!("CARGO_MANIFEST_DIR"), "/dbc/dsmc.dbc"),
        ])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python3 with cantools");
    let _ = child
        .stdin
        .take()
        .expect("stdin")
        .write_all(input.as_bytes());
    let out = child.wait_with_output().expect("python3");
    assert!(
        out.status.success(),
        "cantools: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let got = v.as_array().expect("list");
    assert_eq!(got.len(), cmds.len());
    for (c, g) in cmds.iter().zip(got) {
        assert_eq!(g["name"], format!("COMMAND_{}", c.index), "{g}");
        assert_eq!(g["seq"].as_u64(), Some(u64::from(c.seq)), "{g}");
        assert_eq!(g["t_us"].as_u64(), Some(u64::from(c.t_us)), "{g}");
        assert_eq!(
            g["sample_ref"].as_u64(),
            Some(u64::from(c.sample_ref)),
            "{g}"
        );
        assert_eq!(g["u"].as_f64(), Some(f64::from(c.u)), "{g}");
    }
}
