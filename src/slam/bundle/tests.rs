use super::*;
use crate::rng::SeededRng;

fn camera() -> PinholeIntrinsics {
    PinholeIntrinsics::new(120.0, 120.0, 80.0, 60.0, 160, 120)
}

/// A pose error of `t` metres and `deg` degrees in random directions, applied on the left.
fn perturbed(t_cw: Se3, rng: &mut SeededRng, t: f64, deg: f64) -> Se3 {
    let mut dir = || {
        let v = DVec3::new(rng.normal(), rng.normal(), rng.normal());
        v / v.length().max(1e-12)
    };
    let (a, b) = (dir() * t, dir() * deg.to_radians());
    Se3::exp([a.x, a.y, a.z, b.x, b.y, b.z]) * t_cw
}

/// Camera centre distance between two world → camera poses.
fn centre_error(a: &Se3, b: &Se3) -> f64 {
    (a.inverse().translation - b.inverse().translation).length()
}

/// A camera sliding 6 cm a frame sideways and a little forward, turning 1.5° a frame, in
/// front of a scene 1.5–4 m away.
fn trajectory(n: usize) -> Vec<Se3> {
    (0..n)
        .map(|i| {
            let s = i as f64;
            let t_wc = Se3::exp([0.06 * s, 0.01 * s, 0.02 * s, 0.0, -0.026 * s, 0.0]);
            t_wc.inverse()
        })
        .collect()
}

fn problem_with(points: Vec<Point>, obs: Vec<Observation>, truth: &[Se3]) -> Problem {
    let n = truth.len();
    Problem {
        k: camera(),
        poses: truth.to_vec(),
        priors: truth.to_vec(),
        var: (0..n).map(|c| (c > 0).then(|| c - 1)).collect(),
        pose_weight: vec![(1.0 / 0.125, 1.0 / 3f64.to_radians()); n],
        points,
        obs,
        huber: 1.0,
        depth_sigma: 0.1,
    }
}

/// Finite differences of the residual against the analytic Jacobians: inverse depth, the
/// host's and the observer's left increments.
#[test]
fn jacobians_match_finite_differences() {
    let truth = trajectory(3);
    let k = camera();
    let ray = k.unproject(DVec2::new(70.3, 40.8), 1.0);
    let points = vec![Point {
        host: 1,
        ray,
        inv_depth: 1.0 / 2.3,
        prior: 1.0 / 2.3,
    }];
    let obs = vec![Observation {
        point: 0,
        cam: 2,
        uv: DVec2::new(60.0, 45.0),
    }];
    let mut p = problem_with(points, obs, &truth);
    // Off the solution, so that every term is non-zero.
    p.poses[2] = Se3::exp([0.01, -0.02, 0.03, 0.02, 0.01, -0.03]) * p.poses[2];
    let l = p.linearize(&p.obs[0]).unwrap();
    let h = 1e-6;
    let r = |p: &Problem| p.residual(&p.obs[0]).unwrap();
    let mut q = p.clone();
    q.points[0].inv_depth += h;
    let plus = r(&q);
    q.points[0].inv_depth -= 2.0 * h;
    let minus = r(&q);
    let fd = (plus - minus) / (2.0 * h);
    assert!(
        (fd - l.j_inv_depth).length() < 1e-5 * fd.length().max(1.0),
        "inverse depth: {fd} vs {}",
        l.j_inv_depth
    );
    for (cam, analytic) in [(1usize, &l.j_host), (2usize, &l.j_cam)] {
        for a in 0..6 {
            let mut e = [0.0; 6];
            e[a] = h;
            let mut q = p.clone();
            q.poses[cam] = Se3::exp(e) * p.poses[cam];
            let plus = r(&q);
            e[a] = -h;
            q.poses[cam] = Se3::exp(e) * p.poses[cam];
            let minus = r(&q);
            let fd = (plus - minus) / (2.0 * h);
            let an = DVec2::new(analytic[0][a], analytic[1][a]);
            assert!(
                (fd - an).length() < 1e-4 * fd.length().max(1.0),
                "camera {cam}, component {a}: {fd} vs {an}"
            );
        }
    }
}

/// Exact tracks (0.1 px noise) of a synthetic scene, the prior's poses 2 cm / 1° off and its
/// depths 5 % off smoothly plus 2.5 % per point (the reference prior's defaults): the
/// adjustment brings every camera back to within a few millimetres.
#[test]
fn recovers_poses_from_a_noisy_prior_on_synthetic_tracks() {
    let truth = trajectory(6);
    let k = camera();
    let mut rng = SeededRng::new(7);
    let mut points = Vec::new();
    let mut obs = Vec::new();
    for host in 0..truth.len() {
        // A smooth depth distortion per host keyframe.
        let (gx, gy, g0) = (
            0.05 * rng.normal(),
            0.05 * rng.normal(),
            0.03 * rng.normal(),
        );
        for _ in 0..120 {
            let uv = DVec2::new(rng.range(5.0, 155.0), rng.range(5.0, 115.0));
            let z = rng.range(1.5, 4.0);
            let ray = k.unproject(uv, 1.0);
            let x_w = truth[host].inverse().transform_point(ray * z);
            let distortion = 1.0 + g0 + gx * (uv.x / 160.0 - 0.5) + gy * (uv.y / 120.0 - 0.5);
            let z_prior = z * distortion * (1.0 + 0.025 * rng.normal());
            let id = points.len();
            points.push(Point {
                host,
                ray,
                inv_depth: 1.0 / z_prior,
                prior: 1.0 / z_prior,
            });
            for (cam, t) in truth.iter().enumerate() {
                if cam == host || cam.abs_diff(host) > 4 {
                    continue;
                }
                if let Some(q) = k.project(t.transform_point(x_w)) {
                    if q.x > 0.0 && q.y > 0.0 && q.x < 160.0 && q.y < 120.0 {
                        let noise = DVec2::new(rng.normal(), rng.normal()) * 0.1;
                        obs.push(Observation {
                            point: id,
                            cam,
                            uv: q + noise,
                        });
                    }
                }
            }
        }
    }
    // A few gross outliers, as Lucas–Kanade makes on repeated texture.
    for i in (0..obs.len()).step_by(37) {
        obs[i].uv += DVec2::new(9.0, -7.0);
    }
    let total = obs.len();
    let mut p = problem_with(points, obs, &truth);
    for c in 1..truth.len() {
        p.priors[c] = perturbed(truth[c], &mut rng, 0.02, 1.0);
        p.poses[c] = p.priors[c];
    }
    let before: Vec<f64> = (1..truth.len())
        .map(|c| centre_error(&p.priors[c], &truth[c]))
        .collect();
    let (poses, report) = run(p, &BundleParams::default());
    let after: Vec<f64> = (1..truth.len())
        .map(|c| centre_error(&poses[c], &truth[c]))
        .collect();
    eprintln!("prior {before:.4?} m, adjusted {after:.4?} m, {report:?}");
    for (c, (b, a)) in before.iter().zip(&after).enumerate() {
        assert!(*a < 0.006, "camera {}: {a:.4} m (prior {b:.4} m)", c + 1);
    }
    assert!(report.rms_after_px < 0.3, "{report:?}");
    // The outliers (1 in 37) are dropped, the rest kept.
    assert!(
        report.observations < total && report.observations > total * 9 / 10,
        "{} of {total} kept",
        report.observations
    );
}

/// Real keyframes (the embedded sample's frames 0, 4, …, 16 at 160 × 120, 5 cm apart): with
/// the sensor's depth standing in for the prior's and the reference poses moved 2 cm / 1°,
/// the tracked corners bring the keyframes back to within millimetres of the reference
/// (measured: 20 -> 5.4–6.9 mm; started from the reference itself it ends at the same poses,
/// the tracks' own optimum at this size).
#[test]
fn brings_real_keyframes_back_to_the_reference_poses() {
    use crate::dataset::Dataset;
    let root =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let ds = crate::dataset::open_sequence(&root, &Default::default()).unwrap();
    let k = ds.intrinsics().unwrap().scaled_to(160, 120);
    let frames = [0usize, 4, 8, 12, 16];
    let mut grays = Vec::new();
    let mut depths = Vec::new();
    for &i in &frames {
        let f = ds.frame(i).unwrap();
        let p = crate::slam::run::prepare_frame(0.0, f.rgb, f.depth, 160, 120);
        grays.push(GrayImage::from_rgb8(&p.rgb));
        depths.push(p.depth.unwrap());
    }
    let truth: Vec<Se3> = frames
        .iter()
        .map(|&i| ds.reference_pose_cw(i).unwrap())
        .collect();
    let mut rng = SeededRng::new(3);
    let priors: Vec<Se3> = truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            if i == 0 {
                *t
            } else {
                perturbed(*t, &mut rng, 0.02, 1.0)
            }
        })
        .collect();
    let kfs: Vec<BundleKeyframe<'_>> = (0..frames.len())
        .map(|i| BundleKeyframe {
            gray: &grays[i],
            depth: &depths[i],
            t_cw: priors[i],
            fixed: i == 0,
            between: &[],
        })
        .collect();
    let (poses, report) = adjust_window(&kfs, &k, &BundleParams::default()).unwrap();
    let rms = |ps: &[Se3]| {
        let s: f64 = (1..frames.len())
            .map(|i| centre_error(&ps[i], &truth[i]).powi(2))
            .sum();
        (s / (frames.len() - 1) as f64).sqrt()
    };
    let (before, after) = (rms(&priors), rms(&poses));
    eprintln!("keyframe centres: prior {before:.4} m RMS, adjusted {after:.4} m; {report:?}");
    assert_eq!(poses[0], priors[0], "the fixed keyframe stays");
    assert!(report.adjusted == frames.len() - 1, "{report:?}");
    assert!(after < 0.5 * before, "{after:.4} vs {before:.4} m");
    assert!(report.rms_after_px < report.rms_before_px, "{report:?}");
}

/// Nothing to adjust: a single keyframe, or every keyframe fixed.
#[test]
fn nothing_to_adjust_gives_none() {
    let g = GrayImage::new(160, 120, vec![0.5; 160 * 120]);
    let d = DepthImage::new(160, 120, vec![2.0; 160 * 120]);
    let kf = |fixed| BundleKeyframe {
        gray: &g,
        depth: &d,
        t_cw: Se3::IDENTITY,
        fixed,
        between: &[],
    };
    let p = BundleParams::default();
    assert!(adjust_window(&[kf(false)], &camera(), &p).is_none());
    assert!(adjust_window(&[kf(true), kf(true)], &camera(), &p).is_none());
    // A flat image has no corners: nothing is seen, so nothing moves.
    assert!(adjust_window(&[kf(true), kf(false)], &camera(), &p).is_none());
}

#[test]
#[ignore]
fn tune_full_res() {
    use crate::dataset::Dataset;
    use crate::prior::GeometryPrior;
    use std::sync::Arc;
    let root =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/icl_livingroom1");
    let ds: Arc<dyn Dataset + Send + Sync> =
        Arc::new(crate::dataset::open_sequence(&root, &Default::default()).unwrap());
    let frames = [0usize, 17, 31, 45, 96, 117, 141, 160];
    let (fw, fh) = (640u32, 480u32);
    let gray_at = |i: usize, w: u32, h: u32| {
        let f = ds.frame(i).unwrap();
        GrayImage::from_rgb8(&crate::slam::run::prepare_frame(0.0, f.rgb, None, w, h).rgb)
    };
    let rgbs: Vec<_> = frames
        .iter()
        .map(|&i| {
            crate::slam::run::prepare_frame(0.0, ds.frame(i).unwrap().rgb, None, 160, 120).rgb
        })
        .collect();
    let grays: Vec<GrayImage> = frames.iter().map(|&i| gray_at(i, fw, fh)).collect();
    let betweens: Vec<Vec<GrayImage>> = frames
        .iter()
        .enumerate()
        .map(|(j, &a)| {
            let b = frames.get(j + 1).copied().unwrap_or(a + 1);
            (a + 1..b).map(|i| gray_at(i, fw, fh)).collect()
        })
        .collect();
    let truth: Vec<Se3> = frames
        .iter()
        .map(|&i| ds.reference_pose_cw(i).unwrap())
        .collect();
    for seed in 0..3u64 {
        let params = crate::prior::reference::ReferenceParams {
            seed,
            ..Default::default()
        };
        let source = crate::prior::reference::DatasetReference::new(ds.clone()).unwrap();
        let mut prior = crate::prior::reference::ReferencePrior::new(Box::new(source), params);
        let inputs: Vec<crate::prior::PriorInput<'_>> = frames
            .iter()
            .zip(&rgbs)
            .map(|(&i, rgb)| crate::prior::PriorInput {
                frame: i,
                timestamp: i as f64,
                rgb,
                depth: None,
                intrinsics: None,
                pose_guess: None,
            })
            .collect();
        let priors = prior.predict(&inputs).unwrap();
        let k = priors[0].intrinsics.scaled_to(fw, fh);
        let depths: Vec<DepthImage> = priors
            .iter()
            .map(|p| {
                let t = crate::slam::scale::confidence_threshold(&p.confidence, 0.25);
                let mut d = Vec::with_capacity((fw * fh) as usize);
                for y in 0..fh {
                    for x in 0..fw {
                        let j = (y / 4 * 160 + x / 4) as usize;
                        d.push(if p.confidence[j] >= t {
                            p.depth.data[j]
                        } else {
                            0.0
                        });
                    }
                }
                DepthImage::new(fw, fh, d)
            })
            .collect();
        let ate = |poses: &[Se3]| {
            let e: Vec<DVec3> = poses.iter().map(|p| p.inverse().translation).collect();
            let r: Vec<DVec3> = truth.iter().map(|p| p.inverse().translation).collect();
            let a = crate::geometry::umeyama(&e, &r, true).unwrap().transform;
            let per: Vec<f64> = e
                .iter()
                .zip(&r)
                .map(|(x, y)| (a.transform_point(*x) - *y).length() * 1e3)
                .collect();
            let rms = (per.iter().map(|x| x * x).sum::<f64>() / per.len() as f64).sqrt();
            (rms, per)
        };
        let prior_poses: Vec<Se3> = priors.iter().map(|p| p.t_cw).collect();
        let (r0, per0) = ate(&prior_poses);
        eprintln!("seed {seed}: prior {r0:.1} mm {per0:.1?}");
        let variants: Vec<(&str, bool, BundleParams)> = vec![
            (
                "full direct",
                false,
                BundleParams {
                    lk: LkParams::default(),
                    corners: CornerParams {
                        max_corners: 1000,
                        min_distance: 12.0,
                        ..Default::default()
                    },
                    huber_px: 2.0,
                    outlier_px: 8.0,
                    ..Default::default()
                },
            ),
            (
                "full chained",
                true,
                BundleParams {
                    lk: LkParams::default(),
                    corners: CornerParams {
                        max_corners: 1000,
                        min_distance: 12.0,
                        ..Default::default()
                    },
                    huber_px: 2.0,
                    outlier_px: 8.0,
                    ..Default::default()
                },
            ),
        ];
        for (name, chained, bp) in &variants {
            let kfs: Vec<BundleKeyframe<'_>> = (0..frames.len())
                .map(|i| BundleKeyframe {
                    gray: &grays[i],
                    depth: &depths[i],
                    t_cw: prior_poses[i],
                    fixed: i == 0,
                    between: if *chained { &betweens[i] } else { &[] },
                })
                .collect();
            let t = std::time::Instant::now();
            let (poses, rep) = adjust_window(&kfs, &k, bp).unwrap();
            let (r1, per1) = ate(&poses);
            eprintln!(
                "  {name}: {r1:.1} mm {per1:.1?} pts {} obs {} rms {:.2}->{:.2} ({:.1} s)",
                rep.points,
                rep.observations,
                rep.rms_before_px,
                rep.rms_after_px,
                t.elapsed().as_secs_f64()
            );
        }
    }
}

#[test]
#[ignore]
fn tune_on_icl() {
    use crate::dataset::Dataset;
    use crate::prior::GeometryPrior;
    use std::sync::Arc;
    let root =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/icl_livingroom1");
    let ds: Arc<dyn Dataset + Send + Sync> =
        Arc::new(crate::dataset::open_sequence(&root, &Default::default()).unwrap());
    let frames = [0usize, 17, 31, 45, 96, 117, 141, 160];
    let mut rgbs = Vec::new();
    for &i in &frames {
        let f = ds.frame(i).unwrap();
        rgbs.push(crate::slam::run::prepare_frame(0.0, f.rgb, None, 160, 120).rgb);
    }
    let truth: Vec<Se3> = frames
        .iter()
        .map(|&i| ds.reference_pose_cw(i).unwrap())
        .collect();
    let betweens: Vec<Vec<GrayImage>> = frames
        .iter()
        .enumerate()
        .map(|(j, &a)| {
            let b = frames.get(j + 1).copied().unwrap_or(a + 1);
            (a + 1..b)
                .map(|i| {
                    let f = ds.frame(i).unwrap();
                    GrayImage::from_rgb8(
                        &crate::slam::run::prepare_frame(0.0, f.rgb, None, 160, 120).rgb,
                    )
                })
                .collect()
        })
        .collect();
    let variants: Vec<(&str, BundleParams)> = vec![
        ("chained", BundleParams::default()),
        (
            "chained_gap8",
            BundleParams {
                max_gap: 8,
                ..Default::default()
            },
        ),
        ("default", BundleParams::default()),
        (
            "gap8",
            BundleParams {
                max_gap: 8,
                ..Default::default()
            },
        ),
        (
            "win21",
            BundleParams {
                lk: LkParams::default(),
                ..Default::default()
            },
        ),
        (
            "pose2cm",
            BundleParams {
                pose_sigma_translation: 0.008,
                pose_sigma_rotation_deg: 1.0,
                ..Default::default()
            },
        ),
        (
            "corners1000",
            BundleParams {
                corners: CornerParams {
                    max_corners: 1000,
                    min_distance: 4.0,
                    ..Default::default()
                },
                ..Default::default()
            },
        ),
    ];
    for seed in 0..3u64 {
        let params = crate::prior::reference::ReferenceParams {
            seed,
            ..Default::default()
        };
        let source = crate::prior::reference::DatasetReference::new(ds.clone()).unwrap();
        let mut prior = crate::prior::reference::ReferencePrior::new(Box::new(source), params);
        let inputs: Vec<crate::prior::PriorInput<'_>> = frames
            .iter()
            .zip(&rgbs)
            .map(|(&i, rgb)| crate::prior::PriorInput {
                frame: i,
                timestamp: i as f64,
                rgb,
                depth: None,
                intrinsics: None,
                pose_guess: None,
            })
            .collect();
        let priors = prior.predict(&inputs).unwrap();
        let k = priors[0].intrinsics;
        let grays: Vec<GrayImage> = rgbs.iter().map(GrayImage::from_rgb8).collect();
        let depths: Vec<DepthImage> = priors
            .iter()
            .map(|p| {
                let t = crate::slam::scale::confidence_threshold(&p.confidence, 0.25);
                let d = p
                    .depth
                    .data
                    .iter()
                    .zip(&p.confidence)
                    .map(|(z, c)| if *c >= t { *z } else { 0.0 })
                    .collect();
                DepthImage::new(160, 120, d)
            })
            .collect();
        let ate = |poses: &[Se3]| {
            let e: Vec<DVec3> = poses.iter().map(|p| p.inverse().translation).collect();
            let r: Vec<DVec3> = truth.iter().map(|p| p.inverse().translation).collect();
            let a = crate::geometry::umeyama(&e, &r, true).unwrap().transform;
            let per: Vec<f64> = e
                .iter()
                .zip(&r)
                .map(|(x, y)| (a.transform_point(*x) - *y).length() * 1e3)
                .collect();
            let rms = (per.iter().map(|x| x * x).sum::<f64>() / per.len() as f64).sqrt();
            (rms, per)
        };
        let prior_poses: Vec<Se3> = priors.iter().map(|p| p.t_cw).collect();
        let (r0, per0) = ate(&prior_poses);
        eprintln!("seed {seed}: prior {r0:.1} mm {per0:.1?}");
        for (name, bp) in &variants {
            let kfs: Vec<BundleKeyframe<'_>> = (0..frames.len())
                .map(|i| BundleKeyframe {
                    gray: &grays[i],
                    depth: &depths[i],
                    t_cw: prior_poses[i],
                    fixed: i == 0,
                    between: if *name == "chained" || *name == "chained_gap8" {
                        &betweens[i]
                    } else {
                        &[]
                    },
                })
                .collect();
            let (poses, rep) = adjust_window(&kfs, &k, bp).unwrap();
            let (r1, per1) = ate(&poses);
            eprintln!(
                "  {name}: {r1:.1} mm {per1:.1?} pts {} obs {} rms {:.2}->{:.2}",
                rep.points, rep.observations, rep.rms_before_px, rep.rms_after_px
            );
        }
    }
}
