//! The studies and the post-flight tools, built on every layer below.
//!
//! - [`montecarlo`]: the paper's Monte Carlo study of the drop error (`ganpd montecarlo`).
//! - [`calibration`]: fitting the ranging model from surveyed samples (`ganpd calibrate`).
//! - [`experiments`]: the paper's experiments: planner comparison, Taguchi tuning, PDoP maps.
//! - [`fewest`]: `ganpd fewest`, the planners against a bounded exhaustive search.
//! - [`plot`]: self-contained SVG figures.
//! - [`anchor_tracks`]: the dropped anchors' estimates over time, for the review.
//! - [`review`]: `ganpd review` and `ganpd export`, from the flight record.
//! - [`replan`]: `ganpd replan`, the planner's calls repeated from the flight record.

pub mod anchor_tracks;
pub mod calibration;
pub mod experiments;
pub mod fewest;
pub mod montecarlo;
pub mod plot;
pub mod replan;
pub mod review;
