//! Messages of Foxglove's well-known schemas (JSON encoding) derived from flight records, for
//! the MCAP file: Foxglove's 3D panel draws `PoseInFrame`, `PosesInFrame` and `SceneUpdate`
//! and its Log panel lists `foxglove.Log` without any set-up; PlotJuggler and Rerun read the
//! same JSON. Field names and enum values follow Foxglove's schema definitions (`Time` is
//! `{sec, nsec}`, `Log.level` 1 debug .. 5 fatal). Everything is in the map frame (`map`), the
//! anchors' plane at z = 0.

use super::{AnchorRow, AnchorSource, Record};
use serde_json::{Value, json};
use std::sync::OnceLock;

/// The schemas used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schema {
    PoseInFrame,
    PosesInFrame,
    SceneUpdate,
    Log,
}

impl Schema {
    /// The schema name Foxglove recognises.
    pub fn name(self) -> &'static str {
        match self {
            Schema::PoseInFrame => "foxglove.PoseInFrame",
            Schema::PosesInFrame => "foxglove.PosesInFrame",
            Schema::SceneUpdate => "foxglove.SceneUpdate",
            Schema::Log => "foxglove.Log",
        }
    }

    /// The JSON schema text.
    pub fn json(self) -> &'static str {
        static TEXT: [OnceLock<String>; 4] = [const { OnceLock::new() }; 4];
        TEXT[self as usize].get_or_init(|| schema(self).to_string())
    }
}

fn obj(title: &str, props: Value) -> Value {
    json!({"type": "object", "title": title, "properties": props})
}

fn time_schema() -> Value {
    obj(
        "time",
        json!({
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
        }),
    )
}

fn vec3_schema() -> Value {
    obj(
        "foxglove.Vector3",
        json!({"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}),
    )
}

fn pose_schema() -> Value {
    obj(
        "foxglove.Pose",
        json!({
            "position": vec3_schema(),
            "orientation": obj("foxglove.Quaternion", json!({
                "x": {"type": "number"}, "y": {"type": "number"},
                "z": {"type": "number"}, "w": {"type": "number"}
            }))
        }),
    )
}

fn color_schema() -> Value {
    obj(
        "foxglove.Color",
        json!({
            "r": {"type": "number"}, "g": {"type": "number"},
            "b": {"type": "number"}, "a": {"type": "number"}
        }),
    )
}

fn schema(s: Schema) -> Value {
    let mut v = match s {
        Schema::PoseInFrame => obj(
            "foxglove.PoseInFrame",
            json!({"timestamp": time_schema(), "frame_id": {"type": "string"}, "pose": pose_schema()}),
        ),
        Schema::PosesInFrame => obj(
            "foxglove.PosesInFrame",
            json!({
                "timestamp": time_schema(),
                "frame_id": {"type": "string"},
                "poses": {"type": "array", "items": pose_schema()}
            }),
        ),
        Schema::SceneUpdate => {
            let sphere = obj(
                "foxglove.SpherePrimitive",
                json!({"pose": pose_schema(), "size": vec3_schema(), "color": color_schema()}),
            );
            let text = obj(
                "foxglove.TextPrimitive",
                json!({
                    "pose": pose_schema(), "billboard": {"type": "boolean"},
                    "font_size": {"type": "number"}, "scale_invariant": {"type": "boolean"},
                    "color": color_schema(), "text": {"type": "string"}
                }),
            );
            let any = json!({"type": "array", "items": {"type": "object"}});
            let entity = obj(
                "foxglove.SceneEntity",
                json!({
                    "timestamp": time_schema(),
                    "frame_id": {"type": "string"},
                    "id": {"type": "string"},
                    "lifetime": obj("duration", json!({
                        "sec": {"type": "integer"}, "nsec": {"type": "integer"}
                    })),
                    "frame_locked": {"type": "boolean"},
                    "metadata": {"type": "array", "items": obj("foxglove.KeyValuePair", json!({
                        "key": {"type": "string"}, "value": {"type": "string"}
                    }))},
                    "arrows": any, "cubes": any,
                    "spheres": {"type": "array", "items": sphere},
                    "cylinders": any, "lines": any, "triangles": any,
                    "texts": {"type": "array", "items": text},
                    "models": any
                }),
            );
            obj(
                "foxglove.SceneUpdate",
                json!({
                    "deletions": {"type": "array", "items": {"type": "object"}},
                    "entities": {"type": "array", "items": entity}
                }),
            )
        }
        Schema::Log => obj(
            "foxglove.Log",
            json!({
                "timestamp": time_schema(),
                "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
                "message": {"type": "string"},
                "name": {"type": "string"},
                "file": {"type": "string"},
                "line": {"type": "integer", "minimum": 0}
            }),
        ),
    };
    v["$schema"] = json!("https://json-schema.org/draft/2020-12/schema");
    v
}

/// One derived message.
#[derive(Debug, Clone)]
pub struct Derived {
    pub topic: &'static str,
    pub schema: Schema,
    pub json: Value,
}

fn stamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn pose(x: f64, y: f64, z: f64) -> Value {
    json!({"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

/// Log levels of `foxglove.Log`.
const INFO: u8 = 2;
const WARNING: u8 = 3;

/// The Foxglove messages a flight record `r` implies, stamped `ns`.
pub fn derive(r: &Record, ns: u64) -> Vec<Derived> {
    let mut out = Vec::new();
    let log = |level: u8, message: String| Derived {
        topic: "/log",
        schema: Schema::Log,
        json: json!({
            "timestamp": stamp(ns), "level": level, "message": message,
            "name": "ganpd", "file": "", "line": 0
        }),
    };
    match r {
        Record::Fix { x, y, .. } => out.push(Derived {
            topic: "/pose",
            schema: Schema::PoseInFrame,
            json: json!({"timestamp": stamp(ns), "frame_id": "map", "pose": pose(*x, *y, 0.0)}),
        }),
        Record::Setpoint { x, y, z, .. } => out.push(Derived {
            topic: "/setpoint",
            schema: Schema::PoseInFrame,
            json: json!({"timestamp": stamp(ns), "frame_id": "map", "pose": pose(*x, *y, *z)}),
        }),
        Record::Start {
            path,
            seed,
            resumed,
            ..
        } => {
            let poses: Vec<Value> = path.iter().map(|p| pose(p[0], p[1], 0.0)).collect();
            out.push(Derived {
                topic: "/path",
                schema: Schema::PosesInFrame,
                json: json!({"timestamp": stamp(ns), "frame_id": "map", "poses": poses}),
            });
            out.push(log(
                INFO,
                format!("flight record started (seed {seed}, resumed {resumed})"),
            ));
        }
        Record::Anchors { anchors, .. } => {
            let entities: Vec<Value> = anchors.iter().map(|a| anchor_entity(a, ns)).collect();
            out.push(Derived {
                topic: "/anchors",
                schema: Schema::SceneUpdate,
                json: json!({"deletions": [], "entities": entities}),
            });
        }
        Record::Mission { event } => out.push(log(
            INFO,
            format!(
                "mission: {}",
                serde_json::to_string(event).unwrap_or_default()
            ),
        )),
        Record::Failsafe { what, .. } => out.push(log(WARNING, format!("failsafe: {what}"))),
        Record::Link { what, .. } => out.push(log(INFO, format!("link: {what}"))),
        Record::DropFailed { id, detail, .. } => {
            out.push(log(WARNING, format!("drop of {id} failed: {detail}")))
        }
        _ => {}
    }
    out
}

fn anchor_entity(a: &AnchorRow, ns: u64) -> Value {
    let (x, y) = (a.x, a.y);
    let source = match a.source {
        AnchorSource::Surveyed => "surveyed",
        AnchorSource::Dropped => "dropped",
        AnchorSource::Corrected => "corrected",
        AnchorSource::Joint => "joint",
    };
    let color = match a.source {
        AnchorSource::Surveyed => json!({"r": 0.1, "g": 0.45, "b": 0.91, "a": 1.0}),
        AnchorSource::Corrected | AnchorSource::Joint => {
            json!({"r": 0.2, "g": 0.66, "b": 0.33, "a": 1.0})
        }
        AnchorSource::Dropped => json!({"r": 0.85, "g": 0.19, "b": 0.15, "a": 1.0}),
    };
    let id = a.id;
    json!({
        "timestamp": stamp(ns),
        "frame_id": "map",
        "id": format!("anchor-{id}"),
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false,
        "metadata": [{"key": "source", "value": source}],
        "arrows": [], "cubes": [], "cylinders": [], "lines": [], "triangles": [], "models": [],
        "spheres": [{"pose": pose(x, y, 0.0), "size": {"x": 0.6, "y": 0.6, "z": 0.6}, "color": color}],
        "texts": [{"pose": pose(x, y, 0.8), "billboard": true, "font_size": 14.0,
            "scale_invariant": true, "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
            "text": format!("{id} ({source})")}]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fix_becomes_a_pose_and_anchors_a_scene_update() {
        let ns = 1_700_000_000_250_000_000u64;
        let rec = |v: Value| -> Record { serde_json::from_value(v).unwrap() };
        let fix = rec(
            json!({"kind": "fix", "t": 1.0, "x": 3.5, "y": -2.0, "sigma_x": 0.1,
            "sigma_y": 0.1, "pdop": 1.2, "anchors": 4, "rejected": 0}),
        );
        let d = derive(&fix, ns);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].topic, "/pose");
        assert_eq!(
            d[0].json["timestamp"],
            json!({"sec": 1_700_000_000u64, "nsec": 250_000_000u64})
        );
        assert_eq!(d[0].json["pose"]["position"]["x"], 3.5);
        let anchors = rec(json!({"kind": "anchors", "t": 0.0, "anchors": [
            {"id": "1001", "x": 0.0, "y": 0.0, "source": "surveyed"},
            {"id": "D00E", "x": 30.0, "y": 1.0, "source": "dropped"}]}));
        let d = derive(&anchors, ns);
        assert_eq!(d[0].schema, Schema::SceneUpdate);
        let e = d[0].json["entities"].as_array().unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(e[1]["id"], "anchor-D00E");
        assert_eq!(e[1]["spheres"][0]["pose"]["position"]["x"], 30.0);
        assert!(derive(&rec(json!({"kind": "ranges", "t": 0.0, "ranges": []})), ns).is_empty());
        let f = derive(
            &rec(json!({"kind": "failsafe", "t": 2.0, "what": "uwb lost"})),
            ns,
        );
        assert_eq!(f[0].json["level"], 3);
    }

    #[test]
    fn schemas_are_json_and_name_foxglove_types() {
        for s in [
            Schema::PoseInFrame,
            Schema::PosesInFrame,
            Schema::SceneUpdate,
            Schema::Log,
        ] {
            let v: Value = serde_json::from_str(s.json()).unwrap();
            assert_eq!(v["title"], s.name());
            assert!(v["properties"].is_object());
        }
    }
}
