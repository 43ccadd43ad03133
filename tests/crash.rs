//! Crash safety of the flight log: a real `ganpd sitl` process is SIGKILLed mid-mission. At
//! most the last second is lost (judged on the wall-clock stamps of the .tlog records and the
//! MCAP messages, which the same writer thread flushes with the JSON lines every loop turn),
//! and the JSON-lines record still reviews; the state file is whole and holds every release.

use ganpd::daemon::state::{self, Loaded};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

mod common;

fn unix_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// The flight-log files in `dir` ending in `suffix` (not the SITL truth); none if no `dir`.
fn flight_files(dir: &Path, suffix: &str) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    rd.filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy().to_string();
            n.starts_with("flight-") && n.ends_with(suffix) && !n.ends_with(".truth.jsonl")
        })
        .collect()
}

fn only_file(dir: &Path, suffix: &str) -> PathBuf {
    let v = flight_files(dir, suffix);
    assert_eq!(v.len(), 1, "{suffix} files in {}: {v:?}", dir.display());
    v[0].clone()
}

/// Unix seconds of the last complete .tlog record.
fn tlog_last(bytes: &[u8]) -> f64 {
    let (mut k, mut last) = (0usize, 0u64);
    while k + 10 <= bytes.len() {
        let f = &bytes[k + 8..];
        let len = match f[0] {
            0xFD => 12 + f[1] as usize + if f[2] & 1 != 0 { 13 } else { 0 },
            0xFE => 8 + f[1] as usize,
            b => panic!("byte {b:#x} at offset {} does not start a frame", k + 8),
        };
        if f.len() < len {
            break;
        }
        last = u64::from_be_bytes(bytes[k..k + 8].try_into().unwrap());
        k += 8 + len;
    }
    last as f64 / 1e6
}

/// (t, id, drop number if it has one) of each mission event `event` in the flight's JSON
/// lines so far.
fn mission_events(dir: &Path, event: &str) -> Vec<(f64, String, usize)> {
    let Some(p) = flight_files(dir, ".jsonl").into_iter().next() else {
        return vec![];
    };
    std::fs::read_to_string(p)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "mission" && v["event"]["event"] == event)
        .map(|v| {
            let e = &v["event"];
            (
                e["t"].as_f64().unwrap_or(0.0),
                e["id"].as_str().unwrap_or("").to_string(),
                e["drop"].as_u64().unwrap_or(0) as usize,
            )
        })
        .collect()
}

#[test]
fn a_sigkilled_flight_loses_at_most_a_second_and_still_reviews() {
    let dir = std::env::temp_dir().join(format!("ganpd-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut child = Command::new(env!("CARGO_BIN_EXE_ganpd"))
        .args(["sitl", "--speedup", "10", "--log-dir"])
        .arg(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Mid-mission: once the record holds 300 fixes (about 30 s of mission).
    let t0 = Instant::now();
    let fixes = loop {
        std::thread::sleep(Duration::from_millis(100));
        let n = flight_files(&dir, ".jsonl")
            .into_iter()
            .next()
            .and_then(|p| std::fs::File::open(p).ok())
            .map_or(0, |f| {
                std::io::BufReader::new(f)
                    .lines()
                    .map_while(Result::ok)
                    .filter(|l| l.contains("\"kind\":\"fix\""))
                    .count()
            });
        if n >= 300 && !mission_events(&dir, "dropped").is_empty() {
            break n;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "no 300 fixes and a drop after 90 s"
        );
    };
    std::thread::sleep(Duration::from_millis(700));
    let killed_at = unix_s();
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    // The .tlog: its last complete record is from the last second.
    let tlog = std::fs::read(only_file(&dir, ".tlog")).unwrap();
    let last = tlog_last(&tlog);
    assert!(
        killed_at - last < 1.0 && last <= killed_at + 0.01,
        "last .tlog record {:.3} s before the kill",
        killed_at - last
    );
    // The MCAP (no footer: killed) read by the reference reader's streaming reader up to the
    // cut: thousands of messages, the last from the last second.
    let script = r#"
import sys, json
from mcap.stream_reader import StreamReader
from mcap.records import Message, Channel
topics, n, g, last, tail = {}, 0, 0, 0, "complete"
try:
    with open(sys.argv[1], "rb") as f:
        for r in StreamReader(f).records:
            if isinstance(r, Channel):
                topics[r.id] = r.topic
            elif isinstance(r, Message):
                n += 1
                last = max(last, r.log_time)
                if topics[r.channel_id].startswith("/ganpd/"):
                    g += 1
except Exception as e:
    tail = type(e).__name__
print(json.dumps({"messages": n, "last_s": last / 1e9, "ganpd": g, "tail": tail}))
"#;
    let m = common::pydeps::run_reader(script, &only_file(&dir, ".mcap"));
    let last_mcap = m["last_s"].as_f64().unwrap();
    assert!(
        killed_at - last_mcap < 1.0,
        "last MCAP message {:.3} s before the kill",
        killed_at - last_mcap
    );
    assert!(m["messages"].as_u64().unwrap() > 1000, "{m}");

    // The JSON lines: the same records as the MCAP's /ganpd/* channels, give or take what one
    // loop turn writes (the kill can fall between the two writes), and it reviews.
    let log = only_file(&dir, ".jsonl");
    let text = std::fs::read_to_string(&log).unwrap();
    let complete = text.matches('\n').count() as i64;
    let in_mcap = m["ganpd"].as_i64().unwrap();
    assert!(
        (complete - in_mcap).abs() <= 8,
        "{complete} JSON lines vs {in_mcap} MCAP records"
    );
    // The state file: whole (the last renamed snapshot; a `.tmp` the kill may have left is
    // not it), of this mission, and holding every anchor the record says was released up to
    // a second before the kill, and none it does not.
    let state_file = dir.join("state/state.json");
    let Loaded::State(snap) = state::load(&state_file).unwrap() else {
        panic!("{} did not load after the SIGKILL", state_file.display())
    };
    let start: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert!(
        start["scenario_toml"]
            .as_str()
            .unwrap()
            .contains(&format!("name = \"{}\"", snap.scenario)),
        "state of mission {}",
        snap.scenario
    );
    let last_t = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["t"].as_f64())
        .fold(0.0, f64::max);
    let released = mission_events(&dir, "dropped");
    let bound = mission_events(&dir, "anchor_bound");
    let in_state: Vec<String> = snap
        .dropped
        .iter()
        .map(|d| d.id.clone())
        .chain(
            snap.progress
                .unsettled
                .iter()
                .map(|p| format!("{:04X}", p.label)),
        )
        .collect();
    // Release k (from 1) is drop k; once bound it is in the map under its module's address,
    // until then under its label.
    for (k, (t, label, _)) in released.iter().enumerate() {
        let addr = bound.iter().find(|b| b.2 == k + 1).map(|b| &b.1);
        let held = in_state.contains(label) || addr.is_some_and(|a| in_state.contains(a));
        if *t < last_t - 1.0 {
            assert!(
                held,
                "release {label} ({addr:?}) at {t:.1} s not in {in_state:?}"
            );
        }
    }
    for id in &in_state {
        assert!(
            released.iter().chain(&bound).any(|r| &r.1 == id),
            "{id} in the state file was never released"
        );
    }
    assert!(!in_state.is_empty());
    let rev = ganpd::tools::review::review(&log).unwrap();
    let s = &rev.summary;
    assert!(!s.finished && s.bad_lines <= 1, "{s:?}");
    assert!(s.fixes >= fixes, "{} fixes reviewed, {fixes} seen", s.fixes);
    assert!(rev.html.contains("mission not finished"));
    eprintln!(
        "state file after the kill: {} anchors of {} releases",
        in_state.len(),
        released.len()
    );
    eprintln!(
        "killed after {fixes} fixes: .tlog last {:.3} s before the kill, MCAP {:.3} s ({} messages, tail: {}), {complete} JSON lines",
        killed_at - last,
        killed_at - last_mcap,
        m["messages"],
        m["tail"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
