//! Mapping behind tracking (issue 37): an RGB-D session whose frames are answered as soon as
//! they are tracked, while a thread of its own maps the keyframes.
//!
//! The caller's thread runs the tracking side ([`DepthTracker`], [`FrameLog`]) and hands each
//! new keyframe to the mapper thread, which owns the [`Pipeline`] (map, views, trainer, loop
//! closure) behind a mutex. When mapping moves keyframes, the frames anchored at them follow
//! on the tracking side and the caller gets a [`KeyframesUpdated`].
//!
//! Consistency: a frame's first pose is its tracked pose, relative to the last keyframe as
//! tracking knew it; it changes when mapping moves that keyframe (the window's joint
//! optimisation, a loop correction), and each change comes as a [`KeyframesUpdated`]. The
//! final trajectory is the one after [`finish`](LivePipeline::finish) and the final
//! adjustment. With a mapper that keeps up, the result is the in-line pipeline's (the
//! alignment only sees images; mapping starts each keyframe from its offset to the keyframe
//! before, composed with that keyframe's mapped pose). What differs behind a busy mapper:
//! the coverage keyframe test needs the map and is skipped while the mapper holds it (the
//! optical-flow test, the paper's, always runs), and past `max_pending` keyframes the
//! [`Overload`] policy applies. Under [`Overload::SkipKeyframes`] a keyframe wanted while
//! mapping is behind is *held*: answered as a frame, it becomes tracking's reference at once
//! (so tracking never drifts from an ever older keyframe), and held keyframes go to mapping in
//! order as it has room (the rest at the end), when each and the frames tracked since are
//! anchored at it and [`KeyframesUpdated`] lists it. Past `max_held` held keyframes a newer
//! wanted one replaces the newest held, which stays a frame (counted in
//! [`LivePipeline::keyframes_skipped`]).

use std::collections::VecDeque;
use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::GrayImage;
use crate::splat::map::Gaussian;

use super::frontend::{DepthTracker, FrameLog};
use super::loop_closure::{LoopConstraint, LoopStats};
use super::odometry::RgbdImage;
use super::pipeline::{
    FrameInput, FrameOutput, KeyframeJob, KeyframeMoves, Mapped, Pipeline, PipelineError,
    PriorRecord, StageTimer, StageTimes, TrackingReference,
};

mod mono;
pub use mono::LiveMonocular;

pub use crate::config::{LiveConfig, Overload};

/// Keyframes whose poses mapping revised: `keyframes` from the first moved one on, as
/// (frame index, timestamp, pose); the frames anchored at them moved with them.
#[derive(Clone, Debug)]
pub struct KeyframesUpdated {
    /// The keyframe whose mapping produced this update (its frame index).
    pub mapped_frame: usize,
    pub keyframes: Vec<(usize, f64, Se3)>,
    /// A loop was closed: every keyframe is in `keyframes`.
    pub loop_closed: bool,
}

/// The mapped side as it stood after the last keyframe it mapped (what status displays and
/// the session log need, without waiting for the mapper).
#[derive(Clone, Debug, Default)]
pub struct MapperSnapshot {
    pub keyframes_mapped: usize,
    pub gaussians: usize,
    pub map_full: bool,
    pub stages: StageTimes,
    pub loop_stats: Option<LoopStats>,
    pub place_descriptor: Option<&'static str>,
    pub loops: Vec<LoopConstraint>,
    /// (frame index, timestamp, pose) of every keyframe.
    pub keyframes: Vec<(usize, f64, Se3)>,
    /// The map's Gaussians, read after the keyframe (only when asked for: `record_maps`).
    pub map: Option<Vec<Gaussian>>,
}

/// One frame's answer.
#[derive(Clone, Debug)]
pub struct LiveOutput {
    pub frame: FrameOutput,
    /// Keyframe revisions that arrived since the previous answer (oldest first).
    pub updates: Vec<KeyframesUpdated>,
    /// Keyframes handed to mapping but not mapped yet, after this frame.
    pub mapping_lag: usize,
    /// Keyframes held for mapping after this frame ([`Overload::SkipKeyframes`]).
    pub keyframes_held: usize,
    /// Held keyframes handed to mapping at this frame (frame indices, oldest first): each is
    /// a keyframe from now, and it and the frames after it answered before this one (up to
    /// the next in this list) are anchored at it, at their poses (see [`FrameLog::reanchor`]).
    pub keyframes_from_held: Vec<usize>,
    /// The optical-flow test wanted a keyframe here that [`Overload::SkipKeyframes`] did not
    /// make at once: the frame is held (see the module docs; monocular: answered as a frame,
    /// see [`LiveMonocular`]).
    pub keyframe_skipped: bool,
    /// Monocular: what the prior predicted for keyframes resolved since the previous answer.
    pub priors: Vec<PriorRecord>,
}

/// What the mapper thread reports per keyframe.
struct Report {
    mapped: Mapped,
    frame: usize,
    poses: Vec<Se3>,
    moves: KeyframeMoves,
    snapshot: MapperSnapshot,
}

/// An RGB-D session with mapping behind tracking (see the module docs).
pub struct LivePipeline {
    shared: Arc<Mutex<Pipeline>>,
    /// The device, whose turns a frame's tracking holds (mapping slices give way to it).
    ctx: Arc<crate::gpu::GpuContext>,
    tracker: DepthTracker,
    log: FrameLog,
    intrinsics: PinholeIntrinsics,
    cfg: LiveConfig,
    /// The pipeline's motion keyframe test, which the tracking side makes.
    cfg_motion: Option<crate::config::MotionKeyframes>,
    /// Frame index and timestamp of every keyframe, by view index.
    keyframes: Vec<(usize, f64)>,
    jobs: Option<Sender<KeyframeJob>>,
    reports: Receiver<Result<Report, PipelineError>>,
    thread: Option<JoinHandle<()>>,
    /// Keyframes handed to the mapper, and mapped.
    sent: usize,
    mapped: usize,
    skipped: usize,
    /// The keyframes [`Overload::SkipKeyframes`] holds until mapping has room, oldest first
    /// (each one's `reference` is set when it is handed over).
    held: VecDeque<KeyframeJob>,
    snapshot: MapperSnapshot,
    /// Why mapping stopped, once it has.
    stopped: Option<String>,
    /// Tracking and keyframe-selection time, summed (ms).
    tracking_ms: f64,
    selection_ms: f64,
}

/// Called on the mapper thread after each keyframe it mapped.
pub type OnMapped = Box<dyn Fn(&MapperSnapshot) + Send>;

/// A pipeline that [`LivePipeline::start`] gave back: it maps in line, for this reason.
pub struct StaysInline {
    pub pipeline: Box<Pipeline>,
    pub why: &'static str,
}

/// Why a pipeline cannot run its mapping behind tracking (`None`: it can).
pub fn cannot_run_behind(p: &Pipeline) -> Option<&'static str> {
    let c = p.cfg();
    if c.tracking_reference != TrackingReference::Keyframe {
        Some("tracking against the map needs the map at every frame")
    } else if p.is_monocular() {
        (p.received() > 0).then_some("the pipeline has already taken frames")
    } else if c.tracking_iterations > 0 {
        Some("photometric tracking refinement needs the map at every frame")
    } else if c.backfill_keyframes.is_some() {
        Some("keyframes by backfill revise earlier frames' results")
    } else if p.received() > 0 {
        Some("the pipeline has already taken frames")
    } else {
        None
    }
}

/// A session whose frames are answered apart from mapping: RGB-D ([`LivePipeline`]) or
/// monocular ([`LiveMonocular`]); see their docs for what an answer means.
pub trait Live: Send {
    /// Answers the next frame; a bad frame is rejected with an error and changes nothing.
    fn process(&mut self, frame: FrameInput) -> Result<LiveOutput, PipelineError>;
    /// Waits until mapping has everything handed to it, returning the revisions.
    fn wait_until_mapped(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError>;
    /// The frames with their current poses (monocular: the resolved ones).
    fn frames(&self) -> &[FrameOutput];
    fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)>;
    fn anchor_frame(&self, index: usize) -> Option<usize>;
    fn mapping_lag(&self) -> usize;
    fn keyframes_skipped(&self) -> usize;
    fn intrinsics(&self) -> &PinholeIntrinsics;
    fn snapshot(&self) -> &MapperSnapshot;
    fn stage_times(&self) -> StageTimes;
    /// The pipeline itself: waits for the mapper's current work.
    fn pipeline(&self) -> MutexGuard<'_, Pipeline>;
    /// Lets the mapper finish what it has and returns the pipeline (its final adjustment is
    /// the caller's), with the revisions that arrived meanwhile and mapping's error.
    fn finish(self: Box<Self>) -> (Pipeline, Vec<KeyframesUpdated>, Option<PipelineError>);
}

macro_rules! impl_live {
    ($t:ty) => {
        impl Live for $t {
            fn process(&mut self, frame: FrameInput) -> Result<LiveOutput, PipelineError> {
                <$t>::process(self, frame)
            }
            fn wait_until_mapped(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
                <$t>::wait_until_mapped(self)
            }
            fn frames(&self) -> &[FrameOutput] {
                <$t>::frames(self)
            }
            fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)> {
                <$t>::keyframe_poses(self)
            }
            fn anchor_frame(&self, index: usize) -> Option<usize> {
                <$t>::anchor_frame(self, index)
            }
            fn mapping_lag(&self) -> usize {
                <$t>::mapping_lag(self)
            }
            fn keyframes_skipped(&self) -> usize {
                <$t>::keyframes_skipped(self)
            }
            fn intrinsics(&self) -> &PinholeIntrinsics {
                <$t>::intrinsics(self)
            }
            fn snapshot(&self) -> &MapperSnapshot {
                <$t>::snapshot(self)
            }
            fn stage_times(&self) -> StageTimes {
                <$t>::stage_times(self)
            }
            fn pipeline(&self) -> MutexGuard<'_, Pipeline> {
                <$t>::pipeline(self)
            }
            fn finish(self: Box<Self>) -> (Pipeline, Vec<KeyframesUpdated>, Option<PipelineError>) {
                <$t>::finish(*self)
            }
        }
    };
}
impl_live!(LivePipeline);
impl_live!(LiveMonocular);

/// Starts mapping behind tracking for a fresh `pipeline` of either kind ([`LivePipeline`] or
/// [`LiveMonocular`]), calling `on_mapped` on the mapper thread after each keyframe it maps
/// (monocular: after each window); `record_maps`: snapshots carry the map.
pub fn start(
    pipeline: Pipeline,
    cfg: LiveConfig,
    record_maps: bool,
    on_mapped: Option<OnMapped>,
) -> Result<Box<dyn Live>, StaysInline> {
    if let Some(why) = cannot_run_behind(&pipeline) {
        let pipeline = Box::new(pipeline);
        return Err(StaysInline { pipeline, why });
    }
    if pipeline.is_monocular() {
        let live = LiveMonocular::start(pipeline, cfg, record_maps, on_mapped);
        return Ok(Box::new(live));
    }
    LivePipeline::start_with(pipeline, cfg, record_maps, on_mapped).map(|l| Box::new(l) as _)
}

impl LivePipeline {
    /// Starts mapping behind tracking for `pipeline` (fresh, RGB-D: see
    /// [`cannot_run_behind`]); `record_maps`: every report carries the map as it stands.
    pub fn start(
        pipeline: Pipeline,
        cfg: LiveConfig,
        record_maps: bool,
    ) -> Result<Self, StaysInline> {
        Self::start_with(pipeline, cfg, record_maps, None)
    }

    /// [`start`](Self::start), calling `on_mapped` on the mapper thread after each keyframe
    /// (a server's status shows the map's progress between frames).
    pub fn start_with(
        mut pipeline: Pipeline,
        cfg: LiveConfig,
        record_maps: bool,
        on_mapped: Option<OnMapped>,
    ) -> Result<Self, StaysInline> {
        if let Some(why) = cannot_run_behind(&pipeline).or(pipeline
            .is_monocular()
            .then_some("monocular sessions map behind tracking as LiveMonocular"))
        {
            let pipeline = Box::new(pipeline);
            return Err(StaysInline { pipeline, why });
        }
        let intrinsics = *pipeline.intrinsics();
        let cfg_motion = pipeline.cfg().motion_keyframes;
        let ctx = pipeline.gpu().clone();
        // What status shows before the first keyframe is mapped.
        let snapshot = MapperSnapshot {
            map_full: pipeline.map_full(),
            loop_stats: pipeline.loop_stats().cloned(),
            place_descriptor: pipeline.place_descriptor(),
            ..Default::default()
        };
        let (tracker, log) = pipeline.detach_tracking();
        let shared = Arc::new(Mutex::new(pipeline));
        let (jobs, job_rx) = mpsc::channel();
        let (report_tx, reports) = mpsc::channel();
        let mapper = shared.clone();
        let span = tracing::Span::current();
        let thread = std::thread::Builder::new()
            .name("geogs-mapper".into())
            .spawn(move || {
                let _span = span.entered();
                run_mapper(&mapper, &job_rx, &report_tx, record_maps, on_mapped)
            })
            .expect("spawning the mapper thread");
        Ok(Self {
            shared,
            ctx,
            tracker,
            log,
            intrinsics,
            cfg,
            cfg_motion,
            keyframes: Vec::new(),
            jobs: Some(jobs),
            reports,
            thread: Some(thread),
            sent: 0,
            mapped: 0,
            skipped: 0,
            held: VecDeque::new(),
            snapshot,
            stopped: None,
            tracking_ms: 0.0,
            selection_ms: 0.0,
        })
    }

    /// Tracks the next frame and answers it; a new keyframe goes to the mapper (waiting for
    /// it first only under [`Overload::Block`] past `max_pending`). A bad frame is rejected
    /// with an error and changes nothing.
    pub fn process(&mut self, frame: FrameInput) -> Result<LiveOutput, PipelineError> {
        let mut updates = self.poll()?;
        let index = self.log.len();
        let _span = tracing::debug_span!("frame", index).entered();
        super::pipeline::checked_size(&frame, &self.intrinsics, index)?;
        let (w, h) = frame.rgb.dimensions();
        let depth = super::pipeline::checked_depth(&frame, index)?;
        // Mapping slices (this session's and others') give way while the frame is tracked.
        let ctx = self.ctx.clone();
        let tracking_turn = ctx.turns().tracking();
        let t0 = StageTimer::start("tracking");
        let gray = GrayImage::from_rgb8(&frame.rgb);
        let current = RgbdImage::new(w, h, gray.data.clone(), depth.data.clone());
        let predicted = self.log.constant_velocity();
        let no_model = &mut |_: Se3| Ok(None);
        let (t_cw, source) = self
            .tracker
            .track(&self.log, predicted, &current, no_model)?;
        self.tracking_ms += t0.ms();

        let t1 = StageTimer::start("keyframe_selection");
        let skip = self.cfg.overload == Overload::SkipKeyframes;
        let from_held = self.hand_over_held(false)?;
        // Held keyframes remain only while mapping is behind: a new one joins them.
        let behind = self.behind();
        let allow = !(behind && skip);
        // Under skip_keyframes a wanted keyframe is made or held: either way the flow test
        // measures from it on.
        let mut is_keyframe = self.tracker.flow_keyframe(&gray);
        if !is_keyframe {
            if let Some(m) = self.cfg_motion {
                if self.tracker.moved_from_keyframe(&self.log, t_cw, &m) {
                    self.tracker.mark_keyframe(&gray);
                    is_keyframe = true;
                }
            }
        }
        let hold = is_keyframe && !allow;
        is_keyframe &= allow;
        if !is_keyframe && allow && self.sent == self.mapped {
            // The map is the mapper's: test coverage only if it is idle now, never wait.
            if let Ok(p) = self.shared.try_lock() {
                if p.is_uncovered(index, t_cw, &depth)? {
                    self.tracker.mark_keyframe(&gray);
                    is_keyframe = true;
                }
            }
        }
        self.selection_ms += t1.ms();
        drop(tracking_turn);
        let skipped = hold;
        if hold {
            tracing::debug!(index, lag = self.sent - self.mapped, "keyframe held");
        }
        let out = FrameOutput {
            index,
            timestamp: frame.timestamp,
            t_cw,
            keyframe: is_keyframe,
            tracking: source,
            loop_closed: false,
        };
        if is_keyframe {
            while self.sent - self.mapped >= self.cfg.max_pending.max(1) {
                // Overload::Block: back-pressure until mapping takes this keyframe's place.
                updates.extend(self.wait_for_report()?);
            }
            let job = KeyframeJob {
                index,
                timestamp: frame.timestamp,
                reference: self.reference_for(t_cw),
                rgb: frame.rgb,
                full_rgb: frame.full_rgb,
                depth,
                rgbd: current.clone(),
            };
            let view = self.send(job)?;
            self.tracker.keyframe_made(current.clone(), view, index);
            self.log.push(out, view, t_cw);
        } else {
            let view = self.tracker.anchor_view().expect("frame 0 is a keyframe");
            let t_ref = self.log.frames()[self.keyframes[view].0].t_cw;
            self.log.push(out, view, t_ref);
            if hold {
                if self.held.len() >= self.cfg.max_held.max(1) {
                    let replaced = self.held.pop_back().expect("held is full");
                    tracing::debug!(frame = replaced.index, "held keyframe replaced");
                    self.skipped += 1;
                }
                self.tracker.hold_reference(current.clone(), index);
                self.held.push_back(KeyframeJob {
                    index,
                    timestamp: frame.timestamp,
                    reference: None,
                    rgb: frame.rgb,
                    full_rgb: frame.full_rgb,
                    depth,
                    rgbd: current.clone(),
                });
            }
        }
        self.tracker.set_previous(current);
        Ok(LiveOutput {
            frame: out,
            updates,
            mapping_lag: self.sent - self.mapped,
            keyframes_held: self.held.len(),
            keyframes_from_held: from_held,
            keyframe_skipped: skipped,
            priors: Vec::new(),
        })
    }

    /// Whether mapping has `max_pending` keyframes waiting.
    fn behind(&self) -> bool {
        self.sent - self.mapped >= self.cfg.max_pending.max(1)
    }

    /// A keyframe at `t_cw`: tracking's reference keyframe (view index) and its pose relative
    /// to it, as the mapper composes them (`None` for the first).
    fn reference_for(&self, t_cw: Se3) -> Option<(usize, Se3)> {
        self.tracker.anchor_view().map(|v| {
            let t_ref = self.log.frames()[self.keyframes[v].0].t_cw;
            (v, t_cw * t_ref.inverse())
        })
    }

    /// Hands `job` to the mapper; its view index.
    fn send(&mut self, job: KeyframeJob) -> Result<usize, PipelineError> {
        let (index, timestamp) = (job.index, job.timestamp);
        let sent = self.jobs.as_ref().is_some_and(|j| j.send(job).is_ok());
        if !sent {
            return Err(self.stopped_error());
        }
        let view = self.keyframes.len();
        self.keyframes.push((index, timestamp));
        self.sent += 1;
        Ok(view)
    }

    /// Hands held keyframes to mapping, oldest first, while it has room (`all`: every one, at
    /// the end); their frame indices.
    fn hand_over_held(&mut self, all: bool) -> Result<Vec<usize>, PipelineError> {
        let mut handed = Vec::new();
        while all || !self.behind() {
            let Some(job) = self.held.pop_front() else {
                break;
            };
            handed.push(job.index);
            self.hand_over(job)?;
        }
        Ok(handed)
    }

    /// Hands the oldest held keyframe to mapping, tracked from the last keyframe mapping had;
    /// it and the frames since are anchored at it from now.
    fn hand_over(&mut self, mut job: KeyframeJob) -> Result<(), PipelineError> {
        let index = job.index;
        job.reference = self.reference_for(self.log.frames()[index].t_cw);
        tracing::debug!(frame = index, "held keyframe handed to mapping");
        let view = self.send(job)?;
        self.log.reanchor(index, view);
        // Tracking's reference image is the newest held frame already; frames from now are
        // anchored at the newest keyframe mapping has.
        self.tracker.anchor_at(view);
        Ok(())
    }

    /// The keyframe revisions that have arrived (without waiting); an error once mapping
    /// failed.
    pub fn poll(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        let mut updates = Vec::new();
        loop {
            match self.reports.try_recv() {
                Ok(r) => updates.push(self.apply(r)?),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    if self.sent > self.mapped || self.stopped.is_some() {
                        return Err(self.stopped_error());
                    }
                    break;
                }
            }
        }
        Ok(updates)
    }

    /// Blocks for the mapper's next report.
    fn wait_for_report(&mut self) -> Result<Option<KeyframesUpdated>, PipelineError> {
        match self.reports.recv() {
            Ok(r) => self.apply(r).map(Some),
            Err(_) => Err(self.stopped_error()),
        }
    }

    fn apply(
        &mut self,
        r: Result<Report, PipelineError>,
    ) -> Result<KeyframesUpdated, PipelineError> {
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                self.stopped = Some(e.to_string());
                return Err(e);
            }
        };
        self.mapped += 1;
        for scales in &r.moves.rescales {
            self.log.rescale(scales);
        }
        let first = r.moves.first.unwrap_or(r.poses.len());
        self.log.follow(first, &r.poses);
        if r.mapped.loop_closed {
            self.log.frames[r.frame].loop_closed = true;
        }
        let keyframes = (first..r.poses.len())
            .map(|v| (self.keyframes[v].0, self.keyframes[v].1, r.poses[v]))
            .collect();
        self.snapshot = r.snapshot;
        Ok(KeyframesUpdated {
            mapped_frame: r.frame,
            keyframes,
            loop_closed: r.mapped.loop_closed,
        })
    }

    fn stopped_error(&self) -> PipelineError {
        PipelineError::Mapping(
            self.stopped
                .clone()
                .unwrap_or_else(|| "the mapper thread ended".into()),
        )
    }

    /// Waits until every keyframe handed over is mapped (a client's close, or a test's
    /// sync point), returning the revisions.
    pub fn wait_until_mapped(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        let mut updates = self.poll()?;
        while self.sent > self.mapped {
            updates.extend(self.wait_for_report()?);
        }
        Ok(updates)
    }

    /// Every frame so far with its current pose.
    pub fn frames(&self) -> &[FrameOutput] {
        self.log.frames()
    }

    /// (frame index, timestamp, current pose) of every keyframe made so far.
    pub fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)> {
        let frames = self.log.frames();
        self.keyframes
            .iter()
            .map(|&(i, t)| (i, t, frames[i].t_cw))
            .collect()
    }

    /// The frame index of the keyframe frame `index`'s pose follows.
    pub fn anchor_frame(&self, index: usize) -> Option<usize> {
        let view = self.log.anchor(index)?;
        self.keyframes.get(view).map(|k| k.0)
    }

    /// Keyframes tracked but not yet mapped.
    pub fn mapping_lag(&self) -> usize {
        self.sent - self.mapped
    }

    /// Keyframes held for mapping now ([`Overload::SkipKeyframes`]).
    pub fn keyframes_held(&self) -> usize {
        self.held.len()
    }

    /// Keyframes [`Overload::SkipKeyframes`] held and then replaced by a newer one before
    /// mapping had room: they stay frames.
    pub fn keyframes_skipped(&self) -> usize {
        self.skipped
    }

    /// Keyframes made so far (mapped or not).
    pub fn keyframes(&self) -> usize {
        self.keyframes.len()
    }

    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    /// The mapped side after the last keyframe mapped.
    pub fn snapshot(&self) -> &MapperSnapshot {
        &self.snapshot
    }

    /// Mean stage times per keyframe: tracking's from here, mapping's from the last report.
    pub fn stage_times(&self) -> StageTimes {
        let n = self.keyframes.len().max(1) as f64;
        StageTimes {
            tracking_ms: self.tracking_ms / n,
            keyframe_selection_ms: self.selection_ms / n,
            ..self.snapshot.stages.clone()
        }
    }

    /// The pipeline itself (for renders and reads of the map): waits for the keyframe being
    /// mapped, if any.
    pub fn pipeline(&self) -> MutexGuard<'_, Pipeline> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Lets the mapper finish what it has, takes the pipeline back with the tracking side
    /// (every frame, at its keyframe's final pose) and returns it, with the updates that
    /// arrived meanwhile and mapping's error, if it failed. The final adjustment
    /// ([`Pipeline::finish`]) is the caller's.
    pub fn finish(mut self) -> (Pipeline, Vec<KeyframesUpdated>, Option<PipelineError>) {
        let mut error = self.hand_over_held(true).err();
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let mut updates = Vec::new();
        while let Ok(r) = self.reports.try_recv() {
            match self.apply(r) {
                Ok(u) => updates.push(u),
                Err(e) => error = Some(e),
            }
        }
        if error.is_none() && self.sent > self.mapped {
            error = Some(self.stopped_error());
        }
        let shared = Arc::try_unwrap(self.shared)
            .ok()
            .expect("the mapper thread has ended");
        let mut p = shared.into_inner().unwrap_or_else(|e| e.into_inner());
        let received = self.log.len();
        p.attach_tracking(self.tracker, self.log, received);
        p.add_tracking_times(self.tracking_ms, self.selection_ms);
        (p, updates, error)
    }
}

/// The mapped side as it stands (`record_maps`: with the map read back).
fn mapper_snapshot(p: &Pipeline, record_maps: bool) -> Result<MapperSnapshot, PipelineError> {
    let map = if record_maps {
        Some(p.map().read()?)
    } else {
        None
    };
    Ok(MapperSnapshot {
        keyframes_mapped: p.keyframe_poses().len(),
        gaussians: p.map().len(),
        map_full: p.map_full(),
        stages: p.stage_times(),
        loop_stats: p.loop_stats().cloned(),
        place_descriptor: p.place_descriptor(),
        loops: p.loops().to_vec(),
        keyframes: p.keyframe_poses(),
        map,
    })
}

/// The mapper thread: maps each keyframe it is handed and reports it. Ends when the sender
/// is dropped (after the keyframes queued) or at the first error (reported).
fn run_mapper(
    shared: &Mutex<Pipeline>,
    jobs: &Receiver<KeyframeJob>,
    reports: &Sender<Result<Report, PipelineError>>,
    record_maps: bool,
    on_mapped: Option<OnMapped>,
) {
    let lock = || shared.lock().unwrap_or_else(|e| e.into_inner());
    // The frame index of the previous keyframe: in line, every frame since ran its slice of
    // the global-adjustment steps that loop corrections queued; they run here before the
    // next keyframe, so that the map each keyframe meets is the in-line pipeline's.
    let mut previous: Option<usize> = None;
    while let Ok(job) = jobs.recv() {
        let frame = job.index;
        let slices = previous.map_or(0, |i| frame - i);
        previous = Some(frame);
        let mut p = lock();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let per_frame = p.cfg().loop_closure.global_steps_per_frame;
            p.run_deferred_global_steps(slices * per_frame)?;
            let mapped = p.map_keyframe(job)?;
            Ok(Report {
                mapped,
                frame,
                poses: p.view_poses(),
                moves: p.take_keyframe_moves().unwrap_or_default(),
                snapshot: mapper_snapshot(&p, record_maps)?,
            })
        }))
        .unwrap_or_else(|_| {
            Err(PipelineError::Mapping(format!(
                "internal error while mapping keyframe at frame {frame}"
            )))
        });
        drop(p);
        if let (Some(f), Ok(r)) = (&on_mapped, &result) {
            f(&r.snapshot);
        }
        let failed = result.is_err();
        if reports.send(result).is_err() || failed {
            return;
        }
    }
}

#[cfg(test)]
mod tests;
