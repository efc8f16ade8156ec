//! The `geogs.v1.Reconstruction` gRPC service over the [`SessionManager`]: wire messages in,
//! decoded frames to sessions, results out; [`SessionError`]s become statuses here and only here.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::{Request, Response, Status, Streaming};
use tracing::Instrument;

use crate::geometry::PinholeIntrinsics;
use crate::run::Preset;
use crate::slam::live::{LiveConfig, Overload};

use super::frames::decode_frame;
use super::proto;
use super::proto::reconstruction_server::Reconstruction;
use super::session::{
    echo, world_from_camera, DecodedFrame, FrameReport, LoopCounts, Replies, Reply, ReplySender,
    Session, SessionError, SessionManager, SessionOptions, SessionPrior, SessionSnapshot,
    SessionState, StreamGuard,
};

/// Request metadata that may carry the session token on unary calls.
pub const TOKEN_HEADER: &str = "x-session-token";
/// Metadata naming the session, on responses (and accepted on requests) so a proxy can route.
pub const SESSION_HEADER: &str = "x-session-id";

impl From<SessionError> for Status {
    fn from(e: SessionError) -> Self {
        Status::new(super::status::classify(&e).0, e.to_string())
    }
}

pub struct ReconstructionService {
    manager: Arc<SessionManager>,
}

impl ReconstructionService {
    pub fn new(manager: Arc<SessionManager>) -> Self {
        Self { manager }
    }
}

/// The wire's convention is the library's (pixel centres at +0.5, the proto's header says so).
pub fn intrinsics_from_proto(k: &proto::Intrinsics) -> PinholeIntrinsics {
    PinholeIntrinsics::new(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
}

pub fn intrinsics_to_proto(k: &PinholeIntrinsics) -> proto::Intrinsics {
    proto::Intrinsics {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        width: k.width,
        height: k.height,
    }
}

pub fn preset_from_proto(p: i32) -> Result<Option<Preset>, Status> {
    match proto::Preset::try_from(p) {
        Ok(proto::Preset::Unspecified) => Ok(None),
        Ok(proto::Preset::Fast) => Ok(Some(Preset::Fast)),
        Ok(proto::Preset::Paper) => Ok(Some(Preset::Paper)),
        Err(_) => Err(Status::invalid_argument(format!("unknown preset {p}"))),
    }
}

/// The session's mapping-behind-tracking settings from `CreateSessionRequest`.
fn live_from_proto(r: &proto::CreateSessionRequest) -> Result<LiveConfig, Status> {
    let (overload, max_pending, max_held) =
        (r.overload, r.max_pending_keyframes, r.max_held_keyframes);
    let overload = match proto::Overload::try_from(overload) {
        Ok(proto::Overload::Unspecified) => LiveConfig::default().overload,
        Ok(proto::Overload::Block) => Overload::Block,
        Ok(proto::Overload::SkipKeyframes) => Overload::SkipKeyframes,
        Err(_) => {
            return Err(Status::invalid_argument(format!(
                "unknown overload {overload}"
            )))
        }
    };
    let default = LiveConfig::default();
    let bounded = |n: u32, name: &str, default: usize| match n {
        0 => Ok(default),
        1..=64 => Ok(n as usize),
        n => Err(Status::invalid_argument(format!(
            "{name} {n}: give 1 to 64 (0: the default, {default})"
        ))),
    };
    Ok(LiveConfig {
        max_pending: bounded(max_pending, "max_pending_keyframes", default.max_pending)?,
        overload,
        max_held: bounded(max_held, "max_held_keyframes", default.max_held)?,
    })
}

fn preset_to_proto(p: Preset) -> proto::Preset {
    match p {
        Preset::Fast => proto::Preset::Fast,
        Preset::Paper => proto::Preset::Paper,
    }
}

fn state_to_proto(s: SessionState) -> proto::SessionState {
    match s {
        SessionState::Created => proto::SessionState::Created,
        SessionState::Active => proto::SessionState::Active,
        SessionState::Closing => proto::SessionState::Closing,
        SessionState::Closed => proto::SessionState::Closed,
        SessionState::Failed => proto::SessionState::Failed,
        SessionState::Interrupted => proto::SessionState::Interrupted,
    }
}

/// Who is shown a session: its owner (who presented the token) sees everything; an
/// unauthenticated listing sees neither the request id (it returns the token) nor server paths.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Audience {
    Owner,
    Public,
}

pub fn info_to_proto(s: &SessionSnapshot, audience: Audience) -> proto::SessionInfo {
    let owner = audience == Audience::Owner;
    proto::SessionInfo {
        session_id: s.id.clone(),
        request_id: if owner {
            s.request_id.clone()
        } else {
            String::new()
        },
        name: s.name.clone(),
        state: state_to_proto(s.state) as i32,
        prior: match s.prior {
            SessionPrior::DepthSensor => proto::Prior::DepthSensor,
            SessionPrior::Vggt => proto::Prior::Vggt,
            SessionPrior::Reference => proto::Prior::Reference,
        } as i32,
        preset: preset_to_proto(s.preset) as i32,
        intrinsics: s.intrinsics.as_ref().map(intrinsics_to_proto),
        frames_received: s.frames_received,
        frames_processed: s.frames_processed,
        frames_dropped: s.frames_dropped,
        keyframes: s.keyframes,
        gaussians: s.gaussians,
        created_at: s.created_at,
        last_activity_at: s.last_activity_at,
        log_path: if owner {
            crate::outputs::OutputDir::new(&s.dir)
                .session_log()
                .display()
                .to_string()
        } else {
            String::new()
        },
        error: s.error.clone().unwrap_or_default(),
        map_full: s.map_full,
        finishable: s.unfinished.is_some(),
        loops: Some(loops_to_proto(&s.loops)),
        limits: Some(proto::SessionLimits {
            max_gaussians: s.max_gaussians,
            max_frame_bytes: s.max_frame_bytes as u64,
            idle_timeout_s: s.idle_timeout.as_secs() as u32,
        }),
        stages: s.stages.as_ref().filter(|_| owner).map(|t| proto::Stages {
            tracking_ms: t.tracking_ms,
            keyframe_selection_ms: t.keyframe_selection_ms,
            map_expansion_ms: t.map_expansion_ms,
            joint_optimization_ms: t.joint_optimization_ms,
            prior_ms: t.prior_ms,
            final_adjustment_ms: t.final_adjustment_ms,
            loop_detection_ms: t.loop_detection_ms,
            pose_graph_ms: t.pose_graph_ms,
            global_adjustment_ms: t.global_adjustment_ms,
            mapping_device_ms: t.mapping_device_ms,
            mapping_wait_ms: t.mapping_wait_ms,
        }),
    }
}

fn result_to_proto(r: &FrameReport) -> proto::FrameResult {
    proto::FrameResult {
        sequence: r.sequence,
        timestamp: r.output.timestamp,
        index: r.output.index as u64,
        pose: Some(pose_to_proto(&r.output.t_cw)),
        keyframe: r.output.keyframe,
        tracking: r.tracking_name(),
        gaussians: r.gaussians,
        queue_depth: r.queue_depth,
        dropped: r.dropped,
        processing_ms: r.processing_ms,
        map_full: r.map_full,
        loops: Some(loops_to_proto(&r.loops)),
        loop_closed: r.loop_correction_ms.is_some(),
        loop_correction_ms: r.loop_correction_ms.unwrap_or(0.0),
        keyframes_updated: r
            .keyframes_updated
            .as_deref()
            .map(|u| proto::KeyframesUpdated {
                keyframes: u
                    .keyframes
                    .iter()
                    .map(|&(index, timestamp, t_cw)| proto::KeyframePose {
                        index: index as u64,
                        timestamp,
                        pose: Some(pose_to_proto(&t_cw)),
                    })
                    .collect(),
                loop_closed: u.loop_closed,
                mapped_indices: u.mapped.iter().map(|&i| i as u64).collect(),
            }),
        anchor_index: r.anchor_index as u64,
        mapping_lag: r.mapping_lag,
        keyframes_skipped: r.keyframes_skipped,
        keyframes_held: r.keyframes_held,
        keyframes_from_held: r.keyframes_from_held.iter().map(|&i| i as u64).collect(),
    }
}

/// A camera-from-world pose as the wire's camera centre and camera-to-world rotation.
fn pose_to_proto(t_cw: &crate::geometry::Se3) -> proto::Pose {
    let t_wc = world_from_camera(t_cw);
    let q = t_wc.rotation;
    proto::Pose {
        tx: t_wc.translation.x,
        ty: t_wc.translation.y,
        tz: t_wc.translation.z,
        qx: q.x,
        qy: q.y,
        qz: q.z,
        qw: q.w,
    }
}

fn loops_to_proto(l: &LoopCounts) -> proto::LoopClosure {
    proto::LoopClosure {
        found: l.found,
        accepted: l.accepted,
        rejected: l.rejected,
        corrections: l.corrections,
        max_correction_ms: l.max_correction_ms,
        place_descriptor: l.place_descriptor.unwrap_or_default().to_string(),
    }
}

/// The credentials the access edge ([`super::auth::GrpcEdge`]) read from the request; a
/// request that did not pass it (a handler called directly) brings none.
fn credentials<T>(req: &Request<T>) -> super::auth::Credentials {
    req.extensions()
        .get::<super::auth::Credentials>()
        .cloned()
        .unwrap_or_default()
}

fn with_session_header<T>(mut resp: Response<T>, id: &str) -> Response<T> {
    if let Ok(v) = MetadataValue::try_from(id) {
        resp.metadata_mut().insert(SESSION_HEADER, v);
    }
    resp
}

/// A stream's first step: its first message must be `open`, naming a session that the routing
/// header (if any) agrees on and the token opens, and that still takes frames.
async fn open_stream(
    manager: &SessionManager,
    inbound: &mut Streaming<proto::StreamFramesRequest>,
    routed: Option<String>,
    token_in_metadata: String,
) -> Result<Arc<Session>, Status> {
    let timeout = manager.config().open_timeout;
    let first = tokio::time::timeout(timeout, inbound.message())
        .await
        .map_err(|_| {
            Status::deadline_exceeded(format!(
                "no `open` message within {:.0} s of the stream's start",
                timeout.as_secs_f64()
            ))
        })??
        .ok_or_else(|| {
            Status::invalid_argument("empty stream: the first message must be `open`")
        })?;
    let open = match first.message {
        Some(proto::stream_frames_request::Message::Open(o)) => o,
        _ => {
            return Err(Status::invalid_argument(
                "the first message of a stream must be `open` (naming the session)",
            ))
        }
    };
    if let Some(routed) = routed.filter(|r| *r != open.session_id) {
        return Err(Status::invalid_argument(format!(
            "x-session-id {} differs from the opened session {}",
            echo(&routed),
            echo(&open.session_id)
        )));
    }
    let secret = match open.session_token.as_str() {
        "" => token_in_metadata,
        t => t.to_string(),
    };
    let session = manager.authorize(&open.session_id, &secret)?;
    let state = session.snapshot().state;
    if matches!(
        state,
        SessionState::Closing | SessionState::Closed | SessionState::Interrupted
    ) {
        return Err(SessionError::Closed(session.id.clone()).into());
    }
    Ok(session)
}

/// The rest of an opened stream: frames in (received, decoded, submitted to the session), the
/// session's answers out, in order; then the status the stream ends with, if it ends on one.
async fn run_stream(
    manager: Arc<SessionManager>,
    _guard: StreamGuard,
    session: Arc<Session>,
    mut inbound: Streaming<proto::StreamFramesRequest>,
    out: mpsc::Sender<Result<proto::StreamFramesResponse, Status>>,
) {
    let mut ending_signal = manager.streams_ending();
    // Per-frame results come from the session's worker on this channel, in order.
    let (reply_tx, reply_rx) = ReplySender::channel(Some(manager.metrics().clone()));
    let forward = tokio::spawn(forward_results(reply_rx, out.clone()));
    // The status a stream ends with is sent after the answers to every frame that was queued
    // before it, so the client learns about all of them.
    let ending: Option<Status> = loop {
        let frame = tokio::select! {
            f = receive_frame(&mut inbound, &session) => f,
            // Past the drain deadline a stream ends even if its client keeps it open.
            _ = ending_signal.wait_for(|end| *end) => Err(SessionError::Draining.into()),
        };
        let frame = match frame {
            Ok(Some(f)) => f,
            // The client finished sending, or vanished: the session stays open.
            Ok(None) => break None,
            Err(s) => break Some(s),
        };
        let decoded = match decode_for(&manager, &session, frame).await {
            Ok(d) => d,
            Err(s) => break Some(s),
        };
        if let Err(e) = session.submit(decoded, reply_tx.clone()).await {
            break Some(e.into());
        }
    };
    drop(reply_tx);
    let _ = forward.await;
    if let Some(status) = ending {
        tracing::debug!(code = ?status.code(), "stream ended: {}", status.message());
        let _ = out.send(Err(status)).await;
    }
}

/// Sends the session's answers to the client until the first error (which ends the stream)
/// or until the client stops listening; a run of answers the client was too slow for is sent
/// as one `gap`.
async fn forward_results(
    mut answers: Replies,
    out: mpsc::Sender<Result<proto::StreamFramesResponse, Status>>,
) {
    use proto::stream_frames_response::Message;
    while let Some(r) = answers.next().await {
        let msg = match r {
            Reply::Result(Ok(rep)) => Ok(Message::Result(result_to_proto(&rep))),
            Reply::Result(Err(e)) => Err(Status::from(e)),
            Reply::Gap(g) => {
                tracing::info!(
                    from = g.from_sequence,
                    to = g.to_sequence,
                    count = g.count,
                    "answers left out for a client that reads too slowly"
                );
                Ok(Message::Gap(proto::ResultsGap {
                    from_sequence: g.from_sequence,
                    to_sequence: g.to_sequence,
                    count: g.count,
                }))
            }
        };
        let failed = msg.is_err();
        let msg = msg.map(|m| proto::StreamFramesResponse { message: Some(m) });
        if out.send(msg).await.is_err() || failed {
            break;
        }
    }
}

/// The stream's next frame: `None` when the client finished sending or vanished; an error
/// status (the frame counted as dropped) for a message too large or one that is not a frame.
async fn receive_frame(
    inbound: &mut Streaming<proto::StreamFramesRequest>,
    session: &Session,
) -> Result<Option<proto::Frame>, Status> {
    let msg = match inbound.message().await {
        Ok(Some(m)) => m,
        Ok(None) => return Ok(None),
        // Over the decoding limit (tonic reports OUT_OF_RANGE): a frame too big.
        Err(s) if s.code() == tonic::Code::OutOfRange => {
            session.count_dropped();
            let msg = format!("frame message too large: {}", s.message());
            return Err(Status::resource_exhausted(msg));
        }
        Err(_) => return Ok(None),
    };
    match msg.message {
        Some(proto::stream_frames_request::Message::Frame(f)) => Ok(Some(f)),
        _ => {
            session.count_dropped();
            Err(Status::invalid_argument(
                "only the first message may be `open`; later ones are frames",
            ))
        }
    }
}

/// Checks a frame's encoded size against the session's limit and decodes it off the async
/// threads; decodes are bounded server-wide (each may hold a frame's pixels). A frame refused
/// here is counted as dropped.
async fn decode_for(
    manager: &SessionManager,
    session: &Session,
    frame: proto::Frame,
) -> Result<DecodedFrame, Status> {
    let size = prost::Message::encoded_len(&frame);
    if size > session.max_frame_bytes() {
        session.count_dropped();
        return Err(Status::resource_exhausted(format!(
            "frame of {size} bytes exceeds the session's {} bytes",
            session.max_frame_bytes()
        )));
    }
    // Refused from the headers whatever the session knows: the frame's own camera stands in
    // for one the session does not have yet.
    let expected = session
        .size_to_expect(&frame)
        .inspect_err(|_| session.count_dropped())?;
    let permit = manager.decode_permit().await;
    let max_pixels = manager.config().max_frame_pixels;
    let decoded =
        tokio::task::spawn_blocking(move || decode_frame(frame, max_pixels, expected)).await;
    drop(permit);
    match decoded {
        Ok(Ok(d)) => Ok(d),
        Ok(Err(e)) => {
            session.count_dropped();
            Err(e.into())
        }
        Err(e) => Err(Status::internal(e.to_string())),
    }
}

type ResultStream = ReceiverStream<Result<proto::StreamFramesResponse, Status>>;

#[tonic::async_trait]
impl Reconstruction for ReconstructionService {
    async fn create_session(
        &self,
        request: Request<proto::CreateSessionRequest>,
    ) -> Result<Response<proto::CreateSessionResponse>, Status> {
        // Whose creation budget a new session takes: the key's holder, else the address.
        let client = match self.manager.config().api_key {
            Some(_) => Some("api-key".to_string()),
            None => request.remote_addr().map(|a| a.ip().to_string()),
        };
        let r = request.into_inner();
        let prior = match proto::Prior::try_from(r.prior) {
            Ok(proto::Prior::Unspecified | proto::Prior::DepthSensor) => SessionPrior::DepthSensor,
            Ok(proto::Prior::Vggt) => SessionPrior::Vggt,
            Ok(proto::Prior::Reference) => SessionPrior::Reference,
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "unknown prior {}",
                    r.prior
                )))
            }
        };
        let limits = r.limits.unwrap_or_default();
        let live = live_from_proto(&r)?;
        let opts = SessionOptions {
            request_id: r.request_id,
            name: r.name,
            prior,
            preset: preset_from_proto(r.preset)?,
            intrinsics: r.intrinsics.as_ref().map(intrinsics_from_proto),
            max_gaussians: Some(limits.max_gaussians),
            max_frame_bytes: Some(limits.max_frame_bytes as usize),
            idle_timeout: Some(Duration::from_secs(limits.idle_timeout_s as u64)),
            live,
        };
        let (session, _created) = self.manager.create_for(client.as_deref(), opts)?;
        let resp = proto::CreateSessionResponse {
            session_id: session.id.clone(),
            session_token: session.token().to_string(),
            session: Some(info_to_proto(&session.snapshot(), Audience::Owner)),
        };
        Ok(with_session_header(Response::new(resp), &session.id))
    }

    type StreamFramesStream = ResultStream;

    async fn stream_frames(
        &self,
        request: Request<Streaming<proto::StreamFramesRequest>>,
    ) -> Result<Response<Self::StreamFramesStream>, Status> {
        if self.manager.is_draining() {
            return Err(SessionError::Draining.into());
        }
        let routed = request
            .metadata()
            .get(SESSION_HEADER)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let from_metadata = credentials(&request).for_session("");
        let mut inbound = request.into_inner();
        let session = open_stream(&self.manager, &mut inbound, routed, from_metadata).await?;
        let (tx, rx) = mpsc::channel(64);
        let opened = proto::StreamFramesResponse {
            message: Some(proto::stream_frames_response::Message::Opened(
                info_to_proto(&session.snapshot(), Audience::Owner),
            )),
        };
        let _ = tx.send(Ok(opened)).await;
        let id = session.id.clone();
        let span = tracing::info_span!("stream", session = %id);
        // Counted as open from here, so a drain that starts now waits for this stream.
        let guard = self.manager.stream_started();
        tokio::spawn(
            run_stream(self.manager.clone(), guard, session, inbound, tx).instrument(span),
        );
        Ok(with_session_header(
            Response::new(ReceiverStream::new(rx)),
            &id,
        ))
    }

    async fn get_session(
        &self,
        request: Request<proto::GetSessionRequest>,
    ) -> Result<Response<proto::SessionInfo>, Status> {
        let token = credentials(&request).for_session(&request.get_ref().session_token);
        let id = request.into_inner().session_id;
        let s = self.manager.authorize(&id, &token)?;
        Ok(with_session_header(
            Response::new(info_to_proto(&s.snapshot(), Audience::Owner)),
            &id,
        ))
    }

    async fn list_sessions(
        &self,
        request: Request<proto::ListSessionsRequest>,
    ) -> Result<Response<proto::ListSessionsResponse>, Status> {
        let r = request.into_inner();
        let size = SessionManager::page_size(Some(r.page_size.into()));
        let (page, next_page_token) = self.manager.list_page(size, &r.page_token)?;
        let sessions = page
            .iter()
            .map(|s| info_to_proto(s, Audience::Public))
            .collect();
        Ok(Response::new(proto::ListSessionsResponse {
            sessions,
            next_page_token,
        }))
    }

    async fn close_session(
        &self,
        request: Request<proto::CloseSessionRequest>,
    ) -> Result<Response<proto::SessionInfo>, Status> {
        let token = credentials(&request).for_session(&request.get_ref().session_token);
        let req = request.into_inner();
        let id = req.session_id;
        let s = self.manager.authorize(&id, &token)?;
        if req.return_at_once {
            s.close_in_background().await?;
        } else {
            s.close().await?;
        }
        Ok(with_session_header(
            Response::new(info_to_proto(&s.snapshot(), Audience::Owner)),
            &id,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A client that names no overload gets results at the frame rate (skip-keyframes); one
    /// that asks for back-pressure gets it; the bounds are checked.
    #[test]
    fn overload_defaults_to_skipping_keyframes() {
        let req = |overload: proto::Overload, held: u32| proto::CreateSessionRequest {
            overload: overload as i32,
            max_held_keyframes: held,
            ..Default::default()
        };
        let live = live_from_proto(&req(proto::Overload::Unspecified, 0)).unwrap();
        assert_eq!(live.overload, Overload::SkipKeyframes);
        assert_eq!(live, LiveConfig::default());
        let live = live_from_proto(&req(proto::Overload::Block, 0)).unwrap();
        assert_eq!(live.overload, Overload::Block);
        assert_eq!(
            live_from_proto(&req(proto::Overload::SkipKeyframes, 7))
                .unwrap()
                .max_held,
            7
        );
        let e = live_from_proto(&req(proto::Overload::Unspecified, 65)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("max_held_keyframes 65"), "{e:?}");
        let mut bad = req(proto::Overload::Unspecified, 0);
        bad.overload = 9;
        assert!(live_from_proto(&bad)
            .unwrap_err()
            .message()
            .contains("unknown overload 9"));
    }
}
