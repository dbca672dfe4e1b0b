//! A session's parts, chosen once for every command that runs one: the robot and the scene
//! (`SessionBuilder` → `Session`), the model with its adapters and the prompt set they were
//! trained with (`choose_model` → `ModelChoice`), the motion planner, and the agent over them.
//! The only place a front end turns names and paths into loaded components.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};

use crate::adapters::llm::{
    LanguageModel, LlamaRuntime, LoraSpec, Manifest, PromptFormat, RuntimeOptions,
    check_model_file, sha256_file,
};
use crate::adapters::recording::SessionInfo;
use crate::agent::{Agent, AgentConfig};
use crate::domain::feasibility::MotionPlanner;
use crate::domain::prompt::PromptBook;
use crate::domain::world::{World, WorldError};
use crate::front::cli::{FormatArg, ModelArgs};
use crate::motion::robot::Robot;

/// Which robot and which scene: `robots/<name>` (or a folder), a scene file or the home scene,
/// or a scene's text as a recording kept it.
#[derive(Debug, Clone)]
pub struct SessionBuilder {
    root: PathBuf,
    robot: String,
    scene: Option<PathBuf>,
    scene_text: Option<String>,
}

/// A loaded robot and scene.
#[derive(Debug, Clone)]
pub struct Session {
    /// The robot as named (`hsr`, or a folder).
    pub robot_name: String,
    pub robot: Robot,
    pub scene_path: PathBuf,
    /// The scene file's text as it was loaded (for recordings).
    pub scene_toml: String,
    pub world: World,
}

impl SessionBuilder {
    /// The robot `robot` in the home scene, from the data under `root`.
    pub fn new(root: &Path, robot: &str) -> Self {
        Self {
            root: root.to_path_buf(),
            robot: robot.to_string(),
            scene: None,
            scene_text: None,
        }
    }

    /// A scene file instead of the home scene (`None` keeps the home scene).
    pub fn scene(mut self, path: Option<&Path>) -> Self {
        self.scene = path.map(Path::to_path_buf);
        self
    }

    /// The scene as a recording kept it: its text, and the path it was loaded from (for errors).
    pub fn scene_text(mut self, path: &Path, text: &str) -> Self {
        self.scene = Some(path.to_path_buf());
        self.scene_text = Some(text.to_string());
        self
    }

    pub fn load(self) -> anyhow::Result<Session> {
        let robot = crate::motion::robot::load_named(&self.root, &self.robot)
            .map_err(anyhow::Error::msg)?;
        let scene_path = self
            .scene
            .unwrap_or_else(|| self.root.join("datasets/scenes/home.toml"));
        let scene_toml = match self.scene_text {
            Some(text) => text,
            None => std::fs::read_to_string(&scene_path).map_err(|io| WorldError::Read {
                path: scene_path.clone(),
                io,
            })?,
        };
        let world = World::from_toml(&scene_toml, &scene_path, robot.config.base_radius_m)?;
        Ok(Session {
            robot_name: self.robot,
            robot,
            scene_path,
            scene_toml,
            world,
        })
    }
}

impl Session {
    /// The motion planner for this robot and scene: its reachability graph from the user's
    /// cache when one was built before, else built now (and cached).
    pub fn planner(&self) -> MotionPlanner {
        MotionPlanner::new(
            &self.robot,
            &self.world,
            crate::domain::feasibility::cache_dir().as_deref(),
        )
    }

    /// What a recording keeps of this session: with the model that runs it, its description
    /// and sha256 (when known), and the agent's settings.
    pub fn info(
        &self,
        model: &ModelChoice,
        description: String,
        model_sha256: Option<String>,
        config: &AgentConfig,
    ) -> SessionInfo {
        SessionInfo {
            version: crate::adapters::recording::VERSION,
            program: format!("inteliplan {}", env!("CARGO_PKG_VERSION")),
            scene_path: self.scene_path.display().to_string(),
            scene_toml: self.scene_toml.clone(),
            robot: self.robot_name.clone(),
            model: description,
            model_path: Some(model.path.display().to_string()),
            model_sha256,
            lora: model
                .options
                .lora
                .iter()
                .map(|l| format!("{}:{}", l.path.display(), l.scale))
                .collect(),
            prompt_set: model.prompt_set.clone(),
            seed: config.seed,
            max_guidance_rounds: config.max_guidance_rounds,
            autonomous_retries: config.autonomous_retries,
        }
    }

    /// The agent over this session's world and robot, the model and its prompts, and a motion
    /// planner (`planner()`, made while the model loads).
    pub fn agent<M: LanguageModel>(
        self,
        model: M,
        prompts: PromptBook,
        config: AgentConfig,
        planner: MotionPlanner,
    ) -> Agent<M> {
        Agent::with_planner(self.world, &self.robot, model, prompts, config, planner)
    }

    /// `agent` on the robot behind `link` (a ROS 2 robot) instead of the simulated home.
    pub fn agent_on<M: LanguageModel>(
        self,
        model: M,
        prompts: PromptBook,
        config: AgentConfig,
        planner: MotionPlanner,
        link: Box<dyn crate::adapters::link::RobotLink>,
    ) -> Agent<M> {
        Agent::on_link(self.world, model, prompts, config, planner, link)
    }
}

impl ModelChoice {
    /// The prompt set the turns are rendered with, from `prompts/`.
    pub fn prompts(&self, root: &Path) -> anyhow::Result<PromptBook> {
        Ok(PromptBook::load_set(
            &root.join("prompts"),
            &self.prompt_set,
        )?)
    }

    /// llama.cpp with this model and its options, loaded now.
    pub fn start(&self) -> anyhow::Result<LlamaRuntime> {
        LlamaRuntime::start(&self.path, self.options.clone())
            .with_context(|| format!("loading {}", self.path.display()))
    }
}

/// What a command runs: the model file, the runtime options, and the prompt set the turns are
/// rendered with (the one the adapter was trained with, else the prompted model's).
pub struct ModelChoice {
    pub path: PathBuf,
    /// The model file's sha256 when the manifest lists it (checked then; else not known yet).
    pub sha256: Option<String>,
    pub options: RuntimeOptions,
    pub prompt_set: String,
    /// The manifest's default adapter, when it was applied.
    pub default_adapter: Option<String>,
}

/// Where the evaluated prompt prefix is kept between runs: `prompt/` in the cache folder, unless
/// `INTELIPLAN_PROMPT_CACHE=off` (the startup benchmark's anchor).
fn prompt_cache_dir() -> Option<PathBuf> {
    if std::env::var_os("INTELIPLAN_PROMPT_CACHE").is_some_and(|v| v == "off") {
        return None;
    }
    crate::domain::feasibility::cache_dir().map(|d| d.join("prompt"))
}

/// The model file to run (`--model`, else the manifest's default), checked, and runtime options
/// for it: the prompt format from `--format`, else its manifest entry; `--threads` if given; the
/// `--lora` adapters, else the manifest's default adapter for that model unless `--no-adapter`.
pub fn choose_model(
    root: &Path,
    args: &ModelArgs,
    format: Option<FormatArg>,
) -> anyhow::Result<ModelChoice> {
    let manifest = Manifest::load(&root.join("models"))?;
    let path = args
        .model
        .clone()
        .unwrap_or_else(|| manifest.path_of(manifest.default_entry()));
    let entry = manifest.entry_for(&path);
    let sha256 = check_model_file(&path, entry)?;
    let format = match format {
        Some(FormatArg::Raw) => Some(PromptFormat::Raw),
        Some(FormatArg::Chat) => Some(PromptFormat::Chat),
        None => entry.map(|e| e.prompt_format),
    };
    let mut lora = args.lora.clone();
    let mut default_adapter = None;
    if lora.is_empty()
        && !args.no_adapter
        && let Some(a) = manifest.default_adapter_for(&path)
    {
        let file = manifest.adapter_path(a);
        check_adapter_file(&file, a)?;
        lora.push(LoraSpec {
            path: file,
            scale: 1.0,
        });
        default_adapter = Some(a.name.clone());
    }
    let prompt_set = prompt_set_of(&lora)?;
    let mut options = RuntimeOptions {
        format,
        lora,
        prefix_cache: prompt_cache_dir(),
        ..RuntimeOptions::default()
    };
    if let Some(t) = args.threads {
        if t < 1 {
            bail!("--threads must be at least 1");
        }
        options.threads = t;
    }
    Ok(ModelChoice {
        path,
        sha256,
        options,
        prompt_set,
        default_adapter,
    })
}

/// The shipped adapter is the file the manifest describes (size and sha256).
fn check_adapter_file(
    path: &Path,
    entry: &crate::adapters::llm::AdapterEntry,
) -> anyhow::Result<()> {
    let size = std::fs::metadata(path)
        .with_context(|| {
            format!(
                "cannot open the default adapter {} (use --no-adapter to run without it)",
                path.display()
            )
        })?
        .len();
    let sha = sha256_file(path);
    if size != entry.size_bytes || sha.as_deref() != Some(entry.sha256.as_str()) {
        bail!(
            "adapter {} does not match models/manifest.toml ({} bytes, sha256 {}; expected {} bytes, {}); \
             restore it with `git checkout {}` or retrain it with `make finetune`",
            path.display(),
            size,
            sha.as_deref().unwrap_or("unreadable"),
            entry.size_bytes,
            entry.sha256,
            path.display()
        );
    }
    Ok(())
}

/// The prompt set the adapters were trained with (`inteliplan.prompt_set` in their metadata,
/// written by `inteliplan finetune`); the prompted model's when none names one.
fn prompt_set_of(lora: &[LoraSpec]) -> anyhow::Result<String> {
    let mut sets = std::collections::BTreeSet::new();
    for l in lora {
        let g = crate::adapters::llm::gguf::Gguf::read(&l.path)
            .with_context(|| format!("reading the LoRA adapter {}", l.path.display()))?;
        if let Some(s) = g.get_str(crate::front::finetune::PROMPT_SET_KEY) {
            sets.insert(s.to_string());
        }
    }
    match sets.len() {
        0 => Ok(crate::domain::prompt::DEFAULT_SET.to_string()),
        1 => Ok(sets.into_iter().next().unwrap_or_default()),
        _ => bail!(
            "the adapters were trained with different prompt sets ({}); use one at a time",
            sets.into_iter().collect::<Vec<_>>().join(", ")
        ),
    }
}
