//! `geogs bench raster`: forward, backward and full-step timings of the rasterizer on a real
//! frame (ICL-NUIM living room, ../shared/data/icl_livingroom1), at 320×240 and 640×480 with
//! about 50k and 200k Gaussians. Prints figures; asserts nothing.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::GpuContext;
use crate::image::{load_depth, load_rgb};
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
) -> Result<RasterBench> {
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
        let mut trainer = Trainer::new(ctx.clone(), LearningRates::default());
        let pyramid = trainer.pyramid(Target::upload(&ctx, &rgb, Some(&depth))?, 1)?;
        let camera = Camera {
            t_cw: Se3::IDENTITY,
            intrinsics: k,
            background: [0.0; 3],
        };
        let mut views = vec![View::new(camera, pyramid)];
        let weights = LossWeights::default();
        // Warm-up: pipeline compilation happened at construction; one step settles allocations.
        trainer.step(&step_map, &mut views, 0, &weights)?;
        let (mut fwd_t, mut bwd_t, mut loss_t, mut step_t) = (vec![], vec![], vec![], vec![]);
        let mut intersections = 0;
        for _ in 0..repeats {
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
                (0.0, 0.0),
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
        }
        out.push(RasterCase {
            width: w,
            height: h,
            gaussians: map.len(),
            intersections,
            forward_ms: median(fwd_t),
            backward_ms: median(bwd_t),
            loss_ms: median(loss_t),
            step_ms: median(step_t),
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
            "{:>9} {:>9} {:>10} {:>11} {:>11} {:>9} {:>10}",
            "size", "gaussians", "isects", "forward ms", "backward ms", "loss ms", "step ms"
        )?;
        for c in &self.cases {
            writeln!(
                f,
                "{:>9} {:>9} {:>10} {:>11.1} {:>11.1} {:>9.1} {:>10.1}",
                format!("{}x{}", c.width, c.height),
                c.gaussians,
                c.intersections,
                c.forward_ms,
                c.backward_ms,
                c.loss_ms,
                c.step_ms
            )?;
        }
        Ok(())
    }
}
