//! `dsmc gateway` under a flood on real vcan: a writer of ours sends a burst
//! as fast as the kernel takes it (faster than a saturated 1 Mbit/s bus),
//! with no delay configured, so the gateway reads and writes in full batches
//! (`recvmmsg` / `sendmmsg`), partial writes and ENOBUFS included. Checks
//! behaviour only: every frame arrives, in order per ID, and the gateway's
//! counters agree with what was sent and received. No time is asserted.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dsmc_can::can::{BusOptions, CanBus, RxEvent, WireFrame};
use socketcan::{Id, StandardId};

use crate::common::*;
use crate::harness::*;

/// IDs of the flood (outside the loop's block: forwarded as they are).
const IDS: [u16; 3] = [0x6A0, 0x6A1, 0x6A2];

fn frame(k: u32) -> WireFrame {
    let id = Id::Standard(StandardId::new(IDS[k as usize % IDS.len()]).unwrap());
    let mut data = [0u8; 8];
    data[..4].copy_from_slice(&k.to_le_bytes());
    data[4..].copy_from_slice(&(!k).to_le_bytes());
    WireFrame::new(id, false, &data)
}

/// Every frame on `iface` until `stop`: (ID, counter), in arrival order.
fn receiver(iface: &str, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<Vec<(u16, u32)>> {
    let bus = CanBus::open(
        iface,
        BusOptions {
            error_frames: false,
            rcvbuf: Some(16 << 20),
            ..BusOptions::default()
        },
    )
    .expect("receiver socket");
    std::thread::spawn(move || {
        let mut got = Vec::new();
        let mut evs = Vec::new();
        loop {
            let done = stop.load(Ordering::Relaxed);
            evs.clear();
            let _ = bus.wait_readable(Some(Duration::from_millis(20)));
            let _ = bus.recv_batch(&mut evs, 4096);
            for ev in &evs {
                if let RxEvent::Frame(r) = ev {
                    let d = r.frame.data();
                    let k = u32::from_le_bytes(d[..4].try_into().unwrap());
                    assert_eq!(
                        u32::from_le_bytes(d[4..8].try_into().unwrap()),
                        !k,
                        "payload"
                    );
                    got.push((r.frame.raw_id() as u16, k));
                }
            }
            if done && evs.is_empty() {
                return got;
            }
        }
    })
}

fn flood_once(n: u32) {
    let run = LoopRun::new(&bus_loop("gateway batch flood", &[]));
    let b = TempVcan::new();
    let stats = run.path("stats.json");
    let stats_arg = stats.to_string_lossy().into_owned();
    let stop = Arc::new(AtomicBool::new(false));
    let rx = receiver(&b.name, Arc::clone(&stop));
    let gw = run.gateway(
        "gateway",
        &b.name,
        &[
            "--delay-ab",
            "0",
            "--loss-ab",
            "none",
            "--reports",
            "none",
            "--status-period",
            "0",
            "--stats-json",
            &stats_arg,
        ],
    );
    let tx = CanBus::open(
        run.iface(),
        BusOptions {
            error_frames: false,
            // the writer must not be where frames are lost
            tx_attempts: 100_000,
            ..BusOptions::default()
        },
    )
    .expect("writer socket");
    for k in 0..n {
        tx.send(&frame(k)).expect("writer: frame not sent");
    }
    let stats_tx = tx.stats();
    // wait until everything crossed (or give up and let the asserts say what is missing)
    let t0 = Instant::now();
    let fwd = |s: &str| -> u64 {
        s.lines()
            .rev()
            .find_map(|l| {
                let at = l.find("a->b ")?;
                let f = l[at..].split("fwd=").nth(1)?;
                f.split_whitespace().next()?.parse().ok()
            })
            .unwrap_or(0)
    };
    while fwd(&gw.stderr()) < u64::from(n) && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_millis(300));
    let err = gw.stop();
    stop.store(true, Ordering::Relaxed);
    let got = rx.join().expect("receiver");
    assert_eq!(stats_tx.tx_frames, u64::from(n), "the writer sent them all");
    // every frame, once, in order per ID
    assert_eq!(got.len(), n as usize, "frames on {}:\n{err}", b.name);
    let mut last: HashMap<u16, u32> = HashMap::new();
    for (id, k) in &got {
        assert_eq!(*id, IDS[*k as usize % IDS.len()], "frame {k}");
        if let Some(prev) = last.insert(*id, *k) {
            assert!(*k > prev, "ID {id:#x}: {k} after {prev}");
        }
    }
    let mut ks: Vec<u32> = got.iter().map(|x| x.1).collect();
    ks.sort_unstable();
    assert_eq!(ks, (0..n).collect::<Vec<_>>(), "each counter once");
    // the gateway's own counters agree
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats JSON")).unwrap();
    let c = &st["ab"]["counters"];
    for (name, want) in [
        ("received", u64::from(n)),
        ("forwarded", u64::from(n)),
        ("tx_errors", 0),
        ("rx_errors", 0),
        ("dropped_model", 0),
        ("dropped_overflow", 0),
    ] {
        assert_eq!(c[name].as_u64(), Some(want), "{name}: {c}\n{err}");
    }
}

#[test]
fn gateway_batch_forwards_a_full_rate_flood_without_loss_in_order_per_id() {
    flood_once(6000);
}

/// A gateway that cannot read (SIGSTOP) while a flood arrives loses frames in
/// the kernel, its receive queue full: the loss is counted, never silent.
/// After SIGCONT the stop summary (`--stats-json`) reports the kernel's drops
/// on interface a, and received + dropped by the kernel = sent, exactly; every
/// frame it received crossed to b.
#[test]
fn gateway_reports_the_frames_the_kernel_dropped_while_it_could_not_read() {
    let n: u32 = 20_000; // GATEWAY_RCVBUF held 10 923 classic frames in the VM
    let run = LoopRun::new(&bus_loop("gateway kernel drops", &[]));
    let b = TempVcan::new();
    let stats = run.path("stats.json");
    let stats_arg = stats.to_string_lossy().into_owned();
    let stop = Arc::new(AtomicBool::new(false));
    let rx = receiver(&b.name, Arc::clone(&stop));
    let gw = run.gateway(
        "gateway",
        &b.name,
        &[
            "--delay-ab",
            "0",
            "--reports",
            "none",
            "--status-period",
            "0",
            "--stats-json",
            &stats_arg,
        ],
    );
    gw.signal(libc::SIGSTOP);
    let tx = CanBus::open(
        run.iface(),
        BusOptions {
            error_frames: false,
            tx_attempts: 100_000,
            ..BusOptions::default()
        },
    )
    .expect("writer socket");
    for k in 0..n {
        tx.send(&frame(k)).expect("writer: frame not sent");
    }
    assert_eq!(
        tx.stats().tx_frames,
        u64::from(n),
        "the writer sent them all"
    );
    gw.signal(libc::SIGCONT);
    std::thread::sleep(Duration::from_secs(3));
    let err = gw.stop();
    stop.store(true, Ordering::Relaxed);
    let got = rx.join().expect("receiver");
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats JSON")).unwrap();
    let received = st["ab"]["counters"]["received"].as_u64().unwrap();
    let drops = st["ab"]["rx_kernel_drops"]
        .as_u64()
        .unwrap_or_else(|| panic!("no rx_kernel_drops: {}", st["ab"]));
    eprintln!("{n} sent while stopped: gateway received {received}, kernel dropped {drops}");
    assert!(
        drops > 0,
        "nothing dropped: the flood fit the buffer\n{err}"
    );
    assert_eq!(
        received + drops,
        u64::from(n),
        "received + dropped = sent\n{err}"
    );
    assert_eq!(
        got.len() as u64,
        received,
        "every frame received crossed to b"
    );
    assert_eq!(
        st["ba"]["rx_kernel_drops"].as_u64(),
        Some(0),
        "{}",
        st["ba"]
    );
}
