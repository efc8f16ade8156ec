// Shared constants and helpers; every stage starts with `#import common` (gpu::shader).
// The numerics are the usual 3DGS ones (gsplat / the original CUDA rasterizer).

const TILE_SIZE: u32 = 16u;
// Invocations per workgroup of the 1-D kernels (their `@workgroup_size` and `linear_id`'s
// stride; the block of scan, sort and reduce). The host sizes its grids by the generated
// `WORKGROUP_SIZE` of each kernel, so this is the one place to change it.
const WG_1D: u32 = 256u;
const NEAR_PLANE: f32 = 0.01;
const ALPHA_MIN: f32 = 0.003921568627; // 1/255: weaker contributions are skipped
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;                // a pixel stops once transmittance would drop below
const COV_DILATION: f32 = 0.3;          // added to the 2D covariance's diagonal (low-pass)

// The parameter buffer: NUM_PARAMS f32 components per Gaussian, stored component-major,
// params[c * capacity + i]. The first component c of each group (the host reads these too):
const PARAM_MEAN: u32 = 0u;       // 3: x, y, z
const PARAM_LOG_SCALE: u32 = 3u;  // 3
const PARAM_ROTATION: u32 = 6u;   // 4: quaternion x, y, z, w (unnormalised)
const PARAM_COLOR: u32 = 10u;     // 3: RGB
const PARAM_OPACITY: u32 = 13u;   // 1: logit
const NUM_PARAMS: u32 = 14u;

// Projected Gaussian, three vec4 per Gaussian:
//   [0] = (mean2d.x, mean2d.y, depth z, opacity)
//   [1] = (conic A, conic B, conic C, ln(255·o))   power = ½(A dx² + C dy²) + B dx dy;
//         beyond power > ln(255·o), α < 1/255: kernels skip the exp there
//   [2] = (r, g, b, unused)
const PROJ_STRIDE: u32 = 3u;

// Planes of the forward render (r, g, b, depth, alpha) and of the backward pass's input
// dL/d(r, g, b, depth), each H·W f32, plane k at k·H·W (rasterize*.wgsl).
const RENDER_PLANES: u32 = 5u;
const GRAD_PLANES: u32 = 4u;

// Per-intersection gradient slot written by rasterize_backward, reduced by project_backward:
//   v_mean2d (2), v_conic (3), v_colour (3), v_opacity (1, activated), v_depth (1)
const SLOT_STRIDE: u32 = 10u;

// Per-Gaussian partial derivatives of the loss by the pose written by project_backward and
// summed by reduce: dL/d(ρ, θ) of T_cw in 6 of 8 floats (8 keeps rows 32-byte aligned).
const POSE_STRIDE: u32 = 8u;

// Camera and frame constants shared by the rasterizer stages.
struct Camera {
    viewmat: mat4x4<f32>,     // T_cw, column-major
    focal: vec2<f32>,
    principal: vec2<f32>,
    img_size: vec2<u32>,
    tile_bounds: vec2<u32>,   // tiles in x and y
    background: vec4<f32>,    // rgb: uniform colour behind the map; w = 1: add the per-pixel backdrop
    clamp_lim: vec2<f32>,     // 1.3 · tan(fov/2) in x and y (3DGS's frustum clamp for J)
    num_gaussians: u32,
    capacity: u32,
}

// The linear invocation index of a 1-D launch that may have been split into a 2-D grid.
fn linear_id(gid: vec3<u32>, nwg: vec3<u32>, wg_size: u32) -> u32 {
    return gid.y * (nwg.x * wg_size) + gid.x;
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

fn is_finite(x: f32) -> bool {
    // NaN fails every comparison; infinities exceed the largest finite f32.
    return abs(x) <= 3.4028234e38;
}

// What project_forward and project_backward both evaluate for one Gaussian, in one place so
// the backward pass differentiates exactly the arithmetic the forward pass drew with.
struct Projection {
    p: vec3<f32>,          // camera-frame mean
    r: mat3x3<f32>,        // rotation of the normalised quaternion
    scale: vec3<f32>,      // exp(log-scale)
    wm: mat3x3<f32>,       // W·R·S (W: rotation of T_cw)
    j0: vec3<f32>,         // rows of J, with 3DGS's clamp of x/z and y/z
    j1: vec3<f32>,
    uc: f32,               // clamped x/z and y/z
    vc: f32,
    cov2d: vec3<f32>,      // Σ' = (a, b, c), dilated
    det: f32,
    mean2d: vec2<f32>,
}

fn project_gaussian(c: Camera, mean: vec3<f32>, log_scale: vec3<f32>, qn: vec4<f32>) -> Projection {
    var o: Projection;
    o.p = (c.viewmat * vec4<f32>(mean, 1.0)).xyz;
    o.r = quat_to_mat(qn);
    o.scale = exp(log_scale);
    let m = mat3x3<f32>(o.r[0] * o.scale.x, o.r[1] * o.scale.y, o.r[2] * o.scale.z);
    let w = mat3x3<f32>(c.viewmat[0].xyz, c.viewmat[1].xyz, c.viewmat[2].xyz);
    o.wm = w * m;
    let rz = 1.0 / o.p.z;
    o.uc = clamp(o.p.x * rz, -c.clamp_lim.x, c.clamp_lim.x);
    o.vc = clamp(o.p.y * rz, -c.clamp_lim.y, c.clamp_lim.y);
    o.j0 = vec3<f32>(c.focal.x * rz, 0.0, -c.focal.x * o.uc * rz);
    o.j1 = vec3<f32>(0.0, c.focal.y * rz, -c.focal.y * o.vc * rz);
    // Σ' = (J W M)(J W M)ᵀ + 0.3 I from the rows r0, r1 of J W M; its determinant as
    // |r0 × r1|² + 0.3 (|r0|² + |r1|²) + 0.09 (Cauchy–Binet) has no cancellation, unlike
    // a·c − b², which loses all precision for needle-like Gaussians in f32.
    let r0 = transpose(o.wm) * o.j0;
    let r1 = transpose(o.wm) * o.j1;
    let a0 = dot(r0, r0);
    let c0 = dot(r1, r1);
    o.cov2d = vec3<f32>(a0 + COV_DILATION, dot(r0, r1), c0 + COV_DILATION);
    let rx = cross(r0, r1);
    o.det = dot(rx, rx) + COV_DILATION * (a0 + c0) + COV_DILATION * COV_DILATION;
    o.mean2d = vec2<f32>(c.focal.x * o.p.x * rz + c.principal.x, c.focal.y * o.p.y * rz + c.principal.y);
    return o;
}

// Rotation matrix of a unit quaternion (x, y, z, w).
fn quat_to_mat(q: vec4<f32>) -> mat3x3<f32> {
    let x = q.x; let y = q.y; let z = q.z; let w = q.w;
    // Columns of R.
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}
