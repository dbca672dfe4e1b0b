//! Property test of the reply grammar over random worlds and random step sequences: it accepts a
//! plan exactly when an independent oracle (the skills' preconditions and effects applied in
//! order, plus the no-op rules) says the plan is executable, and whatever it accepts parses and
//! validates. Seeded, so every run checks the same cases.

use std::path::Path;

use inteliplan::domain::feasibility::MotionPlanner;
use inteliplan::domain::plan::{self, Allowed, Language, MAX_STEPS, Reply, ReplyGrammar};
use inteliplan::domain::skills::{self, PlanState, ReachTable, Step};
use inteliplan::domain::world::{Location, World};
use inteliplan::motion::robot::Robot;

/// xorshift64*: a tiny deterministic generator, enough for picking cases.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn is_move(s: &Step) -> bool {
    matches!(s, Step::GoTo(_) | Step::GoBack)
}

/// The oracle: executable step by step from the world's state, and free of no-ops.
fn executable(steps: &[Step], world: &World, env: &ReachTable) -> bool {
    if steps.is_empty() || steps.len() > MAX_STEPS {
        return false;
    }
    let mut state = PlanState::new(world.symbolic(), world.robot.at.clone());
    for (i, step) in steps.iter().enumerate() {
        if i > 0 {
            let last = &steps[i - 1];
            let no_op = (is_move(last) && is_move(step))
                || matches!((last, step), (Step::Pick(a), Step::Place(b)) if a == b && !env.blocks(a))
                || matches!((last, step), (Step::Open(a), Step::Close(b)) | (Step::Close(a), Step::Open(b)) if a == b);
            if no_op {
                return false;
            }
        }
        if skills::check(step, &state, world, env).is_err() {
            return false;
        }
        skills::apply(step, &mut state, env);
    }
    true
}

/// The home with objects moved to random surfaces, the drawer maybe open, the robot somewhere.
fn random_world(base: &World, rng: &mut Rng) -> World {
    let mut w = base.clone();
    let sites = w.sites();
    w.robot.at = sites[rng.below(sites.len())].clone();
    if let Some(pose) = w.stand_pose(&w.robot.at) {
        w.robot.base = pose;
    }
    if rng.below(2) == 0 {
        let d = w.drawers[0].clone();
        let n = w
            .furniture_by_name(d.cabinet.as_str())
            .unwrap()
            .facing
            .normal();
        let inside: Vec<_> = w
            .objects
            .iter()
            .filter(|o| w.location_of(o) == Location::In(d.id.clone()))
            .map(|o| o.id.clone())
            .collect();
        for id in inside {
            let o = w.object_mut(&id).unwrap();
            o.position[0] += n[0] * d.travel_m;
            o.position[1] += n[1] * d.travel_m;
        }
        w.drawers[0].opening_m = d.travel_m;
    }
    for _ in 0..rng.below(5) {
        let oi = rng.below(w.objects.len());
        let f = w.furniture[rng.below(w.furniture.len())].clone();
        let [sx, sy, h] = f.size_m;
        let dx = (rng.below(100) as f64 / 100.0 - 0.5) * sx * 0.8;
        let dy = (rng.below(100) as f64 / 100.0 - 0.5) * sy * 0.8;
        w.objects[oi].position = [f.center_xy[0] + dx, f.center_xy[1] + dy, h];
    }
    w
}

#[test]
fn grammar_accepts_exactly_the_executable_plans() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let robot = Robot::load(&root.join("robots/hsr")).unwrap();
    let base = World::load(
        &root.join("datasets/scenes/home.toml"),
        robot.config.base_radius_m,
    )
    .unwrap();
    let mut planner = MotionPlanner::new(&robot, &base, None);
    let mut rng = Rng(0x1e1_1b1a);
    let (mut accepted, mut refused) = (0, 0);
    for _ in 0..40 {
        let world = random_world(&base, &mut rng);
        let env = planner.table(&world);
        let language = Language::new(&world);
        let grammar = ReplyGrammar::new(
            &language,
            &Allowed::default(),
            &world,
            &env,
            &world.robot.at,
        );
        let all = skills::all_steps(&world);
        for _ in 0..60 {
            // Grow a plan mostly from steps the oracle allows, sometimes from any step.
            let len = 1 + rng.below(8);
            let mut steps: Vec<Step> = Vec::new();
            for _ in 0..len {
                let valid: Vec<&Step> = all
                    .iter()
                    .filter(|s| {
                        let mut t = steps.clone();
                        t.push((*s).clone());
                        executable(&t, &world, &env)
                    })
                    .collect();
                let next = if !valid.is_empty() && rng.below(5) != 0 {
                    valid[rng.below(valid.len())].clone()
                } else {
                    all[rng.below(all.len())].clone()
                };
                steps.push(next);
            }
            let text = format!(
                " {}.",
                steps
                    .iter()
                    .map(|s| s.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let expected = executable(&steps, &world, &env);
            assert_eq!(
                grammar.accepts(&text),
                expected,
                "{text} in a world with the robot at {}",
                world.robot.at
            );
            if expected {
                accepted += 1;
                let Reply::Plan(p) = language.parse(&text).unwrap() else {
                    panic!("{text}")
                };
                assert!(
                    plan::validate(p, &world, &env, &world.robot.at).is_ok(),
                    "{text}"
                );
            } else {
                refused += 1;
            }
            // Byte-level: a random cut of an accepted text is a prefix, never a complete answer,
            // and the grammar never leads a decoder from it into a dead end.
            let cut = rng.below(text.len());
            if let Some(mut state) = grammar.advance(grammar.start(), &text.as_bytes()[..cut]) {
                assert!(!grammar.is_complete(state) || cut == text.len());
                let mut guard = 0;
                while !grammar.is_complete(state) && guard < 2000 {
                    let b = (0u8..128)
                        .find(|&b| grammar.advance(state, &[b]).is_some())
                        .unwrap_or_else(|| panic!("dead end after {:?}", &text[..cut]));
                    state = grammar.advance(state, &[b]).unwrap();
                    guard += 1;
                }
            }
        }
    }
    // Both sides of the property were exercised.
    assert!(
        accepted > 300 && refused > 300,
        "accepted {accepted}, refused {refused}"
    );
}
