//! The simulator's control channel: what a simulation over ROS 2 adds to the robot's standard
//! interfaces so that a dialogue script can stage its scene and inject its faults in another
//! process, and judge its goals on that process's true world. Two `std_msgs/msg/String` topics
//! carrying JSON, in the robot's namespace:
//! - `inteliplan_sim/stage` (chat → simulator): a `StageRequest` — a world to make true, camera
//!   and gripper faults, "stand and hold what the world says", a camera frame, a close look;
//! - `inteliplan_sim/truth` (simulator → chat): a `TruthReport` after every request and, once a
//!   request has come, after every goal ends — the true world, the faults as they are now (a slip
//!   is used up by the grasp it fails), the goals that have ended.
//!
//! A real robot has no such channel: `Ros2Link::connect` never asks for it, and a link made by
//! `Ros2Link::connect_simulation` refuses a robot that does not answer on it.

use serde::{Deserialize, Serialize};

use ros2_client::action::GoalId;

use super::msgs::Time;
use crate::adapters::bridge::GripperFaults;
use crate::adapters::vision::{Detection, Faults};
use crate::domain::world::{ObjectId, World};

/// The topic requests go out on (relative: in the robot's namespace).
pub const STAGE_TOPIC: &str = "inteliplan_sim/stage";
/// The topic the simulator reports on.
pub const TRUTH_TOPIC: &str = "inteliplan_sim/truth";

/// What the chat asks of the simulator; each part it leaves out stays as it is.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageRequest {
    /// Numbers the request: the report that answers it carries it.
    pub seq: u64,
    /// The world to make true.
    pub world: Option<World>,
    pub camera: Option<Faults>,
    pub gripper: Option<GripperFaults>,
    /// After staging: the robot stands where the world says and holds what it says.
    pub restage: bool,
    /// A close look for one object (`RobotLink::look_closely`), answered in the report.
    pub look_closely: Option<ObjectId>,
    /// A camera frame of these objects, published on the detections topic after the report
    /// (once a request has come, the camera takes a frame only when asked: one per look, as in
    /// process, so that a script sees the same noise either way).
    pub look: Option<Vec<ObjectId>>,
    /// The camera's noise drawn from this seed again, from the start.
    pub seed: Option<u64>,
}

impl StageRequest {
    /// Whether it asks for nothing (a report only).
    pub fn is_empty(&self) -> bool {
        self.world.is_none()
            && self.camera.is_none()
            && self.gripper.is_none()
            && !self.restage
            && self.look_closely.is_none()
            && self.look.is_none()
            && self.seed.is_none()
    }
}

/// What the simulator says is true.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TruthReport {
    /// The robot it simulates (`robot.toml`'s name).
    pub robot: String,
    /// The last request applied (0: none yet).
    pub seq: u64,
    /// The goals that have ended, newest last (the last 32, as the action servers keep them).
    pub ended: Vec<GoalId>,
    pub world: World,
    pub camera: Faults,
    pub gripper: GripperFaults,
    /// The close look the request asked for.
    pub closely: Option<Detection>,
    /// The frame asked for (`look`) is stamped at or after this.
    pub frame_after: Time,
    /// The frame asked for was lost (a lighting fault): none follows.
    pub frame_lost: bool,
}
