//! Umeyama (1991) least-squares alignment of point sets, as evo computes it for ATE.

use glam::{DMat3, DQuat, DVec3};

use super::linalg::{nearest_rotation, svd3};
use super::sim3::Sim3;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum UmeyamaError {
    #[error("alignment needs at least {needed} point pairs, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    #[error("point sets differ in length ({0} vs {1})")]
    LengthMismatch(usize, usize),
    #[error("source points are degenerate (all equal): scale is undefined")]
    Degenerate,
    #[error("points contain NaN or infinity")]
    NonFinite,
}

/// The fitted transform `dst ≈ s·R·src + t`.
#[derive(Clone, Copy, Debug)]
pub struct Alignment {
    pub transform: Sim3,
}

/// Fits `dst ≈ s R src + t` minimising Σ‖dst − (s R src + t)‖²; `with_scale = false` fixes s = 1.
pub fn umeyama(src: &[DVec3], dst: &[DVec3], with_scale: bool) -> Result<Alignment, UmeyamaError> {
    if src.len() != dst.len() {
        return Err(UmeyamaError::LengthMismatch(src.len(), dst.len()));
    }
    let needed = if with_scale { 2 } else { 1 };
    if src.len() < needed {
        return Err(UmeyamaError::TooFewPoints {
            needed,
            got: src.len(),
        });
    }
    if src.iter().chain(dst).any(|p| !p.is_finite()) {
        return Err(UmeyamaError::NonFinite);
    }
    let n = src.len() as f64;
    let mean_src = src.iter().copied().sum::<DVec3>() / n;
    let mean_dst = dst.iter().copied().sum::<DVec3>() / n;
    let var_src = src
        .iter()
        .map(|p| (*p - mean_src).length_squared())
        .sum::<f64>()
        / n;
    let mut cov = DMat3::ZERO;
    for (s, d) in src.iter().zip(dst) {
        let ds = *s - mean_src;
        let dd = *d - mean_dst;
        // outer(dd, ds): column j is dd * ds[j].
        cov += DMat3::from_cols(dd * ds.x, dd * ds.y, dd * ds.z);
    }
    cov *= 1.0 / n;
    let svd = svd3(cov);
    let mut sign = DVec3::ONE;
    if svd.u.determinant() * svd.v.determinant() < 0.0 {
        sign.z = -1.0;
    }
    let r = svd.u * DMat3::from_diagonal(sign) * svd.v.transpose();
    let scale = if with_scale {
        if var_src <= 0.0 {
            return Err(UmeyamaError::Degenerate);
        }
        svd.s.dot(sign) / var_src
    } else {
        1.0
    };
    // Re-project: R is orthonormal to round-off already; this keeps the quaternion exact.
    let rotation = DQuat::from_mat3(&nearest_rotation(r));
    let r_q = DMat3::from_quat(rotation);
    let translation = mean_dst - scale * (r_q * mean_src);
    Ok(Alignment {
        transform: Sim3::new(rotation, translation, scale),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<DVec3> {
        (0..20)
            .map(|i| {
                let f = i as f64;
                DVec3::new(
                    (f * 0.7).sin() * 2.0,
                    (f * 0.3).cos(),
                    f * 0.1 - (f * 1.3).sin(),
                )
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_similarity() {
        let truth = Sim3::exp([0.5, -1.0, 2.0, 0.3, -0.8, 1.1, 0.4]);
        let src = cloud();
        let dst: Vec<_> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let fit = umeyama(&src, &dst, true).unwrap().transform;
        assert!((fit.scale - truth.scale).abs() < 1e-12);
        assert!(fit.rotation.angle_between(truth.rotation) < 1e-12);
        assert!((fit.translation - truth.translation).length() < 1e-12);
        let rigid = umeyama(&src, &dst, false).unwrap().transform;
        assert_eq!(rigid.scale, 1.0);
        assert!(rigid.rotation.angle_between(truth.rotation) < 1e-12);
    }

    #[test]
    fn planar_points_give_a_proper_rotation() {
        // All points in z = 0: the covariance has rank 2; the reflection must be avoided.
        let src: Vec<_> = cloud().iter().map(|p| DVec3::new(p.x, p.y, 0.0)).collect();
        let truth = Sim3::exp([0.1, 0.2, 0.3, 0.0, 0.0, 0.9, 0.0]);
        let dst: Vec<_> = src.iter().map(|p| truth.transform_point(*p)).collect();
        let fit = umeyama(&src, &dst, true).unwrap().transform;
        assert!(fit.rotation.angle_between(truth.rotation) < 1e-10);
        assert!((fit.scale - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = vec![DVec3::ONE; 3];
        assert_eq!(umeyama(&p, &p, true).unwrap_err(), UmeyamaError::Degenerate);
        assert!(matches!(
            umeyama(&p[..1], &p[..1], true),
            Err(UmeyamaError::TooFewPoints { .. })
        ));
        assert!(matches!(
            umeyama(&p, &p[..2], true),
            Err(UmeyamaError::LengthMismatch(3, 2))
        ));
        let nan = vec![DVec3::NAN, DVec3::ONE];
        assert_eq!(
            umeyama(&nan, &nan, false).unwrap_err(),
            UmeyamaError::NonFinite
        );
    }
}
