//! `geogs run`: drives the same [`Pipeline`] the server will, from a dataset reader, and
//! writes the trajectory, keyframes, map, keyframe renders and metrics.

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};

use ::image::RgbImage;

use crate::config::ExposureModel;
use crate::dataset::Dataset;
use crate::eval::ate::{ate, AlignMode, AteOptions};
use crate::eval::image_metrics::{psnr, ssim, ImageF64};
use crate::eval::lpips::Lpips;
use crate::geometry::PinholeIntrinsics;
use crate::gpu::GpuContext;
use crate::prior::reference::{DatasetReference, ReferenceParams, ReferencePrior};
use crate::prior::GeometryPrior;
use crate::trajectory::{Trajectory, TrajectoryFormat};

use crate::outputs::write_outputs;
use crate::slam::pipeline::{prepare_frame, FrameInput, Pipeline, PipelineConfig, StageTimes};

pub use crate::config::{Preset, FAST_MAX_WIDTH};

/// What a run's configuration is derived from: the camera (RGB-D) or, monocular, only the
/// size of the frames.
#[derive(Clone, Copy, Debug)]
pub enum ConfigInput {
    Camera(PinholeIntrinsics),
    FrameSize(u32, u32),
}

/// The configuration a run gets: the preset's for `input`, with `patch` (`--pipeline-config`)
/// laid over it, and the working camera (monocular: only its size is meaningful). `geogs
/// run` and `geogs config show` both come from here.
pub fn effective_config(
    preset: Preset,
    input: ConfigInput,
    patch: Option<&crate::slam::pipeline::ConfigPatch>,
) -> Result<(PipelineConfig, PinholeIntrinsics)> {
    let (cfg, k) = match input {
        ConfigInput::Camera(k) => preset.configure(&k),
        ConfigInput::FrameSize(w, h) => preset.configure_size(w, h),
    };
    let cfg = match patch {
        Some(patch) => patch
            .apply(&cfg)
            .context("the pipeline configuration does not apply to the preset's")?,
        None => cfg,
    };
    Ok((cfg, k))
}

/// Which geometric prior a run uses (`--prior`).
#[derive(Clone, Debug, PartialEq)]
pub enum PriorSpec {
    /// Depth and intrinsics from the dataset (RGB-D).
    Depth,
    /// Evaluation only: the dataset's reference depth and poses, degraded (`prior::reference`).
    Reference(ReferenceParams),
    /// A VGGT ONNX export (`prior::vggt`).
    Vggt(std::path::PathBuf),
}

impl std::str::FromStr for PriorSpec {
    type Err = String;

    /// `depth`, `reference`, `reference:scale=S,trans=M,rot_deg=D,depth=F,seed=N`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (name, args) = s.split_once(':').unwrap_or((s, ""));
        match name {
            "depth" if args.is_empty() => Ok(Self::Depth),
            "reference" => Ok(Self::Reference(args.parse()?)),
            "vggt" if !args.is_empty() => Ok(Self::Vggt(args.into())),
            _ => Err(format!(
                "unknown prior '{s}': expected depth, vggt:MODEL.onnx or \
                 reference[:scale=S,trans=M,rot_deg=D,depth=F,seed=N]"
            )),
        }
    }
}

impl PriorSpec {
    /// Name and parameters, as `metrics.json` records them.
    pub fn describe(&self) -> serde_json::Value {
        match self {
            Self::Depth => serde_json::json!({ "name": "depth-sensor" }),
            Self::Reference(p) => serde_json::json!({
                "name": "reference",
                "evaluation_only": true,
                "params": p,
            }),
            Self::Vggt(m) => serde_json::json!({ "name": "vggt", "model": m }),
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RunReport {
    /// The geometric prior: its name and parameters.
    pub prior: serde_json::Value,
    pub frames: usize,
    pub keyframes: usize,
    pub gaussians: usize,
    /// ATE RMSE against the dataset's reference, aligned as `ate_align` says: on depth, SE(3)
    /// over every frame (depth makes the map metric); monocular, Sim(3) over the keyframes (as
    /// the paper and evo's `-as` evaluate), after refinement.
    pub ate_rmse: Option<f64>,
    pub ate_align: &'static str,
    /// The trajectory the ATE is against (and the reference prior's poses come from):
    /// `dataset`, or the `--reference` file given instead.
    pub reference: String,
    /// Monocular: the same over every frame.
    pub ate_rmse_all_frames: Option<f64>,
    /// Monocular: the keyframes' poses from the chained, scale-aligned prior alone (Sim(3)).
    pub ate_rmse_prior_only: Option<f64>,
    /// Monocular: the Sim(3) alignment's scale (map units → reference metres).
    pub scale: Option<f64>,
    /// Monocular: ρ of each window (Eq. 5).
    pub window_scales: Vec<f64>,
    /// Mean over keyframes of their render against their image (training views: flatters).
    pub psnr: f64,
    pub ssim: f64,
    /// The lowest keyframe PSNR (each keyframe's render with its learned exposure, the
    /// identity unless `optim.exposure` learns one).
    pub psnr_keyframe_min: f64,
    /// Fraction of the far field's directions that observations initialised (`None`: no far
    /// field; `far_field.png` beside `map.ply` holds it).
    pub far_field_coverage: Option<f64>,
    /// Held-out views: every 5th frame that is not a keyframe, rendered at its estimated pose
    /// against its image at the working resolution (as MonoGS / Splat-SLAM evaluate).
    pub psnr_heldout: Option<f64>,
    pub ssim_heldout: Option<f64>,
    pub heldout_views: usize,
    /// Keyframes rendered at the dataset's own resolution against the original images (only
    /// when the pipeline worked at a smaller one).
    pub psnr_full_res: Option<f64>,
    pub full_resolution: [u32; 2],
    /// The paper's image figures, as its reference code evaluates: every keyframe at the
    /// prior's resolution (training views: not to be mistaken for held-out figures).
    pub paper_protocol: Option<PaperProtocol>,
    pub wall_s: f64,
    pub preset: Preset,
    pub resolution: [u32; 2],
    /// The working camera (monocular: the one the prior's first window gave).
    pub camera: PinholeIntrinsics,
    pub stages_ms_per_keyframe: StageTimes,
    /// Loop closure: loops in the pose graph at the end, candidates that failed
    /// verification or that the graph rejected, and the loops as (query, matched) frames
    /// (the dataset's frame numbers, as `renders/`).
    pub loops: usize,
    pub loops_rejected: usize,
    pub loop_edges: Vec<[usize; 2]>,
    /// The place descriptor loop closure used (`None` when it was off).
    pub place_descriptor: Option<&'static str>,
    /// Corrections applied, and the longest time one held up the frames (ms).
    pub loop_corrections: usize,
    pub max_loop_correction_ms: f64,
    /// Everything the run was configured with.
    pub config: PipelineConfig,
}

/// The report as `geogs run` prints it: one figure a line, each saying what it measures.
impl std::fmt::Display for RunReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "  keyframes      {}", self.keyframes)?;
        writeln!(f, "  gaussians      {}", self.gaussians)?;
        writeln!(f, "  prior          {}", self.prior)?;
        match self.ate_rmse {
            Some(v) => writeln!(f, "  ATE RMSE       {v:.4} m ({})", self.ate_align)?,
            None => writeln!(f, "  ATE RMSE       - (no reference poses)")?,
        }
        if let Some(v) = self.ate_rmse_prior_only {
            writeln!(
                f,
                "  ATE prior only {v:.4} m (Sim(3), keyframes, before refinement)"
            )?;
        }
        if let Some(v) = self.ate_rmse_all_frames {
            writeln!(f, "  ATE all frames {v:.4} m (Sim(3))")?;
        }
        writeln!(
            f,
            "  keyframe PSNR  {:.2} dB  SSIM {:.4} (training views; lowest {:.2} dB)",
            self.psnr, self.ssim, self.psnr_keyframe_min
        )?;
        if let Some(c) = self.far_field_coverage {
            writeln!(f, "  far field      {:.1} % of directions seen", 100.0 * c)?;
        }
        if let (Some(p), Some(s)) = (self.psnr_heldout, self.ssim_heldout) {
            writeln!(
                f,
                "  held-out PSNR  {p:.2} dB  SSIM {s:.4} ({} views)",
                self.heldout_views
            )?;
        }
        if let Some(p) = self.psnr_full_res {
            writeln!(
                f,
                "  full-res PSNR  {p:.2} dB (keyframes at {}x{})",
                self.full_resolution[0], self.full_resolution[1]
            )?;
        }
        if let Some(p) = &self.paper_protocol {
            let lpips = match p.lpips {
                Some(v) => format!("LPIPS {v:.4}"),
                None => "LPIPS not computed (no --lpips model)".into(),
            };
            writeln!(
                f,
                "  paper protocol PSNR {:.2} dB  SSIM {:.4}  {lpips} (all {} keyframes at {}x{}: \
                 training views)",
                p.psnr, p.ssim, p.views, p.resolution[0], p.resolution[1]
            )?;
        }
        writeln!(f, "  wall           {:.1} s", self.wall_s)?;
        let s = &self.stages_ms_per_keyframe;
        writeln!(
            f,
            "  ms/keyframe    tracking {:.0}  keyframe selection {:.0}  map expansion {:.0}  joint optimization {:.0}",
            s.tracking_ms, s.keyframe_selection_ms, s.map_expansion_ms, s.joint_optimization_ms
        )?;
        writeln!(f, "  final adjust.  {:.1} s", s.final_adjustment_ms / 1e3)?;
        let Some(place) = self.place_descriptor else {
            return writeln!(f, "  loops          off");
        };
        writeln!(
            f,
            "  loops          {} (rejected {}; {place}){}",
            self.loops,
            self.loops_rejected,
            if self.loop_corrections > 0 {
                format!(
                    "; {} corrections, longest {:.0} ms; ms/keyframe detection {:.0}  pose \
                     graph {:.0}  global adjustment {:.0}",
                    self.loop_corrections,
                    self.max_loop_correction_ms,
                    s.loop_detection_ms,
                    s.pose_graph_ms,
                    s.global_adjustment_ms
                )
            } else {
                String::new()
            }
        )
    }
}

/// Runs the pipeline over `ds` on `prior` and writes the results into `out`. Monocular runs
/// never read the dataset's depth or intrinsics except through the prior.
pub fn run_dataset(
    ctx: Arc<GpuContext>,
    ds: Arc<dyn Dataset + Send + Sync>,
    opts: &RunOptions,
    out: &Path,
    progress: &dyn Progress,
) -> Result<RunReport> {
    let (preset, prior, provider) = (opts.preset, &opts.prior, opts.provider);
    anyhow::ensure!(!ds.is_empty(), "the dataset has no frames");
    let reference: Vec<_> = (0..ds.len())
        .filter_map(|i| ds.reference_pose_cw(i).map(|p| (i, p)))
        .collect();
    let (input, mono): (_, Option<Box<dyn GeometryPrior>>) = match prior {
        PriorSpec::Depth => {
            anyhow::ensure!(
                ds.has_depth(),
                "{} has no depth: choose a monocular prior, --prior vggt:MODEL.onnx, or (for \
                 evaluation on a dataset with reference depth and poses) --prior reference",
                ds.root().display()
            );
            let k0 = ds.intrinsics().context(
                "the depth-sensor pipeline needs intrinsics (a camera file, or a TUM sequence name)",
            )?;
            (ConfigInput::Camera(k0), None)
        }
        PriorSpec::Reference(p) => {
            let source = DatasetReference::new(ds.clone()).map_err(anyhow::Error::msg)?;
            let (w0, h0) = ds.frame(0)?.rgb.dimensions();
            let prior = ReferencePrior::new(Box::new(source), p.clone());
            (
                ConfigInput::FrameSize(w0, h0),
                Some(Box::new(prior) as Box<dyn GeometryPrior>),
            )
        }
        PriorSpec::Vggt(model) => {
            let prior = crate::prior::vggt::VggtPrior::load(model, provider)
                .with_context(|| format!("--prior vggt:{}", model.display()))?;
            let (w0, h0) = ds.frame(0)?.rgb.dimensions();
            (
                ConfigInput::FrameSize(w0, h0),
                Some(Box::new(prior) as Box<dyn GeometryPrior>),
            )
        }
    };
    let (mut cfg, k) = effective_config(preset, input, opts.config.as_ref())?;
    if opts.no_loop_closure {
        cfg.loop_closure.enabled = false;
    }
    if opts.no_far_field {
        cfg.far_field.enabled = false;
    }
    if opts.no_coverage_keyframes {
        cfg.coverage_keyframes = None;
        cfg.backfill_keyframes = None;
    }
    if opts.inject_drift.is_some() {
        cfg.inject_drift = opts.inject_drift;
    }
    let monocular = mono.is_some();
    let frame_numbers = (0..ds.len()).map(|i| ds.source_index(i)).collect();
    let frames = (0..ds.len()).map(move |i| {
        let f = ds.frame(i)?;
        Ok(FrameInput {
            timestamp: f.timestamp,
            rgb: f.rgb,
            depth: if monocular { None } else { f.depth },
            full_rgb: None,
        })
    });
    let place = match &opts.megaloc {
        Some(path) => {
            let model = crate::prior::megaloc::MegaLocModel::load(path, provider)
                .with_context(|| format!("--model megaloc={}", path.display()))?;
            let d = crate::prior::megaloc::MegaLoc::new(Arc::new(model));
            Some(Box::new(d) as Box<dyn crate::slam::place::PlaceDescriptor>)
        }
        None => None,
    };
    // Loaded before the run, so that a wrong model fails in a second, not after the run.
    let lpips = match &opts.lpips {
        Some(path) => Some(
            Lpips::load(path, provider).with_context(|| format!("--lpips {}", path.display()))?,
        ),
        None => None,
    };
    let setup = RunSetup {
        cfg,
        camera: k,
        prior: mono,
        prior_description: prior.describe(),
        preset,
        place,
        frame_numbers: Some(frame_numbers),
        reference_name: opts
            .reference
            .as_ref()
            .map_or("dataset".into(), |p| p.display().to_string()),
        lpips,
    };
    run_frames(ctx, setup, frames, &reference, out, progress)
}

/// What `geogs run` was asked for.
#[derive(Clone, Debug)]
pub struct RunOptions {
    pub preset: Preset,
    pub prior: PriorSpec,
    pub provider: crate::prior::runtime::ExecutionProvider,
    /// Laid over the preset's pipeline configuration (`--pipeline-config`; the working size
    /// still follows the preset).
    pub config: Option<crate::slam::pipeline::ConfigPatch>,
    /// Evaluation: drift added to the keyframes (`--inject-drift`), over the configuration.
    pub inject_drift: Option<crate::slam::pipeline::DriftInjection>,
    /// The ablation without loop closure (`--no-loop-closure`), over the configuration.
    pub no_loop_closure: bool,
    /// The ablation without the far field (`--no-far-field`), over the configuration.
    pub no_far_field: bool,
    /// Keyframes by optical flow alone (`--no-coverage-keyframes`: neither coverage nor
    /// backfill keyframes), over the configuration.
    pub no_coverage_keyframes: bool,
    /// A MegaLoc export for place recognition (`--model megaloc=PATH`); `None` = the
    /// model-free descriptor.
    pub megaloc: Option<std::path::PathBuf>,
    /// The trajectory file that replaced the dataset's reference poses (`--reference`), named
    /// in the report; the caller has applied it to the dataset.
    pub reference: Option<std::path::PathBuf>,
    /// An LPIPS export (`--lpips`, clients/export_lpips_onnx.py) for the paper's protocol.
    pub lpips: Option<std::path::PathBuf>,
}

impl RunOptions {
    pub fn new(preset: Preset) -> Self {
        Self {
            preset,
            prior: PriorSpec::Depth,
            provider: Default::default(),
            config: None,
            inject_drift: None,
            no_loop_closure: false,
            no_far_field: false,
            no_coverage_keyframes: false,
            megaloc: None,
            reference: None,
            lpips: None,
        }
    }
}

/// How a run is set up: configuration, working camera (monocular: only its size is used),
/// the monocular prior if any.
pub struct RunSetup {
    pub cfg: PipelineConfig,
    pub camera: PinholeIntrinsics,
    pub prior: Option<Box<dyn GeometryPrior>>,
    pub prior_description: serde_json::Value,
    pub preset: Preset,
    /// Place recognition for loop closure; `None` = the model-free descriptor.
    pub place: Option<Box<dyn crate::slam::place::PlaceDescriptor>>,
    /// The dataset's own number of each processed frame (its index in the full sequence,
    /// [`Dataset::source_index`]): `renders/` and `loop_edges` name frames by it, so that
    /// they agree with the dataset under `--stride`. `None` = the processed frame's index.
    pub frame_numbers: Option<Vec<usize>>,
    /// What the ATE is measured against, for the report: `dataset` (its own trajectory) or
    /// the `--reference` file that replaced it.
    pub reference_name: String,
    /// LPIPS for the paper's protocol (`--lpips`); `None`: the report says it was not computed.
    pub lpips: Option<Lpips>,
}

impl RunSetup {
    /// On the depth-sensor prior.
    pub fn depth(cfg: PipelineConfig, camera: PinholeIntrinsics, preset: Preset) -> Self {
        Self {
            cfg,
            camera,
            prior: None,
            prior_description: PriorSpec::Depth.describe(),
            preset,
            place: None,
            frame_numbers: None,
            reference_name: "dataset".into(),
            lpips: None,
        }
    }
}

/// Sim(3) or SE(3) ATE RMSE and scale of `est` against `reference` (pairs by frame index).
fn ate_of(
    reference: &[(usize, crate::geometry::Se3)],
    est: &[(usize, crate::geometry::Se3)],
    align: AlignMode,
) -> Result<Option<(f64, f64)>> {
    let by_index: std::collections::HashMap<usize, _> = est.iter().copied().collect();
    let pairs: Vec<_> = reference
        .iter()
        .filter_map(|(i, r)| by_index.get(i).map(|e| (*i, *r, *e)))
        .collect();
    if pairs.len() < 3 {
        return Ok(None);
    }
    let times: Vec<f64> = pairs.iter().map(|p| p.0 as f64).collect();
    let r = Trajectory::from_poses_cw(
        times.clone(),
        &pairs.iter().map(|p| p.1).collect::<Vec<_>>(),
    );
    let e = Trajectory::from_poses_cw(times, &pairs.iter().map(|p| p.2).collect::<Vec<_>>());
    let res = ate(
        &r,
        &e,
        &AteOptions {
            align,
            max_dt: 0.01,
            offset: 0.0,
        },
    )?;
    Ok(Some((res.stats.rmse, res.scale)))
}

/// The width the paper evaluates at: its prior's input (VGGT takes 518 px wide images).
pub const PAPER_EVAL_WIDTH: u32 = 518;

/// The image figures as the paper reports them (its reference code's `eval/eval.py`): PSNR,
/// SSIM and LPIPS (AlexNet, `normalize=True`) over every keyframe, rendered at the prior's
/// resolution against the keyframe's image resized to it. These are training views — the
/// map was fitted to exactly these images — so they flatter; the held-out figures are the
/// ones that say how the map looks from elsewhere.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PaperProtocol {
    /// Width × height: 518 wide, the height as VGGT's preprocessing makes it (a multiple of
    /// 14 nearest the aspect).
    pub resolution: [u32; 2],
    /// Keyframes evaluated (all of them).
    pub views: usize,
    pub psnr: f64,
    pub ssim: f64,
    /// Mean LPIPS; `None`: not computed (no `--lpips` model), never 0.
    pub lpips: Option<f64>,
    /// The LPIPS export and what its backbone is.
    pub lpips_model: Option<String>,
    /// Per-keyframe exposure applied to the renders (`optim.exposure`; the reference code
    /// applies its per-keyframe affine colour correction here).
    pub exposure: &'static str,
}

/// VGGT's size for an image of `width × height` resized to [`PAPER_EVAL_WIDTH`]: the height in
/// proportion, rounded to a multiple of 14 (its patch size).
pub fn paper_resolution(width: u32, height: u32) -> [u32; 2] {
    let h = height as f64 * PAPER_EVAL_WIDTH as f64 / width as f64;
    [PAPER_EVAL_WIDTH, ((h / 14.0).round() as u32).max(1) * 14]
}

/// [`PaperProtocol`] over `sources` (keyframe index, its image at the dataset's resolution);
/// `None` without keyframes.
fn paper_protocol(
    pipeline: &Pipeline,
    sources: Vec<(usize, RgbImage)>,
    lpips: Option<&Lpips>,
) -> Result<Option<PaperProtocol>> {
    let Some((_, first)) = sources.first() else {
        return Ok(None);
    };
    let [w, h] = paper_resolution(first.width(), first.height());
    let poses: std::collections::HashMap<usize, _> = pipeline
        .keyframe_poses()
        .iter()
        .map(|(i, _, t)| (*i, *t))
        .collect();
    let mut pairs = Vec::with_capacity(sources.len());
    for (frame, image) in sources {
        let t_cw = *poses
            .get(&frame)
            .with_context(|| format!("keyframe {frame} has no pose"))?;
        // Bicubic, as VGGT's preprocessing (PIL's bicubic is Catmull–Rom).
        let target = ::image::imageops::resize(&image, w, h, ::image::imageops::CatmullRom);
        let exposure = pipeline.exposure_of_frame(frame);
        pairs.push((target, pipeline.render_at_exposed(t_cw, w, h, &exposure)?));
    }
    let (psnr, ssim) = mean_quality(&pairs).expect("pairs");
    let lpips_mean = match lpips {
        Some(model) => {
            let mut sum = 0.0;
            for (target, render) in &pairs {
                sum += model.distance(target, render).context("LPIPS")?;
            }
            Some(sum / pairs.len() as f64)
        }
        None => None,
    };
    Ok(Some(PaperProtocol {
        resolution: [w, h],
        views: pairs.len(),
        psnr,
        ssim,
        lpips: lpips_mean,
        lpips_model: lpips.map(|m| {
            format!(
                "{} ({})",
                m.path().display(),
                m.backbone().unwrap_or("backbone not recorded")
            )
        }),
        exposure: match pipeline.config().optim.exposure {
            ExposureModel::None => "none (no exposure is learned)",
            ExposureModel::Gain => "each keyframe's learned gain e^a·C + b",
            ExposureModel::Affine => "each keyframe's learned 3x4 affine M·C + t",
        },
    }))
}

/// Mean PSNR and SSIM of image pairs (None for no pairs).
fn mean_quality(pairs: &[(RgbImage, RgbImage)]) -> Option<(f64, f64)> {
    quality(pairs).map(|q| (q.0, q.1))
}

/// Mean PSNR, mean SSIM and the lowest PSNR of image pairs.
fn quality(pairs: &[(RgbImage, RgbImage)]) -> Option<(f64, f64, f64)> {
    if pairs.is_empty() {
        return None;
    }
    let (mut p, mut s, mut worst) = (0.0, 0.0, f64::INFINITY);
    for (a, b) in pairs {
        let (a, b) = (ImageF64::from_rgb8(a), ImageF64::from_rgb8(b));
        let q = psnr(&a, &b);
        p += q;
        worst = worst.min(q);
        s += ssim(&a, &b).unwrap_or(f64::NAN);
    }
    let n = pairs.len() as f64;
    Some((p / n, s / n, worst))
}

/// What a long run reports as it goes: the CLI draws it on a terminal, the library itself
/// prints nothing (logs go through `tracing`). Every method defaults to doing nothing.
pub trait Progress {
    /// The run starts over `total` frames (when the source knows how many).
    fn started(&self, _total: Option<usize>) {}
    /// Frame `index` (0-based) of `total` (when the source knows it) has been processed.
    fn frame(&self, _index: usize, _total: Option<usize>, _keyframes: usize, _gaussians: usize) {}
    /// The final adjustment has done `done` of `total` steps.
    fn final_step(&self, _done: usize, _total: usize) {}
    /// The optimisation is over; renders, metrics and files are being written.
    fn evaluating(&self) {}
}

/// Reports nothing.
pub struct NoProgress;

impl Progress for NoProgress {}

/// Every how many frames a held-out view is taken (MonoGS evaluates every 5th frame).
pub const HELDOUT_INTERVAL: usize = 5;

/// Runs a pipeline as `setup` says (frames are brought to its camera's size by
/// [`prepare_frame`]) over `frames`, then finishes it and writes every output into `out`;
/// `reference` (frame index, `T_cw`) gives the ATE when it has at least 3 poses.
pub fn run_frames(
    ctx: Arc<GpuContext>,
    setup: RunSetup,
    frames: impl Iterator<Item = Result<FrameInput>>,
    reference: &[(usize, crate::geometry::Se3)],
    out: &Path,
    progress: &dyn Progress,
) -> Result<RunReport> {
    let RunSetup {
        cfg,
        camera: k,
        prior,
        prior_description,
        preset,
        place,
        frame_numbers,
        reference_name,
        lpips,
    } = setup;
    let number = |i: usize| frame_numbers.as_ref().map_or(i, |n| n[i]);
    let (w, h) = (k.width, k.height);
    let start = Instant::now();
    let config = cfg.clone();
    let monocular = prior.is_some();
    let mut pipeline = match prior {
        Some(p) => Pipeline::monocular(ctx, w, h, cfg, p),
        None => Pipeline::new(ctx, k, cfg),
    };
    if let Some(d) = place {
        pipeline.set_place_descriptor(d);
    }
    // Originals of keyframes (for the full-resolution figure) and working-size images of the
    // held-out candidates; keyframe flags are known when `process` returns, even when pending,
    // except for frames a later keyframe backfills (`backfill_candidates`), kept until then.
    let mut originals = std::collections::HashMap::new();
    let mut heldout = std::collections::HashMap::new();
    let mut working = std::collections::HashMap::new();
    let mut candidates = std::collections::HashMap::new();

    let mut full = [w, h];
    let total = match frames.size_hint() {
        (lo, Some(hi)) if lo == hi => Some(hi),
        _ => None,
    };
    progress.started(total);
    for (i, f) in frames.enumerate() {
        let f = f?;
        full = [f.rgb.width(), f.rgb.height()];
        let original = (full != [w, h]).then(|| f.rgb.clone());
        let input = prepare_frame(f.timestamp, f.rgb, f.depth, w, h);
        let rgb = input.rgb.clone();
        let r = pipeline
            .process(input)
            .with_context(|| format!("frame {i}"))?;
        if r.keyframe {
            // A run takes minutes to hours on a CPU: say where it is (stderr, `RUST_LOG`).
            tracing::info!(
                frame = i,
                keyframes = working.len() + 1,
                gaussians = pipeline.map().len(),
                elapsed_s = start.elapsed().as_secs(),
                "keyframe"
            );
            working.insert(i, rgb);
            if let Some(o) = original {
                originals.insert(i, o);
            }
        } else {
            // A candidate keeps its own copy: it may become a keyframe, and then it is no
            // held-out view.
            let held = i % HELDOUT_INTERVAL == 0;
            if pipeline.is_backfill_candidate(i) {
                if held {
                    heldout.insert(i, rgb.clone());
                }
                candidates.insert(i, (rgb, original));
            } else if held {
                heldout.insert(i, rgb);
            }
        }
        adopt_backfilled(
            &pipeline,
            &mut candidates,
            &mut working,
            &mut originals,
            &mut heldout,
        );
        progress.frame(i, total, working.len(), pipeline.map().len());
    }
    anyhow::ensure!(pipeline.received() > 0, "no frames to run on");
    tracing::info!(
        frames = pipeline.received(),
        steps = config.final_iterations,
        elapsed_s = start.elapsed().as_secs(),
        "final adjustment"
    );
    pipeline
        .finish_with(&mut |done, steps| progress.final_step(done, steps))
        .context("final adjustment")?;
    adopt_backfilled(
        &pipeline,
        &mut candidates,
        &mut working,
        &mut originals,
        &mut heldout,
    );
    progress.evaluating();
    let wall_s = start.elapsed().as_secs_f64();
    tracing::info!(wall_s = wall_s.round(), "finished; evaluating");

    write_outputs(&pipeline, out)?;
    std::fs::create_dir_all(out.join("renders"))
        .with_context(|| format!("cannot create {}", out.display()))?;
    let frames = pipeline.frames();
    let kfs = pipeline.keyframe_poses();

    let mut train = Vec::new();
    // Each keyframe's image at the dataset's resolution, for the paper's protocol.
    let mut paper_sources = Vec::new();
    for (frame, render) in pipeline.render_keyframes()? {
        render.save(out.join(format!("renders/{:05}.png", number(frame))))?;
        let image = working
            .remove(&frame)
            .with_context(|| format!("keyframe {frame} was not flagged when it was processed"))?;
        paper_sources.push((frame, originals.get(&frame).unwrap_or(&image).clone()));
        train.push((image, render));
    }
    let (psnr_kf, ssim_kf, psnr_kf_min) = quality(&train).unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    let mut held = Vec::new();
    for f in frames.iter().filter(|f| !f.keyframe) {
        if let Some(image) = heldout.remove(&f.index) {
            // Beside the keyframes' renders, named the same way (the frames never overlap).
            let exposure = pipeline.exposure_of_frame(f.index);
            let render = pipeline.render_at_exposed(f.t_cw, w, h, &exposure)?;
            render.save(out.join(format!("renders/{:05}.png", number(f.index))))?;
            held.push((image, render));
        }
    }
    let heldout_q = mean_quality(&held);
    let mut full_pairs = Vec::new();
    for (frame, _, t_cw) in &kfs {
        if let Some(o) = originals.remove(frame) {
            let exposure = pipeline.exposure_of_frame(*frame);
            let render = pipeline.render_at_exposed(*t_cw, full[0], full[1], &exposure)?;
            full_pairs.push((o, render));
        }
    }
    let full_q = mean_quality(&full_pairs);
    let paper = paper_protocol(&pipeline, paper_sources, lpips.as_ref())?;

    let all: Vec<_> = frames.iter().map(|f| (f.index, f.t_cw)).collect();
    let kf_poses: Vec<_> = kfs.iter().map(|(i, _, t)| (*i, *t)).collect();
    let (ate_rmse, ate_all, prior_only, scale, window_scales) = if monocular {
        let keyframes = ate_of(reference, &kf_poses, AlignMode::Sim3)?;
        let all = ate_of(reference, &all, AlignMode::Sim3)?;
        let (chain, scales) = pipeline
            .prior_only_poses()
            .map(|(p, s)| (p.to_vec(), s.to_vec()))
            .unwrap_or_default();
        // The chained prior alone, beside `keyframes.tum`: what refinement started from.
        Trajectory::from_poses_cw(kfs.iter().map(|k| k.1).collect(), &chain)
            .write(&out.join("keyframes_prior_only.tum"), TrajectoryFormat::Tum)?;
        let chained: Vec<_> = kfs.iter().map(|k| k.0).zip(chain).collect();
        let prior_only = ate_of(reference, &chained, AlignMode::Sim3)?;
        (
            keyframes.map(|a| a.0),
            all.map(|a| a.0),
            prior_only.map(|a| a.0),
            keyframes.map(|a| a.1),
            scales,
        )
    } else {
        let a = ate_of(reference, &all, AlignMode::Se3)?;
        (a.map(|a| a.0), None, None, None, Vec::new())
    };
    let report = RunReport {
        prior: prior_description,
        frames: frames.len(),
        keyframes: kfs.len(),
        gaussians: pipeline.map().len(),
        ate_rmse,
        ate_align: if monocular {
            "sim3, keyframes"
        } else {
            "se3, all frames"
        },
        reference: reference_name,
        ate_rmse_all_frames: ate_all,
        ate_rmse_prior_only: prior_only,
        scale,
        window_scales,
        psnr: psnr_kf,
        ssim: ssim_kf,
        psnr_keyframe_min: psnr_kf_min,
        far_field_coverage: pipeline.far_field().map(|f| f.coverage()),
        psnr_heldout: heldout_q.map(|q| q.0),
        ssim_heldout: heldout_q.map(|q| q.1),
        heldout_views: held.len(),
        psnr_full_res: full_q.map(|q| q.0),
        full_resolution: full,
        paper_protocol: paper,
        wall_s,
        preset,
        resolution: [w, h],
        camera: *pipeline.intrinsics(),
        stages_ms_per_keyframe: pipeline.stage_times(),
        loops: pipeline.loop_stats().map_or(0, |l| l.accepted),
        loops_rejected: pipeline.loop_stats().map_or(0, |l| l.rejected),
        loop_edges: pipeline.loop_stats().map_or(Vec::new(), |l| {
            let kfs = pipeline.keyframe_poses();
            let n = |k: usize| number(kfs[k].0);
            l.edges.iter().map(|&(q, m)| [n(q), n(m)]).collect()
        }),
        place_descriptor: pipeline.place_descriptor(),
        loop_corrections: pipeline.loop_stats().map_or(0, |l| l.corrections),
        max_loop_correction_ms: pipeline.loop_stats().map_or(0.0, |l| l.max_correction_ms),
        config,
    };
    std::fs::write(
        crate::outputs::OutputDir::new(out).metrics(),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    Ok(report)
}

type Images = std::collections::HashMap<usize, RgbImage>;

/// Moves the images of `candidates` (working size, original) that the pipeline has since made
/// keyframes by backfill into the keyframes' maps, and drops those it no longer may.
fn adopt_backfilled(
    pipeline: &Pipeline,
    candidates: &mut std::collections::HashMap<usize, (RgbImage, Option<RgbImage>)>,
    working: &mut Images,
    originals: &mut Images,
    heldout: &mut Images,
) {
    candidates.retain(|&i, (rgb, original)| {
        if pipeline.frames()[i].keyframe {
            heldout.remove(&i);
            working.insert(i, std::mem::take(rgb));
            if let Some(o) = original.take() {
                originals.insert(i, o);
            }
            return false;
        }
        pipeline.is_backfill_candidate(i)
    });
}
