//! The integration tests, one binary (each module was a binary of its own; one binary links
//! llama.cpp once). `cargo test --release --test suite MODULE` runs one module's tests, e.g.
//! `--test suite killed_sessions`.

mod common;

mod belief;
mod dataset;
mod dialogue_scripts;
mod dialogues;
mod eval;
mod finetune;
mod fk_reference;
mod grammar_property;
mod ik_round_trip;
mod killed_sessions;
mod layers;
mod loader_fuzz;
mod lora;
mod real_model;
mod recording;
mod repl;
mod repl_fuzz;
mod ros2;
mod skills_motion;
mod traj_clarabel;
