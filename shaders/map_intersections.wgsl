// The intersection list: one entry per Gaussian × covered tile, Gaussians in depth order, each
// Gaussian's tiles row by row.
//
// Bindings: 0 params (intersections_common.wgsl),
//   1 gaussian_from_depth        storage read  u32[N]   the depth sort's order
//   2 tile_counts                storage read  u32[N]
//   3 isect_offsets              storage read  u32[N]   exclusive scan of the depth-ordered counts
//   4 tile_rect                  storage read  u32[2N]  (x0 | y0 << 16, x1 | y1 << 16), inclusive
//   5 tile_from_isect            storage rw    u32[M]   the tile sort's keys
//   6 isect_ids                  storage rw    u32[M]   each entry's own index: the tile sort's
//                                                       values, so after it they map sorted
//                                                       position → entry (= gradient slot)
//   7 gaussian_from_isect        storage rw    u32[M]
//   8 first_isect_from_gaussian  storage rw    u32[N]   for the backward reduction

#import common
#import intersections_common

@group(0) @binding(1) var<storage, read> gaussian_from_depth: array<u32>;
@group(0) @binding(2) var<storage, read> tile_counts: array<u32>;
@group(0) @binding(3) var<storage, read> isect_offsets: array<u32>;
@group(0) @binding(4) var<storage, read> tile_rect: array<u32>;
@group(0) @binding(5) var<storage, read_write> tile_from_isect: array<u32>;
@group(0) @binding(6) var<storage, read_write> isect_ids: array<u32>;
@group(0) @binding(7) var<storage, read_write> gaussian_from_isect: array<u32>;
@group(0) @binding(8) var<storage, read_write> first_isect_from_gaussian: array<u32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg, WG_1D);
    if (k >= ip.num_gaussians) {
        return;
    }
    let g = gaussian_from_depth[k];
    let count = tile_counts[g];
    let base = isect_offsets[k];
    first_isect_from_gaussian[g] = base;
    if (count == 0u) {
        return;
    }
    let lo = tile_rect[2u * g];
    let hi = tile_rect[2u * g + 1u];
    let x0 = lo & 0xffffu;
    let y0 = lo >> 16u;
    let x1 = hi & 0xffffu;
    let y1 = hi >> 16u;
    var e = base;
    for (var ty = y0; ty <= y1; ty++) {
        for (var tx = x0; tx <= x1; tx++) {
            tile_from_isect[e] = ty * ip.tiles_x + tx;
            isect_ids[e] = e;
            gaussian_from_isect[e] = g;
            e++;
        }
    }
}
