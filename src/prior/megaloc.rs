//! MegaLoc (Berton & Masone, "MegaLoc: One Retrieval to Place Them All", 2025) through ONNX
//! Runtime: the learned place descriptor of the paper's loop closure (§III-E), used instead of
//! the model-free [`GradientThumbnail`](crate::slam::place::GradientThumbnail) when
//! `--model megaloc=PATH.onnx` is given.
//!
//! The contract (what `clients/export_megaloc_onnx.py` writes and `scripts/make_test_megaloc.py`
//! imitates for the tests): one float32 input `[B, 3, H, W]`, RGB normalised with ImageNet's
//! mean and standard deviation, H and W multiples of 14 (DINOv2's patch); one float32 output
//! `[B, 8448]` (SALAD's 64 × 256 clusters plus a 256-d global token), L2-normalised.
//! Real exports fix H × W (tracing freezes DINOv2's position-embedding resize), chosen for the
//! frames' aspect and written into the model's metadata; frames are resized to it. A model
//! that takes any size gets each frame at its own aspect, 24 patches on the short side.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use ::image::{imageops, RgbImage};

use super::runtime::{ExecutionProvider, OnnxModel, RuntimeError, TensorF32, TensorInfo};
use crate::slam::place::PlaceDescriptor;

/// MegaLoc's descriptor size.
pub const DESCRIPTOR_DIM: usize = 8448;
/// DINOv2's patch size: input sides must be multiples of it.
pub const PATCH: u32 = 14;
/// The short side a frame is resized to for a model that takes any size: 24 patches, the
/// export script's default (448 × 336 for 4:3 frames). MegaLoc's authors evaluate at the
/// images' own sizes rounded to multiples of 14; this keeps the aspect at a cost a CPU bears.
pub const SHORT_SIDE: u32 = 336;
/// τ_sim for MegaLoc (paper §III-E).
pub const THRESHOLD: f32 = 0.5;
const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

const EXPECTED: &str = "expected one float32 input [B, 3, H, W] (H, W multiples of 14) and one \
                        float32 output [B, 8448], as clients/export_megaloc_onnx.py writes";

/// A loaded MegaLoc export whose signature has been checked; one per server, shared by all its
/// sessions (see [`OnnxModel`] for why inference is serialised).
#[derive(Debug)]
pub struct MegaLocModel {
    onnx: OnnxModel,
    input: String,
    output: String,
    /// The (width, height) it was exported for, if it says; else each frame's own aspect.
    export_size: Option<(u32, u32)>,
    /// Whether a frame of another aspect than the export's has been reported yet.
    warned_aspect: AtomicBool,
}

/// Checks the model's inputs and outputs against the contract; returns the input and output
/// names.
pub fn check_signature(
    inputs: &[TensorInfo],
    outputs: &[TensorInfo],
) -> Result<(String, String), String> {
    let [input] = inputs else {
        return Err(format!("it has {} inputs, not one", inputs.len()));
    };
    let [output] = outputs else {
        return Err(format!("it has {} outputs, not one", outputs.len()));
    };
    for t in [input, output] {
        if t.element != "f32" {
            return Err(format!("`{}` is {}, not float32", t.name, t.element));
        }
    }
    if input.dims.len() != 4 || !input.dims[1].admits(3) {
        return Err(format!("the input must be [B, 3, H, W], not {input}"));
    }
    // One keyframe at a time.
    if !input.dims[0].admits(1) || !output.dims.first().is_none_or(|d| d.admits(1)) {
        return Err(format!(
            "the batch must admit 1 image, not {input} -> {output}"
        ));
    }
    for (d, what) in [(&input.dims[3], "width"), (&input.dims[2], "height")] {
        if let Some(n) = d.fixed().filter(|&n| n <= 0 || n % PATCH as i64 != 0) {
            return Err(format!(
                "the input's {what} is fixed to {n}, not a multiple of {PATCH}"
            ));
        }
    }
    if output.dims.len() != 2 || !output.dims[1].admits(DESCRIPTOR_DIM as i64) {
        return Err(format!(
            "the output must be [B, {DESCRIPTOR_DIM}], not {output}"
        ));
    }
    Ok((input.name.clone(), output.name.clone()))
}

/// A frame of `width × height` at its own aspect with [`SHORT_SIDE`] pixels on its short side,
/// each side a multiple of [`PATCH`] (what MegaLoc itself rounds to).
pub fn aspect_size(width: u32, height: u32) -> (u32, u32) {
    let short = width.min(height).max(1) as f64;
    let side = |n: u32| {
        let patches = (n as f64 * SHORT_SIDE as f64 / short / PATCH as f64).round();
        patches.max(1.0) as u32 * PATCH
    };
    (side(width), side(height))
}

impl MegaLocModel {
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        Self::new(OnnxModel::load(path, provider)?)
    }

    /// Wraps a loaded model after checking it has MegaLoc's input and output.
    pub fn new(onnx: OnnxModel) -> Result<Self, RuntimeError> {
        let (input, output) = onnx.check_contract(check_signature, EXPECTED)?;
        let export_size = onnx.export_size(&input, 2, 3)?;
        if let Some((w, h)) = export_size.filter(|(w, h)| w % PATCH != 0 || h % PATCH != 0) {
            return Err(RuntimeError::Contract {
                path: onnx.path().to_owned(),
                problem: format!("it was exported for {w}x{h} input"),
                signature: onnx.signature(),
                expected: format!("sides that are multiples of {PATCH}"),
            });
        }
        Ok(Self {
            onnx,
            input,
            output,
            export_size,
            warned_aspect: AtomicBool::new(false),
        })
    }

    pub fn onnx(&self) -> &OnnxModel {
        &self.onnx
    }

    /// The (width, height) the model was exported for, if it says.
    pub fn export_size(&self) -> Option<(u32, u32)> {
        self.export_size
    }

    /// The input size a frame of `width × height` is resized to: the export's, or the frame's
    /// own aspect ([`aspect_size`]) for a model that takes any.
    pub fn input_size(&self, width: u32, height: u32) -> (u32, u32) {
        match self.export_size {
            Some(size) => {
                let (ew, eh) = size;
                let off = (width as f64 * eh as f64) / (height.max(1) as f64 * ew as f64);
                if (off - 1.0).abs() > 0.05 && !self.warned_aspect.swap(true, Ordering::Relaxed) {
                    tracing::warn!(
                        "{} was exported for {ew}x{eh} input; frames of {width}x{height} are \
                         squashed to it (re-export with clients/export_megaloc_onnx.py --width \
                         and --height at the frames' aspect)",
                        self.onnx.path().display()
                    );
                }
                size
            }
            None => aspect_size(width, height),
        }
    }

    /// `rgb` as the model's input at `size` (width, height): resized (bilinear),
    /// ImageNet-normalised, channels first.
    pub fn preprocess(&self, rgb: &RgbImage, size: (u32, u32)) -> Vec<f32> {
        let (w, h) = size;
        let resized = imageops::resize(rgb, w, h, imageops::FilterType::Triangle);
        let hw = (w * h) as usize;
        let mut out = vec![0.0f32; 3 * hw];
        for (i, p) in resized.pixels().enumerate() {
            for c in 0..3 {
                out[c * hw + i] = (p.0[c] as f32 / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
        out
    }

    /// The L2-normalised descriptor of each image (one batch).
    /// A model that takes any size gets the batch at its first image's aspect.
    pub fn describe_batch(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, RuntimeError> {
        let (fw, fh) = images.first().map_or((1, 1), |im| im.dimensions());
        let (w, h) = self.input_size(fw, fh);
        let mut data = Vec::with_capacity(images.len() * 3 * (w * h) as usize);
        for im in images {
            data.extend(self.preprocess(im, (w, h)));
        }
        let shape = vec![images.len(), 3, h as usize, w as usize];
        let out = self
            .onnx
            .run_f32(&self.input, TensorF32 { shape, data }, &[&self.output])?
            .pop()
            .expect("one output asked for");
        let fail = |reason: String| RuntimeError::Inference {
            path: self.onnx.path().to_owned(),
            reason,
        };
        if out.shape != [images.len(), DESCRIPTOR_DIM] {
            return Err(fail(format!(
                "`{}` came back as {:?}, not [{}, {DESCRIPTOR_DIM}]",
                self.output,
                out.shape,
                images.len()
            )));
        }
        out.data
            .chunks(DESCRIPTOR_DIM)
            .map(|d| {
                let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                if !n.is_finite() || n == 0.0 {
                    return Err(fail(format!("a descriptor of norm {n}")));
                }
                // The export normalises already; again here so that cosine similarity is a dot
                // product whatever the export did.
                Ok(d.iter().map(|v| v / n).collect())
            })
            .collect()
    }
}

/// MegaLoc as a [`PlaceDescriptor`] (a shared model, τ_sim 0.5).
#[derive(Clone, Debug)]
pub struct MegaLoc {
    model: Arc<MegaLocModel>,
    pub threshold: f32,
}

impl MegaLoc {
    pub fn new(model: Arc<MegaLocModel>) -> Self {
        Self {
            model,
            threshold: THRESHOLD,
        }
    }
}

impl PlaceDescriptor for MegaLoc {
    fn name(&self) -> &'static str {
        "megaloc"
    }

    fn describe(&self, rgb: &RgbImage) -> Result<Vec<f32>, String> {
        self.model
            .describe_batch(&[rgb])
            .map(|mut v| v.pop().expect("one image, one descriptor"))
            .map_err(|e| e.to_string())
    }

    fn threshold(&self) -> f32 {
        self.threshold
    }

    fn wants_full_resolution(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests;
