// Forward rasterization of 16×16 tiles: front-to-back α-blending of each tile's depth-ordered
// intersections (paper Eq. 3 for colour and depth).
//
// One workgroup per tile, one invocation per pixel; intersections are staged through
// workgroup memory in batches of 256.
//
// Bindings:
//   0 camera        uniform Camera
//   1 ranges        storage read  u32[2 * tiles]     [start, end) into the tile-sorted list
//   2 sorted_vals   storage read  u32[M]             unsorted entry index of each sorted entry
//   3 isect_gid     storage read  u32[M]             Gaussian of each unsorted entry
//   4 projected     storage read  vec4<f32>[3 N]     (common.wgsl)
//   5 render        storage rw    f32[5 * H * W]     planes: r, g, b, depth, alpha (1 − T)
//   6 final_t       storage rw    f32[H * W]         transmittance after the last contributor
//   7 last_contrib  storage rw    u32[H * W]         1 + position (within the tile's range) of
//                                                    the last blended entry; 0 when none
//
// Per pixel: α = min(0.99, o·exp(−power)); entries with power < 0 or α < 1/255 are skipped;
// the entry that would take T below 1e-4 ends the pixel and is not blended (as 3DGS).
// Output colour C = Σ cᵢαᵢTᵢ + T·background, depth D = Σ zᵢαᵢTᵢ.

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read> sorted_vals: array<u32>;
@group(0) @binding(3) var<storage, read> isect_gid: array<u32>;
@group(0) @binding(4) var<storage, read> projected: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> render: array<f32>;
@group(0) @binding(6) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> last_contrib: array<u32>;

var<workgroup> s_xy_z_o: array<vec4<f32>, 256>;
var<workgroup> s_conic: array<vec4<f32>, 256>;
var<workgroup> s_color: array<vec4<f32>, 256>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> all_done: u32;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let tile = wid.y * cam.tile_bounds.x + wid.x;
    let px = wid.x * TILE_SIZE + lid3.x;
    let py = wid.y * TILE_SIZE + lid3.y;
    let inside = px < cam.img_size.x && py < cam.img_size.y;
    let pix = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);

    if (lid == 0u) {
        atomicStore(&done_count, 0u);
    }
    workgroupBarrier();
    var done = !inside;
    if (done) {
        atomicAdd(&done_count, 1u);
    }

    var t = 1.0;
    var color = vec3<f32>(0.0);
    var depth = 0.0;
    var last = 0u;
    for (var batch = start; batch < end; batch += 256u) {
        workgroupBarrier();
        if (lid == 0u) {
            all_done = select(0u, 1u, atomicLoad(&done_count) == 256u);
        }
        if (workgroupUniformLoad(&all_done) == 1u) {
            break;
        }
        let e = batch + lid;
        if (e < end) {
            let g = isect_gid[sorted_vals[e]];
            s_xy_z_o[lid] = projected[PROJ_STRIDE * g];
            s_conic[lid] = projected[PROJ_STRIDE * g + 1u];
            s_color[lid] = projected[PROJ_STRIDE * g + 2u];
        }
        workgroupBarrier();
        let n = min(256u, end - batch);
        for (var j = 0u; j < n && !done; j++) {
            let xyzo = s_xy_z_o[j];
            let con4 = s_conic[j];
            let con = con4.xyz;
            let d = pix - xyzo.xy;
            let power = 0.5 * (con.x * d.x * d.x + con.z * d.y * d.y) + con.y * d.x * d.y;
            if (power < 0.0 || power > con4.w) {
                continue;
            }
            let alpha = min(ALPHA_MAX, xyzo.w * exp(-power));
            if (alpha < ALPHA_MIN) {
                continue;
            }
            let test_t = t * (1.0 - alpha);
            if (test_t < T_MIN) {
                done = true;
                atomicAdd(&done_count, 1u);
                break;
            }
            let w = alpha * t;
            color += s_color[j].xyz * w;
            depth += xyzo.z * w;
            t = test_t;
            last = batch - start + j + 1u;
        }
    }
    if (inside) {
        let hw = cam.img_size.x * cam.img_size.y;
        let p = py * cam.img_size.x + px;
        let c = color + t * cam.background.xyz;
        render[p] = c.x;
        render[hw + p] = c.y;
        render[2u * hw + p] = c.z;
        render[3u * hw + p] = depth;
        render[4u * hw + p] = 1.0 - t;
        final_t[p] = t;
        last_contrib[p] = last;
    }
}
