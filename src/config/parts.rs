//! The parts of [`PipelineConfig`](super::PipelineConfig) that have a section of their own,
//! in the order of its fields: keyframing's optical flow (corners, Lucas–Kanade) and backfill,
//! the RGB-D odometry, map expansion (with its DoG sampler) and pruning, the far field, loop
//! closure (with its sparse initialisation). Their behaviour stays beside the code that uses
//! them (`image::flow`, `image::dog`, `slam::*`, `splat::far`), which re-exports them.

/// Corner detection + tracking settings for displacement measurement.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlowParams {
    pub corners: CornerParams,
    pub lk: LkParams,
    /// Fewer surviving tracks than this (10, as the reference) means the displacement cannot be
    /// measured.
    pub min_tracked: usize,
}

impl Default for FlowParams {
    fn default() -> Self {
        Self {
            corners: CornerParams::default(),
            lk: LkParams::default(),
            min_tracked: 10,
        }
    }
}

/// Corner detector settings ([`shi_tomasi`]'s arguments). Defaults are the reference code's.
///
/// [`shi_tomasi`]: crate::image::flow::shi_tomasi
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CornerParams {
    /// 1000 (0 = no limit).
    pub max_corners: usize,
    /// 0.01 of the strongest response.
    pub quality_level: f32,
    /// 8 px.
    pub min_distance: f32,
    /// 7 px box (OpenCV's own default is 3; 7 is less sensitive to JPEG noise).
    pub block_size: usize,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self {
            max_corners: 1000,
            quality_level: 0.01,
            min_distance: 8.0,
            block_size: 7,
        }
    }
}

/// OpenCV's default `minEigThreshold` (1e-4) converted to this module's units. OpenCV divides the
/// minimum eigenvalue of Σ∇I∇Iᵀ (gradients in 8-bit grey levels per pixel, held ×32 in fixed point,
/// scaled by 2⁻²⁰) by the window area; with intensities in [0, 1] the same cut is
/// 1e-4 · 1024 / 255² ≈ 1.57e-6 on the per-pixel mean tensor.
pub const DEFAULT_MIN_EIGEN: f32 = 1e-4 * 1024.0 / (255.0 * 255.0);

/// Pyramidal Lucas–Kanade settings. Defaults follow the reference (`winSize 21`, `maxLevel 3`,
/// 30 iterations, eps 0.01) plus a forward–backward check.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LkParams {
    /// Window side in px (21); an even value is rounded up to the next odd one, minimum 3.
    pub window: usize,
    /// Coarsest pyramid level, OpenCV's `maxLevel`: levels 0..=max_level, 2× apart (3 → four
    /// levels). Fewer are used where a level would be no larger than the window.
    pub max_level: usize,
    /// Iterations per level (30).
    pub max_iters: usize,
    /// Stop a level's iterations once the update is at most this long, px (0.01).
    pub epsilon: f32,
    /// Minimum eigenvalue of the window's mean gradient tensor below which the window has too
    /// little texture to track (lost at level 0, skipped at coarser levels, as OpenCV).
    pub min_eigen: f32,
    /// Track each result back to the first image and reject it if it does not come back.
    pub fb_check: bool,
    /// Forward–backward round-trip error above which a track is rejected, px (1.0).
    pub fb_threshold: f32,
}

impl Default for LkParams {
    fn default() -> Self {
        Self {
            window: 21,
            max_level: 3,
            max_iters: 30,
            epsilon: 0.01,
            min_eigen: DEFAULT_MIN_EIGEN,
            fb_check: true,
            fb_threshold: 1.0,
        }
    }
}

/// Settings of the backfill test (`PipelineConfig::backfill_keyframes`).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BackfillKeyframes {
    /// A kept frame becomes a keyframe when more than this fraction of its measured pixels is
    /// seen by no keyframe. 5 %: between ICL living room 1's 3.6 % everywhere but the pan and
    /// the pan's 9.7 % ([module docs](crate::slam::backfill)).
    pub max_unseen: f32,
    /// A keyframe sees a point when its depth there is within this fraction of the point's
    /// (the sensor's noise and the tracked poses' error at a few metres).
    pub depth_tolerance: f32,
    /// At most this many frames are kept between keyframes; past it every other one is dropped,
    /// so a long gap stays sampled evenly in bounded memory (64 frames of colour and depth:
    /// 8.6 MB at the fast preset's 160 × 120, 135 MB at 640 × 480).
    pub max_frames: usize,
    /// At most this many backfilled keyframes before each new one.
    pub max_per_keyframe: usize,
}

impl Default for BackfillKeyframes {
    fn default() -> Self {
        Self {
            max_unseen: 0.05,
            depth_tolerance: 0.05,
            max_frames: 64,
            max_per_keyframe: 2,
        }
    }
}

/// Parameters of the alignment (defaults follow Open3D's `OdometryOption` / hybrid Jacobian).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OdometryParams {
    /// Gauss–Newton iterations per pyramid level, coarsest first (Open3D: 20, 10, 5 on 3 levels).
    pub iterations: Vec<usize>,
    /// Relative weight of the depth residual; the photometric one gets `1 − λ` (Open3D: 0.968).
    pub depth_weight: f64,
    /// Correspondences whose depths differ more than this (metres) are outliers (Open3D: 0.07).
    pub max_depth_diff: f64,
    /// Depths outside this range are ignored (metres).
    pub min_depth: f64,
    pub max_depth: f64,
    /// Huber thresholds of the intensity and depth residuals (intensity in [0, 1], metres).
    pub huber_intensity: f64,
    pub huber_depth: f64,
    /// Fewer valid correspondences than this fraction of the level's pixels at the finest
    /// level means the alignment is not trusted.
    pub min_inlier_fraction: f64,
}

impl Default for OdometryParams {
    fn default() -> Self {
        Self {
            iterations: vec![20, 10, 5],
            depth_weight: 0.968,
            max_depth_diff: 0.07,
            min_depth: 0.0,
            max_depth: 10.0,
            huber_intensity: 0.1,
            huber_depth: 0.02,
            min_inlier_fraction: 0.05,
        }
    }
}

/// Sampling parameters; defaults from the reference code (DESIGN.md).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExpandParams {
    pub dog: DogParams,
    /// Initial opacity of a new Gaussian (reference code: 0.07).
    pub initial_opacity: f32,
    /// A sample is occluded (and rejected) where the map already renders with alpha above this
    /// and its depth is in front of the sample by more than `occlusion_margin` (relative).
    pub occlusion_alpha: f32,
    pub occlusion_margin: f32,
    /// Upper clamp of the size factor in pixels, as a fraction of the image width (reference
    /// code: W/10).
    pub max_size_fraction: f32,
    /// The run's sampling seed: 0 (the default) draws each keyframe's pixels from its index
    /// alone, so runs repeat exactly; another value draws other pixels from the same
    /// probabilities. Maps are sensitive to such draws (BENCHMARKS.md, Pipeline, 2026-12-21
    /// session 6): ablations compare means over seeds.
    pub seed: u64,
    /// Replace coarse Gaussians (issue 38 item 5): an existing Gaussian that is the main
    /// contributor (largest blending weight) at this many of the keyframe's drawn pixels or
    /// more is removed before the new ones are added and the occlusion test is made on the
    /// render without it. 10: the reference code's (`scene_model.py`, `add_new_gaussians`).
    /// On ICL living room 1 (211 frames, fast) held-out +0.69 dB on the mean of two pixel
    /// draws (−0.20 / +1.58: the draw that left frames 42–75 blurred no longer does), ATE
    /// +0.08 / +0.11 mm (BENCHMARKS.md, Pipeline, session 9). `None`: never (this project
    /// until issue 38; monocular runs until their seeds are measured,
    /// [`Preset::monocular_patch`](crate::config::Preset::monocular_patch)).
    pub replace_coarse_at: Option<u32>,
}

impl Default for ExpandParams {
    fn default() -> Self {
        Self {
            dog: DogParams::default(),
            initial_opacity: 0.07,
            occlusion_alpha: 0.5,
            occlusion_margin: 0.05,
            max_size_fraction: 0.1,
            seed: 0,
            replace_coarse_at: Some(10),
        }
    }
}

/// Parameters of the placement probability. Defaults: the paper's σ1 = 0.5, σ2 = 1.5 and the
/// reference code's gain 8 (`init_proba_scaler`), 4-px border and radius-3 disc.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DogParams {
    pub sigma1: f32,
    pub sigma2: f32,
    pub gain: f32,
    pub border: u32,
    pub disc_radius: u32,
    /// The colour DoG as `|Σ_k DoG(f_k)|` (channels summed before the norm, the reference
    /// code's `get_dog_norm`: its Gaussian kernel is repeated over the channels of one output)
    /// instead of `Σ_k |DoG(f_k)|` (the paper's per-image norm, this project's default). The
    /// sum cancels at edges where channels change in opposite directions.
    pub sum_channels_first: bool,
}

impl Default for DogParams {
    fn default() -> Self {
        Self {
            sigma1: 0.5,
            sigma2: 1.5,
            gain: 8.0,
            border: 4,
            disc_radius: 3,
            sum_channels_first: false,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PruneParams {
    pub min_opacity: f32,
    /// Largest on-screen extent (3σ of the largest axis) as a fraction of the image width.
    pub max_screen_fraction: f32,
}

impl Default for PruneParams {
    fn default() -> Self {
        Self {
            min_opacity: 0.05,
            max_screen_fraction: 0.5,
        }
    }
}

/// Far-field settings (`PipelineConfig::far_field`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FarFieldConfig {
    /// Composite a far field behind the map and give pixels without depth to it instead of
    /// spawning Gaussians at a guessed depth there.
    pub enabled: bool,
    /// Texels around the horizon; the height is half. 0 (the default): one texel per pixel
    /// of the working camera at the horizon (2π·f, at most [`MAX_AUTO_WIDTH`]): finer texels
    /// than pixels would leave texels between the rays that no observation reaches, which
    /// then render black from a turned view.
    ///
    /// [`MAX_AUTO_WIDTH`]: crate::splat::far::MAX_AUTO_WIDTH
    pub width: u32,
    /// Adam's step on a texel's colour (3DGS's colour rate is 2.5e-3; the far field starts
    /// from observed colours and gets far fewer updates per texel than a Gaussian).
    pub lr: f32,
}

impl Default for FarFieldConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            width: 0,
            lr: 0.01,
        }
    }
}

/// Loop-closure settings.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopClosureConfig {
    pub enabled: bool,
    /// τ_sim of the place descriptor; `None` = the descriptor's own (0.85 for the model-free
    /// one, calibrated by `geogs bench place`).
    pub similarity_threshold: Option<f32>,
    /// At most this many loops are verified per keyframe (the most similar candidates).
    pub max_loops: usize,
    /// Candidates are the keyframes of the windows before the query's (paper Eq. 11:
    /// `I_i^j, j < k`), less this many of the most recent of those windows. 0 is the paper's
    /// equation; 1 is the reference code's `ignore_last_submap` and issue 11's wording, which
    /// on the 19-keyframe revisit of ICL living room left a whole window's returns unmatched
    /// (BENCHMARKS, "Loop closure"). The query's own window is never searched: its keyframes
    /// are optimised together.
    pub skip_recent_windows: usize,
    /// Verification: at least this fraction of the query keyframe's pixels must register.
    pub min_inlier_fraction: f64,
    /// Verification: the registered pixels' depth residual RMS (metres) must be below this.
    pub max_depth_rmse: f64,
    /// Standard deviations (m, rad) of odometry edges between consecutive keyframes: the
    /// drift a keyframe may carry relative to the one before it.
    pub odometry_sigma: (f64, f64),
    /// Standard deviations (m, rad) of a verified loop edge (a dense registration: mm, 0.1°).
    pub loop_sigma: (f64, f64),
    /// Standard deviations (m, rad) of a monocular loop edge: the prior's prediction refined
    /// photometrically on the prior's own depth is no more exact than a window's relative poses,
    /// so it is weighted as an odometry edge (with `loop_sigma` instead, the monocular revisit
    /// of ICL living room ended further from the reference: BENCHMARKS.md, Loop closure).
    pub mono_loop_sigma: (f64, f64),
    /// Monocular (Sim(3) graph): standard deviations of log-scale on odometry edges (how far
    /// the scale of consecutive keyframes may drift apart) and on loop edges.
    pub scale_sigma: (f64, f64),
    /// Map-only steps over all keyframes after a correction (the paper's global adjustment),
    /// per keyframe.
    pub global_steps_per_keyframe: usize,
    /// At most this many global-adjustment steps per correction, so that the time a
    /// correction holds frame intake up stops growing with the session: past it, the steps go
    /// to the keyframes the correction moved most (see [`global_adjustment_schedule`]). The
    /// paper's 21.7 ms per keyframe (Table III) is a few steps on average.
    ///
    /// [`global_adjustment_schedule`]: crate::slam::loop_closure::global_adjustment_schedule
    pub global_steps_max: usize,
    /// 0: a correction runs its global adjustment before the frame that triggered it returns
    /// (the paper's order; on a CPU Vulkan device that held one frame up 124 s, BENCHMARKS).
    /// N > 0: the steps are queued and each later frame runs N of them after its own work
    /// (the session's finish runs what is left), so a correction holds no frame up by more
    /// than N steps.
    pub global_steps_per_frame: usize,
    /// A coarse relative pose from sparse matches, which verification also starts dense
    /// registration from (loops whose drift is beyond the dense alignment's reach); `None`
    /// = from the current estimate only.
    pub sparse_init: Option<SparseInitParams>,
}

impl Default for LoopClosureConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            similarity_threshold: None,
            max_loops: 1,
            skip_recent_windows: 0,
            min_inlier_fraction: 0.3,
            max_depth_rmse: 0.03,
            odometry_sigma: (0.02, 0.01),
            loop_sigma: (0.005, 0.003),
            mono_loop_sigma: (0.02, 0.01),
            scale_sigma: (0.02, 0.01),
            global_steps_per_keyframe: 5,
            global_steps_max: 100,
            global_steps_per_frame: 0,
            sparse_init: Some(SparseInitParams::default()),
        }
    }
}

/// Settings of [`sparse_relative_pose`].
///
/// [`sparse_relative_pose`]: crate::slam::sparse_init::sparse_relative_pose
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SparseInitParams {
    pub corners: CornerParams,
    pub lk: LkParams,
    /// A pair is an inlier when its points agree within this distance (metres).
    pub inlier_distance: f64,
    /// Fewer inliers than this and there is no estimate.
    pub min_inliers: usize,
    pub ransac_iterations: usize,
    /// Depths outside this range (metres) are no measurement.
    pub depth_range: (f64, f64),
}

impl Default for SparseInitParams {
    fn default() -> Self {
        Self {
            corners: CornerParams {
                max_corners: 400,
                ..CornerParams::default()
            },
            // Four levels with a 21 px window reach displacements of ~80 px at level 0.
            lk: LkParams {
                fb_check: true,
                ..LkParams::default()
            },
            inlier_distance: 0.03,
            min_inliers: 12,
            ransac_iterations: 200,
            depth_range: (0.1, 10.0),
        }
    }
}
