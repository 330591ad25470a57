//! Host tests of the multirate CANopen master (thesis ch.5, estimator 5.6,
//! law 5.16; docs/canopen.md "Multirate output feedback"): the pure
//! collection of Λ positions per period, the step on every Λ-th SYNC, the
//! loss policy, the range check, the config errors; and the whole loop
//! without sockets (drive core ↔ master core, SYNC every ζ = h/Λ) against
//! `dsmc sim` of the same loop config.

use dsmc_can::canopen::config::CanopenFile;
use dsmc_can::canopen::drive::{DriveCore, DriveEvent};
use dsmc_can::canopen::master::{MasterCore, Step, configuration_writes, law_from_config};
use dsmc_can::canopen::multirate::OutputFeed;
use dsmc_can::canopen::nmt::{NmtCommand, nmt_frame};
use dsmc_can::canopen::sdo::{check_download_response, download_request};
use dsmc_can::canopen::{CoFrame, cob, sync_frame};
use dsmc_can::config::LoopConfig;

const CANOPEN: &str = include_str!("../configs/canopen_multirate.toml");
const LOOP: &str = include_str!("../configs/canopen_multirate_loop.toml");
const MS: i64 = 1_000_000;

fn edited(text: &str, edits: &[(&str, &str)]) -> String {
    let mut t = text.to_string();
    for (a, b) in edits {
        assert!(t.contains(a), "edit {a:?}");
        t = t.replacen(a, b, 1);
    }
    t
}

/// The multirate CANopen file (Λ = 3, h = 30 ms: SYNC every 10 ms; TPDO 1
/// = statusword + position only) with its `[loop]` replaced by the loop
/// config (as `--canopen-loop` does), both edited.
fn multirate_file(co_edits: &[(&str, &str)], loop_edits: &[(&str, &str)]) -> CanopenFile {
    let mut cfg = CanopenFile::parse(&edited(CANOPEN, co_edits)).expect("canopen file");
    let lc = LoopConfig::from_toml_str(&edited(LOOP, loop_edits)).expect("loop config");
    cfg.use_loop_config(&lc).expect("multirate loop accepted");
    cfg
}

/// The error of the edited CANopen file (its own `[loop]`) or, if that one
/// is accepted, of the edited loop config put in its place.
fn config_error(co_edits: &[(&str, &str)], loop_edits: &[(&str, &str)]) -> String {
    let mut cfg = match CanopenFile::parse(&edited(CANOPEN, co_edits)) {
        Ok(c) => c,
        Err(e) => return e.to_string(),
    };
    let lc = LoopConfig::from_toml_str(&edited(LOOP, loop_edits)).expect("loop config");
    cfg.use_loop_config(&lc)
        .expect_err("config must be refused")
        .to_string()
}

/// Counts per rad of the example.
fn counts(y: f64) -> i64 {
    (y * 20860.756700940907).round() as i64
}

#[test]
fn every_lambda_th_sync_starts_a_period_and_the_law_gets_the_previous_stack() {
    let cfg = multirate_file(&[], &[]);
    let mut f = OutputFeed::for_config(&cfg).unwrap().expect("multirate");
    assert_eq!(f.lambda(), 3);
    assert!((f.sync_period() - 0.01).abs() < 1e-15);
    // a TPDO before our first SYNC belongs to no period
    assert!(!f.on_tpdo(Some(5)));
    assert_eq!(f.stats.outputs, 0);
    let starts: Vec<bool> = (0..7)
        .map(|j| {
            let s = f.on_sync();
            f.on_tpdo(Some(counts(0.1 * j as f64)));
            s
        })
        .collect();
    assert_eq!(starts, [true, false, false, true, false, false, true]);
    assert_eq!(f.stats.syncs, 7);
    assert_eq!(f.stats.outputs, 7);
    // period 2 (SYNCs 6..) steps on period 1's outputs y(3ζ..5ζ) − y_ref (y_ref = 1 rad)
    let (x, lost) = f.observation(2);
    assert!(!lost);
    let want = [0.3 - 1.0, 0.4 - 1.0, 0.5 - 1.0];
    for (a, b) in x.iter().zip(want) {
        assert!((a - b).abs() < 1e-4, "{x:?} vs {want:?}");
    }
    assert_eq!(f.stats.periods_lost, 0);
}

#[test]
fn an_incomplete_stack_steps_lost_and_is_counted_never_mixed() {
    let cfg = multirate_file(&[], &[]);
    let mut f = OutputFeed::for_config(&cfg).unwrap().unwrap();
    // period 0 complete, period 1 misses its second output
    for j in 0..6 {
        f.on_sync();
        if j != 4 {
            f.on_tpdo(Some(counts(0.01 * j as f64)));
        }
    }
    assert!(!f.observation(1).1, "period 0 complete");
    f.on_sync();
    f.on_tpdo(Some(counts(0.9)));
    let (x, lost) = f.observation(2);
    assert!(lost, "period 1 misses y(4ζ)");
    assert_eq!(x, [0.0; 3], "no partial stack reaches the law");
    assert_eq!(f.stats.periods_lost, 1);
    assert_eq!(f.stats.outputs_missing, 1);
    // period 2 gets only its first output, period 3 too
    for (sync, y) in [
        (7, None),
        (8, None),
        (9, Some(0.9)),
        (10, None),
        (11, None),
        (12, Some(0.9)),
    ] {
        assert_eq!(f.on_sync(), sync % 3 == 0);
        if let Some(y) = y {
            f.on_tpdo(Some(counts(y)));
        }
        if sync % 3 == 0 {
            assert!(f.observation(sync / 3).1, "period {}", sync / 3 - 1);
        }
    }
    assert_eq!(f.stats.outputs_missing, 1 + 2 + 2);
    assert_eq!(f.stats.periods_lost, 3);
    // after a reset the first step takes y(kh) three times (as dsmc sim at k = 0)
    for sync in 13..=15 {
        f.on_sync();
        if sync == 15 {
            f.on_tpdo(Some(counts(0.95)));
        }
    }
    f.restart();
    let (x, lost) = f.observation(5);
    assert!(!lost, "period 4 incomplete, but a start takes y(5h)");
    for v in x {
        assert!((v - (0.95 - 1.0)).abs() < 1e-4, "{x:?}");
    }
    // and then period 5's complete stack
    for _ in 0..3 {
        f.on_sync();
        f.on_tpdo(Some(counts(0.97)));
    }
    assert!(!f.observation(6).1);
    assert_eq!(f.stats.periods_lost, 3);
}

#[test]
fn a_wild_position_is_a_counted_rejection_not_an_output() {
    let cfg = multirate_file(
        &[],
        &[("x_max = [1000.0, 100.0]", "x_max = [1000.0, 50.0]")],
    );
    let mut f = OutputFeed::for_config(&cfg).unwrap().unwrap();
    f.on_sync();
    f.on_tpdo(Some(counts(0.2)));
    assert!(!f.observation(0).1, "the start takes y(0)");
    f.on_sync();
    f.on_tpdo(Some(i64::from(i32::MIN))); // -102944 rad: beyond 50 rad
    let r = f.take_rejected().expect("rejection kept for the log");
    assert_eq!(
        (r.k, r.j, r.counts, r.bound),
        (0, 1, i64::from(i32::MIN), 50.0)
    );
    assert!(f.take_rejected().is_none(), "reported once");
    for y in [0.3, 0.4] {
        f.on_sync();
        f.on_tpdo(Some(counts(y)));
    }
    assert_eq!(f.stats.outputs_rejected, 1);
    assert_eq!(f.stats.outputs, 3);
    let (_, lost) = f.observation(1);
    assert!(lost, "the rejected output leaves period 0 incomplete");
    assert_eq!(f.stats.outputs_missing, 1);
    // two positions after one SYNC: the drive answered late, the first may be
    // the previous SYNC's; neither is put at an instant it may not belong to
    f.on_sync();
    f.on_tpdo(Some(counts(0.5)));
    f.on_tpdo(Some(counts(0.6)));
    assert_eq!(f.stats.outputs_duplicate, 1);
    f.on_sync();
    f.on_tpdo(Some(counts(0.7)));
    f.on_sync();
    f.on_tpdo(Some(counts(0.8)));
    assert!(
        f.observation(2).1,
        "period 1's stack is distrusted although it is full"
    );
    assert_eq!(f.stats.outputs_missing, 1 + 3);
    assert_eq!(f.stats.periods_lost, 2);
}

#[test]
fn config_errors_name_the_key() {
    let e = config_error(&[], &[("\nlambda = 3\n", "\nlambda = 9\n")]);
    assert!(e.contains("lambda"), "{e}");
    let e = config_error(&[], &[("h = 0.03", "h = 0.002")]);
    assert!(e.contains("loop.h") && e.contains("h / lambda"), "{e}");
    let e = config_error(&[("h = 0.03", "h = 0.002")], &[]);
    assert!(e.contains("loop.h") && e.contains("h / lambda"), "{e}");
    let e = config_error(&[("transmission = 1\n", "transmission = 3\n")], &[]);
    assert!(e.contains("canopen.tpdo[0].transmission"), "{e}");
    let e = config_error(&[("transmission = 255", "transmission = 0")], &[]);
    assert!(e.contains("canopen.rpdo[0].transmission"), "{e}");
    // the output y = C x must be the position the drive reports
    let e = config_error(
        &[(
            "plant = { preset = \"dc-motor\" }",
            "plant = { a = [[-201.0, 0.0], [1.0, 0.0]], b = [1.0, 0.0], c = [1.0, 0.0] }",
        )],
        &[],
    );
    assert!(e.contains("loop.plant") && e.contains("position"), "{e}");
    // without a TPDO mapping the position there is no output at all
    let e = config_error(
        &[(
            "map = [\"statusword\", \"position-actual\"]",
            "map = [\"statusword\"]",
        )],
        &[],
    );
    assert!(e.contains("position-actual"), "{e}");
    // state feedback still needs the velocity the multirate file's TPDOs do not map
    let e = config_error(
        &[(
            "kind = \"multirate\"\nlambda = 3",
            "kind = \"bartoszewicz\"",
        )],
        &[],
    );
    assert!(e.contains("velocity-actual"), "{e}");
}

struct Bench {
    drive: DriveCore,
    master: MasterCore,
    t: i64,
    events: Vec<DriveEvent>,
    /// Drive-side: (time ns, true state) at every SYNC.
    truth: Vec<(i64, Vec<f64>)>,
    /// TPDO frames the drive sent.
    tpdos: u64,
    rpdos: u64,
}

impl Bench {
    fn new(cfg: &CanopenFile) -> Bench {
        let master = MasterCore::new(cfg, law_from_config(cfg).expect("law")).expect("master");
        let mut b = Bench {
            drive: DriveCore::from_config(cfg).expect("drive"),
            master,
            t: 1_700_000_000_000_000_000,
            events: Vec::new(),
            truth: Vec::new(),
            tpdos: 0,
            rpdos: 0,
        };
        let mut out = Vec::new();
        b.drive.boot(b.t, &mut out, &mut b.events);
        for wr in configuration_writes(cfg).unwrap() {
            let req = download_request(wr.index, wr.sub, &wr.data).unwrap();
            let resp = b.deliver(CoFrame::new(cob::sdo_rx(5), &req));
            let sdo: Vec<_> = resp.iter().filter(|f| f.cob_id == cob::sdo_tx(5)).collect();
            check_download_response(wr.index, wr.sub, sdo[0].data())
                .unwrap_or_else(|e| panic!("{}: {e}", wr.what));
        }
        b.deliver(nmt_frame(NmtCommand::Start, 5));
        b
    }

    fn deliver(&mut self, f: CoFrame) -> Vec<CoFrame> {
        let mut out = Vec::new();
        self.drive.handle(&f, self.t, &mut out, &mut self.events);
        out
    }

    /// One SYNC period ζ: SYNC at t, its TPDOs 200 µs later (dropped when
    /// `drop_tpdo`), RPDOs 300 µs after that.
    fn sync(&mut self, zeta: i64, drop_tpdo: bool) -> Option<Step> {
        self.sync_tick(zeta, drop_tpdo, None)
    }

    /// A SYNC period ζ with no SYNC: the master's timer skipped this tick.
    fn skip(&mut self, zeta: i64) {
        self.t += zeta;
        let mut out = Vec::new();
        self.drive.poll(self.t, &mut out, &mut self.events);
    }

    /// [`sync`](Self::sync) for the SYNC the timer sent on tick `tick` (None: counted).
    fn sync_tick(&mut self, zeta: i64, drop_tpdo: bool, tick: Option<u64>) -> Option<Step> {
        let t0 = self.t;
        let _ = self.master.on_sync_tick(t0, None, tick);
        self.t = t0 + 100_000;
        let tpdos = self.deliver(sync_frame(None));
        self.truth.push((self.t, self.drive.x().to_vec()));
        self.tpdos += tpdos.len() as u64;
        let mut step = None;
        self.t = t0 + 200_000;
        for f in tpdos.into_iter().filter(|_| !drop_tpdo) {
            if let Some(i) = self.master.tpdo_index(f.cob_id)
                && let Some((s, rpdos, _)) = self.master.on_tpdo(i, f.data(), self.t)
            {
                self.t = t0 + 500_000;
                self.rpdos += rpdos.len() as u64;
                for r in rpdos {
                    self.deliver(r);
                }
                step = Some(s);
            }
        }
        self.t = t0 + zeta;
        let mut out = Vec::new();
        self.drive.poll(self.t, &mut out, &mut self.events);
        step
    }
}

/// The drive's position at the control instants from the first enabled
/// step on (the plant is at rest before), and the simulation's y(kh).
fn compare_with_sim(b: &Bench, steps: &[Step], lc: &LoopConfig) -> (f64, usize) {
    let sim = dsmc_can::sim::simulate(lc, None).expect("dsmc sim");
    let first = steps.iter().find(|s| s.law.is_some()).expect("law ran");
    let start = b
        .truth
        .iter()
        .position(|(t, _)| *t >= first.t_sync_ns)
        .unwrap();
    let lambda = 3;
    let mut worst: f64 = 0.0;
    let mut n = 0;
    for (k, row) in sim.rows.iter().enumerate() {
        let Some((_, x)) = b.truth.get(start + k * lambda) else {
            break;
        };
        worst = worst.max((x[1] - row.y).abs());
        n += 1;
    }
    (worst, n)
}

#[test]
fn the_multirate_loop_through_the_drive_follows_dsmc_sim() {
    // the simulation with the bench's delays: SYNC -> TPDO 200 us, RPDO applied 500 us after kh
    let lc_text = edited(
        LOOP,
        &[(
            "[sim]",
            "[network.sc]\ndelay = { kind = \"constant\", value = 0.0002 }\n[network.ca]\ndelay = { kind = \
         \"constant\", value = 0.0003 }\n\n[sim]",
        )],
    );
    let lc = LoopConfig::from_toml_str(&lc_text).unwrap();
    let mut cfg = CanopenFile::parse(CANOPEN).unwrap();
    cfg.use_loop_config(&lc).unwrap();
    let mut b = Bench::new(&cfg);
    let zeta = 10 * MS;
    let mut steps = Vec::new();
    for _ in 0..3 * 100 {
        if let Some(s) = b.sync(zeta, false) {
            steps.push(s);
        }
    }
    // one step and one RPDO per period of three SYNCs, one TPDO per SYNC
    assert_eq!(steps.len(), 100);
    assert_eq!(b.tpdos, 300);
    assert_eq!(b.rpdos, 100);
    let st = b.master.stats;
    assert_eq!((st.syncs, st.steps, st.incomplete), (100, 100, 0));
    let o = b.master.outputs().unwrap().stats;
    assert_eq!(
        (o.syncs, o.outputs, o.periods_lost, o.outputs_rejected),
        (300, 300, 0, 0)
    );
    let x = b.drive.x();
    assert!(
        (x[1] - 1.0).abs() < 2e-3 && x[0].abs() < 2e-2,
        "plant {x:?}"
    );
    // the trajectory is the simulation's (quantised to encoder counts and
    // per-mille torque; the drive samples at the SYNC's reception, 100 us late)
    let (worst, n) = compare_with_sim(&b, &steps, &lc);
    assert!(n >= 60, "{n} periods compared");
    assert!(
        worst < 5e-3,
        "max |y_bus - y_sim| = {worst} rad over {n} periods"
    );
}

#[test]
fn lost_tpdos_step_the_period_lost_and_the_loop_still_converges() {
    let cfg = multirate_file(&[], &[]);
    let mut b = Bench::new(&cfg);
    let zeta = 10 * MS;
    let mut lost_steps = 0;
    for i in 0..3 * 150 {
        // every 7th SYNC's TPDO is lost: sub-period ones break a stack, period-start ones a step
        if let Some(s) = b.sync(zeta, i % 7 == 5) {
            lost_steps += usize::from(s.law.is_some_and(|l| l.held > 0));
        }
    }
    let o = b.master.outputs().unwrap().stats;
    assert!(o.periods_lost > 10, "{o:?}");
    assert_eq!(
        o.outputs_missing, o.periods_lost,
        "one output missing per broken stack"
    );
    assert_eq!(
        lost_steps as u64, o.periods_lost,
        "each lost stack is a held step of the law"
    );
    assert!(b.master.stats.incomplete > 5, "{:?}", b.master.stats);
    let x = b.drive.x();
    assert!((x[1] - 1.0).abs() < 5e-3, "plant {x:?}");
}

#[test]
fn skipped_ticks_keep_the_period_phase_and_are_counted() {
    let cfg = multirate_file(&[], &[]);
    let mut f = OutputFeed::for_config(&cfg).unwrap().unwrap();
    // Λ = 3; tick 4 (sub-period) and tick 9 (the start of period 3) skipped
    let ticks = [0u64, 1, 2, 3, 5, 6, 7, 8, 10, 11, 12, 13, 14, 15];
    let mut starts = Vec::new();
    let mut obs = Vec::new();
    for &n in &ticks {
        let start = f.on_sync_at(n);
        f.on_tpdo(Some(counts(0.01 * n as f64)));
        if start {
            let k = f.period();
            starts.push((n, k));
            // (the law steps once the start's TPDOs are in)
            let (x, lost) = f.observation(k);
            obs.push((k, x.to_vec(), lost));
        }
    }
    assert_eq!(starts, [(0, 0), (3, 1), (6, 2), (12, 4), (15, 5)]);
    assert_eq!(f.stats.syncs, ticks.len() as u64);
    assert_eq!((f.stats.syncs_skipped, f.stats.periods_skipped), (2, 1));
    let near = |x: &[f64], want: &[f64]| x.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-4);
    // period 2 steps on period 1's stack, which misses tick 4: lost, never shifted
    assert!(obs[2].2, "{obs:?}");
    // period 3 had no start SYNC, so no step: period 4 is a restart on its
    // trigger y(12 ζ) (as after a lost period-start TPDO); period 5 on period 4's stack
    assert!(!obs[3].2 && near(&obs[3].1, &[0.12 - 1.0; 3]), "{obs:?}");
    assert!(
        !obs[4].2 && near(&obs[4].1, &[0.12 - 1.0, 0.13 - 1.0, 0.14 - 1.0]),
        "{obs:?}"
    );
    assert_eq!((f.stats.periods_lost, f.stats.outputs_missing), (1, 1));
    // a tick not after the current one (never from the timer) is the next one
    assert!(!f.on_sync_at(3));
    assert_eq!(f.period(), 5);
}

#[test]
fn the_master_steps_on_the_k_h_grid_after_its_timer_skipped_syncs() {
    let cfg = multirate_file(&[], &[]);
    let mut b = Bench::new(&cfg);
    let zeta = 10 * MS;
    // a sub-period SYNC, a period start, two in a row, a whole period and one
    let skipped = [40u64, 90, 151, 152, 201, 202, 203, 247];
    let mut steps = Vec::new();
    for tick in 0..3 * 150u64 {
        if skipped.contains(&tick) {
            b.skip(zeta);
        } else if let Some(s) = b.sync_tick(zeta, false, Some(tick)) {
            steps.push((tick, s));
        }
    }
    // every step on a period start SYNC (tick multiple of Λ = 3), as period tick / Λ
    for (tick, s) in &steps {
        assert_eq!(tick % 3, 0, "step k = {} on tick {tick}", s.k);
        assert_eq!(s.k, tick / 3, "step on tick {tick}");
    }
    // the periods whose start was skipped (ticks 90, 201) are incomplete; no other
    assert_eq!(steps.len(), 150 - 2);
    let st = b.master.stats;
    assert_eq!((st.syncs, st.steps, st.incomplete), (150, 148, 2), "{st:?}");
    let o = b.master.outputs().unwrap().stats;
    assert_eq!(o.syncs, 3 * 150 - skipped.len() as u64);
    assert_eq!((o.syncs_skipped, o.periods_skipped), (8, 2));
    // sub-period skips break the stacks of periods 13, 50 (two) and 82: periods 14,
    // 51 and 83 step lost; after the unstepped periods 30 and 67 the law restarts
    // on the trigger (as after a lost period-start TPDO)
    assert_eq!((o.periods_lost, o.outputs_missing), (3, 4), "{o:?}");
    let x = b.drive.x();
    assert!((x[1] - 1.0).abs() < 5e-3, "plant {x:?}");
}

#[test]
fn the_loop_config_matches_the_canopen_files_loop() {
    let own = CanopenFile::parse(CANOPEN).expect("canopen file");
    let from_lc = multirate_file(&[], &[]);
    let (a, b) = (own.loop_section().unwrap(), from_lc.loop_section().unwrap());
    assert_eq!(a.h, b.h);
    assert_eq!(format!("{:?}", a.law), format!("{:?}", b.law));
    assert_eq!(a.reference, b.reference);
    assert_eq!(a.x_max, b.x_max);
    assert_eq!(own.multirate_lambda(), Some(3));
    assert_eq!(
        law_from_config(&own).unwrap().name(),
        law_from_config(&from_lc).unwrap().name()
    );
}
