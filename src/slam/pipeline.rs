//! The per-session pipeline, frames in one at a time (the API the server drives): tracking
//! against the map, optical-flow keyframing, map expansion and windowed joint optimisation
//! (paper §III-B–D) on the depth-sensor prior. Loop closure is not part of this yet.

use std::sync::Arc;
use std::time::Instant;

use ::image::RgbImage;

use crate::config::OptimConfig;
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{GpuContext, GpuError};
use crate::image::flow::{GrayImage, KeyframeSelector};
use crate::image::DepthImage;
use crate::splat::loss::Target;
use crate::splat::raster::Camera;
use crate::splat::train::{Trainer, View};
use crate::splat::GaussianMap;

use super::expand::{ExpandParams, Expander};
use super::prune::{prune, PruneParams};
use super::tracking::{track, TrackingError};
use super::window::SlidingWindows;

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PipelineConfig {
    /// New keyframes per window (reference code: 8 on TUM).
    pub window: usize,
    /// Mean optical-flow displacement that makes a keyframe, at 640 px width (reference: 50).
    pub keyframe_threshold_px: f32,
    /// Pose-only steps per tracked frame, and their Adam learning rate (MonoGS tracks with
    /// 1e-3 translation / 3e-3 rotation; the reference code's 1e-4 is for the window's joint
    /// refinement, too slow to follow frame-to-frame motion in a few dozen steps).
    pub tracking_iterations: usize,
    pub tracking_lr: f64,
    pub optim: OptimConfig,
    pub expand: ExpandParams,
    pub prune: PruneParams,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            window: 8,
            keyframe_threshold_px: 50.0,
            tracking_iterations: 50,
            tracking_lr: 2e-3,
            optim: OptimConfig::default(),
            expand: ExpandParams::default(),
            prune: PruneParams::default(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("frame {index} is {got_w}x{got_h}, the session is {w}x{h}")]
    WrongSize {
        index: usize,
        got_w: u32,
        got_h: u32,
        w: u32,
        h: u32,
    },
    #[error("frame {index} has no depth; this pipeline runs on the depth-sensor prior (RGB-D)")]
    MissingDepth { index: usize },
    #[error("frame {index}: depth is {dw}x{dh} but colour is {w}x{h}")]
    DepthSize {
        index: usize,
        dw: u32,
        dh: u32,
        w: u32,
        h: u32,
    },
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// One frame handed to the pipeline.
pub struct FrameInput {
    pub timestamp: f64,
    pub rgb: RgbImage,
    pub depth: Option<DepthImage>,
}

#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct FrameOutput {
    pub index: usize,
    pub timestamp: f64,
    pub t_cw: Se3,
    pub keyframe: bool,
    /// Tracking had to fall back to the last pose (diverged).
    pub tracking_lost: bool,
}

/// Mean milliseconds per keyframe of the stages (named like the paper's Table III rows).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StageTimes {
    pub tracking_ms: f64,
    pub keyframe_selection_ms: f64,
    pub map_expansion_ms: f64,
    pub joint_optimization_ms: f64,
}

struct KeyframeInfo {
    frame: usize,
    timestamp: f64,
}

pub struct Pipeline {
    ctx: Arc<GpuContext>,
    cfg: PipelineConfig,
    intrinsics: PinholeIntrinsics,
    trainer: Trainer,
    expander: Expander,
    map: GaussianMap,
    selector: KeyframeSelector,
    windows: SlidingWindows,
    /// One training view per keyframe (camera = its current pose), aligned with `keyframes`.
    views: Vec<View>,
    keyframes: Vec<KeyframeInfo>,
    frames: Vec<FrameOutput>,
    totals: StageTimes,
}

impl Pipeline {
    pub fn new(ctx: Arc<GpuContext>, intrinsics: PinholeIntrinsics, cfg: PipelineConfig) -> Self {
        Self {
            trainer: Trainer::new(ctx.clone(), cfg.optim.lr),
            expander: Expander::new(ctx.clone(), cfg.expand.clone()),
            map: GaussianMap::new(ctx.clone(), 65_536),
            selector: KeyframeSelector::new(cfg.keyframe_threshold_px, 640),
            windows: SlidingWindows::new(cfg.window.max(1)),
            views: Vec::new(),
            keyframes: Vec::new(),
            frames: Vec::new(),
            totals: StageTimes::default(),
            ctx,
            cfg,
            intrinsics,
        }
    }

    pub fn map(&self) -> &GaussianMap {
        &self.map
    }

    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    pub fn frames(&self) -> &[FrameOutput] {
        &self.frames
    }

    /// (frame index, timestamp, current pose) of every keyframe.
    pub fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)> {
        self.keyframes
            .iter()
            .zip(&self.views)
            .map(|(k, v)| (k.frame, k.timestamp, v.camera.t_cw))
            .collect()
    }

    /// Mean stage times per keyframe so far.
    pub fn stage_times(&self) -> StageTimes {
        let n = self.keyframes.len().max(1) as f64;
        StageTimes {
            tracking_ms: self.totals.tracking_ms / n,
            keyframe_selection_ms: self.totals.keyframe_selection_ms / n,
            map_expansion_ms: self.totals.map_expansion_ms / n,
            joint_optimization_ms: self.totals.joint_optimization_ms / n,
        }
    }

    fn camera(&self, t_cw: Se3) -> Camera {
        Camera {
            t_cw,
            intrinsics: self.intrinsics,
            background: [0.0; 3],
        }
    }

    /// Processes the next frame. A bad frame is rejected with an error and leaves the session
    /// (map, poses) as it was.
    pub fn process(&mut self, frame: FrameInput) -> Result<FrameOutput, PipelineError> {
        let index = self.frames.len();
        let (w, h) = frame.rgb.dimensions();
        let (kw, kh) = (self.intrinsics.width, self.intrinsics.height);
        if (w, h) != (kw, kh) {
            return Err(PipelineError::WrongSize {
                index,
                got_w: w,
                got_h: h,
                w: kw,
                h: kh,
            });
        }
        let depth = frame.depth.ok_or(PipelineError::MissingDepth { index })?;
        if (depth.width, depth.height) != (w, h) {
            return Err(PipelineError::DepthSize {
                index,
                dw: depth.width,
                dh: depth.height,
                w,
                h,
            });
        }
        let target = Target::upload(&self.ctx, &frame.rgb, Some(&depth))?;
        let pyramid = self
            .trainer
            .pyramid(target, self.cfg.optim.pyramid_levels)?;

        // Pose: constant-velocity prediction, refined by rendering-based tracking.
        let t0 = Instant::now();
        let last = self.frames.last().map(|f| f.t_cw);
        let predicted = match index {
            0 => Se3::IDENTITY,
            1 => self.frames[0].t_cw,
            _ => {
                let (a, b) = (self.frames[index - 2].t_cw, self.frames[index - 1].t_cw);
                (b * a.inverse()) * b
            }
        };
        let mut view = View::new(self.camera(predicted), pyramid)
            .with_learning_rates(self.cfg.tracking_lr, self.cfg.optim.exposure_lr);
        let mut lost = false;
        if index > 0 && !self.map.is_empty() {
            match track(
                &mut self.trainer,
                &self.map,
                &mut view,
                self.cfg.tracking_iterations,
                &self.cfg.optim.loss,
            ) {
                Ok(r) => view.camera.t_cw = r.t_cw,
                // Re-initialise from the last good pose rather than keep a broken one.
                Err(TrackingError::Diverged) => {
                    view.camera.t_cw = last.unwrap_or(Se3::IDENTITY);
                    lost = true;
                }
                Err(TrackingError::Gpu(e)) => return Err(e.into()),
            }
        }
        self.totals.tracking_ms += t0.elapsed().as_secs_f64() * 1e3;

        let t1 = Instant::now();
        let is_keyframe = self.selector.is_keyframe(&GrayImage::from_rgb8(&frame.rgb));
        self.totals.keyframe_selection_ms += t1.elapsed().as_secs_f64() * 1e3;
        let mut out = FrameOutput {
            index,
            timestamp: frame.timestamp,
            t_cw: view.camera.t_cw,
            keyframe: is_keyframe,
            tracking_lost: lost,
        };
        if is_keyframe {
            out.t_cw = self.add_keyframe(index, frame.timestamp, view, &frame.rgb, &depth)?;
        }
        self.frames.push(out);
        Ok(out)
    }

    /// Expands the map from the keyframe, then optimises map and window poses together (the
    /// session's first keyframe stays fixed). Returns the keyframe's optimised pose.
    fn add_keyframe(
        &mut self,
        frame: usize,
        timestamp: f64,
        view: View,
        rgb: &RgbImage,
        depth: &DepthImage,
    ) -> Result<Se3, PipelineError> {
        let kf = self.keyframes.len() as u32;
        let t0 = Instant::now();
        let camera = view.camera;
        self.expander.expand(
            &self.trainer.raster,
            &mut self.map,
            &view.pyramid[0],
            rgb,
            depth,
            &camera,
            kf,
        )?;
        self.totals.map_expansion_ms += t0.elapsed().as_secs_f64() * 1e3;

        let t1 = Instant::now();
        // The window refines poses at the joint-optimisation rate; the first keyframe is fixed.
        let mut view = View::new(view.camera, view.pyramid)
            .with_learning_rates(self.cfg.optim.pose_lr, self.cfg.optim.exposure_lr);
        view.optimize_pose = kf != 0;
        self.views.push(view);
        self.keyframes.push(KeyframeInfo { frame, timestamp });
        let window = match self.windows.add(kf) {
            super::window::WindowEvent::Completed(w) => w,
            super::window::WindowEvent::Extended => self.windows.active().to_vec(),
        };
        // Window keyframes are the most recent ones, so they are a tail of `views`.
        let first = window[0] as usize;
        let o = &self.cfg.optim;
        let mut weights = o.loss;
        let levels = o.pyramid_levels.max(1);
        for it in 0..o.iterations_per_keyframe {
            let level = (levels - 1).saturating_sub(it / o.steps_per_level.max(1));
            self.trainer
                .step(&self.map, &mut self.views[first..], level, &weights)?;
            weights.depth *= o.depth_weight_decay;
        }
        let cams: Vec<Camera> = self.views[first..].iter().map(|v| v.camera).collect();
        prune(&mut self.map, &cams, &self.cfg.prune)?;
        // Keyframe poses moved: keep the per-frame record in step.
        for (info, v) in self.keyframes[first..].iter().zip(&self.views[first..]) {
            if let Some(f) = self.frames.get_mut(info.frame) {
                f.t_cw = v.camera.t_cw;
            }
        }
        self.totals.joint_optimization_ms += t1.elapsed().as_secs_f64() * 1e3;
        Ok(self.views[kf as usize].camera.t_cw)
    }

    /// Renders every keyframe from its current pose (RGB, clamped), for evaluation and export.
    pub fn render_keyframes(&self) -> Result<Vec<(usize, RgbImage)>, GpuError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let hw = (w * h) as usize;
        self.keyframes
            .iter()
            .zip(&self.views)
            .map(|(k, v)| {
                let planes = self
                    .trainer
                    .raster
                    .forward(&self.map, &v.camera)?
                    .read(&self.ctx)?;
                let img = RgbImage::from_fn(w, h, |x, y| {
                    let p = (y * w + x) as usize;
                    ::image::Rgb(std::array::from_fn(|c| {
                        (planes[c * hw + p].clamp(0.0, 1.0) * 255.0).round() as u8
                    }))
                });
                Ok((k.frame, img))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{open, OpenOptions};
    use crate::gpu::test_util::gpu;

    fn half(rgb: &RgbImage, depth: &DepthImage) -> (RgbImage, DepthImage) {
        let (w, h) = (rgb.width() / 2, rgb.height() / 2);
        let small = ::image::imageops::resize(rgb, w, h, ::image::imageops::FilterType::Triangle);
        let data = (0..w * h)
            .map(|p| depth.get(2 * (p % w), 2 * (p / w)))
            .collect();
        (small, DepthImage::new(w, h, data))
    }

    #[test]
    fn tracks_the_embedded_sample_and_rejects_bad_frames() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let ds = open(
            &dir,
            &OpenOptions {
                limit: Some(8),
                ..Default::default()
            },
        )
        .unwrap();
        let k = ds.intrinsics().unwrap().scaled_to(160, 120);
        let mut cfg = PipelineConfig::default();
        cfg.optim.iterations_per_keyframe = 25;
        cfg.tracking_iterations = 15;
        cfg.keyframe_threshold_px = 20.0;
        let mut p = Pipeline::new(ctx, k, cfg);
        let mut reference = Vec::new();
        for i in 0..ds.len() {
            let f = ds.frame(i).unwrap();
            let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
            reference.push(f.reference_pose_cw.unwrap());
            let out = p
                .process(FrameInput {
                    timestamp: f.timestamp,
                    rgb,
                    depth: Some(depth),
                })
                .unwrap();
            assert!(
                out.t_cw.translation.is_finite() && !out.tracking_lost,
                "frame {i}"
            );
        }
        assert!(p.frames()[0].keyframe);
        assert!(!p.map().is_empty());
        // Camera centres against Open3D's (world = first camera for both after re-basing).
        let c0 = reference[0];
        let mut worst = 0.0f64;
        for (f, r) in p.frames().iter().zip(&reference) {
            let est = f.t_cw.inverse().translation;
            let rf = (*r * c0.inverse()).inverse().translation;
            worst = worst.max((est - rf).length());
        }
        eprintln!("pipeline: {} frames, {} keyframes, {} Gaussians, worst centre error {worst:.4} m, stages {:?}",
            p.frames().len(), p.keyframe_poses().len(), p.map().len(), p.stage_times());
        assert!(
            worst < 0.05,
            "camera centres drift {worst} m from the reference within 8 frames"
        );

        // Bad input is rejected and changes nothing.
        let n = p.frames().len();
        let g = p.map().len();
        let wrong = FrameInput {
            timestamp: 9.0,
            rgb: RgbImage::new(10, 10),
            depth: None,
        };
        assert!(matches!(
            p.process(wrong),
            Err(PipelineError::WrongSize { .. })
        ));
        let no_depth = FrameInput {
            timestamp: 9.0,
            rgb: RgbImage::new(160, 120),
            depth: None,
        };
        assert!(matches!(
            p.process(no_depth),
            Err(PipelineError::MissingDepth { .. })
        ));
        assert_eq!((p.frames().len(), p.map().len()), (n, g));
    }
}
