// The per-view objective of paper Eqs. 8–9 and its gradient w.r.t. the rendered colour and depth:
//   L = w_l1·L1(x, y) + w_ssim·(1 − SSIM(x, y)) + w_depth·L1_depth(D, s·D* + o),   x = M·C + t,
// with means over pixels (and channels), the depth term over pixels where D* > 0 (s, o: the
// view's depth scale and offset, 1 and 0 unless learned, issue 38 item 3), M·C + t the view's
// exposure (a 3×4 affine colour correction, issue 38 item 2; identity unless learned), and SSIM with
// an 11×11 Gaussian window (σ = 1.5) and zero padding, as 3DGS trains it.
//
// SSIM's gradient: with μ = G∗x, E_xx = G∗x², E_xy = G∗(xy) and S(μx, μy, E_xx, E_yy, E_xy)
// per pixel, ∂ΣS/∂x(p) = [G∗∂S/∂μx](p) + 2x(p)·[G∗∂S/∂E_xx](p) + y(p)·[G∗∂S/∂E_xy](p);
// the zero-padded symmetric filter is its own adjoint.
//
// Four passes; each vertical blur is fused into the pass that consumes it, and the products
// into the first horizontal blur, so no intermediate is written twice.
// All images are planar f32 (plane k at k·H·W). The passes, one file each, in order:
//   loss_blur_products  the horizontal blur of x, y, x², y², xy per channel (15 planes)
//   loss_ssim_terms     their vertical blur, SSIM's partials (9 planes) and each pixel's loss
//   loss_blur_h         the horizontal blur of those partials
//   loss_gradient       their vertical blur and dL/d(render), dL/d(exposure) per pixel
// pixel_terms rows (loss, e_00 … e_23, d_s, d_o) are summed by reduce.wgsl into
// (loss, dL/dE row by row (E = [M | t], 3×4), dL/ds, dL/do).
// Binding 0 of every pass is the uniform below; the others are named in each file.

#import common

struct LossParams {
    width: u32,
    height: u32,
    planes: u32,
    _pad0: u32,
    w_l1: f32,
    w_ssim: f32,
    w_depth: f32,
    inv_valid_depth: f32,   // 1 / #(D* > 0), or 0
    exposure: array<vec4<f32>, 3>,  // row c: (M[c][0], M[c][1], M[c][2], t[c])
    depth_scale: f32,       // s
    depth_offset: f32,      // o
}

// Planes between the passes (above) and floats per pixel_terms row: the host sizes its
// buffers by these.
const PRODUCT_PLANES: u32 = 15u;  // 5 products × 3 channels
const PARTIAL_PLANES: u32 = 9u;   // 3 partials × 3 channels
const PIXEL_TERMS: u32 = 15u;     // loss, e_00 … e_23 (12), d_s, d_o

const C1: f32 = 0.0001;   // (0.01 · 1)²
const C2: f32 = 0.0009;   // (0.03 · 1)²

@group(0) @binding(0) var<uniform> lp: LossParams;

// The 11 normalised Gaussian taps of SSIM's window (σ = 1.5), as splat::loss::ssim_window
// computes them (a test checks they agree); a constant array measured faster than a uniform
// one on lavapipe.
const SSIM_WINDOW = array<f32, 11>(1.0283801e-03, 7.598758e-03, 3.6000773e-02, 1.0936069e-01, 2.1300554e-01, 2.6601171e-01, 2.1300554e-01, 1.0936069e-01, 3.6000773e-02, 7.598758e-03, 1.0283801e-03);

fn tap(t: u32) -> f32 {
    return SSIM_WINDOW[t];
}

fn pixel_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return linear_id(gid, nwg, WG_1D);
}
