//! The simulated home behind the robot seam (`adapters::link`): it keeps the true world and runs
//! what the skills send as a robot would, producing the observations the agent's belief is
//! updated from.
//!
//! A trajectory moves the robot to its last waypoint; a drawer whose handle the gripper holds
//! slides with the hand along the drawer's axis. Closing the gripper takes the object whose
//! grasp point (`skills::pregrasp_point`) or the drawer whose handle (`World::handle_point`) is
//! at the hand — or nothing, or slips (an injected fault). Opening it lets the object go: it drops
//! straight down onto the highest support under it (a top, an open drawer's floor, a container's
//! floor or what is piled in it), or is taken by the person when held out in front of them, or
//! falls to the floor. The camera sees the true world. Must not print.

use crate::adapters::bridge::GripperFaults;
use crate::adapters::link::{Command, Ended, Goal, JointStates, RobotLink};
use crate::adapters::vision::{Detection, Detector, Faults, SimCamera};
use crate::common::geometry::{Pose2, dist_xy};
use crate::domain::skills;
use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, World};
use crate::motion::kin::{Chain, ChainScratch};
use crate::motion::robot::Robot;

/// How far from the hand a grasp point or a handle may be for the gripper to close on it.
/// The hand goes where the robot believes the object is, which the camera measured with 1 cm of
/// noise per axis: the fingers close over 5 cm either way.
const GRIP_REACH_M: f64 = 0.05;

/// What the gripper holds.
#[derive(Debug, Clone, PartialEq)]
enum Held {
    Nothing,
    Object(ObjectId),
    /// A drawer's handle, taken with the hand at `hand` and the drawer pulled out by `opening`.
    Handle {
        drawer: DrawerId,
        hand: [f64; 3],
        opening: f64,
    },
}

/// The simulated robot in the simulated home.
pub struct SimRobot {
    truth: World,
    chain: Chain,
    scratch: ChainScratch,
    camera: SimCamera,
    pub faults: GripperFaults,
    /// The whole-body configuration now.
    config: Vec<f64>,
    held: Held,
    next_goal: u64,
    /// The command sent and not yet awaited, and whether it was cancelled.
    pending: Option<(Goal, Command, bool)>,
}

impl SimRobot {
    /// `robot` in `world`, standing where the world says, arm in the nominal pose; the camera's
    /// noise is drawn from `seed`.
    pub fn new(robot: &Robot, world: World, seed: u64) -> SimRobot {
        let chain = Chain::new(robot, &robot.config.end_effector)
            .expect("a robot's end effector is checked when it loads");
        let mut config = vec![0.0; chain.dof()];
        chain.vars_of(&robot.nominal(), &mut config);
        let mut sim = SimRobot {
            scratch: chain.scratch(),
            chain,
            camera: SimCamera::new(robot, seed),
            faults: GripperFaults::default(),
            config,
            held: Held::Nothing,
            next_goal: 0,
            pending: None,
            truth: world,
        };
        sim.follow_truth();
        sim
    }

    /// The camera's noise drawn from `seed` again, from the start (as `new` with `seed`).
    pub fn reseed_camera(&mut self, seed: u64) {
        self.camera.reseed(seed);
    }

    /// The robot as the true world now says (after staging): the configuration's base from its
    /// pose, the gripper holding what it holds.
    fn follow_truth(&mut self) {
        let b = self.truth.robot.base;
        self.config[..3].copy_from_slice(&[b.x_m, b.y_m, b.yaw_rad]);
        self.held = match &self.truth.robot.holding {
            Some(o) => Held::Object(o.clone()),
            None => Held::Nothing,
        };
    }

    fn hand(&mut self) -> [f64; 3] {
        let t = self
            .chain
            .fk(&self.config, &mut self.scratch)
            .translation
            .vector;
        [t.x, t.y, t.z]
    }

    fn follow(&mut self, motion: &[Vec<f64>]) -> Ended {
        let Some(last) = motion.last() else {
            return Ended::Done;
        };
        if last.len() != self.config.len() {
            return Ended::Aborted(format!(
                "a trajectory of {} joints for a chain of {}",
                last.len(),
                self.config.len()
            ));
        }
        self.config.clone_from(last);
        self.truth.robot.base = Pose2::new(last[0], last[1], last[2]);
        // Where it stands, as a site: the one whose stand pose the base is at.
        let at = self.truth.sites().into_iter().find(|s| {
            self.truth
                .stand_pose(s)
                .is_some_and(|p| dist_xy([p.x_m, p.y_m], [last[0], last[1]]) < AT_SITE_M)
        });
        if let Some(at) = at {
            self.truth.robot.at = at;
        }
        if let Held::Handle {
            drawer,
            hand,
            opening,
        } = self.held.clone()
        {
            let now = self.hand();
            let n = self
                .truth
                .drawer(&drawer)
                .and_then(|d| self.truth.furniture_by_name(d.cabinet.as_str()))
                .map_or([0.0; 2], |f| f.facing.normal());
            let pulled = (now[0] - hand[0]) * n[0] + (now[1] - hand[1]) * n[1];
            self.truth.slide_drawer(&drawer, opening + pulled);
        }
        Ended::Done
    }

    fn grip(&mut self) -> Ended {
        if self.held != Held::Nothing {
            return Ended::Done;
        }
        let hand = self.hand();
        let gap = |p: [f64; 3]| {
            let d = [p[0] - hand[0], p[1] - hand[1], p[2] - hand[2]];
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        };
        let near = |p: [f64; 3]| gap(p) <= GRIP_REACH_M;
        // The nearest object whose grasp point is within the fingers' reach.
        let object = self
            .truth
            .objects
            .iter()
            .filter_map(|o| Some((gap(skills::pregrasp_point(&self.truth, &o.id)?), &o.id)))
            .filter(|(g, _)| *g <= GRIP_REACH_M)
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, o)| o.clone());
        if let Some(o) = object {
            if !self.faults.slips(&o) {
                self.truth.robot.holding = Some(o.clone());
                self.held = Held::Object(o);
            }
            return Ended::Done;
        }
        let handle = self
            .truth
            .drawers
            .iter()
            .find(|d| self.truth.handle_point(d).is_some_and(near))
            .map(|d| (d.id.clone(), d.opening_m));
        if let Some((drawer, opening)) = handle {
            self.held = Held::Handle {
                drawer,
                hand,
                opening,
            };
        }
        Ended::Done
    }

    fn release(&mut self) -> Ended {
        let held = std::mem::replace(&mut self.held, Held::Nothing);
        if let Held::Object(o) = held {
            let hand = self.hand();
            self.truth.robot.holding = None;
            let spot = self.landing(&o, hand);
            if let Some(obj) = self.truth.object_mut(&o) {
                obj.position = spot;
            }
        }
        Ended::Done
    }

    /// Where `o`, let go with the hand at `hand`, comes to rest: taken by a person it is held
    /// out to, else on the highest support under it no higher than the hand.
    fn landing(&self, o: &ObjectId, hand: [f64; 3]) -> [f64; 3] {
        let w = &self.truth;
        let size = w.object(o).map_or([0.0; 3], |obj| obj.size_m);
        for pl in &w.places {
            let h = w.handover_point(pl);
            // The hand holds it over the point, at most a little higher than the person's hands.
            let above = hand[2] - h[2];
            if dist_xy([hand[0], hand[1]], [h[0], h[1]]) < HANDOVER_TAKE_M
                && (-HANDOVER_TAKE_M..HANDOVER_ABOVE_M).contains(&above)
            {
                return h;
            }
        }
        let xy = [hand[0], hand[1]];
        let below = hand[2] - size[2] + 1e-6;
        let mut floor = 0.0_f64;
        for d in &w.drawers {
            let b = w.drawer_box(d);
            if d.opening_m > 0.0 && b.contains_xy(xy, 1e-9) && b.min[2] <= below {
                floor = floor.max(b.min[2]);
            }
        }
        for f in &w.furniture {
            let s = f.support();
            if !s.contains_xy(xy, 1e-9) || s.min[2] > below {
                continue;
            }
            floor = floor.max(s.min[2]);
        }
        // What is already there: things pile up.
        for other in w.objects.iter().filter(|x| &x.id != o) {
            let p = other.position;
            let top = p[2] + other.size_m[2];
            let overlaps = (p[0] - xy[0]).abs() < (other.size_m[0] + size[0]) / 2.0
                && (p[1] - xy[1]).abs() < (other.size_m[1] + size[1]) / 2.0;
            if overlaps && top <= below && w.location_of(other) != Location::Held {
                floor = floor.max(top);
            }
        }
        [xy[0], xy[1], floor]
    }
}

/// How near a site's stand pose the base must be to stand at that site.
const AT_SITE_M: f64 = 0.05;

/// How near the point in front of a person a held-out object must be for them to take it
/// (horizontally, and below it), and how far above it.
const HANDOVER_TAKE_M: f64 = 0.1;
const HANDOVER_ABOVE_M: f64 = 0.5;

impl RobotLink for SimRobot {
    fn send(&mut self, command: Command) -> Goal {
        self.next_goal += 1;
        let goal = Goal(self.next_goal);
        self.pending = Some((goal, command, false));
        goal
    }

    fn wait(&mut self, goal: Goal) -> Ended {
        let Some((g, command, cancelled)) = self.pending.take() else {
            return Ended::Aborted(format!("no goal {} is running", goal.0));
        };
        if g != goal {
            return Ended::Aborted(format!("goal {} is not the one running", goal.0));
        }
        if cancelled {
            return Ended::Cancelled { at: 0 };
        }
        match command {
            Command::Follow(m) => self.follow(&m),
            Command::Grip => self.grip(),
            Command::Release => self.release(),
        }
    }

    fn cancel(&mut self, goal: Goal) {
        if let Some((g, _, cancelled)) = &mut self.pending
            && *g == goal
        {
            *cancelled = true;
        }
    }

    fn joint_states(&self) -> JointStates {
        JointStates {
            positions: self.config.clone(),
            gripping: self.held != Held::Nothing,
        }
    }

    fn detections(&mut self, targets: &[ObjectId]) -> Vec<Detection> {
        self.camera.observe(&self.truth, targets)
    }

    fn look_closely(&mut self, target: &ObjectId) -> Detection {
        self.camera.observe_closely(&self.truth, target)
    }

    fn could_see(&self, world: &World, p: [f64; 3], on: &SiteId) -> Option<bool> {
        self.camera.could_see(world, p, on)
    }

    fn camera_faults_mut(&mut self) -> Option<&mut Faults> {
        self.camera.faults_mut()
    }

    fn gripper_faults_mut(&mut self) -> Option<&mut GripperFaults> {
        Some(&mut self.faults)
    }

    fn truth(&self) -> Option<&World> {
        Some(&self.truth)
    }

    fn truth_mut(&mut self) -> Option<&mut World> {
        self.pending = None;
        Some(&mut self.truth)
    }

    fn restaged(&mut self) {
        self.follow_truth();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::adapters::bridge::{Bridge, ExecError, Skills};
    use crate::domain::feasibility::MotionPlanner;
    use crate::domain::skills::{ReachTable, Step};
    use std::cell::RefCell;
    use std::rc::Rc;

    fn sim() -> (World, SimRobot) {
        let world = crate::testing::home().0;
        (
            world.clone(),
            SimRobot::new(&crate::testing::hsr(), world, 0),
        )
    }

    #[test]
    fn a_grip_with_nothing_at_the_hand_holds_nothing_and_a_cancelled_goal_moves_nothing() {
        let (_, mut sim) = sim();
        let before = sim.joint_states();
        let g = sim.send(Command::Grip);
        assert_eq!(sim.wait(g), Ended::Done);
        assert!(!sim.joint_states().gripping);
        let mut far = before.positions.clone();
        far[0] += 1.0;
        let g = sim.send(Command::Follow(vec![far.clone()]));
        sim.cancel(g);
        assert_eq!(sim.wait(g), Ended::Cancelled { at: 0 });
        assert_eq!(sim.joint_states(), before);
        // A goal that is not the one running, and a trajectory for another chain.
        assert!(matches!(sim.wait(g), Ended::Aborted(_)));
        let g = sim.send(Command::Follow(vec![vec![0.0; 2]]));
        assert!(matches!(sim.wait(g), Ended::Aborted(_)));
        let g = sim.send(Command::Follow(vec![far]));
        assert_eq!(sim.wait(g), Ended::Done);
        assert!((sim.truth().unwrap().robot.base.x_m - before.positions[0] - 1.0).abs() < 1e-12);
    }

    /// The skills over the seam: the true world changes only through what the robot did, and the
    /// belief follows what came back.
    #[test]
    fn what_the_skills_send_moves_the_true_world_and_the_belief_follows() {
        let (mut belief, _) = sim();
        let robot = crate::testing::hsr();
        let planner = Rc::new(RefCell::new(MotionPlanner::new(&robot, &belief, None)));
        let mut skills = Skills::simulated(planner, &robot, belief.clone(), 0);
        let origin = belief.robot.at.clone();
        let apple = ObjectId::new("apple");
        let table = SiteId::new("kitchen table");
        let run = |belief: &mut World, skills: &mut Skills, s: Step| {
            skills.execute(belief, &s, &origin, &ReachTable::default())
        };
        run(&mut belief, &mut skills, Step::GoTo(table.clone())).unwrap();
        let truth = skills.link().truth().unwrap();
        assert_eq!(truth.robot.at, table, "the true robot stands at the table");
        assert_eq!(truth.robot.base, belief.robot.base);
        // A grasp that slips: the gripper closes on nothing, in the truth and in the belief.
        skills
            .faults_mut()
            .unwrap()
            .apply("slip apple", &belief)
            .unwrap();
        let slipped = run(&mut belief, &mut skills, Step::Pick(apple.clone()));
        assert!(
            matches!(slipped, Err(ExecError::Slipped { .. })),
            "{slipped:?}"
        );
        assert_eq!(skills.link().truth().unwrap().robot.holding, None);
        assert_eq!(belief.robot.holding, None);
        run(&mut belief, &mut skills, Step::Pick(apple.clone())).unwrap();
        assert_eq!(
            skills.link().truth().unwrap().robot.holding,
            Some(apple.clone())
        );
        run(
            &mut belief,
            &mut skills,
            Step::GoTo(SiteId::new("coffee table")),
        )
        .unwrap();
        run(&mut belief, &mut skills, Step::Place(apple.clone())).unwrap();
        // Let go over the coffee table, the apple dropped onto it where the belief put it.
        let truth = skills.link().truth().unwrap();
        let (t, b) = (
            truth.object(&apple).unwrap(),
            belief.object(&apple).unwrap(),
        );
        assert_eq!(
            truth.location_of(t),
            Location::On(SiteId::new("coffee table"))
        );
        assert_eq!(belief.location_of(b), truth.location_of(t));
        assert!(
            dist_xy(
                [t.position[0], t.position[1]],
                [b.position[0], b.position[1]]
            ) < 0.01
        );
        assert_eq!(belief.symbolic().locations, truth.symbolic().locations);
    }
}
