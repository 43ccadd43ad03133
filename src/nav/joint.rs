//! Joint estimation of the dropped anchors from every range (issue 13; the paper's section IV-B
//! done as a least-squares smoother rather than an offset fitted to a few fixes).
//!
//! Unknowns: the tag's plane positions `p_k` over a sliding window of the last `window` epochs
//! and the plane positions `a_j` of the dropped anchors ranged in that window ("active"
//! anchors). Surveyed anchors are known. The cost, minimised by damped Gauss-Newton warm-started
//! from the last solution, is the sum of
//!
//! - range factors `(|p_k - a_j| - r_kj) / sigma_kj` (horizontal ranges, bias-corrected, with
//!   the calibrated sigma), under a Huber kernel of `huber_k` sigmas against non-line-of-sight
//!   ranges the fusion's residual test let through;
//! - a motion factor between consecutive positions, `(p_{k+1} - p_k - v dt) / (s_v dt + s_0)`,
//!   with `v` the vehicle's velocity when the caller knows it (the autopilot's EKF), else 0
//!   with a wide `s_v` (a random walk that only keeps a position from drifting where its ranges
//!   are few);
//! - the drop of each new anchor, tied to the tag's position at the epoch it is first heard:
//!   `a - p_k = d`, `d` the drop estimate less that epoch's fix. Both were made by the fusion
//!   with the same map, so the map's error, which the drop estimate carries, cancels in `d`;
//!   its covariance is the two fixes' own noise (twice that of the fix from the ranges'
//!   sigmas) plus the release scatter. The paper's way, an independent prior at the drop
//!   estimate with the drop covariance ([`DropPrior::Absolute`]), counts the map's
//!   information a second time: on a 300 m chain its far end's error was 50.9 of its own
//!   sigmas, against 1.0 tied (`cargo bench --bench joint`). The default,
//!   [`DropPrior::Auto`], keeps that independent prior only for a drop fixed from surveyed
//!   anchors alone, whose error is its own;
//! - a dense Gaussian prior over the oldest position and the active anchors: the information
//!   of every epoch and anchor that left the window, passed on by marginalisation (the Schur
//!   complement `H_rr - H_rm H_mm^-1 H_mr`), and with an absolute drop prior, that prior. A
//!   quadratic prior re-expands exactly about any point, so it is carried about the current
//!   estimate.
//!
//! An anchor no range of the window reaches stays in the estimate (the prior holds it, with
//! its correlations to the rest) while at most `keep_anchors` dropped anchors are; beyond
//! that the longest unheard are frozen: marginalised out of the prior, their estimate and
//! marginal covariance handed back (the map keeps them and fusion inflates that anchor's
//! sigma with the covariance, eq. deltaRV). A frozen anchor heard again is reactivated with
//! that estimate and covariance as its prior, and the correlations it had with the rest are
//! lost. Along a chain of drops, where the drone's detours take anchors in and out of its
//! nearest 4 all the time, freezing every unheard anchor lost them at every turn: on the
//! 300 m tunnel the map's drift was 2.7 times larger (README "Map accuracy").
//!
//! Two guards keep a factor from being linearised where its bearing is unknown. A range whose
//! horizontal length, measured or estimated, is under `min_range_m` is left out (the drone
//! over an anchor it just dropped). And a new anchor whose prior is wider than `init_sigma_m`
//! (the ids of an ambiguous release carry the binding gate, 1 m) is kept out of the window:
//! its ranges are collected with the tag's smoothed positions until
//! [`anchor_search::search`] finds one sharp, unique minimum over the prior's 3-sigma region,
//! which becomes its prior. Linearised about its drop estimate instead, the stranger of the
//! SITL `double-release` fault (0.8 m from it) was held 0.5-1.9 m off in 4 of 7 flights.
//!
//! The cost per epoch is bounded: a window of `window` positions and at most `keep_anchors`
//! anchors, a dense system of at most 2 (window + keep_anchors) unknowns. Sans-IO and
//! deterministic: the same epochs give the same estimates.
//!
//! What ranges alone cannot see well: along a chain of drops far from the surveyed anchors, a
//! rigid rotation of the newer part of the map. The prior carries the information the surveyed
//! anchors gave while they were in range, so the drift grows only by what each link of the
//! chain adds; on the 300 m SITL tunnel it is set mostly by the first links' bearing from a
//! 5 m surveyed square, and the tied estimator's own sigma at the far end (0.3 m) says so. A
//! velocity from the autopilot (whose EKF holds the compass heading) bounds it further.

use super::anchor_search::{self, RangeFrom, Search, huber};
use crate::math::geometry::Vec2;
use nalgebra::{DMatrix, DVector, Matrix2};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Settings of the joint estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JointSettings {
    /// Epochs (tag positions) kept in the window, at least 2.
    pub window: usize,
    /// Gauss-Newton iterations per epoch (warm-started: one or two suffice).
    pub iterations: u32,
    /// Huber kernel threshold, in sigmas of the range.
    pub huber_k: f64,
    /// Speed sigma of the motion factor without a velocity, m/s (a random walk).
    pub motion_sigma_m_s: f64,
    /// Speed sigma of the motion factor with a velocity from the autopilot, m/s.
    pub velocity_sigma_m_s: f64,
    /// Floor of the motion factor's sigma, metres.
    pub motion_floor_m: f64,
    /// Scatter of the module's landing about the drone's position at the release, metres
    /// (added to the drop covariance in the new anchor's prior).
    pub release_sigma_m: f64,
    /// Largest move of any unknown in one iteration, metres (a guard against a bad epoch).
    pub max_step_m: f64,
    /// Feed the autopilot's LOCAL_POSITION_NED velocity to the motion factor (turned into the
    /// map frame by `frame.map_x_heading_deg`): its EKF's heading, from the compass, then holds
    /// the map's rotation, to the compass's accuracy (README "Map accuracy": off by default).
    pub autopilot_velocity: bool,
    /// Dropped anchors kept in the estimate once no range of the window reaches them, at most
    /// (0: every unheard anchor is frozen at once); beyond it the longest unheard are frozen.
    pub keep_anchors: usize,
    /// Range factors with a horizontal range, measured or estimated, under this are left out,
    /// metres. Near the vertical the drone-to-anchor bearing is not known to the
    /// linearisation: over a fresh drop (a stranger of an ambiguous release sits at the same
    /// drop estimate) such a range pins the anchor on a circle in a direction set by noise,
    /// and marginalised, it keeps that direction (README "Map accuracy").
    pub min_range_m: f64,
    /// A new anchor whose prior is wider than this (sigma of its widest axis, metres) is not
    /// linearised about it: its ranges are collected with the tag's positions until
    /// [`anchor_search::search`] finds one sharp (a third of this) and unique minimum, which
    /// becomes its prior (the stranger of an ambiguous release). 0: every anchor at once.
    pub init_sigma_m: f64,
    /// How a new anchor's drop estimate enters: `tied` to the tag's position at the epoch it
    /// is first heard (the offset between the drop estimate and that epoch's fix, whose
    /// shared map error cancels), or `absolute` (an independent prior at the drop estimate:
    /// counts the map's information a second time, README "Map accuracy").
    pub drop_prior: DropPrior,
}

/// How a new anchor's drop estimate enters the estimate ([`JointSettings::drop_prior`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DropPrior {
    /// Absolute where the drop fix came from surveyed anchors only (its error is then its
    /// own), tied everywhere else.
    Auto,
    /// A relative factor between the anchor and the tag's position when first heard.
    Tied,
    /// An independent Gaussian prior at the drop estimate.
    Absolute,
}

impl Default for JointSettings {
    fn default() -> Self {
        Self {
            window: 10,
            iterations: 2,
            huber_k: 3.0,
            motion_sigma_m_s: 3.0,
            velocity_sigma_m_s: 0.3,
            motion_floor_m: 0.05,
            release_sigma_m: 0.05,
            max_step_m: 0.5,
            autopilot_velocity: false,
            keep_anchors: 40,
            min_range_m: 1.5,
            init_sigma_m: 0.3,
            drop_prior: DropPrior::Auto,
        }
    }
}

impl JointSettings {
    /// Check the settings; the error is the key (relative to the settings' table) and why.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if self.window < 2 {
            return Err(("window", format!("{}: at least 2 epochs", self.window)));
        }
        if self.iterations == 0 {
            return Err(("iterations", "0: at least 1".into()));
        }
        for (key, v) in [
            ("huber_k", self.huber_k),
            ("motion_sigma_m_s", self.motion_sigma_m_s),
            ("velocity_sigma_m_s", self.velocity_sigma_m_s),
            ("motion_floor_m", self.motion_floor_m),
            ("max_step_m", self.max_step_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err((key, format!("{v}: must be a positive number")));
            }
        }
        for (key, v) in [
            ("release_sigma_m", self.release_sigma_m),
            ("min_range_m", self.min_range_m),
            ("init_sigma_m", self.init_sigma_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((key, format!("{v}: must be 0 or more")));
            }
        }
        Ok(())
    }
}

/// One range of an epoch, as fusion used it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRange {
    /// Anchor short address.
    pub id: u16,
    /// Horizontal range (bias-corrected, projected to the plane), metres.
    pub range_m: f64,
    /// Its sigma from the ranging calibration (no map uncertainty in it), metres.
    pub sigma_m: f64,
}

/// What the estimator knows of an anchor it does not estimate, or the prior of a new one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnchorInfo {
    /// Known (surveyed): a fixed position.
    Surveyed(Vec2),
    /// Dropped: the map's estimate and its covariance (the drop covariance for a new anchor).
    /// `independent`: its error is not the estimated map's, so with [`DropPrior::Auto`] it
    /// enters as an independent prior: a drop fix made from surveyed anchors only, or this
    /// estimator's own estimate and marginal covariance handed back (a frozen anchor heard
    /// again). A drop fix made with dropped anchors is not.
    Dropped {
        position: Vec2,
        covariance: Matrix2<f64>,
        independent: bool,
    },
}

/// An anchor's estimate and marginal covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnchorEstimate {
    /// Short address.
    pub id: u16,
    /// Plane position, map frame, metres.
    pub position: Vec2,
    /// Marginal covariance, m^2.
    pub covariance: Matrix2<f64>,
}

/// What one epoch produced.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JointUpdate {
    /// The active anchors' estimates after this epoch.
    pub active: Vec<AnchorEstimate>,
    /// Anchors frozen at this epoch (no range in the window reaches them any more).
    pub frozen: Vec<AnchorEstimate>,
    /// The smoothed position of this epoch's tag, map frame, metres.
    pub position: Vec2,
    /// Gauss-Newton iterations taken.
    pub iterations: u32,
    /// Final cost (half the sum of squared whitened residuals, Huber-weighted).
    pub cost: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Var {
    Pose(u64),
    Anchor(u16),
}

#[derive(Debug, Clone)]
struct Epoch {
    seq: u64,
    t: f64,
    p: Vec2,
    velocity: Option<Vec2>,
    ranges: Vec<JointRange>,
    /// New anchors tied to this epoch's position ([`DropPrior::Tied`]).
    ties: Vec<Tie>,
}

/// `a - p = d` with information `L L'` (whitened by `L'`): a new anchor `a` relative to an
/// epoch's position `p`.
#[derive(Debug, Clone, Copy)]
struct Tie {
    id: u16,
    d: Vec2,
    lt: Matrix2<f64>,
}

#[derive(Debug, Clone)]
struct Active {
    id: u16,
    x: Vec2,
    /// The last epoch (sequence number) with a range to it.
    heard: u64,
}

/// A new anchor with a prior too broad to linearise about (`init_sigma_m`), and its ranges
/// so far with the tag's positions.
#[derive(Debug, Clone)]
struct Pending {
    id: u16,
    mean: Vec2,
    covariance: Matrix2<f64>,
    obs: Vec<RangeFrom>,
    /// Observations added since the last search.
    fresh: usize,
}

/// Observations kept per pending anchor; beyond it every other one is dropped (the spread of
/// positions is what matters, not their count).
const PENDING_OBS: usize = 64;

/// New observations between two searches of a pending anchor.
const SEARCH_EVERY: usize = 8;

/// Sigma of the tag position a pending anchor's observation is taken from, metres.
const PENDING_POSITION_SIGMA_M: f64 = 0.05;

/// The dense prior: cost `0.5 dx' H dx - b' dx`, `dx = x - x0`, over `vars`.
#[derive(Debug, Clone, Default)]
struct Prior {
    vars: Vec<Var>,
    x0: Vec<Vec2>,
    h: DMatrix<f64>,
    b: DVector<f64>,
}

/// The joint estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct JointEstimator {
    settings: JointSettings,
    epochs: VecDeque<Epoch>,
    active: Vec<Active>,
    prior: Prior,
    seq: u64,
    /// Surveyed anchors ranged in the window (fixed positions), by id.
    fixed: Vec<(u16, Vec2)>,
    /// New anchors waiting for a first position ([`JointSettings::init_sigma_m`]).
    pending: Vec<Pending>,
}

/// A linear system over an ordering of variables.
struct System {
    vars: Vec<Var>,
    h: DMatrix<f64>,
    b: DVector<f64>,
    cost: f64,
}

impl JointEstimator {
    /// An estimator with nothing in it.
    pub fn new(settings: JointSettings) -> Self {
        Self {
            settings,
            epochs: VecDeque::new(),
            active: Vec::new(),
            prior: Prior::default(),
            seq: 0,
            fixed: Vec::new(),
            pending: Vec::new(),
        }
    }

    /// The settings.
    pub fn settings(&self) -> &JointSettings {
        &self.settings
    }

    /// Ids of the anchors being estimated.
    pub fn active_ids(&self) -> Vec<u16> {
        self.active.iter().map(|a| a.id).collect()
    }

    /// Unknowns in the current window (2 per position and per active anchor).
    pub fn unknowns(&self) -> usize {
        2 * (self.epochs.len() + self.active.len())
    }

    /// An anchor changed its short address (a listed id rebound to the one heard).
    pub fn rename(&mut self, from: u16, to: u16) {
        for p in &mut self.pending {
            if p.id == from {
                p.id = to;
            }
        }
        for a in &mut self.active {
            if a.id == from {
                a.id = to;
            }
        }
        for v in &mut self.prior.vars {
            if *v == Var::Anchor(from) {
                *v = Var::Anchor(to);
            }
        }
        for e in &mut self.epochs {
            for r in &mut e.ranges {
                if r.id == from {
                    r.id = to;
                }
            }
            for tie in &mut e.ties {
                if tie.id == from {
                    tie.id = to;
                }
            }
        }
    }

    /// One epoch: the fix fusion accepted at time `t` (the new position's first guess), the
    /// ranges it used, the vehicle's velocity if known, and `info(id)` for the anchors (the
    /// map). Ranges to ids `info` does not know are ignored.
    pub fn update(
        &mut self,
        t: f64,
        fix: Vec2,
        velocity: Option<Vec2>,
        ranges: &[JointRange],
        info: impl Fn(u16) -> Option<AnchorInfo>,
    ) -> JointUpdate {
        let mut kept = Vec::with_capacity(ranges.len());
        let mut waiting = Vec::new();
        let mut fresh: Vec<(u16, Vec2, Matrix2<f64>)> = Vec::new();
        for r in ranges {
            if !(r.range_m.is_finite() && r.sigma_m.is_finite() && r.sigma_m > 0.0) {
                continue;
            }
            match info(r.id) {
                Some(AnchorInfo::Surveyed(p)) => {
                    if let Some(f) = self.fixed.iter_mut().find(|f| f.0 == r.id) {
                        f.1 = p;
                    } else {
                        self.fixed.push((r.id, p));
                    }
                }
                Some(AnchorInfo::Dropped {
                    position,
                    covariance,
                    independent,
                }) => {
                    if self.pending.iter().any(|p| p.id == r.id) {
                        waiting.push(*r);
                        continue;
                    }
                    if !self.active.iter().any(|a| a.id == r.id) {
                        let widest = covariance.symmetric_eigenvalues().max();
                        let narrow = widest <= self.settings.init_sigma_m.powi(2);
                        if self.settings.init_sigma_m > 0.0 && !narrow {
                            self.pending.push(Pending {
                                id: r.id,
                                mean: position,
                                covariance,
                                obs: Vec::new(),
                                fresh: 0,
                            });
                            waiting.push(*r);
                            continue;
                        }
                        let absolute = match self.settings.drop_prior {
                            DropPrior::Absolute => true,
                            DropPrior::Tied => false,
                            DropPrior::Auto => independent,
                        };
                        if absolute {
                            self.activate(r.id, position, covariance);
                        } else {
                            fresh.push((r.id, position, covariance));
                        }
                    }
                }
                None => continue,
            }
            kept.push(*r);
        }
        // The tie's offset is the drop estimate less this fix, both made with the same map: the
        // map's error cancels, and what is left is the two fixes' own noise, taken as twice
        // this fix's from the ranges to the anchors already known (the drop covariance holds
        // the map's error too: as the tie's, it would let a far anchor of a long chain float).
        let mut ties = Vec::new();
        if !fresh.is_empty() {
            let local = self.fix_covariance(fix, &kept, &fresh) * 2.0;
            for (id, position, covariance) in fresh {
                let cov = if local.trace() < covariance.trace() {
                    local
                } else {
                    covariance
                };
                ties.extend(self.tie(id, position, position - fix, cov));
            }
        }
        for a in &mut self.active {
            if kept.iter().any(|r| r.id == a.id) {
                a.heard = self.seq;
            }
        }
        self.epochs.push_back(Epoch {
            seq: self.seq,
            t,
            p: fix,
            velocity,
            ranges: kept,
            ties,
        });
        self.seq += 1;
        let (iterations, cost) = self.solve();
        while self.epochs.len() > self.settings.window {
            self.marginalise_oldest();
        }
        let frozen = self.freeze_unheard();
        let position = self.epochs.back().map_or(fix, |e| e.p);
        self.observe_pending(position, &waiting);
        JointUpdate {
            active: self.covariances(),
            frozen,
            position,
            iterations,
            cost,
        }
    }

    /// Add this epoch's ranges to the pending anchors (from the tag's smoothed position) and
    /// search those with enough new ones; a sharp, unique minimum activates the anchor with it
    /// as its prior.
    fn observe_pending(&mut self, from: Vec2, waiting: &[JointRange]) {
        for r in waiting {
            let Some(p) = self.pending.iter_mut().find(|p| p.id == r.id) else {
                continue;
            };
            p.obs.push(RangeFrom {
                from,
                range_m: r.range_m,
                sigma_m: r.sigma_m.hypot(PENDING_POSITION_SIGMA_M),
            });
            p.fresh += 1;
            if p.obs.len() > PENDING_OBS {
                let mut k = 0;
                p.obs.retain(|_| {
                    k += 1;
                    k % 2 == 0
                });
            }
        }
        let sharp = self.settings.init_sigma_m / 3.0;
        let huber_k = self.settings.huber_k;
        let mut found = Vec::new();
        for p in &mut self.pending {
            if p.fresh < SEARCH_EVERY {
                continue;
            }
            p.fresh = 0;
            if let Search::Found {
                position,
                covariance,
            } = anchor_search::search(p.mean, p.covariance, &p.obs, sharp, huber_k)
            {
                found.push((p.id, position, covariance));
            }
        }
        for (id, position, covariance) in found {
            self.pending.retain(|p| p.id != id);
            match (self.settings.drop_prior, self.epochs.back().map(|e| e.p)) {
                // Found from the tag's smoothed positions: tied to the newest of them.
                (DropPrior::Tied | DropPrior::Auto, Some(p)) => {
                    let tie = self.tie(id, position, position - p, covariance);
                    if let Some(e) = self.epochs.back_mut() {
                        e.ties.extend(tie);
                    }
                }
                _ => self.activate(id, position, covariance),
            }
        }
    }

    /// A new anchor at `position`, active from now on and held by a tie `a - p = d` (with
    /// the release scatter added to `covariance`) to the epoch it is handed to.
    fn tie(&mut self, id: u16, position: Vec2, d: Vec2, covariance: Matrix2<f64>) -> Option<Tie> {
        let lt = self
            .drop_information(covariance)
            .cholesky()?
            .l()
            .transpose();
        self.push_active(id, position);
        Some(Tie { id, d, lt })
    }

    /// The information of a new anchor's drop (`covariance` plus the release scatter).
    fn drop_information(&self, covariance: Matrix2<f64>) -> Matrix2<f64> {
        let s2 = self.settings.release_sigma_m.powi(2);
        let cov = covariance + Matrix2::identity() * (s2 + 1e-8);
        cov.try_inverse()
            .unwrap_or_else(|| Matrix2::identity() * 1e-2)
    }

    fn push_active(&mut self, id: u16, position: Vec2) {
        self.active.push(Active {
            id,
            x: position,
            heard: self.seq,
        });
    }

    /// The covariance of a fix at `at` from `ranges` to the anchors known before this epoch
    /// (not those in `fresh`), from the ranges' own sigmas; the widest plausible one (1 m) when
    /// they do not fix it.
    fn fix_covariance(
        &self,
        at: Vec2,
        ranges: &[JointRange],
        fresh: &[(u16, Vec2, Matrix2<f64>)],
    ) -> Matrix2<f64> {
        let mut h = Matrix2::zeros();
        for r in ranges.iter().filter(|r| !fresh.iter().any(|f| f.0 == r.id)) {
            let a = self
                .active
                .iter()
                .find(|a| a.id == r.id)
                .map(|a| a.x)
                .or_else(|| self.fixed.iter().find(|f| f.0 == r.id).map(|f| f.1));
            let Some(a) = a else { continue };
            let d = at - a;
            let n = d.norm();
            if n < self.settings.min_range_m.max(1e-6) {
                continue;
            }
            let u = d / n;
            h += u * u.transpose() / (r.sigma_m * r.sigma_m);
        }
        h.try_inverse()
            .filter(|c| c.symmetric_eigenvalues().max() < 1.0)
            .unwrap_or_else(Matrix2::identity)
    }

    fn activate(&mut self, id: u16, position: Vec2, covariance: Matrix2<f64>) {
        let info = self.drop_information(covariance);
        self.push_active(id, position);
        let n = self.prior.vars.len();
        let mut h = DMatrix::zeros(2 * n + 2, 2 * n + 2);
        h.view_mut((0, 0), (2 * n, 2 * n)).copy_from(&self.prior.h);
        h.view_mut((2 * n, 2 * n), (2, 2)).copy_from(&info);
        let mut b = DVector::zeros(2 * n + 2);
        b.rows_mut(0, 2 * n).copy_from(&self.prior.b);
        self.prior.h = h;
        self.prior.b = b;
        self.prior.vars.push(Var::Anchor(id));
        self.prior.x0.push(position);
    }

    fn value(&self, v: Var) -> Vec2 {
        match v {
            Var::Pose(s) => self
                .epochs
                .iter()
                .find(|e| e.seq == s)
                .map(|e| e.p)
                .expect("a prior's position is in the window"),
            Var::Anchor(id) => self
                .active
                .iter()
                .find(|a| a.id == id)
                .map(|a| a.x)
                .expect("a prior's anchor is active"),
        }
    }

    fn ordering(&self) -> Vec<Var> {
        self.epochs
            .iter()
            .map(|e| Var::Pose(e.seq))
            .chain(self.active.iter().map(|a| Var::Anchor(a.id)))
            .collect()
    }

    fn motion_sigma(&self, dt: f64, velocity: Option<Vec2>) -> f64 {
        let s = if velocity.is_some() {
            self.settings.velocity_sigma_m_s
        } else {
            self.settings.motion_sigma_m_s
        };
        s * dt.abs() + self.settings.motion_floor_m
    }

    /// The system of the factors `epochs` touch (ranges, and motion to the next epoch) plus
    /// the prior, at the current estimate, over `vars`.
    fn build(&self, vars: &[Var], epochs: &[usize]) -> System {
        let n = vars.len();
        let idx = |v: Var| vars.iter().position(|w| *w == v);
        let mut h = DMatrix::<f64>::zeros(2 * n, 2 * n);
        let mut b = DVector::<f64>::zeros(2 * n);
        let mut cost = 0.0;
        let k = self.settings.huber_k;
        let add = |h: &mut DMatrix<f64>,
                   b: &mut DVector<f64>,
                   blocks: &[(Option<usize>, Matrix2<f64>)],
                   r: Vec2,
                   w: f64| {
            // residual r (up to 2-D), Jacobian blocks J_i (2x2; unused rows zero).
            for (i, ji) in blocks {
                let Some(i) = *i else { continue };
                let mut rows = b.rows_mut(2 * i, 2);
                rows -= ji.transpose() * r * w;
                for (j, jj) in blocks {
                    let Some(j) = *j else { continue };
                    let mut blk = h.view_mut((2 * i, 2 * j), (2, 2));
                    blk += ji.transpose() * jj * w;
                }
            }
        };
        for &ei in epochs {
            let e = &self.epochs[ei];
            let pi = idx(Var::Pose(e.seq));
            for rg in &e.ranges {
                let (a, ai) = match self.active.iter().find(|a| a.id == rg.id) {
                    Some(a) => (a.x, idx(Var::Anchor(a.id))),
                    None => match self.fixed.iter().find(|f| f.0 == rg.id) {
                        Some(f) => (f.1, None),
                        None => continue,
                    },
                };
                let d = e.p - a;
                let dist = d.norm();
                if dist < 1e-6 || dist.min(rg.range_m) < self.settings.min_range_m {
                    continue;
                }
                let u = d / dist;
                let res = (dist - rg.range_m) / rg.sigma_m;
                let (c, w) = huber(res, k);
                cost += c;
                // 1-D residual in the first row of a 2x2 Jacobian.
                let jp = Matrix2::new(u.x, u.y, 0.0, 0.0) / rg.sigma_m;
                add(
                    &mut h,
                    &mut b,
                    &[(pi, jp), (ai, -jp)],
                    Vec2::new(res, 0.0),
                    w,
                );
            }
            for tie in &e.ties {
                let Some(ai) = idx(Var::Anchor(tie.id)) else {
                    continue;
                };
                let Some(a) = self.active.iter().find(|a| a.id == tie.id) else {
                    continue;
                };
                let res = tie.lt * (a.x - e.p - tie.d);
                cost += 0.5 * res.norm_squared();
                add(
                    &mut h,
                    &mut b,
                    &[(Some(ai), tie.lt), (pi, -tie.lt)],
                    res,
                    1.0,
                );
            }
            if let Some(next) = self.epochs.get(ei + 1) {
                let dt = next.t - e.t;
                let v = next.velocity.or(e.velocity);
                let s = self.motion_sigma(dt, v);
                let res = (next.p - e.p - v.unwrap_or_else(Vec2::zeros) * dt) / s;
                cost += 0.5 * res.norm_squared();
                let j = Matrix2::identity() / s;
                add(
                    &mut h,
                    &mut b,
                    &[(idx(Var::Pose(e.seq)), -j), (idx(Var::Pose(next.seq)), j)],
                    res,
                    1.0,
                );
            }
        }
        // The prior, evaluated at the current estimate.
        let pv = &self.prior.vars;
        if !pv.is_empty() {
            let mut dx = DVector::zeros(2 * pv.len());
            for (i, v) in pv.iter().enumerate() {
                let d = self.value(*v) - self.prior.x0[i];
                dx[2 * i] = d.x;
                dx[2 * i + 1] = d.y;
            }
            let hdx = &self.prior.h * &dx;
            cost += 0.5 * dx.dot(&hdx) - self.prior.b.dot(&dx);
            let g = &self.prior.b - hdx;
            let at: Vec<Option<usize>> = pv.iter().map(|v| idx(*v)).collect();
            for (i, ai) in at.iter().enumerate() {
                let Some(ai) = *ai else { continue };
                b[2 * ai] += g[2 * i];
                b[2 * ai + 1] += g[2 * i + 1];
                for (j, aj) in at.iter().enumerate() {
                    let Some(aj) = *aj else { continue };
                    let mut blk = h.view_mut((2 * ai, 2 * aj), (2, 2));
                    blk += self.prior.h.view((2 * i, 2 * j), (2, 2));
                }
            }
        }
        System {
            vars: vars.to_vec(),
            h,
            b,
            cost,
        }
    }

    fn all_epochs(&self) -> Vec<usize> {
        (0..self.epochs.len()).collect()
    }

    fn apply(&mut self, vars: &[Var], dx: &DVector<f64>, scale: f64) {
        for (i, v) in vars.iter().enumerate() {
            let d = Vec2::new(dx[2 * i], dx[2 * i + 1]) * scale;
            match *v {
                Var::Pose(s) => {
                    if let Some(e) = self.epochs.iter_mut().find(|e| e.seq == s) {
                        e.p += d;
                    }
                }
                Var::Anchor(id) => {
                    if let Some(a) = self.active.iter_mut().find(|a| a.id == id) {
                        a.x += d;
                    }
                }
            }
        }
    }

    /// Damped Gauss-Newton on the whole window; returns (iterations, final cost).
    fn solve(&mut self) -> (u32, f64) {
        let vars = self.ordering();
        let epochs = self.all_epochs();
        let mut sys = self.build(&vars, &epochs);
        let mut lambda = 1e-6;
        let mut it = 0;
        while it < self.settings.iterations {
            it += 1;
            let mut hd = sys.h.clone();
            for i in 0..hd.nrows() {
                hd[(i, i)] += lambda * (1.0 + hd[(i, i)]);
            }
            let Some(ch) = hd.cholesky() else {
                lambda *= 100.0;
                continue;
            };
            let dx = ch.solve(&sys.b);
            let largest = (0..vars.len())
                .map(|i| Vec2::new(dx[2 * i], dx[2 * i + 1]).norm())
                .fold(0.0, f64::max);
            let scale = if largest > self.settings.max_step_m {
                self.settings.max_step_m / largest
            } else {
                1.0
            };
            self.apply(&vars, &dx, scale);
            let next = self.build(&vars, &epochs);
            if next.cost <= sys.cost {
                sys = next;
                lambda = (lambda * 0.1).max(1e-9);
            } else {
                self.apply(&vars, &dx, -scale);
                lambda *= 10.0;
            }
        }
        (it, sys.cost)
    }

    /// Marginalise the oldest position: its factors and the prior become the new prior over
    /// the next position and the active anchors.
    fn marginalise_oldest(&mut self) {
        let Some(first) = self.epochs.front() else {
            return;
        };
        let m = Var::Pose(first.seq);
        let mut vars = vec![m];
        if let Some(next) = self.epochs.get(1) {
            vars.push(Var::Pose(next.seq));
        }
        vars.extend(self.active.iter().map(|a| Var::Anchor(a.id)));
        let sys = self.build(&vars, &[0]);
        self.set_prior_from(sys, m);
        self.epochs.pop_front();
    }

    /// Schur out `m` of `sys`; what remains is the new prior, about the current estimate.
    fn set_prior_from(&mut self, sys: System, m: Var) {
        let mi = sys.vars.iter().position(|v| *v == m).expect("m is in sys");
        let keep: Vec<usize> = (0..sys.vars.len()).filter(|i| *i != mi).collect();
        let rows =
            |ix: &[usize]| -> Vec<usize> { ix.iter().flat_map(|i| [2 * i, 2 * i + 1]).collect() };
        let r = rows(&keep);
        let mrow = rows(&[mi]);
        let hrr = sys.h.select_rows(&r).select_columns(&r);
        let hrm = sys.h.select_rows(&r).select_columns(&mrow);
        let hmm = sys.h.select_rows(&mrow).select_columns(&mrow);
        let br = sys.b.select_rows(&r);
        let bm = sys.b.select_rows(&mrow);
        let hmm_inv = hmm
            .clone()
            .try_inverse()
            .unwrap_or_else(|| DMatrix::zeros(2, 2));
        let h = &hrr - &hrm * &hmm_inv * hrm.transpose();
        let b = &br - &hrm * &hmm_inv * &bm;
        let vars: Vec<Var> = keep.iter().map(|&i| sys.vars[i]).collect();
        let x0 = vars.iter().map(|v| self.value(*v)).collect();
        self.prior = Prior {
            vars,
            x0,
            h: (&h + h.transpose()) * 0.5,
            b,
        };
    }

    /// Marginalise a variable that only the prior holds.
    fn marginalise_var(&mut self, m: Var) {
        if !self.prior.vars.contains(&m) {
            return;
        }
        let vars = self.prior.vars.clone();
        let n = vars.len();
        let mut dx = DVector::zeros(2 * n);
        for (i, v) in vars.iter().enumerate() {
            let d = self.value(*v) - self.prior.x0[i];
            dx[2 * i] = d.x;
            dx[2 * i + 1] = d.y;
        }
        let b = &self.prior.b - &self.prior.h * dx;
        let sys = System {
            vars,
            h: self.prior.h.clone(),
            b,
            cost: 0.0,
        };
        self.set_prior_from(sys, m);
    }

    /// Freeze the active anchors no range of the window reaches, the longest unheard first,
    /// until at most `keep_anchors` are active.
    fn freeze_unheard(&mut self) -> Vec<AnchorEstimate> {
        let mut unheard: Vec<(u64, u16)> = self
            .active
            .iter()
            .filter(|a| {
                !self.epochs.iter().any(|e| {
                    e.ranges.iter().any(|r| r.id == a.id) || e.ties.iter().any(|t| t.id == a.id)
                })
            })
            .map(|a| (a.heard, a.id))
            .collect();
        unheard.sort_unstable();
        let excess = self.active.len().saturating_sub(self.settings.keep_anchors);
        unheard.truncate(excess);
        let unheard: Vec<u16> = unheard.into_iter().map(|(_, id)| id).collect();
        if unheard.is_empty() {
            return Vec::new();
        }
        let cov = self.covariances();
        let mut out = Vec::new();
        for id in unheard {
            if let Some(e) = cov.iter().find(|e| e.id == id) {
                out.push(*e);
            }
            self.marginalise_var(Var::Anchor(id));
            self.active.retain(|a| a.id != id);
        }
        self.fixed.retain(|f| {
            self.epochs
                .iter()
                .any(|e| e.ranges.iter().any(|r| r.id == f.0))
        });
        out
    }

    /// The active anchors' estimates with their marginal covariances (the anchor blocks of the
    /// inverse of the whole window's information).
    fn covariances(&self) -> Vec<AnchorEstimate> {
        if self.active.is_empty() {
            return Vec::new();
        }
        let vars = self.ordering();
        let sys = self.build(&vars, &self.all_epochs());
        let n = sys.h.nrows();
        let inv = sys
            .h
            .clone()
            .cholesky()
            .map(|c| c.inverse())
            .unwrap_or_else(|| DMatrix::identity(n, n));
        self.active
            .iter()
            .map(|a| {
                let i = vars
                    .iter()
                    .position(|v| *v == Var::Anchor(a.id))
                    .expect("active anchors are ordered");
                let c = inv.view((2 * i, 2 * i), (2, 2));
                AnchorEstimate {
                    id: a.id,
                    position: a.x,
                    covariance: Matrix2::new(c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]),
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    struct World {
        surveyed: Vec<(u16, Vec2)>,
        dropped: Vec<(u16, Vec2)>,
    }

    fn ranges(w: &World, p: Vec2, sigma: f64, rng: &mut ChaCha8Rng) -> Vec<JointRange> {
        let n = Normal::new(0.0, sigma).unwrap();
        // The tag's nearest 4.
        let mut all: Vec<(u16, Vec2)> = w.surveyed.iter().chain(&w.dropped).copied().collect();
        all.sort_by(|a, b| (a.1 - p).norm().total_cmp(&(b.1 - p).norm()));
        all.iter()
            .take(4)
            .map(|(id, a)| JointRange {
                id: *id,
                range_m: (a - p).norm() + n.sample(rng),
                sigma_m: sigma,
            })
            .collect()
    }

    /// Id, believed position, covariance, and whether the drop fix was independent of the map.
    type TestMap = Vec<(u16, Vec2, Matrix2<f64>, bool)>;

    /// One epoch against a test map (surveyed positions, dropped estimates and covariances),
    /// the map taking the estimates back as the mission does.
    fn step_map(
        est: &mut JointEstimator,
        map: &mut TestMap,
        surveyed: &[(u16, Vec2)],
        t: f64,
        fix: Vec2,
        rs: &[JointRange],
    ) -> JointUpdate {
        let m = map.clone();
        let u = est.update(t, fix, None, rs, |q| {
            surveyed
                .iter()
                .find(|a| a.0 == q)
                .map(|a| AnchorInfo::Surveyed(a.1))
                .or_else(|| {
                    m.iter().find(|a| a.0 == q).map(|a| AnchorInfo::Dropped {
                        position: a.1,
                        covariance: a.2,
                        independent: a.3,
                    })
                })
        });
        for e in u.active.iter().chain(&u.frozen) {
            if let Some(a) = map.iter_mut().find(|a| a.0 == e.id) {
                a.1 = e.position;
                a.2 = e.covariance;
                // Now the estimator's own estimate: handed back, it enters as it is.
                a.3 = true;
            }
        }
        u
    }

    /// How the map believes a dropped anchor (see [`fly_chain`]).
    #[derive(Clone, Copy)]
    enum DropModel {
        /// At the truth plus an independent error of this sigma per axis.
        Independent(f64),
        /// Where the drone's fix (a weighted least squares against the map) was, as in the
        /// daemon: the drop estimate carries the map's own error; the module lands 5 cm about
        /// the drone.
        AtTheFix,
    }

    struct Chain {
        rms: f64,
        /// Far-end anchor's error, metres, and its error over its own sigma in that direction.
        far: f64,
        far_nees: f64,
    }

    /// A drone flies east along a winding line from surveyed anchors at x = 0 and x = 10 to
    /// `length`, dropping anchors 1.5 m beside it every 8 m; the map it keeps is the
    /// estimator's (or the drop estimates without it).
    fn fly_chain(
        seed: u64,
        length: f64,
        drops: DropModel,
        settings: Option<JointSettings>,
    ) -> Chain {
        use crate::math::multilateration::{RangeObs, wls};
        let sigma = 0.03;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut w = World {
            surveyed: vec![
                (1, v2(0.0, 0.0)),
                (2, v2(0.0, 6.0)),
                (3, v2(10.0, 0.0)),
                (4, v2(10.0, 6.0)),
            ],
            dropped: Vec::new(),
        };
        let (err_sigma, cov0) = match drops {
            DropModel::Independent(s) => (s, s * s),
            DropModel::AtTheFix => (0.05, 0.0025),
        };
        let drop_err = Normal::new(0.0, err_sigma).unwrap();
        let mut map: TestMap = Vec::new();
        let mut est = settings.map(JointEstimator::new);
        let mut t = 0.0;
        let dt = 0.1;
        let mut next_drop = 14.0;
        let mut id = 100u16;
        let mut x = 2.0;
        let mut last = v2(x, 2.0);
        while x < length {
            let p = v2(x, 2.0 + ((x / 7.0).sin()) * 2.0);
            let side = v2(0.0, if id % 2 == 0 { 1.5 } else { -1.5 });
            let due = x >= next_drop;
            if due && matches!(drops, DropModel::Independent(_)) {
                // Believed at the site plus an error of its own; ranged from this epoch on.
                let e = v2(drop_err.sample(&mut rng), drop_err.sample(&mut rng));
                w.dropped.push((id, p + side));
                map.push((id, p + side + e, Matrix2::identity() * cov0, true));
            }
            let rs = ranges(&w, p, sigma, &mut rng);
            let fix = match drops {
                DropModel::Independent(_) => p + v2(0.02, -0.02),
                DropModel::AtTheFix => {
                    let obs: Vec<RangeObs> = rs
                        .iter()
                        .map(|r| RangeObs {
                            anchor: w
                                .surveyed
                                .iter()
                                .find(|a| a.0 == r.id)
                                .map(|a| a.1)
                                .or_else(|| map.iter().find(|m| m.0 == r.id).map(|m| m.1))
                                .unwrap(),
                            range_m: r.range_m,
                            sigma_m: r.sigma_m,
                        })
                        .collect();
                    wls(&obs).map_or(last, |f| f.position)
                }
            };
            if due {
                if matches!(drops, DropModel::AtTheFix) {
                    // Believed where the fix put the drone; lands with the release scatter.
                    let e = v2(drop_err.sample(&mut rng), drop_err.sample(&mut rng));
                    w.dropped.push((id, p + side + e));
                    map.push((id, fix + side, Matrix2::identity() * cov0, false));
                }
                id += 1;
                next_drop += 8.0;
            }
            if let Some(est) = est.as_mut() {
                let u = step_map(est, &mut map, &w.surveyed, t, fix, &rs);
                last = u.position;
                assert!(est.unknowns() <= 2 * (10 + 40), "{}", est.unknowns());
            } else {
                last = fix;
            }
            t += dt;
            x += 0.2;
        }
        let errs: Vec<(Vec2, Matrix2<f64>)> = w
            .dropped
            .iter()
            .map(|(id, a)| {
                let m = map.iter().find(|m| m.0 == *id).unwrap();
                (m.1 - a, m.2)
            })
            .collect();
        let rms = (errs.iter().map(|e| e.0.norm_squared()).sum::<f64>() / errs.len() as f64).sqrt();
        let (e, c) = *errs.last().unwrap();
        let far_nees = c
            .try_inverse()
            .map_or(f64::INFINITY, |i| (e.transpose() * i * e)[0].sqrt());
        Chain {
            rms,
            far: e.norm(),
            far_nees,
        }
    }

    #[test]
    fn every_range_pulls_the_dropped_anchors_toward_the_truth() {
        // Drop error 0.1 m per axis (RMS 0.14 m), independent of the map (so the absolute
        // prior, which `auto` takes for such a drop, is the exact one), ranges 3 cm: over 5
        // seeds the joint map must be at least twice as good as the drop estimates.
        let mut with = 0.0;
        let mut without = 0.0;
        let drops = DropModel::Independent(0.1);
        for seed in 1..=5 {
            with += fly_chain(seed, 60.0, drops, Some(JointSettings::default())).rms;
            without += fly_chain(seed, 60.0, drops, None).rms;
        }
        with /= 5.0;
        without /= 5.0;
        eprintln!("map RMS over 5 seeds: joint {with:.4} m, drop estimates {without:.4} m");
        assert!(without > 0.1, "drop estimates RMS {without}");
        assert!(with < 0.5 * without, "joint {with} vs drop {without}");
        assert!(with < 0.05, "joint RMS {with}");
    }

    #[test]
    fn a_drop_estimate_made_with_the_map_is_not_counted_twice() {
        // As in the daemon, the map believes each drop where the drone's fix was, so the drop
        // estimate carries the map's error. Entered as an independent prior (absolute) that
        // error is counted as information a second time: the far end's error is many of its
        // own sigmas. Tied to the tag's position, the covariance covers it, and the map is
        // better than without the estimator.
        let mut tied = Vec::new();
        let mut absolute = Vec::new();
        let mut without = Vec::new();
        for seed in 1..=3 {
            // The default ties every drop made with the map (`auto`).
            let settings = JointSettings::default();
            assert_eq!(settings.drop_prior, DropPrior::Auto, "the default");
            tied.push(fly_chain(seed, 120.0, DropModel::AtTheFix, Some(settings)));
            let abs = JointSettings {
                drop_prior: DropPrior::Absolute,
                ..settings
            };
            absolute.push(fly_chain(seed, 120.0, DropModel::AtTheFix, Some(abs)));
            without.push(fly_chain(seed, 120.0, DropModel::AtTheFix, None));
        }
        for (name, c) in [("tied", &tied), ("absolute", &absolute), ("none", &without)] {
            let v: Vec<String> = c
                .iter()
                .map(|c| {
                    format!(
                        "rms {:.3} far {:.3} ({:.1} sigma)",
                        c.rms, c.far, c.far_nees
                    )
                })
                .collect();
            eprintln!("{name}: {}", v.join("; "));
        }
        let mean = |c: &[Chain]| c.iter().map(|c| c.rms).sum::<f64>() / c.len() as f64;
        assert!(tied.iter().all(|c| c.far_nees < 3.0), "tied is honest");
        assert!(absolute.iter().any(|c| c.far_nees > 5.0), "absolute is not");
        assert!(mean(&tied) < mean(&without), "the estimator helps");
    }

    /// Two new ids heard after one release, both believed at the drop (1 m sigma), one of
    /// them truly 0.8 m east: the drone hovers there 3 s, returns to its path and flies on.
    /// Returns each id's final map error.
    fn fly_ambiguous_release(settings: JointSettings) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = Normal::new(0.0, 0.03).unwrap();
        let surveyed = [
            (1u16, v2(0.0, 0.0)),
            (2, v2(0.0, 6.0)),
            (3, v2(10.0, 0.0)),
            (4, v2(10.0, 6.0)),
        ];
        let drop = v2(5.0, 4.5);
        let truth = [(100u16, drop + v2(0.02, -0.03)), (101, drop + v2(0.8, 0.0))];
        let mut map: TestMap = truth
            .iter()
            .map(|(id, _)| (*id, drop, Matrix2::identity(), false))
            .collect();
        let mut track: Vec<Vec2> = vec![drop; 30];
        track.extend((1..=15).map(|k| drop - v2(0.0, 0.1 * k as f64)));
        track.extend((1..=50).map(|k| v2(5.0 + 0.2 * k as f64, 3.0)));
        let mut est = JointEstimator::new(settings);
        for (k, p) in track.iter().enumerate() {
            let rs: Vec<JointRange> = surveyed
                .iter()
                .chain(&truth)
                .map(|(id, a)| JointRange {
                    id: *id,
                    range_m: (a - p).norm() + n.sample(&mut rng),
                    sigma_m: 0.03,
                })
                .collect();
            step_map(&mut est, &mut map, &surveyed, k as f64 * 0.1, *p, &rs);
        }
        let err = |i: usize| (map[i].1 - truth[i].1).norm();
        (err(0), err(1))
    }

    #[test]
    fn a_broad_prior_anchor_is_found_by_search_before_it_is_linearised() {
        let (ours, stranger) = fly_ambiguous_release(JointSettings::default());
        eprintln!("searched first: ours {ours:.3} m, the stranger {stranger:.3} m");
        assert!(ours < 0.05 && stranger < 0.05, "{ours} {stranger}");
        // Linearised at once about the drop (the old behaviour), the stranger's hover ranges
        // pin it on a circle about the drop and it never recovers.
        let (_, at_once) = fly_ambiguous_release(JointSettings {
            init_sigma_m: 0.0,
            min_range_m: 0.0,
            ..JointSettings::default()
        });
        eprintln!("linearised at once: the stranger {at_once:.3} m");
        assert!(
            at_once > 0.3,
            "the case does not test the search: {at_once}"
        );
    }

    #[test]
    fn the_same_epochs_give_the_same_map() {
        let fly = || {
            let c = fly_chain(7, 60.0, DropModel::AtTheFix, Some(JointSettings::default()));
            (c.rms, c.far, c.far_nees)
        };
        assert_eq!(fly(), fly());
    }

    #[test]
    fn the_covariance_shrinks_as_ranges_come_in_and_the_window_stays_bounded() {
        let s = [(1u16, v2(0.0, 0.0)), (2, v2(10.0, 0.0)), (3, v2(0.0, 10.0))];
        let drop = v2(10.0, 10.0);
        let cov0 = Matrix2::identity() * 0.04;
        let mut est = JointEstimator::new(JointSettings::default());
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = Normal::new(0.0, 0.03).unwrap();
        let truth = drop + v2(0.15, -0.1);
        let mut first_trace = None;
        let mut last = None;
        for k in 0..200 {
            let a = k as f64 * 0.05;
            let p = v2(5.0 + 3.0 * a.cos(), 5.0 + 3.0 * a.sin());
            let mut rs: Vec<JointRange> = s
                .iter()
                .map(|(id, q)| JointRange {
                    id: *id,
                    range_m: (q - p).norm() + n.sample(&mut rng),
                    sigma_m: 0.03,
                })
                .collect();
            rs.push(JointRange {
                id: 9,
                range_m: (truth - p).norm() + n.sample(&mut rng),
                sigma_m: 0.03,
            });
            let u = est.update(k as f64 * 0.1, p, None, &rs, |id| {
                s.iter()
                    .find(|q| q.0 == id)
                    .map(|q| AnchorInfo::Surveyed(q.1))
                    .or((id == 9).then_some(AnchorInfo::Dropped {
                        position: drop,
                        covariance: cov0,
                        independent: true,
                    }))
            });
            let e = u.active[0];
            first_trace.get_or_insert(e.covariance.trace());
            last = Some(e);
            assert!(est.unknowns() <= 2 * (10 + 1));
        }
        let e = last.unwrap();
        assert!(
            e.covariance.trace() < 0.05 * first_trace.unwrap(),
            "{} vs {}",
            e.covariance.trace(),
            first_trace.unwrap()
        );
        let err = (e.position - truth).norm();
        // 200 epochs of a 3 cm range from a circle around it: a few millimetres, and within
        // 3 sigma of its own covariance.
        assert!(err < 0.02, "error {err}");
        assert!(
            err < 3.0 * e.covariance.trace().sqrt(),
            "error {err} cov {}",
            e.covariance
        );
    }

    #[test]
    fn a_velocity_moves_the_positions_its_way_against_weak_ranges() {
        // Ranges as from a drone standing still, but with a sigma of 1 m; the autopilot says
        // it moves east at 1 m/s. With the velocity the window's positions spread east
        // (0.1 m per epoch, the motion factor's sigma 0.08 m), without it they stay put.
        let w = [
            (1u16, v2(0.0, 0.0)),
            (2, v2(0.0, 8.0)),
            (3, v2(12.0, 0.0)),
            (4, v2(12.0, 8.0)),
        ];
        let info = |q: u16| {
            w.iter()
                .find(|a| a.0 == q)
                .map(|a| AnchorInfo::Surveyed(a.1))
        };
        let p = v2(5.0, 3.0);
        let rs: Vec<JointRange> = w
            .iter()
            .map(|(id, a)| JointRange {
                id: *id,
                range_m: (a - p).norm(),
                sigma_m: 1.0,
            })
            .collect();
        let spread = |velocity: Option<Vec2>| {
            let mut est = JointEstimator::new(JointSettings::default());
            let mut last = p;
            for k in 0..10 {
                last = est.update(k as f64 * 0.1, p, velocity, &rs, info).position;
            }
            // The oldest position of the window against the newest.
            let oldest = est.epochs.front().map_or(p, |e| e.p);
            (last - oldest).x
        };
        let moving = spread(Some(v2(1.0, 0.0)));
        let still = spread(None);
        assert!(moving > 0.5, "with the velocity: {moving}");
        assert!(still.abs() < 0.05, "without: {still}");
    }

    #[test]
    fn unheard_anchors_stay_in_the_estimate_up_to_keep_anchors_the_longest_unheard_frozen() {
        // Three dropped anchors heard once each, in turn, then never again: with room for
        // two, only the one unheard the longest is frozen (once the window has lost its
        // range); the other two stay active.
        let s = [(1u16, v2(0.0, 0.0)), (2, v2(10.0, 0.0)), (3, v2(0.0, 10.0))];
        let drops = [
            (7u16, v2(10.0, 10.0)),
            (8, v2(-4.0, 6.0)),
            (9, v2(6.0, -5.0)),
        ];
        let mut est = JointEstimator::new(JointSettings {
            keep_anchors: 2,
            ..JointSettings::default()
        });
        let info = |id: u16| {
            s.iter()
                .find(|q| q.0 == id)
                .map(|q| AnchorInfo::Surveyed(q.1))
                .or_else(|| {
                    drops
                        .iter()
                        .find(|d| d.0 == id)
                        .map(|d| AnchorInfo::Dropped {
                            position: d.1,
                            covariance: Matrix2::identity() * 0.04,
                            independent: true,
                        })
                })
        };
        let p = v2(4.0, 4.0);
        let rs = |extra: Option<(u16, Vec2)>| -> Vec<JointRange> {
            s.iter()
                .chain(extra.iter())
                .map(|(id, q)| JointRange {
                    id: *id,
                    range_m: (q - p).norm(),
                    sigma_m: 0.03,
                })
                .collect()
        };
        let mut frozen = Vec::new();
        for k in 0..30 {
            let u = est.update(k as f64 * 0.1, p, None, &rs(drops.get(k).copied()), info);
            frozen.extend(u.frozen.iter().map(|e| (k, e.id)));
            // Beyond keep_anchors only while the window still hears them all.
            assert!(est.unknowns() <= 2 * (10 + 3), "{}", est.unknowns());
        }
        // Anchor 7's range leaves the window with the 11th epoch after it (k = 10); by then
        // 8 and 9 are active too, one more than there is room for.
        assert_eq!(frozen, vec![(10, 7)]);
        assert_eq!(est.active_ids(), vec![8, 9]);
        assert_eq!(est.unknowns(), 2 * (10 + 2));
    }

    #[test]
    fn an_anchor_out_of_the_window_is_frozen_and_heard_again_reactivated() {
        let s = [(1u16, v2(0.0, 0.0)), (2, v2(10.0, 0.0)), (3, v2(0.0, 10.0))];
        let mut est = JointEstimator::new(JointSettings {
            keep_anchors: 0,
            ..JointSettings::default()
        });
        let info = |id: u16| {
            s.iter()
                .find(|q| q.0 == id)
                .map(|q| AnchorInfo::Surveyed(q.1))
                .or((id == 9).then_some(AnchorInfo::Dropped {
                    position: v2(10.0, 10.0),
                    covariance: Matrix2::identity() * 0.04,
                    independent: true,
                }))
        };
        let p = v2(4.0, 4.0);
        let rs = |with9: bool| -> Vec<JointRange> {
            let mut v: Vec<JointRange> = s
                .iter()
                .map(|(id, q)| JointRange {
                    id: *id,
                    range_m: (q - p).norm(),
                    sigma_m: 0.03,
                })
                .collect();
            if with9 {
                v.push(JointRange {
                    id: 9,
                    range_m: (v2(10.0, 10.0) - p).norm(),
                    sigma_m: 0.03,
                });
            }
            v
        };
        let mut t = 0.0;
        let u = est.update(t, p, None, &rs(true), info);
        assert_eq!(u.active.len(), 1);
        let mut frozen_at = None;
        for k in 1..=20 {
            t += 0.1;
            let u = est.update(t, p, None, &rs(false), info);
            if !u.frozen.is_empty() {
                assert_eq!(u.frozen[0].id, 9);
                frozen_at = Some(k);
                assert!(u.active.is_empty());
            }
        }
        // Window of 10: the range of epoch 0 leaves with the 11th epoch.
        assert_eq!(frozen_at, Some(10));
        assert!(est.active_ids().is_empty());
        let u = est.update(t + 0.1, p, None, &rs(true), info);
        assert_eq!(est.active_ids(), vec![9]);
        assert!((u.active[0].position - v2(10.0, 10.0)).norm() < 0.01);
    }

    #[test]
    fn settings_name_the_bad_key() {
        let s = JointSettings {
            window: 1,
            ..Default::default()
        };
        assert_eq!(s.validate().unwrap_err().0, "window");
        let s = JointSettings {
            huber_k: f64::NAN,
            ..Default::default()
        };
        assert_eq!(s.validate().unwrap_err().0, "huber_k");
        assert!(JointSettings::default().validate().is_ok());
    }
}
