use super::*;
use crate::prior::runtime::Dim;
use crate::prior::test_models;
use ::image::Rgb;

fn tiny_model(dir: &Path, name: &str, args: &[&str]) -> Option<std::path::PathBuf> {
    test_models::build("make_test_megaloc.py", dir, name, args)
}

fn info(name: &str, element: &str, dims: &[Option<i64>]) -> TensorInfo {
    TensorInfo {
        name: name.into(),
        element: element.into(),
        dims: dims
            .iter()
            .map(|d| d.map_or(Dim::Dynamic("n".into()), Dim::Fixed))
            .collect(),
    }
}

#[test]
fn signature_checks_follow_the_contract() {
    let input = |dims: &[Option<i64>]| vec![info("images", "f32", dims)];
    let output = |dims: &[Option<i64>]| vec![info("descriptors", "f32", dims)];
    let dynamic = [None, Some(3), None, None];
    let ok = check_signature(&input(&dynamic), &output(&[None, Some(8448)])).unwrap();
    assert_eq!(ok, ("images".into(), "descriptors".into()));
    let fixed = [Some(1), Some(3), Some(238), Some(322)];
    assert!(check_signature(&input(&fixed), &output(&[None, None])).is_ok());
    for (inputs, outputs, says) in [
        (
            input(&[None, Some(3), Some(100), None]),
            output(&[None, Some(8448)]),
            "multiple of 14",
        ),
        (
            input(&[None, Some(1), None, None]),
            output(&[None, Some(8448)]),
            "[B, 3, H, W]",
        ),
        (input(&dynamic), output(&[None, Some(4096)]), "[B, 8448]"),
        (
            input(&dynamic),
            output(&[None, Some(8448), Some(1)]),
            "[B, 8448]",
        ),
        (
            vec![info("images", "f16", &dynamic)],
            output(&[None, Some(8448)]),
            "float32",
        ),
        (vec![], output(&[None, Some(8448)]), "0 inputs"),
        (
            input(&[Some(2), Some(3), None, None]),
            output(&[None, Some(8448)]),
            "batch",
        ),
    ] {
        let e = check_signature(&inputs, &outputs).unwrap_err();
        assert!(e.contains(says), "{e}");
    }
}

#[test]
fn frames_keep_their_aspect_at_24_patches_on_the_short_side() {
    assert_eq!(aspect_size(640, 480), (448, 336));
    assert_eq!(aspect_size(320, 240), (448, 336));
    assert_eq!(aspect_size(640, 360), (602, 336)); // 597.3 rounds to 43 patches
    assert_eq!(aspect_size(480, 640), (336, 448));
    assert_eq!(aspect_size(50, 50), (336, 336));
    assert_eq!(aspect_size(4000, 10), (134400, 336));
}

/// The tiny model's descriptor is [mean R, G, B of the normalised input, H/1000, W/1000, 1,
/// 0…] scaled to unit length (scripts/make_test_megaloc.py): what comes back shows that frames
/// were resized to their aspect at 448 × 336 (a model of any size) or to the export's fixed
/// size, ImageNet-normalised, kept in RGB order and channels-first.
#[test]
fn describes_frames_as_the_contract_says() {
    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(dir.path(), "m.onnx", &[]) else {
        return;
    };
    let model = Arc::new(MegaLocModel::load(&path, ExecutionProvider::Cpu).unwrap());
    assert_eq!(model.export_size(), None);
    assert_eq!(model.input_size(160, 120), (448, 336));
    let red = RgbImage::from_pixel(160, 120, Rgb([255, 0, 0]));
    let grey = RgbImage::from_pixel(64, 48, Rgb([128, 128, 128]));
    let expected = |c: [u8; 3]| {
        let mut v = vec![0.0f64; DESCRIPTOR_DIM];
        for i in 0..3 {
            v[i] = (c[i] as f64 / 255.0 - IMAGENET_MEAN[i] as f64) / IMAGENET_STD[i] as f64;
        }
        v[3..6].copy_from_slice(&[0.336, 0.448, 1.0]);
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.iter().map(|x| x / n).collect::<Vec<_>>()
    };
    let got = model.describe_batch(&[&red, &grey]).unwrap();
    for (d, c) in got.iter().zip([[255, 0, 0], [128, 128, 128]]) {
        assert_eq!(d.len(), DESCRIPTOR_DIM);
        for (a, b) in d.iter().zip(expected(c)) {
            assert!((*a as f64 - b).abs() < 1e-5, "{c:?}: {a} vs {b}");
        }
    }
    // As a place descriptor: unit length, τ_sim 0.5, same colour same place.
    let place = MegaLoc::new(model.clone());
    assert_eq!((place.name(), place.threshold()), ("megaloc", 0.5));
    let a = place.describe(&red).unwrap();
    let norm: f32 = a.iter().map(|v| v * v).sum();
    assert!((norm - 1.0).abs() < 1e-5);
    let b = place
        .describe(&RgbImage::from_pixel(64, 48, Rgb([255, 0, 0])))
        .unwrap();
    assert!(crate::slam::place::similarity(&a, &b) > 0.9999);

    // A fixed-size export is fed at its size.
    let Some(fixed) = tiny_model(dir.path(), "fixed.onnx", &["--fixed", "238", "322"]) else {
        return;
    };
    let fixed = MegaLocModel::load(&fixed, ExecutionProvider::Cpu).unwrap();
    assert_eq!(fixed.export_size(), Some((322, 238)));
    assert_eq!(fixed.input_size(160, 120), (322, 238));
    let d = fixed.describe_batch(&[&red]).unwrap();
    let ratio = d[0][3] / d[0][4]; // H/1000 over W/1000
    assert!((ratio - 238.0 / 322.0).abs() < 1e-5, "{ratio}");
    // Frames of another aspect are squashed to the export's size (with a warning), not refused.
    assert_eq!(fixed.input_size(160, 90), (322, 238));

    // An export whose metadata names its size (H and W declared dynamic) is fed at that size.
    let meta = tiny_model(dir.path(), "meta.onnx", &["--metadata-size", "336", "602"]).unwrap();
    let meta = MegaLocModel::load(&meta, ExecutionProvider::Cpu).unwrap();
    assert_eq!(meta.export_size(), Some((602, 336)));
    let d = meta.describe_batch(&[&red]).unwrap();
    assert!((d[0][3] / d[0][4] - 336.0 / 602.0).abs() < 1e-5);
}

#[test]
fn a_model_breaking_the_contract_is_refused_at_load() {
    let dir = tempfile::tempdir().unwrap();
    let Some(path) = tiny_model(dir.path(), "dim.onnx", &["--dim", "4096"]) else {
        return;
    };
    let e = MegaLocModel::load(&path, ExecutionProvider::Cpu).unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, RuntimeError::Contract { .. }), "{text}");
    assert!(
        text.contains("[B, 8448]") && text.contains("export_megaloc_onnx.py"),
        "{text}"
    );
    let missing = MegaLocModel::load(&dir.path().join("none.onnx"), ExecutionProvider::Cpu);
    assert!(matches!(missing, Err(RuntimeError::ModelNotFound(_))));
}
