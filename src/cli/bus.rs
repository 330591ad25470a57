//! `dsmc bus --node NAME=IFACE ... [--config FILE] [flags]`: the CAN bus emulated live
//! between interfaces (docs/can-bus.md, "Live on vcan").

use std::path::PathBuf;

use crate::cli::daemon_args::{cfg_err, time_flag};
use crate::config::bus::BusSection;
use crate::daemon::busemu::{self, BusEmuOptions, BusEmuSettings};
use crate::daemon::common::{RtArgs, StopFlag};
use crate::net::canbus::{NodeSpec, Payload, QueueOrder, parse_dbc};

/// A node's TX queue order.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum QueueArg {
    /// The node offers its oldest frame (a Linux SocketCAN node: qdisc + one mailbox).
    Fifo,
    /// The node offers its highest-priority (lowest-ID) frame.
    Priority,
}

#[derive(clap::Args, Debug)]
#[command(
    after_help = "NODES: each --node NAME=IFACE is one CAN controller on its own \
interface (vcan). Every frame written on IFACE enters NAME's TX queue at its kernel RX stamp, \
is arbitrated and serialized by the bus model at the bit rate, and is written to every other \
node's interface at its end-of-frame instant. Nodes are numbered 0, 1, ... in the order of the \
flags (bus.errors.bursts[].node counts them), the emulator's own background node last.\n\
QUEUES: with --config, nodes named plant* take bus.plant_node, ctrl*/controller* take \
bus.controller_node; every other node takes --queue/--depth (default fifo, depth 10, as Linux).\n\
UNITS: bit rates in bit/s; times as 10ms, 0.5s, 250us; burst windows (bus.errors.bursts) in ns \
from the start of the bus.\n\
EXAMPLE:\n  dsmc bus --node ctrl=vcan1 --node plant=vcan0 --bitrate 250000 --duration 30s\n  \
dsmc bus --config configs/bus_two_dc_motors.toml --set bus.copies=1 --node ctrl=vcan1 \
--node plant=vcan0 --stats-json bus.json"
)]
pub struct Args {
    /// A node and its interface, NAME=IFACE (repeatable, at least one).
    #[arg(long = "node", value_name = "NAME=IFACE", required = true)]
    pub nodes: Vec<String>,
    /// A loop config with a `[bus]` table, or a file with only `[bus]`: bit rates, length
    /// mode, errors (BER, bursts), node queues, background sources.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. --set bus.errors.ber=1e-5 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Nominal bit rate, bit/s (default: bus.bitrate, else 250000).
    #[arg(long, value_name = "BPS")]
    pub bitrate: Option<u32>,
    /// CAN FD data bit rate, bit/s (default: bus.data_bitrate; absent: a classic bus).
    #[arg(long, value_name = "BPS")]
    pub data_bitrate: Option<u32>,
    /// TX queue of the nodes the config does not describe.
    #[arg(long, value_enum, default_value = "fifo")]
    pub queue: QueueArg,
    /// Depth of that queue, frames.
    #[arg(long, default_value_t = 10, value_name = "FRAMES")]
    pub depth: usize,
    /// Background traffic: every message of this DBC with a GenMsgCycleTime, periodic,
    /// random payload, sent by the background node.
    #[arg(long, value_name = "FILE")]
    pub dbc: Option<PathBuf>,
    /// Background traffic: replay this candump -L log from the background node.
    #[arg(long, value_name = "LOG")]
    pub replay: Option<PathBuf>,
    /// Restart the replayed log every TIME (longer than the log).
    #[arg(long, value_name = "TIME", requires = "replay")]
    pub replay_every: Option<String>,
    /// Seed of the bus's random streams (BER, sporadic sources, random payloads).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Stop after this long (default: run until Ctrl-C / SIGTERM).
    #[arg(long, value_name = "TIME", allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// Interval of the one-line summaries (0: none).
    #[arg(long, value_name = "TIME", default_value = "5s")]
    pub summary_every: String,
    /// Write the final statistics as JSON (the field names of dsmc sim's bus.json).
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
    #[command(flatten)]
    pub rt: RtArgs,
}

/// The flags (and the config file) as checked settings.
pub fn settings(a: &Args) -> anyhow::Result<BusEmuSettings> {
    let mut o = BusEmuOptions::default();
    for n in &a.nodes {
        let (name, iface) = n
            .split_once('=')
            .filter(|(k, v)| !k.is_empty() && !v.is_empty())
            .ok_or_else(|| cfg_err(format!("--node {n}: expected NAME=IFACE, e.g. plant=vcan0")))?;
        o.nodes.push((name.to_string(), iface.to_string()));
    }
    if let Some(p) = &a.config {
        o.section = Some(BusSection::load_table(p, &a.set).map_err(cfg_err)?);
    } else if !a.set.is_empty() {
        return Err(cfg_err("--set needs --config FILE"));
    }
    o.bitrate = a.bitrate;
    o.data_bitrate = a.data_bitrate;
    o.default_node = Some(NodeSpec {
        queue: match a.queue {
            QueueArg::Fifo => QueueOrder::Fifo,
            QueueArg::Priority => QueueOrder::Priority,
        },
        depth: a.depth,
        ..NodeSpec::default()
    });
    if let Some(p) = &a.dbc {
        let text = std::fs::read_to_string(p)
            .map_err(|e| cfg_err(format!("--dbc {}: {e}", p.display())))?;
        let msgs = parse_dbc(&text, &p.display().to_string()).map_err(cfg_err)?;
        let before = o.extra_sources.len();
        o.extra_sources
            .extend(msgs.iter().filter_map(|m| m.source(Payload::Random, 0)));
        if o.extra_sources.len() == before {
            return Err(cfg_err(format!(
                "--dbc {}: no message has a GenMsgCycleTime",
                p.display()
            )));
        }
    }
    if let Some(p) = &a.replay {
        let f = std::fs::File::open(p)
            .map_err(|e| cfg_err(format!("--replay {}: {e}", p.display())))?;
        let records = crate::can::dump::read_log(std::io::BufReader::new(f))
            .map_err(|e| cfg_err(format!("--replay {}: {e}", p.display())))?;
        let (frames, _) = crate::can::dump::replay_frames(&records, None);
        if frames.is_empty() {
            return Err(cfg_err(format!("--replay {}: no data frames", p.display())));
        }
        let every = match &a.replay_every {
            Some(t) => Some(time_flag("replay-every", t)?.as_nanos() as u64),
            None => None,
        };
        o.replay = Some((frames, every));
    }
    o.seed = a.seed;
    if let Some(d) = &a.duration {
        o.duration = Some(time_flag("duration", d)?);
    }
    let every = time_flag("summary-every", &a.summary_every)?;
    o.summary_every = (!every.is_zero()).then_some(every);
    o.stats_json = a.stats_json.clone();
    o.rt = a.rt.clone();
    Ok(BusEmuSettings::new(o)?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let s = settings(&args)?;
    let stop = StopFlag::from_signals();
    let report = busemu::run(&s, &stop)?;
    println!("{}", report.text());
    Ok(())
}
