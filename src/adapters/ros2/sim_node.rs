//! The simulated home as a ROS 2 robot (`inteliplan sim --ros2`): `adapters::sim::SimRobot` on
//! the true world behind the interfaces `Ros2Link` drives — a `FollowJointTrajectory` action
//! server for each of the robot's trajectory controllers (each moves its own joints waypoint by
//! waypoint, feedback at each, cancellable between them; the controllers run side by side), a
//! `NavigateToPose` action server when the base is driven by navigation (straight to the goal,
//! in steps of `NAV_STEP`), a `GripperCommand` action server, joint states and the base's TF at
//! 50 Hz, and the simulated camera's detections at 10 Hz and after every goal, and the
//! simulator's control channel (`control`: staging, faults, the true world). Must not print:
//! what it serves goes to the `Log` callback.

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ros2_client::action::{
    ActionServer, ActionServerQosPolicies, CancelGoalResponse, GetResultResponse, GoalId, GoalInfo,
    GoalStatusEnum, SendGoalResponse,
};
use ros2_client::action_msgs::{CancelGoalResponseEnum, GoalStatus, GoalStatusArray};
use ros2_client::{MessageTypeName, Publisher, RmwRequestId, Subscription};

use super::control::{STAGE_TOPIC, StageRequest, TRUTH_TOPIC, TruthReport};
use super::msgs::*;
use super::{
    ControllerJoints, Endpoint, controllers, default_qos, follow_type, gripper_type, navigate_type,
    resolve, service_mapping, start_node, status_qos, travel_time, waypoint_times,
    wire_joint_names,
};
use crate::adapters::link::{Command, Ended, RobotLink};
use crate::adapters::sim::SimRobot;
use crate::adapters::vision::Detection;
use crate::domain::world::{ObjectId, World};
use crate::motion::kin::Chain;
use crate::motion::robot::{BaseMotion, Robot};

/// How the simulated robot runs.
#[derive(Debug, Clone)]
pub struct SimNodeOptions {
    pub endpoint: Endpoint,
    /// How fast trajectories run against their timing: 1 is real time; 0 runs each at once.
    pub speed: f64,
    /// The camera's seed (position noise).
    pub seed: u64,
}

/// What the node reports as it serves (a line each).
pub type Log = Box<dyn FnMut(&str) + Send>;

type FollowServer = ActionServer<
    FollowJointTrajectoryGoal,
    FollowJointTrajectoryResult,
    FollowJointTrajectoryFeedback,
>;
type GripperServer = ActionServer<GripperCommandGoal, GripperCommandResult, GripperCommandResult>;
type NavigateServer =
    ActionServer<NavigateToPoseGoal, NavigateToPoseResult, NavigateToPoseFeedback>;

const STATE_PERIOD: Duration = Duration::from_millis(20);
const FRAME_PERIOD: Duration = Duration::from_millis(100);
const POLL: Duration = Duration::from_micros(200);

/// How often a navigation moves the base on its way, seconds of its timing.
const NAV_STEP: f64 = 0.1;

/// A trajectory being followed by one controller.
struct Following {
    id: GoalId,
    accepted: ros2_client::builtin_interfaces::Time,
    /// The waypoints in the controller's joints, their times, and how many are done.
    motion: Vec<Vec<f64>>,
    times: Vec<f64>,
    done: usize,
    started: Instant,
    cancel: bool,
}

/// One trajectory controller served: its action server, its joints, its goals and the one it
/// follows now.
struct Controller {
    server: FollowServer,
    joints: ControllerJoints,
    goals: Goals<FollowJointTrajectoryResult>,
    active: Option<Following>,
}

/// A navigation under way: the base from `from` to `to` in `steps` steps.
struct Navigating {
    id: GoalId,
    accepted: ros2_client::builtin_interfaces::Time,
    from: [f64; 3],
    to: [f64; 3],
    /// Its time at the interface's speeds, seconds.
    eta: f64,
    steps: usize,
    done: usize,
    started: Instant,
    cancel: bool,
}

/// One action server's goals: which ended how, and who waits for their results.
struct Goals<R> {
    status: BTreeMap<GoalId, (GoalInfo, GoalStatusEnum)>,
    results: BTreeMap<GoalId, R>,
    waiting: Vec<(RmwRequestId, GoalId)>,
    /// Ended goals, oldest first: only the last `KEPT_GOALS` are remembered.
    ended: VecDeque<GoalId>,
}

impl<R> Default for Goals<R> {
    fn default() -> Self {
        Goals {
            status: BTreeMap::new(),
            results: BTreeMap::new(),
            waiting: Vec::new(),
            ended: VecDeque::new(),
        }
    }
}

/// How many ended goals keep their status and result (for a late result request).
const KEPT_GOALS: usize = 32;

/// A cancel request's goal (`CancelGoalRequest` keeps its field to itself; its serde form is
/// public).
#[derive(serde::Deserialize)]
struct CancelRequest {
    goal_info: GoalInfo,
}

/// Serves `world` until `stop` is set: the true world then. `ready` is called once the
/// interfaces are up.
pub fn serve(
    robot: &Robot,
    world: World,
    options: &SimNodeOptions,
    stop: &AtomicBool,
    mut log: Log,
    ready: impl FnOnce(),
) -> Result<World, String> {
    let ifaces = robot.config.ros2.clone();
    let joints = controllers(robot, &ifaces)?;
    let ns = options.endpoint.namespace.as_str();
    let mut node = start_node(&options.endpoint, "inteliplan_sim")?;
    let mapping = service_mapping(&ifaces.service_mapping);
    let qos = || ActionServerQosPolicies {
        goal_service: default_qos(),
        result_service: default_qos(),
        cancel_service: default_qos(),
        feedback_publisher: default_qos(),
        status_publisher: status_qos(),
    };
    let err = |what: &str, e: &dyn std::fmt::Debug| format!("cannot create {what}: {e:?}");
    let mut follow: Vec<Controller> = Vec::new();
    for j in joints {
        let server = node
            .create_action_server(mapping, &resolve(ns, &j.action)?, &follow_type(), qos())
            .map_err(|e| err(&format!("the action server of {}", j.action), &e))?;
        follow.push(Controller {
            server,
            joints: j,
            goals: Goals::default(),
            active: None,
        });
    }
    let navigate: Option<NavigateServer> = match ifaces.base {
        BaseMotion::Trajectory => None,
        BaseMotion::Navigate => Some(
            node.create_action_server(
                mapping,
                &resolve(ns, &ifaces.navigate_to_pose)?,
                &navigate_type(),
                qos(),
            )
            .map_err(|e| err("the navigation action server", &e))?,
        ),
    };
    let gripper: GripperServer = node
        .create_action_server(
            mapping,
            &resolve(ns, &ifaces.gripper_command)?,
            &gripper_type(),
            qos(),
        )
        .map_err(|e| err("the gripper action server", &e))?;
    let publisher = |name: &str, pkg: &str, ty: &str| {
        let topic = node
            .create_topic(
                &resolve(ns, name)?,
                MessageTypeName::new(pkg, ty),
                &default_qos(),
            )
            .map_err(|e| err(name, &e))?;
        Ok::<_, String>(topic)
    };
    let joint_topic = publisher(&ifaces.joint_states, "sensor_msgs", "JointState")?;
    let tf_topic = publisher(&ifaces.tf, "tf2_msgs", "TFMessage")?;
    let det_topic = publisher(&ifaces.detections, "vision_msgs", "Detection3DArray")?;
    let stage_topic = publisher(STAGE_TOPIC, "std_msgs", "String")?;
    let truth_topic = publisher(TRUTH_TOPIC, "std_msgs", "String")?;
    let joints: Publisher<JointState> = node
        .create_publisher(&joint_topic, None)
        .map_err(|e| err("the joint state publisher", &e))?;
    let tf: Publisher<TfMessage> = node
        .create_publisher(&tf_topic, None)
        .map_err(|e| err("the TF publisher", &e))?;
    let detections: Publisher<Detection3DArray> = node
        .create_publisher(&det_topic, None)
        .map_err(|e| err("the detections publisher", &e))?;
    let stage_sub: Subscription<StdString> = node
        .create_subscription(&stage_topic, None)
        .map_err(|e| err("the stage subscription", &e))?;
    let truth: Publisher<StdString> = node
        .create_publisher(&truth_topic, None)
        .map_err(|e| err("the truth publisher", &e))?;

    let names = wire_joint_names(robot, &ifaces);
    let prismatic = Chain::new(robot, &robot.config.end_effector)
        .expect("a robot's end effector is checked when it loads")
        .prismatic;
    let mut kinds: Vec<ObjectId> = world.objects.iter().map(|o| o.id.clone()).collect();
    let mut sim = SimRobot::new(robot, world, options.seed);
    let mut gripper_goals: Goals<GripperCommandResult> = Goals::default();
    let mut nav_goals: Goals<NavigateToPoseResult> = Goals::default();
    let mut driving: Option<Navigating> = None;
    let mut last_state = Instant::now() - STATE_PERIOD;
    let mut last_frame = Instant::now() - FRAME_PERIOD;
    // Whether anyone has used the control channel (reports go out only then) and the last
    // request applied.
    let mut mirrored = false;
    let mut last_seq = 0;
    ready();
    log(&format!(
        "serving {} on domain {} ({} joints, {} trajectory controllers{})",
        robot.config.name,
        options.endpoint.domain,
        names.len(),
        follow.len(),
        if navigate.is_some() {
            ", the base by navigation"
        } else {
            ""
        }
    ));
    while !stop.load(Ordering::SeqCst) {
        let mut ended = false;
        // New trajectories, each controller's: its joints by name; a new goal replaces the
        // controller's running one.
        for ctl in &mut follow {
            let (server, c) = (&ctl.server, &ctl.joints);
            while let Ok(Some((req, goal))) = server.receive_goal() {
                let now = ros2_client::builtin_interfaces::Time::now();
                let layout = to_layout(&goal.goal.trajectory, &c.names);
                let _ = server.send_goal_response(
                    req,
                    SendGoalResponse {
                        accepted: layout.is_ok(),
                        stamp: now,
                    },
                );
                let motion = match layout {
                    Err(why) => {
                        log(&format!("{} rejected a trajectory: {why}", c.action));
                        continue;
                    }
                    Ok(motion) => motion,
                };
                let goals = &mut ctl.goals;
                if let Some(old) = ctl.active.take() {
                    goals.end(
                        old.id,
                        GoalStatusEnum::Aborted,
                        follow_result(false, "preempted by a new goal"),
                    );
                }
                let times: Vec<f64> = goal
                    .goal
                    .trajectory
                    .points
                    .iter()
                    .map(|p| p.time_from_start.as_secs_f64())
                    .collect();
                let times = if times.iter().all(|t| *t == 0.0) {
                    let cols: Vec<bool> = c.columns.iter().map(|&i| prismatic[i]).collect();
                    waypoint_times(&motion, &cols, &ifaces)
                } else {
                    times
                };
                goals.start(goal.goal_id, now);
                ctl.active = Some(Following {
                    id: goal.goal_id,
                    accepted: now,
                    motion,
                    times,
                    done: 0,
                    started: Instant::now(),
                    cancel: false,
                });
                goals.publish_status(server);
            }
        }
        // New navigations: to a pose on the map (other frames are refused: no TF tree here).
        if let Some(server) = &navigate {
            while let Ok(Some((req, goal))) = server.receive_goal() {
                let now = ros2_client::builtin_interfaces::Time::now();
                let frame = &goal.goal.pose.header.frame_id;
                let accepted = frame == &ifaces.map_frame || frame.is_empty();
                let _ = server.send_goal_response(
                    req,
                    SendGoalResponse {
                        accepted,
                        stamp: now,
                    },
                );
                if !accepted {
                    log(&format!(
                        "rejected a navigation goal in frame \"{frame}\" (only {} is known)",
                        ifaces.map_frame
                    ));
                    continue;
                }
                if let Some(old) = driving.take() {
                    nav_goals.end(
                        old.id,
                        GoalStatusEnum::Aborted,
                        nav_result(NavigateToPoseResult::UNKNOWN, "preempted by a new goal"),
                    );
                }
                let q = sim.joint_states().positions;
                let from = [q[0], q[1], q[2]];
                let to = goal.goal.pose.to_planar();
                let eta = travel_time(from, to, &ifaces);
                nav_goals.start(goal.goal_id, now);
                driving = Some(Navigating {
                    id: goal.goal_id,
                    accepted: now,
                    from,
                    to,
                    eta,
                    steps: ((eta / NAV_STEP).ceil() as usize).max(1),
                    done: 0,
                    started: Instant::now(),
                    cancel: false,
                });
                nav_goals.publish_status(server);
            }
        }
        // The gripper runs at once.
        while let Ok(Some((req, goal))) = gripper.receive_goal() {
            let now = ros2_client::builtin_interfaces::Time::now();
            let _ = gripper.send_goal_response(
                req,
                SendGoalResponse {
                    accepted: true,
                    stamp: now,
                },
            );
            let closing = goal.goal.command.position < ifaces.gripper_open_m / 2.0;
            let g = sim.send(if closing {
                Command::Grip
            } else {
                Command::Release
            });
            let status = match sim.wait(g) {
                Ended::Done => GoalStatusEnum::Succeeded,
                _ => GoalStatusEnum::Aborted,
            };
            let holding = sim.joint_states().gripping;
            gripper_goals.start(goal.goal_id, now);
            gripper_goals.end(
                goal.goal_id,
                status,
                GripperCommandResult {
                    position: if holding {
                        0.03
                    } else {
                        goal.goal.command.position
                    },
                    effort: if holding {
                        goal.goal.command.max_effort
                    } else {
                        0.0
                    },
                    stalled: closing && holding,
                    reached_goal: !(closing && holding),
                },
            );
            gripper_goals.publish_status(&gripper);
            ended = true;
        }
        for ctl in &mut follow {
            ctl.goals.take_result_requests(&ctl.server);
        }
        gripper_goals.take_result_requests(&gripper);
        if let Some(server) = &navigate {
            nav_goals.take_result_requests(server);
        }
        for ctl in &mut follow {
            if let Some((req, id)) = take_cancel(&ctl.server) {
                let running = ctl
                    .active
                    .as_mut()
                    .map(|a| (a.id, a.accepted, &mut a.cancel));
                let _ = ctl
                    .server
                    .send_cancel_response(req, cancel_running(running, id));
            }
        }
        if let Some(server) = &navigate
            && let Some((req, id)) = take_cancel(server)
        {
            let running = driving.as_mut().map(|a| (a.id, a.accepted, &mut a.cancel));
            let _ = server.send_cancel_response(req, cancel_running(running, id));
        }
        // A gripper goal has ended by the time anyone can cancel it.
        if let Some((req, _)) = take_cancel(&gripper) {
            let _ = gripper.send_cancel_response(req, cancel_response(Vec::new()));
        }
        // The running trajectories: the waypoints whose time has come, each controller moving
        // its own joints.
        for ctl in &mut follow {
            let (server, c) = (&ctl.server, &ctl.joints);
            let Some(a) = ctl.active.as_mut() else {
                continue;
            };
            let elapsed = a.started.elapsed().as_secs_f64() * options.speed;
            while !a.cancel
                && a.done < a.motion.len()
                && (options.speed == 0.0 || a.times[a.done] <= elapsed)
            {
                let mut q = sim.joint_states().positions;
                for (&i, v) in c.columns.iter().zip(&a.motion[a.done]) {
                    q[i] = *v;
                }
                let g = sim.send(Command::Follow(vec![q]));
                let _ = sim.wait(g);
                let point = JointTrajectoryPoint {
                    positions: a.motion[a.done].clone(),
                    time_from_start: super::msgs::Duration::from_secs_f64(a.times[a.done]),
                    ..Default::default()
                };
                let _ = server.send_feedback(
                    a.id,
                    FollowJointTrajectoryFeedback {
                        header: Header::now(&ifaces.map_frame),
                        joint_names: c.names.clone(),
                        desired: point.clone(),
                        actual: point,
                        ..Default::default()
                    },
                );
                a.done += 1;
            }
            if a.cancel || a.done == a.motion.len() {
                let a = ctl.active.take().expect("a goal runs");
                let goals = &mut ctl.goals;
                if a.cancel {
                    goals.end(
                        a.id,
                        GoalStatusEnum::Canceled,
                        follow_result(false, "cancelled"),
                    );
                } else {
                    goals.end(a.id, GoalStatusEnum::Succeeded, follow_result(true, ""));
                }
                goals.publish_status(server);
                ended = true;
            }
        }
        // The navigation under way: straight to its goal, a step each `NAV_STEP` of its timing.
        if let (Some(server), Some(a)) = (&navigate, driving.as_mut()) {
            let elapsed = a.started.elapsed().as_secs_f64() * options.speed;
            let due = |done: usize| done as f64 * a.eta / a.steps as f64;
            while !a.cancel
                && a.done < a.steps
                && (options.speed == 0.0 || due(a.done + 1) <= elapsed)
            {
                a.done += 1;
                let s = a.done as f64 / a.steps as f64;
                let turn = crate::common::geometry::wrap_angle(a.to[2] - a.from[2]);
                let at = if a.done == a.steps {
                    a.to
                } else {
                    [
                        a.from[0] + s * (a.to[0] - a.from[0]),
                        a.from[1] + s * (a.to[1] - a.from[1]),
                        a.from[2] + s * turn,
                    ]
                };
                let mut q = sim.joint_states().positions;
                q[..3].copy_from_slice(&at);
                let g = sim.send(Command::Follow(vec![q]));
                let _ = sim.wait(g);
                let left = ((a.to[0] - at[0]).powi(2) + (a.to[1] - at[1]).powi(2)).sqrt();
                let _ = server.send_feedback(
                    a.id,
                    NavigateToPoseFeedback {
                        current_pose: PoseStamped::planar(&ifaces.map_frame, at),
                        navigation_time: super::msgs::Duration::from_secs_f64(due(a.done)),
                        estimated_time_remaining: super::msgs::Duration::from_secs_f64(
                            a.eta - due(a.done),
                        ),
                        number_of_recoveries: 0,
                        distance_remaining: left as f32,
                    },
                );
            }
            if a.cancel || a.done == a.steps {
                let a = driving.take().expect("a navigation runs");
                if a.cancel {
                    nav_goals.end(
                        a.id,
                        GoalStatusEnum::Canceled,
                        nav_result(NavigateToPoseResult::NONE, "cancelled"),
                    );
                } else {
                    nav_goals.end(
                        a.id,
                        GoalStatusEnum::Succeeded,
                        nav_result(NavigateToPoseResult::NONE, ""),
                    );
                }
                nav_goals.publish_status(server);
                ended = true;
            }
        }
        // Requests on the control channel: staged at once (what runs is aborted).
        let mut staged = false;
        let mut closely = None;
        // A frame asked for: what it saw, or `None` when it was lost.
        let mut look: Option<Option<Vec<Detection>>> = None;
        while let Ok(Some((m, _))) = stage_sub.take() {
            let r = match serde_json::from_str::<StageRequest>(&m.data) {
                Ok(r) => r,
                Err(e) => {
                    log(&format!("an unreadable stage request: {e}"));
                    continue;
                }
            };
            if let Some(w) = r.world {
                const WHY: &str = "the simulation was restaged";
                for ctl in &mut follow {
                    if let Some(a) = ctl.active.take() {
                        ctl.goals
                            .end(a.id, GoalStatusEnum::Aborted, follow_result(false, WHY));
                        ctl.goals.publish_status(&ctl.server);
                        ended = true;
                    }
                }
                if let (Some(server), Some(a)) = (&navigate, driving.take()) {
                    nav_goals.end(
                        a.id,
                        GoalStatusEnum::Aborted,
                        nav_result(NavigateToPoseResult::UNKNOWN, WHY),
                    );
                    nav_goals.publish_status(server);
                    ended = true;
                }
                kinds = w.objects.iter().map(|o| o.id.clone()).collect();
                if let Some(t) = sim.truth_mut() {
                    *t = w;
                }
            }
            if let Some(c) = r.camera
                && let Some(f) = sim.camera_faults_mut()
            {
                *f = c;
            }
            if let Some(g) = r.gripper {
                sim.faults = g;
            }
            if r.restage {
                sim.restaged();
            }
            if let Some(seed) = r.seed {
                sim.reseed_camera(seed);
            }
            if let Some(o) = r.look_closely {
                closely = Some(sim.look_closely(&o));
            }
            if let Some(targets) = r.look {
                look = Some(frame_of(&mut sim, &targets));
            }
            last_seq = r.seq;
            mirrored = true;
            staged = true;
        }
        // The results, then the truth and the state they leave: the report, joint states and a
        // camera frame (a frame that comes after a goal's result shows the world as the goal
        // left it). Once the control channel is used, the camera takes frames only when asked.
        let mut answered = gripper_goals.answer(&gripper);
        for ctl in &mut follow {
            answered |= ctl.goals.answer(&ctl.server);
        }
        if let Some(server) = &navigate {
            answered |= nav_goals.answer(server);
        }
        if mirrored && (ended || staged) {
            let report = Report {
                robot: &robot.config.name,
                seq: last_seq,
                closely,
                frame_lost: matches!(look, Some(None)),
            };
            let mut ended_ids: Vec<GoalId> = gripper_goals.ended.iter().copied().collect();
            for ctl in &follow {
                ended_ids.extend(ctl.goals.ended.iter().copied());
            }
            ended_ids.extend(nav_goals.ended.iter().copied());
            publish_truth(&mut sim, report, ended_ids, &truth);
            if let Some(Some(frame)) = &look {
                publish_frame(&sim, frame, &ifaces.map_frame, &detections);
            }
        }
        let ended = ended || answered || staged;
        if ended || last_state.elapsed() >= STATE_PERIOD {
            publish_state(&sim, &names, &ifaces, &joints, &tf);
            last_state = Instant::now();
        }
        if !mirrored && (ended || last_frame.elapsed() >= FRAME_PERIOD) {
            if let Some(frame) = frame_of(&mut sim, &kinds) {
                publish_frame(&sim, &frame, &ifaces.map_frame, &detections);
            }
            last_frame = Instant::now();
        }
        std::thread::sleep(POLL);
    }
    node.stop_spinner();
    Ok(sim.truth().cloned().expect("a simulation has a true world"))
}

/// A trajectory's result: success, or the invalid goal `why` says.
fn follow_result(succeeded: bool, why: &str) -> FollowJointTrajectoryResult {
    FollowJointTrajectoryResult {
        error_code: if succeeded {
            FollowJointTrajectoryResult::SUCCESSFUL
        } else {
            FollowJointTrajectoryResult::INVALID_GOAL
        },
        error_string: why.to_string(),
    }
}

fn nav_result(error_code: u16, why: &str) -> NavigateToPoseResult {
    NavigateToPoseResult {
        error_code,
        error_msg: why.to_string(),
    }
}

impl<R: ros2_client::Message + Clone + 'static> Goals<R> {
    /// `id` accepted `at`: executing.
    fn start(&mut self, id: GoalId, at: ros2_client::builtin_interfaces::Time) {
        self.status.insert(
            id,
            (
                GoalInfo {
                    goal_id: id,
                    stamp: at,
                },
                GoalStatusEnum::Executing,
            ),
        );
    }

    /// `id` ended with `status` and `result`, forgetting the oldest ended goals past
    /// `KEPT_GOALS`.
    fn end(&mut self, id: GoalId, status: GoalStatusEnum, result: R) {
        if let Some(s) = self.status.get_mut(&id) {
            s.1 = status;
        }
        self.results.insert(id, result);
        self.ended.push_back(id);
        while self.ended.len() > KEPT_GOALS {
            if let Some(old) = self.ended.pop_front() {
                self.status.remove(&old);
                self.results.remove(&old);
            }
        }
    }

    fn take_result_requests<G, F>(&mut self, server: &ActionServer<G, R, F>)
    where
        G: ros2_client::Message + Clone,
        F: ros2_client::Message,
    {
        while let Ok(Some((req, r))) = server.receive_result_request() {
            self.waiting.push((req, r.goal_id));
        }
    }

    /// The results asked for whose goals have ended: whether any went out.
    fn answer<G, F>(&mut self, server: &ActionServer<G, R, F>) -> bool
    where
        G: ros2_client::Message + Clone,
        F: ros2_client::Message,
    {
        let waiting = self.waiting.len();
        let (status, results) = (&self.status, &self.results);
        self.waiting.retain(|(req, id)| match results.get(id) {
            Some(r) => {
                let _ = server.send_result(
                    *req,
                    GetResultResponse {
                        status: status.get(id).map_or(GoalStatusEnum::Unknown, |s| s.1),
                        result: r.clone(),
                    },
                );
                false
            }
            None => true,
        });
        self.waiting.len() < waiting
    }

    /// The statuses of the server's goals.
    fn publish_status<G, F>(&self, server: &ActionServer<G, R, F>)
    where
        G: ros2_client::Message + Clone,
        F: ros2_client::Message,
    {
        let status_list = self
            .status
            .values()
            .map(|(info, s)| GoalStatus {
                goal_info: info.clone(),
                status: *s,
            })
            .collect();
        let _ = server.send_goal_statuses(GoalStatusArray { status_list });
    }
}

/// A cancel request, if one came: its id and the goal it names (`GoalId::ZERO`: all).
fn take_cancel<G, R, F>(server: &ActionServer<G, R, F>) -> Option<(RmwRequestId, Option<GoalId>)>
where
    G: ros2_client::Message + Clone,
    R: ros2_client::Message + Clone,
    F: ros2_client::Message,
{
    let (req, r) = server.receive_cancel_request().ok()??;
    let id = serde_json::to_value(&r)
        .ok()
        .and_then(|v| serde_json::from_value::<CancelRequest>(v).ok())
        .map(|c| c.goal_info.goal_id);
    Some((req, id))
}

/// A cancel request for `id` (`GoalId::ZERO`: every goal) where `running` is the goal under way
/// (its id, when it was accepted, its cancel flag, set here): the answer.
fn cancel_running(
    running: Option<(GoalId, ros2_client::builtin_interfaces::Time, &mut bool)>,
    id: Option<GoalId>,
) -> CancelGoalResponse {
    let canceling = match (running, id) {
        (Some((goal_id, stamp, cancel)), Some(id)) if goal_id == id || id == GoalId::ZERO => {
            *cancel = true;
            vec![GoalInfo { goal_id, stamp }]
        }
        _ => Vec::new(),
    };
    cancel_response(canceling)
}

/// The answer to a cancel request: the goals now cancelling.
fn cancel_response(canceling: Vec<GoalInfo>) -> CancelGoalResponse {
    CancelGoalResponse {
        return_code: if canceling.is_empty() {
            CancelGoalResponseEnum::UnknownGoal
        } else {
            CancelGoalResponseEnum::None
        },
        goals_canceling: canceling,
    }
}

/// A trajectory's waypoints in our layout, from its joint names; why not when it names other
/// joints or misses ours.
fn to_layout(t: &JointTrajectory, names: &[String]) -> Result<Vec<Vec<f64>>, String> {
    let index: Vec<usize> = names
        .iter()
        .map(|n| {
            t.joint_names
                .iter()
                .position(|m| m == n)
                .ok_or_else(|| format!("joint {n} is missing"))
        })
        .collect::<Result<_, _>>()?;
    if let Some(extra) = t.joint_names.iter().find(|m| !names.contains(m)) {
        return Err(format!("joint {extra} is not one of this robot's"));
    }
    t.points
        .iter()
        .enumerate()
        .map(|(k, p)| {
            if p.positions.len() != t.joint_names.len() {
                return Err(format!(
                    "point {k} has {} positions for {} joints",
                    p.positions.len(),
                    t.joint_names.len()
                ));
            }
            Ok(index.iter().map(|&i| p.positions[i]).collect())
        })
        .collect()
}

fn publish_state(
    sim: &SimRobot,
    names: &[String],
    ifaces: &crate::motion::robot::Ros2Interfaces,
    joints: &Publisher<JointState>,
    tf: &Publisher<TfMessage>,
) {
    let q = sim.joint_states().positions;
    let header = Header::now("");
    let _ = joints.publish(JointState {
        header: header.clone(),
        name: names.to_vec(),
        position: q.clone(),
        velocity: Vec::new(),
        effort: Vec::new(),
    });
    let _ = tf.publish(TfMessage {
        transforms: vec![TransformStamped {
            header: Header {
                stamp: header.stamp,
                frame_id: ifaces.map_frame.clone(),
            },
            child_frame_id: ifaces.base_frame.clone(),
            transform: Transform {
                translation: Vector3 {
                    x: q[0],
                    y: q[1],
                    z: 0.0,
                },
                rotation: Quaternion::yaw(q[2]),
            },
        }],
    });
}

/// What a report says besides the truth and the goals.
struct Report<'a> {
    robot: &'a str,
    seq: u64,
    closely: Option<Detection>,
    frame_lost: bool,
}

/// The control channel's report: the true world and faults now, the goals that have ended.
fn publish_truth(
    sim: &mut SimRobot,
    r: Report<'_>,
    ended: Vec<GoalId>,
    truth: &Publisher<StdString>,
) {
    let report = TruthReport {
        robot: r.robot.to_string(),
        seq: r.seq,
        ended,
        world: sim.truth().cloned().expect("a simulation has a true world"),
        camera: sim.camera_faults_mut().cloned().unwrap_or_default(),
        gripper: sim.faults.clone(),
        closely: r.closely,
        frame_after: Time::now(),
        frame_lost: r.frame_lost,
    };
    if let Ok(data) = serde_json::to_string(&report) {
        let _ = truth.publish(StdString { data });
    }
}

/// What the camera sees of `targets` now; `None` when the frame is lost (it is not sent).
fn frame_of(sim: &mut SimRobot, targets: &[ObjectId]) -> Option<Vec<Detection>> {
    let frame = sim.detections(targets);
    let lost = frame
        .iter()
        .any(|d| d.unseen == Some(crate::adapters::vision::Unseen::Dark));
    (!lost).then_some(frame)
}

/// A frame of the camera, as boxes in the map frame.
fn publish_frame(
    sim: &SimRobot,
    frame: &[Detection],
    map_frame: &str,
    detections: &Publisher<Detection3DArray>,
) {
    let header = Header::now(map_frame);
    let size = |o: &ObjectId| {
        sim.truth()
            .and_then(|w| w.object(o))
            .map_or([0.0; 3], |o| o.size_m)
    };
    let boxes = frame
        .iter()
        .filter_map(|d| {
            let (_, p) = d.seen.as_ref()?;
            let s = size(&d.object);
            let center = Pose {
                position: Point {
                    x: p[0],
                    y: p[1],
                    z: p[2] + s[2] / 2.0,
                },
                orientation: Quaternion::default(),
            };
            Some(Detection3D {
                header: header.clone(),
                results: vec![ObjectHypothesisWithPose {
                    hypothesis: ObjectHypothesis {
                        class_id: d.object.to_string(),
                        score: 1.0,
                    },
                    pose: PoseWithCovariance {
                        pose: center,
                        covariance: [0.0; 36],
                    },
                }],
                bbox: BoundingBox3D {
                    center,
                    size: Vector3 {
                        x: s[0],
                        y: s[1],
                        z: s[2],
                    },
                },
                id: d.object.to_string(),
            })
        })
        .collect();
    let _ = detections.publish(Detection3DArray {
        header,
        detections: boxes,
    });
}
