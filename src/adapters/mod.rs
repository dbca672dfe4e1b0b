//! Adapters: what the agent reaches the outside through — the language model (`llm`), the
//! camera (`vision`), the skills (`bridge`) over the robot seam (`link`) with the simulated home
//! behind it (`sim`) or a ROS 2 robot (`ros2`), and the session recorder (`recording`). Each is a trait with a real
//! implementation and, for tests, a double; none knows what a turn is.

pub mod bridge;
pub mod link;
pub mod llm;
pub mod recording;
pub mod ros2;
pub mod sim;
pub mod vision;
