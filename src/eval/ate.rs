//! Trajectory error metrics with evo's definitions (`evo_ape`, `evo_rpe`), so that numbers
//! agree with published tables: association by nearest timestamp from the shorter trajectory
//! into the longer one (max 0.01 s), Umeyama alignment of the estimate onto the reference,
//! translation error statistics.

use glam::{DAffine3, DMat3, DVec3};

use crate::geometry::{umeyama, Sim3, UmeyamaError};
use crate::trajectory::Trajectory;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("no matching timestamps between reference and estimate (max dt {max_dt} s, offset {offset} s)")]
    NoMatches { max_dt: f64, offset: f64 },
    #[error("trajectories without timestamps are matched by index and must have equal length (reference {reference}, estimate {estimate})")]
    LengthMismatch { reference: usize, estimate: usize },
    #[error("alignment failed: {0}")]
    Alignment(#[from] UmeyamaError),
    #[error("no pose pairs for RPE with delta {delta} {unit}")]
    NoPairs { delta: f64, unit: &'static str },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignMode {
    /// Rotation, translation and scale (monocular estimates; `evo_ape -as`).
    #[default]
    Sim3,
    /// Rotation and translation (`evo_ape -a`).
    Se3,
    /// Compare as given.
    None,
}

/// Summary statistics of an error vector, with numpy's definitions (population std, median of
/// the two middle values for even counts).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub sse: f64,
}

impl ErrorStats {
    /// Panics on an empty slice; callers guarantee at least one pair.
    pub fn from_errors(errors: &[f64]) -> Self {
        assert!(!errors.is_empty(), "statistics of an empty error vector");
        let n = errors.len() as f64;
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let mean = errors.iter().sum::<f64>() / n;
        let var = errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let m = sorted.len() / 2;
        let median = if sorted.len() % 2 == 1 {
            sorted[m]
        } else {
            0.5 * (sorted[m - 1] + sorted[m])
        };
        Self {
            rmse: (sse / n).sqrt(),
            mean,
            median,
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            sse,
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct AteOptions {
    pub align: AlignMode,
    /// Largest timestamp difference for a match, seconds (evo: 0.01).
    pub max_dt: f64,
    /// Added to the estimate's timestamps before matching (evo's `--t_offset`).
    pub offset: f64,
}

impl Default for AteOptions {
    fn default() -> Self {
        Self {
            align: AlignMode::Sim3,
            max_dt: 0.01,
            offset: 0.0,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct AteResult {
    #[serde(flatten)]
    pub stats: ErrorStats,
    /// Number of associated pose pairs the statistics are over.
    pub matched: usize,
    pub reference_poses: usize,
    pub estimate_poses: usize,
    pub align: AlignMode,
    /// Scale applied to the estimate (1 unless Sim(3)).
    pub scale: f64,
    /// `reference ≈ alignment · estimate`.
    #[serde(skip)]
    pub alignment: Sim3,
    #[serde(skip)]
    pub errors: Vec<f64>,
}

/// Matches `reference` and `estimate` pose indices as evo does: by index when either lacks
/// timestamps, else each pose of the shorter trajectory to its nearest-in-time pose of the
/// longer one, kept when within `max_dt`.
pub fn associate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_dt: f64,
    offset: f64,
) -> Result<(Vec<usize>, Vec<usize>), EvalError> {
    if !reference.has_timestamps || !estimate.has_timestamps {
        if reference.len() != estimate.len() {
            return Err(EvalError::LengthMismatch {
                reference: reference.len(),
                estimate: estimate.len(),
            });
        }
        let ids: Vec<usize> = (0..reference.len()).collect();
        return Ok((ids.clone(), ids));
    }
    let est_longer = estimate.len() > reference.len();
    let (short, long, long_offset) = if est_longer {
        (&reference.timestamps, &estimate.timestamps, offset)
    } else {
        (&estimate.timestamps, &reference.timestamps, -offset)
    };
    let (mut ids_short, mut ids_long) = (Vec::new(), Vec::new());
    for (i, &t) in short.iter().enumerate() {
        // argmin takes the first of equal minima, as numpy does.
        let mut best = (usize::MAX, f64::INFINITY);
        for (j, &s) in long.iter().enumerate() {
            let d = (s + long_offset - t).abs();
            if d < best.1 {
                best = (j, d);
            }
        }
        if best.1 <= max_dt {
            ids_short.push(i);
            ids_long.push(best.0);
        }
    }
    if ids_short.is_empty() {
        return Err(EvalError::NoMatches { max_dt, offset });
    }
    Ok(if est_longer {
        (ids_short, ids_long)
    } else {
        (ids_long, ids_short)
    })
}

/// Applies `s` then `T` to every estimated pose as evo does: positions scaled, then left-multiplied.
fn apply(alignment: &Sim3, poses: &[DAffine3]) -> Vec<DAffine3> {
    let r = DMat3::from_quat(alignment.rotation);
    poses
        .iter()
        .map(|p| {
            let m: DMat3 = p.matrix3;
            let t: DVec3 = p.translation;
            DAffine3::from_mat3_translation(
                r * m,
                r * (alignment.scale * t) + alignment.translation,
            )
        })
        .collect()
}

fn fit(reference: &[DAffine3], estimate: &[DAffine3], align: AlignMode) -> Result<Sim3, EvalError> {
    let src: Vec<DVec3> = estimate.iter().map(|p| p.translation).collect();
    let dst: Vec<DVec3> = reference.iter().map(|p| p.translation).collect();
    Ok(match align {
        AlignMode::None => Sim3::IDENTITY,
        AlignMode::Se3 => umeyama(&src, &dst, false)?.transform,
        AlignMode::Sim3 => umeyama(&src, &dst, true)?.transform,
    })
}

/// Absolute trajectory error of the translation part (evo's APE, `-a`/`-as`).
pub fn ate(
    reference: &Trajectory,
    estimate: &Trajectory,
    opts: &AteOptions,
) -> Result<AteResult, EvalError> {
    let (ir, ie) = associate(reference, estimate, opts.max_dt, opts.offset)?;
    let r = reference.select(&ir);
    let e = estimate.select(&ie);
    let alignment = fit(&r.poses_wc, &e.poses_wc, opts.align)?;
    let aligned = apply(&alignment, &e.poses_wc);
    let errors: Vec<f64> = r
        .poses_wc
        .iter()
        .zip(&aligned)
        .map(|(a, b)| (a.translation - b.translation).length())
        .collect();
    Ok(AteResult {
        stats: ErrorStats::from_errors(&errors),
        matched: errors.len(),
        reference_poses: reference.len(),
        estimate_poses: estimate.len(),
        align: opts.align,
        scale: alignment.scale,
        alignment,
        errors,
    })
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DeltaUnit {
    /// Pairs `delta` poses apart.
    #[default]
    Frames,
    /// Pairs `delta` metres of reference path apart.
    Meters,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseRelation {
    /// ‖t‖ of the relative error pose (evo's `trans_part`).
    #[default]
    TransPart,
    /// Rotation angle of the relative error pose in degrees (evo's `angle_deg`).
    AngleDeg,
}

#[derive(Clone, Copy, Debug)]
pub struct RpeOptions {
    pub delta: f64,
    pub unit: DeltaUnit,
    pub relation: PoseRelation,
    /// evo_rpe does not align by default.
    pub align: AlignMode,
    pub max_dt: f64,
    pub offset: f64,
    /// Choose pairs by the reference's path instead of the (aligned) estimate's, evo's
    /// `--pairs_from_reference`; evo's default is the estimate.
    pub pairs_from_reference: bool,
}

impl Default for RpeOptions {
    fn default() -> Self {
        Self {
            delta: 1.0,
            unit: DeltaUnit::Frames,
            relation: PoseRelation::TransPart,
            align: AlignMode::None,
            max_dt: 0.01,
            offset: 0.0,
            pairs_from_reference: false,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RpeResult {
    #[serde(flatten)]
    pub stats: ErrorStats,
    pub pairs: usize,
    pub matched: usize,
    pub scale: f64,
    #[serde(skip)]
    pub errors: Vec<f64>,
}

/// Consecutive pose pairs as evo's `filter_pairs_by_index` / `filter_pairs_by_path`.
fn id_pairs(poses: &[DAffine3], delta: f64, unit: DeltaUnit) -> Vec<(usize, usize)> {
    let ids: Vec<usize> = match unit {
        DeltaUnit::Frames => {
            let step = (delta.round() as usize).max(1);
            (0..poses.len()).step_by(step).collect()
        }
        DeltaUnit::Meters => {
            let mut ids = Vec::new();
            let mut path = 0.0;
            let mut prev = poses[0].translation;
            for (i, p) in poses.iter().enumerate() {
                path += (p.translation - prev).length();
                prev = p.translation;
                if path >= delta {
                    ids.push(i);
                    path = 0.0;
                }
            }
            ids
        }
    };
    ids.windows(2).map(|w| (w[0], w[1])).collect()
}

/// evo's SE(3) inverse: transpose of the stored rotation block (no re-orthonormalisation).
fn inv(p: &DAffine3) -> DAffine3 {
    let rt = p.matrix3.transpose();
    DAffine3::from_mat3_translation(rt, -(rt * p.translation))
}

/// Relative pose error (evo's RPE): `E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)` over consecutive pairs.
pub fn rpe(
    reference: &Trajectory,
    estimate: &Trajectory,
    opts: &RpeOptions,
) -> Result<RpeResult, EvalError> {
    let (ir, ie) = associate(reference, estimate, opts.max_dt, opts.offset)?;
    let r = reference.select(&ir);
    let e = estimate.select(&ie);
    let alignment = fit(&r.poses_wc, &e.poses_wc, opts.align)?;
    let est = apply(&alignment, &e.poses_wc);
    let pair_source = if opts.pairs_from_reference {
        &r.poses_wc
    } else {
        &est
    };
    let pairs = id_pairs(pair_source, opts.delta, opts.unit);
    if pairs.is_empty() {
        return Err(EvalError::NoPairs {
            delta: opts.delta,
            unit: match opts.unit {
                DeltaUnit::Frames => "frames",
                DeltaUnit::Meters => "m",
            },
        });
    }
    let errors: Vec<f64> = pairs
        .iter()
        .map(|&(i, j)| {
            let q = inv(&r.poses_wc[i]) * r.poses_wc[j];
            let p = inv(&est[i]) * est[j];
            let err = inv(&q) * p;
            match opts.relation {
                PoseRelation::TransPart => err.translation.length(),
                PoseRelation::AngleDeg => {
                    // evo's so3_log_angle: arccos((trace − 1)/2), clamped.
                    let m = err.matrix3;
                    let c = ((m.x_axis.x + m.y_axis.y + m.z_axis.z - 1.0) / 2.0).clamp(-1.0, 1.0);
                    c.acos().to_degrees()
                }
            }
        })
        .collect();
    Ok(RpeResult {
        stats: ErrorStats::from_errors(&errors),
        pairs: errors.len(),
        matched: ir.len(),
        scale: alignment.scale,
        errors,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se3;

    fn circle(n: usize, dt: f64) -> Trajectory {
        let poses: Vec<Se3> = (0..n)
            .map(|i| {
                let a = i as f64 * 0.2;
                Se3::exp([a.cos(), a.sin(), 0.1 * a, 0.0, 0.3 * a, 0.05 * a]).inverse()
            })
            .collect();
        Trajectory::from_poses_cw((0..n).map(|i| i as f64 * dt).collect(), &poses)
    }

    /// The estimate is the reference seen through a similarity: every alignment but `none` is exact.
    #[test]
    fn similarity_is_removed_by_sim3_only() {
        let reference = circle(30, 0.1);
        let g = Sim3::exp([0.5, -2.0, 1.0, 0.2, -0.1, 0.4, (0.5f64).ln()]);
        let mut estimate = reference.clone();
        estimate.poses_wc = apply(&g, &reference.poses_wc);
        let sim = ate(&reference, &estimate, &AteOptions::default()).unwrap();
        assert!(sim.stats.rmse < 1e-10, "{}", sim.stats.rmse);
        assert!((sim.scale - 2.0).abs() < 1e-10);
        assert_eq!(sim.matched, 30);
        let se3 = ate(
            &reference,
            &estimate,
            &AteOptions {
                align: AlignMode::Se3,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(se3.stats.rmse > 0.1);
        // RPE is invariant to the rigid part but not to scale.
        let rpe_sim = rpe(
            &reference,
            &estimate,
            &RpeOptions {
                align: AlignMode::Sim3,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(rpe_sim.stats.rmse < 1e-10);
        assert_eq!(rpe_sim.pairs, 29);
    }

    #[test]
    fn known_offset_gives_known_error() {
        let reference = circle(10, 0.1);
        let mut estimate = reference.clone();
        for p in &mut estimate.poses_wc {
            p.translation.x += 0.3;
        }
        let r = ate(
            &reference,
            &estimate,
            &AteOptions {
                align: AlignMode::None,
                ..Default::default()
            },
        )
        .unwrap();
        assert!((r.stats.rmse - 0.3).abs() < 1e-12 && (r.stats.max - 0.3).abs() < 1e-12);
        assert!(r.stats.std < 1e-12);
        // A constant world offset leaves relative motion unchanged.
        let rp = rpe(&reference, &estimate, &RpeOptions::default()).unwrap();
        assert!(rp.stats.max < 1e-12);
    }

    #[test]
    fn association_follows_evo() {
        let reference = circle(20, 0.1);
        // Estimate at every other reference time, slightly jittered, plus one far-off stamp.
        let mut estimate = reference.select(&[0, 2, 4, 6, 8]);
        estimate.timestamps = vec![0.003, 0.198, 0.402, 0.62, 0.805];
        let (ir, ie) = associate(&reference, &estimate, 0.01, 0.0).unwrap();
        assert_eq!(ir, vec![0, 2, 4, 8]);
        assert_eq!(ie, vec![0, 1, 2, 4]);
        // The offset shifts the estimate's clock.
        let (ir, _) = associate(&reference, &estimate, 0.01, -0.02).unwrap();
        assert_eq!(ir, vec![6]);
        assert!(matches!(
            associate(&reference, &estimate, 1e-6, 0.0),
            Err(EvalError::NoMatches { .. })
        ));
        let mut no_time = estimate.clone();
        no_time.has_timestamps = false;
        assert!(matches!(
            associate(&reference, &no_time, 0.01, 0.0),
            Err(EvalError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn stats_use_numpy_definitions() {
        let s = ErrorStats::from_errors(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.mean, 2.5);
        assert!((s.std - 1.118033988749895).abs() < 1e-15);
        assert!((s.rmse - (7.5f64).sqrt()).abs() < 1e-15);
        assert_eq!((s.min, s.max, s.sse), (1.0, 4.0, 30.0));
    }

    #[test]
    fn path_pairs_match_evo_rule() {
        let poses: Vec<DAffine3> = (0..10)
            .map(|i| DAffine3::from_translation(DVec3::new(i as f64, 0.0, 0.0)))
            .collect();
        // Path accumulates 1 m per step; an id is taken whenever ≥ 3 m has accrued.
        assert_eq!(
            id_pairs(&poses, 3.0, DeltaUnit::Meters),
            vec![(3, 6), (6, 9)]
        );
        assert_eq!(
            id_pairs(&poses, 4.0, DeltaUnit::Frames),
            vec![(0, 4), (4, 8)]
        );
    }
}
