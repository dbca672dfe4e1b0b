//! `inteliplan bench skills`: the skill library in generated homes (`scene generate`), on each
//! robot, judged against what F (the motion planner's feasibility) said beforehand.
//!
//! In every home, from a fresh copy of the home each time, the robot starting at the person:
//! - **picks**: every object on furniture, in a drawer (opened first) or in a container. F is
//!   asked from where the robot stands, as a turn does; where it says feasible the robot goes
//!   there and picks (success counts); where it says unreachable, a much harder search for a
//!   collision-free grasp pose (`MotionPlanner::grasp_motion_exists`) checks the reason;
//! - **put-downs**: each picked object is put on the nearest other surface; the objects there
//!   that F reached before must still be reachable after (a put-down the skill refuses, saying
//!   why, is counted apart);
//! - **drawers**: every drawer opened and closed again from its cabinet;
//! - **searches**: every object the camera does not see from the start but would see from some
//!   site is searched for the way a turn does (`agent::search_views`, `agent::look_from`):
//!   found before asking counts.
//!
//! Prints one table row per robot (percentages and counts), the median seconds per home, and
//! the first failures with their reasons.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Instant;

use serde::Serialize;

use super::median;
use crate::adapters::bridge::{Bridge, ExecError, Skills};
use crate::adapters::vision::{Detector, SimCamera};
use crate::agent::{Body, look_from, views_for};
use crate::domain::feasibility::MotionPlanner;
use crate::domain::skills::{ReachTable, Step};
use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, World};
use crate::front::session::SessionBuilder;

pub struct SkillsBenchArgs<'a> {
    pub root: &'a Path,
    pub robots: &'a [String],
    pub homes: usize,
    /// The first home's seed; the others follow.
    pub seed: u64,
    pub json: bool,
}

/// Put-downs go to surfaces no higher than this (generated homes keep tall shelves out of the
/// arm's reach on purpose).
const PUT_DOWN_MAX_TOP_M: f64 = 1.2;

/// How many failures of each kind a row lists.
const SHOWN_FAILURES: usize = 12;

/// Counts over every home for one robot.
#[derive(Debug, Default, Serialize)]
pub struct Tally {
    pub robot: String,
    pub homes: usize,
    pub objects: usize,
    pub picks_feasible: usize,
    pub picks_feasible_done: usize,
    pub picks_unreachable: usize,
    /// F said unreachable, yet the harder search found a collision-free motion to the grasp.
    pub unreachable_with_motion: usize,
    pub drawers: usize,
    pub drawers_opened_and_closed: usize,
    pub put_downs: usize,
    pub put_downs_done: usize,
    /// Refused with a reason (no free spot, every spot would block something, no motion there).
    pub put_downs_refused: usize,
    /// Done, and an object F reached on that surface before is out of reach after.
    pub put_downs_blocking: usize,
    /// Cases after which the robot's belief and the simulated true world disagree about where
    /// something is, what is held or which drawers are open.
    pub belief_differs: usize,
    pub searches: usize,
    pub searches_found: usize,
    pub seconds_per_home: Vec<f64>,
    /// How long F took for each object it called reachable, and for each it called unreachable.
    pub f_ms_feasible: Vec<f64>,
    pub f_ms_unreachable: Vec<f64>,
    /// `seed N: what: why`, the first few of each kind.
    pub failures: Vec<String>,
}

impl Tally {
    fn fail(&mut self, kind: &str, text: String) {
        let prefix = format!("{kind} ");
        if self
            .failures
            .iter()
            .filter(|f| f.starts_with(&prefix))
            .count()
            < SHOWN_FAILURES
        {
            self.failures.push(format!("{kind} {text}"));
        }
    }
}

fn pct(k: usize, n: usize) -> String {
    if n == 0 {
        "—".to_string()
    } else {
        format!("{:.1} % ({k}/{n})", 100.0 * k as f64 / n as f64)
    }
}

/// The counts for `robot` over the generated homes of `seeds` (what the table prints, and
/// what `tests/suite/skills_motion.rs` checks).
pub fn measure(root: &Path, robot: &str, seeds: std::ops::Range<u64>) -> anyhow::Result<Tally> {
    let mut t = Tally {
        robot: robot.to_string(),
        ..Tally::default()
    };
    for seed in seeds {
        let started = Instant::now();
        let text = crate::domain::world::generate::generate(seed);
        let path = PathBuf::from(format!("generated-{seed}.toml"));
        let session = SessionBuilder::new(root, robot)
            .scene_text(&path, &text)
            .load()?;
        let home = Home {
            seed,
            world: session.world.clone(),
            planner: Rc::new(RefCell::new(session.planner())),
            camera: SimCamera::new(&session.robot, seed),
            robot: session.robot.clone(),
        };
        home.measure(&mut t);
        t.homes += 1;
        t.seconds_per_home.push(started.elapsed().as_secs_f64());
    }
    Ok(t)
}

pub fn skills(args: &SkillsBenchArgs<'_>) -> anyhow::Result<()> {
    let seeds = args.seed..args.seed + args.homes as u64;
    let tallies = args
        .robots
        .iter()
        .map(|r| measure(args.root, r, seeds.clone()))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&tallies)?);
    } else {
        print_table(&tallies, args);
    }
    Ok(())
}

fn print_table(tallies: &[Tally], args: &SkillsBenchArgs<'_>) {
    println!(
        "skills in {} generated homes (seeds {}–{}), each from a fresh copy of the home:",
        args.homes,
        args.seed,
        args.seed + args.homes.saturating_sub(1) as u64
    );
    println!(
        "| robot | objects | pick where F feasible | F unreachable | … yet a motion exists | drawers opened and closed | put-downs done | refused (with why) | made something unreachable | belief ≠ truth | searches found before asking | F ms, reachable / unreachable (median) | s per home (median) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for t in tallies {
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} / {:.1} | {:.1} |",
            t.robot,
            t.objects,
            pct(t.picks_feasible_done, t.picks_feasible),
            t.picks_unreachable,
            t.unreachable_with_motion,
            pct(t.drawers_opened_and_closed, t.drawers),
            pct(t.put_downs_done, t.put_downs),
            t.put_downs_refused,
            t.put_downs_blocking,
            t.belief_differs,
            pct(t.searches_found, t.searches),
            median(&t.f_ms_feasible),
            median(&t.f_ms_unreachable),
            median(&t.seconds_per_home)
        );
    }
    for t in tallies.iter().filter(|t| !t.failures.is_empty()) {
        println!("\n{}:", t.robot);
        for f in &t.failures {
            println!("  {f}");
        }
    }
}

/// One generated home on one robot.
struct Home {
    seed: u64,
    world: World,
    planner: Rc<RefCell<MotionPlanner>>,
    /// The camera, to tell where an object could be seen from (the search's cases).
    camera: SimCamera,
    robot: crate::motion::robot::Robot,
}

impl Home {
    /// The skills on the robot in a fresh copy of the home.
    fn bridge(&self) -> Skills {
        Skills::simulated(
            self.planner.clone(),
            &self.robot,
            self.world.clone(),
            self.seed,
        )
    }

    fn measure(&self, t: &mut Tally) {
        for d in &self.world.drawers {
            self.drawer(&d.id, &d.cabinet, t);
        }
        for o in &self.world.objects {
            t.objects += 1;
            self.pick_and_put_down(&o.id, t);
            self.search(&o.id, t);
        }
    }

    /// Runs `steps` on `world`; the first failure, with the step it failed at.
    fn run(&self, bridge: &mut Skills, world: &mut World, steps: &[Step]) -> Result<(), String> {
        let origin = world.robot.at.clone();
        for s in steps {
            bridge
                .execute(world, s, &origin, &ReachTable::default())
                .map_err(|e| format!("{s}: {e}"))?;
        }
        Ok(())
    }

    fn drawer(&self, d: &DrawerId, cabinet: &SiteId, t: &mut Tally) {
        t.drawers += 1;
        let mut world = self.world.clone();
        let steps = [
            Step::GoTo(cabinet.clone()),
            Step::Open(d.clone()),
            Step::Close(d.clone()),
        ];
        let mut bridge = self.bridge();
        match self.run(&mut bridge, &mut world, &steps) {
            Ok(()) => {
                t.drawers_opened_and_closed += 1;
                self.compare(&format!("opening and closing the {d}"), &world, &bridge, t);
            }
            Err(why) => t.fail("drawer", format!("seed {}: {why}", self.seed)),
        }
    }

    fn pick_and_put_down(&self, o: &ObjectId, t: &mut Tally) {
        let mut world = self.world.clone();
        let mut bridge = self.bridge();
        let Some(obj) = world.object(o) else { return };
        let (site, first) = match world.location_of(obj) {
            Location::On(s) | Location::Inside(s) => (s, Vec::new()),
            Location::In(d) => {
                let Some(cabinet) = world.drawer(&d).map(|dr| dr.cabinet.clone()) else {
                    return;
                };
                (cabinet.clone(), vec![Step::GoTo(cabinet), Step::Open(d)])
            }
            _ => return,
        };
        // A drawer that does not open is the drawers' count; the pick is not tried.
        if self.run(&mut bridge, &mut world, &first).is_err() {
            return;
        }
        // F from where the robot stands, as at the start of a turn.
        let started = Instant::now();
        let f = self.planner.borrow_mut().reach(&world, o);
        let ms = started.elapsed().as_secs_f64() * 1e3;
        if let Err(why) = f {
            t.f_ms_unreachable.push(ms);
            t.picks_unreachable += 1;
            if self.planner.borrow_mut().grasp_motion_exists(&world, o) {
                t.unreachable_with_motion += 1;
                t.fail(
                    "F-unreachable",
                    format!("seed {}: {o}: {why}; a motion exists", self.seed),
                );
            }
            return;
        }
        t.f_ms_feasible.push(ms);
        t.picks_feasible += 1;
        let mut pick = vec![Step::Pick(o.clone())];
        if world.robot.at != site {
            pick.insert(0, Step::GoTo(site.clone()));
        }
        if let Err(why) = self.run(&mut bridge, &mut world, &pick) {
            t.fail("pick", format!("seed {}: {o}: {why}", self.seed));
            return;
        }
        t.picks_feasible_done += 1;
        self.put_down(&mut bridge, &mut world, o, &site, t);
    }

    /// Puts the held `o` on the surface nearest `from` (not a container, not `from` itself).
    fn put_down(
        &self,
        bridge: &mut Skills,
        world: &mut World,
        o: &ObjectId,
        from: &SiteId,
        t: &mut Tally,
    ) {
        let Some(here) = world.stand_pose(from) else {
            return;
        };
        let Some(to) = world
            .furniture
            .iter()
            .filter(|f| !f.container && &f.id != from && f.top_m() <= PUT_DOWN_MAX_TOP_M)
            .filter_map(|f| Some((world.stand_pose(&f.id)?, f.id.clone())))
            .min_by(|a, b| {
                let d =
                    |p: &crate::common::geometry::Pose2| (p.x_m - here.x_m).hypot(p.y_m - here.y_m);
                d(&a.0).total_cmp(&d(&b.0))
            })
            .map(|(_, id)| id)
        else {
            return;
        };
        if self.run(bridge, world, &[Step::GoTo(to.clone())]).is_err() {
            return;
        }
        t.put_downs += 1;
        let reachable = |world: &World| self.planner.borrow_mut().reachable_on(world, &to, o);
        let before = reachable(world);
        let origin = world.robot.at.clone();
        match bridge.execute(
            world,
            &Step::Place(o.clone()),
            &origin,
            &ReachTable::default(),
        ) {
            Ok(_) => {
                t.put_downs_done += 1;
                self.compare(&format!("putting the {o} on the {to}"), world, bridge, t);
                let after = reachable(world);
                if let Some(lost) = before.iter().find(|q| !after.contains(q)) {
                    t.put_downs_blocking += 1;
                    t.fail(
                        "put-down",
                        format!(
                            "seed {}: the {o} on the {to} put the {lost} out of reach",
                            self.seed
                        ),
                    );
                }
            }
            Err(
                e @ (ExecError::NoFreeSpot { .. }
                | ExecError::WouldBlock { .. }
                | ExecError::Full { .. }
                | ExecError::CannotPlace { .. }),
            ) => {
                t.put_downs_refused += 1;
                t.fail("put-down-refused", format!("seed {}: {e}", self.seed));
            }
            Err(e) => t.fail(
                "put-down",
                format!("seed {}: the {o} on the {to}: {e}", self.seed),
            ),
        }
    }

    /// Counts (and lists) a belief that disagrees with the simulation's true world.
    fn compare(&self, case: &str, belief: &World, bridge: &Skills, t: &mut Tally) {
        let Some(truth) = bridge.link().truth() else {
            return;
        };
        let (b, w) = (belief.symbolic(), truth.symbolic());
        let differs = b
            .locations
            .iter()
            .find(|(o, l)| w.locations.get(*o) != Some(l))
            .map(|(o, l)| format!("the {o}: believed {l}, is {:?}", w.locations.get(o)))
            .or_else(|| {
                (b.holding != w.holding)
                    .then(|| format!("holding {:?}, is {:?}", b.holding, w.holding))
            })
            .or_else(|| {
                (b.drawers_open != w.drawers_open)
                    .then(|| format!("drawers {:?}, are {:?}", b.drawers_open, w.drawers_open))
            });
        if let Some(d) = differs {
            t.belief_differs += 1;
            t.fail("belief", format!("seed {}: after {case}: {d}", self.seed));
        }
    }

    /// Whether the camera sees `o` with the robot where `world` says.
    fn sees(&self, world: &World, o: &ObjectId) -> bool {
        let mut camera = self.camera.clone();
        camera
            .observe(world, std::slice::from_ref(o))
            .iter()
            .any(|d| d.seen.is_some())
    }

    fn search(&self, o: &ObjectId, t: &mut Tally) {
        let mut world = self.world.clone();
        if self.sees(&world, o) {
            return;
        }
        let visible_somewhere = world.sites().into_iter().any(|s| {
            let mut there = world.clone();
            there.stage_robot_at(s.as_str()).is_ok() && self.sees(&there, o)
        });
        if !visible_somewhere {
            return;
        }
        t.searches += 1;
        let mut bridge = self.bridge();
        let views = views_for(&world, o, bridge.link());
        let origin = world.robot.at.clone();
        let looked = look_from(
            &views,
            Body {
                world: &mut world,
                bridge: &mut bridge,
            },
            o,
            &origin,
            &ReachTable::default(),
            |_, _, _, _, _| {},
        );
        if looked.found {
            t.searches_found += 1;
        } else {
            let tried: Vec<String> = looked.tried.iter().map(ToString::to_string).collect();
            t.fail(
                "search",
                format!(
                    "seed {}: the {o} ({}) not seen from the {}",
                    self.seed,
                    self.world
                        .object(o)
                        .map_or_else(String::new, |x| self.world.location_of(x).to_string()),
                    tried.join(", the ")
                ),
            );
        }
    }
}
