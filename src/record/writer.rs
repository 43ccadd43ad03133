//! The writers of a flight: the record as JSON lines (what `ganpd review` reads) and as MCAP
//! (with the Foxglove topics), and the MAVLink traffic as a `.tlog` (QGroundControl's and
//! MAVProxy's format: each frame after its receive time, a big-endian u64 of Unix
//! microseconds). Generic over `Write`; the daemon runs them on a thread of their own.

use super::Record;
use super::mcap::McapWriter;
use std::io::{self, Write};

/// The flight's files; any of them may be left out.
pub struct FlightWriters<W: Write> {
    jsonl: Option<W>,
    mcap: Option<McapWriter<W>>,
    tlog: Option<W>,
}

impl<W: Write> FlightWriters<W> {
    /// Writers over the given files (an MCAP writer writes its header now).
    pub fn new(jsonl: Option<W>, mcap: Option<W>, tlog: Option<W>) -> io::Result<Self> {
        Ok(Self {
            jsonl,
            mcap: mcap.map(McapWriter::new).transpose()?,
            tlog,
        })
    }

    /// One record at Unix time `ns`: a JSON line, and the MCAP messages (its own channel and
    /// the Foxglove topics derived from it). A record serde cannot write is skipped.
    pub fn record(&mut self, r: &Record, ns: u64) -> io::Result<()> {
        let Ok(line) = serde_json::to_string(r) else {
            return Ok(());
        };
        if let Some(w) = self.jsonl.as_mut() {
            writeln!(w, "{line}")?;
        }
        if let Some(m) = self.mcap.as_mut() {
            m.flight_record(r, &line, ns)?;
        }
        Ok(())
    }

    /// One MAVLink frame (raw bytes, either direction) at Unix time `us` microseconds.
    pub fn tlog(&mut self, frame: &[u8], us: u64) -> io::Result<()> {
        if let Some(w) = self.tlog.as_mut() {
            w.write_all(&us.to_be_bytes())?;
            w.write_all(frame)?;
        }
        Ok(())
    }

    /// Flush every file (each record is on disk when this returns, for a kill to find).
    pub fn flush(&mut self) -> io::Result<()> {
        if let Some(w) = self.jsonl.as_mut() {
            w.flush()?;
        }
        if let Some(w) = self.tlog.as_mut() {
            w.flush()?;
        }
        if let Some(m) = self.mcap.as_mut() {
            m.flush()?;
        }
        Ok(())
    }

    /// Flush, and close the MCAP file (data end, footer, magic).
    pub fn finish(mut self) -> io::Result<()> {
        self.flush()?;
        self.mcap.map_or(Ok(()), |m| m.finish().map(drop))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_is_a_json_line_and_a_frame_follows_its_time() {
        let mut w = FlightWriters::new(Some(Vec::new()), None, Some(Vec::new())).unwrap();
        let r = Record::Setpoint {
            t: 1.5,
            x: 2.0,
            y: 3.0,
            z: 1.0,
        };
        w.record(&r, 7).unwrap();
        w.tlog(&[0xFD, 0x01], 0x0102).unwrap();
        let (jsonl, tlog) = (w.jsonl.take().unwrap(), w.tlog.take().unwrap());
        let line = String::from_utf8(jsonl).unwrap();
        assert_eq!(line.lines().count(), 1);
        let back: Record = serde_json::from_str(line.trim_end()).unwrap();
        assert_eq!(back, r);
        assert_eq!(tlog, vec![0, 0, 0, 0, 0, 0, 1, 2, 0xFD, 0x01]);
    }
}
