// Adam on the Gaussian parameters (Kingma & Ba, with bias correction), one learning rate per
// parameter component (the groups of the map: means, scales, rotations, colours, opacities).
// Non-finite gradients are treated as zero so one bad pixel cannot poison the map.
// Sparse (`sparse` = 1): a Gaussian none of whose components received a gradient this step
// (seen by no view of it) keeps its values and moments, as the sparse Adam of the reference
// code leaves Gaussians outside the view alone; dense Adam moves them on stale momentum.
//
// Bindings:
//   0 params  uniform AdamParams
//   1 values  storage rw  f32[NUM_PARAMS * capacity]  (component-major, common.wgsl)
//   2 grads   storage read f32[NUM_PARAMS * capacity]
//   3 m       storage rw  f32[NUM_PARAMS * capacity]  first moment
//   4 v       storage rw  f32[NUM_PARAMS * capacity]  second moment
//   5 mean_rate storage read f32[capacity]            factor on the mean's rate per Gaussian
//                                                      (1 unless adam_rate_decay.wgsl lowers it)

#import common

struct AdamParams {
    lr: array<vec4<f32>, 4>,   // lr[c / 4][c % 4] for component c < NUM_PARAMS
    count: u32,
    capacity: u32,
    beta1: f32,
    beta2: f32,
    bias1: f32,                // 1 − β1^t
    bias2: f32,                // 1 − β2^t
    eps: f32,
    sparse: u32,               // 1: skip Gaussians without any gradient
}

@group(0) @binding(0) var<uniform> ap: AdamParams;
@group(0) @binding(1) var<storage, read_write> values: array<f32>;
@group(0) @binding(2) var<storage, read> grads: array<f32>;
@group(0) @binding(3) var<storage, read_write> m1: array<f32>;
@group(0) @binding(4) var<storage, read_write> m2: array<f32>;
@group(0) @binding(5) var<storage, read> mean_rate: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = linear_id(gid, nwg, WG_1D);
    let c = e / ap.capacity;
    let i = e % ap.capacity;
    if (c >= NUM_PARAMS || i >= ap.count) {
        return;
    }
    var lr = ap.lr[c / 4u][c % 4u];
    if (c >= PARAM_MEAN && c < PARAM_MEAN + 3u) {
        lr *= mean_rate[i];
    }
    if (lr == 0.0) {
        return;
    }
    if (ap.sparse == 1u) {
        var seen = false;
        for (var k = 0u; k < NUM_PARAMS; k++) {
            let gk = grads[k * ap.capacity + i];
            seen = seen || (gk != 0.0 && is_finite(gk));
        }
        if (!seen) {
            return;
        }
    }
    var g = grads[e];
    // Also reject gradients whose square overflows: an infinite second moment would freeze
    // the parameter for good.
    if (!is_finite(g) || !is_finite(g * g)) {
        g = 0.0;
    }
    let m = ap.beta1 * m1[e] + (1.0 - ap.beta1) * g;
    let v = ap.beta2 * m2[e] + (1.0 - ap.beta2) * g * g;
    m1[e] = m;
    m2[e] = v;
    values[e] = values[e] - lr * (m / ap.bias1) / (sqrt(v / ap.bias2) + ap.eps);
}
