//! Scale alignment of a new window's predictions to the previous window through their shared
//! keyframe (paper Eq. 5): ρ = mean over confident pixels of ‖X_prev(u,v)‖ / ‖X_cur(u,v)‖.
//!
//! Both points of a pixel lie on one viewing ray when they are unprojected with one camera, so
//! the ratio of their norms is the ratio of their depths; that is what is computed. Unprojecting
//! each with its own window's predicted camera (the pipeline keeps the first window's) would put
//! a ray-length factor into ρ wherever the focal lengths differ, and compound it over windows.

use crate::prior::FramePrior;

/// The confidence threshold that keeps the `1 − drop` most confident pixels of a map (the
/// reference code drops the 25 % least confident: `drop = 0.25`). Zero confidences never pass.
pub fn confidence_threshold(confidence: &[f32], drop: f64) -> f32 {
    let mut c: Vec<f32> = confidence
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if c.is_empty() {
        return f32::INFINITY;
    }
    c.sort_by(f32::total_cmp);
    let k = ((c.len() as f64 * drop.clamp(0.0, 1.0)).floor() as usize).min(c.len() - 1);
    c[k]
}

/// What the alignment measured.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ScaleEstimate {
    pub rho: f64,
    /// Pixels in 𝒱 (confident in both predictions, with depth in both).
    pub pixels: usize,
}

/// ρ for the shared keyframe as predicted by the previous window (`prev`) and the current one
/// (`cur`), over pixels confident in both (at or above each map's `drop` quantile). `None` when
/// the maps differ in size or no pixel qualifies.
pub fn align_scale(prev: &FramePrior, cur: &FramePrior, drop: f64) -> Option<ScaleEstimate> {
    let (w, h) = (prev.depth.width, prev.depth.height);
    if (cur.depth.width, cur.depth.height) != (w, h) {
        return None;
    }
    let tp = confidence_threshold(&prev.confidence, drop);
    let tc = confidence_threshold(&cur.confidence, drop);
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            if !(prev.confidence[i] >= tp && cur.confidence[i] >= tc) {
                continue;
            }
            let (a, b) = (prev.depth.get(x, y), cur.depth.get(x, y));
            if a.is_finite() && a > 0.0 && b.is_finite() && b > 0.0 {
                sum += a as f64 / b as f64;
                n += 1;
            }
        }
    }
    (n > 0).then(|| ScaleEstimate {
        rho: sum / n as f64,
        pixels: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{PinholeIntrinsics, Se3};
    use crate::image::DepthImage;

    fn prior(depth: Vec<f32>, conf: Vec<f32>, k: PinholeIntrinsics) -> FramePrior {
        FramePrior {
            t_cw: Se3::IDENTITY,
            intrinsics: k,
            depth: DepthImage::new(k.width, k.height, depth),
            confidence: conf,
        }
    }

    #[test]
    fn recovers_a_known_scale_and_ignores_unconfident_pixels() {
        let k = PinholeIntrinsics::new(20.0, 20.0, 8.0, 6.0, 16, 12);
        let n = 16 * 12;
        let d: Vec<f32> = (0..n).map(|i| 1.0 + (i % 7) as f32 * 0.3).collect();
        let mut cur: Vec<f32> = d.iter().map(|z| z / 2.5).collect();
        let conf: Vec<f32> = (0..n).map(|i| 1.0 + (i % 10) as f32).collect();
        // The least confident pixels carry garbage; they must not count.
        for i in 0..n {
            if conf[i] < 2.0 {
                cur[i] = 100.0;
            }
        }
        let est = align_scale(
            &prior(d.clone(), conf.clone(), k),
            &prior(cur, conf.clone(), k),
            0.25,
        )
        .unwrap();
        assert!((est.rho - 2.5).abs() < 1e-5, "{}", est.rho);
        assert!(est.pixels > n / 2 && est.pixels < n);
        // No confident overlap → no estimate.
        let zero = vec![0.0; n];
        assert!(align_scale(&prior(d.clone(), zero, k), &prior(d, conf, k), 0.25).is_none());
    }

    /// The two windows predict the shared keyframe with different cameras (focal lengths 20 and
    /// 30 px): ρ is still the depth scale between them, with no ray-length factor in it.
    #[test]
    fn two_cameras_give_the_true_scale() {
        let k_prev = PinholeIntrinsics::new(20.0, 20.0, 8.0, 6.0, 16, 12);
        let k_cur = PinholeIntrinsics::new(30.0, 28.0, 8.5, 5.5, 16, 12);
        let n = 16 * 12;
        let d: Vec<f32> = (0..n).map(|i| 1.0 + (i % 5) as f32 * 0.4).collect();
        let cur: Vec<f32> = d.iter().map(|z| z / 0.4).collect();
        let conf = vec![1.0; n];
        let est = align_scale(
            &prior(d, conf.clone(), k_prev),
            &prior(cur, conf, k_cur),
            0.25,
        )
        .unwrap();
        assert!((est.rho - 0.4).abs() < 1e-6, "{}", est.rho);
    }

    #[test]
    fn threshold_is_the_quantile_of_positive_confidences() {
        let c = [0.0, 1.0, 2.0, 3.0, 4.0];
        assert_eq!(confidence_threshold(&c, 0.25), 2.0);
        assert_eq!(confidence_threshold(&c, 0.0), 1.0);
        assert_eq!(confidence_threshold(&[0.0, 0.0], 0.25), f32::INFINITY);
    }
}
