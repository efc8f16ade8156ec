//! The browser viewer (`viewer/`, served at `/viewer/`): its committed bundle is what
//! `scripts/build_viewer.sh` builds from the sources and lockfile, its unit tests pass under
//! node's test runner, and in headless Chromium it draws a session as the server renders it
//! (viewer/test/browser_test.py says what it checks).

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{self, test_pipeline};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `scripts/build_viewer.sh` into a fresh folder gives the committed `viewer/dist` byte for
/// byte (as the Python stubs are checked), and the viewer's JS unit tests pass.
#[test]
fn viewer_bundle_is_current_and_its_unit_tests_pass() {
    let Some(node) = common::viewer_tool("GEOGS_NODE", &["node"], "Node.js") else {
        return;
    };
    if common::viewer_tool("GEOGS_NPM", &["npm"], "npm").is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(root().join("scripts/build_viewer.sh"))
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "build_viewer.sh failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dist = root().join("viewer/dist");
    let mut names: Vec<String> = std::fs::read_dir(&dist)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["LICENSES.txt", "index.html", "viewer.css", "viewer.js"],
        "viewer/dist holds exactly what build_viewer.sh writes"
    );
    for name in &names {
        let fresh = std::fs::read(dir.path().join(name)).unwrap();
        let committed = std::fs::read(dist.join(name)).unwrap();
        assert!(
            fresh == committed,
            "viewer/dist/{name} is stale: run scripts/build_viewer.sh"
        );
    }
    // node_modules is there now (npm ci above): the unit tests import three.
    let test_dir = root().join("viewer");
    let out = Command::new(node)
        .current_dir(&test_dir)
        .args(["--test", "test/"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "viewer unit tests:\n{stdout}");
    assert!(stdout.contains("# fail 0"), "{stdout}");
}

/// The viewer in headless Chromium against `geogs serve --http same --api-key`: wrong and
/// missing keys get the page's message, a finished session's keyframe view matches the
/// server's `/render` (≥ 20 dB PSNR), a live session's drawn map grows, and no secret is in
/// any URL the browser requested.
#[test]
fn viewer_in_a_browser_matches_the_server_render() {
    let Some(py) = common::python_with("playwright") else {
        return;
    };
    let Some(chromium) = common::viewer_tool(
        "GEOGS_CHROMIUM",
        &["chromium", "chromium-browser"],
        "Chromium",
    ) else {
        return;
    };
    let data = tempfile::tempdir().unwrap();
    // Enough steps that the map is a view of the room; no far field: the viewer draws the
    // Gaussians only, and `/render` composites the far field behind them.
    let mut cfg = test_pipeline();
    cfg.optim.iterations_per_keyframe = 20;
    cfg.final_iterations = 10;
    cfg.far_field.enabled = false;
    let key = "viewer-test-key";
    let args = ["--http", "same", "--api-key", key];
    let Some(server) = common::spawn_serve(data.path(), &cfg, &args) else {
        return;
    };
    let shots = data.path().join("shots");
    let out = Command::new(&py)
        .arg(root().join("viewer/test/browser_test.py"))
        .arg(&shots)
        .env("GEOGS_TEST_URL", &server.url)
        .env("GEOGS_TEST_KEY", key)
        .env("GEOGS_CHROMIUM", chromium_path(&chromium))
        .env(
            "GEOGS_TEST_SAMPLE",
            root().join("tests/fixtures/icl_livingroom1_60"),
        )
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(
        out.status.success(),
        "{stdout}\n{stderr}\nserver log:\n{}",
        server.stderr()
    );
    assert!(stdout.contains("viewer: ok"), "{stdout}");
    println!("{stdout}");
}

/// Playwright wants a path, not a name on PATH.
fn chromium_path(program: &Path) -> PathBuf {
    if program.components().count() > 1 {
        return program.to_path_buf();
    }
    let out = Command::new("sh")
        .args(["-c", &format!("command -v {}", program.display())])
        .output()
        .unwrap();
    PathBuf::from(String::from_utf8_lossy(&out.stdout).trim())
}
