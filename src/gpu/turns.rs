//! Turns on a shared device (issue 37): every user's mapping runs in slices (one optimisation
//! step each) that take turns in the order they asked, and give way to tracking, so that one
//! session's mapping never starves another's frames.
//!
//! Tracking holds a [`TrackingTurn`] while it works on a frame (a live RGB-D session's
//! tracking and keyframe test, `slam::live`; every pose-only optimisation step, such as a
//! monocular session's photometric tracking; in-line RGB-D tracking takes none). A mapping slice
//! ([`Turns::mapping`]) starts when fewer than `mapping_slices` slices run, every slice that
//! asked before it has started, and no tracking is in progress, or once it has waited
//! `max_yield` for tracking (a steady stream of frames slows mapping down, never stops it).
//! With one slice per step and several sessions mapping, their steps alternate. A slice ends
//! with the step's read-back, so its duration is the device time the step held, which the
//! turn reports for per-session accounting.
//!
//! On lavapipe the "device" is the CPU's cores: tracking (CPU) and mapping (the same cores)
//! compete directly, which is where giving way matters most; on a GPU, RGB-D tracking runs on
//! the CPU and only the slice order matters.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

pub use crate::config::TurnsConfig;

/// Counters of one device's turns (for `/metrics`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TurnStats {
    /// Mapping slices run.
    pub slices: u64,
    /// Time slices held the device, summed (s).
    pub mapping_s: f64,
    /// Time slices waited to start, summed (s).
    pub waited_s: f64,
    /// Slices that started while tracking was in progress, after waiting `max_yield`.
    pub yielded_out: u64,
}

#[derive(Default)]
struct State {
    tracking: usize,
    mapping: usize,
    next_ticket: u64,
    /// Tickets of the slices waiting, oldest first.
    waiting: VecDeque<u64>,
    stats: TurnStats,
}

/// One device's turns (see the module docs); [`GpuContext::turns`](super::GpuContext::turns).
pub struct Turns {
    cfg: TurnsConfig,
    state: Mutex<State>,
    changed: Condvar,
}

impl Turns {
    pub fn new(cfg: TurnsConfig) -> Self {
        Self {
            cfg,
            state: Mutex::default(),
            changed: Condvar::new(),
        }
    }

    pub fn config(&self) -> &TurnsConfig {
        &self.cfg
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Tracking works on a frame until the turn is dropped: mapping slices wait for it (up
    /// to `max_yield`). Never waits itself.
    pub fn tracking(&self) -> TrackingTurn<'_> {
        self.lock().tracking += 1;
        TrackingTurn { turns: self }
    }

    /// Waits for a mapping slice (see the module docs); the slice runs until the turn is
    /// dropped.
    pub fn mapping(&self) -> MappingTurn<'_> {
        let asked = Instant::now();
        let max_yield = Duration::from_secs_f64(self.cfg.max_yield_ms.clamp(0.0, 60_000.0) / 1e3);
        let slices = self.cfg.mapping_slices.max(1);
        let mut st = self.lock();
        let ticket = st.next_ticket;
        st.next_ticket += 1;
        st.waiting.push_back(ticket);
        let yielded_out = loop {
            let first = st.waiting.front() == Some(&ticket);
            let room = st.mapping < slices;
            let waited = asked.elapsed();
            if first && room && (st.tracking == 0 || waited >= max_yield) {
                break st.tracking > 0;
            }
            st = if first && room {
                // Only tracking holds this slice back: until it ends or the yield is over.
                self.changed
                    .wait_timeout(st, max_yield.saturating_sub(waited))
                    .unwrap_or_else(|e| e.into_inner())
                    .0
            } else {
                self.changed.wait(st).unwrap_or_else(|e| e.into_inner())
            };
        };
        st.waiting.pop_front();
        st.mapping += 1;
        let waited = asked.elapsed();
        st.stats.waited_s += waited.as_secs_f64();
        st.stats.yielded_out += u64::from(yielded_out);
        drop(st);
        // The next waiting slice may have room too (`mapping_slices` > 1).
        self.changed.notify_all();
        MappingTurn {
            turns: self,
            started: Instant::now(),
            waited,
        }
    }

    pub fn stats(&self) -> TurnStats {
        self.lock().stats
    }
}

/// Tracking in progress ([`Turns::tracking`]).
pub struct TrackingTurn<'a> {
    turns: &'a Turns,
}

impl Drop for TrackingTurn<'_> {
    fn drop(&mut self) {
        self.turns.lock().tracking -= 1;
        self.turns.changed.notify_all();
    }
}

/// A mapping slice in progress ([`Turns::mapping`]).
pub struct MappingTurn<'a> {
    turns: &'a Turns,
    started: Instant,
    waited: Duration,
}

impl MappingTurn<'_> {
    /// How long the slice waited for its turn.
    pub fn waited(&self) -> Duration {
        self.waited
    }

    /// How long the slice has held the device so far.
    pub fn held(&self) -> Duration {
        self.started.elapsed()
    }
}

impl Drop for MappingTurn<'_> {
    fn drop(&mut self) {
        let held = self.started.elapsed().as_secs_f64();
        let mut st = self.turns.lock();
        st.mapping -= 1;
        st.stats.slices += 1;
        st.stats.mapping_s += held;
        drop(st);
        self.turns.changed.notify_all();
    }
}

#[cfg(test)]
mod tests;
