//! The joint photometric + geometric optimisation's hyper-parameters (paper §III-D): loss
//! weights, learning rates, steps. `splat::loss` and `splat::optim` re-export the weights and
//! rates for their stages.

/// The joint photometric + geometric optimisation (paper §III-D).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// 0.8·L1 + 0.2·(1 − SSIM) + w·L1_depth, w starting at 0.01 (reference code; λ_SSIM = 0.2
    /// as 3DGS).
    pub loss: LossWeights,
    /// Per step the depth weight is multiplied by this (reference code: 0.9). Here the weight
    /// restarts at each new keyframe and decays over the window's steps; in the reference code
    /// each keyframe has its own weight, decayed by its own steps and never reset.
    pub depth_weight_decay: f32,
    /// Map learning rates (3DGS's, means from the reference code).
    pub lr: LearningRates,
    /// Camera pose learning rate, per tangent component (reference code: 1e-4).
    pub pose_lr: f64,
    /// Affine exposure learning rate (reference code: 5e-4).
    pub exposure_lr: f64,
    /// What colour correction each keyframe learns on its render (issue 38 item 2): none (this
    /// project until issue 38), a gain `e^a·C + b`, or the reference code's 3×4 affine
    /// `M·C + t` (`scene/keyframe.py`). Keyframe renders in evaluation are corrected by
    /// their keyframe's; a held-out view's is the mean of its neighbouring keyframes' (the
    /// reference code's `harmonize_test_exposure`).
    pub exposure: ExposureModel,
    /// Learn each keyframe's target depth as `s·D* + o` in the geometric loss at this rate
    /// (`None`: the depth as given). The reference code learns `depth·s_k + o_k` per keyframe
    /// at 1e-4, so the map is not pulled towards a prior's bias; a depth sensor has none to
    /// speak of.
    pub depth_affine_lr: Option<f64>,
    /// Coarse-to-fine pyramid levels (reference code: 2) and how many steps each coarser level
    /// is used before dropping to the next finer one (reference code: 5). Here the level
    /// restarts for the whole window at each new keyframe; in the reference code it is per
    /// keyframe (one keyframe trains per step): a new keyframe trains at half resolution for its
    /// first 5 steps, then at full resolution for good.
    pub pyramid_levels: usize,
    pub steps_per_level: usize,
    /// Optimisation steps per new keyframe (reference code: 150).
    pub iterations_per_keyframe: usize,
    /// Past keyframes (before the window, drawn uniformly, a new draw each step) that join
    /// each step of the window's optimisation, map only, their poses fixed: regions of closed
    /// windows are refit. 0: the window alone (this project until issue 38). The reference
    /// code trains one keyframe per step, the newest with probability 0.2, else one drawn
    /// uniformly from all keyframes so far (`scene_model.py`); here the window keeps training
    /// together and the draw is added to it.
    pub past_keyframes_per_step: usize,
    /// The map's Adam: moments and whether it is sparse.
    pub map_adam: MapAdamConfig,
    /// Each keyframe keeps its own schedule, counted in the map steps it has trained in (the
    /// reference code's, issue 38 item 6): its depth weight is `loss.depth ·
    /// depth_weight_decay^steps`, never reset, and it trains at the coarse pyramid level for
    /// its own first `steps_per_level` steps, so a new keyframe starts coarse while the
    /// window's older ones stay at full resolution. Off: the whole window restarts both at each
    /// new keyframe (this project until issue 38).
    pub per_keyframe_schedules: bool,
    /// The trainer keeps its buffers from step to step (`gpu::workspace`: no buffer created
    /// per step once the steps repeat) instead of creating them per step. Off: no gain that
    /// lavapipe can measure (BENCHMARKS.md, Rasterizer, 2026-12-22), and it holds a step's
    /// buffers for every view of the window between steps; for a real GPU's measurement
    /// (`geogs bench raster --keep-buffers`).
    pub keep_buffers: bool,
}

/// A keyframe's learned colour correction ([`OptimConfig::exposure`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExposureModel {
    #[default]
    None,
    Gain,
    Affine,
}

/// The map's Adam. Defaults: the reference code's sparse Adam over the Gaussians in view with
/// β (0.5, 0.99) (`scene/optimizers.py`); here "in view" is "received a gradient this step" (a
/// Gaussian every view sees fully occluded stays put, where the reference code's visibility
/// mask would still decay its moments). On ICL living room 1 (211 frames, fast) it gave
/// held-out 31.00 / 31.32 dB against 29.41–30.46 dB over four runs of 3DGS's dense Adam (β 0.9,
/// 0.999), ATE 10.13 / 10.17 mm against 10.31–10.32 (BENCHMARKS.md, Pipeline, 2026-12-21
/// session 6). Monocular runs keep the dense Adam until their seeds are measured
/// ([`Preset::monocular_patch`](crate::config::Preset::monocular_patch)).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapAdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    /// Update only the Gaussians that received a gradient this step.
    pub sparse: bool,
    /// Per step a Gaussian is seen (receives a gradient), its position rate is multiplied by
    /// this, never below a tenth of `lr.mean` (the reference code: 0.99998, `position_lr_decay`
    /// in `config/base.yaml`). `None`: constant (this project until issue 38): over the
    /// 211-frame fast run's ~2 300 map steps the reference's decay lowers a rate by ≤ 4.5 %.
    pub mean_rate_decay: Option<f32>,
}

impl Default for MapAdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.5,
            beta2: 0.99,
            sparse: true,
            mean_rate_decay: None,
        }
    }
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            loss: LossWeights::default(),
            depth_weight_decay: 0.9,
            lr: LearningRates::default(),
            pose_lr: 1e-4,
            exposure_lr: 5e-4,
            exposure: ExposureModel::None,
            depth_affine_lr: None,
            pyramid_levels: 2,
            steps_per_level: 5,
            iterations_per_keyframe: 150,
            past_keyframes_per_step: 0,
            map_adam: MapAdamConfig::default(),
            per_keyframe_schedules: false,
            keep_buffers: false,
        }
    }
}

/// Weights of `w_l1·L1 + w_ssim·(1 − SSIM) + w_depth·L1_depth`. Defaults: the reference code's
/// 0.8 / 0.2 photometric split (3DGS's λ = 0.2) and its initial depth weight 0.01.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossWeights {
    pub l1: f32,
    pub ssim: f32,
    pub depth: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            l1: 0.8,
            ssim: 0.2,
            depth: 0.01,
        }
    }
}

/// Learning rates per parameter group. Defaults are 3DGS's (means 1.6e-4 scaled by the scene,
/// here the reference code's 5e-5; scales 5e-3; rotations 1e-3; colour (f_dc) 2.5e-3;
/// opacity 5e-2).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearningRates {
    pub mean: f32,
    pub log_scale: f32,
    pub rotation: f32,
    pub color: f32,
    pub opacity: f32,
}

impl Default for LearningRates {
    fn default() -> Self {
        Self {
            mean: 5e-5,
            log_scale: 5e-3,
            rotation: 1e-3,
            color: 2.5e-3,
            opacity: 5e-2,
        }
    }
}

impl LearningRates {
    /// Every rate multiplied by `f` (a decay schedule).
    pub fn scaled(&self, f: f32) -> Self {
        Self {
            mean: self.mean * f,
            log_scale: self.log_scale * f,
            rotation: self.rotation * f,
            color: self.color * f,
            opacity: self.opacity * f,
        }
    }
}
