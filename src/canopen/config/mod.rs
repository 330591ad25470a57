//! The CANopen config file: a `[canopen]` section (bus side: node id, mode,
//! scaling, PDOs, heartbeat, the emulator's own settings) and, until the
//! project-wide `LoopConfig` is used, a `[loop]` section with the plant, the
//! period h, the sliding gain design and the law. Unknown keys are rejected;
//! [`CanopenFile::validate`] names the offending key. docs/canopen.md lists
//! every key; examples/canopen/drive.toml is a complete file.

use std::path::Path;

mod validate;

use nalgebra::RowDVector;
use serde::Deserialize;

use crate::canopen::cia402::{Mode, obj};
use crate::canopen::pdo::{MapEntry, PdoMap};
use crate::config::{LoopConfig, Reference};
use crate::control::law::LawSpec;
use crate::control::lqr::{GainMethod, q_diag, sliding_gain};
use crate::control::model::{PlantSpec, StateSpace};

/// A config error naming the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{file}{key}: {msg}")]
pub struct ConfigError {
    /// "FILE: " or empty.
    pub file: String,
    /// Dotted key, e.g. `canopen.node_id`.
    pub key: String,
    pub msg: String,
}

fn err(key: impl Into<String>, msg: impl Into<String>) -> ConfigError {
    ConfigError {
        file: String::new(),
        key: key.into(),
        msg: msg.into(),
    }
}

/// The whole file.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanopenFile {
    pub canopen: CanopenSection,
    /// Plant, h, design and law (temporary home until `LoopConfig`).
    #[serde(default, rename = "loop")]
    pub loop_: Option<LoopSection>,
}

/// Operating mode name in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModeName {
    /// Cyclic synchronous torque (10): the law's u is the motor input.
    Cst,
    /// Cyclic synchronous velocity (9): the law's u is a velocity set-point.
    Csv,
    /// Cyclic synchronous position (8): the law's u is a position set-point
    /// relative to the reference position.
    Csp,
}

impl ModeName {
    pub fn mode(self) -> Mode {
        match self {
            ModeName::Cst => Mode::Cst,
            ModeName::Csv => Mode::Csv,
            ModeName::Csp => Mode::Csp,
        }
    }

    /// The RPDO object that carries the command in this mode.
    pub fn target_object(self) -> &'static str {
        match self {
            ModeName::Cst => "target-torque",
            ModeName::Csv => "target-velocity",
            ModeName::Csp => "target-position",
        }
    }
}

/// What a state component x\[i\] is on the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StateSource {
    /// 0x6064 position actual value / `position_counts_per_rad`.
    Position,
    /// 0x606C velocity actual value / `velocity_units_per_rad_s`.
    Velocity,
}

/// `[canopen]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanopenSection {
    /// CAN interface (the `--canopen-iface` flag overrides it).
    #[serde(default = "d_iface")]
    pub iface: String,
    /// Node id of the drive, 1..=127.
    pub node_id: u8,
    #[serde(default = "d_mode")]
    pub mode: ModeName,
    /// Drive's heartbeat producer time (0x1017), written by the master; 0 = off.
    #[serde(default = "d_hb")]
    pub heartbeat_ms: u16,
    /// Master: fail-safe when no heartbeat for this long; 0 = no heartbeat monitoring.
    #[serde(default = "d_hb_timeout")]
    pub heartbeat_timeout_ms: u32,
    /// SYNC counter overflow value (0x1019): 0 = no counter byte, else 2..=240.
    #[serde(default)]
    pub sync_counter: u8,
    /// Master: configure the drive by SDO at start (mode, PDOs, heartbeat, max torque).
    #[serde(default = "d_true")]
    pub configure: bool,
    /// Master: SDO response timeout.
    #[serde(default = "d_sdo_timeout")]
    pub sdo_timeout_ms: u32,
    /// Master: fail-safe after this many SYNC periods without a complete set of TPDOs.
    #[serde(default = "d_tpdo_periods")]
    pub tpdo_timeout_periods: u32,
    /// Master: time allowed for the drive to reach Operation enabled.
    #[serde(default = "d_enable_timeout")]
    pub enable_timeout_ms: u32,
    /// Master: reset drive faults automatically (rising edge of controlword bit 7).
    #[serde(default = "d_true")]
    pub auto_fault_reset: bool,
    /// Master: give up (error) after this many fault resets.
    #[serde(default = "d_resets")]
    pub max_fault_resets: u32,
    /// CSV mode: gain of the drive's velocity loop, u = k (ω_ref − ω), in the
    /// plant's input units per rad/s (the emulator uses it; the master's model too).
    #[serde(default = "d_kv")]
    pub velocity_loop_gain: f64,
    /// CSP mode: gain of the drive's position loop, ω_ref = k_p (θ_ref − θ), in
    /// 1/s, cascaded on the velocity loop (the emulator uses it; the master's model too).
    #[serde(default = "d_kp")]
    pub position_loop_gain: f64,
    pub scaling: Scaling,
    /// TPDOs the drive sends on SYNC (default: 1 = statusword + position, 2 = velocity + torque).
    #[serde(default = "d_tpdos")]
    pub tpdo: Vec<PdoSpec>,
    /// RPDOs the master sends (default: 1 = controlword + target torque or velocity).
    #[serde(default)]
    pub rpdo: Vec<PdoSpec>,
    /// Settings only the emulated drive uses.
    #[serde(default)]
    pub emulator: EmulatorSection,
}

/// `[canopen.scaling]`: SI (the law's units) ↔ drive units.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scaling {
    /// Encoder counts per radian of 0x6064 (e.g. 2^17 counts/rev → 131072 / 2π).
    pub position_counts_per_rad: f64,
    /// Units of 0x606C / 0x60FF per rad/s (counts/s: same as position_counts_per_rad).
    pub velocity_units_per_rad_s: f64,
    /// Plant input u (the law's unit) that corresponds to rated torque (1000 ‰ in 0x6071).
    pub rated_torque: f64,
    /// Max torque 0x6072 in ‰ of rated torque, written at start; the drive clamps to it.
    #[serde(default = "d_max_torque")]
    pub max_torque_permille: u16,
    /// What each state component is, in the plant's state order (DC motor: velocity, position).
    pub state: Vec<StateSource>,
}

/// `[[canopen.tpdo]]` / `[[canopen.rpdo]]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PdoSpec {
    /// PDO number 1..=4.
    pub num: u8,
    /// COB-ID; default from the pre-defined connection set (0x180/0x200 + 0x100 (num−1) + node).
    #[serde(default)]
    pub cob_id: Option<u16>,
    /// Transmission type: TPDO 1..=240 (every n-th SYNC, default 1); RPDO 255
    /// (apply on arrival, default) or 0..=240 (apply at the next SYNC: adds up to one period).
    #[serde(default)]
    pub transmission: Option<u8>,
    /// Mapped objects by name (see [`object_by_name`]) or `"0xIIII:SS:BITS"`.
    pub map: Vec<String>,
}

/// `[canopen.emulator]`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmulatorSection {
    /// Initial plant state (default zeros).
    #[serde(default)]
    pub x0: Option<Vec<f64>>,
    /// Fault (EMCY 0x8100) when Operation enabled and no SYNC for this long; 0 = off.
    #[serde(default = "d_fault_timeout")]
    pub sync_timeout_ms: u32,
    /// Fault (EMCY 0x8250) when Operation enabled and no RPDO for this long; 0 = off.
    #[serde(default = "d_fault_timeout")]
    pub rpdo_timeout_ms: u32,
    /// Heartbeat at power-on (0x1017) before a master changes it.
    #[serde(default = "d_hb")]
    pub heartbeat_ms: u16,
    #[serde(default = "d_vendor")]
    pub vendor_id: u32,
    #[serde(default = "d_product")]
    pub product_code: u32,
    #[serde(default = "d_revision")]
    pub revision: u32,
    #[serde(default)]
    pub serial: u32,
    #[serde(default = "d_name")]
    pub device_name: String,
}

impl Default for EmulatorSection {
    fn default() -> Self {
        EmulatorSection {
            x0: None,
            sync_timeout_ms: d_fault_timeout(),
            rpdo_timeout_ms: d_fault_timeout(),
            heartbeat_ms: d_hb(),
            vendor_id: d_vendor(),
            product_code: d_product(),
            revision: d_revision(),
            serial: 0,
            device_name: d_name(),
        }
    }
}

/// `[loop]`: the plant and law, same keys as the simulator's LoopConfig where they overlap.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoopSection {
    /// Sampling period = SYNC period, seconds.
    pub h: f64,
    pub plant: PlantSpec,
    #[serde(default)]
    pub design: DesignSection,
    pub law: LawSpec,
    /// Set-point of the state (SI); the law sees x − reference. Default zeros.
    #[serde(default)]
    pub reference: Option<Vec<f64>>,
    /// Controller→actuator delay given to the law (its predictor), seconds.
    #[serde(default)]
    pub tau_ca: f64,
    /// Feed-forward input added to the law's u (the reference's steady-state input), plant units.
    #[serde(default)]
    pub u_ff: f64,
    /// The state's physical range ±`x_max[i]` (the loop config's `limits.x_max`,
    /// default 1e6 each): a multirate master rejects a position beyond it.
    #[serde(default)]
    pub x_max: Option<Vec<f64>>,
}

/// `[loop.design]`: the simulator's `[design]` (Cs given, or `method`, `q`, `r`).
pub type DesignSection = crate::config::Design;

fn d_iface() -> String {
    "vcan0".into()
}
fn d_mode() -> ModeName {
    ModeName::Cst
}
fn d_hb() -> u16 {
    100
}
fn d_hb_timeout() -> u32 {
    350
}
fn d_true() -> bool {
    true
}
fn d_sdo_timeout() -> u32 {
    500
}
fn d_tpdo_periods() -> u32 {
    3
}
fn d_enable_timeout() -> u32 {
    3000
}
fn d_resets() -> u32 {
    3
}
fn d_kv() -> f64 {
    50.0
}
fn d_kp() -> f64 {
    20.0
}
fn d_max_torque() -> u16 {
    1000
}
fn d_fault_timeout() -> u32 {
    200
}
fn d_vendor() -> u32 {
    0x0000_0D5C
}
fn d_product() -> u32 {
    0x0000_0402
}
fn d_revision() -> u32 {
    0x0001_0000
}
fn d_name() -> String {
    "dsmc emulated CiA 402 drive".into()
}
fn d_tpdos() -> Vec<PdoSpec> {
    vec![
        PdoSpec {
            num: 1,
            cob_id: None,
            transmission: None,
            map: vec!["statusword".into(), "position-actual".into()],
        },
        PdoSpec {
            num: 2,
            cob_id: None,
            transmission: None,
            map: vec!["velocity-actual".into(), "torque-actual".into()],
        },
    ]
}

/// Mappable CiA 402 objects by name: (name, index, sub, bits).
pub const OBJECTS: [(&str, u16, u8, u8); 12] = [
    ("controlword", obj::CONTROLWORD, 0, 16),
    ("statusword", obj::STATUSWORD, 0, 16),
    ("modes-of-operation", obj::MODES_OF_OPERATION, 0, 8),
    ("modes-display", obj::MODES_DISPLAY, 0, 8),
    ("position-actual", obj::POSITION_ACTUAL, 0, 32),
    ("velocity-actual", obj::VELOCITY_ACTUAL, 0, 32),
    ("target-torque", obj::TARGET_TORQUE, 0, 16),
    ("max-torque", obj::MAX_TORQUE, 0, 16),
    ("torque-actual", obj::TORQUE_ACTUAL, 0, 16),
    ("target-velocity", obj::TARGET_VELOCITY, 0, 32),
    ("target-position", obj::TARGET_POSITION, 0, 32),
    ("error-code", obj::ERROR_CODE, 0, 16),
];

/// Resolve a mapping name (`statusword`, …) or `0xIIII:SS:BITS`.
pub fn object_by_name(name: &str) -> Option<MapEntry> {
    if let Some((_, i, s, b)) = OBJECTS.iter().find(|(n, ..)| *n == name) {
        return Some(MapEntry::new(*i, *s, *b));
    }
    let mut it = name.trim_start_matches("0x").split(':');
    let index = u16::from_str_radix(it.next()?, 16).ok()?;
    let sub = u8::from_str_radix(it.next()?, 16).ok()?;
    let bits: u8 = it.next()?.parse().ok()?;
    if it.next().is_some() {
        return None;
    }
    Some(MapEntry::new(index, sub, bits))
}

/// A PDO with everything resolved.
#[derive(Clone, Debug, PartialEq)]
pub struct PdoConfig {
    pub num: u8,
    pub cob_id: u16,
    pub transmission: u8,
    pub map: PdoMap,
}

impl CanopenFile {
    /// Read, parse and validate a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = format!("{}: ", path.display());
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: file.clone(),
            key: String::new(),
            msg: format!("cannot read: {e}"),
        })?;
        Self::parse(&text).map_err(|mut e| {
            e.file = file;
            e
        })
    }

    /// Parse and validate TOML text.
    pub fn parse(text: &str) -> Result<Self, ConfigError> {
        let f: CanopenFile = toml::from_str(text).map_err(|e| {
            let line = e
                .span()
                .map(|s| text[..s.start.min(text.len())].lines().count().max(1));
            let at = line.map_or(String::new(), |l| format!(" (line {l})"));
            err("toml", format!("{}{at}", e.message()))
        })?;
        f.validate()?;
        Ok(f)
    }

    /// Resolved TPDOs (drive → master).
    pub fn tpdos(&self) -> Result<Vec<PdoConfig>, ConfigError> {
        self.pdos(&self.canopen.tpdo, "tpdo", true)
    }

    /// Resolved RPDOs (master → drive); default RPDO 1 = controlword + the mode's target.
    pub fn rpdos(&self) -> Result<Vec<PdoConfig>, ConfigError> {
        if self.canopen.rpdo.is_empty() {
            let target = self.canopen.mode.target_object();
            let d = [PdoSpec {
                num: 1,
                cob_id: None,
                transmission: None,
                map: vec!["controlword".into(), target.into()],
            }];
            return self.pdos(&d, "rpdo", false);
        }
        self.pdos(&self.canopen.rpdo, "rpdo", false)
    }

    /// Take the plant, h, design, law, reference and x0 from the project's
    /// `LoopConfig` (the simulator's file) instead of `[loop]`. Only constant
    /// set-points are supported: reference `none` or `step` (applied from the
    /// start; its `at` is ignored), turned into the state set-point
    /// x_ref · value and the feed-forward u_ref · value of the simulator's design.
    pub fn use_loop_config(&mut self, lc: &LoopConfig) -> Result<(), ConfigError> {
        let design =
            crate::closedloop::Design::new(lc).map_err(|e| err("loop", format!("{e:#}")))?;
        let n = design.plant.n();
        let (reference, u_ff) = match &lc.reference {
            Reference::None => (None, 0.0),
            Reference::Step { value, .. } => (
                Some(design.x_ref[..n].iter().map(|x| x * value).collect()),
                design.u_ref * value,
            ),
            other => {
                return Err(err(
                    "reference.kind",
                    format!(
                        "{other:?}: the CANopen mode supports only `none` and `step` (a constant set-point)"
                    ),
                ));
            }
        };
        if self.canopen.emulator.x0.is_none() && lc.plant.x0.len() == n {
            self.canopen.emulator.x0 = Some(lc.plant.x0.clone());
        }
        self.loop_ = Some(LoopSection {
            h: lc.timing.h,
            plant: lc.plant.spec(),
            design: lc.design.clone(),
            law: lc.law.clone(),
            reference,
            tau_ca: 0.0,
            u_ff,
            x_max: lc.limits.x_max.clone(),
        });
        self.validate()
    }

    /// The `[loop]` section, required by the master and the emulator.
    pub fn loop_section(&self) -> Result<&LoopSection, ConfigError> {
        self.loop_.as_ref().ok_or_else(|| {
            err(
                "loop",
                "missing: the plant, h and law are needed (add a [loop] section)",
            )
        })
    }

    /// Cs: given, or from LQR on the model the law controls.
    pub fn sliding_gain(&self, plant: &StateSpace) -> Result<RowDVector<f64>, ConfigError> {
        let l = self.loop_section()?;
        let n = plant.n();
        if let Some(cs) = &l.design.cs {
            if cs.len() != n || cs.iter().any(|v| !v.is_finite()) {
                return Err(err("loop.design.cs", format!("must be {n} finite numbers")));
            }
            return Ok(RowDVector::from_row_slice(cs));
        }
        let q = match &l.design.q {
            None => q_diag(&vec![1.0; n]),
            Some(w) => {
                let rows = w.to_rows();
                if rows.len() != n
                    || rows
                        .iter()
                        .any(|r| r.len() != n || r.iter().any(|v| !v.is_finite()))
                {
                    return Err(err(
                        "loop.design.q",
                        format!(
                            "must be the diagonal ({n} numbers) or {n}x{n} rows of finite numbers"
                        ),
                    ));
                }
                nalgebra::DMatrix::from_fn(n, n, |i, j| rows[i][j])
            }
        };
        if !(l.design.r.is_finite() && l.design.r > 0.0) {
            return Err(err("loop.design.r", format!("{} must be > 0", l.design.r)));
        }
        let model = self.controlled_model(plant);
        sliding_gain(
            &model,
            l.h,
            &q,
            l.design.r,
            l.design.method.unwrap_or(GainMethod::Dlqr),
        )
        .map_err(|e| err("loop.design", e.to_string()))
    }

    /// The model from the law's u to the state: the plant in CST (u = motor
    /// input), the plant with the drive's velocity loop closed in CSV
    /// (u = velocity set-point in rad/s), and with the position loop cascaded
    /// on it in CSP (u = position set-point in rad).
    pub fn controlled_model(&self, plant: &StateSpace) -> StateSpace {
        let c = &self.canopen;
        let at = |src| c.scaling.state.iter().position(|s| *s == src).unwrap_or(0);
        match c.mode {
            ModeName::Cst => plant.clone(),
            ModeName::Csv => {
                velocity_loop_model(plant, at(StateSource::Velocity), c.velocity_loop_gain)
            }
            ModeName::Csp => position_loop_model(
                plant,
                at(StateSource::Position),
                at(StateSource::Velocity),
                c.position_loop_gain,
                c.velocity_loop_gain,
            ),
        }
    }
}

/// Plant with u = k_v (k_p (θ_ref − x\[pos\]) − x\[vel\]) (position loop on the velocity
/// loop): A' = A − k_v B (e_velᵀ + k_p e_posᵀ), B' = k_v k_p B (input θ_ref).
pub fn position_loop_model(
    plant: &StateSpace,
    pos: usize,
    vel: usize,
    kp: f64,
    kv: f64,
) -> StateSpace {
    let mut a = plant.a.clone();
    for i in 0..plant.n() {
        a[(i, vel)] -= kv * plant.b[i];
        a[(i, pos)] -= kv * kp * plant.b[i];
    }
    StateSpace {
        a,
        b: &plant.b * (kv * kp),
        c: plant.c.clone(),
        d: plant.d.clone(),
    }
}

/// Plant with u = k (ω_ref − x\[vel\]): A' = A − k B e_velᵀ, B' = k B (input ω_ref).
pub fn velocity_loop_model(plant: &StateSpace, vel: usize, k: f64) -> StateSpace {
    let mut a = plant.a.clone();
    for i in 0..plant.n() {
        a[(i, vel)] -= k * plant.b[i];
    }
    StateSpace {
        a,
        b: &plant.b * k,
        c: plant.c.clone(),
        d: plant.d.clone(),
    }
}
