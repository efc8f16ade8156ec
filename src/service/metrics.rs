//! Server-wide counters and latency histograms, exposed by REST as Prometheus text
//! (`GET /metrics`, exposition format 0.0.4). Atomics only: workers record without locks.

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

/// Upper bounds (seconds) of the latency buckets: a non-keyframe on a GPU takes milliseconds,
/// a keyframe's joint optimisation on lavapipe tens of seconds.
const BOUNDS_S: [f64; 14] = [
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0,
];

/// A cumulative Prometheus histogram.
pub struct Histogram {
    counts: [AtomicU64; BOUNDS_S.len()],
    /// Observations above the last bound (`+Inf` adds them).
    over: AtomicU64,
    sum_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Self {
            counts: std::array::from_fn(|_| AtomicU64::new(0)),
            over: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
        }
    }
}

impl Histogram {
    pub fn observe(&self, seconds: f64) {
        let s = if seconds.is_finite() {
            seconds.max(0.0)
        } else {
            0.0
        };
        match BOUNDS_S.iter().position(|b| s <= *b) {
            Some(i) => self.counts[i].fetch_add(1, Ordering::Relaxed),
            None => self.over.fetch_add(1, Ordering::Relaxed),
        };
        self.sum_ns.fetch_add((s * 1e9) as u64, Ordering::Relaxed);
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let mut cum = 0u64;
        let sep = if labels.is_empty() { "" } else { "," };
        for (b, c) in BOUNDS_S.iter().zip(&self.counts) {
            cum += c.load(Ordering::Relaxed);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        cum += self.over.load(Ordering::Relaxed);
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {cum}");
        let sum = self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9;
        let braces = if labels.is_empty() {
            String::new()
        } else {
            format!("{{{labels}}}")
        };
        let _ = writeln!(out, "{name}_sum{braces} {sum}");
        let _ = writeln!(out, "{name}_count{braces} {cum}");
    }
}

/// What the server counts across sessions (monotonic even when sessions leave memory).
#[derive(Default)]
pub struct Metrics {
    pub frames_processed: AtomicU64,
    pub keyframes: AtomicU64,
    /// Frames refused before or by the pipeline.
    pub frames_refused: AtomicU64,
    pub sessions_created: AtomicU64,
    /// Worker time per processed frame, split by whether it became a keyframe (keyframes run
    /// the expansion and joint optimisation).
    pub frame_seconds: Histogram,
    pub keyframe_seconds: Histogram,
    /// REST renders, request to encoded image.
    pub render_seconds: Histogram,
    /// Loop closures applied, and how long each held up its session's frame intake.
    pub loop_corrections: AtomicU64,
    pub loop_correction_seconds: Histogram,
    /// Connections closed at accept because the server's connection limit was reached.
    pub connections_refused: AtomicU64,
    /// Connections closed for sending no request within the header timeout.
    pub connections_timed_out: AtomicU64,
    /// Sessions refused by the creation rate limit.
    pub sessions_rate_limited: AtomicU64,
    /// Frame results a stream could not hold for a client that stopped reading (announced
    /// to it as a gap, fetchable over REST).
    pub results_gapped: AtomicU64,
}

/// The gauges that are read from the sessions at scrape time.
pub struct Gauges {
    /// (state, count) for every state.
    pub sessions: Vec<(&'static str, usize)>,
    /// Frames waiting in sessions' queues, summed.
    pub queued_frames: usize,
    pub gaussians: u64,
    pub draining: bool,
    /// The device's turns (gpu::turns), since start.
    pub turns: crate::gpu::turns::TurnStats,
    /// (session id, device time of its mapping slices in s) for the sessions in memory.
    pub session_device_s: Vec<(String, f64)>,
}

impl Metrics {
    /// The Prometheus text exposition of the counters and `g`.
    pub fn render(&self, g: &Gauges) -> String {
        let mut o = String::new();
        let head = |o: &mut String, name: &str, kind: &str, help: &str| {
            let _ = writeln!(o, "# HELP {name} {help}");
            let _ = writeln!(o, "# TYPE {name} {kind}");
        };
        head(
            &mut o,
            "geogs_sessions",
            "gauge",
            "Sessions in memory, by state.",
        );
        for (state, n) in &g.sessions {
            let _ = writeln!(o, "geogs_sessions{{state=\"{state}\"}} {n}");
        }
        let counters = [
            (
                "geogs_sessions_created_total",
                "Sessions created since start.",
                &self.sessions_created,
            ),
            (
                "geogs_frames_processed_total",
                "Frames the pipelines processed.",
                &self.frames_processed,
            ),
            (
                "geogs_keyframes_total",
                "Frames that became keyframes.",
                &self.keyframes,
            ),
            (
                "geogs_frames_refused_total",
                "Frames refused (bad input, closed sessions).",
                &self.frames_refused,
            ),
            (
                "geogs_loop_corrections_total",
                "Loop closures applied to keyframes, frames and maps.",
                &self.loop_corrections,
            ),
            (
                "geogs_connections_refused_total",
                "Connections closed at accept: the connection limit was reached.",
                &self.connections_refused,
            ),
            (
                "geogs_connections_timed_out_total",
                "Connections closed for sending no request within the header timeout.",
                &self.connections_timed_out,
            ),
            (
                "geogs_sessions_rate_limited_total",
                "Session creations refused by the per-client rate limit.",
                &self.sessions_rate_limited,
            ),
            (
                "geogs_results_gapped_total",
                "Frame results not delivered on a stream whose client stopped reading \
                 (announced as a gap; fetchable over REST).",
                &self.results_gapped,
            ),
        ];
        for (name, help, c) in counters {
            head(&mut o, name, "counter", help);
            let _ = writeln!(o, "{name} {}", c.load(Ordering::Relaxed));
        }
        head(
            &mut o,
            "geogs_queued_frames",
            "gauge",
            "Frames waiting in the sessions' queues.",
        );
        let _ = writeln!(o, "geogs_queued_frames {}", g.queued_frames);
        head(
            &mut o,
            "geogs_gaussians",
            "gauge",
            "Gaussians in the maps of sessions in memory.",
        );
        let _ = writeln!(o, "geogs_gaussians {}", g.gaussians);
        head(
            &mut o,
            "geogs_draining",
            "gauge",
            "1 while the server drains after SIGTERM.",
        );
        let _ = writeln!(o, "geogs_draining {}", u8::from(g.draining));
        let turns = [
            (
                "geogs_mapping_slices_total",
                "Mapping slices (optimisation steps that update a map) run on the device since \
                 start (the start-up's kernel warm-up included).",
                g.turns.slices as f64,
            ),
            (
                "geogs_mapping_device_seconds_total",
                "Device time the mapping slices held, all sessions.",
                g.turns.mapping_s,
            ),
            (
                "geogs_mapping_wait_seconds_total",
                "Time mapping slices waited for their turn (other sessions' slices, tracking).",
                g.turns.waited_s,
            ),
            (
                "geogs_mapping_slices_yielded_out_total",
                "Mapping slices that started during tracking after waiting the longest yield.",
                g.turns.yielded_out as f64,
            ),
        ];
        for (name, help, v) in turns {
            head(&mut o, name, "counter", help);
            let _ = writeln!(o, "{name} {v}");
        }
        head(
            &mut o,
            "geogs_session_mapping_device_seconds",
            "gauge",
            "Device time of each in-memory session's mapping slices.",
        );
        for (id, s) in &g.session_device_s {
            let _ = writeln!(
                o,
                "geogs_session_mapping_device_seconds{{session=\"{id}\"}} {s}"
            );
        }
        head(
            &mut o,
            "geogs_frame_processing_seconds",
            "histogram",
            "Worker time per frame, by kind (keyframes include expansion and joint optimisation).",
        );
        self.frame_seconds
            .write(&mut o, "geogs_frame_processing_seconds", "kind=\"frame\"");
        self.keyframe_seconds.write(
            &mut o,
            "geogs_frame_processing_seconds",
            "kind=\"keyframe\"",
        );
        head(
            &mut o,
            "geogs_render_seconds",
            "histogram",
            "REST renders, request to encoded image.",
        );
        self.render_seconds
            .write(&mut o, "geogs_render_seconds", "");
        head(
            &mut o,
            "geogs_loop_correction_seconds",
            "histogram",
            "Time a loop correction (pose graph, corrections, global map adjustment) held up \
             its session's frames.",
        );
        self.loop_correction_seconds
            .write(&mut o, "geogs_loop_correction_seconds", "");
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let h = Histogram::default();
        for s in [0.001, 0.02, 0.02, 7.0, 1e6, f64::NAN] {
            h.observe(s);
        }
        let mut o = String::new();
        h.write(&mut o, "x", "");
        assert!(o.contains("x_bucket{le=\"0.005\"} 2\n"), "{o}"); // 0.001 and NaN (as 0)
        assert!(o.contains("x_bucket{le=\"0.025\"} 4\n"), "{o}");
        assert!(o.contains("x_bucket{le=\"10\"} 5\n"), "{o}");
        assert!(o.contains("x_bucket{le=\"+Inf\"} 6\n"), "{o}");
        assert!(o.contains("x_count 6\n"), "{o}");
    }
}
