// One level of an image pyramid: 2× downsampling by averaging each 2×2 block. Sizes halve
// rounding down (never below 1), so an odd last row or column is dropped and image coordinates
// scale by exactly ½. Depth planes average only valid (> 0) samples, so holes do not bleed
// into measured depth.
//
// Bindings:
//   0 params  uniform PyramidParams
//   1 input   storage read  f32[planes * in_h * in_w]
//   2 output  storage rw    f32[planes * out_h * out_w]

#import common

struct PyramidParams {
    in_w: u32,
    in_h: u32,
    out_w: u32,
    out_h: u32,
    planes: u32,
    depth_from: u32,   // planes with index ≥ depth_from are depth (valid-only average)
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> pp: PyramidParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let out_hw = pp.out_w * pp.out_h;
    let e = linear_id(gid, nwg, WG_1D);
    if (e >= out_hw * pp.planes) {
        return;
    }
    let k = e / out_hw;
    let p = e % out_hw;
    let ox = p % pp.out_w;
    let oy = p / pp.out_w;
    let depth = k >= pp.depth_from;
    var sum = 0.0;
    var n = 0.0;
    for (var dy = 0u; dy < 2u; dy++) {
        for (var dx = 0u; dx < 2u; dx++) {
            let x = 2u * ox + dx;
            let y = 2u * oy + dy;
            if (x < pp.in_w && y < pp.in_h) {
                let val = input[k * pp.in_w * pp.in_h + y * pp.in_w + x];
                if (!depth || val > 0.0) {
                    sum += val;
                    n += 1.0;
                }
            }
        }
    }
    output[e] = select(0.0, sum / n, n > 0.0);
}
