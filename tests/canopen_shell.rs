//! Host tests of the CANopen shells (`daemon::canopen`): the master and the
//! emulated CiA 402 drive close the DC motor loop over the in-memory bus,
//! with their real threads (SYNC producer, control loop, drive).

use dsmc_can::canopen::cia402::State;
use dsmc_can::canopen::config::CanopenFile;
use dsmc_can::daemon::bus::{Bus, MemNet};
use dsmc_can::daemon::canopen::{
    DRIVE_ROLE, Drive, DriveArgs, MasterArgs, master_core, master_role, run_master_on,
};
use dsmc_can::daemon::common::StopFlag;
use std::io::Write;

const EXAMPLE: &str = include_str!("../examples/canopen/drive.toml");

/// The example with relaxed timing (h = 20 ms, 1 s heartbeat timeout, the
/// drive's SYNC/RPDO timeouts off): the host is shared with other builds.
fn config(dir: &std::path::Path) -> std::path::PathBuf {
    let mut text = EXAMPLE.to_string();
    for (from, to) in [
        ("sync_timeout_ms = 200", "sync_timeout_ms = 0"),
        ("rpdo_timeout_ms = 200", "rpdo_timeout_ms = 0"),
        ("heartbeat_timeout_ms = 350", "heartbeat_timeout_ms = 1000"),
        ("h = 0.01", "h = 0.02"),
    ] {
        assert!(text.contains(from), "config edit {from:?} does not apply");
        text = text.replacen(from, to, 1);
    }
    let p = dir.join("drive.toml");
    std::fs::File::create(&p)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .unwrap();
    p
}

#[test]
fn canopen_master_and_drive_shells_close_the_loop_over_the_memory_bus() {
    let dir = tempfile::tempdir().unwrap();
    let path = config(dir.path());
    let cfg = CanopenFile::load(&path).unwrap();
    let node = cfg.canopen.node_id;
    let net = MemNet::new();
    let drive_bus = net.open("memco", &DRIVE_ROLE);
    let core = master_core(&cfg).unwrap();
    let master_bus = net.open("memco", &master_role(&core, node));
    let master_trace = dir.path().join("master.csv");
    let args = MasterArgs {
        common: DriveArgs {
            duration: Some(2.0),
            trace: Some(master_trace.clone()),
            ..Default::default()
        },
        ..Default::default()
    };
    let drive_stop = StopFlag::new();
    let (m, d) = std::thread::scope(|s| {
        let drive = Drive::from_config(&drive_bus, &cfg, &DriveArgs::default()).unwrap();
        let h = s.spawn(|| drive.run(&drive_stop));
        let m = run_master_on(&master_bus, cfg.clone(), core, &args, StopFlag::new());
        // let the drive read what is still queued for it
        std::thread::sleep(std::time::Duration::from_millis(200));
        drive_stop.stop();
        (m.unwrap(), h.join().unwrap().unwrap())
    });
    // walked up to Operation enabled and back down at shutdown
    let seen: Vec<State> = m.states.iter().flatten().copied().collect();
    assert!(
        seen.starts_with(&[
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled
        ]),
        "{seen:?}"
    );
    let numbers: Vec<u8> = d.transitions.iter().map(|t| t.2).collect();
    assert_eq!(&numbers[..4], &[1, 2, 3, 4], "{:?}", d.transitions);
    assert!(numbers.ends_with(&[5, 6, 7]), "{:?}", d.transitions);
    assert_eq!(d.final_state, Some(State::SwitchOnDisabled));
    assert!(d.faults.is_empty(), "{:?}", d.faults);
    // the identity was read by SDO
    let id = dsmc_can::canopen::drive::default_identity();
    assert_eq!(m.identity[0], id.vendor_id);
    assert_eq!(m.device_name, id.device_name);
    // the loop converged: θ → 1 rad, ω → 0, in the plant and in the master's view
    assert!(
        (d.final_x[1] - 1.0).abs() < 0.01 && d.final_x[0].abs() < 0.1,
        "plant {:?}",
        d.final_x
    );
    assert!((m.final_x[1] - 1.0).abs() < 0.01, "master {:?}", m.final_x);
    // τsc measured from our own SYNC's RX stamp: positive and within h
    assert!(m.stats.steps > 20, "{:?}", m.stats);
    assert!(
        m.stats.tau_min > 0.0 && m.stats.tau_mean() < 0.02,
        "{:?}",
        m.stats
    );
    let rows = std::fs::read_to_string(&master_trace)
        .unwrap()
        .lines()
        .count()
        - 1;
    assert_eq!(rows as u64, m.stats.steps);
    // the drive saw every SYNC the master sent
    let syncs = net
        .sent("memco")
        .iter()
        .filter(|r| r.frame.raw_id() == 0x080)
        .count() as u64;
    assert_eq!(d.stats.syncs, syncs);
    assert!(master_bus.is_up() == Some(true));
}
