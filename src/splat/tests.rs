//! GPU kernels against the f64 CPU reference (`reference.rs`): forward outputs per pixel,
//! gradients against central finite differences, on several random scenes, on whichever adapter
//! the machine has (lavapipe in CI), with and without float atomics.

use std::sync::Arc;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::test_util::gpu;
use crate::gpu::{GpuContext, GpuOptions};

use super::map::{Gaussian, GaussianMap};
use super::raster::{Camera, Rasterizer, GRAD_PLANES, NO_GAUSSIAN};
use super::reference::{self as r, RefGaussians};

/// Deterministic pseudo-random numbers in [0, 1).
pub(crate) struct Lcg(u64);

impl Lcg {
    pub fn new(seed: u64) -> Self {
        Self(
            seed.wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407),
        )
    }
    pub fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

pub(crate) fn intrinsics(w: u32, h: u32) -> PinholeIntrinsics {
    PinholeIntrinsics::new(
        0.9 * w as f64,
        0.9 * w as f64,
        0.52 * w as f64,
        0.47 * h as f64,
        w,
        h,
    )
}

/// `n` Gaussians in front of a camera at `t_cw`, sized a few pixels at 64×48.
pub(crate) fn random_scene(seed: u64, n: usize, t_cw: &Se3) -> Vec<Gaussian> {
    let mut rng = Lcg::new(seed);
    let t_wc = t_cw.inverse();
    (0..n)
        .map(|_| {
            let z = rng.range(1.5, 4.0);
            let p_c = glam::DVec3::new(rng.range(-0.6, 0.6) * z, rng.range(-0.45, 0.45) * z, z);
            let p_w = t_wc.transform_point(p_c);
            Gaussian {
                mean: p_w.as_vec3().to_array(),
                log_scale: [
                    rng.range(-3.6, -2.2) as f32,
                    rng.range(-3.6, -2.2) as f32,
                    rng.range(-3.6, -2.2) as f32,
                ],
                rotation: [
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(-1.0, 1.0) as f32,
                    rng.range(0.2, 1.0) as f32,
                ],
                color: [rng.next() as f32, rng.next() as f32, rng.next() as f32],
                opacity_logit: rng.range(-1.0, 2.5) as f32,
            }
        })
        .collect()
}

pub(crate) fn to_ref(g: &[Gaussian]) -> RefGaussians {
    let mut out = RefGaussians::default();
    for x in g {
        let f = |a: &[f32]| -> Vec<f64> { a.iter().map(|v| *v as f64).collect() };
        let m = f(&x.mean);
        let s = f(&x.log_scale);
        let q = f(&x.rotation);
        let c = f(&x.color);
        out.push(
            [m[0], m[1], m[2]],
            [s[0], s[1], s[2]],
            [q[0], q[1], q[2], q[3]],
            [c[0], c[1], c[2]],
            x.opacity_logit as f64,
        );
    }
    out
}

pub(crate) fn pose(seed: u64) -> Se3 {
    let mut rng = Lcg::new(seed ^ 0xabc);
    Se3::exp([
        rng.range(-0.3, 0.3),
        rng.range(-0.3, 0.3),
        rng.range(-0.3, 0.3),
        rng.range(-0.2, 0.2),
        rng.range(-0.2, 0.2),
        rng.range(-0.2, 0.2),
    ])
}

fn setup(ctx: &Arc<GpuContext>, gaussians: &[Gaussian]) -> (Rasterizer, GaussianMap) {
    let mut map = GaussianMap::new(ctx.clone(), gaussians.len() as u32);
    map.add(gaussians, 0);
    (Rasterizer::new(ctx.clone()), map)
}

const BG: [f32; 3] = [0.2, 0.1, 0.3];

/// A seeded per-pixel backdrop (planar r, g, b) for the far-field cases, and the reference's
/// background for it: the uniform `BG` plus the backdrop, as the GPU composites them.
fn backdrop(seed: u64, hw: usize) -> (Vec<f32>, Vec<[f64; 3]>) {
    let mut rng = Lcg::new(seed + 500);
    let planes: Vec<f32> = (0..3 * hw).map(|_| rng.range(0.0, 0.7) as f32).collect();
    let per_pixel = (0..hw)
        .map(|p| std::array::from_fn(|c| BG[c] as f64 + planes[c * hw + p] as f64))
        .collect();
    (planes, per_pixel)
}

#[test]
fn forward_matches_reference_on_random_scenes() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    for (seed, n, w, h) in [
        (1u64, 300usize, 64u32, 48u32),
        (2, 150, 37, 29),
        (3, 600, 64, 48),
    ] {
        let t_cw = pose(seed);
        let k = intrinsics(w, h);
        let gs = random_scene(seed, n, &t_cw);
        let (raster, map) = setup(&ctx, &gs);
        let cam = Camera {
            t_cw,
            intrinsics: k,
            background: BG,
        };
        let hw = (w * h) as usize;
        // Seed 2 composites a per-pixel backdrop (the far field's path) over the uniform one.
        let (out, want) = if seed == 2 {
            let (planes, per_pixel) = backdrop(seed, hw);
            let buf = ctx.storage_buffer_init("backdrop", &planes);
            let out = raster.forward_over(&map, &cam, Some(&buf)).unwrap();
            (
                out,
                r::render(&to_ref(&gs), &t_cw, &k, per_pixel.as_slice()),
            )
        } else {
            let out = raster.forward(&map, &cam).unwrap();
            (
                out,
                r::render(&to_ref(&gs), &t_cw, &k, BG.map(|v| v as f64)),
            )
        };
        let got = out.read(&ctx).unwrap();
        let main = out.read_main_gaussians(&ctx).unwrap();
        let mut max_err = 0.0f64;
        let mut compared = 0;
        let mut main_differs = 0;
        for p in 0..hw {
            if want.near_cutoff[p] {
                continue;
            }
            compared += 1;
            let got_main = (main[p] != NO_GAUSSIAN).then_some(main[p] as usize);
            assert_eq!(
                got_main.is_some(),
                want.main_gaussian[p].is_some(),
                "seed {seed}, pixel {p}: whether any Gaussian blended"
            );
            // f32 against f64 weights may order a near tie differently.
            main_differs += (got_main != want.main_gaussian[p]) as usize;
            for c in 0..3 {
                max_err = max_err.max((got[c * hw + p] as f64 - want.color[p][c]).abs());
            }
            max_err = max_err.max((got[3 * hw + p] as f64 - want.depth[p]).abs());
            max_err = max_err.max((got[4 * hw + p] as f64 - want.alpha[p]).abs());
        }
        assert!(
            compared > hw * 9 / 10,
            "too many pixels near a cut-off: {compared}/{hw}"
        );
        assert!(
            max_err < 1e-4,
            "seed {seed}: max per-pixel error {max_err:e}"
        );
        assert!(
            main_differs * 100 <= compared,
            "seed {seed}: the main contributor differs at {main_differs} of {compared} pixels"
        );
        assert!(out.num_intersections > 0);
    }
}

/// Relative-to-scale comparison of one gradient group.
fn check_group(name: &str, got: &[f64], want: &[f64], rtol: f64) {
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-8);
    let worst = got
        .iter()
        .zip(want)
        .map(|(g, w)| (g - w).abs() / scale)
        .fold(0.0f64, f64::max);
    eprintln!("{name}: scale {scale:.3e}, worst error/scale {worst:.2e}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        assert!(
            err <= rtol * scale,
            "{name}[{i}]: gpu {g:e} vs fd {w:e} (scale {scale:e})"
        );
    }
}

fn backward_matches_fd(opts: GpuOptions) {
    let Some(ctx) = gpu(&opts) else { return };
    eprintln!(
        "adapter {}: float atomics {}, subgroups {}",
        ctx.adapter_name(),
        ctx.float_atomics,
        ctx.subgroups
    );
    for (seed, n) in [(11u64, 40usize), (12, 60), (13, 30)] {
        let (w, h) = (40u32, 32u32);
        let t_cw = pose(seed);
        let k = intrinsics(w, h);
        let mut gs = random_scene(seed, n, &t_cw);
        if seed == 13 {
            // Large Gaussians beyond 3DGS's frustum clamp (|x/z| > 1.3·tan(fov/2)) whose
            // footprint still reaches the image: J uses the clamped coordinates.
            for (i, side) in [-1.0f64, 1.0, 1.0].into_iter().enumerate() {
                let z = 2.0 + i as f64 * 0.37;
                let p_c = glam::DVec3::new(side * 0.85 * z, 0.1 * side * z, z);
                gs.push(Gaussian {
                    mean: t_cw.inverse().transform_point(p_c).as_vec3().to_array(),
                    log_scale: [-0.7, -1.2, -0.9],
                    rotation: [0.2, -0.3, 0.1, 0.9],
                    color: [0.9, 0.4 * i as f32, 0.1],
                    opacity_logit: 0.5,
                });
            }
        }
        let rg = to_ref(&gs);
        if seed == 13 {
            let clamped = r::project(&rg, &t_cw, &k)
                .iter()
                .flatten()
                .filter(|p| p.clamped[0])
                .count();
            assert!(clamped >= 2, "the clamp case must be exercised ({clamped})");
        }
        let hw = (w * h) as usize;
        // Seed 12 differentiates through a per-pixel backdrop (T_final·backdrop).
        let (planes, per_pixel) = backdrop(seed, hw);
        let with_backdrop = seed == 12;
        let bg: r::RefBackground = if with_backdrop {
            per_pixel.as_slice().into()
        } else {
            BG.map(|v| v as f64).into()
        };
        let img = r::render(&rg, &t_cw, &k, bg);
        let mut rng = Lcg::new(seed + 100);
        let mut v_color = vec![[0.0; 3]; hw];
        let mut v_depth = vec![0.0; hw];
        for p in 0..hw {
            if !img.near_cutoff[p] {
                v_color[p] = [
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                    rng.range(-1.0, 1.0),
                ];
                v_depth[p] = rng.range(-0.3, 0.3);
            }
        }
        let fd = r::fd_gradients(&rg, &t_cw, &k, bg, &v_color, &v_depth, None, 1e-6);

        let (raster, map) = setup(&ctx, &gs);
        let cam = Camera {
            t_cw,
            intrinsics: k,
            background: BG,
        };
        let backdrop_buf = ctx.storage_buffer_init("backdrop", &planes);
        let fwd = raster
            .forward_over(&map, &cam, with_backdrop.then_some(&backdrop_buf))
            .unwrap();
        let mut v_planes = vec![0f32; GRAD_PLANES as usize * hw];
        for p in 0..hw {
            for c in 0..3 {
                v_planes[c * hw + p] = v_color[p][c] as f32;
            }
            v_planes[3 * hw + p] = v_depth[p] as f32;
        }
        let v_render = ctx.storage_buffer_init("v_render", &v_planes);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        map.clear_grads(&mut enc);
        let pose_buf = raster.backward(&mut enc, &map, &fwd, &v_render).unwrap();
        ctx.queue.submit([enc.finish()]);
        let grads = map.read_grads().unwrap();
        let v_pose: Vec<f32> = ctx.read_buffer(&pose_buf, 6).unwrap();

        let flat = |f: &dyn Fn(&Gaussian) -> Vec<f32>| -> Vec<f64> {
            grads.iter().flat_map(f).map(|v| v as f64).collect()
        };
        check_group(
            "mean",
            &flat(&|g| g.mean.to_vec()),
            &fd.means.concat(),
            1e-4,
        );
        check_group(
            "log_scale",
            &flat(&|g| g.log_scale.to_vec()),
            &fd.log_scales.concat(),
            1e-4,
        );
        check_group(
            "quat",
            &flat(&|g| g.rotation.to_vec()),
            &fd.quats.concat(),
            1e-4,
        );
        check_group(
            "color",
            &flat(&|g| g.color.to_vec()),
            &fd.colors.concat(),
            1e-4,
        );
        check_group(
            "opacity",
            &flat(&|g| vec![g.opacity_logit]),
            &fd.opacity_logits,
            1e-4,
        );
        let vp: Vec<f64> = v_pose.iter().map(|v| *v as f64).collect();
        check_group("pose", &vp, &fd.pose, 1e-4);
    }
}

// The three backward variants: float atomics (lavapipe's default), subgroup sums + float
// atomics (real GPUs' default; forced here), and the deterministic reduction for adapters
// without float atomics.
#[test]
fn backward_matches_finite_differences() {
    backward_matches_fd(GpuOptions::default());
}

#[test]
fn backward_with_subgroups_matches_finite_differences() {
    backward_matches_fd(GpuOptions {
        force_subgroups: true,
        ..Default::default()
    });
}

#[test]
fn backward_without_float_atomics_matches_finite_differences() {
    backward_matches_fd(GpuOptions {
        disable_float_atomics: true,
        ..Default::default()
    });
}

/// Renders on the GPU and compares with the reference over non-cut-off pixels; returns the
/// GPU planes. Also runs the backward pass with a unit gradient and checks everything is finite.
fn render_and_compare(
    ctx: &Arc<GpuContext>,
    gs: &[Gaussian],
    t_cw: Se3,
    k: PinholeIntrinsics,
) -> Vec<f32> {
    let (raster, map) = setup(ctx, gs);
    let cam = Camera {
        t_cw,
        intrinsics: k,
        background: BG,
    };
    let fwd = raster.forward(&map, &cam).unwrap();
    let got = fwd.read(ctx).unwrap();
    assert!(got.iter().all(|v| v.is_finite()), "non-finite render");
    let want = r::render(&to_ref(gs), &t_cw, &k, BG.map(|v| v as f64));
    let hw = (k.width * k.height) as usize;
    for p in 0..hw {
        if want.near_cutoff[p] {
            continue;
        }
        for c in 0..3 {
            let e = (got[c * hw + p] as f64 - want.color[p][c]).abs();
            assert!(
                e < 1e-4,
                "pixel {p} channel {c}: {} vs {}",
                got[c * hw + p],
                want.color[p][c]
            );
        }
        assert!(
            (got[3 * hw + p] as f64 - want.depth[p]).abs() < 1e-4 * want.depth[p].abs().max(1.0)
        );
    }
    let ones = vec![1f32; GRAD_PLANES as usize * hw];
    let v_render = ctx.storage_buffer_init("v", &ones);
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    map.clear_grads(&mut enc);
    let pose = raster.backward(&mut enc, &map, &fwd, &v_render).unwrap();
    ctx.queue.submit([enc.finish()]);
    if !gs.is_empty() {
        let grads = map.read_grads().unwrap();
        assert!(
            grads
                .iter()
                .all(|g| g.to_array().iter().all(|v| v.is_finite())),
            "non-finite gradient"
        );
    }
    let pose: Vec<f32> = ctx.read_buffer(&pose, 6).unwrap();
    assert!(
        pose.iter().all(|v| v.is_finite()),
        "non-finite pose gradient {pose:?}"
    );
    got
}

#[test]
fn empty_map_renders_background() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = intrinsics(20, 10);
    let got = render_and_compare(&ctx, &[], Se3::IDENTITY, k);
    let hw = 200;
    assert!(got[..hw].iter().all(|v| *v == BG[0]));
    assert!(got[4 * hw..].iter().all(|v| *v == 0.0), "alpha is zero");
}

#[test]
fn degenerate_gaussians_are_culled_without_nan() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = intrinsics(32, 24);
    let t_cw = Se3::IDENTITY;
    let mut gs = random_scene(5, 40, &t_cw);
    let base = gs[0];
    let with = |f: &dyn Fn(&mut Gaussian)| {
        let mut g = base;
        f(&mut g);
        g
    };
    gs.extend([
        with(&|g| g.mean = [0.0, 0.0, -1.0]),  // behind the camera
        with(&|g| g.mean = [0.1, 0.1, 0.0]),   // on the camera plane
        with(&|g| g.mean = [0.0, 0.0, 0.005]), // inside the near plane
        with(&|g| g.mean[0] = f32::NAN),
        with(&|g| g.log_scale = [f32::INFINITY, 0.0, 0.0]),
        with(&|g| g.log_scale = [-40.0, -40.0, -40.0]), // vanishing: a dilated point
        with(&|g| g.rotation = [0.0; 4]),               // zero quaternion
        with(&|g| g.rotation = [f32::NAN, 0.0, 0.0, 1.0]),
        with(&|g| g.color = [f32::NAN, 0.0, 0.0]),
        with(&|g| g.opacity_logit = -30.0), // never reaches 1/255
        with(&|g| g.opacity_logit = f32::NAN),
        with(&|g| g.log_scale = [3.0, -30.0, -30.0]), // needle
    ]);
    render_and_compare(&ctx, &gs, t_cw, k);
    // A covariance beyond f32's range is culled on the GPU (the f64 reference still draws it),
    // so only finiteness is checked with it in the scene.
    gs.push(with(&|g| g.log_scale = [60.0, 60.0, 60.0]));
    let (raster, map) = setup(&ctx, &gs);
    let fwd = raster
        .forward(
            &map,
            &Camera {
                t_cw,
                intrinsics: k,
                background: BG,
            },
        )
        .unwrap();
    assert!(fwd.read(&ctx).unwrap().iter().all(|v| v.is_finite()));
}

#[test]
fn ten_thousand_gaussians_in_one_tile() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = intrinsics(16, 16);
    let mut rng = Lcg::new(99);
    let gs: Vec<Gaussian> = (0..10_000)
        .map(|_| {
            let z = rng.range(1.0, 5.0);
            Gaussian {
                mean: [
                    (rng.range(-0.3, 0.3) * z) as f32,
                    (rng.range(-0.3, 0.3) * z) as f32,
                    z as f32,
                ],
                log_scale: [rng.range(-4.0, -3.0) as f32; 3],
                rotation: [0.0, 0.0, 0.0, 1.0],
                color: [rng.next() as f32, rng.next() as f32, rng.next() as f32],
                // Faint, so that pixels do not saturate after a few Gaussians.
                opacity_logit: rng.range(-5.0, -4.0) as f32,
            }
        })
        .collect();
    let (raster, map) = setup(&ctx, &gs);
    let fwd = raster
        .forward(
            &map,
            &Camera {
                t_cw: Se3::IDENTITY,
                intrinsics: k,
                background: BG,
            },
        )
        .unwrap();
    assert!(fwd.num_intersections >= 9_000, "{}", fwd.num_intersections);
    drop((raster, map));
    render_and_compare(&ctx, &gs, Se3::IDENTITY, k);
}

#[test]
fn tiny_and_odd_image_sizes() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    for (w, h) in [(1u32, 1u32), (1, 37), (41, 1), (17, 13), (33, 31)] {
        let k = intrinsics(w, h);
        let t_cw = pose(w as u64 * 100 + h as u64);
        // A few large Gaussians so that even a 1×1 image is covered.
        let mut gs = random_scene(w as u64 + 7 * h as u64, 60, &t_cw);
        for g in &mut gs {
            for s in &mut g.log_scale {
                *s += 1.0;
            }
        }
        render_and_compare(&ctx, &gs, t_cw, k);
    }
}

#[test]
fn backward_refuses_a_render_of_a_changed_map() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = intrinsics(16, 16);
    let gs = random_scene(3, 20, &Se3::IDENTITY);
    let (raster, mut map) = setup(&ctx, &gs);
    let fwd = raster
        .forward(
            &map,
            &Camera {
                t_cw: Se3::IDENTITY,
                intrinsics: k,
                background: BG,
            },
        )
        .unwrap();
    map.add(&gs[..1], 1);
    let mut mask = vec![false; map.len()];
    mask[0] = true;
    map.remove(&mask).unwrap();
    let v = ctx.storage_buffer("v", 4 * 256 * 4);
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    assert!(
        raster.backward(&mut enc, &map, &fwd, &v).is_err(),
        "same count, different map"
    );
}

#[test]
fn pyramid_levels_scale_intrinsics_by_powers_of_two() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    // 15×7: level 1 is 7×3 (the odd row and column dropped), coordinates scale by exactly ½.
    let k = PinholeIntrinsics::new(20.0, 21.0, 7.5, 3.5, 15, 7);
    let trainer = super::train::Trainer::new(ctx.clone(), Default::default());
    let target = super::loss::Target::from_planes(&ctx, 15, 7, &vec![0.5; 4 * 105]);
    let view = super::train::View::new(
        Camera {
            t_cw: Se3::IDENTITY,
            intrinsics: k,
            background: BG,
        },
        trainer.pyramid(target, 2).unwrap(),
    );
    let c = view.camera_at(1).intrinsics;
    assert_eq!((c.width, c.height), (7, 3));
    assert_eq!((c.fx, c.fy, c.cx, c.cy), (10.0, 10.5, 3.75, 1.75));
}

/// The joint objective over several views goes down under Adam, and pose refinement pulls a
/// perturbed camera back towards the pose the targets were rendered from.
#[test]
fn multi_view_optimisation_reduces_loss_and_pose_error() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    use super::loss::{LossWeights, Target};
    use super::train::{Trainer, View};
    let k = intrinsics(48, 36);
    let truth = random_scene(21, 250, &Se3::IDENTITY);
    let poses = [Se3::IDENTITY, Se3::exp([0.05, -0.02, 0.0, 0.0, 0.03, 0.0])];
    // Targets: renders of the true map.
    let (raster, truth_map) = setup(&ctx, &truth);
    let mut trainer = Trainer::new(
        ctx.clone(),
        super::optim::LearningRates {
            color: 1e-2,
            ..Default::default()
        },
    );
    let mut views: Vec<View> = poses
        .iter()
        .map(|t_cw| {
            let cam = Camera {
                t_cw: *t_cw,
                intrinsics: k,
                background: BG,
            };
            let planes = raster
                .forward(&truth_map, &cam)
                .unwrap()
                .read(&ctx)
                .unwrap();
            let hw = 48 * 36;
            let target = Target::from_planes(&ctx, 48, 36, &planes[..4 * hw]);
            View::new(cam, trainer.pyramid(target, 1).unwrap()).with_learning_rates(2e-3, 0.0)
        })
        .collect();
    // Start from wrong colours and a perturbed second camera.
    let mut start = truth.clone();
    for g in &mut start {
        g.color = [0.5, 0.5, 0.5];
    }
    let map = {
        let mut m = GaussianMap::new(ctx.clone(), start.len() as u32);
        m.add(&start, 0);
        m
    };
    let true_pose = views[1].camera.t_cw;
    views[1].camera.t_cw = Se3::exp([0.01, 0.01, -0.01, 0.0, 0.0, 0.0]) * true_pose;
    views[1].optimize_pose = true;
    let pose_err = |t: &Se3| (t.translation - true_pose.translation).length();
    let err0 = pose_err(&views[1].camera.t_cw);
    let weights = LossWeights {
        depth: 0.0,
        ..Default::default()
    };
    let first = trainer.step(&map, &mut views, 0, &weights).unwrap().losses;
    let mut last = first.clone();
    for _ in 0..60 {
        last = trainer.step(&map, &mut views, 0, &weights).unwrap().losses;
    }
    for v in 0..2 {
        assert!(
            last[v] < 0.5 * first[v],
            "view {v}: loss {} -> {}",
            first[v],
            last[v]
        );
    }
    let err1 = pose_err(&views[1].camera.t_cw);
    assert!(err1 < 0.7 * err0, "pose error {err0:.4} -> {err1:.4}");
}

/// Several views of one map rendered together give each the render `forward_over` gives it,
/// bit for bit, after one host wait for all their intersection counts; a training step over
/// three views waits twice (the counts, then the step's scalars), not once per view.
#[test]
fn views_rendered_together_wait_once_for_their_counts() {
    if gpu(&Default::default()).is_none() {
        return;
    }
    use super::loss::{LossWeights, Target};
    use super::train::{Trainer, View};
    // A device of its own: the test contexts' wait counts are shared by parallel tests.
    let ctx = GpuContext::new(&Default::default()).unwrap();
    let (w, h) = (64, 48);
    let k = intrinsics(w, h);
    let gs = random_scene(31, 300, &Se3::IDENTITY);
    let (raster, map) = setup(&ctx, &gs);
    let cams: Vec<Camera> = [0u64, 32, 33]
        .iter()
        .map(|s| Camera {
            t_cw: if *s == 0 { Se3::IDENTITY } else { pose(*s) },
            intrinsics: k,
            background: BG,
        })
        .collect();
    let (planes, _) = backdrop(31, (w * h) as usize);
    let buf = ctx.storage_buffer_init("backdrop", &planes);
    let inputs = [(&cams[0], None), (&cams[1], Some(&buf)), (&cams[2], None)];
    let before = ctx.host_waits();
    let together = raster.forward_many(&map, &inputs).unwrap();
    assert_eq!(ctx.host_waits() - before, 1, "one wait for three views");
    for ((cam, b), out) in inputs.iter().zip(&together) {
        let alone = raster.forward_over(&map, cam, *b).unwrap();
        assert_eq!(out.num_intersections, alone.num_intersections);
        assert!(out.num_intersections > 0);
        assert_eq!(out.read(&ctx).unwrap(), alone.read(&ctx).unwrap());
    }
    let mut trainer = Trainer::new(ctx.clone(), Default::default());
    let mut views: Vec<View> = together
        .iter()
        .zip(&cams)
        .map(|(out, cam)| {
            let planes = out.read(&ctx).unwrap();
            let target = Target::from_planes(&ctx, w, h, &planes[..(4 * w * h) as usize]);
            View::new(*cam, trainer.pyramid(target, 1).unwrap())
        })
        .collect();
    views[1].optimize_pose = true;
    let before = ctx.host_waits();
    trainer
        .step(&map, &mut views, 0, &LossWeights::default())
        .unwrap();
    assert_eq!(ctx.host_waits() - before, 2, "a step over three views");
}

/// The trainer's buffers kept from step to step (`gpu::workspace`; in these tests a reused
/// buffer is filled with 0xFF first, so a kernel that relied on zeroed memory would change the
/// result) give the steps of a trainer that creates them anew, bit for bit: losses, poses and
/// the map; and once the steps repeat, no buffer is created.
#[test]
fn kept_buffers_give_the_steps_of_fresh_ones() {
    kept_buffers_match(Default::default());
    // The slot reduction's path (no float atomics) writes its slots without clearing them.
    kept_buffers_match(GpuOptions {
        disable_float_atomics: true,
        ..Default::default()
    });
}

fn kept_buffers_match(opts: GpuOptions) {
    let Some(ctx) = gpu(&opts) else {
        return;
    };
    use super::loss::{LossWeights, Target};
    use super::train::{Trainer, View};
    let k = intrinsics(48, 36);
    let truth = random_scene(41, 250, &Se3::IDENTITY);
    let (raster, truth_map) = setup(&ctx, &truth);
    let poses = [Se3::IDENTITY, Se3::exp([0.05, -0.02, 0.0, 0.0, 0.03, 0.0])];
    let run = |mut trainer: Trainer| {
        let mut views: Vec<View> = poses
            .iter()
            .map(|t_cw| {
                let cam = Camera {
                    t_cw: *t_cw,
                    intrinsics: k,
                    background: BG,
                };
                let planes = raster
                    .forward(&truth_map, &cam)
                    .unwrap()
                    .read(&ctx)
                    .unwrap();
                let target = Target::from_planes(&ctx, 48, 36, &planes[..4 * 48 * 36]);
                View::new(cam, trainer.pyramid(target, 2).unwrap()).with_learning_rates(2e-3, 0.0)
            })
            .collect();
        views[1].camera.t_cw = Se3::exp([0.01, 0.01, -0.01, 0.0, 0.0, 0.0]) * poses[1];
        views[1].optimize_pose = true;
        let mut start = truth.clone();
        for g in &mut start {
            g.color = [0.5, 0.5, 0.5];
        }
        let mut map = GaussianMap::new(ctx.clone(), start.len() as u32);
        map.add(&start, 0);
        let mut losses = Vec::new();
        let mut created = Vec::new();
        for i in 0..6 {
            let level = if i < 2 { 1 } else { 0 };
            let s = trainer
                .step(&map, &mut views, level, &LossWeights::default())
                .unwrap();
            losses.push(s.losses);
            created.push(trainer.buffers_created());
        }
        let pose = views[1].camera.t_cw;
        (losses, pose, map.read().unwrap(), created)
    };
    let lr = super::optim::LearningRates {
        color: 1e-2,
        ..Default::default()
    };
    let (kept_losses, kept_pose, kept_map, created) =
        run(Trainer::with_kept_buffers(ctx.clone(), lr));
    let (fresh_losses, fresh_pose, fresh_map, none) = run(Trainer::new(ctx.clone(), lr));
    assert_eq!(kept_losses, fresh_losses);
    assert_eq!(kept_pose, fresh_pose);
    assert_eq!(kept_map.len(), fresh_map.len());
    for (a, b) in kept_map.iter().zip(&fresh_map) {
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
    }
    assert_eq!(none, [0; 6]);
    // Steps 1–2 at the coarse level, 3–6 at full resolution: new sizes once, then none.
    assert!(created[0] > 0 && created[2] >= created[1], "{created:?}");
    assert_eq!(created[3..], [created[2]; 3], "{created:?}");
}

/// A prior's depth with a scale bias: a view that learns its depth scale and offset (map and
/// pose fixed, only the geometric term) recovers the factor that makes the target depth the
/// map's, through the loss kernel's sums and the view's Adam.
#[test]
fn a_view_learns_the_scale_of_a_biased_target_depth() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    use super::loss::{LossWeights, Target};
    use super::train::{Trainer, View};
    let (w, h) = (48u32, 36u32);
    let hw = (w * h) as usize;
    let k = intrinsics(w, h);
    let truth = random_scene(23, 250, &Se3::IDENTITY);
    let (raster, map) = setup(&ctx, &truth);
    let cam = Camera {
        t_cw: Se3::IDENTITY,
        intrinsics: k,
        background: BG,
    };
    let mut planes = raster.forward(&map, &cam).unwrap().read(&ctx).unwrap();
    // The target's depth: the render's depth plane 20 % short (a biased prior) where the map
    // covers the pixel at all (s = 1.25, o = 0 then fits exactly).
    for p in 0..hw {
        let (z, a) = (planes[3 * hw + p], planes[4 * hw + p]);
        planes[3 * hw + p] = if a > 0.2 { z * 0.8 } else { 0.0 };
    }
    let mut trainer = Trainer::new(ctx.clone(), Default::default());
    let target = Target::from_planes(&ctx, w, h, &planes[..4 * hw]);
    assert!(target.valid_depth > 100, "{}", target.valid_depth);
    // In either order with the other rates.
    let mut views = vec![View::new(cam, trainer.pyramid(target, 1).unwrap())
        .with_depth_affine(Some(1e-2))
        .with_learning_rates(0.0, 0.0)];
    let weights = LossWeights {
        l1: 0.0,
        ssim: 0.0,
        depth: 1.0,
    };
    let first = trainer
        .step_with(&map, &mut views, 0, &weights, false)
        .unwrap()
        .losses[0];
    let mut last = first;
    for _ in 0..80 {
        last = trainer
            .step_with(&map, &mut views, 0, &weights, false)
            .unwrap()
            .losses[0];
    }
    let (s, o) = views[0].depth_affine;
    // s·0.8·D + o = D over depths spread around the scene's: s near 1.25 with o small, or a
    // pair that fits as well (the loss says which).
    assert!(
        last < 0.2 * first,
        "loss {first} -> {last}, (s, o) = ({s}, {o})"
    );
    assert!(s > 1.1, "(s, o) = ({s}, {o})");
    // Fixed, the same view learns nothing.
    // Steps that leave the map fixed are not the view's map steps (its own schedule).
    assert_eq!(views[0].steps_trained, 0);
    let mut fixed = vec![View::new(cam, views.pop().unwrap().pyramid)];
    trainer
        .step_with(&map, &mut fixed, 0, &weights, false)
        .unwrap();
    assert_eq!(fixed[0].depth_affine, (1.0, 0.0));
    trainer
        .step_with(&map, &mut fixed, 0, &weights, true)
        .unwrap();
    assert_eq!(fixed[0].steps_trained, 1, "a map step counts");
}

/// The far field learns through the trainer's real path (render over its backdrop, loss,
/// gradient and sparse Adam on the GPU): with no Gaussians, a target without depth pulls the backdrop to
/// its colours and the loss falls; the same target with depth everywhere teaches it nothing.
#[test]
fn trainer_fits_the_far_field_where_the_target_has_no_depth() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    use super::far::{FarField, FarFieldConfig};
    use super::loss::{LossWeights, Target};
    use super::train::{Trainer, View};
    let (w, h) = (32u32, 24u32);
    let hw = (w * h) as usize;
    let k = intrinsics(w, h);
    let cam = Camera {
        t_cw: Se3::exp([0.0, 0.0, 0.0, 0.05, 0.3, 0.0]),
        intrinsics: k,
        background: [0.0; 3],
    };
    let map = GaussianMap::new(ctx.clone(), 16);
    let fit = |depth: f32| {
        let mut planes = vec![0f32; 4 * hw];
        for p in 0..hw {
            let (x, y) = ((p % w as usize) as f32, (p / w as usize) as f32);
            planes[p] = 0.2 + 0.6 * x / w as f32;
            planes[hw + p] = 0.7 - 0.5 * y / h as f32;
            planes[2 * hw + p] = 0.4;
            planes[3 * hw + p] = depth;
        }
        let mut trainer = Trainer::new(ctx.clone(), Default::default());
        trainer.far_field = Some(super::far_gpu::GpuFarField::new(
            ctx.clone(),
            FarField::for_camera(
                &FarFieldConfig {
                    lr: 0.02,
                    ..Default::default()
                },
                &k,
            ),
        ));
        let target = Target::from_planes(&ctx, w, h, &planes);
        let mut views = vec![View::new(cam, trainer.pyramid(target, 1).unwrap())];
        let weights = LossWeights::default();
        let first = trainer.step(&map, &mut views, 0, &weights).unwrap().losses[0];
        let mut last = first;
        for _ in 0..80 {
            last = trainer.step(&map, &mut views, 0, &weights).unwrap().losses[0];
        }
        (first, last)
    };
    let (first, last) = fit(0.0);
    assert!(last < 0.2 * first, "no depth: loss {first} -> {last}");
    let (first, last) = fit(2.0);
    assert_eq!(
        first, last,
        "with depth everywhere the far field must not learn"
    );
}
