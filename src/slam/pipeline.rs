//! The per-session pipeline, frames in one at a time (the API the server drives): tracking
//! against the map, optical-flow keyframing, map expansion and windowed joint optimisation
//! (paper §III-B–D), on the depth-sensor prior (RGB-D frames, known camera) or, monocular, on
//! a [`GeometryPrior`] per window of keyframes (`mono`); loop closure and pose-graph
//! correction after keyframes (paper §III-E). The RGB-D tracking side lives in
//! [`super::frontend`]; [`super::live::LivePipeline`] runs it apart from this pipeline's
//! mapping side ([`Pipeline::map_keyframe`]).

mod mono;

pub use mono::{PriorRecord, ProvisionalReference};

pub use crate::config::{ConfigPatch, ConfigPatchError};
pub use crate::config::{
    CoverageKeyframes, DriftInjection, ExpansionDepth, PipelineConfig, TrackingReference,
};

use std::sync::Arc;
use std::time::Instant;

use ::image::RgbImage;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{GpuContext, GpuError};
use crate::image::DepthImage;
use crate::image::GrayImage;
use crate::prior::{GeometryPrior, PriorError};
use crate::rng::SeededRng;
use crate::splat::exposure::{Exposure, ExposureModel};
use crate::splat::loss::Target;
use crate::splat::raster::{Camera, Rasterizer};
use crate::splat::train::{Trainer, View};
use crate::splat::GaussianMap;

use super::backfill::{DepthView, KeptFrame, KeptFrames};
use super::cut::{CutShort, SkippedSteps};
use super::expand::{fill_holes_far, Expander};
use super::frontend::{DepthTracker, FrameLog};
use super::loop_closure::{global_adjustment_schedule, LoopCloser, LoopConstraint, LoopStats};
use super::odometry::RgbdImage;
use super::place::PlaceDescriptor;
use super::prune::prune;
use super::tracking::{track, TrackingError};
use super::window::SlidingWindows;
use crate::splat::far::{FarField, FarFieldConfig};
use crate::splat::far_gpu::GpuFarField;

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
    #[error("geometric prior: {0}")]
    Prior(#[from] PriorError),
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// Mapping behind tracking stopped (its first error was reported before).
    #[error("mapping stopped: {0}")]
    Mapping(String),
}

/// Who is at fault when the pipeline fails, which decides what a session does: bad `Input`
/// drops the frame and leaves the session as it was; a failing `Model` (a learned prior or
/// its runtime) or `Device` (the GPU, or mapping behind tracking that stopped at such an
/// error) fails the session, whose map can no longer be trusted to grow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cause {
    Input,
    Model,
    Device,
}

impl PipelineError {
    pub fn cause(&self) -> Cause {
        match self {
            Self::WrongSize { .. } | Self::MissingDepth { .. } | Self::DepthSize { .. } => {
                Cause::Input
            }
            Self::Prior(e) => e.cause(),
            Self::Gpu(_) | Self::Mapping(_) => Cause::Device,
        }
    }
}

/// One frame handed to the pipeline.
pub struct FrameInput {
    pub timestamp: f64,
    /// The frame at the working resolution: the map and tracking use it.
    pub rgb: RgbImage,
    pub depth: Option<DepthImage>,
    /// The frame as it arrived, when `rgb` is a reduced copy of it
    /// ([`prepare_frame`](crate::slam::pipeline::prepare_frame)): the learned models (VGGT, MegaLoc)
    /// see it, as upstream feeds them the original images; their answers come back at `rgb`'s
    /// resolution.
    pub full_rgb: Option<Arc<RgbImage>>,
}

/// Where a frame's pose came from: the configured reference, the fallback against the
/// previous frame (the reference covered too little of the view), or neither (the pose is the
/// constant-velocity prediction; tracking is re-initialised from it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingSource {
    First,
    Keyframe,
    Model,
    PreviousFrame,
    Lost,
    /// Monocular keyframes: the pose of the window's geometric prior (chained and
    /// scale-aligned), refined by the joint optimisation.
    Prior,
    /// Monocular frames whose window's prior has not run yet: no pose so far (the output
    /// repeats the last known one); `Pipeline::frames` has it once the window completes.
    Pending,
}

#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct FrameOutput {
    pub index: usize,
    pub timestamp: f64,
    pub t_cw: Se3,
    pub keyframe: bool,
    /// How the pose was found.
    pub tracking: TrackingSource,
    /// A loop was closed while processing this frame (RGB-D: this keyframe; monocular: the
    /// keyframe that completed a window): keyframe poses, frames and the map were corrected.
    pub loop_closed: bool,
}

/// Brings a frame to the working resolution `w × h`: colour with a triangle filter, depth by
/// [`DepthImage::resize_area`] (which keeps the two aligned). The server and `geogs run` share
/// this, so that a streamed session reproduces an offline run.
pub fn prepare_frame(
    timestamp: f64,
    rgb: RgbImage,
    depth: Option<DepthImage>,
    w: u32,
    h: u32,
) -> FrameInput {
    let (rgb, full_rgb) = if rgb.dimensions() == (w, h) {
        (rgb, None)
    } else {
        let small = ::image::imageops::resize(&rgb, w, h, ::image::imageops::FilterType::Triangle);
        (small, Some(Arc::new(rgb)))
    };
    FrameInput {
        timestamp,
        rgb,
        depth: depth.map(|d| d.resize_area(w, h)),
        full_rgb,
    }
}

/// Mean milliseconds per keyframe of the stages (named like the paper's Table III rows).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StageTimes {
    pub tracking_ms: f64,
    pub keyframe_selection_ms: f64,
    pub map_expansion_ms: f64,
    pub joint_optimization_ms: f64,
    /// The geometric prior's inference (monocular; per keyframe, like the others).
    pub prior_ms: f64,
    /// The final adjustment in total (not per keyframe).
    pub final_adjustment_ms: f64,
    /// Loop closure: place recognition and verification, the pose-graph optimisation, and the
    /// global map adjustment after a correction (per keyframe, like the others).
    pub loop_detection_ms: f64,
    pub pose_graph_ms: f64,
    pub global_adjustment_ms: f64,
    /// The device time of the pipeline's mapping slices (optimisation steps that update the
    /// map, `gpu::turns`) and the time they waited for their turn, in total (not per keyframe):
    /// what this session cost the shared device.
    pub mapping_device_ms: f64,
    pub mapping_wait_ms: f64,
}

/// `t_cw` moved by one step of the drift random walk (see [`DriftInjection`]): the step's
/// size grows with the distance from the previous keyframe at `previous_cw`.
fn drifted(t_cw: Se3, previous_cw: Se3, rng: &mut SeededRng, rate: f64) -> Se3 {
    let travelled = (t_cw.inverse().translation - previous_cw.inverse().translation).length();
    let (st, sr) = (rate * travelled, (10.0 * rate * travelled).to_radians());
    let mut n = || rng.normal();
    let step = Se3::exp([st * n(), st * n(), st * n(), sr * n(), sr * n(), sr * n()]);
    // Camera-side: the keyframe's world-from-camera pose times the step.
    (t_cw.inverse() * step).inverse()
}

/// What a correction does to the parts of a path that live in its keyframes' scales, given
/// every keyframe's correction (see `Pipeline::close_and_correct`).
type Rescale<'a> =
    dyn FnMut(&mut Pipeline, &[crate::geometry::Sim3]) -> Result<(), PipelineError> + 'a;

/// A pipeline stage being timed for [`StageTimes`], inside a `debug` span named after it so
/// that `RUST_LOG=geogs=debug` shows where a frame's time goes.
pub(super) struct StageTimer {
    start: Instant,
    _span: tracing::span::EnteredSpan,
}

impl StageTimer {
    pub(super) fn start(stage: &'static str) -> Self {
        Self {
            start: Instant::now(),
            _span: tracing::debug_span!("stage", stage).entered(),
        }
    }

    /// Ends the stage (leaving its span): its duration in milliseconds.
    pub(super) fn ms(self) -> f64 {
        self.start.elapsed().as_secs_f64() * 1e3
    }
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
    /// Renders outside training (tracking references, expansion's coverage, evaluation and
    /// served views); the trainer's own rasterizer is its business.
    raster: Rasterizer,
    expander: Expander,
    map: GaussianMap,
    /// RGB-D tracking and (both paths) the optical-flow keyframe selection.
    tracker: DepthTracker,
    windows: SlidingWindows,
    /// One training view per keyframe (camera = its current pose), aligned with `keyframes`.
    views: Vec<View>,
    keyframes: Vec<KeyframeInfo>,
    /// Every frame's pose as an offset from the keyframe it was tracked from, so that frames
    /// follow when the joint optimisation moves their keyframe. Empty while a
    /// [`LivePipeline`](super::live::LivePipeline) keeps it on the tracking side.
    log: FrameLog,
    /// While the frame log is kept elsewhere: what moved keyframes since the last
    /// [`take_keyframe_moves`](Self::take_keyframe_moves), for that log to follow.
    moves: Option<KeyframeMoves>,
    totals: StageTimes,
    /// Frames handed to `process` (monocular frames may not be in `frames` yet).
    received: usize,
    /// The monocular state; `None` on the depth-sensor prior.
    mono: Option<mono::Monocular>,
    /// The map never holds more Gaussians than this (a session's limit): expansion samples
    /// at most what is left, and a full map stops growing while tracking goes on.
    gaussian_limit: usize,
    /// Loop closure (RGB-D sessions with `loop_closure.enabled`).
    loop_closer: Option<LoopCloser>,
    /// `inject_drift`'s random walk.
    drift: Option<(SeededRng, f64)>,
    /// Draws the past keyframes that join the window's steps (`optim.past_keyframes_per_step`).
    revisit_rng: SeededRng,
    /// What the map leaves uncovered of the last keyframe at its own optimised pose: the
    /// coverage test counts only what frames lack beyond it, so a region the map cannot cover
    /// (nothing sampled there) does not make every later frame a keyframe.
    coverage_floor: f32,
    /// The frames since the last keyframe (`backfill_keyframes`).
    kept: KeptFrames,
    /// Global-adjustment steps (keyframe view indices) that loop corrections left to the
    /// frames after them (`loop_closure.global_steps_per_frame`), oldest first.
    deferred_global: std::collections::VecDeque<usize>,
    /// The sensor depth of the last `window + 1` keyframes, by view index
    /// (`backfill_keyframes`).
    keyframe_depths: std::collections::VecDeque<(usize, DepthImage)>,
    /// Keyframes made by backfill so far.
    backfilled: usize,
    /// Set by a shutdown deadline: optimisation loops stop, what they skipped is counted.
    cut: CutShort,
    skipped: SkippedSteps,
}

impl Pipeline {
    pub fn new(ctx: Arc<GpuContext>, intrinsics: PinholeIntrinsics, cfg: PipelineConfig) -> Self {
        let mut trainer = if cfg.optim.keep_buffers {
            Trainer::with_kept_buffers(ctx.clone(), cfg.optim.lr)
        } else {
            Trainer::new(ctx.clone(), cfg.optim.lr)
        };
        let a = cfg.optim.map_adam;
        (trainer.adam.beta1, trainer.adam.beta2, trainer.adam.sparse) =
            (a.beta1, a.beta2, a.sparse);
        trainer.adam.mean_rate_decay = a.mean_rate_decay;
        trainer.far_field = cfg.far_field.enabled.then(|| {
            GpuFarField::new(
                ctx.clone(),
                FarField::for_camera(&cfg.far_field, &intrinsics),
            )
        });
        Self {
            trainer,
            raster: Rasterizer::new(ctx.clone()),
            expander: Expander::new(ctx.clone(), cfg.expand.clone()),
            map: GaussianMap::new(ctx.clone(), cfg.initial_map_capacity),
            tracker: DepthTracker::new(
                intrinsics,
                cfg.odometry.clone(),
                cfg.tracking_reference,
                cfg.keyframe_threshold_px,
                cfg.keyframe_reference_width,
                cfg.flow.clone(),
            ),
            windows: SlidingWindows::new(cfg.window.max(1)),
            views: Vec::new(),
            keyframes: Vec::new(),
            log: FrameLog::default(),
            moves: None,
            totals: StageTimes::default(),
            received: 0,
            mono: None,
            gaussian_limit: usize::MAX,
            loop_closer: cfg.loop_closure.enabled.then(|| {
                LoopCloser::new(cfg.loop_closure.clone(), cfg.window, cfg.odometry.clone())
            }),
            drift: cfg.inject_drift.map(|d| (SeededRng::new(d.seed), d.rate)),
            revisit_rng: SeededRng::new(0x6765_6f67),
            coverage_floor: 0.0,
            kept: KeptFrames::default(),
            deferred_global: Default::default(),
            keyframe_depths: Default::default(),
            backfilled: 0,
            cut: CutShort::default(),
            skipped: SkippedSteps::default(),
            ctx,
            cfg,
            intrinsics,
        }
    }

    /// A monocular pipeline for `width × height` RGB frames without depth or intrinsics: each
    /// window of keyframes gets its poses, camera, depth and confidence from `prior`; the
    /// camera is fixed after the first window.
    pub fn monocular(
        ctx: Arc<GpuContext>,
        width: u32,
        height: u32,
        cfg: PipelineConfig,
        prior: Box<dyn GeometryPrior>,
    ) -> Self {
        // Until the first window is predicted: a ~53° horizontal field of view, centred.
        let w = width as f64;
        let k = PinholeIntrinsics::new(w, w, w / 2.0, height as f64 / 2.0, width, height);
        // No far field yet: the prior is dense and its unconfident pixels keep their primitives.
        let cfg = PipelineConfig {
            far_field: FarFieldConfig {
                enabled: false,
                ..cfg.far_field
            },
            ..cfg
        };
        let mut p = Self::new(ctx, k, cfg);
        p.mono = Some(mono::Monocular::new(prior));
        // Without metric depth the scale drifts too: the pose graph is over Sim(3).
        p.loop_closer = p.loop_closer.take().map(LoopCloser::with_scale_drift);
        p
    }

    /// The prior's name: "depth-sensor" or the monocular prior's.
    pub fn prior_name(&self) -> &str {
        self.mono
            .as_ref()
            .map_or("depth-sensor", |m| m.prior.name())
    }

    /// Monocular: per keyframe, the pose from the chained, scale-aligned prior alone (before
    /// any refinement), and the scale factor ρ of each window (Eq. 5; 1 for the first).
    pub fn prior_only_poses(&self) -> Option<(&[Se3], &[f64])> {
        self.mono
            .as_ref()
            .map(|m| (m.prior_only.as_slice(), m.scales.as_slice()))
    }

    pub fn map(&self) -> &GaussianMap {
        &self.map
    }

    /// The device the pipeline runs on.
    pub fn gpu(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    /// Monocular: the prior's predictions for keyframes added since the last call.
    pub fn take_prior_records(&mut self) -> Vec<PriorRecord> {
        self.mono
            .as_mut()
            .map(|m| std::mem::take(&mut m.records))
            .unwrap_or_default()
    }

    /// Whether frames come without depth and the camera from the prior.
    pub fn is_monocular(&self) -> bool {
        self.mono.is_some()
    }

    /// Caps the map at `limit` Gaussians from now on.
    pub fn set_gaussian_limit(&mut self, limit: usize) {
        self.gaussian_limit = limit;
    }

    /// Whether the map has reached its limit (it no longer grows).
    pub fn map_full(&self) -> bool {
        self.map.len() >= self.gaussian_limit
    }

    /// Frames handed to [`Self::process`] so far (accepted ones).
    pub fn received(&self) -> usize {
        self.received
    }

    /// Every frame processed so far, with its current pose estimate (frames follow their
    /// keyframe when the joint optimisation moves it).
    pub fn frames(&self) -> &[FrameOutput] {
        self.log.frames()
    }

    /// The frame index of the keyframe frame `index`'s pose follows (`None` for a frame not
    /// resolved yet).
    pub fn anchor_frame(&self, index: usize) -> Option<usize> {
        let view = self.log.anchor(index)?;
        self.keyframes.get(view).map(|k| k.frame)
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
            prior_ms: self.totals.prior_ms / n,
            final_adjustment_ms: self.totals.final_adjustment_ms,
            loop_detection_ms: self
                .loop_closer
                .as_ref()
                .map_or(0.0, |l| l.stats.detection_ms / n),
            pose_graph_ms: self
                .loop_closer
                .as_ref()
                .map_or(0.0, |l| l.stats.pose_graph_ms / n),
            global_adjustment_ms: self.totals.global_adjustment_ms / n,
            mapping_device_ms: self.trainer.turn_times.device_s * 1e3,
            mapping_wait_ms: self.trainer.turn_times.waited_s * 1e3,
        }
    }

    /// The map rendered from `camera` as intensity and depth (see [`render_rgbd`]).
    pub(super) fn render_rgbd(&self, camera: &Camera) -> Result<RgbdImage, GpuError> {
        render_rgbd(&self.ctx, &self.raster, &self.map, camera)
    }

    fn camera(&self, t_cw: Se3) -> Camera {
        plain_camera(self.intrinsics, t_cw)
    }

    /// Processes the next frame. A bad frame is rejected with an error and leaves the session
    /// (map, poses) as it was.
    pub fn process(&mut self, frame: FrameInput) -> Result<FrameOutput, PipelineError> {
        // `received` counts accepted frames on both paths (RGB-D: equal to `frames.len()`).
        let index = self.received;
        let _span = tracing::debug_span!("frame", index).entered();
        checked_size(&frame, &self.intrinsics, index)?;
        let out = if self.mono.is_some() {
            self.process_monocular(frame)?
        } else {
            self.process_depth(frame, index)?
        };
        // After the frame's own work, so that its result is not held up by them.
        self.run_deferred_global_steps(self.cfg.loop_closure.global_steps_per_frame)?;
        Ok(out)
    }

    /// [`process`](Self::process) for a monocular frame whose optical-flow keyframe test ran
    /// elsewhere (`gray`: its intensity), as mapping behind tracking does: the same work as
    /// `process` after that test.
    pub(in crate::slam) fn process_decided(
        &mut self,
        frame: FrameInput,
        gray: GrayImage,
        keyframe: bool,
    ) -> Result<FrameOutput, PipelineError> {
        let index = self.received;
        let _span = tracing::debug_span!("frame", index).entered();
        checked_size(&frame, &self.intrinsics, index)?;
        let out = self.process_monocular_as(frame, gray, keyframe)?;
        self.run_deferred_global_steps(self.cfg.loop_closure.global_steps_per_frame)?;
        Ok(out)
    }

    /// [`process`](Self::process) for a frame with sensor depth (`index`: its number; the
    /// size is checked): the tracking side ([`DepthTracker`]) then, for a keyframe, the
    /// mapping side ([`map_keyframe`](Self::map_keyframe)), in line.
    fn process_depth(
        &mut self,
        frame: FrameInput,
        index: usize,
    ) -> Result<FrameOutput, PipelineError> {
        let (w, h) = frame.rgb.dimensions();
        let depth = checked_depth(&frame, index)?;

        // Pose: constant-velocity prediction, refined by rendering-based tracking.
        let t0 = StageTimer::start("tracking");
        let predicted = self.log.constant_velocity();
        // One grey conversion for tracking and keyframe selection.
        let gray = GrayImage::from_rgb8(&frame.rgb);
        let current = RgbdImage::new(w, h, gray.data.clone(), depth.data.clone());
        let (mut t_cw, source) = {
            let (tracker, log) = (&self.tracker, &self.log);
            let (raster, map, ctx) = (&self.raster, &self.map, &self.ctx);
            let k = self.intrinsics;
            let mut model = |t_cw: Se3| {
                if map.is_empty() {
                    return Ok(None);
                }
                render_rgbd(ctx, raster, map, &plain_camera(k, t_cw)).map(Some)
            };
            tracker.track(log, predicted, &current, &mut model)?
        };
        if source != TrackingSource::First && self.cfg.tracking_iterations > 0 {
            let target = Target::upload(&self.ctx, &frame.rgb, Some(&depth))?;
            let pyramid = self
                .trainer
                .pyramid(target, self.cfg.optim.pyramid_levels)?;
            let mut view = View::new(self.camera(t_cw), pyramid)
                .with_learning_rates(self.cfg.tracking_lr, self.cfg.optim.exposure_lr);
            match track(
                &mut self.trainer,
                &self.map,
                &mut view,
                self.cfg.tracking_iterations,
                &self.cfg.optim.loss,
            ) {
                Ok(r) => t_cw = r.t_cw,
                // Keep the alignment's pose rather than a broken refinement.
                Err(TrackingError::Diverged) => {}
                Err(TrackingError::Gpu(e)) => return Err(e.into()),
            }
        }
        self.totals.tracking_ms += t0.ms();

        let t1 = StageTimer::start("keyframe_selection");
        let mut is_keyframe = self.tracker.flow_keyframe(&gray);
        if !is_keyframe
            && (self.moved_far(index, t_cw) || self.is_uncovered(index, t_cw, &depth)?)
        {
            self.tracker.mark_keyframe(&gray);
            is_keyframe = true;
        }
        self.totals.keyframe_selection_ms += t1.ms();
        let mut out = FrameOutput {
            index,
            timestamp: frame.timestamp,
            t_cw,
            keyframe: is_keyframe,
            tracking: source,
            loop_closed: false,
        };
        if is_keyframe {
            let new = DepthView {
                t_cw,
                depth: &depth,
            };
            self.backfill(Some(new))?;
            // Backfill may have added keyframes: the offset is from the reference keyframe's
            // pose as it is now.
            let reference = self
                .tracker
                .anchor_view()
                .map(|v| (v, t_cw * self.views[v].camera.t_cw.inverse()));
            let job = KeyframeJob {
                index,
                timestamp: frame.timestamp,
                reference,
                rgb: frame.rgb,
                full_rgb: frame.full_rgb,
                depth,
                rgbd: current.clone(),
            };
            let mapped = self.map_keyframe(job)?;
            (out.t_cw, out.loop_closed) = (mapped.t_cw, mapped.loop_closed);
            self.tracker
                .keyframe_made(current.clone(), self.views.len() - 1, index);
        } else if let Some(c) = self.cfg.backfill_keyframes {
            let kept = KeptFrame {
                index,
                rgb: frame.rgb,
                depth,
            };
            self.kept.push(kept, c.max_frames);
        }
        self.tracker.set_previous(current);
        self.received += 1;
        let anchor = self.views.len() - 1;
        self.log.push(out, anchor, self.views[anchor].camera.t_cw);
        Ok(out)
    }

    /// The motion keyframe test ([`MotionKeyframes`](crate::config::MotionKeyframes)) for a
    /// frame at `t_cw`.
    pub(super) fn moved_far(&self, index: usize, t_cw: Se3) -> bool {
        let Some(m) = self.cfg.motion_keyframes else {
            return false;
        };
        let far = self.tracker.moved_from_keyframe(&self.log, t_cw, &m);
        if far {
            tracing::info!(index, "keyframe by motion");
        }
        far
    }

    /// The coverage keyframe test ([`CoverageKeyframes`]) for a frame at `t_cw`: whether the
    /// map leaves too much of its measured depth uncovered (never while the map is full).
    pub(super) fn is_uncovered(
        &self,
        index: usize,
        t_cw: Se3,
        depth: &DepthImage,
    ) -> Result<bool, GpuError> {
        let Some(c) = self.cfg.coverage_keyframes else {
            return Ok(false);
        };
        if self.map.len() >= self.gaussian_limit {
            return Ok(false);
        }
        let uncovered = self.uncovered_fraction(&self.camera(t_cw), depth)?;
        tracing::debug!(index, uncovered, "coverage");
        let is = uncovered > self.coverage_floor + c.max_uncovered;
        if is {
            tracing::info!(index, uncovered, "keyframe by coverage");
        }
        Ok(is)
    }

    /// The mapping side of a new RGB-D keyframe: its map expansion and the window's joint
    /// optimisation (paper §III-C–D), then loop closure (§III-E). Its initial pose is
    /// `job.reference`'s offset from that keyframe's pose as the mapper has it now, so a job
    /// queued while earlier keyframes were being mapped starts from where they ended.
    pub(super) fn map_keyframe(&mut self, job: KeyframeJob) -> Result<Mapped, PipelineError> {
        let t_cw = job.reference.map_or(Se3::IDENTITY, |(v, t_rel)| {
            t_rel * self.views[v].camera.t_cw
        });
        let target = Target::upload(&self.ctx, &job.rgb, Some(&job.depth))?;
        let pyramid = self
            .trainer
            .pyramid(target, self.cfg.optim.pyramid_levels)?;
        let mut view = View::new(self.camera(t_cw), pyramid)
            .with_learning_rates(self.cfg.tracking_lr, self.cfg.optim.exposure_lr);
        if let (Some((rng, rate)), Some(last)) = (&mut self.drift, self.views.last()) {
            view.camera.t_cw = drifted(view.camera.t_cw, last.camera.t_cw, rng, *rate);
        }
        let mut t_cw = self.add_keyframe(job.index, job.timestamp, view, &job.rgb, &job.depth)?;
        self.keep_keyframe_depth(&job.depth);
        if self.cfg.coverage_keyframes.is_some() {
            let camera = self.views.last().expect("a keyframe was added").camera;
            self.coverage_floor = self.uncovered_fraction(&camera, &job.depth)?;
        }
        let mut loop_closed = false;
        if self.loop_closer.is_some() {
            let place_rgb = self.place_image(&job.rgb, job.full_rgb.as_deref());
            (t_cw, loop_closed) = self.close_loops(place_rgb, job.rgbd)?;
        }
        Ok(Mapped { t_cw, loop_closed })
    }

    /// `backfill_keyframes`: while a frame kept since the last keyframe is too little seen by
    /// the window's keyframes and `new` (the keyframe about to be added; `None` when the
    /// session finishes), it becomes a keyframe first, at its tracked pose. Then the kept
    /// frames are dropped.
    fn backfill(&mut self, new: Option<DepthView<'_>>) -> Result<(), PipelineError> {
        let Some(c) = self.cfg.backfill_keyframes else {
            return Ok(());
        };
        for _ in 0..c.max_per_keyframe {
            if self.kept.is_empty() || self.map.len() >= self.gaussian_limit {
                break;
            }
            let t0 = StageTimer::start("keyframe_selection");
            let mut keyframes: Vec<DepthView<'_>> = self
                .keyframe_depths
                .iter()
                .map(|(v, depth)| DepthView {
                    t_cw: self.views[*v].camera.t_cw,
                    depth,
                })
                .collect();
            keyframes.extend(new);
            let frames = &self.log.frames;
            let taken =
                self.kept
                    .take_least_seen(&self.intrinsics, &keyframes, |i| frames[i].t_cw, &c);
            self.totals.keyframe_selection_ms += t0.ms();
            let Some((kept, unseen)) = taken else {
                break;
            };
            tracing::info!(index = kept.index, unseen, "keyframe by backfill");
            self.add_kept_keyframe(kept)?;
        }
        self.kept.clear();
        Ok(())
    }

    /// A kept frame made a keyframe by [`backfill`](Self::backfill): it is added as a new
    /// keyframe would be, and its frame record says so from now on.
    fn add_kept_keyframe(&mut self, kept: KeptFrame) -> Result<(), PipelineError> {
        let KeptFrame { index, rgb, depth } = kept;
        let record = self.log.frames[index];
        let target = Target::upload(&self.ctx, &rgb, Some(&depth))?;
        let pyramid = self
            .trainer
            .pyramid(target, self.cfg.optim.pyramid_levels)?;
        let mut view = View::new(self.camera(record.t_cw), pyramid)
            .with_learning_rates(self.cfg.tracking_lr, self.cfg.optim.exposure_lr);
        if let (Some((rng, rate)), Some(last)) = (&mut self.drift, self.views.last()) {
            view.camera.t_cw = drifted(view.camera.t_cw, last.camera.t_cw, rng, *rate);
        }
        let mut t_cw = self.add_keyframe(index, record.timestamp, view, &rgb, &depth)?;
        self.log.anchors[index] = (self.views.len() - 1, Se3::IDENTITY);
        self.log.frames[index].keyframe = true;
        self.backfilled += 1;
        let (w, h) = rgb.dimensions();
        let rgbd = RgbdImage::new(w, h, GrayImage::from_rgb8(&rgb).data, depth.data.clone());
        self.keep_keyframe_depth(&depth);
        if self.loop_closer.is_some() {
            let closed;
            (t_cw, closed) = self.close_loops(&rgb, rgbd)?;
            self.log.frames[index].loop_closed |= closed;
        }
        self.log.frames[index].t_cw = t_cw;
        Ok(())
    }

    /// Keeps the newest keyframe's sensor depth for the backfill test, the window's worth.
    fn keep_keyframe_depth(&mut self, depth: &DepthImage) {
        if self.cfg.backfill_keyframes.is_none() {
            return;
        }
        self.keyframe_depths
            .push_back((self.views.len() - 1, depth.clone()));
        while self.keyframe_depths.len() > self.cfg.window.max(1) + 1 {
            self.keyframe_depths.pop_front();
        }
    }

    /// Keyframes made by backfill so far: earlier frames whose results said "not a keyframe".
    pub fn backfilled_keyframes(&self) -> usize {
        self.backfilled
    }

    /// Frames that a later keyframe (or `finish`) may still make keyframes by backfill.
    pub fn backfill_candidates(&self) -> Vec<usize> {
        self.kept.indices()
    }

    /// Whether frame `index` is among [`backfill_candidates`](Self::backfill_candidates),
    /// without collecting them (the run loop asks once a frame).
    pub fn is_backfill_candidate(&self, index: usize) -> bool {
        self.kept.contains(index)
    }

    /// The fraction of `depth`'s measured pixels where the map rendered from `camera` is not
    /// opaque ([`CoverageKeyframes`]); 0 for an empty map or a frame without depth.
    fn uncovered_fraction(&self, camera: &Camera, depth: &DepthImage) -> Result<f32, GpuError> {
        if self.map.is_empty() {
            return Ok(0.0);
        }
        let planes = self.raster.forward(&self.map, camera)?.read(&self.ctx)?;
        let hw = (camera.width() * camera.height()) as usize;
        let alpha = &planes[4 * hw..5 * hw];
        let (mut measured, mut uncovered) = (0usize, 0usize);
        for (&z, &a) in depth.data.iter().zip(alpha) {
            if z.is_finite() && z > 0.0 {
                measured += 1;
                uncovered += usize::from(!(a > self.cfg.expand.occlusion_alpha));
            }
        }
        Ok(uncovered as f32 / measured.max(1) as f32)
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
        let window = match self.windows.add(kf) {
            super::window::WindowEvent::Completed(w) => w,
            super::window::WindowEvent::Extended => self.windows.active().to_vec(),
        };
        // Window keyframes are the most recent ones, so they are a tail of `views`.
        let first = window[0] as usize;
        let camera = view.camera;
        match self.trainer.far_field.as_mut() {
            // What has no depth is the far field's: no Gaussians at a guessed depth there.
            Some(far) => {
                let measured = |d: f32| d.is_finite() && d > 0.0;
                let seen = far.observe(&camera, rgb, |p| !measured(depth.data[p]))?;
                tracing::debug!(texels = seen, "far field initialised");
                self.expand_and_optimise(frame, timestamp, view, rgb, depth, first)
            }
            None => {
                let filled = fill_holes_far(depth);
                self.expand_and_optimise(frame, timestamp, view, rgb, &filled, first)
            }
        }
    }

    /// Expands the map from a new keyframe with `depth` (the prior's), then optimises the map
    /// and the poses of the window's keyframes (`views[first..]` with the new one); the
    /// session's first keyframe stays fixed. Returns the keyframe's optimised pose.
    fn expand_and_optimise(
        &mut self,
        frame: usize,
        timestamp: f64,
        view: View,
        rgb: &RgbImage,
        depth: &DepthImage,
        first: usize,
    ) -> Result<Se3, PipelineError> {
        let kf = self.keyframes.len() as u32;
        let t0 = StageTimer::start("map_expansion");
        let camera = view.camera;
        let budget = self.gaussian_limit.saturating_sub(self.map.len());
        self.expander.expand(
            &self.raster,
            &mut self.map,
            &view.pyramid[0],
            rgb,
            depth,
            &camera,
            kf,
            budget,
        )?;
        self.totals.map_expansion_ms += t0.ms();

        let t1 = StageTimer::start("joint_optimization");
        // The window refines poses at the joint-optimisation rate; the first keyframe is fixed.
        let mut view = View::new(view.camera, view.pyramid)
            .with_learning_rates(self.cfg.optim.pose_lr, self.cfg.optim.exposure_lr)
            .with_depth_affine(self.cfg.optim.depth_affine_lr);
        view.optimize_pose = kf != 0;
        view.exposure = Exposure::identity(self.cfg.optim.exposure);
        view.optimize_exposure = self.cfg.optim.exposure != ExposureModel::None;
        self.views.push(view);
        self.keyframes.push(KeyframeInfo { frame, timestamp });
        let o = self.cfg.optim.clone();
        let mut weights = o.loss;
        // Past keyframes join at the window's front (swapped in and back out), poses fixed.
        let past = o.past_keyframes_per_step.min(first);
        for it in 0..o.iterations_per_keyframe {
            if self.cut.is_cut() {
                self.skipped.keyframe_steps += o.iterations_per_keyframe - it;
                break;
            }
            let swaps = self.draw_past_views(first, past);
            let views = &mut self.views[first - past..];
            // The window's schedule restarts at each keyframe, or each view keeps its own.
            let schedule: Vec<_> = views
                .iter()
                .map(|v| view_schedule(&o, it, weights, v.steps_trained))
                .collect();
            let stepped = self.trainer.step_each(&self.map, views, &schedule, true);
            // Back in place even after a failed step: the outputs of a failed session are
            // still written, keyframe by view index.
            self.restore_past_views(&swaps);
            stepped?;
            weights.depth *= o.depth_weight_decay;
        }
        let cams: Vec<Camera> = self.views[first..].iter().map(|v| v.camera).collect();
        prune(&mut self.map, &cams, &self.cfg.prune)?;
        self.refresh_frame_poses(first);
        self.totals.joint_optimization_ms += t1.ms();
        Ok(self.views[kf as usize].camera.t_cw)
    }

    /// Moves `n` distinct past views (drawn uniformly from before `first`) to
    /// `views[first - n..first]` with their poses fixed; the swaps made (undone by
    /// [`restore_past_views`](Self::restore_past_views)).
    fn draw_past_views(&mut self, first: usize, n: usize) -> Vec<(usize, usize, bool)> {
        let mut swaps = Vec::with_capacity(n);
        for slot in (first - n..first).rev() {
            // Uniform over the views not placed yet (`slot` and those before it).
            let j = (self.revisit_rng.uniform() * (slot + 1) as f64) as usize;
            let j = j.min(slot);
            self.views.swap(j, slot);
            let fixed = std::mem::replace(&mut self.views[slot].optimize_pose, false);
            swaps.push((j, slot, fixed));
        }
        swaps
    }

    fn restore_past_views(&mut self, swaps: &[(usize, usize, bool)]) {
        for &(j, slot, optimize_pose) in swaps.iter().rev() {
            self.views[slot].optimize_pose = optimize_pose;
            self.views.swap(j, slot);
        }
    }

    /// Loop closure after a new keyframe (its view is the last): detection and verification
    /// against earlier keyframes, then, for a verified loop, the pose graph's corrections
    /// applied to keyframes, frames and the Gaussians each keyframe spawned (Eqs. 14–15), and
    /// a short map-only adjustment over all keyframes. Returns the new keyframe's pose and
    /// whether a correction was applied.
    /// The image the place descriptor describes a keyframe by: the frame as it arrived for a
    /// learned descriptor (MegaLoc), the working one for the model-free descriptor (its τ_sim
    /// is calibrated there).
    fn place_image<'a>(&self, rgb: &'a RgbImage, full: Option<&'a RgbImage>) -> &'a RgbImage {
        let wants = self
            .loop_closer
            .as_ref()
            .is_some_and(|lc| lc.wants_full_resolution());
        full.filter(|_| wants).unwrap_or(rgb)
    }

    fn close_loops(
        &mut self,
        rgb: &RgbImage,
        rgbd: RgbdImage,
    ) -> Result<(Se3, bool), PipelineError> {
        let lc = self.loop_closer.as_mut().expect("loop closure on");
        let poses: Vec<Se3> = self.views.iter().map(|v| v.camera.t_cw).collect();
        let found = lc.add_keyframe(rgb, rgbd, &poses, &self.intrinsics);
        // Metric depth: nothing else changes scale.
        let corrected = self.close_and_correct(found, &mut |_, _| Ok(()))?;
        let n = self.views.len();
        Ok((self.views[n - 1].camera.t_cw, corrected.is_some()))
    }

    /// Adds verified `found` loops to the pose graph and, when it changes, applies its
    /// corrections to keyframe views, frames and Gaussians (Eqs. 14–15), then `rescale` (what
    /// else the path keeps in its keyframes' scales), then the global map-only adjustment.
    /// Returns the corrections applied (`None`: nothing changed). The time it takes is what a
    /// correction holds the session's frames up by.
    fn close_and_correct(
        &mut self,
        found: Vec<LoopConstraint>,
        rescale: &mut Rescale<'_>,
    ) -> Result<Option<Vec<crate::geometry::Sim3>>, PipelineError> {
        let correction = Instant::now();
        let lc = self.loop_closer.as_mut().expect("loop closure on");
        let poses: Vec<Se3> = self.views.iter().map(|v| v.camera.t_cw).collect();
        let optimized = match lc.close(found, &poses) {
            Ok(Some(o)) => o,
            Ok(None) => return Ok(None),
            // A graph that cannot be solved leaves the session as it was.
            Err(e) => {
                tracing::warn!("loop closure skipped: {e}");
                return Ok(None);
            }
        };
        tracing::info!(
            keyframe = self.keyframes.len() - 1,
            loops = lc.stats.accepted,
            rejected = lc.stats.rejected,
            "loop closed"
        );
        let t0 = StageTimer::start("global_adjustment");
        for (v, c) in self.views.iter_mut().zip(&optimized.corrections) {
            v.camera.t_cw = crate::slam::pose_graph::corrected_camera(&v.camera.t_cw, c);
        }
        let schedule = global_adjustment_schedule(
            &poses,
            &optimized.corrections,
            self.cfg.loop_closure.global_steps_per_keyframe,
            self.cfg.loop_closure.global_steps_max,
        );
        let mut gaussians = self.map.read()?;
        crate::slam::pose_graph::correct_gaussians(
            &mut gaussians,
            self.map.keyframes(),
            &optimized.corrections,
        );
        self.map.write(&gaussians);
        // A frame's offset from its keyframe is in the keyframe's scale (Sim(3) corrections).
        let scales: Vec<f64> = optimized.corrections.iter().map(|c| c.scale).collect();
        self.log.rescale(&scales);
        if let Some(m) = &mut self.moves {
            m.rescales.push(scales);
        }
        // (RGB-D: `previous` is replaced by this keyframe's frame right after.)
        self.refresh_frame_poses(0);
        rescale(self, &optimized.corrections)?;
        self.totals.global_adjustment_ms += t0.ms();
        // Map-only steps over the keyframes (bounded), so that the seams between corrected
        // keyframes' Gaussians are refit: now, or queued behind what earlier corrections
        // left (the newest kept within the bound) for the frames that follow.
        let max = self.cfg.loop_closure.global_steps_max;
        self.deferred_global.extend(schedule);
        while self.deferred_global.len() > max {
            self.deferred_global.pop_front();
        }
        if self.cfg.loop_closure.global_steps_per_frame == 0 {
            self.run_deferred_global_steps(usize::MAX)?;
        }
        let ms = correction.elapsed().as_secs_f64() * 1e3;
        let lc = self.loop_closer.as_mut().expect("loop closure on");
        lc.stats.record_correction(ms);
        tracing::info!(correction_ms = ms, "loop correction applied");
        Ok(Some(optimized.corrections))
    }

    /// Runs up to `budget` of the queued global-adjustment steps (map only, one keyframe a
    /// step, at full resolution).
    pub(super) fn run_deferred_global_steps(&mut self, budget: usize) -> Result<(), PipelineError> {
        if self.deferred_global.is_empty() || budget == 0 {
            return Ok(());
        }
        let t0 = StageTimer::start("global_adjustment");
        let flags: Vec<bool> = self.views.iter().map(|v| v.optimize_pose).collect();
        self.views.iter_mut().for_each(|v| v.optimize_pose = false);
        let weights = self.cfg.optim.loss;
        let mut result = Ok(());
        for _ in 0..budget {
            if self.cut.is_cut() {
                self.skipped.global_steps += self.deferred_global.len();
                self.deferred_global.clear();
                break;
            }
            let Some(k) = self.deferred_global.pop_front() else {
                break;
            };
            if let Err(e) = self
                .trainer
                .step(&self.map, &mut self.views[k..k + 1], 0, &weights)
            {
                result = Err(e);
                break;
            }
        }
        for (v, f) in self.views.iter_mut().zip(flags) {
            v.optimize_pose = f;
        }
        self.totals.global_adjustment_ms += t0.ms();
        Ok(result?)
    }

    /// Global-adjustment steps that loop corrections have left for the frames after them.
    pub fn deferred_global_steps(&self) -> usize {
        self.deferred_global.len()
    }

    /// The loops in the pose graph now (empty when loop closure is off).
    pub fn loops(&self) -> &[LoopConstraint] {
        self.loop_closer.as_ref().map_or(&[], |l| l.loops())
    }

    /// Recognises places with `descriptor` (MegaLoc) instead of the model-free one; before
    /// the first frame. No effect when loop closure is off.
    pub fn set_place_descriptor(&mut self, descriptor: Box<dyn PlaceDescriptor>) {
        assert!(self.keyframes.is_empty(), "set before the first keyframe");
        if self.loop_closer.is_some() {
            let c = &self.cfg;
            let lc = LoopCloser::with_descriptor(
                c.loop_closure.clone(),
                c.window,
                c.odometry.clone(),
                descriptor,
            );
            self.loop_closer = Some(if self.mono.is_some() {
                lc.with_scale_drift()
            } else {
                lc
            });
        }
    }

    /// The place descriptor's name, when loop closure is on.
    pub fn place_descriptor(&self) -> Option<&'static str> {
        self.loop_closer.as_ref().map(|l| l.descriptor_name())
    }

    /// Loop closure's figures so far (`None` when it is off).
    pub fn loop_stats(&self) -> Option<&LoopStats> {
        self.loop_closer.as_ref().map(|l| &l.stats)
    }

    /// Re-derives the pose of every frame anchored at keyframe `first` or later from the
    /// keyframe's current pose.
    fn refresh_frame_poses(&mut self, first: usize) {
        let poses: Vec<Se3> = self.views.iter().map(|v| v.camera.t_cw).collect();
        self.log.follow(first, &poses);
        if let Some(m) = &mut self.moves {
            m.first = Some(m.first.map_or(first, |f| f.min(first)));
        }
    }

    /// The keyframe moves since the last call, for a frame log kept elsewhere (`None` while
    /// the pipeline keeps its own).
    pub(super) fn take_keyframe_moves(&mut self) -> Option<KeyframeMoves> {
        self.moves.as_mut().map(std::mem::take)
    }

    /// Hands the tracking side (the RGB-D tracker and the frame log) to a caller that runs it
    /// apart from mapping; until [`attach_tracking`](Self::attach_tracking), keyframe moves
    /// are recorded for it instead.
    pub(super) fn detach_tracking(&mut self) -> (DepthTracker, FrameLog) {
        self.moves = Some(KeyframeMoves::default());
        let placeholder = DepthTracker::new(
            self.intrinsics,
            self.cfg.odometry.clone(),
            self.cfg.tracking_reference,
            self.cfg.keyframe_threshold_px,
            self.cfg.keyframe_reference_width,
            self.cfg.flow.clone(),
        );
        let tracker = std::mem::replace(&mut self.tracker, placeholder);
        (tracker, std::mem::take(&mut self.log))
    }

    /// Takes the tracking side back (it has followed every move so far), with the number of
    /// frames it received.
    pub(super) fn attach_tracking(
        &mut self,
        tracker: DepthTracker,
        log: FrameLog,
        received: usize,
    ) {
        self.tracker = tracker;
        self.log = log;
        self.received = received;
        self.moves = None;
    }

    /// Shares `cut` with this pipeline: once it is cut, optimisation stops early (see
    /// [`super::cut`]).
    pub fn share_cut(&mut self, cut: CutShort) {
        self.cut = cut;
    }

    /// What a cut left undone; `None` when every planned optimisation step ran.
    pub fn skipped_steps(&self) -> Option<SkippedSteps> {
        self.skipped.any().then_some(self.skipped)
    }

    /// The configuration it runs with.
    pub(super) fn cfg(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// Adds the time tracking and keyframe selection took apart from the pipeline (ms).
    pub(super) fn add_tracking_times(&mut self, tracking_ms: f64, selection_ms: f64) {
        self.totals.tracking_ms += tracking_ms;
        self.totals.keyframe_selection_ms += selection_ms;
    }

    /// The current pose of every keyframe, by view index.
    pub(super) fn view_poses(&self) -> Vec<Se3> {
        self.views.iter().map(|v| v.camera.t_cw).collect()
    }

    /// Finishes the session: `final_iterations` steps over the keyframes (the map, and the
    /// poses with `final_pose_refinement`), then pruning. Frames can still be processed afterwards.
    pub fn finish(&mut self) -> Result<(), PipelineError> {
        self.finish_with(&mut |_, _| {})
    }

    /// [`finish`](Self::finish), calling `on_step(done, total)` after each final step (for
    /// progress displays: 500 steps take minutes on a CPU).
    pub fn finish_with(
        &mut self,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<(), PipelineError> {
        if self.mono.is_some() {
            self.flush_monocular()?;
        } else {
            // Frames past the last keyframe that it leaves unseen.
            self.backfill(None)?;
        }
        self.run_deferred_global_steps(usize::MAX)?;
        let n = self.views.len();
        if n == 0 || self.map.is_empty() || self.cfg.final_iterations == 0 {
            return Ok(());
        }
        let t0 = StageTimer::start("final_adjustment");
        let flags: Vec<bool> = self.views.iter().map(|v| v.optimize_pose).collect();
        if !self.cfg.final_pose_refinement {
            for v in &mut self.views {
                v.optimize_pose = false;
            }
        }
        // Each round visits every keyframe once, in an order shuffled by a fixed LCG so
        // that runs are reproducible.
        let mut order: Vec<usize> = (0..n).collect();
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut result: Result<(), PipelineError> = Ok(());
        let steps = self.cfg.final_iterations;
        let map_lr = self.trainer.map_learning_rates();
        let pose_lr = self.cfg.final_pose_lr.unwrap_or(self.cfg.optim.pose_lr);
        let pose_decay = self.cfg.final_lr_decay.clamp(1e-6, 1.0);
        let map_decay = self
            .cfg
            .final_map_lr_decay
            .unwrap_or(self.cfg.final_lr_decay)
            .clamp(1e-6, 1.0);
        self.skipped.final_steps_planned += steps;
        for it in 0..steps {
            if self.cut.is_cut() {
                break;
            }
            self.skipped.final_steps_done += 1;
            let progress = it as f64 / (steps - 1).max(1) as f64;
            self.trainer
                .set_map_learning_rates(map_lr.scaled(map_decay.powf(progress) as f32));
            if it % n == 0 {
                for i in (1..n).rev() {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    order.swap(i, ((state >> 33) % (i as u64 + 1)) as usize);
                }
            }
            let k = order[it % n];
            self.views[k].set_pose_lr(pose_lr * pose_decay.powf(progress));
            let weights = self.cfg.optim.loss;
            if let Err(e) = self
                .trainer
                .step(&self.map, &mut self.views[k..k + 1], 0, &weights)
            {
                result = Err(e.into());
                break;
            }
            on_step(it + 1, steps);
        }
        self.trainer.set_map_learning_rates(map_lr);
        for (v, f) in self.views.iter_mut().zip(flags) {
            v.optimize_pose = f;
            v.set_pose_lr(self.cfg.optim.pose_lr);
        }
        result?;
        if self.cfg.final_pose_refinement {
            self.refresh_frame_poses(0);
        }
        let cams: Vec<Camera> = self.views.iter().map(|v| v.camera).collect();
        prune(&mut self.map, &cams, &self.cfg.prune)?;
        self.totals.final_adjustment_ms += t0.ms();
        Ok(())
    }

    /// The configuration the pipeline runs with.
    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// Renders every keyframe from its current pose (RGB, clamped) with its exposure, for
    /// evaluation and export.
    pub fn render_keyframes(&self) -> Result<Vec<(usize, RgbImage)>, GpuError> {
        self.keyframes
            .iter()
            .zip(&self.views)
            .map(|(k, v)| Ok((k.frame, self.render_exposed(&v.camera, &v.exposure)?)))
            .collect()
    }

    /// Renders the map from `t_cw` with the session's camera brought to `width × height`
    /// (held-out views, or keyframes at the dataset's own resolution), in the map's own
    /// colours.
    pub fn render_at(&self, t_cw: Se3, width: u32, height: u32) -> Result<RgbImage, GpuError> {
        self.render_at_exposed(t_cw, width, height, &Exposure::default())
    }

    /// As [`render_at`](Self::render_at), the render corrected by `exposure`
    /// ([`exposure_of_frame`](Self::exposure_of_frame) for the frame's own).
    pub fn render_at_exposed(
        &self,
        t_cw: Se3,
        width: u32,
        height: u32,
        exposure: &Exposure,
    ) -> Result<RgbImage, GpuError> {
        let camera = Camera {
            t_cw,
            intrinsics: self.intrinsics.scaled_to(width, height),
            background: [0.0; 3],
        };
        self.render_exposed(&camera, exposure)
    }

    /// The exposure a frame's render gets in evaluation: a keyframe's own; for another frame
    /// the mean of the keyframes before and after it (one of them at the ends), as the
    /// reference code's `harmonize_test_exposure` gives its held-out views. The identity
    /// unless `optim.exposure` learns one.
    pub fn exposure_of_frame(&self, frame: usize) -> Exposure {
        let at = self.keyframes.partition_point(|k| k.frame < frame);
        match (at.checked_sub(1), self.keyframes.get(at)) {
            (_, Some(k)) if k.frame == frame => self.views[at].exposure,
            (Some(before), Some(_)) => self.views[before].exposure.mean(&self.views[at].exposure),
            (Some(before), None) => self.views[before].exposure,
            (None, Some(_)) => self.views[at].exposure,
            (None, None) => Exposure::default(),
        }
    }

    /// Renders the map from `t_cw` with any camera (colour and depth), as users see it.
    pub fn render_view(
        &self,
        t_cw: Se3,
        intrinsics: PinholeIntrinsics,
    ) -> Result<crate::slam::view::RenderedView, GpuError> {
        self.render_full(&Camera {
            t_cw,
            intrinsics,
            background: [0.0; 3],
        })
    }

    /// The far field composited behind the map (RGB-D sessions with `far_field.enabled`);
    /// [`GpuFarField::snapshot`] reads it back.
    pub fn far_field(&self) -> Option<&GpuFarField> {
        self.trainer.far_field.as_ref()
    }

    fn render_full(&self, camera: &Camera) -> Result<crate::slam::view::RenderedView, GpuError> {
        let backdrop = self.far_field().map(|f| f.backdrop(camera));
        crate::slam::view::render_view(&self.raster, &self.map, backdrop, camera)
    }

    fn render_exposed(&self, camera: &Camera, exposure: &Exposure) -> Result<RgbImage, GpuError> {
        let backdrop = self.far_field().map(|f| f.backdrop(camera));
        Ok(crate::slam::view::render_view_exposed(
            &self.raster,
            &self.map,
            backdrop,
            camera,
            exposure,
        )?
        .rgb)
    }
}

/// The frame's sensor depth, checked against its size.
/// Refuses frame `index` unless it has the working size of `k`.
pub(super) fn checked_size(
    frame: &FrameInput,
    k: &PinholeIntrinsics,
    index: usize,
) -> Result<(), PipelineError> {
    let (w, h) = frame.rgb.dimensions();
    if (w, h) != (k.width, k.height) {
        return Err(PipelineError::WrongSize {
            index,
            got_w: w,
            got_h: h,
            w: k.width,
            h: k.height,
        });
    }
    Ok(())
}

pub(super) fn checked_depth(frame: &FrameInput, index: usize) -> Result<DepthImage, PipelineError> {
    let (w, h) = frame.rgb.dimensions();
    let depth = frame
        .depth
        .clone()
        .ok_or(PipelineError::MissingDepth { index })?;
    if (depth.width, depth.height) != (w, h) {
        return Err(PipelineError::DepthSize {
            index,
            dw: depth.width,
            dh: depth.height,
            w,
            h,
        });
    }
    Ok(depth)
}

fn plain_camera(intrinsics: PinholeIntrinsics, t_cw: Se3) -> Camera {
    Camera {
        t_cw,
        intrinsics,
        background: [0.0; 3],
    }
}

/// The map rendered from `camera` as intensity and depth; depth only where the render is
/// mostly opaque (α > 0.5), normalised by α (the rasterizer's depth is Σ zᵢαᵢTᵢ).
fn render_rgbd(
    ctx: &GpuContext,
    raster: &Rasterizer,
    map: &GaussianMap,
    camera: &Camera,
) -> Result<RgbdImage, GpuError> {
    let planes = raster.forward(map, camera)?.read(ctx)?;
    let (w, h) = (camera.width(), camera.height());
    let hw = (w * h) as usize;
    let c = |ch: usize, p: usize| planes[ch * hw + p].clamp(0.0, 1.0);
    let intensity = (0..hw)
        .map(|p| 0.299 * c(0, p) + 0.587 * c(1, p) + 0.114 * c(2, p))
        .collect();
    let depth = crate::slam::view::expected_depth(&planes, hw);
    Ok(RgbdImage::new(w, h, intensity, depth))
}

/// A new RGB-D keyframe handed from tracking to mapping.
pub struct KeyframeJob {
    pub index: usize,
    pub timestamp: f64,
    /// The keyframe it was tracked from (view index) and its pose relative to it; `None` for
    /// the session's first keyframe (the world frame).
    pub reference: Option<(usize, Se3)>,
    pub rgb: RgbImage,
    pub full_rgb: Option<Arc<RgbImage>>,
    pub depth: DepthImage,
    /// Its intensity and depth (loop closure keeps them).
    pub rgbd: RgbdImage,
}

/// What mapping a keyframe gave: its pose after the joint optimisation (and any loop
/// correction), and whether a loop was closed.
#[derive(Clone, Copy, Debug)]
pub struct Mapped {
    pub t_cw: Se3,
    pub loop_closed: bool,
}

/// What moved keyframes since a frame log kept elsewhere last followed: every keyframe from
/// `first` on has a new pose, and loop corrections scaled the offsets anchored at each
/// keyframe (in order).
#[derive(Clone, Debug, Default)]
pub struct KeyframeMoves {
    pub first: Option<usize>,
    pub rescales: Vec<Vec<f64>>,
}

/// A view's pyramid level and loss weights in step `it` of a keyframe's optimisation:
/// the window's (level from `it`, `window` weights decayed with `it`), or with
/// `per_keyframe_schedules` the view's own after `steps_trained` steps (reference code).
fn view_schedule(
    o: &crate::config::OptimConfig,
    it: usize,
    window: crate::splat::loss::LossWeights,
    steps_trained: u32,
) -> (usize, crate::splat::loss::LossWeights) {
    let level_after = |steps: usize| {
        (o.pyramid_levels.max(1) - 1).saturating_sub(steps / o.steps_per_level.max(1))
    };
    if !o.per_keyframe_schedules {
        return (level_after(it), window);
    }
    let mut w = o.loss;
    w.depth *= o
        .depth_weight_decay
        .powi(steps_trained.min(i32::MAX as u32) as i32);
    (level_after(steps_trained as usize), w)
}

#[cfg(test)]
mod tests;
