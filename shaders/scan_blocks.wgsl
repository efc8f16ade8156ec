// Exclusive prefix sum: each block scanned in workgroup memory, its total into block_sums (bindings: scan_common.wgsl).

#import common
#import scan_common

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * 256u + lid;
    var x = 0u;
    if (idx < sp.n) {
        x = data[idx];
    }
    buf[lid] = x;
    workgroupBarrier();
    // Hillis–Steele inclusive scan.
    for (var off = 1u; off < 256u; off = off << 1u) {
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
    if (lid == 255u && block < sp.num_blocks) {
        block_sums[block] = buf[255];
    }
}
