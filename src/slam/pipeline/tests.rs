use super::*;
use crate::config::BackfillKeyframes;
use crate::dataset::{open, OpenOptions};
use crate::gpu::test_util::gpu;

fn half(rgb: &RgbImage, depth: &DepthImage) -> (RgbImage, DepthImage) {
    let (w, h) = (rgb.width() / 2, rgb.height() / 2);
    let small = ::image::imageops::resize(rgb, w, h, ::image::imageops::FilterType::Triangle);
    let data = (0..w * h)
        .map(|p| depth.get(2 * (p % w), 2 * (p / w)))
        .collect();
    (small, DepthImage::new(w, h, data))
}

/// The first `limit` frames of the embedded sample, its camera at 160×120, and a pipeline
/// configuration with 25 steps per keyframe (quick on lavapipe).
fn sample(
    limit: usize,
) -> (
    Box<dyn crate::dataset::Dataset>,
    PinholeIntrinsics,
    PipelineConfig,
) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let opts = OpenOptions {
        limit: Some(limit),
        ..Default::default()
    };
    let ds = open(&dir, &opts).unwrap();
    let k = ds.intrinsics().unwrap().scaled_to(160, 120);
    let mut cfg = PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 25;
    // A quarter of the primitives (DoG gain 2 instead of 8): lavapipe pays per primitive.
    cfg.expand.dog.gain = 2.0;
    (ds, k, cfg)
}

/// Every error names who is at fault: the frame (dropped, the session goes on) or the model
/// or device (the session fails); a prior's model failure is not bad input.
#[test]
fn every_error_has_a_cause() {
    use crate::prior::PriorError;
    let input = [
        PipelineError::WrongSize {
            index: 0,
            got_w: 1,
            got_h: 1,
            w: 2,
            h: 2,
        },
        PipelineError::MissingDepth { index: 0 },
        PipelineError::DepthSize {
            index: 0,
            dw: 1,
            dh: 1,
            w: 2,
            h: 2,
        },
        PipelineError::Prior(PriorError::MissingDepth { index: 0 }),
        PipelineError::Prior(PriorError::MissingIntrinsics { index: 0 }),
        PipelineError::Prior(PriorError::SizeMismatch {
            index: 0,
            depth_w: 1,
            depth_h: 1,
            w: 2,
            h: 2,
        }),
        PipelineError::Prior(PriorError::EmptyWindow),
    ];
    assert!(input.iter().all(|e| e.cause() == Cause::Input));
    let model = PipelineError::Prior(PriorError::Model("onnxruntime: out of memory".into()));
    assert_eq!(model.cause(), Cause::Model);
    let device = [
        PipelineError::Gpu(GpuError::Poll("lost".into())),
        PipelineError::Mapping("stopped".into()),
    ];
    assert!(device.iter().all(|e| e.cause() == Cause::Device));
}

/// Sessions on one device share compiled pipelines: a second pipeline compiles nothing
/// (each session used to compile every shader again; see BENCHMARKS.md, Reliability).
#[test]
fn pipelines_on_one_device_share_compiled_shaders() {
    // Its own device: other tests compile on the shared one meanwhile.
    let Some(ctx) = crate::gpu::test_util::fresh_gpu(&Default::default()) else {
        return;
    };
    let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
    let first = Pipeline::new(ctx.clone(), k, PipelineConfig::default());
    let compiled = ctx.compiled_pipelines();
    assert!(compiled > 0);
    drop(first);
    let _second = Pipeline::new(ctx.clone(), k, PipelineConfig::default());
    assert_eq!(ctx.compiled_pipelines(), compiled);
}

#[test]
fn tracks_the_embedded_sample_and_rejects_bad_frames() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(8);
    cfg.keyframe_threshold_px = 20.0;
    cfg.final_iterations = 20;
    let mut p = Pipeline::new(ctx, k, cfg);
    let mut images = Vec::new();
    let mut reference = Vec::new();
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        reference.push(f.reference_pose_cw.unwrap());
        let out = p
            .process(FrameInput {
                timestamp: f.timestamp,
                rgb: rgb.clone(),
                depth: Some(depth),
                full_rgb: None,
            })
            .unwrap();
        if out.keyframe {
            images.push(rgb);
        }
        assert!(
            out.t_cw.translation.is_finite() && out.tracking != TrackingSource::Lost,
            "frame {i}: {:?}",
            out.tracking
        );
    }
    assert!(p.frames()[0].keyframe);
    assert!(!p.map().is_empty());
    // Camera centres against Open3D's (world = first camera for both after re-basing).
    let c0 = reference[0];
    let mut worst = 0.0f64;
    for (f, r) in p.frames().iter().zip(&reference) {
        let est = f.t_cw.inverse().translation;
        let rf = (*r * c0.inverse()).inverse().translation;
        worst = worst.max((est - rf).length());
    }
    eprintln!("pipeline: {} frames, {} keyframes, {} Gaussians, worst centre error {worst:.4} m, stages {:?}",
            p.frames().len(), p.keyframe_poses().len(), p.map().len(), p.stage_times());
    assert!(
        worst < 0.01,
        "camera centres drift {worst} m from the reference within 8 frames"
    );

    // The final adjustment improves the keyframe renders and leaves the poses alone.
    let mean_psnr = |p: &Pipeline| {
        let renders = p.render_keyframes().unwrap();
        let sum: f64 = renders
            .iter()
            .zip(&images)
            .map(|((_, r), i)| {
                use crate::eval::image_metrics::{psnr, ImageF64};
                psnr(&ImageF64::from_rgb8(i), &ImageF64::from_rgb8(r))
            })
            .sum();
        sum / renders.len() as f64
    };
    let before = mean_psnr(&p);
    let poses: Vec<Se3> = p.frames().iter().map(|f| f.t_cw).collect();
    p.finish().unwrap();
    let after = mean_psnr(&p);
    eprintln!("final adjustment: keyframe PSNR {before:.2} -> {after:.2} dB");
    assert!(after > before + 0.2, "{before} -> {after}");
    assert!(p.frames().iter().zip(&poses).all(|(f, t)| f.t_cw == *t));

    // Bad input is rejected and changes nothing.
    let n = p.frames().len();
    let g = p.map().len();
    let wrong = FrameInput {
        timestamp: 9.0,
        rgb: RgbImage::new(10, 10),
        depth: None,
        full_rgb: None,
    };
    assert!(matches!(
        p.process(wrong),
        Err(PipelineError::WrongSize { .. })
    ));
    let no_depth = FrameInput {
        timestamp: 9.0,
        rgb: RgbImage::new(160, 120),
        depth: None,
        full_rgb: None,
    };
    assert!(matches!(
        p.process(no_depth),
        Err(PipelineError::MissingDepth { .. })
    ));
    assert_eq!((p.frames().len(), p.map().len()), (n, g));

    // A frame whose depth is all invalid (sensor dropout) cannot be aligned: the pose is
    // the constant-velocity prediction, flagged lost, and the map is untouched (no
    // displacement, so not a keyframe). The next good frame tracks again.
    let last = ds.frame(ds.len() - 1).unwrap();
    let (rgb, depth) = half(&last.rgb, last.depth.as_ref().unwrap());
    let blank = DepthImage::new(depth.width, depth.height, vec![f32::NAN; depth.data.len()]);
    let out = p
        .process(FrameInput {
            timestamp: 10.0,
            rgb: rgb.clone(),
            depth: Some(blank),
            full_rgb: None,
        })
        .unwrap();
    assert_eq!(out.tracking, TrackingSource::Lost);
    assert!(out.t_cw.translation.is_finite() && !out.keyframe);
    assert_eq!(p.map().len(), g);
    let out = p
        .process(FrameInput {
            timestamp: 11.0,
            rgb,
            depth: Some(depth),
            full_rgb: None,
        })
        .unwrap();
    assert_eq!(out.tracking, TrackingSource::Keyframe, "tracking recovers");
}

/// Frame-to-model tracking (against the map's render) follows the sample: every frame after
/// the first is aligned against the model, within centimetres of the reference.
#[test]
fn tracks_against_the_rendered_model() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(5);
    cfg.tracking_reference = TrackingReference::Model;
    let mut p = Pipeline::new(ctx, k, cfg);
    let c0 = ds.frame(0).unwrap().reference_pose_cw.unwrap();
    let mut worst = 0.0f64;
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        let out = p
            .process(FrameInput {
                timestamp: f.timestamp,
                rgb,
                depth: Some(depth),
                full_rgb: None,
            })
            .unwrap();
        let expected = if i == 0 {
            TrackingSource::First
        } else {
            TrackingSource::Model
        };
        assert_eq!(out.tracking, expected, "frame {i}");
        let rf = (f.reference_pose_cw.unwrap() * c0.inverse())
            .inverse()
            .translation;
        worst = worst.max((out.t_cw.inverse().translation - rf).length());
    }
    eprintln!("model tracking: worst centre error {worst:.4} m over 5 frames");
    // Measured 2.4 cm: the render of a 25-step map is a poor reference (the default,
    // `Keyframe`, stays within 3 mm over 8 frames above). The bound catches divergence.
    assert!(worst < 0.05, "{worst} m");
}

/// With `final_pose_refinement` the final adjustment moves a displaced keyframe back towards
/// where the map puts it, keeps the first keyframe fixed, and carries the frames anchored to a
/// keyframe along with it.
#[test]
fn final_pose_refinement_pulls_a_displaced_keyframe_back() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(8);
    cfg.keyframe_threshold_px = 20.0;
    cfg.final_iterations = 40;
    cfg.final_pose_refinement = true;
    cfg.optim.pose_lr = 1e-3;
    let mut p = Pipeline::new(ctx, k, cfg);
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        p.process(FrameInput {
            timestamp: f.timestamp,
            rgb,
            depth: Some(depth),
            full_rgb: None,
        })
        .unwrap();
    }
    assert!(p.views.len() >= 2, "{} keyframes", p.views.len());
    let last = p.views.len() - 1;
    let optimised = p.views[last].camera.t_cw;
    let first = p.views[0].camera.t_cw;
    // Displace the last keyframe by 1 cm sideways; its frames follow it.
    let shift = Se3::new(glam::DQuat::IDENTITY, glam::DVec3::new(0.01, 0.0, 0.0));
    p.views[last].camera.t_cw = shift * optimised;
    p.refresh_frame_poses(last);
    let relative: Vec<Se3> = p
        .frames()
        .iter()
        .zip(&p.log.anchors)
        .map(|(f, (kf, _))| f.t_cw * p.views[*kf].camera.t_cw.inverse())
        .collect();
    p.finish().unwrap();
    let error = |t: Se3| (t.inverse().translation - optimised.inverse().translation).length();
    let after = error(p.views[last].camera.t_cw);
    eprintln!(
        "final pose refinement: displaced keyframe 10.0 mm -> {:.2} mm",
        after * 1e3
    );
    // Measured 8.1 mm: the map, optimised in the same steps, follows the pose (BENCHMARKS.md).
    // Without pose refinement it stays at 10 mm.
    assert!(after < 0.0095, "{after} m");
    assert_eq!(p.views[0].camera.t_cw, first);
    for ((f, (kf, _)), rel) in p.frames().iter().zip(&p.log.anchors).zip(&relative) {
        let now = f.t_cw * p.views[*kf].camera.t_cw.inverse();
        assert!((now.translation - rel.translation).length() < 1e-9);
    }
}

/// The sample's frames 0, 10, …, 40 and back to 0, every frame a keyframe, with strong drift
/// injected into the keyframes: what the loop-closure tests play back.
fn played_back_sequence() -> (
    Box<dyn crate::dataset::Dataset>,
    PinholeIntrinsics,
    PipelineConfig,
    Vec<usize>,
) {
    let (ds, k, mut cfg) = sample(41);
    // 0, 10, …, 40, then 30, …, 0 (the turn is not repeated: an unmoved frame is no keyframe).
    let order: Vec<usize> = (0..=40)
        .step_by(10)
        .chain((0..=30).rev().step_by(10))
        .collect();
    cfg.keyframe_threshold_px = 0.0; // every frame a keyframe
    cfg.window = 2;
    cfg.optim.iterations_per_keyframe = 2;
    cfg.loop_closure.global_steps_per_keyframe = 1;
    // Strong drift (30 cm and 3° per metre) so that it stands well above the reference
    // trajectory's own centimetre.
    cfg.inject_drift = Some(DriftInjection { rate: 0.3, seed: 3 });
    (ds, k, cfg, order)
}

/// Plays `order` through a pipeline, calling `after(pipeline, result)` after each frame.
fn play_back(
    ctx: &Arc<crate::gpu::GpuContext>,
    ds: &dyn crate::dataset::Dataset,
    k: PinholeIntrinsics,
    order: &[usize],
    cfg: PipelineConfig,
    after: &mut dyn FnMut(&Pipeline, &FrameOutput),
) -> Pipeline {
    let mut p = Pipeline::new(ctx.clone(), k, cfg);
    for &i in order {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        let out = p
            .process(FrameInput {
                // Increasing, as a stream's must be, also when the frames play back.
                timestamp: p.frames().len() as f64,
                rgb,
                depth: Some(depth),
                full_rgb: None,
            })
            .unwrap();
        after(&p, &out);
    }
    p
}

/// RMS distance of the keyframe centres from the reference's, both in the first camera's
/// frame.
fn played_back_error(ds: &dyn crate::dataset::Dataset, order: &[usize], p: &Pipeline) -> f64 {
    let c0 = ds.reference_pose_cw(0).unwrap();
    let kfs = p.keyframe_poses();
    let s: f64 = kfs
        .iter()
        .map(|(frame, _, t_cw)| {
            let r = ds.reference_pose_cw(order[*frame]).unwrap() * c0.inverse();
            (t_cw.inverse().translation - r.inverse().translation).length_squared()
        })
        .sum();
    (s / kfs.len() as f64).sqrt()
}

/// Loop closure in the pipeline: the played-back sequence closes loops in its backward half
/// onto the forward one, the corrections move keyframes, frames and Gaussians together, and
/// the keyframes end closer to the reference than without loop closure. The same with the
/// global adjustment deferred (`global_steps_per_frame`): each later frame runs at most that
/// many of its steps, finishing runs the rest (one test, to share the open-loop run).
#[test]
fn loop_closure_corrects_injected_drift_on_a_sequence_played_back() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, cfg, mut order) = played_back_sequence();
    // Then two frames that do not move (no keyframes, no loops): with deferral they only
    // drain the queue.
    order.extend([0, 0]);
    let closed = play_back(&ctx, &*ds, k, &order, cfg.clone(), &mut |_, _| {});
    let mut off = cfg.clone();
    off.loop_closure.enabled = false;
    let open_loop = play_back(&ctx, &*ds, k, &order, off, &mut |_, _| {});
    let stats = closed.loop_stats().unwrap().clone();
    let (with, without) = (
        played_back_error(&*ds, &order, &closed),
        played_back_error(&*ds, &order, &open_loop),
    );
    eprintln!("loop closure: {stats:?}; keyframe error {without:.4} m without, {with:.4} m with");
    let keyframes = order.len() - 2;
    assert_eq!(closed.keyframe_poses().len(), keyframes);
    assert!(stats.accepted >= 1, "no loop closed: {stats:?}");
    assert!(
        stats.edges.iter().all(|&(q, _)| q >= keyframes / 2),
        "a loop within the forward half: {stats:?}"
    );
    assert!(
        without > 0.03,
        "too little drift to correct: {without:.4} m"
    );
    // Loops make the trajectory consistent; the forward half keeps the drift it had before
    // its revisits (measured 0.104 -> 0.069 m on lavapipe).
    assert!(with < 0.8 * without, "{without:.4} m -> {with:.4} m");
    assert!(open_loop.loop_stats().is_none());
    assert_eq!(closed.deferred_global_steps(), 0);
    // Frames follow their keyframes (every moving frame is a keyframe here).
    for (f, (_, _, t_cw)) in closed.frames().iter().zip(closed.keyframe_poses()) {
        assert!((f.t_cw.translation - t_cw.translation).length() < 1e-9);
    }

    // Deferred, with two rounds over the keyframes so that the queue outlasts a frame.
    let mut deferred = cfg;
    deferred.loop_closure.global_steps_per_keyframe = 2;
    deferred.loop_closure.global_steps_per_frame = 1;
    // A cap the corrections reach (12 to 18 steps each here), so that it is exercised; with
    // the default 100 the queue grew to 56 and finishing ran 54 steps.
    deferred.loop_closure.global_steps_max = 10;
    let max = deferred.loop_closure.global_steps_max;
    let mut queued = Vec::new();
    let mut p = play_back(&ctx, &*ds, k, &order, deferred, &mut |p, out| {
        queued.push((out.loop_closed, p.deferred_global_steps()));
    });
    eprintln!(
        "deferred: {:?}; after each frame (loop closed, queued): {queued:?}",
        p.loop_stats()
    );
    assert!(
        queued.iter().any(|&(closed, n)| closed && n > 0),
        "no correction was deferred: {queued:?}"
    );
    // A correction queues at most global_steps_max; a frame without one runs exactly one.
    // (Seen after the frame ran its own step: the cap less one.)
    assert!(
        queued.iter().any(|&(closed, n)| closed && n + 1 == max),
        "the cap: {queued:?}"
    );
    for w in queued.windows(2) {
        let ((_, before), (closed, after)) = (w[0], w[1]);
        assert!(after <= max);
        if !closed {
            assert_eq!(after, before.saturating_sub(1), "{queued:?}");
        }
    }
    let (closed_last, left) = queued[queued.len() - 1];
    assert!(left > 0 && !closed_last, "{queued:?}");
    p.finish().unwrap();
    assert_eq!(p.deferred_global_steps(), 0);
    // Map-only steps do not move keyframes: the error is the corrections'.
    let with = played_back_error(&*ds, &order, &p);
    eprintln!("deferred: keyframe error {without:.4} m without, {with:.4} m with");
    assert!(with < 0.8 * without, "{without:.4} m -> {with:.4} m");
}

/// The drift random walk: no step at rate 0 or without motion, and steps whose spread grows
/// with the distance travelled (rate metres and 10·rate degrees per metre).
#[test]
fn drift_steps_scale_with_the_distance_travelled() {
    let previous = Se3::exp([0.1, -0.2, 0.3, 0.05, 0.02, -0.01]);
    let mut rng = SeededRng::new(1);
    let same = |a: Se3, b: Se3| {
        let d = a * b.inverse();
        d.translation.length() < 1e-12 && d.angle() < 1e-12
    };
    assert!(same(drifted(previous, previous, &mut rng, 0.05), previous));
    let moved = Se3::exp([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]) * previous;
    assert!(same(drifted(moved, previous, &mut rng, 0.0), moved));
    let rate = 0.05;
    let (mut shift, mut angle) = (0.0, 0.0);
    let n = 2000;
    for _ in 0..n {
        let d = drifted(moved, previous, &mut rng, rate);
        // drifted() returns (T_wc · step)⁻¹ with T_wc = moved⁻¹.
        let step = moved * d.inverse();
        shift += step.translation.length_squared();
        angle += step.angle().powi(2);
    }
    // Per axis σ = rate · 1 m and 10 · rate degrees: RMS over three axes is √3 σ.
    let (shift, angle) = ((shift / n as f64).sqrt(), (angle / n as f64).sqrt());
    let sigma_t = rate * 3f64.sqrt();
    let sigma_r = (10.0 * rate).to_radians() * 3f64.sqrt();
    assert!(
        (shift / sigma_t - 1.0).abs() < 0.1,
        "shift RMS {shift} vs {sigma_t}"
    );
    assert!(
        (angle / sigma_r - 1.0).abs() < 0.1,
        "angle RMS {angle} vs {sigma_r}"
    );
}

/// A synthetic RGB-D scene: a textured wall 1.6 m ahead filling the lower part of the view
/// (with depth), and above it a textured backdrop at infinity (a pattern of the ray's
/// direction, no depth), ray-cast exactly from any pose.
fn wall_and_sky(t_cw: Se3, k: &PinholeIntrinsics) -> (RgbImage, DepthImage, Vec<bool>) {
    let t_wc = t_cw.inverse();
    let centre = t_wc.translation;
    let (w, h) = (k.width, k.height);
    let mut depth = Vec::with_capacity((w * h) as usize);
    let mut far = Vec::with_capacity((w * h) as usize);
    let rgb = RgbImage::from_fn(w, h, |x, y| {
        let ray_c = glam::DVec3::new(
            (x as f64 + 0.5 - k.cx) / k.fx,
            (y as f64 + 0.5 - k.cy) / k.fy,
            1.0,
        );
        let d = t_wc.rotation * ray_c;
        // The wall: world z = 1.6, y > −0.05 (image y points down).
        let s = (1.6 - centre.z) / d.z;
        let hit = centre + d * s;
        let c = if s > 0.0 && hit.y > -0.05 {
            depth.push(s as f32); // ray_c has z = 1: s is the camera-frame depth
            far.push(false);
            let v = |a: f64| (0.5 + 0.35 * a).clamp(0.0, 1.0);
            [
                v((9.0 * hit.x).sin() * (7.0 * hit.y).cos()),
                v((5.0 * hit.x + 3.0 * hit.y).sin()),
                v((11.0 * hit.y).cos()),
            ]
        } else {
            depth.push(0.0);
            far.push(true);
            let d = d.normalize();
            let (lon, up) = (d.x.atan2(d.z), -d.y);
            let v = |a: f64| (0.5 + 0.4 * a).clamp(0.0, 1.0);
            [
                v((14.0 * lon).sin() * (9.0 * up).cos()),
                v((8.0 * lon + 12.0 * up).cos()),
                v(0.3 + 0.5 * (20.0 * up).sin()),
            ]
        };
        ::image::Rgb(c.map(|v| (v * 255.0).round() as u8))
    });
    (rgb, DepthImage::new(w, h, depth), far)
}

/// Feeds `p` frames 0..n of [`wall_and_sky`] seen from `pose(i)`; the frames it made
/// keyframes of.
fn keyframes_along_the_wall(
    p: &mut Pipeline,
    k: &PinholeIntrinsics,
    pose: &dyn Fn(usize) -> Se3,
    n: usize,
) -> Vec<usize> {
    let mut keyframes = Vec::new();
    for i in 0..n {
        let (rgb, depth, _) = wall_and_sky(pose(i), k);
        let out = p
            .process(FrameInput {
                timestamp: i as f64,
                rgb,
                depth: Some(depth),
                full_rgb: None,
            })
            .unwrap();
        if out.keyframe {
            keyframes.push(i);
        }
    }
    keyframes
}

/// PSNR over the pixels where `mask` holds.
fn masked_psnr(a: &RgbImage, b: &RgbImage, mask: &[bool]) -> f64 {
    let (mut se, mut n) = (0.0, 0usize);
    for (p, keep) in mask.iter().enumerate() {
        if *keep {
            for c in 0..3 {
                let d = (a.as_raw()[3 * p + c] as f64 - b.as_raw()[3 * p + c] as f64) / 255.0;
                se += d * d;
            }
            n += 3;
        }
    }
    10.0 * (n as f64 / se.max(1e-12)).log10()
}

/// Issue 14's check: a far backdrop without depth, seen from a pose the camera never took
/// (translated 8 cm sideways and 3 cm up from the path), renders within a few dB of the near
/// field with the far field; without it (Gaussians at the frame's far depth) it does not.
#[test]
fn far_field_renders_a_backdrop_without_depth_from_a_translated_pose() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
    let path = |i: usize| {
        let yaw = Se3::exp([0.0, 0.0, 0.0, 0.0, 0.02 * i as f64, 0.0]);
        Se3::new(yaw.rotation, glam::DVec3::new(-0.02 * i as f64, 0.0, 0.0))
    };
    let held_out = Se3::new(
        path(4).rotation,
        path(4).translation + glam::DVec3::new(-0.08, 0.03, 0.0),
    );
    let (truth, _, far_px) = wall_and_sky(held_out, &k);
    let near_px: Vec<bool> = far_px.iter().map(|f| !f).collect();
    let run = |far_field: bool| {
        let mut cfg = PipelineConfig {
            keyframe_threshold_px: 20.0,
            final_iterations: 30,
            ..Default::default()
        };
        cfg.optim.iterations_per_keyframe = 20;
        cfg.far_field.enabled = far_field;
        let mut p = Pipeline::new(ctx.clone(), k, cfg);
        for i in 0..10 {
            let (rgb, depth, _) = wall_and_sky(path(i), &k);
            p.process(FrameInput {
                timestamp: i as f64,
                rgb,
                depth: Some(depth),
                full_rgb: None,
            })
            .unwrap();
        }
        p.finish().unwrap();
        // Render at the held-out pose relative to the pipeline's own first camera, which is
        // the world frame for both.
        let img = p.render_at(held_out, k.width, k.height).unwrap();
        let (near, far) = (
            masked_psnr(&img, &truth, &near_px),
            masked_psnr(&img, &truth, &far_px),
        );
        eprintln!(
            "far field {far_field}: {} keyframes, {} Gaussians, near {near:.2} dB, far {far:.2} dB, coverage {:?}; stage times {:?}, loops {:?}",
            p.keyframe_poses().len(),
            p.map().len(),
            p.far_field().map(|f| f.coverage()),
            p.stage_times(),
            p.loop_stats()
        );
        (near, far)
    };
    let (near, far) = run(true);
    let (near_off, far_off) = run(false);
    assert!(
        far > near - 5.0,
        "far field {far:.2} dB vs near field {near:.2} dB"
    );
    assert!(
        far > far_off + 3.0,
        "far field {far:.2} dB, without it {far_off:.2} dB"
    );
    assert!(
        near > near_off - 1.0,
        "the near field got worse: {near:.2} vs {near_off:.2} dB"
    );
}

/// A camera sliding along the wall of [`wall_and_sky`] with the flow criterion out of reach:
/// the coverage test makes keyframes as the view leaves what the map holds, so the last frame
/// renders as well as the first; flow alone keeps one keyframe and the new half of the view
/// is missing. A still camera makes none (the sky, without depth, never counts).
#[test]
fn frames_the_map_does_not_explain_become_keyframes() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
    let slide = |i: usize| {
        Se3::new(
            glam::DQuat::IDENTITY,
            glam::DVec3::new(-0.1 * i as f64, 0.0, 0.0),
        )
    };
    let run = |coverage: Option<CoverageKeyframes>, pose: &dyn Fn(usize) -> Se3| {
        let mut cfg = PipelineConfig {
            keyframe_threshold_px: 1e6,
            coverage_keyframes: coverage,
            ..Default::default()
        };
        cfg.flow.min_tracked = 1;
        cfg.optim.iterations_per_keyframe = 10;
        let mut p = Pipeline::new(ctx.clone(), k, cfg);
        let reasons = keyframes_along_the_wall(&mut p, &k, pose, 8);
        let (truth, _, far_px) = wall_and_sky(pose(7), &k);
        let near_px: Vec<bool> = far_px.iter().map(|f| !f).collect();
        let img = p.render_at(p.frames()[7].t_cw, k.width, k.height).unwrap();
        (reasons, masked_psnr(&img, &truth, &near_px))
    };
    let (with, psnr_with) = run(Some(CoverageKeyframes::default()), &slide);
    let (without, psnr_without) = run(None, &slide);
    let (still, _) = run(Some(CoverageKeyframes::default()), &|_| Se3::IDENTITY);
    eprintln!(
        "keyframes with coverage {with:?} ({psnr_with:.2} dB at the last frame), flow alone \
         {without:?} ({psnr_without:.2} dB), still camera {still:?}"
    );
    assert_eq!(
        without,
        vec![0],
        "the flow criterion was meant to be out of reach"
    );
    assert_eq!(still, vec![0], "a still camera made keyframes");
    assert!(with.len() >= 3, "coverage keyframes {with:?}");
    assert!(
        psnr_with > psnr_without + 5.0,
        "last frame {psnr_with:.2} dB with coverage keyframes, {psnr_without:.2} dB without"
    );
}

/// A camera sliding along [`wall_and_sky`]'s wall (1.6 m away, 5 cm a frame) with the flow and
/// coverage tests out of reach keeps one keyframe; with the motion test each 8 % of the wall's
/// distance (12.8 cm) it has moved makes one.
#[test]
fn a_camera_that_moved_far_from_its_keyframe_makes_one() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
    let run = |motion: Option<crate::config::MotionKeyframes>| {
        let mut cfg = PipelineConfig {
            keyframe_threshold_px: 1e6,
            coverage_keyframes: None,
            motion_keyframes: motion,
            ..Default::default()
        };
        cfg.flow.min_tracked = 1;
        cfg.optim.iterations_per_keyframe = 3;
        cfg.final_iterations = 0;
        let mut p = Pipeline::new(ctx.clone(), k, cfg);
        let slide = |i: usize| {
            Se3::new(
                glam::DQuat::IDENTITY,
                glam::DVec3::new(-0.05 * i as f64, 0.0, 0.0),
            )
        };
        keyframes_along_the_wall(&mut p, &k, &slide, 8)
    };
    assert_eq!(run(None), vec![0]);
    assert_eq!(run(Some(Default::default())), vec![0, 3, 6]);
}

/// A camera sliding along [`wall_and_sky`]'s wall with flow and coverage out of reach keeps
/// one keyframe; when the session finishes, backfill makes the frame that keyframe leaves most
/// unseen (the last, about half unseen) a keyframe too, so that it renders as the first does.
#[test]
fn finishing_backfills_a_keyframe_for_frames_no_keyframe_sees() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let k = PinholeIntrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48);
    let pose = |i: usize| {
        Se3::new(
            glam::DQuat::IDENTITY,
            glam::DVec3::new(-0.1 * i as f64, 0.0, 0.0),
        )
    };
    let run = |backfill: Option<BackfillKeyframes>| {
        let mut cfg = PipelineConfig {
            keyframe_threshold_px: 1e6,
            coverage_keyframes: None,
            backfill_keyframes: backfill,
            ..Default::default()
        };
        cfg.flow.min_tracked = 1;
        cfg.optim.iterations_per_keyframe = 20;
        cfg.final_iterations = 10;
        let mut p = Pipeline::new(ctx.clone(), k, cfg);
        assert_eq!(keyframes_along_the_wall(&mut p, &k, &pose, 12), vec![0]);
        let candidates = p.backfill_candidates();
        p.finish().unwrap();
        let keyframes: Vec<usize> = p.keyframe_poses().iter().map(|k| k.0).collect();
        let flags: Vec<usize> = p
            .frames()
            .iter()
            .filter(|f| f.keyframe)
            .map(|f| f.index)
            .collect();
        assert_eq!(keyframes, flags, "keyframes and frame records disagree");
        let (truth, _, far_px) = wall_and_sky(pose(11), &k);
        let near_px: Vec<bool> = far_px.iter().map(|f| !f).collect();
        let img = p.render_at(p.frames()[11].t_cw, k.width, k.height).unwrap();
        (
            candidates,
            keyframes,
            p.backfilled_keyframes(),
            masked_psnr(&img, &truth, &near_px),
        )
    };
    let (candidates, with, made, psnr_with) = run(Some(BackfillKeyframes::default()));
    let (_, without, _, psnr_without) = run(None);
    eprintln!(
        "candidates {candidates:?}; keyframes with backfill {with:?} ({psnr_with:.2} dB at the \
         last frame), without {without:?} ({psnr_without:.2} dB)"
    );
    assert_eq!(candidates, (1..12).collect::<Vec<_>>());
    assert_eq!(without, vec![0]);
    assert_eq!(with, vec![0, 11]);
    assert_eq!(made, 1);
    assert!(
        psnr_with > psnr_without + 5.0,
        "last frame {psnr_with:.2} dB with backfill, {psnr_without:.2} dB without"
    );
}

/// A cut (the server's drain deadline) stops the final adjustment before its next step and
/// the keyframe optimisation of frames mapped after it; tracking goes on, and what was
/// skipped is counted. Without a cut every planned step runs and nothing is reported.
#[test]
fn a_cut_stops_optimisation_and_counts_what_it_skipped() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(3);
    cfg.optim.iterations_per_keyframe = 4;
    cfg.keyframe_threshold_px = 1.0;
    cfg.final_iterations = 3;
    let frame = |i: usize| {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        FrameInput {
            timestamp: f.timestamp,
            rgb,
            depth: Some(depth),
            full_rgb: None,
        }
    };
    let mut whole = Pipeline::new(ctx.clone(), k, cfg.clone());
    whole.process(frame(0)).unwrap();
    whole.finish().unwrap();
    assert_eq!(whole.skipped_steps(), None);

    cfg.final_iterations = 1_000_000;
    let mut p = Pipeline::new(ctx, k, cfg);
    let cut = CutShort::default();
    p.share_cut(cut.clone());
    p.process(frame(0)).unwrap();
    let keyframes_before = p.views.len();
    cut.cut();
    for i in 1..ds.len() {
        p.process(frame(i)).unwrap();
    }
    let t0 = Instant::now();
    p.finish().unwrap();
    assert!(t0.elapsed().as_secs() < 30, "{:?}", t0.elapsed());
    let s = p.skipped_steps().expect("the cut skipped steps");
    assert_eq!((s.final_steps_done, s.final_steps_planned), (0, 1_000_000));
    let added = p.views.len() - keyframes_before;
    assert!(added > 0, "a keyframe after the cut (threshold 1 px)");
    assert_eq!(s.keyframe_steps, 4 * added, "{s:?}");
    assert_eq!(p.frames().len(), ds.len(), "every frame tracked");
}

/// Past keyframes that join a window's steps (`optim.past_keyframes_per_step`) are distinct,
/// drawn uniformly from before the window, with their poses fixed for the step, and go back
/// to their places after it; with the option on, a run maps as before otherwise.
#[test]
fn past_keyframes_join_a_step_and_go_back() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(14);
    cfg.optim.iterations_per_keyframe = 3;
    cfg.optim.past_keyframes_per_step = 2;
    cfg.window = 2;
    cfg.keyframe_threshold_px = 8.0;
    cfg.final_iterations = 0;
    cfg.loop_closure.enabled = false;
    let mut p = Pipeline::new(ctx, k, cfg);
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let (rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        p.process(FrameInput {
            timestamp: f.timestamp,
            rgb,
            depth: Some(depth),
            full_rgb: None,
        })
        .unwrap();
    }
    let n = p.views.len();
    assert!(n >= 5, "{n} keyframes: lower the flow threshold");
    // Each keyframe's frame has its view's pose: the views are in keyframe order.
    for (view, info) in p.views.iter().zip(&p.keyframes) {
        let d = view.camera.t_cw.translation - p.frames()[info.frame].t_cw.translation;
        assert!(d.length() < 1e-9, "keyframe at frame {}", info.frame);
    }
    let first = n - 1;
    let poses: Vec<Se3> = p.views.iter().map(|v| v.camera.t_cw).collect();
    let flags: Vec<bool> = p.views.iter().map(|v| v.optimize_pose).collect();
    let mut counts = vec![0usize; first];
    let draws = 600;
    for _ in 0..draws {
        let swaps = p.draw_past_views(first, 2);
        let drawn: Vec<usize> = p.views[first - 2..first]
            .iter()
            .map(|v| poses.iter().position(|q| *q == v.camera.t_cw).unwrap())
            .collect();
        assert!(drawn[0] != drawn[1] && drawn.iter().all(|&j| j < first));
        assert!(p.views[first - 2..first].iter().all(|v| !v.optimize_pose));
        drawn.iter().for_each(|&j| counts[j] += 1);
        p.restore_past_views(&swaps);
        assert!(p
            .views
            .iter()
            .map(|v| v.camera.t_cw)
            .eq(poses.iter().copied()));
        assert!(p
            .views
            .iter()
            .map(|v| v.optimize_pose)
            .eq(flags.iter().copied()));
    }
    let expected = (2 * draws) as f64 / first as f64;
    for c in &counts {
        assert!((*c as f64 - expected).abs() < 0.25 * expected, "{counts:?}");
    }
}

/// The window's schedule restarts with each keyframe; per keyframe, a view's own steps decide
/// its level and depth weight (a new keyframe coarse beside full-resolution ones).
#[test]
fn per_keyframe_schedules_follow_each_views_own_steps() {
    let mut o = crate::config::OptimConfig::default();
    let window = crate::splat::loss::LossWeights {
        depth: 0.5,
        ..o.loss
    };
    assert_eq!(view_schedule(&o, 0, window, 40), (1, window));
    assert_eq!(view_schedule(&o, 5, window, 0), (0, window));
    o.per_keyframe_schedules = true;
    let (level, w) = view_schedule(&o, 7, window, 2);
    assert_eq!(
        level, 1,
        "2 own steps: still coarse at step 7 of the window"
    );
    assert!((w.depth - o.loss.depth * 0.81).abs() < 1e-9, "{}", w.depth);
    assert_eq!((w.l1, w.ssim), (o.loss.l1, o.loss.ssim));
    let (level, w) = view_schedule(&o, 0, window, 40);
    assert_eq!(level, 0, "an older keyframe stays at full resolution");
    assert!((w.depth - o.loss.depth * 0.9f32.powi(40)).abs() < 1e-9);
}

/// With `optim.exposure` on, keyframes whose images were darkened learn a darkening
/// correction and the others do not; evaluation renders use each keyframe's own, and a frame
/// between two keyframes gets their mean.
#[test]
fn keyframes_learn_the_exposure_of_darkened_images() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (ds, k, mut cfg) = sample(6);
    cfg.keyframe_threshold_px = 8.0;
    cfg.loop_closure.enabled = false;
    cfg.final_iterations = 0;
    cfg.optim.iterations_per_keyframe = 6;
    cfg.optim.exposure = ExposureModel::Affine;
    // Fast enough to move in a few dozen steps (the reference rate, 5e-4, needs hundreds).
    // Measured: gains 0.93–0.97 on the darkened keyframes, 1.03–1.06 on the others.
    cfg.optim.exposure_lr = 3e-2;
    let dark = |i: usize| i % 2 == 1;
    let mut p = Pipeline::new(ctx, k, cfg);
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let (mut rgb, depth) = half(&f.rgb, f.depth.as_ref().unwrap());
        if dark(i) {
            rgb.pixels_mut()
                .for_each(|px| px.0 = px.0.map(|v| (v as f32 * 0.75).round() as u8));
        }
        p.process(FrameInput {
            timestamp: f.timestamp,
            rgb,
            depth: Some(depth),
            full_rgb: None,
        })
        .unwrap();
    }
    let gain = |e: &Exposure| {
        let r = e.rows();
        (r[0][0] + r[1][1] + r[2][2]) / 3.0
    };
    let (mut darkened, mut plain) = (Vec::new(), Vec::new());
    for (view, info) in p.views.iter().zip(&p.keyframes) {
        assert!(matches!(view.exposure, Exposure::Affine(_)));
        if dark(info.frame) {
            darkened.push(gain(&view.exposure));
        } else {
            plain.push(gain(&view.exposure));
        }
    }
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    eprintln!("gains: darkened {darkened:?}, plain {plain:?}");
    assert!(
        !darkened.is_empty() && !plain.is_empty(),
        "keyframes of both kinds"
    );
    assert!(
        mean(&darkened) < mean(&plain) - 0.05,
        "darkened {darkened:?} vs plain {plain:?}"
    );
    // A frame between two keyframes gets their mean; a keyframe its own.
    let (a, b) = (&p.keyframes[0], &p.keyframes[1]);
    if b.frame > a.frame + 1 {
        let between = p.exposure_of_frame(a.frame + 1);
        let want = p.views[0].exposure.mean(&p.views[1].exposure);
        assert_eq!(between, want);
    }
    assert_eq!(p.exposure_of_frame(b.frame), p.views[1].exposure);
}
