//! Agent: the turn loop (thesis Algorithm 1). Vision O over the whole scene → feasibility F →
//! prompt → the model's constrained answer (what the person wants, or why not) → the planner's
//! shortest plan to it → validate → execute, and on failure: say why, ask, and read the person's
//! next line with the history, for a bounded number of rounds. No word list decides what a line
//! means: the model does, from the prompt.
//!
//! Owns the interaction history H and whether a question is pending. Talks to the front end only through
//! `Events`; must not print.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use crate::adapters::bridge::{Bridge, ExecError, GripperFaults, Skills};
use crate::adapters::link::RobotLink;
use crate::adapters::recording::{
    AnswerRecord, FaultRecord, FeasibilityRecord, RecordingError, SessionInfo, SessionWriter,
    StepRecord, Timings, TurnRecord, Validation,
};

use crate::adapters::llm::{Generation, LanguageModel, LlmError};
use crate::adapters::vision::{Detection, Faults};
use crate::domain::answer::{self, Aim, Answer, AnswerGrammar, Offer};
use crate::domain::feasibility::MotionPlanner;
use crate::domain::plan;
use crate::domain::prompt::{HistoryEntry, PromptBook, Turn};
use crate::domain::skills::{self, ReachTable, Step, Violation};
use crate::domain::world::{Change, Location, ObjectId, SiteId, World};
use crate::motion::robot::Robot;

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
    /// The line was empty or too long to plan from; the model was not asked.
    NotUnderstood,
    /// The robot understood and declined: furniture does not move, no skill does that.
    Declined,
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
            Self::Declined => "declined",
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
        error: answer::ParseError,
    },
}

/// A failed request or a question waiting for the person's next line.
#[derive(Debug, Clone)]
struct Pending {
    /// Guidance lines the person gave it so far.
    rounds: usize,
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
    /// The goals the plan being run is for (planned again when what it was made from changes).
    aims: Vec<Aim>,
    model: M,
    bridge: Box<dyn Bridge>,
    prompts: PromptBook,
    config: AgentConfig,
    /// The conversation so far (H): every line and answer, cut to the budget in the prompt.
    history: Vec<HistoryEntry>,
    pending: Option<Pending>,
    /// The answer being handled, until its line is ended.
    generation: Option<Generation>,
    /// The turn being handled, then the last one handled.
    record: TurnRecord,
    /// Where the time of every turn so far went.
    timings: Vec<Timings>,
    recorder: Option<SessionWriter>,
    /// What a ROS 2 link sent and received, for the recording (emptied after each turn).
    wire: Option<crate::adapters::recording::WireTap>,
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

/// A situation being staged (`Agent::world_mut`): the true world of a simulation, else the
/// belief; when it is dropped, the belief takes the staged world over and the robot follows it.
pub struct Staging<'a> {
    bridge: &'a mut dyn Bridge,
    belief: &'a mut World,
    simulated: bool,
}

impl std::ops::Deref for Staging<'_> {
    type Target = World;
    fn deref(&self) -> &World {
        self.bridge.link().truth().unwrap_or(self.belief)
    }
}

impl std::ops::DerefMut for Staging<'_> {
    fn deref_mut(&mut self) -> &mut World {
        if self.simulated
            && let Some(t) = self.bridge.link_mut().truth_mut()
        {
            return t;
        }
        self.belief
    }
}

impl Drop for Staging<'_> {
    fn drop(&mut self) {
        self.bridge.link_mut().restaged();
        if let Some(t) = self.bridge.link().truth() {
            *self.belief = t.map();
            look_round(self.bridge, self.belief);
        }
    }
}

/// A look round for every object of the scene's kinds, believed (`Bridge::look`): the frame.
fn look_round(bridge: &mut dyn Bridge, world: &mut World) -> Vec<Detection> {
    let all: Vec<ObjectId> = world.kinds.iter().map(|k| k.id.clone()).collect();
    bridge.look(world, &all)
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
    /// Holds the turn's `Offer` (`AnswerGrammar::offer`).
    pub grammar: AnswerGrammar,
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
        let planner = MotionPlanner::new(
            robot,
            &world,
            crate::domain::feasibility::cache_dir().as_deref(),
        );
        Self::with_planner(world, robot, model, prompts, config, planner)
    }

    /// `new` with the motion planner made already (`MotionPlanner::new` for this robot and world),
    /// so that a caller can make it while the model loads.
    pub fn with_planner(
        world: World,
        robot: &Robot,
        model: M,
        prompts: PromptBook,
        config: AgentConfig,
        planner: MotionPlanner,
    ) -> Self {
        let link = Box::new(crate::adapters::sim::SimRobot::new(
            robot,
            world.clone(),
            config.seed,
        ));
        Self::on_link(world, model, prompts, config, planner, link)
    }

    /// An agent driving the robot behind `link` (the simulated home, or a ROS 2 robot), with
    /// `world` as its map (what it has not seen of it is not believed).
    pub fn on_link(
        world: World,
        model: M,
        prompts: PromptBook,
        config: AgentConfig,
        planner: MotionPlanner,
        link: Box<dyn crate::adapters::link::RobotLink>,
    ) -> Self {
        let planner = Rc::new(RefCell::new(planner));
        // The fixed part of every prompt: evaluated now, before the first request, and the only
        // evaluated state the model reuses between turns (so an answer never depends on them).
        let mut model = model;
        model.warm_up(&prompts.preamble());
        let mut bridge = Box::new(Skills::new(planner.clone(), link));
        let mut belief = world.map();
        look_round(&mut *bridge, &mut belief);
        Agent {
            initial_world: world,
            world: belief,
            bridge,
            planner,
            reach: ReachTable::default(),
            aims: Vec::new(),
            model,
            prompts,
            config,
            history: Vec::new(),
            pending: None,
            generation: None,
            record: TurnRecord::default(),
            timings: Vec::new(),
            recorder: None,
            wire: None,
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
        let mut writer = {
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
        writer.set_wire_tap(self.wire.clone());
        if let Some(old) = self.recorder.replace(writer) {
            let _ = old.finish();
        }
        self.session = Some(info.clone());
        Ok(())
    }

    /// Where the ROS 2 link leaves what it sends and receives: recorded with each turn from the
    /// next recording started on.
    pub fn set_wire_tap(&mut self, tap: crate::adapters::recording::WireTap) {
        self.wire = Some(tap);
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
        self.bridge.link_mut().camera_faults_mut().map(|f| &*f)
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
            "hide" | "show" | "unhide" | "lighting" | "dark" => {
                match self.bridge.link_mut().camera_faults_mut() {
                    Some(f) => f.apply(command, &self.world),
                    None => Err(camera_only.into()),
                }
            }
            "slip" => match self.bridge.faults_mut() {
                Some(f) => f.apply(command, &self.world),
                None => Err("this gripper is not simulated; faults cannot be injected".into()),
            },
            "clear" | "none" => {
                let camera = self
                    .bridge
                    .link_mut()
                    .camera_faults_mut()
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

    /// The world, to stage a situation (tests, datasets, evaluation): in a simulation the true
    /// world, which the robot's belief then takes over as it is (a staged situation is told to
    /// the robot); changes made here are not recorded, and `reset` undoes them.
    pub fn world_mut(&mut self) -> Staging<'_> {
        let simulated = self.bridge.link().truth().is_some();
        Staging {
            bridge: &mut *self.bridge,
            belief: &mut self.world,
            simulated,
        }
    }

    /// Changes the true world of a simulation without the robot knowing (a person moves
    /// something while it is not looking): its belief learns of it only by looking. False when
    /// there is no simulation behind the robot.
    pub fn behind_its_back(&mut self, change: impl FnOnce(&mut World)) -> bool {
        match self.bridge.link_mut().truth_mut() {
            Some(t) => {
                change(t);
                true
            }
            None => false,
        }
    }

    /// What the robot believes: the world it plans in and tells the model about.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world as it is: the simulation's (what goals are judged on), else the belief.
    pub fn truth(&self) -> &World {
        self.bridge.link().truth().unwrap_or(&self.world)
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
        self.pending.is_some()
    }

    /// The conversation so far.
    pub fn history(&self) -> &[HistoryEntry] {
        &self.history
    }

    /// Back to the scene as loaded, with no request in progress (faults stay).
    pub fn reset(&mut self) {
        *self.world_mut() = self.initial_world.clone();
        self.history.clear();
        self.pending = None;
        if let Some(r) = self.recorder.as_mut() {
            let written = r.reset(&self.world);
            self.recorded(written);
        }
    }

    /// Replaces the scene as loaded by a copy with other object names and kinds but the same
    /// furniture and geometry (the dataset's relabelled homes: the motion planner built for the
    /// scene still holds), and goes back to it.
    pub fn relabel_scene(&mut self, world: World) {
        debug_assert_eq!(world.furniture.len(), self.initial_world.furniture.len());
        debug_assert_eq!(world.objects.len(), self.initial_world.objects.len());
        self.initial_world = world;
        self.reset();
    }

    /// Drops the request in progress and the conversation (the world stays as it is).
    pub fn forget_task(&mut self) {
        self.pending = None;
        self.history.clear();
    }

    /// Builds the turn's prompt and grammar for `line`: vision over every object, F for what
    /// is seen or was named, the whole perceived scene in the prompt, and every answer the
    /// scene allows in the grammar (the model decides which).
    fn prepare(&mut self, line: &str) -> Prepared {
        // Perceive: what the camera sees of every object.
        let started = Instant::now();
        let detections = look_round(&mut *self.bridge, &mut self.world);
        self.record.timings.vision_s = started.elapsed().as_secs_f64();
        let seen: Vec<ObjectId> = detections
            .iter()
            .filter(|d| d.seen.is_some())
            .map(|d| d.object.clone())
            .collect();
        // Constrain: the objects this turn may name, and what the arm can reach of them.
        let said = said_phrases(&self.history, line);
        let objects = offered_objects(&self.world, &seen, &said);
        let started = Instant::now();
        self.reach = self.planner.borrow_mut().table_for(&self.world, &objects);
        self.record.timings.feasibility_s = started.elapsed().as_secs_f64();
        let (feasibility, unreachable) = self.feasibility_lines(&objects, &seen);
        // Render: the prompt's blocks and the answer grammar over the same offer.
        let dark = self
            .bridge
            .link_mut()
            .camera_faults_mut()
            .is_some_and(|f| f.lighting);
        let vision = vision_lines(&self.world, &detections, dark);
        let offer = Offer {
            ambiguous: ambiguous_categories(&self.world, &seen),
            objects,
            seen,
            held: self.world.robot.holding.clone(),
            unreachable,
            unseen_phrases: said,
            ..Offer::scene(&self.world)
        };
        let turn = Turn {
            history: self.history.clone(),
            user: line.to_string(),
            vision,
            feasibility,
        };
        let prompt = self.prompts.render(&turn);
        let grammar = AnswerGrammar::new(&offer);
        Prepared {
            turn,
            prompt,
            grammar,
            detections,
        }
    }

    /// The feasibility block (`every other object 1`, `O 0`, `O 1 after moving B`) over the
    /// offered objects the camera sees, and those it says are out of reach; every offered
    /// object's feasibility goes into the turn's record.
    fn feasibility_lines(
        &mut self,
        objects: &[ObjectId],
        seen: &[ObjectId],
    ) -> (Vec<String>, Vec<ObjectId>) {
        let mut unreachable = Vec::new();
        let mut lines = Vec::new();
        for o in objects {
            let f = skills::feasibility(&self.reach, o);
            self.record.feasibility.push(FeasibilityRecord {
                object: o.to_string(),
                feasible: f.feasible,
                cost: f.cost,
                reason: f.reason.clone(),
            });
            if !seen.contains(o) {
                continue;
            }
            match (&f.feasible, self.reach.get(o)) {
                (true, _) => {}
                (false, Err(Violation::Blocked { by, .. })) if objects.contains(&by) => {
                    lines.push(format!("{o} 1 after moving {by}"));
                }
                (false, _) => {
                    unreachable.push(o.clone());
                    lines.push(format!("{o} 0"));
                }
            }
        }
        let lines = if lines.is_empty() {
            vec!["every object 1".to_string()]
        } else {
            let mut f = vec!["every other object 1".to_string()];
            f.extend(lines);
            f
        };
        (lines, unreachable)
    }

    /// Handles one line from the person: a new request, or an answer to the robot's question.
    /// What happened is kept (`last_turn`) and recorded.
    pub fn handle(&mut self, line: &str, events: &mut dyn Events) -> Result<Outcome, AgentError> {
        self.record = TurnRecord {
            line: line.trim().to_string(),
            guidance: self.pending.is_some(),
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
        } else if let Some(t) = &self.wire {
            t.lock().unwrap_or_else(|p| p.into_inner()).clear();
        }
        result
    }

    /// Asks the model about `line` and parses its answer.
    fn ask(
        &mut self,
        line: &str,
        events: &mut Tee<'_>,
    ) -> Result<Option<(Prepared, Answer)>, AgentError> {
        let prepared = self.prepare(line);
        self.record.prompt = Some(prepared.prompt.clone());
        self.record.grammar = Some(prepared.grammar.gbnf());
        self.record.detections = prepared.detections.clone();
        let started = Instant::now();
        events.generation_started = started;
        let generation = self
            .model
            .generate(&prepared.prompt, &prepared.grammar, &mut |t| {
                events.robot_text(t)
            });
        self.record.timings.planner_s = started.elapsed().as_secs_f64();
        let generation = generation?;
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
        self.record.bits = prepared.grammar.bits(&generation.text);
        tracing::info!(
            prompt_tokens = generation.prompt_tokens,
            reused_tokens = generation.reused_tokens,
            generated_tokens = generation.generated_tokens,
            prefill_secs = generation.prefill_secs,
            decode_secs = generation.decode_secs,
            bits = self.record.bits,
            "answer generated"
        );
        if generation.cancelled {
            events.robot_done(&generation);
            return Ok(None);
        }
        let answer =
            prepared
                .grammar
                .parse(&generation.text)
                .map_err(|error| AgentError::Unparseable {
                    text: generation.text.clone(),
                    error,
                });
        if answer.is_err() {
            events.robot_done(&generation);
        }
        let answer = answer?;
        // The plan the planner derives is shown on the answer's line.
        self.generation = Some(generation);
        Ok(Some((prepared, answer)))
    }

    /// One turn in phases: understand (the model's answer to the prepared prompt — perceived,
    /// constrained and rendered by `prepare` — asked again after a search when it cannot see
    /// what was asked for), then act on its goals (`pursue`) or report (`respond`); a problem
    /// ends in a question to the person (`ask_for_guidance`).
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
        if line.is_empty() {
            return Ok(Outcome::NotUnderstood);
        }
        let origin = self.person_site();
        let Some((mut prepared, mut answer)) = self.ask(line, events)? else {
            return Ok(Outcome::Cancelled);
        };
        self.believe_told(&answer);
        // Before asking where something is — the model cannot see it, or its goals move
        // something the robot has not seen — look where it is likely to be, then ask the model
        // again with what the camera saw there.
        if self.config.autonomous_retries
            && self.pending.is_none()
            && let Some(o) = self.missing(&answer)
        {
            self.end_answer(events, None);
            if self.search(&o, &origin, events) {
                match self.ask(line, events)? {
                    Some((p, a)) => (prepared, answer) = (p, a),
                    None => return Ok(Outcome::Cancelled),
                }
                self.believe_told(&answer);
            }
        }
        self.history.push(HistoryEntry::user(line));
        let text = answer.to_string();
        let turned = match &answer {
            Answer::Goals(aims) => self.pursue(aims, text, &origin, events)?,
            other => self.respond(other, text, &prepared, events),
        };
        Ok(match turned {
            Turned::Ended(outcome) => outcome,
            Turned::Ask { problem, question } => self.ask_for_guidance(problem, question, events),
        })
    }

    /// Believes what the answer says the person told of where things are (`O is in D`): the
    /// belief holds them there until the robot looks.
    fn believe_told(&mut self, answer: &Answer) {
        let Answer::Goals(aims) = answer else { return };
        let mut told = Vec::new();
        for a in aims {
            if let Aim::Told(o, at) = a {
                match self.world.tell(o, at) {
                    Ok(()) => told.push(o.clone()),
                    Err(e) => tracing::warn!(object = %o, "not believed: {e}"),
                }
            }
        }
        // F for them where they are said to be.
        let table = self.planner.borrow_mut().table_for(&self.world, &told);
        self.reach.entries.extend(table.entries);
    }

    /// The object an answer needs that the robot does not know where to find: the one it
    /// cannot see (of the scene's kinds), or the first its goals move that it has neither seen
    /// nor been told of.
    fn missing(&self, answer: &Answer) -> Option<ObjectId> {
        match answer {
            Answer::CannotSee(x) => self
                .world
                .kind(&ObjectId::new(x.as_str()))
                .map(|k| k.id.clone()),
            Answer::Goals(aims) => self.unlocated(aims).cloned(),
            _ => None,
        }
    }

    /// The first object `aims` move that is nowhere in the belief.
    fn unlocated<'a>(&self, aims: &'a [Aim]) -> Option<&'a ObjectId> {
        aims.iter()
            .filter_map(Aim::moved)
            .find(|o| self.world.object(o).is_none())
    }

    /// Act: the planner's first shortest plan to the model's goals, run; or why there is none.
    fn pursue(
        &mut self,
        aims: &[Aim],
        text: String,
        origin: &SiteId,
        events: &mut Tee<'_>,
    ) -> Result<Turned, AgentError> {
        if let Some(o) = self.unlocated(aims).cloned() {
            self.end_answer(events, None);
            self.history
                .push(HistoryEntry::robot(&format!("{text} (not seen)")));
            self.record.reply = Some(text);
            let (problem, question) = self.explain_unseen(o.as_str());
            return Ok(Turned::Ask { problem, question });
        }
        let heard: Vec<String> = aims
            .iter()
            .filter_map(|a| match a {
                Aim::Told(o, at) => {
                    let verb = if is_plural(o.as_str()) { "are" } else { "is" };
                    Some(format!("the {o} {verb} {}", where_is(at)))
                }
                _ => None,
            })
            .collect();
        if heard.len() == aims.len() {
            self.end_answer(events, None);
            self.history.push(HistoryEntry::robot(&text));
            self.record.reply = Some(text);
            events.say(&format!(
                "OK: {}. What would you like me to do?",
                and_list(&heard)
            ));
            self.pending = None;
            return Ok(Turned::Ended(Outcome::Done {
                changes: Vec::new(),
            }));
        }
        let started = Instant::now();
        self.aims = aims.to_vec();
        let reclosed = plan::reclosed(aims, &self.world);
        self.aims.extend(reclosed.into_iter().map(Aim::Close));
        let planned = plan::plan_goals(aims, &self.world, &self.reach, origin);
        self.record.timings.validation_s = started.elapsed().as_secs_f64();
        match planned {
            plan::Planned::AlreadyMet => {
                self.end_answer(events, None);
                self.history.push(HistoryEntry::robot(&text));
                self.record.reply = Some(text);
                events.say(&self.already_met(aims));
                self.pending = None;
                Ok(Turned::Ended(Outcome::Done {
                    changes: Vec::new(),
                }))
            }
            plan::Planned::Plan { plan, .. } => {
                self.end_answer(events, Some(&plan));
                let reply = format!("{text} {plan}");
                self.history.push(HistoryEntry::robot(&reply));
                self.record.reply = Some(reply);
                self.execute(plan, origin, events).map(Turned::Ended)
            }
            plan::Planned::NoPlan => {
                self.end_answer(events, None);
                self.history
                    .push(HistoryEntry::robot(&format!("{text} (no plan)")));
                self.record.reply = Some(text);
                // An object the goals move that the arm cannot get to says why, and so does
                // a top the hand cannot get above; else the plan is too long.
                let unreachable = aims
                    .iter()
                    .filter_map(Aim::moved)
                    .find_map(|o| match self.reach.get(o) {
                        Err(Violation::Blocked { .. }) | Ok(_) => None,
                        Err(v) if self.world.robot.holding.as_ref() != Some(o) => Some(v),
                        Err(_) => None,
                    })
                    .or_else(|| {
                        aims.iter().find_map(|a| match a {
                            Aim::PutOn(o, site) | Aim::PutInto(o, site) => {
                                self.reach.can_put(o, site).err()
                            }
                            _ => None,
                        })
                    });
                let problem = match unreachable {
                    Some(v) => format!("{v}."),
                    None => format!(
                        "I can't find a plan of at most {} steps that does that.",
                        plan::MAX_STEPS
                    ),
                };
                // Not "where should I look?": nothing is missing, the goals are.
                Ok(Turned::Ask {
                    problem,
                    question: Some("What should I do?".to_string()),
                })
            }
            plan::Planned::TooLarge { states } => {
                self.end_answer(events, None);
                self.history
                    .push(HistoryEntry::robot(&format!("{text} (too much to plan)")));
                self.record.reply = Some(text);
                Ok(Turned::Ask {
                    problem: format!(
                        "That needs more planning than I can do at once (I stopped after {states} plan states)."
                    ),
                    question: Some("Could you ask for fewer things at a time?".to_string()),
                })
            }
        }
    }

    /// Report: an answer without goals — a refusal, a question back, what the robot sees.
    fn respond(
        &mut self,
        answer: &Answer,
        text: String,
        prepared: &Prepared,
        events: &mut Tee<'_>,
    ) -> Turned {
        self.end_answer(events, None);
        self.history.push(HistoryEntry::robot(&text));
        self.record.reply = Some(text);
        match answer {
            Answer::CannotSee(x) => {
                let (problem, question) = self.explain_unseen(x);
                Turned::Ask { problem, question }
            }
            Answer::CannotReach(o) => Turned::Ask {
                problem: self.explain_unreachable(o),
                question: None,
            },
            Answer::CannotMove(f) => {
                events.say(&format!(
                    "The {f} is furniture: I can't move it. What else can I do for you?"
                ));
                self.pending = None;
                Turned::Ended(Outcome::Declined)
            }
            Answer::CannotDo(r) => {
                events.say(&format!(
                    "I can't do that ({}). What else can I do for you?",
                    r.text()
                ));
                self.pending = None;
                Turned::Ended(Outcome::Declined)
            }
            Answer::Which(c) => {
                let members: Vec<String> = prepared
                    .grammar
                    .offer()
                    .seen
                    .iter()
                    .filter(|o| {
                        self.world
                            .object(o)
                            .is_some_and(|x| x.categories.iter().any(|k| k == c))
                    })
                    .map(|o| format!("the {o}"))
                    .collect();
                let question = format!("Which {c} do you mean: {}?", or_list(&members));
                Turned::Ask {
                    problem: String::new(),
                    question: Some(question),
                }
            }
            Answer::ListSeen => {
                events.say(&self.what_i_see(&prepared.detections));
                Turned::Ended(Outcome::Done {
                    changes: Vec::new(),
                })
            }
            Answer::WhereIs(o) => {
                events.say(&self.where_seen(o, &prepared.detections));
                Turned::Ended(Outcome::Done {
                    changes: Vec::new(),
                })
            }
            Answer::Nothing => {
                let outcome = if self.pending.take().is_some() {
                    events.say("OK, I'll leave it. What else can I do for you?");
                    Outcome::Dropped
                } else {
                    events.say("OK.");
                    Outcome::Done {
                        changes: Vec::new(),
                    }
                };
                Turned::Ended(outcome)
            }
            Answer::Goals(_) => unreachable!("goals are pursued, not answered"),
        }
    }

    /// Ends the answer's line: the planner's plan after the model's goal, then done.
    fn end_answer(&mut self, events: &mut Tee<'_>, plan: Option<&plan::Plan>) {
        if let Some(p) = plan {
            events.inner.robot_text(&format!(" {p}"));
        }
        if let Some(g) = self.generation.take() {
            events.robot_done(&g);
        }
    }

    /// After a failure: ask the person (the next line is read with this in the history), or
    /// give up once the guidance rounds are used.
    fn ask_for_guidance(
        &mut self,
        problem: String,
        question: Option<String>,
        events: &mut Tee<'_>,
    ) -> Outcome {
        let used = self.pending.as_ref().map_or(0, |p| p.rounds + 1);
        if used < self.config.max_guidance_rounds {
            let question = question.unwrap_or_else(|| question_for(&problem).to_string());
            events.say(format!("{problem} {question}").trim());
            self.pending = Some(Pending { rounds: used });
            Outcome::NeedsGuidance
        } else {
            let rounds = self.config.max_guidance_rounds;
            events.say(
                format!(
                    "{problem} I could not do it{}. What would you like me to do next?",
                    if rounds == 0 {
                        String::new()
                    } else {
                        format!(
                            " after {rounds} round{} of guidance",
                            if rounds == 1 { "" } else { "s" }
                        )
                    }
                )
                .trim(),
            );
            self.pending = None;
            Outcome::GaveUp
        }
    }

    /// Validates `plan` and runs it step by step.
    fn execute(
        &mut self,
        plan: plan::Plan,
        origin: &SiteId,
        events: &mut Tee<'_>,
    ) -> Result<Outcome, AgentError> {
        let valid = match self.validate(plan, origin) {
            Err(rejection) => {
                self.history.push(HistoryEntry::robot(&format!(
                    "(plan rejected: {rejection})"
                )));
                return Ok(self.ask_for_guidance(
                    format!("I won't start that plan: {rejection}."),
                    None,
                    events,
                ));
            }
            Ok(v) => v,
        };
        let before = self.world.symbolic();
        let started = Instant::now();
        let ran = self.run_steps(&valid, origin, events);
        self.record.timings.execution_s = started.elapsed().as_secs_f64();
        let changes = before.diff(&self.world.symbolic());
        self.record.changes = changes.iter().map(|c| c.to_string()).collect();
        events.world_changed(&changes);
        Ok(match ran {
            Ran::SawTold(o) => {
                // Planned again from what the camera saw, to the same goals.
                let more = self.replan_after_seeing(&o, origin, events)?;
                match more {
                    Outcome::Done { changes: later } => {
                        let mut all = changes;
                        all.extend(later);
                        Outcome::Done { changes: all }
                    }
                    other => other,
                }
            }
            Ran::Stopped => {
                self.pending = None;
                Outcome::Cancelled
            }
            Ran::All => {
                self.pending = None;
                Outcome::Done { changes }
            }
            Ran::Failed {
                number,
                step,
                error,
                retried,
            } => {
                self.history.push(HistoryEntry::robot(&format!(
                    "(step {number} \"{step}\" failed: {error})"
                )));
                let again = if retried { ", again" } else { "" };
                self.ask_for_guidance(
                    format!("Step {number} \"{step}\" failed: {error}{again}."),
                    None,
                    events,
                )
            }
        })
    }

    /// After the camera saw `o` where the person said it is: F for what the goals move, from the
    /// belief now, and the shortest plan from here to the turn's goals, run.
    fn replan_after_seeing(
        &mut self,
        o: &ObjectId,
        origin: &SiteId,
        events: &mut Tee<'_>,
    ) -> Result<Outcome, AgentError> {
        let aims = self.aims.clone();
        let moved: Vec<ObjectId> = aims.iter().filter_map(Aim::moved).cloned().collect();
        let table = self.planner.borrow_mut().table_for(&self.world, &moved);
        self.reach.entries.extend(table.entries);
        let outcome = match plan::plan_goals(&aims, &self.world, &self.reach, origin) {
            plan::Planned::AlreadyMet => Outcome::Done {
                changes: Vec::new(),
            },
            plan::Planned::Plan { plan, .. } => {
                events.say(&format!("I see the {o}. From here: {plan}"));
                self.history
                    .push(HistoryEntry::robot(&format!("(seen the {o}) {plan}")));
                self.execute(plan, origin, events)?
            }
            plan::Planned::NoPlan | plan::Planned::TooLarge { .. } => {
                let problem = match self.reach.get(o) {
                    Err(v) => format!("I see the {o}, but {v}."),
                    Ok(_) => format!("I see the {o}, but I can't find a plan from here."),
                };
                self.ask_for_guidance(problem, Some("What should I do?".to_string()), events)
            }
        };
        Ok(outcome)
    }

    /// The validator's verdict on `plan`, timed and kept in the turn's record.
    fn validate(
        &mut self,
        plan: plan::Plan,
        origin: &SiteId,
    ) -> Result<plan::ValidatedPlan, Box<plan::Rejection>> {
        let started = Instant::now();
        let validated = plan::validate(plan, &self.world, &self.reach, origin);
        self.record.timings.validation_s += started.elapsed().as_secs_f64();
        self.record.validation = Some(match &validated {
            Ok(_) => Validation::Passed,
            Err(r) => Validation::Rejected {
                reason: r.to_string(),
            },
        });
        validated
    }

    /// Runs a validated plan's steps in order until one fails or the person stops it (Ctrl-C,
    /// or `/stop before N`). A grasp that came back empty is tried once more at once when
    /// autonomous retries are on (the object is where it was).
    fn run_steps(
        &mut self,
        valid: &plan::ValidatedPlan,
        origin: &SiteId,
        events: &mut Tee<'_>,
    ) -> Ran {
        let total = valid.steps().len();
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
                events.say(&format!(
                    "Stopped before step {} \"{step}\", as you asked.",
                    i + 1
                ));
                return Ran::Stopped;
            }
            let told_before = self.world.told.clone();
            let mut shown = self.run_step(i + 1, total, step, origin, events);
            let mut retried = false;
            // The hand closed on nothing: the camera has looked again; an object no longer
            // seen where it was is not there to grasp again.
            if let Err(ExecError::Slipped { object, .. }) = &shown
                && self.world.object(object).is_none()
            {
                shown = Err(ExecError::NotThere {
                    object: object.clone(),
                    place: "there any more".to_string(),
                });
            }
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
                shown = self.run_step(i + 1, total, step, origin, events);
                retried = true;
            }
            if let Err(error) = shown {
                return Ran::Failed {
                    number: i + 1,
                    step: step.clone(),
                    error,
                    retried,
                };
            }
            // Where it was told an object is, the robot looks closely; once it has seen one, the
            // rest of the plan (made from a guess of where it lies) is made again.
            if i + 1 < total {
                if let Some(o) = self.told_in_view() {
                    self.bridge.peek_closely(&mut self.world, &o);
                }
                if let Some(o) = told_before.iter().find(|o| {
                    !self.world.told.contains(*o)
                        && self.world.object(o).is_some()
                        && self.world.robot.holding.as_ref() != Some(*o)
                }) {
                    return Ran::SawTold(o.clone());
                }
            }
        }
        Ran::All
    }

    /// An object believed only on the person's word at the furniture the robot stands at (in a
    /// drawer there that is open).
    fn told_in_view(&self) -> Option<ObjectId> {
        let w = &self.world;
        w.told
            .iter()
            .find(|o| {
                w.object(o).is_some_and(|x| {
                    let open = match w.location_of(x) {
                        Location::In(d) => w.drawer(&d).is_some_and(|d| d.is_open()),
                        _ => true,
                    };
                    open && w.furniture_holding(x).map(|f| &f.id) == Some(&w.robot.at)
                })
            })
            .cloned()
    }

    /// "The apple is already with you.", "I am already at the sofa."
    fn already_met(&self, aims: &[Aim]) -> String {
        let s = self.world.symbolic();
        let said: Vec<String> = aims
            .iter()
            .filter_map(|a| {
                let Some(o) = a.moved() else {
                    return match a {
                        Aim::GoTo(site) => Some(format!("I am already at the {site}.")),
                        Aim::GoToRoom(r) => Some(format!("I am already in the {r}.")),
                        Aim::Open(d) => Some(format!("The {d} is already open.")),
                        Aim::Close(d) => Some(format!("The {d} is already closed.")),
                        _ => None,
                    };
                };
                let place = s.locations.get(o)?;
                let verb = if is_plural(o.as_str()) { "are" } else { "is" };
                Some(format!("The {o} {verb} already {}.", where_is(place)))
            })
            .collect();
        if said.is_empty() {
            "That is done already.".to_string()
        } else {
            said.join(" ")
        }
    }

    /// "I see the apple and the banana on the kitchen table, …", from this turn's detections.
    fn what_i_see(&self, detections: &[Detection]) -> String {
        let mut by_place: Vec<(String, Vec<String>)> = Vec::new();
        for d in detections {
            let Some((loc, _)) = &d.seen else { continue };
            let place = where_is(loc);
            let name = format!("the {}", d.object);
            match by_place.iter_mut().find(|(p, _)| *p == place) {
                Some((_, names)) => names.push(name),
                None => by_place.push((place, vec![name])),
            }
        }
        if by_place.is_empty() {
            return "I don't see any objects from here.".to_string();
        }
        let parts: Vec<String> = by_place
            .iter()
            .map(|(p, names)| format!("{} {p}", and_list(names)))
            .collect();
        format!("I see {}.", parts.join("; "))
    }

    /// Where vision saw `o` this turn.
    fn where_seen(&self, o: &ObjectId, detections: &[Detection]) -> String {
        let verb = if is_plural(o.as_str()) { "are" } else { "is" };
        match detections
            .iter()
            .find(|d| &d.object == o)
            .and_then(|d| d.seen.as_ref())
        {
            Some((loc, _)) => format!("The {o} {verb} {}.", where_is(loc)),
            None => format!("I can't see the {o} from here."),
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
        // What the camera sees after every step (from where the robot now stands, into a
        // drawer it opened) is believed.
        look_round(&mut *self.bridge, &mut self.world);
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

    /// Before asking where something is: look from where it is likely to be first — furniture
    /// that keeps its category or holds things like it (`World::likely_sites`), in any room —
    /// then from the other places of this room, nearest first; at most `SEARCH_VIEWPOINTS`,
    /// driving there for real, and say what was tried. Whether the object was seen. Nothing is
    /// searched for when the camera is dark.
    fn search(&mut self, o: &ObjectId, origin: &SiteId, events: &mut Tee<'_>) -> bool {
        if self.world.robot.holding.as_ref() == Some(o) {
            return false;
        }
        let first = self.bridge.look(&mut self.world, std::slice::from_ref(o));
        if first
            .iter()
            .any(|d| d.unseen == Some(crate::adapters::vision::Unseen::Dark))
            || first.iter().any(|d| d.seen.is_some())
        {
            return false;
        }
        let here = self.world.robot.at.clone();
        let views = views_for(&self.world, o, self.bridge.link());
        if views.is_empty() {
            return false;
        }
        let likely: Vec<&str> = views
            .iter()
            .filter(|v| v.likely)
            .map(|v| v.site.as_str())
            .collect();
        events.say(&if likely.is_empty() {
            format!(
                "I can't see the {o} from the {here}; I'll look where I can't see from here."
            )
        } else {
            format!(
                "I can't see the {o} from the {here}; I'll look where things like it are kept ({}){}.",
                likely.join(", "),
                if likely.len() < views.len() {
                    " and where I can't see from here"
                } else {
                    ""
                }
            )
        });
        let started = Instant::now();
        let record = &mut self.record;
        let Looked { tried, found } = look_from(
            &views,
            Body {
                world: &mut self.world,
                bridge: &mut *self.bridge,
            },
            o,
            origin,
            &self.reach,
            |k, total, step, shown, motion| {
                events.step(k + 1, total, step, &shown);
                record.steps.push(StepRecord {
                    step: format!("{step} (looking for the {o})"),
                    error: shown.as_ref().err().map(|e| e.to_string()),
                    trajectory: motion,
                });
            },
        );
        self.record.timings.execution_s += started.elapsed().as_secs_f64();
        if tried.is_empty() {
            return false;
        }
        let tried: Vec<String> = tried.iter().map(ToString::to_string).collect();
        events.say(&if found {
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
        found
    }

    /// Why `x` is not seen, in plain words, and the question that goes with it.
    fn explain_unseen(&mut self, x: &str) -> (String, Option<String>) {
        if self.world.kind(&ObjectId::new(x)).is_none() {
            return (
                format!("I can't find {} here.", with_article(x)),
                Some("Where should I look?".to_string()),
            );
        }
        let dark = self
            .bridge
            .link_mut()
            .camera_faults_mut()
            .is_some_and(|f| f.lighting);
        let problem = if dark {
            format!("My camera image is too dark: I can't see the {x}.")
        } else {
            format!("I can't see the {x}.")
        };
        let verb = if is_plural(x) { "are they" } else { "is it" };
        (problem, Some(format!("Where {verb}?")))
    }

    /// Why `o` cannot be reached, from feasibility.
    fn explain_unreachable(&self, o: &ObjectId) -> String {
        match self.reach.get(o) {
            Err(Violation::Blocked { by, .. }) => {
                format!("The {o} is out of my reach behind the {by}.")
            }
            _ => match skills::feasibility(&self.reach, o).reason {
                Some(r) => format!("I can't reach the {o}: {r}."),
                None => format!("I think I can't reach the {o}."),
            },
        }
    }
}

/// "the apple, the banana and the orange".
/// Every phrase the person said this conversation, sorted and unique: an unseen object they
/// named may still be a goal (they may have said where it is), and any phrase of it may be what
/// is not seen.
fn said_phrases(history: &[HistoryEntry], line: &str) -> Vec<String> {
    let mut said: Vec<String> = history
        .iter()
        .filter(|h| h.speaker == crate::domain::prompt::Speaker::User)
        .flat_map(|h| answer::phrases(&h.text))
        .collect();
    said.extend(answer::phrases(line));
    said.sort();
    said.dedup();
    said
}

/// The objects a turn may name: those seen, those whose name (or a word of it, three letters
/// or more) the person said, and the one in the hand; in the scene's order, the held one last.
fn offered_objects(world: &World, seen: &[ObjectId], said: &[String]) -> Vec<ObjectId> {
    let named = |o: &ObjectId| {
        said.binary_search(&o.to_string()).is_ok()
            || o.as_str()
                .split(' ')
                .filter(|w| w.len() >= 3)
                .any(|w| said.binary_search(&w.to_string()).is_ok())
    };
    let mut objects: Vec<ObjectId> = world
        .kinds
        .iter()
        .map(|k| &k.id)
        .filter(|o| seen.contains(o) || named(o))
        .cloned()
        .collect();
    if let Some(h) = &world.robot.holding
        && !objects.contains(h)
    {
        objects.push(h.clone());
    }
    objects
}

/// The vision block: what the camera sees, grouped by where it is in the scene's order ("on
/// kitchen table: apple (fruit), …"), then the furniture, places, rooms, drawers, where the
/// robot is and what it holds, and where the person is.
fn vision_lines(world: &World, detections: &[Detection], dark: bool) -> Vec<String> {
    let user = world.person_place().map(|p| p.id.clone());
    let mut groups: Vec<(String, Vec<String>)> = Vec::new();
    for d in detections {
        let Some((loc, _)) = &d.seen else { continue };
        let what = match world.object(&d.object).map(|o| o.categories.join(", ")) {
            Some(c) if !c.is_empty() => format!("{} ({c})", d.object),
            _ => d.object.to_string(),
        };
        let place = match loc {
            Location::Held => "in my hand".to_string(),
            Location::In(drawer) => format!("in {drawer}"),
            Location::Inside(c) => format!("in {c}"),
            Location::At(p) if Some(p) == user.as_ref() => "with you".to_string(),
            Location::At(p) => format!("at {p}"),
            Location::On(s) => format!("on {s}"),
            Location::Floor => "on the floor".to_string(),
        };
        match groups.iter_mut().find(|(p, _)| *p == place) {
            Some((_, items)) => items.push(what),
            None => groups.push((place, vec![what])),
        }
    }
    let mut vision: Vec<String> = groups
        .into_iter()
        .map(|(place, items)| format!("{place}: {}", items.join(", ")))
        .collect();
    if vision.is_empty() {
        vision.push(if dark {
            "no objects (too dark)".to_string()
        } else {
            "no objects".to_string()
        });
    }
    vision.push(format!(
        "furniture: {}",
        world
            .furniture
            .iter()
            .map(|f| if f.container {
                format!("{} (container)", f.id)
            } else {
                f.id.to_string()
            })
            .collect::<Vec<_>>()
            .join(", ")
    ));
    if !world.places.is_empty() {
        vision.push(format!(
            "places: {}",
            world
                .places
                .iter()
                .map(|p| if p.description.is_empty() {
                    p.id.to_string()
                } else {
                    format!("{} ({})", p.id, p.description)
                })
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    if !world.rooms.is_empty() {
        let rooms: Vec<&str> = world.rooms.iter().map(|r| r.name.as_str()).collect();
        vision.push(format!("rooms: {}", rooms.join(", ")));
    }
    for d in &world.drawers {
        let state = if d.is_open() { "open" } else { "closed" };
        vision.push(format!("{} {state} in {}", d.id, d.cabinet));
    }
    let at = &world.robot.at;
    vision.push(match &world.robot.holding {
        Some(h) => format!("me at {at} holding {h}"),
        None => format!("me at {at}, hand empty"),
    });
    if let Some(u) = &user {
        vision.push(format!("you at {u}"));
    }
    vision
}

/// The categories of which the camera sees more than one object ("which fruit?").
fn ambiguous_categories(world: &World, seen: &[ObjectId]) -> Vec<String> {
    world
        .categories()
        .into_iter()
        .filter(|c| {
            seen.iter()
                .filter(|o| {
                    world
                        .object(o)
                        .is_some_and(|x| x.categories.iter().any(|k| k == c))
                })
                .count()
                > 1
        })
        .collect()
}

/// How the steps of a validated plan ran (`Agent::run_steps`).
enum Ran {
    All,
    /// The camera saw, where the person said, an object the plan was made for on their word:
    /// the rest of the plan came from a guess.
    SawTold(ObjectId),
    /// The person stopped it before a step.
    Stopped,
    /// Step `number` (from 1) failed; `retried`: after a second grasp.
    Failed {
        number: usize,
        step: Step,
        error: ExecError,
        retried: bool,
    },
}

/// How a turn's decision ended: by itself, or in a problem to say and a question to ask.
enum Turned {
    Ended(Outcome),
    Ask {
        problem: String,
        question: Option<String>,
    },
}

/// A place a search looks from, and whether it was chosen for what is kept there.
#[derive(Debug, Clone, PartialEq)]
pub struct SearchView {
    pub site: SiteId,
    pub likely: bool,
}

/// What a search moves and looks with: the robot (its skills and camera) and its belief.
pub struct Body<'a> {
    pub world: &'a mut World,
    pub bridge: &'a mut dyn Bridge,
}

/// What a search did: the sites the robot got to and looked from, in order, and whether the
/// camera saw the object from the last of them.
#[derive(Debug, Clone, PartialEq)]
pub struct Looked {
    pub tried: Vec<SiteId>,
    pub found: bool,
}

/// Goes to each view in turn and looks for `o` from there, until the camera sees it. Every step
/// is passed to `on_step` (its index, how many views there are, the step, how it went and what
/// moved); a view the robot cannot get to is passed over.
pub fn look_from(
    views: &[SearchView],
    robot: Body<'_>,
    o: &ObjectId,
    origin: &SiteId,
    reach: &ReachTable,
    mut on_step: impl FnMut(usize, usize, &Step, Result<(), ExecError>, crate::adapters::bridge::Motion),
) -> Looked {
    let mut looked = Looked {
        tried: Vec::new(),
        found: false,
    };
    for (k, SearchView { site, .. }) in views.iter().enumerate() {
        let step = Step::GoTo(site.clone());
        let (result, motion) = match robot.bridge.execute(robot.world, &step, origin, reach) {
            Ok(m) => (Ok(()), m),
            Err(e) => (Err(e), Vec::new()),
        };
        let moved = result.is_ok();
        on_step(k, views.len(), &step, result, motion);
        if !moved {
            continue;
        }
        looked.tried.push(site.clone());
        let seen = robot.bridge.look(robot.world, std::slice::from_ref(o));
        if seen.iter().any(|d| d.seen.is_some()) {
            looked.found = true;
            break;
        }
    }
    looked
}

/// Where a search for `o` looks from, in order: the furniture it is likely to be at, in any
/// room (`World::likely_sites`; equally likely ones nearest first), then the other furniture
/// whose surface (a container's floor) the camera cannot see from here (`in_view` says which it
/// can), this room's first, then the other rooms', nearest first; never where the robot stands,
/// at most `SEARCH_VIEWPOINTS`.
pub fn search_views(
    world: &World,
    o: &ObjectId,
    in_view: &dyn Fn(&crate::domain::world::Furniture) -> bool,
) -> Vec<SearchView> {
    let here = &world.robot.at;
    let b = world.robot.base;
    let distance = |s: &SiteId| {
        world
            .stand_pose(s)
            .map(|p| (p.x_m - b.x_m).hypot(p.y_m - b.y_m))
    };
    let mut likely: Vec<(u32, f64, SiteId)> = world
        .likely_sites(o)
        .into_iter()
        .filter(|(s, _)| s != here)
        .filter_map(|(s, score)| Some((score, distance(&s)?, s)))
        .collect();
    likely.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.total_cmp(&b.1)));
    let room = world.room_of([b.x_m, b.y_m]).map(|r| r.name.clone());
    let mut unseen: Vec<(bool, f64, SiteId)> = world
        .furniture
        .iter()
        .filter(|f| &f.id != here && !likely.iter().any(|(_, _, l)| l == &f.id))
        .filter(|f| !in_view(f))
        .filter_map(|f| {
            let p = world.stand_pose(&f.id)?;
            let other_room =
                room.is_some() && world.room_of([p.x_m, p.y_m]).map(|r| r.name.clone()) != room;
            Some((other_room, distance(&f.id)?, f.id.clone()))
        })
        .collect();
    unseen.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    likely
        .into_iter()
        .map(|(_, _, site)| SearchView { site, likely: true })
        .chain(unseen.into_iter().map(|(_, _, site)| SearchView {
            site,
            likely: false,
        }))
        .take(SEARCH_VIEWPOINTS)
        .collect()
}

/// `search_views` with what the robot's camera sees from where it stands (`RobotLink::could_see`).
pub fn views_for(world: &World, o: &ObjectId, link: &dyn RobotLink) -> Vec<SearchView> {
    search_views(world, o, &|f| {
        link.could_see(world, surface_point(f), &f.id) == Some(true)
    })
}

/// Where on a piece of furniture things are seen: the middle of its top, or of a container's
/// floor.
fn surface_point(f: &crate::domain::world::Furniture) -> [f64; 3] {
    let s = f.support();
    [
        (s.min[0] + s.max[0]) / 2.0,
        (s.min[1] + s.max[1]) / 2.0,
        s.min[2] + 0.05,
    ]
}

fn and_list(items: &[String]) -> String {
    joined(items, "and")
}

/// "the cola, the milk or the water bottle".
fn or_list(items: &[String]) -> String {
    joined(items, "or")
}

fn joined(items: &[String], word: &str) -> String {
    match items {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!("{} {word} {last}", rest.join(", ")),
    }
}

/// "with you", "in the drawer", "on the coffee table".
fn where_is(place: &Location) -> String {
    match place {
        Location::At(p) if p.as_str() == "user" => "with you".to_string(),
        Location::At(p) => format!("at the {p}"),
        Location::In(d) => format!("in the {d}"),
        Location::Inside(c) => format!("in the {c}"),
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
    // A phrase that has its own determiner ("the red one", "my keys") keeps it.
    if answer::is_function_word(noun.split(' ').next().unwrap_or("")) {
        return noun.to_string();
    }
    if is_plural(noun) {
        return format!("any {noun}");
    }
    let vowel = noun.chars().next().is_some_and(|c| "aeiou".contains(c));
    format!("{} {noun}", if vowel { "an" } else { "a" })
}

#[cfg(test)]
mod tests {
    use super::{SEARCH_VIEWPOINTS, SearchView, search_views, with_article};
    use crate::domain::world::{ObjectId, SiteId, World};

    fn home(edit: impl Fn(String) -> String) -> World {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenes/home.toml");
        let text = edit(std::fs::read_to_string(&path).unwrap());
        World::from_toml(&text, &path, 0.25).unwrap()
    }

    fn sites(views: &[SearchView]) -> Vec<(&str, bool)> {
        views.iter().map(|v| (v.site.as_str(), v.likely)).collect()
    }

    #[test]
    fn a_search_looks_first_where_things_like_it_are_in_any_room() {
        // The robot is beside the person, in the living room; the fruit lies in the kitchen.
        let world = home(|t| t);
        let views = search_views(&world, &ObjectId::new("apple"), &|_| false);
        assert_eq!(
            sites(&views),
            [
                ("kitchen table", true),
                ("coffee table", true),
                ("cabinet", true)
            ]
        );
        // Nothing like the remote anywhere: the furniture of this room, nearest first.
        let views = search_views(&world, &ObjectId::new("remote control"), &|_| false);
        assert_eq!(views.len(), SEARCH_VIEWPOINTS);
        for v in &views {
            assert!(!v.likely, "{views:?}");
            let p = world.stand_pose(&v.site).unwrap();
            assert_eq!(world.room_of([p.x_m, p.y_m]).unwrap().name, "living room");
        }
        // What the camera sees from here already is not looked at again: the search goes on to
        // the furniture out of view, in the next room when this one is all in view.
        let in_living_room = |f: &crate::domain::world::Furniture| {
            let p = world.stand_pose(&f.id).unwrap();
            world.room_of([p.x_m, p.y_m]).unwrap().name == "living room"
        };
        let views = search_views(&world, &ObjectId::new("remote control"), &in_living_room);
        assert!(!views.is_empty());
        for v in &views {
            let f = world.furniture_by_name(v.site.as_str()).unwrap();
            assert!(!in_living_room(f), "{views:?}");
        }
    }

    #[test]
    fn what_a_piece_of_furniture_keeps_counts_most() {
        // The shelf keeps electronics: the remote is looked for there first, across the home.
        let world = home(|t| {
            t.replace(
                "name = \"kitchen shelf\"\n",
                "name = \"kitchen shelf\"\nkeeps = [\"Electronics\"]\n",
            )
        });
        assert_eq!(
            world.furniture_by_name("kitchen shelf").unwrap().keeps,
            ["electronics"]
        );
        let views = search_views(&world, &ObjectId::new("remote control"), &|_| false);
        assert_eq!(views[0].site, SiteId::new("kitchen shelf"));
        assert!(views[0].likely);
        assert!(views[1..].iter().all(|v| !v.likely), "{views:?}");
        // Where the robot stands is never a view.
        let mut there = world.clone();
        there.stage_robot_at("kitchen shelf").unwrap();
        let views = search_views(&there, &ObjectId::new("remote control"), &|_| false);
        assert!(views.iter().all(|v| v.site != SiteId::new("kitchen shelf")));
    }

    #[test]
    fn articles_are_added_once() {
        assert_eq!(with_article("apple"), "an apple");
        assert_eq!(with_article("pineapple"), "a pineapple");
        assert_eq!(with_article("potato chips"), "any potato chips");
        assert_eq!(with_article("glass"), "a glass");
        assert_eq!(with_article("the red one"), "the red one");
        assert_eq!(with_article("my keys"), "my keys");
    }
}
