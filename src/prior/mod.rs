//! Geometric priors for a window of keyframes (paper §III-B): per frame a pose relative to the
//! window's first frame, intrinsics, depth and a confidence map. The learned VGGT backend and the
//! depth-sensor backend implement the same trait, so the pipeline does not care which runs.

pub mod megaloc;
pub mod reference;
pub mod runtime;
#[cfg(test)]
pub(crate) mod test_models;
pub mod vggt;

use ::image::RgbImage;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::DepthImage;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PriorError {
    #[error("frame {index} has no depth, which the depth-sensor prior needs (RGB-D input)")]
    MissingDepth { index: usize },
    #[error("frame {index} has no intrinsics, which the depth-sensor prior needs")]
    MissingIntrinsics { index: usize },
    #[error("frame {index}: depth is {depth_w}x{depth_h} but the image is {w}x{h}")]
    SizeMismatch {
        index: usize,
        depth_w: u32,
        depth_h: u32,
        w: u32,
        h: u32,
    },
    #[error("the window is empty")]
    EmptyWindow,
    /// The model (or its runtime) failed or gave something unusable; the text says what.
    #[error("{0}")]
    Model(String),
}

impl PriorError {
    /// Whether the input or the model is at fault (what the service does with it).
    pub fn cause(&self) -> crate::slam::pipeline::Cause {
        use crate::slam::pipeline::Cause;
        match self {
            Self::MissingDepth { .. }
            | Self::MissingIntrinsics { .. }
            | Self::SizeMismatch { .. }
            | Self::EmptyWindow => Cause::Input,
            Self::Model(_) => Cause::Model,
        }
    }
}

/// One keyframe handed to a prior.
#[derive(Clone, Copy)]
pub struct PriorInput<'a> {
    /// The frame's index in its session (0-based), which evaluation priors use to look up
    /// the dataset's reference; learned priors ignore it.
    pub frame: usize,
    pub timestamp: f64,
    pub rgb: &'a RgbImage,
    /// The frame as it arrived, when `rgb` is a reduced copy: a learned prior predicts from it
    /// (upstream feeds VGGT the original images) and answers at `rgb`'s size all the same.
    pub full_rgb: Option<&'a RgbImage>,
    pub depth: Option<&'a DepthImage>,
    pub intrinsics: Option<PinholeIntrinsics>,
    /// The pipeline's current estimate of `T_cw` (tracking), used by priors that do not predict
    /// poses themselves.
    pub pose_guess: Option<Se3>,
}

/// What a prior predicts for one frame of the window.
#[derive(Clone, Debug)]
pub struct FramePrior {
    /// `T_cw` of this frame relative to the window's first frame (whose entry is identity):
    /// maps points from the first frame's camera into this frame's camera; its translation in
    /// the same units as `depth`.
    pub t_cw: Se3,
    pub intrinsics: PinholeIntrinsics,
    /// Depth in the prior's units (0 where unknown) at the frame's resolution: metres for the
    /// depth sensor and the reference prior, VGGT's scene-normalised units for VGGT (the
    /// window's scale; the first window fixes the map's).
    pub depth: DepthImage,
    /// Per-pixel confidence (higher is better; 0 = no information), same size as `depth`.
    pub confidence: Vec<f32>,
}

impl FramePrior {
    /// The same prediction at `width × height`: intrinsics scaled, depth by
    /// [`DepthImage::resize_area`] (one surface averaged, edges kept), confidence averaged over
    /// each target pixel's footprint (the same footprints).
    pub fn resized(&self, width: u32, height: u32) -> FramePrior {
        let (w0, h0) = (self.depth.width, self.depth.height);
        if (width, height) == (w0, h0) {
            return self.clone();
        }
        let (sx, sy) = (w0 as f64 / width as f64, h0 as f64 / height as f64);
        let mut confidence = Vec::with_capacity((width * height) as usize);
        for y in 0..height {
            let (y0, y1) = (
                (y as f64 * sy).floor() as u32,
                ((y + 1) as f64 * sy).ceil() as u32,
            );
            for x in 0..width {
                let (x0, x1) = (
                    (x as f64 * sx).floor() as u32,
                    ((x + 1) as f64 * sx).ceil() as u32,
                );
                let (mut sum, mut n) = (0.0f64, 0usize);
                for yy in y0..y1.min(h0).max(y0 + 1) {
                    for xx in x0..x1.min(w0).max(x0 + 1) {
                        let c = self.confidence[(yy.min(h0 - 1) * w0 + xx.min(w0 - 1)) as usize];
                        if !c.is_nan() {
                            // VGGT's 1 + exp(x) can be f32::MAX or more.
                            sum += c.min(f32::MAX) as f64;
                            n += 1;
                        }
                    }
                }
                confidence.push(if n == 0 {
                    0.0
                } else {
                    ((sum / n as f64) as f32).min(f32::MAX)
                });
            }
        }
        FramePrior {
            t_cw: self.t_cw,
            intrinsics: self.intrinsics.scaled_to(width, height),
            depth: self.depth.resize_area(width, height),
            confidence,
        }
    }

    /// The point map in this frame's camera coordinates at pixel (x, y), if its depth is known.
    pub fn point(&self, x: u32, y: u32) -> Option<glam::DVec3> {
        let z = self.depth.get(x, y);
        (z.is_finite() && z > 0.0).then(|| {
            self.intrinsics
                .unproject(glam::DVec2::new(x as f64 + 0.5, y as f64 + 0.5), z as f64)
        })
    }
}

pub trait GeometryPrior: Send {
    fn name(&self) -> &str;
    /// Whether it predicts from the frames as they arrived ([`PriorInput::full_rgb`]) rather
    /// than at the working resolution: true for learned models, so the pipeline keeps the
    /// originals of keyframes it may show it again (loop verification).
    fn wants_full_resolution(&self) -> bool {
        false
    }
    /// Predicts all frames of a window; the first entry is the window's reference frame.
    fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError>;
}

/// The depth-sensor prior: depth and intrinsics arrive with the frames (RGB-D clients, TUM,
/// Replica, ICL-NUIM), confidence is 1 where depth is valid, and the relative poses come from the
/// pipeline's tracking estimates (identity where there is none yet).
#[derive(Default)]
pub struct DepthSensorPrior;

impl GeometryPrior for DepthSensorPrior {
    fn name(&self) -> &str {
        "depth-sensor"
    }

    fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError> {
        let first = window.first().ok_or(PriorError::EmptyWindow)?;
        let t_first = first.pose_guess.unwrap_or(Se3::IDENTITY);
        window
            .iter()
            .enumerate()
            .map(|(index, f)| {
                let depth = f.depth.ok_or(PriorError::MissingDepth { index })?;
                let k = f
                    .intrinsics
                    .ok_or(PriorError::MissingIntrinsics { index })?;
                let (w, h) = f.rgb.dimensions();
                if (depth.width, depth.height) != (w, h) {
                    return Err(PriorError::SizeMismatch {
                        index,
                        depth_w: depth.width,
                        depth_h: depth.height,
                        w,
                        h,
                    });
                }
                let confidence = depth
                    .data
                    .iter()
                    .map(|z| if z.is_finite() && *z > 0.0 { 1.0 } else { 0.0 })
                    .collect();
                // T_cw(i) relative to the first: T_i,first = T_cw(i) · T_cw(first)⁻¹.
                let t_cw = f.pose_guess.unwrap_or(Se3::IDENTITY) * t_first.inverse();
                Ok(FramePrior {
                    t_cw,
                    intrinsics: k.scaled_to(w, h),
                    depth: depth.clone(),
                    confidence,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Halving: intrinsics scale, one surface averages, an edge keeps the nearer depth, and
    /// confidence averages over the same 2×2 footprints.
    #[test]
    fn a_prediction_resizes_with_its_depth_and_confidence_aligned() {
        let k = PinholeIntrinsics::new(40.0, 40.0, 2.0, 1.0, 4, 2);
        let depth = DepthImage::new(4, 2, vec![2.0, 2.02, 1.0, 5.0, 2.0, 2.02, 1.0, 5.0]);
        let p = FramePrior {
            t_cw: Se3::IDENTITY,
            intrinsics: k,
            depth,
            confidence: vec![1.0, 3.0, 0.0, f32::MAX, 1.0, 3.0, 2.0, f32::MAX],
        };
        let r = p.resized(2, 1);
        assert_eq!((r.depth.width, r.depth.height), (2, 1));
        assert_eq!(r.intrinsics, k.scaled_to(2, 1));
        assert!((r.depth.data[0] - 2.01).abs() < 1e-6, "{:?}", r.depth.data);
        assert_eq!(r.depth.data[1], 1.0);
        assert_eq!(r.confidence[0], 2.0);
        assert!(r.confidence[1].is_finite() && r.confidence[1] > 1e37);
        assert_eq!(p.resized(4, 2).depth.data, p.depth.data);
    }

    #[test]
    fn depth_sensor_prior_checks_inputs_and_relates_poses() {
        let rgb = RgbImage::new(4, 3);
        let mut d = vec![2.0f32; 12];
        d[5] = 0.0;
        let depth = DepthImage::new(4, 3, d);
        let k = PinholeIntrinsics::new(4.0, 4.0, 2.0, 1.5, 4, 3);
        let a = Se3::exp([0.1, 0.0, 0.0, 0.0, 0.1, 0.0]);
        let b = Se3::exp([0.3, -0.2, 0.1, 0.05, 0.0, 0.1]);
        let input = |pose| PriorInput {
            frame: 0,
            timestamp: 0.0,
            rgb: &rgb,
            depth: Some(&depth),
            full_rgb: None,
            intrinsics: Some(k),
            pose_guess: Some(pose),
        };
        let out = DepthSensorPrior.predict(&[input(a), input(b)]).unwrap();
        assert!(out[0].t_cw.translation.length() < 1e-12 && out[0].t_cw.angle() < 1e-12);
        // Relative pose maps the first camera's points into the second's.
        let p_w = glam::DVec3::new(0.2, 0.1, 3.0);
        let p_second = out[1].t_cw.transform_point(a.transform_point(p_w));
        assert!((p_second - b.transform_point(p_w)).length() < 1e-12);
        assert_eq!(out[0].confidence[5], 0.0);
        assert_eq!(out[0].confidence[4], 1.0);
        assert!(out[0].point(1, 1).is_none() && out[0].point(0, 0).is_some());

        let no_depth = PriorInput {
            depth: None,
            ..input(a)
        };
        assert_eq!(
            DepthSensorPrior.predict(&[input(a), no_depth]).unwrap_err(),
            PriorError::MissingDepth { index: 1 }
        );
        let small = DepthImage::new(2, 2, vec![1.0; 4]);
        let wrong = PriorInput {
            depth: Some(&small),
            ..input(a)
        };
        assert!(matches!(
            DepthSensorPrior.predict(&[wrong]),
            Err(PriorError::SizeMismatch { .. })
        ));
        assert_eq!(
            DepthSensorPrior.predict(&[]).unwrap_err(),
            PriorError::EmptyWindow
        );
    }
}
