//! The far field: what a view shows beyond any usable depth — sky, the garden through a
//! window, the background a monocular prior is not confident about — as a colour per world
//! direction (an equirectangular map), composited behind the Gaussians with each pixel's
//! remaining transmittance: `C = Σ cᵢαᵢTᵢ + T·F(d)`, `d` the pixel's ray in the world frame.
//!
//! Why a map of directions and not Gaussians at some depth: what has no depth is, for the
//! camera, at infinity. A direction map is seen the same from every position (no parallax
//! where there should be none), adds nothing to the depth the geometric loss sees, and costs
//! one bilinear lookup per pixel. It is initialised from the keyframes' pixels that have no
//! depth, then refined by the photometric loss with the map — only from target pixels
//! without depth, so it never stands in for near geometry the Gaussians should explain
//! (a learnable background that may fit everything ghosts in novel views).
//!
//! This CPU version initialises texels from observations and is the oracle of the GPU one
//! ([`super::far_gpu::GpuFarField`]), which does the per-step work (backdrop, gradient, Adam).
//!
//! Frame: world axes (the first camera's: x right, y down, z forward). Longitude
//! `atan2(x, z)` runs along the map's width (column 0 at −π), the polar angle from up (−y)
//! along its height. Texel centres at half-integers, bilinear, wrapping in longitude.

use ::image::RgbImage;
use glam::DVec3;

use crate::geometry::PinholeIntrinsics;
use crate::gpu::GpuContext;

use super::raster::Camera;

pub use crate::config::FarFieldConfig;

/// The largest automatic width: 2 048 × 1 024 texels (0.18° each) keep the far field and its
/// Adam state near 100 MiB even for full-resolution cameras.
pub const MAX_AUTO_WIDTH: u32 = 2048;

/// How far (a fraction of the map's width: 1/16 is 22.5°) newly observed colours extend into
/// unseen texels.
pub const EXTRAPOLATION: f64 = 1.0 / 16.0;

/// An equirectangular colour map with its Adam state (sparse: only texels a step touched
/// move, each with its own step count, as PyTorch's SparseAdam).
#[derive(Clone, Debug)]
pub struct FarField {
    width: u32,
    height: u32,
    pub(super) texels: Vec<[f32; 3]>,
    /// Texels that an observation initialised (only `observe` sets it: a texel the
    /// optimisation reached first, from black, is still initialised when a view sees it).
    seen: Vec<bool>,
    pub(super) grad: Vec<[f32; 3]>,
    pub(super) touched: Vec<u32>,
    pub(super) m: Vec<[f32; 3]>,
    pub(super) v: Vec<[f32; 3]>,
    pub(super) steps: Vec<u32>,
    pub lr: f32,
}

/// The four texels a direction reads and their bilinear weights.
type Taps = ([usize; 4], [f32; 4]);

impl FarField {
    /// An empty (black, unseen) far field for views through `k` (which sets the automatic
    /// resolution).
    pub fn for_camera(cfg: &FarFieldConfig, k: &PinholeIntrinsics) -> Self {
        let width = match cfg.width {
            0 => ((std::f64::consts::TAU * 0.5 * (k.fx + k.fy)).round() as u32).min(MAX_AUTO_WIDTH),
            w => w,
        };
        Self::new(&FarFieldConfig {
            width,
            ..cfg.clone()
        })
    }

    /// An empty (black, unseen) far field of `cfg.width` texels around (at least 4).
    pub fn new(cfg: &FarFieldConfig) -> Self {
        let width = cfg.width.max(4);
        let height = (width / 2).max(2);
        let n = (width * height) as usize;
        Self {
            width,
            height,
            texels: vec![[0.0; 3]; n],
            seen: vec![false; n],
            grad: vec![[0.0; 3]; n],
            touched: Vec::new(),
            m: vec![[0.0; 3]; n],
            v: vec![[0.0; 3]; n],
            steps: vec![0; n],
            lr: cfg.lr,
        }
    }

    /// A far field from an equirectangular image (as [`FarField::to_image`] writes it); black
    /// texels count as unseen. Fails on an image under 4 × 2 texels.
    pub fn from_image(img: &RgbImage, lr: f32) -> Result<Self, String> {
        if img.width() < 4 || img.height() < 2 {
            return Err(format!(
                "a far field is at least 4x2 texels, this image is {}x{}",
                img.width(),
                img.height()
            ));
        }
        let mut f = Self::new(&FarFieldConfig {
            enabled: true,
            width: img.width(),
            lr,
        });
        // `new` makes the height half the width; a stored map of another aspect is resampled.
        for y in 0..f.height {
            for x in 0..f.width {
                let sy = (y * img.height() / f.height).min(img.height() - 1);
                let px = img.get_pixel(x, sy).0;
                let i = (y * f.width + x) as usize;
                f.texels[i] = px.map(|c| c as f32 / 255.0);
                f.seen[i] = px != [0, 0, 0];
            }
        }
        Ok(f)
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// The map as an 8-bit equirectangular image (unseen texels black).
    pub fn to_image(&self) -> RgbImage {
        RgbImage::from_fn(self.width, self.height, |x, y| {
            let t = self.texels[(y * self.width + x) as usize];
            ::image::Rgb(t.map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
        })
    }

    /// Texels, first and second moments (interleaved rgb, as `f32`s) and Adam step counts:
    /// the state [`GpuFarField`](super::far_gpu::GpuFarField) mirrors on the device.
    pub(super) fn adam_state(&self) -> (&[f32], &[f32], &[f32], &[u32]) {
        (
            bytemuck::cast_slice(&self.texels),
            bytemuck::cast_slice(&self.m),
            bytemuck::cast_slice(&self.v),
            &self.steps,
        )
    }

    /// Replaces the texels (interleaved rgb, `3 × width × height`).
    pub(super) fn set_texels(&mut self, rgb: &[f32]) {
        assert_eq!(rgb.len(), 3 * self.texels.len(), "far-field size");
        self.texels.copy_from_slice(bytemuck::cast_slice(rgb));
    }

    /// Replaces Adam's moments and step counts (as [`FarField::adam_state`] gives them).
    pub(super) fn set_adam_state(&mut self, m: &[f32], v: &[f32], steps: &[u32]) {
        self.m.copy_from_slice(bytemuck::cast_slice(m));
        self.v.copy_from_slice(bytemuck::cast_slice(v));
        self.steps.copy_from_slice(steps);
    }

    /// Fraction of texels some observation has initialised.
    pub fn coverage(&self) -> f64 {
        self.seen.iter().filter(|s| **s).count() as f64 / self.seen.len() as f64
    }

    /// Bilinear taps of a unit direction in the world frame.
    fn taps(&self, d: DVec3) -> Taps {
        let (w, h) = (self.width as f64, self.height as f64);
        let lon = d.x.atan2(d.z);
        let polar = (-d.y).clamp(-1.0, 1.0).acos();
        let u = (lon / std::f64::consts::TAU + 0.5) * w - 0.5;
        let v = polar / std::f64::consts::PI * h - 0.5;
        let (x0, y0) = (u.floor(), v.floor());
        let (fx, fy) = ((u - x0) as f32, (v - y0) as f32);
        let wrap = |x: f64| (x.rem_euclid(w)) as usize;
        let clamp = |y: f64| y.clamp(0.0, h - 1.0) as usize;
        let (xa, xb) = (wrap(x0), wrap(x0 + 1.0));
        let (ya, yb) = (clamp(y0), clamp(y0 + 1.0));
        let row = self.width as usize;
        (
            [ya * row + xa, ya * row + xb, yb * row + xa, yb * row + xb],
            [
                (1.0 - fx) * (1.0 - fy),
                fx * (1.0 - fy),
                (1.0 - fx) * fy,
                fx * fy,
            ],
        )
    }

    /// The colour seen along a world direction (any length but zero).
    pub fn sample(&self, d: DVec3) -> [f32; 3] {
        let (idx, wts) = self.taps(d.normalize());
        let mut c = [0.0; 3];
        for (i, wt) in idx.iter().zip(wts) {
            for (ch, v) in c.iter_mut().enumerate() {
                *v += wt * self.texels[*i][ch];
            }
        }
        c
    }

    /// Each pixel's taps for a camera (pixel centres at +0.5), row-major.
    fn pixel_taps(&self, camera: &Camera) -> Vec<Taps> {
        let k = &camera.intrinsics;
        let r_wc = camera.t_cw.rotation.inverse();
        let (w, h) = (k.width, k.height);
        let mut out = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let ray = DVec3::new(
                    (x as f64 + 0.5 - k.cx) / k.fx,
                    (y as f64 + 0.5 - k.cy) / k.fy,
                    1.0,
                );
                out.push(self.taps((r_wc * ray).normalize()));
            }
        }
        out
    }

    /// The backdrop a camera sees: planar r, g, b (`3 × H × W`), for
    /// [`Rasterizer::forward_over`](super::raster::Rasterizer::forward_over).
    pub fn backdrop_planes(&self, camera: &Camera) -> Vec<f32> {
        let taps = self.pixel_taps(camera);
        let hw = taps.len();
        let mut out = vec![0f32; 3 * hw];
        for (p, (idx, wts)) in taps.iter().enumerate() {
            for (i, wt) in idx.iter().zip(wts) {
                let t = self.texels[*i];
                for ch in 0..3 {
                    out[ch * hw + p] += wt * t[ch];
                }
            }
        }
        out
    }

    /// [`FarField::backdrop_planes`] uploaded.
    pub fn backdrop(&self, ctx: &GpuContext, camera: &Camera) -> wgpu::Buffer {
        ctx.storage_buffer_init("backdrop", &self.backdrop_planes(camera))
    }

    /// Initialises the texels that `keep` pixels of a view look at and no earlier view has
    /// (their colour: the bilinear-weighted mean of those pixels); texels already seen keep
    /// what the optimisation made of them. Unseen texels within [`EXTRAPOLATION`] of the new
    /// ones take the nearest one's colour (a view turned a little beyond what was observed
    /// then sees a plausible sky rather than black; an observation overrides it later).
    /// Returns how many texels were initialised.
    pub fn observe(
        &mut self,
        camera: &Camera,
        rgb: &RgbImage,
        keep: impl Fn(usize) -> bool,
    ) -> usize {
        let taps = self.pixel_taps(camera);
        assert_eq!(
            taps.len(),
            rgb.as_raw().len() / 3,
            "image and camera sizes differ"
        );
        let raw = rgb.as_raw();
        let mut acc: std::collections::HashMap<usize, ([f32; 3], f32)> = Default::default();
        for (p, (idx, wts)) in taps.iter().enumerate() {
            if !keep(p) {
                continue;
            }
            let c: [f32; 3] = std::array::from_fn(|ch| raw[3 * p + ch] as f32 / 255.0);
            for (i, wt) in idx.iter().zip(wts) {
                if *wt > 0.0 && !self.seen[*i] {
                    let e = acc.entry(*i).or_insert(([0.0; 3], 0.0));
                    for (sum, v) in e.0.iter_mut().zip(c) {
                        *sum += wt * v;
                    }
                    e.1 += wt;
                }
            }
        }
        let mut fresh = Vec::new();
        for (i, (sum, wsum)) in acc {
            if wsum > 1e-3 {
                self.texels[i] = sum.map(|s| s / wsum);
                self.seen[i] = true;
                self.restart(i);
                fresh.push(i);
            }
        }
        fresh.sort_unstable();
        let n = fresh.len();
        self.extrapolate(fresh);
        n
    }

    /// A fresh start for Adam on texel `i`: the moments of what it was would pull it back.
    fn restart(&mut self, i: usize) {
        (self.m[i], self.v[i], self.steps[i]) = ([0.0; 3], [0.0; 3], 0);
    }

    /// Breadth-first from `sources` over unseen texels (4-neighbours, wrapping in longitude),
    /// each taking the colour of the texel it was reached from, up to [`EXTRAPOLATION`] of
    /// the width away.
    fn extrapolate(&mut self, sources: Vec<usize>) {
        let (w, h) = (self.width as usize, self.height as usize);
        let radius = ((w as f64 * EXTRAPOLATION) as u32).max(1);
        let mut dist = vec![u32::MAX; w * h];
        let mut queue = std::collections::VecDeque::with_capacity(sources.len());
        for i in sources {
            dist[i] = 0;
            queue.push_back(i);
        }
        while let Some(i) = queue.pop_front() {
            if dist[i] >= radius {
                continue;
            }
            let (x, y) = (i % w, i / w);
            let mut next = [None; 4];
            next[0] = Some(y * w + (x + 1) % w);
            next[1] = Some(y * w + (x + w - 1) % w);
            next[2] = (y > 0).then(|| i - w);
            next[3] = (y + 1 < h).then(|| i + w);
            for j in next.into_iter().flatten() {
                if !self.seen[j] && dist[j] == u32::MAX {
                    dist[j] = dist[i] + 1;
                    self.texels[j] = self.texels[i];
                    self.restart(j);
                    queue.push_back(j);
                }
            }
        }
    }

    /// Adds one view's gradient: `v_color` the loss's planar dL/dC (at least 3 planes of
    /// `H × W`), `final_t` each pixel's transmittance behind the map, `learn` the pixels the
    /// far field may learn from. dL/dF(texel) = Σ_pixels T·dL/dC·(bilinear weight).
    pub fn accumulate(
        &mut self,
        camera: &Camera,
        v_color: &[f32],
        final_t: &[f32],
        learn: impl Fn(usize) -> bool,
    ) {
        let taps = self.pixel_taps(camera);
        let hw = taps.len();
        assert!(
            v_color.len() >= 3 * hw && final_t.len() >= hw,
            "gradient sizes"
        );
        for (p, (idx, wts)) in taps.iter().enumerate() {
            let t = final_t[p];
            if !(t > 0.0) || !learn(p) {
                continue;
            }
            let g: [f32; 3] = std::array::from_fn(|ch| t * v_color[ch * hw + p]);
            if !g.iter().all(|v| v.is_finite()) {
                continue;
            }
            for (i, wt) in idx.iter().zip(wts) {
                if *wt == 0.0 {
                    continue;
                }
                let e = &mut self.grad[*i];
                if *e == [0.0; 3] {
                    self.touched.push(*i as u32);
                }
                for ch in 0..3 {
                    e[ch] += wt * g[ch];
                }
            }
        }
    }

    /// One Adam update of the texels with accumulated gradient (clamped to [0, 1]); clears
    /// the gradient. Returns how many texels moved.
    pub fn step(&mut self) -> usize {
        const B1: f32 = 0.9;
        const B2: f32 = 0.999;
        self.touched.sort_unstable();
        self.touched.dedup();
        let touched = std::mem::take(&mut self.touched);
        for &i in &touched {
            let i = i as usize;
            let g = std::mem::replace(&mut self.grad[i], [0.0; 3]);
            self.steps[i] += 1;
            let t = self.steps[i] as i32;
            let (c1, c2) = (1.0 - B1.powi(t), 1.0 - B2.powi(t));
            let (m, v, texel) = (&mut self.m[i], &mut self.v[i], &mut self.texels[i]);
            for (ch, g) in g.into_iter().enumerate() {
                m[ch] = B1 * m[ch] + (1.0 - B1) * g;
                v[ch] = B2 * v[ch] + (1.0 - B2) * g * g;
                let step = self.lr * (m[ch] / c1) / ((v[ch] / c2).sqrt() + 1e-15);
                texel[ch] = (texel[ch] - step).clamp(0.0, 1.0);
            }
        }
        touched.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se3;

    fn camera(t_cw: Se3) -> Camera {
        Camera {
            t_cw,
            intrinsics: PinholeIntrinsics::new(20.0, 20.0, 16.0, 12.0, 32, 24),
            background: [0.0; 3],
        }
    }

    fn small() -> FarField {
        FarField::new(&FarFieldConfig {
            enabled: true,
            width: 64,
            lr: 0.05,
        })
    }

    /// A texel's centre direction reads exactly that texel; a direction half-way between two
    /// texel centres in longitude reads their mean; longitude wraps at ±π.
    #[test]
    fn bilinear_lookup_and_wrap() {
        let mut f = small();
        let (w, h) = (f.width as usize, f.height as usize);
        let centre = |x: f64, y: f64| {
            let lon = ((x + 0.5) / w as f64 - 0.5) * std::f64::consts::TAU;
            let polar = (y + 0.5) / h as f64 * std::f64::consts::PI;
            DVec3::new(
                polar.sin() * lon.sin(),
                -polar.cos(),
                polar.sin() * lon.cos(),
            )
        };
        f.texels[10 * w + 5] = [1.0, 0.5, 0.25];
        let c = f.sample(centre(5.0, 10.0));
        for (a, b) in c.iter().zip([1.0, 0.5, 0.25]) {
            assert!((a - b).abs() < 1e-5, "{c:?}");
        }
        let c = f.sample(centre(5.5, 10.0));
        assert!((c[0] - 0.5).abs() < 1e-5, "{c:?}");
        // The last column's right neighbour is column 0.
        f.texels[10 * w + (w - 1)] = [0.0, 0.0, 1.0];
        f.texels[10 * w] = [0.0, 0.0, 0.0];
        let c = f.sample(centre(w as f64 - 0.5, 10.0));
        assert!((c[2] - 0.5).abs() < 1e-5, "{c:?}");
    }

    /// No parallax: a translated camera with the same rotation sees the same backdrop.
    #[test]
    fn backdrop_depends_on_rotation_only() {
        let mut f = small();
        for (i, t) in f.texels.iter_mut().enumerate() {
            *t = [(i % 7) as f32 / 7.0, (i % 5) as f32 / 5.0, 0.5];
        }
        let r = Se3::exp([0.0, 0.0, 0.0, 0.1, -0.2, 0.05]);
        let a = f.backdrop_planes(&camera(r));
        let moved = Se3::new(r.rotation, r.translation + DVec3::new(3.0, -1.0, 7.0));
        assert_eq!(a, f.backdrop_planes(&camera(moved)));
        let turned = Se3::exp([0.0, 0.0, 0.0, 0.1, 0.3, 0.05]);
        assert_ne!(a, f.backdrop_planes(&camera(turned)));
    }

    /// Observed pixels initialise unseen texels to their colour, seen ones are kept; the
    /// gradient step moves the backdrop towards a target colour, from learnable pixels only.
    #[test]
    fn observe_then_descend() {
        let mut f = small();
        let cam = camera(Se3::IDENTITY);
        let rgb = RgbImage::from_pixel(32, 24, ::image::Rgb([200, 100, 50]));
        let n = f.observe(&cam, &rgb, |p| p % 32 < 16);
        assert!(n > 0 && f.coverage() > 0.0);
        // Just beyond the observed directions (left of the view, here 64 texels around: up to
        // 4 texels away) the colour is extrapolated, not black; far beyond it stays black.
        let left = |deg: f64| {
            let a = -(0.5 * 32.0f64 / 20.0).atan() - deg.to_radians();
            f.sample(DVec3::new(a.sin(), 0.0, a.cos()))
        };
        assert!(
            (left(10.0)[0] - 200.0 / 255.0).abs() < 1e-3,
            "{:?}",
            left(10.0)
        );
        assert_eq!(left(90.0), [0.0; 3]);
        let seen_before = f.coverage();
        let planes = f.backdrop_planes(&cam);
        let hw = 32 * 24;
        // A pixel on the observed (left) side, well inside it, reads the observed colour.
        let p = 12 * 32 + 4;
        assert!((planes[p] - 200.0 / 255.0).abs() < 1e-3, "{}", planes[p]);
        assert_eq!(f.observe(&cam, &rgb, |p| p % 32 < 16), 0, "already seen");
        assert_eq!(
            f.coverage(),
            seen_before,
            "extrapolated texels are not seen"
        );

        // L = ½ Σ (F − target)² over the right half, T = 1: dL/dC = F − target.
        let target = [0.2f32, 0.9, 0.4];
        let loss = |f: &FarField| {
            let b = f.backdrop_planes(&cam);
            (0..hw)
                .filter(|p| p % 32 >= 16)
                .map(|p| {
                    (0..3)
                        .map(|c| (b[c * hw + p] - target[c]).powi(2))
                        .sum::<f32>()
                })
                .sum::<f32>()
        };
        let before = loss(&f);
        let left_before = f.backdrop_planes(&cam)[p];
        for _ in 0..200 {
            let b = f.backdrop_planes(&cam);
            let v: Vec<f32> = (0..3 * hw).map(|i| b[i] - target[i / hw]).collect();
            // Learn only from the right half, with the left half's gradient present but masked.
            f.accumulate(&cam, &v, &vec![1.0; hw], |p| p % 32 >= 16);
            f.step();
        }
        let after = loss(&f);
        assert!(after < 0.01 * before, "{before} -> {after}");
        assert_eq!(
            f.backdrop_planes(&cam)[p],
            left_before,
            "masked pixels do not learn"
        );
        // Pixels the map covers fully (T = 0) give the far field no gradient.
        let mut g = small();
        g.accumulate(&cam, &vec![1.0; 3 * hw], &vec![0.0; hw], |_| true);
        assert_eq!(g.step(), 0);
    }

    /// The automatic resolution gives a texel per pixel: near the horizon a camera's rays then
    /// reach every texel of the directions it sees, with none left black between them (towards
    /// the poles texels narrow in longitude, and the optimisation fills what rays skip).
    #[test]
    fn automatic_resolution_leaves_no_texel_between_rays() {
        let cfg = FarFieldConfig::default();
        let cam = camera(Se3::IDENTITY);
        let mut f = FarField::for_camera(&cfg, &cam.intrinsics);
        assert_eq!(f.width, (std::f64::consts::TAU * 20.0).round() as u32);
        let rgb = RgbImage::from_pixel(32, 24, ::image::Rgb([90, 90, 90]));
        f.observe(&cam, &rgb, |_| true);
        // A view turned by a fraction of a pixel reads only initialised texels.
        let turned = camera(Se3::exp([0.0, 0.0, 0.0, 0.013, 0.021, 0.0]));
        let b = f.backdrop_planes(&turned);
        let hw = 32 * 24;
        let inner = (2..22).flat_map(|y| (2..30).map(move |x| y * 32 + x));
        for p in inner {
            assert!((b[p] - 90.0 / 255.0).abs() < 1e-4, "pixel {p}: {}", b[p]);
        }
        assert_eq!(b.len(), 3 * hw);
        let big = PinholeIntrinsics::new(2000.0, 2000.0, 960.0, 540.0, 1920, 1080);
        assert_eq!(FarField::for_camera(&cfg, &big).width, MAX_AUTO_WIDTH);
    }

    #[test]
    fn image_round_trip() {
        let mut f = small();
        f.texels[3] = [1.0, 0.0, 0.5];
        f.seen[3] = true;
        let img = f.to_image();
        let g = FarField::from_image(&img, 0.01).unwrap();
        assert!(FarField::from_image(&RgbImage::new(3, 2), 0.01).is_err());
        assert_eq!((g.width, g.height), (f.width, f.height));
        assert!(g.seen[3] && !g.seen[4]);
        assert!((g.texels[3][2] - 128.0 / 255.0).abs() < 1e-6);
    }
}
