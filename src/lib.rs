//! inteliplan: talk to a mobile manipulator in plain language.
//!
//! Six layers, one folder each (the orchestration layer is one file); a module uses only its own
//! layer or lower ones. The table of layers is in ARCHITECTURE.md, and `tests/suite/layers.rs`
//! checks every `crate::` path against it.

pub mod adapters;
pub mod agent;
pub mod common;
pub mod domain;
pub mod front;
pub mod motion;

/// Diagnostics to stderr through `tracing`, filtered by `INTELIPLAN_LOG` (default: warnings, and
/// only errors from llama.cpp, whose logs are routed here instead of cluttering the chat).
pub fn init_logging() {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("INTELIPLAN_LOG").unwrap_or_else(|_| {
        EnvFilter::new("warn,llama_cpp_2=error,llama-cpp-2=error,rustdds=off,ros2_client=off")
    });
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

    use crate::domain::feasibility::MotionPlanner;
    use crate::domain::skills::ReachTable;
    use crate::domain::world::World;
    use crate::motion::robot::Robot;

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
