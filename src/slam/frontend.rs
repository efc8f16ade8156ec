//! The tracking side of a session (the paper's Table III rows "tracking" and "keyframe
//! selection"), apart from the map: what a frame's pose is as soon as it arrives, and whether
//! it becomes a keyframe. [`Pipeline`](super::pipeline::Pipeline) drives it in line with
//! mapping; [`LivePipeline`](super::live::LivePipeline) drives it on the caller's thread while
//! the mapping of earlier keyframes runs behind it.
//!
//! Frames are kept as offsets from a keyframe ([`FrameLog`]): RGB-D alignment estimates a
//! frame's pose relative to its reference keyframe from the two images alone, so when mapping
//! later moves that keyframe (joint optimisation, loop correction), its frames follow without
//! being tracked again.

use crate::config::MotionKeyframes;
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::GrayImage;

use super::keyframe::{FlowParams, KeyframeSelector};
use super::odometry::{align, OdometryParams, RgbdImage};
use super::pipeline::{FrameOutput, TrackingReference, TrackingSource};

/// Every frame so far with its current pose, kept as its anchor keyframe's pose times an
/// offset.
#[derive(Default)]
pub struct FrameLog {
    pub(super) frames: Vec<FrameOutput>,
    /// Per frame: the keyframe (view index) it is anchored at and its pose relative to it.
    pub(super) anchors: Vec<(usize, Se3)>,
}

impl FrameLog {
    pub fn frames(&self) -> &[FrameOutput] {
        &self.frames
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The keyframe (view index) frame `index` is anchored at.
    pub fn anchor(&self, index: usize) -> Option<usize> {
        self.anchors.get(index).map(|a| a.0)
    }

    /// Appends `out`, anchored at keyframe `view` whose pose is `view_cw` now.
    pub(super) fn push(&mut self, out: FrameOutput, view: usize, view_cw: Se3) {
        self.anchors.push((view, out.t_cw * view_cw.inverse()));
        self.frames.push(out);
    }

    /// Re-derives the pose of every frame anchored at keyframe `first` or later from
    /// `view_cw` (the current pose of every keyframe mapped so far, by view index; frames at
    /// keyframes not mapped yet stay as they are).
    pub(super) fn follow(&mut self, first: usize, view_cw: &[Se3]) {
        for (f, (view, t_rel)) in self.frames.iter_mut().zip(&self.anchors) {
            if *view >= first && *view < view_cw.len() {
                f.t_cw = *t_rel * view_cw[*view];
            }
        }
    }

    /// Frame `from` became keyframe `view`: it and every later frame are anchored at it from
    /// now, at their current poses.
    pub(super) fn reanchor(&mut self, from: usize, view: usize) {
        let Some(base) = self.frames.get(from).map(|f| f.t_cw) else {
            return;
        };
        self.frames[from].keyframe = true;
        for (f, a) in self.frames[from..].iter().zip(&mut self.anchors[from..]) {
            *a = (view, f.t_cw * base.inverse());
        }
    }

    /// Scales every offset by its keyframe's Sim(3) correction (the offset is in the
    /// keyframe's scale); [`follow`](Self::follow) must come after.
    pub(super) fn rescale(&mut self, scales: &[f64]) {
        for (view, t_rel) in &mut self.anchors {
            if let Some(s) = scales.get(*view) {
                t_rel.translation *= s;
            }
        }
    }

    /// The next frame's pose by constant velocity from the last two.
    pub(super) fn constant_velocity(&self) -> Se3 {
        constant_velocity(&self.frames)
    }
}

/// The pose after `frames` by constant velocity from their last two.
pub(super) fn constant_velocity(frames: &[FrameOutput]) -> Se3 {
    match frames {
        [] => Se3::IDENTITY,
        [only] => only.t_cw,
        [.., a, b] => (b.t_cw * a.t_cw.inverse()) * b.t_cw,
    }
}

/// The last keyframe as a tracking reference.
struct ReferenceKeyframe {
    rgbd: RgbdImage,
    /// The view index (the mapper's numbering) frames are anchored at: this keyframe's, or
    /// while keyframes are held for mapping, the newest keyframe mapping has. Its frame index
    /// (its pose is its frame's in the [`FrameLog`], which follows the mapper).
    view: usize,
    frame: usize,
}

/// RGB-D tracking and keyframe selection: dense alignment of each frame against the last
/// keyframe's RGB-D (falling back to the previous frame), and the optical-flow keyframe test.
pub struct DepthTracker {
    intrinsics: PinholeIntrinsics,
    odometry: OdometryParams,
    reference_kind: TrackingReference,
    selector: KeyframeSelector,
    /// The previous frame's intensity and depth (its pose is the log's last).
    previous: Option<RgbdImage>,
    keyframe: Option<ReferenceKeyframe>,
}

impl DepthTracker {
    pub fn new(
        intrinsics: PinholeIntrinsics,
        odometry: OdometryParams,
        reference_kind: TrackingReference,
        keyframe_threshold_px: f32,
        keyframe_reference_width: u32,
        flow: FlowParams,
    ) -> Self {
        Self {
            intrinsics,
            odometry,
            reference_kind,
            selector: KeyframeSelector::with_params(
                keyframe_threshold_px,
                keyframe_reference_width,
                flow,
            ),
            previous: None,
            keyframe: None,
        }
    }

    /// The frame's pose by dense alignment against the configured reference; if that
    /// covers too little of the view, against the previous frame; else the prediction
    /// itself. `model` renders the map at a pose (`TrackingReference::Model`; `None` when
    /// the map is empty).
    pub fn track(
        &self,
        log: &FrameLog,
        predicted: Se3,
        current: &RgbdImage,
        model: &mut dyn FnMut(Se3) -> Result<Option<RgbdImage>, crate::gpu::GpuError>,
    ) -> Result<(Se3, TrackingSource), crate::gpu::GpuError> {
        if log.is_empty() {
            return Ok((predicted, TrackingSource::First));
        }
        let (k, p) = (&self.intrinsics, &self.odometry);
        match self.reference_kind {
            TrackingReference::Keyframe => {
                if let Some(kf) = &self.keyframe {
                    let t_ref = log.frames[kf.frame].t_cw;
                    if let Ok(r) = align(&kf.rgbd, current, k, predicted * t_ref.inverse(), p) {
                        return Ok((r.t_cur_ref * t_ref, TrackingSource::Keyframe));
                    }
                }
            }
            TrackingReference::Model => {
                if let Some(model) = model(predicted)? {
                    if let Ok(r) = align(&model, current, k, Se3::IDENTITY, p) {
                        return Ok((r.t_cur_ref * predicted, TrackingSource::Model));
                    }
                }
            }
        }
        if let (Some(prev), Some(last)) = (&self.previous, log.frames.last()) {
            // Start from the predicted motion relative to the previous frame.
            let t_prev = last.t_cw;
            if let Ok(r) = align(prev, current, k, predicted * t_prev.inverse(), p) {
                return Ok((r.t_cur_ref * t_prev, TrackingSource::PreviousFrame));
            }
        }
        Ok((predicted, TrackingSource::Lost))
    }

    /// The optical-flow keyframe test: whether the frame is one (later frames are then
    /// measured from it).
    pub fn flow_keyframe(&mut self, gray: &GrayImage) -> bool {
        self.selector.observe(gray).is_keyframe
    }

    /// The motion keyframe test ([`MotionKeyframes`]): whether `t_cw` is farther from the
    /// tracking reference keyframe (its pose as `log` has it) than `m` allows: rotated by
    /// more than `max_rotation_deg`, or moved by more than `max_translation` of that
    /// keyframe's median depth. False before the first keyframe.
    pub fn moved_from_keyframe(&self, log: &FrameLog, t_cw: Se3, m: &MotionKeyframes) -> bool {
        let Some(kf) = &self.keyframe else {
            return false;
        };
        let Some(at) = log.frames.get(kf.frame) else {
            return false;
        };
        let rel = t_cw * at.t_cw.inverse();
        if rel.angle().to_degrees() > m.max_rotation_deg {
            return true;
        }
        let mut depths: Vec<f32> = kf
            .rgbd
            .depth
            .iter()
            .copied()
            .filter(|z| z.is_finite() && *z > 0.0)
            .collect();
        if depths.is_empty() {
            return false;
        }
        let mid = depths.len() / 2;
        let median = *depths.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1 as f64;
        rel.translation.length() > m.max_translation * median
    }

    /// Makes the frame a keyframe chosen by another criterion (coverage, motion).
    pub fn mark_keyframe(&mut self, gray: &GrayImage) {
        self.selector.mark_keyframe(gray);
    }

    /// The keyframe just made (view `view`, frame `frame`) is the tracking reference from now.
    pub fn keyframe_made(&mut self, rgbd: RgbdImage, view: usize, frame: usize) {
        self.keyframe = Some(ReferenceKeyframe { rgbd, view, frame });
    }

    /// Frame `frame` (not handed to mapping yet: a held keyframe) is the tracking reference
    /// from now; frames tracked against it stay anchored at the last keyframe mapping has.
    pub fn hold_reference(&mut self, rgbd: RgbdImage, frame: usize) {
        if let Some(k) = &mut self.keyframe {
            (k.rgbd, k.frame) = (rgbd, frame);
        }
    }

    /// A held keyframe became keyframe `view`: frames are anchored there from now (the
    /// reference image stays the newest held frame's, [`hold_reference`](Self::hold_reference)).
    pub fn anchor_at(&mut self, view: usize) {
        if let Some(k) = &mut self.keyframe {
            k.view = view;
        }
    }

    /// The view index frames are anchored at (`None` before the first keyframe).
    pub fn anchor_view(&self) -> Option<usize> {
        self.keyframe.as_ref().map(|k| k.view)
    }

    /// The frame just tracked is the fallback reference for the next.
    pub fn set_previous(&mut self, rgbd: RgbdImage) {
        self.previous = Some(rgbd);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    /// The motion test measures from the reference keyframe's pose as the log has it, turns in
    /// degrees and distance against that keyframe's median depth.
    #[test]
    fn a_frame_far_from_the_keyframe_by_turn_or_distance_is_one() {
        let k = PinholeIntrinsics::new(50.0, 50.0, 8.0, 6.0, 16, 12);
        let mut t = DepthTracker::new(
            k,
            OdometryParams::default(),
            TrackingReference::Keyframe,
            50.0,
            640,
            FlowParams::default(),
        );
        let m = MotionKeyframes::default();
        let mut log = FrameLog::default();
        let at = |t_cw| FrameOutput {
            index: 0,
            timestamp: 0.0,
            t_cw,
            keyframe: true,
            tracking: TrackingSource::First,
            loop_closed: false,
        };
        let turned = |deg: f64| Se3 {
            rotation: DQuat::from_rotation_y(deg.to_radians()),
            translation: DVec3::ZERO,
        };
        let moved = |x: f64| Se3 {
            rotation: DQuat::IDENTITY,
            translation: DVec3::new(x, 0.0, 0.0),
        };
        assert!(
            !t.moved_from_keyframe(&log, turned(30.0), &m),
            "no keyframe yet"
        );
        // The keyframe (frame 0) sees a wall 2 m away (one hole, which does not count).
        let kf_pose = moved(1.0);
        log.push(at(kf_pose), 0, kf_pose);
        let mut depth = vec![2.0f32; 16 * 12];
        depth[0] = 0.0;
        t.keyframe_made(RgbdImage::new(16, 12, vec![0.5; 16 * 12], depth), 0, 0);
        let from_kf = |rel: Se3| rel * kf_pose;
        assert!(!t.moved_from_keyframe(&log, from_kf(turned(7.0)), &m));
        assert!(t.moved_from_keyframe(&log, from_kf(turned(9.0)), &m));
        // 8 % of 2 m: 16 cm.
        assert!(!t.moved_from_keyframe(&log, from_kf(moved(0.15)), &m));
        assert!(t.moved_from_keyframe(&log, from_kf(moved(0.17)), &m));
    }
}
