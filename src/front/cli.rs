//! CLI: arguments (clap derive) and wiring of the real components for each command.
//!
//! Resolves the data folders (models/, prompts/, datasets/, robots/) and builds the agent on the
//! real llama.cpp runtime. The only path a user runs; test doubles never appear here.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, Parser, Subcommand};

use crate::adapters::llm::{
    LanguageModel, LlamaRuntime, LoraSpec, Manifest, check_model_file, sha256_file,
};
use crate::agent::AgentConfig;
use crate::front::repl::{self, Editor, LineSource, PlainLines, Style};
use crate::front::session::{SessionBuilder, choose_model};

#[derive(Debug, Parser)]
#[command(
    name = "inteliplan",
    version,
    about = "Talk to a mobile manipulator in plain language",
    // `inteliplan --scene X chat` would otherwise drop the options before `chat` silently.
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub chat: ChatArgs,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Chat with the robot (the default command).
    Chat(ChatArgs),
    /// Benchmarks: medians, and ratios to anchors measured in the same run.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// The reachability graph of a robot in a scene: build it, query it, draw it (SVG).
    #[command(subcommand)]
    Graph(GraphCommand),
    /// Scenes: generate random valid homes.
    #[command(subcommand)]
    Scene(SceneCommand),
    /// Re-run a recorded session on this build and report every decision that differs.
    Replay(ReplayArgs),
    /// Dialogue scripts: conversations with what should happen at each turn.
    #[command(subcommand)]
    Script(ScriptCommand),
    /// Fine-tuning data in the runtime's own prompt format.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Plan and execute success over a task file (the thesis's Tables I, III, IV).
    Eval(EvalArgs),
    /// LoRA fine-tuning of the embedded model on `dataset generate`'s records (CPU), exported as
    /// a llama.cpp adapter that `--lora` loads; a checkpoint, log and loss curve beside it.
    Finetune(FinetuneArgs),
    /// LoRA adapters: combine several runs into one file.
    #[command(subcommand)]
    Adapter(AdapterCommand),
    /// The simulated home as a separate robot: `--ros2` serves it over ROS 2 (the interfaces
    /// `chat --bridge ros2` drives) until Ctrl-C.
    Sim(SimArgs),
}

#[derive(Debug, Clone, Subcommand)]
pub enum AdapterCommand {
    /// One adapter equal to the scaled sum of several: `--lora A:0.5 --lora B:0.5` is the exact
    /// average of two runs' weight updates (F16, applied at factor 1; of rank the sum of theirs,
    /// or cut to `--rank R`).
    Combine(AdapterCombineArgs),
}

#[derive(Debug, Clone, Args)]
pub struct AdapterCombineArgs {
    /// An adapter and the scale it enters at (default 1); two or more.
    #[arg(long, value_name = "PATH[:SCALE]", value_parser = LoraSpec::parse, required = true)]
    pub lora: Vec<LoraSpec>,
    /// The adapter to write (GGUF).
    #[arg(long, value_name = "ADAPTER.gguf")]
    pub out: PathBuf,
    /// Also write ADAPTER.toml, its manifest entry, from each part's own entry (PART.toml, as
    /// `finetune --register` writes it): they must share the base model and the prompt set.
    #[arg(long)]
    pub register: bool,
    /// Cut each weight's combined update to this rank by SVD (its best approximation of that
    /// rank), so that the file is the size of one part's instead of the sum; prints the largest
    /// share of an update's norm that was cut. Without it the sum is exact.
    #[arg(long, value_name = "R", value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub rank: Option<u32>,
}

#[derive(Debug, Clone, Args)]
pub struct SimArgs {
    /// Serve over ROS 2 (the only way it serves today).
    #[arg(long)]
    pub ros2: bool,
    /// Scene file (the true world).
    #[arg(long, value_name = "PATH")]
    pub scene: Option<PathBuf>,
    /// Robot: a name under robots/ or a folder holding robot.toml (its `[ros2]` names).
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    #[command(flatten)]
    pub ros: Ros2Args,
    /// How fast trajectories run against their timing: 1 is real time, 0 each at once.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Seed of the simulated camera's noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
}

/// Where a ROS 2 robot is.
#[derive(Debug, Clone, Args)]
pub struct Ros2Args {
    /// The DDS domain (ROS_DOMAIN_ID; default: $ROS_DOMAIN_ID, else 0).
    #[arg(long, value_name = "N")]
    pub domain: Option<u16>,
    /// The namespace the robot's relative topic and action names are in.
    #[arg(long, value_name = "NS", default_value = "/")]
    pub namespace: String,
    /// A network interface DDS may use, by its address (repeat for several; default: all, as
    /// ROS 2 does). `--interface 127.0.0.1` keeps everything on this machine.
    #[arg(long = "interface", value_name = "ADDR")]
    pub interfaces: Vec<std::net::IpAddr>,
}

impl Ros2Args {
    pub fn endpoint(&self) -> anyhow::Result<crate::adapters::ros2::Endpoint> {
        let domain = match self.domain {
            Some(d) => d,
            None => match std::env::var("ROS_DOMAIN_ID") {
                Ok(v) if !v.trim().is_empty() => v
                    .trim()
                    .parse()
                    .with_context(|| format!("ROS_DOMAIN_ID \"{v}\" is not a domain number"))?,
                _ => 0,
            },
        };
        // DDS's port mapping allows domains 0 to 232.
        if domain > 232 {
            bail!("domain {domain} is out of range: DDS domains go from 0 to 232");
        }
        Ok(crate::adapters::ros2::Endpoint {
            domain,
            namespace: self.namespace.clone(),
            interfaces: self.interfaces.clone(),
        })
    }
}

/// What the agent drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BridgeArg {
    /// The simulated home, in this process.
    Sim,
    /// A ROS 2 robot (or `inteliplan sim --ros2`).
    Ros2,
}

/// The shape of a LoRA to train.
#[derive(Debug, Clone, Args)]
pub struct LoraShapeArgs {
    #[arg(long, default_value_t = 8)]
    pub rank: usize,
    #[arg(long, default_value_t = 16.0)]
    pub alpha: f32,
    /// Projections that get a LoRA pair: any of q,k,v,o,gate,up,down, or all.
    #[arg(long, default_value = "all")]
    pub targets: String,
}

#[derive(Debug, Clone, Args)]
pub struct FinetuneArgs {
    /// A dataset folder from `inteliplan dataset generate` (reads raw/train.jsonl, raw/test.jsonl).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    /// The adapter to write (GGUF); ADAPTER.checkpoint.gguf, .log.json and .loss.svg go beside it.
    #[arg(long, value_name = "ADAPTER.gguf")]
    pub out: PathBuf,
    /// The base model (default: the embedded model from models/manifest.toml).
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub lora: LoraShapeArgs,
    #[arg(long, default_value_t = 2)]
    pub epochs: usize,
    /// Peak learning rate (AdamW; 5 % warm-up, then cosine decay to a tenth).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Examples per optimiser step.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// CPU threads (default: the machine's physical cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Train on at most this many examples (chosen by the seed); 0: all.
    #[arg(long, default_value_t = 0)]
    pub max_examples: usize,
    /// Test-split examples for the validation loss each epoch (chosen by the seed).
    #[arg(long, default_value_t = 64)]
    pub val_examples: usize,
    /// The prompt set (a file in prompts/) the adapter is trained and served with.
    #[arg(long, default_value = "finetuned.toml")]
    pub prompts: String,
    /// Softmax over the whole vocabulary (full) or only the tokens of the training answers.
    #[arg(long, default_value = "full")]
    pub vocab: String,
    /// Continue from a checkpoint (ADAPTER.checkpoint.gguf) with the same settings.
    #[arg(long, value_name = "CHECKPOINT")]
    pub resume: Option<PathBuf>,
    /// Start from the LoRA weights of this adapter or checkpoint (same rank, alpha and
    /// targets) instead of fresh ones, with a new optimiser and schedule: more epochs at another
    /// learning rate, or more data.
    #[arg(long, value_name = "ADAPTER", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Gradients through candle's autograd instead of the hand-written backward pass (the same
    /// numbers, about half the speed): for comparison.
    #[arg(long)]
    pub autograd: bool,
    /// Also write ADAPTER.toml beside the adapter: its sha256, the base model's, the data's
    /// seed and size, the generator's commit and this command (how models/ lists an adapter).
    #[arg(long)]
    pub register: bool,
}

#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// The task file (TOML, `[[tasks]]`), e.g. datasets/tasks/home.toml.
    #[arg(
        long,
        value_name = "FILE",
        required_unless_present = "dataset",
        conflicts_with = "dataset"
    )]
    pub tasks: Option<PathBuf>,
    /// Instead of a task file: the held-out conversations of `dataset generate --seed
    /// DATA_SEED` (unseen command or unseen object), each model call judged against the
    /// dataset's target under that turn's grammar.
    #[arg(long)]
    pub dataset: bool,
    /// With --dataset: how many held-out conversations.
    #[arg(long, default_value_t = 200)]
    pub conversations: usize,
    /// With --dataset: the generator seed (its splits decide what is held out).
    #[arg(long, default_value_t = 0)]
    pub data_seed: u64,
    /// With --dataset: the data set's `--training-homes` (it decides the planned conversations).
    #[arg(long, default_value_t = crate::front::dataset::TRAINING_HOMES)]
    pub training_homes: usize,
    /// Robot: a name under robots/ or a folder holding robot.toml.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Also write the results as JSON here.
    #[arg(long, value_name = "OUT")]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum DatasetCommand {
    /// Generate conversations (requests, failures, guidance) by running the runtime with the
    /// planner's own answers: messages/{train,test}.jsonl, raw/{train,test}.jsonl, summary.json.
    Generate(DatasetGenerateArgs),
    /// Check raw dataset files for contradictions and format drift; exit code 1 when any.
    Lint(DatasetLintArgs),
}

#[derive(Debug, Clone, Args)]
pub struct DatasetGenerateArgs {
    /// Folder to write into (created when missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Conversations to generate (at most).
    #[arg(long, default_value_t = 2000)]
    pub size: usize,
    /// Robot: a name under robots/ or a folder holding robot.toml.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    /// Generated homes (`scene generate`, a different set for each seed) conversations are also
    /// trained in, besides the home and the apartment; 0 for the scene files alone.
    #[arg(long, default_value_t = crate::front::dataset::TRAINING_HOMES)]
    pub training_homes: usize,
}

#[derive(Debug, Clone, Args)]
pub struct DatasetLintArgs {
    /// Raw dataset files (raw/*.jsonl).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum ScriptCommand {
    /// Run scripts: each turn with pass/fail, a diff for what failed; exit code 1 when any fails.
    /// Scripts that give the model's answers run on them (a scripted test double); the others
    /// on the real model.
    Run(ScriptRunArgs),
}

#[derive(Debug, Clone, Args)]
pub struct ScriptRunArgs {
    /// Script files (or folders: every *.dialogue in them).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Print every turn's transcript, not only the failing ones'.
    #[arg(long, short)]
    pub verbose: bool,
    /// Where the simulated robot is: in this process, or another process over ROS 2
    /// (`inteliplan sim --ros2 --robot R` on the same domain; each script stages its scene there).
    #[arg(long, value_enum, default_value = "sim")]
    pub bridge: BridgeArg,
    #[command(flatten)]
    pub ros: Ros2Args,
}

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    /// The recording (.mcap) written by `chat`.
    pub file: PathBuf,
    /// Run this model (default: the embedded model, with its shipped adapter when the recording
    /// used an adapter; decisions differ if the recording was made with another).
    #[arg(long, value_name = "PATH", conflicts_with = "recorded_model")]
    pub model: Option<PathBuf>,
    /// Run the model file and adapters the recording names (files from elsewhere are loaded
    /// only when asked for).
    #[arg(long)]
    pub recorded_model: bool,
    /// Robot: a name under robots/ or a folder holding robot.toml (default: the recording's, when
    /// it is one of robots/; a robot folder from elsewhere is loaded only when named here).
    #[arg(long)]
    pub robot: Option<String>,
    /// Threads for llama.cpp (default: the machine's physical cores).
    #[arg(long)]
    pub threads: Option<i32>,
}

#[derive(Debug, Subcommand)]
pub enum GraphCommand {
    /// Build the graph (ignoring the cache, then writing it) and draw it.
    Build(GraphArgs),
    /// Plan a path to an object's pre-grasp point and draw it with the graph.
    Query(GraphQueryArgs),
    /// Describe the graph (from the cache when there) and draw it.
    Show(GraphArgs),
}

#[derive(Debug, Clone, Subcommand)]
pub enum SceneCommand {
    /// A random home in the scene format (rooms, furniture facing into them, cabinets with
    /// drawers, containers, objects on, in and inside things); the same seed gives the same home.
    Generate(SceneGenerateArgs),
}

#[derive(Debug, Clone, Args)]
pub struct SceneGenerateArgs {
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to write the scene (default: print it).
    #[arg(long, value_name = "FILE.toml")]
    pub out: Option<PathBuf>,
    /// Also draw it from above with the robot's reachability graph.
    #[arg(long, value_name = "FILE.svg")]
    pub svg: Option<PathBuf>,
    /// The robot whose graph the picture shows.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
}

#[derive(Debug, Clone, Args)]
pub struct GraphArgs {
    /// Robot: a name under robots/ or a folder holding robot.toml.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    /// Scene file (default: datasets/scenes/home.toml).
    #[arg(long, value_name = "PATH")]
    pub scene: Option<PathBuf>,
    /// Where to write the picture.
    #[arg(long, value_name = "FILE.svg", default_value = "graph.svg")]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Args)]
pub struct GraphQueryArgs {
    #[command(flatten)]
    pub graph: GraphArgs,
    /// The object to reach.
    #[arg(long)]
    pub to: String,
    /// Start from this site's stand pose (default: where the scene puts the robot).
    #[arg(long)]
    pub from: Option<String>,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// LLM runtime: pp512/tg128, constrained vs unconstrained generation, forced-token share,
    /// planner latency per turn (p50/p95) over a fixed dialogue set.
    Llm(BenchLlmArgs),
    /// Whole-body IK, TRAC-IK protocol: success rate and time per target on HSR and PR2.
    Ik(BenchIkArgs),
    /// Collision checks per configuration in the home scene, ours against parry's generic queries.
    Collision(BenchCollisionArgs),
    /// Reachability graph: build, query and solution-library times in the home scene.
    Graph(BenchGraphArgs),
    /// Trajectory optimisation on random reach tasks among the furniture and objects.
    Traj(BenchTrajArgs),
    /// Time from starting `inteliplan chat` to its first answer: first-ever start, later starts
    /// with the saved prompt state, and starts without it (the same-run anchor).
    Startup(BenchStartupArgs),
    /// LoRA training throughput (tokens/s, examples/s) and peak memory of `finetune`, beside
    /// PyTorch + PEFT on the same model, examples, batches and threads (`--vs-peft`).
    Finetune(BenchFinetuneArgs),
    /// The skills in generated homes: picks where F says feasible, F's "unreachable" checked
    /// by a harder search, drawers opened and closed, put-downs that keep things reachable,
    /// searches that find what is visible from elsewhere.
    Skills(BenchSkillsArgs),
    /// The ROS 2 bridge on loopback: discovery time, and each step's overhead over the
    /// in-process simulated home (p50, p95).
    Ros2(BenchRos2Args),
}

#[derive(Debug, Clone, Args)]
pub struct BenchRos2Args {
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    /// Discovery measurements (each on a fresh DDS domain).
    #[arg(long, default_value_t = 5)]
    pub starts: usize,
    /// Rounds of four steps (to the table, pick, put down, back).
    #[arg(long, default_value_t = 10)]
    pub rounds: usize,
    /// The first DDS domain used.
    #[arg(long, default_value_t = 200)]
    pub domain: u16,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Args)]
pub struct BenchSkillsArgs {
    /// Generated homes (`scene generate --seed N`), seeds from --seed on.
    #[arg(long, default_value_t = 10)]
    pub homes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Robots, each a name under robots/.
    #[arg(long = "robot", value_name = "ROBOT", num_args = 1.., default_values_t = ["hsr".to_string(), "pr2".to_string()])]
    pub robots: Vec<String>,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Args)]
pub struct BenchFinetuneArgs {
    /// A dataset folder from `inteliplan dataset generate` (default: a small one generated for
    /// the run).
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// The base model (default: the embedded model from models/manifest.toml).
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// Training examples (chosen by the seed); one epoch over them.
    #[arg(long, default_value_t = 48)]
    pub examples: usize,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[command(flatten)]
    pub lora: LoraShapeArgs,
    /// CPU threads, both sides (default: the machine's physical cores).
    #[arg(long)]
    pub threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also train with PyTorch + PEFT, using this Python (which must have torch, transformers,
    /// peft and gguf).
    #[arg(long, value_name = "PYTHON", num_args = 0..=1, default_missing_value = "python3")]
    pub vs_peft: Option<PathBuf>,
}

#[derive(Debug, Clone, Args)]
pub struct BenchStartupArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Starts with the saved state, and as many for the anchor.
    #[arg(long, default_value_t = 7)]
    pub starts: usize,
    /// The request typed into each chat.
    #[arg(long, default_value = "bring me the apple")]
    pub line: String,
}

#[derive(Debug, Clone, Args)]
pub struct BenchTrajArgs {
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Reach tasks per robot.
    #[arg(long, default_value_t = 100)]
    pub tasks: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also solve the same tasks with KOMO, using this Python (which must have `robotic`).
    #[arg(long, value_name = "PYTHON", num_args = 0..=1, default_missing_value = "python3")]
    pub vs_komo: Option<PathBuf>,
}

#[derive(Debug, Clone, Args)]
pub struct BenchGraphArgs {
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Robot: a name under robots/.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    /// Builds to time.
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
}

#[derive(Debug, Clone, Args)]
pub struct BenchCollisionArgs {
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Random configurations per robot.
    #[arg(long, default_value_t = 2000)]
    pub configurations: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

#[derive(Debug, Clone, Args)]
pub struct BenchIkArgs {
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Random reachable targets per chain.
    #[arg(long, default_value_t = 1000)]
    pub samples: usize,
    /// Seed of the targets and of the solver's restarts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also solve the same targets with TRAC-IK, using this Python (which must have pytracik).
    #[arg(long, value_name = "PYTHON", num_args = 0..=1, default_missing_value = "python3")]
    pub vs_trac_ik: Option<PathBuf>,
}

/// Which model runs, and how: shared by every command that loads one.
#[derive(Debug, Clone, Args)]
pub struct ModelArgs {
    /// A GGUF model file (default: the embedded model from models/manifest.toml).
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// A llama.cpp LoRA adapter (GGUF) applied at SCALE (default 1); repeat for several.
    #[arg(long, value_name = "PATH[:SCALE]", value_parser = LoraSpec::parse)]
    pub lora: Vec<LoraSpec>,
    /// Threads for llama.cpp (default: the machine's physical cores).
    #[arg(long)]
    pub threads: Option<i32>,
    /// Run the model as it is, without the fine-tuned adapter models/manifest.toml names for it
    /// (the prompted model, with the few-shot prompt).
    #[arg(long, conflicts_with = "lora")]
    pub no_adapter: bool,
}

impl ModelArgs {
    /// The same choice as command-line flags, for a child `inteliplan` process.
    fn as_flags(&self) -> Vec<String> {
        let mut flags = Vec::new();
        if let Some(p) = &self.model {
            flags.extend(["--model".to_string(), p.display().to_string()]);
        }
        for l in &self.lora {
            flags.extend([
                "--lora".to_string(),
                format!("{}:{}", l.path.display(), l.scale),
            ]);
        }
        if let Some(t) = self.threads {
            flags.extend(["--threads".to_string(), t.to_string()]);
        }
        if self.no_adapter {
            flags.push("--no-adapter".to_string());
        }
        flags
    }
}

#[derive(Debug, Clone, Args)]
pub struct BenchLlmArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Repetitions of pp512 / tg128 after the warm-up run (and of llama-bench's).
    #[arg(long, default_value_t = 10)]
    pub reps: usize,
    /// Planner turns to time (the dialogue set is repeated to reach it).
    #[arg(long, default_value_t = 50)]
    pub turns: usize,
    /// llama.cpp's llama-bench binary: measure it on the same model and threads in this run.
    #[arg(long, value_name = "PATH")]
    pub vs_llama_bench: Option<PathBuf>,
    /// Also time llama-cpp-python with a GBNF grammar on the same planner prompts, using this
    /// Python (which must have llama-cpp-python installed).
    #[arg(long, value_name = "PYTHON", num_args = 0..=1, default_missing_value = "python3")]
    pub vs_llama_cpp_python: Option<PathBuf>,
    /// Also time pp512 / tg128 on this CPU variant of llama.cpp (avx2: the fallback every x86-64
    /// CPU with AVX2 runs), in a child process of this binary, as a same-run anchor.
    #[arg(long, value_name = "VARIANT")]
    pub vs_cpu: Option<String>,
    /// Time pp512 / tg128 only and print them as JSON (what `--vs-cpu` runs in its child).
    #[arg(long, hide = true)]
    pub throughput_only: bool,
}

#[derive(Debug, Clone, Args)]
pub struct ChatArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Prompt format: raw (base models) or chat (the model's own chat template).
    /// Default: the manifest's entry, else chat when the model has a template.
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Scene file.
    #[arg(long, value_name = "PATH")]
    pub scene: Option<PathBuf>,
    /// Robot: a name under robots/ or a folder holding robot.toml.
    #[arg(long, default_value = "hsr")]
    pub robot: String,
    /// Guidance rounds after a failure before the robot gives up (the thesis uses 2).
    #[arg(long, default_value_t = 2)]
    pub max_guidance: usize,
    /// Seed of the model's sampler (decoding is greedy) and of the simulated camera's noise; recorded.
    #[arg(long, default_value_t = 0)]
    pub seed: u32,
    /// Record the session to this MCAP file (default: a new file in the sessions folder,
    /// $INTELIPLAN_SESSIONS or ~/.local/state/inteliplan/sessions).
    #[arg(long, value_name = "FILE.mcap", conflicts_with = "no_record")]
    pub record: Option<PathBuf>,
    /// With --record: replace FILE if it exists (without it an existing file is never touched).
    #[arg(long, requires = "record")]
    pub force: bool,
    /// Do not record the session.
    #[arg(long)]
    pub no_record: bool,
    /// Ask the person at once after every failure, as the thesis does (by default the robot
    /// first looks for what it cannot see where things like it are and nearby, and says so).
    #[arg(long)]
    pub no_retry: bool,
    /// What the robot is: the simulated home in this process, or a ROS 2 robot.
    #[arg(long, value_enum, default_value = "sim")]
    pub bridge: BridgeArg,
    #[command(flatten)]
    pub ros: Ros2Args,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    Raw,
    Chat,
}

/// Where models/, prompts/, datasets/ and robots/ live: `$INTELIPLAN_ROOT`, else the current
/// folder when it has them, else the source tree the binary was built from.
pub fn data_root() -> PathBuf {
    if let Some(root) = std::env::var_os("INTELIPLAN_ROOT") {
        return PathBuf::from(root);
    }
    let cwd = std::env::current_dir().unwrap_or_default();
    if cwd.join("models/manifest.toml").is_file() && cwd.join("prompts").is_dir() {
        return cwd;
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Some(Command::Chat(a)) => chat(&a),
        Some(Command::Bench(BenchCommand::Llm(a))) => bench_llm(&a),
        Some(Command::Bench(BenchCommand::Startup(a))) => {
            crate::front::bench::startup::startup(
                &crate::front::bench::startup::StartupBenchArgs {
                    chat_args: a.model.as_flags(),
                    line: &a.line,
                    starts: a.starts,
                    json: a.json,
                },
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(BenchCommand::Finetune(a))) => bench_finetune(&a),
        Some(Command::Bench(BenchCommand::Skills(a))) => {
            if a.homes == 0 {
                bail!("--homes must be at least 1");
            }
            crate::front::bench::skills::skills(&crate::front::bench::skills::SkillsBenchArgs {
                root: &data_root(),
                robots: &a.robots,
                homes: a.homes,
                seed: a.seed,
                json: a.json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(BenchCommand::Ros2(a))) => {
            if a.rounds == 0 || a.starts == 0 {
                bail!("--rounds and --starts must be at least 1");
            }
            if usize::from(a.domain) + a.starts > 232 {
                bail!(
                    "--domain {} with {} starts goes past DDS domain 232",
                    a.domain,
                    a.starts
                );
            }
            crate::front::bench::ros2::ros2(&crate::front::bench::ros2::Ros2BenchArgs {
                root: &data_root(),
                robot: &a.robot,
                starts: a.starts,
                rounds: a.rounds,
                domain: a.domain,
                json: a.json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Graph(g)) => graph_command(&g),
        Some(Command::Scene(SceneCommand::Generate(a))) => scene_generate(&a),
        Some(Command::Replay(a)) => replay(&a),
        Some(Command::Script(ScriptCommand::Run(a))) => script_run(&a),
        Some(Command::Dataset(DatasetCommand::Generate(a))) => dataset_generate(&a),
        Some(Command::Dataset(DatasetCommand::Lint(a))) => dataset_lint(&a),
        Some(Command::Eval(a)) => eval(&a),
        Some(Command::Finetune(a)) => finetune(&a),
        Some(Command::Adapter(AdapterCommand::Combine(a))) => adapter_combine(&a),
        Some(Command::Sim(a)) => sim(&a),
        Some(Command::Bench(BenchCommand::Traj(a))) => {
            crate::front::bench::motion::traj(&crate::front::bench::motion::TrajBenchArgs {
                root: &data_root(),
                tasks: a.tasks.max(1),
                seed: a.seed,
                json: a.json,
                vs_komo: a.vs_komo.as_deref(),
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(BenchCommand::Graph(a))) => {
            crate::front::bench::motion::graph(&crate::front::bench::motion::GraphBenchArgs {
                root: &data_root(),
                robot: &a.robot,
                reps: a.reps,
                json: a.json,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(BenchCommand::Collision(a))) => {
            if a.configurations == 0 {
                bail!("--configurations must be at least 1");
            }
            crate::front::bench::motion::collision(
                &crate::front::bench::motion::CollisionBenchArgs {
                    root: &data_root(),
                    configurations: a.configurations,
                    seed: a.seed,
                    json: a.json,
                },
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(BenchCommand::Ik(a))) => {
            if a.samples == 0 {
                bail!("--samples must be at least 1");
            }
            crate::front::bench::motion::ik(&crate::front::bench::motion::IkBenchArgs {
                root: &data_root(),
                samples: a.samples,
                seed: a.seed,
                json: a.json,
                vs_trac_ik: a.vs_trac_ik.as_deref(),
            })?;
            Ok(ExitCode::SUCCESS)
        }
        None => chat(&cli.chat),
    }
}

/// The base model a training run reads (`--model`, else the embedded one), checked.
fn training_model(root: &Path, model: Option<&Path>) -> anyhow::Result<PathBuf> {
    let manifest = Manifest::load(&root.join("models"))?;
    let model = model
        .map(Path::to_path_buf)
        .unwrap_or_else(|| manifest.path_of(manifest.default_entry()));
    check_model_file(&model, manifest.entry_for(&model))?;
    Ok(model)
}

/// `--threads` for training: at least 1; default the machine's physical cores.
fn training_threads(threads: Option<usize>) -> anyhow::Result<usize> {
    match threads {
        Some(0) => bail!("--threads must be at least 1"),
        Some(t) => Ok(t),
        None => Ok(crate::adapters::llm::physical_cores().max(1) as usize),
    }
}

fn bench_finetune(args: &BenchFinetuneArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let model = training_model(&root, args.model.as_deref())?;
    crate::front::bench::finetune::run(&crate::front::bench::finetune::FinetuneBenchArgs {
        root: &root,
        model: &model,
        data: args.data.as_deref(),
        examples: args.examples,
        batch: args.batch,
        rank: args.lora.rank,
        alpha: args.lora.alpha,
        targets: crate::front::finetune::Target::parse_list(&args.lora.targets)
            .map_err(anyhow::Error::msg)?,
        threads: training_threads(args.threads)?,
        seed: args.seed,
        json: args.json,
        vs_peft: args.vs_peft.as_deref(),
    })?;
    Ok(ExitCode::SUCCESS)
}

fn finetune(args: &FinetuneArgs) -> anyhow::Result<ExitCode> {
    use crate::front::finetune::{FinetuneArgs as Job, Settings};
    let root = data_root();
    let model = training_model(&root, args.model.as_deref())?;
    let threads = training_threads(args.threads)?;
    let targets = crate::front::finetune::Target::parse_list(&args.lora.targets)
        .map_err(anyhow::Error::msg)?;
    let settings = Settings {
        rank: args.lora.rank,
        alpha: args.lora.alpha,
        targets: targets.iter().map(|t| t.short().to_string()).collect(),
        epochs: args.epochs,
        lr: args.lr,
        batch: args.batch,
        seed: args.seed,
        threads,
        max_examples: args.max_examples,
        val_examples: args.val_examples,
        prompts: args.prompts.clone(),
        vocab: args.vocab.clone(),
        autograd: args.autograd,
    };
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
    let job = Job {
        model: &model,
        data: &args.data,
        out: &args.out,
        prompts_dir: &root.join("prompts"),
        settings,
        resume: args.resume.as_deref(),
        init: args.init.as_deref(),
        stop,
    };
    let mut progress = TrainingProgress::new();
    let started = Instant::now();
    let log = crate::front::finetune::on_training_threads(threads, || {
        crate::front::finetune::finetune(&job, &mut progress)
    })?;
    progress.finish();
    let last = log.epochs.last();
    println!(
        "{} {} in {:.0} s: {:.0} tokens/s, {:.2} examples/s{}{}",
        if log.interrupted {
            "stopped; wrote"
        } else {
            "wrote"
        },
        args.out.display(),
        started.elapsed().as_secs_f64(),
        log.tokens_per_sec,
        log.examples_per_sec,
        last.map_or(String::new(), |e| format!(
            ", train loss {:.4}",
            e.train_loss
        )),
        last.and_then(|e| e.val_loss)
            .map_or(String::new(), |v| format!(", validation loss {v:.4}"))
    );
    println!(
        "log {}, loss curve {}, checkpoint {}",
        crate::front::finetune::log_path(&args.out).display(),
        crate::front::finetune::curve_path(&args.out).display(),
        crate::front::finetune::checkpoint_path(&args.out).display()
    );
    if args.register && !log.interrupted {
        let manifest = Manifest::load(&root.join("models"))?;
        let sidecar = register_adapter(&root, &manifest, &model, args, &log)?;
        println!("registered {}", sidecar.display());
    }
    Ok(if log.interrupted {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}

/// Writes `ADAPTER.toml`, the adapter's manifest entry with its provenance.
fn register_adapter(
    root: &Path,
    manifest: &Manifest,
    model: &Path,
    args: &FinetuneArgs,
    log: &crate::front::finetune::TrainLog,
) -> anyhow::Result<PathBuf> {
    let git = |a: &[&str]| {
        std::process::Command::new("git")
            .args(a)
            .current_dir(root)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = git(&["rev-parse", "HEAD"]).unwrap_or_else(|| "unknown".into());
    let dirty = git(&["status", "--porcelain", "--", "src"]).is_some_and(|s| !s.is_empty());
    let summary: serde_json::Value = std::fs::read_to_string(args.data.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default();
    let settings = log.settings.clone().unwrap_or_default();
    let last = log.epochs.last();
    let (file, size_bytes, sha256) = adapter_file(&args.out)?;
    let entry = crate::adapters::llm::AdapterEntry {
        name: String::new(),
        file,
        size_bytes,
        sha256,
        base: manifest
            .entry_for(model)
            .map(|e| e.name.clone())
            .unwrap_or_else(|| model.display().to_string()),
        base_sha256: sha256_file(model).context("hashing the base model")?,
        prompts: settings.prompts.clone(),
        data_seed: summary["seed"].as_u64().unwrap_or(0),
        data_size: summary["size"].as_u64().unwrap_or(0) as usize,
        generator_commit: if dirty {
            format!("{commit} (with uncommitted changes under src/)")
        } else {
            commit
        },
        init: log.init.clone(),
        combined: Vec::new(),
        command: this_command(),
        trained: format!(
            "{} examples, {} epochs, {} steps in {:.0} s on {} threads ({:.0} tokens/s); \
             train loss {:.4}, validation loss {} (before training {})",
            log.train_examples,
            log.epochs.len(),
            log.steps.len(),
            log.steps.iter().map(|s| s.secs).sum::<f64>(),
            settings.threads,
            log.tokens_per_sec,
            last.map_or(f64::NAN, |e| e.train_loss),
            last.and_then(|e| e.val_loss)
                .map_or("-".into(), |v| format!("{v:.4}")),
            log.initial_val_loss
                .map_or("-".into(), |v| format!("{v:.4}")),
        ),
    };
    write_entry(&args.out, &entry, "finetune --register")
}

/// An adapter file's name, size and sha256, for its entry.
fn adapter_file(path: &Path) -> anyhow::Result<(String, u64, String)> {
    Ok((
        path.file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default(),
        std::fs::metadata(path)
            .with_context(|| format!("reading {}", path.display()))?
            .len(),
        sha256_file(path).context("hashing the adapter")?,
    ))
}

/// This process's command line, as an entry records it.
fn this_command() -> String {
    std::iter::once("inteliplan".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes `ADAPTER.toml` beside the adapter `out`: its entry, under a line saying which command
/// wrote it.
fn write_entry(
    out: &Path,
    entry: &crate::adapters::llm::AdapterEntry,
    by: &str,
) -> anyhow::Result<PathBuf> {
    let path = out.with_extension("toml");
    let text = format!(
        "# Written by `inteliplan {by}`: the adapter {} and where it came from.\n\n{}",
        entry.file,
        toml::to_string(entry)?
    );
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

fn adapter_combine(args: &AdapterCombineArgs) -> anyhow::Result<ExitCode> {
    use crate::adapters::llm::AdapterEntry;
    // Each part's entry first, so that a part without provenance fails before anything is written.
    let parts: Vec<AdapterEntry> = if args.register {
        args.lora
            .iter()
            .map(|l| {
                let path = l.path.with_extension("toml");
                let text = std::fs::read_to_string(&path).with_context(|| {
                    format!(
                        "--register needs {}, the part's entry (`finetune --register` writes it)",
                        path.display()
                    )
                })?;
                toml::from_str::<AdapterEntry>(&text)
                    .with_context(|| format!("reading {}", path.display()))
            })
            .collect::<anyhow::Result<_>>()?
    } else {
        Vec::new()
    };
    if let Some(other) = parts
        .iter()
        .find(|p| (&p.base_sha256, &p.prompts) != (&parts[0].base_sha256, &parts[0].prompts))
    {
        bail!(
            "the parts were trained on different base models or prompt sets ({} {} vs {} {})",
            parts[0].base,
            parts[0].prompts,
            other.base,
            other.prompts
        );
    }
    let rank = args.rank.map(|r| r as usize);
    let (merged, cut) = crate::adapters::llm::lora::combine_files(&args.lora, rank)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let bytes = merged.to_bytes();
    std::fs::write(&args.out, &bytes).with_context(|| format!("writing {}", args.out.display()))?;
    let names: Vec<String> = args
        .lora
        .iter()
        .map(|l| format!("{}×{}", l.path.display(), l.scale))
        .collect();
    let how = match rank {
        Some(r) => format!(
            ", cut to rank {r} (at most {:.2} % of a weight update's norm cut)",
            100.0 * cut
        ),
        None => String::new(),
    };
    println!(
        "wrote {} ({} bytes): {}{how}",
        args.out.display(),
        bytes.len(),
        names.join(" + ")
    );
    let Some(last) = parts.last() else {
        return Ok(ExitCode::SUCCESS);
    };
    let combined = args
        .lora
        .iter()
        .zip(&parts)
        .map(|(l, p)| {
            Ok(format!(
                "{} × {} (sha256 {}): {}; {}",
                l.path.display(),
                l.scale,
                sha256_file(&l.path).context("hashing a part")?,
                p.command,
                p.trained
            ))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let (file, size_bytes, sha256) = adapter_file(&args.out)?;
    let entry = AdapterEntry {
        name: String::new(),
        file,
        size_bytes,
        sha256,
        init: None,
        combined,
        command: this_command(),
        trained: format!(
            "not trained here: the sum of {} adapters{how}",
            args.lora.len()
        ),
        ..last.clone()
    };
    let path = write_entry(&args.out, &entry, "adapter combine --register")?;
    println!("registered {}", path.display());
    Ok(ExitCode::SUCCESS)
}

/// Training progress on stderr: a bar (steps, loss, tokens/s, ETA) on a terminal, one plain line
/// per step otherwise.
struct TrainingProgress {
    bar: Option<indicatif::ProgressBar>,
    total: usize,
}

impl TrainingProgress {
    fn new() -> Self {
        TrainingProgress {
            bar: None,
            total: 0,
        }
    }

    fn finish(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
    }
}

fn clock(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

impl crate::front::finetune::Progress for TrainingProgress {
    fn start(&mut self, total: usize, done: usize) {
        self.total = total;
        if std::io::stderr().is_terminal() {
            let bar = indicatif::ProgressBar::new(total as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}")
                    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            bar.set_position(done as u64);
            self.bar = Some(bar);
        }
    }

    fn step(&mut self, log: &crate::front::finetune::StepLog, tokens_per_sec: f64, eta: f64) {
        let msg = format!(
            "epoch {}  loss {:.4}  lr {:.2e}  {:.0} tokens/s  ETA {}",
            log.epoch,
            log.loss,
            log.lr,
            tokens_per_sec,
            clock(eta)
        );
        match &self.bar {
            Some(b) => {
                b.set_position(log.step as u64);
                b.set_message(msg);
            }
            None => eprintln!("step {}/{}  {msg}", log.step, self.total),
        }
    }

    fn message(&mut self, text: &str) {
        match &self.bar {
            Some(b) => b.println(text),
            None => eprintln!("{text}"),
        }
    }
}

fn bench_llm(args: &BenchLlmArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let chosen = choose_model(&root, &args.model, None)?;
    if args.reps == 0 || args.turns == 0 {
        bail!("--reps and --turns must be at least 1");
    }
    crate::front::bench::llm(&crate::front::bench::LlmBenchArgs {
        model: &chosen.path,
        options: chosen.options,
        prompt_set: &chosen.prompt_set,
        reps: args.reps,
        turns: args.turns,
        json: args.json,
        root: &root,
        vs_llama_bench: args.vs_llama_bench.as_deref(),
        vs_llama_cpp_python: args.vs_llama_cpp_python.as_deref(),
        vs_cpu: args.vs_cpu.as_deref(),
        throughput_only: args.throughput_only,
    })?;
    Ok(ExitCode::SUCCESS)
}

fn scene_generate(args: &SceneGenerateArgs) -> anyhow::Result<ExitCode> {
    let text = crate::domain::world::generate::generate(args.seed);
    let path = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("generated-{}.toml", args.seed)));
    match &args.out {
        Some(out) => {
            std::fs::write(out, &text).with_context(|| format!("writing {}", out.display()))?;
            println!("wrote {}", out.display());
        }
        None if args.svg.is_none() => print!("{text}"),
        None => {}
    }
    if let Some(svg) = &args.svg {
        let session = SessionBuilder::new(&data_root(), &args.robot)
            .scene_text(&path, &text)
            .load()?;
        let planner = session.planner();
        let world = &session.world;
        let title = format!(
            "{}: {} rooms, {} pieces of furniture, {} drawers, {} objects; {} reachability graph",
            world.name,
            world.rooms.len(),
            world.furniture.len(),
            world.drawers.len(),
            world.objects.len(),
            session.robot.config.name
        );
        let picture = crate::front::picture::render(world, planner.graph(), None, &title);
        std::fs::write(svg, picture).with_context(|| format!("writing {}", svg.display()))?;
        println!("wrote {}", svg.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn graph_command(command: &GraphCommand) -> anyhow::Result<ExitCode> {
    let args = match command {
        GraphCommand::Build(a) | GraphCommand::Show(a) => a,
        GraphCommand::Query(q) => &q.graph,
    };
    let session = SessionBuilder::new(&data_root(), &args.robot)
        .scene(args.scene.as_deref())
        .load()?;
    let (robot, scene) = (&session.robot, &session.scene_path);
    let mut world = session.world.clone();
    let cache = crate::domain::feasibility::cache_dir();
    if matches!(command, GraphCommand::Build(_))
        && let Some(dir) = &cache
    {
        // Build means build: drop this graph's cache entry first.
        let statics = world.static_obstacles();
        let key = crate::motion::graph::Graph::content_key(
            robot,
            &statics,
            &crate::domain::feasibility::workspace(&world),
            &crate::motion::graph::GraphConfig::default(),
        );
        let _ = std::fs::remove_file(dir.join(format!("graph-{key}.json")));
    }
    let started = Instant::now();
    let mut planner = session.planner();
    let secs = started.elapsed().as_secs_f64();
    let g = planner.graph();
    println!(
        "{} in {}: {} nodes, {} edges ({} in {:.3} s)",
        robot.config.name,
        world.name,
        g.nodes.len(),
        g.edge_count(),
        if planner.from_cache {
            "from the cache"
        } else {
            "built"
        },
        secs
    );
    let mut path = None;
    let mut title = format!(
        "{}: reachability graph in {}",
        robot.config.name, world.name
    );
    if let GraphCommand::Query(q) = command {
        if let Some(site) = &q.from {
            let id = crate::domain::world::SiteId::new(site.as_str());
            let pose = world.stand_pose(&id).with_context(|| {
                format!(
                    "no place or furniture called \"{site}\" in {}",
                    scene.display()
                )
            })?;
            world.robot.base = pose;
            world.robot.at = id;
        }
        let object = crate::domain::world::ObjectId::new(q.to.as_str());
        if world.object(&object).is_none() {
            bail!("no object called \"{}\" in {}", q.to, scene.display());
        }
        let started = Instant::now();
        let result = planner.reach(&world, &object);
        let ms = started.elapsed().as_secs_f64() * 1e3;
        match result {
            Ok(r) => {
                println!(
                    "path to the {} from the {}: cost {:.2}, {} graph nodes, {} waypoints ({ms:.2} ms)",
                    q.to,
                    world.robot.at,
                    r.cost,
                    r.path.nodes.len(),
                    r.path.waypoints.len()
                );
                title = format!("{title}: {} → {}", world.robot.at, q.to);
                path = Some(r.path);
            }
            Err(v) => {
                println!("no path to the {} ({ms:.2} ms): {v}", q.to);
                title = format!("{title}: {} → {} (no path: {v})", world.robot.at, q.to);
            }
        }
    }
    let svg = crate::front::picture::render(&world, planner.graph(), path.as_deref(), &title);
    std::fs::write(&args.out, svg).with_context(|| format!("writing {}", args.out.display()))?;
    println!("wrote {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}

fn chat(args: &ChatArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let session = SessionBuilder::new(&root, &args.robot)
        .scene(args.scene.as_deref())
        .load()?;
    let chosen = choose_model(&root, &args.model, args.format)?;
    let prompts = chosen.prompts(&root)?;
    let mut options = chosen.options.clone();
    options.seed = args.seed;
    let started = Instant::now();
    // The model's sha256 goes into the recording: the manifest's, checked already, or for
    // another file hashed while llama.cpp loads it.
    let hashing = {
        let (p, known) = (chosen.path.clone(), chosen.sha256.clone());
        std::thread::spawn(move || known.or_else(|| sha256_file(&p)))
    };
    // The model loads on its worker thread while the motion planner is made here.
    let loading = LlamaRuntime::spawn(&chosen.path, options)
        .with_context(|| format!("loading {}", chosen.path.display()))?;
    let planner = session.planner();
    let runtime = loading
        .wait()
        .with_context(|| format!("loading {}", chosen.path.display()))?;
    let cancel = runtime.cancel_flag();
    let description = runtime.describe();
    let config = AgentConfig {
        max_guidance_rounds: args.max_guidance,
        seed: u64::from(args.seed),
        autonomous_retries: !args.no_retry,
    };
    let info = session.info(
        &chosen,
        description.clone(),
        hashing.join().ok().flatten(),
        &config,
    );
    let mut agent = match args.bridge {
        BridgeArg::Sim => session.agent(runtime, prompts, config, planner),
        BridgeArg::Ros2 => {
            let endpoint = args.ros.endpoint()?;
            let mut link = crate::adapters::ros2::Ros2Link::connect(&session.robot, &endpoint)
                .map_err(anyhow::Error::msg)?;
            link.set_cancel_flag(cancel.clone());
            link.set_progress(repl::progress_line());
            let tap = crate::adapters::recording::WireTap::default();
            link.set_wire_tap(tap.clone());
            println!(
                "robot: ROS 2 on domain {}, namespace {}",
                endpoint.domain, endpoint.namespace
            );
            let mut agent = session.agent_on(runtime, prompts, config, planner, Box::new(link));
            agent.set_wire_tap(tap);
            agent
        }
    };
    agent.set_cancel_flag(cancel.clone());
    println!(
        "model: {description}, ready in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    match &chosen.default_adapter {
        Some(name) => println!(
            "adapter: {name}, fine-tuned by `inteliplan finetune`; prompts/{} (--no-adapter for the prompted model)",
            chosen.prompt_set
        ),
        None if chosen.options.lora.is_empty() => println!(
            "adapter: none, the prompted model with prompts/{}",
            chosen.prompt_set
        ),
        None => println!("adapter: as given; prompts/{}", chosen.prompt_set),
    }
    {
        let planner = agent.planner();
        println!(
            "motion: reachability graph of {} nodes, {} edges ({})",
            planner.graph().nodes.len(),
            planner.graph().edge_count(),
            if planner.from_cache {
                "from the cache"
            } else {
                "built now"
            }
        );
    }
    if let Some(w) = agent.model_mut().warmth() {
        if w.from_cache {
            println!(
                "prompt: instructions{} from the cache ({} tokens)",
                if w.with_scene {
                    " and the scene of the last start"
                } else {
                    ""
                },
                w.tokens
            );
        } else {
            println!(
                "prompt: warming up — the model reads its instructions ({} tokens) once; later \
                 starts load them from the cache",
                w.tokens
            );
        }
    }
    agent.set_session_info(info.clone());
    let started = if args.no_record {
        None
    } else if let Some(p) = &args.record {
        Some(agent.record_to(p, &info, args.force).map(|()| p.clone()))
    } else {
        crate::adapters::recording::sessions_dir().map(|dir| {
            // A new name each time: another session may take one between the check and the
            // creation (which never replaces a file).
            let mut tried = 0;
            loop {
                let path = crate::adapters::recording::new_session_path(&dir);
                match agent.record_to(&path, &info, false) {
                    Err(crate::adapters::recording::RecordingError::Exists { .. }) if tried < 8 => {
                        tried += 1
                    }
                    other => break other.map(|()| path),
                }
            }
        })
    };
    match started {
        Some(Ok(path)) => println!("recording: {} (--no-record turns it off)", path.display()),
        // Not being able to record is worth saying, not worth refusing to chat.
        Some(Err(e)) => println!("recording: off ({e})"),
        None => {}
    }
    repl::install_interrupt(cancel);
    let mut stdout = std::io::stdout();
    let style = Style::detect();
    let mut input: Box<dyn LineSource> = if std::io::stdin().is_terminal() {
        Box::new(Editor::new(repl::history_path().as_deref())?)
    } else {
        Box::new(PlainLines::new(std::io::stdin().lock()))
    };
    repl::run(&mut agent, input.as_mut(), &mut stdout, style)?;
    Ok(ExitCode::SUCCESS)
}

/// `inteliplan sim --ros2`: the simulated home served over ROS 2 until Ctrl-C or SIGTERM.
fn sim(args: &SimArgs) -> anyhow::Result<ExitCode> {
    if !args.ros2 {
        bail!("say how to serve the simulation: --ros2 (the only way today)");
    }
    if !(args.speed.is_finite() && args.speed >= 0.0) {
        bail!("--speed {} must be 0 or more", args.speed);
    }
    let root = data_root();
    let session = SessionBuilder::new(&root, &args.robot)
        .scene(args.scene.as_deref())
        .load()?;
    let options = crate::adapters::ros2::sim_node::SimNodeOptions {
        endpoint: args.ros.endpoint()?,
        speed: args.speed,
        seed: u64::from(args.seed),
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let on_int = stop.clone();
        let _ = ctrlc::set_handler(move || on_int.store(true, std::sync::atomic::Ordering::SeqCst));
        if let Ok(mut signals) = signal_hook::iterator::Signals::new([
            signal_hook::consts::SIGTERM,
            signal_hook::consts::SIGHUP,
        ]) {
            let stop = stop.clone();
            std::thread::spawn(move || {
                if signals.forever().next().is_some() {
                    stop.store(true, std::sync::atomic::Ordering::SeqCst);
                }
            });
        }
    }
    println!(
        "sim: {} in {} over ROS 2 (domain {}, namespace {}); Ctrl-C stops it",
        session.robot.config.name,
        session.scene_path.display(),
        options.endpoint.domain,
        options.endpoint.namespace
    );
    crate::adapters::ros2::sim_node::serve(
        &session.robot,
        session.world,
        &options,
        &stop,
        Box::new(|line| println!("sim: {line}")),
        || {},
    )
    .map_err(anyhow::Error::msg)?;
    println!("sim: stopped");
    Ok(ExitCode::SUCCESS)
}

/// The script files named, folders expanded to their `*.dialogue` files (sorted).
pub fn script_files(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "dialogue"))
                .collect();
            found.sort();
            if found.is_empty() {
                bail!("{} holds no *.dialogue scripts", p.display());
            }
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn script_run(args: &ScriptRunArgs) -> anyhow::Result<ExitCode> {
    use crate::front::script::{Script, Setup, run_on, run_scripted};
    let root = data_root();
    let setup = Setup {
        ros2: match args.bridge {
            BridgeArg::Sim => None,
            BridgeArg::Ros2 => Some(args.ros.endpoint()?),
        },
        ..Setup::new(&root)
    };
    // The real model, started for the first script that needs it, with its prompt set.
    let mut runtime: Option<(LlamaRuntime, String)> = None;
    let (mut failed, mut met, mut all) = (0, 0, 0);
    let files = script_files(&args.files)?;
    for file in &files {
        let report = Script::load(file).and_then(|script| {
            if script.has_answers() {
                println!(
                    "{}: model: the script's own answers (a scripted test double)",
                    file.display()
                );
                run_scripted(&script, &setup)
            } else {
                setup.check(&script)?;
                let (model, prompt_set) = match runtime.take() {
                    Some(m) => m,
                    None => {
                        let chosen = choose_model(&root, &args.model, None).map_err(|e| {
                            crate::front::script::ScriptError::Setup {
                                path: file.display().to_string(),
                                message: format!("{e:#}"),
                            }
                        })?;
                        let m = chosen.start().map_err(|e| {
                            crate::front::script::ScriptError::Setup {
                                path: file.display().to_string(),
                                message: format!("{e:#}"),
                            }
                        })?;
                        (m, chosen.prompt_set)
                    }
                };
                println!(
                    "{}: model: {} (prompts/{prompt_set})",
                    file.display(),
                    model.describe()
                );
                let real = Setup {
                    prompt_set: &prompt_set,
                    ros2: setup.ros2.clone(),
                    ..Setup::new(&root)
                };
                let (report, model) = run_on(&script, &real, model)?;
                runtime = Some((model, prompt_set));
                Ok(report)
            }
        });
        match report {
            Ok(r) => {
                if args.verbose {
                    for t in &r.turns {
                        println!("{}:{}: user: {}", file.display(), t.line, t.text);
                        for l in &t.transcript {
                            println!("    | {l}");
                        }
                    }
                }
                print!("{}", r.render());
                let (m, a) = r.score();
                met += m;
                all += a;
                if !r.passed() {
                    failed += 1;
                }
            }
            Err(e) => {
                println!("{e}");
                failed += 1;
            }
        }
    }
    println!(
        "{} scripts, {} failed; {met}/{all} expectations met",
        files.len(),
        failed
    );
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn eval(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let Some(task_file) = &args.tasks else {
        return eval_dataset(args);
    };
    let tasks = crate::front::eval::load_checked(&root, &args.robot, task_file)?;
    let chosen = choose_model(&root, &args.model, None)?;
    let runtime = chosen.start()?;
    let started = Instant::now();
    let total = tasks.len();
    let mut done = 0;
    let (report, _) = crate::front::eval::run(
        &root,
        &args.robot,
        &chosen.prompt_set,
        &tasks,
        runtime,
        &mut |r| {
            done += 1;
            eprintln!(
                "[{done}/{total}] {}: plan {} / {}, execute {} / {}{}",
                r.id,
                mark(r.plan_first),
                mark(r.plan_recovered),
                mark(r.execute_first),
                mark(r.execute_recovered),
                r.error
                    .as_ref()
                    .map(|e| format!(" (error: {e})"))
                    .unwrap_or_default()
            );
        },
    )?;
    print!("{}", crate::front::eval::render(&report));
    println!(
        "
{} tasks in {:.0} s",
        report.tasks.len(),
        started.elapsed().as_secs_f64()
    );
    if let Some(out) = &args.json {
        std::fs::write(out, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    // A task that could not run is a problem of the task file (or the model), not a score.
    Ok(if report.tasks.iter().any(|t| t.error.is_some()) {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// `eval --dataset`: the model's answers to the dataset's held-out turns against its targets.
fn eval_dataset(args: &EvalArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let chosen = choose_model(&root, &args.model, None)?;
    let book = chosen.prompts(&root)?;
    let mut runtime = chosen.start()?;
    runtime.warm_up(&book.preamble());
    let description = runtime.describe();
    let started = Instant::now();
    let calls = crate::front::dataset::judge(
        &root,
        &args.robot,
        crate::front::dataset::DataSeed {
            seed: args.data_seed,
            training_homes: args.training_homes,
        },
        args.conversations,
        &mut runtime,
        &book,
        &mut |done, total| {
            if done % 20 == 0 || done == total {
                eprintln!("[{done}/{total}] conversations");
            }
        },
    )?;
    let report = crate::front::eval::DatasetReport::new(&description, &chosen.prompt_set, &calls);
    print!("{}", report.render());
    println!(
        "\n{} model calls in {:.0} s",
        calls.len(),
        started.elapsed().as_secs_f64()
    );
    if let Some(out) = &args.json {
        std::fs::write(out, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!("wrote {}", out.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn mark(ok: bool) -> &'static str {
    if ok { "ok" } else { "no" }
}

fn dataset_generate(args: &DatasetGenerateArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let started = Instant::now();
    let summary = crate::front::dataset::generate(&crate::front::dataset::GenerateArgs {
        root: &root,
        out: &args.out,
        seed: args.seed,
        size: args.size,
        robot: &args.robot,
        training_homes: args.training_homes,
    })?;
    print!("{}", crate::front::dataset::render_summary(&summary));
    println!(
        "wrote {} in {:.1} s",
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

fn dataset_lint(args: &DatasetLintArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let mut bad = 0;
    for f in &args.files {
        let (count, problems) = crate::front::dataset::lint(f, &root)?;
        for p in &problems {
            println!("{}:{}: {} {}", f.display(), p.line, p.id, p.problem);
        }
        println!(
            "{}: {count} records, {} problems",
            f.display(),
            problems.len()
        );
        bad += problems.len();
    }
    Ok(if bad == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn replay(args: &ReplayArgs) -> anyhow::Result<ExitCode> {
    let root = data_root();
    let recording = crate::adapters::recording::read(&args.file)?;
    let info = &recording.info;
    if recording.truncated {
        println!(
            "note: {} ends without its summary (the session was killed); replaying what it holds",
            args.file.display()
        );
    }
    let robot_name = match &args.robot {
        Some(r) => r.clone(),
        None if root
            .join("robots")
            .join(&info.robot)
            .join("robot.toml")
            .is_file()
            && !info.robot.contains(['/', '\\']) =>
        {
            info.robot.clone()
        }
        None => bail!(
            "the recording was made with the robot folder \"{}\", which is not one of robots/; \
             replay loads a robot from elsewhere only when told: pass --robot NAME|DIR",
            info.robot
        ),
    };
    let session = SessionBuilder::new(&root, &robot_name)
        .scene_text(Path::new(&info.scene_path), &info.scene_toml)
        .load()?;
    let model_args = if args.recorded_model {
        let recorded_lora = info
            .lora
            .iter()
            .map(|l| LoraSpec::parse(l).map_err(anyhow::Error::msg))
            .collect::<anyhow::Result<Vec<_>>>()
            .context("the recording's LoRA adapters")?;
        ModelArgs {
            model: Some(
                info.model_path
                    .as_ref()
                    .map(PathBuf::from)
                    .context("the recording names no model file; give one with --model")?,
            ),
            no_adapter: recorded_lora.is_empty(),
            lora: recorded_lora,
            threads: args.threads,
        }
    } else {
        ModelArgs {
            model: args.model.clone(),
            no_adapter: info.lora.is_empty(),
            lora: Vec::new(),
            threads: args.threads,
        }
    };
    let chosen = choose_model(&root, &model_args, None)?;
    let prompts = chosen.prompts(&root)?;
    let (model_path, mut options) = (chosen.path, chosen.options);
    options.seed = u32::try_from(info.seed).unwrap_or(0);
    let sha = chosen.sha256.or_else(|| sha256_file(&model_path));
    if info.model_sha256.is_some() && sha != info.model_sha256 {
        println!(
            "note: the recording was made with {} (sha256 {}); replaying with {} (sha256 {}): decisions may differ",
            info.model_path.as_deref().unwrap_or("another model"),
            info.model_sha256.as_deref().unwrap_or("?"),
            model_path.display(),
            sha.as_deref().unwrap_or("unreadable"),
        );
    }
    let now: Vec<String> = options.lora.iter().map(|l| l.to_string()).collect();
    let recorded: Vec<String> = info
        .lora
        .iter()
        .filter_map(|l| LoraSpec::parse(l).ok().map(|l| l.to_string()))
        .collect();
    if now != recorded {
        println!(
            "note: the recording used the adapters [{}]; replaying with [{}]{}",
            recorded.join(", "),
            now.join(", "),
            if args.recorded_model {
                ""
            } else {
                " (--recorded-model loads the recorded ones)"
            }
        );
    }
    if robot_name != info.robot {
        println!(
            "note: the recording was made with the robot {}; replaying with {robot_name}",
            info.robot
        );
    }
    let runtime = LlamaRuntime::start(&model_path, options)
        .with_context(|| format!("loading {}", model_path.display()))?;
    let planner = session.planner();
    let mut agent = session.agent(
        runtime,
        prompts,
        AgentConfig {
            max_guidance_rounds: info.max_guidance_rounds,
            seed: info.seed,
            autonomous_retries: info.autonomous_retries,
        },
        planner,
    );
    println!(
        "replaying {} ({} events; scene {}, robot {}, seed {})",
        args.file.display(),
        recording.events.len(),
        info.scene_path,
        info.robot,
        info.seed
    );
    let report = crate::front::replay::replay(&recording, &mut agent, &mut |n, turn, diffs| {
        let mark = if diffs.is_empty() { "same" } else { "DIFFERS" };
        println!("  turn {n}: {} … {mark}", turn.line);
        for d in diffs {
            println!(
                "    {}: recorded {}\n    {:width$}  now      {}",
                d.what,
                d.recorded,
                "",
                d.now,
                width = d.what.len()
            );
        }
    });
    println!(
        "{} turns, {} faults, {} resets replayed: {}",
        report.turns,
        report.faults,
        report.resets,
        if report.differences.is_empty() {
            "every decision is the same".to_string()
        } else {
            format!("{} decisions differ", report.differences.len())
        }
    );
    Ok(if report.differences.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
