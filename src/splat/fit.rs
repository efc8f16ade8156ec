//! Fitting a Gaussian map to one image from a fixed camera (`geogs fit`): the smallest
//! end-to-end use of the rasterizer, losses and Adam, and a check that they converge.

use std::sync::Arc;
use std::time::Instant;

use ::image::RgbImage;

use crate::eval::image_metrics::{psnr, ssim, ImageF64};
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{GpuContext, GpuError};
use crate::image::DepthImage;

use super::loss::{LossWeights, Target};
use super::map::{Gaussian, GaussianMap};
use super::optim::LearningRates;
use super::raster::Camera;
use super::train::{Trainer, View};

/// Deterministic xorshift for sampling (no RNG dependency, reproducible runs).
struct XorShift(u64);

impl XorShift {
    fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }
    fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// `n` Gaussians at random pixels of the image with valid depth (none if there is none), in the camera frame of
/// `T_cw = identity`: colour from the pixel, position by unprojection, an isotropic size of
/// about one sample spacing (√(HW/n) pixels at that depth), opacity 0.5.
/// Panics if `depth` and `rgb` differ in size.
pub fn init_from_rgbd(
    rgb: &RgbImage,
    depth: &DepthImage,
    k: &PinholeIntrinsics,
    n: usize,
    seed: u64,
) -> Vec<Gaussian> {
    let (w, h) = rgb.dimensions();
    assert_eq!(
        (depth.width, depth.height),
        (w, h),
        "depth and colour sizes differ"
    );
    let valid: Vec<u32> = (0..w * h)
        .filter(|&p| depth.data[p as usize] > 0.0 && depth.data[p as usize].is_finite())
        .collect();
    if valid.is_empty() || n == 0 {
        return Vec::new();
    }
    let mut rng = XorShift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let spacing_px = ((w * h) as f32 / n as f32).sqrt();
    (0..n)
        .map(|_| {
            let p = valid[(rng.next_u64() % valid.len() as u64) as usize];
            let (x, y) = (p % w, p / w);
            let z = depth.data[p as usize];
            let u = x as f32 + rng.next_f32();
            let v = y as f32 + rng.next_f32();
            let pc = k.unproject(glam::DVec2::new(u as f64, v as f64), z as f64);
            let px = rgb.get_pixel(x, y);
            let s = (0.5 * spacing_px * z / k.fx as f32).max(1e-6).ln();
            Gaussian {
                mean: pc.as_vec3().to_array(),
                log_scale: [s; 3],
                rotation: [0.0, 0.0, 0.0, 1.0],
                color: [
                    px[0] as f32 / 255.0,
                    px[1] as f32 / 255.0,
                    px[2] as f32 / 255.0,
                ],
                opacity_logit: 0.0,
            }
        })
        .collect()
}

#[derive(Clone, Debug)]
pub struct FitOptions {
    pub iterations: usize,
    pub gaussians: usize,
    pub weights: LossWeights,
    pub lr: LearningRates,
    /// Pyramid levels; the coarsest is used for the first tenth of the iterations per level.
    pub levels: usize,
    pub seed: u64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            iterations: 500,
            gaussians: 30_000,
            weights: LossWeights::default(),
            // Faster than the SLAM defaults: one view, a fixed camera, and few iterations.
            lr: LearningRates {
                mean: 2e-4,
                log_scale: 1e-2,
                rotation: 2e-3,
                color: 1e-2,
                opacity: 5e-2,
            },
            levels: 2,
            seed: 7,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct FitReport {
    pub psnr: f64,
    pub ssim: f64,
    pub gaussians: usize,
    pub ms_per_iter: f64,
    pub iterations: usize,
    pub final_loss: f32,
    pub adapter: String,
}

/// The result of a fit: the report, the map's Gaussians and the final render (RGB planes).
pub struct Fit {
    pub report: FitReport,
    pub gaussians: Vec<Gaussian>,
    pub render: RgbImage,
}

/// Fits `opts.gaussians` Gaussians to `rgb` seen by camera `k` at the origin, using `depth`
/// for initialisation and the geometric term; `on_step(done, total)` follows the steps.
pub fn fit_image(
    ctx: Arc<GpuContext>,
    rgb: &RgbImage,
    depth: &DepthImage,
    k: &PinholeIntrinsics,
    use_depth_loss: bool,
    opts: &FitOptions,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Fit, GpuError> {
    let gaussians = init_from_rgbd(rgb, depth, k, opts.gaussians, opts.seed);
    let mut map = GaussianMap::new(ctx.clone(), gaussians.len() as u32);
    map.add(&gaussians, 0);
    let mut trainer = Trainer::new(ctx.clone(), opts.lr);
    let target = Target::upload(&ctx, rgb, Some(depth))?;
    let pyramid = trainer.pyramid(target, opts.levels)?;
    let camera = Camera {
        t_cw: Se3::IDENTITY,
        intrinsics: *k,
        background: [0.0; 3],
    };
    let mut views = vec![View::new(camera, pyramid)];
    let mut weights = opts.weights;
    if !use_depth_loss {
        weights.depth = 0.0;
    }
    let coarse_iters = opts.iterations / 10;
    let start = Instant::now();
    let mut last_loss = f32::NAN;
    for it in 0..opts.iterations {
        let level = (opts.levels.saturating_sub(1)).saturating_sub(it / coarse_iters.max(1));
        let stats = trainer.step(&map, &mut views, level, &weights)?;
        last_loss = stats.losses[0];
        on_step(it + 1, opts.iterations);
    }
    ctx.wait()?;
    let ms_per_iter = start.elapsed().as_secs_f64() * 1e3 / opts.iterations.max(1) as f64;

    let fwd = trainer.raster.forward(&map, &views[0].camera)?;
    let planes = fwd.read(&ctx)?;
    let (w, h) = rgb.dimensions();
    let hw = (w * h) as usize;
    let est = ImageF64::new(
        w as usize,
        h as usize,
        3,
        planes[..3 * hw]
            .iter()
            .map(|v| v.clamp(0.0, 1.0) as f64)
            .collect(),
    )
    .expect("render size");
    let reference = ImageF64::from_rgb8(rgb);
    let render = RgbImage::from_fn(w, h, |x, y| {
        let p = (y * w + x) as usize;
        ::image::Rgb(std::array::from_fn(|c| {
            (planes[c * hw + p].clamp(0.0, 1.0) * 255.0).round() as u8
        }))
    });
    let report = FitReport {
        psnr: psnr(&reference, &est),
        ssim: ssim(&reference, &est).unwrap_or(f64::NAN),
        gaussians: map.len(),
        ms_per_iter,
        iterations: opts.iterations,
        final_loss: last_loss,
        adapter: ctx.adapter_name(),
    };
    Ok(Fit {
        report,
        gaussians: map.read()?,
        render,
    })
}
