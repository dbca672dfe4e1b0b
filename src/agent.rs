//! Agent: the turn loop (thesis Algorithm 1). Mentions → vision O → feasibility F → prompt →
//! constrained LLM answer → parse → validate → execute, and on failure: say why, ask, and use the
//! person's next line as guidance with the history, for a bounded number of rounds.
//!
//! Owns the interaction history H and the pending task. Talks to the front end only through
//! `Events`; must not print.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::bridge::{Bridge, ExecError, GripperFaults, SimBridge};
use crate::recording::{
    AnswerRecord, FaultRecord, FeasibilityRecord, RecordingError, SessionInfo, SessionWriter,
    StepRecord, Timings, TurnRecord, Validation,
};

use crate::feasibility::MotionPlanner;
use crate::llm::{Generation, LanguageModel, LlmError};
use crate::plan::{self, Allowed, FailureKind, Goal, Language, Reply, ReplyGrammar, Search};
use crate::prompt::{HistoryEntry, PromptBook, Turn};
use crate::robot::Robot;
use crate::skills::{self, ReachTable, Step, Violation};
use crate::vision::{Detection, Detector, Faults, SimCamera};
use crate::world::lexicon::{self, Action, Destination, Mentions};
use crate::world::{Change, Location, ObjectId, SiteId, World};

/// Settings of the turn loop; `Default` follows the thesis.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// How many times the person may guide a failed request before the robot gives up.
    pub max_guidance_rounds: usize,
    /// Seeds the simulated camera's noise (and anything else random in the simulation).
    pub seed: u64,
    /// Try the obvious fix before asking (look from the places nearby for what was not seen).
    /// Off reproduces the thesis: every failure goes straight to the person.
    pub autonomous_retries: bool,
}

/// At most this many places are looked from before asking where something is.
const SEARCH_VIEWPOINTS: usize = 3;

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            max_guidance_rounds: 2,
            seed: 0,
            autonomous_retries: true,
        }
    }
}

/// What the agent tells the front end as a turn unfolds.
pub trait Events {
    /// A piece of the robot's answer, as it is generated.
    fn robot_text(&mut self, text: &str);
    /// The answer is complete (or was cancelled).
    fn robot_done(&mut self, generation: &Generation);
    /// A step finished (successfully or not).
    fn step(&mut self, index: usize, total: usize, step: &Step, result: &Result<(), ExecError>);
    /// What changed in the world after a plan (or the part of it that ran).
    fn world_changed(&mut self, changes: &[Change]);
    /// The robot speaks in plain words: an explanation or a question.
    fn say(&mut self, text: &str);
}

/// Events that go nowhere: for runs that read the turn records instead (replay, datasets,
/// evaluation).
pub struct Silent;

impl Events for Silent {
    fn robot_text(&mut self, _: &str) {}
    fn robot_done(&mut self, _: &Generation) {}
    fn step(&mut self, _: usize, _: usize, _: &Step, _: &Result<(), ExecError>) {}
    fn world_changed(&mut self, _: &[Change]) {}
    fn say(&mut self, _: &str) {}
}

/// How a line ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    /// A plan ran to the end.
    Done { changes: Vec<Change> },
    /// Something failed and the robot asked for guidance; the next line answers it.
    NeedsGuidance,
    /// Guidance rounds are used up; the task was dropped.
    GaveUp,
    /// Ctrl-C stopped the answer (nothing ran) or the plan between two steps (the world is as
    /// the finished steps left it).
    Cancelled,
    /// The line names nothing in the scene; the model was not asked.
    NotUnderstood,
    /// The person called off the request that was waiting for guidance.
    Dropped,
}

impl Outcome {
    /// A short name for recordings and reports.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Done { .. } => "done",
            Self::NeedsGuidance => "needs guidance",
            Self::GaveUp => "gave up",
            Self::Cancelled => "cancelled",
            Self::NotUnderstood => "not understood",
            Self::Dropped => "dropped",
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error(transparent)]
    Llm(#[from] LlmError),
    #[error("the model's answer \"{text}\" does not parse: {error}")]
    Unparseable {
        text: String,
        error: plan::ParseError,
    },
}

/// A request in progress: the history H of its rounds.
#[derive(Debug, Clone)]
struct Task {
    mentions: Mentions,
    /// Objects the person said to move out of the way first: the plan may move them, but the
    /// request is about `mentions`.
    helpers: Vec<ObjectId>,
    /// The object the robot offered to move out of the way in its last question.
    offered: Option<ObjectId>,
    history: Vec<HistoryEntry>,
    guidance_used: usize,
    /// The person said where to look (a piece of furniture, a place or a drawer): what the
    /// camera did not see may be looked for there.
    told_where: bool,
    /// Where the person is: `go back` returns here.
    origin: SiteId,
}

/// The robot's mind: world model, perception, planner and the conversation.
pub struct Agent<M: LanguageModel> {
    world: World,
    initial_world: World,
    /// F: the reachability graph of this robot in this scene.
    /// Shared with the simulated robot, which plans the motions it runs on the same graph.
    planner: Rc<RefCell<MotionPlanner>>,
    /// The planner's answers for the objects at the start of the current turn.
    reach: ReachTable,
    model: M,
    detector: Box<dyn Detector>,
    bridge: Box<dyn Bridge>,
    prompts: PromptBook,
    config: AgentConfig,
    task: Option<Task>,
    /// The turn being handled, then the last one handled.
    record: TurnRecord,
    /// Where the time of every turn so far went.
    timings: Vec<Timings>,
    recorder: Option<SessionWriter>,
    /// What the session was started with (kept to start a new recording file).
    session: Option<SessionInfo>,
    /// The last problem writing the recording (the session goes on without it).
    recording_problem: Option<String>,
    /// Set from outside (Ctrl-C) to stop a plan between steps.
    cancel: Option<Arc<AtomicBool>>,
    /// For the next turn only: stop its plan before this step (1-based), as a replay of a turn
    /// the person stopped there does.
    stop_before_step: Option<usize>,
}

/// Passes events on to the front end and keeps what the recording needs.
struct Tee<'a> {
    inner: &'a mut dyn Events,
    said: Vec<String>,
    pieces: Vec<(f64, String)>,
    generation_started: Instant,
}

impl Events for Tee<'_> {
    fn robot_text(&mut self, text: &str) {
        self.pieces.push((
            self.generation_started.elapsed().as_secs_f64(),
            text.to_string(),
        ));
        self.inner.robot_text(text);
    }
    fn robot_done(&mut self, generation: &Generation) {
        self.inner.robot_done(generation);
    }
    fn step(&mut self, index: usize, total: usize, step: &Step, result: &Result<(), ExecError>) {
        self.inner.step(index, total, step, result);
    }
    fn world_changed(&mut self, changes: &[Change]) {
        self.inner.world_changed(changes);
    }
    fn say(&mut self, text: &str) {
        self.said.push(text.to_string());
        self.inner.say(text);
    }
}

/// The inputs of one turn, before the model answers: kept for recordings and tests.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub turn: Turn,
    pub prompt: String,
    pub grammar: ReplyGrammar,
    pub language: Language,
    pub allowed: Allowed,
    pub detections: Vec<Detection>,
}

impl<M: LanguageModel> Agent<M> {
    /// An agent on the simulated robot: simulated camera, simulated bridge.
    pub fn new(
        world: World,
        robot: &Robot,
        model: M,
        prompts: PromptBook,
        config: AgentConfig,
    ) -> Self {
        let planner = Rc::new(RefCell::new(MotionPlanner::new(
            robot,
            &world,
            crate::feasibility::cache_dir().as_deref(),
        )));
        // The fixed part of every prompt: evaluated now, before the first request, and the only
        // evaluated state the model reuses between turns (so an answer never depends on them).
        let mut model = model;
        model.warm_up(&prompts.preamble());
        Agent {
            initial_world: world.clone(),
            world,
            detector: Box::new(SimCamera::new(robot, config.seed)),
            bridge: Box::new(SimBridge::new(planner.clone())),
            planner,
            reach: ReachTable::default(),
            model,
            prompts,
            config,
            task: None,
            record: TurnRecord::default(),
            timings: Vec::new(),
            recorder: None,
            session: None,
            recording_problem: None,
            cancel: None,
            stop_before_step: None,
        }
    }

    /// Makes the next turn stop where a recorded one was cancelled: its answer after as many
    /// tokens, or its plan before the step it was stopped at (replay).
    pub fn cancel_next_turn_as(&mut self, recorded: &TurnRecord) {
        if recorded.outcome != Outcome::Cancelled.name() {
            return;
        }
        match &recorded.answer {
            Some(a) if a.cancelled => self.model.cancel_after(a.generated_tokens),
            _ => self.stop_before_step = Some(recorded.steps.len() + 1),
        }
    }

    /// The flag that stops a running plan before its next step (the model's own cancel flag, so
    /// one Ctrl-C stops whichever is running).
    pub fn set_cancel_flag(&mut self, cancel: Arc<AtomicBool>) {
        self.cancel = Some(cancel);
    }

    /// Starts writing the session to `path` (MCAP).
    pub fn record_to(
        &mut self,
        path: &Path,
        info: &SessionInfo,
        replace: bool,
    ) -> Result<(), RecordingError> {
        let same = |a: &Path, b: &Path| {
            a == b
                || matches!(
                    (std::fs::canonicalize(a), std::fs::canonicalize(b)),
                    (Ok(x), Ok(y)) if x == y
                )
        };
        if let Some(now) = self.recording_path()
            && same(now, path)
        {
            return Err(RecordingError::Already {
                path: path.to_path_buf(),
            });
        }
        let writer = {
            let planner = self.planner.borrow();
            let graph = planner.graph();
            SessionWriter::create(
                path,
                info,
                graph.robot(),
                graph.chain(),
                &self.world,
                replace,
            )?
        };
        if let Some(old) = self.recorder.replace(writer) {
            let _ = old.finish();
        }
        self.session = Some(info.clone());
        Ok(())
    }

    /// What the session was started with (model, scene, robot, seed), for recordings started
    /// later with `/record`.
    pub fn set_session_info(&mut self, info: SessionInfo) {
        self.session = Some(info);
    }

    /// What the session was started with, once told (`set_session_info`, `record_to`).
    pub fn session_info(&self) -> Option<&SessionInfo> {
        self.session.as_ref()
    }

    /// Closes the recording, if one is being written; returns its file.
    pub fn stop_recording(&mut self) -> Option<Result<PathBuf, RecordingError>> {
        self.recorder.take().map(SessionWriter::finish)
    }

    /// The file the session is being recorded to.
    pub fn recording_path(&self) -> Option<&Path> {
        self.recorder.as_ref().map(|r| r.path())
    }

    /// Why the recording stopped, once (the REPL tells the person).
    pub fn take_recording_problem(&mut self) -> Option<String> {
        self.recording_problem.take()
    }

    fn recorded(&mut self, result: Result<(), RecordingError>) {
        if let Err(e) = result {
            self.recorder = None;
            self.recording_problem = Some(format!("{e}; recording stopped"));
        }
    }

    /// The camera's injected faults, if the camera is simulated.
    pub fn faults(&mut self) -> Option<&Faults> {
        self.detector.faults_mut().map(|f| &*f)
    }

    /// The simulated gripper's faults (`None` for a real robot).
    pub fn gripper_faults(&mut self) -> Option<&GripperFaults> {
        self.bridge.faults_mut().map(|f| &*f)
    }

    /// Applies a fault command and records it: `hide apple`, `show apple`, `lighting [on|off]`
    /// to the camera (`Faults::apply`), `slip apple [N]` to the gripper
    /// (`GripperFaults::apply`), `clear` to both.
    pub fn fault(&mut self, command: &str) -> Result<String, String> {
        let camera_only = "this camera is not simulated; faults cannot be injected";
        let result = match command.split_whitespace().next().unwrap_or("") {
            "hide" | "show" | "unhide" | "lighting" | "dark" => match self.detector.faults_mut() {
                Some(f) => f.apply(command, &self.world),
                None => Err(camera_only.into()),
            },
            "slip" => match self.bridge.faults_mut() {
                Some(f) => f.apply(command, &self.world),
                None => Err("this gripper is not simulated; faults cannot be injected".into()),
            },
            "clear" | "none" => {
                let camera = self
                    .detector
                    .faults_mut()
                    .map(|f| f.apply(command, &self.world));
                let gripper = self
                    .bridge
                    .faults_mut()
                    .map(|f| f.apply(command, &self.world));
                match (camera, gripper) {
                    (None, None) => Err(camera_only.into()),
                    _ => Ok("no faults".into()),
                }
            }
            _ => Err(format!(
                "unknown fault \"{command}\"; try: hide OBJECT, show OBJECT, lighting [on|off], slip OBJECT [N], clear"
            )),
        };
        if let Some(r) = self.recorder.as_mut() {
            let written = r.fault(&FaultRecord {
                command: command.to_string(),
                result: result.clone(),
            });
            self.recorded(written);
        }
        result
    }

    /// The record of the last line handled.
    pub fn last_turn(&self) -> &TurnRecord {
        &self.record
    }

    /// Where the time of each turn went, in order.
    pub fn timings(&self) -> &[Timings] {
        &self.timings
    }

    /// Where the person is, which `go back` returns to: the scene's `user` place, or where the
    /// robot stands when the scene has none.
    fn person_site(&self) -> SiteId {
        self.world
            .person_place()
            .map(|p| p.id.clone())
            .unwrap_or_else(|| self.world.robot.at.clone())
    }

    /// The world, to stage a situation (tests, datasets, evaluation): changes made here are
    /// not recorded, and `reset` undoes them.
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The motion planner behind F.
    pub fn planner(&self) -> std::cell::Ref<'_, MotionPlanner> {
        self.planner.borrow()
    }

    pub fn model(&self) -> &M {
        &self.model
    }

    /// The model back, when the agent is done with (to run the next script on it).
    pub fn into_model(self) -> M {
        self.model
    }

    pub fn model_mut(&mut self) -> &mut M {
        &mut self.model
    }

    /// Whether the next line will be taken as guidance for a failed request.
    pub fn awaiting_guidance(&self) -> bool {
        self.task.is_some()
    }

    /// The history of the request in progress.
    pub fn history(&self) -> &[HistoryEntry] {
        self.task
            .as_ref()
            .map(|t| t.history.as_slice())
            .unwrap_or(&[])
    }

    /// Back to the scene as loaded, with no request in progress (faults stay).
    pub fn reset(&mut self) {
        self.world = self.initial_world.clone();
        self.task = None;
        if let Some(r) = self.recorder.as_mut() {
            let written = r.reset(&self.world);
            self.recorded(written);
        }
    }

    /// Drops the request in progress (the world stays as it is).
    pub fn forget_task(&mut self) {
        self.task = None;
    }

    /// Builds the turn's prompt and grammar for `line` (with the pending task, if any).
    fn prepare(&mut self, line: &str, task: &Task) -> Prepared {
        // F for what the request is about (and what is in the hand): the only objects a plan of
        // this turn may pick.
        let mut about: Vec<ObjectId> = task.mentions.target_objects();
        about.extend(task.helpers.iter().cloned());
        about.extend(self.world.robot.holding.iter().cloned());
        let started = Instant::now();
        self.reach = self.planner.borrow_mut().table_for(&self.world, &about);
        self.record.timings.feasibility_s = started.elapsed().as_secs_f64();
        self.record.feasibility = about
            .iter()
            .map(|o| {
                let f = skills::feasibility(&self.reach, o);
                FeasibilityRecord {
                    object: o.to_string(),
                    feasible: f.feasible,
                    cost: f.cost,
                    reason: f.reason,
                }
            })
            .collect();
        let world = &self.world;
        let mut vision = Vec::new();
        let mut feasibility = Vec::new();
        // "look at the apple": the apple is to be looked at, not picked.
        let looking = task.mentions.only_looking();
        let mut allowed = Allowed {
            require_pick: !looking
                && (!task.mentions.target_objects().is_empty()
                    || !task.mentions.unknown.is_empty()),
            ..Allowed::default()
        };
        // Objects the plan may move: seen (or placed by the person's guidance) and reachable.
        let mut pickable = Vec::new();
        for (category, members) in &task.mentions.categories {
            let names: Vec<&str> = members.iter().map(|o| o.as_str()).collect();
            vision.push(format!(
                "{category}: {}",
                if names.is_empty() {
                    "none here".into()
                } else {
                    names.join(", ")
                }
            ));
        }
        let mut targets = task.mentions.target_objects();
        targets.extend(
            task.helpers
                .iter()
                .filter(|h| !targets.contains(h))
                .cloned()
                .collect::<Vec<_>>(),
        );
        let started = Instant::now();
        let detections = self.detector.observe(world, &targets);
        self.record.timings.vision_s = started.elapsed().as_secs_f64();
        for d in &detections {
            vision.push(match &d.seen {
                Some((Location::Held, _)) => format!("{}: in my hand", d.object),
                Some((Location::In(drawer), _)) => format!("{}: seen in {drawer}", d.object),
                Some((Location::At(place), _)) => format!("{}: seen at {place}", d.object),
                Some((loc, _)) => format!("{}: seen on {loc}", d.object),
                None => format!("{}: not seen", d.object),
            });
            let f = skills::feasibility(&self.reach, &d.object);
            feasibility.push(match (&f.feasible, &f.reason) {
                (true, _) => format!("{}: 1", d.object),
                (false, Some(r)) => format!("{}: 0 ({r})", d.object),
                (false, None) => format!("{}: 0", d.object),
            });
            let located = d.seen.is_some() || task.told_where;
            if d.seen.is_none() {
                allowed.cannot_see.push(d.object.to_string());
            }
            if looking {
                continue;
            }
            if !f.feasible {
                allowed.cannot_reach.push(d.object.to_string());
            } else if located {
                pickable.push(d.object.clone());
            }
        }
        // What the person asked for besides moving things, as steps the plan must do: a look
        // at something seen, a turn, a drive to somewhere the robot is not.
        let seen = |o: &ObjectId| {
            detections
                .iter()
                .any(|d| &d.object == o && d.seen.is_some())
        };
        allowed.actions = task
            .mentions
            .actions
            .iter()
            .filter_map(|a| match a {
                Action::Turn(d) => Some(Step::Turn(*d)),
                Action::LookAt(o) if seen(o) => Some(Step::LookAt(o.clone())),
                Action::LookAt(_) => None,
                Action::GoTo(s) if s != &world.robot.at => Some(Step::GoTo(s.clone())),
                Action::GoTo(_) => None,
            })
            .collect();
        // An object blocked by one the plan may move can be picked once that one is out of
        // the way (validation holds the plan to that order).
        for d in &detections {
            if let Err(Violation::Blocked { by, .. }) = self.reach.get(&d.object)
                && pickable.contains(&by)
                && (d.seen.is_some() || task.told_where)
                && !pickable.contains(&d.object)
            {
                pickable.push(d.object.clone());
            }
        }
        for name in &task.mentions.unknown {
            vision.push(format!("{name}: not seen"));
            feasibility.push(format!("{name}: 0 (not in this home)"));
            allowed.cannot_see.push(name.clone());
        }
        let mut drawers = task.mentions.drawers.clone();
        // A drawer that holds a target is worth mentioning even when the person did not.
        for d in &detections {
            if let Some(Location::In(drawer)) =
                world.object(&d.object).map(|o| world.location_of(o))
                && !drawers.contains(&drawer)
                && d.seen.is_some()
            {
                drawers.push(drawer);
            }
        }
        for d in &drawers {
            if let Some(drawer) = world.drawer(d) {
                let state = if drawer.is_open() { "open" } else { "closed" };
                vision.push(format!("{d}: {state}, in the {}", drawer.cabinet));
            }
        }
        let turn = Turn {
            history: task.history.clone(),
            user: line.to_string(),
            vision,
            feasibility,
        };
        let prompt = self.prompts.render(&turn);
        // The plan may move only what the request is about, and only what was seen (or what the
        // person said where to find) and can be reached; it may go to the places named and the
        // places where those objects are (anywhere, if that leaves none), and open any drawer.
        let mut sites = task.mentions.sites.clone();
        for o in &pickable {
            if let Some(f) = world.object(o).and_then(|obj| world.furniture_holding(obj))
                && !sites.contains(&f.id)
            {
                sites.push(f.id.clone());
            }
        }
        for d in &drawers {
            if let Some(drawer) = world.drawer(d)
                && !sites.contains(&drawer.cabinet)
            {
                sites.push(drawer.cabinet.clone());
            }
        }
        // "bring me ...": the person's place.
        if task.mentions.goal == Some(Destination::ToPerson)
            && let Some(user) = world.person_place()
            && !sites.contains(&user.id)
        {
            sites.push(user.id.clone());
        }
        if sites.is_empty() {
            sites = world.sites();
        }
        // Whatever is in the hand may always be put down.
        let mut movable = pickable.clone();
        if let Some(h) = &world.robot.holding
            && !movable.contains(h)
        {
            movable.push(h.clone());
        }
        let language = Language::restricted(world, &movable, &sites).with_steps(
            allowed
                .actions
                .iter()
                .filter(|s| matches!(s, Step::Turn(_) | Step::LookAt(_)))
                .cloned(),
        );
        allowed.goal = task.mentions.goal.as_ref().and_then(|g| {
            let mut closed = Vec::new();
            let place = match g {
                Destination::In(d) => {
                    if world.drawer(d).is_some_and(|d| !d.is_open()) {
                        closed.push(d.clone());
                    }
                    Location::In(d.clone())
                }
                Destination::On(s) if world.place(s).is_some() => Location::At(s.clone()),
                Destination::On(s) => Location::On(s.clone()),
                Destination::ToPerson => Location::At(world.person_place()?.id.clone()),
                Destination::InHand => Location::Held,
            };
            // The request's own objects, not the ones only moved out of the way.
            let wanted: Vec<ObjectId> = pickable
                .iter()
                .filter(|o| !task.helpers.contains(o))
                .cloned()
                .collect();
            (!wanted.is_empty()).then(|| Goal::one_of(wanted, place, closed))
        });
        let grammar = ReplyGrammar::new(&language, &allowed, world, &self.reach, &task.origin);
        Prepared {
            turn,
            prompt,
            grammar,
            language,
            allowed,
            detections,
        }
    }

    /// Handles one line from the person: a new request, or guidance for the pending one. What
    /// happened is kept (`last_turn`) and recorded.
    pub fn handle(&mut self, line: &str, events: &mut dyn Events) -> Result<Outcome, AgentError> {
        self.record = TurnRecord {
            line: line.trim().to_string(),
            guidance: self.task.is_some(),
            ..TurnRecord::default()
        };
        let mut tee = Tee {
            inner: events,
            said: Vec::new(),
            pieces: Vec::new(),
            generation_started: Instant::now(),
        };
        let result = self.turn(line, &mut tee);
        self.stop_before_step = None;
        self.record.said = tee.said;
        if let Some(a) = self.record.answer.as_mut() {
            a.pieces = tee.pieces;
        }
        self.record.outcome = match &result {
            Ok(o) => o.name().to_string(),
            Err(e) => format!("error: {e}"),
        };
        self.timings.push(self.record.timings.clone());
        if let Some(r) = self.recorder.as_mut() {
            let written = r.turn(&self.record, &self.world);
            self.recorded(written);
        }
        result
    }

    fn turn(&mut self, line: &str, events: &mut Tee<'_>) -> Result<Outcome, AgentError> {
        let line = line.trim();
        let limit = self.prompts.budget.user_bytes;
        if line.len() > limit {
            events.say(&format!(
                "That is too long for me to plan from ({} bytes; at most {limit} in one line). Could you say it more briefly?",
                line.len()
            ));
            return Ok(Outcome::NotUnderstood);
        }
        if self.task.is_some() && is_dismissal(line) {
            self.task = None;
            events.say("OK, I'll leave it. What else can I do for you?");
            return Ok(Outcome::Dropped);
        }
        let heard = lexicon::mentions(&self.world, line);
        let turns: Vec<Step> = heard
            .actions
            .iter()
            .filter_map(|a| match a {
                Action::Turn(d) if heard.objects.is_empty() => Some(Step::Turn(*d)),
                _ => None,
            })
            .collect();
        if heard.is_empty() && self.task.is_none() {
            events.say(&format!(
                "I don't know which object or place you mean in \"{}\". Name one (/scene lists what is here), e.g. \"bring me the {}\".",
                crate::prompt::one_line(line),
                self.world.objects.first().map(|o| o.id.as_str()).unwrap_or("apple")
            ));
            return Ok(Outcome::NotUnderstood);
        }
        let before_turn = self.task.clone();
        let mut task = match self.task.take() {
            Some(mut t) => {
                // "move the box first", or "yes" to "should I move the box first?": the box may
                // be moved, the request stays what it was.
                let blockers: Vec<ObjectId> = t
                    .mentions
                    .target_objects()
                    .iter()
                    .filter_map(|o| match self.reach.get(o) {
                        Err(Violation::Blocked { by, .. }) => Some(by),
                        _ => None,
                    })
                    .collect();
                let offered = t.offered.take();
                if let (Some(o), true, true) = (&offered, is_yes(line), heard.objects.is_empty()) {
                    t.helpers.push(o.clone());
                    t.guidance_used += 1;
                    t
                } else if !heard.objects.is_empty()
                    && heard.categories.is_empty()
                    && (is_aside(line) || heard.objects.iter().all(|o| blockers.contains(o)))
                {
                    for o in &heard.objects {
                        if !t.helpers.contains(o) && !t.mentions.target_objects().contains(o) {
                            t.helpers.push(o.clone());
                        }
                    }
                    t.mentions.sites.extend(heard.sites.iter().cloned());
                    t.guidance_used += 1;
                    t
                } else {
                    Self::guide(t, heard)
                }
            }
            None => Task {
                mentions: heard,
                helpers: Vec::new(),
                offered: None,
                history: Vec::new(),
                guidance_used: 0,
                told_where: false,
                origin: self.person_site(),
            },
        };
        // "go to the sofa" at the sofa: nothing to do.
        let m = &task.mentions;
        if let [Action::GoTo(site)] = m.actions.as_slice()
            && site == &self.world.robot.at
            && m.target_objects().is_empty()
            && m.unknown.is_empty()
            && m.goal.is_none()
        {
            events.say(&format!("I am already at the {site}."));
            self.task = None;
            return Ok(Outcome::Done {
                changes: Vec::new(),
            });
        }
        if self.config.autonomous_retries && task.guidance_used == 0 {
            self.search(&task, events);
        }
        // "look behind you", "turn around" as guidance: turn, then look again from there.
        if before_turn.is_some() {
            for (i, t) in turns.iter().enumerate() {
                let _ = self.run_step(i + 1, turns.len(), t, &task.origin, events);
            }
        }
        let prepared = self.prepare(line, &task);
        self.record.prompt = Some(prepared.prompt.clone());
        self.record.grammar = Some(prepared.grammar.gbnf());
        self.record.detections = prepared.detections.clone();
        if let Some(goal) = &prepared.allowed.goal {
            let done = self.world.symbolic();
            if goal.wants.iter().all(|w| w.met_in(&done)) {
                let said: Vec<String> = goal
                    .wants
                    .iter()
                    .filter_map(|w| {
                        let o = w
                            .any_of
                            .iter()
                            .find(|o| done.locations.get(*o) == Some(&w.place))?;
                        let verb = if is_plural(o.as_str()) { "are" } else { "is" };
                        Some(format!("The {o} {verb} already {}.", where_is(&w.place)))
                    })
                    .collect();
                events.say(&said.join(" "));
                self.task = None;
                return Ok(Outcome::Done {
                    changes: Vec::new(),
                });
            }
        }
        if prepared.grammar.is_empty() {
            self.task = before_turn;
            events.say(&match prepared.grammar.search() {
                Search::TooLarge { states } => format!(
                    "That needs more planning than I can do at once (I stopped after {states} plan states). Could you ask for fewer things at a time?"
                ),
                Search::NoPlan => format!(
                    "I can't find a plan of at most {} steps that does that. What else can I do for you?",
                    plan::MAX_STEPS
                ),
                _ => "I can't find anything I could do about that. What else can I do for you?"
                    .to_string(),
            });
            return Ok(Outcome::NotUnderstood);
        }
        let started = Instant::now();
        events.generation_started = started;
        let generation = self
            .model
            .generate(&prepared.prompt, &prepared.grammar, &mut |t| {
                events.robot_text(t)
            });
        self.record.timings.planner_s = started.elapsed().as_secs_f64();
        let generation = match generation {
            Ok(g) => g,
            Err(e) => {
                self.task = before_turn;
                return Err(e.into());
            }
        };
        events.robot_done(&generation);
        self.record.answer = Some(AnswerRecord {
            text: generation.text.clone(),
            pieces: Vec::new(),
            prompt_tokens: generation.prompt_tokens,
            reused_tokens: generation.reused_tokens,
            generated_tokens: generation.generated_tokens,
            forced_tokens: generation.forced_tokens,
            prefill_s: generation.prefill_secs,
            decode_s: generation.decode_secs,
            cancelled: generation.cancelled,
        });
        tracing::info!(
            prompt_tokens = generation.prompt_tokens,
            reused_tokens = generation.reused_tokens,
            generated_tokens = generation.generated_tokens,
            prefill_secs = generation.prefill_secs,
            decode_secs = generation.decode_secs,
            "answer generated"
        );
        if generation.cancelled {
            self.task = before_turn;
            return Ok(Outcome::Cancelled);
        }
        let reply = prepared.language.parse(&generation.text).map_err(|error| {
            self.task = before_turn.clone();
            AgentError::Unparseable {
                text: generation.text.clone(),
                error,
            }
        })?;
        task.history.push(HistoryEntry::user(line));
        task.history
            .push(HistoryEntry::robot(reply.to_string().as_str()));
        self.record.reply = Some(reply.to_string());

        let mut question = None;
        let problem = match reply {
            Reply::Failure { kind, subject } => {
                let (problem, asked, offered) = self.explain_failure(kind, &subject);
                question = asked;
                task.offered = offered;
                problem
            }
            Reply::Plan(plan) => {
                let started = Instant::now();
                let validated = plan::validate(plan, &self.world, &self.reach, &task.origin);
                self.record.timings.validation_s = started.elapsed().as_secs_f64();
                self.record.validation = Some(match &validated {
                    Ok(_) => Validation::Passed,
                    Err(r) => Validation::Rejected {
                        reason: r.to_string(),
                    },
                });
                match validated {
                    Err(rejection) => {
                        task.history.push(HistoryEntry::robot(&format!(
                            "(plan rejected: {rejection})"
                        )));
                        format!("I won't start that plan: {rejection}.")
                    }
                    Ok(valid) => {
                        let before = self.world.symbolic();
                        let total = valid.steps().len();
                        let mut failed = None;
                        let mut stopped = false;
                        let mut retried = false;
                        let started = Instant::now();
                        if let Some(c) = &self.cancel {
                            c.store(false, Ordering::SeqCst);
                        }
                        let stop_before = self.stop_before_step.take();
                        for (i, step) in valid.steps().iter().enumerate() {
                            if self
                                .cancel
                                .as_ref()
                                .is_some_and(|c| c.swap(false, Ordering::SeqCst))
                                || stop_before == Some(i + 1)
                            {
                                stopped = true;
                                events.say(&format!(
                                    "Stopped before step {} \"{step}\", as you asked.",
                                    i + 1
                                ));
                                break;
                            }
                            let mut shown = self.run_step(i + 1, total, step, &task.origin, events);
                            // Re-grasp once: a grasp that came back empty is tried again at
                            // once (the object is where it was).
                            if self.config.autonomous_retries
                                && let Err(ExecError::Slipped { object, .. }) = &shown
                            {
                                let it = if is_plural(object.as_str()) {
                                    "them"
                                } else {
                                    "it"
                                };
                                events.say(&format!(
                                    "The {object} slipped out of my gripper; I'll try grasping {it} once more."
                                ));
                                shown = self.run_step(i + 1, total, step, &task.origin, events);
                                retried = true;
                            }
                            if let Err(e) = shown {
                                failed = Some((i + 1, step.clone(), e));
                                break;
                            }
                        }
                        self.record.timings.execution_s = started.elapsed().as_secs_f64();
                        let changes = before.diff(&self.world.symbolic());
                        self.record.changes = changes.iter().map(|c| c.to_string()).collect();
                        events.world_changed(&changes);
                        if stopped {
                            self.task = None;
                            return Ok(Outcome::Cancelled);
                        }
                        match failed {
                            None => {
                                self.task = None;
                                return Ok(Outcome::Done { changes });
                            }
                            Some((i, step, e)) => {
                                task.history.push(HistoryEntry::robot(&format!(
                                    "(step {i} \"{step}\" failed: {e})"
                                )));
                                let again = if retried { ", again" } else { "" };
                                format!("Step {i} \"{step}\" failed: {e}{again}.")
                            }
                        }
                    }
                }
            }
        };
        if task.guidance_used < self.config.max_guidance_rounds {
            let question = question.unwrap_or_else(|| question_for(&problem).to_string());
            events.say(&format!("{problem} {question}"));
            self.task = Some(task);
            Ok(Outcome::NeedsGuidance)
        } else {
            let rounds = self.config.max_guidance_rounds;
            events.say(&format!(
                "{problem} I could not do it{}. What would you like me to do next?",
                if rounds == 0 {
                    String::new()
                } else {
                    format!(
                        " after {rounds} round{} of guidance",
                        if rounds == 1 { "" } else { "s" }
                    )
                }
            ));
            self.task = None;
            Ok(Outcome::GaveUp)
        }
    }

    /// Runs one step of a plan on the bridge, shows it and records it (with what the robot moved
    /// through, also when the step failed part way).
    fn run_step(
        &mut self,
        index: usize,
        total: usize,
        step: &Step,
        origin: &SiteId,
        events: &mut Tee<'_>,
    ) -> Result<(), ExecError> {
        let result = self
            .bridge
            .execute(&mut self.world, step, origin, &self.reach);
        let (shown, motion) = match result {
            Ok(m) => (Ok(()), m),
            Err(e) => {
                let m = e.motion().to_vec();
                (Err(e), m)
            }
        };
        events.step(index, total, step, &shown);
        self.record.steps.push(StepRecord {
            step: step.to_string(),
            error: shown.as_ref().err().map(|e| e.to_string()),
            trajectory: motion,
        });
        shown
    }

    /// Before asking where something is: look from the other places nearby (in the same room,
    /// nearest first, at most `SEARCH_VIEWPOINTS`), driving there for real, and say what was
    /// tried. Nothing is searched for when the camera itself is dark.
    fn search(&mut self, task: &Task, events: &mut Tee<'_>) {
        let targets: Vec<ObjectId> = task
            .mentions
            .target_objects()
            .into_iter()
            .filter(|o| self.world.robot.holding.as_ref() != Some(o))
            .collect();
        let first = self.detector.observe(&self.world, &targets);
        if first
            .iter()
            .any(|d| d.unseen == Some(crate::vision::Unseen::Dark))
        {
            return;
        }
        let mut missing: Vec<ObjectId> = first
            .into_iter()
            .filter(|d| d.seen.is_none())
            .map(|d| d.object)
            .collect();
        if missing.is_empty() {
            return;
        }
        let here = self.world.robot.at.clone();
        let b = self.world.robot.base;
        let room = self.world.room_of([b.x_m, b.y_m]).map(|r| r.name.clone());
        let mut views: Vec<(f64, SiteId)> = self
            .world
            .sites()
            .into_iter()
            .filter(|s| *s != here)
            .filter_map(|s| {
                let p = self.world.stand_pose(&s)?;
                let same_room = room.is_none()
                    || self.world.room_of([p.x_m, p.y_m]).map(|r| r.name.clone()) == room;
                same_room.then(|| ((p.x_m - b.x_m).hypot(p.y_m - b.y_m), s))
            })
            .collect();
        views.sort_by(|a, b| a.0.total_cmp(&b.0));
        views.truncate(SEARCH_VIEWPOINTS);
        let names = missing
            .iter()
            .map(|o| format!("the {o}"))
            .collect::<Vec<_>>()
            .join(" and ");
        events.say(&format!(
            "I can't see {names} from the {here}; I'll look from the places nearby."
        ));
        let mut tried = Vec::new();
        let total = views.len();
        let started = Instant::now();
        for (k, (_, site)) in views.into_iter().enumerate() {
            let step = Step::GoTo(site.clone());
            let result = self
                .bridge
                .execute(&mut self.world, &step, &task.origin, &self.reach);
            let (shown, motion) = match result {
                Ok(m) => (Ok(()), m),
                Err(e) => (Err(e), Vec::new()),
            };
            events.step(k + 1, total, &step, &shown);
            self.record.steps.push(StepRecord {
                step: format!("{step} (looking for {names})"),
                error: shown.as_ref().err().map(|e| e.to_string()),
                trajectory: motion,
            });
            if shown.is_err() {
                continue;
            }
            tried.push(site.to_string());
            let seen = self.detector.observe(&self.world, &missing);
            missing.retain(|o| !seen.iter().any(|d| &d.object == o && d.seen.is_some()));
            if missing.is_empty() {
                break;
            }
        }
        self.record.timings.execution_s += started.elapsed().as_secs_f64();
        if tried.is_empty() {
            return;
        }
        events.say(&if missing.is_empty() {
            format!(
                "There it is, seen from the {}.",
                tried.last().unwrap_or(&here.to_string())
            )
        } else {
            format!(
                "Not there either (I looked from the {}).",
                tried.join(", the ")
            )
        });
    }

    /// Guidance that names things ("take the orange instead") replaces what is looked for;
    /// guidance that only says where ("it's in the drawer") keeps the request's.
    fn guide(mut t: Task, heard: Mentions) -> Task {
        // "it's in the drawer", "on the kitchen table": where to look (not where to put it).
        let said_where = heard
            .sites
            .iter()
            .any(|s| heard.goal != Some(Destination::On(s.clone())))
            || heard
                .drawers
                .iter()
                .any(|d| heard.goal != Some(Destination::In(d.clone())));
        if heard.objects.is_empty() && heard.categories.is_empty() && heard.unknown.is_empty() {
            t.mentions.merge(&heard);
        } else {
            // "take the orange instead": new things, same destination as the request ("take"
            // alone would only mean holding it).
            let goal = t.mentions.goal.take();
            t.mentions = heard;
            t.helpers.clear();
            if matches!(t.mentions.goal, None | Some(Destination::InHand)) && goal.is_some() {
                t.mentions.goal = goal;
            }
        }
        t.guidance_used += 1;
        t.told_where |= said_where;
        t
    }

    /// The plain-words explanation of a failure the model reported, the question that goes
    /// with it (when it is not the generic one), and the object the question offers to move.
    fn explain_failure(
        &mut self,
        kind: FailureKind,
        subject: &str,
    ) -> (String, Option<String>, Option<ObjectId>) {
        let id = ObjectId::new(subject);
        let known = self.world.object(&id).is_some();
        match kind {
            FailureKind::Vision if known => {
                let dark = self.detector.faults_mut().is_some_and(|f| f.lighting);
                let problem = if dark {
                    format!("My camera image is too dark: I can't see the {subject}.")
                } else {
                    format!("I can't see the {subject}.")
                };
                let verb = if is_plural(subject) {
                    "are they"
                } else {
                    "is it"
                };
                (problem, Some(format!("Where {verb}?")), None)
            }
            FailureKind::Vision => (
                format!("I can't find {} here.", with_article(subject)),
                None,
                None,
            ),
            FailureKind::Feasibility if known => match self.reach.get(&id) {
                Err(Violation::Blocked { by, .. }) => (
                    format!("The {subject} is out of my reach behind the {by}."),
                    Some(format!("Should I move the {by} first?")),
                    Some(by),
                ),
                _ => {
                    let f = skills::feasibility(&self.reach, &id);
                    let problem = match f.reason {
                        Some(r) => format!("I can't reach the {subject}: {r}."),
                        None => format!("I think I can't reach the {subject}."),
                    };
                    (problem, None, None)
                }
            },
            FailureKind::Feasibility => (
                format!("I can't reach {}.", with_article(subject)),
                None,
                None,
            ),
        }
    }
}

/// "yes", "ok", "sure, go ahead": the person agrees to what the robot offered.
fn is_yes(line: &str) -> bool {
    let l = lexicon::normalize(line);
    let first = l.split_whitespace().next().unwrap_or("");
    matches!(
        first,
        "yes" | "yeah" | "yep" | "ok" | "okay" | "sure" | "please" | "do" | "go"
    ) && !l
        .split_whitespace()
        .any(|w| matches!(w, "not" | "no" | "don't" | "dont" | "never"))
}

/// "move the box first", "put the box aside", "get the box out of the way": the objects named
/// are to be moved so the request can be done, not instead of it.
fn is_aside(line: &str) -> bool {
    let l = format!(" {} ", lexicon::normalize(line));
    [
        " first ",
        " out of the way ",
        " aside ",
        " away first ",
        " move the ",
    ]
    .iter()
    .any(|p| l.contains(p))
}

/// "never mind", "cancel", "forget it": the person calls off a request.
fn is_dismissal(line: &str) -> bool {
    let l = lexicon::normalize(line);
    [
        "never mind",
        "nevermind",
        "cancel",
        "forget it",
        "forget about it",
        "stop",
        "nothing",
        "no thanks",
        "leave it",
    ]
    .iter()
    .any(|p| l == *p || l.starts_with(&format!("{p} ")) || l.ends_with(&format!(" {p}")))
}

/// "here with you", "in the drawer", "on the coffee table".
fn where_is(place: &Location) -> String {
    match place {
        Location::At(p) if p.as_str() == "user" => "with you".to_string(),
        Location::At(p) => format!("at the {p}"),
        Location::In(d) => format!("in the {d}"),
        Location::On(f) => format!("on the {f}"),
        Location::Held => "in my hand".to_string(),
        Location::Floor => "on the floor".to_string(),
    }
}

fn question_for(problem: &str) -> &'static str {
    if problem.starts_with("I can't find") {
        "Where should I look?"
    } else {
        "What should I do?"
    }
}

/// "cookies", "potato chips" (but not "glass").
fn is_plural(noun: &str) -> bool {
    noun.ends_with('s') && !noun.ends_with("ss")
}

/// "a pineapple", "an apple", "any cookies".
pub fn with_article(noun: &str) -> String {
    if is_plural(noun) {
        return format!("any {noun}");
    }
    let vowel = noun.chars().next().is_some_and(|c| "aeiou".contains(c));
    format!("{} {noun}", if vowel { "an" } else { "a" })
}
