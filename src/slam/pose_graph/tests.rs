use glam::{DQuat, DVec3};

use super::*;
use crate::rng::SeededRng;

fn random_sim3(rng: &mut SeededRng, t: f64, rot: f64, log_s: f64) -> Sim3 {
    let mut v = || rng.range(-1.0, 1.0);
    Sim3::exp([
        t * v(),
        t * v(),
        t * v(),
        rot * v(),
        rot * v(),
        rot * v(),
        log_s * v(),
    ])
}

fn close(a: &Sim3, b: &Sim3) -> f64 {
    let d = (a.inverse() * *b).log();
    d.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Keyframes on a circle of radius 2 m, looking outwards, with a little height change: a
/// trajectory that returns to its start (the loop).
fn circle(n: usize) -> Vec<Sim3> {
    (0..n)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / n as f64;
            Sim3::new(
                DQuat::from_rotation_y(a),
                DVec3::new(2.0 * a.sin(), 0.1 * (2.0 * a).sin(), 2.0 * a.cos()),
                1.0,
            )
        })
        .collect()
}

fn relative(poses: &[Sim3], i: usize, j: usize) -> Sim3 {
    poses[i].inverse() * poses[j]
}

/// Position RMS over the nodes (the graph's gauge is fixed by node 0, so no alignment).
fn rms(a: &[Sim3], b: &[Sim3]) -> f64 {
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p.translation - q.translation).length_squared())
        .sum();
    (s / a.len() as f64).sqrt()
}

/// Odometry and loop uncertainties (m, rad, log-scale) of the synthetic graphs: the drift the
/// tests inject per edge is within the odometry's, as a calibrated front end's would be.
const ODOMETRY: (f64, f64, f64) = (0.02, 0.02, 0.03);
const LOOP: (f64, f64, f64) = (0.01, 0.01, 0.01);

/// A graph over `truth` whose odometry edges measure `drift(true relative pose)`, poses chained
/// from them, node 0 fixed, and one true loop edge from the last node back to the first.
fn drifting_loop(truth: &[Sim3], group: Group, drift: impl Fn(Sim3) -> Sim3) -> PoseGraph {
    let mut g = PoseGraph::new(group);
    let mut pose = truth[0];
    g.add_node(pose, true);
    for i in 1..truth.len() {
        let z = drift(relative(truth, i - 1, i));
        pose = pose * z;
        g.add_node(pose, false);
        g.add_edge(Edge::new(i - 1, i, z, ODOMETRY, EdgeKind::Odometry));
    }
    let last = truth.len() - 1;
    let z = relative(truth, last, 0);
    g.add_edge(Edge::new(last, 0, z, LOOP, EdgeKind::Loop));
    g
}

#[test]
fn adjoint_and_bracket_match_their_definitions() {
    let mut rng = SeededRng::new(3);
    for _ in 0..20 {
        let t = random_sim3(&mut rng, 1.0, 1.0, 0.5);
        let xi: [f64; 7] = std::array::from_fn(|_| rng.range(-0.3, 0.3));
        let lhs = t * Sim3::exp(xi) * t.inverse();
        let adj = adjoint(&t);
        let mapped: [f64; 7] = std::array::from_fn(|a| (0..7).map(|b| adj[a][b] * xi[b]).sum());
        assert!(close(&lhs, &Sim3::exp(mapped)) < 1e-9, "Ad");

        // ad(ξ) η = d/dε Ad(Exp(εξ)) η at ε = 0.
        let eta: [f64; 7] = std::array::from_fn(|_| rng.range(-1.0, 1.0));
        let h = 1e-6;
        let plus = adjoint(&Sim3::exp(xi.map(|v| v * h)));
        let minus = adjoint(&Sim3::exp(xi.map(|v| -v * h)));
        let br = ad(&xi);
        for a in 0..7 {
            let fd: f64 = (0..7)
                .map(|b| (plus[a][b] - minus[a][b]) / (2.0 * h) * eta[b])
                .sum();
            let an: f64 = (0..7).map(|b| br[a][b] * eta[b]).sum();
            assert!((fd - an).abs() < 1e-6, "ad row {a}: fd {fd} analytic {an}");
        }
    }
}

/// The analytic Jacobians against central differences of the residual: exact at a zero
/// residual, first-order accurate (error ~ |r|²) near one.
#[test]
fn edge_jacobians_match_finite_differences() {
    let mut rng = SeededRng::new(5);
    for (r_size, tol) in [(0.0, 1e-6), (0.05, 2e-3)] {
        for _ in 0..10 {
            let ti = random_sim3(&mut rng, 2.0, 1.0, 0.3);
            let tj = ti * random_sim3(&mut rng, 0.5, 0.3, 0.1);
            let z = ti.inverse() * tj * random_sim3(&mut rng, r_size, r_size, r_size);
            let e = Edge::new(0, 1, z, ODOMETRY, EdgeKind::Odometry);
            let mut g = PoseGraph::new(Group::Sim3);
            g.add_node(ti, true);
            g.add_node(tj, false);
            let r = g.residual(&e, &[ti, tj]);
            let (ji, jj) = edge_jacobians(&ti, &tj, &r);
            let h = 1e-6;
            for c in 0..7 {
                let mut d = [0.0; 7];
                d[c] = h;
                let dm = d.map(|v| -v);
                for (side, j) in [(0, &ji), (1, &jj)] {
                    let at = |delta: [f64; 7]| {
                        let mut p = [ti, tj];
                        p[side] = p[side] * Sim3::exp(delta);
                        g.residual(&e, &p)
                    };
                    let (rp, rm) = (at(d), at(dm));
                    for a in 0..7 {
                        let fd = (rp[a] - rm[a]) / (2.0 * h);
                        assert!(
                            (fd - j[a][c]).abs() < tol,
                            "|r| {r_size}, side {side}, d r{a}/d δ{c}: fd {fd} analytic {}",
                            j[a][c]
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn profile_cholesky_solves_like_a_dense_solve() {
    // A banded SPD matrix with one long row (a loop), against Gaussian elimination.
    let n = 30;
    let mut rng = SeededRng::new(9);
    let mut dense = vec![vec![0.0; n]; n];
    let mut m = ProfileMatrix::new(n);
    let mut entries = Vec::new();
    for i in 0..n {
        for j in i.saturating_sub(3)..i {
            entries.push((i, j, rng.range(-1.0, 1.0)));
        }
    }
    for j in 0..5 {
        entries.push((n - 1, j, rng.range(-1.0, 1.0)));
    }
    for &(i, j, _) in &entries {
        m.reach(i, j);
    }
    m.allocate();
    for &(i, j, v) in &entries {
        m.add(i, j, v);
        dense[i][j] += v;
        dense[j][i] += v;
    }
    for (i, row) in dense.iter_mut().enumerate() {
        row[i] += 10.0;
        m.add(i, i, 10.0);
    }
    let b: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
    let x = m.solve(&b).unwrap();
    for (i, row) in dense.iter().enumerate() {
        let ax: f64 = row.iter().zip(&x).map(|(a, x)| a * x).sum();
        assert!((ax - b[i]).abs() < 1e-10, "row {i}: {ax} vs {}", b[i]);
    }
}

/// Consistent measurements (odometry and loop from the true poses): LM brings randomly
/// displaced poses back to the truth, for both groups.
#[test]
fn recovers_a_consistent_graph_from_displaced_poses() {
    for group in [Group::Se3, Group::Sim3] {
        let truth = circle(12);
        let mut rng = SeededRng::new(11);
        let mut g = PoseGraph::new(group);
        for (i, t) in truth.iter().enumerate() {
            let log_s = if group == Group::Sim3 { 0.05 } else { 0.0 };
            let start = if i == 0 {
                *t
            } else {
                *t * random_sim3(&mut rng, 0.1, 0.1, log_s)
            };
            g.add_node(start, i == 0);
        }
        for i in 1..truth.len() {
            let z = relative(&truth, i - 1, i);
            g.add_edge(Edge::new(i - 1, i, z, ODOMETRY, EdgeKind::Odometry));
        }
        g.add_edge(Edge::new(
            11,
            0,
            relative(&truth, 11, 0),
            LOOP,
            EdgeKind::Loop,
        ));
        let before = rms(g.poses(), &truth);
        let o = g.optimize(&PoseGraphOptions::default()).unwrap();
        let after = rms(&o.poses, &truth);
        assert!(before > 0.05, "{group:?}: displaced by {before}");
        assert!(after < 1e-6, "{group:?}: {before} m -> {after} m");
        assert!(o.final_cost < 1e-9 && o.rejected.is_empty());
        for (p, t) in o.poses.iter().zip(&truth) {
            assert!(close(p, t) < 1e-6);
        }
    }
}

/// Odometry that drifts (a small rotation and forward bias on every edge) and one exact loop
/// edge: the optimised trajectory is far closer to the truth than the chained odometry.
#[test]
fn se3_loop_edge_removes_most_of_the_drift() {
    let truth = circle(16);
    let bias = Sim3::exp([0.01, 0.0, 0.02, 0.0, 0.02, 0.005, 0.0]);
    let g = drifting_loop(&truth, Group::Se3, |t| t * bias);
    let before = rms(g.poses(), &truth);
    let o = g.optimize(&PoseGraphOptions::default()).unwrap();
    let after = rms(&o.poses, &truth);
    assert!(o.rejected.is_empty(), "the true loop edge was rejected");
    assert!(after < 0.25 * before, "drift {before:.3} m -> {after:.3} m");
    assert!(o.final_cost < o.initial_cost);
    assert!(o.poses.iter().all(|p| p.scale == 1.0));
}

/// Monocular scale drift: every odometry edge 3 % longer than the truth (and scaled by 3 %),
/// one loop edge at the true relative similarity: Sim(3) brings the scale back along the
/// whole trajectory.
#[test]
fn sim3_corrects_scale_drift_around_a_loop() {
    let truth = circle(16);
    let drift = Sim3::new(DQuat::IDENTITY, DVec3::ZERO, 1.03);
    // Measured in the drifting frame: the relative motion scaled up (translation ×1.03 in the
    // frame of i−1) and the scale ratio 1.03.
    let build = || {
        drifting_loop(&truth, Group::Sim3, |t| {
            Sim3::new(t.rotation, t.translation * 1.03, 1.0) * drift
        })
    };
    let sim = build();
    let before = rms(sim.poses(), &truth);
    let o = sim.optimize(&PoseGraphOptions::default()).unwrap();
    let after = rms(&o.poses, &truth);
    assert!(o.rejected.is_empty());
    assert!(
        after < 0.2 * before,
        "Sim(3): {before:.3} m -> {after:.3} m"
    );
    // Every keyframe's scale returns towards the first's (the last was 1.03¹⁵ ≈ 1.56).
    let worst = o
        .poses
        .iter()
        .map(|p| p.scale.ln().abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 0.1,
        "scales {:?}",
        o.poses.iter().map(|p| p.scale).collect::<Vec<_>>()
    );
}

/// A false loop edge (between keyframes far apart, claiming they coincide) is rejected, and
/// the result is that of the graph without it.
#[test]
fn a_false_loop_edge_is_rejected() {
    for group in [Group::Se3, Group::Sim3] {
        let truth = circle(12);
        let bias = Sim3::exp([0.0, 0.0, 0.01, 0.0, 0.01, 0.0, 0.0]);
        let mut g = drifting_loop(&truth, group, |t| t * bias);
        let clean = g.optimize(&PoseGraphOptions::default()).unwrap();
        let bad = g.add_edge(Edge::new(3, 9, Sim3::IDENTITY, LOOP, EdgeKind::Loop));
        let o = g.optimize(&PoseGraphOptions::default()).unwrap();
        assert_eq!(o.rejected, vec![bad], "{group:?}");
        for (a, b) in o.poses.iter().zip(&clean.poses) {
            assert!(
                close(a, b) < 1e-6,
                "{group:?}: differs from the clean graph's"
            );
        }
    }
}

#[test]
fn bad_graphs_are_errors() {
    let mut g = PoseGraph::new(Group::Se3);
    g.add_node(Sim3::IDENTITY, false);
    g.add_node(Sim3::IDENTITY, false);
    g.add_edge(Edge::new(
        0,
        1,
        Sim3::IDENTITY,
        ODOMETRY,
        EdgeKind::Odometry,
    ));
    let opts = PoseGraphOptions::default();
    assert_eq!(g.optimize(&opts).unwrap_err(), PoseGraphError::NoFixedNode);

    let mut g = PoseGraph::new(Group::Se3);
    g.add_node(Sim3::IDENTITY, true);
    g.add_edge(Edge::new(
        0,
        4,
        Sim3::IDENTITY,
        ODOMETRY,
        EdgeKind::Odometry,
    ));
    assert!(matches!(
        g.optimize(&opts),
        Err(PoseGraphError::NoSuchNode { node: 4, .. })
    ));

    let mut g = PoseGraph::new(Group::Sim3);
    g.add_node(Sim3::IDENTITY, true);
    g.add_node(Sim3::IDENTITY, false);
    let nan = Sim3::new(DQuat::IDENTITY, DVec3::new(f64::NAN, 0.0, 0.0), 1.0);
    g.add_edge(Edge::new(0, 1, nan, ODOMETRY, EdgeKind::Odometry));
    assert_eq!(g.optimize(&opts).unwrap_err(), PoseGraphError::NotFinite);

    // A free node that no edge constrains.
    let mut g = PoseGraph::new(Group::Se3);
    g.add_node(Sim3::IDENTITY, true);
    g.add_node(Sim3::IDENTITY, false);
    assert_eq!(
        g.optimize(&opts).unwrap_err(),
        PoseGraphError::Unconstrained(1)
    );
}

/// Eqs. 14–15: after a correction a Gaussian sits where its keyframe saw it: in the corrected
/// camera's frame at the same place up to the correction's scale, with the same orientation
/// and its size scaled alike (so every pixel sees the same).
#[test]
fn gaussians_move_exactly_with_their_keyframe() {
    let mut rng = SeededRng::new(17);
    let cameras: Vec<Se3> = (0..3)
        .map(|_| random_sim3(&mut rng, 1.0, 0.5, 0.0).rigid())
        .collect();
    let corrections: Vec<Sim3> = (0..3)
        .map(|_| random_sim3(&mut rng, 0.3, 0.2, 0.2))
        .collect();
    let mut gaussians = Vec::new();
    let mut keyframe_of = Vec::new();
    for k in 0..3u32 {
        for _ in 0..5 {
            let q = DQuat::from_euler(
                glam::EulerRot::XYZ,
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
            ) * 1.7; // unnormalised, as the map stores them
            gaussians.push(Gaussian {
                mean: [
                    rng.range(-2.0, 2.0) as f32,
                    rng.range(-2.0, 2.0) as f32,
                    rng.range(1.0, 4.0) as f32,
                ],
                log_scale: [-3.0, -3.5, -4.0],
                rotation: [q.x as f32, q.y as f32, q.z as f32, q.w as f32],
                color: [0.5; 3],
                opacity_logit: 0.0,
            });
            keyframe_of.push(k);
        }
    }
    let before = gaussians.clone();
    correct_gaussians(&mut gaussians, &keyframe_of, &corrections);
    for ((g0, g1), &k) in before.iter().zip(&gaussians).zip(&keyframe_of) {
        let (cam0, c) = (cameras[k as usize], corrections[k as usize]);
        let cam1 = corrected_camera(&cam0, &c);
        let p0 = cam0.transform_point(DVec3::from(g0.mean.map(f64::from)));
        let p1 = cam1.transform_point(DVec3::from(g1.mean.map(f64::from)));
        assert!((p1 - p0 * c.scale).length() < 1e-5, "{p0} -> {p1}");
        let q = |g: &Gaussian| {
            let [x, y, z, w] = g.rotation.map(f64::from);
            DQuat::from_xyzw(x, y, z, w)
        };
        let (r0, r1) = (cam0.rotation * q(g0), cam1.rotation * q(g1));
        assert!(r0.dot(r1).abs() > r0.length() * r1.length() * (1.0 - 1e-9));
        assert!((r0.length() - r1.length()).abs() < 1e-5, "the norm is kept");
        for a in 0..3 {
            let d = g1.log_scale[a] - g0.log_scale[a];
            assert!((f64::from(d) - c.scale.ln()).abs() < 1e-6);
        }
    }
}
