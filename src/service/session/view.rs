//! What users read from a session besides its frame results: renders of the map, the
//! trajectory, the map itself. A live session answers through its worker's control channel,
//! served between frames ahead of queued frames, so a render costs the worker about one
//! forward pass (less than one optimisation step) and waits at most for the frame being
//! processed; a finished session answers from its saved outputs.

use std::sync::Arc;

use tokio::sync::oneshot;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::GpuContext;
use crate::slam::view::{RenderedView, StoredMap, StoredMapError};
use crate::splat::Gaussian;
use crate::trajectory::{Trajectory, TrajectoryFormat};
use ::image::RgbImage;

use super::{validate_intrinsics, Session, SessionError};

/// Where a render looks from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ViewPose {
    /// World→camera.
    Pose(Se3),
    /// The pose of keyframe N (0-based, in keyframe order), as optimised so far.
    Keyframe(usize),
}

/// A render request. Without intrinsics the session's working camera is used, scaled to the
/// size; without a size, the size of the session's frames.
#[derive(Clone, Copy, Debug)]
pub struct RenderRequest {
    pub pose: ViewPose,
    /// fx, fy, cx, cy in pixels of the requested size (continuous convention).
    pub intrinsics: Option<[f64; 4]>,
    pub size: Option<(u32, u32)>,
}

/// Requests the worker serves between frames.
pub(super) enum Control {
    Render(
        RenderRequest,
        oneshot::Sender<Result<RenderedView, SessionError>>,
    ),
    Trajectory {
        keyframes: bool,
        reply: oneshot::Sender<Trajectory>,
    },
    Map(oneshot::Sender<Result<Vec<Gaussian>, SessionError>>),
    /// The far field's panorama (`None`: the session has none).
    /// The live far field, read back from the GPU (`None`: the session has none).
    FarField(oneshot::Sender<Option<Result<RgbImage, String>>>),
}

impl Control {
    /// Answers the request with `e` where it can carry an error (renders, map reads), or with
    /// nothing (the others: their senders see the request dropped).
    pub(super) fn refuse(self, e: SessionError) {
        match self {
            Control::Render(_, reply) => {
                let _ = reply.send(Err(e));
            }
            Control::Map(reply) => {
                let _ = reply.send(Err(e));
            }
            Control::Trajectory { .. } | Control::FarField(_) => {}
        }
    }
}

/// The pose and camera of a request, given the session's working camera, the size of its
/// frames (if known) and its keyframe poses.
pub(super) fn resolve(
    req: &RenderRequest,
    working: &PinholeIntrinsics,
    frame_size: Option<(u32, u32)>,
    keyframes: &[Se3],
) -> Result<(Se3, PinholeIntrinsics), SessionError> {
    let (w, h) = req
        .size
        .or(frame_size)
        .unwrap_or((working.width, working.height));
    let k = match req.intrinsics {
        Some([fx, fy, cx, cy]) => PinholeIntrinsics::new(fx, fy, cx, cy, w, h),
        None => working.scaled_to(w, h),
    };
    validate_intrinsics(&k, u64::MAX)?;
    let t_cw = match req.pose {
        ViewPose::Pose(t) => t,
        ViewPose::Keyframe(n) => *keyframes.get(n).ok_or_else(|| {
            SessionError::InvalidArgument(format!(
                "keyframe {n} does not exist: the session has {} (numbered from 0)",
                keyframes.len()
            ))
        })?,
    };
    Ok((t_cw, k))
}

impl Session {
    /// Sends `make(reply)` to the worker; `None` when the session has no worker any more
    /// (finished, or recovered after a restart): its saved outputs answer then.
    async fn ask<T>(&self, make: impl FnOnce(oneshot::Sender<T>) -> Control) -> Option<T> {
        let (tx, rx) = oneshot::channel();
        self.control.as_ref()?.send(make(tx)).ok()?;
        rx.await.ok()
    }

    /// Renders the map as `req` asks.
    pub async fn render(
        &self,
        ctx: &Arc<GpuContext>,
        req: RenderRequest,
    ) -> Result<RenderedView, SessionError> {
        if let Some(r) = self.ask(|tx| Control::Render(req, tx)).await {
            return r;
        }
        let (dir, size) = (self.dir.clone(), self.expected_size());
        let ctx = ctx.clone();
        tokio::task::spawn_blocking(move || {
            let stored = StoredMap::load(ctx, &dir).map_err(stored_error)?;
            let (t_cw, k) = resolve(&req, &stored.camera, size, &stored.keyframes)?;
            stored
                .render(t_cw, k)
                .map_err(|e| SessionError::Failed(format!("render: {e}")))
        })
        .await
        .map_err(|e| SessionError::Failed(format!("render: {e}")))?
    }

    /// Every resolved frame's pose (or only the keyframes'), world→camera with timestamps.
    pub async fn trajectory(&self, keyframes: bool) -> Result<Trajectory, SessionError> {
        if let Some(t) = self
            .ask(|reply| Control::Trajectory { keyframes, reply })
            .await
        {
            return Ok(t);
        }
        let path = match keyframes {
            true => self.files().keyframes(),
            false => self.files().trajectory(),
        };
        tokio::task::spawn_blocking(move || {
            Trajectory::read(&path, TrajectoryFormat::Tum).map_err(|e| {
                SessionError::FailedPrecondition(format!(
                    "the session has no saved trajectory ({e})"
                ))
            })
        })
        .await
        .map_err(|e| SessionError::Failed(e.to_string()))?
    }

    /// The live map's Gaussians; `None` when the session is finished (`map.ply` in its folder
    /// is the map then).
    pub async fn live_map(&self) -> Option<Result<Vec<Gaussian>, SessionError>> {
        self.ask(Control::Map).await
    }

    /// The live far field's equirectangular panorama (`Some(None)`: the session has no far
    /// field: monocular, or turned off); `None` when the session is finished
    /// (`far_field.png` in its folder is the far field then).
    pub async fn live_far_field(&self) -> Option<Option<Result<RgbImage, String>>> {
        self.ask(Control::FarField).await
    }
}

fn stored_error(e: StoredMapError) -> SessionError {
    match e {
        StoredMapError::Missing(_) => SessionError::FailedPrecondition(format!(
            "the session has no saved map to render: {e} (it failed or was cut short before \
             it finished)"
        )),
        e => SessionError::Failed(e.to_string()),
    }
}
