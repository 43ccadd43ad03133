//! The daemon core driven without I/O and on a simulated clock (`common::rig`): a DWM1001
//! shell and a PX4-like autopilot emulated in process, every byte through the real codecs. Each
//! test provokes one failsafe or end-of-mission path and checks what the core commands.

use ganpd::config::FailsafeAction;
use ganpd::daemon::core::Output;
use ganpd::math::geometry::Vec2;
use ganpd::math::pdop::selected_pdop;
use ganpd::mav::codec::{Decoded, Decoder};
use ganpd::mav::signing::Signing;
use ganpd::record::Record;
use mavlink::dialects::common::*;

mod common;
use common::peer::SCENARIO;
use common::rig::{Rig, config};

#[test]
fn uwb_loss_holds_then_lands_after_the_timeout() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(2.0);
    r.uwb_on = false;
    let t_loss = r.t;
    r.run(1.5);
    assert!(
        r.failsafes().iter().any(|f| f.starts_with("UwbLost")),
        "{:?}",
        r.failsafes()
    );
    // Holding: every setpoint since the failsafe is the same point.
    let sp = r.setpoints_between(t_loss + 1.2, r.t);
    assert!(sp.len() >= 4);
    assert!(sp.windows(2).all(|w| w[0] == w[1]), "hold point moves");
    assert!(!r.commands_since(t_loss).contains(&MavCmd::MAV_CMD_NAV_LAND));
    // action_after_s = 3: the configured action (land) follows.
    r.run(3.0);
    assert!(r.commands_since(t_loss).contains(&MavCmd::MAV_CMD_NAV_LAND));
    let texts: Vec<String> = r
        .sent
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::STATUSTEXT(s) => Some(s.text.to_str().unwrap_or("").to_string()),
            _ => None,
        })
        .collect();
    assert!(
        texts.iter().any(|t| t.contains("failsafe UwbLost")),
        "{texts:?}"
    );
}

#[test]
fn uwb_back_before_the_timeout_clears_the_failsafe_and_the_mission_goes_on() {
    let mut cfg = config();
    cfg.failsafe.action = FailsafeAction::Land;
    let mut r = Rig::new(cfg, SCENARIO);
    r.flying();
    r.run(2.0);
    r.uwb_on = false;
    r.run(1.5);
    let reached = r.core.mission().last_reached();
    r.uwb_on = true;
    r.run(0.5);
    assert!(
        r.failsafes().iter().any(|f| f.contains("cleared")),
        "{:?}",
        r.failsafes()
    );
    r.run(5.0);
    assert!(
        r.core.mission().last_reached() > reached,
        "mission did not go on"
    );
    assert!(!r.commands_since(0.0).contains(&MavCmd::MAV_CMD_NAV_LAND));
}

#[test]
fn pdop_above_the_limit_holds_at_the_last_good_point() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    // The vehicle is put far down the corridor, beyond what the anchors cover. No vehicle
    // flies 40 m in a step, so the fusion refuses the fixes there for its jump window
    // (0.5 s, `fusion::plausible_step`) before it takes them.
    r.pos[0] = 45.0;
    r.target = None;
    // Not at once: the map's PDoP must then stay above p^m for failsafe.pdop_hold_s (1 s).
    r.run(0.5);
    assert!(!r.failsafes().iter().any(|f| f.starts_with("PdopHigh")));
    r.run(1.5);
    assert!(
        r.failsafes().iter().any(|f| f.starts_with("PdopHigh")),
        "{:?}",
        r.failsafes()
    );
    let sp = r.setpoints_between(r.t - 0.2, r.t);
    let hold = sp.last().unwrap();
    // NED east = map x: the hold point is back near the start, not at 45 m.
    assert!(f64::from(hold[1]) < 20.0, "hold at {hold:?}");
}

/// A slow drift out of coverage: the last good fix is at the edge (PDoP just under p^m), and a
/// hold there would keep losing the limit to the hover's noise. The hold goes back along the
/// track to a point with the planner's reserve (path limit, range margin).
#[test]
fn pdop_above_the_limit_after_a_drift_retreats_to_a_point_with_reserve() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    r.frozen = true;
    while !r.failsafes().iter().any(|f| f.starts_with("PdopHigh")) {
        assert!(r.pos[1] < 40.0, "no PdopHigh failsafe: {:?}", r.failsafes());
        r.pos[1] += 0.03;
        r.run(0.1);
    }
    let lim = r.core.mission().limits();
    let map = r.core.mission().map().positions();
    let pdop = |x: f64, y: f64| {
        selected_pdop(&map, Vec2::new(x, y), lim.planning_range_m(), lim.selection)
    };
    // The last fix within p^m, which the hold used to be.
    let edge = r
        .records
        .iter()
        .rev()
        .find_map(|rec| match rec {
            Record::Fix { map_pdop, x, y, .. } if map_pdop.is_some_and(|m| m <= lim.pdop_max) => {
                Some((*x, *y))
            }
            _ => None,
        })
        .unwrap();
    assert!(pdop(edge.0, edge.1) > lim.path_limit(), "{edge:?}");
    r.frozen = false;
    r.run(0.3);
    let hold = *r.setpoints_between(r.t - 0.2, r.t).last().unwrap();
    // NED north = map y, east = map x.
    let (hx, hy) = (f64::from(hold[1]), f64::from(hold[0]));
    assert!(pdop(hx, hy) <= lim.path_limit(), "hold at ({hx}, {hy})");
    assert!(hy < edge.1 - 0.5, "hold ({hx}, {hy}), edge {edge:?}");
}

#[test]
fn heartbeat_loss_stops_setpoints_until_the_autopilot_is_back_in_offboard() {
    let mut r = Rig::new(config(), SCENARIO);
    r.flying();
    r.run(1.0);
    r.heartbeat_on = false;
    let t0 = r.t;
    r.run(4.0);
    assert!(
        r.setpoints_between(t0 + 3.2, r.t).is_empty(),
        "still commanding"
    );
    r.heartbeat_on = true;
    let t1 = r.t;
    r.run(1.5);
    assert!(
        !r.setpoints_between(t1 + 1.0, r.t).is_empty(),
        "did not resume"
    );
    // It came back in OFFBOARD: no mode request was needed or sent.
    assert!(!r.commands_since(t0).contains(&MavCmd::MAV_CMD_DO_SET_MODE));
}

#[test]
fn no_feasible_placement_holds_then_takes_the_end_action() {
    let none = SCENARIO
        .replace("spare_anchors = 4", "spare_anchors = 0")
        .replace(
            "spare_ids = [\"2001\", \"2002\", \"2003\", \"2004\"]",
            "spare_ids = []",
        );
    let mut r = Rig::new(config(), &none);
    r.spares.clear();
    r.flying();
    r.run_until("no placement", 20.0, |r| {
        r.failsafes().iter().any(|f| f.starts_with("NoPlacement"))
    });
    let t = r.t;
    assert!(!r.commands_since(t).contains(&MavCmd::MAV_CMD_NAV_LAND));
    r.run(3.5);
    assert!(
        r.commands_since(t).contains(&MavCmd::MAV_CMD_NAV_LAND),
        "end action (land) not taken"
    );
}

#[test]
fn landing_at_the_end_turns_the_onboard_dwm1001_into_an_anchor() {
    let short = SCENARIO.replace("[40.0, 2.5]", "[6.0, 2.5]");
    let mut r = Rig::new(config(), &short);
    r.flying();
    r.run_until("landed", 90.0, |r| {
        r.records
            .iter()
            .any(|x| matches!(x, Record::BecameAnchor { .. }))
    });
    let text = String::from_utf8_lossy(&r.serial_written).to_string();
    let aps = text
        .lines()
        .flat_map(|l| l.split('\r'))
        .find(|l| l.starts_with("aps "))
        .unwrap_or_else(|| panic!("no aps in {text:?}"));
    let mm: Vec<i64> = aps[4..].split(' ').map(|v| v.parse().unwrap()).collect();
    // The landed position in millimetres, near the path's end.
    assert!(
        (mm[0] - 6000).abs() < 600 && (mm[1] - 2500).abs() < 600,
        "{aps}"
    );
    assert!(text.contains("nma\r"));
    assert!(
        r.core.mission().map().index_of(0x0C2A).is_some(),
        "the drone joins the map"
    );
}

#[test]
fn signed_link_refuses_unsigned_frames_and_signs_its_own() {
    let key = [0x5au8; 32];
    let mut r = Rig::new(config(), SCENARIO);
    r.core
        .enable_signing(Signing::new(key, 1, 1_000, false), 1_000);
    // An unsigned autopilot is not latched onto.
    r.run(3.0);
    assert!(r.core.link().target().is_none());
    assert!(
        r.records.iter().any(
            |x| matches!(x, Record::MavlinkInput { what, .. } if what.starts_with("Unsigned"))
        )
    );
    // Signed with the right key: latched, and it flies.
    r.signer = Some(Signing::new(key, 0, 0, false));
    r.flying();
    // Everything the core sent is signed with the key, timestamps increasing.
    let mut check = Signing::new(key, 9, 0, false);
    let mut n = 0;
    let mut frames = Vec::new();
    // The raw frames the core sends over one more second.
    let mut dec = Decoder::new();
    for _ in 0..100 {
        r.t += 0.01;
        r.core.handle_timeout(r.t);
        while let Some(o) = r.core.poll_output() {
            if let Output::Mavlink(b) = o {
                dec.push(&b);
                while let Some(Decoded::Frame(f)) = dec.next(true) {
                    frames.push(*f);
                }
            }
        }
    }
    for f in &frames {
        assert!(f.signed, "unsigned frame sent");
        assert_eq!(
            check.check(&f.raw, true),
            Ok(()),
            "bad signature or replayed timestamp"
        );
        n += 1;
    }
    assert!(n >= 20, "{n} frames");
    // A wrong key is refused.
    r.signer = Some(Signing::new([1u8; 32], 0, 0, false));
    let before = r.records.len();
    r.run(1.5);
    assert!(r.records[before..].iter().any(
        |x| matches!(x, Record::MavlinkInput { what, .. } if what.starts_with("BadSignature"))
    ));
}
