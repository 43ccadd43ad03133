//! MAVLink for a companion computer, without I/O: frames ([`codec`]), the autopilot link state
//! machine ([`autopilot`]), the map-to-NED transform ([`frame`]) and message signing
//! ([`signing`]), the endpoint addresses ([`link`]), the
//! vision position messages ([`vision`]), the mission download ([`mission`]) and the preflight
//! parameter checks ([`preflight`]).

pub mod autopilot;
pub mod codec;
pub mod frame;
pub mod link;
pub mod mission;
pub mod preflight;
pub mod signing;
pub mod vision;
