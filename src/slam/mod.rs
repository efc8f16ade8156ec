//! The per-session SLAM pipeline (paper §III). So far: scale alignment between windows.

pub mod scale;
