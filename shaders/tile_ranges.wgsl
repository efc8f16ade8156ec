// Per-tile ranges [start, end) of the intersection list sorted by tile.
//
// Bindings: 0 params (intersections_common.wgsl),
//   1 tile_from_sorted  storage read  u32[M]          the sorted keys
//   2 ranges            storage rw    u32[2 * tiles]  zeroed beforehand: tiles without entries
//                                                     keep [0, 0)

#import common
#import intersections_common

@group(0) @binding(1) var<storage, read> tile_from_sorted: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<u32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_id(gid, nwg, WG_1D);
    if (s >= ip.num_isects) {
        return;
    }
    let t = tile_from_sorted[s];
    if (s == 0u || tile_from_sorted[s - 1u] != t) {
        ranges[2u * t] = s;
    }
    if (s + 1u == ip.num_isects || tile_from_sorted[s + 1u] != t) {
        ranges[2u * t + 1u] = s + 1u;
    }
}
