// Loss, pass 1 (loss_common.wgsl): per channel, the horizontal blur of x, y, x², y², xy.
//
// Bindings:
//   1 render      storage read  planes r g b depth … of the render
//   2 target_planes storage read  4 planes: r g b depth
//   3 products_h  storage rw    15 planes: plane 5c + (0 x, 1 y, 2 x², 3 y², 4 xy)

#import common
#import loss_common
#import loss_inputs

@group(0) @binding(3) var<storage, read_write> products_h: array<f32>;

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = lp.width * lp.height;
    let p = pixel_index(gid, nwg);
    if (p >= hw) {
        return;
    }
    let x = i32(p % lp.width);
    let row = p - u32(x);
    var acc: array<f32, PRODUCT_PLANES>;
    for (var k = 0u; k < PRODUCT_PLANES; k++) {
        acc[k] = 0.0;
    }
    for (var t = 0u; t < 11u; t++) {
        let xs = x + i32(t) - 5;
        if (xs >= 0 && xs < i32(lp.width)) {
            let q = row + u32(xs);
            let w = tap(t);
            let xq = exposed(q, hw);
            for (var c = 0u; c < 3u; c++) {
                let xv = xq[c];
                let yv = target_planes[c * hw + q];
                acc[5u * c] += w * xv;
                acc[5u * c + 1u] += w * yv;
                acc[5u * c + 2u] += w * xv * xv;
                acc[5u * c + 3u] += w * yv * yv;
                acc[5u * c + 4u] += w * xv * yv;
            }
        }
    }
    for (var k = 0u; k < PRODUCT_PLANES; k++) {
        products_h[k * hw + p] = acc[k];
    }
}
