//! MAVLink for a companion computer: frames ([`codec`]) and the autopilot link state machine
//! ([`autopilot`]), both without I/O.

pub mod codec;
