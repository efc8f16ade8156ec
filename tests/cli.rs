//! The CLI contract other checks rely on: JSON keys, exit codes, messages naming bad inputs.

mod common;

use std::path::Path;
use std::process::Command;

use common::{geogs_cmd, run_json};

fn geogs(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_geogs"))
        .args(args)
        .output()
        .unwrap()
}

/// Runs a CPU-only command that must succeed and print JSON.
fn json(args: &[&str]) -> serde_json::Value {
    run_json(geogs_cmd(args)).expect("needs no GPU")
}

fn fixture(rel: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/icl_mini")
        .join(rel)
        .to_str()
        .unwrap()
        .to_owned()
}

#[test]
fn eval_ate_json_has_the_contract_keys() {
    let v = json(&[
        "eval",
        "ate",
        "--ref",
        &fixture("gt_trajectory.log"),
        "--est",
        &fixture("open3d_estimated_trajectory.log"),
        "--format",
        "log",
        "--align",
        "se3",
        "--json",
    ]);
    for key in ["rmse", "mean", "median", "max", "matched", "scale"] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["matched"], 5);
    assert_eq!(v["scale"], 1.0);
    // Open3D's estimate of these frames is within a few millimetres of the reference.
    let rmse = v["rmse"].as_f64().unwrap();
    assert!(rmse > 0.0 && rmse < 0.01, "{rmse}");
}

#[test]
fn dataset_info_and_eval_images() {
    let v = json(&["dataset", "info", &fixture(""), "--json"]);
    assert_eq!(v["kind"], "icl");
    assert_eq!(v["frames"], 5);
    assert_eq!(v["has_depth"], true);
    assert_eq!(v["has_poses"], true);
    assert_eq!(v["resolution"]["width"], 160);

    let v = json(&[
        "eval",
        "images",
        "--ref",
        &fixture("image"),
        "--est",
        &fixture("image"),
        "--json",
    ]);
    assert_eq!(v["count"], 5);
    assert_eq!(v["mean_ssim"], 1.0);
    assert!(
        v["images"][0]["psnr"].is_null(),
        "identical images have infinite PSNR → null"
    );
}

#[test]
fn bad_inputs_exit_2_and_name_the_file() {
    let out = geogs(&["dataset", "info", "/definitely/not/here"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/definitely/not/here"));

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.txt");
    std::fs::write(&bad, "1.0 0 0 0 0 0 0 1\nnot a pose line at all\n").unwrap();
    let good = fixture("gt_trajectory.log");
    let out = geogs(&[
        "eval",
        "ate",
        "--ref",
        &good,
        "--est",
        bad.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.txt:2"), "{err}");
}

#[test]
fn embedded_pipeline_sample_is_a_complete_rgbd_sequence() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let v = json(&["dataset", "info", dir.to_str().unwrap(), "--json"]);
    assert_eq!(v["frames"], 60);
    assert_eq!(v["frames_with_pose"], 60);
    assert_eq!(v["has_depth"], true);
    assert_eq!(v["resolution"]["width"], 320);
    // Its TUM copy of the reference trajectory is the same trajectory as the .log.
    let tum = dir.join("open3d_trajectory.tum");
    let log = dir.join("open3d_trajectory.log");
    let v = json(&[
        "eval",
        "ate",
        "--ref",
        log.to_str().unwrap(),
        "--est",
        tum.to_str().unwrap(),
        "--align",
        "none",
        "--json",
    ]);
    assert!(v["max"].as_f64().unwrap() < 1e-6, "{v}");
}
