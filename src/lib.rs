//! inteliplan: talk to a mobile manipulator in plain language.
//!
//! Layers, top to bottom (a module imports only its own layer or lower ones; see ARCHITECTURE.md):
//! front ends (`cli`, `repl`, `bench`, `picture`, `finetune`) → orchestration (`agent`) → adapters (`llm`, `vision`, `bridge`) →
//! domain (`skills`, `plan`, `prompt`, `world`, `feasibility`) → motion (`robot`, `motion`, `reach`) → `geometry`, `paths`.

pub mod agent;
pub mod answer;
pub mod bench;
pub mod bridge;
pub mod cli;
pub mod dataset;
pub mod eval;
pub mod feasibility;
pub mod finetune;
pub mod geometry;
pub mod llm;
pub mod motion;
pub mod paths;
pub mod picture;
pub mod plan;
pub mod prompt;
pub mod reach;
pub mod recording;
pub mod repl;
pub mod replay;
pub mod robot;
pub mod script;
pub mod skills;
pub mod vision;
pub mod world;

/// Diagnostics to stderr through `tracing`, filtered by `INTELIPLAN_LOG` (default: warnings, and
/// only errors from llama.cpp, whose logs are routed here instead of cluttering the chat).
pub fn init_logging() {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("INTELIPLAN_LOG")
        .unwrap_or_else(|_| EnvFilter::new("warn,llama_cpp_2=error,llama-cpp-2=error"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// Fixtures for the unit tests: the HSR and the home scene from this repository.
#[cfg(test)]
pub(crate) mod testing {
    use std::path::Path;

    use crate::feasibility::MotionPlanner;
    use crate::robot::Robot;
    use crate::skills::ReachTable;
    use crate::world::World;

    pub fn hsr() -> Robot {
        Robot::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("robots/hsr")).unwrap()
    }

    /// The home scene as loaded for the HSR, and the motion planner's reach table for it.
    pub fn home() -> (World, ReachTable) {
        let robot = hsr();
        let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("datasets/scenes/home.toml");
        let world = World::load(&scene, robot.config.base_radius_m).unwrap();
        let table = MotionPlanner::new(&robot, &world, None).table(&world);
        (world, table)
    }
}
