//! The `ganpd` binary end to end: flags in, files and exit codes out.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;

fn ganpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ganpd"))
}

/// Run `ganpd` with `args`; on success return its stdout, else panic with its stderr.
fn ok(args: &[&std::ffi::OsStr]) -> String {
    let out = ganpd().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Run `ganpd` with `args`; it must fail: return its stderr.
fn fails(args: &[&std::ffi::OsStr]) -> String {
    let out = ganpd().args(args).output().unwrap();
    assert!(
        !out.status.success(),
        "succeeded: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn read_json(path: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn os(s: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(s)
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ganpd-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn montecarlo_writes_the_json_contract() {
    let json = tmp("mc.json");
    let stdout = ok(&[
        os("montecarlo"),
        os("--trials"),
        os("20000"),
        os("--deployments"),
        os("20"),
        os("--seed"),
        os("5"),
        os("--json"),
        json.as_ref(),
    ]);
    assert!(
        stdout.contains("(a) drop error as zero-mean noise"),
        "{stdout}"
    );
    let v = read_json(&json);
    assert_eq!(v["trials"], 20000);
    assert_eq!(v["seed"], 5);
    for key in [
        "bias_uncorrected_m",
        "bias_corrected_lm_m",
        "bias_corrected_ls_m",
    ] {
        let b = v[key].as_array().unwrap_or_else(|| panic!("{key} missing"));
        assert_eq!(b.len(), 2);
        assert!(b.iter().all(|x| x.as_f64().unwrap() >= 0.0));
    }
    for key in ["lm_rmse_m", "ls_rmse_m", "lm_over_ls_time"] {
        assert!(v[key].as_f64().unwrap() > 0.0, "{key}");
    }
    // Same seed, same figures.
    let json2 = tmp("mc2.json");
    let out = ganpd()
        .args([
            "montecarlo",
            "--trials",
            "20000",
            "--deployments",
            "20",
            "--seed",
            "5",
            "--json",
        ])
        .arg(&json2)
        .output()
        .unwrap();
    assert!(out.status.success());
    let w = read_json(&json2);
    assert_eq!(v["bias_uncorrected_m"], w["bias_uncorrected_m"]);
    assert_eq!(v["lm_rmse_m"], w["lm_rmse_m"]);
}

#[test]
fn montecarlo_rejects_bad_flags() {
    let out = ganpd()
        .args(["montecarlo", "--trials", "10", "--deployments", "20"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("trials >= deployments"));
    let out = ganpd().args(["montecarlo", "--sigma=-1"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--sigma"));
}

#[test]
fn calibrate_fits_and_reports_errors_by_line() {
    // Samples from bias 0.04 + 0.02 d with a deterministic +-2 cm pattern.
    let mut csv = String::from("true_distance_m,measured_m,anchor\n");
    for (k, d) in [1.0f64, 3.0, 7.0].iter().enumerate() {
        for i in 0..50 {
            let e = if i % 2 == 0 { 0.02 } else { -0.02 };
            let _ = writeln!(
                csv,
                "{d},{:.4},{}",
                d + 0.04 + 0.02 * d + e,
                ["1151", "0CA8"][k % 2]
            );
        }
    }
    let path = tmp("cal.csv");
    std::fs::write(&path, &csv).unwrap();
    let stdout = ok(&[os("calibrate"), os("--samples"), path.as_ref()]);
    assert!(stdout.contains("anchor 1151"), "{stdout}");
    assert!(
        stdout.contains("[ranging.anchor_calibration.\"0CA8\"]"),
        "{stdout}"
    );
    // Anchor 1151 has samples at 1 m and 7 m: a = 0.04, b = 0.02.
    assert!(stdout.contains("bias = 0.0400 + 0.0200 * d"), "{stdout}");

    let bad = tmp("bad.csv");
    std::fs::write(&bad, "1.0,1.06\n3.0,x\n").unwrap();
    let err = fails(&[os("calibrate"), os("--samples"), bad.as_os_str()]);
    assert!(
        err.contains(&format!("{}:2: column 2", bad.display())),
        "{err}"
    );
}

fn scenario(name: &str) -> PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("sitl/scenarios")
        .join(name)
}

#[test]
fn simulate_prints_a_summary_and_writes_the_contract() {
    let json = tmp("sim.json");
    let stdout = ok(&[
        os("simulate"),
        os("--planner"),
        os("ganp"),
        os("--seed"),
        os("2"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
        "--json".as_ref(),
        json.as_ref(),
    ]);
    assert!(
        stdout.contains("planner ganp selection best seed 2: completed"),
        "{stdout}"
    );
    let v = read_json(&json);
    assert_eq!(v["scenario"], "corridor-60m");
    assert_eq!(v["planner"], "ganp");
    assert_eq!(v["metrics"]["violations"], 0);
    assert_eq!(v["metrics"]["completed"], true);
    assert!(v["trajectory"].as_array().unwrap().len() > 100);
}

#[test]
fn simulate_names_the_file_and_key_of_a_bad_scenario() {
    let bad = tmp("bad-scenario.toml");
    let text = std::fs::read_to_string(scenario("corridor-60m.toml"))
        .unwrap()
        .replace("pdop_max = 1.5", "pdop_max = \"high\"");
    std::fs::write(&bad, text).unwrap();
    let err = fails(&[os("simulate"), os("--scenario"), bad.as_os_str()]);
    assert!(
        err.contains(&bad.display().to_string()) && err.contains("pdop_max"),
        "{err}"
    );
    let three = tmp("three-anchors.toml");
    let text = std::fs::read_to_string(scenario("corridor-60m.toml")).unwrap();
    let cut = text.rfind("[[anchor]]").unwrap();
    let end = text[cut..].find("[path]").unwrap() + cut;
    std::fs::write(&three, format!("{}{}", &text[..cut], &text[end..])).unwrap();
    let err = fails(&[os("simulate"), os("--scenario"), three.as_os_str()]);
    assert!(
        err.contains("key `anchor`") && err.contains("found 3"),
        "{err}"
    );
}

#[test]
fn heatmap_writes_two_svg_figures() {
    let out_svg = tmp("map.svg");
    ok(&[
        os("heatmap"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
        "--out".as_ref(),
        out_svg.as_ref(),
    ]);
    let map = std::fs::read_to_string(&out_svg).unwrap();
    assert!(map.starts_with("<svg") && map.ends_with("</svg>"));
    // Dropped anchors are labelled by short address; the p^m iso-line is drawn.
    assert!(map.contains(">D001<"), "no dropped anchor label");
    assert!(map.matches("<rect").count() > 100, "no PDoP grid");
    let cmp = std::fs::read_to_string(out_svg.with_file_name("map-pdop.svg")).unwrap();
    assert!(
        cmp.contains("ganp (") && cmp.contains("trivial ("),
        "both planners in the comparison"
    );
    let png = tmp("map.png");
    ok(&[
        os("heatmap"),
        os("--planner"),
        os("trivial"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
        os("--out"),
        png.as_ref(),
    ]);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    assert!(
        bytes.len() > 10_000,
        "a near-empty PNG: {} bytes",
        bytes.len()
    );
    assert!(png.with_file_name("map-pdop.png").exists());
    let out = ganpd()
        .args(["heatmap", "--scenario"])
        .arg(scenario("corridor-60m.toml"))
        .args(["--out", "x.jpg"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

#[test]
fn tune_runs_the_l9_design() {
    let json = tmp("tune.json");
    let stdout = ok(&[
        os("tune"),
        os("--seeds"),
        os("1"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
        "--json".as_ref(),
        json.as_ref(),
    ]);
    assert!(
        stdout.contains("Table FactorComb") && stdout.contains("| average |"),
        "{stdout}"
    );
    let v = read_json(&json);
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 9);
    // Every factor level appears in exactly three runs (the L9 property).
    for key in ["w_m", "r", "n"] {
        let mut counts = std::collections::BTreeMap::new();
        for r in runs {
            *counts.entry(r[key].to_string()).or_insert(0) += 1;
        }
        assert!(counts.values().all(|c| *c == 3), "{key}: {counts:?}");
    }
    // The narrowest region needs more anchors than the widest (the paper's finding).
    let m = |w: f64| -> f64 {
        runs.iter()
            .filter(|r| r["w_m"].as_f64() == Some(w))
            .map(|r| r["m"][0].as_f64().unwrap())
            .sum::<f64>()
    };
    assert!(
        m(10.0) > m(50.0),
        "w=10: {} anchors, w=50: {}",
        m(10.0),
        m(50.0)
    );
}

#[test]
fn compare_prints_the_table_for_given_scenarios() {
    let stdout = ok(&[
        os("compare"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
    ]);
    for p in [
        "selection best:",
        "selection nearest:",
        "| corridor-60m | lookahead |",
        "| corridor-60m | greedy |",
        "| corridor-60m | ganp |",
        "| corridor-60m | trivial |",
        "| corridor-60m | offline |",
        "| planner | anchors summed | completed | / greedy |",
        "| greedy | ",
    ] {
        assert!(stdout.contains(p), "{stdout}");
    }
    // The offline cover is listed under the best 4 only.
    let nearest = stdout.split("selection nearest:").nth(1).unwrap();
    assert!(!nearest.contains("| offline |"), "{nearest}");
    // One selection when asked, and the JSON rows say which.
    let json = tmp("compare.json");
    let one = ok(&[
        os("compare"),
        os("--selection"),
        os("nearest"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
        os("--json"),
        json.as_ref(),
    ]);
    assert!(!one.contains("selection best:"), "{one}");
    let rows = read_json(&json);
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4, "lookahead, greedy, ganp, trivial");
    assert!(rows.iter().all(|r| r["selection"] == "nearest"));
    let anchors = |p: &str| {
        rows.iter().find(|r| r["planner"] == p).unwrap()["metrics"]["anchors_deployed"]
            .as_u64()
            .unwrap()
    };
    assert!(anchors("lookahead") <= anchors("greedy"));
}

#[test]
fn simulate_takes_the_selection_and_a_bad_one_is_named() {
    let stdout = ok(&[
        os("simulate"),
        os("--planner"),
        os("greedy"),
        os("--selection"),
        os("nearest"),
        os("--scenario"),
        scenario("corridor-60m.toml").as_ref(),
    ]);
    assert!(
        stdout.contains("planner greedy selection nearest seed 1: completed"),
        "{stdout}"
    );
    let err = fails(&[os("simulate"), os("--selection"), os("closest")]);
    assert!(err.contains("closest") && err.contains("nearest"), "{err}");
}

#[test]
fn replan_replays_a_flight_record_and_names_what_it_cannot_use() {
    let log =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/spiral-replan-after-drop.jsonl");
    let all = ok(&[os("replan"), log.as_os_str()]);
    assert!(all.contains("[same] plan of 1 anchors"), "{all}");
    assert!(all.contains("[DIFFERS] infeasible"), "{all}");
    assert!(
        all.contains("1 of 2 replayed requests give the recorded outcome and sites"),
        "{all}"
    );
    let one = ok(&[os("replan"), log.as_os_str(), os("--id"), os("28")]);
    assert!(
        one.contains("plan_request 28 at t 596.89 s: q_781"),
        "{one}"
    );
    assert!(
        one.contains("verified until q_799") && one.contains("replayed: plan of 1 anchors"),
        "{one}"
    );
    // A what-if margin nobody can meet: the plan is made at p^m and says so.
    let what_if = ok(&[
        os("replan"),
        log.as_os_str(),
        os("--id"),
        os("27"),
        os("--margin"),
        os("0.66"),
    ]);
    assert!(
        what_if.contains("margin 0.660") && what_if.contains("(margin relaxed to p^m)"),
        "{what_if}"
    );

    let err = fails(&[os("replan"), log.as_os_str(), os("--id"), os("5")]);
    assert!(
        err.contains("no plan_request with id 5") && err.contains("ids 27..=28"),
        "{err}"
    );
    // A request without the planner's settings (a record of an older ganpd), named by line.
    let old = tmp("old-record.jsonl");
    let text = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<String> = text
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if v["kind"] == "plan_request" {
                v.as_object_mut().unwrap().remove("settings");
            }
            v.to_string()
        })
        .collect();
    std::fs::write(&old, lines.join("\n")).unwrap();
    let err = fails(&[os("replan"), old.as_os_str()]);
    assert!(
        err.contains(&format!("{}:2:", old.display())) && err.contains("`settings`"),
        "{err}"
    );
    let err = fails(&[os("replan"), log.as_os_str(), os("--margin"), os("1.5")]);
    assert!(err.contains("--margin 1.5"), "{err}");

    // The range margin as a what-if: the tunnel's sites at rho^m move inside it.
    let tunnel = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/tunnel-sites-at-range-limit.jsonl");
    let flown = ok(&[os("replan"), tunnel.as_os_str(), os("--id"), os("23")]);
    assert!(
        flown.contains("rho^m 60 m (planned within 60.0 m)")
            && flown.contains("site (269.85, 27.50)"),
        "{flown}"
    );
    let moved = ok(&[
        os("replan"),
        tunnel.as_os_str(),
        os("--range-margin"),
        os("1"),
    ]);
    assert!(
        moved.contains("0 of 2 replayed requests give the recorded outcome and sites"),
        "{moved}"
    );
    let one = ok(&[
        os("replan"),
        tunnel.as_os_str(),
        os("--id"),
        os("23"),
        os("--range-margin"),
        os("1"),
    ]);
    assert!(
        one.contains("(planned within 59.0 m)") && !one.contains("site (269.85, 27.50)"),
        "{one}"
    );
    let err = fails(&[
        os("replan"),
        tunnel.as_os_str(),
        os("--range-margin"),
        os("12"),
    ]);
    assert!(err.contains("--range-margin 12"), "{err}");
}

#[test]
fn fewest_prints_the_search_against_the_planners_and_refuses_a_zero_branch() {
    let star = scenario("planning/star-pdop2.toml");
    let json = tmp("fewest.json");
    let stdout = ok(&[
        os("fewest"),
        os("--selection"),
        os("best"),
        os("--branch"),
        os("6"),
        os("--scenario"),
        star.as_ref(),
        os("--json"),
        json.as_ref(),
    ]);
    assert!(
        stdout.contains("| star-pdop2 | best | 4 | 4 (") && stdout.contains("| 3 | 6, 2 m |"),
        "{stdout}"
    );
    assert!(
        stdout.contains("greedy 4, default 4, fewest found 3 (0.750 x greedy)"),
        "{stdout}"
    );
    let rows = read_json(&json);
    let row = &rows.as_array().unwrap()[0];
    assert_eq!(row["fewest"], 3);
    assert_eq!(row["exhaustive"], true);
    // The found sequence flown: 3 anchors, no truth row above p^m, completed.
    assert_eq!(row["flown"], serde_json::json!([3, 0, true]));
    let err = fails(&[os("fewest"), os("--branch"), os("0")]);
    assert!(err.contains("--branch must be at least 1"), "{err}");
}
