//! The event loop of the bus: background releases, queueing, arbitration (with the SOF-bit
//! window), transmission and delivery. Every instant is processed in a fixed order
//! ([`Bus::step`]), which the sequence test (tests/canbus_sequence.rs) pins.

use super::{Activity, Bus, DropReason, ErrorCause, Event, EventKind, NodeId, SubmitError, Tx};
use crate::net::canbus::fault::ErrorState;
use crate::net::canbus::frame::{Frame, Id};
use crate::net::canbus::inject::SUSPEND_BITS;
use crate::net::canbus::queue::QueueOrder;
use crate::net::canbus::timing::{EOF_BITS, INTERMISSION_BITS, frame_bits};

impl Bus {
    pub(super) fn run(&mut self, limit: u64, inclusive: bool) {
        while let Some(e) = self.next_event_time() {
            if e > limit || (!inclusive && e == limit) {
                break;
            }
            self.step(e);
        }
        self.confirm_before(limit);
    }

    /// Run like [`Bus::advance_to`], but stop after the first processed instant that produced
    /// an event for which `stop` is true; returns that instant (the bus time then), or `None`
    /// if it reached `t`. A simulator that only reacts to its own frames lets background
    /// traffic run through in one call: `advance_until(t, |e| !is_background(e))`.
    pub fn advance_until(&mut self, t: u64, mut stop: impl FnMut(&Event) -> bool) -> Option<u64> {
        if t < self.now {
            return None;
        }
        while let Some(e) = self.next_event_time() {
            if e > t {
                break;
            }
            let mark = self.events.len();
            self.step(e);
            if self.events.range(mark..).any(&mut stop) {
                self.now = e;
                return Some(e);
            }
        }
        self.confirm_before(t);
        self.now = t;
        None
    }

    /// Emit the `Start` event of the current transmission if its arbitration window ended
    /// before `t`.
    #[inline]
    pub(super) fn confirm_before(&mut self, t: u64) {
        if let Activity::Tx(tx) = &mut self.activity
            && !tx.confirmed
            && tx.window_end < t
        {
            tx.confirmed = true;
            if !self.report_starts {
                return;
            }
            let (n, slot, start) = (tx.node, tx.slot, tx.start);
            let e = self.nodes[usize::from(n)].queue.get(slot);
            self.events.push_back(Event {
                t: start,
                kind: EventKind::Start {
                    node: NodeId(n),
                    tag: e.tag,
                    id: e.id(),
                    attempt: e.attempts,
                },
            });
        }
    }

    /// Everything due at `e`, in a fixed order: background releases, restarts, the end of
    /// the current activity, recoveries, then a SOF if the bus is idle.
    pub(super) fn step(&mut self, e: u64) {
        self.touch();
        self.confirm_before(e);
        while self.traffic.next_time() == Some(e) {
            let mut frame = self.scratch;
            if let Some((node, tag)) = self.traffic.pop_into(&mut frame) {
                let _ = self.enqueue(node, &frame, tag, e);
            }
        }
        if self.restart_due <= e {
            for n in 0..self.nodes.len() {
                if self.nodes[n].restart_at <= e {
                    self.recover(n, e);
                }
            }
        }
        match self.activity {
            Activity::Tx(tx) => match tx.error {
                Some((bit, te, cause)) if te <= e => self.on_error(tx, bit, te, cause),
                None if tx.eof <= e => self.on_delivered(tx),
                _ => {}
            },
            Activity::Busy { until } if until <= e => {
                self.activity = Activity::Idle { since: until };
            }
            _ => {}
        }
        if self.auto_recovering > 0
            && let Some(r) = self.recessive_since
        {
            for n in 0..self.nodes.len() {
                let need = self.nodes[n].recover_need;
                if need > 0 && self.recovery_time(r, need) <= e {
                    self.recover(n, e);
                }
            }
        }
        if let Activity::Idle { since } = self.activity
            && self.ready_at(since).is_some_and(|a| a <= e)
        {
            self.close_recessive(e);
            self.arbitrate(e);
        }
    }

    /// When an idle bus (idle since `since`) next starts a frame, with the queues as they are.
    #[inline]
    pub(super) fn ready_at(&self, since: u64) -> Option<u64> {
        let r = self.ready.iter().copied().min().unwrap_or(u64::MAX);
        (r != u64::MAX).then(|| r.max(since))
    }

    /// Refresh what node `n` offers to arbitration and when.
    #[inline]
    pub(super) fn refresh_head(&mut self, n: usize) {
        let node = &self.nodes[n];
        (self.heads[n], self.ready[n]) = match node.queue.head() {
            Some(slot) if !node.counters.is_bus_off() => (
                node.queue.get(slot).key,
                self.suspend[n].max(node.queue.nonempty_since()),
            ),
            _ => (u64::MAX, u64::MAX),
        };
    }

    pub(super) fn drop_event(&mut self, t: u64, n: u16, tag: u64, id: Id, reason: DropReason) {
        self.events.push_back(Event {
            t,
            kind: EventKind::Dropped {
                node: NodeId(n),
                tag,
                id,
                reason,
            },
        });
    }

    pub(super) fn enqueue(
        &mut self,
        n: u16,
        frame: &Frame,
        tag: u64,
        t: u64,
    ) -> Result<(), SubmitError> {
        self.touch();
        let node = &mut self.nodes[usize::from(n)];
        let id = frame.id();
        let background = crate::net::canbus::traffic::traffic_source(tag).is_some();
        if node.counters.is_bus_off() {
            node.stats.bus_off_drops += 1;
            if background {
                self.drop_event(t, n, tag, id, DropReason::BusOff);
            }
            return Err(SubmitError::BusOff(n));
        }
        let depth = node.queue.depth();
        let pushed = if node.queue.len() < depth {
            let passive = node.counters.state() == ErrorState::Passive;
            let bits = frame_bits(frame, self.length, passive);
            node.queue.push(frame, tag, t, bits, passive)
        } else {
            None
        };
        match pushed {
            Some(_) => {
                node.stats.queued += 1;
                let key = frame.arbitration_key();
                let h = &mut self.heads[usize::from(n)];
                if node.queue.order() == QueueOrder::Priority {
                    *h = (*h).min(key);
                } else if node.queue.len() == 1 {
                    *h = key;
                }
                if node.queue.len() == 1 {
                    self.ready[usize::from(n)] = self.suspend[usize::from(n)].max(t);
                }
                if let Activity::Tx(tx) = self.activity
                    && !tx.confirmed
                    && t <= tx.window_end
                {
                    // queued during the SOF bit: it takes part in this arbitration
                    self.arbitrate(tx.start);
                }
                Ok(())
            }
            None => {
                node.stats.queue_full += 1;
                if background {
                    self.drop_event(t, n, tag, id, DropReason::QueueFull);
                }
                Err(SubmitError::QueueFull { node: n, depth })
            }
        }
    }

    /// Choose the winner among the frames pending now for the SOF sent at `e` (again, if a
    /// frame was queued during the SOF bit: then the current pick may be replaced).
    pub(super) fn arbitrate(&mut self, e: u64) {
        // lowest key, then lowest node index: one minimum over key·2^11 + index, without
        // branches (keys < 2^35, nodes ≤ 1024); a second pass finds a tie
        const NONE: u64 = u64::MAX >> 11;
        let eligible = |(&k, &s): (&u64, &u64)| if s <= e { k.min(NONE) } else { NONE };
        let pick = self
            .heads
            .iter()
            .zip(&self.suspend)
            .map(eligible)
            .enumerate()
            .map(|(i, k)| (k << 11) | i as u64)
            .min()
            .unwrap_or(u64::MAX);
        let best = pick >> 11;
        let win = if best >= NONE {
            usize::MAX
        } else {
            (pick & 0x7FF) as usize
        };
        let tie = || {
            self.heads
                .iter()
                .zip(&self.suspend)
                .map(eligible)
                .filter(|&k| k == best)
                .count()
                > 1
        };
        let Some(slot) = self.nodes.get(win).and_then(|n| n.queue.head()) else {
            // cannot happen (the node that started SOF still has its frame); stay consistent
            if !matches!(self.activity, Activity::Tx(_)) {
                self.activity = Activity::Idle { since: e };
            }
            return;
        };
        if let Activity::Tx(tx) = self.activity {
            if (usize::from(tx.node), tx.slot) == (win, slot) {
                return;
            }
            // the earlier pick lost after all: this was not an attempt
            self.nodes[usize::from(tx.node)]
                .queue
                .get_mut(tx.slot)
                .attempts -= 1;
        } else if tie() {
            self.stats.collisions += 1;
        }
        self.start_tx(win, slot, e);
    }

    pub(super) fn start_tx(&mut self, n: usize, slot: u32, e: u64) {
        let length = self.length;
        let node = &mut self.nodes[n];
        let passive = node.counters.state() == ErrorState::Passive;
        let entry = node.queue.get_mut(slot);
        if entry.frame.is_fd() && entry.bits_passive != passive {
            entry.bits = frame_bits(&entry.frame, length, passive);
            entry.bits_passive = passive;
        }
        entry.attempts += 1;
        let bits = entry.bits;
        let total = bits.total();
        let eof = e + self.timing.offset_of_bit(bits, total - INTERMISSION_BITS);
        let idle_at = e + self.timing.frame_ns(bits);
        let mut error = self
            .injector
            .first_error(n as u16, e, bits, &self.timing)
            .map(|k| (k, ErrorCause::Bit));
        if self.on_bus <= 1 {
            // nobody acknowledges: ACK error at the ACK slot
            let ack_slot = total - INTERMISSION_BITS - EOF_BITS - 2;
            if error.is_none_or(|(k, _)| k > ack_slot) {
                error = Some((ack_slot, ErrorCause::Ack));
            }
        }
        let error = error.map(|(k, c)| (k, e + self.timing.offset_of_bit(bits, k + 1), c));
        self.activity = Activity::Tx(Tx {
            node: n as u16,
            slot,
            start: e,
            bits,
            eof,
            idle_at,
            error,
            window_end: e + self.timing.nominal_ns(1).max(1) - 1,
            confirmed: false,
        });
    }

    pub(super) fn on_delivered(&mut self, tx: Tx) {
        let n = usize::from(tx.node);
        let entry = self.nodes[n].queue.remove(tx.slot);
        {
            let node = &mut self.nodes[n];
            node.counters.tx_ok();
            node.stats.sent += 1;
            if node.counters.state() == ErrorState::Passive {
                self.suspend[n] = tx.idle_at + self.timing.nominal_ns(SUSPEND_BITS);
            }
        }
        self.refresh_head(n);
        self.events.push_back(Event {
            t: tx.eof,
            kind: EventKind::Delivered {
                node: NodeId(tx.node),
                tag: entry.tag,
                frame: entry.frame,
                queued: entry.queued,
                start: tx.start,
            },
        });
        self.note_state(n, tx.eof);
        if self.rec_dirty {
            let mut dirty = false;
            for r in 0..self.nodes.len() {
                if r == n || self.nodes[r].counters.is_bus_off() {
                    continue;
                }
                self.nodes[r].counters.rx_ok();
                dirty |= self.nodes[r].counters.rec > 0;
                self.note_state(r, tx.eof);
            }
            self.rec_dirty = dirty;
        }
        self.stats.frames += 1;
        self.stats.busy_ns += tx.idle_at - tx.start;
        // ACK delimiter, EOF and intermission are recessive
        self.recessive_since = Some(tx.eof - self.timing.nominal_ns(EOF_BITS + 1));
        self.activity = Activity::Busy { until: tx.idle_at };
    }
}
