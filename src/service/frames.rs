//! Wire frames (`geogs.v1.Frame`) to pipeline input: sizes read from the headers and checked
//! before anything is decoded, strict JPEG, PNG and raw depth, timestamps and depth scales
//! in range. The gRPC edge calls [`decode_frame`] off the async threads.

use crate::image::DepthImage;
use crate::slam::pipeline::FrameInput;

use super::grpc::intrinsics_from_proto;
use super::proto;
use super::session::{validate_intrinsics, DecodedFrame, SessionError};

/// Decodes a wire frame (image and depth) into pipeline input at the client's resolution.
/// Sizes are read from the headers first and checked against the server's pixel limit and
/// `expected` (the session's frame size, once known), so that a small message declaring a
/// huge image is refused before anything is decoded; decoders run under [`image::Limits`]
/// sized for the declared image.
pub fn decode_frame(
    f: proto::Frame,
    max_pixels: u64,
    expected: Option<(u32, u32)>,
) -> Result<DecodedFrame, SessionError> {
    let decoded = decode_parts(&f, max_pixels, expected)?;
    Ok(DecodedFrame {
        sequence: f.sequence,
        input: FrameInput {
            timestamp: f.timestamp,
            rgb: decoded.0,
            depth: decoded.1,
            full_rgb: None,
        },
        intrinsics: f.intrinsics.as_ref().map(intrinsics_from_proto),
        wire: f,
    })
}

type Parts = (::image::RgbImage, Option<DepthImage>);

/// Largest timestamp magnitude accepted, seconds (~31 700 years: any epoch in seconds fits,
/// nanoseconds sent as seconds do not).
pub const MAX_TIMESTAMP_S: f64 = 1e12;
/// Range of 16-bit depth scales (units per metre): coarser than 1 m or finer than 1 µm units
/// cannot be a depth camera's (TUM uses 5000, millimetres 1000).
pub const MIN_DEPTH_SCALE: f64 = 1.0;
pub const MAX_DEPTH_SCALE: f64 = 1e6;

/// Whether a JPEG stream ends with its end-of-image marker (trailing zero padding allowed).
/// The decoder fills the rows of a cut-off stream with grey instead of failing, so a
/// truncated upload would enter the map as a real frame.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    end >= 4 && bytes[end - 2..end] == [0xFF, 0xD9]
}

/// A complete JPEG (see [`jpeg_is_complete`]) whose header declared `w × h`, decoded so that
/// data which does not reach the last row is an error. Decoders fill the rows their data does
/// not reach (libjpeg-turbo and zune-jpeg both read an end-of-image marker inside the scan as
/// "the rest is zero"), so a stream cut short with the marker appended, or a header patched to
/// more rows than its scan holds (issue 36), would enter the map with flat grey rows. Decoded
/// without its final marker and in strict mode, such a stream runs out of data before its last
/// row, which zune-jpeg reports as a premature end; a whole one never reads past its data.
/// (Progressive JPEGs are decoded whole in strict mode: their scans need the final marker, and
/// one cut short loses the detail of its later scans first.)
fn decode_jpeg_strict(bytes: &[u8], w: u32, h: u32) -> Result<::image::RgbImage, String> {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .set_max_width(w as usize)
        .set_max_height(h as usize)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut head = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    head.decode_headers()
        .map_err(|e| format!("image is not a decodable JPEG: {e:?}"))?;
    let progressive = head.info().is_some_and(|i| i.sof.is_progressive());
    let end = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    let body = if progressive {
        bytes
    } else {
        &bytes[..end.saturating_sub(2)]
    };
    let mut d = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(body), options);
    let pixels = d.decode().map_err(|e| {
        format!(
            "image is not a complete JPEG (refused rather than mapped with missing rows): {e:?}"
        )
    })?;
    let (dw, dh) = d.dimensions().ok_or("JPEG without dimensions")?;
    if (dw, dh) != (w as usize, h as usize) || d.output_colorspace() != Some(ColorSpace::RGB) {
        return Err(format!(
            "JPEG decoded to {dw}x{dh} {:?}, its header says {w}x{h}",
            d.output_colorspace()
        ));
    }
    ::image::RgbImage::from_raw(w, h, pixels).ok_or_else(|| "JPEG decoded short".into())
}

/// Decoder limits for a declared `w × h` image: at most 8 bytes a pixel (16-bit RGBA) plus
/// slack, so a header that lies about its size cannot make the decoder allocate more.
fn limits_for(w: u32, h: u32) -> ::image::Limits {
    let mut l = ::image::Limits::default();
    l.max_image_width = Some(w);
    l.max_image_height = Some(h);
    l.max_alloc = Some(w as u64 * h as u64 * 8 + (1 << 20));
    l
}

fn decode_parts(
    f: &proto::Frame,
    max_pixels: u64,
    expected: Option<(u32, u32)>,
) -> Result<Parts, SessionError> {
    let bad = |m: String| SessionError::InvalidArgument(m);
    let intrinsics = f.intrinsics.as_ref().map(intrinsics_from_proto);
    if let Some(k) = &intrinsics {
        validate_intrinsics(k, max_pixels)?;
    }
    if !(f.timestamp.is_finite() && f.timestamp.abs() <= MAX_TIMESTAMP_S) {
        return Err(bad(format!(
            "timestamp {} is not a time in seconds (finite, at most {MAX_TIMESTAMP_S:e} in              magnitude)",
            f.timestamp
        )));
    }
    let check_size = |w: u32, h: u32| -> Result<(), SessionError> {
        if w == 0 || h == 0 {
            return Err(bad(format!("image size {w}x{h} is empty")));
        }
        if w as u64 * h as u64 > max_pixels {
            return Err(SessionError::ResourceExhausted(format!(
                "{w}x{h} exceeds the server's {max_pixels} pixels per frame"
            )));
        }
        match expected {
            Some((ew, eh)) if (ew, eh) != (w, h) => Err(bad(format!(
                "image is {w}x{h}, the session's frames are {ew}x{eh} (refused from its header)"
            ))),
            _ => Ok(()),
        }
    };
    let rgb = match f.image.as_ref().and_then(|i| i.data.as_ref()) {
        None => return Err(bad("frame has no image".into())),
        Some(proto::image::Data::Encoded(bytes)) => {
            // Read the header first so an oversize image is refused before it is decoded.
            let reader = || {
                ::image::ImageReader::new(std::io::Cursor::new(bytes))
                    .with_guessed_format()
                    .map_err(|e| bad(format!("image: {e}")))
            };
            match reader()?.format() {
                Some(::image::ImageFormat::Jpeg) if !jpeg_is_complete(bytes) => {
                    return Err(bad(
                        "image is a truncated JPEG (no end-of-image marker): refused rather \
                         than mapped with missing rows"
                            .into(),
                    ))
                }
                Some(::image::ImageFormat::Png | ::image::ImageFormat::Jpeg) => {}
                Some(other) => {
                    return Err(bad(format!(
                        "image is {other:?}; encoded frames must be JPEG or PNG (or send raw RGB8)"
                    )))
                }
                None => return Err(bad("image is not a decodable JPEG/PNG".into())),
            }
            let (w, h) = reader()?
                .into_dimensions()
                .map_err(|e| bad(format!("image is not a decodable JPEG/PNG: {e}")))?;
            check_size(w, h)?;
            if reader()?.format() == Some(::image::ImageFormat::Jpeg) {
                decode_jpeg_strict(bytes, w, h).map_err(bad)?
            } else {
                let mut r = reader()?;
                r.limits(limits_for(w, h));
                r.decode()
                    .map_err(|e| bad(format!("image is not a decodable JPEG/PNG: {e}")))?
                    .into_rgb8()
            }
        }
        Some(proto::image::Data::RawRgb8(raw)) => {
            check_size(raw.width, raw.height)?;
            let n = raw.width as usize * raw.height as usize * 3;
            if raw.data.len() != n {
                return Err(bad(format!(
                    "raw RGB8 {}x{} needs {n} bytes, got {}",
                    raw.width,
                    raw.height,
                    raw.data.len()
                )));
            }
            ::image::RgbImage::from_raw(raw.width, raw.height, raw.data.clone())
                .expect("length checked above")
        }
    };
    let depth = match f.depth.as_ref().and_then(|d| d.data.as_ref()) {
        None => None,
        Some(proto::depth::Data::Png16(p)) => {
            if !(MIN_DEPTH_SCALE..=MAX_DEPTH_SCALE).contains(&p.scale) {
                return Err(bad(format!(
                    "depth scale {} (units per metre) must be between {MIN_DEPTH_SCALE} (1 m \
                     units) and {MAX_DEPTH_SCALE:e} (1 µm units)",
                    p.scale
                )));
            }
            let reader = ::image::ImageReader::with_format(
                std::io::Cursor::new(&p.png),
                ::image::ImageFormat::Png,
            );
            let (w, h) = reader
                .into_dimensions()
                .map_err(|e| bad(format!("depth is not a decodable 16-bit PNG: {e}")))?;
            check_size(w, h)?;
            let mut r = ::image::ImageReader::with_format(
                std::io::Cursor::new(&p.png),
                ::image::ImageFormat::Png,
            );
            r.limits(limits_for(w, h));
            let img = r
                .decode()
                .map_err(|e| bad(format!("depth is not a decodable 16-bit PNG: {e}")))?;
            let ::image::DynamicImage::ImageLuma16(img) = img else {
                return Err(bad(format!(
                    "depth PNG must be 16-bit greyscale, got {:?}",
                    img.color()
                )));
            };
            let s = 1.0 / p.scale;
            let data = img
                .into_raw()
                .iter()
                .map(|&v| (v as f64 * s) as f32)
                .collect();
            Some(DepthImage::new(w, h, data))
        }
        Some(proto::depth::Data::RawF32(raw)) => {
            check_size(raw.width, raw.height)?;
            let n = raw.width as usize * raw.height as usize;
            if raw.data.len() != 4 * n {
                return Err(bad(format!(
                    "raw depth {}x{} needs {} bytes, got {}",
                    raw.width,
                    raw.height,
                    4 * n,
                    raw.data.len()
                )));
            }
            let data = raw
                .data
                .chunks_exact(4)
                .map(|b| {
                    let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    if v.is_finite() && v > 0.0 {
                        v
                    } else {
                        0.0
                    }
                })
                .collect();
            Some(DepthImage::new(raw.width, raw.height, data))
        }
    };
    Ok((rgb, depth))
}

#[cfg(test)]
mod tests;
