//! Evaluation: the thesis's protocol over a task file. Each task is a request in a staged home
//! (initial-state changes, injected faults), goal predicates, and the guidance lines a person
//! gives when the robot asks. Reported per family and overall: plan success (the first reply is
//! a plan that reaches the goal, checked symbolically before anything moves; a reply without a
//! plan is the empty plan), execute success
//! (the plan ran on the motion planner in simulation and the goal holds after it), both without
//! and with the guidance rounds; the Table I view (seen / unseen command × object, by the
//! dataset generator's splits for seed 0); the Table IV view (median time per turn of vision,
//! feasibility and the planner).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context as _;
use serde::{Deserialize, Serialize};

use crate::adapters::llm::LanguageModel;
use crate::adapters::recording::Validation;
use crate::agent::{Agent, AgentConfig, Outcome, Silent};
use crate::domain::prompt::PromptBook;
use crate::domain::skills::{self, PlanState};
use crate::domain::world::{Condition, ObjectId, Symbolic, World};
use crate::motion::robot::Robot;

/// A task file: `[[tasks]]` entries.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskFile {
    pub tasks: Vec<Task>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    pub id: String,
    pub family: String,
    pub instruction: String,
    /// Scene file, relative to the repository (default: the home).
    #[serde(default)]
    pub scene: Option<String>,
    /// Initial-state changes: `OBJECT on top of FURNITURE`.
    #[serde(default)]
    pub setup: Vec<String>,
    /// Fault commands, as `/fault` takes them.
    #[serde(default)]
    pub faults: Vec<String>,
    /// Goal predicates, all of which must hold: `OBJECT at|on|in PLACE`, `some CATEGORY at|on
    /// PLACE`, `no CATEGORY on PLACE`, `DRAWER open|closed`, `holding nothing`.
    pub goal: Vec<String>,
    /// Lines the person says, in order, each time the robot asks.
    #[serde(default)]
    pub guidance: Vec<String>,
    /// For the Table I view: the task's object and command template (with `{o}`, `{s}`).
    #[serde(default)]
    pub object: Option<String>,
    #[serde(default)]
    pub template: Option<String>,
}

/// One task's result.
#[derive(Debug, Clone, Serialize)]
pub struct TaskResult {
    pub id: String,
    pub family: String,
    /// The first reply is a plan reaching the goal (symbolically).
    pub plan_first: bool,
    /// Some reply within the guidance rounds is.
    pub plan_recovered: bool,
    /// The first reply's plan ran and the goal holds.
    pub execute_first: bool,
    /// The goal holds after the conversation (guidance rounds used as needed).
    pub execute_recovered: bool,
    pub turns: usize,
    pub replies: Vec<String>,
    pub seen_object: Option<bool>,
    pub seen_command: Option<bool>,
    pub error: Option<String>,
    /// Bits the model decided over the task's turns (`TurnRecord::bits`, summed).
    pub bits: f64,
}

/// Medians per turn, seconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Times {
    pub vision_s: f64,
    pub feasibility_s: f64,
    pub planner_s: f64,
    pub validation_s: f64,
    pub execution_s: f64,
    pub turns: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub model: String,
    pub tasks: Vec<TaskResult>,
    pub times: Times,
}

/// Loads a task file; errors name the file (and TOML's line and column).
pub fn load_tasks(path: &Path) -> anyhow::Result<Vec<Task>> {
    use anyhow::Context;
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let file: TaskFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let mut ids = std::collections::BTreeSet::new();
    for t in &file.tasks {
        if !ids.insert(t.id.clone()) {
            anyhow::bail!("{}: task id \"{}\" appears twice", path.display(), t.id);
        }
    }
    Ok(file.tasks)
}

/// Runs every task on `model`; `progress` hears each result as it comes.
pub fn run<M: LanguageModel>(
    root: &Path,
    robot: &str,
    prompt_set: &str,
    tasks: &[Task],
    mut model: M,
    progress: &mut dyn FnMut(&TaskResult),
) -> anyhow::Result<(EvalReport, M)> {
    let robot = crate::motion::robot::load_named(root, robot).map_err(anyhow::Error::msg)?;
    let prompts = PromptBook::load_set(&root.join("prompts"), prompt_set)?;
    let description = model.describe();
    let mut results = Vec::new();
    let mut timings = Vec::new();
    let (worlds, staged) = stage_all(root, &robot, tasks)?;
    for (task, (scene, world, goal)) in tasks.iter().zip(staged) {
        let splits = &worlds[&scene].1;
        let (result, m, t) = run_task(task, world, goal, splits, &robot, &prompts, model);
        model = m;
        timings.extend(t);
        progress(&result);
        results.push(result);
    }
    let med = |f: &dyn Fn(&crate::adapters::recording::Timings) -> f64| {
        let mut v: Vec<f64> = timings.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        if v.is_empty() { 0.0 } else { v[v.len() / 2] }
    };
    let times = Times {
        vision_s: med(&|t| t.vision_s),
        feasibility_s: med(&|t| t.feasibility_s),
        planner_s: med(&|t| t.planner_s),
        validation_s: med(&|t| t.validation_s),
        execution_s: med(&|t| t.execution_s),
        turns: timings.len(),
    };
    Ok((
        EvalReport {
            model: description,
            tasks: results,
            times,
        },
        model,
    ))
}

/// The dataset generator's unseen objects and, per family, unseen template indices.
type Splits = (std::collections::BTreeSet<ObjectId>, BTreeMap<String, bool>);

/// Loads a task file and checks every task in it (scene, setup, goal) for `robot`, before any
/// model is loaded for them; every error names the file.
pub fn load_checked(root: &Path, robot: &str, path: &Path) -> anyhow::Result<Vec<Task>> {
    let tasks = load_tasks(path)?;
    check(root, robot, &tasks).map_err(|e| anyhow::anyhow!("{}: {e:#}", path.display()))?;
    Ok(tasks)
}

/// Every task staged and its goal read, as `run` does before the first one runs: a bad task file
/// is found without running anything.
pub fn check(root: &Path, robot: &str, tasks: &[Task]) -> anyhow::Result<()> {
    let robot = crate::motion::robot::load_named(root, robot).map_err(anyhow::Error::msg)?;
    stage_all(root, &robot, tasks).map(|_| ())
}

type Staged = (
    BTreeMap<String, (World, Splits)>,
    Vec<(String, World, Vec<Condition>)>,
);

/// Each scene loaded once, with its seen/unseen splits, and every task staged in its scene; all
/// the bad tasks named at once.
fn stage_all(root: &Path, robot: &Robot, tasks: &[Task]) -> anyhow::Result<Staged> {
    let mut worlds: BTreeMap<String, (World, Splits)> = BTreeMap::new();
    let mut bank: Option<crate::front::dataset::Bank> = None;
    let mut staged = Vec::new();
    let mut problems = Vec::new();
    for task in tasks {
        let scene = task
            .scene
            .clone()
            .unwrap_or_else(|| "datasets/scenes/home.toml".into());
        if !worlds.contains_key(&scene) {
            let w = World::load(&root.join(&scene), robot.config.base_radius_m)
                .with_context(|| format!("task {}: scene {scene}", task.id))?;
            let bank = match &bank {
                Some(b) => b,
                None => bank.insert(crate::front::dataset::Bank::load(root)?),
            };
            let (unseen, unseen_templates) = crate::front::dataset::splits(&[&w], bank, 0);
            // Template text → whether it is in the generator's seen split.
            let mut templates = BTreeMap::new();
            for f in &bank.family {
                for (i, t) in f.templates.iter().enumerate() {
                    let hidden = unseen_templates
                        .get(&f.name)
                        .is_some_and(|u| u.contains(&i));
                    templates.insert(t.clone(), !hidden);
                }
            }
            worlds.insert(scene.clone(), (w, (unseen, templates)));
        }
        match stage(task, worlds[&scene].0.clone()) {
            Ok((world, goal)) => staged.push((scene, world, goal)),
            Err(e) => problems.push(format!("task {}: {e}", task.id)),
        }
    }
    if !problems.is_empty() {
        anyhow::bail!("{}", problems.join("\n"));
    }
    Ok((worlds, staged))
}

/// The task's world as its `setup` lines stage it, and its goal read in that world. Setup
/// lines: `OBJECT on top of FURNITURE`, `robot at PLACE`, `holding OBJECT`, `without OBJECT`,
/// `NAME like OBJECT on FURNITURE` (another object of the same kind, at a free spot).
fn stage(task: &Task, mut world: World) -> Result<(World, Vec<Condition>), String> {
    for change in &task.setup {
        let c = change.trim();
        let done = if let Some(site) = c.strip_prefix("robot at ") {
            world.stage_robot_at(site.trim().trim_start_matches("the "))
        } else if let Some(o) = c.strip_prefix("holding ") {
            world.stage_holding(o.trim().trim_start_matches("the "))
        } else if let Some(o) = c.strip_prefix("without ") {
            world.stage_without(o.trim().trim_start_matches("the "))
        } else if let Some((name, rest)) = c.split_once(" like ")
            && let Some((like, site)) = rest.split_once(" on ")
        {
            world.stage_copy(
                name.trim(),
                like.trim(),
                site.trim().trim_start_matches("the "),
            )
        } else if let Some((o, f)) = c.split_once(" on top of ") {
            if world.put_on_top(&ObjectId::new(o.trim()), f.trim()) {
                Ok(())
            } else {
                Err(format!(
                    "no object \"{}\" or no furniture \"{}\" to put it on",
                    o.trim(),
                    f.trim()
                ))
            }
        } else {
            Err("expected OBJECT on top of FURNITURE, robot at PLACE, holding OBJECT, without OBJECT or NAME like OBJECT on FURNITURE".into())
        };
        done.map_err(|e| format!("setup \"{c}\": {e}"))?;
    }
    if task.goal.is_empty() {
        return Err("the goal is empty: say what must hold when the task is done".into());
    }
    let goal = task
        .goal
        .iter()
        .map(|g| Condition::parse_in(g, &world).map_err(|e| format!("goal \"{g}\": {e}")))
        .collect::<Result<_, _>>()?;
    Ok((world, goal))
}

fn run_task<M: LanguageModel>(
    task: &Task,
    world: World,
    goal: Vec<Condition>,
    (unseen_objects, unseen_templates): &Splits,
    robot: &Robot,
    prompts: &PromptBook,
    model: M,
) -> (TaskResult, M, Vec<crate::adapters::recording::Timings>) {
    let seen_object = task
        .object
        .as_ref()
        .map(|o| !unseen_objects.contains(&ObjectId::new(o.as_str())));
    let seen_command = task
        .template
        .as_ref()
        .and_then(|t| unseen_templates.get(t).copied());
    let mut result = TaskResult {
        id: task.id.clone(),
        family: task.family.clone(),
        plan_first: false,
        plan_recovered: false,
        execute_first: false,
        execute_recovered: false,
        turns: 0,
        replies: Vec::new(),
        seen_object,
        seen_command,
        error: None,
        bits: 0.0,
    };
    let fail = |mut r: TaskResult, m: M, e: String| {
        r.error = Some(e);
        (r, m, Vec::new())
    };
    let mut agent = Agent::new(
        world,
        robot,
        model,
        prompts.clone(),
        AgentConfig {
            max_guidance_rounds: task.guidance.len(),
            ..AgentConfig::default()
        },
    );
    for f in &task.faults {
        if let Err(e) = agent.fault(f) {
            return fail(result, agent.into_model(), format!("fault \"{f}\": {e}"));
        }
    }
    let met = |s: &Symbolic, w: &World| goal.iter().all(|p| p.holds(s, w));
    let lines =
        std::iter::once(task.instruction.as_str()).chain(task.guidance.iter().map(String::as_str));
    let mut timings = Vec::new();
    let mut first = true;
    for line in lines {
        // The world as it is before the turn (the robot's belief may lack what it has not seen
        // yet, or what the person is about to tell it).
        let before = agent.truth().clone();
        let origin = before
            .person_place()
            .map(|p| p.id.clone())
            .unwrap_or_else(|| before.robot.at.clone());
        let outcome = agent.handle(line, &mut Silent);
        result.turns += 1;
        let record = agent.last_turn().clone();
        timings.push(record.timings.clone());
        let outcome = match outcome {
            Ok(o) => o,
            Err(e) => {
                result.error = Some(e.to_string());
                break;
            }
        };
        result
            .replies
            .push(record.reply.clone().unwrap_or_default());
        result.bits += record.bits;
        // Plan success: the plan after the reply's goal, simulated symbolically from the world
        // as it was when the plan was made. A reply with no plan (a refusal, "cannot see X", a question) is the
        // empty plan: it succeeds exactly when the goal already holds, which is what a refusal
        // task's goal ("holding nothing", things where they were) asks.
        let steps = record
            .reply
            .as_deref()
            .and_then(|r| r.split_once(". "))
            .map(|(_, p)| p.to_string());
        let planned = match steps {
            None => record.reply.is_some() && met(&before.symbolic(), &before),
            Some(steps) => {
                matches!(record.validation, Some(Validation::Passed)) && {
                    let language = crate::domain::plan::Language::new(&before);
                    match language.parse(&format!(" {steps}")) {
                        Ok(crate::domain::plan::Reply::Plan(plan)) => {
                            let mut state = PlanState::new(before.symbolic(), origin);
                            for step in plan.steps() {
                                skills::apply(step, &mut state, &skills::ReachTable::default());
                            }
                            met(&state.symbolic, &before)
                        }
                        _ => false,
                    }
                }
            }
        };
        // Judged on the world as it is, not as the robot believes it.
        let executed = met(&agent.truth().symbolic(), agent.truth());
        if first {
            result.plan_first = planned;
            result.execute_first = executed;
            first = false;
        }
        result.plan_recovered |= planned;
        result.execute_recovered |= executed;
        if outcome != Outcome::NeedsGuidance {
            break;
        }
    }
    (result, agent.into_model(), timings)
}

/// The report as Markdown: per family, the Table I view, the Table IV view.
pub fn render(report: &EvalReport) -> String {
    let mut out = String::new();
    let pct = |n: usize, d: usize| {
        if d == 0 {
            "–".to_string()
        } else {
            format!("{:.1} % ({n}/{d})", 100.0 * n as f64 / d as f64)
        }
    };
    let _ = writeln!(out, "model: {}\n", report.model);
    let _ = writeln!(
        out,
        "| family | tasks | plan success | plan, with recovery | execute success | execute, with recovery | bits decided |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|");
    let mut families: Vec<&str> = report.tasks.iter().map(|t| t.family.as_str()).collect();
    families.sort();
    families.dedup();
    let row = |out: &mut String, name: &str, ts: &[&TaskResult]| {
        let n = ts.len();
        let c = |f: &dyn Fn(&TaskResult) -> bool| ts.iter().filter(|t| f(t)).count();
        let bits = ts.iter().map(|t| t.bits).sum::<f64>() / n.max(1) as f64;
        let _ = writeln!(
            out,
            "| {name} | {n} | {} | {} | {} | {} | {bits:.1} |",
            pct(c(&|t| t.plan_first), n),
            pct(c(&|t| t.plan_recovered), n),
            pct(c(&|t| t.execute_first), n),
            pct(c(&|t| t.execute_recovered), n),
        );
    };
    for f in &families {
        let ts: Vec<&TaskResult> = report.tasks.iter().filter(|t| t.family == *f).collect();
        row(&mut out, f, &ts);
    }
    let all: Vec<&TaskResult> = report.tasks.iter().collect();
    row(&mut out, "**all**", &all);
    let _ = writeln!(
        out,
        "\nTable I view (splits of `dataset generate`, seed 0): plan success, without / with recovery\n"
    );
    let _ = writeln!(out, "| command \\ object | seen | unseen |");
    let _ = writeln!(out, "|---|---|---|");
    for (name, cmd) in [("seen", true), ("unseen", false)] {
        let cell = |obj: bool| {
            let ts: Vec<&TaskResult> = report
                .tasks
                .iter()
                .filter(|t| t.seen_command == Some(cmd) && t.seen_object == Some(obj))
                .collect();
            let n = ts.len();
            format!(
                "{} / {}",
                pct(ts.iter().filter(|t| t.plan_first).count(), n),
                pct(ts.iter().filter(|t| t.plan_recovered).count(), n)
            )
        };
        let _ = writeln!(out, "| {name} | {} | {} |", cell(true), cell(false));
    }
    let t = &report.times;
    let _ = writeln!(
        out,
        "\nTable IV view: median per turn over {} turns — vision {:.3} ms, feasibility {:.2} ms, planner {:.0} ms (validation {:.3} ms, execution {:.1} ms)",
        t.turns,
        t.vision_s * 1e3,
        t.feasibility_s * 1e3,
        t.planner_s * 1e3,
        t.validation_s * 1e3,
        t.execution_s * 1e3
    );
    let errors: Vec<&TaskResult> = report.tasks.iter().filter(|t| t.error.is_some()).collect();
    if !errors.is_empty() {
        let _ = writeln!(out, "\n{} tasks erred:", errors.len());
        for t in errors {
            let _ = writeln!(out, "- {}: {}", t.id, t.error.as_deref().unwrap_or(""));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_files_name_their_problems() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "[[tasks]]\nid = \"a\"\nfamily = \"pick\"\ninstruction = \"x\"\ngoal = []\ncolour = \"red\"\n").unwrap();
        let e = load_tasks(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("colour"), "{e}");
        std::fs::write(&bad, "[[tasks]]\nid = \"a\"\nfamily = \"f\"\ninstruction = \"x\"\ngoal = []\n[[tasks]]\nid = \"a\"\nfamily = \"f\"\ninstruction = \"y\"\ngoal = []\n").unwrap();
        let e = load_tasks(&bad).unwrap_err().to_string();
        assert!(e.contains("task id \"a\" appears twice"), "{e}");
    }
}

/// `eval --dataset`: accuracy of the model's answers on the dataset's held-out turns (answer =
/// the planner's target), overall, by (command, object) split, by situation and for first turns.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetReport {
    pub model: String,
    pub prompt_set: String,
    pub calls: usize,
    pub correct: usize,
    pub first_turns: (usize, usize),
    pub by_split: BTreeMap<String, (usize, usize)>,
    pub by_situation: BTreeMap<String, (usize, usize)>,
    pub by_family: BTreeMap<String, (usize, usize)>,
    pub median_call_secs: f64,
    /// A few wrong answers, for reading.
    pub wrong: Vec<crate::front::dataset::JudgedCall>,
}

impl DatasetReport {
    pub fn new(model: &str, prompt_set: &str, calls: &[crate::front::dataset::JudgedCall]) -> Self {
        let tally = |m: &mut BTreeMap<String, (usize, usize)>, k: &str, ok: bool| {
            let e = m.entry(k.to_string()).or_default();
            e.0 += usize::from(ok);
            e.1 += 1;
        };
        let (mut by_split, mut by_situation, mut by_family) =
            (BTreeMap::new(), BTreeMap::new(), BTreeMap::new());
        let mut first = (0, 0);
        for c in calls {
            let ok = c.correct();
            tally(&mut by_split, &c.split, ok);
            tally(&mut by_situation, &c.situation, ok);
            tally(&mut by_family, &c.family, ok);
            if c.turn == 0 {
                first.0 += usize::from(ok);
                first.1 += 1;
            }
        }
        let mut secs: Vec<f64> = calls.iter().map(|c| c.secs).collect();
        secs.sort_by(f64::total_cmp);
        DatasetReport {
            model: model.to_string(),
            prompt_set: prompt_set.to_string(),
            calls: calls.len(),
            correct: calls.iter().filter(|c| c.correct()).count(),
            first_turns: first,
            by_split,
            by_situation,
            by_family,
            median_call_secs: secs.get(secs.len() / 2).copied().unwrap_or(0.0),
            wrong: calls
                .iter()
                .filter(|c| !c.correct())
                .take(12)
                .cloned()
                .collect(),
        }
    }

    pub fn render(&self) -> String {
        let pct = |(a, b): (usize, usize)| {
            if b == 0 {
                "-".to_string()
            } else {
                format!("{:.1} % ({a}/{b})", 100.0 * a as f64 / b as f64)
            }
        };
        let mut out = format!(
            "model: {}\nprompts: {}\n\n| view | answers equal to the target |\n|---|---|\n| all calls | {} |\n| first turns (plan success) | {} |\n",
            self.model,
            self.prompt_set,
            pct((self.correct, self.calls)),
            pct(self.first_turns)
        );
        for (k, v) in self
            .by_split
            .iter()
            .chain(&self.by_situation)
            .chain(&self.by_family)
        {
            out.push_str(&format!("| {k} | {} |\n", pct(*v)));
        }
        out.push_str(&format!(
            "\nmedian model call {:.3} s\n",
            self.median_call_secs
        ));
        for w in &self.wrong {
            out.push_str(&format!(
                "wrong ({}, {}, turn {}): \"{}\" for \"{}\"\n",
                w.family,
                w.situation,
                w.turn,
                w.answer.trim(),
                w.target.trim()
            ));
        }
        out
    }
}
