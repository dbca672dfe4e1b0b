//! Kinematics hot path: a serial chain compiled from the robot tree (root to one link), with
//! forward kinematics and the geometric Jacobian that allocate nothing once a `ChainScratch` exists.
//!
//! The chain's variables are the active joints on the path, in path order (for the HSR palm: base
//! x, y, yaw, arm lift, flex, roll, wrist flex, wrist roll). Mimic joints on the path add their
//! multiple to their source's column. Fixed joints are folded into the next joint's offset. Pure
//! and deterministic; must not know about scenes or collision.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::motion::robot::{JointKind, Robot};

#[derive(Debug, Clone)]
struct ChainJoint {
    /// Transform from the previous moving joint's frame (after its motion) to this joint's frame.
    offset: Isometry3<f64>,
    axis: Vector3<f64>,
    prismatic: bool,
    /// Index into the chain's variables, multiplier, offset (1, 0 for non-mimic joints).
    var: usize,
    mult: f64,
    add: f64,
}

/// A root-to-link chain of one robot.
#[derive(Debug, Clone)]
pub struct Chain {
    joints: Vec<ChainJoint>,
    /// Fixed transform from the last moving joint to the tip link.
    tip: Isometry3<f64>,
    /// Active-joint index (into the robot's `q`) of each chain variable.
    pub vars: Vec<usize>,
    /// Limits of each variable.
    pub limits: Vec<(f64, f64)>,
    /// Whether each variable is an angle that wraps (continuous joints).
    pub wraps: Vec<bool>,
    /// Whether each variable is a length (prismatic joints), not an angle.
    pub prismatic: Vec<bool>,
    pub tip_link: String,
}

/// Reusable buffers for `Chain`: joint frames in the world.
#[derive(Debug, Clone)]
pub struct ChainScratch {
    frames: Vec<Isometry3<f64>>,
}

impl Chain {
    /// The chain from the root link to `link` (poses in the world frame); `None` when the robot
    /// has no such link.
    pub fn new(robot: &Robot, link: &str) -> Option<Chain> {
        Self::between(robot, None, link)
    }

    /// The chain from link `from` (the root when `None`) to `link`, poses in `from`'s frame;
    /// `None` when a link is missing or `from` is not above `link` in the tree.
    pub fn between(robot: &Robot, from: Option<&str>, link: &str) -> Option<Chain> {
        let target = robot.link_index(link)?;
        let stop = match from {
            Some(f) => Some(robot.link_index(f)?),
            None => None,
        };
        // Walk from the link up to `from` (or the root), collecting joints.
        let mut path = Vec::new();
        let mut at = target;
        while Some(at) != stop {
            let Some(j) = robot.joints.iter().position(|j| j.child_link == at) else {
                if stop.is_some() {
                    return None;
                }
                break;
            };
            path.push(j);
            at = robot.joints[j].parent_link;
        }
        path.reverse();
        let mut vars: Vec<usize> = Vec::new();
        let mut joints = Vec::new();
        let mut pending = Isometry3::identity();
        for &k in &path {
            let j = &robot.joints[k];
            let Some((active, mult, add)) = j.source().filter(|_| j.kind != JointKind::Fixed)
            else {
                pending *= j.origin;
                continue;
            };
            let var = match vars.iter().position(|&v| v == active) {
                Some(v) => v,
                None => {
                    vars.push(active);
                    vars.len() - 1
                }
            };
            joints.push(ChainJoint {
                offset: pending * j.origin,
                axis: j.axis.into_inner(),
                prismatic: j.kind == JointKind::Prismatic,
                var,
                mult,
                add,
            });
            pending = Isometry3::identity();
        }
        let limits = vars.iter().map(|&a| robot.active_limits[a]).collect();
        let wraps = vars
            .iter()
            .map(|&a| {
                robot
                    .joints
                    .iter()
                    .any(|j| j.active == Some(a) && j.kind == JointKind::Continuous)
            })
            .collect();
        let prismatic = vars
            .iter()
            .map(|&a| {
                robot
                    .joints
                    .iter()
                    .any(|j| j.active == Some(a) && j.kind == JointKind::Prismatic)
            })
            .collect();
        Some(Chain {
            joints,
            tip: pending,
            vars,
            limits,
            wraps,
            prismatic,
            tip_link: link.to_string(),
        })
    }

    pub fn dof(&self) -> usize {
        self.vars.len()
    }

    /// The middle of every variable's range (0 for angles that wrap): TRAC-IK's seed.
    pub fn mid_limits(&self) -> Vec<f64> {
        self.limits
            .iter()
            .zip(&self.wraps)
            .map(|(&(lo, hi), &w)| if w { 0.0 } else { (lo + hi) / 2.0 })
            .collect()
    }

    pub fn scratch(&self) -> ChainScratch {
        ChainScratch {
            frames: vec![Isometry3::identity(); self.joints.len()],
        }
    }

    /// The chain variables taken from a full configuration.
    pub fn vars_of(&self, q: &[f64], x: &mut [f64]) {
        for (xi, &a) in x.iter_mut().zip(&self.vars) {
            *xi = q[a];
        }
    }

    /// Writes chain variables into a full configuration.
    pub fn set_vars(&self, x: &[f64], q: &mut [f64]) {
        for (&xi, &a) in x.iter().zip(&self.vars) {
            q[a] = xi;
        }
    }

    /// World pose of the tip for chain variables `x`; joint frames are left in `scratch`.
    pub fn fk(&self, x: &[f64], scratch: &mut ChainScratch) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for (j, frame) in self.joints.iter().zip(scratch.frames.iter_mut()) {
            t *= j.offset;
            *frame = t;
            let v = x[j.var] * j.mult + j.add;
            if j.prismatic {
                t *= Translation3::from(j.axis * v);
            } else {
                t *= UnitQuaternion::from_scaled_axis(j.axis * v);
            }
        }
        t * self.tip
    }

    /// Tip pose and the geometric Jacobian in the world frame, column-major 6 × dof into `jac`
    /// (rows: linear velocity x y z, angular velocity x y z).
    pub fn fk_jacobian(
        &self,
        x: &[f64],
        scratch: &mut ChainScratch,
        jac: &mut [f64],
    ) -> Isometry3<f64> {
        let tip = self.fk(x, scratch);
        let p = tip.translation.vector;
        jac[..6 * self.dof()].fill(0.0);
        for (j, frame) in self.joints.iter().zip(&scratch.frames) {
            let z = frame.rotation * j.axis;
            let col = &mut jac[6 * j.var..6 * j.var + 6];
            if j.prismatic {
                for r in 0..3 {
                    col[r] += z[r] * j.mult;
                }
            } else {
                let lin = z.cross(&(p - frame.translation.vector));
                for r in 0..3 {
                    col[r] += lin[r] * j.mult;
                    col[3 + r] += z[r] * j.mult;
                }
            }
        }
        tip
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn hsr() -> crate::motion::robot::Robot {
        crate::testing::hsr()
    }

    #[test]
    fn chain_fk_matches_the_tree() {
        let r = hsr();
        let chain = Chain::new(&r, "hand_palm_link").unwrap();
        let names: Vec<&str> = chain
            .vars
            .iter()
            .map(|&a| r.active_names[a].as_str())
            .collect();
        assert_eq!(
            names,
            [
                "base_x_joint",
                "base_y_joint",
                "base_yaw_joint",
                "arm_lift_joint",
                "arm_flex_joint",
                "arm_roll_joint",
                "wrist_flex_joint",
                "wrist_roll_joint"
            ]
        );
        assert_eq!(chain.wraps.iter().filter(|w| **w).count(), 1);
        let mut s = chain.scratch();
        let mut q = r.nominal();
        let mut x = vec![0.0; chain.dof()];
        for k in 0..50 {
            for (i, v) in q.iter_mut().enumerate() {
                *v = ((k * 7 + i * 3) as f64 * 0.37).sin();
            }
            chain.vars_of(&q, &mut x);
            let a = chain.fk(&x, &mut s);
            let b = r.link_pose(&q, "hand_palm_link").unwrap();
            assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
            assert!(a.rotation.angle_to(&b.rotation) < 1e-9);
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let r = hsr();
        for link in ["hand_palm_link", "head_rgbd_sensor_link"] {
            let chain = Chain::new(&r, link).unwrap();
            let n = chain.dof();
            let mut s = chain.scratch();
            let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.9).cos() * 0.7).collect();
            let mut jac = vec![0.0; 6 * n];
            let t0 = chain.fk_jacobian(&x, &mut s, &mut jac);
            let h = 1e-7;
            for c in 0..n {
                let mut xp = x.clone();
                xp[c] += h;
                let t1 = chain.fk(&xp, &mut s);
                let dp = (t1.translation.vector - t0.translation.vector) / h;
                let dr = (t1.rotation * t0.rotation.inverse()).scaled_axis() / h;
                for r in 0..3 {
                    assert!((jac[6 * c + r] - dp[r]).abs() < 1e-5, "{link} col {c}");
                    assert!((jac[6 * c + 3 + r] - dr[r]).abs() < 1e-5, "{link} col {c}");
                }
            }
        }
    }
}
