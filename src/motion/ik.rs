//! Whole-body inverse kinematics on a `Chain`: damped least squares (Levenberg–Marquardt) with
//! joint-limit clamping, wrapping of continuous joints (base yaw), a bounded step that frees the
//! joints pinned at a limit, random restarts, an optional pull towards a nominal pose (in the
//! Jacobian's null space) and an optional acceptance test (e.g. collision-free).
//!
//! 6-D targets (position and orientation) or position only. Deterministic per seed. The inner loop
//! allocates nothing: the solver owns its buffers.

use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Matrix3, Matrix6, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::kin::{Chain, ChainScratch};
use crate::common::geometry::wrap_angle;

/// What the tip must reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum IkTarget {
    Pose(Isometry3<f64>),
    Position(Vector3<f64>),
}

#[derive(Debug, Clone)]
pub struct IkOptions {
    /// Converged when the error norm (metres and radians together) is below this.
    pub tolerance: f64,
    /// A time limit (restarts included), for benchmarks whose protocol is timed (TRAC-IK's 5 ms).
    /// `None` everywhere a result is used: the work is bounded by `max_tries` and
    /// `iterations_per_try`, so the answer does not depend on how busy the machine is.
    pub budget: Option<Duration>,
    /// Iterations of one attempt before a restart.
    pub iterations_per_try: usize,
    /// At most this many attempts (the first from the seed, then random ones).
    pub max_tries: usize,
    /// Pull towards this pose (chain variables) with this weight, in the null space of the task.
    pub nominal: Option<(Vec<f64>, f64)>,
    /// Keep the first this many variables where they start (the base, to solve the arm alone).
    pub fixed_prefix: usize,
    pub seed: u64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            tolerance: 1e-5,
            budget: None,
            iterations_per_try: 60,
            max_tries: 1000,
            nominal: None,
            fixed_prefix: 0,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct IkSolution {
    /// Chain variables.
    pub x: Vec<f64>,
    pub error: f64,
    pub converged: bool,
    pub iterations: usize,
    pub tries: usize,
}

/// A solver for one chain, reusable across targets.
pub struct IkSolver {
    pub chain: Chain,
    scratch: ChainScratch,
    jac: Vec<f64>,
    x: Vec<f64>,
    trial: Vec<f64>,
    step: Vec<f64>,
    free: Vec<bool>,
    rng: Pcg64Mcg,
}

/// Error of `tip` against the target: position then rotation (world frame, axis × angle).
fn error(target: &IkTarget, tip: &Isometry3<f64>) -> Vector6<f64> {
    match target {
        IkTarget::Pose(t) => {
            let dp = t.translation.vector - tip.translation.vector;
            let dr = (t.rotation * tip.rotation.inverse()).scaled_axis();
            Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
        }
        IkTarget::Position(p) => {
            let dp = p - tip.translation.vector;
            Vector6::new(dp.x, dp.y, dp.z, 0.0, 0.0, 0.0)
        }
    }
}

impl IkSolver {
    pub fn new(chain: Chain) -> IkSolver {
        let n = chain.dof();
        IkSolver {
            scratch: chain.scratch(),
            jac: vec![0.0; 6 * n],
            x: vec![0.0; n],
            trial: vec![0.0; n],
            step: vec![0.0; n],
            free: vec![true; n],
            rng: Pcg64Mcg::seed_from_u64(0),
            chain,
        }
    }

    /// Keeps `x` inside the limits, wrapping angles that turn all the way round.
    fn project(chain: &Chain, x: &mut [f64]) {
        for ((v, &(lo, hi)), &wraps) in x.iter_mut().zip(&chain.limits).zip(&chain.wraps) {
            *v = if wraps {
                wrap_angle(*v)
            } else {
                v.clamp(lo, hi)
            };
        }
    }

    fn random_start(&mut self, fixed: usize) {
        for (i, v) in self.x.iter_mut().enumerate().skip(fixed) {
            let (lo, hi) = self.chain.limits[i];
            *v = self.rng.random_range(lo..=hi);
        }
    }

    /// The damped least-squares step for error `e` over the free joints: `J⁺ e` with
    /// `J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹`, plus the nominal pull projected into the task's null space.
    fn dls_step(
        &mut self,
        e: &Vector6<f64>,
        rows: usize,
        lambda: f64,
        nominal: Option<&(Vec<f64>, f64)>,
    ) {
        let n = self.chain.dof();
        let jac = &self.jac;
        let free = &self.free;
        let col = |c: usize| &jac[6 * c..6 * c + 6];
        let mut a = Matrix6::<f64>::zeros();
        for c in (0..n).filter(|&c| free[c]) {
            let j = col(c);
            for r in 0..rows {
                for s in r..rows {
                    a[(r, s)] += j[r] * j[s];
                }
            }
        }
        for r in 0..rows {
            a[(r, r)] += lambda * lambda;
            for s in 0..r {
                a[(r, s)] = a[(s, r)];
            }
        }
        // Solve A y = v in the first `rows` rows (3 for position targets).
        let solve = |v: &Vector6<f64>| -> Vector6<f64> {
            if rows == 3 {
                let a3: Matrix3<f64> = a.fixed_view::<3, 3>(0, 0).into_owned();
                let y = a3
                    .cholesky()
                    .map(|c| c.solve(&v.fixed_rows::<3>(0).into_owned()))
                    .unwrap_or_else(Vector3::zeros);
                Vector6::new(y.x, y.y, y.z, 0.0, 0.0, 0.0)
            } else {
                a.cholesky()
                    .map(|c| c.solve(v))
                    .unwrap_or_else(Vector6::zeros)
            }
        };
        let y = solve(e);
        for (c, (step, &f)) in self.step.iter_mut().zip(free).enumerate() {
            *step = if f {
                col(c).iter().zip(y.iter()).map(|(j, y)| j * y).sum()
            } else {
                0.0
            };
        }
        if let Some((x_nom, w)) = nominal {
            // z = w (x_nom − x); add (I − J⁺J) z.
            let mut jz = Vector6::zeros();
            let mut z = [0.0f64; 32];
            for c in (0..n).filter(|&c| free[c]) {
                let mut d = x_nom[c] - self.x[c];
                if self.chain.wraps[c] {
                    d = wrap_angle(d);
                }
                z[c] = w * d;
                for r in 0..rows {
                    jz[r] += col(c)[r] * z[c];
                }
            }
            let yz = solve(&jz);
            for c in (0..n).filter(|&c| free[c]) {
                let back: f64 = col(c).iter().zip(yz.iter()).map(|(j, y)| j * y).sum();
                self.step[c] += z[c] - back;
            }
        }
    }

    /// Solves for `target` starting from `start` (chain variables). `accept` may refuse a
    /// converged solution (for example one in collision); the search then restarts.
    pub fn solve(
        &mut self,
        target: &IkTarget,
        start: &[f64],
        options: &IkOptions,
        accept: &mut dyn FnMut(&[f64]) -> bool,
    ) -> IkSolution {
        let started = Instant::now();
        let n = self.chain.dof();
        assert!(n <= 32, "chains of more than 32 joints are not supported");
        self.rng = Pcg64Mcg::seed_from_u64(options.seed);
        let rows = match target {
            IkTarget::Pose(_) => 6,
            IkTarget::Position(_) => 3,
        };
        let mut best = IkSolution {
            x: start.to_vec(),
            error: f64::INFINITY,
            converged: false,
            iterations: 0,
            tries: 0,
        };
        let mut iterations = 0;
        for attempt in 0..options.max_tries.max(1) {
            if attempt == 0 {
                self.x.copy_from_slice(start);
                Self::project(&self.chain, &mut self.x);
            } else {
                if options.budget.is_some_and(|b| started.elapsed() > b) {
                    break;
                }
                self.random_start(options.fixed_prefix);
            }
            best.tries = attempt + 1;
            let tip = self
                .chain
                .fk_jacobian(&self.x, &mut self.scratch, &mut self.jac);
            let mut e = error(target, &tip);
            let mut err = e.norm();
            let mut lambda = 1e-2;
            for _ in 0..options.iterations_per_try {
                if err < options.tolerance {
                    break;
                }
                iterations += 1;
                for (c, f) in self.free.iter_mut().enumerate() {
                    *f = c >= options.fixed_prefix;
                }
                // Up to two passes: joints the step would push past a limit they sit on are
                // frozen and the step solved again without them.
                for _ in 0..2 {
                    self.dls_step(&e, rows, lambda, options.nominal.as_ref());
                    let mut pinned = false;
                    for c in 0..n {
                        let (lo, hi) = self.chain.limits[c];
                        if self.free[c]
                            && !self.chain.wraps[c]
                            && ((self.x[c] <= lo && self.step[c] < 0.0)
                                || (self.x[c] >= hi && self.step[c] > 0.0))
                        {
                            self.free[c] = false;
                            pinned = true;
                        }
                    }
                    if !pinned {
                        break;
                    }
                }
                for c in 0..n {
                    self.trial[c] = self.x[c] + self.step[c];
                }
                Self::project(&self.chain, &mut self.trial);
                let tip = self.chain.fk(&self.trial, &mut self.scratch);
                let e_trial = error(target, &tip);
                let err_trial = e_trial.norm();
                if err_trial < err {
                    std::mem::swap(&mut self.x, &mut self.trial);
                    self.chain
                        .fk_jacobian(&self.x, &mut self.scratch, &mut self.jac);
                    e = e_trial;
                    err = err_trial;
                    lambda = (lambda * 0.3).max(1e-6);
                } else {
                    lambda *= 8.0;
                    if lambda > 1e3 {
                        break;
                    }
                }
            }
            let converged = err < options.tolerance;
            if converged && accept(&self.x) {
                best.x.copy_from_slice(&self.x);
                best.error = err;
                best.converged = true;
                break;
            }
            if !converged && err < best.error {
                best.x.copy_from_slice(&self.x);
                best.error = err;
            }
        }
        best.iterations = iterations;
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    fn hsr() -> crate::motion::robot::Robot {
        crate::testing::hsr()
    }

    fn random_x(chain: &Chain, rng: &mut Pcg64Mcg) -> Vec<f64> {
        chain
            .limits
            .iter()
            .map(|&(lo, hi)| {
                let (lo, hi) = (lo.max(-3.0), hi.min(3.0));
                rng.random_range(lo..=hi)
            })
            .collect()
    }

    #[test]
    fn solves_pose_and_position_targets() {
        let r = hsr();
        let chain = Chain::new(&r, "hand_palm_link").unwrap();
        let mut s = chain.scratch();
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let mid: Vec<f64> = chain
            .limits
            .iter()
            .map(|&(lo, hi)| (lo + hi) / 2.0)
            .collect();
        let mut solver = IkSolver::new(chain.clone());
        let options = IkOptions {
            budget: Some(Duration::from_secs(1)),
            ..IkOptions::default()
        };
        for k in 0..100 {
            let x = random_x(&chain, &mut rng);
            let goal = chain.fk(&x, &mut s);
            let target = if k % 2 == 0 {
                IkTarget::Pose(goal)
            } else {
                IkTarget::Position(goal.translation.vector)
            };
            let sol = solver.solve(&target, &mid, &options, &mut |_| true);
            assert!(sol.converged, "{k}: {sol:?}");
            let got = chain.fk(&sol.x, &mut s);
            assert!((got.translation.vector - goal.translation.vector).norm() < 1e-5);
            if k % 2 == 0 {
                assert!(got.rotation.angle_to(&goal.rotation) < 1e-5);
            }
            for (v, &(lo, hi)) in sol.x.iter().zip(&chain.limits) {
                assert!(*v >= lo - 1e-12 && *v <= hi + 1e-12);
            }
        }
    }

    #[test]
    fn unreachable_targets_fail_within_budget_and_accept_can_refuse() {
        let r = hsr();
        let chain = Chain::new(&r, "hand_palm_link").unwrap();
        let mut solver = IkSolver::new(chain.clone());
        let start = vec![0.0; chain.dof()];
        let options = IkOptions {
            budget: Some(Duration::from_millis(2)),
            ..IkOptions::default()
        };
        // 3 m up: no lift reaches it.
        let sol = solver.solve(
            &IkTarget::Position(Vector3::new(0.5, 0.0, 3.0)),
            &start,
            &options,
            &mut |_| true,
        );
        assert!(!sol.converged && sol.error > 1.0);
        // A refusing acceptance test makes every converged solution count as a failure.
        let mut asked = 0;
        let sol = solver.solve(
            &IkTarget::Position(Vector3::new(0.5, 0.0, 0.8)),
            &start,
            &IkOptions {
                max_tries: 3,
                ..options.clone()
            },
            &mut |_| {
                asked += 1;
                false
            },
        );
        assert!(
            !sol.converged && asked == 3 && sol.tries == 3,
            "{asked} {sol:?}"
        );
        // Same seed, same answer.
        let t = IkTarget::Position(Vector3::new(1.0, 0.4, 0.6));
        let a = solver.solve(&t, &start, &options, &mut |_| true);
        let b = solver.solve(&t, &start, &options, &mut |_| true);
        assert_eq!(a.x, b.x);
    }

    #[test]
    fn the_nominal_pull_keeps_the_solution_near_the_nominal_pose() {
        let r = hsr();
        let chain = Chain::new(&r, "hand_palm_link").unwrap();
        let mut solver = IkSolver::new(chain.clone());
        let mut nominal = vec![0.0; chain.dof()];
        chain.vars_of(&r.nominal(), &mut nominal);
        let t = IkTarget::Position(Vector3::new(0.9, 0.2, 0.75));
        let plain = solver.solve(&t, &nominal, &IkOptions::default(), &mut |_| true);
        let pulled = solver.solve(
            &t,
            &nominal,
            &IkOptions {
                nominal: Some((nominal.clone(), 0.5)),
                iterations_per_try: 200,
                ..IkOptions::default()
            },
            &mut |_| true,
        );
        assert!(plain.converged && pulled.converged);
        let dist = |x: &[f64]| -> f64 {
            x.iter()
                .zip(&nominal)
                .skip(3)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
        };
        assert!(
            dist(&pulled.x) <= dist(&plain.x) + 1e-9,
            "{} {}",
            dist(&pulled.x),
            dist(&plain.x)
        );
    }
}
