//! One optimisation step of the map (and optionally each view's pose and exposure) over a set
//! of views: the joint photometric + geometric objective of paper Eq. 9, coarse to fine.
//! Per step the GPU is waited on once per view (to size its intersection list) and once at
//! the end for a few scalars; images leave the GPU only for the far field's CPU update: its
//! backdrop goes up with every render, and a map step reads dL/dC and T back (two more waits
//! a view; about 0.6 MiB a view at 160×120).

use std::sync::Arc;

use crate::config::OptimConfig;
use crate::geometry::PinholeIntrinsics;
use crate::gpu::{GpuContext, GpuError};

use super::far::FarField;
use super::loss::{LossStage, LossWeights, PyramidStage, Target};
use super::map::GaussianMap;
use super::optim::{Adam, LearningRates, ViewOptimizer};
use super::raster::GRAD_PLANES;
use super::raster::{Camera, Rasterizer};

/// A training view: camera at full resolution, its target pyramid (level l is 2ˡ smaller),
/// the affine exposure (a, b) and what may be optimised.
pub struct View {
    pub camera: Camera,
    pub pyramid: Vec<Target>,
    pub exposure: (f32, f32),
    pub optimize_pose: bool,
    pub optimize_exposure: bool,
    optimizer: ViewOptimizer,
}

impl View {
    /// Pose and exposure learning rates default to [`OptimConfig`]'s (reference code).
    /// Panics on an empty pyramid (a view needs at least its full-resolution target).
    pub fn new(camera: Camera, pyramid: Vec<Target>) -> Self {
        assert!(
            !pyramid.is_empty(),
            "a view needs at least one pyramid level"
        );
        Self {
            camera,
            pyramid,
            exposure: (0.0, 0.0),
            optimize_pose: false,
            optimize_exposure: false,
            optimizer: ViewOptimizer::new(
                OptimConfig::default().pose_lr,
                OptimConfig::default().exposure_lr,
            ),
        }
    }

    /// Changes the pose learning rate in place (Adam's moments kept).
    pub fn set_pose_lr(&mut self, lr: f64) {
        self.optimizer.set_pose_lr(lr);
    }

    pub fn with_learning_rates(mut self, pose: f64, exposure: f64) -> Self {
        self.optimizer = ViewOptimizer::new(pose, exposure);
        self
    }

    /// The camera at pyramid level `level`. Level l averages 2ˡ×2ˡ blocks, so image
    /// coordinates scale by exactly 2⁻ˡ even where odd sizes dropped a last row or column.
    pub fn camera_at(&self, level: usize) -> Camera {
        let level = level.min(self.pyramid.len() - 1);
        let t = &self.pyramid[level];
        let s = 0.5f64.powi(level as i32);
        let k = &self.camera.intrinsics;
        Camera {
            intrinsics: PinholeIntrinsics::new(
                k.fx * s,
                k.fy * s,
                k.cx * s,
                k.cy * s,
                t.width,
                t.height,
            ),
            ..self.camera
        }
    }
}

/// What one step measured.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StepStats {
    /// Loss per view, before this step's update.
    pub losses: Vec<f32>,
    pub intersections: u64,
}

/// The stages of an optimisation step, built once per device.
pub struct Trainer {
    ctx: Arc<GpuContext>,
    pub raster: Rasterizer,
    pub loss: LossStage,
    pub pyramid: PyramidStage,
    pub adam: Adam,
    /// Composited behind the map in every step's render when present; learns in the steps
    /// that update the map, from target pixels without depth.
    pub far_field: Option<FarField>,
}

impl Trainer {
    pub fn new(ctx: Arc<GpuContext>, lr: LearningRates) -> Self {
        Self {
            raster: Rasterizer::new(ctx.clone()),
            loss: LossStage::new(ctx.clone()),
            pyramid: PyramidStage::new(ctx.clone()),
            adam: Adam::new(ctx.clone(), lr),
            far_field: None,
            ctx,
        }
    }

    /// The map's learning rates (Adam's).
    pub fn map_learning_rates(&self) -> LearningRates {
        self.adam.lr
    }

    /// Sets the map's learning rates for the following steps (a schedule); Adam's moments
    /// are kept.
    pub fn set_map_learning_rates(&mut self, lr: LearningRates) {
        self.adam.lr = lr;
    }

    /// Builds a `levels`-level pyramid for a target.
    pub fn pyramid(&self, target: Target, levels: usize) -> Result<Vec<Target>, GpuError> {
        self.pyramid.build(target, levels.max(1))
    }

    /// Forward + loss + backward for every view at pyramid `level`, then one Adam update of the
    /// map and of the views' poses/exposures that are optimised.
    pub fn step(
        &mut self,
        map: &GaussianMap,
        views: &mut [View],
        level: usize,
        weights: &LossWeights,
    ) -> Result<StepStats, GpuError> {
        self.step_with(map, views, level, weights, true)
    }

    /// As [`Trainer::step`]; with `update_map = false` the map stays fixed and only the views'
    /// poses and exposures move (rendering-based tracking).
    pub fn step_with(
        &mut self,
        map: &GaussianMap,
        views: &mut [View],
        level: usize,
        weights: &LossWeights,
        update_map: bool,
    ) -> Result<StepStats, GpuError> {
        let ctx = self.ctx.clone();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        map.clear_grads(&mut enc);
        ctx.queue.submit([enc.finish()]);
        let mut results = Vec::with_capacity(views.len());
        let mut far_inputs = Vec::new();
        let mut intersections = 0u64;
        for (i, view) in views.iter().enumerate() {
            let camera = view.camera_at(level);
            let target = &view.pyramid[level.min(view.pyramid.len() - 1)];
            let backdrop = self.far_field.as_ref().map(|f| f.backdrop(&ctx, &camera));
            let fwd = self.raster.forward_over(map, &camera, backdrop.as_ref())?;
            intersections += fwd.num_intersections as u64;
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let loss = self
                .loss
                .encode(&mut enc, &fwd.render, target, weights, view.exposure);
            let pose = self.raster.backward(&mut enc, map, &fwd, &loss.v_render)?;
            ctx.queue.submit([enc.finish()]);
            if update_map && backdrop.is_some() {
                far_inputs.push((i, camera, loss.v_render.clone(), fwd.final_t.clone()));
            }
            results.push((loss.sums, pose));
        }
        if update_map {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            self.adam.encode(&mut enc, map);
            ctx.queue.submit([enc.finish()]);
        }
        if let Some(far) = self.far_field.as_mut().filter(|_| !far_inputs.is_empty()) {
            for (i, camera, v_render, final_t) in &far_inputs {
                let hw = (camera.width() * camera.height()) as usize;
                let v: Vec<f32> = ctx.read_buffer(v_render, GRAD_PLANES as usize * hw)?;
                let t: Vec<f32> = ctx.read_buffer(final_t, hw)?;
                let pyramid = &views[*i].pyramid;
                let measured = &pyramid[level.min(pyramid.len() - 1)].measured;
                far.accumulate(camera, &v, &t, |p| !measured[p]);
            }
            far.step();
        }
        let wanted: Vec<(&wgpu::Buffer, usize)> =
            results.iter().flat_map(|(l, p)| [(l, 3), (p, 6)]).collect();
        let scalars = ctx.read_scalars(&wanted)?;
        let mut stats = StepStats {
            losses: Vec::with_capacity(views.len()),
            intersections,
        };
        for (v, pair) in views.iter_mut().zip(scalars.chunks(2)) {
            let (sums, pose) = (&pair[0], &pair[1]);
            stats.losses.push(sums[0]);
            if v.optimize_pose {
                let g: [f64; 6] = std::array::from_fn(|k| pose[k] as f64);
                v.camera.t_cw = v.optimizer.step_pose(&v.camera.t_cw, g);
            }
            if v.optimize_exposure {
                v.exposure = v
                    .optimizer
                    .step_exposure(v.exposure, [sums[1] as f64, sums[2] as f64]);
            }
        }
        Ok(stats)
    }
}
