//! Session logs through a real `geogs serve` process: a closed session's MCAP is complete and
//! readable by the Python MCAP library with Foxglove schemas; a server killed with SIGKILL
//! mid-stream leaves a log that still opens, whose images decode, and from which
//! `geogs replay` recovers every acknowledged frame.

use crate::common;

use common::Serve;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use geogs::dataset::{open_sequence, Dataset, OpenOptions};
use geogs::service::client::{encode_frame, frame_message, open_message};
use geogs::service::proto::{self, reconstruction_client::ReconstructionClient};
use geogs::slam::pipeline::PipelineConfig;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

/// Starts `geogs serve` on a free port with a small pipeline; `None` without a GPU.
fn serve(data: &Path) -> Option<Serve> {
    serve_with(data, &[])
}

fn serve_with(data: &Path, extra: &[&str]) -> Option<Serve> {
    let mut cfg = PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 4;
    cfg.final_iterations = 2;
    cfg.keyframe_threshold_px = 20.0;
    common::spawn_serve(data, &cfg, extra)
}

/// `geogs replay LOG --out OUT --json`.
fn replay(log: &Path, out: &Path) -> serde_json::Value {
    let args = [
        "replay".as_ref(),
        log.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--json".as_ref(),
    ];
    common::run_json(common::geogs_cmd(&args)).expect("the server ran, so a GPU exists")
}

/// The Python block after `<!-- crash-log recipe -->` in README.md, as a user copies it.
fn readme_crash_log_recipe() -> String {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md")).unwrap();
    let after = readme
        .split_once("<!-- crash-log recipe -->")
        .expect("README.md has the crash-log recipe")
        .1;
    let block = after
        .split_once("```python\n")
        .expect("a python block follows the marker")
        .1;
    block.split_once("```").unwrap().0.to_string()
}

fn python_summary(py: &Path, log: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/crosscheck/read_mcap.py");
    let out = Command::new(py).arg(script).arg(log).output().unwrap();
    assert!(
        out.status.success(),
        "read_mcap.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn logs_survive_close_and_sigkill_and_replay() {
    let Some(py) = common::python_with("mcap_protobuf") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let Some(mut server) = serve(tmp.path()) else {
        return;
    };
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(
        open_sequence(
            &dir,
            &OpenOptions {
                limit: Some(8),
                ..Default::default()
            },
        )
        .unwrap(),
    );
    let rt = tokio::runtime::Runtime::new().unwrap();
    let sessions = tmp.path().join("sessions");

    // 1. A session streamed and closed normally: a complete log.
    let opts = geogs::service::client::StreamOptions {
        stop_after: Some(4),
        ..Default::default()
    };
    let closed = rt
        .block_on(geogs::service::client::stream_dataset(
            &server.url,
            ds.clone(),
            &opts,
            |_| {},
        ))
        .unwrap();
    let log = sessions.join(&closed.session_id).join("session.mcap");
    let s = python_summary(&py, &log);
    eprintln!("closed session log: {s}");
    assert_eq!(s["summary"], true, "{s}");
    for (topic, schema) in [
        ("/camera/image", "foxglove.CompressedImage"),
        ("/camera/depth", "foxglove.RawImage"),
        ("/camera/calibration", "foxglove.CameraCalibration"),
        ("/tf", "foxglove.FrameTransform"),
        ("/camera/pose", "foxglove.PoseInFrame"),
        ("/keyframes", "foxglove.PosesInFrame"),
        ("/map/points", "foxglove.PointCloud"),
        ("/log", "foxglove.Log"),
        ("/geogs/frames", "geogs.v1.Frame"),
    ] {
        assert_eq!(s["schemas"][topic], schema, "{topic}: {s}");
    }
    assert_eq!(s["topics"]["/camera/image"], 4);
    assert_eq!(s["topics"]["/camera/pose"], 4);
    assert_eq!(s["images"][0]["format"], "png");
    assert_eq!(s["images"][0]["size"], serde_json::json!([320, 240]));
    // Replay of a complete log reproduces the session's frames.
    let out = tmp.path().join("replay_closed");
    let v = replay(&log, &out);
    assert_eq!(
        (v["frames"].as_u64(), v["log_complete"].as_bool()),
        (Some(4), Some(true))
    );
    let replayed = std::fs::read_to_string(out.join("trajectory.tum")).unwrap();
    let served =
        std::fs::read_to_string(sessions.join(&closed.session_id).join("trajectory.tum")).unwrap();
    assert_eq!(
        replayed, served,
        "replay reproduces the session's trajectory"
    );

    // 2. A server killed mid-stream.
    let (id, token, acked) = rt.block_on(async {
        let mut c = ReconstructionClient::connect(server.url.clone())
            .await
            .unwrap();
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: "test-request-id-killed".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let (tx, rx) = mpsc::channel(16);
        tx.send(open_message(&created.session_id, &created.session_token))
            .await
            .unwrap();
        for i in 0..8 {
            tx.send(frame_message(encode_frame(ds.as_ref(), i).unwrap()))
                .await
                .unwrap();
        }
        let mut stream = c
            .stream_frames(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut acked = 0;
        while acked < 3 {
            if let Some(proto::stream_frames_response::Message::Result(_)) =
                stream.message().await.unwrap().unwrap().message
            {
                acked += 1;
            }
        }
        // SIGKILL while later frames are still being processed.
        server.child.kill().unwrap();
        server.child.wait().unwrap();
        // Whatever else was acknowledged before the kill counts too.
        while let Ok(Some(m)) = stream.message().await {
            if let Some(proto::stream_frames_response::Message::Result(_)) = m.message {
                acked += 1;
            }
        }
        drop(tx);
        (created.session_id, created.session_token, acked)
    });
    let log = sessions.join(&id).join("session.mcap");
    let s = python_summary(&py, &log);
    eprintln!("killed session log ({acked} frames acknowledged): {s}");
    assert_eq!(
        s["summary"], false,
        "a killed writer leaves no summary: {s}"
    );
    let images = s["images"].as_array().unwrap();
    assert!(
        images.len() >= acked,
        "{} images for {acked} acknowledged frames",
        images.len()
    );
    assert!(images
        .iter()
        .all(|i| i["size"] == serde_json::json!([320, 240])));
    let poses = s["topics"]["/camera/pose"].as_u64().unwrap() as usize;
    assert!(
        poses >= acked,
        "{poses} poses for {acked} acknowledged frames"
    );
    // The README's recipe for such logs reads them too.
    let recipe = readme_crash_log_recipe();
    let out = Command::new(&py)
        .arg("-c")
        .arg(&recipe)
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "README recipe: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let counts: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        counts["/camera/image"].as_u64().unwrap() as usize >= acked,
        "README recipe counted {counts} for {acked} acknowledged frames"
    );
    let out = tmp.path().join("replay_killed");
    let v = replay(&log, &out);
    assert_eq!(v["log_complete"], false);
    let n = v["frames"].as_u64().unwrap() as usize;
    assert!(
        n >= acked,
        "replay recovered {n} frames, {acked} were acknowledged"
    );
    let lines = std::fs::read_to_string(out.join("trajectory.tum"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .count();
    assert_eq!(lines, n);

    // 3. A server restarted on the same data directory knows both earlier sessions: the
    // closed one as CLOSED with its counts, the killed one as INTERRUPTED; the killed one's
    // token still opens it, and its request id makes no second session.
    let Some(mut restarted) = serve(tmp.path()) else {
        return;
    };
    rt.block_on(async {
        let mut c = ReconstructionClient::connect(restarted.url.clone())
            .await
            .unwrap();
        let listed = c
            .list_sessions(proto::ListSessionsRequest::default())
            .await
            .unwrap()
            .into_inner()
            .sessions;
        let state = |sid: &str| {
            let s = listed.iter().find(|s| s.session_id == sid).unwrap();
            (proto::SessionState::try_from(s.state).unwrap(), s.keyframes)
        };
        assert_eq!(listed.len(), 2, "{listed:?}");
        let (closed_state, closed_keyframes) = state(&closed.session_id);
        assert_eq!(closed_state, proto::SessionState::Closed);
        assert!(closed_keyframes >= 1);
        assert_eq!(state(&id).0, proto::SessionState::Interrupted);
        // Its counts come from its log (issue 36: they read 0): every acknowledged frame.
        let killed = listed.iter().find(|s| s.session_id == id).unwrap();
        assert!(
            killed.frames_received as usize >= acked && killed.frames_processed as usize >= acked,
            "{killed:?} for {acked} acknowledged frames"
        );
        let own = c
            .get_session(proto::GetSessionRequest {
                session_id: id.clone(),
                session_token: token.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(own.log_path.ends_with("session.mcap"), "{}", own.log_path);
        let err = c
            .get_session(proto::GetSessionRequest {
                session_id: id.clone(),
                session_token: "0".repeat(32),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::PermissionDenied);
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: "test-request-id-killed".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), tonic::Code::FailedPrecondition, "{err:?}");
        // It takes no frames.
        let (tx, rx) = mpsc::channel(2);
        tx.send(open_message(&id, &token)).await.unwrap();
        tx.send(frame_message(encode_frame(ds.as_ref(), 0).unwrap()))
            .await
            .unwrap();
        drop(tx);
        let ended = match c.stream_frames(ReceiverStream::new(rx)).await {
            Err(s) => Some(s),
            Ok(r) => {
                let mut r = r.into_inner();
                loop {
                    match r.message().await {
                        Ok(Some(_)) => continue,
                        Ok(None) => break None,
                        Err(s) => break Some(s),
                    }
                }
            }
        };
        assert_eq!(
            ended.map(|s| s.code()),
            Some(tonic::Code::FailedPrecondition)
        );
    });
    restarted.child.kill().unwrap();
    restarted.child.wait().unwrap();
}

/// SIGTERM while a client holds a stream open without half-closing it (issue 9: the process
/// used to live until the client let go): health turns NOT_SERVING at once, the stream ends
/// with UNAVAILABLE after `--drain-timeout-s`, the session is finished (its trajectory
/// written) and the process exits.
#[test]
fn sigterm_drains_with_a_deadline() {
    let tmp = tempfile::tempdir().unwrap();
    let Some(mut server) = serve_with(tmp.path(), &["--drain-timeout-s", "2"]) else {
        return;
    };
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let ds = open_sequence(
        &dir,
        &OpenOptions {
            limit: Some(1),
            ..Default::default()
        },
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let pid = server.child.id().to_string();
    let (id, ended, health) = rt.block_on(async {
        let mut c = ReconstructionClient::connect(server.url.clone())
            .await
            .unwrap();
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: "test-request-id-held-open".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let (tx, rx) = mpsc::channel(4);
        tx.send(open_message(&created.session_id, &created.session_token))
            .await
            .unwrap();
        tx.send(frame_message(encode_frame(&ds, 0).unwrap()))
            .await
            .unwrap();
        let mut stream = c
            .stream_frames(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        // The answer to `open`, then to the frame.
        for _ in 0..2 {
            stream.message().await.unwrap().unwrap();
        }
        let status = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
        assert!(status.success());
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        let channel = tonic::transport::Channel::from_shared(server.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut h = tonic_health::pb::health_client::HealthClient::new(channel);
        let health = h
            .check(tonic_health::pb::HealthCheckRequest {
                service: "geogs.v1.Reconstruction".into(),
            })
            .await
            .unwrap()
            .into_inner()
            .status;
        // `tx` stays alive: the client never half-closes.
        let ended = tokio::time::timeout(std::time::Duration::from_secs(60), stream.message())
            .await
            .expect("the stream ends after the drain deadline");
        drop(tx);
        (created.session_id, ended, health)
    });
    assert_eq!(
        health,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
    );
    let code = ended.err().map(|s| s.code());
    assert_eq!(code, Some(tonic::Code::Unavailable));
    let start = std::time::Instant::now();
    let exit = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            start.elapsed().as_secs() < 60,
            "geogs serve still alive 60 s after its streams ended"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert!(exit.success(), "{exit:?}");
    let traj = tmp.path().join("sessions").join(&id).join("trajectory.tum");
    assert!(traj.is_file(), "the session was finished");
}

/// Issue 36, defect 3: client text reached the log unescaped, so a request for
/// `/v1/sessions/x%0A2026-… ERROR geogs: FORGED-LINE` wrote a line of its own, and ANSI
/// escapes in names reached the terminal. Every echoed string is quoted and escaped now (ids
/// over REST and gRPC, names), and `--log-format json` writes one JSON object per line.
#[test]
fn client_text_cannot_forge_log_lines() {
    const FORGED: &str = "2026-01-01T00:00:00Z ERROR geogs: FORGED-LINE";
    for format in ["text", "json"] {
        let tmp = tempfile::tempdir().unwrap();
        let Some(server) = serve_with(
            tmp.path(),
            &["--log-format", format, "--http", "127.0.0.1:0"],
        ) else {
            return;
        };
        let http = server.http.clone().unwrap();
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async {
            let r = reqwest::Client::new()
                .get(format!(
                    "{http}/v1/sessions/x%0A2026-01-01T00:00:00Z%20ERROR%20geogs:%20FORGED-LINE"
                ))
                .bearer_auth("0123456789abcdef")
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), 404);
            let mut c = ReconstructionClient::connect(server.url.clone())
                .await
                .unwrap();
            let e = c
                .get_session(proto::GetSessionRequest {
                    session_id: format!("x\n{FORGED}"),
                    session_token: "0123456789abcdef".into(),
                })
                .await
                .unwrap_err();
            assert_eq!(e.code(), tonic::Code::NotFound);
            // A flood of refusals costs the log a bounded number of lines (20 per 10 s).
            for i in 0..60 {
                let e = c
                    .get_session(proto::GetSessionRequest {
                        session_id: format!("flood-{i}"),
                        session_token: "0123456789abcdef".into(),
                    })
                    .await
                    .unwrap_err();
                assert_eq!(e.code(), tonic::Code::NotFound);
            }
            c.create_session(proto::CreateSessionRequest {
                request_id: format!("test-request-id-forge-{format}"),
                name: format!("name\n{FORGED}\u{1b}[31mred"),
                ..Default::default()
            })
            .await
            .unwrap();
        });
        // The server logs asynchronously: wait for the session's line.
        let mut log = String::new();
        for _ in 0..50 {
            log = server.stderr();
            if log.contains("session created") {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        assert!(log.contains("session created"), "{log}");
        assert!(
            log.contains("FORGED-LINE"),
            "the attempts are logged: {log}"
        );
        for line in log.lines() {
            assert!(!line.starts_with(FORGED), "forged line ({format}): {log}");
            assert!(!line.contains('\u{1b}'), "raw ESC ({format}): {line:?}");
            if format == "json" && line.starts_with('{') {
                let v: serde_json::Value =
                    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
                assert!(v["level"].is_string() && v["fields"].is_object(), "{line}");
            }
        }
        if format == "json" {
            assert!(
                log.lines().filter(|l| l.starts_with('{')).count() >= 3,
                "{log}"
            );
        }
        let refused = log.lines().filter(|l| l.contains("refused")).count();
        assert!(
            (1..=21).contains(&refused),
            "{refused} refusal lines: {log}"
        );
    }
}

/// Issue 37: SIGTERM while a session maps (here: a keyframe of a million steps, then a final
/// adjustment of a million) exits within the drain deadline + 5 s: at the deadline the
/// optimisation is cut short, the session is finished as it stands (every acknowledged
/// frame in its trajectory) and marked finishable, and a restarted server lists it so. The
/// close itself was asked with `return_at_once`, which answers CLOSING without waiting.
#[test]
fn sigterm_cuts_mapping_short_and_the_session_is_finishable() {
    const DRAIN_S: u64 = 2;
    let tmp = tempfile::tempdir().unwrap();
    let mut cfg = PipelineConfig::default();
    cfg.optim.iterations_per_keyframe = 1_000_000;
    cfg.final_iterations = 1_000_000;
    let drain = DRAIN_S.to_string();
    let Some(mut server) = common::spawn_serve(tmp.path(), &cfg, &["--drain-timeout-s", &drain])
    else {
        return;
    };
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60");
    let ds = open_sequence(
        &dir,
        &OpenOptions {
            limit: Some(4),
            ..Default::default()
        },
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (id, token, closing, close_s) = rt.block_on(async {
        let mut c = ReconstructionClient::connect(server.url.clone())
            .await
            .unwrap();
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: "test-request-id-cut-short".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let (tx, rx) = mpsc::channel(8);
        tx.send(open_message(&created.session_id, &created.session_token))
            .await
            .unwrap();
        for i in 0..ds.len() {
            tx.send(frame_message(encode_frame(&ds, i).unwrap()))
                .await
                .unwrap();
        }
        drop(tx);
        let mut stream = c
            .stream_frames(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let mut results = 0;
        while let Some(m) = stream.message().await.unwrap() {
            if let Some(proto::stream_frames_response::Message::Result(_)) = m.message {
                results += 1;
            }
        }
        assert_eq!(results, ds.len(), "every frame answered while mapping");
        let t0 = std::time::Instant::now();
        let info = c
            .close_session(proto::CloseSessionRequest {
                session_id: created.session_id.clone(),
                session_token: created.session_token.clone(),
                return_at_once: true,
            })
            .await
            .unwrap()
            .into_inner();
        (
            created.session_id,
            created.session_token,
            info.state,
            t0.elapsed().as_secs_f64(),
        )
    });
    assert_eq!(closing, proto::SessionState::Closing as i32);
    assert!(close_s < 5.0, "return_at_once took {close_s:.1} s");
    let pid = server.child.id().to_string();
    let term = std::time::Instant::now();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap()
        .success());
    let exit = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(
            term.elapsed().as_secs() < 60,
            "geogs serve still alive 60 s after SIGTERM"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let exit_s = term.elapsed().as_secs_f64();
    eprintln!("SIGTERM with a session mapping: exited after {exit_s:.2} s (drain {DRAIN_S} s)");
    assert!(exit.success(), "{exit:?}");
    assert!(
        exit_s < (DRAIN_S + 5) as f64,
        "exited {exit_s:.1} s after SIGTERM, the bound is drain + 5 s"
    );
    let sdir = tmp.path().join("sessions").join(&id);
    let traj = std::fs::read_to_string(sdir.join("trajectory.tum")).unwrap();
    assert_eq!(
        traj.lines().filter(|l| !l.starts_with('#')).count(),
        ds.len()
    );
    assert!(sdir.join("map.ply").is_file());
    let skipped: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sdir.join("finishable.json")).unwrap())
            .unwrap();
    assert!(skipped["keyframe_steps"].as_u64().unwrap() > 0, "{skipped}");
    assert_eq!(skipped["final_steps_planned"], 1_000_000, "{skipped}");
    assert!(
        skipped["final_steps_done"].as_u64().unwrap() < 1_000,
        "{skipped}"
    );

    // A restarted server lists it as closed and finishable.
    let Some(mut restarted) = common::spawn_serve(tmp.path(), &cfg, &[]) else {
        return;
    };
    let info = rt.block_on(async {
        let mut c = ReconstructionClient::connect(restarted.url.clone())
            .await
            .unwrap();
        c.get_session(proto::GetSessionRequest {
            session_id: id.clone(),
            session_token: token.clone(),
        })
        .await
        .unwrap()
        .into_inner()
    });
    assert_eq!(info.state, proto::SessionState::Closed as i32);
    assert!(info.finishable);
    assert_eq!(info.frames_processed, ds.len() as u64);
    restarted.child.kill().unwrap();
    restarted.child.wait().unwrap();
}
