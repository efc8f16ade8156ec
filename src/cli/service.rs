//! `geogs serve` and `geogs stream`: the reconstruction server and its Rust client.

use std::path::PathBuf;

use anyhow::Context;
use geogs::service::client::StreamEvent;

use super::{read_pipeline_config, DatasetArgs, ModelSpec};

#[derive(clap::Args)]
pub struct ServeArgs {
    /// gRPC listen address.
    #[arg(long, default_value = "127.0.0.1:50051")]
    grpc: std::net::SocketAddr,
    /// REST listen address (sessions, trajectories, renders, map.ply, log.mcap; see README):
    /// its own port, or `same` to share the gRPC port. Without it, no REST.
    #[arg(long)]
    http: Option<geogs::service::server::HttpListen>,
    /// Server API key: creating and listing sessions need it (`Authorization: Bearer KEY` over
    /// HTTP and as gRPC metadata), and it opens every session as its token does. Without one
    /// the server is open to whoever reaches it: keep it on loopback (the default addresses).
    #[arg(long, env = "GEOGS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Largest REST render, pixels (larger: 413).
    #[arg(long, default_value_t = defaults().max_render_pixels)]
    max_render_pixels: u64,
    /// REST renders in flight at once, server-wide (more: 429).
    #[arg(long, default_value_t = defaults().max_concurrent_renders)]
    max_concurrent_renders: usize,
    /// Directory for the sessions' outputs (one folder per session).
    #[arg(long, default_value_os_t = defaults().data_dir)]
    data_dir: PathBuf,
    /// Sessions open at once (more: RESOURCE_EXHAUSTED; /readyz answers 503 at the limit).
    #[arg(long, default_value_t = defaults().max_sessions)]
    max_sessions: usize,
    /// Largest frame message, bytes.
    #[arg(long, default_value_t = defaults().max_frame_bytes)]
    max_frame_bytes: usize,
    /// Largest image, pixels.
    #[arg(long, default_value_t = defaults().max_frame_pixels)]
    max_frame_pixels: u64,
    /// Largest map per session; a full map stops growing while tracking goes on.
    #[arg(long, default_value_t = defaults().max_gaussians)]
    max_gaussians: u64,
    /// Seconds without frames before a session is closed.
    #[arg(long, default_value_t = defaults().idle_timeout.as_secs())]
    idle_timeout_s: u64,
    /// Seconds before a session that never received a frame is closed (frees its slot).
    #[arg(long, default_value_t = defaults().unused_timeout.as_secs())]
    unused_timeout_s: u64,
    /// Seconds a finished session stays in memory (listed, GetSession) after it closed or
    /// failed; its folder stays on disk.
    #[arg(long, default_value_t = defaults().closed_retention.as_secs())]
    closed_retention_s: u64,
    /// Delete session folders (log, trajectory, map) untouched for this many days, checked at
    /// start and hourly; open sessions are never touched. Default: keep them forever.
    #[arg(long)]
    retain_days: Option<f64>,
    /// Frames a session may have queued for its worker.
    #[arg(long, default_value_t = defaults().queue_capacity)]
    queue: usize,
    /// JSON pipeline configuration laid over each session's preset configuration (any part
    /// of a `slam::pipeline::PipelineConfig`, as `geogs run`).
    #[arg(long)]
    pipeline_config: Option<PathBuf>,
    /// A model loaded once and shared by every session, as NAME=PATH; `vggt=MODEL.onnx`
    /// enables monocular sessions (PRIOR_VGGT), `megaloc=MODEL.onnx` recognises places for
    /// loop closure (instead of the model-free descriptor). Repeatable.
    #[arg(long = "model", value_name = "NAME=PATH")]
    models: Vec<ModelSpec>,
    /// Evaluation only: offer monocular sessions on the reference prior (PRIOR_REFERENCE)
    /// made from this dataset's reference depth and poses, as `geogs run --prior reference`
    /// (session frame i is its frame i: stream the same dataset, `geogs stream
    /// --reference-prior`).
    #[arg(long, value_name = "DATASET")]
    reference_prior: Option<String>,
    /// The reference prior's degradation, as after `--prior reference:` of `geogs run`
    /// (`scale=S,trans=M,rot_deg=D,depth=F,seed=N`; empty: its defaults).
    #[arg(long, default_value = "", requires = "reference_prior")]
    reference_prior_params: String,
    /// ONNX Runtime execution provider for the models (a provider the library lacks is an
    /// error, never a silent fallback).
    #[arg(long, value_enum, default_value_t = geogs::prior::runtime::ExecutionProvider::Cpu)]
    ort_provider: geogs::prior::runtime::ExecutionProvider,
    /// After SIGTERM/Ctrl-C: seconds open streams may go on before they end with UNAVAILABLE
    /// (health is NOT_SERVING and new sessions are refused at once), and sessions may go on
    /// optimising; at this deadline their optimisation is cut short, every session is finished
    /// as it stands (marked finishable when cut) and the process exits.
    #[arg(long, default_value_t = geogs::service::DEFAULT_DRAIN_TIMEOUT.as_secs_f64(), value_parser = drain_seconds)]
    drain_timeout_s: f64,
    /// Seconds a connection may take to send a request's headers (HTTP/1.1) or its preface
    /// (HTTP/2, gRPC) after it connects; then it is closed. Both listeners.
    #[arg(long, default_value_t = defaults().connections.header_timeout.as_secs_f64(), value_parser = timeout_seconds)]
    header_timeout_s: f64,
    /// Seconds a connection may stay open with no request in flight; then it is shut down
    /// gracefully (HTTP/2 GOAWAY; clients reconnect). Both listeners.
    #[arg(long, default_value_t = defaults().connections.idle_timeout.as_secs_f64(), value_parser = timeout_seconds)]
    idle_connection_timeout_s: f64,
    /// Connections open at once, both listeners together each counting their own (more are
    /// closed at accept). Lowered at start to fit the process's open-file limit.
    #[arg(long, default_value_t = defaults().connections.max_connections)]
    max_connections: usize,
    /// Sessions one client (its API key, else its address) may create per second on average;
    /// more: RESOURCE_EXHAUSTED / 429. 0: no limit.
    #[arg(long, default_value_t = default_create_rate().0, value_parser = rate_per_second)]
    create_rate: f64,
    /// Sessions one client may create at once before `--create-rate` applies.
    #[arg(long, default_value_t = default_create_rate().1)]
    create_burst: u32,
    /// Seconds a frame stream may take to send its first (`open`) message; then it ends with
    /// DEADLINE_EXCEEDED.
    #[arg(long, default_value_t = defaults().open_timeout.as_secs_f64(), value_parser = timeout_seconds)]
    open_timeout_s: f64,
}

/// The flags' defaults are the library's (`ServiceConfig::default`), written once there.
fn defaults() -> geogs::service::ServiceConfig {
    Default::default()
}

fn default_create_rate() -> (f64, u32) {
    defaults().create_rate.unwrap_or((0.0, 1))
}

/// A number of seconds in `lo..=hi`: `inf`, `nan` and absurd values are a usage error, not a
/// panic at start (issue 36: `--drain-timeout-s inf` exited 101) or a silent 0.
fn seconds_in(text: &str, lo: f64, hi: f64) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if !v.is_finite() || !(lo..=hi).contains(&v) {
        return Err(format!("{v} s: give a number of seconds from {lo} to {hi}"));
    }
    Ok(v)
}

/// Drains longer than an hour would outlive any orchestrator's grace period.
fn drain_seconds(text: &str) -> Result<f64, String> {
    seconds_in(text, 0.0, 3600.0)
}

/// Connection and stream timeouts: at least 0.1 s (0 would close every connection), at most
/// a day.
fn timeout_seconds(text: &str) -> Result<f64, String> {
    seconds_in(text, 0.1, 86_400.0)
}

fn rate_per_second(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a number"))?;
    if !v.is_finite() || !(0.0..=1e6).contains(&v) {
        return Err(format!(
            "{v}: give a rate from 0 (no limit) to 1e6 per second"
        ));
    }
    Ok(v)
}

/// `wanted` connections, or fewer when the process may not open that many files: a quarter
/// of the limit stays for session logs, outputs, the GPU and the listeners.
fn connections_within_open_files(wanted: usize) -> usize {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: getrlimit writes the struct it is given and nothing else.
        if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) } == 0
            && lim.rlim_cur != libc::RLIM_INFINITY
        {
            let fit = (lim.rlim_cur as usize).saturating_sub(64) * 3 / 4;
            if fit < wanted {
                let fit = fit.max(8);
                tracing::warn!(
                    wanted,
                    open_file_limit = lim.rlim_cur,
                    max_connections = fit,
                    "--max-connections lowered to fit the open-file limit (raise `ulimit -n`)"
                );
                return fit;
            }
        }
    }
    wanted
}

#[derive(clap::Args)]
pub struct StreamArgs {
    #[command(flatten)]
    frames: DatasetArgs,
    /// Server URL.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Frames per second (default: as fast as the server acknowledges).
    #[arg(long)]
    rate: Option<f64>,
    /// The session's preset: `fast` or `paper`.
    #[arg(long, value_enum, default_value_t = geogs::run::Preset::Fast)]
    preset: geogs::run::Preset,
    /// A label for the session, shown in listings and logs.
    #[arg(long)]
    name: Option<String>,
    /// Leave the session open at the end.
    #[arg(long)]
    no_close: bool,
    /// JSON lines instead of text: one per frame (its `latency_ms` from when it was due or
    /// sent to its answer, `mapping_lag`, …), then one summary object (with `session_id`,
    /// `answered_fps`, latency percentiles, mapping lag, `keyframes_skipped`).
    #[arg(long)]
    json: bool,
    /// RGB-D sessions: what happens when mapping falls `--max-pending-keyframes` behind
    /// tracking (default: the server's, skip-keyframes).
    #[arg(long, value_enum)]
    overload: Option<geogs::slam::live::Overload>,
    /// Keyframes tracked but not yet mapped before `--overload` applies (0: the server's, 2).
    #[arg(long, default_value_t = 0)]
    max_pending_keyframes: u32,
    /// `--overload skip-keyframes`: keyframes held for mapping at most (0: the server's, 4).
    #[arg(long, default_value_t = 0)]
    max_held_keyframes: u32,
    /// The server's API key, if it has one.
    #[arg(long, env = "GEOGS_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Put the session's token (a secret: it opens the session's data) into the `--json`
    /// summary, e.g. to fetch its renders over REST afterwards.
    #[arg(long, requires = "json")]
    show_token: bool,
    /// A monocular session on the server's VGGT model (`geogs serve --model vggt=…`): images
    /// only, without the dataset's depth and intrinsics.
    #[arg(long)]
    monocular: bool,
    /// A monocular session on the server's reference prior (evaluation: `geogs serve
    /// --reference-prior` of this same dataset): images only.
    #[arg(long, conflicts_with = "monocular")]
    reference_prior: bool,
}

impl ServeArgs {
    /// `--reference-prior`: the dataset opened and the parameters parsed (errors name the flag).
    fn reference_prior(
        &self,
    ) -> anyhow::Result<Option<geogs::service::session::ReferencePriorSource>> {
        let Some(spec) = &self.reference_prior else {
            return Ok(None);
        };
        let params: geogs::prior::reference::ReferenceParams = self
            .reference_prior_params
            .parse()
            .map_err(|e| anyhow::anyhow!("--reference-prior-params: {e}"))?;
        let (_, ds) = super::open_spec(Some(spec.clone()), 1, None).context("--reference-prior")?;
        let dataset: std::sync::Arc<dyn geogs::dataset::Dataset + Send + Sync> =
            std::sync::Arc::new(ds);
        // The same checks a session's prior makes, now rather than at its first frame.
        geogs::prior::reference::DatasetReference::new(dataset.clone())
            .map_err(|e| anyhow::anyhow!("--reference-prior: {e}"))?;
        Ok(Some(geogs::service::session::ReferencePriorSource {
            dataset,
            params,
        }))
    }

    /// The server's configuration from the flags (`--max-connections` lowered to fit the
    /// open-file limit).
    fn service_config(
        &self,
        vggt: Option<std::sync::Arc<geogs::prior::vggt::VggtModel>>,
        megaloc: Option<std::sync::Arc<geogs::prior::megaloc::MegaLocModel>>,
    ) -> anyhow::Result<geogs::service::ServiceConfig> {
        let connections = geogs::service::conn::ConnectionLimits {
            header_timeout: std::time::Duration::from_secs_f64(self.header_timeout_s),
            idle_timeout: std::time::Duration::from_secs_f64(self.idle_connection_timeout_s),
            max_connections: connections_within_open_files(self.max_connections.max(1)),
        };
        if let Some(d) = self.retain_days {
            anyhow::ensure!(
                d.is_finite() && d > 0.0,
                "--retain-days must be a positive number of days, got {d}"
            );
        }
        Ok(geogs::service::ServiceConfig {
            data_dir: self.data_dir.clone(),
            max_sessions: self.max_sessions,
            max_frame_bytes: self.max_frame_bytes,
            max_frame_pixels: self.max_frame_pixels,
            max_gaussians: self.max_gaussians,
            idle_timeout: std::time::Duration::from_secs(self.idle_timeout_s),
            unused_timeout: std::time::Duration::from_secs(self.unused_timeout_s),
            closed_retention: std::time::Duration::from_secs(self.closed_retention_s),
            retain: self
                .retain_days
                .map(|d| std::time::Duration::from_secs_f64(d * 86_400.0)),
            queue_capacity: self.queue,
            pipeline_override: self
                .pipeline_config
                .as_deref()
                .map(read_pipeline_config)
                .transpose()?,
            vggt,
            reference_prior: self.reference_prior()?,
            megaloc,
            api_key: self.api_key.clone().filter(|k| !k.is_empty()),
            max_render_pixels: self.max_render_pixels,
            max_concurrent_renders: self.max_concurrent_renders,
            connections,
            create_rate: (self.create_rate > 0.0)
                .then_some((self.create_rate, self.create_burst.max(1))),
            open_timeout: std::time::Duration::from_secs_f64(self.open_timeout_s),
        })
    }
}

pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let (mut vggt, mut megaloc) = (None, None);
    for m in &args.models {
        match m {
            ModelSpec::Vggt(path) => {
                let model = geogs::prior::vggt::VggtModel::load(path, args.ort_provider)
                    .with_context(|| format!("--model {m}"))?;
                vggt = Some(std::sync::Arc::new(model));
            }
            ModelSpec::Megaloc(path) => {
                let model = geogs::prior::megaloc::MegaLocModel::load(path, args.ort_provider)
                    .with_context(|| format!("--model {m}"))?;
                megaloc = Some(std::sync::Arc::new(model));
            }
        }
    }
    let cfg = args.service_config(vggt, megaloc)?;
    let ctx = geogs::gpu::GpuContext::new(&Default::default())?;
    // Before listening: a new server's first frame would otherwise wait for every kernel's
    // first compile.
    let t0 = std::time::Instant::now();
    let (_, kernels) = geogs::slam::warm_up::warm_up(&ctx).context("warming up the GPU kernels")?;
    tracing::info!(
        kernels,
        ms = t0.elapsed().as_secs_f64() * 1e3,
        "GPU kernels compiled"
    );
    if cfg.api_key.is_none() {
        eprintln!(
            "warning: no --api-key (or GEOGS_API_KEY): anyone who reaches this server can create \
             and list sessions; keep it on loopback or set a key"
        );
    }
    std::fs::create_dir_all(&cfg.data_dir)?;
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let manager = geogs::service::SessionManager::new(ctx, cfg);
        let found = manager.recover();
        if found > 0 {
            tracing::info!(sessions = found, "earlier sessions found in the data directory");
        }
        let http = args
            .http
            .unwrap_or(geogs::service::server::HttpListen::Off);
        let listeners = geogs::service::server::Listeners::bind(args.grpc, http).await?;
        // Lines on stdout that scripts and tests wait for.
        println!("geogs serve: gRPC on {}", listeners.grpc_addr);
        if let Some(a) = listeners.http_addr {
            println!("geogs serve: HTTP on {a}");
        }
        let drain_s = args.drain_timeout_s;
        let shutdown = async move {
            geogs::service::server::stop_signal().await;
            eprintln!(
                "geogs serve: draining (within {drain_s} s open streams end and optimisation is cut short, then every session is finished as it stands)"
            );
        };
        let drain = std::time::Duration::from_secs_f64(args.drain_timeout_s);
        listeners.serve(manager, shutdown, drain).await?;
        anyhow::Ok(())
    })
}

/// The `p`-th percentile of `values` (nearest rank; NaN when empty).
fn percentile(values: &[f64], p: f64) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let rank = ((p / 100.0) * v.len() as f64).ceil() as usize;
    v[rank.clamp(1, v.len()) - 1]
}

/// One line per frame result, as `geogs stream` prints them.
fn result_line(r: &geogs::service::proto::FrameResult) -> String {
    let p = r.pose.unwrap_or_default();
    let revised = r
        .keyframes_updated
        .as_ref()
        .map_or(0, |u| u.keyframes.len());
    format!(
        "frame {:4} t {:.3}  pos [{:+.4} {:+.4} {:+.4}]  {}{}  gaussians {}  queue {}  {:.0} ms  mapping lag {}{}",
        r.sequence,
        r.timestamp,
        p.tx,
        p.ty,
        p.tz,
        r.tracking,
        if r.keyframe { "  KEYFRAME" } else { "" },
        r.gaussians,
        r.queue_depth,
        r.processing_ms,
        r.mapping_lag,
        if revised > 0 {
            format!("  {revised} keyframes revised")
        } else {
            String::new()
        }
    )
}

pub fn stream(args: StreamArgs) -> anyhow::Result<()> {
    let (_, ds) = args.frames.open()?;
    let opts = geogs::service::client::StreamOptions {
        rate: args.rate,
        preset: args.preset,
        name: args.name.unwrap_or_default(),
        close: !args.no_close,
        api_key: args.api_key.filter(|k| !k.is_empty()),
        monocular: args.monocular,
        reference_prior: args.reference_prior,
        overload: args.overload,
        max_pending_keyframes: args.max_pending_keyframes,
        max_held_keyframes: args.max_held_keyframes,
        ..Default::default()
    };
    let rt = tokio::runtime::Runtime::new()?;
    let (json, show_token) = (args.json, args.show_token);
    let total = geogs::dataset::Dataset::len(&ds);
    let progress = super::progress::TerminalProgress::unless(json, "stream");
    let mut keyframes = 0;
    let summary = rt.block_on(geogs::service::client::stream_dataset(
        &args.server,
        std::sync::Arc::new(ds),
        &opts,
        |event| match event {
            StreamEvent::Result(r) => {
                progress.stream_result(r, total, &mut keyframes);
                if !json {
                    progress.println(&result_line(r));
                }
            }
            StreamEvent::Closing => {
                progress.waiting("closing the session (the server's final adjustment)")
            }
        },
    ))?;
    drop(progress);
    let fps = summary.results.len() as f64 / summary.streaming_s.max(1e-9);
    if json {
        for (r, ms) in summary.results.iter().zip(&summary.latency_ms) {
            let line = serde_json::json!({
                "sequence": r.sequence,
                "index": r.index,
                "latency_ms": ms,
                "keyframe": r.keyframe,
                "tracking": r.tracking,
                "mapping_lag": r.mapping_lag,
                "keyframes_held": r.keyframes_held,
                "keyframes_revised": r.keyframes_updated.as_ref().map_or(0, |u| u.keyframes.len()),
                "processing_ms": r.processing_ms,
            });
            println!("{line}");
        }
        let lags: Vec<f64> = summary
            .results
            .iter()
            .map(|r| r.mapping_lag as f64)
            .collect();
        let mut v = serde_json::json!({
            "session_id": summary.session_id,
            "frames": summary.results.len(),
            "keyframes": summary.results.iter().filter(|r| r.keyframe).count(),
            "streaming_s": summary.streaming_s,
            "wall_s": summary.wall_s,
            "close_s": summary.wall_s - summary.streaming_s,
            "fps": fps,
            "answered_fps": fps,
            "latency_ms_p50": percentile(&summary.latency_ms, 50.0),
            "latency_ms_p95": percentile(&summary.latency_ms, 95.0),
            "latency_ms_p99": percentile(&summary.latency_ms, 99.0),
            "latency_ms_max": percentile(&summary.latency_ms, 100.0),
            "mapping_lag_max": lags.iter().copied().fold(0.0, f64::max),
            "mapping_lag_mean": lags.iter().sum::<f64>() / lags.len().max(1) as f64,
            "keyframes_skipped": summary.results.last().map_or(0, |r| r.keyframes_skipped),
            "keyframes_held_max": summary.results.iter().map(|r| r.keyframes_held).max().unwrap_or(0),
            // Keyframes the session has after close (held keyframes mapped late included;
            // `keyframes` counts the results that said so when answered).
            "keyframes_final": summary.session.keyframes,
            "gaussians": summary.session.gaussians,
            // Per keyframe, and the mapping slices' device time in total (proto Stages).
            "stages": summary.session.stages.as_ref().map(|t| serde_json::json!({
                "tracking_ms": t.tracking_ms,
                "keyframe_selection_ms": t.keyframe_selection_ms,
                "map_expansion_ms": t.map_expansion_ms,
                "joint_optimization_ms": t.joint_optimization_ms,
                "prior_ms": t.prior_ms,
                "final_adjustment_ms": t.final_adjustment_ms,
                "loop_detection_ms": t.loop_detection_ms,
                "pose_graph_ms": t.pose_graph_ms,
                "global_adjustment_ms": t.global_adjustment_ms,
                "mapping_device_ms": t.mapping_device_ms,
                "mapping_wait_ms": t.mapping_wait_ms,
            })),
            "log_path": summary.session.log_path,
        });
        if show_token {
            v["session_token"] = summary.session_token.clone().into();
        }
        println!("{v}");
    } else {
        println!(
            "session {}: {} frames, {} keyframes, {:.2} frames/s, latency p50 {:.0} ms p95 {:.0} ms; outputs on the server under {}",
            summary.session_id,
            summary.results.len(),
            summary.results.iter().filter(|r| r.keyframe).count(),
            fps,
            percentile(&summary.latency_ms, 50.0),
            percentile(&summary.latency_ms, 95.0),
            std::path::Path::new(&summary.session.log_path)
                .parent()
                .map(|p| p.display().to_string())
                .unwrap_or_default()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Serve {
        #[command(flatten)]
        args: ServeArgs,
    }

    /// `geogs serve` without flags configures the server as `ServiceConfig::default()`: the
    /// flags take their defaults from it, so no default is written twice.
    #[test]
    fn serve_flags_default_to_the_service_config() {
        let args = Serve::try_parse_from(["serve"]).unwrap().args;
        let want = geogs::service::ServiceConfig::default();
        assert_eq!(args.max_connections, want.connections.max_connections);
        let mut got = args.service_config(None, None).unwrap();
        // Lowered to the open-file limit where that is smaller; checked above.
        got.connections.max_connections = want.connections.max_connections;
        if std::env::var_os("GEOGS_API_KEY").is_some() {
            got.api_key = None;
        }
        assert_eq!(format!("{got:?}"), format!("{want:?}"));
    }
}
