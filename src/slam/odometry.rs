//! Dense RGB-D frame alignment by Gauss–Newton (the "hybrid" photometric + depth objective of
//! Steinbrücker et al. / Kerl et al., as Open3D's RGB-D odometry uses it), coarse to fine.
//!
//! The pipeline aligns each new frame against a reference RGB-D image: by default the last
//! keyframe's sensor RGB-D at its optimised pose (frame-to-keyframe; the map's render, when
//! `TrackingReference::Model` is configured; on the monocular path the nearer keyframe's
//! intensity and confident prior depth, intensity residuals only). Every valid reference pixel is back-projected with its depth, moved by the estimate
//! `T_cur_ref`, projected into the current frame, and contributes two residuals:
//! `I_cur(π(X)) − I_ref(p)` (intensity in [0, 1]) and `D_cur(π(X)) − z(X)` (metres). The step is
//! a left perturbation `T ← Exp(δ)·T`, `δ = [ρ; θ]` as [`Se3::exp`].

// The 6×6 normal equations and Cholesky read clearest with explicit indices.
#![allow(clippy::needless_range_loop)]

use glam::DVec3;

use crate::geometry::{PinholeIntrinsics, Se3};

pub use crate::config::OdometryParams;

/// One RGB-D image: intensity in [0, 1] and depth in metres (0 or non-finite = no depth).
#[derive(Clone, Debug)]
pub struct RgbdImage {
    pub width: u32,
    pub height: u32,
    pub intensity: Vec<f32>,
    pub depth: Vec<f32>,
}

impl RgbdImage {
    pub fn new(width: u32, height: u32, intensity: Vec<f32>, depth: Vec<f32>) -> Self {
        let n = width as usize * height as usize;
        assert!(
            intensity.len() == n && depth.len() == n,
            "rgbd buffer sizes"
        );
        Self {
            width,
            height,
            intensity,
            depth,
        }
    }

    /// 2×2 box down-sampling; depth averages the valid samples of a block and drops blocks
    /// whose valid depths disagree (an edge), so no depth is invented between surfaces.
    /// Pixel centres stay consistent with [`PinholeIntrinsics::scaled_to`] by one half.
    fn half(&self, max_depth_diff: f32) -> RgbdImage {
        let (w, h) = (self.width as usize, self.height as usize);
        let (nw, nh) = (w / 2, h / 2);
        let mut intensity = Vec::with_capacity(nw * nh);
        let mut depth = Vec::with_capacity(nw * nh);
        for y in 0..nh {
            for x in 0..nw {
                let idx = [
                    2 * y * w + 2 * x,
                    2 * y * w + 2 * x + 1,
                    (2 * y + 1) * w + 2 * x,
                    (2 * y + 1) * w + 2 * x + 1,
                ];
                intensity.push(idx.iter().map(|&i| self.intensity[i]).sum::<f32>() / 4.0);
                let valid: Vec<f32> = idx
                    .iter()
                    .map(|&i| self.depth[i])
                    .filter(|d| d.is_finite() && *d > 0.0)
                    .collect();
                let d = if valid.is_empty() {
                    0.0
                } else {
                    let lo = valid.iter().cloned().fold(f32::INFINITY, f32::min);
                    let hi = valid.iter().cloned().fold(0.0, f32::max);
                    if hi - lo > max_depth_diff {
                        0.0
                    } else {
                        valid.iter().sum::<f32>() / valid.len() as f32
                    }
                };
                depth.push(d);
            }
        }
        RgbdImage::new(nw as u32, nh as u32, intensity, depth)
    }

    fn valid_depth(&self, i: usize, p: &OdometryParams) -> Option<f64> {
        let d = self.depth[i] as f64;
        (d.is_finite() && d > p.min_depth.max(1e-6) && d < p.max_depth).then_some(d)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct OdometryResult {
    /// The estimate `T_cur_ref`.
    pub t_cur_ref: Se3,
    /// Inlier correspondences at the finest level, and their fraction of its pixels.
    pub inliers: usize,
    pub inlier_fraction: f64,
    /// RMS of the depth residuals (metres) of the inliers at the finest level.
    pub depth_rmse: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OdometryError {
    #[error("reference and current images differ in size")]
    SizeMismatch,
    #[error("too few correspondences ({inliers}, {fraction:.3} of the pixels)")]
    TooFewCorrespondences { inliers: usize, fraction: f64 },
    #[error("the alignment diverged (non-finite step)")]
    Diverged,
}

/// Central-difference gradients (zero at borders); depth gradients need both neighbours valid.
struct Gradients {
    ix: Vec<f32>,
    iy: Vec<f32>,
    dx: Vec<f32>,
    dy: Vec<f32>,
}

/// Relative depth change over two pixels beyond which neighbours are on different surfaces.
const EDGE: f32 = 0.1;

fn gradients(img: &RgbdImage) -> Gradients {
    let (w, h) = (img.width as usize, img.height as usize);
    let n = w * h;
    let mut g = Gradients {
        ix: vec![0.0; n],
        iy: vec![0.0; n],
        dx: vec![f32::NAN; n],
        dy: vec![f32::NAN; n],
    };
    let ok = |d: f32| d.is_finite() && d > 0.0;
    for y in 1..h.saturating_sub(1) {
        for x in 1..w.saturating_sub(1) {
            let i = y * w + x;
            g.ix[i] = 0.5 * (img.intensity[i + 1] - img.intensity[i - 1]);
            g.iy[i] = 0.5 * (img.intensity[i + w] - img.intensity[i - w]);
            let (l, r, u, d) = (
                img.depth[i - 1],
                img.depth[i + 1],
                img.depth[i - w],
                img.depth[i + w],
            );
            let c = img.depth[i];
            // Across a depth edge the difference is not a surface slope: no gradient there.
            let smooth = |a: f32, b: f32| ok(a) && ok(b) && ok(c) && (b - a).abs() < EDGE * c;
            if smooth(l, r) {
                g.dx[i] = 0.5 * (r - l);
            }
            if smooth(u, d) {
                g.dy[i] = 0.5 * (d - u);
            }
        }
    }
    g
}

/// Bilinear sample of `v` at continuous pixel position (`x`, `y` in index units); `None` when
/// any of the four samples is not finite (or not positive, for depth).
fn bilinear(v: &[f32], w: usize, h: usize, x: f64, y: f64, positive: bool) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let s = [
        v[y0 * w + x0],
        v[y0 * w + x1],
        v[y1 * w + x0],
        v[y1 * w + x1],
    ];
    if s.iter().any(|s| !s.is_finite() || (positive && *s <= 0.0)) {
        return None;
    }
    let top = (1.0 - ax) * s[0] as f64 + ax * s[1] as f64;
    let bot = (1.0 - ax) * s[2] as f64 + ax * s[3] as f64;
    Some((1.0 - ay) * top + ay * bot)
}

fn huber_weight(r: f64, delta: f64) -> f64 {
    let a = r.abs();
    if a <= delta {
        1.0
    } else {
        delta / a
    }
}

/// Solves the 6×6 symmetric positive system `H x = b` by Cholesky; `None` if not positive.
fn solve6(h: &[[f64; 6]; 6], b: &[f64; 6]) -> Option<[f64; 6]> {
    let mut l = [[0.0f64; 6]; 6];
    for i in 0..6 {
        for j in 0..=i {
            let mut s = h[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s <= 1e-12 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; 6];
    for i in 0..6 {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        let mut s = y[i];
        for k in i + 1..6 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

struct Level {
    reference: RgbdImage,
    current: RgbdImage,
    grad: Gradients,
    k: PinholeIntrinsics,
}

/// Accumulates the normal equations at one level for the estimate `t`.
/// Returns (H, b, inliers, Σ depth residual²).
fn normal_equations(
    lv: &Level,
    t: &Se3,
    p: &OdometryParams,
) -> ([[f64; 6]; 6], [f64; 6], usize, f64) {
    let (w, h) = (lv.current.width as usize, lv.current.height as usize);
    let k = &lv.k;
    let r = t.rotation_matrix();
    let wi = (1.0 - p.depth_weight).sqrt();
    let wd = p.depth_weight.sqrt();
    let mut hm = [[0.0f64; 6]; 6];
    let mut b = [0.0f64; 6];
    let mut inliers = 0usize;
    let mut sq = 0.0;
    let mut add = |j: &[f64; 6], res: f64, weight: f64| {
        for a in 0..6 {
            b[a] += weight * j[a] * res;
            for c in 0..=a {
                hm[a][c] += weight * j[a] * j[c];
            }
        }
    };
    // Without a depth term (monocular frames: only the reference has depth) the alignment is
    // photometric, as DVO's: the current frame's depth is neither needed nor read.
    let photometric = p.depth_weight <= 0.0;
    let rw = lv.reference.width as usize;
    for yr in 0..lv.reference.height as usize {
        for xr in 0..rw {
            let i = yr * rw + xr;
            let Some(z) = lv.reference.valid_depth(i, p) else {
                continue;
            };
            let xref = k.unproject(glam::DVec2::new(xr as f64 + 0.5, yr as f64 + 0.5), z);
            let xc: DVec3 = r * xref + t.translation;
            if xc.z <= 1e-6 {
                continue;
            }
            let u = k.fx * xc.x / xc.z + k.cx;
            let v = k.fy * xc.y / xc.z + k.cy;
            let (xs, ys) = (u - 0.5, v - 0.5);
            if photometric {
                let Some(ic) = bilinear(&lv.current.intensity, w, h, xs, ys, false) else {
                    continue;
                };
                let gix = bilinear(&lv.grad.ix, w, h, xs, ys, false).unwrap_or(0.0);
                let giy = bilinear(&lv.grad.iy, w, h, xs, ys, false).unwrap_or(0.0);
                let ri = ic - lv.reference.intensity[i] as f64;
                let iz = 1.0 / xc.z;
                let (gu, gv) = (gix * k.fx * iz, giy * k.fy * iz);
                let gz = -(gu * xc.x + gv * xc.y) * iz;
                // ∂r/∂δ = ∇I·dπ/dX·[I | −[X]×].
                let ji = [
                    gu,
                    gv,
                    gz,
                    gz * xc.y - gv * xc.z,
                    gu * xc.z - gz * xc.x,
                    gv * xc.x - gu * xc.y,
                ];
                add(&ji, ri, huber_weight(ri, p.huber_intensity));
                inliers += 1;
                continue;
            }
            let Some(dc) = bilinear(&lv.current.depth, w, h, xs, ys, true) else {
                continue;
            };
            if dc < p.min_depth || dc > p.max_depth {
                continue;
            }
            let rd = dc - xc.z;
            if rd.abs() > p.max_depth_diff {
                continue;
            }
            let (Some(gdx), Some(gdy)) = (
                bilinear(&lv.grad.dx, w, h, xs, ys, false),
                bilinear(&lv.grad.dy, w, h, xs, ys, false),
            ) else {
                continue;
            };
            let ic = bilinear(&lv.current.intensity, w, h, xs, ys, false).unwrap_or(0.0);
            let gix = bilinear(&lv.grad.ix, w, h, xs, ys, false).unwrap_or(0.0);
            let giy = bilinear(&lv.grad.iy, w, h, xs, ys, false).unwrap_or(0.0);
            let ri = ic - lv.reference.intensity[i] as f64;
            // dπ/dX (2×3) and dX/dδ = [I | −[X]×] (3×6).
            let iz = 1.0 / xc.z;
            let jp = [
                [k.fx * iz, 0.0, -k.fx * xc.x * iz * iz],
                [0.0, k.fy * iz, -k.fy * xc.y * iz * iz],
            ];
            let jx = [
                [1.0, 0.0, 0.0, 0.0, xc.z, -xc.y],
                [0.0, 1.0, 0.0, -xc.z, 0.0, xc.x],
                [0.0, 0.0, 1.0, xc.y, -xc.x, 0.0],
            ];
            let row = |g: [f64; 2]| -> [f64; 3] {
                std::array::from_fn(|c| g[0] * jp[0][c] + g[1] * jp[1][c])
            };
            let gi = row([gix, giy]);
            let gd = row([gdx, gdy]);
            let mut ji = [0.0; 6];
            let mut jd = [0.0; 6];
            for a in 0..6 {
                for c in 0..3 {
                    ji[a] += gi[c] * jx[c][a];
                    jd[a] += gd[c] * jx[c][a];
                }
                jd[a] -= jx[2][a];
            }
            let (ri, rd) = (wi * ri, wd * rd);
            let ji = ji.map(|v| v * wi);
            let jd = jd.map(|v| v * wd);
            add(&ji, ri, huber_weight(ri, wi * p.huber_intensity));
            add(&jd, rd, huber_weight(rd, wd * p.huber_depth));
            inliers += 1;
            sq += (rd / wd) * (rd / wd);
        }
    }
    for a in 0..6 {
        for c in a + 1..6 {
            hm[a][c] = hm[c][a];
        }
    }
    (hm, b, inliers, sq)
}

/// Aligns `current` to `reference` (both with intrinsics `k`), starting from `init = T_cur_ref`.
pub fn align(
    reference: &RgbdImage,
    current: &RgbdImage,
    k: &PinholeIntrinsics,
    init: Se3,
    p: &OdometryParams,
) -> Result<OdometryResult, OdometryError> {
    if (reference.width, reference.height) != (current.width, current.height)
        || (reference.width, reference.height) != (k.width, k.height)
    {
        return Err(OdometryError::SizeMismatch);
    }
    let levels = p.iterations.len().max(1);
    let mut pyramid = Vec::with_capacity(levels);
    let (mut r, mut c) = (reference.clone(), current.clone());
    let mut kl = *k;
    for l in 0..levels {
        let grad = gradients(&c);
        let next = (l + 1 < levels && r.width >= 16 && r.height >= 16).then(|| {
            (
                r.half(p.max_depth_diff as f32),
                c.half(p.max_depth_diff as f32),
            )
        });
        pyramid.push(Level {
            reference: r,
            current: c,
            grad,
            k: kl,
        });
        match next {
            Some((nr, nc)) => {
                // `half` drops an odd last row/column, so the origin stays and the camera
                // halves exactly (continuous coordinates, pixel centres at +0.5).
                kl = PinholeIntrinsics::new(
                    kl.fx * 0.5,
                    kl.fy * 0.5,
                    kl.cx * 0.5,
                    kl.cy * 0.5,
                    nr.width,
                    nr.height,
                );
                (r, c) = (nr, nc)
            }
            None => break,
        }
    }
    let mut t = init;
    for (li, lv) in pyramid.iter().enumerate().rev() {
        // Coarsest first, counted from the finest end when the pyramid came out shorter.
        let iters = p
            .iterations
            .len()
            .checked_sub(1 + li)
            .map_or(5, |i| p.iterations[i]);
        for _ in 0..iters {
            let (hm, b, inliers, _) = normal_equations(lv, &t, p);
            if inliers < 10 {
                break;
            }
            let Some(x) = solve6(&hm, &b) else {
                break;
            };
            let delta = x.map(|v| -v);
            if delta.iter().any(|v| !v.is_finite()) {
                return Err(OdometryError::Diverged);
            }
            t = Se3::exp(delta) * t;
            if delta.iter().map(|v| v * v).sum::<f64>().sqrt() < 1e-7 {
                break;
            }
        }
    }
    let lv = &pyramid[0];
    let (_, _, inliers, sq) = normal_equations(lv, &t, p);
    let fraction = inliers as f64 / (lv.reference.width as f64 * lv.reference.height as f64);
    if inliers < 10 || fraction < p.min_inlier_fraction {
        return Err(OdometryError::TooFewCorrespondences { inliers, fraction });
    }
    if !(t.translation.is_finite() && t.rotation.is_finite()) {
        return Err(OdometryError::Diverged);
    }
    Ok(OdometryResult {
        t_cur_ref: t,
        inliers,
        inlier_fraction: fraction,
        depth_rmse: (sq / inliers as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{open, OpenOptions};

    fn rgbd(f: &crate::dataset::Frame, w: u32, h: u32) -> RgbdImage {
        let rgb = ::image::imageops::resize(&f.rgb, w, h, ::image::imageops::FilterType::Triangle);
        let gray = crate::image::GrayImage::from_rgb8(&rgb);
        let d = f.depth.as_ref().unwrap().resize_area(w, h);
        RgbdImage::new(w, h, gray.data, d.data)
    }

    #[test]
    fn solve6_inverts_a_spd_system() {
        let mut h = [[0.0; 6]; 6];
        for (i, row) in h.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = if i == j {
                    4.0 + i as f64
                } else {
                    0.3 / (1 + i + j) as f64
                };
            }
        }
        let x_true = [1.0, -2.0, 0.5, 0.0, 3.0, -1.5];
        let b: [f64; 6] = std::array::from_fn(|i| (0..6).map(|j| h[i][j] * x_true[j]).sum());
        let x = solve6(&h, &b).unwrap();
        for i in 0..6 {
            assert!((x[i] - x_true[i]).abs() < 1e-12);
        }
        assert!(solve6(&[[0.0; 6]; 6], &b).is_none());
    }

    /// Real frames of the embedded sample: the relative pose between frames 0 and 6 found by the
    /// alignment matches Open3D's within millimetres, from identity (figures: BENCHMARKS.md,
    /// Pipeline).
    #[test]
    fn aligns_real_rgbd_frames_to_the_reference_relative_pose() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let ds = open(&dir, &OpenOptions::default()).unwrap();
        let (w, h) = (160, 120);
        let k = ds.intrinsics().unwrap().scaled_to(w, h);
        let (fa, fb) = (ds.frame(0).unwrap(), ds.frame(6).unwrap());
        let (a, b) = (rgbd(&fa, w, h), rgbd(&fb, w, h));
        let truth = fb.reference_pose_cw.unwrap() * fa.reference_pose_cw.unwrap().inverse();
        let res = align(&a, &b, &k, Se3::IDENTITY, &OdometryParams::default()).unwrap();
        let dt = (res.t_cur_ref.translation - truth.translation).length();
        let dr = (res.t_cur_ref * truth.inverse()).angle().to_degrees();
        eprintln!(
            "odometry 0→6: |t_true| {:.4} m, error {dt:.5} m, {dr:.4}°, inliers {:.2}, depth rmse {:.4}",
            truth.translation.length(),
            res.inlier_fraction,
            res.depth_rmse
        );
        assert!(
            truth.translation.length() > 0.02,
            "frames too close to test"
        );
        assert!(dt < 0.003 && dr < 0.15, "error {dt} m, {dr}°");
    }

    /// Monocular tracking: only the reference has depth (the prior's); the current frame has
    /// none, and `depth_weight = 0` aligns by intensity alone.
    #[test]
    fn aligns_photometrically_when_the_current_frame_has_no_depth() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let ds = open(&dir, &OpenOptions::default()).unwrap();
        let (w, h) = (160, 120);
        let k = ds.intrinsics().unwrap().scaled_to(w, h);
        let (fa, fb) = (ds.frame(0).unwrap(), ds.frame(4).unwrap());
        let a = rgbd(&fa, w, h);
        let mut b = rgbd(&fb, w, h);
        b.depth.fill(0.0);
        let truth = fb.reference_pose_cw.unwrap() * fa.reference_pose_cw.unwrap().inverse();
        let p = OdometryParams {
            depth_weight: 0.0,
            ..Default::default()
        };
        let res = align(&a, &b, &k, Se3::IDENTITY, &p).unwrap();
        let dt = (res.t_cur_ref.translation - truth.translation).length();
        let dr = (res.t_cur_ref * truth.inverse()).angle().to_degrees();
        eprintln!(
            "photometric odometry 0→4: |t_true| {:.4} m, error {dt:.5} m, {dr:.4}°, inliers {:.2}",
            truth.translation.length(),
            res.inlier_fraction
        );
        assert!(
            truth.translation.length() > 0.02,
            "frames too close to test"
        );
        assert!(dt < 0.006 && dr < 0.3, "error {dt} m, {dr}°");
        // With the depth term on, a frame without depth has no correspondences at all.
        assert!(align(&a, &b, &k, Se3::IDENTITY, &OdometryParams::default()).is_err());
    }

    #[test]
    fn refuses_images_without_overlap_or_depth() {
        let (w, h) = (32, 24);
        let k = PinholeIntrinsics::new(30.0, 30.0, 16.0, 12.0, w, h);
        let a = RgbdImage::new(w, h, vec![0.5; 768], vec![0.0; 768]);
        let err = align(&a, &a, &k, Se3::IDENTITY, &OdometryParams::default()).unwrap_err();
        assert!(matches!(err, OdometryError::TooFewCorrespondences { .. }));
        let small = RgbdImage::new(16, 12, vec![0.5; 192], vec![1.0; 192]);
        assert_eq!(
            align(&a, &small, &k, Se3::IDENTITY, &Default::default()).unwrap_err(),
            OdometryError::SizeMismatch
        );
    }
}
