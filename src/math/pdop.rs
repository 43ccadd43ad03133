//! 2-D position dilution of precision (the paper's eq. PDoPFun) and the best anchor subset
//! D_k(s).
//!
//! The rows of the range Jacobian P are the unit vectors u_i = (s - a_i) / ||s - a_i||, so
//! PDoP = sqrt(trace((P^T P)^-1)). With M = P^T P = sum u_i u_i^T and N rows this has the closed
//! form sqrt(4N / (N^2 - |S|^2)), S = sum exp(j 2 theta_i) (Levanon 2000), which depends on the
//! bearings only and is bounded below by 2 / sqrt(N).
//!
//! The best subset is exact: for 4 anchors, PDoP is monotone in |S|, so the search minimises
//! |z_a + z_b + z_c + z_d| over all 4-subsets of the doubled-angle unit vectors z_i, with a
//! branch-and-bound on partial sums that never discards a subset that could win. Tests compare
//! it with the matrix form over every 4-subset.
//!
//! Conventions: anchors closer than [`MIN_ANCHOR_DISTANCE_M`] to the evaluated point carry no
//! bearing and are left out (a candidate anchor evaluated at its own site therefore does not
//! count for itself); anchors at exactly `range_max` are in range. A singular geometry (all
//! bearings collinear) has PDoP = +infinity.

use crate::math::geometry::Vec2;
use nalgebra::Matrix2;
use std::cell::RefCell;

/// Anchors nearer than this to the evaluated point are left out: their bearing is undefined.
pub const MIN_ANCHOR_DISTANCE_M: f64 = 1e-6;

/// Number of anchors the DWM1001 tag (and the paper) ranges to at once.
pub const SUBSET_SIZE: usize = 4;

/// Unit vector from anchor `a` to point `s`, or `None` when they coincide.
#[inline]
fn unit_from(a: Vec2, s: Vec2) -> Option<Vec2> {
    let d = s - a;
    let r = d.norm();
    if r < MIN_ANCHOR_DISTANCE_M || !r.is_finite() {
        None
    } else {
        Some(d / r)
    }
}

/// PDoP at `s` of all the given anchors, by the matrix form sqrt(trace((P^T P)^-1)).
///
/// Returns +infinity when fewer than two anchors have a bearing or the geometry is singular.
pub fn pdop(anchors: &[Vec2], s: Vec2) -> f64 {
    let mut m = Matrix2::<f64>::zeros();
    let mut n = 0usize;
    for a in anchors {
        if let Some(u) = unit_from(*a, s) {
            m += u * u.transpose();
            n += 1;
        }
    }
    pdop_of_information(&m, n)
}

/// PDoP from the information matrix M = P^T P of `n` unit rows.
fn pdop_of_information(m: &Matrix2<f64>, n: usize) -> f64 {
    if n < 2 {
        return f64::INFINITY;
    }
    let det = m.determinant();
    // det = (N^2 - |S|^2) / 4 lies in [0, N^2/4]; treat a relative 1e-12 as singular.
    if det <= 1e-12 * (n * n) as f64 {
        return f64::INFINITY;
    }
    match m.try_inverse() {
        Some(inv) => inv.trace().sqrt(),
        None => f64::INFINITY,
    }
}

/// PDoP at `s` by the closed form sqrt(4N / (N^2 - |S|^2)); equal to [`pdop`] up to rounding.
pub fn pdop_closed_form(anchors: &[Vec2], s: Vec2) -> f64 {
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for a in anchors {
        if let Some(u) = unit_from(*a, s) {
            let (zx, zy) = doubled(u);
            sx += zx;
            sy += zy;
            n += 1;
        }
    }
    pdop_of_resultant(n, sx * sx + sy * sy)
}

/// exp(j 2 theta) of unit vector u = (cos theta, sin theta).
#[inline]
fn doubled(u: Vec2) -> (f64, f64) {
    (u.x * u.x - u.y * u.y, 2.0 * u.x * u.y)
}

/// PDoP of `n` bearings whose doubled-angle resultant has squared norm `s2`.
#[inline]
fn pdop_of_resultant(n: usize, s2: f64) -> f64 {
    if n < 2 {
        return f64::INFINITY;
    }
    let nf = n as f64;
    let den = nf * nf - s2;
    if den <= 4e-12 * nf * nf {
        f64::INFINITY
    } else {
        (4.0 * nf / den).sqrt()
    }
}

/// The lower bound 2 / sqrt(N) of PDoP with N anchors (equality iff S = 0).
pub fn pdop_lower_bound(n: usize) -> f64 {
    2.0 / (n as f64).sqrt()
}

/// The best subset D_k(s): indices into the anchor slice given to [`best_subset`], and its PDoP.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BestSubset {
    /// Indices of the four chosen anchors, ascending.
    pub indices: [usize; SUBSET_SIZE],
    /// PDoP of those four at the evaluated point.
    pub pdop: f64,
}

/// Reusable buffers for [`best_subset_with`], so that the hot loop does not allocate.
#[derive(Debug, Default, Clone)]
pub struct PdopScratch {
    zx: Vec<f64>,
    zy: Vec<f64>,
    idx: Vec<usize>,
}

thread_local! {
    static SCRATCH: RefCell<PdopScratch> = RefCell::new(PdopScratch::default());
}

/// The 4 anchors within `range_max` metres of `s` that minimise PDoP at `s`, or `None` when
/// fewer than 4 anchors are in range (or every choice is singular).
pub fn best_subset(anchors: &[Vec2], s: Vec2, range_max: f64) -> Option<BestSubset> {
    SCRATCH.with(|c| best_subset_with(&mut c.borrow_mut(), anchors, s, range_max))
}

/// The PDoP reports and figures write for "undefined or worse": JSON has no infinity, and a
/// PDoP this large means no usable geometry anyway.
pub const PDOP_CAP: f64 = 99.0;

/// `p` for a report: at most [`PDOP_CAP`], which also stands for +inf and NaN.
pub fn capped(p: f64) -> f64 {
    if p.is_finite() {
        p.min(PDOP_CAP)
    } else {
        PDOP_CAP
    }
}

/// PDoP of the best subset at `s`, +infinity when there is none.
pub fn best_pdop(anchors: &[Vec2], s: Vec2, range_max: f64) -> f64 {
    best_subset(anchors, s, range_max).map_or(f64::INFINITY, |b| b.pdop)
}

/// Which 4 anchors the tag positions itself with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// The 4 that minimise PDoP (the paper's D_k(s)).
    #[default]
    Best,
    /// The 4 nearest within range: what the DWM1001 PANS firmware ranges to (it picks at
    /// most four anchors itself and cannot be told otherwise).
    Nearest,
}

impl Selection {
    /// `best` or `nearest`, as flags and config spell it.
    pub fn name(&self) -> &'static str {
        match self {
            Selection::Best => "best",
            Selection::Nearest => "nearest",
        }
    }
}

/// The subset `sel` chooses at `s` among the anchors within `range_max`, with its PDoP.
pub fn subset_with(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
    sel: Selection,
) -> Option<BestSubset> {
    match sel {
        Selection::Best => best_subset_with(scratch, anchors, s, range_max),
        Selection::Nearest => nearest_subset(anchors, s, range_max),
    }
}

/// PDoP at `s` of the subset `sel` chooses, +infinity when there is none.
pub fn selected_pdop(anchors: &[Vec2], s: Vec2, range_max: f64, sel: Selection) -> f64 {
    match sel {
        Selection::Best => best_pdop(anchors, s, range_max),
        Selection::Nearest => {
            nearest_subset(anchors, s, range_max).map_or(f64::INFINITY, |b| b.pdop)
        }
    }
}

/// The PDoP a planner can count on at `s` under `sel` when the anchors' distances are known
/// only to within `tie_m` (drop error, map error, the tag's own offset): for the nearest 4,
/// the largest PDoP over the 4-subsets the tag could pick, i.e. the anchors surely among the
/// nearest (closer than the 4th nearest minus `tie_m`) with every choice of the rest from those
/// within `tie_m` of the 4th; and an anchor within [`BLIND_PER_TIE`] tie margins of `s`
/// counted without its bearing. With `tie_m = 0`, or for the best 4 (whose choice a small shift
/// does not turn), it is [`subset_with`]'s PDoP; +infinity when fewer than 4 are in range.
pub fn planning_pdop(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
    sel: Selection,
    tie_m: f64,
) -> f64 {
    if sel == Selection::Best || tie_m <= 0.0 {
        return subset_with(scratch, anchors, s, range_max, sel).map_or(f64::INFINITY, |b| b.pdop);
    }
    // The 4 smallest squared distances within range.
    let r2max = range_max * range_max;
    let mut d2best = [f64::INFINITY; SUBSET_SIZE];
    let mut in_range = 0usize;
    for a in anchors {
        let d2 = (s - *a).norm_squared();
        if d2.is_nan() || d2 > r2max {
            continue;
        }
        in_range += 1;
        offer_smallest(&mut d2best, d2);
    }
    if in_range < SUBSET_SIZE {
        return f64::INFINITY;
    }
    let in_range = anchors
        .iter()
        .map(|a| ((s - *a).norm_squared(), *a))
        .filter(|(d2, _)| !(d2.is_nan() || *d2 > r2max));
    let blind = BLIND_PER_TIE * tie_m;
    worst_tie_subset(
        in_range,
        Vec2::zeros(),
        d2best[SUBSET_SIZE - 1],
        tie_m,
        |pts| pdop4_closed_form(pts, s, blind),
    )
}

/// The largest `value` over the 4-subsets the tag could pick from `in_range` (squared
/// distance and item, in the anchors' order) whose 4th smallest squared distance is `d4_2`:
/// every item closer than the 4th nearest minus `tie_m` (at most 4), with every choice of the
/// rest from those within `tie_m` of it (at most [`AMBIGUOUS`]). 0 when there is no choice.
/// `fill` only stands in places every subset fills.
fn worst_tie_subset<T: Copy>(
    in_range: impl Iterator<Item = (f64, T)>,
    fill: T,
    d4_2: f64,
    tie_m: f64,
    value: impl Fn(&[T; SUBSET_SIZE]) -> f64,
) -> f64 {
    let d4 = d4_2.sqrt();
    let sure_below = (d4 - tie_m).max(0.0).powi(2);
    let amb_below = (d4 + tie_m).powi(2);
    let mut sure = [fill; SUBSET_SIZE];
    let mut n_sure = 0;
    let mut amb = [fill; AMBIGUOUS];
    let mut n_amb = 0;
    for (d2, a) in in_range {
        if d2 < sure_below {
            if n_sure < SUBSET_SIZE {
                sure[n_sure] = a;
                n_sure += 1;
            }
        } else if d2 <= amb_below && n_amb < AMBIGUOUS {
            amb[n_amb] = a;
            n_amb += 1;
        }
    }
    let need = SUBSET_SIZE - n_sure;
    let mut worst: f64 = 0.0;
    let mut pts = sure;
    for mask in 0u32..(1 << n_amb) {
        if mask.count_ones() as usize != need {
            continue;
        }
        let mut k = n_sure;
        for (j, a) in amb.iter().enumerate().take(n_amb) {
            if mask & (1 << j) != 0 {
                pts[k] = *a;
                k += 1;
            }
        }
        // Every place is filled: the sure ones, then `need` ambiguous ones.
        worst = worst.max(value(&pts));
    }
    worst
}

/// In [`planning_pdop`], the most anchors within a tie margin of the 4th nearest considered.
const AMBIGUOUS: usize = 8;

/// In [`planning_pdop`], an anchor closer than this many tie margins gives no bearing: an
/// anchor off by e metres at distance d turns its bearing by up to e / d radians, so next to
/// a fresh drop the believed geometry says little (0.3 m at 1.2 m is 14 degrees).
pub const BLIND_PER_TIE: f64 = 4.0;

/// PDoP of four anchors at `s` by the closed form, without a square root per anchor
/// (cos 2t and sin 2t from the displacement); anchors nearer than `blind_m` (and than
/// [`MIN_ANCHOR_DISTANCE_M`]) give no bearing; the singularity rule of [`pdop`].
fn pdop4_closed_form(pts: &[Vec2; SUBSET_SIZE], s: Vec2, blind_m: f64) -> f64 {
    let (mut c, mut sn, mut n) = (0.0, 0.0, 0usize);
    let min2 = MIN_ANCHOR_DISTANCE_M.max(blind_m).powi(2);
    for a in pts {
        let d = s - *a;
        let r2 = d.norm_squared();
        if r2 < min2 || !r2.is_finite() {
            continue;
        }
        c += (d.x * d.x - d.y * d.y) / r2;
        sn += 2.0 * d.x * d.y / r2;
        n += 1;
    }
    closed_form_of_sums(c, sn, n)
}

/// One anchor's part in [`planning_pdop`] at a point: its squared distance, and its terms
/// of [`pdop4_closed_form`] (computed by the same expressions, so sums match bit for bit).
#[derive(Debug, Clone, Copy)]
struct Term {
    d2: f64,
    c: f64,
    s: f64,
    bearing: bool,
}

/// A place holder no subset keeps ([`worst_tie_subset`]'s `fill`).
const NO_TERM: Term = Term {
    d2: 0.0,
    c: 0.0,
    s: 0.0,
    bearing: false,
};

impl Term {
    fn of(s: Vec2, a: Vec2, min2: f64) -> Self {
        let d = s - a;
        let r2 = d.norm_squared();
        Self {
            d2: r2,
            c: (d.x * d.x - d.y * d.y) / r2,
            s: 2.0 * d.x * d.y / r2,
            bearing: r2 >= min2 && r2.is_finite(),
        }
    }
}

/// [`planning_pdop`] under the nearest 4 with a tie margin, at one point for a fixed list of
/// anchors and one more appended to it, with the list's part (distances, bearing terms, its
/// 4 smallest distances, its own value) found once: what a planner asks at each path point
/// for each candidate site. [`PlanningBase::pdop_with`] returns exactly `planning_pdop`'s
/// value; a site beyond the list's tie band (or out of range) cannot change it, so it costs
/// one distance.
#[derive(Debug, Clone)]
pub struct PlanningBase {
    s: Vec2,
    r2max: f64,
    tie_m: f64,
    min2: f64,
    /// The anchors in range, in the list's order.
    terms: Vec<Term>,
    d2best: [f64; SUBSET_SIZE],
    /// The list's own value, and the squared distance beyond which a site leaves it as is
    /// (+inf when the list alone has fewer than 4 in range).
    base: f64,
    unmoved_beyond2: f64,
}

impl PlanningBase {
    /// The base at `s` of `anchors`, for `tie_m > 0`.
    pub fn new(anchors: &[Vec2], s: Vec2, range_max: f64, tie_m: f64) -> Self {
        let r2max = range_max * range_max;
        let min2 = MIN_ANCHOR_DISTANCE_M.max(BLIND_PER_TIE * tie_m).powi(2);
        let terms: Vec<Term> = anchors
            .iter()
            .map(|a| Term::of(s, *a, min2))
            .filter(|t| !(t.d2.is_nan() || t.d2 > r2max))
            .collect();
        let mut d2best = [f64::INFINITY; SUBSET_SIZE];
        for t in &terms {
            offer_smallest(&mut d2best, t.d2);
        }
        let mut b = Self {
            s,
            r2max,
            tie_m,
            min2,
            terms,
            d2best,
            base: f64::INFINITY,
            unmoved_beyond2: f64::INFINITY,
        };
        b.base = b.value(None);
        if b.terms.len() >= SUBSET_SIZE {
            b.unmoved_beyond2 = (d2best[SUBSET_SIZE - 1].sqrt() + tie_m).powi(2);
        }
        b
    }

    /// `planning_pdop(anchors ++ [site], s, range_max, Nearest, tie_m)`, exactly.
    pub fn pdop_with(&self, site: Vec2) -> f64 {
        let t_site = Term::of(self.s, site, self.min2);
        // Out of range, or further than the 4th nearest plus the margin (so neither among
        // the 4 smallest nor sure nor ambiguous): the list's own value.
        if t_site.d2.is_nan() || t_site.d2 > self.r2max || t_site.d2 > self.unmoved_beyond2 {
            return self.base;
        }
        self.value(Some(&t_site))
    }

    /// [`planning_pdop`] of the list and `extra` (in range) after it.
    fn value(&self, extra: Option<&Term>) -> f64 {
        if self.terms.len() + usize::from(extra.is_some()) < SUBSET_SIZE {
            return f64::INFINITY;
        }
        let mut d2best = self.d2best;
        if let Some(t) = extra {
            offer_smallest(&mut d2best, t.d2);
        }
        let terms = self.terms.iter().chain(extra).map(|t| (t.d2, t));
        worst_tie_subset(
            terms,
            &NO_TERM,
            d2best[SUBSET_SIZE - 1],
            self.tie_m,
            closed_form_of_terms,
        )
    }
}

/// `d2` offered to the 4 smallest so far.
#[inline]
fn offer_smallest(d2best: &mut [f64; SUBSET_SIZE], d2: f64) {
    insert_smallest(d2best, d2, |d| *d);
}

/// `x` inserted into the 4 smallest by `key` so far, ascending, after any equal one (so an
/// earlier item wins a tie); dropped when not smaller than the 4th.
#[inline]
fn insert_smallest<T: Copy>(best: &mut [T; SUBSET_SIZE], x: T, key: impl Fn(&T) -> f64) {
    let kx = key(&x);
    if kx < key(&best[SUBSET_SIZE - 1]) {
        let mut k = SUBSET_SIZE - 1;
        while k > 0 && key(&best[k - 1]) > kx {
            best[k] = best[k - 1];
            k -= 1;
        }
        best[k] = x;
    }
}

/// [`pdop4_closed_form`] of four anchors' precomputed terms.
fn closed_form_of_terms(pts: &[&Term; SUBSET_SIZE]) -> f64 {
    let (mut c, mut sn, mut n) = (0.0, 0.0, 0usize);
    for t in pts.iter().filter(|t| t.bearing) {
        c += t.c;
        sn += t.s;
        n += 1;
    }
    closed_form_of_sums(c, sn, n)
}

/// PDoP from the closed form's sums over `n` bearings; the singularity rule of [`pdop`].
fn closed_form_of_sums(c: f64, sn: f64, n: usize) -> f64 {
    if n < 2 {
        return f64::INFINITY;
    }
    let nf = n as f64;
    let den = nf * nf - (c * c + sn * sn);
    if den <= 4e-12 * nf * nf {
        return f64::INFINITY;
    }
    (4.0 * nf / den).sqrt()
}

/// Indices of the 4 nearest anchors within `range_max` of `s`, sorted (ties by index);
/// `usize::MAX` fills the places of anchors missing when fewer than 4 are in range. Two points
/// with different keys have the tag ranging to different anchors.
pub fn nearest_indices(anchors: &[Vec2], s: Vec2, range_max: f64) -> [usize; SUBSET_SIZE] {
    sorted_key(nearest4(anchors, s, range_max))
}

/// The 4 nearest of `anchors` within `range_max` of `s` as (distance, index), nearest first,
/// ties by index; (+inf, `usize::MAX`) where fewer than 4 are in range.
fn nearest4(anchors: &[Vec2], s: Vec2, range_max: f64) -> [(f64, usize); SUBSET_SIZE] {
    let mut best: [(f64, usize); SUBSET_SIZE] = [(f64::INFINITY, usize::MAX); SUBSET_SIZE];
    for (i, a) in anchors.iter().enumerate() {
        offer_nearest(&mut best, (s - *a).norm(), i, range_max);
    }
    best
}

/// Anchor `i` at distance `d` offered to the 4 nearest so far (after every lower index).
#[inline]
fn offer_nearest(best: &mut [(f64, usize); SUBSET_SIZE], d: f64, i: usize, range_max: f64) {
    if d.is_nan() || d > range_max {
        return;
    }
    insert_smallest(best, (d, i), |b| b.0);
}

fn sorted_key(best: [(f64, usize); SUBSET_SIZE]) -> [usize; SUBSET_SIZE] {
    let mut indices = best.map(|b| b.1);
    indices.sort_unstable();
    indices
}

/// [`nearest_indices`] at one point for a fixed list of anchors and one more appended to it,
/// with the list's part found once: a planner's candidate sites each cost O(1).
#[derive(Debug, Clone)]
pub struct NearestKeyBase {
    s: Vec2,
    range_max: f64,
    best: [(f64, usize); SUBSET_SIZE],
    appended: usize,
}

impl NearestKeyBase {
    /// The 4 nearest of `anchors` at `s`.
    pub fn new(anchors: &[Vec2], s: Vec2, range_max: f64) -> Self {
        Self {
            s,
            range_max,
            best: nearest4(anchors, s, range_max),
            appended: anchors.len(),
        }
    }

    /// `nearest_indices(anchors ++ [site], s, range_max)`, exactly.
    pub fn key_with(&self, site: Vec2) -> [usize; SUBSET_SIZE] {
        let mut best = self.best;
        offer_nearest(
            &mut best,
            (self.s - site).norm(),
            self.appended,
            self.range_max,
        );
        sorted_key(best)
    }
}

/// The 4 nearest anchors within `range_max` of `s` (ties by index), with their PDoP.
pub fn nearest_subset(anchors: &[Vec2], s: Vec2, range_max: f64) -> Option<BestSubset> {
    let indices = nearest_indices(anchors, s, range_max);
    if indices.contains(&usize::MAX) {
        return None;
    }
    let pts: [Vec2; SUBSET_SIZE] = indices.map(|i| anchors[i]);
    let p = pdop(&pts, s);
    p.is_finite().then_some(BestSubset { indices, pdop: p })
}

#[cfg(test)]
mod selection_tests {
    use super::*;

    #[test]
    fn nearest_subset_is_the_four_nearest_in_range() {
        let a = [
            Vec2::new(0.0, 0.0),
            Vec2::new(10.0, 0.0),
            Vec2::new(0.0, 10.0),
            Vec2::new(3.0, 1.0),
            Vec2::new(1.0, 3.0),
            Vec2::new(100.0, 0.0),
        ];
        let s = Vec2::new(1.0, 1.0);
        let n = nearest_subset(&a, s, 50.0).unwrap();
        assert_eq!(n.indices, [0, 1, 3, 4]);
        let pts: Vec<Vec2> = n.indices.iter().map(|&i| a[i]).collect();
        assert!((n.pdop - pdop(&pts, s)).abs() < 1e-12);
        // Never better than the best subset; fewer than 4 in range gives none.
        assert!(n.pdop >= best_pdop(&a, s, 50.0) - 1e-12);
        assert!(nearest_subset(&a, s, 3.0).is_none());
        assert_eq!(
            selected_pdop(&a, s, 50.0, Selection::Best),
            best_pdop(&a, s, 50.0)
        );
    }
}

/// [`best_subset`] with caller-owned buffers.
pub fn best_subset_with(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
) -> Option<BestSubset> {
    best_subset_until(scratch, anchors, s, range_max, f64::NEG_INFINITY)
}

/// The resultant |S|^2 that PDoP `limit` allows for 4 bearings: N^2 - 4N / limit^2.
fn resultant_allowed(limit: f64) -> f64 {
    let n = SUBSET_SIZE as f64;
    if limit > 0.0 {
        n * n - 4.0 * n / (limit * limit)
    } else {
        f64::NEG_INFINITY
    }
}

/// Whether the PDoP a planner counts on at `s` ([`planning_pdop`]) is within `limit`; under
/// the best 4 the search stops at the first subset that is.
pub fn planning_within(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
    sel: Selection,
    tie_m: f64,
    limit: f64,
) -> bool {
    if sel == Selection::Best {
        let stop2 = resultant_allowed(limit);
        return best_resultant(scratch, anchors, s, range_max, stop2).is_some_and(|(_, s2)| {
            let p = pdop_of_resultant(SUBSET_SIZE, s2);
            p.is_finite() && (s2 <= stop2 || p <= limit)
        });
    }
    planning_pdop(scratch, anchors, s, range_max, sel, tie_m) <= limit
}

/// [`best_subset_with`] that may stop at the first subset with |S|^2 at most `stop2`.
fn best_subset_until(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
    stop2: f64,
) -> Option<BestSubset> {
    let (indices, s2) = best_resultant(scratch, anchors, s, range_max, stop2)?;
    let pdop = pdop_of_resultant(SUBSET_SIZE, s2);
    pdop.is_finite().then_some(BestSubset { indices, pdop })
}

/// The best subset's anchor indices (sorted) and |S|^2, or the first found with |S|^2 at most
/// `stop2`.
fn best_resultant(
    scratch: &mut PdopScratch,
    anchors: &[Vec2],
    s: Vec2,
    range_max: f64,
    stop2: f64,
) -> Option<([usize; SUBSET_SIZE], f64)> {
    scratch.zx.clear();
    scratch.zy.clear();
    scratch.idx.clear();
    for (i, (zx, zy)) in doubled_bearings(anchors, s, range_max * range_max) {
        scratch.zx.push(zx);
        scratch.zy.push(zy);
        scratch.idx.push(i);
    }
    let (local, s2) = min_resultant4(&scratch.zx, &scratch.zy, stop2)?;
    let mut indices = local.map(|k| scratch.idx[k]);
    indices.sort_unstable();
    Some((indices, s2))
}

/// The doubled-angle bearings at `s` of the anchors within `sqrt(r2max)` that give one, with
/// their indices in `anchors`.
fn doubled_bearings(
    anchors: &[Vec2],
    s: Vec2,
    r2max: f64,
) -> impl Iterator<Item = (usize, (f64, f64))> + '_ {
    anchors.iter().enumerate().filter_map(move |(i, a)| {
        let r2 = (s - *a).norm_squared();
        if r2 > r2max || !r2.is_finite() {
            return None;
        }
        unit_from(*a, s).map(|u| (i, doubled(u)))
    })
}

/// A fixed anchor map's bearings at one point, for the best-4 PDoP there with one more anchor
/// added: what a planner asks of every candidate site at every path point, against the limit
/// of that point. Whether the map alone is within the limit is found once, stopping at the
/// first subset that is (an added anchor never raises the best 4's PDoP); a site then needs
/// only the subsets that contain it, i.e. the triples of the map's bearings with the site's
/// added last, by the same branch-and-bound. [`BestBase::pdop_with`]`(site, true)` is bit for
/// bit the [`best_subset`] PDoP of the map with `site` appended.
#[derive(Debug, Clone)]
pub struct BestBase {
    s: Vec2,
    r2max: f64,
    zx: Vec<f64>,
    zy: Vec<f64>,
    limit: f64,
    /// The resultant |S|^2 that `limit` allows.
    stop2: f64,
    /// The map alone has a subset within `limit`.
    within: bool,
    /// |S|^2 of the map's own best subset, +inf when it has none (found when first needed).
    base2: std::sync::OnceLock<f64>,
}

impl BestBase {
    /// The bearings at `s` of the anchors within `range_max`, to be judged against `limit`.
    pub fn new(anchors: &[Vec2], s: Vec2, range_max: f64, limit: f64) -> Self {
        let r2max = range_max * range_max;
        let (zx, zy): (Vec<f64>, Vec<f64>) =
            doubled_bearings(anchors, s, r2max).map(|(_, z)| z).unzip();
        let stop2 = resultant_allowed(limit);
        let first = min_resultant4(&zx, &zy, stop2).map_or(f64::INFINITY, |b| b.1);
        let within = first <= stop2;
        let base2 = std::sync::OnceLock::new();
        if !within {
            // Searched to the end: the minimum.
            let _ = base2.set(first);
        }
        Self {
            s,
            r2max,
            zx,
            zy,
            limit,
            stop2,
            within,
            base2,
        }
    }

    fn base2(&self) -> f64 {
        *self.base2.get_or_init(|| {
            min_resultant4(&self.zx, &self.zy, f64::NEG_INFINITY).map_or(f64::INFINITY, |b| b.1)
        })
    }

    /// The map's own best-4 PDoP at the point (+inf when it has no subset).
    pub fn base_pdop(&self) -> f64 {
        finite_or_inf(pdop_of_resultant(SUBSET_SIZE, self.base2()))
    }

    /// The best-4 PDoP at the point with `site` added: exact when `exact`, else any value at
    /// most the limit stands for every value within it (and one above it is exact).
    pub fn pdop_with(&self, site: Vec2, exact: bool) -> f64 {
        if self.within && !exact {
            return self.limit;
        }
        let r2 = (self.s - site).norm_squared();
        let bearing = (r2 <= self.r2max && r2.is_finite())
            .then(|| unit_from(site, self.s))
            .flatten();
        let Some(u) = bearing else {
            return self.base_pdop();
        };
        let stop2 = if exact { f64::NEG_INFINITY } else { self.stop2 };
        let best2 = min_resultant_last(&self.zx, &self.zy, doubled(u), self.base2(), stop2);
        let p = finite_or_inf(pdop_of_resultant(SUBSET_SIZE, best2));
        if best2 <= stop2 { p.min(self.limit) } else { p }
    }
}

fn finite_or_inf(p: f64) -> f64 {
    if p.is_finite() { p } else { f64::INFINITY }
}

/// min(`best2`, the smallest |z_a + z_b + z_c + f|^2 over the triples of (zx, zy)), summed in
/// that order as [`min_resultant4`] sums a subset whose last member is f; returns as soon as a
/// value at most `stop2` is found.
fn min_resultant_last(zx: &[f64], zy: &[f64], f: (f64, f64), best2: f64, stop2: f64) -> f64 {
    let k = zx.len();
    let mut best2 = best2;
    if k < 3 {
        return best2;
    }
    let mut bestn = best2.sqrt();
    for a in 0..k - 2 {
        for b in a + 1..k - 1 {
            let px = zx[a] + zx[b];
            let py = zy[a] + zy[b];
            if (px * px + py * py).sqrt() - 2.0 >= bestn {
                continue;
            }
            for c in b + 1..k {
                let tx = px + zx[c];
                let ty = py + zy[c];
                let tn = (tx * tx + ty * ty).sqrt();
                if (tn - 1.0).abs() >= bestn {
                    continue;
                }
                let x = tx + f.0;
                let y = ty + f.1;
                let v = x * x + y * y;
                if v < best2 {
                    best2 = v;
                    bestn = v.sqrt();
                    if best2 <= stop2 {
                        return best2;
                    }
                }
            }
        }
    }
    best2
}

/// Over all 4-subsets of the unit vectors (zx, zy), the one with the smallest |sum|^2.
///
/// Exact branch-and-bound: with a partial sum T of k vectors and 4 - k still to add, the final
/// norm is at least |T| - (4 - k), so a branch whose bound cannot beat the best found is cut.
/// Returns as soon as a subset with |sum|^2 at most `stop2` is found (-inf: search to the end).
fn min_resultant4(zx: &[f64], zy: &[f64], stop2: f64) -> Option<([usize; 4], f64)> {
    let k = zx.len();
    if k < 4 {
        return None;
    }
    // Seed the bound with the first subset so pruning starts at once.
    let mut best = [0, 1, 2, 3];
    let sx = zx[0] + zx[1] + zx[2] + zx[3];
    let sy = zy[0] + zy[1] + zy[2] + zy[3];
    let mut best2 = sx * sx + sy * sy;
    let mut bestn = best2.sqrt();
    if best2 <= stop2 {
        return Some((best, best2));
    }
    for a in 0..k - 3 {
        for b in a + 1..k - 2 {
            let px = zx[a] + zx[b];
            let py = zy[a] + zy[b];
            // Two vectors to add: the result is at least |P| - 2.
            if (px * px + py * py).sqrt() - 2.0 >= bestn {
                continue;
            }
            for c in b + 1..k - 1 {
                let tx = px + zx[c];
                let ty = py + zy[c];
                let tn = (tx * tx + ty * ty).sqrt();
                if (tn - 1.0).abs() >= bestn {
                    continue;
                }
                let mut local_best = best2;
                let mut local_d = usize::MAX;
                for d in c + 1..k {
                    let x = tx + zx[d];
                    let y = ty + zy[d];
                    let v = x * x + y * y;
                    if v < local_best {
                        local_best = v;
                        local_d = d;
                    }
                }
                if local_d != usize::MAX {
                    best2 = local_best;
                    bestn = best2.sqrt();
                    best = [a, b, c, local_d];
                    if best2 <= stop2 {
                        return Some((best, best2));
                    }
                }
            }
        }
    }
    Some((best, best2))
}

/// Oracle for tests and benches: every 4-subset of the in-range anchors, PDoP by the matrix
/// form. Same conventions as [`best_subset`].
pub fn best_subset_brute_force(anchors: &[Vec2], s: Vec2, range_max: f64) -> Option<BestSubset> {
    let idx: Vec<usize> = (0..anchors.len())
        .filter(|&i| {
            let r = (s - anchors[i]).norm();
            r <= range_max && r >= MIN_ANCHOR_DISTANCE_M
        })
        .collect();
    let mut best: Option<BestSubset> = None;
    let k = idx.len();
    for a in 0..k {
        for b in a + 1..k {
            for c in b + 1..k {
                for d in c + 1..k {
                    let set = [idx[a], idx[b], idx[c], idx[d]];
                    let pts = set.map(|i| anchors[i]);
                    let p = pdop(&pts, s);
                    if p.is_finite() && best.is_none_or(|b| p < b.pdop) {
                        best = Some(BestSubset {
                            indices: set,
                            pdop: p,
                        });
                    }
                }
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    #[test]
    fn best_base_with_a_site_is_the_full_best_subset_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut checked = 0;
        for case in 0..400 {
            let n = case % 12;
            let map: Vec<Vec2> = (0..n)
                .map(|_| v2(rng.random_range(-40.0..40.0), rng.random_range(-40.0..40.0)))
                .collect();
            let s = v2(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
            // Some sites on the point itself or out of range.
            let site = match case % 7 {
                0 => s,
                1 => v2(200.0, 0.0),
                _ => v2(rng.random_range(-40.0..40.0), rng.random_range(-40.0..40.0)),
            };
            let enough = 1.3;
            let base = BestBase::new(&map, s, 30.0, enough);
            assert_eq!(base.base_pdop(), best_pdop(&map, s, 30.0), "case {case}");
            let mut all = map.clone();
            all.push(site);
            let full = best_pdop(&all, s, 30.0);
            let exact = base.pdop_with(site, true);
            assert_eq!(
                exact.to_bits(),
                full.to_bits(),
                "case {case}: {exact} vs {full}"
            );
            // Against the limit: a value within it when the exact one is, else the exact one.
            let quick = BestBase::new(&map, s, 30.0, enough).pdop_with(site, false);
            if full <= enough {
                assert!(quick <= enough, "case {case}");
            } else {
                assert_eq!(quick.to_bits(), full.to_bits(), "case {case}");
            }
            checked += full.is_finite() as usize;
        }
        assert!(checked > 100, "{checked} finite cases");
    }

    #[test]
    fn bases_with_a_site_are_the_full_nearest_key_and_planning_pdop_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let (mut ambiguous, mut finite, mut switched) = (0, 0, 0);
        let mut scratch = PdopScratch::default();
        for case in 0..2000 {
            let n = case % 11;
            // Half the maps on a 2 m lattice, so that equal distances (ties) occur.
            let map: Vec<Vec2> = (0..n)
                .map(|_| {
                    if case % 2 == 0 {
                        v2(
                            2.0 * rng.random_range(-12i32..12) as f64,
                            2.0 * rng.random_range(-12i32..12) as f64,
                        )
                    } else {
                        v2(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0))
                    }
                })
                .collect();
            let s = if case % 3 == 0 {
                v2(0.0, 0.0)
            } else {
                v2(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0))
            };
            let site = match case % 9 {
                0 => s,
                1 => v2(500.0, 0.0),
                2 if n > 0 => map[case % n],
                3 => s + v2(rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5)),
                _ => v2(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0)),
            };
            let tie = [0.3, 1.0, 2.5][case % 3];
            let mut all = map.clone();
            all.push(site);
            let full = planning_pdop(&mut scratch, &all, s, 25.0, Selection::Nearest, tie);
            let quick = PlanningBase::new(&map, s, 25.0, tie).pdop_with(site);
            assert_eq!(
                quick.to_bits(),
                full.to_bits(),
                "case {case}: {quick} vs {full}"
            );
            let key = NearestKeyBase::new(&map, s, 25.0).key_with(site);
            assert_eq!(key, nearest_indices(&all, s, 25.0), "case {case}");
            let plain = selected_pdop(&all, s, 25.0, Selection::Nearest);
            finite += full.is_finite() as usize;
            ambiguous += (full.is_finite() && full > plain + 1e-9) as usize;
            switched += (key.contains(&n) && n >= SUBSET_SIZE) as usize;
        }
        // The cases cover the tie margin's ambiguity and sites that enter the nearest 4.
        assert!(finite > 600, "{finite} finite");
        assert!(ambiguous > 100, "{ambiguous} ambiguous");
        assert!(switched > 100, "{switched} with the site among the nearest");
    }

    #[test]
    fn planning_within_agrees_with_planning_pdop_against_the_limit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let (mut yes, mut no) = (0, 0);
        for case in 0..600 {
            let map: Vec<Vec2> = (0..4 + case % 10)
                .map(|_| v2(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0)))
                .collect();
            let s = v2(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
            let limit = rng.random_range(1.05..2.0);
            for sel in [Selection::Best, Selection::Nearest] {
                let mut sc = PdopScratch::default();
                let p = planning_pdop(&mut sc, &map, s, 35.0, sel, 0.3);
                let w = planning_within(&mut sc, &map, s, 35.0, sel, 0.3, limit);
                assert_eq!(w, p <= limit, "case {case} {sel:?}: {p} vs {limit}");
                if w { yes += 1 } else { no += 1 }
            }
        }
        assert!(yes > 100 && no > 100, "{yes} within, {no} not");
    }

    #[test]
    fn square_centre_is_optimal() {
        let a = [v2(0.0, 0.0), v2(10.0, 0.0), v2(10.0, 10.0), v2(0.0, 10.0)];
        let p = pdop(&a, v2(5.0, 5.0));
        assert!((p - 1.0).abs() < 1e-12, "{p}");
        // Bearings 0, 45, 90, 135 degrees also reach the bound (reference note).
        let s = v2(0.0, 0.0);
        let fan: Vec<Vec2> = [0.0f64, 45.0, 90.0, 135.0]
            .iter()
            .map(|d| {
                let t = d.to_radians();
                s - v2(t.cos(), t.sin()) * 7.0
            })
            .collect();
        assert!((pdop(&fan, s) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn known_value_off_centre() {
        // Three anchors at bearings 0, 90, 180 deg: S = 1 + (-1) + 1 = 1, N = 3:
        // PDoP = sqrt(12 / 8).
        let s = v2(0.0, 0.0);
        let a = [v2(-5.0, 0.0), v2(0.0, -5.0), v2(5.0, 0.0)];
        assert!((pdop(&a, s) - (12.0f64 / 8.0).sqrt()).abs() < 1e-12);
        assert!((pdop_closed_form(&a, s) - (12.0f64 / 8.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn collinear_is_infinite() {
        let a = [v2(0.0, 0.0), v2(1.0, 0.0), v2(2.0, 0.0), v2(3.0, 0.0)];
        assert_eq!(pdop(&a, v2(5.0, 0.0)), f64::INFINITY);
        assert_eq!(pdop_closed_form(&a, v2(5.0, 0.0)), f64::INFINITY);
        assert!(best_subset(&a, v2(5.0, 0.0), 60.0).is_none());
    }

    #[test]
    fn range_and_count_limits() {
        let a = [
            v2(0.0, 0.0),
            v2(10.0, 0.0),
            v2(10.0, 10.0),
            v2(0.0, 10.0),
            v2(100.0, 0.0),
        ];
        let b = best_subset(&a, v2(5.0, 5.0), 60.0).unwrap();
        assert_eq!(b.indices, [0, 1, 2, 3]);
        assert!(best_subset(&a[..3], v2(5.0, 5.0), 60.0).is_none());
        // Only three within 7.1 m of (5,5)? All four corners are 7.07 m away: in range.
        assert!(best_subset(&a, v2(5.0, 5.0), 7.08).is_some());
        assert!(best_subset(&a, v2(5.0, 5.0), 7.0).is_none());
    }

    #[test]
    fn anchor_at_the_point_is_left_out() {
        let a = [
            v2(5.0, 5.0),
            v2(0.0, 0.0),
            v2(10.0, 0.0),
            v2(10.0, 10.0),
            v2(0.0, 10.0),
        ];
        let b = best_subset(&a, v2(5.0, 5.0), 60.0).unwrap();
        assert_eq!(b.indices, [1, 2, 3, 4]);
    }

    #[test]
    fn fast_equals_brute_force_on_a_grid() {
        let mut anchors = Vec::new();
        for i in 0..5 {
            for j in 0..4 {
                anchors.push(v2(i as f64 * 7.3 + (j as f64) * 0.7, j as f64 * 9.1));
            }
        }
        for x in 0..8 {
            for y in 0..6 {
                let s = v2(x as f64 * 5.0 - 3.0, y as f64 * 6.0 - 2.0);
                let f = best_subset(&anchors, s, 25.0);
                let b = best_subset_brute_force(&anchors, s, 25.0);
                match (f, b) {
                    (Some(f), Some(b)) => assert!((f.pdop - b.pdop).abs() < 1e-9 * b.pdop),
                    (None, None) => {}
                    other => panic!("mismatch at {s:?}: {other:?}"),
                }
            }
        }
    }
}
