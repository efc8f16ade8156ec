//! Similarity transforms Sim(3): `x ↦ s R x + t`, tangent (ρ, θ, σ) with `s = e^σ`.
//!
//! Needed because monocular maps are defined up to scale: window alignment and loop-closure
//! corrections are similarities, and ATE with scale correction is a Sim(3) Umeyama fit.

use glam::{DMat3, DQuat, DVec3};

use super::se3::Se3;
use super::so3::{hat, so3_exp, so3_log};

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Sim3 {
    pub rotation: DQuat,
    pub translation: DVec3,
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// Below this the closed forms of W lose precision and the limits are used.
const EPS: f64 = 1e-7;

/// `W(θ, σ)` with `t = W ρ` (Strasdat's thesis, eq. 6.14 and its limits).
fn w_matrix(theta: DVec3, sigma: f64) -> DMat3 {
    let th = theta.length();
    let s = sigma.exp();
    let omega = hat(theta);
    let (a, b, c);
    if sigma.abs() < EPS {
        c = 1.0;
        if th < EPS {
            a = 0.5;
            b = 1.0 / 6.0;
        } else {
            a = (1.0 - th.cos()) / (th * th);
            b = (th - th.sin()) / (th * th * th);
        }
    } else {
        c = (s - 1.0) / sigma;
        if th < EPS {
            a = ((sigma - 1.0) * s + 1.0) / (sigma * sigma);
            b = (s * 0.5 * sigma * sigma + s - 1.0 - sigma * s) / (sigma * sigma * sigma);
        } else {
            let sa = s * th.sin();
            let sb = s * th.cos();
            let cc = th * th + sigma * sigma;
            a = (sa * sigma + (1.0 - sb) * th) / (th * cc);
            b = (c - ((sb - 1.0) * sigma + sa * th) / cc) / (th * th);
        }
    }
    DMat3::IDENTITY * c + omega * a + omega * omega * b
}

impl Sim3 {
    pub const IDENTITY: Sim3 = Sim3 {
        rotation: DQuat::IDENTITY,
        translation: DVec3::ZERO,
        scale: 1.0,
    };

    pub fn new(rotation: DQuat, translation: DVec3, scale: f64) -> Self {
        Self {
            rotation: rotation.normalize(),
            translation,
            scale,
        }
    }

    pub fn from_se3(t: &Se3) -> Self {
        Self::new(t.rotation, t.translation, 1.0)
    }

    /// The rigid part, dropping scale.
    pub fn rigid(&self) -> Se3 {
        Se3::new(self.rotation, self.translation)
    }

    /// `Exp` of `[ρ; θ; σ]`.
    pub fn exp(xi: [f64; 7]) -> Self {
        let rho = DVec3::new(xi[0], xi[1], xi[2]);
        let theta = DVec3::new(xi[3], xi[4], xi[5]);
        let sigma = xi[6];
        Self {
            rotation: so3_exp(theta),
            translation: w_matrix(theta, sigma) * rho,
            scale: sigma.exp(),
        }
    }

    pub fn log(&self) -> [f64; 7] {
        let theta = so3_log(self.rotation);
        let sigma = self.scale.ln();
        let rho = w_matrix(theta, sigma).inverse() * self.translation;
        [rho.x, rho.y, rho.z, theta.x, theta.y, theta.z, sigma]
    }

    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.conjugate();
        let s_inv = 1.0 / self.scale;
        Self {
            rotation: r_inv,
            translation: -(r_inv * self.translation) * s_inv,
            scale: s_inv,
        }
    }

    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.scale * (self.rotation * p) + self.translation
    }

    /// Geodesic interpolation `a · Exp(u · Log(a⁻¹ b))`.
    pub fn interpolate(a: &Sim3, b: &Sim3, u: f64) -> Sim3 {
        let d = (a.inverse() * *b).log();
        *a * Sim3::exp(d.map(|x| x * u))
    }
}

impl std::ops::Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        Sim3 {
            rotation: (self.rotation * rhs.rotation).normalize(),
            translation: self.scale * (self.rotation * rhs.translation) + self.translation,
            scale: self.scale * rhs.scale,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip_all_branches() {
        for xi in [
            [0.3, -0.5, 1.2, 0.2, -0.4, 0.7, 0.3],
            [0.3, -0.5, 1.2, 0.2, -0.4, 0.7, 0.0],
            [0.3, -0.5, 1.2, 0.0, 0.0, 0.0, -0.6],
            [0.3, -0.5, 1.2, 0.0, 0.0, 0.0, 0.0],
            [0.3, -0.5, 1.2, 1e-9, 0.0, 0.0, 1e-9],
        ] {
            let back = Sim3::exp(xi).log();
            for i in 0..7 {
                assert!((back[i] - xi[i]).abs() < 1e-8, "{xi:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn exp_is_continuous_across_branch_cuts() {
        // Values on either side of the small-σ / small-θ cuts must agree to high precision.
        let base = [0.4, -0.3, 0.8, 0.3, 0.1, -0.2, 0.0];
        let mut near = base;
        near[6] = 2e-7;
        let a = Sim3::exp(base);
        let b = Sim3::exp(near);
        assert!((a.translation - b.translation).length() < 1e-6);
        let mut r0 = [0.4, -0.3, 0.8, 0.0, 0.0, 0.0, 0.5];
        let c = Sim3::exp(r0);
        r0[3] = 2e-7;
        let d = Sim3::exp(r0);
        assert!((c.translation - d.translation).length() < 1e-6);
    }

    #[test]
    fn exp_derivative() {
        // d/dε Exp(ε ξ) p |₀ = ρ + θ × p + σ p.
        let xi = [0.3, -0.2, 0.5, 0.1, 0.7, -0.4, 0.25];
        let p = DVec3::new(1.0, -2.0, 0.5);
        let eps = 1e-6;
        let plus = Sim3::exp(xi.map(|x| x * eps)).transform_point(p);
        let minus = Sim3::exp(xi.map(|x| -x * eps)).transform_point(p);
        let fd = (plus - minus) / (2.0 * eps);
        let rho = DVec3::new(xi[0], xi[1], xi[2]);
        let theta = DVec3::new(xi[3], xi[4], xi[5]);
        assert!((fd - (rho + theta.cross(p) + xi[6] * p)).length() < 1e-8);
    }

    #[test]
    fn compose_inverse_interpolate() {
        let a = Sim3::exp([0.3, -0.5, 1.2, 0.2, -0.4, 0.7, 0.3]);
        let b = Sim3::exp([-1.0, 0.5, 0.2, -0.3, 0.1, 0.2, -0.2]);
        let p = DVec3::new(0.5, 1.5, -2.0);
        assert!(
            ((a * b).transform_point(p) - a.transform_point(b.transform_point(p))).length() < 1e-12
        );
        assert!(((a * a.inverse()).transform_point(p) - p).length() < 1e-12);
        let m = Sim3::interpolate(&a, &b, 0.5);
        assert!(((m.scale.ln()) - 0.5 * (a.scale.ln() + b.scale.ln())).abs() < 1e-12);
        let e = Sim3::interpolate(&a, &b, 1.0);
        assert!((e.transform_point(p) - b.transform_point(p)).length() < 1e-10);
    }
}
