//! Issue 18 on real vcan: `dsmc plant` + `dsmc controller` run while random
//! frames (`cangen -I <id> -L r -D r`: random lengths and data, so random
//! counters) go onto each of the loop's own IDs and a raw socket writes
//! well-formed frames with random counters, sample references, stamps and
//! values next to the real ones. The limits the config promises hold, the
//! two period counts stay joined, and every frame each daemon received is
//! in exactly one of its counters. Nothing is timed.

use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dsmc_can::can::{
    BusOptions, CanBus, CommandFrame, IdMap, RxEvent, SampleKind, SensorFrame, SyncFrame,
    now_realtime_ns, stamp_us,
};
use dsmc_can::closedloop::trace::{TraceRow, read_trace};

use crate::common::*;
use crate::harness::*;

const LIMIT: Duration = Duration::from_secs(90);

/// |u| ≤ 2500 V: the motor's speed (dx0/dt = −201 x0 + u) cannot exceed
/// 2500/201 = 12.4 rad/s whatever is applied; the angle within 10 rad.
const LIMITS: &str = "[limits]\nu_max = 2500.0\nx_max = [15.0, 10.0]\n";
const U_MAX: f64 = 2500.0;

/// The loop's own IDs (base 0x100, classic CAN): SYNC, COMMAND_0, SENSOR_0,
/// SENSOR_1, DELAY_REPORT, STATUS of the controller and of the plant.
const OWN_IDS: [&str; 7] = ["100", "104", "108", "109", "114", "118", "119"];
/// cangen frames per ID, one every 20 ms (3 s).
const CANGEN_FRAMES: u64 = 150;

fn trace_rows(p: &std::path::Path) -> Vec<TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

/// xorshift64*: the well-formed frames' randomness, seeded from the clock
/// (printed, so a failure can be replayed with DSMC_PLAUS_SEED).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in lo..=hi.
    fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next() % (hi - lo + 1) as u64) as i64
    }
    fn value(&mut self, scale: f64) -> f32 {
        ((self.next() % 2_000_001) as f64 / 1e6 - 1.0) as f32 * scale as f32
    }
}

/// Well-formed frames near the real traffic, every 10 ms until `stop`: a
/// command (counter −3 ..= +40 from the newest real one, sample reference
/// −4 ..= +12 from the newest sample, |u| up to 2 u_max), a sensor packet
/// (counter −3 ..= +40, stamp 40 ms before to 10 ms after now, |x| up to 20)
/// or a SYNC (any counter); with `syncs_only` only SYNCs (counter −2 ..= +130
/// from the newest real one, every 7 ms). Returns how many it sent.
fn forger(
    iface: String,
    seed: u64,
    syncs_only: bool,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<u64> {
    std::thread::spawn(move || {
        let map = IdMap::default();
        let bus = CanBus::open(&iface, BusOptions::default()).expect("forger socket");
        let mut rng = Rng(seed | 1);
        let (mut cmd, mut sample, mut sync) = (0u8, 0u8, 0u8);
        let mut sent = 0u64;
        while !stop.load(Ordering::Relaxed) {
            // the newest real counters (a socket never receives its own frames)
            while let Ok(Some(RxEvent::Frame(r))) = bus.try_recv() {
                match r.frame.raw_id() {
                    0x100 => sync = r.frame.data[0],
                    0x104 => cmd = r.frame.data[0],
                    0x108 => sample = r.frame.data[0],
                    _ => {}
                }
            }
            let now = now_realtime_ns();
            let kind = if syncs_only { 3 } else { rng.range(0, 2) };
            let f = match kind {
                0 => CommandFrame {
                    seq: (i64::from(cmd) + rng.range(-3, 40)) as u8,
                    index: 0,
                    sample_ref: (i64::from(sample) + rng.range(-4, 12)) as u8 & 0x0F,
                    t_us: stamp_us(now),
                    u: rng.value(2.0 * U_MAX),
                }
                .encode(&map),
                1 => SensorFrame {
                    seq: (i64::from(sample) + rng.range(-3, 40)) as u8,
                    index: rng.range(0, 1) as u8,
                    count: 2,
                    kind: SampleKind::State,
                    t_us: stamp_us(now + rng.range(-40, 10) * 1_000_000),
                    value: rng.value(20.0),
                }
                .encode(&map),
                2 => SyncFrame {
                    counter: rng.next() as u8,
                    t_us: stamp_us(now),
                }
                .encode(&map),
                _ => SyncFrame {
                    counter: (i64::from(sync) + rng.range(-2, 130)) as u8,
                    t_us: stamp_us(now),
                }
                .encode(&map),
            };
            if bus.send(&f.expect("well-formed")).is_ok() {
                sent += 1;
            }
            std::thread::sleep(Duration::from_millis(if syncs_only { 7 } else { 10 }));
        }
        sent
    })
}

/// The number after `label` in the final summary line of a daemon (`stopped`).
fn final_count(log: &str, label: &str) -> u64 {
    number_after(log, "stopped", label).unwrap_or_else(|| panic!("no {label:?} in:\n{log}"))
}

type Row = std::collections::HashMap<String, String>;

fn k_of(r: &Row) -> u64 {
    r["k"].parse().expect("k")
}

/// The plant and the controller with `layers` on a fresh vcan, 30 sample
/// periods of closed loop first.
fn start(layers: &[&str]) -> (LoopRun, Daemon, Daemon) {
    let mut all = vec![LIMITS, "[sim]\nduration = 60.0\n"];
    all.extend_from_slice(layers);
    let run = LoopRun::new(&bus_loop(
        "bus plausibility: DC motor under random frames",
        &all,
    ));
    let ctl = run.daemon(
        "controller",
        "controller",
        &["--log-csv", run.path("ctl.csv").to_str().expect("utf8")],
    );
    let plant = run.daemon(
        "plant",
        "plant",
        &["--trace", run.path("plant.csv").to_str().expect("utf8")],
    );
    wait_until("30 sample periods", LIMIT, &[&ctl, &plant], || {
        count_kind(&csv_rows(&run.path("ctl.csv")), "sample") >= 30
    });
    (run, ctl, plant)
}

/// `cangen -I <id> -L r -D r -g <gap_ms> -n <n>` on each of `ids` and the
/// forger meanwhile; returns how many frames went onto the bus.
fn attack(run: &LoopRun, ids: &[&str], gap_ms: u32, n: u64, syncs_only: bool) -> u64 {
    let seed = std::env::var("DSMC_PLAUS_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| now_realtime_ns() as u64);
    eprintln!("well-formed random frames: DSMC_PLAUS_SEED={seed}");
    let stop = Arc::new(AtomicBool::new(false));
    let forged = forger(run.iface().to_string(), seed, syncs_only, Arc::clone(&stop));
    let gap = gap_ms.to_string();
    let n_arg = n.to_string();
    let cangen: Vec<ChildGuard> = ids
        .iter()
        .map(|id| {
            ChildGuard::spawn(Command::new("cangen").args([
                run.iface(),
                "-I",
                id,
                "-L",
                "r",
                "-D",
                "r",
                "-g",
                &gap,
                "-n",
                &n_arg,
            ]))
        })
        .collect();
    let t = Instant::now();
    for g in cangen {
        let (out, done) = g.finish(LIMIT);
        assert!(done && out.status.success(), "cangen: {out:?}");
    }
    stop.store(true, Ordering::Relaxed);
    let forged = forged.join().expect("forger");
    let injected = n * ids.len() as u64 + forged;
    eprintln!(
        "attack: {injected} frames ({forged} well-formed) in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    injected
}

/// 30 more sample periods, then both stopped: (plant log, controller log).
fn finish(run: &LoopRun, ctl: Daemon, plant: Daemon) -> (String, String) {
    let ctl_csv = run.path("ctl.csv");
    let mark = csv_rows(&ctl_csv).len();
    wait_until(
        "30 sample periods after the attack",
        LIMIT,
        &[&ctl, &plant],
        || count_kind(&csv_rows(&ctl_csv)[mark..], "sample") >= 30,
    );
    let plant_err = plant.stop();
    let ctl_err = ctl.stop();
    eprintln!(
        "plant: {}\ncontroller: {}",
        plant_err.lines().last().unwrap_or(""),
        ctl_err.lines().last().unwrap_or("")
    );
    (plant_err, ctl_err)
}

/// The limits the config promises, on every trace row (the plant stopped
/// cleanly, so there was no limit fault either).
fn check_limits(trace: &[TraceRow]) {
    assert!(trace.len() > 100, "trace rows {}", trace.len());
    for r in trace {
        assert!(r.u_a.abs() <= U_MAX, "applied {} at k = {}", r.u_a, r.k);
        assert!(
            r.x[0].abs() <= U_MAX / 201.0 + 1e-9,
            "speed {} at k = {}",
            r.x[0],
            r.k
        );
        assert!(r.x[1].abs() <= 10.0, "angle {} at k = {}", r.x[1], r.k);
    }
}

/// The period counts stay joined: the controller's k names the plant's
/// samples (its counter column is k mod 256), never runs ahead of them, and
/// its command for sample k is what the plant applied for sample k.
fn check_joined(rows: &[Row], trace: &[TraceRow]) {
    let plant_last = trace.last().expect("rows").k;
    let ctl_last = rows.iter().map(k_of).max().expect("controller rows");
    assert!(
        ctl_last <= plant_last + 2 && ctl_last + 10 >= plant_last,
        "controller k up to {ctl_last}, plant k up to {plant_last}"
    );
    assert!(
        rows.len() as u64 <= plant_last + 3,
        "{} controller rows for {plant_last} periods",
        rows.len()
    );
    let aligned = rows
        .iter()
        .filter(|r| r["seq"].parse::<u64>().ok() == Some(k_of(r) % 256))
        .count();
    assert!(
        aligned * 100 >= rows.len() * 95,
        "counter column off the period in {} of {} rows",
        rows.len() - aligned,
        rows.len()
    );
    let by_k: std::collections::HashMap<u64, &TraceRow> = trace.iter().map(|r| (r.k, r)).collect();
    let (mut compared, mut matched) = (0, 0);
    for r in rows.iter().filter(|r| r["kind"] == "sample") {
        if let Some(p) = by_k.get(&k_of(r)).filter(|p| !p.lost_ca) {
            compared += 1;
            let u: f64 = r["u"].parse().expect("u");
            matched += usize::from((p.u - u).abs() <= 1e-6 * (1.0 + u.abs()));
        }
    }
    assert!(
        compared > 100 && matched * 100 >= compared * 90,
        "the plant applied the controller's command for the same k in {matched} of {compared} periods"
    );
}

/// What the final summaries say.
struct Counts {
    plant_received: u64,
    plant_rejected: u64,
    pk: std::collections::HashMap<String, u64>,
    ctl_received: u64,
    ctl_rejected: u64,
    ck: std::collections::HashMap<String, u64>,
}

/// Every frame each daemon received is in exactly one of its counters; and
/// warnings are rate limited (far fewer lines than rejections).
fn check_accounting(plant_err: &str, ctl_err: &str) -> Counts {
    let p = |label: &str| final_count(plant_err, label);
    let (plant_rejected, pk) = rejected_by_kind(plant_err);
    let plant_received = p("frames received ");
    assert_eq!(
        plant_received,
        p("commands applied ")
            + p("held awaiting a second in-order command ")
            + p("duplicate ")
            + p("out of order ")
            + p("stale ")
            + p("SYNC taken ")
            + p("repeated ")
            + p("other ")
            + plant_rejected,
        "plant: {}",
        plant_err.lines().last().unwrap_or("")
    );
    let c = |label: &str| final_count(ctl_err, label);
    let (ctl_rejected, ck) = rejected_by_kind(ctl_err);
    let packets = c("packets ");
    assert_eq!(
        packets,
        c("used ")
            + c("dup ")
            + c("out-of-order ")
            + c("late ")
            + c("stale ")
            + c("implausible ")
            + c("awaiting a confirming sample "),
        "controller packets: {}",
        ctl_err.lines().last().unwrap_or("")
    );
    let ctl_received = c("frames received ");
    assert_eq!(
        ctl_received,
        packets + c("other ") + ctl_rejected - c("implausible "),
        "controller frames: {}",
        ctl_err.lines().last().unwrap_or("")
    );
    for (who, err, rejected) in [
        ("plant", plant_err, plant_rejected),
        ("controller", ctl_err, ctl_rejected),
    ] {
        let warns = err.lines().filter(|l| l.contains("WARN")).count() as u64;
        assert!(
            warns * 10 < rejected,
            "{who}: {warns} warning lines for {rejected} rejected frames"
        );
    }
    Counts {
        plant_received,
        plant_rejected,
        pk,
        ctl_received,
        ctl_rejected,
        ck,
    }
}

fn kind(k: &std::collections::HashMap<String, u64>, key: &str) -> u64 {
    k.get(key).copied().unwrap_or(0)
}

#[test]
fn plaus_random_frames_on_every_loop_id_cannot_wreck_the_plant_or_shift_the_period_count() {
    let (run, ctl, plant) = start(&[]);
    let injected = attack(&run, &OWN_IDS, 20, CANGEN_FRAMES, false);
    let (plant_err, ctl_err) = finish(&run, ctl, plant);
    let trace = trace_rows(&run.path("plant.csv"));
    check_limits(&trace);
    check_joined(&csv_rows(&run.path("ctl.csv")), &trace);
    let n = check_accounting(&plant_err, &ctl_err);
    // All the injected frames arrived (none lost in a socket buffer), and the
    // new checks were exercised at both ends.
    for (who, received) in [("plant", n.plant_received), ("controller", n.ctl_received)] {
        assert!(
            received >= injected,
            "{who} received {received} frames, {injected} injected"
        );
    }
    let (pk, ck) = (&n.pk, &n.ck);
    assert!(
        kind(pk, "counter_jump") > 0 && kind(pk, "sample_ref") + kind(pk, "u_range") > 0,
        "plant: {pk:?}"
    );
    assert!(
        kind(ck, "counter_jump") > 0
            && kind(ck, "stamp_period") + kind(ck, "sample_ahead") + kind(ck, "x_range") > 0,
        "controller: {ck:?}"
    );
    assert!(
        kind(pk, "dlc") > 0 && kind(ck, "dlc") > 0,
        "cangen's random lengths: {pk:?} {ck:?}"
    );
    assert!(n.plant_rejected > 0 && n.ctl_rejected > 0);
}

/// SYNC mode (the controller produces SYNC, the plant samples on it): random
/// frames on the SYNC ID and well-formed SYNCs with counters up to 130 ahead
/// of the real one do not move the plant's period count (before, every
/// forged SYNC moved it by its counter step and took a sample) nor the
/// controller's SYNC-relative delay (a SYNC at the producer is an ID
/// conflict); the loop stays joined.
#[test]
fn plaus_random_syncs_do_not_move_the_plants_period_count() {
    let (run, ctl, plant) = start(&[
        "[controller]\nsync_producer = true\ndelay_source = \"sync\"\n[plant_daemon]\n\
            sample_on_sync = true\n",
    ]);
    let injected = attack(&run, &["100"], 10, 300, true);
    let (plant_err, ctl_err) = finish(&run, ctl, plant);
    let trace = trace_rows(&run.path("plant.csv"));
    check_limits(&trace);
    // One trace row per SYNC that took a sample; k advances by the real
    // counter's steps only (a tick the stalled controller skipped is a step
    // of 2 or more; a forged SYNC 100 ahead was a step of 100).
    let steps: Vec<u64> = trace.windows(2).map(|w| w[1].k - w[0].k).collect();
    let span = trace.last().expect("rows").k - trace[0].k;
    assert!(
        steps.iter().all(|d| (1..=20).contains(d)) && span <= trace.len() as u64 + 40,
        "the plant's period count jumped: span {span} over {} rows, steps {:?}",
        trace.len(),
        steps.iter().filter(|d| **d != 1).collect::<Vec<_>>()
    );
    let rows = csv_rows(&run.path("ctl.csv"));
    check_joined(&rows, &trace);
    let n = check_accounting(&plant_err, &ctl_err);
    assert!(
        n.plant_received >= injected && n.ctl_received >= injected,
        "received {} / {} of {injected}",
        n.plant_received,
        n.ctl_received
    );
    let (pk, ck) = (&n.pk, &n.ck);
    assert!(
        kind(pk, "counter_jump") + kind(pk, "sync_timing") > 0,
        "plant: {pk:?}"
    );
    assert!(kind(ck, "id_conflict") > 0, "controller: {ck:?}");
    // the SYNC-relative delay stayed that of the real SYNC: never negative,
    // median below h/3 (as in tests/bus/daemons.rs)
    let mut taus: Vec<f64> = rows
        .iter()
        .filter(|r| r["tau_source"] == "sync")
        .map(|r| r["tau_sc"].parse().expect("tau"))
        .collect();
    taus.sort_by(f64::total_cmp);
    assert!(taus.len() > 100, "{} SYNC-timed samples", taus.len());
    let median = taus[taus.len() / 2];
    assert!(
        median > 0.0 && median < 0.01,
        "median SYNC-relative tau_sc {median}"
    );
}
