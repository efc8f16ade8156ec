//! One MCAP log per session, written as frames arrive: zstd chunks with Foxglove's protobuf
//! schemas (so Foxglove, Lichtblick and Rerun open it) plus `/geogs/frames`, every frame
//! message as received, for `geogs replay`.
//!
//! Crash safety: each received frame's records end their chunk and are flushed to the file
//! before the frame is processed (and so before it is acknowledged). A killed server leaves a
//! file without summary or end magic whose complete chunks hold every acknowledged frame;
//! readers that scan linearly (Python `mcap`, [`read_frames`]) recover them.
//!
//! Channels: `/camera/image` (`foxglove.CompressedImage`, the original bytes, or
//! `foxglove.RawImage` for raw RGB8 on `/camera/image_raw`), `/camera/depth` (`RawImage`
//! 32FC1, metres), `/camera/calibration` (`foxglove.CameraCalibration`), `/tf`
//! (`foxglove.FrameTransform` world → camera), `/camera/pose` (`foxglove.PoseInFrame`),
//! `/prior/depth` and `/prior/calibration` (monocular sessions: the prior's confident depth in
//! the map's scale and the camera it gave, per keyframe),
//! `/keyframes` (`foxglove.PosesInFrame`, again after a loop correction with the corrected
//! poses), `/loops` (JSON: the pose graph's loop edges after each correction), `/map/points` (`foxglove.PointCloud` of Gaussian
//! centres and colours after each keyframe, subsampled), `/log` (`foxglove.Log`),
//! `/geogs/session` (JSON: preset, camera, pipeline configuration) and `/geogs/frames`
//! (`geogs.v1.Frame`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use prost::Message as _;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::splat::Gaussian;

use super::proto;
use super::proto::foxglove as fg;

/// JSON schema of the `/geogs/session` record (what `geogs replay` needs).
const SESSION_JSON_SCHEMA: &str = r#"{"type":"object","properties":{"session_id":{"type":"string"},"request_id_sha256":{"type":"string"},"name":{"type":"string"},"prior":{"type":"string"},"preset":{"type":"string"},"intrinsics":{"type":["object","null"]},"pipeline_config":{"type":["object","null"]},"created_at":{"type":"number"}}}"#;

/// JSON schema of a `/loops` record (see `Recorder::loops`).
const LOOPS_JSON_SCHEMA: &str = r#"{"type":"object","properties":{"edges":{"type":"array","items":{"type":"object","properties":{"query_keyframe":{"type":"integer"},"matched_keyframe":{"type":"integer"},"query_frame":{"type":"integer"},"matched_frame":{"type":"integer"},"query_timestamp":{"type":"number"},"matched_timestamp":{"type":"number"},"similarity":{"type":"number"},"inlier_fraction":{"type":"number"},"depth_rmse_m":{"type":"number"},"from_sparse":{"type":"boolean"},"scale":{"type":"number"},"matched_from_query":{"type":"object","properties":{"translation":{"type":"array","items":{"type":"number"}},"quaternion_xyzw":{"type":"array","items":{"type":"number"}}}}}}},"found":{"type":"integer"},"accepted":{"type":"integer"},"rejected":{"type":"integer"},"corrections":{"type":"integer"},"correction_ms":{"type":"number"}}}"#;

/// Most Gaussian centres in one `/map/points` message.
pub const MAX_CLOUD_POINTS: usize = 50_000;

#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("MCAP {path}: {source}")]
    Mcap {
        path: String,
        source: mcap::McapError,
    },
    #[error("cannot create {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("MCAP {path}: {msg}")]
    Read { path: String, msg: String },
}

struct Channels {
    session: u16,
    frames: u16,
    image: u16,
    image_raw: u16,
    depth: u16,
    calibration: u16,
    tf: u16,
    pose: u16,
    keyframes: u16,
    points: u16,
    log: u16,
    prior_depth: u16,
    prior_calibration: u16,
    loops: u16,
}

pub struct Recorder {
    path: String,
    w: mcap::Writer<BufWriter<File>>,
    ch: Channels,
    seq: u32,
    calibrated: bool,
}

fn stamp(t: f64) -> Option<prost_types::Timestamp> {
    let t = if t.is_finite() { t.max(0.0) } else { 0.0 };
    Some(prost_types::Timestamp {
        seconds: t.floor() as i64,
        nanos: ((t - t.floor()) * 1e9).round().min(999_999_999.0) as i32,
    })
}

fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn fg_pose(t_wc: &Se3) -> fg::Pose {
    let (p, q) = (t_wc.translation, t_wc.rotation);
    fg::Pose {
        position: Some(fg::Vector3 {
            x: p.x,
            y: p.y,
            z: p.z,
        }),
        orientation: Some(fg::Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        }),
    }
}

/// Frame ids: poses live in `world` (the first camera); images in `camera`.
pub const WORLD_FRAME: &str = "world";
pub const CAMERA_FRAME: &str = "camera";

impl Recorder {
    /// Creates `path` and writes the schemas, channels and the session record.
    pub fn create(path: &Path, session_json: &serde_json::Value) -> Result<Self, RecorderError> {
        let p = path.display().to_string();
        let file = File::create(path).map_err(|source| RecorderError::Io {
            path: p.clone(),
            source,
        })?;
        let m = |source| RecorderError::Mcap {
            path: p.clone(),
            source,
        };
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(concat!("geogs ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(m)?;
        let fds = proto::FILE_DESCRIPTOR_SET;
        let none = BTreeMap::new();
        let channel = |w: &mut mcap::Writer<_>, schema: &str, topic: &str| {
            let id = w.add_schema(schema, "protobuf", fds)?;
            w.add_channel(id, topic, "protobuf", &none)
        };
        let ch = (|| -> Result<Channels, mcap::McapError> {
            let session_schema = w.add_schema(
                "geogs.Session",
                "jsonschema",
                SESSION_JSON_SCHEMA.as_bytes(),
            )?;
            let loops_schema =
                w.add_schema("geogs.Loops", "jsonschema", LOOPS_JSON_SCHEMA.as_bytes())?;
            Ok(Channels {
                session: w.add_channel(session_schema, "/geogs/session", "json", &none)?,
                loops: w.add_channel(loops_schema, "/loops", "json", &none)?,
                frames: channel(&mut w, "geogs.v1.Frame", "/geogs/frames")?,
                image: channel(&mut w, "foxglove.CompressedImage", "/camera/image")?,
                image_raw: channel(&mut w, "foxglove.RawImage", "/camera/image_raw")?,
                depth: channel(&mut w, "foxglove.RawImage", "/camera/depth")?,
                calibration: channel(&mut w, "foxglove.CameraCalibration", "/camera/calibration")?,
                tf: channel(&mut w, "foxglove.FrameTransform", "/tf")?,
                pose: channel(&mut w, "foxglove.PoseInFrame", "/camera/pose")?,
                keyframes: channel(&mut w, "foxglove.PosesInFrame", "/keyframes")?,
                points: channel(&mut w, "foxglove.PointCloud", "/map/points")?,
                log: channel(&mut w, "foxglove.Log", "/log")?,
                prior_depth: channel(&mut w, "foxglove.RawImage", "/prior/depth")?,
                prior_calibration: channel(
                    &mut w,
                    "foxglove.CameraCalibration",
                    "/prior/calibration",
                )?,
            })
        })()
        .map_err(m)?;
        let mut r = Self {
            path: p,
            w,
            ch,
            seq: 0,
            calibrated: false,
        };
        let t = now_ns();
        r.put(
            r.ch.session,
            t,
            &serde_json::to_vec(session_json).unwrap_or_default(),
        )?;
        r.flush()?;
        Ok(r)
    }

    fn err(&self, source: mcap::McapError) -> RecorderError {
        RecorderError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn put(&mut self, channel_id: u16, log_time: u64, data: &[u8]) -> Result<(), RecorderError> {
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time,
            publish_time: log_time,
        };
        self.w
            .write_to_known_channel(&header, data)
            .map_err(|e| self.err(e))
    }

    /// Ends the current chunk and flushes it to the file.
    pub fn flush(&mut self) -> Result<(), RecorderError> {
        self.w.flush().map_err(|e| self.err(e))
    }

    /// Records a received frame: the message as received, its image (original bytes), depth
    /// and, the first time, the camera calibration; then flushes.
    pub fn frame_received(
        &mut self,
        raw: &[u8],
        frame: &proto::Frame,
        depth: Option<&crate::image::DepthImage>,
        k: Option<&PinholeIntrinsics>,
    ) -> Result<(), RecorderError> {
        let t = now_ns();
        self.put(self.ch.frames, t, raw)?;
        let ts = stamp(frame.timestamp);
        match frame.image.as_ref().and_then(|i| i.data.as_ref()) {
            Some(proto::image::Data::Encoded(bytes)) => {
                let format = match ::image::guess_format(bytes) {
                    Ok(::image::ImageFormat::Jpeg) => "jpeg",
                    Ok(::image::ImageFormat::Png) => "png",
                    _ => "",
                };
                let msg = fg::CompressedImage {
                    timestamp: ts,
                    frame_id: CAMERA_FRAME.into(),
                    data: bytes.clone(),
                    format: format.into(),
                };
                self.put(self.ch.image, t, &msg.encode_to_vec())?;
            }
            Some(proto::image::Data::RawRgb8(raw)) => {
                let msg = fg::RawImage {
                    timestamp: ts,
                    frame_id: CAMERA_FRAME.into(),
                    width: raw.width,
                    height: raw.height,
                    encoding: "rgb8".into(),
                    step: raw.width * 3,
                    data: raw.data.clone(),
                };
                self.put(self.ch.image_raw, t, &msg.encode_to_vec())?;
            }
            None => {}
        }
        if let Some(d) = depth {
            self.put(self.ch.depth, t, &depth_message(ts, d).encode_to_vec())?;
        }
        if let (false, Some(k)) = (self.calibrated, k) {
            let msg = calibration_message(ts, k);
            self.put(self.ch.calibration, t, &msg.encode_to_vec())?;
            self.calibrated = true;
        }
        self.flush()
    }

    /// Records what a monocular session's prior predicted for one keyframe: its depth (in the
    /// map's scale, confident pixels only) and the camera the pipeline uses.
    pub fn prior(
        &mut self,
        timestamp: f64,
        depth: &crate::image::DepthImage,
        k: &PinholeIntrinsics,
    ) -> Result<(), RecorderError> {
        let t = now_ns();
        let ts = stamp(timestamp);
        self.put(
            self.ch.prior_depth,
            t,
            &depth_message(ts, depth).encode_to_vec(),
        )?;
        self.put(
            self.ch.prior_calibration,
            t,
            &calibration_message(ts, k).encode_to_vec(),
        )
    }

    /// Records a processed frame's pose (world-from-camera) as a transform and a pose.
    pub fn frame_pose(&mut self, timestamp: f64, t_cw: &Se3) -> Result<(), RecorderError> {
        let t = now_ns();
        let t_wc = t_cw.inverse();
        let pose = fg_pose(&t_wc);
        let tf = fg::FrameTransform {
            timestamp: stamp(timestamp),
            parent_frame_id: WORLD_FRAME.into(),
            child_frame_id: CAMERA_FRAME.into(),
            translation: pose.position,
            rotation: pose.orientation,
        };
        self.put(self.ch.tf, t, &tf.encode_to_vec())?;
        let p = fg::PoseInFrame {
            timestamp: stamp(timestamp),
            frame_id: WORLD_FRAME.into(),
            pose: Some(pose),
        };
        self.put(self.ch.pose, t, &p.encode_to_vec())
    }

    /// After a loop correction: the pose graph's loop edges and the session's loop counts
    /// (JSON, [`LOOPS_JSON_SCHEMA`]). The keyframe record that follows holds the corrected
    /// keyframe poses and map.
    pub fn loops(&mut self, record: &serde_json::Value) -> Result<(), RecorderError> {
        let data = serde_json::to_vec(record).unwrap_or_default();
        self.put(self.ch.loops, now_ns(), &data)
    }

    /// After a keyframe: all keyframe poses and the map's centres and colours (every k-th
    /// Gaussian so that at most [`MAX_CLOUD_POINTS`] are written).
    pub fn keyframe(
        &mut self,
        timestamp: f64,
        keyframes_cw: &[Se3],
        map: &[Gaussian],
    ) -> Result<(), RecorderError> {
        let t = now_ns();
        let poses = fg::PosesInFrame {
            timestamp: stamp(timestamp),
            frame_id: WORLD_FRAME.into(),
            poses: keyframes_cw.iter().map(|p| fg_pose(&p.inverse())).collect(),
        };
        self.put(self.ch.keyframes, t, &poses.encode_to_vec())?;
        let step = map.len().div_ceil(MAX_CLOUD_POINTS).max(1);
        let mut data = Vec::with_capacity(16 * map.len() / step + 16);
        for g in map.iter().step_by(step) {
            for v in g.mean {
                data.extend_from_slice(&v.to_le_bytes());
            }
            let alpha = 1.0 / (1.0 + (-g.opacity_logit).exp());
            for v in [g.color[0], g.color[1], g.color[2], alpha] {
                data.push((v.clamp(0.0, 1.0) * 255.0).round() as u8);
            }
        }
        use fg::packed_element_field::NumericType;
        let field = |name: &str, offset: u32, ty: NumericType| fg::PackedElementField {
            name: name.into(),
            offset,
            r#type: ty as i32,
        };
        let cloud = fg::PointCloud {
            timestamp: stamp(timestamp),
            frame_id: WORLD_FRAME.into(),
            pose: Some(fg_pose(&Se3::IDENTITY)),
            point_stride: 16,
            fields: vec![
                field("x", 0, NumericType::Float32),
                field("y", 4, NumericType::Float32),
                field("z", 8, NumericType::Float32),
                field("red", 12, NumericType::Uint8),
                field("green", 13, NumericType::Uint8),
                field("blue", 14, NumericType::Uint8),
                field("alpha", 15, NumericType::Uint8),
            ],
            data,
        };
        self.put(self.ch.points, t, &cloud.encode_to_vec())
    }

    /// A pipeline event on `/log`.
    pub fn log(&mut self, level: fg::log::Level, message: &str) -> Result<(), RecorderError> {
        let t = now_ns();
        let msg = fg::Log {
            timestamp: stamp(t as f64 * 1e-9),
            level: level as i32,
            message: message.into(),
            name: "geogs".into(),
            file: String::new(),
            line: 0,
        };
        self.put(self.ch.log, t, &msg.encode_to_vec())
    }

    /// Writes the summary (indexes, statistics) and closes the file.
    pub fn finish(mut self) -> Result<(), RecorderError> {
        self.w.finish().map_err(|e| self.err(e))?;
        Ok(())
    }
}

fn depth_message(ts: Option<prost_types::Timestamp>, d: &crate::image::DepthImage) -> fg::RawImage {
    fg::RawImage {
        timestamp: ts,
        frame_id: CAMERA_FRAME.into(),
        width: d.width,
        height: d.height,
        encoding: "32FC1".into(),
        step: d.width * 4,
        data: d.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn calibration_message(
    ts: Option<prost_types::Timestamp>,
    k: &PinholeIntrinsics,
) -> fg::CameraCalibration {
    // ROS/Foxglove put pixel centres at integers: cx − 0.5.
    let (cx, cy) = k.opencv_principal_point();
    fg::CameraCalibration {
        timestamp: ts,
        frame_id: CAMERA_FRAME.into(),
        width: k.width,
        height: k.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![k.fx, 0.0, cx, 0.0, k.fy, cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![k.fx, 0.0, cx, 0.0, 0.0, k.fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// What a session log holds for replay.
pub struct SessionLog {
    /// The `/geogs/session` record.
    pub session: serde_json::Value,
    /// Every `/geogs/frames` message, in order.
    pub frames: Vec<proto::Frame>,
    /// False if the file ended early (no summary: a crash); the frames are those of its
    /// complete chunks.
    pub complete: bool,
}

/// Longest record the log readers accept, bytes. Our records hold at most one frame message
/// (32 MiB by default) or a map snapshot; a damaged length field beyond this is a damaged log,
/// not a reason to allocate it (the `mcap` crate's message stream sets no limit, and a flipped
/// byte in a chunk made it try 7 EB: found by `tests/fuzz.rs`).
pub const MAX_RECORD_BYTES: usize = 256 << 20;

/// Calls `f(topic, data)` for every message of the MCAP bytes `bytes` in file order until it
/// returns `Break`, the data ends, or a record is damaged (a torn end after a crash, or
/// corruption). Returns `Err` with the reason in the last case.
fn for_each_message(
    bytes: &[u8],
    mut f: impl FnMut(&str, &[u8]) -> std::ops::ControlFlow<()>,
) -> Result<(), String> {
    use mcap::records::Record;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_end_magic(true)
            .with_record_length_limit(MAX_RECORD_BYTES),
    );
    let mut topics: std::collections::HashMap<u16, String> = Default::default();
    let mut at = 0usize;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(n) => {
                let n = n.min(bytes.len() - at);
                reader.insert(n).copy_from_slice(&bytes[at..at + n]);
                reader.notify_read(n);
                at += n;
            }
            LinearReadEvent::Record { data, opcode } => {
                match mcap::parse_record(opcode, data).map_err(|e| e.to_string())? {
                    Record::Channel(c) => {
                        topics.insert(c.id, c.topic);
                    }
                    Record::Message { header, data } => {
                        let topic = topics.get(&header.channel_id).ok_or_else(|| {
                            format!("message on unknown channel {}", header.channel_id)
                        })?;
                        if f(topic, &data).is_break() {
                            return Ok(());
                        }
                    }
                    _ => {}
                }
            }
        }
    }
    Ok(())
}

/// Reads a session log linearly, tolerating a missing end (a killed server).
pub fn read_frames(path: &Path) -> Result<SessionLog, RecorderError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| RecorderError::Io {
        path: p.clone(),
        source,
    })?;
    let read_err = |msg: String| RecorderError::Read {
        path: p.clone(),
        msg,
    };
    let mut session = None;
    let mut frames = Vec::new();
    let mut bad = None;
    let torn = for_each_message(&bytes, |topic, data| {
        let r = match topic {
            "/geogs/session" => serde_json::from_slice(data)
                .map(|v| session = Some(v))
                .map_err(|e| format!("/geogs/session: {e}")),
            "/geogs/frames" => proto::Frame::decode(data)
                .map(|f| frames.push(f))
                .map_err(|e| format!("/geogs/frames: {e}")),
            _ => Ok(()),
        };
        match r {
            Ok(()) => std::ops::ControlFlow::Continue(()),
            Err(e) => {
                bad = Some(e);
                std::ops::ControlFlow::Break(())
            }
        }
    })
    .is_err();
    if let Some(e) = bad {
        return Err(read_err(e));
    }
    // A torn last record: everything before it is kept.
    let complete = !torn && mcap::read::footer(&bytes).is_ok();
    Ok(SessionLog {
        session: session.ok_or_else(|| read_err("no /geogs/session record".into()))?,
        frames,
        complete,
    })
}

/// Messages per topic in a session log, tolerating a missing end: what a log cut short holds
/// (a restarted server lists an interrupted session with these counts).
pub fn count_messages(
    path: &Path,
) -> Result<std::collections::HashMap<String, u64>, RecorderError> {
    let bytes = std::fs::read(path).map_err(|source| RecorderError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut counts = std::collections::HashMap::new();
    // A torn last record: the counts up to it stand.
    let _ = for_each_message(&bytes, |topic, _| {
        *counts.entry(topic.to_string()).or_insert(0) += 1;
        std::ops::ControlFlow::Continue(())
    });
    Ok(counts)
}

/// A session log's header as a restarted server needs it: the `/geogs/session` record and
/// whether the log was finished (its end magic written), read without decoding the frames.
pub struct LogHeader {
    pub session: serde_json::Value,
    pub complete: bool,
}

/// Reads the `/geogs/session` record from the first chunks of `path` (at most `head` bytes;
/// the recorder writes it first) and checks the file's end for the MCAP magic.
pub fn read_header(path: &Path, head: u64) -> Result<LogHeader, RecorderError> {
    use std::io::{Read, Seek, SeekFrom};
    let p = path.display().to_string();
    let io = |source| RecorderError::Io {
        path: p.clone(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let len = f.metadata().map_err(io)?.len();
    let mut bytes = Vec::new();
    (&mut f).take(head).read_to_end(&mut bytes).map_err(io)?;
    let mut tail = [0u8; 8];
    let complete = len >= 16
        && f.seek(SeekFrom::End(-8)).is_ok()
        && f.read_exact(&mut tail).is_ok()
        && tail[..] == *mcap::MAGIC;
    let read_err = |msg: String| RecorderError::Read {
        path: p.clone(),
        msg,
    };
    let mut session = None;
    let _ = for_each_message(&bytes, |topic, data| {
        if topic == "/geogs/session" {
            session = Some(serde_json::from_slice(data));
            return std::ops::ControlFlow::Break(());
        }
        std::ops::ControlFlow::Continue(())
    });
    match session {
        Some(Ok(session)) => Ok(LogHeader { session, complete }),
        Some(Err(e)) => Err(read_err(format!("/geogs/session: {e}"))),
        None => Err(read_err(format!(
            "no /geogs/session record in the first {head} bytes"
        ))),
    }
}
