//! What can stop a daemon before or while it runs. The command line maps each
//! variant to its exit code (src/cli); the daemons only say what went wrong.

use crate::can::SocketError;

/// Errors of the daemons that decide how the process ends. Other failures
/// (files that cannot be written, a panicked thread) travel as plain
/// `anyhow` errors with their context.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// A bad configuration or command line value, found by the daemon
    /// (e.g. while building the law or the delay models).
    #[error("{0}")]
    Config(String),
    /// No usable CAN here: no SocketCAN in the kernel, the interface is
    /// missing, not CAN, down, or cannot carry CAN FD.
    #[error("{0}")]
    NoCan(SocketError),
    /// The kernel refused the socket (permissions).
    #[error("{0}")]
    SocketPermission(SocketError),
    /// Real-time settings refused in strict mode (`--rt --rt-strict`) or invalid.
    #[error("--rt: {0}")]
    Rt(crate::rt::RtError),
    /// Any other socket failure.
    #[error(transparent)]
    Socket(SocketError),
}

impl DaemonError {
    /// A config error with its message.
    pub fn config(e: impl std::fmt::Display) -> Self {
        DaemonError::Config(e.to_string())
    }
}

impl From<SocketError> for DaemonError {
    fn from(e: SocketError) -> Self {
        if e.is_no_can() {
            DaemonError::NoCan(e)
        } else if matches!(e, SocketError::Permission { .. }) {
            DaemonError::SocketPermission(e)
        } else {
            DaemonError::Socket(e)
        }
    }
}

/// Socket errors as `anyhow` errors carrying a [`DaemonError`] (so the
/// command line finds the exit code).
pub fn socket_error(e: SocketError) -> anyhow::Error {
    anyhow::Error::new(DaemonError::from(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn socket_errors_are_sorted_by_what_went_wrong_and_keep_their_message() {
        let e = DaemonError::from(SocketError::NoInterface {
            ifname: "vcan9".into(),
        });
        assert!(matches!(e, DaemonError::NoCan(_)), "{e:?}");
        assert!(e.to_string().contains("`vcan9` does not exist"), "{e}");
        let e = DaemonError::from(SocketError::Permission {
            ifname: "vcan0".into(),
            error: std::io::Error::from_raw_os_error(libc::EPERM),
        });
        assert!(matches!(e, DaemonError::SocketPermission(_)), "{e:?}");
        let e = DaemonError::from(SocketError::TxQueueFull {
            ifname: "vcan0".into(),
            attempts: 3,
        });
        assert!(matches!(e, DaemonError::Socket(_)), "{e:?}");
        assert!(e.to_string().contains("transmit queue"), "{e}");
    }
}
