//! MAVLink endpoint addresses, as rust-mavlink and MAVProxy spell them.

use std::net::SocketAddr;

/// Where the autopilot is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Address {
    /// Listen on a UDP port; reply to the last sender (PX4 SITL's onboard port, mavlink-router).
    UdpIn(SocketAddr),
    /// Send to a UDP address from an ephemeral port.
    UdpOut(SocketAddr),
    /// Connect to a TCP server.
    TcpOut(String),
    /// A serial device at a baud rate (a TELEM port).
    Serial { device: String, baud: u32 },
}

impl std::fmt::Display for Address {
    /// The spelling [`Address::parse`] reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Address::UdpIn(a) => write!(f, "udpin:{a}"),
            Address::UdpOut(a) => write!(f, "udpout:{a}"),
            Address::TcpOut(h) => write!(f, "tcpout:{h}"),
            Address::Serial { device, baud } => write!(f, "serial:{device}:{baud}"),
        }
    }
}

impl serde::Serialize for Address {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Address {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Address::parse(&s).map_err(serde::de::Error::custom)
    }
}

impl Address {
    /// Parse `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT` or `serial:DEV:BAUD`.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| format!("`{s}`: expected udpin:, udpout:, tcpout: or serial:"))?;
        let sock = |r: &str| -> Result<SocketAddr, String> {
            r.parse::<SocketAddr>()
                .map_err(|_| format!("`{r}` is not an IP:PORT socket address"))
        };
        match scheme {
            "udpin" => Ok(Address::UdpIn(sock(rest)?)),
            "udpout" => Ok(Address::UdpOut(sock(rest)?)),
            "tcpout" => {
                let (h, p) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| format!("`{rest}`: expected HOST:PORT"))?;
                p.parse::<u16>()
                    .map_err(|_| format!("`{p}` is not a port"))?;
                if h.is_empty() {
                    return Err("empty host".into());
                }
                Ok(Address::TcpOut(rest.to_string()))
            }
            "serial" => {
                let (d, b) = rest
                    .rsplit_once(':')
                    .ok_or_else(|| format!("`{rest}`: expected DEVICE:BAUD"))?;
                let baud = b
                    .parse::<u32>()
                    .map_err(|_| format!("`{b}` is not a baud rate"))?;
                if d.is_empty() {
                    return Err("empty device".into());
                }
                Ok(Address::Serial {
                    device: d.to_string(),
                    baud,
                })
            }
            other => Err(format!(
                "unknown scheme `{other}`: expected udpin, udpout, tcpout or serial"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_four_schemes() {
        assert_eq!(
            Address::parse("udpin:0.0.0.0:14540").unwrap(),
            Address::UdpIn("0.0.0.0:14540".parse().unwrap())
        );
        assert_eq!(
            Address::parse("udpout:127.0.0.1:14580").unwrap(),
            Address::UdpOut("127.0.0.1:14580".parse().unwrap())
        );
        assert_eq!(
            Address::parse("tcpout:localhost:5760").unwrap(),
            Address::TcpOut("localhost:5760".into())
        );
        assert_eq!(
            Address::parse("serial:/dev/ttyAMA0:921600").unwrap(),
            Address::Serial {
                device: "/dev/ttyAMA0".into(),
                baud: 921600
            }
        );
        assert!(Address::parse("udpin:14540").is_err());
        assert!(Address::parse("bogus:1.2.3.4:5").is_err());
        assert!(Address::parse("serial:/dev/x:fast").is_err());
    }
}
