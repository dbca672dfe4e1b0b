//! Shared helpers for the integration tests: the home scene, the robots, and an event recorder.
#![allow(dead_code)]

pub mod mutate;
pub mod walker;

use std::path::{Path, PathBuf};

use inteliplan::adapters::bridge::ExecError;
use inteliplan::adapters::llm::{Generation, LanguageModel};
use inteliplan::agent::{Agent, AgentConfig, Events};
use inteliplan::domain::prompt::PromptBook;
use inteliplan::domain::skills::Step;
use inteliplan::domain::world::{Change, World};
use inteliplan::motion::robot::Robot;

/// The project's root. The first call also points the caches (reachability graphs, verified
/// models, saved prompt states) at `target/test-cache` for the whole test binary and the chats
/// it starts, so tests neither read nor fill the user's `~/.cache/inteliplan`.
pub fn root() -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // SAFETY: every test reaches `root()` (directly or through the helpers here) before it
        // makes an agent or a model, which are what read the variable; `call_once` makes a
        // second caller wait until it is set.
        unsafe { std::env::set_var("INTELIPLAN_CACHE", root.join("target/test-cache")) };
    });
    root
}

/// The embedded model's file and its manifest entry; panics with the install hint when missing.
pub fn embedded_model() -> (PathBuf, inteliplan::adapters::llm::ModelEntry) {
    let manifest = inteliplan::adapters::llm::Manifest::load(&root().join("models")).unwrap();
    let entry = manifest.default_entry().clone();
    let path = manifest.path_of(&entry);
    if let Err(e) = inteliplan::adapters::llm::check_model_file(&path, Some(&entry)) {
        panic!("this test needs the embedded model: {e}");
    }
    (path, entry)
}

pub fn agent<M: LanguageModel>(model: M) -> Agent<M> {
    agent_with(
        model,
        AgentConfig::default(),
        &root().join("datasets/scenes/home.toml"),
    )
}

pub fn agent_with<M: LanguageModel>(model: M, config: AgentConfig, scene: &Path) -> Agent<M> {
    robot_agent(model, config, scene, "hsr")
}

/// The python of a venv under `target/NAME` holding `packages` (wheels from PyPI, for tests
/// only, never shipped), made once: `check` is the import that shows it is ready.
pub fn venv_python(name: &str, packages: &[&str], check: &str) -> PathBuf {
    use std::process::Command;
    static VENV: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _once = VENV.lock().unwrap_or_else(|p| p.into_inner());
    let venv = root().join("target").join(name);
    let python = venv.join("bin/python");
    let ready = Command::new(&python)
        .args(["-c", check])
        .status()
        .is_ok_and(|s| s.success());
    if !ready {
        let made = Command::new("python3")
            .arg("-m")
            .arg("venv")
            .arg(&venv)
            .status()
            .expect("python3 runs");
        assert!(made.success(), "python3 -m venv {}", venv.display());
        let installed = Command::new(venv.join("bin/pip"))
            .args(["install", "-q", "--only-binary", ":all:"])
            .args(packages)
            .status()
            .expect("pip runs");
        assert!(installed.success(), "pip install {packages:?}");
    }
    python
}

/// The embedded model on the real runtime, no adapter, as `inteliplan chat --no-adapter` starts it.
pub fn embedded_runtime() -> inteliplan::adapters::llm::LlamaRuntime {
    let (path, entry) = embedded_model();
    let options = inteliplan::adapters::llm::RuntimeOptions {
        format: Some(entry.prompt_format),
        ..Default::default()
    };
    inteliplan::adapters::llm::LlamaRuntime::start(&path, options).unwrap()
}

/// The embedded model with the shipped adapter and its prompt set, as `make run` starts it.
pub fn shipped_model() -> (inteliplan::adapters::llm::LlamaRuntime, PromptBook) {
    use inteliplan::adapters::llm::{LoraSpec, Manifest, RuntimeOptions};
    let (path, entry) = embedded_model();
    let manifest = Manifest::load(&root().join("models")).unwrap();
    let adapter = manifest
        .default_adapter_for(&path)
        .expect("models/manifest.toml names the shipped adapter");
    let options = RuntimeOptions {
        format: Some(entry.prompt_format),
        lora: vec![LoraSpec {
            path: manifest.adapter_path(adapter),
            scale: 1.0,
        }],
        ..RuntimeOptions::default()
    };
    let runtime = inteliplan::adapters::llm::LlamaRuntime::start(&path, options).unwrap();
    let book = PromptBook::load_set(&root().join("prompts"), "finetuned.toml").unwrap();
    (runtime, book)
}

/// An agent on the HSR in `scene` with a given prompt set.
pub fn agent_with_prompts<M: LanguageModel>(
    model: M,
    prompts: PromptBook,
    scene: &Path,
) -> Agent<M> {
    let robot = Robot::load(&root().join("robots/hsr")).unwrap();
    let world = World::load(scene, robot.config.base_radius_m).unwrap();
    Agent::new(world, &robot, model, prompts, AgentConfig::default())
}

/// An agent on one of the repository's robots (`hsr`, `pr2`).
pub fn robot_agent<M: LanguageModel>(
    model: M,
    config: AgentConfig,
    scene: &Path,
    robot: &str,
) -> Agent<M> {
    let root = root();
    let robot = Robot::load(&root.join("robots").join(robot)).unwrap();
    let world = World::load(scene, robot.config.base_radius_m).unwrap();
    let prompts = PromptBook::load(&root.join("prompts")).unwrap();
    Agent::new(world, &robot, model, prompts, config)
}

/// Collects what the agent reports, one line per event.
#[derive(Debug, Default)]
pub struct Recorder {
    pub answer: String,
    pub lines: Vec<String>,
    pub generations: Vec<Generation>,
}

impl Events for Recorder {
    fn robot_text(&mut self, text: &str) {
        self.answer.push_str(text);
    }
    fn robot_done(&mut self, generation: &Generation) {
        self.generations.push(generation.clone());
        self.lines.push(format!("<robot>:{}", self.answer));
        self.answer.clear();
    }
    fn step(&mut self, index: usize, total: usize, step: &Step, result: &Result<(), ExecError>) {
        let status = match result {
            Ok(()) => "done".to_string(),
            Err(e) => format!("failed: {e}"),
        };
        self.lines
            .push(format!("[{index}/{total}] {step} {status}"));
    }
    fn world_changed(&mut self, changes: &[Change]) {
        for c in changes {
            self.lines.push(format!("world: {c}"));
        }
    }
    fn say(&mut self, text: &str) {
        self.lines.push(format!("robot: {text}"));
    }
}

/// What a session on the home with the scripted test model is recorded with.
pub fn session_info(seed: u64) -> inteliplan::adapters::recording::SessionInfo {
    let scene = root().join("datasets/scenes/home.toml");
    inteliplan::adapters::recording::SessionInfo {
        version: inteliplan::adapters::recording::VERSION,
        program: "test".into(),
        scene_path: scene.display().to_string(),
        scene_toml: std::fs::read_to_string(&scene).unwrap(),
        robot: "hsr".into(),
        model: "scripted test model".into(),
        model_path: None,
        model_sha256: None,
        lora: Vec::new(),
        prompt_set: "planner.toml".into(),
        seed,
        max_guidance_rounds: 2,
        autonomous_retries: false,
    }
}

/// The raw records of a `dataset generate` folder's split ("train" or "test").
pub fn read_raw(dir: &Path, split: &str) -> Vec<inteliplan::front::dataset::RawRecord> {
    std::fs::read_to_string(dir.join("raw").join(format!("{split}.jsonl")))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
