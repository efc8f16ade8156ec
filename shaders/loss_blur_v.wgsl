// The vertical half of the SSIM window's blur, fused into the pass that consumes it: binding 3
// holds the planes a loss_blur_* pass blurred horizontally.

#import loss_common

@group(0) @binding(3) var<storage, read> blurred_h: array<f32>;

// Vertical blur of plane k at pixel p (zero padding), reading `blurred_h`.
fn blur_v_at(k: u32, p: u32, hw: u32) -> f32 {
    let x = p % lp.width;
    let y = i32(p / lp.width);
    var sum = 0.0;
    for (var t = 0u; t < 11u; t++) {
        let ys = y + i32(t) - 5;
        if (ys >= 0 && ys < i32(lp.height)) {
            sum += tap(t) * blurred_h[k * hw + u32(ys) * lp.width + x];
        }
    }
    return sum;
}
