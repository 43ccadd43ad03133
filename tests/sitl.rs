//! `ganpd sitl` flies every shipped scenario and every shipped fault file with the real daemon
//! (core and drivers) against the simulated PX4/ArduPilot and DWM1001, 10 times faster than
//! real time. Judged on the simulator's truth, not on the daemon's word: every point of the
//! resampled path reached by the true trajectory, the true PDoP of the 4 anchors the tag
//! really ranges to (its nearest 4 within rho^m) within p^m on every airborne row, the vision
//! error against the true position bounded, every released anchor in the daemon's state file
//! (across a restart too) under its module's address, the setpoint stream never gapping
//! beyond PX4's 1 s offboard-loss timeout outside a link-loss or restart window; and every
//! fault of a fault file shown to have fired and to have had its effect.

use ganpd::config::Autopilot;
use ganpd::dwm::Interface;
use ganpd::mission::scenario::Scenario;
use ganpd::record::Record;
use ganpd::sitl::faults::{self, FaultKind};
use ganpd::sitl::run::{SitlOptions, SitlReport, run_sitl};
use std::path::{Path, PathBuf};

/// Simulated seconds per wall second. The endpoints run on the wall clock, so a scheduling
/// stall of the test machine is a gap of SPEEDUP times as long for the simulated autopilot:
/// the flights run one at a time (below) to keep the 2 cores to one flight.
const SPEEDUP: f64 = 10.0;

/// One flight at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fly(scenario: &Path, autopilot: Autopilot, fault_file: Option<&Path>, tag: &str) -> SitlReport {
    fly_with(scenario, autopilot, Interface::Shell, fault_file, tag)
}

fn fly_with(
    scenario: &Path,
    autopilot: Autopilot,
    interface: Interface,
    fault_file: Option<&Path>,
    tag: &str,
) -> SitlReport {
    fly_opts(scenario, autopilot, interface, fault_file, tag, false)
}

/// As [`fly_with`]; `serve_mission`: the vehicle serves the path as its mission and the
/// daemon, given the scenario without `[path]`, downloads it.
fn fly_opts(
    scenario: &Path,
    autopilot: Autopilot,
    interface: Interface,
    fault_file: Option<&Path>,
    tag: &str,
    serve_mission: bool,
) -> SitlReport {
    let s = Scenario::load(scenario).unwrap();
    let faults = fault_file
        .map(|f| faults::load(f).unwrap())
        .unwrap_or_default();
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let log_dir = std::env::temp_dir().join(format!("ganpd-sitl-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&log_dir);
    let r = run_sitl(&SitlOptions {
        autopilot,
        speedup: SPEEDUP,
        faults,
        interface,
        serve_mission,
        ..SitlOptions::new(s, Some(scenario.to_path_buf()), log_dir.clone())
    })
    .unwrap();
    eprintln!(
        "{tag}: truth: {}/{} path points within {:.2} m (worst {:.2} m), nearest-4 max {:.3} ({} rows above), vision error p95 {:.3} m max {:.3} m (own map {:.3} m); faults {:?}",
        r.truth.path_points - r.truth.path_points_missed,
        r.truth.path_points,
        r.truth.acceptance_m,
        r.truth.worst_approach_m,
        r.daemon.max_pdop_nearest4,
        r.truth.nearest4_rows_above,
        r.truth.vision_error_p95_m,
        r.truth.vision_error_max_m,
        r.truth.vision_error_own_map_max_m,
        r.faults
            .iter()
            .map(|f| format!("{}: {}", f.kind, f.evidence))
            .collect::<Vec<_>>()
    );
    eprintln!(
        "{tag}: completed {} anchors {} max PDoP {:.3} gap {:.3} s at {:.1} s wall {:.1} s (paused {:.2} s) starts {} handbacks {} vision RMS {:.3} m (own map {:.3} m) map error RMS {:.3} m (drop estimates {:.3} m); Cramer-Rao bounds: map {:.3} m, position {:.3} m (fixes alone {:.3} m); quantiles: map {:.3} m, position's map share {:.3} m",
        r.sim.metrics.completed,
        r.sim.metrics.anchors_deployed,
        r.sim.metrics.max_pdop,
        r.daemon.setpoint_max_gap_s,
        r.daemon.setpoint_max_gap_at_s,
        r.daemon.wall_s,
        r.daemon.paused_wall_s,
        r.daemon.starts,
        r.daemon.pilot_handbacks,
        r.daemon.vision_error_rms_m,
        r.daemon.vision_error_own_map_rms_m,
        r.sim.metrics.anchor_error_rms_m,
        r.sim.metrics.drop_error_rms_m,
        r.daemon.map_bound_rms_m,
        r.daemon.position_bound_rms_m,
        r.daemon.position_bound_fix_rms_m,
        r.daemon.map_bound_quantile_m,
        r.daemon.position_bound_map_quantile_m
    );
    // The logs stay for a flight that fails its judgement (the caller removes them after).
    FLOWN_LOGS.lock().unwrap().push(log_dir);
    r
}

/// Log directories of the flights of this process, removed by [`judge`] when a flight passes.
static FLOWN_LOGS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn judge(r: &SitlReport, tag: &str) {
    judge_allowing(r, tag, &[]);
}

/// [`judge`], with windows `(from, to)` of simulated time in which the tag's nearest 4 may be
/// above p^m because a fault put the vehicle there (two modules falling where it hovers).
fn judge_allowing(r: &SitlReport, tag: &str, nearest4_allowed: &[(f64, f64)]) {
    let log_dir = FLOWN_LOGS
        .lock()
        .unwrap()
        .iter()
        .find(|d| {
            d.file_name().is_some_and(|n| {
                n.to_string_lossy() == format!("ganpd-sitl-{}-{tag}", std::process::id())
            })
        })
        .cloned();
    eprintln!(
        "{tag}: flight logs in {} (removed if the flight passes)",
        log_dir
            .as_ref()
            .map_or("?".into(), |d| d.display().to_string())
    );
    judge_report(r, tag, nearest4_allowed);
    if let Some(d) = log_dir {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// The largest vision position error against the true position any flight may show, metres,
/// and its 95th percentile. Measured on the shipped flights (2026-12-15): max 0.17-0.53 m, p95
/// 0.07-0.35 m (the most after two modules fell at one site); a fix that absorbs an NLOS range jumps by metres (1.65 m and 3.46 m in flights
/// before the fusion weighed and bounded the jump from the prior).
const VISION_ERROR_MAX_M: f64 = 0.8;
/// Rows of the tag's nearest 4 above p^m a flight may have outside its allowed windows, and
/// the factor of p^m they may reach (see `judge_report`).
const NEAREST4_ROWS_TOLERATED: usize = 10;
const NEAREST4_TOLERANCE: f64 = 1.05;
/// The map and position error RMS a flight with a fault or over TLV may reach, metres, plus
/// [`DRIFT_PER_M`] per metre from the surveyed anchors ([`allowed_errors`]).
const FAULT_RMS_M: f64 = 0.1;
/// Issue 13's targets: the map error and the position error RMS against the truth, metres.
const MAP_TARGET_M: f64 = 0.05;
const POSITION_TARGET_M: f64 = 0.06;
/// Issue 13's efficiency target (an estimator's RMS error over the root of the Cramer-Rao
/// bound, measured by `ganpd montecarlo`): the factor on the bound's quantiles a flight may
/// reach.
const EFFICIENCY: f64 = 1.2;
/// And the factor on the fixes' own noise, averaged over thousands of fixes (the WLS and its
/// refinement are efficient alone; the fix reaches the vehicle up to 0.1 s after its ranges).
const FIX_FACTOR: f64 = 1.3;

/// The map error and the position error RMS a flight may show. One flight draws its map's
/// error once, so its map error RMS is not the bound but one draw about it (a weighted
/// chi-square, of few degrees where a common mode such as the chain's rotation dominates):
/// asserting a fixed target on one flight whose bound is near it fails an efficient
/// estimator in a share of flights (rrt-random, bound 0.036 m, flew 0.015 m once and 0.053 m
/// in CI). So each flight is held to issue 13's targets or to [`EFFICIENCY`] times the
/// bound's [`ganpd::sitl::run::BOUND_QUANTILE`]-quantile for its geometry, whichever is
/// larger (the position: the fixes' own noise at [`FIX_FACTOR`] beside the map's share at
/// that quantile), and the targets themselves are asserted on the suite's mean square
/// ([`judge_targets`]). A fault or the TLV interface costs accuracy the bound does not see
/// (a restarted daemon's estimator starts again from its state file: 0.049 and 0.062 m
/// position RMS in two runs; TLV polling adds lag, 0.058 m), so those flights may also
/// reach [`FAULT_RMS_M`] plus [`DRIFT_PER_M`] per metre the path goes from the surveyed
/// anchors (the bound before the Cramer-Rao bound was computed).
fn allowed_errors(r: &SitlReport) -> (f64, f64) {
    let d = &r.daemon;
    // (`f64::max` keeps the target where a quantile is NaN: no dropped anchor, no fix.)
    let map = MAP_TARGET_M.max(EFFICIENCY * d.map_bound_quantile_m);
    let position = POSITION_TARGET_M.max(
        (FIX_FACTOR * d.position_bound_fix_rms_m)
            .hypot(EFFICIENCY * d.position_bound_map_quantile_m),
    );
    let defaults = r.faults.is_empty() && d.interface == ganpd::dwm::Interface::Shell;
    if defaults {
        (map, position)
    } else {
        let slack = FAULT_RMS_M + DRIFT_PER_M * farthest_from_surveyed(r);
        (map.max(slack), position.max(slack))
    }
}

/// Issue 13's targets on the mean square over `flights` (the daemon's defaults, each with a
/// bound at or below the targets: the 300 m tunnel's is above both, README "Map accuracy"),
/// where a flight's own draw no longer decides: the map error and the position error RMS
/// over them.
fn judge_targets(flights: &[(String, f64, f64)]) {
    let rms = |k: fn(&(String, f64, f64)) -> f64| {
        (flights.iter().map(|f| k(f).powi(2)).sum::<f64>() / flights.len() as f64).sqrt()
    };
    let (map, position) = (rms(|f| f.1), rms(|f| f.2));
    eprintln!(
        "issue 13's targets over {} flights: map error RMS {map:.3} m (target {MAP_TARGET_M}), position error RMS {position:.3} m (target {POSITION_TARGET_M})",
        flights.len()
    );
    assert!(
        flights.len() >= 5 && map <= MAP_TARGET_M && position <= POSITION_TARGET_M,
        "map {map:.3} m, position {position:.3} m over {flights:?}"
    );
}
/// The chain's drift allowed per metre from the surveyed anchors, on every position bound
/// (the runner's path-point radius includes the same): see its definition for the measured
/// spread on the 300 m tunnel.
const DRIFT_PER_M: f64 = ganpd::sitl::run::DRIFT_SLACK_PER_M;

/// The farthest the resampled path goes from the nearest surveyed anchor (the report's
/// anchors never deployed), metres.
fn farthest_from_surveyed(r: &SitlReport) -> f64 {
    let surveyed: Vec<ganpd::math::geometry::Vec2> = r
        .sim
        .anchors
        .iter()
        .filter(|a| !a.deployed)
        .map(|a| ganpd::math::geometry::Vec2::new(a.x, a.y))
        .collect();
    let path: Vec<ganpd::math::geometry::Vec2> = r
        .sim
        .path
        .iter()
        .map(|q| ganpd::math::geometry::Vec2::new(q[0], q[1]))
        .collect();
    ganpd::sitl::run::farthest_from_surveyed(&surveyed, &path)
}
const VISION_ERROR_P95_M: f64 = ganpd::sitl::run::TRUTH_SLACK_M;
// (Judged beyond the drift, see `judge_report`.)

/// Path points the true trajectory never came within `radius` of, judged from the report's
/// 10 Hz trajectory rows alone (not the runner's own count): a flight that stops half way
/// while the daemon claims success fails here.
fn missed_points(r: &SitlReport, radius: f64) -> Vec<usize> {
    r.sim
        .path
        .iter()
        .enumerate()
        .filter(|(_, q)| {
            !r.sim
                .trajectory
                .iter()
                .any(|p| (p[1] - q[0]).hypot(p[2] - q[1]) <= radius)
        })
        .map(|(k, _)| k)
        .collect()
}

fn judge_report(r: &SitlReport, tag: &str, nearest4_allowed: &[(f64, f64)]) {
    let m = &r.sim.metrics;
    assert!(m.completed, "{tag}: {:?}", r.sim.reason);
    // The truth: every point of the resampled path, reached in the air (the runner, every
    // 2 ms step) and by the trajectory rows (here; 0.2 m apart at 2 m/s, so 0.1 m more).
    assert_eq!(
        r.truth.path_points_missed, 0,
        "{tag}: {} of {} path points never reached within {:.2} m, the first {:?} (index, closest m)",
        r.truth.path_points_missed, r.truth.path_points, r.truth.acceptance_m, r.truth.first_missed
    );
    let missed = missed_points(r, r.truth.acceptance_m + 0.1);
    assert!(
        missed.is_empty(),
        "{tag}: path points {missed:?} of {} not on the true trajectory",
        r.sim.path.len()
    );
    // The truth: the PDoP of what the tag really ranges to, its nearest 4.
    let above: Vec<f64> = r
        .truth
        .nearest4_above_at
        .iter()
        .copied()
        .filter(|t| !nearest4_allowed.iter().any(|(a, b)| t >= a && t <= b))
        .collect();
    // At most NEAREST4_ROWS_TOLERATED rows (0.1 s each: a second of flight) above p^m outside
    // those windows, and never above NEAREST4_TOLERANCE p^m: a switch of the tag's nearest set
    // between two of the planner's check points, which judges the path at its points only, is
    // the planner's open gap (issue 12), reported here, not hidden. Seen on the lawnmower in
    // debug CI: 1.52 on one row (2026-12-17), then 1.508-1.521 on 5 rows (the same day, later).
    let over = above.len() > NEAREST4_ROWS_TOLERATED
        || (nearest4_allowed.is_empty()
            && r.daemon.max_pdop_nearest4 > NEAREST4_TOLERANCE * r.sim.pdop_max);
    if !above.is_empty() {
        eprintln!(
            "{tag}: NOTE the tag's nearest 4 above p^m on {} airborne rows (max {:.3}) at {:?}",
            above.len(),
            r.daemon.max_pdop_nearest4,
            &above[..above.len().min(10)]
        );
    }
    assert!(
        !over && (r.truth.nearest4_rows_above == r.truth.nearest4_above_at.len()),
        "{tag}: the tag's nearest 4 above p^m on {} airborne rows (first {:?}), {} outside the allowed windows {nearest4_allowed:?}, at {:?}",
        r.truth.nearest4_rows_above,
        r.truth.nearest4_first_above,
        above.len(),
        &above[..above.len().min(10)]
    );
    // The truth: the vision position against the true position (the map's drift along a
    // chain of drops included: the largest error and the p95 may grow by DRIFT_PER_M per
    // metre from the surveyed anchors, 0.6 m at the tunnel's far end, where a debug CI flight
    // reached 0.66 m when the estimator froze unheard anchors): a fix jump fails it. The error
    // in the daemon's own map is printed, not bounded per sample: it is judged against the
    // final map, which the joint estimator moved since the fix was made, and over two modules
    // fallen under the drone (double-release) its reference fit is ill-conditioned (1.16 m
    // once in a debug CI flight whose truth error stayed within 0.25 m).
    let far = farthest_from_surveyed(r);
    assert!(
        r.truth.vision_error_max_m <= VISION_ERROR_MAX_M + DRIFT_PER_M * far
            && r.truth.vision_error_p95_m <= VISION_ERROR_P95_M + DRIFT_PER_M * far,
        "{tag}: vision error up to {:.3} m (p95 {:.3} m, RMS {:.3} m), in the daemon's own map up to {:.3} m",
        r.truth.vision_error_max_m,
        r.truth.vision_error_p95_m,
        r.daemon.vision_error_rms_m,
        r.truth.vision_error_own_map_max_m
    );
    // The truth: the map the daemon built (every dropped anchor against where it fell, RMS)
    // and the position it sent (RMS over the flight), against issue 13's targets, 0.05 m and
    // 0.06 m, or where this flight's geometry lets an efficient estimator draw more than a
    // target once in a thousand flights (always on the 300 m tunnel, whose bound is above
    // both, README "Map accuracy"), against what the bound's quantile allows (see
    // `allowed_errors`; the targets on the suite's mean square, `judge_targets`).
    // The ids of an ambiguous release (two modules in one release: bound to no drop, their
    // positions estimated from later fixes) are not in it: their estimate can settle on the
    // wrong side of the pair (2.2 m off once, in about 1 flight of 6, with an estimator sigma
    // of 0.1 m; fusion's residual test keeps the position error within the bound) and are
    // printed instead. Known defect of the joint estimator (issue 13).
    if !r.daemon.ambiguous_errors_m.is_empty() {
        eprintln!(
            "{tag}: ambiguous ids' map errors {:?} m (not bounded)",
            r.daemon.ambiguous_errors_m
        );
    }
    let (map_allowed, position_allowed) = allowed_errors(r);
    assert!(
        r.daemon.bound_map_error_rms_m <= map_allowed,
        "{tag}: map error RMS {:.3} m against the truth over the bound anchors, above {map_allowed:.3} m (its Cramer-Rao bound {:.3} m, quantile {:.3} m; all anchors {:.3} m, drop estimates {:.3} m)",
        r.daemon.bound_map_error_rms_m,
        r.daemon.map_bound_rms_m,
        r.daemon.map_bound_quantile_m,
        m.anchor_error_rms_m,
        m.drop_error_rms_m
    );
    assert!(
        r.daemon.vision_error_rms_m <= position_allowed,
        "{tag}: position error RMS {:.3} m against the truth, above {position_allowed:.3} m (its Cramer-Rao bound {:.3} m, the fixes alone {:.3} m, the map's share's quantile {:.3} m; in the daemon's own map {:.3} m)",
        r.daemon.vision_error_rms_m,
        r.daemon.position_bound_rms_m,
        r.daemon.position_bound_fix_rms_m,
        r.daemon.position_bound_map_quantile_m,
        r.daemon.vision_error_own_map_rms_m
    );
    // Every fault fired.
    for f in &r.faults {
        assert!(
            f.fired,
            "{tag}: fault {} at {} s never fired: {}",
            f.kind, f.at_s, f.evidence
        );
    }
    // The truth: the best 4 of the anchors on the ground at the vehicle's true position,
    // every 0.1 s of flight, never above p^m (the planner holds its belief under 0.95 p^m).
    assert_eq!(
        m.violations,
        0,
        "{tag}: true PDoP above p^m ({}) on {} of {} rows, max {:.3}",
        r.sim.pdop_max,
        m.violations,
        r.sim.pdop.len(),
        m.max_pdop
    );
    assert!(
        r.daemon.no_anchor_forgotten,
        "{tag}: a released anchor is missing from the state"
    );
    // The addresses: every anchor of the daemon's map carries the address of the module
    // released there (learned when the scenario lists no spare_ids, as the shipped ones).
    assert!(
        r.daemon.wrong_bindings.is_empty(),
        "{tag}: wrong bindings {:?}",
        r.daemon.wrong_bindings
    );
    assert_eq!(
        r.daemon.bound_right + r.daemon.ambiguous_ids.len(),
        m.anchors_deployed,
        "{tag}: released modules not all in the map under their address"
    );
    // No gap beyond PX4's 1 s offboard-loss timeout (COM_OF_LOSS_T). The shared SITL clock
    // does not count pauses of the whole machine (src/clock.rs): this machine freezes for
    // 100-220 ms every few seconds, which at 10x would otherwise read as 1-2 s gaps.
    assert!(
        r.daemon.setpoint_max_gap_s < 1.0,
        "{tag}: setpoint gap {:.3} s (machine paused {:.2} s of wall time in the flight)",
        r.daemon.setpoint_max_gap_s,
        r.daemon.paused_wall_s
    );
    // The configured 20 Hz, within what a debug build on this loaded 2-core machine keeps at
    // 10x (a spiral once averaged 17.8 Hz, its longest gap 0.54 s): the autopilots need 2 Hz,
    // and the gap above judges the timeout itself.
    assert!(
        (15.0..=22.0).contains(&r.daemon.setpoint_rate_hz),
        "{tag}: {:.1} Hz",
        r.daemon.setpoint_rate_hz
    );
    // A guard against gross failures of the fusion (an unrejected NLOS range once gave 5 m),
    // judged in the daemon's own map: against the truth the error also carries the drift of
    // the whole map along a chain of drops (a slow rotation: 4.1 m at the far end of the
    // tunnel in one run, 0.16 m in another), which is reported, not bounded.
    assert!(
        r.daemon.vision_error_own_map_rms_m < 0.5,
        "{tag}: vision error RMS in the daemon's own map {:.3} m (against the truth {:.2} m)",
        r.daemon.vision_error_own_map_rms_m,
        r.daemon.vision_error_rms_m
    );
}

/// The true position at `t`, interpolated between the report's trajectory rows.
fn truth_at(r: &SitlReport, t: f64) -> (f64, f64) {
    let tr = &r.sim.trajectory;
    let k = tr.partition_point(|p| p[0] <= t).clamp(1, tr.len() - 1);
    let (a, b) = (tr[k - 1], tr[k]);
    let w = ((t - a[0]) / (b[0] - a[0]).max(1e-9)).clamp(0.0, 1.0);
    (a[1] + w * (b[1] - a[1]), a[2] + w * (b[2] - a[2]))
}

/// The fixes of the record in `[from, to]`: (t, error against the truth m, ranges rejected).
fn fixes_in(
    r: &SitlReport,
    log: &ganpd::record::Log,
    from: f64,
    to: f64,
) -> Vec<(f64, f64, usize)> {
    log.iter()
        .filter_map(|x| match x {
            Record::Fix {
                t, x, y, rejected, ..
            } if *t >= from && *t <= to => {
                let (tx, ty) = truth_at(r, *t);
                Some((*t, (x - tx).hypot(y - ty), *rejected))
            }
            _ => None,
        })
        .collect()
}

/// What each fault must have done, from the flight record and the vehicle (the faults with
/// other assertions of their own in [`every_shipped_fault_file`] pass here).
fn judge_fault_effect(r: &SitlReport, log: &ganpd::record::Log, tag: &str, f: &faults::Fault) {
    let at = f.at_s;
    match &f.kind {
        FaultKind::SerialVanish { duration_s } => {
            // The port's loss noticed, the gap recorded, the port reopened, fixes resumed.
            let lost = log.iter().find_map(|x| match x {
                Record::Serial {
                    t,
                    connected: false,
                    ..
                } if *t >= at => Some(*t),
                _ => None,
            });
            let lost = lost.unwrap_or_else(|| panic!("{tag}: the port's loss was not recorded"));
            assert!(
                lost <= at + duration_s + 3.0,
                "{tag}: loss noticed at {lost:.1} s"
            );
            let back = log.iter().find_map(|x| match x {
                Record::Serial {
                    t,
                    connected: true,
                    gap_s: Some(g),
                } if *t > lost => Some((*t, *g)),
                _ => None,
            });
            let (back, gap) = back.unwrap_or_else(|| panic!("{tag}: never reconnected"));
            assert!(
                gap > 0.0 && back < at + duration_s + 10.0,
                "{tag}: back at {back:.1} s, gap {gap:.2} s"
            );
            assert!(
                !fixes_in(r, log, back, back + 2.0).is_empty(),
                "{tag}: no fix within 2 s of the reconnect"
            );
        }
        FaultKind::NlosBurst { anchor, duration_s } => {
            // The long ranges refused at the residual gate, and no fix jump meanwhile.
            let end = at + duration_s;
            let heard = log
                .iter()
                .filter(|x| match x {
                    Record::Ranges { t, ranges } => {
                        *t >= at
                            && *t <= end
                            && ranges.iter().any(|(id, _)| id.to_string() == *anchor)
                    }
                    _ => false,
                })
                .count();
            let fixes = fixes_in(r, log, at, end);
            let refused = fixes.iter().filter(|x| x.2 > 0).count();
            assert!(
                heard >= 20,
                "{tag}: {anchor} ranged {heard} times in the burst"
            );
            assert!(
                refused as f64 >= 0.8 * heard as f64,
                "{tag}: {refused} fixes refused a range of {heard} epochs that ranged {anchor}"
            );
            let worst = fixes.iter().map(|x| x.1).fold(0.0, f64::max);
            assert!(
                worst < 0.3,
                "{tag}: a fix {worst:.2} m off the truth in the burst"
            );
        }
        FaultKind::SerialGarbage { .. } => {
            // The noise reported as unusable input with its offset, and fixes within 2 s.
            let noted = log
                .iter()
                .filter(|x| matches!(x, Record::SerialInput { t, what } if *t >= at && *t <= at + 2.0 && what.contains("at byte")))
                .count();
            assert!(noted >= 1, "{tag}: the garbage at {at} s was not reported");
            assert!(
                !fixes_in(r, log, at + 0.5, at + 2.0).is_empty(),
                "{tag}: no fix within 2 s of the garbage at {at} s"
            );
        }
        FaultKind::RejectMode => {
            // Refused once, asked again until accepted, then never asked again: no mode fight.
            let req = &r.daemon.mode_requests;
            let first_ok = req.iter().position(|x| x.1);
            let first_ok = first_ok.unwrap_or_else(|| panic!("{tag}: never accepted: {req:?}"));
            assert!(first_ok >= 1 && !req[0].1, "{tag}: {req:?}");
            assert_eq!(
                req.len(),
                first_ok + 1,
                "{tag}: mode asked again after it was granted: {req:?}"
            );
        }
        FaultKind::Wind { .. } => {
            // Blowing the whole flight; every drop within the acceptance radius (and slack) of a
            // planned site despite it.
            let sites: Vec<[f64; 2]> = log
                .iter()
                .filter_map(|x| match x {
                    Record::PlanResult { sites, .. } => Some(sites.clone()),
                    _ => None,
                })
                .flatten()
                .collect();
            let dropped: Vec<_> = r.sim.anchors.iter().filter(|a| a.t.is_some()).collect();
            assert!(!dropped.is_empty(), "{tag}");
            for a in dropped {
                let off = sites
                    .iter()
                    .map(|q| (q[0] - a.x).hypot(q[1] - a.y))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    off <= r.truth.acceptance_m,
                    "{tag}: {} fell {off:.2} m from its planned site",
                    a.id
                );
            }
        }
        _ => {}
    }
}

/// A pilot takeover: paused and said so; handed back; resumed where it stood (the same
/// target as before the takeover, unless the pilot left the vehicle on it: then it is
/// reached at once and passed on) and said so.
fn judge_takeover(r: &SitlReport, tag: &str) {
    assert!(!r.daemon.takeovers.is_empty(), "{tag}");
    for t in &r.daemon.takeovers {
        assert!(t.handback_s.is_some(), "{tag}: never handed back: {t:?}");
        let (b, a) = (t.before.unwrap(), t.after.unwrap());
        // mission.acceptance_radius_m (0.3 m, judged on the fix) and the fix's error.
        let reached = t.handback_off_m.unwrap() <= 0.3 + 0.15;
        assert!(
            (b[0] - a[0]).hypot(b[1] - a[1]) < 0.01 || reached,
            "{tag}: the mission did not resume where it stood: {t:?}"
        );
    }
    for word in ["ganpd paused", "ganpd resumed"] {
        assert!(
            r.daemon.statustext.iter().any(|t| t.contains(word)),
            "{tag}: no `{word}` STATUSTEXT"
        );
    }
}

#[test]
fn the_path_comes_only_from_the_autopilots_mission() {
    // The daemon reads the scenario without `[path]`; the vehicle serves the L-corridor's path
    // as a mission (TAKEOFF, 3 waypoints with a DO_CHANGE_SPEED after the first, LAND) around
    // its GPS_GLOBAL_ORIGIN. The flight is judged on the scenario's path (the truth).
    for (autopilot, tag) in [
        (Autopilot::Px4, "px4-mission-download"),
        (Autopilot::Ardupilot, "ardupilot-mission-download"),
    ] {
        let p = root().join("sitl/scenarios/l-corridor.toml");
        let r = fly_opts(&p, autopilot, Interface::Shell, None, tag, true);
        judge(&r, tag);
        let st = &r.daemon.statustext;
        assert!(
            st.iter()
                .any(|t| t.contains("path from the autopilot: 3 waypoints")),
            "{tag}: {st:?}"
        );
        assert!(
            st.iter().any(|t| t.contains("DO_CHANGE_SPEED")),
            "{tag}: the skipped item was not named: {st:?}"
        );
        let flown = r.sim.trajectory.last().map(|p| (p[1], p[2])).unwrap();
        assert!(
            (flown.0 - 42.5).hypot(flown.1 - 42.5) < 1.0,
            "{tag}: ended at {flown:?}, not at the path's end"
        );
    }
}

#[test]
fn every_shipped_scenario_flies_with_px4() {
    let mut dir: Vec<PathBuf> = std::fs::read_dir(root().join("sitl/scenarios"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    dir.sort();
    assert!(dir.len() >= 6);
    let mut targeted = Vec::new();
    for p in &dir {
        let tag = p.file_stem().unwrap().to_string_lossy().to_string();
        let r = fly(p, Autopilot::Px4, None, &tag);
        judge(&r, &tag);
        let d = &r.daemon;
        if d.map_bound_rms_m <= MAP_TARGET_M && d.position_bound_rms_m <= POSITION_TARGET_M {
            targeted.push((tag.clone(), d.bound_map_error_rms_m, d.vision_error_rms_m));
        }
        // The same flight as if it had stopped half way while everything the daemon and the
        // runner said stayed as it was (Finished, every point counted): the judgement of the
        // trajectory itself must refuse it.
        let mut cut = r.clone();
        cut.sim.trajectory.truncate(cut.sim.trajectory.len() / 2);
        let refused = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            judge_report(&cut, &format!("{tag}, stopped half way"), &[])
        }));
        assert!(refused.is_err(), "{tag}: a flight stopped half way passed");
        // The shipped scenarios list no spare_ids: every address was learned in flight.
        let learned = r
            .daemon
            .events
            .iter()
            .filter(|e| matches!(e, ganpd::mission::Event::AnchorBound { .. }))
            .count();
        assert_eq!(
            learned, r.sim.metrics.anchors_deployed,
            "{tag}: learned {learned}"
        );
    }
    judge_targets(&targeted);
}

#[test]
fn ardupilot_flies_the_corridor_and_the_l_corridor() {
    for name in ["corridor-60m", "l-corridor"] {
        let p = root().join(format!("sitl/scenarios/{name}.toml"));
        let tag = format!("ardupilot-{name}");
        let r = fly(&p, Autopilot::Ardupilot, None, &tag);
        judge(&r, &tag);
    }
    // The pilot takes an ArduPilot vehicle into LOITER and gives GUIDED back 8 s later.
    let p = root().join("sitl/scenarios/corridor-60m.toml");
    let f = root().join("sitl/faults/pilot-takeover.toml");
    let tag = "ardupilot-pilot-takeover";
    let r = fly(&p, Autopilot::Ardupilot, Some(&f), tag);
    judge(&r, tag);
    judge_takeover(&r, tag);
    // The generic TLV interface (dwm_loc_get polling) instead of the shell's lec stream, with
    // the spares' addresses listed (the modules carry them): taken as given, each confirmed
    // when heard, none learned.
    let text = std::fs::read_to_string(root().join("sitl/scenarios/corridor-60m.toml")).unwrap();
    let ids: Vec<String> = (1..=20).map(|k| format!("\"A{k:03X}\"")).collect();
    let listed = text.replace(
        "spare_anchors = 20",
        &format!("spare_anchors = 20\nspare_ids = [{}]", ids.join(", ")),
    );
    assert_ne!(
        listed, text,
        "corridor-60m.toml no longer carries 20 spares"
    );
    let p = std::env::temp_dir().join(format!("ganpd-listed-{}.toml", std::process::id()));
    std::fs::write(&p, listed).unwrap();
    let tag = "ardupilot-tlv-corridor-60m-listed";
    let r = fly_with(&p, Autopilot::Ardupilot, Interface::Tlv, None, tag);
    // The module's status flags each location: it was never polled blind.
    let log = ganpd::record::read_file(Path::new(&r.daemon.flight_log)).unwrap();
    let fell_back: Vec<&String> = log
        .iter()
        .filter_map(|x| match x {
            Record::SerialInput { what, .. } if what.contains("polling dwm_loc_get") => Some(what),
            _ => None,
        })
        .collect();
    assert!(fell_back.is_empty(), "{tag}: {fell_back:?}");
    judge(&r, tag);
    assert!(
        r.daemon.events.iter().all(|e| !matches!(
            e,
            ganpd::mission::Event::AnchorBound { .. } | ganpd::mission::Event::AnchorRebound { .. }
        )),
        "{tag}: listed ids were learned"
    );
    let _ = std::fs::remove_file(&p);
}

#[test]
fn every_shipped_fault_file() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(root().join("sitl/faults"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 12);
    let corridor = root().join("sitl/scenarios/corridor-60m.toml");
    for f in &files {
        let tag = f.file_stem().unwrap().to_string_lossy().to_string();
        let kinds: Vec<FaultKind> = faults::load(f)
            .unwrap()
            .into_iter()
            .map(|x| x.kind)
            .collect();
        // A mission uploaded in flight needs a mission downloaded before it.
        let serve = kinds.contains(&FaultKind::MissionUpload);
        let r = fly_opts(
            &corridor,
            Autopilot::Px4,
            Interface::Shell,
            Some(f),
            &tag,
            serve,
        );
        // The record is read before the judgement (a passed flight's logs are removed).
        let log = ganpd::record::read_file(Path::new(&r.daemon.flight_log)).unwrap();
        let timed = faults::load(f).unwrap();
        // Two modules falling where the vehicle hovers put two of the tag's nearest 4 on one
        // spot under it: nothing can prevent that, so the nearest-4 judgement allows the 30 s
        // after such a release (the best 4 are judged throughout).
        let allowed: Vec<(f64, f64)> = timed
            .iter()
            .filter_map(|x| match &x.kind {
                FaultKind::DoubleRelease { id, .. } => r
                    .sim
                    .anchors
                    .iter()
                    .find(|a| a.id == *id)
                    .and_then(|a| a.t)
                    .map(|t| (t, t + 30.0)),
                _ => None,
            })
            .collect();
        judge_allowing(&r, &tag, &allowed);
        for fault in &timed {
            judge_fault_effect(&r, &log, &tag, fault);
        }
        for k in kinds {
            match k {
                FaultKind::Restart { .. } => {
                    assert_eq!(r.daemon.starts, 2, "{tag}");
                    assert!(r.daemon.pilot_handbacks >= 1, "{tag}: never handed back");
                }
                FaultKind::LinkLoss { .. } => {
                    assert!(r.daemon.pilot_handbacks >= 1, "{tag}: never handed back");
                }
                FaultKind::ReleaseFails { .. } => {
                    let lost = r
                        .daemon
                        .events
                        .iter()
                        .filter(|e| matches!(e, ganpd::mission::Event::DropLost { .. }))
                        .count();
                    assert_eq!(lost, 1, "{tag}: one anchor lost");
                }
                FaultKind::PilotTakeover { .. } => judge_takeover(&r, &tag),
                FaultKind::MissionUpload => {
                    // Said once; the downloaded path flown to its end regardless (judged).
                    let said = r
                        .daemon
                        .statustext
                        .iter()
                        .filter(|t| t.contains("mission changed"))
                        .count();
                    assert_eq!(said, 1, "{tag}: {:?}", r.daemon.statustext);
                }
                FaultKind::DoubleRelease { id, .. } => {
                    // Two new ids in one window: neither bound, both named, kept for fusion.
                    let mut amb = r.daemon.ambiguous_ids.clone();
                    amb.sort();
                    assert_eq!(amb.len(), 2, "{tag}: {amb:?}");
                    assert!(amb.contains(&id), "{tag}: {amb:?}");
                    assert!(
                        r.daemon.statustext.iter().any(|t| t.contains("none bound")),
                        "{tag}: the ambiguity was not said"
                    );
                    let amb_events = r
                        .daemon
                        .events
                        .iter()
                        .filter(|e| matches!(e, ganpd::mission::Event::BindingAmbiguous { .. }))
                        .count();
                    assert_eq!(amb_events, 1, "{tag}");
                    // The stranger fell 0.8 m from the drop estimate both ids start at: its
                    // position is estimated from the ranges to it, so its error does not pass
                    // into every drop placed after it.
                    let a = r.sim.anchors.iter().find(|a| a.id == id).unwrap();
                    let (x, y) = (a.x_corr.or(a.x_est).unwrap(), a.y_corr.or(a.y_est).unwrap());
                    assert!(
                        (x - a.x).hypot(y - a.y) < 0.3,
                        "{tag}: {id} believed at {x:.2},{y:.2}, truly at {:.2},{:.2}",
                        a.x,
                        a.y
                    );
                }
                FaultKind::UwbDropout { .. } => {
                    assert!(
                        r.daemon.statustext.iter().any(|t| t.contains("UwbLost")),
                        "{tag}: no failsafe reported"
                    );
                }
                _ => {}
            }
        }
    }
}
