//! `ganpd review LOG [--out DIR]`: a flight record (the daemon's JSON lines) to `report.html`
//! (one self-contained file, plots as inline SVG) and `summary.json`.
//!
//! The record is read line by line; a line that does not parse (a flight cut short by a
//! SIGKILL mid-write) is counted and skipped, never fatal. The first record must be `start`
//! (the mission, the path points, the effective config and the seed).

use crate::experiments::map_figure;
use crate::geometry::Vec2;
use crate::plot::{Band, LineChart, Series};
use crate::scenario::Scenario;
use crate::sim::{AnchorReport, Metrics, SimReport};
use serde::Serialize;
use serde_json::Value;
use std::fmt::Write as _;
use std::path::Path;

/// The review's figures (`summary.json`).
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub scenario: String,
    pub seed: u64,
    pub pdop_max: f64,
    pub duration_s: f64,
    pub distance_m: f64,
    pub anchors_dropped: usize,
    pub anchors_lost: usize,
    pub offsets_corrected: usize,
    pub max_pdop: f64,
    /// Time with the fix's PDoP above p^m, seconds (the daemon's belief; SITL's truth is in
    /// its own report).
    pub time_above_limit_s: f64,
    pub planning_calls: usize,
    pub planning_ms_max: f64,
    pub planning_ms_median: f64,
    pub fixes: usize,
    pub uwb_rate_hz: f64,
    pub uwb_max_gap_s: f64,
    pub failsafes: Vec<String>,
    pub heartbeat_losses: usize,
    pub finished: bool,
    /// Lines that did not parse (a log cut short).
    pub bad_lines: usize,
    pub restarts: usize,
}

/// A reviewed flight.
#[derive(Debug, Clone)]
pub struct Review {
    pub summary: Summary,
    pub html: String,
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

/// Review the flight record at `path`.
pub fn review(path: &Path) -> Result<Review, String> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| format!("{name}: {e}"))?;
    let mut bad_lines = 0usize;
    let recs: Vec<Value> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .filter_map(|l| match serde_json::from_str::<Value>(l) {
            Ok(v) => Some(v),
            Err(_) => {
                bad_lines += 1;
                None
            }
        })
        .collect();
    let start = recs
        .iter()
        .find(|r| r["kind"] == "start")
        .ok_or_else(|| format!("{name}: no `start` record: not a ganpd flight record"))?;
    let stoml = start["scenario_toml"]
        .as_str()
        .ok_or_else(|| format!("{name}: `start` record without `scenario_toml`"))?;
    let scen =
        Scenario::parse(&format!("{name} (start record)"), stoml).map_err(|e| e.to_string())?;
    let seed = start["seed"].as_u64().unwrap_or(0);
    let path: Vec<[f64; 2]> = start["path"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some([p[0].as_f64()?, p[1].as_f64()?]))
                .collect()
        })
        .unwrap_or_default();
    let restarts = recs
        .iter()
        .filter(|r| r["kind"] == "start")
        .count()
        .saturating_sub(1);

    // Time series.
    let fixes: Vec<&Value> = recs.iter().filter(|r| r["kind"] == "fix").collect();
    let mut trajectory = Vec::with_capacity(fixes.len());
    let mut pdop_rows = Vec::with_capacity(fixes.len());
    let (mut distance, mut max_pdop, mut above_s, mut max_gap) = (0.0, 0.0f64, 0.0, 0.0f64);
    let mut last: Option<(f64, Vec2)> = None;
    for x in &fixes {
        let (t, p, pd) = (f(x, "t"), Vec2::new(f(x, "x"), f(x, "y")), f(x, "pdop"));
        if let Some((t0, p0)) = last {
            // A restart begins its clock at 0 again: only forward steps count.
            if t > t0 {
                distance += (p - p0).norm();
                max_gap = max_gap.max(t - t0);
                if pd > scen.pdop_max {
                    above_s += t - t0;
                }
            }
        }
        last = Some((t, p));
        max_pdop = max_pdop.max(pd);
        trajectory.push([t, p.x, p.y]);
        pdop_rows.push([t, pd, pd]);
    }
    let duration =
        fixes.last().map_or(0.0, |x| f(x, "t")) - fixes.first().map_or(0.0, |x| f(x, "t"));
    let events: Vec<&Value> = recs
        .iter()
        .filter(|r| r["kind"] == "mission")
        .map(|r| &r["event"])
        .collect();
    let of = |e: &'static str| events.iter().filter(move |x| x["event"] == e).copied();
    // Anchors: surveyed, then dropped with their drop estimate and any correction.
    let mut anchors: Vec<AnchorReport> = scen
        .anchors
        .iter()
        .map(|a| AnchorReport {
            id: a.id.clone(),
            x: a.position.x,
            y: a.position.y,
            x_est: None,
            y_est: None,
            x_corr: None,
            y_corr: None,
            deployed: false,
            t: None,
        })
        .collect();
    let mut corrected = 0usize;
    for d in of("dropped") {
        let id = d["id"].as_str().unwrap_or("?").to_string();
        let (ex, ey) = (
            d["estimate"][0].as_f64().unwrap_or(0.0),
            d["estimate"][1].as_f64().unwrap_or(0.0),
        );
        let corr = of("offset_corrected")
            .find(|c| c["id"] == d["id"])
            .map(|c| {
                (
                    ex - c["delta"][0].as_f64().unwrap_or(0.0),
                    ey - c["delta"][1].as_f64().unwrap_or(0.0),
                )
            });
        corrected += usize::from(corr.is_some());
        let (x, y) = corr.unwrap_or((ex, ey));
        anchors.push(AnchorReport {
            id,
            x,
            y,
            x_est: Some(ex),
            y_est: Some(ey),
            x_corr: corr.map(|c| c.0),
            y_corr: corr.map(|c| c.1),
            deployed: true,
            t: d["t"].as_f64(),
        });
    }
    let dropped = of("dropped").count();
    let lost = of("drop_lost").count();
    let mut lat: Vec<f64> = recs
        .iter()
        .filter(|r| r["kind"] == "plan_latency")
        .filter_map(|r| r["latency_ms"].as_f64())
        .collect();
    lat.sort_by(f64::total_cmp);
    let failsafes: Vec<String> = recs
        .iter()
        .filter(|r| r["kind"] == "failsafe")
        .map(|r| format!("{:.1} s: {}", f(r, "t"), r["what"].as_str().unwrap_or("")))
        .collect();
    let heartbeat_losses = recs
        .iter()
        .filter(|r| r["kind"] == "link" && r["what"] == "HeartbeatLost")
        .count();
    let finished = of("finished").next().is_some();
    let summary = Summary {
        scenario: scen.name.clone(),
        seed,
        pdop_max: scen.pdop_max,
        duration_s: duration,
        distance_m: distance,
        anchors_dropped: dropped,
        anchors_lost: lost,
        offsets_corrected: corrected,
        max_pdop,
        time_above_limit_s: above_s,
        planning_calls: lat.len(),
        planning_ms_max: lat.last().copied().unwrap_or(0.0),
        planning_ms_median: lat.get(lat.len() / 2).copied().unwrap_or(0.0),
        fixes: fixes.len(),
        uwb_rate_hz: if duration > 0.0 {
            fixes.len() as f64 / duration
        } else {
            0.0
        },
        uwb_max_gap_s: max_gap,
        failsafes,
        heartbeat_losses,
        finished,
        bad_lines,
        restarts,
    };
    let sim = SimReport {
        scenario: scen.name.clone(),
        planner: "ganp".into(),
        seed,
        pdop_max: scen.pdop_max,
        anchors,
        trajectory,
        pdop: pdop_rows.clone(),
        path,
        metrics: Metrics {
            anchors_deployed: dropped,
            distance_m: distance,
            max_pdop,
            violations: pdop_rows.iter().filter(|r| r[1] > scen.pdop_max).count(),
            planning_ms_total: lat.iter().sum(),
            planning_ms_max: summary.planning_ms_max,
            completed: finished,
            mission_time_s: duration,
            planning_calls: lat.len(),
            position_error_rms_m: 0.0,
            anchor_error_rms_m: 0.0,
            drop_error_rms_m: 0.0,
            offsets_corrected: corrected,
            fix_failures: recs.iter().filter(|r| r["kind"] == "no_fix").count(),
        },
        reason: None,
        events: Vec::new(),
    };
    // The map figure is shared with the simulator, whose trajectory is the truth; here it is
    // the daemon's estimate.
    let map = map_figure(&scen, &sim, 900.0).replace("flown (true)", "flown (estimate)");
    // PDoP over time, with the mission states as bands.
    let colors = [
        ("mission", "#e8f0fe"),
        ("planning", "#fff4d6"),
        ("deployment", "#e6f4ea"),
        ("placed", "#f3e8fd"),
        ("returning", "#fde7e9"),
        ("failed", "#fcd0d0"),
    ];
    let mut bands = Vec::new();
    let changes: Vec<(f64, String)> = of("state_changed")
        .map(|e| (f(e, "t"), e["to"].as_str().unwrap_or("").to_string()))
        .collect();
    for (k, (t, to)) in changes.iter().enumerate() {
        let t1 = changes.get(k + 1).map_or(duration.max(*t), |c| c.0);
        if let Some((_, c)) = colors.iter().find(|(n, _)| n == to) {
            if t1 > *t {
                bands.push(Band {
                    x0: *t,
                    x1: t1,
                    color: (*c).to_string(),
                    name: to.clone(),
                });
            }
        }
    }
    let chart = LineChart {
        title: "PDoP of the fix over time".into(),
        x_label: "mission time [s]".into(),
        y_label: "PDoP".into(),
        series: vec![Series {
            name: "fix PDoP".into(),
            color: "#1a73e8".into(),
            points: pdop_rows.iter().map(|r| (r[0], r[1].min(5.0))).collect(),
        }],
        hlines: vec![(
            scen.pdop_max,
            format!("p^m = {}", scen.pdop_max),
            "#d93025".into(),
        )],
        bands,
        y_range: None,
    }
    .render(900.0, 320.0);
    let html = render_html(&summary, &sim, &map, &chart, &lat);
    Ok(Review { summary, html })
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn render_html(s: &Summary, r: &SimReport, map: &str, chart: &str, lat: &[f64]) -> String {
    let mut h = String::new();
    let _ = write!(
        h,
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>ganpd flight review: {}</title>\
<style>body{{font-family:system-ui,sans-serif;margin:24px;color:#202124;max-width:960px}}\
table{{border-collapse:collapse;margin:8px 0 20px}}td,th{{border:1px solid #dadce0;padding:4px 10px;text-align:left}}\
th{{background:#f1f3f4}}h1{{font-size:22px}}h2{{font-size:17px;margin-top:28px}}.warn{{color:#b3261e}}</style></head><body>",
        esc(&s.scenario)
    );
    let _ = write!(
        h,
        "<h1>Flight review: {}</h1><p>seed {} · {} · {} restart(s){}</p>",
        esc(&s.scenario),
        s.seed,
        if s.finished {
            "mission finished"
        } else {
            "<span class=\"warn\">mission not finished</span>"
        },
        s.restarts,
        if s.bad_lines > 0 {
            format!(
                " · <span class=\"warn\">{} unreadable line(s): the log was cut short</span>",
                s.bad_lines
            )
        } else {
            String::new()
        }
    );
    let rows = [
        (
            "Anchors dropped",
            format!(
                "{} ({} lost, {} offsets corrected)",
                s.anchors_dropped, s.anchors_lost, s.offsets_corrected
            ),
        ),
        (
            "Distance flown (estimate)",
            format!("{:.1} m", s.distance_m),
        ),
        ("Duration", format!("{:.1} s", s.duration_s)),
        (
            "Max PDoP of the fix",
            format!("{:.3} (p^m {})", s.max_pdop, s.pdop_max),
        ),
        (
            "Time with PDoP above p^m",
            format!("{:.1} s", s.time_above_limit_s),
        ),
        (
            "Planning",
            format!(
                "{} calls, median {:.1} ms, worst {:.1} ms",
                s.planning_calls, s.planning_ms_median, s.planning_ms_max
            ),
        ),
        (
            "UWB fixes",
            format!(
                "{} at {:.1} Hz, longest gap {:.2} s",
                s.fixes, s.uwb_rate_hz, s.uwb_max_gap_s
            ),
        ),
        (
            "MAVLink link",
            format!("{} heartbeat loss(es)", s.heartbeat_losses),
        ),
    ];
    h.push_str("<h2>Summary</h2><table>");
    for (k, v) in rows {
        let _ = write!(h, "<tr><th>{k}</th><td>{v}</td></tr>");
    }
    h.push_str("</table><h2>Map</h2><p>Planned path, estimated trajectory, surveyed and dropped anchors (drop estimate and corrected position), PDoP levels of the final anchor set.</p>");
    h.push_str(map);
    h.push_str("<h2>PDoP over time</h2>");
    h.push_str(chart);
    h.push_str("<h2>Dropped anchors</h2><table><tr><th>id</th><th>t [s]</th><th>drop estimate [m]</th><th>corrected [m]</th></tr>");
    for a in r.anchors.iter().filter(|a| a.deployed) {
        let _ = write!(
            h,
            "<tr><td>{}</td><td>{:.1}</td><td>{:.2}, {:.2}</td><td>{}</td></tr>",
            esc(&a.id),
            a.t.unwrap_or(0.0),
            a.x_est.unwrap_or(0.0),
            a.y_est.unwrap_or(0.0),
            match (a.x_corr, a.y_corr) {
                (Some(x), Some(y)) => format!("{x:.2}, {y:.2}"),
                _ => "-".into(),
            }
        );
    }
    h.push_str("</table><h2>Planner latency</h2>");
    if lat.is_empty() {
        h.push_str("<p>No planning call.</p>");
    } else {
        let _ = write!(
            h,
            "<p>{} calls: min {:.1} ms, median {:.1} ms, 90 % {:.1} ms, max {:.1} ms.</p>",
            lat.len(),
            lat[0],
            lat[lat.len() / 2],
            lat[(lat.len() * 9 / 10).min(lat.len() - 1)],
            lat[lat.len() - 1]
        );
    }
    h.push_str("<h2>Failsafes</h2>");
    if s.failsafes.is_empty() {
        h.push_str("<p>None.</p>");
    } else {
        h.push_str("<ul>");
        for x in &s.failsafes {
            let _ = write!(h, "<li>{}</li>", esc(x));
        }
        h.push_str("</ul>");
    }
    h.push_str("<p style=\"color:#5f6368;font-size:12px\">ganpd review</p></body></html>\n");
    h
}

/// Write `report.html` and `summary.json` into `out`.
pub fn write(review: &Review, out: &Path) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let html = out.join("report.html");
    std::fs::write(&html, &review.html).map_err(|e| format!("{}: {e}", html.display()))?;
    let js = out.join("summary.json");
    let text = serde_json::to_string_pretty(&review.summary).map_err(|e| e.to_string())?;
    std::fs::write(&js, text + "\n").map_err(|e| format!("{}: {e}", js.display()))?;
    Ok(())
}

/// `ganpd export LOG --csv DIR`: the record's time series as CSV (PlotJuggler, pandas):
/// `fixes.csv` (t, x, y, sigma_x, sigma_y, pdop, anchors, rejected), `events.csv` (t, kind,
/// what) and `plans.csv` (t, id, latency_ms, outcome). Returns the rows written per file.
pub fn export_csv(log: &Path, dir: &Path) -> Result<[usize; 3], String> {
    let name = log.display().to_string();
    let text = std::fs::read_to_string(log).map_err(|e| format!("{name}: {e}"))?;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut fixes = String::from("t,x,y,sigma_x,sigma_y,pdop,anchors,rejected\n");
    let mut events = String::from("t,kind,what\n");
    let mut plans = String::from("t,id,latency_ms,outcome\n");
    let mut n = [0usize; 3];
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for l in text.lines() {
        let Ok(r) = serde_json::from_str::<Value>(l) else {
            continue;
        };
        match r["kind"].as_str().unwrap_or("") {
            "fix" => {
                n[0] += 1;
                let _ = writeln!(
                    fixes,
                    "{},{},{},{},{},{},{},{}",
                    f(&r, "t"),
                    f(&r, "x"),
                    f(&r, "y"),
                    f(&r, "sigma_x"),
                    f(&r, "sigma_y"),
                    f(&r, "pdop"),
                    r["anchors"].as_u64().unwrap_or(0),
                    r["rejected"].as_u64().unwrap_or(0)
                );
            }
            "plan_latency" => {
                n[2] += 1;
                let _ = writeln!(
                    plans,
                    "{},{},{},{}",
                    f(&r, "t"),
                    r["id"].as_u64().unwrap_or(0),
                    f(&r, "latency_ms"),
                    q(r["outcome"].as_str().unwrap_or(""))
                );
            }
            "start" => {}
            kind => {
                n[1] += 1;
                let (t, what) = if kind == "mission" {
                    (f(&r["event"], "t"), r["event"].to_string())
                } else {
                    let w = r["what"]
                        .as_str()
                        .map(str::to_string)
                        .unwrap_or_else(|| r.to_string());
                    (f(&r, "t"), w)
                };
                let _ = writeln!(events, "{t},{kind},{}", q(&what));
            }
        }
    }
    for (file, body) in [
        ("fixes.csv", &fixes),
        ("events.csv", &events),
        ("plans.csv", &plans),
    ] {
        let p = dir.join(file);
        std::fs::write(&p, body).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(n)
}
