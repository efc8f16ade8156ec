//! LPIPS (Zhang et al. 2018), the perceptual distance papers report beside PSNR and SSIM,
//! computed by an ONNX export of the `lpips` package's network (AlexNet + its linear layers,
//! version 0.1) through ONNX Runtime like the priors: `clients/export_lpips_onnx.py` writes it.
//!
//! Contract (what the export script writes): inputs `image0`, `image1`, f32 `[N, 3, H, W]`
//! with colours in [0, 1] (the graph maps them to [-1, 1], the package's `normalize=True`),
//! output `lpips`, f32 `[N]`. Lower is closer; identical images give 0.

use std::path::{Path, PathBuf};

use ::image::RgbImage;

use crate::prior::runtime::{ExecutionProvider, OnnxModel, RuntimeError, TensorF32};

/// The input and output names of the contract.
pub const INPUTS: [&str; 2] = ["image0", "image1"];
pub const OUTPUT: &str = "lpips";

#[derive(Debug, thiserror::Error)]
pub enum LpipsError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error("LPIPS compares images of one size, these are {0}x{1} and {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
    #[error("LPIPS of {} gave {count} values for one pair", .path.display())]
    Output { count: usize, path: PathBuf },
}

/// A loaded LPIPS export.
#[derive(Debug)]
pub struct Lpips {
    model: OnnxModel,
}

impl Lpips {
    /// Loads `path` and checks its inputs and output against the contract.
    pub fn load(path: &Path, provider: ExecutionProvider) -> Result<Self, LpipsError> {
        let model = OnnxModel::load(path, provider)?;
        model.check_contract(
            |inputs, outputs| {
                for name in INPUTS {
                    let t = inputs
                        .iter()
                        .find(|t| t.name == name)
                        .ok_or_else(|| format!("it has no input `{name}`"))?;
                    if t.element != "f32" || t.dims.len() != 4 || !t.dims[1].admits(3) {
                        return Err(format!("`{name}` is {t}"));
                    }
                }
                let out = outputs
                    .iter()
                    .find(|t| t.name == OUTPUT)
                    .ok_or_else(|| format!("it has no output `{OUTPUT}`"))?;
                if out.element != "f32" || out.dims.len() != 1 {
                    return Err(format!("`{OUTPUT}` is {out}"));
                }
                Ok(())
            },
            "image0, image1: f32[N, 3, H, W] in [0, 1] and lpips: f32[N], as \
             clients/export_lpips_onnx.py exports it",
        )?;
        Ok(Self { model })
    }

    pub fn path(&self) -> &Path {
        self.model.path()
    }

    /// What the export says its backbone is (`lpips_backbone` metadata), for reports: a
    /// randomly initialised one computes the graph but not the perceptual figure.
    pub fn backbone(&self) -> Option<&str> {
        self.model.metadata("lpips_backbone")
    }

    /// The export's fixed image size, if it has one (any size otherwise).
    fn fixed_size(&self) -> Option<(i64, i64)> {
        let t = self.model.input(INPUTS[0])?;
        Some((t.dims[3].fixed()?, t.dims[2].fixed()?))
    }

    /// The LPIPS distance between two images of one size.
    pub fn distance(&self, a: &RgbImage, b: &RgbImage) -> Result<f64, LpipsError> {
        if a.dimensions() != b.dimensions() {
            let ((aw, ah), (bw, bh)) = (a.dimensions(), b.dimensions());
            return Err(LpipsError::SizeMismatch(aw, ah, bw, bh));
        }
        if let Some((w, h)) = self.fixed_size() {
            if (w, h) != (a.width() as i64, a.height() as i64) {
                return Err(RuntimeError::Contract {
                    path: self.path().to_owned(),
                    problem: format!(
                        "it was exported for {w}x{h} images, these are {}x{}",
                        a.width(),
                        a.height()
                    ),
                    signature: self.model.signature(),
                    expected: "dynamic H and W (export with clients/export_lpips_onnx.py)".into(),
                }
                .into());
            }
        }
        let out = self
            .model
            .run_f32_inputs(vec![(INPUTS[0], nchw(a)), (INPUTS[1], nchw(b))], &[OUTPUT])?;
        match out[0].data.as_slice() {
            [d] => Ok(*d as f64),
            v => Err(LpipsError::Output {
                count: v.len(),
                path: self.path().to_owned(),
            }),
        }
    }
}

/// An 8-bit image as f32 `[1, 3, H, W]` in [0, 1].
fn nchw(img: &RgbImage) -> TensorF32 {
    let (w, h) = img.dimensions();
    let hw = (w * h) as usize;
    let mut data = vec![0f32; 3 * hw];
    for (p, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * hw + p] = px[c] as f32 / 255.0;
        }
    }
    TensorF32 {
        shape: vec![1, 3, h as usize, w as usize],
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixtures() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lpips")
    }

    /// The committed test model, or `None` (a recorded skip) without ONNX Runtime.
    fn model() -> Option<Lpips> {
        if let Err(e) = crate::prior::runtime::init() {
            crate::prior::test_models::skip(&e.to_string());
            return None;
        }
        let path = fixtures().join("lpips_alex_random.onnx");
        Some(Lpips::load(&path, ExecutionProvider::Cpu).expect("the test model loads"))
    }

    fn image(name: &str) -> RgbImage {
        ::image::open(fixtures().join(name)).unwrap().to_rgb8()
    }

    /// The golden values are the `lpips` package's own (`normalize=True`) on the same network
    /// and images (scripts/make_test_lpips.sh): geogs's preprocessing and ONNX Runtime must
    /// give them within the 1e-4.
    #[test]
    fn equals_the_lpips_package_on_the_golden_pairs() {
        let Some(lpips) = model() else { return };
        let golden: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fixtures().join("golden.json")).unwrap())
                .unwrap();
        let pairs = golden["pairs"].as_array().unwrap();
        assert!(pairs.len() >= 3);
        let mut distinct = 0;
        for p in pairs {
            let (a, b) = (p["image0"].as_str().unwrap(), p["image1"].as_str().unwrap());
            let want = p["lpips"].as_f64().unwrap();
            let got = lpips.distance(&image(a), &image(b)).unwrap();
            eprintln!("{a} | {b}: geogs {got:.9}, lpips package {want:.9}");
            assert!(
                (got - want).abs() < 1e-4,
                "{a} | {b}: geogs {got:.8} vs lpips package {want:.8}"
            );
            if a == b {
                assert!(got.abs() < 1e-7, "an image is at 0 from itself: {got}");
            } else {
                distinct += 1;
                assert!(got > 1e-3, "{a} | {b}: {got}");
            }
        }
        assert!(distinct >= 3);
        assert!(lpips.backbone().unwrap().contains("random"));
    }

    #[test]
    fn images_of_two_sizes_are_refused() {
        let Some(lpips) = model() else { return };
        let a = image("frame00.png");
        let b = ::image::imageops::crop_imm(&a, 0, 0, 64, 48).to_image();
        let e = lpips.distance(&a, &b).unwrap_err();
        assert!(
            matches!(e, LpipsError::SizeMismatch(128, 96, 64, 48)),
            "{e}"
        );
    }

    #[test]
    fn a_model_of_another_contract_is_refused_with_what_it_should_be() {
        let dir = tempfile::tempdir().unwrap();
        let Some(path) = crate::prior::test_models::build(
            "make_test_megaloc.py",
            dir.path(),
            "megaloc.onnx",
            &[],
        ) else {
            return;
        };
        let e = Lpips::load(&path, ExecutionProvider::Cpu)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("image0") && e.contains("export_lpips_onnx.py"),
            "{e}"
        );
    }
}
