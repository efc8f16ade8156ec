//! Geometry in f64: rigid and similarity transforms, pinhole cameras, Umeyama alignment.
//!
//! Conventions (DESIGN.md): OpenCV camera (x right, y down, z forward), pixel centres at +0.5,
//! poses `T_cw` (world→camera) inside the pipeline, quaternions in glam order (x, y, z, w).
//! Tangent vectors are ordered (ρ, θ): translation first, then rotation, as in MonoGS.

mod camera;
mod linalg;
mod se3;
mod sim3;
mod so3;
mod umeyama;

pub use camera::{PinholeIntrinsics, Resolution};
pub use linalg::{svd3, Svd3};
pub use se3::Se3;
pub use sim3::Sim3;
pub use so3::{hat, so3_exp, so3_left_jacobian, so3_left_jacobian_inv, so3_log};
pub use umeyama::{umeyama, Alignment, UmeyamaError};
