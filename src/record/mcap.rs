//! A minimal MCAP writer for the flight record: one channel per record kind
//! (`/ganpd/<kind>`), JSON-encoded messages with a JSON schema, log times in Unix nanoseconds.
//! Foxglove, PlotJuggler and Rerun open it. Beside them, [`foxglove`] derives messages of
//! Foxglove's well-known schemas from the records, so Foxglove's 3D and Log panels show the
//! flight without a layout: `/pose` (the fix) and `/setpoint` as `foxglove.PoseInFrame`,
//! `/path` as `foxglove.PosesInFrame`, `/anchors` as `foxglove.SceneUpdate` (a sphere and a
//! label per anchor, coloured by surveyed / dropped / corrected), `/log` as `foxglove.Log`
//! (mission events, failsafes, link events).
//!
//! Unchunked and unindexed on purpose: every record is appended and flushed as it happens, so a
//! SIGKILL leaves a readable prefix (MCAP readers recover unindexed files by scanning); a clean
//! stop writes the data-end record, the footer and the closing magic.

use super::{Record, foxglove};
use std::collections::HashMap;
use std::io::{self, Write};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
const OP_HEADER: u8 = 0x01;
const OP_FOOTER: u8 = 0x02;
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_DATA_END: u8 = 0x0F;

fn put_str(b: &mut Vec<u8>, s: &str) {
    b.extend_from_slice(&(s.len() as u32).to_le_bytes());
    b.extend_from_slice(s.as_bytes());
}

/// The writer.
pub struct McapWriter<W: Write> {
    w: W,
    channels: HashMap<String, u16>,
    seq: u32,
}

impl<W: Write> McapWriter<W> {
    /// Start a file: magic and header.
    pub fn new(mut w: W) -> io::Result<Self> {
        w.write_all(MAGIC)?;
        let mut body = Vec::new();
        put_str(&mut body, "");
        put_str(&mut body, concat!("ganpd ", env!("CARGO_PKG_VERSION")));
        Self::record(&mut w, OP_HEADER, &body)?;
        Ok(Self {
            w,
            channels: HashMap::new(),
            seq: 0,
        })
    }

    fn record(w: &mut W, op: u8, body: &[u8]) -> io::Result<()> {
        w.write_all(&[op])?;
        w.write_all(&(body.len() as u64).to_le_bytes())?;
        w.write_all(body)
    }

    /// The channel of `topic`, registered on first use with the schema `schema()` names and
    /// gives (built only then).
    fn channel(
        &mut self,
        topic: &str,
        schema: impl FnOnce() -> (String, String),
    ) -> io::Result<u16> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let (schema_name, schema) = schema();
        let id = self.channels.len() as u16 + 1;
        let mut s = Vec::new();
        s.extend_from_slice(&id.to_le_bytes());
        put_str(&mut s, &schema_name);
        put_str(&mut s, "jsonschema");
        s.extend_from_slice(&(schema.len() as u32).to_le_bytes());
        s.extend_from_slice(schema.as_bytes());
        Self::record(&mut self.w, OP_SCHEMA, &s)?;
        let mut c = Vec::new();
        c.extend_from_slice(&id.to_le_bytes());
        c.extend_from_slice(&id.to_le_bytes());
        put_str(&mut c, topic);
        put_str(&mut c, "json");
        c.extend_from_slice(&0u32.to_le_bytes()); // empty metadata map
        Self::record(&mut self.w, OP_CHANNEL, &c)?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Append a flight record `r` whose JSON text is `line` at Unix time `log_time_ns`: on
    /// `/ganpd/<kind>` (its `kind`), and the Foxglove messages derived from it.
    pub fn flight_record(&mut self, r: &Record, line: &str, log_time_ns: u64) -> io::Result<()> {
        let kind = r.kind();
        let ch = self.channel(&format!("/ganpd/{kind}"), || {
            (
                format!("ganpd.{kind}"),
                format!(
                    "{{\"$schema\":\"https://json-schema.org/draft/2020-12/schema\",\"title\":\"ganpd.{kind}\",\"type\":\"object\",\"properties\":{{\"kind\":{{\"const\":\"{kind}\"}}}}}}"
                ),
            )
        })?;
        self.message(ch, log_time_ns, line.as_bytes())?;
        for m in foxglove::derive(r, log_time_ns) {
            let ch = self.channel(m.topic, || {
                (m.schema.name().to_string(), m.schema.json().to_string())
            })?;
            self.message(ch, log_time_ns, m.json.to_string().as_bytes())?;
        }
        Ok(())
    }

    /// Append one message on channel `ch`.
    fn message(&mut self, ch: u16, log_time_ns: u64, json: &[u8]) -> io::Result<()> {
        let mut m = Vec::with_capacity(22 + json.len());
        m.extend_from_slice(&ch.to_le_bytes());
        m.extend_from_slice(&self.seq.to_le_bytes());
        m.extend_from_slice(&log_time_ns.to_le_bytes());
        m.extend_from_slice(&log_time_ns.to_le_bytes());
        m.extend_from_slice(json);
        self.seq = self.seq.wrapping_add(1);
        Self::record(&mut self.w, OP_MESSAGE, &m)
    }

    /// Flush what was written.
    pub fn flush(&mut self) -> io::Result<()> {
        self.w.flush()
    }

    /// End the file cleanly: data end, footer (no summary section), magic.
    pub fn finish(mut self) -> io::Result<W> {
        Self::record(&mut self.w, OP_DATA_END, &0u32.to_le_bytes())?;
        let mut f = Vec::new();
        f.extend_from_slice(&0u64.to_le_bytes());
        f.extend_from_slice(&0u64.to_le_bytes());
        f.extend_from_slice(&0u32.to_le_bytes());
        Self::record(&mut self.w, OP_FOOTER, &f)?;
        self.w.write_all(MAGIC)?;
        self.w.flush()?;
        Ok(self.w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Walk the records: (opcode, body) until the closing magic.
    fn walk(b: &[u8]) -> Vec<(u8, Vec<u8>)> {
        assert_eq!(&b[..8], MAGIC);
        let mut k = 8;
        let mut out = Vec::new();
        while k + 9 <= b.len() {
            let op = b[k];
            let len = u64::from_le_bytes(b[k + 1..k + 9].try_into().unwrap()) as usize;
            out.push((op, b[k + 9..k + 9 + len].to_vec()));
            k += 9 + len;
            if op == OP_FOOTER {
                break;
            }
        }
        assert_eq!(&b[k..], MAGIC);
        out
    }

    #[test]
    fn records_are_framed_and_channels_registered_once() {
        // Kinds with no Foxglove counterpart: one channel each.
        let mut w = McapWriter::new(Vec::new()).unwrap();
        for (ns, line) in [
            (10, r#"{"kind":"ranges","t":1.0,"ranges":[]}"#),
            (20, r#"{"kind":"ranges","t":1.1,"ranges":[]}"#),
            (30, r#"{"kind":"no_fix","t":1.2,"reason":"3 ranges"}"#),
        ] {
            w.flight_record(&serde_json::from_str(line).unwrap(), line, ns)
                .unwrap();
        }
        let b = w.finish().unwrap();
        let ops: Vec<u8> = walk(&b).iter().map(|r| r.0).collect();
        assert_eq!(
            ops,
            vec![
                OP_HEADER,
                OP_SCHEMA,
                OP_CHANNEL,
                OP_MESSAGE,
                OP_MESSAGE,
                OP_SCHEMA,
                OP_CHANNEL,
                OP_MESSAGE,
                OP_DATA_END,
                OP_FOOTER
            ]
        );
    }

    const FIX_1: &str = r#"{"kind":"fix","t":1.0,"x":1.0,"y":2.0,"sigma_x":0.1,"sigma_y":0.1,"pdop":1.2,"anchors":4,"rejected":0}"#;
    const FIX_2: &str = r#"{"kind":"fix","t":1.1,"x":1.5,"y":2.0,"sigma_x":0.1,"sigma_y":0.1,"pdop":1.2,"anchors":4,"rejected":0}"#;

    #[test]
    fn a_fix_also_goes_to_the_foxglove_pose_topic() {
        let mut w = McapWriter::new(Vec::new()).unwrap();
        for (ns, line) in [(10, FIX_1), (20, FIX_2)] {
            w.flight_record(&serde_json::from_str(line).unwrap(), line, ns)
                .unwrap();
        }
        let b = w.finish().unwrap();
        let recs = walk(&b);
        let topics: Vec<String> = recs
            .iter()
            .filter(|r| r.0 == OP_CHANNEL)
            .map(|r| {
                let n = u32::from_le_bytes(r.1[4..8].try_into().unwrap()) as usize;
                String::from_utf8(r.1[8..8 + n].to_vec()).unwrap()
            })
            .collect();
        assert_eq!(topics, vec!["/ganpd/fix", "/pose"]);
        assert_eq!(recs.iter().filter(|r| r.0 == OP_MESSAGE).count(), 4);
        let schema = recs.iter().filter(|r| r.0 == OP_SCHEMA).nth(1).unwrap();
        let n = u32::from_le_bytes(schema.1[2..6].try_into().unwrap()) as usize;
        assert_eq!(&schema.1[6..6 + n], b"foxglove.PoseInFrame");
    }
}
