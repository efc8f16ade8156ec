// Shared constants and helpers, prepended to every stage (see gpu::with_common).
// The numerics are the usual 3DGS ones (gsplat / the original CUDA rasterizer).

const TILE_SIZE: u32 = 16u;
const NEAR_PLANE: f32 = 0.01;
const ALPHA_MIN: f32 = 0.003921568627; // 1/255: weaker contributions are skipped
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;                // a pixel stops once transmittance would drop below
const COV_DILATION: f32 = 0.3;          // added to the 2D covariance's diagonal (low-pass)

// Number of f32 components per Gaussian in the parameter buffer, stored component-major:
// params[c * capacity + i]. c: 0-2 mean, 3-5 log-scale, 6-9 quaternion (x, y, z, w),
// 10-12 colour RGB, 13 opacity logit.
const NUM_PARAMS: u32 = 14u;

// Projected Gaussian, three vec4 per Gaussian:
//   [0] = (mean2d.x, mean2d.y, depth z, opacity)
//   [1] = (conic A, conic B, conic C, ln(255·o))   power = ½(A dx² + C dy²) + B dx dy;
//         beyond power > ln(255·o), α < 1/255: kernels skip the exp there
//   [2] = (r, g, b, unused)
const PROJ_STRIDE: u32 = 3u;

// Per-intersection gradient slot written by rasterize_backward, reduced by project_backward:
//   v_mean2d (2), v_conic (3), v_colour (3), v_opacity (1, activated), v_depth (1)
const SLOT_STRIDE: u32 = 10u;

// Camera and frame constants shared by the rasterizer stages.
struct Camera {
    viewmat: mat4x4<f32>,     // T_cw, column-major
    focal: vec2<f32>,
    principal: vec2<f32>,
    img_size: vec2<u32>,
    tile_bounds: vec2<u32>,   // tiles in x and y
    background: vec4<f32>,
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
