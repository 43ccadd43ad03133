//! The scripted peer of the daemon's end-to-end test and latency bench: a DWM1001 in shell
//! mode on the master side of a pty and a PX4-like autopilot on a loopback UDP socket, plus
//! helpers to run the real `ganpd run` binary against them.
#![allow(dead_code)]

use ganpd::dwm::shell::encode_lec;
use ganpd::dwm::{AnchorRange, LocationFrame};
use ganpd::mav::codec::{Decoded, Decoder, encode};
use mavlink::dialects::common::*;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream, UdpSocket};
use std::os::fd::{AsRawFd, OwnedFd};

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub const SCENARIO: &str = r#"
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
pub struct Vehicle {
    /// Map frame (x east, y north) and height above the anchors' plane.
    pub pos: [f64; 3],
    pub target: Option<[f64; 3]>,
    pub custom_mode: u32,
    pub armed: bool,
    /// Every anchor heard: id and map position.
    pub anchors: Vec<(u16, [f64; 2])>,
    pub spares: Vec<u16>,
    pub streaming: bool,
    /// When each `lec` line's last byte was written to the pty.
    pub lines_at: Vec<Instant>,
}

#[derive(Default)]
pub struct Seen {
    pub heartbeats: Vec<(Instant, HEARTBEAT_DATA, u8)>,
    pub setpoints: Vec<Instant>,
    pub vision: Vec<VISION_POSITION_ESTIMATE_DATA>,
    /// When each vision message arrived.
    pub vision_at: Vec<Instant>,
    pub commands: Vec<(Instant, COMMAND_LONG_DATA)>,
    pub named: Vec<String>,
    pub statustext: Vec<String>,
}

pub struct Peer {
    pub vehicle: Arc<Mutex<Vehicle>>,
    pub port: u16,
    pub stop: Arc<Mutex<bool>>,
    /// TCP: close the connection now (the peer then accepts the next one).
    pub cut: Arc<Mutex<bool>>,
    /// TCP: connections accepted so far.
    pub connections: Arc<Mutex<u32>>,
}

/// The autopilot's end of the link: a UDP socket replying to the last sender, or a TCP server
/// taking one client at a time.
enum Link {
    Udp {
        sock: UdpSocket,
        peer: Option<std::net::SocketAddr>,
    },
    Tcp {
        listener: TcpListener,
        stream: Option<TcpStream>,
        cut: Arc<Mutex<bool>>,
        connections: Arc<Mutex<u32>>,
    },
}

impl Link {
    fn recv(&mut self, buf: &mut [u8]) -> Option<usize> {
        match self {
            Link::Udp { sock, peer } => {
                let (n, from) = sock.recv_from(buf).ok()?;
                *peer = Some(from);
                Some(n)
            }
            Link::Tcp {
                listener,
                stream,
                cut,
                connections,
            } => {
                if std::mem::take(&mut *cut.lock().unwrap()) {
                    *stream = None;
                }
                if stream.is_none() {
                    match listener.accept() {
                        Ok((s, _)) => {
                            s.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
                            s.set_nodelay(true).unwrap();
                            *stream = Some(s);
                            *connections.lock().unwrap() += 1;
                        }
                        Err(_) => {
                            std::thread::sleep(Duration::from_millis(5));
                            return None;
                        }
                    }
                }
                match stream.as_mut()?.read(buf) {
                    Ok(0) => {
                        *stream = None;
                        None
                    }
                    Ok(n) => Some(n),
                    Err(e)
                        if e.kind() == std::io::ErrorKind::WouldBlock
                            || e.kind() == std::io::ErrorKind::TimedOut =>
                    {
                        None
                    }
                    Err(_) => {
                        *stream = None;
                        None
                    }
                }
            }
        }
    }

    fn send(&mut self, b: &[u8]) {
        match self {
            Link::Udp { sock, peer } => {
                if let Some(p) = peer {
                    let _ = sock.send_to(b, *p);
                }
            }
            Link::Tcp { stream, .. } => {
                if let Some(s) = stream.as_mut() {
                    if s.write_all(b).is_err() {
                        *stream = None;
                    }
                }
            }
        }
    }
}

pub fn ned_of(map: [f64; 3]) -> [f32; 3] {
    // Default frame: map x east, y north, origin 0, plane at down 0.
    [map[1] as f32, map[0] as f32, -map[2] as f32]
}

pub fn map_of(ned: [f32; 3]) -> [f64; 3] {
    [f64::from(ned[1]), f64::from(ned[0]), -f64::from(ned[2])]
}

/// The scripted PX4 on a loopback UDP socket (the daemon's `udpout`).
pub fn start_autopilot(vehicle: Arc<Mutex<Vehicle>>, seen: Arc<Mutex<Seen>>) -> Peer {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = sock.local_addr().unwrap().port();
    sock.set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    start_on(Link::Udp { sock, peer: None }, port, vehicle, seen)
}

/// The scripted PX4 as a loopback TCP server (the daemon's `tcpout`), one client at a time.
pub fn start_autopilot_tcp(vehicle: Arc<Mutex<Vehicle>>, seen: Arc<Mutex<Seen>>) -> Peer {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    listener.set_nonblocking(true).unwrap();
    let port = listener.local_addr().unwrap().port();
    let link = Link::Tcp {
        listener,
        stream: None,
        cut: Arc::new(Mutex::new(false)),
        connections: Arc::new(Mutex::new(0)),
    };
    start_on(link, port, vehicle, seen)
}

fn start_on(
    mut link: Link,
    port: u16,
    vehicle: Arc<Mutex<Vehicle>>,
    seen: Arc<Mutex<Seen>>,
) -> Peer {
    let (cut, connections) = match &link {
        Link::Tcp {
            cut, connections, ..
        } => (cut.clone(), connections.clone()),
        Link::Udp { .. } => Default::default(),
    };
    let stop = Arc::new(Mutex::new(false));
    let (v, s, st) = (vehicle.clone(), seen.clone(), stop.clone());
    std::thread::spawn(move || {
        let mut dec = Decoder::new();
        let mut seq = 0u8;
        let mut buf = [0u8; 2048];
        let mut last_hb = Instant::now() - Duration::from_secs(2);
        let mut last_pos = Instant::now();
        let mut last_step = Instant::now();
        let mut last_setpoint: Option<Instant> = None;
        let mut send = |link: &mut Link, m: &MavMessage| {
            let b = encode(1, 1, seq, m);
            seq = seq.wrapping_add(1);
            link.send(&b);
        };
        while !*st.lock().unwrap() {
            if let Some(n) = link.recv(&mut buf) {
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
                    MavMessage::VISION_POSITION_ESTIMATE(e) => {
                        s.vision.push(e);
                        s.vision_at.push(now);
                    }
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
                send(&mut link, &r);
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
                send(&mut link, &hb);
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
                send(&mut link, &m);
            }
        }
    });
    Peer {
        vehicle,
        port,
        stop,
        cut,
        connections,
    }
}

/// The DWM1001 side of the pty: prompt on `\r\r`, `lec` toggles a 10 Hz stream of ranges to
/// the 4 nearest anchors from the vehicle's true position (with the paper's linear bias).
pub fn start_dwm(master: OwnedFd, vehicle: Arc<Mutex<Vehicle>>, stop: Arc<Mutex<bool>>) {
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
            let line = nearest_four_line(&v.anchors, v.pos);
            drop(v);
            if wr.write_all(&line).is_err() {
                break;
            }
            vehicle.lock().unwrap().lines_at.push(Instant::now());
        }
    });
}

pub fn write_config(dir: &Path, serial: &Path, port: u16) -> PathBuf {
    write_config_at(dir, serial, &format!("udpout:127.0.0.1:{port}"))
}

/// The daemon's configuration with MAVLink at `address` (any scheme).
pub fn write_config_at(dir: &Path, serial: &Path, address: &str) -> PathBuf {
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
address = "{address}"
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

pub fn spawn_daemon(cfg: &Path, dir: &Path, tag: &str) -> Child {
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

pub fn stop_daemon(mut c: Child) {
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

pub fn wait_for(what: &str, secs: u64, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(secs) {
        if cond() {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("timed out after {secs} s waiting for {what}");
}

pub fn state_json(dir: &Path) -> Option<serde_json::Value> {
    let t = std::fs::read_to_string(dir.join("state/state.json")).ok()?;
    serde_json::from_str(&t).ok()
}

/// A raw-mode pty: (master, slave, the slave's path). Keep the slave open for the test's
/// duration so the master survives the daemon closing and reopening the port.
pub fn open_pty() -> (OwnedFd, OwnedFd, PathBuf) {
    let pty = nix::pty::openpty(None, None).unwrap();
    let mut t = nix::sys::termios::tcgetattr(&pty.slave).unwrap();
    nix::sys::termios::cfmakeraw(&mut t);
    nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t).unwrap();
    let path = std::fs::read_link(format!("/proc/self/fd/{}", pty.slave.as_raw_fd())).unwrap();
    (pty.master, pty.slave, path)
}

/// [`SCENARIO`]'s start (map x, y, height), surveyed anchors and spare modules in drop order.
pub const START: [f64; 3] = [2.5, 2.5, 0.0];
pub const SURVEYED: [(u16, [f64; 2]); 4] = [
    (0x1001, [0.0, 0.0]),
    (0x1002, [5.0, 0.0]),
    (0x1003, [5.0, 5.0]),
    (0x1004, [0.0, 5.0]),
];
pub const SPARES: [u16; 4] = [0x2001, 0x2002, 0x2003, 0x2004];

/// The vehicle at the start of the shipped test scenario, with its surveyed anchors.
pub fn vehicle_at_start() -> Arc<Mutex<Vehicle>> {
    Arc::new(Mutex::new(Vehicle {
        pos: START,
        anchors: SURVEYED.to_vec(),
        spares: SPARES.to_vec(),
        ..Vehicle::default()
    }))
}

/// The `lec` line a DWM1001 tag at `pos` (map x, y, height) prints: its 4 nearest anchors, with
/// the paper's linear range bias (4 cm + 2 %).
pub fn nearest_four_line(anchors: &[(u16, [f64; 2])], pos: [f64; 3]) -> Vec<u8> {
    let mut near: Vec<(f64, u16, [f64; 2])> = anchors
        .iter()
        .map(|(id, p)| {
            let d = ((p[0] - pos[0]).powi(2) + (p[1] - pos[1]).powi(2) + pos[2].powi(2)).sqrt();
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
    encode_lec(&f).into_bytes()
}
