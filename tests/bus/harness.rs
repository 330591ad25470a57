//! Running the `dsmc` daemons as real processes on a test's own vcan
//! interface: start them, wait until they listen, signal, stop, read their
//! logs and CSV files. Shared by the daemon, robustness, auth and gateway
//! bus tests (each test writes its own config text).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

/// Generous: a daemon start under qemu TCG on a loaded host took up to ~30 s.
pub const STARTUP: Duration = Duration::from_secs(90);

/// The binary copied to tmpfs once (the 9p share makes each exec slow in the VM).
pub fn fast_dsmc() -> PathBuf {
    static BIN: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    BIN.get_or_init(|| {
        let dst = std::env::temp_dir().join(format!("dsmc-bus-{}", std::process::id()));
        match std::fs::copy(dsmc_bin(), &dst) {
            Ok(_) => dst,
            Err(_) => dsmc_bin(),
        }
    })
    .clone()
}

/// The bus tests' loop: the DC motor loop of tests/support/loop_toml.rs with
/// actuator compensation (3.33), a unit step, 3 s, heartbeats every 50 ms,
/// then each of `layers` (TOML text) merged in turn.
pub fn bus_loop(title: &str, layers: &[&str]) -> String {
    let base = format!(
        "title = {title:?}\n[actuator]\nkind = \"thesis-3.33\"\n[reference]\nkind = \"step\"\nvalue = 1.0\n\
            [sim]\nduration = 3.0\n[can]\nheartbeat = 0.05\n"
    );
    let mut t = crate::loop_toml::dc_motor_loop(&base);
    for l in layers {
        t = crate::loop_toml::merge_toml(&t, l);
    }
    t
}

/// One test's loop: a temp directory, its own vcan interface and a config file.
pub struct LoopRun {
    pub dir: tempfile::TempDir,
    pub iface: TempVcan,
    pub config: PathBuf,
}

impl LoopRun {
    /// A run whose `loop.toml` is `config` (the whole file text).
    pub fn new(config: &str) -> LoopRun {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("loop.toml");
        std::fs::write(&path, config).expect("write config");
        LoopRun {
            dir,
            iface: TempVcan::new(),
            config: path,
        }
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }
    pub fn iface(&self) -> &str {
        &self.iface.name
    }
    /// `dsmc plant --trace plant.csv <args>` (stderr to `plant.err`) and the
    /// trace's path.
    pub fn plant_traced(&self, args: &[&str]) -> (Daemon, PathBuf) {
        let csv = self.path("plant.csv");
        let mut all = vec!["--trace", csv.to_str().expect("utf8")];
        all.extend_from_slice(args);
        (self.daemon("plant", "plant", &all), csv)
    }
    /// `dsmc controller --log-csv ctl.csv <args>` (stderr to `controller.err`)
    /// and the CSV's path.
    pub fn controller_logged(&self, args: &[&str]) -> (Daemon, PathBuf) {
        let csv = self.path("ctl.csv");
        let mut all = vec!["--log-csv", csv.to_str().expect("utf8")];
        all.extend_from_slice(args);
        (self.daemon("controller", "controller", &all), csv)
    }
    /// `dsmc <what> --config loop.toml --can <iface> <args>`, stderr to `<name>.err`.
    pub fn daemon(&self, what: &str, name: &str, args: &[&str]) -> Daemon {
        self.daemon_on(what, name, self.iface(), args)
    }
    /// [`daemon`](Self::daemon) on another interface (the far side of a gateway).
    pub fn daemon_on(&self, what: &str, name: &str, iface: &str, args: &[&str]) -> Daemon {
        start_daemon(
            &self.config,
            &self.path(&format!("{name}.err")),
            what,
            name,
            &["--can", iface],
            args,
            iface,
        )
    }
    /// `dsmc gateway --a <this run's iface> --b <b> <args>`, stderr to `<name>.err`.
    pub fn gateway(&self, name: &str, b: &str, args: &[&str]) -> Daemon {
        start_daemon(
            &self.config,
            &self.path(&format!("{name}.err")),
            "gateway",
            name,
            &["--a", self.iface(), "--b", b],
            args,
            b,
        )
    }
}

/// Start `dsmc <what> --config <config> <iface_args> <args> --summary-every 1`
/// with stderr to `err`; returns once it listens on `listen` (a new receiver
/// there) and has logged its start-up line.
pub fn start_daemon(
    config: &Path,
    err: &Path,
    what: &str,
    name: &str,
    iface_args: &[&str],
    args: &[&str],
    listen: &str,
) -> Daemon {
    let before = receivers(listen);
    let f = std::fs::File::create(err).expect("stderr file");
    let g = ChildGuard::spawn(
        Command::new(fast_dsmc())
            .arg(what)
            .arg("--config")
            .arg(config)
            .args(iface_args)
            .args(args)
            .args(["--summary-every", "1"])
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(f),
    );
    let d = Daemon {
        g: Some(g),
        err: err.to_path_buf(),
        name: name.to_string(),
    };
    let t = Instant::now();
    while receivers(listen) <= before || d.stderr().is_empty() {
        assert!(
            t.elapsed() < STARTUP,
            "{name} never started on {listen}:\n{}",
            d.stderr()
        );
        assert!(d.alive(), "{name} exited at start:\n{}", d.stderr());
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!("{name} listening after {:.2} s", t.elapsed().as_secs_f64());
    d
}

/// A running daemon process; killed when dropped.
pub struct Daemon {
    pub g: Option<ChildGuard>,
    pub err: PathBuf,
    pub name: String,
}

impl Daemon {
    pub fn pid(&self) -> i32 {
        self.g.as_ref().map_or(0, |g| g.pid()) as i32
    }
    pub fn signal(&self, sig: i32) {
        let pid = self.pid();
        assert!(pid > 0);
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(pid, sig) };
    }
    /// Running (a zombie still answers kill(0); look at its state instead).
    pub fn alive(&self) -> bool {
        let pid = self.pid();
        std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .map(|s| {
                !s.rsplit(')')
                    .next()
                    .unwrap_or("")
                    .trim_start()
                    .starts_with('Z')
            })
            .unwrap_or(false)
    }
    pub fn stderr(&self) -> String {
        match std::fs::read(&self.err) {
            Ok(b) => String::from_utf8_lossy(&b).into_owned(),
            Err(e) => format!("(cannot read {}: {e})", self.err.display()),
        }
    }
    /// SIGTERM, wait, expect exit 0; the stderr log.
    pub fn stop(self) -> String {
        self.signal(libc::SIGTERM);
        self.finish()
    }
    /// Wait for it to exit (after --duration or a signal); panics unless it exits 0.
    pub fn finish(mut self) -> String {
        let (out, exited) = self.g.take().expect("running").finish(PATIENCE);
        let err = self.stderr();
        assert!(exited, "{} did not stop in time:\n{err}", self.name);
        assert!(
            out.status.success(),
            "{} failed ({}):\n{err}",
            self.name,
            out.status
        );
        err
    }
    /// SIGKILL: a crash, no clean stop.
    pub fn kill9(mut self) {
        self.signal(libc::SIGKILL);
        let _ = self.g.take().expect("running").finish(PATIENCE);
    }
}

/// Poll `cond` every 20 ms until it holds; after `limit` panics with `what`
/// and the logs of `diag`.
pub fn wait_until(what: &str, limit: Duration, diag: &[&Daemon], mut cond: impl FnMut() -> bool) {
    let t = Instant::now();
    while !cond() {
        if t.elapsed() >= limit {
            let logs: Vec<String> = diag
                .iter()
                .map(|d| format!("--- {} (alive: {}) ---\n{}", d.name, d.alive(), d.stderr()))
                .collect();
            panic!("timed out waiting for {what}\n{}", logs.join("\n"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Wait (at most `limit`) until the controller CSV `ctl_csv` holds `n`
/// sample rows.
pub fn wait_samples(ctl_csv: &Path, n: usize, limit: Duration, diag: &[&Daemon]) {
    wait_until(&format!("{n} sample periods"), limit, diag, || {
        count_kind(&csv_rows(ctl_csv), "sample") >= n
    });
}

/// Rows of a CSV file being written (complete lines only) as column → value maps.
pub fn csv_rows(p: &Path) -> Vec<HashMap<String, String>> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    let mut lines = text[..end].lines();
    let Some(head) = lines.next() else {
        return Vec::new();
    };
    let head: Vec<String> = head.split(',').map(str::to_string).collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .collect()
        })
        .collect()
}

/// `kind=count` pairs after the last "rejected frames N (" of a daemon log.
pub fn rejected_by_kind(log: &str) -> (u64, HashMap<String, u64>) {
    let Some(i) = log.rfind("rejected frames ") else {
        return (0, HashMap::new());
    };
    let rest = &log[i + "rejected frames ".len()..];
    let total: u64 = rest
        .split_whitespace()
        .next()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let inner = rest
        .split_once('(')
        .and_then(|(_, r)| r.split_once(')'))
        .map_or("", |(a, _)| a);
    let kinds = inner
        .split_whitespace()
        .filter_map(|kv| kv.split_once('='))
        .filter_map(|(k, v)| Some((k.to_string(), v.parse().ok()?)))
        .collect();
    (total, kinds)
}

/// The number after `label` in the last line containing `anchor`.
pub fn number_after(log: &str, anchor: &str, label: &str) -> Option<u64> {
    let line = log.lines().rev().find(|l| l.contains(anchor))?;
    let i = line.find(label)?;
    line[i + label.len()..]
        .split(|c: char| !c.is_ascii_digit())
        .find(|s| !s.is_empty())?
        .parse()
        .ok()
}

/// Rows whose `kind` column is `kind` (controller CSV: sample, lost, failsafe, ...).
pub fn count_kind(rows: &[HashMap<String, String>], kind: &str) -> usize {
    rows.iter()
        .filter(|r| r.get("kind").is_some_and(|k| k == kind))
        .count()
}
