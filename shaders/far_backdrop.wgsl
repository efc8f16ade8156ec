// The far field's backdrop for one camera: per pixel, the bilinear lookup of its world ray
// (far_common), written as the planar r, g, b the rasterizer composites behind the map.
//
// Bindings:
//   0 params    uniform FarParams
//   1 texels    storage read  f32[3 · texels]     interleaved rgb
//   2 backdrop  storage rw    f32[3 · H · W]       planar (at least that long)

#import far_common

@group(0) @binding(0) var<uniform> fp: FarParams;
@group(0) @binding(1) var<storage, read> texels: array<f32>;
@group(0) @binding(2) var<storage, read_write> backdrop: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = fp.width * fp.height;
    let p = linear_id(gid, nwg, WG_1D);
    if (p >= hw) {
        return;
    }
    let t = far_taps(fp, pixel_ray(fp, p));
    var c = vec3<f32>(0.0);
    for (var k = 0u; k < 4u; k++) {
        let i = t.idx[k];
        c += t.w[k] * vec3<f32>(texels[3u * i], texels[3u * i + 1u], texels[3u * i + 2u]);
    }
    backdrop[p] = c.x;
    backdrop[hw + p] = c.y;
    backdrop[2u * hw + p] = c.z;
}
