//! Single-channel `f32` images: what optical flow, keyframe selection and photometric
//! alignment work on.

use ::image::RgbImage;

/// Single-channel `f32` image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl GrayImage {
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width as usize * height as usize,
            "gray buffer size"
        );
        Self {
            width,
            height,
            data,
        }
    }

    pub fn filled(width: u32, height: u32, value: f32) -> Self {
        Self::new(width, height, vec![value; width as usize * height as usize])
    }

    /// Builds an image from `f(x, y)`, evaluated in row-major order.
    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> f32) -> Self {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self::new(width, height, data)
    }

    /// Rec.601 luma (0.299 R + 0.587 G + 0.114 B, as OpenCV's `COLOR_RGB2GRAY`) scaled to [0, 1].
    pub fn from_rgb8(rgb: &RgbImage) -> Self {
        const S: f32 = 1.0 / 255.0;
        let data = rgb
            .pixels()
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) * S)
            .collect();
        Self::new(rgb.width(), rgb.height(), data)
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Bilinear sample at `(x, y)` with clamp-to-edge; 0 for an empty image or a NaN position.
    pub fn sample_bilinear(&self, x: f32, y: f32) -> f32 {
        let (w, h) = (self.width as usize, self.height as usize);
        if w == 0 || h == 0 || x.is_nan() || y.is_nan() {
            return 0.0;
        }
        let x = x.clamp(0.0, (w - 1) as f32);
        let y = y.clamp(0.0, (h - 1) as f32);
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let d = &self.data;
        let top = (1.0 - ax) * d[y0 * w + x0] + ax * d[y0 * w + x1];
        let bot = (1.0 - ax) * d[y1 * w + x0] + ax * d[y1 * w + x1];
        (1.0 - ay) * top + ay * bot
    }

    /// One pyramid step: 5-tap binomial blur [1 4 6 4 1]/16 (separable, clamp-to-edge), then every
    /// other pixel; the result is `ceil(w/2) × ceil(h/2)` and pixel `(x, y)` sits at `(2x, 2y)` here.
    pub fn pyr_down(&self) -> GrayImage {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (w, h) = (self.width as usize, self.height as usize);
        let (nw, nh) = (w.div_ceil(2), h.div_ceil(2));
        if nw == 0 || nh == 0 {
            return GrayImage::new(nw as u32, nh as u32, Vec::new());
        }
        let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
        // Horizontal pass, even columns only.
        let cols: Vec<[usize; 5]> = (0..nw)
            .map(|xo| std::array::from_fn(|k| clamp(2 * xo as isize + k as isize - 2, w)))
            .collect();
        let mut tmp = vec![0.0f32; nw * h];
        for (row, out) in self.data.chunks_exact(w).zip(tmp.chunks_exact_mut(nw)) {
            for (o, c) in out.iter_mut().zip(&cols) {
                *o = K[0] * row[c[0]]
                    + K[1] * row[c[1]]
                    + K[2] * row[c[2]]
                    + K[3] * row[c[3]]
                    + K[4] * row[c[4]];
            }
        }
        // Vertical pass, even rows only.
        let mut data = vec![0.0f32; nw * nh];
        for (yo, out) in data.chunks_exact_mut(nw).enumerate() {
            let r: [&[f32]; 5] = std::array::from_fn(|k| {
                let y = clamp(2 * yo as isize + k as isize - 2, h);
                &tmp[y * nw..(y + 1) * nw]
            });
            for (x, o) in out.iter_mut().enumerate() {
                *o = K[0] * r[0][x]
                    + K[1] * r[1][x]
                    + K[2] * r[2][x]
                    + K[3] * r[3][x]
                    + K[4] * r[4][x];
            }
        }
        GrayImage::new(nw as u32, nh as u32, data)
    }
}
