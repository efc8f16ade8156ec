//! Sparse bundle adjustment of a monocular window's keyframe poses on corners tracked between
//! its keyframes, before the keyframes expand the map.
//!
//! Why: a geometric prior's per-keyframe pose errors (the reference prior's 2 cm / 1°, VGGT's
//! of that order) are more than the photometric refinement corrects at a CPU working size.
//! Against a map whose depth carries the prior's distortion, it trades rotation for translation
//! along the valley where two views look alike (BENCHMARKS.md, monocular, "what limits the
//! keyframe ATE ratio"), and a keyframe expanded at a wrong pose spawns Gaussians that hold it
//! there. Corners tracked between keyframes constrain their relative poses by parallax alone,
//! with a free depth per corner: the prior's depth enters only as a weak per-point prior, which
//! sets the window's scale (averaged over every corner of every keyframe) and nothing else.
//!
//! Model: Shi–Tomasi corners of each keyframe with a prior depth, tracked by pyramidal
//! Lucas–Kanade (forward–backward checked) into the keyframes at most `max_gap` away. Each
//! corner is a point hosted by its keyframe, parametrised by its inverse depth along the host
//! pixel's ray. The cost is
//! `Σ huber(‖π(T_j T_h⁻¹ X_h(ρ)) − u_j‖) + Σ ((ρ − ρ̂)/(σ_d ρ̂))² + Σ ‖log(T T̂⁻¹)‖²_Σ`,
//! the last term the prior's pose with a weak weight (it only holds keyframes few corners see).
//! Levenberg–Marquardt on the reduced camera system: the points' inverse depths are eliminated
//! by a scalar Schur complement each. Fixed keyframes (the shared one, already refined) hold
//! the gauge. A second solve drops observations farther than `outlier_px` from the first's.

use glam::{DMat3, DVec2, DVec3};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::flow::{lk_track_pyramids, CornerParams, LkParams, Pyramid};
use crate::image::{DepthImage, GrayImage};

/// Settings of [`adjust_window`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct BundleParams {
    /// Corners per keyframe (at most 300: a 160 × 120 keyframe has about that many 8 px apart).
    pub corners: CornerParams,
    /// Lucas–Kanade with a 9 px window (the flow rule's 21 px at 160 × 120 spans depth edges,
    /// whose sides move apart with the baseline: on the embedded sample, frames 8 apart, the
    /// median residual at the reference poses drops from 0.90 to 0.52 px).
    pub lk: LkParams,
    /// Keyframes at most this many apart in the window are tracked into each other (4:
    /// Lucas–Kanade's four levels follow about 4 keyframe displacements of 50 px at 640 px).
    pub max_gap: usize,
    /// Reprojection error where the Huber loss turns linear, px (1).
    pub huber_px: f64,
    /// Standard deviation of a point's inverse depth around the prior's, relative (0.1: the
    /// reference prior's 5 % smooth distortion plus 2.5 % per-pixel noise, with margin).
    pub depth_sigma: f64,
    /// Standard deviation of a keyframe's position around the prior's, as a fraction of its
    /// median prior depth (0.05: weak; the corners decide where they see the keyframe).
    pub pose_sigma_translation: f64,
    /// Standard deviation of a keyframe's rotation around the prior's, degrees (3: weak).
    pub pose_sigma_rotation_deg: f64,
    /// Levenberg–Marquardt iterations per solve (30).
    pub iterations: usize,
    /// Observations farther than this from their projection after the first solve are dropped
    /// for the second, px (3).
    pub outlier_px: f64,
    /// A keyframe seen by fewer observations keeps its prior pose (20).
    pub min_observations: usize,
}

impl Default for BundleParams {
    fn default() -> Self {
        Self {
            corners: CornerParams {
                max_corners: 300,
                ..CornerParams::default()
            },
            lk: LkParams {
                window: 9,
                ..LkParams::default()
            },
            max_gap: 4,
            huber_px: 1.0,
            depth_sigma: 0.1,
            pose_sigma_translation: 0.05,
            pose_sigma_rotation_deg: 3.0,
            iterations: 30,
            outlier_px: 3.0,
            min_observations: 20,
        }
    }
}

/// One keyframe of the window.
pub struct BundleKeyframe<'a> {
    pub gray: &'a GrayImage,
    /// The prior's depth in the window's scale (0: none); corners without one are not used.
    pub depth: &'a DepthImage,
    /// World → camera, the prior's (the starting point and the pose prior).
    pub t_cw: Se3,
    /// Held where it is (keyframes already refined: the gauge).
    pub fixed: bool,
    /// The frames between this keyframe and the next, in order. When given, this keyframe's
    /// corners are tracked frame to frame through them into the later keyframes (small
    /// displacements, so far more of them survive and their error stays sub-pixel), instead
    /// of in one jump into every keyframe within `max_gap`.
    pub between: &'a [GrayImage],
}

/// What [`adjust_window`] did.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct BundleReport {
    pub points: usize,
    pub observations: usize,
    /// RMS reprojection error over the kept observations at the prior's poses and depths, and
    /// after the adjustment, px.
    pub rms_before_px: f64,
    pub rms_after_px: f64,
    /// Keyframes that moved (not fixed, seen enough).
    pub adjusted: usize,
}

/// A point hosted by keyframe `host`: `X_host = ray / inv_depth`.
#[derive(Clone, Debug)]
struct Point {
    host: usize,
    ray: DVec3,
    inv_depth: f64,
    prior: f64,
}

#[derive(Clone, Copy, Debug)]
struct Observation {
    point: usize,
    cam: usize,
    uv: DVec2,
}

/// The adjustment problem: cameras, points, observations and priors.
#[derive(Clone)]
struct Problem {
    k: PinholeIntrinsics,
    poses: Vec<Se3>,
    priors: Vec<Se3>,
    /// Index of each camera's 6 variables, `None` when it is held.
    var: Vec<Option<usize>>,
    /// Inverse standard deviations of the pose prior per camera: translation, rotation.
    pose_weight: Vec<(f64, f64)>,
    points: Vec<Point>,
    obs: Vec<Observation>,
    huber: f64,
    depth_sigma: f64,
}

/// A residual and its Jacobians: w.r.t. the point's inverse depth, the host's and the observing
/// camera's left-multiplied pose increments `[ρ; θ]` (as [`Se3::exp`]).
struct Linearized {
    r: DVec2,
    j_inv_depth: DVec2,
    j_host: [[f64; 6]; 2],
    j_cam: [[f64; 6]; 2],
}

fn skew_columns(v: DVec3) -> DMat3 {
    // [v]×, column-major.
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// `d x_c / d [ρ; θ]` for `x_c ↦ exp([ρ; θ]) x_c`, to first order: `[I | −[x_c]×]`, times the
/// 2 × 3 projection Jacobian `jp`.
fn times_increment(jp: &[DVec3; 2], m: DMat3, x: DVec3) -> [[f64; 6]; 2] {
    // Rows of jp · m · [I | −[x]×].
    let s = -skew_columns(x);
    let mut out = [[0.0; 6]; 2];
    for (row, j) in jp.iter().enumerate() {
        let a = m.transpose() * *j; // row vector jp·m as a column
        let b = s.transpose() * a; // (jp·m·(−[x]×)) as a column
        out[row] = [a.x, a.y, a.z, b.x, b.y, b.z];
    }
    out
}

impl Problem {
    fn camera_point(&self, o: &Observation) -> (DVec3, DVec3, Se3) {
        let p = &self.points[o.point];
        let x_h = p.ray / p.inv_depth;
        let t_ch = self.poses[o.cam] * self.poses[p.host].inverse();
        (t_ch.transform_point(x_h), x_h, t_ch)
    }

    /// The observation's reprojection residual, `None` behind the camera.
    fn residual(&self, o: &Observation) -> Option<DVec2> {
        let (x_c, _, _) = self.camera_point(o);
        Some(self.k.project(x_c)? - o.uv)
    }

    fn linearize(&self, o: &Observation) -> Option<Linearized> {
        let p = &self.points[o.point];
        let (x_c, x_h, t_ch) = self.camera_point(o);
        if !(x_c.z > 1e-9) {
            return None;
        }
        let r = self.k.project(x_c)? - o.uv;
        let (fx, fy) = (self.k.fx, self.k.fy);
        let iz = 1.0 / x_c.z;
        let jp = [
            DVec3::new(fx * iz, 0.0, -fx * x_c.x * iz * iz),
            DVec3::new(0.0, fy * iz, -fy * x_c.y * iz * iz),
        ];
        let r_ch = t_ch.rotation_matrix();
        let dx_drho = r_ch * (-p.ray / (p.inv_depth * p.inv_depth));
        let j_cam = times_increment(&jp, DMat3::IDENTITY, x_c);
        let j_host = times_increment(&jp, -r_ch, x_h);
        Some(Linearized {
            r,
            j_inv_depth: DVec2::new(jp[0].dot(dx_drho), jp[1].dot(dx_drho)),
            j_host,
            j_cam,
        })
    }

    fn huber_cost(&self, s: f64) -> f64 {
        huber(s, self.huber)
    }

    fn pose_residual(&self, c: usize) -> [f64; 6] {
        (self.poses[c] * self.priors[c].inverse()).log()
    }

    fn cost(&self) -> f64 {
        // A point behind a camera costs as a far outlier would.
        let behind = self.huber_cost(1e3);
        let mut e: f64 = self
            .obs
            .iter()
            .map(|o| {
                self.residual(o)
                    .map_or(behind, |r| self.huber_cost(r.length()))
            })
            .sum();
        for p in &self.points {
            let d = (p.inv_depth - p.prior) / (self.depth_sigma * p.prior);
            e += huber(d.abs(), DEPTH_HUBER);
        }
        for c in 0..self.poses.len() {
            if self.var[c].is_some() {
                let (wt, wr) = self.pose_weight[c];
                let r = self.pose_residual(c);
                e += (0..3).map(|i| (r[i] * wt).powi(2)).sum::<f64>();
                e += (3..6).map(|i| (r[i] * wr).powi(2)).sum::<f64>();
            }
        }
        e
    }

    fn rms_px(&self) -> f64 {
        let (mut s, mut n) = (0.0, 0usize);
        for o in &self.obs {
            if let Some(r) = self.residual(o) {
                s += r.length_squared();
                n += 1;
            }
        }
        if n == 0 {
            0.0
        } else {
            (s / n as f64).sqrt()
        }
    }

    /// One damped Gauss–Newton step (the points eliminated); `None` when the reduced system is
    /// not positive definite. Returns the pose increments per variable block and the inverse
    /// depth increments.
    fn step(&self, lambda: f64) -> Option<(Vec<[f64; 6]>, Vec<f64>)> {
        let nv = self.var.iter().flatten().count();
        let n = 6 * nv;
        let mut s = vec![0.0; n * n];
        let mut g = vec![0.0; n];
        // Per point: damped H_pp, b_p and its coupling to the camera variables.
        let mut by_point: Vec<Vec<usize>> = vec![Vec::new(); self.points.len()];
        for (i, o) in self.obs.iter().enumerate() {
            by_point[o.point].push(i);
        }
        struct Elim {
            hpp: f64,
            bp: f64,
            coupling: Vec<(usize, [f64; 6])>,
        }
        let mut elims = Vec::with_capacity(self.points.len());
        let add_coupling = |list: &mut Vec<(usize, [f64; 6])>, v: usize, x: [f64; 6]| match list
            .iter_mut()
            .find(|(w, _)| *w == v)
        {
            Some((_, acc)) => acc.iter_mut().zip(x).for_each(|(a, b)| *a += b),
            None => list.push((v, x)),
        };
        for (pi, p) in self.points.iter().enumerate() {
            let sd = self.depth_sigma * p.prior;
            let wd = huber_weight(((p.inv_depth - p.prior) / sd).abs(), DEPTH_HUBER) / (sd * sd);
            let mut hpp = wd;
            let mut bp = wd * (p.inv_depth - p.prior);
            let mut coupling: Vec<(usize, [f64; 6])> = Vec::new();
            for &oi in &by_point[pi] {
                let o = &self.obs[oi];
                let Some(l) = self.linearize(o) else {
                    continue;
                };
                let w = huber_weight(l.r.length(), self.huber);
                let r = [l.r.x, l.r.y];
                let jr = [l.j_inv_depth.x, l.j_inv_depth.y];
                hpp += w * (jr[0] * jr[0] + jr[1] * jr[1]);
                bp += w * (jr[0] * r[0] + jr[1] * r[1]);
                let blocks = [(self.var[p.host], &l.j_host), (self.var[o.cam], &l.j_cam)];
                for (va, ja) in blocks.iter() {
                    let Some(va) = *va else { continue };
                    let mut hcp = [0.0; 6];
                    for a in 0..6 {
                        g[6 * va + a] += w * (ja[0][a] * r[0] + ja[1][a] * r[1]);
                        hcp[a] = w * (ja[0][a] * jr[0] + ja[1][a] * jr[1]);
                    }
                    add_coupling(&mut coupling, va, hcp);
                    for (vb, jb) in blocks.iter() {
                        let Some(vb) = *vb else { continue };
                        for a in 0..6 {
                            for b in 0..6 {
                                s[(6 * va + a) * n + 6 * vb + b] +=
                                    w * (ja[0][a] * jb[0][b] + ja[1][a] * jb[1][b]);
                            }
                        }
                    }
                }
            }
            elims.push(Elim { hpp, bp, coupling });
        }
        // Pose priors (Jacobian of log(T T̂⁻¹) w.r.t. a left increment ≈ identity near the prior).
        for (c, v) in self.var.iter().enumerate() {
            let Some(v) = *v else { continue };
            let (wt, wr) = self.pose_weight[c];
            let r = self.pose_residual(c);
            for a in 0..6 {
                let w = if a < 3 { wt * wt } else { wr * wr };
                s[(6 * v + a) * n + 6 * v + a] += w;
                g[6 * v + a] += w * r[a];
            }
        }
        // Marquardt damping of the camera block, then the Schur complement of the points.
        for i in 0..n {
            s[i * n + i] *= 1.0 + lambda;
        }
        for e in &mut elims {
            e.hpp *= 1.0 + lambda;
            let inv = 1.0 / e.hpp;
            for (va, xa) in &e.coupling {
                for a in 0..6 {
                    g[6 * va + a] -= xa[a] * e.bp * inv;
                    for (vb, xb) in &e.coupling {
                        for b in 0..6 {
                            s[(6 * va + a) * n + 6 * vb + b] -= xa[a] * xb[b] * inv;
                        }
                    }
                }
            }
        }
        let neg_g: Vec<f64> = g.iter().map(|x| -x).collect();
        let dc = cholesky_solve(&s, n, &neg_g)?;
        let dcam: Vec<[f64; 6]> = (0..nv)
            .map(|v| std::array::from_fn(|a| dc[6 * v + a]))
            .collect();
        let dp = elims
            .iter()
            .map(|e| {
                let mut rhs = -e.bp;
                for (v, x) in &e.coupling {
                    rhs -= (0..6).map(|a| x[a] * dc[6 * v + a]).sum::<f64>();
                }
                rhs / e.hpp
            })
            .collect();
        Some((dcam, dp))
    }

    fn apply(&mut self, dcam: &[[f64; 6]], dp: &[f64]) {
        for c in 0..self.poses.len() {
            if let Some(v) = self.var[c] {
                self.poses[c] = Se3::exp(dcam[v]) * self.poses[c];
            }
        }
        for (p, d) in self.points.iter_mut().zip(dp) {
            // Inverse depth stays positive (a point cannot pass behind its host).
            p.inv_depth = (p.inv_depth + d).max(0.05 * p.prior);
        }
    }

    /// Levenberg–Marquardt; returns the final cost.
    fn solve(&mut self, iterations: usize) -> f64 {
        let mut cost = self.cost();
        let mut lambda = 1e-4;
        for _ in 0..iterations {
            let Some((dcam, dp)) = self.step(lambda) else {
                lambda *= 10.0;
                continue;
            };
            let (poses, points) = (self.poses.clone(), self.points.clone());
            self.apply(&dcam, &dp);
            let new = self.cost();
            if new < cost {
                let gain = (cost - new) / cost.max(1e-300);
                cost = new;
                lambda = (lambda / 3.0).max(1e-9);
                if gain < 1e-9 {
                    break;
                }
            } else {
                self.poses = poses;
                self.points = points;
                lambda *= 4.0;
                if lambda > 1e8 {
                    break;
                }
            }
        }
        cost
    }
}

/// The Huber loss of a residual of norm `s`: `s²` up to `delta`, linear beyond.
fn huber(s: f64, delta: f64) -> f64 {
    if s <= delta {
        s * s
    } else {
        2.0 * delta * s - delta * delta
    }
}

/// IRLS weight of the Huber loss.
fn huber_weight(s: f64, delta: f64) -> f64 {
    if s <= delta {
        1.0
    } else {
        delta / s
    }
}

/// Where a point's depth prior turns linear, in standard deviations: corners sit on depth
/// edges, where a prior's (even a sensor's, resampled) depth belongs to either side, and a
/// quadratic prior would hold such a point at the wrong depth and pull the poses with it.
const DEPTH_HUBER: f64 = 2.0;

/// Cholesky solve of the dense symmetric `n × n` system `a x = b` (row-major); `None` when `a`
/// is not positive definite.
fn cholesky_solve(a: &[f64], n: usize, b: &[f64]) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if !(s > 0.0 && s.is_finite()) {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    let mut y = b.to_vec();
    for i in 0..n {
        let s = y[i] - (0..i).map(|k| l[i * n + k] * y[k]).sum::<f64>();
        y[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let s = y[i] - (i + 1..n).map(|k| l[k * n + i] * y[k]).sum::<f64>();
        y[i] = s / l[i * n + i];
    }
    Some(y)
}

fn median_depth(d: &DepthImage) -> Option<f64> {
    let mut z: Vec<f32> = d
        .data
        .iter()
        .copied()
        .filter(|z| z.is_finite() && *z > 0.0)
        .collect();
    if z.is_empty() {
        return None;
    }
    let mid = z.len() / 2;
    Some(f64::from(*z.select_nth_unstable_by(mid, f32::total_cmp).1))
}

/// Adjusts the poses of the window's keyframes that are not `fixed`. Returns every keyframe's
/// pose (the fixed ones and those too few corners see unchanged) and what was done; `None`
/// when nothing could be adjusted (no keyframe to move, or too few tracks).
pub fn adjust_window(
    keyframes: &[BundleKeyframe<'_>],
    k: &PinholeIntrinsics,
    params: &BundleParams,
) -> Option<(Vec<Se3>, BundleReport)> {
    Some(run(build(keyframes, k, params)?, params))
}

/// Moves the live tracks `cur` from `prev` into `next`.
fn advance(
    cur: &mut [Option<[f32; 2]>],
    prev: &Pyramid,
    next: &Pyramid,
    lk: &LkParams,
    inside: &dyn Fn(&[f32; 2]) -> bool,
) {
    let alive: Vec<usize> = (0..cur.len()).filter(|&i| cur[i].is_some()).collect();
    let at: Vec<[f32; 2]> = alive.iter().map(|&i| cur[i].unwrap()).collect();
    for (&i, q) in alive.iter().zip(lk_track_pyramids(prev, next, &at, lk)) {
        cur[i] = q.filter(|q| inside(q));
    }
}

/// The problem of [`adjust_window`]: corners with a prior depth, their tracks, the priors.
fn build(
    keyframes: &[BundleKeyframe<'_>],
    k: &PinholeIntrinsics,
    params: &BundleParams,
) -> Option<Problem> {
    let n = keyframes.len();
    if n < 2 || keyframes.iter().all(|f| f.fixed) {
        return None;
    }
    let lk = &params.lk;
    let pyramids: Vec<Pyramid> = keyframes
        .iter()
        .map(|f| Pyramid::new(f.gray, lk.max_level, lk.window))
        .collect();
    let (w, h) = (k.width as f32, k.height as f32);
    let mut points = Vec::new();
    let mut obs = Vec::new();
    for (hi, f) in keyframes.iter().enumerate() {
        let dw = f.depth.width as usize;
        let corners: Vec<([f32; 2], f64)> = params
            .corners
            .detect(f.gray)
            .into_iter()
            .filter_map(|c| {
                let z = f.depth.data[c[1] as usize * dw + c[0] as usize];
                (z.is_finite() && z > 0.0).then_some((c, f64::from(z)))
            })
            .collect();
        if corners.is_empty() {
            continue;
        }
        let at: Vec<[f32; 2]> = corners.iter().map(|c| c.0).collect();
        let first = points.len();
        for &(c, z) in &corners {
            // Corners are at integer pixels (OpenCV's convention), rays through pixel centres.
            let uv = DVec2::new(f64::from(c[0]) + 0.5, f64::from(c[1]) + 0.5);
            points.push(Point {
                host: hi,
                ray: k.unproject(uv, 1.0),
                inv_depth: 1.0 / z,
                prior: 1.0 / z,
            });
        }
        let inside =
            |q: &[f32; 2]| q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= w - 1.0 && q[1] <= h - 1.0;
        let mut observe = |j: usize, tracks: &[Option<[f32; 2]>]| {
            for (i, q) in tracks.iter().enumerate() {
                if let Some(q) = q.filter(inside) {
                    obs.push(Observation {
                        point: first + i,
                        cam: j,
                        uv: DVec2::new(f64::from(q[0]) + 0.5, f64::from(q[1]) + 0.5),
                    });
                }
            }
        };
        if f.between.is_empty() {
            for j in 0..n {
                if j == hi || j.abs_diff(hi) > params.max_gap || (f.fixed && keyframes[j].fixed) {
                    continue;
                }
                observe(j, &lk_track_pyramids(&pyramids[hi], &pyramids[j], &at, lk));
            }
        } else {
            // Frame to frame into the next `max_gap` keyframes; a lost track stays lost.
            let mut cur: Vec<Option<[f32; 2]>> = at.iter().copied().map(Some).collect();
            let mut prev = pyramids[hi].clone();
            for j in hi + 1..n.min(hi + 1 + params.max_gap) {
                for g in keyframes[j - 1].between {
                    let next = Pyramid::new(g, lk.max_level, lk.window);
                    advance(&mut cur, &prev, &next, lk, &inside);
                    prev = next;
                }
                advance(&mut cur, &prev, &pyramids[j], lk, &inside);
                prev = pyramids[j].clone();
                if !(f.fixed && keyframes[j].fixed) {
                    observe(j, &cur);
                }
            }
        }
    }
    // Keyframes seen too little keep the prior's pose.
    let mut seen = vec![0usize; n];
    for o in &obs {
        seen[o.cam] += 1;
        seen[points[o.point].host] += 1;
    }
    let mut var = vec![None; n];
    let mut nv = 0;
    for c in 0..n {
        if !keyframes[c].fixed && seen[c] >= params.min_observations {
            var[c] = Some(nv);
            nv += 1;
        }
    }
    if nv == 0 {
        return None;
    }
    let rot_w = 1.0 / params.pose_sigma_rotation_deg.to_radians();
    let pose_weight = keyframes
        .iter()
        .map(|f| {
            let z = median_depth(f.depth).unwrap_or(1.0);
            (1.0 / (params.pose_sigma_translation * z), rot_w)
        })
        .collect();
    let poses: Vec<Se3> = keyframes.iter().map(|f| f.t_cw).collect();
    Some(Problem {
        k: *k,
        priors: poses.clone(),
        poses,
        var,
        pose_weight,
        points,
        obs,
        huber: params.huber_px,
        depth_sigma: params.depth_sigma,
    })
}

/// Solves, drops the observations farther than `outlier_px` from the solution, and solves
/// again from the prior (the first solve may have been pulled by them).
fn run(mut problem: Problem, params: &BundleParams) -> (Vec<Se3>, BundleReport) {
    problem.solve(params.iterations);
    let kept: Vec<Observation> = problem
        .obs
        .iter()
        .filter(|o| {
            problem
                .residual(o)
                .is_some_and(|r| r.length() <= params.outlier_px)
        })
        .copied()
        .collect();
    problem.obs = kept;
    problem.poses = problem.priors.clone();
    for p in &mut problem.points {
        p.inv_depth = p.prior;
    }
    let rms_before_px = problem.rms_px();
    problem.solve(params.iterations);
    let observed: std::collections::HashSet<usize> = problem.obs.iter().map(|o| o.point).collect();
    let report = BundleReport {
        points: observed.len(),
        observations: problem.obs.len(),
        rms_before_px,
        rms_after_px: problem.rms_px(),
        adjusted: problem.var.iter().flatten().count(),
    };
    (problem.poses, report)
}

#[cfg(test)]
mod tests;
