//! Navigation: what the drone believes of the anchors and of itself.
//!
//! - [`anchors`]: the anchor map keyed by short address; dropped anchors and their offset
//!   estimation.
//! - [`anchor_search`]: a broad-prior anchor's first position from its ranges (global search).
//! - [`bound`]: the Cramer-Rao bound of a flight's dropped-anchor map (what any estimator can
//!   reach from its ranges and releases).
//! - [`binding`]: which short address a dropped anchor answers to (listed or learned).
//! - [`fusion`]: DWM1001 ranges to a fix (projection, anchor selection, WLS, residual test).

pub mod anchor_search;
pub mod anchors;
pub mod binding;
pub mod bound;
pub mod fusion;
pub mod joint;
