//! Mission figures, computed one way for the kinematic simulator, the SITL runner and the
//! flight review: the truth along the track (distance, PDoP against p^m) and RMS errors.

use crate::math::geometry::Vec2;
use crate::math::pdop::capped;

/// A root-mean-square accumulator; 0 when empty.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rms {
    sum_sq: f64,
    n: usize,
}

impl Rms {
    /// Add one error.
    pub fn add(&mut self, e: f64) {
        self.sum_sq += e * e;
        self.n += 1;
    }

    /// Add the distance between a believed and a true point.
    pub fn add_between(&mut self, believed: Vec2, truth: Vec2) {
        self.add((believed - truth).norm());
    }

    /// How many were added.
    pub fn count(&self) -> usize {
        self.n
    }

    /// The RMS, 0 when nothing was added.
    pub fn value(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sum_sq / self.n as f64).sqrt()
        }
    }
}

/// The true track of a flight, judged against p^m: distance flown, the largest PDoP in the air
/// (capped for reports), and the rows and time above the limit.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthTrack {
    pdop_max: f64,
    /// True distance flown, metres.
    pub distance_m: f64,
    /// Largest PDoP of an airborne row (raw; [`TruthTrack::max_pdop`] caps it).
    max_raw: f64,
    /// Largest PDoP of the second selection (the tag's nearest 4) of an airborne row.
    max_second_raw: f64,
    /// Airborne rows above p^m.
    pub rows_above: usize,
    /// Airborne rows whose second selection (the tag's nearest 4) is above p^m.
    pub second_rows_above: usize,
    /// The first such row: (time, PDoP).
    pub second_first_above: Option<(f64, f64)>,
    /// Airborne time above p^m, seconds (each row counts the time since the previous one).
    pub time_above_s: f64,
    last_xy: Option<Vec2>,
    last_t: Option<f64>,
}

impl TruthTrack {
    /// An empty track judged against `pdop_max`.
    pub fn new(pdop_max: f64) -> Self {
        Self {
            pdop_max,
            distance_m: 0.0,
            max_raw: 0.0,
            max_second_raw: 0.0,
            rows_above: 0,
            second_rows_above: 0,
            second_first_above: None,
            time_above_s: 0.0,
            last_xy: None,
            last_t: None,
        }
    }

    /// The vehicle moved by `d` metres.
    pub fn moved(&mut self, d: f64) {
        self.distance_m += d;
    }

    /// The vehicle is at `xy`: the distance from where it was last is flown.
    pub fn move_to(&mut self, xy: Vec2) {
        if let Some(p) = self.last_xy {
            self.distance_m += (xy - p).norm();
        }
        self.last_xy = Some(xy);
    }

    /// A truth row at `t`: the PDoP of the judged selection, and of a second one (the tag's
    /// nearest 4 beside the best 4; pass the same value when there is none). Only airborne
    /// rows count; a row's time above p^m is the time since the previous row.
    pub fn row(&mut self, t: f64, airborne: bool, pdop: f64, second: f64) {
        let dt = self.last_t.map_or(0.0, |t0| (t - t0).max(0.0));
        self.last_t = Some(t);
        if !airborne {
            return;
        }
        self.max_raw = self.max_raw.max(pdop);
        self.max_second_raw = self.max_second_raw.max(second);
        if second > self.pdop_max {
            self.second_rows_above += 1;
            self.second_first_above = self.second_first_above.or(Some((t, second)));
        }
        if pdop > self.pdop_max {
            self.rows_above += 1;
            self.time_above_s += dt;
        }
    }

    /// The largest PDoP in the air, capped for reports.
    pub fn max_pdop(&self) -> f64 {
        capped(self.max_raw)
    }

    /// The largest second-selection PDoP in the air, capped.
    pub fn max_second_pdop(&self) -> f64 {
        capped(self.max_second_raw)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rms_and_the_track_count_what_they_should() {
        let mut r = Rms::default();
        assert_eq!(r.value(), 0.0);
        r.add(3.0);
        r.add_between(Vec2::new(4.0, 0.0), Vec2::new(0.0, 0.0));
        assert!((r.value() - 12.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(r.count(), 2);

        let mut t = TruthTrack::new(1.5);
        t.move_to(Vec2::new(0.0, 0.0));
        t.move_to(Vec2::new(3.0, 4.0));
        t.moved(1.0);
        assert_eq!(t.distance_m, 6.0);
        t.row(0.0, false, 9.0, 9.0); // on the ground: not judged
        t.row(0.1, true, 1.2, 1.3);
        t.row(0.3, true, 1.6, 2.0); // 0.2 s above
        t.row(0.4, true, f64::INFINITY, 1.4); // undefined: above, capped in the report
        assert_eq!(t.rows_above, 2);
        assert_eq!(t.second_rows_above, 1);
        assert_eq!(t.second_first_above, Some((0.3, 2.0)));
        assert!((t.time_above_s - 0.3).abs() < 1e-12);
        assert_eq!(t.max_pdop(), 99.0);
        assert_eq!(t.max_second_pdop(), 2.0);
    }
}
