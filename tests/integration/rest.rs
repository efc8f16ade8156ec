//! The REST endpoints over loopback beside gRPC, on lavapipe: a live session and the same
//! session once finished, every endpoint and its errors as problem+json, and the API key.

use crate::common;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use geogs::dataset::{open_sequence, Dataset, OpenOptions, SequenceDataset};
use geogs::eval::image_metrics::{psnr, ImageF64};
use geogs::gpu::GpuContext;
use geogs::run::Preset;
use geogs::service::client::{stream_dataset, StreamOptions};
use geogs::service::proto::{self, reconstruction_client::ReconstructionClient};
use geogs::service::server::{HttpListen, Listeners, RunningServer};
use geogs::service::{ServiceConfig, SessionManager};
use geogs::slam::pipeline::prepare_frame;
use geogs::slam::pipeline::{ConfigPatch, Pipeline};
use reqwest::StatusCode;

const FRAMES: usize = 8;

fn sample() -> SequenceDataset {
    common::sample(FRAMES)
}

use common::test_pipeline;

struct Server {
    grpc: SocketAddr,
    http: String,
    data: tempfile::TempDir,
    running: RunningServer,
}

impl Server {
    /// The server `geogs serve` runs, REST where `http` says (its own port, or gRPC's).
    async fn start(
        ctx: Arc<GpuContext>,
        http: HttpListen,
        tweak: impl FnOnce(&mut ServiceConfig),
    ) -> Server {
        let data = tempfile::tempdir().unwrap();
        let mut cfg = ServiceConfig {
            data_dir: data.path().to_path_buf(),
            pipeline_override: Some(ConfigPatch::whole(&test_pipeline())),
            ..Default::default()
        };
        tweak(&mut cfg);
        let manager = SessionManager::new(ctx, cfg);
        let any: SocketAddr = "127.0.0.1:0".parse().unwrap();
        let listeners = Listeners::bind(any, http).await.unwrap();
        let running = listeners.spawn(manager, std::time::Duration::from_secs(1));
        Server {
            grpc: running.grpc_addr,
            http: running.http_url().unwrap(),
            data,
            running,
        }
    }

    async fn stop(self) {
        self.running.stop().await.unwrap();
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// GET `path` with an optional bearer secret.
async fn get(http: &reqwest::Client, url: String, secret: Option<&str>) -> reqwest::Response {
    let mut r = http.get(url);
    if let Some(s) = secret {
        r = r.bearer_auth(s);
    }
    r.send().await.unwrap()
}

/// Asserts an RFC 9457 problem with `status`; returns its detail.
async fn problem(r: reqwest::Response, status: StatusCode) -> String {
    assert_eq!(r.status(), status);
    let ct = r.headers()[reqwest::header::CONTENT_TYPE]
        .to_str()
        .unwrap()
        .to_string();
    assert_eq!(ct, "application/problem+json");
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["status"], status.as_u16());
    assert!(v["title"].is_string() && v["type"] == "about:blank", "{v}");
    v["detail"].as_str().unwrap().to_string()
}

async fn png(r: reqwest::Response) -> ::image::DynamicImage {
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.headers()[reqwest::header::CONTENT_TYPE], "image/png");
    ::image::load_from_memory(&r.bytes().await.unwrap()).unwrap()
}

fn psnr_rgb(a: &::image::RgbImage, b: &::image::RgbImage) -> f64 {
    psnr(&ImageF64::from_rgb8(a), &ImageF64::from_rgb8(b))
}

/// A session streamed and left open, then closed: every endpoint on both, with its errors.
#[test]
fn rest_serves_a_live_and_a_finished_session() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    let ds: Arc<dyn Dataset + Send + Sync> = Arc::new(sample());
    // The same frames offline: the live session's map must render keyframe 0 as this does
    // (the test pipeline's few steps leave the map far from converged, ~13 dB; the default
    // fast preset gives ~28 dB on this view, checked by hand with `curl`).
    let k = ds.intrinsics().unwrap();
    let (_, work) = Preset::Fast.configure(&k);
    let mut offline = Pipeline::new(ctx.clone(), work, test_pipeline());
    let mut first_kf_target = None;
    for i in 0..ds.len() {
        let f = ds.frame(i).unwrap();
        let input = prepare_frame(f.timestamp, f.rgb, f.depth, work.width, work.height);
        let rgb = input.rgb.clone();
        if offline.process(input).unwrap().keyframe && first_kf_target.is_none() {
            first_kf_target = Some(rgb);
        }
    }
    let target = first_kf_target.unwrap();
    let offline_psnr = psnr_rgb(&offline.render_keyframes().unwrap()[0].1, &target);
    runtime().block_on(async {
        let any: SocketAddr = "127.0.0.1:0".parse().unwrap();
        let server = Server::start(ctx.clone(), HttpListen::Addr(any), |_| {}).await;
        let http = reqwest::Client::new();
        let base = &server.http;
        assert_eq!(
            get(&http, format!("{base}/healthz"), None).await.status(),
            200
        );
        let ready = get(&http, format!("{base}/readyz"), None).await;
        assert_eq!(ready.status(), 200);
        // The served document is the generated one (validated in its own test).
        let served: serde_json::Value = get(&http, format!("{base}/openapi.json"), None)
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(
            served,
            serde_json::to_value(geogs::service::rest::openapi()).unwrap()
        );
        problem(
            get(&http, format!("{base}/nope"), None).await,
            StatusCode::NOT_FOUND,
        )
        .await;

        let opts = StreamOptions {
            close: false,
            name: "rest".into(),
            ..Default::default()
        };
        let url = format!("http://{}", server.grpc);
        let run = stream_dataset(&url, ds.clone(), &opts, |_| {})
            .await
            .unwrap();
        let (id, token) = (run.session_id.clone(), run.session_token.clone());
        let s = format!("{base}/v1/sessions/{id}");
        let tok = Some(token.as_str());

        // The results the stream sent, kept for a client that missed some: paged by
        // sequence number, the same poses.
        let page: serde_json::Value = get(&http, format!("{s}/frames?from=3&limit=2"), tok)
            .await
            .json()
            .await
            .unwrap();
        let seqs: Vec<u64> = page["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["sequence"].as_u64().unwrap())
            .collect();
        assert_eq!(seqs, vec![3, 4], "{page}");
        assert_eq!(page["next_from"], 5);
        assert_eq!(page["oldest_kept"], 0);
        let streamed = &run.results[3].pose.unwrap();
        let kept = &page["frames"][0]["position"];
        assert!(
            (kept[0].as_f64().unwrap() - streamed.tx).abs() < 1e-12,
            "{page}"
        );
        let all: serde_json::Value = get(&http, format!("{s}/frames"), tok)
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(all["frames"].as_array().unwrap().len(), FRAMES);
        assert!(all["next_from"].is_null(), "{all}");

        // Errors: no token, another session's token, unknown session.
        let other = stream_dataset(
            &url,
            Arc::new(
                open_sequence(
                    &PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                        .join("tests/fixtures/icl_livingroom1_60"),
                    &OpenOptions {
                        limit: Some(1),
                        ..Default::default()
                    },
                )
                .unwrap(),
            ),
            &StreamOptions {
                close: false,
                ..Default::default()
            },
            |_| {},
        )
        .await
        .unwrap();
        let r = get(&http, s.clone(), None).await;
        assert_eq!(r.headers()[reqwest::header::WWW_AUTHENTICATE], "Bearer");
        problem(r, StatusCode::UNAUTHORIZED).await;
        problem(
            get(&http, s.clone(), Some(&other.session_token)).await,
            StatusCode::FORBIDDEN,
        )
        .await;
        problem(
            get(&http, format!("{base}/v1/sessions/0123456789abcdef"), tok).await,
            StatusCode::NOT_FOUND,
        )
        .await;

        // The session: state, counts, last pose.
        let info: serde_json::Value = get(&http, s.clone(), tok).await.json().await.unwrap();
        assert_eq!(info["state"], "active", "{info}");
        assert_eq!(info["frames_processed"], FRAMES as u64);
        assert!(info["keyframes"].as_u64().unwrap() >= 2, "{info}");
        assert_eq!(info["last_pose"]["position"].as_array().unwrap().len(), 3);
        // Loop closure is on for RGB-D sessions; this short forward stream revisits nothing.
        assert_eq!(info["loops"]["accepted"], 0, "{info}");
        assert_eq!(info["loops"]["corrections"], 0, "{info}");
        assert!(info["stages_ms_per_keyframe"]["loop_detection_ms"].is_number());
        assert!(info.get("request_id").is_none() && info.get("log_path").is_none());
        let listed: serde_json::Value = get(&http, format!("{base}/v1/sessions"), None)
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(listed["sessions"].as_array().unwrap().len(), 2);

        // Trajectories in the three formats.
        let tum = get(&http, format!("{s}/trajectory"), tok)
            .await
            .text()
            .await
            .unwrap();
        let lines: Vec<&str> = tum.lines().filter(|l| !l.starts_with('#')).collect();
        assert_eq!(lines.len(), FRAMES);
        assert!(lines.iter().all(|l| l.split_whitespace().count() == 8));
        let kitti = get(
            &http,
            format!("{s}/trajectory?format=kitti&keyframes=true"),
            tok,
        )
        .await
        .text()
        .await
        .unwrap();
        assert_eq!(
            kitti.lines().count() as u64,
            info["keyframes"].as_u64().unwrap()
        );
        assert!(kitti.lines().all(|l| l.split_whitespace().count() == 12));
        let json: serde_json::Value = get(&http, format!("{s}/trajectory?format=json"), tok)
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(json["poses"].as_array().unwrap().len(), FRAMES);
        // What /openapi.json says the JSON trajectory is.
        let typed: geogs::service::rest::schema::PoseList = serde_json::from_value(json).unwrap();
        assert_eq!(typed.convention, "camera_to_world");
        problem(
            get(&http, format!("{s}/trajectory?format=xyz"), tok).await,
            StatusCode::BAD_REQUEST,
        )
        .await;

        // Renders: keyframe 0 at the working size as the offline pipeline renders it.
        let w = work.width;
        let h = work.height;
        let live = png(get(
            &http,
            format!("{s}/render?keyframe=0&width={w}&height={h}"),
            tok,
        )
        .await)
        .await
        .to_rgb8();
        let live_psnr = psnr_rgb(&live, &target);
        eprintln!("keyframe 0: offline render {offline_psnr:.2} dB, REST render {live_psnr:.2} dB");
        assert!(
            (live_psnr - offline_psnr).abs() <= 0.5,
            "{live_psnr} vs {offline_psnr}"
        );
        // By pose (keyframe 0's, camera-to-world as TUM) with the default size: the frames'.
        let first = lines[0]
            .split_whitespace()
            .skip(1)
            .collect::<Vec<_>>()
            .join(",");
        let by_pose = png(get(&http, format!("{s}/render?pose={first}"), tok).await).await;
        assert_eq!((by_pose.width(), by_pose.height()), (k.width, k.height));
        let depth = png(get(
            &http,
            format!("{s}/render?keyframe=0&output=depth&width=80&height=60"),
            tok,
        )
        .await)
        .await
        .to_luma16();
        let mut mm: Vec<u16> = depth.pixels().map(|p| p[0]).filter(|&d| d > 0).collect();
        assert!(mm.len() > 80 * 60 / 2, "{} pixels with depth", mm.len());
        mm.sort_unstable();
        let median = mm[mm.len() / 2];
        assert!((500..6000).contains(&median), "median depth {median} mm");
        let jpeg = http
            .get(format!("{s}/render?keyframe=0&width=64&height=48"))
            .bearer_auth(&token)
            .header("accept", "image/jpeg")
            .send()
            .await
            .unwrap();
        assert_eq!(jpeg.headers()[reqwest::header::CONTENT_TYPE], "image/jpeg");
        let img = ::image::load_from_memory(&jpeg.bytes().await.unwrap()).unwrap();
        assert_eq!((img.width(), img.height()), (64, 48));
        for bad in [
            "render?pose=1,2,3",
            "render?pose=0,0,0,0,0,0,0",
            "render?pose=0,0,0,0,0,0,1&keyframe=0",
            "render?keyframe=999",
            "render?keyframe=0&width=64",
            "render?keyframe=0&intrinsics=1,2",
            "render?keyframe=0&output=normals",
        ] {
            let d = problem(
                get(&http, format!("{s}/{bad}"), tok).await,
                StatusCode::BAD_REQUEST,
            )
            .await;
            eprintln!("{bad}: {d}");
        }
        problem(
            get(
                &http,
                format!("{s}/render?keyframe=0&width=4096&height=4096"),
                tok,
            )
            .await,
            StatusCode::PAYLOAD_TOO_LARGE,
        )
        .await;

        // Metrics: Prometheus text that the reference parser reads, with these frames counted.
        let r = get(&http, format!("{base}/metrics"), None).await;
        assert!(r.headers()[reqwest::header::CONTENT_TYPE]
            .to_str()
            .unwrap()
            .starts_with("text/plain; version=0.0.4"));
        check_metrics(&r.text().await.unwrap(), FRAMES + 1);

        // The live map and log.
        let ply = get(&http, format!("{s}/map.ply"), tok)
            .await
            .bytes()
            .await
            .unwrap();
        let gaussians = geogs::splat::ply::read_ply(&ply[..]).unwrap();
        // (Mapping runs behind tracking: the map served is the one after every answered
        // keyframe is mapped, and so is the status from then on.)
        let info: serde_json::Value = get(&http, s.clone(), tok).await.json().await.unwrap();
        assert_eq!(gaussians.len() as u64, info["gaussians"].as_u64().unwrap());
        check_ply_with_plyfile(&ply, gaussians.len());
        // The live far field: the offline pipeline's after the same frames.
        let r = get(&http, format!("{s}/far_field.png"), tok).await;
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()[reqwest::header::CONTENT_TYPE], "image/png");
        let far = png(r).await.to_rgb8();
        let want = offline
            .far_field()
            .expect("RGB-D sessions have one")
            .snapshot()
            .unwrap()
            .to_image();
        assert_eq!(far.dimensions(), want.dimensions());
        let diff = far
            .as_raw()
            .iter()
            .zip(want.as_raw())
            .map(|(a, b)| f64::from(a.abs_diff(*b)))
            .sum::<f64>()
            / want.as_raw().len() as f64;
        assert!(
            diff <= 1.0,
            "live far field off the offline one by {diff} levels"
        );
        // The latest frame, reduced to 160 wide: the last frame streamed.
        let r = get(&http, format!("{s}/frames/latest.jpg"), tok).await;
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()[reqwest::header::CONTENT_TYPE], "image/jpeg");
        let bytes = r.bytes().await.unwrap();
        let thumb = ::image::load_from_memory_with_format(&bytes, ::image::ImageFormat::Jpeg)
            .unwrap()
            .to_rgb8();
        let last = ds.frame(ds.len() - 1).unwrap().rgb;
        let small = ::image::imageops::resize(&last, 160, 120, ::image::imageops::Triangle);
        assert_eq!(thumb.dimensions(), (160, 120));
        let p = psnr_rgb(&thumb, &small);
        assert!(p > 25.0, "the thumbnail is the last frame: {p} dB");
        let first = ::image::imageops::resize(
            &ds.frame(0).unwrap().rgb,
            160,
            120,
            ::image::imageops::Triangle,
        );
        assert!(psnr_rgb(&thumb, &first) < p, "not the first frame");
        let log = get(&http, format!("{s}/log.mcap"), tok)
            .await
            .bytes()
            .await
            .unwrap();
        assert!(log.starts_with(b"\x89MCAP0\r\n"), "not an MCAP file");

        // Events: a watcher sees the next frame and the end of the session.
        let mut ev = get(&http, format!("{s}/events"), tok).await;
        assert_eq!(
            ev.headers()[reqwest::header::CONTENT_TYPE],
            "text/event-stream"
        );
        let mut grpc = ReconstructionClient::connect(url.clone()).await.unwrap();
        let more = open_sequence(
            &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icl_livingroom1_60"),
            &OpenOptions {
                limit: Some(FRAMES + 1),
                ..Default::default()
            },
        )
        .unwrap();
        let frame = geogs::service::client::encode_frame(&more, FRAMES).unwrap();
        let msgs = vec![
            geogs::service::client::open_message(&id, &token),
            geogs::service::client::frame_message(frame),
        ];
        let mut results = grpc
            .stream_frames(tokio_stream::iter(msgs))
            .await
            .unwrap()
            .into_inner();
        while let Some(m) = results.message().await.unwrap() {
            if matches!(
                m.message,
                Some(proto::stream_frames_response::Message::Result(_))
            ) {
                break;
            }
        }
        drop(results);

        // Closed: the same endpoints answer from the session's files.
        grpc.close_session(proto::CloseSessionRequest {
            session_id: id.clone(),
            session_token: token.clone(),
            ..Default::default()
        })
        .await
        .unwrap();
        let mut text = String::new();
        while !text.contains("event: end") {
            let chunk = tokio::time::timeout(std::time::Duration::from_secs(60), ev.chunk())
                .await
                .expect("events stalled")
                .unwrap()
                .expect("the event stream ended before `end`");
            text.push_str(&String::from_utf8_lossy(&chunk));
        }
        assert!(text.contains("event: frame"), "{text}");
        assert!(text.contains(&format!("\"sequence\":{FRAMES}")), "{text}");
        assert!(text.contains("\"state\":\"closed\""), "{text}");
        // After the last frame and before `end`: every keyframe's final pose (no frame result
        // carries them).
        let last = text
            .rfind("event: keyframes_updated")
            .expect("a final revision");
        assert!(last > text.rfind("event: frame").unwrap(), "{text}");
        let data = text[last..].lines().nth(1).unwrap();
        let data: serde_json::Value =
            serde_json::from_str(data.trim_start_matches("data:").trim()).unwrap();
        let again = get(&http, format!("{s}/events"), tok)
            .await
            .text()
            .await
            .unwrap();
        assert!(again.contains("event: end"), "{again}");
        let info: serde_json::Value = get(&http, s.clone(), tok).await.json().await.unwrap();
        assert_eq!(info["state"], "closed", "{info}");
        assert_eq!(
            data["keyframes"].as_array().unwrap().len() as u64,
            info["keyframes"].as_u64().unwrap(),
            "the final revision lists every keyframe: {data}"
        );
        // The session's mapping slices held the device, and both its status and /metrics
        // say for how long.
        let device_ms = info["stages_ms_per_keyframe"]["mapping_device_ms"]
            .as_f64()
            .unwrap();
        assert!(device_ms > 0.0, "{info}");
        let metrics = get(&http, format!("{base}/metrics"), None)
            .await
            .text()
            .await
            .unwrap();
        let gauge = format!("geogs_session_mapping_device_seconds{{session=\"{id}\"}} ");
        let line = metrics.lines().find(|l| l.starts_with(&gauge));
        let seconds: f64 = line.and_then(|l| l[gauge.len()..].parse().ok()).unwrap();
        assert!(
            (seconds - device_ms / 1e3).abs() < 1e-9,
            "{line:?} vs {device_ms} ms"
        );
        let tum = get(&http, format!("{s}/trajectory"), tok)
            .await
            .text()
            .await
            .unwrap();
        assert_eq!(
            tum.lines().filter(|l| !l.starts_with('#')).count(),
            FRAMES + 1
        );
        let finished = png(get(
            &http,
            format!("{s}/render?keyframe=0&width={w}&height={h}"),
            tok,
        )
        .await)
        .await
        .to_rgb8();
        let finished_psnr = psnr_rgb(&finished, &target);
        eprintln!("keyframe 0 after the final adjustment: {finished_psnr:.2} dB");
        assert!(
            finished_psnr > live_psnr - 1.0,
            "{finished_psnr} vs {live_psnr}"
        );
        let r = get(&http, format!("{s}/map.ply"), tok).await;
        let on_disk = std::fs::metadata(server.data.path().join(&id).join("map.ply")).unwrap();
        assert_eq!(r.content_length(), Some(on_disk.len()));
        let ply = r.bytes().await.unwrap();
        assert!(!geogs::splat::ply::read_ply(&ply[..]).unwrap().is_empty());
        let r = get(&http, format!("{s}/far_field.png"), tok).await;
        let on_disk = std::fs::read(server.data.path().join(&id).join("far_field.png")).unwrap();
        assert_eq!(r.status(), 200);
        assert_eq!(&r.bytes().await.unwrap()[..], &on_disk[..]);
        let log = get(&http, format!("{s}/log.mcap"), tok)
            .await
            .bytes()
            .await
            .unwrap();
        assert!(
            log.ends_with(b"\x89MCAP0\r\n"),
            "a closed log ends with the magic"
        );

        // Deleted: gone from the server and from disk.
        let r = http.delete(&s).bearer_auth(&token).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        problem(get(&http, s.clone(), tok).await, StatusCode::NOT_FOUND).await;
        assert!(!server.data.path().join(&id).exists());
        server.stop().await;
    });
}

/// The PLY parses with the standard Python reader and has the 3DGS properties.
fn check_ply_with_plyfile(ply: &[u8], n: usize) {
    let Some(py) = common::python_with("plyfile") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.ply");
    std::fs::write(&path, ply).unwrap();
    let script = r#"
import sys, plyfile
v = plyfile.PlyData.read(sys.argv[1])["vertex"]
names = set(v.data.dtype.names)
need = {"x","y","z","f_dc_0","f_dc_1","f_dc_2","opacity","scale_0","scale_1","scale_2",
        "rot_0","rot_1","rot_2","rot_3"}
missing = need - names
assert not missing, missing
print(len(v.data))
"#;
    let out = std::process::Command::new(py)
        .args(["-c", script])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout).trim(), n.to_string());
}

/// The exposition parses with `prometheus_client`'s parser and counts `frames` frames.
fn check_metrics(text: &str, frames: usize) {
    assert!(
        text.contains(&format!("geogs_frames_processed_total {frames}\n")),
        "{text}"
    );
    // Each session's mapping device time is a gauge.
    assert!(
        text.contains("geogs_session_mapping_device_seconds{session=\""),
        "{text}"
    );
    let Some(py) = common::python_with("prometheus_client") else {
        return;
    };
    let script = r#"
import sys
from prometheus_client.parser import text_string_to_metric_families
fams = {f.name: f for f in text_string_to_metric_families(sys.stdin.read())}
assert fams["geogs_frame_processing_seconds"].type == "histogram", fams.keys()
assert fams["geogs_sessions"].type == "gauge"
dev = fams["geogs_session_mapping_device_seconds"].samples
assert dev and "session" in dev[0].labels, dev
assert fams["geogs_mapping_slices"].type == "counter"
n = sum(s.value for s in fams["geogs_frame_processing_seconds"].samples if s.name.endswith("_count"))
print(int(n))
"#;
    let mut child = std::process::Command::new(py)
        .args(["-c", script])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(
        String::from_utf8_lossy(&out.stdout).trim(),
        frames.to_string()
    );
}

/// With an API key: creating and listing need it (gRPC and REST), it opens any session, and a
/// wrong key is refused.
#[test]
fn api_key_guards_creation_listing_and_sessions() {
    let Some(ctx) = common::gpu() else {
        return;
    };
    runtime().block_on(async {
        let key = "test-api-key-0123456789";
        // gRPC and REST on one port here (`--http same`), on two in the other test.
        let server = Server::start(ctx, HttpListen::SameAsGrpc, |c| {
            c.api_key = Some(key.into())
        })
        .await;
        assert_eq!(server.http, format!("http://{}", server.grpc));
        let http = reqwest::Client::new();
        let base = &server.http;
        let mut grpc = ReconstructionClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
        let req = || proto::CreateSessionRequest {
            request_id: "api-key-test-request-0001".into(),
            ..Default::default()
        };
        let e = grpc.create_session(req()).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
        let mut wrong = tonic::Request::new(req());
        wrong
            .metadata_mut()
            .insert("authorization", "Bearer nope".parse().unwrap());
        let e = grpc.create_session(wrong).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated, "{e:?}");
        let mut ok = tonic::Request::new(req());
        ok.metadata_mut()
            .insert("authorization", format!("Bearer {key}").parse().unwrap());
        let created = grpc.create_session(ok).await.unwrap().into_inner();
        let e = grpc
            .list_sessions(proto::ListSessionsRequest::default())
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);

        problem(
            get(&http, format!("{base}/v1/sessions"), None).await,
            StatusCode::UNAUTHORIZED,
        )
        .await;
        problem(
            get(
                &http,
                format!("{base}/v1/sessions"),
                Some(&created.session_token),
            )
            .await,
            StatusCode::UNAUTHORIZED,
        )
        .await;
        let listed = get(&http, format!("{base}/v1/sessions"), Some(key)).await;
        assert_eq!(listed.status(), 200);
        let s = format!("{base}/v1/sessions/{}", created.session_id);
        for secret in [key, created.session_token.as_str()] {
            let r = get(&http, s.clone(), Some(secret)).await;
            assert_eq!(r.status(), 200);
        }
        problem(
            get(&http, s.clone(), Some("wrong")).await,
            StatusCode::FORBIDDEN,
        )
        .await;
        // No frames yet: nothing to render, said so.
        problem(
            get(&http, format!("{s}/render?keyframe=0"), Some(key)).await,
            StatusCode::CONFLICT,
        )
        .await;
        server.stop().await;
    });
}

/// The Python client (clients/python, installed in .venv by `make test`) against a live
/// `geogs serve --http same` (gRPC and REST on one port): streams the embedded sample's first
/// frames and fetches the trajectory, renders, map and log (clients/python/tests/test_live.py
/// says what it checks), then the server drains on SIGTERM.
#[test]
fn python_client_streams_and_fetches_everything() {
    const PY_FRAMES: usize = 10;
    let Some(py) = common::python_with("geogs_client") else {
        return;
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let data = tempfile::tempdir().unwrap();
    // Enough steps that renders are views of the room (~27 dB), not noise.
    let mut cfg = test_pipeline();
    cfg.optim.iterations_per_keyframe = 20;
    cfg.final_iterations = 10;
    let Some(mut server) = common::spawn_serve(data.path(), &cfg, &["--http", "same"]) else {
        return;
    };
    assert_eq!(server.http.as_deref(), Some(server.url.as_str()));
    let out = std::process::Command::new(&py)
        .arg(root.join("clients/python/tests/test_live.py"))
        .env("GEOGS_TEST_URL", &server.url)
        .env(
            "GEOGS_TEST_SAMPLE",
            root.join("tests/fixtures/icl_livingroom1_60"),
        )
        .env("GEOGS_TEST_FRAMES", PY_FRAMES.to_string())
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stdout.contains("python client: ok"), "{stdout}");
    println!("{stdout}");
    let pid = server.child.id().to_string();
    let term = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(term.success());
    assert!(
        server.child.wait().unwrap().success(),
        "geogs serve exits 0 after draining"
    );
}

/// The committed Python stubs are what `scripts/gen_python_stubs.sh` makes from proto/ now.
#[test]
fn python_stubs_are_current() {
    let Some(py) = common::python_with("grpc_tools") else {
        return;
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = tempfile::tempdir().unwrap();
    let status = std::process::Command::new(root.join("scripts/gen_python_stubs.sh"))
        .arg(dir.path())
        .env("GEOGS_PYTHON", &py)
        .status()
        .unwrap();
    assert!(status.success());
    let rel = "geogs_client/_proto/geogs/v1";
    for f in ["geogs_pb2.py", "geogs_pb2.pyi", "geogs_pb2_grpc.py"] {
        let fresh = std::fs::read(dir.path().join(rel).join(f)).unwrap();
        let committed = std::fs::read(root.join("clients/python/src").join(rel).join(f)).unwrap();
        assert!(
            fresh == committed,
            "clients/python/src/{rel}/{f} is stale: run scripts/gen_python_stubs.sh"
        );
    }
}

/// `/openapi.json` is generated from the mounted routes: it validates as OpenAPI, names every
/// route the server answers, with its errors as problem+json, and nothing else.
#[test]
fn openapi_document_validates_and_covers_every_route() {
    let api = serde_json::to_value(geogs::service::rest::openapi()).unwrap();
    let mut paths: Vec<_> = api["paths"].as_object().unwrap().keys().cloned().collect();
    paths.sort();
    let mut want = vec![
        "/healthz",
        "/readyz",
        "/metrics",
        "/v1/sessions",
        "/v1/sessions/{id}",
        "/v1/sessions/{id}/trajectory",
        "/v1/sessions/{id}/frames",
        "/v1/sessions/{id}/frames/latest.jpg",
        "/v1/sessions/{id}/render",
        "/v1/sessions/{id}/map.ply",
        "/v1/sessions/{id}/far_field.png",
        "/v1/sessions/{id}/log.mcap",
        "/v1/sessions/{id}/events",
    ];
    want.sort();
    assert_eq!(paths, want);
    let session = &api["paths"]["/v1/sessions/{id}"];
    assert!(session["get"].is_object() && session["delete"].is_object());
    let render = &api["paths"]["/v1/sessions/{id}/render"]["get"];
    for code in ["400", "401", "403", "404", "413", "429"] {
        let r = &render["responses"][code];
        assert!(
            r["content"]["application/problem+json"].is_object(),
            "render {code}: {r}"
        );
    }
    let params: Vec<_> = render["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    for p in [
        "id",
        "pose",
        "keyframe",
        "intrinsics",
        "width",
        "height",
        "output",
    ] {
        assert!(
            params.iter().any(|q| q == p),
            "render lacks {p}: {params:?}"
        );
    }
    // The events are typed: the stream's schema is the tagged union of the six events.
    let events = &api["paths"]["/v1/sessions/{id}/events"]["get"]["responses"]["200"];
    let schema = &events["content"]["text/event-stream"]["schema"]["$ref"];
    assert_eq!(schema, "#/components/schemas/SessionEventJson", "{events}");
    let union = &api["components"]["schemas"]["SessionEventJson"]["oneOf"];
    let mut tags: Vec<&str> = union
        .as_array()
        .unwrap_or_else(|| panic!("{union}"))
        .iter()
        .map(|v| v["properties"]["event"]["enum"][0].as_str().unwrap())
        .collect();
    tags.sort();
    assert_eq!(
        tags,
        [
            "end",
            "frame",
            "keyframe",
            "keyframes_updated",
            "lagged",
            "loop"
        ]
    );
    for name in ["FrameEventJson", "LoopEventJson", "EndEventJson"] {
        assert!(api["components"]["schemas"][name].is_object(), "{name}");
    }
    let Some(py) = common::python_with("openapi_spec_validator") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("openapi.json");
    std::fs::write(&file, serde_json::to_string_pretty(&api).unwrap()).unwrap();
    let out = std::process::Command::new(py)
        .args(["-m", "openapi_spec_validator"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Sends `request` on a new connection and reads until the server closes it (at most 10 s).
async fn raw_exchange(addr: SocketAddr, request: &[u8]) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(request).await.unwrap();
    let mut out = Vec::new();
    let _ = tokio::time::timeout(std::time::Duration::from_secs(10), s.read_to_end(&mut out))
        .await
        .expect("the server answers and closes");
    String::from_utf8_lossy(&out).into_owned()
}

/// A raw HTTP/1.1 answer's status and its problem document.
fn raw_problem(answer: &str) -> (u16, serde_json::Value) {
    let (head, body) = answer.split_once("\r\n\r\n").expect("a head");
    let status = head.split(' ').nth(1).unwrap().parse().unwrap();
    assert!(
        head.to_ascii_lowercase()
            .contains("content-type: application/problem+json"),
        "{head}"
    );
    (status, serde_json::from_str(body).expect("a JSON body"))
}

/// Whether the server closes `s` within `within` (EOF or reset), reading what it sends.
async fn closed_within(s: &mut tokio::net::TcpStream, within: std::time::Duration) -> bool {
    use tokio::io::AsyncReadExt;
    let mut buf = [0u8; 1024];
    let end = tokio::time::Instant::now() + within;
    loop {
        match tokio::time::timeout_at(end, s.read(&mut buf)).await {
            Err(_) => return false,
            Ok(Ok(0)) | Ok(Err(_)) => return true,
            Ok(Ok(_)) => continue,
        }
    }
}

/// Issue 36's HTTP findings: every error the HTTP side emits is problem+json (axum's
/// extractor rejections, the router's 405, hyper's own 400/414/431), the bearer scheme is
/// case-insensitive, a deleted session's request id says so, and connections that never send
/// a whole request (slowloris), idle ones and ones past the cap are closed, on both ports.
#[test]
fn hostile_http_clients_get_problems_and_cannot_hold_connections() {
    use std::time::Duration;
    use tokio::io::AsyncWriteExt;
    let Some(ctx) = common::gpu() else {
        return;
    };
    runtime().block_on(async {
        let any: SocketAddr = "127.0.0.1:0".parse().unwrap();
        let server = Server::start(ctx, HttpListen::Addr(any), |c| {
            c.connections = geogs::service::conn::ConnectionLimits {
                header_timeout: Duration::from_millis(800),
                idle_timeout: Duration::from_millis(1500),
                max_connections: 6,
            };
        })
        .await;
        let http = reqwest::Client::new();
        let base = server.http.clone();
        let rest_addr: SocketAddr = base.trim_start_matches("http://").parse().unwrap();
        let mut grpc = ReconstructionClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
        let request_id = "hostile-http-request-0001";
        let created = grpc
            .create_session(proto::CreateSessionRequest {
                request_id: request_id.into(),
                ..Default::default()
            })
            .await
            .unwrap()
            .into_inner();
        let (id, token) = (created.session_id.clone(), created.session_token.clone());
        let s = format!("{base}/v1/sessions/{id}");

        // Extractor rejections (malformed numbers, duplicates, booleans) are problems.
        for q in [
            "render?keyframe=-1",
            "render?keyframe=abc",
            "render?pose=0,0,0,0,0,0,1&width=-1&height=1",
            "render?pose=0,0,0,0,0,0,1&width=4294967296&height=1",
            "render?keyframe=1&keyframe=2",
            "trajectory?keyframes=maybe",
            "frames?from=x",
        ] {
            let d = problem(
                get(&http, format!("{s}/{q}"), Some(&token)).await,
                StatusCode::BAD_REQUEST,
            )
            .await;
            assert!(!d.is_empty(), "{q}");
        }
        problem(
            get(&http, format!("{base}/v1/sessions/%FF%FE"), Some(&token)).await,
            StatusCode::BAD_REQUEST,
        )
        .await;
        problem(
            http.post(s.clone())
                .bearer_auth(&token)
                .send()
                .await
                .unwrap(),
            StatusCode::METHOD_NOT_ALLOWED,
        )
        .await;
        // hyper's own answers to requests it cannot parse.
        let long = format!("GET /{} HTTP/1.1\r\nHost: x\r\n\r\n", "a".repeat(70_000));
        let many: String = (0..120).map(|i| format!("X-H{i}: v\r\n")).collect();
        for (request, want) in [
            (long, 414),
            (
                format!("GET /healthz HTTP/1.1\r\nHost: x\r\n{many}\r\n"),
                431,
            ),
            ("GARBAGE\r\n\r\n".to_string(), 400),
        ] {
            let (status, p) = raw_problem(&raw_exchange(rest_addr, request.as_bytes()).await);
            assert_eq!(
                (status, p["status"].as_u64()),
                (want, Some(want as u64)),
                "{p}"
            );
        }
        // RFC 9110: the scheme is case-insensitive.
        let r = http
            .get(s.clone())
            .header("authorization", format!("bearer {token}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        // No frame yet: no results kept.
        let f: serde_json::Value = get(&http, format!("{s}/frames"), Some(&token))
            .await
            .json()
            .await
            .unwrap();
        assert_eq!(f["frames"], serde_json::json!([]), "{f}");

        // Slowloris on both listeners: six connections that never finish their request
        // fill the cap of 6; a seventh is closed at once; the six are closed at the header
        // timeout; then clients get in again. (First the test's own idle connections go, at
        // the idle timeout, so that the six hold every slot.)
        tokio::time::sleep(Duration::from_millis(1700)).await;
        for (addr, partial) in [
            (rest_addr, &b"GET /healthz HT"[..]),
            (server.grpc, &b"PRI * HTTP/2.0\r\n\r\nS"[..]),
        ] {
            let mut held = Vec::new();
            for _ in 0..6 {
                let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
                c.write_all(partial).await.unwrap();
                held.push(c);
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
            let mut extra = tokio::net::TcpStream::connect(addr).await.unwrap();
            assert!(
                closed_within(&mut extra, Duration::from_secs(2)).await,
                "{addr}: a connection past the cap stays open"
            );
            for c in &mut held {
                assert!(
                    closed_within(c, Duration::from_secs(3)).await,
                    "{addr}: a half-open request outlived the header timeout"
                );
            }
        }
        assert_eq!(
            get(&http, format!("{base}/healthz"), None).await.status(),
            200
        );
        let ok = grpc
            .get_session(proto::GetSessionRequest {
                session_id: id.clone(),
                session_token: token.clone(),
            })
            .await;
        assert!(ok.is_ok(), "{ok:?}");
        // A keep-alive connection with nothing in flight is closed after the idle timeout.
        let mut idle = tokio::net::TcpStream::connect(rest_addr).await.unwrap();
        idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .await
            .unwrap();
        assert!(closed_within(&mut idle, Duration::from_secs(4)).await);
        let metrics = get(&http, format!("{base}/metrics"), None)
            .await
            .text()
            .await
            .unwrap();
        let counter = |name: &str| -> u64 {
            let line = metrics.lines().find(|l| l.starts_with(name)).unwrap();
            line.split(' ').nth(1).unwrap().parse().unwrap()
        };
        assert!(
            counter("geogs_connections_timed_out_total ") >= 6,
            "{metrics}"
        );
        assert!(
            counter("geogs_connections_refused_total ") >= 1,
            "{metrics}"
        );

        // A deleted session's request id says it was deleted.
        let r = http
            .delete(s.clone())
            .bearer_auth(&token)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        let e = grpc
            .create_session(proto::CreateSessionRequest {
                request_id: request_id.into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::FailedPrecondition);
        assert!(e.message().contains("deleted"), "{}", e.message());
        server.stop().await;
    });
}
