// Exclusive prefix sum: each block scanned in workgroup memory, its total into block_sums (bindings: scan_common.wgsl).

#import common
#import scan_common

@compute @workgroup_size(WG_1D)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * WG_1D + lid;
    var x = 0u;
    if (idx < sp.n) {
        x = data[idx];
    }
    buf[lid] = x;
    workgroupBarrier();
    // Hillis–Steele inclusive scan.
    for (var off = 1u; off < WG_1D; off = off << 1u) {
        var v = buf[lid];
        if (lid >= off) {
            v = v + buf[lid - off];
        }
        workgroupBarrier();
        buf[lid] = v;
        workgroupBarrier();
    }
    if (idx < sp.n) {
        data[idx] = buf[lid] - x;
    }
    if (lid == WG_1D - 1u && block < sp.num_blocks) {
        block_sums[block] = buf[WG_1D - 1u];
    }
}
