//! Dialogue scripts: conversations written by hand, with what should happen at each turn, run on
//! the real pipeline (scene, robot, camera, motion planner, simulation, validator).
//!
//! The format is plain text, one item per line:
//!
//! ```text
//! # comments and blank lines are ignored
//! scene: datasets/scenes/home.toml     (header lines come before the first turn; all optional)
//! robot: pr2
//! seed: 3
//! retries: off                          (autonomous retries, on by default)
//! max guidance: 1
//! scoring: accuracy                     (count expectations instead of failing on them)
//!
//! fault: hide chocolate bar             (a fault command, as /fault takes it)
//! user: bring me the chocolate bar      (a line typed by the person: a request or guidance)
//! answer: cannot see chocolate bar.     (what the model answers this turn: a scripted test
//!                                        double; without answer lines the real model answers)
//! expect: failure vision
//! expect: says I can't see the chocolate bar
//! user: it is in the drawer
//! expect: plan contains open drawer
//! expect: chocolate bar at user
//! expect: drawer open
//! expect: holding nothing
//! expect: guidance rounds 1
//! reset                                 (reload the scene, forget the talk)
//! ```
//!
//! Expectations: `plan` (any plan), `plan STEPS` (exactly these steps), `plan contains STEP`,
//! `failure [vision|feasibility|validation|execution]`, `question` (the robot asked for
//! guidance), `outcome done|needs guidance|gave up|not understood|dropped|cancelled`,
//! `says TEXT` (part of something the robot said), `OBJECT at|on PLACE`, `OBJECT in DRAWER`,
//! `OBJECT held`, `DRAWER open|closed`, `holding nothing|OBJECT`, `robot at PLACE`,
//! `guidance rounds N` (guidance lines the request took so far). Errors name the file and line.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::adapters::bridge::ExecError;
use crate::adapters::llm::{Generation, LanguageModel, LlmError, ScriptedModel};
use crate::adapters::recording::Validation;
use crate::agent::{Agent, AgentConfig, AgentError, Events, Outcome};
use crate::domain::prompt::PromptBook;
use crate::domain::skills::Step;
use crate::domain::world::{Change, Condition, World};
use crate::front::session::{Session, SessionBuilder};

/// A problem with a script file, naming the file and line.
#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Syntax {
        path: String,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Setup { path: String, message: String },
}

/// A parsed script.
#[derive(Debug, Clone)]
pub struct Script {
    pub path: PathBuf,
    pub scene: Option<PathBuf>,
    pub robot: String,
    pub seed: u64,
    pub retries: bool,
    pub max_guidance: usize,
    /// Expectations are scored (accuracy), not failures.
    pub scoring: bool,
    pub items: Vec<Item>,
}

#[derive(Debug, Clone)]
pub enum Item {
    Turn(ScriptTurn),
    Fault { line: usize, command: String },
    Reset { line: usize },
}

#[derive(Debug, Clone)]
pub struct ScriptTurn {
    pub line: usize,
    pub text: String,
    /// The scripted model's answer for this turn (after `<robot>:`).
    pub answer: Option<(usize, String)>,
    pub expects: Vec<(usize, Expect)>,
}

/// What a turn should end with.
#[derive(Debug, Clone, PartialEq)]
pub enum Expect {
    Plan(Option<String>),
    PlanContains(String),
    Failure(Option<String>),
    Question,
    Outcome(String),
    Says(String),
    /// A condition on the world (`apple at user`, `drawer open`, `some fruit on table`);
    /// resolved against the scene when the turn is judged.
    World(Condition),
    GuidanceRounds(usize),
}

impl std::fmt::Display for Expect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Plan(None) => f.write_str("plan"),
            Self::Plan(Some(p)) => write!(f, "plan {p}"),
            Self::PlanContains(s) => write!(f, "plan contains {s}"),
            Self::Failure(None) => f.write_str("failure"),
            Self::Failure(Some(k)) => write!(f, "failure {k}"),
            Self::Question => f.write_str("question"),
            Self::Outcome(o) => write!(f, "outcome {o}"),
            Self::Says(s) => write!(f, "says {s}"),
            Self::World(c) => write!(f, "{c}"),
            Self::GuidanceRounds(n) => write!(f, "guidance rounds {n}"),
        }
    }
}

const FAILURE_KINDS: &[&str] = &["vision", "feasibility", "validation", "execution"];
const OUTCOMES: &[&str] = &[
    "done",
    "needs guidance",
    "gave up",
    "cancelled",
    "not understood",
    "dropped",
];

impl Script {
    pub fn load(path: &Path) -> Result<Script, ScriptError> {
        let text = std::fs::read_to_string(path).map_err(|source| ScriptError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses a script's text; `path` names it in errors. Names in expectations are checked
    /// when the script runs (against its scene).
    pub fn parse(text: &str, path: &Path) -> Result<Script, ScriptError> {
        let mut s = Script {
            path: path.to_path_buf(),
            scene: None,
            robot: "hsr".into(),
            seed: 0,
            retries: true,
            max_guidance: AgentConfig::default().max_guidance_rounds,
            scoring: false,
            items: Vec::new(),
        };
        let err = |line: usize, message: String| ScriptError::Syntax {
            path: path.display().to_string(),
            line,
            message,
        };
        for (i, raw) in text.lines().enumerate() {
            let n = i + 1;
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if line == "reset" {
                s.items.push(Item::Reset { line: n });
                continue;
            }
            let Some((key, value)) = line.split_once(':') else {
                return Err(err(
                    n,
                    format!(
                        "\"{line}\" is not \"key: value\" (user:, answer:, expect:, fault:, or a header such as scene:)"
                    ),
                ));
            };
            let key = key.trim().to_lowercase();
            let value = value.trim();
            let started = s.items.iter().any(|i| matches!(i, Item::Turn(_)));
            let header = |what: &str| {
                if started {
                    Err(err(
                        n,
                        format!("\"{what}:\" belongs before the first user line"),
                    ))
                } else {
                    Ok(())
                }
            };
            match key.as_str() {
                "scene" => {
                    header("scene")?;
                    s.scene = Some(PathBuf::from(value));
                }
                "robot" => {
                    header("robot")?;
                    s.robot = value.to_string();
                }
                "seed" => {
                    header("seed")?;
                    s.seed = value
                        .parse()
                        .map_err(|_| err(n, format!("seed \"{value}\" is not a whole number")))?;
                }
                "retries" => {
                    header("retries")?;
                    s.retries = on_off(value)
                        .ok_or_else(|| err(n, format!("retries \"{value}\" is not on or off")))?;
                }
                "max guidance" => {
                    header("max guidance")?;
                    s.max_guidance = value.parse().map_err(|_| {
                        err(n, format!("max guidance \"{value}\" is not a whole number"))
                    })?;
                }
                "scoring" => {
                    header("scoring")?;
                    s.scoring = match value {
                        "accuracy" => true,
                        "strict" => false,
                        _ => {
                            return Err(err(
                                n,
                                format!("scoring \"{value}\" is not accuracy or strict"),
                            ));
                        }
                    };
                }
                "user" | "you" | "guide" => {
                    if value.is_empty() {
                        return Err(err(n, "an empty user line".into()));
                    }
                    s.items.push(Item::Turn(ScriptTurn {
                        line: n,
                        text: value.to_string(),
                        answer: None,
                        expects: Vec::new(),
                    }));
                }
                "answer" => {
                    let Some(Item::Turn(t)) = s.items.last_mut() else {
                        return Err(err(n, "an answer must follow a user line".into()));
                    };
                    if t.answer.is_some() {
                        return Err(err(n, "this turn already has an answer".into()));
                    }
                    let mut a = value.to_string();
                    if !a.ends_with(['.', '?']) {
                        a.push('.');
                    }
                    t.answer = Some((n, format!(" {a}")));
                }
                "expect" => {
                    let Some(Item::Turn(t)) = s.items.last_mut() else {
                        return Err(err(n, "an expectation must follow a user line".into()));
                    };
                    let e = parse_expect(value).map_err(|m| err(n, m))?;
                    t.expects.push((n, e));
                }
                "fault" => s.items.push(Item::Fault {
                    line: n,
                    command: value.to_string(),
                }),
                other => {
                    return Err(err(
                        n,
                        format!(
                            "unknown key \"{other}\"; a line is one of user:, answer:, expect:, fault:, reset, or a header (scene:, robot:, seed:, retries:, max guidance:, scoring:)"
                        ),
                    ));
                }
            }
        }
        if !s.items.iter().any(|i| matches!(i, Item::Turn(_))) {
            return Err(ScriptError::Setup {
                path: path.display().to_string(),
                message: "the script has no user line".into(),
            });
        }
        Ok(s)
    }

    /// Whether the script gives the model's answers (it then runs on the scripted test double).
    pub fn has_answers(&self) -> bool {
        self.items
            .iter()
            .any(|i| matches!(i, Item::Turn(t) if t.answer.is_some()))
    }
}

fn on_off(v: &str) -> Option<bool> {
    match v {
        "on" | "yes" | "true" => Some(true),
        "off" | "no" | "false" => Some(false),
        _ => None,
    }
}

/// Parses what follows `expect:`. World predicates keep their names as text until the scene is
/// known (`Located` holds an unresolved `On` placeholder, resolved by `resolve`).
fn parse_expect(v: &str) -> Result<Expect, String> {
    let words: Vec<&str> = v.split_whitespace().collect();
    let rest = |k: usize| words[k..].join(" ");
    Ok(match words.as_slice() {
        [] => return Err("an empty expectation".into()),
        ["plan"] => Expect::Plan(None),
        ["plan", "contains", ..] if words.len() > 2 => Expect::PlanContains(rest(2)),
        ["plan", ..] => Expect::Plan(Some(rest(1).trim_end_matches('.').to_string())),
        ["failure"] => Expect::Failure(None),
        ["failure", kind] if FAILURE_KINDS.contains(kind) => {
            Expect::Failure(Some(kind.to_string()))
        }
        ["failure", other @ ..] => {
            return Err(format!(
                "failure \"{}\" is not one of {}",
                other.join(" "),
                FAILURE_KINDS.join(", ")
            ));
        }
        ["question"] => Expect::Question,
        ["outcome", ..] => {
            let o = rest(1);
            if !OUTCOMES.contains(&o.as_str()) {
                return Err(format!(
                    "outcome \"{o}\" is not one of {}",
                    OUTCOMES.join(", ")
                ));
            }
            Expect::Outcome(o)
        }
        ["says", ..] if words.len() > 1 => Expect::Says(rest(1)),
        ["guidance", "rounds", n] => Expect::GuidanceRounds(
            n.parse()
                .map_err(|_| format!("guidance rounds \"{n}\" is not a whole number"))?,
        ),
        _ => Condition::parse(v).map(Expect::World).ok_or_else(|| {
            format!(
                "\"{v}\" is not an expectation (plan, failure, question, outcome, says, guidance rounds, or a condition: {})",
                crate::domain::world::CONDITION_FORMS
            )
        })?,
    })
}

/// Checks that an expectation names things the scene has, and returns it with `in` read as
/// the scene means it (a drawer, or an open-top container).
fn resolve(e: &Expect, world: &World) -> Result<Expect, String> {
    match e {
        Expect::World(c) => c.resolve(world).map(Expect::World),
        _ => Ok(e.clone()),
    }
}

/// One expectation's verdict.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub line: usize,
    pub expected: String,
    pub got: String,
    pub ok: bool,
}

/// What one user line did, and how its expectations fared.
#[derive(Debug, Clone, Default)]
pub struct TurnResult {
    pub line: usize,
    pub text: String,
    /// What was printed, as the REPL prints it when piped.
    pub transcript: Vec<String>,
    pub checks: Vec<Check>,
    /// The turn could not run (the model erred, a scripted answer was off the grammar, …).
    pub error: Option<String>,
}

/// A script's run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub path: PathBuf,
    pub scoring: bool,
    pub turns: Vec<TurnResult>,
    /// Fault commands that were refused, with their line.
    pub fault_errors: Vec<(usize, String)>,
}

impl Report {
    pub fn checks(&self) -> impl Iterator<Item = &Check> {
        self.turns.iter().flat_map(|t| t.checks.iter())
    }

    /// Every expectation met, no turn erred, every fault taken.
    pub fn passed(&self) -> bool {
        self.errors() == 0 && (self.scoring || self.checks().all(|c| c.ok))
    }

    pub fn errors(&self) -> usize {
        self.turns.iter().filter(|t| t.error.is_some()).count() + self.fault_errors.len()
    }

    /// (met, all) expectations.
    pub fn score(&self) -> (usize, usize) {
        (
            self.checks().filter(|c| c.ok).count(),
            self.checks().count(),
        )
    }

    /// The report as text: each turn with pass/fail, and a diff for what failed.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let path = self.path.display();
        for (line, e) in &self.fault_errors {
            let _ = writeln!(out, "{path}:{line}: fault refused: {e}");
        }
        for t in &self.turns {
            let failed = t.error.is_some() || t.checks.iter().any(|c| !c.ok);
            let mark = match (failed, self.scoring) {
                (false, _) => "ok",
                (true, true) if t.error.is_none() => "miss",
                _ => "FAIL",
            };
            let _ = writeln!(out, "{path}:{}: {mark}  user: {}", t.line, t.text);
            if failed {
                for l in &t.transcript {
                    let _ = writeln!(out, "    | {l}");
                }
            }
            if let Some(e) = &t.error {
                let _ = writeln!(out, "    error: {e}");
            }
            for c in t.checks.iter().filter(|c| !c.ok) {
                let _ = writeln!(
                    out,
                    "    {path}:{}: expected {}\n    {:w$}       got {}",
                    c.line,
                    c.expected,
                    "",
                    c.got,
                    w = path.to_string().len() + c.line.to_string().len() + 2
                );
            }
        }
        let (met, all) = self.score();
        let _ = writeln!(
            out,
            "{path}: {} turns, {met}/{all} expectations met{}",
            self.turns.len(),
            if self.errors() > 0 {
                format!(", {} errors", self.errors())
            } else {
                String::new()
            }
        );
        out
    }
}

/// Collects what a turn prints, as the REPL prints it when piped.
#[derive(Default)]
struct Transcript {
    answer: String,
    lines: Vec<String>,
}

impl Events for Transcript {
    fn robot_text(&mut self, text: &str) {
        self.answer.push_str(text);
    }
    fn robot_done(&mut self, _generation: &Generation) {
        self.lines.push(format!("<robot>:{}", self.answer));
        self.answer.clear();
    }
    fn step(&mut self, index: usize, total: usize, step: &Step, result: &Result<(), ExecError>) {
        self.lines.push(match result {
            Ok(()) => format!("  [{index}/{total}] {step} … done"),
            Err(e) => format!("  [{index}/{total}] {step} … failed: {e}"),
        });
    }
    fn world_changed(&mut self, changes: &[Change]) {
        for c in changes {
            self.lines.push(format!("  world: {c}"));
        }
    }
    fn say(&mut self, text: &str) {
        self.lines.push(format!("robot: {text}"));
    }
}

/// What a script needs besides itself: where the repository's data is.
pub struct Setup<'a> {
    /// The folder holding `robots/`, `prompts/`, `datasets/`.
    pub root: &'a Path,
    /// The prompt set turns are rendered with (the real model's adapter's, else the prompted one).
    pub prompt_set: &'a str,
    /// Where the simulator runs when it is another process over ROS 2 (`inteliplan sim
    /// --ros2`); `None`: in this process. Each script stages its scene in it.
    pub ros2: Option<crate::adapters::ros2::Endpoint>,
}

impl<'a> Setup<'a> {
    /// The prompted model's prompt set.
    pub fn new(root: &'a Path) -> Setup<'a> {
        Setup {
            root,
            prompt_set: crate::domain::prompt::DEFAULT_SET,
            ros2: None,
        }
    }

    fn scene_path(&self, script: &Script) -> PathBuf {
        match &script.scene {
            None => self.root.join("datasets/scenes/home.toml"),
            Some(p) if p.is_absolute() => p.clone(),
            Some(p) => {
                // Next to the script first, else from the repository's root.
                let beside = script.path.parent().map(|d| d.join(p));
                match beside {
                    Some(b) if b.is_file() => b,
                    _ => self.root.join(p),
                }
            }
        }
    }

    /// Loads what `script` runs in (robot, scene, prompts) without a model: a script that
    /// cannot run is told before a model is loaded for it.
    pub fn check(&self, script: &Script) -> Result<(), ScriptError> {
        self.parts(script).map(|_| ())
    }

    fn parts(&self, script: &Script) -> Result<(Session, PromptBook), ScriptError> {
        let fail = |message: String| ScriptError::Setup {
            path: script.path.display().to_string(),
            message,
        };
        let session = SessionBuilder::new(self.root, &script.robot)
            .scene(Some(&self.scene_path(script)))
            .load()
            .map_err(|e| fail(format!("{e:#}")))?;
        let prompts = PromptBook::load_set(&self.root.join("prompts"), self.prompt_set)
            .map_err(|e| fail(e.to_string()))?;
        Ok((session, prompts))
    }

    /// An agent for `script` on `model`.
    pub fn agent<M: LanguageModel>(
        &self,
        script: &Script,
        model: M,
    ) -> Result<Agent<M>, ScriptError> {
        let (session, prompts) = self.parts(script)?;
        let config = AgentConfig {
            max_guidance_rounds: script.max_guidance,
            seed: script.seed,
            autonomous_retries: script.retries,
        };
        let planner = session.planner();
        let Some(endpoint) = &self.ros2 else {
            return Ok(session.agent(model, prompts, config, planner));
        };
        let link = crate::adapters::ros2::Ros2Link::connect_simulation(
            &session.robot,
            endpoint,
            script.seed,
        )
        .map_err(|message| ScriptError::Setup {
            path: script.path.display().to_string(),
            message,
        })?;
        let mut agent = session.agent_on(model, prompts, config, planner, Box::new(link));
        // The simulator's world becomes the script's scene, as it starts in process.
        agent.reset();
        Ok(agent)
    }
}

/// Runs a script whose answers it gives itself, on the scripted test double (each turn's model
/// call gets that turn's `answer:`).
pub fn run_scripted(script: &Script, setup: &Setup<'_>) -> Result<Report, ScriptError> {
    let mut agent = setup.agent(script, ScriptedModel::new(Vec::<String>::new()))?;
    Ok(run_turns(
        script,
        &mut agent,
        &mut |agent, turn| {
            *agent.model_mut() = ScriptedModel::new(turn.answer.iter().map(|(_, a)| a.clone()));
        },
        &mut |agent, turn| match (&turn.answer, agent.model().prompts.is_empty()) {
            (Some((line, _)), true) => Some(format!(
                "the answer at line {line} was not used: the robot did not ask the model this turn"
            )),
            _ => None,
        },
    ))
}

/// Runs a script on a real model (answer lines are refused: they belong to scripted runs).
pub fn run_on<M: LanguageModel>(
    script: &Script,
    setup: &Setup<'_>,
    model: M,
) -> Result<(Report, M), ScriptError> {
    if let Some((line, _)) = script.items.iter().find_map(|i| match i {
        Item::Turn(t) => t.answer.clone(),
        _ => None,
    }) {
        return Err(ScriptError::Syntax {
            path: script.path.display().to_string(),
            line,
            message: "answer lines script the model; this run uses a real model".into(),
        });
    }
    let mut agent = setup.agent(script, model)?;
    let report = run_turns(script, &mut agent, &mut |_, _| {}, &mut |_, _| None);
    Ok((report, agent.into_model()))
}

fn run_turns<M: LanguageModel>(
    script: &Script,
    agent: &mut Agent<M>,
    before: &mut dyn FnMut(&mut Agent<M>, &ScriptTurn),
    after: &mut dyn FnMut(&Agent<M>, &ScriptTurn) -> Option<String>,
) -> Report {
    let mut report = Report {
        path: script.path.clone(),
        scoring: script.scoring,
        ..Report::default()
    };
    let mut rounds = 0;
    for item in &script.items {
        let turn = match item {
            Item::Fault { line, command } => {
                if let Err(e) = agent.fault(command) {
                    report.fault_errors.push((*line, e));
                }
                continue;
            }
            Item::Reset { .. } => {
                agent.reset();
                rounds = 0;
                continue;
            }
            Item::Turn(t) => t,
        };
        before(agent, turn);
        let asked_before = agent.awaiting_guidance();
        let mut events = Transcript::default();
        let result = agent.handle(&turn.text, &mut events);
        let mut out = TurnResult {
            line: turn.line,
            text: turn.text.clone(),
            transcript: events.lines,
            ..TurnResult::default()
        };
        let outcome = match result {
            Ok(o) => o,
            Err(e) => {
                out.error = Some(match (&e, &turn.answer) {
                    (AgentError::Llm(LlmError::ScriptExhausted(_)), None) => {
                        "the robot asked the model, but this turn has no answer: line".into()
                    }
                    _ => e.to_string(),
                });
                report.turns.push(out);
                continue;
            }
        };
        out.error = after(agent, turn);
        if asked_before {
            rounds += 1;
        }
        let record = agent.last_turn().clone();
        for (line, e) in &turn.expects {
            let (ok, got) = match resolve(e, agent.truth()) {
                Err(why) => (false, why),
                Ok(e) => judge(&e, &outcome, &record, agent.truth(), rounds),
            };
            out.checks.push(Check {
                line: *line,
                expected: e.to_string(),
                got,
                ok,
            });
        }
        if outcome != Outcome::NeedsGuidance {
            rounds = 0;
        }
        report.turns.push(out);
    }
    report
}

/// Whether an expectation holds after a turn, and what there was instead.
fn judge(
    e: &Expect,
    outcome: &Outcome,
    record: &crate::adapters::recording::TurnRecord,
    world: &World,
    rounds: usize,
) -> (bool, String) {
    let reply = record.reply.clone().unwrap_or_default();
    // A reply with a plan is the model's goal, then the planner's steps: "apple to user. go to …".
    let steps = reply.split_once(". ").map(|(_, p)| p);
    let plan = steps
        .map(|p| p.strip_suffix('.').unwrap_or(p).trim().to_string())
        .unwrap_or_default();
    let is_plan = steps.is_some();
    let kind = if reply.starts_with("cannot see ") {
        Some("vision")
    } else if reply.starts_with("cannot reach ") {
        Some("feasibility")
    } else if matches!(record.validation, Some(Validation::Rejected { .. })) {
        Some("validation")
    } else if record.steps.iter().any(|s| s.error.is_some())
        && !matches!(outcome, Outcome::Done { .. })
    {
        Some("execution")
    } else {
        None
    };
    let reply_said = || match &record.reply {
        Some(r) => format!("the reply \"{r}\""),
        None => format!("no reply (outcome {})", outcome.name()),
    };
    match e {
        Expect::Plan(None) => (is_plan, reply_said()),
        Expect::Plan(Some(p)) => (is_plan && &plan == p, reply_said()),
        Expect::PlanContains(s) => (
            is_plan && plan.split(',').any(|step| step.trim() == s),
            reply_said(),
        ),
        Expect::Failure(k) => {
            let ok = match k {
                None => kind.is_some(),
                Some(k) => kind == Some(k.as_str()),
            };
            let got = match kind {
                Some(k) => format!("a {k} failure ({})", reply_said()),
                None => format!("no failure ({})", reply_said()),
            };
            (ok, got)
        }
        Expect::Question => (
            outcome == &Outcome::NeedsGuidance,
            format!("outcome {}", outcome.name()),
        ),
        Expect::Outcome(o) => (outcome.name() == o, format!("outcome {}", outcome.name())),
        Expect::Says(s) => (
            record.said.iter().any(|l| l.contains(s.as_str())),
            if record.said.is_empty() {
                "the robot said nothing".to_string()
            } else {
                format!("the robot said \"{}\"", record.said.join(" / "))
            },
        ),
        Expect::World(c) => {
            let now = world.symbolic();
            (c.holds(&now, world), c.observed(&now, world))
        }
        Expect::GuidanceRounds(n) => (rounds == *n, format!("guidance rounds {rounds}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::world::{DrawerId, Location, ObjectId, SiteId, Subject};

    fn parse(text: &str) -> Result<Script, String> {
        Script::parse(text, Path::new("t.dialogue")).map_err(|e| e.to_string())
    }

    #[test]
    fn errors_name_the_file_and_line() {
        for (text, expected) in [
            (
                "user: hi\nexpect: sparkles",
                "t.dialogue:2: \"sparkles\" is not an expectation",
            ),
            (
                "user: hi\nexpect: failure hunger",
                "t.dialogue:2: failure \"hunger\" is not one of",
            ),
            (
                "user: hi\nseed: 3",
                "t.dialogue:2: \"seed:\" belongs before the first user line",
            ),
            (
                "seed: many\nuser: hi",
                "t.dialogue:1: seed \"many\" is not a whole number",
            ),
            (
                "answer: go back\n",
                "t.dialogue:1: an answer must follow a user line",
            ),
            (
                "user: a\nanswer: x\nanswer: y",
                "t.dialogue:3: this turn already has an answer",
            ),
            ("hello", "t.dialogue:1: \"hello\" is not \"key: value\""),
            (
                "colour: red\nuser: hi",
                "t.dialogue:1: unknown key \"colour\"",
            ),
            ("# nothing\n", "t.dialogue: the script has no user line"),
            (
                "retries: maybe\nuser: hi",
                "t.dialogue:1: retries \"maybe\" is not on or off",
            ),
        ] {
            let got = parse(text).unwrap_err();
            assert!(got.starts_with(expected), "{text:?}: {got}");
        }
    }

    #[test]
    fn expectations_parse() {
        let s = parse(
            "robot: pr2\nuser: put the apple in the drawer\nanswer: go back\nexpect: plan go back.\nexpect: plan contains go back\nexpect: apple in drawer\nexpect: water bottle at user\nexpect: apple held\nexpect: drawer open\nexpect: holding nothing\nexpect: robot at the kitchen table\nexpect: outcome needs guidance\nexpect: guidance rounds 2\nfault: hide apple\nreset",
        )
        .unwrap();
        assert_eq!(s.robot, "pr2");
        let Item::Turn(t) = &s.items[0] else { panic!() };
        assert_eq!(t.answer, Some((3, " go back.".to_string())));
        let e: Vec<Expect> = t.expects.iter().map(|(_, e)| e.clone()).collect();
        assert_eq!(
            e,
            [
                Expect::Plan(Some("go back".into())),
                Expect::PlanContains("go back".into()),
                Expect::World(Condition::Located(
                    Subject::Object(ObjectId::new("apple")),
                    Location::In(DrawerId::new("drawer"))
                )),
                Expect::World(Condition::Located(
                    Subject::Object(ObjectId::new("water bottle")),
                    Location::At(SiteId::new("user"))
                )),
                Expect::World(Condition::Located(
                    Subject::Object(ObjectId::new("apple")),
                    Location::Held
                )),
                Expect::World(Condition::Drawer(DrawerId::new("drawer"), true)),
                Expect::World(Condition::Holding(None)),
                Expect::World(Condition::RobotAt(SiteId::new("kitchen table"))),
                Expect::Outcome("needs guidance".into()),
                Expect::GuidanceRounds(2),
            ]
        );
        // Each prints back as written.
        assert_eq!(e[3].to_string(), "water bottle at user");
        assert!(matches!(s.items[1], Item::Fault { line: 14, .. }));
        assert!(matches!(s.items[2], Item::Reset { line: 15 }));
    }

    #[test]
    fn an_unmet_expectation_fails_the_script_and_says_what_there_was() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let script = parse(
            "user: bring me the apple\nanswer: apple to user\nexpect: apple on kitchen table\nexpect: pineapple at user\nexpect: plan contains pick apple",
        )
        .unwrap();
        let report = run_scripted(&script, &Setup::new(root)).unwrap();
        assert!(!report.passed());
        let checks: Vec<&Check> = report.checks().collect();
        assert_eq!(checks[0].got, "apple at user");
        assert!(!checks[0].ok);
        assert_eq!(
            checks[1].got,
            "there is no object \"pineapple\" in the scene"
        );
        assert!(checks[2].ok);
        assert!(
            report
                .render()
                .contains("t.dialogue:3: expected apple on kitchen table")
        );
        // An answer the grammar does not allow is an error of the turn, not a crash.
        let script = parse("user: bring me the apple\nanswer: juggle apple").unwrap();
        let report = run_scripted(&script, &Setup::new(root)).unwrap();
        assert_eq!(report.errors(), 1);
        // A turn that asks the model with no answer given is an error too.
        let script = parse("user: bring me the apple").unwrap();
        let report = run_scripted(&script, &Setup::new(root)).unwrap();
        assert_eq!(
            report.turns[0].error.as_deref(),
            Some("the robot asked the model, but this turn has no answer: line")
        );
        // An answer for a turn that does not ask the model (a line too long to plan from) is
        // reported.
        let long = format!("user: {}\nanswer: nothing", "la ".repeat(300));
        let script = parse(&long).unwrap();
        let report = run_scripted(&script, &Setup::new(root)).unwrap();
        assert!(
            report.turns[0]
                .error
                .as_deref()
                .unwrap()
                .contains("line 2 was not used")
        );
    }
}
