//! Multirate output feedback (thesis ch.5, estimator 5.6 and law 5.16) on
//! real vcan: `dsmc demo` runs the plant (sending y at ζ = h/Λ on SENSOR_j,
//! kind = output), the gateway (constant 6.4 ms each way) and the controller
//! with `law.kind = "multirate"`, Λ = 3, and compares the plant's trace with
//! `dsmc sim` of the same config, with the tolerances of the state-feedback
//! comparison (tests/bus/e2e.rs: settling within 3 h of the simulation's,
//! |e| inside the simulation's 2 % band from then on). cantools with
//! dbc/dsmc.dbc decodes the output frames: count Λ, kind output, one frame
//! per output sample.

use crate::e2e::{assert_settles_like_the_simulation, cantools_decode, lock};

const LAW: &str = r#"law={kind="multirate",psi=1500.0,lambda=3,compensator="thesis-thiran"}"#;

#[test]
fn multirate_loop_over_the_gateway_settles_like_the_simulation() {
    let _g = lock();
    let (a, b) = (
        crate::common::TempVcan::new(),
        crate::common::TempVcan::new(),
    );
    let tmp = tempfile::tempdir().unwrap();
    let mut o = dsmc_can::demo::DemoOptions::new(tmp.path(), crate::common::dsmc_bin());
    o.seconds = Some(3.0);
    o.no_plots = true;
    o.rt = true;
    o.set = vec![
        format!("gateway.a={:?}", a.name),
        format!("gateway.b={:?}", b.name),
        LAW.into(),
    ];
    let r = dsmc_can::demo::run(&o).unwrap_or_else(|e| panic!("dsmc demo failed: {e:#}"));
    assert_settles_like_the_simulation(&r);
    // The controller ran the multirate law on full stacks nearly every period.
    let log = dsmc_can::demo::compare::ControllerLog::read(&r.files.controller_log).unwrap();
    let kinds = log.strs("kind").expect("kind column");
    let full = kinds.iter().filter(|k| **k == "sample").count();
    assert!(
        full + 10 >= kinds.len() && full >= 60,
        "{full} of {} periods on a full stack",
        kinds.len()
    );
    // The output frames as cantools reads them with our DBC.
    let text = std::fs::read_to_string(&r.files.bus_log).unwrap();
    let plant_side: String = text
        .lines()
        .filter(|l| l.contains(&format!(" {} ", a.name)))
        .map(|l| format!("{l}\n"))
        .collect();
    let mut per_seq = std::collections::BTreeMap::<u64, Vec<String>>::new();
    for m in cantools_decode(&plant_side) {
        let name = m["name"].as_str().unwrap_or("").to_string();
        if !name.starts_with("SENSOR_") {
            continue;
        }
        let s = &m["signals"];
        assert_eq!(s["kind"], 1, "{m}");
        assert_eq!(s["count"], 3, "{m}");
        per_seq
            .entry(s["seq"].as_u64().unwrap())
            .or_default()
            .push(name);
    }
    // Each period's frames in the order taken, no duplicates; every one of
    // SENSOR_0..2 in nearly all periods (the first and the last periods in
    // the log may be cut by the start-up and the stop).
    let order = ["SENSOR_0", "SENSOR_1", "SENSOR_2"];
    for (seq, v) in &per_seq {
        let idx: Vec<usize> = v
            .iter()
            .map(|n| order.iter().position(|o| o == n).expect("SENSOR_0..2"))
            .collect();
        assert!(idx.windows(2).all(|w| w[0] < w[1]), "seq {seq}: {v:?}");
    }
    let cut: Vec<(&u64, &Vec<String>)> = per_seq.iter().filter(|(_, v)| v.len() != 3).collect();
    assert!(
        cut.len() * 20 <= per_seq.len() && per_seq.len() >= 60,
        "{} of {} periods without all of SENSOR_0..2: {cut:?}",
        cut.len(),
        per_seq.len()
    );
}
