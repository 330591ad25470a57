//! Error frames and fault confinement on the bus: a failed transmission, TEC/REC of every
//! node, state changes, bus-off (with its queue policy) and the three ways back.

use super::{Activity, Bus, BusOffQueue, DropReason, ErrorCause, Event, EventKind, NodeId, Tx};
use crate::net::canbus::fault::{ErrorState, RECOVERY_SEQUENCES, Recovery};
use crate::net::canbus::inject::{ERROR_DELIMITER_BITS, SUSPEND_BITS};
use crate::net::canbus::timing::{INTERMISSION_BITS, field_of_bit};

impl Bus {
    pub(super) fn recovery_time(&self, run_start: u64, need: u64) -> u64 {
        let ps = need.saturating_mul(self.sequence_ps);
        run_start.saturating_add(ps.div_ceil(1000))
    }

    /// The recessive run ends at `t` (a SOF): count its 11-bit sequences for recovering nodes.
    pub(super) fn close_recessive(&mut self, t: u64) {
        if let Some(r) = self.recessive_since.take()
            && self.auto_recovering > 0
        {
            let seqs = (t - r).saturating_mul(1000) / self.sequence_ps;
            for n in &mut self.nodes {
                if n.recover_need > 0 {
                    n.recover_need = n.recover_need.saturating_sub(seqs).max(1);
                }
            }
        }
    }

    pub(super) fn on_error(&mut self, tx: Tx, bit: u32, te: u64, cause: ErrorCause) {
        let n = usize::from(tx.node);
        let flag = self.timing.nominal_ns(self.flag_bits);
        let until = te
            + self
                .timing
                .nominal_ns(self.flag_bits + ERROR_DELIMITER_BITS + INTERMISSION_BITS);
        let (tag, id, frame, esi) = {
            let e = self.nodes[n].queue.get(tx.slot);
            (e.tag, e.id(), e.frame, e.bits_passive)
        };
        self.events.push_back(Event {
            t: te,
            kind: EventKind::Error {
                node: NodeId(tx.node),
                tag,
                id,
                bit,
                field: field_of_bit(&frame, esi, tx.bits, bit),
                cause,
            },
        });
        self.nodes[n].counters.tx_error(cause == ErrorCause::Ack);
        self.nodes[n].stats.tx_errors += 1;
        for r in 0..self.nodes.len() {
            if r != n && !self.nodes[r].counters.is_bus_off() {
                self.nodes[r].counters.rx_error();
                self.nodes[r].stats.rx_errors += 1;
                self.rec_dirty = true;
                self.note_state(r, te);
            }
        }
        if self.nodes[n].spec.one_shot {
            self.nodes[n].queue.remove(tx.slot);
            self.refresh_head(n);
            self.nodes[n].stats.one_shot_drops += 1;
            self.drop_event(te, tx.node, tag, id, DropReason::OneShot);
        }
        self.note_state(n, te);
        if self.nodes[n].counters.state() == ErrorState::Passive {
            self.suspend[n] = until + self.timing.nominal_ns(SUSPEND_BITS);
        }
        self.refresh_head(n);
        self.stats.error_frames += 1;
        self.stats.busy_ns += until - tx.start;
        self.stats.error_ns += until - tx.start;
        self.recessive_since = Some(te + flag);
        self.activity = Activity::Busy { until };
    }

    /// Report a state change of node `n` at `t`, and go bus-off if it did.
    pub(super) fn note_state(&mut self, n: usize, t: u64) {
        let s = self.nodes[n].counters.state();
        if s == self.nodes[n].state {
            return;
        }
        self.nodes[n].state = s;
        let c = self.nodes[n].counters;
        self.events.push_back(Event {
            t,
            kind: EventKind::State {
                node: NodeId(n as u16),
                state: s,
                tec: c.tec,
                rec: c.rec,
            },
        });
        if s == ErrorState::BusOff {
            self.enter_bus_off(n, t);
        }
    }

    pub(super) fn enter_bus_off(&mut self, n: usize, t: u64) {
        self.on_bus -= 1;
        self.heads[n] = u64::MAX;
        self.ready[n] = u64::MAX;
        let node = &mut self.nodes[n];
        node.stats.bus_offs += 1;
        match node.spec.recovery {
            Recovery::Auto => {
                node.recover_need = RECOVERY_SEQUENCES;
                self.auto_recovering += 1;
            }
            Recovery::RestartMs { ms } => {
                node.restart_at = t.saturating_add(u64::from(ms) * 1_000_000);
                self.restart_due = self.restart_due.min(node.restart_at);
            }
            Recovery::Manual => {}
        }
        if node.spec.on_bus_off == BusOffQueue::Drop {
            let events = &mut self.events;
            let stats = &mut node.stats;
            node.queue.drain(|e| {
                stats.bus_off_drops += 1;
                events.push_back(Event {
                    t,
                    kind: EventKind::Dropped {
                        node: NodeId(n as u16),
                        tag: e.tag,
                        id: e.id(),
                        reason: DropReason::BusOff,
                    },
                });
            });
        }
    }

    pub(super) fn recover(&mut self, n: usize, t: u64) {
        self.touch();
        let node = &mut self.nodes[n];
        if !node.counters.is_bus_off() {
            return;
        }
        if node.recover_need > 0 {
            self.auto_recovering -= 1;
        }
        node.recover_need = 0;
        node.restart_at = u64::MAX;
        self.suspend[n] = 0;
        node.counters.reset();
        self.on_bus += 1;
        self.refresh_head(n);
        self.restart_due = self
            .nodes
            .iter()
            .map(|n| n.restart_at)
            .min()
            .unwrap_or(u64::MAX);
        self.note_state(n, t);
    }
}
