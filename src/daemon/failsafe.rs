//! The daemon's failsafes, sans-IO: which one is active, its hysteresis, the hold point and the
//! retreat to a point with reserve, the escalation to the configured action after a hold runs
//! out, and the return along the flown path.
//!
//! The core feeds it fixes and times and asks it where to hold; it answers with outputs the core
//! carries out (a record and a STATUSTEXT for each event, a landing). It reads no clock and
//! holds no I/O, like every part of the core.

use crate::config::FailsafeAction;
use crate::math::geometry::Vec2;
use crate::record::{FailsafeEvent, FailsafeKind};
use std::collections::VecDeque;

/// A failsafe re-entered within this long of clearing keeps its original start, seconds: a
/// hold that keeps flapping still reaches its action.
const FLAP_WINDOW_S: f64 = 10.0;
/// The flown track is kept at this spacing, metres.
const TRACK_SPACING_M: f64 = 1.0;

/// Settings (from the `[failsafe]` and `[mission]` config sections).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FailsafeSettings {
    /// The map's PDoP must stay above (below) p^m this long to start (clear) PdopHigh, s.
    pub pdop_hold_s: f64,
    /// A hold runs this long before its action, seconds.
    pub action_after_s: f64,
    /// The action after a UwbLost or PdopHigh hold.
    pub action: FailsafeAction,
    /// The action after a NoPlacement hold (the mission's end action, never `wait`).
    pub no_placement_action: FailsafeAction,
    /// No fix for this long in flight: UwbLost, seconds.
    pub uwb_timeout_s: f64,
    /// A return waypoint counts as reached within this radius (at least 0.5 m), metres.
    pub acceptance_radius_m: f64,
    /// Land when the battery falls below this, percent.
    pub battery_land_percent: f64,
}

/// How loudly the operator is told.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Severity {
    Notice,
    Warning,
    Critical,
}

/// What the core must do.
#[derive(Debug, Clone, PartialEq)]
pub enum FailsafeOutput {
    /// Record `event` with the text `what`, and send the operator `status` at `severity`.
    Event {
        event: FailsafeEvent,
        what: String,
        status: Option<(Severity, String)>,
    },
    /// Command a landing.
    Land,
}

#[derive(Debug, Clone)]
struct Active {
    kind: FailsafeKind,
    since: f64,
    hold: Vec2,
    acted: bool,
}

/// The failsafes' state.
#[derive(Debug, Clone)]
pub struct Failsafes {
    s: FailsafeSettings,
    active: Option<Active>,
    pdop_bad_since: Option<f64>,
    pdop_good_since: Option<f64>,
    last_cleared: Option<(FailsafeKind, f64, f64)>,
    last_good: Option<Vec2>,
    flown: Vec<Vec2>,
    returning: Option<Vec<Vec2>>,
    battery_low: bool,
    out: VecDeque<FailsafeOutput>,
}

impl Failsafes {
    /// No failsafe active.
    pub fn new(s: FailsafeSettings) -> Self {
        Self {
            s,
            active: None,
            pdop_bad_since: None,
            pdop_good_since: None,
            last_cleared: None,
            last_good: None,
            flown: Vec::new(),
            returning: None,
            battery_low: false,
            out: VecDeque::new(),
        }
    }

    /// The active failsafe, if any.
    pub fn active(&self) -> Option<FailsafeKind> {
        self.active.as_ref().map(|a| a.kind)
    }

    /// Whether the mission must not steer: a hold or the return is flying the vehicle.
    pub fn in_control(&self) -> bool {
        self.active.is_some() || self.returning.is_some()
    }

    /// Where to fly instead of the mission: the next return waypoint once a hold has turned
    /// into the return, else the hold point.
    pub fn target(&self) -> Option<Vec2> {
        match (&self.returning, &self.active) {
            (Some(r), _) => r.first().copied(),
            (None, Some(a)) => Some(a.hold),
            (None, None) => None,
        }
    }

    /// The last fix whose map PDoP was within p^m.
    pub fn last_good(&self) -> Option<Vec2> {
        self.last_good
    }

    /// Where a PdopHigh hold may retreat, latest first: the last good fix, then the flown
    /// track back (1 m apart). The core picks the first with reserve in today's map.
    pub fn retreat_candidates(&self) -> impl Iterator<Item = Vec2> + '_ {
        self.last_good
            .iter()
            .chain(self.flown.iter().rev())
            .copied()
    }

    /// A fix at `p` at `now` whose map PDoP is within p^m (`good`) or not. Returns whether the
    /// PDoP has been above p^m for the hold time in flight: the core then begins PdopHigh.
    pub fn on_fix(&mut self, now: f64, p: Vec2, good: bool, flying: bool) -> bool {
        let hold = self.s.pdop_hold_s;
        if good {
            self.pdop_bad_since = None;
            self.pdop_good_since.get_or_insert(now);
        } else {
            self.pdop_good_since = None;
            self.pdop_bad_since.get_or_insert(now);
        }
        let good_long = self.pdop_good_since.is_some_and(|t| now - t >= hold);
        let bad_long = self.pdop_bad_since.is_some_and(|t| now - t >= hold);
        if !good {
            return flying && bad_long;
        }
        self.last_good = Some(p);
        if flying
            && self
                .flown
                .last()
                .is_none_or(|q| (q - p).norm() >= TRACK_SPACING_M)
        {
            self.flown.push(p);
        }
        if let Some(fs) = &self.active {
            let clears = match fs.kind {
                FailsafeKind::UwbLost => true,
                FailsafeKind::PdopHigh => good_long,
                FailsafeKind::NoPlacement => false,
            };
            if !fs.acted && clears {
                let kind = fs.kind;
                let what = format!("{kind:?} cleared");
                self.last_cleared = Some((kind, fs.since, now));
                self.active = None;
                self.out.push_back(FailsafeOutput::Event {
                    event: FailsafeEvent::Cleared { kind },
                    status: Some((Severity::Notice, format!("ganpd: {what}"))),
                    what,
                });
            }
        }
        false
    }

    /// Whether UwbLost is due at `now`: in flight, no fix since `last_fix` for the timeout, and
    /// not already held for it.
    pub fn uwb_lost_due(&self, now: f64, last_fix: Option<f64>, flying: bool) -> bool {
        last_fix.is_some_and(|f| now >= f + self.s.uwb_timeout_s)
            && flying
            && self.active() != Some(FailsafeKind::UwbLost)
    }

    /// Begin `kind` at `now`, holding at `hold` (the core chose it: a retreat point with
    /// reserve, the last good fix, or the path's start). Nothing when it is already active.
    pub fn begin(&mut self, now: f64, kind: FailsafeKind, hold: Vec2) {
        if self.active() == Some(kind) {
            return;
        }
        let since = match self.last_cleared {
            Some((k, since, cleared)) if k == kind && now - cleared < FLAP_WINDOW_S => since,
            _ => now,
        };
        self.active = Some(Active {
            kind,
            since,
            hold,
            acted: false,
        });
        let what = format!("{kind:?}: holding at {:.2},{:.2}", hold.x, hold.y);
        self.out.push_back(FailsafeOutput::Event {
            event: FailsafeEvent::Began {
                kind,
                hold: [hold.x, hold.y],
            },
            status: Some((Severity::Critical, format!("ganpd failsafe {what}"))),
            what,
        });
    }

    /// Whether a hold of `kind` is active.
    pub fn is_active(&self, kind: FailsafeKind) -> bool {
        self.active() == Some(kind)
    }

    /// The battery at `percent`: below the limit, once, land.
    pub fn battery(&mut self, percent: f64) {
        if percent < self.s.battery_land_percent && !self.battery_low {
            self.battery_low = true;
            let text = format!("ganpd: battery {percent:.0} %: landing");
            self.out.push_back(FailsafeOutput::Event {
                event: FailsafeEvent::BatteryLow { percent },
                what: text.clone(),
                status: Some((Severity::Warning, text)),
            });
            self.out.push_back(FailsafeOutput::Land);
        }
    }

    /// Advance to `now`: a hold that ran out takes its action.
    pub fn handle_timeout(&mut self, now: f64) {
        let Some(fs) = self.active.as_mut() else {
            return;
        };
        if fs.acted || now < fs.since + self.s.action_after_s {
            return;
        }
        fs.acted = true;
        let (kind, since) = (fs.kind, fs.since);
        let action = if kind == FailsafeKind::NoPlacement {
            self.s.no_placement_action
        } else {
            self.s.action
        };
        let what = format!("{kind:?} after {:.0} s: {action:?}", now - since);
        self.out.push_back(FailsafeOutput::Event {
            event: FailsafeEvent::Escalated {
                kind,
                after_s: now - since,
                action,
            },
            status: Some((Severity::Critical, format!("ganpd failsafe {what}"))),
            what,
        });
        match action {
            FailsafeAction::Wait => {}
            FailsafeAction::Land => self.out.push_back(FailsafeOutput::Land),
            FailsafeAction::Return => {
                let mut route = self.flown.clone();
                route.reverse();
                self.returning = Some(route);
            }
        }
    }

    /// The vehicle at `p` at `now`: on the return, pass the waypoints reached; at the end,
    /// land. Returns whether the return just ended (the mission is over).
    pub fn step_return(&mut self, p: Vec2) -> bool {
        let r = self.s.acceptance_radius_m.max(0.5);
        let Some(route) = self.returning.as_mut() else {
            return false;
        };
        while route.first().is_some_and(|q| (q - p).norm() <= r) {
            route.remove(0);
        }
        if !route.is_empty() {
            return false;
        }
        self.returning = None;
        self.out.push_back(FailsafeOutput::Event {
            event: FailsafeEvent::Returned,
            what: "returned along the flown path: landing".into(),
            status: None,
        });
        self.out.push_back(FailsafeOutput::Land);
        true
    }

    /// When [`Failsafes::handle_timeout`] (or the UWB timeout) is next due.
    pub fn poll_timeout(&self, last_fix: Option<f64>) -> f64 {
        let mut t = f64::INFINITY;
        if let Some(fs) = &self.active {
            if !fs.acted {
                t = t.min(fs.since + self.s.action_after_s);
            }
        }
        if let Some(f) = last_fix {
            if self.active.is_none() {
                t = t.min(f + self.s.uwb_timeout_s);
            }
        }
        t
    }

    /// The next output, if any.
    pub fn poll_output(&mut self) -> Option<FailsafeOutput> {
        self.out.pop_front()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> FailsafeSettings {
        FailsafeSettings {
            pdop_hold_s: 1.0,
            action_after_s: 10.0,
            action: FailsafeAction::Return,
            no_placement_action: FailsafeAction::Land,
            uwb_timeout_s: 1.0,
            acceptance_radius_m: 0.3,
            battery_land_percent: 20.0,
        }
    }

    fn outputs(f: &mut Failsafes) -> Vec<FailsafeOutput> {
        std::iter::from_fn(|| f.poll_output()).collect()
    }

    #[test]
    fn pdop_high_needs_the_hold_time_both_ways_and_a_flap_keeps_its_clock() {
        let mut f = Failsafes::new(settings());
        let p = Vec2::new(1.0, 2.0);
        assert!(!f.on_fix(0.0, p, true, true));
        assert!(!f.on_fix(0.5, p, false, true), "bad for 0 s");
        assert!(f.on_fix(1.5, p, false, true), "bad for 1 s");
        f.begin(1.5, FailsafeKind::PdopHigh, p);
        assert!(f.in_control() && f.target() == Some(p));
        // Good again: clears only after the hold time.
        f.on_fix(2.0, p, true, true);
        assert!(f.is_active(FailsafeKind::PdopHigh));
        f.on_fix(3.0, p, true, true);
        assert_eq!(f.active(), None);
        // Back within 10 s: the clock of the first hold keeps running.
        f.begin(5.0, FailsafeKind::PdopHigh, p);
        assert_eq!(f.poll_timeout(None), 11.5);
        outputs(&mut f);
        f.handle_timeout(11.5);
        let out = outputs(&mut f);
        assert!(
            matches!(
                &out[0],
                FailsafeOutput::Event {
                    event: FailsafeEvent::Escalated {
                        action: FailsafeAction::Return,
                        ..
                    },
                    ..
                }
            ),
            "{out:?}"
        );
    }

    #[test]
    fn the_return_flies_the_track_back_and_lands() {
        let mut f = Failsafes::new(settings());
        for k in 0..5 {
            f.on_fix(f64::from(k), Vec2::new(f64::from(k) * 2.0, 0.0), true, true);
        }
        assert_eq!(
            f.retreat_candidates().count(),
            6,
            "last good, then 5 track points"
        );
        assert!(f.uwb_lost_due(5.5, Some(4.0), true));
        assert!(!f.uwb_lost_due(5.5, Some(4.0), false));
        f.begin(5.5, FailsafeKind::UwbLost, Vec2::new(8.0, 0.0));
        f.handle_timeout(15.5);
        // The return flies the track back from its latest point (the hold stays active, so
        // the hold no longer steers: a core that preferred it hovered there for good).
        assert_eq!(f.target(), Some(Vec2::new(8.0, 0.0)));
        outputs(&mut f);
        // The hold acted; a fix no longer clears it, and the route is there.
        f.on_fix(16.0, Vec2::new(8.0, 0.0), true, true);
        assert!(f.is_active(FailsafeKind::UwbLost));
        assert!(!f.step_return(Vec2::new(8.0, 0.0)));
        assert_eq!(
            f.target(),
            Some(Vec2::new(6.0, 0.0)),
            "the next track point back"
        );
        // Waypoints are passed in order: being near a later one skips nothing.
        assert!(!f.step_return(Vec2::new(0.1, 0.0)));
        for x in [6.0, 4.0, 2.0] {
            assert!(!f.step_return(Vec2::new(x, 0.2)));
        }
        assert!(f.step_return(Vec2::new(0.1, 0.0)));
        let out = outputs(&mut f);
        assert_eq!(out.last(), Some(&FailsafeOutput::Land));
    }

    #[test]
    fn a_low_battery_lands_once() {
        let mut f = Failsafes::new(settings());
        f.battery(50.0);
        assert!(outputs(&mut f).is_empty());
        f.battery(19.0);
        f.battery(18.0);
        let out = outputs(&mut f);
        assert_eq!(out.len(), 2, "{out:?}");
        assert_eq!(out[1], FailsafeOutput::Land);
    }
}
