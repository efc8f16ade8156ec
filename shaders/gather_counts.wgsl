// The tile count of each Gaussian, in depth order (scanned afterwards into each Gaussian's
// first intersection).
//
// Bindings: 0 params (intersections_common.wgsl),
//   1 gaussian_from_depth  storage read  u32[N]  the depth sort's order
//   2 tile_counts          storage read  u32[N]  tiles each Gaussian covers (project_forward)
//   3 counts_sorted        storage rw    u32[N]  tile_counts[gaussian_from_depth[k]]

#import common
#import intersections_common

@group(0) @binding(1) var<storage, read> gaussian_from_depth: array<u32>;
@group(0) @binding(2) var<storage, read> tile_counts: array<u32>;
@group(0) @binding(3) var<storage, read_write> counts_sorted: array<u32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let k = linear_id(gid, nwg, WG_1D);
    if (k >= ip.num_gaussians) {
        return;
    }
    counts_sorted[k] = tile_counts[gaussian_from_depth[k]];
}
