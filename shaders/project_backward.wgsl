// Backward of projection: sums each Gaussian's per-intersection gradient slots (in list order,
// so the result is deterministic) and applies the chain rule back to the raw parameters and to
// the camera pose.
//
// Bindings:
//   0 camera                     uniform Camera
//   1 params                     storage read  f32[NUM_PARAMS * capacity]
//   2 tile_counts                storage read  u32[N]
//   3 first_isect_from_gaussian  storage read  u32[N]  first unsorted intersection of each
//                                                      Gaussian
//   4 slots                      storage read  f32[SLOT_STRIDE * M]
//   5 grads                      storage rw    f32[NUM_PARAMS * capacity]  accumulated (+=), so
//                                                      several views add up
//   6 pose_partials              storage rw    f32[POSE_STRIDE * N]  per-Gaussian dL/d(ρ, θ) of
//                                                      T_cw (left perturbation), summed later by
//                                                      reduce.wgsl
//
// Pose: p_c = R μ + t with ∂p_c/∂ρ = I, ∂p_c/∂θ = −[p_c]× (MonoGS), and Σ_c = R Σ Rᵀ with
// ∂L/∂θ = −2 vee(Σ_c V − V Σ_c) for V = ∂L/∂Σ_c.

#import common

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read> tile_counts: array<u32>;
@group(0) @binding(3) var<storage, read> first_isect_from_gaussian: array<u32>;
@group(0) @binding(4) var<storage, read> slots: array<f32>;
@group(0) @binding(5) var<storage, read_write> grads: array<f32>;
@group(0) @binding(6) var<storage, read_write> pose_partials: array<f32>;

fn param(c: u32, i: u32) -> f32 {
    return params[c * cam.capacity + i];
}

fn param3(c: u32, i: u32) -> vec3<f32> {
    return vec3<f32>(param(c, i), param(c + 1u, i), param(c + 2u, i));
}

fn param4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(param3(c, i), param(c + 3u, i));
}

fn add_grad(c: u32, i: u32, v: f32) {
    grads[c * cam.capacity + i] += v;
}

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, WG_1D);
    if (i >= cam.num_gaussians) {
        return;
    }
    for (var k = 0u; k < POSE_STRIDE; k++) {
        pose_partials[POSE_STRIDE * i + k] = 0.0;
    }
    let count = tile_counts[i];
    if (count == 0u) {
        return;
    }
    // Σ over this Gaussian's intersections, in order.
    var s: array<f32, 10>;
    for (var k = 0u; k < SLOT_STRIDE; k++) {
        s[k] = 0.0;
    }
    let base = first_isect_from_gaussian[i];
    for (var e = base; e < base + count; e++) {
        for (var k = 0u; k < SLOT_STRIDE; k++) {
            s[k] += slots[SLOT_STRIDE * e + k];
        }
    }
    let v_xy = vec2<f32>(s[0], s[1]);
    let v_conic = vec3<f32>(s[2], s[3], s[4]);
    let v_color = vec3<f32>(s[5], s[6], s[7]);
    let v_opacity = s[8];
    let v_depth = s[9];

    // Recompute the forward quantities (common.wgsl's project_gaussian, as the forward pass).
    let mean = param3(PARAM_MEAN, i);
    let log_scale = param3(PARAM_LOG_SCALE, i);
    let q_raw = param4(PARAM_ROTATION, i);
    let logit = param(PARAM_OPACITY, i);
    let q_len = length(q_raw);
    let qn = q_raw / q_len;
    let pr = project_gaussian(cam, mean, log_scale, qn);
    let w = mat3x3<f32>(cam.viewmat[0].xyz, cam.viewmat[1].xyz, cam.viewmat[2].xyz);
    let p = pr.p;
    let r = pr.r;
    let sc = pr.scale;
    let m = mat3x3<f32>(r[0] * sc.x, r[1] * sc.y, r[2] * sc.z);
    let wm = pr.wm;
    let cov_c = wm * transpose(wm);
    let rz = 1.0 / p.z;
    let rz2 = rz * rz;
    let u_free = select(0.0, 1.0, abs(p.x * rz) < cam.clamp_lim.x);
    let v_free = select(0.0, 1.0, abs(p.y * rz) < cam.clamp_lim.y);
    let uc = pr.uc;
    let vc = pr.vc;
    let fx = cam.focal.x;
    let fy = cam.focal.y;
    let j0 = pr.j0;
    let j1 = pr.j1;
    let cj0 = cov_c * j0;
    let cj1 = cov_c * j1;
    let a = pr.cov2d.x;
    let b = pr.cov2d.y;
    let c = pr.cov2d.z;
    let det = pr.det;
    let inv_det = 1.0 / det;
    let qa = c * inv_det;
    let qb = -b * inv_det;
    let qc = a * inv_det;

    // Conic Q = Σ'⁻¹: ∂L/∂Σ' = −Q G Q with G the (symmetric) gradient of Q.
    let qm = mat2x2<f32>(qa, qb, qb, qc);
    let gq = mat2x2<f32>(v_conic.x, 0.5 * v_conic.y, 0.5 * v_conic.y, v_conic.z);
    let vs = (qm * gq * qm) * -1.0;
    let v00 = vs[0][0];
    let v01 = vs[1][0];
    let v11 = vs[1][1];

    // Σ' = J Σ_c Jᵀ.
    let v_cov_c = v00 * outer(j0, j0) + v01 * (outer(j0, j1) + outer(j1, j0)) + v11 * outer(j1, j1);
    let v_j0 = 2.0 * (v00 * cj0 + v01 * cj1);
    let v_j1 = 2.0 * (v01 * cj0 + v11 * cj1);

    var v_p = vec3<f32>(0.0);
    // Projected mean.
    v_p.x += v_xy.x * fx * rz;
    v_p.y += v_xy.y * fy * rz;
    v_p.z += -(v_xy.x * fx * p.x + v_xy.y * fy * p.y) * rz2;
    // Depth.
    v_p.z += v_depth;
    // J entries: J00 = fx/z, J11 = fy/z, J02 = −fx·uc/z, J12 = −fy·vc/z with uc = clamp(x/z).
    v_p.z += -v_j0.x * fx * rz2 - v_j1.y * fy * rz2;
    v_p.x += v_j0.z * (-fx * rz) * (u_free * rz);
    v_p.z += v_j0.z * (fx * uc * rz2 - fx * rz * (u_free * -p.x * rz2));
    v_p.y += v_j1.z * (-fy * rz) * (v_free * rz);
    v_p.z += v_j1.z * (fy * vc * rz2 - fy * rz * (v_free * -p.y * rz2));

    let v_mean = transpose(w) * v_p;
    let v_sigma = transpose(w) * v_cov_c * w;
    let v_m = 2.0 * v_sigma * m;
    let v_s = vec3<f32>(dot(v_m[0], r[0]), dot(v_m[1], r[1]), dot(v_m[2], r[2]));
    let v_log_scale = v_s * sc;
    // G = ∂L/∂R, G[col][row].
    let g = mat3x3<f32>(v_m[0] * sc.x, v_m[1] * sc.y, v_m[2] * sc.z);
    let g00 = g[0][0]; let g10 = g[0][1]; let g20 = g[0][2];
    let g01 = g[1][0]; let g11 = g[1][1]; let g21 = g[1][2];
    let g02 = g[2][0]; let g12 = g[2][1]; let g22 = g[2][2];
    let x = qn.x; let y = qn.y; let z = qn.z; let qw = qn.w;
    let v_qn = 2.0 * vec4<f32>(
        y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - qw * g12 + z * g20 + qw * g21 - 2.0 * x * g22,
        -2.0 * y * g00 + x * g01 + qw * g02 + x * g10 + z * g12 - qw * g20 + z * g21 - 2.0 * y * g22,
        -2.0 * z * g00 - qw * g01 + x * g02 + qw * g10 - 2.0 * z * g11 + y * g12 + x * g20 + y * g21,
        -z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21,
    );
    let v_q = (v_qn - qn * dot(qn, v_qn)) / q_len;
    let o = sigmoid(logit);

    add_grad(PARAM_MEAN, i, v_mean.x);
    add_grad(PARAM_MEAN + 1u, i, v_mean.y);
    add_grad(PARAM_MEAN + 2u, i, v_mean.z);
    add_grad(PARAM_LOG_SCALE, i, v_log_scale.x);
    add_grad(PARAM_LOG_SCALE + 1u, i, v_log_scale.y);
    add_grad(PARAM_LOG_SCALE + 2u, i, v_log_scale.z);
    add_grad(PARAM_ROTATION, i, v_q.x);
    add_grad(PARAM_ROTATION + 1u, i, v_q.y);
    add_grad(PARAM_ROTATION + 2u, i, v_q.z);
    add_grad(PARAM_ROTATION + 3u, i, v_q.w);
    add_grad(PARAM_COLOR, i, v_color.x);
    add_grad(PARAM_COLOR + 1u, i, v_color.y);
    add_grad(PARAM_COLOR + 2u, i, v_color.z);
    add_grad(PARAM_OPACITY, i, v_opacity * o * (1.0 - o));

    // Camera pose.
    let comm = cov_c * v_cov_c - v_cov_c * cov_c;
    let vee = vec3<f32>(comm[1][2], comm[2][0], comm[0][1]);
    let v_theta = cross(p, v_p) - 2.0 * vee;
    // One non-finite Gaussian must not poison the view's pose gradient.
    let ok = is_finite(v_p.x) && is_finite(v_p.y) && is_finite(v_p.z) && is_finite(v_theta.x)
        && is_finite(v_theta.y) && is_finite(v_theta.z);
    if (ok) {
        pose_partials[POSE_STRIDE * i] = v_p.x;
        pose_partials[POSE_STRIDE * i + 1u] = v_p.y;
        pose_partials[POSE_STRIDE * i + 2u] = v_p.z;
        pose_partials[POSE_STRIDE * i + 3u] = v_theta.x;
        pose_partials[POSE_STRIDE * i + 4u] = v_theta.y;
        pose_partials[POSE_STRIDE * i + 5u] = v_theta.z;
    }
}

fn outer(a: vec3<f32>, b: vec3<f32>) -> mat3x3<f32> {
    // a bᵀ: column k is a · b[k].
    return mat3x3<f32>(a * b.x, a * b.y, a * b.z);
}
