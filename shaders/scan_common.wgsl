// Exclusive prefix sum of u32, in blocks of WG_1D = 256 (the caller recurses over the block sums).
//
// Bindings:
//   0 params      uniform ScanParams
//   1 data        storage rw  u32[n]          scanned in place (exclusive)
//   2 block_sums  storage rw  u32[ceil(n / WG_1D)] scan_blocks.wgsl writes each
//                                             block's total; scan_add.wgsl reads them after
//                                             they were scanned

#import common

struct ScanParams {
    n: u32,
    num_blocks: u32,   // a 2-D grid may launch a few surplus workgroups past this
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> sp: ScanParams;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

var<workgroup> buf: array<u32, WG_1D>;
