//! Evaluation with the standard definitions: ATE/RPE as evo computes them, PSNR and SSIM as
//! scikit-image computes them, so numbers are comparable with published tables.

pub mod ate;
pub mod image_metrics;
pub mod lpips;
