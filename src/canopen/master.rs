//! The cyclic part of the CANopen master, pure: per SYNC it collects the
//! drive's TPDOs, turns them into the SI state (scaling from config), runs the
//! DSMC law, walks the CiA 402 state machine through the controlword and
//! produces the RPDOs. The daemon ([`crate::daemon::canopen`]) feeds it the
//! master's own SYNC (received back with its kernel timestamp) and the TPDOs
//! (kernel RX timestamps), so every time here is on the master's clock.
//!
//! Delay measured per period: τ_sc = (RX time of the last TPDO of the period)
//! − (SYNC transmit time). It includes the SYNC's transit to the drive, the
//! drive's processing (sampling → TPDO queued), and the TPDOs' transit
//! (bus arbitration, any gateway), i.e. everything between the master's SYNC
//! and the state being available to the law; not included: the master's own
//! compute time before its RPDO goes out.

use super::CoFrame;
use super::cia402::{self, Goal, State, Statusword, decode_statusword, obj};
use super::config::{CanopenFile, ConfigError, ModeName, PdoConfig, StateSource};
use super::multirate::OutputFeed;
use super::pdo::{MapEntry, le_value};
pub use super::setup::{ConfigWrite, configuration_writes, law_from_config};
use crate::can::StampClock;
use crate::control::law::{Law, LawOutput, Observation};

/// Objects whose value is signed (for unpacking TPDOs into the mirror).
pub fn is_signed(index: u16) -> bool {
    matches!(
        index,
        obj::POSITION_ACTUAL
            | obj::TARGET_POSITION
            | obj::VELOCITY_ACTUAL
            | obj::TARGET_TORQUE
            | obj::TORQUE_ACTUAL
            | obj::TARGET_VELOCITY
            | obj::MODES_OF_OPERATION
            | obj::MODES_DISPLAY
    )
}

/// One control period, for logs and traces.
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub k: u64,
    /// SYNC transmit time (kernel stamp of its loop-back), CLOCK_REALTIME ns.
    pub t_sync_ns: i64,
    /// RX time of the period's last TPDO.
    pub t_rx_ns: i64,
    /// τ_sc = t_rx − t_sync, seconds.
    pub tau_sc: f64,
    /// The clock τ_sc was measured on: the adapter's hardware clock when both
    /// the SYNC's echo and the TPDO carried hardware stamps, else the kernel's.
    pub tau_clock: StampClock,
    pub statusword: u16,
    pub state: Option<State>,
    /// State in SI units (before subtracting the reference).
    pub x: Vec<f64>,
    /// Law output when the law ran (Operation enabled).
    pub law: Option<LawOutput>,
    /// Command in the law's units actually sent (0 when not enabled or saturated by scaling).
    pub u: f64,
    pub controlword: u16,
    /// 0x6071 (‰) or 0x60FF (velocity units) sent.
    pub target: i64,
}

/// Counters.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MasterStats {
    pub syncs: u64,
    pub steps: u64,
    /// SYNC periods that ended without a complete set of TPDOs (multirate:
    /// with the periods whose start SYNC the timer skipped).
    pub incomplete: u64,
    pub tpdos: u64,
    pub rejected: u64,
    pub law_errors: u64,
    /// Fault-reset commands sent (rising edges of controlword bit 7; a drive that
    /// answers late can get two for one fault).
    pub fault_resets: u64,
    /// Times the drive entered Fault.
    pub faults: u64,
    pub failsafe_periods: u64,
    pub tau_min: f64,
    pub tau_max: f64,
    pub tau_sum: f64,
    /// Periods whose τ_sc came from hardware stamps.
    pub tau_hw: u64,
}

impl MasterStats {
    pub fn tau_mean(&self) -> f64 {
        if self.steps == 0 {
            f64::NAN
        } else {
            self.tau_sum / self.steps as f64
        }
    }
}

/// Why the master is holding the drive safe: heartbeat lost → zero command
/// and disable voltage; TPDOs missing for `tpdo_timeout_periods` → zero
/// command, controlword unchanged (the drive stays enabled, so a few lost
/// frames do not cycle its power stage).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailSafe {
    pub heartbeat_lost: bool,
    pub tpdo_lost: bool,
}

impl FailSafe {
    pub fn active(&self) -> bool {
        self.heartbeat_lost || self.tpdo_lost
    }
}

/// The master's cyclic logic.
#[derive(Debug)]
pub struct MasterCore {
    mode: ModeName,
    tpdos: Vec<PdoConfig>,
    rpdos: Vec<PdoConfig>,
    law: Box<dyn Law>,
    reference: Vec<f64>,
    tau_ca: f64,
    u_ff: f64,
    h: f64,
    sources: Vec<StateSource>,
    counts_per_rad: f64,
    /// CSP: the reference position (rad) the law's u is relative to.
    ref_position: f64,
    vel_units: f64,
    rated: f64,
    max_permille: i64,
    auto_reset: bool,
    max_resets: u32,
    tpdo_timeout: u32,
    goal: Goal,
    mirror: Vec<((u16, u8), i64)>,
    received: Vec<bool>,
    stepped: bool,
    t_sync: Option<i64>,
    t_sync_hw: Option<i64>,
    k: u64,
    prev_cw: u16,
    last_state: Option<Option<State>>,
    last_statusword: Option<u16>,
    missed: u32,
    pub failsafe: FailSafe,
    pub stats: MasterStats,
    x: Vec<f64>,
    err: Vec<f64>,
    /// `law.kind = "multirate"`: SYNC every h/Λ, the law steps on positions.
    multirate: Option<OutputFeed>,
}

/// A state change the master saw in the statusword.
#[derive(Clone, Debug, PartialEq)]
pub struct StatusChange {
    pub from: Option<State>,
    pub to: Option<State>,
    pub statusword: Statusword,
}

impl MasterCore {
    /// From a validated config and a built law.
    pub fn new(cfg: &CanopenFile, law: Box<dyn Law>) -> Result<Self, ConfigError> {
        let l = cfg.loop_section()?;
        let c = &cfg.canopen;
        let n = c.scaling.state.len();
        let tpdos = cfg.tpdos()?;
        let rpdos = cfg.rpdos()?;
        let mut mirror = Vec::new();
        for p in tpdos.iter().chain(rpdos.iter()) {
            for e in &p.map.entries {
                if !mirror.iter().any(|(k, _)| *k == (e.index, e.sub)) {
                    mirror.push(((e.index, e.sub), 0));
                }
            }
        }
        Ok(MasterCore {
            mode: c.mode,
            received: vec![false; tpdos.len()],
            tpdos,
            rpdos,
            law,
            reference: l.reference.clone().unwrap_or_else(|| vec![0.0; n]),
            tau_ca: l.tau_ca,
            u_ff: l.u_ff,
            h: l.h,
            sources: c.scaling.state.clone(),
            counts_per_rad: c.scaling.position_counts_per_rad,
            ref_position: c
                .scaling
                .state
                .iter()
                .position(|s| *s == StateSource::Position)
                .and_then(|i| l.reference.as_ref().and_then(|r| r.get(i).copied()))
                .unwrap_or(0.0),
            vel_units: c.scaling.velocity_units_per_rad_s,
            rated: c.scaling.rated_torque,
            max_permille: i64::from(c.scaling.max_torque_permille),
            auto_reset: c.auto_fault_reset,
            max_resets: c.max_fault_resets,
            tpdo_timeout: c.tpdo_timeout_periods,
            goal: Goal::Enabled,
            mirror,
            stepped: false,
            t_sync: None,
            t_sync_hw: None,
            k: 0,
            prev_cw: 0,
            last_state: None,
            last_statusword: None,
            missed: 0,
            failsafe: FailSafe::default(),
            stats: MasterStats {
                tau_min: f64::INFINITY,
                tau_max: f64::NEG_INFINITY,
                ..Default::default()
            },
            x: vec![0.0; n],
            err: vec![0.0; n],
            multirate: OutputFeed::for_config(cfg)?,
        })
    }

    pub fn set_goal(&mut self, g: Goal) {
        self.goal = g;
    }
    pub fn goal(&self) -> Goal {
        self.goal
    }
    /// Last decoded drive state (`None` until a statusword arrived or if undefined).
    pub fn drive_state(&self) -> Option<State> {
        self.last_state.flatten()
    }
    pub fn tpdos(&self) -> &[PdoConfig] {
        &self.tpdos
    }
    pub fn rpdos(&self) -> &[PdoConfig] {
        &self.rpdos
    }
    /// The multirate part (None: state feedback).
    pub fn outputs(&mut self) -> Option<&mut OutputFeed> {
        self.multirate.as_mut()
    }
    /// The SYNC period: h, or h/Λ for the multirate law (s).
    pub fn sync_period(&self) -> f64 {
        self.sync_period_lambda().map_or(self.h, |(z, _)| z)
    }
    /// (ζ = h/Λ, Λ) of the multirate law (None: state feedback).
    pub fn sync_period_lambda(&self) -> Option<(f64, usize)> {
        self.multirate
            .as_ref()
            .map(|m| (m.sync_period(), m.lambda()))
    }
    /// More faults than `max_fault_resets` allows to reset: the drive stays in
    /// Fault and the daemon gives up.
    pub fn resets_exhausted(&self) -> bool {
        self.stats.faults > u64::from(self.max_resets)
    }

    fn get(&self, index: u16, sub: u8) -> i64 {
        self.mirror
            .iter()
            .find(|(k, _)| *k == (index, sub))
            .map_or(0, |(_, v)| *v)
    }

    fn put(&mut self, index: u16, sub: u8, v: i64) {
        if let Some(slot) = self.mirror.iter_mut().find(|(k, _)| *k == (index, sub)) {
            slot.1 = v;
        }
    }

    /// Our own SYNC came back (kernel stamp `t`): a new period starts. Returns
    /// fail-safe RPDOs when the TPDOs have been missing for too long.
    pub fn on_sync(&mut self, t: i64) -> Vec<CoFrame> {
        self.on_sync_stamped(t, None)
    }

    /// [`on_sync`](Self::on_sync) with the echo's hardware stamp (adapter clock), if any.
    pub fn on_sync_stamped(&mut self, t: i64, hw: Option<i64>) -> Vec<CoFrame> {
        self.on_sync_tick(t, hw, None)
    }

    /// [`on_sync_stamped`](Self::on_sync_stamped) for the SYNC the timer sent
    /// on its tick `tick` (skipped ticks included). Multirate: the period k
    /// and the SYNC's place j come from it (k = tick div Λ), not from
    /// counting echoes, so periods stay on the k h grid after a skip; a
    /// period whose start SYNC was skipped is incomplete. (State feedback,
    /// or None: counted.)
    pub fn on_sync_tick(&mut self, t: i64, hw: Option<i64>, tick: Option<u64>) -> Vec<CoFrame> {
        // periods with no start SYNC since the last start (multirate)
        let mut skipped = 0;
        if let Some(m) = self.multirate.as_mut() {
            let start = match tick {
                Some(n) => m.on_sync_at(n),
                None => m.on_sync(),
            };
            if !start {
                return Vec::new(); // a sub-period SYNC: only its output is collected
            }
            let k = m.period();
            if self.t_sync.is_some() {
                skipped = k.saturating_sub(self.k + 1);
            }
            self.k = k;
        } else {
            self.k += u64::from(self.t_sync.is_some());
        }
        self.t_sync_hw = hw;
        self.stats.syncs += 1 + skipped;
        if self.t_sync.is_some() && !self.stepped {
            self.stats.incomplete += 1;
            self.missed += 1;
        }
        // (like lost TPDO sets: toward the TPDO timeout's fail-safe too)
        self.stats.incomplete += skipped;
        self.missed = self
            .missed
            .saturating_add(skipped.min(u64::from(u32::MAX)) as u32);
        self.t_sync = Some(t);
        self.stepped = false;
        self.received.iter_mut().for_each(|r| *r = false);
        if self.missed >= self.tpdo_timeout {
            self.failsafe.tpdo_lost = true;
        }
        if self.failsafe.heartbeat_lost {
            // the drive is gone or restarting: zero command and disable voltage
            self.stats.failsafe_periods += 1;
            self.law.reset();
            return self.safe_frames(cia402::cw::DISABLE_VOLTAGE);
        }
        if self.failsafe.tpdo_lost {
            // no feedback: zero command, the drive stays in its state (the law restarts)
            self.stats.failsafe_periods += 1;
            self.law.reset();
            let cw = self.prev_cw;
            return self.safe_frames(cw);
        }
        Vec::new()
    }

    /// Index of the configured TPDO with this COB-ID.
    pub fn tpdo_index(&self, cob_id: u16) -> Option<usize> {
        self.tpdos.iter().position(|p| p.cob_id == cob_id)
    }

    /// A TPDO of the drive (configured index `i`) received at `t`. When it
    /// completes the period's set, the law runs: returns the step, the
    /// RPDOs to send, and the statusword change if any.
    pub fn on_tpdo(
        &mut self,
        i: usize,
        data: &[u8],
        t: i64,
    ) -> Option<(Step, Vec<CoFrame>, Option<StatusChange>)> {
        self.on_tpdo_stamped(i, data, t, None)
    }

    /// [`on_tpdo`](Self::on_tpdo) with the TPDO's hardware RX stamp, if any.
    pub fn on_tpdo_stamped(
        &mut self,
        i: usize,
        data: &[u8],
        t: i64,
        hw: Option<i64>,
    ) -> Option<(Step, Vec<CoFrame>, Option<StatusChange>)> {
        let parts = match self.tpdos.get(i)?.map.unpack(data) {
            Ok(p) => p
                .into_iter()
                .map(|(e, b)| (e, le_value(b, is_signed(e.index))))
                .collect::<Vec<(MapEntry, i64)>>(),
            Err(_) => {
                self.stats.rejected += 1;
                return None;
            }
        };
        self.stats.tpdos += 1;
        let position = parts.iter().find(|(e, _)| e.index == obj::POSITION_ACTUAL);
        if let Some(m) = self.multirate.as_mut()
            && !m.on_tpdo(position.map(|(_, v)| *v))
        {
            return None;
        }
        for (e, v) in parts {
            self.put(e.index, e.sub, v);
        }
        self.received[i] = true;
        if self.stepped || !self.received.iter().all(|r| *r) {
            return None;
        }
        let t_sync = self.t_sync?;
        self.stepped = true;
        self.missed = 0;
        self.failsafe.tpdo_lost = false;
        Some(self.step(t_sync, t, hw))
    }

    fn step(
        &mut self,
        t_sync: i64,
        t_rx: i64,
        hw_rx: Option<i64>,
    ) -> (Step, Vec<CoFrame>, Option<StatusChange>) {
        // hardware stamps of one adapter are exact wire times; never mix the clocks
        let (dt, tau_clock) = match (self.t_sync_hw, hw_rx) {
            (Some(s), Some(r)) => (r - s, StampClock::Hardware),
            _ => (t_rx - t_sync, StampClock::Kernel),
        };
        let tau = (dt as f64 * 1e-9).max(0.0);
        self.stats.tau_hw += u64::from(tau_clock == StampClock::Hardware);
        self.stats.steps += 1;
        self.stats.tau_min = self.stats.tau_min.min(tau);
        self.stats.tau_max = self.stats.tau_max.max(tau);
        self.stats.tau_sum += tau;
        let sw = self.get(obj::STATUSWORD, 0) as u16;
        let state = decode_statusword(sw);
        let change = if self.last_state != Some(state)
            || self.last_statusword.is_some_and(|p| p & 0x6F != sw & 0x6F)
        {
            let from = self.last_state.flatten();
            self.last_state = Some(state);
            if state == Some(State::Fault) && from != Some(State::Fault) {
                self.stats.faults += 1;
            }
            if state == Some(State::OperationEnabled) {
                self.law.reset();
            }
            Some(StatusChange {
                from,
                to: state,
                statusword: Statusword(sw),
            })
        } else {
            None
        };
        self.last_statusword = Some(sw);
        for (i, s) in self.sources.iter().enumerate() {
            self.x[i] = match s {
                StateSource::Position => {
                    self.get(obj::POSITION_ACTUAL, 0) as f64 / self.counts_per_rad
                }
                StateSource::Velocity => self.get(obj::VELOCITY_ACTUAL, 0) as f64 / self.vel_units,
            };
            self.err[i] = self.x[i] - self.reference[i];
        }
        let enabled = state == Some(State::OperationEnabled)
            && self.goal == Goal::Enabled
            && !self.failsafe.heartbeat_lost;
        let mut law_out = None;
        let mut u = 0.0;
        if enabled {
            let tau_sc = tau.min(15.0 * self.h);
            let (x, lost) = match self.multirate.as_mut() {
                Some(m) => m.observation(self.k),
                None => (&self.err[..], false),
            };
            let obs = Observation {
                k: self.k,
                x,
                u_prev: None,
                tau_sc,
                tau_ca: self.tau_ca,
                lost: &[lost],
            };
            match self.law.step(&obs) {
                Ok(o) => {
                    u = o.u + self.u_ff;
                    law_out = Some(o);
                }
                Err(_) => {
                    self.stats.law_errors += 1;
                    self.law.reset();
                    if let Some(m) = self.multirate.as_mut() {
                        m.restart();
                    }
                }
            }
        }
        let reset_ok = self.auto_reset && !self.resets_exhausted();
        let cw = if self.failsafe.heartbeat_lost {
            cia402::cw::DISABLE_VOLTAGE
        } else {
            cia402::controlword_toward(state, self.goal, self.prev_cw, reset_ok)
        };
        if cw & cia402::cw::FAULT_RESET != 0 {
            self.stats.fault_resets += 1;
        }
        let target = self.target_of(u, enabled);
        u = if enabled { self.u_of(target) } else { 0.0 };
        let frames = self.frames(cw, target);
        let step = Step {
            k: self.k,
            t_sync_ns: t_sync,
            t_rx_ns: t_rx,
            tau_sc: tau,
            tau_clock,
            statusword: sw,
            state,
            x: self.x.clone(),
            law: law_out,
            u,
            controlword: cw,
            target,
        };
        (step, frames, change)
    }

    /// Drive units of the command u (‰ of rated torque, velocity units, or
    /// position counts). CSP outside Operation enabled holds the actual position.
    fn target_of(&self, u: f64, enabled: bool) -> i64 {
        if self.mode == ModeName::Csp && (!enabled || !u.is_finite()) {
            return self.get(obj::POSITION_ACTUAL, 0);
        }
        if !enabled || !u.is_finite() {
            return 0;
        }
        match self.mode {
            ModeName::Cst => ((u / self.rated * 1000.0).round() as i64)
                .clamp(-self.max_permille, self.max_permille),
            ModeName::Csv => (u * self.vel_units)
                .round()
                .clamp(i32::MIN as f64, i32::MAX as f64) as i64,
            ModeName::Csp => ((u + self.ref_position) * self.counts_per_rad)
                .round()
                .clamp(i32::MIN as f64, i32::MAX as f64) as i64,
        }
    }

    /// The command in the law's units that `target` represents.
    fn u_of(&self, target: i64) -> f64 {
        match self.mode {
            ModeName::Cst => target as f64 / 1000.0 * self.rated,
            ModeName::Csv => target as f64 / self.vel_units,
            ModeName::Csp => target as f64 / self.counts_per_rad - self.ref_position,
        }
    }

    /// RPDO frames carrying `cw` and the safe command: zero torque or velocity;
    /// in CSP the last actual position (hold where it is, never jump to 0).
    pub fn safe_frames(&mut self, cw: u16) -> Vec<CoFrame> {
        let hold = self.target_of(0.0, false);
        self.frames(cw, hold)
    }

    /// RPDO frames carrying `cw` and `target` (other mapped objects: last values).
    pub fn frames(&mut self, cw: u16, target: i64) -> Vec<CoFrame> {
        self.prev_cw = cw;
        self.put(obj::CONTROLWORD, 0, i64::from(cw));
        match self.mode {
            ModeName::Cst => self.put(obj::TARGET_TORQUE, 0, target),
            ModeName::Csv => self.put(obj::TARGET_VELOCITY, 0, target),
            ModeName::Csp => self.put(obj::TARGET_POSITION, 0, target),
        }
        let mut out = Vec::with_capacity(self.rpdos.len());
        for p in &self.rpdos {
            let (data, n) = p.map.pack_with(|e| self.get(e.index, e.sub));
            out.push(CoFrame::new(p.cob_id, &data[..n]));
        }
        out
    }
}
