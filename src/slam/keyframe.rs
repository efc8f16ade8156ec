//! Keyframe selection by optical-flow displacement (paper §III-B): SLAM policy on top of
//! `image::flow`'s corners and Lucas–Kanade tracks (reference values in that module's docs).

use crate::image::flow::{lk_track_pyramids, Pyramid};
use crate::image::GrayImage;

pub use crate::config::FlowParams;

/// Number of tracked points and their mean displacement (None below `min_tracked`).
fn track_mean(
    prev: &Pyramid,
    next: &Pyramid,
    corners: &[[f32; 2]],
    params: &FlowParams,
) -> (usize, Option<f32>) {
    let tracks = lk_track_pyramids(prev, next, corners, &params.lk);
    let (mut count, mut sum) = (0usize, 0.0f64);
    for (p, q) in corners.iter().zip(&tracks) {
        if let Some(q) = q {
            count += 1;
            sum += ((q[0] - p[0]) as f64).hypot((q[1] - p[1]) as f64);
        }
    }
    let mean = (count >= params.min_tracked.max(1)).then(|| (sum / count as f64) as f32);
    (count, mean)
}

/// Detects corners on `prev`, tracks them into `next` and returns their mean displacement in
/// pixels; `None` when fewer than `params.min_tracked` (at least 1) survive.
pub fn mean_displacement(prev: &GrayImage, next: &GrayImage, params: &FlowParams) -> Option<f32> {
    let a = Pyramid::new(prev, params.lk.max_level, params.lk.window);
    let b = Pyramid::new(next, params.lk.max_level, params.lk.window);
    let corners = params.corners.detect(prev);
    track_mean(&a, &b, &corners, params).1
}

/// Why [`KeyframeSelector::observe`] decided as it did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyframeReason {
    /// No keyframe yet.
    First,
    /// The frame size differs from the keyframe's; flow cannot be compared.
    SizeChanged,
    /// The last keyframe had fewer than `min_tracked` corners (textureless), so nothing can be
    /// measured against it.
    FewCorners,
    /// Fewer than `min_tracked` corners survived tracking.
    TrackingLost,
    /// Mean displacement above the threshold.
    Displacement,
    /// Mean displacement at or below the threshold: not a keyframe.
    BelowThreshold,
}

/// Outcome of one [`KeyframeSelector::observe`] call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframeDecision {
    pub is_keyframe: bool,
    pub reason: KeyframeReason,
    /// Mean displacement from the last keyframe, px, when it could be measured.
    pub mean_displacement: Option<f32>,
    /// Corners tracked from the last keyframe into this frame.
    pub tracked: usize,
    /// The threshold used for this frame's width, px.
    pub threshold_px: f32,
}

#[derive(Clone, Debug)]
struct KeyframeRef {
    pyramid: Pyramid,
    corners: Vec<[f32; 2]>,
}

/// Flow-based keyframe selection (paper §III-B, the authors' `FrameTracker`).
///
/// Semantics of [`is_keyframe`](Self::is_keyframe) / [`observe`](Self::observe), frame by frame:
/// - the first frame is a keyframe;
/// - later frames are compared with the **last keyframe** (not the previous frame): corners
///   detected once on the keyframe are tracked into the frame, and the frame is a keyframe when
///   their mean displacement exceeds `threshold_px × width / reference_width` (50 px at 640 px;
///   the reference code keeps 50 px at every width);
/// - when the displacement cannot be measured — fewer than `min_tracked` corners on the keyframe
///   or surviving tracking, or a frame of another size — the frame is a keyframe. Losing the
///   tracks means the view has moved too far (or blurred too much) for the flow to relate it to
///   the keyframe, which is exactly when the map needs a new keyframe: skipping it could leave a
///   gap no later frame can bridge, while an extra keyframe only costs a little optimisation.
///   (This matches the reference; a textureless keyframe therefore makes every following frame
///   a keyframe until texture returns.)
///
/// Every keyframe becomes the new reference, with its pyramid and corners kept.
#[derive(Clone, Debug)]
pub struct KeyframeSelector {
    /// Threshold at `reference_width`, px (50).
    pub threshold_px: f32,
    /// Width at which `threshold_px` applies (640).
    pub reference_width: u32,
    pub params: FlowParams,
    keyframe: Option<KeyframeRef>,
}

impl Default for KeyframeSelector {
    fn default() -> Self {
        Self::new(50.0, 640)
    }
}

impl KeyframeSelector {
    pub fn new(threshold_px: f32, reference_width: u32) -> Self {
        Self::with_params(threshold_px, reference_width, FlowParams::default())
    }

    pub fn with_params(threshold_px: f32, reference_width: u32, params: FlowParams) -> Self {
        Self {
            threshold_px,
            reference_width,
            params,
            keyframe: None,
        }
    }

    /// The displacement threshold for frames `width` px wide.
    pub fn threshold_for_width(&self, width: u32) -> f32 {
        self.threshold_px * width as f32 / self.reference_width.max(1) as f32
    }

    /// Forgets the last keyframe (the next frame will be a keyframe).
    pub fn reset(&mut self) {
        self.keyframe = None;
    }

    pub fn has_keyframe(&self) -> bool {
        self.keyframe.is_some()
    }

    /// Decides whether `frame` is a keyframe (see the type's docs) and, if so, makes it the
    /// reference for the following frames.
    pub fn is_keyframe(&mut self, frame: &GrayImage) -> bool {
        self.observe(frame).is_keyframe
    }

    /// Makes `frame` the reference for the following frames: a keyframe chosen by another
    /// criterion (the pipeline's coverage test) restarts the displacement from it.
    pub fn mark_keyframe(&mut self, frame: &GrayImage) {
        let lk = &self.params.lk;
        self.set_reference(Pyramid::new(frame, lk.max_level, lk.window));
    }

    /// The keyframe's pyramid and corners become what later frames are tracked from.
    fn set_reference(&mut self, pyramid: Pyramid) {
        let corners = self.params.corners.detect(pyramid.base());
        self.keyframe = Some(KeyframeRef { pyramid, corners });
    }

    /// [`is_keyframe`](Self::is_keyframe) with the measurement behind the decision.
    pub fn observe(&mut self, frame: &GrayImage) -> KeyframeDecision {
        let threshold_px = self.threshold_for_width(frame.width);
        let min_tracked = self.params.min_tracked.max(1);
        let lk = &self.params.lk;
        let pyramid = Pyramid::new(frame, lk.max_level, lk.window);
        let (reason, mean, tracked) = match &self.keyframe {
            None => (KeyframeReason::First, None, 0),
            Some(kf)
                if kf.pyramid.base().width != frame.width
                    || kf.pyramid.base().height != frame.height =>
            {
                (KeyframeReason::SizeChanged, None, 0)
            }
            Some(kf) if kf.corners.len() < min_tracked => (KeyframeReason::FewCorners, None, 0),
            Some(kf) => match track_mean(&kf.pyramid, &pyramid, &kf.corners, &self.params) {
                (n, None) => (KeyframeReason::TrackingLost, None, n),
                (n, Some(m)) if m > threshold_px => (KeyframeReason::Displacement, Some(m), n),
                (n, Some(m)) => (KeyframeReason::BelowThreshold, Some(m), n),
            },
        };
        let is_keyframe = reason != KeyframeReason::BelowThreshold;
        if is_keyframe {
            self.set_reference(pyramid);
        }
        KeyframeDecision {
            is_keyframe,
            reason,
            mean_displacement: mean,
            tracked,
            threshold_px,
        }
    }
}

#[cfg(test)]
mod tests;
