//! Child daemons of `dsmc demo`: spawned from the same binary, logs to files,
//! stopped with SIGTERM, and failures reported with the tail of their stderr.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::Context;

/// One running daemon.
pub struct Daemon {
    pub name: String,
    pub cmdline: String,
    pub log: PathBuf,
    child: Option<Child>,
    status: Option<ExitStatus>,
}

impl Daemon {
    /// Start `exe ARGS...` with stdout and stderr appended to `log`.
    pub fn spawn(name: &str, exe: &Path, args: &[String], log: &Path) -> anyhow::Result<Daemon> {
        let out = File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let err = out
            .try_clone()
            .with_context(|| format!("duplicating {}", log.display()))?;
        let cmdline = std::iter::once(exe.display().to_string())
            .chain(args.iter().cloned())
            .collect::<Vec<_>>()
            .join(" ");
        let child = Command::new(exe)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .env("NO_COLOR", "1")
            .spawn()
            .with_context(|| format!("cannot start the {name}: {cmdline}"))?;
        tracing::debug!("started {name} (pid {}): {cmdline}", child.id());
        Ok(Daemon {
            name: name.into(),
            cmdline,
            log: log.to_path_buf(),
            child: Some(child),
            status: None,
        })
    }

    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// The exit status if it has exited (reaps it).
    pub fn poll(&mut self) -> Option<ExitStatus> {
        if self.status.is_none()
            && let Some(c) = self.child.as_mut()
            && let Ok(Some(st)) = c.try_wait()
        {
            self.status = Some(st);
        }
        self.status
    }

    /// Fails (with the log tail) if the daemon has exited.
    pub fn check_running(&mut self) -> anyhow::Result<()> {
        match self.poll() {
            None => Ok(()),
            Some(st) => Err(self.failure(&format!("exited early ({st})"))),
        }
    }

    /// SIGTERM, then wait up to `patience`; SIGKILL after that (an error).
    pub fn terminate(&mut self, patience: Duration) -> anyhow::Result<ExitStatus> {
        if let Some(st) = self.poll() {
            return Ok(st);
        }
        if let Some(pid) = self.pid() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
        }
        let deadline = Instant::now() + patience;
        while Instant::now() < deadline {
            if let Some(st) = self.poll() {
                return Ok(st);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        self.kill();
        Err(self.failure(&format!(
            "did not stop within {:.1} s of SIGTERM (killed)",
            patience.as_secs_f64()
        )))
    }

    /// SIGKILL and reap (no error).
    pub fn kill(&mut self) {
        if let Some(c) = self.child.as_mut()
            && self.status.is_none()
        {
            let _ = c.kill();
            if let Ok(st) = c.wait() {
                self.status = Some(st);
            }
        }
    }

    /// An error naming the daemon, its command line and the tail of its log.
    pub fn failure(&self, what: &str) -> anyhow::Error {
        anyhow::anyhow!(
            "the {} {what}\n  command: {}\n  log: {}\n  last lines:\n{}",
            self.name,
            self.cmdline,
            self.log.display(),
            indent(&tail(&self.log, 15), "    | ")
        )
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        // Never leave a daemon behind (a failed demo must not keep the bus busy).
        if self.poll().is_none()
            && let Some(pid) = self.pid()
        {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(pid as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
            let deadline = Instant::now() + Duration::from_secs(2);
            while Instant::now() < deadline && self.poll().is_none() {
                std::thread::sleep(Duration::from_millis(10));
            }
            self.kill();
        }
    }
}

/// The last `n` lines of a text file ("" if unreadable).
pub fn tail(path: &Path, n: usize) -> String {
    let s = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

fn indent(s: &str, prefix: &str) -> String {
    if s.is_empty() {
        return format!("{prefix}(empty)");
    }
    s.lines()
        .map(|l| format!("{prefix}{l}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Number of CAN receivers (sockets, filters) registered on `iface`
/// (/proc/net/can/rcvlist_*); None if the kernel does not show them.
pub fn receivers(iface: &str) -> Option<usize> {
    let mut seen = false;
    let mut n = 0;
    for l in ["all", "fil", "inv", "sff", "eff", "err"] {
        if let Ok(s) = std::fs::read_to_string(format!("/proc/net/can/rcvlist_{l}")) {
            seen = true;
            n += s
                .lines()
                .filter(|line| line.split_whitespace().next() == Some(iface))
                .count();
        }
    }
    seen.then_some(n)
}

/// Wait until `d` has registered more receivers on each of `ifaces` than
/// `before`, i.e. it is listening. Without /proc/net/can: a fixed 0.5 s.
pub fn wait_listening(
    d: &mut Daemon,
    ifaces: &[(&str, Option<usize>)],
    timeout: Duration,
) -> anyhow::Result<()> {
    if ifaces.iter().any(|(_, b)| b.is_none()) {
        std::thread::sleep(Duration::from_millis(500));
        return d.check_running();
    }
    let deadline = Instant::now() + timeout;
    loop {
        d.check_running()?;
        if ifaces
            .iter()
            .all(|(i, b)| receivers(i).unwrap_or(0) > b.unwrap_or(0))
        {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(d.failure(&format!(
                "did not open its CAN sockets within {:.0} s",
                timeout.as_secs_f64()
            )));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// True if `p` lives on a 9p file system (how the qemu VM of scripts/vm-run
/// sees the host tree). From /proc/self/mounts: statfs(2) on 9p reports the
/// host's file system type.
pub fn on_9p(p: &Path) -> bool {
    let Ok(p) = std::fs::canonicalize(p) else {
        return false;
    };
    let Ok(mounts) = std::fs::read_to_string("/proc/self/mounts") else {
        return false;
    };
    let mut best: Option<(usize, bool)> = None;
    for l in mounts.lines() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() < 3 {
            continue;
        }
        // Mount points escape spaces as \040.
        let mp = f[1].replace("\\040", " ");
        if p.starts_with(&mp) && best.is_none_or(|(n, _)| mp.len() >= n) {
            best = Some((mp.len(), f[2] == "9p"));
        }
    }
    best.is_some_and(|(_, is9p)| is9p)
}

/// `exe`, or when it lives on 9p a copy of it in the temp directory (tmpfs
/// in the VM), made once per process. Under emulation every page of a binary
/// on 9p is fetched on first touch: daemons started from there fall behind
/// their 30 ms period for seconds. Falls back to `exe` if the copy fails.
pub fn staged_exe(exe: &Path) -> PathBuf {
    static STAGED: OnceLock<PathBuf> = OnceLock::new();
    if !on_9p(exe) {
        return exe.to_path_buf();
    }
    STAGED
        .get_or_init(|| {
            let dir = std::env::temp_dir().join(format!("dsmc-demo-bin-{}", std::process::id()));
            let dst = dir.join("dsmc");
            let t = std::time::Instant::now();
            match std::fs::create_dir_all(&dir).and_then(|_| std::fs::copy(exe, &dst)) {
                Ok(_) => {
                    tracing::info!(
                        "demo: {} is on 9p: running the daemons from a copy in {} (copied in \
                        {:.1} s)",
                        exe.display(),
                        dir.display(),
                        t.elapsed().as_secs_f64()
                    );
                    dst
                }
                Err(e) => {
                    tracing::warn!(
                        "demo: cannot copy {} to {}: {e}; running it from 9p (slow \
                        start-up)",
                        exe.display(),
                        dir.display()
                    );
                    exe.to_path_buf()
                }
            }
        })
        .clone()
}
