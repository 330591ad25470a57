//! SO_TXTIME on CAN_RAW: hand a frame to the kernel together with the instant
//! it must leave (`SCM_TXTIME`, CLOCK_MONOTONIC ns), so the `fq` qdisc on the
//! egress interface releases it instead of a user-space sleep.
//!
//! Why `fq` and not `etf` (measured on vcan, Debian 6.1, issue 13; `dsmc bench`
//! section "delay" re-measures fq against the timer path):
//! * `fq` (earliest departure time, CLOCK_MONOTONIC) holds a frame until its
//!   txtime and never drops a late one (a txtime in the past leaves at once);
//!   frames without a txtime pass at once. It drops only at enqueue (its
//!   `limit`/`flow_limit`, or beyond its `horizon`), which `sendmsg` reports
//!   as ENOBUFS: every drop is seen by the sender at once and goes through the
//!   socket's ordinary retry (`CanBus::send_at`).
//! * `etf` (CLOCK_TAI) drops every frame whose dequeue comes after its txtime
//!   (7–122 of 300 in the runs) and every frame of a socket without
//!   SO_TXTIME when it is the root qdisc: not used.
//!
//! **The stamp pitfall.** vcan keeps `skb->tstamp` (= the txtime) through its
//! echo, so every local receiver's kernel RX stamp of such a frame is the
//! txtime in CLOCK_MONOTONIC, not the delivery instant: [`super::rxtime`]
//! detects and replaces it.

use std::io;
use std::os::fd::RawFd;

/// `SO_TXTIME` / `SCM_TXTIME` (asm-generic/socket.h: 61 on x86, arm, riscv).
pub const SO_TXTIME: libc::c_int = 61;
pub const SCM_TXTIME: libc::c_int = SO_TXTIME;

/// CLOCK_MONOTONIC now, ns: the clock of every txtime here (fq's).
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid pointer to a live timespec; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// Send buffer of a txtime socket: frames held in the qdisc count against
/// it (about 1 KiB each), so 4 MiB holds some 4,000 in flight (half a second
/// of a saturated 1 Mbit/s bus) before `sendmsg` says EAGAIN.
pub const TXTIME_SNDBUF: libc::c_int = 4 << 20;

/// `setsockopt(SO_TXTIME)` with CLOCK_MONOTONIC, no deadline mode, no error
/// reports (fq sends none), and a send buffer of [`TXTIME_SNDBUF`]
/// (SO_SNDBUFFORCE where permitted, else SO_SNDBUF up to net.core.wmem_max).
pub fn enable(fd: RawFd) -> io::Result<()> {
    let set_int = |opt, v: libc::c_int| {
        // SAFETY: valid fd, pointer to a live c_int of the size passed.
        unsafe {
            libc::setsockopt(
                fd,
                libc::SOL_SOCKET,
                opt,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        }
    };
    if set_int(libc::SO_SNDBUFFORCE, TXTIME_SNDBUF) != 0 {
        // best effort: the default buffer still holds a few hundred frames
        let _ = set_int(libc::SO_SNDBUF, TXTIME_SNDBUF);
    }
    let v = libc::sock_txtime {
        clockid: libc::CLOCK_MONOTONIC,
        flags: 0,
    };
    // SAFETY: valid fd, pointer to a live sock_txtime of the size passed.
    let r = unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            SO_TXTIME,
            (&v as *const libc::sock_txtime).cast(),
            std::mem::size_of::<libc::sock_txtime>() as libc::socklen_t,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

#[repr(C, align(8))]
struct CmsgSpace([u8; 32]);

/// One non-blocking `sendmsg` of `bytes` with `SCM_TXTIME = txtime_ns`; the
/// bytes written, as `write(2)` would return them. The socket must have
/// SO_TXTIME ([`enable`]), else the kernel refuses the cmsg.
pub fn sendmsg_txtime(fd: RawFd, bytes: &[u8], txtime_ns: u64) -> nix::Result<usize> {
    let mut cbuf = CmsgSpace([0; 32]);
    let mut iov = libc::iovec {
        iov_base: bytes.as_ptr() as *mut libc::c_void,
        iov_len: bytes.len(),
    };
    // SAFETY: a zeroed msghdr is valid; every pointer set below outlives the
    // call; the control buffer holds one cmsg of a u64 (CMSG_SPACE(8) = 24 ≤ 32),
    // and CMSG_FIRSTHDR of a buffer that large is never null.
    let r = unsafe {
        let mut msg: libc::msghdr = std::mem::zeroed();
        msg.msg_iov = &mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = cbuf.0.as_mut_ptr().cast();
        msg.msg_controllen = libc::CMSG_SPACE(8) as _;
        let c = libc::CMSG_FIRSTHDR(&msg);
        (*c).cmsg_level = libc::SOL_SOCKET;
        (*c).cmsg_type = SCM_TXTIME;
        (*c).cmsg_len = libc::CMSG_LEN(8) as _;
        std::ptr::write_unaligned(libc::CMSG_DATA(c).cast::<u64>(), txtime_ns);
        libc::sendmsg(fd, &msg, libc::MSG_DONTWAIT)
    };
    if r < 0 {
        Err(nix::errno::Errno::last())
    } else {
        Ok(r as usize)
    }
}
