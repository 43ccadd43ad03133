//! Test set-up: the Python `mcap` package (the reference MCAP reader), installed under
//! `target/pydeps` when missing, and a runner for a reader script.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The directory to put on PYTHONPATH, with `mcap` importable from it.
pub fn mcap_pythonpath() -> PathBuf {
    let deps = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target/pydeps");
    let probe = Command::new("python3")
        .args(["-c", "import mcap"])
        .env("PYTHONPATH", &deps)
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    if !probe.success() {
        let ok = Command::new("python3")
            .args(["-m", "pip", "install", "--quiet", "--target"])
            .arg(&deps)
            .arg("mcap==1.3.0")
            .status()
            .unwrap();
        assert!(ok.success(), "pip install mcap failed");
    }
    deps
}

/// Run a Python `script` on `file` with `mcap` importable; its stdout as JSON.
pub fn run_reader(script: &str, file: &Path) -> serde_json::Value {
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(file)
        .env("PYTHONPATH", mcap_pythonpath())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}
