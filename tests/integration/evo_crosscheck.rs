//! ATE and RPE agree with evo (1e-6 relative) on real trajectories from ../shared/data, both
//! against evo run here and against the result archives evo stored with its test data.

use crate::common;

use std::path::Path;
use std::process::Command;

use common::{geogs_cmd, python_with, run_json, shared_data};

fn geogs_json(args: &[&str]) -> serde_json::Value {
    run_json(geogs_cmd(args)).expect("eval needs no GPU")
}

fn evo_json(py: &Path, args: &[&str]) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/crosscheck/evo_metrics.py");
    let out = Command::new(py).arg(script).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "evo {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The script prints one JSON line; a first import of evo's plotting stack may print a
    // notice before it (seen once on a fresh venv), so take the last line that parses.
    let stdout = String::from_utf8_lossy(&out.stdout);
    stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str(l).ok())
        .unwrap_or_else(|| panic!("evo {args:?} printed no JSON: {stdout}"))
}

fn assert_agree(case: &str, ours: &serde_json::Value, evo: &serde_json::Value) {
    for key in ["rmse", "mean", "median", "std", "min", "max", "sse"] {
        let a = ours[key].as_f64().unwrap();
        let b = evo[key].as_f64().unwrap();
        let rel = (a - b).abs() / b.abs().max(1e-12);
        assert!(
            rel < 1e-6,
            "{case} {key}: geogs {a} vs evo {b} (rel {rel:e})"
        );
    }
    eprintln!("{case}: rmse {} agrees with evo", ours["rmse"]);
}

#[test]
fn ate_and_rpe_match_evo_on_real_trajectories() {
    let Some(data) = shared_data() else { return };
    let Some(py) = python_with("evo") else { return };
    let d = data.join("evo_reference");
    let p = |n: &str| d.join(n).to_str().unwrap().to_owned();
    let cases: &[(&str, &str, &str)] = &[
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-rgbdslam.txt",
            "sim3",
        ),
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-rgbdslam_drift.txt",
            "se3",
        ),
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-ORB_kf_mono.txt",
            "sim3",
        ),
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-rgbdslam_drift_short.txt",
            "none",
        ),
        (
            "fr2_desk_groundtruth.txt",
            "fr2_desk_ORB_kf_mono.txt",
            "sim3",
        ),
        ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "sim3"),
        ("V102_groundtruth.csv", "V102.txt", "sim3"),
        ("KITTI_00_gt.txt", "KITTI_00_SPTAM.txt", "sim3"),
    ];
    for &(r, e, align) in cases {
        let (r, e) = (p(r), p(e));
        let kitti = r.contains("KITTI");
        let mut args = vec![
            "eval", "ate", "--ref", &r, "--est", &e, "--align", align, "--json",
        ];
        if kitti {
            args.extend(["--format", "kitti"]);
        }
        let ours = geogs_json(&args);
        let evo = evo_json(&py, &["ape", &r, &e, "--align", align]);
        assert_agree(&format!("ATE {e} ({align})"), &ours, &evo);
    }
    // RPE: per frame on TUM, per 10 m on KITTI, with and without alignment.
    for (r, e, fmt, delta, unit, align) in [
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-rgbdslam.txt",
            "tum",
            "1",
            "f",
            "none",
        ),
        (
            "freiburg1_xyz-groundtruth.txt",
            "freiburg1_xyz-ORB_kf_mono.txt",
            "tum",
            "2",
            "f",
            "sim3",
        ),
        (
            "KITTI_00_gt.txt",
            "KITTI_00_SPTAM.txt",
            "kitti",
            "10",
            "m",
            "none",
        ),
    ] {
        let (r, e) = (p(r), p(e));
        let u = if unit == "m" { "meters" } else { "frames" };
        let ours = geogs_json(&[
            "eval",
            "rpe",
            "--ref",
            &r,
            "--est",
            &e,
            "--format",
            fmt,
            "--delta",
            delta,
            "--delta-unit",
            u,
            "--align",
            align,
            "--json",
        ]);
        let evo = evo_json(
            &py,
            &[
                "rpe",
                &r,
                &e,
                "--align",
                align,
                "--delta",
                delta,
                "--delta-unit",
                unit,
            ],
        );
        assert_agree(
            &format!("RPE {e} (delta {delta}{unit}, {align})"),
            &ours,
            &evo,
        );
    }
}

#[test]
fn ate_and_rpe_match_evos_stored_results() {
    let Some(data) = shared_data() else { return };
    // Reading the zip archives needs only Python's standard library.
    let Some(py) = python_with("zipfile") else {
        return;
    };
    let d = data.join("evo_reference");
    let res = d.join("res_files");
    let gt = d.join("KITTI_00_gt.txt");
    for (est, prefix) in [("KITTI_00_ORB.txt", "orb"), ("KITTI_00_SPTAM.txt", "sptam")] {
        let est = d.join(est);
        let (g, e) = (gt.to_str().unwrap(), est.to_str().unwrap());
        let ours = geogs_json(&[
            "eval", "ate", "--ref", g, "--est", e, "--format", "kitti", "--align", "se3", "--json",
        ]);
        let stored = evo_json(
            &py,
            &[
                "stored",
                res.join(format!("{prefix}_ape.zip")).to_str().unwrap(),
            ],
        );
        assert_agree(&format!("stored {prefix}_ape"), &ours, &stored);
        let ours = geogs_json(&[
            "eval",
            "rpe",
            "--ref",
            g,
            "--est",
            e,
            "--format",
            "kitti",
            "--delta",
            "10",
            "--delta-unit",
            "meters",
            "--json",
        ]);
        let stored = evo_json(
            &py,
            &[
                "stored",
                res.join(format!("{prefix}_rpe.zip")).to_str().unwrap(),
            ],
        );
        assert_agree(&format!("stored {prefix}_rpe"), &ours, &stored);
    }
}
