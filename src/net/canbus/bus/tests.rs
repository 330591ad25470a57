//! Unit tests of the engine (the model against references: tests/canbus_model.rs).

use super::*;
use crate::net::canbus::Burst;
use crate::net::canbus::timing::exact_bits;
use crate::net::canbus::{ErrorState, Frame, Id, SourceSpec};

fn std(id: u16) -> Id {
    Id::Standard(id)
}

fn two_nodes(spec: &BusSpec) -> (Bus, NodeId, NodeId) {
    let mut bus = Bus::new(spec, 1).unwrap();
    let a = bus.add_node(&NodeSpec::default()).unwrap();
    let b = bus.add_node(&NodeSpec::default()).unwrap();
    (bus, a, b)
}

fn drain_all(bus: &mut Bus) -> Vec<Event> {
    let mut v = vec![];
    while let Some(t) = bus.next_event_time() {
        bus.advance_to(t);
        v.extend(bus.events());
    }
    v
}

#[test]
fn specs_are_validated_with_their_keys() {
    let e = |s: BusSpec| Bus::new(&s, 0).unwrap_err().to_string();
    assert!(e(BusSpec::classic(0)).contains("bus.bitrate"));
    assert!(e(BusSpec::classic(2_000_000)).contains("bus.bitrate"));
    assert!(e(BusSpec::fd(500_000, 250_000)).contains("bus.data_bitrate"));
    let mut s = BusSpec::classic(500_000);
    s.errors.ber = 1.5;
    assert!(e(s.clone()).contains("bus.errors.ber"));
    s.errors.ber = 0.0;
    s.errors.flag_bits = 13;
    assert!(e(s.clone()).contains("bus.errors.flag_bits"));
    s.errors.flag_bits = 6;
    s.errors.bursts = vec![Burst {
        from_ns: 5,
        to_ns: 5,
        node: None,
    }];
    assert!(e(s).contains("bus.errors.bursts[0]"));
    let mut bus = Bus::new(&BusSpec::classic(500_000), 0).unwrap();
    let err = bus
        .add_node(&NodeSpec {
            depth: 0,
            ..NodeSpec::default()
        })
        .unwrap_err();
    assert!(err.to_string().contains("bus.nodes[0].depth"), "{err}");
    let src = SourceSpec::periodic(std(1), 1, 10, 0);
    let err = bus.add_source(NodeId(3), &src).unwrap_err();
    assert!(err.to_string().contains("bus.sources[0].node"), "{err}");
}

#[test]
fn submissions_are_refused_with_a_reason() {
    let (mut bus, a, _) = two_nodes(&BusSpec::classic(500_000));
    let f = Frame::data(std(1), &[1]).unwrap();
    bus.submit(100, a, f, 0).unwrap();
    assert_eq!(
        bus.submit(99, a, f, 0),
        Err(SubmitError::TimeWentBack { t: 99, now: 100 })
    );
    assert_eq!(
        bus.submit(100, NodeId(9), f, 0),
        Err(SubmitError::UnknownNode(9))
    );
    let fd = Frame::fd(std(1), &[1; 20], true).unwrap();
    assert_eq!(bus.submit(100, a, fd, 0), Err(SubmitError::FdOnClassicBus));
    let mut small = Bus::new(&BusSpec::classic(500_000), 0).unwrap();
    let n = small
        .add_node(&NodeSpec {
            depth: 2,
            ..NodeSpec::default()
        })
        .unwrap();
    small.submit(0, n, f, 0).unwrap();
    small.submit(0, n, f, 1).unwrap();
    assert_eq!(
        small.submit(0, n, f, 2),
        Err(SubmitError::QueueFull { node: 0, depth: 2 })
    );
    assert_eq!(small.node_stats(n).unwrap().queue_full, 1);
}

#[test]
fn the_event_clock() {
    // 1 Mbit/s: SOF at the submission, winner decided at the end of the SOF bit
    let (mut bus, a, _) = two_nodes(&BusSpec::classic(1_000_000));
    bus.report_starts(true);
    assert_eq!(bus.next_event_time(), None);
    let f = Frame::data(std(0x10), &[0x55; 4]).unwrap();
    bus.submit(5_000, a, f, 42).unwrap();
    assert_eq!(bus.next_event_time(), Some(5_000));
    bus.advance_to(5_000);
    assert!(!bus.is_idle());
    // the SOF bit (5.000 .. 5.999 µs) is still open to other frames: no Start yet
    bus.advance_to(5_999);
    assert!(bus.pop_event().is_none());
    bus.advance_to(6_000);
    let ev = bus.pop_event().unwrap();
    assert_eq!(ev.t, 5_000);
    assert!(matches!(
        ev.kind,
        EventKind::Start {
            tag: 42,
            attempt: 1,
            ..
        }
    ));
    let bits = exact_bits(&f, false);
    let eof = 5_000 + 1000 * u64::from(bits.total() - 3);
    assert_eq!(bus.next_event_time(), Some(eof));
    bus.advance_to(eof - 1);
    assert!(bus.pop_event().is_none());
    bus.advance_to(eof);
    let ev = bus.pop_event().unwrap();
    assert!(
        matches!(
            ev.kind,
            EventKind::Delivered {
                tag: 42,
                queued: 5_000,
                start: 5_000,
                ..
            }
        ),
        "{ev:?}"
    );
    assert_eq!(bus.next_event_time(), Some(eof + 3_000));
    bus.advance_to(eof + 3_000);
    assert!(bus.is_idle());
    assert_eq!(bus.next_event_time(), None);
    // advancing backwards is a no-op
    bus.advance_to(0);
    assert_eq!(bus.now(), eof + 3_000);
}

#[test]
fn one_shot_drops_a_failed_frame() {
    let mut spec = BusSpec::classic(500_000);
    spec.errors.bursts = vec![Burst {
        from_ns: 0,
        to_ns: 1_000,
        node: None,
    }];
    let mut bus = Bus::new(&spec, 1).unwrap();
    let a = bus
        .add_node(&NodeSpec {
            one_shot: true,
            ..NodeSpec::default()
        })
        .unwrap();
    bus.add_node(&NodeSpec::default()).unwrap();
    bus.submit(0, a, Frame::data(std(1), &[]).unwrap(), 3)
        .unwrap();
    let evs = drain_all(&mut bus);
    assert!(evs.iter().any(|e| matches!(
        e.kind,
        EventKind::Dropped {
            tag: 3,
            reason: DropReason::OneShot,
            ..
        }
    )));
    assert!(
        !evs.iter()
            .any(|e| matches!(e.kind, EventKind::Delivered { .. }))
    );
    assert_eq!(bus.node_stats(a).unwrap().one_shot_drops, 1);
    assert_eq!(bus.counters(a).unwrap().tec, 8);
}

#[test]
fn an_error_passive_fd_transmitter_sends_esi_recessive() {
    // ESI is a stuffed bit: the length of a passive node's FD frame is that with ESI = 1.
    // Without BRS and with DLC 1, res BRS ESI DLC = 0 0 0 0001: six zeros, one stuff bit;
    // with ESI = 1 none.
    let (mut bus, a, _) = two_nodes(&BusSpec::fd(500_000, 2_000_000));
    let f = Frame::fd(std(0x555), &[0xAA], false).unwrap();
    assert_eq!(exact_bits(&f, false).stuff, exact_bits(&f, true).stuff + 1);
    // make the node passive
    for _ in 0..16 {
        bus.nodes[0].counters.tx_error(false);
    }
    bus.nodes[0].state = ErrorState::Passive;
    bus.submit(10_000, a, f, 1).unwrap();
    let evs = drain_all(&mut bus);
    let (start, eof) = evs
        .iter()
        .find_map(|e| match e.kind {
            EventKind::Delivered { start, .. } => Some((start, e.t)),
            _ => None,
        })
        .unwrap();
    let b = exact_bits(&f, true);
    let want = bus.timing.offset_of_bit(b, b.total() - 3);
    assert_eq!(eof - start, want);
}
