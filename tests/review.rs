//! `ganpd review` of SITL flight records: a whole flight, the same record cut short in the
//! middle of a line (a SIGKILL mid-write), and a flight with a fault.

use ganpd::config::Autopilot;
use ganpd::dwm::Interface;
use ganpd::scenario::Scenario;
use ganpd::sitl::faults;
use ganpd::sitl::run::{SitlOptions, SitlReport, run_sitl};
use std::path::PathBuf;

fn fly(tag: &str, fault: Option<&str>) -> (SitlReport, PathBuf) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("sitl/scenarios/corridor-60m.toml");
    let log_dir = std::env::temp_dir().join(format!("ganpd-review-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&log_dir);
    let r = run_sitl(&SitlOptions {
        scenario: Scenario::load(&path).unwrap(),
        scenario_path: Some(path),
        autopilot: Autopilot::Px4,
        speedup: 10.0,
        seed: 2,
        log_dir: log_dir.clone(),
        faults: fault
            .map(|f| faults::load(&root.join("sitl/faults").join(f)).unwrap())
            .unwrap_or_default(),
        status_line: false,
        interface: Interface::Shell,
        external_port: None,
    })
    .unwrap();
    (r, log_dir)
}

#[test]
fn reviews_a_whole_flight_a_cut_one_and_one_with_a_fault() {
    let (r, dir) = fly("whole", None);
    assert!(r.sim.metrics.completed, "{:?}", r.sim.reason);
    let log = PathBuf::from(&r.daemon.flight_log);
    let rev = ganpd::review::review(&log).unwrap();
    let s = &rev.summary;
    assert_eq!(s.anchors_dropped, r.sim.metrics.anchors_deployed);
    assert!(s.finished && s.bad_lines == 0 && s.restarts == 0);
    assert!(
        s.fixes > 1000 && (7.0..=10.5).contains(&s.uwb_rate_hz),
        "{} fixes at {:.1} Hz",
        s.fixes,
        s.uwb_rate_hz
    );
    assert_eq!(rev.html.matches("<svg").count(), 2, "map and PDoP chart");
    let first = r.sim.anchors.iter().find(|a| a.deployed).unwrap();
    assert!(rev.html.contains(&format!("<td>{}</td>", first.id)));
    let out = dir.join("review");
    ganpd::review::write(&rev, &out).unwrap();
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        js["anchors_dropped"].as_u64().unwrap() as usize,
        s.anchors_dropped
    );

    // The time series as CSV.
    let n = ganpd::review::export_csv(&log, &dir.join("csv")).unwrap();
    assert_eq!(n[0], s.fixes);
    let fixes = std::fs::read_to_string(dir.join("csv/fixes.csv")).unwrap();
    assert_eq!(fixes.lines().count(), s.fixes + 1);
    assert!(fixes.starts_with("t,x,y,sigma_x,sigma_y,pdop,anchors,rejected\n"));
    let plans = std::fs::read_to_string(dir.join("csv/plans.csv")).unwrap();
    assert_eq!(plans.lines().count(), s.planning_calls + 1);

    // Cut in the middle of a line.
    let text = std::fs::read(&log).unwrap();
    let cut = dir.join("cut.jsonl");
    std::fs::write(&cut, &text[..text.len() * 2 / 3 + 5]).unwrap();
    let c = ganpd::review::review(&cut).unwrap();
    assert!(c.summary.bad_lines <= 1);
    assert!(c.summary.fixes < s.fixes && c.summary.fixes > s.fixes / 2);
    assert!(!c.summary.finished);
    assert!(c.html.contains("mission not finished"));
    // Not a flight record at all.
    let junk = dir.join("junk.jsonl");
    std::fs::write(&junk, b"{\"kind\":\"fix\"}\nnot json\n").unwrap();
    let e = ganpd::review::review(&junk).unwrap_err();
    assert!(e.contains("junk.jsonl") && e.contains("start"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);

    // A fault: the UWB dropout shows as a failsafe and a gap in the fixes.
    let (r, dir) = fly("fault", Some("uwb-dropout.toml"));
    let f = ganpd::review::review(&PathBuf::from(&r.daemon.flight_log)).unwrap();
    assert!(
        f.summary.failsafes.iter().any(|x| x.contains("UwbLost")),
        "{:?}",
        f.summary.failsafes
    );
    assert!(
        f.summary.uwb_max_gap_s >= 2.5,
        "gap {:.2} s",
        f.summary.uwb_max_gap_s
    );
    let _ = std::fs::remove_dir_all(&dir);
}
