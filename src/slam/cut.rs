//! Cutting optimisation short: a server that must exit within its drain deadline (SIGTERM)
//! cannot wait for minutes of final adjustment. Once [`CutShort::cut`] is called, every
//! optimisation loop of the pipeline (a keyframe's joint optimisation, the deferred global
//! steps of a loop correction, the final adjustment) stops before its next step; tracking,
//! expansion, pruning and the outputs carry on, so the session ends with the map as it stood.
//! [`SkippedSteps`] says what was left undone, so the session can be marked finishable.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A flag shared between whoever decides (the session manager's drain) and the pipeline's
/// loops (on the worker or the mapper thread). Clones share the flag.
#[derive(Clone, Debug, Default)]
pub struct CutShort(Arc<AtomicBool>);

impl CutShort {
    /// From now on optimisation loops stop before their next step. Idempotent.
    pub fn cut(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_cut(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// Optimisation steps a [`CutShort`] left undone (all zero if none).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SkippedSteps {
    /// Joint-optimisation steps of keyframes mapped after the cut (their Gaussians were
    /// placed, not optimised).
    pub keyframe_steps: usize,
    /// Deferred global-adjustment steps of loop corrections.
    pub global_steps: usize,
    /// Final-adjustment steps run, and planned.
    pub final_steps_done: usize,
    pub final_steps_planned: usize,
}

impl SkippedSteps {
    /// Whether anything was left undone.
    pub fn any(&self) -> bool {
        self.keyframe_steps > 0
            || self.global_steps > 0
            || self.final_steps_done < self.final_steps_planned
    }

    /// One line for logs and session records.
    pub fn describe(&self) -> String {
        format!(
            "final adjustment {} of {} steps; {} keyframe and {} global optimisation steps skipped",
            self.final_steps_done, self.final_steps_planned, self.keyframe_steps, self.global_steps
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_and_skips_are_counted() {
        let a = CutShort::default();
        let b = a.clone();
        assert!(!b.is_cut());
        a.cut();
        assert!(b.is_cut());
        let mut s = SkippedSteps::default();
        assert!(!s.any());
        s.final_steps_planned = 10;
        s.final_steps_done = 10;
        assert!(!s.any(), "a final adjustment that ran in full");
        s.final_steps_done = 3;
        assert!(s.any());
        assert!(s.describe().contains("3 of 10"), "{}", s.describe());
    }
}
