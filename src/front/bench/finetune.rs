//! `bench finetune`: training throughput (tokens/s, examples/s) and peak memory of `inteliplan
//! finetune` on a slice of the generated data, and — with `--vs-peft [PYTHON]` — of PyTorch +
//! PEFT (installed by you, never shipped) training the same LoRA on the same model file, the same
//! examples in the same batches, with the same threads, in the same run.
//!
//! Both sides get the same token ids (ours tokenizes, the peer receives them), the same rank,
//! alpha, target projections, learning rate and batches. What each does with a batch is its own:
//! ours packs examples into runs of at most 512 tokens (each attending only to itself) and
//! computes logits only where the loss needs them; the peer pads the batch to its longest
//! example (the usual way with transformers) and asks for logits only at the positions that
//! predict a completion (`logits_to_keep`). Throughput counts real tokens only, on both sides.
//! The first step's loss is the base model's (LoRA's B starts at zero on both sides), so the two
//! must agree: a check that the peer trains the same model on the same tokens.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::Serialize;

use super::median;
use crate::domain::prompt::PromptBook;
use crate::front::finetune::{self, Example, Settings, StepLog, Target};

pub struct FinetuneBenchArgs<'a> {
    pub root: &'a Path,
    pub model: &'a Path,
    /// A `dataset generate` folder; `None`: a small one is generated for the run.
    pub data: Option<&'a Path>,
    pub examples: usize,
    pub batch: usize,
    pub rank: usize,
    pub alpha: f32,
    pub targets: Vec<Target>,
    pub threads: usize,
    pub seed: u64,
    pub json: bool,
    pub vs_peft: Option<&'a Path>,
}

/// One side's figures.
#[derive(Debug, Clone, Serialize)]
pub struct Side {
    pub name: String,
    /// Median over steps of the step's tokens ÷ its time.
    pub tokens_per_sec: f64,
    /// Median over steps of the step's examples ÷ its time.
    pub examples_per_sec: f64,
    /// All steps' tokens ÷ all steps' time.
    pub overall_tokens_per_sec: f64,
    /// Peak resident memory of the training (MiB).
    pub peak_rss_mib: f64,
    /// Mean cross-entropy per completion token of the first batch (before any update).
    pub first_loss: f64,
    /// Reading the model until the first step can run (seconds).
    pub load_secs: f64,
    pub step_secs: Vec<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub examples: usize,
    pub steps: usize,
    pub batch: usize,
    pub rank: usize,
    pub targets: Vec<String>,
    pub threads: usize,
    /// Tokens (prompt and completion) per example: min, median, max.
    pub example_tokens: [usize; 3],
    pub ours: Side,
    pub peer: Option<Side>,
}

/// Runs the benchmark and prints the table (or JSON).
pub fn run(args: &FinetuneBenchArgs<'_>) -> anyhow::Result<Report> {
    if args.examples == 0 || args.batch == 0 {
        anyhow::bail!("--examples and --batch must be at least 1");
    }
    if let Some(python) = args.vs_peft {
        // Before minutes of our own training: can the peer run at all?
        super::run_python_json(
            python,
            "import json, torch, transformers, peft, gguf; print(json.dumps({}))",
            &serde_json::json!({}),
            "torch, transformers, peft and gguf",
        )?;
    }
    let generated;
    let data: PathBuf = match args.data {
        Some(d) => d.to_path_buf(),
        None => {
            generated = tempfile::tempdir()?;
            eprintln!(
                "generating a small dataset (dataset generate --seed {} --size 200)",
                args.seed
            );
            crate::front::dataset::generate(&crate::front::dataset::GenerateArgs {
                root: args.root,
                out: generated.path(),
                seed: args.seed,
                size: 200,
                robot: "hsr",
                training_homes: crate::front::dataset::TRAINING_HOMES,
            })?;
            generated.path().to_path_buf()
        }
    };
    let settings = Settings {
        rank: args.rank,
        alpha: args.alpha,
        targets: args.targets.iter().map(|t| t.short().to_string()).collect(),
        epochs: 1,
        batch: args.batch,
        seed: args.seed,
        threads: args.threads,
        max_examples: 0,
        val_examples: 0,
        ..Settings::default()
    };
    settings.check()?;

    let slice = Slice::new(args, &data, &settings)?;
    let batches: Vec<Vec<&Example>> = slice.batches();
    let mut lens: Vec<usize> = slice.examples.iter().map(|e| e.tokens.len()).collect();
    lens.sort_unstable();

    eprintln!(
        "ours: {} examples, {} steps of {}",
        slice.examples.len(),
        batches.len(),
        args.batch
    );
    let ours = run_ours(args, &settings, &slice)?;
    let peer = match args.vs_peft {
        None => None,
        Some(python) => {
            eprintln!("PyTorch + PEFT ({}): the same batches", python.display());
            Some(run_peer(python, args, &settings, &batches)?)
        }
    };
    let report = Report {
        model: args.model.display().to_string(),
        examples: slice.examples.len(),
        steps: batches.len(),
        batch: args.batch,
        rank: args.rank,
        targets: settings.targets.clone(),
        threads: args.threads,
        example_tokens: [lens[0], lens[lens.len() / 2], lens[lens.len() - 1]],
        ours,
        peer,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(report)
}

/// The slice both sides train on: `examples` training records chosen by the seed, in a dataset
/// folder of their own (so our run reads exactly these), and their token ids as `finetune` makes
/// them (the peer gets these, not text).
pub struct Slice {
    pub dir: tempfile::TempDir,
    pub examples: Vec<Example>,
    /// The order one epoch takes them in (as `finetune` does).
    pub order: Vec<usize>,
    batch: usize,
}

impl Slice {
    pub fn new(
        args: &FinetuneBenchArgs<'_>,
        data: &Path,
        settings: &Settings,
    ) -> anyhow::Result<Slice> {
        let mut records = finetune::read_records(data, "train")?;
        records.shuffle(&mut rand_pcg::Pcg64Mcg::seed_from_u64(args.seed));
        records.truncate(args.examples);
        let dir = tempfile::tempdir()?;
        std::fs::create_dir_all(dir.path().join("raw"))?;
        let lines: Vec<String> = records
            .iter()
            .map(serde_json::to_string)
            .collect::<Result<_, _>>()?;
        std::fs::write(dir.path().join("raw/train.jsonl"), lines.join("\n"))?;
        std::fs::write(dir.path().join("raw/test.jsonl"), "")?;
        let book = PromptBook::load_set(&args.root.join("prompts"), &settings.prompts)?;
        let examples = finetune::tokenize(&finetune::tokenizer(args.model)?, &records, &book)?;
        if examples.is_empty() {
            anyhow::bail!("{} has no training examples", data.display());
        }
        let order = finetune::epoch_order(examples.len(), args.seed, 0);
        Ok(Slice {
            dir,
            examples,
            order,
            batch: args.batch,
        })
    }

    /// The optimiser steps' batches, in order.
    pub fn batches(&self) -> Vec<Vec<&Example>> {
        self.order
            .chunks(self.batch)
            .map(|c| c.iter().map(|&i| &self.examples[i]).collect())
            .collect()
    }
}

/// Our side: `inteliplan finetune` itself, one epoch over the slice, in this process.
fn run_ours(
    args: &FinetuneBenchArgs<'_>,
    settings: &Settings,
    slice: &Slice,
) -> anyhow::Result<Side> {
    let out_dir = tempfile::tempdir()?;
    let out = out_dir.path().join("bench.gguf");
    let job = finetune::FinetuneArgs {
        model: args.model,
        data: slice.dir.path(),
        out: &out,
        prompts_dir: &args.root.join("prompts"),
        settings: settings.clone(),
        resume: None,
        init: None,
        stop: Arc::new(AtomicBool::new(false)),
    };
    reset_peak_rss();
    let started = std::time::Instant::now();
    let mut progress = StepLines;
    let log =
        finetune::on_training_threads(args.threads, || finetune::finetune(&job, &mut progress))?;
    let total = started.elapsed().as_secs_f64();
    let peak = peak_rss_mib();
    let steps: Vec<Timed> = log
        .steps
        .iter()
        .zip(slice.batches())
        .map(|(s, b)| Timed {
            secs: s.secs,
            tokens: s.tokens,
            examples: b.len(),
            loss: s.loss,
        })
        .collect();
    let train_secs: f64 = steps.iter().map(|s| s.secs).sum();
    Ok(side(
        "ours (Rust, candle)".into(),
        &steps,
        peak,
        // Everything before the first step: tokenizing, reading and dequantising the model.
        (total - train_secs).max(0.0),
    ))
}

/// One optimiser step as either side reports it.
struct Timed {
    secs: f64,
    tokens: usize,
    examples: usize,
    /// Mean cross-entropy per completion token of the step's batch.
    loss: f64,
}

/// Figures from the steps.
fn side(name: String, steps: &[Timed], peak_rss_mib: f64, load_secs: f64) -> Side {
    let rate = |n: usize, s: &Timed| n as f64 / s.secs.max(1e-9);
    let tps: Vec<f64> = steps.iter().map(|s| rate(s.tokens, s)).collect();
    let eps: Vec<f64> = steps.iter().map(|s| rate(s.examples, s)).collect();
    let secs: f64 = steps.iter().map(|s| s.secs).sum();
    let tokens: usize = steps.iter().map(|s| s.tokens).sum();
    Side {
        name,
        tokens_per_sec: median(&tps),
        examples_per_sec: median(&eps),
        overall_tokens_per_sec: tokens as f64 / secs.max(1e-9),
        peak_rss_mib,
        first_loss: steps.first().map_or(f64::NAN, |s| s.loss),
        load_secs,
        step_secs: steps.iter().map(|s| s.secs).collect(),
    }
}

/// Progress as one line per step on stderr.
struct StepLines;
impl finetune::Progress for StepLines {
    fn start(&mut self, _: usize, _: usize) {}
    fn step(&mut self, log: &StepLog, tokens_per_sec: f64, _: f64) {
        eprintln!(
            "  step {}: loss {:.4}, {:.0} tokens/s",
            log.step, log.loss, tokens_per_sec
        );
    }
    fn message(&mut self, _: &str) {}
}

/// Forgets the process's peak resident memory so far (Linux: `clear_refs` 5).
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// The process's peak resident memory (MiB), from /proc/self/status (NaN where there is none).
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// The peer: transformers reads the same GGUF file (dequantised to f32), PEFT adds the LoRA,
/// torch's AdamW steps it. Prints one JSON object.
const PEER_SCRIPT: &str = r#"
import json, os, resource, sys, time
cfg = json.load(open(sys.argv[1]))
t0 = time.time()
import torch
torch.set_num_threads(cfg["threads"])
torch.set_num_interop_threads(1)
torch.manual_seed(cfg["seed"])
import transformers, peft
from transformers import AutoModelForCausalLM
from peft import LoraConfig, get_peft_model
transformers.logging.set_verbosity_error()
path = cfg["model"]
model = AutoModelForCausalLM.from_pretrained(os.path.dirname(path), gguf_file=os.path.basename(path), dtype=torch.float32)
model = get_peft_model(model, LoraConfig(r=cfg["rank"], lora_alpha=cfg["alpha"], lora_dropout=0.0, bias="none", target_modules=cfg["modules"]))
opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg["lr"], weight_decay=0.0)
model.train()
load = time.time() - t0
steps = []
for batch in cfg["batches"]:
    t = time.time()
    width = max(len(e["tokens"]) - 1 for e in batch)
    ids = torch.zeros(len(batch), width, dtype=torch.long)
    mask = torch.zeros(len(batch), width, dtype=torch.long)
    keep = sorted({p for e in batch for p in range(e["prompt_len"] - 1, len(e["tokens"]) - 1)})
    col = {p: i for i, p in enumerate(keep)}
    labels = torch.full((len(batch), len(keep)), -100, dtype=torch.long)
    for i, e in enumerate(batch):
        n = len(e["tokens"]) - 1
        ids[i, :n] = torch.tensor(e["tokens"][:-1])
        mask[i, :n] = 1
        for p in range(e["prompt_len"] - 1, n):
            labels[i, col[p]] = e["tokens"][p + 1]
    logits = model(input_ids=ids, attention_mask=mask, logits_to_keep=torch.tensor(keep)).logits
    total = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), labels.reshape(-1), ignore_index=-100, reduction="sum")
    n_targets = int((labels != -100).sum())
    (total / n_targets).backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    steps.append({"secs": time.time() - t, "tokens": sum(len(e["tokens"]) for e in batch), "examples": len(batch), "loss": float(total) / n_targets})
print(json.dumps({"torch": torch.__version__, "peft": peft.__version__, "transformers": transformers.__version__, "load_secs": load, "steps": steps, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"#;

fn run_peer(
    python: &Path,
    args: &FinetuneBenchArgs<'_>,
    settings: &Settings,
    batches: &[Vec<&Example>],
) -> anyhow::Result<Side> {
    let model = std::fs::canonicalize(args.model)
        .with_context(|| format!("reading {}", args.model.display()))?;
    let cfg = serde_json::json!({
        "model": model.display().to_string(),
        "threads": args.threads,
        "seed": args.seed,
        "rank": args.rank,
        "alpha": args.alpha,
        "lr": settings.lr,
        "modules": args.targets.iter().map(|t| format!("{}_proj", t.short())).collect::<Vec<_>>(),
        "batches": batches.iter().map(|b| b.iter().map(|e| serde_json::json!({
            "tokens": e.tokens,
            "prompt_len": e.prompt_len,
        })).collect::<Vec<_>>()).collect::<Vec<_>>(),
    });
    let v = super::run_python_json(
        python,
        PEER_SCRIPT,
        &cfg,
        "torch, transformers, peft and gguf",
    )?;
    let steps: Vec<Timed> = v["steps"]
        .as_array()
        .context("the peer printed no steps")?
        .iter()
        .map(|s| Timed {
            secs: s["secs"].as_f64().unwrap_or(f64::NAN),
            tokens: s["tokens"].as_u64().unwrap_or(0) as usize,
            examples: s["examples"].as_u64().unwrap_or(0) as usize,
            loss: s["loss"].as_f64().unwrap_or(f64::NAN),
        })
        .collect();
    Ok(side(
        format!(
            "PyTorch {} + PEFT {} (transformers {})",
            v["torch"].as_str().unwrap_or("?"),
            v["peft"].as_str().unwrap_or("?"),
            v["transformers"].as_str().unwrap_or("?")
        ),
        &steps,
        v["peak_rss_mib"].as_f64().unwrap_or(f64::NAN),
        v["load_secs"].as_f64().unwrap_or(f64::NAN),
    ))
}

fn print_table(r: &Report) {
    println!(
        "bench finetune: {} examples ({} steps of {}; {}–{}–{} tokens each, min–median–max), LoRA rank {} on {}, {} threads, {}",
        r.examples,
        r.steps,
        r.batch,
        r.example_tokens[0],
        r.example_tokens[1],
        r.example_tokens[2],
        r.rank,
        r.targets.join(","),
        r.threads,
        r.model
    );
    let sides: Vec<&Side> = std::iter::once(&r.ours).chain(r.peer.as_ref()).collect();
    let w = sides.iter().map(|s| s.name.len()).max().unwrap_or(0) + 3;
    let row = |label: &str, f: &dyn Fn(&Side) -> String| {
        let cells: String = sides.iter().map(|s| format!("{:>w$}", f(s))).collect();
        println!("  {label:<30}{cells}");
    };
    row("", &|s| s.name.clone());
    row("tokens/s (median step)", &|s| {
        format!("{:.0}", s.tokens_per_sec)
    });
    row("examples/s (median step)", &|s| {
        format!("{:.2}", s.examples_per_sec)
    });
    row("tokens/s (all steps)", &|s| {
        format!("{:.0}", s.overall_tokens_per_sec)
    });
    row("peak memory (MiB)", &|s| format!("{:.0}", s.peak_rss_mib));
    row("loading before step 1 (s)", &|s| {
        format!("{:.1}", s.load_secs)
    });
    row("first-step loss (base model)", &|s| {
        format!("{:.4}", s.first_loss)
    });
    if let Some(p) = &r.peer {
        println!(
            "  ours ÷ peer: {:.2}× tokens/s (median step), {:.2}× peak memory; first-step losses differ by {:.4}",
            r.ours.tokens_per_sec / p.tokens_per_sec,
            r.ours.peak_rss_mib / p.peak_rss_mib,
            (r.ours.first_loss - p.first_loss).abs()
        );
    }
}
