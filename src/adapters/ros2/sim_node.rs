//! The simulated home as a ROS 2 robot (`inteliplan sim --ros2`): `adapters::sim::SimRobot` on
//! the true world behind the interfaces `Ros2Link` drives — a `FollowJointTrajectory` action
//! server that moves the whole body waypoint by waypoint (feedback at each, cancellable between
//! them), a `GripperCommand` action server, joint states and the base's TF at 50 Hz, and the
//! simulated camera's detections at 10 Hz and after every goal, and the simulator's control
//! channel (`control`: staging, faults, the true world). Must not print: what it serves goes to
//! the `Log` callback.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ros2_client::action::{
    ActionServer, ActionServerQosPolicies, CancelGoalResponse, GoalId, GoalInfo, GoalStatusEnum,
    SendGoalResponse,
};
use ros2_client::action_msgs::{CancelGoalResponseEnum, GoalStatus, GoalStatusArray};
use ros2_client::{MessageTypeName, Publisher, RmwRequestId, Subscription};

use super::control::{STAGE_TOPIC, StageRequest, TRUTH_TOPIC, TruthReport};
use super::msgs::*;
use super::{
    Endpoint, default_qos, follow_type, gripper_type, resolve, service_mapping, start_node,
    status_qos, waypoint_times, wire_joint_names,
};
use crate::adapters::link::{Command, Ended, RobotLink};
use crate::adapters::sim::SimRobot;
use crate::adapters::vision::Detection;
use crate::domain::world::{ObjectId, World};
use crate::motion::kin::Chain;
use crate::motion::robot::Robot;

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

const STATE_PERIOD: Duration = Duration::from_millis(20);
const FRAME_PERIOD: Duration = Duration::from_millis(100);
const POLL: Duration = Duration::from_micros(200);

/// A trajectory being followed.
struct Following {
    id: GoalId,
    accepted: ros2_client::builtin_interfaces::Time,
    /// The waypoints in our layout, their times, and how many are done.
    motion: Vec<Vec<f64>>,
    times: Vec<f64>,
    done: usize,
    started: Instant,
    cancel: bool,
}

/// The node's goals: which ended how, and who waits for their results.
#[derive(Default)]
struct Goals {
    follow_status: BTreeMap<GoalId, (GoalInfo, GoalStatusEnum)>,
    gripper_status: BTreeMap<GoalId, (GoalInfo, GoalStatusEnum)>,
    follow_results: BTreeMap<GoalId, FollowJointTrajectoryResult>,
    gripper_results: BTreeMap<GoalId, GripperCommandResult>,
    follow_waiting: Vec<(RmwRequestId, GoalId)>,
    gripper_waiting: Vec<(RmwRequestId, GoalId)>,
    /// Ended goals, oldest first: only the last `KEPT_GOALS` are remembered.
    ended: std::collections::VecDeque<GoalId>,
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
    let follow: FollowServer = node
        .create_action_server(
            mapping,
            &resolve(ns, &ifaces.follow_joint_trajectory)?,
            &follow_type(),
            qos(),
        )
        .map_err(|e| err("the trajectory action server", &e))?;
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
    let mut goals = Goals::default();
    let mut active: Option<Following> = None;
    let mut last_state = Instant::now() - STATE_PERIOD;
    let mut last_frame = Instant::now() - FRAME_PERIOD;
    // Whether anyone has used the control channel (reports go out only then) and the last
    // request applied.
    let mut mirrored = false;
    let mut last_seq = 0;
    ready();
    log(&format!(
        "serving {} on domain {} ({} joints)",
        robot.config.name,
        options.endpoint.domain,
        names.len()
    ));
    while !stop.load(Ordering::SeqCst) {
        let mut ended = false;
        // New trajectories: the joints by name into our layout; a new goal replaces a running one.
        while let Ok(Some((req, goal))) = follow.receive_goal() {
            let now = ros2_client::builtin_interfaces::Time::now();
            let layout = to_layout(&goal.goal.trajectory, &names);
            let accepted = layout.is_ok();
            let _ = follow.send_goal_response(
                req,
                SendGoalResponse {
                    accepted,
                    stamp: now,
                },
            );
            match layout {
                Err(why) => log(&format!("rejected a trajectory: {why}")),
                Ok(motion) => {
                    if let Some(old) = active.take() {
                        goals.end_follow(
                            old.id,
                            GoalStatusEnum::Aborted,
                            "preempted by a new goal",
                        );
                    }
                    let times = goal
                        .goal
                        .trajectory
                        .points
                        .iter()
                        .map(|p| p.time_from_start.as_secs_f64())
                        .collect::<Vec<_>>();
                    let times = if times.iter().all(|t| *t == 0.0) {
                        waypoint_times(&motion, &prismatic, &ifaces)
                    } else {
                        times
                    };
                    goals.follow_status.insert(
                        goal.goal_id,
                        (
                            GoalInfo {
                                goal_id: goal.goal_id,
                                stamp: now,
                            },
                            GoalStatusEnum::Executing,
                        ),
                    );
                    active = Some(Following {
                        id: goal.goal_id,
                        accepted: now,
                        motion,
                        times,
                        done: 0,
                        started: Instant::now(),
                        cancel: false,
                    });
                    publish_status(&follow, &goals.follow_status);
                }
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
            goals.gripper_status.insert(
                goal.goal_id,
                (
                    GoalInfo {
                        goal_id: goal.goal_id,
                        stamp: now,
                    },
                    status,
                ),
            );
            goals.gripper_results.insert(
                goal.goal_id,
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
            goals.ended(goal.goal_id);
            publish_status(&gripper, &goals.gripper_status);
            ended = true;
        }
        while let Ok(Some((req, r))) = follow.receive_result_request() {
            goals.follow_waiting.push((req, r.goal_id));
        }
        while let Ok(Some((req, r))) = gripper.receive_result_request() {
            goals.gripper_waiting.push((req, r.goal_id));
        }
        if let Some((req, id)) = take_cancel(&follow) {
            let canceling = match (&mut active, id) {
                (Some(a), Some(id)) if a.id == id || id == GoalId::ZERO => {
                    a.cancel = true;
                    vec![GoalInfo {
                        goal_id: a.id,
                        stamp: a.accepted,
                    }]
                }
                _ => Vec::new(),
            };
            let _ = follow.send_cancel_response(req, cancel_response(canceling));
        }
        // A gripper goal has ended by the time anyone can cancel it.
        if let Some((req, _)) = take_cancel(&gripper) {
            let _ = gripper.send_cancel_response(req, cancel_response(Vec::new()));
        }
        // The running trajectory: the waypoints whose time has come.
        if let Some(a) = active.as_mut() {
            let elapsed = a.started.elapsed().as_secs_f64() * options.speed;
            while !a.cancel
                && a.done < a.motion.len()
                && (options.speed == 0.0 || a.times[a.done] <= elapsed)
            {
                let g = sim.send(Command::Follow(vec![a.motion[a.done].clone()]));
                let _ = sim.wait(g);
                let point = JointTrajectoryPoint {
                    positions: a.motion[a.done].clone(),
                    time_from_start: super::msgs::Duration::from_secs_f64(a.times[a.done]),
                    ..Default::default()
                };
                let _ = follow.send_feedback(
                    a.id,
                    FollowJointTrajectoryFeedback {
                        header: Header::now(&ifaces.map_frame),
                        joint_names: names.clone(),
                        desired: point.clone(),
                        actual: point,
                        ..Default::default()
                    },
                );
                a.done += 1;
            }
            if a.cancel || a.done == a.motion.len() {
                let a = active.take().expect("a goal runs");
                if a.cancel {
                    goals.end_follow(a.id, GoalStatusEnum::Canceled, "cancelled");
                } else {
                    goals.end_follow(a.id, GoalStatusEnum::Succeeded, "");
                }
                publish_status(&follow, &goals.follow_status);
                ended = true;
            }
        }
        // Requests on the control channel: staged at once (a trajectory running is aborted).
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
                if let Some(a) = active.take() {
                    goals.end_follow(a.id, GoalStatusEnum::Aborted, "the simulation was restaged");
                    publish_status(&follow, &goals.follow_status);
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
        let answered = goals.answer(&follow, &gripper);
        if mirrored && (ended || staged) {
            let report = Report {
                robot: &robot.config.name,
                seq: last_seq,
                closely,
                frame_lost: matches!(look, Some(None)),
            };
            publish_truth(&mut sim, report, &goals, &truth);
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

impl Goals {
    /// Remembers that `id` ended, forgetting the oldest ended goals past `KEPT_GOALS`.
    fn ended(&mut self, id: GoalId) {
        self.ended.push_back(id);
        while self.ended.len() > KEPT_GOALS {
            if let Some(old) = self.ended.pop_front() {
                self.follow_status.remove(&old);
                self.gripper_status.remove(&old);
                self.follow_results.remove(&old);
                self.gripper_results.remove(&old);
            }
        }
    }

    fn end_follow(&mut self, id: GoalId, status: GoalStatusEnum, why: &str) {
        if let Some(s) = self.follow_status.get_mut(&id) {
            s.1 = status;
        }
        self.follow_results.insert(
            id,
            FollowJointTrajectoryResult {
                error_code: if status == GoalStatusEnum::Succeeded {
                    FollowJointTrajectoryResult::SUCCESSFUL
                } else {
                    FollowJointTrajectoryResult::INVALID_GOAL
                },
                error_string: why.to_string(),
            },
        );
        self.ended(id);
    }

    /// The results asked for whose goals have ended: whether any went out.
    fn answer(&mut self, follow: &FollowServer, gripper: &GripperServer) -> bool {
        let waiting = self.follow_waiting.len() + self.gripper_waiting.len();
        let status = |map: &BTreeMap<GoalId, (GoalInfo, GoalStatusEnum)>, id: &GoalId| {
            map.get(id).map_or(GoalStatusEnum::Unknown, |s| s.1)
        };
        self.follow_waiting
            .retain(|(req, id)| match self.follow_results.get(id) {
                Some(r) => {
                    let _ = follow.send_result(
                        *req,
                        ros2_client::action::GetResultResponse {
                            status: status(&self.follow_status, id),
                            result: r.clone(),
                        },
                    );
                    false
                }
                None => true,
            });
        self.gripper_waiting
            .retain(|(req, id)| match self.gripper_results.get(id) {
                Some(r) => {
                    let _ = gripper.send_result(
                        *req,
                        ros2_client::action::GetResultResponse {
                            status: status(&self.gripper_status, id),
                            result: *r,
                        },
                    );
                    false
                }
                None => true,
            });
        self.follow_waiting.len() + self.gripper_waiting.len() < waiting
    }
}

/// The statuses of one server's goals.
fn publish_status<G, R, F>(
    server: &ActionServer<G, R, F>,
    goals: &BTreeMap<GoalId, (GoalInfo, GoalStatusEnum)>,
) where
    G: ros2_client::Message + Clone,
    R: ros2_client::Message + Clone,
    F: ros2_client::Message,
{
    let status_list = goals
        .values()
        .map(|(info, s)| GoalStatus {
            goal_info: info.clone(),
            status: *s,
        })
        .collect();
    let _ = server.send_goal_statuses(GoalStatusArray { status_list });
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
fn publish_truth(sim: &mut SimRobot, r: Report<'_>, goals: &Goals, truth: &Publisher<StdString>) {
    let report = TruthReport {
        robot: r.robot.to_string(),
        seq: r.seq,
        ended: goals.ended.iter().copied().collect(),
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
