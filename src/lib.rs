//! ganpd: an onboard autonomy daemon that drops UWB anchors as a drone explores, so that its UWB
//! positioning never degrades past a PDoP limit (the GANP method of Santoro, Brunelli and
//! Fontanelli, IEEE Sensors Journal 2021).
//!
//! # Layout
//! The modules are layers, lowest first; a module names only lower layers
//! (`tests/layering.rs` keeps the rule):
//!
//! 0. [`math`]: plane geometry, PDoP, the ranging model, WLS multilateration, the offset of a
//!    dropped anchor. No I/O, no clock, no random source of its own. [`addr`]: the anchors'
//!    short address, the one value type every layer shares.
//! 1. [`dwm`] (the DWM1001 serial protocols), [`mav`] (MAVLink frames, signing, the autopilot
//!    link, the map-to-NED transform, endpoint addresses), [`nav`] (the anchor map and range
//!    fusion): sans-IO, each on [`math`] alone.
//! 2. [`planner`]: GANP, the trivial rule, the offline yardstick, deployment manoeuvres.
//! 3. [`mission`]: the mission state machine, scenarios, and the mission set-up from them.
//! 4. [`config`]: the daemon's layered, validated configuration, mapped onto the lower
//!    layers' parameter structs.
//! 5. [`record`]: the flight record: typed records, the JSON-lines, MCAP and Foxglove
//!    encodings, the tolerant reader.
//! 6. [`daemon`] (`ganpd run`: the sans-IO core and its tokio drivers) and [`sim`] (the
//!    kinematic mission simulator).
//! 7. [`sitl`]: simulated endpoints for the real daemon.
//! 8. [`tools`]: the studies and the post-flight tools (Monte Carlo, calibration, the paper's
//!    experiments, plots, review, replan).
//!
//! The lower layers take plain parameter structs; callers pass seeded generators and times in.

pub mod addr;
pub mod config;
pub mod daemon;
pub mod dwm;
pub mod math;
pub mod mav;
pub mod mission;
pub mod nav;
pub mod planner;
pub mod record;
pub mod sim;
pub mod sitl;
pub mod tools;
