//! Regression reference for the bus engine: long mixed runs with a fixed seed must give the
//! very same event sequence (every event with every field, in order), the same submission
//! results and the same final counters as the engine had before its optimisation.
//!
//! Provenance of the reference hashes and counts below: they are *not* independent values
//! but the output of the engine as it was before its optimisation (commit 5c654f6, main,
//! before branch `busperf`), recorded with this file unchanged: `cargo test --release
//! --test canbus_sequence -- --nocapture --test-threads 1` prints them. A changed hash is a
//! changed behaviour; if it is intended, re-record and say why in the commit.
//!
//! What can be checked against an independent reference is checked too: the last test
//! sends every frame of tests/data/canbus_reference.json (the bit-level ISO 11898-1 encoder
//! of scripts/gen-canbus-references.py, see tests/canbus_model.rs) through the engine and
//! requires its time on the wire, SOF to end of EOF and to the end of the intermission, to
//! be the reference's bit counts times the bit times.
//!
//! The runs mix everything the engine does: classic and CAN FD (with and without BRS, ESI
//! after going passive), 11- and 29-bit IDs, remote frames, priority and FIFO queues of
//! several depths, every recovery mode and bus-off queue policy, one-shot nodes, a bit-error
//! rate and node-local and global bursts, periodic (jittered), sporadic, count-limited and
//! replayed sources with zero, fixed and random payloads, caller submissions (also within
//! the SOF bit, also refused), `restart`, `report_starts` switched on and off, and the four
//! ways to drive the bus (`next_event_time` + `advance_to`, `submit`, `advance_until`, bulk
//! `advance_to`).

use dsmc_can::net::canbus::*;

/// FNV-1a, 64 bit: stable across Rust versions (unlike `DefaultHasher`).
struct Fnv(u64);

impl Fnv {
    fn new() -> Fnv {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn bytes(&mut self, b: &[u8]) {
        for &x in b {
            self.0 = (self.0 ^ u64::from(x)).wrapping_mul(0x0000_0100_0000_01B3);
        }
    }
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.bytes(s.as_bytes());
    }
}

fn hash_id(h: &mut Fnv, id: Id) {
    h.u64(u64::from(id.raw()) | (u64::from(id.is_extended()) << 32));
}

fn hash_frame(h: &mut Fnv, f: &Frame) {
    hash_id(h, f.id());
    h.u64(match f.format() {
        Format::Data => 0,
        Format::Remote => 1,
        Format::Fd { brs } => 2 + u64::from(brs),
    });
    h.u64(u64::from(f.dlc()));
    h.u64(f.len() as u64);
    h.bytes(f.payload());
}

/// Counts per event kind, for a readable failure beside the hash.
#[derive(Debug, Default, PartialEq, Eq)]
struct Tally {
    events: u64,
    start: u64,
    delivered: u64,
    error: u64,
    dropped: u64,
    state: u64,
    /// State events into bus-off.
    bus_off: u64,
    refused: u64,
}

fn hash_event(h: &mut Fnv, n: &mut Tally, e: &Event) {
    n.events += 1;
    h.u64(e.t);
    match e.kind {
        EventKind::Start {
            node,
            tag,
            id,
            attempt,
        } => {
            n.start += 1;
            h.u64(1);
            h.u64(u64::from(node.0));
            h.u64(tag);
            hash_id(h, id);
            h.u64(u64::from(attempt));
        }
        EventKind::Delivered {
            node,
            tag,
            frame,
            queued,
            start,
        } => {
            n.delivered += 1;
            h.u64(2);
            h.u64(u64::from(node.0));
            h.u64(tag);
            hash_frame(h, &frame);
            h.u64(queued);
            h.u64(start);
        }
        EventKind::Error {
            node,
            tag,
            id,
            bit,
            field,
            cause,
        } => {
            n.error += 1;
            h.u64(3);
            h.u64(u64::from(node.0));
            h.u64(tag);
            hash_id(h, id);
            h.u64(u64::from(bit));
            h.str(&format!("{field:?}"));
            h.str(&format!("{cause:?}"));
        }
        EventKind::Dropped {
            node,
            tag,
            id,
            reason,
        } => {
            n.dropped += 1;
            h.u64(4);
            h.u64(u64::from(node.0));
            h.u64(tag);
            hash_id(h, id);
            h.str(&format!("{reason:?}"));
        }
        EventKind::State {
            node,
            state,
            tec,
            rec,
        } => {
            n.state += 1;
            n.bus_off += u64::from(state == ErrorState::BusOff);
            h.u64(5);
            h.u64(u64::from(node.0));
            h.str(&format!("{state:?}"));
            h.u64(u64::from(tec));
            h.u64(u64::from(rec));
        }
    }
}

/// xorshift64*: the test's own random stream (independent of the bus's).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

fn random_frame(r: &mut Rng, fd_bus: bool) -> Frame {
    let ext = r.below(4) == 0;
    let id = if ext {
        Id::Extended((r.next() & 0x1FFF_FFFF) as u32)
    } else {
        // mostly high priority, some collisions with the sources' IDs
        Id::Standard((r.below(0x400)) as u16)
    };
    let mut data = [0u8; 64];
    for b in &mut data {
        *b = r.next() as u8;
    }
    if r.below(3) == 0 {
        // runs of equal bits: many stuff bits
        data[..8].fill(if r.below(2) == 0 { 0 } else { 0xFF });
    }
    match r.below(8) {
        0 => Frame::remote(id, r.below(16) as u8).unwrap(),
        1..=3 if fd_bus => Frame::fd(id, &data[..r.below(65) as usize], r.below(2) == 0).unwrap(),
        _ => Frame::data(id, &data[..r.below(9) as usize]).unwrap(),
    }
}

fn source(id: Id, len: u8, fd: bool, brs: bool, payload: Payload, release: Release) -> SourceSpec {
    SourceSpec {
        id: id.raw(),
        extended: id.is_extended(),
        len,
        fd,
        brs,
        payload,
        release,
        count: None,
    }
}

fn periodic(period_ns: u64, offset_ns: u64, jitter_ns: u64) -> Release {
    Release::Periodic {
        period_ns,
        offset_ns,
        jitter_ns,
    }
}

struct Outcome {
    hash: u64,
    tally: Tally,
}

/// One long run; `fd`: a CAN FD bus (else classic), `length` the length mode.
fn mixed_run(fd: bool, length: LengthMode, seed: u64, until: u64) -> Outcome {
    let mut spec = if fd {
        BusSpec::fd(500_000, 2_000_000)
    } else {
        BusSpec::classic(250_000)
    };
    spec.length = length;
    spec.errors.ber = 4e-6;
    spec.errors.flag_bits = 9;
    spec.errors.bursts = vec![
        // node 1 alone fails for 60 ms: bus-off (restart_ms), queue kept
        Burst {
            from_ns: 300_000_000,
            to_ns: 360_000_000,
            node: Some(1),
        },
        // everybody fails for 2 ms
        Burst {
            from_ns: 700_000_000,
            to_ns: 702_000_000,
            node: None,
        },
        // node 0 (auto recovery) goes bus-off on a busy bus
        Burst {
            from_ns: 1_100_000_000,
            to_ns: 1_180_000_000,
            node: Some(0),
        },
        // node 3 (manual recovery)
        Burst {
            from_ns: 1_500_000_000,
            to_ns: 1_600_000_000,
            node: Some(3),
        },
        // node 2 (one-shot) and node 5 short bursts
        Burst {
            from_ns: 1_900_000_000,
            to_ns: 1_910_000_000,
            node: Some(2),
        },
        Burst {
            from_ns: 2_300_000_000,
            to_ns: 2_300_400_000,
            node: Some(5),
        },
    ];
    let mut bus = Bus::new(&spec, seed).unwrap();
    let node_specs = [
        NodeSpec::default(),
        NodeSpec {
            queue: QueueOrder::Fifo,
            depth: 10,
            recovery: Recovery::RestartMs { ms: 15 },
            on_bus_off: BusOffQueue::Keep,
            ..NodeSpec::default()
        },
        NodeSpec {
            depth: 4,
            one_shot: true,
            ..NodeSpec::default()
        },
        NodeSpec {
            queue: QueueOrder::Fifo,
            depth: 16,
            recovery: Recovery::Manual,
            ..NodeSpec::default()
        },
        NodeSpec {
            depth: 8,
            recovery: Recovery::RestartMs { ms: 40 },
            ..NodeSpec::default()
        },
        NodeSpec {
            queue: QueueOrder::Fifo,
            depth: 3,
            ..NodeSpec::default()
        },
    ];
    let nodes: Vec<NodeId> = node_specs
        .iter()
        .map(|s| bus.add_node(s).unwrap())
        .collect();
    let sid = |v: u32| Id::standard(v).unwrap();
    let xid = |v: u32| Id::extended(v).unwrap();
    let ms = 1_000_000u64;
    let fixed = Payload::Fixed {
        bytes: vec![0x00, 0x00, 0x00, 0xFF, 0xFF, 0x0F, 0xF0, 0xAA, 0x55, 0x01],
    };
    let mut sources = vec![
        (
            0,
            source(
                sid(0x100),
                8,
                false,
                false,
                Payload::Random,
                periodic(2 * ms, 0, 0),
            ),
        ),
        (
            1,
            source(
                sid(0x180),
                6,
                false,
                false,
                Payload::Random,
                periodic(3 * ms, 100_000, 900_000),
            ),
        ),
        (
            2,
            source(
                xid(0x0123_4567),
                8,
                false,
                false,
                fixed.clone(),
                periodic(5 * ms, 7, 0),
            ),
        ),
        (
            3,
            source(
                sid(0x200),
                0,
                false,
                false,
                Payload::Zeros,
                periodic(ms, 3, 0),
            ),
        ),
        (
            4,
            source(
                sid(0x280),
                3,
                false,
                false,
                Payload::Random,
                Release::Sporadic {
                    min_gap_ns: 500_000,
                    mean_extra_ns: 1_500_000,
                    offset_ns: 11,
                },
            ),
        ),
        (
            5,
            source(
                xid(0x1FFF_0000),
                8,
                false,
                false,
                Payload::Random,
                Release::Sporadic {
                    min_gap_ns: 2 * ms,
                    mean_extra_ns: 0,
                    offset_ns: 0,
                },
            ),
        ),
        (
            0,
            source(
                sid(0x300),
                8,
                false,
                false,
                Payload::Zeros,
                periodic(4 * ms, 2 * ms, 0),
            ),
        ),
        (
            1,
            SourceSpec {
                count: Some(700),
                ..source(
                    sid(0x020),
                    2,
                    false,
                    false,
                    Payload::Random,
                    periodic(ms, 500, 0),
                )
            },
        ),
    ];
    if fd {
        sources.push((
            2,
            source(
                sid(0x0F0),
                64,
                true,
                true,
                Payload::Random,
                periodic(3 * ms, 0, 200_000),
            ),
        ));
        sources.push((
            4,
            source(
                xid(0x0ABC_DEF0),
                12,
                true,
                false,
                fixed.clone(),
                periodic(7 * ms, 1_000, 0),
            ),
        ));
        sources.push((
            0,
            source(
                sid(0x0F8),
                20,
                true,
                true,
                Payload::Zeros,
                periodic(6 * ms, 0, 0),
            ),
        ));
    }
    for (n, s) in &sources {
        bus.add_source(nodes[*n], s).unwrap();
    }
    // a replayed log: standard, extended, remote (and FD on an FD bus) frames
    let mut log = vec![
        TimedFrame {
            t_ns: 0,
            frame: Frame::data(sid(0x3F0), &[1, 2, 3]).unwrap(),
        },
        TimedFrame {
            t_ns: 250_000,
            frame: Frame::remote(sid(0x3F1), 4).unwrap(),
        },
        TimedFrame {
            t_ns: 250_000,
            frame: Frame::data(xid(0x00FF_00FF), &[0xFF; 8]).unwrap(),
        },
        TimedFrame {
            t_ns: 1_300_000,
            frame: Frame::remote(xid(0x0000_0001), 0).unwrap(),
        },
    ];
    if fd {
        log.push(TimedFrame {
            t_ns: 2_000_000,
            frame: Frame::fd(sid(0x3F2), &[0x33; 48], true).unwrap(),
        });
    }
    bus.add_replay(nodes[5], log, 1_234_567, Some(9 * ms))
        .unwrap();

    let mut h = Fnv::new();
    let mut tally = Tally::default();
    let mut r = Rng(seed ^ 0x9E37_79B9_7F4A_7C15);
    let mut phase = 0u64;
    let mut restarted = false;
    while bus.now() < until {
        // switch Start reports every 200 ms of bus time
        let starts = (bus.now() / (200 * ms)) % 2 == 1;
        bus.report_starts(starts);
        if !restarted && bus.now() > 1_700 * ms {
            bus.restart(bus.now(), nodes[3]).unwrap();
            restarted = true;
        }
        phase += 1;
        match phase % 4 {
            0 => {
                // event by event for a while, with submissions in between
                for _ in 0..200 {
                    let Some(t) = bus.next_event_time() else {
                        break;
                    };
                    bus.advance_to(t);
                    if r.below(16) == 0 {
                        let n = nodes[r.below(6) as usize];
                        let f = random_frame(&mut r, fd);
                        // at t, or within the next few µs (inside an SOF bit sometimes)
                        let at = t + r.below(3) * r.below(2_500);
                        let res = bus.submit(at, n, f, r.next() >> 1);
                        h.str(&format!("{res:?}"));
                        tally.refused += u64::from(res.is_err());
                    }
                    for e in bus.events() {
                        hash_event(&mut h, &mut tally, &e);
                    }
                }
            }
            1 => {
                // a burst of caller frames at one instant, then bulk
                let t = bus.now() + r.below(3 * ms);
                for _ in 0..r.below(6) {
                    let n = nodes[r.below(6) as usize];
                    let f = random_frame(&mut r, fd);
                    let res = bus.submit(t, n, f, r.next() >> 1);
                    h.str(&format!("{res:?}"));
                    tally.refused += u64::from(res.is_err());
                }
                bus.advance_to(t + r.below(5 * ms));
                for e in bus.events() {
                    hash_event(&mut h, &mut tally, &e);
                }
            }
            2 => {
                // run until the first caller frame's event, as a simulator would
                let stop = bus.advance_until(bus.now() + 20 * ms, |e| match e.kind {
                    EventKind::Delivered { tag, .. }
                    | EventKind::Dropped { tag, .. }
                    | EventKind::Error { tag, .. }
                    | EventKind::Start { tag, .. } => traffic_source(tag).is_none(),
                    EventKind::State { .. } => false,
                });
                h.str(&format!("{stop:?}"));
                for e in bus.events() {
                    hash_event(&mut h, &mut tally, &e);
                }
            }
            _ => {
                // events popped one by one
                bus.advance_to(bus.now() + r.below(ms));
                while let Some(e) = bus.pop_event() {
                    hash_event(&mut h, &mut tally, &e);
                }
            }
        }
        h.u64(bus.now());
    }
    let s = bus.stats();
    for v in [
        s.frames,
        s.error_frames,
        s.busy_ns,
        s.error_ns,
        s.collisions,
    ] {
        h.u64(v);
    }
    for &n in &nodes {
        let st = bus.node_stats(n).unwrap();
        for v in [
            st.queued,
            st.sent,
            st.tx_errors,
            st.rx_errors,
            st.queue_full,
            st.bus_off_drops,
            st.one_shot_drops,
            st.bus_offs,
        ] {
            h.u64(v);
        }
        let c = bus.counters(n).unwrap();
        h.u64(u64::from(c.tec));
        h.u64(u64::from(c.rec));
        h.str(&format!("{:?}", bus.state(n).unwrap()));
        h.u64(bus.queue_len(n).unwrap() as u64);
    }
    println!(
        "fd={fd} {length:?} seed={seed}: hash 0x{:016x} {tally:?}",
        h.0
    );
    Outcome { hash: h.0, tally }
}

fn check(o: Outcome, hash: u64, tally: Tally) {
    assert_eq!(o.tally, tally, "event counts changed");
    assert_eq!(o.hash, hash, "same counts, but the event sequence changed");
}

/// Every run covers what it should: errors, bus-offs and recoveries, drops, Start events.
fn covers(t: &Tally) {
    assert!(t.delivered > 5_000 && t.start > 2_000, "{t:?}");
    assert!(t.error > 100 && t.dropped > 100 && t.state > 10, "{t:?}");
    // the bursts take nodes 0, 1 and 3 off the bus
    assert!(t.bus_off >= 3 && t.refused > 10, "{t:?}");
}

#[test]
fn fd_bus_exact_lengths_give_the_recorded_sequence() {
    let o = mixed_run(true, LengthMode::Exact, 7, 3_000_000_000);
    covers(&o.tally);
    check(
        o,
        0x3001_c1b4_8343_a554,
        Tally {
            events: 22644,
            start: 6601,
            delivered: 13561,
            error: 364,
            dropped: 2068,
            state: 50,
            bus_off: 8,
            refused: 203,
        },
    );
}

#[test]
fn classic_bus_exact_lengths_give_the_recorded_sequence() {
    let o = mixed_run(false, LengthMode::Exact, 11, 3_000_000_000);
    covers(&o.tally);
    check(
        o,
        0x6878_b25a_1b91_86ae,
        Tally {
            events: 17131,
            start: 4064,
            delivered: 8457,
            error: 215,
            dropped: 4367,
            state: 28,
            bus_off: 5,
            refused: 351,
        },
    );
}

#[test]
fn worst_case_and_unstuffed_lengths_give_the_recorded_sequence() {
    let o = mixed_run(true, LengthMode::WorstCase, 3, 1_500_000_000);
    check(
        o,
        0x85d7_93b8_5ce0_9c77,
        Tally {
            events: 11479,
            start: 3092,
            delivered: 6321,
            error: 244,
            dropped: 1790,
            state: 32,
            bus_off: 6,
            refused: 209,
        },
    );
    let o = mixed_run(false, LengthMode::NoStuffing, 5, 1_500_000_000);
    check(
        o,
        0x7607_8437_067f_1e54,
        Tally {
            events: 9256,
            start: 2228,
            delivered: 4614,
            error: 147,
            dropped: 2249,
            state: 18,
            bus_off: 3,
            refused: 193,
        },
    );
}

// ---------------------------------------------------------------- independent reference

fn reference() -> serde_json::Value {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/canbus_reference.json"
    );
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn num(v: &serde_json::Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not an integer: {v}"))
}

fn reference_frame(v: &serde_json::Value) -> Frame {
    let id = Id::new(num(&v["id"]) as u32, v["extended"].as_bool().unwrap()).unwrap();
    let hex = v["data"].as_str().unwrap();
    let data: Vec<u8> = (0..hex.len() / 2)
        .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
        .collect();
    match v["format"].as_str().unwrap() {
        "data" => Frame::data(id, &data).unwrap(),
        "remote" => Frame::remote(id, num(&v["dlc"]) as u8).unwrap(),
        "fd" => Frame::fd(id, &data, v["brs"].as_bool().unwrap()).unwrap(),
        f => panic!("format {f}"),
    }
}

/// Each frame alone on an idle bus, sent by an error-active node: SOF at the submission,
/// EOF ends after (nominal − 3) nominal and `data` data bits, the bus is idle 3 bits later.
fn wire_times(length: LengthMode, frames: &[(Frame, u64, u64)]) {
    // 500 kbit/s and 2 Mbit/s: 2000 and 500 ns per bit, no rounding
    let mut spec = BusSpec::fd(500_000, 2_000_000);
    spec.length = length;
    let mut bus = Bus::new(&spec, 1).unwrap();
    let tx = bus.add_node(&NodeSpec::default()).unwrap();
    bus.add_node(&NodeSpec::default()).unwrap();
    for (i, &(f, nominal, data)) in frames.iter().enumerate() {
        let t0 = bus.now() + 1_000 + 7 * (i as u64 % 13);
        bus.submit(t0, tx, f, i as u64).unwrap();
        let want_eof = t0 + 2_000 * (nominal - 3) + 500 * data;
        let mut seen = None;
        while let Some(t) = bus.next_event_time() {
            bus.advance_to(t);
            for e in bus.events() {
                match e.kind {
                    EventKind::Delivered {
                        tag, start, frame, ..
                    } if tag == i as u64 => {
                        assert_eq!(frame, f);
                        seen = Some((start, e.t));
                    }
                    k => panic!("{f:?}: unexpected event {k:?}"),
                }
            }
        }
        assert_eq!(seen, Some((t0, want_eof)), "{f:?} ({length:?})");
        assert!(bus.is_idle());
        assert_eq!(bus.now(), want_eof + 3 * 2_000, "{f:?}: intermission");
    }
}

#[test]
fn reference_frames_take_their_reference_time_on_the_wire() {
    let r = reference();
    let vectors = r["frames"].as_array().unwrap();
    // exact lengths: every vector of an error-active transmitter (ESI dominant)
    let exact: Vec<(Frame, u64, u64)> = vectors
        .iter()
        .filter(|v| !v["esi"].as_bool().unwrap())
        .map(|v| {
            let b = &v["bits"];
            (reference_frame(v), num(&b["nominal"]), num(&b["data"]))
        })
        .collect();
    assert!(exact.len() > 1500, "{} vectors", exact.len());
    wire_times(LengthMode::Exact, &exact);
    // worst-case and unstuffed lengths: classic frames (all bits nominal)
    let classic = |key: &str| -> Vec<(Frame, u64, u64)> {
        vectors
            .iter()
            .filter(|v| v["format"] != "fd")
            .map(|v| (reference_frame(v), num(&v["worst"][key]), 0))
            .collect()
    };
    wire_times(LengthMode::WorstCase, &classic("total"));
    wire_times(LengthMode::NoStuffing, &classic("unstuffed"));
}
