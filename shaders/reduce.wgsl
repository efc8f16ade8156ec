// Deterministic sum of the rows of a row-major f32 table (rows × stride, first `cols` columns),
// WG_1D (256) rows per workgroup with a fixed tree order; the caller repeats on the partial sums until
// one row is left. Used for the pose gradient, the loss and the exposure gradients.
//
// Bindings:
//   0 params  uniform ReduceParams
//   1 input   storage read  f32[rows * stride]
//   2 output  storage rw    f32[ceil(rows / WG_1D) * stride]

#import common

struct ReduceParams {
    rows: u32,
    stride: u32,
    cols: u32,
    num_blocks: u32,   // a 2-D grid may launch a few surplus workgroups past this
}

@group(0) @binding(0) var<uniform> rp: ReduceParams;
@group(0) @binding(1) var<storage, read> input: array<f32>;
@group(0) @binding(2) var<storage, read_write> output: array<f32>;

var<workgroup> buf: array<f32, WG_1D>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let row = block * WG_1D + lid;
    for (var c = 0u; c < rp.cols; c++) {
        var x = 0.0;
        if (row < rp.rows) {
            x = input[row * rp.stride + c];
        }
        buf[lid] = x;
        workgroupBarrier();
        for (var half = WG_1D / 2u; half > 0u; half = half >> 1u) {
            if (lid < half) {
                buf[lid] = buf[lid] + buf[lid + half];
            }
            workgroupBarrier();
        }
        if (lid == 0u && block < rp.num_blocks) {
            output[block * rp.stride + c] = buf[0];
        }
        workgroupBarrier();
    }
}
