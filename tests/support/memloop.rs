//! The loop's plant and controller shells on the in-memory bus
//! (`daemon::bus::MemNet`), built as the daemons build them. Included with
//! `#[path]` by the host tests that close a loop without sockets.
#![allow(dead_code)] // each test binary uses its own part

use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::bus::{BusRole, MemBus, MemNet, loop_ids};
use dsmc_can::daemon::controller::{Controller, ControllerCore, ControllerOptions};
use dsmc_can::daemon::plant::{Plant, PlantCore, PlantOptions};
use std::path::Path;
use std::time::Duration;

/// The loop role of `cfg`: its IDs, CAN FD as `can.fd`, no TX stamps.
pub fn loop_role(cfg: &LoopConfig) -> BusRole {
    BusRole::Loop {
        fd: cfg.can.fd,
        ids: loop_ids(cfg).unwrap(),
        tx_stamps: false,
    }
}

/// Two buses on `net`'s interface `iface` with the loop role of `cfg`:
/// (plant's, controller's).
pub fn open_pair(net: &MemNet, iface: &str, cfg: &LoopConfig) -> (MemBus, MemBus) {
    let role = loop_role(cfg);
    (net.open(iface, &role), net.open(iface, &role))
}

/// The plant runs `secs`, traces to `trace`, summarises every 10 s.
pub fn plant_opts(secs: f64, trace: Option<&Path>) -> PlantOptions {
    PlantOptions {
        duration: Some(Duration::from_secs_f64(secs)),
        trace: trace.map(|p| p.to_str().unwrap().into()),
        summary_every: Duration::from_secs(10),
        ..Default::default()
    }
}

/// The controller runs until stopped, logs its steps to `log_csv`, summarises
/// every 10 s.
pub fn ctl_opts(log_csv: Option<&Path>) -> ControllerOptions {
    ControllerOptions {
        duration: None,
        log_csv: log_csv.map(|p| p.to_str().unwrap().into()),
        summary_every: Duration::from_secs(10),
    }
}

/// Both shells of `cfg` with fresh cores: (plant, controller).
pub fn shells<'a>(
    (plant_bus, ctl_bus): (&'a MemBus, &'a MemBus),
    cfg: &LoopConfig,
    plant_opts: &PlantOptions,
    ctl_opts: &ControllerOptions,
) -> (Plant<'a, MemBus>, Controller<'a, MemBus>) {
    let controller = Controller::new(
        ctl_bus,
        ControllerCore::new(cfg, None).unwrap(),
        cfg,
        None,
        ctl_opts,
    )
    .unwrap();
    let plant = Plant::new(
        plant_bus,
        PlantCore::new(cfg, None).unwrap(),
        cfg,
        None,
        plant_opts,
    )
    .unwrap();
    (plant, controller)
}
