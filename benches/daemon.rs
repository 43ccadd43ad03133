//! The daemon's real-time figures, from the outside: the real `ganpd run` binary (bench
//! profile) with its serial port on a pty and MAVLink on loopback UDP, against the scripted
//! DWM1001 + PX4 peer of the end-to-end test, flying the test corridor with `lec` at 10 Hz.
//!
//! - latency from the moment a `lec` line's last byte is written to the pty to the moment its
//!   VISION_POSITION_ESTIMATE arrives at the peer (includes the pty and loopback hops, so it
//!   bounds the daemon's own latency from above); target p99 < 2 ms;
//! - CPU (utime + stime from /proc over the window) and resident memory (VmRSS, VmHWM);
//!   targets < 3 % of one core and < 30 MiB.
//!
//! `cargo bench --bench daemon` (window: GANPD_BENCH_SECS, default 60 s). Prints the figures.

#[path = "../tests/common/peer.rs"]
mod peer;
#[path = "../tests/common/procfs.rs"]
mod procfs;

use peer::*;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn proc_cpu_s(pid: u32) -> f64 {
    procfs::cpu_s(pid)
}

fn proc_mem_kib(pid: u32, key: &str) -> f64 {
    procfs::status(pid, key).unwrap()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let k = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[k]
}

fn main() {
    // `cargo bench` passes --bench; nothing else is accepted.
    let secs: u64 = std::env::var("GANPD_BENCH_SECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(60);
    let dir = std::env::temp_dir().join(format!("ganpd-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (master, slave, slave_path) = open_pty();
    let vehicle = vehicle_at_start();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let peer = start_autopilot(vehicle.clone(), seen.clone());
    start_dwm(master, vehicle.clone(), peer.stop.clone());
    let cfg = write_config(&dir, &slave_path, peer.port);
    // GANPD_BENCH_SECS must not reach the daemon's config layer.
    let daemon = {
        let log = std::fs::File::create(dir.join("daemon.log")).unwrap();
        std::process::Command::new(env!("CARGO_BIN_EXE_ganpd"))
            .args(["run", "--config"])
            .arg(&cfg)
            .current_dir(&dir)
            .env_remove("GANPD_BENCH_SECS")
            .stdout(std::process::Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap()
    };
    let pid = daemon.id();
    wait_for("flying", 30, || {
        let v = peer.vehicle.lock().unwrap();
        v.armed && v.pos[2] > 1.2
    });
    // An idle probe thread that sleeps 1 ms at a time: a wake more than 20 ms late is a pause
    // of the machine (this one stops for 100-220 ms every few seconds, whatever runs on it).
    let pauses: Arc<Mutex<Vec<(Instant, Instant)>>> = Arc::default();
    let probe_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let probe = {
        let (pauses, stop) = (pauses.clone(), probe_stop.clone());
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let t = Instant::now();
                std::thread::sleep(Duration::from_millis(1));
                if t.elapsed() > Duration::from_millis(20) {
                    pauses.lock().unwrap().push((t, Instant::now()));
                }
            }
        })
    };
    // Warm-up done: measure.
    let (cpu0, t0) = (proc_cpu_s(pid), Instant::now());
    let (l0, v0) = {
        (
            peer.vehicle.lock().unwrap().lines_at.len(),
            seen.lock().unwrap().vision_at.len(),
        )
    };
    std::thread::sleep(Duration::from_secs(secs));
    let cpu = proc_cpu_s(pid) - cpu0;
    let wall = t0.elapsed().as_secs_f64();
    let rss = proc_mem_kib(pid, "VmRSS:");
    let hwm = proc_mem_kib(pid, "VmHWM:");
    let lines: Vec<Instant> = peer.vehicle.lock().unwrap().lines_at[l0..].to_vec();
    let visions: Vec<Instant> = seen.lock().unwrap().vision_at[v0..].to_vec();
    probe_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    probe.join().unwrap();
    let pauses = pauses.lock().unwrap().clone();
    stop_daemon(daemon);
    *peer.stop.lock().unwrap() = true;
    drop(slave);
    // Each vision message answers the latest line written before it (lines are 100 ms
    // apart, far more than the latency).
    let pairs: Vec<(Instant, Instant)> = visions
        .iter()
        .filter_map(|v| {
            let k = lines.partition_point(|l| l <= v);
            (k > 0).then(|| (lines[k - 1], *v))
        })
        .collect();
    let ms = |(a, b): &(Instant, Instant)| b.duration_since(*a).as_secs_f64() * 1e3;
    let mut lat: Vec<f64> = pairs.iter().map(ms).collect();
    lat.sort_by(f64::total_cmp);
    let overlaps = |(a, b): &(Instant, Instant)| pauses.iter().any(|(x, y)| a < y && b > x);
    let mut calm: Vec<f64> = pairs.iter().filter(|p| !overlaps(p)).map(ms).collect();
    calm.sort_by(f64::total_cmp);
    let mission = std::fs::read_to_string(dir.join("state/state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .map(|s| s["dropped"].as_array().map_or(0, |a| a.len()))
        .unwrap_or(0);
    println!(
        "daemon bench over {wall:.1} s of flight ({} lec lines, {} vision messages, {mission} anchors dropped)",
        lines.len(),
        visions.len()
    );
    if lat.is_empty() {
        println!("  no vision message matched a line");
    } else {
        println!(
            "  serial last byte -> VISION_POSITION_ESTIMATE at the peer: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms (target p99 < 2 ms)",
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
            lat[lat.len() - 1]
        );
        let longest = pauses
            .iter()
            .map(|(a, b)| b.duration_since(*a).as_secs_f64() * 1e3)
            .fold(0.0, f64::max);
        println!(
            "  machine pauses seen by an idle probe thread: {} (longest {longest:.0} ms); {} of {} samples overlap one",
            pauses.len(),
            lat.len() - calm.len(),
            lat.len()
        );
        if !calm.is_empty() {
            println!(
                "  the same outside those pauses: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
                percentile(&calm, 0.5),
                percentile(&calm, 0.99),
                calm[calm.len() - 1]
            );
        }
    }
    println!(
        "  CPU {:.2} % of one core (target < 3 %), VmRSS {:.1} MiB, VmHWM {:.1} MiB (target < 30 MiB)",
        100.0 * cpu / wall,
        rss / 1024.0,
        hwm / 1024.0
    );
    let _ = std::fs::remove_dir_all(&dir);
}
