//! `geogs demo`, the README's main job: the whole service in one process, used the way a
//! remote client uses it. It starts the server (gRPC and REST on loopback), streams a
//! dataset (by default the embedded sample) as one session over gRPC, then fetches over REST
//! what users fetch — the trajectory, a novel view from a pose between two keyframes, every
//! keyframe's view, the map and the log — writes them into one folder and scores them: ATE
//! against the dataset's reference, PSNR of the renders against the captured images at the
//! dataset's own resolution.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use serde::Serialize;

use crate::dataset::{Dataset, SequenceDataset};
use crate::eval::ate::{ate, AlignMode, AteOptions};
use crate::eval::image_metrics::{psnr, ImageF64};
use crate::gpu::GpuContext;
use crate::run::Preset;
use crate::service::client::{stream_dataset, StreamEvent, StreamOptions};
use crate::service::server::{HttpListen, Listeners};
use crate::service::{ServiceConfig, SessionManager};
use crate::slam::pipeline::ConfigPatch;
use crate::trajectory::{Trajectory, TrajectoryFormat};

pub struct DemoOptions {
    pub dataset: Arc<SequenceDataset>,
    /// Everything is written here (the server's session folders under `sessions/`).
    pub out: PathBuf,
    pub preset: Preset,
    /// Laid over the preset's pipeline configuration (tests use a short one).
    pub pipeline: Option<ConfigPatch>,
    /// Keep the server up after the demo (`geogs demo --serve`): this is called with the
    /// summary, then the server serves (the viewer at `/viewer/` among the rest) until Ctrl-C
    /// or SIGTERM.
    pub serve: Option<ServeAfter>,
}

/// What `geogs demo --serve` does once the demo has run, before serving on: it gets the
/// summary and the session's token (the viewer asks for it; a secret, kept out of URLs).
pub type ServeAfter = Arc<dyn Fn(&DemoSummary, &str) + Send + Sync>;

/// The viewer's address for session `id` on the REST listener `http` (the session id in the
/// fragment, which the browser does not send).
pub fn viewer_url(http: SocketAddr, id: &str) -> String {
    format!("http://{http}/viewer/#session={id}")
}

/// What the demo measured and wrote (also `summary.json`).
#[derive(Clone, Debug, Serialize)]
pub struct DemoSummary {
    pub session_id: String,
    pub grpc: SocketAddr,
    pub http: SocketAddr,
    pub frames: usize,
    pub keyframes: Vec<usize>,
    pub gaussians: u64,
    /// ATE RMSE (m) of every frame's pose against the dataset's reference, SE(3)-aligned (the
    /// sample has depth, so the map is metric); `None` without a reference.
    pub ate_rmse_m: Option<f64>,
    /// Mean PSNR (dB) of the keyframes rendered at their poses against their images, at the
    /// dataset's resolution: training views, which flatter.
    pub keyframe_psnr_db: f64,
    /// The novel view: the frame halfway between the consecutive keyframes with the widest
    /// gap (between the keyframe and the last frame when there is one keyframe), never
    /// trained on, rendered at its estimated pose against its image.
    pub novel_view: NovelView,
    /// Frames per second while streaming (first frame sent to last result).
    pub streaming_fps: f64,
    pub streaming_s: f64,
    /// From the last result to the end of CloseSession: the final adjustment and the outputs.
    pub close_s: f64,
    /// The REST fetches and renders after closing.
    pub fetch_s: f64,
    pub wall_s: f64,
    pub files: DemoFiles,
}

#[derive(Clone, Debug, Serialize)]
pub struct NovelView {
    pub frame: usize,
    pub between_frames: [usize; 2],
    pub psnr_db: f64,
    pub width: u32,
    pub height: u32,
}

#[derive(Clone, Debug, Serialize)]
pub struct DemoFiles {
    pub trajectory: PathBuf,
    pub keyframes: PathBuf,
    pub novel_view: PathBuf,
    pub keyframe_renders: PathBuf,
    pub map: PathBuf,
    pub log: PathBuf,
    pub summary: PathBuf,
}

/// Runs the demo on `ctx`; `on_event` sees each frame's result as it arrives, then the close.
pub fn run(
    ctx: Arc<GpuContext>,
    opts: &DemoOptions,
    on_event: impl FnMut(StreamEvent<'_>) + Send,
) -> Result<DemoSummary> {
    ensure!(
        opts.dataset.len() >= 3,
        "the demo needs at least 3 frames, the dataset has {}",
        opts.dataset.len()
    );
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("cannot create {}", opts.out.display()))?;
    let cfg = ServiceConfig {
        data_dir: opts.out.join("sessions"),
        pipeline_override: opts.pipeline.clone(),
        ..Default::default()
    };
    std::fs::create_dir_all(&cfg.data_dir)?;
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async {
        let manager = SessionManager::new(ctx, cfg);
        let loopback: SocketAddr = "127.0.0.1:0".parse().expect("an address");
        let listeners = Listeners::bind(loopback, HttpListen::Addr(loopback)).await?;
        let server = listeners.spawn(manager, crate::service::DEFAULT_DRAIN_TIMEOUT);
        let http = server.http_addr.expect("REST is on");
        let result = client_side(opts, server.grpc_url(), server.grpc_addr, http, on_event).await;
        if let (Ok((summary, token)), Some(serve)) = (&result, &opts.serve) {
            serve(summary, token);
            crate::service::server::stop_signal().await;
        }
        let stopped = server.stop().await;
        let (summary, _token) = result?;
        stopped?;
        Ok(summary)
    })
}

/// What a remote client does: stream over gRPC, fetch over REST, score, write.
async fn client_side(
    opts: &DemoOptions,
    grpc_url: String,
    grpc: SocketAddr,
    http: SocketAddr,
    on_event: impl FnMut(StreamEvent<'_>) + Send,
) -> Result<(DemoSummary, String)> {
    let t0 = Instant::now();
    let ds = opts.dataset.clone();
    // A recorded sequence sent as fast as the link allows: back-pressure maps every keyframe
    // in line, as `geogs run` does, and flags each in its own result (the keyframes below and
    // the held-out view are chosen from those flags).
    let stream = StreamOptions {
        preset: opts.preset,
        name: "geogs demo".into(),
        overload: Some(crate::slam::live::Overload::Block),
        ..Default::default()
    };
    let streamed = stream_dataset(&grpc_url, ds.clone(), &stream, on_event).await?;
    let close_s = streamed.wall_s - streamed.streaming_s;
    let keyframes: Vec<usize> = streamed
        .results
        .iter()
        .filter(|r| r.keyframe)
        .map(|r| r.sequence as usize)
        .collect();

    let t_fetch = Instant::now();
    let rest = Rest {
        http: reqwest::Client::new(),
        base: format!("http://{http}/v1/sessions/{}", streamed.session_id),
        token: streamed.session_token.clone(),
    };
    let out = &opts.out;
    let files = DemoFiles {
        trajectory: out.join("trajectory.txt"),
        keyframes: out.join("keyframes.txt"),
        novel_view: out.join("novel_view.png"),
        keyframe_renders: out.join("keyframes"),
        map: out.join("map.ply"),
        log: out.join("log.mcap"),
        summary: out.join("summary.json"),
    };
    let tum = rest.get_text("trajectory?format=tum").await?;
    std::fs::write(&files.trajectory, &tum)?;
    std::fs::write(
        &files.keyframes,
        rest.get_text("trajectory?format=tum&keyframes=true")
            .await?,
    )?;
    let estimate = Trajectory::parse(&tum, TrajectoryFormat::Tum)
        .map_err(|(line, e)| anyhow::anyhow!("served trajectory, line {line}: {e}"))?;
    ensure!(
        estimate.len() == ds.len(),
        "the served trajectory has {} poses for {} frames",
        estimate.len(),
        ds.len()
    );
    let reference = (ds.as_ref() as &dyn Dataset).reference_trajectory();
    let ate_rmse_m = if reference.len() >= 3 {
        let opts = AteOptions {
            align: AlignMode::Se3,
            ..Default::default()
        };
        Some(ate(&reference, &estimate, &opts)?.stats.rmse)
    } else {
        None
    };

    // Keyframes at their own poses, at the dataset's resolution (training views).
    std::fs::create_dir_all(&files.keyframe_renders)?;
    let mut kf_psnr = 0.0;
    for (n, &frame) in keyframes.iter().enumerate() {
        let render = rest.get_png(&format!("render?keyframe={n}")).await?;
        kf_psnr += psnr_against(ds.as_ref(), frame, &render)?;
        render.save(files.keyframe_renders.join(format!("{frame:05}.png")))?;
    }
    let keyframe_psnr_db = kf_psnr / keyframes.len().max(1) as f64;

    // The novel view: halfway between the consecutive keyframes with the widest gap.
    let (a, b) = keyframes
        .windows(2)
        .map(|w| (w[0], w[1]))
        .chain(
            // One keyframe only: between it and the last frame.
            keyframes
                .last()
                .map(|&k| (k, ds.len() - 1))
                .filter(|_| keyframes.len() == 1),
        )
        .max_by_key(|(a, b)| b - a)
        .filter(|(a, b)| b - a >= 2)
        .context("no two keyframes with a frame between them")?;
    let frame = (a + b) / 2;
    // The REST API's own camera-to-world form (TUM order), as a client would send it back.
    let p = crate::service::rest::schema::PoseJson::new(0.0, &estimate.pose_cw(frame));
    let ([x, y, z], [qx, qy, qz, qw]) = (p.position, p.quaternion_xyzw);
    let pose = format!("{x},{y},{z},{qx},{qy},{qz},{qw}");
    let novel = rest.get_png(&format!("render?pose={pose}")).await?;
    let novel_psnr = psnr_against(ds.as_ref(), frame, &novel)?;
    novel.save(&files.novel_view)?;

    rest.download("map.ply", &files.map).await?;
    rest.download("log.mcap", &files.log).await?;

    let summary = DemoSummary {
        session_id: streamed.session_id.clone(),
        grpc,
        http,
        frames: streamed.results.len(),
        keyframes,
        gaussians: streamed.session.gaussians,
        ate_rmse_m,
        keyframe_psnr_db,
        novel_view: NovelView {
            frame,
            between_frames: [a, b],
            psnr_db: novel_psnr,
            width: novel.width(),
            height: novel.height(),
        },
        streaming_fps: streamed.results.len() as f64 / streamed.streaming_s.max(1e-9),
        streaming_s: streamed.streaming_s,
        close_s,
        fetch_s: t_fetch.elapsed().as_secs_f64(),
        wall_s: t0.elapsed().as_secs_f64(),
        files,
    };
    std::fs::write(
        &summary.files.summary,
        serde_json::to_string_pretty(&summary)?,
    )?;
    Ok((summary, streamed.session_token))
}

/// PSNR of `render` against frame `i`'s image, at the render's size (the dataset's).
fn psnr_against(ds: &dyn Dataset, i: usize, render: &::image::RgbImage) -> Result<f64> {
    let image = ds.frame(i)?.rgb;
    ensure!(
        image.dimensions() == render.dimensions(),
        "render {:?} vs frame {i} {:?}",
        render.dimensions(),
        image.dimensions()
    );
    Ok(psnr(
        &ImageF64::from_rgb8(&image),
        &ImageF64::from_rgb8(render),
    ))
}

/// One session's REST routes, with its token.
struct Rest {
    http: reqwest::Client,
    base: String,
    token: String,
}

impl Rest {
    async fn get(&self, route: &str) -> Result<reqwest::Response> {
        let url = if route.is_empty() {
            self.base.clone()
        } else {
            format!("{}/{route}", self.base)
        };
        let r = self
            .http
            .get(&url)
            .bearer_auth(&self.token)
            .send()
            .await
            .with_context(|| format!("GET {url}"))?;
        if !r.status().is_success() {
            let status = r.status();
            let detail = r.text().await.unwrap_or_default();
            bail!("GET {url}: {status}: {detail}");
        }
        Ok(r)
    }

    async fn get_text(&self, route: &str) -> Result<String> {
        Ok(self.get(route).await?.text().await?)
    }

    async fn get_png(&self, route: &str) -> Result<::image::RgbImage> {
        let bytes = self.get(route).await?.bytes().await?;
        Ok(
            ::image::load_from_memory_with_format(&bytes, ::image::ImageFormat::Png)
                .with_context(|| format!("{route}: not a PNG"))?
                .to_rgb8(),
        )
    }

    /// Streams a route into `path`.
    async fn download(&self, route: &str, path: &Path) -> Result<()> {
        use tokio::io::AsyncWriteExt;
        let mut r = self.get(route).await?;
        let mut f = tokio::fs::File::create(path)
            .await
            .with_context(|| format!("cannot create {}", path.display()))?;
        while let Some(chunk) = r.chunk().await? {
            f.write_all(&chunk).await?;
        }
        f.flush().await?;
        Ok(())
    }
}
