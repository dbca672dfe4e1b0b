//! The ROS 2 messages the bridge sends and receives, field for field as their `.msg` / `.action`
//! definitions (ROS 2 Jazzy) lay them out, so that the CDR encoding (serde through RustDDS) is
//! the one every ROS 2 node reads: `sensor_msgs/JointState`, `tf2_msgs/TFMessage`,
//! `vision_msgs/Detection3DArray`, `trajectory_msgs/JointTrajectory`, and the goals, results and
//! feedback of `control_msgs/action/FollowJointTrajectory`, `control_msgs/action/GripperCommand`
//! and `nav2_msgs/action/NavigateToPose`, and `std_msgs/String` (the simulator's control channel, `control`).
//! Field order is the wire format: never reorder.

use ros2_client::Message;
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// The system clock now.
    pub fn now() -> Time {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Time {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        }
    }
}

/// `builtin_interfaces/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Duration {
    pub sec: i32,
    pub nanosec: u32,
}

impl Duration {
    pub fn from_secs_f64(s: f64) -> Duration {
        let s = s.max(0.0);
        Duration {
            sec: s.floor() as i32,
            nanosec: ((s - s.floor()) * 1e9) as u32,
        }
    }

    pub fn as_secs_f64(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    pub fn now(frame_id: &str) -> Header {
        Header {
            stamp: Time::now(),
            frame_id: frame_id.to_string(),
        }
    }
}

/// `std_msgs/String`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct StdString {
    pub data: String,
}
impl Message for StdString {}

/// `geometry_msgs/Vector3` (also `Point`: the same fields).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Point`.
pub type Point = Vector3;

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion::yaw(0.0)
    }
}

impl Quaternion {
    /// A turn about z.
    pub fn yaw(yaw: f64) -> Quaternion {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: (yaw / 2.0).sin(),
            w: (yaw / 2.0).cos(),
        }
    }

    /// The turn about z (the rest of the rotation ignored).
    pub fn to_yaw(&self) -> f64 {
        (2.0 * (self.w * self.z + self.x * self.y))
            .atan2(1.0 - 2.0 * (self.y * self.y + self.z * self.z))
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    #[serde(with = "fixed_36")]
    pub covariance: [f64; 36],
}

/// An IDL `double[36]`: 36 numbers with no length in front (serde's derives stop at 32).
mod fixed_36 {
    use serde::de::{Error, SeqAccess, Visitor};
    use serde::ser::SerializeTuple;
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f64; 36], s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for x in v {
            t.serialize_element(x)?;
        }
        t.end()
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 36], D::Error> {
        struct Numbers;
        impl<'de> Visitor<'de> for Numbers {
            type Value = [f64; 36];
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 numbers")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<[f64; 36], A::Error> {
                let mut out = [0.0; 36];
                for (i, x) in out.iter_mut().enumerate() {
                    *x = seq
                        .next_element()?
                        .ok_or_else(|| A::Error::invalid_length(i, &self))?;
                }
                Ok(out)
            }
        }
        d.deserialize_tuple(36, Numbers)
    }
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `tf2_msgs/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}
impl Message for TfMessage {}

/// `sensor_msgs/JointState`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    pub header: Header,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}
impl Message for JointState {}

/// `vision_msgs/ObjectHypothesis`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ObjectHypothesis {
    pub class_id: String,
    pub score: f64,
}

/// `vision_msgs/ObjectHypothesisWithPose`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectHypothesisWithPose {
    pub hypothesis: ObjectHypothesis,
    pub pose: PoseWithCovariance,
}

/// `vision_msgs/BoundingBox3D`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BoundingBox3D {
    pub center: Pose,
    pub size: Vector3,
}

/// `vision_msgs/Detection3D`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection3D {
    pub header: Header,
    pub results: Vec<ObjectHypothesisWithPose>,
    pub bbox: BoundingBox3D,
    pub id: String,
}

/// `vision_msgs/Detection3DArray`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Detection3DArray {
    pub header: Header,
    pub detections: Vec<Detection3D>,
}
impl Message for Detection3DArray {}

/// `trajectory_msgs/JointTrajectoryPoint`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTrajectoryPoint {
    pub positions: Vec<f64>,
    pub velocities: Vec<f64>,
    pub accelerations: Vec<f64>,
    pub effort: Vec<f64>,
    pub time_from_start: Duration,
}

/// `trajectory_msgs/JointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTrajectory {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub points: Vec<JointTrajectoryPoint>,
}

/// `trajectory_msgs/MultiDOFJointTrajectoryPoint`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MultiDofJointTrajectoryPoint {
    pub transforms: Vec<Transform>,
    pub velocities: Vec<Twist>,
    pub accelerations: Vec<Twist>,
    pub time_from_start: Duration,
}

/// `trajectory_msgs/MultiDOFJointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MultiDofJointTrajectory {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub points: Vec<MultiDofJointTrajectoryPoint>,
}

/// `control_msgs/JointTolerance`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTolerance {
    pub name: String,
    pub position: f64,
    pub velocity: f64,
    pub acceleration: f64,
}

/// `control_msgs/JointComponentTolerance`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointComponentTolerance {
    pub joint_name: String,
    pub component: u16,
    pub position: f64,
    pub velocity: f64,
    pub acceleration: f64,
}

/// The goal of `control_msgs/action/FollowJointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryGoal {
    pub trajectory: JointTrajectory,
    pub multi_dof_trajectory: MultiDofJointTrajectory,
    pub path_tolerance: Vec<JointTolerance>,
    pub component_path_tolerance: Vec<JointComponentTolerance>,
    pub goal_tolerance: Vec<JointTolerance>,
    pub component_goal_tolerance: Vec<JointComponentTolerance>,
    pub goal_time_tolerance: Duration,
}
impl Message for FollowJointTrajectoryGoal {}

/// The result of `control_msgs/action/FollowJointTrajectory` (`error_code` 0 is success).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryResult {
    pub error_code: i32,
    pub error_string: String,
}
impl Message for FollowJointTrajectoryResult {}

impl FollowJointTrajectoryResult {
    pub const SUCCESSFUL: i32 = 0;
    pub const INVALID_GOAL: i32 = -1;
    pub const INVALID_JOINTS: i32 = -2;
    pub const PATH_TOLERANCE_VIOLATED: i32 = -4;
}

/// The feedback of `control_msgs/action/FollowJointTrajectory`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FollowJointTrajectoryFeedback {
    pub header: Header,
    pub joint_names: Vec<String>,
    pub desired: JointTrajectoryPoint,
    pub actual: JointTrajectoryPoint,
    pub error: JointTrajectoryPoint,
    pub multi_dof_joint_names: Vec<String>,
    pub multi_dof_desired: MultiDofJointTrajectoryPoint,
    pub multi_dof_actual: MultiDofJointTrajectoryPoint,
    pub multi_dof_error: MultiDofJointTrajectoryPoint,
}
impl Message for FollowJointTrajectoryFeedback {}

/// `control_msgs/GripperCommand`: the finger gap to go to (metres) and the most force to use.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GripperCommand {
    pub position: f64,
    pub max_effort: f64,
}

/// The goal of `control_msgs/action/GripperCommand`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GripperCommandGoal {
    pub command: GripperCommand,
}
impl Message for GripperCommandGoal {}

/// The result (and, the same fields, the feedback) of `control_msgs/action/GripperCommand`:
/// `stalled` when the fingers stopped before the gap asked for (they hold something).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct GripperCommandResult {
    pub position: f64,
    pub effort: f64,
    pub stalled: bool,
    pub reached_goal: bool,
}
impl Message for GripperCommandResult {}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

impl PoseStamped {
    /// A planar pose (x, y, yaw) in `frame_id`, stamped now.
    pub fn planar(frame_id: &str, p: [f64; 3]) -> PoseStamped {
        PoseStamped {
            header: Header::now(frame_id),
            pose: Pose {
                position: Point {
                    x: p[0],
                    y: p[1],
                    z: 0.0,
                },
                orientation: Quaternion::yaw(p[2]),
            },
        }
    }

    /// Its x, y and yaw.
    pub fn to_planar(&self) -> [f64; 3] {
        let p = self.pose.position;
        [p.x, p.y, self.pose.orientation.to_yaw()]
    }
}

/// The goal of `nav2_msgs/action/NavigateToPose`: where to go, and the behaviour tree to go
/// there with (empty: the navigator's default).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseGoal {
    pub pose: PoseStamped,
    pub behavior_tree: String,
}
impl Message for NavigateToPoseGoal {}

/// The result of `nav2_msgs/action/NavigateToPose` (Jazzy: an error code and message).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseResult {
    pub error_code: u16,
    pub error_msg: String,
}
impl Message for NavigateToPoseResult {}

impl NavigateToPoseResult {
    pub const NONE: u16 = 0;
    pub const UNKNOWN: u16 = 9000;
    pub const FAILED_TO_LOAD_BEHAVIOR_TREE: u16 = 9001;
    pub const TF_ERROR: u16 = 9002;
    pub const TIMEOUT: u16 = 9003;
}

/// The feedback of `nav2_msgs/action/NavigateToPose`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct NavigateToPoseFeedback {
    pub current_pose: PoseStamped,
    pub navigation_time: Duration,
    pub estimated_time_remaining: Duration,
    pub number_of_recoveries: i16,
    pub distance_remaining: f32,
}
impl Message for NavigateToPoseFeedback {}

/// A message as it goes on the wire: the CDR encapsulation header (little-endian CDR), then the
/// CDR bytes as RustDDS writes them (what an MCAP channel with `cdr` encoding holds).
pub fn to_cdr<T: Serialize>(m: &T) -> Vec<u8> {
    let mut out = vec![0x00, 0x01, 0x00, 0x00];
    if let Ok(body) =
        ros2_client::dds::rustdds::serialization::to_vec::<T, byteorder::LittleEndian>(m)
    {
        out.extend(body);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CDR (little-endian, the encapsulation header left out) as RustDDS writes it.
    fn cdr<T: Serialize>(m: &T) -> Vec<u8> {
        to_cdr(m)[4..].to_vec()
    }

    #[test]
    fn joint_state_is_laid_out_as_cdr_says() {
        let m = JointState {
            header: Header {
                stamp: Time { sec: 7, nanosec: 9 },
                frame_id: "a".into(),
            },
            name: vec!["j".into()],
            position: vec![1.5],
            velocity: vec![],
            effort: vec![],
        };
        let mut want = Vec::new();
        want.extend(7i32.to_le_bytes());
        want.extend(9u32.to_le_bytes());
        want.extend(2u32.to_le_bytes()); // "a" and its NUL
        want.extend(b"a\0");
        want.extend([0, 0]); // to a 4-byte boundary
        want.extend(1u32.to_le_bytes());
        want.extend(2u32.to_le_bytes());
        want.extend(b"j\0");
        want.extend([0, 0]);
        want.extend(1u32.to_le_bytes()); // one position, then to an 8-byte boundary
        want.extend(1.5f64.to_le_bytes());
        want.extend(0u32.to_le_bytes());
        want.extend(0u32.to_le_bytes());
        assert_eq!(cdr(&m), want);
    }

    #[test]
    fn a_fixed_array_has_no_length_and_messages_round_trip() {
        let p = PoseWithCovariance {
            pose: Pose::default(),
            covariance: [0.5; 36],
        };
        // 7 doubles of pose, 36 of covariance, nothing else.
        assert_eq!(cdr(&p).len(), (7 + 36) * 8);
        let goal = FollowJointTrajectoryGoal {
            trajectory: JointTrajectory {
                header: Header::now("map"),
                joint_names: vec!["a".into(), "b".into()],
                points: vec![JointTrajectoryPoint {
                    positions: vec![0.1, 0.2],
                    time_from_start: Duration::from_secs_f64(1.25),
                    ..Default::default()
                }],
            },
            ..Default::default()
        };
        let bytes = cdr(&goal);
        let back: FollowJointTrajectoryGoal =
            ros2_client::dds::rustdds::serialization::from_bytes::<_, byteorder::LittleEndian>(
                &bytes,
            )
            .expect("deserialises")
            .0;
        assert_eq!(back, goal);
        assert!((Quaternion::yaw(0.7).to_yaw() - 0.7).abs() < 1e-12);
    }

    #[test]
    fn a_navigation_result_and_feedback_are_laid_out_as_cdr_says() {
        let r = NavigateToPoseResult {
            error_code: NavigateToPoseResult::TIMEOUT,
            error_msg: "late".into(),
        };
        let mut want = Vec::new();
        want.extend(9003u16.to_le_bytes());
        want.extend([0, 0]); // the string's length at a 4-byte boundary
        want.extend(5u32.to_le_bytes());
        want.extend(b"late\0");
        assert_eq!(cdr(&r), want);
        let f = NavigateToPoseFeedback {
            current_pose: PoseStamped::planar("map", [1.0, 2.0, 0.5]),
            distance_remaining: 1.5,
            number_of_recoveries: 2,
            ..Default::default()
        };
        let bytes = cdr(&f);
        // After the pose and the two durations: the int16, 2 bytes of padding, the float32.
        let n = bytes.len();
        assert_eq!(bytes[n - 8..n - 6], 2i16.to_le_bytes());
        assert_eq!(bytes[n - 4..], 1.5f32.to_le_bytes());
        let back: NavigateToPoseFeedback = ros2_client::dds::rustdds::serialization::from_bytes::<
            _,
            byteorder::LittleEndian,
        >(&bytes)
        .expect("deserialises")
        .0;
        assert_eq!(back, f);
        let p = back.current_pose.to_planar();
        assert!((p[0] - 1.0).abs() < 1e-12 && (p[2] - 0.5).abs() < 1e-12);
    }
}
