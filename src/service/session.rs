//! Sessions: one [`Pipeline`] per session on its own worker thread, every session on the one
//! shared GPU device. Frames reach a worker through a bounded queue; the gRPC side awaits room
//! in it before reading the next message, so a slow session slows only its own client (HTTP/2
//! flow control does the rest). Nothing here knows about gRPC: errors are [`SessionError`]s,
//! mapped to statuses once in `service::grpc`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::{mpsc, oneshot};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::GpuContext;
use crate::prior::vggt::{VggtModel, VggtPrior};
use crate::slam::pipeline::{FrameInput, FrameOutput, Pipeline, PipelineConfig};
use crate::slam::run::{prepare_frame, write_outputs, Preset};

use super::proto::foxglove::log::Level;
use super::recorder::Recorder;

/// The session log's name inside the session's directory.
pub const LOG_FILE: &str = "session.mcap";

/// Server-wide limits and defaults (`geogs serve` flags).
#[derive(Clone, Debug)]
pub struct ServiceConfig {
    /// Where each session's directory (log, trajectory, map) goes.
    pub data_dir: PathBuf,
    pub max_sessions: usize,
    /// Largest frame message accepted, in bytes (also the gRPC decoding limit).
    pub max_frame_bytes: usize,
    /// Largest image accepted, in pixels.
    pub max_frame_pixels: u64,
    pub max_gaussians: u64,
    pub idle_timeout: Duration,
    /// Sessions that never received a frame are closed after this instead (`--unused-timeout-s`):
    /// sixteen sessions created and never used must not hold every slot for `idle_timeout`.
    pub unused_timeout: Duration,
    /// Finished sessions leave the server's memory (listings, GetSession) this long after they
    /// closed or failed (`--closed-retention-s`); their folders stay on disk.
    pub closed_retention: Duration,
    /// Session folders (logs and outputs) untouched for this long are deleted, except open
    /// sessions' (`--retain-days`); `None` keeps them forever.
    pub retain: Option<Duration>,
    /// Frames a session may have waiting for its worker.
    pub queue_capacity: usize,
    /// Replaces the preset's pipeline configuration (the working resolution still follows the
    /// preset); for tests and tuning.
    pub pipeline_override: Option<PipelineConfig>,
    /// The VGGT model monocular sessions share (`--model vggt=PATH`); without it they are
    /// refused.
    pub vggt: Option<Arc<VggtModel>>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            data_dir: PathBuf::from("sessions"),
            max_sessions: 16,
            max_frame_bytes: 32 << 20,
            max_frame_pixels: 4096 * 4096,
            max_gaussians: 4_000_000,
            idle_timeout: Duration::from_secs(600),
            unused_timeout: Duration::from_secs(60),
            closed_retention: Duration::from_secs(3600),
            retain: None,
            queue_capacity: 8,
            pipeline_override: None,
            vggt: None,
        }
    }
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SessionError {
    #[error("no session {}", echo(.0))]
    NotFound(String),
    #[error("a session token is required")]
    MissingToken,
    #[error("wrong session token")]
    WrongToken,
    #[error("session {0} is closed")]
    Closed(String),
    #[error("{0}")]
    InvalidArgument(String),
    #[error("{0}")]
    ResourceExhausted(String),
    #[error("the server is shutting down")]
    Draining,
    #[error("session failed: {0}")]
    Failed(String),
    /// The request id was used before with other parameters (the difference is named).
    #[error("{0}")]
    AlreadyExists(String),
    /// The server cannot serve what was asked (e.g. a prior it has no model for).
    #[error("{0}")]
    FailedPrecondition(String),
}

/// What a frame was checked against (see `Session::check_camera`).
enum Camera {
    Known(PinholeIntrinsics),
    Size(u32, u32),
}

/// Where a session's geometric prior comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionPrior {
    /// RGB-D frames with known intrinsics.
    #[default]
    DepthSensor,
    /// Monocular RGB: VGGT predicts poses, camera, depth and confidence per window.
    Vggt,
}

/// Longest client-chosen text echoed back in an error: a status message must stay far below
/// the HTTP/2 metadata limit however long the input was.
pub const MAX_ECHO: usize = 64;

/// `s`, cut to [`MAX_ECHO`] bytes (at a character boundary) with the original length named.
pub fn echo(s: &str) -> String {
    if s.len() <= MAX_ECHO {
        return s.to_string();
    }
    let mut end = MAX_ECHO;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}… ({} bytes)", &s[..end], s.len())
}

/// A request id is a secret-equivalent (it returns the session's token), so it must be long
/// enough not to be guessed: a UUID (36) or 32 hex digits fit.
pub const MIN_REQUEST_ID_LEN: usize = 16;
pub const MAX_REQUEST_ID_LEN: usize = 128;
/// Session names are labels for listings, not documents.
pub const MAX_NAME_LEN: usize = 256;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SessionState {
    Created,
    Active,
    Closing,
    Closed,
    Failed,
    /// Found on restart with a log cut short (the server was killed): `geogs replay` finishes
    /// it from its log.
    Interrupted,
}

/// What a client asks for when it creates a session.
#[derive(Clone, Debug, Default)]
pub struct SessionOptions {
    pub request_id: String,
    pub name: String,
    pub prior: SessionPrior,
    pub preset: Option<Preset>,
    pub intrinsics: Option<PinholeIntrinsics>,
    /// Lower limits than the server's (`None` = the server's).
    pub max_gaussians: Option<u64>,
    pub max_frame_bytes: Option<usize>,
    pub idle_timeout: Option<Duration>,
}

/// A decoded frame at the client's resolution, validated against the session.
pub struct DecodedFrame {
    pub sequence: u64,
    pub input: FrameInput,
    pub intrinsics: Option<PinholeIntrinsics>,
    /// The message as received, for the session log.
    pub wire: super::proto::Frame,
}

/// What the worker answers per frame.
#[derive(Clone, Copy, Debug)]
pub struct FrameReport {
    pub sequence: u64,
    /// The map has reached the session's Gaussian limit and no longer grows.
    pub map_full: bool,
    pub output: FrameOutput,
    pub gaussians: u64,
    pub queue_depth: u32,
    pub dropped: u64,
    pub processing_ms: f64,
}

/// A snapshot of a session's state for listings.
#[derive(Clone, Debug)]
pub struct SessionSnapshot {
    pub map_full: bool,
    pub id: String,
    pub request_id: String,
    pub name: String,
    pub prior: SessionPrior,
    pub state: SessionState,
    pub preset: Preset,
    pub intrinsics: Option<PinholeIntrinsics>,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    pub keyframes: u64,
    pub gaussians: u64,
    pub created_at: f64,
    pub last_activity_at: f64,
    pub dir: PathBuf,
    pub error: Option<String>,
    pub max_gaussians: u64,
    pub max_frame_bytes: usize,
    pub idle_timeout: Duration,
}

pub type ReplySender = mpsc::Sender<Result<FrameReport, SessionError>>;

enum Job {
    Frame(Box<DecodedFrame>, ReplySender),
    Close(oneshot::Sender<Result<(), SessionError>>),
}

struct Status {
    state: SessionState,
    intrinsics: Option<PinholeIntrinsics>,
    /// Monocular sessions: the size of the first frame, which every later one must have.
    frame_size: Option<(u32, u32)>,
    frames_received: u64,
    frames_processed: u64,
    frames_dropped: u64,
    keyframes: u64,
    gaussians: u64,
    last_sequence: Option<u64>,
    last_timestamp: Option<f64>,
    last_activity: Instant,
    last_activity_at: f64,
    error: Option<String>,
    map_full: bool,
    /// When the session closed or failed.
    ended: Option<Instant>,
}

pub struct Session {
    pub id: String,
    /// Empty for sessions recovered after a restart (only its digest was kept).
    token: String,
    token_sha256: String,
    request_id: String,
    /// What the creator asked for, so that a repeated request id with other parameters is
    /// refused instead of silently answered with this session.
    requested: SessionOptions,
    name: String,
    preset: Preset,
    created_at: f64,
    dir: PathBuf,
    max_gaussians: u64,
    max_frame_bytes: usize,
    idle_timeout: Duration,
    status: Mutex<Status>,
    queue: Mutex<Option<mpsc::Sender<Job>>>,
    /// Serialises frame submission so that sequence checks and queue order agree.
    submit: tokio::sync::Mutex<()>,
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// SHA-256 of `s` as hex: lets a log name a secret-equivalent without holding it.
pub fn sha256_hex(s: &str) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(s.as_bytes())
        .iter()
        .map(|x| format!("{x:02x}"))
        .collect()
}

/// 128 random bits as hex, from the OS.
pub fn random_hex() -> String {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).expect("the OS random source is available");
    b.iter().map(|x| format!("{x:02x}")).collect()
}

impl Session {
    /// A session from before a restart: finished, with no worker.
    fn recovered(r: super::recovery::Recovered) -> Self {
        let state = if r.complete {
            SessionState::Closed
        } else {
            SessionState::Interrupted
        };
        Session {
            id: r.id,
            token: String::new(),
            // Without a recorded digest no token opens it (logs from older servers).
            token_sha256: r.token_sha256.unwrap_or_else(|| "-".into()),
            request_id: String::new(),
            requested: SessionOptions {
                name: r.name.clone(),
                prior: r.prior,
                preset: Some(r.preset),
                intrinsics: r.intrinsics,
                ..Default::default()
            },
            name: r.name,
            preset: r.preset,
            created_at: r.created_at,
            dir: r.dir,
            max_gaussians: 0,
            max_frame_bytes: 0,
            idle_timeout: Duration::ZERO,
            status: Mutex::new(Status {
                state,
                intrinsics: r.intrinsics,
                frame_size: None,
                frames_received: r.frames,
                frames_processed: r.frames,
                frames_dropped: 0,
                keyframes: r.keyframes,
                gaussians: r.gaussians,
                last_sequence: None,
                last_timestamp: None,
                last_activity: Instant::now(),
                last_activity_at: r.last_activity_at,
                error: None,
                map_full: false,
                ended: Some(Instant::now()),
            }),
            queue: Mutex::new(None),
            submit: tokio::sync::Mutex::new(()),
        }
    }

    pub fn token(&self) -> &str {
        &self.token
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_bytes
    }

    /// The size every frame must have, once known (the camera's, or a monocular session's
    /// first frame's).
    pub fn expected_size(&self) -> Option<(u32, u32)> {
        let s = self.status.lock().unwrap();
        s.intrinsics.map(|k| (k.width, k.height)).or(s.frame_size)
    }

    /// The camera the session's frames must have, once known.
    pub fn intrinsics(&self) -> Option<PinholeIntrinsics> {
        self.status.lock().unwrap().intrinsics
    }

    pub fn snapshot(&self) -> SessionSnapshot {
        let s = self.status.lock().unwrap();
        SessionSnapshot {
            map_full: s.map_full,
            id: self.id.clone(),
            request_id: self.request_id.clone(),
            name: self.name.clone(),
            prior: self.requested.prior,
            state: s.state,
            preset: self.preset,
            intrinsics: s.intrinsics,
            frames_received: s.frames_received,
            frames_processed: s.frames_processed,
            frames_dropped: s.frames_dropped,
            keyframes: s.keyframes,
            gaussians: s.gaussians,
            created_at: self.created_at,
            last_activity_at: s.last_activity_at,
            dir: self.dir.clone(),
            error: s.error.clone(),
            max_gaussians: self.max_gaussians,
            max_frame_bytes: self.max_frame_bytes,
            idle_timeout: self.idle_timeout,
        }
    }

    fn check_token(&self, token: &str) -> Result<(), SessionError> {
        if token.is_empty() {
            return Err(SessionError::MissingToken);
        }
        // Constant-time comparison of digests: the token is a secret, and a session recovered
        // after a restart knows only its digest.
        let given = sha256_hex(token);
        let (a, b) = (given.as_bytes(), self.token_sha256.as_bytes());
        let diff =
            a.len() != b.len() || a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) != 0;
        if diff {
            return Err(SessionError::WrongToken);
        }
        Ok(())
    }

    /// Counts a frame the service refused before it reached the pipeline.
    pub fn count_dropped(&self) {
        let mut s = self.status.lock().unwrap();
        s.frames_dropped += 1;
    }

    /// Checks a decoded frame against the session (state, camera, order, limits) and queues
    /// it; waits while the queue is full. The answer arrives on `reply`.
    pub async fn submit(
        &self,
        frame: DecodedFrame,
        reply: ReplySender,
    ) -> Result<(), SessionError> {
        let _order = self.submit.lock().await;
        {
            let mut s = self.status.lock().unwrap();
            let refuse = |s: &mut Status, e: SessionError| {
                s.frames_dropped += 1;
                Err(e)
            };
            match s.state {
                SessionState::Closing | SessionState::Closed | SessionState::Interrupted => {
                    return Err(SessionError::Closed(self.id.clone()))
                }
                SessionState::Failed => {
                    return Err(SessionError::Failed(s.error.clone().unwrap_or_default()))
                }
                _ => {}
            }
            let camera = match self.check_camera(&s, &frame) {
                Ok(c) => c,
                Err(e) => return refuse(&mut s, e),
            };
            if let Some(last) = s.last_sequence {
                if frame.sequence <= last {
                    return refuse(
                        &mut s,
                        SessionError::InvalidArgument(format!(
                            "sequence {} does not follow {last}",
                            frame.sequence
                        )),
                    );
                }
            }
            let t = frame.input.timestamp;
            if let Some(last) = s.last_timestamp.filter(|&last| t <= last) {
                return refuse(
                    &mut s,
                    SessionError::InvalidArgument(format!(
                        "timestamp {t} does not follow the previous frame's {last}: timestamps \
                         must increase (they become the trajectory's)"
                    )),
                );
            }
            match camera {
                Camera::Known(k) => s.intrinsics = Some(k),
                Camera::Size(w, h) => s.frame_size = Some((w, h)),
            }
            s.last_sequence = Some(frame.sequence);
            s.last_timestamp = Some(t);
            s.frames_received += 1;
            s.state = SessionState::Active;
            s.last_activity = Instant::now();
            s.last_activity_at = unix_now();
        }
        let queue = self.queue.lock().unwrap().clone();
        let queue = queue.ok_or_else(|| SessionError::Closed(self.id.clone()))?;
        queue
            .send(Job::Frame(Box::new(frame), reply))
            .await
            .map_err(|_| SessionError::Closed(self.id.clone()))
    }

    /// The camera a frame is checked against: RGB-D sessions need intrinsics (the session's,
    /// or the first frame's) and depth of the image's size; monocular ones only one frame
    /// size (the prior predicts depth and camera; any sent along are recorded, not used).
    fn check_camera(&self, s: &Status, frame: &DecodedFrame) -> Result<Camera, SessionError> {
        let (w, h) = frame.input.rgb.dimensions();
        if self.requested.prior == SessionPrior::Vggt {
            return match s.frame_size {
                Some(size) if size != (w, h) => Err(SessionError::InvalidArgument(format!(
                    "image is {w}x{h}, the session's frames are {}x{}",
                    size.0, size.1
                ))),
                _ => Ok(Camera::Size(w, h)),
            };
        }
        let k = match (s.intrinsics, frame.intrinsics) {
            (Some(k), Some(f)) if !same_camera(&k, &f) => {
                return Err(SessionError::InvalidArgument(format!(
                    "frame intrinsics {f:?} differ from the session's {k:?}"
                )));
            }
            (Some(k), _) | (None, Some(k)) => k,
            (None, None) => {
                return Err(SessionError::InvalidArgument(
                    "the session has no intrinsics yet: the first frame must carry them".into(),
                ))
            }
        };
        if (w, h) != (k.width, k.height) {
            return Err(SessionError::InvalidArgument(format!(
                "image is {w}x{h}, the session's camera is {}x{}",
                k.width, k.height
            )));
        }
        match &frame.input.depth {
            None => Err(SessionError::InvalidArgument(
                "depth is required (the session runs on the depth-sensor prior)".into(),
            )),
            Some(d) if (d.width, d.height) != (w, h) => Err(SessionError::InvalidArgument(
                format!("depth is {}x{}, the image {w}x{h}", d.width, d.height),
            )),
            _ => Ok(Camera::Known(k)),
        }
    }

    /// Finishes the session: waits for queued frames, runs the final adjustment and writes
    /// the outputs. Closing a closed session returns at once.
    pub async fn close(&self) -> Result<(), SessionError> {
        // No frame can be half-submitted while the queue goes away, and a second close waits
        // for the first to finish (shutdown must not return while a session is finishing).
        let _order = self.submit.lock().await;
        let queue = self.queue.lock().unwrap().take();
        let Some(queue) = queue else {
            return match self.status.lock().unwrap().state {
                SessionState::Failed => Err(SessionError::Failed(
                    self.status
                        .lock()
                        .unwrap()
                        .error
                        .clone()
                        .unwrap_or_default(),
                )),
                _ => Ok(()),
            };
        };
        {
            let mut s = self.status.lock().unwrap();
            if s.state != SessionState::Failed {
                s.state = SessionState::Closing;
            }
        }
        let (tx, rx) = oneshot::channel();
        if queue.send(Job::Close(tx)).await.is_err() {
            return Err(SessionError::Failed(
                "the session's worker has stopped".into(),
            ));
        }
        rx.await
            .unwrap_or_else(|_| Err(SessionError::Failed("the session's worker stopped".into())))
    }
}

fn same_camera(a: &PinholeIntrinsics, b: &PinholeIntrinsics) -> bool {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-6 * x.abs().max(1.0);
    (a.width, a.height) == (b.width, b.height)
        && close(a.fx, b.fx)
        && close(a.fy, b.fy)
        && close(a.cx, b.cx)
        && close(a.cy, b.cy)
}

/// The pipeline side of a session, run on its own thread.
struct Worker {
    ctx: Arc<GpuContext>,
    session: Arc<Session>,
    config_override: Option<PipelineConfig>,
    vggt: Option<Arc<VggtModel>>,
    pipeline: Option<Pipeline>,
    recorder: Option<Recorder>,
}

impl Worker {
    fn run(mut self, mut rx: mpsc::Receiver<Job>) {
        let record = serde_json::json!({
            "session_id": self.session.id,
            // The request id returns the token: the log keeps only its digest.
            "request_id_sha256": sha256_hex(&self.session.request_id),
            // So that the token still opens the session after a restart.
            "token_sha256": self.session.token_sha256,
            "name": self.session.name,
            "preset": self.session.preset,
            "prior": self.session.requested.prior,
            "intrinsics": self.session.intrinsics(),
            "pipeline_config": self.config_override,
            "created_at": self.session.created_at,
        });
        match Recorder::create(&self.session.dir.join(LOG_FILE), &record) {
            Ok(r) => self.recorder = Some(r),
            // Without a log the session would lose data on a crash: refuse to run it.
            Err(e) => {
                let e = self.fail(e);
                while let Some(job) = rx.blocking_recv() {
                    match job {
                        Job::Frame(_, reply) => {
                            let _ = reply.blocking_send(Err(e.clone()));
                        }
                        Job::Close(reply) => {
                            let _ = reply.send(Err(e.clone()));
                            return;
                        }
                    }
                }
                return;
            }
        }
        while let Some(job) = rx.blocking_recv() {
            match job {
                Job::Frame(frame, reply) => {
                    let queued = rx.len() as u32;
                    // A bug must fail this session only, not leave it "active" forever.
                    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        self.process(*frame, queued)
                    }))
                    .unwrap_or_else(|_| Err(self.fail("internal error while processing a frame")));
                    // A client that went away just does not get its answer. Never block on a client that stops reading its answers (that would stall
                    // closing and shutdown): past 64 unread answers, later ones are dropped;
                    // the frames themselves are in the session and its log.
                    let _ = reply.try_send(result);
                }
                Job::Close(reply) => {
                    let _ = reply.send(self.finish());
                    return;
                }
            }
        }
        // Every sender is gone without a close (server shutdown): finish what we have.
        let _ = self.finish();
    }

    fn fail(&self, e: impl std::fmt::Display) -> SessionError {
        let mut s = self.session.status.lock().unwrap();
        s.state = SessionState::Failed;
        s.error = Some(e.to_string());
        s.ended.get_or_insert_with(Instant::now);
        SessionError::Failed(e.to_string())
    }

    fn process(&mut self, frame: DecodedFrame, queued: u32) -> Result<FrameReport, SessionError> {
        let t0 = Instant::now();
        if self.session.status.lock().unwrap().state == SessionState::Failed {
            return Err(SessionError::Failed("the session failed earlier".into()));
        }
        let k = self.session.intrinsics();
        if self.pipeline.is_none() {
            let preset = self.session.preset;
            let (mut cfg, work, prior) = match (self.session.requested.prior, k) {
                (SessionPrior::Vggt, _) => {
                    let (w, h) = frame.input.rgb.dimensions();
                    let (cfg, work) = preset.configure_size(w, h);
                    let model = self.vggt.clone().expect("create() checks the model");
                    (cfg, work, Some(VggtPrior::new(model)))
                }
                (SessionPrior::DepthSensor, Some(k)) => {
                    let (cfg, work) = preset.configure(&k);
                    (cfg, work, None)
                }
                (SessionPrior::DepthSensor, None) => {
                    unreachable!("submit() sets the camera of RGB-D sessions before queueing")
                }
            };
            if let Some(o) = &self.config_override {
                cfg = o.clone();
            }
            let mut pipeline = match prior {
                Some(p) => {
                    Pipeline::monocular(self.ctx.clone(), work.width, work.height, cfg, Box::new(p))
                }
                None => Pipeline::new(self.ctx.clone(), work, cfg),
            };
            // The limit bounds the map itself; a full map stops growing, tracking goes on.
            pipeline.set_gaussian_limit(self.session.max_gaussians.min(usize::MAX as u64) as usize);
            self.pipeline = Some(pipeline);
        }
        let pipeline = self.pipeline.as_mut().expect("created above");
        let work = *pipeline.intrinsics();
        if let Some(rec) = self.recorder.as_mut() {
            let raw = prost::Message::encode_to_vec(&frame.wire);
            let depth = frame.input.depth.as_ref();
            if let Err(e) = rec.frame_received(&raw, &frame.wire, depth, k.as_ref()) {
                return Err(self.fail(e));
            }
        }
        let f = frame.input;
        let input = prepare_frame(f.timestamp, f.rgb, f.depth, work.width, work.height);
        match pipeline.process(input) {
            Ok(output) => {
                if let Err(e) = self.record_result(&output) {
                    return Err(self.fail(e));
                }
                let pipeline = self.pipeline.as_ref().expect("created above");
                let mut s = self.session.status.lock().unwrap();
                s.frames_processed += 1;
                s.keyframes += output.keyframe as u64;
                s.gaussians = pipeline.map().len() as u64;
                s.map_full = pipeline.map_full();
                Ok(FrameReport {
                    map_full: s.map_full,
                    sequence: frame.sequence,
                    output,
                    gaussians: s.gaussians,
                    queue_depth: queued,
                    dropped: s.frames_dropped,
                    processing_ms: t0.elapsed().as_secs_f64() * 1e3,
                })
            }
            Err(crate::slam::pipeline::PipelineError::Gpu(e)) => Err(self.fail(e)),
            // Bad input the checks above did not catch: the pipeline left the session as it
            // was.
            Err(e) => {
                self.session.count_dropped();
                Err(SessionError::InvalidArgument(e.to_string()))
            }
        }
    }

    /// Logs a processed frame: its pose; for a keyframe, the keyframes and the map.
    fn record_result(&mut self, out: &FrameOutput) -> Result<(), Box<dyn std::error::Error>> {
        let (Some(rec), Some(p)) = (self.recorder.as_mut(), self.pipeline.as_mut()) else {
            return Ok(());
        };
        for r in p.take_prior_records() {
            rec.prior(r.timestamp, &r.depth, &r.intrinsics)?;
        }
        if out.tracking == crate::slam::pipeline::TrackingSource::Pending {
            // No pose yet: it is logged once the window's prior has run (the trajectory
            // written at close has every frame).
            rec.flush()?;
            return Ok(());
        }
        rec.frame_pose(out.timestamp, &out.t_cw)?;
        if out.keyframe {
            let kfs: Vec<Se3> = p.keyframe_poses().iter().map(|k| k.2).collect();
            rec.keyframe(out.timestamp, &kfs, &p.map().read()?)?;
            rec.log(
                Level::Info,
                &format!(
                    "keyframe {} at frame {} ({} Gaussians)",
                    kfs.len() - 1,
                    out.index,
                    p.map().len()
                ),
            )?;
        }
        if out.tracking == crate::slam::pipeline::TrackingSource::Lost {
            rec.log(
                Level::Warning,
                &format!("frame {}: tracking lost, pose predicted", out.index),
            )?;
        }
        // On disk before the frame is acknowledged, pose included.
        rec.flush()?;
        Ok(())
    }

    fn finish(&mut self) -> Result<(), SessionError> {
        let result = self.finish_pipeline();
        if let Some(mut rec) = self.recorder.take() {
            let msg = match &result {
                Ok(()) => "session closed".to_string(),
                Err(e) => format!("session ended with an error: {e}"),
            };
            let level = if result.is_ok() {
                Level::Info
            } else {
                Level::Error
            };
            let logged = rec.log(level, &msg).and_then(|_| rec.finish());
            if let Err(e) = logged {
                return Err(self.fail(e));
            }
        }
        result
    }

    fn finish_pipeline(&mut self) -> Result<(), SessionError> {
        if let Some(p) = self.pipeline.as_mut() {
            let failed = self.session.status.lock().unwrap().state == SessionState::Failed;
            if !failed {
                if let Err(e) = p.finish() {
                    return Err(self.fail(e));
                }
            }
            if let Err(e) = write_outputs(p, &self.session.dir) {
                return Err(self.fail(format!("{e:#}")));
            }
            self.session.status.lock().unwrap().gaussians = p.map().len() as u64;
        }
        let mut s = self.session.status.lock().unwrap();
        if s.state != SessionState::Failed {
            s.state = SessionState::Closed;
        }
        s.ended.get_or_insert_with(Instant::now);
        Ok(())
    }
}

/// All sessions of a server.
pub struct SessionManager {
    cfg: ServiceConfig,
    ctx: Arc<GpuContext>,
    sessions: Mutex<HashMap<String, Arc<Session>>>,
    by_request: Mutex<HashMap<String, String>>,
    /// SHA-256 of the request ids of sessions from before a restart, to their ids.
    recovered_requests: Mutex<HashMap<String, String>>,
    draining: AtomicBool,
    /// Set when open streams must end (the drain deadline passed, or shutdown).
    streams_end: tokio::sync::watch::Sender<bool>,
    /// Frame streams being served now.
    active_streams: std::sync::atomic::AtomicUsize,
    /// Frame decodes in flight at once, server-wide (each holds a decoded frame).
    decodes: tokio::sync::Semaphore,
}

/// Counts a frame stream as active while it lives.
pub struct StreamGuard(Arc<SessionManager>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.active_streams.fetch_sub(1, Ordering::SeqCst);
    }
}

impl SessionManager {
    pub fn new(ctx: Arc<GpuContext>, cfg: ServiceConfig) -> Arc<Self> {
        Arc::new(Self {
            cfg,
            ctx,
            sessions: Mutex::new(HashMap::new()),
            by_request: Mutex::new(HashMap::new()),
            recovered_requests: Mutex::new(HashMap::new()),
            draining: AtomicBool::new(false),
            streams_end: tokio::sync::watch::channel(false).0,
            active_streams: Default::default(),
            decodes: tokio::sync::Semaphore::new(
                2 * std::thread::available_parallelism().map_or(2, |n| n.get()),
            ),
        })
    }

    /// Waits for one of the server's decode slots.
    pub async fn decode_permit(&self) -> tokio::sync::SemaphorePermit<'_> {
        self.decodes
            .acquire()
            .await
            .expect("the decode semaphore is never closed")
    }

    /// Refuses new sessions and streams from now on (UNAVAILABLE); open streams go on.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    /// Resolves once open streams must end (see [`Self::shutdown`]).
    pub fn streams_ending(&self) -> tokio::sync::watch::Receiver<bool> {
        self.streams_end.subscribe()
    }

    /// Registers a frame stream; it counts as active until the guard drops.
    pub fn stream_started(self: &Arc<Self>) -> StreamGuard {
        self.active_streams.fetch_add(1, Ordering::SeqCst);
        StreamGuard(self.clone())
    }

    pub fn active_streams(&self) -> usize {
        self.active_streams.load(Ordering::SeqCst)
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Creates a session, or returns the one created earlier with the same request id
    /// (`false` then).
    pub fn create(&self, opts: SessionOptions) -> Result<(Arc<Session>, bool), SessionError> {
        if self.is_draining() {
            return Err(SessionError::Draining);
        }
        validate_labels(&opts)?;
        if opts.prior == SessionPrior::Vggt && self.cfg.vggt.is_none() {
            return Err(SessionError::FailedPrecondition(
                "this server has no VGGT model for monocular sessions (start it with \
                 `geogs serve --model vggt=PATH.onnx`), so only PRIOR_DEPTH_SENSOR is available"
                    .into(),
            ));
        }
        if let Some(k) = &opts.intrinsics {
            validate_intrinsics(k, self.cfg.max_frame_pixels)?;
        }
        let mut by_request = self.by_request.lock().unwrap();
        let mut sessions = self.sessions.lock().unwrap();
        if let Some(id) = self
            .recovered_requests
            .lock()
            .unwrap()
            .get(&sha256_hex(&opts.request_id))
        {
            return Err(SessionError::FailedPrecondition(format!(
                "the session created with this request_id ({id}) is from before the server \
                 restarted; its token still opens it, but use a new request_id for a new session"
            )));
        }
        if let Some(id) = by_request.get(&opts.request_id) {
            if let Some(s) = sessions.get(id) {
                if let Some(diff) = options_difference(&s.requested, &opts) {
                    return Err(SessionError::AlreadyExists(format!(
                        "request_id was used for a session with another {diff}; \
                         use a new request_id for a new session"
                    )));
                }
                return Ok((s.clone(), false));
            }
            return Err(SessionError::FailedPrecondition(format!(
                "the session created with this request_id ({id}) has finished and left the \
                 server's memory (its files stay in the data directory); use a new request_id \
                 for a new session"
            )));
        }
        let open = sessions
            .values()
            .filter(|s| {
                !matches!(
                    s.status.lock().unwrap().state,
                    SessionState::Closed | SessionState::Failed
                )
            })
            .count();
        if open >= self.cfg.max_sessions {
            return Err(SessionError::ResourceExhausted(format!(
                "{open} sessions are open, the server's limit is {}",
                self.cfg.max_sessions
            )));
        }
        let id = random_hex();
        let dir = self.cfg.data_dir.join(&id);
        std::fs::create_dir_all(&dir)
            .map_err(|e| SessionError::Failed(format!("cannot create {}: {e}", dir.display())))?;
        let lower = |asked: Option<u64>, server: u64| {
            asked.filter(|&a| a > 0).map_or(server, |a| a.min(server))
        };
        let (tx, rx) = mpsc::channel(self.cfg.queue_capacity.max(1));
        let now = unix_now();
        let token = random_hex();
        let session = Arc::new(Session {
            token_sha256: sha256_hex(&token),
            token,
            request_id: opts.request_id.clone(),
            requested: opts.clone(),
            name: opts.name,
            preset: opts.preset.unwrap_or(Preset::Fast),
            created_at: now,
            dir,
            max_gaussians: lower(opts.max_gaussians, self.cfg.max_gaussians),
            max_frame_bytes: lower(
                opts.max_frame_bytes.map(|b| b as u64),
                self.cfg.max_frame_bytes as u64,
            ) as usize,
            idle_timeout: opts
                .idle_timeout
                .filter(|t| !t.is_zero())
                .map_or(self.cfg.idle_timeout, |t| t.min(self.cfg.idle_timeout)),
            status: Mutex::new(Status {
                state: SessionState::Created,
                intrinsics: opts.intrinsics,
                frame_size: None,
                frames_received: 0,
                frames_processed: 0,
                frames_dropped: 0,
                keyframes: 0,
                gaussians: 0,
                last_sequence: None,
                last_timestamp: None,
                last_activity: Instant::now(),
                last_activity_at: now,
                error: None,
                map_full: false,
                ended: None,
            }),
            queue: Mutex::new(Some(tx)),
            submit: tokio::sync::Mutex::new(()),
            id: id.clone(),
        });
        let worker = Worker {
            ctx: self.ctx.clone(),
            session: session.clone(),
            config_override: self.cfg.pipeline_override.clone(),
            vggt: self.cfg.vggt.clone(),
            pipeline: None,
            recorder: None,
        };
        std::thread::Builder::new()
            .name(format!("session-{}", &id[..8]))
            .spawn(move || worker.run(rx))
            .map_err(|e| SessionError::Failed(format!("cannot start the session's worker: {e}")))?;
        sessions.insert(id.clone(), session.clone());
        by_request.insert(opts.request_id, id);
        Ok((session, true))
    }

    /// Lists the sessions an earlier server left in the data directory (after applying the
    /// retention): finished logs as CLOSED, logs cut short as INTERRUPTED. Their tokens still
    /// open them (the log keeps the token's digest) and their request ids are not reused.
    /// Returns how many were found.
    pub fn recover(&self) -> usize {
        self.prune_retained();
        let found = super::recovery::scan(&self.cfg.data_dir);
        let mut sessions = self.sessions.lock().unwrap();
        let mut requests = self.recovered_requests.lock().unwrap();
        let mut n = 0;
        for r in found {
            if sessions.contains_key(&r.id) {
                continue;
            }
            if !r.request_id_sha256.is_empty() {
                requests.insert(r.request_id_sha256.clone(), r.id.clone());
            }
            let session = Session::recovered(r);
            sessions.insert(session.id.clone(), Arc::new(session));
            n += 1;
        }
        n
    }

    /// Deletes session folders older than the retention (`ServiceConfig::retain`), never an
    /// open session's; returns how many.
    pub fn prune_retained(&self) -> usize {
        let Some(retain) = self.cfg.retain else {
            return 0;
        };
        let open: std::collections::HashSet<String> = self
            .sessions
            .lock()
            .unwrap()
            .values()
            .filter(|s| s.queue.lock().unwrap().is_some())
            .map(|s| s.id.clone())
            .collect();
        let deleted =
            super::recovery::prune_old(&self.cfg.data_dir, retain, &|id| open.contains(id));
        if !deleted.is_empty() {
            tracing::info!(
                count = deleted.len(),
                "retention: deleted old session folders"
            );
            self.sessions
                .lock()
                .unwrap()
                .retain(|id, _| !deleted.contains(id));
        }
        deleted.len()
    }

    /// The session `id` if `token` is its token.
    pub fn get(&self, id: &str, token: &str) -> Result<Arc<Session>, SessionError> {
        let s = self
            .sessions
            .lock()
            .unwrap()
            .get(id)
            .cloned()
            .ok_or_else(|| SessionError::NotFound(id.to_string()))?;
        s.check_token(token)?;
        Ok(s)
    }

    /// Every session, oldest first.
    pub fn list(&self) -> Vec<SessionSnapshot> {
        self.list_page(usize::MAX, "")
            .expect("an empty page token is valid")
            .0
    }

    /// Up to `page_size` sessions after `page_token` (empty: from the start), oldest first
    /// (by creation time, then id), and the token of the next page (empty on the last). A
    /// token names the last session shown, so pages stay consistent while sessions come and
    /// go.
    pub fn list_page(
        &self,
        page_size: usize,
        page_token: &str,
    ) -> Result<(Vec<SessionSnapshot>, String), SessionError> {
        let after = parse_page_token(page_token)?;
        let mut v: Vec<_> = self
            .sessions
            .lock()
            .unwrap()
            .values()
            .filter(|s| {
                after
                    .as_ref()
                    .is_none_or(|(t, id)| (s.created_at, &s.id) > (*t, id))
            })
            .map(|s| s.snapshot())
            .collect();
        v.sort_by(|a, b| a.created_at.total_cmp(&b.created_at).then(a.id.cmp(&b.id)));
        let more = v.len() > page_size;
        v.truncate(page_size.max(1));
        let next = match v.last() {
            Some(last) if more => page_token_of(last.created_at, &last.id),
            _ => String::new(),
        };
        Ok((v, next))
    }

    /// Closes sessions idle for longer than their timeout (the shorter `unused_timeout` for
    /// those that never received a frame, and failed ones still holding their worker) and
    /// evicts finished ones after `closed_retention`; returns how many were closed.
    pub async fn close_idle(&self) -> usize {
        let idle: Vec<Arc<Session>> = self
            .sessions
            .lock()
            .unwrap()
            .values()
            .filter(|s| {
                let st = s.status.lock().unwrap();
                let timeout = match st.state {
                    SessionState::Created => s.idle_timeout.min(self.cfg.unused_timeout),
                    SessionState::Active => s.idle_timeout,
                    SessionState::Failed if s.queue.lock().unwrap().is_some() => s.idle_timeout,
                    _ => return false,
                };
                st.last_activity.elapsed() > timeout
            })
            .cloned()
            .collect();
        close_all(&idle).await;
        self.evict_finished();
        idle.len()
    }

    /// Drops finished sessions from memory `closed_retention` after they ended; a repeated
    /// request id of theirs is then FAILED_PRECONDITION, never a new session.
    fn evict_finished(&self) {
        let retention = self.cfg.closed_retention;
        self.sessions.lock().unwrap().retain(|_, s| {
            let ended = s.status.lock().unwrap().ended;
            let closed = s.queue.lock().unwrap().is_none();
            !(closed && ended.is_some_and(|t| t.elapsed() > retention))
        });
    }

    /// Stops accepting sessions and frames, then finishes every open session.
    /// Refuses new work, ends every open stream with UNAVAILABLE and finishes every session.
    pub async fn shutdown(&self) {
        self.draining.store(true, Ordering::SeqCst);
        self.streams_end.send_replace(true);
        let all: Vec<Arc<Session>> = self.sessions.lock().unwrap().values().cloned().collect();
        close_all(&all).await;
    }
}

/// Closes sessions concurrently (each finishes on its own worker).
async fn close_all(sessions: &[Arc<Session>]) {
    let tasks: Vec<_> = sessions
        .iter()
        .map(|s| {
            let s = s.clone();
            tokio::spawn(async move { s.close().await })
        })
        .collect();
    for t in tasks {
        let _ = t.await;
    }
}

fn page_token_of(created_at: f64, id: &str) -> String {
    format!("{:016x}{id}", created_at.to_bits())
}

fn parse_page_token(token: &str) -> Result<Option<(f64, String)>, SessionError> {
    if token.is_empty() {
        return Ok(None);
    }
    let bad = || SessionError::InvalidArgument(format!("invalid page_token {}", echo(token)));
    let bits = token.get(..16).ok_or_else(bad)?;
    let bits = u64::from_str_radix(bits, 16).map_err(|_| bad())?;
    Ok(Some((f64::from_bits(bits), token[16..].to_string())))
}

/// Shortest image side a session accepts.
pub const MIN_SIDE: u32 = 16;

/// Checks the client-chosen strings of a create request: a request id long enough to be a
/// secret and short enough to store, a bounded name.
fn validate_labels(opts: &SessionOptions) -> Result<(), SessionError> {
    let n = opts.request_id.len();
    if n == 0 {
        return Err(SessionError::InvalidArgument(
            "request_id is required (it makes CreateSession idempotent)".into(),
        ));
    }
    if !(MIN_REQUEST_ID_LEN..=MAX_REQUEST_ID_LEN).contains(&n) {
        return Err(SessionError::InvalidArgument(format!(
            "request_id has {n} bytes; it must have {MIN_REQUEST_ID_LEN} to {MAX_REQUEST_ID_LEN} \
             (it returns the session's token, so use a random UUID)"
        )));
    }
    if opts.name.len() > MAX_NAME_LEN {
        return Err(SessionError::InvalidArgument(format!(
            "name has {} bytes, at most {MAX_NAME_LEN} are allowed",
            opts.name.len()
        )));
    }
    Ok(())
}

/// The first parameter in which a repeated create request differs from the original, if any.
fn options_difference(first: &SessionOptions, again: &SessionOptions) -> Option<&'static str> {
    if first.name != again.name {
        return Some("name");
    }
    if first.prior != again.prior {
        return Some("prior");
    }
    if first.preset.unwrap_or(Preset::Fast) != again.preset.unwrap_or(Preset::Fast) {
        return Some("preset");
    }
    let same_k = match (&first.intrinsics, &again.intrinsics) {
        (None, None) => true,
        (Some(a), Some(b)) => a == b,
        _ => false,
    };
    if !same_k {
        return Some("camera (intrinsics)");
    }
    if first.max_gaussians != again.max_gaussians
        || first.max_frame_bytes != again.max_frame_bytes
        || first.idle_timeout != again.idle_timeout
    {
        return Some("set of limits");
    }
    None
}

/// Intrinsics a session can run on.
pub fn validate_intrinsics(k: &PinholeIntrinsics, max_pixels: u64) -> Result<(), SessionError> {
    let finite = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite());
    if !finite || k.fx <= 0.0 || k.fy <= 0.0 || k.width < MIN_SIDE || k.height < MIN_SIDE {
        return Err(SessionError::InvalidArgument(format!(
            "invalid intrinsics {k:?}: focal lengths must be positive and both sides at least \
             {MIN_SIDE} px"
        )));
    }
    // Finite but absurd values (fx = 5e-324, cx = -1e300) used to give an empty map: a real
    // camera's field of view lies between 1° and 170° on each axis, its pixels are not more
    // than 2:1 from square, and its principal point is inside the image.
    let fov = |f: f64, side: u32| 2.0 * (side as f64 / (2.0 * f)).atan().to_degrees();
    let (fov_x, fov_y) = (fov(k.fx, k.width), fov(k.fy, k.height));
    if !(1.0..=170.0).contains(&fov_x) || !(1.0..=170.0).contains(&fov_y) {
        return Err(SessionError::InvalidArgument(format!(
            "intrinsics fx {} fy {} give a {fov_x:.3}° x {fov_y:.3}° field of view for {}x{}; a \
             camera's lies between 1° and 170° (are the focal lengths in pixels, at this \
             resolution?)",
            k.fx, k.fy, k.width, k.height
        )));
    }
    if !(0.5..=2.0).contains(&(k.fx / k.fy)) {
        return Err(SessionError::InvalidArgument(format!(
            "intrinsics fx {} and fy {} differ by more than 2:1",
            k.fx, k.fy
        )));
    }
    if !(0.0..=k.width as f64).contains(&k.cx) || !(0.0..=k.height as f64).contains(&k.cy) {
        return Err(SessionError::InvalidArgument(format!(
            "principal point ({}, {}) lies outside the {}x{} image",
            k.cx, k.cy, k.width, k.height
        )));
    }
    // The fast preset works at most 160 px wide; the other side must stay usable there.
    let aspect = k.width.max(k.height) as f64 / k.width.min(k.height) as f64;
    if aspect > 8.0 {
        return Err(SessionError::InvalidArgument(format!(
            "{}x{} is too elongated (aspect ratio above 8)",
            k.width, k.height
        )));
    }
    if k.width as u64 * k.height as u64 > max_pixels {
        return Err(SessionError::ResourceExhausted(format!(
            "{}x{} exceeds the server's {max_pixels} pixels per frame",
            k.width, k.height
        )));
    }
    Ok(())
}

/// World-from-camera of a world→camera pose (the wire and TUM convention).
pub fn world_from_camera(t_cw: &Se3) -> Se3 {
    t_cw.inverse()
}
