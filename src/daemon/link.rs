//! The link state of a daemon's interface: an interface taken down is a
//! reported, temporary state (logged, in the STATUS fault bits), not an exit.

use super::bus::Bus;
use super::common::RateLimit;
use crate::can::{RxEvent, SocketError};
use std::time::{Duration, Instant};

/// STATUS frames keep [`fault::INTERFACE_DOWN`](crate::can::fault::INTERFACE_DOWN)
/// set after the link is back for at least this long ...
pub const DOWN_REPORT_FOR: Duration = Duration::from_secs(1);
/// ... and in at least this many STATUS frames (so a slow heartbeat shows it too).
pub const DOWN_REPORT_MIN_STATUS: u32 = 3;
/// While down, the interface flags are read at most this often to see it come back.
const PROBE_EVERY: Duration = Duration::from_millis(50);

/// Turns "interface down" into a reported, temporary state instead of an exit:
/// receive results pass through [`LinkWatch::recv`], which logs the outage
/// (once, then rate-limited), waits `backoff` so a down link does not spin the
/// loop, and reports recovery on the next good receive or when the interface
/// flags (sysfs) say it is up again. The socket itself keeps working once the
/// link is up again (tests/bus/wire.rs).
///
/// While the link is down nothing can be sent, so the outage is reported after
/// it: [`LinkWatch::status_faults`] gives `INTERFACE_DOWN` while down and for
/// [`DOWN_REPORT_FOR`] and at least [`DOWN_REPORT_MIN_STATUS`] STATUS frames
/// after recovery.
#[derive(Debug)]
pub struct LinkWatch {
    who: &'static str,
    /// What the daemon does meanwhile, for the outage message.
    meanwhile: &'static str,
    ifname: String,
    down_since: Option<Instant>,
    /// CLOCK_REALTIME ns when the outage was seen: a frame the kernel received
    /// before it (still queued in the socket) does not show the link is back.
    down_since_rt: i64,
    /// When the link came back and how many STATUS frames reported the outage since.
    recovered: Option<(Instant, u32)>,
    /// While down, how often the interface flags are read.
    probe: RateLimit,
    warn: RateLimit,
    /// Outages seen.
    pub outages: u64,
}

impl LinkWatch {
    pub fn new(who: &'static str) -> Self {
        Self::with_meanwhile(who, "holding the fail-safe logic")
    }

    /// `meanwhile` says what the daemon keeps doing while the link is down.
    pub fn with_meanwhile(who: &'static str, meanwhile: &'static str) -> Self {
        LinkWatch {
            who,
            meanwhile,
            ifname: String::new(),
            down_since: None,
            down_since_rt: i64::MIN,
            recovered: None,
            probe: RateLimit::new(PROBE_EVERY),
            warn: RateLimit::new(Duration::from_secs(1)),
            outages: 0,
        }
    }

    /// True while the interface is down.
    pub fn is_down(&self) -> bool {
        self.down_since.is_some()
    }

    /// The link is down (an ENETDOWN, or its flags): logged and counted once
    /// per outage, then rate limited. True when this starts a new outage.
    pub fn went_down(&mut self, ifname: &str, now: Instant) -> bool {
        if self.down_since.is_some() {
            if let Some(n) = self.warn.ready(now) {
                tracing::warn!(
                    "{}: interface {ifname} still down ({n} retries since the last message)",
                    self.who
                );
            }
            return false;
        }
        self.down_since = Some(now);
        self.down_since_rt = crate::can::now_realtime_ns();
        self.recovered = None;
        self.outages += 1;
        self.ifname = ifname.to_string();
        let _ = self.warn.ready(now);
        tracing::warn!(
            "{}: interface {ifname} is down: {}, waiting for it to come back (`ip link set {ifname} up`)",
            self.who,
            self.meanwhile
        );
        true
    }

    /// The link works again: logs the recovery and starts the report window.
    /// True when it was down.
    pub fn came_up(&mut self, now: Instant) -> bool {
        let Some(t) = self.down_since.take() else {
            return false;
        };
        self.recovered = Some((now, 0));
        tracing::info!(
            "{}: interface {} up again after {:.1} s: resuming (outage {})",
            self.who,
            self.ifname,
            now.saturating_duration_since(t).as_secs_f64(),
            self.outages
        );
        true
    }

    /// While down, read the interface flags (at most every 50 ms): recovery is
    /// seen even when no frame arrives. `up` overrides the sysfs read (tests).
    fn probe(&mut self, now: Instant, up: impl FnOnce(&str) -> Option<bool>) {
        if self.down_since.is_none() || self.probe.ready(now).is_none() {
            return;
        }
        if up(&self.ifname) == Some(true) {
            self.came_up(now);
        }
    }

    /// Fault bits for a STATUS frame about to be sent at `now`; each call
    /// counts as one frame reporting the outage.
    pub fn status_faults(&mut self, now: Instant) -> u16 {
        if self.down_since.is_some() {
            return crate::can::fault::INTERFACE_DOWN;
        }
        match &mut self.recovered {
            Some((t, n))
                if *n < DOWN_REPORT_MIN_STATUS
                    || now.saturating_duration_since(*t) < DOWN_REPORT_FOR =>
            {
                *n += 1;
                crate::can::fault::INTERFACE_DOWN
            }
            Some(_) => {
                self.recovered = None;
                0
            }
            None => 0,
        }
    }

    /// A send result: a frame sent means the link is up, `InterfaceDown`
    /// means it is down (seen even when no receive reports it).
    pub fn on_send<T>(&mut self, r: &Result<T, SocketError>) {
        self.on_send_at(r, Instant::now());
    }

    fn on_send_at<T>(&mut self, r: &Result<T, SocketError>, now: Instant) {
        match r {
            Ok(_) => {
                self.came_up(now);
            }
            Err(SocketError::InterfaceDown { ifname }) => {
                self.went_down(ifname, now);
            }
            Err(_) => {}
        }
    }

    /// A receive result: frames and timeouts pass; `InterfaceDown` is logged,
    /// waited out for `backoff` and turned into `Ok(None)`; other errors stay errors.
    pub fn recv(
        &mut self,
        r: Result<Option<RxEvent>, SocketError>,
        backoff: Duration,
    ) -> anyhow::Result<Option<RxEvent>> {
        self.recv_at(r, backoff, Instant::now(), crate::can::socket::is_up)
    }

    /// Receive on `bus` (`timeout` as [`Bus::recv`]) through [`recv`](Self::recv);
    /// while down, recovery is read from the bus's interface state.
    pub fn recv_on<B: Bus>(
        &mut self,
        bus: &B,
        timeout: Option<Duration>,
        backoff: Duration,
    ) -> anyhow::Result<Option<RxEvent>> {
        let r = match timeout {
            Some(Duration::ZERO) => bus.try_recv(),
            t => bus.recv(t),
        };
        self.recv_at(r, backoff, Instant::now(), |_| bus.is_up())
    }

    fn recv_at(
        &mut self,
        r: Result<Option<RxEvent>, SocketError>,
        backoff: Duration,
        now: Instant,
        up: impl FnOnce(&str) -> Option<bool>,
    ) -> anyhow::Result<Option<RxEvent>> {
        match r {
            Ok(ev) => {
                let rx_ns = match &ev {
                    Some(RxEvent::Frame(r)) => Some(r.t_rx_ns),
                    Some(RxEvent::Error(e)) => Some(e.t_rx_ns),
                    None => None,
                };
                match rx_ns {
                    // received after the outage began: the link is up
                    Some(t) if t >= self.down_since_rt => {
                        self.came_up(now);
                    }
                    // a frame queued before it, or no frame: ask the flags
                    _ => self.probe(now, up),
                }
                Ok(ev)
            }
            Err(SocketError::InterfaceDown { ifname }) => {
                self.went_down(&ifname, now);
                std::thread::sleep(backoff.max(Duration::from_millis(1)));
                Ok(None)
            }
            Err(e) => Err(super::error::socket_error(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::{Received, WireFrame, fault::INTERFACE_DOWN};

    fn down() -> Result<Option<RxEvent>, SocketError> {
        Err(SocketError::InterfaceDown {
            ifname: "vcanX".into(),
        })
    }
    fn frame() -> Result<Option<RxEvent>, SocketError> {
        let f = WireFrame::new(
            socketcan::Id::Standard(socketcan::StandardId::ZERO),
            false,
            &[1],
        );
        Ok(Some(RxEvent::Frame(Received::new(
            f,
            crate::can::now_realtime_ns(),
        ))))
    }
    /// A frame the kernel received long before (queued in the socket).
    fn queued_frame() -> Result<Option<RxEvent>, SocketError> {
        match frame() {
            Ok(Some(RxEvent::Frame(mut r))) => {
                r.t_rx_ns -= 10_000_000_000;
                Ok(Some(RxEvent::Frame(r)))
            }
            other => other,
        }
    }
    const B: Duration = Duration::from_millis(1);
    fn ms(t0: Instant, v: u64) -> Instant {
        t0 + Duration::from_millis(v)
    }

    #[test]
    fn link_watch_counts_one_outage_per_down_period() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        assert!(!w.is_down());
        assert_eq!(w.status_faults(t0), 0);
        assert!(w.recv_at(down(), B, t0, |_| None).unwrap().is_none());
        assert!(w.is_down());
        // More errors and timeouts while down (flags still down): the same outage.
        assert!(
            w.recv_at(down(), B, ms(t0, 10), |_| None)
                .unwrap()
                .is_none()
        );
        assert!(
            w.recv_at(Ok(None), B, ms(t0, 20), |_| Some(false))
                .unwrap()
                .is_none()
        );
        assert!(w.is_down());
        assert_eq!(w.outages, 1);
        assert_eq!(w.status_faults(ms(t0, 30)), INTERFACE_DOWN);
        // A frame ends it and passes through.
        assert!(matches!(
            w.recv_at(frame(), B, ms(t0, 40), |_| None).unwrap(),
            Some(RxEvent::Frame(_))
        ));
        assert!(!w.is_down());
        // A second outage counts again.
        w.recv_at(down(), B, ms(t0, 5000), |_| None).unwrap();
        assert_eq!(w.outages, 2);
        assert!(w.is_down());
    }

    #[test]
    fn link_watch_reports_down_for_a_second_and_three_status_frames_after_recovery() {
        let t0 = Instant::now();
        // Fast heartbeat (50 ms): the bit stays for 1 s after recovery, then clears.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, |_| None).unwrap();
        w.recv_at(frame(), B, ms(t0, 500), |_| None).unwrap();
        let up = ms(t0, 500);
        let bits: Vec<u16> = (0..30)
            .map(|i| w.status_faults(up + Duration::from_millis(50 * i)))
            .collect();
        let set = bits.iter().take_while(|b| **b == INTERFACE_DOWN).count();
        assert_eq!(set, 20, "{bits:?}"); // t = 0, 50, ..., 950 ms after recovery
        assert!(bits[set..].iter().all(|b| *b == 0), "{bits:?}");
        // Slow heartbeat (2 s): still three frames carry it.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, |_| None).unwrap();
        w.recv_at(frame(), B, ms(t0, 100), |_| None).unwrap();
        let bits: Vec<u16> = (0..5)
            .map(|i| w.status_faults(ms(t0, 100 + 2000 * i)))
            .collect();
        assert_eq!(bits, [INTERFACE_DOWN, INTERFACE_DOWN, INTERFACE_DOWN, 0, 0]);
        // A new outage inside the window restarts it.
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, |_| None).unwrap();
        w.recv_at(frame(), B, ms(t0, 100), |_| None).unwrap();
        assert_eq!(w.status_faults(ms(t0, 900)), INTERFACE_DOWN);
        w.recv_at(down(), B, ms(t0, 950), |_| None).unwrap();
        w.recv_at(frame(), B, ms(t0, 1000), |_| None).unwrap();
        assert_eq!(w.outages, 2);
        for t in [1000, 1500, 1990] {
            assert_eq!(w.status_faults(ms(t0, t)), INTERFACE_DOWN, "at {t} ms");
        }
        assert_eq!(w.status_faults(ms(t0, 2010)), 0);
    }

    #[test]
    fn link_watch_a_frame_queued_before_the_outage_does_not_end_it() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, |_| None).unwrap();
        // read after the link went down, received before: still down
        assert!(
            w.recv_at(queued_frame(), B, ms(t0, 5), |_| Some(false))
                .unwrap()
                .is_some()
        );
        assert!(w.is_down());
        // one received after it ends the outage
        w.recv_at(frame(), B, ms(t0, 10), |_| None).unwrap();
        assert!(!w.is_down());
        assert_eq!(w.outages, 1);
    }

    #[test]
    fn link_watch_sees_recovery_from_the_flags_without_traffic() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.recv_at(down(), B, t0, |_| None).unwrap();
        w.recv_at(Ok(None), B, ms(t0, 10), |_| Some(false)).unwrap();
        assert!(w.is_down());
        // Up now, but the flags are read at most every 50 ms.
        w.recv_at(Ok(None), B, ms(t0, 30), |_| Some(true)).unwrap();
        assert!(w.is_down());
        w.recv_at(Ok(None), B, ms(t0, 70), |_| Some(true)).unwrap();
        assert!(!w.is_down());
        assert_eq!(w.status_faults(ms(t0, 80)), INTERFACE_DOWN);
        assert_eq!(w.outages, 1);
        // Direct transitions (the gateway's main thread uses these).
        let mut g = LinkWatch::with_meanwhile("gw", "forwarding the other direction");
        assert!(!g.came_up(t0));
        assert!(g.went_down("vcanY", t0));
        assert!(!g.went_down("vcanY", ms(t0, 5)));
        assert!(g.came_up(ms(t0, 10)));
        assert_eq!(g.outages, 1);
    }

    #[test]
    fn link_watch_follows_send_results() {
        let t0 = Instant::now();
        let mut w = LinkWatch::new("test");
        w.on_send_at(&Ok::<(), SocketError>(()), t0);
        assert!(!w.is_down());
        w.on_send_at(
            &Err::<(), _>(SocketError::TxQueueFull {
                ifname: "vcanX".into(),
                attempts: 1,
            }),
            t0,
        );
        assert!(!w.is_down(), "a full queue is not an outage");
        w.on_send_at(
            &Err::<(), _>(SocketError::InterfaceDown {
                ifname: "vcanX".into(),
            }),
            ms(t0, 1),
        );
        w.on_send_at(
            &Err::<(), _>(SocketError::InterfaceDown {
                ifname: "vcanX".into(),
            }),
            ms(t0, 2),
        );
        assert!(w.is_down());
        assert_eq!(w.outages, 1);
        w.on_send_at(&Ok::<(), SocketError>(()), ms(t0, 300));
        assert!(!w.is_down());
        assert_eq!(w.status_faults(ms(t0, 300)), INTERFACE_DOWN);
    }

    #[test]
    fn link_watch_passes_other_errors_through() {
        let mut w = LinkWatch::new("test");
        let e = w
            .recv(
                Err(SocketError::TxQueueFull {
                    ifname: "vcanX".into(),
                    attempts: 3,
                }),
                B,
            )
            .unwrap_err();
        assert!(e.to_string().contains("transmit queue"), "{e}");
        let e = w
            .recv(
                Err(SocketError::NoInterface {
                    ifname: "vcanX".into(),
                }),
                B,
            )
            .unwrap_err();
        assert!(
            matches!(
                e.downcast_ref::<crate::daemon::error::DaemonError>(),
                Some(crate::daemon::error::DaemonError::NoCan(_))
            ),
            "{e}"
        );
        assert!(!w.is_down());
        assert_eq!(w.outages, 0);
    }

    #[test]
    fn link_watch_over_a_bus_reads_recovery_from_its_interface_state() {
        let net = crate::daemon::bus::MemNet::new();
        let a = net.open_filtered("memX", None);
        let mut w = LinkWatch::new("test");
        net.set_up("memX", false);
        assert!(
            w.recv_on(&a, Some(Duration::from_millis(1)), B)
                .unwrap()
                .is_none()
        );
        assert!(w.is_down());
        std::thread::sleep(Duration::from_millis(60));
        assert!(w.recv_on(&a, Some(Duration::ZERO), B).unwrap().is_none());
        assert!(w.is_down(), "still down");
        assert_eq!(w.outages, 1);
        net.set_up("memX", true);
        // no traffic: the interface state (read at most every 50 ms) shows it back
        let t0 = Instant::now();
        while w.is_down() && t0.elapsed() < Duration::from_secs(10) {
            w.recv_on(&a, Some(Duration::from_millis(10)), B).unwrap();
        }
        assert!(!w.is_down());
        assert_eq!(w.outages, 1);
    }
}
