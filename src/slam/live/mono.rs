//! Mapping behind tracking for monocular sessions (issue 37): every frame is answered on the
//! caller's thread at once, while a thread of its own predicts each window of keyframes with
//! the prior, chains and scales it into the map, expands and optimises it, and resolves the
//! frames.
//!
//! The caller's thread runs the optical-flow keyframe test and a frame's first pose: aligned
//! photometrically against the newest keyframe mapping has resolved (its intensity and
//! confident prior depth), as the in-line pipeline's provisional poses are. The mapper
//! thread takes every frame, in order, with that decision, and does exactly what the in-line
//! pipeline does after its keyframe test ([`Pipeline::process_decided`]); so once it has
//! caught up, the frames, keyframes and map are the in-line pipeline's on the same frames.
//!
//! Consistency: a frame's first pose is `tracking: pending` (provisional) unless every
//! keyframe made so far is resolved, when it is the same alignment the mapper runs against
//! that keyframe (`keyframe`, anchored there). A window's resolution gives its keyframes and
//! frames their poses; each resolved keyframe comes as a [`KeyframesUpdated`] (the first of a
//! batch lists every keyframe that moved), and [`LiveMonocular::frames`] is the resolved
//! trajectory (frames not resolved yet are not in it, as in line). Overload: past
//! `max_pending` keyframes not taken in by the mapper, [`Overload::Block`] waits before
//! handing over the next keyframe; [`Overload::SkipKeyframes`] queues keyframes up to
//! `max_pending + max_held` and answers a keyframe wanted beyond that as a frame (counted in
//! `keyframes_skipped`; the flow test measures from it on, so the keyframes around it are
//! twice as far apart). Frames between keyframes always go to the mapper: resolving them is
//! one alignment each.

use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::GrayImage;
use crate::slam::keyframe::KeyframeSelector;
use crate::slam::pipeline::{
    FrameInput, FrameOutput, Pipeline, PipelineError, PriorRecord, ProvisionalReference,
    StageTimer, StageTimes, TrackingSource,
};

use super::{
    mapper_snapshot, KeyframesUpdated, LiveConfig, LiveOutput, MapperSnapshot, OnMapped, Overload,
};

/// One frame for the mapper, with the keyframe test's answer.
struct Job {
    frame: FrameInput,
    gray: GrayImage,
    keyframe: bool,
}

/// What the mapper thread reports per frame it took in.
struct Report {
    /// Whether the frame came as a keyframe.
    keyframe: bool,
    /// Resolved frames from `first` on (each with the frame index of its anchor keyframe),
    /// where any changed; the mapper had resolved `resolved` frames after it.
    first: usize,
    frames: Vec<(FrameOutput, usize)>,
    resolved: usize,
    /// Where keyframes moved or were resolved (`None`: none did).
    keyframes: Option<KeyframeChange>,
    loop_closed: bool,
    priors: Vec<PriorRecord>,
    snapshot: Option<MapperSnapshot>,
}

/// The resolved keyframes after a frame that moved or resolved some.
struct KeyframeChange {
    /// The first whose pose changed.
    first: usize,
    /// Every resolved keyframe: (frame index, timestamp, pose).
    keyframes: Vec<(usize, f64, Se3)>,
    /// The newest, as the provisional reference.
    reference: Option<ProvisionalReference>,
}

/// A monocular session with mapping behind tracking (see the module docs).
pub struct LiveMonocular {
    shared: Arc<Mutex<Pipeline>>,
    ctx: Arc<crate::gpu::GpuContext>,
    selector: KeyframeSelector,
    cfg: LiveConfig,
    /// The working size; the camera once the first window gave it.
    intrinsics: PinholeIntrinsics,
    /// Every frame answered: the first `resolved` as mapping resolved them, the rest as
    /// answered; with the frame index of the keyframe each follows.
    frames: Vec<FrameOutput>,
    anchors: Vec<usize>,
    resolved: usize,
    /// Resolved keyframes as mapping has them.
    keyframes: Vec<(usize, f64, Se3)>,
    reference: Option<ProvisionalReference>,
    /// The first keyframe that moved since the last revision, where a report moved keyframes
    /// without resolving one (loop closure's global adjustment steps): the next lists it.
    unreported: Option<usize>,
    /// The last provisional pose since the newest keyframe was resolved: where the next
    /// provisional alignment starts.
    last_provisional: Option<Se3>,
    jobs: Option<Sender<Job>>,
    reports: Receiver<Result<Report, PipelineError>>,
    thread: Option<JoinHandle<()>>,
    /// Frames and keyframes handed to the mapper, and taken in by it.
    sent: usize,
    sent_keyframes: usize,
    taken: usize,
    taken_keyframes: usize,
    skipped: usize,
    snapshot: MapperSnapshot,
    priors: Vec<PriorRecord>,
    stopped: Option<String>,
    tracking_ms: f64,
    selection_ms: f64,
}

impl LiveMonocular {
    /// Starts mapping behind tracking for a fresh monocular `pipeline`.
    pub(super) fn start(
        mut pipeline: Pipeline,
        cfg: LiveConfig,
        record_maps: bool,
        on_mapped: Option<OnMapped>,
    ) -> Self {
        let c = pipeline.cfg();
        let selector = KeyframeSelector::with_params(
            c.keyframe_threshold_px,
            c.keyframe_reference_width,
            c.flow.clone(),
        );
        // Answers are this side's: the mapper's provisional alignments would be wasted.
        pipeline.set_provisional_poses(false);
        let intrinsics = *pipeline.intrinsics();
        let ctx = pipeline.gpu().clone();
        let snapshot = MapperSnapshot {
            map_full: pipeline.map_full(),
            loop_stats: pipeline.loop_stats().cloned(),
            place_descriptor: pipeline.place_descriptor(),
            ..Default::default()
        };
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
        Self {
            shared,
            ctx,
            selector,
            cfg,
            intrinsics,
            frames: Vec::new(),
            anchors: Vec::new(),
            resolved: 0,
            keyframes: Vec::new(),
            reference: None,
            unreported: None,
            last_provisional: None,
            jobs: Some(jobs),
            reports,
            thread: Some(thread),
            sent: 0,
            sent_keyframes: 0,
            taken: 0,
            taken_keyframes: 0,
            skipped: 0,
            snapshot,
            priors: Vec::new(),
            stopped: None,
            tracking_ms: 0.0,
            selection_ms: 0.0,
        }
    }

    /// Answers the next frame at once and hands it to the mapper (waiting first only under
    /// [`Overload::Block`] past `max_pending` keyframes). A frame of the wrong size is
    /// rejected with an error and changes nothing.
    pub fn process(&mut self, frame: FrameInput) -> Result<LiveOutput, PipelineError> {
        let mut updates = self.poll()?;
        let index = self.frames.len();
        let _span = tracing::debug_span!("frame", index).entered();
        crate::slam::pipeline::checked_size(&frame, &self.intrinsics, index)?;
        let ctx = self.ctx.clone();
        let tracking_turn = ctx.turns().tracking();
        let t1 = StageTimer::start("keyframe_selection");
        let gray = GrayImage::from_rgb8(&frame.rgb);
        let wanted = self.selector.observe(&gray).is_keyframe;
        let untaken = self.sent_keyframes - self.taken_keyframes;
        let bound = self.cfg.max_pending.max(1) + self.cfg.max_held;
        let skipped = wanted && self.cfg.overload == Overload::SkipKeyframes && untaken >= bound;
        let keyframe = wanted && !skipped;
        self.selection_ms += t1.ms();

        let t0 = StageTimer::start("tracking");
        let last = self.frames.last().map_or(Se3::IDENTITY, |f| f.t_cw);
        // Every keyframe so far resolved: the mapper will track this frame against the newest
        // at once, and this is that alignment, from the same prediction.
        let caught_up = !keyframe && self.keyframes.len() == self.sent_keyframes;
        let predicted = crate::slam::frontend::constant_velocity(&self.frames);
        let (t_cw, tracking, anchor) = match &self.reference {
            None => (last, TrackingSource::Pending, index),
            Some(r) if caught_up => {
                let init = predicted;
                match r.align(&gray, init) {
                    Some(t) => (t, TrackingSource::Keyframe, r.frame),
                    None => (init, TrackingSource::Lost, r.frame),
                }
            }
            Some(r) => {
                let init = self.last_provisional.unwrap_or(predicted);
                match r.align(&gray, init) {
                    Some(t) => {
                        self.last_provisional = Some(t);
                        (t, TrackingSource::Pending, r.frame)
                    }
                    None => (last, TrackingSource::Pending, r.frame),
                }
            }
        };
        self.tracking_ms += t0.ms();
        drop(tracking_turn);
        if skipped {
            self.skipped += 1;
            tracing::debug!(
                index,
                untaken,
                "keyframe answered as a frame: mapping behind"
            );
        }
        if keyframe {
            while self.sent_keyframes - self.taken_keyframes >= self.cfg.max_pending.max(1)
                && self.cfg.overload == Overload::Block
            {
                updates.extend(self.wait_for_report()?);
            }
        }
        let out = FrameOutput {
            index,
            timestamp: frame.timestamp,
            t_cw,
            keyframe,
            tracking,
            loop_closed: false,
        };
        let frame = FrameInput {
            // Only a keyframe's original goes to the learned models.
            full_rgb: frame.full_rgb.filter(|_| keyframe),
            ..frame
        };
        let sent = self.jobs.as_ref().is_some_and(|j| {
            j.send(Job {
                frame,
                gray,
                keyframe,
            })
            .is_ok()
        });
        if !sent {
            return Err(self.stopped_error());
        }
        self.sent += 1;
        self.sent_keyframes += keyframe as usize;
        self.frames.push(out);
        self.anchors.push(anchor);
        Ok(LiveOutput {
            frame: out,
            updates,
            mapping_lag: self.mapping_lag(),
            keyframes_held: 0,
            keyframes_from_held: Vec::new(),
            keyframe_skipped: skipped,
            priors: std::mem::take(&mut self.priors),
        })
    }

    /// The keyframe revisions that have arrived (without waiting); an error once mapping
    /// failed.
    pub fn poll(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        let mut updates = Vec::new();
        loop {
            match self.reports.try_recv() {
                Ok(r) => updates.extend(self.apply(r)?),
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => {
                    if self.sent > self.taken || self.stopped.is_some() {
                        return Err(self.stopped_error());
                    }
                    break;
                }
            }
        }
        Ok(updates)
    }

    fn wait_for_report(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        match self.reports.recv() {
            Ok(r) => self.apply(r),
            Err(_) => Err(self.stopped_error()),
        }
    }

    fn apply(
        &mut self,
        r: Result<Report, PipelineError>,
    ) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        let r = match r {
            Ok(r) => r,
            Err(e) => {
                self.stopped = Some(e.to_string());
                return Err(e);
            }
        };
        self.taken += 1;
        self.taken_keyframes += r.keyframe as usize;
        for (i, (out, anchor)) in r.frames.into_iter().enumerate() {
            self.frames[r.first + i] = out;
            self.anchors[r.first + i] = anchor;
        }
        self.resolved = r.resolved;
        self.priors.extend(r.priors);
        if let Some(s) = r.snapshot {
            self.snapshot = s;
        }
        let Some(KeyframeChange {
            first,
            keyframes,
            reference,
        }) = r.keyframes
        else {
            return Ok(Vec::new());
        };
        let known = self.keyframes.len();
        let mut updates = Vec::new();
        // One revision per keyframe resolved (the first lists every keyframe that moved),
        // as behind RGB-D tracking.
        let first = self.unreported.take().map_or(first, |u| u.min(first));
        let moved = keyframes[first.min(keyframes.len())..].to_vec();
        for (j, k) in keyframes.iter().enumerate().skip(known) {
            updates.push(KeyframesUpdated {
                mapped_frame: k.0,
                keyframes: if j == known {
                    moved.clone()
                } else {
                    Vec::new()
                },
                loop_closed: r.loop_closed && j == known,
            });
        }
        if keyframes.len() > known {
            // Provisional poses start again from the newest keyframe.
            self.last_provisional = None;
        } else {
            self.unreported = Some(first);
        }
        if let Some(reference) = reference {
            self.intrinsics = reference.intrinsics;
            self.reference = Some(reference);
        }
        self.keyframes = keyframes;
        Ok(updates)
    }

    fn stopped_error(&self) -> PipelineError {
        PipelineError::Mapping(
            self.stopped
                .clone()
                .unwrap_or_else(|| "the mapper thread ended".into()),
        )
    }

    /// Waits until the mapper has taken in every frame handed over (a render's or a test's
    /// sync point), returning the revisions.
    pub fn wait_until_mapped(&mut self) -> Result<Vec<KeyframesUpdated>, PipelineError> {
        let mut updates = self.poll()?;
        while self.sent > self.taken {
            updates.extend(self.wait_for_report()?);
        }
        Ok(updates)
    }

    /// The resolved frames (as in line: frames whose window is not resolved are not in it).
    pub fn frames(&self) -> &[FrameOutput] {
        &self.frames[..self.resolved]
    }

    /// The resolved keyframes with their current poses.
    pub fn keyframe_poses(&self) -> Vec<(usize, f64, Se3)> {
        self.keyframes.clone()
    }

    /// The frame index of the keyframe frame `index`'s pose follows (a provisional answer's:
    /// the keyframe it was aligned against; itself before the first window).
    pub fn anchor_frame(&self, index: usize) -> Option<usize> {
        self.anchors.get(index).copied()
    }

    /// Keyframes made but not resolved yet (the window being gathered included).
    pub fn mapping_lag(&self) -> usize {
        self.sent_keyframes - self.keyframes.len()
    }

    /// Keyframes answered as frames because mapping was behind.
    pub fn keyframes_skipped(&self) -> usize {
        self.skipped
    }

    pub fn intrinsics(&self) -> &PinholeIntrinsics {
        &self.intrinsics
    }

    pub fn snapshot(&self) -> &MapperSnapshot {
        &self.snapshot
    }

    /// Mean stage times per keyframe: keyframe selection's from here, the rest from the last
    /// report (tracking there is the resolution's).
    pub fn stage_times(&self) -> StageTimes {
        let n = self.sent_keyframes.max(1) as f64;
        StageTimes {
            keyframe_selection_ms: self.selection_ms / n,
            ..self.snapshot.stages.clone()
        }
    }

    pub fn pipeline(&self) -> MutexGuard<'_, Pipeline> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Lets the mapper take in every frame it has and returns the pipeline (its own frame
    /// log; the last window is resolved by [`Pipeline::finish`], the caller's), with the
    /// revisions that arrived meanwhile and mapping's error, if it failed.
    pub fn finish(mut self) -> (Pipeline, Vec<KeyframesUpdated>, Option<PipelineError>) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let mut updates = Vec::new();
        let mut error = None;
        while let Ok(r) = self.reports.try_recv() {
            match self.apply(r) {
                Ok(u) => updates.extend(u),
                Err(e) => error = Some(e),
            }
        }
        if error.is_none() && self.sent > self.taken {
            error = Some(self.stopped_error());
        }
        let shared = Arc::try_unwrap(self.shared)
            .ok()
            .expect("the mapper thread has ended");
        let mut p = shared.into_inner().unwrap_or_else(|e| e.into_inner());
        p.restore_prior_records(std::mem::take(&mut self.priors));
        // The keyframe test ran here; the provisional alignments are not the pipeline's.
        p.add_tracking_times(0.0, self.selection_ms);
        (p, updates, error)
    }
}

/// The first index where `now` differs from `before` (`now.len()` when it only grew).
fn first_change<T: PartialEq>(before: &[T], now: &[T]) -> usize {
    before
        .iter()
        .zip(now)
        .position(|(a, b)| a != b)
        .unwrap_or(before.len().min(now.len()))
}

/// The mapper thread: takes in each frame, in order, and reports what changed. Ends when the
/// sender is dropped (after the frames queued) or at the first error (reported).
fn run_mapper(
    shared: &Mutex<Pipeline>,
    jobs: &Receiver<Job>,
    reports: &Sender<Result<Report, PipelineError>>,
    record_maps: bool,
    on_mapped: Option<OnMapped>,
) {
    let lock = || shared.lock().unwrap_or_else(|e| e.into_inner());
    // What the last report left the caller with.
    let mut frames: Vec<(Se3, bool, TrackingSource)> = Vec::new();
    let mut keyframes: Vec<(usize, Se3)> = Vec::new();
    let mut corrections = 0;
    while let Ok(job) = jobs.recv() {
        let mut p = lock();
        let frame = p.received();
        let keyframe = job.keyframe;
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            p.process_decided(job.frame, job.gray, job.keyframe)?;
            let now: Vec<_> = p
                .frames()
                .iter()
                .map(|f| (f.t_cw, f.loop_closed, f.tracking))
                .collect();
            let first = first_change(&frames, &now);
            let resolved = now.len();
            let changed = (first..resolved)
                .map(|i| (p.frames()[i], p.anchor_frame(i).unwrap_or(i)))
                .collect();
            frames = now;
            let kfs = p.keyframe_poses();
            let kf_now: Vec<(usize, Se3)> = kfs.iter().map(|k| (k.0, k.2)).collect();
            let kf_first = first_change(&keyframes, &kf_now);
            let grew = kf_now.len() > keyframes.len();
            let moved = kf_first < kf_now.len();
            keyframes = kf_now;
            let made = p.loop_stats().map_or(0, |l| l.corrections);
            let loop_closed = made > corrections;
            corrections = made;
            let snapshot = grew.then(|| mapper_snapshot(&p, record_maps)).transpose()?;
            Ok(Report {
                keyframe,
                first,
                frames: changed,
                resolved,
                keyframes: moved.then(|| KeyframeChange {
                    first: kf_first,
                    keyframes: kfs,
                    reference: p.provisional_reference(),
                }),
                loop_closed,
                priors: p.take_prior_records(),
                snapshot,
            })
        }))
        .unwrap_or_else(|_| {
            Err(PipelineError::Mapping(format!(
                "internal error while mapping frame {frame}"
            )))
        });
        drop(p);
        if let (
            Some(f),
            Ok(Report {
                snapshot: Some(s), ..
            }),
        ) = (&on_mapped, &result)
        {
            f(s);
        }
        let failed = result.is_err();
        if reports.send(result).is_err() || failed {
            return;
        }
    }
}

#[cfg(test)]
mod tests;
