// The two images every loss pass but the plain blur reads (bindings 1 and 2), and the
// view's exposure applied to the render.

#import loss_common

@group(0) @binding(1) var<storage, read> render: array<f32>;         // planes r g b depth … of the render
@group(0) @binding(2) var<storage, read> target_planes: array<f32>;  // 4 planes: r g b depth

// The exposed render x = M·C + t at pixel p (lp.exposure).
fn exposed(p: u32, hw: u32) -> vec3<f32> {
    let col = vec4<f32>(render[p], render[hw + p], render[2u * hw + p], 1.0);
    return vec3<f32>(dot(lp.exposure[0], col), dot(lp.exposure[1], col), dot(lp.exposure[2], col));
}
