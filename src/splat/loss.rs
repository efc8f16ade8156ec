//! The training objective on the GPU (`shaders/loss_*.wgsl`, paper Eqs. 8–9 per view) and the image
//! pyramid (`shaders/pyramid.wgsl`) used for coarse-to-fine optimisation.

use std::sync::Arc;

use crate::gpu::kernels::{
    loss_blur_h, loss_blur_products,
    loss_common::{LossParams, PARTIAL_PLANES, PIXEL_TERMS, PRODUCT_PLANES},
    loss_gradient, loss_ssim_terms,
    pyramid::{self, PyramidParams},
};
use crate::gpu::{dispatch, grid_1d, GpuContext, GpuError, Reduce, Workspace};
use crate::image::DepthImage;

use super::exposure::{AffineRows, IDENTITY_ROWS};
use super::raster::GRAD_PLANES;

pub use crate::config::LossWeights;

/// A target view on the GPU: planar r, g, b, depth (0 = no measurement) at one resolution.
pub struct Target {
    pub width: u32,
    pub height: u32,
    pub planes: wgpu::Buffer,
    pub valid_depth: u32,
    /// Per pixel: has a depth measurement (kept on the CPU, where every constructor has the
    /// depth anyway, so that the far field's gradient mask needs no read-back per step).
    pub measured: Vec<bool>,
}

impl Target {
    /// Uploads an RGB image (8-bit) and optional depth in metres of the same size.
    pub fn upload(
        ctx: &GpuContext,
        rgb: &::image::RgbImage,
        depth: Option<&DepthImage>,
    ) -> Result<Self, GpuError> {
        let (w, h) = rgb.dimensions();
        let hw = (w * h) as usize;
        let mut planes = vec![0f32; 4 * hw];
        for (p, px) in rgb.pixels().enumerate() {
            for c in 0..3 {
                planes[c * hw + p] = px[c] as f32 / 255.0;
            }
        }
        let mut valid = 0;
        let mut measured = vec![false; hw];
        if let Some(d) = depth {
            if (d.width, d.height) != (w, h) {
                return Err(GpuError::InvalidInput(format!(
                    "depth is {}x{} but colour is {w}x{h}",
                    d.width, d.height
                )));
            }
            for (p, &z) in d.data.iter().enumerate() {
                if z.is_finite() && z > 0.0 {
                    planes[3 * hw + p] = z;
                    measured[p] = true;
                    valid += 1;
                }
            }
        }
        Ok(Self {
            width: w,
            height: h,
            planes: ctx.storage_buffer_init("target", &planes),
            valid_depth: valid,
            measured,
        })
    }

    /// From planar f32 data (r, g, b, depth), for tests and synthetic targets.
    pub fn from_planes(ctx: &GpuContext, width: u32, height: u32, planes: &[f32]) -> Self {
        let hw = (width * height) as usize;
        assert_eq!(planes.len(), 4 * hw);
        let measured: Vec<bool> = planes[3 * hw..].iter().map(|z| *z > 0.0).collect();
        Self {
            width,
            height,
            planes: ctx.storage_buffer_init("target", planes),
            valid_depth: measured.iter().filter(|m| **m).count() as u32,
            measured,
        }
    }
}

/// Result buffers of one view's loss: the gradient image for the rasterizer's backward pass and
/// the [`LOSS_SUMS`] sums of [`LossSums`] that stay on the GPU until read.
pub struct LossOutput {
    pub v_render: wgpu::Buffer,
    pub sums: wgpu::Buffer,
}

/// Floats in [`LossOutput::sums`].
pub const LOSS_SUMS: usize = PIXEL_TERMS as usize;

/// A view's loss and the gradients of its own parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossSums {
    pub loss: f32,
    /// dL/dE of the exposure `E = [M | t]`, row by row.
    pub v_exposure: [f32; 12],
    /// dL/d(s, o) of the target depth `s·D* + o`.
    pub v_depth_affine: [f32; 2],
}

impl LossSums {
    /// From the [`LOSS_SUMS`] floats of [`LossOutput::sums`].
    pub fn from_slice(v: &[f32]) -> Self {
        assert_eq!(v.len(), LOSS_SUMS, "the loss's sums");
        Self {
            loss: v[0],
            v_exposure: std::array::from_fn(|k| v[1 + k]),
            v_depth_affine: [v[13], v[14]],
        }
    }
}

impl LossOutput {
    /// The sums; waits for the GPU.
    pub fn read(&self, ctx: &GpuContext) -> Result<LossSums, GpuError> {
        let v: Vec<f32> = ctx.read_buffer(&self.sums, LOSS_SUMS)?;
        Ok(LossSums::from_slice(&v))
    }
}

/// Stage: the objective and its gradient w.r.t. the rendered colour and depth, for a view with
/// exposure `x = M·C + t` ([`super::exposure`]) and the target depth as `s·D* + o`.
pub struct LossStage {
    ctx: Arc<GpuContext>,
    blur_products: wgpu::ComputePipeline,
    blur_h: wgpu::ComputePipeline,
    ssim_terms: wgpu::ComputePipeline,
    gradient: wgpu::ComputePipeline,
    reduce: Reduce,
    /// Fresh buffers, or (the trainer's) kept across steps.
    ws: Workspace,
}

impl LossStage {
    /// A loss stage that creates its buffers for each loss.
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self::with_workspace(ctx, Workspace::fresh())
    }

    /// A loss stage for an optimisation loop (see [`Rasterizer::pooled`](super::raster::Rasterizer::pooled)).
    pub fn pooled(ctx: Arc<GpuContext>) -> Self {
        Self::with_workspace(ctx, Workspace::pooled())
    }

    /// Starts a round of a pooled stage: the losses it gave before are done with.
    pub fn recycle(&self) {
        self.ws.recycle();
    }

    /// Buffers its workspace has created.
    pub fn buffers_created(&self) -> u64 {
        self.ws.created()
    }

    fn with_workspace(ctx: Arc<GpuContext>, ws: Workspace) -> Self {
        Self {
            blur_products: ctx.stage_pipeline(&loss_blur_products::KERNEL),
            blur_h: ctx.stage_pipeline(&loss_blur_h::KERNEL),
            ssim_terms: ctx.stage_pipeline(&loss_ssim_terms::KERNEL),
            gradient: ctx.stage_pipeline(&loss_gradient::KERNEL),
            reduce: Reduce::new(&ctx),
            ws,
            ctx,
        }
    }

    fn uniform(
        &self,
        t: &Target,
        planes: u32,
        w: &LossWeights,
        exposure: &AffineRows,
        depth_affine: (f32, f32),
    ) -> wgpu::Buffer {
        let u = LossParams {
            width: t.width,
            height: t.height,
            planes,
            _pad0: 0,
            w_l1: w.l1,
            w_ssim: w.ssim,
            w_depth: w.depth,
            inv_valid_depth: if t.valid_depth > 0 {
                1.0 / t.valid_depth as f32
            } else {
                0.0
            },
            exposure: *exposure,
            depth_scale: depth_affine.0,
            depth_offset: depth_affine.1,
            ..bytemuck::Zeroable::zeroed()
        };
        self.ws.uniform(&self.ctx, "loss_params", &u)
    }

    /// Horizontal blur of `planes` planes (the vertical pass is fused into the consumer).
    fn blur_h(
        &self,
        enc: &mut wgpu::CommandEncoder,
        t: &Target,
        w: &LossWeights,
        input: &wgpu::Buffer,
        planes: u32,
    ) -> wgpu::Buffer {
        let ctx = &*self.ctx;
        let hw = (t.width * t.height) as u64;
        let u = self.uniform(t, planes, w, &IDENTITY_ROWS, (1.0, 0.0));
        let out = self.ws.storage(ctx, "blur_out", planes as u64 * hw * 4);
        let _span = tracing::trace_span!("loss_blur_h").entered();
        let bg = ctx.bind(
            &self.blur_h,
            &loss_blur_h::Bindings {
                lp: &u,
                input,
                output: &out,
            },
        );
        let grid = grid_1d(planes * t.width * t.height, loss_blur_h::WORKGROUP_SIZE[0]);
        dispatch(enc, &self.blur_h, &bg, grid);
        out
    }

    /// Records the loss of `render` (the rasterizer's planar output, r g b depth …, at the
    /// target's size) against `target`, with the view's exposure `E = [M | t]`
    /// ([`IDENTITY_ROWS`] leaves the render as it is) and depth scale and offset (s, o; (1, 0)
    /// leaves the target depth as it is).
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        render: &wgpu::Buffer,
        target: &Target,
        weights: &LossWeights,
        exposure: &AffineRows,
        depth_affine: (f32, f32),
    ) -> LossOutput {
        let ctx = &*self.ctx;
        let hw = (target.width * target.height) as u64;
        let u = self.uniform(target, 0, weights, exposure, depth_affine);
        let pixels = target.width * target.height;
        let blurred = self
            .ws
            .storage(ctx, "ssim_maps", PRODUCT_PLANES as u64 * hw * 4);
        {
            let _span = tracing::trace_span!("loss_blur_products").entered();
            let bg = ctx.bind(
                &self.blur_products,
                &loss_blur_products::Bindings {
                    lp: &u,
                    render,
                    target_planes: &target.planes,
                    products_h: &blurred,
                },
            );
            let grid = grid_1d(pixels, loss_blur_products::WORKGROUP_SIZE[0]);
            dispatch(enc, &self.blur_products, &bg, grid);
        }
        let partials = self
            .ws
            .storage(ctx, "ssim_partials", PARTIAL_PLANES as u64 * hw * 4);
        let pixel_terms = self
            .ws
            .storage(ctx, "pixel_terms", PIXEL_TERMS as u64 * hw * 4);
        {
            let _span = tracing::trace_span!("loss_ssim_terms").entered();
            let bg = ctx.bind(
                &self.ssim_terms,
                &loss_ssim_terms::Bindings {
                    lp: &u,
                    render,
                    target_planes: &target.planes,
                    blurred_h: &blurred,
                    partials: &partials,
                    pixel_terms: &pixel_terms,
                },
            );
            let grid = grid_1d(pixels, loss_ssim_terms::WORKGROUP_SIZE[0]);
            dispatch(enc, &self.ssim_terms, &bg, grid);
        }
        let blurred_partials = self.blur_h(enc, target, weights, &partials, PARTIAL_PLANES);
        let v_render = self
            .ws
            .storage(ctx, "v_render", GRAD_PLANES as u64 * hw * 4);
        {
            let _span = tracing::trace_span!("loss_gradient").entered();
            let bg = ctx.bind(
                &self.gradient,
                &loss_gradient::Bindings {
                    lp: &u,
                    render,
                    target_planes: &target.planes,
                    blurred_h: &blurred_partials,
                    v_render: &v_render,
                    pixel_terms: &pixel_terms,
                },
            );
            let grid = grid_1d(pixels, loss_gradient::WORKGROUP_SIZE[0]);
            dispatch(enc, &self.gradient, &bg, grid);
        }
        let sums = self.reduce.encode(
            ctx,
            &self.ws,
            enc,
            &pixel_terms,
            (hw as u32).max(1),
            PIXEL_TERMS,
            PIXEL_TERMS,
        );
        LossOutput { v_render, sums }
    }
}

/// Stage: 2× downsampling of targets (colour by 2×2 mean, depth by the mean of valid samples).
pub struct PyramidStage {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
}

impl PyramidStage {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self {
            pipeline: ctx.stage_pipeline(&pyramid::KERNEL),
            ctx,
        }
    }

    /// Levels 0..levels of `target`: level l is downsampled by 2ˡ (sizes halve, rounding down,
    /// never below 1, so coordinates scale by exactly 2⁻ˡ). Each level's valid-depth count is
    /// read back once here, when the pyramid is built.
    pub fn build(&self, target: Target, levels: usize) -> Result<Vec<Target>, GpuError> {
        let ctx = &*self.ctx;
        let mut out = vec![target];
        for _ in 1..levels {
            let prev = out.last().unwrap();
            let (w, h) = ((prev.width / 2).max(1), (prev.height / 2).max(1));
            let u = ctx.uniform_buffer(
                "pyramid_params",
                &PyramidParams {
                    in_w: prev.width,
                    in_h: prev.height,
                    out_w: w,
                    out_h: h,
                    planes: 4,
                    depth_from: 3,
                    _pad0: 0,
                    _pad1: 0,
                },
            );
            let planes = ctx.storage_buffer("pyramid_level", 4 * (w * h) as u64 * 4);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let _span = tracing::trace_span!("pyramid").entered();
                let bg = ctx.bind(
                    &self.pipeline,
                    &pyramid::Bindings {
                        pp: &u,
                        input: &prev.planes,
                        output: &planes,
                    },
                );
                let grid = grid_1d(4 * w * h, pyramid::WORKGROUP_SIZE[0]);
                dispatch(&mut enc, &self.pipeline, &bg, grid);
            }
            ctx.queue.submit([enc.finish()]);
            // The depth term normalises by the number of valid pixels: count them once here
            // (targets are built once per keyframe, not per iteration).
            let hw = (w * h) as usize;
            let data: Vec<f32> = ctx.read_buffer(&planes, 4 * hw)?;
            let measured: Vec<bool> = data[3 * hw..].iter().map(|z| *z > 0.0).collect();
            out.push(Target {
                width: w,
                height: h,
                planes,
                valid_depth: measured.iter().filter(|m| **m).count() as u32,
                measured,
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;
    use crate::splat::reference as r;
    use crate::splat::tests::Lcg;

    /// The SSIM window written into loss_common.wgsl is the reference's, tap for tap in f32.
    #[test]
    fn wgsl_ssim_window_is_the_reference_window() {
        let reference: Vec<f32> = r::ssim_window().iter().map(|&w| w as f32).collect();
        assert_eq!(
            crate::gpu::kernels::loss_common::SSIM_WINDOW.to_vec(),
            reference
        );
    }

    #[test]
    fn loss_and_gradient_match_reference_with_exposure_and_depth_affine() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let stage = LossStage::new(ctx.clone());
        let gain = |a: f32, b: f32| crate::splat::exposure::Exposure::Gain { a, b }.rows();
        let affine: AffineRows = [
            [1.1, 0.05, -0.02, 0.03],
            [-0.04, 0.9, 0.06, -0.05],
            [0.02, -0.03, 1.05, 0.01],
        ];
        for (seed, w, h, exposure, depth_affine) in [
            (1u64, 37u32, 29u32, IDENTITY_ROWS, (1.0f32, 0.0f32)),
            (2, 24, 16, gain(0.3, -0.05), (1.1, -0.05)),
            (3, 13, 11, gain(-0.2, 0.1), (0.9, 0.2)),
            (4, 21, 17, affine, (1.0, 0.0)),
        ] {
            let hw = (w * h) as usize;
            let mut rng = Lcg::new(seed);
            let mut render = vec![0f32; 5 * hw];
            let mut target = vec![0f32; 4 * hw];
            for v in render.iter_mut().take(3 * hw) {
                *v = rng.next() as f32;
            }
            for v in target.iter_mut().take(3 * hw) {
                *v = rng.next() as f32;
            }
            for p in 0..hw {
                render[3 * hw + p] = rng.range(0.5, 3.0) as f32;
                target[3 * hw + p] = if rng.next() < 0.2 {
                    0.0
                } else {
                    rng.range(0.5, 3.0) as f32
                };
            }
            let weights = LossWeights {
                l1: 0.8,
                ssim: 0.2,
                depth: 0.3,
            };
            let t = Target::from_planes(&ctx, w, h, &target);
            let rb = ctx.storage_buffer_init("render", &render);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let out = stage.encode(&mut enc, &rb, &t, &weights, &exposure, depth_affine);
            ctx.queue.submit([enc.finish()]);
            let sums = out.read(&ctx).unwrap();
            let [v_s, v_o] = sums.v_depth_affine;
            let v: Vec<f32> = ctx.read_buffer(&out.v_render, 4 * hw).unwrap();

            let e: [[f64; 4]; 3] = exposure.map(|row| row.map(|x| x as f64));
            let c: Vec<[f64; 3]> = (0..hw)
                .map(|p| std::array::from_fn(|k| render[k * hw + p] as f64))
                .collect();
            let exposed = |e: &[[f64; 4]; 3]| -> Vec<[f64; 3]> {
                c.iter()
                    .map(|px| {
                        std::array::from_fn(|r| {
                            e[r][0] * px[0] + e[r][1] * px[1] + e[r][2] * px[2] + e[r][3]
                        })
                    })
                    .collect()
            };
            let x = exposed(&e);
            let y: Vec<[f64; 3]> = (0..hw)
                .map(|p| std::array::from_fn(|k| target[k * hw + p] as f64))
                .collect();
            let d: Vec<f64> = (0..hw).map(|p| render[3 * hw + p] as f64).collect();
            let raw: Vec<f64> = (0..hw).map(|p| target[3 * hw + p] as f64).collect();
            // The reference sees the target depth as the view rescales it (holes stay holes).
            let rescaled = |s: f64, o: f64| -> Vec<f64> {
                raw.iter()
                    .map(|&z| if z > 0.0 { s * z + o } else { 0.0 })
                    .collect()
            };
            let (s0, o0) = (depth_affine.0 as f64, depth_affine.1 as f64);
            let dt = rescaled(s0, o0);
            let rw = r::LossWeights {
                l1: 0.8,
                ssim: 0.2,
                depth: 0.3,
            };
            let terms = r::loss_terms(&x, &y, &d, &dt, w as usize, h as usize, rw);
            let grads = r::loss_gradients(&x, &y, &d, &dt, w as usize, h as usize, rw);
            assert!(
                (sums.loss as f64 - terms.total).abs() < 1e-5,
                "loss {} vs {}",
                sums.loss,
                terms.total
            );
            let scale = grads
                .color
                .iter()
                .flatten()
                .fold(0.0f64, |m, g| m.max(g.abs()));
            // dL/dC = Mᵀ·dL/dx per pixel; dL/dE[r][k] = Σ_p dL/dx_r·(C, 1)_k.
            let mut ref_e = [[0f64; 4]; 3];
            for p in 0..hw {
                for k in 0..3 {
                    let want: f64 = (0..3).map(|r| grads.color[p][r] * e[r][k]).sum();
                    assert!(
                        (v[k * hw + p] as f64 - want).abs() < 1e-4 * scale,
                        "v_color[{p}][{k}]"
                    );
                }
                for (r, row) in ref_e.iter_mut().enumerate() {
                    for (k, g) in row.iter_mut().enumerate() {
                        *g += grads.color[p][r] * if k < 3 { c[p][k] } else { 1.0 };
                    }
                }
                assert!(
                    (v[3 * hw + p] as f64 - grads.depth[p]).abs() < 1e-7,
                    "v_depth[{p}]"
                );
            }
            // And directly: central differences of the f64 loss in each entry of E.
            let eps = 1e-6;
            for r in 0..3 {
                for k in 0..4 {
                    let got = sums.v_exposure[4 * r + k] as f64;
                    let want = ref_e[r][k];
                    assert!(
                        (got - want).abs() < 1e-4 * want.abs().max(1e-2),
                        "seed {seed}: dL/dE[{r}][{k}] {got} vs {want}"
                    );
                    let at = |delta: f64| {
                        let mut e2 = e;
                        e2[r][k] += delta;
                        r::loss_terms(&exposed(&e2), &y, &d, &dt, w as usize, h as usize, rw).total
                    };
                    let fd = (at(eps) - at(-eps)) / (2.0 * eps);
                    assert!(
                        (got - fd).abs() < 1e-3 * fd.abs().max(1e-2),
                        "seed {seed}: dL/dE[{r}][{k}] {got} vs fd {fd}"
                    );
                }
            }
            // The depth scale and offset: central differences of the f64 loss (its depth term
            // is piecewise linear in s and o; no pixel sits on a kink at these values).
            let loss_at_depth = |s: f64, o: f64| {
                r::loss_terms(&x, &y, &d, &rescaled(s, o), w as usize, h as usize, rw).total
            };
            let fd_s = (loss_at_depth(s0 + eps, o0) - loss_at_depth(s0 - eps, o0)) / (2.0 * eps);
            let fd_o = (loss_at_depth(s0, o0 + eps) - loss_at_depth(s0, o0 - eps)) / (2.0 * eps);
            assert!(fd_s.abs() > 1e-3 && fd_o.abs() > 1e-4, "{fd_s} {fd_o}");
            assert!(
                (v_s as f64 - fd_s).abs() < 1e-3 * fd_s.abs().max(1e-2),
                "dL/ds {v_s} vs fd {fd_s}"
            );
            assert!(
                (v_o as f64 - fd_o).abs() < 1e-3 * fd_o.abs().max(1e-2),
                "dL/do {v_o} vs fd {fd_o}"
            );
        }
    }

    #[test]
    fn pyramid_halves_colour_and_keeps_depth_holes_out() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let stage = PyramidStage::new(ctx.clone());
        let (w, h) = (5u32, 3u32);
        let hw = 15;
        let mut planes = vec![0f32; 4 * hw];
        for p in 0..hw {
            planes[p] = p as f32;
            planes[hw + p] = 1.0;
            planes[2 * hw + p] = 0.5;
            planes[3 * hw + p] = if p % 2 == 0 { 2.0 } else { 0.0 };
        }
        let levels = stage
            .build(Target::from_planes(&ctx, w, h, &planes), 3)
            .unwrap();
        assert_eq!((levels[1].width, levels[1].height), (2, 1));
        assert_eq!((levels[2].width, levels[2].height), (1, 1));
        let l1: Vec<f32> = ctx.read_buffer(&levels[1].planes, 8).unwrap();
        // Red of output (0,0) averages pixels 0, 1, 5, 6.
        assert_eq!(l1[0], (0.0 + 1.0 + 5.0 + 6.0) / 4.0);
        assert_eq!(l1[2], 1.0);
        // Depth averages only the valid samples (value 2 wherever present).
        assert_eq!(l1[6], 2.0);
        assert_eq!(levels[1].valid_depth, 2);
    }
}
