// Between the depth sort and rasterization: per-Gaussian tile counts in depth order
// (gather_counts.wgsl), the intersection list, one entry per Gaussian × covered tile in depth
// order (map_intersections.wgsl), and per-tile ranges of that list once it has been stably
// sorted by tile (tile_ranges.wgsl). Names follow `x_from_y`: an array indexed by y that holds
// an x. Binding 0 of each is the uniform below.

struct IsectParams {
    num_gaussians: u32,
    num_isects: u32,
    tiles_x: u32,
    num_tiles: u32,
}

@group(0) @binding(0) var<uniform> ip: IsectParams;
