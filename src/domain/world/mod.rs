//! World: the scene file, the continuous state of the home (furniture, drawers, objects, robot base)
//! and the symbolic state derived from it (on, in, holding, open).
//!
//! Owns the scene TOML format and its errors (file:line). The symbolic state is always *derived*
//! from positions, never stored beside them, so the two cannot disagree. Must not plan, move or
//! print.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::common::geometry::{Aabb, Pose2, dist_xy};
use crate::common::text::line_of;

mod condition;
pub mod generate;
pub use condition::{CONDITION_FORMS, Condition, Subject};

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(
            Debug,
            Clone,
            PartialEq,
            Eq,
            PartialOrd,
            Ord,
            Hash,
            serde::Serialize,
            serde::Deserialize,
            schemars::JsonSchema,
        )]
        #[serde(transparent)]
        pub struct $name(pub String);

        impl $name {
            pub fn new(name: impl Into<String>) -> Self {
                Self(name.into())
            }
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

id_type!(
    /// An object the robot can pick (`apple`, `water bottle`).
    ObjectId
);
id_type!(
    /// A place the robot can go to: a piece of furniture or a named place (`kitchen table`, `user`).
    SiteId
);
id_type!(
    /// A container that opens and closes (`drawer`).
    DrawerId
);

/// Which way the robot turns on the spot.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    Left,
    Right,
    Around,
}

impl Direction {
    pub const ALL: [Direction; 3] = [Direction::Left, Direction::Right, Direction::Around];

    /// The change of heading, counter-clockwise positive (around turns left, all the way).
    pub fn yaw_rad(self) -> f64 {
        match self {
            Self::Left => std::f64::consts::FRAC_PI_2,
            Self::Right => -std::f64::consts::FRAC_PI_2,
            Self::Around => std::f64::consts::PI,
        }
    }
}

impl fmt::Display for Direction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Left => "left",
            Self::Right => "right",
            Self::Around => "around",
        })
    }
}

/// Errors loading a scene; each names the file and, where it can, the line.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The reason is in the message, not a source, so `{:#}` says it once.
    #[error("cannot read scene {path}: {io}")]
    Read { path: PathBuf, io: std::io::Error },
    #[error("{message} in scene {path}:{line}")]
    Invalid {
        message: String,
        path: PathBuf,
        line: usize,
    },
    #[error("{message} in scene {path}")]
    Parse { message: String, path: PathBuf },
}

// ---- scene file --------------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: String,
    robot: RobotSection,
    #[serde(default)]
    rooms: Vec<RoomFile>,
    #[serde(default)]
    places: Vec<PlaceFile>,
    #[serde(default)]
    furniture: Vec<FurnitureFile>,
    #[serde(default)]
    objects: Vec<ObjectFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotSection {
    start: Spanned<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RoomFile {
    name: Spanned<String>,
    min: [f64; 2],
    max: [f64; 2],
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlaceFile {
    name: Spanned<String>,
    xy: [f64; 2],
    #[serde(default)]
    yaw_deg: f64,
    #[serde(default)]
    description: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FurnitureFile {
    name: Spanned<String>,
    center: [f64; 2],
    size: Spanned<[f64; 3]>,
    facing: Spanned<String>,
    /// An open-top receptacle (trash can, basket, box): things go `in` it, not on it.
    #[serde(default)]
    container: bool,
    /// Categories of things usually kept here (`keeps = ["snack", "drink"]`): where a search
    /// looks first.
    #[serde(default)]
    keeps: Vec<String>,
    #[serde(default)]
    drawers: Vec<DrawerFile>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DrawerFile {
    name: Spanned<String>,
    floor_m: f64,
    width_m: f64,
    depth_m: f64,
    height_m: f64,
    travel_m: f64,
    #[serde(default)]
    open: bool,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObjectFile {
    name: Spanned<String>,
    #[serde(default)]
    categories: Vec<String>,
    on: Option<Spanned<String>>,
    #[serde(rename = "in")]
    inside: Option<Spanned<String>>,
    #[serde(default)]
    at: [f64; 2],
    size: [f64; 3],
}

// ---- continuous world --------------------------------------------------------------------------

/// The side of a piece of furniture the robot approaches from (and drawers open towards).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Facing {
    PlusX,
    MinusX,
    PlusY,
    MinusY,
}

impl Facing {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "+x" => Self::PlusX,
            "-x" => Self::MinusX,
            "+y" => Self::PlusY,
            "-y" => Self::MinusY,
            _ => return None,
        })
    }

    /// Unit vector pointing out of the furniture towards the robot.
    pub fn normal(self) -> [f64; 2] {
        match self {
            Self::PlusX => [1.0, 0.0],
            Self::MinusX => [-1.0, 0.0],
            Self::PlusY => [0.0, 1.0],
            Self::MinusY => [0.0, -1.0],
        }
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Room {
    pub name: String,
    pub min: [f64; 2],
    pub max: [f64; 2],
}

/// A named place that is not furniture (`user`, `start`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Place {
    pub id: SiteId,
    pub pose: Pose2,
    pub description: String,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Furniture {
    pub id: SiteId,
    pub center_xy: [f64; 2],
    /// [x, y, height]; the top at `size[2]` is the surface objects stand on.
    pub size_m: [f64; 3],
    pub facing: Facing,
    /// An open-top receptacle (trash can, basket, box): a floor and four walls of
    /// `CONTAINER_WALL_M`, the height of `size_m[2]`; things are put in it, not on it.
    pub container: bool,
    /// Categories of things usually kept here, lower case (the scene's `keeps`).
    pub keeps: Vec<String>,
}

/// Thickness of a container's floor and walls.
pub const CONTAINER_WALL_M: f64 = 0.02;

impl Furniture {
    pub fn aabb(&self) -> Aabb {
        let [sx, sy, h] = self.size_m;
        Aabb {
            min: [
                self.center_xy[0] - sx / 2.0,
                self.center_xy[1] - sy / 2.0,
                0.0,
            ],
            max: [
                self.center_xy[0] + sx / 2.0,
                self.center_xy[1] + sy / 2.0,
                h,
            ],
        }
    }

    pub fn top_m(&self) -> f64 {
        self.size_m[2]
    }

    /// Where things rest: the top, or a container's inside (floor to rim, within its walls).
    pub fn support(&self) -> Aabb {
        let mut b = self.aabb();
        if self.container {
            for i in 0..2 {
                b.min[i] += CONTAINER_WALL_M;
                b.max[i] -= CONTAINER_WALL_M;
            }
            b.min[2] = CONTAINER_WALL_M;
        } else {
            b.min[2] = b.max[2];
        }
        b
    }

    /// What is solid of it: its whole box, or a container's floor and four walls (so the hand
    /// can reach in from above).
    pub fn solid_boxes(&self) -> Vec<Aabb> {
        let b = self.aabb();
        if !self.container {
            return vec![b];
        }
        let w = CONTAINER_WALL_M;
        let [x0, y0, _] = b.min;
        let [x1, y1, h] = b.max;
        let slab = |min: [f64; 3], max: [f64; 3]| Aabb { min, max };
        vec![
            slab([x0, y0, 0.0], [x1, y1, w]),
            slab([x0, y0, w], [x0 + w, y1, h]),
            slab([x1 - w, y0, w], [x1, y1, h]),
            slab([x0 + w, y0, w], [x1 - w, y0 + w, h]),
            slab([x0 + w, y1 - w, w], [x1 - w, y1, h]),
        ]
    }

    /// Half the furniture's extent along its facing normal.
    pub fn half_depth(&self) -> f64 {
        match self.facing {
            Facing::PlusX | Facing::MinusX => self.size_m[0] / 2.0,
            Facing::PlusY | Facing::MinusY => self.size_m[1] / 2.0,
        }
    }

    /// Point in the middle of the front edge (the approach side), at floor level.
    pub fn front_xy(&self) -> [f64; 2] {
        let n = self.facing.normal();
        let d = self.half_depth();
        [self.center_xy[0] + n[0] * d, self.center_xy[1] + n[1] * d]
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Drawer {
    pub id: DrawerId,
    pub cabinet: SiteId,
    pub floor_m: f64,
    pub width_m: f64,
    pub depth_m: f64,
    pub height_m: f64,
    pub travel_m: f64,
    /// How far the drawer is pulled out, 0 (closed) ..= travel.
    pub opening_m: f64,
}

impl Drawer {
    /// A drawer counts as open when pulled out by more than half its travel.
    pub fn is_open(&self) -> bool {
        self.opening_m > self.travel_m / 2.0
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Object {
    pub id: ObjectId,
    pub categories: Vec<String>,
    pub size_m: [f64; 3],
    /// Bottom centre of the object in the world frame.
    pub position: [f64; 3],
}

/// What the robot knows of an object before it has seen it: its name, categories and size — what
/// its detector is asked to find (a real robot's object vocabulary), not where it is.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Kind {
    pub id: ObjectId,
    pub categories: Vec<String>,
    pub size_m: [f64; 3],
}

impl Object {
    /// What is known of it wherever it is.
    pub fn kind(&self) -> Kind {
        Kind {
            id: self.id.clone(),
            categories: self.categories.clone(),
            size_m: self.size_m,
        }
    }
}

/// Where the robot stands: the site it last drove to, and its base pose.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RobotState {
    pub at: SiteId,
    pub base: Pose2,
    pub holding: Option<ObjectId>,
}

/// The symbolic location of an object, derived from its position.
#[derive(
    Debug,
    Clone,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum Location {
    Held,
    On(SiteId),
    In(DrawerId),
    /// In an open-top container (furniture with `container`).
    Inside(SiteId),
    /// Handed over at a place (`user`).
    At(SiteId),
    Floor,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Held => f.write_str("in the robot's hand"),
            Self::On(s) => write!(f, "{s}"),
            Self::In(d) => write!(f, "in the {d}"),
            Self::Inside(s) => write!(f, "in the {s}"),
            Self::At(s) => write!(f, "{s}"),
            Self::Floor => f.write_str("on the floor"),
        }
    }
}

/// The simulated home: continuous state. Clone it to simulate what a plan would do.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct World {
    pub name: String,
    pub path: PathBuf,
    pub rooms: Vec<Room>,
    pub places: Vec<Place>,
    pub furniture: Vec<Furniture>,
    pub drawers: Vec<Drawer>,
    /// The objects where they are (the true world) or where the robot believes them to be (a
    /// belief: only what it has seen, or been told of).
    pub objects: Vec<Object>,
    /// Every object of the scene, whether or not it is in `objects`: what can be looked for.
    pub kinds: Vec<Kind>,
    /// In a belief, the objects that are in `objects` only because the person said where they
    /// are: not seen there yet.
    pub told: BTreeSet<ObjectId>,
    /// In a belief, how many times each object has been seen where it is believed to be (its
    /// position is the mean of those sightings).
    pub sightings: BTreeMap<ObjectId, u32>,
    pub robot: RobotState,
    /// Distance from a furniture's front edge to the base centre when standing at it.
    pub standoff_m: f64,
}

/// How far from the handover point of a place an object still counts as handed over.
const HANDOVER_RADIUS_M: f64 = 0.25;
/// How far in front of a drawer's face the hand (its tool frame) takes the handle.
pub const HANDLE_OFFSET_M: f64 = 0.1;
/// Height above the floor at which the robot holds out an object to a person.
const HANDOVER_HEIGHT_M: f64 = 0.8;
/// Distance in front of a place's pose where objects are handed over.
const HANDOVER_REACH_M: f64 = 0.45;
/// Thickness of a drawer's floor and walls, as obstacles.
const DRAWER_WALL_M: f64 = 0.015;
/// How far behind a surface's front edge a told object is guessed to lie (its near side).
const TOLD_DEPTH_M: f64 = 0.1;
/// How far apart the guesses along a surface's front are tried, and how far the guess keeps
/// from what is believed beside it.
const TOLD_STEP_M: f64 = 0.05;
const TOLD_GAP_M: f64 = 0.02;
/// Vertical tolerance for an object to count as standing on a surface.
const SURFACE_TOL_M: f64 = 0.03;

/// Farthest a scene coordinate may be from the origin.
const MAX_COORDINATE_M: f64 = 1000.0;
/// Widest a scene may be each way (the drive planner's grid covers it at 5 cm).
const MAX_SPAN_M: f64 = 100.0;
/// Largest a piece of furniture (or drawer) may be, each way.
const MAX_FURNITURE_M: f64 = 20.0;
/// Largest an object may be, each way.
const MAX_OBJECT_M: f64 = 3.0;

fn check_finite(field: &str, v: &[f64]) -> Result<(), String> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(format!("{field} {v:?} is not a finite number"))
    }
}

fn check_coordinates(field: &str, v: &[f64]) -> Result<(), String> {
    check_finite(field, v)?;
    if v.iter().any(|x| x.abs() > MAX_COORDINATE_M) {
        return Err(format!(
            "{field} {v:?} is more than {MAX_COORDINATE_M:.0} m from the origin"
        ));
    }
    Ok(())
}

fn check_size(field: &str, v: &[f64], max: f64) -> Result<(), String> {
    check_finite(field, v)?;
    if v.iter().any(|&x| x <= 0.0) {
        return Err(format!("{field} {v:?} must be positive"));
    }
    if v.iter().any(|&x| x > max) {
        return Err(format!("{field} {v:?} is more than {max} m"));
    }
    Ok(())
}

/// The text of a scene file being loaded, for errors that name its file and line.
struct SceneText<'a> {
    text: &'a str,
    path: &'a Path,
}

impl SceneText<'_> {
    fn invalid(&self, message: String, span: std::ops::Range<usize>) -> WorldError {
        WorldError::Invalid {
            message,
            path: self.path.to_path_buf(),
            line: line_of(self.text, span.start),
        }
    }

    /// An error about one named entry of the file, at its name's line.
    fn entry<'s>(
        &'s self,
        kind: &'static str,
        name: &Spanned<String>,
    ) -> impl Fn(String) -> WorldError + 's {
        let (n, span) = (name.get_ref().clone(), name.span());
        move |m: String| self.invalid(format!("{kind} \"{n}\": {m}"), span.clone())
    }
}

/// The names of a scene: each well formed and used once, by rooms, places, furniture, drawers
/// and objects together.
#[derive(Default)]
struct Names(BTreeMap<String, &'static str>);

impl Names {
    fn claim(
        &mut self,
        name: &Spanned<String>,
        kind: &'static str,
        src: &SceneText<'_>,
    ) -> Result<(), WorldError> {
        let n = name.get_ref();
        if let Some(problem) = bad_name(n) {
            return Err(src.invalid(format!("{kind} name \"{n}\" {problem}"), name.span()));
        }
        if let Some(previous) = self.0.insert(n.clone(), kind) {
            return Err(src.invalid(
                format!("{kind} \"{n}\" has the same name as a {previous}"),
                name.span(),
            ));
        }
        Ok(())
    }
}

/// Every number of a scene file: finite, within physical bounds, sizes positive, drawers within
/// their cabinets, containers large enough for their walls, the whole within `MAX_SPAN_M`.
fn check_numbers(file: &SceneFile, src: &SceneText<'_>) -> Result<(), WorldError> {
    let mut extent = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    let mut grow = |xy: [f64; 2]| {
        extent = [
            extent[0].min(xy[0]),
            extent[1].min(xy[1]),
            extent[2].max(xy[0]),
            extent[3].max(xy[1]),
        ];
    };
    for r in &file.rooms {
        let at = src.entry("room", &r.name);
        check_coordinates("min", &r.min).map_err(&at)?;
        check_coordinates("max", &r.max).map_err(&at)?;
        if r.min[0] >= r.max[0] || r.min[1] >= r.max[1] {
            return Err(at(format!(
                "min {:?} must be below max {:?} on both axes",
                r.min, r.max
            )));
        }
        grow(r.min);
        grow(r.max);
    }
    for p in &file.places {
        let at = src.entry("place", &p.name);
        check_coordinates("xy", &p.xy).map_err(&at)?;
        check_finite("yaw_deg", &[p.yaw_deg]).map_err(&at)?;
        grow(p.xy);
    }
    for f in &file.furniture {
        check_furniture_numbers(f, src)?;
        let size = f.size.get_ref();
        grow([f.center[0] - size[0] / 2.0, f.center[1] - size[1] / 2.0]);
        grow([f.center[0] + size[0] / 2.0, f.center[1] + size[1] / 2.0]);
    }
    if extent[2] - extent[0] > MAX_SPAN_M || extent[3] - extent[1] > MAX_SPAN_M {
        return Err(WorldError::Parse {
            message: format!(
                "the scene spans {:.0} m × {:.0} m; drives are planned on a 5 cm grid, so a scene may span at most {MAX_SPAN_M:.0} m each way",
                extent[2] - extent[0],
                extent[3] - extent[1]
            ),
            path: src.path.to_path_buf(),
        });
    }
    for o in &file.objects {
        let at = src.entry("object", &o.name);
        check_coordinates("at", &o.at).map_err(&at)?;
        check_size("size", &o.size, MAX_OBJECT_M).map_err(&at)?;
    }
    Ok(())
}

/// One piece of furniture's numbers, with its drawers' and, for a container, its walls'.
fn check_furniture_numbers(f: &FurnitureFile, src: &SceneText<'_>) -> Result<(), WorldError> {
    let at = src.entry("furniture", &f.name);
    check_coordinates("center", &f.center).map_err(&at)?;
    check_size("size", f.size.get_ref(), MAX_FURNITURE_M).map_err(&at)?;
    let size = f.size.get_ref();
    let (along_face, deep) = if f.facing.get_ref().ends_with('x') {
        (size[1], size[0])
    } else {
        (size[0], size[1])
    };
    if f.container {
        if !f.drawers.is_empty() {
            return Err(at("a container has no drawers".into()));
        }
        let inner = size.iter().take(2).fold(f64::INFINITY, |m, &x| m.min(x));
        if inner <= 2.0 * CONTAINER_WALL_M + 0.05 || size[2] <= CONTAINER_WALL_M + 0.05 {
            return Err(at(format!(
                "size {size:?} is too small for a container (its walls are {CONTAINER_WALL_M} m thick)"
            )));
        }
    }
    for d in &f.drawers {
        let at = src.entry("drawer", &d.name);
        check_finite("floor_m", &[d.floor_m]).map_err(&at)?;
        check_size(
            "width_m, depth_m, height_m, travel_m",
            &[d.width_m, d.depth_m, d.height_m, d.travel_m],
            MAX_FURNITURE_M,
        )
        .map_err(&at)?;
        if d.floor_m < 0.0 {
            return Err(at(format!("floor_m {} is below the floor", d.floor_m)));
        }
        if d.width_m > along_face + 1e-9 || d.depth_m > deep + 1e-9 {
            return Err(at(format!(
                "{} m wide and {} m deep does not fit in its {} ({} m along its front, {} m deep)",
                d.width_m,
                d.depth_m,
                f.name.get_ref(),
                along_face,
                deep
            )));
        }
        if d.travel_m > d.depth_m + 1e-9 {
            return Err(at(format!(
                "travel_m {} is more than its depth {} (it would come out of the cabinet)",
                d.travel_m, d.depth_m
            )));
        }
    }
    Ok(())
}

/// No furniture overlaps other furniture or stands on a place.
fn check_layout(file: &SceneFile, src: &SceneText<'_>) -> Result<(), WorldError> {
    let footprint = |f: &FurnitureFile| {
        let s = f.size.get_ref();
        [
            f.center[0] - s[0] / 2.0,
            f.center[1] - s[1] / 2.0,
            f.center[0] + s[0] / 2.0,
            f.center[1] + s[1] / 2.0,
        ]
    };
    for (k, a) in file.furniture.iter().enumerate() {
        let fa = footprint(a);
        for b in &file.furniture[..k] {
            let fb = footprint(b);
            if fa[0] < fb[2] - 1e-9
                && fb[0] < fa[2] - 1e-9
                && fa[1] < fb[3] - 1e-9
                && fb[1] < fa[3] - 1e-9
            {
                return Err(src.invalid(
                    format!(
                        "furniture \"{}\" overlaps \"{}\"",
                        a.name.get_ref(),
                        b.name.get_ref()
                    ),
                    a.name.span(),
                ));
            }
        }
        for p in &file.places {
            if p.xy[0] > fa[0] && p.xy[0] < fa[2] && p.xy[1] > fa[1] && p.xy[1] < fa[3] {
                return Err(src.invalid(
                    format!(
                        "furniture \"{}\" stands on the place \"{}\" ({:?})",
                        a.name.get_ref(),
                        p.name.get_ref(),
                        p.xy
                    ),
                    a.name.span(),
                ));
            }
        }
    }
    Ok(())
}

/// The furniture of a scene file with its drawers, every name claimed.
fn build_furniture(
    files: &[FurnitureFile],
    names: &mut Names,
    src: &SceneText<'_>,
) -> Result<(Vec<Furniture>, Vec<Drawer>), WorldError> {
    let mut furniture = Vec::new();
    let mut drawers = Vec::new();
    for f in files {
        names.claim(&f.name, "furniture", src)?;
        let facing = Facing::parse(f.facing.get_ref()).ok_or_else(|| {
            src.invalid(
                format!(
                    "facing \"{}\" is not one of +x, -x, +y, -y",
                    f.facing.get_ref()
                ),
                f.facing.span(),
            )
        })?;
        let id = SiteId::new(f.name.get_ref());
        for d in &f.drawers {
            names.claim(&d.name, "drawer", src)?;
            if d.floor_m + d.height_m > f.size.get_ref()[2] {
                return Err(src.invalid(
                    "drawer sticks out of the top of its cabinet".into(),
                    d.name.span(),
                ));
            }
            drawers.push(Drawer {
                id: DrawerId::new(d.name.get_ref()),
                cabinet: id.clone(),
                floor_m: d.floor_m,
                width_m: d.width_m,
                depth_m: d.depth_m,
                height_m: d.height_m,
                travel_m: d.travel_m,
                opening_m: if d.open { d.travel_m } else { 0.0 },
            });
        }
        furniture.push(Furniture {
            id,
            center_xy: f.center,
            size_m: *f.size.get_ref(),
            facing,
            container: f.container,
            keeps: f.keeps.iter().map(|c| c.to_lowercase()).collect(),
        });
    }
    Ok((furniture, drawers))
}

impl World {
    /// Loads a scene file. `base_radius_m` is the robot's footprint radius, used to place the
    /// base in front of furniture.
    pub fn load(path: &Path, base_radius_m: f64) -> Result<World, WorldError> {
        let text = std::fs::read_to_string(path).map_err(|io| WorldError::Read {
            path: path.to_path_buf(),
            io,
        })?;
        Self::from_toml(&text, path, base_radius_m)
    }

    /// Parses scene text; `path` is only used in error messages. In three passes: every number
    /// checked (`check_numbers`), the layout checked (`check_layout`), then the world built with
    /// every name claimed once.
    pub fn from_toml(text: &str, path: &Path, base_radius_m: f64) -> Result<World, WorldError> {
        let file: SceneFile = toml::from_str(text).map_err(|e| {
            let line = e.span().map(|s| line_of(text, s.start));
            let message = e.message().to_string();
            match line {
                Some(line) => WorldError::Invalid {
                    message,
                    path: path.to_path_buf(),
                    line,
                },
                None => WorldError::Parse {
                    message,
                    path: path.to_path_buf(),
                },
            }
        })?;
        let src = SceneText { text, path };
        check_numbers(&file, &src)?;
        check_layout(&file, &src)?;

        let mut names = Names::default();
        for r in &file.rooms {
            names.claim(&r.name, "room", &src)?;
        }
        let mut places = Vec::new();
        for p in &file.places {
            names.claim(&p.name, "place", &src)?;
            places.push(Place {
                id: SiteId::new(p.name.get_ref()),
                pose: Pose2::new(p.xy[0], p.xy[1], p.yaw_deg.rem_euclid(360.0).to_radians()),
                description: p.description.clone(),
            });
        }
        let (furniture, drawers) = build_furniture(&file.furniture, &mut names, &src)?;
        let mut world = World {
            name: file.name,
            path: path.to_path_buf(),
            rooms: file
                .rooms
                .into_iter()
                .map(|r| Room {
                    name: r.name.into_inner(),
                    min: r.min,
                    max: r.max,
                })
                .collect(),
            places,
            furniture,
            drawers,
            objects: Vec::new(),
            kinds: Vec::new(),
            told: BTreeSet::new(),
            sightings: BTreeMap::new(),
            robot: RobotState {
                at: SiteId::new(""),
                base: Pose2::new(0.0, 0.0, 0.0),
                holding: None,
            },
            standoff_m: base_radius_m + 0.05,
        };
        for o in &file.objects {
            names.claim(&o.name, "object", &src)?;
            let position = world.object_position(o, &src)?;
            world.objects.push(Object {
                id: ObjectId::new(o.name.get_ref()),
                categories: o.categories.iter().map(|c| c.to_lowercase()).collect(),
                size_m: o.size,
                position,
            });
        }
        world.kinds = world.objects.iter().map(Object::kind).collect();

        let start = SiteId::new(file.robot.start.get_ref());
        let base = world.stand_pose(&start).ok_or_else(|| {
            src.invalid(
                format!("robot start \"{start}\" is not a place or furniture"),
                file.robot.start.span(),
            )
        })?;
        world.robot = RobotState {
            at: start,
            base,
            holding: None,
        };
        Ok(world)
    }

    /// Where an object of the scene file lies: on a piece of furniture (at its offset from the
    /// middle of the top), in a container (on its floor) or in a drawer (on its floor), checked
    /// to be within it.
    fn object_position(&self, o: &ObjectFile, src: &SceneText<'_>) -> Result<[f64; 3], WorldError> {
        let invalid = |message: String, span: std::ops::Range<usize>| src.invalid(message, span);
        let off_edge = |what: &str, of: &dyn fmt::Display| {
            invalid(
                format!("object \"{}\" at {:?} {what} {of}", o.name.get_ref(), o.at),
                o.name.span(),
            )
        };
        match (&o.on, &o.inside) {
            (Some(on), None) => {
                let f = self.furniture_by_name(on.get_ref()).ok_or_else(|| {
                    invalid(format!("unknown furniture \"{}\"", on.get_ref()), on.span())
                })?;
                if f.container {
                    return Err(invalid(
                        format!(
                            "{} is a container: put object \"{}\" `in` it",
                            f.id,
                            o.name.get_ref()
                        ),
                        on.span(),
                    ));
                }
                let p = [
                    f.center_xy[0] + o.at[0],
                    f.center_xy[1] + o.at[1],
                    f.top_m(),
                ];
                if !f.aabb().contains_xy([p[0], p[1]], 0.0) {
                    return Err(off_edge("is off the edge of", &f.id));
                }
                Ok(p)
            }
            (None, Some(inside)) if self.furniture_by_name(inside.get_ref()).is_some() => {
                let f = self.furniture_by_name(inside.get_ref()).expect("checked");
                if !f.container {
                    return Err(invalid(
                        format!(
                            "{} is not a container (`container = true`): put object \"{}\" `on` it",
                            f.id,
                            o.name.get_ref()
                        ),
                        inside.span(),
                    ));
                }
                let b = f.support();
                let p = [f.center_xy[0] + o.at[0], f.center_xy[1] + o.at[1], b.min[2]];
                let half = [o.size[0] / 2.0, o.size[1] / 2.0];
                if !(b.contains_xy([p[0] - half[0], p[1] - half[1]], 0.0)
                    && b.contains_xy([p[0] + half[0], p[1] + half[1]], 0.0))
                {
                    return Err(off_edge("does not fit in", &f.id));
                }
                Ok(p)
            }
            (None, Some(inside)) => {
                let d = self
                    .drawer(&DrawerId::new(inside.get_ref()))
                    .ok_or_else(|| {
                        invalid(
                            format!("unknown drawer or container \"{}\"", inside.get_ref()),
                            inside.span(),
                        )
                    })?;
                let b = self.drawer_box(d);
                let c = [(b.min[0] + b.max[0]) / 2.0, (b.min[1] + b.max[1]) / 2.0];
                let p = [c[0] + o.at[0], c[1] + o.at[1], b.min[2]];
                if !b.contains_xy([p[0], p[1]], 0.0) {
                    return Err(off_edge("does not fit in", &d.id));
                }
                Ok(p)
            }
            _ => Err(invalid(
                format!(
                    "object \"{}\" needs exactly one of `on` or `in`",
                    o.name.get_ref()
                ),
                o.name.span(),
            )),
        }
    }

    /// What `X in NAME` means here: in the drawer of that name, or in the container; `None`
    /// when it is neither.
    pub fn inside_of(&self, name: &str) -> Option<Location> {
        let d = DrawerId::new(name);
        if self.drawer(&d).is_some() {
            return Some(Location::In(d));
        }
        self.furniture_by_name(name)
            .filter(|f| f.container)
            .map(|f| Location::Inside(f.id.clone()))
    }

    pub fn furniture_by_name(&self, name: &str) -> Option<&Furniture> {
        self.furniture.iter().find(|f| f.id.as_str() == name)
    }

    pub fn place(&self, id: &SiteId) -> Option<&Place> {
        self.places.iter().find(|p| &p.id == id)
    }

    /// The place where the person is: the scene's `user` place.
    /// The object a fault command names (`the Apple` is the apple), or what to say when none
    /// does; `example` shows a command that would.
    pub fn object_named(&self, name: &str, example: &str) -> Result<ObjectId, String> {
        let name = name.trim().to_lowercase();
        let name = name.trim_start_matches("the ");
        if name.is_empty() {
            return Err(format!("name an object, e.g. \"{example}\""));
        }
        self.kinds
            .iter()
            .find(|o| o.id.as_str() == name)
            .map(|o| o.id.clone())
            .ok_or_else(|| {
                format!("there is no \"{name}\" in this scene (/scene lists the objects)")
            })
    }

    pub fn person_place(&self) -> Option<&Place> {
        self.places.iter().find(|p| p.id.as_str() == "user")
    }

    pub fn drawer(&self, id: &DrawerId) -> Option<&Drawer> {
        self.drawers.iter().find(|d| &d.id == id)
    }

    pub fn drawer_mut(&mut self, id: &DrawerId) -> Option<&mut Drawer> {
        self.drawers.iter_mut().find(|d| &d.id == id)
    }

    pub fn object(&self, id: &ObjectId) -> Option<&Object> {
        self.objects.iter().find(|o| &o.id == id)
    }

    pub fn object_mut(&mut self, id: &ObjectId) -> Option<&mut Object> {
        self.objects.iter_mut().find(|o| &o.id == id)
    }

    /// What is known of an object of the scene, seen or not.
    pub fn kind(&self, id: &ObjectId) -> Option<&Kind> {
        self.kinds.iter().find(|k| &k.id == id)
    }

    /// The robot's belief before it has looked: this world's rooms, places, furniture, drawers
    /// and robot (its map and its own state), and of the objects only the one in its hand.
    pub fn map(&self) -> World {
        let mut belief = self.clone();
        let held = self.robot.holding.clone();
        belief.objects.retain(|o| Some(&o.id) == held.as_ref());
        belief.told.clear();
        belief.sightings.clear();
        belief
    }

    /// Believes the object `id` is at `position` (bottom centre), as the camera measured it: added
    /// when it was not believed, moved when it was, seen now rather than told. False for an
    /// object of no known kind.
    pub fn believe_seen(&mut self, id: &ObjectId, position: [f64; 3]) -> bool {
        self.told.remove(id);
        self.sightings.insert(id.clone(), 1);
        if let Some(o) = self.object_mut(id) {
            o.position = position;
            return true;
        }
        let Some(kind) = self.kind(id).cloned() else {
            return false;
        };
        self.objects.push(Object {
            id: kind.id,
            categories: kind.categories,
            size_m: kind.size_m,
            position,
        });
        true
    }

    /// Takes one more sighting of `id` where it is believed to be into its position: the mean of
    /// all of them.
    pub fn seen_again(&mut self, id: &ObjectId, position: [f64; 3]) {
        let n = self.sightings.entry(id.clone()).or_insert(0);
        *n += 1;
        let k = f64::from(*n);
        if let Some(o) = self.objects.iter_mut().find(|o| &o.id == id) {
            for (p, m) in o.position.iter_mut().zip(position) {
                *p += (m - *p) / k;
            }
        }
    }

    /// No longer believes the object is anywhere (it was not where it was believed to be).
    pub fn forget(&mut self, id: &ObjectId) {
        self.objects.retain(|o| &o.id != id);
        self.told.remove(id);
        self.sightings.remove(id);
    }

    /// Believes what the person said: `id` is at `location` (on or in a piece of furniture, in
    /// a drawer), until it is seen. Its position is a guess — on a surface `TOLD_DEPTH_M` behind
    /// the front edge, nearest the middle of the front clear of what is believed there (the
    /// middle of a drawer or a container's floor) — made to be looked at, not grasped.
    pub fn tell(&mut self, id: &ObjectId, location: &Location) -> Result<(), String> {
        let kind = self
            .kind(id)
            .cloned()
            .ok_or_else(|| format!("no object \"{id}\" in the scene"))?;
        let position = match location {
            Location::In(d) => {
                let d = self.drawer(d).ok_or_else(|| format!("no drawer \"{d}\""))?;
                let b = self.drawer_box(d);
                [
                    (b.min[0] + b.max[0]) / 2.0,
                    (b.min[1] + b.max[1]) / 2.0,
                    b.min[2],
                ]
            }
            Location::On(s) | Location::Inside(s) => {
                let f = self
                    .furniture_by_name(s.as_str())
                    .ok_or_else(|| format!("no furniture \"{s}\""))?;
                let b = f.support();
                if f.container {
                    [
                        (b.min[0] + b.max[0]) / 2.0,
                        (b.min[1] + b.max[1]) / 2.0,
                        b.min[2],
                    ]
                } else {
                    // Along the front, the spot nearest its middle clear of everything believed
                    // there (a guess that blocks nothing and is blocked by nothing).
                    let n = f.facing.normal();
                    let t = [-n[1], n[0]];
                    let front = f.front_xy();
                    let r = kind.size_m[0].max(kind.size_m[1]) / 2.0;
                    let depth = TOLD_DEPTH_M + r;
                    let half_width = (f.size_m[0] * t[0].abs() + f.size_m[1] * t[1].abs()) / 2.0;
                    let at = |along: f64| {
                        [
                            front[0] - n[0] * depth + t[0] * along,
                            front[1] - n[1] * depth + t[1] * along,
                            b.min[2],
                        ]
                    };
                    let clear = |p: [f64; 3]| {
                        self.objects.iter().filter(|o| &o.id != id).all(|o| {
                            (0..2).any(|i| {
                                (o.position[i] - p[i]).abs() >= o.size_m[i] / 2.0 + r + TOLD_GAP_M
                            })
                        })
                    };
                    let steps = ((half_width - r).max(0.0) / TOLD_STEP_M) as i32;
                    (0..=steps)
                        .flat_map(|k| [k, -k])
                        .map(|k| at(f64::from(k) * TOLD_STEP_M))
                        .find(|p| clear(*p))
                        .unwrap_or_else(|| at(0.0))
                }
            }
            other => return Err(format!("cannot believe an object is {other}")),
        };
        if self.robot.holding.as_ref() == Some(id) {
            return Err(format!("the {id} is in the robot's hand"));
        }
        self.forget(id);
        self.objects.push(Object {
            id: kind.id,
            categories: kind.categories,
            size_m: kind.size_m,
            position,
        });
        self.told.insert(id.clone());
        Ok(())
    }

    /// Every site the robot can go to: furniture first, then places, in file order.
    pub fn sites(&self) -> Vec<SiteId> {
        self.furniture
            .iter()
            .map(|f| f.id.clone())
            .chain(self.places.iter().map(|p| p.id.clone()))
            .collect()
    }

    /// The base pose for standing at a site: in front of a piece of furniture, facing it (clear of
    /// its drawers when they are pulled out), or a place's own pose.
    pub fn stand_pose(&self, site: &SiteId) -> Option<Pose2> {
        if let Some(p) = self.place(site) {
            return Some(p.pose);
        }
        let f = self.furniture_by_name(site.as_str())?;
        let n = f.facing.normal();
        let drawer_travel = self
            .drawers
            .iter()
            .filter(|d| d.cabinet == f.id)
            .map(|d| d.travel_m)
            .fold(0.0, f64::max);
        let front = f.front_xy();
        let off = self.standoff_m + drawer_travel;
        Some(Pose2::new(
            front[0] + n[0] * off,
            front[1] + n[1] * off,
            (-n[1]).atan2(-n[0]),
        ))
    }

    /// Everything solid the robot must not touch, as boxes: furniture (solid to the floor), the
    /// part of each drawer pulled out of its cabinet (a floor and three walls, so the hand can
    /// reach in from above), and every object not in the hand.
    pub fn obstacles(&self) -> Vec<(String, Aabb)> {
        let mut out: Vec<(String, Aabb)> = self
            .furniture
            .iter()
            .flat_map(|f| f.solid_boxes().into_iter().map(|b| (f.id.to_string(), b)))
            .collect();
        out.extend(self.movable_obstacles());
        out
    }

    /// The furniture's boxes: what never moves (the motion planner's static obstacles).
    pub fn static_obstacles(&self) -> Vec<Aabb> {
        self.furniture
            .iter()
            .flat_map(Furniture::solid_boxes)
            .collect()
    }

    /// The obstacles that come and go: open drawers and objects not in the hand.
    pub fn movable_obstacles(&self) -> Vec<(String, Aabb)> {
        let mut out = Vec::new();
        for d in self.drawers.iter().filter(|d| d.opening_m > 0.0) {
            let Some(f) = self.furniture_by_name(d.cabinet.as_str()) else {
                continue;
            };
            let inner = self.drawer_box(d);
            let cab = f.aabb();
            // Only what sticks out of the cabinet is new; the rest is inside its box already.
            let mut outside = inner;
            let n = f.facing.normal();
            for (i, &ni) in n.iter().enumerate() {
                if ni > 0.0 {
                    outside.min[i] = outside.min[i].max(cab.max[i]);
                } else if ni < 0.0 {
                    outside.max[i] = outside.max[i].min(cab.min[i]);
                }
            }
            if (0..2).any(|i| outside.max[i] <= outside.min[i]) {
                continue;
            }
            let w = DRAWER_WALL_M;
            let [x0, y0, z0] = outside.min;
            let [x1, y1, z1] = outside.max;
            let name = d.id.as_str();
            let slab = |tag: &str, min: [f64; 3], max: [f64; 3]| {
                (format!("{name} {tag}"), Aabb { min, max })
            };
            out.push(slab("floor", [x0, y0, z0 - w], [x1, y1, z0]));
            // Three walls: the side against the cabinet is the cabinet's own (solid) box.
            let walls = [
                ("wall -x", [-1.0, 0.0], [x0 - w, y0, z0], [x0, y1, z1]),
                ("wall +x", [1.0, 0.0], [x1, y0, z0], [x1 + w, y1, z1]),
                ("wall -y", [0.0, -1.0], [x0, y0 - w, z0], [x1, y0, z1]),
                ("wall +y", [0.0, 1.0], [x0, y1, z0], [x1, y1 + w, z1]),
            ];
            for (tag, outward, min, max) in walls {
                if outward[0] * n[0] + outward[1] * n[1] >= -0.5 {
                    out.push(slab(tag, min, max));
                }
            }
        }
        for o in &self.objects {
            if self.robot.holding.as_ref() == Some(&o.id) {
                continue;
            }
            let [x, y, z] = o.position;
            let [sx, sy, sz] = o.size_m;
            out.push((
                o.id.as_str().to_string(),
                Aabb {
                    min: [x - sx / 2.0, y - sy / 2.0, z],
                    max: [x + sx / 2.0, y + sy / 2.0, z + sz],
                },
            ));
        }
        out
    }

    /// Slides a drawer to `opening_m` (clamped to its travel), carrying what is in it. Returns
    /// false when there is no such drawer.
    pub fn slide_drawer(&mut self, d: &DrawerId, opening_m: f64) -> bool {
        let Some(drawer) = self.drawer(d).cloned() else {
            return false;
        };
        let target = opening_m.clamp(0.0, drawer.travel_m);
        let delta = target - drawer.opening_m;
        let inside: Vec<ObjectId> = self
            .objects
            .iter()
            .filter(|o| self.location_of(o) == Location::In(d.clone()))
            .map(|o| o.id.clone())
            .collect();
        let n = self
            .furniture_by_name(drawer.cabinet.as_str())
            .map(|f| f.facing.normal())
            .unwrap_or([0.0; 2]);
        for id in inside {
            if let Some(o) = self.object_mut(&id) {
                o.position[0] += n[0] * delta;
                o.position[1] += n[1] * delta;
            }
        }
        if let Some(dm) = self.drawer_mut(d) {
            dm.opening_m = target;
        }
        true
    }

    /// The interior of a drawer at its current opening.
    pub fn drawer_box(&self, d: &Drawer) -> Aabb {
        let Some(f) = self.furniture_by_name(d.cabinet.as_str()) else {
            return Aabb {
                min: [0.0; 3],
                max: [0.0; 3],
            };
        };
        let n = f.facing.normal();
        let front = f.front_xy();
        // Centre of the interior along the normal: just behind the front, shifted by the opening.
        let along = -d.depth_m / 2.0 + d.opening_m;
        let c = [front[0] + n[0] * along, front[1] + n[1] * along];
        let (hx, hy) = if n[0] != 0.0 {
            (d.depth_m / 2.0, d.width_m / 2.0)
        } else {
            (d.width_m / 2.0, d.depth_m / 2.0)
        };
        Aabb {
            min: [c[0] - hx, c[1] - hy, d.floor_m],
            max: [c[0] + hx, c[1] + hy, d.floor_m + d.height_m],
        }
    }

    /// Where the hand takes a drawer's handle: the middle of the drawer's face (at its opening
    /// now), `HANDLE_OFFSET_M` in front of it. `None` when its cabinet is not in the scene.
    pub fn handle_point(&self, d: &Drawer) -> Option<[f64; 3]> {
        let n = self.furniture_by_name(d.cabinet.as_str())?.facing.normal();
        let b = self.drawer_box(d);
        let face = |i: usize| {
            if n[i] > 0.0 {
                b.max[i]
            } else if n[i] < 0.0 {
                b.min[i]
            } else {
                (b.min[i] + b.max[i]) / 2.0
            }
        };
        Some([
            face(0) + n[0] * HANDLE_OFFSET_M,
            face(1) + n[1] * HANDLE_OFFSET_M,
            d.floor_m + d.height_m / 2.0,
        ])
    }

    /// The point in front of a place where objects are handed over.
    pub fn handover_point(&self, place: &Place) -> [f64; 3] {
        let (s, c) = place.pose.yaw_rad.sin_cos();
        [
            place.pose.x_m + c * HANDOVER_REACH_M,
            place.pose.y_m + s * HANDOVER_REACH_M,
            HANDOVER_HEIGHT_M,
        ]
    }

    /// The symbolic location of an object, derived from its position.
    pub fn location_of(&self, o: &Object) -> Location {
        if self.robot.holding.as_ref() == Some(&o.id) {
            return Location::Held;
        }
        let p = o.position;
        for d in &self.drawers {
            if self.drawer_box(d).contains(p, 1e-6) {
                return Location::In(d.id.clone());
            }
        }
        for f in &self.furniture {
            let support = f.support();
            if !support.contains_xy([p[0], p[1]], 1e-6) {
                continue;
            }
            // In a container anywhere from its floor to its rim (things pile up in it).
            if f.container && p[2] > support.min[2] - SURFACE_TOL_M && p[2] < support.max[2] {
                return Location::Inside(f.id.clone());
            }
            if !f.container && (p[2] - f.top_m()).abs() < SURFACE_TOL_M {
                return Location::On(f.id.clone());
            }
        }
        for pl in &self.places {
            let h = self.handover_point(pl);
            if dist_xy([p[0], p[1]], [h[0], h[1]]) < HANDOVER_RADIUS_M {
                return Location::At(pl.id.clone());
            }
        }
        Location::Floor
    }

    /// Names of the objects at a symbolic location, in file order.
    pub fn objects_at(&self, location: &Location) -> Vec<&str> {
        self.objects
            .iter()
            .filter(|o| &self.location_of(o) == location)
            .map(|o| o.id.as_str())
            .collect()
    }

    /// How likely `o` is to be at each piece of furniture, from what is kept there: 3 for each of
    /// its categories the furniture `keeps`, and 1 for each category it shares with each other
    /// object on, in or inside it (fruit goes where fruit is). Only furniture with a score, best
    /// first, ties in the scene's order; where `o` itself is does not count.
    pub fn likely_sites(&self, o: &ObjectId) -> Vec<(SiteId, u32)> {
        let Some(obj) = self.kind(o) else {
            return Vec::new();
        };
        let shared = |cats: &[String]| cats.iter().filter(|c| obj.categories.contains(c)).count();
        let mut scored: Vec<(SiteId, u32)> = self
            .furniture
            .iter()
            .map(|f| {
                let kept = 3 * shared(&f.keeps);
                let beside: usize = self
                    .objects
                    .iter()
                    .filter(|other| other.id != *o)
                    .filter(|other| self.furniture_holding(other).map(|h| &h.id) == Some(&f.id))
                    .map(|other| shared(&other.categories))
                    .sum();
                (f.id.clone(), (kept + beside) as u32)
            })
            .filter(|(_, score)| *score > 0)
            .collect();
        scored.sort_by_key(|(_, score)| std::cmp::Reverse(*score));
        scored
    }

    /// The furniture an object's drawer belongs to, or the furniture it stands on.
    pub fn furniture_holding(&self, o: &Object) -> Option<&Furniture> {
        match self.location_of(o) {
            Location::On(s) | Location::Inside(s) => self.furniture_by_name(s.as_str()),
            Location::In(d) => self
                .drawer(&d)
                .and_then(|d| self.furniture_by_name(d.cabinet.as_str())),
            _ => None,
        }
    }

    /// Puts `o` on top of the furniture `site` (in it, for a container), at the middle of its
    /// top (an object already
    /// there is not checked for). False when there is no such object or furniture.
    pub fn put_on_top(&mut self, o: &ObjectId, site: &str) -> bool {
        let Some(top) = self.furniture_by_name(site).map(|f| {
            let b = f.support();
            [
                (b.min[0] + b.max[0]) / 2.0,
                (b.min[1] + b.max[1]) / 2.0,
                b.min[2],
            ]
        }) else {
            return false;
        };
        if self.robot.holding.as_ref() == Some(o) {
            return false;
        }
        match self.object_mut(o) {
            Some(obj) => {
                obj.position = top;
                true
            }
            None => false,
        }
    }

    /// Stages the robot standing at `site` (its stand pose there), for evaluations and tests.
    pub fn stage_robot_at(&mut self, site: &str) -> Result<(), String> {
        let id = SiteId::new(site);
        let pose = self
            .stand_pose(&id)
            .ok_or_else(|| format!("no place \"{site}\" in the scene"))?;
        self.robot.at = id;
        self.robot.base = pose;
        Ok(())
    }

    /// Stages the robot holding `o` (taken from wherever it was).
    pub fn stage_holding(&mut self, o: &str) -> Result<(), String> {
        let id = ObjectId::new(o);
        if self.object(&id).is_none() {
            return Err(format!("no object \"{o}\" in the scene"));
        }
        self.robot.holding = Some(id);
        Ok(())
    }

    /// Takes `o` out of the scene.
    pub fn stage_without(&mut self, o: &str) -> Result<(), String> {
        let id = ObjectId::new(o);
        let before = self.objects.len();
        self.objects.retain(|x| x.id != id);
        if self.objects.len() == before {
            return Err(format!("no object \"{o}\" in the scene"));
        }
        self.kinds.retain(|k| k.id != id);
        if self.robot.holding.as_ref() == Some(&id) {
            self.robot.holding = None;
        }
        Ok(())
    }

    /// Adds `name`, an object like `like` (its size and categories), on top of the furniture
    /// `site`, at the first free spot of a 5 cm grid over the top (not touching another object).
    pub fn stage_copy(&mut self, name: &str, like: &str, site: &str) -> Result<(), String> {
        let id = ObjectId::new(name);
        if self.object(&id).is_some() || self.is_site(name) {
            return Err(format!("\"{name}\" is already a name in the scene"));
        }
        let model = self
            .object(&ObjectId::new(like))
            .ok_or_else(|| format!("no object \"{like}\" in the scene"))?
            .clone();
        let top = self
            .furniture_by_name(site)
            .ok_or_else(|| format!("no furniture \"{site}\" in the scene"))?
            .aabb();
        let half = [model.size_m[0] / 2.0, model.size_m[1] / 2.0];
        let free = |x: f64, y: f64| {
            self.objects.iter().all(|o| {
                (o.position[0] - x).abs() >= (o.size_m[0] / 2.0 + half[0] + 0.01)
                    || (o.position[1] - y).abs() >= (o.size_m[1] / 2.0 + half[1] + 0.01)
            })
        };
        let centre = [
            (top.min[0] + top.max[0]) / 2.0,
            (top.min[1] + top.max[1]) / 2.0,
        ];
        // Spots nearest the middle first.
        let mut spots = Vec::new();
        for i in -20i32..=20 {
            for j in -20i32..=20 {
                let (x, y) = (centre[0] + 0.05 * i as f64, centre[1] + 0.05 * j as f64);
                if x - half[0] >= top.min[0]
                    && x + half[0] <= top.max[0]
                    && y - half[1] >= top.min[1]
                    && y + half[1] <= top.max[1]
                {
                    spots.push(((i * i + j * j), x, y));
                }
            }
        }
        spots.sort_by_key(|s| s.0);
        let (_, x, y) = spots
            .into_iter()
            .find(|&(_, x, y)| free(x, y))
            .ok_or_else(|| format!("no free spot for the {name} on the {site}"))?;
        let copy = Object {
            id,
            position: [x, y, top.max[2]],
            ..model
        };
        self.kinds.push(copy.kind());
        self.objects.push(copy);
        Ok(())
    }

    pub fn room(&self, name: &str) -> Option<&Room> {
        self.rooms.iter().find(|r| r.name == name)
    }

    /// The room a site lies in (where the robot stands at it), if any.
    pub fn room_of_site(&self, site: &SiteId) -> Option<&Room> {
        let p = self.stand_pose(site)?;
        self.room_of([p.x_m, p.y_m])
    }

    /// Where "go to ROOM" takes the robot: of the sites standing in the room, the one nearest
    /// its middle (the first in site order when as near). `None` when no site stands in it.
    pub fn room_site(&self, room: &str) -> Option<SiteId> {
        let r = self.room(room)?;
        let mid = [(r.min[0] + r.max[0]) / 2.0, (r.min[1] + r.max[1]) / 2.0];
        let mut best: Option<(f64, SiteId)> = None;
        for s in self.sites() {
            let Some(p) = self.stand_pose(&s) else {
                continue;
            };
            if self.room_of([p.x_m, p.y_m]).map(|x| x.name.as_str()) != Some(room) {
                continue;
            }
            let d = (p.x_m - mid[0]).hypot(p.y_m - mid[1]);
            if best.as_ref().is_none_or(|(b, _)| d < *b) {
                best = Some((d, s));
            }
        }
        best.map(|(_, s)| s)
    }

    /// The room a point lies in, if any.
    pub fn room_of(&self, xy: [f64; 2]) -> Option<&Room> {
        self.rooms.iter().find(|r| {
            xy[0] >= r.min[0] && xy[0] <= r.max[0] && xy[1] >= r.min[1] && xy[1] <= r.max[1]
        })
    }

    /// The symbolic state: every derived fact, for diffs, validation and prompts.
    pub fn symbolic(&self) -> Symbolic {
        Symbolic {
            robot_at: self.robot.at.clone(),
            holding: self.robot.holding.clone(),
            locations: self
                .objects
                .iter()
                .map(|o| (o.id.clone(), self.location_of(o)))
                .collect(),
            drawers_open: self
                .drawers
                .iter()
                .map(|d| (d.id.clone(), d.is_open()))
                .collect(),
        }
    }

    /// Every category of any object, sorted and unique.
    pub fn categories(&self) -> Vec<String> {
        let mut all: Vec<String> = self
            .objects
            .iter()
            .flat_map(|o| o.categories.iter().cloned())
            .collect();
        all.sort();
        all.dedup();
        all
    }

    pub fn is_site(&self, name: &str) -> bool {
        self.furniture_by_name(name).is_some() || self.place(&SiteId::new(name)).is_some()
    }
}

/// The symbolic state of the world: what the planner and the user reason about.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Symbolic {
    pub robot_at: SiteId,
    pub holding: Option<ObjectId>,
    pub locations: BTreeMap<ObjectId, Location>,
    pub drawers_open: BTreeMap<DrawerId, bool>,
}

/// One thing that changed between two symbolic states.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    Object {
        id: ObjectId,
        from: Location,
        to: Location,
    },
    Drawer {
        id: DrawerId,
        open: bool,
    },
    Robot {
        from: SiteId,
        to: SiteId,
    },
}

impl fmt::Display for Change {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Object { id, from, to } => write!(f, "{id}: {from} → {to}"),
            Self::Drawer { id, open } => write!(
                f,
                "{id}: {}",
                if *open {
                    "closed → open"
                } else {
                    "open → closed"
                }
            ),
            Self::Robot { from, to } => write!(f, "robot: {from} → {to}"),
        }
    }
}

impl Symbolic {
    /// What changed from `self` to `after`, objects first.
    pub fn diff(&self, after: &Symbolic) -> Vec<Change> {
        let mut out = Vec::new();
        for (id, from) in &self.locations {
            if let Some(to) = after.locations.get(id)
                && to != from
            {
                out.push(Change::Object {
                    id: id.clone(),
                    from: from.clone(),
                    to: to.clone(),
                });
            }
        }
        for (id, open) in &self.drawers_open {
            if let Some(now) = after.drawers_open.get(id)
                && now != open
            {
                out.push(Change::Drawer {
                    id: id.clone(),
                    open: *now,
                });
            }
        }
        if self.robot_at != after.robot_at {
            out.push(Change::Robot {
                from: self.robot_at.clone(),
                to: after.robot_at.clone(),
            });
        }
        out
    }
}

/// Names must be usable in the plan language: lower case words, no punctuation it uses.
fn bad_name(name: &str) -> Option<&'static str> {
    if name.is_empty() {
        Some("is empty")
    } else if name != name.trim() || name.contains("  ") {
        Some("has stray spaces")
    } else if !name
        .chars()
        .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == ' ' || c == '-')
    {
        Some("may only use lower-case letters, digits, spaces and '-'")
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HOME: &str = include_str!("../../../datasets/scenes/home.toml");

    fn home() -> World {
        World::from_toml(HOME, Path::new("home.toml"), 0.215).unwrap()
    }

    #[test]
    fn obstacles_are_furniture_objects_and_open_drawers() {
        let mut w = home();
        let closed = w.obstacles();
        // A container is a floor and four walls, the rest one box each.
        let containers = w.furniture.iter().filter(|f| f.container).count();
        assert_eq!(containers, 1, "the home's trash can");
        assert_eq!(
            closed.len(),
            w.furniture.len() + 4 * containers + w.objects.len()
        );
        let can = w.furniture.iter().find(|f| f.container).unwrap();
        let inside = can.support();
        for (_, b) in closed.iter().filter(|(n, _)| n == can.id.as_str()) {
            assert!(
                !(0..3).all(|i| b.min[i] < inside.max[i] && inside.min[i] < b.max[i]),
                "a wall or the floor reaches into the can: {b:?}"
            );
        }
        // An open drawer adds a floor and three walls outside its cabinet, open at the top.
        let d = w.drawers[0].clone();
        w.drawer_mut(&d.id).unwrap().opening_m = d.travel_m;
        let open = w.obstacles();
        assert_eq!(open.len(), closed.len() + 4);
        let cabinet = w.furniture_by_name(d.cabinet.as_str()).unwrap().aabb();
        let inner = w.drawer_box(w.drawer(&d.id).unwrap());
        let top = inner.max[2];
        for (name, b) in &open[closed.len() - w.objects.len()..][..4] {
            assert!(name.starts_with("drawer "), "{name}");
            assert!(b.max[2] <= top + 1e-12, "{name}: nothing covers the drawer");
            assert!(
                !(0..2).all(|i| b.min[i] >= cabinet.min[i] && b.max[i] <= cabinet.max[i]),
                "{name} is inside the cabinet"
            );
        }
        // A held object is not an obstacle.
        w.robot.holding = Some(w.objects[0].id.clone());
        assert_eq!(w.obstacles().len(), open.len() - 1);
    }

    #[test]
    fn home_scene_has_what_the_issue_asks_for() {
        let w = home();
        assert!(w.objects.len() >= 15, "{} objects", w.objects.len());
        let surfaces: std::collections::BTreeSet<_> = w
            .objects
            .iter()
            .filter_map(|o| w.furniture_holding(o))
            .map(|f| f.id.clone())
            .collect();
        assert!(surfaces.len() >= 4, "{surfaces:?}");
        assert!(
            w.place(&SiteId::new("user")).is_some() && w.place(&SiteId::new("start")).is_some()
        );
        let drawer = &w.drawers[0];
        assert!(!drawer.is_open());
        assert!(
            w.objects
                .iter()
                .any(|o| w.location_of(o) == Location::In(drawer.id.clone()))
        );
        assert_eq!(w.rooms.len(), 2);
    }

    #[test]
    fn a_room_is_reached_at_the_site_nearest_its_middle() {
        let w = home();
        let user = SiteId::new("user");
        assert_eq!(w.room_of_site(&user).unwrap().name, "living room");
        let kitchen = w
            .room_site("kitchen")
            .expect("a site stands in the kitchen");
        assert_eq!(w.room_of_site(&kitchen).unwrap().name, "kitchen");
        let r = w.room("kitchen").unwrap();
        let mid = [(r.min[0] + r.max[0]) / 2.0, (r.min[1] + r.max[1]) / 2.0];
        let d = |s: &SiteId| {
            let p = w.stand_pose(s).unwrap();
            (p.x_m - mid[0]).hypot(p.y_m - mid[1])
        };
        for s in w.sites() {
            if w.room_of_site(&s).is_some_and(|x| x.name == "kitchen") {
                assert!(d(&kitchen) <= d(&s), "{s} is nearer the kitchen's middle");
            }
        }
        assert_eq!(w.room_site("attic"), None);
    }

    #[test]
    fn symbolic_state_is_derived_from_positions() {
        let mut w = home();
        let apple = ObjectId::new("apple");
        assert_eq!(
            w.location_of(w.object(&apple).unwrap()),
            Location::On(SiteId::new("kitchen table"))
        );
        let user = w.place(&SiteId::new("user")).unwrap().clone();
        let h = w.handover_point(&user);
        w.object_mut(&apple).unwrap().position = h;
        assert_eq!(
            w.location_of(w.object(&apple).unwrap()),
            Location::At(SiteId::new("user"))
        );
    }

    #[test]
    fn objects_in_a_drawer_move_with_it() {
        let mut w = home();
        let chocolate = ObjectId::new("chocolate bar");
        let before = w.object(&chocolate).unwrap().position;
        let d = w.drawers[0].id.clone();
        w.drawer_mut(&d).unwrap().opening_m = 0.35;
        // Without moving the object it is no longer inside the (moved) drawer.
        assert_ne!(
            w.location_of(w.object(&chocolate).unwrap()),
            Location::In(d.clone())
        );
        w.object_mut(&chocolate).unwrap().position = [before[0], before[1] + 0.35, before[2]];
        assert_eq!(
            w.location_of(w.object(&chocolate).unwrap()),
            Location::In(d)
        );
    }

    fn error_of(text: &str) -> String {
        World::from_toml(text, Path::new("bad.toml"), 0.2)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn every_number_is_checked_at_load() {
        let base = "name = \"t\"\n[robot]\nstart = \"user\"\n[[places]]\nname = \"user\"\nxy = [0.0, 0.0]\n";
        let cabinet = |drawer: &str| {
            format!(
                "[[furniture]]\nname = \"cabinet\"\ncenter = [2.0, 2.0]\nsize = [0.8, 0.5, 0.8]\nfacing = \"+y\"\n[[furniture.drawers]]\nname = \"drawer\"\n{drawer}"
            )
        };
        let drawer = |floor: &str, travel: &str| {
            format!(
                "floor_m = {floor}\nwidth_m = 0.6\ndepth_m = 0.4\nheight_m = 0.15\ntravel_m = {travel}\n"
            )
        };
        for (extra, expected) in [
            (
                cabinet(&drawer("0.6", "nan")),
                "drawer \"drawer\": width_m, depth_m, height_m, travel_m [0.6, 0.4, 0.15, NaN] is not a finite number in scene bad.toml:13",
            ),
            (
                cabinet(&drawer("-0.2", "0.3")),
                "drawer \"drawer\": floor_m -0.2 is below the floor in scene bad.toml:13",
            ),
            (
                cabinet(&drawer("0.6", "0.5")),
                "travel_m 0.5 is more than its depth 0.4",
            ),
            (
                cabinet("floor_m = 0.1\nwidth_m = 0.9\ndepth_m = 0.4\nheight_m = 0.15\ntravel_m = 0.3\n"),
                "0.9 m wide and 0.4 m deep does not fit in its cabinet (0.8 m along its front, 0.5 m deep)",
            ),
            (
                "[[rooms]]\nname = \"hall\"\nmin = [0.0, 0.0]\nmax = [1e9, 5.0]\n".into(),
                "room \"hall\": max [1000000000.0, 5.0] is more than 1000 m from the origin in scene bad.toml:8",
            ),
            (
                "[[rooms]]\nname = \"hall\"\nmin = [0.0, 0.0]\nmax = [900.0, 5.0]\n".into(),
                "the scene spans 900 m × 5 m; drives are planned on a 5 cm grid, so a scene may span at most 100 m each way",
            ),
            (
                "[[rooms]]\nname = \"hall\"\nmin = [3.0, 0.0]\nmax = [1.0, 5.0]\n".into(),
                "must be below max",
            ),
            (
                "[[furniture]]\nname = \"t\"\ncenter = [inf, 1.0]\nsize = [1.0, 1.0, 1.0]\nfacing = \"+x\"\n".into(),
                "furniture \"t\": center [inf, 1.0] is not a finite number in scene bad.toml:8",
            ),
            (
                "[[places]]\nname = \"dock\"\nxy = [nan, 1.0]\n".into(),
                "place \"dock\": xy [NaN, 1.0] is not a finite number in scene bad.toml:8",
            ),
            (
                "[[places]]\nname = \"dock\"\nxy = [1.0, 1.0]\nyaw_deg = inf\n".into(),
                "place \"dock\": yaw_deg [inf] is not a finite number",
            ),
            (
                "[[furniture]]\nname = \"a\"\ncenter = [2.0, 2.0]\nsize = [1.0, 1.0, 1.0]\nfacing = \"+x\"\n[[furniture]]\nname = \"b\"\ncenter = [2.5, 2.5]\nsize = [1.0, 1.0, 1.0]\nfacing = \"+x\"\n".into(),
                "furniture \"b\" overlaps \"a\" in scene bad.toml:13",
            ),
            (
                "[[furniture]]\nname = \"a\"\ncenter = [0.2, 0.0]\nsize = [1.0, 1.0, 1.0]\nfacing = \"+x\"\n".into(),
                "furniture \"a\" stands on the place \"user\" ([0.0, 0.0]) in scene bad.toml:8",
            ),
            (
                "[[furniture]]\nname = \"a\"\ncenter = [2.0, 2.0]\nsize = [1.0, 1.0, 1.0]\nfacing = \"+x\"\n[[objects]]\nname = \"apple\"\non = \"a\"\nat = [0.0, 0.0]\nsize = [0.1, 1e6, 0.1]\n".into(),
                "object \"apple\": size [0.1, 1000000.0, 0.1] is more than 3 m",
            ),
        ] {
            let msg = error_of(&format!("{base}{extra}"));
            assert!(msg.contains(expected), "got: {msg}\nexpected: {expected}");
        }
    }

    /// Every number of the home replaced by NaN, infinities, huge, negative or zero values: each
    /// variant loads with all its numbers sane or is refused with a message naming the file;
    /// none panics.
    #[test]
    fn mutated_numbers_never_panic_and_never_load_insane() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenes/home.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let number = regex_lite_numbers(&text);
        assert!(number.len() > 100, "{}", number.len());
        let mut refused = 0;
        let mut loaded = 0;
        for &(start, end) in &number {
            for value in ["nan", "inf", "-inf", "1e9", "-1e9", "-1.0", "0.0", "1e-300"] {
                let mutated = format!("{}{value}{}", &text[..start], &text[end..]);
                let result = std::panic::catch_unwind(|| World::from_toml(&mutated, &path, 0.25));
                match result.expect("loading panicked") {
                    Err(e) => {
                        assert!(e.to_string().contains("home.toml"), "{e}");
                        refused += 1;
                    }
                    Ok(w) => {
                        loaded += 1;
                        let finite = |v: &[f64]| {
                            v.iter()
                                .all(|x| x.is_finite() && x.abs() <= MAX_COORDINATE_M)
                        };
                        for f in &w.furniture {
                            assert!(
                                finite(&f.center_xy) && finite(&f.size_m),
                                "{value} at {start}: {f:?}"
                            );
                        }
                        for d in &w.drawers {
                            assert!(
                                finite(&[d.floor_m, d.travel_m, d.width_m, d.depth_m, d.height_m]),
                                "{value} at {start}: {d:?}"
                            );
                        }
                        for o in &w.objects {
                            assert!(
                                finite(&o.position) && finite(&o.size_m),
                                "{value} at {start}: {o:?}"
                            );
                        }
                        for p in &w.places {
                            assert!(finite(&[p.pose.x_m, p.pose.y_m]), "{value} at {start}");
                            assert!(
                                p.pose.yaw_rad.abs() <= std::f64::consts::TAU,
                                "{value} at {start}"
                            );
                        }
                    }
                }
            }
        }
        assert!(
            refused > 0 && loaded > 0,
            "{refused} refused, {loaded} loaded"
        );
    }

    /// Byte ranges of the numbers in a TOML text (outside strings and comments).
    fn regex_lite_numbers(text: &str) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        let mut offset = 0;
        for line in text.split_inclusive('\n') {
            let code = line.split('#').next().unwrap_or("");
            if let Some(eq) = code.find('=')
                && !code[eq..].contains('"')
            {
                let b = code.as_bytes();
                let mut i = eq + 1;
                while i < b.len() {
                    if b[i].is_ascii_digit()
                        || (b[i] == b'-' && i + 1 < b.len() && b[i + 1].is_ascii_digit())
                    {
                        let s = i;
                        i += 1;
                        while i < b.len()
                            && (b[i].is_ascii_digit()
                                || b[i] == b'.'
                                || b[i] == b'e'
                                || b[i] == b'-')
                        {
                            i += 1;
                        }
                        out.push((offset + s, offset + i));
                    } else {
                        i += 1;
                    }
                }
            }
            offset += line.len();
        }
        out
    }

    #[test]
    fn malformed_scenes_name_file_and_line() {
        let base = "name = \"t\"\n[robot]\nstart = \"user\"\n[[places]]\nname = \"user\"\nxy = [0.0, 0.0]\n";
        for (extra, expected) in [
            (
                "[[objects]]\nname = \"apple\"\non = \"table\"\nsize = [0.1, 0.1, 0.1]\n",
                "unknown furniture \"table\" in scene bad.toml:9",
            ),
            (
                "[[furniture]]\nname = \"t\"\ncenter = [1.0, 1.0]\nsize = [1.0, 1.0, 1.0]\nfacing = \"up\"\n",
                "facing \"up\" is not one of +x, -x, +y, -y in scene bad.toml:11",
            ),
            (
                "[[places]]\nname = \"user\"\nxy = [1.0, 1.0]\n",
                "place \"user\" has the same name as a place in scene bad.toml:8",
            ),
            (
                "[[rooms]]\nname = \"user\"\nmin = [0.0, 0.0]\nmax = [1.0, 1.0]\n",
                "place \"user\" has the same name as a room in scene bad.toml:5",
            ),
            (
                "[[places]]\nname = \"Big Room\"\nxy = [1.0, 1.0]\n",
                "may only use lower-case letters",
            ),
            ("colour = \"red\"\n", "unknown field `colour`"),
            (
                "[[objects]]\nname = \"apple\"\nsize = [0.1, 0.1, 0.1]\n",
                "needs exactly one of `on` or `in` in scene bad.toml:8",
            ),
        ] {
            let msg = error_of(&format!("{base}{extra}"));
            assert!(msg.contains(expected), "got: {msg}\nexpected: {expected}");
        }
        // Containers: things go in them, never on; one without room inside is refused.
        let bin = "[[furniture]]\nname = \"bin\"\ncenter = [2.0, 2.0]\nsize = [0.4, 0.4, 0.5]\nfacing = \"+x\"\ncontainer = true\n";
        let table = "[[furniture]]\nname = \"table\"\ncenter = [4.0, 4.0]\nsize = [1.0, 1.0, 0.7]\nfacing = \"+x\"\n";
        for (extra, expected) in [
            (
                format!(
                    "{bin}[[objects]]\nname = \"apple\"\non = \"bin\"\nsize = [0.1, 0.1, 0.1]\n"
                ),
                "bin is a container: put object \"apple\" `in` it in scene bad.toml:15",
            ),
            (
                format!(
                    "{table}[[objects]]\nname = \"apple\"\nin = \"table\"\nsize = [0.1, 0.1, 0.1]\n"
                ),
                "table is not a container (`container = true`): put object \"apple\" `on` it in scene bad.toml:14",
            ),
            (
                format!("{bin}[[objects]]\nname = \"rug\"\nin = \"bin\"\nsize = [0.6, 0.1, 0.1]\n"),
                "object \"rug\" at [0.0, 0.0] does not fit in bin in scene bad.toml:14",
            ),
            (
                format!(
                    "{bin}[[objects]]\nname = \"apple\"\nin = \"box\"\nsize = [0.1, 0.1, 0.1]\n"
                ),
                "unknown drawer or container \"box\" in scene bad.toml:15",
            ),
            (
                bin.replace("[0.4, 0.4, 0.5]", "[0.05, 0.4, 0.5]"),
                "furniture \"bin\": size [0.05, 0.4, 0.5] is too small for a container",
            ),
        ] {
            let msg = error_of(&format!("{base}{extra}"));
            assert!(msg.contains(expected), "got: {msg}\nexpected: {expected}");
        }
        assert!(
            error_of("name = \"t\"\n[robot]\nstart = \"nowhere\"\n").contains(
                "robot start \"nowhere\" is not a place or furniture in scene bad.toml:3"
            )
        );
        assert!(error_of("name = [").contains("bad.toml:1"));
    }

    #[test]
    fn things_in_a_container_are_in_it_up_to_its_rim() {
        let mut w = home();
        let apple = ObjectId::new("apple");
        assert!(w.put_on_top(&apple, "trash can"));
        let can = w.furniture_by_name("trash can").unwrap().clone();
        let inside = Location::Inside(can.id.clone());
        let at = |w: &World| w.location_of(w.object(&apple).unwrap());
        assert_eq!(at(&w), inside);
        assert_eq!(inside.to_string(), "in the trash can");
        // On top of something else in the can, still in it; above the rim, not.
        w.object_mut(&apple).unwrap().position[2] = 0.3;
        assert_eq!(at(&w), inside);
        w.object_mut(&apple).unwrap().position[2] = can.top_m() + 0.01;
        assert_eq!(at(&w), Location::Floor);
        // The can's walls are not where things stand: its rim is not a surface.
        w.object_mut(&apple).unwrap().position = [
            can.center_xy[0] + can.size_m[0] / 2.0 - 0.005,
            can.center_xy[1],
            can.top_m(),
        ];
        assert_eq!(at(&w), Location::Floor);
    }

    #[test]
    fn diff_reports_moves_and_drawers() {
        let w = home();
        let mut after = w.clone();
        after.object_mut(&ObjectId::new("apple")).unwrap().position[2] += 1.0;
        after.drawers[0].opening_m = 0.35;
        for name in ["chocolate bar", "peanuts"] {
            after.object_mut(&ObjectId::new(name)).unwrap().position[1] += 0.35;
        }
        let changes: Vec<String> = w
            .symbolic()
            .diff(&after.symbolic())
            .iter()
            .map(|c| c.to_string())
            .collect();
        assert_eq!(
            changes,
            [
                "apple: kitchen table → on the floor",
                "drawer: closed → open"
            ]
        );
    }
}
