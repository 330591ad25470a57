//! Host tests of the gateway's batched receive and send (`Bus::recv_batch`,
//! `Bus::try_send_batch`) and its policy where a batch stops short: the frame
//! there goes the one-frame way (`Bus::send`), is sent or counted `tx_err`,
//! and the rest is batched again — no frame skipped, the order kept.
//!
//! `Choppy` wraps the in-memory bus and cuts batches short on purpose
//! (partial writes, a full transmit queue, failing one-frame sends), like a
//! kernel whose transmit queue fills under a flood.

use dsmc_can::can::socket::BatchTx;
use dsmc_can::can::{
    IdMap, Message, RxEvent, SampleKind, SensorFrame, SocketError, TxInfo, WireFrame,
};
use dsmc_can::daemon::bus::{Bus, MemAlarm, MemBus, MemNet};
use dsmc_can::daemon::common::StopFlag;
use dsmc_can::daemon::gateway::{Gateway, GatewaySettings};
use socketcan::{Id, StandardId};
use std::io;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::time::{Duration, Instant};

/// A [`MemBus`] whose batches stop short: at most `chunk` frames per
/// `try_send_batch`, every `full_every`-th batch call sends nothing (queue
/// full), every `fail_every`-th one-frame `send` fails (queue full after its
/// retries), at most `rchunk` events per `recv_batch`.
struct Choppy {
    inner: MemBus,
    chunk: usize,
    full_every: usize,
    fail_every: usize,
    rchunk: usize,
    batch_calls: AtomicUsize,
    partial: AtomicUsize,
    one_frame: AtomicUsize,
    failed: Mutex<Vec<WireFrame>>,
}

impl Choppy {
    fn new(inner: MemBus, chunk: usize, full_every: usize, fail_every: usize) -> Choppy {
        Choppy {
            inner,
            chunk,
            full_every,
            fail_every,
            rchunk: 5,
            batch_calls: AtomicUsize::new(0),
            partial: AtomicUsize::new(0),
            one_frame: AtomicUsize::new(0),
            failed: Mutex::new(Vec::new()),
        }
    }
}

impl Bus for Choppy {
    type Alarm = MemAlarm;
    fn ifname(&self) -> &str {
        self.inner.ifname()
    }
    fn send(&self, frame: &WireFrame) -> Result<TxInfo, SocketError> {
        let k = self.one_frame.fetch_add(1, Relaxed) + 1;
        if self.fail_every > 0 && k.is_multiple_of(self.fail_every) {
            self.failed.lock().unwrap().push(*frame);
            return Err(SocketError::TxQueueFull {
                ifname: self.ifname().into(),
                attempts: 20,
            });
        }
        self.inner.send(frame)
    }
    fn try_send(&self, frame: &WireFrame) -> Result<Option<TxInfo>, SocketError> {
        self.inner.try_send(frame)
    }
    fn recv(&self, timeout: Option<Duration>) -> Result<Option<RxEvent>, SocketError> {
        self.inner.recv(timeout)
    }
    fn recv_batch(&self, out: &mut Vec<RxEvent>, max: usize) -> Result<usize, SocketError> {
        self.inner.recv_batch(out, max.min(self.rchunk))
    }
    fn try_send_batch(&self, frames: &[WireFrame]) -> Result<BatchTx, SocketError> {
        let k = self.batch_calls.fetch_add(1, Relaxed) + 1;
        let take = if k.is_multiple_of(self.full_every) {
            0
        } else {
            frames.len().min(self.chunk)
        };
        if take < frames.len() {
            self.partial.fetch_add(1, Relaxed);
        }
        self.inner.try_send_batch(&frames[..take])
    }
    fn wait_readable(&self, timeout: Option<Duration>) -> Result<bool, SocketError> {
        self.inner.wait_readable(timeout)
    }
    fn is_up(&self) -> Option<bool> {
        self.inner.is_up()
    }
    fn alarm(&self) -> io::Result<MemAlarm> {
        self.inner.alarm()
    }
    fn wait_or_alarm(&self, alarm: &mut MemAlarm, cap: Duration) -> io::Result<Option<u64>> {
        self.inner.wait_or_alarm(alarm, cap)
    }
}

/// Test frame `k`: a SENSOR frame of loop 0 carrying `k` (IDs alternate
/// between the sensor frame and a foreign ID, so order is checked per ID).
fn frame(k: u32) -> WireFrame {
    if k % 3 == 2 {
        let id = Id::Standard(StandardId::new(0x7A0).unwrap());
        return WireFrame::new(id, false, &k.to_le_bytes());
    }
    SensorFrame {
        seq: k as u8,
        index: 0,
        count: 1,
        kind: SampleKind::State,
        t_us: 0,
        value: k as f32,
    }
    .encode(&IdMap::default())
    .unwrap()
}

/// The counter a test frame carries (`None`: a start-up probe).
fn counter(f: &WireFrame) -> Option<u32> {
    match Message::decode_frame(f, &IdMap::default()) {
        Ok(Message::Sensor(s)) => Some(s.value as u32),
        _ => Some(u32::from_le_bytes(f.data().get(..4)?.try_into().ok()?)),
    }
}

fn zero_delay() -> GatewaySettings {
    GatewaySettings {
        a: "memA".into(),
        b: "memB".into(),
        status_period: Duration::ZERO,
        reports: false,
        ..GatewaySettings::default()
    }
}

/// Flood `n` frames into memA through a gateway on `Choppy` sockets; returns
/// the counters of what arrived on memB (in order), the a->b summary
/// (forwarded, tx_err) and the egress socket's record.
fn flood(n: u32, egress: impl FnOnce(MemBus) -> Choppy) -> (Vec<u32>, (u64, u64), Choppy) {
    let net = MemNet::new();
    let (plant, controller) = (
        net.open_filtered("memA", None),
        net.open_filtered("memB", None),
    );
    let gw_a = Choppy::new(net.open_filtered("memA", None), usize::MAX, usize::MAX, 0);
    let gw_b = egress(net.open_filtered("memB", None));
    let stop = StopFlag::new();
    let gw = Gateway::new(&zero_delay()).unwrap();
    let (got, summary) = std::thread::scope(|s| {
        let h = s.spawn(|| gw.run(&gw_a, &gw_b, &stop));
        // the forwarding threads are running once a frame crosses
        let t0 = Instant::now();
        let probe = WireFrame::new(Id::Standard(StandardId::new(0x7FF).unwrap()), false, &[]);
        while t0.elapsed() < Duration::from_secs(30) {
            plant.send(&probe).unwrap();
            if let Ok(Some(_)) = controller.recv(Some(Duration::from_millis(20))) {
                break;
            }
        }
        while let Ok(Some(_)) = controller.try_recv() {}
        let probes = net.sent("memA").len() as u64;
        // every frame written before the gateway reads any: one flood
        for k in 0..n {
            plant.send(&frame(k)).unwrap();
        }
        let mut got = Vec::new();
        let until = Instant::now() + Duration::from_secs(20);
        let expected = n as usize - gw_b.failed.lock().unwrap().len();
        while got.len() < expected && Instant::now() < until {
            if let Ok(Some(RxEvent::Frame(r))) = controller.recv(Some(Duration::from_millis(50))) {
                got.extend(counter(&r.frame));
            }
            let expected_now = n as usize - gw_b.failed.lock().unwrap().len();
            if got.len() >= expected_now {
                break;
            }
        }
        // nothing more arrives
        std::thread::sleep(Duration::from_millis(100));
        while let Ok(Some(RxEvent::Frame(r))) = controller.try_recv() {
            got.extend(counter(&r.frame));
        }
        stop.stop();
        let sm = h.join().unwrap().unwrap();
        let c = sm.ab.counters;
        (got, (c.forwarded - probes, c.tx_errors))
    });
    (got, summary, gw_b)
}

#[test]
fn gateway_batch_partial_writes_and_full_queues_lose_nothing_and_keep_the_order() {
    let n = 600;
    let (got, (fwd, tx_err), b) = flood(n, |m| Choppy::new(m, 7, 4, 0));
    assert_eq!(got, (0..n).collect::<Vec<_>>(), "every frame, in order");
    assert_eq!((fwd, tx_err), (u64::from(n), 0));
    // the short batches really happened, and their frames went one by one
    assert!(b.partial.load(Relaxed) > 10, "{}", b.partial.load(Relaxed));
    assert!(
        b.one_frame.load(Relaxed) > 10,
        "{}",
        b.one_frame.load(Relaxed)
    );
}

#[test]
fn gateway_batch_a_frame_whose_one_frame_send_fails_is_counted_and_the_rest_still_go_in_order() {
    let n = 400;
    let (got, (fwd, tx_err), b) = flood(n, |m| Choppy::new(m, 5, 3, 4));
    let failed: Vec<u32> = b
        .failed
        .lock()
        .unwrap()
        .iter()
        .filter_map(counter)
        .collect();
    assert!(failed.len() > 5, "the failing path ran: {failed:?}");
    let expected: Vec<u32> = (0..n).filter(|k| !failed.contains(k)).collect();
    assert_eq!(got, expected, "all but the failed ones, in order");
    assert_eq!(tx_err, failed.len() as u64, "each failure counted tx_err");
    assert_eq!(fwd + tx_err, u64::from(n), "forwarded + tx_err = received");
}

#[test]
fn mem_bus_batches_one_by_one_keep_order_and_stop_at_a_full_queue() {
    let net = MemNet::new();
    let tx = net.open_filtered("memA", None);
    let rx = net.open_filtered("memA", None);
    let frames: Vec<WireFrame> = (0..10).map(frame).collect();
    let b = tx.try_send_batch(&frames).unwrap();
    assert_eq!(b.sent, 10);
    let mut out = Vec::new();
    assert_eq!(rx.recv_batch(&mut out, 4).unwrap(), 4);
    assert_eq!(rx.recv_batch(&mut out, 100).unwrap(), 6);
    assert_eq!(rx.recv_batch(&mut out, 100).unwrap(), 0);
    let got: Vec<u32> = out
        .iter()
        .map(|e| match e {
            RxEvent::Frame(r) => counter(&r.frame).unwrap(),
            RxEvent::Error(_) => u32::MAX,
        })
        .collect();
    assert_eq!(got, (0..10).collect::<Vec<_>>());
    net.set_tx_full("memA", true);
    assert_eq!(tx.try_send_batch(&frames).unwrap().sent, 0);
    net.set_up("memA", false);
    assert!(matches!(
        tx.try_send_batch(&frames),
        Err(SocketError::InterfaceDown { .. })
    ));
}
