//! The persisted state: every dropped anchor and the mission progress, written atomically
//! (temporary file, fsync, rename, fsync of the directory) on every change, reloaded on start.
//!
//! A state file that does not parse is never overwritten silently: it is copied aside
//! (`state.json.corrupt-<unix seconds>`) and reported, and the daemon refuses to start a new
//! mission over it unless told to (`--fresh`), since it may list anchors already in the field.
//! (Copied, not moved: a service manager restarting the daemon must meet the same refusal.)

use crate::math::geometry::Vec2;
use crate::mission::Progress;
use crate::nav::anchors::{AnchorMap, Dropped, OffsetStatus};
use nalgebra::Matrix2;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Format version of the state file.
pub const STATE_VERSION: u32 = 1;

/// One dropped anchor as persisted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DroppedRecord {
    /// Short address, 4 hex digits.
    pub id: String,
    /// Mission time of the drop, seconds.
    pub t: f64,
    /// The drone's estimate at the drop, map frame, metres.
    pub estimate: [f64; 2],
    /// Its covariance (row-major 2x2), m^2.
    pub covariance: [f64; 4],
    /// The position in use (corrected once the offset is estimated), map frame, metres.
    pub position: [f64; 2],
    /// Height above the anchors' plane, metres.
    pub z: f64,
    /// Offset estimation status.
    pub offset: OffsetStatus,
    /// One of several new ids heard after one release: used by fusion, bound to no drop.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub ambiguous: bool,
    /// The covariance of `position` when the joint estimator gave it (row-major 2x2), m^2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub map_covariance: Option<[f64; 4]>,
}

/// An anchor added after landing (the drone's own DWM1001 switched to anchor mode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SurveyedRecord {
    /// Short address.
    pub id: String,
    /// Position, map frame, metres.
    pub position: [f64; 2],
    /// Height above the plane, metres.
    pub z: f64,
}

/// The whole persisted state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// [`STATE_VERSION`].
    pub version: u32,
    /// Name of the scenario the mission came from (a different one is refused).
    pub scenario: String,
    /// Mission progress.
    pub progress: Progress,
    /// Every dropped anchor, in drop order.
    pub dropped: Vec<DroppedRecord>,
    /// Anchors added to the map after the survey (the landed drone).
    #[serde(default)]
    pub added: Vec<SurveyedRecord>,
    /// Anchors lost at a failed drop (not in the map; kept for the record).
    #[serde(default)]
    pub lost: Vec<String>,
    /// MAVLink signing: a timestamp ahead of every one already sent.
    #[serde(default)]
    pub signing_timestamp: Option<u64>,
}

impl Snapshot {
    /// The snapshot of a map and mission progress.
    pub fn of(
        scenario: &str,
        map: &AnchorMap,
        progress: Progress,
        lost: &[u16],
        added_ids: &[u16],
    ) -> Self {
        let mut dropped = Vec::new();
        let mut added = Vec::new();
        for a in map.anchors() {
            if let Some(d) = &a.dropped {
                let c = d.covariance;
                dropped.push(DroppedRecord {
                    id: crate::nav::anchors::fmt_id(a.id),
                    t: d.t,
                    estimate: [d.estimate.x, d.estimate.y],
                    covariance: [c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]],
                    position: [a.position.x, a.position.y],
                    z: a.z,
                    offset: d.status.clone(),
                    ambiguous: d.ambiguous,
                    map_covariance: d
                        .map_covariance
                        .map(|c| [c[(0, 0)], c[(0, 1)], c[(1, 0)], c[(1, 1)]]),
                });
            } else if added_ids.contains(&a.id) {
                added.push(SurveyedRecord {
                    id: crate::nav::anchors::fmt_id(a.id),
                    position: [a.position.x, a.position.y],
                    z: a.z,
                });
            }
        }
        Self {
            version: STATE_VERSION,
            scenario: scenario.to_string(),
            progress,
            dropped,
            added,
            lost: lost
                .iter()
                .map(|&i| crate::nav::anchors::fmt_id(i))
                .collect(),
            signing_timestamp: None,
        }
    }

    /// Whether `other` differs from this snapshot at most in the dropped anchors' estimates
    /// (position in use, its covariance, offset status): a refinement of estimates, never a
    /// drop, a binding or the mission's progress. Compared in place: it runs on every change.
    pub fn differs_only_in_estimates(&self, other: &Snapshot) -> bool {
        self.version == other.version
            && self.scenario == other.scenario
            && self.progress == other.progress
            && self.added == other.added
            && self.lost == other.lost
            && self.signing_timestamp == other.signing_timestamp
            && self.dropped.len() == other.dropped.len()
            && self.dropped.iter().zip(&other.dropped).all(|(a, b)| {
                a.id == b.id
                    && a.t == b.t
                    && a.estimate == b.estimate
                    && a.covariance == b.covariance
                    && a.z == b.z
                    && a.ambiguous == b.ambiguous
            })
    }

    /// Put the persisted anchors into `map` (which holds the surveyed ones).
    pub fn restore_into(&self, map: &mut AnchorMap) -> Result<(), String> {
        for r in &self.dropped {
            let id = crate::nav::anchors::parse_id(&r.id).ok_or_else(|| {
                format!("dropped anchor `{}`: not a 4-hex-digit short address", r.id)
            })?;
            let c = Matrix2::new(
                r.covariance[0],
                r.covariance[1],
                r.covariance[2],
                r.covariance[3],
            );
            let mut d = Dropped::restored(
                r.t,
                Vec2::new(r.estimate[0], r.estimate[1]),
                c,
                r.offset.clone(),
            );
            d.map_covariance = r
                .map_covariance
                .map(|m| Matrix2::new(m[0], m[1], m[2], m[3]));
            map.restore_dropped(id, d, Vec2::new(r.position[0], r.position[1]), r.z);
            if r.ambiguous {
                map.set_ambiguous(id);
            }
        }
        for r in &self.added {
            let id = crate::nav::anchors::parse_id(&r.id).ok_or_else(|| {
                format!("added anchor `{}`: not a 4-hex-digit short address", r.id)
            })?;
            map.add_surveyed(id, Vec2::new(r.position[0], r.position[1]), r.z);
        }
        Ok(())
    }
}

/// The state file in `dir`.
pub fn state_path(dir: &Path) -> PathBuf {
    dir.join("state.json")
}

/// Write `snap` to `path` atomically: a crash leaves either the old or the new file.
pub fn write_atomic(path: &Path, snap: &Snapshot) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension("json.tmp");
    let text = serde_json::to_vec_pretty(snap).map_err(std::io::Error::other)?;
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&text)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    // The rename is durable only once the directory entry is.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// What loading found.
#[derive(Debug)]
pub enum Loaded {
    /// No state file: a fresh mission.
    Fresh,
    /// A valid state.
    State(Box<Snapshot>),
    /// The file did not parse; a copy was kept at `kept_as`.
    Corrupt { reason: String, kept_as: PathBuf },
}

/// Load the state file at `path`, copying a corrupt one aside.
pub fn load(path: &Path) -> std::io::Result<Loaded> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Loaded::Fresh),
        Err(e) => return Err(e),
    };
    let parsed: Result<Snapshot, String> = serde_json::from_slice::<Snapshot>(&bytes)
        .map_err(|e| e.to_string())
        .and_then(|s| {
            if s.version == STATE_VERSION {
                Ok(s)
            } else {
                Err(format!(
                    "state version {} (expected {STATE_VERSION})",
                    s.version
                ))
            }
        });
    match parsed {
        Ok(s) => Ok(Loaded::State(Box::new(s))),
        Err(reason) => {
            let kept_as = keep_aside(path, "corrupt")?;
            Ok(Loaded::Corrupt { reason, kept_as })
        }
    }
}

/// Copy the state file at `path` aside as `state.json.<why>-<unix seconds>` (a copy: the
/// original stays until a new state replaces it atomically). Returns the copy's path.
pub fn keep_aside(path: &Path, why: &str) -> std::io::Result<PathBuf> {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let kept_as = path.with_extension(format!("json.{why}-{secs}"));
    std::fs::copy(path, &kept_as)?;
    Ok(kept_as)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mission::State;

    fn progress() -> Progress {
        Progress {
            path: vec![[0.0, 0.0], [1.0, 0.0]].into(),
            last_reached: 1,
            spares: vec![0x2001],
            state: State::Mission,
            continued: false,
            failure: None,
            unsettled: vec![crate::nav::binding::PendingDrop::new(
                2,
                0xD002,
                false,
                40.0,
                Vec2::new(3.0, 4.0),
                nalgebra::Matrix2::identity() * 0.01,
            )],
        }
    }

    #[test]
    fn round_trip_keeps_every_dropped_anchor() {
        let mut map = AnchorMap::surveyed([(1, Vec2::new(0.0, 0.0), 0.0)]);
        map.add_dropped(
            0x2000,
            12.5,
            Vec2::new(3.0, 4.0),
            Matrix2::identity() * 0.01,
            0.0,
        );
        let snap = Snapshot::of("s", &map, progress(), &[0x2002], &[]);
        let dir = std::env::temp_dir().join(format!("ganpd-state-{}", std::process::id()));
        let path = state_path(&dir);
        write_atomic(&path, &snap).unwrap();
        let Loaded::State(back) = load(&path).unwrap() else {
            panic!("not loaded")
        };
        assert_eq!(*back, snap);
        let mut m2 = AnchorMap::surveyed([(1, Vec2::new(0.0, 0.0), 0.0)]);
        back.restore_into(&mut m2).unwrap();
        assert_eq!(m2.len(), 2);
        assert_eq!(m2.anchors()[1].id, 0x2000);
        assert_eq!(m2.anchors()[1].position, Vec2::new(3.0, 4.0));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A kill between the temporary file's write and the rename leaves `state.json.tmp`
    /// (here half written): the last renamed state is what loads, and the next write replaces
    /// the leftover.
    #[test]
    fn a_leftover_tmp_from_a_kill_before_the_rename_is_ignored_then_replaced() {
        let map = AnchorMap::surveyed([(1, Vec2::new(0.0, 0.0), 0.0)]);
        let dir = std::env::temp_dir().join(format!("ganpd-tmp-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = state_path(&dir);
        let tmp = path.with_extension("json.tmp");
        // Only a leftover, never renamed: no state yet.
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(&tmp, b"{\"version\": 1, \"sce").unwrap();
        assert!(matches!(load(&path).unwrap(), Loaded::Fresh));
        let first = Snapshot::of("s", &map, progress(), &[], &[]);
        write_atomic(&path, &first).unwrap();
        assert!(!tmp.exists());
        let mut p2 = progress();
        p2.last_reached = 7;
        let second = Snapshot::of("s", &map, p2, &[], &[]);
        let text = serde_json::to_vec_pretty(&second).unwrap();
        std::fs::write(&tmp, &text[..text.len() / 2]).unwrap();
        let Loaded::State(back) = load(&path).unwrap() else {
            panic!("the renamed state did not load")
        };
        assert_eq!(*back, first);
        write_atomic(&path, &second).unwrap();
        assert!(!tmp.exists());
        let Loaded::State(back) = load(&path).unwrap() else {
            panic!("not loaded")
        };
        assert_eq!(back.progress.last_reached, 7);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_refinement_is_told_from_a_drop_or_progress() {
        let mut map = AnchorMap::surveyed([(1, Vec2::new(0.0, 0.0), 0.0)]);
        map.add_dropped(
            0x2000,
            1.0,
            Vec2::new(3.0, 4.0),
            Matrix2::identity() * 0.01,
            0.0,
        );
        let a = Snapshot::of("s", &map, progress(), &[], &[]);
        let mut moved = a.clone();
        moved.dropped[0].position = [3.1, 4.0];
        moved.dropped[0].map_covariance = Some([0.01, 0.0, 0.0, 0.01]);
        moved.dropped[0].offset = OffsetStatus::Joint;
        assert!(a.differs_only_in_estimates(&moved));
        let mut progressed = moved.clone();
        progressed.progress.last_reached += 1;
        assert!(!a.differs_only_in_estimates(&progressed));
        map.add_dropped(
            0x2001,
            2.0,
            Vec2::new(6.0, 4.0),
            Matrix2::identity() * 0.01,
            0.0,
        );
        let dropped = Snapshot::of("s", &map, progress(), &[], &[]);
        assert!(!a.differs_only_in_estimates(&dropped));
    }

    #[test]
    fn another_format_version_is_refused_and_kept() {
        let map = AnchorMap::surveyed([(1, Vec2::new(0.0, 0.0), 0.0)]);
        let dir = std::env::temp_dir().join(format!("ganpd-version-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = state_path(&dir);
        let mut snap = Snapshot::of("s", &map, progress(), &[], &[]);
        snap.version = STATE_VERSION + 1;
        write_atomic(&path, &snap).unwrap();
        let Loaded::Corrupt { kept_as, reason } = load(&path).unwrap() else {
            panic!("another version loaded")
        };
        assert_eq!(
            reason,
            format!(
                "state version {} (expected {STATE_VERSION})",
                STATE_VERSION + 1
            )
        );
        assert_eq!(
            std::fs::read(&kept_as).unwrap(),
            std::fs::read(&path).unwrap()
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn corrupt_file_is_kept_aside() {
        let dir = std::env::temp_dir().join(format!("ganpd-corrupt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = state_path(&dir);
        std::fs::write(&path, b"{\"version\": 1, \"scen").unwrap();
        let Loaded::Corrupt { kept_as, reason } = load(&path).unwrap() else {
            panic!("not reported corrupt")
        };
        assert_eq!(std::fs::read(&kept_as).unwrap(), b"{\"version\": 1, \"scen");
        assert!(reason.contains("EOF"), "{reason}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
