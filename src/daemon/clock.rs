//! The core's time source as the drivers read it: seconds since an epoch, optionally running
//! faster than the wall clock, optionally pausing when the machine pauses.
//!
//! On a drone it is the wall clock (speedup 1, no pause). In SITL the daemon's drivers and the
//! simulated endpoints read one shared clock that runs `speedup` times faster than the wall
//! clock. Between two readings the clock advances by at most `max_step` of wall time: when the
//! whole machine stops for longer (this CI machine freezes for 100-220 ms every few seconds, as
//! an idle, unrelated process sees: README, "SITL"), simulated time stops too, as PX4's SITL
//! does with its lockstep simulator, instead of jumping `speedup` times the freeze ahead and
//! showing the simulated autopilot a setpoint gap that no flight computer produced.

use std::sync::Mutex;
use std::time::{Duration, Instant};

/// A monotonic clock in seconds; see the module documentation.
#[derive(Debug)]
pub struct Clock {
    speedup: f64,
    max_step: Option<Duration>,
    /// Seconds at the last reading, and the wall instant of that reading.
    last: Mutex<(f64, Instant)>,
    /// Wall time skipped so far (pauses longer than `max_step`), seconds.
    skipped: Mutex<f64>,
}

impl Clock {
    /// The wall clock from now.
    pub fn wall() -> Self {
        Self::new(1.0, None)
    }

    /// `speedup` times the wall clock from now; with `max_step`, a pause of the machine longer
    /// than it counts as `max_step`.
    pub fn new(speedup: f64, max_step: Option<Duration>) -> Self {
        Self {
            speedup: speedup.max(1e-3),
            max_step,
            last: Mutex::new((0.0, Instant::now())),
            skipped: Mutex::new(0.0),
        }
    }

    /// Simulated seconds per wall second.
    pub fn speedup(&self) -> f64 {
        self.speedup
    }

    /// Seconds since the epoch.
    pub fn now(&self) -> f64 {
        let wall = Instant::now();
        let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        let mut dt = wall.saturating_duration_since(last.1);
        if let Some(cap) = self.max_step {
            if dt > cap {
                tracing::debug!(
                    at_s = last.0,
                    wall_ms = dt.as_secs_f64() * 1e3,
                    "machine paused; the clock counts {} ms of it",
                    cap.as_millis()
                );
                *self.skipped.lock().unwrap_or_else(|e| e.into_inner()) += (dt - cap).as_secs_f64();
                dt = cap;
            }
        }
        last.0 += dt.as_secs_f64() * self.speedup;
        last.1 = wall;
        last.0
    }

    /// The wall instant at which the clock will read `t` seconds, if the machine does not pause
    /// before then (now, if `t` has passed).
    pub fn deadline(&self, t: f64) -> Instant {
        let now = self.now();
        let ahead = ((t - now) / self.speedup).max(0.0);
        Instant::now() + Duration::from_secs_f64(ahead.min(1e6))
    }

    /// Wall seconds the clock did not count (machine pauses longer than `max_step`).
    pub fn skipped_s(&self) -> f64 {
        *self.skipped.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_clock_runs_faster_and_is_monotonic() {
        let c = Clock::new(10.0, None);
        let a = c.now();
        std::thread::sleep(Duration::from_millis(20));
        let b = c.now();
        assert!(b - a >= 0.2, "{a} {b}");
        assert!(c.now() >= b);
    }

    #[test]
    fn a_pause_longer_than_max_step_counts_as_max_step() {
        let c = Clock::new(10.0, Some(Duration::from_millis(5)));
        let a = c.now();
        // Nobody reads the clock for 60 ms: a "pause" of the machine as the clock sees it.
        std::thread::sleep(Duration::from_millis(60));
        let b = c.now();
        assert!((b - a - 0.05).abs() < 1e-9, "advanced {}", b - a);
        assert!(c.skipped_s() >= 0.054, "{}", c.skipped_s());
    }

    #[test]
    fn deadline_maps_clock_seconds_to_wall_time() {
        // 0.4 clock seconds at 4x are 0.1 s of wall time from the moment `t` was read: the
        // deadline lies between 0.1 s after the wall instant before that reading and 0.1 s
        // after the one after the deadline was computed, however long the thread was
        // descheduled in between (this machine pauses for 100-220 ms).
        let c = Clock::new(4.0, None);
        let before = Instant::now();
        let t = c.now();
        let d = c.deadline(t + 0.4);
        let after = Instant::now();
        let tenth = Duration::from_millis(100);
        let slack = Duration::from_micros(1);
        assert!(
            d + slack >= before + tenth && d <= after + tenth + slack,
            "deadline {:?} after `before`, the window {:?}",
            d - before,
            after - before
        );
        assert!(c.deadline(t - 1.0) <= Instant::now());
    }
}
