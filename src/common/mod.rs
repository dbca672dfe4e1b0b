//! Common: helpers every layer needs — planar geometry, the user's folders, positions in a
//! file's text. Uses nothing else of the crate.

pub mod geometry;
pub mod paths;
pub mod text;
