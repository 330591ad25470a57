#![allow(clippy::needless_range_loop)] // index loops read like the equations
//! The daemons' logic closes the loop exactly like the simulator: PlantCore
//! and ControllerCore wired together through the real wire codec (f32
//! values, µs stamps), with the configured constant delays applied to the
//! kernel RX times, reproduce `sim::simulate` of the same config. The only
//! difference is the f32 quantisation of state and command on the wire.

use dsmc_can::can::{CommandFrame, IdMap, Message, SampleKind, SensorFrame, stamp_us};
use dsmc_can::closedloop::trace::TraceRow;
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::controller::ControllerCore;
use dsmc_can::daemon::plant::PlantCore;
use dsmc_can::daemon::reject::RejectCounts;
use dsmc_can::sim::simulate;

#[path = "support/loop_toml.rs"]
mod loop_toml;

const T0: i64 = 1_765_000_000_000_000_000;

fn config(tau_sc: f64, tau_ca: f64, extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!(
        r#"
[actuator]
kind = "thesis-3.33"
[network.sc]
delay = {{ kind = "constant", value = {tau_sc} }}
[network.ca]
delay = {{ kind = "constant", value = {tau_ca} }}
[disturbance]
kind = "sine"
amplitude = 0.2
freq = 0.5
[reference]
kind = "step"
value = 1.0
[sim]
duration = 3.0
{extra}
"#
    ));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("config: {e}"))
}

/// Run the two cores against each other for `periods` periods.
fn pure_loop(cfg: &LoopConfig, tau_sc_ns: i64, tau_ca_ns: i64) -> Vec<TraceRow> {
    let map = IdMap::default();
    let mut plant = PlantCore::new(cfg, None).expect("plant");
    let mut ctl = ControllerCore::new(cfg, None).expect("controller");
    let mut rej = RejectCounts::default();
    let h_ns = (cfg.timing.h * 1e9).round() as i64;
    let n = plant.n();
    let periods = cfg.periods() as u64;
    let mut rows = Vec::new();
    let mut cmd_seq = 0u8;
    for k in 0..periods {
        let tk = T0 + k as i64 * h_ns;
        plant
            .check_timeout(k as f64 * cfg.timing.h)
            .expect("timeout");
        let (done, x) = plant.sample(k, k as f64 * cfg.timing.h).expect("sample");
        rows.extend(done);
        let mut steps = Vec::new();
        for i in 0..n {
            let f = SensorFrame {
                seq: k as u8,
                index: i as u8,
                count: n as u8,
                kind: SampleKind::State,
                t_us: stamp_us(tk),
                value: x[i] as f32,
            }
            .encode(&map)
            .expect("encode");
            let rx = tk + tau_sc_ns;
            while let Some(s) = ctl.poll_deadline(rx) {
                steps.push(s);
            }
            let m = Message::decode_frame(&f, &map).expect("decode");
            steps.extend(ctl.on_message(&m, rx, &mut rej).into_iter().flatten());
        }
        for st in steps {
            let tx = st.rx_ns;
            let f = CommandFrame {
                seq: cmd_seq,
                index: 0,
                sample_ref: (st.k as u8) & 0x0F,
                t_us: stamp_us(tx),
                u: st.u as f32,
            }
            .encode(&map)
            .expect("encode");
            cmd_seq = cmd_seq.wrapping_add(1);
            let Ok(Message::Command(c)) = Message::decode_frame(&f, &map) else {
                panic!("command decode")
            };
            let rx = tx + tau_ca_ns;
            let stamp_delay = dsmc_can::can::stamp_delay_ns(c.t_us, rx) as f64 * 1e-9;
            plant
                .on_command(&c, (rx - T0) as f64 * 1e-9, stamp_delay)
                .expect("command");
        }
    }
    rows.extend(plant.close_row());
    assert_eq!(rej.total(), 0);
    assert_eq!(ctl.stats().samples_complete, periods, "{:?}", ctl.stats());
    rows
}

fn compare(tau_sc: f64, tau_ca: f64) {
    let cfg = config(tau_sc, tau_ca, "");
    let sim = simulate(&cfg, None).expect("sim");
    let rows = pure_loop(
        &cfg,
        (tau_sc * 1e9).round() as i64,
        (tau_ca * 1e9).round() as i64,
    );
    assert_eq!(rows.len(), sim.rows.len());
    let mut worst = 0.0f64;
    for (a, b) in rows.iter().zip(&sim.rows) {
        assert_eq!(a.k, b.k);
        for i in 0..2 {
            worst = worst.max((a.x[i] - b.x[i]).abs() / (1.0 + b.x[i].abs()));
        }
        assert!(
            (a.u - b.u).abs() <= 1e-3 * (1.0 + b.u.abs()),
            "k {}: u {} vs sim {}",
            a.k,
            a.u,
            b.u
        );
        assert!(
            (a.u_a - b.u_a).abs() <= 1e-3 * (1.0 + b.u_a.abs()),
            "k {}: u_a {} vs sim {}",
            a.k,
            a.u_a,
            b.u_a
        );
        assert!(
            (a.alpha_p - b.alpha_p).abs() < 1e-9,
            "k {}: alpha' {} vs {}",
            a.k,
            a.alpha_p,
            b.alpha_p
        );
        assert!((a.tau_ca - b.tau_ca).abs() < 1e-9);
        assert_eq!(a.lost_ca, b.lost_ca);
    }
    // f32 on the wire: relative 6e-8 per value, amplified a little by the loop
    eprintln!("worst relative state difference {worst:e}");
    assert!(worst < 1e-5, "worst relative state difference {worst}");
    let last = rows.last().expect("rows");
    assert!(
        (last.y - 1.0).abs() < 0.05,
        "the loop tracks the step: y = {}",
        last.y
    );
}

#[test]
fn daemon_logic_reproduces_the_simulator_at_thesis_delays() {
    compare(0.0064, 0.0064);
}

#[test]
fn daemon_logic_reproduces_the_simulator_at_unequal_delays() {
    compare(0.0021, 0.0113);
}
