use std::time::{Duration, Instant};

use super::*;
use crate::dataset::{open, OpenOptions};
use crate::gpu::test_util::gpu;
use crate::slam::pipeline::prepare_frame;
use crate::slam::pipeline::PipelineConfig;

/// The embedded sample's first `n` frames at 80×60 (as the server prepares them), its camera
/// there, and a quick configuration: 10 steps per keyframe, a low flow threshold (several
/// keyframes in a few frames), no loop closure, no final adjustment, a quarter of the
/// primitives (DoG gain 2: lavapipe pays per primitive).
fn sample(n: usize) -> (Vec<FrameInput>, PinholeIntrinsics, PipelineConfig) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let opts = OpenOptions {
        limit: Some(n),
        ..Default::default()
    };
    let ds = open(&dir, &opts).unwrap();
    let k = ds.intrinsics().unwrap().scaled_to(80, 60);
    let frames = (0..ds.len())
        .map(|i| {
            let f = ds.frame(i).unwrap();
            prepare_frame(f.timestamp, f.rgb, f.depth, 80, 60)
        })
        .collect();
    let mut cfg = PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 10;
    cfg.keyframe_threshold_px = 15.0;
    cfg.loop_closure.enabled = false;
    cfg.final_iterations = 0;
    cfg.expand.dog.gain = 2.0;
    (frames, k, cfg)
}

fn copy(f: &FrameInput) -> FrameInput {
    FrameInput {
        timestamp: f.timestamp,
        rgb: f.rgb.clone(),
        depth: f.depth.clone(),
        full_rgb: f.full_rgb.clone(),
    }
}

/// With a mapper that keeps up (each frame waits for it here), mapping behind tracking gives
/// the in-line pipeline's keyframes, poses and map exactly: the split moved work between
/// threads, not the method.
#[test]
fn a_mapper_that_keeps_up_gives_the_inline_result() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (frames, k, cfg) = sample(14);
    let mut inline = Pipeline::new(ctx.clone(), k, cfg.clone());
    for f in &frames {
        inline.process(copy(f)).unwrap();
    }
    let mut live = LivePipeline::start(Pipeline::new(ctx, k, cfg), LiveConfig::default(), false)
        .unwrap_or_else(|s| panic!("{}", s.why));
    let mut revised = 0;
    for f in &frames {
        let out = live.process(copy(f)).unwrap();
        revised += out.updates.len();
        revised += live.wait_until_mapped().unwrap().len();
        assert_eq!(live.mapping_lag(), 0);
    }
    let keyframes = inline.keyframe_poses().len();
    assert!(
        keyframes >= 3,
        "{keyframes} keyframes: lower the flow threshold"
    );
    assert_eq!(revised, keyframes, "one revision per keyframe mapped");
    let (p, late, error) = live.finish();
    assert!(late.is_empty() && error.is_none());
    assert_eq!(p.frames().len(), inline.frames().len());
    for (a, b) in p.frames().iter().zip(inline.frames()) {
        assert_eq!(
            (a.index, a.keyframe, a.tracking),
            (b.index, b.keyframe, b.tracking)
        );
        let d = (a.t_cw.inverse().translation - b.t_cw.inverse().translation).length();
        assert!(d < 1e-9, "frame {}: {d} m apart", a.index);
    }
    assert_eq!(p.map().len(), inline.map().len());
}

/// While the mapper is busy (its pipeline held here), every frame is still answered at
/// once, in order; with `skip_keyframes` a keyframe tracking wants meanwhile is held (a newer
/// one replaces it, counted) and goes to mapping as soon as mapping has room: it and the
/// frames tracked against it are then anchored at it. The revision of the first keyframe
/// arrives and the frames anchored at it follow.
#[test]
fn frames_are_answered_while_mapping_is_busy() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    // Frames answered while the mapper is held, then one more after it.
    let n = 14;
    let (frames, k, cfg) = sample(n + 1);
    let live_cfg = LiveConfig {
        max_pending: 1,
        overload: Overload::SkipKeyframes,
        max_held: 1,
    };
    let mut live = LivePipeline::start(Pipeline::new(ctx, k, cfg), live_cfg, false)
        .unwrap_or_else(|s| panic!("{}", s.why));
    let shared = live.shared.clone();
    let busy = shared.lock().unwrap();
    let mut held = Vec::new();
    for (i, f) in frames[..n].iter().enumerate() {
        let t0 = Instant::now();
        let out = live.process(copy(f)).unwrap();
        assert_eq!(out.frame.index, i);
        assert!(
            out.updates.is_empty(),
            "nothing is mapped while the map is held"
        );
        assert_eq!(out.mapping_lag, 1);
        assert_eq!(out.frame.keyframe, i == 0);
        assert!(t0.elapsed() < Duration::from_secs(20));
        if out.keyframe_skipped {
            held.push(i);
        }
        // Frames stay anchored at the keyframe mapping has.
        assert_eq!(live.anchor_frame(i), Some(0));
    }
    assert!(
        held.len() >= 2,
        "the flow test wanted {held:?} in {n} frames"
    );
    // Every held keyframe but the newest was replaced.
    assert_eq!(live.keyframes_skipped(), held.len() - 1);
    assert_eq!(live.keyframes(), 1);
    let before: Vec<Se3> = live.frames().iter().map(|f| f.t_cw).collect();
    drop(busy);
    drop(shared);
    let updates = live.wait_until_mapped().unwrap();
    assert_eq!(updates.len(), 1);
    assert_eq!(updates[0].mapped_frame, 0);
    // The first keyframe is the world frame: its pose stays, and so do its frames'.
    assert_eq!(live.frames()[0].t_cw, before[0]);
    // Mapping has room again: the newest held frame becomes the next keyframe, with the
    // frames since anchored at it, at the poses they had.
    let h = *held.last().unwrap();
    let out = live.process(copy(&frames[n])).unwrap();
    assert!(!out.frame.keyframe);
    assert_eq!(out.keyframes_from_held, [h]);
    assert_eq!(live.keyframes(), 2);
    assert_eq!(live.keyframe_poses()[1].0, h);
    for i in 0..=n {
        let anchor = if i < h { 0 } else { h };
        assert_eq!(live.anchor_frame(i), Some(anchor), "frame {i}");
    }
    for (f, b) in live.frames().iter().zip(&before) {
        assert!((f.t_cw.translation - b.translation).length() < 1e-12);
    }
    assert!(live.frames()[h].keyframe);
    let (p, _, error) = live.finish();
    assert!(error.is_none());
    assert_eq!(p.frames().len(), n + 1);
    // The last frame, if held in turn, is mapped at the end.
    assert_eq!(
        p.keyframe_poses().len(),
        2 + usize::from(out.keyframe_skipped)
    );
    assert_eq!(p.keyframe_poses()[1].0, h);
}

/// Under `skip_keyframes` with room for several held keyframes, the ones wanted while the
/// mapper is busy wait in order (past `max_held` the newest held is replaced), go to mapping
/// oldest first as it has room, and the rest are mapped at the end: nothing is answered late
/// and the burst is not thinned to one.
#[test]
fn held_keyframes_are_mapped_in_order() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let n = 16;
    let (frames, k, mut cfg) = sample(n + 1);
    // A keyframe every few frames.
    cfg.keyframe_threshold_px = 5.0;
    let max_held = 3;
    let live_cfg = LiveConfig {
        max_pending: 1,
        overload: Overload::SkipKeyframes,
        max_held,
    };
    let mut live = LivePipeline::start(Pipeline::new(ctx, k, cfg), live_cfg, false)
        .unwrap_or_else(|s| panic!("{}", s.why));
    let shared = live.shared.clone();
    let busy = shared.lock().unwrap();
    let mut wanted = Vec::new();
    for (i, f) in frames[..n].iter().enumerate() {
        let out = live.process(copy(f)).unwrap();
        if out.keyframe_skipped {
            wanted.push(i);
        }
        assert_eq!(out.keyframes_held, wanted.len().min(max_held));
        assert_eq!(out.mapping_lag, 1);
    }
    assert!(
        wanted.len() > max_held,
        "the flow test wanted {wanted:?} in {n} frames: lower its threshold"
    );
    assert_eq!(live.keyframes_skipped(), wanted.len() - max_held);
    // The oldest held stay; the newest slot took each newer one.
    let kept = [wanted[0], wanted[1], *wanted.last().unwrap()];
    drop(busy);
    drop(shared);
    live.wait_until_mapped().unwrap();
    // Room for one: the oldest held goes to mapping; frames since are anchored at it.
    let out = live.process(copy(&frames[n])).unwrap();
    assert_eq!(out.keyframes_from_held, [kept[0]]);
    assert_eq!(live.keyframes(), 2);
    assert_eq!(live.keyframe_poses()[1].0, kept[0]);
    assert_eq!(
        out.keyframes_held,
        max_held - 1 + usize::from(out.keyframe_skipped)
    );
    for i in 0..=n {
        let anchor = if i < kept[0] { 0 } else { kept[0] };
        assert_eq!(live.anchor_frame(i), Some(anchor), "frame {i}");
    }
    let (p, _, error) = live.finish();
    assert!(error.is_none(), "{error:?}");
    let mut expected = vec![0];
    expected.extend(kept);
    if out.keyframe_skipped {
        expected.push(n);
    }
    let made: Vec<usize> = p.keyframe_poses().iter().map(|k| k.0).collect();
    assert_eq!(made, expected);
    for f in p.frames() {
        assert_eq!(f.keyframe, expected.contains(&f.index), "frame {}", f.index);
    }
}

/// Under `block`, the keyframe past `max_pending` waits for the mapper (back-pressure),
/// and no more than `max_pending` keyframes are ever waiting.
#[test]
fn block_waits_for_the_mapper_past_the_limit() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (frames, k, cfg) = sample(10);
    let live_cfg = LiveConfig {
        max_pending: 1,
        overload: Overload::Block,
        ..Default::default()
    };
    let mut live = LivePipeline::start(Pipeline::new(ctx, k, cfg), live_cfg, false)
        .unwrap_or_else(|s| panic!("{}", s.why));
    let shared = live.shared.clone();
    let (held_tx, held_rx) = mpsc::channel();
    let holder = std::thread::spawn(move || {
        let _busy = shared.lock().unwrap();
        held_tx.send(()).unwrap();
        std::thread::sleep(Duration::from_millis(600));
    });
    held_rx.recv().unwrap();
    let mut waited = Duration::ZERO;
    let mut keyframes = 0;
    for f in &frames {
        let t0 = Instant::now();
        let out = live.process(copy(f)).unwrap();
        keyframes += usize::from(out.frame.keyframe);
        if keyframes == 2 && out.frame.keyframe {
            waited = t0.elapsed();
        }
        assert!(out.mapping_lag <= 1);
        assert!(!out.keyframe_skipped);
    }
    holder.join().unwrap();
    assert!(keyframes >= 2, "{keyframes} keyframes");
    assert!(waited > Duration::from_millis(300), "waited {waited:?}");
    let (p, _, error) = live.finish();
    assert!(error.is_none());
    assert_eq!(p.keyframe_poses().len(), keyframes);
}

/// One device shared as a server shares it (turns across sessions): a session that only
/// tracks keeps answering while another session's mapper works through a long keyframe, and
/// that mapper's slices gave way to its tracking (they waited).
#[test]
fn a_tracking_session_keeps_answering_beside_a_mapping_one() {
    if gpu(&Default::default()).is_none() {
        return;
    }
    // A device of their own, with the server's turns (test contexts share none).
    let ctx = crate::gpu::GpuContext::new(&Default::default()).unwrap();
    let (frames, k, cfg) = sample(12);
    let mut heavy_cfg = cfg.clone();
    heavy_cfg.optim.iterations_per_keyframe = 100_000;
    let mut heavy = Pipeline::new(ctx.clone(), k, heavy_cfg);
    let cut = crate::slam::cut::CutShort::default();
    heavy.share_cut(cut.clone());
    let mut heavy = LivePipeline::start(heavy, LiveConfig::default(), false)
        .unwrap_or_else(|s| panic!("{}", s.why));
    heavy.process(copy(&frames[0])).unwrap();
    // Tracking only: after frame 0, no frame moves far enough to be a keyframe.
    let mut light_cfg = cfg;
    light_cfg.keyframe_threshold_px = 1e6;
    light_cfg.coverage_keyframes = None;
    let mut light = LivePipeline::start(
        Pipeline::new(ctx, k, light_cfg),
        LiveConfig::default(),
        false,
    )
    .unwrap_or_else(|s| panic!("{}", s.why));
    let t0 = Instant::now();
    for (i, f) in frames.iter().enumerate() {
        let out = light.process(copy(f)).unwrap();
        assert_eq!((out.frame.index, out.frame.keyframe), (i, i == 0));
    }
    let took = t0.elapsed();
    assert_eq!(heavy.mapping_lag(), 1, "the long keyframe is still mapping");
    cut.cut();
    let (heavy, _, error) = heavy.finish();
    assert!(error.is_none(), "{error:?}");
    let stages = heavy.stage_times();
    eprintln!(
        "{} frames tracked in {took:?} beside a mapper that held the device {:.0} ms and waited {:.0} ms",
        frames.len(),
        stages.mapping_device_ms,
        stages.mapping_wait_ms
    );
    assert!(stages.mapping_wait_ms > 0.0, "{stages:?}");
    let (light, _, error) = light.finish();
    assert!(error.is_none());
    assert_eq!(light.frames().len(), frames.len());
}

/// Sessions the split cannot serve say why, and give the pipeline back.
#[test]
fn pipelines_tracking_against_the_map_stay_inline() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let (_, k, mut cfg) = sample(1);
    cfg.tracking_reference = TrackingReference::Model;
    let p = Pipeline::new(ctx, k, cfg);
    let Err(inline) = LivePipeline::start(p, LiveConfig::default(), false) else {
        panic!("a pipeline tracking against the map cannot run its mapping behind");
    };
    assert!(inline.why.contains("map"), "{}", inline.why);
    assert_eq!(inline.pipeline.received(), 0);
}
