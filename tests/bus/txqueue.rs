//! A full transmit queue (issue 16, item 2): ENOBUFS/EAGAIN never blocks the
//! controller's loop; the newest command replaces the one waiting (latest
//! wins, `LatestSlot`), counted in its stop summary.
//!
//! First the fact the issue assumed, re-measured: does a tiny `txqueuelen`
//! make vcan's queue fill? vcan's transmit function never stops its queue
//! (it hands each frame straight back), so the qdisc never holds a frame
//! and a flood sees no full queue at any txqueuelen: the first test prints
//! what it measured for 0, 1, 2 and 10. What does back up is a qdisc that
//! holds frames: a `prio` qdisc whose band for COMMAND_0 (`basic match
//! canid(sff 0x104)`, em_canid) is a `tbf` that lets out one 16-byte frame
//! per ~53 ms and holds at most 2, so at one command per 30 ms the
//! controller meets ENOBUFS while every other frame passes untouched.

use std::time::Duration;

use dsmc_can::can::{BusOptions, CanBus, CommandFrame, IdMap};

use crate::common::*;
use crate::harness::*;

const LIMIT: Duration = Duration::from_secs(60);

/// Frames a raw socket gets into vcan flat out, by txqueuelen: (sent, queue
/// full) of `n` non-blocking attempts each.
#[test]
fn txq_vcan_alone_never_reports_a_full_queue_at_any_txqueuelen() {
    let v = TempVcan::new();
    let bus = CanBus::open(&v.name, BusOptions::default()).expect("raw socket");
    let map = IdMap::default();
    let frame = CommandFrame {
        seq: 0,
        index: 0,
        sample_ref: 0,
        t_us: 1,
        u: 0.5,
    }
    .encode(&map)
    .expect("frame");
    let n = 20_000;
    let mut report = Vec::new();
    for qlen in ["10", "2", "1", "0"] {
        run_ok("ip", &["link", "set", "dev", &v.name, "txqueuelen", qlen]);
        let before = bus.stats().tx_enobufs;
        let (mut sent, mut full) = (0u64, 0u64);
        for _ in 0..n {
            match bus.try_send(&frame) {
                Ok(Some(_)) => sent += 1,
                Ok(None) => full += 1,
                Err(e) => panic!("txqueuelen {qlen}: send failed: {e}"),
            }
        }
        assert_eq!(sent + full, n, "every attempt returned at once");
        assert_eq!(bus.stats().tx_enobufs - before, full, "counted in BusStats");
        report.push(format!("txqueuelen {qlen}: {sent} sent, {full} queue full"));
    }
    eprintln!("vcan flood of {n} frames each: {}", report.join("; "));
}

/// The qdisc of the module doc on the loop's interface: COMMAND_0 through a
/// tbf that holds 2 frames and drains one per ~53 ms, the rest unshaped.
fn shape_commands(iface: &str) {
    run_ok(
        "tc",
        &[
            "qdisc", "add", "dev", iface, "root", "handle", "1:", "prio", "bands", "3", "priomap",
            "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1", "1",
        ],
    );
    run_ok(
        "tc",
        &[
            "qdisc", "add", "dev", iface, "parent", "1:1", "handle", "10:", "tbf", "rate",
            "2400bit", "burst", "32", "limit", "32",
        ],
    );
    run_ok(
        "tc",
        &[
            "filter",
            "add",
            "dev",
            iface,
            "parent",
            "1:",
            "basic",
            "match",
            "canid(sff 0x104)",
            "flowid",
            "1:1",
        ],
    );
}

/// With the command queue backed up the controller never blocks: it keeps
/// stepping every period (CSV rows of kind `sample` keep coming), its stop
/// summary counts the full queue and the commands replaced by a newer one,
/// and the plant still applies commands (those the qdisc lets out).
#[test]
fn txq_full_command_queue_newest_replaces_pending_loop_keeps_running() {
    let run = LoopRun::new(&bus_loop("bus txq: DC motor", &[]));
    shape_commands(run.iface());
    let (ctl, ctl_csv) = run.controller_logged(&[]);
    let (plant, _trace) = run.plant_traced(&[]);
    wait_samples(&ctl_csv, 100, LIMIT, &[&ctl, &plant]);
    let stats = run_ok("tc", &["-s", "qdisc", "show", "dev", run.iface()]);
    eprintln!("{}", String::from_utf8_lossy(&stats.stdout));
    let plant_err = plant.stop();
    let ctl_err = ctl.stop();
    let anchor = "controller: stopped";
    let full = number_after(&ctl_err, anchor, "transmit queue full ").expect("queue full count");
    let replaced = number_after(&ctl_err, anchor, "commands replaced by a newer one ")
        .expect("replaced count");
    let commands = number_after(&ctl_err, anchor, "commands ").expect("commands");
    eprintln!("controller: {commands} commands, queue full {full} times, {replaced} replaced");
    assert!(full > 0, "the queue never filled:\n{ctl_err}");
    assert!(replaced > 0, "no command replaced:\n{ctl_err}");
    assert!(replaced < commands, "{ctl_err}");
    let applied =
        number_after(&plant_err, "plant: stopped", "commands applied ").expect("commands applied");
    assert!(
        applied >= 20,
        "the plant applied {applied} commands:\n{plant_err}"
    );
    assert!(!ctl_err.contains("panicked") && !plant_err.contains("panicked"));
}
