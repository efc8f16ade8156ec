//! Tests that cannot run on this machine (no GPU adapter, no `../shared/data`, no project
//! venv) skip loudly instead of failing, unless a `GEOGS_REQUIRE_*` variable makes the absence
//! a failure (CI sets them all). Each skip is also appended to the file named by
//! `GEOGS_SKIP_LOG`, so that `make test` can end with one line saying what it skipped.

use std::io::Write;

/// Reports that the running test skips for `reason` (on stderr, and in `GEOGS_SKIP_LOG`).
pub fn skipped(reason: &str) {
    eprintln!("skipping: {reason}");
    let Some(path) = std::env::var_os("GEOGS_SKIP_LOG") else {
        return;
    };
    let binary = std::env::current_exe()
        .ok()
        .and_then(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .map(|s| {
            s.rsplit_once('-')
                .map_or(s.clone(), |(name, _hash)| name.to_string())
        })
        .unwrap_or_default();
    let thread = std::thread::current();
    let test = thread.name().unwrap_or("?");
    let reason = reason.lines().next().unwrap_or_default();
    // One O_APPEND write per line, so concurrent test threads and binaries interleave whole
    // lines (`writeln!` on a file may split a line into several writes).
    let line = format!("{binary}::{test}\t{reason}\n");
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
    {
        let _ = f.write_all(line.as_bytes());
    }
}

/// A test's requirement is absent: a failure when the variable `require` (e.g.
/// `GEOGS_REQUIRE_SHARED_DATA`) is `1`, otherwise a recorded skip.
pub fn missing(require: &str, reason: &str) {
    if std::env::var(require).as_deref() == Ok("1") {
        panic!("{require}=1 but {reason}");
    }
    skipped(reason);
}
