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

/// The narrowest field of view a prediction is clamped to: 5° (a 300 mm lens on full frame).
pub const FOV_MIN: f64 = 5.0 * std::f64::consts::PI / 180.0;
/// The widest: 170°, short of the 180° a pinhole cannot reach.
pub const FOV_MAX: f64 = 170.0 * std::f64::consts::PI / 180.0;

/// VGGT's `pose_encoding_to_extri_intri` ("absT_quaR_FoV") for one frame at the model's input
/// size `width × height`: `enc = [T (3), quaternion XYZW (4), fov_h, fov_w]` gives the
/// camera-from-world extrinsic `[R | T]` (OpenCV axes) and intrinsics with `fy = (H/2)/tan(fov_h/2)`,
/// `fx = (W/2)/tan(fov_w/2)` and the principal point at the image centre; fields of view are
/// clamped to [`FOV_MIN`, `FOV_MAX`].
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
    // The camera head's ReLU can give exactly 0 (or, untrained, anything): clamp to a range of
    // real lenses rather than fail the window and with it the session.
    let (fov_h, fov_w) = (e[7].clamp(FOV_MIN, FOV_MAX), e[8].clamp(FOV_MIN, FOV_MAX));
    let (w, h) = (width as f64, height as f64);
    // Upstream puts the principal point at (W/2, H/2) with pixel centres at integers (its
    // unprojection meshes `arange(W)`); here pixel centres are at +0.5.
    let k = PinholeIntrinsics::new(
        (w / 2.0) / (fov_w / 2.0).tan(),
        (h / 2.0) / (fov_h / 2.0).tan(),
        w / 2.0 + 0.5,
        h / 2.0 + 0.5,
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

/// One forward pass over a window: the preprocessing and the model's raw outputs (the input
/// is `prep.images(frames)`, not kept: a window's tensor is megabytes a frame).
#[derive(Clone, Debug)]
pub struct WindowRun {
    pub prep: Preprocess,
    /// `[1, S, 9]`.
    pub pose_enc: TensorF32,
    /// `[1, S, H, W, 1]`.
    pub depth: TensorF32,
    /// `[1, S, H, W]`.
    pub depth_conf: TensorF32,
}

impl WindowRun {
    pub fn frames(&self) -> usize {
        self.pose_enc.shape[1]
    }

    /// Each frame's camera-from-world extrinsic and intrinsics at the model's input size, as
    /// upstream's `pose_encoding_to_extri_intri` gives them (principal point in this crate's
    /// pixel-centre convention).
    pub fn cameras(&self) -> Result<Vec<(Se3, PinholeIntrinsics)>, PriorError> {
        let (w, h) = (self.prep.width, self.prep.height);
        self.pose_enc
            .data
            .chunks(9)
            .map(|enc| decode_pose_encoding(enc, w, h))
            .collect()
    }

    /// The window's priors at the frames' resolution, poses relative to frame 0.
    pub fn decode(&self) -> Result<Vec<FramePrior>, PriorError> {
        let poses = self.cameras()?;
        let first_inv = poses[0].0.inverse();
        let plane = (self.prep.width * self.prep.height) as usize;
        Ok(poses
            .iter()
            .enumerate()
            .map(|(i, (extrinsic, k))| {
                let (depth, confidence) = self.prep.to_frame(
                    &self.depth.data[i * plane..(i + 1) * plane],
                    &self.depth_conf.data[i * plane..(i + 1) * plane],
                );
                FramePrior {
                    // Relative to the first: E_i · E_0⁻¹ maps the first camera into this one.
                    t_cw: *extrinsic * first_inv,
                    intrinsics: self.prep.intrinsics_to_frame(k),
                    depth,
                    confidence,
                }
            })
            .collect())
    }
}

/// A loaded VGGT export whose signature has been checked; one per server, shared by all its
/// sessions through `Arc` (see [`OnnxModel`] for why inference is serialised).
#[derive(Debug)]
pub struct VggtModel {
    onnx: OnnxModel,
    rank: usize,
    /// The (width, height) the model was exported for, if it says (real exports do).
    export_size: Option<(u32, u32)>,
}

impl VggtModel {
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        Self::new(OnnxModel::load(path, provider)?)
    }

    /// Wraps a loaded model after checking it has VGGT's inputs and outputs.
    pub fn new(onnx: OnnxModel) -> Result<Self, RuntimeError> {
        let rank = onnx.check_contract(check_signature, EXPECTED)?;
        let export_size = onnx.export_size(INPUT, rank - 2, rank - 1)?;
        if let Some((w, h)) = export_size {
            if w != TARGET_WIDTH || h % PATCH != 0 || h > TARGET_WIDTH {
                return Err(RuntimeError::Contract {
                    path: onnx.path().to_owned(),
                    problem: format!("it was exported for {w}x{h} input"),
                    signature: onnx.signature(),
                    expected: format!(
                        "VGGT's crop mode: {TARGET_WIDTH} columns and a multiple of {PATCH} rows, \
                         at most {TARGET_WIDTH}"
                    ),
                });
            }
        }
        Ok(Self {
            onnx,
            rank,
            export_size,
        })
    }

    /// The (width, height) of the model's input it was exported for; `None` takes any.
    pub fn export_size(&self) -> Option<(u32, u32)> {
        self.export_size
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
        self.run(frames)?.decode()
    }

    /// Runs the model on a window (all frames of one size) and returns what went in and came
    /// out, undecoded: what `geogs prior check` compares with PyTorch.
    pub fn run(&self, frames: &[&RgbImage]) -> Result<WindowRun, PriorError> {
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
        if let Some((ew, eh)) = self.export_size {
            if (prep.width, prep.height) != (ew, eh) {
                return Err(PriorError::Model(format!(
                    "{} was exported for {ew}x{eh} input (frames of that aspect); VGGT's \
                     preprocessing makes these {w0}x{h0} frames {}x{}: re-export with \
                     `clients/export_vggt_onnx.py --height {}`",
                    self.onnx.path().display(),
                    prep.width,
                    prep.height,
                    prep.height
                )));
            }
        }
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
        let mut out = self
            .onnx
            .run_f32(INPUT, input, &[POSE_ENC, DEPTH, DEPTH_CONF])?;
        for (t, name, want) in [
            (&out[0], POSE_ENC, vec![1, s, 9]),
            (&out[1], DEPTH, vec![1, s, h, w, 1]),
            (&out[2], DEPTH_CONF, vec![1, s, h, w]),
        ] {
            if t.shape != want {
                return Err(PriorError::Model(format!(
                    "{}: output `{name}` has shape {:?}, expected {want:?} for {s} frames of {w}x{h}",
                    self.onnx.path().display(),
                    t.shape
                )));
            }
        }
        let depth_conf = out.pop().expect("three outputs");
        let depth = out.pop().expect("three outputs");
        let pose_enc = out.pop().expect("three outputs");
        Ok(WindowRun {
            prep,
            pose_enc,
            depth,
            depth_conf,
        })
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
             re-export with a dynamic frame count (clients/export_vggt_onnx.py does)",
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

    fn wants_full_resolution(&self) -> bool {
        true
    }

    /// From the frames as they arrived when every frame of the window has them, answered at
    /// the working resolution.
    fn predict(&mut self, window: &[PriorInput<'_>]) -> Result<Vec<FramePrior>, PriorError> {
        let full: Option<Vec<&RgbImage>> = window.iter().map(|f| f.full_rgb).collect();
        let Some(frames) = full else {
            let frames: Vec<&RgbImage> = window.iter().map(|f| f.rgb).collect();
            return self.model.predict(&frames);
        };
        let priors = self.model.predict(&frames)?;
        Ok(priors
            .iter()
            .zip(window)
            .map(|(p, f)| p.resized(f.rgb.width(), f.rgb.height()))
            .collect())
    }
}

#[cfg(test)]
mod tests;
