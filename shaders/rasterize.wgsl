// Forward rasterization of 16×16 tiles: front-to-back α-blending of each tile's depth-ordered
// intersections (paper Eq. 3 for colour and depth).
//
// One workgroup per tile, one invocation per two pixels; intersections are staged through
// workgroup memory in batches of 256.
//
// Bindings:
//   0 camera               uniform Camera
//   1 ranges               storage read  u32[2 * tiles]  [start, end) into the tile-sorted list
//   2 isect_from_sorted    storage read  u32[M]          unsorted entry of each sorted position
//   3 gaussian_from_isect  storage read  u32[M]          Gaussian of each unsorted entry
//   4 projected            storage read  vec4<f32>[3 N]  (common.wgsl)
//   5 render               storage rw    f32[RENDER_PLANES · H · W]  r, g, b, depth, alpha (1 − T)
//   6 final_t              storage rw    f32[H * W]      transmittance after the last contributor
//   7 last_contrib         storage rw    u32[H * W]      1 + position (within the tile's range)
//                                                        of the last blended entry; 0 when none
//   8 backdrop             storage read  f32[3 * H * W]  per-pixel background r, g, b (planar),
//                                                        read only when cam.background.w = 1
//   9 main_gaussian        storage rw    u32[H * W]      the Gaussian of the largest blending
//                                                        weight αᵢTᵢ (the pixel's main
//                                                        contributor; the first on ties);
//                                                        NO_GAUSSIAN where none blended
//
// Per pixel: α = min(0.99, o·exp(−power)); entries with power < 0 or α < 1/255 are skipped;
// the entry that would take T below 1e-4 ends the pixel and is not blended (as 3DGS).
// Output colour C = Σ cᵢαᵢTᵢ + T·(background + backdrop), depth D = Σ zᵢαᵢTᵢ: the backdrop (a
// far-field model's colour along each pixel's ray, splat::far) adds nothing to depth.

#import common

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read> isect_from_sorted: array<u32>;
@group(0) @binding(3) var<storage, read> gaussian_from_isect: array<u32>;
@group(0) @binding(4) var<storage, read> projected: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> render: array<f32>;
@group(0) @binding(6) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> last_contrib: array<u32>;
@group(0) @binding(8) var<storage, read> backdrop: array<f32>;
@group(0) @binding(9) var<storage, read_write> main_gaussian: array<u32>;

const NO_GAUSSIAN: u32 = 0xffffffffu;

var<workgroup> s_xy_z_o: array<vec4<f32>, 256>;
var<workgroup> s_conic: array<vec4<f32>, 256>;
var<workgroup> s_color: array<vec4<f32>, 256>;
var<workgroup> s_id: array<u32, 256>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> all_done: u32;

// Each invocation shades two pixels of the tile, rows y and y + 8: on SIMD-on-CPU drivers
// (lavapipe) this halves the per-invocation loop and shared-memory overhead per pixel.
@compute @workgroup_size(16, 8, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let tile = wid.y * cam.tile_bounds.x + wid.x;
    let px = wid.x * TILE_SIZE + lid3.x;
    let py0 = wid.y * TILE_SIZE + lid3.y;
    let py1 = py0 + 8u;
    let inside0 = px < cam.img_size.x && py0 < cam.img_size.y;
    let inside1 = px < cam.img_size.x && py1 < cam.img_size.y;
    let pixf0 = vec2<f32>(f32(px) + 0.5, f32(py0) + 0.5);
    let pixf1 = vec2<f32>(f32(px) + 0.5, f32(py1) + 0.5);
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);

    if (lid == 0u) {
        atomicStore(&done_count, 0u);
    }
    workgroupBarrier();
    var done0 = !inside0;
    var done1 = !inside1;
    if (done0 && done1) {
        atomicAdd(&done_count, 1u);
    }

    var t0 = 1.0;
    var t1 = 1.0;
    var color0 = vec3<f32>(0.0);
    var color1 = vec3<f32>(0.0);
    var depth0 = 0.0;
    var depth1 = 0.0;
    var last0 = 0u;
    var last1 = 0u;
    var best_w0 = 0.0;
    var best_w1 = 0.0;
    var main0 = NO_GAUSSIAN;
    var main1 = NO_GAUSSIAN;
    for (var batch = start; batch < end; batch += 256u) {
        workgroupBarrier();
        if (lid == 0u) {
            all_done = select(0u, 1u, atomicLoad(&done_count) == 128u);
        }
        if (workgroupUniformLoad(&all_done) == 1u) {
            break;
        }
        for (var k = lid; k < 256u; k += 128u) {
            let e = batch + k;
            if (e < end) {
                let g = gaussian_from_isect[isect_from_sorted[e]];
                s_xy_z_o[k] = projected[PROJ_STRIDE * g];
                s_conic[k] = projected[PROJ_STRIDE * g + 1u];
                s_color[k] = projected[PROJ_STRIDE * g + 2u];
                s_id[k] = g;
            }
        }
        workgroupBarrier();
        let n = min(256u, end - batch);
        for (var j = 0u; j < n; j++) {
            if (done0 && done1) {
                continue;
            }
            let xyzo = s_xy_z_o[j];
            let con4 = s_conic[j];
            let c = s_color[j].xyz;
            if (!done0) {
                let d = pixf0 - xyzo.xy;
                let power = 0.5 * (con4.x * d.x * d.x + con4.z * d.y * d.y) + con4.y * d.x * d.y;
                if (power >= 0.0 && power <= con4.w) {
                    let alpha = min(ALPHA_MAX, xyzo.w * exp(-power));
                    if (alpha >= ALPHA_MIN) {
                        let test_t = t0 * (1.0 - alpha);
                        if (test_t < T_MIN) {
                            done0 = true;
                        } else {
                            let w = alpha * t0;
                            color0 += c * w;
                            depth0 += xyzo.z * w;
                            t0 = test_t;
                            last0 = batch - start + j + 1u;
                            if (w > best_w0) {
                                best_w0 = w;
                                main0 = s_id[j];
                            }
                        }
                    }
                }
            }
            if (!done1) {
                let d = pixf1 - xyzo.xy;
                let power = 0.5 * (con4.x * d.x * d.x + con4.z * d.y * d.y) + con4.y * d.x * d.y;
                if (power >= 0.0 && power <= con4.w) {
                    let alpha = min(ALPHA_MAX, xyzo.w * exp(-power));
                    if (alpha >= ALPHA_MIN) {
                        let test_t = t1 * (1.0 - alpha);
                        if (test_t < T_MIN) {
                            done1 = true;
                        } else {
                            let w = alpha * t1;
                            color1 += c * w;
                            depth1 += xyzo.z * w;
                            t1 = test_t;
                            last1 = batch - start + j + 1u;
                            if (w > best_w1) {
                                best_w1 = w;
                                main1 = s_id[j];
                            }
                        }
                    }
                }
            }
            if (done0 && done1) {
                atomicAdd(&done_count, 1u);
            }
        }
    }
    let hw = cam.img_size.x * cam.img_size.y;
    if (inside0) {
        let p0 = py0 * cam.img_size.x + px;
        write_pixel(p0, hw, color0 + t0 * background_at(p0, hw), depth0, t0, last0, main0);
    }
    if (inside1) {
        let p1 = py1 * cam.img_size.x + px;
        write_pixel(p1, hw, color1 + t1 * background_at(p1, hw), depth1, t1, last1, main1);
    }
}

fn background_at(p: u32, hw: u32) -> vec3<f32> {
    var b = cam.background.xyz;
    if (cam.background.w > 0.5) {
        b += vec3<f32>(backdrop[p], backdrop[hw + p], backdrop[2u * hw + p]);
    }
    return b;
}

fn write_pixel(p: u32, hw: u32, c: vec3<f32>, depth: f32, t: f32, last: u32, main_g: u32) {
    render[p] = c.x;
    render[hw + p] = c.y;
    render[2u * hw + p] = c.z;
    render[3u * hw + p] = depth;
    render[4u * hw + p] = 1.0 - t;
    final_t[p] = t;
    last_contrib[p] = last;
    main_gaussian[p] = main_g;
}
