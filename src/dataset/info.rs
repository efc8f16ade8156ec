//! A summary of a dataset for `geogs dataset info`.

use std::path::PathBuf;

use ::image::ImageReader;

use super::{Dataset, DatasetError, DatasetKind};
use crate::geometry::{PinholeIntrinsics, Resolution};
use crate::image::ImageError;

/// First and last timestamp of a sequence.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct TimeSpan {
    pub start: f64,
    pub end: f64,
    pub duration: f64,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DatasetInfo {
    pub kind: DatasetKind,
    pub path: PathBuf,
    pub frames: usize,
    /// From the intrinsics, else from the header of frame 0's image.
    pub resolution: Resolution,
    pub has_depth: bool,
    pub depth_scale: Option<f64>,
    pub intrinsics: Option<PinholeIntrinsics>,
    pub has_poses: bool,
    pub frames_with_pose: usize,
    /// True when timestamps are seconds; false when they are frame indices.
    pub has_timestamps: bool,
    pub time_span: TimeSpan,
}

/// Summarises `ds` without decoding pixels (only frame 0's header, when the dataset has no
/// intrinsics).
pub fn info(ds: &dyn Dataset) -> Result<DatasetInfo, DatasetError> {
    if ds.is_empty() {
        return Err(DatasetError::Empty {
            path: ds.root().to_owned(),
            why: "the dataset has no frames".into(),
        });
    }
    let intrinsics = ds.intrinsics();
    let resolution = match intrinsics {
        Some(k) => k.resolution(),
        None => {
            let path = ds.rgb_path(0);
            let io = |source| DatasetError::Image {
                index: 0,
                source: ImageError::Io {
                    path: path.to_owned(),
                    source,
                },
            };
            let (width, height) = ImageReader::open(path)
                .map_err(io)?
                .with_guessed_format()
                .map_err(io)?
                .into_dimensions()
                .map_err(|source| DatasetError::Image {
                    index: 0,
                    source: ImageError::Decode {
                        path: path.to_owned(),
                        source,
                    },
                })?;
            Resolution { width, height }
        }
    };
    let n = ds.len();
    let (mut start, mut end) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        let t = ds.timestamp(i);
        start = start.min(t);
        end = end.max(t);
    }
    Ok(DatasetInfo {
        kind: ds.kind(),
        path: ds.root().to_owned(),
        frames: n,
        resolution,
        has_depth: ds.has_depth(),
        depth_scale: ds.depth_scale(),
        intrinsics,
        has_poses: ds.has_poses(),
        frames_with_pose: (0..n)
            .filter(|&i| ds.reference_pose_cw(i).is_some())
            .count(),
        has_timestamps: ds.has_timestamps(),
        time_span: TimeSpan {
            start,
            end,
            duration: end - start,
        },
    })
}

impl std::fmt::Display for DatasetInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "dataset     {} ({})", self.path.display(), self.kind)?;
        writeln!(f, "frames      {}", self.frames)?;
        writeln!(f, "resolution  {}", self.resolution)?;
        match &self.intrinsics {
            Some(k) => writeln!(
                f,
                "intrinsics  fx={} fy={} cx={} cy={} ({}x{})",
                k.fx, k.fy, k.cx, k.cy, k.width, k.height
            )?,
            None => writeln!(f, "intrinsics  none")?,
        }
        match self.depth_scale.filter(|_| self.has_depth) {
            Some(s) => writeln!(f, "depth       yes ({s} units per metre)")?,
            None => writeln!(f, "depth       no")?,
        }
        if self.has_poses {
            writeln!(
                f,
                "poses       {} of {} frames have a reference pose",
                self.frames_with_pose, self.frames
            )?;
        } else {
            writeln!(f, "poses       none")?;
        }
        let t = &self.time_span;
        if self.has_timestamps {
            write!(
                f,
                "time        {:.6} .. {:.6} s ({:.3} s)",
                t.start, t.end, t.duration
            )
        } else {
            write!(f, "time        frame indices {} .. {}", t.start, t.end)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::test_util::*;
    use super::super::{open, OpenOptions};
    use super::*;

    #[test]
    fn info_of_an_image_folder() {
        let dir = tempfile::tempdir().unwrap();
        for i in 0..3 {
            write_rgb(&dir.path().join(format!("{i}.png")), 7, 5, 0);
        }
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        let inf = info(ds.as_ref()).unwrap();
        assert_eq!(inf.kind, DatasetKind::ImageFolder);
        assert_eq!(inf.frames, 3);
        assert_eq!(
            inf.resolution,
            Resolution {
                width: 7,
                height: 5
            }
        );
        assert!(!inf.has_depth && !inf.has_poses && inf.intrinsics.is_none());
        assert_eq!(inf.time_span.duration, 2.0);
        let text = inf.to_string();
        assert!(
            text.contains("7x5") && text.contains("frames      3"),
            "{text}"
        );
        let json = serde_json::to_value(&inf).unwrap();
        assert_eq!(json["kind"], "images");
        assert_eq!(json["resolution"]["width"], 7);

        // Frame 0 unreadable: the error names it.
        std::fs::write(dir.path().join("0.png"), b"junk").unwrap();
        let err = info(ds.as_ref()).unwrap_err().to_string();
        assert!(err.contains("0.png"), "{err}");
    }
}
