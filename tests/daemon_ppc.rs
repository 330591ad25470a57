//! Packetized predictive control in the daemons (issue 17 item 13): the
//! packet codec (`can::packet`), the plant core's buffer of the newest packet
//! (`daemon/plant/ppc.rs`), the config errors, and the two shells closing
//! the packetized loop over the in-memory bus.

use dsmc_can::can::packet::CommandPacket;
use dsmc_can::can::{IdMap, Message, WireError, WireFrame};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::bus::{Bus, MemNet, loop_ids};
use dsmc_can::daemon::common::StopFlag;
use dsmc_can::daemon::controller::ControllerCore;
use dsmc_can::daemon::plant::{CommandOutcome, PlantCore, PpcCounts};
use socketcan::{Id, StandardId};
use std::time::Duration;

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/memloop.rs"]
mod memloop;
use memloop::{ctl_opts, loop_role, open_pair, plant_opts, shells};

const H: f64 = 0.03;

/// The DC motor loop with a step, CAN FD on the memory bus, horizon N.
fn config_n(horizon: usize, fd: bool, extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!(
        "[reference]\nkind = \"step\"\nvalue = 1.0\n[can]\ninterface = \"memloop\"\nfd = {fd}\n\
         [packetized]\nhorizon = {horizon}\n{extra}"
    ));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("config: {e}"))
}

fn config(extra: &str) -> LoopConfig {
    config_n(5, true, extra)
}

fn id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).unwrap())
}

// ---------------- codec ----------------

#[test]
fn packets_round_trip_at_every_horizon_with_the_documented_lengths() {
    let map = IdMap::default();
    // docs/protocol.md, "Packetized commands"
    let lengths = [12, 16, 20, 24, 32, 32, 48, 48, 48, 48, 64, 64, 64, 64];
    for n in 1..=14usize {
        let inputs: Vec<f32> = (0..n).map(|i| 0.5 - i as f32 * 0.25).collect();
        let p = CommandPacket::new(200, 0, 9, 0xABCDE, &inputs).unwrap();
        let f = p.encode(&map).unwrap();
        assert!(f.fd, "N = {n}: an FD frame");
        assert_eq!(f.raw_id(), 0x104, "N = {n}: on COMMAND_0");
        assert_eq!(usize::from(f.len), lengths[n - 1], "N = {n}");
        assert_eq!(CommandPacket::len_for(n), lengths[n - 1]);
        let d = f.data();
        assert_eq!((d[0], d[4]), (200, n as u8 - 1), "seq, N - 1");
        // header as COMMAND: t_us in bits 8-27, sample_ref in 28-31
        let h = u32::from_le_bytes([d[1], d[2], d[3], 0]);
        assert_eq!((h & 0xFFFFF, h >> 20), (0xABCDE, 9));
        assert_eq!(
            f32::from_le_bytes(d[8..12].try_into().unwrap()),
            inputs[0],
            "u(k) from byte 8"
        );
        let back = CommandPacket::decode(&f, &map).unwrap();
        assert_eq!(back, p);
        assert_eq!(back.horizon(), &inputs[..]);
        assert_eq!(back.command().u, inputs[0]);
    }
    // input j: COMMAND_j
    let p = CommandPacket::new(1, 2, 0, 0, &[1.0]).unwrap();
    assert_eq!(p.encode(&map).unwrap().raw_id(), 0x106);
}

/// A valid packet's payload of N inputs, to corrupt.
fn payload(n: usize) -> Vec<u8> {
    let inputs: Vec<f32> = (0..n).map(|i| i as f32).collect();
    let f = CommandPacket::new(3, 0, 1, 1000, &inputs)
        .unwrap()
        .encode(&IdMap::default())
        .unwrap();
    f.data().to_vec()
}

fn decode(d: &[u8], fd: bool) -> Result<CommandPacket, WireError> {
    CommandPacket::decode(&WireFrame::new(id(0x104), fd, d), &IdMap::default())
}

#[test]
fn every_malformed_packet_is_a_typed_error() {
    assert!(decode(&payload(3), true).is_ok());
    // wrong length for N: a 3-input packet needs 20 bytes
    let mut long = payload(3);
    long.extend_from_slice(&[0; 4]);
    assert!(matches!(
        decode(&long, true),
        Err(WireError::Dlc {
            expected: 20,
            got: 24,
            ..
        })
    ));
    assert!(matches!(
        decode(&payload(3)[..16], true),
        Err(WireError::Dlc { expected: 20, .. })
    ));
    assert!(matches!(
        decode(&[0; 4], true),
        Err(WireError::Dlc { got: 4, .. })
    ));
    // N out of range: 15 and 16 fit the 4 bits but not a frame
    let mut d = payload(14);
    d[4] = 14;
    assert!(matches!(
        decode(&d, true),
        Err(WireError::OutOfRange {
            field: "N",
            value: 15,
            ..
        })
    ));
    // reserved bits: byte 4 high nibble, bytes 5-7, the padding
    for (byte, bit) in [(4usize, 0x10u8), (5, 1), (7, 0x80)] {
        let mut d = payload(3);
        d[byte] |= bit;
        assert!(
            matches!(decode(&d, true), Err(WireError::Reserved { byte: b, .. }) if usize::from(b) == byte),
            "byte {byte}: {:?}",
            decode(&d, true)
        );
    }
    let mut d = payload(2); // 8 + 8 = 16 bytes: no padding; N = 5 has 4 bytes of it
    assert_eq!(d.len(), 16);
    d = payload(5);
    assert_eq!(d.len(), 32);
    d[30] = 1;
    assert!(matches!(
        decode(&d, true),
        Err(WireError::Reserved { byte: 30, .. })
    ));
    // non-finite input
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut d = payload(4);
        d[16..20].copy_from_slice(&bad.to_le_bytes());
        assert!(matches!(
            decode(&d, true),
            Err(WireError::NotFinite { field: "input", .. })
        ));
    }
    // a classic frame (a plain COMMAND) is not a packet
    assert!(matches!(
        decode(&payload(1)[..8], false),
        Err(WireError::Format { fd: true, .. })
    ));
    // not a COMMAND identifier
    let f = WireFrame::new(id(0x110), true, &payload(1));
    assert!(matches!(
        CommandPacket::decode(&f, &IdMap::default()),
        Err(WireError::UnknownId { id: 0x110, .. })
    ));
    // remote frame
    let mut f = WireFrame::new(id(0x104), true, &payload(1));
    f.rtr = true;
    assert!(matches!(
        CommandPacket::decode(&f, &IdMap::default()),
        Err(WireError::Remote { .. })
    ));
    // encoding refuses what decoding would
    assert!(CommandPacket::new(0, 0, 0, 0, &[]).is_err());
    assert!(CommandPacket::new(0, 0, 0, 0, &[0.0; 15]).is_err());
    let p = CommandPacket::new(0, 0, 0, 0, &[0.0, f32::NAN]).unwrap();
    assert!(matches!(
        p.encode(&IdMap::default()),
        Err(WireError::NotFinite { .. })
    ));
    // the packet is not a COMMAND to the classic decoder either
    let f = WireFrame::new(id(0x104), true, &payload(1));
    assert!(Message::decode_frame(&f, &IdMap::default()).is_err());
}

// ---------------- config ----------------

#[test]
fn daemons_refuse_what_the_bus_cannot_carry() {
    let cases = [
        (config_n(5, false, ""), "can.fd = true"),
        (config("[playout]\ntau_max = 0.02\n"), "[playout]"),
    ];
    for (cfg, want) in cases {
        let extra = format!("{:?} {:?}", cfg.can.fd, cfg.playout);
        let e = format!("{:#}", ControllerCore::new(&cfg, None).unwrap_err());
        assert!(e.contains(want), "controller, {extra}: {e}");
        let e = format!("{:#}", PlantCore::new(&cfg, None).unwrap_err());
        assert!(e.contains(want), "plant, {extra}: {e}");
    }
    let e = format!(
        "{:#}",
        ControllerCore::new(&config_n(5, false, ""), None).unwrap_err()
    );
    assert!(
        e.contains("32 bytes"),
        "names the frame length of N = 5: {e}"
    );
    assert!(ControllerCore::new(&config(""), None).is_ok());
    assert!(PlantCore::new(&config(""), None).is_ok());
}

// ---------------- plant core ----------------

fn packet(seq: u8, sample: u8, inputs: &[f32]) -> CommandPacket {
    CommandPacket::new(seq, 0, sample & 0x0F, 0, inputs).unwrap()
}

fn counts(p: &PlantCore) -> PpcCounts {
    p.ppc_counts().expect("[packetized] on")
}

#[test]
fn plant_plays_the_buffered_inputs_of_lost_packets_then_holds() {
    let cfg = config_n(3, true, "");
    let mut p = PlantCore::new(&cfg, None).unwrap();
    assert!(p.packetized());
    p.sample(0, 0.0).unwrap();
    let out = p
        .on_packet(&packet(0, 0, &[1.0, 2.0, 3.0]), 0.005, 0.005)
        .unwrap();
    assert!(matches!(out, CommandOutcome::Applied { .. }), "{out:?}");
    assert_eq!(p.applied_input(), 1.0, "u(0) acts at its RX instant");
    // packets 1, 2, 3 lost: û(1|0), û(2|0), then hold
    p.sample(1, H).unwrap();
    assert_eq!(p.applied_input(), 1.0, "nothing before the deadline");
    p.sample(2, 2.0 * H).unwrap();
    assert_eq!(p.applied_input(), 2.0, "entry 1 for period 1");
    p.sample(3, 3.0 * H).unwrap();
    assert_eq!(p.applied_input(), 3.0, "entry 2 for period 2");
    p.sample(4, 4.0 * H).unwrap();
    assert_eq!(p.applied_input(), 3.0, "the horizon ran out: hold");
    let c = counts(&p);
    assert_eq!(
        (c.packets, c.periods_missing, c.buffered_played, c.held),
        (1, 3, 2, 1),
        "{c:?}"
    );
    // packet 4 arrives: entry 0 at once
    p.on_packet(&packet(4, 4, &[-1.0, -2.0, -3.0]), 4.0 * H + 0.005, 0.005)
        .unwrap();
    assert_eq!(p.applied_input(), -1.0);
    // packet of sample 5 arrives only in period 6: its entry 1 is period 6's
    p.sample(5, 5.0 * H).unwrap();
    p.sample(6, 6.0 * H).unwrap(); // period 5 played û(5|4) = -2
    let out = p
        .on_packet(&packet(5, 5, &[7.0, 8.0, 9.0]), 6.0 * H + 0.004, 0.034)
        .unwrap();
    assert!(matches!(out, CommandOutcome::Applied { .. }), "{out:?}");
    assert_eq!(p.applied_input(), 8.0, "û(6|5) for period 6");
    let c = counts(&p);
    assert_eq!((c.packets, c.older_sample, c.buffered_played), (3, 1, 3));
    // an older packet than the buffered one is stale, never played
    let before = p.applied_input();
    let out = p
        .on_packet(&packet(6, 4, &[5.0, 5.0, 5.0]), 6.0 * H + 0.006, 0.006)
        .unwrap();
    assert!(!matches!(out, CommandOutcome::Applied { .. }), "{out:?}");
    assert_eq!(p.applied_input(), before);
    assert_eq!(counts(&p).stale, 1);
}

#[test]
fn plant_rejects_a_packet_with_any_entry_beyond_u_max() {
    let cfg = config_n(3, true, "[limits]\nu_max = 10.0\n");
    let mut p = PlantCore::new(&cfg, None).unwrap();
    p.sample(0, 0.0).unwrap();
    let out = p
        .on_packet(&packet(0, 0, &[1.0, 2.0, 30.0]), 0.005, 0.005)
        .unwrap();
    assert!(matches!(out, CommandOutcome::Implausible { .. }), "{out:?}");
    assert_ne!(p.applied_input(), 1.0, "nothing of it acts");
    assert_eq!(p.stats().commands_implausible, 1);
    assert_eq!(counts(&p).packets, 0);
}

/// A packet rejected for an entry beyond u_max does not become the counter's
/// reference: the real packets with the counters it skipped still act (the
/// bus test tests/bus/ppc.rs forges such packets ahead of the real ones).
#[test]
fn a_packet_rejected_for_its_entries_leaves_the_counter_alone() {
    let cfg = config_n(3, true, "[limits]\nu_max = 10.0\n");
    let mut p = PlantCore::new(&cfg, None).unwrap();
    p.sample(0, 0.0).unwrap();
    let out = p.on_packet(&packet(0, 0, &[1.0, 1.0, 1.0]), 0.005, 0.005);
    assert!(matches!(out, Ok(CommandOutcome::Applied { .. })), "{out:?}");
    p.sample(1, H).unwrap();
    // forged: counter 3 ahead, u(k) fine, a later entry beyond u_max
    let out = p.on_packet(&packet(3, 1, &[1.0, 2.0, 30.0]), H + 0.002, 0.002);
    assert!(
        matches!(out, Ok(CommandOutcome::Implausible { .. })),
        "{out:?}"
    );
    let out = p.on_packet(&packet(1, 1, &[2.0, 2.0, 2.0]), H + 0.005, 0.005);
    assert!(matches!(out, Ok(CommandOutcome::Applied { .. })), "{out:?}");
    assert_eq!(p.applied_input(), 2.0);
    let s = p.stats();
    assert_eq!(
        (
            s.commands_out_of_order,
            s.commands_lost,
            s.commands_implausible
        ),
        (0, 0, 1)
    );
}

#[test]
fn a_late_packet_still_acts_after_its_period_played_the_buffer() {
    let cfg = config_n(3, true, "");
    let mut p = PlantCore::new(&cfg, None).unwrap();
    p.sample(0, 0.0).unwrap();
    p.on_packet(&packet(0, 0, &[1.0, 2.0, 3.0]), 0.005, 0.005)
        .unwrap();
    p.sample(1, H).unwrap();
    // deadline of period 1: h + 5 ms + h/8; the packet comes at h + 20 ms
    p.on_packet(&packet(1, 1, &[4.0, 5.0, 6.0]), H + 0.02, 0.02)
        .unwrap();
    assert_eq!(p.applied_input(), 4.0);
    let c = counts(&p);
    assert_eq!(
        (c.periods_missing, c.buffered_played, c.after_deadline),
        (1, 1, 1),
        "{c:?}"
    );
    // on time: no buffered input at all
    p.sample(2, 2.0 * H).unwrap();
    p.on_packet(&packet(2, 2, &[0.5, 0.5, 0.5]), 2.0 * H + 0.005, 0.005)
        .unwrap();
    p.sample(3, 3.0 * H).unwrap();
    assert_eq!(counts(&p).periods_missing, 1);
}

// ---------------- both shells on the memory bus ----------------

#[test]
fn shells_close_the_packetized_loop_and_reject_malformed_packets() {
    let cfg = config("");
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.csv");
    let net = MemNet::new();
    let ids = loop_ids(&cfg).unwrap();
    let (plant_bus, ctl_bus) = open_pair(&net, "memloop", &cfg);
    let peer = net.open("memloop", &loop_role(&cfg));
    let (plant_opts, ctl_opts) = (plant_opts(1.8, Some(&trace)), ctl_opts(None));
    let ctl_stop = StopFlag::new();
    let (plant, controller) = shells((&plant_bus, &ctl_bus), &cfg, &plant_opts, &ctl_opts);
    // a peer forges malformed packets meanwhile: counted rejections, no panic
    let mut bad = payload(5);
    bad[4] = 4;
    bad[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    let forged = [
        WireFrame::new(id(0x104), true, &bad),
        WireFrame::new(id(0x104), true, &payload(5)[..24]),
        WireFrame::new(id(0x104), false, &payload(1)[..8]),
    ];
    let (p, c) = std::thread::scope(|s| {
        let ctl = s.spawn(|| controller.run(&ctl_stop));
        s.spawn(|| {
            std::thread::sleep(Duration::from_millis(600));
            for f in &forged {
                peer.send(f).unwrap();
            }
        });
        let p = plant.run(&StopFlag::new());
        ctl_stop.stop();
        (p.unwrap(), ctl.join().unwrap().unwrap())
    });
    assert!(p.samples >= 55, "{p:?}");
    assert!(p.commands_applied + 5 >= p.samples, "{p:?}");
    assert!(c.commands >= c.samples_complete, "{c:?}");
    // every command on the bus is a packet of N = 5; the forged ones are not
    let sent = net.sent("memloop");
    let mut packets = Vec::new();
    let mut rejected = 0;
    for r in sent.iter().filter(|r| r.frame.raw_id() == 0x104) {
        match CommandPacket::decode(&r.frame, &ids) {
            Ok(pk) => packets.push(pk),
            Err(_) => rejected += 1,
        }
    }
    assert_eq!(
        rejected,
        forged.len(),
        "only the forged frames are malformed"
    );
    assert!(
        packets.len() as u64 >= c.samples_complete,
        "{}",
        packets.len()
    );
    assert!(packets.iter().all(|p| p.n == 5));
    // the horizon is a prediction, not a copy: the entries differ while the
    // loop moves, and û(k+1 | k) is near the u(k+1) the next packet carries
    let moving: Vec<_> = packets.windows(2).take(20).collect();
    assert!(
        moving
            .iter()
            .any(|w| (w[0].inputs[1] - w[0].inputs[0]).abs() > 1e-3),
        "the horizon is constant"
    );
    // (the real delays differ from period to period and move u(k+1) through
    // the Thiran term, so the median is compared, not the worst period)
    let mut err: Vec<f32> = moving
        .iter()
        .map(|w| (w[0].inputs[1] - w[1].inputs[0]).abs())
        .collect();
    err.sort_by(f32::total_cmp);
    let scale = moving
        .iter()
        .map(|w| w[1].inputs[0].abs())
        .fold(0f32, f32::max);
    let (median, worst) = (err[err.len() / 2], err[err.len() - 1]);
    eprintln!(
        "|û(k+1|k) − u(k+1)| over the first 20 packets: median {median}, max {worst}; max |u| = {scale}"
    );
    assert!(
        median < 0.1 * scale,
        "prediction off by {median} (median) vs |u| up to {scale}"
    );
    // the loop settles on the step reference
    let text = std::fs::read_to_string(&trace).unwrap();
    let rows = dsmc_can::closedloop::trace::read_trace(text.as_bytes())
        .unwrap()
        .1;
    let tail = &rows[rows.len() - 10..];
    assert!(tail.iter().all(|r| r.e.abs() < 0.02), "{tail:?}");
}

// ---------------- cantools with dbc/dsmc-ppc.dbc ----------------

#[path = "support/python.rs"]
mod python;

/// Packets of every horizon decoded by python cantools with dbc/dsmc-ppc.dbc
/// to the values Rust encoded; packets cantools encodes decode in Rust.
#[test]
fn cantools_decodes_packets_with_the_packet_dbc() {
    const SCRIPT: &str = r#"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
req = json.load(sys.stdin)
out = {"decoded": [], "encoded": []}
for fid, hexdata in req["decode"]:
    m = db.get_message_by_frame_id(fid)
    out["decoded"].append(m.decode(bytes.fromhex(hexdata), decode_choices=False, allow_truncated=True))
for fid, sig in req["encode"]:
    m = db.get_message_by_frame_id(fid)
    full = {s.name: 0 for s in m.signals}
    full.update(sig)
    full["horizon"] = sig["horizon"]
    out["encoded"].append(m.encode(full, strict=True).hex())
json.dump(out, sys.stdout)
"#;
    let map = IdMap::default();
    let mut decode = Vec::new();
    let mut packets = Vec::new();
    for n in 1..=14usize {
        let inputs: Vec<f32> = (0..n).map(|i| 1.5 - i as f32 * 0.375).collect();
        let p = CommandPacket::new(
            n as u8 * 17,
            (n % 4) as u8,
            n as u8,
            0x10000 + n as u32,
            &inputs,
        )
        .unwrap();
        let f = p.encode(&map).unwrap();
        let hex: String = f.data().iter().map(|b| format!("{b:02x}")).collect();
        decode.push(serde_json::json!([f.raw_id(), hex]));
        packets.push(p);
    }
    let encode: Vec<_> = [1usize, 5, 14]
        .iter()
        .map(|&n| {
            let mut sig =
                serde_json::json!({"seq": 9, "t_us": 123456, "sample_ref": 4, "horizon": n});
            for i in 0..n {
                sig[format!("u{i}")] = serde_json::json!(-0.25 * i as f64);
            }
            serde_json::json!([0x104, sig])
        })
        .collect();
    let mut child = python::python()
        .arg("-c")
        .arg(SCRIPT)
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/dbc/dsmc-ppc.dbc"))
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("python with cantools");
    {
        use std::io::Write;
        let req = serde_json::json!({"decode": decode, "encode": encode});
        let _ = child
            .stdin
            .take()
            .unwrap()
            .write_all(req.to_string().as_bytes());
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cantools: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (p, d) in packets.iter().zip(v["decoded"].as_array().unwrap()) {
        assert_eq!(d["seq"], u64::from(p.seq), "{d}");
        assert_eq!(d["t_us"], u64::from(p.t_us), "{d}");
        assert_eq!(d["sample_ref"], u64::from(p.sample_ref), "{d}");
        assert_eq!(d["horizon"], u64::from(p.n), "{d}");
        assert_eq!(d["reserved"], 0, "{d}");
        for (i, u) in p.horizon().iter().enumerate() {
            assert_eq!(
                d[format!("u{i}")].as_f64(),
                Some(f64::from(*u)),
                "u{i}: {d}"
            );
        }
        for i in usize::from(p.n)..14 {
            // the padding up to the FD length decodes as zeros, beyond it nothing
            let v = d.get(format!("u{i}"));
            assert!(v.is_none_or(|v| v == 0.0), "u{i} beyond N: {d}");
        }
    }
    for (n, hex) in [1usize, 5, 14].iter().zip(v["encoded"].as_array().unwrap()) {
        let hex = hex.as_str().unwrap();
        let bytes: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
            .collect();
        let f = WireFrame::new(id(0x104), true, &bytes[..CommandPacket::len_for(*n)]);
        let p = CommandPacket::decode(&f, &map).unwrap_or_else(|e| panic!("N = {n}: {e}"));
        assert_eq!((p.seq, p.t_us, p.sample_ref, p.n), (9, 123456, 4, *n as u8));
        for i in 0..*n {
            assert_eq!(p.inputs[i], -0.25 * i as f32);
        }
    }
}
