//! The REST API's JSON bodies as types, so `/openapi.json` describes exactly what the handlers
//! send (utoipa derives each schema from the type the handler serialises).

use serde::{Deserialize, Serialize};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{IntoParams, Modify, OpenApi, ToSchema};

use crate::service::session::{FrameReport, KeyframeRevision};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::service::session::SessionSnapshot;
use crate::slam::pipeline::StageTimes;

/// An error (RFC 9457), served as `application/problem+json`.
#[derive(Serialize, ToSchema)]
pub struct ProblemBody {
    /// Always `about:blank`: `title` is the status's reason phrase.
    #[serde(rename = "type")]
    pub kind: String,
    pub title: String,
    pub status: u16,
    /// What was wrong with this request.
    pub detail: String,
}

#[derive(Serialize, ToSchema)]
pub struct Ready {
    pub ready: bool,
}

/// What any listing shows of a session.
#[derive(Serialize, ToSchema)]
pub struct SessionSummary {
    pub session_id: String,
    pub name: String,
    /// `created`, `active`, `closing`, `closed`, `failed` or `interrupted`.
    #[schema(value_type = String, example = "active")]
    pub state: crate::service::session::SessionState,
    /// `depth_sensor`, `vggt` or `reference` (the evaluation prior, `--reference-prior`).
    #[schema(value_type = String, example = "depth_sensor")]
    pub prior: crate::service::session::SessionPrior,
    /// `fast` or `paper`.
    #[schema(value_type = String, example = "fast")]
    pub preset: crate::run::Preset,
    pub frames_received: u64,
    pub frames_processed: u64,
    pub keyframes: u64,
    pub gaussians: u64,
    /// Unix seconds.
    pub created_at: f64,
    pub last_activity_at: f64,
}

impl From<&SessionSnapshot> for SessionSummary {
    fn from(s: &SessionSnapshot) -> Self {
        Self {
            session_id: s.id.clone(),
            name: s.name.clone(),
            state: s.state,
            prior: s.prior,
            preset: s.preset,
            frames_received: s.frames_received,
            frames_processed: s.frames_processed,
            keyframes: s.keyframes,
            gaussians: s.gaussians,
            created_at: s.created_at,
            last_activity_at: s.last_activity_at,
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct SessionList {
    /// Oldest first.
    pub sessions: Vec<SessionSummary>,
    /// Pass as `page_token` for the next page; empty on the last.
    pub next_page_token: String,
}

/// A camera-to-world pose (the TUM convention).
#[derive(Serialize, Deserialize, ToSchema)]
pub struct PoseJson {
    pub timestamp: f64,
    /// The camera centre in world coordinates.
    pub position: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
}

impl PoseJson {
    pub fn new(timestamp: f64, t_cw: &Se3) -> Self {
        let t_wc = t_cw.inverse();
        let (q, c) = (t_wc.rotation, t_wc.translation);
        Self {
            timestamp,
            position: [c.x, c.y, c.z],
            quaternion_xyzw: [q.x, q.y, q.z, q.w],
        }
    }
}

/// `…/trajectory?format=json` (written by `Trajectory::to_string`; tests/integration/rest.rs reads it
/// back as this type).
#[derive(Serialize, Deserialize, ToSchema)]
pub struct PoseList {
    /// Always `camera_to_world`.
    pub convention: String,
    pub poses: Vec<PoseJson>,
}

/// Pinhole intrinsics in pixels, pixel centres at +0.5.
#[derive(Serialize, ToSchema)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl From<&PinholeIntrinsics> for Camera {
    fn from(k: &PinholeIntrinsics) -> Self {
        Self {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
        }
    }
}

/// Mean milliseconds per keyframe of the pipeline's stages (the paper's Table III rows).
#[derive(Serialize, ToSchema)]
pub struct Stages {
    pub tracking_ms: f64,
    pub keyframe_selection_ms: f64,
    pub map_expansion_ms: f64,
    pub joint_optimization_ms: f64,
    pub prior_ms: f64,
    /// In total, not per keyframe.
    pub final_adjustment_ms: f64,
    /// Loop closure: place recognition with verification, pose graph, global map adjustment.
    pub loop_detection_ms: f64,
    pub pose_graph_ms: f64,
    pub global_adjustment_ms: f64,
    /// In total: the device time of the session's mapping slices (optimisation steps that
    /// update the map) and the time they waited for their turn on the shared device.
    pub mapping_device_ms: f64,
    pub mapping_wait_ms: f64,
}

impl From<&StageTimes> for Stages {
    fn from(t: &StageTimes) -> Self {
        Self {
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
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct Limits {
    pub max_gaussians: u64,
    pub max_frame_bytes: usize,
    pub idle_timeout_s: f64,
}

/// One session in full (token or API key required).
#[derive(Serialize, ToSchema)]
pub struct SessionDetail {
    #[serde(flatten)]
    pub summary: SessionSummary,
    pub frames_dropped: u64,
    /// The map holds `limits.max_gaussians` and no longer grows.
    pub map_full: bool,
    /// The server's shutdown deadline cut the session's optimisation short: CLOSED with the
    /// map as it stood; `geogs replay` finishes an RGB-D session (gRPC `SessionInfo.finishable`).
    pub finishable: bool,
    pub error: Option<String>,
    pub camera: Option<Camera>,
    /// The newest resolved frame's pose.
    pub last_pose: Option<PoseJson>,
    pub stages_ms_per_keyframe: Option<Stages>,
    /// Loop closure so far.
    pub loops: crate::service::session::LoopCounts,
    pub limits: Limits,
}

impl From<&SessionSnapshot> for SessionDetail {
    fn from(s: &SessionSnapshot) -> Self {
        Self {
            summary: s.into(),
            frames_dropped: s.frames_dropped,
            map_full: s.map_full,
            finishable: s.unfinished.is_some(),
            error: s.error.clone(),
            camera: s.intrinsics.as_ref().map(Camera::from),
            last_pose: s.last_pose.map(|(t, p)| PoseJson::new(t, &p)),
            stages_ms_per_keyframe: s.stages.as_ref().map(Stages::from),
            loops: s.loops,
            limits: Limits {
                max_gaussians: s.max_gaussians,
                max_frame_bytes: s.max_frame_bytes,
                idle_timeout_s: s.idle_timeout.as_secs_f64(),
            },
        }
    }
}

/// `GET /v1/sessions` query.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListQuery {
    /// Sessions per page (0 or none: 100; at most 1000), as `ListSessions`.
    pub page_size: Option<u64>,
    /// `next_page_token` of the previous page.
    #[serde(default)]
    pub page_token: String,
}

/// `…/trajectory` query.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct TrajectoryQuery {
    /// `tum` (default), `kitti` or `json`.
    pub format: Option<String>,
    /// Only the keyframes' poses.
    #[serde(default)]
    pub keyframes: bool,
}

/// `…/render` query: exactly one of `pose` and `keyframe`.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RenderQuery {
    /// Camera-to-world `tx,ty,tz,qx,qy,qz,qw` (TUM order).
    pub pose: Option<String>,
    /// Keyframe N's pose (0-based, in keyframe order).
    pub keyframe: Option<usize>,
    /// `fx,fy,cx,cy` in pixels of the requested size (default: the session's camera, scaled).
    pub intrinsics: Option<String>,
    /// With `height`; default: the session's frame size.
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// `color` (PNG, or JPEG by `Accept`) or `depth` (16-bit PNG, millimetres, 0 = no surface).
    pub output: Option<String>,
}

/// `…/frames` query.
#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct FramesQuery {
    /// The first frame's sequence number (default 0: the oldest result kept).
    #[serde(default)]
    pub from: u64,
    /// Results per page (default 1000, at most 10 000).
    pub limit: Option<usize>,
}

/// One frame's result, as the gRPC stream sent it (`FrameResult`): its pose camera-to-world.
#[derive(Serialize, Deserialize, ToSchema)]
pub struct FrameResultJson {
    pub sequence: u64,
    /// The frame's index in the session (accepted frames only).
    pub index: u64,
    pub timestamp: f64,
    /// The camera centre in world coordinates, when the frame was processed.
    pub position: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
    pub keyframe: bool,
    /// How the pose was found (as `FrameResult.tracking`).
    pub tracking: String,
    pub gaussians: u64,
    pub queue_depth: u32,
    pub dropped: u64,
    pub processing_ms: f64,
    pub map_full: bool,
    pub loop_closed: bool,
    pub loop_correction_ms: f64,
    /// Keyframe poses that mapping revised since the previous result (as gRPC's
    /// `KeyframesUpdated`: frames anchored at a moved keyframe move with it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keyframes_updated: Option<KeyframesUpdatedJson>,
    /// The keyframe this frame's pose follows (its frame index).
    #[serde(default)]
    pub anchor_index: u64,
    /// Keyframes handed to mapping but not yet mapped after this frame.
    #[serde(default)]
    pub mapping_lag: u32,
    /// Held keyframes a newer one replaced before mapping had room, so far (the session's
    /// overload policy `skip_keyframes`): they stay frames.
    #[serde(default)]
    pub keyframes_skipped: u64,
    /// Keyframes held for mapping after this frame (`skip_keyframes`).
    #[serde(default)]
    pub keyframes_held: u32,
    /// Held keyframes that became keyframes at this frame (as gRPC's
    /// `FrameResult.keyframes_from_held`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub keyframes_from_held: Vec<u64>,
}

/// Revised keyframe poses (gRPC `KeyframesUpdated`).
#[derive(Serialize, Deserialize, ToSchema)]
pub struct KeyframesUpdatedJson {
    pub keyframes: Vec<KeyframePoseJson>,
    pub loop_closed: bool,
    /// Frame indices of the keyframes whose mapping finished since the previous result.
    pub mapped_indices: Vec<u64>,
}

impl From<&KeyframeRevision> for KeyframesUpdatedJson {
    fn from(u: &KeyframeRevision) -> Self {
        Self {
            keyframes: u
                .keyframes
                .iter()
                .map(|&(index, timestamp, t_cw)| KeyframePoseJson {
                    index: index as u64,
                    pose: PoseJson::new(timestamp, &t_cw),
                })
                .collect(),
            loop_closed: u.loop_closed,
            mapped_indices: u.mapped.iter().map(|&i| i as u64).collect(),
        }
    }
}

/// A keyframe's frame index with its pose.
#[derive(Serialize, Deserialize, ToSchema)]
pub struct KeyframePoseJson {
    pub index: u64,
    #[serde(flatten)]
    pub pose: PoseJson,
}

impl From<&FrameReport> for FrameResultJson {
    fn from(r: &FrameReport) -> Self {
        let p = PoseJson::new(r.output.timestamp, &r.output.t_cw);
        Self {
            sequence: r.sequence,
            index: r.output.index as u64,
            timestamp: r.output.timestamp,
            position: p.position,
            quaternion_xyzw: p.quaternion_xyzw,
            keyframe: r.output.keyframe,
            tracking: r.tracking_name(),
            gaussians: r.gaussians,
            queue_depth: r.queue_depth,
            dropped: r.dropped,
            processing_ms: r.processing_ms,
            map_full: r.map_full,
            loop_closed: r.loop_correction_ms.is_some(),
            loop_correction_ms: r.loop_correction_ms.unwrap_or(0.0),
            keyframes_updated: r
                .keyframes_updated
                .as_deref()
                .map(KeyframesUpdatedJson::from),
            anchor_index: r.anchor_index as u64,
            mapping_lag: r.mapping_lag,
            keyframes_skipped: r.keyframes_skipped,
            keyframes_held: r.keyframes_held,
            keyframes_from_held: r.keyframes_from_held.iter().map(|&i| i as u64).collect(),
        }
    }
}

/// One server-sent event of `…/events`: the SSE `event:` line is the tag below and the
/// `data:` line the JSON of its payload (one type per event, so the document names every
/// field a watcher reads).
#[derive(Serialize, ToSchema)]
#[serde(tag = "event", content = "data", rename_all = "snake_case")]
pub enum SessionEventJson {
    /// Per processed frame.
    Frame(FrameEventJson),
    /// After a `frame`, when mapping (behind tracking) moved keyframes.
    KeyframesUpdated(KeyframesUpdatedJson),
    /// When mapping closed a loop (poses and map corrected).
    Loop(LoopEventJson),
    /// After a keyframe's `frame`.
    Keyframe(KeyframeEventJson),
    /// This watcher fell behind and skipped events.
    Lagged(LaggedEventJson),
    /// The session's final state; the last event.
    End(EndEventJson),
}

impl SessionEventJson {
    /// The SSE event name and its data (JSON text).
    pub fn name_and_data(&self) -> (String, String) {
        let v = serde_json::to_value(self).expect("an event serialises");
        let name = v["event"].as_str().expect("tagged").to_string();
        (name, v["data"].to_string())
    }
}

/// `frame`: the frame's pose camera-to-world and how the session stands after it.
#[derive(Serialize, ToSchema)]
pub struct FrameEventJson {
    #[serde(flatten)]
    pub pose: PoseJson,
    pub sequence: u64,
    pub keyframe: bool,
    /// How the pose was found (as `FrameResult.tracking`).
    pub tracking: String,
    pub gaussians: u64,
    pub map_full: bool,
    pub queue_depth: u32,
    pub processing_ms: f64,
    /// The keyframe this frame's pose follows (its frame index).
    pub anchor_index: u64,
    /// Keyframes handed to mapping but not yet mapped after this frame.
    pub mapping_lag: u32,
    /// Held keyframes that became keyframes at this frame (as `FrameResult`'s): the frames
    /// from each on follow it.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub keyframes_from_held: Vec<u64>,
}

impl From<&FrameReport> for FrameEventJson {
    fn from(r: &FrameReport) -> Self {
        Self {
            pose: PoseJson::new(r.output.timestamp, &r.output.t_cw),
            sequence: r.sequence,
            keyframe: r.output.keyframe,
            tracking: r.tracking_name(),
            gaussians: r.gaussians,
            map_full: r.map_full,
            queue_depth: r.queue_depth,
            processing_ms: r.processing_ms,
            anchor_index: r.anchor_index as u64,
            mapping_lag: r.mapping_lag,
            keyframes_from_held: r.keyframes_from_held.iter().map(|&i| i as u64).collect(),
        }
    }
}

/// `loop`: the correction's time and the session's loop counts after it.
#[derive(Serialize, ToSchema)]
pub struct LoopEventJson {
    pub sequence: u64,
    pub correction_ms: f64,
    pub loops: crate::service::session::LoopCounts,
}

/// `keyframe`: the map's size after the keyframe.
#[derive(Serialize, ToSchema)]
pub struct KeyframeEventJson {
    pub sequence: u64,
    pub gaussians: u64,
}

/// `lagged`: how many events this watcher missed.
#[derive(Serialize, ToSchema)]
pub struct LaggedEventJson {
    pub skipped: u64,
}

/// `end`: the session's final state.
#[derive(Serialize, ToSchema)]
pub struct EndEventJson {
    /// `closed`, `failed` or `interrupted`.
    #[schema(value_type = String, example = "closed")]
    pub state: crate::service::session::SessionState,
}

/// `…/frames`: kept results from `from` on.
#[derive(Serialize, Deserialize, ToSchema)]
pub struct FrameList {
    pub frames: Vec<FrameResultJson>,
    /// The oldest sequence number still kept (results before it are gone); absent when none
    /// is kept (no frame yet, or a session from before a restart).
    pub oldest_kept: Option<u64>,
    /// Pass as `from` for the next page; absent on the last.
    pub next_from: Option<u64>,
}

/// The document's header and its bearer scheme; the paths come from the routes
/// (`utoipa_axum::routes!` in `super::router`).
#[derive(OpenApi)]
#[openapi(
    info(
        title = "GeoGS REST API",
        description = "Sessions, trajectories, rendered views, the map (3DGS PLY) and the \
                       MCAP log of the GeoGS reconstruction service. Frames are streamed over \
                       gRPC (`geogs.v1.Reconstruction`). Session routes need `Authorization: \
                       Bearer` with the session's token or the server's API key."
    ),
    modifiers(&BearerAuth)
)]
pub struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        let c = api.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some("The session's token or the server's API key"))
                    .build(),
            ),
        );
    }
}
