//! Test set-up: Python packages of independent implementations (`mcap`, the reference MCAP
//! reader; `pymavlink`, MAVLink's reference), installed under `target/pydeps` when missing,
//! and a runner for a reader script.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The directory to put on PYTHONPATH, with `mcap` importable from it.
pub fn mcap_pythonpath() -> PathBuf {
    pythonpath("mcap", "mcap==1.3.0")
}

/// `target/pydeps`, with `module` importable from it: `pip install --target` of `spec` when
/// the import fails (the project's own set-up; nothing is installed system-wide).
pub fn pythonpath(module: &str, spec: &str) -> PathBuf {
    // One install at a time: the tests of one binary run on parallel threads.
    static INSTALL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one = INSTALL.lock().unwrap_or_else(|e| e.into_inner());
    let deps = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/pydeps");
    let probe = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .env("PYTHONPATH", &deps)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    if !probe.success() {
        let ok = Command::new("python3")
            .args(["-m", "pip", "install", "--quiet", "--target"])
            .arg(&deps)
            .arg(spec)
            .status()
            .unwrap();
        assert!(ok.success(), "pip install {spec} failed");
    }
    deps
}

/// Run a Python `script` on `file` with `mcap` importable; its stdout as JSON.
pub fn run_reader(script: &str, file: &Path) -> serde_json::Value {
    run_script(script, &[file.as_os_str()], &mcap_pythonpath())
}

/// Run a Python `script` with `args` and `pythonpath`; its stdout as JSON (stderr in the
/// failure message).
pub fn run_script(script: &str, args: &[&std::ffi::OsStr], pythonpath: &Path) -> serde_json::Value {
    let out = Command::new("python3")
        .args(["-c", script])
        .args(args)
        .env("PYTHONPATH", pythonpath)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}
