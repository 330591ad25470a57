//! Helpers shared by the bus tests: interfaces, can-utils peers, child
//! process guards, paths of the binaries the tests drive.
//!
//! The bus binary runs where a real SocketCAN exists: inside the qemu VM of
//! `scripts/vm-run` (root, `DSMC_IN_VM=1`, vcan0/vcan1 up, vcan loaded with
//! `echo=1` by the cargo runner) or natively on a host with vcan. A missing
//! bus fails the test with a hint; it is never skipped.
#![allow(dead_code)]

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use socketcan::{CanSocket, Socket};

/// The two interfaces every bus-test environment provides.
pub const VCAN0: &str = "vcan0";
pub const VCAN1: &str = "vcan1";

/// Generous bound for anything that should happen "at once" on vcan: it only
/// stops a broken test from hanging; timings are never asserted.
pub const PATIENCE: Duration = Duration::from_secs(10);

const HINT: &str = "run the bus tests through `scripts/test` or `cargo test --test bus` \
                    (the cargo runner boots a VM with real SocketCAN when the host has none), \
                    or create the interfaces with `sudo scripts/vcan-up`";

/// True inside the `scripts/vm-run` VM.
pub fn in_vm() -> bool {
    std::env::var("DSMC_IN_VM").is_ok_and(|v| v == "1")
}

/// True when the vcan driver echoes frames itself (`echo=1`), which
/// `tc netem` on vcan needs to affect local receivers.
pub fn vcan_echo() -> bool {
    std::fs::read_to_string("/sys/module/vcan/parameters/echo").is_ok_and(|s| s.trim() == "Y")
}

/// Panics with a hint unless `name` exists and is up; returns `name`.
pub fn require_iface(name: &str) -> &str {
    let flags = std::fs::read_to_string(format!("/sys/class/net/{name}/flags"))
        .unwrap_or_else(|_| panic!("CAN interface {name} does not exist: {HINT}"));
    let flags = u32::from_str_radix(flags.trim().trim_start_matches("0x"), 16)
        .unwrap_or_else(|e| panic!("unreadable flags of {name} ({flags:?}): {e}"));
    assert!(flags & 1 != 0, "CAN interface {name} is down: {HINT}");
    name
}

/// vcan0, checked.
pub fn vcan0() -> &'static str {
    require_iface(VCAN0)
}

/// vcan1, checked.
pub fn vcan1() -> &'static str {
    require_iface(VCAN1)
}

/// A raw CAN socket bound to `iface` with a read timeout of [`PATIENCE`].
pub fn open(iface: &str) -> CanSocket {
    require_iface(iface);
    let s =
        CanSocket::open(iface).unwrap_or_else(|e| panic!("open CAN_RAW socket on {iface}: {e}"));
    s.set_read_timeout(PATIENCE)
        .unwrap_or_else(|e| panic!("set read timeout on {iface}: {e}"));
    s
}

/// A vcan interface private to one test, deleted on drop. Needs
/// CAP_NET_ADMIN (true in the VM, where tests run as root).
pub struct TempVcan {
    pub name: String,
}

impl TempVcan {
    pub fn new() -> TempVcan {
        static N: AtomicUsize = AtomicUsize::new(0);
        let name = format!(
            "vt{}x{}",
            std::process::id() % 100_000,
            N.fetch_add(1, Ordering::Relaxed)
        );
        run_ok("ip", &["link", "add", "dev", &name, "type", "vcan"]);
        run_ok(
            "ip",
            &["link", "set", "dev", &name, "txqueuelen", "1000", "up"],
        );
        TempVcan { name }
    }
}

impl Drop for TempVcan {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["link", "del", "dev", &self.name])
            .status();
    }
}

/// Runs a program to completion; panics (with its stderr) unless it succeeds.
pub fn run_ok(prog: &str, args: &[&str]) -> Output {
    let out = Command::new(prog)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run {prog}: {e} (is it installed? can-utils, iproute2)")
        });
    assert!(
        out.status.success(),
        "{prog} {} failed ({}): {}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// `cansend IFACE FRAME` (FRAME in cansend syntax, e.g. `123#DEADBEEF`).
pub fn cansend(iface: &str, frame: &str) {
    run_ok("cansend", &[iface, frame]);
}

/// A child process killed (and reaped) on drop, so a failing test leaves no
/// candump or daemon behind.
pub struct ChildGuard {
    pub child: Option<Child>,
    pub what: String,
}

impl ChildGuard {
    pub fn spawn(cmd: &mut Command) -> ChildGuard {
        let what = format!("{cmd:?}");
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        ChildGuard {
            child: Some(child),
            what,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, |c| c.id())
    }

    /// Waits up to `timeout` for the child to exit on its own; kills it
    /// otherwise. Returns its output (stdout/stderr if they were piped) and
    /// whether it exited by itself.
    pub fn finish(mut self, timeout: Duration) -> (Output, bool) {
        let mut child = self.child.take().expect("child already finished");
        let deadline = Instant::now() + timeout;
        let mut exited = false;
        while Instant::now() < deadline {
            if child.try_wait().ok().flatten().is_some() {
                exited = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if !exited {
            let _ = child.kill();
        }
        let out = child
            .wait_with_output()
            .unwrap_or_else(|e| panic!("wait for {}: {e}", self.what));
        (out, exited)
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Number of CAN_RAW/BCM/GW receivers registered on `iface`
/// (/proc/net/can/rcvlist_*), used to know when a peer is listening.
pub fn receivers(iface: &str) -> usize {
    ["all", "fil", "inv", "sff", "eff", "err"]
        .iter()
        .filter_map(|l| std::fs::read_to_string(format!("/proc/net/can/rcvlist_{l}")).ok())
        .map(|s| {
            s.lines()
                .filter(|line| line.split_whitespace().next() == Some(iface))
                .count()
        })
        .sum()
}

/// Waits until more than `before` receivers are registered on `iface`.
pub fn wait_for_receivers(iface: &str, before: usize, what: &str) {
    let deadline = Instant::now() + PATIENCE;
    while receivers(iface) <= before {
        assert!(
            Instant::now() < deadline,
            "{what} never started listening on {iface}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// `candump -L [extra...] IFACE`, started and listening when this returns.
/// Use `-n COUNT` in `extra` to make it exit after COUNT frames.
pub fn candump(iface: &str, extra: &[&str]) -> ChildGuard {
    require_iface(iface);
    let before = receivers(iface);
    let g = ChildGuard::spawn(
        Command::new("candump")
            .arg("-L")
            .args(extra)
            .arg(iface)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    );
    wait_for_receivers(iface, before, "candump");
    g
}

/// One frame of a candump `-L` log line: `(1700000000.123456) vcan0 123#DEADBEEF`.
#[derive(Debug, Clone, PartialEq)]
pub struct LogFrame {
    pub time: f64,
    pub iface: String,
    /// CAN ID; extended IDs (8 hex digits in the log) have `extended` set.
    pub id: u32,
    pub extended: bool,
    pub data: Vec<u8>,
}

/// Parses one candump `-L` line; None if it is not one.
pub fn parse_log_line(line: &str) -> Option<LogFrame> {
    let mut it = line.split_whitespace();
    let time = it
        .next()?
        .strip_prefix('(')?
        .strip_suffix(')')?
        .parse()
        .ok()?;
    let iface = it.next()?.to_string();
    let (id, data) = it.next()?.split_once('#')?;
    let extended = id.len() == 8;
    let id = u32::from_str_radix(id, 16).ok()?;
    if data.len() % 2 != 0 {
        return None;
    }
    let data = (0..data.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&data[i..i + 2], 16).ok())
        .collect::<Option<Vec<u8>>>()?;
    Some(LogFrame {
        time,
        iface,
        id,
        extended,
        data,
    })
}

/// Every frame of a candump `-L` output; panics on a line that does not parse.
pub fn parse_log(out: &[u8]) -> Vec<LogFrame> {
    String::from_utf8_lossy(out)
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| parse_log_line(l).unwrap_or_else(|| panic!("not a candump -L line: {l:?}")))
        .collect()
}

/// The `dsmc` binary the tests run: `DSMC_BIN` if set (e.g. an optimised
/// build), else the one cargo built for these tests; staged to tmpfs when it
/// lives on the VM's 9p share, where every exec re-reads ~100 MB slowly
/// (`demo::children::staged_exe`).
pub fn dsmc_bin() -> PathBuf {
    let b = std::env::var_os("DSMC_BIN")
        .map_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_dsmc")), PathBuf::from);
    dsmc_can::demo::children::staged_exe(&b)
}

/// The project root (for dbc/, tests/data/ ...).
pub fn project_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Reads everything a piped stdout produced so far until EOF (child exited).
pub fn read_all(mut r: impl Read) -> String {
    let mut s = String::new();
    let _ = r.read_to_string(&mut s);
    s
}
