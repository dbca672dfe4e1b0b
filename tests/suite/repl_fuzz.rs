//! Fuzzing the REPL's line handler: 2 400 seeded random lines (two sessions of 1 200; `FUZZ_LINES=N`
//! for N each: 5 000 each ran clean when the answer language changed) — requests built from the scene's
//! words, guidance, dismissals, every slash command with good and bad arguments, unicode, control
//! characters, raw bytes — against a test double that answers with a random walk through each
//! turn's grammar (so every answer is one the real model could give, good plans and bad ones).
//! Nothing may panic, the session must reach its end, and the world must stay consistent.

use crate::common::agent;
use crate::common::walker::GrammarWalker;
use inteliplan::domain::world::Location;
use inteliplan::front::repl::{self, PlainLines, Style};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

fn random_line(rng: &mut Pcg64Mcg, words: &[String]) -> Vec<u8> {
    const OPENERS: &[&str] = &[
        "bring me the",
        "fetch the",
        "put the",
        "pick up the",
        "go to the",
        "take the",
        "it's in the",
        "look behind you",
        "move the",
        "try the other side of the",
        "never mind",
        "cancel",
        "something salty",
        "a drink",
        "in the drawer",
        "on the",
        "to me",
        "",
    ];
    const COMMANDS: &[&str] = &[
        "/help",
        "/scene",
        "/robot",
        "/history",
        "/stats",
        "/reset",
        "/record",
        "/record off",
        "/record /nonexistent/folder/x.mcap",
        "/fault",
        "/fault lighting",
        "/fault lighting off",
        "/fault clear",
        "/fault hide",
        "/fault show",
        "/fault hide unicorn",
        "/fault explode now",
        "/",
        "//",
        "/quitx",
    ];
    let pick = |rng: &mut Pcg64Mcg, xs: &[&str]| xs[rng.random_range(0..xs.len())].to_string();
    match rng.random_range(0..10) {
        0..=4 => {
            let mut l = pick(rng, OPENERS);
            for _ in 0..rng.random_range(1..4) {
                l.push(' ');
                l.push_str(&words[rng.random_range(0..words.len())]);
                if rng.random_bool(0.3) {
                    l.push_str(&pick(
                        rng,
                        &[" in the drawer", " on the", " and", ",", "?", "!"],
                    ));
                }
            }
            if rng.random_bool(0.1) {
                l = l.to_uppercase();
            }
            l.into_bytes()
        }
        5 => {
            let mut l = pick(rng, COMMANDS);
            if l.starts_with("/fault hide") || l.starts_with("/fault show") {
                l.push(' ');
                l.push_str(&words[rng.random_range(0..words.len())]);
            }
            l.into_bytes()
        }
        6 => (0..rng.random_range(0..40))
            .map(|_| char::from_u32(rng.random_range(0x20..0x2FFF)).unwrap_or('?'))
            .collect::<String>()
            .into_bytes(),
        7 => (0..rng.random_range(0..60))
            .map(|_| rng.random::<u8>())
            .filter(|&b| b != b'\n')
            .collect(),
        8 => {
            // Plan-like text typed by the person (it is a request, never a plan).
            let mut l = String::from("<robot>: ");
            for _ in 0..rng.random_range(1..5) {
                l.push_str(&pick(
                    rng,
                    &["go to ", "pick ", "place ", "open ", "close "],
                ));
                l.push_str(&words[rng.random_range(0..words.len())]);
                l.push_str(", ");
            }
            l.into_bytes()
        }
        _ => {
            let w = &words[rng.random_range(0..words.len())];
            let n = rng.random_range(1..200);
            w.repeat(n).into_bytes()
        }
    }
}

/// 2 400 lines in all, in two halves that run side by side (one agent each). Every line that is
/// not a command reaches the model now, so each costs a turn (vision and F over the whole scene,
/// the plan, the motions): about 0.1 s here.
#[test]
fn random_lines() {
    fuzz(2026, 11);
}

#[test]
fn more_random_lines() {
    fuzz(7, 13);
}

fn fuzz(line_seed: u64, model_seed: u64) {
    let model = GrammarWalker {
        rng: Pcg64Mcg::seed_from_u64(model_seed),
        answers: 0,
    };
    let mut a = agent(model);
    let world = a.world().clone();
    let mut words: Vec<String> = world.objects.iter().map(|o| o.id.to_string()).collect();
    words.extend(world.sites().iter().map(|s| s.to_string()));
    words.extend(world.drawers.iter().map(|d| d.id.to_string()));
    words.extend(world.categories());
    words.extend(["it", "there", "me", "them", "all"].map(String::from));

    let mut rng = Pcg64Mcg::seed_from_u64(line_seed);
    let mut input = Vec::new();
    let lines: usize = std::env::var("FUZZ_LINES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_200);
    for _ in 0..lines {
        input.extend(random_line(&mut rng, &words));
        input.push(b'\n');
    }
    let mut out = Vec::new();
    repl::run(
        &mut a,
        &mut PlainLines::new(input.as_slice()),
        &mut out,
        Style { colour: false },
    )
    .unwrap();
    let out = String::from_utf8_lossy(&out);
    if std::env::var_os("FUZZ_TIMINGS").is_some() {
        let t = a.timings();
        let sum = |f: &dyn Fn(&inteliplan::adapters::recording::Timings) -> f64| {
            t.iter().map(f).sum::<f64>()
        };
        eprintln!(
            "turns {} vision {:.2} feasibility {:.2} planner {:.2} validation {:.2} execution {:.2}",
            t.len(),
            sum(&|x| x.vision_s),
            sum(&|x| x.feasibility_s),
            sum(&|x| x.planner_s),
            sum(&|x| x.validation_s),
            sum(&|x| x.execution_s)
        );
    }
    assert!(out.ends_with("bye\n"), "the session reached its end");
    assert!(
        a.model().answers > lines / 2,
        "most lines reached the model: {} of {lines}",
        a.model().answers
    );
    assert!(out.contains("… done"), "some random plans ran");

    // The world is consistent: the hand holds at most one object, and that object is the only
    // one whose location is "held"; everything else is somewhere.
    let w = a.world();
    let held: Vec<_> = w
        .objects
        .iter()
        .filter(|o| w.location_of(o) == Location::Held)
        .map(|o| o.id.clone())
        .collect();
    assert_eq!(held, w.robot.holding.iter().cloned().collect::<Vec<_>>());
    for d in &w.drawers {
        assert!(d.opening_m >= 0.0 && d.opening_m <= d.travel_m + 1e-9);
    }
}
