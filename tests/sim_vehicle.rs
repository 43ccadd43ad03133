//! `ganpd sim-vehicle` serves the simulated vehicle and DWM1001 to a `ganpd run` started
//! separately, as a user would with their own config: a pty for the serial port and a UDP
//! port on loopback. The two real binaries fly a short mission to the end, in real time, as a
//! field user would: the path drawn as the autopilot's mission (`--serve-mission`, downloaded
//! with `mission.path_source = "autopilot"`; the daemon's scenario has no `[path]`) and the
//! spares' addresses learned in flight.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const SHORT: &str = r#"
name = "short-corridor"
pdop_max = 1.5
range_max_m = 60.0
altitude_m = 1.5
spare_anchors = 6
path_spacing_m = 0.5

[[anchor]]
id = "1001"
x = 0.0
y = 0.0
[[anchor]]
id = "1002"
x = 5.0
y = 0.0
[[anchor]]
id = "1003"
x = 5.0
y = 5.0
[[anchor]]
id = "1004"
x = 0.0
y = 5.0

[path]
waypoints = [[2.5, 2.5], [14.0, 2.5]]
"#;

#[test]
fn ganpd_run_flies_against_ganpd_sim_vehicle() {
    let dir = std::env::temp_dir().join(format!("ganpd-simveh-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let scen = dir.join("mission.toml");
    std::fs::write(&scen, SHORT).unwrap();
    let pathless = dir.join("mission-without-path.toml");
    let cut = SHORT.find("[path]").unwrap();
    std::fs::write(&pathless, &SHORT[..cut]).unwrap();
    // A free port: bind, read it, release it.
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let report = dir.join("report.json");
    let mut sim = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args([
            "sim-vehicle",
            "--serve-mission",
            "--port",
            &port.to_string(),
            "--scenario",
        ])
        .arg(&scen)
        .arg("--json")
        .arg(&report)
        .arg("--log-dir")
        .arg(dir.join("sim"))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(sim.stdout.take().unwrap());
    let mut serial = None;
    let mut line = String::new();
    while serial.is_none() && out.read_line(&mut line).unwrap() > 0 {
        if let Some(p) = line.strip_prefix("serial device: ") {
            serial = Some(p.trim().to_string());
        }
        line.clear();
    }
    let serial = serial.expect("sim-vehicle printed no serial device");
    let cfg = dir.join("ganpd.toml");
    std::fs::write(
        &cfg,
        format!(
            "[mission]\nscenario = \"{}\"\npath_source = \"autopilot\"\n[serial]\nport = \"{serial}\"\n[mavlink]\naddress = \"udpout:127.0.0.1:{port}\"\nstart = \"auto\"\n[state]\ndir = \"{}\"\n[log]\ndir = \"{}\"\n",
            pathless.display(),
            dir.join("state").display(),
            dir.join("log").display()
        ),
    )
    .unwrap();
    let mut daemon = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["run", "--config"])
        .arg(&cfg)
        .current_dir(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The simulated vehicle ends by itself once the daemon has landed it.
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = sim.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > Duration::from_secs(150) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let _ = daemon.kill();
    let _ = daemon.wait();
    if status.is_none() {
        let _ = sim.kill();
        panic!("the mission did not end within 150 s");
    }
    assert!(status.unwrap().success());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["metrics"]["completed"], true, "{}", r["reason"]);
    assert!(r["metrics"]["max_pdop"].as_f64().unwrap() <= 1.5);
    assert!(r["daemon"]["vision_messages"].as_u64().unwrap() > 100);
    assert!(r["daemon"]["setpoint_max_gap_s"].as_f64().unwrap() < 1.0);
    // The path came from the mission; every address was learned and bound right.
    let st: Vec<&str> = r["daemon"]["statustext"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    assert!(
        st.iter()
            .any(|t| t.contains("path from the autopilot: 2 waypoints")),
        "{st:?}"
    );
    // The simulated modules are 5001, 5002... in release order: drop k must be bound to 500k
    // (the daemon's own state is not the simulator's to read; its STATUSTEXT is).
    let bound: Vec<&str> = st
        .iter()
        .copied()
        .filter(|t| t.contains(" = drop "))
        .collect();
    let deployed = r["metrics"]["anchors_deployed"].as_u64().unwrap() as usize;
    assert!(deployed >= 1, "no anchor dropped");
    assert_eq!(bound.len(), deployed, "{st:?}");
    for (k, t) in bound.iter().enumerate() {
        let want = format!("ganpd: anchor {:04X} = drop {} at", 0x5001 + k, k + 1);
        assert!(t.starts_with(&want), "{t} (want {want})");
    }
    eprintln!(
        "sim-vehicle + run: {} anchors, {:.0} s of mission, vision error RMS {:.3} m",
        r["metrics"]["anchors_deployed"],
        r["metrics"]["mission_time_s"],
        r["daemon"]["vision_error_rms_m"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
