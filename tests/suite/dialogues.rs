//! Pipeline dialogues with the scripted language model (a test double): exact behaviour of the
//! turn loop, failures, guidance and replanning, on the real scene, robot, camera and simulation.
//! The model answers with what the person wants (a goal, or why not) in the answer language; the
//! planner derives the plan, shown on the answer's line after the goal.

use crate::common::{Recorder, agent, agent_with, robot_agent, root};
use inteliplan::adapters::llm::ScriptedModel;
use inteliplan::agent::{Agent, AgentConfig, Outcome};
use inteliplan::domain::world::{DrawerId, Location, ObjectId, SiteId};

fn location(a: &Agent<ScriptedModel>, object: &str) -> Location {
    let w = a.world();
    w.location_of(w.object(&ObjectId::new(object)).unwrap())
}

/// The `n`th prompt from its turn on (`<vision> …` to `<robot>:`), without the preamble.
fn turn_of(a: &Agent<ScriptedModel>, n: usize) -> &str {
    let p = &a.model().prompts[n];
    &p[p.rfind("<vision> ").unwrap()..]
}

/// One line of the `n`th prompt's turn: `field` is `vision`, `feasibility`, `history` or `user`.
fn field<'a>(a: &'a Agent<ScriptedModel>, n: usize, field: &str) -> &'a str {
    let tag = format!("<{field}> ");
    let turn = turn_of(a, n);
    let at = turn.find(&tag).unwrap() + tag.len();
    turn[at..].split('\n').next().unwrap()
}

/// The conversation as the agent keeps it.
fn history(a: &Agent<ScriptedModel>) -> Vec<String> {
    a.history().iter().map(|h| h.to_string()).collect()
}

/// The steps the last turn ran (and tried), in order.
fn steps(a: &Agent<ScriptedModel>) -> Vec<String> {
    a.last_turn().steps.iter().map(|s| s.step.clone()).collect()
}

fn home() -> std::path::PathBuf {
    root().join("datasets/scenes/home.toml")
}

#[test]
fn bring_me_the_apple() {
    let mut a = agent(ScriptedModel::new([" apple to user."]));
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    assert_eq!(
        rec.lines,
        [
            "<robot>: apple to user. go to kitchen table, pick apple, go back, hand over apple.",
            "[1/4] go to kitchen table done",
            "[2/4] pick apple done",
            "[3/4] go back done",
            "[4/4] hand over apple done",
            "world: apple: kitchen table → user",
        ]
    );
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
    let prompt = &a.model().prompts[0];
    assert!(
        prompt.ends_with("<history> none\n<user> bring me the apple\n<robot>:"),
        "{prompt}"
    );
    // Vision lists the whole scene as perceived, grouped by place; F names the exceptions.
    let vision = field(&a, 0, "vision");
    assert!(
        vision.starts_with("on kitchen table: apple (fruit, food, sweet), banana ("),
        "{vision}"
    );
    assert!(vision.contains("; on kitchen counter: cola ("), "{vision}");
    assert!(
        vision.ends_with("; drawer closed in cabinet; me at user, hand empty; you at user"),
        "{vision}"
    );
    assert_eq!(
        field(&a, 0, "feasibility"),
        "every other object 1; mug 1 after moving kettle; cereal 0"
    );
    // The record and the history keep the goal, then the plan.
    let reply = "apple to user. go to kitchen table, pick apple, go back, hand over apple.";
    assert_eq!(a.last_turn().reply.as_deref(), Some(reply));
    assert_eq!(
        history(&a),
        [
            "user: bring me the apple".to_string(),
            format!("robot: {reply}")
        ]
    );
    assert!(!a.awaiting_guidance());
}

#[test]
fn a_request_that_names_no_object_reaches_the_model() {
    let mut a = agent(ScriptedModel::new([" cola to user."]));
    let mut rec = Recorder::default();
    let out = a.handle("i am thirsty", &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines[0],
        "<robot>: cola to user. go to kitchen counter, pick cola, go back, hand over cola."
    );
    assert_eq!(location(&a, "cola"), Location::At(SiteId::new("user")));
    assert!(
        a.model().prompts[0].ends_with("<history> none\n<user> i am thirsty\n<robot>:"),
        "{}",
        a.model().prompts[0]
    );
    // The drinks the model chose from were in its prompt.
    assert!(
        field(&a, 0, "vision").contains("on kitchen counter: cola (drink, "),
        "{}",
        field(&a, 0, "vision")
    );
}

#[test]
fn vision_failure_then_guidance_then_replan() {
    let mut a = agent(ScriptedModel::new([
        " cannot see pineapple.",
        " orange to user.",
    ]));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the pineapple", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: cannot see pineapple.",
            "robot: I can't find a pineapple here. Where should I look?"
        ]
    );
    assert_eq!(
        a.last_turn().reply.as_deref(),
        Some("cannot see pineapple.")
    );
    assert!(a.awaiting_guidance());
    let mut rec = Recorder::default();
    let out = a.handle("take the orange instead", &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert_eq!(location(&a, "orange"), Location::At(SiteId::new("user")));
    assert!(a.last_turn().guidance);
    let second = turn_of(&a, 1);
    assert!(
        second.ends_with(
            "\n<history> user: bring me the pineapple | robot: cannot see pineapple.\n<user> take the orange instead\n<robot>:"
        ),
        "{second}"
    );
    assert!(
        field(&a, 1, "vision").contains("orange (fruit, "),
        "{second}"
    );
    assert!(!a.awaiting_guidance());
}

#[test]
fn hidden_object_found_with_guidance() {
    let mut a = agent(ScriptedModel::new([
        " cannot see chocolate bar.",
        " chocolate bar is in drawer; chocolate bar to user.",
    ]));
    assert_eq!(
        a.handle("bring me the chocolate bar", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    // It looked where snacks it has seen are (the potato chips, the crackers and the cookies on
    // the coffee table) and elsewhere, ending at the kitchen counter, and asked. It has not seen
    // into the closed drawer, so neither the chocolate bar nor the peanuts are in its belief.
    assert_eq!(a.world().robot.at, SiteId::new("kitchen counter"));
    assert!(a.world().object(&ObjectId::new("chocolate bar")).is_none());
    assert!(a.world().object(&ObjectId::new("peanuts")).is_none());
    let mut rec = Recorder::default();
    let out = a.handle("it is in the drawer", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{:?}", rec.lines);
    assert_eq!(
        rec.lines[0],
        "<robot>: chocolate bar is in drawer; chocolate bar to user. go to cabinet, open drawer, pick chocolate bar, go back, hand over chocolate bar, go to cabinet, close drawer."
    );
    // Opening the drawer showed the peanuts beside it; the drawer is closed again after.
    assert!(a.world().object(&ObjectId::new("peanuts")).is_some());
    assert!(
        !a.truth()
            .drawer(&DrawerId::new("drawer"))
            .unwrap()
            .is_open()
    );
    assert_eq!(
        location(&a, "chocolate bar"),
        Location::At(SiteId::new("user"))
    );
    // The model was not shown the chocolate bar, only the closed drawer and what was said.
    let vision = field(&a, 1, "vision");
    assert!(!vision.contains("chocolate bar"), "{vision}");
    assert!(vision.contains("; drawer closed in cabinet;"), "{vision}");
    assert_eq!(
        field(&a, 1, "history"),
        "user: bring me the chocolate bar | robot: cannot see chocolate bar."
    );
}

#[test]
fn put_the_banana_in_the_drawer() {
    let mut a = agent(ScriptedModel::new([" banana in drawer."]));
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("put the banana in the drawer", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(
        rec.lines[0],
        "<robot>: banana in drawer. go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer, close drawer."
    );
    assert_eq!(
        location(&a, "banana"),
        Location::In(DrawerId::new("drawer"))
    );
    // The drawer was closed, so it is closed again.
    assert!(!a.world().drawers[0].is_open());
    assert!(
        rec.lines
            .contains(&"world: banana: kitchen table → in the drawer".to_string()),
        "{:?}",
        rec.lines
    );
    assert!(rec.lines.contains(&"[7/7] close drawer done".to_string()));
}

#[test]
fn out_of_reach_is_explained() {
    let mut a = agent(ScriptedModel::new([" cannot reach cereal."]));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("get me the cereal", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(
        field(&a, 0, "feasibility").ends_with("; cereal 0"),
        "{}",
        field(&a, 0, "feasibility")
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: cannot reach cereal.",
            "robot: I can't reach the cereal: it is 1.95 m up and my highest grasp is 1.48 m. What should I do?"
        ]
    );
    assert!(a.awaiting_guidance());
}

#[test]
fn guidance_rounds_are_bounded() {
    let answers = [
        " cannot see pineapple.",
        " cannot see pineapple.",
        " cannot see pineapple.",
    ];
    let mut a = agent(ScriptedModel::new(answers));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the pineapple", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        a.handle("look in the kitchen", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(a.awaiting_guidance());
    // The third prompt carries the whole history of the request.
    assert_eq!(a.model().prompts.len(), 2);
    let mut rec = Recorder::default();
    let third = a.handle("look again please", &mut rec);
    assert!(
        a.model().prompts[2].contains(
            "<history> user: bring me the pineapple | robot: cannot see pineapple. | user: look in the kitchen | robot: cannot see pineapple.\n<user> look again please\n"
        ),
        "{}",
        a.model().prompts[2]
    );
    // Two rounds of guidance (the default) failed: the robot gives up.
    assert_eq!(
        third.unwrap(),
        Outcome::GaveUp,
        "the second guidance line failed too, with max_guidance_rounds 2: {:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: I can't find a pineapple here. I could not do it after 2 rounds of guidance. What would you like me to do next?"
    );
    assert!(!a.awaiting_guidance());

    // Any bound: the request is dropped when its guidance line number `rounds` fails too.
    for rounds in [0, 1, 3] {
        let mut a = agent_with(
            ScriptedModel::new(vec![" cannot see pineapple."; rounds + 1]),
            AgentConfig {
                max_guidance_rounds: rounds,
                ..AgentConfig::default()
            },
            &home(),
        );
        for i in 0..rounds {
            let line = if i == 0 {
                "bring me the pineapple".to_string()
            } else {
                format!("try room {i}")
            };
            assert_eq!(
                a.handle(&line, &mut Recorder::default()).unwrap(),
                Outcome::NeedsGuidance,
                "{rounds} rounds, line {i}"
            );
        }
        let mut rec = Recorder::default();
        let line = if rounds == 0 {
            "bring me the pineapple"
        } else {
            "try again"
        };
        assert_eq!(
            a.handle(line, &mut rec).unwrap(),
            Outcome::GaveUp,
            "{rounds} rounds: {:?}",
            rec.lines
        );
        let after = match rounds {
            0 => String::new(),
            1 => " after 1 round of guidance".to_string(),
            n => format!(" after {n} rounds of guidance"),
        };
        assert!(
            rec.lines.last().unwrap().ends_with(&format!(
                "I could not do it{after}. What would you like me to do next?"
            )),
            "{:?}",
            rec.lines
        );
        assert!(!a.awaiting_guidance());
    }
}

#[test]
fn answers_outside_the_grammar_are_impossible() {
    // The scripted model is held to the same grammar the real model decodes under: only what
    // the robot perceives or the person named, only what feasibility allows.
    for (line, answer) in [
        // Not in the scene, so no goal can name it.
        ("bring me the pineapple", " pineapple to user."),
        // Not seen and not named.
        ("bring me the apple", " chocolate bar to user."),
        // Named but not seen: it cannot be looked at.
        ("look at the chocolate bar", " look at chocolate bar."),
        // Feasibility says 1 (the mug too, after moving the kettle).
        ("bring me the apple", " cannot reach apple."),
        ("bring me the mug", " cannot reach mug."),
        // Nobody said unicorn.
        ("bring me the apple", " cannot see unicorn."),
        // One appliance is seen, so there is no question which.
        ("bring me the appliance", " which appliance?"),
        // Plans are the planner's, not the model's.
        ("bring me the apple", " go to kitchen table, pick apple."),
        ("bring me the apple", " apple to user"),
        ("bring me the apple", " apple to user?"),
        ("bring me the apple", "apple to user."),
        (
            "bring me everything",
            " apple to user; banana to user; orange to user; cola to user; milk to user.",
        ),
        ("put the banana in the sofa", " banana in sofa."),
    ] {
        let mut a = agent(ScriptedModel::new([answer]));
        let before = a.world().symbolic();
        let err = a
            .handle(line, &mut Recorder::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("outside this turn's grammar"), "{line}: {err}");
        assert_eq!(a.world().symbolic(), before, "nothing moved");
        assert!(!a.awaiting_guidance());
    }
}

#[test]
fn lines_that_name_nothing_still_reach_the_model() {
    let mut a = agent(ScriptedModel::new([
        " nothing.",
        " nothing.",
        " nothing.",
        " cannot see dragon.",
    ]));
    // Only an empty line is not worth asking about.
    for line in ["", "   "] {
        assert_eq!(
            a.handle(line, &mut Recorder::default()).unwrap(),
            Outcome::NotUnderstood,
            "{line:?}"
        );
    }
    assert!(a.model().prompts.is_empty());
    // The model decides that these ask for nothing.
    for (n, line) in ["hello", "¿qué tal? 🙂", "\u{0}\u{7}"]
        .into_iter()
        .enumerate()
    {
        let mut rec = Recorder::default();
        assert_eq!(
            a.handle(line, &mut rec).unwrap(),
            Outcome::Done {
                changes: Vec::new()
            },
            "{line:?}"
        );
        assert_eq!(rec.lines, ["<robot>: nothing.", "robot: OK."], "{line:?}");
        assert!(
            a.model().prompts[n].ends_with(&format!("<user> {line}\n<robot>:")),
            "{line:?}"
        );
    }
    // What names nothing here is what the robot cannot see.
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the dragon", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: cannot see dragon.",
            "robot: I can't find a dragon here. Where should I look?"
        ]
    );
    assert_eq!(a.model().prompts.len(), 4);
    assert!(a.awaiting_guidance());
}

#[test]
fn which_questions_and_declines_come_from_the_model() {
    let mut a = agent(ScriptedModel::new([
        " which fruit?",
        " banana to user.",
        " cannot move sofa.",
        " cannot do: no skill for that.",
        " say where orange is.",
        " list what I see.",
    ]));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me a fruit", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: which fruit?",
            "robot: Which fruit do you mean: the apple, the banana or the orange?"
        ]
    );
    assert!(a.awaiting_guidance());
    let out = a.handle("the banana", &mut Recorder::default()).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    assert_eq!(location(&a, "banana"), Location::At(SiteId::new("user")));
    assert!(!a.awaiting_guidance());

    let before = a.world().symbolic();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("move the sofa", &mut rec).unwrap(),
        Outcome::Declined
    );
    assert_eq!(
        rec.lines[1],
        "robot: The sofa is furniture: I can't move it. What else can I do for you?"
    );
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("cook dinner", &mut rec).unwrap(),
        Outcome::Declined
    );
    assert_eq!(
        rec.lines[1],
        "robot: I can't do that (no skill for that). What else can I do for you?"
    );
    assert!(!a.awaiting_guidance());
    assert_eq!(a.world().symbolic(), before, "nothing moved");

    // Answered from vision: where the orange was seen, and that the banana is with the person.
    let mut rec = Recorder::default();
    a.handle("where is the orange?", &mut rec).unwrap();
    assert_eq!(
        rec.lines,
        [
            "<robot>: say where orange is.",
            "robot: The orange is on the kitchen table."
        ]
    );
    let mut rec = Recorder::default();
    a.handle("what do you see?", &mut rec).unwrap();
    assert!(
        rec.lines[1]
            .starts_with("robot: I see the apple, the orange and the bowl on the kitchen table; the banana with you; "),
        "{:?}",
        rec.lines
    );
    assert_eq!(a.model().remaining(), 0);
}

#[test]
fn reset_restores_the_scene_and_forgets_the_task() {
    let mut a = agent(ScriptedModel::new([
        " apple to user.",
        " cannot see pineapple.",
        " nothing.",
    ]));
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    a.handle("bring me the pineapple", &mut Recorder::default())
        .unwrap();
    assert!(a.awaiting_guidance());
    assert_eq!(a.history().len(), 4);
    a.reset();
    assert!(!a.awaiting_guidance());
    assert!(a.history().is_empty());
    assert_eq!(
        location(&a, "apple"),
        Location::On(SiteId::new("kitchen table"))
    );
    // The next line starts a new conversation.
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("thanks", &mut rec).unwrap(),
        Outcome::Done {
            changes: Vec::new()
        }
    );
    assert_eq!(rec.lines, ["<robot>: nothing.", "robot: OK."]);
    assert_eq!(field(&a, 2, "history"), "none");
}

#[test]
fn what_is_already_done_is_said_not_planned() {
    let mut a = agent(ScriptedModel::new([
        " apple to user.",
        " apple to user.",
        " cookies on coffee table.",
    ]));
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the apple", &mut rec).unwrap(),
        Outcome::Done {
            changes: Vec::new()
        }
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: apple to user.",
            "robot: The apple is already with you."
        ]
    );
    assert!(a.last_turn().steps.is_empty());
    assert_eq!(a.last_turn().reply.as_deref(), Some("apple to user."));
    let mut rec = Recorder::default();
    a.handle("put the cookies on the coffee table", &mut rec)
        .unwrap();
    assert_eq!(
        rec.lines,
        [
            "<robot>: cookies on coffee table.",
            "robot: The cookies are already on the coffee table."
        ]
    );
    assert!(a.last_turn().steps.is_empty());
    assert_eq!(a.model().prompts.len(), 3);
    assert_eq!(a.model().remaining(), 0);
}

#[test]
fn the_person_can_call_a_request_off() {
    let mut a = agent(ScriptedModel::new([
        " cannot see pineapple.",
        " nothing.",
        " nothing.",
    ]));
    a.handle("bring me the pineapple", &mut Recorder::default())
        .unwrap();
    let mut rec = Recorder::default();
    assert_eq!(a.handle("never mind", &mut rec).unwrap(), Outcome::Dropped);
    assert!(!a.awaiting_guidance());
    assert_eq!(
        rec.lines,
        [
            "<robot>: nothing.",
            "robot: OK, I'll leave it. What else can I do for you?"
        ]
    );
    // The model read the line with the request it calls off.
    assert_eq!(
        field(&a, 1, "history"),
        "user: bring me the pineapple | robot: cannot see pineapple."
    );
    // With nothing pending, the same answer is just acknowledged.
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("never mind", &mut rec).unwrap(),
        Outcome::Done {
            changes: Vec::new()
        }
    );
    assert_eq!(rec.lines, ["<robot>: nothing.", "robot: OK."]);
}

#[test]
fn what_is_in_the_hand_can_always_be_put_down() {
    let mut a = agent(ScriptedModel::new([" hold apple.", " cola to user."]));
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("pick up the apple", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(
        rec.lines[0],
        "<robot>: hold apple. go to kitchen table, pick apple."
    );
    assert_eq!(location(&a, "apple"), Location::Held);
    assert!(
        field(&a, 0, "vision").ends_with("me at user, hand empty; you at user"),
        "{}",
        field(&a, 0, "vision")
    );
    let mut rec = Recorder::default();
    assert!(
        matches!(
            a.handle("bring me the cola", &mut rec).unwrap(),
            Outcome::Done { .. }
        ),
        "{:?}",
        rec.lines
    );
    assert!(
        field(&a, 1, "vision").contains("in my hand: apple ("),
        "{}",
        field(&a, 1, "vision")
    );
    assert!(
        field(&a, 1, "vision").contains("me at kitchen table holding apple"),
        "{}",
        field(&a, 1, "vision")
    );
    assert_eq!(location(&a, "cola"), Location::At(SiteId::new("user")));
    assert_eq!(
        location(&a, "apple"),
        Location::On(SiteId::new("kitchen counter")),
        "{:?}",
        rec.lines
    );
    assert_eq!(
        steps(&a),
        [
            "go to kitchen counter",
            "place apple",
            "pick cola",
            "go back",
            "hand over cola"
        ]
    );
}

#[test]
fn several_goals_are_one_plan() {
    let mut a = agent(ScriptedModel::new([" apple on sofa; cola to user."]));
    let mut rec = Recorder::default();
    let out = a
        .handle("put the apple on the sofa and bring me a cola", &mut rec)
        .unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert!(
        rec.lines[0].starts_with("<robot>: apple on sofa; cola to user. "),
        "{:?}",
        rec.lines
    );
    assert_eq!(location(&a, "apple"), Location::On(SiteId::new("sofa")));
    assert_eq!(location(&a, "cola"), Location::At(SiteId::new("user")));
    let steps = steps(&a);
    assert_eq!(
        steps.iter().filter(|s| s.starts_with("pick ")).count(),
        2,
        "{steps:?}"
    );
    assert!(
        !steps
            .iter()
            .any(|s| s.starts_with("turn ") || s.starts_with("look at ")),
        "{steps:?}"
    );
}

#[test]
fn long_histories_keep_the_newest_rounds_and_long_lines_are_refused() {
    let rounds = 30;
    let mut a = agent_with(
        ScriptedModel::new(vec![" cannot see pineapple."; rounds + 1]),
        AgentConfig {
            max_guidance_rounds: rounds,
            ..AgentConfig::default()
        },
        &home(),
    );
    let mut rec = Recorder::default();
    a.handle("bring me the pineapple", &mut rec).unwrap();
    for i in 0..rounds {
        a.handle(&format!("look in room number {i}"), &mut rec)
            .unwrap();
    }
    assert_eq!(a.model().prompts.len(), rounds + 1);
    // The agent keeps the whole conversation...
    assert_eq!(a.history().len(), 2 * (rounds + 1));
    let history = field(&a, rounds, "history");
    // ...and the prompt cuts it to the budget at a round boundary, the newest rounds kept.
    assert!(history.len() <= 1200, "{}", history.len());
    assert!(
        history.starts_with("user: look in room number "),
        "{history}"
    );
    assert!(!history.contains("bring me the pineapple"), "{history}");
    assert!(history.ends_with(&format!(
        "user: look in room number {} | robot: cannot see pineapple.",
        rounds - 2
    )));

    // A line over the budget is refused before anything is planned, and the task is kept.
    let mut b = agent(ScriptedModel::new([" cannot see pineapple."]));
    b.handle("bring me the pineapple", &mut rec).unwrap();
    let mut rec = Recorder::default();
    let long = format!("bring me the apple {}", "please ".repeat(100));
    assert_eq!(b.handle(&long, &mut rec).unwrap(), Outcome::NotUnderstood);
    assert!(rec.lines[0].contains("too long"), "{:?}", rec.lines);
    assert!(b.awaiting_guidance());
    assert_eq!(b.model().prompts.len(), 1);
}

#[test]
fn the_pr2_fetches_and_reports_what_it_cannot_reach() {
    let mut a = robot_agent(
        ScriptedModel::new([" apple to user.", " cannot reach cereal."]),
        AgentConfig::default(),
        &home(),
        "pr2",
    );
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{:?}", rec.lines);
    assert_eq!(
        rec.lines[0],
        "<robot>: apple to user. go to kitchen table, pick apple, go back, hand over apple."
    );
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
    // F came from the PR2's own reachability graph: it reaches the apple, not the cereal.
    let f = field(&a, 0, "feasibility");
    assert!(f.starts_with("every other object 1; "), "{f}");
    assert!(f.contains("cereal 0") && !f.contains("apple"), "{f}");
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("get me the cereal", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(
        rec.lines[1]
            .contains("I can't reach the cereal: it is 1.95 m up and my highest grasp is 1.40 m"),
        "{:?}",
        rec.lines
    );
}

/// The mug is behind the kettle: feasibility says the mug can be reached once the kettle is
/// moved, the model asks for the mug, and the planner moves the kettle aside first.
fn blocked_mug(robot: &str) {
    let mut a = robot_agent(
        ScriptedModel::new([" mug to user."]),
        AgentConfig::default(),
        &home(),
        robot,
    );
    let mut rec = Recorder::default();
    let out = a.handle("bring me the mug", &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{robot}: {out:?} {:?}",
        rec.lines
    );
    let f = field(&a, 0, "feasibility");
    assert!(f.contains("; mug 1 after moving kettle"), "{robot}: {f}");
    assert_eq!(
        rec.lines[0],
        "<robot>: mug to user. go to kitchen counter, pick kettle, place kettle, pick mug, go back, hand over mug.",
        "{robot}"
    );
    assert_eq!(
        a.last_turn().reply.as_deref(),
        Some(
            "mug to user. go to kitchen counter, pick kettle, place kettle, pick mug, go back, hand over mug."
        )
    );
    assert_eq!(location(&a, "mug"), Location::At(SiteId::new("user")));
    // The kettle was put aside on the counter, clear of the other objects.
    assert_eq!(
        location(&a, "kettle"),
        Location::On(SiteId::new("kitchen counter"))
    );
    let w = a.world();
    let kettle = w.object(&ObjectId::new("kettle")).unwrap().position;
    for o in w.objects.iter().filter(|o| o.id.as_str() != "kettle") {
        let d = (o.position[0] - kettle[0]).hypot(o.position[1] - kettle[1]);
        assert!(
            d > 0.24 || (o.position[2] - kettle[2]).abs() > 0.05,
            "{robot}: {}",
            o.id
        );
    }
    assert!(!a.awaiting_guidance());
}

#[test]
fn a_blocked_object_is_fetched_after_moving_what_is_in_the_way() {
    blocked_mug("hsr");
    blocked_mug("pr2");
}

#[test]
fn the_blocker_must_be_moved_before_the_blocked_object() {
    // The mug can be reached once the kettle is moved: the model may not call it out of reach,
    // and the plan picks the kettle before the mug.
    let mut a = agent(ScriptedModel::new([" cannot reach mug."]));
    let e = a
        .handle("bring me the mug", &mut Recorder::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside this turn's grammar"), "{e}");
    let mut a = agent(ScriptedModel::new([" mug on kitchen table."]));
    let out = a
        .handle("put the mug on the kitchen table", &mut Recorder::default())
        .unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    let steps = steps(&a);
    let at = |s: &str| steps.iter().position(|x| x == s).unwrap();
    assert!(at("place kettle") < at("pick mug"), "{steps:?}");
    assert_eq!(
        location(&a, "mug"),
        Location::On(SiteId::new("kitchen table"))
    );
}

#[test]
fn a_lighting_fault_is_a_vision_failure_said_as_such() {
    let mut a = agent(ScriptedModel::new([
        " cannot see apple.",
        " apple to user.",
    ]));
    a.fault("lighting").unwrap();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the apple", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    let vision = field(&a, 0, "vision");
    assert!(
        vision.starts_with("no objects (too dark); furniture: "),
        "{vision}"
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: cannot see apple.",
            "robot: My camera image is too dark: I can't see the apple. Where is it?"
        ]
    );
    // It did not drive around looking in the dark.
    assert_eq!(a.world().robot.at, SiteId::new("user"));
    // The person says where it is: the robot may go for it without seeing it.
    let out = a.handle("on the kitchen table", &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
}

/// The home with the robot starting in the corner behind the tall kitchen shelf, from where the
/// shelf hides the kitchen table.
fn behind_the_shelf() -> (tempfile::TempDir, std::path::PathBuf) {
    let text = std::fs::read_to_string(home())
        .unwrap()
        .replace("start = \"user\"", "start = \"corner\"");
    let text = format!(
        "{text}\n[[places]]\nname = \"corner\"\nxy = [0.2, 0.25]\nyaw_deg = 90.0\ndescription = \"the corner behind the shelf\"\n"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("corner.toml");
    std::fs::write(&path, text).unwrap();
    (dir, path)
}

/// The apple is hidden from the corner behind the shelf, and so is the kitchen table with the
/// banana and the orange: the robot looks where fruit it has seen lies first (the coffee table,
/// seen from the corner with the crackers' and cookies' sweet things) and sees the apple from
/// there.
#[test]
fn the_robot_looks_where_things_like_it_are_before_asking() {
    let (_dir, scene) = behind_the_shelf();
    let mut a = agent_with(
        ScriptedModel::new([" cannot see apple.", " apple to user."]),
        AgentConfig::default(),
        &scene,
    );
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines[..5],
        [
            "<robot>: cannot see apple.",
            "robot: I can't see the apple from the corner; I'll look where things like it are kept (coffee table, kitchen shelf) and where I can't see from here.",
            "[1/3] go to coffee table done",
            "robot: There it is, seen from the coffee table.",
            "<robot>: apple to user. go to kitchen table, pick apple, go back, hand over apple.",
        ]
    );
    // The model was asked again with what the camera saw from there.
    assert_eq!(a.model().prompts.len(), 2);
    assert!(!field(&a, 0, "vision").contains("apple ("));
    assert!(
        field(&a, 1, "vision").contains("on kitchen table: apple ("),
        "{}",
        field(&a, 1, "vision")
    );
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
}

#[test]
fn without_retries_the_robot_asks_at_once() {
    let (_dir, scene) = behind_the_shelf();
    let mut a = agent_with(
        ScriptedModel::new([" cannot see apple."]),
        AgentConfig {
            autonomous_retries: false,
            ..AgentConfig::default()
        },
        &scene,
    );
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the apple", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines,
        [
            "<robot>: cannot see apple.",
            "robot: I can't see the apple. Where is it?"
        ]
    );
    assert_eq!(a.world().robot.at, SiteId::new("corner"), "it did not move");
    assert_eq!(a.model().prompts.len(), 1);
}

#[test]
fn what_cannot_be_found_is_asked_about_after_looking() {
    let mut a = agent(ScriptedModel::new([" cannot see chocolate bar."]));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the chocolate bar", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines[..2],
        [
            "<robot>: cannot see chocolate bar.",
            "robot: I can't see the chocolate bar from the user; I'll look where things like it are kept (coffee table, kitchen table, kitchen counter)."
        ]
    );
    assert!(
        rec.lines.contains(
            &"robot: Not there either (I looked from the coffee table, the kitchen table, the kitchen counter)."
                .to_string()
        ),
        "{:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: I can't see the chocolate bar. Where is it?"
    );
    // Not found: the model is not asked again.
    assert_eq!(a.model().prompts.len(), 1);
}

#[test]
fn a_step_that_fails_stops_the_plan_and_the_next_plan_starts_from_there() {
    // The PR2 does not fit beside the sofa: validation passes (symbolically the plan is fine),
    // the drive fails when planned, the plan stops with the apple in the hand.
    let mut a = robot_agent(
        ScriptedModel::new([" apple on sofa.", " nothing.", " apple on coffee table."]),
        AgentConfig::default(),
        &home(),
        "pr2",
    );
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("put the apple on the sofa", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines[0],
        "<robot>: apple on sofa. go to kitchen table, pick apple, go to sofa, place apple."
    );
    assert!(
        rec.lines.contains(
            &"[3/4] go to sofa failed: I cannot drive to the sofa: there is no room for me to stand there"
                .to_string()
        ),
        "{:?}",
        rec.lines
    );
    assert_eq!(location(&a, "apple"), Location::Held);
    assert_eq!(a.world().robot.at, SiteId::new("kitchen table"));
    assert_eq!(
        history(&a).last().unwrap(),
        "robot: (step 3 \"go to sofa\" failed: I cannot drive to the sofa: there is no room for me to stand there)"
    );
    assert_eq!(a.handle("never mind", &mut rec).unwrap(), Outcome::Dropped);
    // The model read the failure with the line.
    assert!(
        field(&a, 1, "history").ends_with("| robot: (step 3 \"go to sofa\" failed: I cannot drive to the sofa: there is no room for me to stand there)"),
        "{}",
        field(&a, 1, "history")
    );
    // A new request plans from the world as it is: the apple is already in the hand.
    let mut rec = Recorder::default();
    let out = a
        .handle("put the apple on the coffee table", &mut rec)
        .unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines[0],
        "<robot>: apple on coffee table. go to coffee table, place apple."
    );
    assert_eq!(
        location(&a, "apple"),
        Location::On(SiteId::new("coffee table"))
    );
}

#[test]
fn turning_looking_and_going_are_done_when_asked() {
    let mut a = agent(ScriptedModel::new([
        " turn around.",
        " look at kettle.",
        " go to sofa.",
        " go to sofa.",
        " turn left; go to coffee table.",
    ]));
    let yaw0 = a.world().robot.base.yaw_rad;
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("turn around", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(
        rec.lines,
        [
            "<robot>: turn around. turn around.",
            "[1/1] turn around done"
        ]
    );
    let turned = inteliplan::common::geometry::wrap_angle(a.world().robot.base.yaw_rad - yaw0);
    assert!(
        (turned.abs() - std::f64::consts::PI).abs() < 1e-9,
        "{turned}"
    );
    // Every pose of the turn was recorded, and the base stayed where it was.
    let steps = &a.last_turn().steps;
    assert!(
        steps[0].trajectory.len() > 50,
        "{}",
        steps[0].trajectory.len()
    );
    assert_eq!(a.world().robot.at, SiteId::new("user"));

    let mut rec = Recorder::default();
    a.handle("look at the kettle", &mut rec).unwrap();
    assert_eq!(
        rec.lines,
        [
            "<robot>: look at kettle. look at kettle.",
            "[1/1] look at kettle done"
        ]
    );
    let w = a.world();
    let kettle = w.object(&ObjectId::new("kettle")).unwrap().position;
    let b = w.robot.base;
    let bearing = (kettle[1] - b.y_m).atan2(kettle[0] - b.x_m);
    // It turned to where it saw the kettle; the look after the turn took one more sighting into
    // that (its position is the mean of what the camera measured).
    assert!(inteliplan::common::geometry::wrap_angle(bearing - b.yaw_rad).abs() < 0.01);
    // Looking is not fetching: the kettle stays where it is.
    assert_eq!(
        location(&a, "kettle"),
        Location::On(SiteId::new("kitchen counter"))
    );

    a.handle("go to the sofa", &mut Recorder::default())
        .unwrap();
    assert_eq!(a.world().robot.at, SiteId::new("sofa"));
    // Already there: said, not planned.
    let mut rec = Recorder::default();
    a.handle("go to the sofa", &mut rec).unwrap();
    assert_eq!(
        rec.lines,
        ["<robot>: go to sofa.", "robot: I am already at the sofa."]
    );
    assert!(a.last_turn().steps.is_empty());
    assert_eq!(a.model().prompts.len(), 4);

    let mut rec = Recorder::default();
    a.handle("turn left and go to the coffee table", &mut rec)
        .unwrap();
    assert_eq!(
        rec.lines[0],
        "<robot>: turn left; go to coffee table. go to coffee table, turn left."
    );
    assert_eq!(a.world().robot.at, SiteId::new("coffee table"));
    assert_eq!(a.model().remaining(), 0);
}

#[test]
fn the_plan_does_only_what_the_goal_asks() {
    // A fetch turns and looks at nothing; a turn or a look is that one step, from where the
    // robot stands.
    for (line, answer, want) in [
        (
            "bring me the apple",
            " apple to user.",
            &[
                "go to kitchen table",
                "pick apple",
                "go back",
                "hand over apple",
            ][..],
        ),
        ("turn around", " turn around.", &["turn around"][..]),
        (
            "look at the kettle",
            " look at kettle.",
            &["look at kettle"][..],
        ),
        ("go to the sofa", " go to sofa.", &["go to sofa"][..]),
    ] {
        let mut a = agent(ScriptedModel::new([answer]));
        let out = a.handle(line, &mut Recorder::default()).unwrap();
        assert!(matches!(out, Outcome::Done { .. }), "{line}: {out:?}");
        assert_eq!(steps(&a), want, "{line}");
    }
}

#[test]
fn a_grasp_that_slips_is_tried_once_more() {
    let mut a = agent(ScriptedModel::new([" banana to user."]));
    assert_eq!(
        a.fault("slip banana"),
        Ok("the next grasp of the banana will slip".into())
    );
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("bring me the banana", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(
        rec.lines[..6],
        [
            "<robot>: banana to user. go to kitchen table, pick banana, go back, hand over banana.",
            "[1/4] go to kitchen table done",
            "[2/4] pick banana failed: the banana slipped out of my gripper",
            "robot: The banana slipped out of my gripper; I'll try grasping it once more.",
            "[2/4] pick banana done",
            "[3/4] go back done",
        ]
    );
    assert_eq!(location(&a, "banana"), Location::At(SiteId::new("user")));
    // Both attempts are recorded, the failed one with the arm's motion out and back.
    let steps = &a.last_turn().steps;
    assert_eq!(steps.len(), 5);
    assert!(steps[1].error.is_some() && !steps[1].trajectory.is_empty());
}

#[test]
fn a_grasp_that_slips_twice_asks_and_guidance_retries() {
    let mut a = agent(ScriptedModel::new([" orange to user.", " orange to user."]));
    a.fault("slip orange 2").unwrap();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the orange", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: Step 2 \"pick orange\" failed: the orange slipped out of my gripper, again. What should I do?"
    );
    assert_eq!(
        location(&a, "orange"),
        Location::On(SiteId::new("kitchen table"))
    );
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("try again", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    // The same goal, planned from where the robot stopped.
    assert_eq!(
        rec.lines[0],
        "<robot>: orange to user. pick orange, go back, hand over orange."
    );
    assert_eq!(location(&a, "orange"), Location::At(SiteId::new("user")));
}

#[test]
fn without_retries_a_slip_is_asked_about_at_once() {
    let mut a = agent_with(
        ScriptedModel::new([" banana to user."]),
        AgentConfig {
            autonomous_retries: false,
            ..AgentConfig::default()
        },
        &home(),
    );
    a.fault("slip banana").unwrap();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the banana", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: Step 2 \"pick banana\" failed: the banana slipped out of my gripper. What should I do?"
    );
    assert_eq!(a.last_turn().steps.len(), 2, "no second grasp");
}

#[test]
fn guidance_can_change_where_the_object_goes() {
    let mut a = agent(ScriptedModel::new([
        " cookies on sofa.",
        " cookies on tv stand.",
    ]));
    a.fault("slip cookies 2").unwrap();
    assert_eq!(
        a.handle("put the cookies on the sofa", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    let mut rec = Recorder::default();
    let out = a
        .handle("put them on the tv stand instead", &mut rec)
        .unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    assert_eq!(
        rec.lines[0],
        "<robot>: cookies on tv stand. pick cookies, go to tv stand, place cookies."
    );
    assert_eq!(
        location(&a, "cookies"),
        Location::On(SiteId::new("tv stand"))
    );
}

#[test]
fn look_behind_you_turns_and_looks_again_but_reveals_nothing() {
    let mut a = agent(ScriptedModel::new([
        " cannot see apple.",
        " turn around; look at apple.",
        " turn around.",
        " list what I see.",
    ]));
    a.fault("hide apple").unwrap();
    assert_eq!(
        a.handle("bring me the apple", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    // The apple is not seen, so the robot cannot be told to look at it.
    let before = a.world().symbolic();
    let e = a
        .handle("look behind you", &mut Recorder::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside this turn's grammar"), "{e}");
    assert_eq!(a.world().symbolic(), before);
    assert!(a.awaiting_guidance());

    let yaw = a.world().robot.base.yaw_rad;
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("look behind you", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(rec.lines[1], "[1/1] turn around done");
    assert!(
        (inteliplan::common::geometry::wrap_angle(a.world().robot.base.yaw_rad - yaw).abs()
            - std::f64::consts::PI)
            .abs()
            < 1e-9
    );
    // Looking again reveals nothing: the apple is still not seen.
    let mut rec = Recorder::default();
    a.handle("what do you see now?", &mut rec).unwrap();
    assert!(
        rec.lines[1]
            .starts_with("robot: I see the banana, the orange and the bowl on the kitchen table;"),
        "{:?}",
        rec.lines
    );
    assert!(!rec.lines[1].contains("apple"), "{:?}", rec.lines);
    let last = a.model().prompts.len() - 1;
    assert!(!field(&a, last, "vision").contains("apple"));
    assert!(
        field(&a, last, "history")
            .ends_with("user: look behind you | robot: turn around. turn around."),
        "{}",
        field(&a, last, "history")
    );
}
