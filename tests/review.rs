//! `ganpd review` of SITL flight records: a whole flight, the same record cut short in the
//! middle of a line (a SIGKILL mid-write), and a flight with a fault.

use ganpd::mission::scenario::Scenario;
use ganpd::sitl::faults;
use ganpd::sitl::run::{SitlOptions, SitlReport, run_sitl};
use std::path::PathBuf;

fn fly(tag: &str, fault: Option<&str>) -> (SitlReport, PathBuf) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let path = root.join("sitl/scenarios/corridor-60m.toml");
    let log_dir = std::env::temp_dir().join(format!("ganpd-review-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&log_dir);
    let r = run_sitl(&SitlOptions {
        seed: 2,
        faults: fault
            .map(|f| faults::load(&root.join("sitl/faults").join(f)).unwrap())
            .unwrap_or_default(),
        ..SitlOptions::new(Scenario::load(&path).unwrap(), Some(path), log_dir.clone())
    })
    .unwrap();
    (r, log_dir)
}

#[test]
fn reviews_a_whole_flight_a_cut_one_and_one_with_a_fault() {
    let (r, dir) = fly("whole", None);
    assert!(r.sim.metrics.completed, "{:?}", r.sim.reason);
    let log = PathBuf::from(&r.daemon.flight_log);
    let rev = ganpd::tools::review::review(&log).unwrap();
    let s = &rev.summary;
    assert_eq!(s.anchors_dropped, r.sim.metrics.anchors_deployed);
    assert!(s.finished && s.bad_lines == 0 && s.restarts == 0);
    assert!(
        s.fixes > 1000 && (7.0..=10.5).contains(&s.uwb_rate_hz),
        "{} fixes at {:.1} Hz",
        s.fixes,
        s.uwb_rate_hz
    );
    assert_eq!(
        rev.html.matches("<svg").count(),
        4,
        "map, PDoP chart, the dropped anchors over time, link-health chart"
    );
    // One panel per dropped anchor, each with its error against the truth: the joint
    // estimator's tracks from the record's `anchors` rows.
    assert_eq!(
        rev.html.matches(", err ").count(),
        r.sim.metrics.anchors_deployed,
        "a panel with the truth per dropped anchor"
    );
    // The SITL truth beside the log is in the review: time above p^m from the truth, which
    // the SITL report judged independently.
    let t = s.truth.as_ref().expect("the SITL truth sidecar was read");
    assert_eq!(s.time_above_limit_source, "truth");
    assert!(
        (t.max_pdop - r.sim.metrics.max_pdop).abs() < 1e-6,
        "{} vs {}",
        t.max_pdop,
        r.sim.metrics.max_pdop
    );
    assert_eq!(s.time_above_limit_s == 0.0, r.sim.metrics.violations == 0);
    assert!(
        t.position_error_rms_m > 0.0 && t.position_error_rms_m < 3.0,
        "{}",
        t.position_error_rms_m
    );
    // The map error from the record's last `anchors` rows is the SITL report's, which reads
    // the state file: the same map.
    assert!(
        (t.anchor_error_rms_m - r.sim.metrics.anchor_error_rms_m).abs() < 1e-3,
        "review {} vs SITL {}",
        t.anchor_error_rms_m,
        r.sim.metrics.anchor_error_rms_m
    );
    assert_eq!(
        s.offsets_corrected, r.sim.metrics.anchors_deployed,
        "every anchor jointly estimated"
    );
    assert!(rev.html.contains("flown (true)") && rev.html.contains("truth (best 4, SITL)"));
    // Setpoints and the planner's results are in the record: one setpoint per 50 ms of
    // flight, and as many drop sites planned as anchors dropped or more (a plan can be
    // superseded).
    assert!(
        s.setpoints as f64 > 15.0 * (s.duration_s - 20.0),
        "{} setpoints over {:.0} s",
        s.setpoints,
        s.duration_s
    );
    assert!(s.setpoint_max_gap_s < 1.0, "{}", s.setpoint_max_gap_s);
    let text = std::fs::read_to_string(&log).unwrap();
    let recs: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let requests = recs.iter().filter(|r| r["kind"] == "plan_request").count();
    let results: Vec<_> = recs.iter().filter(|r| r["kind"] == "plan_result").collect();
    assert_eq!(requests, results.len());
    let sites: usize = results
        .iter()
        .map(|r| r["sites"].as_array().unwrap().len())
        .sum();
    assert!(sites >= s.anchors_dropped, "{sites} sites planned");
    assert!(
        results
            .iter()
            .any(|r| r["stats"]["evaluations"].as_u64().unwrap_or(0) > 0)
    );
    // Every planning call of the flight replays from its record to the flown outcome and
    // sites, bit for bit (`ganpd replan`).
    let calls = ganpd::tools::replan::read(&log).unwrap();
    assert_eq!(calls.len(), requests);
    for c in &calls {
        let again = ganpd::tools::replan::replay(c, &Default::default());
        assert_eq!(again.same, Some(true), "plan {}: {:?}", c.id, again.outcome);
    }
    let last_map = recs.iter().rfind(|r| r["kind"] == "anchors").unwrap();
    assert_eq!(
        last_map["anchors"].as_array().unwrap().len(),
        4 + s.anchors_dropped + 1,
        "the corridor's 4 surveyed anchors, every drop, and the drone's own tag (it became an anchor on landing)"
    );
    let first = r.sim.anchors.iter().find(|a| a.deployed).unwrap();
    assert!(rev.html.contains(&format!("<td>{}</td>", first.id)));
    assert!(rev.html.contains("<h2>Link health</h2>") && rev.html.contains("setpoints sent"));
    let out = dir.join("review");
    ganpd::tools::review::write(&rev, &out).unwrap();
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(
        js["anchors_dropped"].as_u64().unwrap() as usize,
        s.anchors_dropped
    );

    // The time series as CSV.
    let n = ganpd::tools::review::export_csv(&log, &dir.join("csv")).unwrap();
    assert_eq!(n[0], s.fixes);
    let fixes = std::fs::read_to_string(dir.join("csv/fixes.csv")).unwrap();
    assert_eq!(fixes.lines().count(), s.fixes + 1);
    assert!(fixes.starts_with("t,x,y,sigma_x,sigma_y,cov_xy,pdop,map_pdop,anchors,rejected\n"));
    let plans = std::fs::read_to_string(dir.join("csv/plans.csv")).unwrap();
    assert_eq!(plans.lines().count(), s.planning_calls + 1);

    // Cut in the middle of a line.
    let text = std::fs::read(&log).unwrap();
    let cut = dir.join("cut.jsonl");
    std::fs::write(&cut, &text[..text.len() * 2 / 3 + 5]).unwrap();
    let c = ganpd::tools::review::review(&cut).unwrap();
    assert!(c.summary.bad_lines <= 1);
    assert!(c.summary.fixes < s.fixes && c.summary.fixes > s.fixes / 2);
    assert!(!c.summary.finished);
    assert!(c.html.contains("mission not finished"));
    // No truth beside the copy: time above p^m is the anchor map's, as for a real flight.
    assert!(c.summary.truth.is_none());
    assert_eq!(c.summary.time_above_limit_source, "map");
    assert!(!c.html.contains("flown (true)"));
    // Not a flight record at all.
    let junk = dir.join("junk.jsonl");
    std::fs::write(&junk, b"{\"kind\":\"fix\"}\nnot json\n").unwrap();
    let e = ganpd::tools::review::review(&junk).unwrap_err();
    assert!(e.contains("junk.jsonl") && e.contains("start"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);

    // A fault: the UWB dropout shows as a failsafe and a gap in the fixes.
    let (r, dir) = fly("fault", Some("uwb-dropout.toml"));
    let f = ganpd::tools::review::review(&PathBuf::from(&r.daemon.flight_log)).unwrap();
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
