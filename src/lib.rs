//! GeoGS: online 3D Gaussian Splatting SLAM (GeoGS-SLAM) as a library and a service.
//!
//! Modules follow DESIGN.md; data flows frames → `dataset`/service → pipeline → results.

pub mod dataset;
pub mod eval;
pub mod geometry;
pub mod image;
pub mod trajectory;
