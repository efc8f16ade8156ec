use super::*;

/// Deterministic xorshift noise in [0, 1).
fn noise(width: usize, height: usize, channels: usize, seed: u64) -> ImageF64 {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let data = (0..width * height * channels)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect();
    ImageF64::new(width, height, channels, data).unwrap()
}

fn constant(width: usize, height: usize, v: f64) -> ImageF64 {
    ImageF64::new(width, height, 3, vec![v; width * height * 3]).unwrap()
}

fn rgb8(width: u32, height: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| ::image::Rgb(f(x, y)))
}

#[test]
fn window_constants_match_scipy() {
    assert_eq!((SSIM_TRUNCATE * SSIM_SIGMA + 0.5) as usize, SSIM_RADIUS);
    assert_eq!(SSIM_WIN_SIZE, 11);
    let w = gaussian_weights();
    let total = w[0] + 2.0 * w[1..].iter().sum::<f64>();
    assert!((total - 1.0).abs() < 1e-15, "{total}");
    assert!(w.windows(2).all(|p| p[0] > p[1]));
}

#[test]
fn reflect_is_half_sample_symmetric() {
    let idx: Vec<usize> = (-5..9).map(|i| reflect(i, 4)).collect();
    assert_eq!(idx, vec![3, 3, 2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0, 0]);
    assert_eq!(reflect(-3, 1), 0);
}

#[test]
fn gaussian_filter_preserves_constants_and_mass() {
    let (w, h) = (13, 17);
    let ones = vec![0.25; w * h];
    let f = gaussian_filter(&ones, w, h, &gaussian_weights());
    assert!(f.iter().all(|v| (v - 0.25).abs() < 1e-15));
    // An impulse far from the borders spreads into the separable 2-D kernel.
    let mut imp = vec![0.0; w * h];
    imp[8 * w + 6] = 1.0;
    let f = gaussian_filter(&imp, w, h, &gaussian_weights());
    let g = gaussian_weights();
    assert!((f.iter().sum::<f64>() - 1.0).abs() < 1e-14);
    assert!((f[8 * w + 6] - g[0] * g[0]).abs() < 1e-17);
    assert!((f[(8 + 2) * w + 6 - 3] - g[2] * g[3]).abs() < 1e-17);
}

#[test]
fn pairwise_sum_matches_plain_sum_closely() {
    for n in [0, 1, 7, 8, 9, 16, 127, 128, 129, 1000, 10_007] {
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let plain: f64 = v.iter().sum();
        assert!((pairwise_sum(&v) - plain).abs() < 1e-10, "n={n}");
    }
    let data: Vec<f64> = (0..40 * 30).map(|i| i as f64).collect();
    let direct: f64 = (2..28)
        .flat_map(|y| (3..37).map(move |x| (y * 40 + x) as f64))
        .sum();
    assert_eq!(strided_block_sum(&data, 40, 3, 2, 34, 26), direct);
}

#[test]
fn identical_images() {
    let a = noise(32, 24, 3, 1);
    assert_eq!(psnr(&a, &a), f64::INFINITY);
    assert_eq!(ssim(&a, &a).unwrap(), 1.0);
    let map = ssim_map(&a, &a).unwrap();
    assert!(map.data.iter().all(|v| (v - 1.0).abs() < 1e-12));
}

#[test]
fn known_mse_gives_known_psnr() {
    // Every value off by 0.1 → MSE 0.01 → 20 dB.
    let a = constant(20, 15, 0.3);
    let b = constant(20, 15, 0.4);
    assert!((mse(&a, &b).unwrap() - 0.01).abs() < 1e-15);
    assert!((psnr(&a, &b) - 20.0).abs() < 1e-12);
    // 8-bit: one pixel of 4 off by 255 in one channel → MSE 1/12 → 10·log10(12).
    let c = rgb8(2, 2, |_, _| [0, 0, 0]);
    let d = rgb8(2, 2, |x, y| {
        if (x, y) == (1, 0) {
            [0, 255, 0]
        } else {
            [0, 0, 0]
        }
    });
    let p = psnr(&ImageF64::from_rgb8(&c), &ImageF64::from_rgb8(&d));
    assert!((p - 10.0 * 12f64.log10()).abs() < 1e-12, "{p}");
}

#[test]
fn ssim_symmetric_and_below_one_under_noise() {
    let a = noise(40, 30, 3, 2);
    let n = noise(40, 30, 3, 3);
    let b = ImageF64::new(
        40,
        30,
        3,
        a.data
            .iter()
            .zip(&n.data)
            .map(|(x, e)| (x + 0.1 * (e - 0.5)).clamp(0.0, 1.0))
            .collect(),
    )
    .unwrap();
    let ab = ssim(&a, &b).unwrap();
    let ba = ssim(&b, &a).unwrap();
    assert!((ab - ba).abs() < 1e-15, "{ab} vs {ba}");
    assert!(ab < 0.999 && ab > 0.5, "{ab}");
    // More noise → lower SSIM and PSNR.
    let c = ImageF64::new(
        40,
        30,
        3,
        a.data
            .iter()
            .zip(&n.data)
            .map(|(x, e)| (x + 0.4 * (e - 0.5)).clamp(0.0, 1.0))
            .collect(),
    )
    .unwrap();
    assert!(ssim(&a, &c).unwrap() < ab);
    assert!(psnr(&a, &c) < psnr(&a, &b));
    // Unrelated noise is nearly uncorrelated.
    assert!(ssim(&a, &n).unwrap().abs() < 0.1);
}

#[test]
fn constant_images() {
    // Zero variance: SSIM reduces to the luminance term (2·μx·μy + C1)/(μx² + μy² + C1).
    let (x, y) = (0.2, 0.6);
    let a = constant(16, 12, x);
    let b = constant(16, 12, y);
    let c1 = SSIM_K1 * SSIM_K1;
    let expected = (2.0 * x * y + c1) / (x * x + y * y + c1);
    let s = ssim(&a, &b).unwrap();
    assert!((s - expected).abs() < 1e-12, "{s} vs {expected}");
    let black = constant(16, 12, 0.0);
    assert_eq!(ssim(&black, &black).unwrap(), 1.0);
    assert!(ssim(&black, &constant(16, 12, 1.0)).unwrap() < 1e-3);
}

#[test]
fn size_mismatch_and_tiny_images_are_errors() {
    let a = noise(20, 15, 3, 4);
    let b = noise(15, 20, 3, 5);
    let err = ssim(&a, &b).unwrap_err().to_string();
    assert!(err.contains("20x15") && err.contains("15x20"), "{err}");
    let err = try_psnr(&a, &b).unwrap_err().to_string();
    assert!(err.contains("20x15") && err.contains("15x20"), "{err}");
    let gray = noise(20, 15, 1, 6);
    let err = ssim(&a, &gray).unwrap_err().to_string();
    assert!(
        err.contains("3 channel") && err.contains("1 channel"),
        "{err}"
    );

    for (w, h) in [(10, 40), (40, 10), (3, 3)] {
        let t = noise(w, h, 3, 7);
        let err = ssim(&t, &t).unwrap_err().to_string();
        assert!(
            err.contains(&format!("{w}x{h}")) && err.contains("11"),
            "{err}"
        );
        // PSNR has no minimum size.
        assert_eq!(psnr(&t, &t), f64::INFINITY);
    }
    // Exactly the window size works (one pixel survives the crop).
    let t = noise(11, 11, 3, 8);
    assert_eq!(ssim(&t, &t).unwrap(), 1.0);

    let err = ImageF64::new(4, 4, 3, vec![0.0; 5])
        .unwrap_err()
        .to_string();
    assert!(err.contains("48"), "{err}");
    let empty = ImageF64::new(0, 0, 3, vec![]).unwrap();
    assert!(try_psnr(&empty, &empty).is_err());
}

#[test]
fn interleaved_and_rgb8_layouts_agree() {
    let img = rgb8(5, 3, |x, y| {
        [(x * 40) as u8, (y * 70) as u8, (x * y * 9) as u8]
    });
    let a = ImageF64::from_rgb8(&img);
    let inter: Vec<f64> = img.as_raw().iter().map(|v| f64::from(*v) / 255.0).collect();
    let b = ImageF64::from_interleaved(5, 3, 3, &inter).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.get(4, 2, 2), f64::from(4u8 * 2 * 9) / 255.0);
    assert_eq!(a.plane(1)[2 * 5 + 3], 140.0 / 255.0);
}

#[test]
fn report_serialises_infinity_as_null_and_displays() {
    let report = ImageReport::from_scores(vec![
        ImageScore {
            name: "a.png".into(),
            psnr: f64::INFINITY,
            ssim: 1.0,
        },
        ImageScore {
            name: "b.png".into(),
            psnr: 30.0,
            ssim: 0.9,
        },
    ]);
    assert_eq!(report.count, 2);
    assert_eq!(report.mean_psnr, f64::INFINITY);
    assert!((report.mean_ssim - 0.95).abs() < 1e-15);
    let json: serde_json::Value = serde_json::to_value(&report).unwrap();
    assert!(json["images"][0]["psnr"].is_null());
    assert_eq!(json["images"][1]["psnr"], 30.0);
    assert!(json["mean_psnr"].is_null());
    assert_eq!(json["count"], 2);
    let text = report.to_string();
    assert!(
        text.contains("PSNR [dB]") && text.contains("b.png"),
        "{text}"
    );
    assert!(
        text.contains("inf") && text.contains("mean (2 images)"),
        "{text}"
    );
    assert!(
        text.contains("30.0000") && text.contains("0.95000"),
        "{text}"
    );
}

#[test]
fn folder_pairing() {
    let dir = tempfile::tempdir().unwrap();
    let (r, e) = (dir.path().join("ref"), dir.path().join("est"));
    std::fs::create_dir_all(&r).unwrap();
    std::fs::create_dir_all(&e).unwrap();

    // Nothing to compare.
    let err = evaluate_folders(&r, &e).unwrap_err().to_string();
    assert!(err.contains("no images") && err.contains("ref"), "{err}");

    let img = |seed: u8| {
        rgb8(16, 12, move |x, y| {
            [(x * 13) as u8 ^ seed, (y * 17) as u8, seed]
        })
    };
    img(1).save(r.join("a.png")).unwrap();
    img(1).save(e.join("a.png")).unwrap();
    img(2).save(r.join("b.png")).unwrap();
    img(3).save(e.join("b.png")).unwrap();
    img(4).save(r.join("c.PPM")).unwrap();
    std::fs::write(r.join("notes.txt"), "ignored").unwrap();
    img(5).save(e.join("extra.png")).unwrap();

    let err = evaluate_folders(&r, &e).unwrap_err().to_string();
    assert!(err.contains("c.PPM") && err.contains("est"), "{err}");
    assert!(!err.contains("a.png") && !err.contains("notes"), "{err}");

    img(4).save(e.join("c.PPM")).unwrap();
    let report = evaluate_folders(&r, &e).unwrap();
    let names: Vec<&str> = report.images.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["a.png", "b.png", "c.PPM"]);
    assert_eq!(report.count, 3);
    assert_eq!(report.images[0].psnr, f64::INFINITY);
    assert_eq!(report.images[0].ssim, 1.0);
    assert!(report.images[1].psnr.is_finite() && report.images[1].ssim < 1.0);
    let single = evaluate_pair(&r.join("b.png"), &e.join("b.png")).unwrap();
    assert_eq!(single, report.images[1]);

    // Size mismatch names both files; missing est dir is reported as such.
    rgb8(20, 12, |_, _| [0, 0, 0])
        .save(e.join("b.png"))
        .unwrap();
    let err = evaluate_folders(&r, &e).unwrap_err().to_string();
    assert!(
        err.contains("b.png") && err.contains("16x12") && err.contains("20x12"),
        "{err}"
    );
    let err = evaluate_folders(&r, &dir.path().join("nope"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope"), "{err}");
}
