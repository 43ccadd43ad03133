//! The report of a SITL flight: the simulator's truth against the daemon's belief and its
//! flight record, and the truth sidecar `ganpd review` reads.

use super::faults::FaultKind;
use super::run::{DaemonFigures, SitlOptions, SitlReport};
use super::world::{TruthRows, World};
use crate::addr::ShortAddr;
use crate::daemon::state::Snapshot;
use crate::math::geometry::Vec2;
use crate::nav::anchors::{fmt_id, parse_id};
use crate::record::{Record, TruthRecord};
use crate::sim::metrics::Rms;
use crate::sim::{AnchorReport, Metrics, SimReport};
use std::path::{Path, PathBuf};

/// How a flight ended, and what the runner saw of it.
pub(super) struct Ended {
    pub(super) reason: Option<String>,
    pub(super) end_t: f64,
    /// The daemon's last state (its state file).
    pub(super) snapshot: Option<Snapshot>,
    pub(super) starts: usize,
    pub(super) handbacks: usize,
    pub(super) airborne_at: Option<f64>,
    pub(super) landing_at: Option<f64>,
    pub(super) rows: TruthRows,
    pub(super) path: Vec<Vec2>,
    pub(super) flight_log: PathBuf,
    pub(super) paused_wall_s: f64,
    pub(super) speedup: f64,
    pub(super) wall_s: f64,
    /// The daemon's acceptance radius, metres.
    pub(super) acceptance_m: f64,
}

/// The report of a flight: the simulator's truth against the daemon's belief and record.
pub(super) fn report(o: &SitlOptions, w: &World, e: Ended) -> Result<SitlReport, String> {
    let Ended {
        mut reason,
        end_t,
        snapshot,
        starts,
        handbacks,
        airborne_at,
        landing_at,
        rows,
        path: path_pts,
        flight_log,
        paused_wall_s,
        speedup,
        wall_s,
        acceptance_m,
    } = e;
    let s = &o.scenario;
    let v = &w.vehicle;
    let completed = reason.is_none() && v.companion_state == Some(crate::mission::State::Finished);
    if reason.is_none() && !completed {
        reason = Some(format!(
            "the daemon ended in state {}",
            v.companion_state.map_or("-", |s| s.name())
        ));
    }
    // The daemon's belief about every anchor, from its state file.
    let dropped: Vec<crate::daemon::state::DroppedRecord> = snapshot
        .as_ref()
        .map(|s| s.dropped.clone())
        .unwrap_or_default();
    let mut anchors = Vec::new();
    let (mut drop_err, mut map_err, mut corrected) = (Rms::default(), Rms::default(), 0usize);
    let (mut bound_err, mut ambiguous_errors) = (Rms::default(), Vec::new());
    let mut bound_ids = Vec::new();
    for (id, a) in &w.truth {
        let rec = dropped.iter().find(|r| parse_id(&r.id) == Some(*id));
        if let Some(r) = rec {
            let corr = matches!(
                r.offset,
                crate::nav::anchors::OffsetStatus::Corrected { .. }
                    | crate::nav::anchors::OffsetStatus::Joint
            );
            corrected += usize::from(corr);
            let truth = Vec2::new(a[0], a[1]);
            let in_map = Vec2::new(r.position[0], r.position[1]);
            drop_err.add_between(Vec2::new(r.estimate[0], r.estimate[1]), truth);
            map_err.add_between(in_map, truth);
            if r.ambiguous {
                ambiguous_errors.push((r.id.clone(), (in_map - truth).norm()));
            } else {
                bound_err.add_between(in_map, truth);
                bound_ids.push(*id);
            }
            anchors.push(AnchorReport::dropped(
                fmt_id(*id),
                (a[0], a[1]),
                (r.estimate[0], r.estimate[1]),
                corr.then_some((r.position[0], r.position[1])),
                Some(r.t),
            ));
        } else {
            // Released by the vehicle but not in the daemon's map (a lost drop), or surveyed.
            let released = v.released().iter().find(|r| r.id == *id);
            anchors.push(AnchorReport {
                deployed: released.is_some(),
                t: released.map(|r| r.t),
                ..AnchorReport::surveyed(fmt_id(*id), a[0], a[1])
            });
        }
    }
    let bound = map_bound(w);
    let map_bound_rms_m = bound.rms_m(&bound_ids);
    // At the fixes the vehicle received (each sent within the 0.1 s of its epoch).
    let position_bound = bound.position_rms_at(v.vision_samples.iter().map(|s| s.0), 0.1);
    let no_anchor_forgotten = v
        .released()
        .iter()
        .all(|r| dropped.iter().any(|d| parse_id(&d.id) == Some(r.id)));
    let (bound_right, wrong_bindings, ambiguous_ids) = bindings(&dropped, v.released());
    let in_force = |t: f64| {
        v.setpoint_changes
            .iter()
            .take_while(|(at, _)| *at <= t)
            .last()
            .map(|(_, q)| *q)
    };
    let takeovers = o
        .faults
        .iter()
        .filter_map(|f| match f.kind {
            FaultKind::PilotTakeover { duration_s } => {
                let handback = v
                    .handback_times
                    .iter()
                    .copied()
                    .find(|t| *t >= f.at_s + duration_s);
                let before = in_force(f.at_s - 1e-6);
                // The target the mission resumed with: the one in force at some moment of the
                // 1.5 s after the handback (it re-engages within them) that matches the one
                // before, if any; else the one in force at their end. A target reached
                // within them is passed on legitimately, so the end alone does not tell.
                let after = handback.and_then(|t| {
                    let window = v
                        .setpoint_changes
                        .iter()
                        .filter(|(at, _)| *at > t && *at <= t + 1.5)
                        .map(|(_, q)| *q);
                    std::iter::once(in_force(t))
                        .flatten()
                        .chain(window)
                        .find(|q| Some(*q) == before)
                        .or_else(|| in_force(t + 1.5))
                });
                let handback_off_m = handback.zip(before).and_then(|(t, b)| {
                    rows.trajectory
                        .iter()
                        .find(|r| r[0] >= t)
                        .map(|r| (r[1] - b[0]).hypot(r[2] - b[1]))
                });
                Some(super::run::Takeover {
                    at_s: f.at_s,
                    handback_s: handback,
                    before,
                    after,
                    handback_off_m,
                })
            }
            _ => None,
        })
        .collect();
    let log = crate::record::read_file(&flight_log).unwrap_or_else(|_| crate::record::Log {
        records: Vec::new(),
        unread: Vec::new(),
    });
    let lat: Vec<f64> = log
        .iter()
        .filter_map(|r| match r {
            Record::PlanResult { latency_ms, .. } => Some(latency_ms / speedup),
            _ => None,
        })
        .collect();
    let planner = log
        .iter()
        .find_map(|r| match r {
            Record::Start {
                config: Some(c), ..
            } => Some(crate::mission::setup::PlannerChoice::from(c.mission.planner).name()),
            _ => None,
        })
        .unwrap_or("unknown");
    let fix_failures = log
        .iter()
        .filter(|r| matches!(r, Record::NoFix { .. }))
        .count();
    let events: Vec<crate::mission::Event> = log
        .iter()
        .filter_map(|r| match r {
            Record::Mission { event } => Some(event.clone()),
            _ => None,
        })
        .collect();
    // Setpoint gaps while the daemon ran and the link was up: the faults' windows excluded.
    let excluded: Vec<(f64, f64)> = o
        .faults
        .iter()
        .filter_map(|f| match f.kind {
            FaultKind::LinkLoss { duration_s } => Some((f.at_s, f.at_s + duration_s + 1.0)),
            FaultKind::Restart { down_s } => Some((f.at_s, f.at_s + down_s + 5.0)),
            _ => None,
        })
        .collect();
    // From the first arrival at flight height (ArduPilot climbs on NAV_TAKEOFF without
    // setpoints, on purpose) to the landing command (the stream stops, on purpose).
    let sp = &v.setpoint_times;
    let (mut max_gap, mut max_gap_at) = (0.0f64, 0.0);
    for w2 in sp.windows(2) {
        let (a, b) = (w2[0], w2[1]);
        if airborne_at.is_none_or(|t| a < t) || landing_at.is_some_and(|t| b > t) {
            continue;
        }
        if excluded.iter().any(|(x, y)| a < *y && b > *x) {
            continue;
        }
        // Landing: the daemon stops streaming on purpose.
        if b - a > max_gap {
            (max_gap, max_gap_at) = (b - a, a);
        }
    }
    let sp_rate = if sp.len() > 1 {
        (sp.len() - 1) as f64 / (sp[sp.len() - 1] - sp[0]).max(1e-9)
    } else {
        0.0
    };
    let mut verr = Rms::default();
    for (_, est, truth) in &v.vision_samples {
        verr.add_between(*est, *truth);
    }
    let vrms = verr.value();
    let own_map_err = vision_error_in_own_map(
        &v.vision_samples,
        &w.truth,
        v.released(),
        &dropped,
        s.range_max_m,
    );
    let mut own_map = Rms::default();
    own_map_err.iter().for_each(|e| own_map.add(*e));
    let drift_m = super::run::DRIFT_SLACK_PER_M
        * super::run::farthest_from_surveyed(&s.anchor_positions(), &path_pts);
    let truth = truth_figures(
        &rows,
        &path_pts,
        &v.vision_samples,
        &own_map_err,
        acceptance_m + drift_m,
    );
    let fired = fired_faults(o, w);
    write_truth(
        &flight_log.with_extension("truth.jsonl"),
        &rows.trajectory,
        &rows.pdop_rows,
        &rows.heights,
        &w.truth,
        v.released(),
    )?;
    let sim = SimReport {
        scenario: s.name.clone(),
        planner: planner.into(),
        seed: o.seed,
        pdop_max: s.pdop_max,
        // metrics.max_pdop is judged on the best 4; daemon.max_pdop_nearest4 on the 4 the
        // simulated firmware ranges to.
        selection: crate::math::pdop::Selection::Best,
        anchors,
        trajectory: rows.trajectory,
        pdop: rows.pdop_rows,
        path: path_pts.iter().map(|p| [p.x, p.y]).collect(),
        metrics: Metrics {
            anchors_deployed: v.released().len(),
            distance_m: rows.track.distance_m,
            max_pdop: rows.track.max_pdop(),
            violations: rows.track.rows_above,
            planning_ms_total: lat.iter().sum(),
            planning_ms_max: lat.iter().copied().fold(0.0, f64::max),
            completed,
            mission_time_s: end_t,
            planning_calls: lat.len(),
            position_error_rms_m: vrms,
            anchor_error_rms_m: map_err.value(),
            drop_error_rms_m: drop_err.value(),
            offsets_corrected: corrected,
            fix_failures,
        },
        reason,
        events: Vec::new(),
    };
    Ok(SitlReport {
        sim,
        truth,
        faults: fired,
        daemon: DaemonFigures {
            interface: o.interface,
            setpoint_max_gap_s: max_gap,
            setpoint_max_gap_at_s: max_gap_at,
            setpoint_rate_hz: sp_rate,
            vision_error_rms_m: vrms,
            vision_error_own_map_rms_m: own_map.value(),
            vision_messages: verr.count(),
            max_pdop_nearest4: rows.track.max_second_pdop(),
            starts,
            pilot_handbacks: handbacks,
            no_anchor_forgotten,
            bound_right,
            wrong_bindings,
            ambiguous_ids,
            bound_map_error_rms_m: bound_err.value(),
            map_bound_rms_m,
            position_bound_rms_m: position_bound.total_m,
            anchor_bounds_m: bound
                .anchors
                .iter()
                .map(|(id, c)| (fmt_id(*id), c.trace().sqrt()))
                .collect(),
            position_bound_fix_rms_m: position_bound.fix_m,
            map_bound_quantile_m: bound.rms_quantile_m(&bound_ids, super::run::BOUND_QUANTILE),
            position_bound_map_quantile_m: position_bound
                .map_quantile_m(super::run::BOUND_QUANTILE),
            ambiguous_errors_m: ambiguous_errors,
            takeovers,
            statustext: v.statustext.iter().map(|(_, t)| t.clone()).collect(),
            mode_requests: v.mode_requests.clone(),
            flight_log: flight_log.display().to_string(),
            wall_s,
            paused_wall_s,
            events,
        },
    })
}

/// The Cramer-Rao bound of the flight's dropped-anchor map: every line-of-sight range the
/// emulated tag measured, every release tied to the drone's true position.
fn map_bound(w: &World) -> crate::nav::bound::MapBound {
    use crate::nav::bound::DroppedTruth;
    let released = w.vehicle.released();
    let (mut known, mut dropped) = (Vec::new(), Vec::new());
    for (id, pos) in &w.truth {
        match released.iter().find(|r| r.id == *id) {
            Some(r) => dropped.push(DroppedTruth {
                id: *id,
                pos: *pos,
                released_at: Some(r.t),
            }),
            None => known.push((*id, *pos)),
        }
    }
    crate::nav::bound::map_bound(&w.dwm.epochs, &known, &dropped, w.dwm.range_sigma())
}

/// The flight judged on the truth: path points reached, the tag's nearest 4, vision error.
fn truth_figures(
    rows: &TruthRows,
    path: &[Vec2],
    vision: &[(f64, Vec2, Vec2)],
    own_map_err: &[f64],
    acceptance_m: f64,
) -> super::run::TruthFigures {
    let radius = acceptance_m + super::run::TRUTH_SLACK_M;
    let missed: Vec<(usize, f64)> = rows
        .closest
        .iter()
        .copied()
        .zip(path)
        .enumerate()
        .filter(|(_, (d, _))| *d > radius)
        .map(|(k, (d, _))| (k, d))
        .collect();
    let p95_max = |mut v: Vec<f64>| -> (f64, f64) {
        v.sort_by(f64::total_cmp);
        let p95 = v
            .get(((v.len() as f64 * 0.95).ceil() as usize).saturating_sub(1))
            .copied()
            .unwrap_or(0.0);
        (p95, v.last().copied().unwrap_or(0.0))
    };
    let (p95, max) = p95_max(vision.iter().map(|(_, e, t)| (e - t).norm()).collect());
    super::run::TruthFigures {
        acceptance_m: radius,
        path_points: rows.closest.len(),
        path_points_missed: missed.len(),
        first_missed: missed.first().copied(),
        worst_approach_m: rows.closest.iter().copied().fold(0.0, f64::max),
        nearest4_rows_above: rows.track.second_rows_above,
        nearest4_first_above: rows.track.second_first_above,
        nearest4_above_at: rows.nearest4_above_at.clone(),
        vision_error_p95_m: p95,
        vision_error_max_m: max,
        vision_error_own_map_max_m: own_map_err.iter().copied().fold(0.0, f64::max),
    }
}

/// Each fault of the script with the proof that it fired: the counters of the module, the
/// vehicle and the runner for its kind, against what the script asked for.
fn fired_faults(o: &SitlOptions, w: &World) -> Vec<super::run::FiredFault> {
    let (v, r, d) = (&w.vehicle.evidence, &w.evidence, &w.dwm);
    // How many faults of a kind the script holds (the counters are per kind).
    let count = |pick: fn(&FaultKind) -> u64| o.faults.iter().map(|f| pick(&f.kind)).sum::<u64>();
    o.faults
        .iter()
        .map(|f| {
            let (fired, evidence) = match &f.kind {
                FaultKind::UwbDropout { .. } => (
                    d.epochs_silenced > 0,
                    format!("{} measurement epochs silenced", d.epochs_silenced),
                ),
                FaultKind::NlosBurst { .. } => (
                    d.nlos_ranges > 0,
                    format!("{} ranges lengthened", d.nlos_ranges),
                ),
                FaultKind::SerialGarbage { .. } => {
                    let asked = count(|k| match k {
                        FaultKind::SerialGarbage { bytes } => *bytes as u64,
                        _ => 0,
                    });
                    (
                        r.garbage_delivered >= asked,
                        format!(
                            "{} of {asked} garbage bytes written to the port",
                            r.garbage_delivered
                        ),
                    )
                }
                FaultKind::SerialVanish { .. } => (
                    r.serial_closed
                        >= count(|k| u64::from(matches!(k, FaultKind::SerialVanish { .. }))),
                    format!("{} serial ports closed under the daemon", r.serial_closed),
                ),
                FaultKind::LinkLoss { .. } => (
                    r.datagrams_lost > 0,
                    format!("{} datagrams from the daemon lost", r.datagrams_lost),
                ),
                FaultKind::RejectMode => (
                    v.modes_rejected >= count(|k| u64::from(matches!(k, FaultKind::RejectMode))),
                    format!("{} mode requests refused", v.modes_rejected),
                ),
                FaultKind::ReleaseFails { .. } => {
                    let asked = count(|k| match k {
                        FaultKind::ReleaseFails { times } => u64::from(*times),
                        _ => 0,
                    });
                    (
                        v.releases_failed >= asked,
                        format!("{} of {asked} releases answered FAILED", v.releases_failed),
                    )
                }
                FaultKind::DoubleRelease { .. } => (
                    v.extra_released
                        >= count(|k| u64::from(matches!(k, FaultKind::DoubleRelease { .. }))),
                    format!("{} second modules released", v.extra_released),
                ),
                FaultKind::PilotTakeover { .. } => (
                    v.takeovers
                        >= count(|k| u64::from(matches!(k, FaultKind::PilotTakeover { .. }))),
                    format!("{} takeovers in the air", v.takeovers),
                ),
                FaultKind::MissionUpload => (
                    r.missions_uploaded > 0,
                    format!("{} missions uploaded", r.missions_uploaded),
                ),
                FaultKind::Wind { .. } => (
                    v.wind_airborne_s > 1.0,
                    format!("{:.1} s in the air with wind", v.wind_airborne_s),
                ),
                FaultKind::Restart { .. } => (
                    r.daemons_killed
                        >= count(|k| u64::from(matches!(k, FaultKind::Restart { .. }))),
                    format!("{} daemons killed", r.daemons_killed),
                ),
            };
            super::run::FiredFault {
                at_s: f.at_s,
                kind: f.kind.name().into(),
                fired,
                evidence,
            }
        })
        .collect()
}

/// The daemon's addresses against the modules': each dropped anchor of the map (ambiguous
/// ones aside) must carry the address of the released module nearest to its drop estimate.
fn bindings(
    dropped: &[crate::daemon::state::DroppedRecord],
    released: &[super::vehicle::Released],
) -> (usize, Vec<String>, Vec<String>) {
    let (mut right, mut wrong, mut ambiguous) = (0usize, Vec::new(), Vec::new());
    for d in dropped {
        if d.ambiguous {
            ambiguous.push(d.id.clone());
            continue;
        }
        let at = Vec2::new(d.estimate[0], d.estimate[1]);
        let nearest = released
            .iter()
            .min_by(|a, b| (a.pos - at).norm().total_cmp(&(b.pos - at).norm()));
        match nearest {
            Some(r) if parse_id(&d.id) == Some(r.id) => right += 1,
            Some(r) => wrong.push(format!(
                "{} at {:.2},{:.2}: the module there is {} ({:.2} m away)",
                d.id,
                at.x,
                at.y,
                fmt_id(r.id),
                (r.pos - at).norm()
            )),
            None => wrong.push(format!("{}: no module was released", d.id)),
        }
    }
    (right, wrong, ambiguous)
}

/// The simulator's truth beside the flight record, for `ganpd review`: `flight-<unix>.truth.jsonl`
/// with one `truth_anchor` line per anchor on the ground (surveyed, or released with its time)
/// and one `truth` line per 0.1 s: true position, height, the true PDoP of the best 4 anchors
/// and of the nearest 4 (the ones the firmware ranges to).
fn write_truth(
    path: &Path,
    trajectory: &[[f64; 3]],
    pdop_rows: &[[f64; 3]],
    heights: &[f64],
    anchors: &[(u16, [f64; 3])],
    released: &[super::vehicle::Released],
) -> Result<(), String> {
    use std::io::Write;
    let err = |e: std::io::Error| format!("{}: {e}", path.display());
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(err)?);
    let put = |w: &mut std::io::BufWriter<std::fs::File>, r: &TruthRecord| {
        let line = serde_json::to_string(r).map_err(std::io::Error::other);
        line.and_then(|l| writeln!(w, "{l}")).map_err(err)
    };
    for (id, a) in anchors {
        let t = released.iter().find(|r| r.id == *id).map(|r| r.t);
        let line = TruthRecord::TruthAnchor {
            id: ShortAddr(*id),
            x: a[0],
            y: a[1],
            released_at: t,
        };
        put(&mut w, &line)?;
    }
    for ((p, d), z) in trajectory.iter().zip(pdop_rows).zip(heights) {
        let line = TruthRecord::Truth {
            t: p[0],
            x: p[1],
            y: p[2],
            z: *z,
            pdop: d[1],
            pdop_nearest: d[2],
        };
        put(&mut w, &line)?;
    }
    w.flush().map_err(err)
}

/// For each vision sample, the estimate's distance from where noise-free horizontal ranges to
/// the (up to) 4 nearest anchors on the ground within `range_max` put the vehicle in the
/// believed map (surveyed anchors where surveyed, dropped ones where the daemon's state has
/// them). Samples with fewer than 3 such anchors are left out.
fn vision_error_in_own_map(
    samples: &[(f64, Vec2, Vec2)],
    truth: &[(u16, [f64; 3])],
    released: &[super::vehicle::Released],
    dropped: &[crate::daemon::state::DroppedRecord],
    range_max: f64,
) -> Vec<f64> {
    use crate::math::multilateration::{RangeObs, RefineOptions, refine};
    let anchors: Vec<(Option<f64>, Vec2, Vec2)> = truth
        .iter()
        .map(|(id, a)| {
            let at = Vec2::new(a[0], a[1]);
            let t = released.iter().find(|r| r.id == *id).map(|r| r.t);
            let believed = dropped
                .iter()
                .find(|d| parse_id(&d.id) == Some(*id))
                .map_or(at, |d| Vec2::new(d.position[0], d.position[1]));
            (t, at, believed)
        })
        .collect();
    let mut out = Vec::with_capacity(samples.len());
    let mut near: Vec<(f64, Vec2)> = Vec::new();
    for (t, est, pos) in samples {
        near.clear();
        near.extend(
            anchors
                .iter()
                .filter(|(tr, ..)| tr.is_none_or(|tr| tr <= *t))
                .map(|(_, at, b)| ((at - pos).norm(), *b))
                .filter(|(d, _)| *d <= range_max),
        );
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(4);
        if near.len() < 3 {
            continue;
        }
        let obs: Vec<RangeObs> = near
            .iter()
            .map(|(d, b)| RangeObs {
                anchor: *b,
                range_m: *d,
                sigma_m: 1.0,
            })
            .collect();
        if let Ok(r) = refine(&obs, *est, RefineOptions::default()) {
            out.push((est - r.fix.position).norm());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vehicle that flies the first half of a 20 m path and stops: the truth counts the
    /// points it never came near, whatever the daemon says.
    #[test]
    fn a_flight_stopped_half_way_misses_the_rest_of_the_path() {
        let path: Vec<Vec2> = (0..=20).map(|k| Vec2::new(k as f64, 0.0)).collect();
        let mut rows = TruthRows::new(1.5, path[0], path.len());
        let anchors: Vec<(u16, [f64; 3])> = [(0.0, -5.0), (0.0, 5.0), (20.0, -5.0), (20.0, 5.0)]
            .iter()
            .enumerate()
            .map(|(k, (x, y))| (k as u16 + 1, [*x, *y, 0.0]))
            .collect();
        // 2 m/s at 500 steps per second, 0.05 m off the line, to x = 10.
        let mut t = 0.0;
        while t * 2.0 <= 10.0 {
            rows.sample(t, [t * 2.0, 0.05, 1.5], &anchors, &path, 60.0);
            t += 0.002;
        }
        let f = truth_figures(&rows, &path, &[], &[], 0.3);
        assert_eq!(f.path_points, 21);
        assert_eq!(f.path_points_missed, 10, "{f:?}");
        assert_eq!(f.first_missed.map(|m| m.0), Some(11));
        assert!((f.first_missed.unwrap().1 - 1.0).abs() < 0.01);
        // On the ground the vehicle reaches nothing.
        let mut ground = TruthRows::new(1.5, path[0], path.len());
        ground.sample(0.0, [5.0, 0.0, 0.0], &anchors, &path, 60.0);
        assert_eq!(
            truth_figures(&ground, &path, &[], &[], 0.3).path_points_missed,
            21
        );
    }
}
