//! Daemon-only sections of [`LoopConfig`](super::LoopConfig): `[can]`,
//! `[controller]`, `[plant_daemon]`, `[gateway]`. The simulator ignores them.
//! (Created by the sim helper; owned and extended by the daemon helpers.)

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::can::auth::{AuthError, Authenticator, KEY_LEN, Key};

use super::error::ConfigError;
use super::specs::LinkSpec;

pub use super::limits::{DEFAULT_U_MAX, DEFAULT_X_MAX, Limits};

/// Highest standard (11-bit) CAN identifier.
pub const MAX_STD_ID: u32 = 0x7FF;
/// Highest extended (29-bit) CAN identifier.
pub const MAX_EXT_ID: u32 = 0x1FFF_FFFF;
/// Number of consecutive IDs a loop reserves from `can.base_id`.
pub const LOOP_ID_BLOCK: u32 = 0x20;

/// `[can]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Can {
    /// Interface name, e.g. `vcan0`.
    #[serde(default = "default_iface")]
    pub interface: String,
    /// First CAN ID of this loop's block of [`LOOP_ID_BLOCK`] IDs.
    #[serde(default = "default_base_id")]
    pub base_id: u32,
    /// CAN FD frames.
    #[serde(default)]
    pub fd: bool,
    /// candump-format log file (none = no log).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log: Option<String>,
    /// Seconds between heartbeat status frames (> 0); a status frame is also
    /// sent at once whenever a daemon's state changes.
    #[serde(default = "default_heartbeat")]
    pub heartbeat: f64,
    /// Key file of the authenticated mode (none = off): COMMAND and SENSOR_FD
    /// frames are CAN FD frames with a truncated MAC and a freshness value
    /// ([`crate::can::auth`]). Relative to the config file's directory; needs `fd`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub auth_key: Option<String>,
    /// Freshness window of authenticated frames, seconds: a command or sample
    /// is accepted only if its freshness (sender's clock) is within ± this of
    /// the receiver's clock. 1 µs ..= 60 s.
    #[serde(default = "default_auth_window")]
    pub auth_window: f64,
    /// Kernel TX timestamps of every command and sensor frame this daemon
    /// sends (`SOF_TIMESTAMPING_TX_SOFTWARE`, from the error queue): the stop
    /// summary gets write → TX and RX/sample → TX percentiles, clock named.
    /// Off by default: two error-queue reads per frame.
    #[serde(default)]
    pub tx_stamps: bool,
}

fn default_auth_window() -> f64 {
    crate::can::auth::DEFAULT_WINDOW_US as f64 * 1e-6
}

fn default_heartbeat() -> f64 {
    0.1
}

fn default_iface() -> String {
    "vcan0".into()
}
fn default_base_id() -> u32 {
    0x100
}

impl Default for Can {
    fn default() -> Self {
        Can {
            interface: default_iface(),
            base_id: default_base_id(),
            fd: false,
            log: None,
            heartbeat: default_heartbeat(),
            auth_key: None,
            auth_window: default_auth_window(),
            tx_stamps: false,
        }
    }
}

/// Where the controller gets τsc from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DelaySource {
    /// Kernel RX timestamp minus the sample time carried in the frame.
    #[default]
    Timestamp,
    /// The gateway's delay-report frame.
    GatewayReport,
    /// Arrival time relative to the SYNC frame.
    Sync,
}

/// Command sent when the loop is broken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SafeCommand {
    #[default]
    Zero,
    Hold,
}

/// `[controller]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Controller {
    #[serde(default)]
    pub delay_source: DelaySource,
    /// Periods without a valid sample before the fail-safe (≥ 1).
    #[serde(default = "two")]
    pub failsafe_periods: u32,
    #[serde(default)]
    pub safe_command: SafeCommand,
    /// Also compute on a local timer, not only on sensor frames.
    #[serde(default)]
    pub time_triggered: bool,
    /// Per-period CSV log path (`--log-csv` overrides; none = no log).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_csv: Option<String>,
    /// Send a SYNC frame every h (the controller is the sample trigger; the
    /// plant then samples on SYNC when `plant_daemon.sample_on_sync`).
    #[serde(default)]
    pub sync_producer: bool,
    /// Sensor-packet sequence window (1 ..= 128): how far back a late packet is
    /// still recognised as late rather than stale.
    #[serde(default = "default_window")]
    pub seq_window: u8,
    /// Largest step of the sample counter accepted as new (AUTOSAR E2E
    /// MaxDeltaCounter), 1 ..= 127; a larger jump is an error. None: derived,
    /// `failsafe_periods` + 1 (a longer silence puts the controller in
    /// fail-safe first, which forgets the counter).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_delta_counter: Option<u8>,
    /// Consecutive implausible sensor packets (counter jump, counter/stamp
    /// disagreement, state out of bounds or out of the physics envelope) with
    /// no plausible one between that put the controller in fail-safe, 1 ..= 1000.
    #[serde(default = "default_implausible_failsafe")]
    pub implausible_failsafe: u32,
    /// Relative margin on the physics envelope of a state change between two
    /// samples (|x(k+m) − Φᵐx(k)| bounded with the input and disturbance
    /// limits), ≥ 0 and ≤ 1e6; a large value turns the check off in practice
    /// (model mismatch on a real plant).
    #[serde(default = "default_jump_margin")]
    pub state_jump_margin: f64,
}

fn default_implausible_failsafe() -> u32 {
    3
}

fn default_jump_margin() -> f64 {
    0.25
}

impl Controller {
    /// `max_delta_counter`, or its derived default.
    pub fn max_delta(&self) -> u8 {
        self.max_delta_counter
            .unwrap_or_else(|| derived_max_delta(self.failsafe_periods))
    }
}

/// Counter step a silence of `periods` (after which the receiver forgets the
/// counter) can produce, plus one, clamped to the counter's half range.
fn derived_max_delta(periods: u32) -> u8 {
    periods
        .saturating_add(1)
        .min(u32::from(crate::can::MAX_DELTA_LIMIT)) as u8
}

fn default_window() -> u8 {
    64
}

fn two() -> u32 {
    2
}

impl Default for Controller {
    fn default() -> Self {
        Controller {
            delay_source: DelaySource::Timestamp,
            failsafe_periods: 2,
            safe_command: SafeCommand::Zero,
            time_triggered: false,
            log_csv: None,
            sync_producer: false,
            seq_window: default_window(),
            max_delta_counter: None,
            implausible_failsafe: default_implausible_failsafe(),
            state_jump_margin: default_jump_margin(),
        }
    }
}

/// `[plant_daemon]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantDaemon {
    /// Trace CSV path (columns of `closedloop::trace`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace: Option<String>,
    /// Periods without a command before the actuator applies `safe_input` (≥ 1);
    /// until then it holds the last input.
    #[serde(default = "default_hold")]
    pub hold_timeout_periods: u32,
    /// Input applied after the hold timeout (finite).
    #[serde(default)]
    pub safe_input: f64,
    /// Where the actuator gets τca for α′: `timestamp` (command TX stamp vs
    /// kernel RX time) or `gateway-report` (latest gateway delay report for
    /// command frames). `sync` is not meaningful here and is rejected.
    #[serde(default)]
    pub delay_source: DelaySource,
    /// Sample on each received SYNC frame (sequence = SYNC counter) instead of
    /// the local timer.
    #[serde(default)]
    pub sample_on_sync: bool,
    /// Largest step of the command (and SYNC) counter accepted as new (AUTOSAR
    /// E2E MaxDeltaCounter), 1 ..= 127. None: derived, `hold_timeout_periods`
    /// + 1 (a longer silence puts the actuator in its safe state first).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_delta_counter: Option<u8>,
    /// A command may refer (`sample_ref`) to the newest sample taken or to one
    /// up to this many periods older, 0 ..= 14 (the 4-bit reference: at least
    /// one value must stay invalid); others are for a sample not taken yet or
    /// too old, and are rejected. None: derived, `hold_timeout_periods` (at
    /// most 14): a command older than the hold timeout comes after the
    /// actuator stopped waiting for it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_sample_lag: Option<u8>,
    /// Consecutive implausible commands (counter jump, wrong sample, |u| over
    /// `limits.u_max`, implausible SYNC) with no plausible one between that
    /// put the actuator in its safe state, 1 ..= 1000.
    #[serde(default = "default_implausible_failsafe")]
    pub implausible_failsafe: u32,
}

impl PlantDaemon {
    /// `max_delta_counter`, or its derived default.
    pub fn max_delta(&self) -> u8 {
        self.max_delta_counter
            .unwrap_or_else(|| derived_max_delta(self.hold_timeout_periods))
    }
    /// `max_sample_lag`, or its derived default.
    pub fn sample_lag(&self) -> u8 {
        self.max_sample_lag.unwrap_or_else(|| {
            self.hold_timeout_periods
                .min(u32::from(crate::can::MAX_SAMPLE_LAG)) as u8
        })
    }
}

fn default_hold() -> u32 {
    5
}

impl Default for PlantDaemon {
    fn default() -> Self {
        PlantDaemon {
            trace: None,
            hold_timeout_periods: default_hold(),
            safe_input: 0.0,
            delay_source: DelaySource::Timestamp,
            sample_on_sync: false,
            max_delta_counter: None,
            max_sample_lag: None,
            implausible_failsafe: default_implausible_failsafe(),
        }
    }
}

/// Which way a gateway rule applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Direction {
    /// Interface a → b.
    AToB,
    /// Interface b → a.
    BToA,
    Both,
}

/// One `[[gateway.rules]]` entry: frames with `id & mask == rule.id & mask`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatewayRule {
    pub id: u32,
    #[serde(default = "full_mask")]
    pub mask: u32,
    pub direction: Direction,
    #[serde(default)]
    pub link: LinkSpec,
}

fn full_mask() -> u32 {
    MAX_EXT_ID
}

/// `[gateway]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gateway {
    #[serde(default = "default_a")]
    pub a: String,
    #[serde(default = "default_b")]
    pub b: String,
    #[serde(default = "yes")]
    pub fifo_per_id: bool,
    #[serde(default = "yes")]
    pub report_delays: bool,
    /// Per-ID rules; the first match wins. Frames matching none use
    /// `network.sc` (a → b) / `network.ca` (b → a).
    #[serde(default)]
    pub rules: Vec<GatewayRule>,
    /// Loss (and delay) decided per frame, or once per sensor/command sample
    /// (all packets with the same sequence counter share the decision).
    #[serde(default)]
    pub granularity: Granularity,
    /// Where delay reports go: the egress interface of the frame they
    /// describe (where its receiver is), or both interfaces.
    #[serde(default)]
    pub report_on: ReportOn,
    /// Heartbeat (status frame) period in seconds on both interfaces; 0 = off.
    #[serde(default = "default_status_period")]
    pub status_period: f64,
    /// Frames the release queue of one direction holds (overflow = counted drop).
    #[serde(default = "default_queue_capacity")]
    pub queue_capacity: usize,
    /// A frame sent later than its scheduled release by more than this (s) counts as late.
    #[serde(default = "default_late_threshold")]
    pub late_threshold: f64,
}

/// Granularity of the gateway's loss/delay decisions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Granularity {
    /// One loss draw and one delay draw per frame.
    #[default]
    Frame,
    /// One draw per sample: packets of one sensor sample (or one command)
    /// with the same sequence counter are dropped or delayed together.
    Sample,
}

/// Interfaces that carry the gateway's delay reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReportOn {
    /// The egress interface of the reported frame (its receiver's side).
    #[default]
    Egress,
    /// Both interfaces.
    Both,
}

fn default_status_period() -> f64 {
    0.5
}
fn default_queue_capacity() -> usize {
    4096
}
fn default_late_threshold() -> f64 {
    0.001
}

fn default_a() -> String {
    "vcan0".into()
}
fn default_b() -> String {
    "vcan1".into()
}
fn yes() -> bool {
    true
}

impl Default for Gateway {
    fn default() -> Self {
        Gateway {
            a: default_a(),
            b: default_b(),
            fifo_per_id: true,
            report_delays: true,
            rules: Vec::new(),
            granularity: Granularity::Frame,
            report_on: ReportOn::Egress,
            status_period: default_status_period(),
            queue_capacity: default_queue_capacity(),
            late_threshold: default_late_threshold(),
        }
    }
}

/// Checks of the daemon sections (key paths relative to the top level).
pub fn validate(
    can: &Can,
    ctl: &Controller,
    pd: &PlantDaemon,
    gw: &Gateway,
) -> Result<(), ConfigError> {
    // The daemons use 11-bit identifiers (IdMap::new), classic or FD alike.
    let max = MAX_STD_ID;
    check_ifname("can.interface", &can.interface)?;
    check_ifname("gateway.a", &gw.a)?;
    check_ifname("gateway.b", &gw.b)?;
    if can.base_id > max.saturating_sub(LOOP_ID_BLOCK - 1) {
        return Err(ConfigError::range(
            "can.base_id",
            format!("{:#x}", can.base_id),
            format!(
                "0 ..= {:#x} (the loop uses {} IDs from base_id)",
                max - (LOOP_ID_BLOCK - 1),
                LOOP_ID_BLOCK
            ),
        ));
    }
    if !(can.heartbeat.is_finite() && can.heartbeat > 0.0 && can.heartbeat <= 60.0) {
        return Err(ConfigError::range(
            "can.heartbeat",
            can.heartbeat,
            "> 0 and <= 60 (seconds)",
        ));
    }
    can.auth_window_us()?;
    if let Some(k) = &can.auth_key {
        if k.is_empty() {
            return Err(ConfigError::range(
                "can.auth_key",
                "\"\"",
                "a key file path (or remove can.auth_key to turn authentication off)",
            ));
        }
        if !can.fd {
            return Err(ConfigError::invalid(
                "can.auth_key",
                format!(
                    "{k:?} needs can.fd = true: authenticated COMMAND frames are 20-byte CAN FD frames \
                        (classic CAN has no room for the MAC)"
                ),
            ));
        }
    }
    if !can.base_id.is_multiple_of(LOOP_ID_BLOCK) {
        return Err(ConfigError::range(
            "can.base_id",
            format!("{:#x}", can.base_id),
            format!("a multiple of {LOOP_ID_BLOCK:#x}"),
        ));
    }
    if ctl.failsafe_periods == 0 || ctl.failsafe_periods > 1000 {
        return Err(ConfigError::range(
            "controller.failsafe_periods",
            ctl.failsafe_periods,
            "1 ..= 1000",
        ));
    }
    if ctl.seq_window == 0 || ctl.seq_window > 128 {
        return Err(ConfigError::range(
            "controller.seq_window",
            ctl.seq_window,
            "1 ..= 128",
        ));
    }
    let max_delta = u32::from(crate::can::MAX_DELTA_LIMIT);
    for (key, v) in [
        ("controller.max_delta_counter", ctl.max_delta_counter),
        ("plant_daemon.max_delta_counter", pd.max_delta_counter),
    ] {
        if let Some(v) = v
            && (v == 0 || u32::from(v) > max_delta)
        {
            return Err(ConfigError::range(key, v, format!("1 ..= {max_delta}")));
        }
    }
    for (key, v) in [
        ("controller.implausible_failsafe", ctl.implausible_failsafe),
        ("plant_daemon.implausible_failsafe", pd.implausible_failsafe),
    ] {
        if v == 0 || v > 1000 {
            return Err(ConfigError::range(key, v, "1 ..= 1000"));
        }
    }
    if !(ctl.state_jump_margin.is_finite() && (0.0..=1e6).contains(&ctl.state_jump_margin)) {
        return Err(ConfigError::range(
            "controller.state_jump_margin",
            ctl.state_jump_margin,
            "in [0, 1e6] (relative)",
        ));
    }
    if let Some(lag) = pd.max_sample_lag
        && lag > crate::can::MAX_SAMPLE_LAG
    {
        return Err(ConfigError::range(
            "plant_daemon.max_sample_lag",
            lag,
            format!(
                "0 ..= {} (sample_ref has 4 bits: one value at least must stay invalid)",
                crate::can::MAX_SAMPLE_LAG
            ),
        ));
    }
    if pd.hold_timeout_periods == 0 || pd.hold_timeout_periods > 100_000 {
        return Err(ConfigError::range(
            "plant_daemon.hold_timeout_periods",
            pd.hold_timeout_periods,
            "1 ..= 100000",
        ));
    }
    if !pd.safe_input.is_finite() {
        return Err(ConfigError::range(
            "plant_daemon.safe_input",
            pd.safe_input,
            "finite",
        ));
    }
    if pd.delay_source == DelaySource::Sync {
        return Err(ConfigError::range(
            "plant_daemon.delay_source",
            "\"sync\"",
            "\"timestamp\" or \"gateway-report\"",
        ));
    }
    if gw.a == gw.b {
        return Err(ConfigError::invalid(
            "gateway.b",
            format!("must differ from gateway.a (both are {:?})", gw.a),
        ));
    }
    if !(gw.status_period.is_finite() && (0.0..=3600.0).contains(&gw.status_period)) {
        return Err(ConfigError::range(
            "gateway.status_period",
            gw.status_period,
            "0 (off) ..= 3600 (seconds)",
        ));
    }
    if gw.queue_capacity == 0 || gw.queue_capacity > 1 << 20 {
        return Err(ConfigError::range(
            "gateway.queue_capacity",
            gw.queue_capacity,
            "1 ..= 1048576 frames",
        ));
    }
    if !(gw.late_threshold.is_finite() && gw.late_threshold > 0.0 && gw.late_threshold <= 10.0) {
        return Err(ConfigError::range(
            "gateway.late_threshold",
            gw.late_threshold,
            "> 0 and <= 10 (seconds)",
        ));
    }
    for (i, r) in gw.rules.iter().enumerate() {
        if r.id > MAX_EXT_ID {
            return Err(ConfigError::range(
                format!("gateway.rules[{i}].id"),
                format!("{:#x}", r.id),
                format!("0 ..= {MAX_EXT_ID:#x}"),
            ));
        }
        if r.mask > MAX_EXT_ID || r.mask == 0 {
            return Err(ConfigError::range(
                format!("gateway.rules[{i}].mask"),
                format!("{:#x}", r.mask),
                format!("1 ..= {MAX_EXT_ID:#x}"),
            ));
        }
        for (j, o) in gw.rules.iter().enumerate().take(i) {
            if o.id & o.mask == r.id & r.mask
                && o.mask == r.mask
                && dir_overlap(o.direction, r.direction)
            {
                return Err(ConfigError::invalid(
                    format!("gateway.rules[{i}].id"),
                    format!(
                        "{:#x}/{:#x} collides with gateway.rules[{j}] (same id, mask and direction; it would \
                            never match)",
                        r.id, r.mask
                    ),
                ));
            }
        }
    }
    Ok(())
}

impl Can {
    /// `auth_window` in µs, range-checked (1 µs ..= [`MAX_WINDOW_US`](crate::can::auth::MAX_WINDOW_US)).
    pub fn auth_window_us(&self) -> Result<u64, ConfigError> {
        let w = self.auth_window;
        let max = crate::can::auth::MAX_WINDOW_US;
        let us = w * 1e6;
        if !(us.is_finite() && us.round() >= 1.0 && us.round() <= max as f64) {
            return Err(ConfigError::range(
                "can.auth_window",
                w,
                format!("in [1e-6, {}] (seconds)", max / 1_000_000),
            ));
        }
        Ok(us.round() as u64)
    }

    /// The key file, resolved against `base` (the config file's directory) when relative.
    pub fn auth_key_path(&self, base: Option<&Path>) -> Option<PathBuf> {
        let k = Path::new(self.auth_key.as_deref()?);
        Some(match base {
            Some(b) if k.is_relative() => b.join(k),
            _ => k.to_path_buf(),
        })
    }

    /// Load the key (existence, regular file, owner, no group/other
    /// permission bits, 64 hex digits or 32 raw bytes) and build the
    /// authenticator; `None` when `auth_key` is absent. The error names
    /// `can.auth_key`, its value and what is allowed; it never shows the key.
    pub fn authenticator(&self, base: Option<&Path>) -> Result<Option<Authenticator>, ConfigError> {
        let (Some(value), Some(path)) = (self.auth_key.as_deref(), self.auth_key_path(base)) else {
            return Ok(None);
        };
        let window = self.auth_window_us()?;
        let bad = |e: AuthError| {
            let shown = if Path::new(value) == path {
                format!("{value:?}")
            } else {
                format!("{value:?} ({})", path.display())
            };
            ConfigError::invalid(
                "can.auth_key",
                format!(
                    "{shown}: {e}; allowed: a regular file owned by this user or root, mode 0600 or 0400 (no \
                        group/other bits), holding {} hex digits or {} raw bytes; docs/config.md shows how \
                            to make one",
                    2 * KEY_LEN,
                    KEY_LEN
                ),
            )
        };
        let key = Key::load(&path).map_err(bad)?;
        Authenticator::with_window(&key, window)
            .map(Some)
            .map_err(|e| ConfigError::range("can.auth_window", self.auth_window, e.to_string()))
    }
}

/// A Linux interface name: 1..=15 bytes (IFNAMSIZ - 1), no '/', ':' or
/// whitespace, not "." or ".." (what `ip link` accepts). (Added by robust.)
fn check_ifname(key: &str, name: &str) -> Result<(), ConfigError> {
    let ok = !name.is_empty()
        && name.len() <= 15
        && name != "."
        && name != ".."
        && !name
            .chars()
            .any(|c| c == '/' || c == ':' || c.is_whitespace() || c.is_control());
    if ok {
        return Ok(());
    }
    Err(ConfigError::range(
        key,
        format!("{name:?}"),
        "a Linux interface name: 1 ..= 15 bytes, no '/', ':' or whitespace",
    ))
}

fn dir_overlap(a: Direction, b: Direction) -> bool {
    a == b || a == Direction::Both || b == Direction::Both
}
