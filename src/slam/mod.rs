//! The per-session SLAM pipeline (paper §III): tracking, keyframe windows, scale alignment,
//! map expansion, joint optimisation, pruning, and the pose graph that loop closure corrects
//! drift with.

pub mod backfill;
pub mod cut;
pub mod expand;
pub mod frontend;
pub mod keyframe;
pub mod live;
pub mod loop_closure;
pub mod odometry;
pub mod pipeline;
pub mod place;
pub mod pose_graph;
pub mod prune;
pub mod scale;
pub mod sparse_init;
pub mod tracking;
pub mod view;
pub mod warm_up;
pub mod window;
