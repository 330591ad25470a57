//! SocketCAN sockets for the daemons: kernel RX timestamps (software, and
//! hardware where the adapter has them), kernel TX timestamps from the error
//! queue, ID filters, timeout/non-blocking reads, bounded ENOBUFS retry or a
//! single non-blocking attempt, typed error frames, kernel RX drop counts.
//!
//! Clock domain: `t_rx_ns`/`t_tx_ns` are CLOCK_REALTIME in ns since the Unix
//! epoch, the clock of the kernel's software stamps (SO_TIMESTAMPING). A
//! hardware stamp is in the adapter's own clock and kept apart
//! ([`Received::hw_ns`], [`StampClock::Hardware`]); compare it only with other
//! hardware stamps of the same adapter.
//!
//! One `recvmsg(2)` per frame returns the frame, its stamps and the socket's
//! drop count (SO_RXQ_OVFL, as `candump -d` shows it). With
//! [`BusOptions::tx_stamps`], every write gets an id and its SCHED/SND stamps
//! are read from `MSG_ERRQUEUE` ([`CanBus::poll_tx_stamps`]); the queue is also
//! drained while waiting for frames, so it never fills the receive buffer.
//!
//! A kernel RX stamp that is a sender's SO_TXTIME instead of the arrival
//! (vcan keeps it through the echo) is replaced by the read instant and
//! counted ([`BusStats::rx_txtime_stamps`], [`super::rxtime`]).

use super::error::CanError;
pub use super::event::{BusStats, ErrorReport, Received, RxEvent, TxInfo};
use super::frame::WireFrame;
pub use super::kernel::{RawFrame, is_up, parse_raw_frame, probe_can_support};
use super::kernel::{
    SCM_TSTAMP_SCHED, SCM_TSTAMP_SND, frame_bytes, frame_key_of_bytes, recv_msg, sysfs_u32, ts_info,
};
pub use super::socket_error::SocketError;
pub use batch::{BATCH, BatchTx};

mod batch;
mod ifflags;
use super::socket_error::map_io;
use super::stamp::{StampClock, TsCaps, TxStamp, TxStampBook, TxStampKind, WriteOutcome};
use nix::errno::Errno;
use nix::poll::{PollFd, PollFlags, ppoll};
use nix::sys::time::TimeSpec;
use socketcan::{CanAddr, CanAnyFrame, CanFdSocket, CanSocket, Socket, SocketOptions};
use std::io;
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, RawFd};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::{Duration, Instant};

/// CLOCK_REALTIME now, ns since the epoch (same domain as kernel RX stamps).
pub fn now_realtime_ns() -> i64 {
    use nix::time::{ClockId, clock_gettime};
    // CLOCK_REALTIME always exists: clock_gettime(2) cannot fail for it
    let ts = clock_gettime(ClockId::CLOCK_REALTIME)
        .unwrap_or_else(|_| nix::sys::time::TimeSpec::new(0, 0));
    ts.tv_sec() * 1_000_000_000 + ts.tv_nsec()
}

/// How to open a [`CanBus`].
#[derive(Clone, Debug)]
pub struct BusOptions {
    /// Open a CAN FD socket (can send and receive FD and classic frames).
    pub fd: bool,
    /// Kernel filters as `(id, mask)` SocketCAN words (see `IdMap::filter`);
    /// `None` accepts everything, `Some(vec![])` receives no data frames.
    pub filters: Option<Vec<(u32, u32)>>,
    /// Receive CAN error frames (decoded, counted and returned as [`RxEvent::Error`]).
    pub error_frames: bool,
    /// Local loopback (other sockets on this host see our frames; vcan needs it).
    pub loopback: bool,
    /// Receive our own frames back.
    pub recv_own: bool,
    /// Attempts per frame while the transmit queue is full (ENOBUFS/EAGAIN),
    /// for [`CanBus::send`]; [`CanBus::try_send`] makes one.
    pub tx_attempts: u32,
    /// Wait between attempts (doubles each time, capped at 8x).
    pub tx_retry_wait: Duration,
    /// Receive buffer in bytes (SO_RCVBUFFORCE when permitted, else SO_RCVBUF,
    /// which the kernel caps at net.core.rmem_max); `None` keeps the default. A receiver that cannot
    /// keep up with a burst loses frames in the kernel; raise it for gateways.
    pub rcvbuf: Option<usize>,
    /// Kernel TX timestamps for every frame sent (SCHED and SND, software and,
    /// where the adapter has them, hardware): each send gets an id
    /// ([`TxInfo::stamp_id`]), the stamps come from [`CanBus::poll_tx_stamps`].
    pub tx_stamps: bool,
}

impl Default for BusOptions {
    fn default() -> Self {
        Self {
            fd: false,
            filters: None,
            error_frames: true,
            loopback: true,
            recv_own: false,
            tx_attempts: 20,
            tx_retry_wait: Duration::from_micros(50),
            rcvbuf: None,
            tx_stamps: false,
        }
    }
}

#[derive(Default)]
struct Counters {
    rx_frames: AtomicU64,
    rx_error_frames: AtomicU64,
    rx_no_timestamp: AtomicU64,
    rx_hw_stamps: AtomicU64,
    rx_txtime_stamps: AtomicU64,
    rx_kernel_drops: AtomicU64,
    rx_malformed: AtomicU64,
    tx_frames: AtomicU64,
    tx_enobufs: AtomicU64,
    tx_dropped: AtomicU64,
}

/// TX stamps read but not yet polled are kept up to this many.
const TX_STAMP_BUFFER: usize = 4096;
/// Sent frames remembered for matching their stamps.
const TX_BOOK: usize = 512;

struct TxState {
    book: TxStampBook,
    ready: std::collections::VecDeque<TxStamp>,
    lost: u64,
}

enum Sock {
    Classic(CanSocket),
    Fd(CanFdSocket),
}

/// One raw CAN socket bound to an interface (always non-blocking underneath;
/// timeouts are done with ppoll). `Sync`: one thread may send while another receives.
pub struct CanBus {
    sock: Sock,
    ifname: String,
    opts: BusOptions,
    c: Counters,
    tx: Mutex<TxState>,
    caps: Option<TsCaps>,
}

impl std::fmt::Debug for CanBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CanBus")
            .field("ifname", &self.ifname)
            .field("fd", &self.opts.fd)
            .field("tx_stamps", &self.opts.tx_stamps)
            .finish()
    }
}

fn configure_socket<S: Socket + SocketOptions>(o: &S, opts: &BusOptions) -> io::Result<()> {
    o.set_loopback(opts.loopback)?;
    o.set_recv_own_msgs(opts.recv_own)?;
    o.set_error_filter(if opts.error_frames {
        socketcan::id::ERR_MASK_ALL
    } else {
        0
    })?;
    match &opts.filters {
        None => o.set_filter_accept_all()?,
        Some(f) if f.is_empty() => o.set_filter_drop_all()?,
        Some(f) => o.set_filters(f)?,
    }
    if let Some(n) = opts.rcvbuf {
        let n = n.min(i32::MAX as usize / 2) as libc::c_int;
        // SO_RCVBUFFORCE passes net.core.rmem_max (needs CAP_NET_ADMIN); else plain SO_RCVBUF.
        if o.set_socket_option_int(libc::SOL_SOCKET, libc::SO_RCVBUFFORCE, n)
            .is_err()
        {
            o.set_socket_option_int(libc::SOL_SOCKET, libc::SO_RCVBUF, n)?;
        }
    }
    // the drop count of the socket rides on every frame queued after a drop
    o.set_socket_option_int(libc::SOL_SOCKET, libc::SO_RXQ_OVFL, 1)?;
    let mut ts = libc::SOF_TIMESTAMPING_RX_SOFTWARE
        | libc::SOF_TIMESTAMPING_SOFTWARE
        | libc::SOF_TIMESTAMPING_RX_HARDWARE
        | libc::SOF_TIMESTAMPING_RAW_HARDWARE;
    if opts.tx_stamps {
        // no OPT_TSONLY: the frame returned with each stamp checks the id match
        ts |= libc::SOF_TIMESTAMPING_TX_SCHED
            | libc::SOF_TIMESTAMPING_TX_SOFTWARE
            | libc::SOF_TIMESTAMPING_TX_HARDWARE
            | libc::SOF_TIMESTAMPING_OPT_ID
            | libc::SOF_TIMESTAMPING_OPT_TX_SWHW;
    }
    o.set_socket_option_int(libc::SOL_SOCKET, libc::SO_TIMESTAMPING, ts as libc::c_int)?;
    o.set_nonblocking(true)
}

/// Open `ifname` with default options (classic CAN, all frames, error frames on).
pub fn open(ifname: &str) -> Result<CanBus, SocketError> {
    CanBus::open(ifname, BusOptions::default())
}

impl CanBus {
    pub fn open(ifname: &str, opts: BusOptions) -> Result<Self, SocketError> {
        probe_can_support()?;
        let addr = CanAddr::from_iface(ifname).map_err(|e| match e.raw_os_error() {
            Some(libc::ENODEV) | Some(libc::ENXIO) | None => SocketError::NoInterface {
                ifname: ifname.to_string(),
            },
            _ => map_io("looking up", ifname, e),
        })?;
        if let Some(t) = sysfs_u32(ifname, "type")
            && t != libc::ARPHRD_CAN as u32
        {
            return Err(SocketError::NotCan {
                ifname: ifname.to_string(),
                link_type: t,
            });
        }
        if is_up(ifname) == Some(false) {
            return Err(SocketError::InterfaceDown {
                ifname: ifname.to_string(),
            });
        }
        if opts.fd
            && let Some(mtu) = sysfs_u32(ifname, "mtu")
            && mtu < libc::CANFD_MTU as u32
        {
            return Err(SocketError::NoFd {
                ifname: ifname.to_string(),
                mtu,
            });
        }
        let e = |op| move |err| map_io(op, ifname, err);
        let sock = if opts.fd {
            Sock::Fd(CanFdSocket::open_addr(&addr).map_err(e("opening"))?)
        } else {
            Sock::Classic(CanSocket::open_addr(&addr).map_err(e("opening"))?)
        };
        let bus = Self {
            sock,
            ifname: ifname.to_string(),
            opts,
            c: Counters::default(),
            tx: Mutex::new(TxState {
                book: TxStampBook::new(TX_BOOK),
                ready: std::collections::VecDeque::new(),
                lost: 0,
            }),
            caps: None,
        };
        bus.configure().map_err(e("configuring"))?;
        let caps = ts_info(bus.as_raw_fd(), ifname);
        Ok(Self { caps, ..bus })
    }

    fn configure(&self) -> io::Result<()> {
        match &self.sock {
            Sock::Classic(s) => configure_socket(s, &self.opts),
            Sock::Fd(s) => configure_socket(s, &self.opts),
        }
    }

    pub fn ifname(&self) -> &str {
        &self.ifname
    }

    pub fn is_fd(&self) -> bool {
        self.opts.fd
    }

    /// The interface's timestamping capabilities (`ethtool -T`), if the driver reports them.
    pub fn ts_caps(&self) -> Option<TsCaps> {
        self.caps
    }

    pub fn tx_stamps_enabled(&self) -> bool {
        self.opts.tx_stamps
    }

    /// Replace the kernel filters: `(id, mask)` words; empty = receive no data frames.
    pub fn set_filters(&self, filters: &[(u32, u32)]) -> Result<(), SocketError> {
        let r = match (&self.sock, filters.is_empty()) {
            (Sock::Classic(s), true) => s.set_filter_drop_all(),
            (Sock::Fd(s), true) => s.set_filter_drop_all(),
            (Sock::Classic(s), false) => s.set_filters(filters),
            (Sock::Fd(s), false) => s.set_filters(filters),
        };
        r.map_err(|e| map_io("setting filters", &self.ifname, e))
    }

    /// Frames the kernel dropped for this socket so far (SO_MEMINFO; also
    /// after the last frame read, which SO_RXQ_OVFL cannot show).
    pub fn kernel_drops(&self) -> Option<u64> {
        let mut v = [0u32; 9];
        let mut len = std::mem::size_of_val(&v) as libc::socklen_t;
        // nix has no SO_MEMINFO option type.
        // SAFETY: getsockopt writes at most `len` bytes (the size of `v`) into
        // `v`, a live local array, and updates `len`, a live local.
        let r = unsafe {
            libc::getsockopt(
                self.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_MEMINFO,
                v.as_mut_ptr().cast(),
                &mut len,
            )
        };
        let i = libc::SK_MEMINFO_DROPS as usize;
        (r == 0 && len as usize > i * 4).then(|| u64::from(v[i]))
    }

    pub fn stats(&self) -> BusStats {
        let drops = self
            .c
            .rx_kernel_drops
            .load(Relaxed)
            .max(self.kernel_drops().unwrap_or(0));
        let (tx_stamps, tx_stamps_lost) = match self.tx.lock() {
            Ok(t) => (t.book.stats(), t.lost),
            Err(p) => (p.get_ref().book.stats(), p.get_ref().lost),
        };
        BusStats {
            rx_frames: self.c.rx_frames.load(Relaxed),
            rx_error_frames: self.c.rx_error_frames.load(Relaxed),
            rx_no_timestamp: self.c.rx_no_timestamp.load(Relaxed),
            rx_hw_stamps: self.c.rx_hw_stamps.load(Relaxed),
            rx_txtime_stamps: self.c.rx_txtime_stamps.load(Relaxed),
            rx_kernel_drops: drops,
            rx_malformed: self.c.rx_malformed.load(Relaxed),
            tx_frames: self.c.tx_frames.load(Relaxed),
            tx_enobufs: self.c.tx_enobufs.load(Relaxed),
            tx_dropped: self.c.tx_dropped.load(Relaxed),
            tx_stamps,
            tx_stamps_lost,
        }
    }

    fn tx_state(&self) -> std::sync::MutexGuard<'_, TxState> {
        self.tx.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Move every message of the error queue into the stamp buffer; returns
    /// how many timestamping messages were read.
    fn drain_errqueue(&self) -> Result<usize, SocketError> {
        let mut n = 0;
        let mut st = self.tx_state();
        loop {
            let m = match recv_msg(self.as_raw_fd(), libc::MSG_ERRQUEUE) {
                Ok(Some(m)) => m,
                Ok(None) => return Ok(n),
                Err(e) => return Err(map_io("reading TX timestamps", &self.ifname, e)),
            };
            let Some((info, key)) = m.tstamp else {
                continue;
            };
            n += 1;
            let kind = match info {
                SCM_TSTAMP_SCHED => TxStampKind::Scheduled,
                SCM_TSTAMP_SND => TxStampKind::Sent,
                _ => continue,
            };
            let returned = frame_key_of_bytes(&m.bytes[..m.n.min(72)]);
            for (t, clock) in [
                (m.sw_ns, StampClock::Kernel),
                (m.hw_ns, StampClock::Hardware),
            ] {
                let Some(t) = t else { continue };
                let s = st.book.on_stamp(key, kind, clock, t, returned.as_ref());
                if st.ready.len() == TX_STAMP_BUFFER {
                    st.ready.pop_front();
                    st.lost += 1;
                }
                st.ready.push_back(s);
            }
        }
    }

    /// The TX stamps that arrived since the last call, oldest first, appended
    /// to `out`; returns how many. Non-blocking.
    pub fn poll_tx_stamps(&self, out: &mut Vec<TxStamp>) -> Result<usize, SocketError> {
        if !self.opts.tx_stamps {
            return Ok(0);
        }
        self.drain_errqueue()?;
        let mut st = self.tx_state();
        let n = st.ready.len();
        out.extend(st.ready.drain(..));
        Ok(n)
    }

    /// Wait until readable: `None` forever, `Some(ZERO)` just check.
    /// Returns false on timeout or signal (EINTR). TX stamps arriving meanwhile
    /// are moved aside for [`poll_tx_stamps`](Self::poll_tx_stamps).
    pub fn wait_readable(&self, timeout: Option<Duration>) -> Result<bool, SocketError> {
        let deadline = timeout.map(|d| Instant::now() + d);
        loop {
            let left = deadline.map(|d| d.saturating_duration_since(Instant::now()));
            let mut pfd = [PollFd::new(self.as_fd(), PollFlags::POLLIN)];
            let ts = left.map(|d| {
                TimeSpec::new(
                    d.as_secs().min(i64::MAX as u64) as libc::time_t,
                    libc::c_long::from(d.subsec_nanos() as i32),
                )
            });
            let n = match ppoll(&mut pfd, ts, None) {
                Ok(n) => n,
                Err(Errno::EINTR) => return Ok(false),
                Err(e) => return Err(map_io("polling", &self.ifname, e.into())),
            };
            if n == 0 {
                return Ok(false);
            }
            if pfd[0]
                .revents()
                .is_some_and(|r| r.contains(PollFlags::POLLIN))
            {
                return Ok(true);
            }
            // POLLERR: TX stamps in the error queue, or a socket error (ENETDOWN)
            // that the next read reports
            if !self.opts.tx_stamps || self.drain_errqueue()? == 0 {
                return Ok(true);
            }
            if left == Some(Duration::ZERO) {
                return Ok(false);
            }
        }
    }

    /// Receive one frame, waiting at most `timeout` (`None`: forever,
    /// `Some(ZERO)`: non-blocking). `Ok(None)` = nothing arrived in time.
    /// Error frames are decoded, counted and returned as [`RxEvent::Error`], never as data.
    pub fn recv(&self, timeout: Option<Duration>) -> Result<Option<RxEvent>, SocketError> {
        // a queued frame costs one recvmsg; ppoll only when the queue is empty
        if let Some(ev) = self.try_recv()? {
            return Ok(Some(ev));
        }
        if timeout == Some(Duration::ZERO) || !self.wait_readable(timeout)? {
            return Ok(None);
        }
        self.try_recv()
    }

    /// Non-blocking receive.
    pub fn try_recv(&self) -> Result<Option<RxEvent>, SocketError> {
        loop {
            let m = match recv_msg(self.as_raw_fd(), 0) {
                Ok(Some(m)) => m,
                Ok(None) => return Ok(None),
                Err(e) => return Err(map_io("receiving", &self.ifname, e)),
            };
            if let Some(ev) = self.event_of(&m, now_realtime_ns()) {
                return Ok(Some(ev));
            }
        }
    }

    /// The event of one received message read at `read_ns` (CLOCK_REALTIME),
    /// counted; `None` for a malformed one (counted `rx_malformed`).
    fn event_of(&self, m: &super::kernel::RawMsg, read_ns: i64) -> Option<RxEvent> {
        if let Some(d) = m.drops {
            self.c.rx_kernel_drops.fetch_max(u64::from(d), Relaxed);
        }
        let parsed = if m.flags & libc::MSG_TRUNC != 0 {
            None
        } else {
            parse_raw_frame(&m.bytes[..m.n.min(72)])
        };
        let Some(raw) = parsed else {
            self.c.rx_malformed.fetch_add(1, Relaxed);
            return None;
        };
        // a stamp that is a sender's SO_TXTIME, not the arrival: the read instant
        let checked = m.sw_ns.map(|t| super::rxtime::check(t, read_ns));
        let (t_rx_ns, clock) = match checked {
            Some(super::rxtime::RxCheck::Kernel(t)) => (t, StampClock::Kernel),
            Some(super::rxtime::RxCheck::Replaced { t_ns, .. }) => {
                self.c.rx_txtime_stamps.fetch_add(1, Relaxed);
                (t_ns, StampClock::User)
            }
            None => {
                self.c.rx_no_timestamp.fetch_add(1, Relaxed);
                (read_ns, StampClock::User)
            }
        };
        Some(match raw {
            RawFrame::Error { class, data, len } => {
                self.c.rx_error_frames.fetch_add(1, Relaxed);
                RxEvent::Error(ErrorReport {
                    class,
                    data,
                    t_rx_ns,
                    error: CanError::decode(class, &data[..usize::from(len.min(8))]),
                })
            }
            RawFrame::Data(frame) => {
                self.c.rx_frames.fetch_add(1, Relaxed);
                if m.hw_ns.is_some() {
                    self.c.rx_hw_stamps.fetch_add(1, Relaxed);
                }
                RxEvent::Frame(Received {
                    frame,
                    t_rx_ns,
                    clock,
                    hw_ns: m.hw_ns,
                    own: m.flags & libc::MSG_CONFIRM != 0,
                })
            }
        })
    }

    fn check(&self, frame: &WireFrame) -> Result<CanAnyFrame, SocketError> {
        let bad = |reason| SocketError::BadFrame {
            ifname: self.ifname.clone(),
            reason,
        };
        if frame.fd && !self.opts.fd {
            return Err(bad(
                "CAN FD frame on a classic socket (open with BusOptions { fd: true })",
            ));
        }
        frame
            .to_can()
            .ok_or_else(|| bad("invalid data length for the frame type"))
    }

    /// One write(2). `Ok(None)`: the queue is full (ENOBUFS/EAGAIN, counted).
    fn write_once(
        &self,
        frame: &CanAnyFrame,
        retries: u32,
        txtime: Option<u64>,
    ) -> Result<Option<TxInfo>, SocketError> {
        if let (Sock::Classic(_), CanAnyFrame::Fd(_)) = (&self.sock, frame) {
            return Err(SocketError::BadFrame {
                ifname: self.ifname.clone(),
                reason: "CAN FD frame on a classic socket (open with BusOptions { fd: true })",
            });
        }
        let (bytes, n, key) = frame_bytes(frame);
        // with TX stamps the key count must follow the kernel's: one writer at a time
        let mut book = self.opts.tx_stamps.then(|| self.tx_state());
        let t_tx_ns = now_realtime_ns();
        let written = match txtime {
            None => nix::unistd::write(self.as_fd(), &bytes[..n]),
            Some(t) => super::txtime::sendmsg_txtime(self.as_raw_fd(), &bytes[..n], t),
        };
        let err = match written {
            Ok(w) if w == n => None,
            Ok(_) => Some(io::Error::new(
                io::ErrorKind::WriteZero,
                "short write of a CAN frame",
            )),
            Err(errno) => Some(io::Error::from(errno)),
        };
        let full = err.as_ref().is_some_and(|e| {
            e.raw_os_error() == Some(libc::ENOBUFS) || e.kind() == io::ErrorKind::WouldBlock
        });
        let outcome = match err.as_ref().and_then(io::Error::raw_os_error) {
            None if err.is_none() => WriteOutcome::Sent,
            Some(libc::ENOBUFS) | Some(libc::ENETDOWN) => WriteOutcome::FailedWithKey,
            _ => WriteOutcome::FailedNoKey,
        };
        let stamp_id = book
            .as_mut()
            .and_then(|b| b.book.record(key, t_tx_ns, outcome));
        drop(book);
        match err {
            None => {
                self.c.tx_frames.fetch_add(1, Relaxed);
                Ok(Some(TxInfo {
                    t_tx_ns,
                    retries,
                    stamp_id,
                }))
            }
            Some(_) if full => {
                self.c.tx_enobufs.fetch_add(1, Relaxed);
                Ok(None)
            }
            Some(e) => Err(map_io("sending", &self.ifname, e)),
        }
    }

    /// One attempt, never blocks or sleeps: `Ok(None)` when the transmit
    /// queue is full (counted in `tx_enobufs`; the frame is not sent).
    /// For latest-wins sending see [`super::txq::LatestTx`].
    pub fn try_send(&self, frame: &WireFrame) -> Result<Option<TxInfo>, SocketError> {
        let any = self.check(frame)?;
        self.write_once(&any, 0, None)
    }

    /// Send a frame; retries a full transmit queue (ENOBUFS/EAGAIN) up to
    /// `tx_attempts` times with a short growing wait, counting each hit.
    pub fn send(&self, frame: &WireFrame) -> Result<TxInfo, SocketError> {
        let any = self.check(frame)?;
        self.send_can(&any)
    }

    /// [`send`](Self::send) on a socket with [`BusOptions::tx_stamps`]:
    /// returns the id its TX stamps will carry ([`poll_tx_stamps`](Self::poll_tx_stamps)).
    pub fn send_stamped(&self, frame: &WireFrame) -> Result<(u32, TxInfo), SocketError> {
        if !self.opts.tx_stamps {
            return Err(SocketError::BadFrame {
                ifname: self.ifname.clone(),
                reason: "TX timestamps are off (open with BusOptions { tx_stamps: true })",
            });
        }
        let info = self.send(frame)?;
        // a socket with tx_stamps books every successful write
        Ok((info.stamp_id.unwrap_or(u32::MAX), info))
    }

    /// SO_TXTIME on this socket (for [`send_at`](Self::send_at)); frames sent
    /// without a txtime still leave at once.
    pub fn enable_txtime(&self) -> Result<(), SocketError> {
        super::txtime::enable(self.as_raw_fd())
            .map_err(|e| map_io("setting SO_TXTIME", &self.ifname, e))
    }

    /// [`send`](Self::send) with `SCM_TXTIME = txtime_ns` (CLOCK_MONOTONIC;
    /// [`super::txtime`]): the interface's `fq` qdisc releases the frame then.
    /// Same retry policy; `TxInfo::t_tx_ns` is the hand-over instant.
    pub fn send_at(&self, frame: &WireFrame, txtime_ns: u64) -> Result<TxInfo, SocketError> {
        let any = self.check(frame)?;
        self.send_can_at(&any, Some(txtime_ns))
    }

    /// Send a socketcan frame (e.g. from a candump log) with the same retry policy.
    pub fn send_can(&self, frame: &CanAnyFrame) -> Result<TxInfo, SocketError> {
        self.send_can_at(frame, None)
    }

    /// [`send_can`](Self::send_can) with an optional `SCM_TXTIME` ([`super::txtime`]).
    fn send_can_at(&self, frame: &CanAnyFrame, txtime: Option<u64>) -> Result<TxInfo, SocketError> {
        let attempts = self.opts.tx_attempts.max(1);
        let mut wait = self.opts.tx_retry_wait;
        for attempt in 0..attempts {
            if let Some(info) = self.write_once(frame, attempt, txtime)? {
                return Ok(info);
            }
            if attempt + 1 < attempts {
                std::thread::sleep(wait);
                wait = (wait * 2).min(self.opts.tx_retry_wait * 8);
            }
        }
        self.c.tx_dropped.fetch_add(1, Relaxed);
        Err(SocketError::TxQueueFull {
            ifname: self.ifname.clone(),
            attempts,
        })
    }
}

impl AsFd for CanBus {
    fn as_fd(&self) -> BorrowedFd<'_> {
        match &self.sock {
            Sock::Classic(s) => s.as_fd(),
            Sock::Fd(s) => s.as_fd(),
        }
    }
}

impl AsRawFd for CanBus {
    /// For poll/epoll in an event loop (the socket is non-blocking).
    fn as_raw_fd(&self) -> RawFd {
        match &self.sock {
            Sock::Classic(s) => s.as_raw_fd(),
            Sock::Fd(s) => s.as_raw_fd(),
        }
    }
}
