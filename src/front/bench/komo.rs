//! KOMO beside our trajectory optimiser (`bench traj --vs-komo [PYTHON]`): the same robot, scene
//! and tasks, from the same start and the same initial path, solved by KOMO from the `robotic`
//! PyPI package (Toussaint's rai; installed by you, never shipped) in the same run, and both
//! results judged by our own constraint check (`TrajOptimizer::violation`).
//!
//! The problem handed over: the robot's tree with only the optimised chain's joints free (every
//! other joint fixed at its nominal value; a joint about an arbitrary axis becomes rai's
//! `hingeX`/`transX` between two fixed rotations), its collision parts (a URDF cylinder as the
//! capsule we use), the scene's boxes grown by the collision margin (rai's sphere-swept box, so
//! "no penetration" there is "margin kept" here), the step count, the per-step limit on every
//! variable, and per task the start, the initial path and the goal. KOMO's problem: squared
//! accelerations, the hand at the goal at the last step, no penetration, joint limits and the
//! per-step limit at every step, at rest at the end — ours, term for term. One difference we
//! cannot hand over: rai decides itself which of the robot's own parts may touch (it skips parts
//! on neighbouring links), where we check the pairs our robot model lists.

use std::path::Path;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Serialize;

use super::median;
use crate::common::geometry::Aabb;
use crate::motion::robot::{Geometry, JointKind, Robot};
use crate::motion::traj::{TrajOptimizer, TrajOptions};

/// One reach task as both optimisers get it.
#[derive(Debug, Clone, Serialize)]
pub struct Task {
    /// Chain variables at the start (at rest).
    pub start: Vec<f64>,
    /// The initial path: one configuration per step.
    pub init: Vec<Vec<f64>>,
    pub goal: [f64; 3],
}

/// What KOMO did on the tasks, judged by our check.
#[derive(Debug, Clone, Serialize)]
pub struct Figures {
    /// The `robotic` package's version.
    pub version: String,
    pub tasks: usize,
    /// Tasks whose path passes our check (`violation` within our tolerance).
    pub feasible_pct: f64,
    /// Tasks KOMO itself called feasible.
    pub komo_feasible_pct: f64,
    /// Median over tasks of our check's largest violation on KOMO's path (metres or radians).
    pub median_violation: f64,
    /// Median of the solve alone (`NLP_Solver.solve`).
    pub median_ms: f64,
    /// Median of building the problem (objectives, initial path) and solving it.
    pub median_with_setup_ms: f64,
}

/// A pose as rai writes it: x, y, z, then the quaternion w, x, y, z.
fn pose7(p: &Isometry3<f64>) -> [f64; 7] {
    let t = p.translation.vector;
    let q = p.rotation;
    [t.x, t.y, t.z, q.w, q.i, q.j, q.k]
}

/// The rotation that takes the x axis to `axis`.
fn x_to(axis: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::x(), axis).unwrap_or_else(|| {
        // Antiparallel: half a turn about z.
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI)
    })
}

/// The problem's fixed part, as the script reads it.
fn problem(
    robot: &Robot,
    opt: &TrajOptimizer,
    obstacles: &[Aabb],
    options: &TrajOptions,
) -> serde_json::Value {
    let chain = opt.chain();
    let nominal = robot.nominal();
    let link = |i: usize| format!("link_{}", robot.links[i]);
    let free = |active: usize| chain.vars.contains(&active);
    let joints: Vec<serde_json::Value> = robot
        .joints
        .iter()
        .map(|j| {
            let source = j.source();
            // rai's mimic copies its source's value unscaled, so a mimic with a multiplier or an
            // offset (the HSR's torso, half the arm lift) stays at its nominal value there.
            let copies = j.mimic.is_none_or(|(_, m, o)| m == 1.0 && o == 0.0);
            let moving =
                j.kind != JointKind::Fixed && copies && source.is_some_and(|(a, _, _)| free(a));
            if !moving {
                // Fixed here: the joint's motion at the nominal configuration folded in.
                let value = source.map_or(0.0, |(a, m, o)| nominal[a] * m + o);
                let motion = j.motion(value);
                return serde_json::json!({
                    "name": format!("joint_{}", j.name),
                    "parent": link(j.parent_link),
                    "child": link(j.child_link),
                    "pre": pose7(&(j.origin * motion)),
                    "post": pose7(&Isometry3::identity()),
                    "type": "fixed",
                });
            }
            let r = x_to(&j.axis.into_inner());
            let pre = j.origin * Isometry3::from_parts(Translation3::identity(), r);
            let post = Isometry3::from_parts(Translation3::identity(), r.inverse());
            let active = source.map_or(0, |(a, _, _)| a);
            let mimic = j.mimic.and_then(|_| {
                robot
                    .joints
                    .iter()
                    .find(|k| k.active == Some(active))
                    .map(|k| format!("joint_{}", k.name))
            });
            let limits = match j.kind {
                JointKind::Continuous => serde_json::Value::Null,
                _ => serde_json::json!([j.lower, j.upper]),
            };
            serde_json::json!({
                "name": format!("joint_{}", j.name),
                "parent": link(j.parent_link),
                "child": link(j.child_link),
                "pre": pose7(&pre),
                "post": pose7(&post),
                "type": if j.kind == JointKind::Prismatic { "trans" } else { "hinge" },
                "limits": limits,
                "mimic": mimic,
            })
        })
        .collect();
    let shapes: Vec<serde_json::Value> = robot
        .shapes
        .iter()
        .map(|s| {
            // As our collision model takes it (a cylinder is the capsule inside it).
            let (kind, size) = match (s.geometry, s.geometry.swept()) {
                (Geometry::Box { size }, _) => ("box", size.to_vec()),
                (_, Some((half, radius))) if half > 0.0 => ("capsule", vec![2.0 * half, radius]),
                (_, Some((_, radius))) => ("sphere", vec![radius]),
                (_, None) => unreachable!("only a box is not swept"),
            };
            serde_json::json!({
                "link": link(s.link),
                "pose": pose7(&s.origin),
                "kind": kind,
                "size": size,
            })
        })
        .collect();
    let root = robot.joints.first().map_or(0, |j| j.parent_link);
    serde_json::json!({
        "root": link(root),
        "joints": joints,
        "shapes": shapes,
        "tip": link(robot.link_index(&chain.tip_link).unwrap_or(0)),
        "self_pairs": crate::motion::collision::Body::new(robot).self_pairs,
        "dof": chain.dof(),
        "obstacles": obstacles.iter().map(|b| serde_json::json!({"min": b.min, "max": b.max})).collect::<Vec<_>>(),
        "margin": options.margin_m,
        "steps": options.steps,
        "max_step": options.max_step,
    })
}

/// Builds the rai configuration from the problem, solves each task with KOMO, prints one JSON
/// object: the package's version and, per task, the path and the times.
const SCRIPT: &str = r#"
import json, sys, time
import numpy as np
import robotic as ry

cfg = json.load(open(sys.argv[1]))
C = ry.Config()
C.addFrame(cfg["root"])
for j in cfg["joints"]:
    C.addFrame(j["name"] + "_pre", j["parent"]).setRelativePose(j["pre"])
    C.addFrame(j["name"], j["name"] + "_pre")
    C.addFrame(j["child"], j["name"]).setRelativePose(j["post"])
# Joints once every frame exists (a mimic's source may come later in the tree).
for j in cfg["joints"]:
    if j["type"] == "fixed":
        continue
    f = C.getFrame(j["name"])
    jt = ry.JT.hingeX if j["type"] == "hinge" else ry.JT.transX
    if j["mimic"] is not None:
        f.setJoint(jt, mimic=C.getFrame(j["mimic"]))
    elif j["limits"] is not None:
        f.setJoint(jt, limits=np.array(j["limits"], dtype=float))
    else:
        f.setJoint(jt)
# The robot's parts: none against its own chain (contact -10 skips ten links up); the pairs
# our model checks are constraints of their own below.
for k, s in enumerate(cfg["shapes"]):
    f = C.addFrame("part%d" % k, s["link"]).setRelativePose(s["pose"])
    kind = {"sphere": ry.ST.sphere, "capsule": ry.ST.capsule, "box": ry.ST.box}[s["kind"]]
    f.setShape(kind, s["size"]).setContact(-10)
# The scene's boxes, grown by the margin, as one rigid body (they never collide with each other).
m = cfg["margin"]
C.addFrame("scene")
for k, b in enumerate(cfg["obstacles"]):
    lo, hi = np.array(b["min"]), np.array(b["max"])
    size = list(hi - lo + 2 * m) + [m]
    f = C.addFrame("obstacle%d" % k, "scene").setPosition((lo + hi) / 2)
    f.setShape(ry.ST.ssBox, size).setContact(1)
n, T, v = cfg["dof"], cfg["steps"], cfg["max_step"]
if C.getJointDimension() != n:
    sys.exit("the rebuilt robot has %d free joints, the chain %d" % (C.getJointDimension(), n))
out = []
for t in cfg["tasks"]:
    t0 = time.perf_counter()
    C.setJointState(np.array(t["start"], dtype=float))
    # One slice per phase: a slice is a step, velocities are per step.
    komo = ry.KOMO(C, T, 1, 2, True)
    komo.addControlObjective([], 2, 1.0)
    komo.addObjective([T], ry.FS.position, [cfg["tip"]], ry.OT.eq, [1e1], t["goal"])
    komo.addObjective([], ry.FS.accumulatedCollisions, [], ry.OT.eq, [1e0])
    for a, b in cfg["self_pairs"]:
        komo.addObjective([], ry.FS.negDistance, ["part%d" % a, "part%d" % b], ry.OT.ineq, [1e0], [-m])
    komo.addObjective([], ry.FS.jointLimits, [], ry.OT.ineq, [1e0])
    komo.addObjective([], ry.FS.qItself, [], ry.OT.ineq, [1e0], [v] * n, order=1)
    komo.addObjective([], ry.FS.qItself, [], ry.OT.ineq, [-1e0], [-v] * n, order=1)
    komo.addObjective([T], ry.FS.qItself, [], ry.OT.eq, [1e0], [], order=1)
    komo.initWithPath(np.array(t["init"], dtype=float))
    t1 = time.perf_counter()
    ret = ry.NLP_Solver(komo.nlp(), verbose=0).solve()
    t2 = time.perf_counter()
    out.append({"setup": t1 - t0, "solve": t2 - t1, "feasible": bool(ret.feasible),
                "path": np.asarray(komo.getPath()).tolist()})
version = ry.version() if callable(ry.version) else ry.version
print(json.dumps({"version": str(version), "tasks": out}))
"#;

/// Runs KOMO on `tasks` with `python` and judges its paths with `opt` (made for `robot`).
pub fn run(
    python: &Path,
    robot: &Robot,
    tasks: &[Task],
    opt: &mut TrajOptimizer,
    obstacles: &[Aabb],
    options: &TrajOptions,
) -> anyhow::Result<Figures> {
    let mut cfg = problem(robot, opt, obstacles, options);
    cfg["tasks"] = serde_json::to_value(tasks)?;
    let v = super::run_python_json(python, SCRIPT, &cfg, "KOMO (robotic)")?;
    let done = v["tasks"].as_array().cloned().unwrap_or_default();
    if done.len() != tasks.len() {
        anyhow::bail!(
            "KOMO (robotic) answered {} of {} tasks",
            done.len(),
            tasks.len()
        );
    }
    let n = opt.chain().dof();
    let (mut solve, mut whole) = (Vec::new(), Vec::new());
    let (mut ours_ok, mut theirs_ok) = (0, 0);
    let mut violations = Vec::new();
    for (task, d) in tasks.iter().zip(&done) {
        let s = d["solve"].as_f64().unwrap_or(f64::NAN) * 1e3;
        solve.push(s);
        whole.push(s + d["setup"].as_f64().unwrap_or(f64::NAN) * 1e3);
        theirs_ok += usize::from(d["feasible"].as_bool().unwrap_or(false));
        let x: Vec<f64> = d["path"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|row| row.as_array())
            .flat_map(|row| row.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)))
            .collect();
        if x.len() != options.steps * n {
            anyhow::bail!(
                "KOMO (robotic) gave a path of {} numbers, not {} steps × {n}",
                x.len(),
                options.steps
            );
        }
        let goal = Vector3::from(task.goal);
        let violation = opt.violation(&task.start, &x, &goal, obstacles, options);
        ours_ok += usize::from(violation <= options.tolerance);
        violations.push(violation);
    }
    let pct = |k: usize| 100.0 * k as f64 / tasks.len().max(1) as f64;
    Ok(Figures {
        version: v["version"].as_str().unwrap_or("?").to_string(),
        tasks: tasks.len(),
        feasible_pct: pct(ours_ok),
        komo_feasible_pct: pct(theirs_ok),
        median_violation: median(&violations),
        median_ms: median(&solve),
        median_with_setup_ms: median(&whole),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::kin::Chain;
    use nalgebra::{Quaternion, Translation3};

    fn iso(p: &serde_json::Value) -> Isometry3<f64> {
        let v: Vec<f64> = p
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        Isometry3::from_parts(
            Translation3::new(v[0], v[1], v[2]),
            UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[4], v[5], v[6])),
        )
    }

    /// The tree handed to rai, composed the way rai composes it (pre, the joint about or along
    /// x, post), puts the tip where our kinematics does, for chain values away from zero.
    #[test]
    fn the_exported_tree_has_our_kinematics() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        for name in ["hsr", "pr2"] {
            let robot = Robot::load(&root.join("robots").join(name)).unwrap();
            let opt = TrajOptimizer::new(&robot);
            let p = problem(&robot, &opt, &[], &TrajOptions::default());
            let chain = Chain::new(&robot, &robot.config.end_effector).unwrap();
            let x: Vec<f64> = chain
                .limits
                .iter()
                .enumerate()
                .map(|(i, &(lo, hi))| {
                    let (lo, hi) = (lo.max(-2.0), hi.min(2.0));
                    lo + (hi - lo) * (0.2 + 0.07 * i as f64)
                })
                .collect();
            let mut q = robot.nominal();
            chain.set_vars(&x, &mut q);
            // rai's joint values: the free joints in tree order, which is the chain's order.
            let mut frames = std::collections::HashMap::new();
            frames.insert(
                p["root"].as_str().unwrap().to_string(),
                Isometry3::identity(),
            );
            let mut values = x.iter();
            let mut named = std::collections::HashMap::new();
            for j in p["joints"].as_array().unwrap() {
                let parent = frames[j["parent"].as_str().unwrap()];
                let motion = match j["type"].as_str().unwrap() {
                    "fixed" => Isometry3::identity(),
                    kind => {
                        let v = match j["mimic"].as_str() {
                            Some(source) => named[source],
                            None => *values.next().unwrap(),
                        };
                        named.insert(j["name"].as_str().unwrap().to_string(), v);
                        if kind == "hinge" {
                            Isometry3::rotation(Vector3::x() * v)
                        } else {
                            Isometry3::translation(v, 0.0, 0.0)
                        }
                    }
                };
                let child = parent * iso(&j["pre"]) * motion * iso(&j["post"]);
                frames.insert(j["child"].as_str().unwrap().to_string(), child);
            }
            assert!(values.next().is_none(), "{name}: every chain value used");
            let ours = robot.link_pose(&q, &robot.config.end_effector).unwrap();
            let theirs = frames[p["tip"].as_str().unwrap()];
            let d = (ours.translation.vector - theirs.translation.vector).norm();
            let a = ours.rotation.angle_to(&theirs.rotation);
            assert!(
                d < 1e-9 && a < 1e-9,
                "{name}: tip differs by {d} m, {a} rad"
            );
        }
    }
}
