//! Pipeline dialogues with the scripted language model (a test double): exact behaviour of the
//! turn loop, failures, guidance and replanning, on the real scene, robot, camera and simulation.

mod common;

use common::{Recorder, agent, agent_with, robot_agent, root};
use inteliplan::agent::{AgentConfig, Outcome};
use inteliplan::llm::ScriptedModel;
use inteliplan::world::{Location, ObjectId, SiteId};

fn location(a: &inteliplan::agent::Agent<ScriptedModel>, object: &str) -> Location {
    let w = a.world();
    w.location_of(w.object(&ObjectId::new(object)).unwrap())
}

#[test]
fn bring_me_the_apple() {
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick apple, go back, hand over apple.",
    ]));
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    assert_eq!(
        rec.lines,
        [
            "<robot>: go to kitchen table, pick apple, go back, hand over apple.",
            "[1/4] go to kitchen table done",
            "[2/4] pick apple done",
            "[3/4] go back done",
            "[4/4] hand over apple done",
            "world: apple: kitchen table → user",
        ]
    );
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
    let prompt = &a.model().prompts[0];
    assert!(prompt.ends_with(
        "<history> none\n<user> bring me the apple\n<vision> apple: seen on kitchen table\n<feasibility> apple: 1\n<robot>:"
    ), "{prompt}");
    assert!(!a.awaiting_guidance());
}

#[test]
fn vision_failure_then_guidance_then_replan() {
    let mut a = agent(ScriptedModel::new([
        " cannot see pineapple.",
        " go to kitchen table, pick orange, go back, hand over orange.",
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
    assert!(a.awaiting_guidance());
    let out = a
        .handle("take the orange instead", &mut Recorder::default())
        .unwrap();
    assert!(matches!(out, Outcome::Done { .. }));
    assert_eq!(location(&a, "orange"), Location::At(SiteId::new("user")));
    let second = &a.model().prompts[1];
    assert!(second.contains(
        "<history> user: bring me the pineapple | robot: cannot see pineapple.\n<user> take the orange instead\n<vision> orange: seen on kitchen table\n"
    ), "{second}");
    assert!(!a.awaiting_guidance());
}

#[test]
fn hidden_object_found_with_guidance() {
    let mut a = agent(ScriptedModel::new([
        " cannot see chocolate bar.",
        " go to cabinet, open drawer, pick chocolate bar, go back, hand over chocolate bar.",
    ]));
    assert_eq!(
        a.handle("bring me the chocolate bar", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    let mut rec = Recorder::default();
    let out = a.handle("it is in the drawer", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{:?}", rec.lines);
    assert_eq!(
        location(&a, "chocolate bar"),
        Location::At(SiteId::new("user"))
    );
    assert!(
        a.model().prompts[1]
            .contains("<vision> chocolate bar: not seen; drawer: closed, in the cabinet\n")
    );
}

#[test]
fn put_the_banana_in_the_drawer() {
    let plan = " go to cabinet, open drawer, go to kitchen table, pick banana, go to cabinet, place banana in drawer, close drawer.";
    let mut a = agent(ScriptedModel::new([plan]));
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("put the banana in the drawer", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(
        location(&a, "banana"),
        Location::In(inteliplan::world::DrawerId::new("drawer"))
    );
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
    assert_eq!(
        rec.lines[1],
        "robot: I can't reach the cereal: it is 1.95 m up and my highest grasp is 1.48 m. What should I do?"
    );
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
    assert_eq!(
        a.handle("look again please", &mut rec).unwrap(),
        Outcome::GaveUp
    );
    assert!(rec.lines.last().unwrap().ends_with(
        "I could not do it after 2 rounds of guidance. What would you like me to do next?"
    ));
    assert!(!a.awaiting_guidance());
    // The third prompt carries the whole history of the request.
    assert!(a.model().prompts[2].contains(
        "<history> user: bring me the pineapple | robot: cannot see pineapple. | user: look in the kitchen | robot: cannot see pineapple.\n"
    ));

    let mut none = agent_with(
        ScriptedModel::new([" cannot see pineapple."]),
        AgentConfig {
            max_guidance_rounds: 0,
            ..AgentConfig::default()
        },
        &root().join("datasets/scenes/home.toml"),
    );
    assert_eq!(
        none.handle("bring me the pineapple", &mut Recorder::default())
            .unwrap(),
        Outcome::GaveUp
    );
}

#[test]
fn answers_outside_the_grammar_are_impossible() {
    // The scripted model is held to the same grammar the real model decodes under.
    for (line, answer) in [
        (
            "bring me the pineapple",
            " go to kitchen table, pick pineapple, go back, hand over pineapple.",
        ),
        ("bring me the apple", " cannot see apple."),
        ("bring me the apple", " go to kitchen table, pick apple."),
        (
            "bring me the apple",
            " go to kitchen table, pick banana, go back, hand over banana.",
        ),
        (
            "put the banana in the drawer",
            " go to kitchen table, pick banana, go to cabinet, place banana.",
        ),
        (
            "get me the cereal",
            " go to kitchen shelf, pick cereal, go back, hand over cereal.",
        ),
    ] {
        let mut a = agent(ScriptedModel::new([answer]));
        let before = a.world().symbolic();
        let err = a
            .handle(line, &mut Recorder::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("outside this turn's grammar"), "{line}: {err}");
        assert_eq!(a.world().symbolic(), before, "nothing moved");
    }
}

#[test]
fn lines_that_name_nothing_do_not_reach_the_model() {
    let mut a = agent(ScriptedModel::new(Vec::<String>::new()));
    let mut rec = Recorder::default();
    for line in [
        "hello",
        "",
        "   ",
        "¿qué tal? 🙂",
        "the the the",
        "\u{0}\u{7}",
    ] {
        assert_eq!(
            a.handle(line, &mut rec).unwrap(),
            Outcome::NotUnderstood,
            "{line:?}"
        );
    }
    assert!(a.model().prompts.is_empty());
    assert!(
        rec.lines[0].starts_with("robot: I don't know which object or place you mean in \"hello\"")
    );
}

#[test]
fn reset_restores_the_scene_and_forgets_the_task() {
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick apple, go back, hand over apple.",
        " cannot see pineapple.",
    ]));
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    a.handle("bring me the pineapple", &mut Recorder::default())
        .unwrap();
    assert!(a.awaiting_guidance());
    a.reset();
    assert!(!a.awaiting_guidance());
    assert_eq!(
        location(&a, "apple"),
        Location::On(SiteId::new("kitchen table"))
    );
}

#[test]
fn what_is_already_done_is_said_not_planned() {
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick apple, go back, hand over apple.",
    ]));
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("bring me the apple", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(rec.lines, ["robot: The apple is already with you."]);
    let mut rec = Recorder::default();
    a.handle("put the cookies on the coffee table", &mut rec)
        .unwrap();
    assert_eq!(
        rec.lines,
        ["robot: The cookies are already on the coffee table."]
    );
    assert_eq!(a.model().remaining(), 0);
}

#[test]
fn the_person_can_call_a_request_off() {
    let mut a = agent(ScriptedModel::new([" cannot see pineapple."]));
    a.handle("bring me the pineapple", &mut Recorder::default())
        .unwrap();
    let mut rec = Recorder::default();
    assert_eq!(a.handle("never mind", &mut rec).unwrap(), Outcome::Dropped);
    assert!(!a.awaiting_guidance());
    assert_eq!(
        rec.lines,
        ["robot: OK, I'll leave it. What else can I do for you?"]
    );
}

#[test]
fn what_is_in_the_hand_can_always_be_put_down() {
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick apple.",
        " go to kitchen counter, place apple, pick cola, go to user, hand over cola.",
    ]));
    assert!(matches!(
        a.handle("pick up the apple", &mut Recorder::default())
            .unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(location(&a, "apple"), Location::Held);
    let mut rec = Recorder::default();
    assert!(
        matches!(
            a.handle("bring me the cola", &mut rec).unwrap(),
            Outcome::Done { .. }
        ),
        "{:?}",
        rec.lines
    );
    assert_eq!(location(&a, "cola"), Location::At(SiteId::new("user")));
    assert_eq!(
        location(&a, "apple"),
        Location::On(SiteId::new("kitchen counter")),
        "{:?}",
        rec.lines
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
        &root().join("datasets/scenes/home.toml"),
    );
    let mut rec = Recorder::default();
    a.handle("bring me the pineapple", &mut rec).unwrap();
    for i in 0..rounds {
        a.handle(&format!("look in room number {i}"), &mut rec)
            .unwrap();
    }
    let last = a.model().prompts.last().unwrap();
    let history = last
        .rsplit("<history> ")
        .next()
        .unwrap()
        .split('\n')
        .next()
        .unwrap();
    // Cut to the budget at a round boundary, the newest rounds kept.
    assert!(history.len() <= 1200, "{}", history.len());
    assert!(
        history.starts_with("user: look in room number "),
        "{history}"
    );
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
        ScriptedModel::new([
            " go to kitchen table, pick apple, go back, hand over apple.",
            " cannot reach cereal.",
        ]),
        AgentConfig::default(),
        &root().join("datasets/scenes/home.toml"),
        "pr2",
    );
    let mut rec = Recorder::default();
    let out = a.handle("bring me the apple", &mut rec).unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{:?}", rec.lines);
    assert_eq!(location(&a, "apple"), Location::At(SiteId::new("user")));
    // F came from the PR2's own reachability graph: the feasibility line says 1 for the apple.
    assert!(
        a.model().prompts[0].contains("<feasibility> apple: 1\n"),
        "{}",
        a.model().prompts[0]
    );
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

/// Feasibility failure, per robot: the mug is behind the kettle; the robot says so, offers to move
/// the kettle, and "yes" (or "move the kettle first") gets a plan that moves it aside and fetches
/// the mug.
fn blocked_mug(robot: &str, guidance: &str) {
    let mut a = robot_agent(
        ScriptedModel::new([
            " cannot reach mug.",
            " go to kitchen counter, pick kettle, place kettle, pick mug, go back, hand over mug.",
        ]),
        AgentConfig::default(),
        &root().join("datasets/scenes/home.toml"),
        robot,
    );
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the mug", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(
        a.model().prompts[0].contains("<feasibility> mug: 0 (the kettle is in the way)\n"),
        "{}",
        a.model().prompts[0]
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: The mug is out of my reach behind the kettle. Should I move the kettle first?"
    );
    let out = a.handle(guidance, &mut rec).unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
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
            "{}",
            o.id
        );
    }
    // The second prompt carries the first round; the mug is still reported as blocked, and the
    // kettle is now part of the request.
    let p = &a.model().prompts[1];
    assert!(
        p.contains("<history> user: bring me the mug | robot: cannot reach mug.\n"),
        "{p}"
    );
    assert!(p.contains("kettle: 1"), "{p}");
}

#[test]
fn a_blocked_object_is_fetched_after_moving_what_is_in_the_way() {
    blocked_mug("hsr", "yes");
    blocked_mug("hsr", "move the kettle first");
    blocked_mug("pr2", "yes please");
}

#[test]
fn the_blocker_must_be_moved_before_the_blocked_object() {
    // A plan that picks the mug with the kettle still in front is not in the language.
    let mut a = agent(ScriptedModel::new([
        " cannot reach mug.",
        " go to kitchen counter, pick mug, go back, hand over mug.",
    ]));
    let mut rec = Recorder::default();
    a.handle("bring me the mug", &mut rec).unwrap();
    let e = a.handle("yes", &mut rec).unwrap_err().to_string();
    assert!(e.contains("outside this turn's grammar"), "{e}");
}

#[test]
fn a_lighting_fault_is_a_vision_failure_said_as_such() {
    let mut a = agent(ScriptedModel::new([
        " cannot see apple.",
        " go to kitchen table, pick apple, go back, hand over apple.",
    ]));
    a.fault("lighting").unwrap();
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the apple", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(a.model().prompts[0].contains("<vision> apple: not seen\n"));
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: My camera image is too dark: I can't see the apple. Where is it?"
    );
    // The person says where it is: the robot may go for it without seeing it.
    assert!(matches!(
        a.handle("on the kitchen table", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
}

/// The home with the robot starting in the corner behind the tall kitchen shelf, from where the
/// shelf hides the kitchen table.
fn behind_the_shelf() -> (tempfile::TempDir, std::path::PathBuf) {
    let text = std::fs::read_to_string(root().join("datasets/scenes/home.toml"))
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

#[test]
fn the_robot_looks_from_nearby_before_asking() {
    let (_dir, scene) = behind_the_shelf();
    let mut a = agent_with(
        ScriptedModel::new([" go to kitchen table, pick apple, go back, hand over apple."]),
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
        rec.lines[..3],
        [
            "robot: I can't see the apple from the corner; I'll look from the places nearby.",
            "[1/3] go to kitchen shelf done",
            "robot: There it is, seen from the kitchen shelf.",
        ]
    );
    // The model was told what the camera saw from there.
    assert!(a.model().prompts[0].contains("<vision> apple: seen on kitchen table\n"));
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
}

#[test]
fn what_cannot_be_found_nearby_is_asked_about_after_looking() {
    let mut a = agent(ScriptedModel::new([" cannot see chocolate bar."]));
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("bring me the chocolate bar", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(
        rec.lines.first().unwrap(),
        "robot: I can't see the chocolate bar from the user; I'll look from the places nearby."
    );
    assert!(
        rec.lines.contains(
            &"robot: Not there either (I looked from the sofa, the tv stand, the coffee table)."
                .to_string()
        ),
        "{:?}",
        rec.lines
    );
    assert_eq!(
        rec.lines.last().unwrap(),
        "robot: I can't see the chocolate bar. Where is it?"
    );
}

#[test]
fn a_step_that_fails_stops_the_plan_and_the_next_plan_starts_from_there() {
    // The PR2 does not fit beside the sofa: validation passes (symbolically the plan is fine),
    // the drive fails when planned, the plan stops with the apple in the hand.
    let mut a = robot_agent(
        ScriptedModel::new([
            " go to kitchen table, pick apple, go to sofa, place apple.",
            " go to coffee table, place apple.",
        ]),
        AgentConfig::default(),
        &root().join("datasets/scenes/home.toml"),
        "pr2",
    );
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("put the apple on the sofa", &mut rec).unwrap(),
        Outcome::NeedsGuidance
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
    assert!(a.history().iter().any(|h| h.text.contains("failed")));
    assert_eq!(a.handle("never mind", &mut rec).unwrap(), Outcome::Dropped);
    // A new request plans from the world as it is: the apple is already in the hand.
    let out = a
        .handle("put the apple on the coffee table", &mut rec)
        .unwrap();
    assert!(
        matches!(out, Outcome::Done { .. }),
        "{out:?} {:?}",
        rec.lines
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
        " go to coffee table, turn left.",
    ]));
    let yaw0 = a.world().robot.base.yaw_rad;
    let mut rec = Recorder::default();
    assert!(matches!(
        a.handle("turn around", &mut rec).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(rec.lines[1], "[1/1] turn around done");
    let turned = inteliplan::geometry::wrap_angle(a.world().robot.base.yaw_rad - yaw0);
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

    a.handle("look at the kettle", &mut Recorder::default())
        .unwrap();
    let w = a.world();
    let kettle = w.object(&ObjectId::new("kettle")).unwrap().position;
    let b = w.robot.base;
    let bearing = (kettle[1] - b.y_m).atan2(kettle[0] - b.x_m);
    assert!(inteliplan::geometry::wrap_angle(bearing - b.yaw_rad).abs() < 1e-9);
    // Looking is not fetching: the kettle stays where it is.
    assert_eq!(
        location(&a, "kettle"),
        Location::On(SiteId::new("kitchen counter"))
    );

    a.handle("go to the sofa", &mut Recorder::default())
        .unwrap();
    assert_eq!(a.world().robot.at, SiteId::new("sofa"));
    // Already there: said, and the model is not asked.
    let mut rec = Recorder::default();
    a.handle("go to the sofa", &mut rec).unwrap();
    assert_eq!(rec.lines, ["robot: I am already at the sofa."]);
    assert_eq!(a.model().prompts.len(), 3);

    let mut rec = Recorder::default();
    a.handle("turn left and go to the coffee table", &mut rec)
        .unwrap();
    assert_eq!(a.world().robot.at, SiteId::new("coffee table"));
    assert_eq!(a.model().remaining(), 0);
}

#[test]
fn a_turn_the_person_did_not_ask_for_is_not_in_the_plan_language() {
    // "bring me the apple" does not allow turning; "turn around" allows nothing but the turn.
    let mut a = agent(ScriptedModel::new([
        " turn left, go to kitchen table, pick apple, go back, hand over apple.",
    ]));
    assert!(
        a.handle("bring me the apple", &mut Recorder::default())
            .is_err()
    );
    let mut a = agent(ScriptedModel::new([" turn around, turn around."]));
    assert!(a.handle("turn around", &mut Recorder::default()).is_err());
    let mut a = agent(ScriptedModel::new([" go to kitchen counter, pick kettle."]));
    assert!(
        a.handle("look at the kettle", &mut Recorder::default())
            .is_err()
    );
}

#[test]
fn a_grasp_that_slips_is_tried_once_more() {
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick banana, go back, hand over banana.",
    ]));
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
        rec.lines[2..6],
        [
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
    let mut a = agent(ScriptedModel::new([
        " go to kitchen table, pick orange, go back, hand over orange.",
        " pick orange, go back, hand over orange.",
    ]));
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
    assert!(matches!(
        a.handle("try again", &mut Recorder::default()).unwrap(),
        Outcome::Done { .. }
    ));
    assert_eq!(location(&a, "orange"), Location::At(SiteId::new("user")));
}

#[test]
fn without_retries_a_slip_is_asked_about_at_once() {
    let mut a = agent_with(
        ScriptedModel::new([" go to kitchen table, pick banana, go back, hand over banana."]),
        AgentConfig {
            autonomous_retries: false,
            ..AgentConfig::default()
        },
        &root().join("datasets/scenes/home.toml"),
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
}

#[test]
fn guidance_can_change_where_the_object_goes() {
    let mut a = agent(ScriptedModel::new([
        " go to coffee table, pick cookies, go to sofa, place cookies.",
        " pick cookies, go to tv stand, place cookies.",
    ]));
    a.fault("slip cookies 2").unwrap();
    assert_eq!(
        a.handle("put the cookies on the sofa", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    let out = a
        .handle("put them on the tv stand instead", &mut Recorder::default())
        .unwrap();
    assert!(matches!(out, Outcome::Done { .. }), "{out:?}");
    assert_eq!(
        location(&a, "cookies"),
        Location::On(SiteId::new("tv stand"))
    );
}

#[test]
fn look_behind_you_turns_and_looks_again_but_reveals_nothing() {
    let mut a = agent(ScriptedModel::new([
        " cannot see apple.",
        " cannot see apple.",
    ]));
    a.fault("hide apple").unwrap();
    assert_eq!(
        a.handle("bring me the apple", &mut Recorder::default())
            .unwrap(),
        Outcome::NeedsGuidance
    );
    let yaw = a.world().robot.base.yaw_rad;
    let mut rec = Recorder::default();
    assert_eq!(
        a.handle("look behind you", &mut rec).unwrap(),
        Outcome::NeedsGuidance
    );
    assert_eq!(rec.lines[0], "[1/1] turn around done");
    assert!(
        (inteliplan::geometry::wrap_angle(a.world().robot.base.yaw_rad - yaw).abs()
            - std::f64::consts::PI)
            .abs()
            < 1e-9
    );
    // Guidance that says nothing of where the apple is does not let the robot go and get it
    // (it cannot know where the apple is): only "cannot see" was in the grammar.
    assert!(a.model().prompts[1].contains("<user> look behind you\n<vision> apple: not seen"));
}
