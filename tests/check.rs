//! `ganpd check`, the preflight check, against `ganpd sim-vehicle` (a pty for the DWM1001, the
//! simulated autopilot on loopback UDP), with the port missing, with a misconfigured
//! autopilot and with a bad configuration key: one line per check, exit 0 / 1 / 78.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A `sim-vehicle` serving the corridor; its serial device and UDP port.
fn sim_vehicle(dir: &Path, extra: &[&str]) -> (Child, String, u16) {
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut sim = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["sim-vehicle", "--port", &port.to_string(), "--scenario"])
        .arg(root().join("sitl/scenarios/corridor-60m.toml"))
        .arg("--log-dir")
        .arg(dir.join("sim"))
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(sim.stdout.take().unwrap());
    let mut line = String::new();
    while out.read_line(&mut line).unwrap() > 0 {
        if let Some(p) = line.strip_prefix("serial device: ") {
            let dev = p.trim().to_string();
            // Keep the pipe drained so the simulator never blocks on stdout.
            std::thread::spawn(move || {
                let mut sink = String::new();
                while out.read_line(&mut sink).unwrap_or(0) > 0 {
                    sink.clear();
                }
            });
            return (sim, dev, port);
        }
        line.clear();
    }
    let _ = sim.kill();
    let _ = sim.wait();
    panic!("sim-vehicle printed no serial device");
}

fn config(dir: &Path, serial: &str, port: u16, extra: &str) -> PathBuf {
    let cfg = dir.join("ganpd.toml");
    std::fs::write(
        &cfg,
        format!(
            "[mission]\nscenario = \"{}\"\n[serial]\nport = \"{serial}\"\n[mavlink]\naddress = \"udpout:127.0.0.1:{port}\"\n{extra}",
            root().join("sitl/scenarios/corridor-60m.toml").display(),
        ),
    )
    .unwrap();
    cfg
}

/// Add `line` to table `[table]` of the config file `cfg` (which `config` wrote).
fn add_key(cfg: &Path, table: &str, line: &str) {
    let text = std::fs::read_to_string(cfg).unwrap();
    let head = format!("[{table}]\n");
    assert!(text.contains(&head), "no [{table}] in {}", cfg.display());
    std::fs::write(cfg, text.replace(&head, &format!("{head}{line}\n"))).unwrap();
}

fn check(cfg: &Path, wait: &str) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["check", "--heartbeat-wait", wait, "--config"])
        .arg(cfg)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    eprintln!("{text}");
    (out.status.code().unwrap_or(-1), text)
}

fn line<'a>(text: &'a str, level: &str, what: &str) -> Option<&'a str> {
    text.lines().find(|l| {
        let mut w = l.split_whitespace();
        w.next() == Some(level) && w.next() == Some(what)
    })
}

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ganpd-check-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn all_ok_against_sim_vehicle_px4() {
    let d = dir("px4");
    let (mut sim, dev, port) = sim_vehicle(&d, &[]);
    let (code, text) = check(&config(&d, &dev, port, ""), "10");
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, 0, "{text}");
    for what in ["configuration", "mission", "serial", "anchors", "heartbeat"] {
        assert!(line(&text, "ok", what).is_some(), "no ok {what}:\n{text}");
    }
    assert!(
        line(&text, "ok", "anchors")
            .unwrap()
            .contains("1001 1002 1003 1004")
    );
    for p in ganpd::mav::preflight::parameters(ganpd::mav::autopilot::Flavour::Px4) {
        assert!(line(&text, "ok", p).is_some(), "{p} not ok:\n{text}");
    }
    assert!(text.contains(": 0 failed, 0 warnings"), "{text}");
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn the_autopilots_mission_is_checked_when_it_is_the_path() {
    let d = dir("mission");
    let (mut sim, dev, port) = sim_vehicle(&d, &["--serve-mission"]);
    let cfg = config(&d, &dev, port, "");
    add_key(&cfg, "mission", "path_source = \"autopilot\"");
    let (code, text) = check(&cfg, "10");
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, 0, "{text}");
    let l = line(&text, "ok", "autopilot").expect(&text);
    assert!(l.contains("5 items, 2 waypoints, 60.0 m"), "{l}");
    assert!(l.contains("GPS_GLOBAL_ORIGIN"), "{l}");
    assert!(text.contains("DO_CHANGE_SPEED skipped"), "{text}");
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn a_misconfigured_ardupilot_fails_the_parameter_and_names_the_fix() {
    let d = dir("ap");
    let (mut sim, dev, port) = sim_vehicle(
        &d,
        &["--autopilot", "ardupilot", "--param", "EK3_SRC1_POSXY=3"],
    );
    let (code, text) = check(&config(&d, &dev, port, "autopilot = \"ardupilot\"\n"), "10");
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, 1, "{text}");
    let l = line(&text, "failed", "EK3_SRC1_POSXY").expect(&text);
    assert!(l.contains("EK3_SRC1_POSXY = 6"), "{l}");
    assert!(line(&text, "ok", "VISO_TYPE").is_some(), "{text}");
    assert!(
        line(&text, "ok", "heartbeat")
            .unwrap()
            .contains("ARDUPILOTMEGA")
    );
    assert!(text.contains(": 1 failed"), "{text}");
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn a_missing_port_fails_naming_the_device_and_a_bad_key_exits_78() {
    let d = dir("missing");
    // Nothing listens on the UDP port either: the heartbeat check fails too.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let gone = d.join("ttyACM9");
    let (code, text) = check(&config(&d, &gone.display().to_string(), port, ""), "1");
    assert_eq!(code, 1, "{text}");
    let l = line(&text, "failed", "serial").expect(&text);
    assert!(l.contains(&gone.display().to_string()), "{l}");
    assert!(line(&text, "failed", "heartbeat").is_some(), "{text}");
    // A key of the wrong type: a configuration error, exit 78, naming the key.
    let cfg = config(&d, "/dev/null", port, "setpoint_rate_hz = \"fast\"\n");
    let (code, text) = check(&cfg, "1");
    assert_eq!(code, 78, "{text}");
    let l = line(&text, "failed", "configuration").expect(&text);
    assert!(l.contains("mavlink.setpoint_rate_hz"), "{l}");
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn ganpd_run_without_a_mission_on_the_autopilot_exits_69_and_says_why() {
    // mission.path_source = "autopilot" but nothing uploaded: MISSION_COUNT 0.
    let d = dir("nomission");
    let (mut sim, dev, port) = sim_vehicle(&d, &[]);
    let cfg = config(
        &d,
        &dev,
        port,
        &format!(
            "[state]\ndir = \"{}\"\n[log]\ndir = \"{}\"\n",
            d.join("state").display(),
            d.join("log").display()
        ),
    );
    add_key(&cfg, "mission", "path_source = \"autopilot\"");
    let out = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["run", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let _ = sim.kill();
    let _ = sim.wait();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(69), "{err}");
    assert!(
        err.contains("path_source") && err.contains("0 usable NAV_WAYPOINT(s) of 0 items"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(d);
}

#[test]
fn the_tlv_interface_and_signed_frames_check_too() {
    // dwm_loc_get polling instead of the lec stream; MAVLink 2 signing on (a passphrase key):
    // the check signs its requests and the simulated autopilot still answers them.
    let d = dir("tlv");
    let key = d.join("mavlink.key");
    std::fs::write(&key, "correct horse battery staple\n").unwrap();
    let (mut sim, dev, port) = sim_vehicle(&d, &[]);
    let cfg = config(
        &d,
        &dev,
        port,
        &format!(
            "signing_key_file = \"{}\"\naccept_unsigned = true\n",
            key.display()
        ),
    );
    add_key(&cfg, "serial", "interface = \"tlv\"");
    let (code, text) = check(&cfg, "10");
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, 0, "{text}");
    assert!(
        line(&text, "ok", "serial").unwrap().contains("(tlv)"),
        "{text}"
    );
    assert!(line(&text, "ok", "signing").is_some(), "{text}");
    assert!(line(&text, "ok", "EKF2_EV_CTRL").is_some(), "{text}");
    let _ = std::fs::remove_dir_all(d);
}
