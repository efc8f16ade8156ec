//! Dataset readers: TUM RGB-D, Replica (NICE-SLAM layout), ICL-NUIM / Open3D layout, plain
//! image folders.
//!
//! [`open`] detects the layout (or takes [`OpenOptions::kind`]), builds an index of the sequence
//! (timestamps, file paths, reference poses) and returns a [`Dataset`]. Images are decoded only in
//! [`Dataset::frame`], so opening a long sequence is cheap and a missing image surfaces as an error
//! naming that file when (and only when) that frame is read.
//!
//! Conventions: depth in metres (0 = invalid), reference poses as `T_cw` (world→camera, the
//! pipeline's convention; the files store camera-to-world and are inverted on read), intrinsics in
//! the OpenCV pinhole model at the resolution of the decoded image.

mod folder;
mod icl;
mod info;
mod replica;
mod tum;
mod util;

use std::path::{Path, PathBuf};

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::image::{load_depth, load_rgb, DepthImage, ImageError};
use crate::trajectory::{Trajectory, TrajectoryError};

pub use info::{info, DatasetInfo, TimeSpan};
pub use util::natural_cmp;

/// One decoded frame of a sequence.
#[derive(Clone)]
pub struct Frame {
    /// Position in the opened dataset (after stride and limit), `0..len`.
    pub index: usize,
    /// Seconds for datasets with timestamps (TUM); otherwise the frame's index in the full
    /// sequence (so a stride keeps time proportional).
    pub timestamp: f64,
    pub rgb: ::image::RgbImage,
    /// Depth in metres, 0 where invalid; same resolution as `rgb`.
    pub depth: Option<DepthImage>,
    /// The dataset's intrinsics at the resolution of `rgb` (rescaled if the stored images were
    /// resized relative to the calibration).
    pub intrinsics: Option<PinholeIntrinsics>,
    /// Reference (ground-truth or a reference system's) pose, world→camera.
    pub reference_pose_cw: Option<Se3>,
}

impl std::fmt::Debug for Frame {
    /// Summarises the images instead of printing every pixel.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame")
            .field("index", &self.index)
            .field("timestamp", &self.timestamp)
            .field(
                "rgb",
                &format_args!("{}x{} RGB", self.rgb.width(), self.rgb.height()),
            )
            .field(
                "depth",
                &self
                    .depth
                    .as_ref()
                    .map(|d| format!("{}x{} depth", d.width, d.height)),
            )
            .field("intrinsics", &self.intrinsics)
            .field("reference_pose_cw", &self.reference_pose_cw)
            .finish()
    }
}

/// The layouts understood by [`open`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize)]
pub enum DatasetKind {
    /// TUM RGB-D: `rgb.txt`, optional `depth.txt`, `groundtruth*.txt`.
    #[serde(rename = "tum")]
    Tum,
    /// Replica as rendered by NICE-SLAM: `results/frame*.jpg`, `results/depth*.png`, `traj.txt`.
    #[serde(rename = "replica")]
    Replica,
    /// ICL-NUIM in Open3D's layout (`image/`, `depth/`, camera json, `.log`) or slambook's
    /// (`color/`, `depth/`, `pose.txt`).
    #[serde(rename = "icl")]
    Icl,
    /// A folder of images, no depth, poses or intrinsics.
    #[value(name = "images")]
    #[serde(rename = "images")]
    ImageFolder,
}

impl DatasetKind {
    pub const ALL: [DatasetKind; 4] = [Self::Tum, Self::Replica, Self::Icl, Self::ImageFolder];

    pub fn name(self) -> &'static str {
        match self {
            Self::Tum => "tum",
            Self::Replica => "replica",
            Self::Icl => "icl",
            Self::ImageFolder => "images",
        }
    }
}

impl std::fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DatasetKind {
    type Err = DatasetError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "tum" | "tum-rgbd" | "tum_rgbd" => Ok(Self::Tum),
            "replica" => Ok(Self::Replica),
            "icl" | "icl-nuim" | "icl_nuim" | "open3d" => Ok(Self::Icl),
            "images" | "image" | "image-folder" | "image_folder" | "folder" => {
                Ok(Self::ImageFolder)
            }
            _ => Err(DatasetError::UnknownKind(s.to_owned())),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{what} not found: {path}")]
    NotFound { what: &'static str, path: PathBuf },
    #[error("cannot read {path}: {source}")]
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
    #[error("cannot parse {path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error("frame {index}: {source}")]
    Image { index: usize, source: ImageError },
    #[error("frame {index}: image {path} has no pixels")]
    EmptyImage { index: usize, path: PathBuf },
    #[error("frame {index}: depth {depth} is {depth_size}, colour {rgb} is {rgb_size}")]
    SizeMismatch {
        index: usize,
        rgb: PathBuf,
        rgb_size: String,
        depth: PathBuf,
        depth_size: String,
    },
    #[error("no frames in {path}: {why}")]
    Empty { path: PathBuf, why: String },
    #[error(
        "cannot tell the dataset layout of {0}: expected rgb.txt (TUM), results/ + traj.txt \
         (Replica), image/ or color/ with depth/ (ICL / Open3D), or image files (.png .jpg .jpeg .ppm)"
    )]
    Unrecognized(PathBuf),
    #[error(
        "no pose in {path} within {max_dt} s of a frame (the frames' timestamps {frames}, the \
         file's {file})"
    )]
    NoMatchingPoses {
        path: PathBuf,
        max_dt: f64,
        frames: String,
        file: String,
    },
    #[error("frame index {index} out of range (dataset has {len} frames)")]
    OutOfRange { index: usize, len: usize },
    #[error("unknown dataset kind '{0}' (expected tum, replica, icl or images)")]
    UnknownKind(String),
    #[error("invalid option: {0}")]
    InvalidOption(String),
}

impl DatasetError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        if source.kind() == std::io::ErrorKind::NotFound {
            Self::NotFound {
                what: "file",
                path: path.to_owned(),
            }
        } else {
            Self::Io {
                path: path.to_owned(),
                source,
            }
        }
    }
}

/// A sequence of frames read from disk. Implementations index the sequence when opened and
/// decode images lazily in [`Dataset::frame`].
pub trait Dataset: Send {
    fn kind(&self) -> DatasetKind;
    /// The folder the dataset was opened from.
    fn root(&self) -> &Path;
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Decodes frame `i` (colour, depth if any) and attaches intrinsics and the reference pose.
    fn frame(&self, i: usize) -> Result<Frame, DatasetError>;
    /// Timestamp of frame `i` without decoding it. Panics if `i >= len()`.
    fn timestamp(&self, i: usize) -> f64;
    /// True when timestamps are seconds from the data; false when they are frame indices.
    fn has_timestamps(&self) -> bool;
    /// Frame `i`'s index in the full sequence (before stride and limit; for TUM, among the
    /// colour frames that have a depth match): the dataset's own frame number, by which
    /// outputs name frames. Panics if `i >= len()`.
    fn source_index(&self, i: usize) -> usize {
        assert!(i < self.len(), "frame {i} of {}", self.len());
        i
    }
    /// Calibrated intrinsics at the calibration's resolution, if the dataset has them.
    fn intrinsics(&self) -> Option<PinholeIntrinsics>;
    fn has_depth(&self) -> bool;
    /// Raw depth units per metre (TUM 5000, Replica 6553.5, Open3D 1000), if depth is present.
    fn depth_scale(&self) -> Option<f64>;
    /// True when at least one frame has a reference pose.
    fn has_poses(&self) -> bool;
    /// Reference pose `T_cw` of frame `i` without decoding it. Panics if `i >= len()`.
    fn reference_pose_cw(&self, i: usize) -> Option<Se3>;
    /// Path of frame `i`'s colour image (e.g. to stream the encoded file). Panics if `i >= len()`.
    fn rgb_path(&self, i: usize) -> &Path;
    /// Path of frame `i`'s depth image. Panics if `i >= len()`.
    fn depth_path(&self, i: usize) -> Option<&Path>;
}

impl dyn Dataset + '_ {
    /// Decodes the frames in order.
    pub fn frames(&self) -> impl Iterator<Item = Result<Frame, DatasetError>> + '_ {
        (0..self.len()).map(move |i| self.frame(i))
    }

    /// Frames with a reference pose as a trajectory (camera-to-world, as trajectory files store
    /// it), timestamped like the frames; the reference for evaluation.
    pub fn reference_trajectory(&self) -> Trajectory {
        let (ts, poses): (Vec<f64>, Vec<Se3>) = (0..self.len())
            .filter_map(|i| self.reference_pose_cw(i).map(|p| (self.timestamp(i), p)))
            .unzip();
        let mut traj = Trajectory::from_poses_cw(ts, &poses);
        traj.has_timestamps = self.has_timestamps();
        traj
    }
}

/// Options for [`open`].
#[derive(Clone, Debug, PartialEq)]
pub struct OpenOptions {
    /// Keep every `stride`-th frame (≥ 1), applied before `limit`.
    pub stride: usize,
    /// Keep at most this many frames (after the stride).
    pub limit: Option<usize>,
    /// Layout to read; `None` detects it.
    pub kind: Option<DatasetKind>,
    /// Largest timestamp difference, in seconds, for associating colour with depth and
    /// reference poses (TUM). 0.02 s is TUM `associate.py`'s default.
    pub assoc_tolerance: f64,
    /// Overrides the dataset's depth scale (raw units per metre).
    pub depth_scale: Option<f64>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            stride: 1,
            limit: None,
            kind: None,
            assoc_tolerance: 0.02,
            depth_scale: None,
        }
    }
}

/// Index entry of one frame: where its files are and what is known without decoding.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEntry {
    pub timestamp: f64,
    pub rgb: PathBuf,
    pub depth: Option<PathBuf>,
    pub pose_cw: Option<Se3>,
}

/// The one [`Dataset`] implementation: an index of entries plus per-sequence metadata. Each
/// reader only builds the entries.
#[derive(Clone, Debug)]
pub struct SequenceDataset {
    kind: DatasetKind,
    root: PathBuf,
    entries: Vec<FrameEntry>,
    /// `entries[i]`'s position in the full sequence.
    source: Vec<usize>,
    depth_scale: f64,
    intrinsics: Option<PinholeIntrinsics>,
    has_timestamps: bool,
}

impl SequenceDataset {
    pub fn new(
        kind: DatasetKind,
        root: PathBuf,
        entries: Vec<FrameEntry>,
        depth_scale: f64,
        intrinsics: Option<PinholeIntrinsics>,
        has_timestamps: bool,
    ) -> Self {
        Self {
            kind,
            root,
            source: (0..entries.len()).collect(),
            entries,
            depth_scale,
            intrinsics,
            has_timestamps,
        }
    }

    pub fn entries(&self) -> &[FrameEntry] {
        &self.entries
    }

    /// Keeps every `stride`-th entry, then at most `limit`.
    pub fn subsample(&mut self, stride: usize, limit: Option<usize>) {
        let stride = stride.max(1);
        let limit = limit.unwrap_or(usize::MAX);
        let entries = std::mem::take(&mut self.entries);
        self.entries = entries.into_iter().step_by(stride).take(limit).collect();
        let source = std::mem::take(&mut self.source);
        self.source = source.into_iter().step_by(stride).take(limit).collect();
    }

    /// Replaces every frame's reference pose by the pose of `reference` nearest its timestamp
    /// within `max_dt` (none when there is none): evaluation and the reference prior against
    /// a better trajectory than the one the dataset ships (e.g. ICL-NUIM's as Open3D estimated
    /// it). Returns how many frames got a pose; none is an error that names `path`.
    pub fn set_reference(
        &mut self,
        reference: &Trajectory,
        max_dt: f64,
        path: &Path,
    ) -> Result<usize, DatasetError> {
        let poses: Vec<Option<Se3>> = self
            .entries
            .iter()
            .map(|e| {
                reference
                    .nearest(e.timestamp, max_dt)
                    .map(|j| reference.pose_cw(j))
            })
            .collect();
        let matched = poses.iter().filter(|p| p.is_some()).count();
        if matched == 0 {
            let span = |t: &mut dyn Iterator<Item = f64>| {
                let (lo, hi) = t.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                    (lo.min(x), hi.max(x))
                });
                format!("{lo} .. {hi}")
            };
            return Err(DatasetError::NoMatchingPoses {
                path: path.to_owned(),
                max_dt,
                frames: span(&mut self.entries.iter().map(|e| e.timestamp)),
                file: span(&mut reference.timestamps.iter().copied()),
            });
        }
        for (e, p) in self.entries.iter_mut().zip(poses) {
            e.pose_cw = p;
        }
        Ok(matched)
    }

    fn entry(&self, i: usize) -> Result<&FrameEntry, DatasetError> {
        self.entries.get(i).ok_or(DatasetError::OutOfRange {
            index: i,
            len: self.entries.len(),
        })
    }
}

impl Dataset for SequenceDataset {
    fn kind(&self) -> DatasetKind {
        self.kind
    }

    fn root(&self) -> &Path {
        &self.root
    }

    fn len(&self) -> usize {
        self.entries.len()
    }

    fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
        let e = self.entry(i)?;
        let image_err = |source: ImageError, path: &Path| match source {
            ImageError::Empty => DatasetError::EmptyImage {
                index: i,
                path: path.to_owned(),
            },
            source => DatasetError::Image { index: i, source },
        };
        let rgb = load_rgb(&e.rgb).map_err(|s| image_err(s, &e.rgb))?;
        let depth = match &e.depth {
            Some(p) => {
                let d = load_depth(p, self.depth_scale).map_err(|s| image_err(s, p))?;
                if (d.width, d.height) != rgb.dimensions() {
                    return Err(DatasetError::SizeMismatch {
                        index: i,
                        rgb: e.rgb.clone(),
                        rgb_size: format!("{}x{}", rgb.width(), rgb.height()),
                        depth: p.clone(),
                        depth_size: format!("{}x{}", d.width, d.height),
                    });
                }
                Some(d)
            }
            None => None,
        };
        let intrinsics = self.intrinsics.map(|k| {
            if (k.width, k.height) == rgb.dimensions() {
                k
            } else {
                k.scaled_to(rgb.width(), rgb.height())
            }
        });
        Ok(Frame {
            index: i,
            timestamp: e.timestamp,
            rgb,
            depth,
            intrinsics,
            reference_pose_cw: e.pose_cw,
        })
    }

    fn timestamp(&self, i: usize) -> f64 {
        self.entries[i].timestamp
    }

    fn has_timestamps(&self) -> bool {
        self.has_timestamps
    }

    fn source_index(&self, i: usize) -> usize {
        self.source[i]
    }

    fn intrinsics(&self) -> Option<PinholeIntrinsics> {
        self.intrinsics
    }

    fn has_depth(&self) -> bool {
        self.entries.iter().any(|e| e.depth.is_some())
    }

    fn depth_scale(&self) -> Option<f64> {
        self.has_depth().then_some(self.depth_scale)
    }

    fn has_poses(&self) -> bool {
        self.entries.iter().any(|e| e.pose_cw.is_some())
    }

    fn reference_pose_cw(&self, i: usize) -> Option<Se3> {
        self.entries[i].pose_cw
    }

    fn rgb_path(&self, i: usize) -> &Path {
        &self.entries[i].rgb
    }

    fn depth_path(&self, i: usize) -> Option<&Path> {
        self.entries[i].depth.as_deref()
    }
}

/// Detects the layout of the folder at `path` (see [`open`]).
pub fn detect(path: &Path) -> Result<DatasetKind, DatasetError> {
    if !path.exists() {
        return Err(DatasetError::NotFound {
            what: "dataset folder",
            path: path.to_owned(),
        });
    }
    if !path.is_dir() {
        return Err(DatasetError::Invalid {
            path: path.to_owned(),
            msg: "not a folder (give the folder holding the sequence)".into(),
        });
    }
    if path.join("rgb.txt").is_file() {
        return Ok(DatasetKind::Tum);
    }
    if path.join("results").is_dir() && path.join("traj.txt").is_file() {
        return Ok(DatasetKind::Replica);
    }
    if (path.join("image").is_dir() || path.join("color").is_dir()) && path.join("depth").is_dir() {
        return Ok(DatasetKind::Icl);
    }
    if !util::list_images(path)?.is_empty() {
        return Ok(DatasetKind::ImageFolder);
    }
    Err(DatasetError::Unrecognized(path.to_owned()))
}

/// Opens the dataset at `path`: detects its layout (unless `opts.kind` names one), indexes it,
/// then keeps every `opts.stride`-th frame and at most `opts.limit` of them.
///
/// Detection order: `rgb.txt` → TUM; `results/` and `traj.txt` → Replica; `image/` or `color/`
/// with `depth/` → ICL / Open3D; image files → image folder.
pub fn open(path: &Path, opts: &OpenOptions) -> Result<Box<dyn Dataset>, DatasetError> {
    Ok(Box::new(open_sequence(path, opts)?))
}

/// [`open`], returning the concrete type.
pub fn open_sequence(path: &Path, opts: &OpenOptions) -> Result<SequenceDataset, DatasetError> {
    if opts.stride == 0 {
        return Err(DatasetError::InvalidOption(
            "stride must be at least 1".into(),
        ));
    }
    if opts.limit == Some(0) {
        return Err(DatasetError::InvalidOption(
            "limit must be at least 1".into(),
        ));
    }
    if opts.assoc_tolerance.is_nan() || opts.assoc_tolerance < 0.0 {
        return Err(DatasetError::InvalidOption(format!(
            "association tolerance must be ≥ 0 s, got {}",
            opts.assoc_tolerance
        )));
    }
    if let Some(s) = opts.depth_scale {
        if !(s.is_finite() && s > 0.0) {
            return Err(DatasetError::InvalidOption(format!(
                "depth scale must be positive, got {s}"
            )));
        }
    }
    let kind = match opts.kind {
        Some(k) => {
            if !path.is_dir() {
                return Err(DatasetError::NotFound {
                    what: "dataset folder",
                    path: path.to_owned(),
                });
            }
            k
        }
        None => detect(path)?,
    };
    let mut ds = match kind {
        DatasetKind::Tum => tum::read(path, opts)?,
        DatasetKind::Replica => replica::read(path, opts)?,
        DatasetKind::Icl => icl::read(path, opts)?,
        DatasetKind::ImageFolder => folder::read(path)?,
    };
    if ds.entries.is_empty() {
        return Err(DatasetError::Empty {
            path: path.to_owned(),
            why: format!("the {kind} index lists no frames"),
        });
    }
    ds.subsample(opts.stride, opts.limit);
    Ok(ds)
}

#[cfg(test)]
pub(crate) mod test_util {
    use std::path::Path;

    use ::image::{ImageBuffer, Luma, Rgb, RgbImage};

    /// Writes a small RGB image whose pixels encode `seed`.
    pub fn write_rgb(path: &Path, w: u32, h: u32, seed: u8) {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).unwrap();
        }
        let img = RgbImage::from_fn(w, h, |x, y| Rgb([seed, x as u8, y as u8]));
        img.save(path).unwrap();
    }

    /// Writes a 16-bit depth PNG filled with `raw`.
    pub fn write_depth(path: &Path, w: u32, h: u32, raw: u16) {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).unwrap();
        }
        let img = ImageBuffer::<Luma<u16>, _>::from_pixel(w, h, Luma([raw]));
        img.save(path).unwrap();
    }

    pub fn write(path: &Path, text: &str) {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).unwrap();
        }
        std::fs::write(path, text).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::test_util::*;
    use super::*;

    #[test]
    fn kind_names_round_trip() {
        for k in DatasetKind::ALL {
            assert_eq!(k.to_string().parse::<DatasetKind>().unwrap(), k);
            let v = <DatasetKind as clap::ValueEnum>::to_possible_value(&k).unwrap();
            assert_eq!(v.get_name(), k.name());
            assert_eq!(serde_json::to_string(&k).unwrap(), format!("\"{k}\""));
        }
        assert_eq!(
            "image-folder".parse::<DatasetKind>().unwrap(),
            DatasetKind::ImageFolder
        );
        let err = "kitti".parse::<DatasetKind>().unwrap_err().to_string();
        assert!(err.contains("kitti"), "{err}");
    }

    #[test]
    fn a_reference_file_replaces_the_poses_by_timestamp() {
        let dir = tempfile::tempdir().unwrap();
        for i in 0..6 {
            write_rgb(&dir.path().join(format!("{i}.png")), 4, 3, i as u8);
        }
        let opts = OpenOptions {
            stride: 2,
            ..Default::default()
        };
        let mut ds = open_sequence(dir.path(), &opts).unwrap();
        assert!(!ds.has_poses());
        // Poses for frames 0..=3 only (timestamps are frame indices here): frames 0 and 2 of
        // the strided 0, 2, 4 match, 4 does not.
        let text: String = (0..4)
            .map(|i| format!("{i} {}.5 0 0 0 0 0 1\n", i))
            .collect();
        let traj = Trajectory::parse(&text, crate::trajectory::TrajectoryFormat::Tum).unwrap();
        let path = dir.path().join("better.tum");
        assert_eq!(ds.set_reference(&traj, 0.02, &path).unwrap(), 2);
        // Camera centre x = i + 0.5, so T_cw's translation is its negative.
        let x = |ds: &SequenceDataset, i: usize| ds.reference_pose_cw(i).map(|p| p.translation.x);
        assert_eq!(
            (x(&ds, 0), x(&ds, 1), x(&ds, 2)),
            (Some(-0.5), Some(-2.5), None)
        );
        assert!(ds.frame(1).unwrap().reference_pose_cw.is_some());
        // A file for other timestamps is an error that names it and both spans.
        let late = Trajectory::parse(
            "100 0 0 0 0 0 0 1\n",
            crate::trajectory::TrajectoryFormat::Tum,
        )
        .unwrap();
        let err = ds
            .set_reference(&late, 0.02, &path)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("better.tum") && err.contains("0 .. 4") && err.contains("100 .. 100"),
            "{err}"
        );
        assert_eq!(
            x(&ds, 0),
            Some(-0.5),
            "a failed replacement keeps the poses"
        );
    }

    #[test]
    fn stride_then_limit() {
        let dir = tempfile::tempdir().unwrap();
        for i in 0..10 {
            write_rgb(&dir.path().join(format!("{i}.png")), 4, 3, i as u8);
        }
        let all = open(dir.path(), &OpenOptions::default()).unwrap();
        assert_eq!(all.kind(), DatasetKind::ImageFolder);
        assert_eq!(all.len(), 10);
        let opts = OpenOptions {
            stride: 3,
            limit: Some(3),
            ..Default::default()
        };
        let ds = open(dir.path(), &opts).unwrap();
        // Stride first (0, 3, 6, 9), then the limit (0, 3, 6).
        assert_eq!(ds.len(), 3);
        let ts: Vec<f64> = (0..ds.len()).map(|i| ds.timestamp(i)).collect();
        assert_eq!(ts, vec![0.0, 3.0, 6.0]);
        let source: Vec<usize> = (0..ds.len()).map(|i| ds.source_index(i)).collect();
        assert_eq!(source, [0, 3, 6]);
        let f = ds.frame(2).unwrap();
        assert_eq!(f.index, 2);
        assert_eq!(f.rgb.get_pixel(0, 0).0[0], 6);
        assert!(f.depth.is_none() && f.intrinsics.is_none() && f.reference_pose_cw.is_none());
        assert!(ds.rgb_path(1).ends_with("3.png"));
        let err = ds.frame(3).unwrap_err();
        assert!(matches!(err, DatasetError::OutOfRange { index: 3, len: 3 }));
        assert_eq!(ds.frames().count(), 3);
        assert!(format!("{f:?}").contains("4x3 RGB"));

        let bad = OpenOptions {
            stride: 0,
            ..Default::default()
        };
        assert!(matches!(
            open(dir.path(), &bad),
            Err(DatasetError::InvalidOption(_))
        ));
        let bad = OpenOptions {
            limit: Some(0),
            ..Default::default()
        };
        assert!(matches!(
            open(dir.path(), &bad),
            Err(DatasetError::InvalidOption(_))
        ));
    }

    #[test]
    fn detection_and_errors_name_paths() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope");
        let err = open(&missing, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("nope"), "{err}");

        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        write(&empty.join("notes.txt"), "hello");
        let err = open(&empty, &OpenOptions::default()).err().unwrap();
        assert!(matches!(err, DatasetError::Unrecognized(_)));
        assert!(err.to_string().contains("empty"), "{err}");

        // Forcing a kind on the wrong folder names the file it needed.
        let opts = OpenOptions {
            kind: Some(DatasetKind::Tum),
            ..Default::default()
        };
        let err = open(&empty, &opts).err().unwrap().to_string();
        assert!(err.contains("rgb.txt"), "{err}");
        let opts = OpenOptions {
            kind: Some(DatasetKind::ImageFolder),
            ..Default::default()
        };
        let err = open(&empty, &opts).err().unwrap().to_string();
        assert!(err.contains("no frames") && err.contains("empty"), "{err}");
    }

    #[test]
    fn corrupt_and_missing_images_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        write_rgb(&dir.path().join("a1.png"), 4, 3, 0);
        write(&dir.path().join("a2.png"), "definitely not a png");
        let ds = open(dir.path(), &OpenOptions::default()).unwrap();
        assert_eq!(ds.len(), 2);
        ds.frame(0).unwrap();
        let err = ds.frame(1).unwrap_err().to_string();
        assert!(err.contains("a2.png") && err.contains("frame 1"), "{err}");
        std::fs::remove_file(dir.path().join("a1.png")).unwrap();
        let err = ds.frame(0).unwrap_err().to_string();
        assert!(err.contains("a1.png"), "{err}");
    }

    #[test]
    fn reference_trajectory_keeps_posed_frames() {
        let pose = Se3::exp([0.1, 0.2, 0.3, 0.0, 0.1, 0.0]);
        let e = |t: f64, p: Option<Se3>| FrameEntry {
            timestamp: t,
            rgb: PathBuf::from(format!("{t}.png")),
            depth: None,
            pose_cw: p,
        };
        let ds = SequenceDataset::new(
            DatasetKind::Tum,
            PathBuf::from("/x"),
            vec![
                e(1.0, Some(pose)),
                e(2.0, None),
                e(3.0, Some(Se3::IDENTITY)),
            ],
            5000.0,
            None,
            true,
        );
        let ds: &dyn Dataset = &ds;
        let t = ds.reference_trajectory();
        assert_eq!(t.timestamps, vec![1.0, 3.0]);
        let back = t.pose_cw(0);
        assert!((back.translation - pose.translation).length() < 1e-12);
        assert!(ds.depth_scale().is_none());
    }
}
