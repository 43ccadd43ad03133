//! Navigation: what the drone believes of the anchors and of itself.
//!
//! - [`anchors`]: the anchor map keyed by short address; dropped anchors and their offset
//!   estimation.
//! - [`fusion`]: DWM1001 ranges to a fix (projection, anchor selection, WLS, residual test).

pub mod anchors;
pub mod fusion;
