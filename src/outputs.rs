//! The files a run (`geogs run`, `replay`) or a session writes in its folder, named once: the
//! writers, the REST routes that serve them, recovery after a restart and the stored-map
//! loader all go through [`OutputDir`].

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use crate::slam::pipeline::Pipeline;
use crate::trajectory::{Trajectory, TrajectoryFormat};

/// A run's or a session's output folder and the name of everything in it.
#[derive(Clone, Debug)]
pub struct OutputDir(PathBuf);

impl OutputDir {
    /// Every frame's camera-to-world pose (TUM).
    pub const TRAJECTORY: &'static str = "trajectory.tum";
    /// The keyframes' poses (TUM).
    pub const KEYFRAMES: &'static str = "keyframes.tum";
    /// The map as a standard 3DGS binary PLY.
    pub const MAP: &'static str = "map.ply";
    /// The working camera the outputs were made with (JSON `PinholeIntrinsics`).
    pub const CAMERA: &'static str = "camera.json";
    /// The far field (`splat::far`) as an equirectangular panorama in the world frame
    /// (longitude atan2(x, z) across, polar angle from −y down), black where unseen: what an
    /// environment-map background (Blender's world texture, three.js' equirectangular
    /// background) takes; PLY viewers show the Gaussians only.
    pub const FAR_FIELD: &'static str = "far_field.png";
    /// The run's figures and configuration (`geogs run --json` prints the same).
    pub const METRICS: &'static str = "metrics.json";
    /// A session's MCAP log.
    pub const SESSION_LOG: &'static str = "session.mcap";
    /// Written when the shutdown deadline cut a session's optimisation short (JSON: the steps
    /// left undone); a restarted server lists the session as finishable.
    pub const FINISHABLE: &'static str = "finishable.json";

    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self(dir.into())
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn trajectory(&self) -> PathBuf {
        self.0.join(Self::TRAJECTORY)
    }

    pub fn keyframes(&self) -> PathBuf {
        self.0.join(Self::KEYFRAMES)
    }

    pub fn map(&self) -> PathBuf {
        self.0.join(Self::MAP)
    }

    pub fn camera(&self) -> PathBuf {
        self.0.join(Self::CAMERA)
    }

    pub fn far_field(&self) -> PathBuf {
        self.0.join(Self::FAR_FIELD)
    }

    pub fn metrics(&self) -> PathBuf {
        self.0.join(Self::METRICS)
    }

    pub fn session_log(&self) -> PathBuf {
        self.0.join(Self::SESSION_LOG)
    }

    pub fn finishable(&self) -> PathBuf {
        self.0.join(Self::FINISHABLE)
    }
}

/// Writes a pipeline's results into `out`: `trajectory.tum` (every frame), `keyframes.tum`
/// `map.ply` (3DGS layout), `far_field.png` (when the pipeline has one) and `camera.json` (the
/// working camera, which renders of the saved map need; a monocular run's is the prior's
/// estimate).
pub fn write_outputs(pipeline: &Pipeline, out: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let files = crate::outputs::OutputDir::new(out);
    let frames = pipeline.frames();
    let times: Vec<f64> = frames.iter().map(|f| f.timestamp).collect();
    let poses: Vec<_> = frames.iter().map(|f| f.t_cw).collect();
    Trajectory::from_poses_cw(times, &poses).write(&files.trajectory(), TrajectoryFormat::Tum)?;
    let kfs = pipeline.keyframe_poses();
    let kf_traj = Trajectory::from_poses_cw(
        kfs.iter().map(|k| k.1).collect(),
        &kfs.iter().map(|k| k.2).collect::<Vec<_>>(),
    );
    kf_traj.write(&files.keyframes(), TrajectoryFormat::Tum)?;
    crate::splat::ply::save_ply(&files.map(), &pipeline.map().read()?)?;
    let far_path = files.far_field();
    match pipeline.far_field() {
        Some(far) => far
            .snapshot()?
            .to_image()
            .save(&far_path)
            .with_context(|| format!("cannot write {}", far_path.display()))?,
        // An earlier run's panorama in a reused folder would be composited into this map.
        None if far_path.exists() => std::fs::remove_file(&far_path)
            .with_context(|| format!("cannot remove {}", far_path.display()))?,
        None => {}
    }
    std::fs::write(
        files.camera(),
        serde_json::to_string_pretty(pipeline.intrinsics())?,
    )?;
    Ok(())
}
