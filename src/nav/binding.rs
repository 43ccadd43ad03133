//! Which short address a dropped anchor answers to.
//!
//! A spare module's UWB short address is fixed in its firmware; the operator may list the
//! spares' addresses in release order (`spare_ids`), or leave them to be learned. After every
//! confirmed release the [`Binder`] opens a window (`window_s`, 10 s by default) and watches the
//! ids the tag ranges to:
//!
//! - a **learned** drop is bound to the one new id (not in the map, not heard before the
//!   release) whose ranges agree with the drop estimate (`gate_m` on the slant range, at least
//!   `min_consistent` times, over at least `confirm_s`). Until then the anchor is not in the
//!   map: neither fusion nor the planner counts it.
//! - a **listed** drop is in the map at once; hearing its id ends the window. If instead one
//!   new id agrees with the drop, the list was wrong and the anchor is re-bound to it.
//! - two new ids that both agree with one drop (two modules fell, or a stranger switched on):
//!   neither is bound, both are named.
//! - a window that closes with nothing bound, and an unknown id heard outside any window, are
//!   each said once (per drop, per id); nothing is silently ignored.
//!
//! Sans-IO: times are passed in, the outcomes are returned as [`Binding`] values for the
//! mission to apply and record.

use super::anchors::AnchorMap;
use super::fusion::RangeSample;
use crate::math::geometry::Vec2;
use crate::math::ranging::RangeCalibration;
use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// Settings of the address binding (`[anchors]` in the daemon's configuration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BindingSettings {
    /// How long after a release a new id may be bound to it, seconds.
    pub window_s: f64,
    /// A new id is bound only after it has been heard this long (a second new id in that time
    /// makes the drop ambiguous), seconds.
    pub confirm_s: f64,
    /// Ranges to the new id that must agree with the drop estimate before it is bound.
    pub min_consistent: u32,
    /// Largest difference between a measured slant range (bias-corrected) and the one the drop
    /// estimate and the drone's fix predict, metres, beyond 3 sigma of the drop estimate.
    pub gate_m: f64,
}

impl Default for BindingSettings {
    fn default() -> Self {
        Self {
            window_s: 10.0,
            confirm_s: 1.0,
            min_consistent: 3,
            gate_m: 1.0,
        }
    }
}

/// A new id heard in a drop's window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Its short address.
    pub id: u16,
    /// First heard, mission seconds.
    pub first_t: f64,
    /// Ranges that agreed with the drop estimate, and that did not.
    pub consistent: u32,
    pub inconsistent: u32,
}

impl Candidate {
    fn agrees(&self, s: &BindingSettings) -> bool {
        self.consistent >= s.min_consistent && self.consistent >= 4 * self.inconsistent
    }
}

/// A released anchor whose address is not settled yet (persisted with the mission progress).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PendingDrop {
    /// The drop's number in the mission, from 1.
    pub drop: usize,
    /// The listed address, or the provisional label of a learned drop.
    pub label: u16,
    /// The address came from `spare_ids` (the anchor is in the map under `label`).
    pub listed: bool,
    /// Release time, mission seconds (after a restart, the first epoch's: the daemon's clock
    /// starts again with the process, so the window reopens then).
    pub t: f64,
    /// The drone's estimate at the drop, map frame.
    pub estimate: [f64; 2],
    /// Its covariance, row-major, m^2.
    pub covariance: [f64; 4],
    /// New ids heard in the window (not persisted: a restart hears them again).
    #[serde(skip)]
    pub candidates: Vec<Candidate>,
    /// Restored after a restart: the window reopens at the next epoch.
    #[serde(skip)]
    reopen: bool,
}

impl PendingDrop {
    /// A drop released at `t`.
    pub fn new(
        drop: usize,
        label: u16,
        listed: bool,
        t: f64,
        estimate: Vec2,
        cov: Matrix2<f64>,
    ) -> Self {
        Self {
            drop,
            label,
            listed,
            t,
            estimate: [estimate.x, estimate.y],
            covariance: [cov[(0, 0)], cov[(0, 1)], cov[(1, 0)], cov[(1, 1)]],
            candidates: Vec::new(),
            reopen: false,
        }
    }

    /// The drop estimate.
    pub fn estimate(&self) -> Vec2 {
        Vec2::new(self.estimate[0], self.estimate[1])
    }

    /// The drop covariance.
    pub fn covariance(&self) -> Matrix2<f64> {
        let c = self.covariance;
        Matrix2::new(c[0], c[1], c[2], c[3])
    }
}

/// What the binder decided in an epoch.
#[derive(Debug, Clone, PartialEq)]
pub enum Binding {
    /// A learned drop answers to `id`: add it to the map.
    Bound { pending: PendingDrop, id: u16 },
    /// A listed drop's id was heard.
    Confirmed { drop: usize, id: u16 },
    /// A listed drop answers to `id`, not to its listed `label`: rename it in the map.
    Rebound { drop: usize, listed: u16, id: u16 },
    /// Several new ids agree with the drop: none is bound.
    Ambiguous { pending: PendingDrop, ids: Vec<u16> },
    /// The window closed with nothing bound.
    NotHeard { pending: PendingDrop },
    /// An id not in the map, heard outside any drop's window (said once per id).
    Unknown { id: u16 },
}

/// The address binder of one mission.
#[derive(Debug, Clone, Default)]
pub struct Binder {
    settings: BindingSettings,
    pending: Vec<PendingDrop>,
    /// Ids not in the map that can no longer be bound (heard outside a window, or left over
    /// from an ambiguous or closed one): already said, ignored from now on.
    strangers: BTreeSet<u16>,
    /// Ids this binder bound (known from then on, whether or not the caller's map has them yet).
    bound: BTreeSet<u16>,
}

impl Binder {
    /// A binder with `settings` and, after a restart, the drops still pending.
    pub fn new(settings: BindingSettings, pending: Vec<PendingDrop>) -> Self {
        let pending = pending
            .into_iter()
            .map(|p| PendingDrop {
                reopen: true,
                candidates: Vec::new(),
                ..p
            })
            .collect();
        Self {
            settings,
            pending,
            strangers: BTreeSet::new(),
            bound: BTreeSet::new(),
        }
    }

    /// Open the window of a confirmed release.
    pub fn expect(&mut self, p: PendingDrop) {
        self.pending.push(p);
    }

    /// True while drop number `drop` waits for its address.
    pub fn is_pending(&self, drop: usize) -> bool {
        self.pending.iter().any(|p| p.drop == drop)
    }

    /// The drops still waiting, oldest first.
    pub fn pending(&self) -> &[PendingDrop] {
        &self.pending
    }

    /// What a restart needs of the drops still waiting: without the candidates heard so far,
    /// so that the persisted state changes when a drop is released or settled, not at every
    /// epoch of its window.
    pub fn persisted(&self) -> Vec<PendingDrop> {
        self.pending
            .iter()
            .map(|p| PendingDrop {
                candidates: Vec::new(),
                ..p.clone()
            })
            .collect()
    }

    /// One epoch of ranges at `now`, the tag `altitude_m` above the dropped anchors' plane and,
    /// if known, at `position` (the latest fix). `cal` corrects the ranges' bias.
    pub fn observe(
        &mut self,
        now: f64,
        ranges: &[RangeSample],
        altitude_m: f64,
        position: Option<Vec2>,
        map: &AnchorMap,
        cal: &RangeCalibration,
    ) -> Vec<Binding> {
        let s = self.settings;
        let mut out = Vec::new();
        for p in &mut self.pending {
            if p.reopen {
                p.t = now;
                p.reopen = false;
            }
        }
        for r in ranges {
            if map.index_of(r.id).is_some() {
                if let Some(k) = self
                    .pending
                    .iter()
                    .position(|p| p.listed && p.label == r.id)
                {
                    let p = self.pending.remove(k);
                    out.push(Binding::Confirmed {
                        drop: p.drop,
                        id: r.id,
                    });
                }
                continue;
            }
            if self.strangers.contains(&r.id) || self.bound.contains(&r.id) {
                continue;
            }
            if self.pending.is_empty() {
                self.strangers.insert(r.id);
                out.push(Binding::Unknown { id: r.id });
                continue;
            }
            let measured = cal.correct(r.range_m);
            for p in &mut self.pending {
                let k = match p.candidates.iter().position(|c| c.id == r.id) {
                    Some(k) => k,
                    None => {
                        p.candidates.push(Candidate {
                            id: r.id,
                            first_t: now,
                            consistent: 0,
                            inconsistent: 0,
                        });
                        p.candidates.len() - 1
                    }
                };
                let Some(at) = position else { continue };
                let horizontal = (at - p.estimate()).norm();
                let expected = horizontal.hypot(altitude_m);
                let spread = p.covariance().trace().max(0.0).sqrt();
                let c = &mut p.candidates[k];
                if (measured - expected).abs() <= s.gate_m + 3.0 * spread {
                    c.consistent += 1;
                } else {
                    c.inconsistent += 1;
                }
            }
        }
        self.decide(now, &mut out);
        out
    }

    fn decide(&mut self, now: f64, out: &mut Vec<Binding>) {
        let s = self.settings;
        let mut bound: Vec<u16> = Vec::new();
        let mut k = 0;
        while k < self.pending.len() {
            self.pending[k]
                .candidates
                .retain(|c| !bound.contains(&c.id));
            let p = &self.pending[k];
            let agreeing: Vec<&Candidate> = p.candidates.iter().filter(|c| c.agrees(&s)).collect();
            let ids: Vec<u16> = agreeing.iter().map(|c| c.id).collect();
            let ready = agreeing.len() == 1 && now - agreeing[0].first_t >= s.confirm_s;
            let closed = now - p.t > s.window_s;
            if agreeing.len() >= 2 {
                let p = self.pending.remove(k);
                self.retire(&p, &[]);
                out.push(Binding::Ambiguous { pending: p, ids });
            } else if ready {
                let id = ids[0];
                let p = self.pending.remove(k);
                self.retire(&p, &[id]);
                bound.push(id);
                self.bound.insert(id);
                out.push(if p.listed {
                    Binding::Rebound {
                        drop: p.drop,
                        listed: p.label,
                        id,
                    }
                } else {
                    Binding::Bound { pending: p, id }
                });
            } else if closed {
                let p = self.pending.remove(k);
                self.retire(&p, &[]);
                out.push(Binding::NotHeard { pending: p });
            } else {
                k += 1;
            }
        }
    }

    /// A window ends: its candidates not bound (and not still candidates of an open window)
    /// become strangers.
    fn retire(&mut self, p: &PendingDrop, keep: &[u16]) {
        for c in &p.candidates {
            let elsewhere = self
                .pending
                .iter()
                .any(|q| q.candidates.iter().any(|d| d.id == c.id));
            if !keep.contains(&c.id) && !elsewhere {
                self.strangers.insert(c.id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::geometry::v2;

    const ALT: f64 = 1.5;

    fn cal() -> RangeCalibration {
        RangeCalibration {
            bias_m: 0.0,
            bias_per_m: 0.0,
            sigma_m: 0.03,
        }
    }

    fn map() -> AnchorMap {
        AnchorMap::surveyed([
            (0x1001, v2(0.0, 0.0), 0.0),
            (0x1002, v2(20.0, 0.0), 0.0),
            (0x1003, v2(0.0, 20.0), 0.0),
            (0x1004, v2(20.0, 20.0), 0.0),
        ])
    }

    fn range(id: u16, from: Vec2, to: Vec2) -> RangeSample {
        RangeSample {
            id,
            range_m: (from - to).norm().hypot(ALT),
        }
    }

    fn drop_at(n: usize, label: u16, listed: bool, t: f64, at: Vec2) -> PendingDrop {
        PendingDrop::new(n, label, listed, t, at, Matrix2::identity() * 0.0025)
    }

    /// Epochs at 10 Hz from `t0` to `t1` with the drone at `drone` hearing `anchors`.
    fn fly(
        b: &mut Binder,
        m: &AnchorMap,
        t0: f64,
        t1: f64,
        drone: Vec2,
        anchors: &[(u16, Vec2)],
    ) -> Vec<Binding> {
        let mut out = Vec::new();
        let mut t = t0;
        while t <= t1 + 1e-9 {
            let r: Vec<RangeSample> = anchors
                .iter()
                .map(|(id, a)| range(*id, drone, *a))
                .collect();
            out.extend(b.observe(t, &r, ALT, Some(drone), m, &cal()));
            t += 0.1;
        }
        out
    }

    #[test]
    fn a_learned_drop_binds_to_the_one_new_id_after_the_confirmation_time() {
        let m = map();
        let mut b = Binder::new(BindingSettings::default(), Vec::new());
        let site = v2(10.0, 10.0);
        b.expect(drop_at(1, 0xD001, false, 0.0, site));
        // The module joins after 2 s; until then nothing new is heard.
        assert!(fly(&mut b, &m, 0.0, 2.0, site, &[(0x1001, v2(0.0, 0.0))]).is_empty());
        let early = fly(&mut b, &m, 2.1, 2.9, site, &[(0x5001, site)]);
        assert!(early.is_empty(), "bound before confirm_s: {early:?}");
        let out = fly(&mut b, &m, 3.0, 3.3, site, &[(0x5001, site)]);
        assert_eq!(out.len(), 1, "{out:?}");
        let Binding::Bound { pending, id } = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!((*id, pending.drop), (0x5001, 1));
        assert!(!b.is_pending(1));
    }

    #[test]
    fn two_new_ids_in_one_window_bind_neither_and_later_drops_still_bind() {
        let m = map();
        let mut b = Binder::new(BindingSettings::default(), Vec::new());
        let site = v2(10.0, 10.0);
        b.expect(drop_at(1, 0xD001, false, 0.0, site));
        let both = [(0x5001, site), (0x7777, site + v2(0.3, 0.0))];
        // Two epochs: both heard, neither yet agreeing 3 times; heard in the window, but not
        // in what is persisted.
        let during = fly(&mut b, &m, 0.1, 0.2, site, &both);
        assert!(during.is_empty(), "{during:?}");
        assert_eq!(b.pending()[0].candidates.len(), 2);
        assert!(b.persisted()[0].candidates.is_empty());
        let out = fly(&mut b, &m, 0.3, 2.0, site, &both);
        assert_eq!(out.len(), 1, "{out:?}");
        let Binding::Ambiguous { ids, .. } = &out[0] else {
            panic!("{out:?}")
        };
        assert_eq!(ids, &vec![0x5001, 0x7777]);
        // Both are ignored from now on; the next drop binds its own new id.
        let site2 = v2(14.0, 10.0);
        b.expect(drop_at(2, 0xD002, false, 3.0, site2));
        let mut heard = both.to_vec();
        heard.push((0x5002, site2));
        let out = fly(&mut b, &m, 3.1, 5.0, site2, &heard);
        assert!(
            matches!(out.as_slice(), [Binding::Bound { id: 0x5002, .. }]),
            "{out:?}"
        );
    }

    #[test]
    fn a_new_id_whose_ranges_disagree_with_the_drop_is_not_bound() {
        let m = map();
        let mut b = Binder::new(BindingSettings::default(), Vec::new());
        let site = v2(10.0, 10.0);
        b.expect(drop_at(1, 0xD001, false, 0.0, site));
        // A stranger 6 m away switches on in the window; the real module never joins.
        let out = fly(
            &mut b,
            &m,
            0.1,
            10.5,
            site,
            &[(0x7777, site + v2(6.0, 0.0))],
        );
        assert!(
            matches!(out.as_slice(), [Binding::NotHeard { pending }] if pending.drop == 1),
            "{out:?}"
        );
        // Heard again later: it stays ignored (said once, when the window closed).
        assert!(fly(&mut b, &m, 11.0, 12.0, site, &[(0x7777, site)]).is_empty());
    }

    #[test]
    fn listed_drops_confirm_at_once_or_rebind_to_the_id_that_answers() {
        let mut m = map();
        m.add_dropped(
            0xD001,
            0.0,
            v2(10.0, 10.0),
            Matrix2::identity() * 0.0025,
            0.0,
        );
        let mut b = Binder::new(BindingSettings::default(), Vec::new());
        b.expect(drop_at(1, 0xD001, true, 0.0, v2(10.0, 10.0)));
        let out = fly(
            &mut b,
            &m,
            0.1,
            0.1,
            v2(10.0, 10.0),
            &[(0xD001, v2(10.0, 10.0))],
        );
        assert_eq!(
            out,
            vec![Binding::Confirmed {
                drop: 1,
                id: 0xD001
            }]
        );
        // The list was wrong: D002 is listed, 5002 answers from the drop site.
        let site = v2(14.0, 10.0);
        m.add_dropped(0xD002, 1.0, site, Matrix2::identity() * 0.0025, 0.0);
        b.expect(drop_at(2, 0xD002, true, 1.0, site));
        let out = fly(&mut b, &m, 1.1, 2.5, site, &[(0x5002, site)]);
        assert_eq!(
            out,
            vec![Binding::Rebound {
                drop: 2,
                listed: 0xD002,
                id: 0x5002
            }]
        );
    }

    #[test]
    fn an_unknown_id_outside_any_window_is_said_once() {
        let m = map();
        let mut b = Binder::new(BindingSettings::default(), Vec::new());
        let out = fly(
            &mut b,
            &m,
            0.0,
            1.0,
            v2(5.0, 5.0),
            &[(0x1001, v2(0.0, 0.0)), (0x9999, v2(3.0, 3.0))],
        );
        assert_eq!(out, vec![Binding::Unknown { id: 0x9999 }]);
    }

    #[test]
    fn a_restored_pending_drop_reopens_its_window_at_the_next_epoch() {
        let m = map();
        let site = v2(10.0, 10.0);
        let p = drop_at(1, 0xD001, false, 500.0, site);
        let mut b = Binder::new(BindingSettings::default(), vec![p]);
        // Persisted again before any epoch: a number, not a NaN (JSON has none), and no
        // candidates.
        let text = serde_json::to_string(&b.persisted()).unwrap();
        let back: Vec<PendingDrop> = serde_json::from_str(&text).unwrap();
        assert_eq!((back.len(), back[0].t), (1, 500.0), "{text}");
        // The restarted daemon's clock starts again near 0: the window is open from then.
        let out = fly(&mut b, &m, 3.0, 4.5, site, &[(0x5001, site)]);
        assert!(
            matches!(out.as_slice(), [Binding::Bound { id: 0x5001, .. }]),
            "{out:?}"
        );
    }
}
