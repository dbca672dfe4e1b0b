//! Replay: re-runs a recorded session's lines, faults and resets on the current build and
//! reports every decision that differs from the recording.
//!
//! A decision is what the robot concluded in a turn: what it saw, what it judged reachable, what
//! it was told (the prompt), what it answered, whether the plan passed validation, each step and
//! how it ended, what it said, and what changed in the world. With the same build, scene, model
//! and seed nothing differs. Must not print.

use crate::adapters::llm::LanguageModel;
use crate::adapters::recording::{Event, Recording, TurnRecord};
use crate::agent::{Agent, Silent};

/// One decision that came out differently.
#[derive(Debug, Clone, PartialEq)]
pub struct Difference {
    /// 1-based number of the turn in the recording.
    pub turn: usize,
    pub line: String,
    pub what: &'static str,
    pub recorded: String,
    pub now: String,
}

impl std::fmt::Display for Difference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "turn {} \"{}\": {} differs\n    recorded: {}\n    now:      {}",
            self.turn, self.line, self.what, self.recorded, self.now
        )
    }
}

/// What a replay found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayReport {
    pub turns: usize,
    pub faults: usize,
    pub resets: usize,
    pub differences: Vec<Difference>,
}

/// Re-runs `recording` on `agent` (built from the recording's session info). `on_turn` is told
/// about each turn as it is compared.
pub fn replay<M: LanguageModel>(
    recording: &Recording,
    agent: &mut Agent<M>,
    on_turn: &mut dyn FnMut(usize, &TurnRecord, &[Difference]),
) -> ReplayReport {
    let mut report = ReplayReport::default();
    for event in &recording.events {
        match event {
            Event::Turn(recorded) => {
                report.turns += 1;
                // A turn the person cancelled is cancelled at the same point again.
                agent.cancel_next_turn_as(recorded);
                // Errors are part of the record (its outcome); they are compared like the rest.
                let _ = agent.handle(&recorded.line, &mut Silent);
                let found = compare(report.turns, recorded, agent.last_turn());
                on_turn(report.turns, recorded, &found);
                report.differences.extend(found);
            }
            Event::Fault(f) => {
                report.faults += 1;
                let now = agent.fault(&f.command);
                if now != f.result {
                    report.differences.push(Difference {
                        turn: report.turns,
                        line: format!("/fault {}", f.command),
                        what: "fault",
                        recorded: format!("{:?}", f.result),
                        now: format!("{now:?}"),
                    });
                }
            }
            Event::Reset => {
                report.resets += 1;
                agent.reset();
            }
        }
    }
    report
}

/// The decisions of two records of the same line that differ. Timings are not decisions.
pub fn compare(turn: usize, recorded: &TurnRecord, now: &TurnRecord) -> Vec<Difference> {
    let mut out = Vec::new();
    let mut check = |what: &'static str, a: String, b: String| {
        if a != b {
            out.push(Difference {
                turn,
                line: recorded.line.clone(),
                what,
                recorded: a,
                now: b,
            });
        }
    };
    check("vision", json(&recorded.detections), json(&now.detections));
    check(
        "feasibility",
        json(&recorded.feasibility),
        json(&now.feasibility),
    );
    check("prompt", json(&recorded.prompt), json(&now.prompt));
    check("grammar", json(&recorded.grammar), json(&now.grammar));
    check(
        "answer",
        json(&recorded.answer.as_ref().map(|a| &a.text)),
        json(&now.answer.as_ref().map(|a| &a.text)),
    );
    check("reply", json(&recorded.reply), json(&now.reply));
    check(
        "validation",
        json(&recorded.validation),
        json(&now.validation),
    );
    check("steps", json(&recorded.steps), json(&now.steps));
    check("said", json(&recorded.said), json(&now.said));
    check("world changes", json(&recorded.changes), json(&now.changes));
    check("outcome", recorded.outcome.clone(), now.outcome.clone());
    out
}

/// A value as one line of JSON (floats round-trip exactly).
fn json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|e| format!("<{e}>"))
}
