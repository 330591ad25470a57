//! Make sure the demo's two vcan interfaces exist and are up: create them
//! when we are root and the kernel has vcan, otherwise say exactly what to do.

use std::process::Command;

use super::DemoError;
use crate::can::socket::{is_up, probe_can_support};

const VM_HINT: &str = "run `scripts/demo`, which runs the demo inside a qemu VM with real SocketCAN \
                       when the host kernel has none (or: scripts/vm-run -- dsmc demo --out DIR)";

fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

fn run(prog: &str, args: &[&str]) -> Result<(), String> {
    match Command::new(prog).args(args).output() {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(format!(
            "`{prog} {}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Err(e) => Err(format!(
            "cannot run `{prog}`: {e} (apt-get install iproute2 kmod)"
        )),
    }
}

/// What [`ensure`] did.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct VcanSetup {
    pub created: Vec<String>,
    pub already_up: Vec<String>,
}

/// Ensure SocketCAN works and every interface in `ifaces` is up; `create`:
/// create missing ones (needs root).
pub fn ensure(ifaces: &[&str], create: bool) -> anyhow::Result<VcanSetup> {
    if probe_can_support().is_err() {
        if is_root() {
            // Modules may just not be loaded yet.
            let _ = run("modprobe", &["can-raw"]);
        }
        if let Err(e) = probe_can_support() {
            return Err(
                DemoError::NoCan(format!("this kernel has no SocketCAN ({e}); {VM_HINT}")).into(),
            );
        }
    }
    let mut setup = VcanSetup::default();
    for &i in ifaces {
        match is_up(i) {
            Some(true) => setup.already_up.push(i.to_string()),
            state => {
                if !create || !is_root() {
                    let what = if state.is_none() {
                        "does not exist"
                    } else {
                        "is down"
                    };
                    let why = if create {
                        "creating it needs root"
                    } else {
                        "--no-create was given"
                    };
                    return Err(DemoError::NoCan(format!(
                        "CAN interface {i} {what} and {why}: `sudo scripts/vcan-up 2` \
                         (or `sudo ip link add dev {i} type vcan && sudo ip link set {i} up`), then run \
                             again; or {VM_HINT}"
                    ))
                    .into());
                }
                if state.is_none() {
                    let _ = run("modprobe", &["vcan"]);
                    run("ip", &["link", "add", "dev", i, "type", "vcan"]).map_err(|e| {
                        DemoError::NoCan(format!("cannot create {i}: {e}; {VM_HINT}"))
                    })?;
                }
                run("ip", &["link", "set", "dev", i, "txqueuelen", "1000", "up"])
                    .map_err(|e| DemoError::NoCan(format!("cannot bring {i} up: {e}")))?;
                setup.created.push(i.to_string());
            }
        }
    }
    Ok(setup)
}
