//! What a daemon shell needs from a CAN bus, as a trait: send a frame,
//! receive one with its kernel RX time (error frames included), wait for
//! readiness, alone or together with an absolute-time alarm, and the
//! interface's state.
//!
//! * [`SocketBus`]: the real thing, a SocketCAN socket ([`CanBus`]) opened by
//!   [`open_bus`] with the options of one [`BusRole`].
//! * [`MemNet`] / [`MemBus`]: interfaces and sockets joined in-process, for
//!   host tests of the shells. It behaves like a vcan: every frame a socket
//!   sends reaches every other socket on that interface (the sender only
//!   with `recv_own`),
//!   through the socket's ID filters, stamped with CLOCK_REALTIME; an
//!   interface set down fails sends and receives with `InterfaceDown`; error
//!   frames can be injected; its transmit queue can be made full.

use crate::can::socket::BatchTx;
pub mod batch;
mod mem;
use crate::can::{BusOptions, CanBus, IdMap, RxEvent, SocketError, TxInfo, TxStamp, WireFrame};
use crate::rt::AbsTimer;
pub use mem::{MemAlarm, MemBus, MemNet};
use std::io;
use std::os::fd::AsFd;
use std::time::Duration;

use super::error::DaemonError;

/// A one-shot alarm at an absolute CLOCK_MONOTONIC time (ns), waited on
/// together with a bus ([`Bus::wait_or_alarm`]).
pub trait Alarm: Send {
    /// Fire at monotonic `t` ns (`None`: disarm). A time in the past fires at once.
    fn arm(&mut self, t: Option<u64>) -> io::Result<()>;
    /// The time it is armed with.
    fn armed(&self) -> Option<u64>;
}

impl Alarm for AbsTimer {
    fn arm(&mut self, t: Option<u64>) -> io::Result<()> {
        AbsTimer::arm(self, t)
    }
    fn armed(&self) -> Option<u64> {
        AbsTimer::armed(self)
    }
}

/// One CAN socket as the daemon shells use it. Shared between threads by
/// reference (the gateway receives on a socket in one direction and sends on
/// it in the other).
pub trait Bus: Send + Sync {
    /// The alarm [`wait_or_alarm`](Self::wait_or_alarm) waits on.
    type Alarm: Alarm;

    /// The interface's name.
    fn ifname(&self) -> &str;
    /// Send one frame (bounded retry while the transmit queue is full).
    fn send(&self, frame: &WireFrame) -> Result<TxInfo, SocketError>;
    /// One attempt that never blocks or sleeps: `Ok(None)` when the transmit
    /// queue is full (ENOBUFS/EAGAIN), the frame not sent.
    fn try_send(&self, frame: &WireFrame) -> Result<Option<TxInfo>, SocketError>;
    /// Receive one frame or error frame, waiting at most `timeout` (`None`:
    /// forever, `Some(ZERO)`: non-blocking); `Ok(None)`: nothing in time.
    fn recv(&self, timeout: Option<Duration>) -> Result<Option<RxEvent>, SocketError>;
    /// Non-blocking receive.
    fn try_recv(&self) -> Result<Option<RxEvent>, SocketError> {
        self.recv(Some(Duration::ZERO))
    }
    /// At most `max` queued events appended to `out`, without blocking ([`batch`]).
    fn recv_batch(&self, out: &mut Vec<RxEvent>, max: usize) -> Result<usize, SocketError> {
        batch::recv_one_by_one(self, out, max)
    }
    /// One non-blocking attempt to send a prefix of `frames` ([`batch`]).
    fn try_send_batch(&self, frames: &[WireFrame]) -> Result<BatchTx, SocketError> {
        batch::send_one_by_one(self, frames)
    }
    /// Wait until a frame can be read; false on timeout (or a signal).
    fn wait_readable(&self, timeout: Option<Duration>) -> Result<bool, SocketError>;
    /// Whether the interface is up (`None`: unknown or missing).
    fn is_up(&self) -> Option<bool>;
    /// A new, disarmed alarm for [`wait_or_alarm`](Self::wait_or_alarm).
    fn alarm(&self) -> io::Result<Self::Alarm>;
    /// Wait at most `cap` until a frame can be read or `alarm` fires.
    /// `Some(t)` when the alarm fired (it was armed for `t`; it is disarmed
    /// now), `None` otherwise. A signal ends the wait early with `None`.
    fn wait_or_alarm(&self, alarm: &mut Self::Alarm, cap: Duration) -> io::Result<Option<u64>>;
    /// Set the socket up for [`send_at`](Self::send_at) (SO_TXTIME). A bus
    /// without a qdisc (in memory) needs nothing.
    fn enable_txtime(&self) -> Result<(), SocketError> {
        Ok(())
    }
    /// [`send`](Self::send), handing the frame to the kernel with its release
    /// instant (CLOCK_MONOTONIC ns) for the interface's `fq` qdisc
    /// (`can::txtime`). A bus without a qdisc sends at once.
    fn send_at(&self, frame: &WireFrame, txtime_ns: u64) -> Result<TxInfo, SocketError> {
        let _ = txtime_ns;
        self.send(frame)
    }
    /// Frames the kernel dropped for this socket's receive queue so far
    /// (SO_RXQ_OVFL / SO_MEMINFO): lost before the daemon could read them.
    /// `None`: not known (a bus without a kernel).
    fn rx_kernel_drops(&self) -> Option<u64> {
        None
    }
    /// Kernel TX stamps that arrived since the last call, appended to `out`
    /// (non-blocking). A bus without a kernel (in memory) has none.
    fn poll_tx_stamps(&self, out: &mut Vec<TxStamp>) -> Result<usize, SocketError> {
        let _ = out;
        Ok(0)
    }
}

// ---------------------------------------------------------------- SocketCAN

/// The daemons' SocketCAN socket.
#[derive(Debug)]
pub struct SocketBus(CanBus);

impl SocketBus {
    /// The socket itself (stamps, stats, filters).
    pub fn socket(&self) -> &CanBus {
        &self.0
    }
}

impl Bus for SocketBus {
    type Alarm = AbsTimer;

    fn ifname(&self) -> &str {
        self.0.ifname()
    }
    fn rx_kernel_drops(&self) -> Option<u64> {
        Some(self.0.stats().rx_kernel_drops)
    }
    fn send(&self, frame: &WireFrame) -> Result<TxInfo, SocketError> {
        self.0.send(frame)
    }
    fn try_send(&self, frame: &WireFrame) -> Result<Option<TxInfo>, SocketError> {
        self.0.try_send(frame)
    }
    fn recv(&self, timeout: Option<Duration>) -> Result<Option<RxEvent>, SocketError> {
        self.0.recv(timeout)
    }
    fn try_recv(&self) -> Result<Option<RxEvent>, SocketError> {
        self.0.try_recv()
    }
    fn recv_batch(&self, out: &mut Vec<RxEvent>, max: usize) -> Result<usize, SocketError> {
        self.0.recv_batch(out, max)
    }
    fn try_send_batch(&self, frames: &[WireFrame]) -> Result<BatchTx, SocketError> {
        self.0.try_send_batch(frames)
    }
    fn wait_readable(&self, timeout: Option<Duration>) -> Result<bool, SocketError> {
        self.0.wait_readable(timeout)
    }
    fn is_up(&self) -> Option<bool> {
        self.0.link_up()
    }
    fn alarm(&self) -> io::Result<AbsTimer> {
        AbsTimer::new()
    }
    fn enable_txtime(&self) -> Result<(), SocketError> {
        self.0.enable_txtime()
    }
    fn send_at(&self, frame: &WireFrame, txtime_ns: u64) -> Result<TxInfo, SocketError> {
        self.0.send_at(frame, txtime_ns)
    }
    fn poll_tx_stamps(&self, out: &mut Vec<TxStamp>) -> Result<usize, SocketError> {
        self.0.poll_tx_stamps(out)
    }
    fn wait_or_alarm(&self, alarm: &mut AbsTimer, cap: Duration) -> io::Result<Option<u64>> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        let ms = u16::try_from(cap.as_millis()).unwrap_or(u16::MAX);
        let sock = self.0.as_fd();
        let mut fds = [
            PollFd::new(sock, PollFlags::POLLIN),
            PollFd::new(alarm.as_fd(), PollFlags::POLLIN),
        ];
        match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(_) => {}
            Err(nix::errno::Errno::EINTR) => return Ok(None),
            Err(e) => return Err(e.into()),
        }
        let fired = fds[1].revents().is_some_and(|r| !r.is_empty());
        if !fired {
            return Ok(None);
        }
        let t = alarm.armed();
        alarm.clear();
        Ok(t)
    }
}

/// What a socket is opened for: each role has its options in one place.
#[derive(Clone, Debug)]
pub enum BusRole {
    /// The plant's or the controller's socket: the loop's ID block only,
    /// CAN FD as configured, a large receive buffer, kernel TX stamps when
    /// `tx_stamps` (`can.tx_stamps`).
    Loop {
        fd: bool,
        ids: IdMap,
        tx_stamps: bool,
    },
    /// One of the gateway's two sockets: everything, FD when the
    /// interface's MTU allows it, a very large receive buffer.
    Gateway,
    /// A CANopen node: our own frames back when `recv_own`, no error frames.
    Canopen {
        recv_own: bool,
        filters: Option<Vec<(u32, u32)>>,
    },
}

/// Receive buffer of the plant's and the controller's socket, bytes (about
/// 1300 classic frames; SO_RCVBUFFORCE when permitted, else capped by
/// net.core.rmem_max).
pub const DAEMON_RCVBUF: usize = 1 << 20;

/// Receive buffer of each gateway socket, bytes: a burst waits here while the
/// forwarding thread is descheduled (the kernel's default holds ~200 frames).
pub const GATEWAY_RCVBUF: usize = 4 << 20;

impl BusRole {
    /// The socket options of this role on interface `iface`.
    pub fn options(&self, iface: &str) -> BusOptions {
        match self {
            BusRole::Loop { fd, ids, tx_stamps } => BusOptions {
                fd: *fd,
                tx_stamps: *tx_stamps,
                filters: Some(vec![ids.block_filter()]),
                // A flood on the loop's IDs while the daemon is descheduled must not
                // overflow the kernel's default buffer (~200 frames) and drop real
                // frames: every frame is read and counted.
                rcvbuf: Some(DAEMON_RCVBUF),
                ..BusOptions::default()
            },
            BusRole::Gateway => {
                let mtu: u32 = std::fs::read_to_string(format!("/sys/class/net/{iface}/mtu"))
                    .ok()
                    .and_then(|s| s.trim().parse().ok())
                    .unwrap_or(16);
                BusOptions {
                    fd: mtu >= libc::CANFD_MTU as u32,
                    rcvbuf: Some(GATEWAY_RCVBUF),
                    ..BusOptions::default()
                }
            }
            BusRole::Canopen { recv_own, filters } => BusOptions {
                recv_own: *recv_own,
                filters: filters.clone(),
                error_frames: false,
                ..BusOptions::default()
            },
        }
    }
}

/// Open a daemon's socket on `iface` for `role`. A missing interface or
/// kernel support is [`DaemonError::NoCan`].
pub fn open_bus(iface: &str, role: &BusRole) -> Result<SocketBus, DaemonError> {
    Ok(SocketBus(CanBus::open(iface, role.options(iface))?))
}

/// Open a loop node's socket (plant or controller) on `can.interface`, with
/// the loop's ID block and `can.fd`.
pub fn open_loop_bus(cfg: &crate::config::LoopConfig) -> Result<SocketBus, DaemonError> {
    let ids = loop_ids(cfg)?;
    open_bus(
        &cfg.can.interface,
        &BusRole::Loop {
            fd: cfg.can.fd,
            ids,
            tx_stamps: cfg.can.tx_stamps,
        },
    )
}

/// The loop's ID block (`can.base_id`); a bad base is a config error.
pub fn loop_ids(cfg: &crate::config::LoopConfig) -> Result<IdMap, DaemonError> {
    IdMap::new(cfg.can.base_id).map_err(|e| DaemonError::Config(format!("can.base_id: {e}")))
}

/// candump `-L` log of everything a daemon sends and receives (`can.log`).
pub struct BusLog {
    w: Option<crate::can::dump::DumpWriter<std::io::LineWriter<std::fs::File>>>,
    iface: String,
}

impl BusLog {
    pub fn open(path: Option<&str>, iface: &str) -> anyhow::Result<BusLog> {
        let w = match path {
            Some(p) => {
                let f = super::common::create_output(std::path::Path::new(p), "can.log")?;
                Some(crate::can::dump::DumpWriter::new(std::io::LineWriter::new(
                    f,
                )))
            }
            None => None,
        };
        Ok(BusLog {
            w,
            iface: iface.to_string(),
        })
    }
    pub fn rx(&mut self, ev: &RxEvent) {
        if let Some(w) = &mut self.w {
            let _ = w.write_event(&self.iface, ev);
        }
    }
    pub fn tx(&mut self, t_ns: i64, f: &WireFrame) {
        if let Some(w) = &mut self.w {
            let _ = w.write_frame(t_ns, &self.iface, f);
        }
    }
    pub fn flush(&mut self) {
        if let Some(w) = &mut self.w {
            let _ = w.flush();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rt::MonoTime;
    use socketcan::{Id, StandardId};

    fn frame(id: u16, b: u8) -> WireFrame {
        WireFrame::new(Id::Standard(StandardId::new(id).unwrap()), false, &[b])
    }

    #[test]
    fn mem_bus_delivers_to_others_on_the_interface_through_filters() {
        let net = MemNet::new();
        let ids = IdMap::new(0x100).unwrap();
        let a = net.open_filtered("vcanA", None);
        let b = net.open(
            "vcanA",
            &BusRole::Loop {
                fd: false,
                ids,
                tx_stamps: false,
            },
        );
        let other = net.open_filtered("vcanB", None);
        a.send(&frame(0x101, 1)).unwrap();
        a.send(&frame(0x300, 2)).unwrap(); // outside the loop's block
        let Some(RxEvent::Frame(r)) = b.try_recv().unwrap() else {
            panic!("b gets the frame in its block");
        };
        assert_eq!(r.frame, frame(0x101, 1));
        assert!(b.try_recv().unwrap().is_none(), "filtered out");
        assert!(a.try_recv().unwrap().is_none(), "not the sender");
        let own = net.open_with("vcanA", None, true);
        own.send(&frame(0x103, 4)).unwrap();
        assert!(matches!(own.try_recv().unwrap(), Some(RxEvent::Frame(r)) if r.own));
        assert!(matches!(a.try_recv().unwrap(), Some(RxEvent::Frame(r)) if !r.own));
        assert!(b.try_recv().unwrap().is_some());
        assert!(other.try_recv().unwrap().is_none(), "another interface");
        assert_eq!(net.sent("vcanA").len(), 3);
        // blocking receive wakes on a frame from another thread
        std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(Duration::from_millis(20));
                a.send(&frame(0x102, 3)).unwrap();
            });
            let got = b.recv(Some(Duration::from_secs(10))).unwrap();
            assert!(matches!(got, Some(RxEvent::Frame(r)) if r.frame == frame(0x102, 3)));
        });
        assert!(b.recv(Some(Duration::from_millis(5))).unwrap().is_none());
    }

    #[test]
    fn mem_bus_interface_down_fails_io_and_errors_arrive_as_error_frames() {
        let net = MemNet::new();
        let a = net.open_filtered("vcanA", None);
        let b = net.open_filtered("vcanA", None);
        net.set_up("vcanA", false);
        assert_eq!(a.is_up(), Some(false));
        assert!(matches!(
            a.send(&frame(1, 1)),
            Err(SocketError::InterfaceDown { .. })
        ));
        assert!(matches!(
            b.recv(Some(Duration::from_millis(1))),
            Err(SocketError::InterfaceDown { .. })
        ));
        net.set_up("vcanA", true);
        net.inject_error("vcanA", 0x4, [0; 8]);
        assert!(matches!(b.try_recv().unwrap(), Some(RxEvent::Error(e)) if e.class == 0x4));
    }

    #[test]
    fn mem_bus_alarm_ends_the_wait_at_its_time() {
        let net = MemNet::new();
        let a = net.open_filtered("vcanA", None);
        let mut alarm = a.alarm().unwrap();
        assert_eq!(
            a.wait_or_alarm(&mut alarm, Duration::from_millis(5))
                .unwrap(),
            None
        );
        let due = MonoTime::now().0 + 10_000_000;
        alarm.arm(Some(due)).unwrap();
        let fired = a
            .wait_or_alarm(&mut alarm, Duration::from_secs(10))
            .unwrap();
        assert_eq!(fired, Some(due));
        assert!(MonoTime::now().0 >= due);
        assert_eq!(alarm.armed(), None);
    }
}
