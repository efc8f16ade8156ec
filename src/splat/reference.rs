//! CPU reference 3D Gaussian Splatting renderer in `f64`: the test oracle for the GPU rasterizer.
//!
//! Everything here is written for clarity, not speed: no tiles, every pixel walks every visible
//! Gaussian in depth order. The GPU implements exactly the same model; this module defines it.
//!
//! # Model
//!
//! Raw parameters per Gaussian *i* (as stored, no activations applied by the caller):
//! mean μ (world), `log_scale` (3), quaternion `q = (x, y, z, w)` (any norm; normalised before
//! use), colour `c` (RGB, used as is: no activation, no clamp), `opacity_logit` (`o = sigmoid`).
//!
//! Projection with camera `T_cw` (world → camera) and pinhole intrinsics:
//!
//! * `p = T_cw·μ = (x, y, z)`; culled if `z <= NEAR` or any input or intermediate is non-finite
//!   (including a zero quaternion).
//! * `Σ = R S Sᵀ Rᵀ` with `R` the rotation of the normalised `q`, `S = diag(exp(log_scale))`;
//!   `Σc = W Σ Wᵀ` with `W` the rotation part of `T_cw`.
//! * 3DGS clamp: `limx = 1.3·(0.5·W/fx)`, `limy = 1.3·(0.5·H/fy)`,
//!   `uc = clamp(x/z, ±limx)`, `vc = clamp(y/z, ±limy)`,
//!   `J = [[fx/z, 0, −fx·uc/z], [0, fy/z, −fy·vc/z]]`.
//! * `Σ' = J Σc Jᵀ + 0.3·I₂`; culled if `det Σ' <= 0`; conic `(A, B, C) = (Σ'₁₁, −Σ'₀₁, Σ'₀₀)/det`.
//! * `mean2d = (fx·x/z + cx, fy·y/z + cy)` (unclamped `x`, `y`); culled if `255·o <= 1`.
//! * Extent (what the GPU uses for tile culling): `(sqrt(2·ln(255·o)·Σ'₀₀), sqrt(2·ln(255·o)·Σ'₁₁))`.
//!   Beyond it `o·exp(−power) < 1/255`, so culling with it changes nothing.
//!
//! Compositing at each pixel centre `(i + 0.5, j + 0.5)`, Gaussians sorted by camera `z`
//! ascending (ties: lower index first), `T = 1`:
//! `d = px − mean2d`, `power = ½(A·dx² + C·dy²) + B·dx·dy`; skip if `power < 0`;
//! `α = min(0.99, o·exp(−power))`; skip if `α < 1/255`; `test_T = T·(1 − α)`; if
//! `test_T < 1e-4` the pixel stops (this Gaussian is not included); else `colour += c·α·T`,
//! `depth += z·α·T`, `T = test_T`. Finally `colour += T·bg`, `alpha = 1 − T`.
//!
//! Images are row-major: pixel `(i, j)` (column `i`, row `j`) is at index `j·width + i`.
//!
//! # Oracles
//!
//! * [`render`] / [`project`]: forward outputs. [`RefImage::near_cutoff`] marks pixels whose
//!   outcome an `f32` implementation might decide differently (a value within a relative
//!   [`NEAR_CUTOFF_REL`] of the 1/255 cut, the 0.99 cap or the 1e-4 stop), and
//!   [`projection_near_threshold`] marks Gaussians near a projection threshold.
//! * [`fd_gradients`]: central finite differences of the scalar [`objective`]
//!   `L = Σ_pixels (v_color·C' + v_depth·D)` with respect to every raw parameter, the camera pose
//!   (left perturbation) and the exposure `(a, b)` of `C' = exp(a)·C + b`. Tests should zero
//!   `v_color`/`v_depth` at `near_cutoff` pixels, where `L` can jump.
//! * Losses ([`l1_loss`], [`ssim`], [`depth_l1`], [`loss_terms`]) with analytic
//!   ([`loss_gradients`]) and finite-difference ([`loss_gradients_fd`]) gradients.

// Index loops mirror the formulas (channels, matrix entries, pixels); keep them.
#![allow(clippy::needless_range_loop)]

use std::cmp::Ordering;

use glam::DVec3;

use crate::geometry::{PinholeIntrinsics, Se3};

/// Near plane: Gaussians with camera `z <= NEAR` are culled.
pub const NEAR: f64 = 0.01;
/// Screen-space dilation added to the diagonal of the 2D covariance (3DGS / gsplat `eps2d`).
pub const DILATION: f64 = 0.3;
/// The projected-mean clamp for the Jacobian, as a multiple of the half field of view.
pub const CLAMP_FACTOR: f64 = 1.3;
/// Upper cap on a Gaussian's alpha at a pixel.
pub const ALPHA_MAX: f64 = 0.99;
/// Gaussians whose alpha at a pixel is below this are skipped there.
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
/// A pixel stops as soon as its transmittance would fall below this.
pub const T_MIN: f64 = 1e-4;
/// Relative distance to a threshold within which a decision counts as "near" it.
pub const NEAR_CUTOFF_REL: f64 = 1e-4;
/// Default relative step of [`fd_gradients`] and [`loss_gradients_fd`].
pub const DEFAULT_FD_EPS: f64 = 1e-6;

// ---------------------------------------------------------------------------------------------
// Data
// ---------------------------------------------------------------------------------------------

/// Raw Gaussian parameters, struct of arrays, all the same length.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RefGaussians {
    /// World-frame means.
    pub means: Vec<[f64; 3]>,
    /// Natural log of the three axis scales.
    pub log_scales: Vec<[f64; 3]>,
    /// Rotations as `(x, y, z, w)`, not necessarily normalised.
    pub quats: Vec<[f64; 4]>,
    /// RGB colours, used as they are.
    pub colors: Vec<[f64; 3]>,
    /// Opacity before the sigmoid.
    pub opacity_logits: Vec<f64>,
}

impl RefGaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    pub fn push(
        &mut self,
        mean: [f64; 3],
        log_scale: [f64; 3],
        quat: [f64; 4],
        color: [f64; 3],
        opacity_logit: f64,
    ) {
        self.means.push(mean);
        self.log_scales.push(log_scale);
        self.quats.push(quat);
        self.colors.push(color);
        self.opacity_logits.push(opacity_logit);
    }

    fn assert_consistent(&self) {
        let n = self.means.len();
        assert!(
            self.log_scales.len() == n
                && self.quats.len() == n
                && self.colors.len() == n
                && self.opacity_logits.len() == n,
            "RefGaussians arrays differ in length"
        );
    }
}

/// A rendered image; every buffer has `width·height` entries, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RefImage {
    pub width: u32,
    pub height: u32,
    /// Composited colour including the background term `T_final·bg`.
    pub color: Vec<[f64; 3]>,
    /// `Σ zᵢ αᵢ Tᵢ` (not normalised by alpha).
    pub depth: Vec<f64>,
    /// `1 − T_final`.
    pub alpha: Vec<f64>,
    /// `T_final`.
    pub transmittance: Vec<f64>,
    /// True where some Gaussian's `o·exp(−power)` is within a relative [`NEAR_CUTOFF_REL`] of
    /// 1/255 or 0.99, or some `test_T` is within it of 1e-4 (only Gaussians up to and including
    /// the one that stopped the pixel are considered).
    pub near_cutoff: Vec<bool>,
    /// The Gaussian (map index) of the largest blending weight `αᵢTᵢ`, the first in depth
    /// order on ties; `None` where nothing blended.
    pub main_gaussian: Vec<Option<usize>>,
}

impl RefImage {
    pub fn index(&self, i: u32, j: u32) -> usize {
        j as usize * self.width as usize + i as usize
    }

    pub fn num_pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// Projected (screen-space) quantities of one visible Gaussian.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projected {
    /// `(fx·x/z + cx, fy·y/z + cy)`.
    pub mean2d: [f64; 2],
    /// Inverse of the dilated 2D covariance as `(A, B, C)` = `[[A, B], [B, C]]`.
    pub conic: [f64; 3],
    /// Dilated 2D covariance `Σ'` as `(Σ'₀₀, Σ'₀₁, Σ'₁₁)`.
    pub cov2d: [f64; 3],
    /// Camera-frame `z`.
    pub depth: f64,
    /// `sigmoid(opacity_logit)`.
    pub opacity: f64,
    /// Half extents `(sqrt(2·ln(255·o)·Σ'₀₀), sqrt(2·ln(255·o)·Σ'₁₁))` in pixels.
    pub extent: [f64; 2],
    /// Camera-frame position `T_cw·μ`.
    pub p_cam: [f64; 3],
    /// Colour (copied from the raw parameters).
    pub color: [f64; 3],
    /// Whether the Jacobian clamp was active in x and y.
    pub clamped: [bool; 2],
    /// Whether a projection decision (near plane, opacity cull, clamp) is within a relative
    /// [`NEAR_CUTOFF_REL`] of its threshold.
    pub near_threshold: bool,
}

// ---------------------------------------------------------------------------------------------
// Projection
// ---------------------------------------------------------------------------------------------

type Mat3 = [[f64; 3]; 3];

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

fn near_rel(v: f64, threshold: f64) -> bool {
    (v - threshold).abs() <= NEAR_CUTOFF_REL * threshold.abs()
}

fn all_finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Rotation matrix (row-major) of a quaternion `(x, y, z, w)`, normalised first; `None` for a
/// zero or non-finite quaternion.
pub fn quat_to_rotation(q: [f64; 4]) -> Option<Mat3> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if !(n > 0.0) || !n.is_finite() {
        return None;
    }
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    Some([
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ])
}

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

fn transpose(a: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[j][i];
        }
    }
    r
}

/// Row-major rotation part of a pose.
fn pose_rotation(t: &Se3) -> Mat3 {
    let m = t.rotation_matrix();
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m.col(j)[i];
        }
    }
    r
}

/// World-frame 3D covariance `R S Sᵀ Rᵀ` (row-major); `None` if the quaternion is degenerate.
pub fn covariance3d(log_scale: [f64; 3], quat: [f64; 4]) -> Option<Mat3> {
    let r = quat_to_rotation(quat)?;
    let s = log_scale.map(f64::exp);
    let mut m = r;
    for row in m.iter_mut() {
        for (v, sk) in row.iter_mut().zip(s) {
            *v *= sk;
        }
    }
    Some(mat_mul(&m, &transpose(&m)))
}

/// Projection of Gaussian `i`; `None` if it is culled.
pub fn project_one(
    g: &RefGaussians,
    i: usize,
    t_cw: &Se3,
    k: &PinholeIntrinsics,
) -> Option<Projected> {
    project_impl(g, i, t_cw, k).0
}

/// Projection of every Gaussian (`None` where culled), indexed like the input.
pub fn project(g: &RefGaussians, t_cw: &Se3, k: &PinholeIntrinsics) -> Vec<Option<Projected>> {
    g.assert_consistent();
    (0..g.len())
        .map(|i| project_impl(g, i, t_cw, k).0)
        .collect()
}

/// Per Gaussian, whether a projection decision (near plane, opacity cull, Jacobian clamp) is
/// within a relative [`NEAR_CUTOFF_REL`] of its threshold, culled Gaussians included: an `f32`
/// projection may decide these differently, and finite differences across them are unreliable.
pub fn projection_near_threshold(g: &RefGaussians, t_cw: &Se3, k: &PinholeIntrinsics) -> Vec<bool> {
    g.assert_consistent();
    (0..g.len())
        .map(|i| project_impl(g, i, t_cw, k).1)
        .collect()
}

/// Returns the projection (or `None`) and the near-threshold flag.
fn project_impl(
    g: &RefGaussians,
    i: usize,
    t_cw: &Se3,
    k: &PinholeIntrinsics,
) -> (Option<Projected>, bool) {
    let mean = g.means[i];
    let log_scale = g.log_scales[i];
    let quat = g.quats[i];
    let color = g.colors[i];
    let logit = g.opacity_logits[i];
    let inputs_finite = all_finite(&mean)
        && all_finite(&log_scale)
        && all_finite(&quat)
        && all_finite(&color)
        && logit.is_finite();
    if !inputs_finite {
        return (None, false);
    }
    let p = t_cw.transform_point(DVec3::from_array(mean));
    let (x, y, z) = (p.x, p.y, p.z);
    let opacity = sigmoid(logit);
    let mut near = near_rel(z, NEAR) || near_rel(255.0 * opacity, 1.0);
    if !all_finite(&[x, y, z]) || !(z > NEAR) {
        return (None, near);
    }
    let Some(sigma) = covariance3d(log_scale, quat) else {
        return (None, near);
    };
    let w = pose_rotation(t_cw);
    let sigma_c = mat_mul(&mat_mul(&w, &sigma), &transpose(&w));

    let (fx, fy) = (k.fx, k.fy);
    let lim_x = CLAMP_FACTOR * (0.5 * k.width as f64 / fx);
    let lim_y = CLAMP_FACTOR * (0.5 * k.height as f64 / fy);
    let (u, v) = (x / z, y / z);
    near |= near_rel(u.abs(), lim_x) || near_rel(v.abs(), lim_y);
    let uc = u.clamp(-lim_x, lim_x);
    let vc = v.clamp(-lim_y, lim_y);
    let clamped = [uc != u, vc != v];
    let j = [[fx / z, 0.0, -fx * uc / z], [0.0, fy / z, -fy * vc / z]];
    // Σ' = J Σc Jᵀ + dilation.
    let mut js = [[0.0; 3]; 2];
    for (r, row) in js.iter_mut().enumerate() {
        for (c, val) in row.iter_mut().enumerate() {
            *val = (0..3).map(|m| j[r][m] * sigma_c[m][c]).sum();
        }
    }
    let dot = |r: usize, c: usize| -> f64 { (0..3).map(|m| js[r][m] * j[c][m]).sum() };
    let s00 = dot(0, 0) + DILATION;
    let s01 = dot(0, 1);
    let s11 = dot(1, 1) + DILATION;
    let det = s00 * s11 - s01 * s01;
    if !all_finite(&[s00, s01, s11, det]) || !(det > 0.0) {
        return (None, near);
    }
    let conic = [s11 / det, -s01 / det, s00 / det];
    let mean2d = [fx * x / z + k.cx, fy * y / z + k.cy];
    if !(255.0 * opacity > 1.0) {
        return (None, near);
    }
    let l = 2.0 * (255.0 * opacity).ln();
    let extent = [(l * s00).sqrt(), (l * s11).sqrt()];
    if !all_finite(&conic) || !all_finite(&mean2d) || !all_finite(&extent) {
        return (None, near);
    }
    let projected = Projected {
        mean2d,
        conic,
        cov2d: [s00, s01, s11],
        depth: z,
        opacity,
        extent,
        p_cam: [x, y, z],
        color,
        clamped,
        near_threshold: near,
    };
    (Some(projected), near)
}

// ---------------------------------------------------------------------------------------------
// Rasterization
// ---------------------------------------------------------------------------------------------

/// A visible Gaussian prepared for compositing.
struct Splat {
    /// The Gaussian's index in the map.
    id: usize,
    p: Projected,
    /// Conservative half extents: beyond them `o·exp(−power)` is below 1/255 by a relative
    /// ~1%, far outside the near-cutoff window, so skipping there changes no output or flag.
    bound: [f64; 2],
}

/// Depth-sorted visible Gaussians (camera z ascending, ties by lower index).
fn sorted_splats(projected: &[Option<Projected>]) -> Vec<Splat> {
    let mut v: Vec<(usize, Projected)> = projected
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.map(|p| (i, p)))
        .collect();
    v.sort_by(|a, b| match a.1.depth.total_cmp(&b.1.depth) {
        Ordering::Equal => a.0.cmp(&b.0),
        o => o,
    });
    v.into_iter()
        .map(|(id, p)| {
            let l = 2.0 * ((255.0 * p.opacity).ln() + 0.01);
            Splat {
                id,
                p,
                bound: [(l * p.cov2d[0]).sqrt(), (l * p.cov2d[2]).sqrt()],
            }
        })
        .collect()
}

/// What is composited behind the Gaussians: one colour, or one per pixel (row-major), as the
/// GPU's uniform background plus its per-pixel backdrop.
#[derive(Clone, Copy, Debug)]
pub enum RefBackground<'a> {
    Uniform([f64; 3]),
    PerPixel(&'a [[f64; 3]]),
}

impl RefBackground<'_> {
    fn at(&self, idx: usize) -> [f64; 3] {
        match self {
            RefBackground::Uniform(c) => *c,
            RefBackground::PerPixel(v) => v[idx],
        }
    }
}

impl From<[f64; 3]> for RefBackground<'_> {
    fn from(c: [f64; 3]) -> Self {
        RefBackground::Uniform(c)
    }
}

impl<'a> From<&'a [[f64; 3]]> for RefBackground<'a> {
    fn from(v: &'a [[f64; 3]]) -> Self {
        RefBackground::PerPixel(v)
    }
}

/// Composites already projected Gaussians (as returned by [`project`]) over `bg`.
pub fn rasterize<'a>(
    projected: &[Option<Projected>],
    width: u32,
    height: u32,
    bg: impl Into<RefBackground<'a>>,
) -> RefImage {
    let bg = bg.into();
    let n = width as usize * height as usize;
    if let RefBackground::PerPixel(v) = bg {
        assert_eq!(v.len(), n, "the background has one colour per pixel");
    }
    let splats = sorted_splats(projected);
    let mut img = RefImage {
        width,
        height,
        color: vec![[0.0; 3]; n],
        depth: vec![0.0; n],
        alpha: vec![0.0; n],
        transmittance: vec![0.0; n],
        near_cutoff: vec![false; n],
        main_gaussian: vec![None; n],
    };
    for j in 0..height {
        for i in 0..width {
            let px = [i as f64 + 0.5, j as f64 + 0.5];
            let idx = img.index(i, j);
            let mut t = 1.0;
            let mut color = [0.0; 3];
            let mut depth = 0.0;
            let mut near = false;
            let mut best = (0.0, None);
            for s in &splats {
                let dx = px[0] - s.p.mean2d[0];
                let dy = px[1] - s.p.mean2d[1];
                if dx.abs() > s.bound[0] || dy.abs() > s.bound[1] {
                    continue;
                }
                let [a, b, c] = s.p.conic;
                let power = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy;
                if power < 0.0 {
                    continue;
                }
                let raw = s.p.opacity * (-power).exp();
                near |= near_rel(raw, ALPHA_MIN) || near_rel(raw, ALPHA_MAX);
                let alpha = raw.min(ALPHA_MAX);
                if alpha < ALPHA_MIN {
                    continue;
                }
                let test_t = t * (1.0 - alpha);
                near |= near_rel(test_t, T_MIN);
                if test_t < T_MIN {
                    break;
                }
                let w = alpha * t;
                for (ch, col) in color.iter_mut().enumerate() {
                    *col += s.p.color[ch] * w;
                }
                depth += s.p.depth * w;
                t = test_t;
                if w > best.0 {
                    best = (w, Some(s.id));
                }
            }
            for (col, b) in color.iter_mut().zip(bg.at(idx)) {
                *col += t * b;
            }
            img.color[idx] = color;
            img.depth[idx] = depth;
            img.alpha[idx] = 1.0 - t;
            img.transmittance[idx] = t;
            img.near_cutoff[idx] = near;
            img.main_gaussian[idx] = best.1;
        }
    }
    img
}

/// Renders colour, depth, alpha, transmittance and the near-cutoff flags.
pub fn render<'a>(
    g: &RefGaussians,
    t_cw: &Se3,
    k: &PinholeIntrinsics,
    bg: impl Into<RefBackground<'a>>,
) -> RefImage {
    rasterize(&project(g, t_cw, k), k.width, k.height, bg)
}

/// Exposure-corrected colour `exp(a)·C + b` (b added to every channel).
pub fn apply_exposure(color: &[[f64; 3]], a: f64, b: f64) -> Vec<[f64; 3]> {
    let s = a.exp();
    color.iter().map(|c| c.map(|v| s * v + b)).collect()
}

// ---------------------------------------------------------------------------------------------
// Finite-difference gradients
// ---------------------------------------------------------------------------------------------

/// `dL/d·` for every raw parameter, the pose and the exposure.
#[derive(Clone, Debug, PartialEq)]
pub struct RefGradients {
    pub means: Vec<[f64; 3]>,
    pub log_scales: Vec<[f64; 3]>,
    /// All four raw components `(x, y, z, w)`; orthogonal to `q` since `q` is normalised.
    pub quats: Vec<[f64; 4]>,
    pub colors: Vec<[f64; 3]>,
    pub opacity_logits: Vec<f64>,
    /// `(ρ, θ)` for the left perturbation `T_cw ← Se3::exp([ρ; θ])·T_cw`.
    pub pose: [f64; 6],
    /// `dL/da` of the exposure `C' = exp(a)·C + b`.
    pub exposure_a: f64,
    /// `dL/db`.
    pub exposure_b: f64,
}

/// Central difference `(f(x+h) − f(x−h)) / ((x+h) − (x−h))` with `h = eps·max(1, |x|)`
/// (dividing by the representable step, not `2h`).
pub fn central_difference(f: impl Fn(f64) -> f64, x: f64, eps: f64) -> f64 {
    let h = eps * x.abs().max(1.0);
    let (xp, xm) = (x + h, x - h);
    (f(xp) - f(xm)) / (xp - xm)
}

/// The scalar `L = Σ_pixels (v_color·C' + v_depth·D)` with `C' = exp(a)·C + b` when `exposure`
/// is `Some((a, b))`, else `C' = C`. `v_color` and `v_depth` have one entry per pixel
/// (row-major) or are empty (meaning zero).
pub fn objective<'a>(
    g: &RefGaussians,
    t_cw: &Se3,
    k: &PinholeIntrinsics,
    bg: impl Into<RefBackground<'a>>,
    v_color: &[[f64; 3]],
    v_depth: &[f64],
    exposure: Option<(f64, f64)>,
) -> f64 {
    let img = render(g, t_cw, k, bg);
    let n = img.num_pixels();
    assert!(
        v_color.is_empty() || v_color.len() == n,
        "v_color has {} entries, image has {n} pixels",
        v_color.len()
    );
    assert!(
        v_depth.is_empty() || v_depth.len() == n,
        "v_depth has {} entries, image has {n} pixels",
        v_depth.len()
    );
    let (s, b) = match exposure {
        Some((a, b)) => (a.exp(), b),
        None => (1.0, 0.0),
    };
    let mut l = 0.0;
    for (vc, c) in v_color.iter().zip(&img.color) {
        for ch in 0..3 {
            l += vc[ch] * (s * c[ch] + b);
        }
    }
    for (vd, d) in v_depth.iter().zip(&img.depth) {
        l += vd * d;
    }
    l
}

#[derive(Clone, Copy, Debug)]
enum Param {
    Mean(usize, usize),
    LogScale(usize, usize),
    Quat(usize, usize),
    Color(usize, usize),
    Opacity(usize),
    Pose(usize),
    ExposureA,
    ExposureB,
}

/// Central finite-difference gradients of [`objective`].
///
/// Each raw parameter `θ` is stepped by `±eps·max(1, |θ|)` (see [`central_difference`]); the
/// pose by `Se3::exp(±eps·e_k)·T_cw`; the exposure `(a, b)` by `±eps·max(1, |·|)`. With
/// `exposure = None` the objective is evaluated at `(a, b) = (0, 0)`, which gives the same `L`,
/// so `exposure_a = Σ v_color·C` and `exposure_b = Σ v_color` are still reported.
///
/// [`DEFAULT_FD_EPS`] (1e-6) balances truncation (`O(h²)`) against round-off
/// (`~1e-16·|L|/h`). The objective is discontinuous where a pixel's outcome flips at the 1/255
/// cut or the 1e-4 stop; zero `v_color`/`v_depth` at [`RefImage::near_cutoff`] pixels, and keep
/// scenes away from [`projection_near_threshold`]. Parameters are evaluated on all CPU cores;
/// the result does not depend on their number.
#[allow(clippy::too_many_arguments)]
pub fn fd_gradients<'a>(
    g: &RefGaussians,
    t_cw: &Se3,
    k: &PinholeIntrinsics,
    bg: impl Into<RefBackground<'a>>,
    v_color: &[[f64; 3]],
    v_depth: &[f64],
    exposure: Option<(f64, f64)>,
    eps: f64,
) -> RefGradients {
    g.assert_consistent();
    let bg = bg.into();
    let n = g.len();
    let mut params = Vec::with_capacity(14 * n + 8);
    for i in 0..n {
        params.extend((0..3).map(|d| Param::Mean(i, d)));
        params.extend((0..3).map(|d| Param::LogScale(i, d)));
        params.extend((0..4).map(|d| Param::Quat(i, d)));
        params.extend((0..3).map(|d| Param::Color(i, d)));
        params.push(Param::Opacity(i));
    }
    params.extend((0..6).map(Param::Pose));
    params.push(Param::ExposureA);
    params.push(Param::ExposureB);

    let (a0, b0) = exposure.unwrap_or((0.0, 0.0));
    let eval_one = |gw: &mut RefGaussians, p: Param| -> f64 {
        let obj = |gw: &RefGaussians, t: &Se3, a: f64, b: f64| {
            objective(gw, t, k, bg, v_color, v_depth, Some((a, b)))
        };
        // Steps a raw value in `gw`, restoring it afterwards.
        let raw = |gw: &mut RefGaussians, get: &dyn Fn(&mut RefGaussians) -> &mut f64| {
            let x0 = *get(gw);
            let h = eps * x0.abs().max(1.0);
            let (xp, xm) = (x0 + h, x0 - h);
            *get(gw) = xp;
            let fp = obj(gw, t_cw, a0, b0);
            *get(gw) = xm;
            let fm = obj(gw, t_cw, a0, b0);
            *get(gw) = x0;
            (fp - fm) / (xp - xm)
        };
        match p {
            Param::Mean(i, d) => raw(gw, &|g| &mut g.means[i][d]),
            Param::LogScale(i, d) => raw(gw, &|g| &mut g.log_scales[i][d]),
            Param::Quat(i, d) => raw(gw, &|g| &mut g.quats[i][d]),
            Param::Color(i, d) => raw(gw, &|g| &mut g.colors[i][d]),
            Param::Opacity(i) => raw(gw, &|g| &mut g.opacity_logits[i]),
            Param::Pose(d) => {
                let mut xi = [0.0; 6];
                xi[d] = eps;
                let tp = Se3::exp(xi) * *t_cw;
                xi[d] = -eps;
                let tm = Se3::exp(xi) * *t_cw;
                (obj(gw, &tp, a0, b0) - obj(gw, &tm, a0, b0)) / (2.0 * eps)
            }
            Param::ExposureA => central_difference(|a| obj(gw, t_cw, a, b0), a0, eps),
            Param::ExposureB => central_difference(|b| obj(gw, t_cw, a0, b), b0, eps),
        }
    };

    let threads = std::thread::available_parallelism()
        .map(|t| t.get())
        .unwrap_or(1)
        .clamp(1, params.len().max(1));
    let chunk = params.len().div_ceil(threads).max(1);
    let values: Vec<f64> = std::thread::scope(|scope| {
        let handles: Vec<_> = params
            .chunks(chunk)
            .map(|ps| {
                let eval_one = &eval_one;
                scope.spawn(move || {
                    let mut gw = g.clone();
                    ps.iter()
                        .map(|&p| eval_one(&mut gw, p))
                        .collect::<Vec<f64>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("finite-difference worker panicked"))
            .collect()
    });

    let mut out = RefGradients {
        means: vec![[0.0; 3]; n],
        log_scales: vec![[0.0; 3]; n],
        quats: vec![[0.0; 4]; n],
        colors: vec![[0.0; 3]; n],
        opacity_logits: vec![0.0; n],
        pose: [0.0; 6],
        exposure_a: 0.0,
        exposure_b: 0.0,
    };
    for (p, v) in params.into_iter().zip(values) {
        match p {
            Param::Mean(i, d) => out.means[i][d] = v,
            Param::LogScale(i, d) => out.log_scales[i][d] = v,
            Param::Quat(i, d) => out.quats[i][d] = v,
            Param::Color(i, d) => out.colors[i][d] = v,
            Param::Opacity(i) => out.opacity_logits[i] = v,
            Param::Pose(d) => out.pose[d] = v,
            Param::ExposureA => out.exposure_a = v,
            Param::ExposureB => out.exposure_b = v,
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Losses
// ---------------------------------------------------------------------------------------------

/// Standard deviation of the SSIM window.
pub const SSIM_SIGMA: f64 = 1.5;
/// SSIM window radius (11×11 window).
pub const SSIM_RADIUS: usize = 5;
/// SSIM constants `C1 = 0.01²`, `C2 = 0.03²` (data range 1).
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;

/// Weights of the total loss `w_l1·l1 + w_ssim·(1 − ssim) + w_depth·depth_l1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossWeights {
    pub l1: f64,
    pub ssim: f64,
    pub depth: f64,
}

/// The loss terms and their weighted total.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossTerms {
    pub l1: f64,
    /// SSIM itself (1 for identical images), not `1 − ssim`.
    pub ssim: f64,
    pub depth_l1: f64,
    pub total: f64,
}

/// Gradients of the total loss with respect to the rendered colour and depth.
#[derive(Clone, Debug, PartialEq)]
pub struct LossGradients {
    pub color: Vec<[f64; 3]>,
    pub depth: Vec<f64>,
}

/// The normalised 1D Gaussian window (11 taps, σ = 1.5), as 3DGS builds it.
pub fn ssim_window() -> [f64; 2 * SSIM_RADIUS + 1] {
    let mut w = [0.0; 2 * SSIM_RADIUS + 1];
    for (k, v) in w.iter_mut().enumerate() {
        let d = k as f64 - SSIM_RADIUS as f64;
        *v = (-(d * d) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// Separable "same" Gaussian filter of one plane with zero padding (PyTorch `conv2d`,
/// `padding = 5`). Self-adjoint because the window is symmetric.
fn blur(plane: &[f64], width: usize, height: usize) -> Vec<f64> {
    let w = ssim_window();
    let r = SSIM_RADIUS as isize;
    let mut tmp = vec![0.0; plane.len()];
    for y in 0..height {
        for x in 0..width {
            let mut s = 0.0;
            for (k, wk) in w.iter().enumerate() {
                let xx = x as isize + k as isize - r;
                if xx >= 0 && (xx as usize) < width {
                    s += wk * plane[y * width + xx as usize];
                }
            }
            tmp[y * width + x] = s;
        }
    }
    let mut out = vec![0.0; plane.len()];
    for y in 0..height {
        for x in 0..width {
            let mut s = 0.0;
            for (k, wk) in w.iter().enumerate() {
                let yy = y as isize + k as isize - r;
                if yy >= 0 && (yy as usize) < height {
                    s += wk * tmp[yy as usize * width + x];
                }
            }
            out[y * width + x] = s;
        }
    }
    out
}

fn channel(img: &[[f64; 3]], c: usize) -> Vec<f64> {
    img.iter().map(|p| p[c]).collect()
}

fn check_sizes(x: &[[f64; 3]], y: &[[f64; 3]], width: usize, height: usize) {
    assert_eq!(x.len(), width * height, "image size mismatch");
    assert_eq!(y.len(), width * height, "target size mismatch");
}

/// Filtered statistics of one channel: `(μx, μy, E[x²], E[y²], E[xy])`.
struct SsimStats {
    mu_x: Vec<f64>,
    mu_y: Vec<f64>,
    e_xx: Vec<f64>,
    e_yy: Vec<f64>,
    e_xy: Vec<f64>,
}

fn ssim_stats(x: &[f64], y: &[f64], width: usize, height: usize) -> SsimStats {
    let sq = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(p, q)| p * q).collect() };
    SsimStats {
        mu_x: blur(x, width, height),
        mu_y: blur(y, width, height),
        e_xx: blur(&sq(x, x), width, height),
        e_yy: blur(&sq(y, y), width, height),
        e_xy: blur(&sq(x, y), width, height),
    }
}

/// SSIM value and its partial derivatives with respect to `(μx, E[x²], E[xy])` at one pixel.
fn ssim_pixel(mx: f64, my: f64, exx: f64, eyy: f64, exy: f64) -> (f64, f64, f64, f64) {
    let sxx = exx - mx * mx;
    let syy = eyy - my * my;
    let sxy = exy - mx * my;
    let a1 = 2.0 * mx * my + SSIM_C1;
    let a2 = 2.0 * sxy + SSIM_C2;
    let b1 = mx * mx + my * my + SSIM_C1;
    let b2 = sxx + syy + SSIM_C2;
    let s = (a1 * a2) / (b1 * b2);
    let d_mx = (2.0 * my * a2 - 2.0 * my * a1) / (b1 * b2) - s * (2.0 * mx / b1 - 2.0 * mx / b2);
    let d_exx = -s / b2;
    let d_exy = 2.0 * a1 / (b1 * b2);
    (s, d_mx, d_exx, d_exy)
}

/// SSIM map per pixel and channel (3DGS's definition: 11×11 Gaussian window σ = 1.5, zero
/// padding, C1 = 0.01², C2 = 0.03²).
pub fn ssim_map(x: &[[f64; 3]], y: &[[f64; 3]], width: usize, height: usize) -> Vec<[f64; 3]> {
    check_sizes(x, y, width, height);
    let mut out = vec![[0.0; 3]; width * height];
    for c in 0..3 {
        let st = ssim_stats(&channel(x, c), &channel(y, c), width, height);
        for (p, o) in out.iter_mut().enumerate() {
            o[c] = ssim_pixel(st.mu_x[p], st.mu_y[p], st.e_xx[p], st.e_yy[p], st.e_xy[p]).0;
        }
    }
    out
}

/// Mean of [`ssim_map`] over all pixels and channels (no cropping).
pub fn ssim(x: &[[f64; 3]], y: &[[f64; 3]], width: usize, height: usize) -> f64 {
    let m = ssim_map(x, y, width, height);
    m.iter().map(|p| p[0] + p[1] + p[2]).sum::<f64>() / (3 * m.len()) as f64
}

/// Analytic `d ssim / d x` (per pixel and channel).
pub fn ssim_gradient(x: &[[f64; 3]], y: &[[f64; 3]], width: usize, height: usize) -> Vec<[f64; 3]> {
    check_sizes(x, y, width, height);
    let n = width * height;
    let norm = 1.0 / (3 * n) as f64;
    let mut out = vec![[0.0; 3]; n];
    for c in 0..3 {
        let xc = channel(x, c);
        let yc = channel(y, c);
        let st = ssim_stats(&xc, &yc, width, height);
        let mut g_mx = vec![0.0; n];
        let mut g_exx = vec![0.0; n];
        let mut g_exy = vec![0.0; n];
        for p in 0..n {
            let (_, a, b, d) =
                ssim_pixel(st.mu_x[p], st.mu_y[p], st.e_xx[p], st.e_yy[p], st.e_xy[p]);
            g_mx[p] = a;
            g_exx[p] = b;
            g_exy[p] = d;
        }
        // Adjoint of the (self-adjoint) blur.
        let b_mx = blur(&g_mx, width, height);
        let b_exx = blur(&g_exx, width, height);
        let b_exy = blur(&g_exy, width, height);
        for p in 0..n {
            out[p][c] = norm * (b_mx[p] + 2.0 * xc[p] * b_exx[p] + yc[p] * b_exy[p]);
        }
    }
    out
}

/// Mean over all pixels and channels of `|x − y|`.
pub fn l1_loss(x: &[[f64; 3]], y: &[[f64; 3]]) -> f64 {
    assert_eq!(x.len(), y.len(), "image size mismatch");
    if x.is_empty() {
        return 0.0;
    }
    let s: f64 = x
        .iter()
        .zip(y)
        .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).abs()).sum::<f64>())
        .sum();
    s / (3 * x.len()) as f64
}

/// Mean of `|D − D*|` over pixels with `D* > 0`; 0 when there are none.
pub fn depth_l1(depth: &[f64], target: &[f64]) -> f64 {
    assert_eq!(depth.len(), target.len(), "depth size mismatch");
    let mut s = 0.0;
    let mut count = 0usize;
    for (d, t) in depth.iter().zip(target) {
        if *t > 0.0 {
            s += (d - t).abs();
            count += 1;
        }
    }
    if count == 0 {
        0.0
    } else {
        s / count as f64
    }
}

/// All loss terms: `total = w.l1·l1 + w.ssim·(1 − ssim) + w.depth·depth_l1`.
#[allow(clippy::too_many_arguments)]
pub fn loss_terms(
    x: &[[f64; 3]],
    y: &[[f64; 3]],
    depth: &[f64],
    target_depth: &[f64],
    width: usize,
    height: usize,
    w: LossWeights,
) -> LossTerms {
    let l1 = l1_loss(x, y);
    let s = ssim(x, y, width, height);
    let dl = depth_l1(depth, target_depth);
    LossTerms {
        l1,
        ssim: s,
        depth_l1: dl,
        total: w.l1 * l1 + w.ssim * (1.0 - s) + w.depth * dl,
    }
}

fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Analytic gradient of [`loss_terms`]`.total` with respect to `x` and `depth`
/// (`|·|'` taken as `sign`, 0 at 0).
#[allow(clippy::too_many_arguments)]
pub fn loss_gradients(
    x: &[[f64; 3]],
    y: &[[f64; 3]],
    depth: &[f64],
    target_depth: &[f64],
    width: usize,
    height: usize,
    w: LossWeights,
) -> LossGradients {
    check_sizes(x, y, width, height);
    assert_eq!(depth.len(), target_depth.len(), "depth size mismatch");
    let n = x.len();
    let l1_scale = if n == 0 { 0.0 } else { w.l1 / (3 * n) as f64 };
    let ds = ssim_gradient(x, y, width, height);
    let color = x
        .iter()
        .zip(y)
        .zip(&ds)
        .map(|((a, b), g)| std::array::from_fn(|c| l1_scale * sign(a[c] - b[c]) - w.ssim * g[c]))
        .collect();
    let valid = target_depth.iter().filter(|t| **t > 0.0).count();
    let d_scale = if valid == 0 {
        0.0
    } else {
        w.depth / valid as f64
    };
    let depth = depth
        .iter()
        .zip(target_depth)
        .map(|(d, t)| if *t > 0.0 { d_scale * sign(d - t) } else { 0.0 })
        .collect();
    LossGradients { color, depth }
}

/// Central finite-difference gradient of [`loss_terms`]`.total` (every value stepped by
/// `±eps·max(1, |v|)`); `O(pixels²)`, for small images only.
#[allow(clippy::too_many_arguments)]
pub fn loss_gradients_fd(
    x: &[[f64; 3]],
    y: &[[f64; 3]],
    depth: &[f64],
    target_depth: &[f64],
    width: usize,
    height: usize,
    w: LossWeights,
    eps: f64,
) -> LossGradients {
    let mut xw = x.to_vec();
    let mut dw = depth.to_vec();
    let mut color = vec![[0.0; 3]; x.len()];
    for p in 0..x.len() {
        for c in 0..3 {
            let x0 = xw[p][c];
            let h = eps * x0.abs().max(1.0);
            let (xp, xm) = (x0 + h, x0 - h);
            xw[p][c] = xp;
            let fp = loss_terms(&xw, y, &dw, target_depth, width, height, w).total;
            xw[p][c] = xm;
            let fm = loss_terms(&xw, y, &dw, target_depth, width, height, w).total;
            xw[p][c] = x0;
            color[p][c] = (fp - fm) / (xp - xm);
        }
    }
    let mut dgrad = vec![0.0; depth.len()];
    for p in 0..depth.len() {
        let d0 = dw[p];
        let h = eps * d0.abs().max(1.0);
        let (dp, dm) = (d0 + h, d0 - h);
        dw[p] = dp;
        let fp = loss_terms(&xw, y, &dw, target_depth, width, height, w).total;
        dw[p] = dm;
        let fm = loss_terms(&xw, y, &dw, target_depth, width, height, w).total;
        dw[p] = d0;
        dgrad[p] = (fp - fm) / (dp - dm);
    }
    LossGradients {
        color,
        depth: dgrad,
    }
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A tiny deterministic generator (xorshift64*) for test data.
    struct Rng(u64);
    impl Rng {
        fn next_f64(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.next_f64()
        }
    }

    fn logit(o: f64) -> f64 {
        (o / (1.0 - o)).ln()
    }

    const ID_Q: [f64; 4] = [0.0, 0.0, 0.0, 1.0];

    fn cam(w: u32, h: u32) -> PinholeIntrinsics {
        PinholeIntrinsics::new(20.0, 22.0, w as f64 / 2.0, h as f64 / 2.0, w, h)
    }

    /// World point that projects onto pixel centre (i, j) at depth z for the identity pose.
    fn at_pixel(k: &PinholeIntrinsics, i: u32, j: u32, z: f64) -> [f64; 3] {
        [
            (i as f64 + 0.5 - k.cx) / k.fx * z,
            (j as f64 + 0.5 - k.cy) / k.fy * z,
            z,
        ]
    }

    fn one(mean: [f64; 3], log_scale: f64, color: [f64; 3], opacity: f64) -> RefGaussians {
        let mut g = RefGaussians::default();
        g.push(mean, [log_scale; 3], ID_Q, color, logit(opacity));
        g
    }

    fn assert_close(a: f64, b: f64, tol: f64, what: &str) {
        assert!(
            (a - b).abs() <= tol * (1.0 + a.abs().max(b.abs())),
            "{what}: {a} vs {b}"
        );
    }

    #[test]
    fn isolated_gaussian_peak() {
        let k = cam(16, 12);
        let bg = [0.0; 3];
        let g = one(at_pixel(&k, 7, 5, 2.0), -3.0, [0.2, 0.5, 0.9], 0.8);
        let img = render(&g, &Se3::IDENTITY, &k, bg);
        let p = img.index(7, 5);
        assert_close(img.color[p][0], 0.2 * 0.8, 1e-12, "r");
        assert_close(img.color[p][1], 0.5 * 0.8, 1e-12, "g");
        assert_close(img.color[p][2], 0.9 * 0.8, 1e-12, "b");
        assert_close(img.depth[p], 2.0 * 0.8, 1e-12, "depth");
        assert_close(img.alpha[p], 0.8, 1e-12, "alpha");
        assert_close(img.transmittance[p], 0.2, 1e-12, "T");
        // Neighbouring pixel: the Gaussian falls off as exp(-power).
        let pr = project_one(&g, 0, &Se3::IDENTITY, &k).unwrap();
        let q = img.index(8, 5);
        let expected = 0.8 * (-0.5 * pr.conic[0]).exp();
        assert_close(img.alpha[q], expected, 1e-12, "neighbour alpha");
        // Background fills the rest: colour = c·α + (1 − α)·bg.
        let bg = [0.1, 0.3, 0.7];
        let img = render(&g, &Se3::IDENTITY, &k, bg);
        assert_close(img.color[p][2], 0.9 * 0.8 + 0.2 * 0.7, 1e-12, "with bg");
        assert_close(img.color[img.index(0, 0)][1], 0.3, 1e-12, "far pixel is bg");
        assert!(!img.near_cutoff[p]);
        // A per-pixel background (the far field's backdrop) is composited pixel by pixel.
        let per_pixel: Vec<[f64; 3]> = (0..img.num_pixels())
            .map(|i| [0.1, 0.3, i as f64 / 1000.0])
            .collect();
        let img = render(&g, &Se3::IDENTITY, &k, per_pixel.as_slice());
        let b = per_pixel[p][2];
        assert_close(img.color[p][2], 0.9 * 0.8 + 0.2 * b, 1e-12, "per-pixel bg");
        let q = img.index(0, 0);
        assert_close(
            img.color[q][2],
            per_pixel[q][2],
            1e-12,
            "far pixel is its bg",
        );
    }

    #[test]
    fn alpha_is_capped() {
        let k = cam(8, 8);
        let g = one(at_pixel(&k, 4, 4, 1.0), -2.0, [1.0; 3], 0.999);
        let img = render(&g, &Se3::IDENTITY, &k, [0.0; 3]);
        assert_close(img.alpha[img.index(4, 4)], ALPHA_MAX, 1e-12, "cap");
    }

    #[test]
    fn projection_matches_formulas() {
        let k = cam(16, 12);
        let mut g = RefGaussians::default();
        g.push(
            [0.1, -0.2, 3.0],
            [-1.0, -1.5, -2.0],
            [0.3, -0.1, 0.2, 0.9],
            [1.0; 3],
            0.5,
        );
        let t = Se3::exp([0.05, -0.02, 0.1, 0.03, 0.02, -0.04]);
        let p = project_one(&g, 0, &t, &k).unwrap();
        let pc = t.transform_point(DVec3::from_array(g.means[0]));
        assert_close(p.mean2d[0], k.fx * pc.x / pc.z + k.cx, 1e-14, "u");
        assert_close(p.mean2d[1], k.fy * pc.y / pc.z + k.cy, 1e-14, "v");
        assert_close(p.depth, pc.z, 1e-14, "z");
        // Conic is the inverse of cov2d.
        let [a, b, c] = p.conic;
        let [s00, s01, s11] = p.cov2d;
        assert_close(a * s00 + b * s01, 1.0, 1e-12, "inv00");
        assert_close(a * s01 + b * s11, 0.0, 1e-12, "inv01");
        assert_close(b * s01 + c * s11, 1.0, 1e-12, "inv11");
        // Quaternion normalisation: a scaled quaternion projects identically.
        let mut g2 = g.clone();
        g2.quats[0] = g.quats[0].map(|v| v * 3.7);
        let p2 = project_one(&g2, 0, &t, &k).unwrap();
        for m in 0..3 {
            assert_close(p.cov2d[m], p2.cov2d[m], 1e-12, "scaled quat");
        }
        // Quaternion convention matches glam's.
        let q = g.quats[0];
        let r = quat_to_rotation(q).unwrap();
        let gq = glam::DMat3::from_quat(DQuat::from_xyzw(q[0], q[1], q[2], q[3]).normalize());
        for (i, row) in r.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert_close(*v, gq.col(j)[i], 1e-14, "rotation");
            }
        }
        // Extent: just beyond it on the x axis the Gaussian is below the 1/255 cut.
        let o = sigmoid(0.5);
        assert_close(
            p.extent[0],
            (2.0 * (255.0 * o).ln() * s00).sqrt(),
            1e-14,
            "ext",
        );
        let dx = p.extent[0] * 1.001;
        let dy = -b * dx / c; // minimises power for this dx
        let power = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy;
        assert!(o * (-power).exp() < ALPHA_MIN);
        assert!(!p.near_threshold && p.clamped == [false, false]);
    }

    #[test]
    fn jacobian_clamp_uses_clamped_uc() {
        let k = cam(16, 12);
        // x/z = 2 far beyond limx = 1.3·8/20 = 0.52.
        let mut g = RefGaussians::default();
        g.push([4.0, 0.0, 2.0], [-1.0, -2.0, -1.5], ID_Q, [1.0; 3], 0.0);
        let p = project_one(&g, 0, &Se3::IDENTITY, &k).unwrap();
        assert_eq!(p.clamped, [true, false]);
        let z = 2.0;
        let uc = 1.3 * 8.0 / 20.0;
        let (sx, sz) = ((-1.0f64).exp(), (-1.5f64).exp());
        let j00 = k.fx / z;
        let j02 = -k.fx * uc / z;
        let expected = j00 * j00 * sx * sx + j02 * j02 * sz * sz + DILATION;
        assert_close(p.cov2d[0], expected, 1e-12, "clamped cov");
        assert_close(p.mean2d[0], k.fx * 2.0 + k.cx, 1e-12, "unclamped mean");
    }

    #[test]
    fn culled_gaussians_contribute_nothing() {
        let k = cam(12, 10);
        let bg = [0.25, 0.5, 0.75];
        let good = at_pixel(&k, 6, 5, 2.0);
        let mut cases: Vec<(&str, RefGaussians)> = vec![
            ("behind", one([0.0, 0.0, -2.0], -1.0, [1.0; 3], 0.9)),
            ("near plane", one([0.0, 0.0, 0.005], -5.0, [1.0; 3], 0.9)),
            ("opacity 0", one(good, -1.0, [1.0; 3], 0.0)),
            ("opacity 1/255", one(good, -1.0, [1.0; 3], 0.9 / 255.0)),
            ("NaN mean", one([f64::NAN, 0.0, 2.0], -1.0, [1.0; 3], 0.9)),
            ("NaN scale", one(good, f64::NAN, [1.0; 3], 0.9)),
            ("inf scale", one(good, f64::INFINITY, [1.0; 3], 0.9)),
            ("NaN colour", one(good, -1.0, [f64::NAN, 0.0, 0.0], 0.9)),
        ];
        let mut zq = one(good, -1.0, [1.0; 3], 0.9);
        zq.quats[0] = [0.0; 4];
        cases.push(("zero quat", zq));
        let mut nq = one(good, -1.0, [1.0; 3], 0.9);
        nq.quats[0][2] = f64::NAN;
        cases.push(("NaN quat", nq));
        let mut nl = one(good, -1.0, [1.0; 3], 0.9);
        nl.opacity_logits[0] = f64::NAN;
        cases.push(("NaN logit", nl));
        for (name, g) in &cases {
            assert!(project(g, &Se3::IDENTITY, &k)[0].is_none(), "{name}");
            let img = render(g, &Se3::IDENTITY, &k, bg);
            for p in 0..img.num_pixels() {
                assert_eq!(img.color[p], bg, "{name}");
                assert_eq!(img.depth[p], 0.0, "{name}");
                assert_eq!(img.alpha[p], 0.0, "{name}");
                assert_eq!(img.transmittance[p], 1.0, "{name}");
            }
        }
        // Just in front of the near plane is visible.
        let g = one([0.0, 0.0, 0.02], -6.0, [1.0; 3], 0.9);
        assert!(project_one(&g, 0, &Se3::IDENTITY, &k).is_some());
        // A non-finite pose culls everything.
        let g = one(good, -1.0, [1.0; 3], 0.9);
        let bad = Se3 {
            rotation: DQuat::IDENTITY,
            translation: DVec3::new(f64::NAN, 0.0, 0.0),
        };
        assert!(project_one(&g, 0, &bad, &k).is_none());
        // Near-threshold flags.
        let flags = projection_near_threshold(
            &one([0.0, 0.0, 0.01 * (1.0 + 1e-6)], -6.0, [1.0; 3], 0.9),
            &Se3::IDENTITY,
            &k,
        );
        assert_eq!(flags, vec![true]);
    }

    #[test]
    fn front_occludes_back() {
        let k = cam(10, 10);
        let mut g = RefGaussians::default();
        // Back (green) first in index order, front (red) second.
        g.push(
            at_pixel(&k, 5, 5, 3.0),
            [-1.5; 3],
            ID_Q,
            [0.0, 1.0, 0.0],
            logit(0.9),
        );
        g.push(
            at_pixel(&k, 5, 5, 1.0),
            [-3.0; 3],
            ID_Q,
            [1.0, 0.0, 0.0],
            logit(0.9),
        );
        let img = render(&g, &Se3::IDENTITY, &k, [0.0; 3]);
        let p = img.index(5, 5);
        assert_close(img.color[p][0], 0.9, 1e-12, "front red");
        assert_close(img.color[p][1], 0.1 * 0.9, 1e-12, "back green");
        assert_close(img.depth[p], 0.9 * 1.0 + 0.09 * 3.0, 1e-12, "depth");
        assert_close(img.transmittance[p], 0.01, 1e-12, "T");
    }

    #[test]
    fn equal_depth_lower_index_first() {
        let k = cam(10, 10);
        let mut g = RefGaussians::default();
        let m = at_pixel(&k, 5, 5, 2.0);
        g.push(m, [-2.0; 3], ID_Q, [1.0, 0.0, 0.0], logit(0.5));
        g.push(m, [-2.0; 3], ID_Q, [0.0, 1.0, 0.0], logit(0.5));
        let img = render(&g, &Se3::IDENTITY, &k, [0.0; 3]);
        let p = img.index(5, 5);
        assert_close(img.color[p][0], 0.5, 1e-12, "first");
        assert_close(img.color[p][1], 0.25, 1e-12, "second");
    }

    #[test]
    fn transmittance_stop_rule() {
        let k = cam(10, 10);
        let stack = |alphas: &[f64]| {
            let mut g = RefGaussians::default();
            for (n, a) in alphas.iter().enumerate() {
                let mut c = [0.0; 3];
                c[n % 3] = 1.0;
                g.push(
                    at_pixel(&k, 5, 5, 1.0 + n as f64),
                    [-2.0; 3],
                    ID_Q,
                    c,
                    logit(*a),
                );
            }
            let img = render(&g, &Se3::IDENTITY, &k, [0.0; 3]);
            let p = img.index(5, 5);
            (img.color[p], img.transmittance[p], img.near_cutoff[p])
        };
        // 0.99 (capped), 0.9 → T = 1e-3; then 0.95 would give 5e-5 < 1e-4: stop, and the
        // fourth Gaussian (whatever its alpha) is not reached either.
        let (c, t, near) = stack(&[0.995, 0.9, 0.95, 0.5]);
        assert_close(c[0], 0.99, 1e-12, "first");
        assert_close(c[1], 0.9 * 0.01, 1e-12, "second");
        assert_eq!(c[2], 0.0, "third excluded");
        assert_close(t, 1e-3, 1e-12, "T");
        assert!(!near);
        // 0.85 gives 1.5e-4 >= 1e-4: included.
        let (c, t, _) = stack(&[0.995, 0.9, 0.85]);
        assert_close(c[2], 0.85 * 1e-3, 1e-12, "third included");
        assert_close(t, 1.5e-4, 1e-12, "T");
        // Stopping exactly at the threshold is flagged.
        let (_, _, near) = stack(&[0.995, 0.9, 0.9]);
        assert!(near);
    }

    #[test]
    fn near_cutoff_flags_alpha_threshold() {
        let k = cam(10, 10);
        // Opacity exactly 1/255·(1 + 1e-6) at the centre: the raw alpha sits at the cut.
        let g = one(
            at_pixel(&k, 5, 5, 2.0),
            -2.0,
            [1.0; 3],
            (1.0 + 1e-6) / 255.0 * 1.0,
        );
        // 255·o > 1, so it is visible, and the centre pixel is flagged.
        assert!(project_one(&g, 0, &Se3::IDENTITY, &k).is_some());
        let img = render(&g, &Se3::IDENTITY, &k, [0.0; 3]);
        assert!(img.near_cutoff[img.index(5, 5)]);
        assert!(!img.near_cutoff[img.index(0, 0)]);
    }

    #[test]
    fn central_difference_of_quadratic() {
        let f = |x: f64| 3.0 * x * x - 2.0 * x + 1.0;
        for x in [-5.0, 0.0, 0.7, 123.0] {
            let d = central_difference(f, x, DEFAULT_FD_EPS);
            assert_close(d, 6.0 * x - 2.0, 1e-7, "quadratic");
        }
    }

    /// A small random scene in front of a slightly rotated camera.
    fn scene(n: usize, seed: u64) -> (RefGaussians, Se3, PinholeIntrinsics) {
        let k = cam(14, 12);
        let mut r = Rng(seed);
        let mut g = RefGaussians::default();
        for _ in 0..n {
            let z = r.range(1.5, 3.0);
            g.push(
                [r.range(-0.4, 0.4) * z, r.range(-0.3, 0.3) * z, z],
                [
                    r.range(-2.8, -2.0),
                    r.range(-2.8, -2.0),
                    r.range(-2.8, -2.0),
                ],
                [
                    r.range(-0.5, 0.5),
                    r.range(-0.5, 0.5),
                    r.range(-0.5, 0.5),
                    1.0,
                ],
                [r.range(0.0, 1.0), r.range(0.0, 1.0), r.range(0.0, 1.0)],
                r.range(-1.0, 2.0),
            );
        }
        let t = Se3::exp([0.02, -0.03, 0.05, 0.03, -0.02, 0.01]);
        (g, t, k)
    }

    fn weights(img: &RefImage, seed: u64) -> (Vec<[f64; 3]>, Vec<f64>) {
        let mut r = Rng(seed);
        let mut vc = Vec::new();
        let mut vd = Vec::new();
        for p in 0..img.num_pixels() {
            let keep = if img.near_cutoff[p] { 0.0 } else { 1.0 };
            vc.push([0; 3].map(|_| keep * r.range(-1.0, 1.0)));
            vd.push(keep * r.range(-1.0, 1.0));
        }
        (vc, vd)
    }

    #[test]
    fn fd_gradients_consistency() {
        let (g, t, k) = scene(4, 7);
        let bg = [0.1, 0.2, 0.3];
        let img = render(&g, &t, &k, bg);
        assert!(img.alpha.iter().any(|a| *a > 0.3), "scene is visible");
        let (vc, vd) = weights(&img, 11);
        let exposure = Some((0.2, -0.05));
        let grad = fd_gradients(&g, &t, &k, bg, &vc, &vd, exposure, DEFAULT_FD_EPS);

        // Exposure: dL/db = Σ v_color, dL/da = Σ v·exp(a)·C.
        let sum_v: f64 = vc.iter().map(|v| v[0] + v[1] + v[2]).sum();
        assert_close(grad.exposure_b, sum_v, 1e-7, "dL/db");
        let da: f64 = vc
            .iter()
            .zip(&img.color)
            .map(|(v, c)| 0.2f64.exp() * (v[0] * c[0] + v[1] * c[1] + v[2] * c[2]))
            .sum();
        assert_close(grad.exposure_a, da, 1e-7, "dL/da");

        // Colour is linear: compare with the exact difference of two renders.
        let mut g1 = g.clone();
        g1.colors[2][1] += 1.0;
        let l0 = objective(&g, &t, &k, bg, &vc, &vd, exposure);
        let l1 = objective(&g1, &t, &k, bg, &vc, &vd, exposure);
        assert_close(grad.colors[2][1], l1 - l0, 1e-7, "dL/dc");

        // Normalised quaternions: dL/dq ⟂ q.
        for i in 0..g.len() {
            let d: f64 = (0..4).map(|m| grad.quats[i][m] * g.quats[i][m]).sum();
            let scale: f64 = grad.quats[i].iter().map(|v| v.abs()).sum::<f64>() + 1e-6;
            assert!(d.abs() < 1e-5 * scale, "quat {i}: {d}");
        }

        // Translation: p_c = R μ + t, so dL/dρ = R · Σᵢ dL/dμᵢ.
        let r = pose_rotation(&t);
        for row in 0..3 {
            let want: f64 = (0..3)
                .map(|c| r[row][c] * grad.means.iter().map(|m| m[c]).sum::<f64>())
                .sum();
            assert_close(grad.pose[row], want, 1e-5, "dL/dρ");
        }

        // Rotation: left-rotating the camera by θ equals moving every Gaussian by
        // μ ← Wᵀ R_θ (W μ + t) − Wᵀ t and q ← q_δ ⊗ q with q_δ the rotation about Wᵀ θ, so
        // dL/dθ_k = Σᵢ dL/dμᵢ · Wᵀ(e_k × p_c) + dL/dqᵢ · ((½a, 0) ⊗ qᵢ), a = Wᵀ e_k.
        for axis in 0..3 {
            let mut e = DVec3::ZERO;
            e[axis] = 1.0;
            let rt = glam::DMat3::from_quat(t.rotation).transpose();
            let a = rt * e;
            let mut want = 0.0;
            for i in 0..g.len() {
                let pc = t.transform_point(DVec3::from_array(g.means[i]));
                let dmu = rt * e.cross(pc);
                want += (0..3).map(|m| grad.means[i][m] * dmu[m]).sum::<f64>();
                let q = g.quats[i];
                let qv = DVec3::new(q[0], q[1], q[2]);
                let dv = 0.5 * (q[3] * a + a.cross(qv));
                let dw = -0.5 * a.dot(qv);
                want += grad.quats[i][0] * dv.x
                    + grad.quats[i][1] * dv.y
                    + grad.quats[i][2] * dv.z
                    + grad.quats[i][3] * dw;
            }
            assert_close(grad.pose[3 + axis], want, 1e-5, "dL/dθ");
        }

        // Without exposure the objective is the same as at (0, 0).
        let grad0 = fd_gradients(&g, &t, &k, bg, &vc, &vd, None, DEFAULT_FD_EPS);
        let sum_vc: f64 = vc
            .iter()
            .zip(&img.color)
            .map(|(v, c)| v[0] * c[0] + v[1] * c[1] + v[2] * c[2])
            .sum();
        assert_close(grad0.exposure_a, sum_vc, 1e-7, "dL/da at 0");
        assert_close(grad0.exposure_b, sum_v, 1e-7, "dL/db at 0");
    }

    #[test]
    fn fd_opacity_matches_analytic_for_single_gaussian() {
        // One Gaussian, away from the cap: C = c·α + (1 − α)·bg with α = o·g(px),
        // so dC/dlogit = (c − bg)·α·(1 − o).
        let k = cam(10, 10);
        let o = 0.6;
        let g = one(at_pixel(&k, 5, 5, 2.0), -2.5, [0.9, 0.4, 0.1], o);
        let bg = [0.2, 0.2, 0.2];
        let img = render(&g, &Se3::IDENTITY, &k, bg);
        let (vc, _) = weights(&img, 3);
        let grad = fd_gradients(&g, &Se3::IDENTITY, &k, bg, &vc, &[], None, DEFAULT_FD_EPS);
        let mut want = 0.0;
        for (v, a) in vc.iter().zip(&img.alpha) {
            for ch in 0..3 {
                want += v[ch] * (g.colors[0][ch] - bg[ch]) * a * (1.0 - o);
            }
        }
        assert_close(grad.opacity_logits[0], want, 1e-7, "dL/dlogit");
    }

    fn random_image(r: &mut Rng, n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| [r.next_f64(), r.next_f64(), r.next_f64()])
            .collect()
    }

    #[test]
    fn ssim_identical_is_one_and_loss_zero() {
        let mut r = Rng(5);
        let (w, h) = (13, 9);
        let x = random_image(&mut r, w * h);
        assert_close(ssim(&x, &x, w, h), 1.0, 1e-12, "ssim");
        let d: Vec<f64> = (0..w * h).map(|p| 1.0 + p as f64 * 0.01).collect();
        let weights = LossWeights {
            l1: 0.8,
            ssim: 0.2,
            depth: 0.5,
        };
        let t = loss_terms(&x, &x, &d, &d, w, h, weights);
        assert_eq!(t.l1, 0.0);
        assert_eq!(t.depth_l1, 0.0);
        assert!(t.total.abs() < 1e-12, "{}", t.total);
        // Different images: ssim < 1.
        let y = random_image(&mut r, w * h);
        assert!(ssim(&x, &y, w, h) < 0.9);
    }

    #[test]
    fn ssim_window_and_padding() {
        let w = ssim_window();
        assert_close(w.iter().sum::<f64>(), 1.0, 1e-15, "sum");
        assert_close(w[5] / w[4], (1.0f64 / (2.0 * 2.25)).exp(), 1e-14, "shape");
        // Zero padding: a constant image blurs to less than itself at the border.
        let b = blur(&[1.0; 12 * 12], 12, 12);
        let half: f64 = w[5..].iter().sum();
        assert_close(b[6 * 12 + 6], 1.0, 1e-12, "interior");
        assert_close(b[6 * 12], half, 1e-12, "left edge");
        assert_close(b[6 * 12 + 7], 1.0 - w[10], 1e-12, "one tap out");
        assert_close(b[0], half * half, 1e-12, "corner");
    }

    #[test]
    fn l1_and_depth_l1_values() {
        let x = vec![[0.0, 0.5, 1.0], [1.0, 1.0, 1.0]];
        let y = vec![[0.5, 0.5, 0.0], [1.0, 0.0, 1.0]];
        assert_close(l1_loss(&x, &y), 2.5 / 6.0, 1e-15, "l1");
        assert_close(
            depth_l1(&[1.0, 2.0, 3.0], &[0.0, 2.5, 1.0]),
            1.25,
            1e-15,
            "depth",
        );
        assert_eq!(depth_l1(&[1.0, 2.0], &[0.0, -1.0]), 0.0);
    }

    #[test]
    fn loss_gradients_match_fd() {
        let mut r = Rng(9);
        let (w, h) = (7, 6);
        let x = random_image(&mut r, w * h);
        let y = random_image(&mut r, w * h);
        let d: Vec<f64> = (0..w * h).map(|_| r.range(0.5, 3.0)).collect();
        let dt: Vec<f64> = (0..w * h)
            .map(|p| if p % 5 == 0 { 0.0 } else { r.range(0.5, 3.0) })
            .collect();
        let weights = LossWeights {
            l1: 0.8,
            ssim: 0.2,
            depth: 0.3,
        };
        let a = loss_gradients(&x, &y, &d, &dt, w, h, weights);
        let f = loss_gradients_fd(&x, &y, &d, &dt, w, h, weights, DEFAULT_FD_EPS);
        for p in 0..w * h {
            for c in 0..3 {
                assert!(
                    (a.color[p][c] - f.color[p][c]).abs() < 1e-8,
                    "colour {p} {c}: {} vs {}",
                    a.color[p][c],
                    f.color[p][c]
                );
            }
            assert!((a.depth[p] - f.depth[p]).abs() < 1e-8, "depth {p}");
        }
        // SSIM alone, on smooth images (no L1 kinks involved).
        let only_ssim = LossWeights {
            l1: 0.0,
            ssim: 1.0,
            depth: 0.0,
        };
        let ga = ssim_gradient(&x, &y, w, h);
        let gf = loss_gradients_fd(&x, &y, &d, &dt, w, h, only_ssim, DEFAULT_FD_EPS);
        for p in 0..w * h {
            for c in 0..3 {
                assert!((-ga[p][c] - gf.color[p][c]).abs() < 1e-8, "ssim {p} {c}");
            }
        }
    }
}
