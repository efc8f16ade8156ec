//! The one home of configuration (issue 40): every hyper-parameter and setting of a session,
//! in one typed, serialisable place. Defaults cite where they come from: the paper
//! (GeoGS-SLAM), its reference code (rlgao/GeoGS_SLAM_code, see DESIGN.md), 3DGS, OpenCV,
//! Open3D or this project's measurements (BENCHMARKS.md).
//!
//! - `pipeline`: [`PipelineConfig`], the per-session pipeline's configuration that
//!   `--pipeline-config` files, presets, a server's override and session logs patch, with
//!   its small choices of its own ([`CoverageKeyframes`], [`DriftInjection`],
//!   [`ExpansionDepth`], [`TrackingReference`]).
//! - `parts`: its sections, in the order of its fields: keyframing's flow ([`FlowParams`],
//!   [`CornerParams`], [`LkParams`]) and backfill ([`BackfillKeyframes`]), odometry
//!   ([`OdometryParams`]), expansion ([`ExpandParams`], [`DogParams`]), pruning
//!   ([`PruneParams`]), the far field ([`FarFieldConfig`]), loop closure
//!   ([`LoopClosureConfig`], [`SparseInitParams`]).
//! - `optim`: the joint optimisation ([`OptimConfig`], [`LossWeights`],
//!   [`LearningRates`], [`MapAdamConfig`]).
//! - `patch`: [`ConfigPatch`], a JSON merge patch over a [`PipelineConfig`] (what
//!   `--pipeline-config` reads), and [`ConfigPatchError`] (unknown keys are errors that name
//!   the line, the column and the nearest valid key).
//! - `presets`: [`Preset`]. Presets are data: each is a [`ConfigPatch`] over the defaults,
//!   applied by the same mechanism as `--pipeline-config` (and the monocular patch over it),
//!   so `geogs config show` and a file can be compared with them.
//! - `live`: a live session's mapping behind tracking ([`LiveConfig`], [`Overload`]).
//!
//! Configuration depends on nothing else of the crate but plain data (the presets' camera,
//! [`PinholeIntrinsics`](crate::geometry::PinholeIntrinsics)). Behaviour stays with the code
//! that uses it (inherent `impl` blocks there: `CornerParams::detect`, `DogParams::validate`,
//! …), and the modules where these types used to live re-export them, so
//! `slam::pipeline::PipelineConfig`, `run::Preset`, `splat::loss::LossWeights` and the
//! like still work. What the server itself is given (`service::ServiceConfig`) is not here:
//! it holds loaded models and connection limits, not plain data.

mod live;
mod optim;
mod parts;
mod patch;
mod pipeline;
mod presets;

pub use live::{LiveConfig, Overload, TurnsConfig};
pub use optim::{ExposureModel, LearningRates, LossWeights, MapAdamConfig, OptimConfig};
pub use parts::{
    BackfillKeyframes, CornerParams, DogParams, ExpandParams, FarFieldConfig, FlowParams, LkParams,
    LoopClosureConfig, OdometryParams, PruneParams, SparseInitParams, DEFAULT_MIN_EIGEN,
};
pub use patch::{ConfigPatch, ConfigPatchError};
pub use pipeline::{
    CoverageKeyframes, DriftInjection, ExpansionDepth, MotionKeyframes, PipelineConfig,
    TrackingReference,
};
pub use presets::{Preset, FAST_MAX_WIDTH};

/// The hyper-parameters below the pipeline (the optimisation's), as one serialisable root.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub optim: OptimConfig,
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
