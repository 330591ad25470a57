//! Multirate output feedback (thesis ch.5, estimator 5.6, law 5.16) through
//! the CANopen drive on real vcan: `dsmc plant --canopen
//! configs/canopen_multirate.toml` (the emulated CiA 402 drive) and `dsmc
//! controller --canopen` (the master: SYNC every ζ = h/Λ, the law on the
//! drive's TPDO positions), both with `--canopen-loop` = the loop config
//! `dsmc sim` runs, compared with that simulation. Both daemons run with
//! `--rt` (SCHED_FIFO in the VM). The loop is configs/canopen_multirate_loop.toml
//! at h = 60 ms, ζ = 20 ms, for margin: a first draft at ζ = 10 ms under a
//! loaded host had one SYNC in six answered only after the next one (a late
//! SYNC shortens the gap to the next), which makes both periods step lost.
//!
//! Rows are matched by control period index and time, never by row number:
//! the master writes one row per period k it stepped (stamped with its
//! period-start SYNC, t_sync(k)), the drive one row per SYNC (Λ per period:
//! the period-start row, then Λ − 1 sub-period rows), stamped with that
//! SYNC's receive time. Period k's drive row is the one within ζ/4 of
//! t_sync(k), compared with the simulation's row k − k0 (k0: the first period
//! the law ran). (The drive is in Operation enabled two sub-period rows
//! before k0: the RPDO that enables it goes out in period k0 − 1. Aligning on
//! that row puts the bus 2ζ early: 0.33 rad off in the first VM run.)
//!
//! Checks:
//! * alignment: the master's position at t_sync(k) is the drive's true one in
//!   that row within one encoder count (unless the previous SYNC was answered
//!   only after this one, ≤ 10 % of the periods), and the TPDOs on the wire,
//!   decoded by python `canopen` with our EDS, carry the master's positions;
//! * losses: ≤ 10 % of the periods stepped on an incomplete stack or not at
//!   all, ≥ 90 % of the SYNCs within ζ/4 of the grid k h + j ζ;
//! * trajectory: the simulation replays each period's delays as the bus had
//!   them (`kind = "trace"`): τ_sc(k) as the master measured it (its law used
//!   the same), τ_ca(k) such that u(k) acts when it acted on the bus (the
//!   period-start SYNC's lateness + SYNC → RPDO on candump); the bus's θ at
//!   t_sync(k) is compared with the simulated y at the same instant (n h + the
//!   SYNC's lateness, from the simulation's inter-sample grid). What is left
//!   is what the estimator made of samples taken off the grid:
//!   |θ_bus − y_sim| ≤ q + max|ω_sim| o_max, o_max the largest offset of a
//!   SYNC from its grid instant until the simulation settled (+ h), q = 2 mrad
//!   (the host test's 0.75 mrad of quantisation, with margin); the rows one
//!   SYNC (ζ) later must fit at least three times worse (they are ω ζ ≈
//!   0.15 rad off in the transient);
//! * settling (2 % band) within 3 h of the simulation's, and the bus inside
//!   the band from the simulation's settling + 3 h on (as tests/bus/e2e.rs);
//! * SYNCs the master's timer skipped (its thread woke more than ζ late) are
//!   counted as the wire shows them (within one), and the master must have
//!   warned. The master takes each SYNC's period from the timer's tick index,
//!   so its periods stay on the k h grid after a skip (at most 1 + 2 % of
//!   the periods start ζ or more after their grid instant), and a run with
//!   a skip is checked and compared like any other (the skipped periods
//!   count as losses).
//!
//! `DSMC_MR_KEEP=DIR` keeps both traces, the configs, the candump log and the
//! daemons' logs in DIR (the target directory is shared with the VM).

use std::path::Path;
use std::time::Duration;

use dsmc_can::config::LoopConfig;
use dsmc_can::sim::metrics::settling_time;

use crate::common::{LogFrame, candump, parse_log, project_dir};
use crate::harness::{LoopRun, csv_rows, number_after, wait_until};

const CANOPEN: &str = include_str!("../../configs/canopen_multirate.toml");
const LOOP: &str = include_str!("../../configs/canopen_multirate_loop.toml");

const H: f64 = 0.06;
const LAMBDA: usize = 3;
const ZETA: f64 = H / LAMBDA as f64;
const COUNTS_PER_RAD: f64 = 20860.756700940907;

fn edited(text: &str, edits: &[(&str, &str)]) -> String {
    let mut t = text.to_string();
    for (a, b) in edits {
        assert!(t.contains(a), "config edit {a:?} does not apply");
        t = t.replacen(a, b, 1);
    }
    t
}

/// The loop config at h = 60 ms, 3 s (its `[network]` added for the
/// simulation only: the daemons do not read it).
fn loop_text(network: &str) -> String {
    edited(
        LOOP,
        &[
            ("h = 0.03", "h = 0.06"),
            ("duration = 2.0", "duration = 3.0\nintersample = 600"),
            ("[sim]", &format!("{network}[sim]")),
        ],
    )
}

/// The CANopen file on `iface`, with the relaxed timing of tests/bus/canopen.rs
/// (no SYNC/RPDO fault timeouts, a 1 s heartbeat timeout: a host hiccup
/// stalls the emulated VM while its clock runs on).
fn canopen_text(iface: &str) -> String {
    edited(
        CANOPEN,
        &[
            ("iface = \"vcan0\"", &format!("iface = \"{iface}\"")),
            ("heartbeat_timeout_ms = 350", "heartbeat_timeout_ms = 1000"),
            ("sync_timeout_ms = 200", "sync_timeout_ms = 0"),
            ("rpdo_timeout_ms = 200", "rpdo_timeout_ms = 0"),
        ],
    )
}

fn num(r: &std::collections::HashMap<String, String>, c: &str) -> f64 {
    r.get(c)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("column {c} in {r:?}"))
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn t_ns(f: &LogFrame) -> i64 {
    (f.time * 1e9).round() as i64
}

/// The TPDO 1 frames (0x185) of a candump -L log decoded by python `canopen`
/// with dbc/dsmc-drive.eds and the multirate file's mapping (statusword,
/// position actual): one (statusword, position counts) per frame.
fn canopen_decode(frames: &[&LogFrame]) -> Vec<(u16, i64)> {
    const SCRIPT: &str = r#"
import json, sys, canopen
node = canopen.RemoteNode(5, sys.argv[1])
m = node.tpdo[1]
m.clear()
m.add_variable(0x6041)
m.add_variable(0x6064)
m.cob_id = 0x185
out = []
for line in sys.stdin:
    m.on_message(0x185, bytearray.fromhex(line.strip()), 0.0)
    out.append([m[0x6041].raw, m[0x6064].raw])
json.dump(out, sys.stdout)
"#;
    let input: String = frames
        .iter()
        .map(|f| {
            let hex: String = f.data.iter().map(|b| format!("{b:02X}")).collect();
            format!("{hex}\n")
        })
        .collect();
    let eds = project_dir().join("dbc/dsmc-drive.eds");
    let out = crate::python::run_script(SCRIPT, &[eds.as_os_str()], &input);
    let v: Vec<(u16, i64)> = serde_json::from_slice(&out).expect("python JSON");
    v
}

/// A control period the law ran in: its index from the first one (n = k −
/// k0), the master's SYNC stamp, its drive row (index into the drive
/// trace) and θ there, the master's τ_sc and x1, SYNC -> RPDO on the wire (s).
struct Period {
    n: usize,
    t_sync: i64,
    row: usize,
    theta: f64,
    tau_sc: f64,
    x1: f64,
    tot: f64,
}

/// A `kind = "trace"` delay replaying `v` (s), one value per period.
fn replay(v: &[f64]) -> String {
    let vals: Vec<String> = v.iter().map(|x| format!("{x:.9}")).collect();
    format!(
        "{{ kind = \"trace\", values = [{}], on_end = \"error\" }}",
        vals.join(", ")
    )
}

/// One drive trace row: SYNC receive time (ns), θ.
struct DriveRow {
    t: i64,
    theta: f64,
}

fn drive_rows(p: &Path) -> Vec<DriveRow> {
    csv_rows(p)
        .iter()
        .map(|r| DriveRow {
            t: num(r, "t_ns") as i64,
            theta: num(r, "x1"),
        })
        .collect()
}

#[test]
fn multirate_canopen_loop_follows_dsmc_sim() {
    let _g = crate::e2e::lock();
    let run = LoopRun::new(&loop_text(""));
    let co = run.path("canopen.toml");
    std::fs::write(&co, canopen_text(run.iface())).expect("write canopen file");
    let (co_s, loop_s) = (
        co.to_str().expect("utf8").to_string(),
        run.config.to_str().expect("utf8").to_string(),
    );
    let (drive_csv, master_csv) = (run.path("drive.csv"), run.path("master.csv"));
    let dump = candump(run.iface(), &[]);
    let drive = run.daemon(
        "plant",
        "drive",
        &[
            "--canopen",
            &co_s,
            "--canopen-loop",
            &loop_s,
            "--canopen-trace",
            drive_csv.to_str().expect("utf8"),
            "--canopen-duration",
            "120",
            "--rt",
        ],
    );
    let master = run.daemon(
        "controller",
        "master",
        &[
            "--canopen",
            &co_s,
            "--canopen-loop",
            &loop_s,
            "--canopen-trace",
            master_csv.to_str().expect("utf8"),
            "--canopen-duration",
            "3",
            "--rt",
        ],
    );
    wait_until(
        "the master's 3 s run",
        Duration::from_secs(120),
        &[&master, &drive],
        || !master.alive(),
    );
    let master_err = master.finish();
    let drive_err = drive.stop();
    std::thread::sleep(Duration::from_millis(100));
    let (out, _) = dump.finish(Duration::from_millis(10));
    let frames = parse_log(&out.stdout);
    let logs = format!("--- master ---\n{master_err}\n--- drive ---\n{drive_err}");
    if let Some(keep) = std::env::var_os("DSMC_MR_KEEP") {
        let keep = Path::new(&keep);
        let _ = std::fs::create_dir_all(keep);
        for f in ["drive.csv", "master.csv", "loop.toml", "canopen.toml"] {
            let _ = std::fs::copy(run.path(f), keep.join(f));
        }
        let _ = std::fs::write(keep.join("candump.log"), &out.stdout);
        let _ = std::fs::write(keep.join("logs.txt"), &logs);
    }

    // --- the master's periods and the drive's SYNC rows, matched by time
    let m = csv_rows(&master_csv);
    let d = drive_rows(&drive_csv);
    assert!(
        m.len() >= 30 && d.len() >= LAMBDA * 30,
        "{} / {} rows\n{logs}",
        m.len(),
        d.len()
    );
    let first = m
        .iter()
        .position(|r| num(r, "s").is_finite())
        .unwrap_or_else(|| panic!("the law never ran\n{logs}"));
    let k0 = num(&m[first], "k") as usize;
    let quarter = (ZETA / 4.0 * 1e9) as i64;
    let mut periods: Vec<Period> = Vec::new();
    for r in m.iter().skip(first) {
        if !num(r, "s").is_finite() {
            break; // the shutdown walk
        }
        let t_sync = num(r, "t_sync_ns") as i64;
        let j = d.partition_point(|x| x.t < t_sync - quarter);
        let row = d
            .get(j)
            .filter(|x| (x.t - t_sync).abs() <= quarter)
            .unwrap_or_else(|| {
                panic!(
                    "no drive row within zeta/4 of t_sync = {t_sync} (period {})\n{logs}",
                    r["k"]
                )
            });
        periods.push(Period {
            n: num(r, "k") as usize - k0,
            t_sync,
            row: j,
            theta: row.theta,
            tau_sc: num(r, "tau_sc"),
            x1: num(r, "x1"),
            tot: f64::NAN,
        });
    }
    let count = periods.last().map_or(0, |p| p.n + 1);
    assert!(count >= 30, "{count} periods with the law\n{logs}");
    // --- the wire: SYNC -> RPDO of each period, the TPDOs decoded by python canopen
    let syncs: Vec<i64> = frames.iter().filter(|f| f.id == 0x080).map(t_ns).collect();
    let tpdos: Vec<&LogFrame> = frames.iter().filter(|f| f.id == 0x185).collect();
    let rpdos: Vec<i64> = frames.iter().filter(|f| f.id == 0x205).map(t_ns).collect();
    let h_ns = (H * 1e9) as i64;
    let mut late_answers = 0;
    for p in &mut periods {
        // (candump's stamp of the same SYNC, a few us from the master's)
        let i = (0..syncs.len())
            .min_by_key(|i| (syncs[*i] - p.t_sync).abs())
            .expect("SYNC on the wire");
        let s = syncs[i];
        if let Some(r) = rpdos.iter().copied().find(|r| *r > s && *r < s + h_ns) {
            p.tot = (r - s) as f64 * 1e-9;
        }
        // the master's position is the drive's true one at the same SYNC (1
        // count), unless the previous SYNC was answered only after this one:
        // then the first TPDO after it is the previous SYNC's (the master
        // counts a duplicate and distrusts the stack; its x1 is that TPDO's)
        let prev_answered = i == 0 || tpdos.iter().any(|f| t_ns(f) > syncs[i - 1] && t_ns(f) < s);
        if !prev_answered {
            late_answers += 1;
            continue;
        }
        assert!(
            ((p.x1 - p.theta) * COUNTS_PER_RAD).abs() <= 1.0,
            "period k0+{}: master theta {} vs drive {} at its SYNC row",
            p.n,
            p.x1,
            p.theta
        );
    }
    assert!(
        late_answers * 10 <= periods.len(),
        "{late_answers} of {} period-start SYNCs came before the previous SYNC's TPDO",
        periods.len()
    );
    let decoded = canopen_decode(&tpdos);
    assert_eq!(decoded.len(), tpdos.len());
    let mut matched = 0;
    for p in &periods {
        let Some(i) = tpdos.iter().position(|f| t_ns(f) > p.t_sync) else {
            continue;
        };
        let (sw, counts) = decoded[i];
        assert!(
            (counts as f64 / COUNTS_PER_RAD - p.x1).abs() < 0.5 / COUNTS_PER_RAD,
            "the TPDO after SYNC k0+{}: {counts} counts, the master's x1 = {}",
            p.n,
            p.x1
        );
        assert_eq!(sw & 0x6F, 0x27, "Operation enabled in the TPDO: {sw:#06X}");
        matched += 1;
    }
    assert_eq!(matched, periods.len(), "TPDOs decoded and matched");

    // --- losses (counted by the master) and SYNCs on the grid
    let lost = number_after(&master_err, "master: multirate:", "duplicate; ")
        .unwrap_or_else(|| panic!("no multirate summary\n{logs}"));
    // (SYNCs the master's timer skipped: their periods are losses, the
    // phase stays on the grid; reported for the messages below)
    let skipped = number_after(&master_err, "master: multirate:", "missing); ")
        .unwrap_or_else(|| panic!("no SYNC overrun count\n{logs}"));
    let missing = count - periods.len();
    eprintln!(
        "{count} periods from k0 = {k0}: {} stepped ({lost} on an incomplete stack), {missing} without a \
         step; {skipped} SYNCs skipped by timer overruns",
        periods.len()
    );
    assert!(
        (lost as usize + missing) * 10 <= count,
        "{lost} periods stepped lost, {missing} not stepped, of {count}\n{logs}"
    );
    // the SYNCs the master's timer skipped (it woke more than zeta late):
    // counted as the wire shows them (the SYNCs missing from the span of the
    // candump's SYNCs, within one)
    let span = (syncs[syncs.len() - 1] - syncs[0]) as f64 / (ZETA * 1e9);
    let wire_skips = span.round() as i64 - (syncs.len() as i64 - 1);
    assert!(
        (wire_skips - skipped as i64).abs() <= 1,
        "the wire misses {wire_skips} SYNCs, the master counted {skipped} skipped\n{logs}"
    );
    if skipped > 0 {
        assert!(
            master_err.contains("the SYNC timer overran"),
            "{skipped} SYNCs skipped without a warning\n{logs}"
        );
    }
    // the grid k h + j zeta the SYNCs should be on: its earliest phase (a SYNC is never early)
    let grid0 = periods
        .iter()
        .map(|p| p.t_sync - p.n as i64 * h_ns)
        .min()
        .expect("periods");
    let zeta_ns = (ZETA * 1e9) as i64;
    let offset = |t: i64| {
        let x = t - grid0;
        (x - (x as f64 / zeta_ns as f64).round() as i64 * zeta_ns) as f64 * 1e-9
    };
    // the master's periods on the k h grid (a period counted off by a
    // skipped SYNC would start zeta or more late from the skip on)
    let off_phase = periods
        .iter()
        .filter(|p| p.t_sync - grid0 - p.n as i64 * h_ns >= zeta_ns)
        .count();
    assert!(
        off_phase <= 1 + periods.len() / 50,
        "{off_phase} of {} periods start zeta or more after k h ({skipped} SYNCs skipped)\n{logs}",
        periods.len()
    );
    let on_grid = d
        .iter()
        .filter(|r| r.t >= grid0)
        .filter(|r| offset(r.t).abs() <= ZETA / 4.0)
        .count();
    let after = d.iter().filter(|r| r.t >= grid0).count();
    assert!(
        on_grid * 10 >= after * 9,
        "{on_grid} of {after} SYNCs within zeta/4 of the grid"
    );

    // --- the simulation with the delays each period had on the bus: τ_sc(k)
    // as the master measured it (its law got the same), τ_ca(k) so that u(k)
    // acts when it did on the bus, grid0 + n h + (t_sync − grid) + SYNC -> RPDO
    let median_tot = {
        let v: Vec<f64> = periods
            .iter()
            .map(|p| p.tot)
            .filter(|t| t.is_finite())
            .collect();
        assert!(
            v.len() + 2 >= periods.len(),
            "{} RPDOs on the wire",
            v.len()
        );
        quantile(&v, 0.5)
    };
    let median_sc = quantile(&periods.iter().map(|p| p.tau_sc).collect::<Vec<_>>(), 0.5);
    let sim_periods = (3.0 / H).ceil() as usize + 1;
    let (mut sc, mut ca) = (
        vec![median_sc; sim_periods],
        vec![median_tot - median_sc; sim_periods],
    );
    for p in periods.iter().filter(|p| p.n < sim_periods) {
        let tot = if p.tot.is_finite() { p.tot } else { median_tot };
        let late = (p.t_sync - grid0 - p.n as i64 * h_ns) as f64 * 1e-9;
        sc[p.n] = p.tau_sc;
        ca[p.n] = (late + tot - p.tau_sc).max(0.0);
    }
    let network = format!(
        "[network.sc]\ndelay = {}\n[network.ca]\ndelay = {}\n\n",
        replay(&sc),
        replay(&ca)
    );
    let lc = LoopConfig::from_toml_str(&loop_text(&network)).expect("loop config");
    let sim = dsmc_can::sim::simulate(&lc, None).expect("dsmc sim");
    let band = 0.02;
    let ts: Vec<f64> = sim.rows.iter().map(|r| r.t).collect();
    let es: Vec<f64> = sim.rows.iter().map(|r| r.e).collect();
    let ss = settling_time(&ts, &es, band)
        .expect("metric")
        .expect("the simulation settles");
    // the simulated plant at any instant (its inter-sample grid, h/600 apart)
    let y_sim = |t: f64| {
        let f = &sim.fine;
        let i = f.partition_point(|r| r.t < t).clamp(1, f.len() - 1);
        let (a, b) = (&f[i - 1], &f[i]);
        a.y + (b.y - a.y) * ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0)
    };
    let late = |p: &Period| (p.t_sync - grid0 - p.n as i64 * h_ns) as f64 * 1e-9;
    // tolerance: the bus is compared with the simulation at the instant it
    // sampled (n h + its SYNC's lateness); what is left is what the
    // estimator made of the earlier samples, each off the grid by up to
    // o_max: q + max|ω_sim| o_max (the motion over the largest offset of a
    // SYNC, counted by its index from k0's, until the simulation settled + h)
    let w_max = sim.rows.iter().map(|r| r.x[0].abs()).fold(0.0, f64::max);
    let row0 = periods[0].row;
    let until = grid0 + ((ss + H) * 1e9) as i64;
    let o_max = d[row0..]
        .iter()
        .enumerate()
        .take_while(|(_, r)| r.t <= until)
        .map(|(i, r)| ((r.t - grid0 - i as i64 * zeta_ns) as f64 * 1e-9).abs())
        .fold(0.0, f64::max);
    let q = 2e-3;
    let tol = q + w_max * o_max;
    let err = |shift: usize| {
        let mut worst: (f64, usize) = (0.0, 0);
        for p in periods.iter().filter(|p| p.n + 1 < sim.rows.len()) {
            let Some(r) = d.get(p.row + shift) else {
                continue;
            };
            let e = (r.theta - y_sim(p.n as f64 * H + late(p))).abs();
            if e > worst.0 {
                worst = (e, p.n);
            }
        }
        worst
    };
    let (worst, at) = err(0);
    // the same comparison one drive row (one SYNC, zeta) later: what a
    // misaligned row would give
    let (shifted, _) = err(1);
    for p in periods.iter().take(6) {
        eprintln!(
            "k0+{}: bus theta {:.4}, sim y {:.4} (at the same instant); tau_sc {:.3} ms, SYNC -> RPDO {:.3} \
             ms, SYNC late {:.3} ms",
            p.n,
            p.theta,
            y_sim(p.n as f64 * H + late(p)),
            p.tau_sc * 1e3,
            p.tot * 1e3,
            late(p) * 1e3
        );
    }
    eprintln!(
        "trajectory: max |theta_bus - y_sim| = {worst:.4} rad at k0+{at}, tolerance {tol:.4} rad ({q} + \
         {w_max:.2} rad/s * {:.3} ms); one SYNC row off: {shifted:.4} rad; medians tau_sc {:.3} ms, SYNC -> \
         RPDO {:.3} ms",
        o_max * 1e3,
        median_sc * 1e3,
        median_tot * 1e3
    );
    assert!(
        worst <= tol,
        "max |theta_bus - y_sim| = {worst} rad at k0+{at} > {tol} ({skipped} SYNCs skipped)\n{logs}"
    );
    assert!(
        shifted > 3.0 * worst,
        "the period-start rows fit the simulation no better than the rows one SYNC later: {worst} vs \
         {shifted} rad"
    );

    // --- settling (2 % of the unit step), from the first control instant
    let tb: Vec<f64> = periods.iter().map(|p| p.n as f64 * H).collect();
    let eb: Vec<f64> = periods.iter().map(|p| p.theta - 1.0).collect();
    let sb = settling_time(&tb, &eb, band)
        .expect("metric")
        .unwrap_or_else(|| panic!("the bus loop never settles\n{logs}"));
    eprintln!("settling (2 %): bus {sb:.3} s, sim {ss:.3} s");
    assert!(
        (sb - ss).abs() <= 3.0 * H,
        "settling bus {sb:.3} s vs sim {ss:.3} s (tolerance 3 h)"
    );
    for p in periods.iter().filter(|p| p.n as f64 * H >= ss + 3.0 * H) {
        assert!(
            (p.theta - 1.0).abs() <= band,
            "bus |e| = {} > {band} at k0+{}",
            (p.theta - 1.0).abs(),
            p.n
        );
    }
    assert!(!master_err.contains("panicked") && !drive_err.contains("panicked"));
}
