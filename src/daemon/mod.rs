//! The onboard daemon (`ganpd run`).
//!
//! - [`core`]: the sans-IO autonomy core (fusion, mission, autopilot link, failsafes);
//! - [`run`]: the tokio drivers that move bytes between endpoints and the core;
//! - [`service`]: start-up checks, logging, signals, exit codes;
//! - [`state`]: the persisted anchor map and mission progress;
//! - [`link`]: MAVLink endpoint addresses;
//! - [`mcap`], [`foxglove`]: the flight record as MCAP, with Foxglove's well-known schemas.

pub mod core;
pub mod foxglove;
pub mod link;
pub mod mcap;
pub mod run;
pub mod service;
pub mod state;
