//! Rigid transforms SE(3): `x ↦ R x + t`, tangent (ρ, θ) with left-multiplied increments.

use glam::{DAffine3, DMat3, DMat4, DQuat, DVec3};

use super::linalg::nearest_rotation;
use super::so3::{so3_exp, so3_left_jacobian, so3_left_jacobian_inv, so3_log};

/// A rigid transform. For a pose `T_cw` it maps world points into the camera frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Se3 {
    /// Unit quaternion (glam order x, y, z, w).
    pub rotation: DQuat,
    pub translation: DVec3,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Se3 {
    pub const IDENTITY: Se3 = Se3 {
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
    };

    pub fn new(rotation: DQuat, translation: DVec3) -> Self {
        Self {
            rotation: rotation.normalize(),
            translation,
        }
    }

    /// `Exp` of a tangent vector `[ρ; θ]`: `R = exp(θ)`, `t = J_l(θ) ρ`.
    pub fn exp(xi: [f64; 6]) -> Self {
        let rho = DVec3::new(xi[0], xi[1], xi[2]);
        let theta = DVec3::new(xi[3], xi[4], xi[5]);
        Self {
            rotation: so3_exp(theta),
            translation: so3_left_jacobian(theta) * rho,
        }
    }

    /// `Log`, the inverse of [`Se3::exp`] for rotation angles below π.
    pub fn log(&self) -> [f64; 6] {
        let theta = so3_log(self.rotation);
        let rho = so3_left_jacobian_inv(theta) * self.translation;
        [rho.x, rho.y, rho.z, theta.x, theta.y, theta.z]
    }

    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.conjugate();
        Self {
            rotation: r_inv,
            translation: -(r_inv * self.translation),
        }
    }

    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    pub fn rotation_matrix(&self) -> DMat3 {
        DMat3::from_quat(self.rotation)
    }

    pub fn to_mat4(&self) -> DMat4 {
        DMat4::from_rotation_translation(self.rotation, self.translation)
    }

    pub fn to_affine(&self) -> DAffine3 {
        DAffine3::from_rotation_translation(self.rotation, self.translation)
    }

    /// From a rotation matrix that may be slightly non-orthonormal (files store a few digits):
    /// the nearest rotation in the Frobenius sense is used.
    pub fn from_rotation_matrix(r: DMat3, translation: DVec3) -> Self {
        Self::new(DQuat::from_mat3(&nearest_rotation(r)), translation)
    }

    pub fn from_affine(a: &DAffine3) -> Self {
        Self::from_rotation_matrix(a.matrix3, a.translation)
    }

    pub fn from_mat4(m: &DMat4) -> Self {
        Self::from_rotation_matrix(DMat3::from_mat4(*m), m.w_axis.truncate())
    }

    /// Geodesic interpolation `a · Exp(s · Log(a⁻¹ b))`; `s = 0` gives `a`, `s = 1` gives `b`.
    pub fn interpolate(a: &Se3, b: &Se3, s: f64) -> Se3 {
        let d = (a.inverse() * *b).log();
        *a * Se3::exp(d.map(|x| x * s))
    }

    /// Rotation angle of this transform in radians, in [0, π].
    pub fn angle(&self) -> f64 {
        so3_log(self.rotation).length()
    }
}

impl std::ops::Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        Se3 {
            rotation: (self.rotation * rhs.rotation).normalize(),
            translation: self.rotation * rhs.translation + self.translation,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Se3 {
        Se3::exp([0.3, -0.5, 1.2, 0.2, -0.4, 0.7])
    }

    #[test]
    fn exp_log_round_trip() {
        for xi in [
            [0.3, -0.5, 1.2, 0.2, -0.4, 0.7],
            [1.0, 2.0, 3.0, 0.0, 0.0, 0.0],
            [1e-9, 0.0, -1e-9, 1e-10, 0.0, 2e-10],
            [0.0, 1.0, 0.0, 0.0, 3.0, 0.0],
        ] {
            let back = Se3::exp(xi).log();
            for i in 0..6 {
                assert!((back[i] - xi[i]).abs() < 1e-9, "{xi:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn compose_inverse_and_matrix_agree() {
        let a = sample();
        let b = Se3::exp([-0.1, 0.2, 0.05, 0.9, 0.1, -0.3]);
        let p = DVec3::new(0.4, -2.0, 3.0);
        let ab = a * b;
        assert!((ab.transform_point(p) - a.transform_point(b.transform_point(p))).length() < 1e-12);
        let m = a.to_mat4() * b.to_mat4();
        assert!((m.transform_point3(p) - ab.transform_point(p)).length() < 1e-12);
        let id = a * a.inverse();
        assert!(id.translation.length() < 1e-12 && id.angle() < 1e-12);
        let back = Se3::from_mat4(&a.to_mat4());
        assert!((back.translation - a.translation).length() < 1e-12);
        assert!(back.rotation.angle_between(a.rotation) < 1e-12);
    }

    #[test]
    fn exp_derivative_is_translation_plus_cross() {
        // d/dε Exp(ε ξ) p |₀ = ρ + θ × p  (left perturbation, MonoGS convention).
        let xi = [0.3, -0.2, 0.5, 0.1, 0.7, -0.4];
        let p = DVec3::new(1.0, -2.0, 0.5);
        let eps = 1e-6;
        let plus = Se3::exp(xi.map(|x| x * eps)).transform_point(p);
        let minus = Se3::exp(xi.map(|x| -x * eps)).transform_point(p);
        let fd = (plus - minus) / (2.0 * eps);
        let rho = DVec3::new(xi[0], xi[1], xi[2]);
        let theta = DVec3::new(xi[3], xi[4], xi[5]);
        assert!((fd - (rho + theta.cross(p))).length() < 1e-8);
    }

    #[test]
    fn interpolation_endpoints_and_midpoint() {
        let a = sample();
        let b = Se3::exp([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]) * a;
        let mid = Se3::interpolate(&a, &b, 0.5);
        let a0 = Se3::interpolate(&a, &b, 0.0);
        let a1 = Se3::interpolate(&a, &b, 1.0);
        assert!((a0.translation - a.translation).length() < 1e-12);
        assert!((a1.translation - b.translation).length() < 1e-12);
        assert!(a1.rotation.angle_between(b.rotation) < 1e-12);
        // Pure world-frame translation: the midpoint is halfway and keeps the rotation.
        assert!((mid.translation - (a.translation + DVec3::new(0.5, 0.0, 0.0))).length() < 1e-12);
        assert!(mid.rotation.angle_between(a.rotation) < 1e-12);
    }

    #[test]
    fn noisy_rotation_matrix_is_projected() {
        let r = DMat3::from_quat(sample().rotation) * 1.0001;
        let t = Se3::from_rotation_matrix(r, DVec3::ZERO);
        assert!((t.rotation.length() - 1.0).abs() < 1e-12);
        assert!(t.rotation.angle_between(sample().rotation) < 1e-9);
    }
}
