//! ICL-NUIM in two layouts.
//!
//! * Open3D's (`image/`, `depth/` in millimetres, a camera json with `width`, `height` and a
//!   column-major `intrinsic_matrix`, reference poses in a `.log` of camera-to-world matrices).
//! * slambook's (`color/N.png`, `depth/N.png`, `pose.txt` with `tx ty tz qx qy qz qw`
//!   camera-to-world per line, no intrinsics file). Its depth maps are ICL-NUIM's TUM-compatible
//!   PNGs at 5000 per metre (slambook's `pointcloud_mapping.cpp` uses `depthScale = 5000`; at
//!   1000 the living room would be 15 m deep).
//!
//! Colour and depth pair by file stem when every colour image has a depth map of the same stem,
//! else by sorted order when the counts agree.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};

use super::util::{file_name, list_images, list_with_extensions, numbers, read_text};
use super::{DatasetError, DatasetKind, FrameEntry, OpenOptions, SequenceDataset};
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::trajectory::{Trajectory, TrajectoryFormat};

/// Open3D's default depth scale (millimetres).
pub(crate) const OPEN3D_DEPTH_SCALE: f64 = 1000.0;
/// ICL-NUIM's TUM-compatible PNGs.
pub(crate) const ICL_TUM_DEPTH_SCALE: f64 = 5000.0;

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Pairs colour images with depth maps (see the module docs).
fn pair_depth(
    colour: &[PathBuf],
    depth: &[PathBuf],
    colour_dir: &Path,
    depth_dir: &Path,
) -> Result<Vec<Option<PathBuf>>, DatasetError> {
    if depth.is_empty() {
        return Ok(vec![None; colour.len()]);
    }
    let by_stem: HashMap<String, &PathBuf> = depth.iter().map(|p| (stem(p), p)).collect();
    if colour.iter().all(|c| by_stem.contains_key(&stem(c))) {
        return Ok(colour
            .iter()
            .map(|c| Some(by_stem[&stem(c)].clone()))
            .collect());
    }
    if colour.len() == depth.len() {
        return Ok(depth.iter().cloned().map(Some).collect());
    }
    Err(DatasetError::Invalid {
        path: depth_dir.to_owned(),
        msg: format!(
            "{} depth maps do not match the {} colour images in {} (neither by name nor by count)",
            depth.len(),
            colour.len(),
            colour_dir.display()
        ),
    })
}

/// Reads an Open3D camera json: `{"width", "height", "intrinsic_matrix": [9, column-major]}`.
pub(crate) fn parse_open3d_camera(
    path: &Path,
    text: &str,
) -> Result<Option<PinholeIntrinsics>, DatasetError> {
    let invalid = |msg: String| DatasetError::Invalid {
        path: path.to_owned(),
        msg,
    };
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| invalid(e.to_string()))?;
    let Some(m) = v.get("intrinsic_matrix") else {
        return Ok(None);
    };
    let m: Vec<f64> = m
        .as_array()
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    if m.len() != 9 || m.iter().any(|x| !x.is_finite()) {
        return Err(invalid(
            "intrinsic_matrix must hold 9 numbers (3×3, column-major)".into(),
        ));
    }
    let dim = |key: &str| {
        v.get(key)
            .and_then(|x| x.as_u64())
            .filter(|&x| x > 0 && x <= u32::MAX as u64)
            .map(|x| x as u32)
            .ok_or_else(|| invalid(format!("'{key}' must be a positive integer")))
    };
    let (w, h) = (dim("width")?, dim("height")?);
    // Column-major: [fx, 0, 0, s, fy, 0, cx, cy, 1].
    let (fx, fy, cx, cy) = (m[0], m[4], m[6], m[7]);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(invalid(format!(
            "focal lengths must be positive, got fx={fx} fy={fy}"
        )));
    }
    // Open3D's matrix is OpenCV's (pixel centres at integers).
    Ok(Some(PinholeIntrinsics::from_opencv(fx, fy, cx, cy, w, h)))
}

/// The first camera json in `root` (names with "camera" or "intrinsic" first). Such files must
/// parse; other json files are skipped when they are not cameras.
fn find_camera(root: &Path) -> Result<Option<PinholeIntrinsics>, DatasetError> {
    let mut files = list_with_extensions(root, &["json"])?;
    let named = |p: &PathBuf| {
        let n = file_name(p).to_ascii_lowercase();
        n.contains("camera") || n.contains("intrinsic")
    };
    files.sort_by_key(|p| !named(p));
    for p in &files {
        let text = read_text(p)?;
        match parse_open3d_camera(p, &text) {
            Ok(Some(k)) => return Ok(Some(k)),
            Ok(None) => {}
            Err(e) if named(p) => return Err(e),
            Err(_) => {}
        }
    }
    Ok(None)
}

/// True when a file name marks ground truth (`gt` as a word, or `groundtruth`/`ground_truth`).
fn is_groundtruth_name(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    n.contains("groundtruth")
        || n.contains("ground_truth")
        || n.contains("ground-truth")
        || n.split(|c: char| !c.is_ascii_alphanumeric())
            .any(|t| t == "gt")
}

/// A `.log` in `root` whose pose count is `n` (ground-truth names preferred, else the first).
fn find_log(root: &Path, n: usize) -> Result<Option<Trajectory>, DatasetError> {
    let mut logs = list_with_extensions(root, &["log"])?;
    logs.sort();
    let mut matching: Vec<(PathBuf, Trajectory)> = logs
        .into_iter()
        .filter_map(|p| {
            let t = Trajectory::read(&p, TrajectoryFormat::Log).ok()?;
            (t.len() == n).then_some((p, t))
        })
        .collect();
    let pick = matching
        .iter()
        .position(|(p, _)| is_groundtruth_name(&file_name(p)))
        .unwrap_or(0);
    Ok((!matching.is_empty()).then(|| matching.swap_remove(pick).1))
}

/// slambook's `pose.txt`: `tx ty tz qx qy qz qw` (camera-to-world) per line, as `T_cw`.
pub(crate) fn read_pose_txt(path: &Path) -> Result<Vec<Se3>, DatasetError> {
    let text = read_text(path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Some(v) = numbers(line) else { continue };
        let err = |msg: String| DatasetError::Parse {
            path: path.to_owned(),
            line: i + 1,
            msg,
        };
        let v = v.map_err(err)?;
        if v.len() != 7 {
            return Err(err(format!(
                "expected 7 values (tx ty tz qx qy qz qw), found {}",
                v.len()
            )));
        }
        let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
        if q.length().is_nan() || q.length() <= 1e-9 {
            return Err(err("zero quaternion".into()));
        }
        poses.push(Se3::new(q, DVec3::new(v[0], v[1], v[2])).inverse());
    }
    Ok(poses)
}

pub(crate) fn read(root: &Path, opts: &OpenOptions) -> Result<SequenceDataset, DatasetError> {
    let colour_dir = ["image", "color", "rgb"]
        .iter()
        .map(|d| root.join(d))
        .find(|p| p.is_dir())
        .ok_or_else(|| DatasetError::NotFound {
            what: "ICL colour folder (image/ or color/)",
            path: root.join("image"),
        })?;
    let colour = list_images(&colour_dir)?;
    if colour.is_empty() {
        return Err(DatasetError::Empty {
            path: colour_dir,
            why: "no .png/.jpg images".into(),
        });
    }
    let depth_dir = root.join("depth");
    let depth_files = if depth_dir.is_dir() {
        list_with_extensions(&depth_dir, &["png", "pgm"])?
    } else {
        Vec::new()
    };
    let depth = pair_depth(&colour, &depth_files, &colour_dir, &depth_dir)?;

    let pose_txt = root.join("pose.txt");
    let slambook = pose_txt.is_file();
    let poses: Vec<Option<Se3>> = if slambook {
        let p = read_pose_txt(&pose_txt)?;
        if p.len() != colour.len() {
            return Err(DatasetError::Invalid {
                path: pose_txt,
                msg: format!("{} poses for {} frames", p.len(), colour.len()),
            });
        }
        p.into_iter().map(Some).collect()
    } else {
        match find_log(root, colour.len())? {
            Some(t) => (0..t.len()).map(|i| Some(t.pose_cw(i))).collect(),
            None => vec![None; colour.len()],
        }
    };

    let intrinsics = find_camera(root)?;
    let scale = opts.depth_scale.unwrap_or(if slambook {
        ICL_TUM_DEPTH_SCALE
    } else {
        OPEN3D_DEPTH_SCALE
    });
    let entries = colour
        .into_iter()
        .zip(depth)
        .zip(poses)
        .enumerate()
        .map(|(i, ((rgb, depth), pose_cw))| FrameEntry {
            timestamp: i as f64,
            rgb,
            depth,
            pose_cw,
        })
        .collect();
    Ok(SequenceDataset::new(
        DatasetKind::Icl,
        root.to_owned(),
        entries,
        scale,
        intrinsics,
        false,
    ))
}

#[cfg(test)]
mod tests {
    use super::super::open;
    use super::super::test_util::*;
    use super::*;

    const CAMERA: &str = r#"{ "width" : 8, "height" : 6,
        "intrinsic_matrix" : [ 5.25, 0, 0, 0, 5.5, 0, 3.5, 2.5, 1 ] }"#;

    fn log_text(n: usize) -> String {
        let mut s = String::new();
        for i in 0..n {
            s.push_str(&format!(
                "{i} {i} {}\n1 0 0 {i}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
                i + 1
            ));
        }
        s
    }

    fn open3d_layout(root: &Path, n: usize) {
        for i in 0..n {
            write_rgb(&root.join(format!("image/{i:05}.jpg")), 8, 6, i as u8);
            write_depth(&root.join(format!("depth/{i:05}.png")), 8, 6, 1500);
        }
        write(&root.join("camera_primesense.json"), CAMERA);
    }

    #[test]
    fn open3d_layout_with_log() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        open3d_layout(root, 4);
        write(&root.join("a_estimate.log"), &log_text(4));
        write(&root.join("first2.log"), &log_text(2));
        let mut gt = log_text(4);
        gt = gt.replace("1 0 0 3\n", "1 0 0 30\n");
        write(&root.join("z_gt.log"), &gt);
        write(&root.join("length.log"), &log_text(4)); // "gt" inside a word is no marker
        let ds = open(root, &OpenOptions::default()).unwrap();
        assert_eq!(ds.kind(), DatasetKind::Icl);
        assert_eq!(ds.len(), 4);
        let k = ds.intrinsics().unwrap();
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (5.25, 5.5, 4.0, 3.0, 8, 6)
        );
        // The ground-truth-named log wins.
        assert!((ds.reference_pose_cw(3).unwrap().translation.x + 30.0).abs() < 1e-12);
        let f = ds.frame(1).unwrap();
        assert_eq!(f.depth.unwrap().get(0, 0), 1.5);
        assert_eq!(f.intrinsics, Some(k));

        // Without a ground-truth name the first sorted matching log is used.
        std::fs::remove_file(root.join("z_gt.log")).unwrap();
        let ds = open(root, &OpenOptions::default()).unwrap();
        assert!((ds.reference_pose_cw(3).unwrap().translation.x + 3.0).abs() < 1e-12);
        // No log of the right length: no poses.
        for f in ["a_estimate.log", "length.log"] {
            std::fs::remove_file(root.join(f)).unwrap();
        }
        let ds = open(root, &OpenOptions::default()).unwrap();
        assert!(!ds.has_poses());
    }

    #[test]
    fn intrinsics_parsing() {
        let p = Path::new("cam.json");
        let k = parse_open3d_camera(p, CAMERA).unwrap().unwrap();
        // OpenCV's principal point (3.5, 2.5) is the centre of the 8×6 image: (4, 3) here.
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (5.25, 5.5, 4.0, 3.0));
        assert!(parse_open3d_camera(p, r#"{"other": 1}"#).unwrap().is_none());
        for bad in [
            r#"{"width": 8, "height": 6, "intrinsic_matrix": [1, 2]}"#,
            r#"{"width": 0, "height": 6, "intrinsic_matrix": [1,0,0,0,1,0,0,0,1]}"#,
            r#"{"width": 8, "height": 6, "intrinsic_matrix": [0,0,0,0,1,0,0,0,1]}"#,
            "{ not json",
        ] {
            let err = parse_open3d_camera(p, bad).unwrap_err().to_string();
            assert!(err.contains("cam.json"), "{err}");
        }
    }

    #[test]
    fn corrupt_camera_json_names_file() {
        let dir = tempfile::tempdir().unwrap();
        open3d_layout(dir.path(), 2);
        write(&dir.path().join("camera_primesense.json"), "{ broken");
        write(&dir.path().join("unrelated.json"), "[1, 2");
        let err = open(dir.path(), &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("camera_primesense.json"), "{err}");
        // An unrelated, non-camera json alone is ignored.
        std::fs::remove_file(dir.path().join("camera_primesense.json")).unwrap();
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        assert!(ds.intrinsics().is_none());
    }

    #[test]
    fn slambook_layout() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let mut pose = String::new();
        for i in 1..=11 {
            write_rgb(&root.join(format!("color/{i}.png")), 8, 6, i as u8);
            write_depth(&root.join(format!("depth/{i}.png")), 8, 6, 10000);
            pose.push_str(&format!("{i} 0 0 0 0 0 1\n"));
        }
        write(&root.join("pose.txt"), &pose);
        let ds = open(root, &OpenOptions::default()).unwrap();
        assert_eq!(ds.kind(), DatasetKind::Icl);
        assert_eq!(ds.len(), 11);
        // Natural order: 1, 2, ..., 10, 11.
        assert!(ds.rgb_path(9).ends_with("10.png"));
        assert!(ds.depth_path(9).unwrap().ends_with("10.png"));
        assert!(ds.intrinsics().is_none());
        assert_eq!(ds.depth_scale(), Some(5000.0));
        let f = ds.frame(9).unwrap();
        assert_eq!(f.rgb.get_pixel(0, 0).0[0], 10);
        assert_eq!(f.depth.unwrap().get(0, 0), 2.0);
        assert!((f.reference_pose_cw.unwrap().translation.x + 10.0).abs() < 1e-12);

        write(&root.join("pose.txt"), "1 2 3\n");
        let err = open(root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("pose.txt:1"), "{err}");
        write(&root.join("pose.txt"), "1 0 0 0 0 0 1\n");
        let err = open(root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("pose.txt") && err.contains("1 poses for 11"),
            "{err}"
        );
    }

    #[test]
    fn unpaired_depth_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        for i in 0..3 {
            write_rgb(&root.join(format!("image/c{i}.png")), 8, 6, 0);
        }
        write_depth(&root.join("depth/d0.png"), 8, 6, 1);
        let err = open(root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("depth") && err.contains("1 depth maps"),
            "{err}"
        );
        // Same count, different names: paired by order.
        for i in 1..3 {
            write_depth(&root.join(format!("depth/d{i}.png")), 8, 6, 1);
        }
        let ds = open(root, &OpenOptions::default()).unwrap();
        assert!(ds.depth_path(2).unwrap().ends_with("d2.png"));
        // A depth map of another size.
        write_depth(&root.join("depth/d1.png"), 4, 6, 1);
        let err = ds.frame(1).unwrap_err().to_string();
        assert!(err.contains("d1.png") && err.contains("c1.png"), "{err}");
    }
}
