//! GeoGS: online 3D Gaussian Splatting SLAM (GeoGS-SLAM) as a library and a service.
//!
//! Modules follow DESIGN.md; data flows frames → `dataset`/service → pipeline → results.

// `!(x > 0.0)` is how this crate rejects NaN along with non-positive values; keep it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod bench;
pub mod config;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod geometry;
pub mod gpu;
pub mod image;
pub mod outputs;
pub mod prior;
pub mod rng;
pub mod run;
pub mod service;
pub mod skips;
pub mod slam;
pub mod splat;
pub mod trajectory;
