//! Host tests of the gateway's shell (`daemon::gateway::Gateway::run`) over
//! the in-memory bus: two interfaces joined in-process, the gateway's real
//! forwarding threads, delay reports and heartbeat in between.

use dsmc_can::can::{
    CommandFrame, Direction, FrameKind, IdMap, Message, NodeKind, RxEvent, SampleKind, SensorFrame,
};
use dsmc_can::daemon::bus::{Bus, MemBus, MemNet};
use dsmc_can::daemon::common::StopFlag;
use dsmc_can::daemon::gateway::{Gateway, GatewaySettings};
use dsmc_can::net::{DelaySpec, LinkSpec, LossSpec};
use std::time::{Duration, Instant};

const DELAY_MS: f64 = 30.0;

fn settings() -> GatewaySettings {
    GatewaySettings {
        a: "memA".into(),
        b: "memB".into(),
        link_ab: LinkSpec {
            delay: DelaySpec::Constant {
                value: DELAY_MS / 1e3,
            },
            loss: LossSpec::default(),
        },
        // every command is lost
        link_ba: LinkSpec {
            delay: DelaySpec::default(),
            loss: LossSpec::Pattern {
                pattern: "1".into(),
                repeat: true,
            },
        },
        status_period: Duration::from_millis(50),
        ..GatewaySettings::default()
    }
}

fn sensor(seq: u8) -> dsmc_can::can::WireFrame {
    SensorFrame {
        seq,
        index: 0,
        count: 1,
        kind: SampleKind::State,
        t_us: 0,
        value: f32::from(seq),
    }
    .encode(&IdMap::default())
    .unwrap()
}

fn command(seq: u8) -> dsmc_can::can::WireFrame {
    CommandFrame {
        seq,
        index: 0,
        sample_ref: 0,
        t_us: 0,
        u: 0.5,
    }
    .encode(&IdMap::default())
    .unwrap()
}

/// Everything `bus` receives until `until`, decoded, with RX stamps.
fn collect(bus: &MemBus, until: Instant) -> Vec<(i64, Message)> {
    let mut got = Vec::new();
    while let Some(left) = until.checked_duration_since(Instant::now()) {
        if let Ok(Some(RxEvent::Frame(r))) = bus.recv(Some(left)) {
            got.push((
                r.t_rx_ns,
                Message::decode_frame(&r.frame, &IdMap::default()).unwrap(),
            ));
        }
    }
    got
}

#[test]
fn gateway_shell_delays_sensor_frames_drops_commands_and_reports_both() {
    let net = MemNet::new();
    let (plant, controller) = (
        net.open_filtered("memA", None),
        net.open_filtered("memB", None),
    );
    let (gw_a, gw_b) = (
        net.open_filtered("memA", None),
        net.open_filtered("memB", None),
    );
    let stop = StopFlag::new();
    let gw = Gateway::new(&settings()).unwrap();
    let (summary, at_b, at_a, sent_at) = std::thread::scope(|s| {
        let h = s.spawn(|| gw.run(&gw_a, &gw_b, &stop));
        // the first heartbeat shows the forwarding threads are running
        let t0 = Instant::now();
        while net.sent("memB").is_empty() && t0.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(5));
        }
        let mut sent_at = Vec::new();
        for k in 0..5u8 {
            sent_at.push(plant.send(&sensor(k)).unwrap().t_tx_ns);
            controller.send(&command(k)).unwrap();
            std::thread::sleep(Duration::from_millis(7));
        }
        let until = Instant::now() + Duration::from_millis(400);
        let (at_b, at_a) = std::thread::scope(|s2| {
            let a = s2.spawn(|| collect(&plant, until));
            (collect(&controller, until), a.join().unwrap())
        });
        stop.stop();
        (h.join().unwrap().unwrap(), at_b, at_a, sent_at)
    });
    // no kernel behind the memory bus: no drop count, and no line for it
    assert_eq!(summary.ab.rx_kernel_drops, None);
    assert!(!summary.text().contains("dropped by the kernel"));
    let mut with_drops = summary.clone();
    with_drops.ab.rx_kernel_drops = Some(7);
    assert!(
        with_drops
            .text()
            .contains("a->b 7 frames dropped by the kernel on memA before the gateway read them"),
        "{}",
        with_drops.text()
    );
    // a->b: every sample, in order, never before its delay
    let samples: Vec<(i64, u8)> = at_b
        .iter()
        .filter_map(|(t, m)| match m {
            Message::Sensor(f) => Some((*t, f.seq)),
            _ => None,
        })
        .collect();
    assert_eq!(
        samples.iter().map(|s| s.1).collect::<Vec<_>>(),
        [0, 1, 2, 3, 4],
        "{at_b:?}"
    );
    for ((t_rx, seq), t_tx) in samples.iter().zip(&sent_at) {
        let ms = (t_rx - t_tx) as f64 * 1e-6;
        assert!(ms >= DELAY_MS - 0.5, "sample {seq} forwarded after {ms} ms");
    }
    // a delay report per sample on b (the egress side), with that delay
    let reports: Vec<_> = at_b
        .iter()
        .filter_map(|(_, m)| match m {
            Message::DelayReport(r) if r.direction == Direction::AtoB => Some(*r),
            _ => None,
        })
        .collect();
    assert_eq!(reports.len(), 5, "{reports:?}");
    for r in &reports {
        assert_eq!(r.frame, FrameKind::Sensor(0));
        assert!(r.delay_us.unwrap() >= 29_500, "{r:?}");
    }
    // b->a: every command lost, reported as a drop on a
    assert!(
        !at_a.iter().any(|(_, m)| matches!(m, Message::Command(_))),
        "{at_a:?}"
    );
    let drops: Vec<_> = at_a
        .iter()
        .filter_map(|(_, m)| match m {
            Message::DelayReport(r) if r.direction == Direction::BtoA => Some(*r),
            _ => None,
        })
        .collect();
    assert_eq!(drops.len(), 5, "{at_a:?}");
    assert!(drops.iter().all(|r| r.delay_us.is_none()));
    assert_eq!(drops.last().unwrap().drops, 5);
    // heartbeats on both sides; the summary agrees with the wire
    for side in [&at_a, &at_b] {
        assert!(
            side.iter()
                .any(|(_, m)| matches!(m, Message::Status(s) if s.node == NodeKind::Gateway))
        );
    }
    assert_eq!(summary.ab.counters.forwarded, 5);
    assert_eq!(summary.ba.counters.dropped_model, 5);
    assert!(summary.ab.delay.unwrap().min_ms >= DELAY_MS - 0.5);
    assert!(summary.status_sent >= 2);
    assert_eq!(summary.outages, [0, 0]);
}

#[test]
fn gateway_shell_counts_an_interface_outage_and_keeps_forwarding_after_it() {
    let net = MemNet::new();
    let (plant, controller) = (
        net.open_filtered("memA", None),
        net.open_filtered("memB", None),
    );
    let (gw_a, gw_b) = (
        net.open_filtered("memA", None),
        net.open_filtered("memB", None),
    );
    let stop = StopFlag::new();
    let mut s = settings();
    s.link_ab.delay = DelaySpec::default();
    let gw = Gateway::new(&s).unwrap();
    let (summary, after) = std::thread::scope(|sc| {
        let h = sc.spawn(|| gw.run(&gw_a, &gw_b, &stop));
        let t0 = Instant::now();
        while net.sent("memB").is_empty() && t0.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(5));
        }
        net.set_up("memB", false);
        // the main thread reads the flags every 20 ms
        std::thread::sleep(Duration::from_millis(150));
        net.set_up("memB", true);
        std::thread::sleep(Duration::from_millis(100));
        plant.send(&sensor(7)).unwrap();
        let after = collect(&controller, Instant::now() + Duration::from_millis(300));
        stop.stop();
        (h.join().unwrap().unwrap(), after)
    });
    assert_eq!(summary.outages, [0, 1]);
    assert!(
        after
            .iter()
            .any(|(_, m)| matches!(m, Message::Sensor(f) if f.seq == 7)),
        "{after:?}"
    );
    // the outage shows in the heartbeat after it
    assert!(after.iter().any(|(_, m)| matches!(m,
        Message::Status(s) if s.faults & dsmc_can::can::fault::INTERFACE_DOWN != 0)));
}
