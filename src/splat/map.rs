//! The Gaussian map on the GPU: one f32 buffer of raw parameters, component-major
//! (`params[c * capacity + i]`, layout in `shaders/common.wgsl`), with its gradient and Adam
//! moments in the same layout so that growth, pruning and the optimiser stay in step.

use std::sync::Arc;

use crate::gpu::kernels::common::{
    PARAM_COLOR, PARAM_LOG_SCALE, PARAM_MEAN, PARAM_OPACITY, PARAM_ROTATION,
};
use crate::gpu::{GpuContext, GpuError};

/// Components per Gaussian: mean 3, log-scale 3, quaternion 4 (x, y, z, w), RGB 3, opacity
/// logit 1, at the offsets `PARAM_*` that common.wgsl names.
pub const NUM_PARAMS: usize = crate::gpu::kernels::common::NUM_PARAMS as usize;

/// Where each group of components starts in [`Gaussian::to_array`] (and in the buffers).
const MEAN: usize = PARAM_MEAN as usize;
const LOG_SCALE: usize = PARAM_LOG_SCALE as usize;
const ROTATION: usize = PARAM_ROTATION as usize;
const COLOR: usize = PARAM_COLOR as usize;
const OPACITY: usize = PARAM_OPACITY as usize;

/// One Gaussian's raw parameters (activations are applied in the kernels).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Gaussian {
    pub mean: [f32; 3],
    pub log_scale: [f32; 3],
    /// Unnormalised quaternion (x, y, z, w).
    pub rotation: [f32; 4],
    pub color: [f32; 3],
    pub opacity_logit: f32,
}

impl Gaussian {
    pub fn to_array(&self) -> [f32; NUM_PARAMS] {
        let mut a = [0.0; NUM_PARAMS];
        a[MEAN..MEAN + 3].copy_from_slice(&self.mean);
        a[LOG_SCALE..LOG_SCALE + 3].copy_from_slice(&self.log_scale);
        a[ROTATION..ROTATION + 4].copy_from_slice(&self.rotation);
        a[COLOR..COLOR + 3].copy_from_slice(&self.color);
        a[OPACITY] = self.opacity_logit;
        a
    }

    pub fn from_array(a: &[f32; NUM_PARAMS]) -> Self {
        Self {
            mean: std::array::from_fn(|k| a[MEAN + k]),
            log_scale: std::array::from_fn(|k| a[LOG_SCALE + k]),
            rotation: std::array::from_fn(|k| a[ROTATION + k]),
            color: std::array::from_fn(|k| a[COLOR + k]),
            opacity_logit: a[OPACITY],
        }
    }

    pub fn opacity(&self) -> f32 {
        1.0 / (1.0 + (-self.opacity_logit).exp())
    }
}

/// Gaussians on the GPU with growable capacity; `keyframe[i]` is the keyframe that spawned i
/// (loop closure moves Gaussians with their keyframe).
pub struct GaussianMap {
    ctx: Arc<GpuContext>,
    capacity: u32,
    len: u32,
    pub(crate) params: wgpu::Buffer,
    pub(crate) grads: wgpu::Buffer,
    pub(crate) adam_m: wgpu::Buffer,
    pub(crate) adam_v: wgpu::Buffer,
    /// f32 per slot: each Gaussian's factor on the position learning rate (1 when added;
    /// lowered by `optim.map_adam.mean_rate_decay`, `shaders/adam_rate_decay.wgsl`).
    pub(crate) mean_rate: wgpu::Buffer,
    keyframe: Vec<u32>,
    /// Bumped whenever buffers or indices change, so stale forward passes are detected.
    generation: u64,
}

fn table(ctx: &GpuContext, label: &str, capacity: u32) -> wgpu::Buffer {
    ctx.storage_buffer(label, (NUM_PARAMS as u64) * capacity as u64 * 4)
}

impl GaussianMap {
    pub fn new(ctx: Arc<GpuContext>, capacity: u32) -> Self {
        let capacity = capacity.max(256);
        Self {
            params: table(&ctx, "params", capacity),
            grads: table(&ctx, "grads", capacity),
            adam_m: table(&ctx, "adam_m", capacity),
            adam_v: table(&ctx, "adam_v", capacity),
            mean_rate: ctx.storage_buffer("mean_rate", capacity as u64 * 4),
            ctx,
            capacity,
            len: 0,
            keyframe: Vec::new(),
            generation: 0,
        }
    }

    /// Changes whenever Gaussians are added or removed or buffers are reallocated: a render
    /// made before such a change must not be back-propagated into the map.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    pub fn len(&self) -> usize {
        self.len as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> u32 {
        self.capacity
    }

    pub fn keyframes(&self) -> &[u32] {
        &self.keyframe
    }

    /// Reallocates to at least `needed` slots, moving every component column (GPU copies only).
    fn grow(&mut self, needed: u32) {
        if needed <= self.capacity {
            return;
        }
        let new_cap = needed.max(self.capacity * 3 / 2).next_multiple_of(256);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let old_cap = self.capacity as u64;
        let col = self.len as u64 * 4;
        for buf in [
            &mut self.params,
            &mut self.grads,
            &mut self.adam_m,
            &mut self.adam_v,
        ] {
            let new = table(&self.ctx, "gaussians", new_cap);
            if col > 0 {
                for c in 0..NUM_PARAMS as u64 {
                    enc.copy_buffer_to_buffer(
                        buf,
                        c * old_cap * 4,
                        &new,
                        c * new_cap as u64 * 4,
                        col,
                    );
                }
            }
            *buf = new;
        }
        let rate = self.ctx.storage_buffer("mean_rate", new_cap as u64 * 4);
        if col > 0 {
            enc.copy_buffer_to_buffer(&self.mean_rate, 0, &rate, 0, col);
        }
        self.mean_rate = rate;
        self.ctx.queue.submit([enc.finish()]);
        self.capacity = new_cap;
    }

    /// Appends Gaussians spawned by `keyframe`, with fresh (zero) optimiser state.
    pub fn add(&mut self, gaussians: &[Gaussian], keyframe: u32) {
        if gaussians.is_empty() {
            return;
        }
        let n = gaussians.len() as u32;
        self.grow(self.len + n);
        let rows: Vec<[f32; NUM_PARAMS]> = gaussians.iter().map(Gaussian::to_array).collect();
        let zeros = vec![0f32; gaussians.len()];
        for c in 0..NUM_PARAMS {
            let column: Vec<f32> = rows.iter().map(|r| r[c]).collect();
            let offset = (c as u64 * self.capacity as u64 + self.len as u64) * 4;
            self.ctx
                .queue
                .write_buffer(&self.params, offset, bytemuck::cast_slice(&column));
            for buf in [&self.grads, &self.adam_m, &self.adam_v] {
                self.ctx
                    .queue
                    .write_buffer(buf, offset, bytemuck::cast_slice(&zeros));
            }
        }
        self.ctx.queue.write_buffer(
            &self.mean_rate,
            self.len as u64 * 4,
            bytemuck::cast_slice(&vec![1f32; gaussians.len()]),
        );
        self.keyframe
            .extend(std::iter::repeat_n(keyframe, gaussians.len()));
        self.len += n;
        self.generation += 1;
    }

    fn read_table(&self, buf: &wgpu::Buffer) -> Result<Vec<f32>, GpuError> {
        self.ctx
            .read_buffer::<f32>(buf, NUM_PARAMS * self.capacity as usize)
    }

    fn rows(&self, data: &[f32]) -> Vec<[f32; NUM_PARAMS]> {
        let cap = self.capacity as usize;
        (0..self.len())
            .map(|i| std::array::from_fn(|c| data[c * cap + i]))
            .collect()
    }

    /// Copies the map back to the CPU (export, pruning, tests).
    pub fn read(&self) -> Result<Vec<Gaussian>, GpuError> {
        Ok(self
            .rows(&self.read_table(&self.params)?)
            .iter()
            .map(Gaussian::from_array)
            .collect())
    }

    /// The accumulated gradient of every Gaussian, in the parameter layout.
    pub fn read_grads(&self) -> Result<Vec<Gaussian>, GpuError> {
        Ok(self
            .rows(&self.read_table(&self.grads)?)
            .iter()
            .map(Gaussian::from_array)
            .collect())
    }

    /// Overwrites all parameters (same count), keeping optimiser state.
    pub fn write(&mut self, gaussians: &[Gaussian]) {
        assert_eq!(
            gaussians.len(),
            self.len(),
            "write keeps the count; use add/remove"
        );
        let rows: Vec<[f32; NUM_PARAMS]> = gaussians.iter().map(Gaussian::to_array).collect();
        for c in 0..NUM_PARAMS {
            let column: Vec<f32> = rows.iter().map(|r| r[c]).collect();
            let offset = c as u64 * self.capacity as u64 * 4;
            self.ctx
                .queue
                .write_buffer(&self.params, offset, bytemuck::cast_slice(&column));
        }
    }

    /// Removes every Gaussian whose `remove[i]` is true, keeping parameters, gradients and Adam
    /// moments of the survivors aligned. Pruning is rare (once per keyframe), so this compacts
    /// on the CPU.
    pub fn remove(&mut self, remove: &[bool]) -> Result<usize, GpuError> {
        assert_eq!(remove.len(), self.len(), "one flag per Gaussian");
        let removed = remove.iter().filter(|r| **r).count();
        if removed == 0 {
            return Ok(0);
        }
        let keep: Vec<usize> = (0..self.len()).filter(|&i| !remove[i]).collect();
        let cap = self.capacity as usize;
        for buf in [&self.params, &self.grads, &self.adam_m, &self.adam_v] {
            let data = self.read_table(buf)?;
            let mut out = vec![0f32; NUM_PARAMS * cap];
            for c in 0..NUM_PARAMS {
                for (dst, &src) in keep.iter().enumerate() {
                    out[c * cap + dst] = data[c * cap + src];
                }
            }
            self.ctx
                .queue
                .write_buffer(buf, 0, bytemuck::cast_slice(&out));
        }
        let rate: Vec<f32> = self.ctx.read_buffer(&self.mean_rate, self.len())?;
        let kept: Vec<f32> = keep.iter().map(|&i| rate[i]).collect();
        self.ctx
            .queue
            .write_buffer(&self.mean_rate, 0, bytemuck::cast_slice(&kept));
        self.keyframe = keep.iter().map(|&i| self.keyframe[i]).collect();
        self.len = keep.len() as u32;
        self.generation += 1;
        Ok(removed)
    }

    /// Each Gaussian's factor on the position learning rate (tests, diagnostics).
    pub fn read_mean_rates(&self) -> Result<Vec<f32>, GpuError> {
        self.ctx.read_buffer(&self.mean_rate, self.len())
    }

    /// Records zeroing of the gradient table (start of an optimisation step).
    pub fn clear_grads(&self, enc: &mut wgpu::CommandEncoder) {
        enc.clear_buffer(&self.grads, 0, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;

    fn g(i: usize) -> Gaussian {
        let f = i as f32;
        Gaussian {
            mean: [f, -f, 2.0 * f],
            log_scale: [-1.0, -2.0, -3.0],
            rotation: [0.0, 0.0, 0.0, 1.0 + f],
            color: [0.1, 0.2, f],
            opacity_logit: -f,
        }
    }

    #[test]
    fn add_grow_remove_round_trip() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let mut map = GaussianMap::new(ctx, 10);
        let first: Vec<Gaussian> = (0..200).map(g).collect();
        map.add(&first, 0);
        let second: Vec<Gaussian> = (200..700).map(g).collect();
        map.add(&second, 1);
        assert!(map.capacity() >= 700);
        // The position-rate factors moved with the growth (a fresh buffer holds zeros).
        assert!(map.read_mean_rates().unwrap().iter().all(|r| *r == 1.0));
        let back = map.read().unwrap();
        assert_eq!(back.len(), 700);
        for (i, b) in back.iter().enumerate() {
            assert_eq!(*b, g(i));
        }
        let mask: Vec<bool> = (0..700).map(|i| i % 3 == 0).collect();
        assert_eq!(map.remove(&mask).unwrap(), 234);
        let back = map.read().unwrap();
        let expect: Vec<usize> = (0..700).filter(|i| i % 3 != 0).collect();
        assert_eq!(back.len(), expect.len());
        for (b, &i) in back.iter().zip(&expect) {
            assert_eq!(*b, g(i));
        }
        assert_eq!(map.keyframes()[0], 0);
        assert_eq!(*map.keyframes().last().unwrap(), 1);
        assert!(map
            .read_grads()
            .unwrap()
            .iter()
            .all(|x| *x == Gaussian::default()));
    }
}
