//! End to end: the real `ganpd run` binary, its serial port on a pty and its MAVLink on a real
//! UDP socket on loopback, against a minimal scripted peer written here: a DWM1001 in shell
//! mode (prompt, `lec` stream from the vehicle's true position, through the library's own
//! encoder) and a PX4-like autopilot (heartbeat, COMMAND_ACK, OFFBOARD only after a second of
//! setpoints, leaves OFFBOARD after a second without them, a vehicle that flies to the
//! setpoint).
//!
//! Checked: heartbeat as an onboard controller; OFFBOARD requested after the setpoint lead;
//! arm; setpoint rate (measured); vision messages with covariance; a drop command
//! acknowledged and persisted; and after a restart the state reloaded, no mode switch forced
//! on the armed vehicle, and the flight resumed once the operator selects OFFBOARD again.

use ganpd::dwm::shell::encode_lec;
use ganpd::dwm::{AnchorRange, LocationFrame};
use ganpd::mav::codec::{Decoded, Decoder, encode};
use mavlink::dialects::common::*;
use std::io::{Read, Write};
use std::net::UdpSocket;
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const SCENARIO: &str = r#"
name = "e2e-corridor"
pdop_max = 1.5
range_max_m = 60.0
altitude_m = 1.5
spare_anchors = 4
spare_ids = ["2001", "2002", "2003", "2004"]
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
waypoints = [[2.5, 2.5], [40.0, 2.5]]
"#;

#[derive(Default)]
struct Vehicle {
    /// Map frame (x east, y north) and height above the anchors' plane.
    pos: [f64; 3],
    target: Option<[f64; 3]>,
    custom_mode: u32,
    armed: bool,
    /// Every anchor heard: id and map position.
    anchors: Vec<(u16, [f64; 2])>,
    spares: Vec<u16>,
    streaming: bool,
}

#[derive(Default)]
struct Seen {
    heartbeats: Vec<(Instant, HEARTBEAT_DATA, u8)>,
    setpoints: Vec<Instant>,
    vision: Vec<VISION_POSITION_ESTIMATE_DATA>,
    commands: Vec<(Instant, COMMAND_LONG_DATA)>,
    named: Vec<String>,
    statustext: Vec<String>,
}

struct Peer {
    vehicle: Arc<Mutex<Vehicle>>,
    port: u16,
    stop: Arc<Mutex<bool>>,
}

fn ned_of(map: [f64; 3]) -> [f32; 3] {
    // Default frame: map x east, y north, origin 0, plane at down 0.
    [map[1] as f32, map[0] as f32, -map[2] as f32]
}

fn map_of(ned: [f32; 3]) -> [f64; 3] {
    [f64::from(ned[1]), f64::from(ned[0]), -f64::from(ned[2])]
}

fn start_autopilot(vehicle: Arc<Mutex<Vehicle>>, seen: Arc<Mutex<Seen>>) -> Peer {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = sock.local_addr().unwrap().port();
    sock.set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    let stop = Arc::new(Mutex::new(false));
    let (v, s, st) = (vehicle.clone(), seen.clone(), stop.clone());
    std::thread::spawn(move || {
        let mut dec = Decoder::new();
        let mut peer = None;
        let mut seq = 0u8;
        let mut buf = [0u8; 2048];
        let mut last_hb = Instant::now() - Duration::from_secs(2);
        let mut last_pos = Instant::now();
        let mut last_step = Instant::now();
        let mut last_setpoint: Option<Instant> = None;
        let mut send = |sock: &UdpSocket, peer: Option<std::net::SocketAddr>, m: &MavMessage| {
            if let Some(p) = peer {
                let b = encode(1, 1, seq, m);
                seq = seq.wrapping_add(1);
                let _ = sock.send_to(&b, p);
            }
        };
        while !*st.lock().unwrap() {
            if let Ok((n, from)) = sock.recv_from(&mut buf) {
                peer = Some(from);
                dec.push(&buf[..n]);
            }
            let now = Instant::now();
            let mut replies = Vec::new();
            while let Some(d) = dec.next(true) {
                let Decoded::Frame(f) = d else { continue };
                let mut v = v.lock().unwrap();
                let mut s = s.lock().unwrap();
                match f.msg {
                    MavMessage::HEARTBEAT(h) => s.heartbeats.push((now, h, f.header.component_id)),
                    MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                        s.setpoints.push(now);
                        last_setpoint = Some(now);
                        v.streaming = true;
                        v.target = Some(map_of([sp.x, sp.y, sp.z]));
                    }
                    MavMessage::VISION_POSITION_ESTIMATE(e) => s.vision.push(e),
                    MavMessage::NAMED_VALUE_FLOAT(n) => {
                        s.named.push(n.name.to_str().unwrap_or("").to_string())
                    }
                    MavMessage::STATUSTEXT(t) => {
                        s.statustext.push(t.text.to_str().unwrap_or("").to_string())
                    }
                    MavMessage::COMMAND_LONG(c) => {
                        s.commands.push((now, c.clone()));
                        // PX4's rule: OFFBOARD needs the setpoint stream for about a second.
                        let recent = s
                            .setpoints
                            .iter()
                            .filter(|t| now.duration_since(**t) < Duration::from_secs(1))
                            .count();
                        let result = match c.command {
                            MavCmd::MAV_CMD_DO_SET_MODE if c.param2 == 6.0 => {
                                if recent >= 10 {
                                    v.custom_mode = 6 << 16;
                                    MavResult::MAV_RESULT_ACCEPTED
                                } else {
                                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                                }
                            }
                            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                                v.armed = c.param1 == 1.0;
                                MavResult::MAV_RESULT_ACCEPTED
                            }
                            MavCmd::MAV_CMD_DO_GRIPPER => {
                                // The anchor falls where the vehicle is.
                                if !v.spares.is_empty() {
                                    let id = v.spares.remove(0);
                                    let p = [v.pos[0], v.pos[1]];
                                    v.anchors.push((id, p));
                                }
                                MavResult::MAV_RESULT_ACCEPTED
                            }
                            _ => MavResult::MAV_RESULT_UNSUPPORTED,
                        };
                        replies.push(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                            command: c.command,
                            result,
                            progress: 0,
                            result_param2: 0,
                            target_system: 1,
                            target_component: 191,
                        }));
                    }
                    _ => {}
                }
            }
            for r in replies {
                send(&sock, peer, &r);
            }
            let mut v = v.lock().unwrap();
            // Offboard loss: a second without setpoints drops PX4 to POSCTL.
            if last_setpoint.is_some_and(|t| now.duration_since(t) > Duration::from_secs(1))
                && v.custom_mode == 6 << 16
            {
                v.custom_mode = 3 << 16;
                v.streaming = false;
            }
            let dt = now.duration_since(last_step).as_secs_f64();
            last_step = now;
            if v.armed && v.custom_mode == 6 << 16 {
                if let Some(t) = v.target {
                    // Fly towards the setpoint at up to 5 m/s.
                    let d: Vec<f64> = (0..3).map(|k| t[k] - v.pos[k]).collect();
                    let n = d.iter().map(|x| x * x).sum::<f64>().sqrt();
                    let step = (5.0 * dt).min(n);
                    if n > 1e-9 {
                        for (p, dk) in v.pos.iter_mut().zip(&d) {
                            *p += dk / n * step;
                        }
                    }
                }
            }
            if now.duration_since(last_hb) >= Duration::from_secs(1) {
                last_hb = now;
                let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: v.custom_mode,
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                    base_mode: if v.armed {
                        MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                            | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                    } else {
                        MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                    },
                    system_status: MavState::MAV_STATE_STANDBY,
                    mavlink_version: 3,
                });
                send(&sock, peer, &hb);
            }
            if now.duration_since(last_pos) >= Duration::from_millis(100) {
                last_pos = now;
                let n = ned_of(v.pos);
                let m = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: 0,
                    x: n[0],
                    y: n[1],
                    z: n[2],
                    vx: 0.0,
                    vy: 0.0,
                    vz: 0.0,
                });
                send(&sock, peer, &m);
            }
        }
    });
    Peer {
        vehicle,
        port,
        stop,
    }
}

/// The DWM1001 side of the pty: prompt on `\r\r`, `lec` toggles a 10 Hz stream of ranges to
/// the 4 nearest anchors from the vehicle's true position (with the paper's linear bias).
fn start_dwm(master: OwnedFd, vehicle: Arc<Mutex<Vehicle>>, stop: Arc<Mutex<bool>>) {
    let mut rd = std::fs::File::from(master.try_clone().unwrap());
    let mut wr = std::fs::File::from(master);
    let streaming = Arc::new(Mutex::new(false));
    let s2 = streaming.clone();
    let st2 = stop.clone();
    let mut wr2 = wr.try_clone().unwrap();
    std::thread::spawn(move || {
        let mut line = Vec::new();
        let mut buf = [0u8; 256];
        let mut crs = 0;
        while let Ok(n) = rd.read(&mut buf) {
            if n == 0 || *st2.lock().unwrap() {
                break;
            }
            for &b in &buf[..n] {
                if b == b'\r' {
                    let cmd = String::from_utf8_lossy(&line).to_string();
                    line.clear();
                    if cmd.is_empty() {
                        crs += 1;
                        if crs >= 2 {
                            crs = 0;
                            let _ = wr2.write_all(
                                b"\r\nDWM1001 TWR Real Time Location System\r\n\r\ndwm> ",
                            );
                        }
                    } else {
                        crs = 0;
                        let _ = wr2.write_all(format!("{cmd}\r\n").as_bytes());
                        if cmd == "lec" {
                            let mut s = s2.lock().unwrap();
                            *s = !*s;
                        } else if cmd == "quit" {
                            *s2.lock().unwrap() = false;
                        } else {
                            let _ = wr2.write_all(b"dwm> ");
                        }
                    }
                } else {
                    line.push(b);
                }
            }
        }
    });
    std::thread::spawn(move || {
        while !*stop.lock().unwrap() {
            std::thread::sleep(Duration::from_millis(100));
            if !*streaming.lock().unwrap() {
                continue;
            }
            let v = vehicle.lock().unwrap();
            let mut near: Vec<(f64, u16, [f64; 2])> = v
                .anchors
                .iter()
                .map(|(id, p)| {
                    let d =
                        ((p[0] - v.pos[0]).powi(2) + (p[1] - v.pos[1]).powi(2) + v.pos[2].powi(2))
                            .sqrt();
                    (d, *id, *p)
                })
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            near.truncate(4);
            let f = LocationFrame {
                ranges: near
                    .iter()
                    .map(|(d, id, p)| AnchorRange {
                        id: *id,
                        anchor_pos: [p[0], p[1], 0.0],
                        dist_m: d + 0.04 + 0.02 * d,
                        quality: 100,
                    })
                    .collect(),
                position: None,
            };
            drop(v);
            if wr.write_all(encode_lec(&f).as_bytes()).is_err() {
                break;
            }
        }
    });
}

fn write_config(dir: &Path, serial: &Path, port: u16) -> PathBuf {
    let scen = dir.join("mission.toml");
    std::fs::write(&scen, SCENARIO).unwrap();
    let cfg = dir.join("ganpd.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
[mission]
scenario = "{}"
altitude_m = 1.5
[serial]
port = "{}"
[mavlink]
address = "udpout:127.0.0.1:{port}"
start = "auto"
[state]
dir = "{}"
[log]
dir = "{}"
level = "info"
format = "json"
"#,
            scen.display(),
            serial.display(),
            dir.join("state").display(),
            dir.join("log").display()
        ),
    )
    .unwrap();
    cfg
}

fn spawn_daemon(cfg: &Path, dir: &Path, tag: &str) -> Child {
    let log = std::fs::File::create(dir.join(format!("daemon-{tag}.log"))).unwrap();
    Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["run", "--config"])
        .arg(cfg)
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap()
}

fn stop_daemon(mut c: Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &c.id().to_string()])
        .status();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        if c.try_wait().unwrap().is_some() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = c.kill();
    let _ = c.wait();
}

fn wait_for(what: &str, secs: u64, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(secs) {
        if cond() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("timed out after {secs} s waiting for {what}");
}

fn state_json(dir: &Path) -> Option<serde_json::Value> {
    let t = std::fs::read_to_string(dir.join("state/state.json")).ok()?;
    serde_json::from_str(&t).ok()
}

#[test]
fn run_over_pty_and_udp_against_a_scripted_px4() {
    let dir = std::env::temp_dir().join(format!("ganpd-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let pty = nix::pty::openpty(None, None).unwrap();
    let mut t = nix::sys::termios::tcgetattr(&pty.slave).unwrap();
    nix::sys::termios::cfmakeraw(&mut t);
    nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t).unwrap();
    let slave_path =
        std::fs::read_link(format!("/proc/self/fd/{}", pty.slave.as_raw_fd())).unwrap();
    let vehicle = Arc::new(Mutex::new(Vehicle {
        pos: [2.5, 2.5, 0.0],
        anchors: vec![
            (0x1001, [0.0, 0.0]),
            (0x1002, [5.0, 0.0]),
            (0x1003, [5.0, 5.0]),
            (0x1004, [0.0, 5.0]),
        ],
        spares: vec![0x2001, 0x2002, 0x2003, 0x2004],
        ..Vehicle::default()
    }));
    let seen = Arc::new(Mutex::new(Seen::default()));
    let peer = start_autopilot(vehicle.clone(), seen.clone());
    start_dwm(pty.master, vehicle.clone(), peer.stop.clone());
    let cfg = write_config(&dir, &slave_path, peer.port);

    let daemon = spawn_daemon(&cfg, &dir, "1");
    // Heartbeat from an onboard controller, component 191, with the vehicle's system id.
    wait_for("the daemon's heartbeat", 20, || {
        !seen.lock().unwrap().heartbeats.is_empty()
    });
    {
        let s = seen.lock().unwrap();
        let (_, hb, comp) = &s.heartbeats[0];
        assert_eq!(*comp, 191);
        assert_eq!(hb.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
    }
    // OFFBOARD, then arm, by the rules: setpoints first.
    wait_for("armed in offboard", 30, || {
        let v = peer.vehicle.lock().unwrap();
        v.armed && v.custom_mode == 6 << 16
    });
    {
        let s = seen.lock().unwrap();
        let (t_mode, _) = s
            .commands
            .iter()
            .find(|(_, c)| c.command == MavCmd::MAV_CMD_DO_SET_MODE)
            .expect("mode requested");
        let before = s.setpoints.iter().filter(|t| *t <= t_mode).count();
        assert!(
            before >= 15,
            "only {before} setpoints before the OFFBOARD request"
        );
        let modes: Vec<_> = s
            .commands
            .iter()
            .filter(|(_, c)| c.command == MavCmd::MAV_CMD_DO_SET_MODE)
            .collect();
        assert_eq!(
            modes.len(),
            1,
            "OFFBOARD requested once (accepted at the first try)"
        );
    }
    // Setpoint rate, measured over 4 s of flight.
    std::thread::sleep(Duration::from_secs(1));
    let n0 = seen.lock().unwrap().setpoints.len();
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_secs(4));
    let rate = (seen.lock().unwrap().setpoints.len() - n0) as f64 / t0.elapsed().as_secs_f64();
    eprintln!("measured setpoint rate {rate:.2} Hz (configured 20)");
    assert!((17.0..=23.0).contains(&rate), "setpoint rate {rate:.2} Hz");
    {
        let s = seen.lock().unwrap();
        assert!(s.vision.len() > 30, "{} vision messages", s.vision.len());
        let v = s.vision.last().unwrap();
        assert!(v.covariance[0] > 0.0 && v.covariance[6] > 0.0 && v.covariance[0] < 0.05);
        assert!(s.named.iter().any(|n| n == "PDOP") && s.named.iter().any(|n| n == "STATE"));
    }
    // A drop, acknowledged, then persisted.
    wait_for("a gripper release", 90, || {
        seen.lock()
            .unwrap()
            .commands
            .iter()
            .any(|(_, c)| c.command == MavCmd::MAV_CMD_DO_GRIPPER)
    });
    wait_for("the drop in the state file", 10, || {
        state_json(&dir).is_some_and(|s| s["dropped"].as_array().is_some_and(|a| !a.is_empty()))
    });
    let s1 = state_json(&dir).unwrap();
    assert_eq!(s1["dropped"][0]["id"], "2001");
    let reached = s1["progress"]["last_reached"].as_u64().unwrap();
    assert!(
        seen.lock()
            .unwrap()
            .statustext
            .iter()
            .any(|t| t.contains("anchor 2001 dropped"))
    );
    stop_daemon(daemon);

    // The vehicle leaves OFFBOARD on its own once the setpoints stop.
    wait_for("PX4 leaving offboard", 5, || {
        peer.vehicle.lock().unwrap().custom_mode == 3 << 16
    });
    let commands_before = seen.lock().unwrap().commands.len();
    let hb_before = seen.lock().unwrap().heartbeats.len();
    let daemon = spawn_daemon(&cfg, &dir, "2");
    wait_for("heartbeats after the restart", 20, || {
        seen.lock().unwrap().heartbeats.len() > hb_before + 2
    });
    let log2 = std::fs::read_to_string(dir.join("daemon-2.log")).unwrap();
    assert!(log2.contains("resuming from"), "{log2}");
    let s2 = state_json(&dir).unwrap();
    assert_eq!(
        s2["dropped"][0]["id"], "2001",
        "the dropped anchor survives the restart"
    );
    assert!(s2["progress"]["last_reached"].as_u64().unwrap() >= reached);
    // Armed and in the air in POSCTL: no mode switch is forced on it.
    std::thread::sleep(Duration::from_secs(3));
    let forced = seen.lock().unwrap().commands[commands_before..]
        .iter()
        .any(|(_, c)| {
            c.command == MavCmd::MAV_CMD_DO_SET_MODE
                || c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
        });
    assert!(
        !forced,
        "the daemon switched or armed a vehicle it did not own"
    );
    // The operator selects OFFBOARD: the flight resumes towards the path.
    let x_before = peer.vehicle.lock().unwrap().pos[0];
    peer.vehicle.lock().unwrap().custom_mode = 6 << 16;
    wait_for("the flight resuming", 30, || {
        peer.vehicle.lock().unwrap().pos[0] > x_before + 2.0
    });
    stop_daemon(daemon);
    *peer.stop.lock().unwrap() = true;
    drop(pty.slave);
    if std::env::var_os("KEEP_GANPD_E2E").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
