//! The one tolerant reader of flight records (and of the SITL truth sidecar).
//!
//! A flight record is JSON lines; a line cut by a kill mid-write, or of a kind this build does
//! not know, is not an error for the whole file: it is returned beside the records with its
//! line number and why, and the caller decides (review counts them, replan ignores them).

use serde::de::DeserializeOwned;
use std::path::Path;

use super::{Record, TruthRecord};

/// A line that could not be read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unread {
    /// 1-based line number.
    pub line: usize,
    /// Why (serde's message, with its column).
    pub error: String,
    /// The line's `kind`, when it has a readable one.
    pub kind: Option<String>,
}

/// Just the `kind` of a line that did not read whole.
#[derive(serde::Deserialize)]
struct KindOnly {
    kind: String,
}

/// What a file held: the records with their 1-based line numbers, in file order, and the
/// lines that could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct Log<R = Record> {
    pub records: Vec<(usize, R)>,
    pub unread: Vec<Unread>,
}

impl<R> Log<R> {
    /// The records without their line numbers.
    pub fn iter(&self) -> impl Iterator<Item = &R> {
        self.records.iter().map(|(_, r)| r)
    }
}

/// Read every non-blank line of `text` as an `R`.
pub fn read<R: DeserializeOwned>(text: &str) -> Log<R> {
    let mut log = Log {
        records: Vec::new(),
        unread: Vec::new(),
    };
    for (k, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<R>(l) {
            Ok(r) => log.records.push((k + 1, r)),
            Err(e) => log.unread.push(Unread {
                line: k + 1,
                error: e.to_string(),
                kind: serde_json::from_str::<KindOnly>(l).ok().map(|k| k.kind),
            }),
        }
    }
    log
}

/// Read the flight record at `path` (an I/O error names the file).
pub fn read_file(path: &Path) -> Result<Log<Record>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(read(&text))
}

/// Read the SITL truth sidecar at `path`, if there is one.
pub fn read_truth(path: &Path) -> Option<Log<TruthRecord>> {
    let text = std::fs::read_to_string(path).ok()?;
    Some(read(&text))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn returns_typed_records_and_the_lines_it_could_not_read() {
        let text = "{\"kind\":\"setpoint\",\"t\":1.0,\"x\":2.0,\"y\":3.0,\"z\":4.0}\n\n\
                    {\"kind\":\"setpoint\",\"t\":1.1,\"x\":2\n\
                    {\"kind\":\"warp\",\"t\":2.0}\n\
                    {\"kind\":\"fix\",\"t\":2.0,\"x\":0.0,\"y\":0.0,\"sigma_x\":0.1,\"sigma_y\":0.1,\"pdop\":null,\"anchors\":3,\"rejected\":0}\n";
        let log: Log = read(text);
        assert_eq!(log.records.len(), 2);
        assert_eq!(log.records[0].0, 1);
        assert!(matches!(log.records[0].1, Record::Setpoint { z, .. } if z == 4.0));
        // A PDoP written as null (+inf) reads back as +inf; an old fix without map_pdop has none.
        assert!(matches!(
            log.records[1],
            (5, Record::Fix { pdop, map_pdop: None, .. }) if pdop == f64::INFINITY
        ));
        let lines: Vec<usize> = log.unread.iter().map(|u| u.line).collect();
        assert_eq!(lines, vec![3, 4]);
        assert!(log.unread[1].error.contains("warp"), "{:?}", log.unread[1]);
        assert_eq!(log.unread[0].kind, None);
        assert_eq!(log.unread[1].kind.as_deref(), Some("warp"));
    }
}
