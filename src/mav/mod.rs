//! MAVLink for a companion computer, without I/O: frames ([`codec`]), the autopilot link state
//! machine ([`autopilot`]) and the map-to-NED transform ([`frame`]).

pub mod autopilot;
pub mod codec;
pub mod frame;
