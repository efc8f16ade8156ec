//! `geogs bench raster`: forward, backward and full-step timings of the rasterizer on a real
//! frame (ICL-NUIM living room, ../shared/data/icl_livingroom1), at 320×240 and 640×480 with
//! about 50k and 200k Gaussians. `geogs bench place`: how well a place descriptor's
//! similarity separates revisits from other places on a posed sequence (to calibrate τ_sim).
//! Both print figures and assert nothing.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::profile::{KernelProfile, KernelTime};
use crate::gpu::GpuContext;
use crate::image::{load_depth, load_rgb};
use crate::splat::far::{FarField, FarFieldConfig};
use crate::splat::far_gpu::GpuFarField;
use crate::splat::fit::init_from_rgbd;
use crate::splat::loss::{LossWeights, Target};
use crate::splat::optim::LearningRates;
use crate::splat::raster::Camera;
use crate::splat::train::{Trainer, View};
use crate::splat::GaussianMap;

#[derive(Clone, Debug, serde::Serialize)]
pub struct RasterCase {
    pub width: u32,
    pub height: u32,
    pub gaussians: usize,
    pub intersections: u32,
    pub forward_ms: f64,
    pub backward_ms: f64,
    pub loss_ms: f64,
    pub step_ms: f64,
    /// The same step with a far field behind the map (backdrop, gradient and update).
    pub far_step_ms: f64,
    /// One more step with every dispatch timed on the device (`--kernels`), by dispatch site,
    /// largest first; empty otherwise.
    pub kernels: Vec<KernelTime>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RasterBench {
    pub adapter: String,
    pub float_atomics: bool,
    pub subgroups: bool,
    pub frame: String,
    pub cases: Vec<RasterCase>,
}

/// Median of a non-empty sample (callers take at least one repeat).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Runs the benchmark on frame 0 of an ICL-NUIM/Open3D folder.
pub fn raster(
    ctx: Arc<GpuContext>,
    data: &Path,
    repeats: usize,
    cases: &[(u32, u32, usize)],
    kernels: bool,
    keep_buffers: bool,
) -> Result<RasterBench> {
    // The trainers' buffers: created every step (the default), or kept across steps.
    let new_trainer = |ctx: &Arc<GpuContext>| {
        if keep_buffers {
            Trainer::with_kept_buffers(ctx.clone(), LearningRates::default())
        } else {
            Trainer::new(ctx.clone(), LearningRates::default())
        }
    };
    let repeats = repeats.max(1);
    let rgb_path = data.join("image/00000.jpg");
    let rgb0 = load_rgb(&rgb_path)
        .with_context(|| "the raster benchmark reads ICL-NUIM frame 0; pass --data")?;
    let depth0 = load_depth(&data.join("depth/00000.png"), 1000.0)?;
    let k0 = PinholeIntrinsics::new(525.0, 525.0, 319.5, 239.5, rgb0.width(), rgb0.height());
    let mut out = Vec::new();
    for &(w, h, n) in cases {
        let rgb = ::image::imageops::resize(&rgb0, w, h, ::image::imageops::FilterType::Triangle);
        let depth = depth0.resize_nearest(w, h);
        let k = k0.scaled_to(w, h);
        let gs = init_from_rgbd(&rgb, &depth, &k, n, 1);
        // Forward/backward are timed on a map that stays fixed; full steps (which update their
        // map) run on a copy, so every repeat renders the same scene.
        let mut map = GaussianMap::new(ctx.clone(), n as u32);
        map.add(&gs, 0);
        let mut step_map = GaussianMap::new(ctx.clone(), n as u32);
        step_map.add(&gs, 0);
        let mut trainer = new_trainer(&ctx);
        let pyramid = trainer.pyramid(Target::upload(&ctx, &rgb, Some(&depth))?, 1)?;
        let camera = Camera {
            t_cw: Se3::IDENTITY,
            intrinsics: k,
            background: [0.0; 3],
        };
        let mut views = vec![View::new(camera, pyramid)];
        let weights = LossWeights::default();
        // A second trainer with a far field seen from this frame (where the frame has no
        // depth it learns; its cost is the same everywhere).
        let mut far_trainer = new_trainer(&ctx);
        let mut far = GpuFarField::new(
            ctx.clone(),
            FarField::for_camera(&FarFieldConfig::default(), &k),
        );
        far.observe(&camera, &rgb, |_| true)?;
        far_trainer.far_field = Some(far);
        let mut far_map = GaussianMap::new(ctx.clone(), n as u32);
        far_map.add(&gs, 0);
        let far_pyramid = far_trainer.pyramid(Target::upload(&ctx, &rgb, Some(&depth))?, 1)?;
        let mut far_views = vec![View::new(camera, far_pyramid)];
        far_trainer.step(&far_map, &mut far_views, 0, &weights)?;
        // Warm-up: pipeline compilation happened at construction; one step settles allocations.
        trainer.step(&step_map, &mut views, 0, &weights)?;
        let (mut fwd_t, mut bwd_t, mut loss_t, mut step_t) = (vec![], vec![], vec![], vec![]);
        let mut far_t = vec![];
        let mut intersections = 0;
        for _ in 0..repeats {
            // A round of the trainer's workspaces, as each step starts one.
            trainer.recycle();
            let t0 = Instant::now();
            let fwd = trainer.raster.forward(&map, &camera)?;
            ctx.wait()?;
            fwd_t.push(t0.elapsed().as_secs_f64() * 1e3);
            intersections = fwd.num_intersections;

            let t0 = Instant::now();
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let loss = trainer.loss.encode(
                &mut enc,
                &fwd.render,
                &views[0].pyramid[0],
                &weights,
                &crate::splat::exposure::IDENTITY_ROWS,
                (1.0, 0.0),
            );
            ctx.queue.submit([enc.finish()]);
            ctx.wait()?;
            loss_t.push(t0.elapsed().as_secs_f64() * 1e3);

            let t0 = Instant::now();
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let _pose = trainer
                .raster
                .backward(&mut enc, &map, &fwd, &loss.v_render)?;
            ctx.queue.submit([enc.finish()]);
            ctx.wait()?;
            bwd_t.push(t0.elapsed().as_secs_f64() * 1e3);

            let t0 = Instant::now();
            trainer.step(&step_map, &mut views, 0, &weights)?;
            ctx.wait()?;
            step_t.push(t0.elapsed().as_secs_f64() * 1e3);

            let t0 = Instant::now();
            far_trainer.step(&far_map, &mut far_views, 0, &weights)?;
            ctx.wait()?;
            far_t.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let kernels = if kernels {
            let profile = KernelProfile::start(&ctx)?;
            trainer.step(&step_map, &mut views, 0, &weights)?;
            profile.finish(&ctx)?.0
        } else {
            Vec::new()
        };
        out.push(RasterCase {
            kernels,
            width: w,
            height: h,
            gaussians: map.len(),
            intersections,
            forward_ms: median(fwd_t),
            backward_ms: median(bwd_t),
            loss_ms: median(loss_t),
            step_ms: median(step_t),
            far_step_ms: median(far_t),
        });
    }
    Ok(RasterBench {
        adapter: ctx.adapter_name(),
        float_atomics: ctx.float_atomics,
        subgroups: ctx.subgroups,
        frame: rgb_path.display().to_string(),
        cases: out,
    })
}

impl std::fmt::Display for RasterBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "adapter: {} (float atomics: {}, subgroup reductions: {})",
            self.adapter, self.float_atomics, self.subgroups
        )?;
        writeln!(f, "frame:   {}", self.frame)?;
        writeln!(
            f,
            "{:>9} {:>9} {:>10} {:>11} {:>11} {:>9} {:>10} {:>14}",
            "size",
            "gaussians",
            "isects",
            "forward ms",
            "backward ms",
            "loss ms",
            "step ms",
            "far step ms"
        )?;
        for c in &self.cases {
            writeln!(
                f,
                "{:>9} {:>9} {:>10} {:>11.1} {:>11.1} {:>9.1} {:>10.1} {:>14.1}",
                format!("{}x{}", c.width, c.height),
                c.gaussians,
                c.intersections,
                c.forward_ms,
                c.backward_ms,
                c.loss_ms,
                c.step_ms,
                c.far_step_ms
            )?;
        }
        for c in self.cases.iter().filter(|c| !c.kernels.is_empty()) {
            let total: f64 = c.kernels.iter().map(|k| k.ms).sum();
            writeln!(
                f,
                "kernels of one step at {}x{} / {} (device time, {total:.1} ms in all):",
                c.width, c.height, c.gaussians
            )?;
            for k in &c.kernels {
                writeln!(
                    f,
                    "  {:>9.2} ms {:>5.1} %  {:>4}x  {}",
                    k.ms,
                    100.0 * k.ms / total.max(1e-9),
                    k.dispatches,
                    k.site
                )?;
            }
        }
        Ok(())
    }
}

/// Similarity statistics of a place descriptor over every pair of frames at least `min_gap`
/// apart: pairs are revisits when their reference cameras are within `radius` metres and
/// their optical axes within `max_angle_deg`, other places when they are more than twice
/// either apart; pairs in between are counted as ambiguous and left out of the scores.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PlaceBench {
    pub descriptor: String,
    pub frames: usize,
    pub min_gap: usize,
    pub radius_m: f64,
    pub max_angle_deg: f64,
    pub revisits: usize,
    pub others: usize,
    pub ambiguous: usize,
    /// Percentiles (5, 50, 95) of the revisits' similarities.
    pub revisit_percentiles: [f32; 3],
    /// Percentiles (5, 50, 95, 99) and the maximum of the other pairs' similarities.
    pub other_percentiles: [f32; 5],
    /// (threshold, precision, recall) over the pairs.
    pub thresholds: Vec<(f32, f64, f64)>,
    pub describe_ms: f64,
}

fn percentile(sorted: &[f32], p: f64) -> f32 {
    if sorted.is_empty() {
        return f32::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Describes every `stride`-th frame of `ds` and scores every pair (see [`PlaceBench`]).
pub fn place(
    ds: &dyn crate::dataset::Dataset,
    descriptor: &dyn crate::slam::place::PlaceDescriptor,
    stride: usize,
    min_gap: usize,
    radius: f64,
    max_angle_deg: f64,
) -> Result<PlaceBench> {
    use crate::slam::place::similarity;
    let stride = stride.max(1);
    let mut frames = Vec::new();
    let t0 = Instant::now();
    for i in (0..ds.len()).step_by(stride) {
        let Some(t_cw) = ds.reference_pose_cw(i) else {
            continue;
        };
        let f = ds.frame(i)?;
        let d = descriptor
            .describe(&f.rgb)
            .map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?;
        frames.push((i, t_cw.inverse(), d));
    }
    anyhow::ensure!(frames.len() >= 2, "the place benchmark needs posed frames");
    let describe_ms = t0.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
    let (mut revisits, mut others, mut ambiguous) = (Vec::new(), Vec::new(), 0);
    let cos_max = max_angle_deg.to_radians().cos();
    let cos_far = (2.0 * max_angle_deg).to_radians().cos();
    for (a, (i, pa, da)) in frames.iter().enumerate() {
        for (j, pb, db) in &frames[a + 1..] {
            if j - i < min_gap {
                continue;
            }
            let distance = (pa.translation - pb.translation).length();
            let axis = |p: &Se3| p.rotation * glam::DVec3::Z;
            let cos = axis(pa).dot(axis(pb));
            let s = similarity(da, db);
            if distance <= radius && cos >= cos_max {
                revisits.push(s);
            } else if distance > 2.0 * radius || cos < cos_far {
                others.push(s);
            } else {
                ambiguous += 1;
            }
        }
    }
    revisits.sort_by(f32::total_cmp);
    others.sort_by(f32::total_cmp);
    let thresholds = (6..=19)
        .map(|k| {
            let t = k as f32 * 0.05;
            let tp = revisits.iter().filter(|&&s| s > t).count() as f64;
            let fp = others.iter().filter(|&&s| s > t).count() as f64;
            let precision = if tp + fp > 0.0 { tp / (tp + fp) } else { 1.0 };
            (t, precision, tp / revisits.len().max(1) as f64)
        })
        .collect();
    Ok(PlaceBench {
        descriptor: descriptor.name().to_string(),
        frames: frames.len(),
        min_gap,
        radius_m: radius,
        max_angle_deg,
        revisits: revisits.len(),
        others: others.len(),
        ambiguous,
        revisit_percentiles: [0.05, 0.5, 0.95].map(|p| percentile(&revisits, p)),
        other_percentiles: [
            percentile(&others, 0.05),
            percentile(&others, 0.5),
            percentile(&others, 0.95),
            percentile(&others, 0.99),
            others.last().copied().unwrap_or(f32::NAN),
        ],
        thresholds,
        describe_ms,
    })
}

impl std::fmt::Display for PlaceBench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "descriptor {}: {} frames, pairs >= {} frames apart; revisit = within {} m and {} deg",
            self.descriptor, self.frames, self.min_gap, self.radius_m, self.max_angle_deg
        )?;
        let [r5, r50, r95] = self.revisit_percentiles;
        let [o5, o50, o95, o99, omax] = self.other_percentiles;
        writeln!(
            f,
            "  revisits {:6}  similarity p5 {r5:.3}  p50 {r50:.3}  p95 {r95:.3}",
            self.revisits
        )?;
        writeln!(
            f,
            "  others   {:6}  similarity p5 {o5:.3}  p50 {o50:.3}  p95 {o95:.3}  p99 {o99:.3}  max {omax:.3}",
            self.others
        )?;
        writeln!(f, "  ambiguous {:5}  (left out)", self.ambiguous)?;
        writeln!(f, "  {:>9} {:>9} {:>7}", "threshold", "precision", "recall")?;
        for (t, p, r) in &self.thresholds {
            writeln!(f, "  {t:>9.2} {p:>9.3} {r:>7.3}")?;
        }
        writeln!(f, "  describe {:.1} ms a frame", self.describe_ms)
    }
}
