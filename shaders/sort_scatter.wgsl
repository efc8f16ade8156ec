// Radix sort pass: stable scatter by digit (the algorithm and bindings: sort_common.wgsl).

#import common
#import sort_common

@compute @workgroup_size(WG_1D)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * WG_1D + lid;
    let valid = idx < sp.n && block < sp.num_blocks;
    var key = 0u;
    var digit = 0u;
    if (valid) {
        key = keys_in[idx];
        digit = (key >> sp.shift) & (RADIX - 1u);
    }
    let lane = digit >> 2u;
    let bit = select(0u, 1u << ((digit & 3u) * 8u), valid);
    let onehot = vec4<u32>(select(0u, bit, lane == 0u), select(0u, bit, lane == 1u),
                           select(0u, bit, lane == 2u), select(0u, bit, lane == 3u));
    ranks[lid] = onehot;
    workgroupBarrier();
    for (var off = 1u; off < WG_1D; off = off << 1u) {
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
