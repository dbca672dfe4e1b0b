//! `--lora` on the real embedded model: adapters written here (a test fixture: random low-rank
//! updates of Gemma 3's attention and MLP weights, in llama.cpp's adapter format) are loaded by
//! llama.cpp; a zero update changes nothing, a strong one changes the answer, two adapters
//! combined equal one at the summed scale, and wrong files get errors that name them.

use crate::common;

use std::path::{Path, PathBuf};

use crate::common::{Recorder, agent};
use inteliplan::adapters::llm::gguf::{Gguf, Tensor, Value};
use inteliplan::adapters::llm::{LanguageModel, LlamaRuntime, LoraSpec, Mode, RuntimeOptions};
use inteliplan::domain::answer::AnswerGrammar;
use inteliplan::front::bench::Recording;

fn model_path() -> PathBuf {
    common::embedded_model().0
}

fn start(lora: &[(&Path, f32)]) -> Result<LlamaRuntime, String> {
    let options = RuntimeOptions {
        format: Some(inteliplan::adapters::llm::PromptFormat::Raw),
        lora: lora
            .iter()
            .map(|(p, s)| LoraSpec {
                path: p.to_path_buf(),
                scale: *s,
            })
            .collect(),
        ..RuntimeOptions::default()
    };
    LlamaRuntime::start(&model_path(), options).map_err(|e| e.to_string())
}

/// A rank-4 adapter on the first layers' q and up projections; `b_size` scales B (0: no change).
fn write_adapter(dir: &Path, name: &str, b_size: f32, arch: &str) -> PathBuf {
    let model = Gguf::read(&model_path()).unwrap();
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let mut random = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
    };
    let rank = 4u64;
    let mut tensors = Vec::new();
    for t in model.tensors.iter().filter(|t| {
        (t.name.ends_with("attn_q.weight") || t.name.ends_with("ffn_up.weight"))
            && ["blk.0.", "blk.1.", "blk.2."]
                .iter()
                .any(|b| t.name.starts_with(b))
    }) {
        let (n_in, n_out) = (t.dims[0], t.dims[1]);
        let a: Vec<f32> = (0..n_in * rank).map(|_| random() * 0.1).collect();
        let b: Vec<f32> = (0..rank * n_out).map(|_| random() * b_size).collect();
        tensors.push(Tensor::from_f32(
            &format!("{}.lora_a", t.name),
            vec![n_in, rank],
            &a,
        ));
        tensors.push(Tensor::from_f32(
            &format!("{}.lora_b", t.name),
            vec![rank, n_out],
            &b,
        ));
    }
    let g = Gguf {
        metadata: vec![
            ("general.architecture".into(), Value::Str(arch.into())),
            ("general.type".into(), Value::Str("adapter".into())),
            ("adapter.type".into(), Value::Str("lora".into())),
            ("adapter.lora.alpha".into(), Value::F32(8.0)),
        ],
        tensors,
    };
    let path = dir.join(name);
    std::fs::write(&path, g.to_bytes()).unwrap();
    path
}

/// One planner prompt and its grammar, as the agent builds them.
fn recorded_turn() -> (String, AnswerGrammar) {
    let mut a = agent(Recording::new(start(&[]).unwrap()));
    a.handle("bring me the apple", &mut Recorder::default())
        .unwrap();
    a.model_mut().take_turns().remove(0)
}

/// The turn's last lines (the few-shot block is left out to keep the test quick).
fn short_prompt(turn: &(String, AnswerGrammar)) -> String {
    let start = turn.0.rfind("<vision>").unwrap();
    format!(
        "{}{}",
        &turn.0[..turn.0.find("\n\n").unwrap()],
        &turn.0[start..]
    )
}

/// 24 tokens of unconstrained greedy continuation of the short prompt: sensitive to any change
/// of the weights.
fn continuation(runtime: &mut LlamaRuntime, turn: &(String, AnswerGrammar)) -> String {
    runtime.mode = Mode::Free { tokens: 24 };
    runtime
        .generate(&short_prompt(turn), &turn.1, &mut |_| {})
        .unwrap()
        .text
}

/// The log-probabilities of the token after the short prompt and `then`, over the whole
/// vocabulary.
fn next_logprobs(runtime: &LlamaRuntime, turn: &(String, AnswerGrammar), then: &str) -> Vec<f32> {
    let tokens = runtime
        .tokenize(vec![format!("{}{then}", short_prompt(turn))], true)
        .unwrap()
        .remove(0);
    runtime.score(tokens, 1).unwrap().logprobs.remove(0)
}

/// The largest difference between two log-probability vectors over the tokens either gives at
/// least 1e-4.
fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .filter(|(x, y)| x.max(**y) > (1e-4f32).ln())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn adapters_load_and_combine() {
    let dir = tempfile::tempdir().unwrap();
    let zero = write_adapter(dir.path(), "zero.gguf", 0.0, "gemma3");
    let strong = write_adapter(dir.path(), "strong.gguf", 0.05, "gemma3");
    let turn = recorded_turn();

    let base = continuation(&mut start(&[]).unwrap(), &turn);
    let mut with_zero = start(&[(&zero, 1.0)]).unwrap();
    assert!(
        with_zero.describe().contains("LoRA zero.gguf×1"),
        "{}",
        with_zero.describe()
    );
    assert_eq!(
        continuation(&mut with_zero, &turn),
        base,
        "a zero update changed the output"
    );
    drop(with_zero);

    let twice = continuation(&mut start(&[(&strong, 2.0)]).unwrap(), &turn);
    assert_ne!(twice, base, "a strong adapter did not change the output");
    println!("base: {base:?}\nLoRA×2: {twice:?}");
    // Two adapters are combined into one: strong×1 + strong×1 is strong×2 up to float rounding,
    // and the zero one adds nothing. Compared on the next token's log-probabilities (greedy text
    // can flip at a near-tie under rounding): far closer to strong×2 than strong×2 is to the base.
    let combined = start(&[(&strong, 1.0), (&strong, 1.0), (&zero, 5.0)]).unwrap();
    let strong_twice = start(&[(&strong, 2.0)]).unwrap();
    let plain = start(&[]).unwrap();
    // At four points along strong×2's own continuation, the same text for all three.
    let (mut rounding, mut effect) = (0.0f32, 0.0f32);
    for cut in [0, twice.len() / 4, twice.len() / 2, 3 * twice.len() / 4] {
        let then = &twice[..twice.floor_char_boundary(cut)];
        let (c, t, b) = (
            next_logprobs(&combined, &turn, then),
            next_logprobs(&strong_twice, &turn, then),
            next_logprobs(&plain, &turn, then),
        );
        rounding = rounding.max(largest_difference(&c, &t));
        effect = effect.max(largest_difference(&t, &b));
    }
    println!("combined vs strong×2: {rounding:.4} nats; strong×2 vs base: {effect:.4} nats");
    assert!(
        rounding < 0.05 && effect > 20.0 * rounding,
        "combined vs strong×2 {rounding}, strong×2 vs base {effect}"
    );
    // A scale of 0 switches an adapter off.
    assert_eq!(
        continuation(&mut start(&[(&strong, 0.0)]).unwrap(), &turn),
        base
    );
}

#[test]
fn wrong_adapter_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.gguf");
    let err = start(&[(&missing, 1.0)]).unwrap_err();
    assert!(
        err.contains("missing.gguf") && err.contains("cannot read"),
        "{err}"
    );

    let text = dir.path().join("notes.txt");
    std::fs::write(&text, "not an adapter").unwrap();
    let err = start(&[(&text, 1.0)]).unwrap_err();
    assert!(err.contains("notes.txt is not a GGUF file"), "{err}");

    let err = start(&[(&model_path(), 1.0)]).unwrap_err();
    assert!(err.contains("general.type is \"model\""), "{err}");

    let llama = write_adapter(dir.path(), "llama.gguf", 0.1, "llama");
    let err = start(&[(&llama, 1.0)]).unwrap_err();
    assert!(
        err.contains("llama.gguf") && err.contains("architecture llama"),
        "{err}"
    );

    // Right architecture, wrong shapes (as from a different size of the same family).
    let mut g = Gguf::read(&write_adapter(dir.path(), "ok.gguf", 0.1, "gemma3")).unwrap();
    g.tensors[0].dims[0] += 1;
    g.tensors[0].data.extend_from_slice(&[0; 16]);
    let bad = dir.path().join("shapes.gguf");
    std::fs::write(&bad, g.to_bytes()).unwrap();
    let err = start(&[(&bad, 1.0)]).unwrap_err();
    assert!(
        err.contains("shapes.gguf") && err.contains("could not load"),
        "{err}"
    );
}
