//! The Python interpreter of the tests' independent peers (cantools with our
//! DBC, python canopen, python-control): the project-local venv `.venv-test/`
//! that `scripts/py-env` builds from scripts/requirements-test.txt (scripts/test
//! runs it first), or `DSMC_PYTHON` when set. Every test that runs Python takes
//! its interpreter from here. Included with `#[path]` by the test binaries.
#![allow(dead_code)] // each test binary uses its own part

use std::path::PathBuf;
use std::process::Command;

/// `DSMC_PYTHON`, else the project venv's interpreter (it need not exist yet).
pub fn python_path() -> PathBuf {
    match std::env::var_os("DSMC_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-test/bin/python"),
    }
}

/// A command for the peers' interpreter; panics with the fix when it is missing.
pub fn python() -> Command {
    let p = python_path();
    assert!(
        p.exists(),
        "the Python test peers are not set up: {} does not exist.\n  \
         Run scripts/py-env (scripts/test does it first), or point DSMC_PYTHON at an \
         interpreter with the packages of scripts/requirements-test.txt.",
        p.display()
    );
    Command::new(p)
}

/// `python -c script args…` with `input` on stdin: its stdout. Panics with
/// Python's stderr when the script fails.
pub fn run_script(script: &str, args: &[&std::ffi::OsStr], input: &str) -> Vec<u8> {
    use std::io::Write;
    use std::process::Stdio;
    let mut child = python()
        .arg("-c")
        .arg(script)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the Python test peers' interpreter");
    let _ = child
        .stdin
        .take()
        .expect("stdin")
        .write_all(input.as_bytes());
    let out = child.wait_with_output().expect("python");
    assert!(
        out.status.success(),
        "python: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out.stdout
}
