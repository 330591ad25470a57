//! The thin shell of `dsmc bus`: one SocketCAN socket per attached node, one absolute
//! CLOCK_MONOTONIC timer, one thread. Each turn it reads every frame waiting on any socket
//! (kernel RX stamp, CLOCK_REALTIME, mapped to CLOCK_MONOTONIC), hands them to the core,
//! runs the bus to now and writes what the core decided, then sleeps in `ppoll` until a
//! socket is readable or the bus's next event is due (the timer).

use std::os::fd::AsFd;
use std::time::{Duration, Instant};

use anyhow::Context;
use nix::poll::{PollFd, PollFlags, ppoll};
use nix::sys::time::TimeSpec;
use socketcan::{CanAnyFrame, CanErrorFrame};

use crate::can::socket::CanBus;
use crate::can::{RxEvent, SocketError};
use crate::daemon::bus::{BusRole, SocketBus, open_bus};
use crate::daemon::common::StopFlag;
use crate::daemon::error::{DaemonError, socket_error};
use crate::rt::{AbsTimer, ClockOffset, MonoTime, RealTime, set_timer_slack_1ns};

use super::core::{Arrival, BusEmuCore, Output};
use super::{BusEmuSettings, LiveReport, ReleaseStats};

/// Longest sleep between checks of the stop flag and the summaries.
const MAX_WAIT: Duration = Duration::from_millis(100);
/// Clock offset re-measured this often (the wall clock may be slewed).
const OFFSET_EVERY: Duration = Duration::from_secs(1);

fn write(sock: &CanBus, o: &Output) -> Result<(), SocketError> {
    match *o {
        Output::Frame { frame, .. } => sock.send(&frame).map(|_| ()),
        Output::Error { class, data, .. } => {
            let ef = CanErrorFrame::new_error(class, &data).map_err(|_| SocketError::BadFrame {
                ifname: sock.ifname().to_string(),
                reason: "error class outside CAN_ERR_MASK",
            })?;
            sock.send_can(&CanAnyFrame::Error(ef)).map(|_| ())
        }
    }
}

/// Run the emulator until `stop` is set or `s.duration` has passed.
pub fn run(s: &BusEmuSettings, stop: &StopFlag) -> anyhow::Result<LiveReport> {
    let mut core = BusEmuCore::new(&s.setup).map_err(DaemonError::config)?;
    s.rt.apply()?;
    let mut socks: Vec<Option<SocketBus>> = Vec::new();
    for n in &s.setup.nodes {
        socks.push(match s.interfaces.get(&n.name) {
            Some(iface) => Some(open_bus(iface, &BusRole::Gateway).map_err(|e| {
                anyhow::Error::new(e).context(format!("node {} on {iface}", n.name))
            })?),
            None => None,
        });
    }
    set_timer_slack_1ns();
    let mut timer = AbsTimer::new().context("creating the release timer")?;
    let mut offset = ClockOffset::measure();
    let t0 = MonoTime::now().0;
    let started = Instant::now();
    let mut last_summary = Instant::now();
    let mut out: Vec<Output> = Vec::with_capacity(256);
    let mut arrivals: Vec<(u64, usize, crate::can::WireFrame)> = Vec::with_capacity(256);
    let mut release = ReleaseStats::default();
    let mut write_errors = 0u64;
    let mut foreign_error_frames = 0u64;
    let names: Vec<String> = s
        .setup
        .nodes
        .iter()
        .map(|n| match s.interfaces.get(&n.name) {
            Some(i) => format!("{}={i}", n.name),
            None => n.name.clone(),
        })
        .collect();
    tracing::info!(
        "bus: {} bit/s{}, nodes {} (ready)",
        s.setup.bus.bitrate,
        s.setup
            .bus
            .data_bitrate
            .map_or(String::new(), |d| format!(", data {d} bit/s")),
        names.join(" ")
    );
    loop {
        if stop.is_stopped() || s.duration.is_some_and(|d| started.elapsed() >= d) {
            break;
        }
        if offset.measured_at.0 + OFFSET_EVERY.as_nanos() as u64 <= MonoTime::now().0 {
            offset = ClockOffset::measure_best_of(4);
        }
        // 1. every frame waiting, stamped. The clock is read first: a frame stamped before
        // it is in its socket by now, so the bus never runs past a frame not yet read
        let now = MonoTime::now().0.saturating_sub(t0);
        arrivals.clear();
        for (i, sock) in socks.iter().enumerate() {
            let Some(sock) = sock else { continue };
            loop {
                match sock.socket().try_recv().map_err(socket_error)? {
                    None => break,
                    Some(RxEvent::Frame(r)) if !r.own => {
                        let mono = offset.to_mono(RealTime(r.t_rx_ns.max(0) as u64)).0;
                        arrivals.push((mono.saturating_sub(t0), i, r.frame));
                    }
                    Some(RxEvent::Frame(_)) => {}
                    Some(RxEvent::Error(_)) => foreign_error_frames += 1,
                }
            }
        }
        // in stamp order across the interfaces, so none is queued after a later one
        arrivals.sort_by_key(|a| a.0);
        for (t, i, f) in &arrivals {
            if let Arrival::Refused(e) = core.arrive(*t, *i, f) {
                tracing::debug!("node {}: frame {:?} refused: {e}", names[*i], f.id);
            }
        }
        // 2. the bus to now, and what it delivered
        core.advance(now, &mut out);
        for o in out.drain(..) {
            let Some(Some(sock)) = socks.get(o.node()) else {
                continue;
            };
            if let Err(e) = write(sock.socket(), &o) {
                write_errors += 1;
                tracing::warn!("writing to {}: {e}", names[o.node()]);
                continue;
            }
            let late = MonoTime::now().0.saturating_sub(t0).saturating_sub(o.t());
            release.record(late);
        }
        if let Some(every) = s.summary_every
            && last_summary.elapsed() >= every
        {
            last_summary = Instant::now();
            let c = core.counters();
            let st = core.bus().stats();
            tracing::info!(
                "bus: {:.1} s, {} frames delivered, {} error frames, load {:.1} %, arrivals {} \
                 (clamped {}, refused bus-off {} queue-full {}), release late p99 {:.0} µs",
                now as f64 * 1e-9,
                st.frames,
                st.error_frames,
                100.0 * st.busy_ns as f64 / now.max(1) as f64,
                c.arrivals,
                c.clamped,
                c.refused_bus_off,
                c.refused_queue_full,
                release.p99_ns() as f64 / 1e3
            );
        }
        // 3. sleep until a frame arrives or the bus's next event is due
        let next = core.next_event_time().map(|t| t + t0);
        timer.arm(next).context("arming the release timer")?;
        let mut fds: Vec<PollFd> = socks
            .iter()
            .flatten()
            .map(|b| PollFd::new(b.socket().as_fd(), PollFlags::POLLIN))
            .collect();
        fds.push(PollFd::new(timer.as_fd(), PollFlags::POLLIN));
        let ts = TimeSpec::from_duration(MAX_WAIT);
        match ppoll(&mut fds, Some(ts), None) {
            Ok(_) | Err(nix::errno::Errno::EINTR) => {}
            Err(e) => return Err(anyhow::Error::new(e).context("ppoll")),
        }
        let fired = fds
            .last()
            .and_then(|f| f.revents())
            .is_some_and(|r| r.contains(PollFlags::POLLIN));
        drop(fds);
        if fired {
            timer.clear();
        }
    }
    let now = MonoTime::now().0.saturating_sub(t0);
    core.advance(now, &mut out);
    out.clear();
    let summary = core.stats().summary(core.bus(), &s.setup.bus, now);
    Ok(LiveReport {
        summary,
        interfaces: names,
        counters: core.counters(),
        release,
        write_errors,
        foreign_error_frames,
    })
}
