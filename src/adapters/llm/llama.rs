//! The llama.cpp runtime: one worker thread owning backend, model and context.
//!
//! Each turn prefills only the tokens that differ from the previous prompt (the instructions and
//! few-shot block stay in the KV cache), then decodes greedily under the grammar: candidates are
//! taken in logit order and the first whose text keeps the answer in the grammar wins, which is
//! exactly the argmax over the allowed tokens.

use std::io::Read;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::time::Instant;

use llama_cpp_2::context::params::LlamaContextParams;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaChatMessage, LlamaModel};
use llama_cpp_2::token::LlamaToken;

use super::lora::{self, LoraSpec};
use super::prefix;
use super::{Generation, LanguageModel, LlmError, ModelEntry, PromptFormat};
use crate::domain::answer::{AnswerGrammar, AnswerState, Kind};

/// Settings of the runtime; `Default` is what `inteliplan chat` uses.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    pub threads: i32,
    pub n_ctx: u32,
    pub seed: u32,
    /// Stop an answer that has not finished after this many tokens.
    pub max_tokens: usize,
    /// Append the text the grammar forces without sampling it (decoded in one batch).
    pub force: bool,
    /// `None`: use the model's chat template when its GGUF has one, else raw.
    pub format: Option<PromptFormat>,
    /// LoRA adapters applied on top of the model (combined into one when several).
    pub lora: Vec<LoraSpec>,
    /// Keep the evaluated prompt prefix in this folder between runs (`prefix::PrefixStore`).
    pub prefix_cache: Option<PathBuf>,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            threads: physical_cores(),
            n_ctx: 4096,
            seed: 0,
            max_tokens: 192,
            force: true,
            format: None,
            lora: Vec::new(),
            prefix_cache: None,
        }
    }
}

/// Physical cores (hyper-threads share a core's arithmetic units, which llama.cpp saturates):
/// distinct (physical id, core id) pairs in /proc/cpuinfo, else the logical CPU count.
pub fn physical_cores() -> i32 {
    let logical = std::thread::available_parallelism()
        .map(|n| n.get() as i32)
        .unwrap_or(2);
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
        return logical;
    };
    let mut cores = std::collections::BTreeSet::new();
    let mut physical = "";
    for line in info.lines() {
        let (key, value) = line
            .split_once(':')
            .map(|(k, v)| (k.trim(), v.trim()))
            .unwrap_or(("", ""));
        match key {
            "physical id" => physical = value,
            "core id" => {
                cores.insert((physical.to_string(), value.to_string()));
            }
            _ => {}
        }
    }
    if cores.is_empty() {
        logical
    } else {
        (cores.len() as i32).min(logical)
    }
}

/// Checks that a file looks like a whole GGUF model before llama.cpp sees it, so a missing,
/// truncated or foreign file gets a message that says what to do. With a manifest entry, its
/// sha256 is checked too and returned.
pub fn check_model_file(
    path: &Path,
    entry: Option<&ModelEntry>,
) -> Result<Option<String>, LlmError> {
    let hint = if entry.is_some_and(|e| !e.pypi_chunks.is_empty()) {
        " (run `make model` to install it)"
    } else {
        ""
    };
    let meta = std::fs::metadata(path).map_err(|e| {
        LlmError::ModelFile(format!(
            "cannot open model file {}: {e}{hint}",
            path.display()
        ))
    })?;
    if !meta.is_file() {
        return Err(LlmError::ModelFile(format!(
            "model path {} is not a file",
            path.display()
        )));
    }
    let mut magic = [0u8; 4];
    let read = std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut magic));
    if read.is_err() || &magic != b"GGUF" {
        return Err(LlmError::ModelFile(format!(
            "{} is not a GGUF model file (it does not start with \"GGUF\"); llama.cpp models are .gguf files",
            path.display()
        )));
    }
    if let Some(e) = entry
        && meta.len() != e.size_bytes
    {
        return Err(LlmError::ModelFile(format!(
            "model file {} is {} bytes but models/manifest.toml says {} (truncated or a different file); \
             delete it and run `make model`",
            path.display(),
            meta.len(),
            e.size_bytes
        )));
    }
    let Some(e) = entry.filter(|e| !e.sha256.is_empty()) else {
        return Ok(None);
    };
    super::verify_sha256(
        path,
        &meta,
        &e.sha256,
        crate::domain::feasibility::cache_dir().as_deref(),
    )?;
    Ok(Some(e.sha256.clone()))
}

enum Request {
    Generate {
        prompt: String,
        grammar: Box<AnswerGrammar>,
        mode: Mode,
        /// Stop as cancelled at the first cancellation point with this many tokens.
        cancel_after: Option<usize>,
        events: Sender<Event>,
    },
    /// Evaluate a prefix into the cache (or load its saved state); nothing is generated. Says
    /// which on `report` before it starts.
    Warm {
        prefix: String,
        report: Sender<Warmth>,
    },
    /// Forget the prompt cache: the next prompt is evaluated from scratch.
    Clear,
    /// Tokens of each text, as prompts are tokenized (`bos`: with the model's start token).
    Tokenize {
        texts: Vec<String>,
        bos: bool,
        reply: Sender<Vec<Vec<u32>>>,
    },
    /// Log-probabilities of the next token after `tokens`, then greedy steps without a grammar.
    Score {
        tokens: Vec<u32>,
        steps: usize,
        reply: Sender<Result<Scored, LlmError>>,
    },
    /// Measure raw prompt processing and generation speed (llama-bench's pp / tg).
    Throughput {
        text: String,
        pp: usize,
        tg: usize,
        reps: usize,
        reply: Sender<Result<Throughput, LlmError>>,
    },
}

/// How the prompt prefix is being made ready (`LlamaRuntime::warmth`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Warmth {
    /// Tokens ready in the cache once done: the prefix's, or a loaded state's (which may hold
    /// a scene after the prefix).
    pub tokens: usize,
    /// Loaded from the state a run before this one saved, rather than evaluated now.
    pub from_cache: bool,
    /// The loaded state also holds the scene of that run's first turn.
    pub with_scene: bool,
}

/// Raw speed of the runtime, measured the way llama-bench measures: `pp` prompt tokens decoded
/// as one batch from an empty cache, and `tg` tokens generated one at a time; each repeated after
/// one warm-up run. Seconds per repetition.
#[derive(Debug, Clone, PartialEq)]
pub struct Throughput {
    pub pp_tokens: usize,
    pub tg_tokens: usize,
    pub pp_secs: Vec<f64>,
    pub tg_secs: Vec<f64>,
}

/// What `LlamaRuntime::score` found: at each of `steps` positions, the log-probabilities of the
/// whole vocabulary for the next token, and the token greedy decoding took there.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    pub logprobs: Vec<Vec<f32>>,
    pub greedy: Vec<u32>,
}

enum Event {
    Text(String),
    Done(Result<Generation, LlmError>),
}

/// How a request decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Under the grammar; `force`: forced text is appended without sampling.
    Constrained { force: bool },
    /// Ignore the grammar and take the argmax of the whole vocabulary for this many tokens: the
    /// benchmark's unconstrained anchor.
    Free { tokens: usize },
}

/// Handle to the worker thread.
pub struct LlamaRuntime {
    /// How `generate` decodes (the benchmark switches it).
    pub mode: Mode,
    requests: Option<Sender<Request>>,
    worker: Option<std::thread::JoinHandle<()>>,
    cancel: Arc<AtomicBool>,
    /// Set when the runtime is dropped: the worker stops evaluating at its next batch.
    stop: Arc<AtomicBool>,
    /// For the next request: `LanguageModel::cancel_after`.
    cancel_after: Option<usize>,
    description: String,
    /// The report of the last `warm_up`, until read.
    warmth: Option<Receiver<Warmth>>,
}

/// A runtime whose worker is still loading the model (`LlamaRuntime::spawn`): the caller can do
/// other work meanwhile, then `wait`.
pub struct Loading {
    runtime: LlamaRuntime,
    ready: Receiver<Result<(String, PromptFormat), LlmError>>,
    path: PathBuf,
    options: RuntimeOptions,
}

impl Loading {
    /// Waits until the model is loaded (or failed to load).
    pub fn wait(self) -> Result<LlamaRuntime, LlmError> {
        let Loading {
            mut runtime,
            ready,
            path,
            options,
        } = self;
        let (info, format) = ready.recv().map_err(|_| LlmError::WorkerGone)??;
        runtime.description = format!(
            "{} ({info}; greedy, seed {}, {} threads, {} format{})",
            path.display(),
            options.seed,
            options.threads,
            match format {
                PromptFormat::Raw => "raw",
                PromptFormat::Chat => "chat",
            },
            if options.lora.is_empty() {
                String::new()
            } else {
                let l: Vec<String> = options.lora.iter().map(|l| l.to_string()).collect();
                format!(", LoRA {}", l.join(" + "))
            }
        );
        Ok(runtime)
    }
}

impl LlamaRuntime {
    /// Loads the model on a new worker thread and waits until it is ready.
    pub fn start(path: &Path, options: RuntimeOptions) -> Result<LlamaRuntime, LlmError> {
        Self::spawn(path, options)?.wait()
    }

    /// Starts loading the model on a new worker thread and returns at once.
    pub fn spawn(path: &Path, options: RuntimeOptions) -> Result<Loading, LlmError> {
        super::cpu::route_logs();
        let (req_tx, req_rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let cancel = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let path_buf = path.to_path_buf();
        let flags = (cancel.clone(), stop.clone());
        let opts = options.clone();
        let worker = std::thread::Builder::new()
            .name("llm".into())
            .spawn(move || worker(path_buf, opts, ready_tx, req_rx, flags))
            .map_err(|e| LlmError::Load {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
        Ok(Loading {
            runtime: LlamaRuntime {
                mode: Mode::Constrained {
                    force: options.force,
                },
                requests: Some(req_tx),
                worker: Some(worker),
                cancel,
                stop,
                cancel_after: None,
                description: String::new(),
                warmth: None,
            },
            ready: ready_rx,
            path: path.to_path_buf(),
            options,
        })
    }

    /// Measures raw prompt-processing and generation speed on tokens of `text` (repeated as
    /// needed). Clears the prompt cache.
    pub fn throughput(
        &self,
        text: &str,
        pp: usize,
        tg: usize,
        reps: usize,
    ) -> Result<Throughput, LlmError> {
        let (tx, rx) = mpsc::channel();
        self.requests
            .as_ref()
            .ok_or(LlmError::WorkerGone)?
            .send(Request::Throughput {
                text: text.to_string(),
                pp,
                tg,
                reps,
                reply: tx,
            })
            .map_err(|_| LlmError::WorkerGone)?;
        rx.recv().map_err(|_| LlmError::WorkerGone)?
    }

    /// Tokenizes texts exactly as prompts are (`bos`: with the start token, as a prompt begins).
    pub fn tokenize(&self, texts: Vec<String>, bos: bool) -> Result<Vec<Vec<u32>>, LlmError> {
        let (tx, rx) = mpsc::channel();
        self.send(Request::Tokenize {
            texts,
            bos,
            reply: tx,
        })?;
        rx.recv().map_err(|_| LlmError::WorkerGone)
    }

    /// The next-token log-probabilities after `tokens` and `steps - 1` greedy tokens after them,
    /// with no grammar (the reference for comparing another implementation of the same model).
    /// Clears the prompt cache.
    pub fn score(&self, tokens: Vec<u32>, steps: usize) -> Result<Scored, LlmError> {
        let (tx, rx) = mpsc::channel();
        self.send(Request::Score {
            tokens,
            steps,
            reply: tx,
        })?;
        rx.recv().map_err(|_| LlmError::WorkerGone)?
    }

    fn send(&self, request: Request) -> Result<(), LlmError> {
        self.requests
            .as_ref()
            .ok_or(LlmError::WorkerGone)?
            .send(request)
            .map_err(|_| LlmError::WorkerGone)
    }

    /// Forgets the prompt cache, so the next prompt is evaluated from its first token.
    pub fn clear_cache(&self) {
        if let Some(r) = &self.requests {
            let _ = r.send(Request::Clear);
        }
    }

    /// Setting this flag stops the current generation within one token.
    pub fn cancel_flag(&self) -> Arc<AtomicBool> {
        self.cancel.clone()
    }

    /// How the last `warm_up`'s prefix is being made ready: loaded from a saved state or
    /// evaluated now. Waits for the worker's word (it comes before any evaluation); `None` when
    /// nothing was warmed, the word was read already, or the worker stopped.
    pub fn warmth(&mut self) -> Option<Warmth> {
        let rx = self.warmth.take()?;
        rx.recv_timeout(std::time::Duration::from_secs(30)).ok()
    }
}

impl std::fmt::Debug for LlamaRuntime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlamaRuntime")
            .field("model", &self.description)
            .field("mode", &self.mode)
            .finish()
    }
}

impl Drop for LlamaRuntime {
    fn drop(&mut self) {
        // Whatever the worker is evaluating (a prefix warming up, say) is no longer wanted.
        self.stop.store(true, Ordering::SeqCst);
        self.cancel.store(true, Ordering::SeqCst);
        self.requests.take();
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

impl LanguageModel for LlamaRuntime {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        let (tx, rx) = mpsc::channel();
        self.cancel.store(false, Ordering::SeqCst);
        self.requests
            .as_ref()
            .ok_or(LlmError::WorkerGone)?
            .send(Request::Generate {
                prompt: prompt.to_string(),
                grammar: Box::new(grammar.clone()),
                mode: self.mode,
                cancel_after: self.cancel_after.take(),
                events: tx,
            })
            .map_err(|_| LlmError::WorkerGone)?;
        for event in rx {
            match event {
                Event::Text(t) => on_text(&t),
                Event::Done(result) => return result,
            }
        }
        Err(LlmError::WorkerGone)
    }

    fn describe(&self) -> String {
        self.description.clone()
    }

    fn cancel_after(&mut self, generated_tokens: usize) {
        self.cancel_after = Some(generated_tokens);
    }

    fn warm_up(&mut self, prefix: &str) {
        if let Some(r) = &self.requests {
            let (tx, rx) = mpsc::channel();
            if r.send(Request::Warm {
                prefix: prefix.to_string(),
                report: tx,
            })
            .is_ok()
            {
                self.warmth = Some(rx);
            }
        }
    }
}

fn worker(
    path: PathBuf,
    opts: RuntimeOptions,
    ready: Sender<Result<(String, PromptFormat), LlmError>>,
    requests: Receiver<Request>,
    (cancel, stop): (Arc<AtomicBool>, Arc<AtomicBool>),
) {
    let load_err = |message: String| LlmError::Load {
        path: path.display().to_string(),
        message,
    };
    let backend = match backend() {
        Ok(b) => b,
        Err(e) => {
            let _ = ready.send(Err(LlmError::Backend(e)));
            return;
        }
    };
    let mut model = match LlamaModel::load_from_file(backend, &path, &LlamaModelParams::default()) {
        Ok(m) => m,
        Err(e) => {
            let _ = ready.send(Err(load_err(format!(
                "{e} (is it a model llama.cpp supports?)"
            ))));
            return;
        }
    };
    let mut adapter = match load_lora(&mut model, &opts.lora) {
        Ok(a) => a,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let threads = opts.threads.max(1);
    let ctx_params = LlamaContextParams::default()
        .with_n_ctx(NonZeroU32::new(opts.n_ctx))
        .with_n_batch(512)
        .with_n_threads(threads)
        .with_n_threads_batch(threads)
        .with_swa_full(true);
    let mut ctx = match model.new_context(backend, ctx_params) {
        Ok(c) => c,
        Err(e) => {
            let _ = ready.send(Err(load_err(e.to_string())));
            return;
        }
    };
    if let Some((a, scale)) = adapter.as_mut()
        && let Err(e) = ctx.lora_adapter_set(a, *scale)
    {
        let _ = ready.send(Err(LlmError::ModelFile(format!(
            "llama.cpp could not apply the LoRA adapter: {e}"
        ))));
        return;
    }
    // The text of every token, once: the grammar works on bytes.
    let pieces: Vec<Vec<u8>> = model.tokens(false).map(|(_, bytes)| bytes).collect();
    let chat_template = match opts.format {
        Some(PromptFormat::Chat) => match model.chat_template(None) {
            Ok(t) => Some(t),
            Err(e) => {
                let _ = ready.send(Err(LlmError::ModelFile(format!(
                    "{} has no chat template in its metadata ({e}); use --format raw",
                    path.display()
                ))));
                return;
            }
        },
        Some(PromptFormat::Raw) => None,
        None => model.chat_template(None).ok(),
    };
    let format = if chat_template.is_some() {
        PromptFormat::Chat
    } else {
        PromptFormat::Raw
    };
    let info = format!(
        "{} parameters, vocabulary {}",
        human(model.n_params()),
        pieces.len()
    );
    if ready.send(Ok((info, format))).is_err() {
        return;
    }

    // Everything the evaluated state of a prefix depends on besides its text: this build, the
    // CPU variant that computed it (another rounds differently), the model and adapter files,
    // the context's settings.
    let identity: Vec<String> = {
        let mut parts = vec![
            format!("inteliplan {}", env!("CARGO_PKG_VERSION")),
            std::env::current_exe()
                .map(|p| prefix::file_identity(&p))
                .unwrap_or_default(),
            super::cpu::load()
                .map(|l| prefix::file_identity(&l.path))
                .unwrap_or_default(),
            prefix::file_identity(&path),
            format!(
                "n_ctx {} n_batch 512 threads {threads} swa_full",
                opts.n_ctx
            ),
        ];
        parts.extend(
            opts.lora
                .iter()
                .map(|l| format!("lora {} scale {}", prefix::file_identity(&l.path), l.scale)),
        );
        parts
    };
    let mut state = DecodeState {
        cached: Vec::new(),
        preamble: Vec::new(),
        preamble_shared: 0,
        cut: 0,
        scene_cut: 0,
        reused: 0,
        batch: LlamaBatch::new(512, 1),
        order: Vec::new(),
        stop,
        store: None,
        scene_saved: true,
    };
    for request in requests {
        let (prompt, grammar, mode, cancel_after, events) = match request {
            Request::Generate {
                prompt,
                grammar,
                mode,
                cancel_after,
                events,
            } => (prompt, grammar, mode, cancel_after, events),
            Request::Throughput {
                text,
                pp,
                tg,
                reps,
                reply,
            } => {
                let result = throughput(&model, &mut ctx, &mut state, &text, pp, tg, reps);
                ctx.clear_kv_cache();
                state.cached.clear();
                let _ = reply.send(result);
                continue;
            }
            Request::Clear => {
                ctx.clear_kv_cache();
                state.cached.clear();
                continue;
            }
            Request::Tokenize { texts, bos, reply } => {
                let tokens = texts
                    .iter()
                    .map(|t| {
                        model
                            .vocab()
                            .tokenize(t.as_bytes(), bos, false)
                            .iter()
                            .map(|t| t.0 as u32)
                            .collect()
                    })
                    .collect();
                let _ = reply.send(tokens);
                continue;
            }
            Request::Score {
                tokens,
                steps,
                reply,
            } => {
                ctx.clear_kv_cache();
                state.cached.clear();
                let result = score(&mut ctx, &mut state, &tokens, steps, pieces.len());
                ctx.clear_kv_cache();
                state.cached.clear();
                let _ = reply.send(result);
                continue;
            }
            Request::Warm { prefix, report } => {
                warm(
                    &model,
                    &mut ctx,
                    &mut state,
                    chat_template.as_ref(),
                    &prefix,
                    &opts,
                    &identity,
                    &report,
                );
                continue;
            }
        };
        let text = in_template(&model, chat_template.as_ref(), prompt);
        let result = text.and_then(|text| {
            generate(
                &model,
                &mut ctx,
                &mut state,
                &pieces,
                &text,
                chat_template.is_some(),
                &grammar,
                mode,
                &opts,
                (&cancel, cancel_after),
                &events,
            )
        });
        let ok = result.is_ok();
        if !ok {
            // The cache may hold a half-decoded prompt: start clean next time.
            ctx.clear_kv_cache();
            state.cached.clear();
        }
        let _ = events.send(Event::Done(result));
        if ok {
            save_scene(&mut ctx, &mut state);
        }
    }
}

/// Makes the prefix every prompt starts with ready in the cache: the state a run before saved,
/// when there is one that passes its checks, else evaluated now (and saved). Says which on
/// `report` before any evaluation.
#[allow(clippy::too_many_arguments)]
fn warm(
    model: &LlamaModel,
    ctx: &mut llama_cpp_2::context::LlamaContext<'_>,
    state: &mut DecodeState,
    chat_template: Option<&llama_cpp_2::model::LlamaChatTemplate>,
    prefix: &str,
    opts: &RuntimeOptions,
    identity: &[String],
    report: &Sender<Warmth>,
) {
    // Under a chat template the prefix is wrapped like a prompt: the tokens up to the end of the
    // prefix are the same, and only those are reused. The probe is the prefix with a turn after
    // it.
    let probe = in_template(model, chat_template, format!("{prefix}x\ny"));
    let text = match in_template(model, chat_template, prefix.to_string()) {
        Ok(t) => t,
        Err(e) => {
            tracing::warn!("warming the prompt cache failed: {e}");
            return;
        }
    };
    let special = chat_template.is_some();
    let tokens = model.vocab().tokenize(text.as_bytes(), true, special);
    if let Ok(probe) = &probe {
        let longer = model.vocab().tokenize(probe.as_bytes(), true, special);
        // What every prompt starting with the prefix shares with it, less one token for a merge
        // with what follows; under a chat template the prefix's own wrapping ends sooner.
        state.preamble_shared = tokens
            .iter()
            .zip(&longer)
            .take_while(|(a, b)| a == b)
            .count()
            .saturating_sub(1);
    }
    state.preamble = tokens;
    let shared = state.preamble_shared;
    let ready = state.cut == shared
        && state.cached.len() >= shared
        && state.cached[..shared] == state.preamble[..shared];
    state.store = opts.prefix_cache.as_ref().map(|dir| {
        let mut parts = identity.to_vec();
        parts.push(text.clone());
        prefix::PrefixStore::new(dir, &parts)
    });
    let mut loaded = None;
    if !ready && let Some(store) = &state.store {
        ctx.clear_kv_cache();
        state.cached.clear();
        match store.load(ctx, &state.preamble, opts.n_ctx as usize) {
            Ok(saved) if saved.cut == shared => loaded = Some(saved),
            Ok(_) => {
                ctx.clear_kv_cache();
                tracing::debug!("the saved prefix state cuts elsewhere");
            }
            Err(e) => tracing::debug!("no saved prefix state used: {e}"),
        }
    }
    let _ = report.send(Warmth {
        tokens: loaded
            .as_ref()
            .map_or(state.preamble.len(), |l| l.tokens.len()),
        from_cache: ready || loaded.is_some(),
        with_scene: loaded.as_ref().is_some_and(|l| l.scene_cut > l.cut),
    });
    if let Some(saved) = loaded {
        tracing::debug!(tokens = saved.tokens.len(), "prompt cache loaded");
        state.cached = saved.tokens;
        state.cut = saved.cut;
        state.scene_cut = saved.scene_cut;
        // The loaded scene may not be this run's: its first one is saved again when it differs.
        state.scene_saved = false;
        return;
    }
    if let Err(e) = prefill(model, ctx, state, &text, special, opts, false) {
        tracing::warn!("warming the prompt cache failed: {e}");
        ctx.clear_kv_cache();
        state.cached.clear();
        return;
    }
    tracing::debug!(tokens = state.cached.len(), "prompt cache warmed");
    state.scene_saved = ready;
    if !ready && let Some(store) = &state.store {
        match store.save(ctx, &state.cached, state.cut, state.scene_cut) {
            Ok(bytes) => tracing::debug!(bytes, "prompt cache saved"),
            Err(e) => tracing::warn!("saving the prompt cache failed: {e}"),
        }
    }
}

/// After the first answer of a run whose scene was evaluated (not reused), saves the
/// instructions with that scene, so that a chat started again in the same home reuses both. The
/// answer's own tokens are dropped first: no later prompt reuses them.
fn save_scene(ctx: &mut llama_cpp_2::context::LlamaContext<'_>, state: &mut DecodeState) {
    // Only the first answer's scene: the one a chat started again in the same home begins with.
    if std::mem::replace(&mut state.scene_saved, true)
        || state.scene_cut <= state.cut
        || state.reused >= state.scene_cut
    {
        return;
    }
    let Some(store) = state.store.clone() else {
        return;
    };
    let at = state.scene_cut;
    match ctx.clear_kv_cache_seq(Some(0), Some(at as u32), None) {
        Ok(true) => state.cached.truncate(at),
        _ => return,
    }
    match store.save(ctx, &state.cached, state.cut, at) {
        Ok(bytes) => tracing::debug!(bytes, "prompt cache with the scene saved"),
        Err(e) => tracing::warn!("saving the prompt cache failed: {e}"),
    }
}

/// The text the model is given for a prompt: as it is (raw), or under the model's chat template
/// as one user message, its last line ("<robot>:") opening the assistant's turn.
fn in_template(
    model: &LlamaModel,
    template: Option<&llama_cpp_2::model::LlamaChatTemplate>,
    prompt: String,
) -> Result<String, LlmError> {
    let Some(t) = template else {
        return Ok(prompt);
    };
    let (body, open) = match prompt.rsplit_once('\n') {
        Some((b, o)) => (b.to_string(), o.to_string()),
        None => (prompt.clone(), String::new()),
    };
    let message =
        LlamaChatMessage::new("user".into(), body).map_err(|e| LlmError::Decode(e.to_string()))?;
    let templated = model
        .apply_chat_template(t, &[message], true)
        .map_err(|e| LlmError::Decode(e.to_string()))?;
    Ok(format!("{templated}{open}"))
}

/// Checks and loads the `--lora` adapters (several are combined into one first).
fn load_lora(
    model: &mut LlamaModel,
    specs: &[LoraSpec],
) -> Result<Option<(llama_cpp_2::model::LlamaLoraAdapter, f32)>, LlmError> {
    if specs.is_empty() {
        return Ok(None);
    }
    let arch = model
        .meta_val_str("general.architecture")
        .map_err(|e| LlmError::ModelFile(format!("the model has no general.architecture: {e}")))?;
    let Some(prepared) = lora::prepare(specs, &arch)? else {
        return Ok(None);
    };
    let names: Vec<String> = specs.iter().map(|s| s.path.display().to_string()).collect();
    let adapter = model.lora_adapter_init(&prepared.path).map_err(|e| {
        LlmError::ModelFile(format!(
            "llama.cpp could not load the LoRA adapter {}: {e} (made for a different base model?)",
            names.join(" + ")
        ))
    })?;
    Ok(Some((adapter, prepared.scale)))
}

/// The llama.cpp backend, initialised once per process and shared by every runtime (llama.cpp
/// refuses a second initialisation), after the CPU variant for this machine is loaded.
fn backend() -> Result<&'static LlamaBackend, String> {
    static BACKEND: std::sync::OnceLock<Result<LlamaBackend, String>> = std::sync::OnceLock::new();
    BACKEND
        .get_or_init(|| {
            super::cpu::load()?;
            LlamaBackend::init().map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(Clone::clone)
}

struct DecodeState {
    /// Tokens whose state is in the KV cache, in order.
    cached: Vec<LlamaToken>,
    /// The tokens of the preamble every prompt starts with (`warm_up`); empty until told.
    preamble: Vec<LlamaToken>,
    /// How many of them any prompt starting with the preamble shares (the most reused).
    preamble_shared: usize,
    /// `cached[..cut]` was evaluated on its own from position 0: the reusable part.
    cut: usize,
    /// `cached[cut..scene_cut]` is the scene, evaluated on its own after the preamble.
    scene_cut: usize,
    /// How many tokens of the last prompt were reused from the cache.
    reused: usize,
    batch: LlamaBatch<'static>,
    /// Scratch for candidate ordering.
    order: Vec<u32>,
    /// Set when the runtime is dropped: evaluation stops at the next batch.
    stop: Arc<AtomicBool>,
    /// Where this prefix's evaluated state is kept between runs, when it is.
    store: Option<prefix::PrefixStore>,
    /// Whether this run's first scene is saved already (or needs no saving).
    scene_saved: bool,
}

/// How many of the best-scored tokens to try before scanning the whole vocabulary.
const TOP_K: usize = 48;

#[allow(clippy::too_many_arguments)]
fn generate(
    model: &LlamaModel,
    ctx: &mut llama_cpp_2::context::LlamaContext<'_>,
    state: &mut DecodeState,
    pieces: &[Vec<u8>],
    prompt: &str,
    parse_special: bool,
    grammar: &AnswerGrammar,
    mode: Mode,
    opts: &RuntimeOptions,
    (cancel, cancel_after): (&AtomicBool, Option<usize>),
    events: &Sender<Event>,
) -> Result<Generation, LlmError> {
    let decode_err = |e: &dyn std::fmt::Display| LlmError::Decode(e.to_string());
    let started = Instant::now();
    let (prompt_tokens, common, mut last_index) =
        prefill(model, ctx, state, prompt, parse_special, opts, true)?;
    let prefill_secs = started.elapsed().as_secs_f64();
    let batch = &mut state.batch;

    let decode_started = Instant::now();
    let force = match mode {
        Mode::Constrained { force } => force,
        Mode::Free { tokens } => {
            let mut text = String::new();
            for i in 0..tokens {
                let logits = ctx.get_logits_ith(last_index);
                let best = (0..logits.len().min(pieces.len()))
                    .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
                    .unwrap_or(0);
                emit(&pieces[best], &mut text, events);
                if i + 1 == tokens {
                    break;
                }
                let t = LlamaToken::new(best as i32);
                batch.clear();
                batch
                    .add(t, state.cached.len() as i32, &[0], true)
                    .map_err(|e| decode_err(&e))?;
                ctx.decode(batch).map_err(|e| decode_err(&e))?;
                state.cached.push(t);
                last_index = 0;
            }
            return Ok(Generation {
                text,
                generated_tokens: tokens,
                forced_tokens: 0,
                prompt_tokens,
                reused_tokens: common,
                prefill_secs,
                decode_secs: decode_started.elapsed().as_secs_f64(),
                cancelled: false,
            });
        }
    };
    let mut gstate = grammar.start();
    let mut text = String::new();
    let mut generated = 0;
    let mut forced_tokens = 0;
    let mut cancelled = false;
    // Tokens appended to the answer but not evaluated yet.
    let mut to_decode: Vec<LlamaToken> = Vec::new();
    loop {
        // Text the grammar leaves no choice about is appended without sampling ...
        let (forced, after) = forced_continuation(model, pieces, grammar, gstate, force);
        for &t in &forced {
            emit(&pieces[t.0 as usize], &mut text, events);
        }
        generated += forced.len();
        forced_tokens += forced.len();
        gstate = after;
        to_decode.extend(forced);
        if grammar.is_complete(gstate) {
            break;
        }
        // ... and evaluated in one batch with the sampled token before it.
        if !to_decode.is_empty() {
            batch.clear();
            for (k, &t) in to_decode.iter().enumerate() {
                let last = k + 1 == to_decode.len();
                batch
                    .add(t, (state.cached.len() + k) as i32, &[0], last)
                    .map_err(|e| decode_err(&e))?;
            }
            ctx.decode(batch).map_err(|e| decode_err(&e))?;
            state.cached.append(&mut to_decode);
            last_index = batch.n_tokens() - 1;
        }
        if cancel.load(Ordering::SeqCst) || cancel_after.is_some_and(|n| generated >= n) {
            cancelled = true;
            break;
        }
        if generated >= opts.max_tokens {
            return Err(LlmError::TooLong(opts.max_tokens));
        }
        let logits = ctx.get_logits_ith(last_index);
        let (token, next) = pick(logits, pieces, grammar, gstate, &mut state.order)
            .ok_or_else(|| LlmError::DeadEnd(text.clone()))?;
        emit(&pieces[token as usize], &mut text, events);
        generated += 1;
        gstate = next;
        if grammar.is_complete(gstate) {
            break;
        }
        to_decode.push(LlamaToken::new(token as i32));
    }
    Ok(Generation {
        text,
        generated_tokens: generated,
        forced_tokens,
        prompt_tokens,
        reused_tokens: common,
        prefill_secs,
        decode_secs: decode_started.elapsed().as_secs_f64(),
        cancelled,
    })
}

/// `LlamaRuntime::score`, on a cleared cache.
fn score(
    ctx: &mut llama_cpp_2::context::LlamaContext<'_>,
    state: &mut DecodeState,
    tokens: &[u32],
    steps: usize,
    n_vocab: usize,
) -> Result<Scored, LlmError> {
    let decode_err = |e: &dyn std::fmt::Display| LlmError::Decode(e.to_string());
    if tokens.is_empty() || tokens.len() + steps > ctx.n_ctx() as usize {
        return Err(LlmError::Decode(format!(
            "cannot score {} tokens and {steps} steps in a context of {}",
            tokens.len(),
            ctx.n_ctx()
        )));
    }
    let mut batch = LlamaBatch::new(tokens.len().max(1), 1);
    for (i, &t) in tokens.iter().enumerate() {
        batch
            .add(
                LlamaToken::new(t as i32),
                i as i32,
                &[0],
                i + 1 == tokens.len(),
            )
            .map_err(|e| decode_err(&e))?;
    }
    ctx.decode(&mut batch).map_err(|e| decode_err(&e))?;
    let mut last = batch.n_tokens() - 1;
    let mut out = Scored {
        logprobs: Vec::new(),
        greedy: Vec::new(),
    };
    for step in 0..steps {
        let logits = &ctx.get_logits_ith(last)[..n_vocab];
        let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let sum: f64 = logits.iter().map(|&l| ((l - max) as f64).exp()).sum();
        let lse = max + sum.ln() as f32;
        out.logprobs.push(logits.iter().map(|&l| l - lse).collect());
        let best = (0..n_vocab)
            .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
            .unwrap_or(0) as u32;
        out.greedy.push(best);
        if step + 1 == steps {
            break;
        }
        state.batch.clear();
        state
            .batch
            .add(
                LlamaToken::new(best as i32),
                (tokens.len() + step) as i32,
                &[0],
                true,
            )
            .map_err(|e| decode_err(&e))?;
        ctx.decode(&mut state.batch).map_err(|e| decode_err(&e))?;
        last = 0;
    }
    Ok(out)
}

fn throughput(
    model: &LlamaModel,
    ctx: &mut llama_cpp_2::context::LlamaContext<'_>,
    state: &mut DecodeState,
    text: &str,
    pp: usize,
    tg: usize,
    reps: usize,
) -> Result<Throughput, LlmError> {
    let decode_err = |e: &dyn std::fmt::Display| LlmError::Decode(e.to_string());
    let base = model.vocab().tokenize(text.as_bytes(), false, false);
    if base.is_empty() {
        return Err(LlmError::Decode("no tokens to measure with".into()));
    }
    let tokens: Vec<LlamaToken> = base.iter().copied().cycle().take(pp.max(tg)).collect();
    let mut pp_batch = LlamaBatch::new(pp.max(1), 1);
    let (mut pp_secs, mut tg_secs) = (Vec::new(), Vec::new());
    for rep in 0..=reps {
        // Prompt processing: one batch from an empty cache.
        ctx.clear_kv_cache();
        pp_batch.clear();
        for (i, &t) in tokens[..pp].iter().enumerate() {
            pp_batch
                .add(t, i as i32, &[0], i + 1 == pp)
                .map_err(|e| decode_err(&e))?;
        }
        let started = Instant::now();
        ctx.decode(&mut pp_batch).map_err(|e| decode_err(&e))?;
        let pp_time = started.elapsed().as_secs_f64();
        // Generation: one token at a time from an empty cache.
        ctx.clear_kv_cache();
        let started = Instant::now();
        for (i, &t) in tokens[..tg].iter().enumerate() {
            state.batch.clear();
            state
                .batch
                .add(t, i as i32, &[0], true)
                .map_err(|e| decode_err(&e))?;
            ctx.decode(&mut state.batch).map_err(|e| decode_err(&e))?;
        }
        let tg_time = started.elapsed().as_secs_f64();
        if rep > 0 {
            pp_secs.push(pp_time);
            tg_secs.push(tg_time);
        }
    }
    Ok(Throughput {
        pp_tokens: pp,
        tg_tokens: tg,
        pp_secs,
        tg_secs,
    })
}

/// Appends a token's text to the answer and streams it to the caller.
fn emit(piece: &[u8], text: &mut String, events: &Sender<Event>) {
    let piece = String::from_utf8_lossy(piece).into_owned();
    text.push_str(&piece);
    let _ = events.send(Event::Text(piece));
}

/// The tokens of the text the grammar allows exactly one way to continue from `state`, and the
/// state after them; empty when forcing is off or the text does not tokenize back to itself.
fn forced_continuation(
    model: &LlamaModel,
    pieces: &[Vec<u8>],
    grammar: &AnswerGrammar,
    state: AnswerState,
    enabled: bool,
) -> (Vec<LlamaToken>, AnswerState) {
    if !enabled {
        return (Vec::new(), state);
    }
    let (mut bytes, end) = grammar.forced(state);
    // Stop at the end of the last whole word: a forced piece that ends in a space or in the middle
    // of a word would split tokens the model writes whole (" go", " table"), and steer it.
    let separator = |b: u8| matches!(b, b' ' | b',' | b'.' | b';' | b'?');
    let word_ends_here = |i: usize, bytes: &[u8]| match bytes.get(i) {
        Some(&next) => separator(next),
        // The end of the whole forced text: a word ends there if no letter may follow.
        None => (b'a'..=b'z')
            .chain(b'0'..=b'9')
            .chain([b'-'])
            .all(|c| grammar.advance(end, &[c]).is_none()),
    };
    let cut = (1..=bytes.len())
        .rev()
        .find(|&i| bytes[i - 1] != b' ' && word_ends_here(i, &bytes))
        .unwrap_or(0);
    bytes.truncate(cut);
    let Some(after) = grammar.advance(state, &bytes) else {
        return (Vec::new(), state);
    };
    if bytes.is_empty() {
        return (Vec::new(), state);
    }
    let tokens = model.vocab().tokenize(&bytes, false, false);
    let round_trip: Vec<u8> = tokens
        .iter()
        .flat_map(|t| pieces[t.0 as usize].iter().copied())
        .collect();
    if round_trip != bytes {
        return (Vec::new(), state);
    }
    (tokens, after)
}

/// Brings the KV cache to hold `text`'s tokens. The state reused from earlier requests is at
/// most the preamble's (the fixed instructions and examples every prompt starts with), and the
/// preamble is always evaluated on its own, from position 0, in the same batches: the state after
/// it is then the same bits whatever was asked before, and so is everything evaluated after it
/// (batch sizes change llama.cpp's arithmetic, so reusing more — the previous answer, decoded a
/// token at a time — would let an answer depend on the turns before it). With `logits`, the
/// last token is always evaluated (its logits are needed).
/// Returns (prompt tokens, reused tokens, batch index of the last token's logits).
fn prefill(
    model: &LlamaModel,
    ctx: &mut llama_cpp_2::context::LlamaContext<'_>,
    state: &mut DecodeState,
    text: &str,
    parse_special: bool,
    opts: &RuntimeOptions,
    logits: bool,
) -> Result<(usize, usize, i32), LlmError> {
    let decode_err = |e: &dyn std::fmt::Display| LlmError::Decode(e.to_string());
    let tokens = model.vocab().tokenize(text.as_bytes(), true, parse_special);
    if tokens.len() + opts.max_tokens > opts.n_ctx as usize {
        return Err(LlmError::PromptTooLong {
            tokens: tokens.len(),
            n_ctx: opts.n_ctx,
        });
    }
    // The cut between the preamble and the turn, the same for every prompt that starts with the
    // preamble (whatever the turn's first bytes merge with).
    let shared = state
        .preamble
        .iter()
        .zip(&tokens)
        .take_while(|(a, b)| a == b)
        .count();
    let mut cut = shared.min(state.preamble_shared);
    if logits {
        cut = cut.min(tokens.len().saturating_sub(1));
    }
    // The scene (vision and feasibility, before the live turn's `<history>` line) is the second
    // segment: it changes only when the world does, so it is reused whenever the previous prompt
    // had the same one, and always evaluated in its own batches after the preamble.
    let scene_cut = match text.rfind("\n<history> ") {
        Some(at) => {
            let head = model
                .vocab()
                .tokenize(&text.as_bytes()[..=at], true, parse_special);
            let shared = head.iter().zip(&tokens).take_while(|(a, b)| a == b).count();
            let mut c = shared.max(cut);
            if logits {
                c = c.min(tokens.len().saturating_sub(1));
            }
            c
        }
        _ => cut,
    };
    let same = |n: usize| state.cached.len() >= n && state.cached[..n] == tokens[..n];
    let mut common = if state.cut == cut && state.scene_cut == scene_cut && same(scene_cut) {
        scene_cut
    } else if state.cut == cut && same(cut) {
        cut
    } else {
        0
    };
    if common < state.cached.len() {
        let removed = ctx
            .clear_kv_cache_seq(Some(0), Some(common as u32), None)
            .map_err(|e| decode_err(&e))?;
        if !removed {
            ctx.clear_kv_cache();
            common = 0;
        }
        state.cached.truncate(common);
    }
    let mut last_index = 0;
    let scene_from = scene_cut.max(common);
    for (from, to) in [
        (common, cut.max(common)),
        (cut.max(common), scene_from),
        (scene_from, tokens.len()),
    ] {
        for chunk_start in (from..to).step_by(512) {
            if state.stop.load(Ordering::SeqCst) {
                return Err(LlmError::WorkerGone);
            }
            let chunk = &tokens[chunk_start..(chunk_start + 512).min(to)];
            let batch = &mut state.batch;
            batch.clear();
            for (k, &t) in chunk.iter().enumerate() {
                let pos = chunk_start + k;
                let is_last = logits && pos + 1 == tokens.len();
                batch
                    .add(t, pos as i32, &[0], is_last)
                    .map_err(|e| decode_err(&e))?;
                if is_last {
                    last_index = k as i32;
                }
            }
            ctx.decode(batch).map_err(|e| decode_err(&e))?;
            state.cached.extend_from_slice(chunk);
        }
    }
    state.cut = cut;
    state.scene_cut = scene_cut;
    state.reused = common;
    Ok((tokens.len(), common, last_index))
}

/// The highest-scoring token whose text keeps the answer in the grammar.
fn pick(
    logits: &[f32],
    pieces: &[Vec<u8>],
    grammar: &AnswerGrammar,
    state: AnswerState,
    order: &mut Vec<u32>,
) -> Option<(u32, AnswerState)> {
    let n = logits.len().min(pieces.len());
    let allowed = |t: u32| {
        let p = &pieces[t as usize];
        if p.is_empty() {
            None
        } else {
            grammar.advance(state, p)
        }
    };
    order.clear();
    order.extend(0..n as u32);
    let k = TOP_K.min(n);
    if k == 0 {
        return None;
    }
    let by_logit = |a: &u32, b: &u32| logits[*b as usize].total_cmp(&logits[*a as usize]);
    order.select_nth_unstable_by(k - 1, by_logit);
    order[..k].sort_by(by_logit);
    if grammar.kind(state) == Some(Kind::Either) {
        // Goals or a final answer: decided by where the probability lies, not the single best
        // token (see `Kind::likeliest`).
        let fits: Vec<(u32, AnswerState, Kind)> = order[..k]
            .iter()
            .filter_map(|&t| allowed(t).map(|next| (t, next, grammar.kind(next))))
            .map(|(t, next, kind)| (t, next, kind.unwrap_or(Kind::Final)))
            .collect();
        let scored: Vec<(f32, Kind)> = fits
            .iter()
            .map(|&(t, _, kind)| (logits[t as usize], kind))
            .collect();
        let wanted = Kind::likeliest(&scored);
        if let Some(&(t, next, _)) = fits
            .iter()
            .find(|&&(_, _, kind)| wanted == Kind::Either || kind == wanted || kind == Kind::Either)
        {
            return Some((t, next));
        }
    }
    for &t in &order[..k] {
        if let Some(next) = allowed(t) {
            return Some((t, next));
        }
    }
    // Rare: none of the best few fit. Scan everything.
    let mut best: Option<(u32, AnswerState)> = None;
    for &t in &order[k..] {
        if let Some(next) = allowed(t)
            && best.is_none_or(|(b, _)| logits[t as usize] > logits[b as usize])
        {
            best = Some((t, next));
        }
    }
    best
}

fn human(n: u64) -> String {
    if n >= 1_000_000_000 {
        format!("{:.1}B", n as f64 / 1e9)
    } else {
        format!("{}M", n / 1_000_000)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_files_that_are_not_models() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.gguf");
        assert!(
            check_model_file(&missing, None)
                .unwrap_err()
                .to_string()
                .contains("cannot open model file")
        );
        let text = dir.path().join("notes.gguf");
        std::fs::write(&text, "hello world").unwrap();
        assert!(
            check_model_file(&text, None)
                .unwrap_err()
                .to_string()
                .contains("is not a GGUF model file")
        );
        let short = dir.path().join("short.gguf");
        std::fs::write(&short, b"GGUF\x03\x00\x00\x00").unwrap();
        assert!(check_model_file(&short, None).is_ok());
        let entry = ModelEntry {
            name: "x".into(),
            file: "short.gguf".into(),
            size_bytes: 1000,
            sha256: String::new(),
            prompt_format: PromptFormat::Raw,
            licence: String::new(),
            pypi_chunks: vec!["x".into()],
            pypi_chunk_sha256: Vec::new(),
        };
        let e = check_model_file(&short, Some(&entry))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("is 8 bytes but models/manifest.toml says 1000") && e.contains("make model"),
            "{e}"
        );
    }
}
