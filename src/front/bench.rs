//! Benchmarks: `inteliplan bench llm` (here) and the motion benchmarks (`motion`). Prints medians and, where an anchor is measured in the same
//! run, the ratio to it. Never asserts times; tests do not call it.
//!
//! Figures: raw prompt processing and generation (llama-bench's pp512 / tg128 protocol: one
//! warm-up, then repetitions), constrained ÷ unconstrained generation speed on the planner's own
//! turns, the share of answer tokens that were forced (appended without sampling), and the
//! planner latency per turn (user line → parsed, checked reply) over a fixed dialogue set.

pub mod finetune;
pub mod komo;
pub mod motion;
pub mod ros2;
pub mod skills;
pub mod startup;

use std::path::Path;
use std::time::Instant;

use anyhow::Context;

use crate::adapters::bridge::ExecError;
use crate::adapters::llm::{
    Generation, LanguageModel, LlamaRuntime, LlmError, Mode, RuntimeOptions,
};
use crate::agent::{Agent, AgentConfig, Events, Outcome};
use crate::domain::answer::AnswerGrammar;
use crate::domain::prompt::PromptBook;
use crate::domain::skills::Step;
use crate::domain::world::{Change, World};
use crate::motion::robot::Robot;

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
pub struct Recording<M> {
    pub inner: M,
    turns: Vec<(String, AnswerGrammar)>,
}

impl<M> Recording<M> {
    pub fn new(inner: M) -> Self {
        Self {
            inner,
            turns: Vec::new(),
        }
    }

    /// The prompts and grammars recorded so far, oldest first.
    pub fn take_turns(&mut self) -> Vec<(String, AnswerGrammar)> {
        std::mem::take(&mut self.turns)
    }
}

impl<M: LanguageModel> LanguageModel for Recording<M> {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &AnswerGrammar,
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
    fn cancel_after(&mut self, generated_tokens: usize) {
        self.inner.cancel_after(generated_tokens)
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
    /// The prompt set the planner turns are rendered with (the adapter's, if one is loaded).
    pub prompt_set: &'a str,
    pub reps: usize,
    pub turns: usize,
    pub json: bool,
    pub root: &'a Path,
    /// llama.cpp's llama-bench binary, for the side-by-side anchor.
    pub vs_llama_bench: Option<&'a Path>,
    /// A Python with llama-cpp-python installed, for the peer comparison.
    pub vs_llama_cpp_python: Option<&'a Path>,
    /// Another CPU variant of llama.cpp (`llm::cpu`), timed in a child process.
    pub vs_cpu: Option<&'a str>,
    /// Only pp512 / tg128, printed as JSON (the `--vs-cpu` child).
    pub throughput_only: bool,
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
    let prompts = PromptBook::load_set(&root.join("prompts"), args.prompt_set)?;
    let threads = args.options.threads;

    let started = Instant::now();
    let runtime = LlamaRuntime::start(args.model, args.options.clone())
        .with_context(|| format!("loading {}", args.model.display()))?;
    let load_secs = started.elapsed().as_secs_f64();
    eprintln!(
        "bench llm: {} (loaded in {load_secs:.2} s)",
        runtime.describe()
    );
    eprintln!("bench llm: {}", crate::adapters::llm::cpu::report());

    // 1. Raw speed, llama-bench's protocol. With another CPU variant as the anchor, in rounds
    //    that alternate between this process and a child on the variant, so a change in the
    //    machine's speed during the run falls on both sides.
    let rounds = if args.vs_cpu.is_some() {
        VARIANT_ROUNDS.min(args.reps)
    } else {
        1
    };
    eprintln!(
        "bench llm: pp512 / tg128, {} repetitions after a warm-up{} …",
        args.reps,
        args.vs_cpu
            .map(|v| format!(
                ", in {rounds} rounds alternating with the {v} CPU variant in a child process"
            ))
            .unwrap_or_default()
    );
    let (mut pp_rate, mut tg_rate) = (Vec::new(), Vec::new());
    let mut theirs: anyhow::Result<(Vec<f64>, Vec<f64>)> = Ok((Vec::new(), Vec::new()));
    for round in 0..rounds {
        // Repetitions spread over the rounds, the first rounds taking the remainder.
        let reps = args.reps / rounds + usize::from(round < args.reps % rounds);
        let raw = runtime.throughput(&prompts.preamble(), 512, 128, reps)?;
        pp_rate.extend(raw.pp_secs.iter().map(|s| raw.pp_tokens as f64 / s));
        tg_rate.extend(raw.tg_secs.iter().map(|s| raw.tg_tokens as f64 / s));
        if let (Some(variant), Ok((vpp, vtg))) = (args.vs_cpu, theirs.as_mut()) {
            match run_cpu_variant(variant, args, reps) {
                Ok((p, t)) => {
                    vpp.extend(p);
                    vtg.extend(t);
                }
                Err(e) => theirs = Err(e),
            }
        }
    }
    if args.throughput_only {
        println!("{}", serde_json::json!({ "pp": pp_rate, "tg": tg_rate }));
        return Ok(());
    }
    let vs_cpu = args.vs_cpu.map(|variant| {
        (
            variant.to_string(),
            Measured::from(theirs.map(|(vpp, vtg)| Anchor::new(&pp_rate, &tg_rate, &vpp, &vtg))),
        )
    });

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
    let mut latencies = Vec::new();
    let mut bits = Vec::new();
    let mut tally = Tally::default();
    let mut outcomes = [0usize; 3]; // done, asked, other
    eprintln!(
        "bench llm: planner turns over the dialogue set (≥ {} turns) …",
        args.turns
    );
    let mut latencies_first_pass = Vec::new();
    let first_pass_turns: usize = DIALOGUES.iter().map(|d| d.len()).sum();
    while latencies.len() < args.turns {
        for dialogue in DIALOGUES {
            agent.reset();
            for line in *dialogue {
                let t = Instant::now();
                let out = agent
                    .handle(line, &mut tally)
                    .with_context(|| format!("turn \"{line}\""))?;
                let secs = t.elapsed().as_secs_f64();
                bits.push(agent.last_turn().bits);
                if latencies.len() < first_pass_turns {
                    latencies_first_pass.push(secs);
                }
                latencies.push(secs);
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
    let turns = agent.model_mut().take_turns();
    let runtime = &mut agent.model_mut().inner;
    let (mut constrained_tokens, mut constrained_secs, mut free_secs) = (0usize, 0.0, 0.0);
    let mut same_answers = 0;
    let distinct: Vec<&(String, AnswerGrammar)> = turns.iter().take(first_pass_turns).collect();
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

    let (pp, tg) = (median(&pp_rate), median(&tg_rate));
    let llama_bench = match args.vs_llama_bench {
        Some(bin) => {
            eprintln!("bench llm: llama-bench pp512 / tg128 …");
            Some(Measured::from(
                run_llama_bench(bin, args.model, threads, args.reps)
                    .map(|(lpp, ltg)| Anchor::new(&pp_rate, &tg_rate, &lpp, &ltg)),
            ))
        }
        None => None,
    };
    let latency_p50 = median(&latencies);
    let peer = match args.vs_llama_cpp_python {
        Some(python) => {
            eprintln!(
                "bench llm: llama-cpp-python + GBNF on the same {} planner prompts …",
                distinct.len()
            );
            let prompts_only: Vec<(String, AnswerGrammar)> =
                distinct.iter().map(|t| (*t).clone()).collect();
            let peer = run_peer(
                python,
                args.model,
                threads,
                &prompts.preamble(),
                &prompts_only,
            );
            // Our latency on exactly these turns: the first pass over the dialogue set.
            let ours = &latencies_first_pass;
            Some(Measured::from(peer.map(|peer_secs| Peer {
                turns: peer_secs.len(),
                latency_p50_secs: median(&peer_secs),
                ours_p50_secs: median(ours),
                ratio: median(ours) / median(&peer_secs),
            })))
        }
        None => None,
    };
    let report = Report {
        threads,
        load_secs,
        pp512_tps: pp,
        tg128_tps: tg,
        pp512_iqr_tps: quartiles(&pp_rate),
        tg128_iqr_tps: quartiles(&tg_rate),
        reps: pp_rate.len(),
        constrained_tps: constrained_rate,
        unconstrained_tps: free_rate,
        constrained_ratio: constrained_rate / free_rate,
        forced_share: tally.forced as f64 / tally.generated.max(1) as f64,
        forced_same_answers: same_answers,
        bits_p50: median(&bits),
        bits_mean: bits.iter().sum::<f64>() / bits.len().max(1) as f64,
        compared: distinct.len(),
        turns: latencies.len(),
        latency_p50_secs: latency_p50,
        latency_p95_secs: percentile(&latencies, 95.0),
        latency_ratio_to_inteliplan: latency_p50 / INTELIPLAN_TURN_SECS,
        plans: outcomes[0],
        questions: outcomes[1],
        cpu_variant: crate::adapters::llm::cpu::load()
            .map(|l| l.variant.name.to_string())
            .unwrap_or_default(),
        vs_cpu,
        llama_bench,
        llama_cpp_python: peer,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", report.table());
    }
    Ok(())
}

#[derive(Debug, serde::Serialize)]
struct Report {
    threads: i32,
    load_secs: f64,
    pp512_tps: f64,
    tg128_tps: f64,
    /// The middle half of the repetitions (25th and 75th percentiles), tok/s.
    pp512_iqr_tps: [f64; 2],
    tg128_iqr_tps: [f64; 2],
    reps: usize,
    constrained_tps: f64,
    unconstrained_tps: f64,
    constrained_ratio: f64,
    forced_share: f64,
    /// Prompts whose answer is the same with forced tokens as with every token sampled.
    forced_same_answers: usize,
    /// Bits the model decided per turn (`TurnRecord::bits`): median and mean.
    bits_p50: f64,
    bits_mean: f64,
    compared: usize,
    turns: usize,
    latency_p50_secs: f64,
    latency_p95_secs: f64,
    latency_ratio_to_inteliplan: f64,
    plans: usize,
    questions: usize,
    /// The CPU variant of llama.cpp that ran (`llm::cpu`).
    cpu_variant: String,
    /// Another CPU variant of the same binary in a child process, when asked: its name and figures.
    vs_cpu: Option<(String, Measured<Anchor>)>,
    /// llama.cpp's own llama-bench on the same model and threads, when given.
    llama_bench: Option<Measured<Anchor>>,
    /// llama-cpp-python with GBNF on the same prompts, when given.
    llama_cpp_python: Option<Measured<Peer>>,
}

/// An anchor's figures, or why it could not be measured: a failed anchor is reported in its own
/// row and the rest of the result is kept.
#[derive(Debug, serde::Serialize)]
#[serde(untagged)]
enum Measured<T> {
    Ok(T),
    Failed { error: String },
}

impl<T> From<anyhow::Result<T>> for Measured<T> {
    fn from(r: anyhow::Result<T>) -> Self {
        match r {
            Ok(v) => Measured::Ok(v),
            Err(e) => {
                let error = format!("{e:#}");
                eprintln!("bench llm: an anchor failed (the rest is kept): {error}");
                Measured::Failed { error }
            }
        }
    }
}

impl<T> Measured<T> {
    fn ok(&self) -> Option<&T> {
        match self {
            Measured::Ok(v) => Some(v),
            Measured::Failed { .. } => None,
        }
    }

    fn error(&self) -> Option<&str> {
        match self {
            Measured::Ok(_) => None,
            Measured::Failed { error } => Some(error),
        }
    }
}

#[derive(Debug, serde::Serialize)]
struct Peer {
    turns: usize,
    latency_p50_secs: f64,
    /// Our planner latency on the same turns (line → parsed reply).
    ours_p50_secs: f64,
    ratio: f64,
}

/// llama-bench in the same run: its medians, the ratios of ours to them, and how far the ratio
/// can move within the middle half of both sides' repetitions (ours at its 25th percentile over
/// theirs at its 75th, and the other way round).
#[derive(Debug, serde::Serialize)]
struct Anchor {
    pp512_tps: f64,
    tg128_tps: f64,
    pp_ratio: f64,
    tg_ratio: f64,
    pp_ratio_range: [f64; 2],
    tg_ratio_range: [f64; 2],
}

impl Anchor {
    fn new(pp: &[f64], tg: &[f64], their_pp: &[f64], their_tg: &[f64]) -> Anchor {
        let range = |ours: &[f64], theirs: &[f64]| {
            let (o, t) = (quartiles(ours), quartiles(theirs));
            [o[0] / t[1], o[1] / t[0]]
        };
        Anchor {
            pp512_tps: median(their_pp),
            tg128_tps: median(their_tg),
            pp_ratio: median(pp) / median(their_pp),
            tg_ratio: median(tg) / median(their_tg),
            pp_ratio_range: range(pp, their_pp),
            tg_ratio_range: range(tg, their_tg),
        }
    }
}

impl Anchor {
    /// pp512: the anchor's figure, our ratio to it and the ratio's range.
    fn pp(&self) -> (f64, f64, [f64; 2]) {
        (self.pp512_tps, self.pp_ratio, self.pp_ratio_range)
    }

    fn tg(&self) -> (f64, f64, [f64; 2]) {
        (self.tg128_tps, self.tg_ratio, self.tg_ratio_range)
    }
}

/// pp512 / tg128 rates (tok/s per repetition) of this binary on another CPU variant: the same
/// command in a child process with `INTELIPLAN_CPU` set, which refuses a variant this machine
/// does not allow.
fn run_cpu_variant(
    variant: &str,
    args: &LlmBenchArgs<'_>,
    reps: usize,
) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let exe = std::env::current_exe().context("finding this binary")?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.env(crate::adapters::llm::cpu::FORCE_VAR, variant)
        .args(["bench", "llm", "--throughput-only"])
        .arg("--model")
        .arg(args.model)
        .args(["--threads", &args.options.threads.to_string()])
        .args(["--reps", &reps.to_string()]);
    if args.options.lora.is_empty() {
        cmd.arg("--no-adapter");
    }
    for lora in &args.options.lora {
        cmd.arg("--lora")
            .arg(format!("{}:{}", lora.path.display(), lora.scale));
    }
    let out = cmd
        .stderr(std::process::Stdio::piped())
        .output()
        .with_context(|| format!("running {}", exe.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "the {variant} variant's run failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .rfind(|l| !l.trim().is_empty())
                .unwrap_or("(no message)")
        );
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .context("reading the JSON the variant's run printed")?;
    let rates = |k: &str| -> anyhow::Result<Vec<f64>> {
        let xs: Vec<f64> = v[k]
            .as_array()
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default();
        anyhow::ensure!(!xs.is_empty(), "the variant's run printed no {k} rates");
        Ok(xs)
    };
    Ok((rates("pp")?, rates("tg")?))
}

/// The 25th and 75th percentiles.
fn quartiles(xs: &[f64]) -> [f64; 2] {
    [percentile(xs, 25.0), percentile(xs, 75.0)]
}

/// Rounds of pp512 / tg128 alternating between this process and another CPU variant.
const VARIANT_ROUNDS: usize = 10;

/// InteLiPlan's planner query on the robot (thesis): 1.5 s per turn for a 7B model.
const INTELIPLAN_TURN_SECS: f64 = 1.5;

impl Report {
    fn table(&self) -> String {
        let mut out = String::new();
        let mut row = |name: &str, value: String, anchor: String| {
            out.push_str(&format!("{name:<44} {value:>14}  {anchor}\n"));
        };
        let lb = self.llama_bench.as_ref().and_then(Measured::ok);
        let vc = self
            .vs_cpu
            .as_ref()
            .and_then(|(name, m)| m.ok().map(|a| (name.as_str(), a)));
        row("figure", "value".into(), "anchor (same run) / ratio".into());
        row(
            "llama.cpp CPU variant",
            self.cpu_variant.clone(),
            String::new(),
        );
        row(
            "model load",
            format!("{:.2} s", self.load_secs),
            String::new(),
        );
        for (name, value, iqr, pick) in [
            (
                "pp512 (prompt processing)",
                self.pp512_tps,
                self.pp512_iqr_tps,
                Anchor::pp as fn(&Anchor) -> (f64, f64, [f64; 2]),
            ),
            (
                "tg128 (generation)",
                self.tg128_tps,
                self.tg128_iqr_tps,
                Anchor::tg,
            ),
        ] {
            let with = |who: &str, a: &Anchor| {
                let (t, r, range) = pick(a);
                format!(
                    "; {who} {t:.1} tok/s, ratio {r:.2} ({:.2}–{:.2})",
                    range[0], range[1]
                )
            };
            row(
                &format!("{name}, median of {}", self.reps),
                format!("{value:.1} tok/s"),
                format!(
                    "middle half {:.1}–{:.1}{}{}",
                    iqr[0],
                    iqr[1],
                    vc.map(|(v, a)| with(&format!("{v} variant"), a))
                        .unwrap_or_default(),
                    lb.map(|a| with("llama-bench", a)).unwrap_or_default()
                ),
            );
        }
        row(
            "constrained generation",
            format!("{:.1} tok/s", self.constrained_tps),
            format!(
                "unconstrained {:.1} tok/s, ratio {:.2}",
                self.unconstrained_tps, self.constrained_ratio
            ),
        );
        row(
            "forced tokens (not sampled)",
            format!("{:.1} %", self.forced_share * 100.0),
            format!(
                "same answer as all-sampled on {} of {} prompts",
                self.forced_same_answers, self.compared
            ),
        );
        row(
            "bits the model decided per turn, p50",
            format!("{:.1}", self.bits_p50),
            format!("mean {:.1}", self.bits_mean),
        );
        row(
            &format!("planner latency per turn, p50 ({} turns)", self.turns),
            format!("{:.3} s", self.latency_p50_secs),
            format!(
                "InteLiPlan onboard {INTELIPLAN_TURN_SECS} s (published, not this run), ratio {:.2}",
                self.latency_ratio_to_inteliplan
            ),
        );
        row(
            "planner latency per turn, p95",
            format!("{:.3} s", self.latency_p95_secs),
            String::new(),
        );
        let vs_cpu_name = self
            .vs_cpu
            .as_ref()
            .map(|(v, _)| format!("{v} CPU variant"))
            .unwrap_or_default();
        for (name, e) in [
            (
                vs_cpu_name.as_str(),
                self.vs_cpu.as_ref().and_then(|(_, m)| m.error()),
            ),
            (
                "llama-bench",
                self.llama_bench.as_ref().and_then(Measured::error),
            ),
            (
                "llama-cpp-python",
                self.llama_cpp_python.as_ref().and_then(Measured::error),
            ),
        ] {
            if let Some(e) = e {
                row(&format!("{name} (anchor)"), "failed".into(), e.to_string());
            }
        }
        if let Some(p) = self.llama_cpp_python.as_ref().and_then(Measured::ok) {
            row(
                &format!("same {} turns: ours p50 vs llama-cpp-python", p.turns),
                format!("{:.3} s", p.ours_p50_secs),
                format!(
                    "llama-cpp-python + GBNF {:.3} s, ratio {:.2}",
                    p.latency_p50_secs, p.ratio
                ),
            );
        }
        out.push_str(&format!(
            "turns: {} plans run, {} questions asked; {} threads\n",
            self.plans, self.questions, self.threads
        ));
        out
    }
}

/// The peer a Python user would pick: llama-cpp-python with a GBNF grammar, run by the Python the
/// user names, on the same model, threads and prompts. Prints one JSON list of seconds per turn.
const PEER_SCRIPT: &str = r#"
import json, sys, time
from llama_cpp import Llama, LlamaGrammar
cfg = json.load(open(sys.argv[1]))
llm = Llama(model_path=cfg["model"], n_ctx=4096, n_threads=cfg["threads"], n_threads_batch=cfg["threads"], seed=0, verbose=False)
llm(cfg["preamble"], max_tokens=1, temperature=0.0)
secs, texts = [], []
for turn in cfg["turns"]:
    start = time.perf_counter()
    grammar = LlamaGrammar.from_string(turn["gbnf"], verbose=False)
    out = llm(turn["prompt"], grammar=grammar, max_tokens=192, temperature=0.0)
    secs.append(time.perf_counter() - start)
    texts.append(out["choices"][0]["text"])
print(json.dumps({"secs": secs, "texts": texts}))
"#;

/// Times the peer on the recorded planner turns; returns seconds per turn.
fn run_peer(
    python: &Path,
    model: &Path,
    threads: i32,
    preamble: &str,
    turns: &[(String, AnswerGrammar)],
) -> anyhow::Result<Vec<f64>> {
    let cfg = serde_json::json!({
        "model": model.display().to_string(),
        "threads": threads,
        "preamble": preamble,
        "turns": turns.iter().map(|(p, g)| serde_json::json!({"prompt": p, "gbnf": g.gbnf()})).collect::<Vec<_>>(),
    });
    let v = run_python_json(python, PEER_SCRIPT, &cfg, "llama-cpp-python")?;
    Ok(v["secs"]
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default())
}

/// Runs `script` with `python -c`, giving it `cfg` as a JSON file (its first argument), and reads
/// the one JSON object it prints. `what` names the peer in errors.
fn run_python_json(
    python: &Path,
    script: &str,
    cfg: &serde_json::Value,
    what: &str,
) -> anyhow::Result<serde_json::Value> {
    // It runs in another folder (below), so a relative path such as target/peft/bin/python is
    // made absolute here; a bare name (python3) is looked up on PATH.
    let python = if python.components().count() > 1 && python.is_relative() {
        std::env::current_dir()?.join(python)
    } else {
        python.to_path_buf()
    };
    let python = python.as_path();
    // A folder of our own under a random name (never a path another user could plant).
    let dir = tempfile::tempdir()?;
    let cfg_path = dir.path().join("input.json");
    std::fs::write(&cfg_path, serde_json::to_vec(cfg)?)?;
    // Run inside that folder: some packages write logs into the working directory.
    let out = std::process::Command::new(python)
        .args(["-c", script])
        .arg(&cfg_path)
        .current_dir(dir.path())
        .output()
        .with_context(|| format!("running {}", python.display()));
    drop(dir);
    let out = out?;
    if !out.status.success() {
        anyhow::bail!(
            "{what} {} (is it installed for {}?); its last line: {}",
            match out.status.code() {
                Some(c) => format!("exited with status {c}"),
                None => "crashed (killed by a signal)".to_string(),
            },
            python.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .filter(|l| !l.trim().is_empty())
                .unwrap_or("(it printed nothing)")
        );
    }
    // The JSON is the last line: some packages print warnings to standard output before it.
    let stdout = String::from_utf8_lossy(&out.stdout);
    let last = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    serde_json::from_str(last).with_context(|| format!("reading the JSON {what} printed"))
}

/// Runs llama.cpp's llama-bench (pp512, tg128) and returns the tok/s of each repetition of each.
fn run_llama_bench(
    bin: &Path,
    model: &Path,
    threads: i32,
    reps: usize,
) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let out = std::process::Command::new(bin)
        .args([
            "-m",
            &model.display().to_string(),
            "-p",
            "512",
            "-n",
            "128",
            "-t",
            &threads.to_string(),
        ])
        .args(["-r", &reps.to_string(), "-o", "json"])
        .output()
        .with_context(|| format!("running {}", bin.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed: {}",
            bin.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout)
        .with_context(|| format!("reading the JSON {} printed", bin.display()))?;
    let rate = |prompt: u64, gen_tokens: u64| -> anyhow::Result<Vec<f64>> {
        let row = rows
            .iter()
            .find(|r| {
                r["n_prompt"].as_u64() == Some(prompt) && r["n_gen"].as_u64() == Some(gen_tokens)
            })
            .with_context(|| format!("llama-bench printed no row for pp{prompt} tg{gen_tokens}"))?;
        let samples: Vec<f64> = row["samples_ts"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
            .unwrap_or_default();
        if samples.is_empty() {
            Ok(vec![row["avg_ts"].as_f64().context("no avg_ts")?])
        } else {
            Ok(samples)
        }
    };
    Ok((rate(512, 0)?, rate(0, 128)?))
}
