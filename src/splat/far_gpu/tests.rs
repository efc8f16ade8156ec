//! The GPU far field against its CPU oracle ([`FarField`]): the backdrop, one view's
//! accumulated gradient (float atomics and the compare-exchange fallback), the sparse Adam
//! step, and observations that keep what the device optimised.

use super::*;
use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::test_util::gpu;
use crate::gpu::GpuOptions;
use crate::splat::far::FarFieldConfig;

const W: u32 = 40;
const H: u32 = 30;

fn camera(t_cw: Se3) -> Camera {
    Camera {
        t_cw,
        intrinsics: PinholeIntrinsics::new(24.0, 25.0, 19.3, 15.8, W, H),
        background: [0.0; 3],
    }
}

/// A far field with every texel a different colour (smooth in longitude and latitude).
fn painted() -> FarField {
    let mut f = FarField::new(&FarFieldConfig {
        enabled: true,
        width: 96,
        lr: 0.05,
    });
    let w = f.width() as usize;
    for (i, t) in f.texels.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f32, (i / w) as f32);
        *t = [
            0.5 + 0.4 * (x * 0.13).sin(),
            0.5 + 0.4 * (y * 0.21).cos(),
            (x + y) / 150.0,
        ];
    }
    f
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A turned, translated camera: the backdrop from the device equals the oracle's.
#[test]
fn backdrop_equals_the_cpu_oracle() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let f = painted();
    let g = GpuFarField::new(ctx.clone(), f.clone());
    for xi in [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.3, -0.2, 1.0, 0.2, 2.9, -0.1],
        [0.0, 0.0, 0.0, 1.2, -0.4, 0.3],
    ] {
        let cam = camera(Se3::exp(xi));
        let cpu = f.backdrop_planes(&cam);
        let gpu: Vec<f32> = ctx.read_buffer(&g.backdrop(&cam), cpu.len()).unwrap();
        let d = max_abs_diff(&cpu, &gpu);
        assert!(d < 2e-4, "camera {xi:?}: max |Δ| {d}");
    }
}

/// A step's backdrops come from buffers kept across steps (the same ones after a recycle,
/// equal to a render's), while a render's backdrop is its own: renders between or after steps
/// (REST, a finished session's views) never grow the kept buffers.
#[test]
fn step_backdrops_are_kept_and_render_backdrops_are_not() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let f = painted();
    let g = GpuFarField::new(ctx.clone(), f);
    let cam = camera(Se3::exp([0.3, -0.2, 1.0, 0.2, 2.9, -0.1]));
    let n = 3 * (W * H) as usize;
    let rendered: Vec<f32> = ctx.read_buffer(&g.backdrop(&cam), n).unwrap();
    for _ in 0..5 {
        g.backdrop(&cam);
    }
    assert_eq!(g.buffers_created(), 0);
    let first = g.backdrop_for_step(&cam);
    assert_eq!(ctx.read_buffer::<f32>(&first, n).unwrap(), rendered);
    let created = g.buffers_created();
    assert!(created > 0);
    g.recycle();
    let again = g.backdrop_for_step(&cam);
    assert_eq!(again, first);
    assert_eq!(g.buffers_created(), created);
    assert_eq!(ctx.read_buffer::<f32>(&again, n).unwrap(), rendered);
}

/// Inputs of one view's gradient: dL/dC (positive, so no texel's sum cancels), a
/// transmittance that is 0 on some pixels, and a target with depth on its left quarter.
fn view_inputs(ctx: &GpuContext) -> (Vec<f32>, Vec<f32>, Target) {
    let hw = (W * H) as usize;
    let v: Vec<f32> = (0..3 * hw)
        .map(|i| 0.2 + 0.1 * ((i % 17) as f32) / 17.0)
        .collect();
    let t: Vec<f32> = (0..hw)
        .map(|p| {
            if p % 11 == 0 {
                0.0
            } else {
                0.3 + 0.7 * (p % 5) as f32 / 5.0
            }
        })
        .collect();
    let mut planes = vec![0.5f32; 4 * hw];
    for p in 0..hw {
        planes[3 * hw + p] = if (p as u32 % W) < W / 4 { 1.5 } else { 0.0 };
    }
    (v, t, Target::from_planes(ctx, W, H, &planes))
}

fn accumulated_gradient(opts: &GpuOptions) {
    let Some(ctx) = gpu(opts) else {
        return;
    };
    let cam = camera(Se3::exp([0.1, 0.0, -0.3, 0.25, -0.6, 0.05]));
    let (v, t, target) = view_inputs(&ctx);
    let mut cpu = painted();
    cpu.accumulate(&cam, &v, &t, |p| !target.measured[p]);
    let g = GpuFarField::new(ctx.clone(), painted());
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    let vb = ctx.storage_buffer_init("v", &v);
    let tb = ctx.storage_buffer_init("t", &t);
    g.accumulate(&mut enc, &cam, &vb, &tb, &target);
    ctx.queue.submit([enc.finish()]);
    let n = (g.width() * g.height()) as usize;
    let grad: Vec<f32> = ctx.read_buffer(&g.grad, 3 * n).unwrap();
    let touched: Vec<u32> = ctx.read_buffer(&g.touched, n).unwrap();
    let want: &[f32] = bytemuck::cast_slice(&cpu.grad);
    let scale = want.iter().fold(0.0f32, |a, b| a.max(b.abs()));
    assert!(scale > 0.1, "the view reaches the far field ({scale})");
    let d = max_abs_diff(want, &grad);
    // Vulkan lets atan and acos err by thousands of ULP (lavapipe: ~3e-4 rad here), which
    // moves a tap by up to ~0.01 texel and its bilinear weight by as much; a missing factor
    // (T, the mask, a channel) errs by tens of per cent.
    assert!(d < 1e-2 * scale, "max |Δ| {d} of {scale}");
    // Every texel the oracle touched with weight is flagged (the device may flag a few more
    // at a tap whose weight rounds differently, with a gradient of ~0).
    for &i in &cpu.touched {
        assert_eq!(touched[i as usize], 1, "texel {i}");
    }
    let extra = touched.iter().filter(|&&x| x == 1).count() - cpu.touched.len();
    assert!(extra <= 4, "{extra} texels flagged beyond the oracle's");
    // Pixels with depth, or covered by the map (T = 0), teach nothing: a view of depth
    // everywhere leaves the accumulator at zero.
    let hw = (W * H) as usize;
    let deep = Target::from_planes(&ctx, W, H, &vec![1.0; 4 * hw]);
    let h = GpuFarField::new(ctx.clone(), painted());
    let mut enc = ctx.device.create_command_encoder(&Default::default());
    h.accumulate(&mut enc, &cam, &vb, &tb, &deep);
    ctx.queue.submit([enc.finish()]);
    let grad: Vec<f32> = ctx.read_buffer(&h.grad, 3 * n).unwrap();
    assert!(grad.iter().all(|&x| x == 0.0));
}

#[test]
fn accumulated_gradient_equals_the_cpu_oracle() {
    accumulated_gradient(&Default::default());
}

#[test]
fn accumulated_gradient_without_float_atomics_equals_the_cpu_oracle() {
    accumulated_gradient(&GpuOptions {
        disable_float_atomics: true,
        ..Default::default()
    });
}

/// The same gradients into both: Adam moves the same texels by the same steps, three
/// times (per-texel step counts, bias correction, the [0, 1] clamp), and leaves the rest.
#[test]
fn sparse_adam_equals_the_cpu_oracle() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let mut cpu = painted();
    let mut g = GpuFarField::new(ctx.clone(), painted());
    let n = (g.width() * g.height()) as usize;
    for round in 0..3u32 {
        // Texels i ≡ round (mod 3) and every 7th get gradients of both signs, some large.
        let mut grad = vec![0f32; 3 * n];
        let mut touched = vec![0u32; n];
        for i in (0..n).filter(|i| i % 3 == round as usize || i % 7 == 0) {
            for c in 0..3 {
                grad[3 * i + c] = ((i * 3 + c) as f32 * 0.37).sin() * 4.0;
            }
            touched[i] = 1;
            cpu.grad[i] = [grad[3 * i], grad[3 * i + 1], grad[3 * i + 2]];
            cpu.touched.push(i as u32);
        }
        ctx.queue
            .write_buffer(&g.grad, 0, bytemuck::cast_slice(&grad));
        ctx.queue
            .write_buffer(&g.touched, 0, bytemuck::cast_slice(&touched));
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        g.step(&mut enc);
        ctx.queue.submit([enc.finish()]);
        cpu.step();
    }
    let snap = g.snapshot().unwrap();
    let (want, got) = (cpu.adam_state().0.to_vec(), snap.adam_state().0.to_vec());
    let d = max_abs_diff(&want, &got);
    assert!(d < 1e-5, "texels after three steps: max |Δ| {d}");
    let grad: Vec<f32> = ctx.read_buffer(&g.grad, 3 * n).unwrap();
    assert!(
        grad.iter().all(|&x| x == 0.0),
        "the step clears the gradient"
    );
    // The moments and step counts came back to the host too (what `observe` keeps).
    g.pull().unwrap();
    assert_eq!(g.host.steps, cpu.steps);
    let dm = max_abs_diff(cpu.adam_state().1, g.host.adam_state().1);
    assert!(dm < 1e-5, "first moments: max |Δ| {dm}");
}

/// An observation after device steps keeps the optimised texels it has seen and starts the
/// new ones from the view's colours, exactly as the oracle does from the same state.
#[test]
fn observation_keeps_what_the_device_optimised() {
    let Some(ctx) = gpu(&Default::default()) else {
        return;
    };
    let hw = (W * H) as usize;
    let front = camera(Se3::IDENTITY);
    let side = camera(Se3::exp([0.0, 0.0, 0.0, 0.0, 1.2, 0.0]));
    let grey = RgbImage::from_pixel(W, H, ::image::Rgb([100, 100, 100]));
    let red = RgbImage::from_pixel(W, H, ::image::Rgb([200, 30, 30]));
    let mut g = GpuFarField::new(
        ctx.clone(),
        FarField::new(&FarFieldConfig {
            enabled: true,
            width: 96,
            lr: 0.05,
        }),
    );
    assert!(g.observe(&front, &grey, |_| true).unwrap() > 0);
    // Steps towards brighter on the front view (dL/dC < 0 everywhere, no depth).
    let v = vec![-1.0f32; 3 * hw];
    let t = vec![1.0f32; hw];
    let target = Target::from_planes(&ctx, W, H, &vec![0.0; 4 * hw]);
    let (vb, tb) = (
        ctx.storage_buffer_init("v", &v),
        ctx.storage_buffer_init("t", &t),
    );
    for _ in 0..4 {
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        g.accumulate(&mut enc, &front, &vb, &tb, &target);
        g.step(&mut enc);
        ctx.queue.submit([enc.finish()]);
    }
    let optimised = g.snapshot().unwrap();
    let mut oracle = optimised.clone();
    let centre = optimised.sample(glam::DVec3::Z)[0];
    assert!(
        centre > 100.0 / 255.0 + 0.1,
        "four steps of 0.05 brightened the front: {centre}"
    );
    let fresh = g.observe(&side, &red, |_| true).unwrap();
    assert_eq!(fresh, oracle.observe(&side, &red, |_| true));
    let after = g.snapshot().unwrap();
    assert_eq!(after.adam_state().0, oracle.adam_state().0);
    assert_eq!(
        after.sample(glam::DVec3::Z),
        optimised.sample(glam::DVec3::Z)
    );
    assert!(g.coverage() > optimised.coverage());
}
