//! The daemons' command lines on the host: bad configs exit 2 naming the key
//! path, a missing CAN (this host's kernel has none; elsewhere the interface
//! does not exist) exits 3 with an actionable message. Real processes.

use std::process::Command;

const CONFIG: &str = r#"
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
"#;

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
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_config_exits_2_with_the_key_path() {
    for what in ["plant", "controller"] {
        let (code, err) = dsmc(&[what], &format!("{CONFIG}[controller]\nfailsafe_periods = 0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("controller.failsafe_periods"), "{what}: {err}");
        let (code, err) = dsmc(&[what], &format!("{CONFIG}[plant_daemon]\nsafe_inptu = 1.0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("plant_daemon.safe_inptu"), "unknown keys are errors: {err}");
        let (code, err) = dsmc(&[what], &format!("{CONFIG}[can]\nbase_id = 0x7F0\n"));
        assert_eq!(code, 2, "{what}: {err}");
        assert!(err.contains("can.base_id"), "{err}");
        let (code, err) = dsmc(&[what, "--duration", "-1"], CONFIG);
        assert_eq!(code, 2, "{what}: {err}");
    }
    let (code, err) = dsmc(&["plant"], &format!("{CONFIG}[plant_daemon]\ndelay_source = \"sync\"\n"));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("plant_daemon.delay_source"), "{err}");
    let (code, err) = dsmc(&["controller"], &CONFIG.replace("kind = \"bartoszewicz\"\npsi = 1500.0", "kind = \"multirate\"\npsi = 1500.0\nlambda = 4"));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("multirate"), "{err}");
}

#[test]
fn no_can_exits_3_with_a_hint() {
    for what in ["plant", "controller"] {
        let (code, err) = dsmc(&[what, "--can", "nocan7"], CONFIG);
        assert_eq!(code, 3, "{what}: {err}");
        assert!(
            err.contains("no SocketCAN support") || err.contains("`nocan7` does not exist"),
            "{what}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
}
