//! The DWM1001 (Qorvo PANS firmware) serial protocols, byte in / frame out, with no I/O.
//!
//! - [`shell`]: the shell mode's `lec` CSV stream (decoder and encoder) and the session logic
//!   that enters the shell and starts the stream without tripping its toggles.
//! - [`tlv`]: the generic (TLV) mode's `dwm_loc_get` request and response (decoder and
//!   encoder).
//! - [`session`]: the TLV polling session, and either interface's session behind one
//!   interface (bytes and times in; bytes, locations and notes out).
//!
//! Decoders never panic and resynchronise within one line (shell) or one frame (TLV); what
//! they cannot use is reported with its byte offset, never silently dropped. The simulator
//! writes the same bytes through the encoders here.

pub mod session;
pub mod shell;
pub mod tlv;

use serde::{Deserialize, Serialize};

/// One anchor range as the tag reports it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AnchorRange {
    /// Anchor short address.
    pub id: u16,
    /// The anchor position the anchor was configured with, metres (not trusted: the daemon's
    /// map is the authority).
    pub anchor_pos: [f64; 3],
    /// Measured slant range, metres.
    pub dist_m: f64,
    /// Distance quality factor (TLV only; 100 in shell mode, which does not report it).
    pub quality: u8,
}

/// One location update: up to 4 ranges (the firmware's choice) and the module's own position
/// estimate when it has one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocationFrame {
    /// Ranges, in the order reported.
    pub ranges: Vec<AnchorRange>,
    /// The on-module position estimate (x, y, z metres) and its quality factor 0..100.
    pub position: Option<([f64; 3], u8)>,
}

/// Which PANS interface the daemon uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interface {
    /// Shell mode: enter with `\r\r`, stream with `lec`.
    Shell,
    /// Generic mode: poll `dwm_loc_get`.
    Tlv,
}
