//! Batched socket I/O for a forwarder that must keep up with a saturated bus:
//! `recvmmsg(2)` reads up to [`BATCH`] queued frames in one call, each with
//! its own control messages (kernel RX stamps, SO_RXQ_OVFL drop count), and
//! `sendmmsg(2)` writes up to [`BATCH`] frames in one call.
//!
//! No heap allocation: every buffer lives on the stack for one call. The
//! control messages are parsed by `kernel::read_cmsgs`, as for one frame.

use super::{CanBus, RxEvent, SocketError, WireFrame, frame_bytes, map_io, now_realtime_ns};
use crate::can::kernel::{RawMsg, read_cmsgs};
use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::sync::atomic::Ordering::Relaxed;

/// Frames per `recvmmsg` / `sendmmsg` call (about 3 ms of a saturated
/// 1 Mbit/s bus; the stack buffers of one receive call are ~11 KiB).
pub const BATCH: usize = 32;

/// What one `sendmmsg` call did: `sent` frames (a prefix of the slice) went
/// out; `t_tx_ns` is the CLOCK_REALTIME instant just before the call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchTx {
    pub sent: usize,
    pub t_tx_ns: i64,
}

#[repr(C, align(8))]
#[derive(Clone, Copy)]
struct Cmsg([u8; 128]);

impl CanBus {
    /// Receive what is queued without blocking, at most `max` events,
    /// appended to `out` in arrival order; returns how many. One
    /// `recvmmsg(2)` per [`BATCH`] frames, each with its own kernel RX stamp
    /// and drop count, counted and checked as [`try_recv`](Self::try_recv)
    /// does. On an error the events read before it are in `out`.
    pub fn recv_batch(&self, out: &mut Vec<RxEvent>, max: usize) -> Result<usize, SocketError> {
        let mut got = 0;
        let mut read = 0;
        while read < max {
            let want = (max - read).min(BATCH);
            let n = recv_mmsg(self.as_raw_fd(), want, |m, now| {
                if let Some(ev) = self.event_of(&m, now) {
                    out.push(ev);
                    got += 1;
                }
            })
            .map_err(|e| map_io("receiving", self.ifname(), e))?;
            read += n;
            if n < want {
                break;
            }
        }
        Ok(got)
    }

    /// One non-blocking attempt to send `frames` in order, [`BATCH`] per
    /// `sendmmsg(2)`: a prefix goes out. `sent < frames.len()` when the
    /// transmit queue was full (ENOBUFS/EAGAIN, counted `tx_enobufs`), a
    /// frame is invalid or the kernel stopped early: the caller sends
    /// `frames[sent]` the one-frame way ([`send`](Self::send)), which retries
    /// or names the error. `Err` only when nothing was sent and the first
    /// frame is invalid. With [`tx_stamps`](super::BusOptions::tx_stamps),
    /// one write(2) per frame (each write is booked for its stamps).
    pub fn try_send_batch(&self, frames: &[WireFrame]) -> Result<BatchTx, SocketError> {
        let t_tx_ns = now_realtime_ns();
        let mut sent = 0;
        if self.opts.tx_stamps {
            for f in frames {
                match self.try_send(f) {
                    Ok(Some(_)) => sent += 1,
                    Ok(None) => break,
                    Err(e) if sent == 0 => return Err(e),
                    Err(_) => break,
                }
            }
            return Ok(BatchTx { sent, t_tx_ns });
        }
        while sent < frames.len() {
            let chunk = &frames[sent..frames.len().min(sent + BATCH)];
            let mut raw = [([0u8; 72], 0usize); BATCH];
            let mut k = 0;
            for f in chunk {
                match self.check(f) {
                    Ok(any) => {
                        let (b, n, _) = frame_bytes(&any);
                        raw[k] = (b, n);
                        k += 1;
                    }
                    Err(e) if sent + k == 0 => return Err(e),
                    Err(_) => break,
                }
            }
            if k == 0 {
                break;
            }
            match send_mmsg(self.as_raw_fd(), &raw[..k]) {
                Ok(m) => {
                    self.c.tx_frames.fetch_add(m as u64, Relaxed);
                    sent += m;
                    if m < k {
                        break;
                    }
                }
                Err(e) => {
                    if e.raw_os_error() == Some(libc::ENOBUFS)
                        || e.kind() == io::ErrorKind::WouldBlock
                    {
                        self.c.tx_enobufs.fetch_add(1, Relaxed);
                    }
                    // any other error: the one-frame send of frames[sent] reports it
                    break;
                }
            }
            if k < chunk.len() {
                break;
            }
        }
        Ok(BatchTx { sent, t_tx_ns })
    }
}

/// Read up to `max` (≤ [`BATCH`]) queued messages without blocking; each is
/// handed to `each` in arrival order with the CLOCK_REALTIME instant the call
/// returned (every stamp is before it). Returns how many were read (0: none
/// queued).
fn recv_mmsg(fd: RawFd, max: usize, mut each: impl FnMut(RawMsg, i64)) -> io::Result<usize> {
    let max = max.clamp(1, BATCH);
    let mut bytes = [[0u8; 72]; BATCH];
    let mut cmsg = [Cmsg([0; 128]); BATCH];
    // SAFETY: iovec and mmsghdr are plain C structs; all-zero is valid (null
    // pointers, zero lengths) and every pointer used is set below.
    let mut iov: [libc::iovec; BATCH] = unsafe { std::mem::zeroed() };
    let mut hdr: [libc::mmsghdr; BATCH] = unsafe { std::mem::zeroed() };
    for i in 0..max {
        iov[i].iov_base = bytes[i].as_mut_ptr().cast();
        iov[i].iov_len = 72;
        let h = &mut hdr[i].msg_hdr;
        h.msg_iov = &mut iov[i];
        h.msg_iovlen = 1;
        h.msg_control = cmsg[i].0.as_mut_ptr().cast();
        h.msg_controllen = cmsg[i].0.len() as _;
    }
    // SAFETY: `hdr[..max]` point at live local buffers of the sizes given;
    // the kernel writes at most those sizes. A null timeout: no wait.
    let n = unsafe {
        libc::recvmmsg(
            fd,
            hdr.as_mut_ptr(),
            max as libc::c_uint,
            libc::MSG_DONTWAIT,
            std::ptr::null_mut(),
        )
    };
    if n < 0 {
        let e = io::Error::last_os_error();
        if e.kind() == io::ErrorKind::WouldBlock {
            return Ok(0);
        }
        return Err(e);
    }
    let n = n as usize;
    let now = now_realtime_ns();
    for i in 0..n {
        let mut m = RawMsg {
            bytes: bytes[i],
            n: hdr[i].msg_len as usize,
            flags: hdr[i].msg_hdr.msg_flags,
            ..RawMsg::empty()
        };
        read_cmsgs(&hdr[i].msg_hdr, &mut m);
        each(m, now);
    }
    Ok(n)
}

/// Write `frames` (raw bytes and lengths, ≤ [`BATCH`]) in one `sendmmsg`
/// without blocking. `Ok(k)`: the first `k` went out (`k < len` when the
/// kernel stopped early: the next call reports why); `Err`: the first frame
/// failed (ENOBUFS/EAGAIN included: the caller decides).
fn send_mmsg(fd: RawFd, frames: &[([u8; 72], usize)]) -> io::Result<usize> {
    let n = frames.len().min(BATCH);
    if n == 0 {
        return Ok(0);
    }
    // SAFETY: plain C structs, all-zero valid; pointers set below.
    let mut iov: [libc::iovec; BATCH] = unsafe { std::mem::zeroed() };
    let mut hdr: [libc::mmsghdr; BATCH] = unsafe { std::mem::zeroed() };
    for i in 0..n {
        // sendmmsg only reads through iov_base
        iov[i].iov_base = frames[i].0.as_ptr() as *mut libc::c_void;
        iov[i].iov_len = frames[i].1;
        hdr[i].msg_hdr.msg_iov = &mut iov[i];
        hdr[i].msg_hdr.msg_iovlen = 1;
    }
    // SAFETY: `hdr[..n]` point at live buffers of the lengths given, which
    // the kernel only reads.
    let r = unsafe { libc::sendmmsg(fd, hdr.as_mut_ptr(), n as libc::c_uint, libc::MSG_DONTWAIT) };
    if r < 0 {
        return Err(io::Error::last_os_error());
    }
    Ok(r as usize)
}
