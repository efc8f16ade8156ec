//! Loads every sequence of `../shared/data` that is in a supported layout.
//!
//! The data folder is `$GEOGS_SHARED_DATA` or `../shared/data` next to the crate. Without it the
//! tests print a note and pass, unless `GEOGS_REQUIRE_SHARED_DATA=1`.

use std::path::{Path, PathBuf};

use geogs::dataset::{info, open, Dataset, DatasetKind, OpenOptions};
use glam::DVec3;

fn shared_data() -> Option<PathBuf> {
    let dir = std::env::var_os("GEOGS_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("GEOGS_REQUIRE_SHARED_DATA").as_deref() == Ok("1") {
        panic!(
            "GEOGS_REQUIRE_SHARED_DATA=1 but {} does not exist",
            dir.display()
        );
    }
    geogs::skips::skipped(&format!(
        "shared data not found at {} (set GEOGS_SHARED_DATA)",
        dir.display()
    ));
    None
}

/// The sequence folder `name`, or `None` (with a note) when it or the data folder is absent.
fn sequence(name: &str) -> Option<PathBuf> {
    in_root(&shared_data()?, name)
}

fn in_root(root: &Path, name: &str) -> Option<PathBuf> {
    let dir = root.join(name);
    if dir.is_dir() {
        Some(dir)
    } else if std::env::var("GEOGS_REQUIRE_SHARED_DATA").as_deref() == Ok("1") {
        panic!("{} is missing", dir.display());
    } else {
        geogs::skips::skipped(&format!("{} not found", dir.display()));
        None
    }
}

fn open_default(dir: &Path) -> Box<dyn Dataset> {
    open(dir, &OpenOptions::default()).unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
}

fn median_valid_depth(d: &geogs::image::DepthImage) -> f32 {
    let mut v: Vec<f32> = d.data.iter().copied().filter(|x| *x > 0.0).collect();
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn tum_fr3_office_17() {
    let Some(dir) = sequence("tum_fr3_office_17") else {
        return;
    };
    let ds = open_default(&dir);
    assert_eq!(ds.kind(), DatasetKind::Tum);
    assert_eq!(ds.len(), 17);
    assert!(!ds.has_depth());
    let k = ds.intrinsics().expect("fr3 intrinsics from the headers");
    assert_camera(&k, (535.4, 539.2, 320.1, 247.6));
    assert_eq!((k.width, k.height), (640, 480));
    assert!(ds.has_poses());
    // The ground truth starts 67 ms after the first colour frame, beyond the 20 ms tolerance.
    assert!(ds.reference_pose_cw(0).is_none());
    assert!((1..17).all(|i| ds.reference_pose_cw(i).is_some()));
    // Frame 1 (t = 1341847981.726650) takes the pose at 1341847981.7300.
    let c = ds.reference_pose_cw(1).unwrap().inverse().translation;
    assert!(
        (c - DVec3::new(-0.5947, 2.7165, 1.7357)).length() < 1e-9,
        "{c}"
    );

    let f = ds.frame(16).unwrap();
    assert_eq!(f.rgb.dimensions(), (640, 480));
    assert!((f.timestamp - 1341847996.874766).abs() < 1e-6);
    assert_eq!(f.intrinsics, Some(k));

    let inf = info(ds.as_ref()).unwrap();
    assert_eq!(inf.frames_with_pose, 16);
    assert!((inf.time_span.duration - 16.151778).abs() < 1e-3);
    eprintln!("{inf}");
}

#[test]
fn tum_fr1_xyz_metadata() {
    let Some(dir) = sequence("tum_fr1_xyz_metadata") else {
        return;
    };
    let ds = open_default(&dir);
    assert_eq!(ds.kind(), DatasetKind::Tum);
    // 798 colour rows, each with a depth map within 20 ms (nearest-timestamp association).
    assert_eq!(ds.len(), 798);
    assert!(ds.has_depth());
    assert_eq!(ds.depth_scale(), Some(5000.0));
    let k = ds.intrinsics().expect("fr1 intrinsics");
    assert_camera(&k, (517.3, 516.5, 318.6, 255.3));
    assert!(ds.has_poses());
    // The text files ship without images: decoding fails and names the image.
    let err = ds.frame(0).unwrap_err().to_string();
    assert!(err.contains("rgb/1305031102.175304.png"), "{err}");
    // Info still works: the resolution comes from the intrinsics.
    let inf = info(ds.as_ref()).unwrap();
    assert_eq!(inf.frames, 798);
    assert_eq!(inf.frames_with_pose, 796);

    let opts = OpenOptions {
        stride: 10,
        limit: Some(7),
        ..Default::default()
    };
    let sub = open(&dir, &opts).unwrap();
    assert_eq!(sub.len(), 7);
    assert_eq!(sub.timestamp(1), ds.timestamp(10));
}

#[test]
fn icl_livingroom1() {
    let Some(dir) = sequence("icl_livingroom1") else {
        return;
    };
    let ds = open_default(&dir);
    assert_eq!(ds.kind(), DatasetKind::Icl);
    assert_eq!(ds.len(), 211);
    assert!(ds.has_depth());
    assert_eq!(ds.depth_scale(), Some(1000.0));
    let k = ds.intrinsics().expect("camera_primesense.json");
    assert_camera(&k, (525.0, 525.0, 319.5, 239.5));
    assert_eq!((k.width, k.height), (640, 480));
    // open3d_estimated_trajectory_211.log is the only log with one pose per frame.
    assert!((0..211).all(|i| ds.reference_pose_cw(i).is_some()));
    let p0 = ds.reference_pose_cw(0).unwrap();
    assert!(
        p0.translation.length() < 1e-9 && p0.angle() < 1e-9,
        "{p0:?}"
    );
    assert!(ds.reference_pose_cw(210).unwrap().translation.length() > 0.1);

    for i in [0, 105, 210] {
        let f = ds.frame(i).unwrap();
        assert_eq!(f.rgb.dimensions(), (640, 480));
        let d = f.depth.unwrap();
        assert_eq!((d.width, d.height), (640, 480));
        assert!(
            d.valid_fraction() > 0.9,
            "frame {i}: {}",
            d.valid_fraction()
        );
        assert!(d.data.iter().all(|&z| z == 0.0 || (0.3..10.0).contains(&z)));
        let m = median_valid_depth(&d);
        assert!((0.5..5.0).contains(&m), "frame {i}: median depth {m} m");
    }
    let inf = info(ds.as_ref()).unwrap();
    assert_eq!(inf.frames_with_pose, 211);
    eprintln!("{inf}");
}

#[test]
fn icl_5frames() {
    let Some(dir) = sequence("icl_5frames") else {
        return;
    };
    let ds = open_default(&dir);
    assert_eq!(ds.kind(), DatasetKind::Icl);
    assert_eq!(ds.len(), 5);
    assert!(ds.has_depth() && ds.has_poses());
    assert!(ds.intrinsics().is_none());
    // ICL-NUIM's TUM-compatible depth (5000 per metre), as slambook reads it.
    assert_eq!(ds.depth_scale(), Some(5000.0));
    // First pose.txt row: t = (0.000466347, 0.00895357, -2.24935), camera-to-world.
    let c = ds.reference_pose_cw(0).unwrap().inverse().translation;
    assert!((c - DVec3::new(0.000466347, 0.00895357, -2.24935)).length() < 1e-9);
    for i in [0, 4] {
        let f = ds.frame(i).unwrap();
        let d = f.depth.unwrap();
        assert_eq!((d.width, d.height), f.rgb.dimensions());
        let m = median_valid_depth(&d);
        assert!((0.5..6.0).contains(&m), "frame {i}: median depth {m} m");
    }
}

#[test]
fn image_folders() {
    let Some(root) = shared_data() else {
        return;
    };
    for (name, n) in [
        ("scannet_pairs/images", 30),
        ("phototourism_unposed/images", 13),
        ("depth_gt_frames/wild_demo", 3),
        ("depth_gt_frames/kitti_demo/rgb", 3),
        ("depth_gt_frames/nyu_demo/rgb", 3),
    ] {
        let Some(dir) = in_root(&root, name) else {
            continue;
        };
        let ds = open_default(&dir);
        assert_eq!(ds.kind(), DatasetKind::ImageFolder, "{name}");
        assert_eq!(ds.len(), n, "{name}");
        assert!(!ds.has_depth() && !ds.has_poses() && ds.intrinsics().is_none());
        let f = ds.frame(0).unwrap_or_else(|e| panic!("{name}: {e}"));
        let inf = info(ds.as_ref()).unwrap();
        assert_eq!(
            (inf.resolution.width, inf.resolution.height),
            f.rgb.dimensions(),
            "{name}"
        );
        assert_eq!(ds.timestamp(n - 1), (n - 1) as f64);
    }
}

#[test]
fn layouts_are_detected() {
    let Some(root) = shared_data() else {
        return;
    };
    for (name, kind) in [
        ("tum_fr3_office_17", DatasetKind::Tum),
        ("tum_fr1_xyz_metadata", DatasetKind::Tum),
        ("icl_livingroom1", DatasetKind::Icl),
        ("icl_5frames", DatasetKind::Icl),
        ("scannet_pairs/images", DatasetKind::ImageFolder),
    ] {
        let dir = root.join(name);
        if dir.is_dir() {
            assert_eq!(geogs::dataset::detect(&dir).unwrap(), kind, "{name}");
        }
    }
    // A folder of text files is no dataset, and the error says where it looked.
    let dir = root.join("evo_reference");
    if dir.is_dir() {
        let err = open(&dir, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("evo_reference"), "{err}");
    }
}

/// `k` is the published camera `(fx, fy, cx, cy)`, given in the OpenCV convention (pixel
/// centres at integers), so its principal point sits 0.5 further here.
fn assert_camera(k: &geogs::geometry::PinholeIntrinsics, (fx, fy, cx, cy): (f64, f64, f64, f64)) {
    assert_eq!((k.fx, k.fy), (fx, fy));
    assert!(
        (k.cx - (cx + 0.5)).abs() < 1e-9 && (k.cy - (cy + 0.5)).abs() < 1e-9,
        "{k:?} vs OpenCV ({cx}, {cy})"
    );
}

/// Camera photos (the Photo Tourism images: baseline and progressive JPEGs from many cameras)
/// pass the service's strict JPEG decoding with the pixels the `image` crate decodes: the
/// check that refuses streams with missing rows (issue 36) refuses no real photo.
#[test]
fn real_jpegs_pass_the_strict_frame_decoder() {
    use geogs::service::proto;
    let Some(root) = shared_data() else {
        return;
    };
    let dir = root.join("phototourism_unposed/images");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let path = e.unwrap().path();
        if path.extension().and_then(|x| x.to_str()) != Some("jpg") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        let reference = ::image::load_from_memory(&bytes).unwrap().into_rgb8();
        let frame = proto::Frame {
            image: Some(proto::Image {
                data: Some(proto::image::Data::Encoded(bytes)),
            }),
            ..Default::default()
        };
        let decoded = geogs::service::frames::decode_frame(frame, 1 << 26, None)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(decoded.input.rgb == reference, "{}", path.display());
        n += 1;
    }
    assert!(n >= 10, "{n} photos in {}", dir.display());
}
