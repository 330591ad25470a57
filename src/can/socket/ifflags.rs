//! The interface's flags through the socket itself (SIOCGIFFLAGS).

use super::CanBus;
use std::os::fd::AsRawFd;

impl CanBus {
    /// Whether the interface is administratively up (`None`: gone or
    /// unknown), by one SIOCGIFFLAGS ioctl on this socket. Same answer as
    /// [`is_up`](super::is_up) (sysfs `flags`), without a path walk: in the VM, opening the
    /// sysfs file cost ~7.7 ms of CPU per read (measured 2026-12-25), which a
    /// daemon checking both links every 20 ms could not afford.
    pub fn link_up(&self) -> Option<bool> {
        let mut req: libc::ifreq = zeroed_ifreq();
        for (d, s) in req
            .ifr_name
            .iter_mut()
            .zip(self.ifname.bytes().take(libc::IFNAMSIZ - 1))
        {
            *d = s as libc::c_char;
        }
        // SAFETY: SIOCGIFFLAGS reads the name and writes the flags of `req`,
        // a live, correctly sized local ifreq.
        let r = unsafe { libc::ioctl(self.as_raw_fd(), libc::SIOCGIFFLAGS as _, &mut req) };
        if r != 0 {
            return None;
        }
        // SAFETY: after a successful SIOCGIFFLAGS the union holds ifru_flags.
        let flags = unsafe { req.ifr_ifru.ifru_flags };
        Some(i32::from(flags) & libc::IFF_UP != 0)
    }
}

/// An all-zero `ifreq` (a plain C struct: zero is a valid value of every field).
fn zeroed_ifreq() -> libc::ifreq {
    // SAFETY: ifreq is a C struct of integers, byte arrays and a union of
    // those; all-zero bytes are a valid value.
    unsafe { std::mem::zeroed() }
}
