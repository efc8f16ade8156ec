//! Place recognition for loop closure (paper §III-E): a global descriptor per keyframe,
//! compared by cosine similarity. The paper uses MegaLoc; [`GradientThumbnail`] is the
//! model-free descriptor used when no model is given.
//!
//! The model-free descriptor has two parts, each centred and L2-normalised before they are
//! joined: a contrast-normalised 16 × 12 thumbnail (where things are, brightness-invariant) and
//! histograms of unsigned gradient orientation on a 4 × 3 grid of cells (what the structure
//! looks like, robust to small shifts), square-rooted as Hellinger kernels are. Centring each
//! part makes unrelated images score near zero, so one threshold separates revisits from the
//! rest; loop verification keeps what passes it honest.

use ::image::RgbImage;

use crate::image::GrayImage;

/// A global image descriptor for place recognition.
pub trait PlaceDescriptor: Send + Sync {
    /// The name reported in outputs (`metrics.json`, logs).
    fn name(&self) -> &'static str;
    /// An L2-normalised descriptor of `rgb`, or why there is none (a learned model that
    /// failed).
    /// Whether it describes frames as they arrived (a learned model, fed the original images
    /// as upstream does) rather than at the pipeline's working resolution.
    fn wants_full_resolution(&self) -> bool {
        false
    }
    fn describe(&self, rgb: &RgbImage) -> Result<Vec<f32>, String>;
    /// τ_sim: the cosine similarity above which a candidate is taken as a loop.
    fn threshold(&self) -> f32;
}

/// Cosine similarity of two L2-normalised descriptors.
pub fn similarity(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The model-free descriptor (module docs).
#[derive(Clone, Debug)]
pub struct GradientThumbnail {
    /// τ_sim for this descriptor.
    pub threshold: f32,
}

/// Size the image is first brought to (area average): 4 × 4 blocks per thumbnail pixel and
/// 16 × 16 pixels per histogram cell.
const WORK: (usize, usize) = (64, 48);
const THUMB: (usize, usize) = (16, 12);
const CELLS: (usize, usize) = (4, 3);
const BINS: usize = 8;

impl Default for GradientThumbnail {
    /// τ_sim = 0.85: calibrated with `geogs bench place` on ICL-NUIM living room 1, where no
    /// pair of frames more than 0.6 m or 40° apart scores above 0.84 while 37 % of the revisits
    /// (within 0.3 m and 20°, ≥ 30 frames apart) do (BENCHMARKS.md, "Place recognition").
    fn default() -> Self {
        Self { threshold: 0.85 }
    }
}

impl PlaceDescriptor for GradientThumbnail {
    fn name(&self) -> &'static str {
        "gradient-thumbnail"
    }

    fn describe(&self, rgb: &RgbImage) -> Result<Vec<f32>, String> {
        let gray = GrayImage::from_rgb8(rgb);
        let small = area_resize(&gray, WORK.0, WORK.1);
        let thumb = area_resize(&small, THUMB.0, THUMB.1).data;
        let hist = orientation_histograms(&small);
        let mut out = Vec::with_capacity(thumb.len() + hist.len());
        for part in [thumb, hist] {
            out.extend(centred_unit(part));
        }
        let n = out.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            out.iter_mut().for_each(|v| *v /= n);
        }
        Ok(out)
    }

    fn threshold(&self) -> f32 {
        self.threshold
    }
}

/// `v` minus its mean, scaled to unit length; all zeros if it is flat (RMS deviation below
/// 1e-4, far under one 8-bit grey level, so rounding noise is not amplified into a pattern).
fn centred_unit(mut v: Vec<f32>) -> Vec<f32> {
    let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 1e-4 * (v.len() as f32).sqrt() {
        v.iter_mut().for_each(|x| *x /= n);
    } else {
        v.iter_mut().for_each(|x| *x = 0.0);
    }
    v
}

/// Each output pixel the mean of the input over its footprint (partial pixels weighted).
fn area_resize(img: &GrayImage, w: usize, h: usize) -> GrayImage {
    let (sw, sh) = (img.width as usize, img.height as usize);
    let weights = |n_out: usize, n_in: usize| -> Vec<Vec<(usize, f32)>> {
        let scale = n_in as f64 / n_out as f64;
        (0..n_out)
            .map(|o| {
                let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
                (a.floor() as usize..(b.ceil() as usize).min(n_in))
                    .filter_map(|i| {
                        let cover = (b.min(i as f64 + 1.0) - a.max(i as f64)) / scale;
                        (cover > 0.0).then_some((i, cover as f32))
                    })
                    .collect()
            })
            .collect()
    };
    let (wx, wy) = (weights(w, sw), weights(h, sh));
    let mut out = Vec::with_capacity(w * h);
    for ry in &wy {
        for rx in &wx {
            let mut s = 0.0;
            for &(y, fy) in ry {
                for &(x, fx) in rx {
                    s += fy * fx * img.data[y * sw + x];
                }
            }
            out.push(s);
        }
    }
    GrayImage::new(w as u32, h as u32, out)
}

/// Per cell, a histogram of unsigned gradient orientation ([0, π), `BINS` bins, linear
/// interpolation between neighbouring bins) weighted by gradient magnitude, L2-normalised
/// per cell (so that a contrasty cell does not outweigh the rest), square-rooted.
fn orientation_histograms(img: &GrayImage) -> Vec<f32> {
    let (w, h) = (img.width as usize, img.height as usize);
    let (cw, ch) = (w / CELLS.0, h / CELLS.1);
    let mut hist = vec![0.0f32; CELLS.0 * CELLS.1 * BINS];
    let at = |x: usize, y: usize| img.data[y * w + x];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gx = at(x + 1, y) - at(x - 1, y);
            let gy = at(x, y + 1) - at(x, y - 1);
            let m = (gx * gx + gy * gy).sqrt();
            // Below a quarter grey level across two pixels: rounding noise, not structure.
            if m < 1e-3 {
                continue;
            }
            let angle = gy.atan2(gx).rem_euclid(std::f32::consts::PI);
            let pos = angle / std::f32::consts::PI * BINS as f32 - 0.5;
            let b0 = pos.floor();
            let frac = pos - b0;
            let cell = ((y / ch).min(CELLS.1 - 1) * CELLS.0 + (x / cw).min(CELLS.0 - 1)) * BINS;
            let bin = |b: f32| (b as i32).rem_euclid(BINS as i32) as usize;
            hist[cell + bin(b0)] += m * (1.0 - frac);
            hist[cell + bin(b0 + 1.0)] += m * frac;
        }
    }
    for cell in hist.chunks_exact_mut(BINS) {
        let n = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        for v in cell.iter_mut() {
            *v = if n > 0.0 { (*v / n).sqrt() } else { 0.0 };
        }
    }
    hist
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SeededRng;

    /// A textured scene seen through a window at `(ox, oy)` of a larger canvas.
    fn view(canvas: &RgbImage, ox: u32, oy: u32, w: u32, h: u32) -> RgbImage {
        ::image::imageops::crop_imm(canvas, ox, oy, w, h).to_image()
    }

    fn canvas(seed: u64, w: u32, h: u32) -> RgbImage {
        let mut rng = SeededRng::new(seed);
        let blobs: Vec<(f32, f32, f32, [f32; 3])> = (0..40)
            .map(|_| {
                (
                    rng.range(0.0, w as f64) as f32,
                    rng.range(0.0, h as f64) as f32,
                    rng.range(5.0, 30.0) as f32,
                    [
                        rng.range(0.0, 255.0) as f32,
                        rng.range(0.0, 255.0) as f32,
                        rng.range(0.0, 255.0) as f32,
                    ],
                )
            })
            .collect();
        RgbImage::from_fn(w, h, |x, y| {
            let mut c = [60.0f32; 3];
            for (bx, by, r, col) in &blobs {
                let d2 = (x as f32 - bx).powi(2) + (y as f32 - by).powi(2);
                if d2 < r * r {
                    c = *col;
                }
            }
            ::image::Rgb(c.map(|v| v as u8))
        })
    }

    #[test]
    fn descriptors_are_unit_length_and_brightness_invariant() {
        let d = GradientThumbnail::default();
        let img = view(&canvas(1, 400, 300), 0, 0, 160, 120);
        let a = d.describe(&img).unwrap();
        assert!((similarity(&a, &a) - 1.0).abs() < 1e-5);
        let brighter = RgbImage::from_fn(160, 120, |x, y| {
            let p = img.get_pixel(x, y);
            ::image::Rgb(p.0.map(|v| (v as f32 * 0.7 + 40.0) as u8))
        });
        assert!(similarity(&a, &d.describe(&brighter).unwrap()) > 0.98);
        let flat = RgbImage::from_pixel(160, 120, ::image::Rgb([90, 90, 90]));
        assert!(d.describe(&flat).unwrap().iter().all(|v| *v == 0.0));
    }

    /// The same place from a slightly shifted viewpoint scores above the threshold; other
    /// places (other scenes, or far parts of this one) below it.
    #[test]
    fn revisits_score_above_the_threshold_and_other_places_below() {
        let d = GradientThumbnail::default();
        let scene = canvas(2, 640, 240);
        let here = d.describe(&view(&scene, 100, 60, 160, 120)).unwrap();
        let near = d.describe(&view(&scene, 106, 63, 160, 120)).unwrap();
        let far = d.describe(&view(&scene, 420, 60, 160, 120)).unwrap();
        let other = d
            .describe(&view(&canvas(3, 640, 240), 100, 60, 160, 120))
            .unwrap();
        let (s_near, s_far, s_other) = (
            similarity(&here, &near),
            similarity(&here, &far),
            similarity(&here, &other),
        );
        assert!(s_near > d.threshold(), "revisit {s_near}");
        assert!(s_far < d.threshold(), "another part of the scene {s_far}");
        assert!(s_other < d.threshold(), "another scene {s_other}");
        assert!(
            s_far.abs() < 0.5 && s_other.abs() < 0.5,
            "{s_far} {s_other}"
        );
    }

    #[test]
    fn area_resize_keeps_the_mean() {
        let img = GrayImage::from_fn(37, 29, |x, y| ((x * 7 + y * 3) % 11) as f32);
        let small = area_resize(&img, 8, 6);
        let mean = |g: &GrayImage| g.data.iter().sum::<f32>() / g.data.len() as f32;
        assert!((mean(&img) - mean(&small)).abs() < 1e-4);
    }
}
