//! Hyper-parameters in one typed, serialisable place. Defaults cite where they come from: the
//! paper (GeoGS-SLAM), its reference code (rlgao/GeoGS_SLAM_code, see DESIGN.md) or 3DGS.
//! Later stages (keyframing, windows, expansion, loop closure) add their sections here.

use crate::splat::loss::LossWeights;
use crate::splat::optim::LearningRates;

#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct Config {
    pub optim: OptimConfig,
}

/// The joint photometric + geometric optimisation (paper §III-D).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct OptimConfig {
    /// 0.8·L1 + 0.2·(1 − SSIM) + w·L1_depth, w starting at 0.01 (reference code; λ_SSIM = 0.2
    /// as 3DGS).
    pub loss: LossWeights,
    /// Per step the depth weight is multiplied by this (reference code: 0.9).
    pub depth_weight_decay: f32,
    /// Map learning rates (3DGS's, means from the reference code).
    pub lr: LearningRates,
    /// Camera pose learning rate, per tangent component (reference code: 1e-4).
    pub pose_lr: f64,
    /// Affine exposure learning rate (reference code: 5e-4).
    pub exposure_lr: f64,
    /// Coarse-to-fine pyramid levels (reference code: 2) and how many steps each coarser level
    /// is used before dropping to the next finer one (reference code: 5).
    pub pyramid_levels: usize,
    pub steps_per_level: usize,
    /// Optimisation steps per new keyframe (reference code: 150).
    pub iterations_per_keyframe: usize,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            loss: LossWeights::default(),
            depth_weight_decay: 0.9,
            lr: LearningRates::default(),
            pose_lr: 1e-4,
            exposure_lr: 5e-4,
            pyramid_levels: 2,
            steps_per_level: 5,
            iterations_per_keyframe: 150,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_partial_json_fills_in() {
        let c = Config::default();
        let json = serde_json::to_string(&c).unwrap();
        let back: Config = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);
        let partial: Config = serde_json::from_str(r#"{"optim":{"pose_lr":0.001}}"#).unwrap();
        assert_eq!(partial.optim.pose_lr, 0.001);
        assert_eq!(partial.optim.iterations_per_keyframe, 150);
        assert_eq!(partial.optim.loss.ssim, 0.2);
    }
}
