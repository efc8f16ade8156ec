//! Map expansion by direct primitive sampling (paper §III-C, after the on-the-fly NVS sampler):
//! the placement probability P = clamp(8·(DoG(image) + DoG(depth) − DoG(render))) (image::dog,
//! on the GPU) decides where a keyframe spawns Gaussians; colour comes from the pixel, position
//! from the unprojected prior depth, scale from the distance and focal length.

use std::sync::Arc;

use ::image::RgbImage;
use glam::DVec2;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{GpuContext, GpuError};
use crate::image::dog::DogStage;
use crate::image::DepthImage;
use crate::splat::loss::Target;
use crate::splat::raster::{Camera, Rasterizer, NO_GAUSSIAN};
use crate::splat::{Gaussian, GaussianMap};

pub use crate::config::ExpandParams;

/// What the sampler needs of the current map's render from the keyframe's pose.
pub struct RenderedView<'a> {
    /// Σ zᵢαᵢTᵢ per pixel (the rasterizer's depth plane).
    pub depth: &'a [f32],
    pub alpha: &'a [f32],
}

/// Stateless hash → uniform [0, 1): the same keyframe always samples the same pixels.
fn uniform(seed: u64, i: u64) -> f32 {
    let mut x = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    x ^= x >> 30;
    x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^= x >> 31;
    (x >> 40) as f32 / (1u64 << 24) as f32
}

/// The sampler's seed for `keyframe` in a run seeded `run_seed` ([`ExpandParams::seed`]):
/// the keyframe's index for seed 0, mixed with the run's otherwise.
pub fn keyframe_seed(run_seed: u64, keyframe: u32) -> u64 {
    match run_seed {
        0 => keyframe as u64,
        s => (keyframe as u64) ^ s.wrapping_mul(0xD6E8_FEB8_6659_FD93).rotate_left(29),
    }
}

/// New Gaussians where `uniform < P` at pixels with valid prior depth that the map does not
/// already cover in front of them. The size is `clamp(1/√P, 1, W·max_size_fraction) · ‖X‖ / f`
/// (paper: ‖X‖/f + ε), isotropic, with P the placement probability given here (render term
/// subtracted, clamped to [0, 1]); the reference code takes P before the render term and the
/// clamp (it can exceed 1), so its new Gaussians are smaller where the map already renders.
#[allow(clippy::too_many_arguments)]
pub fn sample_gaussians(
    probability: &[f32],
    rgb: &RgbImage,
    depth: &DepthImage,
    rendered: Option<&RenderedView<'_>>,
    k: &PinholeIntrinsics,
    t_cw: &Se3,
    params: &ExpandParams,
    seed: u64,
) -> Vec<Gaussian> {
    let (w, h) = rgb.dimensions();
    let n = (w * h) as usize;
    assert!(
        probability.len() == n && depth.data.len() == n,
        "probability, image and depth sizes differ"
    );
    let t_wc = t_cw.inverse();
    let f = 0.5 * (k.fx + k.fy);
    let logit = (params.initial_opacity / (1.0 - params.initial_opacity)).ln();
    let mut out = Vec::new();
    for p in drawn_pixels(probability, depth, seed) {
        let prob = probability[p];
        let z = depth.data[p];
        if let Some(r) = rendered {
            let a = r.alpha[p];
            if a > params.occlusion_alpha && r.depth[p] / a < z * (1.0 - params.occlusion_margin) {
                continue;
            }
        }
        let (x, y) = ((p as u32 % w) as f64 + 0.5, (p as u32 / w) as f64 + 0.5);
        let pc = k.unproject(DVec2::new(x, y), z as f64);
        let size_px = (1.0 / (prob as f64).sqrt())
            .clamp(1.0, (w as f64 * params.max_size_fraction as f64).max(1.0));
        let s = (size_px * pc.length() / f).max(1e-6).ln() as f32;
        let c = rgb.as_raw();
        out.push(Gaussian {
            mean: t_wc.transform_point(pc).as_vec3().to_array(),
            log_scale: [s; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
            color: [
                c[3 * p] as f32 / 255.0,
                c[3 * p + 1] as f32 / 255.0,
                c[3 * p + 2] as f32 / 255.0,
            ],
            opacity_logit: logit,
        });
    }
    out
}

/// The pixels drawn for new Gaussians before the occlusion test: `uniform < P` where the
/// prior depth is valid, in pixel order.
pub fn drawn_pixels(probability: &[f32], depth: &DepthImage, seed: u64) -> Vec<usize> {
    (0..probability.len())
        .filter(|&p| {
            let (prob, z) = (probability[p], depth.data[p]);
            prob > 0.0 && z > 0.0 && z.is_finite() && uniform(seed, p as u64) < prob
        })
        .collect()
}

/// The Gaussians to replace (issue 38 item 5, the reference code's `add_new_gaussians`): those
/// that are the main contributor (`main_gaussian`, per pixel, [`NO_GAUSSIAN`] for none) of at
/// least `at` of the `drawn` pixels, i.e. coarse Gaussians where finer ones are about to be
/// spawned. One flag per Gaussian of a map of `len`.
pub fn coarse_main_contributors(
    main_gaussian: &[u32],
    drawn: &[usize],
    len: usize,
    at: u32,
) -> Vec<bool> {
    let mut count = vec![0u32; len];
    for &p in drawn {
        let g = main_gaussian[p];
        if g != NO_GAUSSIAN && (g as usize) < len {
            count[g as usize] += 1;
        }
    }
    count.into_iter().map(|c| c >= at).collect()
}

/// The prior's depth for expansion, dense: pixels without a measurement (beyond the sensor's
/// range, e.g. the view through a window, or dropouts) get the frame's far depth (the 99th
/// percentile of its valid depths), so the map gets a backdrop there instead of nothing. The
/// learned priors of the paper are dense too; the geometric loss still sees only measured
/// pixels. A frame without any valid depth is returned as it is.
pub fn fill_holes_far(depth: &DepthImage) -> DepthImage {
    let valid = |d: &f32| d.is_finite() && *d > 0.0;
    let mut v: Vec<f32> = depth.data.iter().copied().filter(valid).collect();
    if v.is_empty() || v.len() == depth.data.len() {
        return depth.clone();
    }
    let i = ((v.len() - 1) as f64 * 0.99).round() as usize;
    let far = *v.select_nth_unstable_by(i, |a, b| a.total_cmp(b)).1;
    let data = depth
        .data
        .iter()
        .map(|d| if valid(d) { *d } else { far })
        .collect();
    DepthImage::new(depth.width, depth.height, data)
}

/// The GPU side of expansion for one keyframe: renders the map from the keyframe, computes P
/// on the GPU, reads P and the render back once (per keyframe, not per iteration), samples and
/// adds the new Gaussians tagged with `keyframe`. Returns how many were added.
pub struct Expander {
    ctx: Arc<GpuContext>,
    dog: DogStage,
    pub params: ExpandParams,
}

impl Expander {
    pub fn new(ctx: Arc<GpuContext>, params: ExpandParams) -> Self {
        Self {
            dog: DogStage::new(ctx.clone()),
            ctx,
            params,
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn expand(
        &self,
        raster: &Rasterizer,
        map: &mut GaussianMap,
        target: &Target,
        rgb: &RgbImage,
        depth: &DepthImage,
        camera: &Camera,
        keyframe: u32,
        budget: usize,
    ) -> Result<usize, GpuError> {
        let ctx = &*self.ctx;
        let (w, h) = (target.width, target.height);
        let fwd = raster.forward(map, camera)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let prob = self.dog.encode_planes(
            &mut enc,
            &target.planes,
            Some((&target.planes, 3)),
            &fwd.render,
            w,
            h,
            &self.params.dog,
        );
        ctx.queue.submit([enc.finish()]);
        let hw = (w * h) as usize;
        let p: Vec<f32> = ctx.read_buffer(&prob, hw)?;
        let mut planes = fwd.read(ctx)?;
        let seed = keyframe_seed(self.params.seed, keyframe);
        if let (Some(at), false) = (self.params.replace_coarse_at, map.is_empty()) {
            let drawn = drawn_pixels(&p, depth, seed);
            let main = fwd.read_main_gaussians(ctx)?;
            let coarse = coarse_main_contributors(&main, &drawn, map.len(), at);
            let removed = map.remove(&coarse)?;
            if removed > 0 {
                tracing::debug!(removed, keyframe, "coarse Gaussians replaced");
                // The occlusion test sees the map without them (P keeps the first render's
                // penalty, as the reference code's).
                planes = raster.forward(map, camera)?.read(ctx)?;
            }
        }
        let rendered = RenderedView {
            depth: &planes[3 * hw..4 * hw],
            alpha: &planes[4 * hw..5 * hw],
        };
        let new = sample_gaussians(
            &p,
            rgb,
            depth,
            Some(&rendered),
            &camera.intrinsics,
            &camera.t_cw,
            &self.params,
            seed,
        );
        let new = keep_evenly(new, budget);
        map.add(&new, keyframe);
        Ok(new.len())
    }
}

/// At most `budget` of `v`, spread evenly over it (samples come in pixel order, so a prefix
/// would fill only the top of the image).
pub fn keep_evenly<T>(v: Vec<T>, budget: usize) -> Vec<T> {
    let n = v.len();
    if n <= budget {
        return v;
    }
    let mut next = 0usize;
    let mut kept = 0usize;
    v.into_iter()
        .enumerate()
        .filter(|(i, _)| {
            // Keep index ⌊k·n/budget⌋ for k = 0..budget.
            if kept < budget && *i == next {
                kept += 1;
                next = kept * n / budget;
                true
            } else {
                false
            }
        })
        .map(|(_, x)| x)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;

    fn frame(w: u32, h: u32) -> (RgbImage, DepthImage, PinholeIntrinsics) {
        let rgb = RgbImage::from_fn(w, h, |x, y| {
            ::image::Rgb([(x * 20) as u8, (y * 30) as u8, 90])
        });
        let depth = DepthImage::new(w, h, vec![2.0; (w * h) as usize]);
        (
            rgb,
            depth,
            PinholeIntrinsics::new(10.0, 10.0, w as f64 / 2.0, h as f64 / 2.0, w, h),
        )
    }

    #[test]
    fn a_budget_keeps_samples_spread_over_the_image() {
        let v: Vec<usize> = (0..100).collect();
        assert_eq!(keep_evenly(v.clone(), 200), v);
        let k = keep_evenly(v.clone(), 4);
        assert_eq!(k, vec![0, 25, 50, 75]);
        assert_eq!(keep_evenly(v.clone(), 0), Vec::<usize>::new());
        assert_eq!(keep_evenly(v, 99).len(), 99);
    }

    #[test]
    fn certain_probability_spawns_everywhere_at_the_unprojected_point() {
        let (rgb, depth, k) = frame(8, 6);
        let t_cw = Se3::exp([0.1, 0.0, 0.0, 0.0, 0.2, 0.0]);
        let p = vec![1.0; 48];
        let g = sample_gaussians(
            &p,
            &rgb,
            &depth,
            None,
            &k,
            &t_cw,
            &ExpandParams::default(),
            3,
        );
        assert_eq!(g.len(), 48);
        // Back into the camera: pixel (3, 2) sits at depth 2 on its ray.
        let pc = t_cw.transform_point(glam::Vec3::from(g[2 * 8 + 3].mean).as_dvec3());
        assert!((pc.z - 2.0).abs() < 1e-5);
        assert!((k.project(pc).unwrap() - DVec2::new(3.5, 2.5)).length() < 1e-4);
        assert_eq!(
            g[2 * 8 + 3].color,
            [60.0 / 255.0, 60.0 / 255.0, 90.0 / 255.0]
        );
        // P = 1: size factor 1 px at that distance.
        let want = (pc.length() / 10.0).ln() as f32;
        assert!(
            (g[0].log_scale[0]
                - (k.unproject(DVec2::new(0.5, 0.5), 2.0).length() / 10.0).ln() as f32)
                .abs()
                < 1e-5
        );
        assert!(g.iter().all(|x| x.log_scale[0] >= want - 1.0));
        assert!((g[0].opacity() - 0.07).abs() < 1e-6);
    }

    /// The run seed redraws the pixels from the same probabilities; seed 0 keeps each
    /// keyframe's draw as it was (runs before the seed existed repeat exactly).
    #[test]
    fn the_run_seed_redraws_pixels_from_the_same_probabilities() {
        let (rgb, depth, k) = frame(40, 30);
        let n = 40 * 30;
        let draw = |seed: u64| -> Vec<[f32; 3]> {
            sample_gaussians(
                &vec![0.3; n],
                &rgb,
                &depth,
                None,
                &k,
                &Se3::IDENTITY,
                &Default::default(),
                seed,
            )
            .iter()
            .map(|g| g.mean)
            .collect()
        };
        assert_eq!(keyframe_seed(0, 5), 5);
        assert_eq!(draw(keyframe_seed(0, 5)), draw(5));
        let (a, b) = (draw(keyframe_seed(1, 5)), draw(keyframe_seed(2, 5)));
        assert_ne!(a, draw(5));
        assert_ne!(a, b);
        assert_ne!(keyframe_seed(1, 5), keyframe_seed(1, 6));
        // Each a draw of P = 0.3 over the border-free pixels: counts within a few σ of 0.3·n.
        for d in [&a, &b] {
            let frac = d.len() as f64 / n as f64;
            assert!((0.25..0.35).contains(&frac), "{frac}");
        }
    }

    #[test]
    fn zero_probability_invalid_depth_and_occlusion_spawn_nothing() {
        let (rgb, mut depth, k) = frame(8, 6);
        let none = sample_gaussians(
            &[0.0; 48],
            &rgb,
            &depth,
            None,
            &k,
            &Se3::IDENTITY,
            &Default::default(),
            1,
        );
        assert!(none.is_empty());
        depth.data.iter_mut().for_each(|z| *z = 0.0);
        assert!(sample_gaussians(
            &[1.0; 48],
            &rgb,
            &depth,
            None,
            &k,
            &Se3::IDENTITY,
            &Default::default(),
            1
        )
        .is_empty());
        let (_, depth, _) = frame(8, 6);
        // The map already renders an opaque surface at 1 m, in front of the 2 m prior.
        let (d, a) = (vec![1.0f32; 48], vec![1.0f32; 48]);
        let r = RenderedView {
            depth: &d,
            alpha: &a,
        };
        assert!(sample_gaussians(
            &[1.0; 48],
            &rgb,
            &depth,
            Some(&r),
            &k,
            &Se3::IDENTITY,
            &Default::default(),
            1
        )
        .is_empty());
        // …but not a surface behind it.
        let far = vec![3.0f32; 48];
        let r = RenderedView {
            depth: &far,
            alpha: &a,
        };
        assert_eq!(
            sample_gaussians(
                &[1.0; 48],
                &rgb,
                &depth,
                Some(&r),
                &k,
                &Se3::IDENTITY,
                &Default::default(),
                1
            )
            .len(),
            48
        );
    }

    /// Frame 0 of the `icl_mini` fixture (160×120) uploaded, and its camera at the origin.
    fn mini_frame(ctx: &Arc<GpuContext>) -> (RgbImage, DepthImage, Target, Camera) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_mini");
        let rgb = crate::image::load_rgb(&dir.join("image/00000.png")).unwrap();
        let depth = crate::image::load_depth(&dir.join("depth/00000.png"), 1000.0).unwrap();
        let target = Target::upload(ctx, &rgb, Some(&depth)).unwrap();
        let cam = Camera {
            t_cw: Se3::IDENTITY,
            intrinsics: PinholeIntrinsics::new(131.25, 131.25, 79.875, 59.875, 160, 120),
            background: [0.0; 3],
        };
        (rgb, depth, target, cam)
    }

    #[test]
    fn expansion_on_the_gpu_fills_an_empty_map_then_adds_little() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let (rgb, depth, target, cam) = mini_frame(&ctx);
        let raster = Rasterizer::new(ctx.clone());
        let mut map = GaussianMap::new(ctx.clone(), 256);
        // What is added, without the replacement of coarse Gaussians (tested below).
        let params = ExpandParams {
            replace_coarse_at: None,
            ..Default::default()
        };
        let expander = Expander::new(ctx.clone(), params);
        let first = expander
            .expand(
                &raster,
                &mut map,
                &target,
                &rgb,
                &depth,
                &cam,
                0,
                usize::MAX,
            )
            .unwrap();
        assert!(first > 500, "{first} Gaussians from an empty map");
        assert_eq!(map.len(), first);
        assert!(map.keyframes().iter().all(|k| *k == 0));
        // Once the map has been optimised to explain the view, the same view spawns far less:
        // its render carries the image's structure, so DoG(render) cancels DoG(image).
        let mut trainer = crate::splat::train::Trainer::new(
            ctx.clone(),
            crate::splat::optim::LearningRates {
                opacity: 0.1,
                color: 0.02,
                ..Default::default()
            },
        );
        let pyramid = trainer
            .pyramid(Target::upload(&ctx, &rgb, Some(&depth)).unwrap(), 1)
            .unwrap();
        let mut views = vec![crate::splat::train::View::new(cam, pyramid)];
        let weights = crate::splat::loss::LossWeights::default();
        let before = trainer.step(&map, &mut views, 0, &weights).unwrap().losses[0];
        let mut after = before;
        for _ in 0..40 {
            after = trainer.step(&map, &mut views, 0, &weights).unwrap().losses[0];
        }
        assert!(after < before, "{before} -> {after}");
        let second = expander
            .expand(
                &raster,
                &mut map,
                &target,
                &rgb,
                &depth,
                &cam,
                1,
                usize::MAX,
            )
            .unwrap();
        eprintln!("expansion: {first} from an empty map, {second} after optimising (loss {before} -> {after})");
        // Measured: 8979 then 3107; depth edges keep spawning (DoG(depth) is not cancelled).
        assert!(second < first / 2, "{second} vs {first}");
        assert_eq!(map.len(), first + second);
        // A budget bounds what one expansion adds.
        let third = expander
            .expand(&raster, &mut map, &target, &rgb, &depth, &cam, 2, 7)
            .unwrap();
        assert!(third <= 7, "{third}");
        assert_eq!(map.len(), first + second + third);
    }

    #[test]
    fn main_contributors_of_enough_drawn_pixels_are_coarse() {
        // Pixels 0..6: Gaussian 1 is the main contributor at 0..4, 2 at 4 and 5; pixel 6 has none.
        let main = [1, 1, 1, 1, 2, 2, NO_GAUSSIAN];
        let all: Vec<usize> = (0..7).collect();
        assert_eq!(
            coarse_main_contributors(&main, &all, 3, 4),
            [false, true, false]
        );
        assert_eq!(
            coarse_main_contributors(&main, &all, 3, 2),
            [false, true, true]
        );
        // Only drawn pixels count.
        assert_eq!(
            coarse_main_contributors(&main, &[0, 4, 6], 3, 2),
            [false, false, false]
        );
    }

    #[test]
    fn a_coarse_gaussian_over_the_view_is_replaced_by_finer_ones() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let (rgb, depth, target, cam) = mini_frame(&ctx);
        let raster = Rasterizer::new(ctx.clone());
        // One grey, nearly opaque Gaussian half a metre in front of the camera, a metre wide:
        // it covers the view in front of every surface, so every drawn pixel is occluded.
        let blob = Gaussian {
            mean: [0.0, 0.0, 0.5],
            log_scale: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
            color: [0.5; 3],
            opacity_logit: 6.0,
        };
        let near = *depth
            .data
            .iter()
            .filter(|z| **z > 0.0)
            .min_by(|a, b| a.total_cmp(b))
            .unwrap();
        assert!(near > 0.6, "the fixture's nearest depth is {near} m");
        let run = |replace_coarse_at| {
            let mut map = GaussianMap::new(ctx.clone(), 256);
            map.add(&[blob], 0);
            let params = ExpandParams {
                replace_coarse_at,
                ..Default::default()
            };
            let added = Expander::new(ctx.clone(), params)
                .expand(
                    &raster,
                    &mut map,
                    &target,
                    &rgb,
                    &depth,
                    &cam,
                    1,
                    usize::MAX,
                )
                .unwrap();
            let kept_blob = map.read().unwrap().contains(&blob);
            (added, kept_blob, map.len())
        };
        let (added, kept, len) = run(None);
        assert!(kept && len == 1 + added, "{added} added, {len} in the map");
        assert!(added < 50, "{added} spawned behind the blob");
        let (added, kept, len) = run(Some(10));
        assert!(!kept, "the blob was kept");
        assert_eq!(len, added);
        assert!(added > 500, "{added} spawned where the blob was");
    }

    #[test]
    fn holes_get_the_far_depth() {
        let mut data: Vec<f32> = (1..=100).map(|v| v as f32 * 0.1).collect();
        data[3] = 0.0;
        data[7] = f32::NAN;
        let d = DepthImage::new(10, 10, data.clone());
        let f = fill_holes_far(&d);
        assert_eq!(f.data[3], f.data[7]);
        assert!((f.data[3] - 9.9).abs() < 0.11, "{}", f.data[3]);
        assert_eq!(f.data[50], data[50]);
        let empty = DepthImage::new(2, 1, vec![0.0, 0.0]);
        assert_eq!(fill_holes_far(&empty), empty);
    }
}
