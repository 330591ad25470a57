//! The single test binary for everything that needs a real CAN bus (vcan).
//! It is run inside one qemu VM when the host kernel has no SocketCAN
//! (see scripts/vm-run and scripts/test), natively otherwise.

#[path = "bus/auth.rs"]
mod auth;
#[path = "bus/busemu.rs"]
mod busemu;
#[path = "bus/canopen.rs"]
mod canopen;
#[path = "bus/canopen_independent.rs"]
mod canopen_independent;
#[path = "bus/canopen_multirate.rs"]
mod canopen_multirate;
#[path = "bus/common.rs"]
mod common;
#[path = "bus/daemons.rs"]
mod daemons;
#[path = "bus/e2e.rs"]
mod e2e;
#[path = "bus/gateway.rs"]
mod gateway;
#[path = "bus/gateway_batch.rs"]
mod gateway_batch;
#[path = "bus/gateway_robust.rs"]
mod gateway_robust;
#[path = "bus/harness.rs"]
mod harness;
#[path = "bus/hw.rs"]
mod hw;
#[path = "support/loop_toml.rs"]
mod loop_toml;
#[path = "bus/multirate.rs"]
mod multirate;
#[path = "bus/plausibility.rs"]
mod plausibility;
#[path = "bus/playout.rs"]
mod playout;
#[path = "bus/ppc.rs"]
mod ppc;
#[path = "support/python.rs"]
mod python;
#[path = "bus/robustness.rs"]
mod robustness;
#[path = "bus/smoke.rs"]
mod smoke;
#[path = "bus/timing.rs"]
mod timing;
#[path = "bus/txqueue.rs"]
mod txqueue;
#[path = "bus/txstamps.rs"]
mod txstamps;
#[path = "bus/wire.rs"]
mod wire;
