//! Rendering-quality metrics with scikit-image's definitions, so numbers match published
//! Gaussian-splatting tables:
//!
//! * PSNR: `skimage.metrics.peak_signal_noise_ratio(a, b, data_range=1)` on images scaled to
//!   `[0, 1]` (8-bit values divided by 255), over all pixels and channels.
//! * SSIM: `skimage.metrics.structural_similarity(a, b, data_range=1, gaussian_weights=True,
//!   sigma=1.5, use_sample_covariance=False, channel_axis=2)`: an 11×11 separable Gaussian window
//!   (σ = 1.5, truncated at 3.5σ → radius 5, weights normalised to sum 1), borders extended with
//!   scipy's `mode='reflect'` (half-sample symmetric: `d c b a | a b c d | d c b a`),
//!   C1 = 0.01², C2 = 0.03², population (co)variances, the SSIM map averaged after cropping 5
//!   pixels from every side, per channel, then the channel means averaged.
//!
//! Everything is computed in `f64` in the same operation order as numpy/scipy (including
//! numpy's pairwise summation and numpy 2.x's buffered reduction of the cropped map), so SSIM
//! agrees with scikit-image bit for bit and PSNR to within an ulp (numpy ships its own
//! `log10`). The cross-check in `tests/integration/image_metrics_crosscheck.rs` runs scikit-image itself.
//!
//! Images are [`ImageF64`]: planar `f64` buffers, so that other code (e.g. GPU renderers) can
//! compare its own output against this reference implementation.

use std::fmt;
use std::path::{Path, PathBuf};

use ::image::RgbImage;
use serde::{Serialize, Serializer};

use crate::image::{load_rgb, ImageError};

/// Standard deviation of the SSIM Gaussian window.
pub const SSIM_SIGMA: f64 = 1.5;
/// The window is truncated at this many standard deviations (scikit-image's choice for
/// `gaussian_weights=True`).
pub const SSIM_TRUNCATE: f64 = 3.5;
/// Window radius, `int(SSIM_TRUNCATE * SSIM_SIGMA + 0.5)` as in scipy.ndimage.
pub const SSIM_RADIUS: usize = 5;
/// Window side length; also the smallest image side SSIM accepts.
pub const SSIM_WIN_SIZE: usize = 2 * SSIM_RADIUS + 1;
/// SSIM stabilising constants for `data_range = 1`: `C1 = K1²`, `C2 = K2²`.
pub const SSIM_K1: f64 = 0.01;
pub const SSIM_K2: f64 = 0.03;
/// File extensions (case-insensitive) that [`evaluate_folders`] considers images.
pub const IMAGE_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "ppm"];

#[derive(Debug, thiserror::Error)]
pub enum ImageMetricsError {
    #[error("image sizes differ: {a_width}x{a_height} with {a_channels} channel(s) vs {b_width}x{b_height} with {b_channels} channel(s)")]
    SizeMismatch {
        a_width: usize,
        a_height: usize,
        a_channels: usize,
        b_width: usize,
        b_height: usize,
        b_channels: usize,
    },
    #[error("image is {width}x{height}; SSIM uses an {min}x{min} window and needs at least {min} pixels in each dimension (scikit-image refuses too: \"win_size exceeds image extent\")")]
    TooSmall {
        width: usize,
        height: usize,
        min: usize,
    },
    #[error("image has no pixels ({width}x{height} with {channels} channel(s))")]
    Empty {
        width: usize,
        height: usize,
        channels: usize,
    },
    #[error("pixel buffer has {len} values; {width}x{height} with {channels} channel(s) needs {expected}")]
    BufferLength {
        width: usize,
        height: usize,
        channels: usize,
        len: usize,
        expected: usize,
    },
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error("cannot read directory {path}: {source}")]
    ReadDir {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("no images (.png, .jpg, .jpeg, .ppm) in reference directory {dir}")]
    NoImages { dir: PathBuf },
    #[error("{} reference image(s) have no counterpart with the same file name in {est_dir}: {}", .names.len(), list_names(.names))]
    MissingCounterparts {
        est_dir: PathBuf,
        names: Vec<String>,
    },
    #[error("comparing {reference} with {estimate}: {source}")]
    Pair {
        reference: PathBuf,
        estimate: PathBuf,
        source: Box<ImageMetricsError>,
    },
}

fn list_names(names: &[String]) -> String {
    const SHOWN: usize = 10;
    let mut s = names
        .iter()
        .take(SHOWN)
        .map(String::as_str)
        .collect::<Vec<_>>()
        .join(", ");
    if names.len() > SHOWN {
        s.push_str(&format!(" and {} more", names.len() - SHOWN));
    }
    s
}

/// A planar `f64` image: `data[(c * height + y) * width + x]`. Values are expected in `[0, 1]`
/// (the metrics use `data_range = 1`), but nothing enforces it.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageF64 {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f64>,
}

impl ImageF64 {
    /// Wraps a planar buffer; errors if its length is not `width * height * channels`.
    pub fn new(
        width: usize,
        height: usize,
        channels: usize,
        data: Vec<f64>,
    ) -> Result<Self, ImageMetricsError> {
        let expected = width * height * channels;
        if data.len() != expected {
            return Err(ImageMetricsError::BufferLength {
                width,
                height,
                channels,
                len: data.len(),
                expected,
            });
        }
        Ok(Self {
            width,
            height,
            channels,
            data,
        })
    }

    /// Converts an interleaved buffer (`[y][x][c]`, the layout of `RgbImage` or a GPU readback)
    /// to planar.
    pub fn from_interleaved(
        width: usize,
        height: usize,
        channels: usize,
        data: &[f64],
    ) -> Result<Self, ImageMetricsError> {
        let expected = width * height * channels;
        if data.len() != expected {
            return Err(ImageMetricsError::BufferLength {
                width,
                height,
                channels,
                len: data.len(),
                expected,
            });
        }
        let plane = width * height;
        let mut out = vec![0.0; expected];
        for (i, px) in data.chunks_exact(channels.max(1)).enumerate() {
            for (c, v) in px.iter().enumerate() {
                out[c * plane + i] = *v;
            }
        }
        Self::new(width, height, channels, out)
    }

    /// 8-bit RGB scaled to `[0, 1]` by dividing by 255 (what `img.astype(float) / 255` does).
    pub fn from_rgb8(img: &RgbImage) -> Self {
        let (width, height) = (img.width() as usize, img.height() as usize);
        let plane = width * height;
        let mut data = vec![0.0; plane * 3];
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                data[c * plane + i] = f64::from(px.0[c]) / 255.0;
            }
        }
        Self {
            width,
            height,
            channels: 3,
            data,
        }
    }

    /// One channel, row-major.
    pub fn plane(&self, c: usize) -> &[f64] {
        let n = self.width * self.height;
        &self.data[c * n..(c + 1) * n]
    }

    pub fn get(&self, x: usize, y: usize, c: usize) -> f64 {
        self.data[(c * self.height + y) * self.width + x]
    }

    fn check_same_shape(&self, other: &Self) -> Result<(), ImageMetricsError> {
        if (self.width, self.height, self.channels) != (other.width, other.height, other.channels) {
            return Err(ImageMetricsError::SizeMismatch {
                a_width: self.width,
                a_height: self.height,
                a_channels: self.channels,
                b_width: other.width,
                b_height: other.height,
                b_channels: other.channels,
            });
        }
        Ok(())
    }
}

/// numpy's pairwise summation (`np.add.reduce` on a contiguous float64 array), reproduced
/// operation for operation so sums round exactly as numpy's do.
fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let mut i = 8;
        while i < n - n % 8 {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for v in &a[i..] {
            res += v;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// Sum of a `rows x cols` block that is not contiguous (a cropped view), as numpy 2.x reduces
/// it: whole rows are copied into its 8192-element iteration buffer and each buffer is summed
/// pairwise into the running total. (Other numpy versions differ only in the last ulp.)
fn strided_block_sum(
    data: &[f64],
    stride: usize,
    x0: usize,
    y0: usize,
    cols: usize,
    rows: usize,
) -> f64 {
    const NUMPY_BUFSIZE: usize = 8192;
    let rows_per_chunk = (NUMPY_BUFSIZE / cols).max(1);
    let mut buf = Vec::with_capacity(rows_per_chunk * cols);
    let mut total = 0.0;
    let mut y = y0;
    while y < y0 + rows {
        let y_end = (y + rows_per_chunk).min(y0 + rows);
        buf.clear();
        for yy in y..y_end {
            let start = yy * stride + x0;
            buf.extend_from_slice(&data[start..start + cols]);
        }
        total += pairwise_sum(&buf);
        y = y_end;
    }
    total
}

/// Mean squared error over all pixels and channels. Sizes must match.
pub fn mse(a: &ImageF64, b: &ImageF64) -> Result<f64, ImageMetricsError> {
    a.check_same_shape(b)?;
    if a.data.is_empty() {
        return Err(ImageMetricsError::Empty {
            width: a.width,
            height: a.height,
            channels: a.channels,
        });
    }
    // Squared differences in numpy's interleaved (H, W, C) order, then one pairwise sum, as
    // `np.mean((a - b) ** 2)` does on a contiguous array.
    let plane = a.width * a.height;
    let mut sq = Vec::with_capacity(a.data.len());
    for i in 0..plane {
        for c in 0..a.channels {
            let d = a.data[c * plane + i] - b.data[c * plane + i];
            sq.push(d * d);
        }
    }
    Ok(pairwise_sum(&sq) / sq.len() as f64)
}

/// PSNR in dB with `data_range = 1`: `10 · log10(1 / MSE)`, like
/// `skimage.metrics.peak_signal_noise_ratio`. Identical images give `f64::INFINITY`
/// (reports serialise it as JSON `null`, see [`ImageReport`]).
///
/// # Panics
/// If the images differ in size or are empty; use [`try_psnr`] to get an error instead.
pub fn psnr(a: &ImageF64, b: &ImageF64) -> f64 {
    try_psnr(a, b).unwrap_or_else(|e| panic!("psnr: {e}"))
}

/// [`psnr`] returning an error on a size mismatch or empty images.
pub fn try_psnr(a: &ImageF64, b: &ImageF64) -> Result<f64, ImageMetricsError> {
    let err = mse(a, b)?;
    // 1/0 = inf and log10(inf) = inf: identical images give +inf, as in numpy.
    Ok(10.0 * (1.0 / err).log10())
}

/// The normalised 1-D Gaussian as `scipy.ndimage._gaussian_kernel1d(1.5, 0, 5)`, returned as
/// weights by distance from the centre (`w[0]` centre, `w[k]` at ±k).
fn gaussian_weights() -> [f64; SSIM_RADIUS + 1] {
    let sigma2 = SSIM_SIGMA * SSIM_SIGMA;
    let a = -0.5 / sigma2;
    let mut phi = [0.0; SSIM_WIN_SIZE];
    for (i, p) in phi.iter_mut().enumerate() {
        let x = i as f64 - SSIM_RADIUS as f64;
        *p = (a * (x * x)).exp();
    }
    let sum = pairwise_sum(&phi);
    let mut w = [0.0; SSIM_RADIUS + 1];
    for (k, wk) in w.iter_mut().enumerate() {
        *wk = phi[SSIM_RADIUS + k] / sum;
    }
    w
}

/// Index of sample `i` of a length-`n` line extended with scipy's `mode='reflect'`
/// (half-sample symmetric, period 2n).
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let m = i.rem_euclid(2 * n);
    (if m >= n { 2 * n - 1 - m } else { m }) as usize
}

/// `scipy.ndimage.gaussian_filter(plane, 1.5, mode='reflect', truncate=3.5)`: first along
/// axis 0 (columns), then axis 1 (rows), each pass with scipy's symmetric-kernel loop
/// `out = x[i]·w0 + Σ_{k=R..1} (x[i-k] + x[i+k])·w_k`.
fn gaussian_filter(
    src: &[f64],
    width: usize,
    height: usize,
    w: &[f64; SSIM_RADIUS + 1],
) -> Vec<f64> {
    const R: usize = SSIM_RADIUS;
    let mut tmp = vec![0.0; src.len()];
    for y in 0..height {
        let out = &mut tmp[y * width..(y + 1) * width];
        let centre = &src[y * width..(y + 1) * width];
        for (o, c) in out.iter_mut().zip(centre) {
            *o = c * w[0];
        }
        for k in (1..=R).rev() {
            let up = reflect(y as isize - k as isize, height);
            let down = reflect((y + k) as isize, height);
            let up = &src[up * width..(up + 1) * width];
            let down = &src[down * width..(down + 1) * width];
            for ((o, u), d) in out.iter_mut().zip(up).zip(down) {
                *o += (u + d) * w[k];
            }
        }
    }

    let mut dst = vec![0.0; src.len()];
    let mut line = vec![0.0; width + 2 * R];
    for y in 0..height {
        let row = &tmp[y * width..(y + 1) * width];
        for (i, l) in line.iter_mut().enumerate() {
            *l = row[reflect(i as isize - R as isize, width)];
        }
        let out = &mut dst[y * width..(y + 1) * width];
        for (x, o) in out.iter_mut().enumerate() {
            let l = &line[x..x + 2 * R + 1];
            let mut acc = l[R] * w[0];
            for k in (1..=R).rev() {
                acc += (l[R - k] + l[R + k]) * w[k];
            }
            *o = acc;
        }
    }
    dst
}

/// The full (uncropped) SSIM map of one channel, as scikit-image's `S`.
fn ssim_plane(x: &[f64], y: &[f64], width: usize, height: usize) -> Vec<f64> {
    let w = gaussian_weights();
    let filter = |p: &[f64]| gaussian_filter(p, width, height, &w);
    let ux = filter(x);
    let uy = filter(y);
    let xx: Vec<f64> = x.iter().map(|v| v * v).collect();
    let uxx = filter(&xx);
    drop(xx);
    let yy: Vec<f64> = y.iter().map(|v| v * v).collect();
    let uyy = filter(&yy);
    drop(yy);
    let xy: Vec<f64> = x.iter().zip(y).map(|(a, b)| a * b).collect();
    let uxy = filter(&xy);
    drop(xy);

    let c1 = SSIM_K1 * SSIM_K1;
    let c2 = SSIM_K2 * SSIM_K2;
    (0..x.len())
        .map(|i| {
            let (mx, my) = (ux[i], uy[i]);
            let vx = uxx[i] - mx * mx;
            let vy = uyy[i] - my * my;
            let vxy = uxy[i] - mx * my;
            let a1 = 2.0 * mx * my + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = mx * mx + my * my + c1;
            let b2 = vx + vy + c2;
            (a1 * a2) / (b1 * b2)
        })
        .collect()
}

fn check_ssim_input(a: &ImageF64, b: &ImageF64) -> Result<(), ImageMetricsError> {
    a.check_same_shape(b)?;
    if a.width < SSIM_WIN_SIZE || a.height < SSIM_WIN_SIZE {
        return Err(ImageMetricsError::TooSmall {
            width: a.width,
            height: a.height,
            min: SSIM_WIN_SIZE,
        });
    }
    if a.channels == 0 {
        return Err(ImageMetricsError::Empty {
            width: a.width,
            height: a.height,
            channels: 0,
        });
    }
    Ok(())
}

/// The full-size SSIM map, per channel (same layout as the inputs). Values within
/// [`SSIM_RADIUS`] pixels of the border are affected by the reflected padding; [`ssim`]
/// excludes them.
pub fn ssim_map(a: &ImageF64, b: &ImageF64) -> Result<ImageF64, ImageMetricsError> {
    check_ssim_input(a, b)?;
    let mut data = Vec::with_capacity(a.data.len());
    for c in 0..a.channels {
        data.extend(ssim_plane(a.plane(c), b.plane(c), a.width, a.height));
    }
    ImageF64::new(a.width, a.height, a.channels, data)
}

/// Mean SSIM of each channel (map cropped by [`SSIM_RADIUS`] on every side).
pub fn ssim_channels(a: &ImageF64, b: &ImageF64) -> Result<Vec<f64>, ImageMetricsError> {
    check_ssim_input(a, b)?;
    let (w, h, pad) = (a.width, a.height, SSIM_RADIUS);
    let (cols, rows) = (w - 2 * pad, h - 2 * pad);
    Ok((0..a.channels)
        .map(|c| {
            let map = ssim_plane(a.plane(c), b.plane(c), w, h);
            strided_block_sum(&map, w, pad, pad, cols, rows) / (cols * rows) as f64
        })
        .collect())
}

/// Mean SSIM, scikit-image's `structural_similarity(a, b, data_range=1, gaussian_weights=True,
/// sigma=1.5, use_sample_covariance=False, channel_axis=2)`: the mean of [`ssim_channels`].
/// Errors on a size mismatch or when a side is shorter than [`SSIM_WIN_SIZE`] (11) pixels.
pub fn ssim(a: &ImageF64, b: &ImageF64) -> Result<f64, ImageMetricsError> {
    let per_channel = ssim_channels(a, b)?;
    let mut sum = 0.0;
    for v in &per_channel {
        sum += v;
    }
    Ok(sum / per_channel.len() as f64)
}

/// Serialises a non-finite value (PSNR of identical images) as `null`.
fn serialize_finite<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    finite_or_none(*v).serialize(s)
}

/// `Some(v)` for finite values, `None` for ±inf and NaN: how reports write PSNR to JSON.
pub fn finite_or_none(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

/// Metrics of one reference/estimate pair.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageScore {
    /// File name (shared by the reference and the estimate).
    pub name: String,
    /// dB; `f64::INFINITY` for identical images, serialised as `null`.
    #[serde(serialize_with = "serialize_finite")]
    pub psnr: f64,
    #[serde(serialize_with = "serialize_finite")]
    pub ssim: f64,
}

/// Per-image metrics and their means over a folder pair.
///
/// `mean_psnr` is the mean of the per-image PSNRs (the convention of splatting papers), not the
/// PSNR of the mean MSE; if any pair is identical it is `f64::INFINITY`. Non-finite values are
/// serialised as JSON `null` (serde_json would do the same, but this is explicit and holds for
/// any serde format).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ImageReport {
    pub images: Vec<ImageScore>,
    #[serde(serialize_with = "serialize_finite")]
    pub mean_psnr: f64,
    #[serde(serialize_with = "serialize_finite")]
    pub mean_ssim: f64,
    pub count: usize,
}

impl ImageReport {
    /// Builds the report (means over `images`; NaN when empty).
    pub fn from_scores(images: Vec<ImageScore>) -> Self {
        let count = images.len();
        let n = count as f64;
        let mean_psnr = images.iter().map(|s| s.psnr).sum::<f64>() / n;
        let mean_ssim = images.iter().map(|s| s.ssim).sum::<f64>() / n;
        Self {
            images,
            mean_psnr,
            mean_ssim,
            count,
        }
    }
}

impl fmt::Display for ImageReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mean_label = format!("mean ({} images)", self.count);
        let name_w = self
            .images
            .iter()
            .map(|s| s.name.chars().count())
            .chain([mean_label.len(), "image".len()])
            .max()
            .unwrap_or(5);
        writeln!(
            f,
            "{:<name_w$}  {:>10}  {:>8}",
            "image", "PSNR [dB]", "SSIM"
        )?;
        writeln!(f, "{}", "-".repeat(name_w + 22))?;
        for s in &self.images {
            writeln!(f, "{:<name_w$}  {:>10.4}  {:>8.5}", s.name, s.psnr, s.ssim)?;
        }
        writeln!(f, "{}", "-".repeat(name_w + 22))?;
        write!(
            f,
            "{:<name_w$}  {:>10.4}  {:>8.5}",
            mean_label, self.mean_psnr, self.mean_ssim
        )
    }
}

/// Loads two images (any format [`load_rgb`] reads) and computes PSNR and SSIM; the score is
/// named after the reference's file name. Metric errors (size mismatch, too small) name both
/// files.
pub fn evaluate_pair(ref_path: &Path, est_path: &Path) -> Result<ImageScore, ImageMetricsError> {
    let a = ImageF64::from_rgb8(&load_rgb(ref_path)?);
    let b = ImageF64::from_rgb8(&load_rgb(est_path)?);
    let wrap = |source| ImageMetricsError::Pair {
        reference: ref_path.to_owned(),
        estimate: est_path.to_owned(),
        source: Box::new(source),
    };
    let psnr = try_psnr(&a, &b).map_err(wrap)?;
    let ssim = ssim(&a, &b).map_err(wrap)?;
    let name = ref_path.file_name().map_or_else(
        || ref_path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    Ok(ImageScore { name, psnr, ssim })
}

fn is_image_name(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)))
}

/// Image files directly inside `dir`, sorted by file name.
fn list_images(dir: &Path) -> Result<Vec<PathBuf>, ImageMetricsError> {
    let read_err = |source| ImageMetricsError::ReadDir {
        path: dir.to_owned(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(read_err)? {
        let path = entry.map_err(read_err)?.path();
        if path.is_file() && is_image_name(&path) {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

/// Compares every image in `ref_dir` (.png/.jpg/.jpeg/.ppm, not recursive) with the file of
/// the same name in `est_dir`, in file-name order, using all CPU cores. Errors if `ref_dir`
/// holds no images or any reference image lacks a counterpart (all missing names are listed);
/// extra files in `est_dir` are ignored.
pub fn evaluate_folders(ref_dir: &Path, est_dir: &Path) -> Result<ImageReport, ImageMetricsError> {
    let refs = list_images(ref_dir)?;
    // Read est_dir as well so a missing directory is reported as such.
    let _ = list_images(est_dir)?;
    if refs.is_empty() {
        return Err(ImageMetricsError::NoImages {
            dir: ref_dir.to_owned(),
        });
    }
    let mut pairs = Vec::with_capacity(refs.len());
    let mut missing = Vec::new();
    for r in refs {
        let name = r.file_name().expect("listed files have names").to_owned();
        let e = est_dir.join(&name);
        if e.is_file() {
            pairs.push((r, e));
        } else {
            missing.push(name.to_string_lossy().into_owned());
        }
    }
    if !missing.is_empty() {
        return Err(ImageMetricsError::MissingCounterparts {
            est_dir: est_dir.to_owned(),
            names: missing,
        });
    }

    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(pairs.len());
    let mut results: Vec<Option<Result<ImageScore, ImageMetricsError>>> =
        (0..pairs.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let pairs = &pairs;
                scope.spawn(move || {
                    (t..pairs.len())
                        .step_by(threads)
                        .map(|i| (i, evaluate_pair(&pairs[i].0, &pairs[i].1)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            for (i, r) in h.join().expect("image metric worker panicked") {
                results[i] = Some(r);
            }
        }
    });
    let scores = results
        .into_iter()
        .map(|r| r.expect("every pair evaluated"))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(ImageReport::from_scores(scores))
}

#[cfg(test)]
mod tests;
