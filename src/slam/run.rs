//! `geogs run`: drives the same [`Pipeline`] the server will, from a dataset reader, and
//! writes the trajectory, keyframes, map, keyframe renders and metrics.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use ::image::RgbImage;

use crate::dataset::Dataset;
use crate::eval::ate::{ate, AlignMode, AteOptions};
use crate::eval::image_metrics::{psnr, ssim, ImageF64};
use crate::geometry::PinholeIntrinsics;
use crate::gpu::GpuContext;
use crate::image::DepthImage;
use crate::trajectory::{Trajectory, TrajectoryFormat};

use super::pipeline::{FrameInput, Pipeline, PipelineConfig, StageTimes};

#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// CPU-only machines: at most 160 px wide, 50 steps per keyframe, 500 final-adjustment
    /// steps.
    Fast,
    /// The paper's / reference code's settings at the dataset's resolution.
    Paper,
}

impl Preset {
    /// The pipeline's configuration and working camera for frames taken with `k`.
    pub fn configure(self, k: &PinholeIntrinsics) -> (PipelineConfig, PinholeIntrinsics) {
        let mut cfg = PipelineConfig::default();
        match self {
            Preset::Fast => {
                // Measured on icl_livingroom1 (BENCHMARKS.md): 25 steps per keyframe and no
                // final adjustment give 26.1 dB; 50 and 500 give 29.9 dB.
                cfg.optim.iterations_per_keyframe = 50;
                cfg.final_iterations = 500;
                let w = k.width.min(FAST_MAX_WIDTH);
                let h = ((k.height as f64 * w as f64 / k.width as f64).round() as u32).max(1);
                (cfg, k.scaled_to(w, h))
            }
            Preset::Paper => (cfg, *k),
        }
    }
}

/// Writes a pipeline's results into `out`: `trajectory.tum` (every frame), `keyframes.tum`
/// and `map.ply` (3DGS layout).
pub fn write_outputs(pipeline: &Pipeline, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let frames = pipeline.frames();
    let times: Vec<f64> = frames.iter().map(|f| f.timestamp).collect();
    let poses: Vec<_> = frames.iter().map(|f| f.t_cw).collect();
    Trajectory::from_poses_cw(times, &poses)
        .write(&out.join("trajectory.tum"), TrajectoryFormat::Tum)?;
    let kfs = pipeline.keyframe_poses();
    let kf_traj = Trajectory::from_poses_cw(
        kfs.iter().map(|k| k.1).collect(),
        &kfs.iter().map(|k| k.2).collect::<Vec<_>>(),
    );
    kf_traj.write(&out.join("keyframes.tum"), TrajectoryFormat::Tum)?;
    crate::splat::ply::save_ply(&out.join("map.ply"), &pipeline.map().read()?)?;
    Ok(())
}

/// Widest image the fast preset processes.
pub const FAST_MAX_WIDTH: u32 = 160;

/// Brings a frame to the working resolution `w × h`: colour with a triangle filter, depth by
/// [`DepthImage::resize_area`] (which keeps the two aligned). The server and `geogs run` share
/// this, so that a streamed session reproduces an offline run.
pub fn prepare_frame(
    timestamp: f64,
    rgb: RgbImage,
    depth: Option<DepthImage>,
    w: u32,
    h: u32,
) -> FrameInput {
    let rgb = if rgb.dimensions() == (w, h) {
        rgb
    } else {
        ::image::imageops::resize(&rgb, w, h, ::image::imageops::FilterType::Triangle)
    };
    FrameInput {
        timestamp,
        rgb,
        depth: depth.map(|d| d.resize_area(w, h)),
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RunReport {
    pub frames: usize,
    pub keyframes: usize,
    pub gaussians: usize,
    /// ATE RMSE (SE(3) alignment; depth makes the map metric) against the dataset's reference.
    pub ate_rmse: Option<f64>,
    /// Mean over keyframes of their render against their image.
    pub psnr: f64,
    pub ssim: f64,
    pub wall_s: f64,
    pub preset: Preset,
    pub resolution: [u32; 2],
    pub stages_ms_per_keyframe: StageTimes,
}

/// Runs the pipeline over `ds` and writes the results into `out`.
pub fn run_dataset(
    ctx: Arc<GpuContext>,
    ds: &dyn Dataset,
    preset: Preset,
    out: &Path,
) -> Result<RunReport> {
    anyhow::ensure!(!ds.is_empty(), "the dataset has no frames");
    let k0 = ds.intrinsics().context(
        "the depth-sensor pipeline needs intrinsics (a camera file, or a TUM sequence name)",
    )?;
    let (cfg, k) = preset.configure(&k0);
    let frames = (0..ds.len()).map(|i| {
        let f = ds.frame(i)?;
        Ok(FrameInput {
            timestamp: f.timestamp,
            rgb: f.rgb,
            depth: f.depth,
        })
    });
    let reference: Vec<_> = (0..ds.len())
        .filter_map(|i| ds.reference_pose_cw(i).map(|p| (i, p)))
        .collect();
    run_frames(ctx, cfg, k, frames, &reference, preset, out)
}

/// Runs a pipeline with configuration `cfg` on camera `k` (frames are brought to its size by
/// [`prepare_frame`]) over `frames`, then finishes it and writes every output into `out`;
/// `reference` (frame index, `T_cw`) gives the ATE when it has at least 3 poses.
pub fn run_frames(
    ctx: Arc<GpuContext>,
    cfg: PipelineConfig,
    k: PinholeIntrinsics,
    frames: impl Iterator<Item = Result<FrameInput>>,
    reference: &[(usize, crate::geometry::Se3)],
    preset: Preset,
    out: &Path,
) -> Result<RunReport> {
    let (w, h) = (k.width, k.height);
    let start = Instant::now();
    let mut pipeline = Pipeline::new(ctx, k, cfg);
    let mut images = Vec::new();
    for (i, f) in frames.enumerate() {
        let f = f?;
        let input = prepare_frame(f.timestamp, f.rgb, f.depth, w, h);
        let rgb = input.rgb.clone();
        let r = pipeline
            .process(input)
            .with_context(|| format!("frame {i}"))?;
        if r.keyframe {
            images.push((i, rgb));
        }
    }
    anyhow::ensure!(!pipeline.frames().is_empty(), "no frames to run on");
    pipeline.finish().context("final adjustment")?;
    let wall_s = start.elapsed().as_secs_f64();

    write_outputs(&pipeline, out)?;
    std::fs::create_dir_all(out.join("renders"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let frames = pipeline.frames();
    let kfs = pipeline.keyframe_poses();

    let (mut sum_psnr, mut sum_ssim) = (0.0, 0.0);
    let renders = pipeline.render_keyframes()?;
    for ((frame, render), (_, image)) in renders.iter().zip(&images) {
        render.save(out.join(format!("renders/{frame:05}.png")))?;
        let (a, b) = (ImageF64::from_rgb8(image), ImageF64::from_rgb8(render));
        sum_psnr += psnr(&a, &b);
        sum_ssim += ssim(&a, &b).unwrap_or(f64::NAN);
    }
    let n = renders.len().max(1) as f64;

    // ATE against the reference poses (SE(3) alignment).
    let reference: Vec<_> = reference
        .iter()
        .filter(|(i, _)| *i < frames.len())
        .collect();
    let ate_rmse = if reference.len() >= 3 {
        let r = Trajectory::from_poses_cw(
            reference.iter().map(|(i, _)| *i as f64).collect(),
            &reference.iter().map(|(_, p)| *p).collect::<Vec<_>>(),
        );
        let e = Trajectory::from_poses_cw(
            reference.iter().map(|(i, _)| *i as f64).collect(),
            &reference
                .iter()
                .map(|(i, _)| frames[*i].t_cw)
                .collect::<Vec<_>>(),
        );
        Some(
            ate(
                &r,
                &e,
                &AteOptions {
                    align: AlignMode::Se3,
                    max_dt: 0.01,
                    offset: 0.0,
                },
            )?
            .stats
            .rmse,
        )
    } else {
        None
    };
    let report = RunReport {
        frames: frames.len(),
        keyframes: kfs.len(),
        gaussians: pipeline.map().len(),
        ate_rmse,
        psnr: sum_psnr / n,
        ssim: sum_ssim / n,
        wall_s,
        preset,
        resolution: [w, h],
        stages_ms_per_keyframe: pipeline.stage_times(),
    };
    std::fs::write(
        out.join("metrics.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    Ok(report)
}
