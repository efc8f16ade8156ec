//! What a restarted server finds in its data directory: one folder per earlier session, each
//! with its MCAP log. Finished logs (end magic written) are sessions that closed; logs cut
//! short are sessions a crash or kill interrupted (`geogs replay` finishes them from their
//! log). Also the retention of old session folders (`geogs serve --retain-days`).

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use crate::geometry::PinholeIntrinsics;
use crate::run::Preset;

use super::recorder::read_header;
use super::session::SessionPrior;
use crate::outputs::OutputDir;
use crate::slam::cut::SkippedSteps;

/// The session record is the log's first message; its chunk is far smaller than this.
const HEADER_BYTES: u64 = 4 << 20;

/// An earlier session, from its folder.
#[derive(Clone, Debug)]
pub struct Recovered {
    pub id: String,
    pub dir: PathBuf,
    pub name: String,
    pub prior: SessionPrior,
    pub preset: Preset,
    pub intrinsics: Option<PinholeIntrinsics>,
    pub created_at: f64,
    /// The log's modification time (its last write).
    pub last_activity_at: f64,
    pub request_id_sha256: String,
    /// Absent in logs written before tokens' digests were recorded.
    pub token_sha256: Option<String>,
    /// The log was finished (the session closed or failed); false: interrupted.
    pub complete: bool,
    /// Frames received: from the outputs a closed session wrote, from the log of an
    /// interrupted one (0 when absent).
    pub frames: u64,
    /// Frames processed (with a pose): the same as `frames` for a closed session; the poses
    /// in an interrupted one's log.
    pub processed: u64,
    pub keyframes: u64,
    pub gaussians: u64,
    /// A closed session the shutdown deadline cut short (its `finishable.json`): what was
    /// left undone.
    pub unfinished: Option<SkippedSteps>,
}

fn unix(t: SystemTime) -> f64 {
    t.duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Poses in a TUM trajectory file (0 if it is absent).
fn tum_lines(path: &Path) -> u64 {
    std::fs::read_to_string(path).map_or(0, |s| {
        s.lines()
            .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
            .count() as u64
    })
}

/// The vertex count in a PLY header (0 if absent).
fn ply_vertices(path: &Path) -> u64 {
    use std::io::{BufRead, BufReader};
    let Ok(f) = std::fs::File::open(path) else {
        return 0;
    };
    for line in BufReader::new(f).lines().take(64) {
        let Ok(line) = line else { break };
        if let Some(n) = line.strip_prefix("element vertex ") {
            return n.trim().parse().unwrap_or(0);
        }
        if line == "end_header" {
            break;
        }
    }
    0
}

/// Reads one session folder; `None` (with a warning) when it holds no readable log.
pub fn read_session_dir(dir: &Path) -> Option<Recovered> {
    let id = dir.file_name()?.to_str()?.to_string();
    let files = OutputDir::new(dir);
    let log = files.session_log();
    let meta = std::fs::metadata(&log).ok()?;
    let header = match read_header(&log, HEADER_BYTES) {
        Ok(h) => h,
        Err(e) => {
            tracing::warn!(session = %id, "not recovered: {e}");
            return None;
        }
    };
    let s = &header.session;
    if s["session_id"].as_str() != Some(id.as_str()) {
        tracing::warn!(session = %id, "not recovered: its log names another session");
        return None;
    }
    let text = |k: &str| s[k].as_str().unwrap_or_default().to_string();
    // A closed session's outputs say what it holds; an interrupted one wrote none, but every
    // frame it acknowledged is in its log.
    let (frames, processed, keyframes) = if header.complete {
        let frames = tum_lines(&files.trajectory());
        (frames, frames, tum_lines(&files.keyframes()))
    } else {
        let counts = crate::service::recorder::count_messages(&log).unwrap_or_default();
        let n = |topic: &str| counts.get(topic).copied().unwrap_or(0);
        (n("/geogs/frames"), n("/camera/pose"), n("/keyframes"))
    };
    Some(Recovered {
        name: text("name"),
        prior: serde_json::from_value(s["prior"].clone()).unwrap_or_default(),
        preset: serde_json::from_value(s["preset"].clone()).unwrap_or(Preset::Fast),
        intrinsics: serde_json::from_value(s["intrinsics"].clone()).unwrap_or(None),
        created_at: s["created_at"].as_f64().unwrap_or(0.0),
        last_activity_at: meta.modified().map_or(0.0, unix),
        request_id_sha256: text("request_id_sha256"),
        token_sha256: s["token_sha256"].as_str().map(str::to_string),
        complete: header.complete,
        frames,
        processed,
        keyframes,
        gaussians: ply_vertices(&files.map()),
        unfinished: read_unfinished(dir),
        dir: dir.to_path_buf(),
        id,
    })
}

/// A session folder's `finishable.json`; an unreadable one still marks it finishable (with
/// nothing known of what was skipped).
fn read_unfinished(dir: &Path) -> Option<SkippedSteps> {
    let text = std::fs::read_to_string(OutputDir::new(dir).finishable()).ok()?;
    Some(serde_json::from_str(&text).unwrap_or_else(|e| {
        tracing::warn!(dir = %dir.display(), "unreadable {}: {e}", OutputDir::FINISHABLE);
        SkippedSteps::default()
    }))
}

/// Every earlier session in `data_dir`, oldest first.
pub fn scan(data_dir: &Path) -> Vec<Recovered> {
    let Ok(entries) = std::fs::read_dir(data_dir) else {
        return Vec::new();
    };
    let mut v: Vec<Recovered> = entries
        .flatten()
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter_map(|e| read_session_dir(&e.path()))
        .collect();
    v.sort_by(|a, b| a.created_at.total_cmp(&b.created_at).then(a.id.cmp(&b.id)));
    v
}

/// Deletes session folders under `data_dir` whose newest file is older than `retain`, except
/// those `keep` names (open sessions). Only folders holding a session log are touched.
/// Returns the ids deleted.
pub fn prune_old(data_dir: &Path, retain: Duration, keep: &dyn Fn(&str) -> bool) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(data_dir) else {
        return Vec::new();
    };
    let now = SystemTime::now();
    let mut deleted = Vec::new();
    for e in entries.flatten() {
        let dir = e.path();
        let Some(id) = dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if keep(&id) || !OutputDir::new(&dir).session_log().is_file() {
            continue;
        }
        let newest = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|f| f.metadata().ok()?.modified().ok())
            .max();
        let old = newest
            .and_then(|t| now.duration_since(t).ok())
            .is_some_and(|age| age > retain);
        if old {
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => deleted.push(id),
                Err(err) => tracing::warn!(session = %id, "retention: cannot delete: {err}"),
            }
        }
    }
    deleted
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Retention deletes only old session folders (those holding a log), never a kept one.
    #[test]
    fn retention_deletes_old_session_folders_only() {
        let tmp = tempfile::tempdir().unwrap();
        let make = |name: &str, age_days: u64, log: bool| {
            let dir = tmp.path().join(name);
            std::fs::create_dir_all(&dir).unwrap();
            let file = dir.join(if log {
                OutputDir::SESSION_LOG
            } else {
                "notes.txt"
            });
            let f = std::fs::File::create(&file).unwrap();
            f.set_modified(SystemTime::now() - Duration::from_secs(age_days * 86_400))
                .unwrap();
        };
        make("old", 10, true);
        make("recent", 1, true);
        make("old_but_open", 10, true);
        make("old_not_a_session", 10, false);
        let deleted = prune_old(tmp.path(), Duration::from_secs(7 * 86_400), &|id| {
            id == "old_but_open"
        });
        assert_eq!(deleted, vec!["old".to_string()]);
        for kept in ["recent", "old_but_open", "old_not_a_session"] {
            assert!(tmp.path().join(kept).is_dir(), "{kept}");
        }
        assert!(!tmp.path().join("old").exists());
        // A folder whose log is unreadable is not recovered (and does not stop the scan).
        assert!(scan(tmp.path()).is_empty());
    }
}
