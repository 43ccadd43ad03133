//! The mission state machine of the paper's Fig. "Overall logic": Mission State, Deployment
//! State, Placed State, and the end-of-mission choices.
//!
//! Pure and time-driven: inputs are method calls that carry the mission time in seconds
//! (`handle_ranges`, `handle_plan`, `handle_drop_ack`), outputs are pulled with
//! [`Mission::poll_output`]. The simulator drives it now; the daemon drives the same code.
//!
//! - **Mission**: fly the path point by point. At every path point q_i reached, store it and
//!   ask whether the planner is needed (cheap); if so, hold at q_i and request a plan.
//! - **Deployment**: fly the plan's leg from its junction to each drop site in turn and command
//!   a drop there (at the drone's estimated position). A failed drop is retried once; a second
//!   failure marks the anchor lost, abandons the rest of the plan, and the drone returns to the
//!   junction, where the planner is asked again with the anchors left.
//! - **Placed**: fly back to the junction, then either the next leg or the path.
//! - At the last path point: land (and become an anchor), return to the start along the path,
//!   or continue with a new path.
//!
//! Every dropped anchor's offset is estimated from later positions while the drone flies on
//! (observations need positions spread around it, which hovering cannot give); planning does
//! not wait for it, since the planner's margin covers uncorrected offsets.

pub mod scenario;
pub mod setup;

use crate::addr::ShortAddr;
use crate::math::geometry::{Polyline, Vec2, arc_length};
use crate::math::ranging::project_slant_range;
use crate::nav::anchors::{AnchorMap, OffsetSettings, OffsetUpdate};
use crate::nav::binding::{self, Binder, Binding, BindingSettings};
use crate::nav::fusion::{FusedFix, FusionError, FusionSettings, RangeSample, fuse};
use crate::nav::joint::{AnchorInfo, JointEstimator, JointRange, JointSettings};
use crate::planner::{self, Leg, Limits, PlanOutcome, PlanRequest, PlannerKind};
use nalgebra::Matrix2;
use serde::Serialize;
use std::collections::VecDeque;
use std::sync::Arc;

/// What to do at the end of the path.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "action", rename_all = "snake_case")]
pub enum EndAction {
    /// Land and become part of the infrastructure.
    Land,
    /// Fly back along the path to its start, then land.
    ReturnToStart,
    /// Go on with a new path (map frame), then land at its end.
    Continue { path: Vec<[f64; 2]> },
}

/// Static configuration of a mission.
#[derive(Debug, Clone)]
pub struct MissionConfig {
    /// Path vertices S_p (map frame); resampled at `path_spacing_m`.
    pub waypoints: Vec<Vec2>,
    /// Path point spacing, metres.
    pub path_spacing_m: f64,
    /// PDoP limits.
    pub limits: Limits,
    /// Planner and its settings.
    pub planner: PlannerKind,
    /// Short addresses of the anchors carried, in drop order (provisional labels when
    /// `learn_ids`).
    pub spare_ids: Vec<u16>,
    /// The spares' addresses are not known: each is learned after its release.
    pub learn_ids: bool,
    /// Bind every release to the id the tag hears from it ([`crate::nav::binding`]), and hold
    /// at the drop site until it is heard (or its window closes). `None`: the ids are taken
    /// as given and never checked (the kinematic simulator: the paper's model).
    pub binding: Option<BindingSettings>,
    /// A target counts as reached within this distance of the estimate, metres.
    pub acceptance_radius_m: f64,
    /// Offset estimation of dropped anchors.
    pub offset: OffsetSettings,
    /// Joint estimation of the dropped anchors from every range ([`crate::nav::joint`]);
    /// when set, it replaces the offset estimation (`offset`) for every dropped anchor.
    pub joint: Option<JointSettings>,
    /// Fusion of ranges into positions.
    pub fusion: FusionSettings,
    /// End-of-path action.
    pub end_action: EndAction,
    /// Seed of the planner calls (each call gets seed + call number).
    pub seed: u64,
    /// Drop retries before an anchor is declared lost.
    pub drop_retries: u32,
    /// Consecutive fixes within the acceptance radius of a drop site, all within
    /// [`DROP_SETTLE_SPREAD_M`] of their mean, before the anchor is released at that mean
    /// (the vehicle hovers rather than passes). 1: at the first fix in the radius, as the
    /// paper's experiments do.
    pub drop_settle_fixes: usize,
}

/// A joint estimate moves an anchor of the map when it is this far from the map's position,
/// metres ([`Mission`]'s joint step).
pub const JOINT_APPLY_M: f64 = 0.005;

/// ... or when its covariance's trace differs from the map's by this fraction.
pub const JOINT_APPLY_TRACE: f64 = 0.2;

/// Largest distance of a settling fix from the settling fixes' mean, metres. It must admit
/// the fixes' noise (a few centimetres), so over five fixes at 10 Hz it admits up to 0.5 m/s;
/// a vehicle told to hold the site is slower by then (about 0.1 m/s at the release in SITL,
/// against 0.3 to 1.1 m/s when dropping at the first fix in the radius).
pub const DROP_SETTLE_SPREAD_M: f64 = 0.1;

/// The states of Fig. "Overall logic", plus the end states.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Following the exploration path.
    Mission,
    /// Holding at q_i while the planner runs.
    Planning,
    /// Flying to drop sites and dropping.
    Deployment,
    /// Flying back from the last drop to the junction.
    Placed,
    /// End action: flying back along the path.
    Returning,
    /// Done (landed or landing).
    Finished,
    /// Stopped: no feasible plan, or out of anchors.
    Failed,
}

/// The states in the order of their telemetry codes (NAMED_VALUE_FLOAT `STATE`).
const STATE_CODES: [State; 7] = [
    State::Mission,
    State::Planning,
    State::Deployment,
    State::Placed,
    State::Returning,
    State::Finished,
    State::Failed,
];

impl State {
    /// The telemetry code the daemon sends as NAMED_VALUE_FLOAT `STATE` (README "Flying it"):
    /// 0 mission, 1 planning, 2 deployment, 3 placed, 4 returning, 5 finished, 6 failed.
    pub fn code(&self) -> u8 {
        STATE_CODES
            .iter()
            .position(|s| s == self)
            .expect("every state has a code") as u8
    }

    /// The state a telemetry value names (the value is a float on the wire).
    pub fn from_code(v: f32) -> Option<State> {
        (v >= 0.0 && v.fract() == 0.0)
            .then(|| STATE_CODES.get(v as usize).copied())
            .flatten()
    }

    /// The state's name as the record writes it (`mission`, `planning`, ...).
    pub fn name(&self) -> &'static str {
        match self {
            State::Mission => "mission",
            State::Planning => "planning",
            State::Deployment => "deployment",
            State::Placed => "placed",
            State::Returning => "returning",
            State::Finished => "finished",
            State::Failed => "failed",
        }
    }
}

/// Something worth logging or reporting.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    StateChanged {
        t: f64,
        from: State,
        to: State,
        reason: String,
    },
    PlanRequested {
        t: f64,
        index: usize,
        seed: u64,
    },
    PlanReady {
        t: f64,
        index: usize,
        anchors: usize,
        kind: String,
        predicted_max_pdop: f64,
        horizon_end: usize,
    },
    /// A release the autopilot confirmed. `provisional`: the spares' addresses are learned,
    /// `id` is only the release's label until [`Event::AnchorBound`] names its address.
    Dropped {
        t: f64,
        id: ShortAddr,
        estimate: [f64; 2],
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        provisional: bool,
    },
    /// Drop number `drop` (from 1) answers to `id`; it joins the map at `estimate`.
    AnchorBound {
        t: f64,
        drop: usize,
        id: ShortAddr,
        estimate: [f64; 2],
    },
    /// Drop number `drop`, listed as `listed`, answers to `id` instead: renamed in the map.
    AnchorRebound {
        t: f64,
        drop: usize,
        listed: ShortAddr,
        id: ShortAddr,
    },
    /// Several new ids agreed with drop number `drop`: none was bound.
    BindingAmbiguous {
        t: f64,
        drop: usize,
        ids: Vec<ShortAddr>,
    },
    /// No id was bound to drop number `drop` within the window (`listed`: its listed id
    /// was never heard; the anchor stays in the map under it).
    AnchorNotHeard {
        t: f64,
        drop: usize,
        listed: Option<ShortAddr>,
    },
    /// A short address not in the map, heard outside any drop's window: ignored.
    UnknownAnchor {
        t: f64,
        id: ShortAddr,
    },
    DropRetry {
        t: f64,
        id: ShortAddr,
    },
    DropLost {
        t: f64,
        id: ShortAddr,
    },
    OffsetCorrected {
        t: f64,
        id: ShortAddr,
        delta: [f64; 2],
        iterations: u32,
    },
    OffsetRejected {
        t: f64,
        id: ShortAddr,
        reason: String,
        final_: bool,
    },
    Infeasible {
        t: f64,
        index: usize,
        reason: String,
    },
    /// Before take-off, the mission was flown noise-free with each planner of `runs`
    /// ([`crate::sim::rehearsal`]); `flown` is the one this mission flies, `ms` what the
    /// rehearsal took. A run's `anchors` is what it dropped, with spares enough for any need.
    Rehearsed {
        t: f64,
        flown: String,
        runs: Vec<RehearsalRun>,
        ms: f64,
    },
    /// The spares will not last to the end of the path even at the best gain per anchor so
    /// far ([`predicted_need`]): `needed` anchors at least, `carried` at take-off, `left`
    /// after this plan.
    BudgetShortfall {
        t: f64,
        index: usize,
        needed: usize,
        carried: usize,
        left: usize,
    },
    Finished {
        t: f64,
        action: String,
    },
}

/// One planner's noise-free flight of the whole mission before take-off.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct RehearsalRun {
    pub planner: String,
    pub anchors: usize,
    pub completed: bool,
    /// Per plan of the run: the path point it verified to, counted over the legs flown (a
    /// continued path's points after the first path's), and the anchors dropped by then.
    #[serde(default)]
    pub profile: Vec<(usize, usize)>,
}

impl RehearsalRun {
    /// The anchors the run still dropped after it had verified the path to `horizon_end`.
    pub fn remaining_after(&self, horizon_end: usize) -> usize {
        let by_then = self
            .profile
            .iter()
            .find(|(h, _)| *h >= horizon_end)
            .map_or(self.anchors, |(_, n)| *n);
        self.anchors.saturating_sub(by_then)
    }
}

impl Event {
    /// When it happened, mission seconds.
    pub fn t(&self) -> f64 {
        match self {
            Event::StateChanged { t, .. }
            | Event::PlanRequested { t, .. }
            | Event::PlanReady { t, .. }
            | Event::Dropped { t, .. }
            | Event::AnchorBound { t, .. }
            | Event::AnchorRebound { t, .. }
            | Event::BindingAmbiguous { t, .. }
            | Event::AnchorNotHeard { t, .. }
            | Event::UnknownAnchor { t, .. }
            | Event::DropRetry { t, .. }
            | Event::DropLost { t, .. }
            | Event::OffsetCorrected { t, .. }
            | Event::OffsetRejected { t, .. }
            | Event::Infeasible { t, .. }
            | Event::BudgetShortfall { t, .. }
            | Event::Rehearsed { t, .. }
            | Event::Finished { t, .. } => *t,
        }
    }
}

/// Mission progress, as persisted by the daemon.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct Progress {
    /// The path points q_i in use (the continued path after a `continue` end action); shared
    /// with the mission, so that a snapshot taken after every datagram copies no path.
    pub path: Arc<[[f64; 2]]>,
    /// Index of the last path point reached.
    pub last_reached: usize,
    /// Short addresses of the anchors still carried, in drop order.
    pub spares: Vec<u16>,
    /// State at the time.
    pub state: State,
    /// The continue end action was taken.
    pub continued: bool,
    /// Why the mission failed, if it did.
    pub failure: Option<String>,
    /// Released anchors whose address was not settled yet.
    #[serde(default)]
    pub unsettled: Vec<binding::PendingDrop>,
}

/// What the mission wants done.
#[derive(Debug, Clone)]
pub enum Output {
    /// Fly to this point (map frame) and hold there.
    Setpoint(Vec2),
    /// Run this planning request and hand the outcome to [`Mission::handle_plan`].
    Plan(Box<PlanRequest>),
    /// Release anchor `id` now; answer with [`Mission::handle_drop_ack`].
    Drop { id: u16, estimate: Vec2 },
    /// Land here.
    Land,
    /// A log event.
    Event(Event),
}

#[derive(Debug, Clone)]
struct ActiveLeg {
    junction: usize,
    sites: Vec<Vec2>,
    k: usize,
}

#[derive(Debug, Clone)]
struct PendingDrop {
    id: u16,
    estimate: Vec2,
    covariance: Matrix2<f64>,
    /// Every settling fix ranged surveyed anchors only ([`Dropped::independent`]).
    independent: bool,
    tries: u32,
}

/// The release position and covariance once the last `n` fixes at a drop site have settled:
/// `n` of them, all within [`DROP_SETTLE_SPREAD_M`] of their mean. The covariance is the
/// fixes' mean, not divided by `n`: their errors share the anchor map's and are far from
/// independent.
fn settled(fixes: &[SettlingFix], n: usize) -> Option<(Vec2, Matrix2<f64>, bool)> {
    if fixes.len() != n || n == 0 {
        return None;
    }
    let k = n as f64;
    let mean = fixes.iter().map(|s| s.0).sum::<Vec2>() / k;
    fixes
        .iter()
        .all(|s| (s.0 - mean).norm() <= DROP_SETTLE_SPREAD_M)
        .then(|| {
            (
                mean,
                fixes.iter().map(|s| s.1).sum::<Matrix2<f64>>() / k,
                fixes.iter().all(|s| s.2),
            )
        })
}

/// A fix at a drop site: position, covariance, and whether it ranged surveyed anchors only.
type SettlingFix = (Vec2, Matrix2<f64>, bool);

fn points_of(path: &[Vec2]) -> Arc<[[f64; 2]]> {
    path.iter().map(|p| [p.x, p.y]).collect()
}

/// The mission state machine.
#[derive(Debug)]
pub struct Mission {
    cfg: MissionConfig,
    path: Arc<[Vec2]>,
    /// `path` as [`Progress`] holds it (kept with it by [`Mission::set_path`]).
    path_points: Arc<[[f64; 2]]>,
    map: AnchorMap,
    state: State,
    next: usize,
    last_reached: usize,
    legs: VecDeque<Leg>,
    leg: Option<ActiveLeg>,
    drop: Option<PendingDrop>,
    /// Fixes within the acceptance radius of the current drop site (position, covariance).
    settling: Vec<SettlingFix>,
    /// Per drop number (from 1), whether its estimate came from surveyed anchors only.
    drops_independent: Vec<bool>,
    spares: VecDeque<u16>,
    pattern_start: usize,
    verified_until: Option<usize>,
    plan_calls: u64,
    fix: Option<FusedFix>,
    /// When `fix` was accepted.
    fix_t: Option<f64>,
    /// The accepted fix before the last (time, position), for the velocity they give.
    fix_before: Option<(f64, Vec2)>,
    target: Option<Vec2>,
    route: Vec<Vec2>,
    outputs: VecDeque<Output>,
    now: f64,
    continued: bool,
    /// Path points of the legs flown before this path (the first path's, once continued): the
    /// rehearsal's profile counts over the legs.
    leg_offset: usize,
    failure: Option<String>,
    /// A budget shortfall was predicted (it is said once).
    shortfall_told: bool,
    /// The rehearsal of the planner flown, if one was made ([`Mission::rehearsed`]).
    rehearsal: Option<RehearsalRun>,
    /// The most verified path a plan has gained per anchor, metres ([`predicted_need`]),
    /// and the furthest horizon a plan has verified (kept when `verified_until` is reset).
    best_gain_m: f64,
    furthest_horizon: Option<usize>,
    /// The address binder (`cfg.binding`).
    binder: Option<Binder>,
    /// The drop (its number) the vehicle holds at until its address is settled.
    awaiting: Option<usize>,
    /// The joint estimator of the dropped anchors (`cfg.joint`).
    joint: Option<JointEstimator>,
    /// The vehicle's velocity in the map frame, for the joint estimator ([`Mission::set_velocity`]).
    velocity: Option<Vec2>,
    /// The measured ranges of the last epoch it was fed (id, range bits).
    joint_last: Vec<(u16, u64)>,
}

/// The anchors a mission will need, predicted at a plan that verifies the path to
/// `horizon_end` with `used` anchors dropped by then (this plan's included): the rest of the
/// path at `best_gain_m`, the most verified path a plan has gained per anchor so far. It is a
/// lower bound while no later anchor gains more than the best one so far. The first drops,
/// which build a baseline off the surveyed anchors, gain less than the later ones, so early
/// in a flight it still overstates (the 300 m tunnel under the nearest 4: 38 at the first
/// plan, 28 needed), but far less than the rate so far, anchors per metre verified, which
/// counts those drops at their rate over the whole path (50 to 69 at the second to fourth
/// plans, and a warning on every tunnel flight with its 40 spares). `None` before any plan
/// has gained path.
pub fn predicted_need(
    path: &[Vec2],
    horizon_end: usize,
    used: usize,
    best_gain_m: f64,
) -> Option<usize> {
    let last = path.len().checked_sub(1)?;
    if best_gain_m <= 0.0 {
        return None;
    }
    let rest = arc_length(&path[horizon_end.min(last)..]);
    Some(used + (rest / best_gain_m - 1e-9).max(0.0).ceil() as usize)
}

impl Mission {
    /// A mission over `cfg.waypoints` with the surveyed anchors in `map`.
    pub fn new(cfg: MissionConfig, map: AnchorMap) -> Self {
        let path = resample(&cfg.waypoints, cfg.path_spacing_m);
        let spares = cfg.spare_ids.iter().copied().collect();
        let mut m = Self {
            path_points: points_of(&path),
            path,
            map,
            state: State::Mission,
            next: 0,
            last_reached: 0,
            legs: VecDeque::new(),
            leg: None,
            drop: None,
            settling: Vec::new(),
            drops_independent: Vec::new(),
            spares,
            pattern_start: 0,
            verified_until: None,
            plan_calls: 0,
            fix: None,
            fix_t: None,
            fix_before: None,
            target: None,
            route: Vec::new(),
            outputs: VecDeque::new(),
            now: 0.0,
            continued: false,
            leg_offset: 0,
            failure: None,
            shortfall_told: false,
            best_gain_m: 0.0,
            furthest_horizon: None,
            rehearsal: None,
            binder: cfg.binding.map(|b| Binder::new(b, Vec::new())),
            awaiting: None,
            joint: cfg.joint.map(JointEstimator::new),
            velocity: None,
            joint_last: Vec::new(),
            cfg,
        };
        let first = m.path[0];
        m.set_target(first);
        m
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The anchor map (surveyed and dropped).
    pub fn map(&self) -> &AnchorMap {
        &self.map
    }

    /// The path points q_i.
    pub fn path(&self) -> &Arc<[Vec2]> {
        &self.path
    }

    /// The last fix.
    pub fn fix(&self) -> Option<&FusedFix> {
        self.fix.as_ref()
    }

    /// The point the drone should be flying to or holding at.
    pub fn target(&self) -> Option<Vec2> {
        self.target
    }

    /// Index of the last path point reached (the stored q_i).
    pub fn last_reached(&self) -> usize {
        self.last_reached
    }

    /// The PDoP limits of the mission.
    pub fn limits(&self) -> Limits {
        self.cfg.limits
    }

    /// Add a surveyed anchor to the map (the landed drone's own DWM1001 as an anchor).
    pub fn add_surveyed(&mut self, id: u16, p: Vec2, z: f64) {
        self.map.add_surveyed(id, p, z);
    }

    /// Anchors still carried.
    pub fn spares_left(&self) -> usize {
        self.spares.len()
    }

    /// Why the mission failed, if it did.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// Take the next output.
    pub fn poll_output(&mut self) -> Option<Output> {
        self.outputs.pop_front()
    }

    fn event(&mut self, e: Event) {
        self.outputs.push_back(Output::Event(e));
    }

    fn set_state(&mut self, to: State, reason: impl Into<String>) {
        if to != self.state {
            let from = self.state;
            self.state = to;
            let t = self.now;
            self.event(Event::StateChanged {
                t,
                from,
                to,
                reason: reason.into(),
            });
        }
    }

    fn set_target(&mut self, p: Vec2) {
        if self.target != Some(p) {
            self.target = Some(p);
            self.outputs.push_back(Output::Setpoint(p));
        }
    }

    fn reached(&self, p: Vec2) -> bool {
        self.fix
            .as_ref()
            .is_some_and(|f| (f.fix.position - p).norm() <= self.cfg.acceptance_radius_m)
    }

    /// One epoch of DWM1001 ranges with the tag's height above the anchors' plane: fuse, feed
    /// the offset estimation of dropped anchors, and step the state machine.
    pub fn handle_ranges(
        &mut self,
        now: f64,
        ranges: &[RangeSample],
        altitude_m: f64,
    ) -> Result<(), FusionError> {
        self.observe_ranges(now, ranges, altitude_m)?;
        self.step();
        Ok(())
    }

    /// Like [`Mission::handle_ranges`] but without stepping the state machine: fuse and feed
    /// the offset estimation only. The daemon uses it while the vehicle is not under its
    /// control (on the ground, paused, in a failsafe hold), so no path point counts as reached.
    pub fn observe_ranges(
        &mut self,
        now: f64,
        ranges: &[RangeSample],
        altitude_m: f64,
    ) -> Result<(), FusionError> {
        self.now = now;
        let prior = self.fix.as_ref().map(|f| f.fix.position);
        self.observe_bindings(ranges, altitude_m, prior);
        let fused = fuse(&self.map, ranges, altitude_m, prior, None, &self.cfg.fusion)?;
        if let (Some(p), Some(t0)) = (prior, self.fix_t) {
            // The velocity of the last two accepted fixes, when they are recent and close in
            // time (0.5 s): where the vehicle should be now.
            let predicted = self
                .fix_before
                .filter(|(t, _)| t0 - t > 0.02 && t0 - t <= 0.5 && now - t0 <= 0.5)
                .map(|(t, q)| p + (p - q) * ((now - t0) / (t0 - t)));
            crate::nav::fusion::plausible_step(
                &self.cfg.fusion,
                p,
                fused.fix.position,
                now - t0,
                fused.used.len() + fused.rejected.len(),
                fused.pdop,
                predicted,
            )?;
        }
        if self.joint.is_some() {
            self.observe_joint(&fused, ranges);
        } else {
            self.observe_offsets(ranges, altitude_m, fused.fix.position);
        }
        self.fix_before = prior.zip(self.fix_t).map(|(p, t)| (t, p));
        self.fix = Some(fused);
        self.fix_t = Some(now);
        Ok(())
    }

    /// Mission progress for persistence: enough to continue after a restart.
    pub fn progress(&self) -> Progress {
        Progress {
            path: self.path_points.clone(),
            last_reached: self.last_reached,
            spares: self.spares.iter().copied().collect(),
            state: self.state,
            continued: self.continued,
            failure: self.failure.clone(),
            unsettled: self
                .binder
                .as_ref()
                .map(Binder::persisted)
                .unwrap_or_default(),
        }
    }

    fn set_path(&mut self, path: Arc<[Vec2]>) {
        self.path_points = points_of(&path);
        self.path = path;
    }

    /// A mission resumed from persisted progress, with `map` holding the surveyed and every
    /// dropped anchor. Pending legs are not restored: the drone returns to the stored path
    /// point q_i and the planner is asked again there with the anchors left.
    pub fn restore(cfg: MissionConfig, map: AnchorMap, p: &Progress) -> Self {
        let mut m = Self::new(cfg, map);
        if p.path.len() >= 2 {
            m.set_path(p.path.iter().map(|q| Vec2::new(q[0], q[1])).collect());
        }
        m.last_reached = p.last_reached.min(m.path.len() - 1);
        m.next = m.last_reached;
        m.spares = p.spares.iter().copied().collect();
        m.continued = p.continued;
        m.state = match p.state {
            State::Finished | State::Failed => p.state,
            _ => State::Mission,
        };
        m.failure = p.failure.clone();
        if let Some(b) = m.cfg.binding {
            m.binder = Some(Binder::new(b, p.unsettled.clone()));
        }
        m.outputs.clear();
        m.target = None;
        let q = m.path[m.last_reached];
        m.set_target(q);
        m
    }

    /// The vehicle's velocity (map frame, m/s) for the next epochs, from its autopilot; used by
    /// the joint estimator when `ranging.joint.autopilot_velocity` is on. `None`: not known.
    pub fn set_velocity(&mut self, v: Option<Vec2>) {
        self.velocity = v;
    }

    /// The velocity [`Mission::set_velocity`] last gave (map frame, m/s).
    pub fn velocity(&self) -> Option<Vec2> {
        self.velocity
    }

    /// Feed the joint estimator the ranges an accepted fix used, and take its estimates into
    /// the map where they moved (at least [`JOINT_APPLY_M`], or the covariance's trace by
    /// [`JOINT_APPLY_TRACE`]) or froze: the map, and with it the persisted state and the
    /// flight record, changes when the estimate does, not at every epoch.
    fn observe_joint(&mut self, fused: &FusedFix, raw: &[RangeSample]) {
        let Some(joint) = self.joint.as_mut() else {
            return;
        };
        // The same measurement twice (a `dwm_loc_get` polled before the module measured
        // again answers the last one) is one measurement: fed twice, the estimator would
        // count its noise as information.
        let key: Vec<(u16, u64)> = raw.iter().map(|r| (r.id, r.range_m.to_bits())).collect();
        if self.joint_last == key {
            return;
        }
        self.joint_last = key;
        let map = &self.map;
        let ranges: Vec<JointRange> = fused
            .ranges
            .iter()
            .map(|u| JointRange {
                id: map.anchors()[u.index].id,
                range_m: u.range_m,
                sigma_m: u.sigma_m,
            })
            .collect();
        let velocity = self
            .velocity
            .filter(|_| joint.settings().autopilot_velocity);
        let update = joint.update(self.now, fused.fix.position, velocity, &ranges, |id| {
            let a = &map.anchors()[map.index_of(id)?];
            Some(match &a.dropped {
                None => AnchorInfo::Surveyed(a.position),
                Some(d) => AnchorInfo::Dropped {
                    position: a.position,
                    covariance: d.position_covariance(),
                    // The joint estimate handed back, or a drop fixed from surveyed anchors.
                    independent: d.map_covariance.is_some() || (d.independent && !d.ambiguous),
                },
            })
        });
        let frozen = update.frozen.iter().map(|e| (e, true));
        for (e, froze) in update.active.iter().map(|e| (e, false)).chain(frozen) {
            let Some(k) = self.map.index_of(e.id) else {
                continue;
            };
            let a = &self.map.anchors()[k];
            let Some(d) = a.dropped.as_ref() else {
                continue;
            };
            let moved = (e.position - a.position).norm() >= JOINT_APPLY_M;
            let trace = d.position_covariance().trace();
            let sharper = (e.covariance.trace() - trace).abs() > JOINT_APPLY_TRACE * trace;
            if froze || moved || sharper || d.map_covariance.is_none() {
                self.map.set_joint_estimate(e.id, e.position, e.covariance);
            }
        }
    }

    /// Offset observations: for each uncorrected dropped anchor heard, a fix without it and
    /// the horizontal range to it.
    fn observe_offsets(&mut self, ranges: &[RangeSample], altitude_m: f64, prior: Vec2) {
        // Off by default for bound anchors (3-anchor fixes of a 4-anchor tag are no better than
        // their drop estimate); always on for the ids of an ambiguous release, which sit at the
        // drop estimate though one of them fell elsewhere (0.8 m in the SITL fault), and whose
        // error otherwise passes into every drop placed after them.
        let any_ambiguous = self
            .map
            .anchors()
            .iter()
            .any(|a| a.dropped.as_ref().is_some_and(|d| d.ambiguous));
        if !self.cfg.offset.enabled && !any_ambiguous {
            return;
        }
        let candidates: Vec<(usize, f64)> = ranges
            .iter()
            .filter_map(|r| {
                let k = self.map.index_of(r.id)?;
                let a = &self.map.anchors()[k];
                let ambiguous = a.dropped.as_ref().is_some_and(|d| d.ambiguous);
                if !a.uncorrected() || !(self.cfg.offset.enabled || ambiguous) {
                    return None;
                }
                let cal = a.calibration.unwrap_or(self.cfg.fusion.calibration);
                let h = project_slant_range(
                    cal.correct(r.range_m),
                    altitude_m - a.z,
                    cal.corrected_sigma(),
                    self.cfg.fusion.height_tolerance_m,
                )
                .ok()?;
                Some((k, h.range_m))
            })
            .collect();
        for (k, range) in candidates {
            let Ok(f) = fuse(
                &self.map,
                ranges,
                altitude_m,
                Some(prior),
                Some(k),
                &self.cfg.fusion,
            ) else {
                continue;
            };
            if f.pdop > self.cfg.limits.pdop_max {
                continue;
            }
            let t = self.now;
            match self
                .map
                .observe_offset(k, f.fix.position, range, &self.cfg.offset)
            {
                OffsetUpdate::Pending => {}
                OffsetUpdate::Corrected {
                    id,
                    delta,
                    iterations,
                } => self.event(Event::OffsetCorrected {
                    t,
                    id: ShortAddr(id),
                    delta: [delta.x, delta.y],
                    iterations,
                }),
                OffsetUpdate::Rejected { id, reason, final_ } => {
                    self.event(Event::OffsetRejected {
                        t,
                        id: ShortAddr(id),
                        reason,
                        final_,
                    })
                }
            }
        }
    }

    fn step(&mut self) {
        match self.state {
            State::Mission => {
                let q = self.path[self.next];
                if self.reached(q) {
                    self.at_path_point(self.next);
                }
            }
            State::Deployment => {
                if let Some(n) = self.awaiting {
                    if self.binder.as_ref().is_some_and(|b| b.is_pending(n)) {
                        return;
                    }
                    self.awaiting = None;
                    self.leave_site();
                    return;
                }
                let Some(leg) = self.leg.as_ref() else { return };
                let site = leg.sites[leg.k];
                if self.drop.is_some() {
                    return;
                }
                if !self.reached(site) {
                    self.settling.clear();
                    return;
                }
                let fused = self.fix.as_ref().expect("reached() needs a fix");
                let surveyed = fused.used.iter().all(|&k| {
                    self.map
                        .anchors()
                        .get(k)
                        .is_some_and(|a| a.dropped.is_none())
                });
                let f = &fused.fix;
                self.settling.push((f.position, f.covariance, surveyed));
                let n = self.cfg.drop_settle_fixes.max(1);
                if self.settling.len() > n {
                    self.settling.remove(0);
                }
                if let Some((mean, cov, independent)) = settled(&self.settling, n) {
                    self.settling.clear();
                    self.command_drop(mean, cov, independent);
                }
            }
            State::Placed => {
                let Some(leg) = self.leg.as_ref() else { return };
                let j = leg.junction;
                if self.reached(self.path[j]) {
                    self.leg = None;
                    self.set_state(State::Mission, "back on the path");
                    self.at_path_point(j);
                }
            }
            State::Returning => {
                if let Some(p) = self.route.last().copied() {
                    if self.reached(p) {
                        self.route.pop();
                        match self.route.last().copied() {
                            Some(n) => self.set_target(n),
                            None => self.finish("return_to_start"),
                        }
                    }
                }
            }
            State::Planning | State::Finished | State::Failed => {}
        }
    }

    fn request(&self, index: usize) -> PlanRequest {
        PlanRequest {
            anchors: self.map.positions(),
            path: self.path.clone(),
            index,
            budget: self.spares.len(),
            limits: self.cfg.limits,
            seed: self.cfg.seed.wrapping_add(self.plan_calls),
            planner: self.cfg.planner.clone(),
            pattern_start: self.pattern_start,
            verified_until: self.verified_until,
        }
    }

    fn at_path_point(&mut self, i: usize) {
        self.last_reached = i;
        if self.legs.front().is_some_and(|l| l.junction == i) {
            self.start_leg();
            return;
        }
        if !self.legs.is_empty() {
            self.advance(i);
            return;
        }
        if i + 1 >= self.path.len() {
            self.end_of_path();
            return;
        }
        let req = self.request(i);
        if planner::needs_plan(&req) {
            self.plan_calls += 1;
            let t = self.now;
            self.event(Event::PlanRequested {
                t,
                index: i,
                seed: req.seed,
            });
            self.set_state(
                State::Planning,
                format!("limit predicted within the horizon of q_{i}"),
            );
            let hold = self.path[i];
            self.set_target(hold);
            self.outputs.push_back(Output::Plan(Box::new(req)));
        } else {
            self.advance(i);
        }
    }

    fn advance(&mut self, i: usize) {
        self.next = (i + 1).min(self.path.len() - 1);
        let q = self.path[self.next];
        self.set_target(q);
    }

    fn start_leg(&mut self) {
        let leg = self.legs.pop_front().expect("checked by caller");
        let first = leg.sites[0];
        self.leg = Some(ActiveLeg {
            junction: leg.junction,
            sites: leg.sites,
            k: 0,
        });
        self.set_state(
            State::Deployment,
            format!("detour from q_{}", self.last_reached),
        );
        self.set_target(first);
    }

    fn command_drop(&mut self, estimate: Vec2, covariance: Matrix2<f64>, independent: bool) {
        let Some(id) = self.spares.front().copied() else {
            self.fail("no anchor left to drop");
            return;
        };
        self.drop = Some(PendingDrop {
            id,
            estimate,
            covariance,
            independent,
            tries: 1,
        });
        self.outputs.push_back(Output::Drop { id, estimate });
    }

    /// The outcome of a planning request.
    pub fn handle_plan(&mut self, now: f64, outcome: PlanOutcome) {
        self.now = now;
        if self.state != State::Planning {
            return;
        }
        let i = self.last_reached;
        match outcome {
            PlanOutcome::NotNeeded => {
                self.set_state(State::Mission, "planner: horizon within limits");
                self.advance(i);
            }
            PlanOutcome::Deferred { reason, .. } => {
                self.set_state(State::Mission, format!("planner: {reason}"));
                self.advance(i);
            }
            PlanOutcome::Plan(p) => {
                let kind = format!("{:?}", p.manoeuvre.kind);
                self.event(Event::PlanReady {
                    t: now,
                    index: i,
                    anchors: p.manoeuvre.anchor_count(),
                    kind,
                    predicted_max_pdop: p.predicted_max_pdop,
                    horizon_end: p.horizon_end,
                });
                if matches!(self.cfg.planner, PlannerKind::Trivial { .. }) {
                    self.pattern_start = self.map.len();
                }
                self.check_budget(now, i, &p);
                self.verified_until = Some(p.horizon_end.max(self.verified_until.unwrap_or(0)));
                self.legs = p
                    .manoeuvre
                    .legs
                    .into_iter()
                    .filter(|l| !l.sites.is_empty())
                    .collect();
                self.set_state(State::Mission, "plan ready");
                if self.legs.front().is_some_and(|l| l.junction <= i) {
                    if let Some(l) = self.legs.front_mut() {
                        l.junction = i;
                    }
                    self.start_leg();
                } else {
                    self.advance(i);
                }
            }
            PlanOutcome::Infeasible { reason, .. } => {
                self.event(Event::Infeasible {
                    t: now,
                    index: i,
                    reason: reason.clone(),
                });
                self.fail(&reason);
            }
        }
    }

    /// The rehearsal before take-off chose this mission's planner: said, and if the planner
    /// flown needed more anchors than are carried, the shortfall is told now, before the
    /// first plan.
    pub fn rehearsed(&mut self, flown: &str, runs: Vec<RehearsalRun>, ms: f64) {
        self.take_rehearsal(flown, runs, ms, true);
        let carried = self.cfg.spare_ids.len();
        let need = self
            .rehearsal
            .as_ref()
            .filter(|r| r.completed)
            .map(|r| r.anchors);
        if let Some(needed) = need.filter(|&n| n > carried) {
            self.tell_shortfall(self.now, self.next, needed, self.spares.len());
        }
    }

    /// The rehearsal made when a daemon restarted mid-flight ([`Mission::restore`]): said, and
    /// kept for the forecast if this mission still flies the path the rehearsal flew (the
    /// waypoints', not a continued path), so the plans after a restart compare with what it
    /// still dropped past their horizon as before it. No shortfall is told here: the vehicle
    /// is not before take-off, and the next plan's check tells one.
    pub fn rehearsed_on_resume(&mut self, flown: &str, runs: Vec<RehearsalRun>, ms: f64) {
        let rehearsed_path = resample(&self.cfg.waypoints, self.cfg.path_spacing_m);
        let same = !self.continued && *rehearsed_path == *self.path;
        self.take_rehearsal(flown, runs, ms, same);
    }

    fn take_rehearsal(&mut self, flown: &str, runs: Vec<RehearsalRun>, ms: f64, keep: bool) {
        self.rehearsal = keep
            .then(|| runs.iter().find(|r| r.planner == flown).cloned())
            .flatten();
        self.event(Event::Rehearsed {
            t: self.now,
            flown: flown.to_string(),
            runs,
            ms,
        });
    }

    /// The rehearsal of the planner flown that the budget forecast uses, if any.
    pub fn rehearsal(&self) -> Option<&RehearsalRun> {
        self.rehearsal.as_ref()
    }

    /// The spares will not last: said once.
    fn tell_shortfall(&mut self, t: f64, index: usize, needed: usize, left: usize) {
        if self.shortfall_told {
            return;
        }
        self.shortfall_told = true;
        self.event(Event::BudgetShortfall {
            t,
            index,
            needed,
            carried: self.cfg.spare_ids.len(),
            left,
        });
    }

    /// Say once when the spares are predicted not to last ([`predicted_need`]).
    fn check_budget(&mut self, now: f64, index: usize, p: &planner::Plan) {
        let planned = p.manoeuvre.anchor_count();
        let end = p.horizon_end.min(self.path.len().saturating_sub(1));
        if planned > 0 {
            // Gained from the furthest point verified before (from where the first plan is
            // asked, which the surveyed anchors cover); a replan of path already verified
            // (after a lost anchor) gains nothing.
            let from = self.furthest_horizon.unwrap_or(index).min(end);
            let gained = arc_length(&self.path[from..=end]);
            self.best_gain_m = self.best_gain_m.max(gained / planned as f64);
        }
        self.furthest_horizon = Some(end.max(self.furthest_horizon.unwrap_or(0)));
        if self.shortfall_told {
            return;
        }
        let carried = self.cfg.spare_ids.len();
        let used = carried - self.spares.len() + planned;
        let left = self.spares.len().saturating_sub(planned);
        // With a rehearsal, what it still dropped past this horizon; without, the bound.
        let needed = match self.rehearsal.as_ref().filter(|r| r.completed) {
            // A plan that stops short of the end needs one more, whatever the rehearsal did.
            Some(r) => {
                let more = usize::from(end + 1 < self.path.len());
                Some(used + r.remaining_after(self.leg_offset + end).max(more))
            }
            None => predicted_need(&self.path, p.horizon_end, used, self.best_gain_m),
        };
        if let Some(needed) = needed.filter(|&n| n > carried) {
            self.tell_shortfall(now, index, needed, left);
        }
    }

    /// The autopilot's answer to a drop command.
    pub fn handle_drop_ack(&mut self, now: f64, id: u16, ok: bool) {
        self.now = now;
        let Some(d) = self.drop.clone() else { return };
        if d.id != id || self.state != State::Deployment {
            return;
        }
        if ok {
            self.drop = None;
            self.spares.pop_front();
            let number = self.cfg.spare_ids.len() - self.spares.len();
            let learned = self.cfg.learn_ids && self.binder.is_some();
            self.drops_independent.push(d.independent);
            if !learned {
                self.map.add_dropped(id, now, d.estimate, d.covariance, 0.0);
                if d.independent {
                    self.map.set_independent(id);
                }
            }
            self.event(Event::Dropped {
                t: now,
                id: ShortAddr(id),
                estimate: [d.estimate.x, d.estimate.y],
                provisional: learned,
            });
            if let Some(b) = self.binder.as_mut() {
                b.expect(binding::PendingDrop::new(
                    number,
                    id,
                    !learned,
                    now,
                    d.estimate,
                    d.covariance,
                ));
                // Hold at the site until the tag hears the new anchor.
                self.awaiting = Some(number);
                return;
            }
            self.leave_site();
        } else if d.tries <= self.cfg.drop_retries {
            self.event(Event::DropRetry {
                t: now,
                id: ShortAddr(id),
            });
            self.drop = Some(PendingDrop {
                tries: d.tries + 1,
                ..d
            });
            self.outputs.push_back(Output::Drop {
                id,
                estimate: d.estimate,
            });
        } else {
            self.drop = None;
            self.spares.pop_front();
            self.event(Event::DropLost {
                t: now,
                id: ShortAddr(id),
            });
            // Abandon the plan: back to the junction, where the planner is asked again.
            self.legs.clear();
            self.verified_until = None;
            let j = self.leg.as_ref().map_or(self.last_reached, |l| l.junction);
            self.set_state(
                State::Placed,
                format!("anchor {} lost; replanning", ShortAddr(id)),
            );
            let q = self.path[j];
            self.set_target(q);
        }
    }

    /// After a drop: on to the leg's next site, or back to its junction.
    fn leave_site(&mut self) {
        let Some(leg) = self.leg.as_mut() else { return };
        leg.k += 1;
        if leg.k < leg.sites.len() {
            let next = leg.sites[leg.k];
            self.set_target(next);
        } else {
            let j = leg.junction;
            self.set_state(State::Placed, "all anchors of the leg dropped");
            let q = self.path[j];
            self.set_target(q);
        }
    }

    /// Feed the address binder one epoch and apply what it decided.
    fn observe_bindings(&mut self, ranges: &[RangeSample], altitude_m: f64, at: Option<Vec2>) {
        let Some(b) = self.binder.as_mut() else {
            return;
        };
        let cal = self.cfg.fusion.calibration;
        let decided = b.observe(self.now, ranges, altitude_m, at, &self.map, &cal);
        let t = self.now;
        for d in decided {
            match d {
                Binding::Bound { pending, id } => {
                    let e = pending.estimate();
                    self.map
                        .add_dropped(id, pending.t, e, pending.covariance(), 0.0);
                    let k = pending.drop.checked_sub(1);
                    if k.and_then(|k| self.drops_independent.get(k)) == Some(&true) {
                        self.map.set_independent(id);
                    }
                    self.event(Event::AnchorBound {
                        t,
                        drop: pending.drop,
                        id: ShortAddr(id),
                        estimate: pending.estimate,
                    });
                }
                Binding::Confirmed { .. } => {}
                Binding::Rebound { drop, listed, id } => {
                    self.map.rename(listed, id);
                    if let Some(j) = self.joint.as_mut() {
                        j.rename(listed, id);
                    }
                    self.event(Event::AnchorRebound {
                        t,
                        drop,
                        listed: ShortAddr(listed),
                        id: ShortAddr(id),
                    });
                }
                Binding::Ambiguous { pending, ids } => {
                    // Neither is drop N; both are near its estimate and take slots of the
                    // tag's 4, so fusion gets them there with the gate in their covariance
                    // (without them the tag is left 2 known anchors under the drone).
                    let g = self.cfg.binding.map_or(1.0, |b| b.gate_m);
                    let cov = pending.covariance() + Matrix2::identity() * g * g;
                    if pending.listed {
                        self.map.rename(pending.label, ids[0]);
                        if let Some(j) = self.joint.as_mut() {
                            j.rename(pending.label, ids[0]);
                        }
                    }
                    for id in &ids {
                        if self.map.index_of(*id).is_none() {
                            self.map
                                .add_dropped(*id, pending.t, pending.estimate(), cov, 0.0);
                        }
                        self.map.set_ambiguous(*id);
                    }
                    // The plan counted on one anchor there, not on a doubtful pair.
                    self.verified_until = None;
                    self.event(Event::BindingAmbiguous {
                        t,
                        drop: pending.drop,
                        ids: ids.into_iter().map(ShortAddr).collect(),
                    });
                }
                Binding::NotHeard { pending } => {
                    if !pending.listed {
                        self.verified_until = None;
                    }
                    self.event(Event::AnchorNotHeard {
                        t,
                        drop: pending.drop,
                        listed: pending.listed.then_some(ShortAddr(pending.label)),
                    });
                }
                Binding::Unknown { id } => self.event(Event::UnknownAnchor {
                    t,
                    id: ShortAddr(id),
                }),
            }
        }
    }

    fn end_of_path(&mut self) {
        match self.cfg.end_action.clone() {
            EndAction::Land => self.finish("land"),
            EndAction::ReturnToStart => {
                self.route = self.path.iter().take(self.last_reached).copied().collect();
                match self.route.last().copied() {
                    Some(p) => {
                        self.set_state(State::Returning, "end of path: return to start");
                        self.set_target(p);
                    }
                    None => self.finish("return_to_start"),
                }
            }
            EndAction::Continue { path } if !self.continued && !path.is_empty() => {
                self.continued = true;
                self.leg_offset = self.path.len();
                let here = self.path[self.last_reached];
                let mut w = vec![here];
                w.extend(path.iter().map(|p| Vec2::new(p[0], p[1])));
                self.set_path(resample(&w, self.cfg.path_spacing_m));
                self.verified_until = None;
                self.set_state(State::Mission, "end of path: continue with the next path");
                self.at_path_point(0);
            }
            EndAction::Continue { .. } => self.finish("land after the continued path"),
        }
    }

    fn finish(&mut self, action: &str) {
        self.set_state(State::Finished, format!("end action {action}"));
        let t = self.now;
        self.event(Event::Finished {
            t,
            action: action.into(),
        });
        self.outputs.push_back(Output::Land);
    }

    fn fail(&mut self, reason: &str) {
        self.failure = Some(reason.to_string());
        self.set_state(State::Failed, reason);
        if let Some(h) = self.fix.as_ref().map(|f| f.fix.position) {
            self.set_target(h);
        }
    }
}

fn resample(w: &[Vec2], spacing: f64) -> Arc<[Vec2]> {
    Polyline::new(w.to_vec())
        .expect("validated path")
        .densify(spacing)
        .points()
        .to_vec()
        .into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    #[test]
    fn the_need_is_the_rest_of_the_path_at_the_best_gain_per_anchor() {
        // 100 m of path, 1 m apart; 2 anchors verified it to q_20, the best of them 12 m.
        let path: Vec<Vec2> = (0..=100).map(|k| v2(k as f64, 0.0)).collect();
        assert_eq!(predicted_need(&path, 20, 2, 12.0), Some(2 + 7)); // 80 m / 12 m
        assert_eq!(predicted_need(&path, 20, 2, 10.0), Some(2 + 8)); // exactly 8
        assert_eq!(predicted_need(&path, 100, 9, 10.0), Some(9));
        assert_eq!(predicted_need(&path, 500, 9, 10.0), Some(9));
        assert_eq!(predicted_need(&path, 20, 2, 0.0), None);
        assert_eq!(predicted_need(&[], 0, 0, 5.0), None);
    }

    #[test]
    fn a_drop_waits_for_the_vehicle_to_settle_and_uses_the_mean() {
        let c = Matrix2::identity() * 0.0025;
        // Passing through at 0.5 m/s (0.05 m per 10 Hz fix): 0.1 m from the mean at the ends.
        let passing: Vec<_> = (0..5)
            .map(|k| (v2(0.05 * k as f64 - 0.1, 0.0), c, true))
            .collect();
        assert_eq!(settled(&passing, 5).map(|s| s.0), Some(v2(0.0, 0.0)));
        let faster: Vec<_> = (0..5)
            .map(|k| (v2(0.06 * k as f64, 0.0), c, true))
            .collect();
        assert!(settled(&faster, 5).is_none());
        // Hovering with fix noise: released at the mean, covariance the fixes' mean; one fix
        // that ranged a dropped anchor makes the drop estimate the map's.
        let hover = [
            (v2(10.02, 5.0), c, true),
            (v2(9.97, 5.03), c * 2.0, true),
            (v2(10.01, 4.98), c, false),
            (v2(10.0, 4.99), c, true),
            (v2(10.0, 5.0), c, true),
        ];
        let (p, cov, independent) = settled(&hover, 5).unwrap();
        assert!((p - v2(10.0, 5.0)).norm() < 1e-12, "{p:?}");
        assert!((cov[(0, 0)] - 0.0025 * 1.2).abs() < 1e-12);
        assert!(!independent);
        assert!(settled(&hover[3..], 2).unwrap().2, "surveyed anchors only");
        // Too few fixes yet; and n = 1 is the paper's drop at the first fix.
        assert!(settled(&hover[..4], 5).is_none());
        assert_eq!(settled(&hover[..1], 1).map(|s| s.0), Some(v2(10.02, 5.0)));
    }

    #[test]
    fn state_names_are_the_recorded_spelling() {
        for st in STATE_CODES {
            assert_eq!(
                serde_json::to_string(&st).unwrap(),
                format!("\"{}\"", st.name())
            );
            assert_eq!(State::from_code(f32::from(st.code())), Some(st));
        }
        for bad in [-1.0, 0.5, 7.0, f32::NAN] {
            assert_eq!(State::from_code(bad), None, "{bad}");
        }
    }
}
