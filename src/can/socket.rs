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

use super::error::CanError;
use super::frame::WireFrame;
use super::stamp::{
    FrameKey, StampBookStats, StampClock, TsCaps, TxStamp, TxStampBook, TxStampKind, WriteOutcome,
};
use nix::errno::Errno;
use nix::poll::{PollFd, PollFlags, ppoll};
use nix::sys::time::TimeSpec;
use socketcan::{
    CanAddr, CanAnyFrame, CanFdSocket, CanSocket, EmbeddedFrame, Frame, Socket, SocketOptions,
};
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

/// Why a CAN socket operation failed. The first five variants mean "no usable
/// CAN here" ([`is_no_can`](Self::is_no_can)). The messages of `NoKernelSupport`
/// and `Permission` include the OS error, so it is not also their `source`.
#[derive(Debug, thiserror::Error)]
pub enum SocketError {
    #[error(
        "this kernel has no SocketCAN support (socket(AF_CAN) failed: {0}); \
         run the command inside the VM runner, `scripts/vm-run <command>`, \
         or on a kernel with CAN (modules can, can-raw, vcan)"
    )]
    NoKernelSupport(io::Error),
    #[error(
        "CAN interface `{ifname}` does not exist; create the virtual buses with \
         `sudo scripts/vcan-up` (or run through `scripts/vm-run`)"
    )]
    NoInterface { ifname: String },
    #[error("`{ifname}` is not a CAN interface (link type {link_type}, CAN is 280)")]
    NotCan { ifname: String, link_type: u32 },
    #[error("CAN interface `{ifname}` is down; bring it up with `sudo ip link set up {ifname}`")]
    InterfaceDown { ifname: String },
    #[error(
        "CAN interface `{ifname}` has MTU {mtu} and cannot carry CAN FD frames; \
         `sudo ip link set {ifname} mtu 72` (vcan) or configure the adapter for FD"
    )]
    NoFd { ifname: String, mtu: u32 },
    #[error("permission denied on CAN interface `{ifname}`: {error}")]
    Permission { ifname: String, error: io::Error },
    #[error(
        "transmit queue of `{ifname}` stayed full (ENOBUFS) for {attempts} attempts; frame dropped"
    )]
    TxQueueFull { ifname: String, attempts: u32 },
    #[error("cannot send on `{ifname}`: {reason}")]
    BadFrame {
        ifname: String,
        reason: &'static str,
    },
    #[error("{op} on CAN interface `{ifname}`: {source}")]
    Io {
        op: &'static str,
        ifname: String,
        source: io::Error,
    },
}

impl SocketError {
    /// The interface exists but is down (`ip link set … down`): a temporary state.
    pub fn is_interface_down(&self) -> bool {
        matches!(self, Self::InterfaceDown { .. })
    }

    /// CAN is not available at all here (kernel, interface, link state, FD).
    pub fn is_no_can(&self) -> bool {
        matches!(
            self,
            Self::NoKernelSupport(_)
                | Self::NoInterface { .. }
                | Self::NotCan { .. }
                | Self::InterfaceDown { .. }
                | Self::NoFd { .. }
        )
    }

    /// Permission denied on the interface or the socket.
    pub fn is_permission(&self) -> bool {
        matches!(self, Self::Permission { .. })
    }

    /// The error for an `anyhow` chain, where the CLI finds it to pick the exit
    /// code ([`is_no_can`](Self::is_no_can), [`is_permission`](Self::is_permission)).
    pub fn into_anyhow(self) -> anyhow::Error {
        anyhow::Error::new(self)
    }
}

fn map_io(op: &'static str, ifname: &str, e: io::Error) -> SocketError {
    let ifname = ifname.to_string();
    match e.raw_os_error() {
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) => SocketError::NoKernelSupport(e),
        Some(libc::ENODEV) | Some(libc::ENXIO) => SocketError::NoInterface { ifname },
        Some(libc::ENETDOWN) => SocketError::InterfaceDown { ifname },
        Some(libc::EPERM) | Some(libc::EACCES) => SocketError::Permission { ifname, error: e },
        _ => SocketError::Io {
            op,
            ifname,
            source: e,
        },
    }
}

/// Check that this kernel has SocketCAN (AF_CAN raw sockets).
pub fn probe_can_support() -> Result<(), SocketError> {
    use nix::sys::socket::{AddressFamily, SockFlag, SockProtocol, SockType, socket};
    match socket(
        AddressFamily::Can,
        SockType::Raw,
        SockFlag::SOCK_CLOEXEC,
        SockProtocol::CanRaw,
    ) {
        // the OwnedFd closes the probe socket
        Ok(_fd) => Ok(()),
        Err(errno) => {
            let e = io::Error::from(errno);
            Err(match e.raw_os_error() {
                Some(libc::EPERM) | Some(libc::EACCES) => SocketError::Permission {
                    ifname: String::new(),
                    error: e,
                },
                _ => SocketError::NoKernelSupport(e),
            })
        }
    }
}

fn sysfs_u32(ifname: &str, attr: &str) -> Option<u32> {
    let s = std::fs::read_to_string(format!("/sys/class/net/{ifname}/{attr}")).ok()?;
    let s = s.trim();
    match s.strip_prefix("0x") {
        Some(h) => u32::from_str_radix(h, 16).ok(),
        None => s.parse().ok(),
    }
}

/// Whether interface `ifname` is administratively up (`None`: unknown/missing).
pub fn is_up(ifname: &str) -> Option<bool> {
    sysfs_u32(ifname, "flags").map(|f| f & libc::IFF_UP as u32 != 0)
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

/// A received data frame with its kernel RX timestamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Received {
    pub frame: WireFrame,
    /// Kernel software RX timestamp, CLOCK_REALTIME ns (user-space time when
    /// the kernel gave none: then `clock` is [`StampClock::User`]).
    pub t_rx_ns: i64,
    /// The clock of `t_rx_ns`: [`StampClock::Kernel`] or [`StampClock::User`].
    pub clock: StampClock,
    /// Hardware RX stamp, in the adapter's clock, when the adapter gives one.
    pub hw_ns: Option<i64>,
    /// Our own frame received back (`recv_own`, MSG_CONFIRM). On an adapter
    /// with hardware stamps, its `hw_ns` is the frame's hardware TX time.
    pub own: bool,
}

impl Received {
    /// A frame with a kernel software stamp and nothing else (for tests and replays).
    pub fn new(frame: WireFrame, t_rx_ns: i64) -> Self {
        Received {
            frame,
            t_rx_ns,
            clock: StampClock::Kernel,
            hw_ns: None,
            own: false,
        }
    }
}

/// A received CAN error frame: the raw class and data (for the candump log)
/// and the decoded causes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ErrorReport {
    /// Error class bits (CAN_ERR_* of linux/can/error.h).
    pub class: u32,
    pub data: [u8; 8],
    pub t_rx_ns: i64,
    pub error: CanError,
}

impl ErrorReport {
    pub fn new(class: u32, data: [u8; 8], t_rx_ns: i64) -> Self {
        ErrorReport {
            class,
            data,
            t_rx_ns,
            error: CanError::decode(class, &data),
        }
    }
}

/// What a read returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RxEvent {
    Frame(Received),
    Error(ErrorReport),
}

/// Result of a successful send.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TxInfo {
    /// CLOCK_REALTIME ns taken just before the write(2) that succeeded.
    pub t_tx_ns: i64,
    /// ENOBUFS/EAGAIN retries this frame needed.
    pub retries: u32,
    /// The id its kernel TX stamps will carry ([`TxStamp::id`]); `None`
    /// unless the socket has [`BusOptions::tx_stamps`].
    pub stamp_id: Option<u32>,
}

/// Counters of one socket.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BusStats {
    pub rx_frames: u64,
    pub rx_error_frames: u64,
    /// Frames whose kernel timestamp was missing (user-space time used instead).
    pub rx_no_timestamp: u64,
    /// Frames that came with a hardware RX stamp.
    pub rx_hw_stamps: u64,
    /// Frames the kernel dropped for this socket because its receive queue was
    /// full (SO_RXQ_OVFL / SO_MEMINFO: the count `candump -d` shows).
    pub rx_kernel_drops: u64,
    /// Reads that were not a CAN or CAN FD frame (skipped).
    pub rx_malformed: u64,
    pub tx_frames: u64,
    /// Write attempts that hit a full queue (ENOBUFS/EAGAIN).
    pub tx_enobufs: u64,
    /// Frames given up after `tx_attempts`.
    pub tx_dropped: u64,
    /// TX stamps read from the error queue, and how they matched.
    pub tx_stamps: StampBookStats,
    /// TX stamps thrown away because nobody polled (buffer of 4096 full).
    pub tx_stamps_lost: u64,
}

#[derive(Default)]
struct Counters {
    rx_frames: AtomicU64,
    rx_error_frames: AtomicU64,
    rx_no_timestamp: AtomicU64,
    rx_hw_stamps: AtomicU64,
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

/// ETHTOOL_GET_TS_INFO on `fd`'s interface: what `ethtool -T` prints.
fn ts_info(fd: RawFd, ifname: &str) -> Option<TsCaps> {
    #[repr(C)]
    struct EthtoolTsInfo {
        cmd: u32,
        so_timestamping: u32,
        phc_index: i32,
        tx_types: u32,
        tx_reserved: [u32; 3],
        rx_filters: u32,
        rx_reserved: [u32; 3],
    }
    #[repr(C)]
    struct Ifreq {
        name: [libc::c_char; libc::IFNAMSIZ],
        data: *mut libc::c_void,
        _pad: [u8; 16],
    }
    const ETHTOOL_GET_TS_INFO: u32 = 0x41;
    let mut info = EthtoolTsInfo {
        cmd: ETHTOOL_GET_TS_INFO,
        so_timestamping: 0,
        phc_index: -1,
        tx_types: 0,
        tx_reserved: [0; 3],
        rx_filters: 0,
        rx_reserved: [0; 3],
    };
    let mut req = Ifreq {
        name: [0; libc::IFNAMSIZ],
        data: (&mut info as *mut EthtoolTsInfo).cast(),
        _pad: [0; 16],
    };
    for (d, s) in req
        .name
        .iter_mut()
        .zip(ifname.bytes().take(libc::IFNAMSIZ - 1))
    {
        *d = s as libc::c_char;
    }
    // nix has no ETHTOOL wrapper (its ioctl macros generate unsafe fns too).
    // SAFETY: SIOCETHTOOL reads the ifreq and writes `info`; both live on this
    // stack frame for the whole call and have the kernel's layout (repr(C)).
    let r = unsafe { libc::ioctl(fd, libc::SIOCETHTOOL as _, &mut req) };
    (r == 0).then_some(TsCaps {
        so_timestamping: info.so_timestamping,
        phc_index: info.phc_index,
    })
}

/// What the kernel put in one CAN_RAW read (pure: host-tested).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RawFrame {
    Data(WireFrame),
    /// An error frame: class bits (without CAN_ERR_FLAG), data, bytes the frame carried.
    Error {
        class: u32,
        data: [u8; 8],
        len: u8,
    },
}

/// Parse the bytes of a `struct can_frame` (16 bytes) or `struct canfd_frame`
/// (72 bytes) as the kernel writes them (native endian); `None` for any other size.
pub fn parse_raw_frame(b: &[u8]) -> Option<RawFrame> {
    let fd = match b.len() {
        16 => false,
        72 => true,
        _ => return None,
    };
    let word = u32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
    let max = if fd { 64 } else { 8 };
    let len = b[4].min(max);
    let payload = &b[8..8 + usize::from(len)];
    if word & libc::CAN_ERR_FLAG != 0 {
        let mut data = [0u8; 8];
        let n = usize::from(len.min(8));
        data[..n].copy_from_slice(&payload[..n]);
        return Some(RawFrame::Error {
            class: word & libc::CAN_ERR_MASK,
            data,
            len,
        });
    }
    let id = if word & libc::CAN_EFF_FLAG != 0 {
        socketcan::Id::Extended(socketcan::ExtendedId::new(word & libc::CAN_EFF_MASK)?)
    } else {
        socketcan::Id::Standard(socketcan::StandardId::new(
            (word & libc::CAN_SFF_MASK) as u16,
        )?)
    };
    if !fd && word & libc::CAN_RTR_FLAG != 0 {
        let mut w = WireFrame::new(id, false, &[]);
        w.rtr = true;
        w.len = len;
        return Some(RawFrame::Data(w));
    }
    let mut w = WireFrame::new(id, fd, payload);
    if fd {
        w.fd_flags = b[5];
    }
    Some(RawFrame::Data(w))
}

/// The frame key (ID word + payload) of raw frame bytes, as [`FrameKey::of`] builds it.
fn frame_key_of_bytes(b: &[u8]) -> Option<FrameKey> {
    if b.len() != 16 && b.len() != 72 {
        return None;
    }
    let word = u32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
    if b.len() == 16 && word & libc::CAN_RTR_FLAG != 0 {
        return Some(FrameKey::new(word, &[]));
    }
    let max = if b.len() == 72 { 64 } else { 8 };
    let len = usize::from(b[4].min(max));
    Some(FrameKey::new(word, &b[8..8 + len]))
}

/// Kernel bytes and key of a socketcan frame.
fn frame_bytes(f: &CanAnyFrame) -> ([u8; 72], usize, FrameKey) {
    let mut b = [0u8; 72];
    let (word, data, len, flags, fd): (u32, &[u8], usize, u8, bool) = match f {
        CanAnyFrame::Normal(x) => (x.id_word(), x.data(), x.data().len(), 0, false),
        CanAnyFrame::Remote(x) => (x.id_word(), &[], x.dlc(), 0, false),
        CanAnyFrame::Error(x) => (x.id_word(), x.data(), x.data().len(), 0, false),
        CanAnyFrame::Fd(x) => (
            x.id_word(),
            x.data(),
            x.data().len(),
            x.flags().bits(),
            true,
        ),
    };
    b[..4].copy_from_slice(&word.to_ne_bytes());
    b[4] = len as u8;
    b[5] = flags;
    b[8..8 + data.len()].copy_from_slice(data);
    let n = if fd { 72 } else { 16 };
    let key = FrameKey::new(word, data);
    (b, n, key)
}

#[repr(C, align(8))]
struct CmsgBuf([u8; 256]);

/// One message read from the socket or its error queue.
struct RawMsg {
    bytes: [u8; 72],
    n: usize,
    flags: libc::c_int,
    sw_ns: Option<i64>,
    hw_ns: Option<i64>,
    drops: Option<u32>,
    /// (ee_info = SCM_TSTAMP_*, ee_data = OPT_ID key) of a timestamping error-queue message.
    tstamp: Option<(u32, u32)>,
}

fn timespec_ns(t: &libc::timespec) -> Option<i64> {
    let ns = t.tv_sec * 1_000_000_000 + t.tv_nsec;
    (ns != 0).then_some(ns)
}

/// SOL_CAN_RAW (SOL_CAN_BASE + CAN_RAW) and SCM_CAN_RAW_ERRQUEUE of linux/can/raw.h.
const SOL_CAN_RAW: libc::c_int = 101;
const SCM_CAN_RAW_ERRQUEUE: libc::c_int = 1;
const SCM_TSTAMP_SND: u32 = 0;
const SCM_TSTAMP_SCHED: u32 = 1;

fn recv_msg(fd: RawFd, flags: libc::c_int) -> io::Result<Option<RawMsg>> {
    let mut m = RawMsg {
        bytes: [0; 72],
        n: 0,
        flags: 0,
        sw_ns: None,
        hw_ns: None,
        drops: None,
        tstamp: None,
    };
    let mut cbuf = CmsgBuf([0; 256]);
    let mut iov = libc::iovec {
        iov_base: m.bytes.as_mut_ptr().cast(),
        iov_len: m.bytes.len(),
    };
    // libc's recvmsg, not nix's: nix's cmsg iterator has no SCM_CAN_RAW_ERRQUEUE
    // and allocates per message; this path runs once per received frame.
    // SAFETY: msghdr is plain data (pointers and integers) for which all-zero
    // is a valid value (null buffers, zero lengths); its private padding on
    // some targets is why it is not built as a literal.
    let mut msg: libc::msghdr = unsafe { std::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = cbuf.0.as_mut_ptr().cast();
    msg.msg_controllen = cbuf.0.len() as _;
    // SAFETY: msg's iovec and control buffer point to `m.bytes` and `cbuf`,
    // which live until after the call, with their true lengths; the kernel
    // writes at most those many bytes. An invalid fd is an error, not UB.
    let n = unsafe { libc::recvmsg(fd, &mut msg, flags | libc::MSG_DONTWAIT) };
    if n < 0 {
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::WouldBlock {
            return Ok(None);
        }
        return Err(e);
    }
    m.n = n as usize;
    m.flags = msg.msg_flags;
    // SAFETY: CMSG_FIRSTHDR/CMSG_NXTHDR walk only the part of `cbuf` the
    // kernel filled (msg_controllen) and return null at its end; each header
    // is checked for enough payload (`have`) before its payload is read, and
    // the reads are unaligned copies of plain-data types of exactly that size.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(&msg);
        while !c.is_null() {
            let (lvl, ty) = ((*c).cmsg_level, (*c).cmsg_type);
            let data = libc::CMSG_DATA(c);
            let len = (*c).cmsg_len as usize;
            let have = len.saturating_sub(libc::CMSG_LEN(0) as usize);
            if lvl == libc::SOL_SOCKET && ty == libc::SCM_TIMESTAMPING && have >= 48 {
                let ts: [libc::timespec; 3] = std::ptr::read_unaligned(data.cast());
                m.sw_ns = timespec_ns(&ts[0]);
                m.hw_ns = timespec_ns(&ts[2]);
            } else if lvl == libc::SOL_SOCKET && ty == libc::SCM_TIMESTAMPNS && have >= 16 {
                let ts: libc::timespec = std::ptr::read_unaligned(data.cast());
                m.sw_ns = m.sw_ns.or(timespec_ns(&ts));
            } else if lvl == libc::SOL_SOCKET && ty == libc::SO_RXQ_OVFL && have >= 4 {
                m.drops = Some(std::ptr::read_unaligned(data.cast::<u32>()));
            } else if lvl == SOL_CAN_RAW && ty == SCM_CAN_RAW_ERRQUEUE && have >= 16 {
                let ee: libc::sock_extended_err = std::ptr::read_unaligned(data.cast());
                if ee.ee_errno == libc::ENOMSG as u32
                    && ee.ee_origin == libc::SO_EE_ORIGIN_TIMESTAMPING
                {
                    m.tstamp = Some((ee.ee_info, ee.ee_data));
                }
            }
            c = libc::CMSG_NXTHDR(&msg, c);
        }
    }
    Ok(Some(m))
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
                continue;
            };
            let (t_rx_ns, clock) = match m.sw_ns {
                Some(t) => (t, StampClock::Kernel),
                None => {
                    self.c.rx_no_timestamp.fetch_add(1, Relaxed);
                    (now_realtime_ns(), StampClock::User)
                }
            };
            return Ok(Some(match raw {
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
            }));
        }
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
    fn write_once(&self, frame: &CanAnyFrame, retries: u32) -> Result<Option<TxInfo>, SocketError> {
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
        let err = match nix::unistd::write(self.as_fd(), &bytes[..n]) {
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
        self.write_once(&any, 0)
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

    /// Send a socketcan frame (e.g. from a candump log) with the same retry policy.
    pub fn send_can(&self, frame: &CanAnyFrame) -> Result<TxInfo, SocketError> {
        let attempts = self.opts.tx_attempts.max(1);
        let mut wait = self.opts.tx_retry_wait;
        for attempt in 0..attempts {
            if let Some(info) = self.write_once(frame, attempt)? {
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
