// Backward rasterization: per-tile replay, back to front, of what rasterize.wgsl blended.
//
// Three variants, chosen per adapter by the definitions splat::raster passes (gpu::shader):
//   (none)                   slots: each intersection owns one gradient slot; the sum over the
//                            tile's pixels goes in with a fixed-order reduction in workgroup
//                            memory (deterministic, no float atomics, two barriers per
//                            intersection)
//   FLOAT_ATOMICS            each pixel atomicAdds its contribution into the slot
//                            (SHADER_FLOAT32_ATOMIC); slots must be zeroed first; order within
//                            a slot may vary on real GPUs
//   FLOAT_ATOMICS SUBGROUPS  the subgroup's pixels are summed with subgroupAdd and one lane
//                            atomicAdds (SHADER_FLOAT32_ATOMIC + SUBGROUP; naga wants a 1-D
//                            workgroup for it)
// project_backward.wgsl then sums each Gaussian's slots in a fixed order.
//
// Bindings:
//   0 camera               uniform Camera
//   1 ranges               storage read  u32[2 * tiles]
//   2 isect_from_sorted    storage read  u32[M]  entry (= gradient slot) at each sorted position
//   3 gaussian_from_isect  storage read  u32[M]
//   4 projected            storage read  vec4<f32>[3 N]
//   5 final_t              storage read  f32[H * W]
//   6 last_contrib         storage read  u32[H * W]
//   7 v_render             storage read  f32[GRAD_PLANES · H · W]  dL/d(r, g, b, depth), planar
//   8 slots                storage rw    f32[SLOT_STRIDE * M] (atomic<f32> with FLOAT_ATOMICS)
//   9 backdrop             storage read  f32[3 * H * W]  as rasterize.wgsl's (cam.background.w = 1)
//
// With T_i the transmittance in front of entry i and S_i = Σ_{k>i} c_k α_k T_k + T_final·bg
// (bg: the uniform background plus the pixel's backdrop):
//   ∂C/∂c_i = α_i T_i,  ∂C/∂α_i = c_i T_i − S_i / (1 − α_i)   (likewise for depth, bg = 0),
// and T_i is recovered back to front as T_{i+1} / (1 − α_i).

#import common

@group(0) @binding(0) var<uniform> cam: Camera;
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read> isect_from_sorted: array<u32>;
@group(0) @binding(3) var<storage, read> gaussian_from_isect: array<u32>;
@group(0) @binding(4) var<storage, read> projected: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> final_t: array<f32>;
@group(0) @binding(6) var<storage, read> last_contrib: array<u32>;
@group(0) @binding(7) var<storage, read> v_render: array<f32>;
@group(0) @binding(9) var<storage, read> backdrop: array<f32>;

#ifdef FLOAT_ATOMICS
@group(0) @binding(8) var<storage, read_write> slots: array<atomic<f32>>;
const BATCH: u32 = 256u;
#else
@group(0) @binding(8) var<storage, read_write> slots: array<f32>;
const BATCH: u32 = 64u;
const TILE_PIXELS: u32 = 256u;  // 16×16
// Per-pixel contributions, component c of pixel p at c * TILE_PIXELS + p (the slot order).
var<workgroup> red: array<f32, SLOT_STRIDE * TILE_PIXELS>;
var<workgroup> red2: array<f32, SLOT_STRIDE * 16u>;  // partial sums (one per row of 16)
#endif

var<workgroup> s_xy_z_o: array<vec4<f32>, BATCH>;
var<workgroup> s_conic: array<vec4<f32>, BATCH>;
var<workgroup> s_color: array<vec4<f32>, BATCH>;
var<workgroup> s_slot: array<u32, BATCH>;

#ifdef SUBGROUPS
@compute @workgroup_size(TILE_SIZE * TILE_SIZE)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32,
        @builtin(subgroup_invocation_id) sg_lane: u32) {
    let lid3 = vec2<u32>(lid % TILE_SIZE, lid / TILE_SIZE);
#else
@compute @workgroup_size(16, 16, 1)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
#endif
    let tile = wid.y * cam.tile_bounds.x + wid.x;
    let px = wid.x * TILE_SIZE + lid3.x;
    let py = wid.y * TILE_SIZE + lid3.y;
    let inside = px < cam.img_size.x && py < cam.img_size.y;
    let pix = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    let start = ranges[2u * tile];
    let end = max(ranges[2u * tile + 1u], start);

    let hw = cam.img_size.x * cam.img_size.y;
    var t = 1.0;
    var last = 0u;
    var v_c = vec3<f32>(0.0);
    var v_d = 0.0;
    var bg = cam.background.xyz;
    if (inside) {
        let p = py * cam.img_size.x + px;
        t = final_t[p];
        last = last_contrib[p];
        v_c = vec3<f32>(v_render[p], v_render[hw + p], v_render[2u * hw + p]);
        v_d = v_render[3u * hw + p];
        if (cam.background.w > 0.5) {
            bg += vec3<f32>(backdrop[p], backdrop[hw + p], backdrop[2u * hw + p]);
        }
    }
    var acc_c = t * bg;
    var acc_d = 0.0;

    var batch_end = end;
    while (batch_end > start) {
        let batch_start = select(start, batch_end - BATCH, batch_end - start > BATCH);
        let n = batch_end - batch_start;
        workgroupBarrier();
        if (lid < n) {
            let e = batch_start + lid;
            let slot = isect_from_sorted[e];
            let g = gaussian_from_isect[slot];
            s_xy_z_o[lid] = projected[PROJ_STRIDE * g];
            s_conic[lid] = projected[PROJ_STRIDE * g + 1u];
            s_color[lid] = projected[PROJ_STRIDE * g + 2u];
            s_slot[lid] = slot;
        }
        workgroupBarrier();
        for (var jj = 0u; jj < n; jj++) {
            let j = n - 1u - jj;
            var g_xy = vec2<f32>(0.0);
            var g_conic = vec3<f32>(0.0);
            var g_color = vec3<f32>(0.0);
            var g_o = 0.0;
            var g_z = 0.0;
            var contributed = false;
            let pos = batch_start + j - start;
            if (inside && pos < last) {
                let xyzo = s_xy_z_o[j];
                let con4 = s_conic[j];
                let con = con4.xyz;
                let d = pix - xyzo.xy;
                let power = 0.5 * (con.x * d.x * d.x + con.z * d.y * d.y) + con.y * d.x * d.y;
                // The same skip tests as the forward pass, in the same order.
                var gauss = 0.0;
                if (power >= 0.0 && power <= con4.w) {
                    gauss = exp(-power);
                }
                let raw_alpha = xyzo.w * gauss;
                let alpha = min(ALPHA_MAX, raw_alpha);
                if (power >= 0.0 && power <= con4.w && alpha >= ALPHA_MIN) {
                    contributed = true;
                    let one_minus = 1.0 - alpha;
                    t = t / one_minus;
                    let w = alpha * t;
                    let c = s_color[j].xyz;
                    g_color = w * v_c;
                    g_z = w * v_d;
                    let inv = 1.0 / one_minus;
                    let v_alpha = dot(c * t - acc_c * inv, v_c) + (xyzo.z * t - acc_d * inv) * v_d;
                    acc_c += c * w;
                    acc_d += xyzo.z * w;
                    if (raw_alpha < ALPHA_MAX) {
                        g_o = v_alpha * gauss;
                        // ∂α/∂power = −α
                        let v_power = -v_alpha * alpha;
                        g_conic = v_power * vec3<f32>(0.5 * d.x * d.x, d.x * d.y, 0.5 * d.y * d.y);
                        // d = pix − mean: ∂power/∂mean = −(A dx + B dy, B dx + C dy)
                        g_xy = -v_power * vec2<f32>(con.x * d.x + con.y * d.y, con.y * d.x + con.z * d.y);
                    }
                }
            }
#ifdef FLOAT_ATOMICS
#ifdef SUBGROUPS
            if (subgroupAny(contributed)) {
                let xy = vec2<f32>(subgroupAdd(g_xy.x), subgroupAdd(g_xy.y));
                let conic = vec3<f32>(subgroupAdd(g_conic.x), subgroupAdd(g_conic.y), subgroupAdd(g_conic.z));
                let color = vec3<f32>(subgroupAdd(g_color.x), subgroupAdd(g_color.y), subgroupAdd(g_color.z));
                let o = subgroupAdd(g_o);
                let z = subgroupAdd(g_z);
                if (sg_lane == 0u) {
                    let base = SLOT_STRIDE * s_slot[j];
                    atomicAdd(&slots[base], xy.x);
                    atomicAdd(&slots[base + 1u], xy.y);
                    atomicAdd(&slots[base + 2u], conic.x);
                    atomicAdd(&slots[base + 3u], conic.y);
                    atomicAdd(&slots[base + 4u], conic.z);
                    atomicAdd(&slots[base + 5u], color.x);
                    atomicAdd(&slots[base + 6u], color.y);
                    atomicAdd(&slots[base + 7u], color.z);
                    atomicAdd(&slots[base + 8u], o);
                    atomicAdd(&slots[base + 9u], z);
                }
            }
#else
            if (contributed) {
                let base = SLOT_STRIDE * s_slot[j];
                atomicAdd(&slots[base], g_xy.x);
                atomicAdd(&slots[base + 1u], g_xy.y);
                atomicAdd(&slots[base + 2u], g_conic.x);
                atomicAdd(&slots[base + 3u], g_conic.y);
                atomicAdd(&slots[base + 4u], g_conic.z);
                atomicAdd(&slots[base + 5u], g_color.x);
                atomicAdd(&slots[base + 6u], g_color.y);
                atomicAdd(&slots[base + 7u], g_color.z);
                atomicAdd(&slots[base + 8u], g_o);
                atomicAdd(&slots[base + 9u], g_z);
            }
#endif
#else
            red[0u * TILE_PIXELS + lid] = g_xy.x;
            red[1u * TILE_PIXELS + lid] = g_xy.y;
            red[2u * TILE_PIXELS + lid] = g_conic.x;
            red[3u * TILE_PIXELS + lid] = g_conic.y;
            red[4u * TILE_PIXELS + lid] = g_conic.z;
            red[5u * TILE_PIXELS + lid] = g_color.x;
            red[6u * TILE_PIXELS + lid] = g_color.y;
            red[7u * TILE_PIXELS + lid] = g_color.z;
            red[8u * TILE_PIXELS + lid] = g_o;
            red[9u * TILE_PIXELS + lid] = g_z;
            workgroupBarrier();
            if (lid < SLOT_STRIDE * 16u) {
                let comp = lid / 16u;
                let part = lid % 16u;
                let base = comp * TILE_PIXELS + part * 16u;
                var sum = 0.0;
                for (var k = 0u; k < 16u; k++) {
                    sum += red[base + k];
                }
                red2[lid] = sum;
            }
            workgroupBarrier();
            if (lid < SLOT_STRIDE) {
                var sum = 0.0;
                for (var k = 0u; k < 16u; k++) {
                    sum += red2[lid * 16u + k];
                }
                slots[SLOT_STRIDE * s_slot[j] + lid] = sum;
            }
#endif
        }
        batch_end = batch_start;
    }
}
