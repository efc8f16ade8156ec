//! `geogs run`, `demo`, `fit`, `replay` and `bench`: the pipeline on the GPU, offline or through
//! the service in-process.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use geogs::service::client::StreamEvent;

use super::{parse_size, read_pipeline_config, DatasetArgs, ModelSpec};

#[derive(Args)]
pub struct RunArgs {
    #[command(flatten)]
    frames: DatasetArgs,
    /// `fast` (CPU-friendly: at most 160 px wide, fewer steps) or `paper` (the paper's settings at
    /// the dataset's resolution).
    #[arg(long, value_enum, default_value_t = geogs::run::Preset::Fast)]
    preset: geogs::run::Preset,
    /// Output folder: trajectory.tum, keyframes.tum, map.ply, far_field.png, renders/,
    /// metrics.json.
    #[arg(long, default_value = "out/run")]
    out: PathBuf,
    /// Print the run report (metrics.json) as one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Geometric prior: `depth` (RGB-D, the default for datasets with depth) or, monocular,
    /// `vggt:MODEL.onnx` (a VGGT export, see the README) or
    /// `reference[:scale=S,trans=M,rot_deg=D,depth=F,seed=N]` (evaluation only: the
    /// dataset's reference depth and poses, degraded and seeded).
    #[arg(long, default_value = "depth")]
    prior: geogs::run::PriorSpec,
    /// ONNX Runtime execution provider for `--prior vggt:…`.
    #[arg(long, value_enum, default_value_t = geogs::prior::runtime::ExecutionProvider::Cpu)]
    ort_provider: geogs::prior::runtime::ExecutionProvider,
    /// JSON pipeline configuration laid over the preset's: any part of a
    /// `slam::pipeline::PipelineConfig` (objects merge, other values replace; the working
    /// resolution still follows the preset).
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// Evaluation: add a seeded random walk to the keyframe poses, RATE metres and 10·RATE
    /// degrees of standard deviation per metre travelled (monocular: and each window's scale
    /// times exp(RATE·N(0, 1))), so that loop closure has drift to correct.
    #[arg(long, value_name = "RATE")]
    inject_drift: Option<f64>,
    /// Seed of `--inject-drift`'s random walk.
    #[arg(long, default_value_t = 0, requires = "inject_drift")]
    seed: u64,
    /// Run without loop closure (the ablation of the paper's Table IV).
    #[arg(long)]
    no_loop_closure: bool,
    /// Run without the far field (pixels without depth get Gaussians at the frame's far
    /// depth instead, as before it): the ablation of the far field.
    #[arg(long)]
    no_far_field: bool,
    /// Keyframes by optical-flow displacement alone, as the paper (without the tests that
    /// make a keyframe of a frame the map leaves uncovered, or that no keyframe sees): the
    /// ablation of those tests.
    #[arg(long)]
    no_coverage_keyframes: bool,
    /// A model as NAME=PATH: `megaloc=MODEL.onnx` recognises places for loop closure
    /// (instead of the model-free descriptor; see the README). The monocular prior is chosen
    /// with `--prior vggt:…`.
    #[arg(long = "model", value_name = "NAME=PATH")]
    models: Vec<ModelSpec>,
    /// Evaluation: a trajectory file (TUM, .log, KITTI, JSON, EuRoC by extension) that replaces
    /// the dataset's reference poses, paired by timestamp (frame index where the dataset has
    /// none) within 0.02 s, for the ATE and for `--prior reference`. For a dataset that ships
    /// an estimate rather than ground truth (see scripts/icp_reference.py).
    #[arg(long, value_name = "FILE")]
    reference: Option<PathBuf>,
    /// Evaluation: an LPIPS export (clients/export_lpips_onnx.py) for the paper's protocol
    /// (every keyframe at 518 px wide: PSNR, SSIM, LPIPS); without it LPIPS is reported as
    /// not computed.
    #[arg(long, value_name = "MODEL.onnx")]
    lpips: Option<PathBuf>,
}

#[derive(Args)]
pub struct ReplayArgs {
    /// The session log (`session.mcap` in the server's session folder).
    log: PathBuf,
    /// Output folder (what `geogs run` writes).
    #[arg(long, default_value = "out/replay")]
    out: PathBuf,
    /// Print the report as one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
pub struct DemoArgs {
    #[command(flatten)]
    frames: DatasetArgs,
    /// `fast` (CPU-friendly) or `paper`, as for `geogs run`.
    #[arg(long, value_enum, default_value_t = geogs::run::Preset::Fast)]
    preset: geogs::run::Preset,
    /// Output folder: trajectory, renders, map.ply, log.mcap, summary.json.
    #[arg(long, default_value = "geogs-out")]
    out: PathBuf,
    /// JSON pipeline configuration laid over the preset's (as `geogs run`).
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// Print the summary as one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// Keep the server up afterwards and print the browser viewer's address for the session
    /// (until Ctrl-C).
    #[arg(long)]
    serve: bool,
}

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Forward, backward and full-step times at 320×240 and 640×480 with ~50k and ~200k
    /// Gaussians initialised from a real frame.
    Raster {
        /// ICL-NUIM / Open3D folder with image/00000.jpg and depth/00000.png.
        #[arg(long, default_value = "../shared/data/icl_livingroom1")]
        data: PathBuf,
        /// Timed repetitions per case (after one warm-up).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Only these cases, as WxH:N (e.g. 320x240:50000); default: the four standard ones.
        #[arg(long = "case")]
        cases: Vec<String>,
        /// Ignore float atomics even if the adapter has them.
        #[arg(long)]
        no_float_atomics: bool,
        /// Use subgroup reductions in the backward pass even on a CPU adapter.
        #[arg(long)]
        force_subgroups: bool,
        /// Also time one step's kernels on the device, by dispatch site (timestamp queries).
        #[arg(long)]
        kernels: bool,
        /// The trainer keeps its buffers from step to step (`optim.keep_buffers`), to compare.
        #[arg(long)]
        keep_buffers: bool,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Place recognition on a posed sequence: how a place descriptor's similarity separates
    /// revisits from other places (precision and recall per threshold; τ_sim).
    Place {
        /// `megaloc=MODEL.onnx` measures MegaLoc; without it, the model-free descriptor.
        #[arg(long = "model", value_name = "NAME=PATH")]
        model: Option<ModelSpec>,
        /// ONNX Runtime execution provider for `--model`.
        #[arg(long, value_enum, default_value_t = geogs::prior::runtime::ExecutionProvider::Cpu)]
        ort_provider: geogs::prior::runtime::ExecutionProvider,
        /// A posed dataset folder.
        #[arg(long, default_value = "../shared/data/icl_livingroom1")]
        data: PathBuf,
        /// Describe every K-th frame.
        #[arg(long, default_value_t = 1)]
        stride: usize,
        /// Only pairs at least this many frames apart (neighbours in time are not loops).
        #[arg(long, default_value_t = 30)]
        min_gap: usize,
        /// A revisit: reference camera centres at most this far apart (metres)...
        #[arg(long, default_value_t = 0.3)]
        radius: f64,
        /// ...and optical axes at most this many degrees apart.
        #[arg(long, default_value_t = 20.0)]
        max_angle_deg: f64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
pub struct FitArgs {
    /// The image to fit (PNG or JPEG).
    image: PathBuf,
    /// Depth image (16-bit PNG) for initialisation and the geometric loss; else a plane at 2 m.
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Depth units per metre (TUM 5000, ICL-NUIM/Open3D 1000, Replica 6553.5).
    #[arg(long, default_value_t = 1000.0)]
    depth_scale: f64,
    /// fx,fy,cx,cy at the image's own resolution (default: fx = fy = width, centred).
    #[arg(long)]
    intrinsics: Option<String>,
    /// Resize to WxH before fitting (intrinsics are scaled to match).
    #[arg(long)]
    size: Option<String>,
    /// Optimisation steps.
    #[arg(long, default_value_t = 500)]
    iters: usize,
    /// Gaussians to initialise from the image.
    #[arg(long, default_value_t = 30_000)]
    gaussians: usize,
    /// Output folder: render.png, map.ply.
    #[arg(long, default_value = "out/fit")]
    out: PathBuf,
    /// Print the figures (PSNR, SSIM, Gaussians, ms per step) as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(args: RunArgs) -> Result<()> {
    let RunArgs {
        frames,
        preset,
        out,
        json,
        prior,
        ort_provider,
        pipeline_config,
        inject_drift,
        seed,
        no_loop_closure,
        no_far_field,
        no_coverage_keyframes,
        models,
        reference,
        lpips,
    } = args;
    let mut megaloc = None;
    for m in &models {
        match m {
            ModelSpec::Megaloc(path) => {
                // Before the GPU starts: a wrong path is the commonest mistake.
                anyhow::ensure!(
                    path.is_file(),
                    "--model {m}: the ONNX model file does not exist"
                );
                megaloc = Some(path.clone());
            }
            ModelSpec::Vggt(_) => anyhow::bail!("--model {m}: give VGGT as --prior vggt:PATH.onnx"),
        }
    }
    if let Some(r) = inject_drift {
        anyhow::ensure!(
            r.is_finite() && r >= 0.0,
            "--inject-drift must be a non-negative rate, got {r}"
        );
    }
    let (path, mut ds) = frames.open()?;
    if let Some(file) = &reference {
        let format = geogs::trajectory::TrajectoryFormat::from_path(file);
        let traj = geogs::trajectory::Trajectory::read(file, format)
            .with_context(|| format!("--reference {}", file.display()))?;
        let matched = ds
            .set_reference(&traj, 0.02, file)
            .with_context(|| format!("--reference {}", file.display()))?;
        tracing::info!(
            matched,
            frames = geogs::dataset::Dataset::len(&ds),
            "reference poses from {}",
            file.display()
        );
    }
    let config = pipeline_config
        .as_deref()
        .map(read_pipeline_config)
        .transpose()?;
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let ds = std::sync::Arc::new(ds);
    let opts = geogs::run::RunOptions {
        preset,
        prior,
        provider: ort_provider,
        config,
        inject_drift: inject_drift.map(|rate| geogs::slam::pipeline::DriftInjection { rate, seed }),
        no_loop_closure,
        no_far_field,
        no_coverage_keyframes,
        megaloc,
        reference,
        lpips,
    };
    let progress = super::progress::TerminalProgress::unless(json, "run");
    let r = geogs::run::run_dataset(ctx, ds, &opts, &out, &progress)?;
    drop(progress);
    if json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "run {} ({} frames, {}x{}, preset {:?})",
            path.display(),
            r.frames,
            r.resolution[0],
            r.resolution[1],
            preset
        );
        print!("{r}");
        println!("  wrote {}", out.display());
    }
    Ok(())
}

pub fn replay(args: ReplayArgs) -> Result<()> {
    let ReplayArgs { log, out, json } = args;
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let progress = super::progress::TerminalProgress::unless(json, "replay");
    let r = geogs::service::replay::replay(ctx, &log, &out, &progress)?;
    drop(progress);
    if json {
        let mut v = serde_json::to_value(&r.report)?;
        v["frames_in_log"] = r.frames_in_log.into();
        v["log_complete"] = r.log_complete.into();
        println!("{v}");
    } else {
        println!(
            "replay {}: {} frames in the log ({})",
            log.display(),
            r.frames_in_log,
            if r.log_complete {
                "complete"
            } else {
                "cut short, recovered up to the last complete chunk"
            },
        );
        print!("{}", r.report);
        println!("  wrote {}", out.display());
    }
    Ok(())
}

pub fn bench(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Place {
            model,
            ort_provider,
            data,
            stride,
            min_gap,
            radius,
            max_angle_deg,
            json,
        } => {
            let ds = geogs::dataset::open(&data, &Default::default())
                .with_context(|| format!("cannot open {}", data.display()))?;
            let descriptor: Box<dyn geogs::slam::place::PlaceDescriptor> = match &model {
                None => Box::new(geogs::slam::place::GradientThumbnail::default()),
                Some(m @ ModelSpec::Megaloc(path)) => {
                    let model = geogs::prior::megaloc::MegaLocModel::load(path, ort_provider)
                        .with_context(|| format!("--model {m}"))?;
                    Box::new(geogs::prior::megaloc::MegaLoc::new(std::sync::Arc::new(
                        model,
                    )))
                }
                Some(m) => anyhow::bail!("--model {m}: expected megaloc=PATH.onnx"),
            };
            let report = geogs::bench::place(
                ds.as_ref(),
                descriptor.as_ref(),
                stride,
                min_gap,
                radius,
                max_angle_deg,
            )?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print!("{report}");
            }
            Ok(())
        }
        raster @ BenchCommand::Raster { .. } => bench_raster(raster),
    }
}

fn bench_raster(cmd: BenchCommand) -> Result<()> {
    let BenchCommand::Raster {
        data,
        repeats,
        cases,
        no_float_atomics,
        force_subgroups,
        kernels,
        keep_buffers,
        json,
    } = cmd
    else {
        unreachable!("bench() passes Raster only")
    };
    let cases: Vec<(u32, u32, usize)> = if cases.is_empty() {
        vec![
            (320, 240, 50_000),
            (320, 240, 200_000),
            (640, 480, 50_000),
            (640, 480, 200_000),
        ]
    } else {
        cases
            .iter()
            .map(|c| {
                let (size, n) = c
                    .split_once(':')
                    .with_context(|| format!("--case '{c}': expected WxH:N"))?;
                let (w, h) = parse_size(size)?;
                let n: usize = n
                    .parse()
                    .with_context(|| format!("--case '{c}': bad count"))?;
                Ok((w, h, n))
            })
            .collect::<Result<_>>()?
    };
    let ctx = geogs::gpu::GpuContext::new(&geogs::gpu::GpuOptions {
        disable_float_atomics: no_float_atomics,
        disable_subgroups: false,
        force_subgroups,
        ..Default::default()
    })?;
    let report = geogs::bench::raster(ctx, &data, repeats.max(1), &cases, kernels, keep_buffers)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{report}");
    }
    Ok(())
}

pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let (_, ds) = args.frames.open()?;
    let pipeline = args
        .pipeline_config
        .as_deref()
        .map(read_pipeline_config)
        .transpose()?;
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let n = geogs::dataset::Dataset::len(&ds);
    let json = args.json;
    let progress = super::progress::TerminalProgress::unless(json, "demo");
    // Shared with --serve's callback, which ends the progress line before printing.
    let shown = std::sync::Arc::new(std::sync::Mutex::new(Some(progress)));
    let to_end = shown.clone();
    let opts = geogs::demo::DemoOptions {
        dataset: std::sync::Arc::new(ds),
        out: args.out,
        preset: args.preset,
        pipeline,
        serve: args.serve.then(|| {
            let serve: geogs::demo::ServeAfter = std::sync::Arc::new(move |s, token| {
                drop(to_end.lock().unwrap().take());
                print_demo_summary(s, json);
                let url = geogs::demo::viewer_url(s.http, &s.session_id);
                // On stderr with --json, so that stdout stays one JSON object.
                let text = format!(
                    "geogs demo: the viewer is at {url}\n\
                     geogs demo: session token (paste it into the viewer's key field; it is \
                     a secret, keep it out of URLs): {token}\n\
                     geogs demo: serving until Ctrl-C"
                );
                if json {
                    eprintln!("{text}");
                } else {
                    println!("{text}");
                }
            });
            serve
        }),
    };
    if !json {
        if let Some(p) = shown.lock().unwrap().as_ref() {
            p.eprintln(&format!(
                "geogs demo: serving gRPC and REST on loopback, streaming {n} frames as one session"
            ));
        }
    }
    let mut keyframes = 0;
    let s = geogs::demo::run(ctx, &opts, |event| {
        let shown = shown.lock().unwrap();
        let Some(progress) = shown.as_ref() else {
            return;
        };
        match event {
            StreamEvent::Result(r) => {
                progress.stream_result(r, n, &mut keyframes);
                if !json && r.keyframe {
                    progress.eprintln(&format!(
                        "  frame {:3}/{n}  keyframe  gaussians {}  {:.0} ms",
                        r.sequence + 1,
                        r.gaussians,
                        r.processing_ms
                    ));
                }
            }
            StreamEvent::Closing => {
                progress.waiting("closing the session (final adjustment), then fetching over REST")
            }
        }
    })?;
    drop(shown.lock().unwrap().take());
    // With --serve the summary was printed before serving.
    if opts.serve.is_none() {
        print_demo_summary(&s, json);
    }
    Ok(())
}

/// The demo's summary on stdout: one JSON object with `json`, else text.
fn print_demo_summary(s: &geogs::demo::DemoSummary, json: bool) {
    if json {
        println!(
            "{}",
            serde_json::to_string(s).expect("the summary serialises")
        );
        return;
    }
    let f = &s.files;
    let ate = s.ate_rmse_m.map_or("no reference".to_string(), |a| {
        format!("{:.2} cm", a * 100.0)
    });
    println!(
        "geogs demo: session {id}\n\
         \x20 frames {frames}, keyframes {kf:?}, Gaussians {g}\n\
         \x20 ATE RMSE (all frames, SE(3)-aligned)         {ate}\n\
         \x20 PSNR, keyframes at their poses (training)   {kp:.2} dB\n\
         \x20 PSNR, novel view (held-out frame {nf}, halfway between frames {a} and {b}), {w}x{h}  {np:.2} dB\n\
         \x20 streaming {ss:.1} s ({fps:.2} frames/s), close {cs:.1} s, REST fetches {fs:.1} s, wall {ws:.1} s\n\
         wrote\n\
         \x20 {traj} (TUM, camera-to-world), {kfs}\n\
         \x20 {novel}, {kfr}/\n\
         \x20 {map} (3DGS PLY), {summary}\n\
         \x20 {log}: open it in Foxglove (File > Open local file) or with `rerun {log}`",
        id = s.session_id,
        frames = s.frames,
        kf = s.keyframes,
        g = s.gaussians,
        kp = s.keyframe_psnr_db,
        nf = s.novel_view.frame,
        a = s.novel_view.between_frames[0],
        b = s.novel_view.between_frames[1],
        w = s.novel_view.width,
        h = s.novel_view.height,
        np = s.novel_view.psnr_db,
        ss = s.streaming_s,
        fps = s.streaming_fps,
        cs = s.close_s,
        fs = s.fetch_s,
        ws = s.wall_s,
        traj = f.trajectory.display(),
        kfs = f.keyframes.display(),
        novel = f.novel_view.display(),
        kfr = f.keyframe_renders.display(),
        map = f.map.display(),
        summary = f.summary.display(),
        log = f.log.display(),
    );
}

pub fn fit(args: FitArgs) -> Result<()> {
    use geogs::geometry::PinholeIntrinsics;
    use geogs::image::{load_depth, load_rgb, DepthImage};
    let rgb = load_rgb(&args.image)?;
    let (w0, h0) = rgb.dimensions();
    let k0 = match &args.intrinsics {
        Some(s) => PinholeIntrinsics::parse_fxfycxcy(s, w0, h0).map_err(anyhow::Error::msg)?,
        None => PinholeIntrinsics::new(
            w0 as f64,
            w0 as f64,
            w0 as f64 / 2.0,
            h0 as f64 / 2.0,
            w0,
            h0,
        ),
    };
    let (w, h) = match &args.size {
        Some(s) => parse_size(s)?,
        None => (w0, h0),
    };
    let k = k0.scaled_to(w, h);
    let rgb = if (w, h) == (w0, h0) {
        rgb
    } else {
        ::image::imageops::resize(&rgb, w, h, ::image::imageops::FilterType::Triangle)
    };
    let (depth, use_depth) = match &args.depth {
        Some(p) => {
            let d = load_depth(p, args.depth_scale)?;
            anyhow::ensure!(
                (d.width, d.height) == (w0, h0),
                "depth {} is {}x{} but the image is {w0}x{h0}",
                p.display(),
                d.width,
                d.height
            );
            (d.resize_nearest(w, h), true)
        }
        None => (DepthImage::new(w, h, vec![2.0; (w * h) as usize]), false),
    };
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let opts = geogs::splat::fit::FitOptions {
        iterations: args.iters,
        gaussians: args.gaussians,
        ..Default::default()
    };
    let progress = super::progress::TerminalProgress::unless(args.json, "fit");
    let fit =
        geogs::splat::fit::fit_image(ctx, &rgb, &depth, &k, use_depth, &opts, &mut |d, n| {
            progress.steps(d, n, "steps")
        })?;
    drop(progress);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let render_path = args.out.join("render.png");
    fit.render
        .save(&render_path)
        .with_context(|| format!("cannot write {}", render_path.display()))?;
    let ply_path = args.out.join("map.ply");
    geogs::splat::ply::save_ply(&ply_path, &fit.gaussians)
        .with_context(|| format!("cannot write {}", ply_path.display()))?;
    let r = &fit.report;
    if args.json {
        println!(
            "{}",
            serde_json::json!({"psnr": r.psnr, "ssim": r.ssim, "gaussians": r.gaussians, "ms_per_iter": r.ms_per_iter,
                "iterations": r.iterations, "final_loss": r.final_loss, "adapter": r.adapter})
        );
    } else {
        println!(
            "fit {}x{} with {} Gaussians, {} iterations on {}\n  PSNR {:.2} dB  SSIM {:.4}  {:.1} ms/iter\n  wrote {} and {}",
            w,
            h,
            r.gaussians,
            r.iterations,
            r.adapter,
            r.psnr,
            r.ssim,
            r.ms_per_iter,
            render_path.display(),
            ply_path.display()
        );
    }
    Ok(())
}
