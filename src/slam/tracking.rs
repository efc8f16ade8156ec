//! Rendering-based tracking: a frame's pose refined against the fixed map by minimising the
//! same photometric + geometric objective as the joint optimisation, coarse to fine.

use crate::geometry::Se3;
use crate::gpu::GpuError;
use crate::splat::loss::LossWeights;
use crate::splat::train::{Trainer, View};
use crate::splat::GaussianMap;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct TrackingResult {
    pub t_cw: Se3,
    /// Loss at the first and the last iteration.
    pub initial_loss: f32,
    pub final_loss: f32,
    pub iterations: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum TrackingError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    /// The pose left the valid range (e.g. NaN gradients from an empty view); the caller
    /// should re-initialise, not use this pose.
    #[error("tracking diverged (non-finite pose or loss)")]
    Diverged,
}

/// Runs `iterations` pose-only steps on `view` (its `optimize_pose` is forced on), spending
/// `iterations / levels` at each pyramid level from the coarsest down. The map is not changed.
pub fn track(
    trainer: &mut Trainer,
    map: &GaussianMap,
    view: &mut View,
    iterations: usize,
    weights: &LossWeights,
) -> Result<TrackingResult, TrackingError> {
    view.optimize_pose = true;
    let levels = view.pyramid.len();
    let per_level = iterations.div_ceil(levels).max(1);
    let views = std::slice::from_mut(view);
    let mut initial = f32::NAN;
    let mut last = f32::NAN;
    for it in 0..iterations {
        let level = (levels - 1).saturating_sub(it / per_level);
        let stats = trainer.step_with(map, views, level, weights, false)?;
        last = stats.losses[0];
        if it == 0 {
            initial = last;
        }
    }
    let t = views[0].camera.t_cw;
    let finite = t.translation.is_finite()
        && t.rotation.is_finite()
        && (iterations == 0 || last.is_finite());
    if !finite {
        return Err(TrackingError::Diverged);
    }
    Ok(TrackingResult {
        t_cw: t,
        initial_loss: initial,
        final_loss: last,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;
    use crate::splat::loss::Target;
    use crate::splat::raster::Camera;
    use crate::splat::tests::{intrinsics, random_scene};

    #[test]
    fn tracking_pulls_a_perturbed_pose_back_and_leaves_the_map_alone() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let k = intrinsics(64, 48);
        let gs = random_scene(31, 600, &Se3::IDENTITY);
        let mut map = GaussianMap::new(ctx.clone(), gs.len() as u32);
        map.add(&gs, 0);
        let mut trainer = Trainer::new(ctx.clone(), Default::default());
        let truth = Se3::exp([0.02, -0.01, 0.0, 0.0, 0.01, 0.0]);
        let bg = [0.0; 3];
        let cam = Camera {
            t_cw: truth,
            intrinsics: k,
            background: bg,
        };
        let planes = trainer
            .raster
            .forward(&map, &cam)
            .unwrap()
            .read(&ctx)
            .unwrap();
        let target = Target::from_planes(&ctx, 64, 48, &planes[..4 * 64 * 48]);
        let pyramid = trainer.pyramid(target, 2).unwrap();
        let start = Se3::exp([0.015, 0.01, -0.01, 0.005, 0.0, -0.005]) * truth;
        let mut view =
            View::new(Camera { t_cw: start, ..cam }, pyramid).with_learning_rates(2e-3, 0.0);
        let weights = LossWeights {
            depth: 0.05,
            ..Default::default()
        };
        let res = track(&mut trainer, &map, &mut view, 80, &weights).unwrap();
        let err = |t: &Se3| (t.inverse().translation - truth.inverse().translation).length();
        assert!(res.final_loss < 0.5 * res.initial_loss, "{res:?}");
        assert!(
            err(&res.t_cw) < 0.5 * err(&start),
            "{} -> {}",
            err(&start),
            err(&res.t_cw)
        );
        assert_eq!(map.read().unwrap(), gs, "tracking must not move the map");
    }
}
