//! The Rust client behind `geogs stream`: creates a session, streams a dataset's frames (PNG
//! colour, raw float depth: lossless, so the server sees exactly what `geogs run` would), reads
//! one result per frame, and closes the session.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use tokio::sync::{mpsc, Semaphore};
use tokio_stream::wrappers::ReceiverStream;

use crate::dataset::Dataset;
use crate::run::Preset;

use super::proto;
use super::proto::reconstruction_client::ReconstructionClient;

#[derive(Clone, Debug)]
pub struct StreamOptions {
    /// Frames per second to send at; `None` = as fast as the server acknowledges.
    pub rate: Option<f64>,
    /// Frames sent ahead of the last acknowledged one when not rate-limited.
    pub window: usize,
    pub preset: Preset,
    pub name: String,
    /// Stop after this many frames without closing the session (to test reconnects).
    pub stop_after: Option<usize>,
    pub close: bool,
    /// The server's API key, sent as `authorization: Bearer KEY` when creating the session.
    pub api_key: Option<String>,
    /// A monocular session (the server's VGGT prior): images only, no depth, no intrinsics.
    pub monocular: bool,
    /// A monocular session on the server's evaluation-only reference prior (`geogs serve
    /// --reference-prior`, made from this same dataset): images only.
    pub reference_prior: bool,
    /// What the session does when mapping falls behind tracking (`None`: the server's
    /// default, skip-keyframes), and after how many keyframes (0: the server's default).
    pub overload: Option<crate::slam::live::Overload>,
    pub max_pending_keyframes: u32,
    /// Keyframes held for mapping at most under skip_keyframes (0: the server's).
    pub max_held_keyframes: u32,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            rate: None,
            window: 4,
            preset: Preset::Fast,
            name: String::new(),
            stop_after: None,
            close: true,
            api_key: None,
            monocular: false,
            reference_prior: false,
            overload: None,
            max_pending_keyframes: 0,
            max_held_keyframes: 0,
        }
    }
}

#[derive(Clone, Debug)]
pub struct StreamSummary {
    pub session_id: String,
    pub session_token: String,
    pub results: Vec<proto::FrameResult>,
    /// Per result (aligned with `results`): milliseconds from when the frame was due (with a
    /// rate: its slot in the schedule, so that a server that holds the stream back shows as
    /// latency) or sent (without) to its answer.
    pub latency_ms: Vec<f64>,
    /// Runs of frames whose results the server left out because this client read too slowly
    /// (`results` lacks them; REST `…/frames?from=` has them).
    pub gaps: Vec<proto::ResultsGap>,
    /// From the first frame sent to the last result (the sustained streaming rate's base).
    pub streaming_s: f64,
    /// Including the close (final adjustment and flushing on the server).
    pub wall_s: f64,
    /// The session as the server reports it at the end (after closing, if asked).
    pub session: proto::SessionInfo,
}

/// What [`stream_dataset`] reports while it runs.
#[derive(Clone, Copy, Debug)]
pub enum StreamEvent<'a> {
    /// The server's answer to one frame.
    Result(&'a proto::FrameResult),
    /// Every frame is answered and the session is being closed: the server's final adjustment
    /// and outputs (minutes on a CPU), with nothing to report until it ends.
    Closing,
}

/// The first message of a stream: which session, with its token.
pub fn open_message(session_id: &str, token: &str) -> proto::StreamFramesRequest {
    proto::StreamFramesRequest {
        message: Some(proto::stream_frames_request::Message::Open(
            proto::OpenStream {
                session_id: session_id.into(),
                session_token: token.into(),
            },
        )),
    }
}

/// A frame message.
pub fn frame_message(frame: proto::Frame) -> proto::StreamFramesRequest {
    proto::StreamFramesRequest {
        message: Some(proto::stream_frames_request::Message::Frame(frame)),
    }
}

/// Encodes dataset frame `i` as a wire frame.
pub fn encode_frame(ds: &dyn Dataset, i: usize) -> Result<proto::Frame> {
    let f = ds.frame(i)?;
    let mut png = Vec::new();
    f.rgb
        .write_to(
            &mut std::io::Cursor::new(&mut png),
            ::image::ImageFormat::Png,
        )
        .context("encoding PNG")?;
    let depth = f.depth.as_ref().map(|d| proto::Depth {
        data: Some(proto::depth::Data::RawF32(proto::RawDepthF32 {
            width: d.width,
            height: d.height,
            data: d.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        })),
    });
    let k = f.intrinsics.or(ds.intrinsics());
    Ok(proto::Frame {
        sequence: i as u64,
        timestamp: f.timestamp,
        image: Some(proto::Image {
            data: Some(proto::image::Data::Encoded(png)),
        }),
        depth,
        intrinsics: k.as_ref().map(super::grpc::intrinsics_to_proto),
    })
}

/// Streams `ds` to the server at `url`; `on_event` sees every result as it arrives, then the
/// close.
pub async fn stream_dataset(
    url: &str,
    ds: Arc<dyn Dataset + Send + Sync>,
    opts: &StreamOptions,
    mut on_event: impl FnMut(StreamEvent<'_>),
) -> Result<StreamSummary> {
    let mut client = ReconstructionClient::connect(url.to_string())
        .await
        .with_context(|| format!("cannot connect to {url}"))?
        .max_decoding_message_size(64 << 20);
    // The request id returns the session's token: random, never derived from guessable state.
    let request_id = super::session::random_hex();
    let mut create = tonic::Request::new(proto::CreateSessionRequest {
        request_id,
        preset: match opts.preset {
            Preset::Fast => proto::Preset::Fast,
            Preset::Paper => proto::Preset::Paper,
        } as i32,
        name: opts.name.clone(),
        prior: if opts.reference_prior {
            proto::Prior::Reference
        } else if opts.monocular {
            proto::Prior::Vggt
        } else {
            proto::Prior::Unspecified
        } as i32,
        overload: match opts.overload {
            None => proto::Overload::Unspecified,
            Some(crate::slam::live::Overload::Block) => proto::Overload::Block,
            Some(crate::slam::live::Overload::SkipKeyframes) => proto::Overload::SkipKeyframes,
        } as i32,
        max_pending_keyframes: opts.max_pending_keyframes,
        max_held_keyframes: opts.max_held_keyframes,
        ..Default::default()
    });
    if let Some(key) = &opts.api_key {
        let v = format!("Bearer {key}")
            .parse()
            .context("the API key is not valid in a header")?;
        create.metadata_mut().insert("authorization", v);
    }
    let created = client
        .create_session(create)
        .await
        .context("CreateSession")?
        .into_inner();
    let start = Instant::now();
    let n = opts.stop_after.unwrap_or(ds.len()).min(ds.len());
    // When each frame was due (rate) or sent, by sequence number.
    let sent_at: Arc<std::sync::Mutex<Vec<Option<Instant>>>> =
        Arc::new(std::sync::Mutex::new(vec![None; n]));
    let (tx, rx) = mpsc::channel(2);
    let window = Arc::new(Semaphore::new(opts.window.max(1)));
    tx.send(open_message(&created.session_id, &created.session_token))
        .await
        .ok();
    let producer = {
        let (ds, window, rate) = (ds.clone(), window.clone(), opts.rate);
        let opts_monocular = opts.monocular || opts.reference_prior;
        let sent_at = sent_at.clone();
        tokio::spawn(async move {
            let period = rate.map(|r| Duration::from_secs_f64(1.0 / r.max(1e-3)));
            let first = Instant::now();
            for i in 0..n {
                let due = period.map(|p| first + p * i as u32);
                if let Some(due) = due {
                    tokio::time::sleep_until(due.into()).await;
                }
                if rate.is_none() {
                    match window.acquire().await {
                        Ok(p) => p.forget(),
                        Err(_) => break,
                    }
                }
                let ds = ds.clone();
                let monocular = opts_monocular;
                let frame = tokio::task::spawn_blocking(move || {
                    let mut f = encode_frame(ds.as_ref(), i)?;
                    if monocular {
                        (f.depth, f.intrinsics) = (None, None);
                    }
                    anyhow::Ok(f)
                })
                .await??;
                let at = due.unwrap_or_else(Instant::now);
                sent_at.lock().unwrap()[i] = Some(at);
                if tx.send(frame_message(frame)).await.is_err() {
                    break;
                }
            }
            anyhow::Ok(())
        })
    };
    // The session id as metadata on every call after CreateSession, so a proxy in front of
    // several servers can route the session's calls to one (docker/k8s/envoy.yaml).
    let routed = |r: &mut tonic::metadata::MetadataMap| {
        if let Ok(v) = created.session_id.parse() {
            r.insert(super::grpc::SESSION_HEADER, v);
        }
    };
    let mut open = tonic::Request::new(ReceiverStream::new(rx));
    routed(open.metadata_mut());
    let mut responses = client
        .stream_frames(open)
        .await
        .context("StreamFrames")?
        .into_inner();
    let (mut results, mut gaps) = (Vec::with_capacity(n), Vec::new());
    let mut latency_ms = Vec::with_capacity(n);
    // Every frame is answered by a result or inside a gap.
    let answered = |results: &Vec<_>, gaps: &Vec<proto::ResultsGap>| {
        results.len() + gaps.iter().map(|g| g.count as usize).sum::<usize>()
    };
    while answered(&results, &gaps) < n {
        match responses.message().await {
            Ok(Some(m)) => match m.message {
                Some(proto::stream_frames_response::Message::Result(r)) => {
                    let sent = sent_at.lock().unwrap().get(r.sequence as usize).copied();
                    let ms = sent
                        .flatten()
                        .map_or(f64::NAN, |t| t.elapsed().as_secs_f64() * 1e3);
                    latency_ms.push(ms);
                    on_event(StreamEvent::Result(&r));
                    results.push(r);
                    window.add_permits(1);
                }
                Some(proto::stream_frames_response::Message::Gap(g)) => {
                    tracing::warn!(
                        from = g.from_sequence,
                        to = g.to_sequence,
                        "the server left out {} results: this client read too slowly",
                        g.count
                    );
                    window.add_permits(g.count as usize);
                    gaps.push(g);
                }
                Some(proto::stream_frames_response::Message::Opened(_)) | None => {}
            },
            Ok(None) => bail!(
                "the server ended the stream after {} of {n} results",
                results.len()
            ),
            Err(s) => bail!("frame {}: {}: {}", results.len(), s.code(), s.message()),
        }
    }
    let streaming_s = start.elapsed().as_secs_f64();
    producer.await??;
    drop(responses);
    let session = if opts.close {
        on_event(StreamEvent::Closing);
        let mut req = tonic::Request::new(proto::CloseSessionRequest {
            session_id: created.session_id.clone(),
            session_token: created.session_token.clone(),
            ..Default::default()
        });
        req.set_timeout(Duration::from_secs(3600));
        routed(req.metadata_mut());
        client
            .close_session(req)
            .await
            .context("CloseSession")?
            .into_inner()
    } else {
        let mut req = tonic::Request::new(proto::GetSessionRequest {
            session_id: created.session_id.clone(),
            session_token: created.session_token.clone(),
        });
        routed(req.metadata_mut());
        client
            .get_session(req)
            .await
            .context("GetSession")?
            .into_inner()
    };
    Ok(StreamSummary {
        session_id: created.session_id,
        session_token: created.session_token,
        results,
        latency_ms,
        gaps,
        streaming_s,
        wall_s: start.elapsed().as_secs_f64(),
        session,
    })
}
