//! The learned geometric prior: VGGT (Wang et al., CVPR 2025) from a user-supplied ONNX export
//! (`clients/export_vggt_onnx.py`) run through ONNX Runtime.
//!
//! One forward pass predicts the whole window: a pose encoding per frame (translation,
//! quaternion, fields of view), a depth map and its confidence. This module reproduces VGGT's
//! own pre- and post-processing (`load_and_preprocess_images(mode="crop")`,
//! `pose_encoding_to_extri_intri`) so that the export behaves as the PyTorch model does, and maps
//! everything back to the pipeline's frame resolution. The confidence percentile (τ_conf) is the
//! pipeline's business (`slam::scale`), not the prior's.

use std::path::Path;
use std::sync::Arc;

use ::image::{imageops, RgbImage};
use glam::{DQuat, DVec3};

use super::runtime::{ExecutionProvider, OnnxModel, RuntimeError, TensorF32, TensorInfo};
use super::{FramePrior, GeometryPrior, PriorError, PriorInput};
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::DepthImage;

pub const INPUT: &str = "images";
pub const POSE_ENC: &str = "pose_enc";
pub const DEPTH: &str = "depth";
pub const DEPTH_CONF: &str = "depth_conf";
/// VGGT's input width in "crop" mode.
pub const TARGET_WIDTH: u32 = 518;
/// The ViT patch size: the input height is a multiple of it.
pub const PATCH: u32 = 14;

const EXPECTED: &str = "expected one input `images` f32[S, 3, H, W] or f32[1, S, 3, H, W] and \
     outputs `pose_enc` f32[1, S, 9], `depth` f32[1, S, H, W, 1] and `depth_conf` f32[1, S, H, W], \
     as clients/export_vggt_onnx.py writes them";

/// How a frame of `frame_width × frame_height` becomes a model input, as VGGT's
/// `load_and_preprocess_images(mode="crop")` does it: resize to 518 columns and a height rounded
/// to a multiple of 14, then keep the centre 518 rows if it is taller than that.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Preprocess {
    pub frame_width: u32,
    pub frame_height: u32,
    /// Height after the resize, before the crop (a multiple of [`PATCH`]).
    pub resized_height: u32,
    /// Rows of the resized image cut from the top.
    pub crop_top: u32,
    /// The model input's width (always [`TARGET_WIDTH`]).
    pub width: u32,
    /// The model input's height (`resized_height`, at most [`TARGET_WIDTH`]).
    pub height: u32,
}

impl Preprocess {
    pub fn new(frame_width: u32, frame_height: u32) -> Result<Self, PriorError> {
        if frame_width == 0 || frame_height == 0 {
            return Err(PriorError::Model(format!(
                "frame of {frame_width}x{frame_height} pixels cannot be given to VGGT"
            )));
        }
        // VGGT: `round(height * (new_width / width) / 14) * 14`, with Python's round (ties to even).
        let rows = frame_height as f64 * (TARGET_WIDTH as f64 / frame_width as f64) / PATCH as f64;
        let resized_height = rows.round_ties_even() as u32 * PATCH;
        if resized_height == 0 {
            return Err(PriorError::Model(format!(
                "frame of {frame_width}x{frame_height} pixels is too wide for VGGT: at {TARGET_WIDTH} \
                 columns it would have no rows"
            )));
        }
        let crop_top = resized_height.saturating_sub(TARGET_WIDTH) / 2;
        Ok(Self {
            frame_width,
            frame_height,
            resized_height,
            crop_top,
            width: TARGET_WIDTH,
            height: resized_height.min(TARGET_WIDTH),
        })
    }

    fn scale(&self) -> (f64, f64) {
        (
            self.width as f64 / self.frame_width as f64,
            self.resized_height as f64 / self.frame_height as f64,
        )
    }

    /// A continuous frame coordinate (pixel centres at +0.5) in the model's continuous pixels.
    pub fn frame_to_model(&self, x: f64, y: f64) -> (f64, f64) {
        let (sx, sy) = self.scale();
        (x * sx, y * sy - self.crop_top as f64)
    }

    /// Intrinsics at the model's input size mapped back to the frame: undo the crop, then the
    /// (slightly anisotropic, because of the rounding to 14) resize.
    pub fn intrinsics_to_frame(&self, k: &PinholeIntrinsics) -> PinholeIntrinsics {
        let (sx, sy) = self.scale();
        PinholeIntrinsics::new(
            k.fx / sx,
            k.fy / sy,
            k.cx / sx,
            (k.cy + self.crop_top as f64) / sy,
            self.frame_width,
            self.frame_height,
        )
    }

    /// The window as the model's input, `[S, 3, H, W]` row-major RGB in [0, 1]. VGGT resizes the
    /// 8-bit image with PIL's bicubic filter before scaling to [0, 1]; Catmull-Rom is that filter.
    pub fn images(&self, frames: &[&RgbImage]) -> Vec<f32> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut out = vec![0.0f32; frames.len() * 3 * h * w];
        for (f, frame) in frames.iter().enumerate() {
            let resized = imageops::resize(
                *frame,
                self.width,
                self.resized_height,
                imageops::FilterType::CatmullRom,
            );
            let base = f * 3 * h * w;
            for y in 0..h {
                for x in 0..w {
                    let p = resized.get_pixel(x as u32, y as u32 + self.crop_top).0;
                    for c in 0..3 {
                        out[base + (c * h + y) * w + x] = p[c] as f32 / 255.0;
                    }
                }
            }
        }
        out
    }

    /// A model-resolution map (depth and its confidence) at the frame's pixels: bilinear between
    /// the model pixel centres around each frame pixel centre (the inverse of resize and crop),
    /// over the neighbours whose depth is valid. Frame pixels outside the crop, and those with no
    /// valid neighbour, get depth 0 and confidence 0.
    pub fn to_frame(&self, depth: &[f32], confidence: &[f32]) -> (DepthImage, Vec<f32>) {
        let (w, h) = (self.width as usize, self.height as usize);
        let valid = |i: usize| depth[i].is_finite() && depth[i] > 0.0 && !confidence[i].is_nan();
        let n = (self.frame_width * self.frame_height) as usize;
        let (mut d_out, mut c_out) = (vec![0.0f32; n], vec![0.0f32; n]);
        for y in 0..self.frame_height {
            for x in 0..self.frame_width {
                let (u, v) = self.frame_to_model(x as f64 + 0.5, y as f64 + 0.5);
                if !(0.0..=w as f64).contains(&u) || !(0.0..=h as f64).contains(&v) {
                    continue;
                }
                let fu = (u - 0.5).clamp(0.0, (w - 1) as f64);
                let fv = (v - 0.5).clamp(0.0, (h - 1) as f64);
                let (u0, v0) = (fu.floor() as usize, fv.floor() as usize);
                let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
                let (au, av) = (fu - u0 as f64, fv - v0 as f64);
                let (mut wsum, mut dsum, mut csum) = (0.0f64, 0.0f64, 0.0f64);
                for (uu, vv, wt) in [
                    (u0, v0, (1.0 - au) * (1.0 - av)),
                    (u1, v0, au * (1.0 - av)),
                    (u0, v1, (1.0 - au) * av),
                    (u1, v1, au * av),
                ] {
                    let i = vv * w + uu;
                    if wt > 0.0 && valid(i) {
                        wsum += wt;
                        dsum += wt * depth[i] as f64;
                        // VGGT's confidence is 1 + exp(x), which can overflow f32.
                        csum += wt * confidence[i].min(f32::MAX) as f64;
                    }
                }
                if wsum > 1e-9 {
                    let o = (y * self.frame_width + x) as usize;
                    d_out[o] = (dsum / wsum) as f32;
                    c_out[o] = ((csum / wsum) as f32).min(f32::MAX);
                }
            }
        }
        (
            DepthImage::new(self.frame_width, self.frame_height, d_out),
            c_out,
        )
    }
}

/// VGGT's `pose_encoding_to_extri_intri` ("absT_quaR_FoV") for one frame at the model's input
/// size `width × height`: `enc = [T (3), quaternion XYZW (4), fov_h, fov_w]` gives the
/// camera-from-world extrinsic `[R | T]` (OpenCV axes) and intrinsics with `fy = (H/2)/tan(fov_h/2)`,
/// `fx = (W/2)/tan(fov_w/2)` and the principal point at the image centre.
pub fn decode_pose_encoding(
    enc: &[f32],
    width: u32,
    height: u32,
) -> Result<(Se3, PinholeIntrinsics), PriorError> {
    let bad = |why: &str| PriorError::Model(format!("VGGT pose encoding {enc:?}: {why}"));
    if enc.len() != 9 {
        return Err(bad("expected 9 values"));
    }
    if enc.iter().any(|v| !v.is_finite()) {
        return Err(bad("not finite"));
    }
    let e: Vec<f64> = enc.iter().map(|&v| v as f64).collect();
    let q = DQuat::from_xyzw(e[3], e[4], e[5], e[6]);
    if q.length() < 1e-9 {
        return Err(bad("zero quaternion"));
    }
    let (fov_h, fov_w) = (e[7], e[8]);
    let fov_ok = |f: f64| f > 0.0 && f < std::f64::consts::PI;
    if !fov_ok(fov_h) || !fov_ok(fov_w) {
        return Err(bad("field of view outside (0, π)"));
    }
    let (w, h) = (width as f64, height as f64);
    let k = PinholeIntrinsics::new(
        (w / 2.0) / (fov_w / 2.0).tan(),
        (h / 2.0) / (fov_h / 2.0).tan(),
        w / 2.0,
        h / 2.0,
        width,
        height,
    );
    Ok((Se3::new(q, DVec3::new(e[0], e[1], e[2])), k))
}

/// Checks a model's inputs and outputs against VGGT's contract; the input's rank (4 or 5) or
/// what is wrong.
pub fn check_signature(inputs: &[TensorInfo], outputs: &[TensorInfo]) -> Result<usize, String> {
    let images = inputs
        .iter()
        .find(|t| t.name == INPUT)
        .ok_or_else(|| format!("it has no input `{INPUT}`"))?;
    if let Some(other) = inputs.iter().find(|t| t.name != INPUT) {
        return Err(format!(
            "it needs an input other than `{INPUT}` (`{}`)",
            other.name
        ));
    }
    let f32_tensor = |t: &TensorInfo| {
        if t.element == "f32" {
            Ok(())
        } else {
            Err(format!(
                "`{}` is {}, not f32 (export in float32)",
                t.name, t.element
            ))
        }
    };
    f32_tensor(images)?;
    let d = &images.dims;
    let rank = d.len();
    let ok = match rank {
        4 => d[1].admits(3),
        5 => d[0].admits(1) && d[2].admits(3),
        _ => false,
    };
    if !ok {
        return Err(format!(
            "`{INPUT}` must be [S, 3, H, W] or [1, S, 3, H, W], not {images}"
        ));
    }
    let output = |name: &str| {
        outputs
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| format!("it has no output `{name}`"))
            .and_then(|t| f32_tensor(t).map(|()| t))
    };
    let pose = output(POSE_ENC)?;
    let depth = output(DEPTH)?;
    let conf = output(DEPTH_CONF)?;
    let p = &pose.dims;
    if p.len() != 3 || !p[0].admits(1) {
        return Err(format!("`{POSE_ENC}` must be [1, S, 9], not {pose}"));
    }
    if !p[2].admits(9) {
        return Err(format!(
            "`{POSE_ENC}` has {} values per frame, not 9 (pose encoding \"absT_quaR_FoV\")",
            p[2].fixed().unwrap_or_default()
        ));
    }
    let dd = &depth.dims;
    if dd.len() != 5 || !dd[0].admits(1) || !dd[4].admits(1) {
        return Err(format!("`{DEPTH}` must be [1, S, H, W, 1], not {depth}"));
    }
    let c = &conf.dims;
    if c.len() != 4 || !c[0].admits(1) {
        return Err(format!("`{DEPTH_CONF}` must be [1, S, H, W], not {conf}"));
    }
    Ok(rank)
}

/// A loaded VGGT export whose signature has been checked; one per server, shared by all its
/// sessions through `Arc` (see [`OnnxModel`] for why inference is serialised).
#[derive(Debug)]
pub struct VggtModel {
    onnx: OnnxModel,
    rank: usize,
}

impl VggtModel {
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        Self::new(OnnxModel::load(path, provider)?)
    }

    /// Wraps a loaded model after checking it has VGGT's inputs and outputs.
    pub fn new(onnx: OnnxModel) -> Result<Self, RuntimeError> {
        let rank = check_signature(onnx.inputs(), onnx.outputs()).map_err(|problem| {
            RuntimeError::Contract {
                path: onnx.path().to_owned(),
                problem,
                signature: onnx.signature(),
                expected: EXPECTED.into(),
            }
        })?;
        Ok(Self { onnx, rank })
    }

    pub fn onnx(&self) -> &OnnxModel {
        &self.onnx
    }

    /// 4 for `images` [S, 3, H, W], 5 for [1, S, 3, H, W].
    pub fn input_rank(&self) -> usize {
        self.rank
    }

    /// Predicts a window of frames (all of one size); entry 0 is the reference with identity pose.
    pub fn predict(&self, frames: &[&RgbImage]) -> Result<Vec<FramePrior>, PriorError> {
        let first = frames.first().ok_or(PriorError::EmptyWindow)?;
        let (w0, h0) = first.dimensions();
        if let Some((i, f)) = frames
            .iter()
            .enumerate()
            .find(|(_, f)| f.dimensions() != (w0, h0))
        {
            return Err(PriorError::Model(format!(
                "frame {i} of the window is {}x{} but frame 0 is {w0}x{h0}; VGGT needs one size",
                f.width(),
                f.height()
            )));
        }
        let prep = Preprocess::new(w0, h0)?;
        let (s, h, w) = (frames.len(), prep.height as usize, prep.width as usize);
        let mut shape = vec![s, 3, h, w];
        if self.rank == 5 {
            shape.insert(0, 1);
        }
        self.check_fixed_dims(&shape)?;
        let input = TensorF32 {
            shape,
            data: prep.images(frames),
        };
        let out = self
            .onnx
            .run_f32(INPUT, input, &[POSE_ENC, DEPTH, DEPTH_CONF])?;
        let (pose, depth, conf) = (&out[0], &out[1], &out[2]);
        for (t, name, want) in [
            (pose, POSE_ENC, vec![1, s, 9]),
            (depth, DEPTH, vec![1, s, h, w, 1]),
            (conf, DEPTH_CONF, vec![1, s, h, w]),
        ] {
            if t.shape != want {
                return Err(PriorError::Model(format!(
                    "{}: output `{name}` has shape {:?}, expected {want:?} for {s} frames of {w}x{h}",
                    self.onnx.path().display(),
                    t.shape
                )));
            }
        }
        let poses = (0..s)
            .map(|i| decode_pose_encoding(&pose.data[i * 9..(i + 1) * 9], prep.width, prep.height))
            .collect::<Result<Vec<_>, _>>()?;
        let first_inv = poses[0].0.inverse();
        let plane = h * w;
        Ok(poses
            .iter()
            .enumerate()
            .map(|(i, (extrinsic, k))| {
                let (depth, confidence) = prep.to_frame(
                    &depth.data[i * plane..(i + 1) * plane],
                    &conf.data[i * plane..(i + 1) * plane],
                );
                FramePrior {
                    // Relative to the first: E_i · E_0⁻¹ maps the first camera into this one.
                    t_cw: *extrinsic * first_inv,
                    intrinsics: prep.intrinsics_to_frame(k),
                    depth,
                    confidence,
                }
            })
            .collect())
    }

    /// A model exported with fixed S, H or W only takes windows of exactly that size.
    fn check_fixed_dims(&self, shape: &[usize]) -> Result<(), PriorError> {
        let Some(images) = self.onnx.input(INPUT) else {
            return Ok(());
        };
        if images
            .dims
            .iter()
            .zip(shape)
            .all(|(d, &n)| d.admits(n as i64))
        {
            return Ok(());
        }
        Err(PriorError::Model(format!(
            "{} was exported for fixed input sizes ({images}) but this window needs {shape:?}; \
             re-export with dynamic axes (clients/export_vggt_onnx.py does)",
            self.onnx.path().display()
        )))
    }
}

/// [`GeometryPrior`] over a shared [`VggtModel`]; one per SLAM session, cheap to create.
pub struct VggtPrior {
    model: Arc<VggtModel>,
}

impl VggtPrior {
    pub fn new(model: Arc<VggtModel>) -> Self {
        Self { model }
    }

    /// Loads a model for this prior alone (a server loads one [`VggtModel`] and shares it).
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        Ok(Self::new(Arc::new(VggtModel::load(path, provider)?)))
    }

    pub fn model(&self) -> &Arc<VggtModel> {
        &self.model
    }
}

impl GeometryPrior for VggtPrior {
    fn name(&self) -> &str {
        "vggt"
    }

    fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError> {
        let frames: Vec<&RgbImage> = window.iter().map(|f| f.rgb).collect();
        self.model.predict(&frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prior::runtime::{self, Dim};
    use ::image::Rgb;
    use std::path::PathBuf;
    use std::process::Command;

    /// A missing venv skips (with one line) unless GEOGS_REQUIRE_CROSSCHECK=1 makes it a failure.
    fn skip(reason: &str) {
        if std::env::var("GEOGS_REQUIRE_CROSSCHECK").as_deref() == Ok("1") {
            panic!("GEOGS_REQUIRE_CROSSCHECK=1 but {reason} (run `make setup` to create .venv)");
        }
        crate::skips::skipped(&format!("{reason}; run `make setup` to create .venv"));
    }

    /// Builds a tiny VGGT-contract model with `scripts/make_test_vggt.py ARGS` into `dir`, and
    /// makes sure ONNX Runtime is loaded; `None` (after [`skip`]) without the venv.
    fn tiny_model(dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let py = std::env::var_os("GEOGS_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".venv/bin/python"));
        let probe = Command::new(&py)
            .args(["-c", "import onnx, onnxruntime"])
            .output();
        if !probe.is_ok_and(|o| o.status.success()) {
            skip(&format!(
                "{} cannot import onnx and onnxruntime",
                py.display()
            ));
            return None;
        }
        if let Err(e) = runtime::init() {
            skip(&e.to_string());
            return None;
        }
        let path = dir.join(name);
        let out = Command::new(&py)
            .arg(root.join("scripts/make_test_vggt.py"))
            .arg(&path)
            .args(args)
            .output()
            .expect("cannot run make_test_vggt.py");
        assert!(
            out.status.success(),
            "make_test_vggt.py {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Some(path)
    }

    fn solid(w: u32, h: u32, c: [u8; 3]) -> RgbImage {
        RgbImage::from_pixel(w, h, Rgb(c))
    }

    #[test]
    fn preprocessing_sizes_and_crop_follow_vggt() {
        // 120 * 518/160 / 14 = 27.75 -> 28 patches.
        let p = Preprocess::new(160, 120).unwrap();
        assert_eq!(
            (p.width, p.height, p.resized_height, p.crop_top),
            (518, 392, 392, 0)
        );
        let p = Preprocess::new(640, 480).unwrap();
        assert_eq!((p.width, p.height, p.crop_top), (518, 392, 0));
        // Tall: 160 * 518/120 / 14 = 49.33 -> 686 rows, centre 518 kept from row 84.
        let p = Preprocess::new(120, 160).unwrap();
        assert_eq!(
            (p.width, p.height, p.resized_height, p.crop_top),
            (518, 518, 686, 84)
        );
        // Square: exactly 518, no crop.
        let p = Preprocess::new(300, 300).unwrap();
        assert_eq!((p.height, p.resized_height, p.crop_top), (518, 518, 0));
        // Python's round takes ties to even: 35 * 518/518 / 14 = 2.5 -> 2 patches, not 3.
        let p = Preprocess::new(518, 35).unwrap();
        assert_eq!(p.resized_height, 28);
        assert!(Preprocess::new(5000, 2).is_err());
        assert!(Preprocess::new(0, 10).is_err());

        // The crop maps back: the model's rows [0, 518] are the frame's [84, 602] / (686/160).
        let p = Preprocess::new(120, 160).unwrap();
        let (u, v) = p.frame_to_model(60.0, 80.0);
        assert!((u - 259.0).abs() < 1e-9 && (v - 259.0).abs() < 1e-9);
        let k = PinholeIntrinsics::new(500.0, 500.0, 259.0, 259.0, 518, 518);
        let k0 = p.intrinsics_to_frame(&k);
        assert!((k0.cx - 60.0).abs() < 1e-9 && (k0.cy - 80.0).abs() < 1e-9);
        assert!((k0.fx - 500.0 * 120.0 / 518.0).abs() < 1e-9);
        assert!((k0.fy - 500.0 * 160.0 / 686.0).abs() < 1e-9);
        assert_eq!((k0.width, k0.height), (120, 160));

        // Layout [S, 3, H, W] in [0, 1].
        let a = solid(160, 120, [255, 0, 51]);
        let b = solid(160, 120, [0, 102, 0]);
        let p = Preprocess::new(160, 120).unwrap();
        let x = p.images(&[&a, &b]);
        let plane = 518 * 392;
        assert_eq!(x.len(), 2 * 3 * plane);
        assert_eq!((x[0], x[plane], x[2 * plane + 7]), (1.0, 0.0, 0.2));
        assert_eq!((x[3 * plane + 5], x[4 * plane + 9]), (0.0, 0.4));
    }

    #[test]
    fn pose_encoding_decodes_like_vggt() {
        let fy = 196.0 / 0.45f64.tan();
        let fx = 259.0 / 0.6f64.tan();
        let (e, k) =
            decode_pose_encoding(&[0.5, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.9, 1.2], 518, 392)
                .unwrap();
        assert!(
            (k.fy - fy).abs() < 1e-4 && (k.fx - fx).abs() < 1e-4,
            "{k:?}"
        );
        assert_eq!((k.cx, k.cy, k.width, k.height), (259.0, 196.0, 518, 392));
        assert!(e.angle() < 1e-12);
        assert!((e.translation - DVec3::new(0.5, -1.0, 2.0)).length() < 1e-12);
        // At the 160x120 frame: fy maps by 120/392, fx by 160/518, centre to the frame's centre.
        let k0 = Preprocess::new(160, 120).unwrap().intrinsics_to_frame(&k);
        assert!((k0.fy - fy * 120.0 / 392.0).abs() < 1e-4);
        assert!((k0.fy - 60.0 / 0.45f64.tan()).abs() < 1e-4);
        assert!((k0.fx - 80.0 / 0.6f64.tan()).abs() < 1e-4);
        assert!((k0.cx - 80.0).abs() < 1e-9 && (k0.cy - 60.0).abs() < 1e-9);

        // A rotation, given unnormalised (VGGT's quat_to_mat normalises with 2/|q|²): XYZW order.
        let (i, j, kk, r) = (0.2, -0.4, 0.6, 1.8);
        let (t, _) = decode_pose_encoding(
            &[
                0.0, 0.0, 0.0, i as f32, j as f32, kk as f32, r as f32, 1.0, 1.0,
            ],
            518,
            518,
        )
        .unwrap();
        let s = 2.0 / (i * i + j * j + kk * kk + r * r);
        let want = [
            [
                1.0 - s * (j * j + kk * kk),
                s * (i * j - kk * r),
                s * (i * kk + j * r),
            ],
            [
                s * (i * j + kk * r),
                1.0 - s * (i * i + kk * kk),
                s * (j * kk - i * r),
            ],
            [
                s * (i * kk - j * r),
                s * (j * kk + i * r),
                1.0 - s * (i * i + j * j),
            ],
        ];
        let m = t.rotation_matrix();
        for (row, want_row) in want.iter().enumerate() {
            for (col, w) in want_row.iter().enumerate() {
                assert!((m.col(col)[row] - w).abs() < 1e-6, "R[{row}][{col}]");
            }
        }
        assert!(decode_pose_encoding(&[0.0; 9], 518, 518).is_err());
        assert!(decode_pose_encoding(&[0.0; 7], 518, 518).is_err());
        assert!(
            decode_pose_encoding(&[f32::NAN, 0., 0., 0., 0., 0., 1., 1., 1.], 518, 518).is_err()
        );
    }

    #[test]
    fn resampling_drops_pixels_outside_the_crop_and_invalid_depth() {
        let p = Preprocess::new(120, 160).unwrap();
        let n = (p.width * p.height) as usize;
        let mut depth = vec![2.0f32; n];
        let conf = vec![3.0f32; n];
        // Invalid model columns: the valid neighbours beside them still give the value.
        for y in 0..p.height as usize {
            depth[y * 518 + 100] = f32::NAN;
            depth[y * 518 + 300] = -1.0;
        }
        let (d, c) = p.to_frame(&depth, &conf);
        for y in 0..160u32 {
            let inside = (20..140).contains(&y);
            for x in 0..120u32 {
                let i = (y * 120 + x) as usize;
                if inside {
                    assert_eq!((d.data[i], c[i]), (2.0, 3.0), "({x}, {y})");
                } else {
                    assert_eq!((d.data[i], c[i]), (0.0, 0.0), "({x}, {y})");
                }
            }
        }
        let all_bad = vec![0.0f32; n];
        let (d, c) = p.to_frame(&all_bad, &conf);
        assert!(d.data.iter().all(|&z| z == 0.0) && c.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn signature_check_names_the_problem() {
        let t = |name: &str, dims: &[i64]| TensorInfo {
            name: name.into(),
            element: "f32".into(),
            dims: dims
                .iter()
                .map(|&d| {
                    if d < 0 {
                        Dim::Dynamic("S".into())
                    } else {
                        Dim::Fixed(d)
                    }
                })
                .collect(),
        };
        let outs = vec![
            t("pose_enc", &[1, -1, 9]),
            t("depth", &[1, -1, -1, -1, 1]),
            t("depth_conf", &[1, -1, -1, -1]),
            t("world_points", &[1, -1, -1, -1, 3]),
        ];
        assert_eq!(
            check_signature(&[t("images", &[1, -1, 3, -1, -1])], &outs),
            Ok(5)
        );
        assert_eq!(
            check_signature(&[t("images", &[-1, 3, -1, -1])], &outs),
            Ok(4)
        );
        assert!(check_signature(&[t("images", &[-1, 3, -1])], &outs)
            .unwrap_err()
            .contains("[S, 3, H, W] or [1, S, 3, H, W]"));
        assert!(check_signature(&[t("images", &[2, -1, 3, -1, -1])], &outs).is_err());
        assert!(check_signature(&[t("images", &[-1, 1, -1, -1])], &outs).is_err());
        assert!(check_signature(&[t("pixels", &[-1, 3, -1, -1])], &outs)
            .unwrap_err()
            .contains("no input `images`"));
        let mut half = t("images", &[-1, 3, -1, -1]);
        half.element = "f16".into();
        assert!(check_signature(&[half], &outs).unwrap_err().contains("f16"));
        let mut wrong = outs.clone();
        wrong[2] = t("depth_conf", &[1, -1, -1, -1, 1]);
        assert!(check_signature(&[t("images", &[-1, 3, -1, -1])], &wrong)
            .unwrap_err()
            .contains("`depth_conf` must be"));
    }

    /// Three solid frames through a tiny model: depth 1 + R, confidence 1 + 2G, the fixed fields
    /// of view, and translations from each frame's mean colour.
    fn check_end_to_end(model: Arc<VggtModel>) {
        let colours = [[200u8, 50, 10], [30, 120, 250], [100, 100, 100]];
        let frames: Vec<RgbImage> = colours.iter().map(|&c| solid(160, 120, c)).collect();
        let inputs: Vec<PriorInput<'_>> = frames
            .iter()
            .enumerate()
            .map(|(i, rgb)| PriorInput {
                frame: i,
                timestamp: i as f64,
                rgb,
                depth: None,
                intrinsics: None,
                pose_guess: None,
            })
            .collect();
        let mut prior = VggtPrior::new(model);
        assert_eq!(prior.name(), "vggt");
        let out = prior.predict(&inputs).unwrap();
        assert_eq!(out.len(), 3);
        let mean = |c: [u8; 3]| c.iter().map(|&v| v as f64 / 255.0).sum::<f64>() / 3.0;
        for (f, c) in out.iter().zip(colours) {
            assert_eq!((f.depth.width, f.depth.height), (160, 120));
            assert_eq!(f.confidence.len(), 160 * 120);
            let want_d = 1.0 + c[0] as f32 / 255.0;
            let want_c = 1.0 + 2.0 * c[1] as f32 / 255.0;
            assert!(
                f.depth.data.iter().all(|z| (z - want_d).abs() < 1e-5),
                "{c:?}"
            );
            assert!(
                f.confidence.iter().all(|v| (v - want_c).abs() < 1e-5),
                "{c:?}"
            );
            let k = f.intrinsics;
            assert_eq!((k.width, k.height), (160, 120));
            assert!((k.fy - (392.0 / 2.0) / 0.45f64.tan() * 120.0 / 392.0).abs() < 1e-4);
            assert!((k.fx - (518.0 / 2.0) / 0.6f64.tan() * 160.0 / 518.0).abs() < 1e-4);
            assert!((k.cx - 80.0).abs() < 1e-9 && (k.cy - 60.0).abs() < 1e-9);
            let want_t = mean(c) - mean(colours[0]);
            assert!(f.t_cw.angle() < 1e-6);
            let err = (f.t_cw.translation - DVec3::new(want_t, 0.0, 0.0)).length();
            assert!(
                err < 1e-5,
                "{c:?}: t {:?} vs {want_t} ({err})",
                f.t_cw.translation
            );
        }
        assert_eq!(out[0].t_cw.translation, DVec3::ZERO);
    }

    #[test]
    fn tiny_models_of_rank_4_and_5_run_end_to_end() {
        let dir = tempfile::tempdir().unwrap();
        for rank in ["5", "4"] {
            let Some(path) = tiny_model(dir.path(), &format!("r{rank}.onnx"), &["--rank", rank])
            else {
                return;
            };
            let model = VggtModel::load(&path, ExecutionProvider::Cpu).unwrap();
            assert_eq!(model.input_rank().to_string(), rank);
            check_end_to_end(Arc::new(model));
        }
    }

    #[test]
    fn tall_frames_are_cropped_and_mapped_back() {
        let dir = tempfile::tempdir().unwrap();
        let Some(path) = tiny_model(dir.path(), "m.onnx", &[]) else {
            return;
        };
        // Red ramps down the rows, green across the columns: depth follows y, confidence x.
        let (w, h) = (120u32, 160u32);
        let ramp = |v: u32, n: u32| (v as f64 * 255.0 / (n - 1) as f64).round() as u8;
        let img = RgbImage::from_fn(w, h, |x, y| Rgb([ramp(y, h), ramp(x, w), 0]));
        let model = Arc::new(VggtModel::load(&path, ExecutionProvider::Cpu).unwrap());
        let out = model.predict(&[&img, &img]).unwrap();
        let f = &out[1];
        assert!(f.t_cw.translation.length() < 1e-6);
        assert!((f.intrinsics.cx - 60.0).abs() < 1e-9 && (f.intrinsics.cy - 80.0).abs() < 1e-9);
        let mut inside = 0;
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let (d, c) = (f.depth.data[i], f.confidence[i]);
                if (20..140).contains(&y) {
                    inside += 1;
                    let want_d = 1.0 + ramp(y, h) as f32 / 255.0;
                    let want_c = 1.0 + 2.0 * ramp(x, w) as f32 / 255.0;
                    assert!(
                        (d - want_d).abs() < 0.02,
                        "depth ({x}, {y}) {d} vs {want_d}"
                    );
                    assert!((c - want_c).abs() < 0.04, "conf ({x}, {y}) {c} vs {want_c}");
                } else {
                    assert_eq!((d, c), (0.0, 0.0), "outside the crop ({x}, {y})");
                }
            }
        }
        assert_eq!(inside, 120 * 120);

        // Two sessions share the model; their inference is serialised, not broken.
        let threads: Vec<_> = (0..2)
            .map(|_| {
                let mut prior = VggtPrior::new(model.clone());
                let img = img.clone();
                std::thread::spawn(move || {
                    let input = PriorInput {
                        frame: 0,
                        timestamp: 0.0,
                        rgb: &img,
                        depth: None,
                        intrinsics: None,
                        pose_guess: None,
                    };
                    prior.predict(&[input]).unwrap().len()
                })
            })
            .collect();
        for t in threads {
            assert_eq!(t.join().unwrap(), 1);
        }

        // Frames of different sizes in one window are refused.
        let other = solid(160, 120, [0, 0, 0]);
        let err = model.predict(&[&img, &other]).unwrap_err().to_string();
        assert!(err.contains("frame 1 of the window is 160x120"), "{err}");
        assert_eq!(model.predict(&[]).unwrap_err(), PriorError::EmptyWindow);
    }

    #[test]
    fn models_breaking_the_contract_are_rejected_with_their_signature() {
        let dir = tempfile::tempdir().unwrap();
        let Some(names) = tiny_model(dir.path(), "names.onnx", &["--bad-names"]) else {
            return;
        };
        let err = VggtModel::load(&names, ExecutionProvider::Cpu).unwrap_err();
        assert!(matches!(err, RuntimeError::Contract { .. }), "{err:?}");
        let msg = err.to_string();
        assert!(msg.contains("it has no output `depth`"), "{msg}");
        assert!(msg.contains("depth_map: f32[1, S, H, W, 1]"), "{msg}");
        assert!(msg.contains("images: f32[1, S, 3, H, W]"), "{msg}");
        assert!(msg.contains("pose_enc: f32[1, S, 9]"), "{msg}");

        let shape = tiny_model(dir.path(), "shape.onnx", &["--bad-shape", "--rank", "4"]).unwrap();
        let msg = VggtModel::load(&shape, ExecutionProvider::Cpu)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("`pose_enc` has 7 values per frame"), "{msg}");
        assert!(msg.contains("pose_enc: f32[1, S, 7]"), "{msg}");
        assert!(msg.contains("images: f32[S, 3, H, W]"), "{msg}");
        // As a PriorError (what the pipeline sees) the text is the same.
        let as_prior: PriorError = VggtModel::load(&shape, ExecutionProvider::Cpu)
            .unwrap_err()
            .into();
        assert_eq!(as_prior, PriorError::Model(msg));
    }

    #[test]
    fn missing_model_and_missing_provider_are_clear_errors() {
        let err = VggtPrior::load(Path::new("/nonexistent/vggt.onnx"), ExecutionProvider::Cpu)
            .err()
            .unwrap();
        assert_eq!(
            err,
            RuntimeError::ModelNotFound("/nonexistent/vggt.onnx".into())
        );

        let dir = tempfile::tempdir().unwrap();
        let Some(path) = tiny_model(dir.path(), "m.onnx", &[]) else {
            return;
        };
        for provider in [ExecutionProvider::Cuda, ExecutionProvider::Tensorrt] {
            if provider.is_available().unwrap() {
                continue; // a GPU build of ONNX Runtime: nothing to refuse
            }
            let msg = VggtModel::load(&path, provider).unwrap_err().to_string();
            assert!(
                msg.contains(&format!("`{provider}` is not available")),
                "{msg}"
            );
            assert!(msg.contains("it offers: cpu"), "{msg}");
            assert!(msg.contains("--ort-provider cpu"), "{msg}");
        }
    }
}
