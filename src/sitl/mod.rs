//! SITL: simulated endpoints for the real daemon. [`vehicle`] is a scripted PX4/ArduPilot
//! autopilot speaking MAVLink, [`dwm`] a DWM1001 tag speaking the PANS byte formats; the
//! runner ([`run`]) connects them to the unmodified core and drivers over a loopback UDP socket
//! and an in-process byte stream, on one clock that may run faster than real time; the
//! simulated world it steps is [`world`]'s, the report of a flight [`report`]'s.

pub mod dwm;
pub mod faults;
mod report;
pub mod run;
pub mod vehicle;
mod world;

pub use world::AIRBORNE_M;
