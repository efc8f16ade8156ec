//! Sessions: one [`Pipeline`] per session on its own worker thread, every session on the one
//! shared GPU device. Frames reach a worker through a bounded queue; the gRPC side awaits room
//! in it before reading the next message, so a slow session slows only its own client (HTTP/2
//! flow control does the rest). Nothing here knows about gRPC: errors are [`SessionError`]s,
//! mapped to statuses once in `service::grpc`.

use crate::outputs::OutputDir;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use tokio::sync::{mpsc, oneshot};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::prior::vggt::VggtModel;
use crate::run::Preset;
use crate::slam::cut::{CutShort, SkippedSteps};
use crate::slam::pipeline::{ConfigPatch, FrameInput, FrameOutput, StageTimes};
use ::image::RgbImage;

use super::metrics::Metrics;

mod manager;
mod validate;
pub mod view;
mod worker;

pub use manager::{SessionManager, StreamGuard};
pub use validate::{validate_intrinsics, world_from_camera, MIN_SIDE};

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
    /// Laid over each session's preset configuration (`--pipeline-config`; the working
    /// resolution still follows the preset); for tests and tuning.
    pub pipeline_override: Option<ConfigPatch>,
    /// The VGGT model monocular sessions share (`--model vggt=PATH`); without it they are
    /// refused.
    pub vggt: Option<Arc<VggtModel>>,
    /// The evaluation-only reference prior PRIOR_REFERENCE sessions use; without it they are
    /// refused.
    pub reference_prior: Option<ReferencePriorSource>,
    /// The MegaLoc model sessions recognise places with (`--model megaloc=PATH`); without
    /// it, the model-free descriptor.
    pub megaloc: Option<Arc<crate::prior::megaloc::MegaLocModel>>,
    /// The server's API key (`--api-key` / `GEOGS_API_KEY`): when set, creating and listing
    /// sessions need it, and it opens every session as its token does.
    pub api_key: Option<String>,
    /// Largest render served over REST, in pixels (larger: 413).
    pub max_render_pixels: u64,
    /// Renders in flight at once, server-wide (more: 429): each holds GPU buffers.
    pub max_concurrent_renders: usize,
    /// What one connection may hold and how many there may be (both listeners).
    pub connections: crate::service::conn::ConnectionLimits,
    /// Sessions one client (API key, else peer address) may create per second, and at once
    /// (`--create-rate`, `--create-burst`); `None`: no limit.
    pub create_rate: Option<(f64, u32)>,
    /// How long a frame stream may take to send its `open` message (`--open-timeout-s`).
    pub open_timeout: Duration,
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
            reference_prior: None,
            megaloc: None,
            api_key: None,
            max_render_pixels: 2048 * 2048,
            max_concurrent_renders: 4,
            connections: Default::default(),
            // Two a second with a burst of 20: a client creates a session per recording,
            // never hundreds (the churn probe of issue 36 created 300 in 14 s).
            create_rate: Some((2.0, 20)),
            open_timeout: Duration::from_secs(30),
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
    /// A call that is not about one session (create, list) on a server with an API key,
    /// without it (`given: false`) or with another secret.
    #[error("{}", if *.given { "wrong API key" } else { "this call needs the server's API key (`authorization: Bearer KEY`)" })]
    ApiKeyRequired { given: bool },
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
    /// Monocular RGB on the evaluation-only reference prior of the server's dataset
    /// (`geogs serve --reference-prior DIR`).
    Reference,
}

impl SessionPrior {
    /// Frames come without depth; the prior gives the camera.
    pub fn is_monocular(self) -> bool {
        self != Self::DepthSensor
    }
}

/// The evaluation-only reference prior a server offers (`geogs serve --reference-prior`):
/// session frame i's reference is `dataset`'s frame i.
#[derive(Clone)]
pub struct ReferencePriorSource {
    pub dataset: Arc<dyn crate::dataset::Dataset + Send + Sync>,
    pub params: crate::prior::reference::ReferenceParams,
}

impl std::fmt::Debug for ReferencePriorSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReferencePriorSource")
            .field("dataset", &self.dataset.root())
            .field("params", &self.params)
            .finish()
    }
}

/// Longest client-chosen text echoed back in an error: a status message must stay far below
/// the HTTP/2 metadata limit however long the input was.
pub const MAX_ECHO: usize = 64;

/// `s` as a quoted, escaped literal (Rust's `{:?}`), cut to [`MAX_ECHO`] bytes (at a character
/// boundary) with the original length named. Every client-chosen string that reaches a log
/// line or an error message goes through here: a newline in it cannot start a forged log line,
/// nor an ANSI escape recolour a terminal.
pub fn echo(s: &str) -> String {
    if s.len() <= MAX_ECHO {
        return format!("{s:?}");
    }
    let mut end = MAX_ECHO;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{:?}… ({} bytes)", &s[..end], s.len())
}

/// A request id is a secret-equivalent (it returns the session's token), so it must be long
/// enough not to be guessed: a UUID (36) or 32 hex digits fit.
pub const MIN_REQUEST_ID_LEN: usize = 16;
pub const MAX_REQUEST_ID_LEN: usize = 128;
/// Session names are labels for listings, not documents.
pub const MAX_NAME_LEN: usize = 256;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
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
    /// RGB-D sessions: how far mapping may fall behind tracking, and what happens then.
    pub live: crate::slam::live::LiveConfig,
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
#[derive(Clone, Debug)]
pub struct FrameReport {
    pub sequence: u64,
    /// The map has reached the session's Gaussian limit and no longer grows.
    pub map_full: bool,
    pub output: FrameOutput,
    pub gaussians: u64,
    pub queue_depth: u32,
    pub dropped: u64,
    pub processing_ms: f64,
    /// Loop closure in the session so far.
    pub loops: LoopCounts,
    /// This keyframe closed a loop: how long the correction took (ms).
    pub loop_correction_ms: Option<f64>,
    /// Keyframes whose poses mapping revised since the previous result (mapping behind
    /// tracking), merged.
    pub keyframes_updated: Option<std::sync::Arc<KeyframeRevision>>,
    /// The frame index of the keyframe this frame's pose follows.
    pub anchor_index: usize,
    /// Keyframes handed to mapping but not mapped yet after this frame.
    pub mapping_lag: u32,
    /// Held keyframes a newer one replaced, so far (`Overload::SkipKeyframes`).
    pub keyframes_skipped: u64,
    /// Keyframes held for mapping after this frame (`Overload::SkipKeyframes`).
    pub keyframes_held: u32,
    /// Held keyframes that became keyframes at this frame (frame indices): the frames from
    /// each on are anchored at it.
    pub keyframes_from_held: Vec<usize>,
}

/// Revised keyframe poses, several mapper reports merged (each keyframe at its latest pose).
#[derive(Clone, Debug, Default)]
pub struct KeyframeRevision {
    /// (frame index, timestamp, pose), by frame index.
    pub keyframes: Vec<(usize, f64, crate::geometry::Se3)>,
    pub loop_closed: bool,
    /// Frame indices of the keyframes whose mapping finished.
    pub mapped: Vec<usize>,
}

impl KeyframeRevision {
    /// Merges `updates` (oldest first): `None` when there are none.
    pub fn merge(updates: &[crate::slam::live::KeyframesUpdated]) -> Option<Self> {
        if updates.is_empty() {
            return None;
        }
        let mut latest = std::collections::BTreeMap::new();
        let mut r = Self::default();
        for u in updates {
            for &(index, timestamp, t_cw) in &u.keyframes {
                latest.insert(index, (index, timestamp, t_cw));
            }
            r.loop_closed |= u.loop_closed;
            r.mapped.push(u.mapped_frame);
        }
        r.keyframes = latest.into_values().collect();
        Some(r)
    }
}

impl FrameReport {
    /// How the pose was found, as the wire names it (`FrameResult.tracking`).
    pub fn tracking_name(&self) -> String {
        serde_json::to_value(self.output.tracking)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    }
}

/// Loop closure in a session so far (all zero when it is off).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct LoopCounts {
    /// Candidates above the place-recognition threshold that were verified.
    pub found: u64,
    /// Loops in the pose graph.
    pub accepted: u64,
    /// Candidates that failed verification or whose edge the pose graph rejected.
    pub rejected: u64,
    /// Corrections applied to keyframes, frames and the map.
    pub corrections: u64,
    /// The longest time a correction held up the session's frames (ms).
    pub max_correction_ms: f64,
    /// The place descriptor (`gradient-thumbnail` or `megaloc`); `None` while loop closure is
    /// off or the pipeline has not started.
    #[schema(value_type = Option<String>)]
    pub place_descriptor: Option<&'static str>,
}

impl LoopCounts {
    pub fn new(l: &crate::slam::loop_closure::LoopStats, descriptor: &'static str) -> Self {
        Self {
            found: l.candidates as u64,
            accepted: l.accepted as u64,
            rejected: l.rejected as u64,
            corrections: l.corrections as u64,
            max_correction_ms: l.max_correction_ms,
            place_descriptor: Some(descriptor),
        }
    }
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
    /// The newest resolved frame's timestamp and pose (world→camera).
    pub last_pose: Option<(f64, Se3)>,
    pub stages: Option<StageTimes>,
    pub loops: LoopCounts,
    /// The shutdown deadline cut the session's optimisation short (outputs as the map stood;
    /// `geogs replay` finishes RGB-D sessions): what was left undone.
    pub unfinished: Option<SkippedSteps>,
}

/// What a stream's forwarder hears from the session's worker, in order.
#[derive(Debug)]
pub enum Reply {
    /// Boxed: a report is large beside a gap.
    Result(Result<Box<FrameReport>, SessionError>),
    /// Answers that could not be held for a client that stopped reading.
    Gap(ResultsGap),
}

/// Consecutive frames of a stream whose results were not sent (the client read too slowly):
/// they are in [`Session::results`] (REST `…/frames?from=`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResultsGap {
    pub from_sequence: u64,
    pub to_sequence: u64,
    /// Results left out.
    pub count: u64,
}

impl ResultsGap {
    fn of(sequence: u64) -> Self {
        Self {
            from_sequence: sequence,
            to_sequence: sequence,
            count: 1,
        }
    }

    fn extend(&mut self, sequence: u64) {
        self.to_sequence = self.to_sequence.max(sequence);
        self.count += 1;
    }
}

/// Answers a stream can hold for a client that does not read them; past it they become a
/// [`ResultsGap`].
pub const REPLY_BUFFER: usize = 64;

/// The worker's side of a stream's answers. It never waits for the client (a stalled reader
/// must not stall the worker, closing or shutdown): a result with no room is left out, the
/// run left out is announced as a gap as soon as there is room again (or when the stream's
/// answers end), and the results stay fetchable from the session. An error with no room is
/// kept (not folded into a gap): it follows the gap, and nothing is sent after it, as the
/// first error ends the stream.
#[derive(Clone)]
pub struct ReplySender {
    tx: mpsc::Sender<Reply>,
    pending: Arc<Mutex<Pending>>,
    metrics: Option<Arc<Metrics>>,
}

/// What a stream's answers hold back while the client reads too slowly.
#[derive(Default)]
struct Pending {
    gap: Option<ResultsGap>,
    error: Option<SessionError>,
}

impl Pending {
    /// The next held-back answer, in order: the gap, then the error.
    fn take(&mut self) -> Option<Reply> {
        match self.gap.take() {
            Some(g) => Some(Reply::Gap(g)),
            None => self.error.take().map(|e| Reply::Result(Err(e))),
        }
    }
}

/// The forwarder's side of [`ReplySender`].
pub struct Replies {
    rx: mpsc::Receiver<Reply>,
    pending: Arc<Mutex<Pending>>,
}

impl ReplySender {
    pub fn channel(metrics: Option<Arc<Metrics>>) -> (Self, Replies) {
        let (tx, rx) = mpsc::channel(REPLY_BUFFER);
        let pending = Arc::new(Mutex::new(Pending::default()));
        (
            Self {
                tx,
                pending: pending.clone(),
                metrics,
            },
            Replies { rx, pending },
        )
    }

    /// Delivers the answer to frame `sequence`, or holds it back (see [`ReplySender`]).
    pub fn deliver(&self, sequence: u64, answer: Result<FrameReport, SessionError>) {
        use mpsc::error::TrySendError;
        let mut p = self.pending.lock().unwrap();
        if p.error.is_some() {
            // The stream ends with that error; nothing follows it.
            return;
        }
        if let Some(g) = p.gap {
            match self.tx.try_send(Reply::Gap(g)) {
                Ok(()) => p.gap = None,
                Err(TrySendError::Closed(_)) => return,
                Err(TrySendError::Full(_)) => {}
            }
        }
        let answer = if p.gap.is_none() {
            match self.tx.try_send(Reply::Result(answer.map(Box::new))) {
                Ok(()) | Err(TrySendError::Closed(_)) => return,
                Err(TrySendError::Full(Reply::Result(a))) => a.map(|r| *r),
                Err(TrySendError::Full(Reply::Gap(_))) => unreachable!("a result was sent"),
            }
        } else {
            answer
        };
        match answer {
            Err(e) => p.error = Some(e),
            Ok(_) => {
                match p.gap.as_mut() {
                    Some(g) => g.extend(sequence),
                    None => p.gap = Some(ResultsGap::of(sequence)),
                }
                if let Some(m) = &self.metrics {
                    m.results_gapped
                        .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
            }
        }
    }
}

impl Replies {
    /// The next answer: what is queued, then what was held back as soon as the queue is empty
    /// (the worker sends nothing past a held-back answer, so it follows every answer queued
    /// before it); after the last answer what is still held back; then `None`.
    pub async fn next(&mut self) -> Option<Reply> {
        use mpsc::error::TryRecvError;
        {
            // Under the lock every send happens under, so that "the queue is empty" and
            // "this is held back" are one observation.
            let mut p = self.pending.lock().unwrap();
            match self.rx.try_recv() {
                Ok(r) => return Some(r),
                Err(TryRecvError::Disconnected) => return p.take(),
                Err(TryRecvError::Empty) => {}
            }
            if let Some(r) = p.take() {
                return Some(r);
            }
        }
        match self.rx.recv().await {
            Some(r) => Some(r),
            None => self.pending.lock().unwrap().take(),
        }
    }
}

/// Frame results a session keeps for REST `…/frames` (a client that missed some, or reads
/// them afterwards): about 200 bytes each, the newest this many.
pub const RESULT_HISTORY: usize = 20_000;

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
    /// The newest resolved frame's timestamp and pose (world→camera).
    last_pose: Option<(f64, Se3)>,
    /// Mean stage times per keyframe so far.
    stages: Option<StageTimes>,
    loops: LoopCounts,
    /// The shutdown deadline cut its optimisation short: what was left undone.
    unfinished: Option<SkippedSteps>,
    /// The newest frame the worker took up, reduced to at most [`THUMBNAIL_WIDTH`] wide (the viewer's
    /// "latest frame"); `None` before the first frame and for sessions recovered after a
    /// restart.
    latest_frame: Option<Arc<RgbImage>>,
}

/// The width of [`Session::latest_frame`]'s thumbnail, at most.
pub const THUMBNAIL_WIDTH: u32 = 160;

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
    /// Renders, trajectories and map reads for the worker, served ahead of queued frames;
    /// `None` for sessions recovered after a restart (no worker).
    control: Option<mpsc::UnboundedSender<view::Control>>,
    /// Serialises frame submission so that sequence checks and queue order agree.
    submit: tokio::sync::Mutex<()>,
    /// The server's counters.
    metrics: Arc<Metrics>,
    /// Per-frame results and the end of the session, for any number of watchers (REST
    /// server-sent events); a watcher that falls behind skips events, never slows the worker.
    events: tokio::sync::broadcast::Sender<SessionEvent>,
    /// The newest [`RESULT_HISTORY`] frame results, oldest first.
    results: Mutex<std::collections::VecDeque<FrameReport>>,
    /// Shared with the session's pipeline: a drain deadline cuts its optimisation short.
    cut: CutShort,
    /// True once the worker has stopped (always, for recovered sessions): what a second
    /// closer waits for.
    worker_done: tokio::sync::watch::Sender<bool>,
}

/// What a session's watchers are told.
#[derive(Clone, Debug)]
pub enum SessionEvent {
    Frame(Box<FrameReport>),
    /// Keyframe poses revised after the last frame's result: at close, every keyframe's final
    /// pose (held keyframes mapped at close included), before `Ended`.
    KeyframesUpdated(std::sync::Arc<KeyframeRevision>),
    /// The session closed or failed; no event follows.
    Ended(SessionState),
}

/// Events a slow watcher may fall behind by before it skips some.
pub const EVENT_BUFFER: usize = 256;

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

/// Whether `secret`'s SHA-256 is `digest_hex`, compared in constant time (secrets must not
/// leak through timing).
pub fn digest_matches(secret: &str, digest_hex: &str) -> bool {
    let given = sha256_hex(secret);
    let (a, b) = (given.as_bytes(), digest_hex.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// 128 random bits as hex, from the OS.
pub fn random_hex() -> String {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b).expect("the OS random source is available");
    b.iter().map(|x| format!("{x:02x}")).collect()
}

impl Session {
    /// A session from before a restart: finished, with no worker.
    fn recovered(r: super::recovery::Recovered, metrics: Arc<Metrics>) -> Self {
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
                frames_processed: r.processed,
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
                last_pose: None,
                stages: None,
                loops: LoopCounts::default(),
                unfinished: r.unfinished,
                latest_frame: None,
            }),
            queue: Mutex::new(None),
            control: None,
            submit: tokio::sync::Mutex::new(()),
            metrics,
            events: tokio::sync::broadcast::channel(1).0,
            results: Mutex::new(Default::default()),
            cut: CutShort::default(),
            worker_done: tokio::sync::watch::Sender::new(true),
        }
    }

    /// Keeps a frame's result for [`Self::results`] and tells the watchers.
    fn keep_result(&self, r: &FrameReport) {
        let mut kept = self.results.lock().unwrap();
        if kept.len() == RESULT_HISTORY {
            kept.pop_front();
        }
        kept.push_back(r.clone());
        drop(kept);
        let _ = self.events.send(SessionEvent::Frame(Box::new(r.clone())));
    }

    /// Up to `limit` kept results of frames with sequence numbers from `from_sequence` on,
    /// oldest first, and the oldest sequence number still kept (`None`: none kept).
    pub fn results(&self, from_sequence: u64, limit: usize) -> (Vec<FrameReport>, Option<u64>) {
        let kept = self.results.lock().unwrap();
        let oldest = kept.front().map(|r| r.sequence);
        let start = kept.partition_point(|r| r.sequence < from_sequence);
        (kept.range(start..).take(limit).cloned().collect(), oldest)
    }

    /// Subscribes to the session's events from now on; `None` once it has ended (nothing will
    /// come).
    pub fn watch(&self) -> Option<tokio::sync::broadcast::Receiver<SessionEvent>> {
        let rx = self.events.subscribe();
        self.is_live().then_some(rx)
    }

    /// Whether frames can still come (not closed, failed or recovered).
    fn is_live(&self) -> bool {
        !matches!(
            self.status.lock().unwrap().state,
            SessionState::Closed | SessionState::Failed | SessionState::Interrupted
        )
    }

    /// Whether the session counts against the server's session limit.
    fn is_open(&self) -> bool {
        self.is_live()
    }

    pub fn token(&self) -> &str {
        &self.token
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The session's folder and the names of its files.
    pub fn files(&self) -> OutputDir {
        OutputDir::new(&self.dir)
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

    /// The size a frame's image must have, known before anything is decoded: the session's
    /// (see [`Self::expected_size`]); for an RGB-D session without a camera yet, the size of
    /// the camera the frame carries, which it must (issue 36: a 4096×4096 PNG with 160×120
    /// intrinsics was decoded before it was refused). `None`: only the server's pixel limit
    /// applies (a monocular session's first frame).
    pub fn size_to_expect(
        &self,
        frame: &super::proto::Frame,
    ) -> Result<Option<(u32, u32)>, SessionError> {
        if let Some(size) = self.expected_size() {
            return Ok(Some(size));
        }
        if self.requested.prior.is_monocular() {
            return Ok(None);
        }
        match &frame.intrinsics {
            Some(k) => Ok(Some((k.width, k.height))),
            None => Err(SessionError::InvalidArgument(NO_CAMERA_YET.into())),
        }
    }

    /// The camera the session's frames must have, once known.
    pub fn intrinsics(&self) -> Option<PinholeIntrinsics> {
        self.status.lock().unwrap().intrinsics
    }

    /// The newest frame the worker took up, as a thumbnail (at most [`THUMBNAIL_WIDTH`] wide).
    pub fn latest_frame(&self) -> Option<Arc<RgbImage>> {
        self.status.lock().unwrap().latest_frame.clone()
    }

    /// Keeps `rgb` (the frame the worker takes up) as the session's latest frame, reduced.
    pub(crate) fn set_latest_frame(&self, rgb: &RgbImage) {
        let (w, h) = rgb.dimensions();
        let thumb = if w > THUMBNAIL_WIDTH {
            let th = ((h as u64 * THUMBNAIL_WIDTH as u64) / w.max(1) as u64).max(1) as u32;
            ::image::imageops::thumbnail(rgb, THUMBNAIL_WIDTH, th)
        } else {
            rgb.clone()
        };
        self.status.lock().unwrap().latest_frame = Some(Arc::new(thumb));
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
            last_pose: s.last_pose,
            stages: s.stages.clone(),
            loops: s.loops,
            unfinished: s.unfinished,
        }
    }

    /// Cuts the session's optimisation short (the server's drain deadline): its pipeline
    /// stops optimising before the next step and the session finishes as it stands.
    pub(crate) fn cut_short(&self) {
        self.cut.cut();
    }

    fn check_token(&self, token: &str) -> Result<(), SessionError> {
        if token.is_empty() {
            return Err(SessionError::MissingToken);
        }
        // A session recovered after a restart knows only its token's digest.
        if !digest_matches(token, &self.token_sha256) {
            return Err(SessionError::WrongToken);
        }
        Ok(())
    }

    /// Counts a frame the service refused before it reached the pipeline.
    pub fn count_dropped(&self) {
        self.metrics
            .frames_refused
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let mut s = self.status.lock().unwrap();
        s.frames_dropped += 1;
    }

    /// Checks a decoded frame against the session (state, camera, order) and queues it; waits
    /// while the queue is full. The answer arrives on `reply`.
    pub async fn submit(
        &self,
        frame: DecodedFrame,
        reply: ReplySender,
    ) -> Result<(), SessionError> {
        // One frame at a time per session, so frames are admitted and queued in one order.
        let _order = self.submit.lock().await;
        self.admit(&frame)?;
        self.enqueue(frame, reply).await
    }

    /// Admits a frame into the session, or says why not: a session that no longer takes
    /// frames, or a frame that fails [`check_frame`](Self::check_frame) (counted as refused).
    /// An admitted frame is counted as received and sets the session's camera.
    fn admit(&self, frame: &DecodedFrame) -> Result<(), SessionError> {
        let mut s = self.status.lock().unwrap();
        match s.state {
            SessionState::Closing | SessionState::Closed | SessionState::Interrupted => {
                return Err(SessionError::Closed(self.id.clone()))
            }
            SessionState::Failed => {
                return Err(SessionError::Failed(s.error.clone().unwrap_or_default()))
            }
            _ => {}
        }
        let camera = match self.check_frame(&s, frame) {
            Ok(c) => c,
            Err(e) => {
                tracing::info!(session = %self.id, sequence = frame.sequence, reason = %e, "frame refused");
                self.metrics
                    .frames_refused
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                s.frames_dropped += 1;
                return Err(e);
            }
        };
        match camera {
            Camera::Known(k) => s.intrinsics = Some(k),
            Camera::Size(w, h) => s.frame_size = Some((w, h)),
        }
        s.last_sequence = Some(frame.sequence);
        s.last_timestamp = Some(frame.input.timestamp);
        s.frames_received += 1;
        s.state = SessionState::Active;
        s.last_activity = Instant::now();
        s.last_activity_at = unix_now();
        Ok(())
    }

    /// A frame's checks against the session so far: its camera (see
    /// [`check_camera`](Self::check_camera)), then sequence numbers and timestamps that
    /// increase.
    fn check_frame(&self, s: &Status, frame: &DecodedFrame) -> Result<Camera, SessionError> {
        let camera = self.check_camera(s, frame)?;
        if let Some(last) = s.last_sequence.filter(|&last| frame.sequence <= last) {
            return Err(SessionError::InvalidArgument(format!(
                "sequence {} does not follow {last}",
                frame.sequence
            )));
        }
        let t = frame.input.timestamp;
        if let Some(last) = s.last_timestamp.filter(|&last| t <= last) {
            return Err(SessionError::InvalidArgument(format!(
                "timestamp {t} does not follow the previous frame's {last}: timestamps \
                 must increase (they become the trajectory's)"
            )));
        }
        Ok(camera)
    }

    /// Queues an admitted frame for the session's worker; waits while the queue is full.
    async fn enqueue(&self, frame: DecodedFrame, reply: ReplySender) -> Result<(), SessionError> {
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
        if self.requested.prior.is_monocular() {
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
            (None, None) => return Err(SessionError::InvalidArgument(NO_CAMERA_YET.into())),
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
        if let Some(done) = self.start_close().await? {
            return done.await.unwrap_or_else(|_| {
                Err(SessionError::Failed("the session's worker stopped".into()))
            });
        }
        // Closed, or closing on another caller's behalf (a background close, then shutdown):
        // return only once the worker is done, so that shutdown never exits mid-finish.
        let mut done = self.worker_done.subscribe();
        let _ = done.wait_for(|d| *d).await;
        let s = self.status.lock().unwrap();
        match s.state {
            SessionState::Failed => Err(SessionError::Failed(s.error.clone().unwrap_or_default())),
            _ => Ok(()),
        }
    }

    /// Called once the worker has stopped (its outputs written, or it failed).
    pub(super) fn worker_stopped(&self) {
        self.worker_done.send_replace(true);
    }

    /// Starts finishing the session and returns without waiting for it: the state is CLOSING
    /// from here until the worker has written the outputs (then CLOSED, and watchers get
    /// `end`). Closing a closed (or closing) session is a no-op; a failed one is its error.
    pub async fn close_in_background(&self) -> Result<(), SessionError> {
        self.start_close().await.map(drop)
    }

    /// Takes the queue (no later frame is accepted), marks the session CLOSING and queues
    /// the close after the frames already queued. `None`: it was closed (or is closing)
    /// already; `Some`: answered when the worker has finished.
    async fn start_close(
        &self,
    ) -> Result<Option<oneshot::Receiver<Result<(), SessionError>>>, SessionError> {
        // No frame can be half-submitted while the queue goes away, and a second close waits
        // for the first to finish (shutdown must not return while a session is finishing).
        let _order = self.submit.lock().await;
        let queue = self.queue.lock().unwrap().take();
        let Some(queue) = queue else {
            let s = self.status.lock().unwrap();
            return match s.state {
                SessionState::Failed => {
                    Err(SessionError::Failed(s.error.clone().unwrap_or_default()))
                }
                _ => Ok(None),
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
        Ok(Some(rx))
    }
}

const NO_CAMERA_YET: &str = "the session has no intrinsics yet: the first frame must carry them";

fn same_camera(a: &PinholeIntrinsics, b: &PinholeIntrinsics) -> bool {
    let close = |x: f64, y: f64| (x - y).abs() <= 1e-6 * x.abs().max(1.0);
    (a.width, a.height) == (b.width, b.height)
        && close(a.fx, b.fx)
        && close(a.fy, b.fy)
        && close(a.cx, b.cx)
        && close(a.cy, b.cy)
}
