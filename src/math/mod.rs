//! Mathematics of the method, pure: no I/O, no clock, no random source of its own.
//!
//! - [`geometry`]: points and polylines in the map frame (x east, y north, metres).
//! - [`pdop`]: 2-D PDoP, the exact best 4-anchor subset D_k(s) and the tag's nearest 4.
//! - [`ranging`]: the ranging model (linear bias, noise), calibration correction, slant-range
//!   projection.
//! - [`multilateration`]: the WLS fix on squared-range differences and its covariance Xi, and
//!   an LM refinement on raw ranges.
//! - [`offset`]: the constant offset of a dropped anchor by LM and by linearised LS.

pub mod geometry;
pub mod multilateration;
pub mod offset;
pub mod pdop;
pub mod ranging;
