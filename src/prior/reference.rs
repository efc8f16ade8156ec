//! The reference prior, for evaluation only (never a default; named in every output): window
//! priors made from a dataset's reference depth and poses, degraded the way a feed-forward
//! model's predictions are, and expressed as VGGT expresses them (relative to the window's
//! first frame, in an unknown per-window scale). It lets the monocular path be measured on real
//! images where no VGGT weights exist, through exactly the code that runs after a learned
//! prior.
//!
//! Per window (all seeded by `seed` and the window's first frame, so a run is reproducible
//! and a window's draws do not depend on earlier ones):
//! - its units: by default VGGT's ([`ReferenceUnits::Vggt`]): the window's points divided by
//!   their mean distance to its first camera, as VGGT is trained to predict them (a room seen
//!   from 2 m comes out at ~1); `units=metric` keeps the reference's metres;
//! - one scale factor s ∈ [1 − scale, 1 + scale] applied to depths and translations;
//! - per frame after the first, pose noise: a translation with RMS norm `trans` (a fraction of
//!   the window's mean point distance; metres with `units=metric`; before scaling) and a
//!   rotation with RMS angle `rot_deg`;
//! - per frame, depth × (1 + smooth low-frequency field of RMS `depth`) × (1 + per-pixel noise
//!   of RMS `depth`/2), plus a few holes (depth 0);
//! - confidence 1 + 9·exp(−|relative depth error| / depth) (≥ 1 like VGGT's): low where the
//!   prior lied most, 0 in holes.

use std::str::FromStr;
use std::sync::Arc;

use glam::DVec3;

use crate::dataset::Dataset;
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::DepthImage;
use crate::rng::SeededRng;

use super::{FramePrior, GeometryPrior, PriorError, PriorInput};

/// The units the reference prior expresses a window in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceUnits {
    /// VGGT's: the window's points over their mean distance to its first camera.
    Vggt,
    /// The reference's metres.
    Metric,
}

/// How far the reference prior departs from the reference (`--prior reference:…`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceParams {
    pub units: ReferenceUnits,
    /// Each window's scale factor is drawn from [1 − scale, 1 + scale].
    pub scale: f64,
    /// RMS norm of the per-frame translation noise: a fraction of the window's mean point
    /// distance (metres with [`ReferenceUnits::Metric`]).
    pub trans: f64,
    /// RMS angle of the per-frame rotation noise, degrees.
    pub rot_deg: f64,
    /// RMS of the relative low-frequency depth distortion (the per-pixel noise is half of it).
    pub depth: f64,
    pub seed: u64,
}

impl Default for ReferenceParams {
    /// The defaults: large enough that refinement has something to fix, and in the
    /// range that feed-forward models reach on indoor scenes (a few cm, ~1°, ~5 % depth).
    /// `trans` 1 % of the mean point distance is the 2 cm these defaults were in metres on ICL
    /// living room, whose first windows' points lie ~2 m from the camera.
    fn default() -> Self {
        Self {
            units: ReferenceUnits::Vggt,
            scale: 0.3,
            trans: 0.01,
            rot_deg: 1.0,
            depth: 0.05,
            seed: 0,
        }
    }
}

impl FromStr for ReferenceParams {
    type Err = String;

    /// `key=value` pairs separated by commas
    /// (`units=vggt,scale=0.3,trans=0.01,rot_deg=1,depth=0.05,seed=0`); missing keys keep their
    /// defaults; an empty string is all defaults.
    fn from_str(s: &str) -> Result<Self, String> {
        let mut p = Self::default();
        for kv in s.split(',').map(str::trim).filter(|kv| !kv.is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| format!("'{kv}' is not key=value"))?;
            let num = || {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite() && *x >= 0.0)
                    .ok_or_else(|| format!("{k}={v}: expected a finite number ≥ 0"))
            };
            match k {
                "scale" => {
                    p.scale = num()?;
                    if p.scale >= 1.0 {
                        return Err(format!(
                            "scale={v}: must be below 1 (factors stay positive)"
                        ));
                    }
                }
                "trans" => p.trans = num()?,
                "rot_deg" => p.rot_deg = num()?,
                "depth" => {
                    p.depth = num()?;
                    if p.depth >= 0.5 {
                        return Err(format!("depth={v}: must be below 0.5"));
                    }
                }
                "seed" => p.seed = v.parse().map_err(|e| format!("seed={v}: {e}"))?,
                "units" => {
                    p.units = match v {
                        "vggt" => ReferenceUnits::Vggt,
                        "metric" => ReferenceUnits::Metric,
                        _ => return Err(format!("units={v}: expected vggt or metric")),
                    }
                }
                _ => {
                    return Err(format!(
                        "unknown key '{k}' (expected units, scale, trans, rot_deg, depth, seed)"
                    ))
                }
            }
        }
        Ok(p)
    }
}

/// Where the reference prior reads the truth it degrades.
pub trait ReferenceSource: Send {
    /// The reference depth (metres, at any resolution) and `T_cw` of session frame `frame`.
    fn reference(&self, frame: usize) -> Result<(DepthImage, Se3), String>;
    /// The reference camera (at any resolution).
    fn intrinsics(&self) -> PinholeIntrinsics;
}

/// A dataset with depth, poses and intrinsics as the reference.
pub struct DatasetReference {
    ds: Arc<dyn Dataset + Send + Sync>,
    k: PinholeIntrinsics,
}

impl DatasetReference {
    pub fn new(ds: Arc<dyn Dataset + Send + Sync>) -> Result<Self, String> {
        if !ds.has_depth() || !ds.has_poses() {
            return Err(format!(
                "the reference prior needs a dataset with depth and reference poses; {} has {}",
                ds.root().display(),
                match (ds.has_depth(), ds.has_poses()) {
                    (false, false) => "neither",
                    (false, true) => "no depth",
                    _ => "no poses",
                }
            ));
        }
        let k = ds
            .intrinsics()
            .ok_or("the reference prior needs the dataset's intrinsics")?;
        Ok(Self { ds, k })
    }
}

impl ReferenceSource for DatasetReference {
    fn reference(&self, frame: usize) -> Result<(DepthImage, Se3), String> {
        let f = self.ds.frame(frame).map_err(|e| e.to_string())?;
        let depth = f
            .depth
            .ok_or(format!("frame {frame} has no reference depth"))?;
        let pose = f
            .reference_pose_cw
            .ok_or(format!("frame {frame} has no reference pose"))?;
        Ok((depth, pose))
    }

    fn intrinsics(&self) -> PinholeIntrinsics {
        self.k
    }
}

pub struct ReferencePrior {
    params: ReferenceParams,
    source: Box<dyn ReferenceSource>,
}

impl ReferencePrior {
    pub fn new(source: Box<dyn ReferenceSource>, params: ReferenceParams) -> Self {
        Self { params, source }
    }

    pub fn params(&self) -> &ReferenceParams {
        &self.params
    }
}

/// A smooth field over the image with RMS ≈ `amp`: a sum of four random plane waves of one to
/// two periods across the image.
struct LowFrequency {
    waves: Vec<(f64, f64, f64, f64)>, // (kx, ky, phase, amplitude)
}

impl LowFrequency {
    fn new(rng: &mut SeededRng, amp: f64) -> Self {
        let n = 4;
        // Each wave has RMS a/√2; n of them, independent: RMS a·√(n/2) = amp.
        let a = amp / (n as f64 / 2.0).sqrt();
        let waves = (0..n)
            .map(|_| {
                let angle = rng.range(0.0, std::f64::consts::TAU);
                let cycles = rng.range(0.5, 2.0);
                let k = std::f64::consts::TAU * cycles;
                (
                    k * angle.cos(),
                    k * angle.sin(),
                    rng.range(0.0, std::f64::consts::TAU),
                    a,
                )
            })
            .collect();
        Self { waves }
    }

    /// At normalised image coordinates (u, v) ∈ [0, 1]².
    fn at(&self, u: f64, v: f64) -> f64 {
        self.waves
            .iter()
            .map(|(kx, ky, ph, a)| a * (kx * u + ky * v + ph).sin())
            .sum()
    }
}

/// The mean distance to the first camera of the window's points (every 4th pixel of every
/// frame, in the first camera's coordinates); 1 when there are none.
fn mean_distance(references: &[(DepthImage, Se3)], k: &PinholeIntrinsics, t_first: Se3) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (depth, t_cw) in references {
        let first_from_cam = (*t_cw * t_first.inverse()).inverse();
        for y in (0..depth.height).step_by(4) {
            for x in (0..depth.width).step_by(4) {
                let z = depth.get(x, y);
                if z.is_finite() && z > 0.0 {
                    let p = k.unproject(glam::DVec2::new(x as f64 + 0.5, y as f64 + 0.5), z as f64);
                    sum += first_from_cam.transform_point(p).length();
                    n += 1;
                }
            }
        }
    }
    if n == 0 || !(sum > 0.0) {
        1.0
    } else {
        sum / n as f64
    }
}

/// A random unit vector.
fn direction(rng: &mut SeededRng) -> DVec3 {
    loop {
        let v = DVec3::new(rng.normal(), rng.normal(), rng.normal());
        if v.length() > 1e-6 {
            return v.normalize();
        }
    }
}

impl GeometryPrior for ReferencePrior {
    fn name(&self) -> &str {
        "reference"
    }

    fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError> {
        let first = window.first().ok_or(PriorError::EmptyWindow)?;
        let p = self.params.clone();
        let mut rng = SeededRng::for_stream(p.seed, first.frame as u64 + 1);
        let s = rng.range(1.0 - p.scale, 1.0 + p.scale);
        let references = window
            .iter()
            .map(|f| {
                let (w, h) = f.rgb.dimensions();
                let (depth, t_cw) = self.source.reference(f.frame).map_err(PriorError::Model)?;
                Ok((depth.resize_area(w, h), t_cw))
            })
            .collect::<Result<Vec<_>, PriorError>>()?;
        let t_first = references[0].1;
        let (w0, h0) = first.rgb.dimensions();
        let k0 = self.source.intrinsics().scaled_to(w0, h0);
        // The scene's size: the mean distance of the window's points to its first camera.
        let scene = mean_distance(&references, &k0, t_first);
        let unit = match p.units {
            ReferenceUnits::Vggt => 1.0 / scene,
            ReferenceUnits::Metric => 1.0,
        };
        let trans = match p.units {
            ReferenceUnits::Vggt => p.trans * scene,
            ReferenceUnits::Metric => p.trans,
        };
        let s = s * unit;
        references
            .into_iter()
            .zip(window)
            .enumerate()
            .map(|(i, ((depth, t_cw), f))| {
                let (w, h) = f.rgb.dimensions();
                let k = self.source.intrinsics().scaled_to(w, h);
                // Relative pose as VGGT predicts it, then noise, then the window's scale.
                let mut rel = t_cw * t_first.inverse();
                if i > 0 {
                    let dt = direction(&mut rng) * trans * rng.normal().abs();
                    let axis = direction(&mut rng);
                    let angle = p.rot_deg.to_radians() * rng.normal().abs();
                    let th = axis * angle;
                    rel = Se3::exp([dt.x, dt.y, dt.z, th.x, th.y, th.z]) * rel;
                }
                rel.translation *= s;
                let field = LowFrequency::new(&mut rng, p.depth);
                let holes: Vec<(f64, f64, f64)> = (0..3)
                    .map(|_| {
                        (
                            rng.range(0.0, w as f64),
                            rng.range(0.0, h as f64),
                            rng.range(0.02, 0.06) * w as f64,
                        )
                    })
                    .collect();
                let mut d = Vec::with_capacity(depth.data.len());
                let mut confidence = Vec::with_capacity(depth.data.len());
                for y in 0..h {
                    for x in 0..w {
                        let z = depth.get(x, y);
                        let (xc, yc) = (x as f64 + 0.5, y as f64 + 0.5);
                        let in_hole = holes
                            .iter()
                            .any(|(hx, hy, r)| (xc - hx).powi(2) + (yc - hy).powi(2) < r * r);
                        if !(z.is_finite() && z > 0.0) || in_hole {
                            d.push(0.0);
                            confidence.push(0.0);
                            continue;
                        }
                        let smooth = field.at(xc / w as f64, yc / h as f64);
                        let pixel = 0.5 * p.depth * rng.normal();
                        let factor = (1.0 + smooth) * (1.0 + pixel);
                        d.push((z as f64 * factor * s) as f32);
                        let err = (factor - 1.0).abs();
                        let c = if p.depth > 0.0 {
                            1.0 + 9.0 * (-err / p.depth).exp()
                        } else {
                            10.0
                        };
                        confidence.push(c as f32);
                    }
                }
                Ok(FramePrior {
                    t_cw: rel,
                    intrinsics: k,
                    depth: DepthImage::new(w, h, d),
                    confidence,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ::image::RgbImage;

    /// A plane at 2 m in front of every camera, cameras on a line along x.
    struct Plane;

    impl ReferenceSource for Plane {
        fn reference(&self, frame: usize) -> Result<(DepthImage, Se3), String> {
            let t = Se3::new(
                glam::DQuat::IDENTITY,
                DVec3::new(-0.1 * frame as f64, 0.0, 0.0),
            );
            Ok((DepthImage::new(32, 24, vec![2.0; 32 * 24]), t))
        }

        fn intrinsics(&self) -> PinholeIntrinsics {
            PinholeIntrinsics::new(30.0, 30.0, 16.0, 12.0, 32, 24)
        }
    }

    fn inputs<'a>(rgb: &'a RgbImage, frames: &[usize]) -> Vec<PriorInput<'a>> {
        frames
            .iter()
            .map(|&frame| PriorInput {
                frame,
                timestamp: frame as f64,
                rgb,
                depth: None,
                full_rgb: None,
                intrinsics: None,
                pose_guess: None,
            })
            .collect()
    }

    #[test]
    fn parses_its_parameters() {
        assert_eq!(
            "".parse::<ReferenceParams>().unwrap(),
            ReferenceParams::default()
        );
        let p: ReferenceParams = "scale=0.1, seed=4,depth=0".parse().unwrap();
        assert_eq!((p.scale, p.seed, p.depth, p.trans), (0.1, 4, 0.0, 0.01));
        assert_eq!(p.units, ReferenceUnits::Vggt);
        let m: ReferenceParams = "units=metric,trans=0.02".parse().unwrap();
        assert_eq!((m.units, m.trans), (ReferenceUnits::Metric, 0.02));
        for bad in [
            "units=feet",
            "scale",
            "scale=1.5",
            "trans=-1",
            "foo=1",
            "seed=x",
            "depth=nan",
        ] {
            assert!(bad.parse::<ReferenceParams>().is_err(), "{bad}");
        }
    }

    /// Without noise the prior is the reference in the window's frame at one unknown scale;
    /// with noise it is seeded, reproducible, departs by about what was asked, and the
    /// confidence is lowest where the depth is most wrong.
    #[test]
    fn expresses_the_reference_relative_to_the_window_at_one_scale() {
        let rgb = RgbImage::new(16, 12);
        let exact = ReferenceParams {
            units: ReferenceUnits::Metric,
            trans: 0.0,
            rot_deg: 0.0,
            depth: 0.0,
            ..Default::default()
        };
        let mut prior = ReferencePrior::new(Box::new(Plane), exact);
        let out = prior.predict(&inputs(&rgb, &[3, 4, 6])).unwrap();
        assert_eq!(out.len(), 3);
        assert!(out[0].t_cw.translation.length() < 1e-12 && out[0].t_cw.angle() < 1e-12);
        // Frame 6 is 0.3 m to the right of frame 3: T_rel translation (−0.3·s, 0, 0).
        let s = -out[2].t_cw.translation.x / 0.3;
        assert!((0.7..=1.3).contains(&s), "{s}");
        assert!((out[1].t_cw.translation.x + 0.1 * s).abs() < 1e-12);
        // Depth at the input's resolution and the same scale; holes have zero confidence.
        assert_eq!((out[0].depth.width, out[0].depth.height), (16, 12));
        for (z, c) in out[0].depth.data.iter().zip(&out[0].confidence) {
            assert!(*z == 0.0 && *c == 0.0 || ((*z as f64 - 2.0 * s).abs() < 1e-5 && *c > 1.0));
        }
        assert!(out[0].depth.data.iter().filter(|z| **z > 0.0).count() > 100);
        assert_eq!(out[0].intrinsics.fx, 15.0);

        // In VGGT's units the same window is divided by the mean distance of its points to the
        // first camera (every 4th pixel of each frame): here the plane at 2 m seen from
        // cameras 0.1 m apart, recomputed from the geometry.
        let vggt = ReferenceParams {
            units: ReferenceUnits::Vggt,
            ..prior.params().clone()
        };
        let v = ReferencePrior::new(Box::new(Plane), vggt)
            .predict(&inputs(&rgb, &[3, 4, 6]))
            .unwrap();
        let (mut sum, mut n) = (0.0, 0);
        for frame in [3.0, 4.0, 6.0] {
            for y in (0..12).step_by(4) {
                for x in (0..16).step_by(4) {
                    let (u, w) = ((x as f64 + 0.5 - 8.0) / 15.0, (y as f64 + 0.5 - 6.0) / 15.0);
                    let p = DVec3::new(2.0 * u + 0.1 * (frame - 3.0), 2.0 * w, 2.0);
                    sum += p.length();
                    n += 1;
                }
            }
        }
        let mean = sum / n as f64;
        let z = v[0].depth.data.iter().copied().fold(0.0f32, f32::max) as f64;
        assert!(
            (z - 2.0 * s / mean).abs() < 1e-5,
            "depth {z}, want {}",
            2.0 * s / mean
        );
        // The shape is the metric one's: translation over depth unchanged.
        let ratio = |o: &[FramePrior]| {
            let z = o[0].depth.data.iter().copied().fold(0.0f32, f32::max);
            o[2].t_cw.translation.x / z as f64
        };
        assert!((ratio(&v) - ratio(&out)).abs() < 1e-6);

        let noisy = ReferenceParams {
            seed: 9,
            units: ReferenceUnits::Metric,
            trans: 0.02,
            ..Default::default()
        };
        let a = ReferencePrior::new(Box::new(Plane), noisy.clone())
            .predict(&inputs(&rgb, &[0, 1, 2]))
            .unwrap();
        let b = ReferencePrior::new(Box::new(Plane), noisy)
            .predict(&inputs(&rgb, &[0, 1, 2]))
            .unwrap();
        assert_eq!(a[2].depth.data, b[2].depth.data);
        assert_eq!(a[2].t_cw, b[2].t_cw);
        let other = ReferencePrior::new(
            Box::new(Plane),
            ReferenceParams {
                seed: 10,
                ..Default::default()
            },
        )
        .predict(&inputs(&rgb, &[0, 1, 2]))
        .unwrap();
        assert_ne!(a[2].depth.data, other[2].depth.data);
        // Relative depth error around the asked 5 %, and confidence ranks it.
        let valid: Vec<(f64, f64)> = a[1]
            .depth
            .data
            .iter()
            .zip(&a[1].confidence)
            .filter(|(z, _)| **z > 0.0)
            .map(|(z, c)| (*z as f64, *c as f64))
            .collect();
        let median = {
            let mut z: Vec<f64> = valid.iter().map(|v| v.0).collect();
            z.sort_by(f64::total_cmp);
            z[z.len() / 2]
        };
        let rel: Vec<(f64, f64)> = valid
            .iter()
            .map(|(z, c)| (((z / median) - 1.0).abs(), *c))
            .collect();
        let rms = (rel.iter().map(|r| r.0 * r.0).sum::<f64>() / rel.len() as f64).sqrt();
        assert!((0.01..0.15).contains(&rms), "{rms}");
        let (best, worst) = rel
            .iter()
            .fold((0.0f64, f64::MAX), |(hi, lo), r| (hi.max(r.1), lo.min(r.1)));
        assert!(best > worst);
    }
}
