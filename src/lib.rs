//! ganpd: an onboard autonomy daemon that drops UWB anchors as a drone explores, so that its UWB
//! positioning never degrades past a PDoP limit (the GANP method of Santoro, Brunelli and
//! Fontanelli, IEEE Sensors Journal 2021).
//!
//! # Layout
//! - [`geometry`]: points and polylines in the map frame (x east, y north, metres).
//! - [`pdop`]: 2-D PDoP and the exact best 4-anchor subset D_k(s).
//! - [`ranging`]: the ranging model (linear bias, noise), calibration correction, slant-range
//!   projection.
//! - [`calibration`]: fitting the ranging model from surveyed samples (`ganpd calibrate`).
//! - [`multilateration`]: the WLS fix on squared-range differences and its covariance Xi, and an
//!   LM refinement on raw ranges.
//! - [`offset`]: the constant offset of a dropped anchor by LM and by linearised LS.
//! - [`montecarlo`]: the paper's Monte Carlo study of the drop error (`ganpd montecarlo`).
//! - [`scenario`]: mission scenarios (TOML) with validation that names file and key.
//! - [`anchors`]: the anchor map, dropped anchors and their offset estimation.
//! - [`dwm`]: the DWM1001 serial protocols (shell `lec` and TLV), sans-IO codecs and session.
//! - [`fusion`]: DWM1001 ranges to a fix (projection, best 4, WLS, residual test).
//! - [`planner`]: GANP, the trivial rule, the offline yardstick, deployment manoeuvres.
//! - [`mission`]: the mission state machine (Mission, Deployment, Placed, end actions).
//! - [`sim`]: the kinematic mission simulator (`ganpd simulate`).
//! - [`experiments`]: the paper's experiments: planner comparison, Taguchi tuning, PDoP maps.
//! - [`plot`]: self-contained SVG figures.
//! - [`config`]: the daemon's layered, validated configuration.
//! - [`mav`]: MAVLink frames and the autopilot link, sans-IO.
//! - [`daemon`]: `ganpd run`, the tokio drivers around the core.
//!
//! The mathematical modules do no I/O, read no clock and own no random source: callers pass
//! seeded generators and times in.

pub mod anchors;
pub mod calibration;
pub mod clock;
pub mod config;
pub mod daemon;
pub mod dwm;
pub mod experiments;
pub mod fusion;
pub mod geometry;
pub mod mav;
pub mod mission;
pub mod montecarlo;
pub mod multilateration;
pub mod offset;
pub mod pdop;
pub mod planner;
pub mod plot;
pub mod ranging;
pub mod replan;
pub mod review;
pub mod scenario;
pub mod sim;
pub mod sitl;
