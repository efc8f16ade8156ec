//! SO(3) exponential and logarithm on rotation vectors, via quaternions for stability.

use glam::{DMat3, DQuat, DVec3};

/// Below this angle the series expansions are used; at 1e-6 rad their truncation error
/// (θ⁴ terms) is far below f64 resolution.
const SMALL_ANGLE: f64 = 1e-6;

/// Skew-symmetric matrix `[v]×` such that `[v]× w = v × w`.
pub fn hat(v: DVec3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// Rotation for a rotation vector (axis · angle).
pub fn so3_exp(omega: DVec3) -> DQuat {
    let theta = omega.length();
    if theta < SMALL_ANGLE {
        // q ≈ (ω/2, 1), normalised: exact to O(θ³).
        DQuat::from_xyzw(0.5 * omega.x, 0.5 * omega.y, 0.5 * omega.z, 1.0).normalize()
    } else {
        DQuat::from_axis_angle(omega / theta, theta)
    }
}

/// Rotation vector with angle in [0, π] for a unit quaternion.
pub fn so3_log(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < SMALL_ANGLE {
        // θ ≈ 2·s, axis = v/s  ⇒  ω ≈ 2·v / w.
        2.0 * v / q.w
    } else {
        // atan2 keeps precision near both 0 and π, unlike acos(w).
        let theta = 2.0 * s.atan2(q.w);
        v * (theta / s)
    }
}

/// Left Jacobian of SO(3): `J(ω) = I + (1−cos θ)/θ² [ω]× + (θ−sin θ)/θ³ [ω]×²`.
pub fn so3_left_jacobian(omega: DVec3) -> DMat3 {
    let theta2 = omega.length_squared();
    let w = hat(omega);
    let (a, b) = if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = theta2.sqrt();
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    DMat3::IDENTITY + w * a + w * w * b
}

/// Inverse of [`so3_left_jacobian`]: `I − ½[ω]× + (1/θ² − (1+cos θ)/(2θ sin θ)) [ω]×²`.
pub fn so3_left_jacobian_inv(omega: DVec3) -> DMat3 {
    let theta2 = omega.length_squared();
    let w = hat(omega);
    let c = if theta2 < SMALL_ANGLE * SMALL_ANGLE {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let theta = theta2.sqrt();
        1.0 / theta2 - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    DMat3::IDENTITY - w * 0.5 + w * w * c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hat_is_cross_product() {
        let a = DVec3::new(0.3, -1.2, 2.0);
        let b = DVec3::new(-0.7, 0.4, 1.1);
        assert!((hat(a) * b - a.cross(b)).length() < 1e-15);
    }

    #[test]
    fn exp_log_round_trip_including_small_and_near_pi() {
        for omega in [
            DVec3::new(0.1, -0.2, 0.3),
            DVec3::new(1e-9, 2e-9, -1e-9),
            DVec3::ZERO,
            DVec3::new(0.0, 0.0, std::f64::consts::PI - 1e-7),
            DVec3::new(1.0, 2.0, -0.5).normalize() * 3.0,
        ] {
            let back = so3_log(so3_exp(omega));
            assert!((back - omega).length() < 1e-9, "{omega:?} -> {back:?}");
        }
    }

    #[test]
    fn exp_matches_rodrigues() {
        let omega = DVec3::new(0.4, -0.1, 0.9);
        let theta = omega.length();
        let k = hat(omega / theta);
        let r = DMat3::IDENTITY + k * theta.sin() + k * k * (1.0 - theta.cos());
        let q = DMat3::from_quat(so3_exp(omega));
        for c in 0..3 {
            assert!((r.col(c) - q.col(c)).length() < 1e-14);
        }
    }

    #[test]
    fn left_jacobian_inverse_and_finite_difference() {
        let omega = DVec3::new(0.5, 0.2, -0.7);
        let j = so3_left_jacobian(omega);
        let prod = j * so3_left_jacobian_inv(omega);
        for c in 0..3 {
            assert!((prod.col(c) - DMat3::IDENTITY.col(c)).length() < 1e-12);
        }
        // Left Jacobian: exp(ω + δ) ≈ exp(J δ) exp(ω).
        let eps = 1e-6;
        for i in 0..3 {
            let mut d = DVec3::ZERO;
            d[i] = eps;
            let lhs = so3_exp(omega + d);
            let rhs = so3_exp(j * d) * so3_exp(omega);
            assert!(lhs.angle_between(rhs) < 1e-10);
        }
        // Small-angle branch agrees with the closed form just above the cut.
        let tiny = DVec3::new(1e-7, 0.0, 0.0);
        let j_tiny = so3_left_jacobian(tiny);
        assert!((j_tiny.col(1) - DVec3::new(0.0, 1.0, 0.5e-7)).length() < 1e-12);
    }
}
