//! Host tests of `dsmc bus`'s pure core (`daemon::busemu::core`): times passed in, no
//! sockets. Wire times are computed here independently of the model, from the worst-case
//! length formula of Davis et al. (2007): C = 47 + 8n + ⌊(34 + 8n − 1)/4⌋ bits for an
//! 11-bit ID and n data bytes (the length includes the 3-bit intermission; a frame is
//! delivered at the end of EOF, 3 bits before).

use dsmc_can::can::WireFrame;
use dsmc_can::daemon::busemu::core::wire_frame;
use dsmc_can::daemon::busemu::{
    Arrival, BusEmuCore, BusEmuOptions, BusEmuSettings, CoreSetup, NodeSetup, Output,
};
use dsmc_can::net::canbus::{
    Burst, Bus, BusSpec, ErrorSpec, EventKind, Frame, Id, LengthMode, NodeId, NodeSpec, Recovery,
    SourceSpec,
};
use socketcan::{Id as SId, StandardId};

const MBIT: u32 = 1_000_000;

fn wc_bits(n: u64) -> u64 {
    47 + 8 * n + (34 + 8 * n - 1) / 4
}

fn frame(id: u16, data: &[u8]) -> WireFrame {
    WireFrame::new(SId::Standard(StandardId::new(id).unwrap()), false, data)
}

fn spec(bitrate: u32) -> BusSpec {
    BusSpec {
        length: LengthMode::WorstCase,
        ..BusSpec::classic(bitrate)
    }
}

fn node(name: &str, spec: NodeSpec) -> NodeSetup {
    NodeSetup {
        name: name.into(),
        spec,
        attached: true,
    }
}

fn setup(bus: BusSpec, nodes: Vec<NodeSetup>) -> CoreSetup {
    CoreSetup {
        bus,
        nodes,
        sources: vec![],
        replay: None,
        seed: 7,
    }
}

/// Run the core to `until` in steps of `step` ns; every output.
fn run(core: &mut BusEmuCore, until: u64, step: u64) -> Vec<Output> {
    let mut out = Vec::new();
    let mut t = 0;
    while t <= until {
        core.advance(t, &mut out);
        t += step;
    }
    out
}

fn frames_to(out: &[Output], to: usize) -> Vec<(u64, u32)> {
    out.iter()
        .filter_map(|o| match o {
            Output::Frame { node, frame, t } if *node == to => Some((*t, frame.raw_id())),
            _ => None,
        })
        .collect()
}

#[test]
fn simultaneous_arrivals_leave_in_the_models_arbitration_order_to_the_other_nodes() {
    // three nodes; node 0 writes 0x300 and 0x200, node 1 writes 0x100 and 0x250, node 2 0x050,
    // all at t = 1 µs: the bus sends them in ID order, each to every node but its sender
    let mut core = BusEmuCore::new(&setup(
        spec(MBIT),
        vec![
            node("a", NodeSpec::default()),
            node("b", NodeSpec::default()),
            node("c", NodeSpec::default()),
        ],
    ))
    .unwrap();
    let writes = [(0, 0x300), (0, 0x200), (1, 0x100), (1, 0x250), (2, 0x050)];
    for (n, id) in writes {
        assert_eq!(
            core.arrive(1_000, n, &frame(id, &[0x55; 8])),
            Arrival::Queued
        );
    }
    let out = run(&mut core, 2_000_000, 7_000);
    // the model driven directly with the same submissions
    let mut bus = Bus::new(&spec(MBIT), 7).unwrap();
    for _ in 0..3 {
        bus.add_node(&NodeSpec::default()).unwrap();
    }
    for (i, (n, id)) in writes.iter().enumerate() {
        let f = Frame::data(Id::standard(u32::from(*id)).unwrap(), &[0x55; 8]).unwrap();
        bus.submit(1_000, NodeId(*n as u16), f, i as u64).unwrap();
    }
    bus.advance_to(2_000_000);
    let model: Vec<(u64, u16, u32)> = bus
        .events()
        .filter_map(|e| match e.kind {
            EventKind::Delivered { node, frame, .. } => Some((e.t, node.0, frame.id().raw())),
            _ => None,
        })
        .collect();
    assert_eq!(
        model.iter().map(|m| m.2).collect::<Vec<_>>(),
        [0x050, 0x100, 0x200, 0x250, 0x300]
    );
    for to in 0..3u16 {
        let want: Vec<(u64, u32)> = model
            .iter()
            .filter(|m| m.1 != to)
            .map(|m| (m.0, m.2))
            .collect();
        assert_eq!(frames_to(&out, usize::from(to)), want, "node {to}");
    }
}

#[test]
fn end_of_frame_instants_are_the_wire_times_computed_independently() {
    // 250 kbit/s (4 µs a bit): a burst of n-byte frames from one priority node, queued at
    // t0 on an idle bus: frame i is delivered at t0 + Σ_{j<i} C_j + C_i − 3 bits
    let bit = 4_000u64;
    let mut core = BusEmuCore::new(&setup(
        spec(250_000),
        vec![
            node("tx", NodeSpec::default()),
            node("rx", NodeSpec::default()),
        ],
    ))
    .unwrap();
    let t0 = 10_000u64;
    let lens = [8usize, 0, 3, 8, 1];
    for (i, n) in lens.iter().enumerate() {
        core.arrive(t0, 0, &frame(0x100 + i as u16, &vec![0xA5; *n]));
    }
    let got = frames_to(&run(&mut core, 5_000_000, 13_000), 1);
    let mut t = t0;
    let want: Vec<(u64, u32)> = lens
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let c = wc_bits(*n as u64) * bit;
            let eof = t + c - 3 * bit;
            t += c;
            (eof, 0x100 + i as u32)
        })
        .collect();
    assert_eq!(got, want);
    // the sender gets none of its own frames
    assert!(frames_to(&run(&mut core, 5_000_000, 1_000_000), 0).is_empty());
}

#[test]
fn a_fifo_node_sends_in_arrival_order_a_priority_node_in_id_order() {
    for (q, want) in [
        (NodeSpec::fifo(10), [0x300, 0x200, 0x100]),
        (NodeSpec::default(), [0x300, 0x100, 0x200]),
    ] {
        // 0x300 arrives alone and starts at once; 0x200 then 0x100 queue behind it
        let nodes = vec![node("a", q.clone()), node("b", q.clone())];
        let mut core = BusEmuCore::new(&setup(spec(MBIT), nodes)).unwrap();
        core.arrive(0, 0, &frame(0x300, &[1; 8]));
        let mut out = Vec::new();
        core.advance(5_000, &mut out);
        core.arrive(10_000, 0, &frame(0x200, &[1; 8]));
        core.arrive(20_000, 0, &frame(0x100, &[1; 8]));
        out.extend(run(&mut core, 1_000_000, 9_000));
        let ids: Vec<u32> = frames_to(&out, 1).iter().map(|f| f.1).collect();
        assert_eq!(ids, want, "{:?}", q.queue);
    }
}

#[test]
fn an_arrival_stamped_before_the_bus_time_is_queued_now_and_counted() {
    let mut core = BusEmuCore::new(&setup(
        spec(MBIT),
        vec![
            node("a", NodeSpec::default()),
            node("b", NodeSpec::default()),
        ],
    ))
    .unwrap();
    let mut out = Vec::new();
    core.advance(1_000_000, &mut out);
    assert_eq!(core.arrive(400_000, 0, &frame(0x10, &[])), Arrival::Clamped);
    let c = core.counters();
    assert_eq!((c.arrivals, c.clamped, c.max_clamp_ns), (1, 1, 600_000));
    core.advance(2_000_000, &mut out);
    // delivered 55 - 3 bits after the bus time it was queued at
    assert_eq!(frames_to(&out, 1), [(1_000_000 + 52_000, 0x10)]);
    // a frame the model cannot carry: CAN FD on a classic bus
    let fd = WireFrame::new(
        SId::Standard(StandardId::new(0x20).unwrap()),
        true,
        &[0; 12],
    );
    assert!(matches!(
        core.arrive(2_000_000, 0, &fd),
        Arrival::Refused(_)
    ));
    assert_eq!(core.counters().malformed, 1);
}

fn burst_setup(recovery: Recovery) -> CoreSetup {
    let mut bus = spec(500_000);
    bus.errors = ErrorSpec {
        bursts: vec![Burst {
            from_ns: 1_000_000,
            to_ns: 3_000_000,
            node: Some(0),
        }],
        ..ErrorSpec::default()
    };
    setup(
        bus,
        vec![
            node(
                "faulty",
                NodeSpec {
                    recovery,
                    ..NodeSpec::default()
                },
            ),
            node("rx", NodeSpec::default()),
        ],
    )
}

#[test]
fn an_error_burst_gives_error_frames_to_every_node_and_bus_off_stops_delivery() {
    use libc::{CAN_ERR_BUSOFF, CAN_ERR_PROT, CAN_ERR_RESTARTED};
    let mut core = BusEmuCore::new(&burst_setup(Recovery::RestartMs { ms: 5 })).unwrap();
    let mut out = Vec::new();
    // node 0 writes a frame every 500 µs from 0 to 12 ms
    let mut t = 0;
    let mut refused = 0;
    while t < 12_000_000 {
        core.advance(t, &mut out);
        if let Arrival::Refused(_) = core.arrive(t, 0, &frame(0x123, &[0xF0; 4])) {
            refused += 1;
        }
        t += 500_000;
    }
    core.advance(20_000_000, &mut out);
    let errs = |to: usize, class: u32| {
        out.iter()
            .filter(|o| matches!(o, Output::Error { node, class: c, .. } if *node == to && c & class != 0))
            .count()
    };
    // the transmitter reports its first 31 bit errors (the 32nd takes it bus-off, which it
    // reports instead), the receiver all 32 error flags (docs/can-bus.md's worked example)
    assert_eq!(errs(0, CAN_ERR_PROT), 31);
    assert_eq!(errs(1, CAN_ERR_PROT), 32);
    // TEC/REC ride in data[6], data[7] as they are after each error: 8, 16, ... at the node
    let tecs: Vec<u8> = out
        .iter()
        .filter_map(|o| match o {
            Output::Error {
                node: 0,
                class,
                data,
                ..
            } if class & CAN_ERR_PROT != 0 => Some(data[6]),
            _ => None,
        })
        .collect();
    assert_eq!(tecs[..3], [8, 16, 24]);
    assert_eq!(tecs[30], 248);
    let tx = out
        .iter()
        .find_map(|o| match o {
            Output::Error { node: 0, data, .. } => Some(data[2]),
            _ => None,
        })
        .unwrap();
    assert_eq!(tx, (libc::CAN_ERR_PROT_BIT | libc::CAN_ERR_PROT_TX) as u8);
    // bus-off reported once to the faulty node only, then its restart
    assert_eq!(errs(0, CAN_ERR_BUSOFF), 1);
    assert_eq!(errs(1, CAN_ERR_BUSOFF), 0);
    assert_eq!(errs(0, CAN_ERR_RESTARTED), 1);
    let off = out
        .iter()
        .find_map(|o| match o {
            Output::Error {
                node: 0, class, t, ..
            } if class & CAN_ERR_BUSOFF != 0 => Some(*t),
            _ => None,
        })
        .unwrap();
    let on = off + 5_000_000;
    // nothing of node 0 reaches node 1 while it is bus-off; its writes are refused
    let delivered = frames_to(&out, 1);
    assert!(
        delivered.iter().all(|(t, _)| *t < off || *t > on),
        "{delivered:?}"
    );
    assert!(refused >= 9, "refused {refused}");
    assert_eq!(core.counters().refused_bus_off, refused);
    // before the burst and after the restart its frames are delivered
    assert!(delivered.iter().any(|(t, _)| *t < 1_000_000));
    assert!(delivered.iter().any(|(t, _)| *t > on));
    let s = core
        .stats()
        .summary(core.bus(), &burst_setup(Recovery::Auto).bus, 20_000_000);
    assert_eq!(s.nodes[0].stats.bus_offs, 1);
    assert!(!s.bound_applies);
    assert_eq!(s.ids[0].refused, refused);
}

#[test]
fn a_bus_off_node_receives_nothing() {
    let mut core = BusEmuCore::new(&burst_setup(Recovery::Manual)).unwrap();
    let mut out = Vec::new();
    core.arrive(1_100_000, 0, &frame(0x1, &[]));
    core.advance(4_000_000, &mut out);
    assert_eq!(
        core.bus().state(NodeId(0)),
        Some(dsmc_can::net::canbus::ErrorState::BusOff)
    );
    out.clear();
    core.arrive(5_000_000, 1, &frame(0x2, &[]));
    core.advance(6_000_000, &mut out);
    // node 1 alone on the bus: no ACK, no delivery, and nothing written to node 0
    assert!(frames_to(&out, 0).is_empty());
    assert!(out.iter().all(|o| o.node() != 0));
}

#[test]
fn background_sources_reach_every_attached_node() {
    let s = BusEmuSettings::new(BusEmuOptions {
        nodes: vec![
            ("plant".into(), "vcanA".into()),
            ("ctrl".into(), "vcanB".into()),
        ],
        bitrate: Some(500_000),
        extra_sources: vec![SourceSpec::periodic(
            Id::standard(0x080).unwrap(),
            8,
            1_000_000,
            0,
        )],
        ..BusEmuOptions::default()
    })
    .unwrap();
    assert_eq!(s.setup.nodes.len(), 3);
    assert!(!s.setup.nodes[2].attached);
    let mut core = BusEmuCore::new(&s.setup).unwrap();
    let out = run(&mut core, 10_500_000, 100_000);
    for to in 0..2 {
        let f = frames_to(&out, to);
        assert_eq!(f.len(), 11, "node {to}");
        assert!(f.iter().all(|x| x.1 == 0x080));
    }
    let st = core.stats().summary(core.bus(), &s.setup.bus, 10_500_000);
    assert_eq!(st.ids[0].delivered, 11);
    // the attached nodes are Linux-like FIFO nodes by default: no bound
    assert!(!st.bound_applies);
}

#[test]
fn per_id_statistics_and_the_bound_of_periodic_streams() {
    // two priority nodes, 0x100 every 1 ms from node 0 and 0x200 every 1 ms from node 1,
    // queued together: 0x100 never waits, 0x200 waits for 0x100 once per period
    let mut core = BusEmuCore::new(&setup(
        spec(500_000),
        vec![
            node("a", NodeSpec::default()),
            node("b", NodeSpec::default()),
        ],
    ))
    .unwrap();
    let mut out = Vec::new();
    for k in 0..50u64 {
        let t = k * 1_000_000;
        core.advance(t, &mut out);
        core.arrive(t, 0, &frame(0x100, &[0; 8]));
        core.arrive(t, 1, &frame(0x200, &[0; 8]));
    }
    core.advance(60_000_000, &mut out);
    let s = core.stats().summary(core.bus(), &spec(500_000), 60_000_000);
    assert!(s.bound_applies, "{}", s.bound_note);
    let c = wc_bits(8) as f64 * 2.0; // µs at 500 kbit/s
    let (a, b) = (&s.ids[0], &s.ids[1]);
    assert_eq!((a.id.as_str(), a.delivered), ("0x100", 50));
    assert_eq!((b.id.as_str(), b.delivered), ("0x200", 50));
    assert!((a.max_us.unwrap() - (c - 6.0)).abs() < 1e-9);
    assert!((b.max_us.unwrap() - (2.0 * c - 6.0)).abs() < 1e-9);
    assert!((b.mean_us.unwrap() - (2.0 * c - 6.0)).abs() < 1e-9);
    assert_eq!(a.period_us, Some(1000.0));
    // Davis bounds to the end of EOF: 0x200 (no blocking) its own C plus one 0x100; 0x100
    // its C plus the blocking by 0x200: both 2C − 3 bits
    assert!(
        (b.bound_us.unwrap() - (2.0 * c - 6.0)).abs() < 1e-9,
        "{b:?}"
    );
    assert!(
        (a.bound_us.unwrap() - (2.0 * c - 6.0)).abs() < 1e-9,
        "{a:?}"
    );
    assert_eq!(a.within_bound, Some(true));
    assert_eq!(b.within_bound, Some(true));
    let json = serde_json::to_value(&s).unwrap();
    for k in ["bitrate", "load", "ids", "nodes", "bound_applies", "frames"] {
        assert!(json.get(k).is_some(), "{k}");
    }
}

#[test]
fn wire_frames_and_model_frames_convert_both_ways() {
    for w in [
        frame(0x7FF, &[1, 2, 3]),
        frame(0, &[]),
        WireFrame::new(
            SId::Extended(socketcan::ExtendedId::new(0x1ABCDE).unwrap()),
            false,
            &[9; 8],
        ),
    ] {
        assert_eq!(wire_frame(&w.to_bus_frame().unwrap()), w);
    }
    let mut fd = WireFrame::new(
        SId::Standard(StandardId::new(0x10).unwrap()),
        true,
        &[7; 16],
    );
    fd.fd_flags |= 1;
    assert_eq!(wire_frame(&fd.to_bus_frame().unwrap()), fd);
}

#[test]
fn bad_node_lists_are_refused_with_clear_messages() {
    let err = |nodes: &[(&str, &str)]| {
        BusEmuSettings::new(BusEmuOptions {
            nodes: nodes
                .iter()
                .map(|(a, b)| (a.to_string(), b.to_string()))
                .collect(),
            ..BusEmuOptions::default()
        })
        .unwrap_err()
        .to_string()
    };
    assert!(err(&[]).contains("no node"));
    let e = err(&[("plant", "vcan0"), ("ctrl", "vcan0")]);
    assert!(
        e.contains("interface vcan0 is already another node's"),
        "{e}"
    );
    assert!(err(&[("a", "vcan0"), ("a", "vcan1")]).contains("two nodes with this name"));
    assert!(err(&[("background", "vcan0")]).contains("emulator's own node"));
    assert!(err(&[("a b", "vcan0")]).contains("node name"));
    let mut o = BusEmuOptions {
        nodes: vec![("a".into(), "vcan0".into())],
        ..BusEmuOptions::default()
    };
    o.section = Some(
        toml::from_str(
            "bitrate = 125000\nerrors = { bursts = [{ from_ns = 0, to_ns = 1, node = 3 }] }",
        )
        .unwrap(),
    );
    let e = BusEmuSettings::new(o.clone()).unwrap_err().to_string();
    assert!(e.contains("bus.errors.bursts[0].node = 3"), "{e}");
    o.section = None;
    o.bitrate = Some(2_000_000);
    let e = BusEmuSettings::new(o).unwrap_err().to_string();
    assert!(e.contains("bus.bitrate"), "{e}");
}
