//! Bridge: the skill layer. `Skills` turns each step into motions — base paths, whole-body
//! trajectories, gripper commands — with the motion planner and the robot's belief (the agent's
//! world), sends them over the robot seam (`adapters::link::RobotLink`: the simulated home,
//! `adapters::sim::SimRobot`, or a real robot) and updates the belief from what comes back: the
//! joint states (where the base is), the gripper (whether it holds something) and the step's
//! result (where a put-down object went, how far a drawer moved).
//!
//! Each step is checked against the belief before it runs: a step whose precondition fails is
//! refused and nothing moves. Must not print.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fmt;
use std::rc::Rc;
use std::sync::Arc;

use crate::adapters::link::{Command, Ended, RobotLink};
use crate::adapters::vision::Detection;
use crate::common::geometry::{Pose2, dist_xy};
use crate::domain::feasibility::MotionPlanner;
use crate::domain::skills::{self, PlanState, ReachTable, Step, Violation};
use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, World};
use crate::motion::graph::PathPlan;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExecError {
    #[error("{0}")]
    Precondition(#[from] Violation),
    /// `place`: where it was to go ("on the kitchen table", "in the drawer").
    #[error("there is no free spot for the {object} {place}")]
    NoFreeSpot { object: ObjectId, place: String },
    /// Every free spot on the surface would put `blocked` (or the object itself) out of reach.
    #[error(
        "every free spot for the {object} on the {place} would put the {blocked} out of my reach"
    )]
    WouldBlock {
        object: ObjectId,
        place: SiteId,
        blocked: ObjectId,
    },
    #[error("the {container} is full: the {object} would stick out of it")]
    Full { object: ObjectId, container: SiteId },
    #[error("I cannot put the {object} down there: {why}")]
    CannotPlace { object: ObjectId, why: String },
    #[error("I cannot {verb} the {drawer}: {why}")]
    CannotSlide {
        verb: &'static str,
        drawer: DrawerId,
        why: String,
    },
    /// The hand closed and came back empty; `motion` is what the arm did.
    #[error("the {object} slipped out of my gripper")]
    Slipped { object: ObjectId, motion: Motion },
    /// The robot did not finish a motion (it was stopped, or gave up).
    #[error("I stopped: {why}")]
    Stopped { why: String },
    /// A close look where the object was said or seen to be did not find it (`place`: "in the
    /// drawer", "on the kitchen table").
    #[error("I don't see the {object} {place}")]
    NotThere { object: ObjectId, place: String },
}

impl ExecError {
    /// What the robot moved through before the step failed (empty when it did not move).
    pub fn motion(&self) -> &[Vec<f64>] {
        match self {
            Self::Slipped { motion, .. } => motion,
            _ => &[],
        }
    }
}

/// Faults injected into the simulated gripper: grasps that fail.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct GripperFaults {
    /// How many of the next grasps of each object slip.
    pub slips: BTreeMap<ObjectId, u32>,
}

impl GripperFaults {
    /// Applies `slip OBJECT [N]` (the next N grasps of the object fail, 1 by default) or
    /// `clear`. Returns what now holds, or why the command was not understood.
    pub fn apply(&mut self, command: &str, world: &World) -> Result<String, String> {
        let words: Vec<&str> = command.split_whitespace().collect();
        match words.as_slice() {
            ["slip", rest @ ..] => {
                let (count, name) = match rest.split_last() {
                    Some((n, name)) if n.parse::<u32>().is_ok() => {
                        (n.parse::<u32>().unwrap_or(1), name)
                    }
                    // A count, but not one of grasps: "slip apple -5", "slip apple 2.5".
                    Some((n, name)) if !name.is_empty() && n.parse::<f64>().is_ok() => {
                        return Err(format!(
                            "\"{n}\" is not a number of grasps: say how many of the next grasps of the {} should slip (0 to 1000), e.g. slip {} 2",
                            name.join(" "),
                            name.join(" ")
                        ));
                    }
                    _ => (1, rest),
                };
                if count > 1000 {
                    return Err(format!(
                        "{count} grasps is more than I count (at most 1000)"
                    ));
                }
                let o = world.object_named(&name.join(" "), "slip apple")?;
                if count == 0 {
                    self.slips.remove(&o);
                    return Ok(format!("grasps of the {o} hold again"));
                }
                self.slips.insert(o.clone(), count);
                Ok(if count == 1 {
                    format!("the next grasp of the {o} will slip")
                } else {
                    format!("the next {count} grasps of the {o} will slip")
                })
            }
            ["clear"] | ["none"] => {
                self.slips.clear();
                Ok("no faults".into())
            }
            _ => Err(format!(
                "unknown gripper fault \"{command}\"; try: slip OBJECT [N], clear"
            )),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.slips.is_empty()
    }

    /// Whether this grasp of `o` slips (and one fewer will).
    pub(crate) fn slips(&mut self, o: &ObjectId) -> bool {
        let Some(n) = self.slips.get_mut(o) else {
            return false;
        };
        *n -= 1;
        if *n == 0 {
            self.slips.remove(o);
        }
        true
    }
}

impl fmt::Display for GripperFaults {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.is_empty() {
            return f.write_str("none");
        }
        let parts: Vec<String> = self
            .slips
            .iter()
            .map(|(o, n)| {
                if *n == 1 {
                    format!("the next grasp of the {o} slips")
                } else {
                    format!("the next {n} grasps of the {o} slip")
                }
            })
            .collect();
        f.write_str(&parts.join(", "))
    }
}

/// The configurations of the motion chain a step moved through, in order (empty for a step
/// that moves nothing).
pub use crate::adapters::link::Motion;

/// Something that carries out steps on a robot, and reaches that robot's sensors.
pub trait Bridge {
    /// Runs one step, updating `world` — the robot's belief — from what the robot reports.
    /// `origin` is the target of `go back`; `reach` is the motion planner's answer for the
    /// objects as they were when the plan was made.
    fn execute(
        &mut self,
        world: &mut World,
        step: &Step,
        origin: &SiteId,
        reach: &ReachTable,
    ) -> Result<Motion, ExecError>;

    /// The robot behind it.
    fn link(&self) -> &dyn RobotLink;
    fn link_mut(&mut self) -> &mut dyn RobotLink;

    /// What the camera sees now of `targets`, and the belief `world` updated from it
    /// (`believe`).
    fn look(&mut self, world: &mut World, targets: &[ObjectId]) -> Vec<Detection> {
        let mut frame = self.link_mut().detections(targets);
        believe(world, &frame, self.link());
        if !self.link().places_detections() {
            place_on_map(world, &mut frame);
        }
        frame
    }

    /// A close look for `o` (`RobotLink::look_closely`), believed when it is seen: whether it
    /// was.
    fn peek_closely(&mut self, world: &mut World, o: &ObjectId) -> bool {
        let seen = self.link_mut().look_closely(o);
        let found = seen.seen.is_some();
        if found {
            believe(world, std::slice::from_ref(&seen), self.link());
        }
        found
    }

    /// The gripper faults this bridge can be given, if it is a simulation.
    fn faults_mut(&mut self) -> Option<&mut GripperFaults> {
        self.link_mut().gripper_faults_mut()
    }
}

/// The location on the map of each object `frame` saw, from the belief just updated with it
/// (for a robot whose detector reports only positions).
fn place_on_map(world: &World, frame: &mut [Detection]) {
    for d in frame {
        if let (Some((loc, _)), Some(o)) = (d.seen.as_mut(), world.object(&d.object)) {
            *loc = world.location_of(o);
        }
    }
}

/// How far from where an object is believed to be a sighting of it may be and still be taken
/// for the same place (the camera's noise is 1 cm per axis): farther, and it has moved.
const SAME_PLACE_M: f64 = 0.05;
/// How far above or below a surface a sighting's bottom may be and still be taken as standing
/// on it.
const ON_SURFACE_M: f64 = 0.05;

/// Updates the belief `world` from one camera frame: an object seen is believed where it was
/// measured, standing on the surface under it (a measurement within `SAME_PLACE_M` of where it
/// is believed is averaged in, `World::seen_again`; one where the person only said it is
/// replaces the guess); an object believed where the camera would see it now
/// (`RobotLink::could_see`) but not seen is no longer believed there, unless the person said it
/// is there (a close look decides that). A lost frame (too dark) changes nothing, nor does
/// anything about the object in the hand or inside a drawer believed closed.
pub fn believe(world: &mut World, frame: &[Detection], link: &dyn RobotLink) {
    if frame
        .iter()
        .any(|d| d.unseen == Some(crate::adapters::vision::Unseen::Dark))
    {
        return;
    }
    for d in frame {
        if world.robot.holding.as_ref() == Some(&d.object) || world.kind(&d.object).is_none() {
            continue;
        }
        match &d.seen {
            Some((_, p)) => {
                let mut p = *p;
                p[2] = surface_under(world, &d.object, p).unwrap_or(p[2]);
                // Where the person said it is was a guess: the measurement replaces it.
                let same = !world.told.contains(&d.object)
                    && world.object(&d.object).is_some_and(|o| {
                        dist_xy([o.position[0], o.position[1]], [p[0], p[1]]) < SAME_PLACE_M
                            && (o.position[2] - p[2]).abs() < SAME_PLACE_M
                    });
                if same {
                    world.seen_again(&d.object, p);
                } else {
                    world.believe_seen(&d.object, p);
                }
            }
            // What the person said stands until a close look (`Skills` before a pick).
            None if world.told.contains(&d.object) => {}
            None => {
                let Some(o) = world.object(&d.object) else {
                    continue;
                };
                let on = match world.location_of(o) {
                    Location::In(dr) if !world.drawer(&dr).is_some_and(|x| x.is_open()) => {
                        continue;
                    }
                    _ => world.furniture_holding(o).map(|f| f.id.clone()),
                };
                let centre = [
                    o.position[0],
                    o.position[1],
                    o.position[2] + o.size_m[2] / 2.0,
                ];
                let visible = match &on {
                    Some(f) => link.could_see(world, centre, f),
                    None => None,
                };
                if visible == Some(true) {
                    world.forget(&d.object);
                }
            }
        }
    }
}

/// The height of the surface an object `o` seen with its bottom at `p` stands on: a top, an
/// open drawer's floor, a container's floor or the top of another object believed under it,
/// whichever is nearest within `ON_SURFACE_M`.
fn surface_under(world: &World, o: &ObjectId, p: [f64; 3]) -> Option<f64> {
    let xy = [p[0], p[1]];
    let drawers = world
        .drawers
        .iter()
        .map(|d| world.drawer_box(d))
        .filter(|b| b.contains_xy(xy, 1e-6))
        .map(|b| b.min[2]);
    let furniture = world
        .furniture
        .iter()
        .map(|f| f.support())
        .filter(|b| b.contains_xy(xy, 1e-6))
        .map(|b| b.min[2]);
    let objects = world
        .objects
        .iter()
        .filter(|x| &x.id != o && world.robot.holding.as_ref() != Some(&x.id))
        .filter(|x| (0..2).all(|i| (x.position[i] - p[i]).abs() < x.size_m[i] / 2.0))
        .map(|x| x.position[2] + x.size_m[2]);
    drawers
        .chain(furniture)
        .chain(objects)
        .filter(|h| (h - p[2]).abs() < ON_SURFACE_M)
        .min_by(|a, b| (a - p[2]).abs().total_cmp(&(b - p[2]).abs()))
}

/// The skills on a robot. A pick runs the motion planner from where the robot stands: the base
/// ends where the planned whole-body path puts it, and a pick with no collision-free path fails
/// (nothing moves).
pub struct Skills {
    planner: Rc<RefCell<MotionPlanner>>,
    link: Box<dyn RobotLink>,
    /// Waypoints of the last planned motion (for progress reports and recordings).
    pub last_motion: Option<Arc<PathPlan>>,
}

impl Skills {
    pub fn new(planner: Rc<RefCell<MotionPlanner>>, link: Box<dyn RobotLink>) -> Self {
        Self {
            planner,
            link,
            last_motion: None,
        }
    }

    /// The skills on `robot` in the simulated home `world` (its camera's noise drawn from `seed`).
    pub fn simulated(
        planner: Rc<RefCell<MotionPlanner>>,
        robot: &crate::motion::robot::Robot,
        world: World,
        seed: u64,
    ) -> Self {
        Self::new(
            planner,
            Box::new(crate::adapters::sim::SimRobot::new(robot, world, seed)),
        )
    }

    /// Looks closely for `o` where the belief has it (where the person said it is): believed where
    /// it is seen, or forgotten and the step fails.
    fn look_closely(&mut self, world: &mut World, o: &ObjectId) -> Result<(), ExecError> {
        if self.peek_closely(world, o) {
            return Ok(());
        }
        let place = match world.object(o).map(|x| world.location_of(x)) {
            Some(Location::On(s)) => format!("on the {s}"),
            Some(Location::In(d)) => format!("in the {d}"),
            Some(Location::Inside(c)) => format!("in the {c}"),
            _ => "where I was told".to_string(),
        };
        world.forget(o);
        Err(ExecError::NotThere {
            object: o.clone(),
            place,
        })
    }

    /// Sends one command and waits for it to end.
    fn run(&mut self, command: Command) -> Result<(), ExecError> {
        let goal = self.link.send(command);
        match self.link.wait(goal) {
            Ended::Done => Ok(()),
            Ended::Cancelled { at } => Err(ExecError::Stopped {
                why: format!("the motion was cancelled after {at} waypoints"),
            }),
            Ended::Aborted(why) => Err(ExecError::Stopped { why }),
        }
    }

    /// Follows `motion`, then believes the base is where the joint states say.
    fn follow(&mut self, world: &mut World, motion: &[Vec<f64>]) -> Result<(), ExecError> {
        if motion.is_empty() {
            return Ok(());
        }
        let sent = self.run(Command::Follow(motion.to_vec()));
        let p = self.link.joint_states().positions;
        if p.len() >= 3 {
            world.robot.base = Pose2::new(p[0], p[1], p[2]);
        }
        sent
    }

    /// Out along `out`, the gripper command at its end, and back the same way: the motion.
    fn out_and_back(
        &mut self,
        world: &mut World,
        out: &[Vec<f64>],
        at_end: Command,
    ) -> Result<Motion, ExecError> {
        self.follow(world, out)?;
        self.run(at_end)?;
        let back: Motion = out.iter().rev().cloned().collect();
        self.follow(world, &back)?;
        Ok(there_and_back(out))
    }
}

/// Objects standing closer than this (centre to centre) collide.
const OBJECT_CLEARANCE_M: f64 = 0.1;
/// How far behind a surface's front edge the robot puts things down.
const PLACE_DEPTH_M: f64 = 0.15;

impl Bridge for Skills {
    fn execute(
        &mut self,
        world: &mut World,
        step: &Step,
        origin: &SiteId,
        reach: &ReachTable,
    ) -> Result<Motion, ExecError> {
        if let Step::Pick(o) = step
            && world.told.contains(o)
        {
            self.look_closely(world, o)?;
        }
        let state = PlanState::new(world.symbolic(), origin.clone());
        // A pick is judged by the motion planner from where the robot is now (what moved since
        // the plan was made may have cleared the way, or blocked it), not by the plan-time table.
        let mut planned = None;
        let fresh;
        let reach = match step {
            Step::Pick(o) => {
                let r = self.planner.borrow_mut().reach(world, o);
                fresh = ReachTable {
                    entries: [(o.clone(), r.as_ref().map(|r| r.cost).map_err(Clone::clone))].into(),
                    ..ReachTable::default()
                };
                planned = r.ok();
                &fresh
            }
            _ => reach,
        };
        skills::check(step, &state, world, reach)?;
        let motion;
        match step {
            Step::GoTo(_) | Step::GoBack => {
                let site = if let Step::GoTo(s) = step { s } else { origin };
                let goal = world
                    .stand_pose(site)
                    .ok_or_else(|| Violation::Unknown(site.to_string()))?;
                motion = self.planner.borrow_mut().drive(world, goal, site)?;
                self.follow(world, &motion)?;
                world.robot.at = site.clone();
            }
            Step::Pick(o) => {
                // From where the robot stands now: the whole-body path to the pre-grasp point.
                let Some(reached) = planned.take() else {
                    return Err(Violation::Unknown(o.to_string()).into());
                };
                // Out to the grasp along the planned path, smoothed, and back the same way with
                // the object.
                let goal = skills::pregrasp_point(world, o)
                    .ok_or_else(|| Violation::Unknown(o.to_string()))?;
                let (out, _) =
                    self.planner
                        .borrow_mut()
                        .polish(world, &reached.path.waypoints, goal, Some(o));
                self.last_motion = Some(reached.path);
                motion = self.out_and_back(world, &out, Command::Grip)?;
                if !self.link.joint_states().gripping {
                    return Err(ExecError::Slipped {
                        object: o.clone(),
                        motion,
                    });
                }
                world.robot.holding = Some(o.clone());
            }
            Step::Place(o) => {
                let at = world.robot.at.clone();
                let (spot, out) = self.put_down(world, o, &at)?;
                motion = self.out_and_back(world, &out, Command::Release)?;
                put(world, o, spot);
            }
            Step::HandOver(o) => {
                // Held out in front of the person, at the height of their hands.
                let at = world.robot.at.clone();
                let spot = world
                    .place(&at)
                    .map(|p| world.handover_point(p))
                    .ok_or_else(|| Violation::NoPerson {
                        object: o.clone(),
                        at: at.clone(),
                    })?;
                let out = self.place_motion(world, o, spot)?;
                motion = self.out_and_back(world, &out, Command::Release)?;
                put(world, o, spot);
            }
            Step::Turn(d) => {
                motion = self.planner.borrow_mut().turn(world, d.yaw_rad())?;
                self.follow(world, &motion)?;
            }
            Step::LookAt(o) => {
                // The base turns to face the object; the head's sweep centres it.
                let obj = world
                    .object(o)
                    .ok_or_else(|| Violation::Unknown(o.to_string()))?;
                let b = world.robot.base;
                let bearing = (obj.position[1] - b.y_m).atan2(obj.position[0] - b.x_m);
                let delta = crate::common::geometry::wrap_angle(bearing - b.yaw_rad);
                motion = self.planner.borrow_mut().turn(world, delta).map_err(|v| {
                    Violation::CannotLook {
                        object: o.clone(),
                        why: match v {
                            Violation::NoRoomToTurn { why } => why,
                            other => other.to_string(),
                        },
                    }
                })?;
                self.follow(world, &motion)?;
            }
            Step::PlaceIn(o, d) => {
                // The first free spot the hand gets to.
                let mut why = None;
                let mut found = None;
                for spot in free_spots_in(world, o, d)? {
                    match self.place_motion(world, o, spot) {
                        Ok(out) => {
                            found = Some((spot, out));
                            break;
                        }
                        Err(e) => why = why.or(Some(e)),
                    }
                }
                let Some((spot, out)) = found else {
                    return Err(why.unwrap_or_else(|| ExecError::NoFreeSpot {
                        object: o.clone(),
                        place: format!("in the {d}"),
                    }));
                };
                motion = self.out_and_back(world, &out, Command::Release)?;
                put(world, o, spot);
            }
            Step::PlaceInto(o, c) => {
                // Let go above the opening: the object drops to the container's floor.
                let (spot, rim) = free_spot_inside(world, o, c)?;
                let over = [spot[0], spot[1], rim + DROP_HEIGHT_M];
                let out = self.place_motion(world, o, over)?;
                motion = self.out_and_back(world, &out, Command::Release)?;
                put(world, o, spot);
            }
            Step::Open(d) | Step::Close(d) => {
                motion = self.slide(world, d, matches!(step, Step::Open(_)))?;
            }
        }
        Ok(motion)
    }

    fn link(&self) -> &dyn RobotLink {
        &*self.link
    }

    fn link_mut(&mut self) -> &mut dyn RobotLink {
        &mut *self.link
    }
}

/// Out along `path` and back the same way: the robot ends where it started, arm tucked.
fn there_and_back(path: &[Vec<f64>]) -> Motion {
    let mut m = path.to_vec();
    m.extend(path.iter().rev().skip(1).cloned());
    m
}

/// Heights of the hand above a put-down object's top that are tried, lowest first.
const PLACE_CLEARANCES_M: [f64; 3] = [skills::PREGRASP_CLEARANCE_M, 0.2, 0.3];

/// Steps of a pull or push.
const SLIDE_STEP_M: f64 = 0.05;
/// The poses by which the body backs off a drawer's handle along the axis `n` (out of the
/// cabinet), arm still, from `x` to the first pose free in `world`: empty when `x` is free
/// already, `None` when no pose within `LET_GO_M` is.
fn back_off(
    planner: &mut MotionPlanner,
    world: &World,
    x: &[f64],
    n: [f64; 2],
) -> Option<Vec<Vec<f64>>> {
    if planner.config_free(world, x) {
        return Some(Vec::new());
    }
    let mut out = Vec::new();
    for k in 1..=LET_GO_STEPS {
        let y = along_axis(x, n, LET_GO_M * k as f64 / LET_GO_STEPS as f64);
        let free = planner.config_free(world, &y);
        out.push(y);
        if free {
            return Some(out);
        }
    }
    None
}

/// A whole-body configuration with its base moved `by` along the horizontal axis `n`.
fn along_axis(x: &[f64], n: [f64; 2], by: f64) -> Vec<f64> {
    let mut y = x.to_vec();
    y[0] += n[0] * by;
    y[1] += n[1] * by;
    y
}

/// How far the body may back off the handle, arm still, when letting go of a drawer, and in how
/// many steps (the first free one is taken).
const LET_GO_M: f64 = 0.12;
const LET_GO_STEPS: usize = 6;

impl Skills {
    /// Where on the surface at `site` to put `o` down, and the motion there: the first free spot
    /// (nearest in front of the robot, with room around it first) that the hand can get to and
    /// that leaves every object on that surface the arm reaches now still reachable — and, where
    /// some spot allows it, `o` itself too. Never a spot that puts something out of reach: if
    /// every free spot would, it says which object it would block.
    fn put_down(
        &mut self,
        world: &World,
        o: &ObjectId,
        site: &SiteId,
    ) -> Result<([f64; 3], Motion), ExecError> {
        // (the motion is the way out to the spot; the hand lets go at its end)
        let spots = free_spots_on(world, o, site);
        if spots.is_empty() {
            return Err(ExecError::NoFreeSpot {
                object: o.clone(),
                place: format!("on the {site}"),
            });
        }
        let neighbours = self.planner.borrow_mut().reachable_on(world, site, o);
        // Spots that block nothing, those where `o` stays reachable first.
        let mut keeping = Vec::new();
        let mut blocked: Option<ObjectId> = None;
        for &spot in &spots {
            let mut after = world.clone();
            put(&mut after, o, spot);
            let mut planner = self.planner.borrow_mut();
            if let Some(q) = neighbours
                .iter()
                .find(|q| planner.reach(&after, q).is_err())
            {
                blocked.get_or_insert_with(|| q.clone());
                continue;
            }
            let itself = planner.reach(&after, o).is_ok();
            keeping.push((!itself, spot));
        }
        keeping.sort_by_key(|(unreachable, _)| *unreachable);
        let mut why = None;
        for (_, spot) in keeping {
            match self.place_motion(world, o, spot) {
                Ok(motion) => return Ok((spot, motion)),
                Err(e) => why = why.or(Some(e)),
            }
        }
        Err(why.unwrap_or_else(|| ExecError::WouldBlock {
            object: o.clone(),
            place: site.clone(),
            blocked: blocked.unwrap_or_else(|| o.clone()),
        }))
    }

    /// The way out to the hand over `spot` with the held object (its clearance above it, as for
    /// a grasp): collision-free, or why not.
    fn place_motion(
        &mut self,
        world: &World,
        o: &ObjectId,
        spot: [f64; 3],
    ) -> Result<Motion, ExecError> {
        let height = world.object(o).map_or(0.0, |obj| obj.size_m[2]);
        let mut why = None;
        // As low as the hand gets without touching anything: the grasp clearance, else a little
        // higher (the object is let go from there).
        for clearance in PLACE_CLEARANCES_M {
            let above = [spot[0], spot[1], spot[2] + height + clearance];
            let mut planner = self.planner.borrow_mut();
            match planner.reach_point(world, above, Some(o)) {
                Ok(path) => {
                    let (out, _) = planner.polish(world, &path.waypoints, above, Some(o));
                    return Ok(out);
                }
                Err(e) => why = why.or(Some(e)),
            }
        }
        Err(ExecError::CannotPlace {
            object: o.clone(),
            why: why.map_or_else(String::new, |e| e.to_string()),
        })
    }

    /// Takes the drawer's handle, pulls it open (or pushes it shut) with the whole body moving
    /// along the drawer's axis, lets go and tucks the arm. The robot ends as far back (or
    /// forward) as the drawer moved. Sent as: the way to the handle, grip, the pull, release,
    /// the way back; a grip that holds nothing fails the step there.
    fn slide(&mut self, world: &mut World, d: &DrawerId, open: bool) -> Result<Motion, ExecError> {
        let verb = if open { "open" } else { "close" };
        let fail = |why: String| ExecError::CannotSlide {
            verb,
            drawer: d.clone(),
            why,
        };
        let drawer = world
            .drawer(d)
            .cloned()
            .ok_or_else(|| Violation::Unknown(d.to_string()))?;
        let n = world
            .furniture_by_name(drawer.cabinet.as_str())
            .map(|f| f.facing.normal())
            .ok_or_else(|| Violation::Unknown(d.to_string()))?;
        let handle = world
            .handle_point(&drawer)
            .ok_or_else(|| Violation::Unknown(d.to_string()))?;
        let target = if open { drawer.travel_m } else { 0.0 };
        let shift = target - drawer.opening_m;
        let moved = |x: &[f64], by: f64| along_axis(x, n, by);
        let no_handle = |why: crate::motion::graph::Infeasible| {
            fail(format!("I cannot get my hand to its handle: {why}"))
        };
        let mut shut = world.clone();
        shut.slide_drawer(d, 0.0);
        let mut after = world.clone();
        if !after.slide_drawer(d, target) {
            return Err(Violation::Unknown(d.to_string()).into());
        }
        let steps = (shift.abs() / SLIDE_STEP_M).ceil().max(1.0) as usize;
        // Ways to take the handle: straight to it; for a push also from where the body ends
        // with the drawer shut, carried back by the push (pushing needs room in front).
        let mut grasps: Vec<Arc<PathPlan>> = Vec::new();
        let mut why = None;
        match self.planner.borrow_mut().reach_point(world, handle, None) {
            Ok(p) => grasps.push(p),
            Err(e) => why = Some(no_handle(e)),
        }
        if !open {
            let end_handle = [
                handle[0] + n[0] * shift,
                handle[1] + n[1] * shift,
                handle[2],
            ];
            let mut planner = self.planner.borrow_mut();
            if let Ok(end) = planner.reach_point(&shut, end_handle, None)
                && let Some(end) = end.waypoints.last()
            {
                // Holding the open drawer's handle, the hand touches its front: it takes hold
                // the way it lets go, the body coming in along the axis, arm still, from the
                // first pose clear of it.
                let start = moved(end, -shift);
                match back_off(&mut planner, world, &start, n) {
                    None => {
                        why = why.or(Some(fail(
                            "I cannot get my hand to its handle: my hand cannot come onto it"
                                .into(),
                        )))
                    }
                    Some(out) => {
                        // The path ends at the first clear pose (or at `start`, when it is clear)
                        // and comes in from there: the back-off in reverse, then `start`.
                        let clear = out.last().unwrap_or(&start);
                        match planner.path_to(world, None, clear) {
                            Ok(p) if out.is_empty() => grasps.push(p),
                            Ok(p) => {
                                let mut p = (*p).clone();
                                p.waypoints.extend(out.iter().rev().skip(1).cloned());
                                p.waypoints.push(start);
                                grasps.push(Arc::new(p));
                            }
                            Err(e) => why = why.or(Some(no_handle(e))),
                        }
                    }
                }
            }
        }
        for approach in grasps {
            let grasp = approach.waypoints.last().cloned().unwrap_or_default();
            // Pull (or push): the grasp configuration carried along the axis, checked with the
            // drawer shut (it moves ahead of the hand, never into it).
            let slide: Vec<Vec<f64>> = (1..=steps)
                .map(|k| moved(&grasp, shift * k as f64 / steps as f64))
                .collect();
            let mut planner = self.planner.borrow_mut();
            if let Some(k) = slide.iter().position(|x| !planner.config_free(&shut, x)) {
                why = Some(fail(format!(
                    "my body would hit something {} it ({} cm along)",
                    if open { "pulling" } else { "pushing" },
                    (shift.abs() * (k + 1) as f64 / steps as f64 * 100.0).round()
                )));
                continue;
            }
            // Let go: where the hand holding the handle touches the drawer's front, the body first
            // backs off along the drawer's axis, the arm still, so the hand leaves the handle
            // straight back; then to the driving pose where the body now stands.
            let held = slide.last().cloned().unwrap_or(grasp);
            let Some(let_go) = back_off(&mut planner, &after, &held, n) else {
                why = Some(fail(
                    "I cannot let go of it: my hand cannot back off its handle".into(),
                ));
                continue;
            };
            let end = let_go.last().cloned().unwrap_or(held);
            let mut tucked = planner.current(&after);
            tucked[..3].copy_from_slice(&end[..3]);
            let retract = match planner.path_to(&after, Some(&end), &tucked) {
                Ok(p) => p,
                Err(e) => {
                    why = Some(fail(format!("I cannot let go of it: {e}")));
                    continue;
                }
            };
            drop(planner);
            let mut away = let_go;
            away.extend(retract.waypoints.iter().skip(1).cloned());
            self.follow(world, &approach.waypoints)?;
            self.run(Command::Grip)?;
            if !self.link.joint_states().gripping {
                self.run(Command::Release)?;
                let back: Motion = approach.waypoints.iter().rev().cloned().collect();
                self.follow(world, &back)?;
                return Err(fail("my hand did not get hold of its handle".into()));
            }
            self.follow(world, &slide)?;
            self.run(Command::Release)?;
            self.follow(world, &away)?;
            world.slide_drawer(d, target);
            let mut motion = approach.waypoints.clone();
            motion.extend(slide);
            motion.extend(away);
            return Ok(motion);
        }
        Err(why.unwrap_or_else(|| fail("I found no way to take its handle".into())))
    }
}

/// Believes `o` was let go at `spot` (its sightings before were of another place).
fn put(world: &mut World, o: &ObjectId, spot: [f64; 3]) {
    if let Some(obj) = world.object_mut(o) {
        obj.position = spot;
    }
    world.sightings.remove(o);
    world.robot.holding = None;
}

/// Whether `o` may stand at `p`: its centre `clearance_m` from every other object's at that
/// height, and, on a surface (`Apart::Footprints`), its footprint `FOOTPRINT_GAP_M` clear of
/// theirs (long things are long; on a table what lands on something else falls off). In a
/// drawer or a bin things may lie on one another.
fn is_free(world: &World, o: &ObjectId, p: [f64; 3], clearance_m: f64, apart: Apart) -> bool {
    let size = world.object(o).map_or([0.0; 3], |x| x.size_m);
    world
        .objects
        .iter()
        .filter(|other| &other.id != o && world.robot.holding.as_ref() != Some(&other.id))
        .all(|other| {
            let q = other.position;
            let separate = |i: usize| {
                (q[i] - p[i]).abs() >= (size[i] + other.size_m[i]) / 2.0 + FOOTPRINT_GAP_M
            };
            (q[2] - p[2]).abs() > 0.05
                || (dist_xy([q[0], q[1]], [p[0], p[1]]) > clearance_m
                    && (apart == Apart::Centres || separate(0) || separate(1)))
        })
}

/// How far apart the put-down spots along a surface's front are tried.
const SPOT_STEP_M: f64 = 0.05;

/// How far apart `is_free` keeps objects.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Apart {
    Centres,
    Footprints,
}

/// The least gap between the footprints of two objects put down side by side.
const FOOTPRINT_GAP_M: f64 = 0.02;

/// Put-downs on a surface first look for a spot this far from everything else, so that what is
/// put aside does not end up in front of something else.
const ASIDE_CLEARANCE_M: f64 = 0.25;

/// Candidate put-down spots a surface offers at most (each is checked against the planner).
const MAX_PUT_DOWN_SPOTS: usize = 8;

/// Free spots on a surface, in front of the robot, searching sideways along the front row: those
/// with room around them first, nearest the robot first; when the front row is full (a small
/// side table with something in its middle), the rows behind it, a row deeper at a time; at most
/// `MAX_PUT_DOWN_SPOTS`. The planner then says which of them the hand gets to.
fn free_spots_on(world: &World, o: &ObjectId, site: &SiteId) -> Vec<[f64; 3]> {
    let Some(f) = world.furniture_by_name(site.as_str()) else {
        return Vec::new();
    };
    let n = f.facing.normal();
    let t = [-n[1], n[0]];
    let front = f.front_xy();
    let b = world.robot.base;
    let along0 = (b.x_m - front[0]) * t[0] + (b.y_m - front[1]) * t[1];
    let aabb = f.aabb();
    let mut out: Vec<[f64; 3]> = Vec::new();
    // Row by row from the front, until a row lies past the back of the top.
    let mut depth = PLACE_DEPTH_M;
    while out.len() < MAX_PUT_DOWN_SPOTS && depth < 2.0 * f.half_depth() {
        for clearance in [ASIDE_CLEARANCE_M, OBJECT_CLEARANCE_M] {
            for p in spots_along(f, world, o, along0, depth, clearance, aabb) {
                if out.len() < MAX_PUT_DOWN_SPOTS && !out.contains(&p) {
                    out.push(p);
                }
            }
        }
        depth += ROW_STEP_M;
    }
    out
}

/// How much deeper each row of put-down spots behind the front row lies.
const ROW_STEP_M: f64 = 0.1;

/// The spots on the row `depth_m` behind `f`'s front with `clearance_m` to every other object,
/// nearest `along0` first.
fn spots_along(
    f: &crate::domain::world::Furniture,
    world: &World,
    o: &ObjectId,
    along0: f64,
    depth_m: f64,
    clearance_m: f64,
    aabb: crate::common::geometry::Aabb,
) -> Vec<[f64; 3]> {
    let n = f.facing.normal();
    let t = [-n[1], n[0]];
    let front = f.front_xy();
    let mut out = Vec::new();
    for k in 0..120 {
        let shift = if k % 2 == 0 {
            k as f64 / 2.0
        } else {
            -((k + 1) as f64) / 2.0
        } * SPOT_STEP_M;
        let along = along0 + shift;
        let p = [
            front[0] - n[0] * depth_m + t[0] * along,
            front[1] - n[1] * depth_m + t[1] * along,
            f.top_m(),
        ];
        if aabb.contains_xy([p[0], p[1]], -0.03)
            && is_free(world, o, p, clearance_m, Apart::Footprints)
        {
            out.push(p);
        }
    }
    out
}

/// How far above a container's rim the held object's bottom is when it is let go.
const DROP_HEIGHT_M: f64 = 0.05;

/// Where the object lands in an open-top container, and the rim's height: a free spot on its
/// floor nearest the middle, else on top of what is already in it (things pile up in a bin), as
/// long as it stays below the rim.
fn free_spot_inside(world: &World, o: &ObjectId, c: &SiteId) -> Result<([f64; 3], f64), ExecError> {
    let no_spot = || ExecError::NoFreeSpot {
        object: o.clone(),
        place: format!("in the {c}"),
    };
    let f = world
        .furniture_by_name(c.as_str())
        .filter(|f| f.container)
        .ok_or_else(no_spot)?;
    let size = world.object(o).map_or([0.0; 3], |obj| obj.size_m);
    let mut inner = f.support();
    // The object's footprint stays inside the walls.
    for (i, extent) in size.iter().take(2).enumerate() {
        let half = (extent / 2.0).min((inner.max[i] - inner.min[i]) / 2.0);
        inner.min[i] += half;
        inner.max[i] -= half;
    }
    let middle = [f.center_xy[0], f.center_xy[1]];
    if let Some(spot) = free_spot_among(world, o, inner, middle) {
        return Ok((spot, f.top_m()));
    }
    let pile = world
        .objects
        .iter()
        .filter(|x| &x.id != o && world.location_of(x) == Location::Inside(c.clone()))
        .map(|x| x.position[2] + x.size_m[2])
        .fold(inner.min[2], f64::max);
    if pile + size[2] > f.top_m() {
        return Err(ExecError::Full {
            object: o.clone(),
            container: c.clone(),
        });
    }
    Ok(([middle[0], middle[1], pile], f.top_m()))
}

/// A free spot inside a drawer.
/// Free spots inside a drawer, the best first (at most `MAX_PUT_DOWN_SPOTS`).
fn free_spots_in(world: &World, o: &ObjectId, d: &DrawerId) -> Result<Vec<[f64; 3]>, ExecError> {
    let no_spot = || ExecError::NoFreeSpot {
        object: o.clone(),
        place: format!("in the {d}"),
    };
    let drawer = world.drawer(d).ok_or_else(no_spot)?;
    let b = world.drawer_box(drawer);
    // Nearest the middle of the drawer's outer half: the part pulled out of the cabinet, where
    // the hand has room above it.
    let mut c = [(b.min[0] + b.max[0]) / 2.0, (b.min[1] + b.max[1]) / 2.0];
    if let Some(f) = world.furniture_by_name(drawer.cabinet.as_str()) {
        let n = f.facing.normal();
        c[0] += n[0] * drawer.depth_m / 4.0;
        c[1] += n[1] * drawer.depth_m / 4.0;
    }
    let spots: Vec<[f64; 3]> = free_spots_among(world, o, b, c)
        .take(MAX_PUT_DOWN_SPOTS)
        .collect();
    if spots.is_empty() {
        return Err(no_spot());
    }
    Ok(spots)
}

/// The spot on the floor of box `b` (a grid of the objects' clearance, and its middle) nearest
/// `c` that is clear of every other object.
fn free_spot_among(
    world: &World,
    o: &ObjectId,
    b: crate::common::geometry::Aabb,
    c: [f64; 2],
) -> Option<[f64; 3]> {
    free_spots_among(world, o, b, c).next()
}

/// The spots on the floor of box `b` clear of every other object, nearest `c` first.
fn free_spots_among<'a>(
    world: &'a World,
    o: &'a ObjectId,
    b: crate::common::geometry::Aabb,
    c: [f64; 2],
) -> impl Iterator<Item = [f64; 3]> + 'a {
    let step = OBJECT_CLEARANCE_M;
    let nx = (((b.max[0] - b.min[0]) / step).floor() as usize).max(1);
    let ny = (((b.max[1] - b.min[1]) / step).floor() as usize).max(1);
    let mut spots = Vec::new();
    for i in 0..nx {
        for j in 0..ny {
            spots.push([
                b.min[0] + step * (i as f64 + 0.5),
                b.min[1] + step * (j as f64 + 0.5),
                b.min[2],
            ]);
        }
    }
    spots.sort_by(|p, q| dist_xy([p[0], p[1]], c).total_cmp(&dist_xy([q[0], q[1]], c)));
    // The middle itself when the box is narrower than the grid.
    spots.push([c[0], c[1], b.min[2]]);
    // Its whole footprint inside the box where it fits (nothing sticks out of a drawer's front
    // to catch the hand), else its centre.
    let half = world
        .object(o)
        .map_or([0.0; 2], |x| [x.size_m[0] / 2.0, x.size_m[1] / 2.0]);
    let fits = half[0] * 2.0 <= b.max[0] - b.min[0] && half[1] * 2.0 <= b.max[1] - b.min[1];
    let margin = if fits { half } else { [0.0; 2] };
    spots.into_iter().filter(move |&p| {
        (0..2).all(|i| p[i] - margin[i] >= b.min[i] - 1e-9 && p[i] + margin[i] <= b.max[i] + 1e-9)
            && is_free(world, o, p, OBJECT_CLEARANCE_M, Apart::Centres)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::world::DrawerId;

    fn setup() -> (World, Skills) {
        let world = crate::testing::home().0;
        let robot = crate::testing::hsr();
        let planner = MotionPlanner::new(&robot, &world, None);
        let bridge = Skills::simulated(Rc::new(RefCell::new(planner)), &robot, world.clone(), 0);
        (world, bridge)
    }

    fn run(world: &mut World, bridge: &mut Skills, steps: &[Step]) -> Result<Motion, ExecError> {
        let origin = world.robot.at.clone();
        let reach = crate::testing::home().1;
        let mut motion = Motion::new();
        for s in steps {
            motion = bridge.execute(world, s, &origin, &reach)?;
        }
        Ok(motion)
    }

    #[test]
    fn slip_faults_say_what_is_wrong_in_the_words_given() {
        let (world, _) = setup();
        let mut f = GripperFaults::default();
        assert_eq!(
            f.apply("slip apple 2", &world),
            Ok("the next 2 grasps of the apple will slip".to_string())
        );
        for (command, expected) in [
            ("slip apple -5", "\"-5\" is not a number of grasps"),
            ("slip apple 2.5", "\"2.5\" is not a number of grasps"),
            ("slip apple 99999", "more than I count"),
            ("slip unicorn", "unicorn"),
        ] {
            let e = f.apply(command, &world).unwrap_err();
            assert!(e.contains(expected), "{command}: {e}");
        }
    }

    #[test]
    fn fetch_and_drawer_round_trip() {
        let (mut world, mut bridge) = setup();
        let before = world.symbolic();
        let table = SiteId::new("kitchen table");
        let cabinet = SiteId::new("cabinet");
        let drawer = DrawerId::new("drawer");
        let banana = ObjectId::new("banana");
        run(
            &mut world,
            &mut bridge,
            &[
                Step::GoTo(cabinet.clone()),
                Step::Open(drawer.clone()),
                Step::GoTo(table),
                Step::Pick(banana.clone()),
                Step::GoTo(cabinet),
                Step::PlaceIn(banana.clone(), drawer.clone()),
                Step::Close(drawer.clone()),
                Step::GoBack,
            ],
        )
        .unwrap();
        let changes: Vec<String> = before
            .diff(&world.symbolic())
            .iter()
            .map(|c| c.to_string())
            .collect();
        assert_eq!(changes, ["banana: kitchen table → in the drawer"]);
        // The things that were in the drawer are still in it, and the banana did not land on them.
        for name in ["chocolate bar", "peanuts", "banana"] {
            let o = world.object(&ObjectId::new(name)).unwrap();
            assert_eq!(world.location_of(o), Location::In(drawer.clone()), "{name}");
        }
    }

    #[test]
    fn refuses_a_step_and_moves_nothing() {
        let (mut world, mut bridge) = setup();
        let before = world.symbolic();
        let err = run(
            &mut world,
            &mut bridge,
            &[Step::Pick(ObjectId::new("apple"))],
        )
        .unwrap_err();
        assert_eq!(
            err.to_string(),
            "I am at the user, not where the apple is (kitchen table)"
        );
        assert_eq!(world.symbolic(), before);
    }

    #[test]
    fn a_pick_runs_the_planned_path() {
        let (mut world, mut bridge) = setup();
        run(
            &mut world,
            &mut bridge,
            &[Step::GoTo(SiteId::new("kitchen table"))],
        )
        .unwrap();
        let stand = world.robot.base;
        let motion = run(
            &mut world,
            &mut bridge,
            &[Step::Pick(ObjectId::new("apple"))],
        )
        .unwrap();
        assert!(bridge.last_motion.is_some(), "a planned motion");
        // Out along the planned path (polished) and back the same way.
        assert!(motion.len() > 2 && motion.len() % 2 == 1);
        for k in 0..motion.len() / 2 {
            assert_eq!(motion[k], motion[motion.len() - 1 - k]);
        }
        let (first, last) = (&motion[0], motion.last().unwrap());
        // From where the robot stood to where the path ends, which is where the base now is.
        assert!((first[0] - stand.x_m).abs() < 1e-9 && (first[1] - stand.y_m).abs() < 1e-9);
        let b = world.robot.base;
        assert!((last[0] - b.x_m).abs() < 1e-12 && (last[1] - b.y_m).abs() < 1e-12);
        assert_eq!(world.robot.holding, Some(ObjectId::new("apple")));
    }

    #[test]
    fn putting_down_never_puts_a_reachable_object_out_of_reach() {
        let world0 = crate::testing::home().0;
        let planner = Rc::new(RefCell::new(MotionPlanner::new(
            &crate::testing::hsr(),
            &world0,
            None,
        )));
        let mut bridge =
            Skills::simulated(planner.clone(), &crate::testing::hsr(), world0.clone(), 0);
        let mut world = world0;
        let (from, to) = (SiteId::new("kitchen table"), SiteId::new("coffee table"));
        let reachable_on = |world: &World, site: &SiteId| -> Vec<ObjectId> {
            let mut p = planner.borrow_mut();
            world
                .objects
                .iter()
                .filter(|o| world.location_of(o) == Location::On(site.clone()))
                .filter(|o| p.reach(world, &o.id).is_ok())
                .map(|o| o.id.clone())
                .collect()
        };
        for name in ["apple", "banana", "orange"] {
            let o = ObjectId::new(name);
            run(
                &mut world,
                &mut bridge,
                &[
                    Step::GoTo(from.clone()),
                    Step::Pick(o.clone()),
                    Step::GoTo(to.clone()),
                ],
            )
            .unwrap();
            let before = reachable_on(&world, &to);
            run(&mut world, &mut bridge, &[Step::Place(o.clone())]).unwrap();
            let after = reachable_on(&world, &to);
            for q in &before {
                assert!(
                    after.contains(q),
                    "putting the {o} down put the {q} out of reach"
                );
            }
            assert!(after.contains(&o), "the {o} itself is out of reach");
        }
    }

    #[test]
    fn things_go_into_a_container_pile_up_and_come_out_again() {
        let (mut world, mut bridge) = setup();
        let table = SiteId::new("kitchen table");
        let can = SiteId::new("trash can");
        let inside = Location::Inside(can.clone());
        let mut steps = Vec::new();
        for o in ["banana", "apple", "orange"].map(ObjectId::new) {
            steps.extend([
                Step::GoTo(table.clone()),
                Step::Pick(o.clone()),
                Step::GoTo(can.clone()),
                Step::PlaceInto(o.clone(), can.clone()),
            ]);
        }
        run(&mut world, &mut bridge, &steps).unwrap();
        let f = world.furniture_by_name("trash can").unwrap().clone();
        let b = f.support();
        for name in ["banana", "apple", "orange"] {
            let o = world.object(&ObjectId::new(name)).unwrap();
            assert_eq!(world.location_of(o), inside, "{name}");
            let p = o.position;
            assert!(b.contains_xy([p[0], p[1]], 1e-9), "{name} within the walls");
            assert!(p[2] + o.size_m[2] <= f.top_m(), "{name} below the rim");
        }
        // A container is not a surface: "place" is not "place in" there.
        let reach = crate::testing::home().1;
        let user = SiteId::new("user");
        let (cola, state) = (
            ObjectId::new("cola"),
            PlanState::new(world.symbolic(), user.clone()),
        );
        let mut holding = state.clone();
        holding.symbolic.holding = Some(cola.clone());
        let on = skills::check(&Step::Place(cola), &holding, &world, &reach);
        assert!(matches!(on, Err(Violation::IntoContainer { .. })), "{on:?}");
        // The home's can is deep and narrow: the hand cannot get down to what lies in it, and
        // the pick says so (nothing moves).
        let banana = ObjectId::new("banana");
        let before = world.symbolic();
        let pick = bridge.execute(&mut world, &Step::Pick(banana), &user, &reach);
        assert!(
            matches!(
                pick,
                Err(ExecError::Precondition(Violation::Unreachable { .. }))
            ),
            "{pick:?}"
        );
        assert_eq!(world.symbolic(), before);
    }

    #[test]
    fn a_small_table_with_something_in_front_takes_a_spot_behind_it() {
        // The loft's side table (50 cm square) holds the glasses case near its front edge: no
        // spot of the front row is clear of it for the blanket, one further back is.
        let robot = crate::testing::hsr();
        let scene =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenes/loft.toml");
        let mut world = World::load(&scene, robot.config.base_radius_m).unwrap();
        let mut planner = MotionPlanner::new(&robot, &world, None);
        let reach = planner.table(&world);
        let mut bridge =
            Skills::simulated(Rc::new(RefCell::new(planner)), &robot, world.clone(), 0);
        let (blanket, table) = (ObjectId::new("blanket"), SiteId::new("side table"));
        let origin = world.robot.at.clone();
        for s in [
            Step::GoTo(SiteId::new("couch")),
            Step::Pick(blanket.clone()),
            Step::GoTo(table.clone()),
        ] {
            bridge.execute(&mut world, &s, &origin, &reach).unwrap();
        }
        let spots = free_spots_on(&world, &blanket, &table);
        assert!(!spots.is_empty(), "no spot at all on the side table");
        bridge
            .execute(&mut world, &Step::Place(blanket.clone()), &origin, &reach)
            .unwrap();
        let b = world.object(&blanket).unwrap();
        assert_eq!(world.location_of(b), Location::On(table));
        let case = world.object(&ObjectId::new("glasses case")).unwrap();
        assert_eq!(
            world.location_of(case),
            Location::On(SiteId::new("side table"))
        );
    }

    #[test]
    fn places_do_not_stack_objects() {
        let (mut world, mut bridge) = setup();
        let table = SiteId::new("kitchen table");
        run(
            &mut world,
            &mut bridge,
            &[
                Step::GoTo(table.clone()),
                Step::Pick(ObjectId::new("apple")),
                Step::Place(ObjectId::new("apple")),
            ],
        )
        .unwrap();
        let apple = world.object(&ObjectId::new("apple")).unwrap();
        assert_eq!(world.location_of(apple), Location::On(table));
        for other in world.objects.iter().filter(|o| o.id.as_str() != "apple") {
            assert!(
                dist_xy(
                    [other.position[0], other.position[1]],
                    [apple.position[0], apple.position[1]]
                ) > 0.09
                    || (other.position[2] - apple.position[2]).abs() > 0.05
            );
        }
    }
}
