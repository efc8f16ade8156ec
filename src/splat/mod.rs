//! Gaussian splatting: the map, the differentiable rasterizer, losses, Adam, and the f64 CPU
//! reference that the GPU kernels are tested against.

pub mod exposure;
pub mod far;
pub mod far_gpu;
pub mod fit;
pub mod loss;
pub mod map;
pub mod optim;
pub mod ply;
pub mod raster;
pub mod reference;
pub mod train;

pub use map::{Gaussian, GaussianMap, NUM_PARAMS};
pub use raster::{Camera, Rasterizer, RenderOutput};

#[cfg(test)]
pub(crate) mod tests;
