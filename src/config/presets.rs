//! The presets (`--preset`): data, each a [`ConfigPatch`] over the defaults applied by the
//! same mechanism as a `--pipeline-config` file, plus the fast preset's working width.

use crate::geometry::PinholeIntrinsics;

use super::patch::ConfigPatch;
use super::pipeline::PipelineConfig;

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// CPU-only machines: at most 160 px wide, 50 steps per keyframe, 500 final-adjustment
    /// steps.
    Fast,
    /// The reference code's behaviour point by point at the dataset's resolution, except
    /// where this project's deviation measured better (README, method table): the defaults
    /// plus the reference's per-keyframe 3×4 exposure, its DoG channel sum and its
    /// position-rate decay, none of them measured yet.
    Paper,
}

/// Widest image the fast preset processes.
pub const FAST_MAX_WIDTH: u32 = 160;

impl Preset {
    /// What the preset changes in the defaults, as a patch: the mechanism `--pipeline-config`
    /// uses, so a preset is data that `geogs config show` and a file can be compared with.
    pub fn patch(self) -> ConfigPatch {
        match self {
            // Twice the steps a keyframe and a final adjustment: several dB better views on
            // icl_livingroom1 than 25 and none (BENCHMARKS.md, Pipeline).
            Preset::Fast => preset_patch(serde_json::json!({
                "optim": { "iterations_per_keyframe": 50 },
                "final_iterations": 500
            })),
            // The reference's options that no run has measured against this project's
            // choice; those measured worse stay off (past keyframes a step, the depth scale
            // and offset, per-keyframe schedules, its learning rates: BENCHMARKS.md,
            // Pipeline, sessions 7–9).
            Preset::Paper => preset_patch(serde_json::json!({
                "optim": {
                    "exposure": "affine",
                    "map_adam": { "mean_rate_decay": 0.99998 }
                },
                "expand": { "dog": { "sum_channels_first": true } }
            })),
        }
    }

    /// What monocular runs lay over the preset's patch: the final adjustment also refines the
    /// keyframes' poses, at 1e-3 decaying to 1e-4 while the map keeps its rate. On
    /// icl_livingroom1 with the reference prior it lowered the keyframe ATE and raised keyframe
    /// and held-out PSNR against map-only refinement (BENCHMARKS.md, monocular): a prior's
    /// poses carry errors that a depth sensor's tracking does not, so only monocular runs refine them.
    ///
    /// Monocular runs also keep 3DGS's dense Adam (β 0.9, 0.999) for the map and no
    /// coarse-Gaussian replacement: the sparse Adam and the replacement the defaults took on
    /// RGB-D evidence (`MapAdamConfig`, `ExpandParams::replace_coarse_at`) are not measured on
    /// the monocular seeds yet.
    pub fn monocular_patch() -> ConfigPatch {
        preset_patch(serde_json::json!({
            "optim": { "map_adam": { "beta1": 0.9, "beta2": 0.999, "sparse": false } },
            "expand": { "replace_coarse_at": null },
            "final_pose_refinement": true,
            "final_pose_lr": 1e-3,
            "final_lr_decay": 0.1,
            "final_map_lr_decay": 1.0
        }))
    }

    /// The pipeline's configuration and working camera for frames taken with `k`: the fast
    /// preset works at most [`FAST_MAX_WIDTH`] pixels wide.
    pub fn configure(self, k: &PinholeIntrinsics) -> (PipelineConfig, PinholeIntrinsics) {
        let cfg = self
            .patch()
            .apply(&PipelineConfig::default())
            .expect("a preset's patch applies (tested)");
        match self {
            Preset::Fast => {
                let w = k.width.min(FAST_MAX_WIDTH);
                let h = ((k.height as f64 * w as f64 / k.width as f64).round() as u32).max(1);
                (cfg, k.scaled_to(w, h))
            }
            Preset::Paper => (cfg, *k),
        }
    }

    /// The same for monocular frames of `width × height` (no camera known yet), with
    /// [`Self::monocular_patch`]: only the working size of the returned camera is meaningful.
    pub fn configure_size(self, width: u32, height: u32) -> (PipelineConfig, PinholeIntrinsics) {
        let (w, h) = (width as f64, height as f64);
        let (cfg, k) = self.configure(&PinholeIntrinsics::new(
            w,
            w,
            w / 2.0,
            h / 2.0,
            width,
            height,
        ));
        let cfg = Self::monocular_patch()
            .apply(&cfg)
            .expect("the monocular patch applies (tested)");
        (cfg, k)
    }
}

/// A preset's patch from its JSON, checked as a `--pipeline-config` file is (unknown keys and
/// wrong types are errors; the presets' test holds every preset to it).
fn preset_patch(value: serde_json::Value) -> ConfigPatch {
    ConfigPatch::from_json(&value.to_string())
        .unwrap_or_else(|e| panic!("a preset's patch is not a valid configuration: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The presets' values. Contract tests (`tests/integration/run.rs`, the service tests) run on quick
    /// configurations to stay fast, so the figures BENCHMARKS.md measured the presets with
    /// are held here.
    #[test]
    fn presets_hold_their_documented_values() {
        let k = PinholeIntrinsics::new(481.2, 480.0, 319.5, 239.5, 640, 480);
        let (cfg, work) = Preset::Fast.configure(&k);
        assert_eq!(cfg.optim.iterations_per_keyframe, 50);
        assert_eq!(cfg.final_iterations, 500);
        assert_eq!((work.width, work.height), (FAST_MAX_WIDTH, 120));
        let default = PipelineConfig::default();
        let (cfg, work) = Preset::Paper.configure(&k);
        assert_eq!(
            cfg.optim.iterations_per_keyframe,
            default.optim.iterations_per_keyframe
        );
        assert_eq!(cfg.final_iterations, default.final_iterations);
        assert_eq!((work.width, work.height), (640, 480));
        let (cfg, work) = Preset::Fast.configure_size(640, 480);
        assert!(cfg.final_pose_refinement);
        assert!(!cfg.optim.map_adam.sparse, "monocular keeps the dense Adam");
        assert_eq!(
            (cfg.optim.map_adam.beta1, cfg.optim.map_adam.beta2),
            (0.9, 0.999)
        );
        assert!(Preset::Fast.configure(&k).0.optim.map_adam.sparse);
        assert_eq!(
            cfg.expand.replace_coarse_at, None,
            "monocular keeps every Gaussian"
        );
        assert_eq!(
            Preset::Fast.configure(&k).0.expand.replace_coarse_at,
            Some(10)
        );
        assert_eq!(cfg.final_pose_lr, Some(1e-3));
        assert_eq!(
            (cfg.final_lr_decay, cfg.final_map_lr_decay),
            (0.1, Some(1.0))
        );
        assert_eq!(cfg.final_iterations, 500);
        assert_eq!((work.width, work.height), (FAST_MAX_WIDTH, 120));
        // Each patch is a valid `--pipeline-config` file and changes only what it names.
        for preset in [Preset::Fast, Preset::Paper] {
            let text = serde_json::to_string(&preset.patch()).unwrap();
            assert!(ConfigPatch::from_json(&text).is_ok(), "{text}");
        }
        let (paper, _) = Preset::Paper.configure(&k);
        assert_eq!(paper.optim.exposure, crate::config::ExposureModel::Affine);
        assert_eq!(paper.optim.map_adam.mean_rate_decay, Some(0.99998));
        assert!(paper.expand.dog.sum_channels_first);
        // Everything else is the defaults'.
        let mut rest = paper.clone();
        rest.optim.exposure = default.optim.exposure;
        rest.optim.map_adam.mean_rate_decay = default.optim.map_adam.mean_rate_decay;
        rest.expand.dog.sum_channels_first = default.expand.dog.sum_channels_first;
        assert_eq!(
            serde_json::to_value(rest).unwrap(),
            serde_json::to_value(&default).unwrap()
        );
    }
}
