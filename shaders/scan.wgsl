// Exclusive prefix sum of u32, in blocks of 256 (the caller recurses over the block sums).
//
// Bindings:
//   0 params      uniform ScanParams
//   1 data        storage rw  u32[n]          scanned in place (exclusive)
//   2 block_sums  storage rw  u32[ceil(n/256)] scan_blocks writes each block's total;
//                                             add_offsets reads them after they were scanned

struct ScanParams {
    n: u32,
    num_blocks: u32,   // a 2-D grid may launch a few surplus workgroups past this
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> sp: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

var<workgroup> buf: array<u32, 256>;

@compute @workgroup_size(256)
fn scan_blocks(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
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

@compute @workgroup_size(256)
fn add_offsets(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let block = wid.y * nwg.x + wid.x;
    let idx = block * 256u + lid;
    if (idx < sp.n && block < sp.num_blocks) {
        data[idx] = data[idx] + block_sums[block];
    }
}
