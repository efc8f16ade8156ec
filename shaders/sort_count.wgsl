// Radix sort pass: per-block digit histograms (the algorithm and bindings: sort_common.wgsl).

#import common
#import sort_common

@compute @workgroup_size(WG_1D)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
         @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    if (lid < RADIX) {
        atomicStore(&local_hist[lid], 0u);
    }
    workgroupBarrier();
    let idx = block * WG_1D + lid;
    if (idx < sp.n && block < sp.num_blocks) {
        let digit = (keys_in[idx] >> sp.shift) & (RADIX - 1u);
        atomicAdd(&local_hist[digit], 1u);
    }
    workgroupBarrier();
    if (lid < RADIX && block < sp.num_blocks) {
        hist[lid * sp.num_blocks + block] = atomicLoad(&local_hist[lid]);
    }
}
