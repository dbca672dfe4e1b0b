//! Recording round trip: a session written to MCAP, read back, and replayed on a fresh agent
//! (the scripted test model answers the same), with no decision differing; a changed answer or a
//! changed scene is reported.

use crate::common;

use crate::common::{Recorder, agent_with, root};
use inteliplan::adapters::llm::ScriptedModel;
use inteliplan::adapters::recording::{self, Event, SessionInfo};
use inteliplan::agent::{AgentConfig, Outcome};
use inteliplan::front::replay;

const ANSWERS: [&str; 3] = [
    " apple to user.",
    " cannot see banana.",
    " banana is on kitchen table; banana to user.",
];

fn info() -> SessionInfo {
    common::session_info(5)
}

fn config() -> AgentConfig {
    AgentConfig {
        seed: 5,
        ..AgentConfig::default()
    }
}

/// Records the session the tests replay: a fetch, a hidden object found with guidance, a reset.
fn record(path: &std::path::Path) {
    let scene = root().join("datasets/scenes/home.toml");
    let mut a = agent_with(ScriptedModel::new(ANSWERS), config(), &scene);
    a.record_to(path, &info(), false).unwrap();
    let mut ev = Recorder::default();
    assert!(matches!(
        a.handle("bring me the apple", &mut ev).unwrap(),
        Outcome::Done { .. }
    ));
    a.fault("hide banana").unwrap();
    assert!(a.fault("hide unicorn").is_err());
    assert_eq!(
        a.handle("bring me the banana", &mut ev).unwrap(),
        Outcome::NeedsGuidance
    );
    assert!(matches!(
        a.handle("it is on the kitchen table", &mut ev).unwrap(),
        Outcome::Done { .. }
    ));
    a.reset();
    a.stop_recording().unwrap().unwrap();
}

#[test]
fn a_session_reads_back_and_replays_identically() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sessions/one.mcap");
    record(&path);

    let rec = recording::read(&path).unwrap();
    assert!(!rec.truncated);
    assert_eq!(rec.info, info());
    assert_eq!(rec.joint_names.len(), 8, "{:?}", rec.joint_names);
    let kinds: Vec<&str> = rec
        .events
        .iter()
        .map(|e| match e {
            Event::Turn(_) => "turn",
            Event::Fault(_) => "fault",
            Event::Reset => "reset",
        })
        .collect();
    assert_eq!(kinds, ["turn", "fault", "fault", "turn", "turn", "reset"]);
    let Event::Turn(first) = &rec.events[0] else {
        unreachable!()
    };
    assert_eq!(first.line, "bring me the apple");
    assert!(
        first
            .prompt
            .as_ref()
            .unwrap()
            .contains("<user> bring me the apple")
    );
    assert!(
        first
            .grammar
            .as_ref()
            .unwrap()
            .contains("\"apple to user\"")
    );
    assert_eq!(first.answer.as_ref().unwrap().text, ANSWERS[0]);
    assert!(!first.answer.as_ref().unwrap().pieces.is_empty());
    assert_eq!(first.validation, Some(recording::Validation::Passed));
    assert_eq!(first.steps.len(), 4);
    assert!(first.steps.iter().all(|s| s.error.is_none()));
    // The pick moved along the planned whole-body path; every configuration has all 8 joints.
    assert!(first.steps[1].trajectory.len() >= 2);
    assert!(
        first
            .steps
            .iter()
            .flat_map(|s| &s.trajectory)
            .all(|x| x.len() == 8)
    );
    assert_eq!(first.changes, ["apple: kitchen table → user"]);
    assert_eq!(first.outcome, "done");
    let Event::Turn(hidden) = &rec.events[3] else {
        unreachable!()
    };
    let banana = hidden
        .detections
        .iter()
        .find(|d| d.object.as_str() == "banana")
        .unwrap();
    assert!(banana.seen.is_none());
    assert_eq!(hidden.outcome, "needs guidance");
    // Before asking, it looked from the places nearby (three drives, recorded as steps).
    assert_eq!(hidden.said.len(), 3, "{:?}", hidden.said);
    assert_eq!(hidden.said[2], "I can't see the banana. Where is it?");
    assert_eq!(hidden.steps.len(), 3);
    assert!(hidden.steps[0].step.ends_with("(looking for the banana)"));
    assert!(hidden.steps.iter().all(|s| s.trajectory.len() > 2));

    // The same answers on a fresh agent: nothing differs.
    let scene = root().join("datasets/scenes/home.toml");
    let mut again = agent_with(ScriptedModel::new(ANSWERS), config(), &scene);
    let mut seen = Vec::new();
    let report = replay::replay(&rec, &mut again, &mut |n, t, d| {
        seen.push((n, t.line.clone(), d.len()))
    });
    assert_eq!(report.differences, [], "{report:?}");
    assert_eq!((report.turns, report.faults, report.resets), (3, 2, 1));
    assert_eq!(seen.len(), 3);

    // Another model's answer is a different decision, and so is everything that follows from it.
    let other = [
        " apple to user.",
        " banana is on kitchen table; banana to user.",
        " nothing.",
    ];
    let mut changed = agent_with(ScriptedModel::new(other), config(), &scene);
    let report = replay::replay(&rec, &mut changed, &mut |_, _, _| {});
    let whats: Vec<(usize, &str)> = report
        .differences
        .iter()
        .map(|d| (d.turn, d.what))
        .collect();
    assert!(whats.contains(&(2, "answer")), "{whats:?}");
    assert!(whats.contains(&(2, "outcome")), "{whats:?}");
    assert!(!whats.iter().any(|(t, _)| *t == 1), "turn 1 is the same");

    // A different camera seed measures different positions: a vision decision differs.
    let mut noisy = agent_with(
        ScriptedModel::new(ANSWERS),
        AgentConfig {
            seed: 6,
            ..AgentConfig::default()
        },
        &scene,
    );
    let report = replay::replay(&rec, &mut noisy, &mut |_, _, _| {});
    assert!(
        report
            .differences
            .iter()
            .any(|d| d.turn == 1 && d.what == "vision"),
        "{report:?}"
    );
}

#[test]
fn cut_off_and_foreign_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.mcap");
    record(&path);
    let bytes = std::fs::read(&path).unwrap();

    // A session killed mid-way: what was flushed is still read.
    let cut = dir.path().join("cut.mcap");
    let full = recording::read(&path).unwrap();
    let mut best = 0;
    for frac in [0.5, 0.7, 0.9] {
        std::fs::write(&cut, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
        if let Ok(r) = recording::read(&cut) {
            assert!(r.truncated);
            assert!(r.events.len() <= full.events.len());
            assert_eq!(r.events[..], full.events[..r.events.len()]);
            best = best.max(r.events.len());
        }
    }
    assert!(best >= 1, "a cut file keeps its first turns");

    let text = dir.path().join("notes.mcap");
    std::fs::write(&text, "hello").unwrap();
    let e = recording::read(&text).unwrap_err().to_string();
    assert!(
        e.contains("notes.mcap") && e.contains("not an inteliplan recording"),
        "{e}"
    );
    let e = recording::read(&dir.path().join("missing.mcap"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cannot read recording") && e.contains("missing.mcap"),
        "{e}"
    );
}

/// A recording never overwrites: an existing file is refused (and left as it was) unless the
/// person says to replace it, and a file another session is recording to is refused always.
#[test]
fn recordings_never_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let scene = root().join("datasets/scenes/home.toml");
    let precious = dir.path().join("notes.txt");
    std::fs::write(&precious, "keep me").unwrap();
    let mut a = agent_with(ScriptedModel::new(ANSWERS), config(), &scene);
    let err = a.record_to(&precious, &info(), false).unwrap_err();
    assert!(
        matches!(err, recording::RecordingError::Exists { .. }),
        "{err}"
    );
    assert!(err.to_string().contains("--force"), "{err}");
    assert_eq!(std::fs::read_to_string(&precious).unwrap(), "keep me");

    // Two sessions, one path: the second is refused, with or without replacing.
    let shared = dir.path().join("shared.mcap");
    a.record_to(&shared, &info(), false).unwrap();
    let mut b = agent_with(ScriptedModel::new(ANSWERS), config(), &scene);
    assert!(matches!(
        b.record_to(&shared, &info(), false).unwrap_err(),
        recording::RecordingError::Exists { .. }
    ));
    let err = b.record_to(&shared, &info(), true).unwrap_err();
    assert!(
        matches!(err, recording::RecordingError::InUse { .. }),
        "{err}"
    );
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    a.stop_recording().unwrap().unwrap();
    let first = recording::read(&shared).unwrap();
    assert!(first.events.iter().any(|e| matches!(e, Event::Turn(_))));

    // Told to replace it (`--force`, `/record! FILE`), once nobody records to it.
    b.record_to(&shared, &info(), true).unwrap();
    b.stop_recording().unwrap().unwrap();
    let replaced = recording::read(&shared).unwrap();
    assert!(!replaced.events.iter().any(|e| matches!(e, Event::Turn(_))));
}

/// Stops the plan once step `after` is done, as Ctrl-C between two steps does.
struct StopAfterStep {
    after: usize,
    cancel: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl inteliplan::agent::Events for StopAfterStep {
    fn robot_text(&mut self, _: &str) {}
    fn robot_done(&mut self, _: &inteliplan::adapters::llm::Generation) {}
    fn step(
        &mut self,
        index: usize,
        _: usize,
        _: &inteliplan::domain::skills::Step,
        _: &Result<(), inteliplan::adapters::bridge::ExecError>,
    ) {
        if index == self.after {
            self.cancel.store(true, std::sync::atomic::Ordering::SeqCst);
        }
    }
    fn world_changed(&mut self, _: &[inteliplan::domain::world::Change]) {}
    fn say(&mut self, _: &str) {}
}

/// A turn the person cancelled, while the model answered or between two steps of the plan, is
/// cancelled at the same point by replay, so the turns after it replay the same too.
#[test]
fn cancelled_turns_replay_the_same() {
    let answers = [
        " apple to user.",
        " apple to user.",
        " banana to user.",
        " banana to user.",
    ];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cancelled.mcap");
    let scene = root().join("datasets/scenes/home.toml");
    let mut a = agent_with(ScriptedModel::new(answers), config(), &scene);
    let cancel = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    a.set_cancel_flag(cancel.clone());
    a.record_to(&path, &info(), false).unwrap();
    // Ctrl-C three words into the answer: nothing ran.
    use inteliplan::adapters::llm::LanguageModel;
    a.model_mut().cancel_after(3);
    assert_eq!(
        a.handle("bring me the apple", &mut Recorder::default())
            .unwrap(),
        Outcome::Cancelled
    );
    assert!(matches!(
        a.handle("bring me the apple", &mut Recorder::default())
            .unwrap(),
        Outcome::Done { .. }
    ));
    // Ctrl-C after the banana was picked: it stays in the hand.
    let mut stop = StopAfterStep {
        after: 2,
        cancel: cancel.clone(),
    };
    assert_eq!(
        a.handle("bring me the banana", &mut stop).unwrap(),
        Outcome::Cancelled
    );
    assert!(matches!(
        a.handle("bring me the banana", &mut Recorder::default())
            .unwrap(),
        Outcome::Done { .. }
    ));
    a.stop_recording().unwrap().unwrap();

    let rec = recording::read(&path).unwrap();
    let turns: Vec<_> = rec
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Turn(t) => Some(t),
            _ => None,
        })
        .collect();
    assert_eq!(turns.len(), 4);
    let first = turns[0].answer.as_ref().unwrap();
    assert!(first.cancelled && first.text == " apple to ", "{first:?}");
    assert!(turns[0].steps.is_empty());
    assert_eq!(turns[2].steps.len(), 2);
    assert_eq!(turns[2].outcome, "cancelled");

    let mut again = agent_with(ScriptedModel::new(answers), config(), &scene);
    let report = replay::replay(&rec, &mut again, &mut |_, _, _| {});
    assert_eq!(report.turns, 4);
    assert!(
        report.differences.is_empty(),
        "{}",
        report
            .differences
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("\n")
    );
}

/// Every message of every channel validates against the JSON schema its channel carries (derived
/// from the type the message is written from), and the check rejects a message that does not
/// match (a field of another type, a field missing, a scene shape without its pose).
#[test]
fn every_recorded_message_validates_against_its_schema() {
    use std::collections::BTreeMap;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("one.mcap");
    record(&path);
    let bytes = std::fs::read(&path).unwrap();
    let mut validators: BTreeMap<String, jsonschema::Validator> = BTreeMap::new();
    let mut first: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.clone();
        let schema = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        assert_eq!(schema.encoding, "jsonschema", "{topic}");
        let validator = validators.entry(topic.clone()).or_insert_with(|| {
            let s: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
            jsonschema::validator_for(&s)
                .unwrap_or_else(|e| panic!("{topic}: the schema does not compile: {e}"))
        });
        let message: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if let Err(e) = validator.validate(&message) {
            panic!("{topic} message {}: {e}", counts.get(&topic).unwrap_or(&0));
        }
        first.entry(topic.clone()).or_insert(message);
        *counts.entry(topic).or_default() += 1;
    }
    let topics: Vec<&str> = counts.keys().map(String::as_str).collect();
    assert_eq!(
        topics,
        [
            "/conversation",
            "/fault",
            "/reset",
            "/robot/joints",
            "/scene",
            "/session",
            "/turn",
            "/world"
        ],
        "{counts:?}"
    );
    let turn = &validators["/turn"];
    let mut bad = first["/turn"].clone();
    bad["outcome"] = serde_json::json!(3);
    assert!(!turn.is_valid(&bad), "a number for the outcome validated");
    let mut bad = first["/turn"].clone();
    bad.as_object_mut().unwrap().remove("line");
    assert!(!turn.is_valid(&bad), "a turn without its line validated");
    let mut bad = first["/scene"].clone();
    let cube = &mut bad["entities"][0]["cubes"][0];
    cube.as_object_mut().unwrap().remove("pose");
    assert!(
        !validators["/scene"].is_valid(&bad),
        "a cube without its pose validated"
    );
    let mut bad = first["/session"].clone();
    bad["joint_names"] = serde_json::json!("base_x");
    assert!(!validators["/session"].is_valid(&bad));
}
