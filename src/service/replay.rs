//! `geogs replay`: re-runs a session from its MCAP log (the `/geogs/frames` channel, exactly
//! as the server received them) with the session's preset and pipeline configuration, and
//! writes what `geogs run` writes. Works on logs cut short by a crash.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};

use crate::gpu::GpuContext;
use crate::run::{run_frames, Preset, RunReport, RunSetup};
use crate::slam::pipeline::ConfigPatch;

use super::frames::decode_frame;
use super::recorder::read_frames;

/// What a replay found in the log, besides the run's report.
pub struct Replay {
    pub frames_in_log: usize,
    /// False when the log had no summary (the server was killed).
    pub log_complete: bool,
    pub report: RunReport,
}

pub fn replay(
    ctx: Arc<GpuContext>,
    log: &Path,
    out: &Path,
    progress: &dyn crate::run::Progress,
) -> Result<Replay> {
    let l = read_frames(log)?;
    if l.session["prior"]
        .as_str()
        .is_some_and(|p| p != "depth_sensor")
    {
        anyhow::bail!(
            "{} is a monocular session's log (prior {}); replay re-runs RGB-D sessions only",
            log.display(),
            l.session["prior"]
        );
    }
    let preset: Preset = serde_json::from_value(l.session["preset"].clone())
        .context("the log's /geogs/session record has no valid preset")?;
    let config: Option<ConfigPatch> = serde_json::from_value(l.session["pipeline_config"].clone())
        .context("the log's pipeline configuration does not parse")?;
    let from_session: Option<crate::geometry::PinholeIntrinsics> =
        serde_json::from_value(l.session["intrinsics"].clone()).unwrap_or(None);
    let first = l.frames.first().context("the log holds no frames")?;
    let k0 = first
        .intrinsics
        .as_ref()
        .map(super::grpc::intrinsics_from_proto)
        .or(from_session)
        .context("neither the session nor its first frame has intrinsics")?;
    let (mut cfg, k) = preset.configure(&k0);
    if let Some(c) = config {
        cfg = c
            .apply(&cfg)
            .context("the log's pipeline configuration does not apply to its preset's")?;
    }
    let n = l.frames.len();
    let frames = l.frames.into_iter().map(|f| {
        let seq = f.sequence;
        let d =
            decode_frame(f, u64::MAX, None).with_context(|| format!("frame {seq} in the log"))?;
        anyhow::Ok(d.input)
    });
    let report = run_frames(
        ctx,
        RunSetup::depth(cfg, k, preset),
        frames,
        &[],
        out,
        progress,
    )?;
    Ok(Replay {
        frames_in_log: n,
        log_complete: l.complete,
        report,
    })
}
