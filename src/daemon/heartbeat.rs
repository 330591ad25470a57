//! A node's STATUS heartbeat (docs/protocol.md).

use super::bus::{Bus, BusLog};
use super::link::LinkWatch;
use std::time::{Duration, Instant};

/// A node's STATUS heartbeat: sent every `can.heartbeat` and at once when the
/// node's state changes; the counters go on the wire mod 2^16 (docs/protocol.md).
pub struct Heartbeat {
    node: crate::can::NodeKind,
    every: Duration,
    next: crate::rt::MonoTime,
    seq: u8,
    last: crate::can::NodeState,
}

impl Heartbeat {
    /// The first STATUS is due at once.
    pub fn new(node: crate::can::NodeKind, every_s: f64) -> Self {
        Heartbeat {
            node,
            every: Duration::from_secs_f64(every_s.max(0.0)),
            next: crate::rt::MonoTime::now(),
            seq: 0,
            last: crate::can::NodeState::Init,
        }
    }

    pub fn every(&self) -> Duration {
        self.every
    }

    /// The state the last STATUS carried (`Init` before the first).
    pub fn last_state(&self) -> crate::can::NodeState {
        self.last
    }

    /// A STATUS is due: the period is over or the state changed.
    pub fn due(&self, state: crate::can::NodeState) -> bool {
        crate::rt::MonoTime::now() >= self.next || state != self.last
    }

    /// Send one STATUS now, with the link's INTERFACE_DOWN added to `faults`, into
    /// the candump log; the send result goes to `link` (a failed send can be the
    /// first sign of an outage). Starts the next period.
    #[allow(clippy::too_many_arguments)]
    pub fn send(
        &mut self,
        bus: &impl Bus,
        map: &crate::can::IdMap,
        log: &mut BusLog,
        link: &mut LinkWatch,
        state: crate::can::NodeState,
        faults: u16,
        rejected: u64,
        lost: u64,
    ) {
        let faults = faults | link.status_faults(Instant::now());
        let st = crate::can::Status {
            node: self.node,
            seq: self.seq,
            state,
            faults,
            rejected: rejected as u16,
            lost: lost as u16,
        };
        if let Ok(f) = st.encode(map) {
            let r = bus.send(&f);
            link.on_send(&r);
            if let Ok(info) = r {
                log.tx(info.t_tx_ns, &f);
            }
        }
        self.seq = self.seq.wrapping_add(1);
        self.last = state;
        self.next = crate::rt::MonoTime::now().plus(self.every);
    }
}
