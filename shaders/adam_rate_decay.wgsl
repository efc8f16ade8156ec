// The reference code's per-Gaussian position-rate decay (`scene/optimizers.py`, issue 38 item 4),
// after each Adam update: a Gaussian seen this step (some gradient component non-zero and finite,
// adam.wgsl's sparse rule) has its factor on the mean's rate multiplied by `decay`, never below
// `floor` (the reference: ×0.99998 a visible step, at least 0.1 of the initial rate).
//
// Bindings:
//   0 rp         uniform RateDecayParams
//   1 grads      storage read f32[NUM_PARAMS * capacity]  (component-major, common.wgsl)
//   2 mean_rate  storage rw   f32[capacity]

#import common

struct RateDecayParams {
    count: u32,
    capacity: u32,
    decay: f32,
    floor: f32,
}

@group(0) @binding(0) var<uniform> rp: RateDecayParams;
@group(0) @binding(1) var<storage, read> grads: array<f32>;
@group(0) @binding(2) var<storage, read_write> mean_rate: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, WG_1D);
    if (i >= rp.count) {
        return;
    }
    var seen = false;
    for (var k = 0u; k < NUM_PARAMS; k++) {
        let gk = grads[k * rp.capacity + i];
        seen = seen || (gk != 0.0 && is_finite(gk));
    }
    if (seen) {
        mean_rate[i] = max(rp.floor, mean_rate[i] * rp.decay);
    }
}
