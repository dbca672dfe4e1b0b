//! Feasibility F from the motion planner: for every object of a world state, whether a
//! collision-free whole-body path leads from the robot's current configuration to the object's
//! pre-grasp point (the reachability graph, `motion::graph`), its cost and waypoints — or why not.
//!
//! Owns the graph of one (robot, scene): built from the furniture once (cached on disk by content),
//! queried with the movable obstacles of the moment (objects, open drawers). Objects in a drawer
//! are judged with the drawer pulled out, as the robot opens it first. The reach envelope only
//! words the answer when a target is simply too high or too low.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::common::geometry::{Aabb, Pose2};
use crate::domain::skills::{self, ReachTable, Violation};
use crate::domain::world::{Location, ObjectId, SiteId, World};
use crate::motion::base::{Floor, Turn, headings};
use crate::motion::graph::{Endpoint, Graph, GraphConfig, Infeasible, PathPlan};
use crate::motion::reach::{ReachEnvelope, ReachLimit};
use crate::motion::robot::Robot;
use crate::motion::traj::{TrajOptimizer, TrajOptions, resample};

/// The graph's workspace for a scene: its rooms, from just above the floor to 1.5 m. A scene
/// without rooms gets the box around its furniture, places and objects, 1 m larger all round.
pub fn workspace(world: &World) -> Aabb {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut add = |x: f64, y: f64| {
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    };
    for r in &world.rooms {
        add(r.min[0], r.min[1]);
        add(r.max[0], r.max[1]);
    }
    if world.rooms.is_empty() {
        for f in &world.furniture {
            let b = f.aabb();
            add(b.min[0] - 1.0, b.min[1] - 1.0);
            add(b.max[0] + 1.0, b.max[1] + 1.0);
        }
        for p in &world.places {
            add(p.pose.x_m - 1.0, p.pose.y_m - 1.0);
            add(p.pose.x_m + 1.0, p.pose.y_m + 1.0);
        }
        for o in &world.objects {
            add(o.position[0] - 1.0, o.position[1] - 1.0);
            add(o.position[0] + 1.0, o.position[1] + 1.0);
        }
        let b = world.robot.base;
        add(b.x_m - 1.0, b.y_m - 1.0);
        add(b.x_m + 1.0, b.y_m + 1.0);
    }
    Aabb {
        min: [lo[0], lo[1], 0.05],
        max: [hi[0], hi[1], 1.5],
    }
}

/// Where graphs are cached: `$INTELIPLAN_CACHE`, else `$XDG_CACHE_HOME/inteliplan`, else
/// `~/.cache/inteliplan`.
pub fn cache_dir() -> Option<PathBuf> {
    crate::common::paths::user_path(
        "INTELIPLAN_CACHE",
        crate::common::paths::Kind::Cache,
        "inteliplan",
    )
}

/// A reached object: the path's cost and its whole-body waypoints.
#[derive(Debug, Clone)]
pub struct Reached {
    pub cost: f64,
    pub path: Arc<PathPlan>,
}

pub struct MotionPlanner {
    envelope: ReachEnvelope,
    base_radius_m: f64,
    graph: Graph,
    smoother: TrajOptimizer,
    nominal: Vec<f64>,
    /// Whether the graph came from the disk cache.
    pub from_cache: bool,
}

/// Base poses of a drive are at most this far apart (the resolution the robot is checked at).
const DRIVE_STEP_M: f64 = 0.05;
const DRIVE_STEP_RAD: f64 = 0.05;
/// How much wider the trajectory optimiser's collision margin is than the checks'.
const POLISH_EXTRA_MARGIN_M: f64 = 0.01;
/// How far a base backs away from furniture to find room to turn.
const MAX_BACK_OFF_M: f64 = 0.5;

/// Objects within this distance (centre to centre, horizontally) of an unreachable one are
/// tried as what blocks it.
const BLOCKER_RADIUS_M: f64 = 0.35;
/// At most this many of them are tried (each is one more graph query).
const MAX_BLOCKER_TRIES: usize = 3;

/// After this many nodes added by queries, the graph goes back to what was built (long sessions
/// must not grow it without bound).
const MAX_QUERY_NODES: usize = 600;

/// How far above a top the hand must get at least to let something go there.
const PLACE_ABOVE_TOP_M: f64 = 0.02;

/// Rounds of base placements `grasp_motion_exists` tries (a query tries four).
const GRASP_MOTION_TRIES: usize = 16;

impl MotionPlanner {
    /// The planner for `robot` among `world`'s furniture; `cache` holds built graphs.
    pub fn new(robot: &Robot, world: &World, cache: Option<&Path>) -> MotionPlanner {
        let statics = world.static_obstacles();
        let (graph, from_cache) = Graph::load_or_build(
            robot,
            &statics,
            workspace(world),
            GraphConfig::default(),
            cache,
        );
        let mut nominal = vec![0.0; graph.chain().dof()];
        graph.chain().vars_of(&robot.nominal(), &mut nominal);
        MotionPlanner {
            envelope: ReachEnvelope::from_robot(robot),
            base_radius_m: robot.config.base_radius_m,
            graph,
            smoother: TrajOptimizer::new(robot),
            nominal,
            from_cache,
        }
    }

    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    pub fn graph_mut(&mut self) -> &mut Graph {
        &mut self.graph
    }

    /// The robot's configuration now: its base pose, the arm in the nominal pose.
    pub fn current(&self, world: &World) -> Vec<f64> {
        let mut x = self.nominal.clone();
        let b = world.robot.base;
        x[0] = b.x_m;
        x[1] = b.y_m;
        x[2] = b.yaw_rad;
        x
    }

    /// The movable obstacles of `world` without `except` (the object being reached, if any).
    fn movable(world: &World, except: Option<&ObjectId>) -> Vec<Aabb> {
        world
            .movable_obstacles()
            .into_iter()
            .filter(|(n, _)| except.is_none_or(|o| n != o.as_str()))
            .map(|(_, b)| b)
            .collect()
    }

    /// F for one object.
    pub fn reach(&mut self, world: &World, o: &ObjectId) -> Result<Reached, Violation> {
        let obj = world
            .object(o)
            .ok_or_else(|| Violation::Unknown(o.to_string()))?;
        match world.location_of(obj) {
            Location::Held => {
                return Ok(Reached {
                    cost: 0.0,
                    path: Arc::new(PathPlan {
                        nodes: Vec::new(),
                        waypoints: vec![self.current(world)],
                        cost: 0.0,
                        from_library: false,
                    }),
                });
            }
            Location::Floor => return Err(Violation::OnFloor(o.clone())),
            _ => {}
        }
        let judged = Self::drawer_out(world, o)?;
        let goal =
            skills::pregrasp_point(&judged, o).ok_or_else(|| Violation::Unknown(o.to_string()))?;
        if self.graph.nodes.len() > self.graph.built_nodes + MAX_QUERY_NODES {
            self.graph.reset_to_built();
        }
        let extra = Self::movable(&judged, Some(o));
        let start = Endpoint::Config(self.current(world));
        let goal = Self::grasp_endpoint(&judged, o, goal);
        match self.graph.query(&start, &goal, &extra) {
            Ok(path) => Ok(Reached {
                cost: path.cost,
                path,
            }),
            Err(why) => {
                if why != Infeasible::OutOfWorkspace
                    && let Some(by) = self.blocker(&judged, o, &goal, &start)
                {
                    return Err(Violation::Blocked {
                        object: o.clone(),
                        by,
                    });
                }
                Err(self.explain(&judged, o, why))
            }
        }
    }

    /// The objects on top of `site` (but `except`) that F reaches from where the robot stands.
    pub fn reachable_on(
        &mut self,
        world: &World,
        site: &SiteId,
        except: &ObjectId,
    ) -> Vec<ObjectId> {
        let on = Location::On(site.clone());
        world
            .objects
            .iter()
            .filter(|q| &q.id != except && world.location_of(q) == on)
            .filter(|q| self.reach(world, &q.id).is_ok())
            .map(|q| q.id.clone())
            .collect()
    }

    /// `world` as F judges a grasp of `o` in it: with `o`'s drawer pulled all the way out when it
    /// lies in one.
    fn drawer_out<'w>(
        world: &'w World,
        o: &ObjectId,
    ) -> Result<std::borrow::Cow<'w, World>, Violation> {
        let Some(Location::In(d)) = world.object(o).map(|obj| world.location_of(obj)) else {
            return Ok(std::borrow::Cow::Borrowed(world));
        };
        let mut opened = world.clone();
        let travel = world.drawer(&d).map_or(0.0, |dr| dr.travel_m);
        if !opened.slide_drawer(&d, travel) {
            return Err(Violation::Unknown(d.to_string()));
        }
        Ok(std::borrow::Cow::Owned(opened))
    }

    /// The hand at `goal` to take `o`, standing about where the robot stands at the furniture
    /// it is on or in (the IK's start when its first seeds find no pose).
    fn grasp_endpoint(world: &World, o: &ObjectId, goal: [f64; 3]) -> Endpoint {
        let stand = world
            .object(o)
            .and_then(|obj| world.furniture_holding(obj))
            .and_then(|f| world.stand_pose(&f.id));
        match stand {
            Some(b) => Endpoint::PositionFrom(goal, [b.x_m, b.y_m, b.yaw_rad]),
            None => Endpoint::Position(goal),
        }
    }

    /// The object standing in the way of `o`: the nearest of the objects next to it whose
    /// removal alone lets the planner through (a few are tried, nearest first).
    fn blocker(
        &mut self,
        world: &World,
        o: &ObjectId,
        goal: &Endpoint,
        start: &Endpoint,
    ) -> Option<ObjectId> {
        let target = world.object(o)?.position;
        let mut near: Vec<(f64, &crate::domain::world::Object)> = world
            .objects
            .iter()
            .filter(|other| &other.id != o && world.robot.holding.as_ref() != Some(&other.id))
            .map(|other| {
                let d = (other.position[0] - target[0]).hypot(other.position[1] - target[1]);
                (d, other)
            })
            .filter(|(d, _)| *d <= BLOCKER_RADIUS_M)
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, candidate) in near.into_iter().take(MAX_BLOCKER_TRIES) {
            let mut without = world.clone();
            without.objects.retain(|x| x.id != candidate.id);
            let extra = Self::movable(&without, Some(o));
            if self.graph.query(start, goal, &extra).is_ok() {
                return Some(candidate.id.clone());
            }
        }
        None
    }

    fn explain(&self, world: &World, o: &ObjectId, why: Infeasible) -> Violation {
        let height = world
            .object(o)
            .map(|obj| obj.position[2] + (obj.size_m[2] / 2.0).min(0.05))
            .unwrap_or(0.0);
        if why == Infeasible::OutOfWorkspace
            && let Err(limit @ (ReachLimit::TooHigh { .. } | ReachLimit::TooLow { .. })) =
                self.envelope.check(height, 0.0)
        {
            return Violation::OutOfReach {
                object: o.clone(),
                limit,
            };
        }
        let why = match why {
            Infeasible::OutOfWorkspace => "it is out of my arm's workspace".to_string(),
            Infeasible::InCollision => {
                "every way my arm could reach it collides with something".to_string()
            }
            Infeasible::NoPath => "I found no collision-free way to get my hand there".to_string(),
        };
        Violation::Unreachable {
            object: o.clone(),
            why,
        }
    }

    /// Whether some collision-free motion from where the robot stands puts the hand at `o`'s
    /// grasp point (its drawer pulled out if it is in one), searched far harder than `reach`
    /// does (`Graph::motion_exists`): what `reach`'s "unreachable" is checked against.
    pub fn grasp_motion_exists(&mut self, world: &World, o: &ObjectId) -> bool {
        let Ok(judged) = Self::drawer_out(world, o) else {
            return false;
        };
        let Some(goal) = skills::pregrasp_point(&judged, o) else {
            return false;
        };
        let extra = Self::movable(&judged, Some(o));
        let start = self.current(world);
        self.graph
            .motion_exists(&start, &goal, &extra, GRASP_MOTION_TRIES)
    }

    /// A collision-free whole-body path from the robot's configuration now to a configuration
    /// whose hand is at `goal`, among the furniture and the movable obstacles (without `except`).
    pub fn reach_point(
        &mut self,
        world: &World,
        goal: [f64; 3],
        except: Option<&ObjectId>,
    ) -> Result<Arc<PathPlan>, Infeasible> {
        if self.graph.nodes.len() > self.graph.built_nodes + MAX_QUERY_NODES {
            self.graph.reset_to_built();
        }
        let extra = Self::movable(world, except);
        let start = Endpoint::Config(self.current(world));
        self.graph.query(&start, &Endpoint::Position(goal), &extra)
    }

    /// A collision-free whole-body path from `from` (the robot's configuration now when `None`)
    /// to `goal`.
    pub fn path_to(
        &mut self,
        world: &World,
        from: Option<&[f64]>,
        goal: &[f64],
    ) -> Result<Arc<PathPlan>, Infeasible> {
        let extra: Vec<Aabb> = world
            .movable_obstacles()
            .into_iter()
            .map(|(_, b)| b)
            .collect();
        let start = Endpoint::Config(from.map_or_else(|| self.current(world), <[f64]>::to_vec));
        self.graph
            .query(&start, &Endpoint::Config(goal.to_vec()), &extra)
    }

    /// A smooth motion along a path to the hand position `goal` (a reachability-graph path,
    /// node to node): trajectory optimisation (`motion::traj`, accelerations squared, the hand
    /// at `goal` at the end, limits and 2 cm margins) initialised from it, interpolated to the
    /// check resolution and checked pose by pose against the furniture and the movable
    /// obstacles (without `except`). The path itself when the optimiser does not find a
    /// feasible, collision-free trajectory; `polished` says which it is.
    pub fn polish(
        &mut self,
        world: &World,
        path: &[Vec<f64>],
        goal: [f64; 3],
        except: Option<&ObjectId>,
    ) -> (Vec<Vec<f64>>, bool) {
        if path.len() < 3 {
            return (path.to_vec(), false);
        }
        let extra = Self::movable(world, except);
        let mut obstacles = world.static_obstacles();
        obstacles.extend(extra.iter().copied());
        // Angles that wrap made continuous, so resampling never swings the long way round.
        let wraps = self.graph.chain().wraps.clone();
        let mut unwrapped = vec![path[0].clone()];
        for x in &path[1..] {
            let prev = unwrapped.last().cloned().unwrap_or_default();
            unwrapped.push(
                x.iter()
                    .zip(&prev)
                    .zip(&wraps)
                    .map(|((v, p), &w)| {
                        if w {
                            p + crate::common::geometry::wrap_angle(v - p)
                        } else {
                            *v
                        }
                    })
                    .collect(),
            );
        }
        // A margin a centimetre wider than the check's: a constraint the optimiser holds just
        // to its tolerance, and the poses interpolated between its steps, stay clear of it.
        let options = TrajOptions {
            margin_m: self.graph.config.margin_m + POLISH_EXTRA_MARGIN_M,
            ..TrajOptions::default()
        };
        let init = resample(&unwrapped, options.steps);
        let t = self.smoother.optimize(
            &path[0],
            &nalgebra::Vector3::from(goal),
            &init,
            &obstacles,
            &options,
        );
        if !t.feasible {
            return (path.to_vec(), false);
        }
        let mut dense: Vec<Vec<f64>> = Vec::with_capacity(path.len());
        let mut prev = path[0].clone();
        for x in &t.x {
            let x: Vec<f64> = x
                .iter()
                .zip(&wraps)
                .map(|(v, &w)| {
                    if w {
                        crate::common::geometry::wrap_angle(*v)
                    } else {
                        *v
                    }
                })
                .collect();
            let mut seg = Vec::new();
            self.graph.interpolate(&prev, &x, &mut seg);
            if !dense.is_empty() {
                seg.remove(0);
            }
            dense.extend(seg);
            prev = x;
        }
        if dense.iter().all(|x| self.graph.config_free(x, &extra)) {
            (dense, true)
        } else {
            (path.to_vec(), false)
        }
    }

    /// Whether a whole-body configuration is free of the furniture and of `world`'s movable
    /// obstacles.
    pub fn config_free(&mut self, world: &World, x: &[f64]) -> bool {
        let movable: Vec<Aabb> = world
            .movable_obstacles()
            .into_iter()
            .map(|(_, b)| b)
            .collect();
        self.graph.config_free(x, &movable)
    }

    /// The whole-body configurations of a drive from where the robot is to `goal` (arm in the
    /// driving pose), every pose checked for collision with the furniture and what sticks out
    /// of it (open drawers); the reason when there is none.
    pub fn drive(
        &mut self,
        world: &World,
        goal: Pose2,
        site: &SiteId,
    ) -> Result<Vec<Vec<f64>>, Violation> {
        let (boxes, movable) = Self::driving_obstacles(world);
        // The footprint grows by the collision margin too, and a centimetre of slack: stand poses
        // keep 5 cm, so they stay reachable.
        let grow = self.base_radius_m + self.graph.config.margin_m + 0.01;
        let floor = Floor::new(&boxes, workspace(world), grow);
        let b = world.robot.base;
        let no_route = |why: String| Violation::NoRoute {
            site: site.clone(),
            why,
        };
        let route = floor
            .route([b.x_m, b.y_m], [goal.x_m, goal.y_m], DRIVE_STEP_M)
            .map_err(|e| no_route(e.to_string()))?;
        // Where to turn: evenly on the way, else on the spot where there is most room, before
        // driving, or on arrival (a square base turned 45° is wider than its radius).
        let roomiest = (0..route.len())
            .max_by(|&i, &j| {
                floor
                    .clearance(route[i])
                    .total_cmp(&floor.clearance(route[j]))
            })
            .unwrap_or(0);
        let mut hit = [b.x_m, b.y_m, b.yaw_rad];
        'turns: for turn in [
            Turn::Along,
            Turn::At(roomiest),
            Turn::At(0),
            Turn::At(route.len() - 1),
        ] {
            let poses = headings(&route, b.yaw_rad, goal.yaw_rad, turn, DRIVE_STEP_RAD);
            let mut path = Vec::with_capacity(poses.len());
            for p in poses {
                let mut x = self.nominal.clone();
                x[..3].copy_from_slice(&p);
                if !self.graph.config_free(&x, &movable) {
                    hit = p;
                    continue 'turns;
                }
                path.push(x);
            }
            return Ok(path);
        }
        Err(no_route(format!(
            "my body would hit something at ({:.2}, {:.2})",
            hit[0], hit[1]
        )))
    }

    /// What a driving or turning base must miss: the floor's boxes (furniture and what sticks
    /// out of it: open drawers; objects stand on furniture, so their footprints are inside it)
    /// and the movable obstacles the whole body is checked against (what was handed over is
    /// with the person, not in the robot's way).
    fn driving_obstacles(world: &World) -> (Vec<Aabb>, Vec<Aabb>) {
        let handed: Vec<&str> = world
            .objects
            .iter()
            .filter(|o| matches!(world.location_of(o), Location::At(_)))
            .map(|o| o.id.as_str())
            .collect();
        let mut boxes: Vec<Aabb> = world.furniture.iter().map(|f| f.aabb()).collect();
        let mut movable: Vec<Aabb> = Vec::new();
        for (name, b) in world.movable_obstacles() {
            if world.object(&ObjectId::new(name.as_str())).is_none() {
                boxes.push(b);
            }
            if !handed.contains(&name.as_str()) {
                movable.push(b);
            }
        }
        (boxes, movable)
    }

    /// The whole-body configurations of turning on the spot by `yaw_rad` (counter-clockwise
    /// positive; arm in the driving pose), poses at most `DRIVE_STEP_RAD` apart, each checked
    /// for collision. A half turn that hits something one way is tried the other way; where
    /// there is no room to turn (a square base beside a table), the robot first backs away, in
    /// `DRIVE_STEP_M` steps, up to `MAX_BACK_OFF_M`.
    pub fn turn(&mut self, world: &World, yaw_rad: f64) -> Result<Vec<Vec<f64>>, Violation> {
        let (_, movable) = Self::driving_obstacles(world);
        let b = world.robot.base;
        let half = (yaw_rad.abs() - std::f64::consts::PI).abs() < 1e-9;
        let ways: &[f64] = if half {
            &[yaw_rad, -yaw_rad]
        } else {
            &[yaw_rad]
        };
        let pose = |x: f64, y: f64, yaw: f64| {
            let mut q = self.nominal.clone();
            q[0] = x;
            q[1] = y;
            q[2] = crate::common::geometry::wrap_angle(yaw);
            q
        };
        let (s, c) = b.yaw_rad.sin_cos();
        let backs = (MAX_BACK_OFF_M / DRIVE_STEP_M).round() as usize;
        let mut path: Vec<Vec<f64>> = Vec::new();
        for k in 0..=backs {
            let d = k as f64 * DRIVE_STEP_M;
            let (x, y) = (b.x_m - c * d, b.y_m - s * d);
            let here = pose(x, y, b.yaw_rad);
            if !self.graph.config_free(&here, &movable) {
                break;
            }
            path.push(here);
            for &delta in ways {
                let n = ((delta.abs() / DRIVE_STEP_RAD).ceil() as usize).max(1);
                let turn: Vec<Vec<f64>> = (1..=n)
                    .map(|i| pose(x, y, b.yaw_rad + delta * i as f64 / n as f64))
                    .collect();
                if turn.iter().all(|q| self.graph.config_free(q, &movable)) {
                    path.extend(turn);
                    return Ok(path);
                }
            }
        }
        Err(Violation::NoRoomToTurn {
            why: format!(
                "my body would hit something whichever way I turn, and backing away up to {:.0} cm does not make room",
                MAX_BACK_OFF_M * 100.0
            ),
        })
    }

    /// F for every object of `world`.
    pub fn table(&mut self, world: &World) -> ReachTable {
        let all: Vec<ObjectId> = world.objects.iter().map(|o| o.id.clone()).collect();
        self.table_for(world, &all)
    }

    /// F for the given objects (the others are absent from the table: not reachable this turn).
    pub fn table_for(&mut self, world: &World, objects: &[ObjectId]) -> ReachTable {
        let mut entries = BTreeMap::new();
        for o in objects {
            if !entries.contains_key(o) {
                let r = self.reach(world, o).map(|r| r.cost);
                entries.insert(o.clone(), r);
            }
        }
        ReachTable {
            entries,
            surfaces: surfaces_out_of_reach(&self.envelope, world),
        }
    }
}

/// The furniture whose top (a container's rim) the hand cannot get above, by the reach envelope:
/// a place there is refused before the robot moves, not found out at the shelf.
pub fn surfaces_out_of_reach(
    envelope: &ReachEnvelope,
    world: &World,
) -> BTreeMap<SiteId, ReachLimit> {
    world
        .furniture
        .iter()
        .filter_map(
            |f| match envelope.check(f.top_m() + PLACE_ABOVE_TOP_M, 0.0) {
                Err(limit @ ReachLimit::TooHigh { .. }) => Some((f.id.clone(), limit)),
                _ => None,
            },
        )
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_tall_shelves_are_too_high_to_put_things_on() {
        // Every scene has one tall shelf (1.75 to 1.9 m) among tables and counters of at most
        // 0.9 m: for either robot, that shelf and nothing else.
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        for robot in ["hsr", "pr2"] {
            let robot = Robot::load(&root.join("robots").join(robot)).unwrap();
            let envelope = ReachEnvelope::from_robot(&robot);
            for (scene, tall) in [
                ("home", "kitchen shelf"),
                ("loft", "wall shelf"),
                ("apartment", "bookshelf"),
                ("cottage", "pantry shelf"),
            ] {
                let path = root.join(format!("datasets/scenes/{scene}.toml"));
                let world = World::load(&path, robot.config.base_radius_m).unwrap();
                let high = surfaces_out_of_reach(&envelope, &world);
                let names: Vec<&str> = high.keys().map(SiteId::as_str).collect();
                assert_eq!(names, [tall], "{scene}");
                assert!(
                    matches!(high[&SiteId::new(tall)], ReachLimit::TooHigh { .. }),
                    "{scene}"
                );
            }
        }
    }

    #[test]
    fn a_scene_without_rooms_still_has_a_workspace() {
        let (mut world, _) = crate::testing::home();
        let with_rooms = workspace(&world);
        assert_eq!((with_rooms.min[0], with_rooms.max[0]), (0.0, 8.0));
        world.rooms.clear();
        let w = workspace(&world);
        assert!(w.min[0].is_finite() && w.max[0] > w.min[0] && w.max[1] > w.min[1]);
        assert!(w.min[0] <= -0.5 && w.max[1] >= 5.5, "{w:?}");
        let robot = crate::testing::hsr();
        let mut planner = MotionPlanner::new(&robot, &world, None);
        assert!(planner.reach(&world, &ObjectId::new("apple")).is_ok());
    }

    #[test]
    fn a_polished_pick_is_shorter_collision_free_and_ends_at_the_grasp() {
        let (mut world, _) = crate::testing::home();
        let robot = crate::testing::hsr();
        let mut planner = MotionPlanner::new(&robot, &world, None);
        let table = SiteId::new("kitchen table");
        world.robot.base = world.stand_pose(&table).unwrap();
        world.robot.at = table;
        let apple = ObjectId::new("apple");
        let raw = planner
            .reach(&world, &apple)
            .unwrap()
            .path
            .waypoints
            .clone();
        let goal = skills::pregrasp_point(&world, &apple).unwrap();
        let (smooth, polished) = planner.polish(&world, &raw, goal, Some(&apple));
        assert!(polished);
        assert_eq!(smooth[0], raw[0], "starts where the robot is");
        let length = |p: &[Vec<f64>]| -> f64 {
            p.windows(2)
                .map(|w| {
                    w[0].iter()
                        .zip(&w[1])
                        .map(|(a, b)| crate::common::geometry::wrap_angle(b - a).powi(2))
                        .sum::<f64>()
                        .sqrt()
                })
                .sum()
        };
        assert!(
            length(&smooth) < length(&raw),
            "{} vs {}",
            length(&smooth),
            length(&raw)
        );
        let movable: Vec<Aabb> = world
            .movable_obstacles()
            .into_iter()
            .filter(|(n, _)| n != "apple")
            .map(|(_, b)| b)
            .collect();
        let graph = planner.graph_mut();
        for w in smooth.windows(2) {
            let mut seg = Vec::new();
            graph.interpolate(&w[0], &w[1], &mut seg);
            assert!(
                seg.len() <= 2,
                "poses further apart than the check resolution"
            );
        }
        assert!(smooth.iter().all(|x| graph.config_free(x, &movable)));
        let tip = robot
            .link_pose(
                &{
                    let mut q = robot.nominal();
                    graph.chain().set_vars(smooth.last().unwrap(), &mut q);
                    q
                },
                &robot.config.end_effector,
            )
            .unwrap()
            .translation
            .vector;
        let miss = (tip - nalgebra::Vector3::from(goal)).norm();
        assert!(
            miss < 0.01,
            "the hand ends {miss} m from the pre-grasp point"
        );
    }
}
