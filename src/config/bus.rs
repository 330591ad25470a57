//! `[bus]`: the loop's network is the CAN bus model ([`crate::net::canbus`]) instead of
//! drawn delays and losses. Several loops can share the bus (`copies`, `[[bus.loops]]`),
//! with background traffic (`[[bus.sources]]`). The bus, node, error and source tables
//! are the model's own serde specs, validated with their keys (docs/config.md, "`[bus]`").

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{ConfigError, LoopConfig};
use crate::can::ids::BLOCK;
use crate::net::NetError;
use crate::net::canbus::timing::LengthMode;
use crate::net::canbus::{BusSpec, ErrorSpec, NodeSpec, SourceSpec};

/// Most loops on one bus (2 nodes each).
pub const MAX_BUS_LOOPS: usize = 64;

fn one() -> usize {
    1
}

fn unit() -> f64 {
    1.0
}

/// The `[bus]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusSection {
    /// Nominal bit rate, bit/s (125000, 250000, 500000, 1000000, ...).
    pub bitrate: u32,
    /// CAN FD data bit rate, bit/s (absent: a classic bus).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_bitrate: Option<u32>,
    /// Frame lengths: `exact` (stuff bits of the real payload), `worst_case`, `no_stuffing`.
    #[serde(default)]
    pub length: LengthMode,
    #[serde(default)]
    pub errors: ErrorSpec,
    /// This config's loop runs `copies` times, at `can.base_id`, `+ 0x20`, `+ 0x40`, ...
    /// (each copy one priority block lower), all sampling at k·h from t = 0.
    #[serde(default = "one")]
    pub copies: usize,
    /// TX queue of every plant node (default: priority, depth 32).
    #[serde(default)]
    pub plant_node: NodeSpec,
    /// TX queue of every controller node.
    #[serde(default)]
    pub controller_node: NodeSpec,
    /// The node that sends the background sources.
    #[serde(default)]
    pub background_node: NodeSpec,
    /// Background traffic scale: every source period (and sporadic gap) is divided by
    /// `load`; 0 switches the sources off.
    #[serde(default = "unit")]
    pub load: f64,
    /// Further loops, each from its own config file.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub loops: Vec<BusLoop>,
    /// Background frames, all sent by the background node.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sources: Vec<SourceSpec>,
    /// Send the sources from this node instead (e.g. 1: loop 0's plant node, which then
    /// queues its own frames behind them: a FIFO node's priority inversion).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sources_node: Option<u16>,
}

/// One further loop on the bus: a loop config file (its plant, timing, law, ...) at a base ID.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusLoop {
    /// Loop config file, relative to the config that holds this `[bus]`. Its own `[bus]`
    /// table, if any, is ignored.
    pub config: PathBuf,
    /// Base ID of this loop's block (multiple of 0x20); default: the file's `can.base_id`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_id: Option<u32>,
    /// `key=value` overrides applied to that file, as `--set`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub set: Vec<String>,
}

fn net_error(e: NetError, key: &str) -> ConfigError {
    match e {
        NetError::Invalid {
            key,
            value,
            allowed,
        } => ConfigError::range(key, value, allowed),
        other => ConfigError::invalid(key, other.to_string()),
    }
}

impl BusSection {
    /// The model's bus spec.
    pub fn spec(&self) -> BusSpec {
        BusSpec {
            bitrate: self.bitrate,
            data_bitrate: self.data_bitrate,
            length: self.length,
            errors: self.errors.clone(),
        }
    }

    /// The sources with their periods divided by `load` (none when `load` = 0).
    pub fn scaled_sources(&self) -> Vec<SourceSpec> {
        use crate::net::canbus::traffic::Release;
        if self.load == 0.0 {
            return Vec::new();
        }
        let s = |v: u64| ((v as f64 / self.load).round() as u64).max(1);
        self.sources
            .iter()
            .map(|src| {
                let mut src = src.clone();
                src.release = match src.release {
                    Release::Periodic {
                        period_ns,
                        offset_ns,
                        jitter_ns,
                    } => {
                        let period_ns = s(period_ns);
                        Release::Periodic {
                            period_ns,
                            offset_ns,
                            jitter_ns: jitter_ns.min(period_ns - 1),
                        }
                    }
                    Release::Sporadic {
                        min_gap_ns,
                        mean_extra_ns,
                        offset_ns,
                    } => Release::Sporadic {
                        min_gap_ns: s(min_gap_ns),
                        mean_extra_ns: (mean_extra_ns as f64 / self.load).round() as u64,
                        offset_ns,
                    },
                };
                src
            })
            .collect()
    }

    /// Check every value (keys `bus.*`) against the loop config `cfg` that holds the table:
    /// its drawn network delays must be absent (the bus makes them). Includes
    /// [`BusSection::validate_live`] (the bus, its nodes, sources and load).
    pub fn validate(&self, cfg: &LoopConfig) -> Result<(), ConfigError> {
        let (base_id, fd_frames) = (cfg.can.base_id, cfg.can.fd);
        let net = &cfg.network;
        for (k, l) in [("network.sc", &net.sc), ("network.ca", &net.ca)] {
            if *l != crate::net::LinkSpec::default() {
                return Err(ConfigError::invalid(
                    k,
                    "must be absent with [bus] (the bus makes the delays and losses)",
                ));
            }
        }
        if net.total.is_some() {
            return Err(ConfigError::invalid(
                "network.total",
                "must be absent with [bus] (the bus makes the delays and losses)",
            ));
        }
        if let crate::control::law::LawSpec::Multirate { .. } = cfg.law {
            return Err(ConfigError::invalid(
                "law.kind",
                "multirate is not simulated on the bus yet (its output samples are not framed)",
            ));
        }
        self.validate_live()?;
        if self.copies == 0 || self.copies + self.loops.len() > MAX_BUS_LOOPS {
            return Err(ConfigError::range(
                "bus.copies",
                self.copies,
                format!(
                    "1 ..= {MAX_BUS_LOOPS} loops in all (with the {} of bus.loops)",
                    self.loops.len()
                ),
            ));
        }
        let last = base_id + (self.copies as u32 - 1) * BLOCK;
        if last + BLOCK - 1 > 0x7FF {
            return Err(ConfigError::range(
                "bus.copies",
                self.copies,
                format!(
                    "copies at can.base_id {base_id:#x} + i·0x20 must stay within 11-bit IDs (last block at {last:#x})"
                ),
            ));
        }
        if fd_frames && self.data_bitrate.is_none() {
            return Err(ConfigError::invalid(
                "bus.data_bitrate",
                "must be set when can.fd = true (CAN FD frames on a classic bus)",
            ));
        }
        let nodes = 2 * (self.copies + self.loops.len());
        if let Some(n) = self.sources_node
            && usize::from(n) >= nodes
        {
            return Err(ConfigError::range(
                "bus.sources_node",
                n,
                format!(
                    "a loop's node, 0 ..= {} (loop i: controller 2i, plant 2i + 1)",
                    nodes - 1
                ),
            ));
        }
        for (i, l) in self.loops.iter().enumerate() {
            if let Some(b) = l.base_id
                && (!b.is_multiple_of(BLOCK) || b + BLOCK - 1 > 0x7FF)
            {
                return Err(ConfigError::range(
                    format!("bus.loops[{i}].base_id"),
                    format!("{b:#x}"),
                    "a multiple of 0x20, at most 0x7E0",
                ));
            }
        }
        Ok(())
    }

    /// The config file of loop entry `i`, resolved against `base` (the directory of the
    /// config holding this table).
    pub fn loop_path(&self, i: usize, base: Option<&Path>) -> Option<PathBuf> {
        let p = &self.loops.get(i)?.config;
        Some(match base {
            Some(b) if p.is_relative() => b.join(p),
            _ => p.clone(),
        })
    }
}

/// A file holding only a `[bus]` table (and a `title`), as `dsmc bus --config` accepts.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct BusOnlyFile {
    #[serde(default)]
    #[allow(dead_code)]
    title: String,
    bus: BusSection,
}

impl BusSection {
    /// Check what a live bus uses of the table (keys `bus.*`): the bus spec, the node
    /// specs, the sources and `load`. The loops (`copies`, `loops`) are the simulator's.
    pub fn validate_live(&self) -> Result<(), ConfigError> {
        self.spec()
            .validate("bus")
            .map_err(|e| net_error(e, "bus"))?;
        for (k, n) in [
            ("bus.plant_node", &self.plant_node),
            ("bus.controller_node", &self.controller_node),
            ("bus.background_node", &self.background_node),
        ] {
            n.validate(k).map_err(|e| net_error(e, k))?;
        }
        if !(self.load.is_finite() && (0.0..=1000.0).contains(&self.load)) {
            return Err(ConfigError::range("bus.load", self.load, "0 ..= 1000"));
        }
        for (i, s) in self.sources.iter().enumerate() {
            let key = format!("bus.sources[{i}]");
            s.validate(&key).map_err(|e| net_error(e, &key))?;
            if s.fd && self.data_bitrate.is_none() {
                return Err(ConfigError::invalid(
                    format!("{key}.fd"),
                    "CAN FD source on a classic bus (set bus.data_bitrate)",
                ));
            }
        }
        Ok(())
    }

    /// The `[bus]` table of `path`, with `key=value` overrides: either a whole loop config
    /// (validated as such) or a file with only `title` and `[bus]` (validated with
    /// [`BusSection::validate_live`]). Errors name the file and the key.
    pub fn load_table(path: &Path, overrides: &[String]) -> Result<BusSection, ConfigError> {
        let with_file = |mut e: ConfigError| {
            e.file = Some(path.to_path_buf());
            e
        };
        let src = std::fs::read_to_string(path)
            .map_err(|e| with_file(ConfigError::invalid("", format!("cannot read config: {e}"))))?;
        let mut table: toml::Table = src
            .parse()
            .map_err(|e: toml::de::Error| with_file(ConfigError::invalid("", e.to_string())))?;
        let bus_only = table.keys().all(|k| k == "title" || k == "bus");
        if !bus_only {
            let cfg = LoopConfig::load(path, overrides)?;
            return cfg.bus.ok_or_else(|| {
                with_file(ConfigError::invalid("bus", "the config has no [bus] table"))
            });
        }
        for o in overrides {
            super::apply_override(&mut table, o).map_err(with_file)?;
        }
        let f: BusOnlyFile = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| with_file(ConfigError::invalid("bus", e.to_string())))?;
        f.bus.validate_live().map_err(with_file)?;
        Ok(f.bus)
    }
}
