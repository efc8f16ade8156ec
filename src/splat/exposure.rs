//! A view's exposure: the colour correction `x = M·C + t` that its render gets before the loss
//! compares it with the view's image, learned per keyframe so that the map need not explain
//! a camera's changing exposure and white balance with its colours (issue 38 item 2). The
//! loss kernel takes the 3×4 matrix `E = [M | t]`; the two-parameter gain is its special case.

pub use crate::config::ExposureModel;

/// `E = [M | t]`, row c = (M[c][0], M[c][1], M[c][2], t[c]).
pub type AffineRows = [[f32; 4]; 3];

/// The identity correction as a 3×4 matrix.
pub const IDENTITY_ROWS: AffineRows = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
];

/// One view's colour correction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Exposure {
    /// `x = e^a·C + b` (b on every channel).
    Gain { a: f32, b: f32 },
    /// `x = M·C + t`, the reference code's per-keyframe `exposure` (3×4, initialised to the
    /// identity, `scene/keyframe.py`).
    Affine(AffineRows),
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure::Gain { a: 0.0, b: 0.0 }
    }
}

impl Exposure {
    /// The identity in the parameterisation `model` learns (`None`: the gain, never moved).
    pub fn identity(model: ExposureModel) -> Self {
        match model {
            ExposureModel::Affine => Exposure::Affine(IDENTITY_ROWS),
            ExposureModel::None | ExposureModel::Gain => Exposure::default(),
        }
    }

    /// `E = [M | t]` as the loss kernel reads it.
    pub fn rows(&self) -> AffineRows {
        match *self {
            Exposure::Gain { a, b } => {
                let g = a.exp();
                [[g, 0.0, 0.0, b], [0.0, g, 0.0, b], [0.0, 0.0, g, b]]
            }
            Exposure::Affine(rows) => rows,
        }
    }

    pub fn is_identity(&self) -> bool {
        self.rows() == IDENTITY_ROWS
    }

    /// The corrected colour of `c`.
    pub fn apply(&self, c: [f32; 3]) -> [f32; 3] {
        let e = self.rows();
        std::array::from_fn(|r| e[r][0] * c[0] + e[r][1] * c[1] + e[r][2] * c[2] + e[r][3])
    }

    /// The mean of two corrections, entry by entry in `E` (the reference code gives a view it
    /// holds out the mean of its neighbouring keyframes' exposures). Gains average as gains.
    pub fn mean(&self, other: &Exposure) -> Exposure {
        match (*self, *other) {
            (Exposure::Gain { a, b }, Exposure::Gain { a: a2, b: b2 }) => Exposure::Gain {
                a: 0.5 * (a + a2),
                b: 0.5 * (b + b2),
            },
            _ => {
                let (x, y) = (self.rows(), other.rows());
                Exposure::Affine(std::array::from_fn(|r| {
                    std::array::from_fn(|k| 0.5 * (x[r][k] + y[r][k]))
                }))
            }
        }
    }
}

/// dL/d(a, b) of a gain from dL/dE (`v_rows`, row by row): `M = e^a·I` and `t = b·1`, so
/// dL/da = e^a·Σ_c dL/dM[c][c] and dL/db = Σ_c dL/dt[c].
pub fn gain_gradient(a: f32, v_rows: &[f32; 12]) -> [f64; 2] {
    let ea = (a as f64).exp();
    let diag = (0..3).map(|c| v_rows[4 * c + c] as f64).sum::<f64>();
    let t = (0..3).map(|c| v_rows[4 * c + 3] as f64).sum::<f64>();
    [ea * diag, t]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gain_is_the_scaled_identity_plus_an_offset() {
        let e = Exposure::Gain { a: 0.5, b: -0.1 };
        let got = e.apply([0.2, 0.4, 0.6]);
        for (g, c) in got.iter().zip([0.2f32, 0.4, 0.6]) {
            assert!((g - (0.5f32.exp() * c - 0.1)).abs() < 1e-6);
        }
        assert!(Exposure::default().is_identity());
        assert!(Exposure::identity(ExposureModel::Affine).is_identity());
        assert!(!e.is_identity());
    }

    #[test]
    fn the_gain_gradient_follows_from_the_matrix_gradient() {
        // L = Σ_r w_r·x_r at C = (0.2, 0.4, 0.6): dL/dE[r] = w_r·(C, 1).
        let (c, w) = ([0.2f64, 0.4, 0.6], [0.3f64, -1.2, 0.7]);
        let mut v = [0f32; 12];
        for r in 0..3 {
            for k in 0..4 {
                v[4 * r + k] = (w[r] * if k < 3 { c[k] } else { 1.0 }) as f32;
            }
        }
        let loss = |a: f64, b: f64| -> f64 {
            let e = Exposure::Gain {
                a: a as f32,
                b: b as f32,
            };
            let x = e.apply(c.map(|v| v as f32));
            (0..3).map(|r| w[r] * x[r] as f64).sum()
        };
        let [da, db] = gain_gradient(0.3, &v);
        let eps = 1e-3;
        let fd_a = (loss(0.3 + eps, 0.1) - loss(0.3 - eps, 0.1)) / (2.0 * eps);
        let fd_b = (loss(0.3, 0.1 + eps) - loss(0.3, 0.1 - eps)) / (2.0 * eps);
        assert!((da - fd_a).abs() < 1e-3, "{da} vs {fd_a}");
        assert!((db - fd_b).abs() < 1e-3, "{db} vs {fd_b}");
    }

    #[test]
    fn the_mean_of_two_corrections_is_taken_entry_by_entry() {
        let a = Exposure::Affine(IDENTITY_ROWS);
        let mut rows = IDENTITY_ROWS;
        rows[0][0] = 2.0;
        rows[2][3] = 0.4;
        let m = a.mean(&Exposure::Affine(rows)).rows();
        assert_eq!(m[0][0], 1.5);
        assert_eq!(m[2][3], 0.2);
        assert_eq!(m[1][1], 1.0);
        assert_eq!(
            Exposure::Gain { a: 0.2, b: 0.0 }.mean(&Exposure::Gain { a: 0.0, b: 0.1 }),
            Exposure::Gain { a: 0.1, b: 0.05 }
        );
    }
}
