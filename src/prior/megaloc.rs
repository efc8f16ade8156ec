//! MegaLoc (Berton & Masone, "MegaLoc: One Retrieval to Place Them All", 2025) through ONNX
//! Runtime: the learned place descriptor of the paper's loop closure (§III-E), used instead of
//! the model-free [`GradientThumbnail`](crate::slam::place::GradientThumbnail) when
//! `--model megaloc=PATH.onnx` is given.
//!
//! The contract (what `clients/export_megaloc_onnx.py` writes and `scripts/make_test_megaloc.py`
//! imitates for the tests): one float32 input `[B, 3, H, W]`, RGB normalised with ImageNet's
//! mean and standard deviation, H and W multiples of 14 (DINOv2's patch); one float32 output
//! `[B, 8448]` (SALAD's 64 × 256 clusters plus a 256-d global token), L2-normalised.
//! Frames are resized to 322 × 322, MegaLoc's inference size, unless the export fixes another.

use std::path::Path;
use std::sync::Arc;

use ::image::{imageops, RgbImage};

use super::runtime::{Dim, ExecutionProvider, OnnxModel, RuntimeError, TensorF32, TensorInfo};
use crate::slam::place::PlaceDescriptor;

/// MegaLoc's descriptor size.
pub const DESCRIPTOR_DIM: usize = 8448;
/// DINOv2's patch size: input sides must be multiples of it.
pub const PATCH: u32 = 14;
/// The input side MegaLoc is evaluated at (its authors resize to 322 × 322 for inference).
pub const DEFAULT_SIDE: u32 = 322;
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
    /// The input's (width, height).
    size: (u32, u32),
}

/// Checks the model's inputs and outputs against the contract; returns the input and output
/// names and the input size to feed (the export's if fixed, else 322 × 322).
pub fn check_signature(
    inputs: &[TensorInfo],
    outputs: &[TensorInfo],
) -> Result<(String, String, (u32, u32)), String> {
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
    let side = |d: &Dim, what: &str| match d.fixed() {
        None => Ok(DEFAULT_SIDE),
        Some(n) if n > 0 && n % PATCH as i64 == 0 => Ok(n as u32),
        Some(n) => Err(format!(
            "the input's {what} is fixed to {n}, not a multiple of {PATCH}"
        )),
    };
    let size = (
        side(&input.dims[3], "width")?,
        side(&input.dims[2], "height")?,
    );
    if output.dims.len() != 2 || !output.dims[1].admits(DESCRIPTOR_DIM as i64) {
        return Err(format!(
            "the output must be [B, {DESCRIPTOR_DIM}], not {output}"
        ));
    }
    Ok((input.name.clone(), output.name.clone(), size))
}

impl MegaLocModel {
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, RuntimeError> {
        Self::new(OnnxModel::load(path, provider)?)
    }

    /// Wraps a loaded model after checking it has MegaLoc's input and output.
    pub fn new(onnx: OnnxModel) -> Result<Self, RuntimeError> {
        let (input, output, size) = onnx.check_contract(check_signature, EXPECTED)?;
        Ok(Self {
            onnx,
            input,
            output,
            size,
        })
    }

    pub fn onnx(&self) -> &OnnxModel {
        &self.onnx
    }

    /// The input size frames are resized to, (width, height).
    pub fn input_size(&self) -> (u32, u32) {
        self.size
    }

    /// `rgb` as the model's input: resized (bilinear) to the input size, ImageNet-normalised,
    /// channels first.
    pub fn preprocess(&self, rgb: &RgbImage) -> Vec<f32> {
        let (w, h) = self.size;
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
    pub fn describe_batch(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>, RuntimeError> {
        let (w, h) = self.size;
        let mut data = Vec::with_capacity(images.len() * 3 * (w * h) as usize);
        for im in images {
            data.extend(self.preprocess(im));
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
}

#[cfg(test)]
mod tests;
