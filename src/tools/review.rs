//! `ganpd review LOG [--out DIR]`: a flight record (the daemon's JSON lines) to `report.html`
//! (one self-contained file, plots as inline SVG) and `summary.json`.
//!
//! The record is read line by line; a line that does not parse (a flight cut short by a
//! SIGKILL mid-write) is counted and skipped, never fatal. The first record must be `start`
//! (the mission, the path points, the effective config and the seed).

use crate::math::geometry::Vec2;
use crate::math::pdop::capped;
use crate::mav::autopilot::LinkEvent;
use crate::mission::Event;
use crate::mission::scenario::Scenario;
use crate::planner::{ManoeuvreKind, PlanStats};
use crate::record::{self, Record, TruthRecord};
use crate::sim::AnchorReport;
use crate::sim::metrics::{Rms, TruthTrack};
use crate::sitl::AIRBORNE_M;
use crate::tools::anchor_tracks;
use crate::tools::experiments::{MapExtras, MapFlight, map_figure_with};
use crate::tools::plot::{Band, LineChart, Series};
use serde::Serialize;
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
    /// Largest PDoP of the anchor map at the estimate (the subset the tag uses; what the
    /// planner and the PDoP failsafe judge), or of the fix for records without it.
    pub max_pdop: f64,
    /// Largest PDoP of a fix's own ranges (3-range epochs included).
    pub max_fix_pdop: f64,
    /// Time above p^m, seconds: from the simulator's truth when the log has it, else from
    /// the map PDoP. `time_above_limit_source` says which.
    pub time_above_limit_s: f64,
    pub time_above_limit_source: String,
    /// Time with the map PDoP above p^m over the record's fixes, seconds (the daemon's belief).
    pub map_time_above_limit_s: f64,
    /// The SITL truth, when `<log>.truth.jsonl` is beside the log.
    pub truth: Option<TruthSummary>,
    pub setpoints: usize,
    pub setpoint_max_gap_s: f64,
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

/// What the simulator's truth says about a SITL flight.
#[derive(Debug, Clone, Serialize)]
pub struct TruthSummary {
    /// Largest true PDoP (best 4 of the anchors on the ground) in flight.
    pub max_pdop: f64,
    /// Airborne time with the true PDoP above p^m, seconds.
    pub time_above_limit_s: f64,
    /// True distance flown, metres.
    pub distance_m: f64,
    /// RMS distance between the dropped anchors' positions in use and their true positions.
    pub anchor_error_rms_m: f64,
    /// RMS distance between the estimated and the true trajectory (nearest row in time).
    pub position_error_rms_m: f64,
}

/// The simulator's truth sidecar (`flight-<unix>.truth.jsonl`, written by `ganpd sitl`).
struct Truth {
    /// (t, x, y, z, pdop best 4).
    rows: Vec<[f64; 5]>,
    anchors: Vec<(String, f64, f64)>,
}

fn load_truth(log: &Path) -> Option<Truth> {
    let file = record::read_truth(&log.with_extension("truth.jsonl"))?;
    let mut t = Truth {
        rows: Vec::new(),
        anchors: Vec::new(),
    };
    for r in file.iter() {
        match r {
            TruthRecord::Truth {
                t: tt,
                x,
                y,
                z,
                pdop,
                ..
            } => t.rows.push([*tt, *x, *y, *z, *pdop]),
            TruthRecord::TruthAnchor { id, x, y, .. } => t.anchors.push((id.to_string(), *x, *y)),
        }
    }
    Some(t)
}

/// A reviewed flight.
#[derive(Debug, Clone)]
pub struct Review {
    pub summary: Summary,
    pub html: String,
}

/// A fix as the review uses it.
struct FixRow {
    t: f64,
    p: Vec2,
    /// The fix's own PDoP.
    pdop: f64,
    /// The map's PDoP at the estimate (the fix's own in records without it).
    map_pdop: f64,
}

/// A planning result as the review shows it.
struct PlanRow<'a> {
    t: f64,
    latency_ms: f64,
    outcome: &'a str,
    manoeuvre: Option<ManoeuvreKind>,
    sites: &'a [[f64; 2]],
    predicted_max_pdop: Option<f64>,
    stats: Option<&'a PlanStats>,
}

/// The text of a link-health event (link records, serial connections, and the link notes
/// that version-1 records kept as link text).
fn link_text(r: &Record) -> Option<(f64, String)> {
    let text = match r {
        Record::Link { what, .. } => what.clone(),
        Record::Serial {
            connected, gap_s, ..
        } => format!(
            "serial {}{}",
            if *connected { "connected" } else { "lost" },
            gap_s
                .map(|g| format!(" after {g:.1} s without it"))
                .unwrap_or_default()
        ),
        Record::Airborne { height_m, .. } => format!("airborne at {height_m:.2} m"),
        Record::HeightAssumed { .. } => {
            "no height from the autopilot yet: ranges projected with the flight height".into()
        }
        Record::DropFailed { id, detail, .. } => format!("drop of {id} failed: {detail}"),
        _ => return None,
    };
    Some((r.t().unwrap_or(0.0), text))
}

/// Review the flight record at `path`.
pub fn review(path: &Path) -> Result<Review, String> {
    let name = path.display().to_string();
    let log = record::read_file(path)?;
    let bad_lines = log.unread.len();
    let recs: Vec<&Record> = log.iter().collect();
    let (stoml, seed, path_pts) = recs
        .iter()
        .find_map(|r| match r {
            Record::Start {
                scenario_toml,
                seed,
                path,
                ..
            } => Some((scenario_toml, *seed, path.clone())),
            _ => None,
        })
        .ok_or_else(|| format!("{name}: no `start` record: not a ganpd flight record"))?;
    if stoml.is_empty() {
        return Err(format!("{name}: `start` record without `scenario_toml`"));
    }
    let scen =
        Scenario::parse(&format!("{name} (start record)"), stoml).map_err(|e| e.to_string())?;
    let restarts = recs
        .iter()
        .filter(|r| matches!(r, Record::Start { .. }))
        .count()
        .saturating_sub(1);

    // Time series.
    let fixes: Vec<FixRow> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Fix {
                t,
                x,
                y,
                pdop,
                map_pdop,
                ..
            } => Some(FixRow {
                t: *t,
                p: Vec2::new(*x, *y),
                pdop: *pdop,
                map_pdop: map_pdop.unwrap_or(*pdop),
            }),
            _ => None,
        })
        .collect();
    let mut trajectory = Vec::with_capacity(fixes.len());
    let mut pdop_rows = Vec::with_capacity(fixes.len());
    let (mut distance, mut max_pdop, mut max_fix_pdop) = (0.0, 0.0f64, 0.0f64);
    let (mut above_s, mut max_gap) = (0.0, 0.0f64);
    let mut last: Option<(f64, Vec2)> = None;
    for x in &fixes {
        let (t, p, pd, mp) = (x.t, x.p, x.pdop, x.map_pdop);
        if let Some((t0, p0)) = last {
            // A restart begins its clock at 0 again: only forward steps count.
            if t > t0 {
                distance += (p - p0).norm();
                max_gap = max_gap.max(t - t0);
                if mp > scen.pdop_max {
                    above_s += t - t0;
                }
            }
        }
        last = Some((t, p));
        max_pdop = max_pdop.max(capped(mp));
        max_fix_pdop = max_fix_pdop.max(capped(pd));
        trajectory.push([t, p.x, p.y]);
        pdop_rows.push([t, mp, pd]);
    }
    let setpoint_t: Vec<f64> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Setpoint { t, .. } => Some(*t),
            _ => None,
        })
        .collect();
    let setpoint_max_gap = setpoint_t
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| *d > 0.0)
        .fold(0.0f64, f64::max);
    let truth = load_truth(path);
    let duration = fixes.last().map_or(0.0, |x| x.t) - fixes.first().map_or(0.0, |x| x.t);
    let events: Vec<&Event> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Mission { event } => Some(event),
            _ => None,
        })
        .collect();
    let (mut anchors, dropped, mut corrected) = anchor_reports(&scen, &events);
    // The joint estimator's last estimate is the position in use (the `anchors` rows).
    let tracks = anchor_tracks::tracks(recs.iter().copied());
    for a in anchors.iter_mut().filter(|a| a.deployed) {
        let Some(tr) = tracks
            .iter()
            .find(|t| t.id == a.id && t.sigma_m().is_some())
        else {
            continue;
        };
        let (_, p, _) = tr.last();
        corrected += usize::from(a.x_corr.is_none());
        (a.x, a.y, a.x_corr, a.y_corr) = (p.x, p.y, Some(p.x), Some(p.y));
    }
    let lost = events
        .iter()
        .filter(|e| matches!(e, Event::DropLost { .. }))
        .count();
    let plans = plan_rows(&recs);
    let mut lat: Vec<f64> = plans.iter().map(|p| p.latency_ms).collect();
    lat.sort_by(f64::total_cmp);
    let failsafes: Vec<String> = recs
        .iter()
        .filter_map(|r| match r {
            Record::Failsafe { t, what, .. } => Some(format!("{t:.1} s: {what}")),
            _ => None,
        })
        .collect();
    let heartbeat_losses = recs
        .iter()
        .filter(|r| r.link_event() == Some(LinkEvent::HeartbeatLost))
        .count();
    let finished = events.iter().any(|e| matches!(e, Event::Finished { .. }));
    // The truth: airborne rows (above 0.3 m, as the SITL runner judges) against p^m, the
    // anchors in use against their true positions, the estimate against the true trajectory.
    let truth_summary = truth
        .as_ref()
        .map(|tr| truth_summary(tr, &scen, &anchors, &trajectory));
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
        max_fix_pdop,
        time_above_limit_s: truth_summary
            .as_ref()
            .map_or(above_s, |t| t.time_above_limit_s),
        time_above_limit_source: if truth_summary.is_some() {
            "truth".into()
        } else {
            "map".into()
        },
        map_time_above_limit_s: above_s,
        truth: truth_summary,
        setpoints: setpoint_t.len(),
        setpoint_max_gap_s: setpoint_max_gap,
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
    // The map figure is shared with the simulator; here its trajectory is the daemon's
    // estimate, with the truth beside it when the log is from SITL.
    let map = map_figure_with(
        &scen,
        &MapFlight {
            flown_by: "flown",
            path: &path_pts,
            trajectory: &trajectory,
            anchors: &anchors,
            anchors_dropped: dropped,
            max_pdop,
        },
        900.0,
        &MapExtras {
            trajectory_label: Some("flown (estimate)".into()),
            truth_trajectory: truth
                .as_ref()
                .map(|t| t.rows.iter().map(|r| [r[0], r[1], r[2]]).collect()),
            truth_anchors: truth
                .as_ref()
                .map(|t| t.anchors.clone())
                .unwrap_or_default(),
        },
    );
    let chart = pdop_chart(&scen, &events, duration, &pdop_rows, truth.as_ref());
    let rates = rates_chart(&fixes, &setpoint_t, duration, &recs);
    let links: Vec<(f64, String)> = recs.iter().filter_map(|r| link_text(r)).collect();
    let truth_anchors = truth.as_ref().map(|t| t.anchors.as_slice()).unwrap_or(&[]);
    let panels = (!tracks.is_empty()).then(|| anchor_tracks::panels(&tracks, truth_anchors, 900.0));
    let html = render_html(&Page {
        tracks: &tracks,
        panels: panels.as_deref(),
        s: &summary,
        anchors: &anchors,
        map: &map,
        chart: &chart,
        rates: &rates,
        lat: &lat,
        plans: &plans,
        links: &links,
        truth_anchors,
    });
    Ok(Review { summary, html })
}

/// PDoP over time: the fix's own, the map's at the estimate, the truth (SITL), with the
/// mission states as bands.
fn pdop_chart(
    scen: &Scenario,
    events: &[&Event],
    duration: f64,
    pdop_rows: &[[f64; 3]],
    truth: Option<&Truth>,
) -> String {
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
    let changes: Vec<(f64, String)> = events
        .iter()
        .filter_map(|e| match e {
            Event::StateChanged { t, to, .. } => Some((*t, to.name().to_string())),
            _ => None,
        })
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
    let mut series = vec![
        Series {
            name: "fix's own ranges".into(),
            color: "#aecbfa".into(),
            points: pdop_rows.iter().map(|r| (r[0], r[2].min(5.0))).collect(),
        },
        Series {
            name: "anchor map at the estimate".into(),
            color: "#1a73e8".into(),
            points: pdop_rows.iter().map(|r| (r[0], r[1].min(5.0))).collect(),
        },
    ];
    if let Some(tr) = truth {
        series.push(Series {
            name: "truth (best 4, SITL)".into(),
            color: "#111111".into(),
            points: tr
                .rows
                .iter()
                .filter(|r| r[3] > AIRBORNE_M)
                .map(|r| (r[0], r[4].min(5.0)))
                .collect(),
        });
    }
    LineChart {
        title: "PDoP over time".into(),
        x_label: "mission time [s]".into(),
        y_label: "PDoP".into(),
        series,
        hlines: vec![(
            scen.pdop_max,
            format!("p^m = {}", scen.pdop_max),
            "#d93025".into(),
        )],
        bands,
        y_range: None,
    }
    .render(900.0, 320.0)
}

/// What the simulator's truth says of a SITL flight: airborne rows against p^m, the anchors
/// in use against their true positions, the estimate against the true trajectory.
fn truth_summary(
    tr: &Truth,
    scen: &Scenario,
    anchors: &[AnchorReport],
    trajectory: &[[f64; 3]],
) -> TruthSummary {
    let mut track = TruthTrack::new(scen.pdop_max);
    for r in &tr.rows {
        track.move_to(Vec2::new(r[1], r[2]));
        track.row(r[0], r[3] > AIRBORNE_M, r[4], r[4]);
    }
    let mut anchor_err = Rms::default();
    for a in anchors.iter().filter(|a| a.deployed) {
        if let Some((_, x, y)) = tr.anchors.iter().find(|t| t.0 == a.id) {
            anchor_err.add_between(Vec2::new(a.x, a.y), Vec2::new(*x, *y));
        }
    }
    // The estimate against the truth row of the same time (rows every 0.1 s).
    let mut pos_err = Rms::default();
    let mut k = 0;
    for q in trajectory {
        while k + 1 < tr.rows.len() && tr.rows[k + 1][0] <= q[0] {
            k += 1;
        }
        if let Some(r) = tr.rows.get(k) {
            if (r[0] - q[0]).abs() <= 0.1 {
                pos_err.add_between(Vec2::new(q[1], q[2]), Vec2::new(r[1], r[2]));
            }
        }
    }
    TruthSummary {
        max_pdop: track.max_pdop(),
        time_above_limit_s: track.time_above_s,
        distance_m: track.distance_m,
        anchor_error_rms_m: anchor_err.value(),
        position_error_rms_m: pos_err.value(),
    }
}

/// The planning results of the record, in order.
fn plan_rows<'a>(recs: &[&'a Record]) -> Vec<PlanRow<'a>> {
    recs.iter()
        .filter_map(|r| match r {
            Record::PlanResult {
                t,
                latency_ms,
                outcome,
                sites,
                manoeuvre,
                predicted_max_pdop,
                stats,
                ..
            } => Some(PlanRow {
                t: *t,
                latency_ms: *latency_ms,
                outcome,
                manoeuvre: *manoeuvre,
                sites,
                predicted_max_pdop: *predicted_max_pdop,
                stats: stats.as_ref(),
            }),
            _ => None,
        })
        .collect()
}

/// The anchors of the flight: surveyed, then dropped with their drop estimate and any
/// correction; with the counts of drops and corrections.
fn anchor_reports(scen: &Scenario, events: &[&Event]) -> (Vec<AnchorReport>, usize, usize) {
    let mut anchors: Vec<AnchorReport> = scen
        .anchors
        .iter()
        .map(|a| AnchorReport::surveyed(a.id.to_string(), a.position.x, a.position.y))
        .collect();
    let mut corrected = 0usize;
    let mut dropped = 0usize;
    for e in events {
        let Event::Dropped {
            t,
            id: label,
            estimate,
            ..
        } = e
        else {
            continue;
        };
        dropped += 1;
        // The address it answered to: learned (bound by its drop estimate) or re-bound.
        let id = events
            .iter()
            .find_map(|b| match b {
                Event::AnchorBound {
                    id, estimate: at, ..
                } if at == estimate => Some(id),
                Event::AnchorRebound { listed, id, .. } if listed == label => Some(id),
                _ => None,
            })
            .unwrap_or(label);
        let (ex, ey) = (estimate[0], estimate[1]);
        let corr = events.iter().find_map(|c| match c {
            Event::OffsetCorrected { id: cid, delta, .. } if cid == id => {
                Some((ex - delta[0], ey - delta[1]))
            }
            _ => None,
        });
        corrected += usize::from(corr.is_some());
        anchors.push(AnchorReport::dropped(
            id.to_string(),
            corr.unwrap_or((ex, ey)),
            (ex, ey),
            corr,
            Some(*t),
        ));
    }
    (anchors, dropped, corrected)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// UWB fixes and setpoints per second of mission time, with heartbeat-loss intervals as
/// bands: the link health at a glance.
fn rates_chart(fixes: &[FixRow], setpoints: &[f64], duration: f64, recs: &[&Record]) -> String {
    let t0 = fixes.first().map_or(0.0, |x| x.t);
    let bins = (duration.max(1.0).ceil() as usize).min(100_000);
    let per_second = |ts: &mut dyn Iterator<Item = f64>| {
        let mut n = vec![0.0; bins + 1];
        for t in ts {
            let k = (t - t0).floor();
            if k >= 0.0 && (k as usize) <= bins {
                n[k as usize] += 1.0;
            }
        }
        n.iter()
            .enumerate()
            .map(|(k, c)| (t0 + k as f64 + 0.5, *c))
            .collect::<Vec<_>>()
    };
    let mut bands = Vec::new();
    let mut lost_at: Option<f64> = None;
    for r in recs {
        let t = r.t().unwrap_or(0.0);
        match r.link_event() {
            Some(LinkEvent::HeartbeatLost) => lost_at = Some(t),
            Some(LinkEvent::HeartbeatBack) => {
                if let Some(a) = lost_at.take() {
                    bands.push(Band {
                        x0: a,
                        x1: t,
                        color: "#fcd0d0".into(),
                        name: "heartbeat lost".into(),
                    });
                }
            }
            _ => {}
        }
    }
    if let Some(a) = lost_at {
        bands.push(Band {
            x0: a,
            x1: t0 + duration,
            color: "#fcd0d0".into(),
            name: "heartbeat lost".into(),
        });
    }
    LineChart {
        title: "UWB fixes and setpoints per second".into(),
        x_label: "mission time [s]".into(),
        y_label: "per second".into(),
        series: vec![
            Series {
                name: "UWB fixes".into(),
                color: "#1a73e8".into(),
                points: per_second(&mut fixes.iter().map(|x| x.t)),
            },
            Series {
                name: "setpoints sent".into(),
                color: "#188038".into(),
                points: per_second(&mut setpoints.iter().copied()),
            },
        ],
        hlines: Vec::new(),
        bands,
        y_range: Some((0.0, 25.0)),
    }
    .render(900.0, 240.0)
}

/// Everything the report page shows.
struct Page<'a> {
    s: &'a Summary,
    anchors: &'a [AnchorReport],
    map: &'a str,
    chart: &'a str,
    rates: &'a str,
    lat: &'a [f64],
    plans: &'a [PlanRow<'a>],
    links: &'a [(f64, String)],
    truth_anchors: &'a [(String, f64, f64)],
    tracks: &'a [anchor_tracks::AnchorTrack],
    panels: Option<&'a str>,
}

fn render_html(p: &Page) -> String {
    let (s, lat) = (p.s, p.lat);
    let mut h = String::new();
    let _ = write!(
        h,
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>ganpd flight review: {}</title>\
<style>body{{font-family:system-ui,sans-serif;margin:24px;color:#202124;max-width:960px}}\
table{{border-collapse:collapse;margin:8px 0 20px}}td,th{{border:1px solid #dadce0;padding:4px 10px;text-align:left}}\
th{{background:#f1f3f4}}h1{{font-size:22px}}h2{{font-size:17px;margin-top:28px}}.warn{{color:#b3261e}}\
td.n{{text-align:right;font-variant-numeric:tabular-nums}}</style></head><body>",
        esc(&s.scenario)
    );
    let _ = write!(
        h,
        "<h1>Flight review: {}</h1><p>seed {} · {} · {} restart(s){}{}</p>",
        esc(&s.scenario),
        s.seed,
        if s.finished {
            "mission finished"
        } else {
            "<span class=\"warn\">mission not finished</span>"
        },
        s.restarts,
        if s.truth.is_some() {
            " · SITL flight: the simulator's truth is shown beside the estimate"
        } else {
            ""
        },
        if s.bad_lines > 0 {
            format!(
                " · <span class=\"warn\">{} unreadable line(s): the log was cut short</span>",
                s.bad_lines
            )
        } else {
            String::new()
        }
    );
    let above = |t: f64| {
        if t > 0.0 {
            format!("<span class=\"warn\">{t:.1} s</span>")
        } else {
            "0 s".to_string()
        }
    };
    let mut rows = vec![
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
            "Max PDoP (anchor map at the estimate)",
            format!(
                "{:.3} (p^m {}; fix's own ranges {:.3})",
                s.max_pdop, s.pdop_max, s.max_fix_pdop
            ),
        ),
        (
            "Time with PDoP above p^m",
            format!(
                "{} (from the {}){}",
                above(s.time_above_limit_s),
                if s.time_above_limit_source == "truth" {
                    "simulator's truth"
                } else {
                    "anchor map"
                },
                if s.time_above_limit_source == "truth" {
                    format!("; the daemon believed {:.1} s", s.map_time_above_limit_s)
                } else {
                    String::new()
                }
            ),
        ),
    ];
    if let Some(t) = &s.truth {
        rows.push((
            "Truth (SITL)",
            format!(
                "max PDoP {:.3}, {:.1} m flown, position error RMS {:.3} m, anchors in use vs true RMS {:.3} m",
                t.max_pdop, t.distance_m, t.position_error_rms_m, t.anchor_error_rms_m
            ),
        ));
    }
    rows.extend([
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
            format!(
                "{} setpoints, longest gap {:.2} s; {} heartbeat loss(es)",
                s.setpoints, s.setpoint_max_gap_s, s.heartbeat_losses
            ),
        ),
    ]);
    h.push_str("<h2>Summary</h2><table>");
    for (k, v) in rows {
        let _ = write!(h, "<tr><th>{k}</th><td>{v}</td></tr>");
    }
    h.push_str("</table><h2>Map</h2><p>Planned path, estimated trajectory, surveyed and dropped anchors (drop estimate and corrected position), PDoP levels of the final anchor set as the daemon knows it.</p>");
    h.push_str(p.map);
    h.push_str("<h2>PDoP over time</h2><p>The anchor map's PDoP at the estimate (the subset the tag ranges to) is what the planner and the PDoP failsafe judge; the fix's own PDoP includes epochs with a range missing.</p>");
    h.push_str(p.chart);
    h.push_str("<h2>Dropped anchors and offset corrections</h2><p>The position in use is the joint estimator's last (with its 1-sigma radius, the root of its covariance's trace) or the offset-corrected one; without either, the drop estimate.</p><table><tr><th>id</th><th>t [s]</th><th>drop estimate [m]</th><th>corrected [m]</th><th>correction [m]</th><th>sigma [m]</th>");
    if !p.truth_anchors.is_empty() {
        h.push_str(
            "<th>true position [m]</th><th>error of the estimate [m]</th><th>error in use [m]</th>",
        );
    }
    h.push_str("</tr>");
    for a in p.anchors.iter().filter(|a| a.deployed) {
        let (ex, ey) = (a.x_est.unwrap_or(a.x), a.y_est.unwrap_or(a.y));
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"n\">{:.1}</td><td class=\"n\">{ex:.2}, {ey:.2}</td><td class=\"n\">{}</td><td class=\"n\">{}</td>",
            esc(&a.id),
            a.t.unwrap_or(0.0),
            match (a.x_corr, a.y_corr) {
                (Some(x), Some(y)) => format!("{x:.2}, {y:.2}"),
                _ => "-".into(),
            },
            match (a.x_corr, a.y_corr) {
                (Some(x), Some(y)) =>
                    format!("{:.3}", ((x - ex).powi(2) + (y - ey).powi(2)).sqrt()),
                _ => "-".into(),
            }
        );
        match p
            .tracks
            .iter()
            .find(|t| t.id == a.id)
            .and_then(|t| t.sigma_m())
        {
            Some(s) => {
                let _ = write!(h, "<td class=\"n\">{s:.3}</td>");
            }
            None => h.push_str("<td>-</td>"),
        }
        if !p.truth_anchors.is_empty() {
            match p.truth_anchors.iter().find(|t| t.0 == a.id) {
                Some((_, tx, ty)) => {
                    let _ = write!(
                        h,
                        "<td class=\"n\">{tx:.2}, {ty:.2}</td><td class=\"n\">{:.3}</td><td class=\"n\">{:.3}</td>",
                        ((ex - tx).powi(2) + (ey - ty).powi(2)).sqrt(),
                        ((a.x - tx).powi(2) + (a.y - ty).powi(2)).sqrt()
                    );
                }
                None => h.push_str("<td>-</td><td>-</td><td>-</td>"),
            }
        }
        h.push_str("</tr>");
    }
    h.push_str("</table>");
    if let Some(panels) = p.panels {
        h.push_str("<h2>Dropped anchors over time</h2><p>Each dropped anchor's estimate as the map held it (the record's <code>anchors</code> rows), centred on its last estimate; the label gives the panel's half-width and, in SITL, the last estimate's error.</p>");
        h.push_str(panels);
    }
    planner_section(&mut h, lat, p.plans);
    h.push_str("<h2>Link health</h2>");
    h.push_str(p.rates);
    if !p.links.is_empty() {
        h.push_str("<table><tr><th>t [s]</th><th>link and serial events</th></tr>");
        let shown = 60;
        for (t, w) in p.links.iter().take(shown) {
            let _ = write!(h, "<tr><td class=\"n\">{t:.1}</td><td>{}</td></tr>", esc(w));
        }
        if p.links.len() > shown {
            let _ = write!(
                h,
                "<tr><td></td><td>... {} more (ganpd export --csv)</td></tr>",
                p.links.len() - shown
            );
        }
        h.push_str("</table>");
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

/// The planner section: latency figures and one row per planning result.
fn planner_section(h: &mut String, lat: &[f64], plans: &[PlanRow]) {
    h.push_str("<h2>Planner</h2>");
    if lat.is_empty() {
        h.push_str("<p>No planning call.</p>");
    } else {
        let _ = write!(
            *h,
            "<p>{} calls: min {:.1} ms, median {:.1} ms, 90 % {:.1} ms, max {:.1} ms (core time: simulated milliseconds in SITL).</p>",
            lat.len(),
            lat[0],
            lat[lat.len() / 2],
            lat[(lat.len() * 9 / 10).min(lat.len() - 1)],
            lat[lat.len() - 1]
        );
        h.push_str("<table><tr><th>t [s]</th><th>latency [ms]</th><th>outcome</th><th>manoeuvre</th><th>sites</th><th>predicted max PDoP</th><th>GA runs</th><th>generations</th><th>evaluations</th><th>fitness</th></tr>");
        for q in plans {
            let sites: Vec<String> = q
                .sites
                .iter()
                .map(|x| format!("({:.1}, {:.1})", x[0], x[1]))
                .collect();
            let num = |v: Option<f64>, d: usize| {
                v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into())
            };
            let st = q.stats;
            let _ = write!(
                *h,
                "<tr><td class=\"n\">{:.1}</td><td class=\"n\">{:.1}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td></tr>",
                q.t,
                q.latency_ms,
                esc(q.outcome),
                esc(&q.manoeuvre.map_or("-".to_string(), |m| format!("{m:?}"))),
                esc(&sites.join(" ")),
                num(q.predicted_max_pdop, 3),
                num(st.map(|s| f64::from(s.ga_runs)), 0),
                num(st.map(|s| f64::from(s.generations)), 0),
                num(st.map(|s| s.evaluations as f64), 0),
                num(st.map(|s| s.fitness), 3),
            );
        }
        h.push_str("</table>");
    }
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
/// `fixes.csv` (t, x, y, sigma_x, sigma_y, cov_xy, pdop, map_pdop, anchors, rejected), `events.csv`
/// (t, kind, what), `plans.csv` (t, id, latency_ms, outcome, sites, predicted_max_pdop,
/// evaluations), `setpoints.csv` (t, x, y, z) and `ranges.csv` (t, id, range_m, one row per
/// range). Returns the rows written per file, in that order.
pub fn export_csv(log: &Path, dir: &Path) -> Result<[usize; 5], String> {
    let file = record::read_file(log)?;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut fixes = String::from("t,x,y,sigma_x,sigma_y,cov_xy,pdop,map_pdop,anchors,rejected\n");
    let mut events = String::from("t,kind,what\n");
    let mut plans = String::from("t,id,latency_ms,outcome,sites,predicted_max_pdop,evaluations\n");
    let mut setpoints = String::from("t,x,y,z\n");
    let mut ranges = String::from("t,id,range_m\n");
    let mut n = [0usize; 5];
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for r in file.iter() {
        match r {
            Record::Fix {
                t,
                x,
                y,
                sigma_x,
                sigma_y,
                cov_xy,
                pdop,
                map_pdop,
                anchors,
                rejected,
            } => {
                n[0] += 1;
                let _ = writeln!(
                    fixes,
                    "{t},{x},{y},{sigma_x},{sigma_y},{cov_xy},{pdop},{},{anchors},{rejected}",
                    map_pdop.unwrap_or(f64::NAN)
                );
            }
            Record::PlanResult {
                t,
                id,
                latency_ms,
                outcome,
                sites,
                predicted_max_pdop,
                stats,
                ..
            } => {
                n[2] += 1;
                let sites = serde_json::to_string(sites).unwrap_or_default();
                let _ = writeln!(
                    plans,
                    "{t},{id},{latency_ms},{},{},{},{}",
                    q(outcome),
                    q(&sites),
                    predicted_max_pdop.unwrap_or(f64::NAN),
                    stats.as_ref().map_or(0, |s| s.evaluations)
                );
            }
            Record::Setpoint { t, x, y, z } => {
                n[3] += 1;
                let _ = writeln!(setpoints, "{t},{x},{y},{z}");
            }
            Record::Ranges { t, ranges: rs } => {
                for (id, range) in rs {
                    n[4] += 1;
                    let _ = writeln!(ranges, "{t},{id},{range}");
                }
            }
            // Inputs of a plan and the anchor map: in the record (and MCAP), not a time series.
            Record::Start { .. } | Record::PlanRequest { .. } | Record::Anchors { .. } => {}
            Record::Mission { event } => {
                n[1] += 1;
                let what = serde_json::to_string(event).unwrap_or_default();
                let _ = writeln!(events, "{},mission,{}", event.t(), q(&what));
            }
            other => {
                n[1] += 1;
                let what = match other {
                    Record::NoFix { reason: w, .. }
                    | Record::SerialInput { what: w, .. }
                    | Record::MavlinkInput { what: w, .. }
                    | Record::Link { what: w, .. }
                    | Record::Failsafe { what: w, .. } => w.clone(),
                    _ => link_text(other)
                        .map(|(_, w)| w)
                        .unwrap_or_else(|| serde_json::to_string(other).unwrap_or_default()),
                };
                let t = other.t().unwrap_or(f64::NAN);
                let _ = writeln!(events, "{t},{},{}", other.kind(), q(&what));
            }
        }
    }
    for (file, body) in [
        ("fixes.csv", &fixes),
        ("events.csv", &events),
        ("plans.csv", &plans),
        ("setpoints.csv", &setpoints),
        ("ranges.csv", &ranges),
    ] {
        let p = dir.join(file);
        std::fs::write(&p, body).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    Ok(n)
}
