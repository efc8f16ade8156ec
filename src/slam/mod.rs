//! The per-session SLAM pipeline (paper §III). So far: keyframe windows and the scale alignment
//! between them.

pub mod expand;
pub mod pipeline;
pub mod prune;
pub mod run;
pub mod scale;
pub mod tracking;
pub mod window;
