use super::*;
use crate::prior::runtime::Dim;
use ::image::Rgb;
use std::path::PathBuf;

/// A tiny VGGT-contract model built by `scripts/make_test_vggt.py ARGS` into `dir`.
fn tiny_model(dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
    crate::prior::test_models::build("make_test_vggt.py", dir, name, args)
}

fn solid(w: u32, h: u32, c: [u8; 3]) -> RgbImage {
    RgbImage::from_pixel(w, h, Rgb(c))
}

#[test]
fn preprocessing_sizes_and_crop_follow_vggt() {
    // 120 * 518/160 / 14 = 27.75 -> 28 patches.
    let p = Preprocess::new(160, 120).unwrap();
    assert_eq!(
        (p.width, p.height, p.resized_height, p.crop_top),
        (518, 392, 392, 0)
    );
    let p = Preprocess::new(640, 480).unwrap();
    assert_eq!((p.width, p.height, p.crop_top), (518, 392, 0));
    // Tall: 160 * 518/120 / 14 = 49.33 -> 686 rows, centre 518 kept from row 84.
    let p = Preprocess::new(120, 160).unwrap();
    assert_eq!(
        (p.width, p.height, p.resized_height, p.crop_top),
        (518, 518, 686, 84)
    );
    // Square: exactly 518, no crop.
    let p = Preprocess::new(300, 300).unwrap();
    assert_eq!((p.height, p.resized_height, p.crop_top), (518, 518, 0));
    // Python's round takes ties to even: 35 * 518/518 / 14 = 2.5 -> 2 patches, not 3.
    let p = Preprocess::new(518, 35).unwrap();
    assert_eq!(p.resized_height, 28);
    assert!(Preprocess::new(5000, 2).is_err());
    assert!(Preprocess::new(0, 10).is_err());

    // The crop maps back: the model's rows [0, 518] are the frame's [84, 602] / (686/160).
    let p = Preprocess::new(120, 160).unwrap();
    let (u, v) = p.frame_to_model(60.0, 80.0);
    assert!((u - 259.0).abs() < 1e-9 && (v - 259.0).abs() < 1e-9);
    let k = PinholeIntrinsics::new(500.0, 500.0, 259.0, 259.0, 518, 518);
    let k0 = p.intrinsics_to_frame(&k);
    assert!((k0.cx - 60.0).abs() < 1e-9 && (k0.cy - 80.0).abs() < 1e-9);
    assert!((k0.fx - 500.0 * 120.0 / 518.0).abs() < 1e-9);
    assert!((k0.fy - 500.0 * 160.0 / 686.0).abs() < 1e-9);
    assert_eq!((k0.width, k0.height), (120, 160));

    // Layout [S, 3, H, W] in [0, 1].
    let a = solid(160, 120, [255, 0, 51]);
    let b = solid(160, 120, [0, 102, 0]);
    let p = Preprocess::new(160, 120).unwrap();
    let x = p.images(&[&a, &b]);
    let plane = 518 * 392;
    assert_eq!(x.len(), 2 * 3 * plane);
    assert_eq!((x[0], x[plane], x[2 * plane + 7]), (1.0, 0.0, 0.2));
    assert_eq!((x[3 * plane + 5], x[4 * plane + 9]), (0.0, 0.4));
}

#[test]
fn pose_encoding_decodes_like_vggt() {
    let fy = 196.0 / 0.45f64.tan();
    let fx = 259.0 / 0.6f64.tan();
    let (e, k) =
        decode_pose_encoding(&[0.5, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0, 0.9, 1.2], 518, 392).unwrap();
    assert!(
        (k.fy - fy).abs() < 1e-4 && (k.fx - fx).abs() < 1e-4,
        "{k:?}"
    );
    // Upstream's (W/2, H/2) has pixel centres at integers; here they are at +0.5.
    assert_eq!((k.cx, k.cy, k.width, k.height), (259.5, 196.5, 518, 392));
    assert!(e.angle() < 1e-12);
    assert!((e.translation - DVec3::new(0.5, -1.0, 2.0)).length() < 1e-12);
    // At the 160x120 frame: fy maps by 120/392, fx by 160/518, and so does the centre: half a
    // model pixel right of and below the frame's centre.
    let k0 = Preprocess::new(160, 120).unwrap().intrinsics_to_frame(&k);
    assert!((k0.fy - fy * 120.0 / 392.0).abs() < 1e-4);
    assert!((k0.fy - 60.0 / 0.45f64.tan()).abs() < 1e-4);
    assert!((k0.fx - 80.0 / 0.6f64.tan()).abs() < 1e-4);
    assert!((k0.cx - 259.5 * 160.0 / 518.0).abs() < 1e-9);
    assert!((k0.cy - 196.5 * 120.0 / 392.0).abs() < 1e-9);

    // A ReLU's 0 and an impossible 4 rad are clamped to lenses that exist, not refused.
    let (_, k) =
        decode_pose_encoding(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 4.0], 518, 392).unwrap();
    assert!((k.fy - 196.0 / (FOV_MIN / 2.0).tan()).abs() < 1e-6, "{k:?}");
    assert!((k.fx - 259.0 / (FOV_MAX / 2.0).tan()).abs() < 1e-6, "{k:?}");
    assert!(k.fx.is_finite() && k.fx > 0.0 && k.fy.is_finite());

    // A rotation, given unnormalised (VGGT's quat_to_mat normalises with 2/|q|²): XYZW order.
    let (i, j, kk, r) = (0.2, -0.4, 0.6, 1.8);
    let (t, _) = decode_pose_encoding(
        &[
            0.0, 0.0, 0.0, i as f32, j as f32, kk as f32, r as f32, 1.0, 1.0,
        ],
        518,
        518,
    )
    .unwrap();
    let s = 2.0 / (i * i + j * j + kk * kk + r * r);
    let want = [
        [
            1.0 - s * (j * j + kk * kk),
            s * (i * j - kk * r),
            s * (i * kk + j * r),
        ],
        [
            s * (i * j + kk * r),
            1.0 - s * (i * i + kk * kk),
            s * (j * kk - i * r),
        ],
        [
            s * (i * kk - j * r),
            s * (j * kk + i * r),
            1.0 - s * (i * i + j * j),
        ],
    ];
    let m = t.rotation_matrix();
    for (row, want_row) in want.iter().enumerate() {
        for (col, w) in want_row.iter().enumerate() {
            assert!((m.col(col)[row] - w).abs() < 1e-6, "R[{row}][{col}]");
        }
    }
    assert!(decode_pose_encoding(&[0.0; 9], 518, 518).is_err());
    assert!(decode_pose_encoding(&[0.0; 7], 518, 518).is_err());
    assert!(decode_pose_encoding(&[f32::NAN, 0., 0., 0., 0., 0., 1., 1., 1.], 518, 518).is_err());
    assert!(decode_pose_encoding(&[0., 0., 0., 0., 0., 0., 1., f32::NAN, 1.], 518, 518).is_err());
}

#[test]
fn resampling_drops_pixels_outside_the_crop_and_invalid_depth() {
    let p = Preprocess::new(120, 160).unwrap();
    let n = (p.width * p.height) as usize;
    let mut depth = vec![2.0f32; n];
    let conf = vec![3.0f32; n];
    // Invalid model columns: the valid neighbours beside them still give the value.
    for y in 0..p.height as usize {
        depth[y * 518 + 100] = f32::NAN;
        depth[y * 518 + 300] = -1.0;
    }
    let (d, c) = p.to_frame(&depth, &conf);
    for y in 0..160u32 {
        let inside = (20..140).contains(&y);
        for x in 0..120u32 {
            let i = (y * 120 + x) as usize;
            if inside {
                assert_eq!((d.data[i], c[i]), (2.0, 3.0), "({x}, {y})");
            } else {
                assert_eq!((d.data[i], c[i]), (0.0, 0.0), "({x}, {y})");
            }
        }
    }
    let all_bad = vec![0.0f32; n];
    let (d, c) = p.to_frame(&all_bad, &conf);
    assert!(d.data.iter().all(|&z| z == 0.0) && c.iter().all(|&v| v == 0.0));
}

#[test]
fn signature_check_names_the_problem() {
    let t = |name: &str, dims: &[i64]| TensorInfo {
        name: name.into(),
        element: "f32".into(),
        dims: dims
            .iter()
            .map(|&d| {
                if d < 0 {
                    Dim::Dynamic("S".into())
                } else {
                    Dim::Fixed(d)
                }
            })
            .collect(),
    };
    let outs = vec![
        t("pose_enc", &[1, -1, 9]),
        t("depth", &[1, -1, -1, -1, 1]),
        t("depth_conf", &[1, -1, -1, -1]),
        t("world_points", &[1, -1, -1, -1, 3]),
    ];
    assert_eq!(
        check_signature(&[t("images", &[1, -1, 3, -1, -1])], &outs),
        Ok(5)
    );
    assert_eq!(
        check_signature(&[t("images", &[-1, 3, -1, -1])], &outs),
        Ok(4)
    );
    assert!(check_signature(&[t("images", &[-1, 3, -1])], &outs)
        .unwrap_err()
        .contains("[S, 3, H, W] or [1, S, 3, H, W]"));
    assert!(check_signature(&[t("images", &[2, -1, 3, -1, -1])], &outs).is_err());
    assert!(check_signature(&[t("images", &[-1, 1, -1, -1])], &outs).is_err());
    assert!(check_signature(&[t("pixels", &[-1, 3, -1, -1])], &outs)
        .unwrap_err()
        .contains("no input `images`"));
    let mut half = t("images", &[-1, 3, -1, -1]);
    half.element = "f16".into();
    assert!(check_signature(&[half], &outs).unwrap_err().contains("f16"));
    let mut wrong = outs.clone();
    wrong[2] = t("depth_conf", &[1, -1, -1, -1, 1]);
    assert!(check_signature(&[t("images", &[-1, 3, -1, -1])], &wrong)
        .unwrap_err()
        .contains("`depth_conf` must be"));
}

/// Three solid frames through a tiny model: depth 1 + R, confidence 1 + 2G, the fixed fields
/// of view, and each frame's extrinsic from its mean colour m: T = (m, 0, 0), quaternion
/// XYZW (0.5 m, 0, 0, 1). The rotations differ, so the composition E_i · E_0⁻¹ is checked.
fn check_end_to_end(model: Arc<VggtModel>) {
    let colours = [[200u8, 50, 10], [30, 120, 250], [100, 100, 100]];
    let frames: Vec<RgbImage> = colours.iter().map(|&c| solid(160, 120, c)).collect();
    let inputs: Vec<PriorInput<'_>> = frames
        .iter()
        .enumerate()
        .map(|(i, rgb)| PriorInput {
            frame: i,
            timestamp: i as f64,
            rgb,
            depth: None,
            full_rgb: None,
            intrinsics: None,
            pose_guess: None,
        })
        .collect();
    let mut prior = VggtPrior::new(model);
    assert_eq!(prior.name(), "vggt");
    let out = prior.predict(&inputs).unwrap();
    assert_eq!(out.len(), 3);
    let mean = |c: [u8; 3]| c.iter().map(|&v| v as f64 / 255.0).sum::<f64>() / 3.0;
    for (f, c) in out.iter().zip(colours) {
        assert_eq!((f.depth.width, f.depth.height), (160, 120));
        assert_eq!(f.confidence.len(), 160 * 120);
        let want_d = 1.0 + c[0] as f32 / 255.0;
        let want_c = 1.0 + 2.0 * c[1] as f32 / 255.0;
        assert!(
            f.depth.data.iter().all(|z| (z - want_d).abs() < 1e-5),
            "{c:?}"
        );
        assert!(
            f.confidence.iter().all(|v| (v - want_c).abs() < 1e-5),
            "{c:?}"
        );
        let k = f.intrinsics;
        assert_eq!((k.width, k.height), (160, 120));
        assert!((k.fy - (392.0 / 2.0) / 0.45f64.tan() * 120.0 / 392.0).abs() < 1e-4);
        assert!((k.fx - (518.0 / 2.0) / 0.6f64.tan() * 160.0 / 518.0).abs() < 1e-4);
        assert!((k.cx - 259.5 * 160.0 / 518.0).abs() < 1e-9);
        assert!((k.cy - 196.5 * 120.0 / 392.0).abs() < 1e-9);
        let extrinsic = |c: [u8; 3]| {
            let m = mean(c);
            Se3::new(
                DQuat::from_xyzw(0.5 * m, 0.0, 0.0, 1.0).normalize(),
                DVec3::new(m, 0.0, 0.0),
            )
        };
        let want = extrinsic(c) * extrinsic(colours[0]).inverse();
        let p = glam::DVec3::new(0.3, -0.2, 2.0);
        let err = (f.t_cw.transform_point(p) - want.transform_point(p)).length();
        assert!(err < 1e-5, "{c:?}: {:?} vs {want:?} ({err})", f.t_cw);
    }
    // The window's frames are rotated against each other (by ~5° and ~9°), as real ones are.
    assert!(out[1].t_cw.angle() > 0.05 && out[2].t_cw.angle() > 0.05);
    assert!(out[0].t_cw.translation.length() < 1e-12 && out[0].t_cw.angle() < 1e-12);
}

#[test]
fn tiny_models_of_rank_4_and_5_run_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    for rank in ["5", "4"] {
        let Some(path) = tiny_model(dir.path(), &format!("r{rank}.onnx"), &["--rank", rank]) else {
            return;
        };
        let model = VggtModel::load(&path, ExecutionProvider::Cpu).unwrap();
        assert_eq!(model.input_rank().to_string(), rank);
        check_end_to_end(Arc::new(model));
    }
}

/// With originals beside the working frames, the model sees the originals (a red 320×240
/// frame: depth 1 + R = 2, where the black working frame would give 1) and answers at the
/// working size, with the intrinsics that size has.
#[test]
fn the_prior_predicts_from_originals_and_answers_at_the_working_size() {
    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(dir.path(), "m.onnx", &["--static", "392", "518"]) else {
        return;
    };
    let model = Arc::new(VggtModel::load(&path, ExecutionProvider::Cpu).unwrap());
    let (small, full) = (solid(160, 120, [0, 0, 0]), solid(320, 240, [255, 0, 0]));
    let input = PriorInput {
        frame: 0,
        timestamp: 0.0,
        rgb: &small,
        full_rgb: Some(&full),
        depth: None,
        intrinsics: None,
        pose_guess: None,
    };
    let mut prior = VggtPrior::new(model.clone());
    assert!(prior.wants_full_resolution());
    let out = prior.predict(&[input, input]).unwrap();
    let direct = model.predict(&[&small]).unwrap();
    for f in &out {
        assert_eq!((f.depth.width, f.depth.height), (160, 120));
        assert!(f.depth.data.iter().all(|z| (z - 2.0).abs() < 1e-5));
        assert_eq!(f.confidence.len(), 160 * 120);
        let (k, want) = (f.intrinsics, direct[0].intrinsics);
        assert!(
            (k.fx - want.fx).abs() < 1e-9 && (k.cx - want.cx).abs() < 1e-9,
            "{k:?}"
        );
        assert!(
            (k.fy - want.fy).abs() < 1e-9 && (k.cy - want.cy).abs() < 1e-9,
            "{k:?}"
        );
    }
    assert!(direct[0].depth.data.iter().all(|z| (z - 1.0).abs() < 1e-5));
}

#[test]
fn tall_frames_are_cropped_and_mapped_back() {
    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(dir.path(), "m.onnx", &[]) else {
        return;
    };
    // Red ramps down the rows, green across the columns: depth follows y, confidence x.
    let (w, h) = (120u32, 160u32);
    let ramp = |v: u32, n: u32| (v as f64 * 255.0 / (n - 1) as f64).round() as u8;
    let img = RgbImage::from_fn(w, h, |x, y| Rgb([ramp(y, h), ramp(x, w), 0]));
    let model = Arc::new(VggtModel::load(&path, ExecutionProvider::Cpu).unwrap());
    let out = model.predict(&[&img, &img]).unwrap();
    let f = &out[1];
    assert!(f.t_cw.translation.length() < 1e-6);
    let (cx, cy) = (259.5 * 120.0 / 518.0, (259.5 + 84.0) * 160.0 / 686.0);
    assert!((f.intrinsics.cx - cx).abs() < 1e-9 && (f.intrinsics.cy - cy).abs() < 1e-9);
    let mut inside = 0;
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let (d, c) = (f.depth.data[i], f.confidence[i]);
            if (20..140).contains(&y) {
                inside += 1;
                let want_d = 1.0 + ramp(y, h) as f32 / 255.0;
                let want_c = 1.0 + 2.0 * ramp(x, w) as f32 / 255.0;
                assert!(
                    (d - want_d).abs() < 0.02,
                    "depth ({x}, {y}) {d} vs {want_d}"
                );
                assert!((c - want_c).abs() < 0.04, "conf ({x}, {y}) {c} vs {want_c}");
            } else {
                assert_eq!((d, c), (0.0, 0.0), "outside the crop ({x}, {y})");
            }
        }
    }
    assert_eq!(inside, 120 * 120);

    // Two sessions share the model; their inference is serialised, not broken.
    let threads: Vec<_> = (0..2)
        .map(|_| {
            let mut prior = VggtPrior::new(model.clone());
            let img = img.clone();
            std::thread::spawn(move || {
                let input = PriorInput {
                    frame: 0,
                    timestamp: 0.0,
                    rgb: &img,
                    depth: None,
                    full_rgb: None,
                    intrinsics: None,
                    pose_guess: None,
                };
                prior.predict(&[input]).unwrap().len()
            })
        })
        .collect();
    for t in threads {
        assert_eq!(t.join().unwrap(), 1);
    }

    // Frames of different sizes in one window are refused.
    let other = solid(160, 120, [0, 0, 0]);
    let err = model.predict(&[&img, &other]).unwrap_err().to_string();
    assert!(err.contains("frame 1 of the window is 160x120"), "{err}");
    assert_eq!(model.predict(&[]).unwrap_err(), PriorError::EmptyWindow);
}

/// Like real exports: H × W fixed (and in the metadata), weights in an external-data file. A
/// window of another aspect gets this crate's message naming the export size, before ONNX
/// Runtime sees it; so does an export that declares H and W dynamic but whose metadata says.
#[test]
fn fixed_size_exports_name_their_size_when_a_window_does_not_fit() {
    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(
        dir.path(),
        "static.onnx",
        &["--static", "392", "518", "--external"],
    ) else {
        return;
    };
    assert!(dir.path().join("static.onnx.data").is_file());
    let model = Arc::new(VggtModel::load(&path, ExecutionProvider::Cpu).unwrap());
    assert_eq!(model.export_size(), Some((518, 392)));
    assert_eq!(model.onnx().metadata("geogs_input_size"), Some("518x392"));
    check_end_to_end(model.clone());

    let wide = solid(160, 90, [10, 20, 30]);
    let msg = model.predict(&[&wide, &wide]).unwrap_err().to_string();
    assert!(msg.contains("exported for 518x392 input"), "{msg}");
    assert!(msg.contains("160x90 frames 518x294"), "{msg}");
    assert!(msg.contains("--height 294"), "{msg}");

    let meta = tiny_model(
        dir.path(),
        "meta.onnx",
        &["--rank", "4", "--metadata-size", "392", "518"],
    )
    .unwrap();
    let model = VggtModel::load(&meta, ExecutionProvider::Cpu).unwrap();
    assert_eq!(model.export_size(), Some((518, 392)));
    let msg = model.predict(&[&wide]).unwrap_err().to_string();
    assert!(msg.contains("exported for 518x392 input"), "{msg}");

    // An export for a width VGGT's crop mode never feeds is refused at load.
    let odd = tiny_model(dir.path(), "odd.onnx", &["--static", "392", "392"]).unwrap();
    let msg = VggtModel::load(&odd, ExecutionProvider::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("exported for 392x392 input"), "{msg}");
}

#[test]
fn models_breaking_the_contract_are_rejected_with_their_signature() {
    let dir = tempfile::tempdir().unwrap();
    let Some(names) = tiny_model(dir.path(), "names.onnx", &["--bad-names"]) else {
        return;
    };
    let err = VggtModel::load(&names, ExecutionProvider::Cpu).unwrap_err();
    assert!(matches!(err, RuntimeError::Contract { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("it has no output `depth`"), "{msg}");
    assert!(msg.contains("depth_map: f32[1, S, H, W, 1]"), "{msg}");
    assert!(msg.contains("images: f32[1, S, 3, H, W]"), "{msg}");
    assert!(msg.contains("pose_enc: f32[1, S, 9]"), "{msg}");

    let shape = tiny_model(dir.path(), "shape.onnx", &["--bad-shape", "--rank", "4"]).unwrap();
    let msg = VggtModel::load(&shape, ExecutionProvider::Cpu)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("`pose_enc` has 7 values per frame"), "{msg}");
    assert!(msg.contains("pose_enc: f32[1, S, 7]"), "{msg}");
    assert!(msg.contains("images: f32[S, 3, H, W]"), "{msg}");
    // As a PriorError (what the pipeline sees) the text is the same.
    let as_prior: PriorError = VggtModel::load(&shape, ExecutionProvider::Cpu)
        .unwrap_err()
        .into();
    assert_eq!(as_prior, PriorError::Model(msg));
}

#[test]
fn missing_model_and_missing_provider_are_clear_errors() {
    let err = VggtPrior::load(Path::new("/nonexistent/vggt.onnx"), ExecutionProvider::Cpu)
        .err()
        .unwrap();
    assert_eq!(
        err,
        RuntimeError::ModelNotFound("/nonexistent/vggt.onnx".into())
    );

    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(dir.path(), "m.onnx", &[]) else {
        return;
    };
    for provider in [ExecutionProvider::Cuda, ExecutionProvider::Tensorrt] {
        if provider.is_available().unwrap() {
            continue; // a GPU build of ONNX Runtime: nothing to refuse
        }
        let msg = VggtModel::load(&path, provider).unwrap_err().to_string();
        assert!(
            msg.contains(&format!("`{provider}` is not available")),
            "{msg}"
        );
        assert!(msg.contains("it offers: cpu"), "{msg}");
        assert!(msg.contains("--ort-provider cpu"), "{msg}");
    }
}
