//! The daemons' command lines on the host: bad configs exit 2 naming the key
//! path, a missing CAN (this host's kernel has none; elsewhere the interface
//! does not exist) exits 3 with an actionable message. Real processes.

use std::process::Command;

#[path = "support/loop_toml.rs"]
mod loop_toml;

fn config(overrides: &str) -> String {
    loop_toml::dc_motor_loop(overrides)
}

fn dsmc(args: &[&str], config: &str) -> (i32, String) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("loop.toml");
    std::fs::write(&path, config).expect("write");
    let out = Command::new(env!("CARGO_BIN_EXE_dsmc"))
        .args(args)
        .arg("--config")
        .arg(&path)
        .output()
        .expect("run dsmc");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_config_exits_2_with_the_key_path() {
    for what in ["plant", "controller"] {
        let (code, err) = dsmc(&[what], &config("[controller]\nfailsafe_periods = 0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("controller.failsafe_periods"), "{what}: {err}");
        let (code, err) = dsmc(&[what], &config("[plant_daemon]\nsafe_inptu = 1.0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(
            err.contains("plant_daemon.safe_inptu"),
            "unknown keys are errors: {err}"
        );
        let (code, err) = dsmc(&[what], &config("[can]\nbase_id = 0x7F0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("can.base_id"), "{err}");
        let (code, err) = dsmc(&[what, "--duration", "-1"], &config(""));
        assert_eq!(code, 2, "{what}: {err}");
    }
    let (code, err) = dsmc(
        &["plant"],
        &config("[plant_daemon]\ndelay_source = \"sync\"\n"),
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("plant_daemon.delay_source"), "{err}");
    let (code, err) = dsmc(
        &["controller"],
        &config("[law]\nkind = \"multirate\"\npsi = 1500.0\nlambda = 9"),
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("law.lambda"),
        "more output samples than SENSOR ids: {err}"
    );
}

#[test]
fn no_can_exits_3_with_a_hint() {
    for what in ["plant", "controller"] {
        let (code, err) = dsmc(&[what, "--can", "nocan7"], &config(""));
        assert_eq!(code, 3, "{what}: {err}");
        assert!(
            err.contains("no SocketCAN support") || err.contains("`nocan7` does not exist"),
            "{what}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
}

#[test]
fn test_config_overrides_merge_table_by_table() {
    let t: toml::Table = config(
        "title = \"t\"\n[plant]\nx0 = [1.0, 0.0]\n[law]\nkind = \"gao\"\nq = 30.0\n\
        epsilon = 2000.0\n[network.sc]\ndelay = { kind = \"constant\", value = 0.01 }\n",
    )
    .parse()
    .expect("merged text is TOML");
    assert_eq!(t["title"].as_str(), Some("t"));
    assert_eq!(t["plant"]["x0"][0].as_float(), Some(1.0));
    assert_eq!(
        t["plant"]["preset"].as_str(),
        Some("dc-motor"),
        "the other keys of a merged table stay"
    );
    assert!(
        t["law"].get("psi").is_none(),
        "a table with `kind` replaces the base's whole"
    );
    assert_eq!(t["law"]["q"].as_float(), Some(30.0));
    assert_eq!(t["network"]["sc"]["delay"]["value"].as_float(), Some(0.01));
    assert_eq!(t["timing"]["h"].as_float(), Some(0.03));
}
