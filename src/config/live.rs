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
    /// every keyframe is mapped, frames after it wait.
    #[default]
    Block,
    /// Tracking goes on: a keyframe wanted while mapping is that far behind is answered as a
    /// frame and held as tracking's reference, and handed to mapping once it has room (or at
    /// the end); a newer one replaces a held one, which stays a frame (counted). Fewer
    /// keyframes, none of them late.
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
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            max_pending: 2,
            overload: Overload::Block,
        }
    }
}
