//! `geogs run`: drives the same [`Pipeline`] the server will, from a dataset reader, and
//! writes the trajectory, keyframes, map, keyframe renders and metrics.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::dataset::Dataset;
use crate::eval::ate::{ate, AlignMode, AteOptions};
use crate::eval::image_metrics::{psnr, ssim, ImageF64};
use crate::gpu::GpuContext;
use crate::trajectory::{Trajectory, TrajectoryFormat};

use super::pipeline::{FrameInput, Pipeline, PipelineConfig, StageTimes};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// CPU-only machines: at most 160 px wide, 25 steps per keyframe, 15 per tracked frame.
    Fast,
    /// The paper's / reference code's settings at the dataset's resolution.
    Paper,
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
    let mut cfg = PipelineConfig::default();
    let (w, h) = match preset {
        Preset::Fast => {
            cfg.optim.iterations_per_keyframe = 25;
            cfg.tracking_iterations = 15;
            if k0.width > 160 {
                (
                    160,
                    (k0.height as f64 * 160.0 / k0.width as f64).round() as u32,
                )
            } else {
                (k0.width, k0.height)
            }
        }
        Preset::Paper => (k0.width, k0.height),
    };
    let k = k0.scaled_to(w, h);
    let start = Instant::now();
    let mut pipeline = Pipeline::new(ctx, k, cfg);
    let mut images = Vec::new();
    for i in 0..ds.len() {
        let f = ds.frame(i)?;
        let rgb = if f.rgb.dimensions() == (w, h) {
            f.rgb
        } else {
            ::image::imageops::resize(&f.rgb, w, h, ::image::imageops::FilterType::Triangle)
        };
        let depth = f.depth.as_ref().map(|d| d.resize_nearest(w, h));
        let r = pipeline
            .process(FrameInput {
                timestamp: f.timestamp,
                rgb: rgb.clone(),
                depth,
            })
            .with_context(|| format!("frame {i}"))?;
        if r.keyframe {
            images.push((i, rgb));
        }
    }
    let wall_s = start.elapsed().as_secs_f64();

    std::fs::create_dir_all(out.join("renders"))
        .with_context(|| format!("cannot create {}", out.display()))?;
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

    let (mut sum_psnr, mut sum_ssim) = (0.0, 0.0);
    let renders = pipeline.render_keyframes()?;
    for ((frame, render), (_, image)) in renders.iter().zip(&images) {
        render.save(out.join(format!("renders/{frame:05}.png")))?;
        let (a, b) = (ImageF64::from_rgb8(image), ImageF64::from_rgb8(render));
        sum_psnr += psnr(&a, &b);
        sum_ssim += ssim(&a, &b).unwrap_or(f64::NAN);
    }
    let n = renders.len().max(1) as f64;

    // ATE against the reference poses, re-based so that both start at the first frame.
    let reference: Vec<_> = (0..ds.len())
        .filter_map(|i| ds.reference_pose_cw(i).map(|p| (i, p)))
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
