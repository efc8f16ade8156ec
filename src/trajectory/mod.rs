//! Camera trajectories and their file formats: TUM, KITTI (3×4), Open3D `.log`, JSON.
//!
//! Poses are kept as camera-to-world affine matrices exactly as read, without
//! re-orthonormalising: evo works on the stored matrices, and matching it to 1e-6 needs the
//! same numbers. Convert with [`Trajectory::pose_cw`] where a clean `T_cw` is needed.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use glam::{DAffine3, DMat3, DQuat, DVec3};

use crate::geometry::Se3;

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("cannot read trajectory {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {msg}")]
    Parse {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    #[error("trajectory {0} holds no poses")]
    Empty(PathBuf),
    #[error("unknown trajectory format '{0}' (expected tum, kitti, log or json)")]
    UnknownFormat(String),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TrajectoryFormat {
    /// `timestamp tx ty tz qx qy qz qw`, camera-to-world.
    Tum,
    /// 12 numbers per line, the row-major 3×4 camera-to-world matrix; no timestamps.
    Kitti,
    /// Open3D / Redwood `.log`: a `id id id` line, then the 4×4 camera-to-world matrix.
    Log,
    /// `{"poses":[{"timestamp":…, "position":[x,y,z], "quaternion_xyzw":[…]}]}`.
    Json,
    /// EuRoC / ASL CSV: `timestamp_ns, px, py, pz, qw, qx, qy, qz, …` (read only).
    Euroc,
}

impl TrajectoryFormat {
    /// Guesses the format from the file extension (`.log`, `.json`, `.kitti`), else TUM.
    pub fn from_path(path: &Path) -> Self {
        match path.extension().and_then(|e| e.to_str()) {
            Some("log") => Self::Log,
            Some("json") => Self::Json,
            Some("kitti") => Self::Kitti,
            Some("csv") => Self::Euroc,
            _ => Self::Tum,
        }
    }
}

impl std::str::FromStr for TrajectoryFormat {
    type Err = TrajectoryError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "tum" => Ok(Self::Tum),
            "kitti" => Ok(Self::Kitti),
            "log" | "open3d" => Ok(Self::Log),
            "json" => Ok(Self::Json),
            "euroc" | "csv" => Ok(Self::Euroc),
            other => Err(TrajectoryError::UnknownFormat(other.to_owned())),
        }
    }
}

/// A sequence of timestamped camera-to-world poses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// Seconds; for formats without time (KITTI, `.log`) the pose index or frame id.
    pub timestamps: Vec<f64>,
    /// Camera-to-world `T_wc` as stored in the file.
    pub poses_wc: Vec<DAffine3>,
    /// False when the file had no timestamps, so association must be by index.
    pub has_timestamps: bool,
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.poses_wc.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses_wc.is_empty()
    }

    /// Builds a trajectory from world-to-camera poses, the pipeline's convention.
    pub fn from_poses_cw(timestamps: Vec<f64>, poses_cw: &[Se3]) -> Self {
        assert_eq!(timestamps.len(), poses_cw.len());
        Self {
            timestamps,
            poses_wc: poses_cw.iter().map(|t| t.inverse().to_affine()).collect(),
            has_timestamps: true,
        }
    }

    /// Camera centres in the world frame.
    pub fn positions(&self) -> Vec<DVec3> {
        self.poses_wc.iter().map(|p| p.translation).collect()
    }

    /// `T_cw` of pose `i`, with the rotation projected onto SO(3).
    pub fn pose_cw(&self, i: usize) -> Se3 {
        Se3::from_affine(&self.poses_wc[i]).inverse()
    }

    /// Keeps the poses at `ids`, in that order (repeats allowed, as evo's association makes).
    pub fn select(&self, ids: &[usize]) -> Trajectory {
        Trajectory {
            timestamps: ids.iter().map(|&i| self.timestamps[i]).collect(),
            poses_wc: ids.iter().map(|&i| self.poses_wc[i]).collect(),
            has_timestamps: self.has_timestamps,
        }
    }

    /// Index of the pose nearest to time `t` within `max_dt`. Timestamps need not be sorted.
    pub fn nearest(&self, t: f64, max_dt: f64) -> Option<usize> {
        let mut best: Option<(usize, f64)> = None;
        for (i, &s) in self.timestamps.iter().enumerate() {
            let d = (s - t).abs();
            if best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
        best.filter(|&(_, d)| d <= max_dt).map(|(i, _)| i)
    }

    pub fn read(path: &Path, format: TrajectoryFormat) -> Result<Trajectory, TrajectoryError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrajectoryError::Io {
            path: path.to_owned(),
            source,
        })?;
        let traj = Self::parse(&text, format).map_err(|(line, msg)| TrajectoryError::Parse {
            path: path.to_owned(),
            line,
            msg,
        })?;
        if traj.is_empty() {
            return Err(TrajectoryError::Empty(path.to_owned()));
        }
        Ok(traj)
    }

    /// Parses file contents; errors carry a 1-based line number.
    pub fn parse(text: &str, format: TrajectoryFormat) -> Result<Trajectory, (usize, String)> {
        match format {
            TrajectoryFormat::Tum => parse_tum(text),
            TrajectoryFormat::Kitti => parse_kitti(text),
            TrajectoryFormat::Log => parse_log(text),
            TrajectoryFormat::Json => parse_json(text).map_err(|m| (0, m)),
            TrajectoryFormat::Euroc => parse_euroc(text),
        }
    }

    /// Serialises in `format`; EuRoC, a ground-truth format, is written as TUM.
    pub fn to_string(&self, format: TrajectoryFormat) -> String {
        let mut out = String::new();
        match format {
            TrajectoryFormat::Tum | TrajectoryFormat::Euroc => {
                out.push_str("# timestamp tx ty tz qx qy qz qw\n");
                for (t, p) in self.timestamps.iter().zip(&self.poses_wc) {
                    let q =
                        DQuat::from_mat3(&crate::geometry::Se3::from_affine(p).rotation_matrix());
                    let c = p.translation;
                    let _ = writeln!(
                        out,
                        "{t:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                        c.x, c.y, c.z, q.x, q.y, q.z, q.w
                    );
                }
            }
            TrajectoryFormat::Kitti => {
                for p in &self.poses_wc {
                    let r = p.matrix3;
                    let t = p.translation;
                    let row = |i: usize| [r.x_axis[i], r.y_axis[i], r.z_axis[i], t[i]];
                    let vals: Vec<String> =
                        (0..3).flat_map(row).map(|v| format!("{v:.9e}")).collect();
                    out.push_str(&vals.join(" "));
                    out.push('\n');
                }
            }
            TrajectoryFormat::Log => {
                for (i, p) in self.poses_wc.iter().enumerate() {
                    let _ = writeln!(out, "{i} {i} {}", i + 1);
                    let m = glam::DMat4::from(*p);
                    for r in 0..4 {
                        let row = m.row(r);
                        let _ =
                            writeln!(out, "{:.9} {:.9} {:.9} {:.9}", row.x, row.y, row.z, row.w);
                    }
                }
            }
            TrajectoryFormat::Json => {
                let poses: Vec<_> = self
                    .timestamps
                    .iter()
                    .zip(&self.poses_wc)
                    .map(|(t, p)| {
                        let q = Se3::from_affine(p).rotation;
                        serde_json::json!({
                            "timestamp": t,
                            "position": [p.translation.x, p.translation.y, p.translation.z],
                            "quaternion_xyzw": [q.x, q.y, q.z, q.w],
                        })
                    })
                    .collect();
                let doc = serde_json::json!({ "convention": "camera_to_world", "poses": poses });
                out = serde_json::to_string_pretty(&doc).expect("json");
                out.push('\n');
            }
        }
        out
    }

    pub fn write(&self, path: &Path, format: TrajectoryFormat) -> std::io::Result<()> {
        std::fs::write(path, self.to_string(format))
    }
}

/// Numbers on a line; `None` for a line that is blank or a comment.
fn numbers(line: &str) -> Option<Result<Vec<f64>, String>> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return None;
    }
    Some(
        line.split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .map(|s| {
                s.parse::<f64>()
                    .map_err(|_| format!("'{s}' is not a number"))
            })
            .collect(),
    )
}

fn parse_tum(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut traj = Trajectory {
        has_timestamps: true,
        ..Default::default()
    };
    for (i, line) in text.lines().enumerate() {
        let Some(v) = numbers(line) else { continue };
        let v = v.map_err(|m| (i + 1, m))?;
        if v.len() != 8 {
            return Err((
                i + 1,
                format!(
                    "expected 8 values (t tx ty tz qx qy qz qw), found {}",
                    v.len()
                ),
            ));
        }
        let q = DQuat::from_xyzw(v[4], v[5], v[6], v[7]);
        if !(q.length() > 1e-9) || v.iter().any(|x| !x.is_finite()) {
            return Err((i + 1, "quaternion is zero or values are not finite".into()));
        }
        traj.timestamps.push(v[0]);
        traj.poses_wc.push(DAffine3::from_rotation_translation(
            q.normalize(),
            DVec3::new(v[1], v[2], v[3]),
        ));
    }
    Ok(traj)
}

fn parse_kitti(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut traj = Trajectory::default();
    for (i, line) in text.lines().enumerate() {
        let Some(v) = numbers(line) else { continue };
        let v = v.map_err(|m| (i + 1, m))?;
        if v.len() != 12 {
            return Err((
                i + 1,
                format!("expected 12 values (3×4 matrix), found {}", v.len()),
            ));
        }
        let m = DMat3::from_cols(
            DVec3::new(v[0], v[4], v[8]),
            DVec3::new(v[1], v[5], v[9]),
            DVec3::new(v[2], v[6], v[10]),
        );
        traj.timestamps.push(traj.poses_wc.len() as f64);
        traj.poses_wc.push(DAffine3::from_mat3_translation(
            m,
            DVec3::new(v[3], v[7], v[11]),
        ));
    }
    Ok(traj)
}

fn parse_log(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut traj = Trajectory::default();
    let mut lines = text
        .lines()
        .enumerate()
        .filter_map(|(i, l)| numbers(l).map(|v| (i + 1, v)));
    while let Some((ln, head)) = lines.next() {
        let head = head.map_err(|m| (ln, m))?;
        if head.len() != 3 {
            return Err((
                ln,
                format!(
                    "expected a 3-number metadata line, found {} values",
                    head.len()
                ),
            ));
        }
        let mut rows = [[0.0; 4]; 4];
        for row in &mut rows {
            let (rl, v) = lines
                .next()
                .ok_or((ln, "incomplete 4×4 matrix at end of file".to_string()))?;
            let v = v.map_err(|m| (rl, m))?;
            if v.len() != 4 {
                return Err((
                    rl,
                    format!("expected 4 values in a matrix row, found {}", v.len()),
                ));
            }
            row.copy_from_slice(&v);
        }
        let m = DMat3::from_cols(
            DVec3::new(rows[0][0], rows[1][0], rows[2][0]),
            DVec3::new(rows[0][1], rows[1][1], rows[2][1]),
            DVec3::new(rows[0][2], rows[1][2], rows[2][2]),
        );
        traj.timestamps.push(head[0]);
        traj.poses_wc.push(DAffine3::from_mat3_translation(
            m,
            DVec3::new(rows[0][3], rows[1][3], rows[2][3]),
        ));
    }
    Ok(traj)
}

fn parse_euroc(text: &str) -> Result<Trajectory, (usize, String)> {
    let mut traj = Trajectory {
        has_timestamps: true,
        ..Default::default()
    };
    for (i, line) in text.lines().enumerate() {
        let Some(v) = numbers(line) else { continue };
        let v = v.map_err(|m| (i + 1, m))?;
        if v.len() < 8 {
            return Err((
                i + 1,
                format!(
                    "expected at least 8 values (t_ns p q_wxyz), found {}",
                    v.len()
                ),
            ));
        }
        let q = DQuat::from_xyzw(v[5], v[6], v[7], v[4]);
        if !(q.length() > 1e-9) {
            return Err((i + 1, "quaternion is zero".into()));
        }
        traj.timestamps.push(v[0] * 1e-9);
        traj.poses_wc.push(DAffine3::from_rotation_translation(
            q.normalize(),
            DVec3::new(v[1], v[2], v[3]),
        ));
    }
    Ok(traj)
}

fn parse_json(text: &str) -> Result<Trajectory, String> {
    #[derive(serde::Deserialize)]
    struct Pose {
        timestamp: f64,
        position: [f64; 3],
        quaternion_xyzw: [f64; 4],
    }
    #[derive(serde::Deserialize)]
    struct Doc {
        poses: Vec<Pose>,
    }
    let doc: Doc = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let mut traj = Trajectory {
        has_timestamps: true,
        ..Default::default()
    };
    for p in doc.poses {
        let [x, y, z, w] = p.quaternion_xyzw;
        let q = DQuat::from_xyzw(x, y, z, w);
        if !(q.length() > 1e-9) {
            return Err(format!("pose at t={} has a zero quaternion", p.timestamp));
        }
        traj.timestamps.push(p.timestamp);
        traj.poses_wc.push(DAffine3::from_rotation_translation(
            q.normalize(),
            DVec3::from_array(p.position),
        ));
    }
    Ok(traj)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Trajectory {
        let poses: Vec<Se3> = (0..5)
            .map(|i| {
                let f = i as f64;
                Se3::exp([0.1 * f, -0.2, 0.3 * f, 0.05 * f, 0.2, -0.1 * f])
            })
            .collect();
        Trajectory::from_poses_cw((0..5).map(|i| 100.0 + i as f64 * 0.033).collect(), &poses)
    }

    fn assert_close(a: &Trajectory, b: &Trajectory, tol: f64, check_time: bool) {
        assert_eq!(a.len(), b.len());
        for i in 0..a.len() {
            if check_time {
                assert!((a.timestamps[i] - b.timestamps[i]).abs() < 1e-6);
            }
            let d = glam::DMat4::from(a.poses_wc[i]) - glam::DMat4::from(b.poses_wc[i]);
            let err = d.to_cols_array().iter().fold(0.0f64, |m, x| m.max(x.abs()));
            assert!(err < tol, "pose {i}: {err}");
        }
    }

    #[test]
    fn every_format_round_trips() {
        let t = sample();
        for f in [TrajectoryFormat::Tum, TrajectoryFormat::Json] {
            let back = Trajectory::parse(&t.to_string(f), f).unwrap();
            assert_close(&t, &back, 1e-8, true);
        }
        for f in [TrajectoryFormat::Kitti, TrajectoryFormat::Log] {
            let back = Trajectory::parse(&t.to_string(f), f).unwrap();
            assert_close(&t, &back, 1e-8, false);
            assert!(!back.has_timestamps);
        }
    }

    #[test]
    fn tum_is_camera_to_world_and_tolerates_comments() {
        let text =
            "# comment\n\n1.0 1 2 3 0 0 0 1\n2.0 0 0 0 0 0 0.7071067811865476 0.7071067811865476\n";
        let t = Trajectory::parse(text, TrajectoryFormat::Tum).unwrap();
        assert_eq!(t.len(), 2);
        // The camera centre is the TUM translation; T_cw maps it to the camera origin.
        let cw = t.pose_cw(0);
        assert!(cw.transform_point(DVec3::new(1.0, 2.0, 3.0)).length() < 1e-12);
        let err = Trajectory::parse("1 2 3\n", TrajectoryFormat::Tum).unwrap_err();
        assert_eq!(err.0, 1);
        let err = Trajectory::parse("1 0 0 0 0 0 0 1\n2 x 0 0 0 0 0 1\n", TrajectoryFormat::Tum)
            .unwrap_err();
        assert_eq!(err.0, 2);
        assert!(Trajectory::parse("1 0 0 0 0 0 0 0\n", TrajectoryFormat::Tum).is_err());
    }

    #[test]
    fn euroc_csv_is_read_with_wxyz_and_nanoseconds() {
        let text = "#timestamp, p_x, p_y, p_z, q_w, q_x, q_y, q_z, v_x\n1403715524907143168,0.5,2.0,0.9,0.0,1.0,0.0,0.0,0.1\n";
        let t = Trajectory::parse(text, TrajectoryFormat::Euroc).unwrap();
        assert!((t.timestamps[0] - 1_403_715_524.907_143).abs() < 1e-6);
        // q = (w 0, x 1): a half turn about x.
        let r = t.poses_wc[0].matrix3;
        assert!((r.y_axis - DVec3::new(0.0, -1.0, 0.0)).length() < 1e-12);
        assert_eq!(t.poses_wc[0].translation, DVec3::new(0.5, 2.0, 0.9));
    }

    #[test]
    fn log_and_kitti_errors_name_the_line() {
        let err = Trajectory::parse("0 0 1\n1 0 0 0\n0 1 0\n", TrajectoryFormat::Log).unwrap_err();
        assert_eq!(err.0, 3);
        let err = Trajectory::parse("0 0 1\n1 0 0 0\n", TrajectoryFormat::Log).unwrap_err();
        assert!(err.1.contains("incomplete"));
        assert!(Trajectory::parse("1 2 3\n", TrajectoryFormat::Kitti).is_err());
    }

    #[test]
    fn nearest_and_read_errors() {
        let t = sample();
        assert_eq!(t.nearest(100.034, 0.01), Some(1));
        assert_eq!(t.nearest(50.0, 0.01), None);
        let dir = tempfile::tempdir().unwrap();
        let err =
            Trajectory::read(&dir.path().join("none.txt"), TrajectoryFormat::Tum).unwrap_err();
        assert!(err.to_string().contains("none.txt"));
        let p = dir.path().join("empty.txt");
        std::fs::write(&p, "# nothing\n").unwrap();
        assert!(matches!(
            Trajectory::read(&p, TrajectoryFormat::Tum),
            Err(TrajectoryError::Empty(_))
        ));
    }
}
