//! LLM: the `LanguageModel` trait, the real llama.cpp runtime, and the scripted test double.
//!
//! Every answer is generated under the turn's `AnswerGrammar`, so it always parses. The runtime is
//! one worker thread that owns the llama.cpp backend, model and context; the rest of the program
//! talks to it over channels. Greedy decoding (plans must repeat); the seed is recorded. Must not
//! print: tokens go to the caller's callback, llama.cpp's logs go to `tracing`.

pub mod cpu;
pub mod gguf;
mod llama;
pub mod lora;
mod manifest;
pub mod prefix;
mod scripted;

pub use llama::{
    LlamaRuntime, Loading, Mode, RuntimeOptions, Scored, Throughput, Warmth, check_model_file,
    physical_cores,
};
pub use lora::LoraSpec;
pub use manifest::{AdapterEntry, Manifest, ModelEntry, sha256_file, verify_sha256};
pub use scripted::ScriptedModel;

use crate::domain::answer::AnswerGrammar;

/// How the rendered prompt is given to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PromptFormat {
    /// A base model continues the text as is.
    Raw,
    /// An instruct model: the prompt becomes a user message in the model's own chat template.
    Chat,
}

/// One finished answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// The text after `<robot>:`, as generated.
    pub text: String,
    pub generated_tokens: usize,
    /// Of `generated_tokens`, those the grammar forced: appended without sampling.
    pub forced_tokens: usize,
    pub prompt_tokens: usize,
    /// Prompt tokens whose state was reused from the previous turn (not evaluated again).
    pub reused_tokens: usize,
    pub prefill_secs: f64,
    pub decode_secs: f64,
    /// Ctrl-C stopped it; `text` is what came before.
    pub cancelled: bool,
}

impl Generation {
    /// An answer that took no model time (test doubles, the dataset's intended answers).
    pub fn untimed(text: String, prompt_tokens: usize) -> Self {
        Generation {
            text,
            generated_tokens: 0,
            forced_tokens: 0,
            prompt_tokens,
            reused_tokens: 0,
            prefill_secs: 0.0,
            decode_secs: 0.0,
            cancelled: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LlmError {
    #[error("{0}")]
    ModelFile(String),
    #[error("llama.cpp could not load {path}: {message}")]
    Load { path: String, message: String },
    /// llama.cpp itself could not start (its CPU module: `llm::cpu`).
    #[error("{0}")]
    Backend(String),
    #[error("the prompt is {tokens} tokens, more than the context of {n_ctx}")]
    PromptTooLong { tokens: usize, n_ctx: u32 },
    #[error("llama.cpp failed while generating: {0}")]
    Decode(String),
    #[error("no token of the vocabulary can continue the answer \"{0}\"")]
    DeadEnd(String),
    #[error("the answer did not finish within {0} tokens")]
    TooLong(usize),
    #[error("the model worker stopped")]
    WorkerGone,
    #[error("the scripted model has no answer left for prompt {0}")]
    ScriptExhausted(usize),
    #[error("the scripted answer \"{0}\" is outside this turn's grammar")]
    ScriptOffGrammar(String),
}

/// Something that answers a prompt under a grammar, streaming text as it goes.
pub trait LanguageModel {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError>;

    /// A short description for `/help` and recordings (model file, sha, seed).
    fn describe(&self) -> String;

    /// The prompt prefix every turn will share (instructions, few-shot examples): evaluation
    /// starts now so the first answer does not pay for it, and it is the only evaluated state a
    /// model with a cache reuses between prompts (so an answer never depends on the turns before
    /// it). The agent calls it when it is made. Returns at once; a model without a cache ignores it.
    fn warm_up(&mut self, _prefix: &str) {}

    /// Makes the next `generate` stop as a cancelled one does at its first cancellation point
    /// with at least `generated_tokens` tokens of answer: how a replay reproduces a turn the
    /// person cancelled (the same tokens, at the same point). A model that is never cancelled
    /// (the planner's oracle) ignores it.
    fn cancel_after(&mut self, _generated_tokens: usize) {}
}
