//! TUM RGB-D: `rgb.txt`, optional `depth.txt`, `groundtruth*.txt`, depth PNGs at 5000 per metre.
//!
//! The text files are read tolerantly, as TUM's own tools do: blank lines, `#` comments and lines
//! that do not start with a timestamp (some copies carry a bare `timestamp filename` header) are
//! skipped. Colour frames are associated with the nearest depth map and the nearest ground-truth
//! pose within [`OpenOptions::assoc_tolerance`]; with `depth.txt` present, a frame without depth in
//! tolerance is dropped, while a frame without a pose in tolerance keeps `None`.

use std::path::{Path, PathBuf};

use glam::{DQuat, DVec3};

use super::util::{file_name, list_files, read_text, TimeIndex};
use super::{DatasetError, DatasetKind, FrameEntry, OpenOptions, SequenceDataset};
use crate::geometry::{PinholeIntrinsics, Se3};

/// Raw depth units per metre in TUM RGB-D.
pub(crate) const TUM_DEPTH_SCALE: f64 = 5000.0;

/// The published intrinsics of the Freiburg 1/2/3 Kinects (640×480), from the TUM RGB-D site.
pub(crate) fn freiburg_intrinsics(camera: u8) -> Option<PinholeIntrinsics> {
    let (fx, fy, cx, cy) = match camera {
        1 => (517.3, 516.5, 318.6, 255.3),
        2 => (520.9, 521.0, 325.1, 249.7),
        3 => (535.4, 539.2, 320.1, 247.6),
        _ => return None,
    };
    // Published in the OpenCV convention (pixel centres at integers).
    Some(PinholeIntrinsics::from_opencv(fx, fy, cx, cy, 640, 480))
}

/// Finds which Freiburg camera a text names: `freiburg1`..`freiburg3`, or `fr1`..`fr3` as a
/// separate token (`tum_fr3_office`, `fr2/desk`).
pub(crate) fn freiburg_camera(text: &str) -> Option<u8> {
    let lower = text.to_ascii_lowercase();
    let b = lower.as_bytes();
    let digit_after = |end: usize| -> Option<u8> {
        let d = *b.get(end)?;
        let next_is_digit = b.get(end + 1).is_some_and(|c| c.is_ascii_digit());
        (matches!(d, b'1'..=b'3') && !next_is_digit).then_some(d - b'0')
    };
    let mut best: Option<(usize, u8)> = None;
    let mut consider = |pos: usize, cam: u8| {
        if best.is_none_or(|(p, _)| pos < p) {
            best = Some((pos, cam));
        }
    };
    for (pos, _) in lower.match_indices("freiburg") {
        if let Some(c) = digit_after(pos + "freiburg".len()) {
            consider(pos, c);
        }
    }
    for (pos, _) in lower.match_indices("fr") {
        let token_start = pos == 0 || !b[pos - 1].is_ascii_alphanumeric();
        if token_start {
            if let Some(c) = digit_after(pos + 2) {
                consider(pos, c);
            }
        }
    }
    best.map(|(_, c)| c)
}

/// `(timestamp, relative path)` rows of `rgb.txt` / `depth.txt`, tolerant of headers.
fn parse_file_list(text: &str) -> Vec<(f64, String)> {
    text.lines()
        .filter_map(|line| {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                return None;
            }
            let mut it = line.split_whitespace();
            let t = it.next()?.parse::<f64>().ok().filter(|t| t.is_finite())?;
            let file = it.next()?;
            Some((t, file.to_owned()))
        })
        .collect()
}

/// Valid `t tx ty tz qx qy qz qw` rows (camera-to-world) as `(t, T_cw)`; anything else is
/// skipped.
fn parse_groundtruth(text: &str) -> Vec<(f64, Se3)> {
    text.lines()
        .filter_map(|line| {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                return None;
            }
            let v: Vec<f64> = line
                .split_whitespace()
                .map(|s| s.parse::<f64>().ok().filter(|x| x.is_finite()))
                .collect::<Option<_>>()?;
            if v.len() != 8 {
                return None;
            }
            let q = DQuat::from_xyzw(v[4], v[5], v[6], v[7]);
            if q.length().is_nan() || q.length() <= 1e-9 {
                return None;
            }
            let t_wc = Se3::new(q, DVec3::new(v[1], v[2], v[3]));
            Some((v[0], t_wc.inverse()))
        })
        .collect()
}

/// `groundtruth.txt` if present, else the `groundtruth*.txt` yielding the most valid poses.
fn read_groundtruth(root: &Path) -> Result<Option<(PathBuf, String)>, DatasetError> {
    let main = root.join("groundtruth.txt");
    if main.is_file() {
        let text = read_text(&main)?;
        return Ok(Some((main, text)));
    }
    let mut candidates: Vec<PathBuf> = list_files(root)?
        .into_iter()
        .filter(|p| {
            let n = file_name(p).to_ascii_lowercase();
            n.starts_with("groundtruth") && n.ends_with(".txt")
        })
        .collect();
    candidates.sort();
    let mut best: Option<(usize, PathBuf, String)> = None;
    for p in candidates {
        let text = read_text(&p)?;
        let n = parse_groundtruth(&text).len();
        if n > 0 && best.as_ref().is_none_or(|(bn, _, _)| n > *bn) {
            best = Some((n, p, text));
        }
    }
    Ok(best.map(|(_, p, t)| (p, t)))
}

/// Comment lines at the top of a TUM text file (they name the recording's bag file).
fn header_comments(text: &str) -> impl Iterator<Item = &str> {
    text.lines()
        .take(10)
        .filter(|l| l.trim_start().starts_with('#'))
}

pub(crate) fn read(root: &Path, opts: &OpenOptions) -> Result<SequenceDataset, DatasetError> {
    let rgb_txt = root.join("rgb.txt");
    if !rgb_txt.is_file() {
        return Err(DatasetError::NotFound {
            what: "TUM rgb.txt",
            path: rgb_txt,
        });
    }
    let rgb_text = read_text(&rgb_txt)?;
    let rgb = parse_file_list(&rgb_text);
    if rgb.is_empty() {
        return Err(DatasetError::Empty {
            path: rgb_txt,
            why: "no 'timestamp filename' rows".into(),
        });
    }

    let depth_txt = root.join("depth.txt");
    let depth_text = if depth_txt.is_file() {
        Some(read_text(&depth_txt)?)
    } else {
        None
    };
    let depth = depth_text.as_deref().map(parse_file_list);
    let depth_index = depth
        .as_ref()
        .map(|d| TimeIndex::new(&d.iter().map(|r| r.0).collect::<Vec<_>>()));

    let gt = read_groundtruth(root)?;
    let poses = gt
        .as_ref()
        .map(|(_, text)| parse_groundtruth(text))
        .unwrap_or_default();
    let pose_index = TimeIndex::new(&poses.iter().map(|p| p.0).collect::<Vec<_>>());

    let tol = opts.assoc_tolerance;
    let mut entries = Vec::with_capacity(rgb.len());
    for (t, file) in &rgb {
        let depth_path = match (&depth, &depth_index) {
            (Some(d), Some(idx)) => match idx.nearest(*t, tol) {
                Some(j) => Some(root.join(&d[j].1)),
                None => continue,
            },
            _ => None,
        };
        entries.push(FrameEntry {
            timestamp: *t,
            rgb: root.join(file),
            depth: depth_path,
            pose_cw: pose_index.nearest(*t, tol).map(|k| poses[k].1),
        });
    }
    if entries.is_empty() {
        return Err(DatasetError::Empty {
            path: depth_txt,
            why: format!(
                "no depth map within {tol} s of any of the {} colour frames in {}",
                rgb.len(),
                rgb_txt.display()
            ),
        });
    }

    // The recording's bag name in the headers is the most reliable hint; the folder name next.
    let mut camera = header_comments(&rgb_text)
        .chain(depth_text.as_deref().into_iter().flat_map(header_comments))
        .chain(gt.iter().flat_map(|(_, t)| header_comments(t)))
        .find_map(freiburg_camera);
    if camera.is_none() {
        let abs = std::fs::canonicalize(root).unwrap_or_else(|_| root.to_owned());
        camera = abs
            .file_name()
            .and_then(|n| freiburg_camera(&n.to_string_lossy()));
    }
    let intrinsics = camera.and_then(freiburg_intrinsics);

    Ok(SequenceDataset::new(
        DatasetKind::Tum,
        root.to_owned(),
        entries,
        opts.depth_scale.unwrap_or(TUM_DEPTH_SCALE),
        intrinsics,
        true,
    ))
}

#[cfg(test)]
mod tests {
    use super::super::open;
    use super::super::test_util::*;
    use super::*;

    #[test]
    fn camera_from_names() {
        assert_eq!(
            freiburg_camera("# file: 'rgbd_dataset_freiburg3_long_office_household.bag'"),
            Some(3)
        );
        assert_eq!(freiburg_camera("tum_fr1_xyz_metadata"), Some(1));
        assert_eq!(freiburg_camera("fr2_desk"), Some(2));
        assert_eq!(freiburg_camera("freiburg12"), None);
        assert_eq!(freiburg_camera("fr4"), None);
        assert_eq!(freiburg_camera("afr1"), None);
        assert_eq!(freiburg_camera("frame_0001"), None);
        assert_eq!(freiburg_camera("office"), None);
        let k = freiburg_intrinsics(1).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (517.3, 516.5, 319.1, 255.8));
    }

    #[test]
    fn tolerant_lists() {
        let text = "# color images\n# file: 'x.bag'\ntimestamp filename\n\n1.0 rgb/1.png\nbad\n2.5 rgb/2.png extra\n";
        assert_eq!(
            parse_file_list(text),
            vec![(1.0, "rgb/1.png".into()), (2.5, "rgb/2.png".into())]
        );
        let gt = "# ground truth\ntimestamp tx ty tz qx qy qz qw\n1 0 0 0 0 0 0 1\n2 1 2 3 0 0 0 1 0.1\n3 1 2 3 0 0 0 0\n4 1 2 3 0 0 0 2\n";
        let poses = parse_groundtruth(gt);
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[1].0, 4.0);
        // T_cw is the inverse of the stored camera-to-world pose.
        assert!((poses[1].1.translation + DVec3::new(1.0, 2.0, 3.0)).length() < 1e-12);
    }

    /// A TUM folder with colour at 30 Hz, depth slightly offset, ground truth at 100 Hz with a
    /// gap, and a missing depth map for one frame.
    fn synthetic(root: &Path, with_depth: bool) {
        let mut rgb = String::from(
            "# color images\n# file: 'rgbd_dataset_freiburg2_desk.bag'\ntimestamp filename\n",
        );
        let mut depth = String::from("# depth maps\n");
        for i in 0..6 {
            let t = 100.0 + i as f64 / 30.0;
            rgb.push_str(&format!("{t:.6} rgb/{t:.6}.png\n"));
            write_rgb(&root.join(format!("rgb/{t:.6}.png")), 8, 6, i as u8);
            if i != 3 {
                let td = t + 0.005;
                depth.push_str(&format!("{td:.6} depth/{td:.6}.png\n"));
                write_depth(&root.join(format!("depth/{td:.6}.png")), 8, 6, 5000 + i);
            }
        }
        write(&root.join("rgb.txt"), &rgb);
        if with_depth {
            write(&root.join("depth.txt"), &depth);
        }
        let mut gt = String::from("# ground truth trajectory\n");
        for k in 0..20 {
            let t = 100.0 + k as f64 * 0.01;
            if (4..=8).contains(&k) {
                continue; // gap: no pose within 0.02 s of frame 2 (t = 100.0667)
            }
            gt.push_str(&format!("{t:.4} {} 0 0 0 0 0 1\n", k as f64));
        }
        write(&root.join("groundtruth_gt.txt"), &gt);
        write(&root.join("groundtruth_assoc.txt"), "1 2 3\n");
    }

    #[test]
    fn association_with_tolerance() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path(), true);
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        assert_eq!(ds.kind(), DatasetKind::Tum);
        // Frame 3 has no depth within 0.02 s and is dropped.
        assert_eq!(ds.len(), 5);
        assert!((ds.timestamp(3) - (100.0 + 4.0 / 30.0)).abs() < 1e-6);
        assert!(ds.has_depth() && ds.has_poses() && ds.has_timestamps());
        assert_eq!(ds.depth_scale(), Some(5000.0));
        // Frame 2 falls in the ground-truth gap.
        assert!(ds.reference_pose_cw(2).is_none());
        // Frame 1 (t = 100.0333) takes the pose at 100.03 (x = 3), stored as T_cw.
        let p = ds.reference_pose_cw(1).unwrap();
        assert!((p.translation.x + 3.0).abs() < 1e-12);
        let k = ds.intrinsics().unwrap();
        assert_eq!((k.fx, k.fy), (520.9, 521.0));
        let f = ds.frame(3).unwrap();
        assert_eq!(f.rgb.get_pixel(0, 0).0[0], 4);
        let d = f.depth.unwrap();
        assert!((d.get(0, 0) - 5004.0 / 5000.0).abs() < 1e-6);
        // Intrinsics follow the decoded resolution (the synthetic images are 8×6).
        let fk = f.intrinsics.unwrap();
        assert_eq!((fk.width, fk.height), (8, 6));
        assert!((fk.fx - 520.9 * 8.0 / 640.0).abs() < 1e-9);

        // A tighter tolerance drops every frame: the depth maps are 5 ms late.
        let strict = OpenOptions {
            assoc_tolerance: 0.001,
            ..Default::default()
        };
        let err = open(dir.path(), &strict).err().unwrap().to_string();
        assert!(err.contains("depth.txt"), "{err}");

        // A looser one keeps the ground-truth gap filled.
        let loose = OpenOptions {
            assoc_tolerance: 0.05,
            ..Default::default()
        };
        let ds = open(dir.path(), &loose).unwrap();
        assert_eq!(ds.len(), 6);
        assert!(ds.reference_pose_cw(2).is_some());
    }

    #[test]
    fn without_depth_keeps_every_frame() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path(), false);
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        assert_eq!(ds.len(), 6);
        assert!(!ds.has_depth() && ds.depth_scale().is_none());
        assert!(ds.frame(0).unwrap().depth.is_none());
    }

    #[test]
    fn errors_name_files() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path(), true);
        // A listed image that is not on disk.
        let rgb1 = dir
            .path()
            .join(format!("rgb/{:.6}.png", 100.0 + 1.0 / 30.0));
        std::fs::remove_file(&rgb1).unwrap();
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        let err = ds.frame(1).unwrap_err().to_string();
        assert!(err.contains(&rgb1.display().to_string()), "{err}");
        // A corrupt depth map.
        let d0 = ds.depth_path(0).unwrap().to_owned();
        std::fs::write(&d0, b"\x89PNG garbage").unwrap();
        let err = ds.frame(0).unwrap_err().to_string();
        assert!(err.contains(&d0.display().to_string()), "{err}");
        // rgb.txt without rows.
        write(
            &dir.path().join("rgb.txt"),
            "# nothing\ntimestamp filename\n",
        );
        let err = open(dir.path(), &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("rgb.txt"), "{err}");
        // Missing rgb.txt with the kind forced.
        std::fs::remove_file(dir.path().join("rgb.txt")).unwrap();
        let opts = OpenOptions {
            kind: Some(DatasetKind::Tum),
            ..Default::default()
        };
        let err = open(dir.path(), &opts).err().unwrap().to_string();
        assert!(err.contains("rgb.txt"), "{err}");
    }

    #[test]
    fn groundtruth_txt_wins() {
        let dir = tempfile::tempdir().unwrap();
        synthetic(dir.path(), false);
        write(&dir.path().join("groundtruth.txt"), "100.0 7 0 0 0 0 0 1\n");
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        assert!((ds.reference_pose_cw(0).unwrap().translation.x + 7.0).abs() < 1e-12);
        assert!(ds.reference_pose_cw(1).is_none());
    }
}
