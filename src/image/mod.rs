//! Frame decoding and CPU image types. Errors name the file so a bad frame is easy to find.

use std::path::{Path, PathBuf};

use ::image::{DynamicImage, ImageReader, RgbImage};

pub mod dog;
pub mod flow;
mod gray;

pub use gray::GrayImage;

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot read image {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot decode image {path}: {source}")]
    Decode {
        path: PathBuf,
        source: ::image::ImageError,
    },
    #[error("depth image {path} is {found}; expected a single-channel 16-bit (or 8-bit) image")]
    DepthFormat { path: PathBuf, found: String },
    #[error("image is empty (0 pixels)")]
    Empty,
}

/// Depth in metres, row-major; 0 marks a missing measurement (the sensor convention).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthImage {
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width as usize * height as usize,
            "depth buffer size"
        );
        Self {
            width,
            height,
            data,
        }
    }

    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[(y * self.width + x) as usize]
    }

    /// Nearest-neighbour resampling to `width × height` (pixel centres map to pixel centres):
    /// averaging depth across an edge would invent surfaces that are not there.
    pub fn resize_nearest(&self, width: u32, height: u32) -> DepthImage {
        let data = (0..width * height)
            .map(|p| {
                let (x, y) = (p % width, p / width);
                let sx = ((x as f64 + 0.5) * self.width as f64 / width as f64) as u32;
                let sy = ((y as f64 + 0.5) * self.height as f64 / height as f64) as u32;
                self.get(sx.min(self.width - 1), sy.min(self.height - 1))
            })
            .collect();
        DepthImage::new(width, height, data)
    }

    /// Resampling to `width × height` that keeps depth and a box-filtered colour image aligned:
    /// each target pixel averages the valid source depths of its footprint when they agree
    /// within 2 % of their nearest (one surface), and takes the nearest of them otherwise (an
    /// edge: no surface is invented between the two). Plain nearest sampling would shift the
    /// depth by a fraction of a pixel against the colour, which biases tracking (it
    /// overestimates each frame's translation on ICL at 160×120).
    pub fn resize_area(&self, width: u32, height: u32) -> DepthImage {
        if (width, height) == (self.width, self.height) {
            return self.clone();
        }
        let (sx, sy) = (
            self.width as f64 / width as f64,
            self.height as f64 / height as f64,
        );
        let mut samples = Vec::new();
        let data = (0..width * height)
            .map(|p| {
                let (x, y) = ((p % width) as f64, (p / width) as f64);
                let (x0, x1) = ((x * sx).floor() as u32, (((x + 1.0) * sx).ceil() as u32));
                let (y0, y1) = ((y * sy).floor() as u32, (((y + 1.0) * sy).ceil() as u32));
                samples.clear();
                for yy in y0..y1.min(self.height).max(y0 + 1) {
                    for xx in x0..x1.min(self.width).max(x0 + 1) {
                        let d = self.get(xx.min(self.width - 1), yy.min(self.height - 1));
                        if d.is_finite() && d > 0.0 {
                            samples.push(d);
                        }
                    }
                }
                if samples.is_empty() {
                    return 0.0;
                }
                let lo = samples.iter().cloned().fold(f32::INFINITY, f32::min);
                let hi = samples.iter().cloned().fold(0.0, f32::max);
                if hi - lo <= 0.02 * lo {
                    samples.iter().sum::<f32>() / samples.len() as f32
                } else {
                    lo
                }
            })
            .collect();
        DepthImage::new(width, height, data)
    }

    /// Fraction of pixels with a valid (positive, finite) depth.
    pub fn valid_fraction(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        let valid = self
            .data
            .iter()
            .filter(|d| d.is_finite() && **d > 0.0)
            .count();
        valid as f64 / self.data.len() as f64
    }
}

fn open(path: &Path) -> Result<DynamicImage, ImageError> {
    let reader = ImageReader::open(path).map_err(|source| ImageError::Io {
        path: path.to_owned(),
        source,
    })?;
    let reader = reader
        .with_guessed_format()
        .map_err(|source| ImageError::Io {
            path: path.to_owned(),
            source,
        })?;
    reader.decode().map_err(|source| ImageError::Decode {
        path: path.to_owned(),
        source,
    })
}

/// Loads a colour image (PNG, JPEG, PPM, any bit depth) as 8-bit RGB.
pub fn load_rgb(path: &Path) -> Result<RgbImage, ImageError> {
    let img = open(path)?;
    if img.width() == 0 || img.height() == 0 {
        return Err(ImageError::Empty);
    }
    Ok(img.into_rgb8())
}

/// Decodes an encoded colour image held in memory (frames arriving over the network).
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, ::image::ImageError> {
    Ok(::image::load_from_memory(bytes)?.into_rgb8())
}

/// Loads a depth map stored as integers (16-bit PNG/PGM) and divides by `scale` to get metres:
/// TUM 5000, Replica 6553.5, ICL-NUIM/Open3D 1000.
pub fn load_depth(path: &Path, scale: f64) -> Result<DepthImage, ImageError> {
    let img = open(path)?;
    let (w, h) = (img.width(), img.height());
    let raw: Vec<u16> = match img {
        DynamicImage::ImageLuma16(b) => b.into_raw(),
        DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(u16::from).collect(),
        other => {
            return Err(ImageError::DepthFormat {
                path: path.to_owned(),
                found: format!("{:?}", other.color()),
            })
        }
    };
    let inv = 1.0 / scale;
    let data = raw.into_iter().map(|d| (d as f64 * inv) as f32).collect();
    Ok(DepthImage::new(w, h, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_resize_picks_block_centres_without_mixing() {
        // 4×2 with a depth edge between columns 1 and 2; halving keeps 1 and 3 m, never 2 m.
        let d = DepthImage::new(4, 2, vec![1.0, 1.0, 3.0, 3.0, 1.0, 1.0, 3.0, 3.0]);
        assert_eq!(d.resize_nearest(2, 1).data, vec![1.0, 3.0]);
        assert_eq!(d.resize_nearest(8, 4).data.len(), 32);
        assert_eq!(d.resize_nearest(8, 4).get(3, 0), 1.0);
        assert_eq!(d.resize_nearest(8, 4).get(4, 3), 3.0);
    }

    #[test]
    fn area_resize_averages_one_surface_and_keeps_the_nearer_at_edges() {
        // Columns: a gently sloped surface (1.00, 1.01), then an edge (1.0 | 3.0), holes.
        let d = DepthImage::new(
            6,
            2,
            vec![
                1.0, 1.01, 1.0, 3.0, 0.0, 0.0, //
                1.0, 1.01, 1.0, 3.0, 0.0, 2.0,
            ],
        );
        let r = d.resize_area(3, 1);
        assert!((r.data[0] - 1.005).abs() < 1e-6, "{:?}", r.data);
        assert_eq!(r.data[1], 1.0, "an edge keeps the nearer surface");
        assert_eq!(r.data[2], 2.0, "holes are ignored");
        assert_eq!(d.resize_area(6, 2), d);
        assert_eq!(
            DepthImage::new(2, 2, vec![0.0; 4]).resize_area(1, 1).data,
            vec![0.0]
        );
    }

    #[test]
    fn depth_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.png");
        let img = ::image::ImageBuffer::<::image::Luma<u16>, _>::from_raw(2, 1, vec![5000u16, 0])
            .unwrap();
        img.save(&p).unwrap();
        let d = load_depth(&p, 5000.0).unwrap();
        assert_eq!(d.data, vec![1.0, 0.0]);
        assert_eq!(d.valid_fraction(), 0.5);

        let rgb = dir.path().join("c.png");
        RgbImage::new(3, 2).save(&rgb).unwrap();
        assert_eq!(load_rgb(&rgb).unwrap().dimensions(), (3, 2));
        let err = load_depth(&rgb, 1000.0).unwrap_err().to_string();
        assert!(err.contains("c.png"), "{err}");

        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"not a png").unwrap();
        let err = load_rgb(&bad).unwrap_err().to_string();
        assert!(err.contains("bad.png") && err.contains("decode"), "{err}");
        let err = load_rgb(&dir.path().join("missing.jpg"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.jpg"), "{err}");
    }
}
