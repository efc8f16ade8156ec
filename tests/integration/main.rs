//! The integration tests, one module per area, in one test binary: one link instead of ten,
//! one GPU context (`common::gpu`) and one pool of test threads across all of them, so a
//! long test of one area overlaps the others instead of running alone at its binary's end.
//! (`tests/fuzz.rs` stays its own binary: `scripts/fuzz.sh` builds it alone in release.)
//! Run one area with a filter: `cargo test --test integration service::`.

mod common;

mod cli;
mod datasets;
mod evo_crosscheck;
mod fit;
mod image_metrics_crosscheck;
mod monocular;
mod rest;
mod run;
mod service;
mod session_log;
mod viewer;
