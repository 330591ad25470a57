//! Sweep grid parsing, law variants and a small parallel sweep.

use dsmc_can::config::LoopConfig;
use dsmc_can::sim::sweep::{aggregate, grid_points, parse_axis, parse_law, run_sweep, to_csv};

const CFG: &str = include_str!("../examples/ch4_dc_motor_bartoszewicz.toml");

#[test]
fn axes() {
    let a = parse_axis("tau=0.0:0.03:0.002").unwrap();
    assert_eq!(a.name, "tau");
    assert_eq!(a.values.len(), 16);
    assert!((a.values[15] - 0.03).abs() < 1e-12);
    assert_eq!(
        parse_axis("loss=0,0.1,0.3").unwrap().values,
        vec![0.0, 0.1, 0.3]
    );
    for bad in [
        "tau",
        "tau=1:0:0.1",
        "tau=0:1:0",
        "tau=a,b",
        "=1,2",
        "tau=0:1",
    ] {
        assert!(parse_axis(bad).is_err(), "{bad}");
    }
    let pts = grid_points(&[
        parse_axis("a=1,2,3").unwrap(),
        parse_axis("b=10,20").unwrap(),
    ]);
    assert_eq!(
        pts,
        vec![
            vec![1.0, 10.0],
            vec![2.0, 10.0],
            vec![3.0, 10.0],
            vec![1.0, 20.0],
            vec![2.0, 20.0],
            vec![3.0, 20.0]
        ]
    );
}

#[test]
fn laws_and_small_sweep() {
    let base = LoopConfig::from_toml_str(CFG).unwrap();
    let laws: Vec<_> = [
        "gao",
        "bartoszewicz+predictor",
        "mine={kind=\"bartoszewicz\",psi=100.0}",
    ]
    .iter()
    .map(|l| parse_law(l, &base).unwrap())
    .collect();
    assert!(parse_law("pid", &base).is_err());
    let axes = vec![
        parse_axis("tau=0.0,0.02").unwrap(),
        parse_axis("loss=0,0.3").unwrap(),
    ];
    let rows = run_sweep(
        CFG,
        None,
        &["sim.duration=1.5".to_string()],
        &laws,
        &axes,
        2,
        || {},
    );
    assert_eq!(rows.len(), 3 * 4 * 2);
    assert!(
        rows.iter().all(|r| r.error.is_none()),
        "{:?}",
        rows.iter().find_map(|r| r.error.clone())
    );
    // deterministic seeds: the loss-free points do not depend on the seed
    let a = rows
        .iter()
        .find(|r| r.law == "gao" && r.point == vec![0.02, 0.0] && r.seed == 0)
        .unwrap();
    let b = rows
        .iter()
        .find(|r| r.law == "gao" && r.point == vec![0.02, 0.0] && r.seed == 1)
        .unwrap();
    assert_eq!(a.iae, b.iae);
    let pts = grid_points(&axes);
    let agg = aggregate(&rows, "mine", &pts);
    assert_eq!(agg.len(), 4);
    assert!(agg.iter().all(|(f, _)| (0.0..=1.0).contains(f)));
    let csv = to_csv(&rows, &axes);
    assert!(csv.starts_with("law,tau,loss,seed,stable,"));
    assert_eq!(csv.lines().count(), rows.len() + 1);
    // an invalid point is a row with an error, not a failure
    let bad = run_sweep(
        CFG,
        None,
        &[],
        &laws[..1],
        &[parse_axis("law.q=40").unwrap()],
        1,
        || {},
    );
    assert!(
        bad[0].error.as_deref().is_some_and(|e| e.contains("law.q")),
        "{:?}",
        bad[0].error
    );
}
