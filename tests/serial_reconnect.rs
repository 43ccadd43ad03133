//! Unplug and replug: the serial driver reconnects with exponential backoff, re-enters the
//! shell on the new connection and reports the gap. The port is a `tokio::io::duplex` handed
//! to the real driver stack through its opener; MAVLink goes to a loopback UDP socket.

use ganpd::config::{DEFAULT_TOML, DaemonConfig};
use ganpd::daemon::core::Core;
use ganpd::daemon::run::{self, DriverSettings, SerialIo, SerialOpener, Sinks};
use ganpd::mav::link::Address;
use ganpd::mission::scenario::Scenario;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt, DuplexStream};

type Ends = Arc<Mutex<Vec<Result<DuplexStream, String>>>>;

#[tokio::test(flavor = "current_thread")]
async fn unplug_replug_reconnects_with_backoff_and_reports_the_gap() {
    let dir = std::env::temp_dir().join(format!("ganpd-replug-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cfg: DaemonConfig = toml::from_str(DEFAULT_TOML).unwrap();
    cfg.serial.reconnect_initial_s = 0.2;
    cfg.serial.reconnect_max_s = 2.0;
    let scen = Scenario::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/sitl/scenarios/corridor-60m.toml"
    )))
    .unwrap();
    let core = Core::new(cfg, &scen, None, None).unwrap();

    // The "device" ends the test holds, and when each open happened.
    let ends: Ends = Arc::new(Mutex::new(Vec::new()));
    let opens: Arc<Mutex<Vec<Instant>>> = Arc::new(Mutex::new(Vec::new()));
    let (mut dev1, port1) = tokio::io::duplex(4096);
    let (mut dev2, port2) = tokio::io::duplex(4096);
    ends.lock().unwrap().push(Ok(port1));
    ends.lock()
        .unwrap()
        .push(Err("no such device (unplugged)".into()));
    ends.lock().unwrap().push(Ok(port2));
    let (e2, o2) = (ends.clone(), opens.clone());
    let opener: SerialOpener = Box::new(move || {
        o2.lock().unwrap().push(Instant::now());
        let next = {
            let mut v = e2.lock().unwrap();
            if v.is_empty() {
                Err("no more ports".to_string())
            } else {
                v.remove(0)
            }
        };
        Box::pin(async move {
            next.map(|s| Box::new(s) as Box<dyn SerialIo>)
                .map_err(std::io::Error::other)
        })
    });
    let sink = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let drivers = DriverSettings {
        mavlink: Address::UdpOut(sink.local_addr().unwrap()),
        reconnect_initial_s: 0.2,
        reconnect_max_s: 2.0,
        clock: std::sync::Arc::new(ganpd::daemon::clock::Clock::wall()),
    };
    let log = dir.join("flight.jsonl");
    let sinks = Sinks {
        state_file: dir.join("state.json"),
        flight_log: Some(log.clone()),
        tlog: None,
        mcap: None,
        notify_systemd: false,
    };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let daemon = tokio::spawn(run::run(core, opener, drivers, sinks, async {
        let _ = stop_rx.await;
    }));

    // First connection: the shell is entered with \r\r.
    let mut buf = [0u8; 64];
    let n = tokio::time::timeout(Duration::from_secs(5), dev1.read(&mut buf))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(&buf[..2], b"\r\r", "{:?}", &buf[..n]);
    dev1.write_all(b"\r\ndwm> ").await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // Unplug.
    drop(dev1);
    // Second connection (after one failed open): entered again.
    let n = tokio::time::timeout(Duration::from_secs(5), dev2.read(&mut buf))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(&buf[..2], b"\r\r", "{:?}", &buf[..n]);
    let t = opens.lock().unwrap().clone();
    assert_eq!(t.len(), 3);
    let d1 = t[1].duration_since(t[0]).as_secs_f64();
    let d2 = t[2].duration_since(t[1]).as_secs_f64();
    // 0.1 s of the first gap is the test's own wait before unplugging.
    assert!((0.28..1.0).contains(&d1), "first retry after {d1:.3} s");
    assert!((0.38..1.0).contains(&d2), "backoff doubled: {d2:.3} s");
    stop_tx.send(()).unwrap();
    daemon.await.unwrap().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    let gaps: Vec<f64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "serial" && v["connected"] == true)
        .filter_map(|v| v["gap_s"].as_f64())
        .collect();
    assert_eq!(gaps.len(), 1, "{text}");
    assert!((0.5..1.5).contains(&gaps[0]), "gap {:.3} s", gaps[0]);
    let _ = std::fs::remove_dir_all(&dir);
}
