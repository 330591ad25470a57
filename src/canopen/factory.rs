//! The emulated drive's factory object dictionary, table-driven: the
//! communication profile (CiA 301: identity, heartbeat, four RPDOs and TPDOs
//! with their mappings) and the CiA 402 objects the loop uses.

use super::cia402::{Mode, obj};
use super::cob;
use super::od::{Access, DataType, ObjectDictionary};
use super::pdo::{COB_INVALID, COB_NO_RTR, MapEntry, PDOS};
use Access::*;
use DataType::*;

/// Device type 0x1000: CiA 402 drive (profile 0x0192 = 402), servo (0x0002 in the
/// upper half).
pub const DEVICE_TYPE: u32 = 0x0002_0192;

/// Factory TPDO mappings (before any master reconfigures them).
pub const FACTORY_TPDO: [&[MapEntry]; 4] = [
    &[MapEntry::new(obj::STATUSWORD, 0, 16)],
    &[
        MapEntry::new(obj::STATUSWORD, 0, 16),
        MapEntry::new(obj::POSITION_ACTUAL, 0, 32),
    ],
    &[
        MapEntry::new(obj::STATUSWORD, 0, 16),
        MapEntry::new(obj::VELOCITY_ACTUAL, 0, 32),
    ],
    &[
        MapEntry::new(obj::STATUSWORD, 0, 16),
        MapEntry::new(obj::MODES_DISPLAY, 0, 8),
    ],
];
/// Factory RPDO mappings.
pub const FACTORY_RPDO: [&[MapEntry]; 4] = [
    &[MapEntry::new(obj::CONTROLWORD, 0, 16)],
    &[
        MapEntry::new(obj::CONTROLWORD, 0, 16),
        MapEntry::new(obj::TARGET_TORQUE, 0, 16),
    ],
    &[
        MapEntry::new(obj::CONTROLWORD, 0, 16),
        MapEntry::new(obj::TARGET_VELOCITY, 0, 32),
    ],
    &[
        MapEntry::new(obj::CONTROLWORD, 0, 16),
        MapEntry::new(obj::MODES_OF_OPERATION, 0, 8),
    ],
];

/// Identity written into 0x1018 and 0x1008.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Identity {
    pub vendor_id: u32,
    pub product_code: u32,
    pub revision: u32,
    pub serial: u32,
    pub device_name: String,
}

/// One object of the dictionary: index, sub-index, name, type, access,
/// PDO-mappable, default value.
type Object = (u16, u8, &'static str, DataType, Access, bool, i64);

/// The CiA 402 objects of the drive (device profile area 0x6000..).
const PROFILE_402: [Object; 14] = [
    (obj::ERROR_CODE, 0, "Error code", Unsigned16, Ro, true, 0),
    (obj::CONTROLWORD, 0, "Controlword", Unsigned16, Rw, true, 0),
    (obj::STATUSWORD, 0, "Statusword", Unsigned16, Ro, true, 0),
    (
        obj::ABORT_CONNECTION,
        0,
        "Abort connection option code",
        Integer16,
        Rw,
        false,
        2,
    ),
    (
        obj::MODES_OF_OPERATION,
        0,
        "Modes of operation",
        Integer8,
        Rw,
        true,
        Mode::Cst as i8 as i64,
    ),
    (
        obj::MODES_DISPLAY,
        0,
        "Modes of operation display",
        Integer8,
        Ro,
        true,
        Mode::Cst as i8 as i64,
    ),
    (
        obj::POSITION_ACTUAL,
        0,
        "Position actual value",
        Integer32,
        Ro,
        true,
        0,
    ),
    (
        obj::VELOCITY_ACTUAL,
        0,
        "Velocity actual value",
        Integer32,
        Ro,
        true,
        0,
    ),
    (
        obj::TARGET_TORQUE,
        0,
        "Target torque",
        Integer16,
        Rw,
        true,
        0,
    ),
    (obj::MAX_TORQUE, 0, "Max torque", Unsigned16, Rw, true, 1000),
    (
        obj::TORQUE_ACTUAL,
        0,
        "Torque actual value",
        Integer16,
        Ro,
        true,
        0,
    ),
    (
        obj::TARGET_VELOCITY,
        0,
        "Target velocity",
        Integer32,
        Rw,
        true,
        0,
    ),
    (
        obj::TARGET_POSITION,
        0,
        "Target position",
        Integer32,
        Rw,
        true,
        0,
    ),
    // bit 7 = CSP, bit 8 = CSV, bit 9 = CST (CiA 402 0x6502 layout)
    (
        obj::SUPPORTED_MODES,
        0,
        "Supported drive modes",
        Unsigned32,
        Ro,
        false,
        (1 << 7) | (1 << 8) | (1 << 9),
    ),
];

const MAP_NAMES: [&str; 8] = [
    "Application object 1",
    "Application object 2",
    "Application object 3",
    "Application object 4",
    "Application object 5",
    "Application object 6",
    "Application object 7",
    "Application object 8",
];

fn add_all(od: &mut ObjectDictionary, objects: &[Object]) {
    for &(index, sub, name, dtype, access, pdo, value) in objects {
        od.add(index, sub, name, dtype, access, pdo, value);
    }
}

/// The communication and mapping parameters of RPDO and TPDO `n + 1` of `node`
/// (PDOs 1 and 2 enabled, 3 and 4 present but invalid).
fn pdo_objects(n: u8, node: u8) -> Vec<Object> {
    let (ri, ti) = (0x1400 + u16::from(n), 0x1800 + u16::from(n));
    let flag = if n < 2 { 0 } else { COB_INVALID };
    let rpdo_cob = i64::from(u32::from(cob::rpdo(n + 1, node)) | flag);
    let tpdo_cob = i64::from(u32::from(cob::tpdo(n + 1, node)) | flag | COB_NO_RTR);
    let mut v: Vec<Object> = vec![
        (
            ri,
            0,
            "Highest sub-index supported",
            Unsigned8,
            Const,
            false,
            2,
        ),
        (
            ri,
            1,
            "COB-ID used by RPDO",
            Unsigned32,
            Rw,
            false,
            rpdo_cob,
        ),
        (ri, 2, "Transmission type", Unsigned8, Rw, false, 255),
        (
            ti,
            0,
            "Highest sub-index supported",
            Unsigned8,
            Const,
            false,
            5,
        ),
        (
            ti,
            1,
            "COB-ID used by TPDO",
            Unsigned32,
            Rw,
            false,
            tpdo_cob,
        ),
        (ti, 2, "Transmission type", Unsigned8, Rw, false, 1),
        (ti, 3, "Inhibit time", Unsigned16, Rw, false, 0),
        (ti, 5, "Event timer", Unsigned16, Rw, false, 0),
    ];
    for (base, map) in [
        (0x1600 + u16::from(n), FACTORY_RPDO[usize::from(n)]),
        (0x1A00 + u16::from(n), FACTORY_TPDO[usize::from(n)]),
    ] {
        v.push((
            base,
            0,
            "Number of mapped objects",
            Unsigned8,
            Rw,
            false,
            map.len() as i64,
        ));
        for (s, name) in (1..=8u8).zip(MAP_NAMES) {
            let entry = map.get(usize::from(s) - 1).map_or(0, |e| e.to_u32());
            v.push((base, s, name, Unsigned32, Rw, false, i64::from(entry)));
        }
    }
    v
}

/// The factory object dictionary of the emulated drive for `node`
/// (also the source of dbc/dsmc-drive.eds, see [`super::eds::eds`]).
pub fn factory_od(node: u8, id: &Identity, heartbeat_ms: u16) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    add_all(
        &mut od,
        &[
            (
                0x1000,
                0,
                "Device type",
                Unsigned32,
                Ro,
                false,
                i64::from(DEVICE_TYPE),
            ),
            (0x1001, 0, "Error register", Unsigned8, Ro, true, 0),
            (
                0x1017,
                0,
                "Producer heartbeat time",
                Unsigned16,
                Rw,
                false,
                i64::from(heartbeat_ms),
            ),
            (
                0x1018,
                0,
                "Highest sub-index supported",
                Unsigned8,
                Const,
                false,
                4,
            ),
            (
                0x1018,
                1,
                "Vendor-ID",
                Unsigned32,
                Ro,
                false,
                i64::from(id.vendor_id),
            ),
            (
                0x1018,
                2,
                "Product code",
                Unsigned32,
                Ro,
                false,
                i64::from(id.product_code),
            ),
            (
                0x1018,
                3,
                "Revision number",
                Unsigned32,
                Ro,
                false,
                i64::from(id.revision),
            ),
            (
                0x1018,
                4,
                "Serial number",
                Unsigned32,
                Ro,
                false,
                i64::from(id.serial),
            ),
        ],
    );
    od.add_string(0x1008, 0, "Manufacturer device name", &id.device_name);
    for n in 0..PDOS {
        add_all(&mut od, &pdo_objects(n, node));
    }
    add_all(&mut od, &PROFILE_402);
    od.limit(obj::ABORT_CONNECTION, 0, 0, 3);
    od
}

/// The identity the emulator uses by default (and the committed EDS describes).
pub fn default_identity() -> Identity {
    let em = super::config::EmulatorSection::default();
    Identity {
        vendor_id: em.vendor_id,
        product_code: em.product_code,
        revision: em.revision,
        serial: em.serial,
        device_name: em.device_name,
    }
}
