//! A ROS 2 robot behind the robot seam (`adapters::link::RobotLink`), over DDS with `ros2-client`
//! (pure Rust, no ROS install): whole-body trajectories out as
//! `control_msgs/action/FollowJointTrajectory` goals, the gripper as
//! `control_msgs/action/GripperCommand` goals; `sensor_msgs/msg/JointState`, `tf2_msgs/msg/TFMessage`
//! and `vision_msgs/msg/Detection3DArray` (each hypothesis's class id the object's name, the box's
//! centre and size in the map frame or the base frame) in. The names live in the robot's
//! `robot.toml` (`[ros2]`, `motion::robot::Ros2Interfaces`). `sim_node` serves the same interfaces
//! from the simulated home. Must not print: progress goes to the `Progress` callback.

pub mod control;
pub mod msgs;
pub mod schemas;
pub mod sim_node;

use std::cell::RefCell;
use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ros2_client::action::{ActionClient, ActionClientQosPolicies, GoalId, GoalStatusEnum};
use ros2_client::qos::{Durability, History};
use ros2_client::{
    ActionTypeName, Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher,
    QosProfile, RmwRequestId, ServiceMapping, Subscription,
};

use crate::adapters::bridge::GripperFaults;
use crate::adapters::link::{Command, Ended, Goal, JointStates, RobotLink};
use crate::adapters::recording::{WireMessage, WireTap};
use crate::adapters::vision::{Detection, Detector, Faults, SimCamera, Unseen};
use crate::domain::world::{Location, ObjectId, SiteId, World};
use crate::motion::kin::Chain;
use crate::motion::robot::{BaseMotion, Robot, Ros2Interfaces};
use control::{StageRequest, TruthReport};
use msgs::*;

/// Where on the wire: the DDS domain, the namespace relative names are resolved in, and the
/// network interfaces DDS may use (by address; empty: all of them, as ROS 2 does).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    pub domain: u16,
    pub namespace: String,
    pub interfaces: Vec<std::net::IpAddr>,
}

impl Default for Endpoint {
    fn default() -> Self {
        Endpoint {
            domain: 0,
            namespace: "/".into(),
            interfaces: Vec::new(),
        }
    }
}

impl Endpoint {
    /// `domain` on this machine only: discovery and data over the loopback interface.
    pub fn loopback(domain: u16) -> Endpoint {
        Endpoint {
            domain,
            namespace: "/".into(),
            interfaces: vec![std::net::IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)],
        }
    }
}

/// The full name of a topic or action: an absolute name as it is, a relative one under the
/// namespace.
pub fn resolve(namespace: &str, name: &str) -> Result<Name, String> {
    let full = full_name(namespace, name);
    Name::parse(&full).map_err(|e| format!("\"{full}\" is not a ROS 2 name: {e:?}"))
}

/// `resolve`'s name as text (`/ns/name`).
pub fn full_name(namespace: &str, name: &str) -> String {
    let full = if name.starts_with('/') {
        name.to_string()
    } else {
        format!("{}/{name}", namespace.trim_end_matches('/'))
    };
    if full.starts_with('/') {
        full
    } else {
        format!("/{full}")
    }
}

/// A node on `endpoint`, its spinner (discovery of the ROS graph) running on its own thread.
pub fn start_node(endpoint: &Endpoint, name: &str) -> Result<Node, String> {
    let mut participant = ros2_client::dds::rustdds::DomainParticipantBuilder::new(endpoint.domain);
    if !endpoint.interfaces.is_empty() {
        participant = participant.with_only_networks(endpoint.interfaces.iter().copied());
    }
    let joined =
        |e: &dyn std::fmt::Debug| format!("cannot join DDS domain {}: {e:?}", endpoint.domain);
    let participant = participant.build().map_err(|e| joined(&e))?;
    let context = Context::from_domain_participant(participant).map_err(|e| joined(&e))?;
    let ns = if endpoint.namespace.starts_with('/') {
        endpoint.namespace.clone()
    } else {
        format!("/{}", endpoint.namespace)
    };
    let mut node = context
        .new_node(
            NodeName::new(&ns, name).map_err(|e| format!("bad node name: {e:?}"))?,
            NodeOptions::new(),
        )
        .map_err(|e| format!("cannot start a ROS 2 node: {e:?}"))?;
    let spinner = node
        .spinner()
        .map_err(|e| format!("cannot start the node's spinner: {e:?}"))?;
    std::thread::Builder::new()
        .name("ros2-spinner".into())
        .spawn(move || {
            let _ = smol::block_on(spinner.spin());
        })
        .map_err(|e| format!("cannot start the node's spinner: {e}"))?;
    Ok(node)
}

/// The request/reply mapping `robot.toml` names (checked when it loads).
pub fn service_mapping(name: &str) -> ServiceMapping {
    match name {
        "cyclone" => ServiceMapping::Cyclone,
        "basic" => ServiceMapping::Basic,
        _ => ServiceMapping::Enhanced,
    }
}

/// ROS 2's default QoS for topics and services: reliable, volatile, the last 10.
pub fn default_qos() -> QosProfile {
    QosProfile::publisher_default().history(History::KeepLast { depth: 10 })
}

/// An action's status topic keeps the last status for late joiners.
pub fn status_qos() -> QosProfile {
    default_qos()
        .durability(Durability::TransientLocal)
        .history(History::KeepLast { depth: 1 })
}

pub type FollowClient = ActionClient<
    FollowJointTrajectoryGoal,
    FollowJointTrajectoryResult,
    FollowJointTrajectoryFeedback,
>;
pub type GripperClient =
    ActionClient<GripperCommandGoal, GripperCommandResult, GripperCommandResult>;
pub type NavigateClient =
    ActionClient<NavigateToPoseGoal, NavigateToPoseResult, NavigateToPoseFeedback>;

pub fn follow_type() -> ActionTypeName {
    ActionTypeName::new("control_msgs", "FollowJointTrajectory")
}

pub fn gripper_type() -> ActionTypeName {
    ActionTypeName::new("control_msgs", "GripperCommand")
}

pub fn navigate_type() -> ActionTypeName {
    ActionTypeName::new("nav2_msgs", "NavigateToPose")
}

/// One trajectory controller of the robot: its action, the columns of a `Motion` waypoint it
/// drives, and those joints' names on the wire.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerJoints {
    pub action: String,
    pub columns: Vec<usize>,
    pub names: Vec<String>,
}

/// The robot's trajectory controllers (`[[ros2.controllers]]`); why not when they do not split
/// its joints between them.
pub fn controllers(
    robot: &Robot,
    ifaces: &Ros2Interfaces,
) -> Result<Vec<ControllerJoints>, String> {
    let chain = Chain::new(robot, &robot.config.end_effector)
        .expect("a robot's end effector is checked when it loads");
    let ours: Vec<String> = chain
        .vars
        .iter()
        .map(|&v| robot.active_names[v].clone())
        .collect();
    let wire = wire_joint_names(robot, ifaces);
    let columns = ifaces.controller_columns(&ours)?;
    Ok(ifaces
        .controllers
        .iter()
        .zip(columns)
        .map(|(c, columns)| ControllerJoints {
            action: c.action.clone(),
            names: columns.iter().map(|&i| wire[i].clone()).collect(),
            columns,
        })
        .collect())
}

/// Below this a joint (or the base, in metres and radians) has not moved.
const MOVED: f64 = 1e-9;

/// A part of a motion that goes out as goals of its own.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// Waypoints in the `Motion` layout, timed from the first; one goal to each controller whose
    /// joints they move.
    Joints(Vec<Vec<f64>>),
    /// The base to x, y, yaw (`NavigateToPose`).
    Navigate([f64; 3]),
}

/// How `motion`, starting at `from`, goes out: as it is with the base a trajectory controller's;
/// with `navigate`, each run of waypoints that moves the base becomes a navigation goal to where
/// the run ends, and the arm's part of the run moves while the base stands — before the base
/// goes when the arm ends the run nearer `nominal` (it comes in), after it arrives otherwise.
/// Each phase comes with how many of the motion's waypoints are done when it ends.
pub fn phases(
    from: &[f64],
    motion: &[Vec<f64>],
    navigate: bool,
    nominal: &[f64],
) -> Vec<(Phase, usize)> {
    if !navigate {
        return vec![(Phase::Joints(motion.to_vec()), motion.len())];
    }
    let moved = |a: &[f64], b: &[f64]| a.iter().zip(b).any(|(x, y)| (x - y).abs() > MOVED);
    let base_moves = |a: &[f64], b: &[f64]| moved(&a[..3], &b[..3]);
    let mut pts = vec![from.to_vec()];
    pts.extend(motion.iter().cloned());
    let mut out = Vec::new();
    let mut i = 0;
    while i + 1 < pts.len() {
        let base = base_moves(&pts[i], &pts[i + 1]);
        let mut j = i + 1;
        while j + 1 < pts.len() && base_moves(&pts[j], &pts[j + 1]) == base {
            j += 1;
        }
        if !base {
            out.push((Phase::Joints(pts[i..=j].to_vec()), j));
        } else {
            let to = [pts[j][0], pts[j][1], pts[j][2]];
            let arm_moves = (i..j).any(|k| moved(&pts[k][3..], &pts[k + 1][3..]));
            if !arm_moves {
                out.push((Phase::Navigate(to), j));
            } else {
                let off = |q: &[f64]| -> f64 {
                    q[3..]
                        .iter()
                        .zip(&nominal[3..])
                        .map(|(a, b)| (a - b).powi(2))
                        .sum()
                };
                let arm_at = |base: &[f64]| -> Vec<Vec<f64>> {
                    pts[i..=j]
                        .iter()
                        .map(|q| {
                            let mut q = q.clone();
                            q[..3].copy_from_slice(&base[..3]);
                            q
                        })
                        .collect()
                };
                if off(&pts[j]) < off(&pts[i]) {
                    out.push((Phase::Joints(arm_at(&pts[i])), i));
                    out.push((Phase::Navigate(to), j));
                } else {
                    out.push((Phase::Navigate(to), i));
                    out.push((Phase::Joints(arm_at(&pts[j])), j));
                }
            }
        }
        i = j;
    }
    out
}

/// What a step's run reports while it goes: the waypoint reached of how many.
pub type Progress = Box<dyn FnMut(usize, usize)>;

/// The robot's joint names in the layout of a `Motion` waypoint (base x, y, yaw, then the
/// chain's joints), as its controllers call them.
pub fn wire_joint_names(robot: &Robot, ifaces: &Ros2Interfaces) -> Vec<String> {
    let chain = Chain::new(robot, &robot.config.end_effector)
        .expect("a robot's end effector is checked when it loads");
    chain
        .vars
        .iter()
        .map(|&v| {
            let ours = &robot.active_names[v];
            ifaces.joint_names.get(ours).unwrap_or(ours).clone()
        })
        .collect()
}

/// The times from the start of each waypoint of `motion` when the slowest joint moves at the
/// interface's speed limit (`prismatic[i]`: joint i is a length).
pub fn waypoint_times(
    motion: &[Vec<f64>],
    prismatic: &[bool],
    ifaces: &Ros2Interfaces,
) -> Vec<f64> {
    let mut t = 0.0;
    let mut times = Vec::with_capacity(motion.len());
    for (k, q) in motion.iter().enumerate() {
        if k > 0 {
            let prev = &motion[k - 1];
            let seg = q
                .iter()
                .zip(prev)
                .enumerate()
                .map(|(i, (a, b))| {
                    let v = if prismatic.get(i).copied().unwrap_or(false) {
                        ifaces.max_speed_m_s
                    } else {
                        ifaces.max_speed_rad_s
                    };
                    (a - b).abs() / v
                })
                .fold(0.0, f64::max);
            t += seg;
        }
        times.push(t);
    }
    times
}

/// How long the base takes from `from` to `to` (x, y, yaw) at the interface's speeds, seconds.
pub fn travel_time(from: [f64; 3], to: [f64; 3], ifaces: &Ros2Interfaces) -> f64 {
    let d = ((to[0] - from[0]).powi(2) + (to[1] - from[1]).powi(2)).sqrt();
    let turn = crate::common::geometry::wrap_angle(to[2] - from[2]).abs();
    (d / ifaces.max_speed_m_s).max(turn / ifaces.max_speed_rad_s)
}

/// A goal handed to the robot, until its result comes.
enum Running {
    Motion(Moving),
    Gripper {
        id: GoalId,
        result: RmwRequestId,
        closing: bool,
        deadline: Instant,
    },
    /// Refused, or never answered: why.
    Failed(String),
}

/// A motion under way: the goals of its running phase, and the phases after it.
struct Moving {
    parts: Vec<Part>,
    /// The phases to send when the running one has ended, each with the waypoints done at its end.
    next: std::collections::VecDeque<(Phase, usize)>,
    /// The motion's waypoints done before the running phase, and at its end.
    done_before: usize,
    done_after: usize,
    /// The motion's last waypoint: where the joint states end.
    last: Vec<f64>,
    /// The whole motion's waypoints.
    total: usize,
    deadline: Instant,
    /// The goals of the last phase that sent any: the simulator's report after their end is the
    /// world the motion left.
    awaited: Vec<GoalId>,
}

/// One goal of a motion's phase.
struct Part {
    /// Which controller's (an index of `Ros2Link::follow`), or the navigation's.
    on: Option<usize>,
    id: GoalId,
    result: RmwRequestId,
    /// Each waypoint's time from the start, and how many the controller has passed.
    times: Vec<f64>,
    reached: usize,
    ended: Option<Ended>,
}

impl Moving {
    /// The motion's waypoints done: the phases ended, and the running one's share (its slowest
    /// goal's).
    fn reached(&self) -> usize {
        let share = self
            .parts
            .iter()
            .map(|p| {
                if matches!(p.ended, Some(Ended::Done)) {
                    return 1.0;
                }
                p.reached as f64 / p.times.len().max(1) as f64
            })
            .fold(1.0, f64::min);
        self.done_before + ((self.done_after - self.done_before) as f64 * share).floor() as usize
    }
}

/// The least time discovery is given (`Ros2Link::discovery`).
const DISCOVERY: Duration = Duration::from_secs(10);

/// How long a goal waits for its answer before it is sent again.
const RESEND: Duration = Duration::from_secs(1);

/// How often the wait for a result looks at what came in.
const POLL: Duration = Duration::from_micros(200);

/// How near the joint states must come to a trajectory's last waypoint before the motion is
/// taken as ended where it was sent (a controller reports success within its goal tolerance).
const SETTLED: f64 = 0.01;

/// A message an action client sends or takes, as ros2-client wants it.
trait Msg: ros2_client::Message + Clone + 'static {}
impl<T: ros2_client::Message + Clone + 'static> Msg for T {}

/// A goal sent, its answer not yet in.
struct Offered<G> {
    goal: G,
    req: RmwRequestId,
    id: GoalId,
    sent: Instant,
}

/// A trajectory controller as the link drives it.
struct Controller {
    client: FollowClient,
    joints: ControllerJoints,
    wire: ActionWire,
}

/// A ROS 2 robot.
pub struct Ros2Link {
    node: Node,
    follow: Vec<Controller>,
    /// The navigation, with `base = "navigate"`.
    navigate: Option<(NavigateClient, ActionWire)>,
    gripper: GripperClient,
    joint_sub: Subscription<JointState>,
    tf_sub: Subscription<TfMessage>,
    detections_sub: Subscription<Detection3DArray>,
    ifaces: Ros2Interfaces,
    names: Vec<String>,
    prismatic: Vec<bool>,
    /// The robot's nominal pose in the motion layout (which end of a motion tucks the arm).
    nominal: Vec<f64>,
    /// The sensor's model (range, field of view, occlusion) for `could_see`.
    camera: SimCamera,
    state: RefCell<Vec<f64>>,
    gripping: bool,
    /// The newest camera frame and when it came.
    frame: Option<(Instant, Detection3DArray)>,
    /// When the last goal ended: a camera frame from before it shows the world as it was.
    settled: Instant,
    next_goal: u64,
    running: HashMap<u64, Running>,
    cancel: Option<Arc<AtomicBool>>,
    progress: Option<Progress>,
    /// The simulation's true world and faults, when the robot is our simulator
    /// (`connect_simulation`).
    mirror: Option<Mirror>,
    /// Where what goes over the wire is left for the recording, and the full names it goes by.
    tap: Option<WireTap>,
    wire: WireNames,
}

/// The full names of the robot's topics, as a recording keeps them.
struct WireNames {
    joint_states: String,
    tf: String,
    detections: String,
    gripper: ActionWire,
}

/// The full names an action's goals, feedback and results are recorded under.
struct ActionWire {
    goal: String,
    feedback: String,
    result: String,
}

impl ActionWire {
    fn new(ns: &str, action: &str) -> ActionWire {
        let full = full_name(ns, action);
        ActionWire {
            goal: format!("{full}/goal"),
            feedback: format!("{full}/feedback"),
            result: format!("{full}/result"),
        }
    }
}

impl WireNames {
    fn new(ns: &str, ifaces: &Ros2Interfaces) -> WireNames {
        WireNames {
            joint_states: full_name(ns, &ifaces.joint_states),
            tf: full_name(ns, &ifaces.tf),
            detections: full_name(ns, &ifaces.detections),
            gripper: ActionWire::new(ns, &ifaces.gripper_command),
        }
    }
}

/// A simulation's truth as its last report said, with what the chat has changed of it since.
struct Mirror {
    stage: Publisher<StdString>,
    reports: Subscription<StdString>,
    seq: u64,
    world: Option<World>,
    /// The world was handed out to be changed: it goes to the simulator before the next goal.
    world_dirty: bool,
    camera: Faults,
    gripper: GripperFaults,
    /// The faults as the simulator has them.
    sim_camera: Faults,
    sim_gripper: GripperFaults,
    ended: Vec<GoalId>,
    frame_after: Time,
    frame_lost: bool,
    /// The camera's seed, for the next restage.
    seed: Option<u64>,
}

impl Ros2Link {
    /// Joins the robot on `endpoint` and waits (up to the interface's timeout) until its action
    /// servers and its joint states are seen.
    pub fn connect(robot: &Robot, endpoint: &Endpoint) -> Result<Ros2Link, String> {
        let mut link = Self::join(robot, endpoint)?;
        link.wait_for_robot()?;
        Ok(link)
    }

    /// `connect` to our simulator (`inteliplan sim --ros2`), with its control channel
    /// (`control`): the true world to judge goals on, staging and faults, and a camera that
    /// takes a frame for each look, its noise drawn from `seed` from the next restage on — as in
    /// process. A robot that does not answer on that channel, or that is another robot than
    /// `robot`, is refused.
    pub fn connect_simulation(
        robot: &Robot,
        endpoint: &Endpoint,
        seed: u64,
    ) -> Result<Ros2Link, String> {
        let mut link = Self::connect(robot, endpoint)?;
        let ns = endpoint.namespace.clone();
        let err = |what: &str, e: &dyn std::fmt::Debug| format!("cannot create {what}: {e:?}");
        let topic = |link: &mut Ros2Link, name: &str| {
            link.node
                .create_topic(
                    &resolve(&ns, name)?,
                    MessageTypeName::new("std_msgs", "String"),
                    &default_qos(),
                )
                .map_err(|e| err(name, &e))
        };
        let stage_topic = topic(&mut link, control::STAGE_TOPIC)?;
        let truth_topic = topic(&mut link, control::TRUTH_TOPIC)?;
        let stage = link
            .node
            .create_publisher(&stage_topic, None)
            .map_err(|e| err("the stage publisher", &e))?;
        let reports = link
            .node
            .create_subscription(&truth_topic, None)
            .map_err(|e| err("the truth subscription", &e))?;
        let mut mirror = Mirror {
            stage,
            reports,
            seq: 0,
            world: None,
            world_dirty: false,
            camera: Faults::default(),
            gripper: GripperFaults::default(),
            sim_camera: Faults::default(),
            sim_gripper: GripperFaults::default(),
            ended: Vec::new(),
            frame_after: Time::default(),
            frame_lost: false,
            seed: Some(seed),
        };
        let report = mirror
            .request(StageRequest::default(), link.timeout())
            .map_err(|why| {
                format!(
                    "the robot on domain {} is not inteliplan's simulator ({why}): a dialogue \
                     script stages its scene in `inteliplan sim --ros2`",
                    endpoint.domain
                )
            })?;
        if report.robot != robot.config.name {
            return Err(format!(
                "the simulator on domain {} serves {}, not {}: start it with --robot {}",
                endpoint.domain, report.robot, robot.config.name, robot.config.name
            ));
        }
        link.mirror = Some(mirror);
        Ok(link)
    }

    /// Asks the simulator for `request`, with what the chat changed of the simulation since its
    /// last report (the world, the faults; the camera's seed with a restage): its answer, or why
    /// none came. `None` when the robot is not our simulator, or there is nothing to ask.
    fn ask(&mut self, mut request: StageRequest) -> Option<Result<TruthReport, String>> {
        let timeout = self.timeout();
        let m = self.mirror.as_mut()?;
        if m.world_dirty {
            request.world = m.world.clone();
        }
        request.camera = (m.camera != m.sim_camera).then(|| m.camera.clone());
        request.gripper = (m.gripper != m.sim_gripper).then(|| m.gripper.clone());
        if request.restage {
            request.seed = m.seed.take();
        }
        (!request.is_empty()).then(|| m.request(request, timeout))
    }

    /// Hands what the chat changed of the simulation to the simulator before a goal goes out (a
    /// simulator that went away: the goal says so).
    fn sync(&mut self) {
        let _ = self.ask(StageRequest::default());
    }

    /// After `ids` ended: the simulator's report of the world they left.
    fn refresh_after(&mut self, ids: &[GoalId]) {
        let timeout = self.timeout();
        if let Some(m) = self.mirror.as_mut() {
            let until = Instant::now() + timeout;
            loop {
                m.take_reports(u64::MAX);
                if ids.iter().all(|id| m.ended.contains(id)) || Instant::now() >= until {
                    break;
                }
                std::thread::sleep(POLL);
            }
        }
    }

    /// The link on `endpoint` without waiting for anyone to answer (`connect` waits).
    pub fn join(robot: &Robot, endpoint: &Endpoint) -> Result<Ros2Link, String> {
        let ifaces = robot.config.ros2.clone();
        let joints = controllers(robot, &ifaces)?;
        let mut node = start_node(endpoint, "inteliplan")?;
        let ns = endpoint.namespace.as_str();
        let mapping = service_mapping(&ifaces.service_mapping);
        let qos = || ActionClientQosPolicies {
            goal_service: default_qos(),
            result_service: default_qos(),
            cancel_service: default_qos(),
            feedback_subscription: default_qos(),
            status_subscription: status_qos(),
        };
        let err = |what: &str, e: &dyn std::fmt::Debug| format!("cannot create {what}: {e:?}");
        let mut follow = Vec::new();
        for j in joints {
            let client = node
                .create_action_client(mapping, &resolve(ns, &j.action)?, &follow_type(), qos())
                .map_err(|e| err(&format!("the action client of {}", j.action), &e))?;
            follow.push(Controller {
                client,
                wire: ActionWire::new(ns, &j.action),
                joints: j,
            });
        }
        let navigate = match ifaces.base {
            BaseMotion::Trajectory => None,
            BaseMotion::Navigate => Some((
                node.create_action_client(
                    mapping,
                    &resolve(ns, &ifaces.navigate_to_pose)?,
                    &navigate_type(),
                    qos(),
                )
                .map_err(|e| err("the navigation action client", &e))?,
                ActionWire::new(ns, &ifaces.navigate_to_pose),
            )),
        };
        let gripper = node
            .create_action_client(
                mapping,
                &resolve(ns, &ifaces.gripper_command)?,
                &gripper_type(),
                qos(),
            )
            .map_err(|e| err("the gripper action client", &e))?;
        let subscribe = |name: &str, pkg: &str, ty: &str| {
            node.create_topic(
                &resolve(ns, name)?,
                MessageTypeName::new(pkg, ty),
                &default_qos(),
            )
            .map_err(|e| err(name, &e))
        };
        let joint_topic = subscribe(&ifaces.joint_states, "sensor_msgs", "JointState")?;
        let tf_topic = subscribe(&ifaces.tf, "tf2_msgs", "TFMessage")?;
        let det_topic = subscribe(&ifaces.detections, "vision_msgs", "Detection3DArray")?;
        let joint_sub = node
            .create_subscription(&joint_topic, None)
            .map_err(|e| err("the joint state subscription", &e))?;
        let tf_sub = node
            .create_subscription(&tf_topic, None)
            .map_err(|e| err("the TF subscription", &e))?;
        let detections_sub = node
            .create_subscription(&det_topic, None)
            .map_err(|e| err("the detections subscription", &e))?;
        let chain = Chain::new(robot, &robot.config.end_effector)
            .expect("a robot's end effector is checked when it loads");
        let mut nominal = vec![0.0; chain.dof()];
        chain.vars_of(&robot.nominal(), &mut nominal);
        Ok(Ros2Link {
            names: wire_joint_names(robot, &ifaces),
            nominal: nominal.clone(),
            navigate,
            prismatic: chain.prismatic.clone(),
            camera: SimCamera::new(robot, 0),
            state: RefCell::new(nominal),
            gripping: false,
            frame: None,
            settled: Instant::now(),
            next_goal: 0,
            running: HashMap::new(),
            cancel: None,
            progress: None,
            mirror: None,
            tap: None,
            wire: WireNames::new(ns, &ifaces),
            node,
            follow,
            gripper,
            joint_sub,
            tf_sub,
            detections_sub,
            ifaces,
        })
    }

    /// The flag a Ctrl-C sets: the running goal is cancelled when it is.
    pub fn set_cancel_flag(&mut self, cancel: Arc<AtomicBool>) {
        self.cancel = Some(cancel);
    }

    /// Where the messages sent and received go for the session's recording.
    pub fn set_wire_tap(&mut self, tap: WireTap) {
        self.tap = Some(tap);
    }

    /// Leaves `m` in the tap, if there is one.
    fn tapped<T: serde::Serialize>(&self, topic: &str, type_name: &'static str, m: &T) {
        tap(&self.tap, topic, type_name, m);
    }

    /// Where the progress of a trajectory goes as its feedback comes.
    pub fn set_progress(&mut self, progress: Progress) {
        self.progress = Some(progress);
    }

    fn timeout(&self) -> Duration {
        Duration::from_secs_f64(self.ifaces.timeout_s)
    }

    /// How long the robot's action servers and joint states may take to be found (on a busy
    /// machine DDS discovery can take seconds; a goal's answer may not).
    fn discovery(&self) -> Duration {
        self.timeout().max(DISCOVERY)
    }

    /// Until the robot's action servers are matched and a joint state has come.
    fn wait_for_robot(&mut self) -> Result<(), String> {
        let timeout = self.discovery();
        let until = Instant::now() + timeout;
        let node = &self.node;
        let servers = poll_until(until, || {
            self.follow.iter().all(|c| matched(&c.client, node, true))
                && matched(&self.gripper, node, true)
                && self
                    .navigate
                    .as_ref()
                    .is_none_or(|(n, _)| matched(n, node, true))
        });
        let mut states = self.drain_states();
        while !states && Instant::now() < until {
            states = self.drain_states();
            std::thread::sleep(Duration::from_millis(2));
        }
        if states && servers {
            return Ok(());
        }
        let mut missing = Vec::new();
        if !states {
            missing.push(format!("no joint states on {}", self.ifaces.joint_states));
        }
        if !servers {
            let mut actions: Vec<&str> = self
                .follow
                .iter()
                .map(|c| c.joints.action.as_str())
                .collect();
            actions.push(&self.ifaces.gripper_command);
            if self.navigate.is_some() {
                actions.push(&self.ifaces.navigate_to_pose);
            }
            missing.push(format!("no action servers for {}", actions.join(", ")));
        }
        Err(format!(
            "no ROS 2 robot answered within {:.0} s ({}): is it running, on this domain?",
            timeout.as_secs_f64(),
            missing.join("; ")
        ))
    }

    /// Takes every joint state and TF message that came: whether any joint state did.
    fn drain_states(&self) -> bool {
        let mut any = false;
        let mut state = self.state.borrow_mut();
        while let Ok(Some((m, _))) = self.joint_sub.take() {
            any = true;
            self.tapped(&self.wire.joint_states, "sensor_msgs/msg/JointState", &m);
            for (name, p) in m.name.iter().zip(&m.position) {
                if let Some(i) = self.names.iter().position(|n| n == name) {
                    state[i] = *p;
                }
            }
        }
        while let Ok(Some((m, _))) = self.tf_sub.take() {
            self.tapped(&self.wire.tf, "tf2_msgs/msg/TFMessage", &m);
            for t in m.transforms.iter().filter(|t| {
                t.header.frame_id == self.ifaces.map_frame
                    && t.child_frame_id == self.ifaces.base_frame
            }) {
                state[0] = t.transform.translation.x;
                state[1] = t.transform.translation.y;
                state[2] = t.transform.rotation.to_yaw();
            }
        }
        any
    }

    fn drain_frames(&mut self) {
        while let Ok(Some((m, _))) = self.detections_sub.take() {
            self.tapped(
                &self.wire.detections,
                "vision_msgs/msg/Detection3DArray",
                &m,
            );
            self.frame = Some((Instant::now(), m));
        }
    }

    fn cancelled_by_person(&self) -> bool {
        self.cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::SeqCst))
    }

    /// Sends `motion`'s first phase: the motion under way, or why it could not start.
    fn send_motion(&mut self, motion: Vec<Vec<f64>>) -> Running {
        let from = {
            self.drain_states();
            self.state.borrow().clone()
        };
        let navigate = self.navigate.is_some();
        let mut next: std::collections::VecDeque<_> =
            phases(&from, &motion, navigate, &self.nominal).into();
        let mut moving = Moving {
            parts: Vec::new(),
            next: std::collections::VecDeque::new(),
            done_before: 0,
            done_after: 0,
            last: motion.last().cloned().unwrap_or(from),
            total: motion.len(),
            deadline: Instant::now(),
            awaited: Vec::new(),
        };
        match next.pop_front() {
            Some((phase, done)) => {
                if let Err(why) = self.start_phase(&mut moving, phase, done) {
                    return Running::Failed(why);
                }
            }
            None => moving.done_after = motion.len(),
        }
        moving.next = next;
        Running::Motion(moving)
    }

    /// Sends `phase`'s goals (ending with `done` of the motion's waypoints): the running phase of
    /// `moving` then. A goal refused cancels the phase's goals already sent.
    fn start_phase(
        &mut self,
        moving: &mut Moving,
        phase: Phase,
        done: usize,
    ) -> Result<(), String> {
        moving.done_before = moving.done_after;
        moving.done_after = done;
        moving.parts.clear();
        let state = self.state.borrow().clone();
        match phase {
            Phase::Joints(waypoints) => {
                let times = waypoint_times(&waypoints, &self.prismatic, &self.ifaces);
                let total = times.last().copied().unwrap_or(0.0);
                // One header for every controller's goal: they start together.
                let header = Header::now(&self.ifaces.map_frame);
                let mut offered = Vec::new();
                for k in 0..self.follow.len() {
                    let columns = &self.follow[k].joints.columns;
                    let moves = waypoints
                        .iter()
                        .any(|q| columns.iter().any(|&i| (q[i] - state[i]).abs() > MOVED));
                    if !moves {
                        continue;
                    }
                    let goal = FollowJointTrajectoryGoal {
                        trajectory: JointTrajectory {
                            header: header.clone(),
                            joint_names: self.follow[k].joints.names.clone(),
                            points: waypoints
                                .iter()
                                .zip(&times)
                                .map(|(q, t)| JointTrajectoryPoint {
                                    positions: columns.iter().map(|&i| q[i]).collect(),
                                    time_from_start: msgs::Duration::from_secs_f64(*t),
                                    ..Default::default()
                                })
                                .collect(),
                        },
                        ..Default::default()
                    };
                    let c = &self.follow[k];
                    self.tapped(
                        &c.wire.goal,
                        "control_msgs/action/FollowJointTrajectory_Goal",
                        &goal,
                    );
                    let what = format!("the trajectory controller ({})", c.joints.action);
                    match self.offer(&c.client, goal, &what) {
                        Ok(o) => offered.push((k, o)),
                        Err(why) => {
                            self.cancel_parts(moving);
                            return Err(why);
                        }
                    }
                }
                // Every goal is out before the first answer is awaited.
                for (k, o) in offered {
                    let c = &self.follow[k];
                    let what = format!("the trajectory controller ({})", c.joints.action);
                    match self.confirm(&c.client, o, &what) {
                        Ok((id, result)) => moving.parts.push(Part {
                            on: Some(k),
                            id,
                            result,
                            times: times.clone(),
                            reached: 0,
                            ended: None,
                        }),
                        Err(why) => {
                            self.cancel_parts(moving);
                            return Err(why);
                        }
                    }
                }
                moving.deadline = Instant::now() + self.timeout() + Duration::from_secs_f64(total);
            }
            Phase::Navigate(to) => {
                let Some((client, wire)) = &self.navigate else {
                    return Err("this robot's base is not driven by navigation".into());
                };
                let eta = travel_time([state[0], state[1], state[2]], to, &self.ifaces);
                let goal = NavigateToPoseGoal {
                    pose: PoseStamped::planar(&self.ifaces.map_frame, to),
                    behavior_tree: String::new(),
                };
                self.tapped(&wire.goal, "nav2_msgs/action/NavigateToPose_Goal", &goal);
                let what = format!("the navigation ({})", self.ifaces.navigate_to_pose);
                let offered = self.offer(client, goal, &what)?;
                let (id, result) = self.confirm(client, offered, &what)?;
                moving.parts.push(Part {
                    on: None,
                    id,
                    result,
                    times: vec![eta],
                    reached: 0,
                    ended: None,
                });
                moving.deadline = Instant::now() + self.timeout() + Duration::from_secs_f64(eta);
            }
        }
        if !moving.parts.is_empty() {
            moving.awaited = moving.parts.iter().map(|p| p.id).collect();
        }
        Ok(())
    }

    /// Cancels the goals of `moving`'s running phase that have not ended.
    fn cancel_parts(&self, moving: &Moving) {
        for p in moving.parts.iter().filter(|p| p.ended.is_none()) {
            match (p.on, &self.navigate) {
                (Some(k), _) => {
                    let _ = self.follow[k].client.cancel_goal(p.id);
                }
                (None, Some((n, _))) => {
                    let _ = n.cancel_goal(p.id);
                }
                (None, None) => {}
            }
        }
    }

    /// Takes what came for `moving`'s running phase: its goals' feedback and results.
    fn poll_parts(&mut self, moving: &mut Moving) {
        for p in moving.parts.iter_mut().filter(|p| p.ended.is_none()) {
            match p.on {
                Some(k) => {
                    let c = &self.follow[k];
                    while let Ok(Some(fb)) = c.client.receive_feedback(p.id) {
                        tap(
                            &self.tap,
                            &c.wire.feedback,
                            "control_msgs/action/FollowJointTrajectory_Feedback",
                            &fb,
                        );
                        // The waypoints whose times the controller has passed.
                        let t = fb.desired.time_from_start.as_secs_f64();
                        p.reached = p.times.partition_point(|x| *x <= t + 1e-6);
                    }
                    p.ended = match c.client.receive_result(p.result) {
                        Ok(Some((status, r))) => {
                            tap(
                                &self.tap,
                                &c.wire.result,
                                "control_msgs/action/FollowJointTrajectory_Result",
                                &r,
                            );
                            Some(ended_as(
                                status,
                                r.error_code == FollowJointTrajectoryResult::SUCCESSFUL,
                                p.reached,
                                &format!("the trajectory controller ({})", c.joints.action),
                                &r.error_string,
                                r.error_code,
                            ))
                        }
                        Ok(None) => None,
                        Err(e) => Some(Ended::Aborted(format!("an unreadable result: {e:?}"))),
                    };
                }
                None => {
                    let Some((n, wire)) = &self.navigate else {
                        continue;
                    };
                    while let Ok(Some(fb)) = n.receive_feedback(p.id) {
                        tap(
                            &self.tap,
                            &wire.feedback,
                            "nav2_msgs/action/NavigateToPose_Feedback",
                            &fb,
                        );
                    }
                    p.ended = match n.receive_result(p.result) {
                        Ok(Some((status, r))) => {
                            tap(
                                &self.tap,
                                &wire.result,
                                "nav2_msgs/action/NavigateToPose_Result",
                                &r,
                            );
                            let ended = ended_as(
                                status,
                                r.error_code == NavigateToPoseResult::NONE,
                                0,
                                &format!("the navigation ({})", self.ifaces.navigate_to_pose),
                                &r.error_msg,
                                r.error_code,
                            );
                            if ended == Ended::Done {
                                p.reached = 1;
                            }
                            Some(ended)
                        }
                        Ok(None) => None,
                        Err(e) => Some(Ended::Aborted(format!("an unreadable result: {e:?}"))),
                    };
                }
            }
        }
    }

    fn send_gripper(&mut self, closing: bool) -> Running {
        let goal = GripperCommandGoal {
            command: GripperCommand {
                position: if closing {
                    0.0
                } else {
                    self.ifaces.gripper_open_m
                },
                max_effort: self.ifaces.gripper_effort_n,
            },
        };
        self.tapped(
            &self.wire.gripper.goal,
            "control_msgs/action/GripperCommand_Goal",
            &goal,
        );
        let what = format!("the gripper ({})", self.ifaces.gripper_command);
        let offered = self.offer(&self.gripper, goal, &what);
        match offered.and_then(|o| self.confirm(&self.gripper, o, &what)) {
            Ok((id, result)) => Running::Gripper {
                id,
                result,
                closing,
                deadline: Instant::now() + self.timeout(),
            },
            Err(why) => Running::Failed(why),
        }
    }

    /// Sends a goal to `client` (`what`, for the person) once its server is there (a robot that
    /// went away and came back is matched again first); `confirm` waits for its answer.
    fn offer<G, R, F>(
        &self,
        client: &ActionClient<G, R, F>,
        goal: G,
        what: &str,
    ) -> Result<Offered<G>, String>
    where
        G: Msg,
        R: Msg,
        F: Msg,
    {
        if !self.ready(client) {
            return Err(format!(
                "{what} is not there: no action server answered within {:.0} s",
                self.discovery().as_secs_f64()
            ));
        }
        let (req, id) = client
            .send_goal(goal.clone())
            .map_err(|e| format!("could not send the goal to {what}: {e:?}"))?;
        Ok(Offered {
            goal,
            req,
            id,
            sent: Instant::now(),
        })
    }

    /// Waits for the answer to an offered goal and asks for its result. A request can be lost
    /// when the server is new and not matched yet (a robot that went away still looks matched
    /// until its lease runs out): the goal is sent again each `RESEND` until one is answered or
    /// the timeout passes.
    fn confirm<G, R, F>(
        &self,
        client: &ActionClient<G, R, F>,
        offered: Offered<G>,
        what: &str,
    ) -> Result<(GoalId, RmwRequestId), String>
    where
        G: Msg,
        R: Msg,
        F: Msg,
    {
        let Offered {
            goal,
            mut req,
            mut id,
            sent,
        } = offered;
        let until = sent + self.timeout();
        let mut resent = sent;
        let response = loop {
            match client.receive_goal_response(req) {
                Ok(Some(r)) => break r,
                Ok(None) if Instant::now() >= until => {
                    return Err(format!(
                        "{what} did not answer within {:.0} s",
                        self.ifaces.timeout_s
                    ));
                }
                Ok(None) if resent.elapsed() >= RESEND => {
                    (req, id) = client
                        .send_goal(goal.clone())
                        .map_err(|e| format!("could not send the goal to {what}: {e:?}"))?;
                    resent = Instant::now();
                }
                Ok(None) => std::thread::sleep(POLL),
                Err(e) => return Err(format!("{what} answered unreadably: {e:?}")),
            }
        };
        if !response.accepted {
            return Err(format!("{what} rejected the goal"));
        }
        let result = client
            .request_result(id)
            .map_err(|e| format!("could not ask {what} for the result: {e:?}"))?;
        Ok((id, result))
    }

    /// Whether `client`'s goal and result services are matched (waiting up to the discovery
    /// time).
    fn ready<G, R, F>(&self, client: &ActionClient<G, R, F>) -> bool
    where
        G: Msg,
        R: Msg,
        F: Msg,
    {
        let until = Instant::now() + self.discovery();
        poll_until(until, || matched(client, &self.node, false))
    }

    /// Waits until the joint states reach `last` (or a moment passes).
    fn settle_at(&self, last: &[f64]) {
        let until = Instant::now() + Duration::from_millis(500);
        loop {
            self.drain_states();
            let there = {
                let s = self.state.borrow();
                s.iter().zip(last).all(|(a, b)| (a - b).abs() < SETTLED)
            };
            if there || Instant::now() > until {
                return;
            }
            std::thread::sleep(POLL);
        }
    }
}

/// How a goal of `what` ended, from its status and whether its result's code says success (its
/// message, or else its code, say why not); a cancelled one after `reached` waypoints.
fn ended_as(
    status: GoalStatusEnum,
    ok: bool,
    reached: usize,
    what: &str,
    message: &str,
    code: impl std::fmt::Display,
) -> Ended {
    match status {
        GoalStatusEnum::Succeeded if ok => Ended::Done,
        GoalStatusEnum::Canceled => Ended::Cancelled { at: reached },
        _ if message.is_empty() => Ended::Aborted(format!("{what} gave up: error code {code}")),
        _ => Ended::Aborted(format!("{what} gave up: {message}")),
    }
}

/// Leaves `m` in the recording's tap, if there is one.
fn tap<T: serde::Serialize>(tap: &Option<WireTap>, topic: &str, type_name: &'static str, m: &T) {
    if let Some(t) = tap {
        t.lock()
            .unwrap_or_else(|p| p.into_inner())
            .push(WireMessage {
                topic: topic.to_string(),
                type_name,
                cdr: to_cdr(m),
                at_ns: crate::adapters::recording::now_ns(),
            });
    }
}

/// Whether `client`'s goal and result services (and its cancel service, with `cancel`) are
/// matched now. Asked afresh each time: a wait on ros2-client's match events can miss the one
/// it waits for when more come at once than its channel holds (8), and then never end.
fn matched<G, R, F>(client: &ActionClient<G, R, F>, node: &Node, cancel: bool) -> bool
where
    G: Msg,
    R: Msg,
    F: Msg,
{
    fn now(f: impl std::future::Future<Output = ()>) -> bool {
        smol::block_on(smol::future::poll_once(f)).is_some()
    }
    now(client.goal_client().wait_for_service(node))
        && now(client.result_client().wait_for_service(node))
        && (!cancel || now(client.cancel_client().wait_for_service(node)))
}

/// Until `check` holds (looked at every few milliseconds) or `until`: whether it held.
fn poll_until(until: Instant, mut check: impl FnMut() -> bool) -> bool {
    loop {
        if check() {
            return true;
        }
        if Instant::now() >= until {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

impl Mirror {
    /// Sends `request` (again each `RESEND`) until the report that answers it comes.
    fn request(
        &mut self,
        mut request: StageRequest,
        timeout: Duration,
    ) -> Result<TruthReport, String> {
        self.seq += 1;
        request.seq = self.seq;
        let data = serde_json::to_string(&request).map_err(|e| e.to_string())?;
        let until = Instant::now() + timeout;
        let mut sent = Instant::now() - RESEND;
        loop {
            if sent.elapsed() >= RESEND {
                self.stage
                    .publish(StdString { data: data.clone() })
                    .map_err(|e| format!("could not send to {}: {e:?}", control::STAGE_TOPIC))?;
                sent = Instant::now();
            }
            if let Some(r) = self.take_reports(request.seq) {
                return Ok(r);
            }
            if Instant::now() >= until {
                return Err(format!(
                    "no report on {} within {:.0} s",
                    control::TRUTH_TOPIC,
                    timeout.as_secs_f64()
                ));
            }
            std::thread::sleep(POLL);
        }
    }

    /// Takes the reports that came, each applied in turn: the first that answers request
    /// `seq`, if one came.
    fn take_reports(&mut self, seq: u64) -> Option<TruthReport> {
        let mut answer = None;
        while let Ok(Some((m, _))) = self.reports.take() {
            if let Ok(r) = serde_json::from_str::<TruthReport>(&m.data) {
                self.apply(&r);
                if answer.is_none() && r.seq >= seq {
                    answer = Some(r);
                }
            }
        }
        answer
    }

    fn apply(&mut self, r: &TruthReport) {
        self.world = Some(r.world.clone());
        self.world_dirty = false;
        self.camera = r.camera.clone();
        self.sim_camera = r.camera.clone();
        self.gripper = r.gripper.clone();
        self.sim_gripper = r.gripper.clone();
        self.ended = r.ended.clone();
        self.frame_after = r.frame_after;
        self.frame_lost = r.frame_lost;
    }
}

impl RobotLink for Ros2Link {
    fn send(&mut self, command: Command) -> Goal {
        self.sync();
        self.next_goal += 1;
        let running = match command {
            Command::Follow(m) => self.send_motion(m),
            Command::Grip => self.send_gripper(true),
            Command::Release => self.send_gripper(false),
        };
        self.running.insert(self.next_goal, running);
        Goal(self.next_goal)
    }

    fn wait(&mut self, goal: Goal) -> Ended {
        let Some(mut running) = self.running.remove(&goal.0) else {
            return Ended::Aborted(format!("no goal {} is running", goal.0));
        };
        let mut cancel_sent = false;
        let ended = loop {
            self.drain_states();
            let cancel_now = self.cancelled_by_person() && !cancel_sent;
            cancel_sent |= cancel_now;
            match &mut running {
                Running::Failed(why) => break Ended::Aborted(why.clone()),
                Running::Motion(m) => {
                    if cancel_now {
                        self.cancel_parts(m);
                    }
                    let before = m.reached();
                    self.poll_parts(m);
                    let reached = m.reached();
                    if reached != before
                        && let Some(p) = self.progress.as_mut()
                    {
                        p(reached, m.total);
                    }
                    let aborted = m.parts.iter().find_map(|p| match &p.ended {
                        Some(Ended::Aborted(why)) => Some(why.clone()),
                        _ => None,
                    });
                    if let Some(why) = aborted {
                        self.cancel_parts(m);
                        break Ended::Aborted(why);
                    }
                    if m.parts.iter().all(|p| p.ended.is_some()) {
                        if m.parts.iter().any(|p| p.ended != Some(Ended::Done)) || cancel_sent {
                            break Ended::Cancelled { at: reached };
                        }
                        match m.next.pop_front() {
                            Some((phase, done)) => {
                                if let Err(why) = self.start_phase(m, phase, done) {
                                    break Ended::Aborted(why);
                                }
                                continue;
                            }
                            None => {
                                let last = m.last.clone();
                                self.settle_at(&last);
                                break Ended::Done;
                            }
                        }
                    }
                    if Instant::now() > m.deadline {
                        self.cancel_parts(m);
                        break Ended::Aborted(format!(
                            "the robot sent no result in time ({:.0} s past the motion's end); \
                             the goal was cancelled",
                            self.ifaces.timeout_s
                        ));
                    }
                }
                Running::Gripper {
                    id,
                    result,
                    closing,
                    deadline,
                } => {
                    if cancel_now {
                        let _ = self.gripper.cancel_goal(*id);
                    }
                    match self.gripper.receive_result(*result) {
                        Ok(Some((status, r))) => {
                            self.tapped(
                                &self.wire.gripper.result,
                                "control_msgs/action/GripperCommand_Result",
                                &r,
                            );
                            break match status {
                                GoalStatusEnum::Succeeded => {
                                    // Closed on something: the fingers stopped before they met.
                                    self.gripping = *closing && r.stalled;
                                    Ended::Done
                                }
                                GoalStatusEnum::Canceled => Ended::Cancelled { at: 0 },
                                _ => Ended::Aborted("the gripper gave up".into()),
                            };
                        }
                        Ok(None) if Instant::now() > *deadline => {
                            let _ = self.gripper.cancel_goal(*id);
                            break Ended::Aborted(format!(
                                "the gripper sent no result within {:.0} s",
                                self.ifaces.timeout_s
                            ));
                        }
                        Ok(None) => {}
                        Err(e) => break Ended::Aborted(format!("an unreadable result: {e:?}")),
                    }
                }
            }
            std::thread::sleep(POLL);
        };
        let awaited = match &running {
            Running::Motion(m) => m.awaited.clone(),
            Running::Gripper { id, .. } => vec![*id],
            Running::Failed(_) => Vec::new(),
        };
        if !awaited.is_empty() {
            self.refresh_after(&awaited);
        }
        self.settled = Instant::now();
        ended
    }

    fn cancel(&mut self, goal: Goal) {
        match self.running.get(&goal.0) {
            Some(Running::Motion(m)) => self.cancel_parts(m),
            Some(Running::Gripper { id, .. }) => {
                let _ = self.gripper.cancel_goal(*id);
            }
            _ => {}
        }
    }

    fn joint_states(&self) -> JointStates {
        self.drain_states();
        JointStates {
            positions: self.state.borrow().clone(),
            gripping: self.gripping,
        }
    }

    fn detections(&mut self, targets: &[ObjectId]) -> Vec<Detection> {
        // A simulator takes the frame when asked (and says when it was lost); a robot's camera
        // streams: the newest frame taken after the last motion ended.
        let timeout = self.timeout();
        let look = StageRequest {
            look: Some(targets.to_vec()),
            ..StageRequest::default()
        };
        let lost = self
            .ask(look)
            .is_some_and(|r| r.map_or(true, |r| r.frame_lost));
        let until = Instant::now() + timeout;
        loop {
            self.drain_frames();
            let fresh = self
                .frame
                .as_ref()
                .is_some_and(|(t, f)| match &self.mirror {
                    Some(m) => {
                        (f.header.stamp.sec, f.header.stamp.nanosec)
                            >= (m.frame_after.sec, m.frame_after.nanosec)
                    }
                    None => *t >= self.settled,
                });
            if fresh && !lost {
                break;
            }
            if lost || Instant::now() > until {
                // No frame: as a lost one, it tells nothing.
                return targets
                    .iter()
                    .map(|o| Detection {
                        object: o.clone(),
                        seen: None,
                        unseen: Some(Unseen::Dark),
                    })
                    .collect();
            }
            std::thread::sleep(POLL);
        }
        let base = {
            self.drain_states();
            let s = self.state.borrow();
            [s[0], s[1], s[2]]
        };
        let frame = &self.frame.as_ref().expect("a frame came").1;
        targets
            .iter()
            .map(|o| {
                let seen = frame.detections.iter().find(|d| {
                    d.results
                        .iter()
                        .any(|h| h.hypothesis.class_id == o.as_str())
                });
                match seen {
                    Some(d) => {
                        let c = d.bbox.center.position;
                        let mut p = [c.x, c.y, c.z - d.bbox.size.z / 2.0];
                        let frame_id = if d.header.frame_id.is_empty() {
                            &frame.header.frame_id
                        } else {
                            &d.header.frame_id
                        };
                        if *frame_id == self.ifaces.base_frame {
                            let (s, c) = base[2].sin_cos();
                            p = [
                                base[0] + c * p[0] - s * p[1],
                                base[1] + s * p[0] + c * p[1],
                                p[2],
                            ];
                        }
                        Detection {
                            object: o.clone(),
                            // Where on the map it stands is the belief's to say (`places`).
                            seen: Some((Location::Floor, p)),
                            unseen: None,
                        }
                    }
                    None => Detection {
                        object: o.clone(),
                        seen: None,
                        unseen: Some(Unseen::NotReported),
                    },
                }
            })
            .collect()
    }

    fn places_detections(&self) -> bool {
        false
    }

    fn could_see(&self, world: &World, p: [f64; 3], on: &SiteId) -> Option<bool> {
        self.camera.could_see(world, p, on)
    }

    fn look_closely(&mut self, target: &ObjectId) -> Detection {
        let request = StageRequest {
            look_closely: Some(target.clone()),
            ..StageRequest::default()
        };
        let closely = self.ask(request).and_then(|r| r.ok()?.closely);
        match closely {
            Some(d) => d,
            None => self.detections(std::slice::from_ref(target)).remove(0),
        }
    }

    fn camera_faults_mut(&mut self) -> Option<&mut Faults> {
        self.mirror.as_mut().map(|m| &mut m.camera)
    }

    fn gripper_faults_mut(&mut self) -> Option<&mut GripperFaults> {
        self.mirror.as_mut().map(|m| &mut m.gripper)
    }

    fn truth(&self) -> Option<&World> {
        self.mirror.as_ref().and_then(|m| m.world.as_ref())
    }

    fn truth_mut(&mut self) -> Option<&mut World> {
        self.mirror.as_mut().and_then(|m| {
            m.world_dirty = true;
            m.world.as_mut()
        })
    }

    fn restaged(&mut self) {
        let _ = self.ask(StageRequest {
            restage: true,
            ..StageRequest::default()
        });
    }
}

impl Drop for Ros2Link {
    fn drop(&mut self) {
        self.node.stop_spinner();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(base: [f64; 3], arm: f64) -> Vec<f64> {
        vec![base[0], base[1], base[2], arm]
    }

    #[test]
    fn a_navigated_base_moves_with_the_arm_at_its_tucked_end() {
        let nominal = q([0.0; 3], 0.0);
        let here = q([0.0; 3], 0.0);
        // Drive, then reach while the base creeps closer, then come back the same way.
        let out = vec![
            q([1.0, 0.0, 0.0], 0.0),
            q([2.0, 0.0, 0.5], 0.0),
            q([2.1, 0.0, 0.5], 0.5),
            q([2.2, 0.0, 0.5], 1.0),
            q([2.2, 0.0, 0.5], 1.2),
        ];
        let b = [2.2, 0.0, 0.5];
        let ph = phases(&here, &out, true, &nominal);
        assert_eq!(
            ph,
            vec![
                // The base moves all the way while the arm reaches out: the arm ends farther
                // from its tucked pose, so the base goes first and the arm follows there.
                (Phase::Navigate(b), 0),
                (
                    Phase::Joints(vec![q(b, 0.0), q(b, 0.0), q(b, 0.0), q(b, 0.5), q(b, 1.0)]),
                    4
                ),
                (Phase::Joints(vec![q(b, 1.0), q(b, 1.2)]), 5),
            ]
        );
        // Back the same way: the arm comes in before the base backs away.
        let mut back: Vec<Vec<f64>> = out.iter().rev().cloned().collect();
        back.push(here.clone());
        let ph = phases(&out[4], &back, true, &nominal);
        assert_eq!(
            ph,
            vec![
                (
                    Phase::Joints(vec![out[4].clone(), out[4].clone(), out[3].clone()]),
                    2
                ),
                (
                    Phase::Joints(vec![q(b, 1.0), q(b, 0.5), q(b, 0.0), q(b, 0.0), q(b, 0.0)]),
                    2
                ),
                (Phase::Navigate([0.0; 3]), 6),
            ]
        );
        // A base that is a trajectory controller's: the motion as it is.
        assert_eq!(
            phases(&here, &out, false, &nominal),
            vec![(Phase::Joints(out.clone()), out.len())]
        );
    }
}
