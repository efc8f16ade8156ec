use std::sync::Arc;

use super::*;
use crate::dataset::{open_sequence, Dataset, OpenOptions};
use crate::gpu::test_util::gpu;
use crate::prior::reference::{DatasetReference, ReferenceParams, ReferencePrior};
use crate::slam::pipeline::{prepare_frame, PipelineConfig};

/// The working size (as the monocular pipeline's tests).
const SIZE: (u32, u32) = (80, 60);

/// The embedded sample's first `n` frames prepared at [`SIZE`], and the dataset (the
/// reference prior reads its depth and poses).
fn sample(n: usize) -> (Arc<dyn Dataset + Send + Sync>, Vec<FrameInput>) {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let opts = OpenOptions {
        limit: Some(n),
        ..Default::default()
    };
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(open_sequence(&dir, &opts).unwrap());
    let frames = (0..ds.len())
        .map(|i| {
            let f = ds.frame(i).unwrap();
            prepare_frame(f.timestamp, f.rgb, None, SIZE.0, SIZE.1)
        })
        .collect();
    (ds, frames)
}

/// Windows of 3 keyframes, a low flow threshold (several windows in 14 frames), few steps, no
/// loop closure, no final adjustment, a quarter of the primitives.
fn quick() -> PipelineConfig {
    let mut cfg = PipelineConfig {
        window: 3,
        keyframe_threshold_px: 4.0,
        final_iterations: 0,
        ..Default::default()
    };
    cfg.optim.iterations_per_keyframe = 2;
    cfg.loop_closure.enabled = false;
    cfg.expand.dog.gain = 2.0;
    cfg
}

/// A monocular pipeline with an exact reference prior (each window at its own scale).
fn pipeline(ds: &Arc<dyn Dataset + Send + Sync>, cfg: PipelineConfig) -> Option<Pipeline> {
    let ctx = gpu(&Default::default())?;
    let params = ReferenceParams {
        trans: 0.0,
        rot_deg: 0.0,
        depth: 0.0,
        seed: 3,
        ..Default::default()
    };
    let source = Box::new(DatasetReference::new(ds.clone()).unwrap());
    let prior = Box::new(ReferencePrior::new(source, params));
    Some(Pipeline::monocular(ctx, SIZE.0, SIZE.1, cfg, prior))
}

fn copy(f: &FrameInput) -> FrameInput {
    FrameInput {
        timestamp: f.timestamp,
        rgb: f.rgb.clone(),
        depth: None,
        full_rgb: f.full_rgb.clone(),
    }
}

/// Inline, the same frames: the pipeline after `finish`.
fn inline(ds: &Arc<dyn Dataset + Send + Sync>, frames: &[FrameInput]) -> Option<Pipeline> {
    let mut p = pipeline(ds, quick())?;
    for f in frames {
        p.process(copy(f)).unwrap();
    }
    p.finish().unwrap();
    Some(p)
}

/// The two pipelines resolved the same frames at the same poses, with the same keyframes.
fn assert_same(a: &Pipeline, b: &Pipeline) {
    assert_eq!(a.frames().len(), b.frames().len());
    for (x, y) in a.frames().iter().zip(b.frames()) {
        assert_eq!(
            (x.index, x.keyframe, x.tracking),
            (y.index, y.keyframe, y.tracking)
        );
        let d = (x.t_cw.inverse().translation - y.t_cw.inverse().translation).length();
        assert!(d < 1e-9, "frame {}: {d} apart", x.index);
    }
    assert_eq!(a.keyframe_poses().len(), b.keyframe_poses().len());
    assert_eq!(a.map().len(), b.map().len());
}

/// With a mapper that keeps up (each frame waits for it here), a monocular session behind
/// tracking resolves the in-line pipeline's frames, keyframes and map exactly; one revision
/// arrives per keyframe resolved; answers after a resolved window are aligned against its
/// newest keyframe, and equal the resolved pose when every keyframe so far is resolved.
#[test]
fn a_monocular_mapper_that_keeps_up_gives_the_inline_result() {
    let (ds, frames) = sample(14);
    let Some(expected) = inline(&ds, &frames) else {
        return;
    };
    let p = pipeline(&ds, quick()).unwrap();
    let mut live = match crate::slam::live::start(p, LiveConfig::default(), false, None) {
        Ok(l) => l,
        Err(s) => panic!("{}", s.why),
    };
    let mut revised = Vec::new();
    let mut at_once = 0;
    for f in &frames {
        let out = live.process(copy(f)).unwrap();
        assert!(out.updates.is_empty(), "each frame waited for the mapper");
        revised.extend(live.wait_until_mapped().unwrap());
        let a = out.frame;
        if a.tracking == TrackingSource::Keyframe {
            // The mapper tracked it at once: with the very pose it was answered with.
            let r = live.frames()[a.index];
            assert_eq!(r.tracking, TrackingSource::Keyframe);
            let d = (a.t_cw.inverse().translation - r.t_cw.inverse().translation).length();
            assert!(d < 1e-9, "frame {}: answered {d} from resolved", a.index);
            at_once += 1;
        }
    }
    assert!(at_once >= 1, "no frame tracked at once");
    let kfs = live.keyframe_poses();
    assert!(
        kfs.len() >= 6,
        "{} keyframes resolved: two windows",
        kfs.len()
    );
    let mapped: Vec<usize> = revised.iter().map(|u| u.mapped_frame).collect();
    assert_eq!(mapped, kfs.iter().map(|k| k.0).collect::<Vec<_>>());
    let (mut p, late, error) = live.finish();
    assert!(late.is_empty() && error.is_none(), "{error:?}");
    p.finish().unwrap();
    assert_same(&p, &expected);
}

/// While the mapper is busy (its pipeline held here), every frame is still answered at once
/// and in order, provisionally, against the newest resolved keyframe (closer to where its
/// window puts it than the last resolved pose); keyframes queue up to `max_pending +
/// max_held`, and one wanted beyond that is answered as a frame and counted. Released, the
/// mapper resolves every frame.
#[test]
fn monocular_frames_are_answered_while_mapping_is_busy() {
    let (ds, frames) = sample(14);
    let Some(p) = pipeline(&ds, quick()) else {
        return;
    };
    let cfg = LiveConfig {
        max_pending: 1,
        overload: Overload::SkipKeyframes,
        max_held: 1,
    };
    let mut live = LiveMonocular::start(p, cfg, false, None);
    // Up to the first resolved window.
    let mut next = 0;
    while live.keyframe_poses().is_empty() {
        live.process(copy(&frames[next])).unwrap();
        live.wait_until_mapped().unwrap();
        next += 1;
    }
    let last_resolved = live.frames().last().unwrap().t_cw;
    let shared = live.shared.clone();
    let busy = shared.lock().unwrap();
    let t0 = std::time::Instant::now();
    let mut answers = Vec::new();
    for f in &frames[next..] {
        let out = live.process(copy(f)).unwrap();
        assert!(out.updates.is_empty());
        answers.push(out);
    }
    let took = t0.elapsed();
    let n = answers.len();
    assert!(n >= 4, "{n} frames after the first window");
    let mut made = false;
    for (i, a) in answers.iter().enumerate() {
        assert_eq!(a.frame.index, next + i, "answers in order");
        // Tracked as the mapper will until the next keyframe, provisional after it.
        made |= a.frame.keyframe;
        let expected = if made {
            [TrackingSource::Pending; 2]
        } else {
            [TrackingSource::Keyframe, TrackingSource::Lost]
        };
        assert!(expected.contains(&a.frame.tracking), "{:?}", a.frame);
    }
    let skipped = answers.iter().filter(|a| a.keyframe_skipped).count();
    let queued = answers.iter().filter(|a| a.frame.keyframe).count();
    assert!(skipped >= 1, "no keyframe skipped: {queued} queued");
    assert_eq!(queued, 2, "max_pending + max_held keyframes queue");
    assert_eq!(live.keyframes_skipped(), skipped);
    assert!(answers.last().unwrap().mapping_lag >= 2);
    eprintln!("{n} frames answered in {took:?} while the mapper was held");
    drop(busy);
    drop(shared);
    let (mut p, _, error) = live.finish();
    assert!(error.is_none(), "{error:?}");
    p.finish().unwrap();
    assert_eq!(p.frames().len(), frames.len(), "every frame resolved");
    // Provisional answers beat repeating the last resolved pose.
    let centre = |t: &Se3| t.inverse().translation;
    let (mut provisional, mut repeated) = (0.0, 0.0);
    for a in &answers {
        let r = centre(&p.frames()[a.frame.index].t_cw);
        provisional += (centre(&a.frame.t_cw) - r).length();
        repeated += (centre(&last_resolved) - r).length();
    }
    assert!(
        provisional < 0.5 * repeated,
        "provisional {provisional} vs repeated {repeated}"
    );
}

/// A frame of another size is refused at once and changes nothing.
#[test]
fn a_monocular_frame_of_the_wrong_size_is_refused() {
    let (ds, frames) = sample(3);
    let Some(p) = pipeline(&ds, quick()) else {
        return;
    };
    let mut live = LiveMonocular::start(p, LiveConfig::default(), false, None);
    live.process(copy(&frames[0])).unwrap();
    let wrong = prepare_frame(0.5, frames[1].rgb.clone(), None, 40, 30);
    let e = live.process(wrong).unwrap_err();
    assert!(
        matches!(e, PipelineError::WrongSize { index: 1, .. }),
        "{e}"
    );
    let out = live.process(copy(&frames[1])).unwrap();
    assert_eq!(out.frame.index, 1);
    let (p, _, error) = live.finish();
    assert!(error.is_none());
    assert_eq!(p.received(), 2);
}
