// The far field's gradient from one view: dL/dF(texel) += Σ_pixels T · dL/dC · (bilinear
// weight), over the pixels it may learn from — those whose target has no depth (depth
// plane ≤ 0) and some transmittance left behind the map. Non-finite gradients are skipped.
// Texels that receive a gradient are flagged for far_adam.
//
// Variants:
//   FLOAT_ATOMICS   atomicAdd on f32 (SHADER_FLOAT32_ATOMIC)
//   (default)       compare-exchange loop on the f32's bits (core WGSL, any adapter)
//
// Bindings:
//   0 params   uniform FarParams
//   1 v_color  storage read  f32[≥ 3 · H · W]   the loss's planar dL/dC
//   2 final_t  storage read  f32[H · W]         transmittance behind the map
//   3 target   storage read  f32[4 · H · W]     r, g, b, depth (0: unmeasured)
//   4 grad     storage rw    f32[3 · texels]    interleaved, accumulated (atomic)
//   5 touched  storage rw    u32[texels]        1 where a gradient arrived

#import far_common

@group(0) @binding(0) var<uniform> fp: FarParams;
@group(0) @binding(1) var<storage, read> v_color: array<f32>;
@group(0) @binding(2) var<storage, read> final_t: array<f32>;
@group(0) @binding(3) var<storage, read> target_planes: array<f32>;
#ifdef FLOAT_ATOMICS
@group(0) @binding(4) var<storage, read_write> grad: array<atomic<f32>>;
#else
@group(0) @binding(4) var<storage, read_write> grad: array<atomic<u32>>;
#endif
@group(0) @binding(5) var<storage, read_write> touched: array<u32>;

fn add_grad(i: u32, value: f32) {
#ifdef FLOAT_ATOMICS
    atomicAdd(&grad[i], value);
#else
    var old = atomicLoad(&grad[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad[i], old, bitcast<u32>(bitcast<f32>(old) + value));
        if (r.exchanged) {
            break;
        }
        old = r.old_value;
    }
#endif
}

@compute @workgroup_size(WG_1D)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let hw = fp.width * fp.height;
    let p = linear_id(gid, nwg, WG_1D);
    if (p >= hw) {
        return;
    }
    let t = final_t[p];
    if (!(t > 0.0) || target_planes[3u * hw + p] > 0.0) {
        return;
    }
    let g = t * vec3<f32>(v_color[p], v_color[hw + p], v_color[2u * hw + p]);
    if (!(is_finite(g.x) && is_finite(g.y) && is_finite(g.z))) {
        return;
    }
    let taps = far_taps(fp, pixel_ray(fp, p));
    for (var k = 0u; k < 4u; k++) {
        let w = taps.w[k];
        if (w == 0.0) {
            continue;
        }
        let i = taps.idx[k];
        add_grad(3u * i, w * g.x);
        add_grad(3u * i + 1u, w * g.y);
        add_grad(3u * i + 2u, w * g.z);
        // Benign race: every writer stores the same value.
        touched[i] = 1u;
    }
}
