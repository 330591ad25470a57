//! Reproducibility and the trace format: same seed → identical trace,
//! different seed → different delays; CSV round trip is bit-exact.

use dsmc_can::closedloop::{TraceWriter, read_trace};
use dsmc_can::config::LoopConfig;
use dsmc_can::sim::simulate;

fn ch6(extra: &[&str]) -> LoopConfig {
    let p = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/ch6_random_delay_loss.toml"
    );
    let o: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    LoopConfig::load(p, &o).unwrap()
}

fn bits(rows: &[dsmc_can::closedloop::TraceRow]) -> Vec<u64> {
    rows.iter()
        .flat_map(|r| [r.t, r.x[0], r.x[1], r.s, r.u, r.u_a, r.tau_sc, r.tau_ca].map(f64::to_bits))
        .collect()
}

#[test]
fn same_seed_same_trace() {
    let a = simulate(&ch6(&["sim.seed=11"]), None).unwrap();
    let b = simulate(&ch6(&["sim.seed=11"]), None).unwrap();
    assert_eq!(bits(&a.rows), bits(&b.rows));
    assert_eq!(a.stats, b.stats);
}

#[test]
fn different_seed_different_delays_and_losses() {
    let a = simulate(&ch6(&["sim.seed=11"]), None).unwrap();
    let b = simulate(&ch6(&["sim.seed=12"]), None).unwrap();
    let da: Vec<f64> = a.rows.iter().map(|r| r.tau_sc).collect();
    let db: Vec<f64> = b.rows.iter().map(|r| r.tau_sc).collect();
    let differ = da.iter().zip(&db).filter(|(x, y)| x != y).count();
    assert!(
        differ > da.len() * 9 / 10,
        "only {differ} of {} delays differ",
        da.len()
    );
    let la: Vec<u32> = a.rows.iter().map(|r| r.lost_sc).collect();
    let lb: Vec<u32> = b.rows.iter().map(|r| r.lost_sc).collect();
    assert_ne!(la, lb);
    // delays follow the configured model: total in [3, 55] ms split evenly
    for r in &a.rows {
        assert!(
            (r.tau_sc - r.tau_ca).abs() < 1e-15 || r.tau_ca.is_nan(),
            "split: {} vs {}",
            r.tau_sc,
            r.tau_ca
        );
        assert!(
            (0.0015 - 1e-12..=0.0275 + 1e-12).contains(&r.tau_sc),
            "tau_sc = {}",
            r.tau_sc
        );
    }
}

#[test]
fn trace_csv_round_trip_is_exact() {
    let a = simulate(&ch6(&[]), None).unwrap();
    let mut w = TraceWriter::new(Vec::new(), a.n).unwrap();
    for r in &a.rows {
        w.write(r).unwrap();
    }
    let text = w.into_inner();
    let header = std::str::from_utf8(&text)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .to_string();
    assert_eq!(
        header,
        "k,t,r,x0,x1,y,e,s,u,u_a,d,tau_sc,tau_ca,alpha,alpha_p,lost_sc,lost_ca,saturated"
    );
    let (n, rows) = read_trace(&text[..]).unwrap();
    assert_eq!(n, 2);
    assert_eq!(rows.len(), a.rows.len());
    for (x, y) in rows.iter().zip(&a.rows) {
        assert_eq!(x.k, y.k);
        assert_eq!(x.lost_sc, y.lost_sc);
        assert_eq!(x.lost_ca, y.lost_ca);
        for (p, q) in [
            (x.t, y.t),
            (x.x[0], y.x[0]),
            (x.x[1], y.x[1]),
            (x.s, y.s),
            (x.u_a, y.u_a),
            (x.tau_ca, y.tau_ca),
            (x.alpha_p, y.alpha_p),
        ] {
            assert!(
                p.to_bits() == q.to_bits() || (p.is_nan() && q.is_nan()),
                "{p} vs {q}"
            );
        }
    }
}

#[test]
fn bad_trace_files_are_errors() {
    assert!(read_trace(&b""[..]).is_err());
    assert!(read_trace(&b"k,t\n1,2\n"[..]).is_err());
    let hdr = "k,t,r,x0,x1,y,e,s,u,u_a,d,tau_sc,tau_ca,alpha,alpha_p,lost_sc,lost_ca,saturated\n";
    let e = read_trace(format!("{hdr}0,0,0,1,2,3\n").as_bytes())
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 2") && e.contains("fields"), "{e}");
    let e = read_trace(format!("{hdr}0,0,0,1,x,3,0,0,0,0,0,0,0,0,0,0,0,0\n").as_bytes())
        .unwrap_err()
        .to_string();
    assert!(e.contains("x1") && e.contains("not a number"), "{e}");
}
