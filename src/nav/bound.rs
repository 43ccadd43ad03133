//! The Cramer-Rao bound of a map of dropped anchors, for one flight's geometry (issue 13).
//!
//! What any unbiased estimator of the dropped anchors can reach from the information the
//! daemon's default estimator uses: every range the tag measured (at its true position, to
//! the anchors it really ranged, with the calibration's sigma after the bias correction) and
//! each release (the module lands where the drone is). The tag's position at each epoch is
//! unknown (no motion model: the autopilot's velocity is off by default, and the estimator's
//! random walk is a prior, not a measurement), the surveyed anchors are known, and so are the
//! heights. The information over (p_1..p_n, a_1..a_m) is sparse: each position meets only
//! the anchors of its epoch, so each is eliminated on its own (the Schur complement of its
//! 2x2 block, with the pseudo-inverse where one range leaves it rank 1), leaving a dense
//! 2m x 2m information over the anchors, whose inverse is the bound.
//!
//! A release is tied to the epoch nearest to it in time: the anchor's position is that
//! epoch's tag position plus the drone's true displacement since, known to the bound. That is
//! more than the daemon knows (it does not know the displacement over the fraction of a
//! second between the release and that epoch), so the result stays a lower bound: any
//! estimator's error, in expectation, is at least this, and the daemon's may be compared with
//! it. A release with no epoch within `RELEASE_TIE_S` of it ties to nothing (its position at
//! that moment is measured by no range, so the tie carries no information without a motion
//! model).
//!
//! Sans-IO and deterministic. The cost is O(n k^2 + m^3) for n epochs of k ranges and m
//! anchors: a 300 m tunnel flight (4,000 epochs, 28 anchors) takes well under a millisecond.

use nalgebra::{DMatrix, Matrix2};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// A release more than this from every epoch, seconds, is tied to none.
pub const RELEASE_TIE_S: f64 = 0.15;

/// Draws behind [`rms_quantile`], and their fixed seed (the quantile is deterministic).
const QUANTILE_DRAWS: usize = 100_000;
const QUANTILE_SEED: u64 = 0x6a6e_7064;

/// One measurement epoch of the tag: where it truly was and which anchors it ranged.
#[derive(Debug, Clone, PartialEq)]
pub struct RangedEpoch {
    /// Time, seconds.
    pub t: f64,
    /// True tag position, map x, y and height, metres.
    pub tag: [f64; 3],
    /// Short addresses of the anchors ranged (line-of-sight ranges only).
    pub ids: Vec<u16>,
}

/// The bound: each dropped anchor's 2x2 covariance bound, in the order asked.
#[derive(Debug, Clone, PartialEq)]
pub struct MapBound {
    /// (address, covariance bound); infinite where nothing measured the anchor.
    pub anchors: Vec<(u16, Matrix2<f64>)>,
    /// Every epoch whose position the flight determines (at least two independent ranges, no
    /// unbounded anchor among them).
    pub positions: Vec<PositionBound>,
    /// The anchors' joint covariance bound, 2m x 2m over (x, y) of each anchor in the order
    /// of `anchors`: the pseudo-inverse of their information (rows of an unbounded anchor
    /// carry only what was measured of it).
    pub joint: DMatrix<f64>,
}

impl MapBound {
    /// The bound of one anchor.
    pub fn of(&self, id: u16) -> Option<&Matrix2<f64>> {
        self.anchors.iter().find(|(a, _)| *a == id).map(|(_, c)| c)
    }

    /// The RMS map error the bound allows over `ids` (every anchor of the bound when empty):
    /// the root of the mean trace, metres; infinite if one of them is unmeasured, NaN with
    /// no anchor.
    pub fn rms_m(&self, ids: &[u16]) -> f64 {
        let picked = self.picked(ids);
        if picked.is_empty() {
            return f64::NAN;
        }
        let sum: f64 = picked.iter().map(|&j| self.anchors[j].1.trace()).sum();
        (sum / picked.len() as f64).sqrt()
    }

    /// Indices in `anchors` of the addresses `ids` (every anchor when empty).
    fn picked(&self, ids: &[u16]) -> Vec<usize> {
        (0..self.anchors.len())
            .filter(|&j| ids.is_empty() || ids.contains(&self.anchors[j].0))
            .collect()
    }

    /// The `p`-quantile of the RMS map error over `ids` (every anchor when empty) that an
    /// efficient estimator draws in one flight: the error is one draw of N(0, C) over those
    /// anchors, so its mean square spreads as a weighted chi-square whose weights are C's
    /// eigenvalues (few and unequal where a common mode, the chain's rotation, dominates;
    /// many and alike where each anchor is fixed on its own). Infinite if one of them is
    /// unmeasured, NaN with no anchor.
    pub fn rms_quantile_m(&self, ids: &[u16], p: f64) -> f64 {
        let picked = self.picked(ids);
        if picked.is_empty() {
            return f64::NAN;
        }
        if picked
            .iter()
            .any(|&j| !self.anchors[j].1.trace().is_finite())
        {
            return f64::INFINITY;
        }
        let k = 2 * picked.len();
        let sub = DMatrix::from_fn(k, k, |r, c| {
            self.joint[(2 * picked[r / 2] + r % 2, 2 * picked[c / 2] + c % 2)]
        });
        let modes: Vec<f64> = sub
            .symmetric_eigen()
            .eigenvalues
            .iter()
            .map(|l| l / picked.len() as f64)
            .collect();
        rms_quantile(&modes, p)
    }

    /// The anchors' joint bound's square root: L with C = L L^T (C's negative rounding
    /// clamped to zero).
    fn joint_root(&self) -> DMatrix<f64> {
        let e = self.joint.clone().symmetric_eigen();
        let mut l = e.eigenvectors;
        for (i, mu) in e.eigenvalues.iter().enumerate() {
            l.column_mut(i).scale_mut(mu.max(0.0).sqrt());
        }
        l
    }

    /// The RMS position error the bound allows at the fixes made at `times` (each matched to
    /// the latest epoch at or before it, within `max_age_s`; unmatched times and epochs the
    /// flight does not determine are skipped), NaN with none. Matched to the fixes, not
    /// over every epoch: the daemon makes no fix from an epoch of 2 ranges, whose bound is
    /// large.
    pub fn position_rms_at(
        &self,
        times: impl IntoIterator<Item = f64>,
        max_age_s: f64,
    ) -> PositionRms {
        let (mut total, mut fix, mut n) = (0.0, 0.0, 0usize);
        // The map's part of the fixes' mean square error, as a quadratic form over the
        // anchors' errors: sum over the fixes of G^T G (G each fix's gain on the anchors).
        let dim = self.joint.nrows();
        let mut form = DMatrix::<f64>::zeros(dim, dim);
        for t in times {
            let k = self.positions.partition_point(|p| p.t <= t);
            if let Some(p) = k.checked_sub(1).map(|k| &self.positions[k])
                && t - p.t <= max_age_s
            {
                total += p.covariance.trace();
                fix += p.fix_alone.trace();
                n += 1;
                for (a, ga) in &p.map_gain {
                    for (b, gb) in &p.map_gain {
                        let add = ga.transpose() * gb;
                        let mut view = form.fixed_view_mut::<2, 2>(2 * a, 2 * b);
                        view += add;
                    }
                }
            }
        }
        let map_modes = if n == 0 || dim == 0 {
            Vec::new()
        } else {
            let l = self.joint_root();
            (l.transpose() * form * l / n as f64)
                .symmetric_eigen()
                .eigenvalues
                .iter()
                .copied()
                .collect()
        };
        let rms = |s: f64| {
            if n == 0 {
                f64::NAN
            } else {
                (s / n as f64).sqrt()
            }
        };
        PositionRms {
            total_m: rms(total),
            fix_m: rms(fix),
            fixes: n,
            map_modes,
        }
    }
}

/// The bound of the tag's position at one epoch.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionBound {
    /// Epoch time, seconds.
    pub t: f64,
    /// The marginal of the whole flight's information (a smoother's bound, so also one of
    /// any estimate made with the data up to that epoch).
    pub covariance: Matrix2<f64>,
    /// The epoch's ranges alone with the anchors known: the fix's own noise, without the
    /// map's (the part an estimate in its own map shows).
    pub fix_alone: Matrix2<f64>,
    /// How the anchors' errors move the position: (anchor index in `MapBound::anchors`,
    /// G_j), the position's error the sum of G_j times anchor j's (-H_pp^-1 H_pa_j; the
    /// identity on the anchor a release ties the epoch to).
    pub map_gain: Vec<(usize, Matrix2<f64>)>,
}

/// The RMS of the position bound over a set of fixes, metres.
#[derive(Debug, Clone, PartialEq)]
pub struct PositionRms {
    /// The whole bound.
    pub total_m: f64,
    /// The fixes' own noise (the ranges of each epoch alone).
    pub fix_m: f64,
    /// Fixes matched.
    pub fixes: usize,
    /// The principal variances of the map's share of the fixes' mean square error (one
    /// flight draws the map once, so that share is a weighted chi-square of these), m^2.
    pub map_modes: Vec<f64>,
}

impl PositionRms {
    /// The map's share: what the anchors' uncertainty adds, common to many fixes.
    pub fn map_m(&self) -> f64 {
        (self.total_m.powi(2) - self.fix_m.powi(2)).max(0.0).sqrt()
    }

    /// The `p`-quantile of the map's share over the flight, metres (NaN with no fix).
    pub fn map_quantile_m(&self, p: f64) -> f64 {
        if self.fixes == 0 {
            return f64::NAN;
        }
        rms_quantile(&self.map_modes, p)
    }
}

/// The `p`-quantile of the root of sum_i modes_i z_i^2, z_i independent standard normals:
/// the RMS of a Gaussian error with these principal variances (the mean square's weights),
/// by [`QUANTILE_DRAWS`] draws from a fixed seed, so deterministic. Modes below 1e-12 of the
/// largest (rounding) are left out; 0 with none.
pub fn rms_quantile(modes: &[f64], p: f64) -> f64 {
    let top = modes.iter().copied().fold(0.0, f64::max);
    let modes: Vec<f64> = modes.iter().copied().filter(|&l| l > 1e-12 * top).collect();
    if modes.is_empty() {
        return 0.0;
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(QUANTILE_SEED);
    let mut draws: Vec<f64> = (0..QUANTILE_DRAWS)
        .map(|_| {
            modes
                .iter()
                .map(|l| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    l * z * z
                })
                .sum::<f64>()
        })
        .collect();
    let k = ((p.clamp(0.0, 1.0) * QUANTILE_DRAWS as f64) as usize).min(QUANTILE_DRAWS - 1);
    draws.select_nth_unstable_by(k, f64::total_cmp);
    draws[k].sqrt()
}

/// A dropped anchor the bound estimates: its address, its true position, and its release
/// time (None: not tied to any epoch, e.g. a module whose release is unknown).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DroppedTruth {
    pub id: u16,
    pub pos: [f64; 3],
    pub released_at: Option<f64>,
}

/// The Cramer-Rao bound of the dropped anchors' plane positions. `known`: the anchors whose
/// positions are known (surveyed), true positions; `dropped`: the unknowns; `sigma_m`: the
/// range sigma after the bias correction. Ranges to an address in neither list are ignored.
pub fn map_bound(
    epochs: &[RangedEpoch],
    known: &[(u16, [f64; 3])],
    dropped: &[DroppedTruth],
    sigma_m: f64,
) -> MapBound {
    let m = dropped.len();
    let w = 1.0 / (sigma_m * sigma_m);
    // The epoch each release is tied to.
    let tie: Vec<Option<usize>> = dropped
        .iter()
        .map(|d| d.released_at.and_then(|t| nearest_epoch(epochs, t)))
        .collect();
    let mut tied_to: Vec<Option<usize>> = vec![None; epochs.len()];
    for (j, k) in tie.iter().enumerate() {
        if let Some(k) = *k {
            tied_to[k].get_or_insert(j);
        }
    }
    // Each epoch's gradient rows, used by both passes below.
    let rows: Vec<Vec<Row>> = epochs
        .iter()
        .zip(&tied_to)
        .map(|(e, tied)| epoch_rows(e, *tied, known, dropped))
        .collect();
    let mut info = DMatrix::<f64>::zeros(2 * m, 2 * m);
    for (rows, tied) in rows.iter().zip(&tied_to) {
        match *tied {
            // The tag's position is the tied anchor's: every range informs the anchors
            // directly (the tag's gradient goes to that anchor's columns).
            Some(jt) => {
                for (u, idx) in rows {
                    add_outer(
                        &mut info,
                        &range_gradient(u, (2 * jt, idx.map(|j| 2 * j))),
                        w,
                    );
                }
            }
            None => eliminate_position(rows, w, &mut info),
        }
    }
    // An anchor with a component in the information's null space (nothing measured it, or
    // one range only) is unbounded; the rest read the pseudo-inverse, which for them is the
    // inverse restricted to what the flight measured.
    let mut inv = DMatrix::<f64>::zeros(2 * m, 2 * m);
    let mut unbounded = vec![false; m];
    if m > 0 {
        let e = info.symmetric_eigen();
        let top = e.eigenvalues.max().max(0.0);
        for (i, &l) in e.eigenvalues.iter().enumerate() {
            let v = e.eigenvectors.column(i);
            if top > 0.0 && l > 1e-10 * top {
                inv += v * v.transpose() / l;
            } else {
                for (j, u) in unbounded.iter_mut().enumerate() {
                    *u |= v[2 * j].abs() > 1e-6 || v[2 * j + 1].abs() > 1e-6;
                }
            }
        }
    }
    let anchors = dropped
        .iter()
        .enumerate()
        .map(|(j, d)| {
            let c = if unbounded[j] {
                Matrix2::from_element(f64::INFINITY)
            } else {
                inv.fixed_view::<2, 2>(2 * j, 2 * j).into_owned()
            };
            (d.id, c)
        })
        .collect();
    // Each free position's marginal: H_pp^-1 + H_pp^-1 H_pa C H_ap H_pp^-1, C the anchors'
    // joint bound (the block inverse of the arrow-shaped information).
    let mut positions = Vec::new();
    for ((e, rows), tied) in epochs.iter().zip(&rows).zip(&tied_to) {
        let mut hpp = Matrix2::zeros();
        for (u, _) in rows {
            let u = nalgebra::Vector2::new(u[0], u[1]);
            hpp += w * u * u.transpose();
        }
        let hpp_inv = hpp
            .try_inverse()
            .filter(|_| hpp.determinant() > 1e-9 * w * w);
        if let Some(jt) = *tied {
            if let (false, Some(fix_alone)) = (unbounded[jt], hpp_inv) {
                positions.push(PositionBound {
                    t: e.t,
                    covariance: inv.fixed_view::<2, 2>(2 * jt, 2 * jt).into_owned(),
                    fix_alone,
                    map_gain: vec![(jt, Matrix2::identity())],
                });
            }
            continue;
        }
        let Some(hpp_inv) = hpp_inv else { continue };
        if rows.iter().any(|(_, j)| j.is_some_and(|j| unbounded[j])) {
            continue;
        }
        // H_pa C H_ap over the anchors of the epoch: H_pa_j = -w u u^T per range to a_j.
        let mut blocks: Vec<(usize, Matrix2<f64>)> = Vec::new();
        for (u, j) in rows {
            let Some(j) = j else { continue };
            let u = nalgebra::Vector2::new(u[0], u[1]);
            let b = -w * u * u.transpose();
            match blocks.iter_mut().find(|(a, _)| a == j) {
                Some((_, m)) => *m += b,
                None => blocks.push((*j, b)),
            }
        }
        let mut mid = Matrix2::zeros();
        for (a, ba) in &blocks {
            for (b, bb) in &blocks {
                mid += ba * inv.fixed_view::<2, 2>(2 * a, 2 * b) * bb.transpose();
            }
        }
        positions.push(PositionBound {
            t: e.t,
            covariance: hpp_inv + hpp_inv * mid * hpp_inv,
            fix_alone: hpp_inv,
            map_gain: blocks.iter().map(|(j, b)| (*j, -hpp_inv * b)).collect(),
        });
    }
    MapBound {
        anchors,
        positions,
        joint: inv,
    }
}

/// One range's gradient over the tag's plane position (a unit row scaled by the horizontal
/// share of the slant range) and the dropped anchor it reaches (None: a known one).
type Row = ([f64; 2], Option<usize>);

/// The rows of epoch `e`; the range to the anchor `tied` (released at this epoch) has no
/// bearing and is left out.
fn epoch_rows(
    e: &RangedEpoch,
    tied: Option<usize>,
    known: &[(u16, [f64; 3])],
    dropped: &[DroppedTruth],
) -> Vec<Row> {
    let mut rows = Vec::with_capacity(e.ids.len());
    for id in &e.ids {
        let (pos, idx) = if let Some(j) = dropped.iter().position(|d| d.id == *id) {
            (dropped[j].pos, Some(j))
        } else if let Some((_, p)) = known.iter().find(|(a, _)| a == id) {
            (*p, None)
        } else {
            continue;
        };
        if idx.is_some() && idx == tied {
            continue;
        }
        let d = ((e.tag[0] - pos[0]).powi(2)
            + (e.tag[1] - pos[1]).powi(2)
            + (e.tag[2] - pos[2]).powi(2))
        .sqrt();
        if d < 1e-9 {
            continue;
        }
        rows.push(([(e.tag[0] - pos[0]) / d, (e.tag[1] - pos[1]) / d], idx));
    }
    rows
}

/// One range's gradient over the unknowns: `u` on the tag's two columns from `tag`, and
/// `-u` on the anchor's two from `anchor` (None: a known anchor, no columns).
fn range_gradient(u: &[f64; 2], (tag, anchor): (usize, Option<usize>)) -> Vec<(usize, f64)> {
    let mut g = vec![(tag, u[0]), (tag + 1, u[1])];
    if let Some(a) = anchor {
        g.extend([(a, -u[0]), (a + 1, -u[1])]);
    }
    g
}

/// `h += w g g^T` for a sparse gradient `g` of (column, value).
fn add_outer(h: &mut DMatrix<f64>, g: &[(usize, f64)], w: f64) {
    for &(r, gr) in g {
        for &(c, gc) in g {
            h[(r, c)] += w * gr * gc;
        }
    }
}

/// The epoch nearest to `t`, within [`RELEASE_TIE_S`].
fn nearest_epoch(epochs: &[RangedEpoch], t: f64) -> Option<usize> {
    let k = epochs.partition_point(|e| e.t < t);
    [k.checked_sub(1), (k < epochs.len()).then_some(k)]
        .into_iter()
        .flatten()
        .min_by(|&a, &b| (epochs[a].t - t).abs().total_cmp(&(epochs[b].t - t).abs()))
        .filter(|&i| (epochs[i].t - t).abs() <= RELEASE_TIE_S)
}

/// Add one free-position epoch to the anchors' information: the ranges' information over
/// (p, a_j...) with p eliminated (H_aa - H_ap H_pp^+ H_pa).
fn eliminate_position(rows: &[Row], w: f64, info: &mut DMatrix<f64>) {
    let anchors: Vec<usize> = {
        let mut v: Vec<usize> = rows.iter().filter_map(|(_, j)| *j).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    if anchors.is_empty() {
        return;
    }
    let n = 2 + 2 * anchors.len();
    let mut h = DMatrix::<f64>::zeros(n, n);
    for (u, idx) in rows {
        let slot = idx.map(|j| 2 + 2 * anchors.iter().position(|a| *a == j).expect("listed"));
        add_outer(&mut h, &range_gradient(u, (0, slot)), w);
    }
    let hpp = Matrix2::new(h[(0, 0)], h[(0, 1)], h[(1, 0)], h[(1, 1)]);
    let hpp_pinv = pseudo_inverse(&hpp);
    let hap = h.view((2, 0), (n - 2, 2)).into_owned();
    let reduced = h.view((2, 2), (n - 2, n - 2)).into_owned() - &hap * hpp_pinv * hap.transpose();
    for (a, &ja) in anchors.iter().enumerate() {
        for (b, &jb) in anchors.iter().enumerate() {
            for (r, c) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                info[(2 * ja + r, 2 * jb + c)] += reduced[(2 * a + r, 2 * b + c)];
            }
        }
    }
}

/// The pseudo-inverse of a symmetric positive semi-definite 2x2 matrix.
fn pseudo_inverse(m: &Matrix2<f64>) -> Matrix2<f64> {
    let e = m.symmetric_eigen();
    let top = e.eigenvalues.max().max(0.0);
    let mut out = Matrix2::zeros();
    for i in 0..2 {
        let l = e.eigenvalues[i];
        if l > 1e-9 * top.max(1e-300) {
            let v = e.eigenvectors.column(i);
            out += v * v.transpose() / l;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn epoch(t: f64, tag: [f64; 2], ids: &[u16]) -> RangedEpoch {
        RangedEpoch {
            t,
            tag: [tag[0], tag[1], 0.0],
            ids: ids.to_vec(),
        }
    }

    const SQUARE: [(u16, [f64; 3]); 4] = [
        (1, [0.0, 0.0, 0.0]),
        (2, [10.0, 0.0, 0.0]),
        (3, [10.0, 10.0, 0.0]),
        (4, [0.0, 10.0, 0.0]),
    ];

    #[test]
    fn a_tied_release_inside_known_anchors_is_bounded_by_its_fix() {
        // One epoch at the release point ranging the 4 known anchors: the anchor's bound is
        // that fix's covariance, sigma^2 (H^T H)^-1, with H the 4 unit rows.
        let sigma = 0.03;
        let at = [4.0, 6.0];
        let e = vec![epoch(1.0, at, &[1, 2, 3, 4])];
        let d = [DroppedTruth {
            id: 9,
            pos: [at[0], at[1], 0.0],
            released_at: Some(1.05),
        }];
        let b = map_bound(&e, &SQUARE, &d, sigma);
        let mut hh = Matrix2::zeros();
        for (_, a) in SQUARE {
            let u = nalgebra::Vector2::new(at[0] - a[0], at[1] - a[1]).normalize();
            hh += u * u.transpose();
        }
        let want = hh.try_inverse().unwrap() * sigma * sigma;
        let got = b.of(9).unwrap();
        assert!((got - want).norm() < 1e-12, "{got} vs {want}");
        assert!((b.rms_m(&[]) - want.trace().sqrt()).abs() < 1e-12);
        // The tied epoch's position is the anchor's.
        assert_eq!(b.positions.len(), 1);
        assert!((b.positions[0].covariance - want).norm() < 1e-12);
        assert!((b.positions[0].fix_alone - want).norm() < 1e-12);
        // A free epoch ranging the known anchors only: its own fix's covariance.
        let free = map_bound(&e, &SQUARE, &[], sigma);
        let at = |ts: &[f64]| free.position_rms_at(ts.iter().copied(), 0.2);
        assert!((at(&[1.05]).total_m - want.trace().sqrt()).abs() < 1e-12);
        assert!(at(&[1.05]).map_m() < 1e-9);
        assert_eq!(at(&[0.9, 1.3]).fixes, 0);
        assert!(at(&[0.9, 1.3]).total_m.is_nan());
    }

    #[test]
    fn an_untied_anchor_is_bounded_by_its_ranges_from_positions_the_known_anchors_fix() {
        // Without the tie the anchor is measured only by ranges from free positions, each
        // fixed by the known anchors: more epochs, a tighter bound, and none is unbounded.
        let sigma = 0.03;
        let d = [DroppedTruth {
            id: 9,
            pos: [5.0, 5.0, 0.0],
            released_at: None,
        }];
        let few: Vec<RangedEpoch> = (0..4)
            .map(|k| epoch(k as f64, [2.0 + 2.0 * k as f64, 2.0], &[1, 2, 3, 9]))
            .collect();
        let many: Vec<RangedEpoch> = (0..16)
            .map(|k| {
                let a = k as f64 * std::f64::consts::TAU / 16.0;
                epoch(
                    k as f64,
                    [5.0 + 3.0 * a.cos(), 5.0 + 3.0 * a.sin()],
                    &[1, 2, 3, 9],
                )
            })
            .collect();
        let b_few = map_bound(&few, &SQUARE, &d, sigma).rms_m(&[]);
        let b_many = map_bound(&many, &SQUARE, &d, sigma).rms_m(&[]);
        assert!(b_few.is_finite() && b_many.is_finite());
        assert!(b_many < b_few, "{b_many} vs {b_few}");
        // Never better than the ranges alone with known positions (the tag's uncertainty
        // only adds): 16 ranges round the anchor, each sigma, give sigma/sqrt(8) per axis.
        let known_positions = (2.0f64 * sigma * sigma / 8.0).sqrt();
        assert!(b_many > known_positions, "{b_many} vs {known_positions}");
    }

    #[test]
    fn an_anchor_no_range_reaches_is_unbounded_and_the_rest_are_not() {
        let e: Vec<RangedEpoch> = [[5.0, 5.0], [3.0, 7.0], [8.0, 2.0]]
            .iter()
            .enumerate()
            .map(|(k, p)| epoch(k as f64, *p, &[1, 2, 3, 9]))
            .collect();
        let d = [
            DroppedTruth {
                id: 9,
                pos: [6.0, 5.0, 0.0],
                released_at: None,
            },
            DroppedTruth {
                id: 10,
                pos: [50.0, 5.0, 0.0],
                released_at: Some(30.0),
            },
        ];
        let b = map_bound(&e, &SQUARE, &d, 0.03);
        assert!(b.of(9).unwrap().trace().is_finite());
        assert!(b.of(10).unwrap().trace().is_infinite());
        assert!(b.rms_m(&[9]).is_finite());
        assert!(b.rms_m(&[]).is_infinite());
        // Nor has it a quantile; an address not in the bound has none either.
        assert!(b.rms_quantile_m(&[10], 0.9).is_infinite());
        assert!(b.rms_quantile_m(&[9], 0.9).is_finite());
        assert!(b.rms_quantile_m(&[77], 0.9).is_nan());
        // One range only leaves a direction unmeasured.
        let one = map_bound(&e[..1], &SQUARE, &d[..1], 0.03);
        assert!(one.of(9).unwrap().trace().is_infinite());
    }

    #[test]
    fn the_bound_grows_along_a_chain_of_drops() {
        // Along a chain the far anchors' bounds are larger.
        let (epochs, dropped) = chain(400, true);
        let t = epochs.last().unwrap().t;
        let b = map_bound(&epochs, &SQUARE, &dropped, 0.03);
        let first = b.anchors.first().unwrap().1.trace().sqrt();
        let last = b.anchors.last().unwrap().1.trace().sqrt();
        assert!(first.is_finite() && last.is_finite());
        assert!(last > 1.5 * first, "first {first} m, last {last} m");
        // The positions carry the map's bound: near the start that of the known square, at
        // the far end more than the last anchor's fix alone would have.
        let span = |a: f64, b_: f64| {
            b.position_rms_at((0..30).map(|i| a + (b_ - a) * f64::from(i) / 30.0), 0.1)
        };
        let (start, end) = (span(0.0, 3.0), span(t - 3.0, t - 0.1));
        assert!(
            start.total_m.is_finite() && end.total_m > 2.0 * start.total_m,
            "start {start:?}, end {end:?}"
        );
        // At the far end most of it is the map's, common to every fix there.
        assert!(end.map_m() > end.fix_m, "{end:?}");
        // The map's share taken apart into modes keeps its size: the modes' sum is its mean
        // square (exactly on the free epochs; a tied one counts the anchor's whole bound).
        // At the start no dropped anchor is ranged yet: no share.
        let modes = |s: &PositionRms| s.map_modes.iter().sum::<f64>().sqrt();
        assert!(modes(&start) < 1e-9 && start.map_m() < 1e-9, "{start:?}");
        assert!(
            (modes(&end) / end.map_m() - 1.0).abs() < 0.05,
            "modes {} m against the map's share {} m",
            modes(&end),
            end.map_m()
        );
        // Far along the chain one mode (the chain's rotation) carries most of it.
        let top = end.map_modes.iter().copied().fold(0.0, f64::max);
        assert!(top > 0.5 * end.map_m().powi(2), "{:?}", end.map_modes);
        assert!(end.map_quantile_m(0.999) > 2.5 * end.map_m());
        assert_eq!(b.positions.len(), epochs.len());
    }

    /// A corridor flown east from the known square at 2 m/s, 10 Hz, an anchor released every
    /// 8 m, the tag ranging its 4 nearest: the epochs and the dropped anchors. `beside`: each
    /// anchor 3 m to alternate sides of the line (tied to the release epoch with that known
    /// offset); else where the tag is.
    fn chain(steps: usize, beside: bool) -> (Vec<RangedEpoch>, Vec<DroppedTruth>) {
        let mut anchors: Vec<(u16, [f64; 3])> = SQUARE.to_vec();
        let (mut dropped, mut epochs) = (Vec::new(), Vec::new());
        for step in 0..steps {
            let t = step as f64 * 0.1;
            let x = 5.0 + step as f64 * 0.2;
            let tag = [x, 5.0 + if step % 2 == 0 { 0.5 } else { -0.5 }, 1.5];
            if step > 0 && step % 40 == 0 {
                let id = 100 + step as u16 / 40;
                let y = match (beside, (step / 40) % 2) {
                    (false, _) => tag[1],
                    (true, 0) => 2.0,
                    (true, _) => 8.0,
                };
                let pos = [tag[0], y, 0.0];
                dropped.push(DroppedTruth {
                    id,
                    pos,
                    released_at: Some(t),
                });
                anchors.push((id, pos));
            }
            let mut near: Vec<(f64, u16)> = anchors
                .iter()
                .map(|(id, a)| ((a[0] - tag[0]).hypot(a[1] - tag[1]), *id))
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            epochs.push(RangedEpoch {
                t,
                tag,
                ids: near.iter().take(4).map(|(_, id)| *id).collect(),
            });
        }
        (epochs, dropped)
    }

    /// One draw of each epoch's ranges (None: an address the lists do not have).
    fn noisy_ranges(
        epochs: &[RangedEpoch],
        known: &[(u16, [f64; 3])],
        dropped: &[DroppedTruth],
        sigma: f64,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Vec<Vec<Option<f64>>> {
        use rand_distr::{Distribution, StandardNormal};
        epochs
            .iter()
            .map(|e| {
                e.ids
                    .iter()
                    .map(|id| {
                        let n: f64 = StandardNormal.sample(rng);
                        known
                            .iter()
                            .copied()
                            .chain(dropped.iter().map(|d| (d.id, d.pos)))
                            .find(|(a, _)| a == id)
                            .map(|(_, a)| {
                                ((e.tag[0] - a[0]).powi(2)
                                    + (e.tag[1] - a[1]).powi(2)
                                    + (e.tag[2] - a[2]).powi(2))
                                .sqrt()
                                    + sigma * n
                            })
                    })
                    .collect()
            })
            .collect()
    }

    /// The batch maximum-likelihood estimate of every position and dropped anchor from the
    /// ranges given (slant, bias-free; Gauss-Newton from the truth, each position eliminated
    /// by its own Schur complement, the release tie as in [`map_bound`]): each anchor's
    /// squared error.
    fn batch_ml_on(
        epochs: &[RangedEpoch],
        known: &[(u16, [f64; 3])],
        dropped: &[DroppedTruth],
        sigma: f64,
        ranges: &[Vec<Option<f64>>],
    ) -> Vec<f64> {
        let truth_of = |id: u16| -> Option<[f64; 3]> {
            known
                .iter()
                .copied()
                .chain(dropped.iter().map(|d| (d.id, d.pos)))
                .find(|(a, _)| *a == id)
                .map(|(_, p)| p)
        };
        let tie: Vec<Option<usize>> = {
            let mut t = vec![None; epochs.len()];
            for (j, d) in dropped.iter().enumerate() {
                if let Some(k) = d.released_at.and_then(|r| nearest_epoch(epochs, r)) {
                    t[k].get_or_insert(j);
                }
            }
            t
        };
        let dist = |a: [f64; 3], b: [f64; 3]| {
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
        };
        let m = dropped.len();
        let w = 1.0 / (sigma * sigma);
        let mut a: Vec<[f64; 2]> = dropped.iter().map(|d| [d.pos[0], d.pos[1]]).collect();
        let mut p: Vec<[f64; 2]> = epochs.iter().map(|e| [e.tag[0], e.tag[1]]).collect();
        let add = |h: &mut DMatrix<f64>,
                   g: &mut nalgebra::DVector<f64>,
                   cols: &[(usize, f64)],
                   res: f64| {
            for &(r, gr) in cols {
                g[r] += w * gr * res;
                for &(c, gc) in cols {
                    h[(r, c)] += w * gr * gc;
                }
            }
        };
        for _ in 0..6 {
            let mut h = DMatrix::<f64>::zeros(2 * m, 2 * m);
            let mut g = nalgebra::DVector::<f64>::zeros(2 * m);
            let mut keep = Vec::new();
            for (k, e) in epochs.iter().enumerate() {
                let pos = match tie[k] {
                    Some(j) => [
                        a[j][0] + e.tag[0] - dropped[j].pos[0],
                        a[j][1] + e.tag[1] - dropped[j].pos[1],
                    ],
                    None => p[k],
                };
                // Residual, gradient over the tag's plane position, dropped anchor reached.
                let mut rows: Vec<(f64, [f64; 2], Option<usize>)> = Vec::new();
                for (id, r) in e.ids.iter().zip(&ranges[k]) {
                    let Some(r) = r else { continue };
                    let j = dropped.iter().position(|d| d.id == *id);
                    if j.is_some() && j == tie[k] {
                        continue;
                    }
                    let at = match j {
                        Some(j) => [a[j][0], a[j][1], dropped[j].pos[2]],
                        None => truth_of(*id).expect("known"),
                    };
                    let q = [pos[0], pos[1], e.tag[2]];
                    let d = dist(q, at);
                    rows.push((r - d, [(q[0] - at[0]) / d, (q[1] - at[1]) / d], j));
                }
                match tie[k] {
                    Some(jt) => {
                        for (res, u, j) in &rows {
                            let mut cols = vec![(2 * jt, u[0]), (2 * jt + 1, u[1])];
                            if let Some(j) = j {
                                cols.extend([(2 * j, -u[0]), (2 * j + 1, -u[1])]);
                            }
                            add(&mut h, &mut g, &cols, *res);
                        }
                    }
                    None => {
                        let n = 2 + 2 * m;
                        let mut hl = DMatrix::<f64>::zeros(n, n);
                        let mut gl = nalgebra::DVector::<f64>::zeros(n);
                        for (res, u, j) in &rows {
                            let mut cols = vec![(0, u[0]), (1, u[1])];
                            if let Some(j) = j {
                                cols.extend([(2 + 2 * j, -u[0]), (3 + 2 * j, -u[1])]);
                            }
                            add(&mut hl, &mut gl, &cols, *res);
                        }
                        let hpp = hl.view((0, 0), (2, 2)).into_owned();
                        let det = hpp.determinant();
                        let Some(hpp_inv) = hpp.try_inverse().filter(|_| det > 1e-9 * w * w) else {
                            continue;
                        };
                        let hap = hl.view((2, 0), (n - 2, 2)).into_owned();
                        h += hl.view((2, 2), (n - 2, n - 2)) - &hap * &hpp_inv * hap.transpose();
                        g += gl.rows(2, n - 2) - &hap * &hpp_inv * gl.rows(0, 2);
                        keep.push((k, hpp_inv, hap, gl.rows(0, 2).into_owned()));
                    }
                }
            }
            let da = h.cholesky().expect("observable").solve(&g);
            for (j, aj) in a.iter_mut().enumerate() {
                aj[0] += da[2 * j];
                aj[1] += da[2 * j + 1];
            }
            for (k, hpp_inv, hap, gp) in keep {
                let dp = hpp_inv * (gp - hap.transpose() * &da);
                p[k][0] += dp[0];
                p[k][1] += dp[1];
            }
        }
        a.iter()
            .zip(dropped)
            .map(|(aj, d)| (aj[0] - d.pos[0]).powi(2) + (aj[1] - d.pos[1]).powi(2))
            .collect()
    }

    /// The batch ML's RMS anchor error in each of `trials` draws (one flight each).
    fn batch_ml_flights(
        epochs: &[RangedEpoch],
        known: &[(u16, [f64; 3])],
        dropped: &[DroppedTruth],
        sigma: f64,
        trials: usize,
    ) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        (0..trials)
            .map(|_| {
                let ranges = noisy_ranges(epochs, known, dropped, sigma, &mut rng);
                let sq = batch_ml_on(epochs, known, dropped, sigma, &ranges);
                (sq.iter().sum::<f64>() / sq.len() as f64).sqrt()
            })
            .collect()
    }

    #[test]
    fn the_batch_maximum_likelihood_reaches_the_bound() {
        // An independent check of the bound's algebra: at this signal to noise the batch ML
        // is efficient, so its mean squared anchor error over 300 draws matches the bound,
        // and its flights spread as the bound's quantiles say.
        let sigma = 0.03;
        let (epochs, dropped) = chain(130, false);
        assert_eq!(dropped.len(), 3);
        let b = map_bound(&epochs, &SQUARE, &dropped, sigma);
        let want = b.rms_m(&[]);
        let flights = batch_ml_flights(&epochs, &SQUARE, &dropped, sigma, 300);
        let got = (flights.iter().map(|e| e * e).sum::<f64>() / flights.len() as f64).sqrt();
        assert!(
            (got / want - 1.0).abs() < 0.1,
            "batch ML {got:.4} m against the bound {want:.4} m"
        );
        // 300 flights: the share above the p-quantile is 1 - p within 4 binomial sigmas.
        for p in [0.5, 0.8, 0.95] {
            let q = b.rms_quantile_m(&[], p);
            let above = flights.iter().filter(|e| **e > q).count() as f64 / 300.0;
            let sd = (p * (1.0 - p) / 300.0).sqrt();
            assert!(
                (above - (1.0 - p)).abs() < 4.0 * sd,
                "{above} of the flights above the {p}-quantile {q:.4} m"
            );
        }
    }

    #[test]
    fn rms_quantiles_of_one_mode_and_of_many() {
        // One mode: the RMS is |z| sigma (median 0.6745, 99.9 % 3.2905).
        for (p, z) in [(0.5, 0.6745), (0.999, 3.2905)] {
            let q = rms_quantile(&[4.0], p);
            assert!((q / (2.0 * z) - 1.0).abs() < 0.03, "{p}: {q}");
        }
        // 100 equal modes: chi-square of 100 over 100 (median 99.33, 99.9 % 149.45).
        let many = vec![0.01; 100];
        for (p, c) in [(0.5, 99.33_f64), (0.999, 149.45)] {
            let q = rms_quantile(&many, p);
            assert!((q / (c / 100.0).sqrt() - 1.0).abs() < 0.01, "{p}: {q}");
        }
        assert_eq!(rms_quantile(&[], 0.999), 0.0);
        // Deterministic: the same modes give the same quantile.
        assert_eq!(rms_quantile(&many, 0.9), rms_quantile(&many, 0.9));
    }
}
