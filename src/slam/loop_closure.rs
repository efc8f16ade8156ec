//! Online loop closure for maps with metric depth (paper §III-E): each new keyframe is
//! described ([`PlaceDescriptor`]), compared with the keyframes of every earlier window (paper
//! Eq. 11, j < k), the most similar above τ_sim is verified by dense RGB-D registration, and
//! verified loops join a pose graph over the keyframes whose optimisation yields the
//! corrections ΔT_i the pipeline applies to keyframes, frames and Gaussians.
//!
//! The registration starts from the current estimate of the relative pose, which finds loops
//! whose drift is within the dense alignment's basin (centimetres and a few degrees at the
//! working resolution), and from a coarse estimate made from the images alone (tracked corners
//! and their depths, [`super::sparse_init`]), which reaches loops however far the drift has
//! moved the estimate, as long as the two views look alike (image motion within Lucas–Kanade's
//! reach, ~80 px at the working size); the better verified of the two counts. A constraint is kept only when enough of the view registers
//! ([`LoopClosureConfig::min_inlier_fraction`]) with a small depth residual, and again only
//! when the optimised graph agrees with it (the pose graph's χ² test).

use std::time::Instant;

use crate::geometry::{PinholeIntrinsics, Se3, Sim3};

use super::odometry::{align, OdometryParams, RgbdImage};
use super::place::{similarity, GradientThumbnail, PlaceDescriptor};
use super::pose_graph::{Edge, EdgeKind, Group, Optimized, PoseGraph, PoseGraphOptions};
use super::sparse_init::sparse_relative_pose;

pub use crate::config::LoopClosureConfig;

/// Loop candidates for keyframe `query` are the keyframes before the returned index: those of
/// the windows before the one `query` is new in, less the `skip_recent` most recent of them.
/// Window 0 holds keyframes 0 … w − 1; window m ≥ 1 starts with the last keyframe of window
/// m − 1 (paper §III-A: shared for scale alignment) and adds m·w … (m + 1)·w − 1, so keyframe q
/// is new in window ⌊q / w⌋, and window m's first keyframe (shared) is m·w − 1.
pub fn first_candidate_excluded(query: usize, window: usize, skip_recent: usize) -> usize {
    let w = window.max(1);
    let first_of = |m: usize| if m == 0 { 0 } else { m * w - 1 };
    (query / w).checked_sub(skip_recent).map_or(0, first_of)
}

/// The keyframes the global map adjustment steps over after a correction, in order:
/// `steps_per_keyframe` rounds over every keyframe while that fits in `max_steps`; otherwise
/// rounds over the ⌈max_steps / steps_per_keyframe⌉ keyframes whose views the correction moved
/// most (camera-centre shift, rotation angle and |log scale|, in map units, radians and
/// log-units: their Gaussians moved with them, so their seams with their neighbours need the
/// refit most), cut at `max_steps`.
/// `t_cw[k]` is keyframe k's pose before the correction.
pub fn global_adjustment_schedule(
    t_cw: &[Se3],
    corrections: &[Sim3],
    steps_per_keyframe: usize,
    max_steps: usize,
) -> Vec<usize> {
    let n = t_cw.len().min(corrections.len());
    if n == 0 || steps_per_keyframe == 0 || max_steps == 0 {
        return Vec::new();
    }
    let mut chosen: Vec<usize> = (0..n).collect();
    if steps_per_keyframe * n > max_steps {
        let moved = |k: usize| {
            let centre = t_cw[k].inverse().translation;
            let c = &corrections[k];
            (c.transform_point(centre) - centre).length()
                + c.rotation.angle_between(glam::DQuat::IDENTITY)
                + c.scale.ln().abs()
        };
        let moves: Vec<f64> = (0..n).map(moved).collect();
        // Largest first; ties (and NaNs, last) by keyframe index, so schedules are reproducible.
        chosen.sort_by(|&a, &b| {
            moves[b]
                .partial_cmp(&moves[a])
                .unwrap_or_else(|| moves[a].is_nan().cmp(&moves[b].is_nan()))
                .then(a.cmp(&b))
        });
        chosen.truncate(max_steps.div_ceil(steps_per_keyframe).min(n));
        chosen.sort_unstable();
    }
    let steps = (steps_per_keyframe * chosen.len()).min(max_steps);
    (0..steps).map(|it| chosen[it % chosen.len()]).collect()
}

/// A verified loop: keyframe `query` seen from keyframe `matched` as `t_query_matched`.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct LoopConstraint {
    pub query: usize,
    pub matched: usize,
    pub similarity: f32,
    pub t_query_matched: Se3,
    pub inlier_fraction: f64,
    pub depth_rmse: f64,
    /// The registration that verified it started from the sparse estimate (not from the
    /// current poses).
    pub from_sparse: bool,
    /// Monocular: the factor the query keyframe's map must be scaled by to agree with the
    /// matched one's (ρ_matched / ρ_query, ρ = map depth / predicted depth; 1 with metric
    /// depth); the loop edge is the Sim(3) of this scale and `t_query_matched⁻¹`.
    pub scale: f64,
}

/// What loop closure did over a session.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LoopStats {
    /// Candidates above τ_sim that were verified.
    pub candidates: usize,
    /// Loops in the pose graph.
    pub accepted: usize,
    /// Candidates that failed verification, or whose edge the pose graph rejected.
    pub rejected: usize,
    pub detection_ms: f64,
    pub pose_graph_ms: f64,
    /// The accepted loops, as (query, matched) keyframe indices.
    pub edges: Vec<(usize, usize)>,
    /// Corrections applied (keyframes whose loops changed the graph).
    pub corrections: usize,
    /// How long the latest and the longest correction held up the keyframe (ms): pose graph,
    /// correcting poses and Gaussians, and the global map adjustment. A session's frame
    /// intake waits this long on top of the keyframe's own work.
    pub last_correction_ms: f64,
    pub max_correction_ms: f64,
}

impl LoopStats {
    /// Counts a correction that took `ms`.
    pub fn record_correction(&mut self, ms: f64) {
        self.corrections += 1;
        self.last_correction_ms = ms;
        self.max_correction_ms = self.max_correction_ms.max(ms);
    }
}

/// The pipeline-independent part of loop closure: descriptors, candidates, verification and
/// the pose graph. The pipeline feeds it keyframes and applies the corrections it returns.
pub struct LoopCloser {
    cfg: LoopClosureConfig,
    /// The pipeline's window (new keyframes per window; consecutive windows share one).
    window: usize,
    descriptor: Box<dyn PlaceDescriptor>,
    /// The dense registration's settings (the pipeline's tracking alignment).
    alignment: OdometryParams,
    descriptors: Vec<Vec<f32>>,
    keyframes: Vec<RgbdImage>,
    loops: Vec<LoopConstraint>,
    /// `odometry[i]`: keyframe i+1 seen from keyframe i, measured before any correction
    /// moved them (a corrected pair would measure the graph's answer, not the odometry).
    odometry: Vec<Sim3>,
    /// SE(3) with metric depth; Sim(3) on the monocular path, where scale drifts too.
    group: Group,
    /// The graph's own units: measurements are kept as first made, so every keyframe's node
    /// carries the scale its map has been corrected by so far (1 under SE(3)), and a loop or
    /// odometry edge measured in the maps' current units is divided back into these.
    units: Vec<f64>,
    /// The loops' edges in the graph's units, one per `loops` entry.
    loop_edges: Vec<Sim3>,
    pub stats: LoopStats,
}

impl LoopCloser {
    /// With the model-free descriptor (no MegaLoc model is wired yet), for a pipeline whose
    /// windows hold `window` new keyframes.
    pub fn new(cfg: LoopClosureConfig, window: usize, alignment: OdometryParams) -> Self {
        Self::with_descriptor(
            cfg,
            window,
            alignment,
            Box::new(GradientThumbnail::default()),
        )
    }

    pub fn with_descriptor(
        cfg: LoopClosureConfig,
        window: usize,
        alignment: OdometryParams,
        descriptor: Box<dyn PlaceDescriptor>,
    ) -> Self {
        Self {
            cfg,
            window: window.max(1),
            descriptor,
            alignment,
            descriptors: Vec::new(),
            keyframes: Vec::new(),
            loops: Vec::new(),
            odometry: Vec::new(),
            group: Group::Se3,
            units: Vec::new(),
            loop_edges: Vec::new(),
            stats: LoopStats::default(),
        }
    }

    /// The pose graph over Sim(3) (monocular maps, whose scale drifts).
    pub fn with_scale_drift(mut self) -> Self {
        self.group = Group::Sim3;
        self
    }

    /// σ (m, rad) of this closer's loop edges: dense registrations with depth, prior
    /// predictions monocular.
    fn loop_sigma(&self) -> (f64, f64) {
        match self.group {
            Group::Sim3 => self.cfg.mono_loop_sigma,
            Group::Se3 => self.cfg.loop_sigma,
        }
    }

    pub fn descriptor_name(&self) -> &'static str {
        self.descriptor.name()
    }

    /// Whether the place descriptor wants keyframes as they arrived rather than at the working
    /// resolution ([`PlaceDescriptor::wants_full_resolution`]).
    pub fn wants_full_resolution(&self) -> bool {
        self.descriptor.wants_full_resolution()
    }

    /// The loops in the pose graph (those it rejected are gone).
    pub fn loops(&self) -> &[LoopConstraint] {
        &self.loops
    }

    /// Registers the next keyframe (its colour image and working-resolution RGB-D) and
    /// returns the loops verified for it against earlier keyframes at `poses_cw` (every
    /// keyframe's current pose, this one's last).
    pub fn add_keyframe(
        &mut self,
        rgb: &::image::RgbImage,
        rgbd: RgbdImage,
        poses_cw: &[Se3],
        k: &PinholeIntrinsics,
    ) -> Vec<LoopConstraint> {
        let t0 = Instant::now();
        let query = self.descriptors.len();
        assert_eq!(poses_cw.len(), query + 1, "one pose per keyframe");
        let scored = self.propose(rgb);
        let found = self.verify_rgbd(query, scored, &rgbd, poses_cw, k);
        self.keyframes.push(rgbd);
        self.stats.detection_ms += t0.elapsed().as_secs_f64() * 1e3;
        found
    }

    /// Describes the next keyframe and returns its loop candidates: (keyframe, similarity)
    /// above τ_sim among the keyframes of the earlier windows ([`first_candidate_excluded`]),
    /// most similar first, at most `max_loops`. Counted as candidates; the caller verifies
    /// them.
    pub fn propose(&mut self, rgb: &::image::RgbImage) -> Vec<(usize, f32)> {
        let query = self.descriptors.len();
        // A keyframe the descriptor fails on (a learned model's error) takes part in no loop.
        let d = self.descriptor.describe(rgb).unwrap_or_else(|e| {
            tracing::warn!(keyframe = query, "no place descriptor: {e}");
            Vec::new()
        });
        let last_candidate =
            first_candidate_excluded(query, self.window, self.cfg.skip_recent_windows);
        let tau = self
            .cfg
            .similarity_threshold
            .unwrap_or(self.descriptor.threshold());
        let described = |i: &usize| !d.is_empty() && !self.descriptors[*i].is_empty();
        let mut scored: Vec<(usize, f32)> = (0..last_candidate)
            .filter(described)
            .map(|i| (i, similarity(&d, &self.descriptors[i])))
            .filter(|(_, s)| *s > tau)
            .collect();
        scored.sort_by(|a, b| b.1.total_cmp(&a.1));
        scored.truncate(self.cfg.max_loops);
        self.descriptors.push(d);
        self.stats.candidates += scored.len();
        scored
    }

    /// Verifies candidates of the RGB-D keyframe `query` by dense registration.
    fn verify_rgbd(
        &mut self,
        query: usize,
        scored: Vec<(usize, f32)>,
        rgbd: &RgbdImage,
        poses_cw: &[Se3],
        k: &PinholeIntrinsics,
    ) -> Vec<LoopConstraint> {
        let mut found = Vec::new();
        for (matched, s) in scored {
            let reference = &self.keyframes[matched];
            // Dense registration from the current estimate and, when the images give one,
            // from the sparse estimate; the better verified result counts.
            let mut inits = vec![(poses_cw[query] * poses_cw[matched].inverse(), false)];
            if let Some(p) = &self.cfg.sparse_init {
                if let Some(e) = sparse_relative_pose(reference, rgbd, k, p) {
                    inits.push((e.t_cur_ref, true));
                }
            }
            let verified = inits
                .into_iter()
                .filter_map(|(init, from_sparse)| {
                    align(reference, rgbd, k, init, &self.alignment)
                        .ok()
                        .map(|r| (r, from_sparse))
                })
                .filter(|(r, _)| {
                    r.inlier_fraction >= self.cfg.min_inlier_fraction
                        && r.depth_rmse <= self.cfg.max_depth_rmse
                })
                .max_by(|a, b| a.0.inlier_fraction.total_cmp(&b.0.inlier_fraction));
            match verified {
                Some((r, from_sparse)) => found.push(LoopConstraint {
                    query,
                    matched,
                    similarity: s,
                    t_query_matched: r.t_cur_ref,
                    inlier_fraction: r.inlier_fraction,
                    depth_rmse: r.depth_rmse,
                    from_sparse,
                    scale: 1.0,
                }),
                None => {
                    tracing::debug!(
                        query,
                        matched,
                        similarity = s,
                        "loop candidate not verified"
                    );
                    self.stats.rejected += 1;
                }
            }
        }
        found
    }

    /// Adds `new` loops to the graph over the keyframes at `poses_cw` (the first keyframe
    /// fixed) and optimises it. Returns the optimised graph, or `None` when no new loop
    /// survived it (nothing to correct). Loop edges the graph rejects are dropped and counted.
    ///
    /// Odometry edges are measured from the poses when a keyframe first enters a graph, and
    /// kept: after a correction the poses are the graph's answer, and measuring again would
    /// let every later closure pull old loops tighter at the odometry's expense.
    pub fn close(
        &mut self,
        new: Vec<LoopConstraint>,
        poses_cw: &[Se3],
    ) -> Result<Option<Optimized>, super::pose_graph::PoseGraphError> {
        if new.is_empty() {
            return Ok(None);
        }
        let t0 = Instant::now();
        // A keyframe added since the last graph is in its predecessor's units (it was chained
        // from it at the map's current scale).
        while self.units.len() < poses_cw.len() {
            self.units.push(self.units.last().copied().unwrap_or(1.0));
        }
        let measured = self.odometry.len();
        for i in measured + 1..poses_cw.len() {
            let rigid = poses_cw[i - 1] * poses_cw[i].inverse();
            let c = self.units[i - 1];
            self.odometry
                .push(Sim3::new(rigid.rotation, rigid.translation / c, 1.0));
        }
        // New loops were measured in the maps' current units: into the graph's.
        for l in &new {
            let rigid = l.t_query_matched.inverse();
            let (cq, cm) = (self.units[l.query], self.units[l.matched]);
            self.loop_edges.push(Sim3::new(
                rigid.rotation,
                rigid.translation / cm,
                l.scale * cq / cm,
            ));
        }
        let mut g = PoseGraph::new(self.group);
        for (i, p) in poses_cw.iter().enumerate() {
            let t_wc = p.inverse();
            g.add_node(
                Sim3::new(t_wc.rotation, t_wc.translation, self.units[i]),
                i == 0,
            );
        }
        let (ot, orot) = self.cfg.odometry_sigma;
        let (os, ls) = self.cfg.scale_sigma;
        for (i, z) in self.odometry.iter().enumerate() {
            g.add_edge(Edge::new(i, i + 1, *z, (ot, orot, os), EdgeKind::Odometry));
        }
        let (lt, lrot) = self.loop_sigma();
        let first_loop = g.edges().len();
        let first_new = self.loops.len();
        for (l, z) in self.loops.iter().chain(&new).zip(&self.loop_edges) {
            // Z = T_w,matched⁻¹ T_w,query = T_matched←query (with the query's relative scale).
            g.add_edge(Edge::new(
                l.matched,
                l.query,
                *z,
                (lt, lrot, ls),
                EdgeKind::Loop,
            ));
        }
        let o = g.optimize(&PoseGraphOptions::default());
        self.stats.pose_graph_ms += t0.elapsed().as_secs_f64() * 1e3;
        let o = match o {
            Ok(o) => o,
            Err(e) => {
                // The new loops are dropped, the graph stays as it was.
                self.stats.rejected += new.len();
                self.loop_edges.truncate(first_new);
                return Err(e);
            }
        };
        let rejected: Vec<usize> = o.rejected.iter().map(|e| e - first_loop).collect();
        let mut kept = Vec::new();
        let mut kept_edges = Vec::new();
        let mut new_kept = 0;
        let edges = std::mem::take(&mut self.loop_edges);
        for (i, (l, z)) in std::mem::take(&mut self.loops)
            .into_iter()
            .chain(new)
            .zip(edges)
            .enumerate()
        {
            if rejected.contains(&i) {
                tracing::info!(
                    query = l.query,
                    matched = l.matched,
                    "loop rejected by the pose graph"
                );
                self.stats.rejected += 1;
            } else {
                new_kept += usize::from(i >= first_new);
                kept.push(l);
                kept_edges.push(z);
            }
        }
        self.loops = kept;
        self.loop_edges = kept_edges;
        self.stats.accepted = self.loops.len();
        self.stats.edges = self.loops.iter().map(|l| (l.query, l.matched)).collect();
        if new_kept == 0 {
            return Ok(None);
        }
        // The caller applies the corrections: each keyframe's map is then in units of the
        // graph's optimised scale.
        for (c, p) in self.units.iter_mut().zip(&o.poses) {
            *c = p.scale;
        }
        Ok(Some(o))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SparseInitParams;
    use crate::dataset::Dataset;
    use crate::image::GrayImage;

    fn sample() -> crate::dataset::SequenceDataset {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/icl_livingroom1_60");
        crate::dataset::open_sequence(&root, &Default::default()).unwrap()
    }

    /// Frames 0, 10, …, 50 and back, their reference poses, and those poses drifted by
    /// `per_keyframe` (twist, translation first) times the keyframe's index, as odometry
    /// accumulates drift.
    fn played_back(
        ds: &crate::dataset::SequenceDataset,
        per_keyframe: [f64; 6],
    ) -> (Vec<usize>, Vec<Se3>, Vec<Se3>) {
        let order: Vec<usize> = [0, 10, 20, 30, 40, 50, 50, 40, 30, 20, 10, 0].to_vec();
        let truth: Vec<Se3> = order
            .iter()
            .map(|&i| ds.reference_pose_cw(i).unwrap())
            .collect();
        let drifted = truth
            .iter()
            .enumerate()
            .map(|(i, t)| Se3::exp(per_keyframe.map(|v| v * i as f64)) * *t)
            .collect();
        (order, truth, drifted)
    }

    /// Windows of 8 (paper §III-A): 0 … 7, then 7 … 15 (7 shared), 15 … 23. A keyframe new in
    /// window m is compared with the windows before m (paper Eq. 11), never with its own,
    /// whose shared first keyframe included.
    #[test]
    fn loop_candidates_come_from_the_earlier_windows() {
        let last = |q, skip| first_candidate_excluded(q, 8, skip);
        for q in 0..8 {
            assert_eq!(last(q, 0), 0, "window 0 has no earlier window");
        }
        for q in 8..16 {
            assert_eq!(
                last(q, 0),
                7,
                "keyframe {q}: window 0 but its last (shared)"
            );
            assert_eq!(last(q, 1), 0, "keyframe {q}");
        }
        for q in 16..24 {
            assert_eq!(last(q, 0), 15, "keyframe {q}");
            assert_eq!(last(q, 1), 7, "keyframe {q}");
            assert_eq!(last(q, 2), 0, "keyframe {q}");
        }
        // Windows of one keyframe: each shares the one before, so the query's predecessor is
        // never a candidate.
        assert_eq!(first_candidate_excluded(5, 1, 0), 4);
        assert_eq!(first_candidate_excluded(0, 0, 0), 0);
    }

    /// Loop edges are weighted as what made them: dense registrations with depth, the prior's
    /// predictions on the monocular (Sim(3)) path.
    #[test]
    fn monocular_loop_edges_carry_their_own_sigma() {
        let lc = LoopCloser::new(Default::default(), 8, OdometryParams::default());
        assert_eq!(lc.loop_sigma(), LoopClosureConfig::default().loop_sigma);
        let mono = lc.with_scale_drift();
        assert_eq!(
            mono.loop_sigma(),
            LoopClosureConfig::default().mono_loop_sigma
        );
        assert!(
            LoopClosureConfig::default().mono_loop_sigma.0
                > LoopClosureConfig::default().loop_sigma.0
        );
    }

    /// Under the bound the adjustment is the old rounds over every keyframe; over it, only the
    /// keyframes the correction moved most are visited, the total is capped, and keyframes the
    /// correction left in place are skipped.
    #[test]
    fn global_adjustment_is_bounded_and_goes_where_the_correction_moved_most() {
        let poses: Vec<Se3> = (0..6)
            .map(|i| Se3::exp([0.1 * i as f64, 0.0, 0.0, 0.0, 0.05 * i as f64, 0.0]))
            .collect();
        let shift = |m: f64| Sim3::new(glam::DQuat::IDENTITY, glam::DVec3::new(m, 0.0, 0.0), 1.0);
        let turn = |a: f64| Sim3::new(glam::DQuat::from_rotation_y(a), glam::DVec3::ZERO, 1.0);
        let corrections = [
            shift(0.0),
            shift(0.01),
            turn(0.2),
            shift(0.0),
            shift(0.3),
            shift(0.05),
        ];
        assert_eq!(
            global_adjustment_schedule(&poses, &corrections, 2, 100),
            [0, 1, 2, 3, 4, 5, 0, 1, 2, 3, 4, 5]
        );
        // 5 steps, 2 per keyframe: the three that moved most (4: 0.3, 2: a turn of 0.2 rad
        // that also moves its centre, 5: 0.05), in keyframe order.
        let bounded = global_adjustment_schedule(&poses, &corrections, 2, 5);
        assert_eq!(bounded, [2, 4, 5, 2, 4]);
        assert!(global_adjustment_schedule(&poses, &corrections, 0, 5).is_empty());
        assert!(global_adjustment_schedule(&poses, &corrections, 2, 0).is_empty());
        assert!(global_adjustment_schedule(&[], &[], 2, 5).is_empty());
    }

    fn working(ds: &crate::dataset::SequenceDataset, i: usize) -> (::image::RgbImage, RgbdImage) {
        let f = ds.frame(i).unwrap();
        let p = crate::slam::pipeline::prepare_frame(0.0, f.rgb, f.depth, 160, 120);
        let gray = GrayImage::from_rgb8(&p.rgb).data;
        let depth = p.depth.unwrap().data;
        (p.rgb.clone(), RgbdImage::new(160, 120, gray, depth))
    }

    /// Real frames played forward then back (0, 10, …, 50, 50, 40, …, 0) with drifted poses:
    /// the backward keyframes that revisit forward ones are found and verified, the pose
    /// graph brings the drifted keyframes back towards the reference poses, and a false
    /// candidate (forced by a threshold of −1) fails verification.
    #[test]
    fn closes_loops_on_a_sequence_played_back() {
        let ds = sample();
        let k = ds.intrinsics().unwrap().scaled_to(160, 120);
        // Drift: each keyframe after the first gets a growing offset (1 cm and 0.3° more
        // each), as odometry accumulates it.
        let (order, truth, drifted) = played_back(&ds, [0.01, -0.004, 0.006, 0.0, 0.005, 0.002]);
        let mut lc = LoopCloser::new(Default::default(), 3, OdometryParams::default());
        let mut all = Vec::new();
        for (kf, &i) in order.iter().enumerate() {
            let (rgb, rgbd) = working(&ds, i);
            let found = lc.add_keyframe(&rgb, rgbd, &drifted[..=kf], &k);
            for l in &found {
                assert!(l.query >= 6, "a loop within the forward half: {l:?}");
                let apart = order[l.query].abs_diff(order[l.matched]);
                assert!(apart <= 20, "matched another place: {l:?}");
            }
            all.extend(found);
        }
        assert!(all.len() >= 3, "loops found: {all:?}");
        let o = lc.close(all.clone(), &drifted).unwrap().unwrap();
        assert!(o.rejected.is_empty());
        let err = |poses: &[Se3]| {
            let s: f64 = poses
                .iter()
                .zip(&truth)
                .map(|(p, t)| (p.inverse().translation - t.inverse().translation).length_squared())
                .sum();
            (s / poses.len() as f64).sqrt()
        };
        let corrected: Vec<Se3> = drifted
            .iter()
            .zip(&o.corrections)
            .map(|(p, c)| super::super::pose_graph::corrected_camera(p, c))
            .collect();
        let (before, after) = (err(&drifted), err(&corrected));
        eprintln!(
            "loops {:?}; keyframe error {before:.4} -> {after:.4} m",
            all.iter()
                .map(|l| (order[l.query], order[l.matched]))
                .collect::<Vec<_>>()
        );
        assert!(
            after < 0.5 * before,
            "keyframe error {before:.4} -> {after:.4} m"
        );
        assert_eq!(lc.stats.accepted, lc.stats.edges.len());

        // A candidate from another place fails verification.
        let cfg = LoopClosureConfig {
            similarity_threshold: Some(-1.0),
            ..Default::default()
        };
        let mut lc = LoopCloser::new(cfg, 1, OdometryParams::default());
        for (kf, &i) in [0usize, 30, 59].iter().enumerate() {
            let (rgb, rgbd) = working(&ds, i);
            let poses: Vec<Se3> = [0usize, 30, 59][..=kf]
                .iter()
                .map(|&j| ds.reference_pose_cw(j).unwrap())
                .collect();
            // Pretend keyframe 59 is where keyframe 0 was.
            let mut poses = poses;
            if kf == 2 {
                poses[2] = poses[0];
            }
            let found = lc.add_keyframe(&rgb, rgbd, &poses, &k);
            assert!(found.is_empty(), "a false loop was verified: {found:?}");
        }
        assert_eq!((lc.stats.candidates, lc.stats.rejected), (1, 1));
    }

    /// Drift beyond dense alignment's reach (5 cm and 1.7° more per keyframe, 0.5 m and 19°
    /// by the end): from the drifted estimate alone fewer loops verify than with the sparse
    /// initialisation, whose loops are the true relative poses.
    #[test]
    fn sparse_initialisation_finds_loops_beyond_the_dense_basin() {
        let ds = sample();
        let k = ds.intrinsics().unwrap().scaled_to(160, 120);
        let (order, truth, drifted) = played_back(&ds, [0.05, -0.01, 0.02, 0.0, 0.03, 0.0]);
        let loops = |sparse: Option<SparseInitParams>| {
            let cfg = LoopClosureConfig {
                sparse_init: sparse,
                max_loops: 2,
                ..Default::default()
            };
            let mut lc = LoopCloser::new(cfg, 3, OdometryParams::default());
            let mut all = Vec::new();
            for (kf, &i) in order.iter().enumerate() {
                let (rgb, rgbd) = working(&ds, i);
                all.extend(lc.add_keyframe(&rgb, rgbd, &drifted[..=kf], &k));
            }
            all
        };
        let (without, with) = (loops(None), loops(Some(SparseInitParams::default())));
        eprintln!(
            "loops from the estimate only {}, with sparse initialisation {} ({} from it)",
            without.len(),
            with.len(),
            with.iter().filter(|l| l.from_sparse).count()
        );
        assert!(with.len() > without.len(), "{without:?} vs {with:?}");
        for l in &with {
            let t = truth[l.query] * truth[l.matched].inverse();
            let off = (l.t_query_matched.translation - t.translation).length();
            assert!(off < 0.03, "{off:.3} m off the reference: {l:?}");
        }
    }

    /// A learned descriptor behind the same trait (the tiny MegaLoc-contract model, whose
    /// descriptor is the frame's mean colour: every view of the room scores above τ_sim 0.5):
    /// candidates come from it, verification keeps only overlapping views, at their true
    /// relative pose.
    #[test]
    fn a_learned_descriptor_proposes_and_verification_decides() {
        let dir = tempfile::tempdir().unwrap();
        let Some(path) = crate::prior::test_models::build(
            "make_test_megaloc.py",
            dir.path(),
            "megaloc.onnx",
            &[],
        ) else {
            return;
        };
        let model = crate::prior::megaloc::MegaLocModel::load(&path, Default::default()).unwrap();
        let place = crate::prior::megaloc::MegaLoc::new(std::sync::Arc::new(model));
        let ds = sample();
        let k = ds.intrinsics().unwrap().scaled_to(160, 120);
        let order = [0usize, 10, 20, 30, 40, 50, 50, 40, 30, 20, 10, 0];
        let cfg = LoopClosureConfig {
            max_loops: 3,
            ..Default::default()
        };
        let mut lc =
            LoopCloser::with_descriptor(cfg, 3, OdometryParams::default(), Box::new(place));
        assert_eq!(lc.descriptor_name(), "megaloc");
        let mut poses = Vec::new();
        let mut found = Vec::new();
        for &i in &order {
            let (rgb, rgbd) = working(&ds, i);
            poses.push(ds.reference_pose_cw(i).unwrap());
            found.extend(lc.add_keyframe(&rgb, rgbd, &poses, &k));
        }
        assert!(!found.is_empty(), "{:?}", lc.stats);
        // What verification keeps is the true relative pose (the poses here are the
        // reference's), however far apart in the sequence the two frames are.
        for l in &found {
            let truth = poses[l.query] * poses[l.matched].inverse();
            let off = (l.t_query_matched.translation - truth.translation).length();
            assert!(off < 0.03, "{off:.3} m off the reference: {l:?}");
        }
        assert_eq!(lc.stats.candidates, found.len() + lc.stats.rejected);
    }
}
