//! Validation of a [`LoopConfig`], table by table: every error names the full
//! dotted key, the value and the allowed range. The control law's and the
//! actuator's ranges are theirs ([`crate::control::law::LawSpec::check`]).

use super::{
    Channel, ConfigError, Disturbance, LatePolicy, LoopConfig, MAX_INTERSAMPLE, Reference, daemon,
};
use crate::control::law::LawSpec;
use crate::net::{DelaySpec, LinkSpec, LossSpec};

impl LoopConfig {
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
        self.validate_actuation()?;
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
        if let Some(b) = &self.bus {
            b.validate(self)?;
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
pub(super) fn law_error(e: crate::control::law::LawError) -> ConfigError {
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
