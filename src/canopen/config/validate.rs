//! The `[canopen]` file's range and consistency checks, and the PDOs it
//! resolves (names to mapping entries, COB-IDs, transmission types).

use super::{
    CanopenFile, ConfigError, ModeName, OBJECTS, PdoConfig, PdoSpec, StateSource, err,
    object_by_name,
};
use crate::canopen::cob;
use crate::canopen::pdo::{MapEntry, PDOS, PdoMap};
use crate::control::limits::{MAX_DELAY_PERIODS, max_delay};

impl CanopenFile {
    /// Range and consistency checks; errors name the key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let c = &self.canopen;
        if !crate::canopen::valid_node_id(c.node_id) {
            return Err(err(
                "canopen.node_id",
                format!("{} is out of range: must be 1..=127", c.node_id),
            ));
        }
        if c.iface.is_empty() {
            return Err(err("canopen.iface", "must not be empty"));
        }
        if c.sync_counter == 1 || c.sync_counter > 240 {
            return Err(err(
                "canopen.sync_counter",
                format!(
                    "{} is out of range: 0 (no counter) or 2..=240",
                    c.sync_counter
                ),
            ));
        }
        if c.heartbeat_timeout_ms > 0
            && c.heartbeat_ms > 0
            && c.heartbeat_timeout_ms <= u32::from(c.heartbeat_ms)
        {
            return Err(err(
                "canopen.heartbeat_timeout_ms",
                format!(
                    "{} must be longer than canopen.heartbeat_ms = {}",
                    c.heartbeat_timeout_ms, c.heartbeat_ms
                ),
            ));
        }
        if c.heartbeat_timeout_ms > 0 && c.heartbeat_ms == 0 {
            return Err(err(
                "canopen.heartbeat_ms",
                "is 0 (off) but canopen.heartbeat_timeout_ms expects heartbeats; set both or neither",
            ));
        }
        if c.sdo_timeout_ms == 0 {
            return Err(err("canopen.sdo_timeout_ms", "must be > 0"));
        }
        if c.tpdo_timeout_periods == 0 {
            return Err(err("canopen.tpdo_timeout_periods", "must be >= 1"));
        }
        if !(c.position_loop_gain.is_finite() && c.position_loop_gain > 0.0) {
            return Err(err(
                "canopen.position_loop_gain",
                format!("{} must be finite and > 0", c.position_loop_gain),
            ));
        }
        if !(c.velocity_loop_gain.is_finite() && c.velocity_loop_gain > 0.0) {
            return Err(err(
                "canopen.velocity_loop_gain",
                format!("{} must be finite and > 0", c.velocity_loop_gain),
            ));
        }
        let s = &c.scaling;
        for (k, v) in [
            ("position_counts_per_rad", s.position_counts_per_rad),
            ("velocity_units_per_rad_s", s.velocity_units_per_rad_s),
            ("rated_torque", s.rated_torque),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(
                    format!("canopen.scaling.{k}"),
                    format!("{v} must be finite and > 0"),
                ));
            }
        }
        if s.max_torque_permille == 0 || s.max_torque_permille > 32767 {
            return Err(err(
                "canopen.scaling.max_torque_permille",
                format!("{} must be 1..=32767", s.max_torque_permille),
            ));
        }
        if s.state.is_empty() {
            return Err(err(
                "canopen.scaling.state",
                "must list what each state is (\"position\" / \"velocity\")",
            ));
        }
        let tpdos = self.tpdos()?;
        let rpdos = self.rpdos()?;
        let tpdo_has = |e: MapEntry| {
            tpdos.iter().any(|p| {
                p.map
                    .entries
                    .iter()
                    .any(|m| (m.index, m.sub) == (e.index, e.sub))
            })
        };
        let need = |name: &str| object_by_name(name).unwrap_or(MapEntry::new(0, 0, 0));
        if !tpdo_has(need("statusword")) {
            return Err(err("canopen.tpdo", "no TPDO maps the statusword (0x6041)"));
        }
        for (i, src) in s.state.iter().enumerate() {
            // multirate output feedback needs the position only (docs/canopen.md)
            if *src == StateSource::Velocity && self.multirate_lambda().is_some() {
                continue;
            }
            let name = match src {
                StateSource::Position => "position-actual",
                StateSource::Velocity => "velocity-actual",
            };
            if !tpdo_has(need(name)) {
                return Err(err(
                    format!("canopen.scaling.state[{i}]"),
                    format!("is {src:?} but no TPDO maps {name}"),
                ));
            }
        }
        if c.mode == ModeName::Csp
            && !(s.state.contains(&StateSource::Position)
                && s.state.contains(&StateSource::Velocity))
        {
            return Err(err(
                "canopen.scaling.state",
                "mode csp needs both a position and a velocity state (the drive's cascaded loops)",
            ));
        }
        let target = c.mode.target_object();
        let r1 = rpdos
            .iter()
            .flat_map(|p| p.map.entries.iter())
            .copied()
            .collect::<Vec<_>>();
        for name in ["controlword", target] {
            let e = need(name);
            if !r1.iter().any(|m| (m.index, m.sub) == (e.index, e.sub)) {
                return Err(err(
                    "canopen.rpdo",
                    format!("no RPDO maps {name} (needed in mode {:?})", c.mode),
                ));
            }
        }
        let em = &c.emulator;
        if em.device_name.len() > 200 {
            return Err(err("canopen.emulator.device_name", "longer than 200 bytes"));
        }
        if let Some(l) = &self.loop_ {
            let plant = l
                .plant
                .build()
                .map_err(|e| err("loop.plant", e.to_string()))?;
            let n = plant.n();
            if s.state.len() != n {
                return Err(err(
                    "canopen.scaling.state",
                    format!(
                        "has {} entries, the plant has n = {n} states",
                        s.state.len()
                    ),
                ));
            }
            if let Some(x0) = &em.x0
                && (x0.len() != n || x0.iter().any(|v| !v.is_finite()))
            {
                return Err(err(
                    "canopen.emulator.x0",
                    format!("must be {n} finite numbers"),
                ));
            }
            if let Some(r) = &l.reference
                && (r.len() != n || r.iter().any(|v| !v.is_finite()))
            {
                return Err(err("loop.reference", format!("must be {n} finite numbers")));
            }
            if !(l.h.is_finite() && l.h >= 0.001 && l.h <= 10.0) {
                return Err(err(
                    "loop.h",
                    format!("{} is out of range: 0.001..=10 s", l.h),
                ));
            }
            if !l.u_ff.is_finite() {
                return Err(err("loop.u_ff", "must be finite"));
            }
            if !(l.tau_ca.is_finite() && l.tau_ca >= 0.0 && l.tau_ca < max_delay(l.h)) {
                return Err(err(
                    "loop.tau_ca",
                    format!("{} must be >= 0 and < {MAX_DELAY_PERIODS} h", l.tau_ca),
                ));
            }
            if let Some(x) = &l.x_max
                && (x.len() != n || x.iter().any(|v| !(v.is_finite() && *v > 0.0)))
            {
                return Err(err("loop.x_max", format!("must be {n} finite numbers > 0")));
            }
            crate::canopen::multirate::check_config(self, &plant)?;
            self.sliding_gain(&plant)?;
        }
        Ok(())
    }

    pub(super) fn pdos(
        &self,
        list: &[PdoSpec],
        key: &str,
        tpdo: bool,
    ) -> Result<Vec<PdoConfig>, ConfigError> {
        let node = self.canopen.node_id;
        let mut out: Vec<PdoConfig> = Vec::new();
        for (i, p) in list.iter().enumerate() {
            let k = format!("canopen.{key}[{i}]");
            if !(1..=PDOS).contains(&p.num) {
                return Err(err(
                    format!("{k}.num"),
                    format!("{} is out of range: 1..={PDOS}", p.num),
                ));
            }
            if out.iter().any(|o| o.num == p.num) {
                return Err(err(
                    format!("{k}.num"),
                    format!("PDO {} is listed twice", p.num),
                ));
            }
            let cob_id = p.cob_id.unwrap_or(if tpdo {
                cob::tpdo(p.num, node)
            } else {
                cob::rpdo(p.num, node)
            });
            if cob_id == 0
                || cob_id > 0x7FF
                || matches!(
                    crate::canopen::service(cob_id),
                    crate::canopen::Service::Nmt | crate::canopen::Service::Sync
                )
            {
                return Err(err(
                    format!("{k}.cob_id"),
                    format!("0x{cob_id:X} is not a usable 11-bit COB-ID"),
                ));
            }
            let transmission = p.transmission.unwrap_or(if tpdo { 1 } else { 255 });
            let ok = if tpdo {
                (1..=240).contains(&transmission)
            } else {
                transmission <= 240 || transmission >= 254
            };
            if !ok {
                let allowed = if tpdo {
                    "1..=240 (every n-th SYNC)"
                } else {
                    "0..=240 (at next SYNC) or 254/255 (on arrival)"
                };
                return Err(err(
                    format!("{k}.transmission"),
                    format!("{transmission} is not allowed: {allowed}"),
                ));
            }
            let mut entries = Vec::new();
            for (j, name) in p.map.iter().enumerate() {
                let e = object_by_name(name).ok_or_else(|| {
                    let names: Vec<_> = OBJECTS.iter().map(|o| o.0).collect();
                    err(
                        format!("{k}.map[{j}]"),
                        format!(
                            "unknown object `{name}`; use one of {} or 0xIIII:SS:BITS",
                            names.join(", ")
                        ),
                    )
                })?;
                if e.bits == 0 || e.bits % 8 != 0 {
                    return Err(err(
                        format!("{k}.map[{j}]"),
                        format!("`{name}`: bits must be 8, 16 or 32"),
                    ));
                }
                entries.push(e);
            }
            let map = PdoMap::new(&entries);
            if map.len_bytes() > 8 || entries.len() > 8 {
                return Err(err(
                    format!("{k}.map"),
                    format!("{} bytes mapped, a PDO carries at most 8", map.len_bytes()),
                ));
            }
            out.push(PdoConfig {
                num: p.num,
                cob_id,
                transmission,
                map,
            });
        }
        if out
            .iter()
            .enumerate()
            .any(|(i, a)| out[..i].iter().any(|b| b.cob_id == a.cob_id))
        {
            return Err(err(
                format!("canopen.{key}"),
                "two PDOs use the same COB-ID",
            ));
        }
        Ok(out)
    }
}
