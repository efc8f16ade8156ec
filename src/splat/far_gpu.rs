//! The far field on the GPU: its texels and Adam state live in device buffers, so that a
//! training step builds each view's backdrop, accumulates the view's gradient into the
//! texels and updates them without reading an image back or waiting on the device (the CPU
//! version cost two read-backs and a per-pixel trigonometric loop per view per step).
//! [`FarField`] stays the host copy — observations (once per keyframe), export, coverage —
//! and the oracle the kernels are tested against (`far_backdrop.wgsl`, `far_accumulate.wgsl`,
//! `far_adam.wgsl`).

use std::sync::Arc;

use ::image::RgbImage;

use crate::gpu::kernels::{far_accumulate, far_adam, far_backdrop, far_common::FarParams};
use crate::gpu::{dispatch, grid_1d, GpuContext, GpuError, Workspace};

use super::far::FarField;
use super::loss::Target;
use super::raster::Camera;

/// The far field's three kernels and its device state, beside the host copy.
///
/// Inputs per view: the camera, and for learning the loss's dL/dC, the render's final
/// transmittance and the view's target (its depth plane says which pixels the far field may
/// learn from). Output: a backdrop buffer per view (planar r, g, b) for
/// [`Rasterizer::forward_over`](super::raster::Rasterizer::forward_over).
pub struct GpuFarField {
    ctx: Arc<GpuContext>,
    host: FarField,
    /// The device's texels and moments are newer than `host`'s (a step ran since the last pull).
    host_stale: bool,
    /// Interleaved rgb per texel (f32 × 3), then the moments alike, then a u32 each.
    texels: wgpu::Buffer,
    m: wgpu::Buffer,
    v: wgpu::Buffer,
    steps: wgpu::Buffer,
    grad: wgpu::Buffer,
    touched: wgpu::Buffer,
    backdrop: wgpu::ComputePipeline,
    accumulate: wgpu::ComputePipeline,
    adam: wgpu::ComputePipeline,
    /// Its per-view buffers (backdrops, parameters), kept across the trainer's steps.
    ws: Workspace,
}

impl GpuFarField {
    /// Uploads `host` (texels, moments and step counts).
    pub fn new(ctx: Arc<GpuContext>, host: FarField) -> Self {
        let n = (host.width() * host.height()) as u64;
        let buffer = |label: &str, per_texel: u64| ctx.storage_buffer(label, 4 * per_texel * n);
        let s = Self {
            texels: buffer("far_texels", 3),
            m: buffer("far_m", 3),
            v: buffer("far_v", 3),
            steps: buffer("far_steps", 1),
            // Storage buffers start zeroed: no gradient, nothing touched.
            grad: buffer("far_grad", 3),
            touched: buffer("far_touched", 1),
            backdrop: ctx.stage_pipeline(&far_backdrop::KERNEL),
            // Float atomics where the device has them (`GpuContext::defs`).
            accumulate: ctx.stage_pipeline(&far_accumulate::KERNEL),
            adam: ctx.stage_pipeline(&far_adam::KERNEL),
            host,
            host_stale: false,
            ws: Workspace::pooled(),
            ctx,
        };
        s.push();
        s
    }

    pub fn width(&self) -> u32 {
        self.host.width()
    }

    pub fn height(&self) -> u32 {
        self.host.height()
    }

    /// Fraction of texels some observation has initialised (kept on the host: only
    /// observations change it).
    pub fn coverage(&self) -> f64 {
        self.host.coverage()
    }

    /// Adam's step on a texel's colour.
    pub fn lr(&self) -> f32 {
        self.host.lr
    }

    fn uniform(&self, ws: &Workspace, camera: &Camera) -> wgpu::Buffer {
        let k = &camera.intrinsics;
        let r = glam::DMat3::from_quat(camera.t_cw.rotation.inverse());
        // Rows of R_wc: WGSL dots each with the camera ray.
        let row = |i: usize| {
            let v = r.row(i);
            [v.x as f32, v.y as f32, v.z as f32, 0.0]
        };
        ws.uniform(
            &self.ctx,
            "far_params",
            &FarParams {
                r_wc0: row(0),
                r_wc1: row(1),
                r_wc2: row(2),
                intrinsics: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
                width: k.width,
                height: k.height,
                tex_w: self.width(),
                tex_h: self.height(),
                lr: self.host.lr,
                texels: self.width() * self.height(),
                _pad0: 0,
                _pad1: 0,
            },
        )
    }

    /// Starts a round of its workspace: the backdrops it gave before are done with (the
    /// trainer's step).
    pub fn recycle(&self) {
        self.ws.recycle();
    }

    /// The backdrop `camera` sees (planar r, g, b, `3 × H × W`), computed on the device.
    pub fn backdrop(&self, camera: &Camera) -> wgpu::Buffer {
        self.backdrop_in(&Workspace::fresh(), camera)
    }

    /// Buffers its step workspace has created so far.
    pub fn buffers_created(&self) -> u64 {
        self.ws.created()
    }

    /// [`backdrop`](Self::backdrop) for an optimisation step: in buffers kept across steps,
    /// valid until the next [`recycle`](Self::recycle).
    pub fn backdrop_for_step(&self, camera: &Camera) -> wgpu::Buffer {
        self.backdrop_in(&self.ws, camera)
    }

    fn backdrop_in(&self, ws: &Workspace, camera: &Camera) -> wgpu::Buffer {
        let _span = tracing::trace_span!("far_backdrop").entered();
        let hw = camera.width() * camera.height();
        let out = ws.storage(&self.ctx, "backdrop", 3 * 4 * hw as u64);
        let u = self.uniform(ws, camera);
        let bg = self.ctx.bind(
            &self.backdrop,
            &far_backdrop::Bindings {
                fp: &u,
                texels: &self.texels,
                backdrop: &out,
            },
        );
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let grid = grid_1d(hw, far_backdrop::WORKGROUP_SIZE[0]);
        dispatch(&mut enc, &self.backdrop, &bg, grid);
        self.ctx.queue.submit([enc.finish()]);
        out
    }

    /// Encodes one view's gradient into the texels' accumulator: `v_color` the loss's planar
    /// dL/dC (at least 3 planes), `final_t` the render's transmittance, `target` the view's
    /// target at the render's size (pixels with depth teach the far field nothing).
    pub fn accumulate(
        &self,
        enc: &mut wgpu::CommandEncoder,
        camera: &Camera,
        v_color: &wgpu::Buffer,
        final_t: &wgpu::Buffer,
        target: &Target,
    ) {
        let _span = tracing::trace_span!("far_accumulate").entered();
        debug_assert_eq!(
            (target.width, target.height),
            (camera.width(), camera.height())
        );
        let u = self.uniform(&self.ws, camera);
        let bg = self.ctx.bind(
            &self.accumulate,
            &far_accumulate::Bindings {
                fp: &u,
                v_color,
                final_t,
                target_planes: &target.planes,
                grad: &self.grad,
                touched: &self.touched,
            },
        );
        let pixels = camera.width() * camera.height();
        let grid = grid_1d(pixels, far_accumulate::WORKGROUP_SIZE[0]);
        dispatch(enc, &self.accumulate, &bg, grid);
    }

    /// Encodes one Adam update of the texels that received a gradient (and clears it).
    pub fn step(&mut self, enc: &mut wgpu::CommandEncoder) {
        let _span = tracing::trace_span!("far_adam").entered();
        let n = self.width() * self.height();
        // The camera part of the uniform is unused here.
        let u = self.ws.uniform(
            &self.ctx,
            "far_params",
            &FarParams {
                lr: self.host.lr,
                texels: n,
                tex_w: self.width(),
                tex_h: self.height(),
                ..bytemuck::Zeroable::zeroed()
            },
        );
        let bg = self.ctx.bind(
            &self.adam,
            &far_adam::Bindings {
                fp: &u,
                texels: &self.texels,
                grad: &self.grad,
                touched: &self.touched,
                m: &self.m,
                v: &self.v,
                steps: &self.steps,
            },
        );
        dispatch(
            enc,
            &self.adam,
            &bg,
            grid_1d(n, far_adam::WORKGROUP_SIZE[0]),
        );
        self.host_stale = true;
    }

    /// Initialises texels from a view's `keep` pixels as [`FarField::observe`] does, on the
    /// host (once per keyframe: the breadth-first extrapolation is no GPU work), with the
    /// device's state read first and written back after. Returns the texels initialised.
    pub fn observe(
        &mut self,
        camera: &Camera,
        rgb: &RgbImage,
        keep: impl Fn(usize) -> bool,
    ) -> Result<usize, GpuError> {
        self.pull()?;
        let n = self.host.observe(camera, rgb, keep);
        self.push();
        Ok(n)
    }

    /// The far field as it stands (texels read from the device when a step ran since).
    pub fn snapshot(&self) -> Result<FarField, GpuError> {
        let mut f = self.host.clone();
        if self.host_stale {
            let n = 3 * (self.width() * self.height()) as usize;
            let texels: Vec<f32> = self.ctx.read_buffer(&self.texels, n)?;
            f.set_texels(&texels);
        }
        Ok(f)
    }

    /// Brings the host copy up to date with the device (texels, moments, step counts), with
    /// one wait.
    fn pull(&mut self) -> Result<(), GpuError> {
        if !self.host_stale {
            return Ok(());
        }
        let n = (self.width() * self.height()) as u64;
        let rgb = 3 * 4 * n;
        let data = self.ctx.read_ranges(&[
            (&self.texels, rgb),
            (&self.m, rgb),
            (&self.v, rgb),
            (&self.steps, 4 * n),
        ])?;
        let (rgb, n) = (rgb as usize, n as usize);
        let part = |k: usize, len: usize| &data[k * rgb..k * rgb + len];
        let texels: Vec<f32> = bytemuck::pod_collect_to_vec(part(0, rgb));
        let m: Vec<f32> = bytemuck::pod_collect_to_vec(part(1, rgb));
        let v: Vec<f32> = bytemuck::pod_collect_to_vec(part(2, rgb));
        let steps: Vec<u32> = bytemuck::pod_collect_to_vec(part(3, 4 * n));
        self.host.set_texels(&texels);
        self.host.set_adam_state(&m, &v, &steps);
        self.host_stale = false;
        Ok(())
    }

    /// Writes the host copy to the device.
    fn push(&self) {
        let q = &self.ctx.queue;
        let (texels, m, v, steps) = self.host.adam_state();
        q.write_buffer(&self.texels, 0, bytemuck::cast_slice(texels));
        q.write_buffer(&self.m, 0, bytemuck::cast_slice(m));
        q.write_buffer(&self.v, 0, bytemuck::cast_slice(v));
        q.write_buffer(&self.steps, 0, bytemuck::cast_slice(steps));
    }
}

#[cfg(test)]
mod tests;
