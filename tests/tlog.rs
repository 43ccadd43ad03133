//! Every flight writes a MAVLink .tlog of the traffic both ways. A SITL flight's .tlog is read
//! back two ways: record by record (8-byte big-endian Unix microseconds, then exactly one
//! frame), and by rust-mavlink's own reader (an implementation independent of ours, which
//! skips the timestamps as QGroundControl and MAVProxy do). A copy cut in the middle of a
//! record (a SIGKILL mid-write) still yields every complete record.

use ganpd::mission::scenario::Scenario;
use ganpd::sitl::run::{SitlOptions, run_sitl};
use mavlink::dialects::common::MavMessage;
use mavlink::{MavlinkReader, Message};

mod common;

/// (timestamp, frame) records, and the byte count left over (a cut record).
fn records(bytes: &[u8]) -> (Vec<(u64, Vec<u8>)>, usize) {
    let mut out = Vec::new();
    let mut k = 0;
    while k + 8 + 2 <= bytes.len() {
        let ts = u64::from_be_bytes(bytes[k..k + 8].try_into().unwrap());
        let f = &bytes[k + 8..];
        let len = match f[0] {
            0xFD => 12 + f[1] as usize + if f[2] & 1 != 0 { 13 } else { 0 },
            0xFE => 8 + f[1] as usize,
            b => panic!("byte {:#x} at offset {} does not start a frame", b, k + 8),
        };
        if f.len() < len {
            break;
        }
        out.push((ts, f[..len].to_vec()));
        k += 8 + len;
    }
    (out, bytes.len() - k)
}

/// Simulated seconds per wall second.
const SPEEDUP: f64 = 10.0;

#[test]
fn a_sitl_flight_leaves_a_tlog_that_independent_readers_parse() {
    let path = std::path::PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/sitl/scenarios/corridor-60m.toml"
    ));
    let s = Scenario::load(&path).unwrap();
    let log_dir = std::env::temp_dir().join(format!("ganpd-tlog-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&log_dir);
    let r = run_sitl(&SitlOptions {
        speedup: SPEEDUP,
        seed: 3,
        ..SitlOptions::new(s, Some(path.clone()), log_dir.clone())
    })
    .unwrap();
    assert!(r.sim.metrics.completed, "{:?}", r.sim.reason);
    let tlog = std::path::PathBuf::from(&r.daemon.flight_log).with_extension("tlog");
    let bytes = std::fs::read(&tlog).unwrap();

    // Record by record.
    let (recs, rest) = records(&bytes);
    assert_eq!(rest, 0, "a partial record at the end of a closed log");
    assert!(
        recs.windows(2).all(|w| w[0].0 <= w[1].0),
        "timestamps go back"
    );
    let now_us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64;
    assert!(recs[0].0 > now_us - 3_600_000_000 && recs.last().unwrap().0 <= now_us);
    let span_s = (recs.last().unwrap().0 - recs[0].0) as f64 / 1e6;

    // rust-mavlink's reader over the whole file. It finds frames by their magic byte, so a
    // timestamp ending in 0xFE (MAVLink 1's magic) before the 0xFD of its frame reads as a
    // v1 frame of 253 bytes; mid-file the CRC fails and it resyncs, but in the last 261 bytes
    // it hits the end of the data and stops (a CI run lost the last 5 of 12263 records so).
    // Zeros after the log let it fail the CRC and resync there too, as it would mid-file.
    let mut padded = bytes.clone();
    padded.extend(std::iter::repeat_n(0u8, 300));
    let mut rd = MavlinkReader::new(std::io::Cursor::new(padded));
    let (mut ours, mut theirs, mut setpoints, mut vision, mut n) = (0, 0, 0, 0, 0);
    while let Ok((h, m)) = rd.read_any_message::<MavMessage>() {
        n += 1;
        match (&m, h.component_id) {
            (MavMessage::HEARTBEAT(_), 191) => ours += 1,
            (MavMessage::HEARTBEAT(_), 1) => theirs += 1,
            (MavMessage::SET_POSITION_TARGET_LOCAL_NED(_), 191) => setpoints += 1,
            (MavMessage::VISION_POSITION_ESTIMATE(_), 191) => vision += 1,
            _ => {}
        }
        let _ = m.message_id();
    }
    assert_eq!(n, recs.len(), "rust-mavlink and the record walk disagree");
    // The log spans the mission in wall time; the daemon's clock runs SPEEDUP times faster
    // except while the machine paused (src/clock.rs).
    let sim_s = (span_s - r.daemon.paused_wall_s) * SPEEDUP;
    assert!(
        ours as f64 >= 0.8 * sim_s && theirs as f64 >= 0.8 * sim_s,
        "{ours} / {theirs} heartbeats over {sim_s:.0} s"
    );
    assert!(
        setpoints as f64 >= 0.8 * 20.0 * (sim_s - 10.0),
        "{setpoints} setpoints"
    );
    assert!(vision > 100, "{vision} vision messages");

    // Cut mid-record: every complete record is still there.
    let cut = &bytes[..bytes.len() - 7];
    let (recs2, rest2) = records(cut);
    assert_eq!(recs2.len(), recs.len() - 1);
    assert!(rest2 > 0);
    eprintln!(
        "tlog: {} records over {span_s:.1} s wall ({sim_s:.0} s simulated): {ours} + {theirs} heartbeats, {setpoints} setpoints, {vision} vision",
        recs.len()
    );
    // The flight record as MCAP, read by the Python `mcap` package (the reference reader,
    // installed under target/ when missing): one message per JSON line, per kind, and the
    // Foxglove well-known messages derived from them, on their topics with their schemas.
    let mcap = std::path::PathBuf::from(&r.daemon.flight_log).with_extension("mcap");
    let counts = python_mcap_counts(&mcap);
    let jsonl = std::fs::read_to_string(&r.daemon.flight_log).unwrap();
    let mut want = std::collections::BTreeMap::new();
    let mut add = |topic: String, schema: &str| {
        let e = want.entry(topic).or_insert((0u64, schema.to_string()));
        e.0 += 1;
    };
    for l in jsonl.lines() {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        let kind = v["kind"].as_str().unwrap();
        add(format!("/ganpd/{kind}"), &format!("ganpd.{kind}"));
        match kind {
            "fix" => add("/pose".into(), "foxglove.PoseInFrame"),
            "setpoint" => add("/setpoint".into(), "foxglove.PoseInFrame"),
            "anchors" => add("/anchors".into(), "foxglove.SceneUpdate"),
            "start" => {
                add("/path".into(), "foxglove.PosesInFrame");
                add("/log".into(), "foxglove.Log");
            }
            "mission" | "failsafe" | "link" => add("/log".into(), "foxglove.Log"),
            _ => {}
        }
    }
    assert_eq!(
        counts, want,
        "MCAP topics differ from the JSON-lines records"
    );
    assert!(want["/anchors"].0 >= 2 && want["/setpoint"].0 > 1000);
    let _ = std::fs::remove_dir_all(&log_dir);
}

/// Per topic: messages and schema name, as the Python reader sees them. The reader also checks
/// the fields Foxglove's panels read on its well-known messages.
fn python_mcap_counts(path: &std::path::Path) -> std::collections::BTreeMap<String, (u64, String)> {
    let script = r#"
import sys, json
from mcap.reader import make_reader
c = {}
def stamp(m):
    t = m["timestamp"]
    assert isinstance(t["sec"], int) and 0 <= t["nsec"] < 10**9, t
def pose(p):
    for k in "xyz":
        assert isinstance(p["position"][k], (int, float)), p
    assert p["orientation"]["w"] == 1.0, p
with open(sys.argv[1], 'rb') as f:
    for s, ch, m in make_reader(f).iter_messages():
        d = json.loads(m.data)
        assert s.encoding == "jsonschema" and ch.message_encoding == "json"
        json.loads(s.data)
        if s.name == "foxglove.PoseInFrame":
            stamp(d); assert d["frame_id"] == "map"; pose(d["pose"])
        elif s.name == "foxglove.PosesInFrame":
            stamp(d); [pose(p) for p in d["poses"]]; assert len(d["poses"]) > 10
        elif s.name == "foxglove.SceneUpdate":
            for e in d["entities"]:
                stamp(e); assert e["id"].startswith("anchor-"); pose(e["spheres"][0]["pose"])
                assert e["texts"][0]["text"]
        elif s.name == "foxglove.Log":
            stamp(d); assert d["level"] in (1, 2, 3, 4, 5) and d["message"]
        n = c.setdefault(ch.topic, [0, s.name])
        n[0] += 1
print(json.dumps(c))
"#;
    serde_json::from_value(common::pydeps::run_reader(script, path)).unwrap()
}
