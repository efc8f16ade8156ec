// Loss, pass 2 (loss_common.wgsl): the vertical blur of pass 1's planes, SSIM's partials and
// each pixel's loss.
//
// Bindings:
//   1 render, 2 target_planes  (loss_inputs.wgsl)
//   3 blurred_h    storage read  pass 1's 15 planes (loss_blur_v.wgsl)
//   4 partials     storage rw    9 planes: plane 3c + (0 ∂S/∂μx, 1 ∂S/∂E_xx, 2 ∂S/∂E_xy)
//   5 pixel_terms  storage rw    5 per pixel (loss, e_a, e_b, d_s, d_o): writes the loss column

#import common
#import loss_common
#import loss_inputs
#import loss_blur_v

@group(0) @binding(4) var<storage, read_write> partials: array<f32>;
@group(0) @binding(5) var<storage, read_write> pixel_terms: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let inv_n = 1.0 / (3.0 * f32(hw));
    var loss = 0.0;
    let xp = exposed(p, hw);
    for (var c = 0u; c < 3u; c++) {
        let x = xp[c];
        let y = target_planes[c * hw + p];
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
        partials[(3u * c) * hw + p] = (d_num * den - num * d_den) / (den * den);
        partials[(3u * c + 1u) * hw + p] = -s / c_den;
        partials[(3u * c + 2u) * hw + p] = 2.0 * l_num / den;
        loss += (lp.w_l1 * abs(x - y) + lp.w_ssim * (1.0 - s)) * inv_n;
    }
    let dt = target_planes[3u * hw + p];
    if (dt > 0.0) {
        let target_depth = lp.depth_scale * dt + lp.depth_offset;
        loss += lp.w_depth * abs(render[3u * hw + p] - target_depth) * lp.inv_valid_depth;
    }
    pixel_terms[PIXEL_TERMS * p] = loss;
}
