//! The files a run (`geogs run`, `replay`) or a session writes in its folder, named once: the
//! writers, the REST routes that serve them, recovery after a restart and the stored-map
//! loader all go through [`OutputDir`].

use std::path::{Path, PathBuf};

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
