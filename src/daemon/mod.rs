//! The onboard daemon (`ganpd run`).
//!
//! - [`check`]: `ganpd check`, the preflight check (DWM1001, heartbeat, parameters);
//! - [`download`]: the path from the autopilot's mission, before the core starts;
//! - [`core`]: the sans-IO autonomy core (fusion, mission, autopilot link, failsafes);
//! - [`failsafe`]: the failsafes (holds, hysteresis, escalation, the return route);
//! - [`run`]: the tokio drivers that move bytes between endpoints and the core;
//! - [`service`]: start-up checks, logging, signals, exit codes;
//! - [`state`]: the persisted anchor map and mission progress;
//! - [`clock`]: the core's clock as the drivers read it (wall, or SITL's pausing clock).

pub mod check;
pub mod clock;
pub mod core;
pub mod download;
pub mod failsafe;
pub mod run;
pub mod service;
pub mod state;
