//! The reachability graph of R-LGP §IV (with the thesis erratum: a node is validated by
//! `min_q |fk(q) − x₀|²` subject to the limits and collision, no big-M term).
//!
//! Nodes are end-effector positions sampled uniformly in the workspace, each validated by
//! whole-body IK (position only, pulled towards the nominal pose, collision-free with a margin)
//! into (x, q, c) with c the posture cost |q_arm − q_nominal|². Edges join each node to its k
//! nearest (in x) and cost `w_x|x₁−x₂| + w_q|q₁−q₂| + w_c(c₁+c₂)`; they are assumed free until a
//! query uses them (lazy). A query adds its start and goal nodes, runs Dijkstra, checks the
//! path's edges by interpolating in configuration space at a fixed resolution, deletes colliding
//! edges and plans again. Start or goal nodes that cannot connect are "enhanced": new nodes are
//! sampled around them from a Gaussian whose covariance shrinks each round. Solved queries go to
//! a library keyed by the sorted pair of endpoints, so a repeated or reversed query is a lookup.
//!
//! Deterministic per seed. The graph is built against the static obstacles (furniture); queries
//! check edges against the obstacles of the moment (objects, open drawers), and remember those
//! results only while the obstacles stay the same.

use ordered_float::OrderedFloat;
use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rustc_hash::FxHashMap as HashMap;
use std::sync::Arc;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};

use super::collision::{Body, Placement};
use super::ik::{IkOptions, IkSolver, IkTarget};
use super::kin::Chain;
use crate::common::geometry::{Aabb, wrap_angle};
use crate::motion::robot::Robot;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphConfig {
    pub nodes: usize,
    pub k: usize,
    pub w_x: f64,
    pub w_q: f64,
    pub w_c: f64,
    /// Clearance kept from every obstacle, metres.
    pub margin_m: f64,
    /// Interpolation step for edge checks: metres for prismatic joints, radians for the rest.
    pub step_m: f64,
    pub step_rad: f64,
    /// Base placements tried per node: 16 directions round the target per ring, three rings
    /// between these distances (m), facing it.
    pub base_tries: usize,
    pub base_ring_m: (f64, f64),
    /// Gaussian enhancement: rounds, samples per round, initial σ (m), shrink factor per round.
    pub enhance_rounds: usize,
    pub enhance_samples: usize,
    pub enhance_sigma_m: f64,
    pub enhance_shrink: f64,
    pub seed: u64,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            nodes: 200,
            k: 10,
            w_x: 1.0,
            w_q: 0.3,
            w_c: 0.05,
            margin_m: 0.02,
            step_m: 0.05,
            step_rad: 0.08,
            base_tries: 48,
            base_ring_m: (0.25, 0.8),
            enhance_rounds: 4,
            enhance_samples: 8,
            enhance_sigma_m: 0.4,
            enhance_shrink: 0.5,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// End-effector position.
    pub x: [f64; 3],
    /// Chain variables (base x, y, yaw, then the arm).
    pub q: Vec<f64>,
    /// Posture cost |q_arm − q_nominal|².
    pub cost: f64,
}

/// Why a goal cannot be reached.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Infeasible {
    /// No configuration within the joint limits puts the end effector there.
    OutOfWorkspace,
    /// Configurations reach it, but every one found is in collision.
    InCollision,
    /// Collision-free configurations reach it, but none connects to the start.
    NoPath,
}

impl std::fmt::Display for Infeasible {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::OutOfWorkspace => "out of the arm's workspace",
            Self::InCollision => "every way to reach it collides with something",
            Self::NoPath => "no collision-free path leads there",
        })
    }
}

/// A solved query: whole-body waypoints from start to goal (chain variables), densely enough
/// interpolated to be collision-checked at the robot's resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct PathPlan {
    pub nodes: Vec<usize>,
    pub waypoints: Vec<Vec<f64>>,
    pub cost: f64,
    /// Answered from the solution library.
    pub from_library: bool,
}

#[derive(Serialize, Deserialize)]
struct SavedGraph {
    key: String,
    nodes: Vec<Node>,
    edges: Vec<Vec<(usize, f64)>>,
    /// Samples the build drew: a graph read back draws them again, so that its generator (which
    /// Gaussian enhancement goes on drawing from) stands where the built graph's stood.
    samples: usize,
}

/// Most positions a build samples per node it keeps.
const ATTEMPTS_PER_NODE: usize = 20;

/// Most points between two configurations: far more than any segment within the joint limits
/// needs at the check resolution.
const MAX_INTERPOLATION_STEPS: usize = 100_000;

impl SavedGraph {
    /// What a cache file must be to be used: the same key, an edge list per node, edges to
    /// nodes that exist with finite non-negative costs, finite configurations of one value per
    /// joint of the chain, each within its joint's limits.
    fn check(&self, key: &str, limits: &[(f64, f64)], max_samples: usize) -> Result<(), String> {
        let dof = limits.len();
        if self.key != key {
            return Err("it was made for another robot, scene or configuration".into());
        }
        if self.samples > max_samples || self.samples < self.nodes.len() {
            return Err(format!(
                "{} samples for {} nodes (a build draws at least one a node, at most {max_samples})",
                self.samples,
                self.nodes.len()
            ));
        }
        if self.edges.len() != self.nodes.len() {
            return Err(format!(
                "{} nodes but {} edge lists",
                self.nodes.len(),
                self.edges.len()
            ));
        }
        for (i, n) in self.nodes.iter().enumerate() {
            if n.q.len() != dof
                || !n
                    .q
                    .iter()
                    .chain(&n.x)
                    .chain([&n.cost])
                    .all(|v| v.is_finite())
            {
                return Err(format!(
                    "node {i} is not a finite configuration of {dof} values"
                ));
            }
            // Continuous joints are wrapped; a little slack for rounding.
            if let Some(k) = n.q.iter().zip(limits).position(|(v, (lo, hi))| {
                let slack = 1e-6 * (1.0 + lo.abs().max(hi.abs()));
                *v < lo - slack - std::f64::consts::TAU || *v > hi + slack + std::f64::consts::TAU
            }) {
                return Err(format!(
                    "node {i} has joint {k} at {}, outside its limits {:?}",
                    n.q[k], limits[k]
                ));
            }
        }
        for (i, list) in self.edges.iter().enumerate() {
            if let Some(&(j, c)) = list
                .iter()
                .find(|&&(j, c)| j >= self.nodes.len() || j == i || !(c.is_finite() && c >= 0.0))
            {
                return Err(format!(
                    "node {i} has an edge to node {j} (cost {c}), which is not a node or not a cost"
                ));
            }
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EdgeState {
    Free,
    Blocked,
}

/// Where a query starts or ends.
#[derive(Debug, Clone, PartialEq)]
pub enum Endpoint {
    Config(Vec<f64>),
    Position([f64; 3]),
    /// The hand at a position, the base standing about where a person would stand to reach it
    /// (x, y, yaw): where the IK starts from when the first seeds find no pose.
    PositionFrom([f64; 3], [f64; 3]),
}

impl Endpoint {
    fn key(&self) -> EndpointKey {
        let q = |v: f64| (v * 1e6).round() as i64;
        match self {
            Endpoint::Config(x) => std::iter::once(0).chain(x.iter().map(|v| q(*v))).collect(),
            Endpoint::Position(p) => std::iter::once(1).chain(p.iter().map(|v| q(*v))).collect(),
            Endpoint::PositionFrom(p, b) => std::iter::once(2)
                .chain(p.iter().chain(b).map(|v| q(*v)))
                .collect(),
        }
    }
}

/// An endpoint quantised to 1e-6, as the solution library keys it.
type EndpointKey = Vec<i64>;

/// Rounds of other goal poses a query for a position tries after the first (`Graph::query`).
const GOAL_RETRY_ROUNDS: u64 = 3;

/// The graph and everything it needs to answer queries.
pub struct Graph {
    pub config: GraphConfig,
    pub nodes: Vec<Node>,
    /// Adjacency: neighbour and edge cost.
    pub edges: Vec<Vec<(usize, f64)>>,
    /// Edges found colliding with the static obstacles: gone for good.
    static_state: HashMap<(usize, usize), EdgeState>,
    /// Edge checks against the obstacles of the moment, valid while `dynamic_key` holds.
    dynamic_state: HashMap<(usize, usize), EdgeState>,
    dynamic_key: u64,
    /// Solved queries by (start, goal) key, stored in both directions.
    library: HashMap<(EndpointKey, EndpointKey), (u64, Arc<PathPlan>)>,
    /// Number of nodes the graph was built with (later ones come from enhancement or queries).
    pub built_nodes: usize,
    /// Positions the build sampled (one per attempt).
    samples: usize,
    statics: Vec<Aabb>,
    robot: Robot,
    chain: Chain,
    body: Body,
    /// Taken out while it solves (its acceptance test needs the rest of the graph).
    solver: Option<IkSolver>,
    placement: Placement,
    q_full: Vec<f64>,
    nominal: Vec<f64>,
    workspace: Aabb,
    rng: Pcg64Mcg,
}

fn hash_boxes(boxes: &[Aabb]) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    for b in boxes {
        for v in b.min.iter().chain(&b.max) {
            v.to_bits().hash(&mut h);
        }
    }
    h.finish()
}

fn dist3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

impl Graph {
    /// Builds the graph for `robot` in a workspace box among static obstacles.
    pub fn build(robot: &Robot, statics: &[Aabb], workspace: Aabb, config: GraphConfig) -> Graph {
        let chain = Chain::new(robot, &robot.config.end_effector)
            .unwrap_or_else(|| panic!("the robot has no link {}", robot.config.end_effector));
        let body = Body::new(robot);
        let mut nominal = vec![0.0; chain.dof()];
        chain.vars_of(&robot.nominal(), &mut nominal);
        let mut g = Graph {
            nodes: Vec::new(),
            edges: Vec::new(),
            static_state: HashMap::default(),
            dynamic_state: HashMap::default(),
            dynamic_key: 0,
            library: HashMap::default(),
            built_nodes: 0,
            samples: 0,
            statics: statics.to_vec(),
            solver: Some(IkSolver::new(chain.clone())),
            placement: body.placement(),
            q_full: robot.nominal(),
            robot: robot.clone(),
            rng: Pcg64Mcg::seed_from_u64(config.seed),
            chain,
            body,
            nominal,
            workspace,
            config,
        };
        let mut attempts = 0;
        while g.nodes.len() < g.config.nodes && attempts < g.config.nodes * ATTEMPTS_PER_NODE {
            attempts += 1;
            let p = [0, 1, 2].map(|i| g.rng.random_range(workspace.min[i]..=workspace.max[i]));
            let seed = g.nominal.clone();
            if let Ok(node) = g.validate(&p, &seed, &[], attempts as u64) {
                g.nodes.push(node);
            }
        }
        g.built_nodes = g.nodes.len();
        g.samples = attempts;
        g.edges = vec![Vec::new(); g.nodes.len()];
        for i in 0..g.nodes.len() {
            g.connect_nearest(i);
        }
        g
    }

    /// Draws the build's `samples` positions again (without checking them), so that the
    /// generator stands where it stood after the build.
    fn redraw(&mut self, samples: usize) {
        let ws = self.workspace;
        for _ in 0..samples {
            let _ = [0, 1, 2].map(|i| self.rng.random_range(ws.min[i]..=ws.max[i]));
        }
        self.samples = samples;
    }

    /// Restores a graph from its nodes and edges (the disk cache), without sampling; its
    /// generator draws the build's `samples` positions again, so that the graph answers every
    /// later query exactly as the built one does.
    fn from_parts(
        robot: &Robot,
        statics: &[Aabb],
        workspace: Aabb,
        config: GraphConfig,
        saved: SavedGraph,
    ) -> Graph {
        let mut g = Graph::build(
            robot,
            statics,
            workspace,
            GraphConfig {
                nodes: 0,
                ..config.clone()
            },
        );
        g.config = config;
        g.built_nodes = saved.nodes.len();
        g.nodes = saved.nodes;
        g.edges = saved.edges;
        g.redraw(saved.samples);
        g
    }

    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    pub fn workspace(&self) -> Aabb {
        self.workspace
    }

    pub fn edge_count(&self) -> usize {
        self.edges.iter().map(Vec::len).sum::<usize>() / 2
    }

    fn in_collision(&mut self, x: &[f64], extra: &[Aabb]) -> bool {
        self.chain.set_vars(x, &mut self.q_full);
        self.body
            .place(&self.robot, &self.q_full, &mut self.placement);
        self.body
            .collides(&self.placement, &self.statics, self.config.margin_m)
            || self
                .body
                .collides(&self.placement, extra, self.config.margin_m)
    }

    fn posture_cost(&self, x: &[f64]) -> f64 {
        x.iter()
            .zip(&self.nominal)
            .zip(&self.chain.wraps)
            .skip(3)
            .map(|((a, b), &w)| {
                let d = if w { wrap_angle(a - b) } else { a - b };
                d * d
            })
            .sum()
    }

    /// Whether a collision-free motion from `start` puts the hand at `p` among the static
    /// obstacles and `extra`, searched much harder than a query does: `tries` rounds of base
    /// placements all round the target (other placements than a query's), each pose joined to
    /// the graph and searched. An independent check of a query that found none; the nodes it adds
    /// are dropped again and nothing is kept in the solution library.
    pub fn motion_exists(
        &mut self,
        start: &[f64],
        p: &[f64; 3],
        extra: &[Aabb],
        tries: usize,
    ) -> bool {
        let Ok(s) = self.endpoint_node(&Endpoint::Config(start.to_vec()), extra, 0) else {
            return false;
        };
        let nominal = self.nominal.clone();
        let mut found = false;
        for t in 0..tries as u64 {
            let Ok(node) = self.validate(p, &nominal, extra, 9_000_000 + t) else {
                continue;
            };
            let g = self.push_node(node);
            self.connect_k(g, 3 * self.config.k);
            found = self.search(s, g, extra).is_some();
            self.drop_last_nodes(1);
            if found {
                break;
            }
        }
        self.drop_last_nodes(1);
        found
    }

    /// Node validation: the base is placed on a ring around the target, facing it, and the arm
    /// solved by position-only IK from `seed`'s arm (pulled towards the nominal pose), until a
    /// collision-free configuration reaches `p`. Base placements that collide are skipped.
    fn validate(
        &mut self,
        p: &[f64; 3],
        seed: &[f64],
        extra: &[Aabb],
        salt: u64,
    ) -> Result<Node, Infeasible> {
        let mut rng = Pcg64Mcg::seed_from_u64(self.config.seed ^ salt.wrapping_mul(0x9e37_79b9));
        let target = IkTarget::Position(Vector3::from(*p));
        let mut converged_any = false;
        let mut solver = self
            .solver
            .take()
            .unwrap_or_else(|| IkSolver::new(self.chain.clone()));
        let mut found = None;
        for attempt in 0..self.config.base_tries {
            let mut start = seed.to_vec();
            // A base placement inside something can still tell that the target is within the
            // arm's workspace (then the failure is a collision, not reach).
            let mut parked_in_collision = false;
            if attempt > 0 || seed == self.nominal.as_slice() {
                // Directions all round the target, then again farther out, jittered.
                let (r0, r1) = self.config.base_ring_m;
                let ring = attempt / 16;
                let yaw =
                    std::f64::consts::TAU * ((attempt % 16) as f64 + rng.random::<f64>()) / 16.0;
                let r = r0 + (r1 - r0) * ((ring as f64 + rng.random::<f64>()) / 3.0).min(1.0);
                start[0] = p[0] - r * yaw.cos();
                start[1] = p[1] - r * yaw.sin();
                start[2] = yaw;
                let mut parked = self.nominal.clone();
                parked[..3].copy_from_slice(&start[..3]);
                // The base stands inside the workspace (the rooms): there are no walls to stop
                // it from planning behind a counter otherwise.
                let inside = (0..2).all(|d| {
                    start[d] >= self.workspace.min[d] && start[d] <= self.workspace.max[d]
                });
                if !inside {
                    continue;
                }
                parked_in_collision = self.in_collision(&parked, extra);
                if parked_in_collision && converged_any {
                    continue;
                }
            }
            let options = IkOptions {
                tolerance: 1e-4,
                budget: None,
                iterations_per_try: 60,
                max_tries: 2,
                nominal: Some((self.nominal.clone(), 0.1)),
                fixed_prefix: 3,
                seed: rng.random(),
            };
            let sol = solver.solve(&target, &start, &options, &mut |x| {
                converged_any = true;
                !parked_in_collision && !self.in_collision(x, extra)
            });
            if sol.converged {
                found = Some(sol.x);
                break;
            }
        }
        self.solver = Some(solver);
        match found {
            Some(x) => Ok(Node {
                x: *p,
                cost: self.posture_cost(&x),
                q: x,
            }),
            None if converged_any => Err(Infeasible::InCollision),
            None => Err(Infeasible::OutOfWorkspace),
        }
    }

    fn config_distance(&self, a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .zip(&self.chain.wraps)
            .map(|((x, y), &w)| {
                let d = if w { wrap_angle(x - y) } else { x - y };
                d * d
            })
            .sum::<f64>()
            .sqrt()
    }

    fn edge_cost(&self, i: usize, j: usize) -> f64 {
        let (a, b) = (&self.nodes[i], &self.nodes[j]);
        self.config.w_x * dist3(&a.x, &b.x)
            + self.config.w_q * self.config_distance(&a.q, &b.q)
            + self.config.w_c * (a.cost + b.cost)
    }

    fn add_edge(&mut self, i: usize, j: usize) {
        if i == j || self.edges[i].iter().any(|(n, _)| *n == j) {
            return;
        }
        let c = self.edge_cost(i, j);
        self.edges[i].push((j, c));
        self.edges[j].push((i, c));
    }

    fn remove_edge(&mut self, i: usize, j: usize) {
        self.edges[i].retain(|(n, _)| *n != j);
        self.edges[j].retain(|(n, _)| *n != i);
    }

    /// Joins node `i` to its k nearest nodes (by end-effector position).
    fn connect_nearest(&mut self, i: usize) {
        self.connect_k(i, self.config.k);
    }

    fn connect_k(&mut self, i: usize, k: usize) {
        let mut near: Vec<(f64, usize)> = (0..self.nodes.len())
            .filter(|&j| j != i)
            .map(|j| (dist3(&self.nodes[i].x, &self.nodes[j].x), j))
            .collect();
        let k = k.min(near.len());
        if k == 0 {
            return;
        }
        near.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0));
        near.truncate(k);
        near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (_, j) in near {
            self.add_edge(i, j);
        }
    }

    fn push_node(&mut self, node: Node) -> usize {
        self.nodes.push(node);
        self.edges.push(Vec::new());
        let i = self.nodes.len() - 1;
        self.connect_nearest(i);
        i
    }

    /// Configurations between two, at the check resolution (both ends included; at most
    /// `MAX_INTERPOLATION_STEPS` + 1 of them).
    pub fn interpolate(&self, a: &[f64], b: &[f64], out: &mut Vec<Vec<f64>>) {
        let deltas: Vec<f64> = a
            .iter()
            .zip(b)
            .zip(&self.chain.wraps)
            .map(|((x, y), &w)| if w { wrap_angle(y - x) } else { y - x })
            .collect();
        let steps = deltas
            .iter()
            .enumerate()
            .map(|(i, d)| {
                let res = if self.chain.prismatic[i] {
                    self.config.step_m
                } else {
                    self.config.step_rad
                };
                (d.abs() / res).ceil() as usize
            })
            .max()
            .unwrap_or(0)
            // Bounded whatever the ends are (a configuration outside the limits would
            // otherwise ask for more points than memory holds).
            .clamp(1, MAX_INTERPOLATION_STEPS);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            out.push(
                a.iter()
                    .zip(&deltas)
                    .zip(&self.chain.wraps)
                    .map(|((x, d), &w)| {
                        let v = x + d * t;
                        if w { wrap_angle(v) } else { v }
                    })
                    .collect(),
            );
        }
    }

    /// Whether the straight configuration-space segment between two nodes is collision-free.
    fn edge_free(&mut self, i: usize, j: usize, extra: &[Aabb]) -> bool {
        let key = (i.min(j), i.max(j));
        if self.static_state.get(&key) == Some(&EdgeState::Blocked) {
            return false;
        }
        if !extra.is_empty() && self.dynamic_state.get(&key) == Some(&EdgeState::Blocked) {
            return false;
        }
        let static_known = self.static_state.get(&key) == Some(&EdgeState::Free);
        let dynamic_known =
            extra.is_empty() || self.dynamic_state.get(&key) == Some(&EdgeState::Free);
        if static_known && dynamic_known {
            return true;
        }
        let mut points = Vec::new();
        self.interpolate(&self.nodes[i].q, &self.nodes[j].q, &mut points);
        let mut static_hit = false;
        let mut dynamic_hit = false;
        for p in &points {
            self.chain.set_vars(p, &mut self.q_full);
            self.body
                .place(&self.robot, &self.q_full, &mut self.placement);
            if !static_known
                && self
                    .body
                    .collides(&self.placement, &self.statics, self.config.margin_m)
            {
                static_hit = true;
                break;
            }
            if !dynamic_known
                && self
                    .body
                    .collides(&self.placement, extra, self.config.margin_m)
            {
                dynamic_hit = true;
                break;
            }
        }
        if static_hit {
            self.static_state.insert(key, EdgeState::Blocked);
            return false;
        }
        if !static_known && !dynamic_hit {
            self.static_state.insert(key, EdgeState::Free);
        }
        if !extra.is_empty() {
            self.dynamic_state.insert(
                key,
                if dynamic_hit {
                    EdgeState::Blocked
                } else {
                    EdgeState::Free
                },
            );
        }
        !dynamic_hit
    }

    fn dijkstra(&self, from: usize, to: usize, extra_blocked: bool) -> Option<(Vec<usize>, f64)> {
        let n = self.nodes.len();
        let mut dist = vec![f64::INFINITY; n];
        let mut prev = vec![usize::MAX; n];
        let mut heap = BinaryHeap::new();
        dist[from] = 0.0;
        heap.push(Reverse((OrderedFloat(0.0), from)));
        while let Some(Reverse((OrderedFloat(d), u))) = heap.pop() {
            if u == to {
                break;
            }
            if d > dist[u] {
                continue;
            }
            for &(v, c) in &self.edges[u] {
                let key = (u.min(v), u.max(v));
                if self.static_state.get(&key) == Some(&EdgeState::Blocked)
                    || (extra_blocked && self.dynamic_state.get(&key) == Some(&EdgeState::Blocked))
                {
                    continue;
                }
                let nd = d + c;
                if nd < dist[v] {
                    dist[v] = nd;
                    prev[v] = u;
                    heap.push(Reverse((OrderedFloat(nd), v)));
                }
            }
        }
        if !dist[to].is_finite() {
            return None;
        }
        let mut path = vec![to];
        while *path.last()? != from {
            path.push(prev[*path.last()?]);
        }
        path.reverse();
        Some((path, dist[to]))
    }

    /// Adds a node for an endpoint (a configuration, or a position solved by IK from the nearest
    /// nodes; in a later `round`, from the nominal pose with other base placements) and connects
    /// it.
    fn endpoint_node(
        &mut self,
        e: &Endpoint,
        extra: &[Aabb],
        round: u64,
    ) -> Result<usize, Infeasible> {
        let node = match e {
            Endpoint::Config(x) => {
                let mut s = self.chain.scratch();
                let tip = self.chain.fk(x, &mut s);
                let p = tip.translation.vector;
                Node {
                    x: [p.x, p.y, p.z],
                    cost: self.posture_cost(x),
                    q: x.clone(),
                }
            }
            Endpoint::Position(p) | Endpoint::PositionFrom(p, _) => {
                // Seeds: the nearest nodes' configurations, then the nominal pose (with base
                // placements all round the target); in later rounds the nominal pose standing
                // where the endpoint suggests, then with other placements.
                // Only built nodes seed it, so the answer for a position does not depend on what
                // earlier queries added to the graph.
                let mut near: Vec<(f64, usize)> = self.nodes[..self.built_nodes]
                    .iter()
                    .enumerate()
                    .map(|(i, n)| (dist3(&n.x, p), i))
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut seeds: Vec<Vec<f64>> = match e {
                    _ if round == 0 => near
                        .iter()
                        .take(3)
                        .map(|(_, i)| self.nodes[*i].q.clone())
                        .collect(),
                    Endpoint::PositionFrom(_, b) => {
                        let mut standing = self.nominal.clone();
                        standing[..3].copy_from_slice(b);
                        vec![standing]
                    }
                    _ => Vec::new(),
                };
                seeds.push(self.nominal.clone());
                let mut worst = Infeasible::OutOfWorkspace;
                let mut found = None;
                for (k, seed) in seeds.iter().enumerate() {
                    let salt = 1_000_003 + k as u64 + 1_000 * round;
                    match self.validate(p, seed, extra, salt) {
                        Ok(n) => {
                            found = Some(n);
                            break;
                        }
                        Err(Infeasible::InCollision) => worst = Infeasible::InCollision,
                        Err(_) => {}
                    }
                }
                found.ok_or(worst)?
            }
        };
        // Query endpoints join three times as many neighbours as built nodes do: they are where
        // the free space is tightest (next to furniture).
        let i = self.push_node(node);
        self.connect_k(i, 3 * self.config.k);
        Ok(i)
    }

    /// Gaussian enhancement around node `i`: new nodes near its end-effector position, each
    /// kept if it joins `i` by a free edge; covariance shrinks every round.
    fn enhance(&mut self, i: usize, extra: &[Aabb]) -> bool {
        // First straight up: the way out of a drawer or from over a table is usually above.
        for dz in [0.12, 0.25, 0.4] {
            let c = self.nodes[i].x;
            let p = [c[0], c[1], (c[2] + dz).min(self.workspace.max[2])];
            let seed = self.nodes[i].q.clone();
            let Ok(node) = self.validate(&p, &seed, extra, 6_000_000 + (dz * 100.0) as u64) else {
                continue;
            };
            let j = self.push_node(node);
            self.connect_k(j, 3 * self.config.k);
            self.add_edge(i, j);
            if self.edge_free(i, j, extra) {
                return true;
            }
        }
        let mut sigma = self.config.enhance_sigma_m;
        for round in 0..self.config.enhance_rounds {
            let normal = Normal::new(0.0, sigma).unwrap_or_else(|_| Normal::new(0.0, 0.1).unwrap());
            for s in 0..self.config.enhance_samples {
                let c = self.nodes[i].x;
                let mut p = [0.0; 3];
                for (d, v) in p.iter_mut().enumerate() {
                    *v = (c[d] + normal.sample(&mut self.rng))
                        .clamp(self.workspace.min[d], self.workspace.max[d]);
                }
                let seed = self.nodes[i].q.clone();
                let salt = 7_000_000 + (round * 100 + s) as u64;
                let Ok(node) = self.validate(&p, &seed, extra, salt) else {
                    continue;
                };
                let j = self.push_node(node);
                self.add_edge(i, j);
                if self.edge_free(i, j, extra) {
                    return true;
                }
            }
            sigma *= self.config.enhance_shrink;
        }
        false
    }

    /// Plans a whole-body path between two endpoints among the static obstacles and `extra`
    /// (the movable ones of the moment).
    pub fn query(
        &mut self,
        start: &Endpoint,
        goal: &Endpoint,
        extra: &[Aabb],
    ) -> Result<Arc<PathPlan>, Infeasible> {
        let dyn_key = hash_boxes(extra);
        if dyn_key != self.dynamic_key {
            self.dynamic_state.clear();
            self.dynamic_key = dyn_key;
        }
        let (ks, kg) = (start.key(), goal.key());
        if let Some((key, plan)) = self.library.get(&(ks.clone(), kg.clone()))
            && *key == dyn_key
        {
            return Ok(plan.clone());
        }
        let s = self.endpoint_node(start, extra, 0)?;
        // A position that no pose of the first round reaches, or whose pose the graph does not
        // join, gets other poses (other base placements) before it is called unreachable; one
        // out of the arm's workspace from every placement does not.
        let rounds = match goal {
            Endpoint::Position(_) | Endpoint::PositionFrom(..) => 1 + GOAL_RETRY_ROUNDS,
            Endpoint::Config(_) => 1,
        };
        let mut why = Infeasible::OutOfWorkspace;
        let mut found = None;
        for round in 0..rounds {
            match self.endpoint_node(goal, extra, round) {
                Ok(g) => match self.search(s, g, extra) {
                    Some(plan) => {
                        found = Some((g, plan));
                        break;
                    }
                    None => {
                        self.drop_last_nodes(1);
                        why = Infeasible::NoPath;
                    }
                },
                Err(Infeasible::OutOfWorkspace) if round == 0 => break,
                Err(e) => {
                    if why == Infeasible::OutOfWorkspace {
                        why = e;
                    }
                }
            }
        }
        let Some((g, plan)) = found else {
            self.drop_last_nodes(1);
            return Err(why);
        };
        // Endpoint nodes stay (they extend the graph like enhancement nodes do). The library
        // answers this trip both ways, asked by the endpoints given or by the configurations
        // they resolved to.
        let (cs, cg) = (
            Endpoint::Config(self.nodes[s].q.clone()).key(),
            Endpoint::Config(self.nodes[g].q.clone()).key(),
        );
        self.remember(ks, kg, dyn_key, &plan);
        self.remember(cs, cg, dyn_key, &plan);
        Ok(Arc::new(plan))
    }

    fn remember(&mut self, a: EndpointKey, b: EndpointKey, dyn_key: u64, plan: &PathPlan) {
        let forward = PathPlan {
            from_library: true,
            ..plan.clone()
        };
        let mut backward = forward.clone();
        backward.nodes.reverse();
        backward.waypoints.reverse();
        self.library
            .insert((a.clone(), b.clone()), (dyn_key, Arc::new(forward)));
        self.library.insert((b, a), (dyn_key, Arc::new(backward)));
    }

    /// Forgets every node added after the build (by queries and enhancement), and the library.
    pub fn reset_to_built(&mut self) {
        let n = self.built_nodes;
        self.nodes.truncate(n);
        self.edges.truncate(n);
        for e in &mut self.edges {
            e.retain(|(m, _)| *m < n);
        }
        self.static_state.retain(|(a, b), _| *a < n && *b < n);
        self.dynamic_state.clear();
        self.library.clear();
    }

    fn drop_last_nodes(&mut self, count: usize) {
        for _ in 0..count {
            let Some(i) = self.nodes.len().checked_sub(1) else {
                return;
            };
            if i < self.built_nodes {
                return;
            }
            let neighbours: Vec<usize> = self.edges[i].iter().map(|(n, _)| *n).collect();
            for n in neighbours {
                self.remove_edge(i, n);
            }
            self.static_state.retain(|(a, b), _| *a != i && *b != i);
            self.dynamic_state.retain(|(a, b), _| *a != i && *b != i);
            self.nodes.pop();
            self.edges.pop();
        }
    }

    /// Dijkstra, then lazy edge checks: a colliding edge is removed and the search repeated.
    fn search(&mut self, s: usize, g: usize, extra: &[Aabb]) -> Option<PathPlan> {
        for endpoint in [s, g] {
            let any_free = (0..self.edges[endpoint].len()).any(|k| {
                let n = self.edges[endpoint][k].0;
                self.edge_free(endpoint, n, extra)
            });
            if !any_free && !self.enhance(endpoint, extra) {
                return None;
            }
        }
        let mut second_chance = true;
        for _ in 0..10_000 {
            let Some((path, cost)) = self.dijkstra(s, g, !extra.is_empty()) else {
                // Cut off: grow the graph around both ends once more before giving up.
                if !second_chance {
                    return None;
                }
                second_chance = false;
                let grew_g = self.enhance(g, extra);
                let grew_s = self.enhance(s, extra);
                if !grew_g && !grew_s {
                    return None;
                }
                continue;
            };
            let mut blocked = None;
            for w in path.windows(2) {
                if !self.edge_free(w[0], w[1], extra) {
                    blocked = Some((w[0], w[1]));
                    break;
                }
            }
            match blocked {
                None => {
                    let mut waypoints = Vec::new();
                    for w in path.windows(2) {
                        let mut seg = Vec::new();
                        self.interpolate(&self.nodes[w[0]].q, &self.nodes[w[1]].q, &mut seg);
                        if !waypoints.is_empty() {
                            seg.remove(0);
                        }
                        waypoints.extend(seg);
                    }
                    if path.len() == 1 {
                        waypoints.push(self.nodes[s].q.clone());
                    }
                    return Some(PathPlan {
                        nodes: path,
                        waypoints,
                        cost,
                        from_library: false,
                    });
                }
                Some((a, b)) => {
                    // Nodes left without any usable edge are enhanced.
                    for n in [a, b] {
                        let usable = self.edges[n].iter().any(|&(m, _)| {
                            let key = (n.min(m), n.max(m));
                            self.static_state.get(&key) != Some(&EdgeState::Blocked)
                                && self.dynamic_state.get(&key) != Some(&EdgeState::Blocked)
                        });
                        if !usable {
                            self.enhance(n, extra);
                        }
                    }
                }
            }
        }
        None
    }

    /// What identifies a graph's content: the robot's kinematics and shapes, the static obstacles,
    /// the workspace and the configuration (sha256, hex).
    pub fn content_key(
        robot: &Robot,
        statics: &[Aabb],
        workspace: &Aabb,
        config: &GraphConfig,
    ) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(format!("{:?}{:?}{:?}", robot.joints, robot.shapes, robot.config).as_bytes());
        for b in statics.iter().chain([workspace]) {
            for v in b.min.iter().chain(&b.max) {
                h.update(v.to_le_bytes());
            }
        }
        h.update(serde_json::to_vec(config).unwrap_or_default());
        // v2: the number of samples the build drew is saved with the graph.
        h.update(b"graph v2");
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The graph from `cache_dir` when one with the same content key is there, else built and
    /// written there. The flag says whether it came from the cache.
    pub fn load_or_build(
        robot: &Robot,
        statics: &[Aabb],
        workspace: Aabb,
        config: GraphConfig,
        cache_dir: Option<&std::path::Path>,
    ) -> (Graph, bool) {
        let key = Self::content_key(robot, statics, &workspace, &config);
        let file = cache_dir.map(|d| d.join(format!("graph-{key}.json")));
        if let Some(f) = &file
            && let Ok(bytes) = std::fs::read(f)
        {
            let limits = Chain::new(robot, &robot.config.end_effector)
                .map(|c| c.limits.clone())
                .unwrap_or_default();
            match serde_json::from_slice::<SavedGraph>(&bytes)
                .map_err(|e| e.to_string())
                .and_then(|saved| {
                    saved
                        .check(&key, &limits, config.nodes * ATTEMPTS_PER_NODE)
                        .map(|()| saved)
                }) {
                Ok(saved) => {
                    let g = Graph::from_parts(robot, statics, workspace, config, saved);
                    return (g, true);
                }
                Err(why) => tracing::warn!(
                    "discarding the reachability-graph cache {}: {why}; building the graph again",
                    f.display()
                ),
            }
        }
        let g = Graph::build(robot, statics, workspace, config);
        if let Some(f) = &file {
            let saved = SavedGraph {
                key,
                nodes: g.nodes.clone(),
                edges: g.edges.clone(),
                samples: g.samples,
            };
            // A cache that cannot be written only costs the next start its build time.
            if let Some(dir) = f.parent()
                && std::fs::create_dir_all(dir).is_ok()
                && let Ok(bytes) = serde_json::to_vec(&saved)
            {
                // A fresh temporary file of our own (never one planted under a known name),
                // renamed into place whole.
                if let Ok(mut tmp) = tempfile::NamedTempFile::new_in(dir)
                    && std::io::Write::write_all(&mut tmp, &bytes).is_ok()
                {
                    let _ = tmp.persist(f);
                }
            }
        }
        (g, false)
    }

    /// Whether a configuration (chain variables) is collision-free among statics and `extra`.
    pub fn config_free(&mut self, x: &[f64], extra: &[Aabb]) -> bool {
        !self.in_collision(x, extra)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(seed: u64) -> (Graph, Vec<Aabb>) {
        let robot = crate::testing::hsr();
        let (world, _) = crate::testing::home();
        let statics = world.static_obstacles();
        let workspace = Aabb {
            min: [0.0, 0.0, 0.05],
            max: [8.0, 5.0, 1.4],
        };
        let g = Graph::build(
            &robot,
            &statics,
            workspace,
            GraphConfig {
                seed,
                ..GraphConfig::default()
            },
        );
        (g, statics)
    }

    fn start_of(g: &Graph, x: f64, y: f64) -> Endpoint {
        let mut q = g.nominal.clone();
        q[0] = x;
        q[1] = y;
        Endpoint::Config(q)
    }

    #[test]
    fn builds_deterministically_and_answers_queries() {
        let (mut a, _) = setup(3);
        let (b, _) = setup(3);
        assert_eq!(a.nodes.len(), 200);
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.edges, b.edges);
        // Every node reaches its position, collision-free.
        for n in a.nodes.clone() {
            let mut s = a.chain.scratch();
            let p = a.chain.fk(&n.q, &mut s).translation.vector;
            assert!(dist3(&[p.x, p.y, p.z], &n.x) < 1e-3);
            assert!(a.config_free(&n.q, &[]));
        }
        // From the person's place on the sofa side to above the kitchen table.
        let start = start_of(&a, 6.6, 3.6);
        let goal = Endpoint::Position([1.6, 2.7, 0.85]);
        let plan = a.query(&start, &goal, &[]).unwrap();
        assert!(!plan.from_library);
        let last = plan.waypoints.last().unwrap();
        let mut s = a.chain.scratch();
        let tip = a.chain.fk(last, &mut s).translation.vector;
        assert!((tip - Vector3::new(1.6, 2.7, 0.85)).norm() < 1e-3);
        for w in &plan.waypoints {
            assert!(a.config_free(w, &[]), "a waypoint collides");
        }
        // Again, and reversed by configurations: from the library.
        let again = a.query(&start, &goal, &[]).unwrap();
        assert!(again.from_library && again.waypoints == plan.waypoints);
        let back = a
            .query(&Endpoint::Config(last.clone()), &start, &[])
            .unwrap();
        assert!(back.from_library);
        assert_eq!(back.waypoints.first(), plan.waypoints.last());
        assert_eq!(back.waypoints.last(), plan.waypoints.first());
    }

    /// The graph is a function of its inputs, not of the clock: built while two threads keep
    /// both cores busy, it is the graph built on an idle machine (IK is bounded by tries, not
    /// milliseconds).
    #[test]
    fn builds_the_same_graph_under_load() {
        let (idle, _) = setup(3);
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let busy: Vec<_> = (0..2)
            .map(|_| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let mut x = 0u64;
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        x = std::hint::black_box(
                            x.wrapping_mul(6364136223846793005).wrapping_add(1),
                        );
                    }
                })
            })
            .collect();
        let (loaded, _) = setup(3);
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for b in busy {
            b.join().unwrap();
        }
        assert_eq!(idle.nodes, loaded.nodes);
        assert_eq!(idle.edges, loaded.edges);
    }

    #[test]
    fn the_disk_cache_gives_back_the_same_graph() {
        let robot = crate::testing::hsr();
        let (world, _) = crate::testing::home();
        let statics = world.static_obstacles();
        let ws = Aabb {
            min: [0.0, 0.0, 0.05],
            max: [8.0, 5.0, 1.4],
        };
        let dir = tempfile::tempdir().unwrap();
        let config = GraphConfig::default();
        let (a, cached) =
            Graph::load_or_build(&robot, &statics, ws, config.clone(), Some(dir.path()));
        assert!(!cached);
        let (b, cached) =
            Graph::load_or_build(&robot, &statics, ws, config.clone(), Some(dir.path()));
        assert!(cached);
        assert!(
            a.nodes == b.nodes && a.edges == b.edges,
            "the cached graph differs"
        );
        // ... and answers as the built one does, Gaussian enhancement included (it draws from
        // the generator the build left): enhanced where nothing near a node is free (a box
        // around its hand), the same new nodes on both graphs.
        let built = (a.nodes.clone(), a.edges.clone());
        let (mut a, mut b) = (a, b);
        for i in [0, 7, 42] {
            let x = a.nodes[i].x;
            let cage = [Aabb {
                min: [x[0] - 0.15, x[1] - 0.15, x[2] - 0.15],
                max: [x[0] + 0.15, x[1] + 0.15, x[2] + 0.15],
            }];
            assert_eq!(a.enhance(i, &cage), b.enhance(i, &cage));
        }
        assert!(a.nodes.len() > built.0.len(), "enhancement added nodes");
        assert!(a.nodes == b.nodes && a.edges == b.edges);
        // Another scene is another graph.
        let (_, cached) =
            Graph::load_or_build(&robot, &statics[1..], ws, config.clone(), Some(dir.path()));
        assert!(!cached);
        // A corrupt cache (an edge to a node that does not exist, a NaN joint, truncated JSON)
        // is discarded and the graph built again, the same as before; never a panic.
        let file = dir.path().join(format!(
            "graph-{}.json",
            Graph::content_key(&robot, &statics, &ws, &config)
        ));
        let good = std::fs::read_to_string(&file).unwrap();
        let mut saved: serde_json::Value = serde_json::from_str(&good).unwrap();
        saved["edges"][0] = serde_json::json!([[999_999, 1.0]]);
        let bad_edge = saved.to_string();
        let mut saved: serde_json::Value = serde_json::from_str(&good).unwrap();
        saved["nodes"][3]["q"][0] = serde_json::json!(null);
        let bad_joint = saved.to_string();
        for corrupt in [bad_edge, bad_joint, good[..good.len() / 2].to_string()] {
            std::fs::write(&file, corrupt).unwrap();
            let (c, cached) =
                Graph::load_or_build(&robot, &statics, ws, config.clone(), Some(dir.path()));
            assert!(!cached);
            assert!(built.0 == c.nodes && built.1 == c.edges);
            // ... and the rebuilt graph was written back in its place.
            let (_, cached) =
                Graph::load_or_build(&robot, &statics, ws, config.clone(), Some(dir.path()));
            assert!(cached);
        }
    }

    #[test]
    fn reasons_for_infeasible_goals() {
        let (mut g, _) = setup(1);
        let start = start_of(&g, 6.6, 3.6);
        assert_eq!(
            g.query(&start, &Endpoint::Position([1.6, 2.4, 2.5]), &[]),
            Err(Infeasible::OutOfWorkspace)
        );
        // Inside the middle of the kitchen table.
        assert_eq!(
            g.query(&start, &Endpoint::Position([1.6, 2.4, 0.4]), &[]),
            Err(Infeasible::InCollision)
        );
    }

    #[test]
    fn detours_around_a_blocking_obstacle() {
        let (mut g, _) = setup(5);
        let start = start_of(&g, 6.6, 3.6);
        let goal = Endpoint::Position([1.6, 2.7, 0.85]);
        let free = g.query(&start, &goal, &[]).unwrap();
        // A box across the first path's middle; the new path avoids it.
        let mid = &free.waypoints[free.waypoints.len() / 2];
        let wall = Aabb {
            min: [mid[0] - 0.3, mid[1] - 0.3, 0.0],
            max: [mid[0] + 0.3, mid[1] + 0.3, 2.0],
        };
        let detour = g.query(&start, &goal, &[wall]).unwrap();
        assert!(!detour.from_library);
        assert_ne!(detour.nodes, free.nodes);
        for w in &detour.waypoints {
            assert!(g.config_free(w, &[wall]));
        }
    }
}
