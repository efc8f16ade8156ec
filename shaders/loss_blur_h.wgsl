// Loss, pass 3 (loss_common.wgsl): the horizontal blur of K = params.planes planes.
//
// Bindings:
//   1 input   storage read  K planes
//   3 output  storage rw    K planes

#import common
#import loss_common

@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(3) var<storage, read_write> output: array<f32>;

// Horizontal blur, zero padding: `input` → `output`.
@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let e = pixel_index(gid, nwg);
    if (e >= hw * lp.planes) {
        return;
    }
    let k = e / hw;
    let p = e % hw;
    let x = i32(p % lp.width);
    let row = p - u32(x);
    var sum = 0.0;
    for (var t = 0u; t < 11u; t++) {
        let xs = x + i32(t) - 5;
        if (xs >= 0 && xs < i32(lp.width)) {
            sum += tap(t) * input[k * hw + row + u32(xs)];
        }
    }
    output[e] = sum;
}
