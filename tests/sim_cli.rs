//! `dsmc sim` end to end: files written, summary contents, config errors exit 2.

use std::process::Command;

fn dsmc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dsmc"))
}

#[test]
fn sim_writes_trace_summary_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/ch6_random_delay_loss.toml"
    );
    let out = dsmc()
        .args(["sim", "--config", cfg, "--out"])
        .arg(dir.path())
        .args(["--seed", "5", "--set", "sim.duration=2.0"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("seed 5"), "{stdout}");
    let (n, rows) = dsmc_can::closedloop::read_trace(std::io::BufReader::new(
        std::fs::File::open(dir.path().join("trace.csv")).unwrap(),
    ))
    .unwrap();
    assert_eq!((n, rows.len()), (2, 67));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(s["seed"], 5);
    assert_eq!(s["config"]["sim"]["seed"], 5);
    assert!(
        s["metrics"]["verdict"]["rule"]
            .as_str()
            .unwrap()
            .contains("stable iff")
    );
    assert!(s["metrics"]["iae"].is_number());
    let png = std::fs::read(dir.path().join("response.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn bad_config_exits_2_with_key_path() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/ch4_dc_motor_bartoszewicz.toml"
    ))
    .unwrap();
    std::fs::write(
        &bad,
        text.replace("x0 = [0.0, 0.0]", "x0 = [0.0, 0.0, 1.0]"),
    )
    .unwrap();
    let out = dsmc()
        .args(["sim", "--config"])
        .arg(&bad)
        .args(["--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml:") && err.contains("plant.x0") && err.contains("length n = 2"),
        "{err}"
    );
    let out = dsmc()
        .args(["sim", "--config"])
        .arg(&bad)
        .args(["--out"])
        .arg(dir.path())
        .args(["--set", "plant.x0=[1,2]", "--set", "law.psi=-1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("law.psi = -1"));
    let out = dsmc()
        .args(["sim", "--config", "/nonexistent.toml", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read config"));
}

/// `--intersample-trace` writes the inter-sample grid (sim.intersample points per
/// period, up to the last sample) and summary.json carries its metrics.
#[test]
fn sim_writes_the_intersample_trace_on_request() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/ch3_dc_motor_gao.toml"
    );
    let out = dsmc()
        .args([
            "sim",
            "--config",
            cfg,
            "--no-plots",
            "--intersample-trace",
            "--out",
        ])
        .arg(dir.path())
        .args(["--set", "sim.intersample=4"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.path().join("intersample.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("k,j,t,r,x0,x1,y,e,u_a,d"));
    assert_eq!(
        lines.count(),
        99 * 4 + 1,
        "100 periods, 4 points each, to the last sample"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    let m = &s["metrics"];
    assert_eq!(m["intersample"]["per_period"], 4);
    assert!(
        m["intersample"]["tail_max_abs_e"].as_f64().unwrap()
            > m["tail_max_abs_e"].as_f64().unwrap()
    );
    assert!(m["max_abs_u_a"].as_f64().is_some());
    assert!(String::from_utf8_lossy(&out.stdout).contains("between samples (h/4)"));
}
