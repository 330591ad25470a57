//! Host tests of the daemons' reaction to CAN error frames (issue 16 item 1)
//! over the in-memory bus: the plant and controller shells close the loop,
//! error frames are injected as a controller would report them, and what the
//! two nodes put on the bus (commands, samples, STATUS) shows their decisions.

use dsmc_can::can::error::{class, ctrl};
use dsmc_can::can::{FrameKind, Message, NodeKind, Status, fault, now_realtime_ns};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::bus::{MemNet, loop_ids};
use dsmc_can::daemon::common::StopFlag;
use dsmc_can::daemon::controller::CtlStats;
use dsmc_can::daemon::plant::PlantStats;
use std::time::Duration;

#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "support/memloop.rs"]
mod memloop;
use memloop::{ctl_opts, open_pair, plant_opts, shells};

const IFACE: &str = "memhealth";

fn config() -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!(
        r#"
[reference]
kind = "step"
value = 1.0
[can]
interface = "{IFACE}"
heartbeat = 0.05
"#
    ));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("config: {e}"))
}

/// Plant and controller on one in-memory interface for `secs`; `inject` runs
/// on the test thread meanwhile (it sleeps and injects error frames).
fn run_loop(secs: f64, inject: impl FnOnce(&MemNet)) -> (MemNet, PlantStats, CtlStats) {
    let cfg = config();
    let net = MemNet::new();
    let (plant_bus, ctl_bus) = open_pair(&net, IFACE, &cfg);
    let (plant_opts, ctl_opts) = (plant_opts(secs, None), ctl_opts(None));
    let ctl_stop = StopFlag::new();
    let (plant, controller) = shells((&plant_bus, &ctl_bus), &cfg, &plant_opts, &ctl_opts);
    let (p, c) = std::thread::scope(|s| {
        let ctl = s.spawn(|| controller.run(&ctl_stop));
        let plant = s.spawn(|| plant.run(&StopFlag::new()));
        inject(&net);
        let p = plant.join().unwrap().unwrap();
        ctl_stop.stop();
        (p, ctl.join().unwrap().unwrap())
    });
    (net, p, c)
}

/// (send time, kind) of every loop frame sent, and the STATUS frames by node.
type Sent = (Vec<(i64, FrameKind)>, Vec<(i64, Status)>);

fn sent(net: &MemNet) -> Sent {
    let ids = loop_ids(&config()).unwrap();
    let mut frames = vec![];
    let mut status = vec![];
    for r in net.sent(IFACE) {
        if let Some(k) = ids.kind_of(r.frame.id) {
            frames.push((r.t_rx_ns, k));
        }
        if let Ok(Message::Status(s)) = Message::decode_frame(&r.frame, &ids) {
            status.push((r.t_rx_ns, s));
        }
    }
    (frames, status)
}

fn is_command(k: &FrameKind) -> bool {
    matches!(k, FrameKind::Command(_))
}
fn is_sensor(k: &FrameKind) -> bool {
    matches!(k, FrameKind::Sensor(_) | FrameKind::SensorFd)
}

#[test]
fn bus_off_makes_both_nodes_safe_sends_nothing_until_the_restart_then_the_loop_resumes() {
    let mut t = [0i64; 2];
    let (net, p, c) = run_loop(2.4, |net| {
        std::thread::sleep(Duration::from_millis(700));
        t[0] = now_realtime_ns();
        net.inject_error(IFACE, class::BUSOFF, [0; 8]);
        std::thread::sleep(Duration::from_millis(500));
        t[1] = now_realtime_ns();
        net.inject_error(IFACE, class::RESTARTED, [0; 8]);
    });
    let [off, restart] = t;
    let (frames, status) = sent(&net);
    // a frame being sent as the error frame arrived is allowed 100 ms
    let quiet = off + 100_000_000..restart;
    let during: Vec<_> = frames
        .iter()
        .filter(|(t, k)| quiet.contains(t) && (is_command(k) || is_sensor(k)))
        .collect();
    assert!(
        during.is_empty(),
        "no command or sample while bus-off: {during:?}"
    );
    assert!(
        frames.iter().any(|(t, k)| *t < off && is_command(k)),
        "the loop ran before"
    );
    // both nodes: fail-safe once by the bus-off, back after the restart
    assert_eq!(c.failsafe_bus_off, 1, "{c:?}");
    assert_eq!(p.safe_bus_off, 1, "{p:?}");
    assert!(p.samples_withheld >= 10, "{p:?}");
    assert!(c.recoveries >= 1, "{c:?}");
    assert!(p.recoveries >= 1, "{p:?}");
    let after = frames
        .iter()
        .filter(|(t, k)| *t > restart && is_command(k))
        .count();
    assert!(after >= 20, "commands after the restart: {after}");
    // STATUS: one with the bus-off bit from each node at the bus-off, then
    // none until the restart (docs/hardware.md), none flagged at the end
    for node in [NodeKind::Plant, NodeKind::Controller] {
        let of: Vec<_> = status.iter().filter(|(_, s)| s.node == node).collect();
        let flagged: Vec<_> = of
            .iter()
            .filter(|(_, s)| s.faults & fault::BUS_OFF != 0)
            .collect();
        assert_eq!(flagged.len(), 1, "{node:?}: {of:?}");
        assert!(
            (off..off + 100_000_000).contains(&flagged[0].0),
            "{node:?}: the bus-off STATUS at once: {of:?}"
        );
        assert!(
            !of.iter().any(|(t, _)| quiet.contains(t)),
            "{node:?}: STATUS sent while bus-off: {of:?}"
        );
        assert!(
            of.iter()
                .all(|(t, s)| *t < off || s.faults & fault::ERROR_PASSIVE == 0),
            "{node:?}"
        );
        let last_running = of
            .iter()
            .rev()
            .find(|(_, s)| s.state == dsmc_can::can::NodeState::Running)
            .unwrap();
        assert!(last_running.0 > restart, "{node:?} running again");
        assert_eq!(last_running.1.faults & fault::BUS_OFF, 0, "{node:?}");
    }
}

#[test]
fn error_passive_is_flagged_in_status_and_the_loop_keeps_running() {
    let mut t = 0;
    let (net, p, c) = run_loop(1.2, |net| {
        std::thread::sleep(Duration::from_millis(400));
        t = now_realtime_ns();
        let mut d = [0u8; 8];
        d[1] = ctrl::RX_PASSIVE | ctrl::TX_PASSIVE;
        net.inject_error(IFACE, class::CRTL, d);
    });
    let (frames, status) = sent(&net);
    assert_eq!(c.failsafe_entries, 0, "{c:?}");
    assert_eq!(c.failsafe_bus_off, 0, "{c:?}");
    assert_eq!(p.safe_entries, 0, "{p:?}");
    let after = frames
        .iter()
        .filter(|(ft, k)| *ft > t + 100_000_000 && is_command(k))
        .count();
    assert!(after >= 15, "commands after the passive report: {after}");
    for node in [NodeKind::Plant, NodeKind::Controller] {
        let of: Vec<_> = status.iter().filter(|(_, s)| s.node == node).collect();
        assert!(
            of.iter()
                .all(|(st, s)| *st >= t || s.faults & fault::ERROR_PASSIVE == 0),
            "{node:?}: no passive bit before"
        );
        assert!(
            of.iter().any(|(st, s)| *st > t
                && s.faults & fault::ERROR_PASSIVE != 0
                && s.faults & fault::BUS_OFF == 0),
            "{node:?}: {of:?}"
        );
    }
}

#[test]
fn full_transmit_queue_keeps_only_the_newest_command_and_the_loop_runs_on() {
    let cfg = config();
    let h_ns = (cfg.timing.h * 1e9) as i64;
    let mut t = [0i64; 2];
    let (net, p, c) = run_loop(1.6, |net| {
        std::thread::sleep(Duration::from_millis(500));
        // Stamps inside the switches: a command sent between a stamp and its
        // switch (this thread descheduled there) is outside [full, clear).
        net.set_tx_full(IFACE, true);
        t[0] = now_realtime_ns();
        std::thread::sleep(Duration::from_millis(300));
        t[1] = now_realtime_ns();
        net.set_tx_full(IFACE, false);
    });
    let [full, clear] = t;
    // ~10 periods with a full queue: every attempt counted, each newer
    // command replaced the waiting one
    assert!(c.tx_queue_full >= 5, "{c:?}");
    assert!(c.commands_replaced >= 5, "{c:?}");
    assert_eq!(c.commands_discarded, 0, "{c:?}");
    let ids = loop_ids(&cfg).unwrap();
    let commands: Vec<(i64, u32)> = net
        .sent(IFACE)
        .iter()
        .filter_map(|r| match Message::decode_frame(&r.frame, &ids) {
            Ok(Message::Command(cmd)) => Some((r.t_rx_ns, cmd.t_us)),
            _ => None,
        })
        .collect();
    assert!(commands.iter().all(|(t, _)| !(full..clear).contains(t)));
    // the first command out after the queue drained is a fresh one, not the
    // one that found the queue full 300 ms earlier
    let &(t_first, stamp) = commands.iter().find(|(t, _)| *t >= clear).unwrap();
    let age = dsmc_can::can::stamp_delay_ns(stamp, t_first);
    assert!(
        (0..2 * h_ns).contains(&age),
        "first command after the drain computed {age} ns before it went out"
    );
    let after = commands.iter().filter(|(t, _)| *t > clear).count();
    assert!(after >= 15, "commands after the drain: {after}");
    assert!(p.commands_applied >= 30, "{p:?}");
}
