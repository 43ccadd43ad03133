//! `ganpd sitl` flies every shipped scenario and every shipped fault file with the real daemon
//! (core and drivers) against the simulated PX4/ArduPilot and DWM1001, 10 times faster than
//! real time. Judged on the simulator's truth: the mission completes, the true PDoP (best 4
//! of the anchors on the ground) stays within p^m along the flown trajectory, every released
//! anchor is in the daemon's state file (across a restart too), and the setpoint stream never
//! gaps beyond PX4's 1 s offboard-loss timeout outside a link-loss or restart window.

use ganpd::config::Autopilot;
use ganpd::dwm::Interface;
use ganpd::mission::scenario::Scenario;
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
        "{tag}: completed {} anchors {} max PDoP {:.3} gap {:.3} s at {:.1} s wall {:.1} s (paused {:.2} s) starts {} handbacks {} vision RMS {:.3} m (own map {:.3} m)",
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
        r.daemon.vision_error_own_map_rms_m
    );
    // The logs stay for a flight that fails its judgement (the caller removes them after).
    FLOWN_LOGS.lock().unwrap().push(log_dir);
    r
}

/// Log directories of the flights of this process, removed by [`judge`] when a flight passes.
static FLOWN_LOGS: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());

fn judge(r: &SitlReport, tag: &str) {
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
    judge_report(r, tag);
    if let Some(d) = log_dir {
        let _ = std::fs::remove_dir_all(d);
    }
}

fn judge_report(r: &SitlReport, tag: &str) {
    let m = &r.sim.metrics;
    assert!(m.completed, "{tag}: {:?}", r.sim.reason);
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
    assert!(
        (18.0..=22.0).contains(&r.daemon.setpoint_rate_hz),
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

/// A pilot takeover: paused and said so; handed back; resumed where it stood (the same
/// target as before the takeover) and said so.
fn judge_takeover(r: &SitlReport, tag: &str) {
    assert!(!r.daemon.takeovers.is_empty(), "{tag}");
    for t in &r.daemon.takeovers {
        assert!(t.handback_s.is_some(), "{tag}: never handed back: {t:?}");
        let (b, a) = (t.before.unwrap(), t.after.unwrap());
        assert!(
            (b[0] - a[0]).hypot(b[1] - a[1]) < 0.01,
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
    for p in &dir {
        let tag = p.file_stem().unwrap().to_string_lossy().to_string();
        let r = fly(p, Autopilot::Px4, None, &tag);
        judge(&r, &tag);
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
        judge(&r, &tag);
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
