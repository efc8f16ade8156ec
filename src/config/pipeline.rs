//! The per-session pipeline's configuration (`slam::pipeline::Pipeline`): the root every
//! `--pipeline-config` file, preset and session log patches, and the small choices that are
//! its own (coverage keyframes, drift injection, expansion depth, tracking reference). The
//! parts with a section of their own are in [`super::parts`]; the optimisation's in
//! [`super::optim`].

use super::optim::OptimConfig;
use super::parts::{
    BackfillKeyframes, ExpandParams, FarFieldConfig, FlowParams, LoopClosureConfig, OdometryParams,
    PruneParams,
};

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PipelineConfig {
    /// New keyframes per window (reference code: 8 on TUM).
    pub window: usize,
    /// Mean optical-flow displacement that makes a keyframe, at `keyframe_reference_width`
    /// (reference: 50 px).
    pub keyframe_threshold_px: f32,
    /// Image width at which `keyframe_threshold_px` applies; frames of another width scale it.
    /// (The reference code measures flow on the native frame with a fixed 50 px, whatever its
    /// width; at 640 px, TUM's width, the two agree.)
    pub keyframe_reference_width: u32,
    /// Corners and Lucas–Kanade tracking for the keyframe displacement (reference code's).
    pub flow: FlowParams,
    /// With a depth sensor, a frame the map does not explain becomes a keyframe even when its
    /// flow is below the threshold (`None`: flow alone, as the paper). Flow misses views that
    /// turn back and forth, and objects that come into view without moving the corners much.
    pub coverage_keyframes: Option<CoverageKeyframes>,
    /// With a depth sensor, a frame whose tracked pose is far from the last keyframe's
    /// becomes a keyframe even when its flow is below the threshold (`None`: not tested, as
    /// the paper). Flow misses a camera that orbits what it looks at: on ICL living room 1 the
    /// camera turns 20° and moves 0.5 m between frames 50 and 95 without a keyframe, and the
    /// held-out views there render 22–27 dB (BENCHMARKS.md, Pipeline, session 9).
    pub motion_keyframes: Option<MotionKeyframes>,
    /// With a depth sensor, before each new keyframe (and when the session finishes), the
    /// frame since the last keyframe that the keyframes leave most unseen becomes a keyframe
    /// when that is too much. See [`super::backfill`]. Off (`None`) by default: on ICL living
    /// room 1 it lifts the pan's views, but the whole run ends below what the coverage
    /// keyframes give (BENCHMARKS.md, Far field, "keyframes by backfill").
    ///
    /// [`super::backfill`]: crate::slam::backfill
    pub backfill_keyframes: Option<BackfillKeyframes>,
    /// Gaussians the map's GPU tables hold before they first grow (×1.5 each time): 65 536
    /// fits a fast-preset run without a reallocation.
    pub initial_map_capacity: u32,
    /// Dense alignment of each frame (Gauss–Newton on intensity and depth) against this
    /// reference, from the constant-velocity prediction.
    pub tracking_reference: TrackingReference,
    pub odometry: OdometryParams,
    /// Optional photometric pose-only Adam steps after the alignment, and their learning rate
    /// (MonoGS tracks with 1e-3 translation / 3e-3 rotation). 0 = the alignment alone.
    pub tracking_iterations: usize,
    pub tracking_lr: f64,
    pub optim: OptimConfig,
    /// Map-only steps over all keyframes when the session finishes (one keyframe per step,
    /// every keyframe once per round, full resolution): keyframes of closed windows were last
    /// optimised before later keyframes added Gaussians in front of them (MonoGS and
    /// Photo-SLAM end with the same colour refinement). 0 = none.
    pub final_iterations: usize,
    /// The final adjustment refines the keyframes' poses as well (the first stays fixed), at
    /// the joint optimisation's pose rate, against the finished map; frames between keyframes
    /// follow their keyframe. Off by default (MonoGS and Photo-SLAM refine colour only); the
    /// monocular presets turn it on with a decaying pose rate (`Preset::configure_size`).
    pub final_pose_refinement: bool,
    /// Pose learning rate of the final adjustment's refinement (`None`: the joint
    /// optimisation's `optim.pose_lr`). A keyframe gets only `final_iterations / keyframes`
    /// steps there, so at 1e-4 per step it can travel a few millimetres at most.
    pub final_pose_lr: Option<f64>,
    /// The final adjustment's learning rates (map and poses) decay exponentially to this
    /// fraction of their start by its last step (3DGS decays the means' rate 100×); 1 = constant.
    pub final_lr_decay: f64,
    /// The map's own decay over the final adjustment when it should differ from the poses'
    /// (`None`: `final_lr_decay`): a decaying map rate cost keyframe PSNR (BENCHMARKS.md).
    pub final_map_lr_decay: Option<f64>,
    pub expand: ExpandParams,
    pub prune: PruneParams,
    /// The far field behind the map (`splat::far`): with a depth sensor, pixels without depth
    /// (beyond its range: sky, the view through a window) are given to it instead of spawning
    /// Gaussians at a guessed depth. The monocular path keeps its dense expansion
    /// (`expansion_depth`) and has no far field yet.
    pub far_field: FarFieldConfig,
    /// Fraction of each prior depth map's least confident pixels dropped before scale
    /// alignment, expansion and the geometric loss (τ_conf; reference code: 0.25). Monocular
    /// only: sensor depth has no confidence.
    pub confidence_drop: f64,
    /// Which prior depth a monocular keyframe expands the map from (the geometric loss and
    /// scale alignment always use the confident pixels only).
    pub expansion_depth: ExpansionDepth,
    /// Monocular only: before a keyframe expands the map, align it (dense Gauss–Newton on
    /// intensity and its confident prior depth) against the map's render at its prior pose,
    /// where the map is opaque, so that its primitives are not spawned at the prior's pose
    /// error; a guard keeps only plausible corrections that match the map better. Off by
    /// default: on the full ICL sequence it changed nothing, and the intensity-only variant
    /// made the trajectory worse (BENCHMARKS.md, monocular).
    pub keyframe_prealignment: bool,
    /// Monocular: pose-only GPU steps of each new keyframe against the map as it is, before the
    /// keyframe is expanded (its own primitives would hold it at the prior's pose), at
    /// `tracking_lr`, coarse then fine, with the joint loss (photometric + the keyframe's
    /// confident prior depth). Kept only if the loss drops and the correction stays within
    /// pre-alignment's bounds. 0 = off (being measured; BENCHMARKS.md, monocular).
    pub keyframe_pose_warmup: usize,
    /// Online loop closure (paper §III-E): SE(3) with a depth sensor, Sim(3) on the
    /// monocular path.
    pub loop_closure: LoopClosureConfig,
    /// Evaluation only: a seeded random walk added to each new keyframe's tracked pose, so
    /// that loop closure has drift to correct on sequences whose tracking is already good.
    /// `None` (the default) adds nothing.
    pub inject_drift: Option<DriftInjection>,
}

/// The coverage test for keyframes: the map, rendered at the tracked pose, must be opaque
/// (α > `expand.occlusion_alpha`) where the sensor measures depth. Pixels without depth are
/// the far field's and do not count. Like SplaTAM's silhouette test, it keys on what the map
/// lacks rather than on how far the image moved. Depth disagreement is not part of it: the
/// fast preset's maps render in front of the sensor by over 5 % on 15–23 % of even their own
/// keyframes' pixels (BENCHMARKS.md, Far field, "keyframes by coverage"), which would drown
/// the signal.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoverageKeyframes {
    /// A frame is a keyframe when the map leaves more than this fraction of its measured
    /// pixels uncovered, beyond what it leaves of the last keyframe. 5 %: on ICL living room 1
    /// (fast preset) it is where the flow criterion's own keyframes start and just below the
    /// peak of the pan that flow misses (BENCHMARKS.md, Far field).
    pub max_uncovered: f32,
}

impl Default for CoverageKeyframes {
    fn default() -> Self {
        Self {
            max_uncovered: 0.05,
        }
    }
}

/// The motion test for keyframes ([`PipelineConfig::motion_keyframes`]), on the tracked pose
/// against the last keyframe's, as MonoGS and ORB-SLAM also make keyframes by the distance
/// moved relative to the scene depth.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionKeyframes {
    /// Degrees turned since the last keyframe. 8°: the flow test's own spacing on ICL living
    /// room 1 (7–9° between its first six keyframes).
    pub max_rotation_deg: f64,
    /// Distance moved since the last keyframe as a fraction of its median depth. 0.08:
    /// MonoGS's `kf_translation`.
    pub max_translation: f64,
}

impl Default for MotionKeyframes {
    fn default() -> Self {
        Self {
            max_rotation_deg: 8.0,
            max_translation: 0.08,
        }
    }
}

/// A random walk on keyframe poses: per metre travelled since the previous keyframe,
/// `rate` metres and `10 · rate` degrees of standard deviation, in a random direction. Later
/// frames are tracked against the drifted keyframe and inherit its error, as they would a
/// tracker's. Monocular, each window's scale also drifts by a factor `exp(rate · N(0, 1))`.
/// Both fields are required when it is given (no rate or seed is a sensible default).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriftInjection {
    pub rate: f64,
    pub seed: u64,
}

/// The pixels of a prior's depth map that spawn Gaussians.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpansionDepth {
    /// Only pixels above the τ_conf quantile; the rest of the view gets no primitive.
    Confident,
    /// Every pixel the prior predicts a depth for (the paper places primitives from the point
    /// prior `X̂(u,v)` with no confidence test, §III-C), pixels with none get the frame's far
    /// depth as with sensor depth: the map covers the whole keyframe.
    All,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            window: 8,
            keyframe_threshold_px: 50.0,
            keyframe_reference_width: 640,
            flow: FlowParams::default(),
            coverage_keyframes: Some(CoverageKeyframes::default()),
            motion_keyframes: None,
            backfill_keyframes: None,
            initial_map_capacity: 65_536,
            tracking_reference: TrackingReference::Keyframe,
            odometry: OdometryParams::default(),
            tracking_iterations: 0,
            tracking_lr: 1e-3,
            optim: OptimConfig::default(),
            final_iterations: 0,
            final_pose_refinement: false,
            final_pose_lr: None,
            final_lr_decay: 1.0,
            final_map_lr_decay: None,
            expand: ExpandParams::default(),
            prune: PruneParams::default(),
            far_field: FarFieldConfig::default(),
            confidence_drop: 0.25,
            expansion_depth: ExpansionDepth::All,
            keyframe_prealignment: false,
            keyframe_pose_warmup: 0,
            loop_closure: LoopClosureConfig::default(),
            inject_drift: None,
        }
    }
}

/// What a frame is aligned against.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingReference {
    /// The last keyframe's sensor RGB-D at its jointly optimised pose (DVO-style
    /// frame-to-keyframe): on the embedded sample it tracks better than frame-to-frame and
    /// than `Model`, whose render after a few steps per keyframe is opaque over too little of
    /// the view (BENCHMARKS.md, Pipeline).
    Keyframe,
    /// The map rendered at the constant-velocity prediction (frame-to-model, as GS SLAM
    /// systems track); expected to pay off once the map is well converged (`--preset paper`
    /// on a GPU).
    Model,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The whole configuration, keyframing's flow settings included, survives JSON (what
    /// `--pipeline-config`, metrics.json and the session log carry), and a partial file fills in
    /// the defaults.
    #[test]
    fn pipeline_config_round_trips_and_fills_in_defaults() {
        let cfg = PipelineConfig::default();
        let json = serde_json::to_value(&cfg).unwrap();
        let back: PipelineConfig = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(serde_json::to_value(&back).unwrap(), json);
        assert_eq!(json["keyframe_reference_width"], 640);
        assert_eq!(json["initial_map_capacity"], 65_536);
        assert_eq!(json["flow"]["lk"]["window"], 21);
        let partial: PipelineConfig =
            serde_json::from_str(r#"{"flow":{"lk":{"window":15}},"final_lr_decay":0.1}"#).unwrap();
        assert_eq!(partial.flow.lk.window, 15);
        assert_eq!(partial.flow.lk.max_level, cfg.flow.lk.max_level);
        assert_eq!(partial.flow.corners, cfg.flow.corners);
        assert_eq!(partial.final_lr_decay, 0.1);
        assert_eq!(partial.final_pose_lr, None);
        assert_eq!(partial.final_map_lr_decay, None);
        assert_eq!(partial.keyframe_threshold_px, cfg.keyframe_threshold_px);
    }
}
