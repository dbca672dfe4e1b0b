//! inteliplan: talk to a mobile manipulator in plain language.
//!
//! Layers, top to bottom (a module imports only its own layer or lower ones; see ARCHITECTURE.md):
//! front ends (`cli`, `repl`) → orchestration (`agent`) → adapters (`llm`, `vision`, `bridge`) →
//! domain (`skills`, `plan`, `prompt`, `world`) → motion (`robot`, `reach`) → `geometry`.

pub mod agent;
pub mod bridge;
pub mod cli;
pub mod geometry;
pub mod llm;
pub mod plan;
pub mod prompt;
pub mod reach;
pub mod repl;
pub mod robot;
pub mod skills;
pub mod vision;
pub mod world;

/// Diagnostics to stderr through `tracing`, filtered by `INTELIPLAN_LOG` (default: warnings, and
/// only errors from llama.cpp, whose logs are routed here instead of cluttering the chat).
pub fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("INTELIPLAN_LOG")
        .unwrap_or_else(|_| EnvFilter::new("warn,llama_cpp_2=error,llama-cpp-2=error"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
    llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
}
