//! CANopen (CiA 301) subset and the CiA 402 drive profile: what a cyclic
//! control loop needs to run against a real servo drive. Pure protocol code:
//! no sockets, no clocks (times are passed in as CLOCK_REALTIME ns), so every
//! piece is tested on the host. The socket loops live in
//! [`crate::daemon::canopen`]; docs/canopen.md describes the whole mode.
//!
//! | module      | what                                                                  |
//! |-------------|-----------------------------------------------------------------------|
//! | [`nmt`]     | NMT commands/states, heartbeat producer and consumer (timeout)        |
//! | [`sdo`]     | SDO server (expedited + segmented) and client (expedited download, expedited/segmented upload), abort codes |
//! | [`od`]      | a small object dictionary (data types, access, PDO mappability)        |
//! | [`pdo`]     | PDO mapping entries, pack/unpack, communication parameters             |
//! | [`cia402`]  | controlword commands, statusword, the drive state machine, master driver |
//! | [`drive`]   | the emulated CiA 402 drive (OD + state machine + DC motor physics)     |
//! | [`factory`] | the drive's factory object dictionary, as tables                      |
//! | [`eds`]     | the drive's EDS (CiA 306) written from that dictionary                |
//! | [`master`]  | the master's cyclic logic: TPDOs → SI state → law → controlword + RPDO |
//! | [`setup`]   | before the cycle: the drive's configuration writes, the law from `[loop]` |
//! | [`multirate`] | multirate output feedback: SYNC every h/Λ, the positions' stacks, the loss policy |
//! | [`config`]  | the `[canopen]` TOML section (node id, mode, scaling, PDOs, heartbeat) |
//!
//! Only 11-bit identifiers and classic CAN (8-byte) frames are used, as in CiA 301.

pub mod cia402;
pub mod config;
pub mod drive;
pub mod eds;
pub mod factory;
pub mod master;
pub mod multirate;
pub mod nmt;
pub mod od;
pub mod pdo;
pub mod sdo;
pub mod setup;

/// One classic CAN frame as CANopen sees it: 11-bit COB-ID, 0..=8 data bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CoFrame {
    pub cob_id: u16,
    pub len: u8,
    pub data: [u8; 8],
}

impl CoFrame {
    /// A frame with the first `payload.len().min(8)` bytes of `payload`.
    pub fn new(cob_id: u16, payload: &[u8]) -> Self {
        let mut data = [0u8; 8];
        let n = payload.len().min(8);
        data[..n].copy_from_slice(&payload[..n]);
        CoFrame {
            cob_id: cob_id & 0x7FF,
            len: n as u8,
            data,
        }
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// candump spelling, `185#0102`, for logs and test messages.
    pub fn candump_body(&self) -> String {
        use std::fmt::Write;
        let mut s = format!("{:03X}#", self.cob_id);
        for b in self.data() {
            let _ = write!(s, "{b:02X}");
        }
        s
    }
}

/// Pre-defined connection set (CiA 301 §7.3.3): COB-IDs of the services.
pub mod cob {
    /// NMT module control (master → all), 2 bytes: command, node id (0 = all).
    pub const NMT: u16 = 0x000;
    /// SYNC (producer → all), 0 bytes or 1 counter byte.
    pub const SYNC: u16 = 0x080;
    /// EMCY of `node`.
    pub const fn emcy(node: u8) -> u16 {
        0x080 + node as u16
    }
    /// TPDO `n` (1..=4; other values wrap into that range) of `node` (drive → master).
    pub const fn tpdo(n: u8, node: u8) -> u16 {
        0x180 + 0x100 * ((n as u16).wrapping_sub(1) & 3) + node as u16
    }
    /// RPDO `n` (1..=4; other values wrap into that range) of `node` (master → drive).
    pub const fn rpdo(n: u8, node: u8) -> u16 {
        0x200 + 0x100 * ((n as u16).wrapping_sub(1) & 3) + node as u16
    }
    /// SDO server → client (responses) of `node`.
    pub const fn sdo_tx(node: u8) -> u16 {
        0x580 + node as u16
    }
    /// SDO client → server (requests) to `node`.
    pub const fn sdo_rx(node: u8) -> u16 {
        0x600 + node as u16
    }
    /// Heartbeat / boot-up of `node`.
    pub const fn heartbeat(node: u8) -> u16 {
        0x700 + node as u16
    }
}

/// The service a COB-ID belongs to in the pre-defined connection set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Service {
    Nmt,
    Sync,
    Emcy(u8),
    Tpdo(u8, u8),
    Rpdo(u8, u8),
    SdoTx(u8),
    SdoRx(u8),
    Heartbeat(u8),
    /// Not in the pre-defined set (0x001..0x07F, 0x780.., or node id 0).
    Other,
}

/// Classify a COB-ID by the pre-defined connection set.
pub fn service(cob_id: u16) -> Service {
    let node = (cob_id & 0x7F) as u8;
    let func = cob_id >> 7;
    match (func, node) {
        (0, 0) => Service::Nmt,
        (1, 0) => Service::Sync,
        (_, 0) => Service::Other,
        (1, n) => Service::Emcy(n),
        (3, n) => Service::Tpdo(1, n),
        (4, n) => Service::Rpdo(1, n),
        (5, n) => Service::Tpdo(2, n),
        (6, n) => Service::Rpdo(2, n),
        (7, n) => Service::Tpdo(3, n),
        (8, n) => Service::Rpdo(3, n),
        (9, n) => Service::Tpdo(4, n),
        (10, n) => Service::Rpdo(4, n),
        (11, n) => Service::SdoTx(n),
        (12, n) => Service::SdoRx(n),
        (14, n) => Service::Heartbeat(n),
        _ => Service::Other,
    }
}

/// Node ids CiA 301 allows.
pub fn valid_node_id(id: u8) -> bool {
    (1..=127).contains(&id)
}

/// SYNC frame: no data, or one counter byte 1..=240 (CiA 301 §7.2.5, 0x1019).
pub fn sync_frame(counter: Option<u8>) -> CoFrame {
    match counter {
        Some(c) => CoFrame::new(cob::SYNC, &[c]),
        None => CoFrame::new(cob::SYNC, &[]),
    }
}

/// SYNC counter sequence 1, 2, …, `overflow`, 1, … (`overflow` in 2..=240).
#[derive(Clone, Copy, Debug)]
pub struct SyncCounter {
    next: u8,
    overflow: u8,
}

impl SyncCounter {
    pub fn new(overflow: u8) -> Self {
        SyncCounter {
            next: 1,
            overflow: overflow.clamp(2, 240),
        }
    }
    pub fn next_value(&mut self) -> u8 {
        let c = self.next;
        self.next = if c >= self.overflow { 1 } else { c + 1 };
        c
    }
}

/// EMCY frame (CiA 301 §7.2.7): error code, error register (0x1001), 5 manufacturer bytes.
pub fn emcy_frame(node: u8, code: u16, register: u8, mfr: [u8; 5]) -> CoFrame {
    let c = code.to_le_bytes();
    CoFrame::new(
        cob::emcy(node),
        &[c[0], c[1], register, mfr[0], mfr[1], mfr[2], mfr[3], mfr[4]],
    )
}

/// A decoded EMCY frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emcy {
    pub code: u16,
    pub register: u8,
    pub mfr: [u8; 5],
}

/// Decode an EMCY payload (8 bytes); `None` if too short.
pub fn parse_emcy(data: &[u8]) -> Option<Emcy> {
    if data.len() < 8 {
        return None;
    }
    Some(Emcy {
        code: u16::from_le_bytes([data[0], data[1]]),
        register: data[2],
        mfr: [data[3], data[4], data[5], data[6], data[7]],
    })
}

/// The bits of the error register 0x1001 (CiA 301 §7.5.2.2), as sent in every EMCY.
pub fn error_register_names(reg: u8) -> String {
    const NAMES: [&str; 8] = [
        "generic",
        "current",
        "voltage",
        "temperature",
        "communication",
        "device profile",
        "reserved",
        "manufacturer",
    ];
    let v: Vec<&str> = (0..8)
        .filter(|b| reg & (1 << b) != 0)
        .map(|b| NAMES[b])
        .collect();
    if v.is_empty() {
        "no error".into()
    } else {
        v.join(" + ")
    }
}

/// Emergency error codes this crate emits (CiA 301 Table 21, CiA 402).
pub mod emcy_code {
    /// Error reset / no error.
    pub const NO_ERROR: u16 = 0x0000;
    /// Communication, generic: used for "SYNC stopped arriving".
    pub const SYNC_TIMEOUT: u16 = 0x8100;
    /// Life guard / heartbeat error.
    pub const HEARTBEAT: u16 = 0x8130;
    /// PDO not processed due to length error.
    pub const PDO_LENGTH: u16 = 0x8210;
    /// RPDO timeout.
    pub const RPDO_TIMEOUT: u16 = 0x8250;

    /// Short description for logs.
    pub fn describe(code: u16) -> &'static str {
        match code {
            NO_ERROR => "error reset / no error",
            SYNC_TIMEOUT => "SYNC timeout (communication error)",
            HEARTBEAT => "heartbeat / life guard error",
            PDO_LENGTH => "PDO not processed: length error",
            RPDO_TIMEOUT => "RPDO timeout",
            0x8000..=0x8FFF => "monitoring / communication error",
            0x2000..=0x2FFF => "current error",
            0x3000..=0x3FFF => "voltage error",
            0x4000..=0x4FFF => "temperature error",
            0x5000..=0x5FFF => "device hardware error",
            0x6000..=0x6FFF => "device software error",
            0x7000..=0x7FFF => "additional modules error",
            0xFF00..=0xFFFF => "device specific error",
            _ => "error",
        }
    }
}
