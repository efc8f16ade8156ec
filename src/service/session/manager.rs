//! The server's sessions: creation (idempotent per request id), lookup by token, listing,
//! idle closing, eviction, recovery after a restart and shutdown.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::mpsc;

use crate::gpu::GpuContext;
use crate::run::Preset;
use crate::service::metrics::{Gauges, Metrics};
use crate::service::throttle::{LogThrottle, RateLimiter};

use super::validate::{options_difference, validate_intrinsics, validate_labels};
use super::worker::Worker;
use super::{
    digest_matches, echo, random_hex, sha256_hex, unix_now, ServiceConfig, Session, SessionError,
    SessionOptions, SessionPrior, SessionSnapshot, SessionState, Status, EVENT_BUFFER,
};

/// Page size of a list call that names none (REST and gRPC).
pub const DEFAULT_PAGE_SIZE: usize = 100;
/// Largest page a list call gets, whatever it asks.
pub const MAX_PAGE_SIZE: usize = 1000;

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
    metrics: Arc<Metrics>,
    /// Session creations per client (`ServiceConfig::create_rate`).
    creations: Option<RateLimiter>,
    /// Ids of sessions deleted over REST, so their request ids say so.
    deleted: Mutex<std::collections::HashSet<String>>,
    /// Bounds the WARN lines refused requests write.
    refusals: LogThrottle,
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
            ctx,
            sessions: Mutex::new(HashMap::new()),
            by_request: Mutex::new(HashMap::new()),
            recovered_requests: Mutex::new(HashMap::new()),
            draining: AtomicBool::new(false),
            streams_end: tokio::sync::watch::channel(false).0,
            active_streams: Default::default(),
            metrics: Arc::default(),
            decodes: tokio::sync::Semaphore::new(
                2 * std::thread::available_parallelism().map_or(2, |n| n.get()),
            ),
            creations: cfg
                .create_rate
                .map(|(rate, burst)| RateLimiter::new(rate, burst)),
            deleted: Default::default(),
            refusals: LogThrottle::new(std::time::Duration::from_secs(10), 20),
            cfg,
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
        self.create_for(None, opts)
    }

    /// [`Self::create`] on behalf of `client` (its API key, else its address): a new session
    /// takes one of the client's creation tokens (`ServiceConfig::create_rate`); repeating
    /// a request id does not.
    pub fn create_for(
        &self,
        client: Option<&str>,
        opts: SessionOptions,
    ) -> Result<(Arc<Session>, bool), SessionError> {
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
        if opts.prior == SessionPrior::Reference && self.cfg.reference_prior.is_none() {
            return Err(SessionError::FailedPrecondition(
                "this server offers no reference prior (an evaluation tool: start it with                  `geogs serve --reference-prior DATASET`)"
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
            let fate = if self.deleted.lock().unwrap().contains(id) {
                "was deleted with its files"
            } else {
                "has finished and left the server's memory (its files stay in the data \
                 directory)"
            };
            return Err(SessionError::FailedPrecondition(format!(
                "the session created with this request_id ({id}) {fate}; use a new request_id \
                 for a new session"
            )));
        }
        if let (Some(client), Some(limiter)) = (client, &self.creations) {
            if let Err(wait) = limiter.take(client) {
                self.metrics
                    .sessions_rate_limited
                    .fetch_add(1, Ordering::Relaxed);
                let (rate, burst) = self.cfg.create_rate.unwrap_or_default();
                return Err(SessionError::ResourceExhausted(format!(
                    "this client creates sessions faster than the server allows ({rate} a \
                     second, {burst} at once); retry in {wait:.1} s"
                )));
            }
        }
        // Sessions recovered after a restart (closed or interrupted) hold no worker.
        let open = sessions.values().filter(|s| s.is_open()).count();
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
        let (control_tx, control_rx) = mpsc::unbounded_channel();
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
                last_pose: None,
                stages: None,
                loops: Default::default(),
                unfinished: None,
                latest_frame: None,
            }),
            queue: Mutex::new(Some(tx)),
            control: Some(control_tx),
            submit: tokio::sync::Mutex::new(()),
            metrics: self.metrics.clone(),
            events: tokio::sync::broadcast::channel(EVENT_BUFFER).0,
            results: Mutex::new(Default::default()),
            cut: Default::default(),
            worker_done: tokio::sync::watch::Sender::new(false),
            id: id.clone(),
        });
        let worker = Worker {
            ctx: self.ctx.clone(),
            session: session.clone(),
            config_override: self.cfg.pipeline_override.clone(),
            vggt: self.cfg.vggt.clone(),
            reference_prior: self.cfg.reference_prior.clone(),
            megaloc: self.cfg.megaloc.clone(),
            pipeline: None,
            held_updates: Vec::new(),
            recorder: None,
            metrics: self.metrics.clone(),
        };
        std::thread::Builder::new()
            .name(format!("session-{}", &id[..8]))
            .spawn(move || worker.run(rx, control_rx))
            .map_err(|e| SessionError::Failed(format!("cannot start the session's worker: {e}")))?;
        sessions.insert(id.clone(), session.clone());
        by_request.insert(opts.request_id, id);
        self.metrics
            .sessions_created
            .fetch_add(1, Ordering::Relaxed);
        // Never the token or the request id: both are secrets.
        tracing::info!(
            session = %session.id,
            name = %echo(&session.name),
            prior = ?session.requested.prior,
            "session created"
        );
        Ok((session, true))
    }

    /// Lists the sessions an earlier server left in the data directory (after applying the
    /// retention): finished logs as CLOSED, logs cut short as INTERRUPTED. Their tokens still
    /// open them (the log keeps the token's digest) and their request ids are not reused.
    /// Returns how many were found.
    pub fn recover(&self) -> usize {
        self.prune_retained();
        let found = crate::service::recovery::scan(&self.cfg.data_dir);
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
            let session = Session::recovered(r, self.metrics.clone());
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
        let deleted = crate::service::recovery::prune_old(&self.cfg.data_dir, retain, &|id| {
            open.contains(id)
        });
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

    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    /// The gauges `/metrics` reads from the sessions in memory.
    pub fn gauges(&self) -> Gauges {
        use SessionState as S;
        let states = [
            (S::Created, "created"),
            (S::Active, "active"),
            (S::Closing, "closing"),
            (S::Closed, "closed"),
            (S::Failed, "failed"),
            (S::Interrupted, "interrupted"),
        ];
        let mut counts = [0usize; 6];
        let (mut queued, mut gaussians) = (0usize, 0u64);
        let mut session_device_s = Vec::new();
        for s in self.sessions.lock().unwrap().values() {
            let st = s.status.lock().unwrap();
            if let Some(i) = states.iter().position(|(k, _)| *k == st.state) {
                counts[i] += 1;
            }
            gaussians += st.gaussians;
            if let Some(t) = &st.stages {
                session_device_s.push((s.id.clone(), t.mapping_device_ms / 1e3));
            }
            if let Some(q) = s.queue.lock().unwrap().as_ref() {
                queued += q.max_capacity() - q.capacity();
            }
        }
        session_device_s.sort_by(|a, b| a.0.cmp(&b.0));
        Gauges {
            sessions: states.iter().map(|s| s.1).zip(counts).collect(),
            queued_frames: queued,
            gaussians,
            draining: self.is_draining(),
            turns: self.ctx.turns().stats(),
            session_device_s,
        }
    }

    /// The GPU the sessions share (renders of finished sessions use it too).
    pub fn gpu(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Whether `secret` is the server's API key (never, without one).
    pub fn is_api_key(&self, secret: &str) -> bool {
        match &self.cfg.api_key {
            Some(key) => !secret.is_empty() && digest_matches(secret, &sha256_hex(key)),
            None => false,
        }
    }

    /// The session `id` if `secret` is its token or the server's API key.
    pub fn authorize(&self, id: &str, secret: &str) -> Result<Arc<Session>, SessionError> {
        let r = if self.is_api_key(secret) {
            self.sessions
                .lock()
                .unwrap()
                .get(id)
                .cloned()
                .ok_or_else(|| SessionError::NotFound(id.to_string()))
        } else {
            self.get(id, secret)
        };
        if let Err(e) = &r {
            // The reason, never the secret that was tried.
            if let Some(suppressed) = self.refusals.allow() {
                tracing::warn!(session = %super::echo(id), reason = %e, suppressed, "refused");
            }
        }
        r
    }

    /// The one rule for calls that are not about one session (create, list), REST and gRPC
    /// alike: open without an API key configured, else only with the key. A refusal is logged
    /// (never the secret that was tried).
    pub fn admit(&self, call: &str, secret: &str) -> Result<(), SessionError> {
        if self.cfg.api_key.is_none() || self.is_api_key(secret) {
            return Ok(());
        }
        let given = !secret.is_empty();
        self.refused_api_key(call, given);
        Err(SessionError::ApiKeyRequired { given })
    }

    /// Logs a call refused for want of the server's API key (never the key that was tried).
    fn refused_api_key(&self, call: &str, given: bool) {
        if let Some(suppressed) = self.refusals.allow() {
            tracing::warn!(
                call,
                reason = if given { "wrong API key" } else { "no API key" },
                suppressed,
                "refused"
            );
        }
    }

    /// Whether a new session would be accepted now (readiness).
    pub fn has_capacity(&self) -> bool {
        !self.is_draining() && self.open_sessions() < self.cfg.max_sessions
    }

    fn open_sessions(&self) -> usize {
        self.sessions
            .lock()
            .unwrap()
            .values()
            .filter(|s| s.is_open())
            .count()
    }

    /// Forgets session `id` (after it was closed and its files deleted); its request id stays
    /// taken and says the session was deleted.
    pub fn remove(&self, id: &str) -> Option<Arc<Session>> {
        self.deleted.lock().unwrap().insert(id.to_string());
        self.sessions.lock().unwrap().remove(id)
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

    /// The page size a list call gets for the one it asked (`None` or 0: the default), REST
    /// and gRPC alike.
    pub fn page_size(requested: Option<u64>) -> usize {
        match requested {
            None | Some(0) => DEFAULT_PAGE_SIZE,
            Some(n) => (n as usize).min(MAX_PAGE_SIZE),
        }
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

    /// Cuts every session's optimisation short (the drain deadline): sessions still mapping
    /// or in their final adjustment finish with the map as it stands, marked finishable.
    pub fn cut_all_short(&self) {
        let all: Vec<Arc<Session>> = self.sessions.lock().unwrap().values().cloned().collect();
        for s in &all {
            s.cut_short();
        }
        if !all.is_empty() {
            tracing::info!(
                sessions = all.len(),
                "drain deadline: optimisation cut short, sessions finish as they stand"
            );
        }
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
