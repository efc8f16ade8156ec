//! Shared helpers for integration tests: where the shared data and the Python venv are, and
//! the rule for skipping when they are absent (loudly, and never when CI requires them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn required(var: &str) -> bool {
    std::env::var(var).is_ok_and(|v| v == "1")
}

/// `../shared/data` (or `$GEOGS_SHARED_DATA`); `None` with a message when absent.
pub fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("GEOGS_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    if dir.is_dir() {
        return Some(dir);
    }
    assert!(
        !required("GEOGS_REQUIRE_SHARED_DATA"),
        "GEOGS_REQUIRE_SHARED_DATA=1 but {} is missing",
        dir.display()
    );
    eprintln!("skipping: shared data not found at {}", dir.display());
    None
}

/// The project's Python (`$GEOGS_PYTHON` or `.venv/bin/python`) if it can import `module`.
pub fn python_with(module: &str) -> Option<PathBuf> {
    let py = std::env::var_os("GEOGS_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let ok = Command::new(&py)
        .args(["-c", &format!("import {module}")])
        .output()
        .is_ok_and(|o| o.status.success());
    if ok {
        return Some(py);
    }
    assert!(
        !required("GEOGS_REQUIRE_CROSSCHECK"),
        "GEOGS_REQUIRE_CROSSCHECK=1 but {} cannot import {module} (run `make test` to set up .venv)",
        py.display()
    );
    eprintln!(
        "skipping: {} cannot import {module}; run `make test` to create .venv",
        py.display()
    );
    None
}
