// Loss, pass 4 (loss_common.wgsl): the vertical blur of pass 3's planes and the gradient.
//
// Bindings:
//   1 render, 2 target_planes  (loss_inputs.wgsl)
//   3 blurred_h    storage read  the 9 partial planes blurred horizontally (loss_blur_v.wgsl)
//   4 v_render     storage rw    4 planes: dL/d(r, g, b, depth)
//   5 pixel_terms  storage rw    writes the exposure columns (e_00 … e_23: dL/dE for
//                                E = [M | t], row by row) and the depth scale and
//                                offset's (d_s, d_o)

#import common
#import loss_common
#import loss_inputs
#import loss_blur_v

@group(0) @binding(4) var<storage, read_write> v_render: array<f32>;
@group(0) @binding(5) var<storage, read_write> pixel_terms: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let inv_n = 1.0 / (3.0 * f32(hw));
    let col = vec4<f32>(render[p], render[hw + p], render[2u * hw + p], 1.0);
    let xp = exposed(p, hw);
    // x = M·C + t: dL/dC = Mᵀ·dL/dx, dL/dE[c] = dL/dx[c]·(C, 1).
    var v_col = vec3<f32>(0.0);
    for (var c = 0u; c < 3u; c++) {
        let x = xp[c];
        let y = target_planes[c * hw + p];
        let b1 = blur_v_at(3u * c, p, hw);
        let b2 = blur_v_at(3u * c + 1u, p, hw);
        let b3 = blur_v_at(3u * c + 2u, p, hw);
        let v_x = lp.w_l1 * sign(x - y) * inv_n - lp.w_ssim * inv_n * (b1 + 2.0 * x * b2 + y * b3);
        v_col += v_x * lp.exposure[c].xyz;
        for (var k = 0u; k < 4u; k++) {
            pixel_terms[PIXEL_TERMS * p + 1u + 4u * c + k] = v_x * col[k];
        }
    }
    for (var c = 0u; c < 3u; c++) {
        v_render[c * hw + p] = v_col[c];
    }
    let dt = target_planes[3u * hw + p];
    var v_d = 0.0;
    if (dt > 0.0) {
        let target_depth = lp.depth_scale * dt + lp.depth_offset;
        v_d = lp.w_depth * sign(render[3u * hw + p] - target_depth) * lp.inv_valid_depth;
    }
    v_render[3u * hw + p] = v_d;
    // The target s·D* + o moves against the render: dL/ds = −v_d·D*, dL/do = −v_d.
    pixel_terms[PIXEL_TERMS * p + 13u] = -v_d * dt;
    pixel_terms[PIXEL_TERMS * p + 14u] = -v_d;
}
