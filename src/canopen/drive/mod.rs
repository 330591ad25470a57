//! The emulated CiA 402 drive: object dictionary, NMT slave, SDO server,
//! heartbeat producer, SYNC-driven TPDOs, RPDOs applying torque (CST), a
//! velocity set-point (CSV) or a position set-point (CSP) to the plant, the power state machine, and a
//! fault reaction when SYNC or RPDOs stop. Pure: frames in, frames out,
//! times given as CLOCK_REALTIME ns (the kernel's CAN RX stamps).
//!
//! Physics: the plant state is propagated exactly between events
//! ([`Propagator`], zero-order hold on the applied input): it is sampled at
//! the SYNC's receive instant and each RPDO takes effect at its receive
//! instant (transmission type 254/255) or at the next SYNC (0..=240).
//! CST: motor input u = clamp(0x6071, ±0x6072) / 1000 · rated_torque.
//! CSV: u = k_v (ω_ref − ω) with ω_ref = 0x60FF / velocity scale, simulated
//! as the closed-loop model of [`velocity_loop_model`]. CSP: a position loop
//! ω_ref = k_p (θ_ref − θ) on that velocity loop, θ_ref = 0x607A / position
//! scale ([`position_loop_model`]). Outside Operation
//! enabled the input is 0 (the motor coasts); a quick stop also removes torque.

use crate::canopen::cia402::{self, Mode, State, StateMachine, Transition, obj};
use crate::canopen::config::{
    CanopenFile, ConfigError, StateSource, position_loop_model, velocity_loop_model,
};
use crate::canopen::nmt::{self, HeartbeatProducer, NmtCommand, NmtEffect, NmtState};
use crate::canopen::od::ObjectDictionary;
use crate::canopen::pdo::{MapEntry, PdoMap, Transmission};
use crate::canopen::sdo::{AbortCode, SdoServer};
use crate::canopen::{CoFrame, Service, emcy_code, emcy_frame, service};
use crate::control::discretize::Propagator;
use crate::control::model::StateSpace;

mod writes;

pub use crate::canopen::eds::eds;
pub use crate::canopen::factory::{
    DEVICE_TYPE, FACTORY_RPDO, FACTORY_TPDO, Identity, default_identity, factory_od,
};

#[derive(Clone, Debug, PartialEq)]
pub enum DriveEvent {
    Nmt {
        from: NmtState,
        to: NmtState,
    },
    Reset(NmtCommand),
    Transition(Transition),
    Fault {
        code: u16,
    },
    ModeChanged(i8),
    /// A frame that was rejected (counted), with the reason.
    Rejected(String),
    /// An SDO request was aborted.
    SdoAbort {
        index: u16,
        sub: u8,
        code: AbortCode,
    },
}

/// Counters for the summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveStats {
    pub syncs: u64,
    pub tpdos: u64,
    pub rpdos: u64,
    pub rejected: u64,
    pub sdo_requests: u64,
    pub sdo_aborts: u64,
    pub nmt: u64,
    pub faults: u64,
    pub heartbeats: u64,
}

#[derive(Clone, Debug)]
struct PdoChannel {
    valid: bool,
    cob_id: u16,
    transmission: u8,
    map: PdoMap,
}

/// The drive.
#[derive(Debug)]
pub struct DriveCore {
    node: u8,
    identity: Identity,
    factory_heartbeat: u16,
    od: ObjectDictionary,
    nmt: NmtState,
    sm: StateMachine,
    sdo: SdoServer,
    hb: HeartbeatProducer,
    rpdo: Vec<PdoChannel>,
    tpdo: Vec<PdoChannel>,
    // physics
    open: Propagator,
    closed: Propagator,
    closed_pos: Propagator,
    x: Vec<f64>,
    t_x: Option<i64>,
    /// Input of the active model: u (open loop), ω_ref (velocity loop) or θ_ref (position loop).
    input: f64,
    active: DriveLoop,
    limited: bool,
    pos: Option<usize>,
    vel: Option<usize>,
    counts_per_rad: f64,
    vel_units: f64,
    rated: f64,
    kv: f64,
    kp: f64,
    // monitoring
    pending_rpdo: Vec<(usize, [u8; 8], usize)>,
    last_sync: Option<i64>,
    last_rpdo: Option<i64>,
    enabled_at: i64,
    sync_timeout_ns: i64,
    rpdo_timeout_ns: i64,
    sync_count: u64,
    pub stats: DriveStats,
}

impl DriveCore {
    /// Build from a validated config (`[canopen]` + `[loop].plant`).
    pub fn from_config(cfg: &CanopenFile) -> Result<Self, ConfigError> {
        let l = cfg.loop_section()?;
        let plant = l.plant.build().map_err(|e| ConfigError {
            file: String::new(),
            key: "loop.plant".into(),
            msg: e.to_string(),
        })?;
        let c = &cfg.canopen;
        let em = &c.emulator;
        let identity = Identity {
            vendor_id: em.vendor_id,
            product_code: em.product_code,
            revision: em.revision,
            serial: em.serial,
            device_name: em.device_name.clone(),
        };
        let src = &c.scaling.state;
        let params = DriveParams {
            node: c.node_id,
            identity,
            heartbeat_ms: em.heartbeat_ms,
            x0: em.x0.clone().unwrap_or_else(|| vec![0.0; plant.n()]),
            pos: src.iter().position(|s| *s == StateSource::Position),
            vel: src.iter().position(|s| *s == StateSource::Velocity),
            counts_per_rad: c.scaling.position_counts_per_rad,
            vel_units: c.scaling.velocity_units_per_rad_s,
            rated_torque: c.scaling.rated_torque,
            velocity_loop_gain: c.velocity_loop_gain,
            position_loop_gain: c.position_loop_gain,
            sync_timeout_ms: em.sync_timeout_ms,
            rpdo_timeout_ms: em.rpdo_timeout_ms,
            max_dt: l.h,
        };
        DriveCore::new(&plant, params).map_err(|e| ConfigError {
            file: String::new(),
            key: "loop.plant".into(),
            msg: e,
        })
    }

    pub fn new(plant: &StateSpace, p: DriveParams) -> Result<Self, String> {
        if p.x0.len() != plant.n() {
            return Err(format!(
                "x0 has {} entries, plant has {}",
                p.x0.len(),
                plant.n()
            ));
        }
        let open = Propagator::new(plant, p.max_dt).map_err(|e| e.to_string())?;
        let closed_model = velocity_loop_model(plant, p.vel.unwrap_or(0), p.velocity_loop_gain);
        let closed = Propagator::new(&closed_model, p.max_dt).map_err(|e| e.to_string())?;
        let pos_model = position_loop_model(
            plant,
            p.pos.unwrap_or(0),
            p.vel.unwrap_or(0),
            p.position_loop_gain,
            p.velocity_loop_gain,
        );
        let closed_pos = Propagator::new(&pos_model, p.max_dt).map_err(|e| e.to_string())?;
        let od = factory_od(p.node, &p.identity, p.heartbeat_ms);
        let mut d = DriveCore {
            node: p.node,
            identity: p.identity,
            factory_heartbeat: p.heartbeat_ms,
            od,
            nmt: NmtState::Initialising,
            sm: StateMachine::new(),
            sdo: SdoServer::new(),
            hb: HeartbeatProducer::new(p.heartbeat_ms),
            rpdo: Vec::new(),
            tpdo: Vec::new(),
            open,
            closed,
            closed_pos,
            x: p.x0,
            t_x: None,
            input: 0.0,
            active: DriveLoop::Open,
            limited: false,
            pos: p.pos,
            vel: p.vel,
            counts_per_rad: p.counts_per_rad,
            vel_units: p.vel_units,
            rated: p.rated_torque,
            kv: p.velocity_loop_gain,
            kp: p.position_loop_gain,
            pending_rpdo: Vec::new(),
            last_sync: None,
            last_rpdo: None,
            enabled_at: 0,
            sync_timeout_ns: i64::from(p.sync_timeout_ms) * 1_000_000,
            rpdo_timeout_ns: i64::from(p.rpdo_timeout_ms) * 1_000_000,
            sync_count: 0,
            stats: DriveStats::default(),
        };
        d.reload_pdos();
        Ok(d)
    }

    pub fn node(&self) -> u8 {
        self.node
    }
    pub fn nmt_state(&self) -> NmtState {
        self.nmt
    }
    pub fn state(&self) -> State {
        self.sm.state()
    }
    pub fn od(&self) -> &ObjectDictionary {
        &self.od
    }
    /// Plant state at [`state_time`](Self::state_time).
    pub fn x(&self) -> &[f64] {
        &self.x
    }
    pub fn state_time(&self) -> Option<i64> {
        self.t_x
    }
    /// Motor input currently applied (plant units): in CSV/CSP the drive's loops' output at the last sample.
    pub fn applied_input(&self) -> f64 {
        let w = self.vel.map_or(0.0, |v| self.x[v]);
        match self.active {
            DriveLoop::Open => self.input,
            DriveLoop::Velocity => self.kv * (self.input - w),
            DriveLoop::Position => {
                let th = self.pos.map_or(0.0, |p| self.x[p]);
                self.kv * (self.kp * (self.input - th) - w)
            }
        }
    }
    pub fn statusword(&self) -> u16 {
        self.od.value_or_zero(obj::STATUSWORD, 0) as u16
    }

    /// Power-on: boot-up message, then pre-operational (NMT) and Switch on disabled (CiA 402).
    pub fn boot(&mut self, now: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        self.t_x.get_or_insert(now);
        out.push(nmt::heartbeat_frame(self.node, NmtState::Initialising));
        self.set_nmt(NmtState::PreOperational, ev);
        if let Some(t) = self.sm.initialised() {
            ev.push(DriveEvent::Transition(t));
        }
        self.refresh_status();
        self.hb
            .set_period(self.od.value_or_zero(obj::HEARTBEAT_TIME, 0) as u16, now);
    }

    fn set_nmt(&mut self, to: NmtState, ev: &mut Vec<DriveEvent>) {
        let from = self.nmt;
        if from == to {
            return;
        }
        self.nmt = to;
        ev.push(DriveEvent::Nmt { from, to });
    }

    /// The next instant `poll` has something to do (heartbeat, timeouts).
    pub fn next_deadline(&self) -> Option<i64> {
        let mut d = self.hb.next_deadline();
        if self.sm.state() == State::OperationEnabled {
            let mut add = |t: i64| d = Some(d.map_or(t, |x: i64| x.min(t)));
            if self.sync_timeout_ns > 0 {
                add(self
                    .last_sync
                    .unwrap_or(self.enabled_at)
                    .max(self.enabled_at)
                    + self.sync_timeout_ns);
            }
            if self.rpdo_timeout_ns > 0 {
                add(self
                    .last_rpdo
                    .unwrap_or(self.enabled_at)
                    .max(self.enabled_at)
                    + self.rpdo_timeout_ns);
            }
        }
        d
    }

    /// Time-driven work at `now`: heartbeat, SYNC/RPDO timeouts.
    pub fn poll(&mut self, now: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        if self.hb.due(now) {
            out.push(nmt::heartbeat_frame(self.node, self.nmt));
            self.stats.heartbeats += 1;
        }
        if self.sm.state() == State::OperationEnabled {
            let since = |t: Option<i64>| now - t.unwrap_or(self.enabled_at).max(self.enabled_at);
            if self.sync_timeout_ns > 0 && since(self.last_sync) > self.sync_timeout_ns {
                self.fault(emcy_code::SYNC_TIMEOUT, now, out, ev);
            } else if self.rpdo_timeout_ns > 0 && since(self.last_rpdo) > self.rpdo_timeout_ns {
                self.fault(emcy_code::RPDO_TIMEOUT, now, out, ev);
            }
        }
    }

    /// Handle one received frame (kernel RX time `t`).
    pub fn handle(
        &mut self,
        f: &CoFrame,
        t: i64,
        out: &mut Vec<CoFrame>,
        ev: &mut Vec<DriveEvent>,
    ) {
        match service(f.cob_id) {
            Service::Nmt => self.on_nmt(f, t, out, ev),
            Service::Sync => self.on_sync(f, t, out, ev),
            Service::SdoRx(n) if n == self.node => self.on_sdo(f, t, out, ev),
            _ => {
                if let Some(i) = self
                    .rpdo
                    .iter()
                    .position(|p| p.valid && p.cob_id == f.cob_id)
                {
                    self.on_rpdo(i, f, t, out, ev);
                }
            }
        }
    }

    fn reject(&mut self, ev: &mut Vec<DriveEvent>, why: String) {
        self.stats.rejected += 1;
        ev.push(DriveEvent::Rejected(why));
    }

    fn on_nmt(&mut self, f: &CoFrame, t: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        let (cmd, target) = match nmt::parse_nmt(f.data()) {
            Ok(x) => x,
            Err(e) => return self.reject(ev, format!("NMT {}: {e}", f.candump_body())),
        };
        self.stats.nmt += 1;
        match nmt::slave_apply(self.node, cmd, target) {
            NmtEffect::NotForUs => {}
            NmtEffect::State(s) => {
                if self.nmt == NmtState::Operational && s != NmtState::Operational {
                    self.connection_lost(t, out, ev);
                }
                if s == NmtState::Operational && self.nmt != NmtState::Operational {
                    self.last_sync = None;
                    self.last_rpdo = None;
                }
                self.set_nmt(s, ev);
                self.hb_now(t, out);
            }
            NmtEffect::ResetNode | NmtEffect::ResetCommunication => {
                ev.push(DriveEvent::Reset(cmd));
                self.advance_to(t);
                let whole = cmd == NmtCommand::ResetNode;
                let fresh = factory_od(self.node, &self.identity, self.factory_heartbeat);
                if whole {
                    self.od = fresh;
                    self.sm = StateMachine::new();
                    self.sm.initialised();
                    self.set_input(t);
                } else {
                    let comm: Vec<_> = fresh
                        .iter()
                        .filter(|((i, _), _)| (0x1000..0x2000).contains(i))
                        .map(|(k, e)| (*k, e.clone()))
                        .collect();
                    for ((i, s), e) in comm {
                        let _ = self.od.set(i, s, e.as_i64().unwrap_or(0));
                    }
                    if self.sm.state() == State::OperationEnabled {
                        self.connection_lost(t, out, ev);
                    }
                }
                self.sdo.reset();
                self.reload_pdos();
                self.nmt = NmtState::Initialising;
                out.push(nmt::heartbeat_frame(self.node, NmtState::Initialising));
                self.set_nmt(NmtState::PreOperational, ev);
                self.hb
                    .set_period(self.od.value_or_zero(obj::HEARTBEAT_TIME, 0) as u16, t);
                self.refresh_status();
            }
        }
    }

    /// Send a heartbeat at once after an NMT state change (many devices do; it
    /// lets a master see the new state without waiting a whole period).
    fn hb_now(&mut self, t: i64, out: &mut Vec<CoFrame>) {
        if self.od.value_or_zero(obj::HEARTBEAT_TIME, 0) > 0 {
            out.push(nmt::heartbeat_frame(self.node, self.nmt));
            self.stats.heartbeats += 1;
            self.hb
                .set_period(self.od.value_or_zero(obj::HEARTBEAT_TIME, 0) as u16, t);
        }
    }

    /// 0x6007 abort connection option: 0 nothing, 1 fault, 2 disable voltage, 3 quick stop.
    fn connection_lost(&mut self, t: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        let powered = matches!(
            self.sm.state(),
            State::OperationEnabled
                | State::SwitchedOn
                | State::ReadyToSwitchOn
                | State::QuickStopActive
        );
        if !powered {
            return;
        }
        self.advance_to(t);
        let tr = match self.od.value_or_zero(obj::ABORT_CONNECTION, 0) {
            1 => return self.fault(emcy_code::HEARTBEAT, t, out, ev),
            2 => self.sm.disable_voltage(),
            3 => self.sm.on_controlword(cia402::cw::QUICK_STOP_CMD),
            _ => None,
        };
        if let Some(tr) = tr {
            ev.push(DriveEvent::Transition(tr));
        }
        self.set_input(t);
        self.refresh_status();
    }

    fn on_sync(&mut self, f: &CoFrame, t: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        if f.len > 1 {
            return self.reject(ev, format!("SYNC with {} data bytes", f.len));
        }
        if self.nmt != NmtState::Operational {
            return;
        }
        self.stats.syncs += 1;
        self.sync_count += 1;
        self.last_sync = Some(t);
        // sample at the SYNC instant, then apply inputs that were waiting for it
        self.advance_to(t);
        self.sample();
        for i in 0..self.tpdo.len() {
            let p = &self.tpdo[i];
            if !p.valid {
                continue;
            }
            let every = match Transmission::from_u8(p.transmission) {
                Some(Transmission::SyncEvery(n)) => u64::from(n),
                Some(Transmission::SyncAcyclic) => 1,
                _ => continue,
            };
            if self.sync_count.is_multiple_of(every) {
                let (data, n) = p.map.pack(&self.od);
                out.push(CoFrame::new(p.cob_id, &data[..n]));
                self.stats.tpdos += 1;
            }
        }
        let pending = std::mem::take(&mut self.pending_rpdo);
        for (i, data, n) in pending {
            self.apply_rpdo(i, &data[..n], t, out, ev);
        }
    }

    fn on_rpdo(
        &mut self,
        i: usize,
        f: &CoFrame,
        t: i64,
        out: &mut Vec<CoFrame>,
        ev: &mut Vec<DriveEvent>,
    ) {
        if self.nmt != NmtState::Operational {
            return;
        }
        let need = self.rpdo[i].map.len_bytes();
        if f.data().len() < need {
            let e = emcy_frame(
                self.node,
                emcy_code::PDO_LENGTH,
                self.od.value_or_zero(obj::ERROR_REGISTER, 0) as u8,
                [0; 5],
            );
            out.push(e);
            return self.reject(
                ev,
                format!(
                    "RPDO {:03X} has {} bytes, mapping needs {need}",
                    f.cob_id, f.len
                ),
            );
        }
        self.stats.rpdos += 1;
        self.last_rpdo = Some(t);
        if Transmission::from_u8(self.rpdo[i].transmission).is_some_and(|m| m.is_sync()) {
            self.pending_rpdo.retain(|(j, ..)| *j != i);
            self.pending_rpdo.push((i, f.data, f.data().len()));
        } else {
            self.apply_rpdo(i, f.data(), t, out, ev);
        }
    }

    fn apply_rpdo(
        &mut self,
        i: usize,
        data: &[u8],
        t: i64,
        out: &mut Vec<CoFrame>,
        ev: &mut Vec<DriveEvent>,
    ) {
        let Ok(parts) = self.rpdo[i].map.unpack(data) else {
            return;
        };
        let parts: Vec<(MapEntry, Vec<u8>)> =
            parts.into_iter().map(|(e, b)| (e, b.to_vec())).collect();
        self.advance_to(t);
        for (e, bytes) in parts {
            if let Err(code) = self.write_object(e.index, e.sub, &bytes, t, out, ev) {
                ev.push(DriveEvent::Rejected(format!("RPDO write to {e}: {code}")));
                self.stats.rejected += 1;
            }
        }
        self.set_input(t);
        self.refresh_status();
    }

    fn fault(&mut self, code: u16, t: i64, out: &mut Vec<CoFrame>, ev: &mut Vec<DriveEvent>) {
        self.advance_to(t);
        let Some(tr) = self.sm.raise_fault(code) else {
            return;
        };
        self.stats.faults += 1;
        ev.push(DriveEvent::Transition(tr));
        ev.push(DriveEvent::Fault { code });
        self.od.set(obj::ERROR_CODE, 0, i64::from(code));
        // error register: bit 0 generic, bit 4 communication
        let reg = if (0x8000..0x9000).contains(&code) {
            0x11
        } else {
            0x01
        };
        self.od.set(obj::ERROR_REGISTER, 0, reg);
        self.set_input(t);
        out.push(emcy_frame(self.node, code, reg as u8, [0; 5]));
        if let Some(tr) = self.sm.fault_reaction_done() {
            ev.push(DriveEvent::Transition(tr));
        }
        self.pending_rpdo.clear();
        self.refresh_status();
    }

    /// Propagate the plant to `t` with the input held since the last event.
    fn advance_to(&mut self, t: i64) {
        let t0 = *self.t_x.get_or_insert(t);
        if t > t0 {
            let dt = (t - t0) as f64 * 1e-9;
            let p = match self.active {
                DriveLoop::Open => &self.open,
                DriveLoop::Velocity => &self.closed,
                DriveLoop::Position => &self.closed_pos,
            };
            if p.advance(&mut self.x, self.input, 0.0, dt).is_ok() {
                self.t_x = Some(t);
            }
        }
    }

    /// Recompute the input from state machine, mode and targets (call after `advance_to`).
    fn set_input(&mut self, _t: i64) {
        let mode = Mode::from_i8(self.od.value_or_zero(obj::MODES_DISPLAY, 0) as i8);
        self.limited = false;
        if !self.sm.state().follows_command() {
            self.active = DriveLoop::Open;
            self.input = 0.0;
            return;
        }
        match mode {
            Some(Mode::Csv) => {
                self.active = DriveLoop::Velocity;
                self.input = self.od.value_or_zero(obj::TARGET_VELOCITY, 0) as f64 / self.vel_units;
            }
            Some(Mode::Csp) => {
                self.active = DriveLoop::Position;
                self.input =
                    self.od.value_or_zero(obj::TARGET_POSITION, 0) as f64 / self.counts_per_rad;
            }
            _ => {
                self.active = DriveLoop::Open;
                let max = self.od.value_or_zero(obj::MAX_TORQUE, 0);
                let target = self.od.value_or_zero(obj::TARGET_TORQUE, 0);
                let clamped = target.clamp(-max, max);
                self.limited = clamped != target;
                self.input = clamped as f64 / 1000.0 * self.rated;
            }
        }
    }

    /// Update the actual values and the statusword from the plant state.
    fn sample(&mut self) {
        let to_i32 = |v: f64| v.round().clamp(i32::MIN as f64, i32::MAX as f64) as i64;
        if let Some(p) = self.pos {
            self.od.set(
                obj::POSITION_ACTUAL,
                0,
                to_i32(self.x[p] * self.counts_per_rad),
            );
        }
        if let Some(v) = self.vel {
            self.od
                .set(obj::VELOCITY_ACTUAL, 0, to_i32(self.x[v] * self.vel_units));
        }
        let torque = (self.applied_input() / self.rated * 1000.0)
            .round()
            .clamp(-32768.0, 32767.0) as i64;
        self.od.set(obj::TORQUE_ACTUAL, 0, torque);
        self.refresh_status();
    }

    fn refresh_status(&mut self) {
        let mut extra = 0;
        if self.limited {
            extra |= cia402::sw::INTERNAL_LIMIT;
        }
        if self.sm.state() == State::OperationEnabled {
            extra |= cia402::sw::TARGET_REACHED;
        }
        let w = self.sm.statusword(extra);
        self.od.set(obj::STATUSWORD, 0, i64::from(w));
    }
}

/// Which model the physics runs: the bare plant (CST, disabled), or with the
/// drive's velocity loop (CSV) or position-on-velocity loops (CSP) closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum DriveLoop {
    Open,
    Velocity,
    Position,
}

/// Emulator parameters (what [`DriveCore::from_config`] extracts).
#[derive(Clone, Debug)]
pub struct DriveParams {
    pub node: u8,
    pub identity: Identity,
    pub heartbeat_ms: u16,
    pub x0: Vec<f64>,
    pub pos: Option<usize>,
    pub vel: Option<usize>,
    pub counts_per_rad: f64,
    pub vel_units: f64,
    pub rated_torque: f64,
    pub velocity_loop_gain: f64,
    /// CSP: the position loop's gain k_p (1/s).
    pub position_loop_gain: f64,
    pub sync_timeout_ms: u32,
    pub rpdo_timeout_ms: u32,
    /// Longest interval per propagator lookup (the period h).
    pub max_dt: f64,
}
