//! Trajectory optimisation, KOMO-style: T steps of the chain's variables after a fixed start,
//! a sum of squares of k = 2 finite differences (accelerations, with the robot at rest at both
//! ends), an end-effector position task at the last step (equality), joint and velocity limits
//! and collision margins at every step (inequalities).
//!
//! Solved by an augmented Lagrangian whose inner problems are Gauss–Newton steps with
//! Levenberg damping. Every residual involves at most three consecutive steps, so the normal
//! equations are banded (bandwidth 2n for n variables per step) and are factorised by a banded
//! Cholesky in O(T n³). Collision gradients come from the contact normal and the Jacobian of the
//! robot's closest point, on each link's own chain.

use nalgebra::{Point3, Vector3};

use super::collision::{Body, Contact, Other, Placement};
use super::kin::{Chain, ChainScratch};
use crate::common::geometry::{Aabb, wrap_angle};
use crate::motion::robot::Robot;

#[derive(Debug, Clone)]
pub struct TrajOptions {
    pub steps: usize,
    /// Weight of the acceleration terms.
    pub w_acc: f64,
    /// Largest change of a variable per step (metres or radians).
    pub max_step: f64,
    /// Clearance from obstacles, metres.
    pub margin_m: f64,
    pub outer_iterations: usize,
    pub inner_iterations: usize,
    /// Constraint violation accepted as satisfied.
    pub tolerance: f64,
}

impl Default for TrajOptions {
    fn default() -> Self {
        Self {
            steps: 32,
            w_acc: 1.0,
            max_step: 0.25,
            margin_m: 0.02,
            outer_iterations: 8,
            inner_iterations: 12,
            tolerance: 1e-4,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// `steps` configurations (chain variables) after the start.
    pub x: Vec<Vec<f64>>,
    /// Largest violation of any constraint (task, limits, velocity, collision margin).
    pub violation: f64,
    /// Sum of squared accelerations.
    pub smoothness: f64,
    pub feasible: bool,
    pub iterations: usize,
}

/// Resamples a waypoint path (at least two configurations) to `steps` configurations after its
/// first, evenly by index: an initial guess for `TrajOptimizer::optimize`.
pub fn resample(path: &[Vec<f64>], steps: usize) -> Vec<Vec<f64>> {
    (1..=steps)
        .map(|k| {
            let u = k as f64 / steps as f64 * (path.len() - 1) as f64;
            let i = (u.floor() as usize).min(path.len() - 2);
            let f = u - i as f64;
            path[i]
                .iter()
                .zip(&path[i + 1])
                .map(|(a, b)| a + (b - a) * f)
                .collect()
        })
        .collect()
}

/// The constraint and cost model shared by every solve for one robot.
pub struct TrajOptimizer {
    robot: Robot,
    chain: Chain,
    scratch: ChainScratch,
    body: Body,
    placement: Placement,
    /// Per link with collision parts: its chain and buffers, for the closest points' Jacobians.
    link_chains: Vec<Option<LinkChain>>,
    q_full: Vec<f64>,
    jac: Vec<f64>,
    contacts: Vec<Contact>,
}

/// The augmented Lagrangian's multipliers: task equalities, then per step and variable the two
/// limit and two velocity inequalities, then one per step for the worst collision; and ρ.
struct Multipliers {
    mu: [f64; 3],
    lambda: Vec<f64>,
    col: Vec<f64>,
    rho: f64,
}

/// Buffers of one evaluation: residual rows and the contacts of a step.
struct Work {
    rows: Vec<Row>,
    coll: Vec<(f64, Vec<(usize, f64)>)>,
}

/// A link's own chain, which of its variables are the optimiser's (by index), and buffers.
#[derive(Clone)]
struct LinkChain {
    chain: Chain,
    map: Vec<Option<usize>>,
    scratch: ChainScratch,
    x: Vec<f64>,
}

/// A residual row: value and its nonzero Jacobian entries (global variable index, value).
struct Row {
    r: f64,
    cols: Vec<(usize, f64)>,
}

/// Symmetric banded matrix, lower band stored row by row.
struct Band {
    n: usize,
    b: usize,
    a: Vec<f64>,
}

impl Band {
    fn new(n: usize, b: usize) -> Band {
        Band {
            n,
            b,
            a: vec![0.0; n * (b + 1)],
        }
    }
    fn at(&mut self, i: usize, j: usize) -> &mut f64 {
        // i >= j, i - j <= b
        &mut self.a[i * (self.b + 1) + (self.b - (i - j))]
    }
    fn get(&self, i: usize, j: usize) -> f64 {
        self.a[i * (self.b + 1) + (self.b - (i - j))]
    }
    /// In-place Cholesky; false when not positive definite.
    fn cholesky(&mut self) -> bool {
        for i in 0..self.n {
            let j0 = i.saturating_sub(self.b);
            for j in j0..=i {
                let k0 = j0.max(j.saturating_sub(self.b));
                let mut sum = self.get(i, j);
                for k in k0..j {
                    sum -= self.get(i, k) * self.get(j, k);
                }
                if i == j {
                    if sum <= 0.0 || !sum.is_finite() {
                        return false;
                    }
                    *self.at(i, i) = sum.sqrt();
                } else {
                    *self.at(i, j) = sum / self.get(j, j);
                }
            }
        }
        true
    }
    fn solve(&self, rhs: &mut [f64]) {
        for i in 0..self.n {
            let j0 = i.saturating_sub(self.b);
            let s: f64 = rhs[i] - (j0..i).map(|j| self.get(i, j) * rhs[j]).sum::<f64>();
            rhs[i] = s / self.get(i, i);
        }
        for i in (0..self.n).rev() {
            let s: f64 = rhs[i]
                - (i + 1..(i + self.b + 1).min(self.n))
                    .map(|k| self.get(k, i) * rhs[k])
                    .sum::<f64>();
            rhs[i] = s / self.get(i, i);
        }
    }
}

impl TrajOptimizer {
    pub fn new(robot: &Robot) -> TrajOptimizer {
        let chain = Chain::new(robot, &robot.config.end_effector)
            .unwrap_or_else(|| panic!("the robot has no link {}", robot.config.end_effector));
        let body = Body::new(robot);
        let mut link_chains: Vec<Option<LinkChain>> = vec![None; robot.links.len()];
        for part in 0..body.parts() {
            let l = body.link_index_of(part);
            if link_chains[l].is_none()
                && let Some(c) = Chain::new(robot, &robot.links[l])
            {
                let map = c
                    .vars
                    .iter()
                    .map(|a| chain.vars.iter().position(|b| b == a))
                    .collect();
                link_chains[l] = Some(LinkChain {
                    scratch: c.scratch(),
                    x: vec![0.0; c.dof()],
                    chain: c,
                    map,
                });
            }
        }
        TrajOptimizer {
            scratch: chain.scratch(),
            jac: vec![0.0; 6 * 32],
            placement: body.placement(),
            q_full: robot.nominal(),
            robot: robot.clone(),
            link_chains,
            body,
            chain,
            contacts: Vec::new(),
        }
    }

    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    fn diff(&self, v: usize, a: f64, b: f64) -> f64 {
        if self.chain.wraps[v] {
            wrap_angle(a - b)
        } else {
            a - b
        }
    }

    /// Rows of the smoothness terms: accelerations s_{k+1} − 2 s_k + s_{k−1} over the steps
    /// s_0 = start, s_1 … s_T = x, with the robot at rest before the start (s_{−1} = s_0) and
    /// after the end (the last velocity is zero).
    fn smoothness_rows(
        &self,
        start: &[f64],
        x: &[f64],
        t_steps: usize,
        w: f64,
        rows: &mut Vec<Row>,
    ) {
        let n = self.chain.dof();
        let s = w.sqrt();
        // Index into x of step s_k (k ≥ 1), None for the start (k ≤ 0).
        let idx = |k: isize| (k >= 1).then(|| (k - 1) as usize);
        let val = |i: Option<usize>, v: usize| i.map_or(start[v], |i| x[i * n + v]);
        for k in 0..t_steps as isize {
            let (next, cur, prev) = (idx(k + 1), idx(k), idx(k - 1));
            for v in 0..n {
                let a = self.diff(v, val(next, v), val(cur, v))
                    - self.diff(v, val(cur, v), val(prev, v));
                let mut cols = Vec::with_capacity(3);
                for (i, c) in [(next, s), (cur, -2.0 * s), (prev, s)] {
                    if let Some(i) = i {
                        match cols
                            .iter_mut()
                            .find(|(j, _): &&mut (usize, f64)| *j == i * n + v)
                        {
                            Some(e) => e.1 += c,
                            None => cols.push((i * n + v, c)),
                        }
                    }
                }
                rows.push(Row { r: s * a, cols });
            }
        }
        let last = t_steps - 1;
        let prev = last.checked_sub(1);
        for v in 0..n {
            let d = self.diff(v, x[last * n + v], val(prev, v));
            let mut cols = vec![(last * n + v, s)];
            if let Some(p) = prev {
                cols.push((p * n + v, -s));
            }
            rows.push(Row { r: s * d, cols });
        }
    }

    /// Signed distances closer than `within` at one step, with their gradients (optimiser
    /// variables of that step).
    fn collision_terms(
        &mut self,
        xt: &[f64],
        obstacles: &[Aabb],
        within: f64,
        out: &mut Vec<(f64, Vec<(usize, f64)>)>,
    ) {
        out.clear();
        self.chain.set_vars(xt, &mut self.q_full);
        self.body
            .place(&self.robot, &self.q_full, &mut self.placement);
        let mut contacts = std::mem::take(&mut self.contacts);
        self.body
            .contacts(&self.placement, obstacles, within, &mut contacts);
        for c in &contacts {
            let mut grad = vec![0.0; self.chain.dof()];
            let on_part = c.point + c.normal * c.distance;
            self.point_gradient(
                self.body.link_index_of(c.part),
                &on_part,
                &c.normal,
                1.0,
                &mut grad,
            );
            if let Other::Part(j) = c.other {
                self.point_gradient(
                    self.body.link_index_of(j),
                    &c.point,
                    &c.normal,
                    -1.0,
                    &mut grad,
                );
            }
            out.push((
                c.distance,
                grad.into_iter()
                    .enumerate()
                    .filter(|(_, g)| *g != 0.0)
                    .collect(),
            ));
        }
        self.contacts = contacts;
    }

    /// Adds sign × nᵀ J_p to `grad`, for the point p attached to `link`.
    fn point_gradient(
        &mut self,
        link: usize,
        p: &Vector3<f64>,
        n: &Vector3<f64>,
        sign: f64,
        grad: &mut [f64],
    ) {
        let Some(lc) = &mut self.link_chains[link] else {
            return;
        };
        lc.chain.vars_of(&self.q_full, &mut lc.x);
        if self.jac.len() < 6 * lc.chain.dof() {
            self.jac.resize(6 * lc.chain.dof(), 0.0);
        }
        let tip = lc.chain.fk_jacobian(&lc.x, &mut lc.scratch, &mut self.jac);
        let r = p - tip.translation.vector;
        for (c, m) in lc.map.iter().enumerate() {
            let Some(v) = m else { continue };
            let col = &self.jac[6 * c..6 * c + 6];
            let lin = Vector3::new(col[0], col[1], col[2]);
            let ang = Vector3::new(col[3], col[4], col[5]);
            let vel = lin + ang.cross(&r);
            grad[*v] += sign * n.dot(&vel);
        }
    }

    /// Optimises a trajectory from `start` to the end-effector position `goal`, starting from
    /// `init` (one configuration per step; for example a reachability-graph path resampled).
    pub fn optimize(
        &mut self,
        start: &[f64],
        goal: &Vector3<f64>,
        init: &[Vec<f64>],
        obstacles: &[Aabb],
        options: &TrajOptions,
    ) -> Trajectory {
        let n = self.chain.dof();
        let t_steps = options.steps.max(1);
        let mut x: Vec<f64> = (0..t_steps)
            .flat_map(|t| {
                let k = (t * init.len().saturating_sub(1)) / t_steps.saturating_sub(1).max(1);
                init.get(k.min(init.len().saturating_sub(1)))
                    .cloned()
                    .unwrap_or_else(|| start.to_vec())
            })
            .collect();
        // Multipliers: task (3), then per step: limits (2n), velocity (2n); collision terms are
        // re-identified every evaluation, so they use the penalty with a per-step multiplier on
        // the worst contact.
        let mut m = Multipliers {
            mu: [0.0; 3],
            lambda: vec![0.0; t_steps * 4 * n],
            col: vec![0.0; t_steps],
            rho: 10.0,
        };
        let mut iterations = 0;
        let mut work = Work {
            rows: Vec::new(),
            coll: Vec::new(),
        };
        let within = options.margin_m + 0.05;
        let merit_of = |opt: &mut TrajOptimizer, x: &[f64], m: &Multipliers, w: &mut Work| -> f64 {
            let (rho, mu, lambda, lambda_col) = (m.rho, &m.mu, &m.lambda, &m.col);
            let (rows, coll) = (&mut w.rows, &mut w.coll);
            rows.clear();
            opt.smoothness_rows(start, x, t_steps, options.w_acc, rows);
            let sr = rho.sqrt();
            // Task: h = fk(x_T) − goal.
            let last = &x[(t_steps - 1) * n..];
            let mut jac = vec![0.0; 6 * n];
            let tip = opt.chain.fk_jacobian(last, &mut opt.scratch, &mut jac);
            let h = tip.translation.vector - goal;
            for d in 0..3 {
                let cols = (0..n)
                    .map(|v| ((t_steps - 1) * n + v, sr * jac[6 * v + d]))
                    .filter(|(_, g)| *g != 0.0)
                    .collect();
                rows.push(Row {
                    r: sr * (h[d] + mu[d] / rho),
                    cols,
                });
            }
            for t in 0..t_steps {
                let xt = &x[t * n..(t + 1) * n];
                for v in 0..n {
                    let base = (t * 4 * n) + 4 * v;
                    // Limits (not for angles that wrap).
                    if !opt.chain.wraps[v] {
                        let (lo, hi) = opt.chain.limits[v];
                        for (k, (g, sign)) in [(xt[v] - hi, 1.0), (lo - xt[v], -1.0)]
                            .into_iter()
                            .enumerate()
                        {
                            let a = g + lambda[base + k] / rho;
                            if a > 0.0 {
                                rows.push(Row {
                                    r: sr * a,
                                    cols: vec![(t * n + v, sr * sign)],
                                });
                            }
                        }
                    }
                    // Velocity.
                    let prev = if t == 0 { start[v] } else { x[(t - 1) * n + v] };
                    let dv = opt.diff(v, xt[v], prev);
                    for (k, (g, sign)) in
                        [(dv - options.max_step, 1.0), (-dv - options.max_step, -1.0)]
                            .into_iter()
                            .enumerate()
                    {
                        let a = g + lambda[base + 2 + k] / rho;
                        if a > 0.0 {
                            let mut cols = vec![(t * n + v, sr * sign)];
                            if t > 0 {
                                cols.push(((t - 1) * n + v, -sr * sign));
                            }
                            rows.push(Row { r: sr * a, cols });
                        }
                    }
                }
                // Collision: g = margin − d ≤ 0 for each near contact.
                let xt = xt.to_vec();
                opt.collision_terms(&xt, obstacles, within, coll);
                for (d, grad) in coll.iter() {
                    let a = options.margin_m - d + lambda_col[t] / rho;
                    if a > 0.0 {
                        rows.push(Row {
                            r: sr * a,
                            cols: grad.iter().map(|(v, g)| (t * n + v, -sr * g)).collect(),
                        });
                    }
                }
            }
            rows.iter().map(|r| r.r * r.r).sum::<f64>()
        };
        let total = t_steps * n;
        let mut band = Band::new(total, 2 * n);
        let mut grad = vec![0.0; total];
        for _outer in 0..options.outer_iterations {
            let mut damping = 1e-3;
            let mut merit = merit_of(self, &x, &m, &mut work);
            for _inner in 0..options.inner_iterations {
                iterations += 1;
                band.a.iter_mut().for_each(|v| *v = 0.0);
                grad.iter_mut().for_each(|v| *v = 0.0);
                for row in &work.rows {
                    for &(i, gi) in &row.cols {
                        grad[i] += gi * row.r;
                        for &(j, gj) in &row.cols {
                            if j <= i && i - j <= band.b {
                                *band.at(i, j) += gi * gj;
                            }
                        }
                    }
                }
                let mut accepted = false;
                for _try in 0..6 {
                    let mut h = Band {
                        n: band.n,
                        b: band.b,
                        a: band.a.clone(),
                    };
                    for i in 0..total {
                        *h.at(i, i) += damping;
                    }
                    if !h.cholesky() {
                        damping *= 10.0;
                        continue;
                    }
                    let mut step: Vec<f64> = grad.iter().map(|g| -g).collect();
                    h.solve(&mut step);
                    let trial: Vec<f64> = x
                        .iter()
                        .zip(&step)
                        .enumerate()
                        .map(|(i, (a, s))| {
                            let v = a + s;
                            if self.chain.wraps[i % n] {
                                wrap_angle(v)
                            } else {
                                v
                            }
                        })
                        .collect();
                    let trial_merit = merit_of(self, &trial, &m, &mut work);
                    if trial_merit < merit {
                        x = trial;
                        merit = trial_merit;
                        damping = (damping * 0.3).max(1e-6);
                        accepted = true;
                        break;
                    }
                    damping *= 10.0;
                }
                if !accepted {
                    // Restore the rows of the current point.
                    merit_of(self, &x, &m, &mut work);
                    break;
                }
            }
            // Multiplier updates and the violation.
            let violation = self.violation(start, &x, goal, obstacles, options);
            let last = &x[(t_steps - 1) * n..];
            let tip = self.chain.fk(last, &mut self.scratch).translation.vector;
            for d in 0..3 {
                m.mu[d] += m.rho * (tip[d] - goal[d]);
            }
            for t in 0..t_steps {
                for v in 0..n {
                    let base = (t * 4 * n) + 4 * v;
                    let xt = x[t * n + v];
                    let (lo, hi) = self.chain.limits[v];
                    let prev = if t == 0 { start[v] } else { x[(t - 1) * n + v] };
                    let dv = self.diff(v, xt, prev);
                    let gs = [
                        xt - hi,
                        lo - xt,
                        dv - options.max_step,
                        -dv - options.max_step,
                    ];
                    for (k, g) in gs.iter().enumerate() {
                        if k < 2 && self.chain.wraps[v] {
                            continue;
                        }
                        m.lambda[base + k] = (m.lambda[base + k] + m.rho * g).max(0.0);
                    }
                }
                let xt = x[t * n..(t + 1) * n].to_vec();
                self.collision_terms(&xt, obstacles, within, &mut work.coll);
                let worst = work
                    .coll
                    .iter()
                    .map(|(d, _)| options.margin_m - d)
                    .fold(f64::NEG_INFINITY, f64::max);
                if worst.is_finite() {
                    m.col[t] = (m.col[t] + m.rho * worst).max(0.0);
                } else {
                    m.col[t] = 0.0;
                }
            }
            if violation <= options.tolerance {
                break;
            }
            m.rho = (m.rho * 4.0).min(1e7);
        }
        let violation = self.violation(start, &x, goal, obstacles, options);
        let mut acc_rows = Vec::new();
        self.smoothness_rows(start, &x, t_steps, 1.0, &mut acc_rows);
        Trajectory {
            x: x.chunks(n).map(|c| c.to_vec()).collect(),
            smoothness: acc_rows.iter().map(|r| r.r * r.r).sum(),
            feasible: violation <= options.tolerance,
            violation,
            iterations,
        }
    }

    /// The largest violation of any constraint: task error, limits, velocity, and collision
    /// margin (checked at every step).
    pub fn violation(
        &mut self,
        start: &[f64],
        x: &[f64],
        goal: &Vector3<f64>,
        obstacles: &[Aabb],
        options: &TrajOptions,
    ) -> f64 {
        let n = self.chain.dof();
        let t_steps = x.len() / n;
        let last = &x[(t_steps - 1) * n..];
        let tip = self.chain.fk(last, &mut self.scratch).translation.vector;
        let mut worst = (tip - goal).abs().max();
        let mut contacts = std::mem::take(&mut self.contacts);
        for t in 0..t_steps {
            let xt = &x[t * n..(t + 1) * n];
            for v in 0..n {
                if !self.chain.wraps[v] {
                    let (lo, hi) = self.chain.limits[v];
                    worst = worst.max(xt[v] - hi).max(lo - xt[v]);
                }
                let prev = if t == 0 { start[v] } else { x[(t - 1) * n + v] };
                worst = worst.max(self.diff(v, xt[v], prev).abs() - options.max_step);
            }
            self.chain.set_vars(xt, &mut self.q_full);
            self.body
                .place(&self.robot, &self.q_full, &mut self.placement);
            self.body
                .contacts(&self.placement, obstacles, options.margin_m, &mut contacts);
            for c in &contacts {
                worst = worst.max(options.margin_m - c.distance);
            }
        }
        self.contacts = contacts;
        worst.max(0.0)
    }

    /// The world position of the tip for chain variables `x`.
    pub fn tip(&mut self, x: &[f64]) -> Point3<f64> {
        Point3::from(self.chain.fk(x, &mut self.scratch).translation.vector)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lerp(a: &[f64], b: &[f64], steps: usize) -> Vec<Vec<f64>> {
        (1..=steps)
            .map(|k| {
                let t = k as f64 / steps as f64;
                a.iter().zip(b).map(|(x, y)| x + (y - x) * t).collect()
            })
            .collect()
    }

    #[test]
    fn reaches_around_a_box_with_margins_at_every_step() {
        let robot = crate::testing::hsr();
        let mut opt = TrajOptimizer::new(&robot);
        let mut start = vec![0.0; opt.chain().dof()];
        opt.chain().vars_of(&robot.nominal(), &mut start);
        let goal = Vector3::new(1.6, 0.3, 0.8);
        // A goal configuration by IK, then a wall in the straight way.
        let mut solver = crate::motion::ik::IkSolver::new(opt.chain().clone());
        let sol = solver.solve(
            &crate::motion::ik::IkTarget::Position(goal),
            &start,
            &crate::motion::ik::IkOptions::default(),
            &mut |_| true,
        );
        assert!(sol.converged);
        let wall = Aabb {
            min: [0.6, -0.3, 0.0],
            max: [0.8, 0.25, 1.2],
        };
        let options = TrajOptions::default();
        let init = lerp(&start, &sol.x, options.steps);
        let traj = opt.optimize(&start, &goal, &init, &[wall], &options);
        assert!(
            traj.feasible,
            "violation {} after {} iterations",
            traj.violation, traj.iterations
        );
        assert!(traj.violation <= 1e-4);
        let flat: Vec<f64> = traj.x.concat();
        assert_eq!(
            opt.violation(&start, &flat, &goal, &[wall], &options),
            traj.violation
        );
        assert!((opt.tip(traj.x.last().unwrap()).coords - goal).norm() < 2e-4);
        // Deterministic.
        let again = opt.optimize(&start, &goal, &init, &[wall], &options);
        assert_eq!(again.x, traj.x);
    }
}
