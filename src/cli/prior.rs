//! `geogs prior check`: load an ONNX export of VGGT or MegaLoc the way a session does, run it
//! on the user's own frames and print what the pipeline would get, so that a fresh export is
//! known to work before a server depends on it. `--dump DIR` writes the inputs, raw outputs and
//! decoded values as files for a comparison with PyTorch (`scripts/check_exports.sh`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use serde_json::{json, Value};

use geogs::geometry::PinholeIntrinsics;
use geogs::prior::megaloc::MegaLocModel;
use geogs::prior::runtime::{ExecutionProvider, OnnxModel, TensorF32};
use geogs::prior::vggt::{self, VggtModel};

#[derive(Subcommand)]
pub enum PriorCommand {
    /// Load a VGGT or MegaLoc export, run it on frames and print what the pipeline gets: poses,
    /// intrinsics, depth and confidence (VGGT) or descriptors and their similarities (MegaLoc).
    Check(CheckArgs),
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Kind {
    /// Tell from the model's inputs and outputs.
    Auto,
    Vggt,
    Megaloc,
}

#[derive(Args)]
pub struct CheckArgs {
    /// The .onnx file (its external-data file beside it).
    model: PathBuf,
    /// Frames to run it on, all of one size (VGGT sees them as one window, frame 0 first).
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// Which model it is.
    #[arg(long, value_enum, default_value_t = Kind::Auto)]
    kind: Kind,
    /// ONNX Runtime execution provider.
    #[arg(long, value_enum, default_value_t = ExecutionProvider::Cpu)]
    ort_provider: ExecutionProvider,
    /// Write report.json and the tensors (raw little-endian f32, shapes in the report) here.
    #[arg(long)]
    dump: Option<PathBuf>,
}

pub fn prior(c: PriorCommand) -> Result<()> {
    match c {
        PriorCommand::Check(a) => check(a),
    }
}

fn check(a: CheckArgs) -> Result<()> {
    let frames = a
        .images
        .iter()
        .map(|p| {
            image::open(p)
                .with_context(|| format!("cannot read {}", p.display()))
                .map(|im| im.to_rgb8())
        })
        .collect::<Result<Vec<_>>>()?;
    let onnx = OnnxModel::load(&a.model, a.ort_provider)?;
    let kind = match a.kind {
        Kind::Auto if onnx.output(vggt::POSE_ENC).is_some() => Kind::Vggt,
        Kind::Auto => Kind::Megaloc,
        k => k,
    };
    let metadata: serde_json::Map<String, Value> = [
        "geogs_model",
        "geogs_input_size",
        "geogs_weights",
        "geogs_exporter",
    ]
    .iter()
    .filter_map(|k| Some((k.to_string(), Value::from(onnx.metadata(k)?))))
    .collect();
    println!("{}: {}", a.model.display(), onnx.signature());
    for (k, v) in &metadata {
        println!("  {k} = {}", v.as_str().unwrap_or_default());
    }
    let refs: Vec<&image::RgbImage> = frames.iter().collect();
    let mut report = json!({
        "model": a.model,
        "images": a.images,
        "metadata": metadata,
    });
    let tensors = match kind {
        Kind::Vggt => check_vggt(VggtModel::new(onnx)?, &refs, &mut report)?,
        _ => check_megaloc(MegaLocModel::new(onnx)?, &refs, &mut report)?,
    };
    if let Some(dir) = a.dump {
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let mut files = serde_json::Map::new();
        for (name, t) in tensors {
            let file = format!("{name}.f32");
            write_f32(&dir.join(&file), &t.data)?;
            files.insert(name.into(), json!({ "file": file, "shape": t.shape }));
        }
        report["tensors"] = Value::Object(files);
        let path = dir.join("report.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// A pose as its 4 × 4 matrix, row by row.
fn rows(t: &geogs::geometry::Se3) -> Value {
    let m = t.to_mat4();
    json!((0..4)
        .map(|r| (0..4).map(|c| m.col(c)[r]).collect::<Vec<_>>())
        .collect::<Vec<_>>())
}

/// "WxH" of an export size, or "any size".
fn size_text(size: Option<(u32, u32)>) -> String {
    size.map_or("any size".to_string(), |(w, h)| format!("{w}x{h}"))
}

fn k_json(k: &PinholeIntrinsics) -> Value {
    json!({ "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height })
}

/// Median, min and max of the finite positive values, or `None` when there are none.
fn spread(values: impl Iterator<Item = f32>) -> Option<(f32, f32, f32)> {
    let mut v: Vec<f32> = values.filter(|x| x.is_finite() && *x > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    Some((v[v.len() / 2], v[0], v[v.len() - 1]))
}

fn check_vggt(
    model: VggtModel,
    frames: &[&image::RgbImage],
    report: &mut Value,
) -> Result<Vec<(&'static str, TensorF32)>> {
    let export = size_text(model.export_size());
    let t0 = Instant::now();
    let run = model.run(frames)?;
    let seconds = t0.elapsed().as_secs_f64();
    let cameras = run.cameras()?;
    let priors = run.decode()?;
    let (fw, fh) = frames[0].dimensions();
    println!(
        "VGGT, exported for {export}: {} frames of {fw}x{fh} fed as {}x{}, {seconds:.2} s",
        priors.len(),
        run.prep.width,
        run.prep.height
    );
    println!("  frame  t (relative to frame 0)            angle°   fx      fy      cx      cy     depth median [min, max]  confidence median");
    let mut per_frame = Vec::new();
    for (i, (p, (extrinsic, k_model))) in priors.iter().zip(&cameras).enumerate() {
        let t = p.t_cw.translation;
        let k = p.intrinsics;
        let depth = spread(p.depth.data.iter().copied());
        let conf = spread(p.confidence.iter().copied());
        println!(
            "  {i:5}  ({:8.4}, {:8.4}, {:8.4})  {:7.3}  {:7.2} {:7.2} {:7.2} {:7.2}  {}  {}",
            t.x,
            t.y,
            t.z,
            p.t_cw.angle().to_degrees(),
            k.fx,
            k.fy,
            k.cx,
            k.cy,
            depth.map_or("no depth".into(), |(m, lo, hi)| format!(
                "{m:8.4} [{lo:.4}, {hi:.4}]"
            )),
            conf.map_or("-".into(), |(m, _, _)| format!("{m:.3}")),
        );
        per_frame.push(json!({
            "t_cw": rows(&p.t_cw),
            "extrinsic": rows(extrinsic),
            "intrinsics_model": k_json(k_model),
            "intrinsics_frame": k_json(&k),
            "depth_median": depth.map(|d| d.0),
        }));
    }
    report["kind"] = "vggt".into();
    report["seconds"] = seconds.into();
    report["model_size"] = json!([run.prep.width, run.prep.height]);
    report["frame_size"] = json!([fw, fh]);
    report["frames"] = Value::Array(per_frame);
    let frame_plane = |f: &dyn Fn(&geogs::prior::FramePrior) -> Vec<f32>| TensorF32 {
        shape: vec![priors.len(), fh as usize, fw as usize],
        data: priors.iter().flat_map(f).collect(),
    };
    let depth_frame = frame_plane(&|p| p.depth.data.clone());
    let conf_frame = frame_plane(&|p| p.confidence.clone());
    Ok(vec![
        (
            "input",
            TensorF32 {
                shape: vec![
                    priors.len(),
                    3,
                    run.prep.height as usize,
                    run.prep.width as usize,
                ],
                data: run.prep.images(frames),
            },
        ),
        ("pose_enc", run.pose_enc),
        ("depth", run.depth),
        ("depth_conf", run.depth_conf),
        ("depth_frame", depth_frame),
        ("depth_conf_frame", conf_frame),
    ])
}

fn check_megaloc(
    model: MegaLocModel,
    frames: &[&image::RgbImage],
    report: &mut Value,
) -> Result<Vec<(&'static str, TensorF32)>> {
    let (fw, fh) = frames[0].dimensions();
    if let Some(f) = frames.iter().find(|f| f.dimensions() != (fw, fh)) {
        bail!(
            "the images are of different sizes ({fw}x{fh} and {}x{})",
            f.width(),
            f.height()
        );
    }
    let (w, h) = model.input_size(fw, fh);
    let export = size_text(model.export_size());
    let t0 = Instant::now();
    let descriptors = model.describe_batch(frames)?;
    let seconds = t0.elapsed().as_secs_f64();
    println!(
        "MegaLoc, exported for {export}: {} frames of {fw}x{fh} fed as {w}x{h}, {seconds:.2} s",
        frames.len()
    );
    println!(
        "  cosine similarity (loop closure needs > {}):",
        geogs::prior::megaloc::THRESHOLD
    );
    let n = descriptors.len();
    let mut sims = vec![vec![0.0f32; n]; n];
    for i in 0..n {
        for j in 0..n {
            sims[i][j] = geogs::slam::place::similarity(&descriptors[i], &descriptors[j]);
        }
        let row: Vec<String> = sims[i].iter().map(|s| format!("{s:6.3}")).collect();
        println!("  {i:5}  {}", row.join(" "));
    }
    report["kind"] = "megaloc".into();
    report["seconds"] = seconds.into();
    report["model_size"] = json!([w, h]);
    report["frame_size"] = json!([fw, fh]);
    report["similarity"] = json!(sims);
    let input = TensorF32 {
        shape: vec![n, 3, h as usize, w as usize],
        data: frames
            .iter()
            .flat_map(|f| model.preprocess(f, (w, h)))
            .collect(),
    };
    let descriptors = TensorF32 {
        shape: vec![n, geogs::prior::megaloc::DESCRIPTOR_DIM],
        data: descriptors.concat(),
    };
    Ok(vec![("input", input), ("descriptors", descriptors)])
}

fn write_f32(path: &Path, data: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}
