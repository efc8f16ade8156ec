//! Tiny ONNX models with a real model's contract, built by the `scripts/make_test_*.py`
//! scripts in the project's `.venv`, for the tests of the ONNX-backed parts.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::runtime;

/// A missing venv skips (with one line) unless GEOGS_REQUIRE_CROSSCHECK=1 makes it a failure.
pub fn skip(reason: &str) {
    if std::env::var("GEOGS_REQUIRE_CROSSCHECK").as_deref() == Ok("1") {
        panic!("GEOGS_REQUIRE_CROSSCHECK=1 but {reason} (run `make setup` to create .venv)");
    }
    crate::skips::skipped(&format!("{reason}; run `make setup` to create .venv"));
}

/// Builds `dir/name` with `scripts/SCRIPT ARGS` and makes sure ONNX Runtime is loaded;
/// `None` (after [`skip`]) without the venv.
pub fn build(script: &str, dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let py = std::env::var_os("GEOGS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    let probe = Command::new(&py)
        .args(["-c", "import onnx, onnxruntime"])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        skip(&format!(
            "{} cannot import onnx and onnxruntime",
            py.display()
        ));
        return None;
    }
    if let Err(e) = runtime::init() {
        skip(&e.to_string());
        return None;
    }
    let path = dir.join(name);
    let out = Command::new(&py)
        .arg(root.join("scripts").join(script))
        .arg(&path)
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {script}: {e}"));
    assert!(
        out.status.success(),
        "{script} {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(path)
}
