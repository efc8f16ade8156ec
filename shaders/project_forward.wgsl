// Stage 1 of the forward pass: project every Gaussian, cull it, and count the tiles it touches.
//
// Bindings:
//   0 camera       uniform Camera
//   1 params       storage read   f32[NUM_PARAMS * capacity]   (component-major, common.wgsl)
//   2 projected    storage rw     vec4<f32>[PROJ_STRIDE * N]
//   3 tile_rect    storage rw     u32[2 * N]  (min_x | min_y << 16, max_x | max_y << 16), inclusive
//   4 tile_counts  storage rw     u32[N]      tiles covered, 0 when culled
//   5 depth_keys   storage rw     u32[N]      bits of the camera depth (positive floats sort as
//                                             u32), 0xffffffff when culled
//   6 depth_ids    storage rw     u32[N]      i, the value the depth sort carries
//
// A Gaussian is culled when it is behind the near plane, non-finite, degenerate, too transparent
// to ever reach α ≥ 1/255, or off screen. Its tile rectangle bounds the ellipse where
// o·exp(−power) ≥ 1/255, so tiles outside it could never receive a visible contribution.

#import common

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> params: array<f32>;
@group(0) @binding(2) var<storage, read_write> projected: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> tile_rect: array<u32>;
@group(0) @binding(4) var<storage, read_write> tile_counts: array<u32>;
@group(0) @binding(5) var<storage, read_write> depth_keys: array<u32>;
@group(0) @binding(6) var<storage, read_write> depth_ids: array<u32>;

fn param(c: u32, i: u32) -> f32 {
    return params[c * cam.capacity + i];
}

fn param3(c: u32, i: u32) -> vec3<f32> {
    return vec3<f32>(param(c, i), param(c + 1u, i), param(c + 2u, i));
}

fn param4(c: u32, i: u32) -> vec4<f32> {
    return vec4<f32>(param3(c, i), param(c + 3u, i));
}

fn cull(i: u32) {
    tile_counts[i] = 0u;
    depth_keys[i] = 0xffffffffu;
    tile_rect[2u * i] = 0u;
    tile_rect[2u * i + 1u] = 0u;
    projected[PROJ_STRIDE * i] = vec4<f32>(0.0);
    projected[PROJ_STRIDE * i + 1u] = vec4<f32>(0.0);
    projected[PROJ_STRIDE * i + 2u] = vec4<f32>(0.0);
}

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, WG_1D);
    if (i >= cam.num_gaussians) {
        return;
    }
    depth_ids[i] = i;
    let mean = param3(PARAM_MEAN, i);
    let log_scale = param3(PARAM_LOG_SCALE, i);
    let q_raw = param4(PARAM_ROTATION, i);
    let color = param3(PARAM_COLOR, i);
    let logit = param(PARAM_OPACITY, i);

    let q_len = length(q_raw);
    let p = (cam.viewmat * vec4<f32>(mean, 1.0)).xyz;
    let finite = is_finite(p.x) && is_finite(p.y) && is_finite(p.z) && is_finite(log_scale.x)
        && is_finite(log_scale.y) && is_finite(log_scale.z) && is_finite(q_len)
        && is_finite(color.x) && is_finite(color.y) && is_finite(color.z) && is_finite(logit);
    if (!finite || !(p.z > NEAR_PLANE) || !(q_len > 0.0)) {
        cull(i);
        return;
    }
    let opacity = sigmoid(logit);
    if (!(255.0 * opacity > 1.0)) {
        cull(i);
        return;
    }
    let pr = project_gaussian(cam, mean, log_scale, q_raw / q_len);
    let a = pr.cov2d.x;
    let b = pr.cov2d.y;
    let c = pr.cov2d.z;
    let det = pr.det;
    if (!(det > 0.0) || !is_finite(det)) {
        cull(i);
        return;
    }
    let inv_det = 1.0 / det;
    let conic = vec3<f32>(c * inv_det, -b * inv_det, a * inv_det);
    let mean2d = pr.mean2d;

    // Half-extent of the ellipse o·exp(−½ dᵀ Σ'⁻¹ d) ≥ 1/255: √(2 ln(255 o) Σ'_kk) per axis.
    let k = 2.0 * log(255.0 * opacity);
    let ext = vec2<f32>(sqrt(k * a), sqrt(k * c));
    let lo = mean2d - ext;
    let hi = mean2d + ext;
    let size = vec2<f32>(cam.img_size);
    if (!is_finite(ext.x) || !is_finite(ext.y) || hi.x < 0.0 || hi.y < 0.0 || lo.x > size.x || lo.y > size.y) {
        cull(i);
        return;
    }
    let tb = vec2<i32>(cam.tile_bounds);
    // Clamp in f32 first so huge ellipses cannot overflow the integer conversion.
    let tmin = clamp(vec2<i32>(floor(clamp(lo, vec2<f32>(0.0), size) / f32(TILE_SIZE))), vec2<i32>(0), tb - 1);
    let tmax = clamp(vec2<i32>(floor(clamp(hi, vec2<f32>(0.0), size) / f32(TILE_SIZE))), vec2<i32>(0), tb - 1);
    let count = u32(tmax.x - tmin.x + 1) * u32(tmax.y - tmin.y + 1);

    projected[PROJ_STRIDE * i] = vec4<f32>(mean2d, p.z, opacity);
    projected[PROJ_STRIDE * i + 1u] = vec4<f32>(conic, 0.5 * k);
    projected[PROJ_STRIDE * i + 2u] = vec4<f32>(color, 0.0);
    tile_rect[2u * i] = u32(tmin.x) | (u32(tmin.y) << 16u);
    tile_rect[2u * i + 1u] = u32(tmax.x) | (u32(tmax.y) << 16u);
    tile_counts[i] = count;
    depth_keys[i] = bitcast<u32>(p.z);
}
