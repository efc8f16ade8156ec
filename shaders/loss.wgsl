// The per-view objective of paper Eq. 9 and its gradient w.r.t. the rendered colour and depth:
//   L = w_l1·L1(x, y) + w_ssim·(1 − SSIM(x, y)) + w_depth·L1_depth(D, D*),   x = e^a·C + b,
// with means over pixels (and channels), the depth term over pixels where D* > 0, and SSIM with
// an 11×11 Gaussian window (σ = 1.5) and zero padding, as 3DGS trains it.
//
// SSIM's gradient: with μ = G∗x, E_xx = G∗x², E_xy = G∗(xy) and S(μx, μy, E_xx, E_yy, E_xy)
// per pixel, ∂ΣS/∂x(p) = [G∗∂S/∂μx](p) + 2x(p)·[G∗∂S/∂E_xx](p) + y(p)·[G∗∂S/∂E_xy](p);
// the zero-padded symmetric filter is its own adjoint.
//
// Four passes; each vertical blur is fused into the pass that consumes it, and the products
// into the first horizontal blur, so no intermediate is written twice.
// All images are planar f32 (plane k at k·H·W). Entry points and their bindings:
//   blur_products  1 render (planes r g b depth …), 2 target (4 planes: r g b depth),
//                  3 out: per channel the horizontal blur of x, y, x², y², xy (15 planes)
//   ssim_terms     1 render, 2 target, 3 those 15 planes (blurred vertically here),
//                  4 out: per channel ∂S/∂μx, ∂S/∂E_xx, ∂S/∂E_xy (9 planes),
//                  5 pixel_terms (3 per pixel: loss, e_a, e_b; writes the loss column)
//   blur_h         1 input (K planes), 3 output (K planes), K = params.planes
//   gradient       1 render, 2 target, 3 the 9 partial planes blurred horizontally (blurred
//                  vertically here), 4 v_render (4 planes: d/d r g b depth), 5 pixel_terms
//                  (writes the exposure columns)
// pixel_terms rows are summed by reduce.wgsl into (loss, dL/da, dL/db).

struct LossParams {
    width: u32,
    height: u32,
    planes: u32,
    _pad0: u32,
    w_l1: f32,
    w_ssim: f32,
    w_depth: f32,
    inv_valid_depth: f32,   // 1 / #(D* > 0), or 0
    exp_a: f32,             // e^a
    b: f32,
    _pad1: f32,
    _pad2: f32,
}

const C1: f32 = 0.0001;   // (0.01 · 1)²
const C2: f32 = 0.0009;   // (0.03 · 1)²

@group(0) @binding(0) var<uniform> lp: LossParams;
@group(0) @binding(1) var<storage, read> in1: array<f32>;
@group(0) @binding(2) var<storage, read> in2: array<f32>;
@group(0) @binding(3) var<storage, read_write> io3: array<f32>;
@group(0) @binding(4) var<storage, read_write> io4: array<f32>;
@group(0) @binding(5) var<storage, read_write> io5: array<f32>;

// SSIM_WINDOW (11 normalised Gaussian taps, σ = 1.5) is prepended by LossStage::new as a
// constant: a constant array measured faster than a uniform one on lavapipe.
fn tap(t: u32) -> f32 {
    return SSIM_WINDOW[t];
}

fn pixel_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return linear_id(gid, nwg, 256u);
}

@compute @workgroup_size(256)
fn blur_products(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let x = i32(p % lp.width);
    let row = p - u32(x);
    var acc: array<f32, 15>;
    for (var k = 0u; k < 15u; k++) {
        acc[k] = 0.0;
    }
    for (var t = 0u; t < 11u; t++) {
        let xs = x + i32(t) - 5;
        if (xs >= 0 && xs < i32(lp.width)) {
            let q = row + u32(xs);
            let w = tap(t);
            for (var c = 0u; c < 3u; c++) {
                let xv = lp.exp_a * in1[c * hw + q] + lp.b;
                let yv = in2[c * hw + q];
                acc[5u * c] += w * xv;
                acc[5u * c + 1u] += w * yv;
                acc[5u * c + 2u] += w * xv * xv;
                acc[5u * c + 3u] += w * yv * yv;
                acc[5u * c + 4u] += w * xv * yv;
            }
        }
    }
    for (var k = 0u; k < 15u; k++) {
        io3[k * hw + p] = acc[k];
    }
}

// Horizontal blur, zero padding: `in1` → `io3`.
@compute @workgroup_size(256)
fn blur_h(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let e = pixel_index(gid, nwg);
    if (e >= hw * lp.planes) {
        return;
    }
    let k = e / hw;
    let p = e % hw;
    let x = i32(p % lp.width);
    let row = p - u32(x);
    var sum = 0.0;
    for (var t = 0u; t < 11u; t++) {
        let xs = x + i32(t) - 5;
        if (xs >= 0 && xs < i32(lp.width)) {
            sum += tap(t) * in1[k * hw + row + u32(xs)];
        }
    }
    io3[e] = sum;
}

// Vertical blur of plane k at pixel p (zero padding), reading `io3`.
fn blur_v_at(k: u32, p: u32, hw: u32) -> f32 {
    let x = p % lp.width;
    let y = i32(p / lp.width);
    var sum = 0.0;
    for (var t = 0u; t < 11u; t++) {
        let ys = y + i32(t) - 5;
        if (ys >= 0 && ys < i32(lp.height)) {
            sum += tap(t) * io3[k * hw + u32(ys) * lp.width + x];
        }
    }
    return sum;
}

@compute @workgroup_size(256)
fn ssim_terms(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let inv_n = 1.0 / (3.0 * f32(hw));
    var loss = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let x = lp.exp_a * in1[c * hw + p] + lp.b;
        let y = in2[c * hw + p];
        let mx = blur_v_at(5u * c, p, hw);
        let my = blur_v_at(5u * c + 1u, p, hw);
        let exx = blur_v_at(5u * c + 2u, p, hw);
        let eyy = blur_v_at(5u * c + 3u, p, hw);
        let exy = blur_v_at(5u * c + 4u, p, hw);
        let sxx = exx - mx * mx;
        let syy = eyy - my * my;
        let sxy = exy - mx * my;
        let l_num = 2.0 * mx * my + C1;
        let l_den = mx * mx + my * my + C1;
        let c_num = 2.0 * sxy + C2;
        let c_den = sxx + syy + C2;
        let num = l_num * c_num;
        let den = l_den * c_den;
        let s = num / den;
        // ∂S/∂μx with E_xx and E_xy held fixed (σ's depend on μx).
        let d_num = 2.0 * my * c_num - 2.0 * my * l_num;
        let d_den = 2.0 * mx * c_den - 2.0 * mx * l_den;
        io4[(3u * c) * hw + p] = (d_num * den - num * d_den) / (den * den);
        io4[(3u * c + 1u) * hw + p] = -s / c_den;
        io4[(3u * c + 2u) * hw + p] = 2.0 * l_num / den;
        loss += (lp.w_l1 * abs(x - y) + lp.w_ssim * (1.0 - s)) * inv_n;
    }
    let dt = in2[3u * hw + p];
    if (dt > 0.0) {
        loss += lp.w_depth * abs(in1[3u * hw + p] - dt) * lp.inv_valid_depth;
    }
    io5[3u * p] = loss;
}

@compute @workgroup_size(256)
fn gradient(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let inv_n = 1.0 / (3.0 * f32(hw));
    var e_a = 0.0;
    var e_b = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let col = in1[c * hw + p];
        let x = lp.exp_a * col + lp.b;
        let y = in2[c * hw + p];
        let b1 = blur_v_at(3u * c, p, hw);
        let b2 = blur_v_at(3u * c + 1u, p, hw);
        let b3 = blur_v_at(3u * c + 2u, p, hw);
        let v_x = lp.w_l1 * sign(x - y) * inv_n - lp.w_ssim * inv_n * (b1 + 2.0 * x * b2 + y * b3);
        io4[c * hw + p] = v_x * lp.exp_a;
        e_a += v_x * lp.exp_a * col;
        e_b += v_x;
    }
    let dt = in2[3u * hw + p];
    var v_d = 0.0;
    if (dt > 0.0) {
        v_d = lp.w_depth * sign(in1[3u * hw + p] - dt) * lp.inv_valid_depth;
    }
    io4[3u * hw + p] = v_d;
    io5[3u * p + 1u] = e_a;
    io5[3u * p + 2u] = e_b;
}
