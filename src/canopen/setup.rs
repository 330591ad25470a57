//! What the master does before the cycle starts: the SDO writes that
//! configure the drive for the loop, and the law built from the config's
//! `[loop]` (with the check that its sliding mode is stable).

use super::cia402::obj;
use super::config::{CanopenFile, ConfigError};
use super::pdo::PDOS;
use crate::control::law::Law;

/// One SDO download of the start-up configuration.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ConfigWrite {
    pub index: u16,
    pub sub: u8,
    pub data: Vec<u8>,
    pub what: String,
}

fn w(index: u16, sub: u8, data: Vec<u8>, what: impl Into<String>) -> ConfigWrite {
    ConfigWrite {
        index,
        sub,
        data,
        what: what.into(),
    }
}

/// The SDO writes that configure a drive for the loop (CiA 301 PDO procedure:
/// invalidate the PDO, clear the mapping count, write the entries, set the
/// count, set the transmission type, validate), in order: mode of operation,
/// max torque, every PDO (unlisted ones invalidated), producer heartbeat time.
pub fn configuration_writes(cfg: &CanopenFile) -> Result<Vec<ConfigWrite>, ConfigError> {
    use super::pdo::{COB_INVALID, COB_NO_RTR};
    let c = &cfg.canopen;
    let mut out = vec![
        w(
            obj::MODES_OF_OPERATION,
            0,
            vec![c.mode.mode() as i8 as u8],
            format!("modes of operation = {}", c.mode.mode().name()),
        ),
        w(
            obj::MAX_TORQUE,
            0,
            c.scaling.max_torque_permille.to_le_bytes().to_vec(),
            format!("max torque = {} per-mille", c.scaling.max_torque_permille),
        ),
    ];
    for (list, comm_base, map_base, tpdo) in [
        (cfg.rpdos()?, 0x1400u16, 0x1600u16, false),
        (cfg.tpdos()?, 0x1800, 0x1A00, true),
    ] {
        let kind = if tpdo { "TPDO" } else { "RPDO" };
        for n in 1..=PDOS {
            let comm = comm_base + u16::from(n) - 1;
            let map = map_base + u16::from(n) - 1;
            let rtr = if tpdo { COB_NO_RTR } else { 0 };
            match list.iter().find(|p| p.num == n) {
                None => {
                    let default = if tpdo {
                        super::cob::tpdo(n, c.node_id)
                    } else {
                        super::cob::rpdo(n, c.node_id)
                    };
                    let v = u32::from(default) | COB_INVALID | rtr;
                    out.push(w(
                        comm,
                        1,
                        v.to_le_bytes().to_vec(),
                        format!("{kind}{n} off"),
                    ));
                }
                Some(p) => {
                    let id = u32::from(p.cob_id) | rtr;
                    out.push(w(
                        comm,
                        1,
                        (id | COB_INVALID).to_le_bytes().to_vec(),
                        format!("{kind}{n} invalid while mapping"),
                    ));
                    out.push(w(map, 0, vec![0], format!("{kind}{n} mapping cleared")));
                    for (s, e) in p.map.entries.iter().enumerate() {
                        out.push(w(
                            map,
                            s as u8 + 1,
                            e.to_u32().to_le_bytes().to_vec(),
                            format!("{kind}{n} maps {e}"),
                        ));
                    }
                    out.push(w(
                        map,
                        0,
                        vec![p.map.entries.len() as u8],
                        format!("{kind}{n} has {} objects", p.map.entries.len()),
                    ));
                    out.push(w(
                        comm,
                        2,
                        vec![p.transmission],
                        format!("{kind}{n} transmission type {}", p.transmission),
                    ));
                    out.push(w(
                        comm,
                        1,
                        id.to_le_bytes().to_vec(),
                        format!("{kind}{n} on COB-ID 0x{:03X}", p.cob_id),
                    ));
                }
            }
        }
    }
    out.push(w(
        obj::HEARTBEAT_TIME,
        0,
        c.heartbeat_ms.to_le_bytes().to_vec(),
        format!("producer heartbeat {} ms", c.heartbeat_ms),
    ));
    Ok(out)
}

/// Build the law from the config's `[loop]` (plant → controlled model → c2d
/// → Cs → law). The one place that reads the loop's model: switch it to the
/// project's `LoopConfig` here.
pub fn law_from_config(cfg: &CanopenFile) -> Result<Box<dyn Law>, ConfigError> {
    use crate::control::discretize::c2d;
    use crate::control::law::LawContext;
    let e = |key: &str, m: String| ConfigError {
        file: String::new(),
        key: key.into(),
        msg: m,
    };
    let l = cfg.loop_section()?;
    let plant = l
        .plant
        .build()
        .map_err(|x| e("loop.plant", x.to_string()))?;
    let model = cfg.controlled_model(&plant);
    let disc = c2d(&model, l.h).map_err(|x| e("loop.h", x.to_string()))?;
    let cs = cfg.sliding_gain(&plant)?;
    // Cs = the LQR gain does not guarantee a stable sliding mode (the invariant
    // zeros of (F, G, Cs)); on a real drive an unstable one runs away: refuse it
    let eigs = crate::control::lqr::equivalent_control_eigs(&disc.f, &disc.g, &cs, 0.0)
        .map_err(|x| e("loop.design", x.to_string()))?;
    if let Some(z) = eigs
        .iter()
        .map(|z| z.norm())
        .find(|r| r.is_nan() || *r >= 1.0)
    {
        return Err(e(
            "loop.design",
            format!(
                "the sliding mode of this design is unstable (|eigenvalue| = {z:.3} of the \
                 equivalent-control loop, mode {:?}): choose other q/r or give cs",
                cfg.canopen.mode
            ),
        ));
    }
    let ctx = LawContext {
        f: disc.f,
        g: disc.g,
        cs,
        h: l.h,
        a: Some(model.a.clone()),
        b: Some(model.b.clone()),
        c: Some(model.c.clone()),
    };
    l.law.build(&ctx).map_err(|x| e("loop.law", x.to_string()))
}
