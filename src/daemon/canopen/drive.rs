//! `dsmc plant --canopen FILE`: the emulated CiA 402 drive's I/O shell
//! around [`DriveCore`] (NMT, SDO server, PDOs, the plant physics).

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context;

use super::{DriveArgs, from_wire, load, send};
use crate::can::{RxEvent, now_realtime_ns};
use crate::canopen::cia402::State;
use crate::canopen::config::CanopenFile;
use crate::canopen::drive::{DriveCore, DriveEvent};
use crate::canopen::emcy_code;
use crate::daemon::bus::{Bus, BusRole, open_bus};
use crate::daemon::common::{RateLimit, StopFlag};
use crate::daemon::error::{DaemonError, socket_error};

/// What the emulated drive did (returned by [`run_drive_with`], logged by [`run_drive`]).
#[derive(Clone, Debug, Default)]
pub struct DriveSummary {
    pub stats: crate::canopen::drive::DriveStats,
    pub final_state: Option<State>,
    pub final_x: Vec<f64>,
    pub transitions: Vec<(State, State, u8)>,
    pub faults: Vec<u16>,
}

/// Run the emulated CiA 402 drive until `stop` (or `--canopen-duration`).
pub fn run_drive(args: &DriveArgs, stop: StopFlag) -> anyhow::Result<()> {
    let s = run_drive_with(args, stop)?;
    tracing::info!(
        "drive: {} SYNC, {} TPDO, {} RPDO, {} SDO ({} aborted), {} faults, {} rejected; final state {:?}, x \
            = {:?}",
        s.stats.syncs,
        s.stats.tpdos,
        s.stats.rpdos,
        s.stats.sdo_requests,
        s.stats.sdo_aborts,
        s.stats.faults,
        s.stats.rejected,
        s.final_state,
        s.final_x
    );
    Ok(())
}

/// [`run_drive`], returning the summary (for tests and embedding).
pub fn run_drive_with(args: &DriveArgs, stop: StopFlag) -> anyhow::Result<DriveSummary> {
    let cfg = load(&args.config, &args.loop_config, args.node_id)?;
    let iface = args
        .iface
        .clone()
        .unwrap_or_else(|| cfg.canopen.iface.clone());
    let core = DriveCore::from_config(&cfg).map_err(|e| DaemonError::Config(e.to_string()))?;
    let bus = open_bus(&iface, &DRIVE_ROLE)?;
    tracing::info!("CiA 402 drive emulator: node {} on {iface}", core.node());
    Drive::new(&bus, core, args)?.run(&stop)
}

/// The socket the drive needs: everything, no own frames, no error frames.
pub const DRIVE_ROLE: BusRole = BusRole::Canopen {
    recv_own: false,
    filters: None,
};

/// The drive on a bus: its core, the trace and what it reports.
pub struct Drive<'a, B: Bus> {
    bus: &'a B,
    core: DriveCore,
    trace: Option<std::io::BufWriter<std::fs::File>>,
    end: Option<Instant>,
    summary: DriveSummary,
    warn: RateLimit,
}

impl<'a, B: Bus> Drive<'a, B> {
    /// A drive for `cfg` (see [`DriveCore::from_config`]) with the trace
    /// and duration of `args`, on a socket opened with [`DRIVE_ROLE`].
    pub fn from_config(bus: &'a B, cfg: &CanopenFile, args: &DriveArgs) -> anyhow::Result<Self> {
        let core = DriveCore::from_config(cfg).map_err(|e| DaemonError::Config(e.to_string()))?;
        Self::new(bus, core, args)
    }

    fn new(bus: &'a B, core: DriveCore, args: &DriveArgs) -> anyhow::Result<Self> {
        let trace = match &args.trace {
            Some(p) => {
                let f = std::fs::File::create(p)
                    .with_context(|| format!("create trace {}", p.display()))?;
                let mut w = std::io::BufWriter::new(f);
                let n = core.x().len();
                let xs: Vec<String> = (0..n).map(|i| format!("x{i}")).collect();
                writeln!(w, "t_ns,{},u,statusword,state", xs.join(","))?;
                Some(w)
            }
            None => None,
        };
        Ok(Drive {
            bus,
            core,
            trace,
            end: args
                .duration
                .map(|d| Instant::now() + Duration::from_secs_f64(d.max(0.0))),
            summary: DriveSummary::default(),
            warn: RateLimit::new(Duration::from_secs(2)),
        })
    }

    /// Boot, then serve the bus until `stop` or the duration ends.
    pub fn run(mut self, stop: &StopFlag) -> anyhow::Result<DriveSummary> {
        let (mut out, mut ev) = (Vec::new(), Vec::new());
        self.core.boot(now_realtime_ns(), &mut out, &mut ev);
        loop {
            for f in out.drain(..) {
                send(self.bus, &f)?;
            }
            for e in ev.drain(..) {
                self.log_event(&e);
            }
            if stop.is_stopped() || self.end.is_some_and(|t| Instant::now() >= t) {
                break;
            }
            let now = now_realtime_ns();
            let wait_ns = self
                .core
                .next_deadline()
                .map_or(50_000_000, |d| (d - now).clamp(0, 50_000_000));
            let syncs = self.core.stats.syncs;
            match self.bus.recv(Some(Duration::from_nanos(wait_ns as u64))) {
                Ok(Some(RxEvent::Frame(r))) => match from_wire(&r.frame) {
                    Some(f) => self.core.handle(&f, r.t_rx_ns, &mut out, &mut ev),
                    None => self.core.stats.rejected += 1,
                },
                Ok(_) => {}
                Err(e) => return Err(socket_error(e)),
            }
            // timeouts only with the socket drained: frames already queued (stamped
            // before `now`) must count, or a scheduling hiccup would look like a lost SYNC
            if !self
                .bus
                .wait_readable(Some(Duration::ZERO))
                .unwrap_or(false)
            {
                self.core.poll(now_realtime_ns(), &mut out, &mut ev);
            }
            if self.core.stats.syncs != syncs {
                self.trace_row()?;
            }
        }
        if let Some(mut w) = self.trace.take() {
            w.flush()?;
        }
        let mut summary = std::mem::take(&mut self.summary);
        summary.stats = self.core.stats;
        summary.final_state = Some(self.core.state());
        summary.final_x = self.core.x().to_vec();
        Ok(summary)
    }

    /// One trace row: the true plant state at this SYNC.
    fn trace_row(&mut self) -> std::io::Result<()> {
        let Some(w) = self.trace.as_mut() else {
            return Ok(());
        };
        let core = &self.core;
        let xs: Vec<String> = core.x().iter().map(|v| format!("{v:.9e}")).collect();
        let st = core.state();
        writeln!(
            w,
            "{},{},{:.6e},{},{st:?}",
            core.state_time().unwrap_or(0),
            xs.join(","),
            core.applied_input(),
            core.statusword()
        )
    }

    fn log_event(&mut self, e: &DriveEvent) {
        let node = self.core.node();
        let s = &mut self.summary;
        match e {
            DriveEvent::Nmt { from, to } => tracing::info!("drive {node}: NMT {from} -> {to}"),
            DriveEvent::Reset(c) => tracing::info!("drive {node}: NMT {c:?}"),
            DriveEvent::Transition(t) => {
                s.transitions.push((t.from, t.to, t.number));
                tracing::info!("drive {node}: CiA 402 {t}");
            }
            DriveEvent::Fault { code } => {
                s.faults.push(*code);
                tracing::warn!(
                    "drive {node}: FAULT 0x{code:04X} {}",
                    emcy_code::describe(*code)
                );
            }
            DriveEvent::ModeChanged(m) => tracing::info!("drive {node}: mode of operation {m}"),
            DriveEvent::Rejected(why) => {
                if let Some(n) = self.warn.ready(Instant::now()) {
                    tracing::warn!("drive {node}: rejected {why} (+{n} more)");
                }
            }
            DriveEvent::SdoAbort { index, sub, code } => {
                tracing::info!("drive {node}: SDO 0x{index:04X}:{sub:02X} aborted: {code}")
            }
        }
    }
}
