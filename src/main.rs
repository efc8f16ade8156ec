//! The `geogs` command line. Each subcommand is a thin shell over the library; errors are
//! printed once here, as `error: …` with exit status 2.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

use geogs::dataset::{info as dataset_info, open, DatasetKind, OpenOptions};
use geogs::eval::ate::{ate, rpe, AlignMode, AteOptions, DeltaUnit, PoseRelation, RpeOptions};
use geogs::eval::image_metrics::{evaluate_folders, evaluate_pair, ImageReport};
use geogs::trajectory::{Trajectory, TrajectoryFormat};

#[derive(Parser)]
#[command(
    name = "geogs",
    version,
    about = "Online 3D Gaussian Splatting SLAM (GeoGS-SLAM)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate trajectories (ATE, RPE) and renders (PSNR, SSIM).
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Inspect datasets.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Run the SLAM pipeline over a dataset (default: the embedded 60-frame ICL-NUIM sample).
    Run {
        /// Dataset path, optionally prefixed `tum:`, `replica:`, `icl:` or `folder:`.
        dataset: Option<String>,
        #[arg(long, value_enum, default_value_t = geogs::slam::run::Preset::Fast)]
        preset: geogs::slam::run::Preset,
        #[arg(long, default_value_t = 1)]
        stride: usize,
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long, default_value = "out/run")]
        out: PathBuf,
        #[arg(long)]
        json: bool,
        /// Geometric prior: `depth` (RGB-D, the default for datasets with depth) or, monocular,
        /// `vggt:MODEL.onnx` (a VGGT export, see the README) or
        /// `reference[:scale=S,trans=M,rot_deg=D,depth=F,seed=N]` (evaluation only: the
        /// dataset's reference depth and poses, degraded and seeded).
        #[arg(long, default_value = "depth")]
        prior: geogs::slam::run::PriorSpec,
        /// ONNX Runtime execution provider for `--prior vggt:…`.
        #[arg(long, value_enum, default_value_t = geogs::prior::runtime::ExecutionProvider::Cpu)]
        ort_provider: geogs::prior::runtime::ExecutionProvider,
        /// JSON pipeline configuration replacing the preset's (`slam::pipeline::PipelineConfig`;
        /// the working resolution still follows the preset).
        #[arg(long)]
        pipeline_config: Option<PathBuf>,
    },
    /// The main job: start the server in this process, stream a dataset (default: the
    /// embedded sample) over gRPC, fetch the trajectory, a novel view, the map and the log
    /// over REST into --out, and print ATE, PSNR and timings.
    Demo(DemoArgs),
    /// Benchmarks (print figures; record them in BENCHMARKS.md).
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Run the reconstruction server (gRPC `geogs.v1.Reconstruction`, health, reflection).
    Serve(ServeArgs),
    /// Stream a dataset to a server as one session and print the per-frame results.
    Stream(StreamArgs),
    /// Re-run a session from its MCAP log (also a log cut short by a crash); writes what
    /// `geogs run` writes.
    Replay {
        log: PathBuf,
        #[arg(long, default_value = "out/replay")]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Fit a Gaussian map to one image from a fixed camera; writes render.png and map.ply.
    Fit(FitArgs),
    /// Convert a trajectory between TUM, KITTI, Open3D .log and JSON.
    Convert {
        input: PathBuf,
        output: PathBuf,
        /// Input format (default: from the extension; .txt is TUM).
        #[arg(long)]
        from: Option<TrajectoryFormat>,
        /// Output format (default: from the extension).
        #[arg(long)]
        to: Option<TrajectoryFormat>,
    },
}

#[derive(Args)]
struct DemoArgs {
    /// Dataset path as for `geogs run` (default: the embedded 60-frame ICL-NUIM sample).
    dataset: Option<String>,
    #[arg(long, value_enum, default_value_t = geogs::slam::run::Preset::Fast)]
    preset: geogs::slam::run::Preset,
    #[arg(long)]
    limit: Option<usize>,
    #[arg(long, default_value = "geogs-out")]
    out: PathBuf,
    /// JSON pipeline configuration replacing the preset's (as `geogs run`).
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// Print the summary as one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Forward, backward and full-step times at 320×240 and 640×480 with ~50k and ~200k
    /// Gaussians initialised from a real frame.
    Raster {
        /// ICL-NUIM / Open3D folder with image/00000.jpg and depth/00000.png.
        #[arg(long, default_value = "../shared/data/icl_livingroom1")]
        data: PathBuf,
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
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
struct FitArgs {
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
    #[arg(long, default_value_t = 500)]
    iters: usize,
    #[arg(long, default_value_t = 30_000)]
    gaussians: usize,
    #[arg(long, default_value = "out/fit")]
    out: PathBuf,
    #[arg(long)]
    json: bool,
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size '{s}': expected WxH, e.g. 320x240"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size '{s}': bad width"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size '{s}': bad height"))?;
    anyhow::ensure!(
        w > 0 && h > 0 && w <= 8192 && h <= 8192,
        "--size '{s}': each side must be 1..8192"
    );
    Ok((w, h))
}

fn fit(args: FitArgs) -> Result<()> {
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
    let fit = geogs::splat::fit::fit_image(ctx, &rgb, &depth, &k, use_depth, &opts)?;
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

#[derive(Args)]
struct TrajectoryPair {
    /// Reference (ground-truth) trajectory.
    #[arg(long = "ref")]
    reference: PathBuf,
    /// Estimated trajectory.
    #[arg(long)]
    est: PathBuf,
    /// File format of both (default: from the extension; .txt is TUM).
    #[arg(long)]
    format: Option<TrajectoryFormat>,
    /// Largest timestamp difference for association, seconds (evo's --t_max_diff).
    #[arg(long, default_value_t = 0.01)]
    max_dt: f64,
    /// Offset added to the estimate's timestamps, seconds (evo's --t_offset).
    #[arg(long, default_value_t = 0.0)]
    offset: f64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

impl TrajectoryPair {
    fn load(&self) -> Result<(Trajectory, Trajectory)> {
        let f = |p: &PathBuf| {
            self.format
                .unwrap_or_else(|| TrajectoryFormat::from_path(p))
        };
        let r = Trajectory::read(&self.reference, f(&self.reference))?;
        let e = Trajectory::read(&self.est, f(&self.est))?;
        Ok((r, e))
    }
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Absolute trajectory error of the translation part, as `evo_ape … -as`.
    Ate {
        #[command(flatten)]
        pair: TrajectoryPair,
        /// Alignment of the estimate onto the reference.
        #[arg(long, value_enum, default_value_t = AlignMode::Sim3)]
        align: AlignMode,
    },
    /// Relative pose error over consecutive pairs, as `evo_rpe`.
    Rpe {
        #[command(flatten)]
        pair: TrajectoryPair,
        #[arg(long, value_enum, default_value_t = AlignMode::None)]
        align: AlignMode,
        #[arg(long, default_value_t = 1.0)]
        delta: f64,
        #[arg(long, value_enum, default_value_t = DeltaUnit::Frames)]
        delta_unit: DeltaUnit,
        #[arg(long, value_enum, default_value_t = PoseRelation::TransPart)]
        relation: PoseRelation,
        /// Pick pose pairs along the reference's path (default: the estimate's, as evo).
        #[arg(long)]
        pairs_from_reference: bool,
    },
    /// PSNR and SSIM of rendered images against references (folders matched by file name,
    /// or two single images).
    Images {
        #[arg(long = "ref")]
        reference: PathBuf,
        #[arg(long)]
        est: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Kind, frame count, resolution, and whether depth, intrinsics and poses are present.
    Info {
        path: PathBuf,
        /// Force the layout instead of detecting it.
        #[arg(long)]
        kind: Option<DatasetKind>,
        #[arg(long)]
        json: bool,
    },
}

fn print_stats(title: &str, s: &geogs::eval::ate::ErrorStats, extra: &[(&str, String)]) {
    println!("{title}");
    for (k, v) in extra {
        println!("  {k:<8} {v}");
    }
    for (k, v) in [
        ("rmse", s.rmse),
        ("mean", s.mean),
        ("median", s.median),
        ("std", s.std),
        ("min", s.min),
        ("max", s.max),
        ("sse", s.sse),
    ] {
        println!("  {k:<8} {v:.6}");
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Eval(EvalCommand::Ate { pair, align }) => {
            let (r, e) = pair.load()?;
            let opts = AteOptions {
                align,
                max_dt: pair.max_dt,
                offset: pair.offset,
            };
            let res = ate(&r, &e, &opts)?;
            if pair.json {
                println!("{}", serde_json::to_string(&res)?);
            } else {
                print_stats(
                    "ATE (translation, m)",
                    &res.stats,
                    &[
                        (
                            "matched",
                            format!(
                                "{} of {}/{}",
                                res.matched, res.reference_poses, res.estimate_poses
                            ),
                        ),
                        ("align", format!("{:?}", res.align).to_lowercase()),
                        ("scale", format!("{:.6}", res.scale)),
                    ],
                );
            }
        }
        Command::Eval(EvalCommand::Rpe {
            pair,
            align,
            delta,
            delta_unit,
            relation,
            pairs_from_reference,
        }) => {
            let (r, e) = pair.load()?;
            let opts = RpeOptions {
                delta,
                unit: delta_unit,
                relation,
                align,
                max_dt: pair.max_dt,
                offset: pair.offset,
                pairs_from_reference,
            };
            let res = rpe(&r, &e, &opts)?;
            if pair.json {
                println!("{}", serde_json::to_string(&res)?);
            } else {
                let unit = if relation == PoseRelation::AngleDeg {
                    "deg"
                } else {
                    "m"
                };
                print_stats(
                    &format!("RPE ({relation:?}, {unit})"),
                    &res.stats,
                    &[
                        ("pairs", res.pairs.to_string()),
                        ("scale", format!("{:.6}", res.scale)),
                    ],
                );
            }
        }
        Command::Eval(EvalCommand::Images {
            reference,
            est,
            json,
        }) => {
            let report = if reference.is_dir() {
                evaluate_folders(&reference, &est)?
            } else {
                ImageReport::from_scores(vec![evaluate_pair(&reference, &est)?])
            };
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!("{}", report.to_string().trim_end());
            }
        }
        Command::Dataset(DatasetCommand::Info { path, kind, json }) => {
            let opts = OpenOptions {
                kind,
                ..Default::default()
            };
            let ds = open(&path, &opts)?;
            let info = dataset_info(ds.as_ref())?;
            if json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                println!("{}", info.to_string().trim_end());
            }
        }
        Command::Fit(args) => fit(args)?,
        Command::Demo(args) => demo(args)?,
        Command::Serve(args) => serve(args)?,
        Command::Stream(args) => stream(args)?,
        Command::Replay { log, out, json } => {
            let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
            let r = geogs::service::replay::replay(ctx, &log, &out)?;
            if json {
                let mut v = serde_json::to_value(&r.report)?;
                v["frames_in_log"] = r.frames_in_log.into();
                v["log_complete"] = r.log_complete.into();
                println!("{v}");
            } else {
                println!(
                    "replay {}: {} frames in the log ({}), {} keyframes, {} Gaussians, keyframe PSNR {:.2} dB, {:.1} s; wrote {}",
                    log.display(),
                    r.frames_in_log,
                    if r.log_complete { "complete" } else { "cut short, recovered up to the last complete chunk" },
                    r.report.keyframes,
                    r.report.gaussians,
                    r.report.psnr,
                    r.report.wall_s,
                    out.display()
                );
            }
        }
        Command::Run {
            dataset,
            preset,
            stride,
            limit,
            out,
            json,
            prior,
            ort_provider,
            pipeline_config,
        } => {
            let (path, ds) = open_spec(dataset, stride, limit)?;
            let config = match &pipeline_config {
                Some(p) => Some(
                    serde_json::from_str(
                        &std::fs::read_to_string(p)
                            .with_context(|| format!("cannot read {}", p.display()))?,
                    )
                    .with_context(|| format!("{} is no pipeline configuration", p.display()))?,
                ),
                None => None,
            };
            let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
            let ds = std::sync::Arc::new(ds);
            let opts = geogs::slam::run::RunOptions {
                preset,
                prior,
                provider: ort_provider,
                config,
            };
            let r = geogs::slam::run::run_dataset(ctx, ds, &opts, &out)?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                let s = &r.stages_ms_per_keyframe;
                println!(
                    "run {} ({} frames, {}x{}, preset {:?})",
                    path.display(),
                    r.frames,
                    r.resolution[0],
                    r.resolution[1],
                    preset
                );
                println!("  keyframes      {}", r.keyframes);
                println!("  gaussians      {}", r.gaussians);
                println!("  prior          {}", r.prior);
                match r.ate_rmse {
                    Some(v) => println!("  ATE RMSE       {:.4} m ({})", v, r.ate_align),
                    None => println!("  ATE RMSE       - (no reference poses)"),
                }
                if let Some(v) = r.ate_rmse_prior_only {
                    println!("  ATE prior only {v:.4} m (Sim(3), keyframes, before refinement)");
                }
                if let Some(v) = r.ate_rmse_all_frames {
                    println!("  ATE all frames {v:.4} m (Sim(3))");
                }
                println!(
                    "  keyframe PSNR  {:.2} dB  SSIM {:.4} (training views)",
                    r.psnr, r.ssim
                );
                if let (Some(p), Some(s)) = (r.psnr_heldout, r.ssim_heldout) {
                    println!(
                        "  held-out PSNR  {p:.2} dB  SSIM {s:.4} ({} views)",
                        r.heldout_views
                    );
                }
                if let Some(p) = r.psnr_full_res {
                    println!(
                        "  full-res PSNR  {p:.2} dB (keyframes at {}x{})",
                        r.full_resolution[0], r.full_resolution[1]
                    );
                }
                println!("  wall           {:.1} s", r.wall_s);
                println!(
                    "  ms/keyframe    tracking {:.0}  keyframe selection {:.0}  map expansion {:.0}  joint optimization {:.0}",
                    s.tracking_ms, s.keyframe_selection_ms, s.map_expansion_ms, s.joint_optimization_ms
                );
                println!("  final adjust.  {:.1} s", s.final_adjustment_ms / 1e3);
                println!("  wrote {}", out.display());
            }
        }
        Command::Bench(BenchCommand::Raster {
            data,
            repeats,
            cases,
            no_float_atomics,
            force_subgroups,
            json,
        }) => {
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
            })?;
            let report = geogs::bench::raster(ctx, &data, repeats.max(1), &cases)?;
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print!("{report}");
            }
        }
        Command::Convert {
            input,
            output,
            from,
            to,
        } => {
            let from = from.unwrap_or_else(|| TrajectoryFormat::from_path(&input));
            let to = to.unwrap_or_else(|| TrajectoryFormat::from_path(&output));
            let t = Trajectory::read(&input, from)?;
            t.write(&output, to)
                .with_context(|| format!("cannot write {}", output.display()))?;
            eprintln!("wrote {} poses to {}", t.len(), output.display());
        }
    }
    Ok(())
}

/// Opens a dataset named like `geogs run`'s argument (default: the embedded sample).
fn open_spec(
    dataset: Option<String>,
    stride: usize,
    limit: Option<usize>,
) -> anyhow::Result<(PathBuf, geogs::dataset::SequenceDataset)> {
    let spec = dataset.unwrap_or_else(|| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/icl_livingroom1_60"
        )
        .to_string()
    });
    let (kind, path) = match spec.split_once(':') {
        Some((k, p)) if ["tum", "replica", "icl", "folder"].contains(&k) => {
            let kind = if k == "folder" { "images" } else { k };
            (
                Some(kind.parse::<DatasetKind>().map_err(anyhow::Error::msg)?),
                PathBuf::from(p),
            )
        }
        _ => (None, PathBuf::from(&spec)),
    };
    let ds = geogs::dataset::open_sequence(
        &path,
        &OpenOptions {
            kind,
            stride,
            limit,
            ..Default::default()
        },
    )?;
    Ok((path, ds))
}

fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let (_, ds) = open_spec(args.dataset, 1, args.limit)?;
    let pipeline = match &args.pipeline_config {
        Some(p) => Some(
            serde_json::from_str(&std::fs::read_to_string(p)?)
                .with_context(|| format!("--pipeline-config {}", p.display()))?,
        ),
        None => None,
    };
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let n = geogs::dataset::Dataset::len(&ds);
    let opts = geogs::demo::DemoOptions {
        dataset: std::sync::Arc::new(ds),
        out: args.out,
        preset: args.preset,
        pipeline,
    };
    let json = args.json;
    if !json {
        eprintln!(
            "geogs demo: serving gRPC and REST on loopback, streaming {n} frames as one session"
        );
    }
    let s = geogs::demo::run(ctx, &opts, |r| {
        if !json && r.keyframe {
            eprintln!(
                "  frame {:3}/{n}  keyframe  gaussians {}  {:.0} ms",
                r.sequence + 1,
                r.gaussians,
                r.processing_ms
            );
        }
    })?;
    if json {
        println!("{}", serde_json::to_string(&s)?);
        return Ok(());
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
    Ok(())
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let mut vggt = None;
    for m in &args.models {
        match m.split_once('=') {
            Some(("vggt", path)) => {
                let model = geogs::prior::vggt::VggtModel::load(path.as_ref(), args.ort_provider)
                    .with_context(|| format!("--model {m}"))?;
                vggt = Some(std::sync::Arc::new(model));
            }
            _ => anyhow::bail!("--model {m}: expected vggt=PATH.onnx"),
        }
    }
    if let Some(d) = args.retain_days {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--retain-days must be a positive number of days, got {d}"
        );
    }
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    let cfg = geogs::service::ServiceConfig {
        data_dir: args.data_dir,
        max_sessions: args.max_sessions,
        max_frame_bytes: args.max_frame_bytes,
        max_frame_pixels: args.max_frame_pixels,
        max_gaussians: args.max_gaussians,
        idle_timeout: std::time::Duration::from_secs(args.idle_timeout_s),
        unused_timeout: std::time::Duration::from_secs(args.unused_timeout_s),
        closed_retention: std::time::Duration::from_secs(args.closed_retention_s),
        retain: args
            .retain_days
            .map(|d| std::time::Duration::from_secs_f64(d * 86_400.0)),
        queue_capacity: args.queue,
        pipeline_override: match &args.pipeline_config {
            Some(p) => Some(serde_json::from_str(&std::fs::read_to_string(p)?)?),
            None => None,
        },
        vggt,
        api_key: args.api_key.filter(|k| !k.is_empty()),
        max_render_pixels: args.max_render_pixels,
        max_concurrent_renders: args.max_concurrent_renders,
    };
    if cfg.api_key.is_none() {
        eprintln!(
            "warning: no --api-key (or GEOGS_API_KEY): anyone who reaches this server can create \
             and list sessions; keep it on loopback or set a key"
        );
    }
    std::fs::create_dir_all(&cfg.data_dir)?;
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let manager = geogs::service::SessionManager::new(ctx, cfg);
        let found = manager.recover();
        if found > 0 {
            tracing::info!(sessions = found, "earlier sessions found in the data directory");
        }
        let http = args
            .http
            .unwrap_or(geogs::service::server::HttpListen::Off);
        let listeners = geogs::service::server::Listeners::bind(args.grpc, http).await?;
        // Lines on stdout that scripts and tests wait for.
        println!("geogs serve: gRPC on {}", listeners.grpc_addr);
        if let Some(a) = listeners.http_addr {
            println!("geogs serve: HTTP on {a}");
        }
        let drain_s = args.drain_timeout_s;
        let shutdown = async move {
            #[cfg(unix)]
            {
                let mut term =
                    tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                        .expect("SIGTERM handler");
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {},
                    _ = term.recv() => {},
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
            eprintln!(
                "geogs serve: draining (open streams end within {drain_s} s, then every session is finished)"
            );
        };
        let drain = std::time::Duration::from_secs_f64(args.drain_timeout_s.max(0.0));
        listeners.serve(manager, shutdown, drain).await?;
        anyhow::Ok(())
    })
}

fn stream(args: StreamArgs) -> anyhow::Result<()> {
    let (_, ds) = open_spec(args.dataset, args.stride, args.limit)?;
    let opts = geogs::service::client::StreamOptions {
        rate: args.rate,
        preset: args.preset,
        name: args.name.unwrap_or_default(),
        close: !args.no_close,
        api_key: args.api_key.filter(|k| !k.is_empty()),
        ..Default::default()
    };
    let rt = tokio::runtime::Runtime::new()?;
    let (json, show_token) = (args.json, args.show_token);
    let summary = rt.block_on(geogs::service::client::stream_dataset(
        &args.server,
        std::sync::Arc::new(ds),
        &opts,
        |r| {
            if json {
                return;
            }
            let p = r.pose.unwrap_or_default();
            println!(
                "frame {:4} t {:.3}  pos [{:+.4} {:+.4} {:+.4}]  {}{}  gaussians {}  queue {}  {:.0} ms",
                r.sequence,
                r.timestamp,
                p.tx,
                p.ty,
                p.tz,
                r.tracking,
                if r.keyframe { "  KEYFRAME" } else { "" },
                r.gaussians,
                r.queue_depth,
                r.processing_ms
            );
        },
    ))?;
    let fps = summary.results.len() as f64 / summary.streaming_s.max(1e-9);
    if json {
        let mut v = serde_json::json!({
            "session_id": summary.session_id,
            "frames": summary.results.len(),
            "keyframes": summary.results.iter().filter(|r| r.keyframe).count(),
            "streaming_s": summary.streaming_s,
            "wall_s": summary.wall_s,
            "fps": fps,
            "gaussians": summary.session.gaussians,
            "log_path": summary.session.log_path,
        });
        if show_token {
            v["session_token"] = summary.session_token.clone().into();
        }
        println!("{v}");
    } else {
        println!(
            "session {}: {} frames, {} keyframes, {:.2} frames/s; outputs on the server under {}",
            summary.session_id,
            summary.results.len(),
            summary.results.iter().filter(|r| r.keyframe).count(),
            fps,
            std::path::Path::new(&summary.session.log_path)
                .parent()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
    }
    Ok(())
}

#[derive(clap::Args)]
struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    grpc: std::net::SocketAddr,
    /// REST listen address (sessions, trajectories, renders, map.ply, log.mcap; see README):
    /// its own port, or `same` to share the gRPC port. Without it, no REST.
    #[arg(long)]
    http: Option<geogs::service::server::HttpListen>,
    /// Server API key: creating and listing sessions need it (`Authorization: Bearer KEY` over
    /// HTTP and as gRPC metadata), and it opens every session as its token does. Without one
    /// the server is open to whoever reaches it: keep it on loopback (the default addresses).
    #[arg(long, env = "GEOGS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Largest REST render, pixels (larger: 413).
    #[arg(long, default_value_t = 2048 * 2048)]
    max_render_pixels: u64,
    /// REST renders in flight at once, server-wide (more: 429).
    #[arg(long, default_value_t = 4)]
    max_concurrent_renders: usize,
    /// Directory for the sessions' outputs (one folder per session).
    #[arg(long, default_value = "sessions")]
    data_dir: PathBuf,
    #[arg(long, default_value_t = 16)]
    max_sessions: usize,
    /// Largest frame message, bytes.
    #[arg(long, default_value_t = 32 << 20)]
    max_frame_bytes: usize,
    /// Largest image, pixels.
    #[arg(long, default_value_t = 4096 * 4096)]
    max_frame_pixels: u64,
    #[arg(long, default_value_t = 4_000_000)]
    max_gaussians: u64,
    /// Seconds without frames before a session is closed.
    #[arg(long, default_value_t = 600)]
    idle_timeout_s: u64,
    /// Seconds before a session that never received a frame is closed (frees its slot).
    #[arg(long, default_value_t = 60)]
    unused_timeout_s: u64,
    /// Seconds a finished session stays in memory (listed, GetSession) after it closed or
    /// failed; its folder stays on disk.
    #[arg(long, default_value_t = 3600)]
    closed_retention_s: u64,
    /// Delete session folders (log, trajectory, map) untouched for this many days, checked at
    /// start and hourly; open sessions are never touched. Default: keep them forever.
    #[arg(long)]
    retain_days: Option<f64>,
    /// Frames a session may have queued for its worker.
    #[arg(long, default_value_t = 8)]
    queue: usize,
    /// JSON pipeline configuration replacing the preset's (`slam::pipeline::PipelineConfig`).
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// A model loaded once and shared by every session, as NAME=PATH; `vggt=MODEL.onnx`
    /// enables monocular sessions (PRIOR_VGGT). Repeatable.
    #[arg(long = "model", value_name = "NAME=PATH")]
    models: Vec<String>,
    /// ONNX Runtime execution provider for the models (a provider the library lacks is an
    /// error, never a silent fallback).
    #[arg(long, value_enum, default_value_t = geogs::prior::runtime::ExecutionProvider::Cpu)]
    ort_provider: geogs::prior::runtime::ExecutionProvider,
    /// After SIGTERM/Ctrl-C: seconds open streams may go on before they end with UNAVAILABLE
    /// (health is NOT_SERVING and new sessions are refused at once); then every session is
    /// finished and the process exits.
    #[arg(long, default_value_t = geogs::service::DEFAULT_DRAIN_TIMEOUT.as_secs_f64())]
    drain_timeout_s: f64,
}

#[derive(clap::Args)]
struct StreamArgs {
    /// Dataset path as for `geogs run` (default: the embedded sample).
    dataset: Option<String>,
    /// Server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Frames per second (default: as fast as the server acknowledges).
    #[arg(long)]
    rate: Option<f64>,
    #[arg(long, value_enum, default_value_t = geogs::slam::run::Preset::Fast)]
    preset: geogs::slam::run::Preset,
    #[arg(long, default_value_t = 1)]
    stride: usize,
    #[arg(long)]
    limit: Option<usize>,
    #[arg(long)]
    name: Option<String>,
    /// Leave the session open at the end.
    #[arg(long)]
    no_close: bool,
    /// One JSON summary line instead of per-frame lines.
    #[arg(long)]
    json: bool,
    /// The server's API key, if it has one.
    #[arg(long, env = "GEOGS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Put the session's token (a secret: it opens the session's data) into the `--json`
    /// summary, e.g. to fetch its renders over REST afterwards.
    #[arg(long, requires = "json")]
    show_token: bool,
}

fn main() -> ExitCode {
    // Mesa's implicit Vulkan device-select layer probes Wayland when the instance is created
    // and, on a headless server (no XDG_RUNTIME_DIR), prints two "error: XDG_RUNTIME_DIR is
    // invalid" lines that are not errors. wgpu picks the adapter itself, so the layer adds
    // nothing there; switch it off unless the user chose. Set before any thread exists.
    if std::env::var_os("XDG_RUNTIME_DIR").is_none()
        && std::env::var_os("NODEVICE_SELECT").is_none()
    {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    // Logs go to stderr (stdout stays for results and `--json`); RUST_LOG refines the filter.
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,geogs=info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
