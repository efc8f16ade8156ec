//! Sparse optical flow for keyframe selection (paper §III-B; the policy is `slam::keyframe`):
//! Shi–Tomasi corners, detected on the last keyframe, tracked into a frame with pyramidal
//! Lucas–Kanade. A frame becomes a keyframe when their mean displacement exceeds a threshold:
//! the reference code runs the test on the frame as read from disk (640×480 on TUM, larger on
//! Replica and Waymo) with a fixed 50 px; here the threshold is 50 px at 640 px width and
//! scales linearly with the width the flow runs at, so that it means the same motion on TUM.
//!
//! Conventions: intensities are `f32` (luma in [0, 1] from [`GrayImage::from_rgb8`]), pixel
//! centres sit at integer coordinates (OpenCV's convention), points are `[x, y]`. Filters repeat
//! the edge pixel outside an image; Lucas–Kanade windows leave outside pixels out instead.
//!
//! Reference values (the authors' `FrameTracker`, `vggt_slam/frame_overlap.py`):
//! `goodFeaturesToTrack(maxCorners 1000, qualityLevel 0.01, minDistance 8, blockSize 7)` on the
//! keyframe, `calcOpticalFlowPyrLK(winSize 21×21, maxLevel 3, 30 iterations / eps 0.01)` from the
//! keyframe into each frame; fewer than 10 corners or surviving tracks makes the frame a keyframe.
//! [`crate::slam::keyframe::FlowParams::default`] uses those values. OpenCV's `maxLevel 3`
//! means four pyramid levels (0..=3); [`LkParams::max_level`] keeps that meaning.
//!
//! One deliberate difference: a forward–backward consistency check (on by default, 1 px), which
//! the reference does not do. It drops wrong tracks (occlusions, repeated texture, specular
//! highlights) that otherwise inflate the mean — on ICL living room frames 0→10 the mean is
//! 32.5 px without it (OpenCV: 32.8 px) and 27.0 px with it — so keyframes come somewhat less
//! often than in the reference on hard motion. Set `lk.fb_check = false` to reproduce it.

use super::GrayImage;

pub use crate::config::{CornerParams, LkParams, DEFAULT_MIN_EIGEN};

/// 3×3 derivative with smoothing weights `[side, centre, side]` across the derivative direction
/// and central differences along it, scaled by `norm` (Sobel: 1, 2, 1/8; Scharr: 3, 10, 1/32, so a
/// unit ramp gives 1). Clamp-to-edge.
fn derivatives(img: &GrayImage, side: f32, centre: f32, norm: f32) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (img.width as usize, img.height as usize);
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    if w == 0 || h == 0 {
        return (gx, gy);
    }
    let d = &img.data;
    for y in 0..h {
        let rm = &d[y.saturating_sub(1) * w..][..w];
        let r0 = &d[y * w..][..w];
        let rp = &d[(y + 1).min(h - 1) * w..][..w];
        let ox = &mut gx[y * w..][..w];
        let oy = &mut gy[y * w..][..w];
        for x in 0..w {
            let xm = x.saturating_sub(1);
            let xp = (x + 1).min(w - 1);
            ox[x] = norm
                * (side * (rm[xp] - rm[xm])
                    + centre * (r0[xp] - r0[xm])
                    + side * (rp[xp] - rp[xm]));
            oy[x] = norm
                * (side * (rp[xm] - rm[xm]) + centre * (rp[x] - rm[x]) + side * (rp[xp] - rm[xp]));
        }
    }
    (gx, gy)
}

// ---------------------------------------------------------------------------------------------
// Shi–Tomasi corners
// ---------------------------------------------------------------------------------------------

/// Shi–Tomasi corners with OpenCV `goodFeaturesToTrack` semantics, strongest first.
///
/// Response: the minimum eigenvalue of the structure tensor summed over a `block_size` box (forced
/// odd) of Sobel gradients. Kept: pixels whose response exceeds `quality_level ×` the strongest
/// response and is a 3×3 local maximum, more than `block_size/2 + 1` px from the image edge (where
/// the box would reach past the edge). Then greedy non-maximum suppression, strongest first: a
/// corner closer than `min_distance` px to an accepted one is dropped. `max_corners == 0` means no
/// limit. A flat image (no positive response) has no corners. Positions are integer pixels.
pub fn shi_tomasi(
    img: &GrayImage,
    max_corners: usize,
    quality_level: f32,
    min_distance: f32,
    block_size: usize,
) -> Vec<[f32; 2]> {
    let (w, h) = (img.width as usize, img.height as usize);
    let block = block_size.max(1) | 1;
    let r = block / 2;
    let border = r + 1;
    if w <= 2 * border || h <= 2 * border {
        return Vec::new();
    }
    let (gx, gy) = derivatives(img, 1.0, 2.0, 1.0 / 8.0);

    // Horizontal box sums of the tensor entries (clamp-to-edge), then vertical sums + response.
    let n = w * h;
    let mut hxx = vec![0.0f32; n];
    let mut hxy = vec![0.0f32; n];
    let mut hyy = vec![0.0f32; n];
    for y in 0..h {
        let (rx, ry) = (&gx[y * w..][..w], &gy[y * w..][..w]);
        for x in 0..w {
            let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
            for k in 0..block {
                let xi = (x + k).saturating_sub(r).min(w - 1);
                let (a, b) = (rx[xi], ry[xi]);
                sxx += a * a;
                sxy += a * b;
                syy += b * b;
            }
            hxx[y * w + x] = sxx;
            hxy[y * w + x] = sxy;
            hyy[y * w + x] = syy;
        }
    }
    let mut resp = vec![0.0f32; n];
    for y in border - 1..h - border + 1 {
        for x in border - 1..w - border + 1 {
            let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
            for k in 0..block {
                let i = (y + k - r) * w + x;
                a += hxx[i];
                b += hxy[i];
                c += hyy[i];
            }
            let half_tr = 0.5 * (a + c);
            let half_diff = 0.5 * (a - c);
            let l = half_tr - (half_diff * half_diff + b * b).sqrt();
            resp[y * w + x] = l.max(0.0);
        }
    }

    let mut max_resp = 0.0f32;
    for y in border..h - border {
        for &v in &resp[y * w + border..y * w + w - border] {
            max_resp = max_resp.max(v);
        }
    }
    if !(max_resp > 0.0) {
        return Vec::new();
    }
    let thresh = max_resp * quality_level.max(0.0);

    let mut cand: Vec<(f32, u32)> = Vec::new();
    for y in border..h - border {
        for x in border..w - border {
            let i = y * w + x;
            let v = resp[i];
            if !(v > thresh) {
                continue;
            }
            let local_max = [
                i - w - 1,
                i - w,
                i - w + 1,
                i - 1,
                i + 1,
                i + w - 1,
                i + w,
                i + w + 1,
            ]
            .iter()
            .all(|&j| resp[j] <= v);
            if local_max {
                cand.push((v, i as u32));
            }
        }
    }
    cand.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));

    let limit = if max_corners == 0 {
        usize::MAX
    } else {
        max_corners
    };
    let mut out: Vec<[f32; 2]> = Vec::new();
    if !(min_distance > 1.0) {
        // Distinct integer pixels are always >= 1 px apart.
        out.extend(
            cand.iter()
                .take(limit)
                .map(|&(_, i)| [(i as usize % w) as f32, (i as usize / w) as f32]),
        );
        return out;
    }
    let md2 = min_distance * min_distance;
    let cell = min_distance;
    let gw = (w as f32 / cell).ceil() as usize + 1;
    let gh = (h as f32 / cell).ceil() as usize + 1;
    let mut grid: Vec<Vec<[f32; 2]>> = vec![Vec::new(); gw * gh];
    for &(_, i) in &cand {
        let p = [(i as usize % w) as f32, (i as usize / w) as f32];
        let (cx, cy) = ((p[0] / cell) as usize, (p[1] / cell) as usize);
        let mut ok = true;
        'cells: for gy in cy.saturating_sub(1)..(cy + 2).min(gh) {
            for gx in cx.saturating_sub(1)..(cx + 2).min(gw) {
                for q in &grid[gy * gw + gx] {
                    let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
                    if dx * dx + dy * dy < md2 {
                        ok = false;
                        break 'cells;
                    }
                }
            }
        }
        if ok {
            grid[cy * gw + cx].push(p);
            out.push(p);
            if out.len() >= limit {
                break;
            }
        }
    }
    out
}

impl CornerParams {
    pub fn detect(&self, img: &GrayImage) -> Vec<[f32; 2]> {
        shi_tomasi(
            img,
            self.max_corners,
            self.quality_level,
            self.min_distance,
            self.block_size,
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Pyramidal Lucas–Kanade
// ---------------------------------------------------------------------------------------------

/// At level 0, a point whose iterations run out while still stepping more than this (px) is lost.
const MAX_UNCONVERGED_STEP: f32 = 0.5;

impl LkParams {
    fn half_window(&self) -> usize {
        self.window.max(3) / 2
    }
}

#[derive(Clone, Debug)]
struct PyrLevel {
    img: GrayImage,
    gx: Vec<f32>,
    gy: Vec<f32>,
}

impl PyrLevel {
    fn new(img: GrayImage) -> Self {
        let (gx, gy) = derivatives(&img, 3.0, 10.0, 1.0 / 32.0);
        Self { img, gx, gy }
    }
}

/// Image pyramid with Scharr gradients per level, built once per image and reusable across
/// [`lk_track_pyramids`] calls (the keyframe's pyramid is kept by [`crate::slam::keyframe::KeyframeSelector`]).
#[derive(Clone, Debug)]
pub struct Pyramid {
    levels: Vec<PyrLevel>,
}

impl Pyramid {
    /// Levels 0..=`max_level`, stopping early where a level would be no wider or taller than
    /// `window` (as OpenCV's `buildOpticalFlowPyramid`).
    pub fn new(img: &GrayImage, max_level: usize, window: usize) -> Self {
        Self::from_image(img.clone(), max_level, window)
    }

    pub fn from_image(img: GrayImage, max_level: usize, window: usize) -> Self {
        let win = window.max(3) | 1;
        let mut levels = vec![PyrLevel::new(img)];
        while levels.len() <= max_level {
            let last = &levels[levels.len() - 1].img;
            let (nw, nh) = (
                (last.width as usize).div_ceil(2),
                (last.height as usize).div_ceil(2),
            );
            if nw <= win || nh <= win {
                break;
            }
            let down = last.pyr_down();
            levels.push(PyrLevel::new(down));
        }
        Self { levels }
    }

    pub fn num_levels(&self) -> usize {
        self.levels.len()
    }

    pub fn level(&self, level: usize) -> &GrayImage {
        &self.levels[level].img
    }

    /// The full-resolution image.
    pub fn base(&self) -> &GrayImage {
        &self.levels[0].img
    }
}

/// The in-image part of a window axis: window indices `lo..hi` (of `0..n`) whose samples
/// `centre - half + i` lie in `[0, size - 1]`; `start` is the image index of the integer part of
/// sample `lo`, `next` that of its bilinear neighbour (`start + 1`, or `start` itself when the
/// fraction is 0 so that the neighbour's weight is 0 and it may lie past the edge).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Span {
    lo: usize,
    hi: usize,
    start: usize,
    next: usize,
}

impl Span {
    fn new(centre: f32, half: usize, size: usize, n: usize) -> (Self, f32) {
        let fl = centre.floor();
        let frac = centre - fl;
        // Sample i sits at fl - half + i + frac; it is in the image iff 0 <= that <= size - 1.
        // The integer part is what matters: fl - half + i >= 0, and fl - half + i <= size - 1,
        // or <= size - 2 with a fraction (the right/lower neighbour must exist).
        let first = half as f32 - fl;
        let last = (size as f32 - 1.0) - fl + half as f32 - if frac > 0.0 { 1.0 } else { 0.0 };
        let lo = first.clamp(0.0, n as f32) as usize;
        let hi = ((last + 1.0).clamp(0.0, n as f32) as usize).max(lo);
        let start = (fl as i64 - half as i64 + lo as i64).max(0) as usize;
        let next = if frac > 0.0 { start + 1 } else { start };
        (
            Self {
                lo,
                hi,
                start,
                next,
            },
            frac,
        )
    }

    fn len(&self) -> usize {
        self.hi - self.lo
    }

    /// The part of `self` also in `other` (both for the same window), with `self`'s image indices.
    fn intersect(&self, other: &Span) -> Span {
        let lo = self.lo.max(other.lo);
        let hi = self.hi.min(other.hi).max(lo);
        let shift = lo - self.lo;
        Span {
            lo,
            hi,
            start: self.start + shift,
            next: self.next + shift,
        }
    }
}

/// Why a point was lost (diagnostics; the public API reports `None`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Lost {
    /// Starts or ends outside the image.
    Outside,
    /// The level-0 window is too flat.
    Flat,
    /// Less than a quarter of the window overlaps both images.
    Wandered,
    NonFinite,
    /// Still taking large steps when the iterations ran out.
    NotConverged,
}

/// Reusable buffers for one tracking call (no allocation per point or per pixel).
struct Tracker<'a> {
    params: &'a LkParams,
    half: usize,
    n: usize,
    tmpl: Vec<f32>,
    tgx: Vec<f32>,
    tgy: Vec<f32>,
}

impl<'a> Tracker<'a> {
    fn new(params: &'a LkParams) -> Self {
        let half = params.half_window();
        let n = 2 * half + 1;
        Self {
            params,
            half,
            n,
            tmpl: vec![0.0; n * n],
            tgx: vec![0.0; n * n],
            tgy: vec![0.0; n * n],
        }
    }

    /// Tracks `p` (level-0 coordinates in `from`) into `to`; `None` when lost.
    fn track(&mut self, from: &Pyramid, to: &Pyramid, p: [f32; 2]) -> Option<[f32; 2]> {
        self.track_why(from, to, p).ok()
    }

    fn track_why(&mut self, from: &Pyramid, to: &Pyramid, p: [f32; 2]) -> Result<[f32; 2], Lost> {
        let base = from.base();
        let (w0, h0) = (base.width as f32, base.height as f32);
        let inside =
            |q: [f32; 2]| q[0] >= 0.0 && q[0] <= w0 - 1.0 && q[1] >= 0.0 && q[1] <= h0 - 1.0;
        if base.is_empty() || !inside(p) {
            return Err(Lost::Outside);
        }
        let top = from
            .num_levels()
            .min(to.num_levels())
            .min(self.params.max_level + 1)
            - 1;
        let mut d = [0.0f32; 2];
        for level in (0..=top).rev() {
            let scale = 1.0 / (1u32 << level) as f32;
            let u = [p[0] * scale, p[1] * scale];
            let v0 = [u[0] + d[0], u[1] + d[1]];
            match self.refine(&from.levels[level], &to.levels[level], u, v0, level == 0) {
                Ok(v) => d = [v[0] - u[0], v[1] - u[1]],
                Err(e) if level == 0 => return Err(e),
                // A coarse level that cannot refine (too flat, or its window left the image) gives
                // no information: keep the coarser estimate and let the finer levels decide.
                Err(_) => {}
            }
            if level > 0 {
                d = [2.0 * d[0], 2.0 * d[1]];
            }
        }
        let q = [p[0] + d[0], p[1] + d[1]];
        if inside(q) {
            Ok(q)
        } else {
            Err(Lost::Outside)
        }
    }

    /// Lucas–Kanade iterations on one level: template at `u` in `a`, estimate `v` in `b`.
    ///
    /// Window samples that fall outside either image are left out (rather than trusting
    /// clamped edge pixels, which drift points near the border, most at coarse levels where the
    /// window covers much of the image), so the tensor follows the overlap when it changes.
    fn refine(
        &mut self,
        a: &PyrLevel,
        b: &PyrLevel,
        u: [f32; 2],
        mut v: [f32; 2],
        finest: bool,
    ) -> Result<[f32; 2], Lost> {
        let (n, half) = (self.n, self.half);
        let (w, h) = (a.img.width as usize, a.img.height as usize);
        let min_count = (n * n).div_ceil(4);
        let eps2 = self.params.epsilon * self.params.epsilon;

        // Template window (its in-image part) with gradients.
        let (tc, ax) = Span::new(u[0], half, w, n);
        let (tr, ay) = Span::new(u[1], half, h, n);
        if tc.len() * tr.len() < min_count {
            return Err(Lost::Outside);
        }
        let wt = [
            (1.0 - ax) * (1.0 - ay),
            ax * (1.0 - ay),
            (1.0 - ax) * ay,
            ax * ay,
        ];
        for (i, r) in (tr.lo..tr.hi).enumerate() {
            let k0 = r * n + tc.lo;
            let m = tc.len();
            let (y0, y1) = ((tr.start + i) * w, (tr.next + i) * w);
            for (src, dst) in [
                (&a.img.data, &mut self.tmpl),
                (&a.gx, &mut self.tgx),
                (&a.gy, &mut self.tgy),
            ] {
                sample_row(src, y0, y1, &tc, &wt, &mut dst[k0..k0 + m]);
            }
        }

        let mut prev_delta = [0.0f32; 2];
        let mut last_step2 = f32::INFINITY;
        // Gradient tensor over the current overlap, recomputed only when the overlap changes.
        let (mut tensor_key, mut g) = ((usize::MAX, 0, 0, 0), [0.0f32; 3]);
        for iter in 0..self.params.max_iters {
            if !(v[0].is_finite() && v[1].is_finite()) {
                return Err(Lost::NonFinite);
            }
            let (jc, bx_frac) = Span::new(v[0], half, w, n);
            let (jr, by_frac) = Span::new(v[1], half, h, n);
            let (jc, jr) = (jc.intersect(&tc), jr.intersect(&tr));
            let count = jc.len() * jr.len();
            if count < min_count {
                return Err(Lost::Wandered);
            }
            let key = (jc.lo, jc.hi, jr.lo, jr.hi);
            if key != tensor_key {
                g = self.tensor(&jc, &jr);
                tensor_key = key;
            }
            let [a11, a12, a22] = g;
            let det = a11 * a22 - a12 * a12;
            let min_eig = (a11 + a22 - ((a11 - a22) * (a11 - a22) + 4.0 * a12 * a12).sqrt())
                / (2.0 * count as f32);
            if !(min_eig >= self.params.min_eigen) || !(det > f32::MIN_POSITIVE) {
                return Err(Lost::Flat);
            }

            let wj = [
                (1.0 - bx_frac) * (1.0 - by_frac),
                bx_frac * (1.0 - by_frac),
                (1.0 - bx_frac) * by_frac,
                bx_frac * by_frac,
            ];
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            let m = jc.len();
            let d = &b.img.data;
            for (i, r) in (jr.lo..jr.hi).enumerate() {
                let (y0, y1) = ((jr.start + i) * w, (jr.next + i) * w);
                let (p00, p01) = (&d[y0 + jc.start..][..m], &d[y0 + jc.next..][..m]);
                let (p10, p11) = (&d[y1 + jc.start..][..m], &d[y1 + jc.next..][..m]);
                let k0 = r * n + jc.lo;
                let (t, gx, gy) = (
                    &self.tmpl[k0..k0 + m],
                    &self.tgx[k0..k0 + m],
                    &self.tgy[k0..k0 + m],
                );
                let (mut sx, mut sy) = (0.0f32, 0.0f32);
                for c in 0..m {
                    let j = wj[0] * p00[c] + wj[1] * p01[c] + wj[2] * p10[c] + wj[3] * p11[c];
                    let diff = t[c] - j;
                    sx += diff * gx[c];
                    sy += diff * gy[c];
                }
                bx += sx;
                by += sy;
            }
            let inv_det = 1.0 / det;
            let delta = [
                (a22 * bx - a12 * by) * inv_det,
                (a11 * by - a12 * bx) * inv_det,
            ];
            if !(delta[0].is_finite() && delta[1].is_finite()) {
                return Err(Lost::NonFinite);
            }
            v = [v[0] + delta[0], v[1] + delta[1]];
            last_step2 = delta[0] * delta[0] + delta[1] * delta[1];
            if last_step2 <= eps2 {
                return Ok(v);
            }
            // Oscillating between two positions: settle in the middle (as OpenCV).
            if iter > 0
                && (delta[0] + prev_delta[0]).abs() < 0.01
                && (delta[1] + prev_delta[1]).abs() < 0.01
            {
                return Ok([v[0] - 0.5 * delta[0], v[1] - 0.5 * delta[1]]);
            }
            prev_delta = delta;
        }
        if finest && last_step2 > MAX_UNCONVERGED_STEP * MAX_UNCONVERGED_STEP {
            return Err(Lost::NotConverged);
        }
        Ok(v)
    }

    /// Σ∇I∇Iᵀ of the template over window columns `cols` and rows `rows`: [xx, xy, yy].
    fn tensor(&self, cols: &Span, rows: &Span) -> [f32; 3] {
        let (mut a11, mut a12, mut a22) = (0.0f32, 0.0f32, 0.0f32);
        for r in rows.lo..rows.hi {
            let k0 = r * self.n;
            for (ix, iy) in self.tgx[k0 + cols.lo..k0 + cols.hi]
                .iter()
                .zip(&self.tgy[k0 + cols.lo..k0 + cols.hi])
            {
                a11 += ix * ix;
                a12 += ix * iy;
                a22 += iy * iy;
            }
        }
        [a11, a12, a22]
    }
}

/// Bilinear samples of one window row: image rows at offsets `y0` (top) and `y1` (bottom),
/// columns from `cols`, weights `wt` = [top-left, top-right, bottom-left, bottom-right].
fn sample_row(src: &[f32], y0: usize, y1: usize, cols: &Span, wt: &[f32; 4], out: &mut [f32]) {
    let m = out.len();
    let (p00, p01) = (&src[y0 + cols.start..][..m], &src[y0 + cols.next..][..m]);
    let (p10, p11) = (&src[y1 + cols.start..][..m], &src[y1 + cols.next..][..m]);
    for (c, o) in out.iter_mut().enumerate() {
        *o = wt[0] * p00[c] + wt[1] * p01[c] + wt[2] * p10[c] + wt[3] * p11[c];
    }
}

/// Pyramidal Lucas–Kanade (Bouguet): tracks `points` from `prev` into `next`.
///
/// Per level, coarsest first: the template window (21×21) around the point is sampled bilinearly
/// with its Scharr gradients, and the displacement is refined by Newton steps on the windowed
/// brightness constancy, up to `max_iters` or until a step is ≤ `epsilon`; the result, doubled,
/// initialises the next finer level. Window pixels outside either image are left out of the sums
/// (OpenCV instead reads replicated border pixels, which pulls points near the edge off course).
///
/// A point is `None` (lost) when it starts or ends outside the image (`[0, w-1] × [0, h-1]`), or
/// at level 0 when less than a quarter of its window overlaps both images, the window is too flat
/// (`min_eigen`), the iteration produces a non-finite value or is still taking steps > 0.5 px when
/// the iterations run out, or (with `fb_check`) tracking the result back to `prev` misses the
/// start by more than `fb_threshold`. A coarser level that fails any of these is skipped (its
/// estimate is not used) rather than losing the point. Images of different sizes give all `None`.
pub fn lk_track(
    prev: &GrayImage,
    next: &GrayImage,
    points: &[[f32; 2]],
    params: &LkParams,
) -> Vec<Option<[f32; 2]>> {
    let a = Pyramid::new(prev, params.max_level, params.window);
    let b = Pyramid::new(next, params.max_level, params.window);
    lk_track_pyramids(&a, &b, points, params)
}

/// [`lk_track`] on prebuilt pyramids (see [`Pyramid::new`]).
pub fn lk_track_pyramids(
    prev: &Pyramid,
    next: &Pyramid,
    points: &[[f32; 2]],
    params: &LkParams,
) -> Vec<Option<[f32; 2]>> {
    let (pa, pb) = (prev.base(), next.base());
    if pa.width != pb.width || pa.height != pb.height || pa.is_empty() {
        return vec![None; points.len()];
    }
    let mut tracker = Tracker::new(params);
    let fb2 = params.fb_threshold * params.fb_threshold;
    points
        .iter()
        .map(|&p| {
            let q = tracker.track(prev, next, p)?;
            if params.fb_check {
                let back = tracker.track(next, prev, q)?;
                let (dx, dy) = (back[0] - p[0], back[1] - p[1]);
                if !(dx * dx + dy * dy <= fb2) {
                    return None;
                }
            }
            Some(q)
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests;
