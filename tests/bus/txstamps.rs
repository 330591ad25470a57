//! Kernel TX timestamps in the loop daemons (`can.tx_stamps`, issue 16 item
//! 3): with them on, the controller's and the plant's stop summaries report,
//! from the kernel's `SND` stamps on the socket error queue, how long each
//! command and sample took from write(2) to the driver and from the instant it
//! answers (the sample's RX stamp; the sampling instant k h) to the driver,
//! naming the clock. Checked by behaviour: every frame's stamp is matched, the
//! figures are non-negative and ordered (the reference instant precedes the
//! write), and with the option off no stamp line appears.

use std::time::Duration;

use crate::harness::*;

/// (count, write → TX p50, reference → TX p50, the line) from a daemon's
/// stamp line.
fn stamp_line(log: &str, who: &str) -> Option<(u64, f64, f64, String)> {
    let line = log
        .lines()
        .find(|l| l.contains(&format!("{who}: kernel TX stamps (")))?
        .to_string();
    let first_word = |s: &str| s.split_whitespace().next().unwrap_or("").to_string();
    let count = first_word(&line[line.find(")) of ")? + 6..]).parse().ok()?;
    // "write -> TX p50 W us, ...; <reference> -> TX p50 R us, ..."
    let p50s: Vec<f64> = line
        .match_indices("-> TX p50 ")
        .filter_map(|(i, m)| first_word(&line[i + m.len()..]).parse().ok())
        .collect();
    let [write, reference] = p50s[..] else {
        panic!("two p50 figures expected: {line}")
    };
    Some((count, write, reference, line))
}

fn run_loop(stamps: bool) -> (String, String) {
    let (plant_err, ctl_err, _) = run_loop_with(stamps, &[]);
    (plant_err, ctl_err)
}

/// The loop with `plant_args` for the plant: (plant log, controller log,
/// the controller's τsc of every sampled row, s).
fn run_loop_with(stamps: bool, plant_args: &[&str]) -> (String, String, Vec<f64>) {
    let layer = format!("[can]\ntx_stamps = {stamps}\n");
    let run = LoopRun::new(&bus_loop("bus test: DC motor, kernel TX stamps", &[&layer]));
    let ctl_csv = run.path("ctl.csv");
    let ctl = run.daemon(
        "controller",
        "controller",
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let mut args = vec!["--duration", "60"];
    args.extend_from_slice(plant_args);
    let (plant, plant_csv) = run.plant_traced(&args);
    wait_until(
        "60 rows with an applied command",
        Duration::from_secs(90),
        &[&ctl, &plant],
        || csv_rows(&plant_csv).len() >= 60,
    );
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    ctl.signal(libc::SIGTERM);
    let ctl_err = ctl.finish();
    let tau_sc = csv_rows(&ctl_csv)
        .iter()
        .filter(|r| r.get("kind").is_some_and(|k| k == "sample"))
        .filter_map(|r| r.get("tau_sc")?.parse::<f64>().ok())
        .collect();
    (plant_err, ctl_err, tau_sc)
}

#[test]
fn daemons_report_kernel_tx_stamps_of_every_frame_when_asked() {
    let (plant_err, ctl_err) = run_loop(true);
    for (who, log, min) in [("controller", &ctl_err, 50), ("plant", &plant_err, 100)] {
        let (count, write, reference, line) = stamp_line(log, who)
            .unwrap_or_else(|| panic!("no TX stamp line from the {who}\n{log}"));
        eprintln!("{line}");
        assert!(count >= min, "{who}: {count} stamped frames\n{line}");
        assert!(
            line.contains("kernel software stamp"),
            "{who}: the clock is named\n{line}"
        );
        assert!(
            write >= 0.0 && reference >= write,
            "{who}: write {write} us, reference {reference} us\n{line}"
        );
        assert!(line.contains("never sent 0"), "{who}: {line}");
        // STATUS frames are stamped too: counted apart, not as our frames
        let missing: u64 = line[line.find("missing ").expect("missing") + 8..]
            .split(';')
            .next()
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(
            missing * 10 <= count,
            "{who}: {missing} of {count} frames without a stamp\n{line}"
        );
    }
    assert!(!plant_err.contains("panicked") && !ctl_err.contains("panicked"));
}

#[test]
fn without_the_option_no_stamp_is_read() {
    let (plant_err, ctl_err) = run_loop(false);
    assert!(stamp_line(&ctl_err, "controller").is_none(), "{ctl_err}");
    assert!(stamp_line(&plant_err, "plant").is_none(), "{plant_err}");
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// The plant's `sampling ahead` summary figure after `label`.
fn ahead_count(log: &str, label: &str) -> Option<u64> {
    let line = log
        .lines()
        .find(|l| l.contains("plant: sampling ahead ("))?;
    let rest = &line[line.find(label)? + label.len()..];
    rest.split_whitespace()
        .next()?
        .trim_matches(|c| c == ',' || c == ')')
        .parse()
        .ok()
}

/// `--sample-lead auto` (issue 13 item 3): the samples are computed ahead and
/// written at kh; the stop summary names the calibrated lead. The figures
/// (sampling instant → kernel TX stamp, the controller's τsc) are printed
/// beside those of the same loop sampling the usual way, run just before.
#[test]
fn sampling_ahead_auto_computes_samples_before_kh_and_reports_its_lead() {
    let (off_err, _, off_tau) = run_loop_with(true, &[]);
    let (plant_err, ctl_err, tau) = run_loop_with(true, &["--sample-lead", "auto"]);
    let (_, _, off_ref, off_line) = stamp_line(&off_err, "plant").expect("stamp line, off");
    let (count, write, reference, line) = stamp_line(&plant_err, "plant")
        .unwrap_or_else(|| panic!("no TX stamp line from the plant\n{plant_err}"));
    let ahead = plant_err
        .lines()
        .find(|l| l.contains("plant: sampling ahead (auto): lead "))
        .unwrap_or_else(|| panic!("no sampling-ahead summary\n{plant_err}"));
    eprintln!(
        "usual sampling: {off_line}\n  controller tau_sc p50 {:.3} ms",
        median(off_tau) * 1e3
    );
    eprintln!(
        "sampling ahead: {line}\n  {ahead}\n  controller tau_sc p50 {:.3} ms",
        median(tau.clone()) * 1e3
    );
    eprintln!("sampling instant -> TX p50: usual {off_ref:.0} us, ahead {reference:.0} us");
    let samples = number_after(&plant_err, "plant: stopped after", "plant: stopped after")
        .expect("sample count");
    let prepared = ahead_count(&plant_err, "samples computed ahead ").expect("computed ahead");
    assert!(count >= 100 && write >= 0.0 && reference >= write, "{line}");
    // every sample is computed ahead or taken the usual way (counted): how
    // many of each depends on the machine's load, the sum does not
    let usual = ahead_count(&plant_err, "taken the usual way ").expect("usual way");
    assert!(
        prepared + usual == samples,
        "{prepared} computed ahead, {usual} the usual way, of {samples}\n{ahead}"
    );
    assert!(
        tau.len() >= 50 && tau.iter().all(|t| (0.0..0.03).contains(t)),
        "{tau:?}"
    );
    assert!(!plant_err.contains("panicked") && !ctl_err.contains("panicked"));
}

/// A test controller answering each sample just before the next sampling
/// instant, inside the plant's lead window (`--sample-lead 7000`): every
/// sensor frame's stamp lies on the plant's kh grid, carries the trace's
/// state of that instant, and the trace follows the exact physics with each
/// command switching the input at its kernel RX time, also the commands
/// that arrived after the sample was computed (corrected, counted).
#[test]
fn samples_ahead_carry_the_state_at_kh_and_late_commands_act_at_their_rx_time() {
    use dsmc_can::can::{self, BusOptions, CanBus, CommandFrame, IdMap, Message, RxEvent};
    use dsmc_can::closedloop::trace::read_trace;
    use dsmc_can::control::discretize::Propagator;
    const H_NS: i64 = 30_000_000;
    const BEFORE_KH_NS: i64 = 3_000_000;
    let run = LoopRun::new(&bus_loop(
        "bus test: DC motor, sampling ahead",
        &["[can]\ntx_stamps = true\n"],
    ));
    let cfg = dsmc_can::config::LoopConfig::from_file(&run.config).expect("config");
    let (_, sim_plant) = dsmc_can::closedloop::plant_models(&cfg).expect("plant");
    let prop = Propagator::new(&sim_plant, cfg.timing.h).expect("propagator");
    let map = IdMap::default();
    let mon = CanBus::open(run.iface(), BusOptions::default()).expect("monitor");
    let tx = CanBus::open(
        run.iface(),
        BusOptions {
            filters: Some(vec![]),
            ..BusOptions::default()
        },
    )
    .expect("sender");
    let (plant, trace_path) = run.plant_traced(&["--duration", "60", "--sample-lead", "7000"]);
    // seq → (stamp ns, values); command sample_ref → RX ns
    let mut samples: std::collections::HashMap<u8, (i64, [Option<f32>; 2])> = Default::default();
    let mut cmd_rx: Vec<(u8, i64)> = Vec::new();
    let mut answered = std::collections::HashSet::new();
    let mut cmd_seq = 0u8;
    let started = std::time::Instant::now();
    while cmd_rx.len() < 200 && started.elapsed() < Duration::from_secs(50) {
        let Ok(Some(RxEvent::Frame(rx))) = mon.recv(Some(Duration::from_millis(100))) else {
            continue;
        };
        match Message::decode_frame(&rx.frame, &map) {
            Ok(Message::Sensor(f)) if f.index < 2 => {
                let e = samples
                    .entry(f.seq)
                    .or_insert((can::unwrap_stamp_ns(f.t_us, rx.t_rx_ns), [None; 2]));
                e.1[usize::from(f.index)] = Some(f.value);
                if e.1.iter().all(Option::is_some) && answered.insert(f.seq) {
                    // answer just before the next sampling instant
                    let due = e.0 + H_NS - BEFORE_KH_NS;
                    let wait = due - can::now_realtime_ns();
                    if wait > 0 {
                        std::thread::sleep(Duration::from_nanos(wait as u64));
                    }
                    let u = if f.seq % 2 == 0 { 0.6 } else { -0.4 };
                    let c = CommandFrame {
                        seq: cmd_seq,
                        index: 0,
                        sample_ref: f.seq & 0x0F,
                        t_us: can::stamp_us(can::now_realtime_ns()),
                        u,
                    };
                    cmd_seq = cmd_seq.wrapping_add(1);
                    tx.send(&c.encode(&map).expect("encode")).expect("send");
                }
            }
            Ok(Message::Command(c)) => cmd_rx.push((c.sample_ref, rx.t_rx_ns)),
            _ => {}
        }
    }
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    let rows = read_trace(std::io::BufReader::new(
        std::fs::File::open(&trace_path).expect("trace"),
    ))
    .expect("trace parses")
    .1;
    // 1. stamps on the grid: consecutive samples exactly h apart
    let mut seqs: Vec<u8> = samples.keys().copied().collect();
    seqs.sort_unstable();
    assert!(samples.len() >= 60, "{} samples seen", samples.len());
    let first = u64::from(seqs[0]);
    let t0 = samples[&seqs[0]].0;
    for r in &rows {
        let Some((stamp, v)) = samples.get(&(r.k as u8)) else {
            continue;
        };
        assert!(r.k < 256, "a short run: seq is k");
        // the µs stamp of t0 + k h (t0 is on the µs grid up to < 1 µs)
        assert!(
            (stamp - t0 - (r.k - first) as i64 * H_NS).abs() < 1_000,
            "sample {}: stamp {} ns off the grid",
            r.k,
            stamp - t0 - (r.k - first) as i64 * H_NS
        );
        // 2. the frame carries the trace's state of that instant
        for (i, vi) in v.iter().enumerate() {
            assert_eq!(*vi, Some(r.x[i] as f32), "sample {} x[{i}]", r.k);
        }
    }
    // 3. exact physics between samples, each command at its RX time
    let (mut checked, mut in_window) = (0, 0);
    for w in rows.windows(3) {
        let (prev, cur, next) = (&w[0], &w[1], &w[2]);
        let Some(&(stamp, _)) = samples.get(&(cur.k as u8)) else {
            continue;
        };
        let here: Vec<i64> = cmd_rx
            .iter()
            .filter(|(_, t)| *t > stamp && *t <= stamp + H_NS)
            .map(|(_, t)| *t)
            .collect();
        if here.len() != 1 || prev.lost_ca || cur.lost_ca {
            continue;
        }
        let d = (here[0] - stamp) as f64 * 1e-9;
        let pred = |d: f64| {
            let mut x = [cur.x[0], cur.x[1]];
            prop.advance(&mut x, prev.u_a, 0.0, d).expect("advance");
            prop.advance(&mut x, cur.u_a, 0.0, cfg.timing.h - d)
                .expect("advance");
            x
        };
        // the stamp is kh floored to the µs: the RX offset is within 1 µs
        let (a, b) = (pred(d), pred(d - 1e-6));
        for i in 0..2 {
            let tol = (a[i] - b[i]).abs() + 1e-9 * (1.0 + a[i].abs());
            assert!(
                (next.x[i] - a[i]).abs() <= tol,
                "period {}: x[{i}] = {} but the physics with the command at +{:.1} us gives {} (tol {tol:e})",
                cur.k,
                next.x[i],
                d * 1e6,
                a[i]
            );
        }
        checked += 1;
        in_window += usize::from(H_NS - (here[0] - stamp) < 7_000_000);
    }
    let corrected = ahead_count(&plant_err, "corrected for a command in the window ")
        .unwrap_or_else(|| panic!("no sampling-ahead summary\n{plant_err}"));
    eprintln!(
        "{checked} periods checked against the physics, {in_window} with the command in the last 7 ms; {}",
        plant_err
            .lines()
            .find(|l| l.contains("sampling ahead"))
            .unwrap_or("")
    );
    // how many periods qualify depends on the load (this thread's wake-ups)
    assert!(checked >= 10, "{checked} periods checked\n{plant_err}");
    assert!(
        corrected >= 1 && in_window >= 1,
        "corrected {corrected}, in window {in_window}\n{plant_err}"
    );
    assert!(!plant_err.contains("panicked"), "{plant_err}");
}
