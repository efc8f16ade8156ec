//! One optimisation step of the map (and optionally each view's pose and exposure) over a set
//! of views: the joint photometric + geometric objective of paper Eq. 10 (its terms Eqs. 8–9), coarse to fine.
//! Per step the GPU is waited on twice: once for every view's intersection count (to size
//! their intersection lists, `Rasterizer::project_many`) and once at the end for a few
//! scalars; no image leaves the GPU (the far field's backdrop, gradient and update run there
//! too, see `far_gpu`).

use std::sync::Arc;

use crate::config::OptimConfig;
use crate::geometry::PinholeIntrinsics;
use crate::gpu::{GpuContext, GpuError};

use super::exposure::Exposure;
use super::far_gpu::GpuFarField;
use super::loss::{LossStage, LossSums, LossWeights, PyramidStage, Target, LOSS_SUMS};
use super::map::GaussianMap;
use super::optim::{Adam, LearningRates, ViewOptimizer};
use super::raster::{Camera, Rasterizer};

/// A training view: camera at full resolution, its target pyramid (level l is 2ˡ smaller),
/// its exposure and what may be optimised.
pub struct View {
    pub camera: Camera,
    pub pyramid: Vec<Target>,
    /// The colour correction of its render in the loss (the identity unless learned).
    pub exposure: Exposure,
    /// The target depth as the loss sees it: `s·D* + o` (learned per keyframe where the
    /// prior's depth may be biased; (1, 0) otherwise).
    pub depth_affine: (f32, f32),
    pub optimize_pose: bool,
    pub optimize_exposure: bool,
    pub optimize_depth_affine: bool,
    /// Map-updating steps this view has trained in: its own schedule (depth weight, pyramid
    /// level) when `optim.per_keyframe_schedules` is on.
    pub steps_trained: u32,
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
            exposure: Exposure::default(),
            depth_affine: (1.0, 0.0),
            optimize_pose: false,
            optimize_exposure: false,
            optimize_depth_affine: false,
            steps_trained: 0,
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

    /// Sets the pose and exposure learning rates (fresh moments); the depth scale and
    /// offset's rate stays as [`View::with_depth_affine`] set it.
    pub fn with_learning_rates(mut self, pose: f64, exposure: f64) -> Self {
        let depth_affine_lr = self.optimizer.depth_affine_lr();
        self.optimizer = ViewOptimizer::new(pose, exposure);
        self.optimizer.set_depth_affine_lr(depth_affine_lr);
        self
    }

    /// Learns the target depth's scale and offset at `lr` (`None`: keeps them fixed).
    pub fn with_depth_affine(mut self, lr: Option<f64>) -> Self {
        self.optimize_depth_affine = lr.is_some();
        self.optimizer.set_depth_affine_lr(lr.unwrap_or(0.0));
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
    pub far_field: Option<GpuFarField>,
    /// This trainer's mapping slices so far (gpu::turns): the device time they held and the
    /// time they waited for their turn.
    pub turn_times: TurnTimes,
}

/// Device time of one user's mapping slices (gpu::turns), summed.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct TurnTimes {
    pub slices: u64,
    pub device_s: f64,
    pub waited_s: f64,
}

impl Trainer {
    pub fn new(ctx: Arc<GpuContext>, lr: LearningRates) -> Self {
        Self {
            raster: Rasterizer::new(ctx.clone()),
            loss: LossStage::new(ctx.clone()),
            pyramid: PyramidStage::new(ctx.clone()),
            adam: Adam::new(ctx.clone(), lr),
            far_field: None,
            turn_times: TurnTimes::default(),
            ctx,
        }
    }

    /// A trainer whose rasterizer and loss keep their buffers from step to step
    /// (`gpu::workspace`, recycled at each step's start; `optim.keep_buffers`).
    pub fn with_kept_buffers(ctx: Arc<GpuContext>, lr: LearningRates) -> Self {
        Self {
            raster: Rasterizer::pooled(ctx.clone()),
            loss: LossStage::pooled(ctx.clone()),
            ..Self::new(ctx, lr)
        }
    }

    /// Starts a round of the stages' workspaces: renders, losses and backdrops from before
    /// are done with (each step does this first; a caller that renders and steps by hand
    /// calls it per round).
    pub fn recycle(&self) {
        self.raster.recycle();
        self.loss.recycle();
        if let Some(f) = &self.far_field {
            f.recycle();
        }
    }

    /// Buffers the stages' workspaces have created so far (constant once steps repeat).
    pub fn buffers_created(&self) -> u64 {
        self.raster.buffers_created()
            + self.loss.buffers_created()
            + self.far_field.as_ref().map_or(0, |f| f.buffers_created())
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
        let schedule = vec![(level, *weights); views.len()];
        self.step_each(map, views, &schedule, update_map)
    }

    /// As [`Trainer::step_with`] with each view's own pyramid level and loss weights
    /// (`schedule[i]` for `views[i]`); a map-updating step counts in each view's
    /// `steps_trained`.
    pub fn step_each(
        &mut self,
        map: &GaussianMap,
        views: &mut [View],
        schedule: &[(usize, LossWeights)],
        update_map: bool,
    ) -> Result<StepStats, GpuError> {
        assert_eq!(
            schedule.len(),
            views.len(),
            "one level and weights per view"
        );
        let ctx = self.ctx.clone();
        // A step that updates the map is one mapping slice; one that moves only poses is
        // tracking, which mapping gives way to (gpu::turns).
        let (_slice, _tracking) = if update_map {
            (Some(ctx.turns().mapping()), None)
        } else {
            (None, Some(ctx.turns().tracking()))
        };
        self.recycle();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        map.clear_grads(&mut enc);
        ctx.queue.submit([enc.finish()]);
        let mut results = Vec::with_capacity(views.len());
        let mut intersections = 0u64;
        // Every view's projection first, then one wait for all their intersection counts.
        let cameras: Vec<_> = views
            .iter()
            .zip(schedule)
            .map(|(view, (level, _))| view.camera_at(*level))
            .collect();
        let backdrops: Vec<_> = cameras
            .iter()
            .map(|c| self.far_field.as_ref().map(|f| f.backdrop_for_step(c)))
            .collect();
        let inputs: Vec<_> = cameras
            .iter()
            .zip(&backdrops)
            .map(|(c, b)| (c, b.as_ref()))
            .collect();
        let projected = self.raster.project_many(map, &inputs)?;
        for ((((view, (level, weights)), camera), p), backdrop) in views
            .iter()
            .zip(schedule)
            .zip(&cameras)
            .zip(projected)
            .zip(&backdrops)
        {
            let level = *level;
            let camera = *camera;
            let fwd = self.raster.rasterize(map, p, &camera, backdrop.as_ref())?;
            let target = &view.pyramid[level.min(view.pyramid.len() - 1)];
            intersections += fwd.num_intersections as u64;
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let loss = self.loss.encode(
                &mut enc,
                &fwd.render,
                target,
                weights,
                &view.exposure.rows(),
                view.depth_affine,
            );
            let pose = self.raster.backward(&mut enc, map, &fwd, &loss.v_render)?;
            // The far field learns in the steps that update the map, from its view's pixels
            // without depth.
            if let Some(far) = self.far_field.as_ref().filter(|_| update_map) {
                far.accumulate(&mut enc, &camera, &loss.v_render, &fwd.final_t, target);
            }
            ctx.queue.submit([enc.finish()]);
            results.push((loss.sums, pose));
        }
        if update_map {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            self.adam.encode(&mut enc, map);
            if let Some(far) = self.far_field.as_mut() {
                far.step(&mut enc);
            }
            ctx.queue.submit([enc.finish()]);
        }
        let wanted: Vec<(&wgpu::Buffer, usize)> = results
            .iter()
            .flat_map(|(l, p)| [(l, LOSS_SUMS), (p, 6)])
            .collect();
        let scalars = ctx.read_scalars(&wanted)?;
        let mut stats = StepStats {
            losses: Vec::with_capacity(views.len()),
            intersections,
        };
        for (v, pair) in views.iter_mut().zip(scalars.chunks(2)) {
            let (sums, pose) = (LossSums::from_slice(&pair[0]), &pair[1]);
            stats.losses.push(sums.loss);
            v.steps_trained += update_map as u32;
            if v.optimize_pose {
                let g: [f64; 6] = std::array::from_fn(|k| pose[k] as f64);
                v.camera.t_cw = v.optimizer.step_pose(&v.camera.t_cw, g);
            }
            if v.optimize_exposure {
                v.exposure = v.optimizer.step_exposure(v.exposure, &sums.v_exposure);
            }
            if v.optimize_depth_affine {
                let [s, o] = sums.v_depth_affine;
                v.depth_affine = v
                    .optimizer
                    .step_depth_affine(v.depth_affine, [s as f64, o as f64]);
            }
        }
        if let Some(slice) = &_slice {
            self.turn_times.slices += 1;
            self.turn_times.device_s += slice.held().as_secs_f64();
            self.turn_times.waited_s += slice.waited().as_secs_f64();
        }
        Ok(stats)
    }
}
