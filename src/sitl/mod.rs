//! SITL: simulated endpoints for the real daemon. [`vehicle`] is a scripted PX4/ArduPilot
//! autopilot speaking MAVLink, [`dwm`] a DWM1001 tag speaking the PANS byte formats; the
//! runner ([`run`]) connects them to the unmodified core and drivers over a loopback UDP socket
//! and an in-process byte stream, on one clock that may run faster than real time.

pub mod dwm;
pub mod faults;
pub mod run;
pub mod vehicle;
