//! TOML configuration shared by the simulator and the daemons, validated key by key.
//!
//! One [`LoopConfig`] describes a closed loop: plant, sampling, sliding-gain
//! design, control law, actuator compensator, both network directions,
//! disturbance, reference, run control, and (for the daemons) CAN, controller,
//! plant-emulator and gateway settings. Every table rejects unknown keys;
//! every value is range-checked by [`LoopConfig::validate`], whose errors name
//! the full dotted key, the value and the allowed range, with file and line
//! when the config came from a file. See docs/config.md for every key.
//!
//! ```text
//! let cfg = LoopConfig::load("examples/ch4_dc_motor_tau12.8.toml", &["law.psi=100".into()])?;
//! ```

pub mod daemon;
mod error;
pub mod sections;
pub mod specs;

use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use error::{ConfigError, ConfigErrorKind};
pub use sections::*;
pub use specs::*;

/// The whole loop: one file for `dsmc sim` and for the three daemons.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopConfig {
    /// Free text shown in plots and summaries.
    #[serde(default)]
    pub title: String,
    pub plant: PlantSection,
    pub timing: Timing,
    #[serde(default)]
    pub design: Design,
    pub law: LawSpec,
    /// Actuator-side compensator; absent = `none` (apply what is received).
    #[serde(default = "no_actuator_compensation")]
    pub actuator: ActuatorSpec,
    #[serde(default)]
    pub network: Network,
    #[serde(default)]
    pub disturbance: Disturbance,
    #[serde(default)]
    pub reference: Reference,
    #[serde(default)]
    pub sim: Sim,
    #[serde(default)]
    pub can: daemon::Can,
    #[serde(default)]
    pub controller: daemon::Controller,
    #[serde(default)]
    pub plant_daemon: daemon::PlantDaemon,
    #[serde(default)]
    pub gateway: daemon::Gateway,
    #[serde(default)]
    pub limits: daemon::Limits,
}

fn no_actuator_compensation() -> ActuatorSpec {
    ActuatorSpec::None
}

impl LoopConfig {
    /// Read, apply `--set` overrides, parse and validate a config file.
    pub fn load(path: impl AsRef<Path>, overrides: &[String]) -> Result<LoopConfig, ConfigError> {
        let path = path.as_ref();
        let src = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: Some(path.to_path_buf()),
            line: None,
            key: String::new(),
            kind: ConfigErrorKind::Io(format!("cannot read config: {e}")),
        })?;
        Self::parse_with(&src, Some(path), overrides)
    }

    /// [`load`](Self::load) without overrides.
    pub fn from_file(path: impl AsRef<Path>) -> Result<LoopConfig, ConfigError> {
        Self::load(path, &[])
    }

    /// Parse and validate TOML text (no file name in errors).
    pub fn from_toml_str(src: &str) -> Result<LoopConfig, ConfigError> {
        Self::parse_with(src, None, &[])
    }

    /// Parse TOML text, apply `key=value` overrides (value parsed as TOML, bare
    /// words as strings), then validate. Errors carry `file` and a line.
    pub fn parse_with(
        src: &str,
        file: Option<&Path>,
        overrides: &[String],
    ) -> Result<LoopConfig, ConfigError> {
        let file_buf: Option<PathBuf> = file.map(Path::to_path_buf);
        // First pass on the text itself: syntax and unknown keys get spans.
        let parsed: Result<LoopConfig, toml::de::Error> = toml::from_str(src);
        let cfg = match parsed {
            Ok(c) if overrides.is_empty() => c,
            Err(e) if overrides.is_empty() => {
                return Err(from_toml_error(&e, src).with_file(file_buf));
            }
            first => {
                // Overrides may fix what the file lacks: rebuild from the table.
                let mut table: toml::Table = match toml::from_str(src) {
                    Ok(t) => t,
                    Err(e) => return Err(from_toml_error(&e, src).with_file(file_buf)),
                };
                for o in overrides {
                    apply_override(&mut table, o)?;
                }
                let table_for_errors = table.clone();
                match toml::Value::Table(table).try_into::<LoopConfig>() {
                    Ok(c) => c,
                    Err(e) => {
                        // Report against the file when the file alone was already bad.
                        if let Err(fe) = first {
                            return Err(from_toml_error(&fe, src).with_file(file_buf));
                        }
                        // No span after overrides: re-parse the merged table as text to
                        // find the key (its line is not the file's, so drop it). (robust)
                        let mut err = from_toml_error(&e, "");
                        if err.key.is_empty()
                            && let Ok(text) = toml::to_string(&table_for_errors)
                            && let Err(te) = toml::from_str::<LoopConfig>(&text)
                        {
                            err = from_toml_error(&te, &text);
                            err.line = None;
                        }
                        err.file = file_buf;
                        return Err(err);
                    }
                }
            }
        };
        // The key file is checked here, where the config's directory is known.
        let base = file.and_then(Path::parent);
        cfg.validate()
            .and_then(|_| cfg.can.authenticator(base).map(|_| ()))
            .map_err(|mut e| {
                if e.line.is_none() && !e.key.is_empty() {
                    e.line = line_of_key(src, &e.key);
                }
                e.with_file(file_buf)
            })?;
        Ok(cfg)
    }

    /// Build the law for `ctx`. An error names the full dotted key (`law.psi`,
    /// `timing.h`), as a config error does; [`ConfigError::locate`] adds the line.
    pub fn build_law(
        &self,
        ctx: &crate::control::law::LawContext,
    ) -> Result<Box<dyn crate::control::law::Law>, ConfigError> {
        self.law.build(ctx).map_err(law_error)
    }

    /// State dimension n of the plant (from the preset or `plant.a`).
    pub fn state_dim(&self) -> Option<usize> {
        self.plant.spec().build().ok().map(|m| m.n())
    }

    /// Number of simulated periods, ceil(duration / h).
    pub fn periods(&self) -> usize {
        (self.sim.duration / self.timing.h - 1e-9).ceil().max(1.0) as usize
    }

    /// Check every value; the error names the key, the value and the allowed range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let n = self.validate_plant()?;
        let h = self.timing.h;
        if !(h.is_finite() && h > 0.0 && h <= 10.0) {
            return Err(ConfigError::range("timing.h", h, "> 0 and <= 10 (seconds)"));
        }
        self.validate_design(n)?;
        if self.network.packets == 0 || self.network.packets > n {
            return Err(ConfigError::range(
                "network.packets",
                self.network.packets,
                format!("1 ..= n = {n} (state dimension)"),
            ));
        }
        self.validate_law(h, n)?;
        let lost = self.sim.late_policy == LatePolicy::Lost;
        validate_link("network.sc", &self.network.sc, h, lost)?;
        validate_link("network.ca", &self.network.ca, h, lost)?;
        if let Some(total) = &self.network.total {
            let l = LinkSpec {
                delay: total.clone(),
                loss: LossSpec::None,
            };
            validate_link("network.total", &l, h, lost).map_err(|mut e| {
                e.key = e.key.replace("network.total.delay", "network.total");
                e
            })?;
            for (k, l) in [
                ("network.sc.delay", &self.network.sc),
                ("network.ca.delay", &self.network.ca),
            ] {
                if l.delay != DelaySpec::default() {
                    return Err(ConfigError::invalid(
                        k,
                        "must be absent when network.total is set (the total is split by network.split)",
                    ));
                }
            }
        }
        let sp = self.network.split;
        if !(sp.is_finite() && (0.0..=1.0).contains(&sp)) {
            return Err(ConfigError::range("network.split", sp, "in [0, 1]"));
        }
        self.validate_disturbance()?;
        self.validate_reference()?;
        let s = &self.sim;
        if !(s.duration.is_finite() && s.duration > 0.0) {
            return Err(ConfigError::range(
                "sim.duration",
                s.duration,
                "> 0 (seconds)",
            ));
        }
        if s.duration / h > 1e9 {
            return Err(ConfigError::range(
                "sim.duration",
                s.duration,
                format!("<= 1e9 periods of h = {h}"),
            ));
        }
        if !(s.compute_time.is_finite() && s.compute_time >= 0.0 && s.compute_time < h) {
            return Err(ConfigError::range(
                "sim.compute_time",
                s.compute_time,
                format!("in [0, h = {h}) seconds"),
            ));
        }
        if !(1..=MAX_INTERSAMPLE).contains(&s.intersample) {
            return Err(ConfigError::range(
                "sim.intersample",
                s.intersample,
                format!("an integer in 1 ..= {MAX_INTERSAMPLE} (points per period)"),
            ));
        }
        if let Some(sf) = s.steady_from
            && !(sf.is_finite() && sf >= 0.0 && sf < s.duration)
        {
            return Err(ConfigError::range(
                "sim.steady_from",
                sf,
                format!("in [0, sim.duration = {})", s.duration),
            ));
        }
        daemon::validate(
            &self.can,
            &self.controller,
            &self.plant_daemon,
            &self.gateway,
        )?;
        for (i, r) in self.gateway.rules.iter().enumerate() {
            validate_link(&format!("gateway.rules[{i}].link"), &r.link, h, false)?;
        }
        self.limits.validate(
            n,
            self.law.u_max(),
            &self.plant.x0,
            self.plant_daemon.safe_input,
        )?;
        Ok(())
    }

    fn validate_plant(&self) -> Result<usize, ConfigError> {
        let p = &self.plant;
        let model = p.spec().build().map_err(|e| plant_error(&e))?;
        let n = model.n();
        if p.x0.len() != n {
            return Err(ConfigError::range(
                "plant.x0",
                format!("{:?} (length {})", p.x0, p.x0.len()),
                format!("a list of length n = {n}"),
            ));
        }
        if let Some(v) = p.x0.iter().find(|v| !v.is_finite()) {
            return Err(ConfigError::range("plant.x0", v, "finite numbers"));
        }
        Ok(n)
    }

    fn validate_design(&self, n: usize) -> Result<(), ConfigError> {
        let d = &self.design;
        if !(d.r.is_finite() && d.r > 0.0) {
            return Err(ConfigError::range("design.r", d.r, "> 0"));
        }
        if let Some(cs) = &d.cs {
            if d.method.is_some() {
                return Err(ConfigError::invalid(
                    "design.cs",
                    "give either design.method (LQR) or an explicit design.cs, not both",
                ));
            }
            if d.q.is_some() {
                return Err(ConfigError::invalid(
                    "design.q",
                    "not used with an explicit design.cs; remove it",
                ));
            }
            if cs.len() != n {
                return Err(ConfigError::range(
                    "design.cs",
                    format!("{cs:?}"),
                    format!("a list of length n = {n}"),
                ));
            }
            if cs.iter().any(|v| !v.is_finite()) || cs.iter().all(|v| *v == 0.0) {
                return Err(ConfigError::range(
                    "design.cs",
                    format!("{cs:?}"),
                    "finite and not all zero",
                ));
            }
        }
        if let Some(q) = &d.q {
            if q.dim() != n {
                return Err(ConfigError::range(
                    "design.q",
                    format!("{} entries/rows", q.dim()),
                    format!("n = {n} (diagonal list or n×n rows)"),
                ));
            }
            let rows = q.to_rows();
            check_matrix("design.q", &rows, Some(n), Some(n))?;
            #[allow(clippy::needless_range_loop)]
            for i in 0..n {
                if rows[i][i] < 0.0 {
                    return Err(ConfigError::range(
                        format!("design.q[{i}][{i}]"),
                        rows[i][i],
                        ">= 0 (Q positive semidefinite)",
                    ));
                }
                for j in 0..n {
                    if (rows[i][j] - rows[j][i]).abs() > 1e-12 * (1.0 + rows[i][j].abs()) {
                        return Err(ConfigError::invalid("design.q", "must be symmetric"));
                    }
                }
            }
        }
        Ok(())
    }

    fn validate_law(&self, h: f64, n: usize) -> Result<(), ConfigError> {
        self.law.check(h, n).map_err(law_error)?;
        if let LawSpec::MultiPacket { packets, .. } = &self.law
            && packets.len() != self.network.packets
        {
            return Err(ConfigError::invalid(
                "network.packets",
                format!(
                    "= {} but law.packets has {} packets; they must agree",
                    self.network.packets,
                    packets.len()
                ),
            ));
        }
        if self.network.packets > 1 && !matches!(self.law, LawSpec::MultiPacket { .. }) {
            return Err(ConfigError::invalid(
                "network.packets",
                "> 1 needs law.kind = \"multi-packet\" (only that law handles per-packet loss)",
            ));
        }
        self.actuator.check().map_err(law_error)?;
        Ok(())
    }

    fn validate_disturbance(&self) -> Result<(), ConfigError> {
        let fin = |k: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(ConfigError::range(format!("disturbance.{k}"), v, "finite"))
            }
        };
        match &self.disturbance {
            Disturbance::None => {}
            Disturbance::Constant { value, .. } => fin("value", *value)?,
            Disturbance::Step { at, value, .. } => {
                fin("value", *value)?;
                if !(at.is_finite() && *at >= 0.0) {
                    return Err(ConfigError::range("disturbance.at", at, ">= 0 (seconds)"));
                }
            }
            Disturbance::Sine {
                amplitude,
                freq,
                phase,
                offset,
                ..
            } => {
                fin("amplitude", *amplitude)?;
                fin("phase", *phase)?;
                fin("offset", *offset)?;
                check_freq("disturbance.freq", *freq)?;
            }
            Disturbance::Noise {
                std, bandwidth, dt, ..
            } => {
                if !(std.is_finite() && *std >= 0.0) {
                    return Err(ConfigError::range("disturbance.std", std, ">= 0"));
                }
                if !(bandwidth.is_finite() && *bandwidth > 0.0) {
                    return Err(ConfigError::range(
                        "disturbance.bandwidth",
                        bandwidth,
                        "> 0 (Hz)",
                    ));
                }
                if let Some(dt) = dt
                    && !(dt.is_finite() && *dt > 0.0 && *dt <= self.timing.h)
                {
                    return Err(ConfigError::range(
                        "disturbance.dt",
                        dt,
                        format!("in (0, h = {}]", self.timing.h),
                    ));
                }
            }
            Disturbance::Csv { path, .. } => {
                if path.is_empty() {
                    return Err(ConfigError::range(
                        "disturbance.path",
                        "\"\"",
                        "a CSV file path",
                    ));
                }
            }
        }
        if self.disturbance.channel() == Channel::D
            && self.plant.preset.is_none()
            && self.plant.d.is_none()
        {
            return Err(ConfigError::invalid(
                "disturbance.through",
                "\"D\" needs plant.d (or a preset, which defines D)",
            ));
        }
        Ok(())
    }

    fn validate_reference(&self) -> Result<(), ConfigError> {
        let fin = |k: &str, v: f64| {
            if v.is_finite() {
                Ok(())
            } else {
                Err(ConfigError::range(format!("reference.{k}"), v, "finite"))
            }
        };
        match &self.reference {
            Reference::None => {}
            Reference::Step { at, value } => {
                fin("value", *value)?;
                if !(at.is_finite() && *at >= 0.0) {
                    return Err(ConfigError::range("reference.at", at, ">= 0 (seconds)"));
                }
            }
            Reference::Square {
                amplitude,
                period,
                offset,
            } => {
                fin("amplitude", *amplitude)?;
                fin("offset", *offset)?;
                if !(period.is_finite() && *period > 0.0) {
                    return Err(ConfigError::range(
                        "reference.period",
                        period,
                        "> 0 (seconds)",
                    ));
                }
            }
            Reference::Sine {
                amplitude,
                freq,
                offset,
            } => {
                fin("amplitude", *amplitude)?;
                fin("offset", *offset)?;
                check_freq("reference.freq", *freq)?;
            }
            Reference::Csv { path } => {
                if path.is_empty() {
                    return Err(ConfigError::range(
                        "reference.path",
                        "\"\"",
                        "a CSV file path",
                    ));
                }
            }
        }
        Ok(())
    }
}

/// A sine's frequency (Hz): finite, ≥ 0, and ω = 2π·freq finite too (1e308 Hz
/// is finite, its ω is not: a NaN sine, and an SVD that never returned).
/// A law's range error as a config error with the full dotted key (`law.psi`;
/// `timing.h` for the period; keys of other tables, `actuator.beta_bar`, as they are).
fn law_error(e: crate::control::law::LawError) -> ConfigError {
    use crate::control::law::LawError;
    match e {
        LawError::Config {
            key,
            value,
            allowed,
        } => {
            let full = if key == "h" {
                "timing.h".to_string()
            } else if key.contains('.') {
                key
            } else {
                format!("law.{key}")
            };
            ConfigError::range(full, value, allowed)
        }
        other => ConfigError::invalid("law", other.to_string()),
    }
}

fn check_freq(key: &str, freq: f64) -> Result<(), ConfigError> {
    if !(freq.is_finite() && freq >= 0.0) {
        return Err(ConfigError::range(key, freq, ">= 0 (Hz)"));
    }
    if !(2.0 * std::f64::consts::PI * freq).is_finite() {
        let max = f64::MAX / (2.0 * std::f64::consts::PI);
        return Err(ConfigError::range(
            key,
            format!("{freq:e}"),
            format!("<= {max:.3e} Hz (2π·freq finite)"),
        ));
    }
    Ok(())
}

fn plant_error(e: &crate::control::model::ModelError) -> ConfigError {
    use crate::control::model::ModelError as M;
    match e {
        M::NotSquare { rows, cols } => {
            ConfigError::range("plant.a", format!("{rows}x{cols}"), "a square n×n matrix")
        }
        M::Length { key, expected, got } => ConfigError::range(
            format!("plant.{key}"),
            format!("{got} entries"),
            format!("n = {expected} entries"),
        ),
        M::RaggedRow { row, expected, got } => ConfigError::range(
            format!("plant.a[{row}]"),
            format!("{got} entries"),
            format!("n = {expected} entries"),
        ),
        M::NonFinite { key, index, value } => {
            ConfigError::range(format!("plant.{key}[{index}]"), value, "finite")
        }
        M::StateCount(n) => ConfigError::range(
            "plant.a",
            format!("{n} states"),
            format!("1 ..= {}", crate::control::limits::MAX_STATES),
        ),
        other => ConfigError::invalid("plant", other.to_string()),
    }
}

fn check_matrix(
    key: &str,
    m: &[Vec<f64>],
    rows: Option<usize>,
    cols: Option<usize>,
) -> Result<(), ConfigError> {
    if let Some(r) = rows
        && m.len() != r
    {
        return Err(ConfigError::range(
            key,
            format!("{} rows", m.len()),
            format!("{r} rows"),
        ));
    }
    if m.is_empty() {
        return Err(ConfigError::range(key, "[]", "a non-empty matrix"));
    }
    for (i, row) in m.iter().enumerate() {
        if let Some(c) = cols
            && row.len() != c
        {
            return Err(ConfigError::range(
                format!("{key}[{i}]"),
                format!("{} columns", row.len()),
                format!("{c} columns"),
            ));
        }
        if let Some(v) = row.iter().find(|v| !v.is_finite()) {
            return Err(ConfigError::range(
                format!("{key}[{i}]"),
                v,
                "finite numbers",
            ));
        }
    }
    Ok(())
}

/// Range checks of one network direction (the net module's own checks, plus
/// delays vs h). `lost`: frames delayed ≥ h are dropped (late_policy = "lost").
pub fn validate_link(prefix: &str, l: &LinkSpec, h: f64, lost: bool) -> Result<(), ConfigError> {
    l.validate(prefix).map_err(|e| match e {
        crate::net::NetError::Invalid {
            key,
            value,
            allowed,
        } => ConfigError::range(key, value, allowed),
        other => ConfigError::invalid(prefix, other.to_string()),
    })?;
    let key = |k: &str| format!("{prefix}.delay.{k}");
    let max_delay = crate::control::limits::max_delay(h);
    let too_long = |k: &str, v: f64| {
        if v >= max_delay {
            Err(ConfigError::range(
                key(k),
                v,
                format!(
                    "< {} h = {max_delay} seconds (the laws' limit)",
                    crate::control::limits::MAX_DELAY_PERIODS
                ),
            ))
        } else {
            Ok(())
        }
    };
    match &l.delay {
        DelaySpec::Constant { value } => {
            if lost && *value >= h {
                return Err(ConfigError::range(
                    key("value"),
                    value,
                    format!(
                        "< timing.h = {h} when sim.late_policy = \"lost\" (every frame would be lost; thesis \
                            Assumption 1: tau < h)"
                    ),
                ));
            }
            too_long("value", *value)?;
        }
        DelaySpec::Uniform { min, .. } | DelaySpec::Normal { min: Some(min), .. }
            if lost && *min >= h =>
        {
            return Err(ConfigError::range(
                key("min"),
                min,
                format!(
                    "< timing.h = {h} when sim.late_policy = \"lost\" (every frame would be lost)"
                ),
            ));
        }
        DelaySpec::ThesisPoisson { h: hh, .. } if (hh - h).abs() > 1e-12 * h => {
            return Err(ConfigError::range(
                key("h"),
                hh,
                format!("= timing.h = {h} (the model's period must be the loop's)"),
            ));
        }
        _ => {}
    }
    match &l.delay {
        DelaySpec::Uniform { max, .. } | DelaySpec::ThesisPoisson { max, .. } => {
            too_long("max", *max)?
        }
        DelaySpec::Normal { max: Some(m), .. } | DelaySpec::Exponential { max: Some(m), .. } => {
            too_long("max", *m)?
        }
        _ => {}
    }
    Ok(())
}

/// Apply one `key.path=value` override to a parsed table. The value is parsed
/// as a TOML value; if that fails it is taken as a bare string.
pub fn apply_override(table: &mut toml::Table, spec: &str) -> Result<(), ConfigError> {
    let bad = |key: &str, m: String| ConfigError {
        file: None,
        line: None,
        key: key.to_string(),
        kind: ConfigErrorKind::Override(m),
    };
    let (key, raw) = spec
        .split_once('=')
        .ok_or_else(|| bad(spec, "expected key=value".into()))?;
    let key = key.trim();
    let raw = raw.trim();
    if key.is_empty() {
        return Err(bad(spec, "empty key".into()));
    }
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    for (i, part) in parts.iter().enumerate() {
        let last = i + 1 == parts.len();
        let (name, index) = match part.split_once('[') {
            Some((n, rest)) => {
                let idx: usize = rest
                    .trim_end_matches(']')
                    .parse()
                    .map_err(|_| bad(key, format!("bad index in `{part}`")))?;
                (n, Some(idx))
            }
            None => (*part, None),
        };
        if name.is_empty() {
            return Err(bad(key, "empty path component".into()));
        }
        if last && index.is_none() {
            cur.insert(name.to_string(), value);
            return Ok(());
        }
        let entry = cur
            .entry(name.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let target = match index {
            None => entry,
            Some(idx) => {
                let arr = entry
                    .as_array_mut()
                    .ok_or_else(|| bad(key, format!("`{name}` is not a list")))?;
                let len = arr.len();
                let slot = arr.get_mut(idx).ok_or_else(|| {
                    bad(
                        key,
                        format!("index {idx} out of range (list has {len} entries)"),
                    )
                })?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
        };
        cur = match target {
            toml::Value::Table(t) => t,
            other => {
                return Err(bad(
                    key,
                    format!("`{name}` is a {} not a table", other.type_str()),
                ));
            }
        };
    }
    Ok(())
}

fn from_toml_error(e: &toml::de::Error, src: &str) -> ConfigError {
    let msg = e.message().trim().to_string();
    let span = e.span();
    let line = span
        .as_ref()
        .filter(|_| !src.is_empty())
        .map(|s| line_of_offset(src, s.start));
    let mut key = span
        .as_ref()
        .filter(|_| !src.is_empty())
        .map(|s| key_path_at(src, s.clone()))
        .unwrap_or_default();
    if let Some(rest) = msg.strip_prefix("unknown field `") {
        let field = rest.split('`').next().unwrap_or("");
        let allowed = rest
            .split_once("expected ")
            .map(|x| x.1.to_string())
            .unwrap_or_default();
        // The span points at the key itself, or (for tagged enums) at its table.
        let mut line = line;
        if !key.ends_with(field) {
            key = if key.is_empty() {
                field.to_string()
            } else {
                format!("{key}.{field}")
            };
            line = line_of_key(src, &key).or(line);
        }
        return ConfigError {
            file: None,
            line,
            key,
            kind: ConfigErrorKind::UnknownKey { allowed },
        };
    }
    if let Some(rest) = msg.strip_prefix("missing field `") {
        let field = rest.split('`').next().unwrap_or("");
        let key = if key.is_empty() {
            field.to_string()
        } else {
            format!("{key}.{field}")
        };
        return ConfigError {
            file: None,
            line,
            key,
            kind: ConfigErrorKind::Parse("missing required key".into()),
        };
    }
    ConfigError {
        file: None,
        line,
        key,
        kind: ConfigErrorKind::Parse(msg),
    }
}

fn line_of_offset(src: &str, off: usize) -> usize {
    src[..off.min(src.len())]
        .bytes()
        .filter(|b| *b == b'\n')
        .count()
        + 1
}

/// Dotted key of the item at `span`: the last `[table]` header before it plus
/// the key(s) on its line. Good for the flat layout our examples use.
fn key_path_at(src: &str, span: Range<usize>) -> String {
    let start = span.start.min(src.len());
    let line_start = src[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = src[start..].find('\n').map_or(src.len(), |i| start + i);
    let line = &src[line_start..line_end];
    let header = current_header(&src[..line_start]);
    let trimmed = line.trim_start();
    if trimmed.starts_with('[') {
        return trimmed
            .trim_matches(|c| c == '[' || c == ']' || c == ' ')
            .to_string();
    }
    let mut parts: Vec<String> = Vec::new();
    if !header.is_empty() {
        parts.push(header);
    }
    if let Some((k, _)) = line.split_once('=') {
        parts.push(clean_key(k));
    }
    // Span inside an inline table: add the key just before it.
    let col = start - line_start;
    if let Some(eq) = line.find('=')
        && col > eq
        && line[..col.min(line.len())].contains('{')
    {
        let tok = &src[span.clone()];
        let tok = clean_key(tok.split('=').next().unwrap_or(tok));
        if !tok.is_empty()
            && !tok.starts_with('{')
            && tok
                .chars()
                .all(|c| c.is_alphanumeric() || c == '_' || c == '-' || c == '.')
        {
            parts.push(tok);
        }
    }
    parts.join(".")
}

fn clean_key(k: &str) -> String {
    k.trim()
        .trim_matches('"')
        .split('.')
        .map(|p| p.trim().trim_matches('"'))
        .collect::<Vec<_>>()
        .join(".")
}

fn current_header(before: &str) -> String {
    let mut header = String::new();
    let mut counts: std::collections::HashMap<String, usize> = Default::default();
    for l in before.lines() {
        let t = l.trim();
        if let Some(inner) = t.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            let name = clean_key(inner);
            let c = counts.entry(name.clone()).or_insert(0);
            header = format!("{name}[{c}]");
            *c += 1;
        } else if let Some(inner) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            header = clean_key(inner);
        }
    }
    header
}

/// Best-effort line of a dotted key (`network.sc.delay.value`) in the source.
pub fn line_of_key(src: &str, key: &str) -> Option<usize> {
    let key = key.split('[').next().unwrap_or(key);
    let mut header = String::new();
    for (i, l) in src.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('#') || t.is_empty() {
            continue;
        }
        if t.starts_with("[[") || t.starts_with('[') {
            header = clean_key(t.trim_matches(|c| c == '[' || c == ']'));
            if header == key {
                return Some(i + 1);
            }
            continue;
        }
        if let Some((k, _)) = t.split_once('=') {
            let k = clean_key(k);
            let full = if header.is_empty() {
                k.clone()
            } else {
                format!("{header}.{k}")
            };
            if full == key || (key.starts_with(&format!("{full}.")) && t.contains('{')) {
                return Some(i + 1);
            }
        }
    }
    None
}
