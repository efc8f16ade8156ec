//! Keyframe selection by optical-flow displacement (paper §III-B).
//!
//! A frame becomes a keyframe when the mean displacement of Shi–Tomasi corners, detected on the
//! last keyframe and tracked into the frame with pyramidal Lucas–Kanade, exceeds a threshold:
//! 50 px at 640 px width in the reference code, scaled linearly with the frame width here.
//!
//! Conventions: intensities are `f32` (luma in [0, 1] from [`GrayImage::from_rgb8`]), pixel
//! centres sit at integer coordinates (OpenCV's convention), points are `[x, y]`. Filters repeat
//! the edge pixel outside an image; Lucas–Kanade windows leave outside pixels out instead.
//!
//! Reference values (the authors' `FrameTracker`, `vggt_slam/frame_overlap.py`):
//! `goodFeaturesToTrack(maxCorners 1000, qualityLevel 0.01, minDistance 8, blockSize 7)` on the
//! keyframe, `calcOpticalFlowPyrLK(winSize 21×21, maxLevel 3, 30 iterations / eps 0.01)` from the
//! keyframe into each frame; fewer than 10 corners or surviving tracks makes the frame a keyframe.
//! [`FlowParams::default`] uses those values. OpenCV's `maxLevel 3` means four pyramid levels
//! (0..=3); [`LkParams::max_level`] keeps that meaning.
//!
//! One deliberate difference: a forward–backward consistency check (on by default, 1 px), which
//! the reference does not do. It drops wrong tracks (occlusions, repeated texture, specular
//! highlights) that otherwise inflate the mean — on ICL living room frames 0→10 the mean is
//! 32.5 px without it (OpenCV: 32.8 px) and 27.0 px with it — so keyframes come somewhat less
//! often than in the reference on hard motion. Set `lk.fb_check = false` to reproduce it.

use ::image::RgbImage;

/// Single-channel `f32` image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl GrayImage {
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width as usize * height as usize,
            "gray buffer size"
        );
        Self {
            width,
            height,
            data,
        }
    }

    pub fn filled(width: u32, height: u32, value: f32) -> Self {
        Self::new(width, height, vec![value; width as usize * height as usize])
    }

    /// Builds an image from `f(x, y)`, evaluated in row-major order.
    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> f32) -> Self {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self::new(width, height, data)
    }

    /// Rec.601 luma (0.299 R + 0.587 G + 0.114 B, as OpenCV's `COLOR_RGB2GRAY`) scaled to [0, 1].
    pub fn from_rgb8(rgb: &RgbImage) -> Self {
        const S: f32 = 1.0 / 255.0;
        let data = rgb
            .pixels()
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) * S)
            .collect();
        Self::new(rgb.width(), rgb.height(), data)
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Bilinear sample at `(x, y)` with clamp-to-edge; 0 for an empty image or a NaN position.
    pub fn sample_bilinear(&self, x: f32, y: f32) -> f32 {
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 || x.is_nan() || y.is_nan() {
            return 0.0;
        }
        let x = x.clamp(0.0, (w - 1) as f32);
        let y = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let d = &self.data;
        let top = (1.0 - ax) * d[y0 * w + x0] + ax * d[y0 * w + x1];
        let bot = (1.0 - ax) * d[y1 * w + x0] + ax * d[y1 * w + x1];
        (1.0 - ay) * top + ay * bot
    }

    /// One pyramid step: 5-tap binomial blur [1 4 6 4 1]/16 (separable, clamp-to-edge), then every
    /// other pixel; the result is `ceil(w/2) × ceil(h/2)` and pixel `(x, y)` sits at `(2x, 2y)` here.
    pub fn pyr_down(&self) -> GrayImage {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (w, h) = (self.width as usize, self.height as usize);
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        if nw == 0 || nh == 0 {
            return GrayImage::new(nw as u32, nh as u32, Vec::new());
        }
        let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
        // Horizontal pass, even columns only.
        let cols: Vec<[usize; 5]> = (0..nw)
            .map(|xo| std::array::from_fn(|k| clamp(2 * xo as isize + k as isize - 2, w)))
            .collect();
        let mut tmp = vec![0.0f32; nw * h];
        for (row, out) in self.data.chunks_exact(w).zip(tmp.chunks_exact_mut(nw)) {
            for (o, c) in out.iter_mut().zip(&cols) {
                *o = K[0] * row[c[0]]
                    + K[1] * row[c[1]]
                    + K[2] * row[c[2]]
                    + K[3] * row[c[3]]
                    + K[4] * row[c[4]];
            }
        }
        // Vertical pass, even rows only.
        let mut data = vec![0.0f32; nw * nh];
        for (yo, out) in data.chunks_exact_mut(nw).enumerate() {
            let r: [&[f32]; 5] = std::array::from_fn(|k| {
                let y = clamp(2 * yo as isize + k as isize - 2, h);
                &tmp[y * nw..(y + 1) * nw]
            });
            for (x, o) in out.iter_mut().enumerate() {
                *o = K[0] * r[0][x]
                    + K[1] * r[1][x]
                    + K[2] * r[2][x]
                    + K[3] * r[3][x]
                    + K[4] * r[4][x];
            }
        }
        GrayImage::new(nw as u32, nh as u32, data)
    }
}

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

/// Corner detector settings ([`shi_tomasi`]'s arguments). Defaults are the reference code's.
#[derive(Clone, Debug, PartialEq)]
pub struct CornerParams {
    /// 1000 (0 = no limit).
    pub max_corners: usize,
    /// 0.01 of the strongest response.
    pub quality_level: f32,
    /// 8 px.
    pub min_distance: f32,
    /// 7 px box (OpenCV's own default is 3; 7 is less sensitive to JPEG noise).
    pub block_size: usize,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self {
            max_corners: 1000,
            quality_level: 0.01,
            min_distance: 8.0,
            block_size: 7,
        }
    }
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

/// OpenCV's default `minEigThreshold` (1e-4) converted to this module's units. OpenCV divides the
/// minimum eigenvalue of Σ∇I∇Iᵀ (gradients in 8-bit grey levels per pixel, held ×32 in fixed point,
/// scaled by 2⁻²⁰) by the window area; with intensities in [0, 1] the same cut is
/// 1e-4 · 1024 / 255² ≈ 1.57e-6 on the per-pixel mean tensor.
pub const DEFAULT_MIN_EIGEN: f32 = 1e-4 * 1024.0 / (255.0 * 255.0);

/// At level 0, a point whose iterations run out while still stepping more than this (px) is lost.
const MAX_UNCONVERGED_STEP: f32 = 0.5;

/// Pyramidal Lucas–Kanade settings. Defaults follow the reference (`winSize 21`, `maxLevel 3`,
/// 30 iterations, eps 0.01) plus a forward–backward check.
#[derive(Clone, Debug, PartialEq)]
pub struct LkParams {
    /// Window side in px (21); an even value is rounded up to the next odd one, minimum 3.
    pub window: usize,
    /// Coarsest pyramid level, OpenCV's `maxLevel`: levels 0..=max_level, 2× apart (3 → four
    /// levels). Fewer are used where a level would be no larger than the window.
    pub max_level: usize,
    /// Iterations per level (30).
    pub max_iters: usize,
    /// Stop a level's iterations once the update is at most this long, px (0.01).
    pub epsilon: f32,
    /// Minimum eigenvalue of the window's mean gradient tensor below which the window has too
    /// little texture to track (lost at level 0, skipped at coarser levels, as OpenCV).
    pub min_eigen: f32,
    /// Track each result back to the first image and reject it if it does not come back.
    pub fb_check: bool,
    /// Forward–backward round-trip error above which a track is rejected, px (1.0).
    pub fb_threshold: f32,
}

impl Default for LkParams {
    fn default() -> Self {
        Self {
            window: 21,
            max_level: 3,
            max_iters: 30,
            epsilon: 0.01,
            min_eigen: DEFAULT_MIN_EIGEN,
            fb_check: true,
            fb_threshold: 1.0,
        }
    }
}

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
/// [`lk_track_pyramids`] calls (the keyframe's pyramid is kept by [`KeyframeSelector`]).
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

// ---------------------------------------------------------------------------------------------
// Displacement and keyframe selection
// ---------------------------------------------------------------------------------------------

/// Corner detection + tracking settings for displacement measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowParams {
    pub corners: CornerParams,
    pub lk: LkParams,
    /// Fewer surviving tracks than this (10, as the reference) means the displacement cannot be
    /// measured.
    pub min_tracked: usize,
}

impl Default for FlowParams {
    fn default() -> Self {
        Self {
            corners: CornerParams::default(),
            lk: LkParams::default(),
            min_tracked: 10,
        }
    }
}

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
///   their mean displacement exceeds `threshold_px × width / reference_width` (50 px at 640 px);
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
            let corners = self.params.corners.detect(pyramid.base());
            self.keyframe = Some(KeyframeRef { pyramid, corners });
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
mod tests {
    use super::*;
    use std::path::{Path, PathBuf};
    use std::time::Instant;

    /// xorshift64* — deterministic test randomness without a dependency.
    struct Rng(u64);
    impl Rng {
        fn next_f32(&mut self) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40) as f32 / (1u64 << 24) as f32
        }
        fn range(&mut self, lo: f32, hi: f32) -> f32 {
            lo + (hi - lo) * self.next_f32()
        }
    }

    /// An analytic texture — plane waves plus Gaussian blobs over four octaves of size (a rough
    /// stand-in for natural images' spectrum, so the coarse pyramid levels have texture too) —
    /// that can be rendered at any subpixel shift exactly, without resampling.
    struct Texture {
        waves: Vec<[f32; 4]>, // kx, ky, phase, amplitude
        blobs: Vec<[f32; 4]>, // cx, cy, sigma, amplitude
    }

    impl Texture {
        fn new(seed: u64, w: f32, h: f32, margin: f32) -> Self {
            let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
            let waves = (0..4)
                .map(|_| {
                    let period = rng.range(14.0, 60.0);
                    let theta = rng.range(0.0, std::f32::consts::TAU);
                    let k = std::f32::consts::TAU / period;
                    [k * theta.cos(), k * theta.sin(), rng.range(0.0, 6.3), 0.03]
                })
                .collect();
            let area = (w + 2.0 * margin) * (h + 2.0 * margin);
            let mut blobs = Vec::new();
            for octave in [2.0f32, 4.0, 8.0, 16.0] {
                for _ in 0..(area / (10.0 * octave * octave)) as usize {
                    let sign = if rng.next_f32() < 0.5 { -1.0 } else { 1.0 };
                    blobs.push([
                        rng.range(-margin, w + margin),
                        rng.range(-margin, h + margin),
                        rng.range(octave, 2.0 * octave),
                        sign * rng.range(0.08, 0.2),
                    ]);
                }
            }
            Self { waves, blobs }
        }

        /// `out(x, y) = texture(x - shift.x, y - shift.y)`: content moves by `+shift`.
        fn render(&self, w: u32, h: u32, shift: [f32; 2]) -> GrayImage {
            let mut img = GrayImage::from_fn(w, h, |x, y| {
                let (x, y) = (x as f32 - shift[0], y as f32 - shift[1]);
                0.5 + self
                    .waves
                    .iter()
                    .map(|wv| wv[3] * (wv[0] * x + wv[1] * y + wv[2]).sin())
                    .sum::<f32>()
            });
            for b in &self.blobs {
                let (cx, cy, s, amp) = (b[0] + shift[0], b[1] + shift[1], b[2], b[3]);
                let rad = 3.0 * s;
                let x0 = (cx - rad).floor().max(0.0) as i64;
                let x1 = ((cx + rad).ceil() as i64).min(w as i64 - 1);
                let y0 = (cy - rad).floor().max(0.0) as i64;
                let y1 = ((cy + rad).ceil() as i64).min(h as i64 - 1);
                let inv = -0.5 / (s * s);
                for y in y0..=y1 {
                    let dy2 = (y as f32 - cy) * (y as f32 - cy);
                    let row = &mut img.data[y as usize * w as usize..][..w as usize];
                    for x in x0..=x1 {
                        let dx = x as f32 - cx;
                        row[x as usize] += amp * ((dx * dx + dy2) * inv).exp();
                    }
                }
            }
            img
        }
    }

    /// `w × h` window of `img` whose top-left corner is at `(x0, y0)`.
    fn crop(img: &GrayImage, x0: u32, y0: u32, w: u32, h: u32) -> GrayImage {
        GrayImage::from_fn(w, h, |x, y| img.get(x + x0, y + y0))
    }

    struct ShiftStats {
        interior: usize,
        good: usize,
        tracked: usize,
        median_err: f32,
        max_err: f32,
    }

    /// Tracks corners of `tex` shifted by `shift` and scores them on interior corners (whose
    /// window stays inside both images, so no clamped border content is involved).
    fn shift_stats(
        tex: &Texture,
        w: u32,
        h: u32,
        shift: [f32; 2],
        lk: &LkParams,
        tol: f32,
    ) -> ShiftStats {
        let a = tex.render(w, h, [0.0, 0.0]);
        let b = tex.render(w, h, shift);
        let corners = CornerParams::default().detect(&a);
        let t0 = Instant::now();
        let tracks = lk_track(&a, &b, &corners, lk);
        let dt = t0.elapsed();
        let margin = (lk.window / 2 + 2) as f32;
        let is_interior = |p: [f32; 2]| {
            let q = [p[0] + shift[0], p[1] + shift[1]];
            [p, q].iter().all(|r| {
                r[0] >= margin
                    && r[1] >= margin
                    && r[0] <= w as f32 - 1.0 - margin
                    && r[1] <= h as f32 - 1.0 - margin
            })
        };
        let mut errs = Vec::new();
        let mut interior = 0;
        let mut tracked = 0;
        for (p, t) in corners.iter().zip(&tracks) {
            tracked += t.is_some() as usize;
            if !is_interior(*p) {
                continue;
            }
            interior += 1;
            if let Some(q) = t {
                errs.push((q[0] - p[0] - shift[0]).hypot(q[1] - p[1] - shift[1]));
            }
        }
        errs.sort_by(f32::total_cmp);
        let good = errs.iter().filter(|&&e| e < tol).count();
        let st = ShiftStats {
            interior,
            good,
            tracked,
            median_err: errs.get(errs.len() / 2).copied().unwrap_or(f32::NAN),
            max_err: errs.last().copied().unwrap_or(f32::NAN),
        };
        eprintln!(
            "shift {shift:?} {w}x{h}: {} corners, {} tracked, interior {} good(<{tol}) {} median err {:.4} max {:.4} ({:.1} ms)",
            corners.len(),
            st.tracked,
            st.interior,
            st.good,
            st.median_err,
            st.max_err,
            dt.as_secs_f64() * 1e3
        );
        st
    }

    #[test]
    fn tracks_small_subpixel_shift() {
        let tex = Texture::new(1, 192.0, 144.0, 40.0);
        let st = shift_stats(&tex, 192, 144, [3.3, -1.7], &LkParams::default(), 0.05);
        assert!(
            st.interior >= 50,
            "too few interior corners: {}",
            st.interior
        );
        assert!(
            st.good as f32 >= 0.95 * st.interior as f32,
            "good {} of {}",
            st.good,
            st.interior
        );
        assert!(st.median_err < 0.02, "median error {}", st.median_err);
    }

    #[test]
    fn tracks_large_shift_with_pyramid_only() {
        let tex = Texture::new(2, 256.0, 192.0, 60.0);
        let shift = [25.0, 10.0];
        let st = shift_stats(&tex, 256, 192, shift, &LkParams::default(), 0.2);
        assert!(
            st.interior >= 50,
            "too few interior corners: {}",
            st.interior
        );
        assert!(
            st.good as f32 >= 0.9 * st.interior as f32,
            "good {} of {}",
            st.good,
            st.interior
        );
        // A single level cannot see 27 px with a 21 px window.
        let flat = LkParams {
            max_level: 0,
            ..LkParams::default()
        };
        let st0 = shift_stats(&tex, 256, 192, shift, &flat, 0.2);
        assert!(
            (st0.good as f32) < 0.3 * st0.interior as f32,
            "no-pyramid good {} of {}",
            st0.good,
            st0.interior
        );
    }

    #[test]
    fn forward_backward_check_off_still_tracks() {
        let tex = Texture::new(3, 160.0, 120.0, 30.0);
        let lk = LkParams {
            fb_check: false,
            ..LkParams::default()
        };
        let st = shift_stats(&tex, 160, 120, [-4.6, 2.2], &lk, 0.05);
        assert!(
            st.good as f32 >= 0.95 * st.interior as f32,
            "good {} of {}",
            st.good,
            st.interior
        );
    }

    #[test]
    fn checkerboard_corners_at_junctions_flat_has_none() {
        let cell = 16u32;
        let img = GrayImage::from_fn(128, 128, |x, y| {
            if ((x / cell) + (y / cell)) % 2 == 0 {
                0.2
            } else {
                0.8
            }
        });
        let corners = shi_tomasi(&img, 1000, 0.01, 7.0, 3);
        // Junctions lie between pixels 16k-1 and 16k, i.e. at 16k - 0.5.
        let junctions: Vec<[f32; 2]> = (1..8)
            .flat_map(|j| (1..8).map(move |i| [(i * cell) as f32 - 0.5, (j * cell) as f32 - 0.5]))
            .collect();
        let near =
            |p: [f32; 2], q: [f32; 2]| (p[0] - q[0]).abs() <= 0.5 && (p[1] - q[1]).abs() <= 0.5;
        for c in &corners {
            assert!(
                junctions.iter().any(|j| near(*c, *j)),
                "corner {c:?} not at a junction"
            );
        }
        for j in &junctions {
            assert_eq!(
                corners.iter().filter(|c| near(**c, *j)).count(),
                1,
                "junction {j:?}"
            );
        }
        assert_eq!(corners.len(), 49);
        // max_corners, and the default block 7 (whose box response is flat-topped over a sharp
        // junction, so its maximum lands up to ~3 px off it) with the default min_distance 8.
        assert_eq!(shi_tomasi(&img, 10, 0.01, 7.0, 3).len(), 10);
        let c7 = CornerParams::default().detect(&img);
        assert_eq!(c7.len(), 49);
        for j in &junctions {
            let hits = c7
                .iter()
                .filter(|c| (c[0] - j[0]).abs() <= 3.0 && (c[1] - j[1]).abs() <= 3.0)
                .count();
            assert_eq!(hits, 1, "junction {j:?} with block 7");
        }

        let flat = GrayImage::filled(128, 128, 0.5);
        assert!(shi_tomasi(&flat, 1000, 0.01, 7.0, 3).is_empty());
        assert!(CornerParams::default().detect(&flat).is_empty());
        // A linear ramp has edges everywhere but no corners.
        let ramp = GrayImage::from_fn(64, 64, |x, _| x as f32 / 64.0);
        assert!(shi_tomasi(&ramp, 1000, 0.01, 7.0, 3).is_empty());
    }

    #[test]
    fn min_distance_suppression() {
        let tex = Texture::new(4, 160.0, 120.0, 0.0);
        let img = tex.render(160, 120, [0.0, 0.0]);
        for md in [5.0f32, 12.0] {
            let c = shi_tomasi(&img, 0, 0.01, md, 3);
            assert!(c.len() > 10);
            for (i, p) in c.iter().enumerate() {
                for q in &c[i + 1..] {
                    assert!(
                        (p[0] - q[0]).hypot(p[1] - q[1]) >= md,
                        "{p:?} {q:?} closer than {md}"
                    );
                }
            }
        }
    }

    #[test]
    fn border_and_invalid_points_are_lost_not_panicking() {
        let tex = Texture::new(5, 160.0, 120.0, 40.0);
        let (w, h) = (160u32, 120u32);
        let a = tex.render(w, h, [0.0, 0.0]);
        let shift = [12.0, 0.0];
        let b = tex.render(w, h, shift);
        let pts = [
            [-5.0, 30.0],
            [f32::NAN, 10.0],
            [10.0, f32::INFINITY],
            [w as f32 + 3.0, 20.0],
            [0.0, 0.0],
            [w as f32 - 1.0, h as f32 - 1.0],
            [w as f32 - 3.0, 60.0], // would move to x = w + 9
            [w as f32 - 6.0, 30.0],
            [w as f32 - 8.0, 90.0],
        ];
        let out = lk_track(&a, &b, &pts, &LkParams::default());
        assert_eq!(out.len(), pts.len());
        assert!(out[..4].iter().all(Option::is_none), "{out:?}");
        assert!(
            out[6..].iter().all(Option::is_none),
            "points that left the image were kept: {out:?}"
        );
        for o in out.iter().flatten() {
            assert!(o[0] >= 0.0 && o[0] <= w as f32 - 1.0 && o[1] >= 0.0 && o[1] <= h as f32 - 1.0);
        }
        // Every pixel of a border band: whatever survives stays in the image.
        let band: Vec<[f32; 2]> = (0..w)
            .step_by(3)
            .flat_map(|x| [[x as f32, 0.0], [x as f32, h as f32 - 1.0]])
            .collect();
        for q in lk_track(&a, &b, &band, &LkParams::default())
            .into_iter()
            .flatten()
        {
            assert!(q[0] >= 0.0 && q[0] <= w as f32 - 1.0 && q[1] >= 0.0 && q[1] <= h as f32 - 1.0);
        }
        // Different sizes: all lost.
        let c = tex.render(100, 80, [0.0, 0.0]);
        assert!(lk_track(&a, &c, &pts, &LkParams::default())
            .iter()
            .all(Option::is_none));
    }

    #[test]
    fn noise_and_random_points_stay_in_bounds() {
        // White noise: texture everywhere but no coherent motion, so iterations go anywhere.
        let mut rng = Rng(42);
        let (w, h) = (64u32, 48u32);
        let a = GrayImage::from_fn(w, h, |_, _| rng.next_f32());
        let b = GrayImage::from_fn(w, h, |_, _| rng.next_f32());
        let pts: Vec<[f32; 2]> = (0..400)
            .map(|_| {
                [
                    rng.range(-3.0, w as f32 + 3.0),
                    rng.range(-3.0, h as f32 + 3.0),
                ]
            })
            .collect();
        for lk in [
            LkParams::default(),
            LkParams {
                fb_check: false,
                window: 7,
                ..LkParams::default()
            },
        ] {
            let out = lk_track(&a, &b, &pts, &lk);
            for q in out.iter().flatten() {
                assert!(
                    q[0] >= 0.0 && q[0] <= w as f32 - 1.0 && q[1] >= 0.0 && q[1] <= h as f32 - 1.0
                );
            }
            // Identity: every in-image point of a textured image tracks onto itself.
            let same = lk_track(&a, &a, &pts, &lk);
            for (p, q) in pts.iter().zip(&same) {
                let inside =
                    p[0] >= 0.0 && p[0] <= w as f32 - 1.0 && p[1] >= 0.0 && p[1] <= h as f32 - 1.0;
                match q {
                    Some(q) => assert!((q[0] - p[0]).abs() < 1e-3 && (q[1] - p[1]).abs() < 1e-3),
                    None => assert!(!inside, "{p:?} lost on identity"),
                }
            }
        }
    }

    #[test]
    fn tiny_images_do_not_panic() {
        let lk = LkParams::default();
        let flow = FlowParams::default();
        for (w, h) in [
            (0u32, 0u32),
            (1, 1),
            (2, 2),
            (3, 5),
            (1, 40),
            (40, 1),
            (9, 9),
            (23, 23),
        ] {
            let img = GrayImage::from_fn(w, h, |x, y| ((x * 7 + y * 3) % 5) as f32 / 5.0);
            let _ = img.pyr_down();
            let _ = img.sample_bilinear(0.3, 0.7);
            assert!(shi_tomasi(&img, 1000, 0.01, 7.0, 3).len() <= (w * h) as usize);
            let pts = [[0.0, 0.0], [0.5, 0.5], [w as f32 * 0.5, h as f32 * 0.5]];
            let out = lk_track(&img, &img, &pts, &lk);
            assert_eq!(out.len(), 3);
            for q in out.iter().flatten() {
                assert!(
                    q[0] >= 0.0 && q[0] <= w as f32 - 1.0 && q[1] >= 0.0 && q[1] <= h as f32 - 1.0
                );
            }
            assert_eq!(mean_displacement(&img, &img, &flow), None, "{w}x{h}");
            let mut sel = KeyframeSelector::default();
            assert!(sel.is_keyframe(&img));
            assert!(
                sel.is_keyframe(&img),
                "too few corners on a tiny keyframe → keyframe"
            );
        }
    }

    #[test]
    fn gray_from_rgb_and_pyramid() {
        let mut rgb = RgbImage::new(2, 1);
        rgb.put_pixel(0, 0, ::image::Rgb([255, 255, 255]));
        rgb.put_pixel(1, 0, ::image::Rgb([255, 0, 0]));
        let g = GrayImage::from_rgb8(&rgb);
        assert!((g.get(0, 0) - 1.0).abs() < 1e-5);
        assert!((g.get(1, 0) - 0.299).abs() < 1e-5);
        assert!((g.sample_bilinear(0.5, 0.0) - 0.6495).abs() < 1e-5);

        let img = GrayImage::from_fn(101, 64, |x, y| (x + 2 * y) as f32);
        let down = img.pyr_down();
        assert_eq!((down.width, down.height), (51, 32));
        // A ramp is preserved away from the border: pixel (x, y) sits at (2x, 2y).
        assert!((down.get(10, 10) - (20.0 + 40.0)).abs() < 1e-3);
        let pyr = Pyramid::new(&img, 3, 21);
        assert_eq!(pyr.num_levels(), 2); // 51x32 > 21, next 26x16 is not
        assert_eq!(pyr.level(1).width, 51);
    }

    #[test]
    fn mean_displacement_of_known_shift() {
        let tex = Texture::new(6, 200.0, 150.0, 40.0);
        let a = tex.render(200, 150, [0.0, 0.0]);
        let b = tex.render(200, 150, [6.0, -8.0]);
        let m = mean_displacement(&a, &b, &FlowParams::default()).expect("tracked");
        assert!((m - 10.0).abs() < 0.1, "mean {m}");
        assert_eq!(
            mean_displacement(&a, &a, &FlowParams::default()).map(|m| m < 1e-3),
            Some(true)
        );
        let flat = GrayImage::filled(200, 150, 0.3);
        assert_eq!(mean_displacement(&a, &flat, &FlowParams::default()), None);
    }

    #[test]
    fn keyframe_selector_triggers_at_threshold() {
        // 320 px wide: threshold 50 * 320/640 = 25 px. Step |(-7, -2)| = 7.28 px per frame, so
        // frames 3 (21.8 px) and 4 (29.1 px) after a keyframe straddle it: keyframes 0, 4, 8.
        let (w, h) = (320u32, 240u32);
        let big = Texture::new(7, 400.0, 280.0, 10.0).render(400, 280, [0.0, 0.0]);
        let step = [7.0f32, 2.0];
        let frame = |k: u32| crop(&big, 7 * k, 2 * k, w, h); // content moves by -k·step
        let mut sel = KeyframeSelector::default();
        assert_eq!(sel.threshold_for_width(w), 25.0);
        assert_eq!(sel.threshold_for_width(640), 50.0);
        let mut kfs = Vec::new();
        let mut last_kf = 0;
        for k in 0..10 {
            let img = frame(k);
            let t0 = Instant::now();
            let d = sel.observe(&img);
            eprintln!(
                "frame {k}: {:?} mean {:?} tracked {} ({:.1} ms)",
                d.reason,
                d.mean_displacement,
                d.tracked,
                t0.elapsed().as_secs_f64() * 1e3
            );
            if k == 0 {
                assert_eq!(d.reason, KeyframeReason::First);
            } else {
                let expect = (k - last_kf) as f32 * step[0].hypot(step[1]);
                let m = d.mean_displacement.expect("measured");
                assert!((m - expect).abs() < 0.2, "frame {k}: mean {m} vs {expect}");
                assert!(d.tracked >= 100, "frame {k}: tracked {}", d.tracked);
            }
            if d.is_keyframe {
                kfs.push(k);
                last_kf = k;
            }
        }
        assert_eq!(kfs, vec![0, 4, 8]);

        // Tracking failure is a keyframe, and a textureless keyframe makes the next one too.
        let flat = GrayImage::filled(w, h, 0.5);
        let d = sel.observe(&flat);
        assert!(d.is_keyframe);
        assert_eq!(d.reason, KeyframeReason::TrackingLost);
        assert_eq!(sel.observe(&flat).reason, KeyframeReason::FewCorners);
        let small = crop(&big, 0, 0, w / 2, h / 2);
        assert_eq!(sel.observe(&small).reason, KeyframeReason::SizeChanged);
        sel.reset();
        assert_eq!(sel.observe(&small).reason, KeyframeReason::First);
        let d = sel.observe(&small);
        assert_eq!(d.reason, KeyframeReason::BelowThreshold);
        assert!(!d.is_keyframe && d.mean_displacement.unwrap() < 1e-3);
    }

    fn shared_data() -> PathBuf {
        std::env::var_os("GEOGS_SHARED_DATA")
            .map(PathBuf::from)
            .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
    }

    struct PairStats {
        corners: usize,
        raw: usize,
        kept: usize,
        mean_fb: f32,
        mean_raw: f32,
        median_fb: f32,
    }

    fn pair_stats(a: &GrayImage, b: &GrayImage, name: &str) -> PairStats {
        let params = FlowParams::default();
        let t0 = Instant::now();
        let pyr_a = Pyramid::new(a, params.lk.max_level, params.lk.window);
        let pyr_b = Pyramid::new(b, params.lk.max_level, params.lk.window);
        let t_pyr = t0.elapsed();
        let t1 = Instant::now();
        let corners = params.corners.detect(a);
        let t_corners = t1.elapsed();
        let t2 = Instant::now();
        let fwd = lk_track_pyramids(&pyr_a, &pyr_b, &corners, &params.lk);
        let t_track = t2.elapsed();
        let no_fb = LkParams {
            fb_check: false,
            ..params.lk.clone()
        };
        let t3 = Instant::now();
        let raw = lk_track_pyramids(&pyr_a, &pyr_b, &corners, &no_fb);
        let t_raw = t3.elapsed();
        let mean_of = |tracks: &[Option<[f32; 2]>]| {
            let d: Vec<f32> = corners
                .iter()
                .zip(tracks)
                .filter_map(|(p, q)| q.map(|q| (q[0] - p[0]).hypot(q[1] - p[1])))
                .collect();
            (d.len(), d.iter().sum::<f32>() / d.len().max(1) as f32)
        };
        let (n_raw, mean_raw) = mean_of(&raw);
        let (n_fb, mean_fb) = mean_of(&fwd);
        // Forward–backward agreement of the kept tracks, measured independently.
        let kept: Vec<([f32; 2], [f32; 2])> = corners
            .iter()
            .zip(&fwd)
            .filter_map(|(p, q)| q.map(|q| (*p, q)))
            .collect();
        let ends: Vec<[f32; 2]> = kept.iter().map(|k| k.1).collect();
        let backs = lk_track_pyramids(&pyr_b, &pyr_a, &ends, &no_fb);
        let mut fb_err: Vec<f32> = kept
            .iter()
            .zip(&backs)
            .filter_map(|((p, _), b)| b.map(|b| (b[0] - p[0]).hypot(b[1] - p[1])))
            .collect();
        fb_err.sort_by(f32::total_cmp);
        let median_fb = fb_err.get(fb_err.len() / 2).copied().unwrap_or(f32::NAN);
        eprintln!(
            "ICL {name}: {} corners; {n_raw} tracked without FB (mean {mean_raw:.2} px), {n_fb} with FB \
             (mean {mean_fb:.2} px, median round trip {median_fb:.4} px); pyramids {:.1} ms, \
             corners {:.1} ms, track {:.1} ms, track+FB {:.1} ms",
            corners.len(),
            t_pyr.as_secs_f64() * 1e3,
            t_corners.as_secs_f64() * 1e3,
            t_raw.as_secs_f64() * 1e3,
            t_track.as_secs_f64() * 1e3
        );
        let m = mean_displacement(a, b, &params);
        assert_eq!(m.map(|m| (m - mean_fb).abs() < 1e-3), Some(true), "{m:?}");
        PairStats {
            corners: corners.len(),
            raw: n_raw,
            kept: n_fb,
            mean_fb,
            mean_raw,
            median_fb,
        }
    }

    /// Reference numbers from OpenCV 4 (goodFeaturesToTrack 1000/0.01/8/7, calcOpticalFlowPyrLK
    /// 21×21, maxLevel 3, 30/0.01, same pairs): 00000→00001: 754 corners, 750 tracked (mean
    /// 3.66 px), 739 within a 1 px round trip (median 0.018 px); 00000→00010: 618 tracked (mean
    /// 32.8 px), 315 within 1 px (mean 26.1 px, median round trip 0.094 px).
    #[test]
    fn real_frames_icl_livingroom() {
        let dir = shared_data().join("icl_livingroom1/image");
        let paths = [0, 1, 10].map(|i| dir.join(format!("{i:05}.jpg")));
        if let Some(missing) = paths.iter().find(|p| !p.exists()) {
            crate::skips::missing(
                "GEOGS_REQUIRE_SHARED_DATA",
                &format!("{} not found (set GEOGS_SHARED_DATA)", missing.display()),
            );
            return;
        }
        let [a, b1, b10] =
            paths.map(|p| GrayImage::from_rgb8(&crate::image::load_rgb(&p).unwrap()));

        let near = pair_stats(&a, &b1, "00000→00001");
        assert!(near.corners >= 500, "corners {}", near.corners);
        assert!(
            near.kept as f32 >= 0.95 * near.corners as f32,
            "kept {}",
            near.kept
        );
        assert!(near.median_fb < 0.05, "median FB error {}", near.median_fb);
        assert!((near.mean_fb - 3.6).abs() < 0.5, "mean {}", near.mean_fb);

        let far = pair_stats(&a, &b10, "00000→00010");
        assert!(far.raw >= 500, "tracked {}", far.raw);
        assert!(far.kept >= 250, "kept {}", far.kept);
        assert!(far.median_fb < 0.2, "median FB error {}", far.median_fb);
        assert!(
            far.mean_fb > 15.0 && far.mean_fb < far.mean_raw + 1.0,
            "mean {} raw {}",
            far.mean_fb,
            far.mean_raw
        );
    }
}
