//! `inteliplan finetune` on the real embedded model, kept small for CI: a few generated
//! conversations, a few steps. The loss falls; the exported adapter, loaded by llama.cpp through
//! `--lora`, gives the same greedy continuation and next-token log-probabilities (within a stated
//! tolerance) as the training side's own forward pass with the same LoRA; a checkpoint resumes.

use crate::common;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use inteliplan::adapters::llm::{
    LanguageModel, LlamaRuntime, LoraSpec, PromptFormat, RuntimeOptions,
};
use inteliplan::domain::prompt::PromptBook;
use inteliplan::front::finetune::{self, Base, FinetuneArgs, Progress, Settings, StepLog};

/// Largest difference of a next-token log-probability, over the tokens llama.cpp gives at least
/// 1 %, between llama.cpp (Q4_K_M kernels on 8-bit quantised activations) and our f32 forward on
/// the dequantised weights, both with the adapter. Measured on this test's prompts: at most 0.31
/// with llama.cpp's AVX2 code, 0.38 with its AVX-512 code (`llm::cpu`); 0.63 on AVX-512 since the
/// generator also names the scenes' own objects by other names (another first test record).
/// The adapter moves the same log-probabilities by several nats (asserted below), so an export
/// that llama.cpp reads differently (names, shapes, scale, transposes) could not stay within it.
const LOGPROB_TOLERANCE: f32 = 0.8;

/// Records the losses; sets the stop flag (as Ctrl-C does) after `stop_after` steps.
struct Quiet {
    losses: Vec<f64>,
    stop: Arc<AtomicBool>,
    stop_after: Option<usize>,
}

impl Progress for Quiet {
    fn start(&mut self, _: usize, _: usize) {}
    fn step(&mut self, log: &StepLog, _: f64, _: f64) {
        self.losses.push(log.loss);
        if self.stop_after == Some(log.step) {
            self.stop.store(true, Ordering::SeqCst);
        }
    }
    fn message(&mut self, _: &str) {}
}

fn settings() -> Settings {
    Settings {
        rank: 4,
        alpha: 8.0,
        epochs: 2,
        lr: 2e-3,
        batch: 2,
        seed: 7,
        threads: 2,
        max_examples: 8,
        val_examples: 4,
        ..Settings::default()
    }
}

fn train(
    data: &Path,
    out: &Path,
    s: Settings,
    resume: Option<&Path>,
    stop_after: Option<usize>,
) -> (finetune::TrainLog, Vec<f64>) {
    try_train(data, out, s, resume, None, stop_after).unwrap()
}

fn try_train(
    data: &Path,
    out: &Path,
    s: Settings,
    resume: Option<&Path>,
    init: Option<&Path>,
    stop_after: Option<usize>,
) -> anyhow::Result<(finetune::TrainLog, Vec<f64>)> {
    let root = common::root();
    let (model, _) = common::embedded_model();
    let stop = Arc::new(AtomicBool::new(false));
    let mut p = Quiet {
        losses: Vec::new(),
        stop: stop.clone(),
        stop_after,
    };
    let log = finetune::finetune(
        &FinetuneArgs {
            model: &model,
            data,
            out,
            prompts_dir: &root.join("prompts"),
            settings: s,
            resume,
            init,
            stop,
        },
        &mut p,
    )?;
    Ok((log, p.losses))
}

/// A small dataset from `dataset generate`, in `dir/data`.
fn generated(dir: &Path, seed: u64, size: usize) -> std::path::PathBuf {
    let data = dir.join("data");
    inteliplan::front::dataset::generate(&inteliplan::front::dataset::GenerateArgs {
        root: &common::root(),
        out: &data,
        seed,
        size,
        robot: "hsr",
        training_homes: inteliplan::front::dataset::TRAINING_HOMES,
    })
    .unwrap();
    data
}

#[test]
fn training_lowers_the_loss_and_the_export_matches_llama_cpp() {
    let root = common::root();
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 0, 40);
    let out = dir.path().join("adapter.gguf");
    let (log, _) = train(&data, &out, settings(), None, None);

    // The loss falls: validation loss (held-out records) after training below the one before.
    let before = log.initial_val_loss.unwrap();
    let after = log.epochs.last().unwrap().val_loss.unwrap();
    assert!(after < before, "validation loss {before} -> {after}");
    assert_eq!(log.epochs.len(), 2);
    for f in [
        finetune::log_path(&out),
        finetune::curve_path(&out),
        finetune::checkpoint_path(&out),
    ] {
        assert!(f.is_file(), "{} missing", f.display());
    }

    // The adapter as llama.cpp loads it against our own forward pass with the same LoRA.
    let (model, _) = common::embedded_model();
    let base = Base::load(&model).unwrap();
    let lora = finetune::load_adapter(&out, &base).unwrap();
    let start = |lora: Vec<LoraSpec>| {
        LlamaRuntime::start(
            &model,
            RuntimeOptions {
                format: Some(PromptFormat::Raw),
                lora,
                n_ctx: 1024,
                ..RuntimeOptions::default()
            },
        )
        .unwrap()
    };
    let with = start(vec![LoraSpec {
        path: out.clone(),
        scale: 1.0,
    }]);
    let without = start(Vec::new());
    let book = PromptBook::load_set(&root.join("prompts"), "finetuned.toml").unwrap();
    let records = finetune::read_records(&data, "test").unwrap();
    let mut adapter_effect = 0f32;
    let log_probs = |lora: Option<&finetune::Lora>, seq: &[u32]| {
        let logits = base.forward(lora, seq, &[seq.len() - 1], None).unwrap();
        finetune::model::log_softmax_rows(&logits)
            .unwrap()
            .remove(0)
    };
    for r in records.iter().take(2) {
        let prompt = finetune::reprompt(&r.prompt, &book).unwrap();
        let tokens = with.tokenize(vec![prompt], true).unwrap().remove(0);
        // As many steps as the target answer has tokens: the continuation the adapter was trained
        // for (past the answer's end the distribution is flat and greedy is a coin toss).
        let steps = with
            .tokenize(vec![r.completion.clone()], false)
            .unwrap()
            .remove(0)
            .len()
            .min(8);
        let reference = with.score(tokens.clone(), steps).unwrap();
        // Along llama.cpp's greedy path: both implementations with and without the adapter.
        let mut seq = tokens.clone();
        for step in 0..steps {
            let theirs = &reference.logprobs[step];
            let theirs_base = without.score(seq.clone(), 1).unwrap().logprobs.remove(0);
            let ours = log_probs(Some(&lora), &seq);
            let mut top: Vec<usize> = (0..theirs.len()).collect();
            top.sort_by(|&a, &b| theirs[b].total_cmp(&theirs[a]));
            let likely: Vec<usize> = top[..20]
                .iter()
                .copied()
                .filter(|&t| theirs[t] >= 0.01f32.ln())
                .collect();
            let max =
                |f: &dyn Fn(usize) -> f32| likely.iter().map(|&t| f(t).abs()).fold(0f32, f32::max);
            let level = max(&|t| ours[t] - theirs[t]);
            let effect = max(&|t| theirs[t] - theirs_base[t]);
            println!(
                "record {} step {step}: log-probabilities differ by {level}; the adapter moves them by {effect}",
                r.id
            );
            assert!(
                level <= LOGPROB_TOLERANCE,
                "record {} step {step}: log-probabilities differ by {level}",
                r.id
            );
            adapter_effect = adapter_effect.max(effect);
            let best = (0..ours.len())
                .max_by(|&a, &b| ours[a].total_cmp(&ours[b]))
                .unwrap();
            let theirs_best = reference.greedy[step] as usize;
            if best != theirs_best {
                // A near tie for llama.cpp (its two best within the tolerance) may come out in
                // the other order here, each token's log-probability being within the tolerance
                // of llama.cpp's (asserted above); a clear winner must win on both sides.
                let (gap_ours, gap_theirs) = (
                    ours[best] - ours[theirs_best],
                    theirs[theirs_best] - theirs[best],
                );
                assert!(
                    gap_theirs <= LOGPROB_TOLERANCE,
                    "record {} step {step}: greedy tokens differ ({best} vs llama.cpp's \
                     {theirs_best}, {gap_ours} and {gap_theirs} nats apart)",
                    r.id
                );
                println!(
                    "record {} step {step}: a near tie ({gap_ours} / {gap_theirs} nats), \
                     taken in llama.cpp's order",
                    r.id
                );
            }
            seq.push(theirs_best as u32);
        }
    }
    // The comparison means something only if the adapter changes the model by much more than
    // the tolerance.
    println!("the adapter moved likely tokens' log-probabilities by up to {adapter_effect}");
    assert!(
        adapter_effect > 4.0 * LOGPROB_TOLERANCE,
        "the adapter moved log-probabilities by only {adapter_effect}"
    );
}

#[test]
fn a_checkpoint_resumes_where_training_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 1, 24);
    let mut s = settings();
    s.max_examples = 4;
    s.val_examples = 0;
    // One run of two epochs of two steps, and one stopped after three steps (as Ctrl-C stops
    // it) and resumed from its checkpoint: the same losses, the same adapter.
    let full = dir.path().join("full.gguf");
    let (_, full_losses) = train(&data, &full, s.clone(), None, None);
    assert_eq!(full_losses.len(), 4);
    let half = dir.path().join("half.gguf");
    let (log, first) = train(&data, &half, s.clone(), None, Some(3));
    assert!(log.interrupted);
    assert_eq!(first.len(), 3);
    let (log, rest) = train(
        &data,
        &half,
        s,
        Some(&finetune::checkpoint_path(&half)),
        None,
    );
    assert!(!log.interrupted);
    assert_eq!([first, rest].concat(), full_losses);
    assert_eq!(
        std::fs::read(&full).unwrap(),
        std::fs::read(&half).unwrap(),
        "the resumed adapter differs"
    );
}

#[test]
fn a_run_starts_from_an_earlier_adapter_of_the_same_shape() {
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 1, 24);
    let mut s = settings();
    s.max_examples = 4;
    s.epochs = 1;
    let first = dir.path().join("first.gguf");
    let (log, _) = train(&data, &first, s.clone(), None, None);
    let trained = log.epochs.last().unwrap().val_loss.unwrap();

    // A second run at another learning rate from the first's checkpoint (f32 weights) starts
    // where the first ended: the same validation loss on the same examples, not the fresh one.
    let mut again = s.clone();
    again.lr = 5e-4;
    let ckpt = finetune::checkpoint_path(&first);
    let next = dir.path().join("next.gguf");
    let (log, _) = try_train(&data, &next, again, None, Some(&ckpt), None).unwrap();
    let start = log.initial_val_loss.unwrap();
    assert!(
        (start - trained).abs() < 1e-9,
        "started at {start}, the first run ended at {trained}"
    );
    assert!(
        log.init.as_deref().unwrap().contains("sha256"),
        "{:?}",
        log.init
    );

    // An adapter of another shape is refused, naming it.
    let mut other = s;
    other.rank = 2;
    let e = try_train(
        &data,
        &dir.path().join("x.gguf"),
        other,
        None,
        Some(&ckpt),
        None,
    )
    .expect_err("a rank-4 adapter cannot start a rank-2 run");
    let text = format!("{e:#}");
    assert!(
        text.contains("first.checkpoint.gguf") && text.contains("rank 4"),
        "{text}"
    );
}

#[test]
fn the_shipped_adapter_matches_its_manifest_and_loads() {
    use sha2::Digest;
    let root = common::root();
    let manifest = inteliplan::adapters::llm::Manifest::load(&root.join("models")).unwrap();
    let name = manifest
        .default_adapter
        .clone()
        .expect("models/manifest.toml names a default adapter");
    let adapter = manifest.adapters.iter().find(|a| a.name == name).unwrap();
    let file = manifest.adapter_path(adapter);
    let bytes = std::fs::read(&file).unwrap();
    assert_eq!(bytes.len() as u64, adapter.size_bytes, "{}", file.display());
    let sha: String = sha2::Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(
        sha,
        adapter.sha256,
        "{} is not the file the manifest describes",
        file.display()
    );
    let base = manifest
        .models
        .iter()
        .find(|m| m.name == adapter.base)
        .unwrap();
    assert_eq!(
        adapter.base_sha256, base.sha256,
        "trained on another base model"
    );
    assert!(
        adapter.size_bytes < 8 << 20,
        "the adapter should stay a few MB"
    );
    assert!(root.join("prompts").join(&adapter.prompts).is_file());
    let g = inteliplan::adapters::llm::gguf::Gguf::parse(&bytes, "adapter").unwrap();
    assert_eq!(g.get_str("general.type"), Some("adapter"));
    assert_eq!(
        g.get_str(finetune::PROMPT_SET_KEY),
        Some(adapter.prompts.as_str())
    );
    // The default model picks it up, and llama.cpp loads it.
    let (model, _) = common::embedded_model();
    assert_eq!(
        manifest.default_adapter_for(&model).map(|a| &a.name),
        Some(&name)
    );
    let runtime = LlamaRuntime::start(
        &model,
        RuntimeOptions {
            lora: vec![LoraSpec {
                path: file.clone(),
                scale: 1.0,
            }],
            n_ctx: 512,
            ..RuntimeOptions::default()
        },
    )
    .unwrap();
    assert!(
        runtime.describe().contains("LoRA"),
        "{}",
        runtime.describe()
    );
}

/// The hand-written backward pass that training uses against candle's autograd through the
/// same forward pass: the same loss and the same gradient for every LoRA tensor.
#[test]
fn hand_written_gradients_equal_autograd() {
    use rand::{Rng, SeedableRng};
    let (model, _) = common::embedded_model();
    let base = Base::load(&model).unwrap();
    let targets = finetune::Target::ALL;
    let lora = finetune::Lora::new(&base, &targets, 4, 8.0, 3).unwrap();
    // B is zero at the start; give it values so that every path carries a gradient.
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(11);
    for (_, b) in lora.pairs.values() {
        let (o, r) = b.dims2().unwrap();
        let v: Vec<f32> = (0..o * r).map(|_| rng.random_range(-0.05..0.05)).collect();
        b.set(&candle_core::Tensor::from_vec(v, (o, r), &candle_core::Device::Cpu).unwrap())
            .unwrap();
    }
    let mut pack = finetune::model::Pack::default();
    let one: Vec<u32> = (0..14).map(|i| 2 + 977 * i % 20_000).collect();
    let two: Vec<u32> = (0..9).map(|i| 7 + 1_531 * i % 30_000).collect();
    pack.push(&one, &[10, 11, 12, 13]);
    pack.push(&two, &[6, 7, 8]);
    let tg: Vec<u32> = vec![108, 236743, 2, 5, 900, 17, 3];
    let scale = 1.0 / tg.len() as f64;
    let logits = base.forward_pack(Some(&lora), &pack, None).unwrap();
    let loss = finetune::model::cross_entropy(&logits, &tg).unwrap();
    let auto_loss = loss.to_scalar::<f32>().unwrap() as f64;
    let auto = (loss * scale).unwrap().backward().unwrap();
    let (ours_loss, ours) = base.train_pack(&lora, &pack, &tg, scale, None).unwrap();
    assert!(
        (auto_loss - ours_loss).abs() <= 1e-4 * auto_loss.abs(),
        "{auto_loss} vs {ours_loss}"
    );
    let vars = lora.vars();
    assert_eq!(vars.len(), ours.len());
    let mut worst = 0f32;
    for (v, g) in vars.iter().zip(&ours) {
        let want = auto
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let size = want.iter().fold(0f32, |m, x| m.max(x.abs())).max(1e-6);
        let diff = want
            .iter()
            .zip(&got)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        worst = worst.max(diff / size);
    }
    assert!(worst < 1e-3, "gradients differ by {worst} of their size");
}

/// `bench finetune` (our side; the PyTorch peer is not installed in CI): one step per batch of
/// the slice, and the first step's loss is the base model's on the first batch it hands the
/// peer — the correspondence its side-by-side loss check rests on.
#[test]
fn bench_finetune_trains_the_batches_it_would_hand_the_peer() {
    use inteliplan::front::bench::finetune::{FinetuneBenchArgs, Slice, run};
    let root = common::root();
    let dir = tempfile::tempdir().unwrap();
    let data = generated(dir.path(), 3, 40);
    let (model, _) = common::embedded_model();
    let args = FinetuneBenchArgs {
        root: &root,
        model: &model,
        data: Some(&data),
        examples: 5,
        batch: 2,
        rank: 2,
        alpha: 4.0,
        targets: finetune::Target::parse_list("q,v").unwrap(),
        threads: 2,
        seed: 1,
        json: true,
        vs_peft: None,
    };
    let report = run(&args).unwrap();
    assert_eq!((report.examples, report.steps), (5, 3));
    assert_eq!(report.ours.step_secs.len(), 3);
    assert!(report.peer.is_none());
    assert!(report.ours.tokens_per_sec.is_finite() && report.ours.tokens_per_sec > 0.0);
    // The base weights are dequantised into memory: more than the Q4_K_M file itself.
    let file_mib = std::fs::metadata(&model).unwrap().len() as f64 / (1 << 20) as f64;
    assert!(
        report.ours.peak_rss_mib > file_mib,
        "peak {} MiB",
        report.ours.peak_rss_mib
    );

    let settings = Settings {
        prompts: "finetuned.toml".into(),
        ..Settings::default()
    };
    let slice = Slice::new(&args, &data, &settings).unwrap();
    let first: Vec<_> = slice.batches()[0].iter().map(|e| (*e).clone()).collect();
    let base = Base::load(&model).unwrap();
    let loss = finetune::mean_loss(&base, None, &first, None).unwrap();
    assert!(
        (loss - report.ours.first_loss).abs() < 1e-3,
        "base loss on the first batch {loss}, bench's first step {}",
        report.ours.first_loss
    );
}
