//! The soak run: the real `ganpd sitl` binary (bench profile) flies one long mission, about a
//! simulated hour at 10x, with faults drawn at random (seeded) from `sitl/faults/` at random
//! times, and is watched from outside through /proc once a simulated minute: resident memory
//! (VmRSS, VmHWM), threads and open file descriptors, and the size of the flight record (JSON
//! lines, MCAP, .tlog). At the end, the SITL report's setpoint gaps and the mission outcome.
//! Nothing may grow without bound: the memory slope over the second half of the run, the
//! descriptors and threads at the end against the start, and the record's bytes per minute.
//!
//! The mission: four surveyed anchors at the start, a 60 m x 20 m loop flown lap after lap
//! (the first lap deploys the anchors, the later ones fly on them), 26 laps for an hour.
//!
//! `cargo bench --bench soak`; GANPD_SOAK_MINUTES (default 60), GANPD_SOAK_SEED (default 1),
//! GANPD_SOAK_SPEEDUP (default 10). The process measured is the whole `ganpd sitl`: the
//! daemon and, beside it, the simulator, whose truth rows for the report grow with the flight
//! by design (about 0.2 MB per simulated minute); the slope is printed against that.

#[path = "../tests/common/procfs.rs"]
mod procfs;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng as StdRng;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The loop scenario, with enough laps for about `minutes` of flight at 2 m/s.
fn scenario(minutes: f64) -> (String, usize) {
    let lap = [[62.5, 2.5], [62.5, 22.5], [2.5, 22.5], [2.5, 2.5]];
    let lap_m = 2.0 * (60.0 + 20.0);
    // Corners, the deployment detours, the drops and the settling hovers cost time: 21 laps
    // took 48.7 simulated minutes (1.15 m/s on average against a 2 m/s cruise).
    let laps = ((minutes * 60.0 * 1.15) / lap_m).round().max(1.0) as usize;
    let mut wps = vec!["[2.5, 2.5]".to_string()];
    for _ in 0..laps {
        wps.extend(lap.iter().map(|p| format!("[{}, {}]", p[0], p[1])));
    }
    let toml = format!(
        r#"name = "soak-loop"
pdop_max = 1.5
range_max_m = 60.0
altitude_m = 1.5
spare_anchors = 20
speed_m_s = 2.0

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
waypoints = [{}]
"#,
        wps.join(", ")
    );
    (toml, laps)
}

/// Faults drawn from `sitl/faults/*.toml` (each file's faults, moved together to a random
/// time), one every `every_s` on average, none in the first two minutes or the last five.
fn faults(rng: &mut StdRng, minutes: f64, every_s: f64) -> (String, Vec<(f64, String)>) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("sitl/faults");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    let (t0, t1) = (120.0, minutes * 60.0 - 300.0);
    let n = ((t1 - t0) / every_s).floor().max(1.0) as usize;
    let mut out = Vec::new();
    let mut drawn = Vec::new();
    for k in 0..n {
        let f = files.choose(rng).unwrap();
        let text = std::fs::read_to_string(f).unwrap();
        let v: toml::Table = toml::from_str(&text).unwrap();
        let list = v["fault"].as_array().unwrap();
        let first = list
            .iter()
            .filter_map(|x| x["at_s"].as_float())
            .fold(f64::INFINITY, f64::min);
        // A slot of its own for each draw, jittered inside it.
        let at = t0 + (k as f64 + rng.random_range(0.1..0.6)) * every_s;
        let name = f.file_stem().unwrap().to_string_lossy().to_string();
        drawn.push((at, name));
        for x in list {
            let mut x = x.as_table().unwrap().clone();
            let shift = x["at_s"].as_float().unwrap() - first;
            x.insert("at_s".into(), toml::Value::Float(at + shift));
            out.push(x);
        }
    }
    let mut doc = toml::Table::new();
    doc.insert(
        "fault".into(),
        toml::Value::Array(out.into_iter().map(toml::Value::Table).collect()),
    );
    (toml::to_string(&doc).unwrap(), drawn)
}

fn size_of(dir: &Path, suffix: &str) -> u64 {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(Result::ok)
                .filter(|e| {
                    let n = e.file_name().to_string_lossy().to_string();
                    n.ends_with(suffix) && !n.ends_with(".truth.jsonl")
                })
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

#[derive(Clone, Copy)]
struct Sample {
    sim_min: f64,
    rss_kib: f64,
    hwm_kib: f64,
    threads: f64,
    fds: usize,
    jsonl: u64,
    mcap: u64,
    tlog: u64,
}

/// Least-squares slope of `y` against `x`.
fn slope(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    sxy / sxx
}

fn main() {
    let minutes: f64 = env_or("GANPD_SOAK_MINUTES", 60.0);
    let seed: u64 = env_or("GANPD_SOAK_SEED", 1);
    let speedup: f64 = env_or("GANPD_SOAK_SPEEDUP", 10.0);
    let mut rng = StdRng::seed_from_u64(seed);
    let dir = std::env::temp_dir().join(format!("ganpd-soak-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let (scen, laps) = scenario(minutes);
    std::fs::write(dir.join("soak-loop.toml"), scen).unwrap();
    let (fault_text, drawn) = faults(&mut rng, minutes, 240.0);
    std::fs::write(dir.join("faults.toml"), fault_text).unwrap();
    println!(
        "soak: {minutes} simulated minutes at {speedup}x, {laps} laps of 160 m, seed {seed}, {} faults:",
        drawn.len()
    );
    for (at, name) in &drawn {
        println!("  {:6.0} s  {name}", at);
    }
    let logs = dir.join("logs");
    let mut child = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["sitl", "--scenario"])
        .arg(dir.join("soak-loop.toml"))
        .arg("--faults")
        .arg(dir.join("faults.toml"))
        .args([
            "--seed",
            &seed.to_string(),
            "--speedup",
            &speedup.to_string(),
        ])
        // A battery for the whole run (the simulated one lasts an hour, and the daemon lands
        // at 20 %): the soak is about the daemon, not the battery.
        .args([
            "--endurance",
            &(minutes * 60.0 * 3.0).max(3600.0).to_string(),
        ])
        .arg("--log-dir")
        .arg(&logs)
        .arg("--json")
        .arg(dir.join("report.json"))
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("stderr")).unwrap())
        .spawn()
        .unwrap();
    let pid = child.id();
    let t0 = Instant::now();
    let minute = Duration::from_secs_f64(60.0 / speedup);
    let mut samples: Vec<Sample> = Vec::new();
    let status = loop {
        std::thread::sleep(Duration::from_millis(100));
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        let due = minute * samples.len() as u32 + minute / 2;
        if t0.elapsed() < due {
            continue;
        }
        let (Some(rss), Some(hwm), Some(th), Some(fds)) = (
            procfs::status(pid, "VmRSS:"),
            procfs::status(pid, "VmHWM:"),
            procfs::status(pid, "Threads:"),
            procfs::open_fds(pid),
        ) else {
            continue;
        };
        samples.push(Sample {
            sim_min: t0.elapsed().as_secs_f64() * speedup / 60.0,
            rss_kib: rss,
            hwm_kib: hwm,
            threads: th,
            fds,
            jsonl: size_of(&logs, ".jsonl"),
            mcap: size_of(&logs, ".mcap"),
            tlog: size_of(&logs, ".tlog"),
        });
    };
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "ganpd sitl exited {status} after {wall:.0} s ({:.1} simulated minutes)",
        wall * speedup / 60.0
    );
    if samples.len() < 4 {
        println!("too few samples ({}): see {}", samples.len(), dir.display());
        std::process::exit(1);
    }
    println!(
        "\n| sim min | VmRSS MiB | VmHWM MiB | threads | fds | JSON lines MB | MCAP MB | .tlog MB |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let mib = |k: f64| k / 1024.0;
    let mb = |b: u64| b as f64 / 1e6;
    let step = (samples.len() / 12).max(1);
    for (k, s) in samples.iter().enumerate() {
        if k % step == 0 || k + 1 == samples.len() {
            println!(
                "| {:.0} | {:.1} | {:.1} | {} | {} | {:.1} | {:.1} | {:.1} |",
                s.sim_min,
                mib(s.rss_kib),
                mib(s.hwm_kib),
                s.threads,
                s.fds,
                mb(s.jsonl),
                mb(s.mcap),
                mb(s.tlog)
            );
        }
    }
    let (first, last) = (samples[1], *samples.last().unwrap());
    let half = &samples[samples.len() / 2..];
    let x: Vec<f64> = half.iter().map(|s| s.sim_min).collect();
    let rss: Vec<f64> = half.iter().map(|s| mib(s.rss_kib)).collect();
    let per_min = |f: fn(&Sample) -> u64| -> (f64, f64) {
        let rates: Vec<f64> = samples[1..]
            .windows(2)
            .map(|w| (f(&w[1]) - f(&w[0])) as f64 / 1e6 / (w[1].sim_min - w[0].sim_min))
            .collect();
        (
            rates.iter().copied().fold(f64::INFINITY, f64::min),
            rates.iter().copied().fold(0.0, f64::max),
        )
    };
    let (jl, jh) = per_min(|s| s.jsonl);
    let (ml, mh) = per_min(|s| s.mcap);
    let (tl, th) = per_min(|s| s.tlog);
    println!(
        "\nVmRSS slope over the second half: {:.3} MiB per simulated minute ({:.1} MiB per hour); VmHWM {:.1} MiB at the end",
        slope(&x, &rss),
        slope(&x, &rss) * 60.0,
        mib(last.hwm_kib)
    );
    println!(
        "threads {} -> {}, open fds {} -> {} (minute {:.0} -> {:.0})",
        first.threads, last.threads, first.fds, last.fds, first.sim_min, last.sim_min
    );
    println!(
        "record per simulated minute: JSON lines {jl:.2}-{jh:.2} MB, MCAP {ml:.2}-{mh:.2} MB, .tlog {tl:.2}-{th:.2} MB"
    );
    match std::fs::read_to_string(dir.join("report.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
    {
        Some(r) => {
            let d = &r["daemon"];
            println!(
                "report: completed {}, anchors deployed {}, setpoint longest gap {:.3} s at {:.0} s, daemon starts {}",
                r["metrics"]["completed"],
                r["metrics"]["anchors_deployed"],
                d["setpoint_max_gap_s"].as_f64().unwrap_or(f64::NAN),
                d["setpoint_max_gap_at_s"].as_f64().unwrap_or(f64::NAN),
                d["starts"]
            );
        }
        None => println!("no report: see {}", dir.join("stderr").display()),
    }
    println!("logs kept in {}", dir.display());
}
