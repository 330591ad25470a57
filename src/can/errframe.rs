//! Bus-model events as the CAN error frames a Linux controller driver reports
//! (`linux/can/error.h`, can-dev): what the live bus emulator writes to each attached
//! interface so that its node sees the bus's errors as on a real controller.
//!
//! One event gives a frame for one node's view (`viewer`):
//!
//! | event | viewer | class | data |
//! |---|---|---|---|
//! | `Error`, cause bit | the transmitter | `CAN_ERR_PROT \| CAN_ERR_BUSERROR \| CAN_ERR_CNT` | data\[2\] `CAN_ERR_PROT_BIT \| CAN_ERR_PROT_TX`, data\[3\] location |
//! | `Error`, cause ACK | the transmitter | `CAN_ERR_ACK \| CAN_ERR_PROT \| CAN_ERR_BUSERROR \| CAN_ERR_CNT` | data\[2\] `CAN_ERR_PROT_TX`, data\[3\] `CAN_ERR_PROT_LOC_ACK` |
//! | `Error` | any other node on the bus | `CAN_ERR_PROT \| CAN_ERR_BUSERROR \| CAN_ERR_CNT` | data\[2\] `CAN_ERR_PROT_STUFF` (stuffed fields) or `CAN_ERR_PROT_FORM` (fixed-form fields): how a receiver sees the transmitter's error flag; data\[3\] location |
//! | `State` warning / passive | the node | `CAN_ERR_CRTL \| CAN_ERR_CNT` | data\[1\] `TX_`/`RX_WARNING` or `TX_`/`RX_PASSIVE`, by which counter crossed |
//! | `State` active (from warning/passive) | the node | `CAN_ERR_CRTL \| CAN_ERR_CNT` | data\[1\] `CAN_ERR_CRTL_ACTIVE` |
//! | `State` bus-off | the node | `CAN_ERR_BUSOFF \| CAN_ERR_CNT` | |
//! | `State` active after bus-off | the node | `CAN_ERR_RESTARTED \| CAN_ERR_CNT` | |
//!
//! data\[6\] and data\[7\] carry the viewer's TEC and REC (saturated at 255). Other events give none.

use crate::net::canbus::{Counters, ErrorCause, ErrorState, Event, EventKind, Field, NodeId};

// linux/can/error.h, through libc
use libc::{
    CAN_ERR_ACK, CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_CNT, CAN_ERR_CRTL, CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
};
const CRTL_RX_WARNING: u8 = libc::CAN_ERR_CRTL_RX_WARNING as u8;
const CRTL_TX_WARNING: u8 = libc::CAN_ERR_CRTL_TX_WARNING as u8;
const CRTL_RX_PASSIVE: u8 = libc::CAN_ERR_CRTL_RX_PASSIVE as u8;
const CRTL_TX_PASSIVE: u8 = libc::CAN_ERR_CRTL_TX_PASSIVE as u8;
const CRTL_ACTIVE: u8 = libc::CAN_ERR_CRTL_ACTIVE as u8;
const PROT_BIT: u8 = libc::CAN_ERR_PROT_BIT as u8;
const PROT_FORM: u8 = libc::CAN_ERR_PROT_FORM as u8;
const PROT_STUFF: u8 = libc::CAN_ERR_PROT_STUFF as u8;
const PROT_TX: u8 = libc::CAN_ERR_PROT_TX as u8;

/// An error frame: class bits (without `CAN_ERR_FLAG`) and the 8 data bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinuxErrorFrame {
    pub class: u32,
    pub data: [u8; 8],
}

/// `CAN_ERR_PROT_LOC_*` of a field (`extended`: the frame has a 29-bit ID, where RTR has its
/// own location; in an 11-bit frame the kernel names it SRTR). r0/r1/FDF/res all map to RES0.
pub fn location(field: Field, extended: bool) -> u8 {
    use libc::*;
    (match field {
        Field::Sof => CAN_ERR_PROT_LOC_SOF,
        Field::Id(n) => match n {
            21..=28 => CAN_ERR_PROT_LOC_ID28_21,
            18..=20 => CAN_ERR_PROT_LOC_ID20_18,
            13..=17 => CAN_ERR_PROT_LOC_ID17_13,
            5..=12 => CAN_ERR_PROT_LOC_ID12_05,
            _ => CAN_ERR_PROT_LOC_ID04_00,
        },
        Field::Srr => CAN_ERR_PROT_LOC_SRTR,
        Field::Rtr if extended => CAN_ERR_PROT_LOC_RTR,
        Field::Rtr => CAN_ERR_PROT_LOC_SRTR,
        Field::Ide => CAN_ERR_PROT_LOC_IDE,
        Field::Reserved => CAN_ERR_PROT_LOC_RES0,
        Field::Dlc => CAN_ERR_PROT_LOC_DLC,
        Field::Data => CAN_ERR_PROT_LOC_DATA,
        Field::Crc => CAN_ERR_PROT_LOC_CRC_SEQ,
        Field::CrcDelimiter => CAN_ERR_PROT_LOC_CRC_DEL,
        Field::AckSlot => CAN_ERR_PROT_LOC_ACK,
        Field::AckDelimiter => CAN_ERR_PROT_LOC_ACK_DEL,
        Field::Eof => CAN_ERR_PROT_LOC_EOF,
        Field::Intermission => CAN_ERR_PROT_LOC_INTERM,
        // CAN FD fields have no location code
        Field::Brs | Field::Esi | Field::StuffCount => CAN_ERR_PROT_LOC_UNSPEC,
    }) as u8
}

fn stuffed(field: Field) -> bool {
    !matches!(
        field,
        Field::CrcDelimiter
            | Field::AckSlot
            | Field::AckDelimiter
            | Field::Eof
            | Field::Intermission
            | Field::StuffCount
    )
}

/// The error frame `viewer` reports for `ev`, with its counters `c` (as read from the bus
/// after the event), or `None` if the event is not an error report for that node.
pub fn error_frame(ev: &Event, viewer: NodeId, c: Counters) -> Option<LinuxErrorFrame> {
    let mut data = [0u8; 8];
    data[6] = c.tec.min(255) as u8;
    data[7] = c.rec.min(255) as u8;
    let class = match ev.kind {
        EventKind::Error {
            node,
            id,
            field,
            cause,
            ..
        } => {
            if c.is_bus_off() {
                return None;
            }
            data[3] = location(field, id.is_extended());
            let mut class = CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT;
            if node == viewer {
                data[2] = PROT_TX
                    | match cause {
                        ErrorCause::Bit => PROT_BIT,
                        ErrorCause::Ack => 0,
                    };
                if cause == ErrorCause::Ack {
                    class |= CAN_ERR_ACK;
                }
            } else {
                data[2] = if stuffed(field) {
                    PROT_STUFF
                } else {
                    PROT_FORM
                };
            }
            class
        }
        EventKind::State {
            node,
            state,
            tec,
            rec,
        } if node == viewer => {
            data[6] = tec.min(255) as u8;
            data[7] = rec.min(255) as u8;
            match state {
                ErrorState::Warning | ErrorState::Passive => {
                    let (limit, tx, rx) = if state == ErrorState::Warning {
                        (96, CRTL_TX_WARNING, CRTL_RX_WARNING)
                    } else {
                        (128, CRTL_TX_PASSIVE, CRTL_RX_PASSIVE)
                    };
                    data[1] = if tec >= limit { tx } else { 0 } | if rec >= limit { rx } else { 0 };
                    CAN_ERR_CRTL | CAN_ERR_CNT
                }
                ErrorState::BusOff => CAN_ERR_BUSOFF | CAN_ERR_CNT,
                ErrorState::Active if tec == 0 && rec == 0 && c.tec == 0 && c.rec == 0 => {
                    // back from bus-off (counters reset), or a warning that decayed to 0
                    CAN_ERR_RESTARTED | CAN_ERR_CNT
                }
                ErrorState::Active => {
                    data[1] = CRTL_ACTIVE;
                    CAN_ERR_CRTL | CAN_ERR_CNT
                }
            }
        }
        _ => return None,
    };
    Some(LinuxErrorFrame { class, data })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::canbus::Id;
    use socketcan::CanErrorFrame;
    use socketcan::errors::{ControllerProblems, ErrorCause as Cause, Location, ViolationTypes};

    /// Decode with socketcan's independent decoder.
    fn decode(f: LinuxErrorFrame) -> Vec<Cause> {
        CanErrorFrame::new_error(f.class, &f.data)
            .unwrap()
            .into_error()
            .causes()
            .copied()
            .collect()
    }

    fn counters(tec: u16, rec: u16) -> Counters {
        let mut c = Counters::default();
        c.tec = tec;
        c.rec = rec;
        c
    }

    #[test]
    fn a_bit_error_seen_by_the_transmitter_and_a_receiver() {
        let ev = Event {
            t: 0,
            kind: EventKind::Error {
                node: NodeId(0),
                tag: 0,
                id: Id::Standard(0x123),
                bit: 30,
                field: Field::Data,
                cause: ErrorCause::Bit,
            },
        };
        let tx = decode(error_frame(&ev, NodeId(0), counters(8, 0)).unwrap());
        assert!(tx.contains(&Cause::Protocol {
            types: ViolationTypes::BIT | ViolationTypes::TX,
            location: Location::DataSection
        }));
        assert!(tx.contains(&Cause::BusError));
        assert!(tx.contains(&Cause::Counters { tx: 8, rx: 0 }));
        let rx = decode(error_frame(&ev, NodeId(1), counters(0, 1)).unwrap());
        assert!(rx.contains(&Cause::Protocol {
            types: ViolationTypes::STUFF,
            location: Location::DataSection
        }));
        assert!(rx.contains(&Cause::Counters { tx: 0, rx: 1 }));
    }

    #[test]
    fn ack_errors_and_id_locations() {
        let ev = |field, cause, id| Event {
            t: 0,
            kind: EventKind::Error {
                node: NodeId(2),
                tag: 0,
                id,
                bit: 0,
                field,
                cause,
            },
        };
        let a = decode(
            error_frame(
                &ev(Field::AckSlot, ErrorCause::Ack, Id::Standard(1)),
                NodeId(2),
                counters(16, 0),
            )
            .unwrap(),
        );
        assert!(a.contains(&Cause::NoAck), "{a:?}");
        let loc = |f, ext| {
            let id = if ext {
                Id::Extended(5)
            } else {
                Id::Standard(5)
            };
            match decode(
                error_frame(&ev(f, ErrorCause::Bit, id), NodeId(9), counters(0, 1)).unwrap(),
            )
            .into_iter()
            .find_map(|c| match c {
                Cause::Protocol { location, .. } => Some(location),
                _ => None,
            }) {
                Some(l) => l,
                None => panic!("no protocol cause"),
            }
        };
        assert_eq!(loc(Field::Id(28), false), Location::Id2821);
        assert_eq!(loc(Field::Id(18), false), Location::Id2018);
        assert_eq!(loc(Field::Id(3), true), Location::Id0400);
        assert_eq!(loc(Field::Rtr, false), Location::SubstituteRtr);
        assert_eq!(loc(Field::Rtr, true), Location::Rtr);
        assert_eq!(loc(Field::Eof, false), Location::EndOfFrame);
        assert_eq!(loc(Field::Crc, false), Location::CrcSequence);
        // a receiver sees a flag in EOF as a form error
        let f = error_frame(
            &ev(Field::Eof, ErrorCause::Bit, Id::Standard(5)),
            NodeId(0),
            counters(0, 1),
        )
        .unwrap();
        assert!(decode(f).contains(&Cause::Protocol {
            types: ViolationTypes::FORM,
            location: Location::EndOfFrame
        }));
    }

    #[test]
    fn state_changes() {
        let st = |state, tec, rec| Event {
            t: 0,
            kind: EventKind::State {
                node: NodeId(1),
                state,
                tec,
                rec,
            },
        };
        let f = |e: Event, c| decode(error_frame(&e, NodeId(1), c).unwrap());
        assert!(
            f(st(ErrorState::Warning, 96, 0), counters(96, 0))
                .contains(&Cause::Controller(ControllerProblems::TX_WARNING))
        );
        assert!(
            f(st(ErrorState::Passive, 0, 128), counters(0, 128))
                .contains(&Cause::Controller(ControllerProblems::RX_PASSIVE))
        );
        assert!(f(st(ErrorState::BusOff, 256, 3), counters(256, 3)).contains(&Cause::BusOff));
        assert!(f(st(ErrorState::Active, 0, 0), Counters::default()).contains(&Cause::Restarted));
        assert!(
            f(st(ErrorState::Active, 95, 0), counters(95, 0))
                .contains(&Cause::Controller(ControllerProblems::ACTIVE))
        );
        // another node's state change is not this node's report
        assert_eq!(
            error_frame(&st(ErrorState::BusOff, 256, 0), NodeId(0), counters(0, 0)),
            None
        );
    }
}
