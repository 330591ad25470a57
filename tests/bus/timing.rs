//! Issue 13 on real SocketCAN: the gateway's `--release txtime` (SO_TXTIME +
//! fq) against its timer, seen by the daemons and by a cangw hop.
//!
//! Behaviour, not time: the tolerances are loose ratios (stated at each
//! check) because the VM's timing on a shared host is noisy.

use std::time::Duration;

use dsmc_can::can::{BusOptions, CanBus, RxEvent};
use dsmc_can::closedloop::trace::read_trace;

use crate::common::*;
use crate::harness::*;

/// One daemon loop at a time (timing-sensitive, like e2e.rs).
static ONE_LOOP: std::sync::Mutex<()> = std::sync::Mutex::new(());

const DELAY_S: f64 = 0.0064;

fn loop_toml() -> String {
    bus_loop(
        "bus timing: DC motor behind a 6.4 ms gateway",
        &[&format!(
            "[network.sc]\ndelay = {{ kind = \"constant\", value = {DELAY_S} }}\n\
             [network.ca]\ndelay = {{ kind = \"constant\", value = {DELAY_S} }}\n"
        )],
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty(), "no values");
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn num(r: &std::collections::HashMap<String, String>, k: &str) -> f64 {
    r.get(k)
        .unwrap_or_else(|| panic!("column {k}"))
        .parse()
        .unwrap_or(f64::NAN)
}

/// The plant on a, the gateway a<->b with `--release <release>`, the
/// controller on b; returns (τsc median, τca median, gateway stderr,
/// controller stderr).
fn run_loop(release: &str) -> (f64, f64, String, String) {
    let run = LoopRun::new(&loop_toml());
    let b = TempVcan::new();
    let gw = run.gateway("gateway", &b.name, &["--release", release]);
    let ctl_csv = run.path("ctl.csv");
    let ctl = run.daemon_on(
        "controller",
        "controller",
        &b.name,
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let (plant, plant_csv) = run.plant_traced(&["--duration", "4"]);
    wait_until(
        "the plant's 4 s run",
        Duration::from_secs(120),
        &[&ctl, &plant, &gw],
        || !plant.alive(),
    );
    let plant_err = plant.finish();
    let ctl_err = ctl.stop();
    let gw_err = gw.stop();
    let tsc: Vec<f64> = csv_rows(&ctl_csv)
        .iter()
        .filter(|r| r["kind"] == "sample")
        .map(|r| num(r, "tau_sc"))
        .filter(|t| t.is_finite())
        .collect();
    let f = std::fs::File::open(&plant_csv).expect("plant trace");
    let rows = read_trace(std::io::BufReader::new(f))
        .expect("trace parses")
        .1;
    let tca: Vec<f64> = rows
        .iter()
        .filter(|r| !r.lost_ca)
        .map(|r| r.tau_ca)
        .filter(|t| t.is_finite())
        .collect();
    assert!(
        tsc.len() >= 60 && tca.len() >= 60,
        "--release {release}: {} tau_sc and {} tau_ca values\ncontroller:\n{ctl_err}\nplant:\n{plant_err}\n\
         gateway:\n{gw_err}",
        tsc.len(),
        tca.len()
    );
    (median(tsc), median(tca), gw_err, ctl_err)
}

/// fq must be loadable and settable here (root in the VM).
fn fq_available() -> bool {
    let _ = std::process::Command::new("modprobe")
        .arg("sch_fq")
        .status();
    let t = TempVcan::new();
    let ok = std::process::Command::new("tc")
        .args(["qdisc", "replace", "dev", &t.name, "root", "fq"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("SKIP-WORTHY: sch_fq not usable here");
    }
    ok
}

/// τsc (controller) and τca (plant actuator) are the same, within noise,
/// whether the gateway releases with its timer or hands frames to fq with
/// SO_TXTIME, whose txtime would otherwise be every receiver's RX stamp
/// (a 1970 date in CLOCK_MONOTONIC). Tolerance: each median ≥ the configured
/// 6.4 ms − 0.2 ms (a delay can only be longer than configured) and the txtime
/// run's ≤ 1.6 × the timer run's. No lower bound against the timer run: its
/// timer wakes late (its τsc median was 12.0 ms against txtime's 9.4 ms in one
/// CI run), while fq releases close to the due instant.
#[test]
fn tau_sc_and_tau_ca_stay_true_when_the_gateway_uses_txtime() {
    let _one = ONE_LOOP.lock().unwrap_or_else(|e| e.into_inner());
    assert!(
        fq_available(),
        "sch_fq is needed for this test (Debian kernel module)"
    );
    let (sc_t, ca_t, gw_t, _) = run_loop("timer");
    let (sc_x, ca_x, gw_x, ctl_x) = run_loop("txtime");
    eprintln!(
        "tau_sc median: timer {:.3} ms, txtime {:.3} ms; tau_ca median: timer {:.3} ms, txtime {:.3} ms",
        sc_t * 1e3,
        sc_x * 1e3,
        ca_t * 1e3,
        ca_x * 1e3
    );
    assert_eq!(gw_t.matches(": timer (timerfd").count(), 2, "{gw_t}");
    assert_eq!(
        gw_x.matches(": txtime (SO_TXTIME + fq)").count(),
        2,
        "{gw_x}"
    );
    for (what, t, x) in [("tau_sc", sc_t, sc_x), ("tau_ca", ca_t, ca_x)] {
        assert!(
            x >= DELAY_S - 2e-4 && t >= DELAY_S - 2e-4,
            "{what}: timer {t} s, txtime {x} s, configured {DELAY_S} s"
        );
        assert!(x <= 1.6 * t, "{what}: txtime {x} s against timer {t} s");
    }
    assert!(!ctl_x.contains("panicked"), "{ctl_x}");
}

/// The pitfall itself, and its correction: a frame the gateway hands to fq
/// arrives with a kernel RX stamp that is its txtime; `CanBus` replaces it
/// (counted in `rx_txtime_stamps`) by the read instant: after the send,
/// never in 1970. A cangw hop clears the stamp, so its far side sees the true
/// arrival, which is never before the requested delay (fq never sends early).
#[test]
fn txtime_stamps_are_replaced_and_counted_and_cangw_gives_the_true_instant() {
    let _one = ONE_LOOP.lock().unwrap_or_else(|e| e.into_inner());
    assert!(fq_available(), "sch_fq is needed for this test");
    let (a, b, c) = (TempVcan::new(), TempVcan::new(), TempVcan::new());
    // a config file for the gateway (the interfaces come from the flags)
    let run = LoopRun::new(&loop_toml());
    let open = |i: &str| {
        CanBus::open(
            i,
            BusOptions {
                error_frames: false,
                ..BusOptions::default()
            },
        )
        .expect("socket")
    };
    let on_b = open(&b.name);
    let on_c = open(&c.name);
    run_ok("cangw", &["-A", "-s", &b.name, "-d", &c.name, "-e"]);
    let gw = start_daemon(
        &run.config,
        &run.path("gw.err"),
        "gateway",
        "gateway",
        &["--a", &a.name, "--b", &b.name],
        &[
            "--release",
            "txtime",
            "--delay-ab",
            "5ms",
            "--reports",
            "none",
        ],
        &b.name,
    );
    let tx = open(&a.name);
    let n = 40;
    let mut sent_ns = Vec::new();
    for i in 0..n {
        let f = dsmc_can::can::WireFrame::new(
            socketcan::Id::Standard(socketcan::StandardId::new(0x321).expect("id")),
            false,
            &[i as u8; 8],
        );
        sent_ns.push(tx.send(&f).expect("send").t_tx_ns);
        std::thread::sleep(Duration::from_millis(3));
    }
    let take = |bus: &CanBus| {
        let mut v = Vec::new();
        while let Ok(Some(ev)) = bus.recv(Some(Duration::from_millis(500))) {
            if let RxEvent::Frame(r) = ev
                && r.frame.raw_id() == 0x321
            {
                v.push((r.frame.data()[0], r.t_rx_ns));
            }
            if v.len() == n {
                break;
            }
        }
        v
    };
    let got_b = take(&on_b);
    let got_c = take(&on_c);
    let gw_err = gw.stop();
    let _ = std::process::Command::new("cangw").arg("-F").status();
    assert_eq!(got_b.len(), n, "on b\n{gw_err}");
    assert_eq!(got_c.len(), n, "through cangw\n{gw_err}");
    assert_eq!(
        on_b.stats().rx_txtime_stamps,
        n as u64,
        "every txtime stamp replaced and counted"
    );
    assert_eq!(on_c.stats().rx_txtime_stamps, 0, "cangw clears the stamp");
    for ((i, tb), (j, tc)) in got_b.iter().zip(&got_c) {
        assert_eq!(i, j);
        let sent = sent_ns[usize::from(*i)];
        // the true (cangw) arrival is at least the 5 ms delay after the send
        // (fq never early; 0.2 ms clock-read slack)
        assert!(*tc - sent >= 4_800_000, "frame {i}: {} ns", tc - sent);
        // the replacement is a read instant after the frame was sent, not 1970
        assert!(*tb > sent, "frame {i}: stamp {tb} before the send {sent}");
    }
}
