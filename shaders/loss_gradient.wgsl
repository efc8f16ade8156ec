// Loss, pass 4 (loss_common.wgsl): the vertical blur of pass 3's planes and the gradient.
//
// Bindings:
//   1 render, 2 target_planes  (loss_inputs.wgsl)
//   3 blurred_h    storage read  the 9 partial planes blurred horizontally (loss_blur_v.wgsl)
//   4 v_render     storage rw    4 planes: dL/d(r, g, b, depth)
//   5 pixel_terms  storage rw    writes the exposure columns (e_a, e_b) and the depth
//                                scale and offset's (d_s, d_o)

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
    var e_a = 0.0;
    var e_b = 0.0;
    for (var c = 0u; c < 3u; c++) {
        let col = render[c * hw + p];
        let x = lp.exp_a * col + lp.b;
        let y = target_planes[c * hw + p];
        let b1 = blur_v_at(3u * c, p, hw);
        let b2 = blur_v_at(3u * c + 1u, p, hw);
        let b3 = blur_v_at(3u * c + 2u, p, hw);
        let v_x = lp.w_l1 * sign(x - y) * inv_n - lp.w_ssim * inv_n * (b1 + 2.0 * x * b2 + y * b3);
        v_render[c * hw + p] = v_x * lp.exp_a;
        e_a += v_x * lp.exp_a * col;
        e_b += v_x;
    }
    let dt = target_planes[3u * hw + p];
    var v_d = 0.0;
    if (dt > 0.0) {
        let target_depth = lp.depth_scale * dt + lp.depth_offset;
        v_d = lp.w_depth * sign(render[3u * hw + p] - target_depth) * lp.inv_valid_depth;
    }
    v_render[3u * hw + p] = v_d;
    pixel_terms[PIXEL_TERMS * p + 1u] = e_a;
    pixel_terms[PIXEL_TERMS * p + 2u] = e_b;
    // The target s·D* + o moves against the render: dL/ds = −v_d·D*, dL/do = −v_d.
    pixel_terms[PIXEL_TERMS * p + 3u] = -v_d * dt;
    pixel_terms[PIXEL_TERMS * p + 4u] = -v_d;
}
