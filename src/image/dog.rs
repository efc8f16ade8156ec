//! Where map expansion places new Gaussians (paper §III-C, Eq. DoG): a Difference-of-Gaussians
//! response of the keyframe's image and depth minus that of the current render, on the GPU
//! (`shaders/dog_*.wgsl`, [`DogStage`]) with an f64 CPU reference ([`reference`], the oracle).
//!
//! # What is computed
//! For a source `f` with planes `f_k` (the colour image: r, g, b; the depth map: one plane; the
//! rendered colour: r, g, b):
//!
//! ```text
//! D_f(p) = Σ_k |(G̃_σ1 ∗ f_k)(p) − (G̃_σ2 ∗ f_k)(p)|          0 where f is invalid at p
//! B_f(p) = D_f(p) if border ≤ x < W − border and border ≤ y < H − border, else 0
//! S_f(p) = clamp((1/N)·Σ_{dx² + dy² ≤ R(R+1)} B_f(p + (dx, dy)), 0, 1)   zero outside the image
//! P(p)   = clamp(gain·(S_image + S_depth − S_render), 0, 1)               S_depth optional
//! ```
//!
//! This is the reference code's sampler (`rand < 8·(DoG(img) + DoG(depth) − DoG(render))`, each
//! DoG map border-zeroed, disc-smoothed and clamped to [0, 1] on its own); P is the probability
//! that the sample fires, hence the final clamp. Choices, and where they differ from the
//! reference code (rlgao/GeoGS_SLAM_code, `utils.get_dog_norm`):
//!
//! - **Norm over channels: L1** (Σ_k |·|). The paper writes ‖·‖ without a subscript. The
//!   reference code's blur kernel has shape [1, C, k, k], so its convolution sums the channels
//!   and its `vector_norm(ord=1)` runs over that single channel: |Σ_k DoG(f_k)|, at most ours
//!   and smaller where the channels' DoGs differ in sign (for depth, C = 1, they agree). Its
//!   gain 8 is kept.
//! - **Kernels**: g_σ(d) ∝ exp(−d²/2σ²) for |d| ≤ r = ⌈3σ⌉, normalised, separable
//!   (σ1 = 0.5 → 5 taps, σ2 = 1.5 → 11 taps, the supports of the reference's `6σ+1` rule;
//!   σ = 0 is the identity). The reference's coordinate range `arange(-size//2, size//2+1)`
//!   adds one tap on the negative side and, through PyTorch's `padding="same"` for even
//!   kernels, appears to shift both blurs by one pixel towards +x/+y; our kernels are centred.
//! - **Borders and depth holes: normalised convolution.** `G̃_σ ∗ f = Σ g·m·f / Σ g·m` with the
//!   mask m = 1 inside the image and, for depth, only where depth > 0 and finite (0 marks a
//!   missing measurement). Taps that leave the image or hit a hole drop out and the rest are
//!   renormalised, so a constant region gives exactly 0 up to the image border and around
//!   holes, while real depth edges next to holes still respond. Where the depth itself is
//!   invalid, D = 0. (The reference zero-pads, which only matters within r2 = 5 px of the
//!   border, mostly inside the zeroed band; its VGGT depth has no holes.) The mask of the
//!   colour sources is "inside the image" only.
//! - **Order**: the border (default 4 px) is zeroed before the disc smoothing (radius R = 3,
//!   taps with √(dx² + dy²) ≤ R + ½: N = 37, the mean over them with zero padding), as in the
//!   reference. So P is exactly 0 only within `border − R` pixels of the edge (1 px by
//!   default); a source's response reaches at most R pixels into the zeroed band.
//! - **Units**: depth enters in its own units (metres); the per-term clamp bounds its weight.
//!
//! # Inputs on the GPU
//! Planar f32 like the rest of the crate: colour plane k (r, g, b) at k·H·W, pixel y·W + x;
//! further planes (a render's depth, alpha …) are ignored. Depth is one plane: a buffer of its
//! own ([`DogStage::encode`]) or one plane of a larger buffer such as a
//! [`Target`](crate::splat::loss::Target)'s (r, g, b, depth) ([`DogStage::encode_planes`]).

use std::sync::Arc;

use crate::gpu::kernels::dog_common::{
    DogParams as DogUniform, TERM_DEPTH, TERM_IMAGE, TERM_RENDER,
};
use crate::gpu::kernels::{dog_blur_h, dog_combine, dog_v};
use crate::gpu::{dispatch, grid_1d, GpuContext};

pub use crate::config::DogParams;

/// Largest accepted σ (a 301-tap kernel) and disc radius: beyond them a typo, not a setting.
pub const MAX_SIGMA: f32 = 50.0;
pub const MAX_DISC_RADIUS: u32 = 100;

impl DogParams {
    /// Checks that the σ are finite in [0, [`MAX_SIGMA`]], the gain finite and ≥ 0 and the disc
    /// radius ≤ [`MAX_DISC_RADIUS`].
    pub fn validate(&self) -> Result<(), String> {
        for (name, s) in [("sigma1", self.sigma1), ("sigma2", self.sigma2)] {
            if !(s.is_finite() && (0.0..=MAX_SIGMA).contains(&s)) {
                return Err(format!("DoG {name} = {s} must be in [0, {MAX_SIGMA}]"));
            }
        }
        if !(self.gain.is_finite() && self.gain >= 0.0) {
            return Err(format!("DoG gain = {} must be finite and ≥ 0", self.gain));
        }
        if self.disc_radius > MAX_DISC_RADIUS {
            return Err(format!(
                "DoG disc radius {} exceeds {MAX_DISC_RADIUS}",
                self.disc_radius
            ));
        }
        Ok(())
    }

    /// Number of disc taps N: integer offsets with √(dx² + dy²) ≤ R + ½ (37 for R = 3).
    pub fn disc_count(&self) -> u32 {
        let r = self.disc_radius as i64;
        let lim = r * (r + 1);
        let mut n = 0;
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= lim {
                    n += 1;
                }
            }
        }
        n
    }
}

/// Tap radius of a Gaussian of standard deviation `sigma`: ⌈3σ⌉ (2 for 0.5, 5 for 1.5).
pub fn kernel_radius(sigma: f64) -> usize {
    (3.0 * sigma.max(0.0)).ceil() as usize
}

/// Half kernel `[g(0), g(1), …, g(r)]` of the truncated Gaussian, normalised so that the full
/// kernel g(−r..=r) sums to 1. σ = 0 gives `[1]` (the identity).
pub fn gaussian_taps(sigma: f64) -> Vec<f64> {
    let r = kernel_radius(sigma);
    if r == 0 {
        return vec![1.0];
    }
    let g: Vec<f64> = (0..=r)
        .map(|d| (-((d * d) as f64) / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum = g[0] + 2.0 * g[1..].iter().sum::<f64>();
    g.into_iter().map(|v| v / sum).collect()
}

fn valid_depth(v: f32) -> bool {
    v > 0.0 && v.is_finite()
}

/// The f64 reference of the whole computation (see the module documentation), pixel by pixel
/// with direct 2-D sums: the oracle for [`DogStage`] and a CPU fallback for small images.
pub mod reference {
    use super::{gaussian_taps, valid_depth, DogParams};

    /// D_f: the L1 norm over `channels` planes of `(G̃_σ1 − G̃_σ2) ∗ f` (normalised convolution),
    /// or with `sum_first` the magnitude of their sum. With `depth`, only pixels whose plane 0
    /// is > 0 and finite count and D is 0 elsewhere.
    #[allow(clippy::too_many_arguments)]
    pub fn dog_norm(
        planes: &[f32],
        channels: usize,
        width: usize,
        height: usize,
        depth: bool,
        sigma1: f64,
        sigma2: f64,
        sum_first: bool,
    ) -> Vec<f64> {
        let hw = width * height;
        assert!(planes.len() >= channels * hw, "dog_norm: too few values");
        let (g1, g2) = (gaussian_taps(sigma1), gaussian_taps(sigma2));
        let valid = |q: usize| !depth || valid_depth(planes[q]);
        let blur = |g: &[f64], c: usize, x: usize, y: usize| -> f64 {
            let r = g.len() as i64 - 1;
            let (mut num, mut den) = (0.0, 0.0);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xs, ys) = (x as i64 + dx, y as i64 + dy);
                    if xs < 0 || ys < 0 || xs >= width as i64 || ys >= height as i64 {
                        continue;
                    }
                    let q = ys as usize * width + xs as usize;
                    if !valid(q) {
                        continue;
                    }
                    let w = g[dx.unsigned_abs() as usize] * g[dy.unsigned_abs() as usize];
                    num += w * planes[c * hw + q] as f64;
                    den += w;
                }
            }
            num / den
        };
        let mut out = vec![0.0; hw];
        for y in 0..height {
            for x in 0..width {
                let p = y * width + x;
                if valid(p) {
                    let d = (0..channels).map(|c| blur(&g1, c, x, y) - blur(&g2, c, x, y));
                    out[p] = if sum_first {
                        d.sum::<f64>().abs()
                    } else {
                        d.map(f64::abs).sum()
                    };
                }
            }
        }
        out
    }

    /// S_f from D_f: the border zeroed, the mean over the disc (zero outside the image), clamped
    /// to [0, 1].
    pub fn placement_term(
        dog: &[f64],
        width: usize,
        height: usize,
        border: usize,
        disc_radius: usize,
    ) -> Vec<f64> {
        assert_eq!(dog.len(), width * height);
        let b = |x: usize, y: usize| {
            let inside = x >= border && x + border < width && y >= border && y + border < height;
            if inside {
                dog[y * width + x]
            } else {
                0.0
            }
        };
        let r = disc_radius as i64;
        let lim = r * (r + 1);
        let mut taps = Vec::new();
        for dy in -r..=r {
            for dx in -r..=r {
                if dx * dx + dy * dy <= lim {
                    taps.push((dx, dy));
                }
            }
        }
        let inv_n = 1.0 / taps.len() as f64;
        let mut out = vec![0.0; width * height];
        for y in 0..height {
            for x in 0..width {
                let mut s = 0.0;
                for &(dx, dy) in &taps {
                    let (xs, ys) = (x as i64 + dx, y as i64 + dy);
                    if xs >= 0 && ys >= 0 && xs < width as i64 && ys < height as i64 {
                        s += b(xs as usize, ys as usize);
                    }
                }
                out[y * width + x] = (s * inv_n).clamp(0.0, 1.0);
            }
        }
        out
    }

    /// P = clamp(gain·(S_image + S_depth − S_render), 0, 1), H·W row-major. `image` and `render`
    /// hold at least 3 planes (r, g, b); `depth` one plane, 0 = missing; `None` omits the term.
    pub fn placement_probability(
        image: &[f32],
        depth: Option<&[f32]>,
        render: &[f32],
        width: usize,
        height: usize,
        params: &DogParams,
    ) -> Vec<f64> {
        let (s1, s2) = (params.sigma1 as f64, params.sigma2 as f64);
        let term = |planes: &[f32], channels: usize, is_depth: bool| {
            let sum_first = params.sum_channels_first;
            let d = dog_norm(planes, channels, width, height, is_depth, s1, s2, sum_first);
            placement_term(
                &d,
                width,
                height,
                params.border as usize,
                params.disc_radius as usize,
            )
        };
        let s_img = term(image, 3, false);
        let s_ren = term(render, 3, false);
        let s_dep = depth.map(|d| term(d, 1, true));
        (0..width * height)
            .map(|p| {
                let dep = s_dep.as_ref().map_or(0.0, |s| s[p]);
                (params.gain as f64 * (s_img[p] + dep - s_ren[p])).clamp(0.0, 1.0)
            })
            .collect()
    }
}

/// Stage: the placement probability P (H·W f32) of a keyframe's colour (and optional depth)
/// against the render of the current map from its pose. Records passes only; nothing is read
/// back.
pub struct DogStage {
    ctx: Arc<GpuContext>,
    blur_h: wgpu::ComputePipeline,
    dog_v: wgpu::ComputePipeline,
    combine: wgpu::ComputePipeline,
}

impl DogStage {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self {
            blur_h: ctx.stage_pipeline(&dog_blur_h::KERNEL),
            dog_v: ctx.stage_pipeline(&dog_v::KERNEL),
            combine: ctx.stage_pipeline(&dog_combine::KERNEL),
            ctx,
        }
    }

    /// Records P for `image` and `render` (planar r, g, b at k·H·W; further planes ignored) and
    /// `depth` (one plane of H·W, 0 = missing; `None` omits the depth term). Returns the H·W
    /// f32 buffer P will be written to.
    ///
    /// # Panics
    /// If `params` fail [`DogParams::validate`] or a buffer is smaller than its planes.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        enc: &mut wgpu::CommandEncoder,
        image: &wgpu::Buffer,
        depth: Option<&wgpu::Buffer>,
        render: &wgpu::Buffer,
        width: u32,
        height: u32,
        params: &DogParams,
    ) -> wgpu::Buffer {
        self.encode_planes(
            enc,
            image,
            depth.map(|d| (d, 0)),
            render,
            width,
            height,
            params,
        )
    }

    /// As [`encode`](Self::encode), with the depth as plane `k` of its buffer (elements
    /// k·H·W ..), e.g. `Some((&target.planes, 3))` for a [`Target`](crate::splat::loss::Target).
    #[allow(clippy::too_many_arguments)]
    pub fn encode_planes(
        &self,
        enc: &mut wgpu::CommandEncoder,
        image: &wgpu::Buffer,
        depth: Option<(&wgpu::Buffer, u32)>,
        render: &wgpu::Buffer,
        width: u32,
        height: u32,
        params: &DogParams,
    ) -> wgpu::Buffer {
        if let Err(e) = params.validate() {
            panic!("DogStage: {e}");
        }
        let ctx = &*self.ctx;
        let hw = width as u64 * height as u64;
        let out = ctx.storage_buffer("dog_probability", hw * 4);
        if hw == 0 {
            return out;
        }
        let bytes = |planes: u64| planes * hw * 4;
        assert!(image.size() >= bytes(3), "DogStage: image buffer too small");
        assert!(
            render.size() >= bytes(3),
            "DogStage: render buffer too small"
        );
        if let Some((d, k)) = depth {
            assert!(
                d.size() >= bytes(k as u64 + 1),
                "DogStage: depth buffer has no plane {k}"
            );
        }

        let (g1, g2) = (
            gaussian_taps(params.sigma1 as f64),
            gaussian_taps(params.sigma2 as f64),
        );
        let taps_f32: Vec<f32> = g1.iter().chain(&g2).map(|&v| v as f32).collect();
        let taps = ctx.storage_buffer_init("dog_taps", &taps_f32);
        let base = DogUniform {
            width,
            height,
            planes: 3,
            depth_mask: 0,
            src_offset: 0,
            term: 0,
            r1: (g1.len() - 1) as u32,
            r2: (g2.len() - 1) as u32,
            border: params.border,
            disc_radius: params.disc_radius,
            use_depth: depth.is_some() as u32,
            sum_first: params.sum_channels_first as u32,
            gain: params.gain,
            inv_disc_count: 1.0 / params.disc_count() as f32,
            _pad1: 0.0,
            _pad2: 0.0,
        };
        let terms = ctx.storage_buffer("dog_terms", bytes(3));
        let tmp = ctx.storage_buffer("dog_tmp", bytes(2 * 3 + 2));
        let _span = tracing::trace_span!("dog").entered();
        let pixels = (width * height).max(1);
        let grid = grid_1d(pixels, dog_blur_h::WORKGROUP_SIZE[0]);
        const _: () = assert!(
            dog_blur_h::WORKGROUP_SIZE[0] == dog_v::WORKGROUP_SIZE[0]
                && dog_v::WORKGROUP_SIZE[0] == dog_combine::WORKGROUP_SIZE[0]
        );
        let mut source = |src: &wgpu::Buffer, planes: u32, is_depth: bool, offset: u32, term| {
            let u = ctx.uniform_buffer(
                "dog_params",
                &DogUniform {
                    planes,
                    depth_mask: is_depth as u32,
                    src_offset: offset,
                    term,
                    ..base
                },
            );
            let bg = ctx.bind(
                &self.blur_h,
                &dog_blur_h::Bindings {
                    dp: &u,
                    src,
                    taps: &taps,
                    tmp: &tmp,
                },
            );
            dispatch(enc, &self.blur_h, &bg, grid);
            let bg = ctx.bind(
                &self.dog_v,
                &dog_v::Bindings {
                    dp: &u,
                    src,
                    taps: &taps,
                    tmp: &tmp,
                    terms: &terms,
                },
            );
            dispatch(enc, &self.dog_v, &bg, grid);
            u
        };
        let u = source(image, 3, false, 0, TERM_IMAGE);
        if let Some((d, k)) = depth {
            source(d, 1, true, k * width * height, TERM_DEPTH);
        }
        source(render, 3, false, 0, TERM_RENDER);
        let bg = ctx.bind(
            &self.combine,
            &dog_combine::Bindings {
                dp: &u,
                terms: &terms,
                out: &out,
            },
        );
        dispatch(enc, &self.combine, &bg, grid);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::reference as r;
    use super::*;
    use crate::gpu::test_util::gpu;

    /// Deterministic pseudo-random numbers in [0, 1).
    struct Rng(u64);

    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((self.0 >> 40) as f64 / (1u64 << 24) as f64) as f32
        }
    }

    fn random_planes(rng: &mut Rng, n: usize, amplitude: f32) -> Vec<f32> {
        (0..n).map(|_| amplitude * rng.next()).collect()
    }

    /// Colour planes (3·H·W) whose pixels take `f(x, y)` in every channel.
    fn grey(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> Vec<f32> {
        let one: Vec<f32> = (0..w * h).map(|p| f(p % w, p / w)).collect();
        [one.clone(), one.clone(), one].concat()
    }

    fn run_gpu(
        ctx: &Arc<GpuContext>,
        stage: &DogStage,
        image: &[f32],
        depth: Option<&[f32]>,
        render: &[f32],
        (w, h): (u32, u32),
        params: &DogParams,
    ) -> Vec<f32> {
        let ib = ctx.storage_buffer_init("image", image);
        let rb = ctx.storage_buffer_init("render", render);
        let db = depth.map(|d| ctx.storage_buffer_init("depth", d));
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let out = stage.encode(&mut enc, &ib, db.as_ref(), &rb, w, h, params);
        ctx.queue.submit([enc.finish()]);
        ctx.read_buffer(&out, (w * h) as usize).unwrap()
    }

    fn max_diff(gpu: &[f32], cpu: &[f64]) -> f64 {
        assert_eq!(gpu.len(), cpu.len());
        gpu.iter()
            .zip(cpu)
            .map(|(g, c)| (*g as f64 - c).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn kernels_and_disc_have_the_documented_sizes() {
        let p = DogParams::default();
        assert_eq!(kernel_radius(p.sigma1 as f64), 2);
        assert_eq!(kernel_radius(p.sigma2 as f64), 5);
        for s in [0.5, 1.5, 0.8] {
            let g = gaussian_taps(s);
            let sum = g[0] + 2.0 * g[1..].iter().sum::<f64>();
            assert!((sum - 1.0).abs() < 1e-12);
        }
        assert_eq!(gaussian_taps(0.0), vec![1.0]);
        assert_eq!(p.disc_count(), 37);
        assert_eq!(
            DogParams {
                disc_radius: 0,
                ..p
            }
            .disc_count(),
            1
        );
        assert!(p.validate().is_ok());
        assert!(DogParams {
            sigma2: f32::NAN,
            ..p
        }
        .validate()
        .is_err());
        assert!(DogParams { gain: -1.0, ..p }.validate().is_err());
    }

    #[test]
    fn cpu_step_edge_responds_along_the_edge_only() {
        let (w, h) = (32usize, 24usize);
        let img = grey(w, h, |x, _| if x < 16 { 0.2 } else { 0.8 });
        let flat = grey(w, h, |_, _| 0.5);
        let p = DogParams::default();
        let prob = r::placement_probability(&img, None, &flat, w, h, &p);
        for y in 0..h {
            for x in 0..w {
                let v = prob[y * w + x];
                let inner_row = (4..h - 4).contains(&y);
                if inner_row && (15..=16).contains(&x) {
                    assert!(v > 0.99, "edge ({x},{y}): {v}");
                }
                // Farther than r2 + R = 8 px from the edge the image is flat: exactly 0.
                if !(8..24).contains(&x) {
                    assert!(v.abs() < 1e-12, "flat ({x},{y}): {v}");
                }
            }
        }
        // The raw DoG is zero in flat areas right up to the image border (normalised
        // convolution), and symmetric about the edge.
        let d = r::dog_norm(&img, 3, w, h, false, 0.5, 1.5, false);
        assert!(d[0].abs() < 1e-12 && d[w - 1].abs() < 1e-12);
        assert!((d[5 * w + 15] - d[5 * w + 16]).abs() < 1e-12);
        assert!(d[5 * w + 15] > 0.3);
    }

    #[test]
    fn channels_summed_first_cancel_at_an_edge_of_opposite_changes() {
        // Red turns to green at x = 16 (r falls as g rises): per channel the edge is there,
        // summed over channels it cancels. A grey edge responds the same either way.
        let (w, h) = (32usize, 24usize);
        let hw = w * h;
        let mut img = vec![0f32; 3 * hw];
        for p in 0..hw {
            let right = p % w >= 16;
            img[p] = if right { 0.0 } else { 0.8 };
            img[hw + p] = if right { 0.8 } else { 0.0 };
        }
        let at = 5 * w + 15;
        let l1 = r::dog_norm(&img, 3, w, h, false, 0.5, 1.5, false);
        let summed = r::dog_norm(&img, 3, w, h, false, 0.5, 1.5, true);
        assert!(
            l1[at] > 0.3 && summed[at] < 1e-12,
            "{} {}",
            l1[at],
            summed[at]
        );
        let grey = grey(w, h, |x, _| if x < 16 { 0.2 } else { 0.8 });
        let l1 = r::dog_norm(&grey, 3, w, h, false, 0.5, 1.5, false);
        let summed = r::dog_norm(&grey, 3, w, h, false, 0.5, 1.5, true);
        assert!((l1[at] - summed[at]).abs() < 1e-12);
    }

    #[test]
    fn cpu_depth_holes_do_not_respond_but_depth_edges_do() {
        let (w, h) = (30usize, 20usize);
        let hole = |x: usize, y: usize| (x * 7 + y * 3) % 5 == 0 || (10..13).contains(&x);
        let flat_depth: Vec<f32> = (0..w * h)
            .map(|p| if hole(p % w, p / w) { 0.0 } else { 2.0 })
            .collect();
        let d = r::dog_norm(&flat_depth, 1, w, h, true, 0.5, 1.5, false);
        assert!(d.iter().all(|v| v.abs() < 1e-12));
        let grey_img = grey(w, h, |_, _| 0.3);
        let p = DogParams::default();
        let prob = r::placement_probability(&grey_img, Some(&flat_depth), &grey_img, w, h, &p);
        assert!(prob.iter().all(|v| v.abs() < 1e-12));
        // A real depth step (1 m → 3 m at x = 20) next to the holes still responds.
        let step: Vec<f32> = (0..w * h)
            .map(|q| {
                let (x, y) = (q % w, q / w);
                match (hole(x, y), x < 20) {
                    (true, _) => 0.0,
                    (false, true) => 1.0,
                    (false, false) => 3.0,
                }
            })
            .collect();
        let prob = r::placement_probability(&grey_img, Some(&step), &grey_img, w, h, &p);
        assert!(prob[10 * w + 19] > 0.99 && prob[10 * w + 20] > 0.99);
        assert!(prob[10 * w + 5].abs() < 1e-12);
    }

    #[test]
    fn cpu_border_is_zeroed_before_the_disc() {
        let (w, h) = (20usize, 16usize);
        let mut rng = Rng(7);
        let img = random_planes(&mut rng, 3 * w * h, 1.0);
        let zero = vec![0f32; 3 * w * h];
        let no_disc = DogParams {
            disc_radius: 0,
            ..Default::default()
        };
        let prob = r::placement_probability(&img, None, &zero, w, h, &no_disc);
        for y in 0..h {
            for x in 0..w {
                let inside = (4..w - 4).contains(&x) && (4..h - 4).contains(&y);
                assert_eq!(prob[y * w + x] > 0.0, inside, "({x},{y})");
            }
        }
        // With the radius-3 disc the response reaches 3 px into the band: only the outermost
        // 4 − 3 = 1 px ring (and corners out of the disc's reach) stays exactly 0.
        let prob = r::placement_probability(&img, None, &zero, w, h, &Default::default());
        for y in 0..h {
            for x in 0..w {
                let ring = x == 0 || y == 0 || x == w - 1 || y == h - 1;
                if ring {
                    assert_eq!(prob[y * w + x], 0.0, "({x},{y})");
                }
            }
        }
        assert_eq!(prob[w + 1], 0.0, "corner (1,1) is beyond the disc's reach");
        for (x, y) in [
            (1, h / 2),
            (w - 2, h / 2),
            (w / 2, 1),
            (w / 2, h - 2),
            (3, 3),
        ] {
            assert!(prob[y * w + x] > 0.0, "({x},{y})");
        }
    }

    #[test]
    fn gpu_matches_cpu_on_random_images() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let stage = DogStage::new(ctx.clone());
        let d = DogParams::default();
        let cases = [
            // (seed, size, params, depth, amplitude of render)
            (1u64, (37u32, 29u32), d, true, 1.0f32),
            (2, (37, 29), DogParams { gain: 0.5, ..d }, false, 0.3),
            // gain 1 and a black render: P = S_image, the bare DoG term.
            (3, (37, 29), DogParams { gain: 1.0, ..d }, false, 0.0),
            (
                4,
                (13, 7),
                DogParams {
                    sigma1: 0.8,
                    sigma2: 2.0,
                    gain: 2.0,
                    border: 1,
                    disc_radius: 2,
                    sum_channels_first: false,
                },
                true,
                0.5,
            ),
            (
                5,
                (5, 3),
                DogParams {
                    gain: 0.5,
                    border: 0,
                    disc_radius: 1,
                    ..d
                },
                true,
                0.5,
            ),
            (
                6,
                (1, 1),
                DogParams {
                    border: 0,
                    disc_radius: 0,
                    ..d
                },
                true,
                1.0,
            ),
            (7, (1, 1), d, true, 1.0),
            (8, (5, 3), d, false, 1.0),
            // The reference code's norm: the channels summed first.
            (
                10,
                (37, 29),
                DogParams {
                    gain: 1.0,
                    sum_channels_first: true,
                    ..d
                },
                true,
                0.0,
            ),
            // An empty image records nothing and returns an empty probability map.
            (9, (0, 3), d, true, 1.0),
        ];
        for (seed, (w, h), params, with_depth, amp) in cases {
            let hw = (w * h) as usize;
            let mut rng = Rng(seed);
            // Image planes r g b plus a fourth plane the stage must ignore.
            let image = random_planes(&mut rng, 4 * hw, 1.0);
            let render = random_planes(&mut rng, 3 * hw, amp);
            let depth: Vec<f32> = (0..hw)
                .map(|_| {
                    let v = rng.next();
                    if v < 0.2 {
                        0.0
                    } else {
                        0.5 + 0.4 * v
                    }
                })
                .collect();
            let depth = with_depth.then_some(depth.as_slice());
            let got = run_gpu(&ctx, &stage, &image, depth, &render, (w, h), &params);
            let want =
                r::placement_probability(&image, depth, &render, w as usize, h as usize, &params);
            let diff = max_diff(&got, &want);
            let unsaturated = want.iter().filter(|v| **v > 0.0 && **v < 1.0).count();
            eprintln!(
                "dog seed {seed} {w}x{h} depth={with_depth}: max |gpu − cpu| = {diff:.3e} \
                 ({unsaturated}/{hw} pixels in (0, 1))"
            );
            assert!(diff < 1e-5, "seed {seed}: {diff}");
        }
    }

    #[test]
    fn gpu_step_edge_holes_and_identical_render() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let stage = DogStage::new(ctx.clone());
        let (w, h) = (32usize, 24usize);
        let hw = w * h;
        let p = DogParams::default();
        let img = grey(w, h, |x, _| if x < 16 { 0.2 } else { 0.8 });
        let flat = grey(w, h, |_, _| 0.5);
        let holes: Vec<f32> = (0..hw)
            .map(|q| if (q * 7) % 5 == 0 { 0.0 } else { 2.0 })
            .collect();

        // Step edge, flat render, depth flat with holes: high along the edge, 0 elsewhere.
        let got = run_gpu(
            &ctx,
            &stage,
            &img,
            Some(&holes),
            &flat,
            (w as u32, h as u32),
            &p,
        );
        let want = r::placement_probability(&img, Some(&holes), &flat, w, h, &p);
        eprintln!(
            "dog step edge: max |gpu − cpu| = {:.3e}",
            max_diff(&got, &want)
        );
        assert!(max_diff(&got, &want) < 1e-5);
        for y in 4..h - 4 {
            assert!(got[y * w + 15] > 0.99 && got[y * w + 16] > 0.99, "row {y}");
        }
        for y in 0..h {
            // f32 rounding of the normalised blurs leaves ~1e-6 in flat areas.
            for x in (0..8).chain(24..w) {
                assert!(got[y * w + x].abs() < 1e-5, "({x},{y}) {}", got[y * w + x]);
            }
            // Outer ring: border 4 minus disc radius 3.
            assert_eq!(got[y * w], 0.0);
            assert_eq!(got[y * w + w - 1], 0.0);
        }

        // Depth holes alone (flat colour everywhere): nothing.
        let got = run_gpu(
            &ctx,
            &stage,
            &flat,
            Some(&holes),
            &flat,
            (w as u32, h as u32),
            &p,
        );
        assert!(got.iter().all(|v| v.abs() < 1e-5), "holes respond");

        // The same image as render, no depth term: P = 0.
        let mut rng = Rng(11);
        let noise = random_planes(&mut rng, 3 * hw, 1.0);
        let got = run_gpu(&ctx, &stage, &noise, None, &noise, (w as u32, h as u32), &p);
        assert!(got.iter().all(|v| v.abs() < 1e-6), "identical render");

        // Depth as plane 3 of a (r, g, b, depth) buffer gives the same as its own buffer.
        let step_depth: Vec<f32> = (0..hw)
            .map(|q| if q % w < 20 { 1.0 } else { 3.0 })
            .collect();
        let rgbd = [flat.clone(), step_depth.clone()].concat();
        let tb = ctx.storage_buffer_init("rgbd", &rgbd);
        let fb = ctx.storage_buffer_init("flat", &flat);
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let out = stage.encode_planes(&mut enc, &tb, Some((&tb, 3)), &fb, w as u32, h as u32, &p);
        ctx.queue.submit([enc.finish()]);
        let got: Vec<f32> = ctx.read_buffer(&out, hw).unwrap();
        let want = r::placement_probability(&flat, Some(&step_depth), &flat, w, h, &p);
        assert!(max_diff(&got, &want) < 1e-5);
        assert!(got[10 * w + 19] > 0.99);
    }
}
