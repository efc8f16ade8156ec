//! `geogs run` on a few frames of the embedded sample: the output contract (files and
//! metrics.json keys) and that the numbers are finite.

use crate::common;

use std::process::Command;

use common::{geogs_cmd, run_json};

#[test]
fn run_writes_the_contracted_outputs() {
    let out = tempfile::tempdir().unwrap();
    // The ATE is against a `--reference` file: the sample's own trajectory with frame 10
    // moved 20 cm, which no rigid alignment can absorb (the sample's own ATE is ~3 mm).
    let sample = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/icl_livingroom1_60"
    );
    let own = std::fs::read_to_string(format!("{sample}/open3d_trajectory.tum")).unwrap();
    let moved: String = own
        .lines()
        .map(
            |l| match l.split_whitespace().collect::<Vec<_>>().as_slice() {
                [t, x, rest @ ..] if t.parse::<f64>() == Ok(10.0) => {
                    let x = x.parse::<f64>().unwrap() + 0.2;
                    format!("{t} {x} {}\n", rest.join(" "))
                }
                _ => format!("{l}\n"),
            },
        )
        .collect();
    assert_ne!(moved, own);
    let reference = out.path().join("reference.tum");
    std::fs::write(&reference, moved).unwrap();
    // What is checked is the output contract, not the fast preset's quality (its values are
    // held by `config::presets::tests::presets_hold_their_documented_values`): a few steps.
    let quick = out.path().join("quick.json");
    std::fs::write(
        &quick,
        r#"{"optim": {"iterations_per_keyframe": 6}, "final_iterations": 4}"#,
    )
    .unwrap();
    // Every other frame: outputs name frames by the dataset's numbers (0, 2, …, 10). Flow
    // keyframes only, so that frame 10 (the only held-out view of six) stays held out: the
    // coverage test makes it a keyframe (the view has moved past what frame 0 covers).
    let mut cmd = geogs_cmd(&[
        "run",
        "--stride",
        "2",
        "--limit",
        "6",
        "--no-coverage-keyframes",
        "--json",
        "--reference",
    ]);
    cmd.arg(&reference)
        .arg("--pipeline-config")
        .arg(&quick)
        .arg("--out")
        .arg(out.path());
    let Some(v) = run_json(cmd) else { return };
    eprintln!("run: {v}");
    assert_eq!(v["frames"], 6);
    assert!(v["keyframes"].as_u64().unwrap() >= 1);
    assert!(v["config"]["coverage_keyframes"].is_null(), "{v}");
    assert!(v["config"]["backfill_keyframes"].is_null(), "{v}");
    assert!(v["gaussians"].as_u64().unwrap() > 0);
    assert_eq!(v["reference"], reference.display().to_string());
    let ate = v["ate_rmse"].as_f64().unwrap();
    assert!(
        (0.03..0.2).contains(&ate),
        "ATE {ate} m against the moved reference"
    );
    assert!(v["psnr"].as_f64().unwrap() > 10.0);
    // Loop closure is on for RGB-D, with nothing to close in six frames.
    assert_eq!(
        (v["loops"].as_u64(), v["loops_rejected"].as_u64()),
        (Some(0), Some(0))
    );
    assert_eq!(v["loop_edges"], serde_json::json!([]));
    assert_eq!(v["config"]["loop_closure"]["enabled"], true);
    // The far field is on for RGB-D and saved beside the map; the worst keyframe is reported.
    assert_eq!(v["config"]["far_field"]["enabled"], true);
    let coverage = v["far_field_coverage"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&coverage), "{coverage}");
    assert!(v["psnr_keyframe_min"].as_f64().unwrap() <= v["psnr"].as_f64().unwrap());
    // The paper's protocol: every keyframe at VGGT's 518-wide size of the 320x240 sample;
    // without `--lpips` its LPIPS is null (not computed), never 0.
    let paper = &v["paper_protocol"];
    assert_eq!(
        paper["resolution"],
        serde_json::json!([518, 392]),
        "{paper}"
    );
    assert_eq!(paper["views"], v["keyframes"]);
    assert!(paper["psnr"].as_f64().unwrap() > 10.0, "{paper}");
    assert!(paper["ssim"].as_f64().unwrap() > 0.0, "{paper}");
    assert!(
        paper["lpips"].is_null() && paper["lpips_model"].is_null(),
        "{paper}"
    );
    for stage in [
        "tracking_ms",
        "keyframe_selection_ms",
        "map_expansion_ms",
        "joint_optimization_ms",
        "loop_detection_ms",
        "pose_graph_ms",
        "global_adjustment_ms",
    ] {
        assert!(
            v["stages_ms_per_keyframe"][stage].as_f64().unwrap() >= 0.0,
            "{stage}"
        );
    }
    for f in [
        "trajectory.tum",
        "keyframes.tum",
        "map.ply",
        "far_field.png",
        "metrics.json",
        "renders/00000.png",
    ] {
        assert!(out.path().join(f).exists(), "{f} missing");
    }
    let traj = std::fs::read_to_string(out.path().join("trajectory.tum")).unwrap();
    assert_eq!(traj.lines().filter(|l| !l.starts_with('#')).count(), 6);
    // Keyframes and held-out views (every 5th processed frame) are rendered side by side,
    // each named by its frame in the dataset: the 6th processed frame is dataset frame 10.
    let names: Vec<String> = std::fs::read_dir(out.path().join("renders"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    let heldout = v["heldout_views"].as_u64().unwrap();
    assert!(heldout >= 1);
    assert_eq!(
        names.len() as u64,
        v["keyframes"].as_u64().unwrap() + heldout
    );
    assert!(out.path().join("renders/00010.png").exists(), "{names:?}");
    for n in &names {
        let number: usize = n.trim_end_matches(".png").parse().unwrap();
        assert!(number % 2 == 0 && number <= 10, "{names:?}");
    }
}

/// `--lpips` adds LPIPS to the paper's protocol (the committed test model: the `lpips`
/// package's graph with a random backbone), and the text report says which figures those are.
#[test]
fn run_reports_lpips_with_a_model() {
    // The runtime comes from the project's venv (a recorded skip without it).
    if common::python_with("onnxruntime").is_none() {
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let quick = out.path().join("quick.json");
    std::fs::write(
        &quick,
        r#"{"optim": {"iterations_per_keyframe": 2}, "final_iterations": 2}"#,
    )
    .unwrap();
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lpips/lpips_alex_random.onnx"
    );
    let args = |json: bool| {
        let mut cmd = geogs_cmd(&["run", "--limit", "2", "--lpips", model]);
        cmd.arg("--pipeline-config")
            .arg(&quick)
            .arg("--out")
            .arg(out.path());
        if json {
            cmd.arg("--json");
        }
        cmd
    };
    let Some(v) = run_json(args(true)) else {
        return;
    };
    let paper = &v["paper_protocol"];
    let lpips = paper["lpips"].as_f64().unwrap();
    assert!(lpips > 0.0 && lpips < 1.0, "{paper}");
    assert!(
        paper["lpips_model"]
            .as_str()
            .unwrap()
            .contains("random AlexNet"),
        "{paper}"
    );
    let text = args(false).output().unwrap();
    assert!(text.status.success());
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("paper protocol") && text.contains("training views"),
        "{text}"
    );
}

#[test]
fn run_refuses_a_missing_lpips_model_before_running() {
    let out = geogs_cmd(&["run", "--limit", "2", "--lpips", "/nonexistent/lpips.onnx"])
        .arg("--out")
        .arg(tempfile::tempdir().unwrap().path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    if stderr.contains("no GPU adapter") && std::env::var("GEOGS_REQUIRE_GPU").as_deref() != Ok("1")
    {
        geogs::skips::skipped(&stderr);
        return;
    }
    assert!(
        stderr.contains("--lpips /nonexistent/lpips.onnx") && stderr.contains("does not exist"),
        "{stderr}"
    );
}

#[test]
fn run_rejects_a_dataset_without_depth() {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_mini/image");
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_geogs"))
        .arg("run")
        .arg(format!("folder:{}", dir.display()))
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("intrinsics") || err.contains("depth"), "{err}");
}
