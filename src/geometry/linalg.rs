//! Small dense linear algebra that glam does not provide: a 3×3 SVD.
//!
//! One-sided Jacobi (Hestenes) is used because it is accurate to f64 round-off even for tiny
//! singular values, which Umeyama alignment of near-planar trajectories produces.

use glam::{DMat3, DVec3};

/// `A = U · diag(s) · Vᵀ` with `s` sorted descending, `U`, `V` orthogonal (det ±1).
#[derive(Clone, Copy, Debug)]
pub struct Svd3 {
    pub u: DMat3,
    pub s: DVec3,
    pub v: DMat3,
}

pub fn svd3(a: DMat3) -> Svd3 {
    // Work on the columns of B = A·V; rotate pairs until they are mutually orthogonal.
    let mut b = [a.x_axis, a.y_axis, a.z_axis];
    let mut v = [DVec3::X, DVec3::Y, DVec3::Z];
    for _sweep in 0..60 {
        let mut off = 0.0f64;
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            let alpha = b[p].length_squared();
            let beta = b[q].length_squared();
            let gamma = b[p].dot(b[q]);
            if gamma == 0.0 {
                continue;
            }
            off = off.max(gamma.abs() / (alpha * beta).sqrt().max(f64::MIN_POSITIVE));
            let zeta = (beta - alpha) / (2.0 * gamma);
            let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
            let t = if zeta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (1.0 + t * t).sqrt();
            let s = c * t;
            let (bp, bq) = (b[p], b[q]);
            b[p] = bp * c - bq * s;
            b[q] = bp * s + bq * c;
            let (vp, vq) = (v[p], v[q]);
            v[p] = vp * c - vq * s;
            v[q] = vp * s + vq * c;
        }
        if off < 1e-15 {
            break;
        }
    }
    let mut order = [0usize, 1, 2];
    let norms = [b[0].length(), b[1].length(), b[2].length()];
    order.sort_by(|&i, &j| norms[j].total_cmp(&norms[i]));
    let s = DVec3::new(norms[order[0]], norms[order[1]], norms[order[2]]);
    let vm = DMat3::from_cols(v[order[0]], v[order[1]], v[order[2]]);
    // U's columns are the normalised columns of B; complete them where singular values vanish.
    let tiny = s.x.max(f64::MIN_POSITIVE) * 1e-14;
    let u0 = if s.x > tiny {
        b[order[0]] / s.x
    } else {
        DVec3::X
    };
    let u1 = if s.y > tiny {
        b[order[1]] / s.y
    } else {
        u0.any_orthonormal_vector()
    };
    let u2 = if s.z > tiny {
        b[order[2]] / s.z
    } else {
        u0.cross(u1).normalize()
    };
    Svd3 {
        u: DMat3::from_cols(u0, u1, u2),
        s,
        v: vm,
    }
}

/// The rotation closest to `m` in the Frobenius norm (polar decomposition via SVD).
pub fn nearest_rotation(m: DMat3) -> DMat3 {
    let Svd3 { u, v, .. } = svd3(m);
    let d = (u * v.transpose()).determinant().signum();
    u * DMat3::from_diagonal(DVec3::new(1.0, 1.0, d)) * v.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(a: DMat3) {
        let Svd3 { u, s, v } = svd3(a);
        let recon = u * DMat3::from_diagonal(s) * v.transpose();
        let scale = s.x.max(1.0);
        for c in 0..3 {
            assert!((recon.col(c) - a.col(c)).length() < 1e-13 * scale, "{a:?}");
        }
        let utu = u.transpose() * u;
        let vtv = v.transpose() * v;
        for c in 0..3 {
            assert!((utu.col(c) - DMat3::IDENTITY.col(c)).length() < 1e-12);
            assert!((vtv.col(c) - DMat3::IDENTITY.col(c)).length() < 1e-12);
        }
        assert!(s.x >= s.y && s.y >= s.z && s.z >= 0.0);
    }

    #[test]
    fn svd_reconstructs_general_rank_deficient_and_zero() {
        check(DMat3::from_cols_array(&[
            1.0, 2.0, 3.0, -4.0, 5.0, 6.0, 7.0, 8.0, -9.0,
        ]));
        // Rank 2 (planar), rank 1, zero, diagonal with repeated values.
        check(DMat3::from_cols_array(&[
            1.0, 2.0, 0.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0,
        ]));
        check(DMat3::from_cols(
            DVec3::new(1.0, 2.0, 3.0),
            DVec3::new(2.0, 4.0, 6.0),
            DVec3::ZERO,
        ));
        check(DMat3::ZERO);
        check(DMat3::from_diagonal(DVec3::new(2.0, 2.0, 2.0)));
        check(DMat3::from_cols_array(&[
            1e-9, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1e9,
        ]));
    }

    #[test]
    fn nearest_rotation_is_rotation() {
        let m = DMat3::from_cols_array(&[0.9, 0.1, 0.0, -0.1, 1.1, 0.05, 0.0, 0.0, 0.98]);
        let r = nearest_rotation(m);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let rtr = r.transpose() * r;
        for c in 0..3 {
            assert!((rtr.col(c) - DMat3::IDENTITY.col(c)).length() < 1e-12);
        }
    }
}
