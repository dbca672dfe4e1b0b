//! Benchmarks: `inteliplan bench llm`. Prints medians and, where an anchor is measured in the same
//! run, the ratio to it. Never asserts times; tests do not call it.
//!
//! Figures: raw prompt processing and generation (llama-bench's pp512 / tg128 protocol: one
//! warm-up, then repetitions), constrained ÷ unconstrained generation speed on the planner's own
//! turns, the share of answer tokens that were forced (appended without sampling), and the
//! planner latency per turn (user line → parsed, checked reply) over a fixed dialogue set.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;

use crate::agent::{Agent, AgentConfig, Events, Outcome};
use crate::bridge::ExecError;
use crate::llm::{Generation, LanguageModel, LlamaRuntime, LlmError, Mode, RuntimeOptions};
use crate::plan::ReplyGrammar;
use crate::prompt::PromptBook;
use crate::robot::Robot;
use crate::skills::Step;
use crate::world::{Change, World};

/// The fixed dialogue set: each inner list is one conversation, started from the loaded scene.
pub const DIALOGUES: &[&[&str]] = &[
    &["bring me the apple"],
    &["bring me the pineapple", "take the orange instead"],
    &["put the banana in the drawer"],
    &["bring me something salty"],
    &["get me the cereal", "then bring me the cola"],
    &["put the apple on the coffee table"],
    &["bring me the chocolate bar", "it is in the drawer"],
    &["i want a drink"],
    &["put the cookies in the drawer"],
    &["pick up the remote control"],
];

/// Passes calls through to a model and keeps every prompt and grammar it was given.
struct Recording<M> {
    inner: M,
    turns: Vec<(String, ReplyGrammar)>,
}

impl<M: LanguageModel> LanguageModel for Recording<M> {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &ReplyGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        self.turns.push((prompt.to_string(), grammar.clone()));
        self.inner.generate(prompt, grammar, on_text)
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn warm_up(&mut self, prefix: &str) {
        self.inner.warm_up(prefix)
    }
}

/// Keeps the token counts of each answer.
#[derive(Default)]
struct Tally {
    generated: usize,
    forced: usize,
}

impl Events for Tally {
    fn robot_text(&mut self, _: &str) {}
    fn robot_done(&mut self, g: &Generation) {
        self.generated += g.generated_tokens;
        self.forced += g.forced_tokens;
    }
    fn step(&mut self, _: usize, _: usize, _: &Step, _: &Result<(), ExecError>) {}
    fn world_changed(&mut self, _: &[Change]) {}
    fn say(&mut self, _: &str) {}
}

pub struct LlmBenchArgs<'a> {
    pub model: &'a Path,
    pub options: RuntimeOptions,
    pub reps: usize,
    pub turns: usize,
    pub json: bool,
    pub root: &'a Path,
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn percentile(xs: &[f64], p: f64) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

/// Runs `inteliplan bench llm` and prints the report.
pub fn llm(args: &LlmBenchArgs<'_>) -> anyhow::Result<()> {
    let root = args.root;
    let robot = Robot::load(&root.join("robots/hsr"))?;
    let scene = root.join("datasets/scenes/home.toml");
    let prompts = PromptBook::load(&root.join("prompts"))?;
    let threads = args.options.threads;

    let started = Instant::now();
    let runtime = LlamaRuntime::start(args.model, args.options.clone())
        .with_context(|| format!("loading {}", args.model.display()))?;
    let load_secs = started.elapsed().as_secs_f64();
    eprintln!(
        "bench llm: {} (loaded in {load_secs:.2} s)",
        runtime.describe()
    );

    // 1. Raw speed, llama-bench's protocol.
    eprintln!(
        "bench llm: pp512 / tg128, {} repetitions after a warm-up …",
        args.reps
    );
    let raw = runtime.throughput(&prompts.preamble(), 512, 128, args.reps)?;
    let pp_rate: Vec<f64> = raw
        .pp_secs
        .iter()
        .map(|s| raw.pp_tokens as f64 / s)
        .collect();
    let tg_rate: Vec<f64> = raw
        .tg_secs
        .iter()
        .map(|s| raw.tg_tokens as f64 / s)
        .collect();

    // 2. Planner latency per turn over the dialogue set, forced tokens on (the product's setting).
    let world = World::load(&scene, robot.config.base_radius_m)?;
    let recording = Recording {
        inner: runtime,
        turns: Vec::new(),
    };
    let mut agent = Agent::new(
        world,
        &robot,
        recording,
        prompts.clone(),
        AgentConfig::default(),
    );
    agent.warm_up();
    let mut latencies = Vec::new();
    let mut tally = Tally::default();
    let mut outcomes = [0usize; 3]; // done, asked, other
    eprintln!(
        "bench llm: planner turns over the dialogue set (≥ {} turns) …",
        args.turns
    );
    while latencies.len() < args.turns {
        for dialogue in DIALOGUES {
            agent.reset();
            for line in *dialogue {
                let t = Instant::now();
                let out = agent
                    .handle(line, &mut tally)
                    .with_context(|| format!("turn \"{line}\""))?;
                latencies.push(t.elapsed().as_secs_f64());
                outcomes[match out {
                    Outcome::Done { .. } => 0,
                    Outcome::NeedsGuidance => 1,
                    _ => 2,
                }] += 1;
            }
        }
    }

    // 3. Constrained (grammar-masked, every token sampled) vs unconstrained (argmax over the
    //    whole vocabulary) generation on the same prompts, same token counts.
    let turns: Vec<(String, ReplyGrammar)> = agent.model_mut().turns.drain(..).collect();
    let runtime = &mut agent.model_mut().inner;
    let (mut constrained_tokens, mut constrained_secs, mut free_secs) = (0usize, 0.0, 0.0);
    let mut same_answers = 0;
    let distinct: Vec<&(String, ReplyGrammar)> = turns
        .iter()
        .take(DIALOGUES.iter().map(|d| d.len()).sum())
        .collect();
    eprintln!(
        "bench llm: constrained vs unconstrained on {} planner prompts …",
        distinct.len()
    );
    for (prompt, grammar) in &distinct {
        runtime.mode = Mode::Constrained { force: false };
        let g = runtime.generate(prompt, grammar, &mut |_| {})?;
        runtime.mode = Mode::Constrained { force: true };
        if runtime.generate(prompt, grammar, &mut |_| {})?.text == g.text {
            same_answers += 1;
        }
        if g.generated_tokens < 2 {
            continue;
        }
        runtime.mode = Mode::Free {
            tokens: g.generated_tokens,
        };
        let f = runtime.generate(prompt, grammar, &mut |_| {})?;
        constrained_tokens += g.generated_tokens;
        constrained_secs += g.decode_secs;
        free_secs += f.decode_secs;
    }
    runtime.mode = Mode::Constrained { force: true };
    let constrained_rate = constrained_tokens as f64 / constrained_secs;
    let free_rate = constrained_tokens as f64 / free_secs;

    let report = Report {
        threads,
        load_secs,
        pp_tps: median(&pp_rate),
        tg_tps: median(&tg_rate),
        constrained_tps: constrained_rate,
        unconstrained_tps: free_rate,
        forced_share: tally.forced as f64 / tally.generated.max(1) as f64,
        turns: latencies.len(),
        latency_p50: median(&latencies),
        latency_p95: percentile(&latencies, 95.0),
        plans: outcomes[0],
        questions: outcomes[1],
        same_answers,
        compared: distinct.len(),
    };
    if args.json {
        println!("{}", report.json());
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

struct Report {
    threads: i32,
    load_secs: f64,
    pp_tps: f64,
    tg_tps: f64,
    constrained_tps: f64,
    unconstrained_tps: f64,
    forced_share: f64,
    turns: usize,
    latency_p50: f64,
    latency_p95: f64,
    plans: usize,
    questions: usize,
    /// Prompts whose answer is the same with forced tokens as with every token sampled.
    same_answers: usize,
    compared: usize,
}

/// InteLiPlan's planner query on the robot (thesis): 1.5 s per turn for a 7B model.
const INTELIPLAN_TURN_SECS: f64 = 1.5;

impl Report {
    fn table(&self) -> String {
        format!(
            "figure                                   value      anchor / ratio\n\
             model load                               {:>7.2} s\n\
             pp512 (prompt processing)                {:>7.1} tok/s\n\
             tg128 (generation)                       {:>7.1} tok/s\n\
             constrained generation                   {:>7.1} tok/s  ÷ unconstrained {:.1} tok/s = {:.2}\n\
             forced tokens (not sampled)              {:>7.1} %      same answer as all-sampled: {} of {}\n\
             planner latency per turn, p50 ({} turns) {:>7.3} s    ÷ InteLiPlan onboard {INTELIPLAN_TURN_SECS} s = {:.2}\n\
             planner latency per turn, p95            {:>7.3} s\n\
             turns: {} plans run, {} questions asked; {} threads\n",
            self.load_secs,
            self.pp_tps,
            self.tg_tps,
            self.constrained_tps,
            self.unconstrained_tps,
            self.constrained_tps / self.unconstrained_tps,
            self.forced_share * 100.0,
            self.same_answers,
            self.compared,
            self.turns,
            self.latency_p50,
            self.latency_p50 / INTELIPLAN_TURN_SECS,
            self.latency_p95,
            self.plans,
            self.questions,
            self.threads,
        )
    }

    fn json(&self) -> String {
        format!(
            "{{\"threads\":{},\"load_secs\":{:.4},\"pp512_tps\":{:.2},\"tg128_tps\":{:.2},\"constrained_tps\":{:.2},\"unconstrained_tps\":{:.2},\"constrained_ratio\":{:.4},\"forced_share\":{:.4},\"turns\":{},\"latency_p50_secs\":{:.4},\"latency_p95_secs\":{:.4},\"latency_ratio_to_inteliplan\":{:.4},\"plans\":{},\"questions\":{},\"forced_same_answers\":{},\"compared\":{}}}",
            self.threads,
            self.load_secs,
            self.pp_tps,
            self.tg_tps,
            self.constrained_tps,
            self.unconstrained_tps,
            self.constrained_tps / self.unconstrained_tps,
            self.forced_share,
            self.turns,
            self.latency_p50,
            self.latency_p95,
            self.latency_p50 / INTELIPLAN_TURN_SECS,
            self.plans,
            self.questions,
            self.same_answers,
            self.compared,
        )
    }
}
