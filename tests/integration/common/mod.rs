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
    geogs::skips::skipped(&format!("shared data not found at {}", dir.display()));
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
    geogs::skips::skipped(&format!(
        "{} cannot import {module}; run `make test` to create .venv",
        py.display()
    ));
    None
}

/// Runs a `geogs` command that prints one JSON object. `None` (with a message) when it failed
/// only for want of a GPU adapter and `GEOGS_REQUIRE_GPU` is not set; any other failure panics
/// with the command's stderr.
pub fn run_json(mut cmd: Command) -> Option<serde_json::Value> {
    let out = cmd.output().expect("cannot start geogs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() && stderr.contains("no GPU adapter") && !required("GEOGS_REQUIRE_GPU")
    {
        geogs::skips::skipped(&stderr);
        return None;
    }
    assert!(out.status.success(), "{cmd:?}: {stderr}");
    Some(serde_json::from_slice(&out.stdout).expect("geogs printed no JSON"))
}

/// `geogs` with `args`, for [`run_json`].
pub fn geogs_cmd<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_geogs"));
    c.args(args);
    c
}

/// The first `limit` frames of the embedded 60-frame RGB-D sample.
pub fn sample(limit: usize) -> geogs::dataset::SequenceDataset {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let opts = geogs::dataset::OpenOptions {
        limit: Some(limit),
        ..Default::default()
    };
    geogs::dataset::open_sequence(&dir, &opts).unwrap()
}

/// The first `limit` frames of the embedded sample at half its size (160×120, resampled as
/// `geogs run`'s working frames, intrinsics halved), for sessions whose behaviour is under test
/// rather than their maps: lavapipe's cost grows with the pixels and the map.
pub fn half_sample(limit: usize) -> HalfSize {
    HalfSize(sample(limit))
}

/// A dataset served at half its size; see [`half_sample`].
pub struct HalfSize(pub geogs::dataset::SequenceDataset);

impl geogs::dataset::Dataset for HalfSize {
    fn kind(&self) -> geogs::dataset::DatasetKind {
        self.0.kind()
    }
    fn root(&self) -> &Path {
        self.0.root()
    }
    fn len(&self) -> usize {
        self.0.len()
    }
    fn frame(&self, i: usize) -> Result<geogs::dataset::Frame, geogs::dataset::DatasetError> {
        let mut f = self.0.frame(i)?;
        let (w, h) = (f.rgb.width() / 2, f.rgb.height() / 2);
        // Resampled as `geogs run` prepares its working frames.
        let small = geogs::slam::pipeline::prepare_frame(f.timestamp, f.rgb, f.depth, w, h);
        (f.rgb, f.depth) = (small.rgb, small.depth);
        f.intrinsics = f.intrinsics.map(|k| k.scaled_to(w, h));
        Ok(f)
    }
    fn timestamp(&self, i: usize) -> f64 {
        self.0.timestamp(i)
    }
    fn has_timestamps(&self) -> bool {
        self.0.has_timestamps()
    }
    fn source_index(&self, i: usize) -> usize {
        self.0.source_index(i)
    }
    fn intrinsics(&self) -> Option<geogs::geometry::PinholeIntrinsics> {
        self.0
            .intrinsics()
            .map(|k| k.scaled_to(k.width / 2, k.height / 2))
    }
    fn has_depth(&self) -> bool {
        self.0.has_depth()
    }
    fn depth_scale(&self) -> Option<f64> {
        self.0.depth_scale()
    }
    fn has_poses(&self) -> bool {
        self.0.has_poses()
    }
    fn reference_pose_cw(&self, i: usize) -> Option<geogs::geometry::Se3> {
        self.0.reference_pose_cw(i)
    }
    /// The stored (full-size) files: only what [`Self::frame`] returns is halved.
    fn rgb_path(&self, i: usize) -> &Path {
        self.0.rgb_path(i)
    }
    fn depth_path(&self, i: usize) -> Option<&Path> {
        self.0.depth_path(i)
    }
}

/// A pipeline small enough for lavapipe, with keyframes every few frames: what the service
/// tests run sessions on.
pub fn test_pipeline() -> geogs::slam::pipeline::PipelineConfig {
    let mut cfg = geogs::slam::pipeline::PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 6;
    cfg.final_iterations = 4;
    cfg.keyframe_threshold_px = 20.0;
    // A quarter of the primitives (DoG gain 2 instead of 8): the sessions' behaviour is under
    // test, not the map's quality, and lavapipe's cost grows with the map.
    cfg.expand.dog.gain = 2.0;
    cfg
}

/// The GPU for in-process tests, one per test binary (a new context compiles every shader
/// again), or `None` (with a message) when the machine has no adapter and `GEOGS_REQUIRE_GPU`
/// is not set.
pub fn gpu() -> Option<std::sync::Arc<geogs::gpu::GpuContext>> {
    static SHARED: std::sync::OnceLock<std::sync::Arc<geogs::gpu::GpuContext>> =
        std::sync::OnceLock::new();
    if let Some(g) = SHARED.get() {
        return Some(g.clone());
    }
    // Tests in parallel share the device; they are not one server's sessions, so their
    // steps take no turns (gpu::turns has tests of its own).
    let opts = geogs::gpu::GpuOptions {
        turns: geogs::gpu::turns::TurnsConfig::unshared(),
        ..Default::default()
    };
    match geogs::gpu::GpuContext::new(&opts) {
        Ok(g) => Some(SHARED.get_or_init(|| g).clone()),
        Err(e) => {
            assert!(
                !required("GEOGS_REQUIRE_GPU"),
                "GEOGS_REQUIRE_GPU=1 but {e}"
            );
            geogs::skips::skipped(&e.to_string());
            None
        }
    }
}

/// A tiny model with VGGT's contract built by `scripts/make_test_vggt.py ARGS` into `dir`
/// (outputs: pose_enc per frame [mean, 0, 0, 0, 0, 0, 1, 0.9, 1.2], depth 1 + R, confidence
/// 1 + 2G). `None` (with a message) where the venv lacks `onnx`, unless CI requires it.
pub fn tiny_vggt(dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
    tiny_model("make_test_vggt.py", dir, name, args)
}

/// A tiny model with MegaLoc's contract built by `scripts/make_test_megaloc.py ARGS` into
/// `dir` (the descriptor: mean colour and input size, L2-normalised), as [`tiny_vggt`].
pub fn tiny_megaloc(dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
    tiny_model("make_test_megaloc.py", dir, name, args)
}

fn tiny_model(script: &str, dir: &Path, name: &str, args: &[&str]) -> Option<PathBuf> {
    let py = python_with("onnx")?;
    let out = dir.join(name);
    let status = Command::new(py)
        .arg(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("scripts")
                .join(script),
        )
        .arg(&out)
        .args(args)
        .status()
        .unwrap_or_else(|e| panic!("cannot run {script}: {e}"));
    assert!(status.success(), "{script} {args:?} failed");
    Some(out)
}

/// A `geogs serve` process started by [`spawn_serve`].
pub struct Serve {
    pub child: std::process::Child,
    /// `http://ADDR` of its gRPC listener.
    pub url: String,
    /// `http://ADDR` of REST when `--http` was given.
    pub http: Option<String>,
    /// What the server wrote on stderr so far (its log).
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Serve {
    /// The server's stderr (its log lines) so far.
    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }
}

/// A test that fails midway must not leave its server running.
impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts `geogs serve --grpc 127.0.0.1:0` with its sessions under `data` and pipeline `cfg`,
/// plus `extra` arguments, and waits for the address lines it prints; `None` (with a message)
/// without a GPU adapter unless `GEOGS_REQUIRE_GPU` is set.
pub fn spawn_serve(
    data: &Path,
    cfg: &geogs::slam::pipeline::PipelineConfig,
    extra: &[&str],
) -> Option<Serve> {
    use std::io::{BufRead, BufReader};
    let cfg_path = data.join("pipeline.json");
    std::fs::write(&cfg_path, serde_json::to_string(cfg).unwrap()).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_geogs"))
        .args(["serve", "--grpc", "127.0.0.1:0", "--data-dir"])
        .arg(data.join("sessions"))
        .arg("--pipeline-config")
        .arg(&cfg_path)
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("cannot start geogs serve");
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    // Drained all along (a full pipe would block the server), kept for a failed start and
    // for tests that read the server's log.
    let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let stderr = {
        let pipe = child.stderr.take().unwrap();
        let log = log.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines() {
                let Ok(line) = line else { break };
                let mut l = log.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
            log.lock().unwrap().clone()
        })
    };
    let mut line = String::new();
    stdout.read_line(&mut line).unwrap();
    let Some(addr) = line.trim().strip_prefix("geogs serve: gRPC on ") else {
        let _ = child.wait();
        let err = stderr.join().unwrap_or_default();
        if err.contains("no GPU adapter") && !required("GEOGS_REQUIRE_GPU") {
            geogs::skips::skipped(&err);
            return None;
        }
        panic!("geogs serve did not start: {line} {err}");
    };
    let url = format!("http://{addr}");
    let http = if extra.contains(&"--http") {
        let mut l = String::new();
        stdout.read_line(&mut l).unwrap();
        let a = l.trim().strip_prefix("geogs serve: HTTP on ");
        Some(format!(
            "http://{}",
            a.unwrap_or_else(|| panic!("no HTTP line: {l}"))
        ))
    } else {
        None
    };
    Some(Serve {
        child,
        url,
        http,
        stderr: log,
    })
}

/// `program` (or `$env_var`) if it runs with `--version`; `None` (with a named skip) when
/// absent, a failure when `GEOGS_REQUIRE_BROWSER=1` or under CI (`CI=true`): the viewer's
/// tests need Chromium and Node, which `scripts/setup.sh` installs.
pub fn viewer_tool(env_var: &str, programs: &[&str], what: &str) -> Option<PathBuf> {
    let candidates: Vec<PathBuf> = match std::env::var_os(env_var) {
        Some(p) => vec![PathBuf::from(p)],
        None => programs.iter().map(PathBuf::from).collect(),
    };
    for c in candidates {
        let ok = Command::new(&c)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success());
        if ok {
            return Some(c);
        }
    }
    let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
    assert!(
        !(required("GEOGS_REQUIRE_BROWSER") || ci),
        "GEOGS_REQUIRE_BROWSER=1 (or CI) but no {what} ({programs:?}, or ${env_var}): run scripts/setup.sh"
    );
    geogs::skips::skipped(&format!(
        "no {what} ({programs:?}, or ${env_var}); scripts/setup.sh installs it"
    ));
    None
}
