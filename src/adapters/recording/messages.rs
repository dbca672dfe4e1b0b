//! The messages of the channels that are not inteliplan's own records: Foxglove's `SceneUpdate`
//! and `Log` (the fields Foxglove reads, with its names), the joint positions, the world snapshot
//! and the session's start. Each channel's JSON schema is derived from its type (`schema`), so a
//! schema cannot drift from what is written.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::SessionInfo;
use crate::domain::world::{DrawerId, ObjectId, SiteId};

/// The JSON schema of `T`, as the recording stores it.
pub fn schema<T: JsonSchema>() -> Value {
    serde_json::to_value(schemars::schema_for!(T)).expect("a schema serialises")
}

/// A time on the log's clock (`foxglove.Time`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Time {
    pub sec: u64,
    pub nsec: u32,
}

impl Time {
    pub fn from_ns(ns: u64) -> Self {
        Self {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<[f64; 3]> for Vector3 {
    fn from([x, y, z]: [f64; 3]) -> Self {
        Self { x, y, z }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Color {
    pub r: f64,
    pub g: f64,
    pub b: f64,
    pub a: f64,
}

impl From<[f64; 4]> for Color {
    fn from([r, g, b, a]: [f64; 4]) -> Self {
        Self { r, g, b, a }
    }
}

/// A box or a sphere (`foxglove.CubePrimitive`, `foxglove.SpherePrimitive`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Primitive {
    pub pose: Pose,
    pub size: Vector3,
    pub color: Color,
}

/// `foxglove.CylinderPrimitive`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Cylinder {
    pub pose: Pose,
    pub size: Vector3,
    pub bottom_scale: f64,
    pub top_scale: f64,
    pub color: Color,
}

/// Entries of a `SceneEntity` that we never fill (arrows, lines, triangles, texts, models,
/// metadata): always empty arrays.
pub type Unused = Vec<Map<String, Value>>;

/// `foxglove.SceneEntity`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SceneEntity {
    pub timestamp: Time,
    pub frame_id: String,
    pub id: String,
    pub lifetime: Time,
    pub frame_locked: bool,
    pub metadata: Unused,
    pub arrows: Unused,
    pub cubes: Vec<Primitive>,
    pub spheres: Vec<Primitive>,
    pub cylinders: Vec<Cylinder>,
    pub lines: Unused,
    pub triangles: Unused,
    pub texts: Unused,
    pub models: Unused,
}

impl SceneEntity {
    /// An entity in the world frame at `t` with these shapes, kept until replaced.
    pub fn new(
        t: u64,
        id: String,
        cubes: Vec<Primitive>,
        spheres: Vec<Primitive>,
        cylinders: Vec<Cylinder>,
    ) -> Self {
        Self {
            timestamp: Time::from_ns(t),
            frame_id: "world".into(),
            id,
            lifetime: Time { sec: 0, nsec: 0 },
            frame_locked: false,
            metadata: Vec::new(),
            arrows: Vec::new(),
            cubes,
            spheres,
            cylinders,
            lines: Vec::new(),
            triangles: Vec::new(),
            texts: Vec::new(),
            models: Vec::new(),
        }
    }
}

/// `foxglove.SceneUpdate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SceneUpdate {
    /// Always empty: every frame replaces the entities by id.
    pub deletions: Unused,
    pub entities: Vec<SceneEntity>,
}

/// `foxglove.Log`: one line of the conversation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Log {
    pub timestamp: Time,
    /// Foxglove's levels: 2 is INFO.
    pub level: u8,
    pub message: String,
    /// Who said it: `user`, `robot`, `fault`.
    pub name: String,
    pub file: String,
    pub line: u32,
}

/// `/robot/joints`: the motion chain's configuration at one waypoint of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct JointPositions {
    pub timestamp: Time,
    pub step: String,
    pub names: Vec<String>,
    pub positions: Vec<f64>,
}

/// `/session`: what the session was started with, and the joint names of its trajectories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SessionStart {
    #[serde(flatten)]
    pub info: SessionInfo,
    pub joint_names: Vec<String>,
}

/// `/reset`: the world went back to the scene's start (the `/world` snapshot follows).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Reset {}

/// `/world`: the world's state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct WorldSnapshot {
    pub scene: String,
    pub robot: RobotState,
    pub objects: Vec<ObjectState>,
    pub drawers: Vec<DrawerState>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RobotState {
    pub at: SiteId,
    /// x (m), y (m), yaw (rad).
    pub base: [f64; 3],
    pub holding: Option<ObjectId>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ObjectState {
    pub name: ObjectId,
    pub position: [f64; 3],
    /// The symbolic location, in words (`kitchen table`, `in the drawer`).
    pub location: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct DrawerState {
    pub name: DrawerId,
    pub opening_m: f64,
    pub open: bool,
}
