//! Reach envelope: the honest stand-in for the reachability graph (issue 4) behind the same
//! feasibility question "can the gripper get to this point from where the base can stand?".
//!
//! The envelope is computed from the robot's own forward kinematics: the arm joints are sampled
//! over their limits with the base fixed, and for every height band we keep the farthest horizontal
//! distance at which the palm can hold a graspable orientation (approach within 35° of horizontal,
//! or pointing down). Pure and deterministic; knows nothing of scenes.

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use crate::motion::robot::Robot;

/// Arm configurations sampled.
const SAMPLES: usize = 60_000;
/// Height bands of the envelope.
const BAND_M: f64 = 0.02;
/// Approach directions within this angle of horizontal count as side grasps.
const SIDE_GRASP_MAX_TILT_RAD: f64 = 35.0 * std::f64::consts::PI / 180.0;
/// Approach directions within this angle of straight down count as top grasps.
const TOP_GRASP_MAX_TILT_RAD: f64 = 30.0 * std::f64::consts::PI / 180.0;

/// The reach of the arm as a function of grasp height, with the base at the origin.
#[derive(Debug, Clone)]
pub struct ReachEnvelope {
    pub min_z_m: f64,
    /// Farthest horizontal reach from the base centre, per band starting at `min_z_m`.
    pub max_dist_m: Vec<f64>,
}

/// Why a point is out of reach.
#[derive(Debug, Clone, PartialEq)]
pub enum ReachLimit {
    TooHigh { z_m: f64, max_z_m: f64 },
    TooLow { z_m: f64, min_z_m: f64 },
    TooFar { dist_m: f64, max_dist_m: f64 },
}

impl std::fmt::Display for ReachLimit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TooHigh { z_m, max_z_m } => {
                write!(
                    f,
                    "it is {z_m:.2} m up and my highest grasp is {max_z_m:.2} m"
                )
            }
            Self::TooLow { z_m, min_z_m } => {
                write!(
                    f,
                    "it is {z_m:.2} m up and my lowest grasp is {min_z_m:.2} m"
                )
            }
            Self::TooFar { dist_m, max_dist_m } => write!(
                f,
                "it is {dist_m:.2} m from where I can stand and my arm reaches {max_dist_m:.2} m"
            ),
        }
    }
}

impl ReachEnvelope {
    /// Samples the arm joints named in `robot.toml` over their limits.
    pub fn from_robot(robot: &Robot) -> ReachEnvelope {
        let q0 = robot.nominal();
        let base = &robot.config.base_joints;
        let mut q = q0.clone();
        for name in base {
            if let Some(i) = robot.joint_index(name) {
                q[i] = 0.0;
            }
        }
        let arm: Vec<usize> = robot
            .config
            .arm_joints
            .iter()
            .filter_map(|n| robot.joint_index(n))
            .collect();
        // Prismatic joints and flex joints matter for reach; roll joints are kept at their nominal
        // value (rolling does not change the reachable distance of a planar arm). The joints are
        // sampled (seeded), a fifth of the time at a limit so the extremes are in; a grid would
        // grow exponentially with the PR2's arm.
        let swept: Vec<usize> = arm
            .iter()
            .copied()
            .filter(|&i| !robot.active_names[i].contains("roll"))
            .collect();
        let ee = robot.link_index(&robot.config.end_effector).unwrap_or(0);
        let mut samples: Vec<(f64, f64)> = Vec::new();
        let mut rng = Pcg64Mcg::seed_from_u64(0x5eed);
        let mut poses = robot.forward_kinematics(&q);
        for _ in 0..SAMPLES {
            for &joint in &swept {
                let (lo, hi) = robot.active_limits[joint];
                let u: f64 = rng.random();
                q[joint] = if u < 0.1 {
                    lo
                } else if u < 0.2 {
                    hi
                } else {
                    rng.random_range(lo..=hi)
                };
            }
            robot.forward_kinematics_into(&q, &mut poses);
            let pose = poses[ee];
            let p = pose.translation.vector;
            let approach = pose.rotation * nalgebra::Vector3::z();
            let tilt = approach.z.asin(); // + up, - down
            let horizontal_out = approach.x * p.x + approach.y * p.y >= 0.0;
            let side = tilt.abs() <= SIDE_GRASP_MAX_TILT_RAD && horizontal_out;
            let top = -tilt >= std::f64::consts::FRAC_PI_2 - TOP_GRASP_MAX_TILT_RAD;
            if side || top {
                samples.push((p.z, p.x.hypot(p.y)));
            }
        }
        Self::from_samples(&samples)
    }

    fn from_samples(samples: &[(f64, f64)]) -> ReachEnvelope {
        if samples.is_empty() {
            return ReachEnvelope {
                min_z_m: 0.0,
                max_dist_m: Vec::new(),
            };
        }
        let min_z = samples
            .iter()
            .map(|s| s.0)
            .fold(f64::INFINITY, f64::min)
            .max(0.0);
        let max_z = samples
            .iter()
            .map(|s| s.0)
            .fold(f64::NEG_INFINITY, f64::max);
        let bands = ((max_z - min_z) / BAND_M).floor() as usize + 1;
        let mut max_dist = vec![0.0f64; bands];
        for &(z, d) in samples {
            if z >= min_z {
                let b = (((z - min_z) / BAND_M).floor() as usize).min(bands - 1);
                max_dist[b] = max_dist[b].max(d);
            }
        }
        ReachEnvelope {
            min_z_m: min_z,
            max_dist_m: max_dist,
        }
    }

    pub fn max_z_m(&self) -> f64 {
        self.min_z_m + self.max_dist_m.len() as f64 * BAND_M
    }

    /// Can the gripper reach a point `z_m` up and `dist_m` away from the base centre?
    /// Returns the slack (how much farther it could reach) on success.
    pub fn check(&self, z_m: f64, dist_m: f64) -> Result<f64, ReachLimit> {
        if z_m < self.min_z_m {
            return Err(ReachLimit::TooLow {
                z_m,
                min_z_m: self.min_z_m,
            });
        }
        if z_m > self.max_z_m() {
            return Err(ReachLimit::TooHigh {
                z_m,
                max_z_m: self.max_z_m(),
            });
        }
        let b = (((z_m - self.min_z_m) / BAND_M).floor() as usize)
            .min(self.max_dist_m.len().saturating_sub(1));
        // Take the neighbouring bands too: the sweep is discrete.
        let lo = b.saturating_sub(1);
        let hi = (b + 1).min(self.max_dist_m.len() - 1);
        let reach = self.max_dist_m[lo..=hi].iter().copied().fold(0.0, f64::max);
        if dist_m > reach {
            return Err(ReachLimit::TooFar {
                dist_m,
                max_dist_m: reach,
            });
        }
        Ok(reach - dist_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn hsr_envelope_matches_its_published_reach() {
        let robot = Robot::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("robots/hsr")).unwrap();
        let env = ReachEnvelope::from_robot(&robot);
        // Toyota quotes grasping from the floor up to about 1.35 m; the side-grasp top of our
        // envelope must be in that region (flex axis at 0.34 + 0.69 lift, plus the flex link).
        assert!(env.min_z_m < 0.05, "min {}", env.min_z_m);
        assert!(
            env.max_z_m() > 1.3 && env.max_z_m() < 1.75,
            "max {}",
            env.max_z_m()
        );
        // Table height: the arm stretched forward reaches 0.141 + 0.345 + 0.1405 ahead of the base.
        assert!(env.check(0.75, 0.55).is_ok());
        assert!(matches!(
            env.check(0.75, 0.9),
            Err(ReachLimit::TooFar { .. })
        ));
        assert!(matches!(
            env.check(2.0, 0.3),
            Err(ReachLimit::TooHigh { .. })
        ));
    }
}
