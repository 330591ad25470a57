//! Host tests of the plant and controller shells (`daemon::plant::Plant`,
//! `daemon::controller::Controller`) over the in-memory bus: the two daemons'
//! real loops (timer, deadlines, heartbeat, logs) close the DC motor loop
//! in-process.

use dsmc_can::can::{Message, NodeKind, NodeState, fault};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::bus::{Bus, MemNet, loop_ids};
use dsmc_can::daemon::common::StopFlag;
use std::time::Duration;

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/memloop.rs"]
mod memloop;
use memloop::{ctl_opts, open_pair, plant_opts, shells};

fn config() -> LoopConfig {
    let src = loop_toml::dc_motor_loop(
        r#"
[reference]
kind = "step"
value = 1.0
[can]
interface = "memloop"
"#,
    );
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("config: {e}"))
}

/// Column `name` of a CSV file with a header line.
fn column(text: &str, name: &str) -> Vec<f64> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let i = header.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(i).unwrap().parse().unwrap())
        .collect()
}

#[test]
fn plant_and_controller_shells_close_the_loop_over_the_memory_bus() {
    let cfg = config();
    let dir = tempfile::tempdir().unwrap();
    let trace = dir.path().join("trace.csv");
    let ctl_csv = dir.path().join("ctl.csv");
    let net = MemNet::new();
    let (plant_bus, ctl_bus) = open_pair(&net, "memloop", &cfg);
    let (plant_opts, ctl_opts) = (plant_opts(1.8, Some(&trace)), ctl_opts(Some(&ctl_csv)));
    let ctl_stop = StopFlag::new();
    let (plant, controller) = shells((&plant_bus, &ctl_bus), &cfg, &plant_opts, &ctl_opts);
    let (p, c) = std::thread::scope(|s| {
        let ctl = s.spawn(|| controller.run(&ctl_stop));
        let p = plant.run(&StopFlag::new());
        ctl_stop.stop();
        (p.unwrap(), ctl.join().unwrap().unwrap())
    });
    // 1.8 s at h = 30 ms: every sample went out and nearly every command acted
    assert!(p.samples >= 55, "{p:?}");
    assert!(p.commands_applied + 5 >= p.samples, "{p:?}");
    assert_eq!(p.commands_lost, 0, "{p:?}");
    assert!(c.samples_complete + 2 >= p.samples, "{c:?}");
    assert!(c.commands >= c.samples_complete, "{c:?}");
    assert_eq!(c.failsafe_entries, 0, "{c:?}");
    // the loop settles on the step reference, in the plant's own trace
    let text = std::fs::read_to_string(&trace).unwrap();
    let e = column(&text, "e");
    assert_eq!(e.len() as u64, p.samples, "one trace row per sample");
    let tail = &e[e.len() - 10..];
    assert!(e[0].abs() > 0.9, "starts 1 rad off: {:?}", &e[..3]);
    assert!(
        tail.iter().all(|v| v.abs() < 0.02),
        "settled within 2 %: {tail:?}"
    );
    // the controller's CSV has a row per step, with the delay it measured
    let ctl_text = std::fs::read_to_string(&ctl_csv).unwrap();
    let tau = column(&ctl_text, "tau_sc");
    assert!(tau.len() as u64 >= c.commands, "{} rows", tau.len());
    assert!(tau.iter().all(|t| (0.0..0.03).contains(t)), "{tau:?}");
    // heartbeats of both nodes: running, then stopping; no fault bits
    let ids = loop_ids(&cfg).unwrap();
    let status: Vec<_> = net
        .sent("memloop")
        .iter()
        .filter_map(|r| match Message::decode_frame(&r.frame, &ids) {
            Ok(Message::Status(s)) => Some(s),
            _ => None,
        })
        .collect();
    for node in [NodeKind::Plant, NodeKind::Controller] {
        let of: Vec<_> = status.iter().filter(|s| s.node == node).collect();
        assert!(
            of.iter().any(|s| s.state == NodeState::Running),
            "{node:?}: {of:?}"
        );
        assert_eq!(of.last().unwrap().state, NodeState::Stopping, "{node:?}");
        assert!(
            of.iter()
                .all(|s| s.faults & (fault::BAD_FRAMES | fault::IMPLAUSIBLE) == 0),
            "{node:?}: {of:?}"
        );
    }
    assert!(plant_bus.is_up() == Some(true));
}

#[test]
fn controller_shell_goes_fail_safe_when_the_plant_stops() {
    let cfg = config();
    let net = MemNet::new();
    let (plant_bus, ctl_bus) = open_pair(&net, "memloop", &cfg);
    let (plant_opts, ctl_opts) = (plant_opts(0.6, None), ctl_opts(None));
    let ctl_stop = StopFlag::new();
    let (plant, controller) = shells((&plant_bus, &ctl_bus), &cfg, &plant_opts, &ctl_opts);
    let c = std::thread::scope(|s| {
        let ctl = s.spawn(|| controller.run(&ctl_stop));
        plant.run(&StopFlag::new()).unwrap();
        // silence: fail-safe after controller.failsafe_periods periods
        std::thread::sleep(Duration::from_secs_f64(
            cfg.timing.h * f64::from(cfg.controller.failsafe_periods + 10),
        ));
        ctl_stop.stop();
        ctl.join().unwrap().unwrap()
    });
    assert!(c.samples_complete >= 10, "{c:?}");
    assert_eq!(c.failsafe_entries, 1, "{c:?}");
    let ids = loop_ids(&cfg).unwrap();
    let ctl_status: Vec<_> = net
        .sent("memloop")
        .iter()
        .filter_map(|r| match Message::decode_frame(&r.frame, &ids) {
            Ok(Message::Status(s)) if s.node == NodeKind::Controller => Some(s),
            _ => None,
        })
        .collect();
    assert!(
        ctl_status
            .iter()
            .any(|s| s.faults & fault::SENSOR_TIMEOUT != 0),
        "{ctl_status:?}"
    );
}
