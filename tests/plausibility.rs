#![allow(clippy::needless_range_loop)] // index loops read like the protocol
//! Issue 18 on the pure cores: PlantCore and ControllerCore closing the loop
//! through the real wire codec, with hostile frames (random IDs, lengths and
//! data in the loop's block, and well-formed frames with random counters,
//! references, stamps and values) delivered to both at their times, as a bus
//! delivers them. The findings of the issue, one test each, then a property
//! test over arbitrary hostile sequences: the state stays inside what the
//! limits allow (or the plant stops with its fault), the period counts stay
//! joined, and every frame ends in exactly one counter.

use dsmc_can::can::{
    CommandFrame, IdMap, Message, SampleKind, SensorFrame, SyncFrame, WireFrame, stamp_delay_ns,
    stamp_us,
};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::controller::{ControllerCore, CtlMode, Step};
use dsmc_can::daemon::plant::{ActuatorMode, CommandOutcome, PlantCore};
use dsmc_can::daemon::plausibility::LimitFault;
use dsmc_can::daemon::reject::RejectCounts;
use proptest::prelude::*;
use socketcan::{Id, StandardId};

#[path = "support/loop_toml.rs"]
mod loop_toml;

/// Sample 0: a whole second, so µs stamps are exact.
const T0: i64 = 1_765_000_000_000_000_000;
const H_NS: i64 = 30_000_000;
const TAU_SC: i64 = 6_400_000;
const TAU_CA: i64 = 6_400_000;
/// The limits these tests promise: |u| ≤ 2500 V, so the motor's speed
/// (dx0/dt = −201 x0 + u) can never exceed 2500/201 = 12.4 rad/s; the angle
/// within 10 rad.
const U_MAX: f64 = 2500.0;
const LIMITS: &str = "[limits]\nu_max = 2500.0\nx_max = [15.0, 10.0]\n";

fn config(extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!(
        "[actuator]\nkind = \"thesis-3.33\"\n\
            [network.sc]\ndelay = {{ kind = \"constant\", value = 0.0064 }}\n\
            [network.ca]\ndelay = {{ kind = \"constant\", value = 0.0064 }}\n\
            [reference]\nkind = \"step\"\nvalue = 1.0\n{LIMITS}{extra}"
    ));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("config: {e}"))
}

fn sid(raw: u32) -> Id {
    Id::Standard(StandardId::new(raw as u16).expect("11-bit"))
}

fn plant_time(t_ns: i64) -> f64 {
    (t_ns - T0) as f64 * 1e-9
}

/// Who receives a frame (a node never receives its own).
#[derive(Clone, Copy, Debug, PartialEq)]
enum Dest {
    Plant,
    Controller,
    Both,
}

/// The two cores and what the daemons' shells do around them, counted.
struct Loop {
    plant: PlantCore,
    ctl: ControllerCore,
    map: IdMap,
    /// Pending frames: (time, order, destination, frame).
    queue: Vec<(i64, u64, Dest, WireFrame)>,
    order: u64,
    cmd_seq: u8,
    /// The plant's newest sample.
    plant_k: Option<u64>,
    rej_p: RejectCounts,
    rej_c: RejectCounts,
    /// Frames each node received; command frames the plant decoded; frames
    /// used for something else (reports, SYNC, other nodes' STATUS).
    plant_frames: u64,
    plant_commands: u64,
    plant_other: u64,
    ctl_frames: u64,
    ctl_other: u64,
    /// Every controller step with the plant's newest sample k at that time.
    steps: Vec<(Step, Option<u64>)>,
    outcomes: Vec<CommandOutcome>,
    /// Largest |x_i| of the samples taken, and the fault that stopped the plant.
    max_x: [f64; 2],
    fault: Option<LimitFault>,
    /// The largest |u_a| the actuator applied.
    max_ua: f64,
}

impl Loop {
    fn new(cfg: &LoopConfig) -> Loop {
        Loop {
            plant: PlantCore::new(cfg, None).expect("plant"),
            ctl: ControllerCore::new(cfg, None).expect("controller"),
            map: IdMap::default(),
            queue: Vec::new(),
            order: 0,
            cmd_seq: 0,
            plant_k: None,
            rej_p: RejectCounts::default(),
            rej_c: RejectCounts::default(),
            plant_frames: 0,
            plant_commands: 0,
            plant_other: 0,
            ctl_frames: 0,
            ctl_other: 0,
            steps: Vec::new(),
            outcomes: Vec::new(),
            max_x: [0.0; 2],
            fault: None,
            max_ua: 0.0,
        }
    }

    fn push(&mut self, t: i64, dest: Dest, f: WireFrame) {
        self.order += 1;
        let key = (t, self.order);
        let i = self.queue.partition_point(|e| (e.0, e.1) <= key);
        self.queue.insert(i, (t, self.order, dest, f));
    }

    /// A hostile frame at `t`: every node on the bus receives it.
    fn inject(&mut self, t: i64, f: WireFrame) {
        self.push(t, Dest::Both, f);
    }

    /// Deliver everything due by `t`.
    fn run_until(&mut self, t: i64) {
        while self.fault.is_none() && self.queue.first().is_some_and(|e| e.0 <= t) {
            let (t_ev, _, dest, f) = self.queue.remove(0);
            if dest != Dest::Plant {
                self.deliver_controller(t_ev, &f);
            }
            if dest != Dest::Controller {
                self.deliver_plant(t_ev, &f);
            }
        }
    }

    fn send_steps(&mut self, t: i64, steps: impl IntoIterator<Item = Step>) {
        for st in steps {
            self.steps.push((st, self.plant_k));
            let f = CommandFrame {
                seq: self.cmd_seq,
                index: 0,
                sample_ref: st.seq & 0x0F,
                t_us: stamp_us(t),
                u: st.u as f32,
            }
            .encode(&self.map)
            .expect("a command the controller sends encodes");
            self.cmd_seq = self.cmd_seq.wrapping_add(1);
            self.push(t + TAU_CA, Dest::Plant, f);
        }
    }

    fn poll_controller(&mut self, t: i64) {
        let mut due = Vec::new();
        while let Some(s) = self.ctl.poll_deadline(t) {
            due.push(s);
        }
        self.send_steps(t, due);
    }

    fn deliver_controller(&mut self, t: i64, f: &WireFrame) {
        self.ctl_frames += 1;
        self.poll_controller(t);
        match Message::decode_frame(f, &self.map) {
            Ok(m) => {
                if matches!(m, Message::DelayReport(_) | Message::Sync(_))
                    || matches!(m, Message::Status(s) if s.node != dsmc_can::can::NodeKind::Controller)
                {
                    self.ctl_other += 1;
                }
                let steps: Vec<Step> = self
                    .ctl
                    .on_message(&m, t, &mut self.rej_c)
                    .into_iter()
                    .flatten()
                    .collect();
                self.send_steps(t, steps);
            }
            Err(e) => self.rej_c.record(&e),
        }
    }

    fn deliver_plant(&mut self, t: i64, f: &WireFrame) {
        self.plant_frames += 1;
        match Message::decode_frame(f, &self.map) {
            Ok(Message::Command(c)) => {
                self.plant_commands += 1;
                let delay = stamp_delay_ns(c.t_us, t) as f64 * 1e-9;
                match self.plant.on_command(&c, plant_time(t), delay) {
                    Ok(o) => {
                        if let CommandOutcome::Implausible { why, .. } = o {
                            self.rej_p.record_implausible(&why);
                        }
                        if let CommandOutcome::Applied { u_a, .. } = o {
                            self.max_ua = self.max_ua.max(u_a.abs());
                        }
                        self.outcomes.push(o);
                    }
                    Err(e) => self.fail(e),
                }
            }
            Ok(Message::DelayReport(_) | Message::Sync(_)) => self.plant_other += 1,
            Ok(Message::Status(s)) => {
                if s.node == dsmc_can::can::NodeKind::Plant {
                    self.rej_p.id_conflict += 1;
                } else {
                    self.plant_other += 1;
                }
            }
            Ok(_) => self.rej_p.unexpected += 1,
            Err(e) => self.rej_p.record(&e),
        }
    }

    fn fail(&mut self, e: anyhow::Error) {
        match e.downcast_ref::<LimitFault>() {
            Some(f) => self.fault = Some(*f),
            None => panic!("the plant stopped with an error that is not its limit fault: {e:#}"),
        }
    }

    /// Periods `from..to` of the loop; hostile frames already injected.
    fn periods(&mut self, from: u64, to: u64) {
        for k in from..to {
            let t_k = T0 + k as i64 * H_NS;
            self.run_until(t_k);
            self.poll_controller(t_k);
            if self.fault.is_some() {
                return;
            }
            if let Err(e) = self.plant.check_timeout(plant_time(t_k)) {
                return self.fail(e);
            }
            let x = match self.plant.sample(k, plant_time(t_k)) {
                Ok((_, x)) => x,
                Err(e) => return self.fail(e),
            };
            self.plant_k = Some(k);
            for i in 0..2 {
                self.max_x[i] = self.max_x[i].max(x[i].abs());
                let f = SensorFrame {
                    seq: k as u8,
                    index: i as u8,
                    count: 2,
                    kind: SampleKind::State,
                    t_us: stamp_us(t_k),
                    value: x[i] as f32,
                }
                .encode(&self.map)
                .expect("encode");
                self.push(t_k + TAU_SC + i as i64 * 1000, Dest::Controller, f);
            }
        }
        self.run_until(T0 + to as i64 * H_NS - 1);
    }

    /// Every frame ended in exactly one counter, at both nodes.
    fn check_accounting(&self) {
        let p = self.plant.stats();
        assert_eq!(
            self.plant_commands,
            p.commands_applied
                + p.commands_unconfirmed
                + p.commands_duplicate
                + p.commands_out_of_order
                + p.commands_stale
                + p.commands_implausible,
            "plant command outcomes: {p:?}"
        );
        assert_eq!(p.commands_implausible, self.rej_p.implausible());
        assert_eq!(
            self.plant_frames,
            self.plant_commands + self.plant_other + self.rej_p.total() - self.rej_p.implausible(),
            "plant frames: {:?}",
            self.rej_p
        );
        let c = self.ctl.stats();
        assert_eq!(
            c.packets,
            c.packets_used
                + c.packets_duplicate
                + c.packets_out_of_order
                + c.packets_stale
                + c.packets_unconfirmed
                + c.packets_late
                + c.packets_implausible,
            "controller packet outcomes: {c:?}"
        );
        assert_eq!(c.packets_implausible, self.rej_c.implausible());
        assert_eq!(
            self.ctl_frames,
            c.packets + self.ctl_other + self.rej_c.total() - self.rej_c.implausible(),
            "controller frames: {:?}",
            self.rej_c
        );
    }

    /// Every step the controller took names a period the plant had reached
    /// (at most the one just starting), and the controller kept up.
    fn check_joined(&self, periods: u64) {
        for (st, pk) in &self.steps {
            let pk = pk.expect("a step before any sample");
            assert!(
                st.k <= pk + 1,
                "controller period {} while the plant was at {pk}",
                st.k
            );
        }
        let last = self.steps.last().map(|(s, _)| s.k).expect("steps");
        assert!(
            last + 3 >= periods,
            "the controller fell behind: last period {last} of {periods}"
        );
        assert!(
            self.steps.len() as u64 <= periods + 2,
            "{} steps for {periods} periods",
            self.steps.len()
        );
    }
}

fn command(seq: u8, sample_ref: u8, u: f32, t: i64) -> WireFrame {
    CommandFrame {
        seq,
        index: 0,
        sample_ref: sample_ref & 0x0F,
        t_us: stamp_us(t),
        u,
    }
    .encode(&IdMap::default())
    .expect("a well-formed command")
}

fn sensor(seq: u8, index: u8, stamp: i64, value: f32) -> WireFrame {
    SensorFrame {
        seq,
        index,
        count: 2,
        kind: SampleKind::State,
        t_us: stamp_us(stamp),
        value,
    }
    .encode(&IdMap::default())
    .expect("a well-formed sensor packet")
}

fn t_k(k: i64) -> i64 {
    T0 + k * H_NS
}

/// The issue's "one well-formed command with the next counter and
/// u = ±3.4e38": rejected (`u_range`), never applied, the real commands go on.
#[test]
fn a_command_beyond_u_max_is_rejected_and_never_applied() {
    let mut l = Loop::new(&config(""));
    l.periods(0, 20);
    for (i, u) in [3.4e38f32, -3.4e38, 2500.5].into_iter().enumerate() {
        let k = 20 + i as i64;
        // the next counter, the current sample, just before the real command
        l.inject(t_k(k) + 5_000_000, command(l.cmd_seq, k as u8, u, t_k(k)));
        l.periods(k as u64, k as u64 + 1);
    }
    l.periods(23, 60);
    assert_eq!(l.rej_p.u_range, 3, "{:?}", l.rej_p);
    assert!(l.max_ua <= U_MAX, "max |u_a| {}", l.max_ua);
    assert!(l.max_x[0] < 12.5 && l.max_x[1] < 2.0, "state {:?}", l.max_x);
    assert_eq!(l.plant.mode(), ActuatorMode::Running);
    assert!(l.fault.is_none());
    l.check_accounting();
    l.check_joined(60);
}

/// The "a command whose counter is 127 ahead" (and a jump of
/// max_delta_counter + 1): a counter jump, counted, not applied, and the
/// reference for the real commands is unchanged (before: u = 777 applied and
/// the real commands rejected as old until the safe state).
#[test]
fn a_command_far_ahead_is_a_counter_jump_and_the_real_commands_keep_acting() {
    let mut l = Loop::new(&config(""));
    l.periods(0, 20);
    let applied_before = l.plant.stats().commands_applied;
    for (i, ahead) in [127u8, 7].into_iter().enumerate() {
        let k = 20 + i as i64;
        l.inject(
            t_k(k) + 1_000_000,
            // ahead of the newest real counter (the next real one is cmd_seq)
            command(
                l.cmd_seq.wrapping_sub(1).wrapping_add(ahead),
                k as u8,
                777.0,
                t_k(k),
            ),
        );
        l.periods(k as u64, k as u64 + 1);
    }
    l.periods(22, 60);
    assert_eq!(l.rej_p.counter_jump, 2, "{:?}", l.rej_p);
    let s = l.plant.stats();
    assert_eq!(
        s.commands_applied - applied_before,
        40,
        "every real command of periods 20..60 acts: {s:?}"
    );
    assert_eq!(
        (s.commands_out_of_order, s.commands_stale, s.safe_entries),
        (0, 0, 0)
    );
    l.check_accounting();
}

/// The issue's "one forged sensor sample whose counter is 127 ahead (two
/// frames)": before, the controller's k stayed 256 ahead of the plant's for
/// the rest of the run. Now a counter jump (and, for a counter within the
/// window, a stamp/period disagreement): the period count does not move.
#[test]
fn a_forged_sample_far_ahead_does_not_move_the_controllers_period_count() {
    let mut l = Loop::new(&config(""));
    l.periods(0, 20);
    // (at t_k + 2 ms the newest sample received is k - 1)
    for (k, ahead) in [(20i64, 127u8), (25, 2)] {
        let rx = t_k(k) + 2_000_000;
        for i in 0..2 {
            l.inject(rx, sensor(((k - 1) as u8).wrapping_add(ahead), i, rx, 0.1));
        }
        l.periods(k as u64, k as u64 + 5);
    }
    l.periods(30, 60);
    // 2 packets each: a counter jump; a sample not taken yet
    assert_eq!(l.rej_c.counter_jump, 2, "{:?}", l.rej_c);
    assert_eq!(l.rej_c.sample_ahead, 2, "{:?}", l.rej_c);
    assert_eq!(l.ctl.mode(), CtlMode::Running);
    assert!(
        l.steps.iter().all(|(s, _)| s.seq == s.k as u8),
        "counter offset moved"
    );
    assert_eq!(l.steps.last().map(|(s, _)| s.k), Some(59));
    l.check_joined(60);
    l.check_accounting();
}

/// `implausible_failsafe` (3) implausible commands in a row put the actuator
/// in its safe state; two consecutive real commands resume (one is held).
#[test]
fn implausible_commands_in_a_row_put_the_actuator_safe_until_two_in_order_commands() {
    let mut l = Loop::new(&config(""));
    l.periods(0, 20);
    // three commands for samples not taken yet, between two real ones
    for j in 0..3u8 {
        l.inject(
            t_k(20) + 9_000_000 + i64::from(j) * 1_000_000,
            command(l.cmd_seq.wrapping_add(1 + j), 25 + j, 1.0, t_k(20)),
        );
    }
    l.periods(20, 21);
    assert_eq!(l.plant.mode(), ActuatorMode::Safe);
    assert_eq!(l.plant.stats().safe_implausible, 1);
    assert_eq!(l.rej_p.sample_ref, 3, "{:?}", l.rej_p);
    l.periods(21, 40);
    assert_eq!(l.plant.mode(), ActuatorMode::Running);
    let s = l.plant.stats();
    assert_eq!((s.recoveries, s.commands_unconfirmed), (1, 1), "{s:?}");
    l.check_accounting();
}

/// A state outside ±x_max, or one the model cannot reach from the previous
/// sample with |u| ≤ u_max (a jump of 5 rad in 30 ms), does not reach the
/// law; three in a row put the controller in fail-safe, the real samples end it.
#[test]
fn implausible_samples_do_not_reach_the_law_and_persisting_ones_fail_safe() {
    let mut l = Loop::new(&config(""));
    l.periods(0, 30);
    // a packet of sample 30 out of bounds before the real ones: rejected,
    // the real ones make the sample
    let steps_before = l.steps.len();
    l.inject(t_k(30) + 1_000_000, sensor(30, 1, t_k(30), 11.0));
    l.periods(30, 31);
    assert_eq!(l.rej_c.x_range, 1, "{:?}", l.rej_c);
    // the angle 5 rad away from where 30 ms at |u| <= 2500 can take it
    let k = 31;
    let x1 = l.plant.state()[1] as f32;
    l.inject(t_k(k) + 1_000_000, sensor(k as u8, 1, t_k(k), x1 + 5.0));
    l.periods(k as u64, k as u64 + 1);
    assert_eq!(l.rej_c.x_jump, 1, "{:?}", l.rej_c);
    assert_eq!(l.steps.len(), steps_before + 2, "one step per period");
    assert_eq!(l.ctl.mode(), CtlMode::Running);
    // three implausible packets in a row: fail-safe
    for j in 0..3 {
        l.inject(
            t_k(32) + 1_000_000 + j * 100_000,
            sensor(32, 1, t_k(32), -11.0),
        );
    }
    l.periods(32, 33);
    assert_eq!(l.ctl.mode(), CtlMode::FailSafe);
    assert_eq!(l.ctl.stats().failsafe_implausible, 1);
    l.periods(33, 50);
    assert_eq!(l.ctl.mode(), CtlMode::Running);
    assert_eq!(l.ctl.stats().recoveries, 1);
    l.check_joined(50);
    l.check_accounting();
}

/// Crossing limits.x_max ends the emulated plant's run with its fault (the
/// issue's state of 1e35 came from unbounded inputs; with the actuator
/// limit a crossing needs a sustained input, here the motor held at +u_max).
#[test]
fn a_state_beyond_x_max_stops_the_plant_with_its_fault() {
    let cfg = config("[plant_daemon]\nhold_timeout_periods = 1000\n");
    let mut p = PlantCore::new(&cfg, None).expect("plant");
    p.sample(0, 0.0).expect("sample");
    let c = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 2500.0,
    };
    assert!(matches!(
        p.on_command(&c, 0.001, 0.001).expect("command"),
        CommandOutcome::Applied { .. }
    ));
    let mut fault = None;
    for k in 1..200u64 {
        if let Err(e) = p.sample(k, k as f64 * 0.03) {
            fault = Some(e.downcast::<LimitFault>().expect("the limit fault"));
            break;
        }
        assert!(p.state()[1].abs() <= 10.0);
    }
    let f = fault.expect("12.4 rad/s for 0.8 s crosses 10 rad");
    assert_eq!((f.index, f.bound), (1, 10.0));
    // detected at the first event after the crossing: within one period (0.37 rad)
    assert!(
        f.value > 10.0 && f.value < 10.4,
        "stopped at the crossing: {f:?}"
    );
    assert!(f.to_string().contains("limits.x_max[1]"), "{f}");
}

/// SYNC mode: a forged SYNC 127 ahead or one too early takes no sample and
/// does not move the plant's period count.
#[test]
fn a_forged_sync_does_not_move_the_plants_period_count() {
    let cfg = config("[plant_daemon]\nsample_on_sync = true\n");
    let mut p = PlantCore::new(&cfg, None).expect("plant");
    assert_eq!(p.on_sync(7, t_k(0)), Ok(Some(7)));
    assert_eq!(p.on_sync(8, t_k(1)), Ok(Some(8)));
    assert!(p.on_sync(135, t_k(1) + 2_000_000).is_err(), "127 ahead");
    assert!(p.on_sync(9, t_k(1) + 5_000_000).is_err(), "25 ms early");
    assert_eq!(p.on_sync(9, t_k(2)), Ok(Some(9)));
    assert_eq!(p.on_sync(9, t_k(2) + 1_000), Ok(None), "repeated");
    let s = p.stats();
    assert_eq!((s.syncs, s.syncs_repeated, s.syncs_implausible), (3, 1, 2));
}

/// A SYNC on the loop's SYNC ID while this controller produces SYNC is
/// another node using our ID: counted `id_conflict`, and the SYNC-relative
/// delay keeps coming from our own SYNC (before, a forged SYNC moved it).
#[test]
fn a_forged_sync_at_the_sync_producer_is_an_id_conflict_and_moves_no_delay() {
    let cfg = config("[controller]\nsync_producer = true\ndelay_source = \"sync\"\n");
    let mut c = ControllerCore::new(&cfg, None).expect("controller");
    let mut rej = RejectCounts::default();
    let map = IdMap::default();
    // our own SYNC 5 (the shell hands it to the core when it sends it)
    c.on_sync(
        &SyncFrame {
            counter: 5,
            t_us: stamp_us(t_k(5)),
        },
        t_k(5),
    );
    // a forged SYNC 5, 2 ms later
    let f = SyncFrame {
        counter: 5,
        t_us: stamp_us(t_k(5) + 2_000_000),
    }
    .encode(&map)
    .expect("sync");
    let m = Message::decode_frame(&f, &map).expect("decode");
    assert_eq!(c.on_message(&m, t_k(5) + 2_000_000, &mut rej), [None, None]);
    assert_eq!(rej.id_conflict, 1);
    // sample 5, 3 ms after our SYNC: tau_sc = 3 ms
    let mut steps = Vec::new();
    for i in 0..2 {
        let m = Message::decode_frame(&sensor(5, i, t_k(5), 0.0), &map).expect("decode");
        steps.extend(
            c.on_message(&m, t_k(5) + 3_000_000, &mut rej)
                .into_iter()
                .flatten(),
        );
    }
    assert_eq!(steps.len(), 1);
    assert!((steps[0].tau_sc - 0.003).abs() < 1e-9, "{:?}", steps[0]);
}

/// One hostile frame of the property test.
#[derive(Clone, Debug)]
enum Hostile {
    /// What `cangen -I r -L r -D r` restricted to the block sends.
    Raw { offset: u8, len: u8, data: [u8; 8] },
    /// A well-formed command: counter relative to the real one's next, sample
    /// reference relative to the plant's newest sample, any value.
    Command { dseq: i16, dref: i8, u: f32 },
    /// A well-formed sensor packet: counter relative to the current period,
    /// stamp off its period by `dstamp` µs, any value.
    Sensor {
        index: u8,
        dseq: i16,
        dstamp: i32,
        value: f32,
    },
    /// A SYNC with any counter (ignored by a timer-driven plant).
    Sync { counter: u8 },
}

fn any_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -3000.0f32..3000.0,
        1 => -20.0f32..20.0,
        1 => any::<f32>(),
    ]
}

fn hostile() -> impl Strategy<Value = Hostile> {
    prop_oneof![
        (0u8..0x20, 0u8..=8, any::<[u8; 8]>()).prop_map(|(offset, len, data)| Hostile::Raw {
            offset,
            len,
            data
        }),
        (-4i16..140, -3i8..16, any_value()).prop_map(|(dseq, dref, u)| Hostile::Command {
            dseq,
            dref,
            u
        }),
        (0u8..2, -4i16..140, -40_000i32..40_000, any_value()).prop_map(
            |(index, dseq, dstamp, value)| Hostile::Sensor {
                index,
                dseq,
                dstamp,
                value
            }
        ),
        any::<u8>().prop_map(|counter| Hostile::Sync { counter }),
    ]
}

/// Run 120 periods with `attack` = (period, ns into it, frame) delivered to both nodes.
fn hostile_run(attack: &[(u64, i64, Hostile)]) -> Loop {
    const PERIODS: u64 = 120;
    let mut l = Loop::new(&config(""));
    let map = IdMap::default();
    let mut attack = attack.to_vec();
    attack.sort_by_key(|a| (a.0, a.1));
    let mut next = 0;
    for k in 0..PERIODS {
        // frames of this period, built from the loop's state at its start
        while next < attack.len() && attack[next].0 == k {
            let (_, dt, h) = &attack[next];
            next += 1;
            let t = t_k(k as i64) + dt;
            let newest = l.plant_k.unwrap_or(0) as i64;
            let f = match *h {
                Hostile::Raw { offset, len, data } => {
                    WireFrame::new(sid(0x100 + u32::from(offset)), false, &data[..len as usize])
                }
                Hostile::Command { dseq, dref, u } => command(
                    (i16::from(l.cmd_seq) + dseq) as u8,
                    (newest + i64::from(dref)) as u8,
                    u,
                    t,
                ),
                Hostile::Sensor {
                    index,
                    dseq,
                    dstamp,
                    value,
                } => sensor(
                    (k as i64 + i64::from(dseq)) as u8,
                    index,
                    t_k(k as i64) + i64::from(dstamp) * 1000,
                    value,
                ),
                Hostile::Sync { counter } => SyncFrame {
                    counter,
                    t_us: stamp_us(t),
                }
                .encode(&map)
                .expect("sync"),
            };
            l.inject(t, f);
        }
        l.periods(k, k + 1);
        if l.fault.is_some() {
            break;
        }
    }
    l
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(48),
        ..ProptestConfig::default()
    })]

    /// Arbitrary hostile frames interleaved with the real traffic, up to 10
    /// per period on average in the attacked stretch: no panic; the actuator
    /// never applies more than u_max, so the speed never exceeds
    /// u_max/201 = 12.4 rad/s; the angle stays within ±x_max or the plant
    /// stops with its limit fault at the crossing (never NaN, never 1e35);
    /// the controller never steps a period the plant has not reached and
    /// keeps up; every frame is counted once.
    #[test]
    fn hostile_frames_cannot_wreck_the_plant_or_shift_the_period_count(
        attack in proptest::collection::vec((10u64..110, 0i64..H_NS, hostile()), 0..1000)
    ) {
        let l = hostile_run(&attack);
        prop_assert!(l.max_ua <= U_MAX, "u_a {}", l.max_ua);
        prop_assert!(l.max_x[0] <= U_MAX / 201.0 + 1e-9, "speed {}", l.max_x[0]);
        match l.fault {
            None => prop_assert!(l.max_x[1] <= 10.0),
            Some(f) => prop_assert!(f.index == 1 && f.value.abs() > 10.0 && f.value.abs() < 10.4, "{f:?}"),
        }
        l.check_accounting();
        if l.fault.is_none() {
            l.check_joined(120);
        }
    }
}
