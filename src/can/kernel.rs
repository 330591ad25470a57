//! The kernel's side of a CAN_RAW socket, in its own byte layouts: the
//! `struct can_frame`/`canfd_frame` bytes, one `recvmsg(2)` with its stamps and
//! drop count, the TX-stamp error queue, ETHTOOL timestamping caps, and the
//! support and link-state probes.

use super::frame::WireFrame;
use super::socket_error::SocketError;
use super::stamp::{FrameKey, TsCaps};
use socketcan::{CanAnyFrame, EmbeddedFrame, Frame};
use std::io;
use std::os::fd::RawFd;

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

pub(super) fn sysfs_u32(ifname: &str, attr: &str) -> Option<u32> {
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

/// ETHTOOL_GET_TS_INFO on `fd`'s interface: what `ethtool -T` prints.
pub(super) fn ts_info(fd: RawFd, ifname: &str) -> Option<TsCaps> {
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
pub(super) fn frame_key_of_bytes(b: &[u8]) -> Option<FrameKey> {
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
pub(super) fn frame_bytes(f: &CanAnyFrame) -> ([u8; 72], usize, FrameKey) {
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
pub(super) struct RawMsg {
    pub(super) bytes: [u8; 72],
    pub(super) n: usize,
    pub(super) flags: libc::c_int,
    pub(super) sw_ns: Option<i64>,
    pub(super) hw_ns: Option<i64>,
    pub(super) drops: Option<u32>,
    /// (ee_info = SCM_TSTAMP_*, ee_data = OPT_ID key) of a timestamping error-queue message.
    pub(super) tstamp: Option<(u32, u32)>,
}

impl RawMsg {
    /// No bytes, no flags, no stamps: filled by a recv call.
    pub(super) fn empty() -> Self {
        RawMsg {
            bytes: [0; 72],
            n: 0,
            flags: 0,
            sw_ns: None,
            hw_ns: None,
            drops: None,
            tstamp: None,
        }
    }
}

pub(super) fn timespec_ns(t: &libc::timespec) -> Option<i64> {
    let ns = t.tv_sec * 1_000_000_000 + t.tv_nsec;
    (ns != 0).then_some(ns)
}

/// SOL_CAN_RAW (SOL_CAN_BASE + CAN_RAW) and SCM_CAN_RAW_ERRQUEUE of linux/can/raw.h.
const SOL_CAN_RAW: libc::c_int = 101;
const SCM_CAN_RAW_ERRQUEUE: libc::c_int = 1;
pub(super) const SCM_TSTAMP_SND: u32 = 0;
pub(super) const SCM_TSTAMP_SCHED: u32 = 1;

pub(super) fn recv_msg(fd: RawFd, flags: libc::c_int) -> io::Result<Option<RawMsg>> {
    let mut m = RawMsg::empty();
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
    read_cmsgs(&msg, &mut m);
    Ok(Some(m))
}

/// The kernel RX stamps (software, hardware), the SO_RXQ_OVFL drop count and a
/// timestamping error-queue record of one message `msg` that recvmsg or recvmmsg
/// filled, into `m`.
pub(super) fn read_cmsgs(msg: &libc::msghdr, m: &mut RawMsg) {
    // SAFETY: CMSG_FIRSTHDR/CMSG_NXTHDR walk only the part of the control
    // buffer the kernel filled (msg_controllen) and return null at its end; each header
    // is checked for enough payload (`have`) before its payload is read, and
    // the reads are unaligned copies of plain-data types of exactly that size.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(msg);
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
            c = libc::CMSG_NXTHDR(msg, c);
        }
    }
}
