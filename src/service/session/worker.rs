//! The pipeline side of a session: one thread per session that owns its pipeline and its
//! log, and works through the session's queue of frames. Sessions track on this thread and
//! map on a thread of their own ([`Live`]: RGB-D keyframes, or monocular windows), so that a
//! frame's answer does not wait for the mapping of earlier keyframes.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;

use crate::geometry::Se3;
use crate::gpu::GpuContext;
use crate::outputs::write_outputs;
use crate::prior::reference::{DatasetReference, ReferencePrior};
use crate::prior::vggt::{VggtModel, VggtPrior};
use crate::prior::GeometryPrior;
use crate::service::metrics::Metrics;
use crate::service::proto::foxglove::log::Level;
use crate::service::recorder::Recorder;
use crate::slam::cut::SkippedSteps;
use crate::slam::live::{Live, LiveOutput, MapperSnapshot};
use crate::slam::loop_closure::{LoopConstraint, LoopStats};
use crate::slam::pipeline::prepare_frame;
use crate::slam::pipeline::{Cause, ConfigPatch, FrameOutput, Pipeline, TrackingSource};
use crate::trajectory::Trajectory;

use super::view::{resolve, Control};
use super::{
    sha256_hex, DecodedFrame, FrameReport, Job, KeyframeRevision, LoopCounts, Session,
    SessionError, SessionEvent, SessionPrior, SessionState,
};

/// A session's pipeline: mapping behind tracking (frames are answered as soon as they are
/// tracked) until the session closes, in line after.
pub(super) enum SessionPipeline {
    Inline(Box<Pipeline>),
    Live(Box<dyn Live>),
}

impl SessionPipeline {
    /// Runs `f` on the pipeline itself (a live session's waits for the keyframe being mapped).
    fn read<R>(&self, f: impl FnOnce(&Pipeline) -> R) -> R {
        match self {
            Self::Inline(p) => f(p),
            Self::Live(l) => f(&l.pipeline()),
        }
    }

    fn intrinsics(&self) -> crate::geometry::PinholeIntrinsics {
        match self {
            Self::Inline(p) => *p.intrinsics(),
            Self::Live(l) => *l.intrinsics(),
        }
    }

    fn frames(&self) -> &[FrameOutput] {
        match self {
            Self::Inline(p) => p.frames(),
            Self::Live(l) => l.frames(),
        }
    }

    fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)> {
        match self {
            Self::Inline(p) => p.keyframe_poses(),
            Self::Live(l) => l.keyframe_poses(),
        }
    }
}

/// What the worker's loop received next.
enum Next {
    Control(Control),
    Job(Job),
}

/// What a session's status shows of its pipeline.
#[derive(Default)]
struct Figures {
    gaussians: u64,
    map_full: bool,
    stages: crate::slam::pipeline::StageTimes,
    loops: Option<LoopCounts>,
    last_correction_ms: Option<f64>,
    keyframes_skipped: u64,
}

/// The pipeline side of a session, run on its own thread.
pub(super) struct Worker {
    pub(super) ctx: Arc<GpuContext>,
    pub(super) session: Arc<Session>,
    pub(super) config_override: Option<ConfigPatch>,
    pub(super) vggt: Option<Arc<VggtModel>>,
    pub(super) reference_prior: Option<super::ReferencePriorSource>,
    pub(super) megaloc: Option<Arc<crate::prior::megaloc::MegaLocModel>>,
    pub(super) pipeline: Option<SessionPipeline>,
    /// Keyframe revisions that arrived while a control request waited for mapping: the next
    /// frame's result carries them.
    pub(super) held_updates: Vec<crate::slam::live::KeyframesUpdated>,
    pub(super) recorder: Option<Recorder>,
    pub(super) metrics: Arc<Metrics>,
}

/// Whatever way the worker ends (its close, a failure, a panic), closers waiting for it
/// are released.
impl Drop for Worker {
    fn drop(&mut self) {
        self.session.worker_stopped();
    }
}

impl Worker {
    pub(super) fn run(
        mut self,
        mut rx: mpsc::Receiver<Job>,
        mut control: mpsc::UnboundedReceiver<Control>,
    ) {
        // Everything the session's pipeline logs carries its id.
        let _span = tracing::info_span!("session", id = %self.session.id).entered();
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
        match Recorder::create(&self.session.files().session_log(), &record) {
            Ok(r) => self.recorder = Some(r),
            // Without a log the session would lose data on a crash: refuse to run it.
            Err(e) => {
                let e = self.fail(e);
                while let Some(job) = rx.blocking_recv() {
                    match job {
                        Job::Frame(frame, reply) => reply.deliver(frame.sequence, Err(e.clone())),
                        Job::Close(reply) => {
                            let _ = reply.send(Err(e.clone()));
                            return;
                        }
                    }
                }
                return;
            }
        }
        loop {
            // Control requests (renders, reads) go ahead of queued frames.
            let next = pollster::block_on(async {
                tokio::select! {
                    biased;
                    Some(c) = control.recv() => Some(Next::Control(c)),
                    j = rx.recv() => j.map(Next::Job),
                }
            });
            let Some(next) = next else { break };
            let job = match next {
                Next::Control(c) => {
                    self.serve(c);
                    continue;
                }
                Next::Job(job) => job,
            };
            match job {
                Job::Frame(frame, reply) => {
                    let (queued, sequence) = (rx.len() as u32, frame.sequence);
                    // A bug must fail this session only, not leave it "active" forever.
                    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        self.process(*frame, queued)
                    }))
                    .unwrap_or_else(|_| Err(self.fail("internal error while processing a frame")));
                    // A client that went away just does not get its answer; one that stops
                    // reading gets a gap (see `ReplySender`) and the results stay kept.
                    if let Ok(r) = &result {
                        self.session.keep_result(r);
                    }
                    reply.deliver(sequence, result);
                }
                Job::Close(reply) => {
                    let r = self.finish();
                    self.announce_end();
                    let _ = reply.send(r);
                    return;
                }
            }
        }
        // Every sender is gone without a close (server shutdown): finish what we have.
        let _ = self.finish();
        self.announce_end();
    }

    fn announce_end(&self) {
        let (state, frames) = {
            let s = self.session.status.lock().unwrap();
            (s.state, s.frames_processed)
        };
        tracing::info!(session = %self.session.id, ?state, frames, "session ended");
        let _ = self.session.events.send(SessionEvent::Ended(state));
    }

    /// Answers a control request from the live pipeline. Errors go to the requester only:
    /// a failed render does not fail the session.
    fn serve(&mut self, c: Control) {
        let no_map = || SessionError::FailedPrecondition("the session has no map yet".into());
        // Renders and reads of a live session see the map after every keyframe answered so
        // far: wait for the mapper (at most `max_pending` keyframes).
        let reads_map = !matches!(c, Control::Trajectory { .. });
        if let (true, Some(SessionPipeline::Live(l))) = (reads_map, self.pipeline.as_mut()) {
            match l.wait_until_mapped() {
                Ok(u) => self.held_updates.extend(u),
                Err(e) => {
                    let e = self.fail(e);
                    c.refuse(e);
                    return;
                }
            }
        }
        match c {
            Control::Render(req, reply) => {
                let r = match &self.pipeline {
                    None => Err(no_map()),
                    Some(p) => {
                        let kfs: Vec<Se3> = p.keyframe_poses().iter().map(|k| k.2).collect();
                        let size = self.session.expected_size();
                        resolve(&req, &p.intrinsics(), size, &kfs).and_then(|(t_cw, k)| {
                            p.read(|p| p.render_view(t_cw, k))
                                .map_err(|e| SessionError::Failed(format!("render: {e}")))
                        })
                    }
                };
                let _ = reply.send(r);
            }
            Control::Trajectory { keyframes, reply } => {
                let t = match &self.pipeline {
                    None => Trajectory::from_poses_cw(Vec::new(), &[]),
                    Some(p) if keyframes => {
                        let k = p.keyframe_poses();
                        Trajectory::from_poses_cw(
                            k.iter().map(|k| k.1).collect(),
                            &k.iter().map(|k| k.2).collect::<Vec<_>>(),
                        )
                    }
                    Some(p) => Trajectory::from_poses_cw(
                        p.frames().iter().map(|f| f.timestamp).collect(),
                        &p.frames().iter().map(|f| f.t_cw).collect::<Vec<_>>(),
                    ),
                };
                let _ = reply.send(t);
            }
            Control::Map(reply) => {
                let r = match &self.pipeline {
                    None => Ok(Vec::new()),
                    Some(p) => p
                        .read(|p| p.map().read())
                        .map_err(|e| SessionError::Failed(format!("reading the map: {e}"))),
                };
                let _ = reply.send(r);
            }
            Control::FarField(reply) => {
                let far = self.pipeline.as_ref().and_then(|p| {
                    p.read(|p| {
                        p.far_field().map(|f| {
                            f.snapshot()
                                .map(|f| f.to_image())
                                .map_err(|e| e.to_string())
                        })
                    })
                });
                let _ = reply.send(far);
            }
        }
    }

    fn fail(&self, e: impl std::fmt::Display) -> SessionError {
        tracing::error!(session = %self.session.id, error = %e, "session failed");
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
                    let prior: Box<dyn GeometryPrior> = Box::new(VggtPrior::new(model));
                    (cfg, work, Some(prior))
                }
                (SessionPrior::Reference, _) => {
                    let (w, h) = frame.input.rgb.dimensions();
                    let (cfg, work) = preset.configure_size(w, h);
                    let r = self.reference_prior.clone().expect("create() checks it");
                    let source = DatasetReference::new(r.dataset).map_err(SessionError::Failed)?;
                    let prior: Box<dyn GeometryPrior> =
                        Box::new(ReferencePrior::new(Box::new(source), r.params));
                    (cfg, work, Some(prior))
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
                cfg = o.apply(&cfg).map_err(|e| {
                    SessionError::Failed(format!("the server's pipeline configuration: {e}"))
                })?;
            }
            // Every session records how it was configured in its own log (/geogs/session
            // holds only an override; the preset's configuration depends on the first frame's
            // size); the server's log has it at debug level, not one long line per session.
            let config = serde_json::to_string(&cfg).unwrap_or_default();
            tracing::debug!(session = %self.session.id, %config, "pipeline configured");
            if let Some(rec) = self.recorder.as_mut() {
                if let Err(e) = rec.log(Level::Info, &format!("pipeline configured: {config}")) {
                    return Err(self.fail(e));
                }
            }
            let mut pipeline = match prior {
                Some(p) => Pipeline::monocular(self.ctx.clone(), work.width, work.height, cfg, p),
                None => Pipeline::new(self.ctx.clone(), work, cfg),
            };
            if let Some(m) = &self.megaloc {
                let place = crate::prior::megaloc::MegaLoc::new(m.clone());
                pipeline.set_place_descriptor(Box::new(place));
            }
            // The server's drain deadline can cut its optimisation short.
            pipeline.share_cut(self.session.cut.clone());
            // Monocular frames waiting for their window are answered with their best pose.
            pipeline.set_provisional_poses(true);
            // The limit bounds the map itself; a full map stops growing, tracking goes on.
            pipeline.set_gaussian_limit(self.session.max_gaussians.min(usize::MAX as u64) as usize);
            let record_maps = self.recorder.is_some();
            // The map's size in the session's status follows mapping between frames.
            let session = self.session.clone();
            let on_mapped: crate::slam::live::OnMapped = Box::new(move |snap| {
                let mut s = session.status.lock().unwrap();
                s.gaussians = snap.gaussians as u64;
                s.map_full = snap.map_full;
                // Mapping's stages (its device time among them) as they stand; tracking's
                // come with each frame.
                let mut stages = snap.stages.clone();
                if let Some(t) = &s.stages {
                    (stages.tracking_ms, stages.keyframe_selection_ms) =
                        (t.tracking_ms, t.keyframe_selection_ms);
                }
                s.stages = Some(stages);
            });
            let live = self.session.requested.live;
            let pipeline =
                match crate::slam::live::start(pipeline, live, record_maps, Some(on_mapped)) {
                    Ok(live) => SessionPipeline::Live(live),
                    Err(inline) => {
                        tracing::debug!(why = inline.why, "mapping in line with tracking");
                        SessionPipeline::Inline(inline.pipeline)
                    }
                };
            self.pipeline = Some(pipeline);
        }
        let work = self.pipeline.as_ref().expect("created above").intrinsics();
        if let Some(rec) = self.recorder.as_mut() {
            let raw = prost::Message::encode_to_vec(&frame.wire);
            let depth = frame.input.depth.as_ref();
            if let Err(e) = rec.frame_received(&raw, &frame.wire, depth, k.as_ref()) {
                return Err(self.fail(e));
            }
        }
        let f = frame.input;
        let input = prepare_frame(f.timestamp, f.rgb, f.depth, work.width, work.height);
        self.session.set_latest_frame(&input.rgb);
        let answered = match self.pipeline.as_mut().expect("created above") {
            SessionPipeline::Inline(p) => {
                let backfilled = p.backfilled_keyframes();
                p.process(input).map(|output| {
                    let backfilled = p.backfilled_keyframes() - backfilled;
                    (
                        LiveOutput {
                            frame: output,
                            updates: Vec::new(),
                            mapping_lag: 0,
                            keyframes_held: 0,
                            keyframes_from_held: Vec::new(),
                            keyframe_skipped: false,
                            priors: Vec::new(),
                        },
                        backfilled,
                    )
                })
            }
            SessionPipeline::Live(l) => l.process(input).map(|mut out| {
                let mut held = std::mem::take(&mut self.held_updates);
                held.append(&mut out.updates);
                out.updates = held;
                (out, 0)
            }),
        };
        match answered {
            Ok((answer, backfilled)) => {
                let output = answer.frame;
                if let Err(e) = self.record_result(&answer) {
                    return Err(self.fail(e));
                }
                let figures = self.figures();
                let mut s = self.session.status.lock().unwrap();
                s.frames_processed += 1;
                // Earlier frames this keyframe backfilled count too (their results are sent).
                s.keyframes += output.keyframe as u64 + backfilled as u64;
                s.gaussians = figures.gaussians;
                s.map_full = figures.map_full;
                if output.tracking != TrackingSource::Pending {
                    s.last_pose = Some((output.timestamp, output.t_cw));
                }
                s.stages = Some(figures.stages);
                if let Some(l) = figures.loops {
                    s.loops = l;
                }
                // A loop is closed by mapping a keyframe: in line, this frame's; behind
                // tracking, one whose revision this result carries.
                let closed = output.loop_closed || answer.updates.iter().any(|u| u.loop_closed);
                let loop_correction_ms = figures.last_correction_ms.filter(|_| closed);
                let m = &self.metrics;
                if let Some(ms) = loop_correction_ms {
                    m.loop_corrections.fetch_add(1, Ordering::Relaxed);
                    m.loop_correction_seconds.observe(ms / 1e3);
                }
                m.frames_processed.fetch_add(1, Ordering::Relaxed);
                let took = t0.elapsed().as_secs_f64();
                if output.keyframe {
                    m.keyframes.fetch_add(1, Ordering::Relaxed);
                    m.keyframe_seconds.observe(took);
                } else {
                    m.frame_seconds.observe(took);
                }
                let pipeline = self.pipeline.as_ref().expect("created above");
                let anchor_index = match pipeline {
                    SessionPipeline::Inline(p) => p.anchor_frame(output.index),
                    SessionPipeline::Live(l) => l.anchor_frame(output.index),
                };
                Ok(FrameReport {
                    map_full: s.map_full,
                    sequence: frame.sequence,
                    output,
                    gaussians: s.gaussians,
                    queue_depth: queued,
                    dropped: s.frames_dropped,
                    processing_ms: t0.elapsed().as_secs_f64() * 1e3,
                    loops: s.loops,
                    loop_correction_ms,
                    keyframes_updated: KeyframeRevision::merge(&answer.updates).map(Arc::new),
                    anchor_index: anchor_index.unwrap_or(output.index),
                    mapping_lag: answer.mapping_lag as u32,
                    keyframes_skipped: figures.keyframes_skipped,
                    keyframes_held: answer.keyframes_held as u32,
                    keyframes_from_held: answer.keyframes_from_held.clone(),
                })
            }
            // Bad input the checks above did not catch: the pipeline left the session as it
            // was, the frame is dropped.
            Err(e) if e.cause() == Cause::Input => {
                self.session.count_dropped();
                Err(SessionError::InvalidArgument(e.to_string()))
            }
            // The model or the device failed (or mapping behind tracking stopped at such an
            // error): the session fails.
            Err(e) => Err(self.fail(e)),
        }
    }

    /// The session's figures for its status: in line from the pipeline, behind tracking from
    /// the mapper's last report (never waiting for it).
    fn figures(&self) -> Figures {
        match self.pipeline.as_ref() {
            None => Figures::default(),
            Some(SessionPipeline::Inline(p)) => Figures {
                gaussians: p.map().len() as u64,
                map_full: p.map_full(),
                stages: p.stage_times(),
                loops: p
                    .loop_stats()
                    .zip(p.place_descriptor())
                    .map(|(l, d)| LoopCounts::new(l, d)),
                last_correction_ms: p.loop_stats().map(|l| l.last_correction_ms),
                keyframes_skipped: 0,
            },
            Some(SessionPipeline::Live(l)) => {
                let snap: &MapperSnapshot = l.snapshot();
                Figures {
                    gaussians: snap.gaussians as u64,
                    map_full: snap.map_full,
                    stages: l.stage_times(),
                    loops: snap
                        .loop_stats
                        .as_ref()
                        .zip(snap.place_descriptor)
                        .map(|(l, d)| LoopCounts::new(l, d)),
                    last_correction_ms: snap.loop_stats.as_ref().map(|l| l.last_correction_ms),
                    keyframes_skipped: l.keyframes_skipped() as u64,
                }
            }
        }
    }

    /// Logs a processed frame: its pose; for a keyframe mapped (in line: this one), the
    /// keyframes and the map.
    fn record_result(&mut self, answer: &LiveOutput) -> Result<(), Box<dyn std::error::Error>> {
        let (Some(rec), Some(p)) = (self.recorder.as_mut(), self.pipeline.as_mut()) else {
            return Ok(());
        };
        let out = &answer.frame;
        let p = match p {
            SessionPipeline::Inline(p) => p,
            SessionPipeline::Live(l) => {
                for r in &answer.priors {
                    rec.prior(r.timestamp, &r.depth, &r.intrinsics)?;
                }
                // A provisional pose is not logged: the trajectory written at close has the
                // frame's resolved one.
                if out.tracking != TrackingSource::Pending {
                    rec.frame_pose(out.timestamp, &out.t_cw)?;
                }
                if !answer.updates.is_empty() {
                    let snap = l.snapshot();
                    if answer.updates.iter().any(|u| u.loop_closed) {
                        let stats = snap.loop_stats.clone().unwrap_or_default();
                        let when = format!("frame {}", out.index);
                        log_loop(rec, &snap.loops, &snap.keyframes, &stats, &when)?;
                    }
                    record_mapped(rec, snap)?;
                }
                log_lost(rec, out)?;
                rec.flush()?;
                return Ok(());
            }
        };
        for r in p.take_prior_records() {
            rec.prior(r.timestamp, &r.depth, &r.intrinsics)?;
        }
        if out.tracking == TrackingSource::Pending {
            // No pose yet: it is logged once the window's prior has run (the trajectory
            // written at close has every frame).
            rec.flush()?;
            return Ok(());
        }
        rec.frame_pose(out.timestamp, &out.t_cw)?;
        if out.loop_closed {
            // Before the keyframe's record, which then holds the corrected poses and map.
            let stats = p.loop_stats().cloned().unwrap_or_default();
            let when = format!("frame {}", out.index);
            log_loop(rec, p.loops(), &p.keyframe_poses(), &stats, &when)?;
        }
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
        log_lost(rec, out)?;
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
        // A session that never took a frame leaves nothing behind: create/close churn must
        // not fill the disk (issue 36: 80 kB a session, kept forever by default).
        if self.session.status.lock().unwrap().frames_received == 0 {
            match std::fs::remove_dir_all(&self.session.dir) {
                Ok(()) => tracing::debug!("empty session: its folder removed"),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => tracing::warn!(error = %e, "cannot remove an empty session's folder"),
            }
        }
        result
    }

    fn finish_pipeline(&mut self) -> Result<(), SessionError> {
        let reported = self.session.status.lock().unwrap().loops.corrections as usize;
        let mut mapped_at_close = self.take_back_live();
        if let Some(SessionPipeline::Inline(p)) = self.pipeline.as_mut() {
            let failed = self.session.status.lock().unwrap().state == SessionState::Failed;
            if !failed {
                let corrections = |p: &Pipeline| p.loop_stats().map_or(0, |l| l.corrections);
                let before = corrections(p);
                if let Err(e) = p.finish() {
                    return Err(self.fail(e));
                }
                // A monocular session's last window is resolved here (its prior's
                // predictions, and those mapping made after the last result, are logged
                // now), and may close a loop that no frame result reports.
                let priors = p.take_prior_records();
                if let Some(rec) = self.recorder.as_mut() {
                    let logged = priors
                        .iter()
                        .try_for_each(|r| rec.prior(r.timestamp, &r.depth, &r.intrinsics));
                    if let Err(e) = logged {
                        return Err(self.fail(e));
                    }
                }
                let Some(SessionPipeline::Inline(p)) = self.pipeline.as_mut() else {
                    unreachable!("checked above")
                };
                let made = corrections(p) - before;
                if made > 0 {
                    if let Err(e) = self.record_final_correction(made) {
                        return Err(self.fail(e));
                    }
                }
            }
            let Some(SessionPipeline::Inline(p)) = self.pipeline.as_mut() else {
                unreachable!("checked above")
            };
            if let Err(e) = write_outputs(p, &self.session.dir) {
                return Err(self.fail(format!("{e:#}")));
            }
            let unfinished = p.skipped_steps();
            if let Some(skipped) = unfinished {
                if let Err(e) = self.record_unfinished(skipped) {
                    return Err(self.fail(e));
                }
            }
            let Some(SessionPipeline::Inline(p)) = self.pipeline.as_ref() else {
                unreachable!("checked above")
            };
            // What no frame result carried: every keyframe's final pose, to event watchers.
            let keyframes = p.keyframe_poses();
            if !keyframes.is_empty() {
                mapped_at_close.splice(0..0, self.held_updates.drain(..).map(|u| u.mapped_frame));
                let revision = KeyframeRevision {
                    keyframes,
                    loop_closed: p.loop_stats().map_or(0, |l| l.corrections) > reported,
                    mapped: mapped_at_close,
                };
                let _ = self
                    .session
                    .events
                    .send(SessionEvent::KeyframesUpdated(Arc::new(revision)));
            }
            let mut s = self.session.status.lock().unwrap();
            s.unfinished = unfinished;
            s.gaussians = p.map().len() as u64;
            // With the mapping done at close and the final adjustment.
            s.stages = Some(p.stage_times());
            // Finishing can backfill keyframes among the last frames.
            if !p.is_monocular() {
                s.keyframes = p.keyframe_poses().len() as u64;
            }
        }
        let mut s = self.session.status.lock().unwrap();
        if s.state != SessionState::Failed {
            s.state = SessionState::Closed;
        }
        s.ended.get_or_insert_with(Instant::now);
        Ok(())
    }

    /// A session the drain deadline cut short: `finishable.json` in its folder (what a
    /// restarted server lists it by) and a warning in its log say what was left undone.
    fn record_unfinished(&mut self, skipped: SkippedSteps) -> Result<(), String> {
        let msg = format!(
            "optimisation cut short by the shutdown deadline ({}): the outputs are the map as it \
             stood; `geogs replay {} --out DIR` finishes an RGB-D session",
            skipped.describe(),
            crate::outputs::OutputDir::SESSION_LOG,
        );
        tracing::warn!(session = %self.session.id, "{msg}");
        let path = self.session.files().finishable();
        let json = serde_json::to_string_pretty(&skipped).expect("counts serialise");
        std::fs::write(&path, json).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        match self.recorder.as_mut() {
            Some(rec) => rec.log(Level::Warning, &msg).map_err(|e| e.to_string()),
            None => Ok(()),
        }
    }

    /// Ends mapping behind tracking: the mapper maps the keyframes it still has, the
    /// pipeline takes the tracking side back, and the session log gets what was mapped since
    /// the last frame. A mapping error fails the session (its outputs are still written).
    /// The frame indices of the keyframes mapped meanwhile.
    fn take_back_live(&mut self) -> Vec<usize> {
        if !matches!(self.pipeline, Some(SessionPipeline::Live(_))) {
            return Vec::new();
        }
        let Some(SessionPipeline::Live(live)) = self.pipeline.take() else {
            unreachable!("checked above")
        };
        let t0 = Instant::now();
        let lag = live.mapping_lag();
        let (p, updates, error) = live.finish();
        tracing::debug!(
            lag,
            ms = t0.elapsed().as_secs_f64() * 1e3,
            "mapping caught up"
        );
        // Loops closed since the last frame's result reported the counts.
        let reported = self.session.status.lock().unwrap().loops.corrections as usize;
        let made = p.loop_stats().map_or(0, |l| l.corrections) - reported;
        self.pipeline = Some(SessionPipeline::Inline(Box::new(p)));
        let mapped = updates.iter().map(|u| u.mapped_frame).collect();
        if let Some(e) = error {
            self.fail(e);
            return mapped;
        }
        let logged = if made > 0 {
            self.record_final_correction(made)
        } else if !updates.is_empty() {
            self.record_caught_up()
        } else {
            Ok(())
        };
        if let Err(e) = logged {
            self.fail(e);
        }
        mapped
    }

    /// Logs the keyframes and map after mapping caught up at close.
    fn record_caught_up(&mut self) -> Result<(), Box<dyn std::error::Error>> {
        let (Some(rec), Some(SessionPipeline::Inline(p))) =
            (self.recorder.as_mut(), self.pipeline.as_ref())
        else {
            return Ok(());
        };
        record_keyframes(rec, p)?;
        rec.flush()?;
        Ok(())
    }

    /// Counts, reports and logs `n` corrections made while finishing (no frame result
    /// carries them), as a frame that closed a loop would.
    fn record_final_correction(&mut self, n: usize) -> Result<(), Box<dyn std::error::Error>> {
        let Some(SessionPipeline::Inline(p)) = self.pipeline.as_ref() else {
            return Ok(());
        };
        let Some(stats) = p.loop_stats().cloned() else {
            return Ok(());
        };
        // A monocular session's finish resolves at most one window, so at most one
        // correction; mapping behind tracking may close several after the last frame's
        // result: the latest one's time stands for them.
        self.metrics
            .loop_corrections
            .fetch_add(n as u64, Ordering::Relaxed);
        for _ in 0..n {
            self.metrics
                .loop_correction_seconds
                .observe(stats.last_correction_ms / 1e3);
        }
        if let Some(d) = p.place_descriptor() {
            self.session.status.lock().unwrap().loops = LoopCounts::new(&stats, d);
        }
        let Some(rec) = self.recorder.as_mut() else {
            return Ok(());
        };
        log_loop(rec, p.loops(), &p.keyframe_poses(), &stats, "finishing")?;
        record_keyframes(rec, p)?;
        rec.flush()?;
        Ok(())
    }
}

/// Logs every keyframe's pose and the map as the pipeline has them now (stamped with the
/// last keyframe's time; nothing before the first keyframe).
fn record_keyframes(rec: &mut Recorder, p: &Pipeline) -> Result<(), Box<dyn std::error::Error>> {
    let kfs = p.keyframe_poses();
    if let Some(last) = kfs.last() {
        let poses: Vec<Se3> = kfs.iter().map(|k| k.2).collect();
        rec.keyframe(last.1, &poses, &p.map().read()?)?;
    }
    Ok(())
}

/// Logs a correction: the `/loops` record and a log line that begins with `when`.
fn log_loop(
    rec: &mut Recorder,
    loops: &[LoopConstraint],
    keyframes: &[(usize, f64, Se3)],
    stats: &LoopStats,
    when: &str,
) -> Result<(), Box<dyn std::error::Error>> {
    rec.loops(&loops_record(loops, keyframes, stats))?;
    rec.log(
        Level::Info,
        &format!(
            "{when}: loop closed ({} in the graph, {} rejected so far), correction {:.0} ms",
            stats.accepted, stats.rejected, stats.last_correction_ms
        ),
    )?;
    Ok(())
}

/// Logs what mapping a keyframe behind tracking left: the keyframes and the map as the
/// mapper's last report has them.
fn record_mapped(
    rec: &mut Recorder,
    snap: &MapperSnapshot,
) -> Result<(), Box<dyn std::error::Error>> {
    let (Some(last), Some(map)) = (snap.keyframes.last(), snap.map.as_ref()) else {
        return Ok(());
    };
    let kfs: Vec<Se3> = snap.keyframes.iter().map(|k| k.2).collect();
    rec.keyframe(last.1, &kfs, map)?;
    rec.log(
        Level::Info,
        &format!(
            "keyframe {} at frame {} mapped ({} Gaussians)",
            kfs.len() - 1,
            last.0,
            snap.gaussians
        ),
    )?;
    Ok(())
}

/// A warning in the log for a frame whose tracking was lost.
fn log_lost(rec: &mut Recorder, out: &FrameOutput) -> Result<(), Box<dyn std::error::Error>> {
    if out.tracking == TrackingSource::Lost {
        rec.log(
            Level::Warning,
            &format!("frame {}: tracking lost, pose predicted", out.index),
        )?;
    }
    Ok(())
}

/// The `/loops` record after a correction: every loop in the pose graph, by keyframe and by
/// frame, with its verification and relative pose, and the session's counts.
fn loops_record(
    loops: &[LoopConstraint],
    keyframes: &[(usize, f64, Se3)],
    stats: &LoopStats,
) -> serde_json::Value {
    let edges: Vec<serde_json::Value> = loops
        .iter()
        .map(|l| {
            let (q, m) = (&keyframes[l.query], &keyframes[l.matched]);
            // T_matched←query as camera-to-camera translation and quaternion (xyzw).
            let t = l.t_query_matched.inverse();
            let r = t.rotation;
            serde_json::json!({
                "query_keyframe": l.query,
                "matched_keyframe": l.matched,
                "query_frame": q.0,
                "matched_frame": m.0,
                "query_timestamp": q.1,
                "matched_timestamp": m.1,
                "similarity": l.similarity,
                "inlier_fraction": l.inlier_fraction,
                "depth_rmse_m": l.depth_rmse,
                "from_sparse": l.from_sparse,
                "scale": l.scale,
                "matched_from_query": {
                    "translation": [t.translation.x, t.translation.y, t.translation.z],
                    "quaternion_xyzw": [r.x, r.y, r.z, r.w],
                },
            })
        })
        .collect();
    serde_json::json!({
        "edges": edges,
        "found": stats.candidates,
        "accepted": stats.accepted,
        "rejected": stats.rejected,
        "corrections": stats.corrections,
        "correction_ms": stats.last_correction_ms,
    })
}
