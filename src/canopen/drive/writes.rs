//! The drive's object writes from the bus: the SDO server's requests and the
//! side effects of writing communication, mapping and device objects.

use super::{DriveCore, DriveEvent, PdoChannel};
use crate::canopen::cia402::{Mode, State, obj};
use crate::canopen::nmt::NmtState;
use crate::canopen::od::{Access, ObjectDictionary};
use crate::canopen::pdo::{COB_INVALID, MapEntry, PdoMap, Transmission};
use crate::canopen::sdo::{AbortCode, ObjectAccess};
use crate::canopen::{CoFrame, cob, emcy_code, emcy_frame};

impl DriveCore {
    pub(super) fn on_sdo(
        &mut self,
        f: &CoFrame,
        t: i64,
        out: &mut Vec<CoFrame>,
        ev: &mut Vec<DriveEvent>,
    ) {
        if !matches!(self.nmt, NmtState::PreOperational | NmtState::Operational) {
            return;
        }
        self.stats.sdo_requests += 1;
        let mut sdo = std::mem::take(&mut self.sdo);
        let resp = {
            let mut access = Access_ {
                d: self,
                t,
                out: Vec::new(),
                ev: Vec::new(),
            };
            let r = sdo.handle(f.data(), &mut access);
            let (o, e) = (access.out, access.ev);
            out.extend(o);
            ev.extend(e);
            r
        };
        self.sdo = sdo;
        if let Some(r) = resp {
            if r[0] == 0x80 {
                self.stats.sdo_aborts += 1;
                ev.push(DriveEvent::SdoAbort {
                    index: u16::from_le_bytes([r[1], r[2]]),
                    sub: r[3],
                    code: AbortCode(u32::from_le_bytes([r[4], r[5], r[6], r[7]])),
                });
            }
            out.push(CoFrame::new(cob::sdo_tx(self.node), &r));
        }
    }

    /// A write from the bus (SDO or RPDO) with the device's side effects.
    pub(super) fn write_object(
        &mut self,
        index: u16,
        sub: u8,
        data: &[u8],
        t: i64,
        out: &mut Vec<CoFrame>,
        ev: &mut Vec<DriveEvent>,
    ) -> Result<(), AbortCode> {
        match index {
            obj::MODES_OF_OPERATION => {
                let v = data
                    .first()
                    .map(|b| *b as i8)
                    .ok_or(AbortCode::LENGTH_TOO_LOW)?;
                if data.len() != 1 {
                    return Err(AbortCode::LENGTH_MISMATCH);
                }
                let ok = match Mode::from_i8(v) {
                    Some(Mode::Cst | Mode::Csv) => true,
                    // CSP needs a position and a velocity state for its loops
                    Some(Mode::Csp) => self.pos.is_some() && self.vel.is_some(),
                    None => false,
                };
                if !ok {
                    return Err(AbortCode::INVALID_VALUE);
                }
                self.od.write(index, sub, data)?;
                if self.od.value(obj::MODES_DISPLAY, 0) != Some(i64::from(v)) {
                    self.advance_to(t);
                    self.od.set(obj::MODES_DISPLAY, 0, i64::from(v));
                    ev.push(DriveEvent::ModeChanged(v));
                    self.set_input(t);
                }
                Ok(())
            }
            obj::CONTROLWORD => {
                self.od.write(index, sub, data)?;
                let w = self.od.value_or_zero(obj::CONTROLWORD, 0) as u16;
                let was = self.sm.state();
                if let Some(tr) = self.sm.on_controlword(w) {
                    ev.push(DriveEvent::Transition(tr));
                    if tr.to == State::OperationEnabled && was != State::OperationEnabled {
                        self.enabled_at = t;
                        self.last_sync = None;
                        self.last_rpdo = None;
                    }
                    if tr.number == 15 {
                        self.od.set(obj::ERROR_CODE, 0, 0);
                        self.od.set(obj::ERROR_REGISTER, 0, 0);
                        out.push(emcy_frame(self.node, emcy_code::NO_ERROR, 0, [0; 5]));
                    }
                }
                Ok(())
            }
            obj::HEARTBEAT_TIME => {
                self.od.write(index, sub, data)?;
                self.hb
                    .set_period(self.od.value_or_zero(index, 0) as u16, t);
                Ok(())
            }
            0x1400..=0x1403 | 0x1800..=0x1803 => self.write_comm(index, sub, data),
            0x1600..=0x1603 | 0x1A00..=0x1A03 => self.write_mapping(index, sub, data),
            _ => self.od.write(index, sub, data),
        }
    }

    fn write_comm(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        if sub == 1 {
            let old = self.od.value_or_zero(index, 1) as u32;
            if data.len() != 4 {
                return Err(AbortCode::LENGTH_MISMATCH);
            }
            let new = u32::from_le_bytes([data[0], data[1], data[2], data[3]]);
            // CiA 301: the id may only change while the PDO is invalid
            if old & COB_INVALID == 0 && new & COB_INVALID == 0 && (old & 0x7FF) != (new & 0x7FF) {
                return Err(AbortCode::INVALID_VALUE);
            }
            if new & crate::canopen::pdo::COB_EXTENDED != 0 {
                return Err(AbortCode::INVALID_VALUE);
            }
        }
        if sub == 2
            && let Some(&v) = data.first()
            && Transmission::from_u8(v).is_none()
        {
            return Err(AbortCode::INVALID_VALUE);
        }
        self.od.write(index, sub, data)?;
        self.reload_pdos();
        Ok(())
    }

    fn write_mapping(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        let comm = if index >= 0x1A00 {
            index - 0x1A00 + 0x1800
        } else {
            index - 0x1600 + 0x1400
        };
        let pdo_valid = self.od.value_or_zero(comm, 1) as u32 & COB_INVALID == 0;
        if pdo_valid {
            return Err(AbortCode::DEVICE_STATE);
        }
        if sub == 0 {
            let n = *data.first().ok_or(AbortCode::LENGTH_TOO_LOW)?;
            if data.len() != 1 {
                return Err(AbortCode::LENGTH_MISMATCH);
            }
            if n > 8 {
                return Err(AbortCode::PDO_TOO_LONG);
            }
            let entries: Vec<_> = (1..=n)
                .map(|s| MapEntry::from_u32(self.od.value_or_zero(index, s) as u32))
                .collect();
            let map = PdoMap::new(&entries);
            map.validate(&self.od).map_err(|e| e.abort_code())?;
            let rx = index < 0x1A00;
            for e in &entries {
                let acc = self.od.get(e.index, e.sub).map(|o| o.access);
                if rx && !acc.is_some_and(Access::writable)
                    || !rx && !acc.is_some_and(Access::readable)
                {
                    return Err(AbortCode::NOT_MAPPABLE);
                }
            }
        } else if self.od.value_or_zero(index, 0) != 0 {
            // mapping entries can only change while sub 0 is 0
            return Err(AbortCode::DEVICE_STATE);
        }
        self.od.write(index, sub, data)?;
        self.reload_pdos();
        Ok(())
    }

    pub(super) fn reload_pdos(&mut self) {
        let read = |od: &ObjectDictionary, comm: u16, map: u16| {
            let cob = od.value_or_zero(comm, 1) as u32;
            let n = od.value_or_zero(map, 0) as u8;
            let entries: Vec<_> = (1..=n.min(8))
                .map(|s| MapEntry::from_u32(od.value_or_zero(map, s) as u32))
                .collect();
            PdoChannel {
                valid: cob & COB_INVALID == 0,
                cob_id: (cob & 0x7FF) as u16,
                transmission: od.value_or_zero(comm, 2) as u8,
                map: PdoMap::new(&entries),
            }
        };
        self.rpdo = (0..4)
            .map(|n| read(&self.od, 0x1400 + n, 0x1600 + n))
            .collect();
        self.tpdo = (0..4)
            .map(|n| read(&self.od, 0x1800 + n, 0x1A00 + n))
            .collect();
    }
}

/// The SDO server's view of the drive during one request.
#[allow(non_camel_case_types)]
struct Access_<'a> {
    d: &'a mut DriveCore,
    t: i64,
    out: Vec<CoFrame>,
    ev: Vec<DriveEvent>,
}

impl ObjectAccess for Access_<'_> {
    fn sdo_read(&mut self, index: u16, sub: u8) -> Result<Vec<u8>, AbortCode> {
        self.d.od.read(index, sub).map(<[u8]>::to_vec)
    }
    fn sdo_write(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), AbortCode> {
        let (t, d) = (self.t, &mut *self.d);
        let r = d.write_object(index, sub, data, t, &mut self.out, &mut self.ev);
        if r.is_ok() {
            d.set_input(t);
            d.refresh_status();
        }
        r
    }
}
