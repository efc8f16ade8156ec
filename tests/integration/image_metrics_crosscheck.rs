//! Cross-checks `geogs::eval::image_metrics` against scikit-image itself
//! (`tests/crosscheck/skimage_metrics.py`).
//!
//! Python is `$GEOGS_PYTHON` or `.venv/bin/python` in the crate root; real frames come from
//! `$GEOGS_SHARED_DATA` or `../shared/data`. Without them the tests print "skipping: …" and
//! pass, unless `GEOGS_REQUIRE_CROSSCHECK=1`, in which case they fail.

use std::path::{Path, PathBuf};
use std::process::Command;

use geogs::eval::image_metrics::{evaluate_folders, ImageReport};
use image::{Rgb, RgbImage};

/// Required agreement with scikit-image (in practice the difference is at the ulp level).
const TOLERANCE: f64 = 1e-4;

fn manifest_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn skip(reason: &str) {
    if std::env::var("GEOGS_REQUIRE_CROSSCHECK").as_deref() == Ok("1") {
        panic!("cross-check required (GEOGS_REQUIRE_CROSSCHECK=1) but {reason}");
    }
    geogs::skips::skipped(reason);
}

/// The Python interpreter with numpy, Pillow and scikit-image, or `None` after reporting why not.
fn python() -> Option<PathBuf> {
    let py = std::env::var_os("GEOGS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest_dir().join(".venv/bin/python"));
    if !py.exists() {
        skip(&format!(
            "no Python at {} (set GEOGS_PYTHON or create .venv with numpy and scikit-image)",
            py.display()
        ));
        return None;
    }
    let probe = Command::new(&py)
        .args(["-c", "import numpy, PIL, skimage.metrics"])
        .output();
    match probe {
        Ok(out) if out.status.success() => Some(py),
        Ok(out) => {
            skip(&format!(
                "{} cannot import numpy/PIL/skimage: {}",
                py.display(),
                String::from_utf8_lossy(&out.stderr).trim()
            ));
            None
        }
        Err(e) => {
            skip(&format!("cannot run {}: {e}", py.display()));
            None
        }
    }
}

struct Case {
    name: String,
    reference: RgbImage,
    estimate: RgbImage,
}

fn case(name: &str, reference: RgbImage, estimate: RgbImage) -> Case {
    Case {
        name: format!("{name}.png"),
        reference,
        estimate,
    }
}

/// Deterministic xorshift64 stream.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next_u8(&mut self) -> u8 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 56) as u8
    }
}

fn noise(w: u32, h: u32, seed: u64) -> RgbImage {
    let mut rng = Rng::new(seed);
    RgbImage::from_fn(w, h, |_, _| {
        Rgb([rng.next_u8(), rng.next_u8(), rng.next_u8()])
    })
}

/// `img` plus bounded noise of ±`amp` grey levels.
fn perturb(img: &RgbImage, amp: i32, seed: u64) -> RgbImage {
    let mut rng = Rng::new(seed);
    let mut out = img.clone();
    for p in out.pixels_mut() {
        for c in &mut p.0 {
            let d = i32::from(rng.next_u8()) * (2 * amp + 1) / 256 - amp;
            *c = (i32::from(*c) + d).clamp(0, 255) as u8;
        }
    }
    out
}

fn gradient(w: u32, h: u32, phase: f64) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
        let f = |t: f64| (255.0 * (0.5 + 0.5 * t.sin())).round() as u8;
        Rgb([
            f(3.0 * u + phase),
            f(2.0 * v - phase),
            f(4.0 * (u + v) + 0.5 * phase),
        ])
    })
}

fn constant(w: u32, h: u32, v: [u8; 3]) -> RgbImage {
    RgbImage::from_pixel(w, h, Rgb(v))
}

/// Parses one line `{"psnr": P, "ssim": S}` of the script's output; `null` PSNR is infinity.
/// Numbers are taken from the text and parsed with `str::parse` (correctly rounded), because
/// serde_json without its `float_roundtrip` feature may be off by an ulp, which would hide
/// whether the two implementations agree exactly.
fn parse_line(line: &str) -> (f64, f64) {
    let json: serde_json::Value =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("bad JSON {line:?}: {e}"));
    let field = |key: &str| -> f64 {
        let value = &json[key];
        if value.is_null() {
            return f64::INFINITY;
        }
        assert!(value.is_number(), "{key} in {line:?}");
        let start = line.find(&format!("\"{key}\":")).unwrap() + key.len() + 3;
        let text = line[start..].split([',', '}']).next().unwrap().trim();
        text.parse()
            .unwrap_or_else(|e| panic!("{key} {text:?} in {line:?}: {e}"))
    };
    (field("psnr"), field("ssim"))
}

/// Writes every case as PNG into ref/ and est/ under `dir`, evaluates the folders with geogs
/// and each pair with scikit-image, and asserts agreement. Returns the max |Δ| (PSNR, SSIM).
fn crosscheck(py: &Path, dir: &Path, cases: &[Case]) -> (f64, f64) {
    let (ref_dir, est_dir) = (dir.join("ref"), dir.join("est"));
    std::fs::create_dir_all(&ref_dir).unwrap();
    std::fs::create_dir_all(&est_dir).unwrap();
    let mut args = Vec::new();
    for c in cases {
        c.reference.save(ref_dir.join(&c.name)).unwrap();
        c.estimate.save(est_dir.join(&c.name)).unwrap();
        args.push(ref_dir.join(&c.name));
        args.push(est_dir.join(&c.name));
    }

    let ours: ImageReport = evaluate_folders(&ref_dir, &est_dir).unwrap();
    let script = manifest_dir().join("tests/crosscheck/skimage_metrics.py");
    let out = Command::new(py).arg(&script).args(&args).output().unwrap();
    assert!(
        out.status.success(),
        "{} failed: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let theirs: Vec<(f64, f64)> = stdout.lines().map(parse_line).collect();
    assert_eq!(theirs.len(), cases.len(), "{stdout}");

    let (mut max_psnr, mut max_ssim) = (0.0f64, 0.0f64);
    eprintln!(
        "{:<26} {:>10} {:>10} {:>9} {:>9} {:>9}",
        "case", "size", "PSNR", "|ΔPSNR|", "SSIM", "|ΔSSIM|"
    );
    for (c, sk) in cases.iter().zip(&theirs) {
        let score = ours
            .images
            .iter()
            .find(|s| s.name == c.name)
            .unwrap_or_else(|| panic!("{} missing from report", c.name));
        let (sk_psnr, sk_ssim) = *sk;
        let d_psnr = if score.psnr.is_infinite() && sk_psnr.is_infinite() {
            0.0
        } else {
            (score.psnr - sk_psnr).abs()
        };
        let d_ssim = (score.ssim - sk_ssim).abs();
        let size = format!("{}x{}", c.reference.width(), c.reference.height());
        eprintln!(
            "{:<26} {:>10} {:>10.4} {:>9.1e} {:>9.6} {:>9.1e}",
            c.name, size, score.psnr, d_psnr, score.ssim, d_ssim
        );
        assert!(
            d_psnr <= TOLERANCE,
            "{}: PSNR {} vs skimage {}",
            c.name,
            score.psnr,
            sk_psnr
        );
        assert!(
            d_ssim <= TOLERANCE,
            "{}: SSIM {} vs skimage {}",
            c.name,
            score.ssim,
            sk_ssim
        );
        max_psnr = max_psnr.max(d_psnr);
        max_ssim = max_ssim.max(d_ssim);
    }
    eprintln!("max |ΔPSNR| = {max_psnr:e} dB, max |ΔSSIM| = {max_ssim:e}");
    (max_psnr, max_ssim)
}

#[test]
fn synthetic_images_match_skimage() {
    let Some(py) = python() else { return };
    let n64 = noise(64, 48, 1);
    let odd = noise(37, 23, 2);
    let grad = gradient(80, 60, 0.0);
    let tiny = noise(11, 11, 3);
    let cases = vec![
        case("noise_vs_noise", n64.clone(), noise(64, 48, 9)),
        case("noise_perturbed", n64.clone(), perturb(&n64, 20, 4)),
        case("noise_identical", n64.clone(), n64),
        case("odd_37x23", odd.clone(), perturb(&odd, 8, 5)),
        case("gradient_shift", grad.clone(), gradient(80, 60, 0.3)),
        case("gradient_noisy", grad.clone(), perturb(&grad, 3, 6)),
        case("tiny_11x11", tiny.clone(), perturb(&tiny, 40, 7)),
        case("thin_11x53", noise(11, 53, 8), noise(11, 53, 10)),
        case("wide_150x12", gradient(150, 12, 1.0), noise(150, 12, 11)),
        case(
            "constant_pair",
            constant(30, 20, [40, 90, 200]),
            constant(30, 20, [41, 60, 255]),
        ),
        case(
            "constant_vs_gradient",
            constant(30, 20, [128, 128, 128]),
            gradient(30, 20, 2.0),
        ),
        case(
            "black_vs_white",
            constant(16, 16, [0, 0, 0]),
            constant(16, 16, [255, 255, 255]),
        ),
        case(
            "large_odd_301x203",
            gradient(301, 203, 0.7),
            perturb(&gradient(301, 203, 0.7), 12, 12),
        ),
    ];
    let dir = tempfile::tempdir().unwrap();
    crosscheck(&py, dir.path(), &cases);
}

#[test]
fn icl_scene_pair_matches_skimage() {
    let data = std::env::var_os("GEOGS_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest_dir().join("../shared/data"));
    let mut frames = data.join("icl_livingroom1/image");
    if !frames.join("00000.jpg").is_file() {
        // A clone without ../shared: the committed sample holds the same frames at 320×240,
        // so the cross-check still runs on real images (issue 9: it used to fail `make test`).
        assert!(
            std::env::var("GEOGS_REQUIRE_SHARED_DATA").as_deref() != Ok("1"),
            "GEOGS_REQUIRE_SHARED_DATA=1 but {} is missing",
            frames.display()
        );
        eprintln!(
            "note: {} not found; cross-checking the embedded sample's frames instead",
            frames.display()
        );
        frames = manifest_dir().join("tests/fixtures/icl_livingroom1_60/image");
    }
    let (f0, f1) = (frames.join("00000.jpg"), frames.join("00001.jpg"));
    if !f0.is_file() || !f1.is_file() {
        skip(&format!(
            "ICL frames {} / {} not found",
            f0.display(),
            f1.display()
        ));
        return;
    }
    let Some(py) = python() else { return };
    // Decoded here and handed to Python as PNG, so both sides see the same pixels (Pillow's
    // libjpeg and the `image` crate's decoder may round differently).
    let a = geogs::image::load_rgb(&f0).unwrap();
    let b = geogs::image::load_rgb(&f1).unwrap();
    let cases = vec![
        case("icl_00000_vs_00001", a.clone(), b),
        case("icl_00000_noisy", a.clone(), perturb(&a, 10, 13)),
    ];
    let dir = tempfile::tempdir().unwrap();
    crosscheck(&py, dir.path(), &cases);
}
