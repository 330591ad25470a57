//! A node's transmit queue: priority-ordered or FIFO, with a fixed depth.
//!
//! Real controllers differ: a controller with several TX mailboxes sent in ID order (or a
//! driver that sorts) behaves as [`QueueOrder::Priority`]; a Linux SocketCAN node behaves as
//! [`QueueOrder::Fifo`] (qdisc `pfifo_fast`, default `txqueuelen` 10, then usually one
//! mailbox), so only its oldest frame takes part in arbitration and a high-priority frame
//! waits behind the node's low-priority ones (priority inversion; Davis, Kollmann, Pollex,
//! Slomka, *Controller Area Network (CAN) Schedulability Analysis with FIFO queues*, ECRTS
//! 2011).
//!
//! Storage is allocated once, for `depth` frames; push, pop and removal never allocate.

use std::collections::VecDeque;

use super::frame::{Frame, Id};
use super::timing::FrameBits;

/// How a node chooses the frame it offers to arbitration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueueOrder {
    /// The pending frame with the lowest arbitration key (highest priority).
    #[default]
    Priority,
    /// The oldest pending frame.
    Fifo,
}

/// Largest queue depth a node may have.
pub const MAX_DEPTH: usize = 65_536;

/// A pending frame.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Entry {
    pub frame: Frame,
    pub tag: u64,
    /// Time it was queued, ns.
    pub queued: u64,
    pub key: u64,
    /// Length as computed for `bits_passive` (ESI recessive or not).
    pub bits: FrameBits,
    pub bits_passive: bool,
    /// Transmission attempts so far (an attempt ends in an error or a delivery).
    pub attempts: u32,
    seq: u64,
}

impl Entry {
    pub fn new(frame: Frame, tag: u64, queued: u64, bits: FrameBits, bits_passive: bool) -> Self {
        Entry {
            key: frame.arbitration_key(),
            frame,
            tag,
            queued,
            bits,
            bits_passive,
            attempts: 0,
            seq: 0,
        }
    }
    pub fn id(&self) -> Id {
        self.frame.id()
    }
}

/// Priority order of an entry: arbitration key, then queueing order.
fn prio_key(e: &Entry) -> u128 {
    (u128::from(e.key) << 64) | u128::from(e.seq)
}

#[derive(Debug)]
pub(crate) struct TxQueue {
    order: QueueOrder,
    depth: usize,
    slots: Vec<Entry>,
    free: Vec<u32>,
    /// Priority order: (key << 64 | seq, slot) sorted descending, the head is the last element.
    prio: Vec<(u128, u32)>,
    /// FIFO order: slots, oldest first.
    fifo: VecDeque<u32>,
    seq: u64,
    /// When the queue last went from empty to non-empty, ns.
    nonempty_since: u64,
}

impl TxQueue {
    pub fn new(order: QueueOrder, depth: usize) -> Self {
        let depth = depth.clamp(1, MAX_DEPTH);
        let blank = Entry::new(
            Frame::data(Id::Standard(0), &[]).expect("empty frame"),
            0,
            0,
            FrameBits::default(),
            false,
        );
        TxQueue {
            order,
            depth,
            slots: vec![blank; depth],
            free: (0..depth as u32).rev().collect(),
            prio: Vec::with_capacity(if order == QueueOrder::Priority {
                depth
            } else {
                0
            }),
            fifo: VecDeque::with_capacity(if order == QueueOrder::Fifo { depth } else { 0 }),
            seq: 0,
            nonempty_since: 0,
        }
    }

    pub fn order(&self) -> QueueOrder {
        self.order
    }
    pub fn depth(&self) -> usize {
        self.depth
    }
    pub fn len(&self) -> usize {
        self.depth - self.free.len()
    }
    #[cfg(test)]
    pub fn is_empty(&self) -> bool {
        self.free.len() == self.depth
    }
    pub fn nonempty_since(&self) -> u64 {
        self.nonempty_since
    }

    /// Queue `frame` (with its length `bits` for `bits_passive`) at time `t`, written in
    /// place; its slot, or `None` if the queue is full.
    pub fn push(
        &mut self,
        frame: &Frame,
        tag: u64,
        t: u64,
        bits: FrameBits,
        bits_passive: bool,
    ) -> Option<u32> {
        let slot = self.free.pop()?;
        if self.free.len() + 1 == self.depth {
            self.nonempty_since = t;
        }
        self.seq += 1;
        let e = &mut self.slots[slot as usize];
        e.frame = *frame;
        e.tag = tag;
        e.queued = t;
        e.key = frame.arbitration_key();
        e.bits = bits;
        e.bits_passive = bits_passive;
        e.attempts = 0;
        e.seq = self.seq;
        let order = prio_key(e);
        match self.order {
            QueueOrder::Priority => {
                let pos = self
                    .prio
                    .binary_search_by(|p| order.cmp(&p.0))
                    .unwrap_or_else(|p| p);
                self.prio.insert(pos, (order, slot));
            }
            QueueOrder::Fifo => self.fifo.push_back(slot),
        }
        Some(slot)
    }

    /// The slot this node offers to arbitration.
    #[inline]
    pub fn head(&self) -> Option<u32> {
        match self.order {
            QueueOrder::Priority => self.prio.last().map(|p| p.1),
            QueueOrder::Fifo => self.fifo.front().copied(),
        }
    }

    #[inline]
    pub fn get(&self, slot: u32) -> &Entry {
        &self.slots[slot as usize]
    }
    #[inline]
    pub fn get_mut(&mut self, slot: u32) -> &mut Entry {
        &mut self.slots[slot as usize]
    }

    /// Remove the entry in `slot` (which must be queued).
    pub fn remove(&mut self, slot: u32) -> Entry {
        let e = self.slots[slot as usize];
        match self.order {
            QueueOrder::Priority => {
                if self.prio.last().is_some_and(|p| p.1 == slot) {
                    self.prio.pop();
                } else if let Ok(i) = self.prio.binary_search_by(|p| prio_key(&e).cmp(&p.0)) {
                    self.prio.remove(i);
                }
            }
            QueueOrder::Fifo => {
                if self.fifo.front() == Some(&slot) {
                    self.fifo.pop_front();
                } else if let Some(i) = self.fifo.iter().position(|&s| s == slot) {
                    self.fifo.remove(i);
                }
            }
        }
        self.free.push(slot);
        e
    }

    /// Remove every entry, in queue order, handing each to `f`.
    pub fn drain(&mut self, mut f: impl FnMut(Entry)) {
        while let Some(slot) = self.head() {
            f(self.remove(slot));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    impl TxQueue {
        fn push_entry(&mut self, e: Entry, t: u64) -> Option<u32> {
            self.push(&e.frame, e.tag, t, e.bits, e.bits_passive)
        }
    }

    fn entry(id: u32) -> Entry {
        let f = Frame::data(Id::Standard(id as u16), &[1]).unwrap();
        Entry::new(f, u64::from(id), 0, FrameBits::default(), false)
    }

    #[test]
    fn priority_offers_the_lowest_id_fifo_the_oldest() {
        let mut p = TxQueue::new(QueueOrder::Priority, 4);
        let mut f = TxQueue::new(QueueOrder::Fifo, 4);
        for id in [0x300, 0x100, 0x200] {
            p.push_entry(entry(id), 0).unwrap();
            f.push_entry(entry(id), 0).unwrap();
        }
        assert_eq!(p.get(p.head().unwrap()).tag, 0x100);
        assert_eq!(f.get(f.head().unwrap()).tag, 0x300);
        // equal keys leave in push order
        let mut q = TxQueue::new(QueueOrder::Priority, 4);
        let mut a = entry(0x100);
        a.tag = 1;
        let mut b = entry(0x100);
        b.tag = 2;
        q.push_entry(a, 0).unwrap();
        q.push_entry(b, 0).unwrap();
        assert_eq!(q.remove(q.head().unwrap()).tag, 1);
        assert_eq!(q.remove(q.head().unwrap()).tag, 2);
    }

    #[test]
    fn depth_and_removal_of_a_non_head_entry() {
        let mut p = TxQueue::new(QueueOrder::Priority, 2);
        let s1 = p.push_entry(entry(0x200), 5).unwrap();
        assert_eq!(p.nonempty_since(), 5);
        p.push_entry(entry(0x100), 6).unwrap();
        assert!(p.push_entry(entry(0x050), 7).is_none());
        assert_eq!(p.len(), 2);
        // the frame being sent (0x200) is not the head any more; remove it by slot
        assert_eq!(p.remove(s1).tag, 0x200);
        assert_eq!(p.get(p.head().unwrap()).tag, 0x100);
        let mut order = vec![];
        p.push_entry(entry(0x010), 9).unwrap();
        p.drain(|e| order.push(e.tag));
        assert_eq!(order, [0x010, 0x100]);
        assert!(p.is_empty());
        p.push_entry(entry(0x010), 11).unwrap();
        assert_eq!(p.nonempty_since(), 11);
    }
}
