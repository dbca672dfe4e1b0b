//! The seam between the skills and a robot: what a real robot takes — whole-body trajectories and
//! gripper commands, each a goal that is awaited or cancelled — and what it gives back — joint
//! states, whether the gripper holds something, what the camera sees. The shapes follow ROS 2's
//! `control_msgs` actions (`FollowJointTrajectory`, `GripperCommand`) and topics
//! (`sensor_msgs/JointState`, detections), so a ROS 2 robot plugs in where the simulated home
//! (`adapters::sim::SimRobot`) does. Must not print.

use crate::adapters::bridge::GripperFaults;
use crate::adapters::vision::{Detection, Faults};
use crate::domain::world::{ObjectId, SiteId, World};

/// The configurations of the motion chain a command moves through, in order: base x, y, yaw,
/// then the chain's joints (as `MotionPlanner` plans them).
pub type Motion = Vec<Vec<f64>>;

/// One command for the robot.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Follow the waypoints, the base with the arm (`FollowJointTrajectory` over the whole body,
    /// the base as three virtual joints).
    Follow(Motion),
    /// Close the gripper on whatever is between its fingers (`GripperCommand`, full effort).
    Grip,
    /// Open the gripper.
    Release,
}

/// A command the robot took, to await or cancel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Goal(pub u64);

/// How a command ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Ended {
    Done,
    /// Stopped by `cancel` after this many waypoints.
    Cancelled {
        at: usize,
    },
    /// The robot gave up (a controller fault, a collision it detected): why.
    Aborted(String),
}

/// The robot's state as its joint-state stream reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct JointStates {
    /// Base x, y, yaw and the chain's joints (the layout of a `Motion` waypoint).
    pub positions: Vec<f64>,
    /// Whether the gripper is closed on something (its fingers stopped before they met).
    pub gripping: bool,
}

/// A robot the skills drive: a simulation or a real one.
pub trait RobotLink {
    /// Hands a command to the robot; it runs until `wait` says it ended (or `cancel` stops it).
    fn send(&mut self, command: Command) -> Goal;
    /// Waits for the goal to end.
    fn wait(&mut self, goal: Goal) -> Ended;
    /// Asks the robot to stop the goal; `wait` then says where it stopped.
    fn cancel(&mut self, goal: Goal);
    /// The newest joint states.
    fn joint_states(&self) -> JointStates;
    /// What the camera sees now of `targets`.
    fn detections(&mut self, targets: &[ObjectId]) -> Vec<Detection>;
    /// A close look for one object, where the robot was told it is.
    fn look_closely(&mut self, target: &ObjectId) -> Detection {
        self.detections(std::slice::from_ref(target)).remove(0)
    }
    /// Whether a detection's `seen` location is the robot's own (a simulation knows it); when
    /// not, the bridge places what was seen on the map from the belief (`Bridge::look`).
    fn places_detections(&self) -> bool {
        true
    }
    /// Whether the camera would see a point resting on `on` from where the robot stands in
    /// `world` (the sensor's model: range, field of view, what is in the way); `None` when the
    /// robot cannot tell.
    fn could_see(&self, _world: &World, _p: [f64; 3], _on: &SiteId) -> Option<bool> {
        None
    }
    /// The camera's injected faults, if it is a simulation.
    fn camera_faults_mut(&mut self) -> Option<&mut Faults> {
        None
    }
    /// The gripper's injected faults, if it is a simulation.
    fn gripper_faults_mut(&mut self) -> Option<&mut GripperFaults> {
        None
    }
    /// The world as it is, if this is a simulation (what the eval judges goals on).
    fn truth(&self) -> Option<&World> {
        None
    }
    /// The world as it is, to stage a situation in a simulation (then `restaged`).
    fn truth_mut(&mut self) -> Option<&mut World> {
        None
    }
    /// After staging: the robot stands and holds what the staged world says.
    fn restaged(&mut self) {}
}
