//! `ScriptedModel`: a test double that answers from a list, one answer per prompt. It holds its
//! answers to the same grammar as the real model, so a test cannot script an answer the runtime
//! could never produce. Never offered to users as a model.

use super::{Generation, LanguageModel, LlmError};
use crate::domain::answer::AnswerGrammar;

#[derive(Debug, Clone, Default)]
pub struct ScriptedModel {
    answers: Vec<String>,
    next: usize,
    /// Every prompt it was given, for tests to inspect.
    pub prompts: Vec<String>,
    /// Words of the next answer after which it stops as cancelled.
    cancel_after: Option<usize>,
}

impl ScriptedModel {
    /// Answers are what follows `<robot>:`, e.g. `" go to kitchen table, pick apple."`.
    pub fn new<S: Into<String>>(answers: impl IntoIterator<Item = S>) -> Self {
        Self {
            answers: answers.into_iter().map(Into::into).collect(),
            next: 0,
            prompts: Vec::new(),
            cancel_after: None,
        }
    }

    pub fn remaining(&self) -> usize {
        self.answers.len() - self.next
    }
}

impl LanguageModel for ScriptedModel {
    fn generate(
        &mut self,
        prompt: &str,
        grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        self.prompts.push(prompt.to_string());
        let answer = self
            .answers
            .get(self.next)
            .cloned()
            .ok_or(LlmError::ScriptExhausted(self.next + 1))?;
        self.next += 1;
        if !grammar.accepts(&answer) {
            return Err(LlmError::ScriptOffGrammar(answer));
        }
        // Stream it word by word (a word is its token), as a model would.
        let stop = self.cancel_after.take();
        let mut text = String::new();
        let mut cancelled = false;
        let mut pieces = 0;
        for piece in answer.split_inclusive(' ') {
            if stop.is_some_and(|n| pieces >= n) {
                cancelled = true;
                break;
            }
            on_text(piece);
            text.push_str(piece);
            pieces += 1;
        }
        Ok(Generation {
            generated_tokens: pieces,
            text,
            forced_tokens: 0,
            prompt_tokens: prompt.split_whitespace().count(),
            reused_tokens: 0,
            prefill_secs: 0.0,
            decode_secs: 0.0,
            cancelled,
        })
    }

    fn cancel_after(&mut self, generated_tokens: usize) {
        self.cancel_after = Some(generated_tokens);
    }

    fn describe(&self) -> String {
        format!("scripted test model ({} answers)", self.answers.len())
    }
}
