//! MAVLink for a companion computer, without I/O: frames ([`codec`]), the autopilot link state
//! machine ([`autopilot`]), the map-to-NED transform ([`frame`]) and message signing
//! ([`signing`]).

pub mod autopilot;
pub mod codec;
pub mod frame;
pub mod signing;
