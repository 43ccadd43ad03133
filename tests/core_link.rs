//! The promises of the MAVLink side, shown on the daemon core (`common::rig`: simulated clock,
//! every byte through the real codecs): the operator's start on PX4 and ArduPilot, frames from
//! other systems, signing (replays, timestamps across a restart), the three release mechanisms,
//! ODOMETRY output, the low-battery landing, and how often the state file is written.

use ganpd::config::{Autopilot, DropMechanism, StartMode, VisionMessage};
use ganpd::daemon::core::{Core, Output};
use ganpd::mav::autopilot::Phase;
use ganpd::mav::codec::{Decoded, Decoder};
use ganpd::mav::signing::Signing;
use ganpd::mission::scenario::Scenario;
use ganpd::record::Record;
use mavlink::dialects::common::*;

mod common;
use common::peer::SCENARIO;
use common::rig::*;

fn operator(flavour: Autopilot) -> Rig {
    let mut c = config();
    c.mavlink.start = StartMode::Operator;
    c.mavlink.autopilot = flavour;
    Rig::new(c, SCENARIO)
}

/// Mode and arm commands the core sent.
fn mode_or_arm(r: &Rig) -> Vec<MavCmd> {
    r.commands_since(0.0)
        .into_iter()
        .filter(|c| {
            matches!(
                c,
                MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
            )
        })
        .collect()
}

/// Before the pilot's switch: setpoints stream where the vehicle stands, nothing else moves.
fn waits_for_the_pilot(r: &mut Rig) {
    r.run(12.0);
    assert!(mode_or_arm(r).is_empty(), "{:?}", r.commands_since(0.0));
    assert!(r.on_ground && !r.armed);
    let sp = r.setpoints_between(r.t - 1.0, r.t);
    assert!(sp.len() >= 10, "{} setpoints in the last second", sp.len());
    // NED north = map y, east = map x: the hold is where the vehicle is.
    let last = sp.last().unwrap();
    let (e, n) = (f64::from(last[1]) - r.pos[0], f64::from(last[0]) - r.pos[1]);
    assert!(e.hypot(n) < 0.5, "setpoint {last:?} off the vehicle");
    assert_eq!(r.core.mission().last_reached(), 0);
}

/// After the switch: the mission flies, still without a mode or arm command of ours.
fn flies_after_the_switch(r: &mut Rig) {
    r.run_until("mission under way", 40.0, |r| {
        r.core.mission().last_reached() >= 10
    });
    assert!(r.pos[2] > 1.2, "height {:.2}", r.pos[2]);
    assert!(mode_or_arm(r).is_empty(), "{:?}", r.commands_since(0.0));
}

#[test]
fn operator_start_on_px4_sends_no_mode_or_arm_command_and_flies_on_the_pilots_switch() {
    let mut r = operator(Autopilot::Px4);
    waits_for_the_pilot(&mut r);
    r.armed = true;
    r.mode = PX4_OFFBOARD;
    flies_after_the_switch(&mut r);
    assert!(!r.commands_since(0.0).contains(&MavCmd::MAV_CMD_NAV_TAKEOFF));
}

#[test]
fn operator_start_on_ardupilot_takes_off_with_nav_takeoff_only() {
    let mut r = operator(Autopilot::Ardupilot);
    waits_for_the_pilot(&mut r);
    // The pilot arms in GUIDED on the ground: ArduCopter needs NAV_TAKEOFF to leave it (the
    // rig, like ArduCopter, ignores a GUIDED position target on the ground).
    r.armed = true;
    r.mode = AP_GUIDED;
    flies_after_the_switch(&mut r);
    let takeoff = r.command_params(MavCmd::MAV_CMD_NAV_TAKEOFF);
    assert_eq!(takeoff.len(), 1, "{takeoff:?}");
    let h = r.core.link().settings().takeoff_height_m as f32;
    assert_eq!(takeoff[0][6], h);
}

#[test]
fn ardupilot_flown_up_by_the_pilot_is_handed_over_without_a_takeoff() {
    let mut r = operator(Autopilot::Ardupilot);
    waits_for_the_pilot(&mut r);
    // Armed and flown up in LOITER by the pilot, then GUIDED selected in the air.
    r.armed = true;
    r.mode = AP_LOITER;
    r.pos[2] = 1.5;
    r.run(2.0);
    assert!(!r.core.link().flying());
    r.mode = AP_GUIDED;
    flies_after_the_switch(&mut r);
    assert!(!r.commands_since(0.0).contains(&MavCmd::MAV_CMD_NAV_TAKEOFF));
}

fn px4_heartbeat(custom_mode: u32, armed: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: if armed {
            MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        } else {
            MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        },
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn battery(percent: i8) -> MavMessage {
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        battery_remaining: percent,
        ..Default::default()
    })
}

fn local_position(height: f32) -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        z: -height,
        ..Default::default()
    })
}

/// Everything the core addressed (setpoints and commands) went to system `sys`.
fn all_addressed_to(r: &Rig, sys: u8) -> bool {
    r.sent.iter().all(|(_, m)| match m {
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) => s.target_system == sys,
        MavMessage::COMMAND_LONG(c) => c.target_system == sys,
        _ => true,
    })
}

#[test]
fn a_second_vehicle_and_a_ground_station_are_never_latched_or_acted_on() {
    let mut r = Rig::new(config(), SCENARIO);
    r.heartbeat_on = false;
    // First on the link: a GCS with the vehicle's system id, and vehicle 2 armed in OFFBOARD.
    let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        ..HEARTBEAT_DATA::default()
    });
    for _ in 0..30 {
        r.send_from(1, 190, &gcs);
        r.send_from(255, 190, &gcs);
        r.send_from(2, 1, &px4_heartbeat(PX4_OFFBOARD, true));
        r.send_from(2, 1, &local_position(10.0));
        r.run(0.1);
    }
    assert_eq!(r.core.link().target(), None);
    assert_eq!(r.core.link().phase(), &Phase::NoAutopilot);
    assert!(r.commands_since(0.0).is_empty() && r.setpoints_between(0.0, r.t).is_empty());
    // Our vehicle appears; the other one keeps talking, in POSCTL (which would pause us),
    // landed, at 30 m, with an empty battery, and acknowledging a release we never asked of it.
    r.heartbeat_on = true;
    r.flying();
    let (t0, reached) = (r.t, r.core.mission().last_reached());
    let landed = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
        landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND,
    });
    let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: MavCmd::MAV_CMD_DO_GRIPPER,
        result: MavResult::MAV_RESULT_ACCEPTED,
        target_system: 1,
        target_component: 191,
        ..COMMAND_ACK_DATA::default()
    });
    for k in 0..50 {
        if k % 10 == 0 {
            r.send_from(2, 1, &px4_heartbeat(PX4_POSCTL, true));
        }
        for m in [&landed, &local_position(30.0), &battery(3), &ack] {
            r.send_from(2, 1, m);
            // A component of our own system that is not the latched autopilot.
            r.send_from(1, 2, m);
        }
        r.run(0.1);
        assert!(
            r.core.link().height_m().is_some_and(|h| h < 3.0),
            "height {:?} taken from a foreign frame",
            r.core.link().height_m()
        );
    }
    assert_eq!(r.core.link().target(), Some((1, 1)));
    assert!(r.core.link().flying(), "{:?}", r.core.link().phase());
    assert!(r.core.mission().last_reached() > reached);
    assert!(!r.commands_since(t0).contains(&MavCmd::MAV_CMD_NAV_LAND));
    assert!(r.failsafes().is_empty(), "{:?}", r.failsafes());
    assert!(all_addressed_to(&r, 1));
}

#[test]
fn gcs_system_id_is_the_one_other_system_acted_on() {
    let run = |gcs: Option<u8>| {
        let mut c = config();
        c.mavlink.gcs_system_id = gcs;
        let mut r = Rig::new(c, SCENARIO);
        r.flying();
        let t0 = r.t;
        for _ in 0..5 {
            r.send_from(255, 190, &battery(5));
            r.run(0.2);
        }
        (r.commands_since(t0), r.failsafes())
    };
    let (cmds, fs) = run(None);
    assert!(
        !cmds.contains(&MavCmd::MAV_CMD_NAV_LAND) && fs.is_empty(),
        "{fs:?}"
    );
    let (cmds, fs) = run(Some(255));
    assert!(cmds.contains(&MavCmd::MAV_CMD_NAV_LAND), "{cmds:?}");
    assert!(fs.iter().any(|f| f.contains("battery")), "{fs:?}");
}

#[test]
fn a_low_battery_lands_once_and_says_so() {
    let mut r = Rig::new(config(), SCENARIO);
    r.battery_percent = 60;
    r.flying();
    r.run(3.0);
    assert!(r.failsafes().is_empty());
    r.battery_percent = 19; // below mission.battery_land_percent = 20
    let t0 = r.t;
    r.run_until("landed", 20.0, |r| !r.armed);
    let lands = r
        .commands_since(t0)
        .iter()
        .filter(|c| **c == MavCmd::MAV_CMD_NAV_LAND)
        .count();
    assert_eq!(lands, 1);
    let low: Vec<_> = r
        .failsafes()
        .into_iter()
        .filter(|f| f.contains("battery"))
        .collect();
    assert_eq!(low.len(), 1, "{low:?}");
    assert!(
        r.statustexts().iter().any(|t| t.contains("battery 19 %")),
        "{:?}",
        r.statustexts()
    );
    assert!(r.pos[2] < 0.05);
}

#[test]
fn with_signing_a_replayed_frame_is_dropped_at_the_core() {
    let key = [0x33u8; 32];
    let mut r = Rig::new(config(), SCENARIO);
    r.core
        .enable_signing(Signing::new(key, 1, 1_000, false), 1_000);
    r.signer = Some(Signing::new(key, 0, 0, false));
    r.run(0.5);
    // A genuine, signed heartbeat from before the flight: disarmed, in POSCTL.
    let old = r.frame(&px4_heartbeat(PX4_POSCTL, false));
    r.core.handle_datagram(r.t, &old);
    r.drain();
    r.flying();
    r.run(2.0);
    let reached = r.core.mission().last_reached();
    // Replayed in flight, it would pause the mission (not OFFBOARD, not armed).
    let before = r.records.len();
    for _ in 0..5 {
        r.core.handle_datagram(r.t, &old);
        r.drain();
        r.run(0.2);
    }
    assert!(r.core.link().flying(), "{:?}", r.core.link().phase());
    let refused = r.records[before..]
        .iter()
        .filter(|x| matches!(x, Record::MavlinkInput { what, .. } if what.starts_with("Replay")))
        .count();
    assert_eq!(refused, 5);
    r.run(2.0);
    assert!(r.core.mission().last_reached() > reached);
}

/// The signing timestamp of a signed frame (6 bytes after the link id, 13 bytes from the end).
fn signing_timestamp(raw: &[u8]) -> u64 {
    let t = &raw[raw.len() - 12..raw.len() - 6];
    u64::from_le_bytes([t[0], t[1], t[2], t[3], t[4], t[5], 0, 0])
}

#[test]
fn the_signing_timestamp_never_goes_back_across_a_restart_on_a_clock_in_the_past() {
    let dir = std::env::temp_dir().join(format!("ganpd-signing-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key_file = dir.join("key");
    std::fs::write(&key_file, "a passphrase\n").unwrap();
    let mut cfg = config();
    cfg.mavlink.signing_key_file = Some(key_file);
    let key =
        ganpd::mav::signing::key_from_file(cfg.mavlink.signing_key_file.as_ref().unwrap()).unwrap();
    // First boot with a correct clock (2026), flying for 25 s.
    let now_2026: u128 = 1_797_000_000_000_000;
    let (s, base) = ganpd::daemon::service::signing_at(&cfg, None, now_2026)
        .unwrap()
        .unwrap();
    let mut a = Rig::new(cfg.clone(), SCENARIO);
    a.core.enable_signing(s, base);
    a.signer = Some(Signing::new(key, 0, 0, false));
    a.signer_base = base;
    a.flying();
    a.run(20.0);
    let last_sent = a
        .sent_raw
        .iter()
        .map(|(_, b)| signing_timestamp(b))
        .max()
        .unwrap();
    let snap = a.last_persist.clone().expect("a state was persisted");
    assert!(snap.signing_timestamp.unwrap() > last_sent);
    // The autopilot's view of our stream: it accepted every frame.
    let mut autopilot = Signing::new(key, 0, 0, false);
    for (_, b) in &a.sent_raw {
        assert_eq!(autopilot.check(b, true), Ok(()));
    }
    // Killed; restarted on a companion whose clock booted in 2015.
    let (s, base) = ganpd::daemon::service::signing_at(&cfg, snap.signing_timestamp, 0)
        .unwrap()
        .unwrap();
    let scenario = Scenario::parse("core.toml", SCENARIO).unwrap();
    let mut b = Core::new(cfg, &scenario, None, Some(&snap)).unwrap();
    b.enable_signing(s, base);
    let mut frames = Vec::new();
    let mut dec = Decoder::new();
    let mut t = 0.0;
    while t < 3.0 {
        t += 0.01;
        b.handle_timeout(t);
        while let Some(o) = b.poll_output() {
            if let Output::Mavlink(bytes) = o {
                dec.push(&bytes);
                while let Some(Decoded::Frame(f)) = dec.next(true) {
                    frames.push(f.raw.clone());
                }
            }
        }
    }
    assert!(frames.len() >= 3, "{} frames", frames.len());
    for f in &frames {
        assert!(signing_timestamp(f) > last_sent);
        assert_eq!(
            autopilot.check(f, true),
            Ok(()),
            "refused after the restart"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Fly until the first release; the commands and parameters the core used.
fn first_release(cfg: ganpd::config::DaemonConfig) -> (Rig, Vec<MavCmd>) {
    let mut r = Rig::new(cfg, SCENARIO);
    r.flying();
    r.run_until("a release", 60.0, |r| r.spares.len() < 4);
    r.run_until("the anchor bound", 15.0, |r| {
        r.core.mission().map().index_of(0x2001).is_some()
    });
    let releases = r
        .commands_since(0.0)
        .into_iter()
        .filter(|c| {
            matches!(
                c,
                MavCmd::MAV_CMD_DO_GRIPPER
                    | MavCmd::MAV_CMD_DO_SET_SERVO
                    | MavCmd::MAV_CMD_DO_SET_ACTUATOR
            )
        })
        .collect();
    (r, releases)
}

#[test]
fn a_servo_release_sends_do_set_servo_with_the_configured_output_and_pwm() {
    let mut c = config();
    c.drop.mechanism = DropMechanism::Servo;
    c.drop.servo_number = 10;
    c.drop.servo_release_pwm = 1850;
    let (r, releases) = first_release(c);
    assert_eq!(releases, vec![MavCmd::MAV_CMD_DO_SET_SERVO]);
    let p = r.command_params(MavCmd::MAV_CMD_DO_SET_SERVO)[0];
    assert_eq!((p[0], p[1]), (10.0, 1850.0));
}

#[test]
fn an_actuator_release_sets_only_its_actuator() {
    let mut c = config();
    c.drop.mechanism = DropMechanism::Actuator;
    c.drop.actuator_index = 3;
    c.drop.actuator_release_value = 0.75;
    let (r, releases) = first_release(c);
    assert_eq!(releases, vec![MavCmd::MAV_CMD_DO_SET_ACTUATOR]);
    let p = r.command_params(MavCmd::MAV_CMD_DO_SET_ACTUATOR)[0];
    assert_eq!(p[2], 0.75);
    for k in [0, 1, 3, 4, 5] {
        assert!(p[k].is_nan(), "param{} = {}", k + 1, p[k]);
    }
    assert_eq!(p[6], 0.0);
}

#[test]
fn odometry_output_carries_each_fix_in_ned_with_its_covariance() {
    let mut c = config();
    c.mavlink.vision_message = VisionMessage::Odometry;
    let mut r = Rig::new(c, SCENARIO);
    r.flying();
    let t0 = r.t;
    let mut worst: f64 = 0.0;
    let mut n = 0;
    while r.t < t0 + 5.0 {
        let seen = r.sent.len();
        r.run(0.1);
        for (_, m) in &r.sent[seen..] {
            if let MavMessage::ODOMETRY(o) = m {
                n += 1;
                assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
                assert_eq!(
                    o.estimator_type,
                    MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION
                );
                let (cn, ce) = (o.pose_covariance[0], o.pose_covariance[6]);
                assert!(cn > 0.0 && ce > 0.0 && cn < 1.0 && ce < 1.0, "{cn} {ce}");
                // NED: x north = map y, y east = map x; the vehicle moved at most 0.5 m since.
                let d = (f64::from(o.x) - r.pos[1]).hypot(f64::from(o.y) - r.pos[0]);
                worst = worst.max(d);
            }
        }
    }
    assert!(n >= 45, "{n} ODOMETRY messages in 5 s");
    assert!(worst < 0.6, "ODOMETRY {worst:.2} m from the vehicle");
    assert!(
        r.sent_of(|m| matches!(m, MavMessage::VISION_POSITION_ESTIMATE(_)).then_some(()))
            .is_empty()
    );
}

#[test]
fn frames_are_encoded_as_the_vehicles_system_and_our_component() {
    // The rig's own encoder gives system 1 component 1; the core speaks as 1/191.
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    let mut dec = Decoder::new();
    for (_, b) in &r.sent_raw {
        dec.push(b);
    }
    let mut n = 0;
    while let Some(Decoded::Frame(f)) = dec.next(true) {
        assert_eq!((f.header.system_id, f.header.component_id), (1, 191));
        n += 1;
    }
    assert!(n > 50);
}

/// The joint estimator refines the dropped anchors a few times a second; those refinements
/// reach the state file at most once a second, while a drop goes out at once, and the last
/// refinement is written when the daemon stops.
#[test]
fn refinements_reach_the_state_file_once_a_second_and_drops_at_once() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run_until("two anchors bound", 60.0, |r| {
        r.core.mission().map().index_of(0x2002).is_some()
    });
    r.run(20.0);
    let (mut refinements, mut others) = (0, 0);
    for w in r.persists.windows(2) {
        let ((ta, a), (tb, b)) = (&w[0], &w[1]);
        if a.differs_only_in_estimates(b) {
            refinements += 1;
            assert!(tb - ta >= 1.0 - 1e-9, "refinements {:.2} s apart", tb - ta);
        } else {
            others += 1;
        }
    }
    assert!(refinements >= 5, "{refinements} refinements written");
    assert!(others >= 2, "{others} other changes");
    // Each drop is in a snapshot written at the time of its release's acknowledgement step.
    for id in ["2001", "2002"] {
        let first = r
            .persists
            .iter()
            .find(|(_, s)| s.dropped.iter().any(|d| d.id == id))
            .map(|(t, _)| *t)
            .unwrap();
        let bound = r
            .records
            .iter()
            .find_map(|x| match x {
                Record::Mission {
                    event: ganpd::mission::Event::AnchorBound { t, id: a, .. },
                } if a.0 == u16::from_str_radix(id, 16).unwrap() => Some(*t),
                Record::Mission {
                    event: ganpd::mission::Event::Dropped { t, id: a, .. },
                } if a.0 == u16::from_str_radix(id, 16).unwrap() => Some(*t),
                _ => None,
            })
            .unwrap();
        assert!(
            (first - bound).abs() < 0.02,
            "{id}: written {first:.2}, event {bound:.2}"
        );
    }
    // Stopping writes the held-back refinement: the state then matches the map.
    r.run(0.35);
    r.core.flush_state();
    r.drain();
    let last = r.last_persist.clone().unwrap();
    let map = r.core.mission().map();
    for d in &last.dropped {
        let a = &map.anchors()[map
            .index_of(u16::from_str_radix(&d.id, 16).unwrap())
            .unwrap()];
        assert_eq!([a.position.x, a.position.y], d.position, "{}", d.id);
    }
}

#[test]
fn the_autopilots_velocity_reaches_the_mission_in_the_map_frame_while_fresh() {
    // The core hands the mission LOCAL_POSITION_NED's velocity (north, east) turned into the
    // map frame (default `frame.map_x_heading_deg` 90: map x east, y north), for the joint
    // estimator's motion factor; without a fresh one (0.5 s) it hands none.
    let mut r = operator(Autopilot::Px4);
    r.run(2.0);
    let still = r
        .core
        .mission()
        .velocity()
        .expect("a velocity on the ground");
    assert!(still.norm() < 1e-6, "{still:?}");
    r.armed = true;
    r.mode = PX4_OFFBOARD;
    let mut seen = 0;
    r.run_until("moving along the path", 40.0, |r| {
        r.core.mission().last_reached() >= 10
    });
    for _ in 0..20 {
        r.run(0.3);
        // What the rig's last LOCAL_POSITION_NED said, from its map positions (its vx, vy
        // are north and east): the mission must hold the same vector in the map frame.
        let [ex, ey] = r.local_velocity_map;
        let v = r.core.mission().velocity().expect("fresh");
        if ex.hypot(ey) > 1.0 {
            seen += 1;
        }
        assert!(
            (v.x - ex).abs() < 1e-3 && (v.y - ey).abs() < 1e-3,
            "mission {v:?}, vehicle x {ex:.3} y {ey:.3}"
        );
    }
    assert!(seen >= 5, "moving in {seen} of 20 steps");
    r.heartbeat_on = false;
    r.run(1.0);
    assert_eq!(
        r.core.mission().velocity(),
        None,
        "a stale velocity is kept"
    );
}

#[test]
fn a_daemon_restarted_mid_flight_keeps_the_rehearsals_forecast() {
    // The rehearsal before take-off gives the budget forecast its profile (what the planner
    // flown still dropped past each horizon). A daemon killed in flight and restarted on the
    // same mission rehearses again and keeps that profile for the plans after the restart;
    // restored onto another path (here the stored path reversed) it keeps none, since the
    // profile's path points would not be this path's.
    let cfg = config();
    let mut a = Rig::new(cfg.clone(), SCENARIO);
    let before = a
        .core
        .mission()
        .rehearsal()
        .cloned()
        .expect("the default planner rehearses");
    assert!(before.completed && !before.profile.is_empty(), "{before:?}");
    a.flying();
    a.run(20.0);
    let snap = a.last_persist.clone().expect("a state was persisted");
    let scenario = Scenario::parse("core.toml", SCENARIO).unwrap();
    let b = Core::new(cfg.clone(), &scenario, None, Some(&snap)).unwrap();
    assert_eq!(b.mission().rehearsal(), Some(&before));
    let mut other = snap.clone();
    other.progress.path = other.progress.path.iter().rev().copied().collect();
    let c = Core::new(cfg, &scenario, None, Some(&other)).unwrap();
    assert_eq!(c.mission().rehearsal(), None);
    assert_eq!(c.mission().path().len(), other.progress.path.len());
}
