//! Why a CAN socket operation failed ([`SocketError`]), and the mapping of
//! an OS error to it.

use std::io;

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

pub(super) fn map_io(op: &'static str, ifname: &str, e: io::Error) -> SocketError {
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
