//! The subcommands of the `geogs` binary, by area; each is a thin shell over the library.

pub mod config;
pub mod eval;
pub mod pipeline;
pub mod prior;
pub mod progress;
pub mod service;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use geogs::dataset::{DatasetKind, OpenOptions};

/// The frames a command reads: a dataset, every K-th frame, at most N (`run`, `demo`, `stream`).
#[derive(clap::Args)]
pub struct DatasetArgs {
    /// Dataset path, optionally prefixed `tum:`, `replica:`, `icl:` or `folder:` (default: the
    /// embedded 60-frame ICL-NUIM sample).
    pub dataset: Option<String>,
    /// Use every K-th frame.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Use at most N frames (after --stride).
    #[arg(long)]
    pub limit: Option<usize>,
}

impl DatasetArgs {
    /// The dataset's path and its frames.
    pub fn open(self) -> Result<(PathBuf, geogs::dataset::SequenceDataset)> {
        open_spec(self.dataset, self.stride, self.limit)
    }
}

/// A `--model NAME=PATH` value (`geogs serve`, `run`, `bench place`): which learned model, and
/// its ONNX file. Each command says which kinds it takes.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelSpec {
    Vggt(PathBuf),
    Megaloc(PathBuf),
}

impl std::str::FromStr for ModelSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (name, path) = s.split_once('=').ok_or_else(|| {
            format!("{s:?}: expected NAME=PATH (vggt=PATH.onnx or megaloc=PATH.onnx)")
        })?;
        if path.is_empty() {
            return Err(format!("{s:?}: the model's path is empty"));
        }
        match name {
            "vggt" => Ok(Self::Vggt(path.into())),
            "megaloc" => Ok(Self::Megaloc(path.into())),
            _ => Err(format!(
                "unknown model {name:?}: expected vggt=PATH.onnx or megaloc=PATH.onnx"
            )),
        }
    }
}

impl std::fmt::Display for ModelSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Vggt(p) => write!(f, "vggt={}", p.display()),
            Self::Megaloc(p) => write!(f, "megaloc={}", p.display()),
        }
    }
}

/// A `--pipeline-config` file: a JSON object with any part of a
/// `slam::pipeline::PipelineConfig`, laid over the preset's.
pub fn read_pipeline_config(path: &Path) -> Result<geogs::slam::pipeline::ConfigPatch> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    geogs::slam::pipeline::ConfigPatch::from_json(&text)
        .with_context(|| format!("--pipeline-config {}", path.display()))
}

pub fn parse_size(s: &str) -> Result<(u32, u32)> {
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

/// Opens a dataset named like `geogs run`'s argument (default: the embedded sample).
pub fn open_spec(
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

#[cfg(test)]
mod model_spec_tests {
    use super::ModelSpec;

    #[test]
    fn model_specs_parse_or_name_what_is_wrong() {
        assert_eq!("vggt=a.onnx".parse(), Ok(ModelSpec::Vggt("a.onnx".into())));
        assert_eq!(
            "megaloc=m/b.onnx".parse(),
            Ok(ModelSpec::Megaloc("m/b.onnx".into()))
        );
        assert_eq!(ModelSpec::Vggt("a.onnx".into()).to_string(), "vggt=a.onnx");
        for bad in ["vggt", "vggt=", "dino=x.onnx", ""] {
            let e = bad.parse::<ModelSpec>().unwrap_err();
            assert!(e.contains("vggt=") || e.contains("empty"), "{bad}: {e}");
        }
    }
}
