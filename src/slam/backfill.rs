//! Keyframes for what no keyframe sees. Keyframe tests (flow displacement, coverage) look at a
//! frame when it arrives, against the keyframes before it; a frame between two keyframes can
//! still see surfaces that neither of them sees (a slow pan past furniture, a turn behind an
//! occluder). Nothing supervises those surfaces: later optimisation, fitting other views,
//! moves their Gaussians freely, and held-out views there render badly (on ICL living room 1,
//! the slow pan in its second quarter: BENCHMARKS.md, Far field, "keyframes by backfill",
//! which also says why it is off by default).
//!
//! So, with depth, the frames since the last keyframe are kept; when the next keyframe is
//! chosen (or the session finishes), the kept frame that the window's keyframes and the new one
//! leave most unseen becomes a keyframe first, if that exceeds `max_unseen`. "Seen" is
//! geometric: a pixel's back-projected point lands inside a keyframe's image where that
//! keyframe's depth agrees with it. No rendering, so it cannot be fooled by large Gaussians
//! that make the map opaque but wrong.

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::DepthImage;
use ::image::RgbImage;

pub use crate::config::BackfillKeyframes;

/// A depth map at a pose, the unit of the visibility test.
#[derive(Clone, Copy)]
pub struct DepthView<'a> {
    pub t_cw: Se3,
    pub depth: &'a DepthImage,
}

/// The fraction of `frame`'s measured pixels (depth > 0) that none of `keyframes` sees: every
/// `stride`-th pixel in each direction is tested (1 at the fast preset's 160 × 120). All depth
/// maps are at `k`'s resolution. 0 for a frame without measured pixels.
pub fn unseen_fraction(
    k: &PinholeIntrinsics,
    frame: DepthView<'_>,
    keyframes: &[DepthView<'_>],
    depth_tolerance: f32,
    stride: u32,
) -> f32 {
    let (w, h) = (k.width, k.height);
    let t_wc = frame.t_cw.inverse();
    // Camera-from-frame transforms, composed once.
    let kf_from_frame: Vec<Se3> = keyframes.iter().map(|v| v.t_cw * t_wc).collect();
    let (mut measured, mut unseen) = (0usize, 0usize);
    let stride = stride.max(1);
    for y in (0..h).step_by(stride as usize) {
        for x in (0..w).step_by(stride as usize) {
            let z = frame.depth.data[(y * w + x) as usize];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            measured += 1;
            let p = k.unproject(glam::DVec2::new(x as f64 + 0.5, y as f64 + 0.5), z as f64);
            let seen = keyframes.iter().zip(&kf_from_frame).any(|(kf, t)| {
                let q = t.transform_point(p);
                let Some(uv) = k.project(q) else {
                    return false;
                };
                if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x < w as f64 && uv.y < h as f64) {
                    return false;
                }
                let d = kf.depth.data[(uv.y as u32 * w + uv.x as u32) as usize];
                d.is_finite() && d > 0.0 && (d as f64 - q.z).abs() <= depth_tolerance as f64 * q.z
            });
            unseen += usize::from(!seen);
        }
    }
    unseen as f32 / measured.max(1) as f32
}

/// The pixel stride that keeps the visibility test near 20 000 samples a frame.
pub fn stride_for(k: &PinholeIntrinsics) -> u32 {
    let pixels = k.width as f64 * k.height as f64;
    (pixels / 20_000.0).sqrt().ceil().max(1.0) as u32
}

/// A frame kept since the last keyframe.
pub struct KeptFrame {
    /// Processed-frame index.
    pub index: usize,
    pub rgb: RgbImage,
    pub depth: DepthImage,
}

/// The frames since the last keyframe, thinned to at most `capacity`.
#[derive(Default)]
pub struct KeptFrames {
    frames: Vec<KeptFrame>,
}

impl KeptFrames {
    pub fn push(&mut self, frame: KeptFrame, capacity: usize) {
        if self.frames.len() >= capacity.max(2) {
            // Every other frame from the oldest, so that the whole gap stays sampled.
            let mut i = 0;
            self.frames.retain(|_| {
                i += 1;
                i % 2 == 1
            });
        }
        self.frames.push(frame);
    }

    pub fn clear(&mut self) {
        self.frames.clear();
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn indices(&self) -> Vec<usize> {
        self.frames.iter().map(|f| f.index).collect()
    }

    /// Whether frame `index` is kept (the frames are few: at most `capacity`).
    pub fn contains(&self, index: usize) -> bool {
        self.frames.iter().any(|f| f.index == index)
    }

    /// The kept frame that `keyframes` leave most unseen, with its fraction, when that is over
    /// `max_unseen`; `pose(index)` gives a kept frame's current pose. Removes it.
    pub fn take_least_seen(
        &mut self,
        k: &PinholeIntrinsics,
        keyframes: &[DepthView<'_>],
        pose: impl Fn(usize) -> Se3,
        c: &BackfillKeyframes,
    ) -> Option<(KeptFrame, f32)> {
        let stride = stride_for(k);
        let (best, unseen) = self
            .frames
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let view = DepthView {
                    t_cw: pose(f.index),
                    depth: &f.depth,
                };
                (
                    i,
                    unseen_fraction(k, view, keyframes, c.depth_tolerance, stride),
                )
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        (unseen > c.max_unseen).then(|| (self.frames.remove(best), unseen))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{DQuat, DVec3};

    /// A fronto-parallel wall at depth `z` seen from a camera at x = `x` (looking along +z).
    fn wall(k: &PinholeIntrinsics, x: f64, z: f32) -> (Se3, DepthImage) {
        let t_cw = Se3::new(DQuat::IDENTITY, DVec3::new(-x, 0.0, 0.0));
        let n = (k.width * k.height) as usize;
        (t_cw, DepthImage::new(k.width, k.height, vec![z; n]))
    }

    fn view((t_cw, depth): &(Se3, DepthImage)) -> DepthView<'_> {
        DepthView { t_cw: *t_cw, depth }
    }

    /// A camera sliding along a wall 2 m away (the view spans 2.56 m): between keyframes at
    /// x = 0 and x = 3 m, a frame at 1.5 m sees [0.22, 2.78] of which [1.28, 1.72] neither
    /// does: 0.44 / 2.56 = 17.2 %.
    #[test]
    fn a_frame_between_distant_keyframes_is_partly_unseen() {
        let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
        let (a, b, f) = (wall(&k, 0.0, 2.0), wall(&k, 3.0, 2.0), wall(&k, 1.5, 2.0));
        let unseen = unseen_fraction(&k, view(&f), &[view(&a), view(&b)], 0.05, 1);
        assert!((unseen - 0.172).abs() < 0.02, "unseen {unseen}");
        // Seen by itself; nothing seen with no keyframes.
        assert_eq!(unseen_fraction(&k, view(&f), &[view(&f)], 0.05, 1), 0.0);
        assert_eq!(unseen_fraction(&k, view(&f), &[], 0.05, 1), 1.0);
        // Within the tolerance of a keyframe whose depth is 3 % off, unseen beyond 5 %.
        let near = wall(&k, 1.5, 2.06);
        assert_eq!(unseen_fraction(&k, view(&f), &[view(&near)], 0.05, 1), 0.0);
        let far = wall(&k, 1.5, 2.2);
        assert_eq!(unseen_fraction(&k, view(&f), &[view(&far)], 0.05, 1), 1.0);
        // Subsampled, the same within a pixel column's worth.
        let coarse = unseen_fraction(&k, view(&f), &[view(&a), view(&b)], 0.05, 3);
        assert!((coarse - unseen).abs() < 0.03, "stride 3: {coarse}");
    }

    /// Between keyframes at 0 and 3 m (the gap [1.28, 1.72] seen by neither): frames at 0.1,
    /// 0.3 and 1.5 m leave 3.9 %, 11.7 % and 17.2 % unseen; the last is taken, and once it is a
    /// keyframe nothing else is over 5 %.
    #[test]
    fn the_least_seen_kept_frame_is_taken_only_over_the_threshold() {
        let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
        let (a, b) = (wall(&k, 0.0, 2.0), wall(&k, 3.0, 2.0));
        let xs = [0.1, 0.3, 1.5];
        let mut kept = KeptFrames::default();
        for (i, &x) in xs.iter().enumerate() {
            let (_, depth) = wall(&k, x, 2.0);
            let rgb = RgbImage::new(k.width, k.height);
            kept.push(
                KeptFrame {
                    index: i,
                    rgb,
                    depth,
                },
                64,
            );
        }
        let pose = |i: usize| wall(&k, xs[i], 2.0).0;
        let c = BackfillKeyframes::default();
        let (taken, unseen) = kept
            .take_least_seen(&k, &[view(&a), view(&b)], pose, &c)
            .expect("the frame at 1.5 m is 17 % unseen");
        assert_eq!(taken.index, 2);
        assert!((unseen - 0.172).abs() < 0.02, "unseen {unseen}");
        let m = wall(&k, 1.5, 2.0);
        assert!(kept
            .take_least_seen(&k, &[view(&a), view(&b), view(&m)], pose, &c)
            .is_none());
        assert_eq!(kept.indices(), vec![0, 1]);
        // Without the middle keyframe, the frame at 0.3 m is next.
        let (taken, _) = kept
            .take_least_seen(&k, &[view(&a), view(&b)], pose, &c)
            .expect("11.7 % unseen");
        assert_eq!(taken.index, 1);
        assert!(kept
            .take_least_seen(&k, &[view(&a), view(&b)], pose, &c)
            .is_none());
    }

    #[test]
    fn kept_frames_thin_to_capacity_and_span_the_gap() {
        let mut kept = KeptFrames::default();
        for index in 0..9 {
            let frame = KeptFrame {
                index,
                rgb: RgbImage::new(1, 1),
                depth: DepthImage::new(1, 1, vec![1.0]),
            };
            kept.push(frame, 4);
            // The newest frame is always kept (the run loop relies on it).
            assert!(kept.contains(index));
        }
        let indices = kept.indices();
        assert!(indices.len() <= 4, "{indices:?}");
        assert_eq!(
            (indices[0], *indices.last().unwrap()),
            (0, 8),
            "{indices:?}"
        );
        assert!((0..9).all(|i| kept.contains(i) == indices.contains(&i)));
    }
}
