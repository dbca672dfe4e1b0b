//! Robot model: `robots/<name>/robot.toml` plus the URDF it names, loaded with urdf-rs into a
//! kinematic tree on nalgebra, and forward kinematics over it.
//!
//! Owns joint ordering (active joints, in URDF order), mimic joints and link frames. Pure and
//! deterministic; must not know about scenes, skills or the LLM.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Deserialize;

/// Errors loading a robot; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{message} in robot config {path}")]
    Config { message: String, path: PathBuf },
    #[error("malformed URDF {path}: {message}")]
    Urdf { message: String, path: PathBuf },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraModel {
    pub pan_joint: String,
    pub horizontal_fov_deg: f64,
    pub vertical_fov_deg: f64,
    pub range_m: f64,
}

/// `robot.toml`: what the planner needs to know beyond the URDF.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotConfig {
    pub name: String,
    pub urdf: String,
    pub base_joints: [String; 3],
    pub arm_joints: Vec<String>,
    pub end_effector: String,
    pub camera: String,
    pub base_radius_m: f64,
    pub camera_model: CameraModel,
    #[serde(default)]
    pub nominal: BTreeMap<String, f64>,
    /// Link pairs never checked against each other for self-collision (parts that slide on each
    /// other by design, or that only meet because primitives are coarser than the real links).
    #[serde(default)]
    pub allowed_collisions: Vec<[String; 2]>,
    /// How the robot is reached over ROS 2 (`chat --bridge ros2`, `sim --ros2`).
    #[serde(default)]
    pub ros2: Ros2Interfaces,
}

/// `[ros2]` in `robot.toml`: the topic and action names a ROS 2 robot serves (relative names
/// are resolved in the namespace given with `--namespace`), the frames, the names its
/// controllers give our joints, and the limits the bridge times trajectories with.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Ros2Interfaces {
    /// `sensor_msgs/msg/JointState` in.
    pub joint_states: String,
    /// `tf2_msgs/msg/TFMessage` in: the base's pose, `map_frame` to `base_frame`.
    pub tf: String,
    /// `vision_msgs/msg/Detection3DArray` in, the class id of each hypothesis an object's name.
    pub detections: String,
    /// The `control_msgs/action/FollowJointTrajectory` controllers a motion goes out to, each
    /// with the joints it drives: one goal to each controller whose joints the motion moves, all
    /// timed alike.
    pub controllers: Vec<TrajectoryController>,
    /// How the base moves: as three joints of a trajectory controller (a holonomic base), or
    /// through `nav2_msgs/action/NavigateToPose` on `navigate_to_pose`.
    pub base: BaseMotion,
    pub navigate_to_pose: String,
    /// `control_msgs/action/GripperCommand` out.
    pub gripper_command: String,
    pub map_frame: String,
    pub base_frame: String,
    /// Our joint names (`base_joints`, `arm_joints`) as the robot's controllers call them;
    /// a joint not listed keeps its name.
    pub joint_names: BTreeMap<String, String>,
    /// The finger gap that opens the gripper, metres, and the force it closes with, newtons.
    pub gripper_open_m: f64,
    pub gripper_effort_n: f64,
    /// The speeds a trajectory is timed with (the slowest joint sets each segment's time).
    pub max_speed_m_s: f64,
    pub max_speed_rad_s: f64,
    /// How long a goal may run past its trajectory's end, and how long the robot has to accept
    /// a goal or send a camera frame, seconds.
    pub timeout_s: f64,
    /// The request/reply mapping of the robot's DDS: `enhanced` (Fast DDS, ROS 2's default),
    /// `cyclone` or `basic`.
    pub service_mapping: String,
}

/// One `FollowJointTrajectory` controller of `[[ros2.controllers]]`.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryController {
    /// The action's name.
    pub action: String,
    /// The joints it drives, by our names (`base_joints`, `arm_joints`); none: every joint no
    /// other controller lists.
    #[serde(default)]
    pub joints: Vec<String>,
}

/// `ros2.base`: how base motions go out.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum BaseMotion {
    /// The base's x, y and yaw are joints of a trajectory controller.
    Trajectory,
    /// Each base motion is a `NavigateToPose` goal to where it ends (the navigation stack
    /// drives its own path there); the arm moves while the base stands.
    Navigate,
}

impl Ros2Interfaces {
    /// Each controller's joints among `layout` (our joint names, base first), as indices into
    /// it; why not when a controller names a joint the robot has not, two name one joint, or a
    /// joint is driven by none (the base's with `base = "navigate"` by none but the navigation).
    pub fn controller_columns(&self, layout: &[String]) -> Result<Vec<Vec<usize>>, String> {
        let navigated = |i: usize| self.base == BaseMotion::Navigate && i < 3;
        let mut owner: Vec<Option<usize>> = vec![None; layout.len()];
        let mut rest = None;
        for (k, c) in self.controllers.iter().enumerate() {
            if c.action.trim().is_empty() {
                return Err(format!("ros2.controllers[{k}] has no action name"));
            }
            if c.joints.is_empty() {
                if rest.replace(k).is_some() {
                    return Err(
                        "two ros2.controllers list no joints (only one may take the rest)".into(),
                    );
                }
                continue;
            }
            for j in &c.joints {
                let i = layout.iter().position(|n| n == j).ok_or_else(|| {
                    format!(
                        "ros2.controllers[{k}] ({}) names joint \"{j}\", which is not one of \
                         base_joints or arm_joints",
                        c.action
                    )
                })?;
                if navigated(i) {
                    return Err(format!(
                        "ros2.controllers[{k}] ({}) names base joint \"{j}\", but base = \
                         \"navigate\" moves the base through {}",
                        c.action, self.navigate_to_pose
                    ));
                }
                if owner[i].replace(k).is_some() {
                    return Err(format!("joint \"{j}\" is in two ros2.controllers"));
                }
            }
        }
        let mut columns = vec![Vec::new(); self.controllers.len()];
        for (i, o) in owner.iter().enumerate() {
            match (*o, rest) {
                (None, _) if navigated(i) => {}
                (Some(k), _) | (None, Some(k)) => columns[k].push(i),
                (None, None) => {
                    return Err(format!(
                        "joint \"{}\" is in none of ros2.controllers",
                        layout[i]
                    ));
                }
            }
        }
        if let Some((k, _)) = columns.iter().enumerate().find(|(_, c)| c.is_empty()) {
            return Err(format!(
                "ros2.controllers[{k}] ({}) drives no joint",
                self.controllers[k].action
            ));
        }
        Ok(columns)
    }
}

impl Default for Ros2Interfaces {
    fn default() -> Self {
        Ros2Interfaces {
            joint_states: "joint_states".into(),
            tf: "/tf".into(),
            detections: "detections".into(),
            controllers: vec![TrajectoryController {
                action: "whole_body_controller/follow_joint_trajectory".into(),
                joints: Vec::new(),
            }],
            base: BaseMotion::Trajectory,
            navigate_to_pose: "navigate_to_pose".into(),
            gripper_command: "gripper_controller/gripper_cmd".into(),
            map_frame: "map".into(),
            base_frame: "base_link".into(),
            joint_names: BTreeMap::new(),
            gripper_open_m: 0.1,
            gripper_effort_n: 50.0,
            max_speed_m_s: 0.3,
            max_speed_rad_s: 1.0,
            timeout_s: 3.0,
            service_mapping: "enhanced".into(),
        }
    }
}

/// Largest offset in a robot description (joint and collision origins), metres.
const MAX_ROBOT_M: f64 = 10.0;

/// The farthest a prismatic joint may reach either way (a virtual base joint spans the scene:
/// at most 100 m, as scenes are).
const MAX_PRISMATIC_M: f64 = 100.0;

/// The farthest a revolute joint may turn either way: two turns.
const MAX_REVOLUTE_RAD: f64 = 4.0 * std::f64::consts::PI;

/// The numbers of `robot.toml`: finite, and positive where they are sizes.
fn check_config(c: &RobotConfig) -> Result<(), String> {
    if !(c.base_radius_m.is_finite() && c.base_radius_m > 0.0 && c.base_radius_m <= 2.0) {
        return Err(format!(
            "base_radius_m {} must be a positive number of metres (at most 2)",
            c.base_radius_m
        ));
    }
    let m = &c.camera_model;
    for (field, v, max) in [
        (
            "camera_model.horizontal_fov_deg",
            m.horizontal_fov_deg,
            360.0,
        ),
        ("camera_model.vertical_fov_deg", m.vertical_fov_deg, 180.0),
        ("camera_model.range_m", m.range_m, 100.0),
        ("ros2.gripper_open_m", c.ros2.gripper_open_m, 1.0),
        ("ros2.gripper_effort_n", c.ros2.gripper_effort_n, 10_000.0),
        ("ros2.max_speed_m_s", c.ros2.max_speed_m_s, 10.0),
        ("ros2.max_speed_rad_s", c.ros2.max_speed_rad_s, 20.0),
        ("ros2.timeout_s", c.ros2.timeout_s, 3600.0),
    ] {
        if !(v.is_finite() && v > 0.0 && v <= max) {
            return Err(format!("{field} {v} must be positive and at most {max}"));
        }
    }
    let mut layout: Vec<String> = c.base_joints.to_vec();
    layout.extend(c.arm_joints.iter().cloned());
    c.ros2.controller_columns(&layout)?;
    if !["enhanced", "cyclone", "basic"].contains(&c.ros2.service_mapping.as_str()) {
        return Err(format!(
            "ros2.service_mapping \"{}\" must be enhanced, cyclone or basic",
            c.ros2.service_mapping
        ));
    }
    if let Some((name, v)) = c.nominal.iter().find(|(_, v)| !v.is_finite()) {
        return Err(format!(
            "nominal pose: joint \"{name}\" at {v} is not a finite number"
        ));
    }
    Ok(())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    Fixed,
    Revolute,
    Continuous,
    Prismatic,
}

#[derive(Debug, Clone)]
pub struct Joint {
    pub name: String,
    pub kind: JointKind,
    pub parent_link: usize,
    pub child_link: usize,
    pub origin: Isometry3<f64>,
    pub axis: Unit<Vector3<f64>>,
    pub lower: f64,
    pub upper: f64,
    /// Index into the active joint vector, for joints that move and are not mimics.
    pub active: Option<usize>,
    /// (active index, multiplier, offset) for mimic joints.
    pub mimic: Option<(usize, f64, f64)>,
}

impl Joint {
    /// Where the joint's value comes from: (active index, multiplier, offset) — itself for an
    /// active joint (1, 0), its source for a mimic; `None` for a joint with no value.
    pub fn source(&self) -> Option<(usize, f64, f64)> {
        match (self.active, self.mimic) {
            (Some(a), _) => Some((a, 1.0, 0.0)),
            (None, m) => m,
        }
    }

    /// The joint's own motion at `value` (radians or metres), applied after its origin.
    pub fn motion(&self, value: f64) -> Isometry3<f64> {
        match self.kind {
            JointKind::Fixed => Isometry3::identity(),
            JointKind::Revolute | JointKind::Continuous => Isometry3::from_parts(
                Translation3::identity(),
                UnitQuaternion::from_axis_angle(&self.axis, value),
            ),
            JointKind::Prismatic => Isometry3::from_parts(
                Translation3::from(self.axis.into_inner() * value),
                UnitQuaternion::identity(),
            ),
        }
    }
}

/// A collision primitive of a link, in the link's frame (cylinders and capsules along local z,
/// `length` between the end caps' centres for capsules, overall for cylinders).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Geometry {
    Sphere { radius: f64 },
    Capsule { radius: f64, length: f64 },
    Cylinder { radius: f64, length: f64 },
    Box { size: [f64; 3] },
}

impl Geometry {
    /// The segment-swept sphere collision takes the shape as — (half length along local z,
    /// radius): a sphere has half length 0, a cylinder becomes the capsule inside it; `None` for
    /// a box.
    pub fn swept(&self) -> Option<(f64, f64)> {
        match *self {
            Geometry::Sphere { radius } => Some((0.0, radius)),
            Geometry::Capsule { radius, length } => Some((length / 2.0, radius)),
            Geometry::Cylinder { radius, length } => {
                Some(((length / 2.0 - radius).max(0.0), radius))
            }
            Geometry::Box { .. } => None,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct LinkShape {
    pub link: usize,
    pub origin: Isometry3<f64>,
    pub geometry: Geometry,
}

/// A loaded robot: its config and its kinematic tree.
#[derive(Debug, Clone)]
pub struct Robot {
    pub config: RobotConfig,
    pub dir: PathBuf,
    pub links: Vec<String>,
    /// Joints in topological order (parents before children).
    pub joints: Vec<Joint>,
    /// Names of the active joints, the order of every configuration vector `q`.
    pub active_names: Vec<String>,
    pub active_limits: Vec<(f64, f64)>,
    /// Collision primitives of every link.
    pub shapes: Vec<LinkShape>,
}

/// A robot named by a person, loaded from the folder `find_dir` finds.
pub fn load_named(root: &Path, name: &str) -> Result<Robot, String> {
    let dir = find_dir(root, name)?;
    Robot::load(&dir).map_err(|e| e.to_string())
}

/// The folder of a robot named by a person (`--robot`, a script's `robot:`): a folder holding
/// `robot.toml`, else `robots/NAME` under `root`; what to say when neither has one.
pub fn find_dir(root: &Path, name: &str) -> Result<PathBuf, String> {
    let given = PathBuf::from(name);
    let dir = if given.join("robot.toml").is_file() {
        given
    } else {
        root.join("robots").join(name)
    };
    if dir.join("robot.toml").is_file() {
        Ok(dir)
    } else {
        Err(format!(
            "unknown robot \"{name}\": no robot.toml in {}",
            dir.display()
        ))
    }
}

impl Robot {
    /// Loads `robots/<name>/robot.toml` (or any folder holding one).
    pub fn load(dir: &Path) -> Result<Robot, RobotError> {
        let config_path = dir.join("robot.toml");
        let text = std::fs::read_to_string(&config_path).map_err(|source| RobotError::Read {
            path: config_path.clone(),
            source,
        })?;
        let config: RobotConfig = toml::from_str(&text).map_err(|e| RobotError::Config {
            message: match e.span() {
                Some(s) => format!(
                    "{} at line {}",
                    e.message(),
                    crate::common::text::line_of(&text, s.start)
                ),
                None => e.message().to_string(),
            },
            path: config_path.clone(),
        })?;
        // A robot the assistant drives needs an arm (kinematic fixtures built with `from_parts`
        // may be base-only).
        if config.arm_joints.is_empty() {
            return Err(RobotError::Config {
                message: "arm_joints is empty: the planner needs at least one arm joint".into(),
                path: config_path,
            });
        }
        let urdf_path = dir.join(&config.urdf);
        let urdf_text = std::fs::read_to_string(&urdf_path).map_err(|source| RobotError::Read {
            path: urdf_path.clone(),
            source,
        })?;
        Self::from_parts(config, &urdf_text, dir, &urdf_path)
    }

    pub fn from_parts(
        config: RobotConfig,
        urdf_text: &str,
        dir: &Path,
        urdf_path: &Path,
    ) -> Result<Robot, RobotError> {
        let urdf_err = |message: String| RobotError::Urdf {
            message,
            path: urdf_path.to_path_buf(),
        };
        let urdf = urdf_rs::read_from_string(urdf_text).map_err(|e| urdf_err(e.to_string()))?;
        check_config(&config).map_err(|message| RobotError::Config {
            message,
            path: dir.join("robot.toml"),
        })?;
        let mut seen = std::collections::BTreeSet::new();
        for l in &urdf.links {
            if !seen.insert(("link", l.name.as_str())) {
                return Err(urdf_err(format!("link name \"{}\" appears twice", l.name)));
            }
            for c in &l.collision {
                let o = c.origin.xyz.0.iter().chain(&c.origin.rpy.0);
                if !o.clone().all(|v| v.is_finite() && v.abs() <= MAX_ROBOT_M) {
                    return Err(urdf_err(format!(
                        "link \"{}\": a collision origin (xyz {:?}, rpy {:?}) is not finite numbers within {MAX_ROBOT_M} m",
                        l.name, c.origin.xyz.0, c.origin.rpy.0
                    )));
                }
            }
        }
        for j in &urdf.joints {
            if !seen.insert(("joint", j.name.as_str())) {
                return Err(urdf_err(format!("joint name \"{}\" appears twice", j.name)));
            }
            let o = j.origin.xyz.0.iter().chain(&j.origin.rpy.0);
            if !o.clone().all(|v| v.is_finite() && v.abs() <= MAX_ROBOT_M) {
                return Err(urdf_err(format!(
                    "joint \"{}\": origin xyz {:?}, rpy {:?} is not finite numbers within {MAX_ROBOT_M} m",
                    j.name, j.origin.xyz.0, j.origin.rpy.0
                )));
            }
            if !j.axis.xyz.0.iter().all(|v| v.is_finite()) {
                return Err(urdf_err(format!(
                    "joint \"{}\": axis {:?} is not finite numbers",
                    j.name, j.axis.xyz.0
                )));
            }
        }
        let links: Vec<String> = urdf.links.iter().map(|l| l.name.clone()).collect();
        let link_index = |name: &str| links.iter().position(|l| l == name);

        // Topological order from the root link.
        let mut is_child = vec![false; links.len()];
        for j in &urdf.joints {
            let c = link_index(&j.child.link).ok_or_else(|| {
                urdf_err(format!(
                    "joint \"{}\" names unknown child link \"{}\"",
                    j.name, j.child.link
                ))
            })?;
            link_index(&j.parent.link).ok_or_else(|| {
                urdf_err(format!(
                    "joint \"{}\" names unknown parent link \"{}\"",
                    j.name, j.parent.link
                ))
            })?;
            if is_child[c] {
                return Err(urdf_err(format!(
                    "link \"{}\" has two parents",
                    j.child.link
                )));
            }
            is_child[c] = true;
        }
        let roots: Vec<usize> = (0..links.len()).filter(|&i| !is_child[i]).collect();
        if roots.len() != 1 {
            return Err(urdf_err(format!(
                "expected one root link, found {}",
                roots.len()
            )));
        }
        // Topological order (parents before children), keeping file order where possible.
        let mut placed = vec![false; links.len()];
        placed[roots[0]] = true;
        let mut sorted = Vec::new();
        while sorted.len() < urdf.joints.len() {
            let before = sorted.len();
            for k in 0..urdf.joints.len() {
                let j = &urdf.joints[k];
                let (p, c) = (
                    link_index(&j.parent.link).unwrap_or(0),
                    link_index(&j.child.link).unwrap_or(0),
                );
                if placed[p] && !placed[c] {
                    placed[c] = true;
                    sorted.push(k);
                }
            }
            if sorted.len() == before {
                return Err(urdf_err("the joints do not form a tree".into()));
            }
        }

        let mut joints = Vec::new();
        let mut active_names = Vec::new();
        let mut active_limits = Vec::new();
        for &k in &sorted {
            let j = &urdf.joints[k];
            let kind = match j.joint_type {
                urdf_rs::JointType::Fixed => JointKind::Fixed,
                urdf_rs::JointType::Revolute => JointKind::Revolute,
                urdf_rs::JointType::Continuous => JointKind::Continuous,
                urdf_rs::JointType::Prismatic => JointKind::Prismatic,
                ref other => {
                    return Err(urdf_err(format!(
                        "joint \"{}\" has unsupported type {other:?}",
                        j.name
                    )));
                }
            };
            let [x, y, z] = j.origin.xyz.0;
            let [r, p, yw] = j.origin.rpy.0;
            let origin = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(r, p, yw),
            );
            let axis_v = Vector3::from(j.axis.xyz.0);
            if kind != JointKind::Fixed && axis_v.norm() < 1e-9 {
                return Err(urdf_err(format!("joint \"{}\" has a zero axis", j.name)));
            }
            let axis = Unit::new_normalize(if axis_v.norm() < 1e-9 {
                Vector3::x()
            } else {
                axis_v
            });
            let (lower, upper) = match kind {
                JointKind::Continuous => (-std::f64::consts::PI, std::f64::consts::PI),
                _ => (j.limit.lower, j.limit.upper),
            };
            if !(lower.is_finite() && upper.is_finite() && lower <= upper) {
                return Err(urdf_err(format!(
                    "joint \"{}\" has limits lower {lower} > upper {upper} (or not finite)",
                    j.name
                )));
            }
            // Paths are sampled and interpolated across a joint's range: it must be physical.
            let (bound, unit) = match kind {
                JointKind::Prismatic => (MAX_PRISMATIC_M, "m"),
                _ => (MAX_REVOLUTE_RAD, "rad"),
            };
            if lower.abs() > bound || upper.abs() > bound {
                return Err(urdf_err(format!(
                    "joint \"{}\" has limits [{lower}, {upper}]: at most {bound:.2} {unit} either way",
                    j.name
                )));
            }
            let moves = kind != JointKind::Fixed;
            let active = if moves && j.mimic.is_none() {
                active_names.push(j.name.clone());
                active_limits.push((lower, upper));
                Some(active_names.len() - 1)
            } else {
                None
            };
            joints.push(Joint {
                name: j.name.clone(),
                kind,
                parent_link: link_index(&j.parent.link).unwrap_or(0),
                child_link: link_index(&j.child.link).unwrap_or(0),
                origin,
                axis,
                lower,
                upper,
                active,
                mimic: None,
            });
        }
        for (k, j) in sorted.iter().map(|&k| &urdf.joints[k]).enumerate() {
            if let Some(m) = &j.mimic {
                let source = active_names
                    .iter()
                    .position(|n| n == &m.joint)
                    .ok_or_else(|| {
                        urdf_err(format!(
                            "joint \"{}\" mimics unknown joint \"{}\"",
                            j.name, m.joint
                        ))
                    })?;
                joints[k].mimic =
                    Some((source, m.multiplier.unwrap_or(1.0), m.offset.unwrap_or(0.0)));
            }
        }

        let mut shapes = Vec::new();
        for (li, link) in urdf.links.iter().enumerate() {
            for c in &link.collision {
                let positive = |v: f64| v.is_finite() && v > 0.0;
                let geometry = match &c.geometry {
                    urdf_rs::Geometry::Sphere { radius } => Geometry::Sphere { radius: *radius },
                    urdf_rs::Geometry::Capsule { radius, length } => Geometry::Capsule {
                        radius: *radius,
                        length: *length,
                    },
                    urdf_rs::Geometry::Cylinder { radius, length } => Geometry::Cylinder {
                        radius: *radius,
                        length: *length,
                    },
                    urdf_rs::Geometry::Box { size } => Geometry::Box { size: size.0 },
                    other => {
                        return Err(urdf_err(format!(
                            "link \"{}\": collision geometry {other:?} is not supported; use box, cylinder, sphere or capsule",
                            link.name
                        )));
                    }
                };
                let ok = match geometry {
                    Geometry::Sphere { radius } => positive(radius),
                    Geometry::Capsule { radius, length }
                    | Geometry::Cylinder { radius, length } => {
                        positive(radius) && length.is_finite() && length >= 0.0
                    }
                    Geometry::Box { size } => size.iter().all(|&v| positive(v)),
                };
                if !ok {
                    return Err(urdf_err(format!(
                        "link \"{}\": collision geometry {geometry:?} needs positive sizes",
                        link.name
                    )));
                }
                let [x, y, z] = c.origin.xyz.0;
                let [r, p, yw] = c.origin.rpy.0;
                shapes.push(LinkShape {
                    link: li,
                    origin: Isometry3::from_parts(
                        Translation3::new(x, y, z),
                        UnitQuaternion::from_euler_angles(r, p, yw),
                    ),
                    geometry,
                });
            }
        }
        let robot = Robot {
            config,
            dir: dir.to_path_buf(),
            links,
            joints,
            active_names,
            active_limits,
            shapes,
        };
        let cfg_err = |message: String| RobotError::Config {
            message,
            path: dir.join("robot.toml"),
        };
        for name in robot
            .config
            .base_joints
            .iter()
            .chain(&robot.config.arm_joints)
            .chain([&robot.config.camera_model.pan_joint])
        {
            if robot.joint_index(name).is_none() {
                return Err(cfg_err(format!(
                    "joint \"{name}\" is not an active joint of {}",
                    robot.config.urdf
                )));
            }
        }
        for (name, &v) in &robot.config.nominal {
            let Some(i) = robot.joint_index(name) else {
                return Err(cfg_err(format!(
                    "nominal pose names unknown joint \"{name}\""
                )));
            };
            let (lo, hi) = robot.active_limits[i];
            if !(lo..=hi).contains(&v) {
                return Err(cfg_err(format!(
                    "nominal pose: joint \"{name}\" at {v} is outside its limits [{lo}, {hi}]"
                )));
            }
        }
        for link in robot
            .config
            .allowed_collisions
            .iter()
            .flatten()
            .chain([&robot.config.end_effector, &robot.config.camera])
        {
            if robot.link_index(link).is_none() {
                return Err(cfg_err(format!(
                    "link \"{link}\" is not in {}",
                    robot.config.urdf
                )));
            }
        }
        Ok(robot)
    }

    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.active_names.iter().position(|n| n == name)
    }

    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|n| n == name)
    }

    /// The nominal configuration: mid-limits, overridden by `robot.toml`'s `[nominal]`, base at 0.
    pub fn nominal(&self) -> Vec<f64> {
        let mut q: Vec<f64> = self
            .active_limits
            .iter()
            .map(|&(lo, hi)| {
                if lo <= 0.0 && hi >= 0.0 {
                    0.0
                } else {
                    (lo + hi) / 2.0
                }
            })
            .collect();
        for (name, &v) in &self.config.nominal {
            if let Some(i) = self.joint_index(name) {
                q[i] = v;
            }
        }
        q
    }

    /// Poses of every link in the world frame for configuration `q` (active joint order).
    pub fn forward_kinematics(&self, q: &[f64]) -> Vec<Isometry3<f64>> {
        let mut poses = vec![Isometry3::identity(); self.links.len()];
        self.forward_kinematics_into(q, &mut poses);
        poses
    }

    /// `forward_kinematics` into a buffer of one pose per link (no allocation).
    pub fn forward_kinematics_into(&self, q: &[f64], poses: &mut [Isometry3<f64>]) {
        if let Some(first) = self.joints.first() {
            // Joints are in topological order: the first one's parent is the root.
            poses[first.parent_link] = Isometry3::identity();
        }
        for j in &self.joints {
            let value = j.source().map_or(0.0, |(i, mult, off)| {
                q.get(i).copied().unwrap_or(0.0) * mult + off
            });
            poses[j.child_link] = poses[j.parent_link] * j.origin * j.motion(value);
        }
    }

    /// The world pose of one link.
    pub fn link_pose(&self, q: &[f64], link: &str) -> Option<Isometry3<f64>> {
        let i = self.link_index(link)?;
        Some(self.forward_kinematics(q)[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hsr() -> Robot {
        Robot::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("robots/hsr")).unwrap()
    }

    #[test]
    fn hsr_loads_with_base_and_arm_joints() {
        let r = hsr();
        assert_eq!(
            r.active_names,
            [
                "base_x_joint",
                "base_y_joint",
                "base_yaw_joint",
                "head_pan_joint",
                "head_tilt_joint",
                "arm_lift_joint",
                "arm_flex_joint",
                "arm_roll_joint",
                "wrist_flex_joint",
                "wrist_roll_joint"
            ]
            .map(String::from)
        );
        let lift = r.joint_index("arm_lift_joint").unwrap();
        assert_eq!(r.active_limits[lift], (0.0, 0.69));
    }

    /// Reference values worked out by hand from the HSR-B description: with every joint at zero the
    /// palm sits above the arm flex axis by the flex link (0.345), and the wrist-to-palm offset
    /// (0.1405); the flex axis is 0.141 forward, 0.078 left and 0.340 up from the base.
    #[test]
    fn hsr_forward_kinematics_matches_reference() {
        let r = hsr();
        let mut q = vec![0.0; r.active_names.len()];
        let palm = r
            .link_pose(&q, "hand_palm_link")
            .unwrap()
            .translation
            .vector;
        let expected = [0.141 + 0.005 + 0.012, 0.078, 0.340 + 0.345 + 0.1405];
        for i in 0..3 {
            assert!((palm[i] - expected[i]).abs() < 1e-9, "{palm:?}");
        }
        // Lift 0.69 raises the palm by 0.69 and the torso (camera) by half of it.
        let cam0 = r
            .link_pose(&q, "head_rgbd_sensor_link")
            .unwrap()
            .translation
            .vector;
        q[r.joint_index("arm_lift_joint").unwrap()] = 0.69;
        let palm_up = r
            .link_pose(&q, "hand_palm_link")
            .unwrap()
            .translation
            .vector;
        let cam_up = r
            .link_pose(&q, "head_rgbd_sensor_link")
            .unwrap()
            .translation
            .vector;
        assert!((palm_up[2] - palm[2] - 0.69).abs() < 1e-9);
        assert!((cam_up[2] - cam0[2] - 0.345).abs() < 1e-9);
        // Arm flex -90° points the arm forward: the palm moves ahead of the flex axis.
        q[r.joint_index("arm_flex_joint").unwrap()] = -std::f64::consts::FRAC_PI_2;
        let reach = r
            .link_pose(&q, "hand_palm_link")
            .unwrap()
            .translation
            .vector;
        assert!(
            (reach[0] - (0.141 + 0.345 + 0.1405)).abs() < 1e-9,
            "{reach:?}"
        );
        assert!(
            (reach[2] - (0.340 + 0.69 - 0.005 - 0.012)).abs() < 1e-9,
            "{reach:?}"
        );
        // The base moves everything.
        q[0] = 1.0;
        q[2] = std::f64::consts::FRAC_PI_2;
        let moved = r
            .link_pose(&q, "hand_palm_link")
            .unwrap()
            .translation
            .vector;
        assert!(
            (moved[0] - (1.0 - 0.078)).abs() < 1e-9 && (moved[1] - reach[0]).abs() < 1e-9,
            "{moved:?}"
        );
    }

    #[test]
    fn the_controllers_split_the_joints_and_a_bad_split_is_refused() {
        let layout: Vec<String> = ["bx", "by", "byaw", "lift", "flex"]
            .map(String::from)
            .to_vec();
        let c = |action: &str, joints: &[&str]| TrajectoryController {
            action: action.into(),
            joints: joints.iter().map(|j| j.to_string()).collect(),
        };
        let mut f = Ros2Interfaces::default();
        // The default: one controller takes everything.
        assert_eq!(f.controller_columns(&layout), Ok(vec![vec![0, 1, 2, 3, 4]]));
        f.controllers = vec![c("arm", &["flex", "lift"]), c("base", &[])];
        assert_eq!(
            f.controller_columns(&layout),
            Ok(vec![vec![3, 4], vec![0, 1, 2]])
        );
        f.base = BaseMotion::Navigate;
        f.controllers = vec![c("arm", &["lift", "flex"])];
        assert_eq!(f.controller_columns(&layout), Ok(vec![vec![3, 4]]));
        let refused = |controllers: Vec<TrajectoryController>, base: BaseMotion, says: &str| {
            let f = Ros2Interfaces {
                controllers,
                base,
                ..Ros2Interfaces::default()
            };
            let e = f.controller_columns(&layout).unwrap_err();
            assert!(e.contains(says), "{e}");
        };
        use BaseMotion::*;
        refused(vec![c("arm", &["lift"])], Trajectory, "\"bx\" is in none");
        refused(
            vec![c("arm", &["elbow"])],
            Trajectory,
            "names joint \"elbow\"",
        );
        refused(
            vec![c("a", &["lift"]), c("b", &["lift"])],
            Trajectory,
            "in two",
        );
        refused(
            vec![c("a", &[]), c("b", &[])],
            Trajectory,
            "two ros2.controllers",
        );
        refused(
            vec![c("a", &["bx", "lift", "flex"])],
            Navigate,
            "base = \"navigate\"",
        );
        refused(vec![c("", &[])], Trajectory, "no action name");
        refused(
            vec![c("a", &[]), c("b", &[])],
            Navigate,
            "two ros2.controllers",
        );
        refused(
            vec![c("a", &["bx", "by", "byaw", "lift", "flex"]), c("b", &[])],
            Trajectory,
            "drives no joint",
        );
        // The shipped robots load with theirs.
        assert_eq!(hsr().config.ros2.controllers.len(), 2);
    }

    #[test]
    fn malformed_urdf_names_the_file() {
        let r = hsr();
        let bad = [
            (
                "<robot name=\"x\"><link name=\"a\"/><joint name=\"j\" type=\"fixed\"><parent link=\"a\"/><child link=\"b\"/></joint></robot>",
                "unknown child link \"b\"",
            ),
            ("<robot name=\"x\"><link", "malformed URDF"),
            (
                "<robot name=\"x\"><link name=\"a\"/><link name=\"b\"/></robot>",
                "expected one root link, found 2",
            ),
            (
                "<robot name=\"x\"><link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"revolute\"><parent link=\"a\"/><child link=\"b\"/><axis xyz=\"0 0 1\"/><limit lower=\"1\" upper=\"-1\" effort=\"1\" velocity=\"1\"/></joint></robot>",
                "joint \"j\" has limits lower 1 > upper -1",
            ),
            (
                "<robot name=\"x\"><link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"prismatic\"><parent link=\"a\"/><child link=\"b\"/><axis xyz=\"0 0 1\"/><limit lower=\"0\" upper=\"1e9\" effort=\"1\" velocity=\"1\"/></joint></robot>",
                "joint \"j\" has limits [0, 1000000000]: at most 100.00 m either way",
            ),
        ];
        for (text, expected) in bad {
            let e = Robot::from_parts(
                r.config.clone(),
                text,
                Path::new("."),
                Path::new("bad.urdf"),
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains(expected) && e.contains("bad.urdf"), "{e}");
        }
    }

    #[test]
    fn every_number_of_a_robot_is_checked() {
        let r = hsr();
        let urdf = std::fs::read_to_string(r.dir.join(&r.config.urdf)).unwrap();
        let load = |config: RobotConfig, text: &str| {
            Robot::from_parts(config, text, Path::new("robots/x"), Path::new("x.urdf"))
                .map(|_| ())
                .map_err(|e| e.to_string())
        };
        assert_eq!(load(r.config.clone(), &urdf), Ok(()));
        let with = |f: &dyn Fn(&mut RobotConfig)| {
            let mut c = r.config.clone();
            f(&mut c);
            load(c, &urdf).unwrap_err()
        };
        for (e, expected) in [
            (
                with(&|c| c.base_radius_m = f64::NAN),
                "base_radius_m NaN must be a positive number of metres (at most 2) in robot config robots/x/robot.toml",
            ),
            (
                with(&|c| c.base_radius_m = -0.2),
                "base_radius_m -0.2 must be a positive number",
            ),
            (
                with(&|c| c.camera_model.range_m = f64::INFINITY),
                "camera_model.range_m inf must be positive",
            ),
            (
                with(&|c| c.ros2.timeout_s = 0.0),
                "ros2.timeout_s 0 must be positive",
            ),
            (
                with(&|c| c.ros2.service_mapping = "zenoh".into()),
                "ros2.service_mapping \"zenoh\" must be enhanced, cyclone or basic",
            ),
        ] {
            assert!(e.contains(expected), "{e}\nexpected: {expected}");
        }
        // A robot folder without arm joints.
        let dir = tempfile::tempdir().unwrap();
        let toml = std::fs::read_to_string(r.dir.join("robot.toml")).unwrap();
        let start = toml.find("arm_joints").unwrap();
        let end = start + toml[start..].find(']').unwrap() + 1;
        let armless = format!("{}arm_joints = []{}", &toml[..start], &toml[end..]);
        std::fs::write(dir.path().join("robot.toml"), armless).unwrap();
        std::fs::write(dir.path().join(&r.config.urdf), &urdf).unwrap();
        let e = Robot::load(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("arm_joints is empty") && e.contains("robot.toml"),
            "{e}"
        );
        // The first joint origin and axis of the real description, made NaN; a joint named twice.
        let first = urdf.find("<origin xyz=\"").unwrap() + "<origin xyz=\"".len();
        let nan_origin = format!("{}nan{}", &urdf[..first], &urdf[first + 1..]);
        let e = load(r.config.clone(), &nan_origin).unwrap_err();
        assert!(
            e.contains("is not finite numbers") && e.contains("x.urdf"),
            "{e}"
        );
        let axis = urdf.find("<axis xyz=\"").unwrap() + "<axis xyz=\"".len();
        let nan_axis = format!("{}nan{}", &urdf[..axis], &urdf[axis + 1..]);
        let e = load(r.config.clone(), &nan_axis).unwrap_err();
        assert!(e.contains("axis") && e.contains("not finite"), "{e}");
        let name = &r.joints[1].name;
        let twice = urdf.replacen(
            &format!("<joint name=\"{}\"", r.joints[2].name),
            &format!("<joint name=\"{name}\""),
            1,
        );
        let e = load(r.config.clone(), &twice).unwrap_err();
        assert!(
            e.contains(&format!("joint name \"{name}\" appears twice")),
            "{e}"
        );
    }
}
