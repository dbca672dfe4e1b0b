//! Trajectory optimisation against clarabel on a small convex instance: a point robot of three
//! prismatic joints (so the end-effector task is linear), accelerations squared, the tip at a goal
//! at the last step, joint limits and per-step velocity limits — a QP clarabel solves exactly.
//! Both must find the same trajectory.

use std::path::Path;

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, ZeroConeT};
use inteliplan::motion::robot::{Robot, RobotConfig};
use inteliplan::motion::traj::{TrajOptimizer, TrajOptions};
use nalgebra::Vector3;

const URDF: &str = r#"<robot name="point">
  <link name="world"/><link name="lx"/><link name="ly"/><link name="lz"/><link name="tip"/>
  <joint name="x" type="prismatic"><parent link="world"/><child link="lx"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="y" type="prismatic"><parent link="lx"/><child link="ly"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="z" type="prismatic"><parent link="ly"/><child link="lz"/><axis xyz="0 0 1"/><limit lower="0" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="t" type="fixed"><origin xyz="0.1 0 0.2"/><parent link="lz"/><child link="tip"/></joint>
</robot>"#;

const CONFIG: &str = r#"name = "point"
urdf = "point.urdf"
base_joints = ["x", "y", "z"]
arm_joints = []
end_effector = "tip"
camera = "tip"
base_radius_m = 0.1
[camera_model]
pan_joint = "z"
horizontal_fov_deg = 60.0
vertical_fov_deg = 45.0
range_m = 5.0
"#;

/// Dense rows → CSC (column-major), keeping entries above `drop`.
fn csc(rows: &[Vec<f64>], cols: usize, upper_only: bool) -> CscMatrix<f64> {
    let mut colptr = vec![0];
    let (mut rowval, mut nzval) = (Vec::new(), Vec::new());
    for c in 0..cols {
        for (r, row) in rows.iter().enumerate() {
            if upper_only && r > c {
                continue;
            }
            if row[c] != 0.0 {
                rowval.push(r);
                nzval.push(row[c]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows.len(), cols, colptr, rowval, nzval)
}

#[test]
fn matches_clarabel_on_a_convex_instance() {
    let config: RobotConfig = toml::from_str(CONFIG).unwrap();
    let robot = Robot::from_parts(config, URDF, Path::new("."), Path::new("point.urdf")).unwrap();
    let mut opt = TrajOptimizer::new(&robot);
    let (n, steps) = (3usize, 10usize);
    let options = TrajOptions {
        steps,
        max_step: 0.3,
        tolerance: 1e-6,
        outer_iterations: 30,
        inner_iterations: 30,
        ..TrajOptions::default()
    };
    let start = vec![-0.9, 0.2, 0.0];
    let offset = [0.1, 0.0, 0.2];
    // 1.7 m along x in 10 steps of at most 0.3: the velocity limits bind in the middle.
    let goal = Vector3::new(0.8 + offset[0], -0.3 + offset[1], 0.4 + offset[2]);
    let init = vec![start.clone(); steps];
    let ours = opt.optimize(&start, &goal, &init, &[], &options);
    assert!(ours.feasible, "violation {}", ours.violation);

    // The same problem written out for clarabel: variables x_1 … x_T (T·n).
    let m = steps * n;
    let idx = |t: usize, v: usize| (t - 1) * n + v;
    // Acceleration rows: s_{k+1} − 2 s_k + s_{k−1}, s_{−1} = s_0 = start, plus the last velocity.
    let mut rows: Vec<(Vec<f64>, f64)> = Vec::new();
    for k in 0..steps as isize {
        for v in 0..n {
            let mut a = vec![0.0; m];
            let mut c = 0.0;
            for (s, w) in [(k + 1, 1.0), (k, -2.0), (k - 1, 1.0)] {
                if s >= 1 {
                    a[idx(s as usize, v)] += w;
                } else {
                    c -= w * start[v];
                }
            }
            rows.push((a, c));
        }
    }
    for v in 0..n {
        let mut a = vec![0.0; m];
        a[idx(steps, v)] = 1.0;
        a[idx(steps - 1, v)] = -1.0;
        rows.push((a, 0.0));
    }
    // ‖A x − c‖² = ½ xᵀ (2AᵀA) x − 2 cᵀA x + const.
    let mut p = vec![vec![0.0; m]; m];
    let mut q = vec![0.0; m];
    for (a, c) in &rows {
        for i in 0..m {
            q[i] -= 2.0 * c * a[i];
            for j in 0..m {
                p[i][j] += 2.0 * a[i] * a[j];
            }
        }
    }
    // Constraints: tip at the goal (equalities), then limits and velocities (A x ≤ b).
    let mut a_rows: Vec<Vec<f64>> = Vec::new();
    let mut b = Vec::new();
    for v in 0..n {
        let mut r = vec![0.0; m];
        r[idx(steps, v)] = 1.0;
        a_rows.push(r);
        b.push(goal[v] - offset[v]);
    }
    let limits = [(-1.0, 1.0), (-1.0, 1.0), (0.0, 0.5)];
    for t in 1..=steps {
        for v in 0..n {
            for (sign, bound) in [(1.0, limits[v].1), (-1.0, -limits[v].0)] {
                let mut r = vec![0.0; m];
                r[idx(t, v)] = sign;
                a_rows.push(r);
                b.push(bound);
            }
            for sign in [1.0, -1.0] {
                let mut r = vec![0.0; m];
                r[idx(t, v)] = sign;
                let mut rhs = options.max_step;
                if t > 1 {
                    r[idx(t - 1, v)] = -sign;
                } else {
                    rhs += sign * start[v];
                }
                a_rows.push(r);
                b.push(rhs);
            }
        }
    }
    let cones = [ZeroConeT(n), NonnegativeConeT(a_rows.len() - n)];
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(
        &csc(&p, m, true),
        &q,
        &csc(&a_rows, m, false),
        &b,
        &cones,
        settings,
    )
    .unwrap();
    solver.solve();
    let theirs = &solver.solution.x;
    let ours_flat: Vec<f64> = ours.x.concat();
    let worst = ours_flat
        .iter()
        .zip(theirs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let cost = |x: &[f64]| -> f64 {
        rows.iter()
            .map(|(a, c)| (a.iter().zip(x).map(|(ai, xi)| ai * xi).sum::<f64>() - c).powi(2))
            .sum()
    };
    println!(
        "ours: cost {:.6}, clarabel: cost {:.6}, largest difference {worst:.2e}",
        cost(&ours_flat),
        cost(theirs)
    );
    assert!(worst < 1e-3, "trajectories differ by {worst}");
    assert!((cost(&ours_flat) - cost(theirs)).abs() < 1e-4 * cost(theirs).max(1.0));
    assert!((ours.smoothness - cost(&ours_flat)).abs() < 1e-9);
}
