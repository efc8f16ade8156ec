// Stable LSD radix sort of (u32 key, u32 value) pairs, 4 bits per pass, without subgroups or
// global atomics, so it runs on any adapter including lavapipe.
//
// One pass = count (per-block digit histograms) → exclusive scan of the histograms laid out
// digit-major (hist[digit * num_blocks + block], scan.wgsl) → scatter. Stability comes from
// ranking equal digits inside a block by position: a workgroup prefix sum of one-hot digit
// vectors packed as sixteen 8-bit lanes in a vec4<u32>. Exclusive ranks fit a lane (≤ 255);
// only the inclusive total of a block whose 256 keys share a digit can reach 256, and the
// subtraction that makes ranks exclusive is exact modulo 2³², so the carry is harmless.
//
// Bindings:
//   0 params    uniform SortParams
//   1 keys_in   storage read  u32[n]
//   2 vals_in   storage read  u32[n]            (scatter only)
//   3 hist      storage rw    u32[16 * num_blocks]
//   4 keys_out  storage rw    u32[n]            (scatter only)
//   5 vals_out  storage rw    u32[n]            (scatter only)

struct SortParams {
    n: u32,
    shift: u32,
    num_blocks: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> sp: SortParams;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> vals_in: array<u32>;
@group(0) @binding(3) var<storage, read_write> hist: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> vals_out: array<u32>;

var<workgroup> local_hist: array<atomic<u32>, 16>;
var<workgroup> ranks: array<vec4<u32>, 256>;

@compute @workgroup_size(256)
fn count(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
         @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    if (lid < 16u) {
        atomicStore(&local_hist[lid], 0u);
    }
    workgroupBarrier();
    let idx = block * 256u + lid;
    if (idx < sp.n && block < sp.num_blocks) {
        let digit = (keys_in[idx] >> sp.shift) & 15u;
        atomicAdd(&local_hist[digit], 1u);
    }
    workgroupBarrier();
    if (lid < 16u && block < sp.num_blocks) {
        hist[lid * sp.num_blocks + block] = atomicLoad(&local_hist[lid]);
    }
}

@compute @workgroup_size(256)
fn scatter(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * 256u + lid;
    let valid = idx < sp.n && block < sp.num_blocks;
    var key = 0u;
    var digit = 0u;
    if (valid) {
        key = keys_in[idx];
        digit = (key >> sp.shift) & 15u;
    }
    let lane = digit >> 2u;
    let bit = select(0u, 1u << ((digit & 3u) * 8u), valid);
    let onehot = vec4<u32>(select(0u, bit, lane == 0u), select(0u, bit, lane == 1u),
                           select(0u, bit, lane == 2u), select(0u, bit, lane == 3u));
    ranks[lid] = onehot;
    workgroupBarrier();
    for (var off = 1u; off < 256u; off = off << 1u) {
        var v = ranks[lid];
        if (lid >= off) {
            v = v + ranks[lid - off];
        }
        workgroupBarrier();
        ranks[lid] = v;
        workgroupBarrier();
    }
    if (valid) {
        let excl = ranks[lid] - onehot;
        var word = excl.x;
        if (lane == 1u) { word = excl.y; }
        if (lane == 2u) { word = excl.z; }
        if (lane == 3u) { word = excl.w; }
        let rank = (word >> ((digit & 3u) * 8u)) & 255u;
        let dst = hist[digit * sp.num_blocks + block] + rank;
        keys_out[dst] = key;
        vals_out[dst] = vals_in[idx];
    }
}
