//! `dsmc gateway --a vcan0 --b vcan1 [--config FILE] [flags]`: forward frames
//! both ways with modelled delay and loss (see docs/gateway.md).

use crate::can::IdMap;
use crate::cli::daemon_args::{cfg_err, time_flag};
use crate::config::LoopConfig;
use crate::config::daemon::{Granularity, ReportOn};
use crate::daemon::common::{RtArgs, StopFlag};
use crate::daemon::gateway::{
    self, GatewaySettings, parse_can_id, parse_delay, parse_loss, parse_rule,
};
use crate::net::{LinkSpec, OrderPolicy};
use std::path::PathBuf;
use std::time::Duration;

/// Where delay reports go.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reports {
    /// On the egress interface of the reported frame (its receiver's side).
    Egress,
    /// On both interfaces.
    Both,
    /// No delay reports.
    None,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum GranularityArg {
    /// One loss/delay draw per frame.
    Frame,
    /// One draw per sample: all packets with the same sequence counter share it.
    Sample,
}

#[derive(clap::Args, Debug)]
#[command(
    after_help = "DELAY: 6.4ms | constant:V | uniform:MIN:MAX | normal:MEAN:STD[:MIN[:MAX]] | \
        exp:MEAN[:SHIFT[:MAX]] | \
poisson:H[:reversed|:p=P|:lambda=L] | trace:FILE[:s|ms|us] | a TOML table {kind=\"...\", ...}\n\
LOSS: none | bernoulli:P | ge:P:R[:LOSS_GOOD[:LOSS_BAD]] | per_packet:P0:P1.. | pattern:0010[:once] | \
    lost:I:J..\n\
RULE: DIR,ID[/MASK][,delay=DELAY][,loss=LOSS] with DIR = ab, ba or both; first match wins, --rule before \
    config rules.\n\
Interface a is the plant side (sensor, actuator), b the controller side: a->b defaults to network.sc, b->a \
    to network.ca."
)]
pub struct Args {
    /// Interface A (plant side). Default: gateway.a of the config, else vcan0.
    #[arg(long = "a", value_name = "IFACE")]
    pub a: Option<String>,
    /// Interface B (controller side). Default: gateway.b of the config, else vcan1.
    #[arg(long = "b", value_name = "IFACE")]
    pub b: Option<String>,
    /// Loop config (TOML): `[gateway]`, `[network.sc]`/`[network.ca]`, `[can].base_id`, sim.seed.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. --set gateway.fifo_per_id=false (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Delay a->b for frames no rule matches (replaces network.sc.delay).
    #[arg(long, value_name = "DELAY")]
    pub delay_ab: Option<String>,
    /// Delay b->a for frames no rule matches (replaces network.ca.delay).
    #[arg(long, value_name = "DELAY")]
    pub delay_ba: Option<String>,
    /// Loss a->b for frames no rule matches (replaces network.sc.loss).
    #[arg(long, value_name = "LOSS")]
    pub loss_ab: Option<String>,
    /// Loss b->a for frames no rule matches (replaces network.ca.loss).
    #[arg(long, value_name = "LOSS")]
    pub loss_ba: Option<String>,
    /// Per-ID rule (repeatable), before the config's rules.
    #[arg(long = "rule", value_name = "RULE")]
    pub rules: Vec<String>,
    /// Master seed of every random stream (default: sim.seed of the config, else 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Loss/delay decisions per frame or per sample.
    #[arg(long, value_enum)]
    pub granularity: Option<GranularityArg>,
    /// Allow frames of one ID to overtake each other (default: FIFO per ID).
    #[arg(long)]
    pub reorder: bool,
    /// Where delay reports go.
    #[arg(long, value_enum)]
    pub reports: Option<Reports>,
    /// Base of the loop's CAN ID block (default: can.base_id of the config, else 0x100).
    #[arg(long, value_name = "ID")]
    pub base_id: Option<String>,
    /// The loop uses 29-bit identifiers.
    #[arg(long)]
    pub extended: bool,
    /// Heartbeat (status frame) period; 0 = off (default: gateway.status_period, 0.5 s).
    #[arg(long, value_name = "TIME", allow_hyphen_values = true)]
    pub status_period: Option<String>,
    /// Interval of the one-line summaries.
    #[arg(
        long,
        value_name = "TIME",
        default_value = "5s",
        allow_hyphen_values = true
    )]
    pub summary_every: String,
    /// Sent later than scheduled by more than this counts as late (default 1ms).
    #[arg(long, value_name = "TIME", allow_hyphen_values = true)]
    pub late_threshold: Option<String>,
    /// Release queue capacity per direction (default 4096).
    #[arg(long, value_name = "FRAMES")]
    pub queue: Option<usize>,
    /// candump -L log of every frame received and sent; an existing file is kept as FILE.1 (up to .5).
    #[arg(long, value_name = "FILE")]
    pub log: Option<PathBuf>,
    /// Write the final statistics as JSON.
    #[arg(long, value_name = "FILE")]
    pub stats_json: Option<PathBuf>,
    /// Stop after this long (default: run until Ctrl-C / SIGTERM).
    #[arg(long, value_name = "TIME", allow_hyphen_values = true)]
    pub duration: Option<String>,
    /// How delayed frames leave at their due instant: `timer` (the gateway's
    /// timerfd, then write), `txtime` (handed to the kernel at once with
    /// SO_TXTIME; the egress interface's `fq` qdisc releases them; the gateway
    /// sets fq up when it has CAP_NET_ADMIN and the interface has its default
    /// qdisc, else fails and prints the `tc` line), or `auto` (txtime where fq
    /// is there or can be set up, else the timer, said in one log line).
    /// Default timer: with txtime, vcan keeps each frame's txtime
    /// (CLOCK_MONOTONIC) as its kernel RX stamp on that host, so local
    /// observers such as candump show 1970 dates; the dsmc daemons detect
    /// and correct it (docs/gateway.md).
    #[arg(long, value_name = "MECHANISM", default_value = "timer")]
    pub release: String,
    #[command(flatten)]
    pub rt: RtArgs,
}

/// Resolve the flags (and the config file) into settings. Flags win over the file.
pub fn settings(args: &Args) -> anyhow::Result<GatewaySettings> {
    let mut s = GatewaySettings::default();
    let mut base = crate::can::ids::DEFAULT_BASE;
    if let Some(path) = &args.config {
        let cfg = LoopConfig::load(path, &args.set).map_err(cfg_err)?;
        let g = &cfg.gateway;
        s.a = g.a.clone();
        s.b = g.b.clone();
        s.link_ab = cfg.network.sc.clone();
        s.link_ba = cfg.network.ca.clone();
        s.order = if g.fifo_per_id {
            OrderPolicy::FifoPerId
        } else {
            OrderPolicy::AllowReorder
        };
        s.reports = g.report_delays;
        s.report_on = g.report_on;
        s.granularity = g.granularity;
        s.status_period = Duration::from_secs_f64(g.status_period);
        s.queue_capacity = g.queue_capacity;
        s.late_threshold = Duration::from_secs_f64(g.late_threshold);
        s.rules = g
            .rules
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("gateway.rules[{i}]"), r.clone()))
            .collect();
        s.seed = cfg.sim.seed;
        base = cfg.can.base_id;
    } else if !args.set.is_empty() {
        return Err(cfg_err("--set needs --config FILE"));
    }
    if let Some(a) = &args.a {
        s.a = a.clone();
    }
    if let Some(b) = &args.b {
        s.b = b.clone();
    }
    if s.a == s.b {
        return Err(cfg_err(format!(
            "--a and --b must be different interfaces (both are {:?})",
            s.a
        )));
    }
    let link = |l: &mut LinkSpec,
                d: &Option<String>,
                lo: &Option<String>,
                dn: &str,
                ln: &str|
     -> anyhow::Result<()> {
        if let Some(d) = d {
            l.delay = parse_delay(d, dn).map_err(cfg_err)?;
        }
        if let Some(x) = lo {
            l.loss = parse_loss(x, ln).map_err(cfg_err)?;
        }
        Ok(())
    };
    link(
        &mut s.link_ab,
        &args.delay_ab,
        &args.loss_ab,
        "--delay-ab",
        "--loss-ab",
    )?;
    link(
        &mut s.link_ba,
        &args.delay_ba,
        &args.loss_ba,
        "--delay-ba",
        "--loss-ba",
    )?;
    let mut rules = Vec::new();
    for (i, r) in args.rules.iter().enumerate() {
        rules.push((format!("--rule #{i}"), parse_rule(r).map_err(cfg_err)?));
    }
    rules.append(&mut s.rules);
    s.rules = rules;
    if let Some(seed) = args.seed {
        s.seed = seed;
    }
    if let Some(g) = args.granularity {
        s.granularity = match g {
            GranularityArg::Frame => Granularity::Frame,
            GranularityArg::Sample => Granularity::Sample,
        };
    }
    if args.reorder {
        s.order = OrderPolicy::AllowReorder;
    }
    match args.reports {
        Some(Reports::None) => s.reports = false,
        Some(Reports::Egress) => (s.reports, s.report_on) = (true, ReportOn::Egress),
        Some(Reports::Both) => (s.reports, s.report_on) = (true, ReportOn::Both),
        None => {}
    }
    if let Some(b) = &args.base_id {
        base = parse_can_id(b).map_err(|e| cfg_err(format!("--base-id: {e}")))?;
    }
    s.ids = if args.extended {
        IdMap::new_extended(base)
    } else {
        IdMap::new(base)
    }
    .map_err(|e| cfg_err(format!("--base-id: {e}")))?;
    if let Some(p) = &args.status_period {
        s.status_period = time_flag("status-period", p)?;
    }
    s.summary_every = time_flag("summary-every", &args.summary_every)?;
    if let Some(t) = &args.late_threshold {
        s.late_threshold = time_flag("late-threshold", t)?;
    }
    if let Some(q) = args.queue {
        if q == 0 {
            return Err(cfg_err("--queue: must be at least 1 frame"));
        }
        s.queue_capacity = q;
    }
    s.log = args.log.clone();
    s.stats_json = args.stats_json.clone();
    if let Some(d) = &args.duration {
        s.duration = Some(time_flag("duration", d)?);
    }
    s.rt = args.rt.clone();
    s.release = args.release.parse().map_err(cfg_err)?;
    for (label, r) in &s.rules {
        r.link.validate(label).map_err(cfg_err)?;
    }
    s.link_ab.validate("network.sc").map_err(cfg_err)?;
    s.link_ba.validate("network.ca").map_err(cfg_err)?;
    Ok(s)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let s = settings(&args)?;
    let stop = StopFlag::from_signals();
    let summary = gateway::run(&s, &stop)?;
    println!("{}", summary.text());
    Ok(())
}
