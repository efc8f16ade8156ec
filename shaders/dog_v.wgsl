// DoG placement probability, second pass, once per source (the formulas and bindings: dog_common.wgsl).

#import common
#import dog_common

// Vertical pass, the DoG magnitude and the border: B of this source into terms[term].
@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, WG_1D);
    if (p >= hw) {
        return;
    }
    let x = p % dp.width;
    let y = p / dp.width;
    let inside = x >= dp.border && x + dp.border < dp.width
        && y >= dp.border && y + dp.border < dp.height;
    var val = 0.0;
    if (inside && valid_at(p)) {
        var num1: array<f32, MAX_PLANES>;
        var num2: array<f32, MAX_PLANES>;
        for (var k = 0u; k < MAX_PLANES; k++) {
            num1[k] = 0.0;
            num2[k] = 0.0;
        }
        var den1 = 0.0;
        var den2 = 0.0;
        let r = i32(max(dp.r1, dp.r2));
        for (var d = -r; d <= r; d++) {
            let ys = i32(y) + d;
            if (ys < 0 || ys >= i32(dp.height)) {
                continue;
            }
            let q = u32(ys) * dp.width + x;
            let ad = u32(abs(d));
            let w1 = tap1(ad);
            let w2 = tap2(ad);
            den1 += w1 * tmp[(2u * dp.planes) * hw + q];
            den2 += w2 * tmp[(2u * dp.planes + 1u) * hw + q];
            for (var k = 0u; k < dp.planes; k++) {
                num1[k] += w1 * tmp[(2u * k) * hw + q];
                num2[k] += w2 * tmp[(2u * k + 1u) * hw + q];
            }
        }
        // The centre pixel is valid, so both denominators hold at least g(0)² > 0.
        var signed = 0.0;
        for (var k = 0u; k < dp.planes; k++) {
            let d = num1[k] / den1 - num2[k] / den2;
            val += abs(d);
            signed += d;
        }
        if (dp.sum_first == 1u) {
            val = abs(signed);
        }
    }
    terms[dp.term * hw + p] = val;
}
