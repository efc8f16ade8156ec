//! Checks of what clients choose: request ids and names, repeated create requests, cameras.

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::run::Preset;

use super::{SessionError, SessionOptions, MAX_NAME_LEN, MAX_REQUEST_ID_LEN, MIN_REQUEST_ID_LEN};

/// Shortest image side a session accepts.
pub const MIN_SIDE: u32 = 16;

/// Checks the client-chosen strings of a create request: a request id long enough to be a
/// secret and short enough to store, a bounded name.
pub(super) fn validate_labels(opts: &SessionOptions) -> Result<(), SessionError> {
    let n = opts.request_id.len();
    if n == 0 {
        return Err(SessionError::InvalidArgument(
            "request_id is required (it makes CreateSession idempotent)".into(),
        ));
    }
    if !(MIN_REQUEST_ID_LEN..=MAX_REQUEST_ID_LEN).contains(&n) {
        return Err(SessionError::InvalidArgument(format!(
            "request_id has {n} bytes; it must have {MIN_REQUEST_ID_LEN} to {MAX_REQUEST_ID_LEN} \
             (it returns the session's token, so use a random UUID)"
        )));
    }
    if opts.name.len() > MAX_NAME_LEN {
        return Err(SessionError::InvalidArgument(format!(
            "name has {} bytes, at most {MAX_NAME_LEN} are allowed",
            opts.name.len()
        )));
    }
    Ok(())
}

/// The first parameter in which a repeated create request differs from the original, if any.
pub(super) fn options_difference(
    first: &SessionOptions,
    again: &SessionOptions,
) -> Option<&'static str> {
    if first.name != again.name {
        return Some("name");
    }
    if first.prior != again.prior {
        return Some("prior");
    }
    if first.preset.unwrap_or(Preset::Fast) != again.preset.unwrap_or(Preset::Fast) {
        return Some("preset");
    }
    let same_k = match (&first.intrinsics, &again.intrinsics) {
        (None, None) => true,
        (Some(a), Some(b)) => a == b,
        _ => false,
    };
    if !same_k {
        return Some("camera (intrinsics)");
    }
    if first.max_gaussians != again.max_gaussians
        || first.max_frame_bytes != again.max_frame_bytes
        || first.idle_timeout != again.idle_timeout
    {
        return Some("set of limits");
    }
    None
}

/// Intrinsics a session can run on.
pub fn validate_intrinsics(k: &PinholeIntrinsics, max_pixels: u64) -> Result<(), SessionError> {
    let finite = [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite());
    if !finite || k.fx <= 0.0 || k.fy <= 0.0 || k.width < MIN_SIDE || k.height < MIN_SIDE {
        return Err(SessionError::InvalidArgument(format!(
            "invalid intrinsics {k:?}: focal lengths must be positive and both sides at least \
             {MIN_SIDE} px"
        )));
    }
    // Finite but absurd values (fx = 5e-324, cx = -1e300) used to give an empty map: a real
    // camera's field of view lies between 1° and 170° on each axis, its pixels are not more
    // than 2:1 from square, and its principal point is inside the image.
    let fov = |f: f64, side: u32| 2.0 * (side as f64 / (2.0 * f)).atan().to_degrees();
    let (fov_x, fov_y) = (fov(k.fx, k.width), fov(k.fy, k.height));
    if !(1.0..=170.0).contains(&fov_x) || !(1.0..=170.0).contains(&fov_y) {
        return Err(SessionError::InvalidArgument(format!(
            "intrinsics fx {} fy {} give a {fov_x:.3}° x {fov_y:.3}° field of view for {}x{}; a \
             camera's lies between 1° and 170° (are the focal lengths in pixels, at this \
             resolution?)",
            k.fx, k.fy, k.width, k.height
        )));
    }
    if !(0.5..=2.0).contains(&(k.fx / k.fy)) {
        return Err(SessionError::InvalidArgument(format!(
            "intrinsics fx {} and fy {} differ by more than 2:1",
            k.fx, k.fy
        )));
    }
    if !(0.0..=k.width as f64).contains(&k.cx) || !(0.0..=k.height as f64).contains(&k.cy) {
        return Err(SessionError::InvalidArgument(format!(
            "principal point ({}, {}) lies outside the {}x{} image",
            k.cx, k.cy, k.width, k.height
        )));
    }
    // The fast preset works at most 160 px wide; the other side must stay usable there.
    let aspect = k.width.max(k.height) as f64 / k.width.min(k.height) as f64;
    if aspect > 8.0 {
        return Err(SessionError::InvalidArgument(format!(
            "{}x{} is too elongated (aspect ratio above 8)",
            k.width, k.height
        )));
    }
    if k.width as u64 * k.height as u64 > max_pixels {
        return Err(SessionError::ResourceExhausted(format!(
            "{}x{} exceeds the server's {max_pixels} pixels per frame",
            k.width, k.height
        )));
    }
    Ok(())
}

/// World-from-camera of a world→camera pose (the wire and TUM convention).
pub fn world_from_camera(t_cw: &Se3) -> Se3 {
    t_cw.inverse()
}
