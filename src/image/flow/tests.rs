use ::image::RgbImage;

use super::*;
use crate::rng::SeededRng;
use crate::slam::keyframe::{mean_displacement, FlowParams, KeyframeSelector};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// f32 draws from the crate's seeded generator.
struct Rng(SeededRng);
impl Rng {
    fn new(seed: u64) -> Self {
        Self(SeededRng::new(seed))
    }
    fn next_f32(&mut self) -> f32 {
        self.0.uniform() as f32
    }
    fn range(&mut self, lo: f32, hi: f32) -> f32 {
        self.0.range(f64::from(lo), f64::from(hi)) as f32
    }
}

/// An analytic texture — plane waves plus Gaussian blobs over four octaves of size (a rough
/// stand-in for natural images' spectrum, so the coarse pyramid levels have texture too) —
/// that can be rendered at any subpixel shift exactly, without resampling.
pub(crate) struct Texture {
    waves: Vec<[f32; 4]>, // kx, ky, phase, amplitude
    blobs: Vec<[f32; 4]>, // cx, cy, sigma, amplitude
}

impl Texture {
    pub(crate) fn new(seed: u64, w: f32, h: f32, margin: f32) -> Self {
        let mut rng = Rng::new(seed);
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
    pub(crate) fn render(&self, w: u32, h: u32, shift: [f32; 2]) -> GrayImage {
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
pub(crate) fn crop(img: &GrayImage, x0: u32, y0: u32, w: u32, h: u32) -> GrayImage {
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
    let near = |p: [f32; 2], q: [f32; 2]| (p[0] - q[0]).abs() <= 0.5 && (p[1] - q[1]).abs() <= 0.5;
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
    let mut rng = Rng::new(42);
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
            assert!(q[0] >= 0.0 && q[0] <= w as f32 - 1.0 && q[1] >= 0.0 && q[1] <= h as f32 - 1.0);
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
            assert!(q[0] >= 0.0 && q[0] <= w as f32 - 1.0 && q[1] >= 0.0 && q[1] <= h as f32 - 1.0);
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
    let [a, b1, b10] = paths.map(|p| GrayImage::from_rgb8(&crate::image::load_rgb(&p).unwrap()));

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
