//! The shipped unit `systemd/ganpd.service` is valid (`systemd-analyze verify`) and its
//! `systemd-analyze security` exposure stays at or below 2.0 ("OK"). systemd's tools are
//! installed from Debian when missing and the test runs as root; otherwise the test says how.

mod common;

use std::process::Command;

fn analyze_available() -> bool {
    Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn ensure_systemd_analyze() {
    if analyze_available() {
        return;
    }
    common::debian::install_if_root("systemd");
    assert!(
        analyze_available(),
        "systemd-analyze is missing: apt-get install systemd"
    );
}

fn unit_for_this_build(dir: &std::path::Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/systemd/ganpd.service"
    ))
    .unwrap();
    // verify checks that ExecStart= exists: point it at the binary under test.
    let text = text.replace("/usr/local/bin/ganpd", env!("CARGO_BIN_EXE_ganpd"));
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join("ganpd.service");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn unit_verifies_and_exposure_is_ok() {
    ensure_systemd_analyze();
    let dir = std::env::temp_dir().join(format!("ganpd-unit-{}", std::process::id()));
    let unit = unit_for_this_build(&dir);
    let v = Command::new("systemd-analyze")
        .arg("verify")
        .arg(&unit)
        .output()
        .unwrap();
    assert!(
        v.status.success() && v.stderr.is_empty(),
        "verify: {}",
        String::from_utf8_lossy(&v.stderr)
    );
    let s = Command::new("systemd-analyze")
        .args(["security", "--offline=yes", "--no-pager"])
        .arg(&unit)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&s.stdout);
    let line = out
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no exposure line in: {out}"));
    let level: f64 = line
        .split(':')
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("unparsable: {line}"));
    eprintln!("systemd-analyze security exposure: {level}");
    assert!(level <= 2.0, "exposure {level} > 2.0: {line}");
    // The properties the service relies on.
    let text = std::fs::read_to_string(&unit).unwrap();
    for key in [
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "DynamicUser=yes",
        "SupplementaryGroups=dialout",
        "StateDirectory=ganpd",
        "LogsDirectory=ganpd",
        "ProtectSystem=strict",
        "DeviceAllow=/dev/ttyACM0 rw",
    ] {
        assert!(text.contains(key), "{key} missing");
    }
    assert!(
        !text.contains("PrivateDevices=yes"),
        "it would hide the serial port"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
