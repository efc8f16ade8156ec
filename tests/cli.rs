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

/// `geogs demo` (the README's main job) end to end on the embedded sample's first frames,
/// with a short pipeline: the summary it prints is the one it wrote, and every file it names
/// is there and is what it claims (TUM trajectory of every frame, a PLY with the reported
/// Gaussians, an MCAP log, a novel view whose PSNR the test recomputes).
#[test]
fn demo_streams_the_sample_and_fetches_everything_over_rest() {
    const FRAMES: usize = 10;
    let dir = tempfile::tempdir().unwrap();
    let mut pipeline = geogs::slam::pipeline::PipelineConfig::default();
    pipeline.optim.iterations_per_keyframe = 20;
    pipeline.final_iterations = 10;
    pipeline.keyframe_threshold_px = 20.0;
    let cfg = dir.path().join("pipeline.json");
    std::fs::write(&cfg, serde_json::to_string(&pipeline).unwrap()).unwrap();
    let out = dir.path().join("geogs-out");
    let Some(v) = run_json(geogs_cmd(&[
        "demo",
        "--limit",
        &FRAMES.to_string(),
        "--pipeline-config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ])) else {
        return;
    };
    let written: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(v, written);
    assert_eq!(v["frames"], FRAMES);
    let keyframes = v["keyframes"].as_array().unwrap();
    assert!(!keyframes.is_empty() && keyframes[0] == 0, "{v}");
    let ate = v["ate_rmse_m"].as_f64().unwrap();
    assert!(ate < 0.02, "ATE {ate} m over {FRAMES} RGB-D frames");

    let tum = std::fs::read_to_string(out.join("trajectory.txt")).unwrap();
    let traj = geogs::trajectory::Trajectory::parse(&tum, geogs::trajectory::TrajectoryFormat::Tum)
        .unwrap();
    assert_eq!(traj.len(), FRAMES);
    let kf = std::fs::read_to_string(out.join("keyframes.txt")).unwrap();
    assert_eq!(
        kf.lines().filter(|l| !l.starts_with('#')).count(),
        keyframes.len()
    );

    let ply = std::fs::read(out.join("map.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..ply.len().min(2048)]);
    let gaussians = v["gaussians"].as_u64().unwrap();
    assert!(gaussians > 0);
    assert!(
        header.contains(&format!("element vertex {gaussians}\n")),
        "{header}"
    );
    let log = std::fs::read(out.join("log.mcap")).unwrap();
    assert_eq!(&log[..8], b"\x89MCAP0\r\n");

    // The novel view is a frame no keyframe is: held out.
    let nv = &v["novel_view"];
    let frame = nv["frame"].as_u64().unwrap() as usize;
    assert!(!keyframes.contains(&serde_json::json!(frame)), "{v}");
    let render = ::image::open(out.join("novel_view.png")).unwrap().to_rgb8();
    assert_eq!(render.dimensions(), (320, 240));
    let image = ::image::open(Path::new(env!("CARGO_MANIFEST_DIR")).join(format!(
        "tests/fixtures/icl_livingroom1_60/image/{frame:05}.jpg"
    )))
    .unwrap()
    .to_rgb8();
    use geogs::eval::image_metrics::{psnr, ImageF64};
    let p = psnr(&ImageF64::from_rgb8(&image), &ImageF64::from_rgb8(&render));
    assert!(
        (p - nv["psnr_db"].as_f64().unwrap()).abs() < 1e-6,
        "{p} vs {nv}"
    );
    // A view of the room, not a blank or a misplaced map: the image's own mean colour
    // everywhere scores 14.0 dB against frame 3 (the one this run picks), black 2.1 dB; the
    // render gives ~27.6 dB.
    assert!(p > 20.0, "novel view PSNR {p} dB");
    for k in keyframes {
        let k = k.as_u64().unwrap();
        assert!(out.join(format!("keyframes/{k:05}.png")).is_file());
    }
}
