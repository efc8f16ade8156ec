// DoG placement probability, first pass, once per source (the formulas and bindings: dog_common.wgsl).

#import common
#import dog_common

// Horizontal pass of both blurs and of their masks' weights.
@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = dp.width * dp.height;
    let p = linear_id(gid, nwg, WG_1D);
    if (p >= hw) {
        return;
    }
    let x = i32(p % dp.width);
    let row = p - u32(x);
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
        let xs = x + d;
        if (xs < 0 || xs >= i32(dp.width)) {
            continue;
        }
        let q = row + u32(xs);
        if (!valid_at(q)) {
            continue;
        }
        let ad = u32(abs(d));
        let w1 = tap1(ad);
        let w2 = tap2(ad);
        den1 += w1;
        den2 += w2;
        for (var k = 0u; k < dp.planes; k++) {
            let v = src[dp.src_offset + k * hw + q];
            num1[k] += w1 * v;
            num2[k] += w2 * v;
        }
    }
    for (var k = 0u; k < dp.planes; k++) {
        tmp[(2u * k) * hw + p] = num1[k];
        tmp[(2u * k + 1u) * hw + p] = num2[k];
    }
    tmp[(2u * dp.planes) * hw + p] = den1;
    tmp[(2u * dp.planes + 1u) * hw + p] = den2;
}
