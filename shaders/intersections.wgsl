// Between the depth sort and rasterization: per-Gaussian tile counts in depth order, the
// intersection list (one entry per Gaussian × covered tile, depth-ordered), and per-tile ranges
// of the list once it has been stably sorted by tile.
//
// Bindings (gather_counts):  0 params, 1 depth_ids u32[N] (sorted), 2 tile_counts u32[N],
//                            3 counts_sorted u32[N] (out; scanned afterwards into offsets)
// Bindings (map_intersections): 0 params, 1 depth_ids, 2 tile_counts, 3 offsets u32[N]
//                            (exclusive scan of counts_sorted), 4 tile_rect u32[2N],
//                            5 isect_keys u32[M] (tile id), 6 isect_vals u32[M] (the entry's
//                            own index, which survives the tile sort), 7 isect_gid u32[M]
//                            (Gaussian of each unsorted entry), 8 gaussian_offset u32[N]
//                            (first unsorted entry of each Gaussian, for the backward reduction)
// Bindings (tile_ranges):    0 params, 1 sorted_keys u32[M], 2 ranges u32[2 * tiles] (zeroed
//                            beforehand; [start, end) per tile)

struct IsectParams {
    num_gaussians: u32,
    num_isects: u32,
    tiles_x: u32,
    num_tiles: u32,
}

@group(0) @binding(0) var<uniform> ip: IsectParams;
@group(0) @binding(1) var<storage, read_write> buf1: array<u32>;
@group(0) @binding(2) var<storage, read_write> buf2: array<u32>;
@group(0) @binding(3) var<storage, read_write> buf3: array<u32>;
@group(0) @binding(4) var<storage, read_write> buf4: array<u32>;
@group(0) @binding(5) var<storage, read_write> buf5: array<u32>;
@group(0) @binding(6) var<storage, read_write> buf6: array<u32>;
@group(0) @binding(7) var<storage, read_write> buf7: array<u32>;
@group(0) @binding(8) var<storage, read_write> buf8: array<u32>;

@compute @workgroup_size(256)
fn gather_counts(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg, 256u);
    if (k >= ip.num_gaussians) {
        return;
    }
    buf3[k] = buf2[buf1[k]];
}

@compute @workgroup_size(256)
fn map_intersections(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg, 256u);
    if (k >= ip.num_gaussians) {
        return;
    }
    let g = buf1[k];
    let count = buf2[g];
    let base = buf3[k];
    buf8[g] = base;
    if (count == 0u) {
        return;
    }
    let lo = buf4[2u * g];
    let hi = buf4[2u * g + 1u];
    let x0 = lo & 0xffffu;
    let y0 = lo >> 16u;
    let x1 = hi & 0xffffu;
    let y1 = hi >> 16u;
    var e = base;
    for (var ty = y0; ty <= y1; ty++) {
        for (var tx = x0; tx <= x1; tx++) {
            buf5[e] = ty * ip.tiles_x + tx;
            buf6[e] = e;
            buf7[e] = g;
            e++;
        }
    }
}

@compute @workgroup_size(256)
fn tile_ranges(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let s = linear_id(gid, nwg, 256u);
    if (s >= ip.num_isects) {
        return;
    }
    let t = buf1[s];
    if (s == 0u || buf1[s - 1u] != t) {
        buf2[2u * t] = s;
    }
    if (s + 1u == ip.num_isects || buf1[s + 1u] != t) {
        buf2[2u * t + 1u] = s + 1u;
    }
}
