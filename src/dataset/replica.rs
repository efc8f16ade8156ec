//! Replica as rendered for NICE-SLAM: `results/frame000000.jpg`, `results/depth000000.png`
//! (6553.5 per metre), `traj.txt` with one row-major 4×4 camera-to-world matrix per line, and
//! `cam_params.json` in the sequence folder or its parent.

use std::path::{Path, PathBuf};

use glam::DMat4;

use super::util::{file_name, has_extension, list_files, numbers, read_text, sort_natural};
use super::{DatasetError, DatasetKind, FrameEntry, OpenOptions, SequenceDataset};
use crate::geometry::{PinholeIntrinsics, Se3};

pub(crate) const REPLICA_DEPTH_SCALE: f64 = 6553.5;

/// NICE-SLAM's Replica camera (configs/Replica/replica.yaml).
pub(crate) fn default_intrinsics() -> PinholeIntrinsics {
    // OpenCV convention (599.5 = the centre of a 1200-wide image with centres at integers).
    PinholeIntrinsics::from_opencv(600.0, 600.0, 599.5, 339.5, 1200, 680)
}

#[derive(serde::Deserialize)]
struct CamParams {
    camera: Camera,
}

#[derive(serde::Deserialize)]
struct Camera {
    w: u32,
    h: u32,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    #[serde(default)]
    scale: Option<f64>,
}

/// Intrinsics and depth scale from `cam_params.json` (folder, then parent), if there is one.
fn read_cam_params(root: &Path) -> Result<Option<(PinholeIntrinsics, Option<f64>)>, DatasetError> {
    let mut candidates = vec![root.join("cam_params.json")];
    if let Some(parent) = std::fs::canonicalize(root)
        .ok()
        .and_then(|r| r.parent().map(Path::to_owned))
    {
        candidates.push(parent.join("cam_params.json"));
    }
    let Some(path) = candidates.into_iter().find(|p| p.is_file()) else {
        return Ok(None);
    };
    let text = read_text(&path)?;
    let p: CamParams = serde_json::from_str(&text).map_err(|e| DatasetError::Invalid {
        path: path.clone(),
        msg: format!("{e} (expected {{\"camera\": {{\"w\", \"h\", \"fx\", \"fy\", \"cx\", \"cy\", \"scale\"}}}})"),
    })?;
    let c = p.camera;
    let ok = [c.fx, c.fy, c.cx, c.cy].iter().all(|v| v.is_finite())
        && c.fx > 0.0
        && c.fy > 0.0
        && c.w > 0
        && c.h > 0
        && c.scale.is_none_or(|s| s.is_finite() && s > 0.0);
    if !ok {
        return Err(DatasetError::Invalid {
            path,
            msg: "camera parameters must be finite with positive focal lengths, size and scale"
                .into(),
        });
    }
    Ok(Some((
        PinholeIntrinsics::from_opencv(c.fx, c.fy, c.cx, c.cy, c.w, c.h),
        c.scale,
    )))
}

/// Poses `T_cw` from `traj.txt` (16 numbers per line, row-major camera-to-world).
pub(crate) fn read_traj(path: &Path) -> Result<Vec<Se3>, DatasetError> {
    let text = read_text(path)?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Some(v) = numbers(line) else { continue };
        let parse_err = |msg: String| DatasetError::Parse {
            path: path.to_owned(),
            line: i + 1,
            msg,
        };
        let v = v.map_err(parse_err)?;
        if v.len() != 16 {
            return Err(parse_err(format!(
                "expected 16 values (row-major 4×4 camera-to-world), found {}",
                v.len()
            )));
        }
        let mut a = [0.0; 16];
        a.copy_from_slice(&v);
        let m = DMat4::from_cols_array(&a).transpose();
        poses.push(Se3::from_mat4(&m).inverse());
    }
    Ok(poses)
}

/// The digits after `prefix` in a file stem: `frame000012` → `000012`.
fn frame_digits<'a>(stem: &'a str, prefix: &str) -> Option<&'a str> {
    let rest = stem.strip_prefix(prefix)?;
    (!rest.is_empty() && rest.bytes().all(|c| c.is_ascii_digit())).then_some(rest)
}

pub(crate) fn read(root: &Path, opts: &OpenOptions) -> Result<SequenceDataset, DatasetError> {
    let results = root.join("results");
    if !results.is_dir() {
        return Err(DatasetError::NotFound {
            what: "Replica results/ folder",
            path: results,
        });
    }
    let files = list_files(&results)?;
    let stem = |p: &Path| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let mut colour: Vec<PathBuf> = files
        .iter()
        .filter(|p| has_extension(p, &["jpg", "jpeg", "png"]))
        .filter(|p| frame_digits(&stem(p), "frame").is_some())
        .cloned()
        .collect();
    sort_natural(&mut colour);
    let has_depth = files
        .iter()
        .any(|p| has_extension(p, &["png"]) && frame_digits(&stem(p), "depth").is_some());

    let traj_path = root.join("traj.txt");
    let poses = if traj_path.is_file() {
        read_traj(&traj_path)?
    } else {
        Vec::new()
    };

    let entries = colour
        .into_iter()
        .enumerate()
        .map(|(i, rgb)| {
            let s = stem(&rgb);
            let digits = frame_digits(&s, "frame").unwrap_or_default();
            let depth = has_depth.then(|| results.join(format!("depth{digits}.png")));
            FrameEntry {
                timestamp: i as f64,
                rgb,
                depth,
                pose_cw: poses.get(i).copied(),
            }
        })
        .collect::<Vec<_>>();
    if entries.is_empty() {
        return Err(DatasetError::Empty {
            path: results,
            why: "no frame*.jpg images".into(),
        });
    }
    if !poses.is_empty() && poses.len() < entries.len() {
        return Err(DatasetError::Invalid {
            path: traj_path,
            msg: format!(
                "{} poses for {} frames in {}",
                poses.len(),
                entries.len(),
                file_name(&results)
            ),
        });
    }

    let (intrinsics, file_scale) = match read_cam_params(root)? {
        Some((k, s)) => (k, s),
        None => (default_intrinsics(), None),
    };
    let scale = opts
        .depth_scale
        .or(file_scale)
        .unwrap_or(REPLICA_DEPTH_SCALE);
    Ok(SequenceDataset::new(
        DatasetKind::Replica,
        root.to_owned(),
        entries,
        scale,
        Some(intrinsics),
        false,
    ))
}

#[cfg(test)]
mod tests {
    use super::super::open;
    use super::super::test_util::*;
    use super::*;
    use glam::DVec3;

    /// A Replica-like sequence `seq` inside `base`, with `n` frames of 12×8.
    fn synthetic(base: &Path, n: usize) -> PathBuf {
        let root = base.join("room0");
        let mut traj = String::new();
        for i in 0..n {
            write_rgb(
                &root.join(format!("results/frame{i:06}.jpg")),
                12,
                8,
                (40 * i % 256) as u8,
            );
            write_depth(
                &root.join(format!("results/depth{i:06}.png")),
                12,
                8,
                1000 * (i as u16 + 1),
            );
            // Camera-to-world: translate by (i, 0, 0) and rotate 90° about z.
            traj.push_str(&format!("0 -1 0 {i} 1 0 0 0 0 0 1 0 0 0 0 1\n"));
        }
        write(&root.join("traj.txt"), &traj);
        root
    }

    #[test]
    fn reads_replica_layout() {
        let dir = tempfile::tempdir().unwrap();
        let root = synthetic(dir.path(), 12);
        let ds = open(&root, &OpenOptions::default()).unwrap();
        assert_eq!(ds.kind(), DatasetKind::Replica);
        assert_eq!(ds.len(), 12);
        // Natural order: frame000010 after frame000009 (zero-padded anyway), indices as time.
        assert!(ds.rgb_path(10).ends_with("frame000010.jpg"));
        assert_eq!(ds.timestamp(11), 11.0);
        assert_eq!(ds.intrinsics(), Some(default_intrinsics()));
        assert_eq!(ds.depth_scale(), Some(6553.5));
        let f = ds.frame(1).unwrap();
        let d = f.depth.unwrap();
        assert!((d.get(3, 3) - 2000.0 / 6553.5).abs() < 1e-5);
        // T_cw maps the camera centre (1, 0, 0) to the origin.
        let p = f.reference_pose_cw.unwrap();
        assert!(p.transform_point(DVec3::new(1.0, 0.0, 0.0)).length() < 1e-12);
        assert!(
            (p.inverse().transform_point(DVec3::X) - DVec3::new(1.0, 1.0, 0.0)).length() < 1e-12
        );
    }

    #[test]
    fn cam_params_in_parent() {
        let dir = tempfile::tempdir().unwrap();
        let root = synthetic(dir.path(), 2);
        write(
            &dir.path().join("cam_params.json"),
            r#"{"camera": {"w": 12, "h": 8, "fx": 6.0, "fy": 6.5, "cx": 5.5, "cy": 3.5, "scale": 1000.0}}"#,
        );
        let ds = open(&root, &OpenOptions::default()).unwrap();
        let k = ds.intrinsics().unwrap();
        assert_eq!(
            (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
            (6.0, 6.5, 6.0, 4.0, 12, 8)
        );
        assert_eq!(ds.depth_scale(), Some(1000.0));
        let over = OpenOptions {
            depth_scale: Some(2.0),
            ..Default::default()
        };
        assert_eq!(open(&root, &over).unwrap().depth_scale(), Some(2.0));

        write(&root.join("cam_params.json"), r#"{"camera": {"w": 12}}"#);
        let err = open(&root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("cam_params.json"), "{err}");
    }

    #[test]
    fn bad_traj_and_missing_depth_name_files() {
        let dir = tempfile::tempdir().unwrap();
        let root = synthetic(dir.path(), 3);
        std::fs::remove_file(root.join("results/depth000002.png")).unwrap();
        let ds = open(&root, &OpenOptions::default()).unwrap();
        let err = ds.frame(2).unwrap_err().to_string();
        assert!(err.contains("depth000002.png"), "{err}");

        write(
            &root.join("traj.txt"),
            "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 2 3\n",
        );
        let err = open(&root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("traj.txt:2"), "{err}");
        write(&root.join("traj.txt"), "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n");
        let err = open(&root, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("traj.txt") && err.contains("1 poses for 3 frames"),
            "{err}"
        );
    }
}
