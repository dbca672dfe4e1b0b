//! Motion: the kinematics hot path, whole-body inverse kinematics, collision, trajectory
//! optimisation and the reachability graph (R-LGP §IV) that answers feasibility for the agent.
//!
//! Pure and deterministic (every random choice comes from a seed); allocation-free in the inner
//! loops once their scratch buffers exist. Must not know about skills, prompts or the LLM.

pub mod collision;
pub mod graph;
pub mod ik;
pub mod kin;
pub mod traj;
