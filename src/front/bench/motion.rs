//! Motion benchmarks: `inteliplan bench ik`.
//!
//! IK follows the TRAC-IK protocol: random reachable targets (the tip pose of a random
//! configuration within the joint limits), each solved from the mid-limits seed, tolerance 1e-5,
//! a 5 ms budget per target; success rate and time per target. With `--vs-trac-ik`, TRAC-IK
//! (pytracik) solves the same targets on the same URDF in the same run.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;

use super::{median, percentile};
use crate::motion::ik::{IkOptions, IkSolver, IkTarget};
use crate::motion::kin::Chain;
use crate::motion::robot::Robot;

pub struct IkBenchArgs<'a> {
    pub root: &'a Path,
    pub samples: usize,
    pub seed: u64,
    pub json: bool,
    pub vs_trac_ik: Option<&'a Path>,
}

/// One benchmarked chain.
struct Case {
    name: &'static str,
    robot: &'static str,
    base: Option<&'static str>,
    tip: &'static str,
    /// Anchor from the issue, measured with TRAC-IK on this machine: (success %, mean ms).
    anchor: (f64, f64),
}

const CASES: &[Case] = &[
    Case {
        name: "HSR whole body 6-D (8 DoF)",
        robot: "hsr",
        base: None,
        tip: "hand_palm_link",
        anchor: (100.0, 0.44),
    },
    Case {
        name: "PR2 right arm 6-D (7 DoF)",
        robot: "pr2",
        base: Some("torso_lift_link"),
        tip: "r_wrist_roll_link",
        anchor: (100.0, 0.25),
    },
];

/// Base x and y are sampled within ±5 m (the reference descriptions' virtual-base limits).
const BASE_RANGE_M: f64 = 5.0;
const TOLERANCE: f64 = 1e-5;
const BUDGET: Duration = Duration::from_millis(5);

#[derive(Debug, Serialize)]
struct Figures {
    success_pct: f64,
    mean_ms: f64,
    median_ms: f64,
    p95_ms: f64,
}

#[derive(Debug, Serialize)]
struct Row {
    chain: String,
    dof: usize,
    samples: usize,
    ours: Figures,
    mean_iterations: f64,
    trac_ik: Option<Figures>,
    /// Our mean time ÷ TRAC-IK's, when it ran.
    ratio: Option<f64>,
    issue_anchor_trac_ik_mean_ms: f64,
}

fn figures(times_s: &[f64], solved: usize) -> Figures {
    let ms: Vec<f64> = times_s.iter().map(|t| t * 1e3).collect();
    Figures {
        success_pct: 100.0 * solved as f64 / ms.len().max(1) as f64,
        mean_ms: ms.iter().sum::<f64>() / ms.len().max(1) as f64,
        median_ms: median(&ms),
        p95_ms: percentile(&ms, 95.0),
    }
}

fn targets(chain: &Chain, samples: usize, seed: u64) -> Vec<Isometry3<f64>> {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut scratch = chain.scratch();
    (0..samples)
        .map(|_| {
            let x: Vec<f64> = chain
                .limits
                .iter()
                .map(|&(lo, hi)| rng.random_range(lo.max(-BASE_RANGE_M)..=hi.min(BASE_RANGE_M)))
                .collect();
            chain.fk(&x, &mut scratch)
        })
        .collect()
}

pub fn ik(args: &IkBenchArgs<'_>) -> anyhow::Result<()> {
    let mut rows = Vec::new();
    for case in CASES {
        let dir = args.root.join("robots").join(case.robot);
        let robot = Robot::load(&dir)?;
        let chain = Chain::between(&robot, case.base, case.tip)
            .with_context(|| format!("{}: no chain to {}", case.robot, case.tip))?;
        let goals = targets(&chain, args.samples, args.seed);
        let mid = chain.mid_limits();
        let mut solver = IkSolver::new(chain.clone());
        let mut times = Vec::with_capacity(goals.len());
        let mut solved = 0;
        let mut iterations = 0;
        for (k, goal) in goals.iter().enumerate() {
            let options = IkOptions {
                tolerance: TOLERANCE,
                budget: Some(BUDGET),
                seed: args.seed ^ k as u64,
                ..IkOptions::default()
            };
            let started = Instant::now();
            let sol = solver.solve(&IkTarget::Pose(*goal), &mid, &options, &mut |_| true);
            times.push(started.elapsed().as_secs_f64());
            solved += usize::from(sol.converged);
            iterations += sol.iterations;
        }
        let ours = figures(&times, solved);
        let trac_ik = match args.vs_trac_ik {
            Some(python) => {
                let urdf = dir.join(&robot.config.urdf);
                let base = case.base.unwrap_or(&robot.links[0]);
                let (t, s) = run_trac_ik(python, &urdf, base, case.tip, &mid, &goals)?;
                Some(figures(&t, s))
            }
            None => None,
        };
        rows.push(Row {
            chain: case.name.to_string(),
            dof: chain.dof(),
            samples: goals.len(),
            ratio: trac_ik.as_ref().map(|t| ours.mean_ms / t.mean_ms),
            ours,
            mean_iterations: iterations as f64 / goals.len().max(1) as f64,
            trac_ik,
            issue_anchor_trac_ik_mean_ms: case.anchor.1,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "IK, TRAC-IK protocol: {} random reachable poses per chain, seed at mid-limits, tol {TOLERANCE:e}, {} ms budget",
        args.samples,
        BUDGET.as_millis()
    );
    for r in &rows {
        println!(
            "{}: ours {:.2} % solved, mean {:.3} ms, median {:.3} ms, p95 {:.3} ms, {:.1} iterations",
            r.chain,
            r.ours.success_pct,
            r.ours.mean_ms,
            r.ours.median_ms,
            r.ours.p95_ms,
            r.mean_iterations
        );
        match (&r.trac_ik, r.ratio) {
            (Some(t), Some(ratio)) => println!(
                "  TRAC-IK (same targets, same run): {:.2} % solved, mean {:.3} ms, median {:.3} ms; ours ÷ TRAC-IK mean time {ratio:.2}",
                t.success_pct, t.mean_ms, t.median_ms
            ),
            _ => println!(
                "  (TRAC-IK not run here; the issue's anchor on this machine: mean {:.2} ms — pass --vs-trac-ik)",
                r.issue_anchor_trac_ik_mean_ms
            ),
        }
    }
    Ok(())
}

/// Runs TRAC-IK (the `pytracik` package) on the given targets. Prints one JSON object.
const TRAC_IK_SCRIPT: &str = r#"
import json, sys, time
import pytracik
cfg = json.load(open(sys.argv[1]))
solver = pytracik.TRAC_IK(cfg["base"], cfg["tip"], open(cfg["urdf"]).read(), cfg["timeout"], cfg["eps"], pytracik.SolveType.Speed)
seed = cfg["seed"]
secs, solved = [], 0
for (x, y, z, qx, qy, qz, qw) in cfg["targets"]:
    start = time.perf_counter()
    r = pytracik.ik(solver, seed, x, y, z, qx, qy, qz, qw)
    secs.append(time.perf_counter() - start)
    solved += int(r[0] > 0)
print(json.dumps({"secs": secs, "solved": solved}))
"#;

fn run_trac_ik(
    python: &Path,
    urdf: &Path,
    base: &str,
    tip: &str,
    seed: &[f64],
    goals: &[Isometry3<f64>],
) -> anyhow::Result<(Vec<f64>, usize)> {
    let targets: Vec<[f64; 7]> = goals
        .iter()
        .map(|g| {
            let (t, q) = (g.translation.vector, g.rotation);
            [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
        })
        .collect();
    let cfg = serde_json::json!({
        "urdf": urdf.display().to_string(),
        "base": base,
        "tip": tip,
        "timeout": BUDGET.as_secs_f64(),
        "eps": TOLERANCE,
        "seed": seed,
        "targets": targets,
    });
    let v = super::run_python_json(python, TRAC_IK_SCRIPT, &cfg, "TRAC-IK (pytracik)")?;
    let secs = v["secs"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    Ok((secs, v["solved"].as_u64().unwrap_or(0) as usize))
}

pub struct CollisionBenchArgs<'a> {
    pub root: &'a Path,
    pub configurations: usize,
    pub seed: u64,
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct CollisionRow {
    robot: String,
    parts: usize,
    self_pairs: usize,
    obstacles: usize,
    configurations: usize,
    colliding_pct: f64,
    /// Mean µs per configuration (median over batches): forward kinematics, placing the parts
    /// and the check, ours.
    ours_with_fk_us: f64,
    /// The check alone on placed parts, ours and parry's generic queries (same bounding boxes).
    ours_check_us: f64,
    parry_check_us: f64,
    ratio_to_parry: f64,
    /// The same on the collision-free configurations only (every pair is looked at).
    ours_free_us: f64,
    parry_free_us: f64,
    disagreements: usize,
}

/// Collision checks on random configurations in the home scene: the base anywhere in the house,
/// every other joint uniform within its limits.
pub fn collision(args: &CollisionBenchArgs<'_>) -> anyhow::Result<()> {
    use crate::motion::collision::Body;
    let scene = args.root.join("datasets/scenes/home.toml");
    let mut rows = Vec::new();
    for name in ["hsr", "pr2"] {
        let robot = Robot::load(&args.root.join("robots").join(name))?;
        let world = crate::domain::world::World::load(&scene, robot.config.base_radius_m)?;
        let obstacles: Vec<crate::common::geometry::Aabb> =
            world.obstacles().into_iter().map(|(_, b)| b).collect();
        let body = Body::new(&robot);
        let mut rng = Pcg64Mcg::seed_from_u64(args.seed);
        let (lo_xy, hi_xy) = world.rooms.iter().fold(
            ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
            |(lo, hi), r| {
                (
                    [lo[0].min(r.min[0]), lo[1].min(r.min[1])],
                    [hi[0].max(r.max[0]), hi[1].max(r.max[1])],
                )
            },
        );
        let base = &robot.config.base_joints;
        let configs: Vec<Vec<f64>> = (0..args.configurations)
            .map(|_| {
                let mut q: Vec<f64> = robot
                    .active_limits
                    .iter()
                    .map(|&(lo, hi)| rng.random_range(lo..=hi))
                    .collect();
                for (k, range) in [(0, (lo_xy[0], hi_xy[0])), (1, (lo_xy[1], hi_xy[1]))] {
                    if let Some(i) = robot.joint_index(&base[k]) {
                        q[i] = rng.random_range(range.0..=range.1);
                    }
                }
                q
            })
            .collect();
        let mut at = body.placement();
        let placements: Vec<_> = configs
            .iter()
            .map(|q| {
                body.place(&robot, q, &mut at);
                at.clone()
            })
            .collect();
        let ours: Vec<bool> = placements
            .iter()
            .map(|p| body.collides(p, &obstacles, 0.0))
            .collect();
        let disagreements = placements
            .iter()
            .zip(&ours)
            .filter(|(p, o)| body.collides_parry(p, &obstacles) != **o)
            .count();
        let batches = 7;
        let per_check_us = |f: &mut dyn FnMut() -> usize| -> f64 {
            let mut means = Vec::new();
            for _ in 0..batches {
                let started = Instant::now();
                let hits = f();
                std::hint::black_box(hits);
                means.push(started.elapsed().as_secs_f64() * 1e6 / args.configurations as f64);
            }
            median(&means)
        };
        let with_fk = per_check_us(&mut || {
            configs
                .iter()
                .filter(|q| {
                    body.place(&robot, q, &mut at);
                    body.collides(&at, &obstacles, 0.0)
                })
                .count()
        });
        let check = per_check_us(&mut || {
            placements
                .iter()
                .filter(|p| body.collides(p, &obstacles, 0.0))
                .count()
        });
        let parry = per_check_us(&mut || {
            placements
                .iter()
                .filter(|p| body.collides_parry(p, &obstacles))
                .count()
        });
        let free: Vec<_> = placements
            .iter()
            .zip(&ours)
            .filter(|(_, c)| !**c)
            .map(|(p, _)| p)
            .collect();
        let scale = args.configurations as f64 / free.len().max(1) as f64;
        let ours_free = scale
            * per_check_us(&mut || {
                free.iter()
                    .filter(|p| body.collides(p, &obstacles, 0.0))
                    .count()
            });
        let parry_free = scale
            * per_check_us(&mut || {
                free.iter()
                    .filter(|p| body.collides_parry(p, &obstacles))
                    .count()
            });
        rows.push(CollisionRow {
            ours_free_us: ours_free,
            parry_free_us: parry_free,
            robot: name.to_string(),
            parts: body.parts(),
            self_pairs: body.self_pairs.len(),
            obstacles: obstacles.len(),
            configurations: args.configurations,
            colliding_pct: 100.0 * ours.iter().filter(|c| **c).count() as f64
                / args.configurations as f64,
            ours_with_fk_us: with_fk,
            ours_check_us: check,
            parry_check_us: parry,
            ratio_to_parry: check / parry,
            disagreements,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    println!(
        "collision, home scene, {} random configurations per robot (mean per check, median of 7 batches)",
        args.configurations
    );
    for r in &rows {
        println!(
            "{}: {} parts, {} self pairs vs {} boxes, {:.0} % colliding: ours {:.2} µs (with FK {:.2} µs), parry generic {:.2} µs, ratio {:.2}; collision-free only: ours {:.2} µs, parry {:.2} µs; {} disagreements",
            r.robot,
            r.parts,
            r.self_pairs,
            r.obstacles,
            r.colliding_pct,
            r.ours_check_us,
            r.ours_with_fk_us,
            r.parry_check_us,
            r.ratio_to_parry,
            r.ours_free_us,
            r.parry_free_us,
            r.disagreements
        );
    }
    Ok(())
}

pub struct GraphBenchArgs<'a> {
    pub root: &'a Path,
    pub robot: &'a str,
    pub reps: usize,
    pub json: bool,
}

#[derive(Debug, Serialize)]
struct GraphReport {
    robot: String,
    nodes: usize,
    edges: usize,
    build_median_s: f64,
    /// The R-LGP paper's build time for 200 nodes (published, not measured here).
    paper_build_s: f64,
    queries: usize,
    solved: usize,
    query_median_ms: f64,
    query_p95_ms: f64,
    /// The same split by outcome: found paths, and answers that there is none.
    solved_median_ms: f64,
    solved_p95_ms: f64,
    failed_median_ms: f64,
    failed_p95_ms: f64,
    library_hit_median_us: f64,
}

/// Reachability graph: build time, first-time query time from every place and furniture stand
/// pose to every object's pre-grasp point, and the solution library's answer to the same queries.
pub fn graph(args: &GraphBenchArgs<'_>) -> anyhow::Result<()> {
    use crate::motion::graph::{Endpoint, Graph, GraphConfig};
    let robot = Robot::load(&args.root.join("robots").join(args.robot))?;
    let world = crate::domain::world::World::load(
        &args.root.join("datasets/scenes/home.toml"),
        robot.config.base_radius_m,
    )?;
    let statics = world.static_obstacles();
    let workspace = crate::domain::feasibility::workspace(&world);
    let mut builds = Vec::new();
    let mut graph = None;
    for _ in 0..args.reps.max(1) {
        let started = Instant::now();
        let g = Graph::build(&robot, &statics, workspace, GraphConfig::default());
        builds.push(started.elapsed().as_secs_f64());
        graph = Some(g);
    }
    let mut g = graph.context("no graph built")?;
    let (nodes, edges) = (g.nodes.len(), g.edge_count());
    let mut starts = Vec::new();
    for site in world.sites() {
        if let Some(p) = world.stand_pose(&site) {
            let mut x = vec![0.0; g.chain().dof()];
            g.chain().vars_of(&robot.nominal(), &mut x);
            x[0] = p.x_m;
            x[1] = p.y_m;
            x[2] = p.yaw_rad;
            starts.push(x);
        }
    }
    let movable = world.movable_obstacles();
    let mut first = Vec::new();
    let (mut solved_ms, mut failed_ms) = (Vec::new(), Vec::new());
    let mut hits = Vec::new();
    let mut solved = 0;
    let mut asked = Vec::new();
    for start in &starts {
        for o in &world.objects {
            let goal =
                crate::domain::skills::pregrasp_point(&world, &o.id).context("object vanished")?;
            let extra: Vec<crate::common::geometry::Aabb> = movable
                .iter()
                .filter(|(n, _)| n != o.id.as_str())
                .map(|(_, b)| *b)
                .collect();
            let (s, e) = (Endpoint::Config(start.clone()), Endpoint::Position(goal));
            let started = Instant::now();
            let result = g.query(&s, &e, &extra);
            let ms = started.elapsed().as_secs_f64() * 1e3;
            first.push(ms);
            if result.is_ok() {
                solved += 1;
                solved_ms.push(ms);
                asked.push((s, e, extra));
            } else {
                failed_ms.push(ms);
            }
        }
    }
    for (s, e, extra) in &asked {
        let started = Instant::now();
        let r = g.query(s, e, extra);
        hits.push(started.elapsed().as_secs_f64() * 1e6);
        std::hint::black_box(r.is_ok());
    }
    let report = GraphReport {
        robot: args.robot.to_string(),
        nodes,
        edges,
        build_median_s: median(&builds),
        paper_build_s: 14.2,
        queries: first.len(),
        solved,
        query_median_ms: median(&first),
        query_p95_ms: percentile(&first, 95.0),
        solved_median_ms: median(&solved_ms),
        solved_p95_ms: percentile(&solved_ms, 95.0),
        failed_median_ms: median(&failed_ms),
        failed_p95_ms: percentile(&failed_ms, 95.0),
        library_hit_median_us: median(&hits),
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "reachability graph, {} in the home scene: {} nodes, {} edges",
        report.robot, report.nodes, report.edges
    );
    println!(
        "build: median {:.3} s over {} builds (R-LGP paper: {:.1} s for 200 nodes; ratio {:.4})",
        report.build_median_s,
        builds.len(),
        report.paper_build_s,
        report.build_median_s / report.paper_build_s
    );
    println!(
        "query (first time, {} queries from every stand pose to every object, {} solved): median {:.2} ms, p95 {:.2} ms",
        report.queries, report.solved, report.query_median_ms, report.query_p95_ms
    );
    println!(
        "  paths found: median {:.2} ms, p95 {:.2} ms; no path (out of reach, in collision): median {:.2} ms, p95 {:.2} ms",
        report.solved_median_ms,
        report.solved_p95_ms,
        report.failed_median_ms,
        report.failed_p95_ms
    );
    println!(
        "solution library (the same queries again): median {:.2} µs",
        report.library_hit_median_us
    );
    Ok(())
}

pub struct TrajBenchArgs<'a> {
    pub root: &'a Path,
    pub tasks: usize,
    pub seed: u64,
    pub json: bool,
    /// A Python with the `robotic` package: KOMO solves the same tasks in the same run.
    pub vs_komo: Option<&'a Path>,
}

#[derive(Debug, Serialize)]
struct TrajRow {
    robot: String,
    dof: usize,
    steps: usize,
    tasks: usize,
    feasible_pct: f64,
    median_ms: f64,
    p95_ms: f64,
    mean_iterations: f64,
    /// KOMO on this machine, from the issue: 17 ms (7 DoF), 75 ms (10 DoF mobile).
    komo_anchor_ms: f64,
    /// KOMO on the same tasks in this run (`--vs-komo`), judged by our check.
    komo: Option<super::komo::Figures>,
    /// Why KOMO did not run, when it was asked to.
    komo_error: Option<String>,
    /// Our median ÷ KOMO's (solve alone), when it ran.
    ratio_to_komo: Option<f64>,
}

/// Trajectory optimisation on random reach tasks in the home scene: from a random reachability
/// graph node to the end-effector position of another within 1.5 m, among the furniture and the
/// objects; initialised from the graph's path between them, resampled to the step count.
pub fn traj(args: &TrajBenchArgs<'_>) -> anyhow::Result<()> {
    use crate::motion::graph::{Endpoint, Graph, GraphConfig};
    use crate::motion::traj::{TrajOptimizer, TrajOptions, resample};
    let mut rows = Vec::new();
    for (name, anchor) in [("hsr", 75.0), ("pr2", 75.0)] {
        let robot = Robot::load(&args.root.join("robots").join(name))?;
        let world = crate::domain::world::World::load(
            &args.root.join("datasets/scenes/home.toml"),
            robot.config.base_radius_m,
        )?;
        let obstacles: Vec<crate::common::geometry::Aabb> =
            world.obstacles().into_iter().map(|(_, b)| b).collect();
        let statics = world.static_obstacles();
        let movable: Vec<crate::common::geometry::Aabb> = world
            .movable_obstacles()
            .into_iter()
            .map(|(_, b)| b)
            .collect();
        let mut graph = Graph::build(
            &robot,
            &statics,
            crate::domain::feasibility::workspace(&world),
            GraphConfig::default(),
        );
        let mut opt = TrajOptimizer::new(&robot);
        let options = TrajOptions::default();
        let mut rng = Pcg64Mcg::seed_from_u64(args.seed);
        let built = graph.nodes.len();
        let mut times = Vec::new();
        let mut feasible = 0;
        let mut iterations = 0;
        let mut attempts = 0;
        let mut tasks = Vec::new();
        while times.len() < args.tasks && attempts < args.tasks * 20 {
            attempts += 1;
            let a = rng.random_range(0..built);
            let b = rng.random_range(0..built);
            let (na, nb) = (graph.nodes[a].clone(), graph.nodes[b].clone());
            let d = ((na.x[0] - nb.x[0]).powi(2)
                + (na.x[1] - nb.x[1]).powi(2)
                + (na.x[2] - nb.x[2]).powi(2))
            .sqrt();
            if a == b || d > 1.5 {
                continue;
            }
            let Ok(path) = graph.query(
                &Endpoint::Config(na.q.clone()),
                &Endpoint::Position(nb.x),
                &movable,
            ) else {
                continue;
            };
            if path.waypoints.len() < 2 {
                continue;
            }
            let init = resample(&path.waypoints, options.steps);
            let goal = nalgebra::Vector3::from(nb.x);
            let started = Instant::now();
            let t = opt.optimize(&na.q, &goal, &init, &obstacles, &options);
            times.push(started.elapsed().as_secs_f64() * 1e3);
            tasks.push(super::komo::Task {
                start: na.q,
                init,
                goal: nb.x,
            });
            feasible += usize::from(t.feasible);
            iterations += t.iterations;
        }
        let median_ms = median(&times);
        let (komo, komo_error) = match args.vs_komo {
            None => (None, None),
            Some(python) => {
                match super::komo::run(python, &robot, &tasks, &mut opt, &obstacles, &options) {
                    Ok(f) => (Some(f), None),
                    Err(e) => (None, Some(format!("{e:#}"))),
                }
            }
        };
        rows.push(TrajRow {
            robot: name.to_string(),
            dof: opt.chain().dof(),
            steps: options.steps,
            tasks: times.len(),
            feasible_pct: 100.0 * feasible as f64 / times.len().max(1) as f64,
            median_ms,
            p95_ms: percentile(&times, 95.0),
            mean_iterations: iterations as f64 / times.len().max(1) as f64,
            komo_anchor_ms: anchor,
            ratio_to_komo: komo.as_ref().map(|k| median_ms / k.median_ms),
            komo,
            komo_error,
        });
    }
    let polish = polish_rows(args.root)?;
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "random_tasks": rows, "home_picks": polish })
        );
        return Ok(());
    }
    println!(
        "trajectory optimisation, home scene: random reach tasks within 1.5 m among furniture and objects, initialised from the graph's path"
    );
    for r in &rows {
        println!(
            "{}: {} DoF × {} steps, {} tasks: {:.1} % feasible, median {:.2} ms, p95 {:.2} ms, {:.1} Gauss–Newton steps (KOMO here, from the issue: {:.0} ms for 10-DoF mobile; ratio {:.2})",
            r.robot,
            r.dof,
            r.steps,
            r.tasks,
            r.feasible_pct,
            r.median_ms,
            r.p95_ms,
            r.mean_iterations,
            r.komo_anchor_ms,
            r.median_ms / r.komo_anchor_ms
        );
        match (&r.komo, &r.komo_error, r.ratio_to_komo) {
            (Some(k), _, Some(ratio)) => println!(
                "  KOMO (robotic {}, same tasks, start and initial path, same run): {:.1} % feasible by our check ({:.1} % by its own; median violation {:.1e}), median {:.2} ms solving, {:.2} ms with building the problem; ours ÷ KOMO's solve {ratio:.2}",
                k.version,
                k.feasible_pct,
                k.komo_feasible_pct,
                k.median_violation,
                k.median_ms,
                k.median_with_setup_ms
            ),
            (_, Some(e), _) => println!("  KOMO did not run: {e}"),
            _ => {}
        }
    }
    println!(
        "the chat's picks, polished: every object on furniture, from its stand pose; graph path vs the optimised trajectory that replaces it when feasible and collision-free pose by pose"
    );
    for r in &polish {
        println!(
            "{}: {}/{} polished; median over polished: config-space length {:.2} → {:.2} (ratio {:.2}), sum of squared accelerations {:.4} → {:.4} (ratio {:.3}); polish median {:.1} ms",
            r.robot,
            r.polished,
            r.picks,
            r.length_raw,
            r.length_polished,
            r.length_polished / r.length_raw,
            r.accel_raw,
            r.accel_polished,
            r.accel_polished / r.accel_raw,
            r.polish_ms
        );
    }
    Ok(())
}

#[derive(Debug, Serialize)]
struct PolishRow {
    robot: String,
    picks: usize,
    polished: usize,
    length_raw: f64,
    length_polished: f64,
    accel_raw: f64,
    accel_polished: f64,
    polish_ms: f64,
}

/// Config-space length and sum of squared accelerations (angles that wrap compared the short
/// way round) of a waypoint path.
fn path_shape(chain: &crate::motion::kin::Chain, p: &[Vec<f64>]) -> (f64, f64) {
    let d = |a: &[f64], b: &[f64], i: usize| {
        if chain.wraps[i] {
            crate::common::geometry::wrap_angle(b[i] - a[i])
        } else {
            b[i] - a[i]
        }
    };
    let length = p
        .windows(2)
        .map(|w| {
            (0..w[0].len())
                .map(|i| d(&w[0], &w[1], i).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .sum();
    let accel = p
        .windows(3)
        .map(|w| {
            (0..w[0].len())
                .map(|i| (d(&w[1], &w[2], i) - d(&w[0], &w[1], i)).powi(2))
                .sum::<f64>()
        })
        .sum();
    (length, accel)
}

/// The chat's pick motions on both robots, raw and polished.
fn polish_rows(root: &Path) -> anyhow::Result<Vec<PolishRow>> {
    let mut rows = Vec::new();
    for name in ["hsr", "pr2"] {
        let robot = Robot::load(&root.join("robots").join(name))?;
        let mut world = crate::domain::world::World::load(
            &root.join("datasets/scenes/home.toml"),
            robot.config.base_radius_m,
        )?;
        let mut planner = crate::domain::feasibility::MotionPlanner::new(&robot, &world, None);
        let chain = planner.graph().chain().clone();
        let (mut picks, mut times) = (0, Vec::new());
        let (mut l0, mut l1, mut a0, mut a1) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for f in world.furniture.clone() {
            let Some(pose) = world.stand_pose(&f.id) else {
                continue;
            };
            world.robot.base = pose;
            world.robot.at = f.id.clone();
            for o in world.objects.clone() {
                if world.furniture_holding(&o).map(|h| &h.id) != Some(&f.id) {
                    continue;
                }
                let (Ok(r), Some(goal)) = (
                    planner.reach(&world, &o.id),
                    crate::domain::skills::pregrasp_point(&world, &o.id),
                ) else {
                    continue;
                };
                picks += 1;
                let started = Instant::now();
                let (p, polished) = planner.polish(&world, &r.path.waypoints, goal, Some(&o.id));
                times.push(started.elapsed().as_secs_f64() * 1e3);
                if polished {
                    let (lr, ar) = path_shape(&chain, &r.path.waypoints);
                    let (lp, ap) = path_shape(&chain, &p);
                    l0.push(lr);
                    l1.push(lp);
                    a0.push(ar);
                    a1.push(ap);
                }
            }
        }
        rows.push(PolishRow {
            robot: name.to_string(),
            picks,
            polished: l1.len(),
            length_raw: median(&l0),
            length_polished: median(&l1),
            accel_raw: median(&a0),
            accel_polished: median(&a1),
            polish_ms: median(&times),
        });
    }
    Ok(rows)
}
