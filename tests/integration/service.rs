//! The gRPC service over loopback, on lavapipe: concurrent sessions reproduce offline runs,
//! bad input gets its status without harming other sessions, vanished clients leave the
//! session usable.

use crate::common;

use std::net::SocketAddr;
use std::sync::Arc;

use geogs::dataset::Dataset;
use geogs::gpu::GpuContext;
use geogs::run::Preset;
use geogs::service::client::{
    encode_frame, frame_message, open_message, stream_dataset, StreamOptions,
};
use geogs::service::proto::{self, reconstruction_client::ReconstructionClient};
use geogs::service::{ServiceConfig, SessionManager};
use geogs::slam::pipeline::prepare_frame;
use geogs::slam::pipeline::{ConfigPatch, Pipeline, PipelineConfig};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

use common::{sample, test_pipeline};

struct Server {
    addr: SocketAddr,
    data: tempfile::TempDir,
    manager: Arc<SessionManager>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl Server {
    async fn start(ctx: Arc<GpuContext>, tweak: impl FnOnce(&mut ServiceConfig)) -> Server {
        let data = tempfile::tempdir().unwrap();
        let mut cfg = ServiceConfig {
            data_dir: data.path().to_path_buf(),
            pipeline_override: Some(ConfigPatch::whole(&test_pipeline())),
            ..Default::default()
        };
        tweak(&mut cfg);
        let manager = SessionManager::new(ctx, cfg);
        let (listener, addr) = geogs::service::bind("127.0.0.1:0".parse().unwrap())
            .await
            .unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let m = manager.clone();
        let task = tokio::spawn(async move {
            geogs::service::serve_grpc(
                m,
                listener,
                async {
                    let _ = stopped.await;
                },
                std::time::Duration::from_secs(1),
            )
            .await
            .unwrap();
        });
        Server {
            addr,
            data,
            manager,
            stop: Some(stop),
            task,
        }
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    async fn client(&self) -> ReconstructionClient<tonic::transport::Channel> {
        ReconstructionClient::connect(self.url()).await.unwrap()
    }

    async fn stop(mut self) {
        self.stop.take().unwrap().send(()).unwrap();
        self.task.await.unwrap();
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// Sessions map behind tracking; with the coverage keyframes off (their test needs an idle
/// mapper, so they depend on timing) the sessions' keyframes and final trajectories are the
/// in-line offline run's, whatever the timing of three sessions on one device.
#[test]
fn three_concurrent_sessions_match_offline_runs() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let n = 6;
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(sample(n));
    let cfg = PipelineConfig {
        coverage_keyframes: None,
        ..test_pipeline()
    };
    // Offline reference, processed frame by frame as the server does, then finished.
    let reference = {
        let k = ds.intrinsics().unwrap();
        let (_, work) = Preset::Fast.configure(&k);
        let mut p = Pipeline::new(ctx.clone(), work, cfg.clone());
        for i in 0..ds.len() {
            let f = ds.frame(i).unwrap();
            let input = prepare_frame(f.timestamp, f.rgb, f.depth, work.width, work.height);
            p.process(input).unwrap();
        }
        p.finish().unwrap();
        let out: Vec<_> = p.frames().iter().map(|o| (o.keyframe, o.t_cw)).collect();
        out
    };
    runtime().block_on(async {
        let patch = ConfigPatch::whole(&cfg);
        let server = Server::start(ctx.clone(), |c| c.pipeline_override = Some(patch)).await;
        let url = server.url();
        let runs: Vec<_> = (0..3)
            .map(|i| {
                let (url, ds) = (url.clone(), ds.clone());
                tokio::spawn(async move {
                    let opts = StreamOptions {
                        name: format!("session {i}"),
                        ..Default::default()
                    };
                    stream_dataset(&url, ds, &opts, |_| {}).await.unwrap()
                })
            })
            .collect();
        let mut ids = Vec::new();
        for run in runs {
            let summary = run.await.unwrap();
            assert_eq!(summary.results.len(), n);
            assert_eq!(
                summary.session.state,
                proto::SessionState::Closed as i32,
                "{:?}",
                summary.session
            );
            let dir = server.data.path().join(&summary.session_id);
            let written = std::fs::read_to_string(dir.join("trajectory.tum")).unwrap();
            let tum = geogs::trajectory::TrajectoryFormat::Tum;
            let trajectory = geogs::trajectory::Trajectory::parse(&written, tum).unwrap();
            assert_eq!(trajectory.len(), n);
            let mut worst_t = 0.0f64;
            let mut worst_r = 0.0f64;
            for (i, (r, (kf, t_cw))) in summary.results.iter().zip(&reference).enumerate() {
                assert_eq!(r.keyframe, *kf, "frame {}: keyframe decision differs", r.sequence);
                let off = trajectory.pose_cw(i).inverse() * *t_cw;
                worst_t = worst_t.max(off.translation.length());
                worst_r = worst_r.max(off.angle().to_degrees());
            }
            eprintln!(
                "session {}: worst pose difference to the offline run {worst_t:.2e} m, {worst_r:.2e}°",
                summary.session_id
            );
            // The same frames through the same pipeline: measured differences are at rounding
            // level (2e-17 m on lavapipe). Float-atomic gradient sums may be order-dependent
            // on other GPUs, so the bound is 1 mm / 0.05°, still far below the pipeline's own
            // error against the reference (mm-level) and far above rounding.
            assert!(worst_t < 1e-3 && worst_r < 0.05, "{worst_t} m, {worst_r}°");
            let dir = server.data.path().join(&summary.session_id);
            for f in ["trajectory.tum", "keyframes.tum", "map.ply"] {
                assert!(dir.join(f).exists(), "{f} missing for {}", summary.session_id);
            }
            ids.push(summary.session_id);
        }
        let listed = server
            .client()
            .await
            .list_sessions(proto::ListSessionsRequest::default())
            .await
            .unwrap()
            .into_inner();
        assert_eq!(listed.sessions.len(), 3);
        server.stop().await;
    });
}

/// A request id long enough for the server (it is a secret-equivalent), named for the test.
fn rid(name: &str) -> String {
    format!("test-request-id-{name}")
}

async fn create(
    c: &mut ReconstructionClient<tonic::transport::Channel>,
    request_id: &str,
) -> proto::CreateSessionResponse {
    create_limited(c, request_id, proto::SessionLimits::default()).await
}

/// Creates a session with its own (lower) limits.
async fn create_limited(
    c: &mut ReconstructionClient<tonic::transport::Channel>,
    request_id: &str,
    limits: proto::SessionLimits,
) -> proto::CreateSessionResponse {
    c.create_session(proto::CreateSessionRequest {
        request_id: rid(request_id),
        limits: Some(limits),
        ..Default::default()
    })
    .await
    .unwrap()
    .into_inner()
}

/// Sends `msgs` on a new stream and returns the results before the stream ended, and the
/// status it ended with (`None` = cleanly).
async fn exchange(
    c: &mut ReconstructionClient<tonic::transport::Channel>,
    msgs: Vec<proto::StreamFramesRequest>,
) -> (Vec<proto::FrameResult>, Option<tonic::Status>) {
    let (tx, rx) = mpsc::channel(msgs.len() + 1);
    for m in msgs {
        tx.send(m).await.unwrap();
    }
    drop(tx);
    let mut stream = match c.stream_frames(ReceiverStream::new(rx)).await {
        Ok(s) => s.into_inner(),
        Err(s) => return (Vec::new(), Some(s)),
    };
    let mut results = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(m)) => {
                if let Some(proto::stream_frames_response::Message::Result(r)) = m.message {
                    results.push(r);
                }
            }
            Ok(None) => return (results, None),
            Err(s) => return (results, Some(s)),
        }
    }
}

#[test]
fn bad_input_gets_its_status_and_other_sessions_go_on() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds = sample(3);
    runtime().block_on(async {
        let server = Server::start(ctx, |c| {
            c.max_sessions = 3;
            c.max_frame_bytes = 1 << 20;
        })
        .await;
        let mut c = server.client().await;
        // Health reports the service as serving.
        let mut health = tonic_health::pb::health_client::HealthClient::new(
            tonic::transport::Channel::from_shared(server.url())
                .unwrap()
                .connect()
                .await
                .unwrap(),
        );
        let h = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: "geogs.v1.Reconstruction".into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            h.status,
            tonic_health::pb::health_check_response::ServingStatus::Serving as i32
        );
        // Reflection lists the service (what grpcurl and Postman use).
        let channel = tonic::transport::Channel::from_shared(server.url())
            .unwrap()
            .connect()
            .await
            .unwrap();
        {
            use tonic_reflection::pb::v1::{
                server_reflection_client::ServerReflectionClient,
                server_reflection_request::MessageRequest,
                server_reflection_response::MessageResponse, ServerReflectionRequest,
            };
            let req = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut r = ServerReflectionClient::new(channel.clone())
                .server_reflection_info(tokio_stream::iter([req]))
                .await
                .unwrap()
                .into_inner();
            let msg = r.message().await.unwrap().unwrap().message_response;
            let Some(MessageResponse::ListServicesResponse(list)) = msg else {
                panic!("unexpected reflection answer {msg:?}");
            };
            let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
            assert!(names.contains(&"geogs.v1.Reconstruction"), "{names:?}");
        }
        // The session id comes back as metadata too, for proxies.
        let resp = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("good"),
                ..Default::default()
            })
            .await
            .unwrap();
        let header = resp
            .metadata()
            .get("x-session-id")
            .unwrap()
            .to_str()
            .unwrap();
        assert_eq!(header, resp.get_ref().session_id);
        let good = create(&mut c, "good").await;
        // Idempotent: the same request id gives the same session and token.
        let again = create(&mut c, "good").await;
        assert_eq!(
            (&again.session_id, &again.session_token),
            (&good.session_id, &good.session_token)
        );
        let (id, token) = (good.session_id.clone(), good.session_token.clone());
        let f0 = encode_frame(&ds, 0).unwrap();

        let code = |r: Option<tonic::Status>| r.map(|s| s.code());
        // Unknown session, missing and wrong tokens.
        let (_, s) = exchange(&mut c, vec![open_message("nope", &token)]).await;
        assert_eq!(code(s), Some(Code::NotFound));
        let (_, s) = exchange(&mut c, vec![open_message(&id, "")]).await;
        assert_eq!(code(s), Some(Code::Unauthenticated));
        let (_, s) = exchange(&mut c, vec![open_message(&id, "0123")]).await;
        assert_eq!(code(s), Some(Code::PermissionDenied));
        let err = c
            .get_session(proto::GetSessionRequest {
                session_id: id.clone(),
                session_token: "wrong".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::PermissionDenied);
        // First message not an `open`.
        let (_, s) = exchange(&mut c, vec![frame_message(f0.clone())]).await;
        assert_eq!(code(s), Some(Code::InvalidArgument));
        // Bad frames, each on its own stream; each ends the stream with its status.
        let with_image = |data: proto::image::Data| {
            let mut f = f0.clone();
            f.image = Some(proto::Image { data: Some(data) });
            f
        };
        let raw = |width, height, len| {
            with_image(proto::image::Data::RawRgb8(proto::RawRgb8 {
                width,
                height,
                data: vec![0; len],
            }))
        };
        let mut no_depth = f0.clone();
        no_depth.depth = None;
        let cases = [
            (
                "undecodable image",
                with_image(proto::image::Data::Encoded(b"\x89PNG garbage".to_vec())),
                Code::InvalidArgument,
            ),
            (
                "raw image of the wrong length",
                raw(320, 240, 100),
                Code::InvalidArgument,
            ),
            (
                "image of the wrong size",
                raw(10, 10, 300),
                Code::InvalidArgument,
            ),
            ("missing depth", no_depth, Code::InvalidArgument),
            (
                "oversize message (the session allows 1 MiB)",
                with_image(proto::image::Data::Encoded(vec![0; 1 << 20])),
                Code::ResourceExhausted,
            ),
        ];
        for (what, frame, expected) in cases {
            let msgs = vec![open_message(&id, &token), frame_message(frame)];
            let (_, s) = exchange(&mut c, msgs).await;
            assert_eq!(code(s.clone()), Some(expected), "{what}: {s:?}");
        }

        // None of it touched the session: good frames go through from sequence 0.
        let frames: Vec<_> = (0..3)
            .map(|i| frame_message(encode_frame(&ds, i).unwrap()))
            .collect();
        let mut msgs = vec![open_message(&id, &token)];
        msgs.extend(frames);
        let (results, s) = exchange(&mut c, msgs).await;
        assert!(s.is_none(), "{s:?}");
        assert_eq!(results.len(), 3);
        assert!(results[0].keyframe);
        // A repeated sequence number is refused.
        let (_, s) = exchange(
            &mut c,
            vec![
                open_message(&id, &token),
                frame_message(encode_frame(&ds, 1).unwrap()),
            ],
        )
        .await;
        assert_eq!(code(s), Some(Code::InvalidArgument));
        let info = c
            .get_session(proto::GetSessionRequest {
                session_id: id.clone(),
                session_token: token.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(info.frames_processed, 3);
        // Corrupt, short, small, depthless, oversize, repeated: six refused frames.
        assert_eq!(info.frames_dropped, 6, "{info:?}");

        // A session's Gaussian limit bounds the map (issue 9: it used to be checked against a
        // count the worker updated later, and a map limited to 100 grew to 1 961): the first
        // keyframe fills it, later frames are still tracked and the map does not grow.
        let limits = proto::SessionLimits {
            max_gaussians: 10,
            ..Default::default()
        };
        let small = create_limited(&mut c, "small", limits).await;
        let (sid, stoken) = (small.session_id.clone(), small.session_token.clone());
        let (r, s) = exchange(
            &mut c,
            vec![open_message(&sid, &stoken), frame_message(f0.clone())],
        )
        .await;
        // (Mapping runs behind tracking: the first result may come before its keyframe is
        // mapped.)
        assert!(
            s.is_none() && r.len() == 1 && r[0].gaussians <= 10,
            "{r:?} {s:?}"
        );
        let (r, s) = exchange(
            &mut c,
            vec![
                open_message(&sid, &stoken),
                frame_message(encode_frame(&ds, 1).unwrap()),
                frame_message(encode_frame(&ds, 2).unwrap()),
            ],
        )
        .await;
        assert!(s.is_none(), "{s:?}");
        assert_eq!(r.len(), 2);
        assert!(
            r.iter()
                .all(|r| r.gaussians <= 10 && r.map_full == (r.gaussians == 10)),
            "{r:?}"
        );
        let info = c
            .get_session(proto::GetSessionRequest {
                session_id: sid.clone(),
                session_token: stoken.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(
            info.gaussians <= 10 && info.frames_processed == 3,
            "{info:?}"
        );
        // A 1 s idle timeout closes a session (the server looks every few seconds; the test
        // also asks directly), which frees its slot.
        let limits = proto::SessionLimits {
            idle_timeout_s: 1,
            ..Default::default()
        };
        let idle = create_limited(&mut c, "idle", limits).await;
        std::thread::sleep(std::time::Duration::from_millis(1100));
        server.manager.close_idle().await;
        let mut state = 0;
        for _ in 0..100 {
            state = c
                .get_session(proto::GetSessionRequest {
                    session_id: idle.session_id.clone(),
                    session_token: idle.session_token.clone(),
                })
                .await
                .unwrap()
                .into_inner()
                .state;
            if state == proto::SessionState::Closed as i32 {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        assert_eq!(state, proto::SessionState::Closed as i32);
        // The Gaussian-limited session is closed by hand, freeing its slot too; its first
        // keyframe filled the map to the limit.
        let closed = c
            .close_session(proto::CloseSessionRequest {
                session_id: sid.clone(),
                session_token: stoken.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert!(closed.gaussians > 0 && closed.gaussians <= 10, "{closed:?}");

        // Session limit: 3 open sessions at most.
        create(&mut c, "second").await;
        create(&mut c, "third").await;
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("fourth"),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted);

        // Closing finishes the session; later frames are refused.
        let closed = c
            .close_session(proto::CloseSessionRequest {
                session_id: id.clone(),
                session_token: token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(closed.state, proto::SessionState::Closed as i32);
        let (_, s) = exchange(&mut c, vec![open_message(&id, &token)]).await;
        assert_eq!(code(s), Some(Code::FailedPrecondition));
        // A closed session frees its slot.
        create(&mut c, "fourth").await;

        // Draining: new sessions are refused with UNAVAILABLE.
        server.manager.shutdown().await;
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("late"),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::Unavailable);
        server.stop().await;
    });
}

#[test]
fn a_vanished_client_leaves_the_session_usable() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(sample(5));
    runtime().block_on(async {
        let server = Server::start(ctx, |_| {}).await;
        let mut c = server.client().await;
        let s = create(&mut c, "vanish").await;
        let (id, token) = (s.session_id.clone(), s.session_token.clone());
        {
            // Send two frames, read the first result and drop everything mid-stream.
            let (tx, rx) = mpsc::channel(4);
            tx.send(open_message(&id, &token)).await.unwrap();
            tx.send(frame_message(encode_frame(ds.as_ref(), 0).unwrap()))
                .await
                .unwrap();
            tx.send(frame_message(encode_frame(ds.as_ref(), 1).unwrap()))
                .await
                .unwrap();
            let mut stream = c
                .stream_frames(ReceiverStream::new(rx))
                .await
                .unwrap()
                .into_inner();
            let mut got = 0;
            while got < 1 {
                if let Some(proto::stream_frames_response::Message::Result(_)) =
                    stream.message().await.unwrap().unwrap().message
                {
                    got += 1;
                }
            }
            drop(stream);
            drop(tx);
        }
        // The server goes on serving: a fresh session streams fine, the old one resumes.
        let other = stream_dataset(&server.url(), ds.clone(), &StreamOptions::default(), |_| {})
            .await
            .unwrap();
        assert_eq!(other.results.len(), 5);
        let mut msgs = vec![open_message(&id, &token)];
        for i in 2..5 {
            msgs.push(frame_message(encode_frame(ds.as_ref(), i).unwrap()));
        }
        let (results, status) = exchange(&mut c, msgs).await;
        assert!(status.is_none(), "{status:?}");
        assert_eq!(
            results.iter().map(|r| r.sequence).collect::<Vec<_>>(),
            vec![2, 3, 4]
        );
        assert_eq!(
            results.last().unwrap().index,
            4,
            "both earlier frames were kept"
        );
        let closed = c
            .close_session(proto::CloseSessionRequest {
                session_id: id.clone(),
                session_token: token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(closed.frames_processed, 5);
        let traj =
            std::fs::read_to_string(server.data.path().join(&id).join("trajectory.tum")).unwrap();
        assert_eq!(traj.lines().filter(|l| !l.starts_with('#')).count(), 5);
        server.stop().await;
    });
}

/// Regression for the token theft through idempotency (issue 9, defect 1): listings carry no
/// request id and no server path, a repeated request id with other parameters gets no token,
/// guessable request ids and unbounded names are refused, and echoed input is cut short.
#[test]
fn listings_leak_no_secret_and_request_ids_are_checked() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    runtime().block_on(async {
        let server = Server::start(ctx, |_| {}).await;
        let mut c = server.client().await;
        let request_id = geogs::service::session::random_hex();
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: request_id.clone(),
                name: "victim".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        // The owner sees its request id and log path.
        let own = created.session.clone().unwrap();
        assert_eq!(own.request_id, request_id);
        assert!(!own.log_path.is_empty());

        // Anyone may list, but a listing holds nothing that returns a token.
        let listed = c
            .list_sessions(proto::ListSessionsRequest::default())
            .await
            .unwrap()
            .into_inner();
        assert_eq!(listed.sessions.len(), 1);
        let seen = &listed.sessions[0];
        assert_eq!(seen.session_id, created.session_id);
        assert_eq!(seen.name, "victim");
        assert!(seen.request_id.is_empty(), "listed {:?}", seen.request_id);
        assert!(seen.log_path.is_empty(), "listed {:?}", seen.log_path);
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: seen.request_id.clone(),
                name: "victim".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument);

        // The same request id with other parameters: refused, naming the difference, no token.
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: request_id.clone(),
                name: "thief".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::AlreadyExists);
        assert!(err.message().contains("name"), "{}", err.message());
        assert!(!err.message().contains(&created.session_token));
        // The same parameters: the same session and token (idempotency still holds).
        let again = c
            .create_session(proto::CreateSessionRequest {
                request_id: request_id.clone(),
                name: "victim".into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(again.session_id, created.session_id);
        assert_eq!(again.session_token, created.session_token);

        // Short (guessable) and oversize request ids, oversize names.
        for (id, name) in [
            ("1".to_string(), String::new()),
            ("x".repeat(129), String::new()),
            (rid("long-name"), "n".repeat(257)),
        ] {
            let err = c
                .create_session(proto::CreateSessionRequest {
                    request_id: id.clone(),
                    name,
                    ..Default::default()
                })
                .await
                .unwrap_err();
            assert_eq!(err.code(), Code::InvalidArgument, "{id:.20}");
            assert!(err.message().len() < 200, "{}", err.message());
        }

        // A 1 MB session id is not echoed whole: NOT_FOUND, not RESOURCE_EXHAUSTED.
        let huge = "s".repeat(1 << 20);
        let err = c
            .get_session(proto::GetSessionRequest {
                session_id: huge,
                session_token: "t".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::NotFound);
        assert!(err.message().len() < 200, "{} bytes", err.message().len());

        // The session log names the request id only by its digest (read while the session is
        // open: an empty session's folder goes when it closes).
        let path = server
            .data
            .path()
            .join(&created.session_id)
            .join("session.mcap");
        let mut log = geogs::service::recorder::read_frames(&path);
        for _ in 0..50 {
            if log.is_ok() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
            log = geogs::service::recorder::read_frames(&path);
        }
        let log = log.unwrap();
        assert!(log.session.get("request_id").is_none(), "{}", log.session);
        assert_eq!(
            log.session["request_id_sha256"],
            geogs::service::session::sha256_hex(&request_id)
        );
        assert!(!log.session.to_string().contains(&request_id));
        server.stop().await;
    });
}

/// A monocular session (PRIOR_VGGT, no depth, no intrinsics) on a test-built model with
/// VGGT's contract: frames are answered at once (pending until their window's prior runs,
/// which maps behind them), resolved keyframes come as revisions, close writes every frame's
/// pose, and the log records the prior's depth and camera. A server without a model refuses
/// such sessions with FAILED_PRECONDITION.
#[test]
fn monocular_session_runs_on_the_vggt_prior() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let Some(model) = common::tiny_vggt(dir.path(), "tiny.onnx", &[]) else {
        return;
    };
    let model = Arc::new(geogs::prior::vggt::VggtModel::load(&model, Default::default()).unwrap());
    let ds = sample(10);
    runtime().block_on(async {
        let bare = Server::start(ctx.clone(), |_| {}).await;
        let err = bare
            .client()
            .await
            .create_session(proto::CreateSessionRequest {
                request_id: rid("monocular-refused"),
                prior: proto::Prior::Vggt as i32,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition);
        assert!(err.message().contains("--model vggt="), "{}", err.message());
        bare.stop().await;

        let server = Server::start(ctx, |c| {
            c.vggt = Some(model);
            let mut p = test_pipeline();
            p.window = 2;
            p.keyframe_threshold_px = 15.0;
            c.pipeline_override = Some(ConfigPatch::whole(&p));
        })
        .await;
        let mut c = server.client().await;
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("monocular"),
                prior: proto::Prior::Vggt as i32,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            created.session.as_ref().unwrap().prior,
            proto::Prior::Vggt as i32
        );
        let mut msgs = vec![open_message(&created.session_id, &created.session_token)];
        for i in 0..ds.len() {
            let mut f = encode_frame(&ds, i).unwrap();
            f.depth = None;
            f.intrinsics = None;
            msgs.push(frame_message(f));
        }
        let (results, status) = exchange(&mut c, msgs).await;
        assert!(status.is_none(), "{status:?}");
        assert_eq!(results.len(), ds.len());
        let sources: Vec<&str> = results.iter().map(|r| r.tracking.as_str()).collect();
        assert!(sources.contains(&"pending"), "{sources:?}");
        // No answer waits for a window's prior: keyframes are answered before it runs.
        assert!(!sources.contains(&"prior"), "{sources:?}");
        // A frame of another size is refused and changes nothing.
        let mut small = encode_frame(&ds, 0).unwrap();
        small.sequence = 100;
        small.depth = None;
        small.intrinsics = None;
        small.image = Some(proto::Image {
            data: Some(proto::image::Data::RawRgb8(proto::RawRgb8 {
                width: 4,
                height: 4,
                data: vec![0; 48],
            })),
        });
        let (_, status) = exchange(
            &mut c,
            vec![
                open_message(&created.session_id, &created.session_token),
                frame_message(small),
            ],
        )
        .await;
        assert_eq!(status.map(|s| s.code()), Some(Code::InvalidArgument));

        let closed = c
            .close_session(proto::CloseSessionRequest {
                session_id: created.session_id.clone(),
                session_token: created.session_token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(closed.state, proto::SessionState::Closed as i32);
        assert!(closed.gaussians > 0);
        let dir = server.data.path().join(&created.session_id);
        let traj = std::fs::read_to_string(dir.join("trajectory.tum")).unwrap();
        assert_eq!(
            traj.lines().filter(|l| !l.starts_with('#')).count(),
            ds.len()
        );
        // The log has the prior's depth and camera for every keyframe.
        let bytes = std::fs::read(dir.join("session.mcap")).unwrap();
        let mut topics = std::collections::HashMap::<String, usize>::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            *topics.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
        }
        let keyframes = closed.keyframes as usize;
        assert!(keyframes >= 2, "{closed:?}");
        assert_eq!(topics.get("/prior/depth"), Some(&keyframes), "{topics:?}");
        assert_eq!(topics.get("/prior/calibration"), Some(&keyframes));
        assert!(!topics.contains_key("/camera/depth"));
        server.stop().await;
    });
}

/// A monocular session on the evaluation-only reference prior (PRIOR_REFERENCE, the server's
/// dataset) maps behind tracking: every frame is answered, in order, none with the window's
/// prior (keyframes are answered before it runs); the resolved keyframes come as revisions
/// (`mapped_indices`, every one a keyframe answered earlier); close writes every frame's pose
/// and the log holds the prior's depth for every keyframe. A server without a reference
/// dataset refuses such sessions with FAILED_PRECONDITION.
#[test]
fn reference_prior_sessions_map_behind_tracking() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds = sample(12);
    runtime().block_on(async {
        let bare = Server::start(ctx.clone(), |_| {}).await;
        let err = bare
            .client()
            .await
            .create_session(proto::CreateSessionRequest {
                request_id: rid("reference-refused"),
                prior: proto::Prior::Reference as i32,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition);
        assert!(
            err.message().contains("--reference-prior"),
            "{}",
            err.message()
        );
        bare.stop().await;

        let server = Server::start(ctx, |c| {
            c.reference_prior = Some(geogs::service::session::ReferencePriorSource {
                dataset: Arc::new(sample(12)),
                params: Default::default(),
            });
            let mut p = test_pipeline();
            p.window = 2;
            p.keyframe_threshold_px = 15.0;
            c.pipeline_override = Some(ConfigPatch::whole(&p));
        })
        .await;
        let mut c = server.client().await;
        let created = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("reference"),
                prior: proto::Prior::Reference as i32,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let mut msgs = vec![open_message(&created.session_id, &created.session_token)];
        for i in 0..ds.len() {
            let mut f = encode_frame(&ds, i).unwrap();
            (f.depth, f.intrinsics) = (None, None);
            msgs.push(frame_message(f));
        }
        let (results, status) = exchange(&mut c, msgs).await;
        assert!(status.is_none(), "{status:?}");
        let indices: Vec<u64> = results.iter().map(|r| r.index).collect();
        assert_eq!(indices, (0..ds.len() as u64).collect::<Vec<_>>());
        let sources: Vec<&str> = results.iter().map(|r| r.tracking.as_str()).collect();
        assert!(sources.contains(&"pending"), "{sources:?}");
        assert!(!sources.contains(&"prior"), "{sources:?}");
        let keyframes: Vec<u64> = results
            .iter()
            .filter(|r| r.keyframe)
            .map(|r| r.index)
            .collect();
        for r in &results {
            if let Some(u) = &r.keyframes_updated {
                for m in &u.mapped_indices {
                    assert!(keyframes.contains(m) && *m <= r.index, "{m} at {}", r.index);
                }
            }
        }
        let closed = c
            .close_session(proto::CloseSessionRequest {
                session_id: created.session_id.clone(),
                session_token: created.session_token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(closed.state, proto::SessionState::Closed as i32);
        assert_eq!(closed.keyframes as usize, keyframes.len());
        assert!(keyframes.len() >= 3, "{keyframes:?}");
        let dir = server.data.path().join(&created.session_id);
        let traj = std::fs::read_to_string(dir.join("trajectory.tum")).unwrap();
        assert_eq!(
            traj.lines().filter(|l| !l.starts_with('#')).count(),
            ds.len()
        );
        let bytes = std::fs::read(dir.join("session.mcap")).unwrap();
        let depths = mcap::MessageStream::new(&bytes)
            .unwrap()
            .filter(|m| m.as_ref().unwrap().channel.topic == "/prior/depth")
            .count();
        assert_eq!(depths, keyframes.len());
        server.stop().await;
    });
}

/// Issue 9, defect 3 and the doubtful items: listings come in pages; sessions that never
/// stream give their slot back after the short unused timeout; finished sessions leave memory
/// after the retention (their request ids are then refused, never a new session); timestamps
/// must increase.
#[test]
fn listings_page_unused_sessions_close_and_finished_ones_leave_memory() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds = sample(2);
    runtime().block_on(async {
        let server = Server::start(ctx, |c| {
            c.unused_timeout = std::time::Duration::from_millis(300);
            c.closed_retention = std::time::Duration::ZERO;
        })
        .await;
        let mut c = server.client().await;
        let mut created = Vec::new();
        for i in 0..5 {
            created.push(create(&mut c, &format!("page-{i}")).await);
        }
        // Pages of two, in creation order, every session once.
        let mut seen = Vec::new();
        let mut token = String::new();
        let mut pages = 0;
        loop {
            let page = c
                .list_sessions(proto::ListSessionsRequest {
                    page_size: 2,
                    page_token: token.clone(),
                })
                .await
                .unwrap()
                .into_inner();
            pages += 1;
            assert!(page.sessions.len() <= 2);
            seen.extend(page.sessions.into_iter().map(|s| s.session_id));
            if page.next_page_token.is_empty() {
                break;
            }
            token = page.next_page_token;
        }
        let ids: Vec<_> = created.iter().map(|s| s.session_id.clone()).collect();
        assert_eq!((pages, &seen), (3, &ids));
        let err = c
            .list_sessions(proto::ListSessionsRequest {
                page_size: 2,
                page_token: "not a token".into(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());

        // The first session streams; a repeated timestamp is refused.
        let (s0, t0) = (&created[0].session_id, &created[0].session_token);
        let f0 = encode_frame(&ds, 0).unwrap();
        let mut f1 = encode_frame(&ds, 1).unwrap();
        f1.timestamp = f0.timestamp;
        let (results, status) = exchange(
            &mut c,
            vec![open_message(s0, t0), frame_message(f0), frame_message(f1)],
        )
        .await;
        assert_eq!(results.len(), 1);
        let status = status.expect("the repeated timestamp ends the stream");
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(
            status.message().contains("timestamp"),
            "{}",
            status.message()
        );

        // The four that never streamed are closed after the unused timeout, then evicted
        // (retention 0); the streaming one stays.
        tokio::time::sleep(std::time::Duration::from_millis(400)).await;
        server.manager.close_idle().await;
        let listed = c
            .list_sessions(proto::ListSessionsRequest::default())
            .await
            .unwrap()
            .into_inner();
        let left: Vec<_> = listed.sessions.iter().map(|s| &s.session_id).collect();
        assert_eq!(left, vec![s0]);
        let gone = &created[1];
        let err = c
            .get_session(proto::GetSessionRequest {
                session_id: gone.session_id.clone(),
                session_token: gone.session_token.clone(),
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::NotFound);
        // It never took a frame: its folder went with it (create/close churn leaves nothing).
        assert!(!server.data.path().join(&gone.session_id).exists());
        // Its request id does not make a new session.
        let err = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("page-1"),
                limits: Some(proto::SessionLimits::default()),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::FailedPrecondition, "{}", err.message());
        server.stop().await;
    });
}

/// Loop closure over the service (issue 11): the sample's frames 0, 10, …, 40 and back to 0
/// with drift injected into the keyframes. The results say which keyframes closed a loop and
/// how long each correction took, the counts only grow, the session's state reports them,
/// and the log has one `/loops` record per correction whose edges join the backward half to
/// the forward half, followed by corrected keyframe poses.
#[test]
fn loops_close_over_the_service_and_reach_results_state_and_log() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds = common::half_sample(41);
    let order: Vec<usize> = (0..=40)
        .step_by(10)
        .chain((0..=30).rev().step_by(10))
        .collect();
    let mut cfg = test_pipeline();
    cfg.keyframe_threshold_px = 0.0; // every frame a keyframe
    cfg.window = 2;
    cfg.optim.iterations_per_keyframe = 2;
    cfg.final_iterations = 0;
    cfg.loop_closure.global_steps_per_keyframe = 1;
    cfg.inject_drift = Some(geogs::slam::pipeline::DriftInjection { rate: 0.3, seed: 3 });
    runtime().block_on(async {
        let server = Server::start(ctx, |c| {
            c.pipeline_override = Some(ConfigPatch::whole(&cfg))
        })
        .await;
        let mut c = server.client().await;
        // Back-pressure: every frame is a keyframe and each must be mapped in line for the
        // loops to close where this test expects them (skip-keyframes would hold them).
        let s = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("loops"),
                overload: proto::Overload::Block as i32,
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let mut msgs = vec![open_message(&s.session_id, &s.session_token)];
        for (n, &i) in order.iter().enumerate() {
            let mut f = encode_frame(&ds, i).unwrap();
            // Increasing, as a stream's must be, also when the frames play back.
            f.timestamp = n as f64;
            f.sequence = n as u64;
            msgs.push(frame_message(f));
        }
        let (results, status) = exchange(&mut c, msgs).await;
        assert!(status.is_none(), "{status:?}");
        assert_eq!(results.len(), order.len());
        let closed: Vec<&proto::FrameResult> = results.iter().filter(|r| r.loop_closed).collect();
        assert!(!closed.is_empty(), "no loop closed: {results:?}");
        for r in &results {
            let l = r.loops.as_ref().unwrap();
            assert!(l.accepted <= l.found && l.found + l.accepted >= l.corrections);
            assert_eq!(r.loop_closed, r.loop_correction_ms > 0.0, "{r:?}");
            // Only the backward half revisits.
            assert!(
                !r.loop_closed || r.index as usize >= order.len() / 2,
                "{r:?}"
            );
        }
        // Mapping runs behind tracking: a result reports the corrections that mapping made
        // since the previous one (there may be several).
        for w in results.windows(2) {
            let (a, b) = (w[0].loops.clone().unwrap(), w[1].loops.clone().unwrap());
            assert!(b.found >= a.found && b.rejected >= a.rejected);
            assert_eq!(
                b.corrections > a.corrections,
                w[1].loop_closed,
                "{:?}",
                w[1]
            );
        }
        let last = results.last().unwrap().loops.clone().unwrap();
        assert!(last.corrections as usize >= closed.len());
        assert!(last.accepted >= 1);
        let max = closed
            .iter()
            .map(|r| r.loop_correction_ms)
            .fold(0.0, f64::max);
        assert_eq!(last.max_correction_ms, max);

        let info = c
            .get_session(proto::GetSessionRequest {
                session_id: s.session_id.clone(),
                session_token: s.session_token.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(info.loops, Some(last.clone()));
        let m = server.manager.metrics();
        let counted = || {
            m.loop_corrections
                .load(std::sync::atomic::Ordering::Relaxed) as usize
        };
        assert_eq!(counted(), last.corrections as usize);
        let info = c
            .close_session(proto::CloseSessionRequest {
                session_id: s.session_id.clone(),
                session_token: s.session_token.clone(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        // Corrections mapping made after the last frame's result are counted and logged at
        // the close.
        let total = info.loops.unwrap().corrections as usize;
        assert!(total >= last.corrections as usize);
        assert_eq!(counted(), total);

        // The log: a /loops record per correction, each followed by the keyframe poses.
        let bytes =
            std::fs::read(server.data.path().join(&s.session_id).join("session.mcap")).unwrap();
        let mut records = Vec::new();
        let mut keyframes_after_loop = 0;
        let mut expect_keyframes = false;
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            match m.channel.topic.as_str() {
                "/loops" => {
                    assert_eq!(m.channel.message_encoding, "json");
                    records.push(serde_json::from_slice::<serde_json::Value>(&m.data).unwrap());
                    expect_keyframes = true;
                }
                "/keyframes" if expect_keyframes => {
                    keyframes_after_loop += 1;
                    expect_keyframes = false;
                }
                _ => {}
            }
        }
        // One record per result that closed loops, and one at the close for later ones.
        let late = usize::from(total > last.corrections as usize);
        assert_eq!(
            (records.len(), keyframes_after_loop),
            (closed.len() + late, closed.len() + late)
        );
        let final_record = records.last().unwrap();
        let edges = final_record["edges"].as_array().unwrap();
        assert_eq!(
            edges.len() as u64,
            final_record["accepted"].as_u64().unwrap()
        );
        for e in edges {
            let (q, m) = (
                e["query_frame"].as_u64().unwrap(),
                e["matched_frame"].as_u64().unwrap(),
            );
            assert!(q as usize >= order.len() / 2 && m < q, "{e}");
            // The two frames show about the same place.
            let apart = order[q as usize].abs_diff(order[m as usize]);
            assert!(apart <= 10, "{e}");
            assert!(e["inlier_fraction"].as_f64().unwrap() >= 0.3, "{e}");
        }
        server.stop().await;
    });
}

/// `--model megaloc=…` (ServiceConfig::megaloc): RGB-D sessions recognise places with the
/// shared model, and say so in their state; without it, the model-free descriptor.
#[test]
fn sessions_use_the_served_megaloc_model() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let Some(model) = common::tiny_megaloc(dir.path(), "megaloc.onnx", &[]) else {
        return;
    };
    let model =
        Arc::new(geogs::prior::megaloc::MegaLocModel::load(&model, Default::default()).unwrap());
    let ds = sample(3);
    runtime().block_on(async {
        for (megaloc, name) in [(Some(model), "megaloc"), (None, "gradient-thumbnail")] {
            let server = Server::start(ctx.clone(), |c| c.megaloc = megaloc).await;
            let mut c = server.client().await;
            let s = create(&mut c, name).await;
            let mut msgs = vec![open_message(&s.session_id, &s.session_token)];
            for i in 0..ds.len() {
                msgs.push(frame_message(encode_frame(&ds, i).unwrap()));
            }
            let (results, status) = exchange(&mut c, msgs).await;
            assert!(status.is_none(), "{status:?}");
            let loops = results.last().unwrap().loops.clone().unwrap();
            assert_eq!(loops.place_descriptor, name);
            let info = c
                .get_session(proto::GetSessionRequest {
                    session_id: s.session_id.clone(),
                    session_token: s.session_token.clone(),
                })
                .await
                .unwrap()
                .into_inner();
            assert_eq!(info.loops.unwrap().place_descriptor, name);
            server.stop().await;
        }
    });
}

/// 64×48 RGB-D frames of a textured plane 1.5 m away, for tests that need many cheap frames.
fn plane_frame(sequence: u64) -> proto::StreamFramesRequest {
    let (w, h) = (64u32, 48u32);
    let rgb: Vec<u8> = (0..w * h)
        .flat_map(|i| {
            let (x, y) = (i % w, i / w);
            [(x * 4) as u8, (y * 5) as u8, ((x ^ y) * 7) as u8]
        })
        .collect();
    let depth: Vec<u8> = (0..w * h).flat_map(|_| 1.5f32.to_le_bytes()).collect();
    proto::StreamFramesRequest {
        message: Some(proto::stream_frames_request::Message::Frame(proto::Frame {
            sequence,
            timestamp: sequence as f64 / 30.0,
            image: Some(proto::Image {
                data: Some(proto::image::Data::RawRgb8(proto::RawRgb8 {
                    width: w,
                    height: h,
                    data: rgb,
                })),
            }),
            depth: Some(proto::Depth {
                data: Some(proto::depth::Data::RawF32(proto::RawDepthF32 {
                    width: w,
                    height: h,
                    data: depth,
                })),
            }),
            intrinsics: Some(plane_camera()),
        })),
    }
}

fn plane_camera() -> proto::Intrinsics {
    proto::Intrinsics {
        fx: 60.0,
        fy: 60.0,
        cx: 32.0,
        cy: 24.0,
        width: 64,
        height: 48,
    }
}

/// Issue 36, defect 2: a client that sends 200 frames on a 1 KB HTTP/2 stream window and reads
/// only afterwards got 137 results and a clean end. Now every frame is answered by its result
/// or inside a `gap`, in order, the gap's results are kept by the session, and the stream
/// (in flight, quiet on the client's side) outlives the idle-connection timeout.
#[test]
fn a_slow_reader_gets_a_gap_and_every_frame_is_accounted_for() {
    use std::time::Duration;
    const N: u64 = 200;
    let Some(ctx) = common::gpu() else {
        return;
    };
    runtime().block_on(async {
        let server = Server::start(ctx, |c| {
            c.connections.idle_timeout = Duration::from_secs(1);
        })
        .await;
        let mut c = server.client().await;
        let s = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("slow-reader"),
                intrinsics: Some(plane_camera()),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let slow = tonic::transport::Endpoint::from_shared(server.url())
            .unwrap()
            .initial_stream_window_size(Some(1024))
            .connect()
            .await
            .unwrap();
        let (tx, rx) = mpsc::channel(N as usize + 1);
        tx.send(open_message(&s.session_id, &s.session_token))
            .await
            .unwrap();
        for i in 0..N {
            tx.send(plane_frame(i)).await.unwrap();
        }
        let mut stream = ReconstructionClient::new(slow)
            .stream_frames(ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        // Read nothing until the session has processed every frame.
        let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
        loop {
            let info = c
                .get_session(proto::GetSessionRequest {
                    session_id: s.session_id.clone(),
                    session_token: s.session_token.clone(),
                })
                .await
                .unwrap()
                .into_inner();
            if info.frames_processed == N {
                break;
            }
            assert!(tokio::time::Instant::now() < deadline, "{info:?}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        let (mut next, mut gaps) = (0u64, Vec::new());
        while next < N {
            let m = tokio::time::timeout(Duration::from_secs(30), stream.message())
                .await
                .expect("every frame is answered or announced as left out")
                .unwrap()
                .unwrap();
            match m.message {
                Some(proto::stream_frames_response::Message::Result(r)) => {
                    assert_eq!(r.sequence, next, "results in order");
                    next += 1;
                }
                Some(proto::stream_frames_response::Message::Gap(g)) => {
                    assert_eq!(g.from_sequence, next, "{g:?}");
                    assert_eq!(g.count, g.to_sequence - g.from_sequence + 1, "{g:?}");
                    next = g.to_sequence + 1;
                    gaps.push(g);
                }
                _ => {}
            }
        }
        assert!(!gaps.is_empty(), "a reader this slow misses answers");
        drop(tx);
        assert!(stream.message().await.unwrap().is_none(), "a clean end");
        // What the gap left out is kept.
        let session = server.manager.get(&s.session_id, &s.session_token).unwrap();
        for g in &gaps {
            let (kept, oldest) = session.results(g.from_sequence, 1000);
            assert_eq!(oldest, Some(0));
            let seqs: Vec<u64> = kept
                .iter()
                .map(|r| r.sequence)
                .take(g.count as usize)
                .collect();
            assert_eq!(seqs, (g.from_sequence..=g.to_sequence).collect::<Vec<_>>());
        }
        let metrics = server.manager.metrics();
        let gapped = metrics
            .results_gapped
            .load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(gapped, gaps.iter().map(|g| g.count).sum::<u64>());
        server.stop().await;
    });
}

/// Issue 36's other gRPC findings: a frame refused from its header against its own camera
/// when the session has none yet; one status (RESOURCE_EXHAUSTED) for a message over the
/// decoding limit on every call; a stream that never opens ends; session creation is rate
/// limited per client (a repeated request id is not a new session); an empty session leaves
/// no folder behind.
#[test]
fn hostile_grpc_calls_get_one_answer_each() {
    use std::time::Duration;
    let Some(ctx) = common::gpu() else {
        return;
    };
    runtime().block_on(async {
        let server = Server::start(ctx, |c| {
            c.max_frame_bytes = 64 << 10;
            c.open_timeout = Duration::from_millis(500);
            c.create_rate = Some((0.01, 3));
        })
        .await;
        let mut c = server.client().await;
        // A PNG whose header says 4096×4096 under a frame camera of 64×48, on a session
        // created without one: refused from the header, nothing decoded.
        let no_camera = create(&mut c, "no-camera").await;
        let mut bomb = Vec::new();
        ::image::RgbImage::new(1, 1)
            .write_to(
                &mut std::io::Cursor::new(&mut bomb),
                ::image::ImageFormat::Png,
            )
            .unwrap();
        bomb[16..20].copy_from_slice(&4096u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&4096u32.to_be_bytes());
        // The IHDR chunk's CRC (over its type and data), so the header reads as valid.
        let crc = bomb[12..29].iter().fold(!0u32, |mut c, &b| {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    (c >> 1) ^ 0xedb8_8320
                } else {
                    c >> 1
                };
            }
            c
        });
        bomb[29..33].copy_from_slice(&(!crc).to_be_bytes());
        let Some(proto::stream_frames_request::Message::Frame(mut f)) = plane_frame(0).message
        else {
            unreachable!()
        };
        f.image = Some(proto::Image {
            data: Some(proto::image::Data::Encoded(bomb)),
        });
        let frame = proto::StreamFramesRequest {
            message: Some(proto::stream_frames_request::Message::Frame(f)),
        };
        let (_, status) = exchange(
            &mut c,
            vec![
                open_message(&no_camera.session_id, &no_camera.session_token),
                frame,
            ],
        )
        .await;
        let status = status.unwrap();
        assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
        let m = status.message();
        assert!(
            m.contains("4096x4096") && m.contains("64x48") && m.contains("from its header"),
            "{m}"
        );
        // Over the decoding limit: the same status for unary calls as for frames.
        let e = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("big-name"),
                name: "n".repeat(100 << 10),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        let e = c
            .get_session(proto::GetSessionRequest {
                session_id: "i".repeat(100 << 10),
                session_token: String::new(),
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        // A stream that never sends `open` ends at the open timeout.
        let (_tx, rx) = mpsc::channel::<proto::StreamFramesRequest>(1);
        let t0 = std::time::Instant::now();
        let r = tokio::time::timeout(
            Duration::from_secs(10),
            c.stream_frames(ReceiverStream::new(rx)),
        )
        .await
        .expect("the server ends a stream that never opens");
        let e = r.unwrap_err();
        assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
        assert!(t0.elapsed() < Duration::from_secs(5));
        // An empty session closes without leaving its folder.
        let empty = create(&mut c, "empty").await;
        let dir = server.data.path().join(&empty.session_id);
        assert!(dir.is_dir());
        c.close_session(proto::CloseSessionRequest {
            session_id: empty.session_id.clone(),
            session_token: empty.session_token.clone(),
            ..Default::default()
        })
        .await
        .unwrap();
        assert!(!dir.exists(), "an empty session's folder stays");
        // Three sessions were created (burst 3): the next new one is refused, a repeated
        // request id is still answered.
        create(&mut c, "third").await;
        let e = c
            .create_session(proto::CreateSessionRequest {
                request_id: rid("one-too-many"),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("retry in"), "{}", e.message());
        let again = create(&mut c, "empty").await;
        assert_eq!(again.session_id, empty.session_id);
        server.stop().await;
    });
}

/// Mapping runs behind tracking (10 steps per keyframe: far slower than tracking on lavapipe): every frame is
/// answered, in order, while keyframes wait to be mapped; the revisions of the keyframes that
/// mapping moved reach the client in later results; and a close while mapping is behind maps
/// what is left and loses no frame or keyframe.
#[test]
fn results_do_not_wait_for_mapping_and_revisions_reach_the_client() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let n = 10;
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(common::half_sample(n));
    let mut cfg = test_pipeline();
    cfg.optim.iterations_per_keyframe = 10;
    // Keyframes every few frames: a keyframe past the limit waits for the mapper, and the
    // revisions of the keyframes mapped meanwhile come with the results after it.
    cfg.keyframe_threshold_px = 8.0;
    runtime().block_on(async {
        let patch = ConfigPatch::whole(&cfg);
        let server = Server::start(ctx, |c| c.pipeline_override = Some(patch)).await;
        // Back-pressure (`block`): keyframes past the limit wait, none is held, so every
        // keyframe is flagged in its own result (the held keyframes of the default are tested
        // in `slam::live`).
        let opts = StreamOptions {
            window: 16,
            overload: Some(geogs::slam::live::Overload::Block),
            ..Default::default()
        };
        let summary = stream_dataset(&server.url(), ds, &opts, |_| {})
            .await
            .unwrap();
        let results = &summary.results;
        assert_eq!(results.len(), n);
        assert!(results
            .iter()
            .enumerate()
            .all(|(i, r)| r.sequence == i as u64));
        let keyframes: Vec<u64> = results
            .iter()
            .filter(|r| r.keyframe)
            .map(|r| r.index)
            .collect();
        assert!(keyframes.len() >= 4, "{keyframes:?}");
        let lag_max = results.iter().map(|r| r.mapping_lag).max().unwrap();
        assert!(lag_max >= 1, "mapping never fell behind tracking");
        assert!(
            lag_max <= 2,
            "more keyframes waited than the default limit: {lag_max}"
        );
        // Revisions: of keyframes only, each mapped keyframe reported once, in order.
        let mut mapped = Vec::new();
        let mut moved = 0;
        for r in results {
            let Some(u) = &r.keyframes_updated else {
                continue;
            };
            assert!(
                u.keyframes.iter().all(|k| keyframes.contains(&k.index)),
                "{u:?}"
            );
            mapped.extend(u.mapped_indices.iter().copied());
            for k in &u.keyframes {
                let first = results[k.index as usize].pose.unwrap();
                let now = k.pose.unwrap();
                moved += usize::from((first.tx - now.tx).abs() + (first.tz - now.tz).abs() > 0.0);
            }
        }
        assert!(!mapped.is_empty(), "no revision reached the client");
        assert_eq!(mapped, keyframes[..mapped.len()], "mapped out of order");
        eprintln!("keyframes {keyframes:?}, mapped {mapped:?}, lag max {lag_max}, moved {moved}");
        assert!(moved > 0, "mapping moved no keyframe");
        // Each frame follows the keyframe it names.
        for r in results {
            let anchor = r.anchor_index as usize;
            assert!(
                results[anchor].keyframe && anchor <= r.index as usize,
                "{r:?}"
            );
        }
        assert_eq!(summary.session.state, proto::SessionState::Closed as i32);
        assert_eq!(summary.session.keyframes as usize, keyframes.len());
        // The session's mapping held the device, and says for how long.
        let stages = summary.session.stages.expect("the owner sees the stages");
        assert!(stages.mapping_device_ms > 0.0, "{stages:?}");
        assert!(stages.joint_optimization_ms > 0.0, "{stages:?}");
        let dir = server.data.path().join(&summary.session_id);
        let lines = |f: &str| {
            std::fs::read_to_string(dir.join(f))
                .unwrap()
                .lines()
                .filter(|l| !l.starts_with('#') && !l.is_empty())
                .count()
        };
        assert_eq!(lines("trajectory.tum"), n);
        assert_eq!(lines("keyframes.tum"), keyframes.len());
        server.stop().await;
    });
}
