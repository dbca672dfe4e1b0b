//! The skills driving the simulated home over ROS 2: `sim_node::serve` (what `inteliplan sim
//! --ros2` runs) on one DDS participant, `Ros2Link` on another, on this machine's loopback. Each
//! test has its own DDS domain, so they run side by side without hearing each other.

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::common::root;
use inteliplan::adapters::bridge::{Bridge, ExecError, Skills};
use inteliplan::adapters::link::{Command, Ended, RobotLink};
use inteliplan::adapters::ros2::sim_node::{SimNodeOptions, serve};
use inteliplan::adapters::ros2::{Endpoint, Ros2Link};
use inteliplan::domain::feasibility::MotionPlanner;
use inteliplan::domain::skills::Step;
use inteliplan::domain::world::{Location, ObjectId, SiteId, World};
use inteliplan::front::script::{Script, Setup, run_on, run_scripted};
use inteliplan::motion::robot::Robot;

/// The simulated home served on its own thread.
struct Served {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<World, String>>>,
}

impl Served {
    fn start(robot: &Robot, world: &World, domain: u16, speed: f64) -> Served {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let options = SimNodeOptions {
            endpoint: Endpoint::loopback(domain),
            speed,
            seed: 0,
        };
        let thread = {
            let (robot, world, stop) = (robot.clone(), world.clone(), stop.clone());
            std::thread::spawn(move || {
                serve(
                    &robot,
                    world,
                    &options,
                    &stop,
                    Box::new(|_| {}),
                    move || {
                        let _ = ready_tx.send(());
                    },
                )
            })
        };
        ready_rx
            .recv_timeout(Duration::from_secs(10))
            .expect("the simulated robot starts");
        Served {
            stop,
            thread: Some(thread),
        }
    }

    /// Stops it: the true world it ended with.
    fn stop(mut self) -> World {
        self.stop.store(true, Ordering::SeqCst);
        self.thread
            .take()
            .unwrap()
            .join()
            .expect("the node's thread ends")
            .expect("the node served")
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn home() -> (Robot, World) {
    home_of("hsr")
}

fn home_of(name: &str) -> (Robot, World) {
    let robot = Robot::load(&root().join("robots").join(name)).unwrap();
    let world = World::load(
        &root().join("datasets/scenes/home.toml"),
        robot.config.base_radius_m,
    )
    .unwrap();
    (robot, world)
}

fn endpoint(domain: u16) -> Endpoint {
    Endpoint::loopback(domain)
}

/// Runs `steps` on `bridge` from the belief's first look, each step's reach from the planner.
fn run_steps(
    bridge: &mut Skills,
    planner: &Rc<RefCell<MotionPlanner>>,
    belief: &mut World,
    steps: &[Step],
) -> Result<(), ExecError> {
    let origin: SiteId = belief.robot.at.clone();
    for step in steps {
        let objects: Vec<ObjectId> = belief.objects.iter().map(|o| o.id.clone()).collect();
        let reach = planner.borrow_mut().table_for(belief, &objects);
        bridge.execute(belief, step, &origin, &reach)?;
        let kinds: Vec<ObjectId> = belief.kinds.iter().map(|k| k.id.clone()).collect();
        bridge.look(belief, &kinds);
    }
    Ok(())
}

fn fetch_apple() -> Vec<Step> {
    let o = ObjectId::new("apple");
    vec![
        Step::GoTo(SiteId::new("kitchen table")),
        Step::Pick(o.clone()),
        Step::GoBack,
        Step::HandOver(o),
    ]
}

#[test]
fn skills_over_ros2_do_what_they_do_in_process() {
    let (robot, world) = home();
    let (_, discovery) = parity(&robot, &world, 151);
    // Discovery on loopback: the issue's target is 1 s; a generous bound against a hang only.
    assert!(discovery < Duration::from_secs(3), "{discovery:?}");
}

/// The PR2's controllers are split (torso, right arm) and its base goes by navigation: the same
/// fetch leaves the same world, each trajectory goal names only its controller's joints, and
/// every base motion is a `NavigateToPose` goal on the map.
#[test]
fn split_controllers_and_a_navigated_base_do_what_the_whole_body_does_in_process() {
    use inteliplan::adapters::ros2::msgs::{FollowJointTrajectoryGoal, NavigateToPoseGoal};
    let (robot, world) = home_of("pr2");
    let (wire, _) = parity(&robot, &world, 158);
    let decode = |cdr: &[u8]| cdr[4..].to_vec();
    let mut goals: std::collections::BTreeMap<String, Vec<Vec<String>>> = Default::default();
    let mut navigations = Vec::new();
    for m in &wire {
        if m.type_name == "control_msgs/action/FollowJointTrajectory_Goal" {
            let g: FollowJointTrajectoryGoal =
                ros2_client::dds::rustdds::serialization::from_bytes::<_, byteorder::LittleEndian>(
                    &decode(&m.cdr),
                )
                .unwrap()
                .0;
            goals
                .entry(m.topic.clone())
                .or_default()
                .push(g.trajectory.joint_names);
        }
        if m.type_name == "nav2_msgs/action/NavigateToPose_Goal" {
            let g: NavigateToPoseGoal = ros2_client::dds::rustdds::serialization::from_bytes::<
                _,
                byteorder::LittleEndian,
            >(&decode(&m.cdr))
            .unwrap()
            .0;
            assert_eq!(m.topic, "/navigate_to_pose/goal");
            assert_eq!(g.pose.header.frame_id, "map");
            navigations.push(g.pose.to_planar());
        }
    }
    // Out to the table, back to the user: at least a navigation each way.
    assert!(navigations.len() >= 2, "{navigations:?}");
    let arm = &goals["/r_arm_controller/follow_joint_trajectory/goal"];
    assert!(!arm.is_empty());
    for names in arm {
        assert_eq!(names.len(), 7, "{names:?}");
        assert!(names.iter().all(|n| n.starts_with("r_")), "{names:?}");
    }
    for names in goals.values().flatten() {
        assert!(
            !names.iter().any(|n| n.starts_with("base_")),
            "the base goes by navigation only: {names:?}"
        );
    }
    if let Some(torso) = goals.get("/torso_controller/follow_joint_trajectory/goal") {
        assert!(
            torso.iter().all(|n| n == &["torso_lift_joint"]),
            "{torso:?}"
        );
    }
}

/// Fetches the apple in process and over ROS 2 on `domain`; asserts both leave the same world
/// (and that the belief follows it): what went over the wire, and how long discovery took.
fn parity(
    robot: &Robot,
    world: &World,
    domain: u16,
) -> (Vec<inteliplan::adapters::recording::WireMessage>, Duration) {
    let planner = Rc::new(RefCell::new(MotionPlanner::new(robot, world, None)));
    let kinds: Vec<ObjectId> = world.objects.iter().map(|o| o.id.clone()).collect();

    // In process.
    let mut local = Skills::simulated(planner.clone(), robot, world.clone(), 0);
    let mut local_belief = world.map();
    local.look(&mut local_belief, &kinds);
    run_steps(&mut local, &planner, &mut local_belief, &fetch_apple()).unwrap();
    let local_truth = local.link().truth().unwrap().clone();

    // Over ROS 2.
    let served = Served::start(robot, world, domain, 0.0);
    let started = Instant::now();
    let mut link = Ros2Link::connect(robot, &endpoint(domain)).expect("the robot is found");
    let discovery = started.elapsed();
    let tap = inteliplan::adapters::recording::WireTap::default();
    link.set_wire_tap(tap.clone());
    let mut remote = Skills::new(planner.clone(), Box::new(link));
    let mut belief = world.map();
    let first = remote.look(&mut belief, &kinds);
    assert!(
        first.iter().any(|d| d.seen.is_some()),
        "the first frame shows something"
    );
    // Detections come as positions: the bridge places them on the map from the belief.
    let apple = first.iter().find(|d| d.object.as_str() == "apple").unwrap();
    assert_eq!(
        apple.seen.as_ref().map(|(l, _)| l.clone()),
        Some(Location::On(SiteId::new("kitchen table")))
    );
    run_steps(&mut remote, &planner, &mut belief, &fetch_apple()).expect("the steps run");
    let truth = served.stop();

    let where_ = |w: &World, o: &str| {
        let o = w.object(&ObjectId::new(o)).unwrap();
        w.location_of(o)
    };
    for o in ["apple", "banana", "cola"] {
        assert_eq!(where_(&truth, o), where_(&local_truth, o), "{o}");
        assert_eq!(where_(&belief, o), where_(&truth, o), "{o} believed");
    }
    assert_eq!(
        where_(&truth, "apple"),
        Location::At(SiteId::new("user")),
        "handed over"
    );
    let b = truth.robot.base;
    let lb = local_truth.robot.base;
    assert!((b.x_m - lb.x_m).abs() < 1e-9 && (b.y_m - lb.y_m).abs() < 1e-9);
    let wire = std::mem::take(&mut *tap.lock().unwrap());
    (wire, discovery)
}

#[test]
fn a_cancelled_trajectory_stops_between_waypoints_and_says_where() {
    let (robot, world) = home();
    // Real time: a turn on the spot of 3 rad takes 3 s at 1 rad/s.
    let served = Served::start(&robot, &world, 152, 1.0);
    let mut link = Ros2Link::connect(&robot, &endpoint(152)).unwrap();
    let start = link.joint_states().positions;
    let motion: Vec<Vec<f64>> = (0..=30)
        .map(|k| {
            let mut q = start.clone();
            q[2] += 0.1 * k as f64;
            q
        })
        .collect();
    let cancel = Arc::new(AtomicBool::new(false));
    link.set_cancel_flag(cancel.clone());
    // Ctrl-C once the third waypoint is reported reached.
    {
        let cancel = cancel.clone();
        link.set_progress(Box::new(move |done, _| {
            if done >= 3 {
                cancel.store(true, Ordering::SeqCst);
            }
        }));
    }
    let goal = link.send(Command::Follow(motion));
    let ended = link.wait(goal);
    let Ended::Cancelled { at } = ended else {
        panic!("cancelled, not {ended:?}");
    };
    assert!((3..31).contains(&at), "stopped part way: {at}");
    let yaw = link.joint_states().positions[2] - start[2];
    assert!(
        yaw > 0.05 && yaw < 2.95,
        "the base turned part of the way: {yaw}"
    );
    drop(served);
}

/// A child process, killed when dropped (a failing test leaves none behind).
struct Kill(std::process::Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `inteliplan sim --ros2` as its own process on `domain`, on loopback, once it serves.
fn sim_process(domain: u16, speed: f64) -> Kill {
    sim_process_of("hsr", domain, speed)
}

/// `sim_process` for `robot`.
fn sim_process_of(robot: &str, domain: u16, speed: f64) -> Kill {
    use std::io::BufRead;
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_inteliplan"))
        .args([
            "sim",
            "--ros2",
            "--interface",
            "127.0.0.1",
            "--robot",
            robot,
            "--domain",
        ])
        .arg(domain.to_string())
        .arg("--speed")
        .arg(speed.to_string())
        .env("INTELIPLAN_ROOT", root())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("inteliplan sim starts");
    let mut child = Kill(child);
    let mut out = std::io::BufReader::new(child.0.stdout.take().unwrap());
    let mut line = String::new();
    while out.read_line(&mut line).expect("sim's output") > 0 {
        if line.contains("serving") {
            // The rest of its output is not needed (and must not fill the pipe).
            std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
            return child;
        }
        line.clear();
    }
    panic!("inteliplan sim ended before serving");
}

#[test]
fn a_simulator_killed_mid_step_is_an_execution_failure_and_a_restarted_one_goes_on() {
    let (robot, world) = home();
    let mut sim = sim_process(153, 1.0);
    let planner = Rc::new(RefCell::new(MotionPlanner::new(&robot, &world, None)));
    let link = Ros2Link::connect(&robot, &endpoint(153)).unwrap();
    let timeout = Duration::from_secs_f64(robot.config.ros2.timeout_s);
    let mut bridge = Skills::new(planner.clone(), Box::new(link));
    let mut belief = world.map();
    let kinds: Vec<ObjectId> = world.objects.iter().map(|o| o.id.clone()).collect();
    bridge.look(&mut belief, &kinds);
    // kill -9 while the drive to the table runs (it takes seconds in real time).
    let pid = sim.0.id();
    let killer = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        // SAFETY: a plain signal to our own child.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    });
    let started = Instant::now();
    let failed = run_steps(
        &mut bridge,
        &planner,
        &mut belief,
        &[Step::GoTo(SiteId::new("kitchen table"))],
    );
    killer.join().unwrap();
    let _ = sim.0.wait();
    let took = started.elapsed();
    let Err(ExecError::Stopped { why }) = failed else {
        panic!("an execution failure, not {failed:?}");
    };
    assert!(why.contains("no result"), "{why}");
    // Its timeout past the motion's end, not a hang.
    assert!(took < timeout * 4 + Duration::from_secs(20), "{took:?}");

    // The simulator started again: the session goes on.
    let sim = sim_process(153, 0.0);
    let mut fresh = world.map();
    bridge.look(&mut fresh, &kinds);
    let went = run_steps(
        &mut bridge,
        &planner,
        &mut fresh,
        &[Step::GoTo(SiteId::new("kitchen table"))],
    );
    drop(sim);
    went.expect("the restarted simulator drives");
    assert_eq!(fresh.robot.at, SiteId::new("kitchen table"));
}

const CYCLONE: &str = "cyclonedds==11.0.1";

/// Cyclone DDS on this machine's loopback only, discovering its peers by unicast.
const CYCLONE_LOOPBACK: &str = r#"<CycloneDDS><Domain Id="any"><General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces><AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>40</MaxAutoParticipantIndex><Peers><Peer Address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>"#;

/// A venv's python with Cyclone DDS's Python binding (PyPI `cyclonedds`, a wheel that brings its
/// own C library), made once under `target/`. Never shipped: only this test uses it.
fn cyclone_python() -> std::path::PathBuf {
    crate::common::venv_python("cyclonedds-venv", &[CYCLONE], "import cyclonedds.domain")
}

#[test]
fn a_cyclone_dds_participant_speaking_ros2_conventions_talks_with_the_bridge() {
    use inteliplan::adapters::ros2::wire_joint_names;
    use std::io::BufRead;
    use std::process::Stdio;
    let python = cyclone_python();
    // The peer plays a robot with one whole-body controller, the base its three joints.
    let (mut robot, _) = home();
    robot.config.ros2.controllers =
        inteliplan::motion::robot::Ros2Interfaces::default().controllers;
    robot.config.ros2.joint_names.clear();
    let names = wire_joint_names(&robot, &robot.config.ros2);
    let positions: Vec<f64> = (0..names.len()).map(|i| 0.1 * (i + 1) as f64).collect();
    let domain = 154;
    let mut peer = std::process::Command::new(python)
        .arg(root().join("tests/interop/cyclone_peer.py"))
        .arg(domain.to_string())
        .arg(serde_json::to_string(&names).unwrap())
        .arg(serde_json::to_string(&positions).unwrap())
        .env("CYCLONEDDS_URI", CYCLONE_LOOPBACK)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("the Cyclone DDS peer starts");
    let stdout = peer.stdout.take().unwrap();
    let _peer = Kill(peer);
    let mut link = Ros2Link::join(&robot, &endpoint(domain)).unwrap();

    // Its joint states come in, by name.
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let got = link.joint_states().positions;
        if got
            .iter()
            .zip(&positions)
            .all(|(a, b)| (a - b).abs() < 1e-12)
        {
            break;
        }
        assert!(
            Instant::now() < until,
            "no joint states from the peer: {got:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // Its detection: the apple's box centre in the map frame, 4 cm above its bottom.
    let frame = link.detections(&[ObjectId::new("apple"), ObjectId::new("banana")]);
    let (_, p) = frame[0].seen.clone().expect("the peer's apple is seen");
    assert!((p[0] + 0.3).abs() < 1e-9 && (p[1] - 0.1).abs() < 1e-9 && (p[2] - 0.76).abs() < 1e-9);
    assert!(frame[1].seen.is_none(), "nothing reported the banana");

    // A trajectory goal goes to it on the action's send_goal service.
    let mut second = positions.clone();
    second[2] += 0.5;
    let goal = link.send(Command::Follow(vec![positions.clone(), second.clone()]));
    let ended = link.wait(goal);
    let Ended::Aborted(why) = ended else {
        panic!("the peer never answers goals, but: {ended:?}");
    };
    assert!(why.contains("did not answer"), "{why}");
    let mut line = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .expect("the peer reports");
    let got: serde_json::Value = serde_json::from_str(&line).expect("JSON from the peer");
    assert_eq!(got["joint_names"], serde_json::json!(names), "{line}");
    assert_eq!(
        got["points"],
        serde_json::json!([positions, second]),
        "{line}"
    );
    assert_eq!(got["frame_id"], "map");
    // Timed at the interface's speed: half a radian at 1 rad/s.
    let t = got["times"][1].as_f64().unwrap();
    assert!(
        (t - 0.5 / robot.config.ros2.max_speed_rad_s).abs() < 1e-6,
        "{t}"
    );
}

/// What each turn of a script's run printed, by line.
fn transcripts(report: &inteliplan::front::script::Report) -> Vec<(usize, Vec<String>)> {
    report
        .turns
        .iter()
        .map(|t| (t.line, t.transcript.clone()))
        .collect()
}

/// One simulator process per robot the scripts use, on domains from `first`.
fn simulators(scripts: &[Script], first: u16) -> std::collections::BTreeMap<String, (Kill, u16)> {
    let robots: std::collections::BTreeSet<&str> =
        scripts.iter().map(|s| s.robot.as_str()).collect();
    robots
        .into_iter()
        .zip(first..)
        .map(|(r, d)| (r.to_string(), (sim_process_of(r, d, 0.0), d)))
        .collect()
}

#[test]
fn the_dialogue_scripts_pass_with_the_simulator_in_another_process() {
    let root = root();
    let scripts: Vec<Script> = crate::dialogue_scripts::scripts()
        .into_iter()
        .filter(|s| s.has_answers())
        .collect();
    let sims = simulators(&scripts, 160);
    let in_process = Setup::new(&root);
    let mut ran = 0;
    for script in &scripts {
        let over_ros2 = Setup {
            ros2: Some(endpoint(sims[&script.robot].1)),
            ..Setup::new(&root)
        };
        let report = run_scripted(script, &over_ros2).unwrap_or_else(|e| panic!("{e}"));
        print!("{}", report.render());
        assert!(report.passed(), "{}", report.render());
        // Each turn said and did what it does in process (the camera's noise too).
        let local = run_scripted(script, &in_process).unwrap();
        assert_eq!(transcripts(&report), transcripts(&local));
        assert!(report.score().1 > 0, "{}", script.path.display());
        ran += 1;
    }
    assert!(ran >= 8);
}

#[test]
fn the_model_in_the_loop_scripts_run_with_the_simulator_in_another_process() {
    let mut model = crate::common::embedded_runtime();
    let root = root();
    let scripts: Vec<Script> = crate::dialogue_scripts::scripts()
        .into_iter()
        .filter(|s| !s.has_answers())
        .collect();
    let sims = simulators(&scripts, 170);
    let mut ran = 0;
    for script in &scripts {
        let setup = Setup {
            ros2: Some(endpoint(sims[&script.robot].1)),
            ..Setup::new(&root)
        };
        let (report, m) = run_on(script, &setup, model).unwrap_or_else(|e| panic!("{e}"));
        // The same model on the same prompts: the same answers as in process.
        let (local, m) = run_on(script, &Setup::new(&root), m).unwrap();
        model = m;
        print!("{}", report.render());
        assert_eq!(report.errors(), 0, "{}", report.render());
        assert_eq!(transcripts(&report), transcripts(&local));
        let (met, all) = report.score();
        println!("{} over ROS 2: accuracy {met}/{all}", script.path.display());
        ran += 1;
    }
    assert!(ran >= 1);
}

#[test]
fn a_script_is_refused_where_no_simulator_or_another_robot_serves() {
    let root = root();
    let script = crate::dialogue_scripts::scripts()
        .into_iter()
        .find(|s| s.has_answers() && s.robot == "hsr")
        .unwrap();
    // Nobody on the domain.
    let nobody = Setup {
        ros2: Some(endpoint(180)),
        ..Setup::new(&root)
    };
    let e = run_scripted(&script, &nobody).unwrap_err().to_string();
    assert!(e.contains("no ROS 2 robot answered"), "{e}");
    // A PR2 where the script needs an HSR: it serves other controllers.
    let _pr2 = sim_process_of("pr2", 181, 0.0);
    let wrong = Setup {
        ros2: Some(endpoint(181)),
        ..Setup::new(&root)
    };
    let e = run_scripted(&script, &wrong).unwrap_err().to_string();
    assert!(
        e.contains("no action servers for arm_trajectory_controller"),
        "{e}"
    );
}

/// An independent reader of ROS 2 data in MCAP: Foxglove's `mcap-ros2-support` (it parses the
/// `ros2msg` schemas and decodes the CDR itself), for this test only.
const ROS2_READER: [&str; 2] = ["mcap==1.6.0", "mcap-ros2-support==0.6.0"];

#[test]
fn a_session_over_ros2_records_what_went_over_the_wire_as_ros2_data() {
    let (robot, _) = home();
    let seen = record_and_decode(
        "hsr",
        157,
        &[
            (
                "/arm_trajectory_controller/follow_joint_trajectory/goal",
                "control_msgs/action/FollowJointTrajectory_Goal",
            ),
            (
                "/arm_trajectory_controller/follow_joint_trajectory/feedback",
                "control_msgs/action/FollowJointTrajectory_Feedback",
            ),
            (
                "/arm_trajectory_controller/follow_joint_trajectory/result",
                "control_msgs/action/FollowJointTrajectory_Result",
            ),
            (
                "/omni_base_controller/follow_joint_trajectory/goal",
                "control_msgs/action/FollowJointTrajectory_Goal",
            ),
            (
                "/gripper_controller/gripper_cmd/goal",
                "control_msgs/action/GripperCommand_Goal",
            ),
            (
                "/gripper_controller/gripper_cmd/result",
                "control_msgs/action/GripperCommand_Result",
            ),
        ],
    );
    let names = wire_names(&robot);
    assert_eq!(
        seen["/arm_trajectory_controller/follow_joint_trajectory/goal"]["joints"],
        serde_json::json!(names[3..])
    );
    assert_eq!(
        seen["/omni_base_controller/follow_joint_trajectory/goal"]["joints"],
        serde_json::json!(["odom_x", "odom_y", "odom_t"])
    );
}

/// The PR2's navigation goals and results are recorded and decoded as nav2 data too.
#[test]
fn a_navigated_base_s_goals_are_recorded_as_nav2_data() {
    let seen = record_and_decode(
        "pr2",
        159,
        &[
            (
                "/navigate_to_pose/goal",
                "nav2_msgs/action/NavigateToPose_Goal",
            ),
            (
                "/navigate_to_pose/result",
                "nav2_msgs/action/NavigateToPose_Result",
            ),
            (
                "/r_arm_controller/follow_joint_trajectory/goal",
                "control_msgs/action/FollowJointTrajectory_Goal",
            ),
            (
                "/r_gripper_controller/gripper_cmd/goal",
                "control_msgs/action/GripperCommand_Goal",
            ),
        ],
    );
    assert_eq!(seen["/navigate_to_pose/goal"]["frame"], "map", "{seen}");
    assert_eq!(seen["/navigate_to_pose/result"]["error_code"], 0, "{seen}");
}

/// A one-turn chat ("bring me the apple") with `robot` over ROS 2 on `domain`, recorded: asserts
/// every ROS 2 channel has a `ros2msg` schema and `cdr` messages, the channels `expected` (topic,
/// type) and the robot's topics are there, and Foxglove's decoder reads every message; what it
/// read, by topic.
fn record_and_decode(robot: &str, domain: u16, expected: &[(&str, &str)]) -> serde_json::Value {
    use inteliplan::adapters::llm::ScriptedModel;
    use inteliplan::adapters::recording::WireTap;
    use inteliplan::agent::{Agent, AgentConfig, Outcome};
    use inteliplan::domain::prompt::PromptBook;

    let (robot, world) = home_of(robot);
    let served = Served::start(&robot, &world, domain, 0.0);
    let mut link = Ros2Link::connect(&robot, &endpoint(domain)).unwrap();
    let tap = WireTap::default();
    link.set_wire_tap(tap.clone());
    let planner = MotionPlanner::new(&robot, &world, None);
    let prompts = PromptBook::load(&root().join("prompts")).unwrap();
    let model = ScriptedModel::new([" apple to user."]);
    let config = AgentConfig::default();
    let mut agent = Agent::on_link(world, model, prompts, config, planner, Box::new(link));
    agent.set_wire_tap(tap);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ros2.mcap");
    agent
        .record_to(&path, &crate::common::session_info(0), false)
        .unwrap();
    let mut events = crate::common::Recorder::default();
    let out = agent.handle("bring me the apple", &mut events).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{:?}", events.lines);
    agent.stop_recording().unwrap().unwrap();
    drop(agent);
    served.stop();

    // The ROS 2 channels: ros2msg schemas, cdr messages; the session's own channels stay.
    let bytes = std::fs::read(&path).unwrap();
    let mut topics: std::collections::BTreeMap<String, (String, usize)> = Default::default();
    let mut joint_state = None;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        if m.channel.message_encoding == "cdr" {
            assert_eq!(schema.encoding, "ros2msg", "{}", m.channel.topic);
            if m.channel.topic == "/joint_states" && joint_state.is_none() {
                joint_state = Some(m.data.to_vec());
            }
        } else {
            assert_eq!(m.channel.message_encoding, "json");
        }
        let e = topics
            .entry(m.channel.topic.clone())
            .or_insert((schema.name.clone(), 0));
        e.1 += 1;
    }
    let always = [
        ("/joint_states", "sensor_msgs/msg/JointState"),
        ("/tf", "tf2_msgs/msg/TFMessage"),
        ("/detections", "vision_msgs/msg/Detection3DArray"),
        ("/turn", "inteliplan.Turn"),
    ];
    for &(topic, ty) in always.iter().chain(expected) {
        let got = topics
            .get(topic)
            .unwrap_or_else(|| panic!("{topic}: {topics:?}"));
        assert_eq!(got.0, ty, "{topic}");
        assert!(got.1 > 0);
    }
    // Our own reading of one: the encapsulation header, then the JointState as sent.
    let js = joint_state.unwrap();
    assert_eq!(&js[..4], &[0, 1, 0, 0]);
    let m: inteliplan::adapters::ros2::msgs::JointState =
        ros2_client::dds::rustdds::serialization::from_bytes::<_, byteorder::LittleEndian>(
            &js[4..],
        )
        .unwrap()
        .0;
    assert_eq!(m.name, wire_names(&robot));

    // An independent reader decodes every ROS 2 message from its schema alone.
    let python =
        crate::common::venv_python("mcap-ros2-venv", &ROS2_READER, "import mcap_ros2.decoder");
    let script = r#"
import json, sys
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
seen = {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    for schema, channel, message, decoded in reader.iter_decoded_messages(
        topics=[t for t in sys.argv[2:]]
    ):
        s = seen.setdefault(channel.topic, {"count": 0})
        s["count"] += 1
        if channel.topic == "/joint_states":
            s["name"] = list(decoded.name)
        if channel.topic.endswith("follow_joint_trajectory/goal"):
            s["points"] = len(decoded.trajectory.points)
            s["joints"] = list(decoded.trajectory.joint_names)
        if channel.topic.endswith("navigate_to_pose/goal"):
            s["frame"] = decoded.pose.header.frame_id
        if channel.topic.endswith("navigate_to_pose/result"):
            s["error_code"] = decoded.error_code
        if channel.topic == "/detections":
            s["classes"] = sorted(set(s.get("classes", [])) | {r.hypothesis.class_id for d in decoded.detections for r in d.results})
print(json.dumps(seen))
"#;
    let ros_topics: Vec<&String> = topics
        .iter()
        .filter(|(_, (ty, _))| ty.contains("/msg/") || ty.contains("/action/"))
        .map(|(t, _)| t)
        .collect();
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .arg(&path)
        .args(&ros_topics)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for t in &ros_topics {
        assert_eq!(
            seen[t.as_str()]["count"].as_u64(),
            Some(topics[*t].1 as u64),
            "{t}: {seen}"
        );
    }
    let names = wire_names(&robot);
    assert_eq!(seen["/joint_states"]["name"], serde_json::json!(names));
    assert!(
        seen["/detections"]["classes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|c| c == "apple"),
        "{seen}"
    );
    seen
}

fn wire_names(robot: &Robot) -> Vec<String> {
    inteliplan::adapters::ros2::wire_joint_names(robot, &robot.config.ros2)
}

/// Ctrl-C while the PR2's base is on its way cancels the navigation: the base stops part way.
#[test]
fn a_cancelled_navigation_stops_the_base_part_way() {
    let (robot, world) = home_of("pr2");
    // Real time: 1.5 m at 0.3 m/s takes 5 s.
    let served = Served::start(&robot, &world, 162, 1.0);
    let mut link = Ros2Link::connect(&robot, &endpoint(162)).unwrap();
    let start = link.joint_states().positions;
    let mut there = start.clone();
    there[0] += 1.5;
    let cancel = Arc::new(AtomicBool::new(false));
    link.set_cancel_flag(cancel.clone());
    let goal = link.send(Command::Follow(vec![there]));
    std::thread::sleep(Duration::from_millis(1500));
    cancel.store(true, Ordering::SeqCst);
    let ended = link.wait(goal);
    assert!(
        matches!(ended, Ended::Cancelled { .. }),
        "cancelled, not {ended:?}"
    );
    let moved = link.joint_states().positions[0] - start[0];
    assert!(
        moved > 0.05 && moved < 1.45,
        "the base went part of the way: {moved}"
    );
    drop(served);
}
