//! `geogs eval`, `geogs dataset` and `geogs convert`: trajectories, images and datasets, on the
//! CPU.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};

use geogs::dataset::{info as dataset_info, open, DatasetKind, OpenOptions};
use geogs::eval::ate::{ate, rpe, AlignMode, AteOptions, DeltaUnit, PoseRelation, RpeOptions};
use geogs::eval::image_metrics::{evaluate_folders, evaluate_pair, ImageReport};
use geogs::trajectory::{Trajectory, TrajectoryFormat};

#[derive(Args)]
pub struct TrajectoryPair {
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
pub enum EvalCommand {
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
        /// Alignment of the estimate onto the reference before the errors (default none, as
        /// evo_rpe).
        #[arg(long, value_enum, default_value_t = AlignMode::None)]
        align: AlignMode,
        /// Distance between the two poses of a pair, in --delta-unit.
        #[arg(long, default_value_t = 1.0)]
        delta: f64,
        /// Unit of --delta: frames or metres travelled.
        #[arg(long, value_enum, default_value_t = DeltaUnit::Frames)]
        delta_unit: DeltaUnit,
        /// Which part of the relative pose the error is over: translation (m) or angle (deg).
        #[arg(long, value_enum, default_value_t = PoseRelation::TransPart)]
        relation: PoseRelation,
        /// Pick pose pairs along the reference's path (default: the estimate's, as evo).
        #[arg(long)]
        pairs_from_reference: bool,
    },
    /// PSNR and SSIM of rendered images against references (folders matched by file name,
    /// or two single images).
    Images {
        /// Reference image, or a folder of them.
        #[arg(long = "ref")]
        reference: PathBuf,
        /// Estimated (rendered) image, or a folder matched to the reference by file name.
        #[arg(long)]
        est: PathBuf,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Kind, frame count, resolution, and whether depth, intrinsics and poses are present.
    Info {
        /// Dataset folder (TUM RGB-D, Replica, ICL-NUIM/Open3D or an image folder).
        path: PathBuf,
        /// Force the layout instead of detecting it.
        #[arg(long)]
        kind: Option<DatasetKind>,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Args)]
pub struct ConvertArgs {
    /// Trajectory to read.
    input: PathBuf,
    /// Trajectory to write.
    output: PathBuf,
    /// Input format (default: from the extension; .txt is TUM).
    #[arg(long)]
    from: Option<TrajectoryFormat>,
    /// Output format (default: from the extension).
    #[arg(long)]
    to: Option<TrajectoryFormat>,
}

pub fn eval(cmd: EvalCommand) -> Result<()> {
    match cmd {
        EvalCommand::Ate { pair, align } => {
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
        EvalCommand::Rpe {
            pair,
            align,
            delta,
            delta_unit,
            relation,
            pairs_from_reference,
        } => {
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
        EvalCommand::Images {
            reference,
            est,
            json,
        } => {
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
    }
    Ok(())
}

pub fn dataset(cmd: DatasetCommand) -> Result<()> {
    let DatasetCommand::Info { path, kind, json } = cmd;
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
    Ok(())
}

pub fn convert(args: ConvertArgs) -> Result<()> {
    let ConvertArgs {
        input,
        output,
        from,
        to,
    } = args;
    let from = from.unwrap_or_else(|| TrajectoryFormat::from_path(&input));
    let to = to.unwrap_or_else(|| TrajectoryFormat::from_path(&output));
    let t = Trajectory::read(&input, from)?;
    t.write(&output, to)
        .with_context(|| format!("cannot write {}", output.display()))?;
    eprintln!("wrote {} poses to {}", t.len(), output.display());
    Ok(())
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
