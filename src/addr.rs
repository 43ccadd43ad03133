//! The UWB short address of an anchor (or of the tag): 16 bits, written as 4 hex digits, as
//! the DWM1001 prints it (`lec` lines, `la`) and as scenarios and the flight record name it.
//!
//! Shared by every layer, so it sits at the bottom with the mathematics: it parses once, at the
//! edge (a scenario, a config key, a record), and is a `u16` everywhere else.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// A 16-bit UWB short address. Displays and serialises as 4 upper-case hex digits ("D00A");
/// parses from exactly 4 hex digits of either case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ShortAddr(pub u16);

/// Why a string is not a short address.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{0}` is not a short address: expected 4 hex digits such as D00A")]
pub struct BadAddr(pub String);

impl fmt::Display for ShortAddr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:04X}", self.0)
    }
}

impl FromStr for ShortAddr {
    type Err = BadAddr;
    fn from_str(s: &str) -> Result<Self, BadAddr> {
        if s.len() == 4 && s.bytes().all(|b| b.is_ascii_hexdigit()) {
            u16::from_str_radix(s, 16)
                .map(ShortAddr)
                .map_err(|_| BadAddr(s.to_string()))
        } else {
            Err(BadAddr(s.to_string()))
        }
    }
}

impl From<u16> for ShortAddr {
    fn from(v: u16) -> Self {
        ShortAddr(v)
    }
}

impl From<ShortAddr> for u16 {
    fn from(a: ShortAddr) -> Self {
        a.0
    }
}

impl Serialize for ShortAddr {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for ShortAddr {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_four_hex_digits_and_displays_upper_case() {
        assert_eq!("d00a".parse::<ShortAddr>(), Ok(ShortAddr(0xD00A)));
        assert_eq!(ShortAddr(0x1).to_string(), "0001");
        for bad in ["", "D0A", "D00AA", "+D0A", "G000", " D00"] {
            assert!(bad.parse::<ShortAddr>().is_err(), "{bad}");
        }
        let json = serde_json::to_string(&ShortAddr(0x5001)).unwrap();
        assert_eq!(json, "\"5001\"");
        assert_eq!(
            serde_json::from_str::<ShortAddr>(&json).unwrap(),
            ShortAddr(0x5001)
        );
        let e = serde_json::from_str::<ShortAddr>("\"x1\"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`x1` is not a short address"), "{e}");
    }
}
