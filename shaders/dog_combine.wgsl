// DoG placement probability, last pass, once (the formulas and bindings: dog_common.wgsl).

#import common
#import dog_common

// Disc smoothing of each term, per-term clamp, and the combination.
@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, WG_1D);
    if (p >= hw) {
        return;
    }
    let x = i32(p % dp.width);
    let y = i32(p / dp.width);
    let rd = i32(dp.disc_radius);
    let lim = rd * (rd + 1);   // dx² + dy² ≤ (R + ½)² for integers
    var s_img = 0.0;
    var s_dep = 0.0;
    var s_ren = 0.0;
    for (var dy = -rd; dy <= rd; dy++) {
        let ys = y + dy;
        if (ys < 0 || ys >= i32(dp.height)) {
            continue;
        }
        for (var dx = -rd; dx <= rd; dx++) {
            let xs = x + dx;
            if (xs < 0 || xs >= i32(dp.width) || dx * dx + dy * dy > lim) {
                continue;
            }
            let q = u32(ys) * dp.width + u32(xs);
            s_img += terms[TERM_IMAGE * hw + q];
            if (dp.use_depth != 0u) {
                s_dep += terms[TERM_DEPTH * hw + q];
            }
            s_ren += terms[TERM_RENDER * hw + q];
        }
    }
    s_img = clamp(s_img * dp.inv_disc_count, 0.0, 1.0);
    s_dep = clamp(s_dep * dp.inv_disc_count, 0.0, 1.0);
    s_ren = clamp(s_ren * dp.inv_disc_count, 0.0, 1.0);
    out[p] = clamp(dp.gain * (s_img + s_dep - s_ren), 0.0, 1.0);
}
