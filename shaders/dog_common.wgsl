// Map-expansion placement probability (paper §III-C, Eq. DoG, combined as the reference code
// samples it). Per source f (the colour image, the depth map, the rendered colour):
//   D_f(p) = Σ_k | (G̃_σ1 ∗ f_k)(p) − (G̃_σ2 ∗ f_k)(p) |   L1 over the planes k of f;
//                                                        0 where f is invalid at p
//            (sum_first = 1: | Σ_k … |, the planes summed before the norm)
//   B_f(p) = D_f(p) inside the image shrunk by `border` pixels on every side, else 0
//   S_f(p) = clamp((1/N) Σ_{dx²+dy² ≤ R(R+1)} B_f(p + (dx, dy)), 0, 1)
//            the mean over the disc of radius R + ½ (N taps), zero outside the image
//   P(p)   = clamp(gain · (S_image + S_depth − S_render), 0, 1)   (S_depth optional)
// G̃_σ ∗ f is a normalised convolution with the separable Gaussian g_σ(d) ∝ exp(−d²/2σ²),
// |d| ≤ r = ⌈3σ⌉:  Σ_q g(q − p) m(q) f(q) / Σ_q g(q − p) m(q)  over the (2r+1)² window, where
// m(q) = 1 for pixels inside the image and, for a depth source (depth_mask), only where the
// depth is > 0 and finite. So the image border and depth holes drop out of the blur instead of
// reading as zeros: flat regions give exactly 0 next to both. src/image/dog.rs explains the
// choices and holds the f64 reference.
//
// All images are planar f32 (plane k at k·H·W, pixel y·W + x). Bindings:
//   0 params  uniform DogParams
//   1 src     storage read  the source; its plane k at src_offset + k·H·W (planes = 3 for colour,
//             1 for depth, whose validity mask comes from that plane)
//   2 taps    storage read  half kernels [g_σ1(0..=r1), g_σ2(0..=r2)], each normalised to 1
//             over −r..r
//   3 tmp     storage rw    horizontal pass, 2·planes + 2 planes: num_σ1(k) at 2k, num_σ2(k) at
//             2k + 1, then den_σ1 and den_σ2 (Σ g·m along the row)
//   4 terms   storage rw    B per source: plane 0 image, 1 depth, 2 render (plane = term)
//   5 out     storage rw    P, H·W
// Passes: dog_blur_h.wgsl (bindings 0 1 2 3) and dog_v.wgsl (0 1 2 3 4) once per source, then
// dog_combine.wgsl (0 4 5).

#import common

struct DogParams {
    width: u32,
    height: u32,
    planes: u32,
    depth_mask: u32,       // 1: m(q) also needs src plane 0 > 0 and finite
    src_offset: u32,       // element offset of the source's plane 0 in `src`
    term: u32,             // plane of `terms` that dog_v writes
    r1: u32,               // tap radius of σ1
    r2: u32,               // tap radius of σ2
    border: u32,
    disc_radius: u32,
    use_depth: u32,        // combine: add the depth term
    sum_first: u32,        // 1: D_f = |Σ_k DoG_k| instead of Σ_k |DoG_k|
    gain: f32,
    inv_disc_count: f32,   // 1 / N
    _pad1: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> dp: DogParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> taps: array<f32>;
@group(0) @binding(3) var<storage, read_write> tmp: array<f32>;
@group(0) @binding(4) var<storage, read_write> terms: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

const MAX_PLANES: u32 = 3u;

// The planes of `terms`, one per source (the host passes one as `term`).
const TERM_IMAGE: u32 = 0u;
const TERM_DEPTH: u32 = 1u;
const TERM_RENDER: u32 = 2u;

fn valid_at(q: u32) -> bool {
    if (dp.depth_mask == 0u) {
        return true;
    }
    let v = src[dp.src_offset + q];
    return v > 0.0 && is_finite(v);
}

fn tap1(ad: u32) -> f32 {
    if (ad <= dp.r1) {
        return taps[ad];
    }
    return 0.0;
}

fn tap2(ad: u32) -> f32 {
    if (ad <= dp.r2) {
        return taps[dp.r1 + 1u + ad];
    }
    return 0.0;
}
