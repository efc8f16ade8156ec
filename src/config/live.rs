//! A live session's settings for mapping behind tracking (`slam::live::LivePipeline`, issue
//! 37): how many keyframes may wait for the mapper and what happens past that.

/// What a session does when mapping falls `max_pending` keyframes behind tracking.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    clap::ValueEnum,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Overload {
    /// The next keyframe waits until mapping has taken one (back-pressure on the stream):
    /// every keyframe is mapped, frames after it wait (a stream is answered at the mapping
    /// rate: for offline uploads that must map every keyframe in line).
    Block,
    /// Tracking goes on: a keyframe wanted while mapping is that far behind is answered as a
    /// frame and held (the newest held is tracking's reference); held keyframes go to mapping
    /// in order as it has room (the rest at the end). Past `max_held` the newest held one is
    /// replaced and stays a frame (counted). No answer waits; under a sustained overload,
    /// fewer keyframes. The default: a live stream is answered at its frame rate (issue 37:
    /// at 10 fps on lavapipe, p95 78 ms and the closed trajectory within 1.22× of the
    /// in-line run's ATE, BENCHMARKS.md › Service; `Block` answered 0.56 frames/s).
    #[default]
    SkipKeyframes,
}

/// Mapping behind tracking: the limit on keyframes waiting for the mapper, and what happens
/// past it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LiveConfig {
    /// Keyframes tracked but not mapped yet (the one being mapped included) before
    /// `overload` applies. 2: one being mapped, one waiting, so that the mapper never idles
    /// while tracking runs ahead by more than a keyframe's mapping.
    pub max_pending: usize,
    pub overload: Overload,
    /// Keyframes [`Overload::SkipKeyframes`] holds for mapping at most (so at most
    /// `max_pending + max_held` keyframes are unmapped). 4: a burst of keyframes (a fast turn)
    /// is mapped late rather than thinned, as the in-line pipeline would map it; on a GPU
    /// that keeps up nothing is held.
    pub max_held: usize,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            max_pending: 2,
            overload: Overload::SkipKeyframes,
            max_held: 4,
        }
    }
}

/// How the users of one device share it (`gpu::turns`): mapping runs in slices that take
/// turns and give way to tracking.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TurnsConfig {
    /// Mapping slices (optimisation steps) that may run at once across sessions. 1: the
    /// device's queue runs one submission at a time anyway, and on lavapipe each slice has
    /// every core; sessions' steps alternate.
    pub mapping_slices: usize,
    /// How long a slice waits for tracking in progress before it starts anyway (ms). 50: a
    /// frame's tracking at 160×120 on lavapipe takes tens of ms, so a frame in progress
    /// finishes first; a steady stream of frames slows mapping, never stops it.
    pub max_yield_ms: f64,
}

impl Default for TurnsConfig {
    fn default() -> Self {
        Self {
            mapping_slices: 1,
            max_yield_ms: 50.0,
        }
    }
}

impl TurnsConfig {
    /// No waiting: for users of one device that are not sessions of one server (tests run
    /// in parallel on a shared test device), whose steps must not hold each other up.
    pub fn unshared() -> Self {
        Self {
            mapping_slices: usize::MAX,
            max_yield_ms: 0.0,
        }
    }
}
