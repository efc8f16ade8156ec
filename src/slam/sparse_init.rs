//! A coarse relative pose between two RGB-D keyframes from sparse matches, for loop
//! verification when the current estimate is too far off for dense alignment to converge.
//!
//! A revisit looks like the place it revisits however wrong the drifted poses say it is, so the
//! matches come from the images alone: Shi–Tomasi corners of the reference keyframe tracked into
//! the query by pyramidal Lucas–Kanade with a forward–backward check (`image::flow`), both
//! ends back-projected with their depth, and a rigid transform fitted to the 3D–3D pairs by
//! RANSAC over minimal sets of three (Umeyama without scale), refined on all inliers.

use glam::{DVec2, DVec3};

use crate::geometry::umeyama;
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::flow::{lk_track_pyramids, Pyramid};
use crate::image::GrayImage;
use crate::rng::SeededRng;

use super::odometry::RgbdImage;

pub use crate::config::SparseInitParams;

/// What the sparse estimate found.
#[derive(Clone, Copy, Debug)]
pub struct SparseEstimate {
    /// Maps points from the reference camera into the current one (as `odometry::align`).
    pub t_cur_ref: Se3,
    pub matches: usize,
    pub inliers: usize,
    /// RMS distance of the inlier pairs after the refit, metres.
    pub rmse: f64,
}

/// The pose of `cur` relative to `reference` (both at the resolution of `k`) from tracked
/// corners, or `None` when too few consistent matches exist.
pub fn sparse_relative_pose(
    reference: &RgbdImage,
    cur: &RgbdImage,
    k: &PinholeIntrinsics,
    params: &SparseInitParams,
) -> Option<SparseEstimate> {
    let gray = |i: &RgbdImage| GrayImage::new(i.width, i.height, i.intensity.clone());
    let (a, b) = (gray(reference), gray(cur));
    let corners = params.corners.detect(&a);
    let pa = Pyramid::new(&a, params.lk.max_level, params.lk.window);
    let pb = Pyramid::new(&b, params.lk.max_level, params.lk.window);
    let tracks = lk_track_pyramids(&pa, &pb, &corners, &params.lk);
    let point = |img: &RgbdImage, p: [f32; 2]| {
        // Flow puts pixel centres at integers; the camera at +0.5.
        let (x, y) = (p[0].round(), p[1].round());
        if x < 0.0 || y < 0.0 || x >= img.width as f32 || y >= img.height as f32 {
            return None;
        }
        let z = img.depth[y as usize * img.width as usize + x as usize] as f64;
        let (lo, hi) = params.depth_range;
        (z.is_finite() && z > lo && z < hi)
            .then(|| k.unproject(DVec2::new(p[0] as f64 + 0.5, p[1] as f64 + 0.5), z))
    };
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for (p, q) in corners.iter().zip(&tracks) {
        if let Some(q) = q {
            if let (Some(x), Some(y)) = (point(reference, *p), point(cur, *q)) {
                src.push(x);
                dst.push(y);
            }
        }
    }
    let matches = src.len();
    if matches < params.min_inliers.max(3) {
        return None;
    }
    let fit = |idx: &[usize]| {
        let s: Vec<DVec3> = idx.iter().map(|&i| src[i]).collect();
        let d: Vec<DVec3> = idx.iter().map(|&i| dst[i]).collect();
        umeyama(&s, &d, false).ok().map(|a| a.transform)
    };
    let inliers_of = |t: &crate::geometry::Sim3| -> Vec<usize> {
        (0..matches)
            .filter(|&i| (t.transform_point(src[i]) - dst[i]).length() < params.inlier_distance)
            .collect()
    };
    let mut rng = SeededRng::new(matches as u64);
    let mut best: Vec<usize> = Vec::new();
    for _ in 0..params.ransac_iterations {
        let pick: [usize; 3] = std::array::from_fn(|_| (rng.next_u64() % matches as u64) as usize);
        if pick[0] == pick[1] || pick[1] == pick[2] || pick[0] == pick[2] {
            continue;
        }
        if let Some(t) = fit(&pick) {
            let inl = inliers_of(&t);
            if inl.len() > best.len() {
                best = inl;
            }
        }
    }
    if best.len() < params.min_inliers {
        return None;
    }
    // Refit on the inliers, then once more on the refit's inliers.
    let mut t = fit(&best)?;
    let refined = inliers_of(&t);
    if refined.len() >= params.min_inliers {
        t = fit(&refined)?;
        best = refined;
    }
    let sq: f64 = best
        .iter()
        .map(|&i| (t.transform_point(src[i]) - dst[i]).length_squared())
        .sum();
    Some(SparseEstimate {
        t_cur_ref: Se3::new(t.rotation, t.translation),
        matches,
        inliers: best.len(),
        rmse: (sq / best.len() as f64).sqrt(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Dataset;

    /// The embedded sample and its camera at the tests' 160 × 120.
    fn sample() -> (crate::dataset::SequenceDataset, PinholeIntrinsics) {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let ds = crate::dataset::open_sequence(&root, &Default::default()).unwrap();
        let k = ds.intrinsics().unwrap().scaled_to(160, 120);
        (ds, k)
    }

    fn working(ds: &dyn Dataset, i: usize) -> RgbdImage {
        let f = ds.frame(i).unwrap();
        let p = crate::slam::pipeline::prepare_frame(0.0, f.rgb, f.depth, 160, 120);
        let gray = GrayImage::from_rgb8(&p.rgb).data;
        RgbdImage::new(160, 120, gray, p.depth.unwrap().data)
    }

    /// Real frames ten apart: the sparse estimate is the reference relative pose to about a
    /// centimetre and a degree, without any initial guess; dense alignment started from a
    /// guess 0.5 m and 20° off does not get there (from 25 cm and 8° it still does), started
    /// from the sparse estimate it does.
    #[test]
    fn finds_the_relative_pose_without_a_guess() {
        let (ds, k) = sample();
        let (a, b) = (working(&ds, 20), working(&ds, 30));
        let truth = ds.reference_pose_cw(30).unwrap() * ds.reference_pose_cw(20).unwrap().inverse();
        let est = sparse_relative_pose(&a, &b, &k, &SparseInitParams::default()).unwrap();
        let off = |t: &Se3| {
            let d = t.inverse() * truth;
            (
                d.translation.length(),
                d.rotation.angle_between(glam::DQuat::IDENTITY).to_degrees(),
            )
        };
        let (dt, dr) = off(&est.t_cur_ref);
        eprintln!("sparse: {est:?}, off {dt:.4} m {dr:.2} deg");
        assert!(
            dt < 0.02 && dr < 1.5,
            "off by {dt:.4} m, {dr:.2} deg: {est:?}"
        );
        assert!(est.inliers >= 30 && est.rmse < 0.03, "{est:?}");

        let params = crate::slam::odometry::OdometryParams::default();
        let bad_guess = Se3::exp([0.5, 0.1, 0.0, 0.0, 20f64.to_radians(), 0.0]) * truth;
        let dense = |init: Se3| {
            crate::slam::odometry::align(&a, &b, &k, init, &params)
                .ok()
                .map(|r| off(&r.t_cur_ref))
        };
        let from_guess = dense(bad_guess);
        let from_sparse = dense(est.t_cur_ref).unwrap();
        eprintln!("dense from the bad guess: {from_guess:?}, from sparse: {from_sparse:?}");
        assert!(
            from_sparse.0 < 0.01 && from_sparse.1 < 0.5,
            "{from_sparse:?}"
        );
        assert!(
            from_guess.is_none_or(|(t, r)| t > 0.05 || r > 2.0),
            "dense alignment reached the pose from the bad guess: {from_guess:?}"
        );
    }

    /// Unrelated views (a frame and its mirror image) give no estimate rather than a wrong one.
    #[test]
    fn unrelated_views_give_no_estimate() {
        let (ds, k) = sample();
        let a = working(&ds, 0);
        let flip = |v: &[f32]| -> Vec<f32> {
            (0..v.len())
                .map(|i| {
                    let (x, y) = (i % 160, i / 160);
                    v[y * 160 + (159 - x)]
                })
                .collect()
        };
        let mirrored = RgbdImage::new(160, 120, flip(&a.intensity), flip(&a.depth));
        let est = sparse_relative_pose(&a, &mirrored, &k, &SparseInitParams::default());
        assert!(
            est.is_none_or(|e| e.inliers < 30),
            "an estimate between unrelated views: {est:?}"
        );
    }
}
