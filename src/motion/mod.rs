//! Motion: the robot's description (`robot`: robot.toml and URDF as a kinematic tree), the reach
//! envelope (`reach`), the kinematics hot path, whole-body inverse kinematics, collision, trajectory
//! optimisation, base paths among furniture, and the reachability graph (R-LGP §IV) that answers
//! feasibility for the agent.
//!
//! Pure and deterministic (every random choice comes from a seed). Kinematics, IK and collision
//! allocate nothing in their inner loops once their scratch buffers exist; the trajectory
//! optimiser keeps its buffers across iterations but builds its residual rows each evaluation.
//! Must not know about skills, prompts or the LLM.

pub mod base;
pub mod collision;
pub mod graph;
pub mod ik;
pub mod kin;
pub mod reach;
pub mod robot;
pub mod traj;
