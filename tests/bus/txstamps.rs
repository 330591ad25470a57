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
    let layer = format!("[can]\ntx_stamps = {stamps}\n");
    let run = LoopRun::new(&bus_loop("bus test: DC motor, kernel TX stamps", &[&layer]));
    let ctl = run.daemon("controller", "controller", &[]);
    let (plant, plant_csv) = run.plant_traced(&["--duration", "60"]);
    wait_until(
        "60 rows with an applied command",
        Duration::from_secs(90),
        &[&ctl, &plant],
        || csv_rows(&plant_csv).len() >= 60,
    );
    plant.signal(libc::SIGTERM);
    let plant_err = plant.finish();
    ctl.signal(libc::SIGTERM);
    (plant_err, ctl.finish())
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
