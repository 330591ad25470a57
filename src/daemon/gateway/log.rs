//! The gateway's candump `-L` log: the forwarding threads hand records to a
//! logger thread without blocking (a full channel drops the record, counted).

use crate::can::WireFrame;
use crate::can::dump::DumpWriter;
use std::io::{self, BufWriter, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::time::Duration;

#[derive(Clone, Copy)]
pub(super) enum LogEv {
    Frame(WireFrame),
    Error { class: u32, data: [u8; 8] },
}

#[derive(Clone, Copy)]
pub(super) struct LogRec {
    pub t_ns: i64,
    pub iface: u8,
    pub ev: LogEv,
}

/// Non-blocking hand-off to the logger thread: a full channel drops the record (counted).
#[derive(Clone)]
pub(super) struct LogTx {
    pub tx: SyncSender<LogRec>,
    pub dropped: Arc<AtomicU64>,
}

impl LogTx {
    pub fn frame(&self, t_ns: i64, iface: u8, f: &WireFrame) {
        self.put(LogRec {
            t_ns,
            iface,
            ev: LogEv::Frame(*f),
        });
    }
    pub fn put(&self, r: LogRec) {
        if let Err(TrySendError::Full(_)) = self.tx.try_send(r) {
            self.dropped.fetch_add(1, Relaxed);
        }
    }
}

/// Drains the channel every 20 ms instead of blocking on it: a blocked
/// receiver would make every forwarded frame pay a futex wake-up and a
/// context switch in the forwarding thread.
pub(super) fn logger(
    rx: Receiver<LogRec>,
    file: std::fs::File,
    names: [String; 2],
) -> io::Result<u64> {
    let mut w = DumpWriter::new(BufWriter::with_capacity(1 << 16, file));
    loop {
        let mut closed = false;
        loop {
            match rx.try_recv() {
                Ok(r) => {
                    let name = &names[usize::from(r.iface & 1)];
                    match r.ev {
                        LogEv::Frame(f) => w.write_frame(r.t_ns, name, &f)?,
                        LogEv::Error { class, data } => {
                            w.write_error(name, &crate::can::ErrorReport::new(class, data, r.t_ns))?
                        }
                    }
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    closed = true;
                    break;
                }
            }
        }
        if closed {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    w.flush()?;
    let n = w.lines();
    let mut inner = w.into_inner();
    inner.flush()?;
    inner.get_ref().sync_all()?;
    Ok(n)
}
