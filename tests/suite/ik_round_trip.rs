//! IK round trip: the tip pose of a seeded random configuration is solved back from the
//! mid-limits seed, for both robots' chains, 6-D and position only; at least 99.9 % must converge
//! to 1e-5 within the joint limits. Counts only, no timing (the budget is generous on purpose).

use std::path::Path;
use std::time::Duration;

use inteliplan::motion::ik::{IkOptions, IkSolver, IkTarget};
use inteliplan::motion::kin::Chain;
use inteliplan::motion::robot::Robot;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

fn round_trip(robot: &str, base: Option<&str>, tip: &str, position_only: bool) {
    let r = Robot::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("robots")
            .join(robot),
    )
    .unwrap();
    let chain = Chain::between(&r, base, tip).unwrap();
    let mut scratch = chain.scratch();
    let mut solver = IkSolver::new(chain.clone());
    let mut rng = Pcg64Mcg::seed_from_u64(2024);
    let mid = chain.mid_limits();
    let samples = 2000;
    let mut solved = 0;
    for k in 0..samples {
        let x: Vec<f64> = chain
            .limits
            .iter()
            .map(|&(lo, hi)| rng.random_range(lo.max(-5.0)..=hi.min(5.0)))
            .collect();
        let goal = chain.fk(&x, &mut scratch);
        let target = if position_only {
            IkTarget::Position(goal.translation.vector)
        } else {
            IkTarget::Pose(goal)
        };
        let options = IkOptions {
            budget: Some(Duration::from_secs(2)),
            max_tries: 200,
            seed: k,
            ..IkOptions::default()
        };
        let sol = solver.solve(&target, &mid, &options, &mut |_| true);
        if !sol.converged {
            continue;
        }
        let got = chain.fk(&sol.x, &mut scratch);
        let dp = (got.translation.vector - goal.translation.vector).norm();
        let dr = if position_only {
            0.0
        } else {
            got.rotation.angle_to(&goal.rotation)
        };
        assert!(
            dp.hypot(dr) < 1e-5,
            "{robot} {k}: reported converged at {dp} m, {dr} rad"
        );
        for (v, &(lo, hi)) in sol.x.iter().zip(&chain.limits) {
            assert!(
                *v >= lo - 1e-12 && *v <= hi + 1e-12,
                "{robot} {k}: outside the limits"
            );
        }
        solved += 1;
    }
    let rate = solved as f64 / samples as f64;
    println!("{robot} {tip} position_only={position_only}: {solved}/{samples}");
    assert!(rate >= 0.999, "{robot} {tip}: {solved}/{samples}");
}

#[test]
fn hsr_whole_body() {
    round_trip("hsr", None, "hand_palm_link", false);
    round_trip("hsr", None, "hand_palm_link", true);
}

#[test]
fn pr2_right_arm() {
    round_trip("pr2", Some("torso_lift_link"), "r_wrist_roll_link", false);
    round_trip("pr2", Some("torso_lift_link"), "r_wrist_roll_link", true);
}

#[test]
fn pr2_whole_body() {
    round_trip("pr2", None, "r_gripper_tool_frame", false);
}
