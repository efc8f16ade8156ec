use super::*;
use crate::geometry::PinholeIntrinsics;

fn png<P: ::image::PixelWithColorType>(img: &::image::ImageBuffer<P, Vec<P::Subpixel>>) -> Vec<u8>
where
    [P::Subpixel]: ::image::EncodableLayout,
{
    let mut out = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut out),
        ::image::ImageFormat::Png,
    )
    .unwrap();
    out
}

fn frame(depth: proto::depth::Data) -> proto::Frame {
    proto::Frame {
        image: Some(proto::Image {
            data: Some(proto::image::Data::RawRgb8(proto::RawRgb8 {
                width: 4,
                height: 2,
                data: vec![7; 24],
            })),
        }),
        depth: Some(proto::Depth { data: Some(depth) }),
        ..Default::default()
    }
}

#[test]
fn png16_depth_is_scaled_and_other_pngs_are_refused() {
    let d16 =
        ::image::ImageBuffer::<::image::Luma<u16>, _>::from_raw(4, 2, vec![1000u16; 8]).unwrap();
    let ok = decode_frame(
        frame(proto::depth::Data::Png16(proto::Png16Depth {
            png: png(&d16),
            scale: 500.0,
        })),
        1 << 20,
        None,
    )
    .unwrap();
    assert_eq!(ok.input.depth.unwrap().data, vec![2.0; 8]);
    // An 8-bit PNG would silently be widened ×257 by a generic conversion: refused.
    let d8 = ::image::GrayImage::from_raw(4, 2, vec![10u8; 8]).unwrap();
    let err = decode_frame(
        frame(proto::depth::Data::Png16(proto::Png16Depth {
            png: png(&d8),
            scale: 1000.0,
        })),
        1 << 20,
        None,
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("16-bit"), "{err}");
    // Oversize depth is refused from its header.
    let big = ::image::ImageBuffer::<::image::Luma<u16>, _>::new(64, 64);
    let err = decode_frame(
        frame(proto::depth::Data::Png16(proto::Png16Depth {
            png: png(&big),
            scale: 1000.0,
        })),
        1000,
        None,
    )
    .err()
    .unwrap();
    assert!(matches!(err, SessionError::ResourceExhausted(_)), "{err}");
}

/// A PNG header declaring 4096×4096 with no pixel data behind it: refused from the
/// header against the session's size (issue 9: such frames were decoded first, +1.45 GB
/// for 1.3 MB in flight); decoding it would fail differently.
#[test]
fn oversize_images_are_refused_from_their_header() {
    let mut bomb = png(&::image::RgbImage::new(1, 1));
    // IHDR follows the 8-byte signature and the chunk's length and type: width, height
    // big-endian at bytes 16..24, its CRC (over type and data) at 29..33.
    bomb[16..20].copy_from_slice(&4096u32.to_be_bytes());
    bomb[20..24].copy_from_slice(&4096u32.to_be_bytes());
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
    let f = |data| proto::Frame {
        image: Some(proto::Image {
            data: Some(proto::image::Data::Encoded(data)),
        }),
        ..Default::default()
    };
    let err = decode_frame(f(bomb.clone()), 1 << 30, Some((320, 240)))
        .err()
        .unwrap();
    assert!(
        err.to_string().contains("4096x4096") && err.to_string().contains("320x240"),
        "{err}"
    );
    // The API takes JPEG or PNG: another format is refused by name.
    let mut ppm = Vec::new();
    ::image::RgbImage::new(4, 2)
        .write_to(
            &mut std::io::Cursor::new(&mut ppm),
            ::image::ImageFormat::Pnm,
        )
        .unwrap();
    let err = decode_frame(f(ppm), 1 << 30, None).err().unwrap();
    assert!(err.to_string().contains("JPEG or PNG"), "{err}");
    // A raw frame of the wrong size, too.
    let raw = proto::Frame {
        image: Some(proto::Image {
            data: Some(proto::image::Data::RawRgb8(proto::RawRgb8 {
                width: 4,
                height: 2,
                data: vec![0; 24],
            })),
        }),
        ..Default::default()
    };
    assert!(decode_frame(raw, 1 << 30, Some((8, 8))).is_err());
}

#[test]
fn degenerate_cameras_are_refused() {
    let k = |w, h| PinholeIntrinsics::new(100.0, 100.0, w as f64 / 2.0, h as f64 / 2.0, w, h);
    assert!(validate_intrinsics(&k(640, 480), 1 << 30).is_ok());
    for (w, h) in [(4096, 12), (8, 8), (0, 10)] {
        assert!(
            matches!(
                validate_intrinsics(&k(w, h), 1 << 30),
                Err(SessionError::InvalidArgument(_))
            ),
            "{w}x{h}"
        );
    }
    assert!(matches!(
        validate_intrinsics(&k(640, 480), 1000),
        Err(SessionError::ResourceExhausted(_))
    ));
    // Finite but absurd cameras (issue 9's probes) are refused with the reason.
    let base = k(640, 480);
    for (fx, fy, cx, cy, why) in [
        (5e-324, 5e-324, 320.0, 240.0, "field of view"),
        (1e308, 1e308, 320.0, 240.0, "field of view"),
        (500.0, 500.0, -1e300, 240.0, "principal point"),
        (500.0, 500.0, 320.0, 481.0, "principal point"),
        (500.0, 1500.0, 320.0, 240.0, "2:1"),
    ] {
        let bad = PinholeIntrinsics::new(fx, fy, cx, cy, base.width, base.height);
        let err = validate_intrinsics(&bad, 1 << 30).unwrap_err();
        assert!(
            matches!(&err, SessionError::InvalidArgument(m) if m.contains(why)),
            "{fx} {fy} {cx} {cy}: {err}"
        );
    }
    // Real cameras pass: ICL/TUM at 640×480, a 170° fisheye-ish, a long lens.
    for (fx, cx) in [(525.0, 319.5), (30.0, 320.0), (18_000.0, 320.0)] {
        let ok = PinholeIntrinsics::new(fx, fx, cx, 240.0, 640, 480);
        assert!(validate_intrinsics(&ok, 1 << 30).is_ok(), "fx {fx}");
    }
}

fn encoded(bytes: Vec<u8>) -> proto::Frame {
    proto::Frame {
        image: Some(proto::Image {
            data: Some(proto::image::Data::Encoded(bytes)),
        }),
        ..Default::default()
    }
}

/// A JPEG cut short decodes "fine" (grey rows) with the `image` crate, so it is refused
/// by its missing end-of-image marker; a cut PNG fails in the decoder. Whole ones pass.
#[test]
fn truncated_images_are_refused() {
    let img = ::image::RgbImage::from_fn(64, 48, |x, y| {
        ::image::Rgb([(x * 4) as u8, (y * 5) as u8, ((x ^ y) * 3) as u8])
    });
    let mut jpeg = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut jpeg),
        ::image::ImageFormat::Jpeg,
    )
    .unwrap();
    let whole = png(&img);
    assert!(decode_frame(encoded(jpeg.clone()), 1 << 20, Some((64, 48))).is_ok());
    assert!(decode_frame(encoded(whole.clone()), 1 << 20, Some((64, 48))).is_ok());
    // Trailing zero padding after the marker is tolerated.
    let mut padded = jpeg.clone();
    padded.extend([0u8; 7]);
    assert!(decode_frame(encoded(padded), 1 << 20, None).is_ok());
    for frac in [0.5, 0.75, 0.95] {
        let cut = |b: &[u8]| b[..(b.len() as f64 * frac) as usize].to_vec();
        let err = decode_frame(encoded(cut(&jpeg)), 1 << 20, None)
            .err()
            .unwrap();
        assert!(err.to_string().contains("truncated"), "{frac}: {err}");
        let err = decode_frame(encoded(cut(&whole)), 1 << 20, None)
            .err()
            .unwrap();
        assert!(
            matches!(err, SessionError::InvalidArgument(_)),
            "{frac}: {err}"
        );
    }
}

/// Timestamps must be times in seconds and 16-bit depth scales a depth camera's.
#[test]
fn absurd_timestamps_and_depth_scales_are_refused() {
    let d16 =
        ::image::ImageBuffer::<::image::Luma<u16>, _>::from_raw(4, 2, vec![1000u16; 8]).unwrap();
    let with_scale = |scale| {
        frame(proto::depth::Data::Png16(proto::Png16Depth {
            png: png(&d16),
            scale,
        }))
    };
    for scale in [5e-324, 0.5, 1e300, f64::NAN, -1000.0] {
        let err = decode_frame(with_scale(scale), 1 << 20, None)
            .err()
            .unwrap();
        assert!(err.to_string().contains("depth scale"), "{scale}: {err}");
    }
    for scale in [1.0, 1000.0, 5000.0, 1e6] {
        assert!(
            decode_frame(with_scale(scale), 1 << 20, None).is_ok(),
            "{scale}"
        );
    }
    for t in [1e308, -1e13, f64::INFINITY, f64::NAN] {
        let mut f = with_scale(1000.0);
        f.timestamp = t;
        let err = decode_frame(f, 1 << 20, None).err().unwrap();
        assert!(err.to_string().contains("timestamp"), "{t}: {err}");
    }
    let mut f = with_scale(1000.0);
    f.timestamp = 1.7e9;
    assert!(decode_frame(f, 1 << 20, None).is_ok());
}

/// The two JPEGs of issue 36 that decoded with grey rows: cut in half with the end-of-image
/// marker appended, and a header patched to declare more rows than its scan holds. Refused;
/// a whole JPEG decodes to the pixels the `image` crate gives.
#[test]
fn jpegs_whose_rows_would_be_filled_are_refused() {
    let img = ::image::RgbImage::from_fn(160, 120, |x, y| {
        ::image::Rgb([(x * 3) as u8, (y * 2) as u8, ((x ^ y) * 5) as u8])
    });
    let mut jpeg = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut jpeg),
        ::image::ImageFormat::Jpeg,
    )
    .unwrap();
    let ok = decode_frame(encoded(jpeg.clone()), 1 << 26, Some((160, 120))).unwrap();
    let reference = ::image::load_from_memory(&jpeg).unwrap().into_rgb8();
    assert_eq!(ok.input.rgb, reference);

    let mut halved = jpeg[..jpeg.len() / 2].to_vec();
    halved.extend([0xFF, 0xD9]);
    let err = decode_frame(encoded(halved), 1 << 26, None).err().unwrap();
    assert!(err.to_string().contains("not a complete JPEG"), "{err}");

    // SOF0 (FF C0, length, precision, then height and width big-endian).
    let sof = jpeg.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    let mut tall = jpeg.clone();
    tall[sof + 5..sof + 7].copy_from_slice(&4000u16.to_be_bytes());
    tall[sof + 7..sof + 9].copy_from_slice(&4000u16.to_be_bytes());
    let err = decode_frame(encoded(tall), 1 << 26, None).err().unwrap();
    assert!(err.to_string().contains("not a complete JPEG"), "{err}");
}
