//! MAVLink over TCP: the real `ganpd run` binary with `mavlink.address = "tcpout:..."` against
//! the scripted PX4 of `common::peer` as a loopback TCP server (as mavlink-router's or an
//! autopilot SITL's TCP port is). It brings the vehicle up and flies; when the server drops the
//! connection the daemon reconnects by itself, fast enough that PX4 keeps OFFBOARD, and the
//! flight goes on.

mod common;

use common::peer::*;
use mavlink::dialects::common::*;
use std::sync::{Arc, Mutex};

#[test]
fn run_over_tcp_flies_and_reconnects_after_the_server_drops_it() {
    let dir = std::env::temp_dir().join(format!("ganpd-tcp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (master, slave, slave_path) = open_pty();
    let vehicle = vehicle_at_start();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let peer = start_autopilot_tcp(vehicle.clone(), seen.clone());
    start_dwm(master, vehicle.clone(), peer.stop.clone());
    let cfg = write_config_at(
        &dir,
        &slave_path,
        &format!("tcpout:127.0.0.1:{}", peer.port),
    );
    let daemon = spawn_daemon(&cfg, &dir, "tcp");
    wait_for("armed in offboard over TCP", 40, || {
        let v = peer.vehicle.lock().unwrap();
        v.armed && v.custom_mode == 6 << 16
    });
    wait_for("a second of flight", 10, || {
        peer.vehicle.lock().unwrap().pos[2] > 1.0
    });
    {
        let s = seen.lock().unwrap();
        assert!(s.vision.len() > 10, "{} vision messages", s.vision.len());
        assert_eq!(s.heartbeats[0].2, 191);
    }
    assert_eq!(*peer.connections.lock().unwrap(), 1);

    // The server drops the client.
    let (n_before, x_before) = (
        seen.lock().unwrap().setpoints.len(),
        peer.vehicle.lock().unwrap().pos[0],
    );
    *peer.cut.lock().unwrap() = true;
    wait_for("the daemon reconnecting", 10, || {
        *peer.connections.lock().unwrap() == 2
    });
    wait_for("setpoints over the new connection", 10, || {
        seen.lock().unwrap().setpoints.len() > n_before + 40
    });
    wait_for("the flight going on", 30, || {
        peer.vehicle.lock().unwrap().pos[0] > x_before + 3.0
    });
    {
        let v = peer.vehicle.lock().unwrap();
        assert!(v.armed && v.custom_mode == 6 << 16, "PX4 left OFFBOARD");
        let s = seen.lock().unwrap();
        // The daemon never asked for the mode again: the vehicle never left it.
        let modes = s
            .commands
            .iter()
            .filter(|(_, c)| c.command == MavCmd::MAV_CMD_DO_SET_MODE)
            .count();
        assert_eq!(modes, 1);
    }
    let log = std::fs::read_to_string(dir.join("daemon-tcp.log")).unwrap();
    assert!(
        log.contains("MAVLink TCP connection lost") && log.contains("reconnecting"),
        "{log}"
    );
    stop_daemon(daemon);
    *peer.stop.lock().unwrap() = true;
    drop(slave);
    let _ = std::fs::remove_dir_all(&dir);
}
