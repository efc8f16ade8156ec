//! Pinhole camera (OpenCV convention: x right, y down, z forward; pixel centres at +0.5).

use glam::{DMat3, DVec2, DVec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Resolution {
    pub width: u32,
    pub height: u32,
}

impl std::fmt::Display for Resolution {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// Intrinsics of an undistorted pinhole camera at a given resolution. Image coordinates are
/// continuous with pixel (i, j) covering [i, i+1)×[j, j+1), so its centre is (i+0.5, j+0.5)
/// (DESIGN.md; the convention of 3DGS and gsplat). The image spans [0, W]×[0, H].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PinholeIntrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeIntrinsics {
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Self {
        Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        }
    }

    /// Intrinsics published in the OpenCV convention, with pixel centres at integer
    /// coordinates (calibration tools, ICL-NUIM/Open3D, TUM and Replica files): the principal
    /// point moves by +0.5 into this library's continuous convention. Every reader of a
    /// camera file goes through here, so a prior or render at reference poses is not half a
    /// pixel off.
    pub fn from_opencv(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Self {
        Self::new(fx, fy, cx + 0.5, cy + 0.5, width, height)
    }

    /// The principal point in the OpenCV convention (the inverse of [`Self::from_opencv`]).
    pub fn opencv_principal_point(&self) -> (f64, f64) {
        (self.cx - 0.5, self.cy - 0.5)
    }

    pub fn resolution(&self) -> Resolution {
        Resolution {
            width: self.width,
            height: self.height,
        }
    }

    pub fn k(&self) -> DMat3 {
        DMat3::from_cols(
            DVec3::new(self.fx, 0.0, 0.0),
            DVec3::new(0.0, self.fy, 0.0),
            DVec3::new(self.cx, self.cy, 1.0),
        )
    }

    /// Projects a camera-frame point; `None` behind or on the camera plane.
    pub fn project(&self, p_c: DVec3) -> Option<DVec2> {
        if !(p_c.z > 0.0) {
            return None;
        }
        Some(DVec2::new(
            self.fx * p_c.x / p_c.z + self.cx,
            self.fy * p_c.y / p_c.z + self.cy,
        ))
    }

    /// The camera-frame point at `depth` (z, not range) on the ray through image point `uv`
    /// (pixel (i, j) is `uv = (i + 0.5, j + 0.5)`).
    pub fn unproject(&self, uv: DVec2, depth: f64) -> DVec3 {
        DVec3::new(
            (uv.x - self.cx) / self.fx * depth,
            (uv.y - self.cy) / self.fy * depth,
            depth,
        )
    }

    /// The same camera at another resolution: image edges [0, W] scale, so every coordinate,
    /// focal lengths and principal point alike, is multiplied by the same factor.
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            width,
            height,
        }
    }

    /// Horizontal and vertical field of view in radians.
    pub fn fov(&self) -> (f64, f64) {
        (
            2.0 * (self.width as f64 / (2.0 * self.fx)).atan(),
            2.0 * (self.height as f64 / (2.0 * self.fy)).atan(),
        )
    }

    /// Parses `fx,fy,cx,cy`, the CLI's `--intrinsics` form, in the OpenCV convention (as a
    /// calibration gives it).
    pub fn parse_fxfycxcy(s: &str, width: u32, height: u32) -> Result<Self, String> {
        let v: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("intrinsics '{s}': {e}"))?;
        if v.len() != 4 || v.iter().any(|x| !x.is_finite()) || v[0] <= 0.0 || v[1] <= 0.0 {
            return Err(format!(
                "intrinsics '{s}': expected fx,fy,cx,cy with positive finite focal lengths"
            ));
        }
        Ok(Self::from_opencv(v[0], v[1], v[2], v[3], width, height))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_unproject_round_trip() {
        let k = PinholeIntrinsics::new(525.0, 525.0, 319.5, 239.5, 640, 480);
        let p = DVec3::new(0.3, -0.2, 2.5);
        let uv = k.project(p).unwrap();
        assert!((k.unproject(uv, 2.5) - p).length() < 1e-12);
        assert!(k.project(DVec3::new(0.0, 0.0, 0.0)).is_none());
        assert!(k.project(DVec3::new(0.0, 0.0, -1.0)).is_none());
        assert!(k.project(DVec3::new(0.0, 0.0, f64::NAN)).is_none());
        // The optical axis hits the principal point; x right, y down.
        let c = k.project(DVec3::new(0.0, 0.0, 1.0)).unwrap();
        assert_eq!(c, DVec2::new(319.5, 239.5));
        assert!(k.project(DVec3::new(0.1, 0.1, 1.0)).unwrap().cmpgt(c).all());
    }

    #[test]
    fn scaling_keeps_image_edges_and_centre() {
        let k = PinholeIntrinsics::new(525.0, 525.0, 319.5, 239.5, 640, 480);
        let h = k.scaled_to(320, 240);
        assert_eq!((h.fx, h.cx, h.cy), (262.5, 159.75, 119.75));
        // The right image edge (u = W) stays the edge; the centre of the top-left 2×2 block,
        // (1, 1), becomes the centre of the top-left pixel of the half-size image, (0.5, 0.5).
        let p = k.unproject(DVec2::new(640.0, 10.0), 3.0);
        assert!((h.project(p).unwrap().x - 320.0).abs() < 1e-12);
        let q = k.unproject(DVec2::new(1.0, 1.0), 2.0);
        assert!((h.project(q).unwrap() - DVec2::new(0.5, 0.5)).length() < 1e-12);
        let back = h.scaled_to(640, 480);
        assert!((back.cx - k.cx).abs() < 1e-12 && (back.fy - k.fy).abs() < 1e-12);
    }

    /// OpenCV puts pixel centres at integers: a point on the optical axis of a camera with
    /// OpenCV cx = 319.5 on a 640-wide image lands on the image centre, 320 here.
    #[test]
    fn opencv_principal_points_move_half_a_pixel() {
        let k = PinholeIntrinsics::from_opencv(481.2, 480.0, 319.5, 239.5, 640, 480);
        let c = k.project(DVec3::new(0.0, 0.0, 2.0)).unwrap();
        assert_eq!(c, DVec2::new(320.0, 240.0));
        // A point that OpenCV projects to pixel (100, 50) (its centre) lands at the centre of
        // the same pixel here, (100.5, 50.5).
        let (fx, fy, cx, cy) = (481.2, 480.0, 319.5, 239.5);
        let p = DVec3::new((100.0 - cx) / fx * 3.0, (50.0 - cy) / fy * 3.0, 3.0);
        let uv = k.project(p).unwrap();
        assert!((uv - DVec2::new(100.5, 50.5)).length() < 1e-12, "{uv}");
        assert_eq!(k.opencv_principal_point(), (319.5, 239.5));
    }

    #[test]
    fn parses_cli_form() {
        let k = PinholeIntrinsics::parse_fxfycxcy("535.4, 539.2,320.1,247.6", 640, 480).unwrap();
        assert_eq!(k.fy, 539.2);
        assert_eq!(k.opencv_principal_point(), (320.1, 247.6));
        assert!(PinholeIntrinsics::parse_fxfycxcy("1,2,3", 1, 1).is_err());
        assert!(PinholeIntrinsics::parse_fxfycxcy("0,2,3,4", 1, 1).is_err());
        assert!(PinholeIntrinsics::parse_fxfycxcy("a,2,3,4", 1, 1).is_err());
    }
}
