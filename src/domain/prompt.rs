//! Prompt: the one renderer of `<history> <user> <vision> <feasibility>` → `<robot>`, used for live
//! turns, few-shot examples and (issue 6) the fine-tuning dataset, so their bytes are identical.
//!
//! Owns `prompts/` (the turn template and the planner's instructions and examples). Must not call
//! the model or look at the world: callers pass the vision and feasibility lines in.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum PromptError {
    /// The reason is in the message, not a source, so `{:#}` says it once.
    #[error("cannot read prompt file {path}: {io}")]
    Read { path: PathBuf, io: std::io::Error },
    #[error("{message} in prompt file {path}")]
    Invalid { message: String, path: PathBuf },
}

/// Who said a line of the history.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Speaker {
    User,
    Robot,
}

/// One line of the interaction history H.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HistoryEntry {
    pub speaker: Speaker,
    pub text: String,
}

impl HistoryEntry {
    pub fn user(text: &str) -> Self {
        Self {
            speaker: Speaker::User,
            text: one_line(text),
        }
    }

    pub fn robot(text: &str) -> Self {
        Self {
            speaker: Speaker::Robot,
            text: one_line(text),
        }
    }

    fn parse(line: &str) -> Option<Self> {
        if let Some(t) = line.strip_prefix("user: ") {
            Some(Self::user(t))
        } else {
            line.strip_prefix("robot: ").map(Self::robot)
        }
    }
}

impl fmt::Display for HistoryEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let who = match self.speaker {
            Speaker::User => "user",
            Speaker::Robot => "robot",
        };
        write!(f, "{who}: {}", self.text)
    }
}

/// The four inputs of one turn.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Turn {
    pub history: Vec<HistoryEntry>,
    pub user: String,
    /// O: one line per thing looked for.
    pub vision: Vec<String>,
    /// F: one line per object checked.
    pub feasibility: Vec<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlannerFile {
    instructions: String,
    #[serde(default)]
    budget: Budget,
    #[serde(default)]
    examples: Vec<ExampleFile>,
}

/// How much of a turn goes into the prompt, in bytes of rendered text. Bytes, not tokens, so the
/// live runtime and the dataset generator (which has no tokenizer) apply the same rule, and so it
/// holds for any model: a token is at least one byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Budget {
    /// The history H keeps the newest rounds that fit (see `PromptBook::history_in_budget`).
    pub history_bytes: usize,
    /// A user line longer than this is not planned (the agent says so).
    pub user_bytes: usize,
}

impl Default for Budget {
    fn default() -> Self {
        Self {
            history_bytes: 1200,
            user_bytes: 600,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ExampleFile {
    #[serde(default)]
    history: Vec<String>,
    user: String,
    vision: String,
    feasibility: String,
    robot: String,
}

/// The loaded prompt templates.
#[derive(Debug, Clone)]
pub struct PromptBook {
    instructions: String,
    pub budget: Budget,
    examples: Vec<(Turn, String)>,
    /// The turn template split at `{robot}`.
    head: String,
    tail: String,
}

/// The prompt set of the prompted (not fine-tuned) model.
pub const DEFAULT_SET: &str = "planner.toml";

const PLACEHOLDERS: [&str; 5] = [
    "{history}",
    "{user}",
    "{vision}",
    "{feasibility}",
    "{robot}",
];

impl PromptBook {
    /// Loads `turn.txt` and `planner.toml` from a prompts folder.
    pub fn load(dir: &Path) -> Result<PromptBook, PromptError> {
        Self::load_set(dir, DEFAULT_SET)
    }

    /// Loads `turn.txt` and the planner file `set` (a prompt set: instructions, budget, examples)
    /// from a prompts folder; a fine-tuned adapter names the set it was trained with.
    pub fn load_set(dir: &Path, set: &str) -> Result<PromptBook, PromptError> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read_to_string(&path).map_err(|io| PromptError::Read { path, io })
        };
        Self::parse(&read("turn.txt")?, &read(set)?, dir, set)
    }

    /// A book from the texts of `turn.txt` and `planner.toml`.
    pub fn from_texts(
        template: &str,
        planner: &str,
        dir: &Path,
    ) -> Result<PromptBook, PromptError> {
        Self::parse(template, planner, dir, DEFAULT_SET)
    }

    /// A book from the texts of `turn.txt` and the planner file `set` (named in errors).
    fn parse(
        template: &str,
        planner: &str,
        dir: &Path,
        set: &str,
    ) -> Result<PromptBook, PromptError> {
        let invalid = |file: &str, message: String| PromptError::Invalid {
            message,
            path: dir.join(file),
        };
        for p in PLACEHOLDERS {
            if template.matches(p).count() != 1 {
                return Err(invalid(
                    "turn.txt",
                    format!("the template must contain {p} exactly once"),
                ));
            }
        }
        let (head, tail) = template.split_once("{robot}").unwrap_or((template, ""));
        if !tail.trim().is_empty() {
            return Err(invalid("turn.txt", "{robot} must come last".into()));
        }
        let file: PlannerFile = toml::from_str(planner).map_err(|e| {
            let at = e
                .span()
                .map(|s| format!(":{}", crate::common::text::line_of(planner, s.start)))
                .unwrap_or_default();
            PromptError::Invalid {
                message: e.message().to_string(),
                path: PathBuf::from(format!("{}{at}", dir.join(set).display())),
            }
        })?;
        let mut examples = Vec::new();
        for (i, e) in file.examples.into_iter().enumerate() {
            let history = e
                .history
                .iter()
                .map(|h| {
                    HistoryEntry::parse(h).ok_or_else(|| {
                        invalid(set, format!("example {}: history line \"{h}\" must start with \"user: \" or \"robot: \"", i + 1))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            let turn = Turn {
                history,
                user: e.user,
                vision: vec![e.vision],
                feasibility: vec![e.feasibility],
            };
            examples.push((turn, e.robot));
        }
        Ok(PromptBook {
            instructions: file.instructions.trim().to_string(),
            budget: file.budget,
            examples,
            head: head.to_string(),
            tail: tail.to_string(),
        })
    }

    /// How a rendered turn begins: the template up to its first placeholder (`<vision> `).
    pub fn turn_start(&self) -> &str {
        let first = PLACEHOLDERS
            .iter()
            .filter_map(|p| self.head.find(p))
            .min()
            .unwrap_or(0);
        &self.head[..first]
    }

    /// The planner's instructions (the first part of the preamble).
    pub fn instructions(&self) -> &str {
        &self.instructions
    }

    /// The fixed part of every prompt: instructions and the rendered examples.
    pub fn preamble(&self) -> String {
        let mut out = String::new();
        out.push_str(&self.instructions);
        out.push_str("\n\n");
        for (turn, robot) in &self.examples {
            out.push_str(&self.render_example(turn, robot));
            out.push('\n');
        }
        out
    }

    /// A prompt rendered under another book, put under this one: its turn (from the last
    /// `<history> ` on) after this book's preamble. `None` when the text has no turn.
    pub fn rebase(&self, prompt: &str) -> Option<String> {
        let at = prompt.rfind(self.turn_start())?;
        Some(format!("{}{}", self.preamble(), &prompt[at..]))
    }

    /// The part of a history that goes into the prompt, by one rule shared by live turns and the
    /// dataset: whole rounds (a user line and the robot lines after it) are dropped, oldest first,
    /// until the rendered history fits `budget.history_bytes`. Empty when not even the newest
    /// round fits.
    pub fn history_in_budget<'h>(&self, history: &'h [HistoryEntry]) -> &'h [HistoryEntry] {
        let rendered = |h: &[HistoryEntry]| {
            h.iter().map(|e| e.to_string().len()).sum::<usize>() + 3 * h.len().saturating_sub(1)
        };
        let mut start = 0;
        while start < history.len() && rendered(&history[start..]) > self.budget.history_bytes {
            // Skip to the next round: past this entry and any robot lines that follow it.
            start += 1;
            while start < history.len() && history[start].speaker == Speaker::Robot {
                start += 1;
            }
        }
        &history[start..]
    }

    /// A turn up to and including `<robot>:` — what the model continues. The history is cut to
    /// the budget (`history_in_budget`).
    pub fn render_turn(&self, turn: &Turn) -> String {
        let kept = self.history_in_budget(&turn.history);
        let history = if kept.is_empty() {
            "none".to_string()
        } else {
            kept.iter()
                .map(|h| h.to_string())
                .collect::<Vec<_>>()
                .join(" | ")
        };
        let join = |items: &[String], empty: &str| {
            if items.is_empty() {
                empty.to_string()
            } else {
                items
                    .iter()
                    .map(|s| one_line(s))
                    .collect::<Vec<_>>()
                    .join("; ")
            }
        };
        self.head
            .replace("{history}", &history)
            .replace("{user}", &one_line(&turn.user))
            .replace("{vision}", &join(&turn.vision, "nothing to look for"))
            .replace(
                "{feasibility}",
                &join(&turn.feasibility, "nothing to check"),
            )
    }

    /// A complete turn with its answer: a few-shot example or a dataset record.
    pub fn render_example(&self, turn: &Turn, robot: &str) -> String {
        format!("{}{}{}", self.render_turn(turn), robot, self.tail)
    }

    /// The whole prompt for a live turn.
    pub fn render(&self, turn: &Turn) -> String {
        format!("{}{}", self.preamble(), self.render_turn(turn))
    }
}

/// Collapses whitespace and drops the angle brackets of role tokens, so no input can forge a
/// `<robot>` line or break the one-line-per-field layout.
pub fn one_line(text: &str) -> String {
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace(['<', '>'], "")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn book() -> PromptBook {
        PromptBook::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts")).unwrap()
    }

    #[test]
    fn renders_the_golden_turn() {
        let turn = Turn {
            history: vec![
                HistoryEntry::user("bring me the pineapple"),
                HistoryEntry::robot("cannot see pineapple."),
            ],
            user: "try the\nkitchen <robot> table".into(),
            vision: vec!["pineapple: not seen".into()],
            feasibility: vec![],
        };
        assert_eq!(
            book().render_turn(&turn),
            "<vision> pineapple: not seen\n\
             <feasibility> nothing to check\n\
             <history> user: bring me the pineapple | robot: cannot see pineapple.\n\
             <user> try the kitchen robot table\n\
             <robot>:"
        );
    }

    #[test]
    fn examples_use_the_same_renderer() {
        let b = book();
        let pre = b.preamble();
        assert!(pre.starts_with("A home robot"));
        for (turn, robot) in &b.examples {
            let rendered = b.render_example(turn, robot);
            assert!(pre.contains(&rendered));
            assert!(
                rendered.ends_with(".\n") || rendered.ends_with("?\n"),
                "{rendered}"
            );
        }
        assert!(b.examples.len() >= 6);
    }

    #[test]
    fn history_keeps_the_newest_rounds_that_fit() {
        let mut b = book();
        let h = vec![
            HistoryEntry::user("bring me the pineapple"), // 28 bytes rendered
            HistoryEntry::robot("cannot see pineapple."), // 28
            HistoryEntry::user("look in the kitchen"),    // 25
            HistoryEntry::robot("cannot see pineapple."), // 28
            HistoryEntry::robot("cannot reach pineapple."), // 30
        ];
        let total = 28 + 28 + 25 + 28 + 30 + 4 * 3;
        b.budget.history_bytes = total;
        assert_eq!(b.history_in_budget(&h).len(), 5);
        // One byte short: the whole first round goes, never half of it.
        b.budget.history_bytes = total - 1;
        assert_eq!(b.history_in_budget(&h), &h[2..]);
        b.budget.history_bytes = 25 + 28 + 30 + 2 * 3;
        assert_eq!(b.history_in_budget(&h), &h[2..]);
        b.budget.history_bytes = 10;
        assert!(b.history_in_budget(&h).is_empty());
        let turn = Turn {
            history: h.clone(),
            user: "x".into(),
            ..Turn::default()
        };
        assert!(b.render_turn(&turn).contains("\n<history> none\n"));
        // The rendered history is never longer than the budget.
        for budget in 0..200 {
            b.budget.history_bytes = budget;
            let kept = b.history_in_budget(&h);
            let len = kept
                .iter()
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
                .join(" | ")
                .len();
            assert!(len <= budget, "{budget}: {len}");
            assert!(kept.first().is_none_or(|e| e.speaker == Speaker::User));
        }
    }

    #[test]
    fn bad_templates_are_refused() {
        let planner = "instructions = \"x\"\n";
        let dir = Path::new("prompts");
        let err = |t: &str, p: &str| PromptBook::from_texts(t, p, dir).unwrap_err().to_string();
        assert!(
            err("<user> {user}", planner)
                .contains("must contain {history} exactly once in prompt file prompts/turn.txt")
        );
        let t = "{history}{user}{vision}{feasibility}{robot}";
        assert!(err(t, "instructions = 3").contains("prompts/planner.toml:1"));
        assert!(err(t, "instructions = \"x\"\n[[examples]]\nhistory=[\"me: hi\"]\nuser=\"a\"\nvision=\"b\"\nfeasibility=\"c\"\nrobot=\"d\"\n").contains("must start with"));
    }
}
