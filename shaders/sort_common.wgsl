// Stable LSD radix sort of (u32 key, u32 value) pairs, 4 bits per pass, without subgroups or
// global atomics, so it runs on any adapter including lavapipe.
//
// One pass = count (per-block digit histograms) → exclusive scan of the histograms laid out
// digit-major (hist[digit * num_blocks + block], scan_blocks.wgsl, scan_add.wgsl) → scatter. Stability comes from
// ranking equal digits inside a block by position: a workgroup prefix sum of one-hot digit
// vectors packed as sixteen 8-bit lanes in a vec4<u32>. Exclusive ranks fit a lane (≤ 255);
// only the inclusive total of a block whose 256 keys share a digit can reach 256, and the
// subtraction that makes ranks exclusive is exact modulo 2³², so the carry is harmless.
//
// Bindings:
//   0 params    uniform SortParams
//   1 keys_in   storage read  u32[n]
//   2 vals_in   storage read  u32[n]            (scatter only)
//   3 hist      storage rw    u32[RADIX * num_blocks]
//   4 keys_out  storage rw    u32[n]            (scatter only)
//   5 vals_out  storage rw    u32[n]            (scatter only)

#import common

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

// Bits of the key per pass and the digits they make; the one-hot packing of sort_scatter.wgsl
// (16 lanes of 8 bits in a vec4<u32>) holds exactly these 16.
const RADIX_BITS: u32 = 4u;
const RADIX: u32 = 16u;

var<workgroup> local_hist: array<atomic<u32>, RADIX>;
var<workgroup> ranks: array<vec4<u32>, WG_1D>;
