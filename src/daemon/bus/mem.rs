//! The in-memory bus of the shells' host tests ([`MemNet`], [`MemBus`]): it
//! behaves like a vcan (see the parent module).

use super::*;
use crate::can::{ErrorReport, Received, now_realtime_ns};
use crate::rt::MonoTime;
use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Instant;

/// In-process CAN interfaces for host tests: create sockets with
/// [`MemNet::open`], take interfaces down and up, inject error frames.
#[derive(Clone, Debug, Default)]
pub struct MemNet(Arc<Shared>);

#[derive(Debug, Default)]
struct Shared {
    state: Mutex<NetState>,
    changed: Condvar,
}

#[derive(Debug, Default)]
struct NetState {
    /// Interface name → up.
    up: HashMap<String, bool>,
    sockets: Vec<Endpoint>,
    /// Frames sent per interface (what a `candump` would see).
    sent: HashMap<String, Vec<Received>>,
    /// Interfaces whose transmit queue is full (every send: ENOBUFS).
    tx_full: HashMap<String, bool>,
}

#[derive(Debug)]
struct Endpoint {
    ifname: String,
    filters: Option<Vec<(u32, u32)>>,
    recv_own: bool,
    queue: VecDeque<RxEvent>,
    open: bool,
}

/// SocketCAN filter semantics: `(id & mask) == (filter_id & mask)` on the
/// id word with the EFF/RTR flags.
fn passes(filters: &Option<Vec<(u32, u32)>>, f: &WireFrame) -> bool {
    let Some(list) = filters else {
        return true;
    };
    let mut word = f.raw_id();
    if f.is_extended() {
        word |= 0x8000_0000;
    }
    if f.rtr {
        word |= 0x4000_0000;
    }
    list.iter().any(|&(id, mask)| word & mask == id & mask)
}

impl MemNet {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, NetState> {
        self.0.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A socket on `ifname` (created up if new) with `role`'s ID filters.
    pub fn open(&self, ifname: &str, role: &BusRole) -> MemBus {
        let o = role.options(ifname);
        self.open_with(ifname, o.filters, o.recv_own)
    }

    /// A socket on `ifname` with kernel-style filters (`None`: everything).
    pub fn open_filtered(&self, ifname: &str, filters: Option<Vec<(u32, u32)>>) -> MemBus {
        self.open_with(ifname, filters, false)
    }

    /// ... and its own frames back (`recv_own`, marked [`Received::own`]).
    pub fn open_with(
        &self,
        ifname: &str,
        filters: Option<Vec<(u32, u32)>>,
        recv_own: bool,
    ) -> MemBus {
        let mut st = self.lock();
        st.up.entry(ifname.to_string()).or_insert(true);
        st.sockets.push(Endpoint {
            ifname: ifname.to_string(),
            filters,
            recv_own,
            queue: VecDeque::new(),
            open: true,
        });
        MemBus {
            net: self.clone(),
            ix: st.sockets.len() - 1,
            ifname: ifname.to_string(),
        }
    }

    /// `ip link set <ifname> up|down`.
    pub fn set_up(&self, ifname: &str, up: bool) {
        self.lock().up.insert(ifname.to_string(), up);
        self.0.changed.notify_all();
    }

    /// Make the transmit queue of `ifname` full (every send fails as with
    /// ENOBUFS: `try_send` gives `Ok(None)`, `send` `TxQueueFull`) or not.
    pub fn set_tx_full(&self, ifname: &str, full: bool) {
        self.lock().tx_full.insert(ifname.to_string(), full);
    }

    /// An error frame every socket on `ifname` receives.
    pub fn inject_error(&self, ifname: &str, class: u32, data: [u8; 8]) {
        let t = now_realtime_ns();
        let mut st = self.lock();
        for s in st
            .sockets
            .iter_mut()
            .filter(|s| s.open && s.ifname == ifname)
        {
            s.queue
                .push_back(RxEvent::Error(ErrorReport::new(class, data, t)));
        }
        drop(st);
        self.0.changed.notify_all();
    }

    /// Every frame sent on `ifname` so far, with its send time.
    pub fn sent(&self, ifname: &str) -> Vec<Received> {
        self.lock().sent.get(ifname).cloned().unwrap_or_default()
    }
}

/// One in-memory socket ([`MemNet::open`]); closed when dropped.
#[derive(Debug)]
pub struct MemBus {
    net: MemNet,
    ix: usize,
    ifname: String,
}

impl Drop for MemBus {
    fn drop(&mut self) {
        let mut st = self.net.lock();
        st.sockets[self.ix].open = false;
        st.sockets[self.ix].queue.clear();
    }
}

impl MemBus {
    fn down(&self) -> SocketError {
        SocketError::InterfaceDown {
            ifname: self.ifname.clone(),
        }
    }

    /// Wait on the network until `ready` or `until` (None: forever).
    fn wait_for<'a>(
        &'a self,
        mut st: MutexGuard<'a, NetState>,
        until: Option<Instant>,
        ready: impl Fn(&NetState) -> bool,
    ) -> (MutexGuard<'a, NetState>, bool) {
        loop {
            if ready(&st) {
                return (st, true);
            }
            let now = Instant::now();
            match until {
                Some(u) if now >= u => return (st, false),
                Some(u) => {
                    st = self
                        .net
                        .0
                        .changed
                        .wait_timeout(st, u - now)
                        .unwrap_or_else(|p| p.into_inner())
                        .0
                }
                None => {
                    st = self
                        .net
                        .0
                        .changed
                        .wait(st)
                        .unwrap_or_else(|p| p.into_inner())
                }
            }
        }
    }

    fn readable(&self, st: &NetState) -> bool {
        !st.sockets[self.ix].queue.is_empty() || st.up.get(&self.ifname) != Some(&true)
    }
}

/// The alarm of a [`MemBus`]: a monotonic time the wait ends at.
#[derive(Debug, Default)]
pub struct MemAlarm(Option<u64>);

impl Alarm for MemAlarm {
    fn arm(&mut self, t: Option<u64>) -> io::Result<()> {
        self.0 = t;
        Ok(())
    }
    fn armed(&self) -> Option<u64> {
        self.0
    }
}

impl Bus for MemBus {
    type Alarm = MemAlarm;

    fn ifname(&self) -> &str {
        &self.ifname
    }

    fn send(&self, frame: &WireFrame) -> Result<TxInfo, SocketError> {
        self.try_send(frame)?
            .ok_or_else(|| SocketError::TxQueueFull {
                ifname: self.ifname.clone(),
                attempts: 1,
            })
    }

    fn try_send(&self, frame: &WireFrame) -> Result<Option<TxInfo>, SocketError> {
        let mut st = self.net.lock();
        if st.up.get(&self.ifname) != Some(&true) {
            return Err(self.down());
        }
        if st.tx_full.get(&self.ifname) == Some(&true) {
            return Ok(None);
        }
        let t = now_realtime_ns();
        let rx = Received::new(*frame, t);
        for (i, s) in st.sockets.iter_mut().enumerate() {
            let own = i == self.ix;
            if (!own || s.recv_own)
                && s.open
                && s.ifname == self.ifname
                && passes(&s.filters, frame)
            {
                s.queue.push_back(RxEvent::Frame(Received { own, ..rx }));
            }
        }
        st.sent.entry(self.ifname.clone()).or_default().push(rx);
        drop(st);
        self.net.0.changed.notify_all();
        Ok(Some(TxInfo {
            t_tx_ns: t,
            retries: 0,
            stamp_id: None,
        }))
    }

    fn recv(&self, timeout: Option<Duration>) -> Result<Option<RxEvent>, SocketError> {
        let until = timeout.map(|d| Instant::now() + d);
        let st = self.net.lock();
        let (mut st, _) = self.wait_for(st, until, |st| self.readable(st));
        if st.up.get(&self.ifname) != Some(&true) {
            return Err(self.down());
        }
        Ok(st.sockets[self.ix].queue.pop_front())
    }

    fn wait_readable(&self, timeout: Option<Duration>) -> Result<bool, SocketError> {
        let until = timeout.map(|d| Instant::now() + d);
        let st = self.net.lock();
        Ok(self.wait_for(st, until, |st| self.readable(st)).1)
    }

    fn is_up(&self) -> Option<bool> {
        self.net.lock().up.get(&self.ifname).copied()
    }

    fn alarm(&self) -> io::Result<MemAlarm> {
        Ok(MemAlarm::default())
    }

    fn wait_or_alarm(&self, alarm: &mut MemAlarm, cap: Duration) -> io::Result<Option<u64>> {
        let now = MonoTime::now().0;
        let mut until = Instant::now() + cap;
        if let Some(t) = alarm.0 {
            until = until.min(Instant::now() + Duration::from_nanos(t.saturating_sub(now)));
        }
        let st = self.net.lock();
        let (st, _) = self.wait_for(st, Some(until), |st| self.readable(st));
        drop(st);
        match alarm.0 {
            Some(t) if MonoTime::now().0 >= t => {
                alarm.0 = None;
                Ok(Some(t))
            }
            _ => Ok(None),
        }
    }
}
