//! Every skill executed on both robots in the home: the motion each step makes is collision-free at
//! the resolution it is checked at, it starts where the robot was and ends where the world says
//! the robot now is, and the world is updated. Picks and put-downs go out along a planned
//! whole-body path and back; drawers are taken by the handle and pulled or pushed with the body.

use std::cell::RefCell;
use std::rc::Rc;

use crate::common::root;
use inteliplan::adapters::bridge::{Bridge, Motion, Skills};
use inteliplan::common::geometry::wrap_angle;
use inteliplan::domain::feasibility::MotionPlanner;
use inteliplan::domain::skills::{ReachTable, Step};
use inteliplan::domain::world::{Direction, DrawerId, Location, ObjectId, SiteId, World};
use inteliplan::motion::robot::Robot;

struct Sim {
    world: World,
    planner: Rc<RefCell<MotionPlanner>>,
    bridge: Skills,
    origin: SiteId,
}

impl Sim {
    fn new(robot: &str) -> Sim {
        Sim::in_scene(robot, &root().join("datasets/scenes/home.toml"))
    }

    fn in_scene(robot: &str, scene: &std::path::Path) -> Sim {
        let robot = Robot::load(&root().join("robots").join(robot)).unwrap();
        let world = World::load(scene, robot.config.base_radius_m).unwrap();
        let planner = Rc::new(RefCell::new(MotionPlanner::new(&robot, &world, None)));
        Sim {
            origin: world.robot.at.clone(),
            bridge: Skills::simulated(planner.clone(), &robot, world.clone(), 0),
            planner,
            world,
        }
    }

    /// Runs a step and checks its motion.
    fn run(&mut self, step: Step) -> Motion {
        let before = self.planner.borrow().current(&self.world);
        let world_before = self.world.clone();
        let objects: Vec<ObjectId> = self.world.objects.iter().map(|o| o.id.clone()).collect();
        let reach: ReachTable = self.planner.borrow_mut().table_for(&self.world, &objects);
        let motion = self
            .bridge
            .execute(&mut self.world, &step, &self.origin, &reach)
            .unwrap_or_else(|e| panic!("{step}: {e}"));
        if motion.is_empty() {
            return motion;
        }
        let mut planner = self.planner.borrow_mut();
        let first = &motion[0];
        assert!(
            (0..2).all(|i| (first[i] - before[i]).abs() < 1e-9)
                && wrap_angle(first[2] - before[2]).abs() < 1e-9,
            "{step} starts where the robot was"
        );
        let b = self.world.robot.base;
        let last = motion.last().unwrap();
        assert!(
            (last[0] - b.x_m).abs() < 1e-9 && (last[1] - b.y_m).abs() < 1e-9,
            "{step} ends where the robot is"
        );
        // The object picked or put down is in the hand, not in its way.
        let except = match &step {
            Step::Pick(o) | Step::Place(o) | Step::PlaceIn(o, _) | Step::HandOver(o) => {
                Some(o.as_str())
            }
            _ => None,
        };
        let obstacles = |w: &World| -> Vec<_> {
            w.movable_obstacles()
                .into_iter()
                .filter(|(n, _)| Some(n.as_str()) != except)
                .map(|(_, b)| b)
                .collect()
        };
        let after = obstacles(&self.world);
        // A drawer moves during its step: the hand goes in with it where it was, and comes away
        // with it where it ends (the furniture is an obstacle throughout).
        let during = match &step {
            Step::Open(_) | Step::Close(_) => Some(obstacles(&world_before)),
            _ => None,
        };
        for (k, x) in motion.iter().enumerate() {
            let free = planner.graph_mut().config_free(x, &after)
                || during
                    .as_ref()
                    .is_some_and(|d| planner.graph_mut().config_free(x, d));
            assert!(
                free,
                "{step}: configuration {k} of {} collides",
                motion.len()
            );
        }
        if matches!(step, Step::Turn(_) | Step::LookAt(_)) {
            // On the spot, or backed away a little first where there is no room.
            for w in motion.windows(2) {
                let d = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
                let a = wrap_angle(w[1][2] - w[0][2]).abs();
                assert!(
                    d <= 0.05 + 1e-9 && a <= 0.05 + 1e-9,
                    "{step}: a jump of {d} m, {a} rad between checked poses"
                );
            }
            let d = (last[0] - first[0]).hypot(last[1] - first[1]);
            assert!(d <= 0.5 + 1e-9, "{step} backed away {d} m");
        } else if !matches!(step, Step::GoTo(_) | Step::GoBack) {
            assert!(motion.len() > 2, "{step} moves the arm");
        } else {
            for w in motion.windows(2) {
                let d = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
                assert!(
                    d <= 0.05 + 1e-9,
                    "{step}: a {d} m jump between checked poses"
                );
            }
        }
        motion
    }

    fn location(&self, o: &str) -> Location {
        self.world
            .location_of(self.world.object(&ObjectId::new(o)).unwrap())
    }
}

fn every_skill(robot: &str) {
    let mut sim = Sim::new(robot);
    let site = |s: &str| SiteId::new(s);
    let drawer = DrawerId::new("drawer");
    // Drive everywhere: around the coffee table, the kitchen table, to the dock and back.
    for s in [
        "kitchen counter",
        "kitchen shelf",
        "coffee table",
        "tv stand",
        "start",
        "kitchen table",
    ] {
        let m = sim.run(Step::GoTo(site(s)));
        assert!(m.len() > 2, "{s}: a drive is a path");
        assert_eq!(sim.world.robot.at, site(s));
    }
    // Turning on the spot beside the table, and facing what is on it.
    let yaw = sim.world.robot.base.yaw_rad;
    for d in Direction::ALL {
        let m = sim.run(Step::Turn(d));
        assert!(m.len() > 30, "turn {d}: {} poses", m.len());
    }
    let turned = wrap_angle(sim.world.robot.base.yaw_rad - yaw);
    assert!(
        (turned.abs() - std::f64::consts::PI).abs() < 1e-9,
        "{turned}"
    );
    sim.run(Step::LookAt(ObjectId::new("banana")));
    let b = sim.world.robot.base;
    let banana = sim.world.object(&ObjectId::new("banana")).unwrap().position;
    let bearing = (banana[1] - b.y_m).atan2(banana[0] - b.x_m);
    assert!(wrap_angle(bearing - b.yaw_rad).abs() < 1e-9);
    sim.run(Step::Pick(ObjectId::new("apple")));
    assert_eq!(sim.location("apple"), Location::Held);
    sim.run(Step::GoTo(site("cabinet")));
    sim.run(Step::Place(ObjectId::new("apple")));
    assert_eq!(sim.location("apple"), Location::On(site("cabinet")));
    sim.run(Step::Open(drawer.clone()));
    assert!(sim.world.drawer(&drawer).unwrap().is_open());
    // With the drawer open, what is in it can be taken out and put back.
    sim.run(Step::Pick(ObjectId::new("peanuts")));
    assert_eq!(sim.location("peanuts"), Location::Held);
    sim.run(Step::PlaceIn(ObjectId::new("peanuts"), drawer.clone()));
    assert_eq!(sim.location("peanuts"), Location::In(drawer.clone()));
    sim.run(Step::Close(drawer.clone()));
    assert!(!sim.world.drawer(&drawer).unwrap().is_open());
    sim.run(Step::Pick(ObjectId::new("apple")));
    sim.run(Step::GoBack);
    assert_eq!(sim.world.robot.at, site("user"));
    sim.run(Step::HandOver(ObjectId::new("apple")));
    assert_eq!(sim.location("apple"), Location::At(site("user")));
}

#[test]
fn every_skill_on_the_hsr() {
    every_skill("hsr");
}

#[test]
fn every_skill_on_the_pr2() {
    every_skill("pr2");
}

/// The home's drawer opens and closes wherever its cabinet stands (moved up to 20 cm along and
/// across its front), on both robots, every motion checked as above. Before, moving it 10 cm
/// either way made "open drawer" fail.
#[test]
fn the_drawer_opens_and_closes_wherever_its_cabinet_stands() {
    let text = std::fs::read_to_string(root().join("datasets/scenes/home.toml")).unwrap();
    assert!(
        text.contains("center = [3.4, 0.3]"),
        "the home's cabinet moved"
    );
    let dir = tempfile::tempdir().unwrap();
    let drawer = DrawerId::new("drawer");
    for robot in ["hsr", "pr2"] {
        for (dx, dy) in [
            (-0.2, 0.0),
            (-0.1, 0.0),
            (0.1, 0.0),
            (0.2, 0.0),
            (0.0, -0.1),
            (0.0, 0.1),
        ] {
            let scene = dir.path().join("home.toml");
            let moved = format!("center = [{:.2}, {:.2}]", 3.4 + dx, 0.3 + dy);
            std::fs::write(&scene, text.replacen("center = [3.4, 0.3]", &moved, 1)).unwrap();
            let mut sim = Sim::in_scene(robot, &scene);
            sim.run(Step::GoTo(SiteId::new("cabinet")));
            sim.run(Step::Open(drawer.clone()));
            assert!(
                sim.world.drawer(&drawer).unwrap().is_open(),
                "{robot} {moved}"
            );
            sim.run(Step::Close(drawer.clone()));
            assert!(
                !sim.world.drawer(&drawer).unwrap().is_open(),
                "{robot} {moved}"
            );
        }
    }
}

/// Generated homes (issue 14), both robots, through the skills benchmark's own counts
/// (`inteliplan bench skills`): where F says an object is reachable, going there and picking it
/// works; every drawer opens and closes from its cabinet; no put-down leaves an object that was
/// reachable out of reach; F's "unreachable" mostly holds against a much harder search for a
/// motion; and a search finds most objects that can be seen from somewhere before asking.
#[test]
fn skills_in_generated_homes_do_what_f_says() {
    for robot in ["hsr", "pr2"] {
        let t = inteliplan::front::bench::skills::measure(&root(), robot, 0..4).unwrap();
        let failures = t.failures.join("\n");
        assert!(t.picks_feasible >= 30, "{robot}: {t:?}");
        assert_eq!(
            t.picks_feasible_done, t.picks_feasible,
            "{robot}:\n{failures}"
        );
        assert!(t.drawers >= 15, "{robot}: {t:?}");
        assert_eq!(
            t.drawers_opened_and_closed, t.drawers,
            "{robot}:\n{failures}"
        );
        assert!(t.put_downs >= 30, "{robot}: {t:?}");
        assert_eq!(t.put_downs_blocking, 0, "{robot}:\n{failures}");
        // The robot's belief and the simulated true world agree after every case.
        assert_eq!(t.belief_differs, 0, "{robot}:\n{failures}");
        assert!(
            t.unreachable_with_motion * 5 <= t.picks_unreachable,
            "{robot}: F called more than one in five reachable objects unreachable:\n{failures}"
        );
        assert!(
            t.searches_found * 10 >= t.searches * 9,
            "{robot}: {}/{} searches found:\n{failures}",
            t.searches_found,
            t.searches
        );
    }
}
