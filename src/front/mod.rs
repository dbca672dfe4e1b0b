//! Front ends: the command line, the chat, benchmarks, fine-tuning, replay, scripted dialogues,
//! evaluation, dataset generation and pictures. The only layer that chooses a model, a robot and
//! a scene, and the only one that prints (the chat prints only through `repl`).

pub mod bench;
pub mod cli;
pub mod dataset;
pub mod eval;
pub mod finetune;
pub mod picture;
pub mod repl;
pub mod replay;
pub mod script;
pub mod session;
