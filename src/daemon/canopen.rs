//! CANopen mode of the daemons: `dsmc plant --canopen FILE` runs the emulated
//! CiA 402 drive ([`run_drive`]), `dsmc controller --canopen FILE` the master
//! ([`run_master`]). The protocol logic is in [`crate::canopen`]; here are the
//! sockets, the SYNC thread and the start-up/shutdown sequences.
//!
//! The callers apply `--rt` ([`super::common::RtArgs`]) and install the stop
//! flag; these functions only need the flattened arg structs.

mod drive;
mod master;
mod multirate;
mod report;

pub use drive::{DRIVE_ROLE, Drive, DriveSummary, run_drive, run_drive_with};
pub use master::{
    MasterSummary, master_core, master_role, run_master, run_master_on, run_master_with,
};

use std::path::PathBuf;
use std::time::{Duration, Instant};

use socketcan::{Id, StandardId};

use super::bus::Bus;
use super::common::RateLimit;
use super::error::{DaemonError, socket_error};
use crate::can::{WireFrame, now_realtime_ns};
use crate::canopen::CoFrame;
use crate::canopen::config::CanopenFile;

/// The CANopen flags of `dsmc plant` (the emulated CiA 402 drive) and
/// `dsmc controller` (its master, which adds [`MasterArgs::nmt_stop`]).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct DriveArgs {
    /// CANopen config (`[canopen]` + `[loop]`, see examples/canopen/drive.toml):
    /// `dsmc plant` runs as an emulated CiA 402 drive, `dsmc controller` as its master.
    #[arg(id = "canopen", long = "canopen", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// CAN interface (default: canopen.iface from the file).
    #[arg(id = "canopen-iface", long = "canopen-iface", value_name = "IFACE")]
    pub iface: Option<String>,
    /// Take plant, h, design, law, reference and x0 from this loop config (the
    /// simulator's TOML) instead of the CANopen file's `[loop]`.
    #[arg(id = "canopen-loop", long = "canopen-loop", value_name = "LOOP_TOML")]
    pub loop_config: Option<PathBuf>,
    /// Node id of the drive (default: canopen.node_id).
    #[arg(id = "canopen-node", long = "canopen-node", value_name = "ID")]
    pub node_id: Option<u8>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(
        id = "canopen-duration",
        long = "canopen-duration",
        value_name = "SECS",
        allow_negative_numbers = true
    )]
    pub duration: Option<f64>,
    /// CSV trace: the drive writes the true plant state at every SYNC, the
    /// master one row per control period.
    #[arg(id = "canopen-trace", long = "canopen-trace", value_name = "FILE")]
    pub trace: Option<PathBuf>,
}

/// `dsmc controller --canopen FILE`: the CANopen master.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct MasterArgs {
    #[command(flatten)]
    pub common: DriveArgs,
    /// At shutdown send NMT Stop instead of Enter pre-operational.
    #[arg(id = "canopen-nmt-stop", long = "canopen-nmt-stop")]
    pub nmt_stop: bool,
}

/// The CANopen file, with `[loop]` replaced by the loop config when one is given.
/// (The one place that decides where the plant and law come from.)
fn load(
    config: &Option<PathBuf>,
    loop_config: &Option<PathBuf>,
    node: Option<u8>,
) -> anyhow::Result<CanopenFile> {
    let Some(path) = config else {
        return Err(
            DaemonError::Config("--canopen FILE is required for the CANopen mode".into()).into(),
        );
    };
    // ([loop] may be absent from the file when a loop config is given)
    let mut cfg = CanopenFile::load(path).map_err(|e| DaemonError::Config(e.to_string()))?;
    if let Some(lp) = loop_config {
        let lc = crate::config::LoopConfig::from_file(lp)
            .map_err(|e| DaemonError::Config(e.to_string()))?;
        cfg.use_loop_config(&lc).map_err(|e| {
            DaemonError::Config(format!("{} with {}: {e}", path.display(), lp.display()))
        })?;
    }
    if let Some(n) = node {
        cfg.canopen.node_id = n;
        cfg.validate()
            .map_err(|e| DaemonError::Config(format!("--canopen-node: {e}")))?;
    }
    cfg.loop_section()
        .map_err(|e| DaemonError::Config(format!("{}: {e}", path.display())))?;
    Ok(cfg)
}

fn to_wire(f: &CoFrame) -> WireFrame {
    // cob_id is masked to 11 bits by CoFrame::new
    let id = StandardId::new(f.cob_id).unwrap_or(StandardId::ZERO);
    WireFrame::new(Id::Standard(id), false, f.data())
}

fn from_wire(w: &WireFrame) -> Option<CoFrame> {
    if w.is_extended() || w.fd || w.rtr || w.len > 8 {
        return None;
    }
    Some(CoFrame::new(w.raw_id() as u16, w.data()))
}

/// Failed sends (an interface down fails every SYNC and RPDO): one warning a
/// second for the whole process (the SYNC thread sends too).
static SEND_WARN: std::sync::Mutex<RateLimit> =
    std::sync::Mutex::new(RateLimit::new(Duration::from_secs(1)));

fn send(bus: &impl Bus, f: &CoFrame) -> anyhow::Result<i64> {
    match bus.send(&to_wire(f)) {
        Ok(info) => Ok(info.t_tx_ns),
        Err(e) if e.is_no_can() => Err(socket_error(e)),
        Err(e) => {
            let ready = SEND_WARN
                .lock()
                .map_or(Some(0), |mut w| w.ready(Instant::now()));
            if let Some(n) = ready {
                tracing::warn!(
                    "send {}: {e}; {n} similar warnings suppressed",
                    f.candump_body()
                );
            }
            Ok(now_realtime_ns())
        }
    }
}
