//! `geogs fit` end to end on a real frame (the bundled 160×120 ICL-NUIM fixture, fitted at
//! 80×60 through `--size`): the rasterizer, losses and Adam together must converge, and the
//! outputs must be written.

use crate::common;

use std::path::Path;
use std::process::Command;

use common::run_json;

#[test]
fn fit_converges_on_a_real_frame() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_mini");
    let out = tempfile::tempdir().unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_geogs"));
    cmd.args([
        "fit",
        fx.join("image/00000.png").to_str().unwrap(),
        "--depth",
    ])
    .arg(fx.join("depth/00000.png"))
    .args([
        "--intrinsics",
        "131.25,131.25,79.875,59.875",
        // A quarter of the pixels and of the primitives: lavapipe's cost grows with the
        // intersections (41 dB here, 40 dB at 160×120 with 8 000).
        "--size",
        "80x60",
        "--iters",
        "150",
        "--gaussians",
        "2000",
        "--json",
        "--out",
    ])
    .arg(out.path());
    let Some(v) = run_json(cmd) else { return };
    let psnr = v["psnr"].as_f64().unwrap();
    eprintln!("fit: {v}");
    assert!(psnr >= 35.0, "PSNR {psnr} after 150 iterations");
    assert!(v["ssim"].as_f64().unwrap() > 0.85);
    assert_eq!(v["gaussians"], 2000);
    assert!(v["ms_per_iter"].as_f64().unwrap() > 0.0);
    let ply = std::fs::read(out.path().join("map.ply")).unwrap();
    assert!(ply.starts_with(b"ply\nformat binary_little_endian 1.0\nelement vertex 2000\n"));
    let render = image::open(out.path().join("render.png")).unwrap();
    assert_eq!((render.width(), render.height()), (80, 60));
}

#[test]
fn fit_rejects_bad_input_clearly() {
    let out = Command::new(env!("CARGO_BIN_EXE_geogs"))
        .args(["fit", "/no/such.png"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such.png"));
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_mini/image/00000.png");
    let out = Command::new(env!("CARGO_BIN_EXE_geogs"))
        .arg("fit")
        .arg(&fx)
        .args(["--size", "0x5"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--size"));
}
