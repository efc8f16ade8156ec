//! `geogs config show`: the pipeline configuration a run would get (the preset for the camera
//! or frame size, with a `--pipeline-config` file laid over it), printed as the JSON that
//! `--pipeline-config`, `metrics.json` and the session log carry.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, Subcommand};

use geogs::geometry::PinholeIntrinsics;
use geogs::run::{effective_config, ConfigInput, Preset};

use super::{parse_size, read_pipeline_config};

#[derive(Subcommand)]
pub enum ConfigCommand {
    /// Print the effective pipeline configuration and working size.
    Show(ShowArgs),
}

#[derive(Args)]
pub struct ShowArgs {
    /// The preset, as `geogs run --preset`.
    #[arg(long, value_enum, default_value_t = Preset::Fast)]
    preset: Preset,
    /// A JSON object with any part of the configuration, laid over the preset's (as `geogs
    /// run --pipeline-config`); an unknown key is an error naming it.
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// The frames' size.
    #[arg(long, default_value = "640x480")]
    size: String,
    /// Monocular frames (no depth, no camera): the preset's monocular settings.
    #[arg(long)]
    monocular: bool,
}

pub fn config(cmd: ConfigCommand) -> Result<()> {
    let ConfigCommand::Show(a) = cmd;
    let (w, h) = parse_size(&a.size)?;
    let patch = a
        .pipeline_config
        .as_deref()
        .map(read_pipeline_config)
        .transpose()?;
    let input = if a.monocular {
        ConfigInput::FrameSize(w, h)
    } else {
        // A camera of that size; only the working size depends on it.
        let (fw, fh) = (w as f64, h as f64);
        ConfigInput::Camera(PinholeIntrinsics::new(fw, fw, fw / 2.0, fh / 2.0, w, h))
    };
    let (cfg, k) = effective_config(a.preset, input, patch.as_ref())?;
    let out = serde_json::json!({
        "preset": a.preset,
        "monocular": a.monocular,
        "frame_size": [w, h],
        "working_size": [k.width, k.height],
        "pipeline": cfg,
    });
    // A reader that stops early (`| head`) is not an error.
    let text = serde_json::to_string_pretty(&out)?;
    match writeln!(std::io::stdout().lock(), "{text}") {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => Ok(r?),
    }
}
