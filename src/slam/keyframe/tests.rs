use std::time::Instant;

use super::*;
use crate::image::flow::tests::{crop, Texture};

#[test]
fn mean_displacement_of_known_shift() {
    let tex = Texture::new(6, 200.0, 150.0, 40.0);
    let a = tex.render(200, 150, [0.0, 0.0]);
    let b = tex.render(200, 150, [6.0, -8.0]);
    let m = mean_displacement(&a, &b, &FlowParams::default()).expect("tracked");
    assert!((m - 10.0).abs() < 0.1, "mean {m}");
    assert_eq!(
        mean_displacement(&a, &a, &FlowParams::default()).map(|m| m < 1e-3),
        Some(true)
    );
    let flat = GrayImage::filled(200, 150, 0.3);
    assert_eq!(mean_displacement(&a, &flat, &FlowParams::default()), None);
}

#[test]
fn keyframe_selector_triggers_at_threshold() {
    // 320 px wide: threshold 50 * 320/640 = 25 px. Step |(-7, -2)| = 7.28 px per frame, so
    // frames 3 (21.8 px) and 4 (29.1 px) after a keyframe straddle it: keyframes 0, 4, 8.
    let (w, h) = (320u32, 240u32);
    let big = Texture::new(7, 400.0, 280.0, 10.0).render(400, 280, [0.0, 0.0]);
    let step = [7.0f32, 2.0];
    let frame = |k: u32| crop(&big, 7 * k, 2 * k, w, h); // content moves by -k·step
    let mut sel = KeyframeSelector::default();
    assert_eq!(sel.threshold_for_width(w), 25.0);
    assert_eq!(sel.threshold_for_width(640), 50.0);
    let mut kfs = Vec::new();
    let mut last_kf = 0;
    for k in 0..10 {
        let img = frame(k);
        let t0 = Instant::now();
        let d = sel.observe(&img);
        eprintln!(
            "frame {k}: {:?} mean {:?} tracked {} ({:.1} ms)",
            d.reason,
            d.mean_displacement,
            d.tracked,
            t0.elapsed().as_secs_f64() * 1e3
        );
        if k == 0 {
            assert_eq!(d.reason, KeyframeReason::First);
        } else {
            let expect = (k - last_kf) as f32 * step[0].hypot(step[1]);
            let m = d.mean_displacement.expect("measured");
            assert!((m - expect).abs() < 0.2, "frame {k}: mean {m} vs {expect}");
            assert!(d.tracked >= 100, "frame {k}: tracked {}", d.tracked);
        }
        if d.is_keyframe {
            kfs.push(k);
            last_kf = k;
        }
    }
    assert_eq!(kfs, vec![0, 4, 8]);

    // Tracking failure is a keyframe, and a textureless keyframe makes the next one too.
    let flat = GrayImage::filled(w, h, 0.5);
    let d = sel.observe(&flat);
    assert!(d.is_keyframe);
    assert_eq!(d.reason, KeyframeReason::TrackingLost);
    assert_eq!(sel.observe(&flat).reason, KeyframeReason::FewCorners);
    let small = crop(&big, 0, 0, w / 2, h / 2);
    assert_eq!(sel.observe(&small).reason, KeyframeReason::SizeChanged);
    sel.reset();
    assert_eq!(sel.observe(&small).reason, KeyframeReason::First);
    let d = sel.observe(&small);
    assert_eq!(d.reason, KeyframeReason::BelowThreshold);
    assert!(!d.is_keyframe && d.mean_displacement.unwrap() < 1e-3);
}

#[test]
fn a_keyframe_marked_by_another_criterion_restarts_the_displacement() {
    let (w, h) = (320u32, 240u32);
    let big = Texture::new(7, 400.0, 280.0, 10.0).render(400, 280, [0.0, 0.0]);
    let frame = |k: u32| crop(&big, 7 * k, 2 * k, w, h);
    let mut sel = KeyframeSelector::default();
    assert!(sel.observe(&frame(0)).is_keyframe);
    // Frame 3 is 21.8 px from frame 0 (threshold 25 px): no keyframe by flow; marked, frame
    // 5 is measured from it (14.6 px) and is not one either, where from frame 0 it would be.
    assert!(!sel.observe(&frame(3)).is_keyframe);
    sel.mark_keyframe(&frame(3));
    let d = sel.observe(&frame(5));
    let m = d.mean_displacement.expect("measured");
    assert!(
        !d.is_keyframe && (m - 2.0 * 7.0f32.hypot(2.0)).abs() < 0.2,
        "mean {m}"
    );
}
