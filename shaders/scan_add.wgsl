// Exclusive prefix sum: the scanned block sums added to every block (bindings: scan_common.wgsl).

#import common
#import scan_common

@compute @workgroup_size(WG_1D)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * WG_1D + lid;
    if (idx < sp.n && block < sp.num_blocks) {
        data[idx] = data[idx] + block_sums[block];
    }
}
