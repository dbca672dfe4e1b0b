//! Domain: the world (scene files, continuous and symbolic state), the skills and their
//! preconditions, feasibility from the motion planner, the answer and plan languages with their
//! grammars and validator, and the prompt renderer. Knows no language model, camera or file other
//! than scenes and prompts.

pub mod answer;
pub mod feasibility;
pub mod plan;
pub mod prompt;
pub mod skills;
pub mod world;
