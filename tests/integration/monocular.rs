//! The monocular path end to end through the CLI: `geogs run --prior vggt:…` on a test-built
//! model with VGGT's contract (the real weights cannot be fetched here), `--prior reference`,
//! and the clear errors for a wrong model, a missing model, a missing runtime and a dataset
//! without depth and no prior.

use crate::common;

use std::path::{Path, PathBuf};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60")
}

/// A quick pipeline (windows of 2 keyframes, few steps, a quarter of the primitives) so that
/// the runs stay short on lavapipe: a partial file, laid over the monocular preset's
/// configuration.
fn quick_config(dir: &Path) -> PathBuf {
    let path = dir.join("pipeline.json");
    let cfg = r#"{"window": 2, "keyframe_threshold_px": 15.0, "final_iterations": 4,
                  "optim": {"iterations_per_keyframe": 4}, "expand": {"dog": {"gain": 2.0}}}"#;
    std::fs::write(&path, cfg).unwrap();
    path
}

fn run_args(dir: &Path, prior: &str, out: &str) -> Vec<String> {
    vec![
        "run".into(),
        sample().display().to_string(),
        "--limit".into(),
        "12".into(),
        "--prior".into(),
        prior.into(),
        "--pipeline-config".into(),
        quick_config(dir).display().to_string(),
        "--out".into(),
        dir.join(out).display().to_string(),
        "--json".into(),
    ]
}

/// Stderr of a `geogs` command that must fail.
fn failure(args: &[String], env: &[(&str, &str)]) -> String {
    let mut cmd = common::geogs_cmd(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "{args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn vggt_prior_runs_end_to_end_through_onnx_runtime() {
    let dir = tempfile::tempdir().unwrap();
    let Some(model) = common::tiny_vggt(dir.path(), "tiny.onnx", &[]) else {
        return;
    };
    let prior = format!("vggt:{}", model.display());
    let Some(r) = common::run_json(common::geogs_cmd(&run_args(dir.path(), &prior, "out"))) else {
        return;
    };
    assert_eq!(r["prior"]["name"], "vggt");
    assert_eq!(r["frames"], 12);
    let kfs = r["keyframes"].as_u64().unwrap();
    assert!(kfs >= 3, "{r}");
    assert!(r["gaussians"].as_u64().unwrap() > 0);
    // The tiny model's poses are nonsense for real images; the figures exist and are finite.
    assert!(r["ate_rmse"].as_f64().unwrap().is_finite());
    assert!(r["ate_rmse_prior_only"].as_f64().unwrap().is_finite());
    assert!(r["psnr"].as_f64().unwrap().is_finite());
    assert!(r["stages_ms_per_keyframe"]["prior_ms"].as_f64().unwrap() > 0.0);
    let traj = std::fs::read_to_string(dir.path().join("out/trajectory.tum")).unwrap();
    assert_eq!(traj.lines().filter(|l| !l.starts_with('#')).count(), 12);
    // The camera came from the model: fov_h 0.9 rad over the 518×392 input, fx = fy
    // averaged, mapped to 160×120: fy = 196 / tan(0.45) · 120/392 ≈ 124.4, fx ≈ 107.0.
    let fx = r["camera"]["fx"].as_f64().unwrap();
    let expected =
        0.5 * (259.0 / 0.6f64.tan() * 160.0 / 518.0 + 196.0 / 0.45f64.tan() * 120.0 / 392.0);
    assert!((fx - expected).abs() < 0.5, "fx {fx}, expected {expected}");
}

#[test]
fn reference_prior_is_named_and_measured() {
    let dir = tempfile::tempdir().unwrap();
    let Some(r) = common::run_json(common::geogs_cmd(&run_args(
        dir.path(),
        "reference:seed=5",
        "out",
    ))) else {
        return;
    };
    assert_eq!(r["prior"]["name"], "reference");
    assert_eq!(r["prior"]["evaluation_only"], true);
    assert_eq!(r["prior"]["params"]["seed"], 5);
    // The file's settings over the monocular preset's, which it does not name.
    let cfg = &r["config"];
    assert_eq!(cfg["window"], 2);
    assert_eq!(cfg["optim"]["iterations_per_keyframe"], 4);
    assert_eq!(cfg["optim"]["pyramid_levels"], 2, "{cfg}");
    assert_eq!(cfg["final_pose_refinement"], true, "{cfg}");
    assert_eq!(cfg["final_pose_lr"], 0.001, "{cfg}");
    assert_eq!(r["ate_align"], "sim3, keyframes");
    assert_eq!(r["reference"], "dataset");
    let (refined, prior_only) = (
        r["ate_rmse"].as_f64().unwrap(),
        r["ate_rmse_prior_only"].as_f64().unwrap(),
    );
    // At most a few centimetres on 12 frames with 2 cm / 1° pose noise.
    assert!(
        refined < 0.05 && prior_only < 0.05,
        "{refined} {prior_only}"
    );
    assert!(r["scale"].as_f64().unwrap() > 0.0);
    assert!(r["window_scales"].as_array().unwrap().len() >= 2);
    assert!(r["heldout_views"].as_u64().unwrap() >= 1);
    assert!(r["psnr_heldout"].as_f64().unwrap().is_finite());
    assert!(r["psnr_full_res"].as_f64().unwrap().is_finite());
    assert_eq!(r["full_resolution"][0], 320);
    // The chained prior's keyframe poses are written beside the refined ones, pose for pose.
    let poses = |name: &str| {
        std::fs::read_to_string(dir.path().join("out").join(name))
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| l.split_whitespace().next().unwrap().to_string())
            .collect::<Vec<_>>()
    };
    let refined = poses("keyframes.tum");
    assert_eq!(refined.len() as u64, r["keyframes"].as_u64().unwrap());
    assert_eq!(poses("keyframes_prior_only.tum"), refined);
}

#[test]
fn monocular_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    // A missing model file.
    let e = failure(
        &run_args(dir.path(), "vggt:/nonexistent/vggt.onnx", "a"),
        &[],
    );
    assert!(e.contains("/nonexistent/vggt.onnx"), "{e}");
    // A dataset without depth and no prior names the choices.
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..3 {
        ::image::RgbImage::from_pixel(16, 12, ::image::Rgb([i * 40, 9, 9]))
            .save(images.join(format!("{i:03}.png")))
            .unwrap();
    }
    let e = failure(
        &[
            "run".into(),
            format!("folder:{}", images.display()),
            "--out".into(),
            dir.path().join("b").display().to_string(),
        ],
        &[],
    );
    assert!(
        e.contains("no depth") && e.contains("--prior vggt:MODEL.onnx"),
        "{e}"
    );
    let e = failure(
        &[
            "run".into(),
            format!("folder:{}", images.display()),
            "--prior".into(),
            "reference".into(),
        ],
        &[],
    );
    assert!(e.contains("reference poses"), "{e}");
    // A model with the wrong names lists what it has.
    let Some(bad) = common::tiny_vggt(dir.path(), "bad.onnx", &["--bad-names"]) else {
        return;
    };
    let e = failure(
        &run_args(dir.path(), &format!("vggt:{}", bad.display()), "c"),
        &[],
    );
    assert!(e.contains("depth_map"), "{e}");
    // No runtime library where ORT_DYLIB_PATH points.
    let good = common::tiny_vggt(dir.path(), "good.onnx", &[]).unwrap();
    let e = failure(
        &run_args(dir.path(), &format!("vggt:{}", good.display()), "d"),
        &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")],
    );
    assert!(e.contains("ORT_DYLIB_PATH") && e.contains(".venv"), "{e}");
}
