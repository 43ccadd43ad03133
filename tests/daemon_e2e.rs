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

mod common;

use common::peer::*;
use mavlink::dialects::common::*;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[test]
fn run_over_pty_and_udp_against_a_scripted_px4() {
    let dir = std::env::temp_dir().join(format!("ganpd-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (master, slave, slave_path) = open_pty();
    let vehicle = vehicle_at_start();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let peer = start_autopilot(vehicle.clone(), seen.clone());
    start_dwm(master, vehicle.clone(), peer.stop.clone());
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
    // Setpoint rate over 4 s of flight, from the intervals between arrivals: their median is
    // the stream's period whatever the machine's 100-220 ms pauses do to a few of them (a
    // count over a wall-clock window loses 2-4 setpoints per pause); and few are late.
    std::thread::sleep(Duration::from_secs(1));
    let n0 = seen.lock().unwrap().setpoints.len();
    std::thread::sleep(Duration::from_secs(4));
    let arrivals: Vec<Instant> = seen.lock().unwrap().setpoints[n0..].to_vec();
    let mut dt: Vec<f64> = arrivals
        .windows(2)
        .map(|w| w[1].duration_since(w[0]).as_secs_f64())
        .collect();
    dt.sort_by(f64::total_cmp);
    let median = dt[dt.len() / 2];
    let rate = 1.0 / median;
    eprintln!(
        "measured setpoint period {:.1} ms median ({rate:.2} Hz, configured 20); {} intervals over 80 ms",
        median * 1e3,
        dt.iter().filter(|d| **d > 0.08).count()
    );
    assert!((19.0..=21.0).contains(&rate), "setpoint rate {rate:.2} Hz");
    // Paused intervals aside, the stream does not thin out: at most one in ten is late.
    assert!(
        dt.iter().filter(|d| **d > 0.08).count() * 10 <= dt.len(),
        "{} of {} intervals over 80 ms",
        dt.iter().filter(|d| **d > 0.08).count(),
        dt.len()
    );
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
    drop(slave);
    if std::env::var_os("KEEP_GANPD_E2E").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
