//! What the figures were measured on: CPU, cores, kernel, native or inside the VM.

use serde::{Deserialize, Serialize};

/// The machine a section ran on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    /// `native` or `vm` (inside `scripts/vm-run`'s qemu TCG guest).
    pub label: String,
    /// Human-readable description of where it ran.
    pub environment: String,
    pub cpu: String,
    /// CPUs this process may use.
    pub cores: usize,
    pub kernel: String,
    /// e.g. "CPU has the hypervisor flag (the host itself is a VM)", "uid 0".
    pub notes: Vec<String>,
}

fn read(path: &str) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// True inside `scripts/vm-run` (it sets `DSMC_IN_VM=1`; its guest kernel command line
/// also says so via the `dsmc` tag on 9p, checked as a fallback).
pub fn in_vm() -> bool {
    if std::env::var("DSMC_IN_VM").is_ok_and(|v| v == "1") {
        return true;
    }
    read("/proc/mounts")
        .lines()
        .any(|l| l.starts_with("hostroot ") && l.contains(" 9p "))
}

impl Machine {
    pub fn detect() -> Machine {
        let cpuinfo = read("/proc/cpuinfo");
        let cpu = cpuinfo
            .lines()
            .find(|l| l.starts_with("model name"))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_else(|| "unknown CPU".into());
        let hypervisor = cpuinfo
            .lines()
            .any(|l| l.starts_with("flags") && l.split_whitespace().any(|f| f == "hypervisor"));
        let cores = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1);
        let kernel = format!(
            "{} {}",
            read("/proc/sys/kernel/ostype").trim(),
            read("/proc/sys/kernel/osrelease").trim()
        );
        let vm = in_vm();
        let mut notes = Vec::new();
        if hypervisor {
            notes.push(if vm {
                "qemu TCG guest CPU".into()
            } else {
                "CPU reports the hypervisor flag: this host is itself a virtual machine".to_string()
            });
        }
        if nix::unistd::getuid().is_root() {
            notes.push("running as root".into());
        }
        if let Ok(v) = std::env::var("DSMC_VCAN_ECHO") {
            notes.push(format!("vcan echo={v}"));
        }
        let environment = if vm {
            "inside the qemu TCG VM of scripts/vm-run (software CPU emulation, 1 vCPU)".to_string()
        } else {
            "native (no VM runner)".to_string()
        };
        Machine {
            label: if vm { "vm".into() } else { "native".into() },
            environment,
            cpu,
            cores,
            kernel,
            notes,
        }
    }
}
