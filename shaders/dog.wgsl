// Map-expansion placement probability (paper §III-C, Eq. DoG, combined as the reference code
// samples it). Per source f (the colour image, the depth map, the rendered colour):
//   D_f(p) = Σ_k | (G̃_σ1 ∗ f_k)(p) − (G̃_σ2 ∗ f_k)(p) |   L1 over the planes k of f;
//                                                        0 where f is invalid at p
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
// Entry points: blur_h (0 1 2 3) and dog_v (0 1 2 3 4) once per source, then combine (0 4 5).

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
    _pad0: u32,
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

// Horizontal pass of both blurs and of their masks' weights.
@compute @workgroup_size(256)
fn blur_h(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, 256u);
    if (p >= hw) {
        return;
    }
    let x = i32(p % dp.width);
    let row = p - u32(x);
    var num1: array<f32, MAX_PLANES>;
    var num2: array<f32, MAX_PLANES>;
    for (var k = 0u; k < MAX_PLANES; k++) {
        num1[k] = 0.0;
        num2[k] = 0.0;
    }
    var den1 = 0.0;
    var den2 = 0.0;
    let r = i32(max(dp.r1, dp.r2));
    for (var d = -r; d <= r; d++) {
        let xs = x + d;
        if (xs < 0 || xs >= i32(dp.width)) {
            continue;
        }
        let q = row + u32(xs);
        if (!valid_at(q)) {
            continue;
        }
        let ad = u32(abs(d));
        let w1 = tap1(ad);
        let w2 = tap2(ad);
        den1 += w1;
        den2 += w2;
        for (var k = 0u; k < dp.planes; k++) {
            let v = src[dp.src_offset + k * hw + q];
            num1[k] += w1 * v;
            num2[k] += w2 * v;
        }
    }
    for (var k = 0u; k < dp.planes; k++) {
        tmp[(2u * k) * hw + p] = num1[k];
        tmp[(2u * k + 1u) * hw + p] = num2[k];
    }
    tmp[(2u * dp.planes) * hw + p] = den1;
    tmp[(2u * dp.planes + 1u) * hw + p] = den2;
}

// Vertical pass, the DoG magnitude and the border: B of this source into terms[term].
@compute @workgroup_size(256)
fn dog_v(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, 256u);
    if (p >= hw) {
        return;
    }
    let x = p % dp.width;
    let y = p / dp.width;
    let inside = x >= dp.border && x + dp.border < dp.width
        && y >= dp.border && y + dp.border < dp.height;
    var val = 0.0;
    if (inside && valid_at(p)) {
        var num1: array<f32, MAX_PLANES>;
        var num2: array<f32, MAX_PLANES>;
        for (var k = 0u; k < MAX_PLANES; k++) {
            num1[k] = 0.0;
            num2[k] = 0.0;
        }
        var den1 = 0.0;
        var den2 = 0.0;
        let r = i32(max(dp.r1, dp.r2));
        for (var d = -r; d <= r; d++) {
            let ys = i32(y) + d;
            if (ys < 0 || ys >= i32(dp.height)) {
                continue;
            }
            let q = u32(ys) * dp.width + x;
            let ad = u32(abs(d));
            let w1 = tap1(ad);
            let w2 = tap2(ad);
            den1 += w1 * tmp[(2u * dp.planes) * hw + q];
            den2 += w2 * tmp[(2u * dp.planes + 1u) * hw + q];
            for (var k = 0u; k < dp.planes; k++) {
                num1[k] += w1 * tmp[(2u * k) * hw + q];
                num2[k] += w2 * tmp[(2u * k + 1u) * hw + q];
            }
        }
        // The centre pixel is valid, so both denominators hold at least g(0)² > 0.
        for (var k = 0u; k < dp.planes; k++) {
            val += abs(num1[k] / den1 - num2[k] / den2);
        }
    }
    terms[dp.term * hw + p] = val;
}

// Disc smoothing of each term, per-term clamp, and the combination.
@compute @workgroup_size(256)
fn combine(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, 256u);
    if (p >= hw) {
        return;
    }
    let x = i32(p % dp.width);
    let y = i32(p / dp.width);
    let rd = i32(dp.disc_radius);
    let lim = rd * (rd + 1);   // dx² + dy² ≤ (R + ½)² for integers
    var s_img = 0.0;
    var s_dep = 0.0;
    var s_ren = 0.0;
    for (var dy = -rd; dy <= rd; dy++) {
        let ys = y + dy;
        if (ys < 0 || ys >= i32(dp.height)) {
            continue;
        }
        for (var dx = -rd; dx <= rd; dx++) {
            let xs = x + dx;
            if (xs < 0 || xs >= i32(dp.width) || dx * dx + dy * dy > lim) {
                continue;
            }
            let q = u32(ys) * dp.width + u32(xs);
            s_img += terms[q];
            if (dp.use_depth != 0u) {
                s_dep += terms[hw + q];
            }
            s_ren += terms[2u * hw + q];
        }
    }
    s_img = clamp(s_img * dp.inv_disc_count, 0.0, 1.0);
    s_dep = clamp(s_dep * dp.inv_disc_count, 0.0, 1.0);
    s_ren = clamp(s_ren * dp.inv_disc_count, 0.0, 1.0);
    out[p] = clamp(dp.gain * (s_img + s_dep - s_ren), 0.0, 1.0);
}
