//! `ganpd simulate`: a whole mission flown kinematically, faster than real time.
//!
//! The truth (drone position, true anchor sites) lives here; the mission state machine sees
//! only ranges, exactly as on the drone: slant ranges drawn from the ranging model at 10 Hz,
//! bias-corrected and projected by the fusion, WLS fixes, drops at the estimated position, the
//! offset estimated afterwards. The planner sees only believed anchor positions; PDoP is judged
//! here on the true sites. The flight controller is a point mass that flies its *estimated*
//! position to the setpoint at the cruise speed.

pub mod metrics;
pub mod rehearsal;

use crate::math::geometry::Vec2;
use crate::math::pdop::{Selection, capped, selected_pdop};
use crate::mission::scenario::Scenario;
use crate::mission::setup::{PlannerChoice, anchor_map, mission_config, planner_for};
use crate::mission::{EndAction, Event, Mission, MissionConfig, Output, State};
use crate::nav::anchors::{OffsetStatus, fmt_id};
use crate::nav::fusion::RangeSample;
use crate::planner::{self, PlanOutcome};
use metrics::{Rms, TruthTrack};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::time::Instant;

/// Simulation options.
#[derive(Debug, Clone)]
pub struct SimOptions {
    /// Planner.
    pub planner: PlannerChoice,
    /// Seed of the ranging noise and the planner.
    pub seed: u64,
    /// Simulation step (the UWB period), seconds.
    pub dt: f64,
    /// End action at the last path point.
    pub end_action: EndAction,
    /// Ranges without noise (their calibrated bias kept): the rehearsal's flight.
    pub noise_free: bool,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            planner: PlannerChoice::Ganp,
            seed: 1,
            dt: 0.1,
            end_action: EndAction::Land,
            noise_free: false,
        }
    }
}

/// One anchor of the report (the JSON contract of `ganpd simulate --json`).
#[derive(Debug, Clone, Serialize)]
pub struct AnchorReport {
    pub id: String,
    /// True position.
    pub x: f64,
    pub y: f64,
    /// Believed position at the drop (dropped anchors only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x_est: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y_est: Option<f64>,
    /// Position after the offset correction, if it was made.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub x_corr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub y_corr: Option<f64>,
    pub deployed: bool,
    /// Drop time, seconds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t: Option<f64>,
}

impl AnchorReport {
    /// An anchor with no drop estimate (surveyed, or released but not in the map), at `x, y`.
    pub fn surveyed(id: String, x: f64, y: f64) -> Self {
        Self {
            id,
            x,
            y,
            x_est: None,
            y_est: None,
            x_corr: None,
            y_corr: None,
            deployed: false,
            t: None,
        }
    }

    /// A dropped anchor at `x, y` (true, or believed where no truth is known), with the
    /// believed position at the drop, the corrected position if any, and the drop time.
    pub fn dropped(
        id: String,
        (x, y): (f64, f64),
        estimate: (f64, f64),
        corrected: Option<(f64, f64)>,
        t: Option<f64>,
    ) -> Self {
        Self {
            id,
            x,
            y,
            x_est: Some(estimate.0),
            y_est: Some(estimate.1),
            x_corr: corrected.map(|c| c.0),
            y_corr: corrected.map(|c| c.1),
            deployed: true,
            t,
        }
    }
}

/// Mission figures.
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    pub anchors_deployed: usize,
    /// True distance flown, metres.
    pub distance_m: f64,
    /// Largest true PDoP along the trajectory (the scenario's selection of the anchors on the
    /// ground: the best 4, or the nearest 4 a DWM1001 ranges to).
    pub max_pdop: f64,
    /// Trajectory rows whose true PDoP exceeds pdop_max.
    pub violations: usize,
    pub planning_ms_total: f64,
    pub planning_ms_max: f64,
    /// Every waypoint reached.
    pub completed: bool,
    pub mission_time_s: f64,
    pub planning_calls: usize,
    /// RMS of |estimated - true| position over the trajectory, metres.
    pub position_error_rms_m: f64,
    /// RMS of the dropped anchors' map error (believed minus true) at the end, metres.
    pub anchor_error_rms_m: f64,
    /// RMS of the drop errors before any correction, metres.
    pub drop_error_rms_m: f64,
    /// Dropped anchors whose offset was corrected.
    pub offsets_corrected: usize,
    /// Epochs without a fix.
    pub fix_failures: usize,
}

/// The report (the JSON contract; extra keys beyond the are documented in README).
#[derive(Debug, Clone, Serialize)]
pub struct SimReport {
    pub scenario: String,
    pub planner: String,
    pub seed: u64,
    pub pdop_max: f64,
    /// The selection the tag made and the planner assumed (`best` or `nearest`).
    pub selection: Selection,
    pub anchors: Vec<AnchorReport>,
    /// `[t_s, x_m, y_m]`, true positions.
    pub trajectory: Vec<[f64; 3]>,
    /// `[t_s, true PDoP, PDoP of the fix]` per trajectory row.
    pub pdop: Vec<[f64; 3]>,
    /// The path points q_i.
    pub path: Vec<[f64; 2]>,
    pub metrics: Metrics,
    /// Why the mission did not complete, if it did not.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    pub events: Vec<Event>,
}

impl SimReport {
    /// "completed", or "not completed: <reason>".
    pub fn completion(&self) -> String {
        if self.metrics.completed {
            "completed".into()
        } else {
            format!(
                "not completed: {}",
                self.reason.as_deref().unwrap_or("unknown")
            )
        }
    }
}

struct TrueAnchor {
    id: u16,
    pos: Vec2,
    z: f64,
}

/// The ids of the true anchors the tag ranges to at `pos`: every one within rho^m, or the 4
/// nearest of them under the scenario's `nearest` selection.
fn heard_anchors(truth: &[TrueAnchor], pos: Vec2, s: &Scenario) -> Vec<u16> {
    let mut near: Vec<(f64, u16)> = truth
        .iter()
        .map(|a| ((pos - a.pos).norm(), a.id))
        .filter(|(d, _)| *d <= s.range_max_m)
        .collect();
    if s.selection == Selection::Nearest {
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(4);
    }
    near.into_iter().map(|(_, id)| id).collect()
}

/// Fly the scenario.
pub fn simulate(s: &Scenario, opts: &SimOptions) -> SimReport {
    simulate_with(s, opts, &mut |_, _| {}, &mut |_| true)
}

/// Fly the scenario, showing every planning call and its outcome to `on_plan`, and asking
/// `drop_ok` whether each release succeeds (a test's fault injection; `simulate` says yes).
pub fn simulate_with(
    s: &Scenario,
    opts: &SimOptions,
    on_plan: &mut dyn FnMut(&planner::PlanRequest, &PlanOutcome),
    drop_ok: &mut dyn FnMut(u16) -> bool,
) -> SimReport {
    // The offline yardstick plans the whole path before take-off: that is its planning time.
    let started = Instant::now();
    let kind = planner_for(s, opts.planner);
    let preflight_ms = started.elapsed().as_secs_f64() * 1e3;
    let mut cfg = mission_config(s, kind, opts.seed, opts.end_action.clone());
    let rehearsal = rehearsal::apply(s, &mut cfg);
    fly(s, cfg, opts, preflight_ms, rehearsal, on_plan, drop_ok)
}

/// Fly the scenario with `kind` as given, no rehearsal (`ganpd fewest` flies the sites its
/// search found with the offline planner's kind).
pub fn simulate_kind(s: &Scenario, kind: planner::PlannerKind, opts: &SimOptions) -> SimReport {
    let cfg = mission_config(s, kind, opts.seed, opts.end_action.clone());
    fly(s, cfg, opts, 0.0, None, &mut |_, _| {}, &mut |_| true)
}

/// Fly `s` with the mission configuration `cfg` (its planner as given); `rehearsal`, if one
/// chose that planner, is told to the mission before take-off.
fn fly(
    s: &Scenario,
    cfg: MissionConfig,
    opts: &SimOptions,
    preflight_ms: f64,
    rehearsal: Option<rehearsal::Rehearsal>,
    on_plan: &mut dyn FnMut(&planner::PlanRequest, &PlanOutcome),
    drop_ok: &mut dyn FnMut(u16) -> bool,
) -> SimReport {
    let mut mission = Mission::new(cfg, anchor_map(s));
    if let Some(r) = &rehearsal {
        mission.rehearsed(r.flown, r.runs.clone(), r.ms);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut truth: Vec<TrueAnchor> = s
        .anchors
        .iter()
        .map(|a| TrueAnchor {
            id: a.id.0,
            pos: a.position,
            z: a.z,
        })
        .collect();
    let mut drops: Vec<(u16, f64)> = Vec::new();
    let mut pos = s.waypoints[0];
    let mut target = pos;
    let mut t = 0.0;
    let mut trajectory = Vec::new();
    let mut pdop_rows = Vec::new();
    let mut events = Vec::new();
    let (mut plan_total, mut plan_max, mut plan_calls) = if opts.planner == PlannerChoice::Offline {
        (preflight_ms, preflight_ms, 1usize)
    } else {
        (0.0f64, 0.0f64, 0usize)
    };
    let mut track = TruthTrack::new(s.pdop_max);
    let (mut pos_err, mut fix_failures) = (Rms::default(), 0usize);
    let path_len = crate::math::geometry::arc_length(mission.path());
    // Generous: the path twice over at cruise speed, plus detours and planning holds.
    let t_max = 60.0 + 6.0 * path_len / s.speed_m_s;
    let mut ranges = Vec::with_capacity(16);
    let mut last_fix: Option<Vec2> = None;
    let mut reason = None;
    loop {
        // The tag: slant ranges to every true anchor within rho^m (the paper's model), or to
        // the 4 nearest of them (a DWM1001).
        ranges.clear();
        let heard = heard_anchors(&truth, pos, s);
        for a in truth.iter().filter(|a| heard.contains(&a.id)) {
            let h = (pos - a.pos).norm();
            let d = (h * h + (s.altitude_m - a.z).powi(2)).sqrt();
            ranges.push(RangeSample {
                id: a.id,
                range_m: if opts.noise_free {
                    (d + s.ranging.bias_at(d)).max(0.0)
                } else {
                    s.ranging.sample(d, &mut rng)
                },
            });
        }
        if mission.handle_ranges(t, &ranges, s.altitude_m).is_err() {
            fix_failures += 1;
        }
        let est = mission.fix().map(|f| f.fix.position);
        if let Some(e) = est {
            last_fix = Some(e);
            pos_err.add_between(e, pos);
        }
        // Drain the mission's outputs; planning and drops take no simulated time.
        while let Some(out) = mission.poll_output() {
            match out {
                Output::Setpoint(p) => target = p,
                Output::Plan(req) => {
                    let started = Instant::now();
                    let outcome: PlanOutcome = planner::plan(&req);
                    let ms = started.elapsed().as_secs_f64() * 1e3;
                    plan_total += ms;
                    plan_max = plan_max.max(ms);
                    plan_calls += 1;
                    on_plan(&req, &outcome);
                    mission.handle_plan(t, outcome);
                }
                Output::Drop { id, .. } => {
                    let ok = drop_ok(id);
                    if ok {
                        truth.push(TrueAnchor { id, pos, z: 0.0 });
                        drops.push((id, t));
                    }
                    mission.handle_drop_ack(t, id, ok);
                }
                Output::Land => {}
                Output::Event(e) => events.push(e),
            }
        }
        let true_pts: Vec<Vec2> = truth.iter().map(|a| a.pos).collect();
        let p_true = selected_pdop(&true_pts, pos, s.range_max_m, s.selection);
        let p_fix = mission.fix().map_or(f64::INFINITY, |f| f.pdop);
        trajectory.push([t, pos.x, pos.y]);
        pdop_rows.push([t, capped(p_true), capped(p_fix)]);
        track.row(t, true, p_true, p_true);
        match mission.state() {
            State::Finished => break,
            State::Failed => {
                reason = mission.failure().map(str::to_string);
                break;
            }
            _ => {}
        }
        if t > t_max {
            reason = Some(format!(
                "mission not finished after {t_max:.0} s of simulated time"
            ));
            break;
        }
        // The flight controller flies its estimate to the setpoint.
        let belief = last_fix.unwrap_or(pos);
        let d = target - belief;
        let step = d.norm().min(s.speed_m_s * opts.dt);
        if step > 1e-12 {
            let mv = d / d.norm() * step;
            pos += mv;
            track.moved(step);
        }
        t += opts.dt;
    }
    let completed = mission.state() == State::Finished;
    let map = mission.map();
    let mut anchors = Vec::new();
    let (mut anchor_err, mut drop_err) = (Rms::default(), Rms::default());
    let mut corrected = 0;
    for a in &truth {
        let entry = map.index_of(a.id).map(|k| &map.anchors()[k]);
        match entry.and_then(|e| e.dropped.as_ref().map(|d| (e, d))) {
            Some((e, d)) => {
                let corr = matches!(d.status, OffsetStatus::Corrected { .. });
                corrected += usize::from(corr);
                anchor_err.add_between(e.position, a.pos);
                drop_err.add_between(d.estimate, a.pos);
                anchors.push(AnchorReport::dropped(
                    fmt_id(a.id),
                    (a.pos.x, a.pos.y),
                    (d.estimate.x, d.estimate.y),
                    corr.then_some((e.position.x, e.position.y)),
                    Some(d.t),
                ));
            }
            None => anchors.push(AnchorReport::surveyed(fmt_id(a.id), a.pos.x, a.pos.y)),
        }
    }
    let deployed = drops.len();
    SimReport {
        scenario: s.name.clone(),
        planner: opts.planner.name().into(),
        seed: opts.seed,
        pdop_max: s.pdop_max,
        selection: s.selection,
        anchors,
        trajectory,
        pdop: pdop_rows,
        path: mission.path().iter().map(|p| [p.x, p.y]).collect(),
        metrics: Metrics {
            anchors_deployed: deployed,
            distance_m: track.distance_m,
            max_pdop: track.max_pdop(),
            violations: track.rows_above,
            planning_ms_total: plan_total,
            planning_ms_max: plan_max,
            completed,
            mission_time_s: t,
            planning_calls: plan_calls,
            position_error_rms_m: pos_err.value(),
            anchor_error_rms_m: anchor_err.value(),
            drop_error_rms_m: drop_err.value(),
            offsets_corrected: corrected,
            fix_failures,
        },
        reason,
        events,
    }
}

/// `planner`, and the planner its rehearsal chose to fly if one did (`events`: the mission's).
pub fn planner_flown(planner: &str, events: &[Event]) -> String {
    events
        .iter()
        .find_map(|e| match e {
            Event::Rehearsed { flown, .. } => Some(format!("{planner}, rehearsed: {flown} flown")),
            _ => None,
        })
        .unwrap_or_else(|| planner.to_string())
}

/// A one-screen summary of a report.
pub fn summary(r: &SimReport) -> String {
    let m = &r.metrics;
    let mut s = format!(
        "scenario {} planner {} selection {} seed {}: {}\n",
        r.scenario,
        planner_flown(&r.planner, &r.events),
        r.selection.name(),
        r.seed,
        r.completion()
    );
    s += &format!(
        "  anchors deployed {:>3}   distance {:>7.1} m   mission time {:>6.1} s\n",
        m.anchors_deployed, m.distance_m, m.mission_time_s
    );
    s += &format!(
        "  max PDoP (true) {:>5.3} (limit {:.2})   rows above the limit {}\n",
        m.max_pdop, r.pdop_max, m.violations
    );
    s += &format!(
        "  planning: {} calls, {:.1} ms total, {:.1} ms worst\n",
        m.planning_calls, m.planning_ms_total, m.planning_ms_max
    );
    s += &format!(
        "  position error RMS {:.3} m; drop error RMS {:.3} m, map error after correction {:.3} m ({} of {} corrected)\n",
        m.position_error_rms_m,
        m.drop_error_rms_m,
        m.anchor_error_rms_m,
        m.offsets_corrected,
        m.anchors_deployed
    );
    s
}
