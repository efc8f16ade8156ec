// The two images every loss pass but the plain blur reads (bindings 1 and 2).

@group(0) @binding(1) var<storage, read> render: array<f32>;         // planes r g b depth … of the render
@group(0) @binding(2) var<storage, read> target_planes: array<f32>;  // 4 planes: r g b depth
