//! Host-only tests of the CAN wire format: codec round trips (proptest),
//! every malformed case, time-stamp unwrapping, SeqTracker, sample
//! reassembly, candump log, and parity with python `cantools` decoding and
//! encoding through dbc/dsmc.dbc (an independent implementation of the layout).

#[path = "support/python.rs"]
mod python;

use dsmc_can::can::dump::{DumpEvent, DumpWriter, parse_line, read_log};
use dsmc_can::can::frame::{STAMP_GUARD_US, STAMP_WRAP_US, fd_len};
use dsmc_can::can::ids::split_id;
use dsmc_can::can::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use socketcan::{ExtendedId, Id, StandardId};
use std::io::Write;
use std::process::Stdio;

fn sid(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).unwrap())
}

fn map() -> IdMap {
    IdMap::default()
}

fn sensor(seq: u8, index: u8, count: u8, value: f32) -> SensorFrame {
    SensorFrame {
        seq,
        index,
        count,
        kind: SampleKind::State,
        t_us: 12345,
        value,
    }
}

fn command(u: f32) -> CommandFrame {
    CommandFrame {
        seq: 7,
        index: 0,
        sample_ref: 3,
        t_us: 999,
        u,
    }
}

// ---------------- strategies ----------------

fn finite_f32() -> impl Strategy<Value = f32> {
    any::<u32>()
        .prop_map(f32::from_bits)
        .prop_filter("finite", |v| v.is_finite())
}

fn stamp() -> impl Strategy<Value = u32> {
    0u32..(1 << 20)
}

fn kind() -> impl Strategy<Value = SampleKind> {
    prop_oneof![Just(SampleKind::State), Just(SampleKind::Output)]
}

fn any_map() -> impl Strategy<Value = IdMap> {
    prop_oneof![
        (0u32..0x40).prop_map(|k| IdMap::new(k * 0x20).unwrap()),
        (0u32..0x00FF_FFFF).prop_map(|k| IdMap::new_extended(k * 0x20).unwrap()),
    ]
}

fn sensor_s() -> impl Strategy<Value = SensorFrame> {
    (any::<u8>(), 1u8..=8, kind(), stamp(), finite_f32()).prop_flat_map(
        |(seq, count, kind, t_us, value)| {
            (0..count).prop_map(move |index| SensorFrame {
                seq,
                index,
                count,
                kind,
                t_us,
                value,
            })
        },
    )
}

fn sensor_fd_s() -> impl Strategy<Value = SensorFdFrame> {
    (
        any::<u8>(),
        1u8..=8,
        kind(),
        stamp(),
        proptest::array::uniform8(finite_f32()),
    )
        .prop_map(|(seq, count, kind, t_us, mut values)| {
            for v in values.iter_mut().skip(usize::from(count)) {
                *v = 0.0;
            }
            SensorFdFrame {
                seq,
                count,
                kind,
                t_us,
                values,
            }
        })
}

fn command_s() -> impl Strategy<Value = CommandFrame> {
    (any::<u8>(), 0u8..4, 0u8..16, stamp(), finite_f32()).prop_map(
        |(seq, index, sample_ref, t_us, u)| CommandFrame {
            seq,
            index,
            sample_ref,
            t_us,
            u,
        },
    )
}

fn control_kind() -> impl Strategy<Value = FrameKind> {
    prop_oneof![
        Just(FrameKind::Sync),
        (0u8..4).prop_map(FrameKind::Command),
        (0u8..8).prop_map(FrameKind::Sensor),
        Just(FrameKind::SensorFd),
    ]
}

fn report_s() -> impl Strategy<Value = DelayReport> {
    (
        any::<u8>(),
        control_kind(),
        any::<bool>(),
        any::<u8>(),
        proptest::option::of(0u32..(1 << 24)),
        any::<u16>(),
    )
        .prop_map(|(seq, frame, b, frame_seq, delay_us, drops)| DelayReport {
            seq,
            frame,
            direction: if b { Direction::BtoA } else { Direction::AtoB },
            frame_seq,
            delay_us,
            drops,
        })
}

fn status_s() -> impl Strategy<Value = Status> {
    (
        0u8..4,
        any::<u8>(),
        0u8..6,
        any::<u16>(),
        any::<u16>(),
        any::<u16>(),
    )
        .prop_map(|(n, seq, st, faults, rejected, lost)| Status {
            node: NodeKind::from_index(n).unwrap(),
            seq,
            state: NodeState::from_u8(st).unwrap(),
            faults,
            rejected,
            lost,
        })
}

fn message_s() -> impl Strategy<Value = Message> {
    prop_oneof![
        (any::<u8>(), stamp())
            .prop_map(|(counter, t_us)| Message::Sync(SyncFrame { counter, t_us })),
        command_s().prop_map(Message::Command),
        sensor_s().prop_map(Message::Sensor),
        sensor_fd_s().prop_map(Message::SensorFd),
        report_s().prop_map(Message::DelayReport),
        status_s().prop_map(Message::Status),
    ]
}

/// Bitwise equality (so -0.0 and 0.0 are told apart).
fn same(a: &Message, b: &Message) -> bool {
    fn bits(m: &Message) -> Vec<u32> {
        match m {
            Message::Sensor(s) => vec![s.value.to_bits()],
            Message::SensorFd(s) => s.values.iter().map(|v| v.to_bits()).collect(),
            Message::Command(c) => vec![c.u.to_bits()],
            _ => vec![],
        }
    }
    a == b && bits(a) == bits(b)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn round_trip_every_frame_kind(msg in message_s(), map in any_map()) {
        let f = msg.encode(&map).unwrap();
        prop_assert_eq!(map.kind_of(f.id), Some(msg.kind()));
        prop_assert_eq!(f.is_extended(), map.is_extended());
        let back = Message::decode_frame(&f, &map).unwrap();
        prop_assert!(same(&back, &msg), "{:?} != {:?}", back, msg);
        // Also through the socketcan frame types the socket layer uses.
        let can = f.to_can().unwrap();
        let back2 = Message::decode_can(&can, &map).unwrap();
        prop_assert!(same(&back2, &msg));
    }

    #[test]
    fn frame_lengths_are_fixed(msg in message_s()) {
        let f = msg.encode(&map()).unwrap();
        let want = match msg {
            Message::Sync(_) => 4,
            Message::SensorFd(s) => fd_len(4 + 4 * usize::from(s.count)),
            _ => 8,
        };
        prop_assert_eq!(usize::from(f.len), want);
        prop_assert_eq!(f.fd, matches!(msg, Message::SensorFd(_)));
    }

    /// Arbitrary bytes on any ID of the block: decode returns Ok or an error, never panics,
    /// and whatever decodes re-encodes to the same bytes (the format has no slack).
    #[test]
    fn arbitrary_payloads_never_panic(off in 0u32..0x20, data in proptest::collection::vec(any::<u8>(), 0..=64)) {
        let m = map();
        let id = sid((m.base() + off) as u16);
        if let Ok(msg) = Message::decode(id, &data, &m) {
            let f = msg.encode(&m).unwrap();
            prop_assert_eq!(f.data(), &data[..]);
        }
    }

    #[test]
    fn stamp_unwrap_recovers_delay(t0 in 0i64..4_000_000_000_000_000_000, delay_us in -(STAMP_GUARD_US)..(STAMP_WRAP_US - STAMP_GUARD_US)) {
        // t0: sample instant in ns (µs-aligned so truncation is exact); rx later by delay_us.
        let t_sample = t0 / 1000 * 1000;
        let rx = t_sample + delay_us * 1000 + 345; // +345 ns within the µs
        let st = stamp_us(t_sample);
        prop_assert_eq!(unwrap_stamp_ns(st, rx), t_sample);
        prop_assert_eq!(stamp_delay_ns(st, rx), delay_us * 1000 + 345);
    }

    #[test]
    fn seq_tracker_matches_model(steps in proptest::collection::vec(0u8..=255, 1..300), window in 1u8..=128) {
        // Reference model on unbounded integers: counters are unwrapped relative to the newest.
        let mut t = SeqTracker::new(window);
        let mut newest: Option<i64> = None;
        let mut seen = std::collections::HashSet::new();
        for s in steps {
            let c = t.observe(s);
            match newest {
                None => { prop_assert_eq!(c, SeqClass::First); newest = Some(i64::from(s)); seen.insert(i64::from(s)); }
                Some(n) => {
                    let d = i64::from(s.wrapping_sub((n & 0xFF) as u8));
                    let full = if d <= 127 { n + d } else { n + d - 256 };
                    let expect = if full == n { SeqClass::Duplicate }
                        else if full > n { if full == n + 1 { SeqClass::InOrder } else { SeqClass::Gap { lost: (full - n - 1) as u8 } } }
                        else if n - full >= i64::from(window) { SeqClass::Stale { behind: (n - full) as u8 } }
                        else if seen.contains(&full) { SeqClass::Duplicate }
                        else { SeqClass::Late { behind: (n - full) as u8 } };
                    prop_assert_eq!(c, expect);
                    if full > n { newest = Some(full); }
                    if !matches!(expect, SeqClass::Stale { .. }) { seen.insert(full); }
                }
            }
        }
    }
}

// ---------------- malformed frames: each rejected with its reason ----------------

#[test]
fn wrong_dlc_is_rejected_for_every_kind() {
    let m = map();
    let cases: &[(u32, usize, &str, u8)] = &[
        (0x100, 3, "SYNC", 4),
        (0x100, 5, "SYNC", 4),
        (0x104, 7, "COMMAND", 8),
        (0x107, 0, "COMMAND", 8),
        (0x108, 7, "SENSOR", 8),
        (0x10F, 6, "SENSOR", 8),
        (0x114, 4, "DELAY_REPORT", 8),
        (0x118, 1, "STATUS", 8),
    ];
    for &(id, len, frame, expected) in cases {
        let data = vec![0u8; len];
        let e = Message::decode(sid(id as u16), &data, &m).unwrap_err();
        assert_eq!(
            e,
            WireError::Dlc {
                frame,
                expected,
                got: len as u8
            },
            "id {id:#x} len {len}"
        );
        assert!(
            e.to_string()
                .contains(&format!("data length {len}, expected {expected}")),
            "{e}"
        );
    }
    // Sensor packets of a classic frame must not come with 12 bytes.
    let e = Message::decode(sid(0x108), &[0u8; 12], &m).unwrap_err();
    assert!(matches!(
        e,
        WireError::Dlc {
            frame: "SENSOR",
            expected: 8,
            got: 12
        }
    ));
    // FD sample of count 3 needs exactly 16 bytes (smallest FD length >= 16).
    let mut d = [0u8; 20];
    d[3] = 2 << 4; // count-1 = 2
    let e = Message::decode(sid(0x110), &d, &m).unwrap_err();
    assert_eq!(
        e,
        WireError::Dlc {
            frame: "SENSOR_FD",
            expected: 16,
            got: 20
        }
    );
    let e = Message::decode(sid(0x110), &d[..2], &m).unwrap_err();
    assert!(matches!(
        e,
        WireError::Dlc {
            frame: "SENSOR_FD",
            ..
        }
    ));
}

#[test]
fn unknown_ids_are_rejected() {
    let m = map();
    for raw in [
        0x0FFu16, 0x120, 0x101, 0x103, 0x111, 0x113, 0x115, 0x117, 0x11C, 0x11F, 0x7FF, 0x000,
    ] {
        let e = Message::decode(sid(raw), &[0u8; 8], &m).unwrap_err();
        assert_eq!(
            e,
            WireError::UnknownId {
                id: u32::from(raw),
                extended: false,
                base: 0x100
            },
            "{raw:#x}"
        );
    }
    // Same number as a 29-bit ID is a different identifier.
    let ext = Id::Extended(ExtendedId::new(0x108).unwrap());
    let e = Message::decode(ext, &[0u8; 8], &m).unwrap_err();
    assert_eq!(
        e,
        WireError::UnknownId {
            id: 0x108,
            extended: true,
            base: 0x100
        }
    );
    assert!(e.to_string().contains("0x108 (29-bit)"), "{e}");
    // Another loop's frame.
    let other = IdMap::new(0x200).unwrap();
    let f = command(1.0).encode(&other).unwrap();
    assert!(matches!(
        Message::decode_frame(&f, &m),
        Err(WireError::UnknownId { id: 0x204, .. })
    ));
}

#[test]
fn non_finite_values_are_rejected_on_encode_and_decode() {
    let m = map();
    for bad in [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::from_bits(0x7FC0_0001),
    ] {
        assert_eq!(
            sensor(1, 0, 1, bad).encode(&m).unwrap_err(),
            WireError::NotFinite {
                frame: "SENSOR",
                field: "value"
            }
        );
        assert_eq!(
            command(bad).encode(&m).unwrap_err(),
            WireError::NotFinite {
                frame: "COMMAND",
                field: "u"
            }
        );
        let mut fd = SensorFdFrame {
            seq: 0,
            count: 3,
            kind: SampleKind::State,
            t_us: 0,
            values: [0.0; 8],
        };
        fd.values[2] = bad;
        assert_eq!(
            fd.encode(&m).unwrap_err(),
            WireError::NotFinite {
                frame: "SENSOR_FD",
                field: "value"
            }
        );

        // Same on the wire: patch the value bytes of a valid frame.
        let mut f = sensor(1, 0, 1, 0.5).encode(&m).unwrap();
        f.data[4..8].copy_from_slice(&bad.to_le_bytes());
        assert_eq!(
            Message::decode_frame(&f, &m).unwrap_err(),
            WireError::NotFinite {
                frame: "SENSOR",
                field: "value"
            }
        );
        let mut f = command(0.5).encode(&m).unwrap();
        f.data[4..8].copy_from_slice(&bad.to_le_bytes());
        assert_eq!(
            Message::decode_frame(&f, &m).unwrap_err(),
            WireError::NotFinite {
                frame: "COMMAND",
                field: "u"
            }
        );
        fd.values[2] = 1.0;
        let mut f = fd.encode(&m).unwrap();
        f.data[12..16].copy_from_slice(&bad.to_le_bytes());
        assert_eq!(
            Message::decode_frame(&f, &m).unwrap_err(),
            WireError::NotFinite {
                frame: "SENSOR_FD",
                field: "value"
            }
        );
    }
    // Values beyond `count` are not sent, so NaN there is irrelevant.
    let mut fd = SensorFdFrame {
        seq: 0,
        count: 2,
        kind: SampleKind::State,
        t_us: 0,
        values: [0.0; 8],
    };
    fd.values[5] = f32::NAN;
    assert_eq!(fd.encode(&m).unwrap().len, 12);
}

#[test]
fn counters_and_indices_out_of_range_are_rejected() {
    let m = map();
    let oor = |frame, field, value, min, max| WireError::OutOfRange {
        frame,
        field,
        value,
        min,
        max,
    };
    assert_eq!(
        sensor(0, 0, 0, 1.0).encode(&m).unwrap_err(),
        oor("SENSOR", "count", 0, 1, 8)
    );
    assert_eq!(
        sensor(0, 0, 9, 1.0).encode(&m).unwrap_err(),
        oor("SENSOR", "count", 9, 1, 8)
    );
    assert_eq!(
        sensor(0, 2, 2, 1.0).encode(&m).unwrap_err(),
        WireError::IndexNotBelowCount {
            frame: "SENSOR",
            index: 2,
            count: 2
        }
    );
    let mut s = sensor(0, 0, 1, 1.0);
    s.t_us = 1 << 20;
    assert_eq!(
        s.encode(&m).unwrap_err(),
        oor("SENSOR", "t_us", 1 << 20, 0, (1 << 20) - 1)
    );
    let mut c = command(1.0);
    c.index = 4;
    assert_eq!(c.encode(&m).unwrap_err(), oor("COMMAND", "index", 4, 0, 3));
    let mut c = command(1.0);
    c.sample_ref = 16;
    assert_eq!(
        c.encode(&m).unwrap_err(),
        oor("COMMAND", "sample_ref", 16, 0, 15)
    );
    assert_eq!(
        SyncFrame {
            counter: 1,
            t_us: u32::MAX
        }
        .encode(&m)
        .unwrap_err(),
        oor("SYNC", "t_us", u64::from(u32::MAX), 0, (1 << 20) - 1)
    );
    let fd = SensorFdFrame {
        seq: 0,
        count: 0,
        kind: SampleKind::State,
        t_us: 0,
        values: [0.0; 8],
    };
    assert_eq!(
        fd.encode(&m).unwrap_err(),
        oor("SENSOR_FD", "count", 0, 1, 8)
    );
    let rep = DelayReport {
        seq: 0,
        frame: FrameKind::Sensor(0),
        direction: Direction::AtoB,
        frame_seq: 0,
        delay_us: Some(1 << 24),
        drops: 0,
    };
    assert_eq!(
        rep.encode(&m).unwrap_err(),
        oor("DELAY_REPORT", "delay_us", 1 << 24, 0, (1 << 24) - 1)
    );
    let rep = DelayReport {
        frame: FrameKind::Status(NodeKind::Plant),
        delay_us: Some(1),
        ..rep
    };
    assert!(matches!(
        rep.encode(&m).unwrap_err(),
        WireError::OutOfRange {
            field: "frame",
            value: 0x19,
            ..
        }
    ));

    // On the wire: packet index (from the ID) not below the count in the payload.
    let mut f = sensor(0, 0, 1, 1.0).encode(&m).unwrap();
    f.id = sid(0x10A); // packet 2 with count 1
    assert_eq!(
        Message::decode_frame(&f, &m).unwrap_err(),
        WireError::IndexNotBelowCount {
            frame: "SENSOR",
            index: 2,
            count: 1
        }
    );
    // Unknown node state.
    let mut d = [0u8; 8];
    d[1] = 6;
    assert_eq!(
        Message::decode(sid(0x119), &d, &m).unwrap_err(),
        oor("STATUS", "state", 6, 0, 5)
    );
    // Delay report naming a reserved or non-control offset.
    for off in [0x01u8, 0x11, 0x14, 0x18, 0x1F] {
        let d = [0, off, 0, 0, 0, 0, 0, 0];
        let e = Message::decode(sid(0x114), &d, &m).unwrap_err();
        assert_eq!(
            e,
            oor("DELAY_REPORT", "frame", u64::from(off), 0, 0x10),
            "offset {off:#x}"
        );
    }
}

#[test]
fn reserved_bits_format_rtr_and_inconsistencies_are_rejected() {
    let m = map();
    // SYNC: bits 28..31 reserved.
    let e = Message::decode(sid(0x100), &[1, 2, 3, 0x10], &m).unwrap_err();
    assert_eq!(
        e,
        WireError::Reserved {
            frame: "SYNC",
            byte: 3
        }
    );
    // Delay report: bit 7 of byte 1 reserved; dropped with a delay is inconsistent.
    let e = Message::decode(sid(0x114), &[0, 0x88, 0, 0, 0, 0, 0, 0], &m).unwrap_err();
    assert_eq!(
        e,
        WireError::Reserved {
            frame: "DELAY_REPORT",
            byte: 1
        }
    );
    let e = Message::decode(sid(0x114), &[0, 0x48, 0, 5, 0, 0, 0, 0], &m).unwrap_err();
    assert_eq!(
        e,
        WireError::Inconsistent {
            frame: "DELAY_REPORT"
        }
    );
    // FD padding must be zero.
    let fd = SensorFdFrame {
        seq: 0,
        count: 6,
        kind: SampleKind::Output,
        t_us: 7,
        values: [1.0; 8],
    };
    let mut f = fd.encode(&m).unwrap();
    assert_eq!(f.len, 32);
    f.data[30] = 1;
    assert_eq!(
        Message::decode_frame(&f, &m).unwrap_err(),
        WireError::Reserved {
            frame: "SENSOR_FD",
            byte: 30
        }
    );
    // Classic frame kinds sent as FD, FD sample sent as classic.
    let mut f = command(1.0).encode(&m).unwrap();
    f.fd = true;
    assert_eq!(
        Message::decode_frame(&f, &m).unwrap_err(),
        WireError::Format {
            frame: "COMMAND",
            fd: false
        }
    );
    let fd1 = SensorFdFrame {
        seq: 0,
        count: 1,
        kind: SampleKind::State,
        t_us: 7,
        values: [1.0; 8],
    };
    let mut f = fd1.encode(&m).unwrap();
    f.fd = false;
    assert_eq!(
        Message::decode_frame(&f, &m).unwrap_err(),
        WireError::Format {
            frame: "SENSOR_FD",
            fd: true
        }
    );
    // Remote frames carry no data.
    let mut f = command(1.0).encode(&m).unwrap();
    f.rtr = true;
    assert_eq!(
        Message::decode_frame(&f, &m).unwrap_err(),
        WireError::Remote { id: 0x104 }
    );
    // Error frames are not data.
    let ef = socketcan::CanAnyFrame::Error(
        socketcan::CanErrorFrame::new_error(0x004, &[0, 4, 0, 0, 0, 0, 0, 0]).unwrap(),
    );
    assert_eq!(
        Message::decode_can(&ef, &m).unwrap_err(),
        WireError::ErrorFrame { class: 0x004 }
    );
}

#[test]
fn id_map_layout_and_validation() {
    let m = map();
    let ids: Vec<u32> = [
        FrameKind::Sync,
        FrameKind::Command(0),
        FrameKind::Command(3),
        FrameKind::Sensor(0),
        FrameKind::Sensor(7),
        FrameKind::SensorFd,
        FrameKind::DelayReport,
        FrameKind::Status(NodeKind::Controller),
        FrameKind::Status(NodeKind::Monitor),
    ]
    .iter()
    .map(|k| m.raw_id(*k))
    .collect();
    assert_eq!(
        ids,
        vec![
            0x100, 0x104, 0x107, 0x108, 0x10F, 0x110, 0x114, 0x118, 0x11B
        ]
    );
    // Priority: every control frame beats every report/status frame.
    for off in 0..0x20 {
        if let Some(k) = FrameKind::from_offset(off) {
            assert_eq!(k.offset(), off);
            if k.is_control() {
                assert!(m.raw_id(k) < m.raw_id(FrameKind::DelayReport));
            }
        }
    }
    assert!(matches!(
        IdMap::new(0x101),
        Err(WireError::BadIdMap { base: 0x101, .. })
    ));
    assert!(matches!(IdMap::new(0x800), Err(WireError::BadIdMap { .. })));
    assert!(IdMap::new(0x7E0).is_ok());
    assert!(matches!(
        IdMap::new_extended(0x2000_0000),
        Err(WireError::BadIdMap { .. })
    ));
    assert!(IdMap::new_extended(0x1FFF_FFE0).is_ok());
    // Filters: (id & mask) == (fid & mask) selects exactly the kinds asked for.
    let hits = |(fid, mask): (u32, u32)| -> Vec<u32> {
        (0..0x800u32).filter(|id| id & mask == fid & mask).collect()
    };
    assert_eq!(hits(m.sensor_filter()), (0x108..=0x10F).collect::<Vec<_>>());
    assert_eq!(
        hits(m.command_filter()),
        (0x104..=0x107).collect::<Vec<_>>()
    );
    assert_eq!(hits(m.status_filter()), (0x118..=0x11B).collect::<Vec<_>>());
    assert_eq!(hits(m.block_filter()), (0x100..=0x11F).collect::<Vec<_>>());
    assert_eq!(hits(m.filter(FrameKind::DelayReport)), vec![0x114]);
    // A standard filter never matches an extended frame word (EFF flag in the mask).
    let (fid, mask) = m.sensor_filter();
    assert_ne!((0x108 | 0x8000_0000) & mask, fid & mask);
}

#[test]
fn stamp_unwrap_edges() {
    let wrap_ns = STAMP_WRAP_US * 1000;
    // Sample just before a wrap boundary, received just after it.
    let t = 1_700_000_000_000_000_000i64 / wrap_ns * wrap_ns; // a multiple of the wrap
    let sample = t - 3_000; // 3 µs before the wrap
    let rx = t + 10_000_000; // 10 ms after
    let st = stamp_us(sample);
    assert_eq!(st, (1 << 20) - 3);
    assert_eq!(stamp_delay_ns(st, rx), 10_003_000);
    // Stamp slightly after the reference (clock offset): negative delay, within the guard.
    assert_eq!(stamp_delay_ns(stamp_us(rx + 2_000_000), rx), -2_000_000);
    // Beyond the valid window the answer aliases by one wrap (documented limit).
    let too_old = rx - (STAMP_WRAP_US - STAMP_GUARD_US + 1) * 1000;
    assert_eq!(
        stamp_delay_ns(stamp_us(too_old), rx),
        rx - too_old - wrap_ns
    );
    // Negative times (before the epoch) still map into the 20-bit range.
    assert!(stamp_us(-1) < (1 << 20));
}

#[test]
fn seq_tracker_cases_with_wraparound() {
    let mut t = SeqTracker::new(16);
    assert_eq!(t.observe(250), SeqClass::First);
    assert_eq!(t.observe(251), SeqClass::InOrder);
    assert_eq!(t.observe(251), SeqClass::Duplicate);
    assert_eq!(t.observe(255), SeqClass::Gap { lost: 3 });
    assert_eq!(t.observe(0), SeqClass::InOrder); // wrap 255 -> 0
    assert_eq!(t.observe(253), SeqClass::Late { behind: 3 }); // reordered, across the wrap
    assert_eq!(t.observe(253), SeqClass::Duplicate);
    assert_eq!(t.observe(3), SeqClass::Gap { lost: 2 });
    assert_eq!(t.observe(251), SeqClass::Duplicate); // 8 behind, seen
    assert_eq!(t.observe(252), SeqClass::Late { behind: 7 });
    assert_eq!(
        t.observe(3u8.wrapping_sub(16)),
        SeqClass::Stale { behind: 16 }
    ); // outside window
    assert_eq!(
        t.observe(3u8.wrapping_sub(100)),
        SeqClass::Stale { behind: 100 }
    );
    assert_eq!(t.observe(3 + 127), SeqClass::Gap { lost: 126 }); // largest forward jump
    assert_eq!(
        t.observe(130u8.wrapping_add(128)),
        SeqClass::Stale { behind: 128 }
    ); // half-way: behind
    let c = t.counts();
    assert_eq!(c.in_order, 2);
    assert_eq!(c.gaps, 3);
    assert_eq!(c.lost, 3 + 2 + 126 - 2);
    assert_eq!(c.late, 2);
    assert_eq!(c.duplicate, 3);
    assert_eq!(c.stale, 3);
    assert!(SeqClass::Gap { lost: 1 }.is_new() && !SeqClass::Late { behind: 1 }.is_new());
    t.reset();
    assert_eq!(t.observe(17), SeqClass::First);
    // A window of 1 treats anything behind as stale.
    let mut w = SeqTracker::new(0);
    assert_eq!(w.window(), 1);
    w.observe(5);
    assert_eq!(w.observe(4), SeqClass::Stale { behind: 1 });
}

#[test]
fn sample_assembler_reassembles_and_supersedes() {
    let mut a = SampleAssembler::new();
    assert_eq!(a.push(&sensor(10, 1, 3, 1.5)), Assembly::Partial);
    assert_eq!(a.push(&sensor(10, 1, 3, 9.9)), Assembly::Ignored); // repeat
    assert_eq!(a.push(&sensor(10, 0, 2, 9.9)), Assembly::Ignored); // count disagrees
    assert_eq!(a.push(&sensor(9, 0, 3, 9.9)), Assembly::Ignored); // older sample
    assert_eq!(a.push(&sensor(10, 0, 3, 0.5)), Assembly::Partial);
    let Assembly::Complete(s) = a.push(&sensor(10, 2, 3, 2.5)) else {
        panic!("not complete")
    };
    assert_eq!((s.seq, s.count, s.have), (10, 3, 0b111));
    assert_eq!(&s.values[..3], &[0.5, 1.5, 2.5]);
    // Packet 1 of sample 11 lost: sample 12 supersedes it (ch.7 partial sample).
    assert_eq!(a.push(&sensor(11, 0, 3, 4.0)), Assembly::Partial);
    assert_eq!(a.push(&sensor(11, 2, 3, 6.0)), Assembly::Partial);
    let Assembly::Superseded(old) = a.push(&sensor(12, 2, 3, 7.0)) else {
        panic!("not superseded")
    };
    assert_eq!((old.seq, old.have, old.is_complete()), (11, 0b101, false));
    assert_eq!(a.pending().map(|s| (s.seq, s.have)), Some((12, 0b100)));
    // Hand-built packets that no decoder would produce are ignored, not a panic.
    assert_eq!(a.push(&sensor(12, 9, 12, 1.0)), Assembly::Ignored);
    assert_eq!(a.push(&sensor(12, 0, 0, 1.0)), Assembly::Ignored);
    // Across the counter wrap.
    let mut a = SampleAssembler::new();
    a.push(&sensor(255, 0, 2, 1.0));
    assert!(matches!(a.push(&sensor(0, 0, 2, 1.0)), Assembly::Superseded(s) if s.seq == 255));
    assert!(matches!(a.push(&sensor(1, 0, 1, 1.0)), Assembly::Complete(s) if s.seq == 1));
}

#[test]
fn candump_log_round_trip() {
    let m = map();
    let frames = [
        command(-1.25).encode(&m).unwrap(),
        SyncFrame {
            counter: 3,
            t_us: 0xABCDE,
        }
        .encode(&m)
        .unwrap(),
        SensorFdFrame {
            seq: 1,
            count: 2,
            kind: SampleKind::State,
            t_us: 1,
            values: [1.0, -2.0, 0., 0., 0., 0., 0., 0.],
        }
        .encode(&m)
        .unwrap(),
        command(3.0)
            .encode(&IdMap::new_extended(0x1234_5660).unwrap())
            .unwrap(),
    ];
    let mut w = DumpWriter::new(Vec::new());
    for (i, f) in frames.iter().enumerate() {
        w.write_frame(1_699_999_999_123_456_789 + i as i64 * 1000, "vcan0", f)
            .unwrap();
    }
    w.write_error(
        "vcan1",
        &ErrorReport::new(0x4, [0, 0x10, 0, 0, 0, 0, 0, 0], 5_000_001_000),
    )
    .unwrap();
    let text = String::from_utf8(w.into_inner()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "(1699999999.123456) vcan0 104#07E703300000A0BF");
    assert_eq!(lines[1], "(1699999999.123457) vcan0 100#03DEBC0A");
    assert_eq!(
        lines[2],
        "(1699999999.123458) vcan0 110##4010100100000803F000000C0"
    );
    assert!(
        lines[3].starts_with("(1699999999.123459) vcan0 12345664#"),
        "{}",
        lines[3]
    );
    assert_eq!(lines[4], "(5.000001) vcan1 20000004#0010000000000000");
    let recs = read_log(text.as_bytes()).unwrap();
    assert_eq!(recs.len(), 5);
    for (r, f) in recs.iter().zip(&frames) {
        assert_eq!(r.event, DumpEvent::Frame(*f));
        assert_eq!(r.ifname, "vcan0");
    }
    assert_eq!(
        recs[4].event,
        DumpEvent::Error {
            class: 4,
            data: [0, 0x10, 0, 0, 0, 0, 0, 0]
        }
    );
    assert_eq!(recs[0].t_us, 1_699_999_999_123_456);
    assert!(parse_line("(1.5) vcan0 104#00").is_err());
    assert!(matches!(read_log("\n(1.000000) vcan0 001#00\nnot a \
            line\n".as_bytes()), Err(e) if e.to_string().contains("line 3")));
}

#[test]
fn missing_interface_or_kernel_gives_actionable_no_can_error() {
    // On this host (no AF_CAN) it is NoKernelSupport; on a CAN host NoInterface.
    let e = open("dsmcnope0").unwrap_err();
    assert!(e.is_no_can(), "{e:?}");
    let msg = e.to_string();
    assert!(
        msg.contains("scripts/vm-run") || msg.contains("scripts/vcan-up"),
        "{msg}"
    );
    let any = e.into_anyhow().context("opening the plant's bus");
    assert_eq!(
        dsmc_can::cli::exit_code_of(&any),
        dsmc_can::cli::exit::NO_CAN
    );
}

// ---------------- DBC parity with python cantools ----------------

fn python_cantools(input: &serde_json::Value) -> serde_json::Value {
    const SCRIPT: &str = r#"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
req = json.load(sys.stdin)
out = {"decoded": [], "encoded": []}
for f in req["decode"]:
    m = db.get_message_by_frame_id(f["id"])
    data = bytes.fromhex(f["data"])
    sig = db.decode_message(f["id"], data, decode_choices=False, scaling=True, allow_truncated=True)
    out["decoded"].append({"name": m.name, "is_fd": m.is_fd, "signals": sig})
for e in req["encode"]:
    m = db.get_message_by_name(e["name"])
    data = m.encode(e["signals"], scaling=True, strict=False)
    out["encoded"].append({"id": m.frame_id, "data": data.hex()})
json.dump(out, sys.stdout)
"#;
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
        .expect("python3 must be installed (with cantools) for the DBC parity test");
    // A write error means python died early (e.g. the DBC failed to load): its stderr says why.
    let _ = child
        .stdin
        .take()
        .unwrap()
        .write_all(input.to_string().as_bytes());
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "cantools failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn hex(d: &[u8]) -> String {
    d.iter().map(|b| format!("{b:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// DBC message name and physical signal values of a message, as cantools should see them.
fn expected_signals(msg: &Message) -> (String, serde_json::Map<String, serde_json::Value>) {
    use serde_json::json;
    let mut s = serde_json::Map::new();
    let mut put = |k: &str, v: serde_json::Value| {
        s.insert(k.to_string(), v);
    };
    let name = match msg {
        Message::Sync(f) => {
            put("counter", json!(f.counter));
            put("t_us", json!(f.t_us));
            "SYNC".to_string()
        }
        Message::Command(f) => {
            put("seq", json!(f.seq));
            put("t_us", json!(f.t_us));
            put("sample_ref", json!(f.sample_ref));
            put("u", json!(f64::from(f.u)));
            format!("COMMAND_{}", f.index)
        }
        Message::Sensor(f) => {
            put("seq", json!(f.seq));
            put("t_us", json!(f.t_us));
            put("count", json!(f.count));
            put("kind", json!(f.kind as u8));
            put("value", json!(f64::from(f.value)));
            format!("SENSOR_{}", f.index)
        }
        Message::SensorFd(f) => {
            put("seq", json!(f.seq));
            put("t_us", json!(f.t_us));
            put("count", json!(f.count));
            put("kind", json!(f.kind as u8));
            for i in 0..usize::from(f.count) {
                put(&format!("x{i}"), json!(f64::from(f.values[i])));
            }
            "SENSOR_FD".to_string()
        }
        Message::DelayReport(f) => {
            put("seq", json!(f.seq));
            put("frame", json!(f.frame.offset()));
            put("direction", json!(f.direction as u8));
            put("dropped", json!(u8::from(f.delay_us.is_none())));
            put("frame_seq", json!(f.frame_seq));
            put("delay", json!(f.delay_us.unwrap_or(0)));
            put("drops", json!(f.drops));
            "DELAY_REPORT".to_string()
        }
        Message::Status(f) => {
            put("seq", json!(f.seq));
            put("state", json!(f.state as u8));
            put("faults", json!(f.faults));
            put("rejected", json!(f.rejected));
            put("lost", json!(f.lost));
            let n = ["CONTROLLER", "PLANT", "GATEWAY", "MONITOR"][f.node as usize];
            format!("STATUS_{n}")
        }
    };
    (name, s)
}

fn json_eq(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        // Floats: compare as f32 bit patterns (cantools returns the exact f32 as a double).
        // serde_json's default float parser may be 1 ulp off in f64; every value
        // here is an f32 or an integer below 2^24, so compare as f32 bit patterns.
        (Some(x), Some(y)) => (x as f32).to_bits() == (y as f32).to_bits(),
        _ => a == b,
    }
}

fn random_messages(n: usize) -> Vec<Message> {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[7u8; 32]),
    );
    let strat = message_s();
    let mut v: Vec<Message> = (0..n)
        .map(|_| strat.new_tree(&mut runner).unwrap().current())
        .collect();
    // Make sure every DBC message and edge values appear at least once.
    for i in 0..8u8 {
        v.push(Message::Sensor(SensorFrame {
            seq: 255,
            index: i,
            count: 8,
            kind: SampleKind::Output,
            t_us: (1 << 20) - 1,
            value: -0.0,
        }));
    }
    for j in 0..4u8 {
        v.push(Message::Command(CommandFrame {
            seq: 0,
            index: j,
            sample_ref: 15,
            t_us: 0,
            u: f32::MAX,
        }));
    }
    for c in 1..=8u8 {
        let mut values = [0f32; 8];
        for (i, x) in values.iter_mut().take(usize::from(c)).enumerate() {
            *x = (i as f32 + 1.0) * -1.5e-3;
        }
        v.push(Message::SensorFd(SensorFdFrame {
            seq: c,
            count: c,
            kind: SampleKind::State,
            t_us: 5,
            values,
        }));
    }
    for n in 0..4u8 {
        v.push(Message::Status(Status {
            node: NodeKind::from_index(n).unwrap(),
            seq: 1,
            state: NodeState::FailSafe,
            faults: 0xFFFF,
            rejected: 1,
            lost: 65535,
        }));
    }
    v
}

#[test]
fn dbc_decodes_our_frames_to_the_same_values_and_encodes_frames_we_decode() {
    let m = map();
    let msgs = random_messages(3000);
    let frames: Vec<WireFrame> = msgs.iter().map(|x| x.encode(&m).unwrap()).collect();
    let decode: Vec<_> = frames
        .iter()
        .map(|f| serde_json::json!({"id": f.raw_id(), "data": hex(f.data())}))
        .collect();
    let encode: Vec<_> = msgs
        .iter()
        .map(|x| {
            let (name, sig) = expected_signals(x);
            let mut sig = sig;
            // Signals not carried by a short FD frame are encoded as 0 by cantools.
            if let Message::SensorFd(f) = x {
                for i in usize::from(f.count)..8 {
                    sig.insert(format!("x{i}"), serde_json::json!(0.0));
                }
            }
            serde_json::json!({"name": name, "signals": sig})
        })
        .collect();
    let out = python_cantools(&serde_json::json!({"decode": decode, "encode": encode}));
    let decoded = out["decoded"].as_array().unwrap();
    let encoded = out["encoded"].as_array().unwrap();
    assert_eq!(decoded.len(), msgs.len());
    let mut names = std::collections::BTreeSet::new();
    for ((msg, f), d) in msgs.iter().zip(&frames).zip(decoded) {
        let (name, want) = expected_signals(msg);
        assert_eq!(d["name"], serde_json::json!(name), "{msg:?}");
        assert_eq!(d["is_fd"], serde_json::json!(f.fd), "{name}");
        let got = d["signals"].as_object().unwrap();
        for (k, v) in &want {
            let g = got
                .get(k)
                .unwrap_or_else(|| panic!("{name}: cantools lacks signal {k}"));
            assert!(
                json_eq(g, v),
                "{name}.{k}: cantools {g} vs ours {v} ({msg:?})"
            );
        }
        // Extra signals cantools sees (FD padding) must be zero.
        for (k, g) in got {
            if !want.contains_key(k) {
                assert_eq!(g.as_f64(), Some(0.0), "{name}.{k}");
            }
        }
        names.insert(name);
    }
    assert_eq!(names.len(), 19, "every DBC message exercised: {names:?}");
    // Reverse: frames cantools builds from the signal values decode back to our messages.
    for (msg, e) in msgs.iter().zip(encoded) {
        let id = e["id"].as_u64().unwrap() as u16;
        let mut data = unhex(e["data"].as_str().unwrap());
        if let Message::SensorFd(f) = msg {
            data.truncate(SensorFdFrame::len_for(f.count)); // cantools always builds 48 bytes
        }
        let back =
            Message::decode(sid(id), &data, &m).unwrap_or_else(|err| panic!("{err}: {msg:?}"));
        assert!(same(&back, msg), "{back:?} != {msg:?}");
        assert_eq!(split_id(sid(id)).0, msg.encode(&m).unwrap().raw_id());
    }
}

#[test]
fn random_bytes_decode_like_cantools_where_valid() {
    // Independent check of the bit layout on frames our encoder did not build.
    let m = map();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(42);
    let mut msgs = Vec::new();
    let mut frames = Vec::new();
    while msgs.len() < 2000 {
        let off = [0x00u32, 0x04, 0x05, 0x08, 0x0B, 0x0F, 0x14, 0x18, 0x1A][rng.random_range(0..9)];
        let len = if off == 0 { 4 } else { 8 };
        let mut d = [0u8; 8];
        rng.fill(&mut d[..len]);
        if let Ok(msg) = Message::decode(sid((0x100 + off) as u16), &d[..len], &m) {
            frames.push(serde_json::json!({"id": 0x100 + off, "data": hex(&d[..len])}));
            msgs.push(msg);
        }
    }
    let out = python_cantools(&serde_json::json!({"decode": frames, "encode": []}));
    for (msg, d) in msgs.iter().zip(out["decoded"].as_array().unwrap()) {
        let (name, want) = expected_signals(msg);
        assert_eq!(d["name"], serde_json::json!(name));
        for (k, v) in &want {
            assert!(
                json_eq(&d["signals"][k], v),
                "{name}.{k}: {} vs {v}",
                d["signals"][k]
            );
        }
    }
}
