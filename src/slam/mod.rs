//! The per-session SLAM pipeline (paper §III): tracking, keyframe windows, scale alignment,
//! map expansion, joint optimisation and pruning.

pub mod expand;
pub mod keyframe;
pub mod odometry;
pub mod pipeline;
pub mod prune;
pub mod run;
pub mod scale;
pub mod tracking;
pub mod view;
pub mod window;
