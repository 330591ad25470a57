//! Section 3: wake-up lateness of [`PeriodicTimer`] (absolute deadlines,
//! `clock_nanosleep(TIMER_ABSTIME)`) at h = 1, 5, 30 ms, with and without the
//! `--rt` settings ([`RtRequest`]: SCHED_FIFO 80 + mlockall), cyclictest-style:
//! the distribution of woke − scheduled. Anchor: `cyclictest` (rt-tests) with the
//! same interval and duration when it is installed, else the goal.

use std::process::Command;
use std::time::Duration;

use super::{Machine, Options, Row, Section, Summary};
use crate::rt::{PeriodicTimer, RtRequest};

/// SCHED_FIFO priority used for the `--rt` runs.
pub const RT_PRIORITY: i32 = 80;

/// Lateness samples (µs) and missed periods of one run, on a fresh thread.
fn run_timer(h: Duration, total: Duration, rt: bool) -> Result<(Vec<f64>, u64, String), String> {
    std::thread::spawn(move || {
        let mut rt_state = String::from("normal scheduling");
        if rt {
            let req = RtRequest {
                priority: Some(RT_PRIORITY),
                lock_memory: true,
                cpu: None,
            };
            match req.apply() {
                Ok(rep) if rep.warnings.is_empty() => {
                    rt_state = format!("--rt applied: {:?}", rep.applied)
                }
                Ok(rep) => {
                    rt_state = format!(
                        "--rt partly refused: applied {:?}; refused: {}",
                        rep.applied,
                        rep.warnings
                            .iter()
                            .map(|w| format!("{:?} ({})", w.step, w.errno))
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                }
                Err(e) => rt_state = format!("--rt refused: {e}"),
            }
        }
        let mut t = PeriodicTimer::new(h).map_err(|e| e.to_string())?;
        let n = (total.as_nanos() / h.as_nanos()).max(1) as usize;
        let mut late = Vec::with_capacity(n);
        let mut missed = 0;
        for _ in 0..n {
            let tick = t.wait().map_err(|e| e.to_string())?;
            late.push(tick.lateness.as_nanos() as f64 / 1e3);
            missed += tick.missed_periods;
        }
        if rt {
            // undo mlockall so later sections run as without --rt
            let _ = nix::sys::mman::munlockall();
        }
        Ok((late, missed, rt_state))
    })
    .join()
    .map_err(|_| "timer thread panicked".to_string())?
}

/// Run cyclictest with a latency histogram; returns per-µs lateness samples
/// expanded from the histogram (overflows as +∞, which `Summary` drops, counted apart).
fn run_cyclictest(h: Duration, total: Duration, rt: bool) -> Result<(Vec<f64>, u64), String> {
    let loops = (total.as_nanos() / h.as_nanos()).max(1);
    let interval_us = h.as_micros();
    let hist_max = (interval_us.max(1000) * 4).min(100_000);
    let mut cmd = Command::new("cyclictest");
    cmd.args(["-q", "--default-system", "-t", "1"])
        .arg(format!("-i{interval_us}"))
        .arg(format!("-l{loops}"))
        .arg(format!("-h{hist_max}"));
    if rt {
        cmd.arg(format!("-p{RT_PRIORITY}")).arg("-m");
    }
    let out = cmd.output().map_err(|e| format!("cyclictest: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "cyclictest failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut samples = Vec::new();
    let mut overflows = 0u64;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            overflows = rest
                .split_whitespace()
                .next()
                .and_then(|v| v.parse().ok())
                .unwrap_or(0);
            continue;
        }
        if line.starts_with('#') {
            continue;
        }
        let mut it = line.split_whitespace();
        let (Some(b), Some(c)) = (it.next(), it.next()) else {
            continue;
        };
        let (Ok(b), Ok(c)) = (b.parse::<u64>(), c.parse::<u64>()) else {
            continue;
        };
        for _ in 0..c {
            samples.push(b as f64);
        }
    }
    for _ in 0..overflows {
        samples.push(hist_max as f64);
    }
    if samples.is_empty() {
        return Err("cyclictest printed no histogram".into());
    }
    Ok((samples, overflows))
}

fn have_cyclictest() -> bool {
    Command::new("cyclictest").arg("--help").output().is_ok()
}

pub fn run(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("timer", super::title_of("timer"), machine);
    let total = if opts.quick {
        Duration::from_millis(1500)
    } else {
        Duration::from_secs(10)
    };
    let cyc = have_cyclictest();
    sec.notes.push(format!(
        "Lateness = woke − scheduled per tick of `rt::PeriodicTimer` (absolute deadlines start + k·h), {:.1} \
            s per run. \
         `--rt` = SCHED_FIFO {RT_PRIORITY} + mlockall via `rt::RtRequest::apply`. Anchor: {}.",
        total.as_secs_f64(),
        if cyc { "`cyclictest -q --default-system -t 1 -i h -l N -h max` (rt-tests; clock_nanosleep \
            TIMER_ABSTIME like ours; `-p 80 -m` with --rt; `--default-system` so it does not tune power \
                management, which our timer does not either), same h and duration, histogram in 1 µs \
                    bins" } else { "the goal p99 ≤ 100 µs (cyclictest not installed: `apt-get install \
                        rt-tests`)" }
    ));
    if machine.label == "vm" {
        sec.notes.push(
            "Inside the qemu TCG VM: timer interrupts are emulated in software; expect far worse \
            figures than natively."
                .into(),
        );
    }
    for h_ms in [1u64, 5, 30] {
        let h = Duration::from_millis(h_ms);
        for rt in [false, true] {
            let tag = if rt { "--rt" } else { "no --rt" };
            let name = format!("PeriodicTimer h = {h_ms} ms, {tag}");
            let (anchor_name, anchor) = if cyc {
                match run_cyclictest(h, total, rt) {
                    Ok((s, ov)) => (
                        format!(
                            "cyclictest{}{}",
                            if rt { " -p80 -m" } else { "" },
                            if ov > 0 {
                                format!(" ({ov} overflows)")
                            } else {
                                String::new()
                            }
                        ),
                        Summary::of(&s).map(|x| x.p99),
                    ),
                    Err(e) => {
                        sec.notes.push(format!("h = {h_ms} ms {tag}: {e}"));
                        ("goal ≤ 100 µs".to_string(), Some(100.0))
                    }
                }
            } else {
                ("goal ≤ 100 µs".to_string(), Some(100.0))
            };
            match run_timer(h, total, rt) {
                Ok((late, missed, state)) => {
                    let mut row = Row::dist(name, "µs", Summary::of(&late)).against(
                        anchor_name,
                        anchor,
                        "p99",
                    );
                    let mut note = if rt { state } else { String::new() };
                    if missed > 0 {
                        if !note.is_empty() {
                            note.push_str("; ");
                        }
                        note.push_str(&format!("{missed} periods missed"));
                    }
                    if !note.is_empty() {
                        row = row.note(note);
                    }
                    sec.rows.push(row);
                }
                Err(e) => sec
                    .rows
                    .push(Row::dist(name, "µs", None).note(format!("failed: {e}"))),
            }
        }
    }
    sec
}
