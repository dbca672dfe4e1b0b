//! `GrammarWalker`: a test double that answers with a uniformly random walk through each turn's
//! grammar, so every answer is one the real model could give (good plans and bad ones).
#![allow(dead_code)]

use inteliplan::adapters::llm::{Generation, LanguageModel, LlmError};
use inteliplan::domain::answer::AnswerGrammar;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

/// Test double: a uniformly random walk through the grammar, one byte at a time.
pub struct GrammarWalker {
    pub rng: Pcg64Mcg,
    pub answers: usize,
}

impl GrammarWalker {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Pcg64Mcg::seed_from_u64(seed),
            answers: 0,
        }
    }
}

impl LanguageModel for GrammarWalker {
    fn generate(
        &mut self,
        _prompt: &str,
        grammar: &AnswerGrammar,
        on_text: &mut dyn FnMut(&str),
    ) -> Result<Generation, LlmError> {
        let mut state = grammar.start();
        let mut text = Vec::new();
        while !grammar.is_complete(state) {
            let next: Vec<(u8, _)> = (0u8..128)
                .filter_map(|b| grammar.advance(state, &[b]).map(|s| (b, s)))
                .collect();
            if next.is_empty() || text.len() > 2000 {
                return Err(LlmError::DeadEnd(String::from_utf8_lossy(&text).into()));
            }
            let (b, s) = next[self.rng.random_range(0..next.len())];
            text.push(b);
            state = s;
        }
        self.answers += 1;
        let text = String::from_utf8(text).expect("the grammar is ASCII");
        on_text(&text);
        Ok(Generation {
            generated_tokens: text.len(),
            ..Generation::untimed(text, 0)
        })
    }

    fn describe(&self) -> String {
        "random grammar walk (test double)".into()
    }
}
