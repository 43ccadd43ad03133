//! The anchor map: surveyed anchors and every dropped one, keyed by DWM1001 short address,
//! with the believed position the estimators use and, for dropped anchors, the estimation of
//! their constant offset from later positions (paper section IV-B).

use crate::math::geometry::Vec2;
use crate::math::offset::{LmOptions, OffsetError, OffsetObservation, estimate_offset_lm};
use crate::math::ranging::RangeCalibration;
use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};

/// Format a short address as the DWM1001 prints it: 4 upper-case hex digits.
pub fn fmt_id(id: u16) -> String {
    format!("{id:04X}")
}

/// Parse 4 hex digits.
pub fn parse_id(s: &str) -> Option<u16> {
    (s.len() == 4)
        .then(|| u16::from_str_radix(s, 16).ok())
        .flatten()
}

/// Settings of the offset estimation of dropped anchors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OffsetSettings {
    /// Estimate and apply offsets at all (section IV-B). The daemon turns it off by default:
    /// see `ranging.offset_correction` in the README.
    pub enabled: bool,
    /// Ranges averaged into one observation (the paper uses 10).
    pub ranges_per_position: u32,
    /// Observations (later positions) per estimate, at least 3.
    pub positions: usize,
    /// Least distance between the positions of two observations, metres.
    pub min_spacing_m: f64,
    /// Estimated offsets larger than this are rejected as implausible, metres.
    pub max_offset_m: f64,
    /// Estimates tried before the anchor is left uncorrected.
    pub max_attempts: u32,
    /// Least spread of the bearings from the anchor to the observation positions, degrees.
    /// Positions on one line through the anchor (a straight flight past it) leave the offset
    /// across that line unobservable; the estimate waits until the geometry allows it.
    pub min_bearing_spread_deg: f64,
    /// Observations kept (oldest dropped first) while waiting for the geometry.
    pub max_observations: usize,
    /// An estimate whose squared Mahalanobis distance from 0 under the drop covariance Xi
    /// exceeds this is refused: the drop error is Xi-distributed, so a larger "offset" is the
    /// estimator's own noise (chi-square, 2 degrees of freedom: 13.8 is the 99.9 % quantile).
    pub max_mahalanobis2: f64,
}

impl Default for OffsetSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            ranges_per_position: 10,
            positions: 3,
            min_spacing_m: 2.0,
            max_offset_m: 1.0,
            max_attempts: 5,
            min_bearing_spread_deg: 30.0,
            max_observations: 8,
            max_mahalanobis2: 13.8,
        }
    }
}

/// Where a dropped anchor's offset estimation stands.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum OffsetStatus {
    /// Observations still being collected.
    Collecting { observations: usize },
    /// Estimated and applied.
    Corrected {
        delta: [f64; 2],
        iterations: u32,
        cost: f64,
    },
    /// Given up; the drop estimate stays in use.
    Failed { reason: String },
    /// Estimated jointly from every range to it ([`super::joint`]): the position in use is the
    /// estimator's, with its marginal covariance in [`Dropped::map_covariance`].
    Joint,
}

/// A dropped anchor's history.
#[derive(Debug, Clone, PartialEq)]
pub struct Dropped {
    /// Mission time of the drop, seconds.
    pub t: f64,
    /// The drone's estimate at the drop: the anchor's first believed position.
    pub estimate: Vec2,
    /// Covariance of that estimate (Xi at the drop), m^2.
    pub covariance: Matrix2<f64>,
    /// Estimation state.
    pub status: OffsetStatus,
    /// One of several new ids heard together after one release ([`super::binding`]): not
    /// bound to the drop, kept at the drop estimate with the binding gate in its covariance
    /// so that fusion can use its ranges (the tag spends one of its 4 on it regardless).
    pub ambiguous: bool,
    /// The covariance of the position in use when an estimator other than the drop gave it
    /// (the joint estimator's marginal), m^2; `None`: the drop covariance holds.
    pub map_covariance: Option<Matrix2<f64>>,
    /// The drop estimate came from fixes on surveyed anchors only, so its error is its own,
    /// not the estimated map's (the joint estimator may take it as an independent prior).
    /// Not persisted: a restored anchor is taken as made with the map.
    pub independent: bool,
    attempts: u32,
    block_pos: Vec2,
    block_pos2: f64,
    block_range2: f64,
    block_n: u32,
    observations: Vec<OffsetObservation>,
}

impl Dropped {
    /// A dropped anchor's record as persisted: the drop time and estimate, its covariance and
    /// the estimation status. Observations are not persisted: an anchor still collecting
    /// starts collecting again (a failed one stays failed).
    pub fn restored(
        t: f64,
        estimate: Vec2,
        covariance: Matrix2<f64>,
        status: OffsetStatus,
    ) -> Self {
        let status = match status {
            OffsetStatus::Collecting { .. } => OffsetStatus::Collecting { observations: 0 },
            s => s,
        };
        Self {
            t,
            estimate,
            covariance,
            status,
            ambiguous: false,
            map_covariance: None,
            independent: false,
            attempts: 0,
            block_pos: Vec2::zeros(),
            block_pos2: 0.0,
            block_range2: 0.0,
            block_n: 0,
            observations: Vec::new(),
        }
    }
}

impl Dropped {
    /// The covariance of the position in use: the estimator's when it gave one, else the drop's.
    pub fn position_covariance(&self) -> Matrix2<f64> {
        self.map_covariance.unwrap_or(self.covariance)
    }
}

/// One anchor of the map.
#[derive(Debug, Clone, PartialEq)]
pub struct Anchor {
    /// Short address.
    pub id: u16,
    /// The position the estimators use, map frame, metres.
    pub position: Vec2,
    /// Height above the anchors' plane, metres.
    pub z: f64,
    /// Per-anchor ranging calibration, if surveyed.
    pub calibration: Option<RangeCalibration>,
    /// `Some` for anchors the drone dropped.
    pub dropped: Option<Dropped>,
}

impl Anchor {
    /// True for a dropped anchor whose offset is not (yet) corrected.
    pub fn uncorrected(&self) -> bool {
        self.dropped
            .as_ref()
            .is_some_and(|d| !matches!(d.status, OffsetStatus::Corrected { .. }))
    }
}

/// What an offset observation step produced.
#[derive(Debug, Clone, PartialEq)]
pub enum OffsetUpdate {
    /// Nothing decided yet.
    Pending,
    /// The offset was estimated and the anchor moved to a_hat - delta.
    Corrected {
        id: u16,
        delta: Vec2,
        iterations: u32,
    },
    /// An estimate was rejected; collection goes on unless attempts ran out.
    Rejected {
        id: u16,
        reason: String,
        final_: bool,
    },
}

/// The anchor map.
#[derive(Debug, Clone, Default)]
pub struct AnchorMap {
    anchors: Vec<Anchor>,
}

impl AnchorMap {
    /// A map of surveyed anchors `(id, position, z)`.
    pub fn surveyed(items: impl IntoIterator<Item = (u16, Vec2, f64)>) -> Self {
        Self {
            anchors: items
                .into_iter()
                .map(|(id, position, z)| Anchor {
                    id,
                    position,
                    z,
                    calibration: None,
                    dropped: None,
                })
                .collect(),
        }
    }

    /// Every anchor, surveyed first, then dropped in drop order.
    pub fn anchors(&self) -> &[Anchor] {
        &self.anchors
    }

    /// Believed positions, in the order of [`AnchorMap::anchors`].
    pub fn positions(&self) -> Vec<Vec2> {
        self.anchors.iter().map(|a| a.position).collect()
    }

    /// Index of the anchor with short address `id`.
    pub fn index_of(&self, id: u16) -> Option<usize> {
        self.anchors.iter().position(|a| a.id == id)
    }

    /// Number of anchors.
    pub fn len(&self) -> usize {
        self.anchors.len()
    }

    /// True when the map is empty.
    pub fn is_empty(&self) -> bool {
        self.anchors.is_empty()
    }

    /// Record a drop: the anchor is believed at the drone's estimate `estimate`.
    pub fn add_dropped(
        &mut self,
        id: u16,
        t: f64,
        estimate: Vec2,
        covariance: Matrix2<f64>,
        z: f64,
    ) {
        self.anchors.push(Anchor {
            id,
            position: estimate,
            z,
            calibration: None,
            dropped: Some(Dropped::restored(
                t,
                estimate,
                covariance,
                OffsetStatus::Collecting { observations: 0 },
            )),
        });
    }

    /// Mark dropped anchor `id`'s drop estimate as made from surveyed anchors only
    /// ([`Dropped::independent`]).
    pub fn set_independent(&mut self, id: u16) {
        if let Some(d) = self.dropped_mut(id) {
            d.independent = true;
        }
    }

    /// Mark dropped anchor `id` as one of an ambiguous release ([`Dropped::ambiguous`]).
    pub fn set_ambiguous(&mut self, id: u16) {
        if let Some(d) = self.dropped_mut(id) {
            d.ambiguous = true;
        }
    }

    fn dropped_mut(&mut self, id: u16) -> Option<&mut Dropped> {
        self.anchors
            .iter_mut()
            .find(|a| a.id == id)
            .and_then(|a| a.dropped.as_mut())
    }

    /// Give anchor `from` the short address `to` (a listed spare that answers to another
    /// address). False when `from` is not in the map or `to` already is.
    pub fn rename(&mut self, from: u16, to: u16) -> bool {
        if self.index_of(to).is_some() {
            return false;
        }
        match self.anchors.iter_mut().find(|a| a.id == from) {
            Some(a) => {
                a.id = to;
                true
            }
            None => false,
        }
    }

    /// Set the ranging calibration of anchor `index`.
    pub fn set_calibration(&mut self, index: usize, cal: RangeCalibration) {
        self.anchors[index].calibration = Some(cal);
    }

    /// Add a surveyed anchor (e.g. the drone itself after landing and switching its DWM1001
    /// to anchor mode). An anchor with the same short address is replaced.
    pub fn add_surveyed(&mut self, id: u16, position: Vec2, z: f64) {
        self.anchors.retain(|a| a.id != id);
        self.anchors.push(Anchor {
            id,
            position,
            z,
            calibration: None,
            dropped: None,
        });
    }

    /// Restore a dropped anchor from persisted state (daemon restart).
    pub fn restore_dropped(&mut self, id: u16, dropped: Dropped, position: Vec2, z: f64) {
        self.anchors.push(Anchor {
            id,
            position,
            z,
            calibration: None,
            dropped: Some(dropped),
        });
    }

    /// Set a dropped anchor's position and covariance from the joint estimator; `false` for an
    /// id that is not a dropped anchor of the map.
    pub fn set_joint_estimate(
        &mut self,
        id: u16,
        position: Vec2,
        covariance: Matrix2<f64>,
    ) -> bool {
        let Some(a) = self.anchors.iter_mut().find(|a| a.id == id) else {
            return false;
        };
        let Some(d) = a.dropped.as_mut() else {
            return false;
        };
        a.position = position;
        d.map_covariance = Some(covariance);
        d.status = OffsetStatus::Joint;
        true
    }

    /// Feed one epoch's observation of anchor `index`: the drone position estimated without it
    /// and the horizontal range to it. Estimates the offset once enough spread observations
    /// are in.
    pub fn observe_offset(
        &mut self,
        index: usize,
        position: Vec2,
        range_m: f64,
        settings: &OffsetSettings,
    ) -> OffsetUpdate {
        let a = &mut self.anchors[index];
        let id = a.id;
        let Some(d) = a.dropped.as_mut() else {
            return OffsetUpdate::Pending;
        };
        if !matches!(d.status, OffsetStatus::Collecting { .. }) {
            return OffsetUpdate::Pending;
        }
        d.block_pos += position;
        d.block_pos2 += position.norm_squared();
        d.block_range2 += range_m * range_m;
        d.block_n += 1;
        if d.block_n < settings.ranges_per_position {
            return OffsetUpdate::Pending;
        }
        // The drone moves during a block. mean(rho^2) = |p_bar - a|^2 + mean|p - p_bar|^2
        // exactly, so subtracting the positions' scatter gives the squared range at the mean
        // position with no error from the motion (averaging rho itself would be biased).
        let n = f64::from(d.block_n);
        let mean = d.block_pos / n;
        let scatter = (d.block_pos2 / n - mean.norm_squared()).max(0.0);
        let obs = OffsetObservation {
            position: mean,
            range_m: (d.block_range2 / n - scatter).max(0.0).sqrt(),
            samples: d.block_n,
        };
        d.block_pos = Vec2::zeros();
        d.block_pos2 = 0.0;
        d.block_range2 = 0.0;
        d.block_n = 0;
        if d.observations
            .iter()
            .any(|o| (o.position - obs.position).norm() < settings.min_spacing_m)
        {
            return OffsetUpdate::Pending;
        }
        d.observations.push(obs);
        if d.observations.len() > settings.max_observations.max(3) {
            d.observations.remove(0);
        }
        d.status = OffsetStatus::Collecting {
            observations: d.observations.len(),
        };
        if d.observations.len() < settings.positions.max(3)
            || bearing_spread(d.estimate, &d.observations)
                < settings.min_bearing_spread_deg.to_radians()
        {
            return OffsetUpdate::Pending;
        }
        let result = estimate_offset_lm(d.estimate, &d.observations, &LmOptions::default());
        let m2 = |delta: Vec2| {
            d.covariance
                .try_inverse()
                .map_or(0.0, |inv| (delta.transpose() * inv * delta)[(0, 0)])
        };
        let verdict = match result {
            Ok(e) if e.converged() && m2(e.delta) > settings.max_mahalanobis2 => Err(format!(
                "offset {:.2} m is implausible for the drop covariance (Mahalanobis^2 {:.1} > {:.1})",
                e.delta.norm(),
                m2(e.delta),
                settings.max_mahalanobis2
            )),
            Ok(e) if e.converged() && e.delta.norm() <= settings.max_offset_m => Ok(e),
            Ok(e) if !e.converged() => Err("LM did not converge".to_string()),
            Ok(e) => Err(format!(
                "offset {:.2} m exceeds max_offset_m {:.2}",
                e.delta.norm(),
                settings.max_offset_m
            )),
            Err(OffsetError::Degenerate) => Err("positions collinear with the anchor".into()),
            Err(e) => Err(e.to_string()),
        };
        match verdict {
            Ok(e) => {
                d.status = OffsetStatus::Corrected {
                    delta: [e.delta.x, e.delta.y],
                    iterations: e.iterations,
                    cost: e.cost,
                };
                a.position = e.corrected(d.estimate);
                OffsetUpdate::Corrected {
                    id,
                    delta: e.delta,
                    iterations: e.iterations,
                }
            }
            Err(reason) => {
                d.attempts += 1;
                d.observations.remove(0);
                let final_ = d.attempts >= settings.max_attempts;
                if final_ {
                    d.status = OffsetStatus::Failed {
                        reason: reason.clone(),
                    };
                } else {
                    d.status = OffsetStatus::Collecting {
                        observations: d.observations.len(),
                    };
                }
                OffsetUpdate::Rejected { id, reason, final_ }
            }
        }
    }
}

/// The bearing spread of `obs` seen from `anchor`, radians, from the smallest eigenvalue of
/// the mean of u u^T over the unit bearings u: 0 when they are collinear, and for two bearings
/// at +-a it is sin^2(a), so the spread reported is 2 asin(sqrt(lambda_min)).
fn bearing_spread(anchor: Vec2, obs: &[OffsetObservation]) -> f64 {
    let mut m = Matrix2::<f64>::zeros();
    let mut n = 0.0;
    for o in obs {
        if let Some(u) = (o.position - anchor).try_normalize(1e-9) {
            m += u * u.transpose();
            n += 1.0;
        }
    }
    if n < 2.0 {
        return 0.0;
    }
    m /= n;
    let tr = m.trace();
    let det = m.determinant();
    let lambda_min = (0.5 * tr - (0.25 * tr * tr - det).max(0.0).sqrt()).max(0.0);
    // Two bearings at +-a give lambda_min = sin^2(a): the spread is 2a.
    2.0 * lambda_min.sqrt().min(1.0).asin()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    #[test]
    fn ids_round_trip() {
        assert_eq!(fmt_id(0x0ca8), "0CA8");
        assert_eq!(parse_id("0CA8"), Some(0x0ca8));
        assert_eq!(parse_id("0ca8"), Some(0x0ca8));
        assert_eq!(parse_id("CA8"), None);
        assert_eq!(parse_id("XYZW"), None);
    }

    #[test]
    fn bearing_spread_of_simple_layouts() {
        let a = v2(0.0, 0.0);
        let o = |x: f64, y: f64| OffsetObservation {
            position: v2(x, y),
            range_m: 1.0,
            samples: 1,
        };
        let line = [o(1.0, 0.0), o(2.0, 0.0), o(-3.0, 0.0)];
        assert!(bearing_spread(a, &line) < 1e-9);
        let right = [o(1.0, 0.0), o(0.0, 1.0)];
        assert!((bearing_spread(a, &right).to_degrees() - 90.0).abs() < 1e-9);
        let sixty = [o(1.0, 0.0), o(0.5, 3f64.sqrt() / 2.0)];
        assert!((bearing_spread(a, &sixty).to_degrees() - 60.0).abs() < 1e-9);
    }

    #[test]
    fn waits_while_positions_are_collinear_with_the_anchor() {
        let mut map = AnchorMap::surveyed([(1, v2(0.0, 0.0), 0.0)]);
        let truth = v2(20.0, 0.0);
        map.add_dropped(
            0xD001,
            1.0,
            truth + v2(0.1, 0.1),
            Matrix2::identity() * 0.01,
            0.0,
        );
        let s = OffsetSettings::default();
        for k in 0..100 {
            let p = v2(-0.2 * k as f64, 0.0);
            assert_eq!(
                map.observe_offset(1, p, (p - truth).norm(), &s),
                OffsetUpdate::Pending
            );
        }
    }

    #[test]
    fn offset_is_estimated_from_spread_blocks() {
        let mut map = AnchorMap::surveyed([(1, v2(0.0, 0.0), 0.0)]);
        let truth = v2(20.0, 8.0);
        let delta = v2(0.1, -0.05);
        map.add_dropped(0xD001, 1.0, truth + delta, Matrix2::identity() * 0.01, 0.0);
        let s = OffsetSettings::default();
        let mut update = OffsetUpdate::Pending;
        // Fly along y = 0 from x = 10, one epoch every 0.21 m.
        for k in 0..200 {
            let p = v2(10.0 + 0.21 * k as f64, 0.0);
            update = map.observe_offset(1, p, (p - truth).norm(), &s);
            if update != OffsetUpdate::Pending {
                break;
            }
        }
        match update {
            OffsetUpdate::Corrected { id, delta: d, .. } => {
                assert_eq!(id, 0xD001);
                assert!((d - delta).norm() < 1e-6, "{d:?}");
            }
            other => panic!("{other:?}"),
        }
        assert!((map.anchors()[1].position - truth).norm() < 1e-6);
        assert!(!map.anchors()[1].uncorrected());
    }
}
