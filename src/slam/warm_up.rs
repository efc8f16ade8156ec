//! Compiling the pipeline's kernels before the first session needs them (issue 37): on a
//! fresh device every kernel is compiled at its first use (on lavapipe an LLVM JIT compile
//! each), which made a new server's first frame take ~300 ms and the frames behind it wait.
//! A server runs [`warm_up`] before it listens: a tiny synthetic RGB-D scene through the
//! in-line pipeline (tracking, a keyframe's expansion and optimisation steps, the far field,
//! a second keyframe, the final adjustment). Kernels are compiled per composition, not per
//! image size, so every later session of any size finds them in the device's cache.

use std::sync::Arc;

use ::image::RgbImage;

use crate::geometry::PinholeIntrinsics;
use crate::gpu::GpuContext;
use crate::image::DepthImage;

use super::pipeline::{FrameInput, Pipeline, PipelineConfig, PipelineError};

const W: u32 = 64;
const H: u32 = 48;

/// A textured slanted wall 1.5–2.5 m away with a patch of missing depth (the far field's
/// part), seen from `shift` pixels to the right.
fn synthetic_frame(timestamp: f64, shift: f32) -> FrameInput {
    let rgb = RgbImage::from_fn(W, H, |x, y| {
        let (u, v) = (x as f32 + shift, y as f32);
        let a = ((u * 0.45).sin() * (v * 0.3).cos() * 0.5 + 0.5) * 255.0;
        let b = (((u + v) * 0.2).sin() * 0.5 + 0.5) * 255.0;
        ::image::Rgb([a as u8, b as u8, ((a + b) * 0.5) as u8])
    });
    let depth = (0..W * H)
        .map(|i| {
            let (x, y) = (i % W, i / W);
            if x < 8 && y < 8 {
                0.0
            } else {
                1.5 + x as f32 / W as f32
            }
        })
        .collect();
    FrameInput {
        timestamp,
        rgb,
        depth: Some(DepthImage::new(W, H, depth)),
        full_rgb: None,
    }
}

/// Runs the synthetic scene through a pipeline on `ctx` and drops it; the kernels compiled
/// (the device's count before and after).
pub fn warm_up(ctx: &Arc<GpuContext>) -> Result<(usize, usize), PipelineError> {
    let before = ctx.compiled_pipelines();
    let k = PinholeIntrinsics {
        fx: 60.0,
        fy: 60.0,
        cx: W as f64 / 2.0,
        cy: H as f64 / 2.0,
        width: W,
        height: H,
    };
    let mut cfg = PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 2;
    cfg.final_iterations = 1;
    // Every frame a keyframe: the second one runs the window's joint optimisation.
    cfg.keyframe_threshold_px = 0.0;
    let mut p = Pipeline::new(ctx.clone(), k, cfg);
    p.process(synthetic_frame(0.0, 0.0))?;
    p.process(synthetic_frame(0.1, 1.0))?;
    p.finish()?;
    Ok((before, ctx.compiled_pipelines()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::fresh_gpu;

    /// After the warm-up, a session on the embedded sample (another size, real images)
    /// compiles nothing more.
    #[test]
    fn a_warm_device_compiles_nothing_for_a_session() {
        let Some(ctx) = fresh_gpu(&Default::default()) else {
            return;
        };
        let (before, after) = warm_up(&ctx).unwrap();
        assert_eq!(before, 0);
        assert!(after > 10, "{after} kernels");
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        let opts = crate::dataset::OpenOptions {
            limit: Some(12),
            ..Default::default()
        };
        let ds = crate::dataset::open(&dir, &opts).unwrap();
        let k = ds.intrinsics().unwrap().scaled_to(80, 60);
        let mut cfg = PipelineConfig::default();
        cfg.optim.iterations_per_keyframe = 2;
        cfg.final_iterations = 1;
        cfg.keyframe_threshold_px = 15.0;
        cfg.expand.dog.gain = 2.0;
        let mut p = Pipeline::new(ctx.clone(), k, cfg);
        for i in 0..ds.len() {
            let f = ds.frame(i).unwrap();
            let input = super::super::pipeline::prepare_frame(f.timestamp, f.rgb, f.depth, 80, 60);
            p.process(input).unwrap();
        }
        p.finish().unwrap();
        assert!(p.keyframe_poses().len() >= 2);
        assert_eq!(
            ctx.compiled_pipelines(),
            after,
            "a session compiled kernels"
        );
    }
}
