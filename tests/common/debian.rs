//! Test set-up: install a Debian package when a test needs a tool that is missing.
#![allow(dead_code)]

use std::process::Command;

/// `apt-get install -y --no-install-recommends <package>` when running as root; otherwise
/// nothing (the caller then reports what is missing).
pub fn install_if_root(package: &str) {
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    if root {
        let _ = Command::new("apt-get")
            .args(["install", "-y", "--no-install-recommends", package])
            .env("DEBIAN_FRONTEND", "noninteractive")
            .status();
    }
}
