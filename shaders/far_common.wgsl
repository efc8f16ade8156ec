// The far field's lookup (splat/far.rs, whose CPU implementation is the oracle these kernels
// are tested against): an equirectangular colour map of world directions, longitude
// atan2(x, z) along the width (column 0 at −π), polar angle from up (−y) along the height,
// texel centres at half-integers, bilinear, wrapping in longitude, clamped at the poles.
//
// Texel buffers are interleaved: texel i's channel c at [3 i + c]. Pixel buffers are planar,
// as the rasterizer's: channel c of pixel p at [c · H · W + p].

#import common

struct FarParams {
    r_wc0: vec4<f32>,       // rows of R_wc (camera → world rotation), w unused
    r_wc1: vec4<f32>,
    r_wc2: vec4<f32>,
    intrinsics: vec4<f32>,  // fx, fy, cx, cy of the camera
    width: u32,             // camera image size
    height: u32,
    tex_w: u32,             // far-field size in texels
    tex_h: u32,
    lr: f32,                // Adam's step (far_adam)
    texels: u32,            // tex_w · tex_h
    _pad0: u32,
    _pad1: u32,
}

const FAR_PI: f32 = 3.14159265358979;
const FAR_TAU: f32 = 6.28318530717959;

struct Taps {
    idx: vec4<u32>,
    w: vec4<f32>,
}

// The world direction through pixel p's centre (+0.5), unit length.
fn pixel_ray(fp: FarParams, p: u32) -> vec3<f32> {
    let x = f32(p % fp.width) + 0.5;
    let y = f32(p / fp.width) + 0.5;
    let k = fp.intrinsics;
    let ray = vec3<f32>((x - k.z) / k.x, (y - k.w) / k.y, 1.0);
    let d = vec3<f32>(dot(fp.r_wc0.xyz, ray), dot(fp.r_wc1.xyz, ray), dot(fp.r_wc2.xyz, ray));
    return normalize(d);
}

// The four texels a unit direction reads and their bilinear weights.
fn far_taps(fp: FarParams, d: vec3<f32>) -> Taps {
    let w = f32(fp.tex_w);
    let h = f32(fp.tex_h);
    let lon = atan2(d.x, d.z);
    let polar = acos(clamp(-d.y, -1.0, 1.0));
    let u = (lon / FAR_TAU + 0.5) * w - 0.5;
    let v = polar / FAR_PI * h - 0.5;
    let x0 = floor(u);
    let y0 = floor(v);
    let fx = u - x0;
    let fy = v - y0;
    let tw = i32(fp.tex_w);
    let xa = u32(((i32(x0) % tw) + tw) % tw);
    let xb = u32(((i32(x0) + 1) % tw + tw) % tw);
    let ya = u32(clamp(y0, 0.0, h - 1.0));
    let yb = u32(clamp(y0 + 1.0, 0.0, h - 1.0));
    var t: Taps;
    t.idx = vec4<u32>(ya * fp.tex_w + xa, ya * fp.tex_w + xb, yb * fp.tex_w + xa, yb * fp.tex_w + xb);
    t.w = vec4<f32>((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
    return t;
}
