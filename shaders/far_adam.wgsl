// One Adam update of the far field's texels that received a gradient (sparse, as PyTorch's
// SparseAdam: each texel has its own step count), clamped to [0, 1]; clears the gradient and
// the flag. Texels without a gradient keep their value and moments.
//
// Bindings:
//   0 params   uniform FarParams         (lr, texels)
//   1 texels   storage rw  f32[3 · texels]
//   2 grad     storage rw  f32[3 · texels]   read, then zeroed
//   3 touched  storage rw  u32[texels]       read, then zeroed
//   4 m        storage rw  f32[3 · texels]   first moments
//   5 v        storage rw  f32[3 · texels]   second moments
//   6 steps    storage rw  u32[texels]

#import far_common

@group(0) @binding(0) var<uniform> fp: FarParams;
@group(0) @binding(1) var<storage, read_write> texels: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> touched: array<u32>;
@group(0) @binding(4) var<storage, read_write> m: array<f32>;
@group(0) @binding(5) var<storage, read_write> v: array<f32>;
@group(0) @binding(6) var<storage, read_write> steps: array<u32>;

const B1: f32 = 0.9;
const B2: f32 = 0.999;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, WG_1D);
    if (i >= fp.texels || touched[i] == 0u) {
        return;
    }
    touched[i] = 0u;
    let n = steps[i] + 1u;
    steps[i] = n;
    let c1 = 1.0 - pow(B1, f32(n));
    let c2 = 1.0 - pow(B2, f32(n));
    for (var c = 0u; c < 3u; c++) {
        let j = 3u * i + c;
        let g = grad[j];
        grad[j] = 0.0;
        let mj = B1 * m[j] + (1.0 - B1) * g;
        let vj = B2 * v[j] + (1.0 - B2) * g * g;
        m[j] = mj;
        v[j] = vj;
        let step = fp.lr * (mj / c1) / (sqrt(vj / c2) + 1e-15);
        texels[j] = clamp(texels[j] - step, 0.0, 1.0);
    }
}
