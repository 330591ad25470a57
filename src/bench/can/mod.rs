//! Sections 4–7, on real SocketCAN (vcan0, vcan1): controller latency, gateway
//! forwarding latency beside `cangw`, delay accuracy beside `tc netem`, throughput.
//!
//! Every latency is measured between kernel RX timestamps (CLOCK_REALTIME): a
//! monitor socket on vcan0 sees the frame the sender wrote, a receiver socket on
//! vcan1 sees the forwarded copy; the test frames are valid SENSOR frames of loop 0
//! whose value is a unique counter, so copies are matched exactly.

use std::collections::HashMap;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::{Machine, Options, Row, Section, Summary};
use crate::can::{
    BusOptions, CanBus, IdMap, Message, RxEvent, SampleKind, SensorFrame, WireFrame,
    ids::DEFAULT_BASE, stamp_us,
};
use crate::rt::{MonoTime, sleep_until};

mod controller;
mod gateway;
mod throughput;

pub use controller::{controller, link_controller_anchor};
pub use gateway::{DELAYS_MS, UNIFORM_MS, delay_accuracy, gateway_latency};
pub use throughput::{RATES, throughput};

pub const A: &str = "vcan0";
pub const B: &str = "vcan1";
/// The gateway's egress when its rows go through a cangw hop to `B`
/// (scripts/bench starts the VM with three vcans).
pub const C: &str = "vcan2";

// ---------- plumbing ----------

fn sh(args: &[&str]) -> Result<String, String> {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args[0]))?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        Err(format!(
            "`{}` failed: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

/// `cangw -A -s vcan0 -d vcan1 -e` for as long as it lives.
struct Cangw;
impl Cangw {
    fn add() -> Result<Cangw, String> {
        let _ = sh(&["cangw", "-F"]);
        sh(&["cangw", "-A", "-s", A, "-d", B, "-e"])?;
        Ok(Cangw)
    }
}
impl Drop for Cangw {
    fn drop(&mut self) {
        let _ = sh(&["cangw", "-F"]);
    }
}

/// `cangw -A -s vcan2 -d vcan1 -e`: the hop after a gateway whose egress is
/// vcan2. cangw clears the skb timestamp, so the RX stamp on vcan1 is the
/// true delivery instant even for a frame sent with SO_TXTIME (whose stamp
/// on vcan2 is its txtime). Added beside [`Cangw`] (`-F` would remove it).
struct Hop;
impl Hop {
    fn add() -> Result<Hop, String> {
        if !std::path::Path::new(&format!("/sys/class/net/{C}")).exists() {
            return Err(format!("no {C} (scripts/vm-run --vcan 3)"));
        }
        let _ = sh(&["cangw", "-F"]);
        sh(&["cangw", "-A", "-s", C, "-d", B, "-e"])?;
        Ok(Hop)
    }
}
impl Drop for Hop {
    fn drop(&mut self) {
        let _ = sh(&["cangw", "-F"]);
    }
}

/// How `dsmc gateway` releases delayed frames in a row (`--release`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Release {
    Timer,
    Txtime,
}
impl Release {
    const ALL: [Release; 2] = [Release::Timer, Release::Txtime];
    fn name(self) -> &'static str {
        match self {
            Release::Timer => "timer",
            Release::Txtime => "txtime",
        }
    }
    fn args(self) -> Vec<String> {
        vec!["--release".into(), self.name().into()]
    }
}

/// Removes the root qdiscs a `--release txtime` gateway set up (fq on its
/// egress interfaces), so the next row starts from vcan's default.
struct FqCleanup;
impl FqCleanup {
    fn new() -> FqCleanup {
        // the gateway's tc cannot load the module where autoloading is off
        let _ = sh(&["modprobe", "sch_fq"]);
        FqCleanup
    }
}
impl Drop for FqCleanup {
    fn drop(&mut self) {
        for dev in [A, B, C] {
            let _ = sh(&["tc", "qdisc", "del", "dev", dev, "root"]);
        }
    }
}

/// A root netem qdisc on `dev` for as long as it lives.
struct Netem(&'static str);
impl Netem {
    fn add(dev: &'static str, spec: &[&str]) -> Result<Netem, String> {
        let _ = sh(&["tc", "qdisc", "del", "dev", dev, "root"]);
        let mut a = vec!["tc", "qdisc", "add", "dev", dev, "root", "netem"];
        a.extend_from_slice(spec);
        sh(&a)?;
        Ok(Netem(dev))
    }
}
impl Drop for Netem {
    fn drop(&mut self) {
        let _ = sh(&["tc", "qdisc", "del", "dev", self.0, "root"]);
    }
}

/// vcan's echo mode (netem only acts on vcan with echo=1).
pub fn vcan_echo() -> bool {
    std::fs::read_to_string("/sys/module/vcan/parameters/echo")
        .map(|s| matches!(s.trim(), "Y" | "1"))
        .unwrap_or(false)
        || std::env::var("DSMC_VCAN_ECHO").is_ok_and(|v| v == "1")
}

fn rx_socket(ifname: &str) -> Result<CanBus, String> {
    let bus = CanBus::open(
        ifname,
        BusOptions {
            error_frames: false,
            ..BusOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    // big receive buffer: the measurement must not be where frames are lost
    // (SO_RCVBUFFORCE needs CAP_NET_ADMIN; else the limit of SO_RCVBUF)
    {
        use nix::sys::socket::{setsockopt, sockopt};
        let sz: usize = 8 << 20;
        if setsockopt(&bus, sockopt::RcvBufForce, &sz).is_err() {
            let _ = setsockopt(&bus, sockopt::RcvBuf, &sz);
        }
    }
    Ok(bus)
}

/// Receives test frames on one interface: counter → kernel RX time (ns).
struct Collector {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<Vec<(u32, i64)>>,
}

fn test_counter(f: &WireFrame, map: &IdMap) -> Option<u32> {
    match Message::decode_frame(f, map) {
        Ok(Message::Sensor(s)) if s.index == 0 && s.count == 1 => Some(s.value as u32),
        _ => None,
    }
}

impl Collector {
    fn start(ifname: &str) -> Result<Collector, String> {
        let bus = rx_socket(ifname)?;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let handle = std::thread::spawn(move || {
            let map = IdMap::new(DEFAULT_BASE).expect("default base is valid");
            let mut v = Vec::with_capacity(1 << 16);
            // batched reads (recvmmsg; each frame keeps its own kernel RX
            // stamp), so the collectors cost the shared vCPU little
            let mut evs = Vec::with_capacity(256);
            while !st.load(Ordering::Relaxed) {
                evs.clear();
                let r = bus
                    .wait_readable(Some(Duration::from_millis(20)))
                    .and_then(|_| bus.recv_batch(&mut evs, 256));
                for ev in &evs {
                    if let RxEvent::Frame(r) = ev
                        && let Some(c) = test_counter(&r.frame, &map)
                    {
                        v.push((c, r.t_rx_ns));
                    }
                }
                if r.is_err() {
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            // drain
            while let Ok(Some(ev)) = bus.try_recv() {
                if let RxEvent::Frame(r) = ev
                    && let Some(c) = test_counter(&r.frame, &map)
                {
                    v.push((c, r.t_rx_ns));
                }
            }
            v
        });
        Ok(Collector { stop, handle })
    }
    fn finish(self) -> Vec<(u32, i64)> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap_or_default()
    }
}

/// Outcome of sending test frames through a forwarder.
#[derive(Debug, Default)]
struct Trial {
    sent: usize,
    tx_failed: usize,
    /// kernel RX on vcan0 → kernel RX on vcan1, µs, per frame received on both
    latency_us: Vec<f64>,
    received_b: usize,
    wall: f64,
}

/// Send `count` test frames on vcan0, `per_ms` per millisecond (or one every
/// `gap` when `per_ms` = 0), and collect both sides.
fn trial(count: usize, gap: Duration, burst: usize, settle: Duration) -> Result<Trial, String> {
    let map = IdMap::new(DEFAULT_BASE).map_err(|e| e.to_string())?;
    let ca = Collector::start(A)?;
    let cb = Collector::start(B)?;
    let tx = CanBus::open(
        A,
        BusOptions {
            error_frames: false,
            tx_attempts: 200,
            ..BusOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    std::thread::sleep(Duration::from_millis(50));
    let mut t = Trial::default();
    let t0 = Instant::now();
    let start = MonoTime::now();
    let burst = burst.max(1);
    let mut frames = Vec::with_capacity(burst);
    let mut i = 0;
    while i < count {
        let _ = sleep_until(start.plus(gap * (i / burst) as u32));
        // one burst in one sendmmsg (a frame the batch did not take goes
        // through the one-frame send and its bounded retry)
        frames.clear();
        let t_us = stamp_us(crate::can::now_realtime_ns());
        for k in i..count.min(i + burst) {
            let f = SensorFrame {
                seq: k as u8,
                index: 0,
                count: 1,
                kind: SampleKind::State,
                t_us,
                value: k as f32,
            };
            frames.push(f.encode(&map).map_err(|e| e.to_string())?);
        }
        let mut j = 0;
        while j < frames.len() {
            let b = tx.try_send_batch(&frames[j..]).map_or(0, |b| b.sent);
            t.sent += b;
            j += b;
            if let Some(f) = frames.get(j) {
                match tx.send(f) {
                    Ok(_) => t.sent += 1,
                    Err(_) => t.tx_failed += 1,
                }
                j += 1;
            }
        }
        i += frames.len();
    }
    t.wall = t0.elapsed().as_secs_f64();
    std::thread::sleep(settle);
    let a = ca.finish();
    let b = cb.finish();
    t.received_b = b.len();
    let at: HashMap<u32, i64> = a.into_iter().collect();
    for (c, tb) in b {
        if let Some(ta) = at.get(&c) {
            t.latency_us.push((tb - ta) as f64 / 1e3);
        }
    }
    Ok(t)
}

/// `dsmc gateway` as a child process, if this build has it.
/// SIGTERM to a child we spawned (it may have exited already).
fn terminate(child: &Child) {
    use nix::sys::signal::{Signal, kill};
    let _ = kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        Signal::SIGTERM,
    );
}

struct Gateway(Child, std::path::PathBuf);
impl Gateway {
    /// Stop it and return its final a->b counter line (rx, fwd, drops, late, ...).
    fn finish(mut self) -> String {
        terminate(&self.0);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(3) {
            if let Ok(Some(_)) = self.0.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut err = String::new();
        use std::io::Read;
        if let Some(mut o) = self.0.stdout.take() {
            let _ = o.read_to_string(&mut err);
        }
        err += &std::fs::read_to_string(&self.1).unwrap_or_default();
        let _ = std::fs::remove_file(&self.1);
        err.lines()
            .find(|l| l.trim_start().starts_with("a->b vcan"))
            .map(|l| format!("gateway: {}", l.trim()))
            .unwrap_or_default()
    }
}
impl Drop for Gateway {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.1);
        if let Ok(Some(_)) = self.0.try_wait() {
            return;
        }
        terminate(&self.0);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(3) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Arguments of `dsmc gateway` for a constant delay (s), or `None` when this
/// build has no gateway subcommand.
pub fn gateway_available(opts: &Options) -> Result<(), String> {
    let out = Command::new(opts.dsmc_exe())
        .args(["gateway", "--help"])
        .output()
        .map_err(|e| e.to_string())?;
    if !out.status.success() {
        return Err("this build has no `dsmc gateway`".into());
    }
    if !String::from_utf8_lossy(&out.stdout).contains("--delay-ab") {
        return Err(
            "`dsmc gateway` in this build has no --delay-ab (the `gateway` branch is not merged)"
                .into(),
        );
    }
    Ok(())
}

fn spawn_gateway(opts: &Options, args: &[String]) -> Result<Gateway, String> {
    spawn_gateway_to(opts, B, args)
}

/// [`spawn_gateway`] with interface b = `egress`.
fn spawn_gateway_to(opts: &Options, egress: &str, args: &[String]) -> Result<Gateway, String> {
    // stderr to a file, read while starting: the rows begin only after
    // "forwarding started" (a --release txtime gateway runs `tc` first, which
    // took over a second in the VM; a fixed wait let frames pile up meanwhile)
    let err_path = std::env::temp_dir().join(format!("dsmc-bench-gw-{}.err", std::process::id()));
    let err_file =
        std::fs::File::create(&err_path).map_err(|e| format!("{}: {e}", err_path.display()))?;
    let mut cmd = Command::new(opts.dsmc_exe());
    cmd.arg("gateway")
        .args(gateway_args(egress))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(err_file);
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("spawning dsmc gateway: {e}"))?;
    let t0 = Instant::now();
    loop {
        let text = std::fs::read_to_string(&err_path).unwrap_or_default();
        if let Ok(Some(st)) = child.try_wait() {
            return Err(format!(
                "dsmc gateway exited at start ({st}): {}",
                text.trim()
            ));
        }
        if text.contains("forwarding started") {
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!(
                "dsmc gateway did not start in 30 s: {}",
                text.trim()
            ));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(100));
    Ok(Gateway(child, err_path))
}

/// A running `dsmc bus` between vcan0 (the writer's node) and vcan1 (the
/// reader's), and where it writes its `--stats-json`.
struct BusEmu(Child, std::path::PathBuf, std::path::PathBuf);

impl BusEmu {
    /// `dsmc bus` at `bitrate` with priority TX queues of `depth` frames, once it
    /// says it is ready.
    fn spawn(opts: &Options, bitrate: u32, depth: usize) -> Result<BusEmu, String> {
        let tag = format!("dsmc-bench-bus-{}", std::process::id());
        let (err_path, json) = (
            std::env::temp_dir().join(format!("{tag}.err")),
            std::env::temp_dir().join(format!("{tag}.json")),
        );
        let err_file =
            std::fs::File::create(&err_path).map_err(|e| format!("{}: {e}", err_path.display()))?;
        let mut child = Command::new(opts.dsmc_exe())
            .arg("bus")
            .args([
                "--node",
                &format!("writer={A}"),
                "--node",
                &format!("reader={B}"),
            ])
            .args(["--bitrate", &bitrate.to_string(), "--queue", "priority"])
            .args(["--depth", &depth.to_string(), "--summary-every", "0"])
            .arg("--stats-json")
            .arg(&json)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(err_file)
            .spawn()
            .map_err(|e| format!("spawning dsmc bus: {e}"))?;
        let t0 = Instant::now();
        loop {
            let text = std::fs::read_to_string(&err_path).unwrap_or_default();
            if let Ok(Some(st)) = child.try_wait() {
                return Err(format!("dsmc bus exited at start ({st}): {}", text.trim()));
            }
            if text.contains("(ready)") {
                break;
            }
            if t0.elapsed() > Duration::from_secs(30) {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("dsmc bus did not start in 30 s: {}", text.trim()));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(100));
        Ok(BusEmu(child, err_path, json))
    }

    /// SIGTERM, then its statistics (`Null` when it wrote none).
    fn finish(mut self) -> serde_json::Value {
        terminate(&self.0);
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = self.0.try_wait() {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        std::fs::read_to_string(&self.2)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or(serde_json::Value::Null)
    }
}

impl Drop for BusEmu {
    fn drop(&mut self) {
        if !matches!(self.0.try_wait(), Ok(Some(_))) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
        let _ = std::fs::remove_file(&self.1);
        let _ = std::fs::remove_file(&self.2);
    }
}

/// Interface arguments of `dsmc gateway`: no delay reports and no heartbeat, so
/// only the test frames cross (as with cangw).
fn gateway_args(b: &str) -> Vec<String> {
    [
        "--a",
        A,
        "--b",
        b,
        "--reports",
        "none",
        "--status-period",
        "0",
        "--summary-every",
        "3600s",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// Delay-model arguments of `dsmc gateway` (A→B direction).
fn gateway_delay_args(spec: &GwDelay) -> Vec<String> {
    match spec {
        GwDelay::Zero => vec!["--delay-ab".into(), "0".into()],
        GwDelay::Constant(s) => vec!["--delay-ab".into(), format!("{}ms", s * 1e3)],
        GwDelay::Uniform(lo, hi) => vec![
            "--delay-ab".into(),
            format!("uniform:{}ms:{}ms", lo * 1e3, hi * 1e3),
        ],
    }
}

#[derive(Debug, Clone, Copy)]
enum GwDelay {
    Zero,
    Constant(f64),
    Uniform(f64, f64),
}

fn rss_kb(pid: u32) -> Option<(u64, u64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let get = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse().ok())
    };
    Some((get("VmRSS:")?, get("VmHWM:")?))
}

/// In-process stand-in forwarder on the library path (CanBus::recv → CanBus::send),
/// used until `dsmc gateway` is merged and as a floor for its cost.
struct StandIn {
    stop: Arc<AtomicBool>,
    h: Option<JoinHandle<()>>,
}
impl StandIn {
    fn start() -> Result<StandIn, String> {
        let rx = CanBus::open(
            A,
            BusOptions {
                error_frames: false,
                ..BusOptions::default()
            },
        )
        .map_err(|e| e.to_string())?;
        let tx = CanBus::open(
            B,
            BusOptions {
                error_frames: false,
                ..BusOptions::default()
            },
        )
        .map_err(|e| e.to_string())?;
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let h = std::thread::spawn(move || {
            while !st.load(Ordering::Relaxed) {
                if let Ok(Some(RxEvent::Frame(r))) = rx.recv(Some(Duration::from_millis(20))) {
                    let _ = tx.send(&r.frame);
                }
            }
        });
        Ok(StandIn { stop, h: Some(h) })
    }
}
impl Drop for StandIn {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.h.take() {
            let _ = h.join();
        }
    }
}
