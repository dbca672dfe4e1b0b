//! `inteliplan finetune`: LoRA training of the embedded Gemma 3 on `dataset generate`'s records,
//! on the CPU, in Rust (candle for tensors and autograd), exported as a llama.cpp LoRA adapter.
//!
//! Each record's turn (`<history> … <robot>:`) is put under the prompt set the adapter is for
//! (`prompts/finetuned.toml` by default: no few-shot block), tokenized by llama.cpp exactly as the
//! runtime tokenizes prompts, and the loss is the cross-entropy of the completion's tokens only;
//! logits are computed only at those positions. Deterministic for a seed and a thread count.
//! Progress goes to stderr through the caller's `Progress`; nothing here prints.

mod curve;
pub mod model;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use candle_core::{Device, Tensor, Var};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::adapters::llm::gguf::{self, Gguf, Value};
use crate::adapters::llm::{LlamaRuntime, RuntimeOptions};
use crate::domain::prompt::PromptBook;
use crate::front::dataset::RawRecord;
use model::err;
pub use model::{Base, Lora, Target};

/// Everything that shapes the result: written into the log, the checkpoint and the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub rank: usize,
    pub alpha: f32,
    pub targets: Vec<String>,
    pub epochs: usize,
    pub lr: f64,
    /// Examples per optimiser step (gradients accumulated).
    pub batch: usize,
    pub seed: u64,
    pub threads: usize,
    /// Train on at most this many examples (0: all), chosen by the seed.
    pub max_examples: usize,
    /// Validation examples from the test split, chosen by the seed (0: none).
    pub val_examples: usize,
    /// The prompt set (a file in prompts/) the turns are put under.
    pub prompts: String,
    /// `full`: softmax over the whole vocabulary; `answers`: over the tokens of the training
    /// completions only.
    pub vocab: String,
    /// Gradients through candle's autograd instead of the hand-written backward pass (the same
    /// numbers, about half the speed): for comparison.
    #[serde(default)]
    pub autograd: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            rank: 8,
            alpha: 16.0,
            targets: ["q", "k", "v", "o", "gate", "up", "down"]
                .map(String::from)
                .to_vec(),
            epochs: 2,
            lr: 1e-3,
            batch: 8,
            seed: 0,
            threads: 2,
            max_examples: 0,
            val_examples: 64,
            prompts: "finetuned.toml".into(),
            vocab: "full".into(),
            autograd: false,
        }
    }
}

impl Settings {
    pub fn target_list(&self) -> anyhow::Result<Vec<Target>> {
        Target::parse_list(&self.targets.join(",")).map_err(anyhow::Error::msg)
    }

    pub fn check(&self) -> anyhow::Result<()> {
        if self.rank == 0 || self.rank > 256 {
            anyhow::bail!("--rank must be between 1 and 256, not {}", self.rank);
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0) {
            anyhow::bail!("--alpha must be a positive number, not {}", self.alpha);
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 1.0) {
            anyhow::bail!("--lr must be in (0, 1), not {}", self.lr);
        }
        if self.batch == 0 || self.epochs == 0 || self.threads == 0 {
            anyhow::bail!("--batch, --epochs and --threads must be at least 1");
        }
        if !matches!(self.vocab.as_str(), "full" | "answers") {
            anyhow::bail!("--vocab is full or answers, not \"{}\"", self.vocab);
        }
        self.target_list()?;
        Ok(())
    }
}

/// One tokenized example: the prompt's tokens then the completion's.
#[derive(Debug, Clone)]
pub struct Example {
    pub tokens: Vec<u32>,
    pub prompt_len: usize,
}

impl Example {
    fn completion(&self) -> &[u32] {
        &self.tokens[self.prompt_len..]
    }
    /// The tokens run through the model and the positions whose logits predict the completion.
    fn positions(&self) -> (&[u32], Vec<usize>) {
        let n = self.tokens.len();
        (
            &self.tokens[..n - 1],
            (self.prompt_len - 1..n - 1).collect(),
        )
    }
}

/// The turn of a recorded prompt (from its last `<history> ` on), under another prompt set.
pub fn reprompt(record_prompt: &str, book: &PromptBook) -> anyhow::Result<String> {
    book.rebase(record_prompt)
        .ok_or_else(|| anyhow::anyhow!("the prompt has no <history> line"))
}

/// Reads `DIR/raw/{split}.jsonl`.
pub fn read_records(data: &Path, split: &str) -> anyhow::Result<Vec<RawRecord>> {
    let path = data.join("raw").join(format!("{split}.jsonl"));
    let text = std::fs::read_to_string(&path).map_err(|e| {
        anyhow::anyhow!(
            "cannot read {} ({e}); make the data with `inteliplan dataset generate --out {}`",
            path.display(),
            data.display()
        )
    })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                anyhow::anyhow!("{}:{}: not a dataset record: {e}", path.display(), i + 1)
            })
        })
        .collect()
}

/// The model loaded for its tokenizer only (one thread, a short context).
pub fn tokenizer(model: &Path) -> anyhow::Result<LlamaRuntime> {
    Ok(LlamaRuntime::start(
        model,
        RuntimeOptions {
            threads: 1,
            n_ctx: 512,
            ..RuntimeOptions::default()
        },
    )?)
}

/// Tokenizes records under `book` with the model's own tokenizer.
pub fn tokenize(
    runtime: &LlamaRuntime,
    records: &[RawRecord],
    book: &PromptBook,
) -> anyhow::Result<Vec<Example>> {
    let prompts = records
        .iter()
        .map(|r| reprompt(&r.prompt, book))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let completions = records.iter().map(|r| r.completion.clone()).collect();
    let p = runtime.tokenize(prompts, true)?;
    let c = runtime.tokenize(completions, false)?;
    Ok(p.into_iter()
        .zip(c)
        .filter(|(p, c)| !p.is_empty() && !c.is_empty())
        .map(|(mut p, c)| {
            let prompt_len = p.len();
            p.extend(c);
            Example {
                tokens: p,
                prompt_len,
            }
        })
        .collect())
}

/// One point of the training log.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepLog {
    pub step: usize,
    pub epoch: usize,
    /// Mean cross-entropy per completion token of the step's batch.
    pub loss: f64,
    pub lr: f64,
    pub tokens: usize,
    pub secs: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpochLog {
    pub epoch: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    pub secs: f64,
}

/// What a run did; written as `ADAPTER.log.json` and kept in checkpoints.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct TrainLog {
    pub settings: Option<Settings>,
    pub base_model: String,
    pub data: String,
    pub train_examples: usize,
    pub val_examples: usize,
    pub trainable_parameters: usize,
    pub initial_val_loss: Option<f64>,
    pub steps: Vec<StepLog>,
    pub epochs: Vec<EpochLog>,
    /// Training tokens (prompt and completion) per second over the whole run.
    pub tokens_per_sec: f64,
    pub examples_per_sec: f64,
    pub interrupted: bool,
    /// The adapter the run started from (`--init`): its path and sha256.
    #[serde(default)]
    pub init: Option<String>,
}

/// Where training stands: enough to continue exactly (`--resume`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
struct Cursor {
    epoch: usize,
    /// Batches of `epoch` already done.
    batch: usize,
    step: usize,
    epoch_loss_sum: f64,
    epoch_tokens: usize,
    train_secs: f64,
    trained_tokens: usize,
    trained_examples: usize,
}

/// What the front end sees while training runs.
pub trait Progress {
    fn start(&mut self, total_steps: usize, done_steps: usize);
    fn step(&mut self, log: &StepLog, tokens_per_sec: f64, eta_secs: f64);
    fn message(&mut self, text: &str);
}

pub struct FinetuneArgs<'a> {
    pub model: &'a Path,
    pub data: &'a Path,
    pub out: &'a Path,
    pub prompts_dir: &'a Path,
    pub settings: Settings,
    pub resume: Option<&'a Path>,
    /// Start from this adapter's (or checkpoint's) LoRA weights instead of fresh ones; the
    /// optimiser and the schedule start anew.
    pub init: Option<&'a Path>,
    /// Set by Ctrl-C: the run saves a checkpoint after the current example and stops.
    pub stop: Arc<AtomicBool>,
}

/// The files a run leaves beside the adapter.
pub fn checkpoint_path(out: &Path) -> PathBuf {
    sibling(out, "checkpoint.gguf")
}
pub fn log_path(out: &Path) -> PathBuf {
    sibling(out, "log.json")
}
pub fn curve_path(out: &Path) -> PathBuf {
    sibling(out, "loss.svg")
}
fn sibling(out: &Path, ext: &str) -> PathBuf {
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| "adapter".into());
    out.with_file_name(format!("{stem}.{ext}"))
}

/// AdamW (decoupled weight decay 0), its moments per trained tensor.
struct Adam {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

impl Adam {
    fn new(vars: &[&Var]) -> anyhow::Result<Adam> {
        let zeros = |v: &&Var| v.zeros_like().map_err(err);
        Ok(Adam {
            m: vars.iter().map(zeros).collect::<anyhow::Result<_>>()?,
            v: vars.iter().map(zeros).collect::<anyhow::Result<_>>()?,
            t: 0,
        })
    }

    fn step(&mut self, vars: &[&Var], grads: &[Tensor], lr: f64) -> anyhow::Result<()> {
        let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
        self.t += 1;
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (i, (var, g)) in vars.iter().zip(grads).enumerate() {
            let m =
                ((&self.m[i] * b1).map_err(err)? + (g * (1.0 - b1)).map_err(err)?).map_err(err)?;
            let v = ((&self.v[i] * b2).map_err(err)?
                + (g.sqr().map_err(err)? * (1.0 - b2)).map_err(err)?)
            .map_err(err)?;
            let update = ((&m / c1).map_err(err)?
                / ((&v / c2).map_err(err)?.sqrt().map_err(err)? + eps).map_err(err)?)
            .map_err(err)?;
            let next = (var.as_tensor() - (update * lr).map_err(err)?).map_err(err)?;
            var.set(&next).map_err(err)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }
}

/// Linear warm-up over the first 5 % of steps, then cosine decay to a tenth of `lr`.
fn lr_at(step: usize, total: usize, lr: f64) -> f64 {
    let warm = (total / 20).max(1);
    if step < warm {
        return lr * (step + 1) as f64 / warm as f64;
    }
    let p = (step - warm) as f64 / (total - warm).max(1) as f64;
    lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * p.min(1.0)).cos()))
}

/// Packs of at most `PACK_TOKENS` tokens (a longer example gets a pack of its own).
const PACK_TOKENS: usize = 512;

/// The examples, in order, packed into runs of the model (`model::Pack`); each example's logits
/// are taken at the positions that predict its completion.
fn packs(examples: &[&Example]) -> Vec<(model::Pack, Vec<u32>)> {
    let mut out: Vec<(model::Pack, Vec<u32>)> = Vec::new();
    for ex in examples {
        let (input, at) = ex.positions();
        let fits = out
            .last()
            .is_some_and(|(p, _)| p.len() + input.len() <= PACK_TOKENS);
        if !fits {
            out.push((model::Pack::default(), Vec::new()));
        }
        let (pack, targets) = out.last_mut().expect("a pack was just pushed");
        pack.push(input, &at);
        targets.extend_from_slice(ex.completion());
    }
    out
}

/// Mean loss per completion token over `examples` (no training).
pub fn mean_loss(
    base: &Base,
    lora: Option<&Lora>,
    examples: &[Example],
    vocab: Option<&(Tensor, Vec<u32>)>,
) -> anyhow::Result<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    let refs: Vec<&Example> = examples.iter().collect();
    for pack in packs(&refs) {
        let (logits, targets) = run_pack(base, lora, &pack, vocab)?;
        let loss = model::cross_entropy(&logits.detach(), &targets)?;
        sum += loss.to_scalar::<f32>().map_err(err)? as f64;
        n += targets.len();
    }
    Ok(sum / n.max(1) as f64)
}

/// Logits at a pack's completion positions and the targets (as indices into the logits' columns).
fn run_pack(
    base: &Base,
    lora: Option<&Lora>,
    (pack, completion): &(model::Pack, Vec<u32>),
    vocab: Option<&(Tensor, Vec<u32>)>,
) -> anyhow::Result<(Tensor, Vec<u32>)> {
    let logits = base.forward_pack(lora, pack, vocab.map(|v| &v.0))?;
    Ok((logits, targets_of(completion, vocab)?))
}

/// `Base::train_pack` through candle's autograd.
fn autograd_pack(
    base: &Base,
    lora: &Lora,
    pack: &(model::Pack, Vec<u32>),
    vocab: Option<&(Tensor, Vec<u32>)>,
    scale: f64,
) -> anyhow::Result<(f64, Vec<Tensor>)> {
    let (logits, tg) = run_pack(base, Some(lora), pack, vocab)?;
    let loss = model::cross_entropy(&logits, &tg)?;
    let sum = loss.to_scalar::<f32>().map_err(err)? as f64;
    let grads = (loss * scale).and_then(|l| l.backward()).map_err(err)?;
    let out = lora
        .vars()
        .iter()
        .map(|v| {
            grads
                .get(v.as_tensor())
                .cloned()
                .map_or_else(|| v.zeros_like().map_err(err), Ok)
        })
        .collect::<anyhow::Result<_>>()?;
    Ok((sum, out))
}

/// Completion tokens as indices into the logits' columns (the restricted vocabulary's, if any).
fn targets_of(completion: &[u32], vocab: Option<&(Tensor, Vec<u32>)>) -> anyhow::Result<Vec<u32>> {
    match vocab {
        None => Ok(completion.to_vec()),
        Some((_, ids)) => completion
            .iter()
            .map(|t| ids.binary_search(t).map(|i| i as u32))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|_| anyhow::anyhow!("a completion token is outside the answer vocabulary")),
    }
}

/// Trains, checkpointing every epoch, and writes the adapter, its log and its loss curve.
pub fn finetune(args: &FinetuneArgs<'_>, progress: &mut dyn Progress) -> anyhow::Result<TrainLog> {
    let s = &args.settings;
    s.check()?;
    let book = PromptBook::load_set(args.prompts_dir, &s.prompts)?;
    let train_records = read_records(args.data, "train")?;
    let test_records = read_records(args.data, "test")?;
    progress.message(&format!(
        "tokenizing {} training and {} test records under prompts/{}",
        train_records.len(),
        test_records.len(),
        s.prompts
    ));
    let runtime = tokenizer(args.model)?;
    let mut train = tokenize(&runtime, &train_records, &book)?;
    let mut val = tokenize(&runtime, &test_records, &book)?;
    drop(runtime);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(s.seed);
    if s.max_examples > 0 && train.len() > s.max_examples {
        train.shuffle(&mut rng);
        train.truncate(s.max_examples);
    }
    val.shuffle(&mut rng);
    val.truncate(s.val_examples);
    if train.is_empty() {
        anyhow::bail!("{} has no training examples", args.data.display());
    }
    progress.message(&format!("loading {}", args.model.display()));
    let base = Base::load(args.model)?;
    let targets = s.target_list()?;
    let mut lora = Lora::new(&base, &targets, s.rank, s.alpha, s.seed)?;
    let mut init = None;
    if let (Some(path), None) = (args.init, args.resume) {
        let start = load_adapter(path, &base)?;
        let same_pairs = start.pairs.keys().eq(lora.pairs.keys());
        if start.rank != s.rank || start.alpha != s.alpha || !same_pairs {
            anyhow::bail!(
                "{} has rank {}, alpha {} on {} projections; this run trains rank {}, alpha {} on \
                 {} ({}): start from an adapter of the same shape",
                path.display(),
                start.rank,
                start.alpha,
                start.pairs.len(),
                s.rank,
                s.alpha,
                lora.pairs.len(),
                s.targets.join(",")
            );
        }
        progress.message(&format!("starting from the weights of {}", path.display()));
        lora = start;
        init = Some(format!(
            "{} (sha256 {})",
            path.display(),
            crate::adapters::llm::sha256_file(path)
                .ok_or_else(|| anyhow::anyhow!("cannot read {}", path.display()))?
        ));
    }
    let vocab = if s.vocab == "answers" {
        let mut ids: Vec<u32> = train.iter().flat_map(|e| e.completion().to_vec()).collect();
        ids.sort_unstable();
        ids.dedup();
        let rows = base.vocab_rows(&ids)?;
        Some((rows, ids))
    } else {
        None
    };
    // Validation examples whose tokens fall outside a restricted vocabulary cannot be scored.
    if let Some((_, ids)) = &vocab {
        val.retain(|e| e.completion().iter().all(|t| ids.binary_search(t).is_ok()));
    }
    let vars_n = lora.vars().len();
    let mut adam = Adam::new(&lora.vars())?;
    let batches_per_epoch = train.len().div_ceil(s.batch);
    let total_steps = batches_per_epoch * s.epochs;
    let mut log = TrainLog {
        settings: Some(s.clone()),
        base_model: args.model.display().to_string(),
        data: args.data.display().to_string(),
        train_examples: train.len(),
        val_examples: val.len(),
        trainable_parameters: lora.parameters(),
        init,
        ..TrainLog::default()
    };
    let mut cursor = Cursor {
        epoch: 0,
        batch: 0,
        step: 0,
        epoch_loss_sum: 0.0,
        epoch_tokens: 0,
        train_secs: 0.0,
        trained_tokens: 0,
        trained_examples: 0,
    };
    if let Some(ckpt) = args.resume {
        let (c, l) = load_checkpoint(ckpt, s, &mut lora, &mut adam)?;
        cursor = c;
        log = l;
        log.interrupted = false;
        progress.message(&format!(
            "resuming from {} at epoch {}, step {}",
            ckpt.display(),
            cursor.epoch + 1,
            cursor.step
        ));
    } else if !val.is_empty() {
        progress.message(&format!(
            "validation loss before training on {} examples",
            val.len()
        ));
        log.initial_val_loss = Some(mean_loss(&base, Some(&lora), &val, vocab.as_ref())?);
    }
    progress.message(&format!(
        "training {} LoRA parameters (rank {}, {}) on {} examples, {} epochs of {} steps",
        log.trainable_parameters,
        s.rank,
        s.targets.join(","),
        train.len(),
        s.epochs,
        batches_per_epoch
    ));
    progress.start(total_steps, cursor.step);
    let started = Instant::now();
    let secs_before = cursor.train_secs;
    let steps_before = cursor.step;
    while cursor.epoch < s.epochs {
        let epoch_started = Instant::now();
        let order = epoch_order(train.len(), s.seed, cursor.epoch);
        let chunks: Vec<&[usize]> = order.chunks(s.batch).collect();
        while cursor.batch < chunks.len() {
            if args.stop.load(Ordering::SeqCst) {
                log.interrupted = true;
                cursor.train_secs = secs_before + started.elapsed().as_secs_f64();
                save_checkpoint(&checkpoint_path(args.out), &lora, &adam, &cursor, &log)?;
                progress.message(&format!(
                    "interrupted: checkpoint {} (continue with --resume {})",
                    checkpoint_path(args.out).display(),
                    checkpoint_path(args.out).display()
                ));
                write_outputs(args, &lora, &log)?;
                return Ok(log);
            }
            let step_started = Instant::now();
            let batch = chunks[cursor.batch];
            let n_targets: usize = batch.iter().map(|&i| train[i].completion().len()).sum();
            let mut acc: Vec<Option<Tensor>> = vec![None; vars_n];
            let mut loss_sum = 0.0;
            let members: Vec<&Example> = batch.iter().map(|&i| &train[i]).collect();
            for pack in packs(&members) {
                let tg = targets_of(&pack.1, vocab.as_ref())?;
                let scale = 1.0 / n_targets as f64;
                let (loss, grads) = if s.autograd {
                    autograd_pack(&base, &lora, &pack, vocab.as_ref(), scale)?
                } else {
                    base.train_pack(&lora, &pack.0, &tg, scale, vocab.as_ref().map(|v| &v.0))?
                };
                loss_sum += loss;
                for (k, g) in grads.into_iter().enumerate() {
                    acc[k] = Some(match acc[k].take() {
                        None => g,
                        Some(a) => (a + g).map_err(err)?,
                    });
                }
            }
            let tokens: usize = members.iter().map(|e| e.tokens.len()).sum();
            let grads: Vec<Tensor> = lora
                .vars()
                .iter()
                .zip(acc)
                .map(|(v, g)| g.map_or_else(|| v.zeros_like().map_err(err), Ok))
                .collect::<anyhow::Result<_>>()?;
            let lr = lr_at(cursor.step, total_steps, s.lr);
            adam.step(&lora.vars(), &grads, lr)?;
            let loss = loss_sum / n_targets.max(1) as f64;
            if !loss.is_finite() {
                anyhow::bail!(
                    "the loss became {loss} at step {}; try a smaller --lr",
                    cursor.step + 1
                );
            }
            cursor.step += 1;
            cursor.batch += 1;
            cursor.epoch_loss_sum += loss_sum;
            cursor.epoch_tokens += n_targets;
            cursor.trained_tokens += tokens;
            cursor.trained_examples += batch.len();
            let entry = StepLog {
                step: cursor.step,
                epoch: cursor.epoch + 1,
                loss,
                lr,
                tokens,
                secs: step_started.elapsed().as_secs_f64(),
            };
            let elapsed = started.elapsed().as_secs_f64();
            let done = (cursor.step - steps_before).max(1) as f64;
            let eta = elapsed / done * (total_steps - cursor.step) as f64;
            let tps = tokens as f64 / entry.secs.max(1e-9);
            progress.step(&entry, tps, eta);
            log.steps.push(entry);
        }
        let val_loss = if val.is_empty() {
            None
        } else {
            Some(mean_loss(&base, Some(&lora), &val, vocab.as_ref())?)
        };
        log.epochs.push(EpochLog {
            epoch: cursor.epoch + 1,
            train_loss: cursor.epoch_loss_sum / cursor.epoch_tokens.max(1) as f64,
            val_loss,
            secs: epoch_started.elapsed().as_secs_f64(),
        });
        progress.message(&format!(
            "epoch {}: train loss {:.4}{}",
            cursor.epoch + 1,
            cursor.epoch_loss_sum / cursor.epoch_tokens.max(1) as f64,
            val_loss.map_or(String::new(), |v| format!(", validation loss {v:.4}"))
        ));
        cursor.epoch += 1;
        cursor.batch = 0;
        cursor.epoch_loss_sum = 0.0;
        cursor.epoch_tokens = 0;
        cursor.train_secs = secs_before + started.elapsed().as_secs_f64();
        log.tokens_per_sec = cursor.trained_tokens as f64 / cursor.train_secs.max(1e-9);
        log.examples_per_sec = cursor.trained_examples as f64 / cursor.train_secs.max(1e-9);
        save_checkpoint(&checkpoint_path(args.out), &lora, &adam, &cursor, &log)?;
        write_outputs(args, &lora, &log)?;
    }
    Ok(log)
}

/// The order the training examples go through epoch `epoch` (0-based) in, for a seed.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rand_pcg::Pcg64Mcg::seed_from_u64(
        seed.wrapping_mul(1_000_003).wrapping_add(epoch as u64),
    ));
    order
}

/// Runs `job` (a training run) on a pool of `threads` threads, with the allocator set as
/// training wants it.
pub fn on_training_threads<T: Send>(
    threads: usize,
    job: impl FnOnce() -> anyhow::Result<T> + Send,
) -> anyhow::Result<T> {
    // Training allocates and frees activation buffers of megabytes at every op; glibc would
    // return each to the kernel and fault in fresh zeroed pages for the next (a tenth of the
    // run, measured). Keep them in the heap instead.
    // SAFETY: mallopt only changes allocator thresholds; called before the training threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| anyhow::anyhow!("starting the training threads: {e}"))?;
    pool.install(job)
}

fn write_outputs(args: &FinetuneArgs<'_>, lora: &Lora, log: &TrainLog) -> anyhow::Result<()> {
    let name = format!(
        "inteliplan LoRA r{} on {}",
        lora.rank,
        args.model
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default()
    );
    let adapter = export(lora, &name, &args.settings.prompts, true)?;
    write_atomic(args.out, &adapter.to_bytes())?;
    write_atomic(
        &log_path(args.out),
        serde_json::to_string_pretty(log)?.as_bytes(),
    )?;
    write_atomic(&curve_path(args.out), curve::svg(log).as_bytes())?;
    Ok(())
}

/// Writes beside the target and renames over it, so a reader never sees half a file.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_file_name(format!(
        ".{}.{}.partial",
        path.file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default(),
        std::process::id()
    ));
    std::fs::write(&tmp, bytes)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        anyhow::anyhow!("cannot write {}: {e}", path.display())
    })
}

/// The adapter's metadata key naming the prompt set it was trained with (llama.cpp ignores it;
/// the CLI renders turns with that set whenever the adapter is loaded).
pub const PROMPT_SET_KEY: &str = "inteliplan.prompt_set";

/// The adapter as llama.cpp loads it: `blk.N.<weight>.weight.lora_a` [in, rank] and `.lora_b`
/// [rank, out] (ggml order), `adapter.lora.alpha` = alpha.
pub fn export(lora: &Lora, name: &str, prompt_set: &str, f16: bool) -> anyhow::Result<Gguf> {
    let mut tensors = Vec::new();
    for (&(layer, t), (a, b)) in &lora.pairs {
        let base = t.weight_in(layer);
        let (r, inp) = a.dims2().map_err(err)?;
        let (out, _) = b.dims2().map_err(err)?;
        let av = a
            .flatten_all()
            .and_then(|v| v.to_vec1::<f32>())
            .map_err(err)?;
        let bv = b
            .flatten_all()
            .and_then(|v| v.to_vec1::<f32>())
            .map_err(err)?;
        let make = if f16 {
            gguf::Tensor::from_f32_as_f16
        } else {
            gguf::Tensor::from_f32
        };
        tensors.push(make(
            &format!("{base}.lora_a"),
            vec![inp as u64, r as u64],
            &av,
        ));
        tensors.push(make(
            &format!("{base}.lora_b"),
            vec![r as u64, out as u64],
            &bv,
        ));
    }
    Ok(Gguf {
        metadata: vec![
            ("general.architecture".into(), Value::Str("gemma3".into())),
            ("general.type".into(), Value::Str("adapter".into())),
            ("general.name".into(), Value::Str(name.into())),
            ("adapter.type".into(), Value::Str("lora".into())),
            ("adapter.lora.alpha".into(), Value::F32(lora.alpha)),
            (PROMPT_SET_KEY.into(), Value::Str(prompt_set.into())),
        ],
        tensors,
    })
}

/// Reads an adapter this module exported (or any llama.cpp gemma3 LoRA with F32/F16 tensors on
/// block projections) back into trainable pairs.
pub fn load_adapter(path: &Path, base: &Base) -> anyhow::Result<Lora> {
    let g = Gguf::read(path).map_err(|e| anyhow::anyhow!("adapter: {e}"))?;
    let alpha = g
        .get("adapter.lora.alpha")
        .and_then(Value::as_f32)
        .ok_or_else(|| anyhow::anyhow!("{} has no adapter.lora.alpha", path.display()))?;
    let mut pairs = std::collections::BTreeMap::new();
    let mut rank = 0;
    for layer in 0..base.cfg.n_layer {
        for t in Target::ALL {
            let name = t.weight_in(layer);
            let find = |s: &str| g.tensors.iter().find(|x| x.name == format!("{name}.{s}"));
            let (Some(a), Some(b)) = (find("lora_a"), find("lora_b")) else {
                continue;
            };
            let (inp, out) = base.shape_of(t)?;
            let r = a.dims.get(1).copied().unwrap_or(0) as usize;
            if a.dims != [inp as u64, r as u64] || b.dims != [r as u64, out as u64] {
                anyhow::bail!(
                    "{}: {name} has LoRA shapes {:?} / {:?}, not [{inp}, r] / [r, {out}]",
                    path.display(),
                    a.dims,
                    b.dims
                );
            }
            let values = |t: &gguf::Tensor| {
                t.to_f32()
                    .ok_or_else(|| anyhow::anyhow!("{}: {} is not F32/F16", path.display(), t.name))
            };
            let av = Tensor::from_vec(values(a)?, (r, inp), &Device::Cpu).map_err(err)?;
            let bv = Tensor::from_vec(values(b)?, (out, r), &Device::Cpu).map_err(err)?;
            rank = r;
            pairs.insert(
                (layer, t),
                (
                    Var::from_tensor(&av).map_err(err)?,
                    Var::from_tensor(&bv).map_err(err)?,
                ),
            );
        }
    }
    if pairs.is_empty() {
        anyhow::bail!("{} has no LoRA pairs on block projections", path.display());
    }
    Ok(Lora { rank, alpha, pairs })
}

const STATE_KEY: &str = "inteliplan.finetune.state";

#[derive(Serialize, Deserialize)]
struct State {
    cursor: Cursor,
    adam_t: usize,
    log: TrainLog,
}

fn save_checkpoint(
    path: &Path,
    lora: &Lora,
    adam: &Adam,
    cursor: &Cursor,
    log: &TrainLog,
) -> anyhow::Result<()> {
    let mut g = export(lora, "inteliplan finetune checkpoint", "", false)?;
    // The export's tensors are the LoRA tensors in `Lora::vars` order, as the moments are.
    for k in 0..adam.m.len() {
        let (name, dims) = (g.tensors[k].name.clone(), g.tensors[k].dims.clone());
        for (suffix, t) in [("adam_m", &adam.m[k]), ("adam_v", &adam.v[k])] {
            let v = t
                .flatten_all()
                .and_then(|v| v.to_vec1::<f32>())
                .map_err(err)?;
            g.tensors.push(gguf::Tensor::from_f32(
                &format!("{name}.{suffix}"),
                dims.clone(),
                &v,
            ));
        }
    }
    let state = State {
        cursor: cursor.clone(),
        adam_t: adam.t,
        log: log.clone(),
    };
    g.metadata
        .push((STATE_KEY.into(), Value::Str(serde_json::to_string(&state)?)));
    write_atomic(path, &g.to_bytes())
}

fn load_checkpoint(
    path: &Path,
    settings: &Settings,
    lora: &mut Lora,
    adam: &mut Adam,
) -> anyhow::Result<(Cursor, TrainLog)> {
    let g = Gguf::read(path).map_err(|e| anyhow::anyhow!("checkpoint: {e}"))?;
    let state: State = g
        .get_str(STATE_KEY)
        .ok_or_else(|| anyhow::anyhow!("{} is not a finetune checkpoint", path.display()))
        .and_then(|s| {
            serde_json::from_str(s).map_err(|e| {
                anyhow::anyhow!("{}: unreadable checkpoint state: {e}", path.display())
            })
        })?;
    if let Some(saved) = &state.log.settings {
        let mut a = saved.clone();
        let mut b = settings.clone();
        // The thread count does not change what is computed's meaning; the rest must match.
        a.threads = 0;
        b.threads = 0;
        if a != b {
            anyhow::bail!(
                "{} was made with other settings ({}); resume with the same ones",
                path.display(),
                serde_json::to_string(saved)?
            );
        }
    }
    let find = |name: &str| {
        g.tensors
            .iter()
            .find(|t| t.name == name)
            .and_then(|t| t.to_f32())
            .ok_or_else(|| anyhow::anyhow!("{} lacks tensor {name}", path.display()))
    };
    let mut k = 0;
    for (&(layer, t), (a, b)) in &lora.pairs {
        let base = t.weight_in(layer);
        for (suffix, var) in [("lora_a", a), ("lora_b", b)] {
            let name = format!("{base}.{suffix}");
            let shape = var.shape().clone();
            let tensor =
                |v: Vec<f32>| Tensor::from_vec(v, shape.clone(), &Device::Cpu).map_err(err);
            var.set(&tensor(find(&name)?)?).map_err(err)?;
            adam.m[k] = tensor(find(&format!("{name}.adam_m"))?)?;
            adam.v[k] = tensor(find(&format!("{name}.adam_v"))?)?;
            k += 1;
        }
    }
    adam.t = state.adam_t;
    Ok((state.cursor, state.log))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_warms_up_then_decays() {
        let lr = |s| lr_at(s, 100, 1.0);
        assert!(lr(0) < lr(4));
        assert!((lr(4) - 1.0).abs() < 1e-9);
        assert!(lr(50) < lr(10));
        assert!((lr(99) - 0.1).abs() < 0.01);
    }

    #[test]
    fn turns_are_put_under_another_prompt_set() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts");
        let book = PromptBook::load_set(&root, "finetuned.toml").unwrap();
        let record = "instructions\n\n<vision> v\n<feasibility> f\n<history> none\n<user> x\n<robot>: go.\n<vision> v\n<feasibility> f\n<history> none\n<user> bring me the apple\n<robot>:";
        let got = reprompt(record, &book).unwrap();
        assert!(got.starts_with(book.instructions()));
        assert!(got.ends_with(
            "<vision> v\n<feasibility> f\n<history> none\n<user> bring me the apple\n<robot>:"
        ));
        assert_eq!(got.matches("<history>").count(), 1);
        assert!(reprompt("no turn here", &book).is_err());
    }

    #[test]
    fn targets_parse() {
        assert_eq!(
            Target::parse_list("v,q").unwrap(),
            vec![Target::Q, Target::V]
        );
        assert_eq!(Target::parse_list("all").unwrap().len(), 7);
        assert!(
            Target::parse_list("q,x")
                .unwrap_err()
                .contains("unknown target")
        );
    }
}
