//! The monocular path (paper §III-B): RGB frames only. Keyframes are chosen by optical flow
//! as on RGB-D; every `window` new keyframes (plus the one shared with the previous window)
//! go through the geometric prior in one pass, which gives their relative poses, the camera,
//! depth and confidence. The window is chained to the map through the shared keyframe and
//! scaled by ρ (Eq. 5), then each keyframe expands the map from its confident prior depth and
//! the window is jointly optimised, through the same code as RGB-D keyframes.
//!
//! Frames between keyframes are tracked photometrically (no depth of their own) against the
//! nearer keyframe's intensity and confident prior depth, starting from the pose interpolated
//! between the keyframes around them. A frame after a keyframe whose window has
//! not been predicted yet has to wait for it: its output is `Pending` until then, with the
//! last resolved pose, or, where the caller asks for provisional poses (a live session), its
//! photometric alignment against the newest resolved keyframe.

use std::sync::Arc;

use ::image::RgbImage;

use crate::geometry::{PinholeIntrinsics, Se3, Sim3};
use crate::image::DepthImage;
use crate::image::GrayImage;
use crate::prior::{FramePrior, GeometryPrior, PriorError, PriorInput};
use crate::slam::odometry::{align, OdometryParams, RgbdImage};
use crate::slam::scale::{align_scale, confidence_threshold};
use crate::splat::loss::Target;
use crate::splat::train::View;

use super::{
    fill_holes_far, ExpansionDepth, FrameInput, FrameOutput, Pipeline, PipelineError, StageTimer,
    TrackingReference, TrackingSource,
};
use crate::slam::loop_closure::LoopConstraint;

pub(super) struct Monocular {
    pub prior: Box<dyn GeometryPrior>,
    /// Frames received but not resolved, oldest first: from the first keyframe waiting for
    /// its window's prediction up to the newest frame.
    pending: Vec<PendingFrame>,
    /// The last predicted keyframe, first frame of the next window.
    shared: Option<SharedKeyframe>,
    /// Per keyframe: its pose from the chained, scale-aligned prior alone.
    pub prior_only: Vec<Se3>,
    /// ρ of each window: for the first the factor that sets the map's unit
    /// ([`MAP_MEDIAN_DEPTH`]); 1 where the alignment found no pixel.
    pub scales: Vec<f64>,
    /// Per keyframe: intensity and confident prior depth, the reference that frames between
    /// keyframes are aligned against.
    keyframe_rgbd: Vec<RgbdImage>,
    /// Per keyframe: its colour image, which loop verification sends through the prior
    /// again with the loop keyframe's (the extended window of Eq. 13).
    keyframe_rgb: Vec<RgbImage>,
    /// Per keyframe: the frame as it arrived, kept where the prior or the place descriptor
    /// predicts from originals ([`GeometryPrior::wants_full_resolution`]).
    keyframe_full: Vec<Option<Arc<RgbImage>>>,
    /// What the prior predicted for keyframes since the caller last took them (for logs).
    pub records: Vec<PriorRecord>,
    /// Pending frames get a provisional pose ([`Pipeline::set_provisional_poses`]).
    pub provisional: bool,
    /// The last provisional pose since the last window was resolved: where the next
    /// pending frame's alignment starts.
    last_provisional: Option<Se3>,
}

/// The prior's prediction for one keyframe, as the pipeline used it.
#[derive(Clone, Debug)]
pub struct PriorRecord {
    pub frame: usize,
    pub timestamp: f64,
    /// Confident depth in the map's scale (0 elsewhere).
    pub depth: DepthImage,
    pub intrinsics: PinholeIntrinsics,
}

/// The newest resolved keyframe as a monocular frame's reference: its intensity and
/// confident prior depth, its pose, the camera the prior gave, and the photometric alignment's
/// parameters.
#[derive(Clone)]
pub struct ProvisionalReference {
    /// Its frame index.
    pub frame: usize,
    pub rgbd: RgbdImage,
    pub t_cw: Se3,
    pub intrinsics: PinholeIntrinsics,
    pub odometry: OdometryParams,
}

impl ProvisionalReference {
    /// `gray`'s pose aligned photometrically against this keyframe from `init`; `None` when
    /// the alignment fails.
    pub fn align(&self, gray: &GrayImage, init: Se3) -> Option<Se3> {
        let k = &self.intrinsics;
        let n = (k.width * k.height) as usize;
        let current = RgbdImage::new(k.width, k.height, gray.data.clone(), vec![0.0; n]);
        align(
            &self.rgbd,
            &current,
            k,
            init * self.t_cw.inverse(),
            &self.odometry,
        )
        .ok()
        .map(|r| r.t_cur_ref * self.t_cw)
    }
}

struct PendingFrame {
    index: usize,
    timestamp: f64,
    rgb: RgbImage,
    /// The original of a keyframe, where a learned model wants it.
    full_rgb: Option<Arc<RgbImage>>,
    keyframe: bool,
}

struct SharedKeyframe {
    frame: usize,
    timestamp: f64,
    rgb: RgbImage,
    full_rgb: Option<Arc<RgbImage>>,
    /// Its prediction in the previous window, already in the map's scale.
    prior: FramePrior,
    /// Its index in `Pipeline::views`.
    view: usize,
    prior_only: Se3,
}

impl Monocular {
    pub fn new(prior: Box<dyn GeometryPrior>) -> Self {
        Self {
            prior,
            pending: Vec::new(),
            shared: None,
            prior_only: Vec::new(),
            scales: Vec::new(),
            keyframe_rgbd: Vec::new(),
            keyframe_rgb: Vec::new(),
            keyframe_full: Vec::new(),
            records: Vec::new(),
            provisional: false,
            last_provisional: None,
        }
    }

    fn pending_keyframes(&self) -> usize {
        self.pending.iter().filter(|f| f.keyframe).count()
    }
}

/// Depth where the prior is confident (at or above the `drop` quantile), 0 elsewhere.
fn confident_depth(p: &FramePrior, drop: f64) -> DepthImage {
    let t = confidence_threshold(&p.confidence, drop);
    let data = p
        .depth
        .data
        .iter()
        .zip(&p.confidence)
        .map(|(z, c)| {
            if *c >= t && z.is_finite() && *z > 0.0 {
                *z
            } else {
                0.0
            }
        })
        .collect();
    DepthImage::new(p.depth.width, p.depth.height, data)
}

/// The map's unit on the monocular path: the first window is scaled so that the median of its
/// confident prior depths is this, whatever units the prior predicts in (VGGT's
/// scene-normalised ones, where a room is ~1; a reference prior's metres times a random
/// factor). Every later window is aligned to the map (Eq. 5), so the whole map is in these
/// units, and the pipeline's thresholds and step sizes that are in metres (tracking's depth
/// gate and range, the near plane, Gaussian sizes, loop closure's σ and shift bounds, the
/// learning rates of positions) act on every scene as on a room seen from 2 m, where they were
/// tuned (ICL living room: median depth 1.84 m). A monocular map and trajectory have no metric
/// scale; these units say so no less than VGGT's.
pub const MAP_MEDIAN_DEPTH: f64 = 2.0;

/// The factor that brings a first window to [`MAP_MEDIAN_DEPTH`]: over the confident depths of
/// all its frames; `None` when none is confident.
fn map_unit(priors: &[FramePrior], drop: f64) -> Option<f64> {
    let mut z: Vec<f32> = priors
        .iter()
        .flat_map(|p| confident_depth(p, drop).data)
        .filter(|z| *z > 0.0)
        .collect();
    if z.is_empty() {
        return None;
    }
    let mid = z.len() / 2;
    let median = f64::from(*z.select_nth_unstable_by(mid, f32::total_cmp).1);
    Some(MAP_MEDIAN_DEPTH / median).filter(|c| c.is_finite() && *c > 0.0)
}

fn photometric(p: &OdometryParams) -> OdometryParams {
    OdometryParams {
        depth_weight: 0.0,
        ..p.clone()
    }
}

/// Pre-alignment refuses a map render that covers less of the image than this: too little of
/// the map is seen to correct the pose by.
const PREALIGN_MIN_COVERAGE: f64 = 0.3;
/// Pre-alignment refuses corrections above this rotation (rad, 5°): the reference prior's
/// default error is 1°, and VGGT's relative-rotation errors are of that order.
const PREALIGN_MAX_ROTATION: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// Pre-alignment refuses shifts above this fraction of the rendered median depth.
const PREALIGN_MAX_SHIFT: f64 = 0.1;

/// Mean absolute intensity difference between the keyframe (`gray`) and two renders of the
/// map, over the pixels opaque in both (depth > 0): the same pixels judge both poses.
fn residuals(a: &RgbdImage, b: &RgbdImage, gray: &[f32]) -> (f64, f64) {
    let (mut ea, mut eb, mut n) = (0.0, 0.0, 0usize);
    for (p, g) in gray.iter().enumerate() {
        if a.depth[p] > 0.0 && b.depth[p] > 0.0 {
            ea += f64::from((a.intensity[p] - g).abs());
            eb += f64::from((b.intensity[p] - g).abs());
            n += 1;
        }
    }
    if n == 0 {
        return (0.0, f64::INFINITY);
    }
    (ea / n as f64, eb / n as f64)
}

impl Pipeline {
    pub(super) fn process_monocular(
        &mut self,
        frame: FrameInput,
    ) -> Result<FrameOutput, PipelineError> {
        // `process` checked the size.
        let gray = GrayImage::from_rgb8(&frame.rgb);
        let t1 = StageTimer::start("keyframe_selection");
        let keyframe = self.tracker.flow_keyframe(&gray);
        self.totals.keyframe_selection_ms += t1.ms();
        self.process_monocular_as(frame, gray, keyframe)
    }

    /// [`process_monocular`](Self::process_monocular) of a frame whose keyframe test ran
    /// elsewhere (mapping behind tracking: `slam::live`), with `gray` its intensity.
    pub(in crate::slam) fn process_monocular_as(
        &mut self,
        frame: FrameInput,
        gray: GrayImage,
        keyframe: bool,
    ) -> Result<FrameOutput, PipelineError> {
        let index = self.received;
        self.received += 1;
        let mono = self.mono.as_ref().expect("monocular pipeline");
        if !keyframe && mono.pending.is_empty() && !self.views.is_empty() {
            // Nothing waits for a prediction: track against the last keyframe now.
            let t0 = StageTimer::start("tracking");
            let predicted = self.constant_velocity();
            let anchor = self.views.len() - 1;
            let reference = &mono.keyframe_rgbd[anchor];
            let (t_cw, tracking) = self.track_monocular(reference, anchor, predicted, &gray)?;
            self.totals.tracking_ms += t0.ms();
            return Ok(self.push_frame(index, frame.timestamp, t_cw, false, tracking, anchor));
        }
        let wants_full = self
            .loop_closer
            .as_ref()
            .is_some_and(|lc| lc.wants_full_resolution());
        let mono = self.mono.as_mut().expect("monocular pipeline");
        let wants_full = keyframe && (wants_full || mono.prior.wants_full_resolution());
        mono.pending.push(PendingFrame {
            index,
            timestamp: frame.timestamp,
            rgb: frame.rgb,
            full_rgb: frame.full_rgb.filter(|_| wants_full),
            keyframe,
        });
        if keyframe && mono.pending_keyframes() >= self.cfg.window.max(1) {
            self.resolve_window()?;
        }
        if let Some(out) = self.log.frames.last().filter(|f| f.index == index) {
            return Ok(*out);
        }
        let t0 = StageTimer::start("tracking");
        let t_cw = self.provisional_pose(&gray)?;
        self.totals.tracking_ms += t0.ms();
        Ok(FrameOutput {
            index,
            timestamp: frame.timestamp,
            t_cw,
            keyframe,
            tracking: TrackingSource::Pending,
            loop_closed: false,
        })
    }

    /// Asks for provisional poses of pending frames (off by default: an offline run reads
    /// only the resolved trajectory, and each costs one photometric alignment).
    pub fn set_provisional_poses(&mut self, on: bool) {
        if let Some(m) = self.mono.as_mut() {
            m.provisional = on;
        }
    }

    /// A pending frame's pose until its window is resolved: the last resolved one, or with
    /// provisional poses on, the frame aligned photometrically against the newest resolved
    /// keyframe's intensity and confident prior depth, from the previous provisional pose
    /// (the constant-velocity prediction for the first). It never enters the frame log:
    /// the window's resolution gives the frame its pose.
    fn provisional_pose(&mut self, gray: &GrayImage) -> Result<Se3, PipelineError> {
        let last = self.log.frames.last().map_or(Se3::IDENTITY, |f| f.t_cw);
        let m = self.mono.as_ref().expect("monocular pipeline");
        let Some(anchor) = self.views.len().checked_sub(1).filter(|_| m.provisional) else {
            return Ok(last);
        };
        let init = m
            .last_provisional
            .unwrap_or_else(|| self.constant_velocity());
        let (t_cw, source) = self.track_monocular(&m.keyframe_rgbd[anchor], anchor, init, gray)?;
        if source == TrackingSource::Lost {
            return Ok(last);
        }
        self.mono
            .as_mut()
            .expect("monocular pipeline")
            .last_provisional = Some(t_cw);
        Ok(t_cw)
    }

    /// What a frame's provisional pose is aligned against: the newest resolved keyframe
    /// (`None` before the first window is resolved).
    pub(in crate::slam) fn provisional_reference(&self) -> Option<ProvisionalReference> {
        let m = self.mono.as_ref()?;
        let view = self.views.len().checked_sub(1)?;
        Some(ProvisionalReference {
            frame: self.keyframes[view].frame,
            rgbd: m.keyframe_rgbd[view].clone(),
            t_cw: self.views[view].camera.t_cw,
            intrinsics: self.intrinsics,
            odometry: photometric(&self.cfg.odometry),
        })
    }

    /// Takes back prior records a caller took but did not log (they stay for the next).
    pub(in crate::slam) fn restore_prior_records(&mut self, mut records: Vec<PriorRecord>) {
        if let Some(m) = self.mono.as_mut() {
            records.append(&mut m.records);
            m.records = records;
        }
    }

    /// Predicts the waiting keyframes' window, if any, and resolves every pending frame (the
    /// session is finishing).
    pub(super) fn flush_monocular(&mut self) -> Result<(), PipelineError> {
        let waiting = self.mono.as_ref().is_some_and(|m| !m.pending.is_empty());
        if waiting {
            self.resolve_window()?;
        }
        Ok(())
    }

    fn constant_velocity(&self) -> Se3 {
        self.log.constant_velocity()
    }

    fn push_frame(
        &mut self,
        index: usize,
        timestamp: f64,
        t_cw: Se3,
        keyframe: bool,
        tracking: TrackingSource,
        anchor: usize,
    ) -> FrameOutput {
        let out = FrameOutput {
            index,
            timestamp,
            t_cw,
            keyframe,
            tracking,
            loop_closed: false,
        };
        self.log
            .anchors
            .push((anchor, t_cw * self.views[anchor].camera.t_cw.inverse()));
        self.log.frames.push(out);
        out
    }

    /// A frame without depth, photometrically against keyframe `anchor` (`reference`: its
    /// intensity and confident prior depth, at its current pose) or, with
    /// `TrackingReference::Model`, against the map's render at `init`. The prediction itself
    /// when neither aligns.
    fn track_monocular(
        &self,
        reference: &RgbdImage,
        anchor: usize,
        init: Se3,
        gray: &GrayImage,
    ) -> Result<(Se3, TrackingSource), PipelineError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let current = RgbdImage::new(w, h, gray.data.clone(), vec![0.0; (w * h) as usize]);
        let k = &self.intrinsics;
        let p = photometric(&self.cfg.odometry);
        if self.cfg.tracking_reference == TrackingReference::Model && !self.map.is_empty() {
            let model = self.render_rgbd(&self.camera(init))?;
            if let Ok(r) = align(&model, &current, k, Se3::IDENTITY, &p) {
                return Ok((r.t_cur_ref * init, TrackingSource::Model));
            }
        }
        let t_ref = self.views[anchor].camera.t_cw;
        if let Ok(r) = align(reference, &current, k, init * t_ref.inverse(), &p) {
            return Ok((r.t_cur_ref * t_ref, TrackingSource::Keyframe));
        }
        Ok((init, TrackingSource::Lost))
    }

    /// A keyframe's prior pose corrected by photometric alignment against the map's render
    /// there (opaque pixels only). The correction is kept only when it is plausible and
    /// helps: the render must cover [`PREALIGN_MIN_COVERAGE`] of the image, the correction
    /// must stay within [`PREALIGN_MAX_ROTATION`] and [`PREALIGN_MAX_SHIFT`] of the rendered
    /// median depth (a prior's pose error, not a jump to another basin), and the render at
    /// the corrected pose must match the keyframe better than at the prior pose, over the
    /// pixels opaque in both. Otherwise, or when the alignment fails, the prior pose.
    fn prealign(
        &self,
        t_cw: Se3,
        gray: &GrayImage,
        depth: &DepthImage,
    ) -> Result<Se3, PipelineError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let model = self.render_rgbd(&self.camera(t_cw))?;
        let mut opaque: Vec<f32> = model.depth.iter().copied().filter(|z| *z > 0.0).collect();
        if (opaque.len() as f64) < PREALIGN_MIN_COVERAGE * (w * h) as f64 {
            return Ok(t_cw);
        }
        let mid = opaque.len() / 2;
        let median = f64::from(*opaque.select_nth_unstable_by(mid, f32::total_cmp).1);
        // The keyframe's confident prior depth (in the map's scale) constrains the alignment
        // geometrically as well: intensity alone drifted along the rotation-translation
        // ambiguity (BENCHMARKS.md, monocular).
        let current = RgbdImage::new(w, h, gray.data.clone(), depth.data.clone());
        let p = &self.cfg.odometry;
        let Ok(r) = align(&model, &current, &self.intrinsics, Se3::IDENTITY, p) else {
            return Ok(t_cw);
        };
        let d = r.t_cur_ref;
        if d.angle() > PREALIGN_MAX_ROTATION || d.translation.length() > PREALIGN_MAX_SHIFT * median
        {
            tracing::debug!(
                rotation_rad = d.angle(),
                shift_m = d.translation.length(),
                "keyframe pre-alignment refused: implausible correction"
            );
            return Ok(t_cw);
        }
        let candidate = d * t_cw;
        let moved = self.render_rgbd(&self.camera(candidate))?;
        let (before, after) = residuals(&model, &moved, &gray.data);
        Ok(if after < before {
            candidate
        } else {
            tracing::debug!(
                before,
                after,
                "keyframe pre-alignment refused: no better match"
            );
            t_cw
        })
    }

    /// `keyframe_pose_warmup` pose-only steps of a new keyframe's `view` against the current
    /// map (map fixed, exposure fixed), at the tracking learning rate (a prior's error is
    /// centimetres and a degree: at the joint optimisation's 1e-4 per step, 20 steps move a
    /// pose 2 mm), the first half at the coarsest level, then at full resolution. The result
    /// is kept only if the full-resolution loss at the new pose is below the loss at the
    /// prior's and the correction is within [`PREALIGN_MAX_ROTATION`] and
    /// [`PREALIGN_MAX_SHIFT`] of the keyframe's median depth.
    fn warm_up_pose(&mut self, view: View, depth: &DepthImage) -> Result<View, PipelineError> {
        let t0 = view.camera.t_cw;
        let mut v =
            View::new(view.camera, view.pyramid).with_learning_rates(self.cfg.tracking_lr, 0.0);
        v.optimize_pose = false;
        v.optimize_exposure = false;
        let coarse = self.cfg.optim.pyramid_levels.max(1) - 1;
        let w = self.cfg.optim.loss;
        let mut views = [v];
        let before = self
            .trainer
            .step_with(&self.map, &mut views, 0, &w, false)?
            .losses[0];
        views[0].optimize_pose = true;
        let n = self.cfg.keyframe_pose_warmup;
        for i in 0..n {
            let level = if i < n / 2 { coarse } else { 0 };
            self.trainer
                .step_with(&self.map, &mut views, level, &w, false)?;
        }
        views[0].optimize_pose = false;
        let after = self
            .trainer
            .step_with(&self.map, &mut views, 0, &w, false)?
            .losses[0];
        let [mut v] = views;
        let mut z: Vec<f32> = depth.data.iter().copied().filter(|z| *z > 0.0).collect();
        let median = if z.is_empty() {
            0.0
        } else {
            let mid = z.len() / 2;
            f64::from(*z.select_nth_unstable_by(mid, f32::total_cmp).1)
        };
        let d = v.camera.t_cw * t0.inverse();
        let plausible = d.angle() <= PREALIGN_MAX_ROTATION
            && d.translation.length() <= PREALIGN_MAX_SHIFT * median;
        let accepted = after < before && plausible;
        tracing::debug!(
            before,
            after,
            rotation_deg = d.angle().to_degrees(),
            shift_mm = d.translation.length() * 1e3,
            accepted,
            "keyframe pose warm-up"
        );
        if !accepted {
            v.camera.t_cw = t0;
        }
        Ok(View::new(v.camera, v.pyramid))
    }

    fn resolve_window(&mut self) -> Result<(), PipelineError> {
        let mut mono = self.mono.take().expect("monocular pipeline");
        let r = self.resolve_window_with(&mut mono);
        self.mono = Some(mono);
        r
    }

    /// Runs the prior on the shared keyframe and the waiting ones, chains and scales the
    /// window into the map, adds its keyframes and resolves every pending frame.
    fn resolve_window_with(&mut self, m: &mut Monocular) -> Result<(), PipelineError> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let known = m.shared.is_some().then_some(self.intrinsics);
        let mut inputs = Vec::new();
        if let Some(s) = &m.shared {
            inputs.push(PriorInput {
                frame: s.frame,
                timestamp: s.timestamp,
                rgb: &s.rgb,
                full_rgb: s.full_rgb.as_deref(),
                depth: None,
                intrinsics: known,
                pose_guess: None,
            });
        }
        let keyframes: Vec<usize> = (0..m.pending.len())
            .filter(|&i| m.pending[i].keyframe)
            .collect();
        for &i in &keyframes {
            let f = &m.pending[i];
            inputs.push(PriorInput {
                frame: f.index,
                timestamp: f.timestamp,
                rgb: &f.rgb,
                full_rgb: f.full_rgb.as_deref(),
                depth: None,
                intrinsics: known,
                pose_guess: None,
            });
        }
        let t0 = StageTimer::start("prior");
        let priors = m.prior.predict(&inputs)?;
        self.totals.prior_ms += t0.ms();
        if priors.len() != inputs.len()
            || priors.iter().any(|p| {
                (p.depth.width, p.depth.height) != (w, h)
                    || p.confidence.len() != p.depth.data.len()
            })
        {
            return Err(PriorError::Model(format!(
                "the prior answered {} frames for a window of {} at {w}x{h}, or at another size",
                priors.len(),
                inputs.len()
            ))
            .into());
        }
        let drop = self.cfg.confidence_drop;
        let (t_first, t_first_prior, first_view, offset) = match &m.shared {
            Some(s) => (self.views[s.view].camera.t_cw, s.prior_only, s.view, 1),
            None => {
                // The camera comes from the first window and stays fixed: f = (fx + fy) / 2
                // and the principal point, averaged over the window's frames. (The reference
                // code takes (fx + fy) / 2 of the first frame only and puts the principal point
                // at the image centre, ((W − 1) / 2, (H − 1) / 2).)
                let n = priors.len() as f64;
                let mean = |f: &dyn Fn(&PinholeIntrinsics) -> f64| {
                    priors.iter().map(|p| f(&p.intrinsics)).sum::<f64>() / n
                };
                let focal = mean(&|k| 0.5 * (k.fx + k.fy));
                let (cx, cy) = (mean(&|k| k.cx), mean(&|k| k.cy));
                self.intrinsics = PinholeIntrinsics::new(focal, focal, cx, cy, w, h);
                (Se3::IDENTITY, Se3::IDENTITY, self.views.len(), 0)
            }
        };
        let rho = match &m.shared {
            Some(s) => align_scale(&s.prior, &priors[0], drop)
                .map(|e| e.rho)
                .filter(|r| r.is_finite() && *r > 0.0)
                .unwrap_or_else(|| {
                    tracing::warn!("no confident pixel shared by consecutive windows: scale kept");
                    1.0
                }),
            // The first window sets the map's unit.
            None => map_unit(&priors, drop).unwrap_or_else(|| {
                tracing::warn!(
                    "no confident depth in the first window: the map keeps the prior's units"
                );
                1.0
            }),
        };
        // Evaluation: the window's scale drifts by a log-normal step of σ = RATE.
        let rho = match (&mut self.drift, &m.shared) {
            (Some((rng, rate)), Some(_)) => rho * (*rate * rng.normal()).exp(),
            _ => rho,
        };
        m.scales.push(rho);

        let levels = self.cfg.optim.pyramid_levels;
        let mut last = None;
        for (j, &pi) in keyframes.iter().enumerate() {
            let mut fp = priors[j + offset].clone();
            fp.t_cw.translation *= rho;
            for z in &mut fp.depth.data {
                *z *= rho as f32;
            }
            fp.intrinsics = self.intrinsics;
            let mut t_cw = fp.t_cw * t_first;
            if let (Some((rng, rate)), Some(last)) = (&mut self.drift, self.views.last()) {
                t_cw = super::drifted(t_cw, last.camera.t_cw, rng, *rate);
            }
            let prior_only = fp.t_cw * t_first_prior;
            let depth = confident_depth(&fp, drop);
            let f = &m.pending[pi];
            let gray = GrayImage::from_rgb8(&f.rgb);
            if self.cfg.keyframe_prealignment && !self.map.is_empty() {
                t_cw = self.prealign(t_cw, &gray, &depth)?;
            }
            let target = Target::upload(&self.ctx, &f.rgb, Some(&depth))?;
            let pyramid = self.trainer.pyramid(target, levels)?;
            let mut view = View::new(self.camera(t_cw), pyramid);
            if self.cfg.keyframe_pose_warmup > 0 && !self.map.is_empty() {
                view = self.warm_up_pose(view, &depth)?;
            }
            let spawn = match self.cfg.expansion_depth {
                ExpansionDepth::Confident => depth.clone(),
                ExpansionDepth::All => fill_holes_far(&fp.depth),
            };
            self.expand_and_optimise(f.index, f.timestamp, view, &f.rgb, &spawn, first_view)?;
            m.prior_only.push(prior_only);
            m.records.push(PriorRecord {
                frame: f.index,
                timestamp: f.timestamp,
                depth: depth.clone(),
                intrinsics: self.intrinsics,
            });
            m.keyframe_rgbd
                .push(RgbdImage::new(w, h, gray.data, depth.data));
            m.keyframe_rgb.push(f.rgb.clone());
            m.keyframe_full.push(f.full_rgb.clone());
            last = Some((pi, fp, prior_only));
        }

        // Resolve the pending frames in order: keyframes at their optimised pose, the others
        // tracked from the keyframe before them.
        let t1 = StageTimer::start("tracking");
        let pending = std::mem::take(&mut m.pending);
        m.last_provisional = None;
        let first_new_view = self.views.len() - keyframes.len();
        let mut view = first_new_view;
        let mut next_kf = 0usize;
        let mut result = Ok(());
        for f in &pending {
            if f.keyframe {
                view = first_new_view + next_kf;
                next_kf += 1;
                let t_cw = self.views[view].camera.t_cw;
                self.push_frame(
                    f.index,
                    f.timestamp,
                    t_cw,
                    true,
                    TrackingSource::Prior,
                    view,
                );
                continue;
            }
            // Between keyframe `view` and the next one (if it exists): interpolate to start,
            // and align against the nearer of the two (photometric alignment degrades with the
            // displacement from its reference).
            let before = self.keyframes[view].frame;
            let (init, anchor) = match self.keyframes.get(view + 1) {
                Some(k) if view + 1 < self.views.len() => {
                    let s = (f.index - before) as f64 / (k.frame - before) as f64;
                    let init = Se3::interpolate(
                        &self.views[view].camera.t_cw,
                        &self.views[view + 1].camera.t_cw,
                        s,
                    );
                    (init, if s > 0.5 { view + 1 } else { view })
                }
                _ => (self.constant_velocity(), view),
            };
            let gray = GrayImage::from_rgb8(&f.rgb);
            match self.track_monocular(&m.keyframe_rgbd[anchor], anchor, init, &gray) {
                Ok((t_cw, src)) => {
                    self.push_frame(f.index, f.timestamp, t_cw, false, src, anchor);
                }
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
        }
        self.totals.tracking_ms += t1.ms();
        result?;
        if let Some((pi, fp, prior_only)) = last {
            let f = &pending[pi];
            m.shared = Some(SharedKeyframe {
                frame: f.index,
                timestamp: f.timestamp,
                rgb: f.rgb.clone(),
                full_rgb: f.full_rgb.clone(),
                prior: fp,
                view: self.views.len() - 1,
                prior_only,
            });
        }
        if self.loop_closer.is_some() {
            self.close_loops_monocular(m, first_new_view)?;
        }
        Ok(())
    }

    /// Loop closure after a window (paper §III-E): each new keyframe's candidates are sent
    /// through the prior together with it (the extended window of Eq. 13, here one loop
    /// keyframe at a time), the prediction is scaled to the loop keyframe's map (and the
    /// query's, for their relative scale), checked photometrically, and verified loops join a
    /// Sim(3) pose graph. Its corrections move keyframes, frames and Gaussians (scale too),
    /// and the keyframes' depths and the shared keyframe's prior with them.
    fn close_loops_monocular(
        &mut self,
        m: &mut Monocular,
        first_new: usize,
    ) -> Result<(), PipelineError> {
        let t0 = std::time::Instant::now();
        let mut found = Vec::new();
        for q in first_new..self.views.len() {
            let lc = self.loop_closer.as_mut().expect("loop closure on");
            let place_rgb = m.keyframe_full[q]
                .as_deref()
                .filter(|_| lc.wants_full_resolution())
                .unwrap_or(&m.keyframe_rgb[q]);
            for (l, similarity) in lc.propose(place_rgb) {
                match self.verify_monocular(m, l, q, similarity)? {
                    Some(c) => found.push(c),
                    None => {
                        let lc = self.loop_closer.as_mut().expect("loop closure on");
                        lc.stats.rejected += 1;
                    }
                }
            }
        }
        let lc = self.loop_closer.as_mut().expect("loop closure on");
        lc.stats.detection_ms += t0.elapsed().as_secs_f64() * 1e3;
        // Every depth kept per keyframe follows its map's scale: the tracking references, the
        // shared keyframe's prior, and the training targets (whose depth term would pull the
        // corrected Gaussians back to the old scale).
        let mut rescale = |p: &mut Pipeline, corrections: &[Sim3]| -> Result<(), PipelineError> {
            let levels = p.cfg.optim.pyramid_levels;
            for (i, c) in corrections.iter().enumerate() {
                if (c.scale - 1.0).abs() < 1e-12 {
                    continue;
                }
                let rgbd = &mut m.keyframe_rgbd[i];
                rgbd.depth.iter_mut().for_each(|z| *z *= c.scale as f32);
                let depth = DepthImage::new(rgbd.width, rgbd.height, rgbd.depth.clone());
                let target = Target::upload(&p.ctx, &m.keyframe_rgb[i], Some(&depth))?;
                p.views[i].pyramid = p.trainer.pyramid(target, levels)?;
            }
            if let Some(shared) = &mut m.shared {
                let s = corrections[shared.view].scale;
                shared
                    .prior
                    .depth
                    .data
                    .iter_mut()
                    .for_each(|z| *z *= s as f32);
                shared.prior.t_cw.translation *= s;
            }
            Ok(())
        };
        if self.close_and_correct(found, &mut rescale)?.is_some() {
            if let Some(f) = self.log.frames.last_mut() {
                f.loop_closed = true;
            }
        }
        Ok(())
    }

    /// Verifies loop keyframe `l` for query keyframe `q` through the prior: both keyframes in
    /// one prediction (`l` first), scaled to each keyframe's map by the median ratio of its
    /// stored depth to the predicted one, then the query's image aligned photometrically
    /// against `l` from the predicted relative pose; the loop holds when enough of the view
    /// aligns and the alignment stays near the prediction. `None` when it does not verify (a
    /// failing prior too: loop closure must not fail the session).
    fn verify_monocular(
        &self,
        m: &mut Monocular,
        l: usize,
        q: usize,
        similarity: f32,
    ) -> Result<Option<LoopConstraint>, PipelineError> {
        let known = Some(self.intrinsics);
        let input = |i: usize| PriorInput {
            frame: self.keyframes[i].frame,
            timestamp: self.keyframes[i].timestamp,
            rgb: &m.keyframe_rgb[i],
            full_rgb: m.keyframe_full[i].as_deref(),
            depth: None,
            intrinsics: known,
            pose_guess: None,
        };
        // (Timed with loop detection, not with the windows' prior stage.)
        let predicted = m.prior.predict(&[input(l), input(q)]);
        let priors = match predicted {
            Ok(p) if p.len() == 2 => p,
            Ok(p) => {
                tracing::warn!(
                    answers = p.len(),
                    "loop verification: the prior did not answer 2"
                );
                return Ok(None);
            }
            Err(e) => {
                tracing::warn!("loop verification: the prior failed: {e}");
                return Ok(None);
            }
        };
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let wrong_size = |p: &FramePrior| {
            (p.depth.width, p.depth.height) != (w, h) || p.confidence.len() != p.depth.data.len()
        };
        if priors.iter().any(wrong_size) {
            tracing::warn!("loop verification: the prior answered at another size");
            return Ok(None);
        }
        let drop = self.cfg.confidence_drop;
        let (Some(rho_l), Some(rho_q)) = (
            map_to_prior_scale(&m.keyframe_rgbd[l].depth, &priors[0], drop),
            map_to_prior_scale(&m.keyframe_rgbd[q].depth, &priors[1], drop),
        ) else {
            tracing::debug!(l, q, "loop verification: too little shared confident depth");
            return Ok(None);
        };
        // T_q←l in l's map scale (the prediction's first frame is the identity).
        let mut t_ql = priors[1].t_cw * priors[0].t_cw.inverse();
        t_ql.translation *= rho_l;
        let cfg = &self.cfg.loop_closure;
        let r = match align(
            &m.keyframe_rgbd[l],
            &m.keyframe_rgbd[q],
            &self.intrinsics,
            t_ql,
            &photometric(&self.cfg.odometry),
        ) {
            Ok(r) => r,
            Err(_) => return Ok(None),
        };
        let moved = r.t_cur_ref * t_ql.inverse();
        let shift = moved.translation.length();
        let turn = moved.rotation.angle_between(glam::DQuat::IDENTITY);
        let agrees = shift <= MONO_LOOP_MAX_SHIFT.max(0.25 * t_ql.translation.length())
            && turn <= MONO_LOOP_MAX_ROTATION;
        tracing::debug!(
            l,
            q,
            rho_l,
            rho_q,
            inliers = r.inlier_fraction,
            shift,
            turn,
            "loop verification"
        );
        if r.inlier_fraction < cfg.min_inlier_fraction || !agrees {
            return Ok(None);
        }
        Ok(Some(LoopConstraint {
            query: q,
            matched: l,
            similarity,
            t_query_matched: r.t_cur_ref,
            inlier_fraction: r.inlier_fraction,
            depth_rmse: r.depth_rmse,
            from_sparse: false,
            scale: rho_l / rho_q,
        }))
    }
}

/// A monocular loop's photometric alignment may move the prior's relative pose by at most
/// this much (in map units, which are the first window's scale: metres only as far as the
/// prior's are; or a quarter of the predicted translation if larger) and this angle (rad, 5°):
/// farther, the image and the prediction disagree and the loop is not taken.
const MONO_LOOP_MAX_SHIFT: f64 = 0.05;
const MONO_LOOP_MAX_ROTATION: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// The factor from `prior`'s depth to the map's (`map_depth`, 0 = none): the median ratio over
/// pixels both have, the prior's confident ones; `None` under 5 % of the image.
fn map_to_prior_scale(map_depth: &[f32], prior: &FramePrior, drop: f64) -> Option<f64> {
    let t = confidence_threshold(&prior.confidence, drop);
    let mut ratios: Vec<f64> = map_depth
        .iter()
        .zip(&prior.depth.data)
        .zip(&prior.confidence)
        .filter(|((m, p), c)| **m > 0.0 && **p > 0.0 && p.is_finite() && **c >= t)
        .map(|((m, p), _)| f64::from(*m) / f64::from(*p))
        .collect();
    if ratios.len() * 20 < map_depth.len() || ratios.is_empty() {
        return None;
    }
    let mid = ratios.len() / 2;
    ratios.select_nth_unstable_by(mid, f64::total_cmp);
    Some(ratios[mid]).filter(|r| r.is_finite() && *r > 0.0)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::dataset::{open_sequence, Dataset, OpenOptions};
    use crate::eval::ate::{ate, AlignMode, AteOptions};
    use crate::gpu::test_util::gpu;
    use crate::prior::reference::{DatasetReference, ReferenceParams, ReferencePrior};
    use crate::slam::pipeline::PipelineConfig;
    use crate::trajectory::Trajectory;

    /// The working size of these tests. A step's cost on lavapipe is about 256 pixel
    /// evaluations per tile intersection, so it grows with the map: ~6 000 Gaussians a
    /// keyframe at 160×120, ~1 100 at 80×60 (`geogs bench raster --kernels`).
    pub(super) const SIZE: (u32, u32) = (80, 60);

    fn sample(limit: usize) -> Arc<dyn Dataset + Send + Sync> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let opts = OpenOptions {
            limit: Some(limit),
            ..Default::default()
        };
        Arc::new(open_sequence(&dir, &opts).unwrap())
    }

    /// Sim(3) ATE RMSE of (frame, T_cw) pairs against the dataset's reference.
    pub(super) fn sim3_ate(ds: &dyn Dataset, est: &[(usize, Se3)]) -> f64 {
        let t: Vec<f64> = est.iter().map(|e| e.0 as f64).collect();
        let r: Vec<Se3> = est
            .iter()
            .map(|e| ds.reference_pose_cw(e.0).unwrap())
            .collect();
        let e: Vec<Se3> = est.iter().map(|e| e.1).collect();
        let opts = AteOptions {
            align: AlignMode::Sim3,
            max_dt: 0.01,
            offset: 0.0,
        };
        ate(
            &Trajectory::from_poses_cw(t.clone(), &r),
            &Trajectory::from_poses_cw(t, &e),
            &opts,
        )
        .unwrap()
        .stats
        .rmse
    }

    /// An exact reference prior (no noise; each window still at its own random scale).
    pub(super) fn exact_params(seed: u64) -> ReferenceParams {
        ReferenceParams {
            trans: 0.0,
            rot_deg: 0.0,
            depth: 0.0,
            seed,
            ..Default::default()
        }
    }

    /// The reference prior over `ds`'s own poses and depth.
    pub(super) fn reference_prior(
        ds: &Arc<dyn Dataset + Send + Sync>,
        params: ReferenceParams,
    ) -> ReferencePrior {
        ReferencePrior::new(Box::new(DatasetReference::new(ds.clone()).unwrap()), params)
    }

    pub(super) fn run(
        ds: &Arc<dyn Dataset + Send + Sync>,
        params: ReferenceParams,
        cfg: PipelineConfig,
    ) -> Pipeline {
        run_with(ds, Box::new(reference_prior(ds, params)), cfg)
    }

    /// The pipeline at [`SIZE`] over `ds`'s frames, prepared as the server and `geogs run` do.
    pub(super) fn run_with(
        ds: &Arc<dyn Dataset + Send + Sync>,
        prior: Box<dyn GeometryPrior>,
        cfg: PipelineConfig,
    ) -> Pipeline {
        run_at(ds, prior, cfg, SIZE)
    }

    /// [`run_with`] at another working size.
    fn run_at(
        ds: &Arc<dyn Dataset + Send + Sync>,
        prior: Box<dyn GeometryPrior>,
        cfg: PipelineConfig,
        (w, h): (u32, u32),
    ) -> Pipeline {
        let ctx = gpu(&Default::default()).unwrap();
        let mut p = Pipeline::monocular(ctx, w, h, cfg, prior);
        for i in 0..ds.len() {
            let f = ds.frame(i).unwrap();
            let input = crate::slam::pipeline::prepare_frame(f.timestamp, f.rgb, None, w, h);
            let out = p.process(input).unwrap();
            assert_eq!(out.index, i);
        }
        p.finish().unwrap();
        eprintln!(
            "{} keyframes, {} Gaussians, stage times: {:?}, loops: {:?}",
            p.keyframe_poses().len(),
            p.map().len(),
            p.stage_times(),
            p.loop_stats()
        );
        p
    }

    /// (working frame, original) sizes of one prior input.
    type Sizes = ((u32, u32), Option<(u32, u32)>);

    /// Records the sizes of what each window showed it, then answers as the reference prior.
    struct Spy {
        inner: ReferencePrior,
        wants: bool,
        seen: Arc<std::sync::Mutex<Vec<Sizes>>>,
    }

    impl GeometryPrior for Spy {
        fn name(&self) -> &str {
            "spy"
        }
        fn wants_full_resolution(&self) -> bool {
            self.wants
        }
        fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError> {
            let mut seen = self.seen.lock().unwrap();
            seen.extend(
                window
                    .iter()
                    .map(|f| (f.rgb.dimensions(), f.full_rgb.map(|o| o.dimensions()))),
            );
            self.inner.predict(window)
        }
    }

    /// A learned prior is shown every keyframe as it arrived (320×240 here) beside the working
    /// frame ([`SIZE`]), and answers at the working size; a prior that does not ask is shown
    /// no originals, and none are kept.
    #[test]
    fn learned_priors_see_the_frames_as_they_arrived() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let ds = sample(8);
        let mut cfg = quick();
        cfg.keyframe_threshold_px = 8.0;
        cfg.optim.iterations_per_keyframe = 1;
        cfg.final_iterations = 0;
        for wants in [true, false] {
            let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
            let inner = reference_prior(&ds, ReferenceParams::default());
            let spy = Spy {
                inner,
                wants,
                seen: seen.clone(),
            };
            let p = run_with(&ds, Box::new(spy), cfg.clone());
            let seen = seen.lock().unwrap();
            assert!(seen.len() >= 3, "{seen:?}");
            let original = wants.then_some((320, 240));
            assert!(
                seen.iter().all(|s| *s == (SIZE, original)),
                "wants {wants}: {seen:?}"
            );
            let m = p.mono.as_ref().unwrap();
            assert_eq!(m.keyframe_full.len(), p.views.len());
            assert!(m.keyframe_full.iter().all(|o| o.is_some() == wants));
        }
    }

    /// Sim(3) ATE of the keyframes from the chained prior alone, of the refined keyframes,
    /// and of every frame.
    fn ates(ds: &dyn Dataset, p: &Pipeline) -> (f64, f64, f64) {
        let (chain, _) = p.prior_only_poses().unwrap();
        let kfs = p.keyframe_poses();
        let chained: Vec<(usize, Se3)> =
            kfs.iter().map(|k| k.0).zip(chain.iter().copied()).collect();
        let refined: Vec<(usize, Se3)> = kfs.iter().map(|k| (k.0, k.2)).collect();
        let frames: Vec<(usize, Se3)> = p.frames().iter().map(|f| (f.index, f.t_cw)).collect();
        (
            sim3_ate(ds, &chained),
            sim3_ate(ds, &refined),
            sim3_ate(ds, &frames),
        )
    }

    fn quick() -> PipelineConfig {
        let mut cfg = PipelineConfig {
            window: 3,
            keyframe_threshold_px: 20.0,
            ..Default::default()
        };
        cfg.optim.iterations_per_keyframe = 15;
        // A quarter of the primitives (DoG gain 2 instead of 8): lavapipe pays per primitive.
        cfg.expand.dog.gain = 2.0;
        cfg
    }

    /// Pending frames answered with a provisional pose (aligned against the newest resolved
    /// keyframe) are closer to the pose their window later gives them than the last resolved
    /// pose the answer repeats otherwise; the resolved trajectory is the same either way.
    #[test]
    fn provisional_poses_are_closer_than_the_last_resolved_one() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let ds = sample(14);
        let mut cfg = quick();
        cfg.keyframe_threshold_px = 8.0;
        cfg.optim.iterations_per_keyframe = 2;
        cfg.final_iterations = 0;
        // Answers and resolved poses come from the windows; loop corrections (`loop_tests`)
        // would only add their global adjustment's time.
        cfg.loop_closure.enabled = false;
        let exact = exact_params(3);
        let run = |provisional: bool| {
            let prior = reference_prior(&ds, exact.clone());
            let ctx = gpu(&Default::default()).unwrap();
            let mut p = Pipeline::monocular(ctx, SIZE.0, SIZE.1, cfg.clone(), Box::new(prior));
            p.set_provisional_poses(provisional);
            let mut answered = Vec::new();
            for i in 0..ds.len() {
                let f = ds.frame(i).unwrap();
                let input =
                    crate::slam::pipeline::prepare_frame(f.timestamp, f.rgb, None, SIZE.0, SIZE.1);
                let resolved_before = !p.views.is_empty();
                let out = p.process(input).unwrap();
                if out.tracking == TrackingSource::Pending && resolved_before {
                    answered.push((i, out.t_cw));
                }
            }
            p.finish().unwrap();
            let frames: Vec<Se3> = p.frames().iter().map(|f| f.t_cw).collect();
            // Mean camera-centre distance of the answers from the resolved poses.
            let error = answered
                .iter()
                .map(|(i, t)| (t.inverse().translation - frames[*i].inverse().translation).length())
                .sum::<f64>()
                / answered.len().max(1) as f64;
            (answered.len(), error, frames)
        };
        let (n, repeated, frames_off) = run(false);
        let (m, provisional, frames_on) = run(true);
        eprintln!(
            "{n} pending answers: last resolved pose {repeated:.4}, provisional {provisional:.4} (map units)"
        );
        assert!(
            n >= 3 && n == m,
            "{n} / {m} pending frames after the first window"
        );
        assert!(
            provisional < 0.5 * repeated,
            "provisional {provisional} vs repeated {repeated}"
        );
        assert_eq!(
            frames_on, frames_off,
            "provisional answers change nothing resolved"
        );
    }

    /// With an exact prior (no noise, but each window at its own random scale) the chain
    /// through the shared keyframes and ρ reproduces the reference trajectory up to one global
    /// scale: every window is brought to the first one's.
    #[test]
    fn chains_windows_into_one_scale() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let ds = sample(24);
        let exact = exact_params(3);
        let mut cfg = quick();
        cfg.keyframe_threshold_px = 8.0;
        cfg.optim.iterations_per_keyframe = 2;
        // The chain is the prior's alone: loop corrections (two on this forward sample, whose
        // global adjustment was 70 % of the test's time) do not change it; `loop_tests` has them.
        cfg.loop_closure.enabled = false;
        let p = run(&ds, exact, cfg);
        let (chain, scales) = p.prior_only_poses().unwrap();
        let kfs = p.keyframe_poses();
        assert!(scales.len() >= 3, "windows {scales:?}");
        assert!(
            scales[1..].iter().any(|s| (s - 1.0).abs() > 0.02),
            "{scales:?}"
        );
        let chained: Vec<(usize, Se3)> =
            kfs.iter().map(|k| k.0).zip(chain.iter().copied()).collect();
        let e = sim3_ate(&*ds, &chained);
        eprintln!(
            "exact prior: {} keyframes, ρ {scales:?}, chained ATE {e:.6} m",
            kfs.len()
        );
        assert!(e < 1e-3, "{e}");
        // Every frame is resolved, keyframes from the prior, in order.
        assert_eq!(p.frames().len(), ds.len());
        assert!(p.frames().iter().enumerate().all(|(i, f)| f.index == i));
        assert!(p
            .frames()
            .iter()
            .all(|f| f.keyframe == (f.tracking == TrackingSource::Prior)));
    }

    /// A noisy prior (the defaults): refinement (joint optimisation, photometric tracking
    /// between keyframes) keeps the trajectory close to the reference, and the map renders
    /// its keyframes.
    #[test]
    fn refines_a_noisy_prior() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let ds = sample(24);
        let params = ReferenceParams {
            seed: 1,
            ..Default::default()
        };
        let p = run(&ds, params, quick());
        let (before, after, all) = ates(&*ds, &p);
        eprintln!(
            "noisy prior: {} keyframes, ATE prior only {before:.4} m, refined {after:.4} m, all frames {all:.4} m, {} Gaussians",
            p.keyframe_poses().len(),
            p.map().len()
        );
        assert!(after < before, "{after} vs {before}");
        assert!(all < 0.05, "{all}");
        assert!(!p.map().is_empty());
        assert!(p
            .frames()
            .iter()
            .filter(|f| !f.keyframe)
            .all(|f| f.tracking == TrackingSource::Keyframe));
    }

    /// A guarded keyframe correction (`set` switches it on) on a barely optimised map (15
    /// steps per keyframe): it refines at least as well as the prior alone and keeps every
    /// frame near the reference.
    fn guarded_correction_does_not_diverge(name: &str, set: impl FnOnce(&mut PipelineConfig)) {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let ds = sample(24);
        let params = ReferenceParams {
            seed: 1,
            ..Default::default()
        };
        let mut cfg = quick();
        // The guard is what is tested; the forward-only sample's loop corrections would only
        // add their global adjustment's time.
        cfg.loop_closure.enabled = false;
        set(&mut cfg);
        // At 160×120: at 80×60 the photometric pre-alignment is too coarse for its guard.
        let p = run_at(&ds, Box::new(reference_prior(&ds, params)), cfg, (160, 120));
        let (before, after, all) = ates(&*ds, &p);
        eprintln!(
            "{name}: ATE prior only {before:.4} m, refined {after:.4} m, all frames {all:.4} m"
        );
        assert!(after < before, "{after} vs {before}");
        assert!(all < 0.05, "{all}");
    }

    /// Unguarded, pre-alignment diverged here (9 mm -> 14 cm); the guard keeps only
    /// corrections that match the map better.
    #[test]
    fn guarded_prealignment_does_not_diverge() {
        guarded_correction_does_not_diverge("pre-aligned", |c| c.keyframe_prealignment = true);
    }

    #[test]
    fn guarded_pose_warmup_does_not_diverge() {
        guarded_correction_does_not_diverge("pose warm-up", |c| c.keyframe_pose_warmup = 10);
    }
}

#[cfg(test)]
mod loop_tests {
    use std::path::Path;
    use std::sync::Arc;

    use super::*;
    use crate::dataset::{open_sequence, Dataset, DatasetError, DatasetKind, Frame, OpenOptions};
    use crate::gpu::test_util::gpu;
    use crate::prior::reference::{
        DatasetReference, ReferenceParams, ReferencePrior, ReferenceSource, ReferenceUnits,
    };
    use crate::slam::pipeline::{DriftInjection, PipelineConfig};

    /// A dataset's frames in another order (a revisit), timestamped by position.
    struct Replayed {
        inner: Box<dyn Dataset + Send + Sync>,
        order: Vec<usize>,
    }

    impl Dataset for Replayed {
        fn kind(&self) -> DatasetKind {
            self.inner.kind()
        }
        fn root(&self) -> &Path {
            self.inner.root()
        }
        fn len(&self) -> usize {
            self.order.len()
        }
        fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
            let mut f = self.inner.frame(self.order[i])?;
            (f.index, f.timestamp) = (i, i as f64);
            Ok(f)
        }
        fn timestamp(&self, i: usize) -> f64 {
            i as f64
        }
        fn has_timestamps(&self) -> bool {
            false
        }
        fn intrinsics(&self) -> Option<PinholeIntrinsics> {
            self.inner.intrinsics()
        }
        fn has_depth(&self) -> bool {
            self.inner.has_depth()
        }
        fn depth_scale(&self) -> Option<f64> {
            self.inner.depth_scale()
        }
        fn has_poses(&self) -> bool {
            self.inner.has_poses()
        }
        fn reference_pose_cw(&self, i: usize) -> Option<Se3> {
            self.inner.reference_pose_cw(self.order[i])
        }
        fn rgb_path(&self, i: usize) -> &Path {
            self.inner.rgb_path(self.order[i])
        }
        fn depth_path(&self, i: usize) -> Option<&Path> {
            self.inner.depth_path(self.order[i])
        }
    }

    /// The reference in other units: depth and trajectory × `factor`, as a scene measured in
    /// other units would be.
    struct Scaled {
        inner: DatasetReference,
        factor: f64,
    }

    impl ReferenceSource for Scaled {
        fn reference(&self, frame: usize) -> Result<(DepthImage, Se3), String> {
            let (mut depth, mut t_cw) = self.inner.reference(frame)?;
            for z in &mut depth.data {
                *z *= self.factor as f32;
            }
            t_cw.translation *= self.factor;
            Ok((depth, t_cw))
        }
        fn intrinsics(&self) -> PinholeIntrinsics {
            self.inner.intrinsics()
        }
    }

    /// The sample's frames 0, 10, …, 40 and back to 0: a revisit.
    const FORWARD_BACKWARD: [usize; 9] = [0, 10, 20, 30, 40, 30, 20, 10, 0];

    /// The sample's frames in `order`, and a quick configuration that makes every frame a
    /// keyframe (windows of 2) with drift injected into the keyframes' poses and the windows'
    /// scales, for loop closure to correct.
    fn replayed(order: &[usize]) -> (Arc<dyn Dataset + Send + Sync>, PipelineConfig) {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
        let inner = open_sequence(&root, &OpenOptions::default()).unwrap();
        let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(Replayed {
            inner: Box::new(inner),
            order: order.to_vec(),
        });
        let mut cfg = PipelineConfig {
            window: 2,
            keyframe_threshold_px: 0.0, // every frame a keyframe
            ..Default::default()
        };
        cfg.optim.iterations_per_keyframe = 2;
        cfg.final_iterations = 0;
        cfg.loop_closure.global_steps_per_keyframe = 1;
        cfg.inject_drift = Some(DriftInjection { rate: 0.2, seed: 3 });
        // A quarter of the primitives (DoG gain 2 instead of 8): lavapipe pays per primitive.
        cfg.expand.dog.gain = 2.0;
        (ds, cfg)
    }

    /// A scene in other units (depth and trajectory × 4 and × 0.25, through a prior in metric
    /// units whose noise is scale-free: rotations, relative depth, per-window scale) gives the
    /// same keyframe trajectory (Sim(3) ATE against the unscaled reference within 10 %) and the
    /// same renders (keyframe PSNR within 0.5 dB), with loop closure (the replayed
    /// forward–backward sample with drift, as the loop test below) and without it (its forward
    /// half): the first window sets the map's unit, so no threshold in metres sees the prior's
    /// units. (The two scenes are 16× apart; a first run against × 1 as well gave the same
    /// figures to four digits, at twice the time.)
    #[test]
    fn a_scene_in_other_units_gives_the_same_result() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let (ds, cfg) = replayed(&FORWARD_BACKWARD);
        let params = ReferenceParams {
            units: ReferenceUnits::Metric,
            trans: 0.0,
            rot_deg: 0.5,
            seed: 5,
            ..Default::default()
        };
        let frames: Vec<RgbImage> = (0..ds.len())
            .map(|i| {
                let rgb = ds.frame(i).unwrap().rgb;
                let (w, h) = super::tests::SIZE;
                ::image::imageops::resize(&rgb, w, h, ::image::imageops::FilterType::Triangle)
            })
            .collect();
        for loops in [true, false] {
            let mut cfg = cfg.clone();
            cfg.loop_closure.enabled = loops;
            let ds = if loops {
                ds.clone()
            } else {
                replayed(&FORWARD_BACKWARD[..5]).0
            };
            let measure = |factor: f64| {
                let source = Scaled {
                    inner: DatasetReference::new(ds.clone()).unwrap(),
                    factor,
                };
                let prior = ReferencePrior::new(Box::new(source), params.clone());
                let p = super::tests::run_with(&ds, Box::new(prior), cfg.clone());
                let kfs: Vec<(usize, Se3)> =
                    p.keyframe_poses().iter().map(|k| (k.0, k.2)).collect();
                let psnr: Vec<f64> = p
                    .render_keyframes()
                    .unwrap()
                    .iter()
                    .map(|(f, img)| {
                        crate::eval::image_metrics::psnr(
                            &crate::eval::image_metrics::ImageF64::from_rgb8(img),
                            &crate::eval::image_metrics::ImageF64::from_rgb8(&frames[*f]),
                        )
                    })
                    .collect();
                let loops = p.loop_stats().map_or(0, |s| s.corrections);
                (
                    super::tests::sim3_ate(&*ds, &kfs),
                    psnr.iter().sum::<f64>() / psnr.len() as f64,
                    loops,
                )
            };
            let (ate1, psnr1, loops1) = measure(4.0);
            let (ate, psnr, n) = measure(0.25);
            eprintln!(
                "loop closure {loops}: x0.25: ATE {ate:.5} (x4 {ate1:.5}), PSNR {psnr:.2} (x4 {psnr1:.2}) dB, corrections {n} ({loops1})"
            );
            assert!((ate / ate1 - 1.0).abs() < 0.1, "{ate} vs {ate1}");
            assert!((psnr - psnr1).abs() < 0.5, "{psnr} vs {psnr1} dB");
            assert_eq!(n, loops1, "loop corrections");
            if loops {
                assert!(loops1 >= 1, "the loop case closes no loop");
            }
        }
    }

    /// Monocular loop closure (Sim(3)): the sample's frames 0, 10, …, 40 and back to 0 on the
    /// reference prior (exact relative poses and depth, a random scale per window) with
    /// drift injected into the keyframes' poses and the windows' scales. The backward half
    /// closes loops onto the forward one through the prior, the graph's corrections carry a
    /// scale, and the keyframes end closer to the reference than without loop closure.
    #[test]
    fn closes_loops_with_scale_drift() {
        if gpu(&Default::default()).is_none() {
            return;
        }
        let order = FORWARD_BACKWARD.to_vec();
        let (ds, cfg) = replayed(&order);
        let exact = super::tests::exact_params(5);
        let run = |cfg: PipelineConfig| super::tests::run(&ds, exact.clone(), cfg);
        let closed = run(cfg.clone());
        let mut off = cfg;
        off.loop_closure.enabled = false;
        let open_loop = run(off);
        let ate = |p: &Pipeline| {
            let kfs: Vec<(usize, Se3)> = p.keyframe_poses().iter().map(|k| (k.0, k.2)).collect();
            super::tests::sim3_ate(&*ds, &kfs)
        };
        let stats = closed.loop_stats().unwrap().clone();
        let (with, without) = (ate(&closed), ate(&open_loop));
        let scales: Vec<f64> = closed.loops().iter().map(|l| l.scale).collect();
        eprintln!(
            "monocular loop closure: {stats:?}, loop scales {scales:?}; keyframe ATE {without:.4} m without, {with:.4} m with"
        );
        assert_eq!(closed.place_descriptor(), Some("gradient-thumbnail"));
        assert!(stats.accepted >= 1 && stats.corrections >= 1, "{stats:?}");
        assert!(
            stats.edges.iter().all(|&(q, _)| q >= order.len() / 2),
            "a loop within the forward half: {stats:?}"
        );
        assert!(
            without > 0.02,
            "too little drift to correct: {without:.4} m"
        );
        assert!(with < 0.8 * without, "{without:.4} m -> {with:.4} m");
        assert!(closed.frames().iter().any(|f| f.loop_closed));
    }
}
