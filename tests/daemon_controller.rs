//! Host tests of the controller's logic (`ControllerCore`), no sockets:
//! τsc measurement from stamps / reports / SYNC, α(k) every period,
//! duplicate / out-of-order / late packets never acted on twice, loss
//! deadlines, the fail-safe state machine and its recovery, ch.7 per-packet
//! hold, rejection counters. Frames go through the real wire codec.

use dsmc_can::can::{
    CommandFrame, DelayReport, Direction, FrameKind, IdMap, Message, SampleKind, SensorFrame,
    SyncFrame, WireFrame, stamp_us,
};
use dsmc_can::config::LoopConfig;
use dsmc_can::control::law::{LawContext, Observation};
use dsmc_can::daemon::controller::{ControllerCore, CtlMode, Step, StepKind, TauSource};
use dsmc_can::daemon::reject::RejectCounts;

#[path = "support/loop_toml.rs"]
mod loop_toml;

const H_NS: i64 = 30_000_000;
/// Sample 0 instant: a whole second, so µs stamps are exact.
const T0: i64 = 1_765_000_000_000_000_000;

/// The DC motor loop; `extra` names the law (see [`bart`]) and what else differs.
fn cfg(extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(extra);
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("test config: {e}"))
}

fn bart() -> String {
    "[law]\nkind = \"bartoszewicz\"\npsi = 1500.0\n".into()
}

fn t_k(k: i64) -> i64 {
    T0 + k * H_NS
}

/// Sensor packets of sample k (both components) through the codec.
fn packets(k: u64, x: [f32; 2]) -> Vec<Message> {
    packets_stamped(k as u8, t_k(k as i64), x)
}

/// Sensor packets with this counter and stamp (a restarted sensor, a replay).
fn packets_stamped(seq: u8, stamp_ns: i64, x: [f32; 2]) -> Vec<Message> {
    let map = IdMap::default();
    (0..2u8)
        .map(|i| {
            let f = SensorFrame {
                seq,
                index: i,
                count: 2,
                kind: SampleKind::State,
                t_us: stamp_us(stamp_ns),
                value: x[i as usize],
            }
            .encode(&map)
            .expect("encode");
            Message::decode_frame(&f, &map).expect("decode")
        })
        .collect()
}

/// The 20-bit µs stamp wraps every 2^20 µs.
const WRAP_NS: i64 = (1 << 20) * 1000;

struct Harness {
    c: ControllerCore,
    rej: RejectCounts,
}

impl Harness {
    fn new(extra: &str) -> Self {
        Harness {
            c: ControllerCore::new(&cfg(extra), None).expect("controller"),
            rej: RejectCounts::default(),
        }
    }
    /// Deliver a message at rx (after the deadlines due by then), collecting steps.
    fn deliver(&mut self, m: &Message, rx: i64) -> Vec<Step> {
        let mut out = Vec::new();
        while let Some(s) = self.c.poll_deadline(rx) {
            out.push(s);
        }
        out.extend(
            self.c
                .on_message(m, rx, &mut self.rej)
                .into_iter()
                .flatten(),
        );
        out
    }
    fn sample(&mut self, k: u64, x: [f32; 2], delay_ns: i64) -> Vec<Step> {
        let mut out = Vec::new();
        for (i, p) in packets(k, x).iter().enumerate() {
            out.extend(self.deliver(p, t_k(k as i64) + delay_ns + i as i64 * 1000));
        }
        out
    }
    /// Both packets with this counter and stamp, received at rx and rx + 1 µs.
    fn stamped(&mut self, seq: u8, stamp_ns: i64, rx: i64) -> Vec<Step> {
        let mut out = Vec::new();
        for (i, p) in packets_stamped(seq, stamp_ns, [0.3, 0.3])
            .iter()
            .enumerate()
        {
            out.extend(self.deliver(p, rx + i as i64 * 1000));
        }
        out
    }
    fn until(&mut self, t: i64) -> Vec<Step> {
        let mut out = Vec::new();
        while let Some(s) = self.c.poll_deadline(t) {
            out.push(s);
        }
        out
    }
}

#[test]
fn tau_sc_is_measured_from_stamps_and_alpha_follows_it_every_period() {
    let mut h = Harness::new(&bart());
    let delays_us = [1200i64, 4000, 6400, 9000, 2500];
    for (k, d) in delays_us.iter().enumerate() {
        let steps = h.sample(k as u64, [0.1, 0.2], d * 1000);
        assert_eq!(steps.len(), 1, "one step per sample: {steps:?}");
        let s = &steps[0];
        assert_eq!(s.k, k as u64);
        assert_eq!(s.kind, StepKind::Sample);
        assert_eq!(s.tau_source, TauSource::Timestamp);
        // the completing packet arrived 1 µs after the first
        let tau = (d + 1) as f64 * 1e-6;
        assert!(
            (s.tau_sc - tau).abs() < 1e-12,
            "k {k}: {} vs {tau}",
            s.tau_sc
        );
        let tp = tau / 0.03;
        assert!(
            (s.alpha - tp / (1.0 + tp)).abs() < 1e-12,
            "alpha(k) = tau'/(tau'+1) (3.10)"
        );
    }
}

#[test]
fn command_equals_the_simulators_law_on_the_same_observation() {
    // Reference tracking: the law sees x - x_ref r and u gets u_ref r added,
    // as the simulator does (closedloop::TrackingLaw).
    let c = cfg(&format!(
        "{}[reference]\nkind = \"step\"\nvalue = 1.0\n",
        bart()
    ));
    let design = dsmc_can::closedloop::Design::new(&c).expect("design");
    let ctx: LawContext = design.law_context();
    let mut law = c.law.build(&ctx).expect("law");
    let mut h = Harness {
        c: ControllerCore::new(&c, None).expect("controller"),
        rej: RejectCounts::default(),
    };
    let xs = [[0.0f32, 0.0], [5.0, 0.1], [3.0, 0.4], [1.0, 0.8]];
    for (k, x) in xs.iter().enumerate() {
        let st = h.sample(k as u64, *x, 2_000_000);
        let tau = 0.002001;
        let e: Vec<f64> = (0..2).map(|i| f64::from(x[i]) - design.x_ref[i]).collect();
        let want = law
            .step(&Observation {
                k: k as u64,
                x: &e,
                u_prev: None,
                tau_sc: tau,
                tau_ca: 0.0,
                lost: &[false],
            })
            .expect("law");
        assert!(
            (st[0].u - (want.u + design.u_ref)).abs() < 1e-9 * (1.0 + want.u.abs()),
            "k {k}: {} vs {}",
            st[0].u,
            want.u
        );
        assert!((st[0].s - want.s).abs() < 1e-9 * (1.0 + want.s.abs()));
    }
}

#[test]
fn duplicate_out_of_order_and_late_packets_are_counted_and_never_acted_on_twice() {
    let mut h = Harness::new(&bart());
    assert_eq!(h.sample(0, [0.1, 0.1], 1_000_000).len(), 1);
    // the same two packets again: duplicates, no step
    assert!(h.sample(0, [0.1, 0.1], 2_000_000).is_empty());
    assert_eq!(h.c.stats().packets_duplicate, 2);
    assert_eq!(h.sample(1, [0.1, 0.1], 1_000_000).len(), 1);
    // sample 3 before sample 2: 3 acted on; 2 arrives after its deadline (t2 + h = t3)
    let s3 = h.sample(3, [0.2, 0.2], 1_000_000);
    let kinds: Vec<(u64, StepKind)> = s3.iter().map(|s| (s.k, s.kind)).collect();
    assert_eq!(
        kinds,
        vec![(2, StepKind::Lost), (3, StepKind::Sample)],
        "deadline of 2 fires first"
    );
    assert!(
        h.sample(2, [9.0, 9.0], 2 * H_NS).is_empty(),
        "sample 2 came too late: never acted on"
    );
    let st = h.c.stats();
    assert_eq!(st.packets_out_of_order, 2, "{st:?}");
    assert_eq!((st.samples_complete, st.samples_lost), (3, 1));
    assert_eq!(h.c.seq_counts().duplicate, 2);
}

#[test]
fn fail_safe_after_the_configured_periods_then_recovery_with_a_restarted_sensor() {
    let mut h = Harness::new(&format!(
        "{}[controller]\nfailsafe_periods = 2\nsafe_command = \"zero\"\n",
        bart()
    ));
    for k in 0..3 {
        h.sample(k, [1.0, 0.5], 1_000_000);
    }
    assert_eq!(h.c.mode(), CtlMode::Running);
    // the sensor stops: k = 3 lost at t3 + h, k = 4 lost -> fail-safe
    let steps = h.until(t_k(6) + 1);
    let kinds: Vec<(u64, StepKind, CtlMode)> =
        steps.iter().map(|s| (s.k, s.kind, s.mode)).collect();
    assert_eq!(
        kinds,
        vec![
            (3, StepKind::Lost, CtlMode::Running),
            (4, StepKind::FailSafe, CtlMode::FailSafe),
            (5, StepKind::FailSafe, CtlMode::FailSafe)
        ]
    );
    assert_ne!(
        steps[0].u, 0.0,
        "one lost period: the law steps on the held sample"
    );
    assert_eq!(steps[1].u, 0.0);
    assert_eq!(h.c.mode(), CtlMode::FailSafe);
    // a restarted plant counts from 0 on its own time grid (phase 7 ms): its
    // first sample is held (one sample could be a replay), the second resumes
    let t_new = t_k(9) + 7_000_000;
    let out = h.stamped(0, t_new, t_new + 1_500_000);
    assert!(
        out.iter().all(|s| s.kind == StepKind::FailSafe),
        "the first sample alone does not resume: {out:?}"
    );
    assert_eq!(h.c.mode(), CtlMode::FailSafe);
    assert_eq!(h.c.stats().packets_unconfirmed, 2);
    let out = h.stamped(1, t_new + H_NS, t_new + H_NS + 1_500_000);
    let last = out.last().expect("a step");
    assert_eq!(
        (last.kind, last.mode),
        (StepKind::Sample, CtlMode::Running),
        "{out:?}"
    );
    assert!(
        out[..out.len() - 1]
            .iter()
            .all(|s| s.kind == StepKind::FailSafe)
    );
    assert_eq!(h.c.stats().recoveries, 1);
    assert_eq!(h.c.stats().failsafe_entries, 1);
    assert_eq!(
        h.c.stats().packets_unconfirmed,
        2,
        "the confirming sample is used"
    );
    // and the loop continues on the new grid
    let next = last.k + 1;
    let t = t_new + 2 * H_NS;
    let out = h.stamped(2, t, t + 1_000_000);
    assert_eq!(
        out.iter().map(|s| (s.k, s.kind)).collect::<Vec<_>>(),
        vec![(next, StepKind::Sample)]
    );
}

#[test]
fn safe_command_hold_repeats_the_last_command() {
    let mut h = Harness::new(&format!(
        "{}[controller]\nfailsafe_periods = 1\nsafe_command = \"hold\"\n",
        bart()
    ));
    let u = h.sample(0, [2.0, 0.5], 1_000_000)[0].u;
    let steps = h.until(t_k(3));
    assert!(
        steps
            .iter()
            .all(|s| s.kind == StepKind::FailSafe && s.u == u),
        "{steps:?}"
    );
    assert_eq!(h.c.safe_u(), u);
}

#[test]
fn stale_leftovers_do_not_start_the_loop() {
    let mut h = Harness::new(&bart());
    // a packet 40 ms old (> h) at start-up is a leftover, not a fresh sample
    let p = packets(5, [1.0, 1.0]);
    assert!(h.deliver(&p[0], t_k(5) + 40_000_000).is_empty());
    assert_eq!(h.c.mode(), CtlMode::Init);
    assert_eq!(h.c.stats().packets_late, 1);
    assert!(
        h.until(t_k(100)).is_empty(),
        "no deadlines before the first sample"
    );
}

#[test]
fn multi_packet_law_holds_the_missing_packet_at_the_deadline() {
    let mut h = Harness::new(
        "[law]\nkind = \"multi-packet\"\npsi = 1500.0\npackets = [1, 1]\n[network]\npackets = 2\n",
    );
    h.sample(0, [1.0, 0.5], 1_000_000);
    // only component 1 of sample 1 arrives
    let p = packets(1, [7.0, 0.6]);
    assert!(h.deliver(&p[1], t_k(1) + 1_000_000).is_empty());
    let st = h.until(t_k(2));
    assert_eq!(st.len(), 1);
    assert_eq!(
        (st[0].k, st[0].kind, st[0].lost_packets),
        (1, StepKind::Partial, 1)
    );
    assert!(
        (st[0].tau_sc - 0.001).abs() < 1e-12,
        "tau from the packet that did arrive"
    );
    // packet 0 arriving now is late and ignored
    assert!(h.deliver(&p[0], t_k(2) + 2_000).is_empty());
    assert_eq!(h.c.stats().packets_late, 1);
    assert_eq!(h.c.stats().samples_partial, 1);
}

#[test]
fn gateway_report_and_sync_delay_sources() {
    let map = IdMap::default();
    let report = |seq: u8, us: u32| {
        let f = DelayReport {
            seq: 0,
            frame: FrameKind::Sensor(1),
            direction: Direction::AtoB,
            frame_seq: seq,
            delay_us: Some(us),
            drops: 0,
        }
        .encode(&map)
        .expect("e");
        Message::decode_frame(&f, &map).expect("d")
    };
    let mut h = Harness::new(&format!(
        "{}[controller]\ndelay_source = \"gateway-report\"\n",
        bart()
    ));
    // no report yet: timestamp fallback, counted
    let s = h.sample(0, [0.0, 0.0], 3_000_000);
    assert_eq!(s[0].tau_source, TauSource::Timestamp);
    assert_eq!(h.c.stats().delay_fallback, 1);
    h.deliver(&report(1, 5000), t_k(1) + 500_000);
    let s = h.sample(1, [0.0, 0.0], 3_000_000);
    assert_eq!((s[0].tau_source, s[0].tau_sc), (TauSource::Report, 0.005));
    let s = h.sample(2, [0.0, 0.0], 3_000_000);
    assert_eq!(
        (s[0].tau_source, s[0].tau_sc),
        (TauSource::ReportLatest, 0.005)
    );
    // a report on commands sets the tau_ca given to the law
    let f = DelayReport {
        seq: 1,
        frame: FrameKind::Command(0),
        direction: Direction::BtoA,
        frame_seq: 0,
        delay_us: Some(2500),
        drops: 0,
    }
    .encode(&map)
    .expect("e");
    h.deliver(
        &Message::decode_frame(&f, &map).expect("d"),
        t_k(2) + 4_000_000,
    );
    assert_eq!(h.c.tau_ca(), 0.0025);

    let mut h = Harness::new(&format!(
        "{}[controller]\ndelay_source = \"sync\"\n",
        bart()
    ));
    for k in 0..3i64 {
        let sync = SyncFrame {
            counter: k as u8,
            t_us: 0,
        }
        .encode(&map)
        .expect("e");
        h.deliver(
            &Message::decode_frame(&sync, &map).expect("d"),
            t_k(k) - 200_000,
        );
        let s = h.sample(k as u64, [0.0, 0.0], 1_000_000);
        assert_eq!(s[0].tau_source, TauSource::Sync);
        assert!((s[0].tau_sc - 0.001201).abs() < 1e-12, "{}", s[0].tau_sc);
    }
}

#[test]
fn malformed_and_unexpected_frames_are_counted_by_kind() {
    let map = IdMap::default();
    let mut rej = RejectCounts::default();
    let id = map.id(FrameKind::Sensor(0));
    let bad = [
        WireFrame::new(id, false, &[1, 2, 3]), // DLC
        WireFrame::new(id, false, &[0, 0, 0, 0x10, 0, 0, 0xC0, 0x7F]), // NaN
        WireFrame::new(map.id(FrameKind::SensorFd), false, &[0; 8]), // classic where FD
        WireFrame::new(socketcan_id(map.base() + 0x1F), false, &[0; 8]), // reserved offset
    ];
    for f in &bad {
        if let Err(e) = Message::decode_frame(f, &map) {
            rej.record(&e);
        } else {
            panic!("{f:?} decoded");
        }
    }
    assert_eq!(
        (rej.dlc, rej.not_finite, rej.format, rej.unknown_id),
        (1, 1, 1, 1),
        "{rej:?}"
    );
    // valid frames of the wrong shape or from another controller
    let mut c = ControllerCore::new(&cfg(&bart()), None).expect("c");
    let cmd = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 1.0,
    };
    c.on_message(&Message::Command(cmd), T0, &mut rej);
    let three = SensorFrame {
        seq: 0,
        index: 0,
        count: 3,
        kind: SampleKind::State,
        t_us: stamp_us(T0),
        value: 1.0,
    };
    assert!(
        c.on_message(&Message::Sensor(three), T0, &mut rej)
            .iter()
            .all(Option::is_none)
    );
    assert_eq!(rej.unexpected, 2);
    assert_eq!(rej.total(), 6);
    assert_eq!(
        c.mode(),
        CtlMode::Init,
        "rejected frames do not start the loop"
    );
}

fn socketcan_id(raw: u32) -> socketcan::Id {
    socketcan::Id::Standard(socketcan::StandardId::new(raw as u16).expect("std id"))
}

#[test]
fn time_triggered_mode_steps_on_ticks_only() {
    let mut h = Harness::new(&format!("{}[controller]\ntime_triggered = true\n", bart()));
    assert!(
        h.sample(0, [1.0, 0.0], 1_000_000).is_empty(),
        "no step on arrival"
    );
    let s = h.c.on_tick(t_k(0) + 10_000_000).expect("tick step");
    assert_eq!((s.k, s.kind), (0, StepKind::Sample));
    let s = h.c.on_tick(t_k(1) + 10_000_000).expect("tick step");
    assert_eq!((s.k, s.kind), (1, StepKind::Lost));
}

#[test]
fn can_fd_samples_arrive_whole_and_classic_packets_are_unexpected_then() {
    use dsmc_can::can::SensorFdFrame;
    let mut h = Harness::new(&format!("{}[can]\nfd = true\n", bart()));
    let map = IdMap::default();
    let mut values = [0f32; 8];
    values[0] = 0.5;
    values[1] = 0.25;
    let f = SensorFdFrame {
        seq: 3,
        count: 2,
        kind: SampleKind::State,
        t_us: stamp_us(t_k(3)),
        values,
    }
    .encode(&map)
    .expect("e");
    let m = Message::decode_frame(&f, &map).expect("d");
    let st = h.deliver(&m, t_k(3) + 2_500_000);
    assert_eq!(st.len(), 1);
    assert_eq!(
        (st[0].k, st[0].kind, st[0].lost_packets),
        (3, StepKind::Sample, 0)
    );
    assert!((st[0].tau_sc - 0.0025).abs() < 1e-12);
    // a classic packet on an FD loop is counted, not used
    let p = packets(4, [1.0, 1.0]);
    assert!(h.deliver(&p[0], t_k(4) + 1_000_000).is_empty());
    assert_eq!(h.rej.unexpected, 1);
}

#[test]
fn samples_returning_on_the_same_grid_keep_their_period_number() {
    let mut h = Harness::new(&bart());
    for k in 0..3 {
        h.sample(k, [0.5, 0.5], 1_000_000);
    }
    // silence: lost, then fail-safe up to k = 9
    let st = h.until(t_k(10) + 1);
    assert_eq!(
        st.last().map(|s| (s.k, s.kind)),
        Some((9, StepKind::FailSafe))
    );
    // the same sensor (same grid and counter) is back with sample 12: held,
    // and the loop resumes with sample 13 as period 13
    let out = h.sample(12, [0.5, 0.5], 1_000_000);
    assert!(out.iter().all(|s| s.kind == StepKind::FailSafe), "{out:?}");
    let out = h.sample(13, [0.5, 0.5], 1_000_000);
    let last = out.last().expect("step");
    assert_eq!(
        (last.k, last.kind, last.mode),
        (13, StepKind::Sample, CtlMode::Running),
        "{out:?}"
    );
    assert_eq!(
        out.iter().map(|s| (s.k, s.kind)).collect::<Vec<_>>(),
        vec![(12, StepKind::FailSafe), (13, StepKind::Sample)]
    );
}

#[test]
fn a_late_sample_in_fail_safe_does_not_throw_the_period_count_ahead() {
    // A slow controller in fail-safe: it decided period 9 (at "now" = t10) before
    // reading samples 8 and 9, which the kernel had received 15 ms after their
    // stamps. 8 is held, 9 confirms it (in order) but is late, not a restarted
    // sensor, so the loop must resume on the same grid with sample 10, not ~250
    // periods ahead.
    let mut h = Harness::new(&bart());
    for k in 0..3 {
        h.sample(k, [0.5, 0.5], 1_000_000);
    }
    let st = h.until(t_k(10) + 1);
    assert_eq!(
        st.last().map(|s| (s.k, s.kind)),
        Some((9, StepKind::FailSafe))
    );
    let mut late = h.sample(8, [0.5, 0.5], H_NS / 2);
    late.extend(h.sample(9, [0.5, 0.5], H_NS / 2));
    assert!(
        late.iter().all(|s| s.k <= 10),
        "late sample 9 moved the period count: {late:?}"
    );
    assert!(
        late.iter().all(|s| s.kind == StepKind::FailSafe),
        "{late:?}"
    );
    assert_eq!(
        (h.c.stats().packets_unconfirmed, h.c.stats().packets_late),
        (2, 2)
    );
    let out = h.sample(10, [0.5, 0.5], 1_000_000);
    let last = out.last().expect("step");
    assert_eq!(
        (last.k, last.kind, last.mode),
        (10, StepKind::Sample, CtlMode::Running),
        "{out:?}"
    );
}

/// Issue 7: an old sample replayed while the controller is in fail-safe, at a
/// multiple of the 2^20 µs stamp wrap after it was taken (its stamp unwraps to
/// "just now"), must not end the fail-safe: alone it is held, a little early
/// it is a stamp from the future.
#[test]
fn a_replayed_sample_in_fail_safe_is_rejected_and_the_mode_stays_fail_safe() {
    let mut h = Harness::new(&bart());
    for k in 0..4 {
        h.sample(k, [0.5, 0.5], 1_000_000);
    }
    let st = h.until(t_k(8) + 1);
    assert_eq!(
        st.last().map(|s| (s.k, s.kind, s.mode)),
        Some((7, StepKind::FailSafe, CtlMode::FailSafe))
    );
    // sample 2 (seq 2, stamp t2) replayed m wraps later, 5 ms after the stamp
    // would be "now" (age 5 ms < h: fresh by its stamp), again at the next wraps
    let mut steps = Vec::new();
    for m in 1..=3 {
        steps.extend(h.stamped(2, t_k(2), t_k(2) + m * WRAP_NS + 5_000_000));
        assert_eq!(
            h.c.mode(),
            CtlMode::FailSafe,
            "replay {m} ended the fail-safe: {steps:?}"
        );
    }
    // and 10 ms early at the next wraps: a stamp 10 ms after its reception
    for m in 4..=5 {
        steps.extend(h.stamped(2, t_k(2), t_k(2) + m * WRAP_NS - 10_000_000));
        assert_eq!(
            h.c.mode(),
            CtlMode::FailSafe,
            "replay {m} ended the fail-safe: {steps:?}"
        );
    }
    steps.extend(h.until(t_k(2) + 6 * WRAP_NS));
    assert!(
        steps.len() > 150,
        "one fail-safe step per period: {}",
        steps.len()
    );
    assert!(
        steps
            .iter()
            .all(|s| s.kind == StepKind::FailSafe && s.mode == CtlMode::FailSafe && s.u == 0.0),
        "a replay was acted on"
    );
    let st = h.c.stats();
    assert_eq!((st.recoveries, st.samples_complete), (0, 4), "{st:?}");
    assert_eq!(
        st.packets_unconfirmed, 6,
        "3 replays x 2 packets held: {st:?}"
    );
    assert_eq!(
        (st.packets_future, st.packets_stale),
        (4, 4),
        "2 replays x 2 packets from the future: {st:?}"
    );
    // the real sensor, back on its grid, still resumes after two samples
    let k = (t_k(2) + 6 * WRAP_NS - T0) / H_NS + 1;
    assert!(
        h.sample(k as u64, [0.5, 0.5], 1_000_000)
            .iter()
            .all(|s| s.kind == StepKind::FailSafe)
    );
    let out = h.sample(k as u64 + 1, [0.5, 0.5], 1_000_000);
    assert_eq!(
        out.last().map(|s| (s.k, s.kind, s.mode)),
        Some((k as u64 + 1, StepKind::Sample, CtlMode::Running)),
        "{out:?}"
    );
}

/// Leaving fail-safe needs two consecutive in-order fresh samples: counters
/// n, n + 1 and stamps one period apart. A gap in the counter, a stamp two
/// periods on, or the same counter on another stamp start the count again.
#[test]
fn two_in_order_fresh_samples_end_the_fail_safe_and_nothing_less() {
    let mut h = Harness::new(&bart());
    for k in 0..3 {
        h.sample(k, [0.5, 0.5], 1_000_000);
    }
    h.until(t_k(10) + 1);
    assert_eq!(h.c.mode(), CtlMode::FailSafe);
    let held = |h: &mut Harness, seq: u8, stamp: i64| {
        let out = h.stamped(seq, stamp, stamp + 1_000_000);
        assert!(
            out.iter().all(|s| s.kind == StepKind::FailSafe),
            "seq {seq}: {out:?}"
        );
        assert_eq!(
            h.c.mode(),
            CtlMode::FailSafe,
            "seq {seq} ended the fail-safe"
        );
    };
    held(&mut h, 50, t_k(11)); // first of a run
    held(&mut h, 52, t_k(12)); // counter gap
    held(&mut h, 53, t_k(14)); // counter + 1 but two periods on
    held(&mut h, 53, t_k(15)); // same counter, another stamp
    assert_eq!(h.c.stats().packets_unconfirmed, 8);
    let out = h.stamped(54, t_k(16), t_k(16) + 1_000_000);
    let last = out.last().expect("step");
    assert_eq!(
        (last.kind, last.mode),
        (StepKind::Sample, CtlMode::Running),
        "{out:?}"
    );
    assert_eq!(h.c.stats().recoveries, 1);
    // running: the next sample steps at once (the rule is for leaving fail-safe)
    let out = h.stamped(55, t_k(17), t_k(17) + 1_000_000);
    assert_eq!(
        out.iter().map(|s| (s.kind, s.mode)).collect::<Vec<_>>(),
        vec![(StepKind::Sample, CtlMode::Running)]
    );
}

/// A stamp later than its reception by more than 2 ms (one host, one clock)
/// is rejected in every mode and counted (future, stale); within 2 ms it is
/// the µs truncation / clock noise: used, τsc clamped to 0. With a delay
/// source that needs no shared clock the tolerance is one period.
#[test]
fn a_sample_from_the_future_is_rejected_and_counted() {
    let mut h = Harness::new(&bart());
    assert!(
        h.stamped(0, t_k(0), t_k(0) - 5_000_000).is_empty(),
        "a future sample does not start the loop"
    );
    assert_eq!(h.c.mode(), CtlMode::Init);
    assert_eq!(
        (h.c.stats().packets_future, h.c.stats().packets_stale),
        (2, 2)
    );
    h.sample(1, [0.5, 0.5], 1_000_000);
    assert_eq!(h.c.mode(), CtlMode::Running);
    // running: 3 ms ahead is rejected, the period is lost at its deadline
    assert!(h.stamped(2, t_k(2), t_k(2) - 3_000_000).is_empty());
    assert_eq!(h.c.stats().packets_future, 4);
    let st = h.until(t_k(3) + 1);
    assert_eq!(
        st.iter().map(|s| (s.k, s.kind)).collect::<Vec<_>>(),
        vec![(2, StepKind::Lost)]
    );
    // 1 ms ahead: accepted, τsc clamped to 0 and counted negative
    let out = h.stamped(3, t_k(3), t_k(3) - 1_000_000);
    assert_eq!(
        out.iter()
            .map(|s| (s.k, s.kind, s.tau_sc))
            .collect::<Vec<_>>(),
        vec![(3, StepKind::Sample, 0.0)]
    );
    assert_eq!(
        (h.c.stats().delay_negative, h.c.stats().packets_future),
        (1, 4)
    );

    let mut h = Harness::new(&format!(
        "{}[controller]\ndelay_source = \"sync\"\n",
        bart()
    ));
    let out = h.stamped(0, t_k(0), t_k(0) - 5_000_000);
    assert_eq!(
        out.len(),
        1,
        "sync source: 5 ms ahead is within one period: {out:?}"
    );
    assert!(
        h.stamped(1, t_k(1), t_k(1) - 35_000_000).is_empty(),
        "35 ms ahead is more than one period"
    );
    assert_eq!(h.c.stats().packets_future, 2);
}
