//! Rendering a map for users: colour and depth from any pose and camera, from a live
//! pipeline or from a session's saved outputs (`map.ply`, `camera.json`, `keyframes.tum`).
//! Renders are in the map's own colours unless a keyframe's learned exposure is asked for
//! (`render_view_exposed`, evaluation of training views).

use std::path::Path;
use std::sync::Arc;

use ::image::RgbImage;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{GpuContext, GpuError};
use crate::outputs::OutputDir;
use crate::splat::exposure::Exposure;
use crate::splat::far::FarField;
use crate::splat::map::GaussianMap;
use crate::splat::ply::{read_ply, PlyError};
use crate::splat::raster::{Camera, Rasterizer};
use crate::trajectory::{Trajectory, TrajectoryFormat};

/// A rendered view: colour clamped to 8 bits and expected depth in metres (0 where the map's
/// opacity is 0.5 or less: nothing there to speak of).
#[derive(Clone, Debug)]
pub struct RenderedView {
    pub rgb: RgbImage,
    pub depth: Vec<f32>,
}

/// One forward pass of `raster` over `map` (with `backdrop` behind it: the far field's view
/// from `camera`, if any) from `camera`, read back.
pub fn render_view(
    raster: &Rasterizer,
    map: &GaussianMap,
    backdrop: Option<wgpu::Buffer>,
    camera: &Camera,
) -> Result<RenderedView, GpuError> {
    render_view_exposed(raster, map, backdrop, camera, &Exposure::default())
}

/// As [`render_view`], the colour corrected by `exposure` before it is clamped (as the loss
/// saw the view's render in training).
pub fn render_view_exposed(
    raster: &Rasterizer,
    map: &GaussianMap,
    backdrop: Option<wgpu::Buffer>,
    camera: &Camera,
    exposure: &Exposure,
) -> Result<RenderedView, GpuError> {
    let (w, h) = (camera.width(), camera.height());
    let hw = (w * h) as usize;
    let planes = raster
        .forward_over(map, camera, backdrop.as_ref())?
        .read(raster.context())?;
    let identity = exposure.is_identity();
    let rgb = RgbImage::from_fn(w, h, |x, y| {
        let p = (y * w + x) as usize;
        let c: [f32; 3] = std::array::from_fn(|c| planes[c * hw + p]);
        let c = if identity { c } else { exposure.apply(c) };
        ::image::Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
    });
    let depth = expected_depth(&planes, hw);
    Ok(RenderedView { rgb, depth })
}

/// Expected depth per pixel from a forward pass's planes (r, g, b, depth·α, α): 0 where the
/// opacity is 0.5 or less (no surface to speak of).
pub(crate) fn expected_depth(planes: &[f32], hw: usize) -> Vec<f32> {
    (0..hw)
        .map(|p| {
            let a = planes[4 * hw + p];
            if a > 0.5 {
                planes[3 * hw + p] / a
            } else {
                0.0
            }
        })
        .collect()
}

#[derive(Debug, thiserror::Error)]
pub enum StoredMapError {
    #[error("{0} is missing: the session has not written its outputs")]
    Missing(String),
    #[error("cannot read {0}: {1}")]
    Read(String, String),
    #[error(transparent)]
    Ply(#[from] PlyError),
    #[error(transparent)]
    Gpu(#[from] GpuError),
}

/// A finished session's map loaded back from its folder for rendering.
pub struct StoredMap {
    map: GaussianMap,
    raster: Rasterizer,
    /// The working camera of the run.
    pub camera: PinholeIntrinsics,
    /// Keyframe poses (world→camera), in keyframe order.
    pub keyframes: Vec<Se3>,
    /// The far field, when the session wrote one.
    pub far_field: Option<FarField>,
}

impl StoredMap {
    /// Loads `map.ply`, `camera.json` and `keyframes.tum` from `dir`, and `far_field.png`
    /// when it is there.
    pub fn load(ctx: Arc<GpuContext>, dir: &Path) -> Result<Self, StoredMapError> {
        let out = OutputDir::new(dir);
        let open = |name: &str| {
            let p = dir.join(name);
            std::fs::File::open(&p).map_err(|e| match e.kind() {
                std::io::ErrorKind::NotFound => StoredMapError::Missing(name.into()),
                _ => StoredMapError::Read(name.into(), e.to_string()),
            })
        };
        let camera: PinholeIntrinsics =
            serde_json::from_reader(std::io::BufReader::new(open(OutputDir::CAMERA)?))
                .map_err(|e| StoredMapError::Read(OutputDir::CAMERA.into(), e.to_string()))?;
        open(OutputDir::KEYFRAMES)?;
        let kfs = Trajectory::read(&out.keyframes(), TrajectoryFormat::Tum)
            .map_err(|e| StoredMapError::Read(OutputDir::KEYFRAMES.into(), e.to_string()))?;
        let keyframes = (0..kfs.len()).map(|i| kfs.pose_cw(i)).collect();
        let gaussians = read_ply(std::io::BufReader::new(open(OutputDir::MAP)?))?;
        let mut map = GaussianMap::new(ctx.clone(), gaussians.len().max(1) as u32);
        map.add(&gaussians, 0);
        let far_path = out.far_field();
        let far_field = if far_path.exists() {
            let img = ::image::open(&far_path)
                .map_err(|e| StoredMapError::Read(OutputDir::FAR_FIELD.into(), e.to_string()))?;
            Some(
                FarField::from_image(&img.to_rgb8(), 0.0)
                    .map_err(|e| StoredMapError::Read(OutputDir::FAR_FIELD.into(), e))?,
            )
        } else {
            None
        };
        Ok(Self {
            map,
            raster: Rasterizer::new(ctx),
            camera,
            keyframes,
            far_field,
        })
    }

    pub fn render(
        &self,
        t_cw: Se3,
        intrinsics: PinholeIntrinsics,
    ) -> Result<RenderedView, GpuError> {
        let camera = Camera {
            t_cw,
            intrinsics,
            background: [0.0; 3],
        };
        let backdrop = self
            .far_field
            .as_ref()
            .map(|f| f.backdrop(self.raster.context(), &camera));
        render_view(&self.raster, &self.map, backdrop, &camera)
    }
}
