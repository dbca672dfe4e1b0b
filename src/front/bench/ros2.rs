//! `inteliplan bench ros2`: what the ROS 2 bridge costs on loopback. Discovery: from a new
//! `Ros2Link` to the robot found (its action servers matched and its first joint states in),
//! each start on a fresh DDS domain with the simulated home served there (`sim_node::serve`, speed
//! 0: every motion at once). Per step: the same rounds of steps (to the kitchen table, pick the
//! apple, put it down, back) with the look that follows each, run on the skills over the
//! in-process simulated home (the anchor) and over ROS 2; the overhead is each step's time over
//! ROS 2 less the same step's in process. Prints medians and p95; never asserts times.

use std::cell::RefCell;
use std::path::Path;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};

use crate::adapters::bridge::{Bridge, Skills};
use crate::adapters::ros2::sim_node::{SimNodeOptions, serve};
use crate::adapters::ros2::{Endpoint, Ros2Link};
use crate::domain::feasibility::MotionPlanner;
use crate::domain::skills::Step;
use crate::domain::world::{ObjectId, SiteId, World};
use crate::motion::robot::Robot;

use super::{median, percentile};

pub struct Ros2BenchArgs<'a> {
    pub root: &'a Path,
    pub robot: &'a str,
    /// Discovery measurements, each on its own domain from `domain` on.
    pub starts: usize,
    /// Rounds of four steps.
    pub rounds: usize,
    pub domain: u16,
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
pub struct Ros2Report {
    pub robot: String,
    pub discovery_secs: Vec<f64>,
    pub discovery_p50_secs: f64,
    pub steps: usize,
    pub in_process_step_p50_ms: f64,
    pub ros2_step_p50_ms: f64,
    pub overhead_p50_ms: f64,
    pub overhead_p95_ms: f64,
}

/// The simulated home served on a thread until dropped.
struct Served {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Result<World, String>>>,
}

impl Served {
    fn start(robot: &Robot, world: &World, domain: u16) -> anyhow::Result<Served> {
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::channel();
        let options = SimNodeOptions {
            endpoint: Endpoint::loopback(domain),
            speed: 0.0,
            seed: 0,
        };
        let (robot, world, flag) = (robot.clone(), world.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            serve(
                &robot,
                world,
                &options,
                &flag,
                Box::new(|_| {}),
                move || {
                    let _ = tx.send(());
                },
            )
        });
        if rx.recv_timeout(Duration::from_secs(30)).is_err() {
            stop.store(true, Ordering::SeqCst);
            let why = thread.join().ok().and_then(|r| r.err());
            bail!(
                "the simulated robot did not start: {}",
                why.unwrap_or_default()
            );
        }
        Ok(Served {
            stop,
            thread: Some(thread),
        })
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

/// Times each step of `rounds` rounds, and the look after it, on `bridge`.
fn time_steps(
    bridge: &mut Skills,
    planner: &Rc<RefCell<MotionPlanner>>,
    map: &World,
    rounds: usize,
) -> anyhow::Result<Vec<f64>> {
    let kinds: Vec<ObjectId> = map.kinds.iter().map(|k| k.id.clone()).collect();
    let mut belief = map.clone();
    bridge.look(&mut belief, &kinds);
    let origin = belief.robot.at.clone();
    let apple = ObjectId::new("apple");
    let steps = [
        Step::GoTo(SiteId::new("kitchen table")),
        Step::Pick(apple.clone()),
        Step::Place(apple),
        Step::GoBack,
    ];
    let mut times = Vec::new();
    for _ in 0..rounds {
        for step in &steps {
            let objects: Vec<ObjectId> = belief.objects.iter().map(|o| o.id.clone()).collect();
            let reach = planner.borrow_mut().table_for(&belief, &objects);
            let t = Instant::now();
            bridge
                .execute(&mut belief, step, &origin, &reach)
                .with_context(|| format!("{step}"))?;
            bridge.look(&mut belief, &kinds);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(times)
}

pub fn ros2(args: &Ros2BenchArgs<'_>) -> anyhow::Result<Ros2Report> {
    let robot =
        crate::motion::robot::load_named(args.root, args.robot).map_err(anyhow::Error::msg)?;
    let world = World::load(
        &args.root.join("datasets/scenes/home.toml"),
        robot.config.base_radius_m,
    )?;
    let mut discovery = Vec::new();
    for k in 0..args.starts.max(1) {
        let domain = args.domain + k as u16;
        let _served = Served::start(&robot, &world, domain)?;
        let t = Instant::now();
        let link =
            Ros2Link::connect(&robot, &Endpoint::loopback(domain)).map_err(anyhow::Error::msg)?;
        discovery.push(t.elapsed().as_secs_f64());
        drop(link);
    }
    let planner = Rc::new(RefCell::new(MotionPlanner::new(
        &robot,
        &world,
        crate::domain::feasibility::cache_dir().as_deref(),
    )));
    let map = world.map();
    let mut local = Skills::simulated(planner.clone(), &robot, world.clone(), 0);
    let local_times = time_steps(&mut local, &planner, &map, args.rounds)?;
    let domain = args.domain + args.starts.max(1) as u16;
    let _served = Served::start(&robot, &world, domain)?;
    let link =
        Ros2Link::connect(&robot, &Endpoint::loopback(domain)).map_err(anyhow::Error::msg)?;
    let mut remote = Skills::new(planner.clone(), Box::new(link));
    let remote_times = time_steps(&mut remote, &planner, &map, args.rounds)?;
    let overhead: Vec<f64> = remote_times
        .iter()
        .zip(&local_times)
        .map(|(r, l)| r - l)
        .collect();
    let report = Ros2Report {
        robot: robot.config.name.clone(),
        discovery_p50_secs: median(&discovery),
        discovery_secs: discovery,
        steps: overhead.len(),
        in_process_step_p50_ms: median(&local_times),
        ros2_step_p50_ms: median(&remote_times),
        overhead_p50_ms: median(&overhead),
        overhead_p95_ms: percentile(&overhead, 95.0),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "ROS 2 bridge on loopback ({}, the simulated home served on another DDS participant)",
            report.robot
        );
        println!(
            "  discovery: p50 {:.3} s over {} starts (target ≤ 1 s)",
            report.discovery_p50_secs,
            report.discovery_secs.len()
        );
        println!(
            "  per step with its look: in process p50 {:.2} ms, over ROS 2 p50 {:.2} ms",
            report.in_process_step_p50_ms, report.ros2_step_p50_ms
        );
        println!(
            "  overhead per step (ROS 2 − in process, {} steps): p50 {:.2} ms, p95 {:.2} ms (target ≤ 5 ms p50)",
            report.steps, report.overhead_p50_ms, report.overhead_p95_ms
        );
    }
    Ok(report)
}
