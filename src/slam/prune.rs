//! Pruning: drop Gaussians that became transparent (opacity < 0.05) or whose footprint (3σ of
//! the largest axis) in a window view grew beyond half the image width. The reference code
//! prunes when it adds a keyframe, with opacity ≤ 0.05, a 1σ footprint f·max(s)/‖μ − C‖ ≥ W/2
//! seen from the new keyframe only, and any Gaussian that is the main contributor of ten or
//! more of the new keyframe's samples (not done here).

use crate::gpu::GpuError;
use crate::splat::raster::Camera;
use crate::splat::{Gaussian, GaussianMap};

pub use crate::config::PruneParams;

/// Whether `g` should go, judged from the views it is seen in (those where it lies in front).
pub fn should_prune(g: &Gaussian, views: &[Camera], p: &PruneParams) -> bool {
    let finite = g.to_array().iter().all(|v| v.is_finite());
    if !finite || !(g.opacity() >= p.min_opacity) {
        return true;
    }
    let sigma = g
        .log_scale
        .iter()
        .fold(f32::NEG_INFINITY, |m, s| m.max(*s))
        .exp() as f64;
    views.iter().any(|cam| {
        let pc = cam
            .t_cw
            .transform_point(glam::Vec3::from(g.mean).as_dvec3());
        pc.z > 0.01
            && 3.0 * sigma * cam.intrinsics.fx / pc.z
                > p.max_screen_fraction as f64 * cam.width() as f64
    })
}

/// Removes what [`should_prune`] flags (also non-finite Gaussians); returns how many went.
pub fn prune(map: &mut GaussianMap, views: &[Camera], p: &PruneParams) -> Result<usize, GpuError> {
    let gs = map.read()?;
    let mask: Vec<bool> = gs.iter().map(|g| should_prune(g, views, p)).collect();
    map.remove(&mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{PinholeIntrinsics, Se3};
    use crate::gpu::test_util::gpu;

    fn g(opacity_logit: f32, log_scale: f32, z: f32) -> Gaussian {
        Gaussian {
            mean: [0.0, 0.0, z],
            log_scale: [log_scale; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
            color: [0.5; 3],
            opacity_logit,
        }
    }

    #[test]
    fn transparent_huge_and_broken_gaussians_go() {
        let cam = Camera {
            t_cw: Se3::IDENTITY,
            intrinsics: PinholeIntrinsics::new(100.0, 100.0, 50.0, 50.0, 100, 100),
            background: [0.0; 3],
        };
        let p = PruneParams::default();
        assert!(!should_prune(&g(0.0, -3.0, 2.0), &[cam], &p));
        assert!(
            should_prune(&g(-4.0, -3.0, 2.0), &[cam], &p),
            "opacity 0.018"
        );
        // σ = 1 m at 2 m: 3σ·f/z = 150 px > 50 px.
        assert!(should_prune(&g(0.0, 0.0, 2.0), &[cam], &p));
        // …but not when it is behind the camera of the only view.
        assert!(!should_prune(&g(0.0, 0.0, -2.0), &[cam], &p));
        let mut nan = g(0.0, -3.0, 2.0);
        nan.mean[1] = f32::NAN;
        assert!(should_prune(&nan, &[cam], &p));

        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let mut map = GaussianMap::new(ctx, 16);
        map.add(
            &[
                g(0.0, -3.0, 2.0),
                g(-4.0, -3.0, 2.0),
                g(0.0, 0.0, 2.0),
                g(1.0, -2.0, 3.0),
            ],
            0,
        );
        assert_eq!(prune(&mut map, &[cam], &p).unwrap(), 2);
        let left = map.read().unwrap();
        assert_eq!(left, vec![g(0.0, -3.0, 2.0), g(1.0, -2.0, 3.0)]);
    }
}
