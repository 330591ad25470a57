//! The CAN bus model as the simulator's network (`sim::busnet`, `[bus]`): an idle fast bus
//! is the constant-delay simulation with the frames' wire time, priorities order the
//! loops' delays, observed response times stay within the Davis et al. (2007) bound,
//! bus-off loses frames, runs are deterministic by seed.

use dsmc_can::config::LoopConfig;
use dsmc_can::sim::busnet::{FrameRole, Outcome, simulate_bus};
use dsmc_can::sim::simulate;

/// The ch.4 DC-motor loop (Bartoszewicz law, Thiran surface, (3.33) actuator), no network.
const LOOP: &str = r#"
[plant]
preset = "dc-motor"
x0 = [0.0, 0.0]
[timing]
h = 0.03
[design]
cs = [2.5156, 31.6288]
[law]
kind = "bartoszewicz"
psi = 1500.0
compensator = "thesis-thiran"
[actuator]
kind = "thesis-3.33"
[disturbance]
kind = "sine"
amplitude = 0.2
freq = 0.5
[reference]
kind = "step"
value = 1.0
[sim]
duration = 1.5
seed = 1
"#;

fn cfg(extra: &str) -> LoopConfig {
    LoopConfig::from_toml_str(&format!("{LOOP}\n{extra}")).unwrap()
}

/// Worst-case classic frame with an 11-bit ID and n data bytes, including the 3-bit
/// intermission: 47 + 8n + ⌊(34 + 8n − 1)/4⌋ (Davis et al. 2007, section 2).
fn worst_bits(n: u64) -> u64 {
    47 + 8 * n + (34 + 8 * n - 1) / 4
}

#[test]
fn an_idle_fast_bus_is_the_constant_delay_simulation_with_the_wire_time() {
    // 1 Mbit/s, worst-case lengths (constant): the two SENSOR frames go back to back, the
    // second ends 3 intermission bits before 2·C; the COMMAND takes C − 3.
    let c = worst_bits(8);
    assert_eq!(c, 135);
    let tau_sc = (2 * c - 3) as f64 * 1e-6;
    let tau_ca = (c - 3) as f64 * 1e-6;
    // a compute time of 10 bits: the COMMAND is submitted on an idle bus (at the SENSOR's
    // end of EOF it would wait out the 3-bit intermission first)
    let mut bus = cfg("[bus]\nbitrate = 1000000\nlength = \"worst_case\"\n");
    bus.sim.compute_time = 10e-6;
    let run = simulate_bus(&bus, None).unwrap();
    assert_eq!(run.loops.len(), 1);
    let rows = &run.loops[0].result.rows;
    let mut constant = cfg(&format!(
        "[network.sc]\ndelay = {{ kind = \"constant\", value = {tau_sc} }}\n\
         [network.ca]\ndelay = {{ kind = \"constant\", value = {tau_ca} }}\n"
    ));
    constant.sim.compute_time = 10e-6;
    let reference = simulate(&constant, None).unwrap();
    assert_eq!(rows.len(), reference.rows.len());
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
    for (a, b) in rows.iter().zip(&reference.rows) {
        assert!(
            close(a.tau_sc, b.tau_sc),
            "k {}: tau_sc {} vs {}",
            a.k,
            a.tau_sc,
            b.tau_sc
        );
        assert!(
            close(a.tau_ca, b.tau_ca),
            "k {}: tau_ca {} vs {}",
            a.k,
            a.tau_ca,
            b.tau_ca
        );
        for i in 0..2 {
            assert!(
                close(a.x[i], b.x[i]),
                "k {}: x{i} {} vs {}",
                a.k,
                a.x[i],
                b.x[i]
            );
        }
        assert!(
            close(a.u, b.u) && close(a.u_a, b.u_a) && close(a.s, b.s),
            "k {}",
            a.k
        );
        assert_eq!((a.lost_sc, a.lost_ca), (b.lost_sc, b.lost_ca));
    }
    // the wire time of every frame is the independently computed C − 3 bits
    for f in &run.frames {
        assert_eq!(f.wire_ns(), Some((c - 3) * 1000), "{f:?}");
    }
}

#[test]
fn the_higher_priority_loop_sees_less_delay() {
    let run = simulate_bus(&cfg("[bus]\nbitrate = 125000\ncopies = 2\n"), None).unwrap();
    let mean = |i: usize, f: fn(&dsmc_can::closedloop::TraceRow) -> f64| {
        let r = &run.loops[i].result.rows;
        r.iter().map(f).sum::<f64>() / r.len() as f64
    };
    let (sc0, sc1) = (mean(0, |r| r.tau_sc), mean(1, |r| r.tau_sc));
    let (ca0, ca1) = (mean(0, |r| r.tau_ca), mean(1, |r| r.tau_ca));
    assert_eq!(run.loops[0].base_id, 0x100);
    assert_eq!(run.loops[1].base_id, 0x120);
    // both sample at k·h: loop 1's sensor frames wait for loop 0's two (≈ 2 × 1 ms)
    assert!(sc1 > sc0 + 1.5e-3, "tau_sc {sc0} vs {sc1}");
    assert!(sc0 > 1.5e-3 && sc0 < 2.5e-3, "tau_sc loop 0 {sc0}");
    assert!(ca0 > 0.0 && ca1 > 0.0);
    for l in &run.loops {
        assert_eq!(l.result.stats.sensor_samples_lost, 0);
        assert_eq!(l.result.stats.commands_lost, 0);
    }
}

#[test]
fn observed_response_times_stay_within_the_davis_bound() {
    let mut c = cfg(r#"
[bus]
bitrate = 125000
copies = 4
[[bus.sources]]
id = 0x050
len = 8
payload = { kind = "random" }
release = { kind = "periodic", period_ns = 7000000, jitter_ns = 1000000 }
[[bus.sources]]
id = 0x400
len = 8
payload = { kind = "random" }
release = { kind = "sporadic", min_gap_ns = 5000000, mean_extra_ns = 3000000 }
"#);
    c.sim.duration = 3.0;
    c.sim.seed = 4;
    c.sim.compute_time = 0.0005;
    let run = simulate_bus(&c, None).unwrap();
    let s = &run.summary;
    assert!(s.bound_applies, "{}", s.bound_note);
    assert_eq!(s.loops, 4);
    // 4 loops × (2 sensor + 1 command) + 2 sources
    assert_eq!(
        s.ids.len(),
        14,
        "{:?}",
        s.ids.iter().map(|i| &i.id).collect::<Vec<_>>()
    );
    let mut reached = 0.0f64;
    for id in &s.ids {
        let (Some(max), Some(bound)) = (id.max_us, id.bound_us) else {
            panic!("{} has no bound or no frame: {id:?}", id.id);
        };
        assert!(id.delivered > 0);
        assert!(
            max <= bound,
            "{} {}: observed {max} us > bound {bound} us",
            id.id,
            id.name
        );
        reached = reached.max(max / bound);
    }
    // the loops all sample at k·h: the lowest loop meets the others' frames every period
    assert!(reached > 0.5, "largest observed / bound = {reached}");
    // bus load = busy time / duration; the analysed set's worst case is above it
    assert!(
        s.load > 0.1 && s.load < s.utilisation_worst_case,
        "{} vs {}",
        s.load,
        s.utilisation_worst_case
    );
}

#[test]
fn the_lowest_priority_loop_sees_the_wait_in_its_frames() {
    let run = simulate_bus(&cfg("[bus]\nbitrate = 125000\ncopies = 3\n"), None).unwrap();
    let q = |lp: u16| {
        run.frames
            .iter()
            .filter(|f| f.loop_index == Some(lp) && f.role == FrameRole::Sensor)
            .filter_map(|f| f.queueing_ns())
            .max()
            .unwrap()
    };
    assert!(q(0) < q(1) && q(1) < q(2), "{} {} {}", q(0), q(1), q(2));
}

#[test]
fn a_bus_off_plant_loses_its_samples_and_the_loop_comes_back() {
    // every transmission of loop 0's plant node (node 1) fails from 0.5 s to 0.6 s
    let run = simulate_bus(
        &cfg(r#"
[bus]
bitrate = 500000
plant_node = { recovery = { kind = "restart_ms", ms = 50 } }
errors = { bursts = [{ from_ns = 500000000, to_ns = 600000000, node = 1 }] }
"#),
        None,
    )
    .unwrap();
    let l = &run.loops[0];
    let off = run
        .summary
        .state_changes
        .iter()
        .filter(|c| c.node == 1 && c.state == dsmc_can::net::canbus::ErrorState::BusOff)
        .count();
    assert!(off >= 1, "{:?}", run.summary.state_changes);
    assert!(
        l.result.stats.sensor_samples_lost >= 2,
        "{:?}",
        l.result.stats
    );
    assert!(
        l.bus.sensor_refused + l.bus.sensor_dropped > 0,
        "{:?}",
        l.bus
    );
    let lost_frames = run
        .frames
        .iter()
        .filter(|f| f.role == FrameRole::Sensor && f.outcome != Outcome::Delivered)
        .count();
    assert!(lost_frames > 0);
    // before the burst and well after it every sample arrives
    let rows = &l.result.rows;
    assert!(rows.iter().filter(|r| r.t < 0.49).all(|r| r.lost_sc == 0));
    assert!(
        rows.iter()
            .filter(|r| r.t > 0.75)
            .all(|r| r.lost_sc == 0 && !r.lost_ca)
    );
}

#[test]
fn runs_are_deterministic_by_seed() {
    let text = r#"
[bus]
bitrate = 250000
copies = 2
errors = { ber = 0.0002 }
[[bus.sources]]
id = 0x090
len = 8
payload = { kind = "random" }
release = { kind = "sporadic", min_gap_ns = 1000000, mean_extra_ns = 2000000 }
"#;
    let a = simulate_bus(&cfg(text), None).unwrap();
    let b = simulate_bus(&cfg(text), None).unwrap();
    assert_eq!(a.frames, b.frames);
    assert!(a.summary.error_frames > 0);
    for (x, y) in a.loops.iter().zip(&b.loops) {
        assert_eq!(
            format!("{:?}", x.result.rows),
            format!("{:?}", y.result.rows)
        );
    }
    let mut c = cfg(text);
    c.sim.seed = 2;
    let c = simulate_bus(&c, None).unwrap();
    assert_ne!(a.frames, c.frames);
}

#[test]
fn a_bus_config_with_drawn_delays_is_refused_with_its_key() {
    let e = LoopConfig::from_toml_str(&format!(
        "{LOOP}\n[network.sc]\ndelay = {{ kind = \"constant\", value = 0.001 }}\n[bus]\nbitrate = 500000\n"
    ))
    .unwrap_err();
    assert_eq!(e.key, "network.sc", "{e}");
    let e = LoopConfig::from_toml_str(&format!("{LOOP}\n[bus]\nbitrate = 5000000\n")).unwrap_err();
    assert_eq!(e.key, "bus.bitrate", "{e}");
    let e = LoopConfig::from_toml_str(&format!("{LOOP}\n[bus]\nbitrate = 500000\ncopies = 0\n"))
        .unwrap_err();
    assert_eq!(e.key, "bus.copies", "{e}");
    let e = LoopConfig::from_toml_str(&format!("{LOOP}\n[bus]\nbitrate = 500000\nload = -1\n"))
        .unwrap_err();
    assert_eq!(e.key, "bus.load", "{e}");
}

#[test]
fn further_loops_come_from_their_own_files_at_their_base_ids() {
    let dir = tempfile::tempdir().unwrap();
    let other = LOOP.replace("h = 0.03", "h = 0.02");
    std::fs::write(dir.path().join("other.toml"), &other).unwrap();
    let main = format!(
        "{LOOP}\n[bus]\nbitrate = 250000\n[[bus.loops]]\nconfig = \"other.toml\"\nbase_id = 0x200\n\
         set = [\"law.psi=1000\"]\n"
    );
    let path = dir.path().join("main.toml");
    std::fs::write(&path, &main).unwrap();
    let cfg = LoopConfig::from_file(&path).unwrap();
    let run = simulate_bus(&cfg, Some(dir.path())).unwrap();
    assert_eq!(run.loops.len(), 2);
    assert_eq!(run.loops[1].base_id, 0x200);
    assert_eq!(run.loops[1].cfg.timing.h, 0.02);
    assert_eq!(run.loops[1].result.rows.len(), 75);
    assert!(run.frames.iter().any(|f| f.id == 0x208));
    // the same base twice is refused
    let clash = main.replace("0x200", "0x100");
    std::fs::write(&path, clash).unwrap();
    let cfg = LoopConfig::from_file(&path).unwrap();
    let e = simulate_bus(&cfg, Some(dir.path())).unwrap_err();
    assert!(e.to_string().contains("base ID 0x100"), "{e}");
}

#[test]
fn a_fifo_plant_node_with_low_priority_traffic_inverts_priorities() {
    // loop 0's plant node also sends a burst of 0x700 frames every period just before
    // sampling; behind them in a FIFO its sensor frames wait for loop 1's frames
    let text = |queue: &str| {
        format!(
            "[bus]\nbitrate = 125000\ncopies = 2\nsources_node = 1\n\
             plant_node = {{ queue = \"{queue}\", depth = 10 }}\n\
             [[bus.sources]]\nid = 0x700\nlen = 8\n\
             release = {{ kind = \"periodic\", period_ns = 30000000, offset_ns = 29990000 }}\n\
             [[bus.sources]]\nid = 0x701\nlen = 8\n\
             release = {{ kind = \"periodic\", period_ns = 30000000, offset_ns = 29995000 }}\n"
        )
    };
    let mean_sc = |run: &dsmc_can::sim::busnet::BusRun, i: usize| {
        let r = &run.loops[i].result.rows[1..];
        r.iter().map(|r| r.tau_sc).sum::<f64>() / r.len() as f64
    };
    let prio = simulate_bus(&cfg(&text("priority")), None).unwrap();
    let fifo = simulate_bus(&cfg(&text("fifo")), None).unwrap();
    assert!(!fifo.summary.bound_applies);
    // priority queue: loop 0 first; FIFO: loop 0 after the 0x700 frames and loop 1
    assert!(mean_sc(&prio, 0) < mean_sc(&prio, 1));
    assert!(
        mean_sc(&fifo, 0) > mean_sc(&fifo, 1),
        "{} {}",
        mean_sc(&fifo, 0),
        mean_sc(&fifo, 1)
    );
}
