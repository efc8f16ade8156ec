//! Property tests over everything that parses untrusted bytes (issue 9, "keep it fixed"): the
//! frame decoder and its validation, the gRPC messages, the PLY and trajectory readers and the
//! MCAP session-log readers. Each must answer any input with a value or an error, never a
//! panic, a hang or an allocation the input does not justify. `cargo test` runs a bounded
//! number of cases (`PROPTEST_CASES`, 64 by default here); `scripts/fuzz.sh SECONDS` runs them
//! for as long as asked.

use geogs::service::frames::decode_frame;
use geogs::service::proto;
use geogs::splat::map::Gaussian;
use geogs::splat::ply::{read_ply, write_ply};
use geogs::trajectory::{Trajectory, TrajectoryFormat};
use proptest::prelude::*;
use prost::Message;

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64)
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: cases(),
        // Failures are reported with their input; no regression files in the tree.
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn encode(img: &::image::RgbImage, format: ::image::ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format)
        .unwrap();
    out
}

fn png(img: &::image::RgbImage) -> Vec<u8> {
    encode(img, ::image::ImageFormat::Png)
}

fn image(w: u32, h: u32, seed: u8) -> ::image::RgbImage {
    ::image::RgbImage::from_fn(w, h, |x, y| {
        ::image::Rgb([
            (x as u8).wrapping_mul(seed),
            (y as u8) ^ seed,
            (x + y) as u8,
        ])
    })
}

/// `bytes` with `edits` (position, value) applied and cut to `keep` of its length.
fn mutate(mut bytes: Vec<u8>, edits: &[(usize, u8)], keep: f64) -> Vec<u8> {
    if bytes.is_empty() {
        return bytes;
    }
    for &(at, v) in edits {
        let i = at % bytes.len();
        bytes[i] = v;
    }
    let n = ((bytes.len() as f64) * keep.clamp(0.0, 1.0)) as usize;
    bytes.truncate(n);
    bytes
}

fn frame_with(image: proto::image::Data, depth: Option<proto::depth::Data>) -> proto::Frame {
    proto::Frame {
        sequence: 1,
        timestamp: 1.0,
        image: Some(proto::Image { data: Some(image) }),
        depth: depth.map(|d| proto::Depth { data: Some(d) }),
        intrinsics: None,
    }
}

/// Decoding must be an answer, and an accepted frame must be what was checked for.
fn decode_checked(f: proto::Frame, expected: Option<(u32, u32)>) {
    const MAX_PIXELS: u64 = 1 << 16;
    if let Ok(d) = decode_frame(f, MAX_PIXELS, expected) {
        let (w, h) = d.input.rgb.dimensions();
        assert!(w as u64 * h as u64 <= MAX_PIXELS);
        if let Some(e) = expected {
            assert_eq!((w, h), e);
        }
        if let Some(depth) = &d.input.depth {
            assert_eq!((depth.width, depth.height), (w, h));
        }
    }
}

proptest! {
    #![proptest_config(config())]

    /// Encoded images with bytes flipped and cut anywhere, against a known frame size.
    #[test]
    fn mutated_encoded_images(
        w in 1u32..48, h in 1u32..48, seed in any::<u8>(), as_jpeg in any::<bool>(),
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        keep in 0.0f64..1.0, known in any::<bool>(),
    ) {
        let img = image(w, h, seed);
        let bytes = if as_jpeg { encode(&img, ::image::ImageFormat::Jpeg) } else { png(&img) };
        let bytes = mutate(bytes, &edits, if keep > 0.8 { 1.0 } else { keep });
        decode_checked(
            frame_with(proto::image::Data::Encoded(bytes), None),
            known.then_some((w, h)),
        );
    }

    /// Raw RGB8 and depth with any declared sizes and lengths, any depth scale.
    #[test]
    fn raw_frames_with_any_sizes(
        w in 0u32..5000, h in 0u32..5000, len in 0usize..4096,
        dw in 0u32..64, dh in 0u32..64, dlen in 0usize..4096,
        scale in any::<f64>(), png_depth in any::<bool>(), timestamp in any::<f64>(),
    ) {
        let depth = if png_depth {
            let d16 = ::image::ImageBuffer::<::image::Luma<u16>, _>::new(dw.max(1), dh.max(1));
            let mut b = Vec::new();
            d16.write_to(&mut std::io::Cursor::new(&mut b), ::image::ImageFormat::Png).unwrap();
            proto::depth::Data::Png16(proto::Png16Depth { png: b, scale })
        } else {
            proto::depth::Data::RawF32(proto::RawDepthF32 { width: dw, height: dh, data: vec![0x7f; dlen] })
        };
        let mut f = frame_with(
            proto::image::Data::RawRgb8(proto::RawRgb8 { width: w, height: h, data: vec![9; len] }),
            Some(depth),
        );
        f.timestamp = timestamp;
        decode_checked(f, None);
    }

    /// Any bytes as a stream message or a create request: prost answers, and a decoded frame
    /// goes through the decoder without a panic.
    #[test]
    fn arbitrary_protobuf_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        if let Ok(m) = proto::StreamFramesRequest::decode(&bytes[..]) {
            if let Some(proto::stream_frames_request::Message::Frame(f)) = m.message {
                decode_checked(f, Some((16, 16)));
            }
        }
        let _ = proto::CreateSessionRequest::decode(&bytes[..]);
        let _ = proto::ListSessionsRequest::decode(&bytes[..]);
    }

    /// PLY maps with bytes flipped and cut: read or refused; a valid one round-trips.
    #[test]
    fn mutated_ply(
        n in 0usize..8, v in -1e3f32..1e3,
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..8),
        keep in 0.0f64..1.2,
    ) {
        let g: Vec<Gaussian> = (0..n)
            .map(|i| Gaussian {
                mean: [v, i as f32, -v],
                log_scale: [-2.0; 3],
                rotation: [0.0, 0.0, 0.0, 1.0],
                color: [0.5, 0.25, v.fract().abs()],
                opacity_logit: 0.3,
            })
            .collect();
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &g).unwrap();
        prop_assert_eq!(read_ply(&bytes[..]).unwrap().len(), n);
        let bad = mutate(bytes, &edits, keep);
        let _ = read_ply(&bad[..]);
    }

    /// Trajectory text of every format, garbled: parsed or an error naming a line.
    #[test]
    fn garbled_trajectories(
        lines in proptest::collection::vec(
            prop_oneof![
                Just("0 0 0 0 0 0 0 1".to_string()),
                Just("1 0 0 1".to_string()),
                Just("1 0 0 0 0 1 0 0 0 0 1 0".to_string()),
                Just("nan inf -inf 1e308 0 0 0 0".to_string()),
                Just("{\"poses\":[{\"timestamp\":1,\"position\":[0,0,0],\"quaternion_xyzw\":[0,0,0,1]}]}".to_string()),
                "[ -~]{0,40}",
            ],
            0..12,
        ),
    ) {
        let text = lines.join("\n");
        for format in [TrajectoryFormat::Tum, TrajectoryFormat::Kitti, TrajectoryFormat::Log, TrajectoryFormat::Json] {
            if let Ok(t) = Trajectory::parse(&text, format) {
                prop_assert!(t.len() <= lines.len() + 1);
            }
        }
    }
}

/// A real session log (written by the recorder) to mutate.
fn session_log() -> Vec<u8> {
    use geogs::service::recorder::Recorder;
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("session.mcap");
    let mut r = Recorder::create(
        &path,
        &serde_json::json!({"session_id": "x", "preset": "fast", "prior": "depth_sensor"}),
    )
    .unwrap();
    for i in 0..3u64 {
        let f = proto::Frame {
            sequence: i,
            timestamp: i as f64,
            image: Some(proto::Image {
                data: Some(proto::image::Data::Encoded(png(&image(8, 6, i as u8)))),
            }),
            depth: None,
            intrinsics: None,
        };
        r.frame_received(&f.encode_to_vec(), &f, None, None)
            .unwrap();
    }
    r.finish().unwrap();
    std::fs::read(&path).unwrap()
}

proptest! {
    #![proptest_config(config())]

    /// Session logs with bytes flipped and cut (a crash, a bad disk): the replay reader and
    /// the restart scan's header reader answer without a panic.
    #[test]
    fn mutated_session_logs(
        edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        keep in 0.0f64..1.2,
    ) {
        thread_local!(static LOG: Vec<u8> = session_log());
        let bytes = LOG.with(|l| mutate(l.clone(), &edits, keep));
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("session.mcap");
        std::fs::write(&path, &bytes).unwrap();
        if let Ok(log) = geogs::service::recorder::read_frames(&path) {
            prop_assert!(log.frames.len() <= 3);
        }
        let _ = geogs::service::recorder::read_header(&path, 1 << 20);
    }
}

proptest! {
    #![proptest_config(config())]

    /// The HTTP edge's parsers (issue 36): `Authorization` values, `Accept` values, every REST
    /// query type from any query string, and the rewriting of hyper's own error answers. Each
    /// answers, and what it accepts is what it was given.
    #[test]
    fn request_heads_and_query_strings(
        text in "\\PC{0,80}", bytes in proptest::collection::vec(any::<u8>(), 0..256),
        status in prop_oneof![100u16..700, Just(400u16), Just(414u16), Just(431u16)],
        with_type in any::<bool>(),
    ) {
        use geogs::service::rest::schema::{FramesQuery, ListQuery, RenderQuery, TrajectoryQuery};
        if let Some(secret) = geogs::service::auth::bearer(&text) {
            prop_assert!(!secret.is_empty() && text.contains(secret));
            prop_assert_eq!(secret.trim(), secret);
        }
        for subtype in ["png", "jpeg"] {
            let q = geogs::service::rest::accept_weight(&text, subtype);
            prop_assert!((0.0..=1.0).contains(&q), "{q}");
        }
        for q in [text.as_str(), &String::from_utf8_lossy(&bytes)] {
            if let Ok(uri) = format!("/x?{q}").parse::<axum::http::Uri>() {
                let _ = axum::extract::Query::<RenderQuery>::try_from_uri(&uri);
                let _ = axum::extract::Query::<TrajectoryQuery>::try_from_uri(&uri);
                let _ = axum::extract::Query::<ListQuery>::try_from_uri(&uri);
                let _ = axum::extract::Query::<FramesQuery>::try_from_uri(&uri);
            }
        }
        let _ = geogs::service::conn::replace_automatic_error(&bytes);
        let head = format!(
            "HTTP/1.1 {status} X\r\n{}content-length: 0\r\n\r\n",
            if with_type { "content-type: text/plain\r\n" } else { "" }
        );
        match geogs::service::conn::replace_automatic_error(head.as_bytes()) {
            Some(r) => {
                let r = String::from_utf8(r).unwrap();
                prop_assert!(matches!(status, 400 | 414 | 431) && !with_type);
                prop_assert!(r.starts_with(&format!("HTTP/1.1 {status} ")), "{r}");
                prop_assert!(r.contains("content-type: application/problem+json\r\n"), "{r}");
                let body = r.split("\r\n\r\n").nth(1).unwrap();
                let p: serde_json::Value = serde_json::from_str(body).unwrap();
                prop_assert_eq!(p["status"].as_u64(), Some(status as u64));
            }
            None => prop_assert!(!matches!(status, 400 | 414 | 431) || with_type),
        }
    }
}
