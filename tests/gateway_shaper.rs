//! Host tests of the gateway's pure core (`daemon::gateway::shaper`): rule
//! precedence, per-frame vs per-sample decisions, FIFO vs reorder, counters,
//! delay reports. Times are synthetic; no sockets.

use std::sync::Arc;

use dsmc_can::can::{
    CommandFrame, DelayReport, Direction, FrameKind, IdMap, NodeKind, NodeState, SampleKind,
    SensorFrame, Status, WireFrame,
};
use dsmc_can::config::daemon::{Direction as RuleDir, GatewayRule, Granularity};
use dsmc_can::daemon::gateway::shaper::{FrameClass, Ingress, Shaper, ShaperConfig, classify};
use dsmc_can::daemon::gateway::stats::{DirCounters, Histogram};
use dsmc_can::net::{DelaySpec, LinkSpec, LossSpec, OrderPolicy, STREAM_SC};
use socketcan::{ExtendedId, Id, StandardId};

const MS: u64 = 1_000_000;
/// Realtime − monotonic of the synthetic clocks.
const OFFSET: i64 = 1_700_000_000_000_000_000;

fn cfg(delay: DelaySpec, loss: LossSpec) -> ShaperConfig {
    ShaperConfig {
        direction: Direction::AtoB,
        default_link: LinkSpec { delay, loss },
        default_key: "network.sc".into(),
        default_stream: "sc".into(),
        rules: Vec::new(),
        seed: 3,
        granularity: Granularity::Frame,
        order: OrderPolicy::FifoPerId,
        ids: IdMap::default(),
        reports: true,
        queue_capacity: 1024,
        late_threshold_ns: MS,
    }
}

fn shaper(c: &ShaperConfig) -> Shaper {
    Shaper::new(c, Arc::new(DirCounters::default())).expect("build shaper")
}

fn std_frame(id: u16, data: &[u8]) -> WireFrame {
    WireFrame::new(Id::Standard(StandardId::new(id).expect("id")), false, data)
}

fn push(sh: &mut Shaper, f: WireFrame, t_mono: u64) -> Ingress {
    sh.ingress(f, t_mono as i64 + OFFSET, t_mono)
}

/// Pops everything, sending "on time", and returns (first data byte, release).
fn drain(sh: &mut Shaper) -> Vec<(u8, u64)> {
    let mut out = Vec::new();
    while let Some(t) = sh.next_release() {
        let r = sh.pop_due(t).expect("due at its release time");
        sh.sent(&r, r.release as i64 + OFFSET);
        out.push((r.item.frame.data[0], r.release));
    }
    out
}

#[test]
fn uniform_delay_reorders_only_without_fifo() {
    let mut c = cfg(
        DelaySpec::Uniform {
            min: 0.0,
            max: 0.05,
        },
        LossSpec::None,
    );
    for (order, want_inversions) in [
        (OrderPolicy::FifoPerId, false),
        (OrderPolicy::AllowReorder, true),
    ] {
        c.order = order;
        let mut sh = shaper(&c);
        for k in 0..60u8 {
            push(
                &mut sh,
                std_frame(0x123, &[k]),
                1000 * MS + u64::from(k) * 2 * MS,
            );
        }
        let got: Vec<u8> = drain(&mut sh).into_iter().map(|x| x.0).collect();
        let inv = got.windows(2).filter(|w| w[0] > w[1]).count();
        assert_eq!(
            inv > 0,
            want_inversions,
            "{order:?}: {inv} inversions in {got:?}"
        );
    }
}

fn rule(id: u32, mask: u32, direction: RuleDir, delay: DelaySpec, loss: LossSpec) -> GatewayRule {
    GatewayRule {
        id,
        mask,
        direction,
        link: LinkSpec { delay, loss },
    }
}

fn constant(ms: f64) -> DelaySpec {
    DelaySpec::Constant { value: ms / 1e3 }
}

fn drop_all() -> LossSpec {
    LossSpec::Pattern {
        pattern: "1".into(),
        repeat: true,
    }
}

fn sensor(seq: u8, index: u8, count: u8) -> WireFrame {
    SensorFrame {
        seq,
        index,
        count,
        kind: SampleKind::State,
        t_us: 0,
        value: 1.5,
    }
    .encode(&IdMap::default())
    .expect("encode")
}

#[test]
fn first_matching_rule_wins_and_rules_keep_to_their_direction() {
    let mut c = cfg(constant(1.0), LossSpec::None);
    c.rules = vec![
        (
            "r0".into(),
            rule(0x120, 0x7FF, RuleDir::AToB, constant(5.0), LossSpec::None),
        ),
        // Overlaps r0 (0x120..0x12F): r0 must win for 0x120.
        (
            "r1".into(),
            rule(0x120, 0x7F0, RuleDir::Both, constant(9.0), LossSpec::None),
        ),
        (
            "r2".into(),
            rule(0x300, 0x7FF, RuleDir::BToA, constant(7.0), drop_all()),
        ),
    ];
    let mut ab = shaper(&c);
    assert_eq!(ab.lanes(), 3, "r2 (b->a only) has no lane a->b");
    assert_eq!(ab.lane_label(ab.lane_of(0x120)), "r0");
    assert_eq!(ab.lane_label(ab.lane_of(0x12F)), "r1");
    assert_eq!(ab.lane_label(ab.lane_of(0x300)), "network.sc");
    assert_eq!(ab.lane_label(ab.lane_of(0x130)), "network.sc");
    let t0 = 1000 * MS;
    let want = [(0x120, 5), (0x12F, 9), (0x300, 1), (0x130, 1)];
    for (id, ms) in want {
        match push(&mut ab, std_frame(id, &[1]), t0) {
            Ingress::Queued { release, .. } => assert_eq!(release, t0 + ms * MS, "ID {id:#x}"),
            other => panic!("ID {id:#x}: {other:?}"),
        }
    }
    c.direction = Direction::BtoA;
    c.default_key = "network.ca".into();
    c.default_stream = "ca".into();
    let mut ba = shaper(&c);
    assert_eq!(ba.lane_label(ba.lane_of(0x120)), "r1", "r0 is a->b only");
    assert_eq!(ba.lane_label(ba.lane_of(0x300)), "r2");
    assert!(matches!(
        push(&mut ba, std_frame(0x300, &[1]), t0),
        Ingress::Dropped { .. }
    ));
    assert!(matches!(
        push(&mut ba, std_frame(0x301, &[1]), t0),
        Ingress::Queued { .. }
    ));
    let lanes = ba.lane_counts();
    assert_eq!(lanes.iter().find(|l| l.0 == "r2").expect("r2").1.dropped, 1);
}

#[test]
fn masks_match_raw_ids_of_both_formats() {
    let mut c = cfg(constant(0.0), LossSpec::None);
    c.rules = vec![(
        "ext".into(),
        rule(
            0x18FF_0000,
            0x1FFF_0000,
            RuleDir::AToB,
            constant(3.0),
            LossSpec::None,
        ),
    )];
    let mut sh = shaper(&c);
    let ext = WireFrame::new(
        Id::Extended(ExtendedId::new(0x18FF_12AB).expect("id")),
        false,
        &[0],
    );
    match push(&mut sh, ext, 0) {
        Ingress::Queued { release, lane } => {
            assert_eq!(release, 3 * MS);
            assert_eq!(sh.lane_label(lane), "ext");
        }
        other => panic!("{other:?}"),
    }
    match push(&mut sh, std_frame(0x7AB, &[0]), 0) {
        Ingress::Queued { release, .. } => assert_eq!(release, 0),
        other => panic!("{other:?}"),
    }
}

/// Fates (lost?) and requested delays of every packet of `samples` 3-packet samples.
fn sample_fates(granularity: Granularity) -> Vec<[(bool, Option<u64>); 3]> {
    let mut c = cfg(
        DelaySpec::Uniform {
            min: 0.0,
            max: 0.02,
        },
        LossSpec::Bernoulli { p: 0.5 },
    );
    c.granularity = granularity;
    let mut sh = shaper(&c);
    let mut out = Vec::new();
    for k in 0..200u32 {
        let t = u64::from(k) * 30 * MS;
        let mut fates = [(false, None); 3];
        for (i, f) in fates.iter_mut().enumerate() {
            *f = match push(&mut sh, sensor(k as u8, i as u8, 3), t + i as u64 * 1000) {
                Ingress::Dropped { .. } => (true, None),
                Ingress::Queued { release, .. } => (false, Some(release - (t + i as u64 * 1000))),
                other => panic!("{other:?}"),
            };
        }
        out.push(fates);
        drain(&mut sh);
    }
    out
}

#[test]
fn per_sample_granularity_drops_and_delays_all_packets_of_a_sample_together() {
    let per_sample = sample_fates(Granularity::Sample);
    for (k, s) in per_sample.iter().enumerate() {
        assert!(s.iter().all(|p| p.0 == s[0].0), "sample {k} split: {s:?}");
        if !s[0].0 {
            // FIFO per ID does not apply across packet IDs: each gets the sample's delay.
            assert!(
                s.iter().all(|p| p.1 == s[0].1),
                "sample {k} packets delayed differently: {s:?}"
            );
        }
    }
    let lost = per_sample.iter().filter(|s| s[0].0).count();
    assert!(
        (70..=130).contains(&lost),
        "{lost} of 200 samples lost with p = 0.5"
    );
    // Control: per frame, some samples are split (P = 3/4 per sample), so the check above can fail.
    let per_frame = sample_fates(Granularity::Frame);
    let split = per_frame
        .iter()
        .filter(|s| !s.iter().all(|p| p.0 == s[0].0))
        .count();
    assert!(split > 100, "only {split} of 200 samples split per frame");
}

#[test]
fn per_sample_groups_commands_by_their_counter_and_ignores_foreign_frames() {
    let mut c = cfg(
        constant(0.0),
        LossSpec::Pattern {
            pattern: "10".into(),
            repeat: true,
        },
    );
    c.granularity = Granularity::Sample;
    let mut sh = shaper(&c);
    let map = IdMap::default();
    let cmd = |seq: u8, index: u8| {
        CommandFrame {
            seq,
            index,
            sample_ref: 0,
            t_us: 0,
            u: 0.5,
        }
        .encode(&map)
        .expect("encode")
    };
    // Decisions: 1st draw lost, 2nd delivered, 3rd lost, ...
    let lost = |i: Ingress| matches!(i, Ingress::Dropped { .. });
    assert!(lost(push(&mut sh, cmd(7, 0), 0)));
    assert!(
        lost(push(&mut sh, cmd(7, 1), 0)),
        "same command counter: same fate"
    );
    assert!(!lost(push(&mut sh, cmd(8, 0), 0)), "new counter: new draw");
    assert!(!lost(push(&mut sh, cmd(8, 1), 0)));
    // A frame outside the protocol is decided on its own (draw 3: lost), and
    // a following packet with counter 8 is a fresh decision (draw 4: delivered).
    assert!(lost(push(&mut sh, std_frame(0x555, &[8]), 0)));
    assert!(!lost(push(&mut sh, cmd(9, 0), 0)));
}

#[test]
fn fifo_is_per_id_other_ids_overtake() {
    let mut c = cfg(constant(0.0), LossSpec::None);
    c.rules = vec![(
        "slow".into(),
        rule(0x100, 0x7FF, RuleDir::AToB, constant(20.0), LossSpec::None),
    )];
    let mut sh = shaper(&c);
    push(&mut sh, std_frame(0x100, &[1]), 0);
    push(&mut sh, std_frame(0x200, &[2]), MS);
    let order: Vec<u8> = drain(&mut sh).into_iter().map(|x| x.0).collect();
    assert_eq!(order, vec![2, 1], "0x200 must not wait for 0x100");
}

#[test]
fn fifo_holds_a_fast_frame_behind_a_slow_one_of_its_id_and_counts_it() {
    let c = cfg(
        DelaySpec::Trace {
            path: None,
            values: Some(vec![0.030, 0.001]),
            unit: Default::default(),
            on_end: Default::default(),
        },
        LossSpec::None,
    );
    let mut sh = shaper(&c);
    let r1 = match push(&mut sh, std_frame(0x123, &[1]), 0) {
        Ingress::Queued { release, .. } => release,
        o => panic!("{o:?}"),
    };
    let r2 = match push(&mut sh, std_frame(0x123, &[2]), 5 * MS) {
        Ingress::Queued { release, .. } => release,
        o => panic!("{o:?}"),
    };
    assert_eq!(
        (r1, r2),
        (30 * MS, 30 * MS),
        "second frame wanted 6 ms, held to 30 ms"
    );
    assert_eq!(sh.counters().snapshot().fifo_held, 1);
    let out = drain(&mut sh);
    assert_eq!(out.iter().map(|x| x.0).collect::<Vec<_>>(), vec![1, 2]);
}

#[test]
fn counters_classify_malformed_foreign_remote_and_overflow() {
    let mut c = cfg(constant(10.0), LossSpec::None);
    c.queue_capacity = 3;
    let mut sh = shaper(&c);
    let map = IdMap::default();
    let mut remote = std_frame(0x321, &[]);
    remote.rtr = true;
    remote.len = 2;
    let status = Status {
        node: NodeKind::Plant,
        seq: 1,
        state: NodeState::Running,
        faults: 0,
        rejected: 0,
        lost: 0,
    }
    .encode(&map)
    .expect("status");
    let frames = [
        sensor(1, 0, 1),              // control
        std_frame(0x108, &[1, 2, 3]), // sensor ID, wrong length: malformed
        std_frame(0x7FF, &[0xAA]),    // foreign
        remote,                       // remote
        status,                       // valid, not control
    ];
    let mut overflows = 0;
    for f in frames {
        if let Ingress::Overflow { .. } = push(&mut sh, f, 0) {
            overflows += 1;
        }
    }
    assert_eq!(overflows, 2, "capacity 3, 5 frames");
    let s = sh.counters().snapshot();
    assert_eq!(
        (
            s.received,
            s.malformed,
            s.foreign,
            s.remote,
            s.dropped_overflow
        ),
        (5, 1, 1, 1, 2)
    );
    assert_eq!(
        classify(&std_frame(0x108, &[1, 2, 3]), &map).clone(),
        FrameClass::Malformed(dsmc_can::can::WireError::Dlc {
            frame: "SENSOR",
            expected: 8,
            got: 3
        })
    );
    // Send the three queued frames, one of them 3 ms late (threshold 1 ms).
    let mut late_frames = 0;
    let mut k = 0;
    while let Some(t) = sh.next_release() {
        let r = sh.pop_due(t).expect("due");
        let lateness = if k == 1 { 3 * MS } else { 0 };
        let sent = sh.sent(&r, (r.release + lateness) as i64 + OFFSET);
        assert_eq!(sent.measured_ns, (10 * MS + lateness) as i64);
        assert_eq!(sent.lateness_ns, lateness as i64);
        late_frames += usize::from(sent.late);
        k += 1;
    }
    let s = sh.counters().snapshot();
    assert_eq!((s.forwarded, s.late, late_frames), (3, 1, 1));
    assert_eq!(sh.delays().count(), 3);
    assert_eq!(sh.delays().max(), Some(13 * MS));
}

#[test]
fn delay_reports_carry_the_measured_delay_and_cumulative_drops() {
    let c = cfg(
        constant(6.4),
        LossSpec::Pattern {
            pattern: "0100".into(),
            repeat: true,
        },
    );
    let mut sh = shaper(&c);
    let mut reports: Vec<DelayReport> = Vec::new();
    for k in 0..4u8 {
        let t = u64::from(k) * 30 * MS;
        match push(&mut sh, sensor(k + 10, 0, 1), t) {
            Ingress::Dropped { report, .. } => reports.push(report.expect("drop report")),
            Ingress::Queued { .. } => {
                let r = sh.pop_due(u64::MAX).expect("queued");
                // Written 123.4 µs after its release: reported delay 6523 µs (rounded).
                let s = sh.sent(&r, (r.release + 123_400) as i64 + OFFSET);
                reports.push(s.report.expect("delay report"));
            }
            o => panic!("{o:?}"),
        }
    }
    let got: Vec<_> = reports
        .iter()
        .map(|r| (r.seq, r.frame_seq, r.delay_us, r.drops))
        .collect();
    assert_eq!(
        got,
        vec![
            (0, 10, Some(6523), 0),
            (1, 11, None, 1),
            (2, 12, Some(6523), 1),
            (3, 13, Some(6523), 1)
        ]
    );
    assert!(
        reports
            .iter()
            .all(|r| r.frame == FrameKind::Sensor(0) && r.direction == Direction::AtoB)
    );
    // Reports encode (delay fits the 24-bit field) and not for non-control frames.
    for r in &reports {
        r.encode(&IdMap::default()).expect("report encodes");
    }
    push(&mut sh, std_frame(0x7FF, &[0]), 200 * MS);
    let r = sh.pop_due(u64::MAX).expect("queued");
    assert_eq!(
        sh.sent(&r, r.release as i64 + OFFSET).report,
        None,
        "foreign frame got a report"
    );
}

#[test]
fn reports_off_means_none() {
    let mut c = cfg(constant(0.0), drop_all());
    c.reports = false;
    let mut sh = shaper(&c);
    match push(&mut sh, sensor(1, 0, 1), 0) {
        Ingress::Dropped { report, .. } => assert_eq!(report, None),
        o => panic!("{o:?}"),
    }
}

#[test]
fn default_lane_draws_the_simulators_stream() {
    // Same seed, same stream name ("sc"): the gateway's a->b decisions equal
    // those of LinkSpec::build as the simulator uses it.
    let spec = LinkSpec {
        delay: DelaySpec::Uniform {
            min: 0.0,
            max: 0.01,
        },
        loss: LossSpec::Bernoulli { p: 0.3 },
    };
    let mut c = cfg(spec.delay.clone(), spec.loss.clone());
    c.seed = 99;
    let mut sh = shaper(&c);
    let mut link = spec.build(99, STREAM_SC, "network.sc").expect("link");
    for k in 0..500u64 {
        let lost = link.loss.next_lost();
        let d = dsmc_can::net::delay_to_ns(link.delay.next_delay().expect("delay")).expect("ns");
        match push(&mut sh, std_frame(0x222, &[0]), k * 100 * MS) {
            Ingress::Dropped { .. } => assert!(lost, "frame {k}"),
            Ingress::Queued { release, .. } => {
                assert!(!lost, "frame {k}");
                assert_eq!(release, k * 100 * MS + d, "frame {k}");
            }
            o => panic!("{o:?}"),
        }
        drain(&mut sh);
    }
}

#[test]
fn exhausted_trace_drops_and_counts() {
    let c = cfg(
        DelaySpec::Trace {
            path: None,
            values: Some(vec![0.001]),
            unit: Default::default(),
            on_end: dsmc_can::net::TraceEnd::Error,
        },
        LossSpec::None,
    );
    let mut sh = shaper(&c);
    assert!(matches!(
        push(&mut sh, sensor(0, 0, 1), 0),
        Ingress::Queued { .. }
    ));
    match push(&mut sh, sensor(1, 0, 1), MS) {
        Ingress::ModelError { report, error, .. } => {
            assert!(error.to_string().contains("exhausted"), "{error}");
            assert_eq!(report.and_then(|r| r.delay_us), None);
        }
        o => panic!("{o:?}"),
    }
    assert_eq!(sh.counters().snapshot().dropped_model_error, 1);
}

#[test]
fn discard_pending_counts_frames_left_at_stop() {
    let mut sh = shaper(&cfg(constant(50.0), LossSpec::None));
    for k in 0..4 {
        push(&mut sh, std_frame(0x100 + k, &[0]), 0);
    }
    assert_eq!(sh.discard_pending(), 4);
    assert_eq!(sh.counters().snapshot().pending_at_stop, 4);
    assert_eq!(sh.next_release(), None);
}

#[test]
fn histogram_quantiles_are_within_one_sub_bucket() {
    // Exact quantiles of a known set versus the log-linear histogram.
    let mut values: Vec<u64> = (0..20_000u64)
        .map(|i| (i * 7919 % 20_000) * 3_517 + 17)
        .collect();
    let mut h = Histogram::new();
    for v in &values {
        h.record(*v);
    }
    values.sort_unstable();
    for q in [0.0, 0.1, 0.5, 0.9, 0.99, 1.0] {
        let exact =
            values[((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1] as f64;
        let got = h.quantile(q).expect("non-empty") as f64;
        assert!(
            (got - exact).abs() <= exact / 64.0 + 1.0,
            "q {q}: {got} vs {exact}"
        );
    }
    assert_eq!(h.min(), Some(values[0]));
    assert_eq!(h.max(), values.last().copied());
    assert_eq!(Histogram::new().quantile(0.5), None);
    // Small values are exact.
    let mut small = Histogram::new();
    for v in [3, 3, 5, 100] {
        small.record(v);
    }
    assert_eq!(
        (
            small.quantile(0.5),
            small.quantile(0.75),
            small.quantile(1.0)
        ),
        (Some(3), Some(5), Some(100))
    );
}

/// A packetized command (`[packetized]`, CAN FD, docs/protocol.md) is a command
/// to the gateway, with its counter; a CAN FD frame on a COMMAND ID that is not
/// a valid packet stays malformed, and so does a classic COMMAND of the wrong
/// length.
#[test]
fn packetized_commands_classify_as_commands() {
    use dsmc_can::can::packet::CommandPacket;
    use dsmc_can::can::{FrameKind, IdMap, WireError};
    let map = IdMap::default();
    let p = CommandPacket::new(42, 0, 3, 0x12345, &[1.0, 0.5, 0.25, 0.125, 0.0]).unwrap();
    let f = p.encode(&map).unwrap();
    assert!(f.fd && f.len > 8);
    assert_eq!(
        classify(&f, &map),
        FrameClass::Control(FrameKind::Command(0), 42)
    );
    let mut bad = f.data().to_vec();
    bad[4] = 0x10; // a reserved bit set
    let forged = dsmc_can::can::WireFrame::new(f.id, true, &bad);
    assert!(matches!(classify(&forged, &map), FrameClass::Malformed(_)));
    assert_eq!(
        classify(&std_frame(0x104, &[1, 2, 3]), &map),
        FrameClass::Malformed(WireError::Dlc {
            frame: "COMMAND",
            expected: 8,
            got: 3
        })
    );
}
