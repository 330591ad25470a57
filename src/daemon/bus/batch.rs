//! Batched receive and send behind [`Bus`]: [`Bus::recv_batch`] reads what is
//! queued (at most `max` events, appended to `out` in arrival order, no
//! waiting; on an error the events read before it are in `out`), and
//! [`Bus::try_send_batch`] makes one non-blocking attempt to send `frames` in
//! order: a prefix of [`BatchTx::sent`] frames goes out, handed over at
//! [`BatchTx::t_tx_ns`]. When not all went (transmit queue full, an invalid
//! frame, an error), the caller sends `frames[sent]` with [`Bus::send`]
//! (bounded retry, or the error named) and batches the rest, so no frame is
//! lost and the order holds. `Err`: nothing was sent, the first frame failed.
//!
//! A SocketCAN socket does one `recvmmsg(2)` / `sendmmsg(2)` per batch
//! ([`CanBus::recv_batch`](crate::can::CanBus::recv_batch)); the defaults
//! here, used by the in-memory bus, go one frame at a time.

use super::Bus;
use crate::can::socket::BatchTx;
use crate::can::{RxEvent, SocketError, WireFrame, now_realtime_ns};

/// [`Bus::recv_batch`] by [`Bus::try_recv`].
pub fn recv_one_by_one<B: Bus + ?Sized>(
    bus: &B,
    out: &mut Vec<RxEvent>,
    max: usize,
) -> Result<usize, SocketError> {
    let mut n = 0;
    while n < max {
        match bus.try_recv()? {
            Some(ev) => {
                out.push(ev);
                n += 1;
            }
            None => break,
        }
    }
    Ok(n)
}

/// [`Bus::try_send_batch`] by [`Bus::try_send`].
pub fn send_one_by_one<B: Bus + ?Sized>(
    bus: &B,
    frames: &[WireFrame],
) -> Result<BatchTx, SocketError> {
    let mut t_tx_ns = None;
    let mut sent = 0;
    for f in frames {
        match bus.try_send(f) {
            Ok(Some(info)) => {
                t_tx_ns.get_or_insert(info.t_tx_ns);
                sent += 1;
            }
            Ok(None) => break,
            Err(e) if sent == 0 => return Err(e),
            Err(_) => break,
        }
    }
    Ok(BatchTx {
        sent,
        t_tx_ns: t_tx_ns.unwrap_or_else(now_realtime_ns),
    })
}
