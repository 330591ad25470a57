//! `--rt`: SCHED_FIFO priority, mlockall, CPU affinity, each degrading to a warning.

use super::RtError;
use nix::errno::Errno;
use nix::sched::{CpuSet, sched_setaffinity};
use nix::sys::mman::{MlockAllFlags, mlockall};
use nix::unistd::Pid;
use serde::{Deserialize, Serialize};
use std::fmt;

/// What `--rt` asks for. All fields optional; the default asks for nothing.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RtRequest {
    /// SCHED_FIFO priority (1..=99 on Linux) for the calling thread.
    #[serde(default)]
    pub priority: Option<i32>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: no page faults on the control path.
    #[serde(default)]
    pub lock_memory: bool,
    /// Pin the calling thread to this CPU.
    #[serde(default)]
    pub cpu: Option<usize>,
}

/// One part of an [`RtRequest`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtStep {
    Priority,
    LockMemory,
    Affinity,
}

/// A setting that could not be applied: which, the errno, and how to fix it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtWarning {
    pub step: RtStep,
    pub errno: Errno,
    /// Human-readable explanation with the remedy.
    pub message: String,
}

impl fmt::Display for RtWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

/// Outcome of [`RtRequest::apply`].
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtReport {
    /// Steps that took effect.
    pub applied: Vec<RtStep>,
    /// Steps that did not, with remedies (log them with `tracing::warn!`).
    pub warnings: Vec<RtWarning>,
}

fn fifo_range() -> (i32, i32) {
    // nix wraps neither call.
    // SAFETY: plain syscalls taking an integer policy, no pointers or memory.
    unsafe {
        (
            libc::sched_get_priority_min(libc::SCHED_FIFO),
            libc::sched_get_priority_max(libc::SCHED_FIFO),
        )
    }
}

fn cpu_count() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .max(
            // configured CPUs may exceed the allowed set; accept any configured one
            nix::unistd::sysconf(nix::unistd::SysconfVar::_NPROCESSORS_CONF)
                .ok()
                .flatten()
                .and_then(|n| usize::try_from(n).ok())
                .unwrap_or(1),
        )
}

impl RtRequest {
    /// Reject requests that can never work (independent of privileges): a priority outside
    /// `sched_get_priority_min/max(SCHED_FIFO)` or a CPU index ≥ the number of CPUs.
    pub fn validate(&self) -> Result<(), RtError> {
        if let Some(p) = self.priority {
            let (min, max) = fifo_range();
            if p < min || p > max {
                return Err(RtError::InvalidPriority { value: p, min, max });
            }
        }
        if let Some(cpu) = self.cpu {
            let n = cpu_count();
            if cpu >= n || cpu >= CpuSet::count() {
                return Err(RtError::InvalidCpu { cpu, available: n });
            }
        }
        Ok(())
    }

    /// Apply to the calling thread (threads spawned later inherit priority and affinity;
    /// mlockall is process-wide). Invalid requests are errors; permission/resource failures
    /// become [`RtWarning`]s in the report.
    pub fn apply(&self) -> Result<RtReport, RtError> {
        self.validate()?;
        let mut rep = RtReport::default();
        if self.lock_memory {
            let locked = mlockall(MlockAllFlags::MCL_CURRENT | MlockAllFlags::MCL_FUTURE);
            if let Err(e) = locked {
                rep.warnings.push(RtWarning {
                    step: RtStep::LockMemory,
                    errno: e,
                    message: format!(
                        "mlockall(MCL_CURRENT|MCL_FUTURE) failed with {e}: memory stays pageable; \
                         run as root or grant CAP_IPC_LOCK, raise the limit (`ulimit -l unlimited`, \
                         `memlock` in /etc/security/limits.conf) or set LimitMEMLOCK=infinity in the systemd \
                             unit"
                    ),
                });
            } else {
                rep.applied.push(RtStep::LockMemory);
            }
        }
        if let Some(cpu) = self.cpu {
            let mut set = CpuSet::new();
            // validate() checked cpu < CpuSet::count()
            let pinned = set
                .set(cpu)
                .and_then(|()| sched_setaffinity(Pid::from_raw(0), &set));
            if let Err(e) = pinned {
                rep.warnings.push(RtWarning {
                    step: RtStep::Affinity,
                    errno: e,
                    message: format!(
                        "sched_setaffinity(CPU {cpu}) failed with {e}: thread not pinned; \
                         the CPU may be outside this process's allowed set (see `taskset -p $$`, \
                         the cgroup cpuset, or CPUAffinity= in the systemd unit)"
                    ),
                });
            } else {
                rep.applied.push(RtStep::Affinity);
            }
        }
        if let Some(p) = self.priority {
            let param = libc::sched_param { sched_priority: p };
            // nix has no sched_setscheduler.
            // SAFETY: `param` is a valid, initialised sched_param that outlives the call;
            // pid 0 is the calling thread.
            let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
            if rc == 0 {
                rep.applied.push(RtStep::Priority);
            } else {
                let e = Errno::last();
                rep.warnings.push(RtWarning {
                    step: RtStep::Priority,
                    errno: e,
                    message: format!(
                        "sched_setscheduler(SCHED_FIFO, priority {p}) failed with {e}: running with \
                         normal scheduling; run as root or grant CAP_SYS_NICE \
                         (`setcap cap_sys_nice+ep <binary>`), raise the RT priority limit \
                         (`ulimit -r {p}`, `rtprio` in /etc/security/limits.conf) or set \
                         LimitRTPRIO={p} in the systemd unit; in a container also check the \
                         cgroup's real-time budget (cpu.rt_runtime_us)"
                    ),
                });
            }
        }
        Ok(rep)
    }

    /// As [`apply`](Self::apply), but any warning is an error ([`RtError::NotApplied`]).
    /// Settings that did succeed stay in effect.
    pub fn apply_strict(&self) -> Result<RtReport, RtError> {
        let rep = self.apply()?;
        if rep.warnings.is_empty() {
            Ok(rep)
        } else {
            Err(RtError::NotApplied(rep.warnings))
        }
    }

    /// True if the request asks for nothing.
    pub fn is_empty(&self) -> bool {
        self.priority.is_none() && !self.lock_memory && self.cpu.is_none()
    }
}
