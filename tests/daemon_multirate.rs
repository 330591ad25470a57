//! Multirate output feedback (thesis ch.5) in the daemons: the controller
//! core on output frames (SENSOR_j, kind = output, j = output sample of the
//! period) through the real codec, against the law stepped directly on the
//! same stacks (the simulator's `TrackingLaw`); the loss policy (an
//! incomplete stack → the law predicts; a lost trigger → the deadline steps
//! on the stack); and the plant and controller shells closing the loop over
//! the in-memory bus with Λ output frames per period.

use dsmc_can::can::{IdMap, Message, NodeKind, SampleKind, SensorFrame, stamp_us};
use dsmc_can::closedloop::multirate::bus_lambda;
use dsmc_can::closedloop::{Design, TrackingLaw};
use dsmc_can::config::LoopConfig;
use dsmc_can::control::law::Observation;
use dsmc_can::daemon::bus::{BusRole, MemNet, loop_ids};
use dsmc_can::daemon::common::StopFlag;
use dsmc_can::daemon::controller::{ControllerCore, Step, StepKind};
use dsmc_can::daemon::plant::{Plant, PlantCore, PlantOptions};
use dsmc_can::daemon::reject::RejectCounts;

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/memloop.rs"]
mod memloop;
use memloop::{ctl_opts, open_pair, plant_opts, shells};

const H_NS: i64 = 30_000_000;
const ZETA_NS: i64 = 10_000_000;
/// Sample 0 instant: a whole second, so µs stamps are exact.
const T0: i64 = 1_765_000_000_000_000_000;
/// Every output frame reaches the controller this long after it was taken.
const DELAY_NS: i64 = 1_500_000;

const MULTIRATE: &str = "[law]\nkind = \"multirate\"\npsi = 1500.0\nlambda = 3\n";

fn cfg(extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!("{MULTIRATE}{extra}"));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("test config: {e}"))
}

/// Output sample j of period k: y = 0.01 (3k + j) + 0.002 j² (any values do).
fn y_of(k: u64, j: usize) -> f32 {
    (0.01 * (3 * k + j as u64) as f64 + 0.002 * (j * j) as f64) as f32
}

fn output(k: u64, j: usize) -> Message {
    let map = IdMap::default();
    let f = SensorFrame {
        seq: k as u8,
        index: j as u8,
        count: 3,
        kind: SampleKind::Output,
        t_us: stamp_us(T0 + k as i64 * H_NS + j as i64 * ZETA_NS),
        value: y_of(k, j),
    }
    .encode(&map)
    .expect("encode");
    Message::decode_frame(&f, &map).expect("decode")
}

struct Harness {
    c: ControllerCore,
    rej: RejectCounts,
}

impl Harness {
    fn new(c: &LoopConfig) -> Self {
        Harness {
            c: ControllerCore::new(c, None).expect("controller"),
            rej: RejectCounts::default(),
        }
    }
    /// Output j of period k, received DELAY_NS after it was taken (deadlines due first).
    fn deliver(&mut self, k: u64, j: usize) -> Vec<Step> {
        self.deliver_after(k, j, DELAY_NS)
    }
    fn deliver_after(&mut self, k: u64, j: usize, delay_ns: i64) -> Vec<Step> {
        let rx = T0 + k as i64 * H_NS + j as i64 * ZETA_NS + delay_ns;
        let mut out = Vec::new();
        while let Some(s) = self.c.poll_deadline(rx) {
            out.push(s);
        }
        out.extend(
            self.c
                .on_message(&output(k, j), rx, &mut self.rej)
                .into_iter()
                .flatten(),
        );
        out
    }
}

/// What the law gives on the stack of period k − 1 (None: lost), τsc `tau`.
struct Reference {
    law: TrackingLaw,
}

impl Reference {
    fn new(c: &LoopConfig) -> Self {
        let design = Design::new(c).expect("design");
        let law = c.build_law(&design.law_context()).expect("law");
        Reference {
            law: TrackingLaw::new(&design, law),
        }
    }
    fn step(&mut self, k: u64, stack: Option<[f64; 3]>, tau: f64) -> f64 {
        let x = stack.unwrap_or([0.0; 3]);
        let obs = Observation {
            k,
            x: &x,
            u_prev: None,
            tau_sc: tau,
            tau_ca: 0.0,
            lost: &[stack.is_none()],
        };
        self.law.step(&obs, 0.0).expect("law").u
    }
}

fn stack(k: u64) -> [f64; 3] {
    [0, 1, 2].map(|j| f64::from(y_of(k, j)))
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * (1.0 + b.abs())
}

#[test]
fn controller_steps_the_simulators_law_on_the_previous_periods_outputs() {
    let c = cfg("");
    let mut h = Harness::new(&c);
    let mut want = Reference::new(&c);
    let tau = DELAY_NS as f64 * 1e-9;
    assert_eq!(h.c.lambda(), Some(3));
    for k in 0..6u64 {
        let steps = h.deliver(k, 0);
        assert_eq!(
            steps.len(),
            1,
            "the trigger y(kh) steps period {k}: {steps:?}"
        );
        let s = steps[0];
        assert_eq!((s.k, s.kind), (k, StepKind::Sample));
        assert!(
            (s.tau_sc - tau).abs() < 1e-12,
            "tau_sc from the trigger: {}",
            s.tau_sc
        );
        // k = 0: y(0) for the whole stack, as the simulator starts
        let st = if k == 0 {
            [f64::from(y_of(0, 0)); 3]
        } else {
            stack(k - 1)
        };
        let u = want.step(k, Some(st), tau);
        assert!(close(s.u, u), "k {k}: controller {} vs law {u}", s.u);
        for j in 1..3 {
            assert!(h.deliver(k, j).is_empty(), "j >= 1 only fills the stack");
        }
    }
    let st = h.c.stats();
    assert_eq!((st.samples_complete, st.outputs_missing), (6, 0), "{st:?}");
    assert_eq!(st.packets_used, 18, "{st:?}");
    assert_eq!(h.rej.total(), 0);
}

#[test]
fn a_missing_output_makes_the_law_predict_and_a_lost_trigger_steps_at_the_deadline() {
    let c = cfg("");
    let mut h = Harness::new(&c);
    let mut want = Reference::new(&c);
    let tau = DELAY_NS as f64 * 1e-9;
    let mut got: Vec<Step> = Vec::new();
    for k in 0..10u64 {
        for j in 0..3 {
            // period 3 loses y(3h + ζ); period 6 loses its trigger y(6h)
            if (k, j) == (3, 1) || (k, j) == (6, 0) || (k, j) == (9, 2) {
                continue;
            }
            got.extend(h.deliver(k, j));
        }
    }
    let kinds: Vec<(u64, StepKind)> = got.iter().map(|s| (s.k, s.kind)).collect();
    assert_eq!(
        kinds,
        (0..10u64)
            .map(|k| (
                k,
                match k {
                    4 | 7 => StepKind::Partial,
                    _ => StepKind::Sample,
                }
            ))
            .collect::<Vec<_>>(),
        "4 and 7 miss one output of the previous period; 6 is stepped at its deadline on stack 5"
    );
    for s in &got {
        let k = s.k;
        let st = match k {
            0 => Some([f64::from(y_of(0, 0)); 3]),
            4 | 7 => None,
            _ => Some(stack(k - 1)),
        };
        let u = want.step(k, st, tau);
        assert!(close(s.u, u), "k {k}: controller {} vs law {u}", s.u);
        assert_eq!(s.lost_packets, u32::from(st.is_none()), "k {k}");
    }
    // the deadline step of 6: τsc held, no RX time
    assert_eq!((got[6].rx_ns, got[6].tau_sc), (0, tau));
    let st = h.c.stats();
    assert_eq!((st.samples_partial, st.outputs_missing), (2, 2), "{st:?}");
    // period 10 at its deadline (no trigger) on the incomplete stack 9: predicted;
    // y(9h + 2ζ) arriving after that is late, never used
    let t10 = T0 + 10 * H_NS;
    let s10 = h.c.poll_deadline(t10 + H_NS).expect("deadline of 10");
    assert_eq!(
        (s10.k, s10.kind, s10.lost_packets),
        (10, StepKind::Partial, 1)
    );
    assert!(close(s10.u, want.step(10, None, tau)));
    assert!(h.c.poll_deadline(t10 + H_NS).is_none());
    assert!(h.deliver(9, 2).is_empty());
    let st = h.c.stats();
    assert_eq!((st.packets_late, st.outputs_missing), (1, 3), "{st:?}");
}

#[test]
fn an_outputs_age_counts_from_its_own_instant_not_its_periods_start() {
    // Starting, a packet older than h is a leftover. y(2ζ) received 15 ms
    // after it was taken is 35 ms after its period began, but only 15 ms old.
    let mut h = Harness::new(&cfg(""));
    assert!(h.deliver_after(0, 2, 15_000_000).is_empty());
    let st = h.c.stats();
    assert_eq!((st.packets_used, st.packets_late), (1, 0), "{st:?}");
    // the next trigger starts the loop (on y(h): the stack of period 0 is incomplete)
    let s = h.deliver_after(1, 0, 15_000_000);
    assert_eq!((s.len(), s[0].k, s[0].kind), (1, 1, StepKind::Sample));
    // a frame 31 ms old when the controller is not running yet is a leftover
    let mut h = Harness::new(&cfg(""));
    assert!(h.deliver_after(0, 1, 31_000_000).is_empty());
    assert_eq!(h.c.stats().packets_late, 1);
}

#[test]
fn malformed_output_frames_are_counted_not_used() {
    let c = cfg("");
    let mut h = Harness::new(&c);
    let map = IdMap::default();
    let mut rej = RejectCounts::default();
    // a state frame, and output frames with the wrong Λ
    for (count, kind) in [
        (2u8, SampleKind::State),
        (2, SampleKind::Output),
        (4, SampleKind::Output),
    ] {
        let f = SensorFrame {
            seq: 0,
            index: 0,
            count,
            kind,
            t_us: stamp_us(T0),
            value: 0.1,
        }
        .encode(&map)
        .unwrap();
        let m = Message::decode_frame(&f, &map).unwrap();
        assert!(
            h.c.on_message(&m, T0 + DELAY_NS, &mut rej)
                .iter()
                .all(Option::is_none)
        );
    }
    assert_eq!(rej.unexpected, 3);
    assert_eq!(h.c.stats().packets_used, 0);
    // an output stamped 10 ms after its reception: rejected as from the future
    assert!(
        h.c.on_message(&output(0, 1), T0, &mut rej)
            .iter()
            .all(Option::is_none)
    );
    assert_eq!(h.c.stats().packets_future, 1);
    let _ = &mut h.rej;
}

#[test]
fn configs_the_bus_cannot_carry_are_refused_by_key() {
    assert_eq!(bus_lambda(&cfg("")), Ok(Some(3)));
    let big = loop_toml::dc_motor_loop("[law]\nkind = \"multirate\"\npsi = 1500.0\nlambda = 9\n");
    let big = LoopConfig::from_toml_str(&big).unwrap();
    for (c, key) in [
        (big, "law.lambda"),
        (cfg("[can]\nfd = true\n"), "can.fd"),
        (
            cfg("[plant_daemon]\nsample_on_sync = true\n"),
            "sample_on_sync",
        ),
    ] {
        let e = ControllerCore::new(&c, None).unwrap_err().to_string();
        assert!(e.contains(key), "{key}: {e}");
        assert!(PlantCore::new(&c, None).is_ok(), "the core has no bus");
        let net = MemNet::new();
        let role = BusRole::Loop {
            fd: c.can.fd,
            ids: loop_ids(&c).unwrap(),
            tx_stamps: false,
        };
        let bus = net.open(&c.can.interface, &role);
        let opts = PlantOptions::default();
        let e = Plant::new(&bus, PlantCore::new(&c, None).unwrap(), &c, None, &opts)
            .err()
            .expect("plant refuses")
            .to_string();
        assert!(e.contains(key), "{key}: {e}");
    }
}

#[test]
fn plant_and_controller_shells_close_the_multirate_loop_over_the_memory_bus() {
    let c = cfg("[reference]\nkind = \"step\"\nvalue = 1.0\n[can]\ninterface = \"memmr\"\n");
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.csv");
    let net = MemNet::new();
    let ids = loop_ids(&c).unwrap();
    let (plant_bus, ctl_bus) = open_pair(&net, "memmr", &c);
    let (plant_opts, ctl_opts) = (plant_opts(1.8, Some(&trace)), ctl_opts(None));
    let ctl_stop = StopFlag::new();
    let (plant, controller) = shells((&plant_bus, &ctl_bus), &c, &plant_opts, &ctl_opts);
    let (p, s) = std::thread::scope(|sc| {
        let ctl = sc.spawn(|| controller.run(&ctl_stop));
        let p = plant.run(&StopFlag::new());
        ctl_stop.stop();
        (p.unwrap(), ctl.join().unwrap().unwrap())
    });
    assert!(p.samples >= 55, "{p:?}");
    // Λ output frames per period, each sent or (a thread late by a period
    // on a loaded host) counted skipped
    assert_eq!(
        p.sensor_frames_sent + p.outputs_skipped,
        3 * p.samples,
        "{p:?}"
    );
    assert!(p.outputs_skipped <= 6, "{p:?}");
    assert!(s.samples_complete + 3 >= p.samples, "{s:?}");
    assert!(s.outputs_missing <= 3, "{s:?}");
    assert_eq!(s.failsafe_entries, 0, "{s:?}");
    // the frames on the bus: SENSOR_j, kind output, stamps ζ apart within a period
    let mut per_seq: std::collections::BTreeMap<u8, Vec<(u8, u32)>> = Default::default();
    for r in net.sent("memmr") {
        if let Ok(Message::Sensor(f)) = Message::decode_frame(&r.frame, &ids) {
            assert_eq!((f.kind, f.count), (SampleKind::Output, 3), "{f:?}");
            per_seq.entry(f.seq).or_default().push((f.index, f.t_us));
        }
        if let Ok(Message::Status(st)) = Message::decode_frame(&r.frame, &ids) {
            assert!(st.node == NodeKind::Plant || st.node == NodeKind::Controller);
        }
    }
    let full: Vec<_> = per_seq.values().filter(|v| v.len() == 3).collect();
    assert!(full.len() >= 50, "{} full periods", full.len());
    for v in full {
        let j: Vec<u8> = v.iter().map(|x| x.0).collect();
        assert_eq!(j, [0, 1, 2]);
        for w in v.windows(2) {
            let d = (w[1].1 + (1 << 20) - w[0].1) % (1 << 20);
            assert!((9_999..=10_001).contains(&d), "stamps {v:?}");
        }
    }
    // the loop settles on the step in the plant's own trace
    let f = std::io::BufReader::new(std::fs::File::open(&trace).unwrap());
    let (_, rows) = dsmc_can::closedloop::read_trace(f).unwrap();
    assert!(rows[0].e.abs() > 0.9);
    let tail = &rows[rows.len() - 10..];
    assert!(
        tail.iter().all(|r| r.e.abs() < 0.02),
        "{:?}",
        tail.iter().map(|r| r.e).collect::<Vec<_>>()
    );
}

#[test]
fn silent_outputs_go_fail_safe_and_the_law_restarts_on_y_kh_after_recovery() {
    let c = cfg("");
    let mut h = Harness::new(&c);
    let mut want = Reference::new(&c);
    let tau = DELAY_NS as f64 * 1e-9;
    let mut got: Vec<Step> = Vec::new();
    for k in (0..5u64).chain(8..11) {
        for j in 0..3 {
            got.extend(h.deliver(k, j));
        }
    }
    let kinds: Vec<(u64, StepKind)> = got.iter().map(|s| (s.k, s.kind)).collect();
    use StepKind::*;
    assert_eq!(
        kinds,
        [
            (0, Sample),
            (1, Sample),
            (2, Sample),
            (3, Sample),
            (4, Sample),
            (5, Sample), // at its deadline, on the complete stack of 4
            (6, Lost),
            (7, FailSafe), // failsafe_periods = 2 periods without anything
            (8, FailSafe), // period 8's outputs only start the recovery run
            (9, Sample),   // the second in-order period: running again
            (10, Sample),
        ]
    );
    for s in &got {
        let u = match s.k {
            0 => want.step(0, Some([f64::from(y_of(0, 0)); 3]), tau),
            6 => want.step(6, None, tau),
            7 | 8 => continue,
            9 => {
                // the law restarts on y(9h), as at k = 0
                want.law.reset();
                want.step(9, Some([f64::from(y_of(9, 0)); 3]), tau)
            }
            k => want.step(k, Some(stack(k - 1)), tau),
        };
        assert!(close(s.u, u), "k {}: controller {} vs law {u}", s.k, s.u);
    }
    assert_eq!(got[7].u, 0.0, "safe_command = zero");
    let st = h.c.stats();
    assert_eq!((st.failsafe_entries, st.recoveries), (1, 1), "{st:?}");
    assert_eq!(st.packets_unconfirmed, 3, "{st:?}");
}
