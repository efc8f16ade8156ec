//! Adam for the map on the GPU (`shaders/adam.wgsl`) and a small CPU Adam for the per-view
//! pose and exposure, which are a handful of floats.

use std::sync::Arc;

use crate::geometry::Se3;
use crate::gpu::kernels::adam::{self, AdamParams};
use crate::gpu::kernels::adam_rate_decay::{self, RateDecayParams};
use crate::gpu::kernels::common::{
    PARAM_COLOR, PARAM_LOG_SCALE, PARAM_MEAN, PARAM_OPACITY, PARAM_ROTATION,
};
use crate::gpu::{dispatch, grid_1d, GpuContext};

use super::exposure::{gain_gradient, Exposure};
use super::map::{GaussianMap, NUM_PARAMS};

pub use crate::config::LearningRates;

/// The rates as the Adam shader reads them: one per parameter component, `lr[c / 4][c % 4]`.
fn per_component(lr: &LearningRates) -> [[f32; 4]; 4] {
    let mut out = [0f32; 16];
    let at = |c: u32| c as usize;
    out[at(PARAM_MEAN)..at(PARAM_MEAN) + 3].fill(lr.mean);
    out[at(PARAM_LOG_SCALE)..at(PARAM_LOG_SCALE) + 3].fill(lr.log_scale);
    out[at(PARAM_ROTATION)..at(PARAM_ROTATION) + 4].fill(lr.rotation);
    out[at(PARAM_COLOR)..at(PARAM_COLOR) + 3].fill(lr.color);
    out[at(PARAM_OPACITY)] = lr.opacity;
    bytemuck::cast(out)
}

/// Stage: one Adam update of every Gaussian parameter from the accumulated gradients.
pub struct Adam {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
    pub lr: LearningRates,
    pub beta1: f32,
    pub beta2: f32,
    /// 3DGS uses 1e-15: gradients of far-away Gaussians are tiny but must still move them.
    pub eps: f32,
    /// Update only the Gaussians that received a gradient this step (`shaders/adam.wgsl`).
    pub sparse: bool,
    /// Per step a Gaussian is seen, its position rate is multiplied by this, down to
    /// [`MEAN_RATE_FLOOR`] of the initial (`None`: constant; the reference code: 0.99998).
    pub mean_rate_decay: Option<f32>,
    step: u32,
    /// The parameter block, created at the first step.
    params: Option<wgpu::Buffer>,
    decay: wgpu::ComputePipeline,
}

/// The lowest factor the position-rate decay takes a Gaussian's rate to (the reference
/// code's `lr_init · 0.1`).
pub const MEAN_RATE_FLOOR: f32 = 0.1;

impl Adam {
    pub fn new(ctx: Arc<GpuContext>, lr: LearningRates) -> Self {
        Self {
            pipeline: ctx.stage_pipeline(&adam::KERNEL),
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
            sparse: false,
            mean_rate_decay: None,
            step: 0,
            params: None,
            decay: ctx.stage_pipeline(&adam_rate_decay::KERNEL),
            ctx,
        }
    }

    pub fn steps(&self) -> u32 {
        self.step
    }

    /// Records one update of `map` from `map`'s gradient table.
    pub fn encode(&mut self, enc: &mut wgpu::CommandEncoder, map: &GaussianMap) {
        self.step += 1;
        let t = self.step as f64;
        let u = AdamParams {
            lr: per_component(&self.lr),
            count: map.len() as u32,
            capacity: map.capacity(),
            beta1: self.beta1,
            beta2: self.beta2,
            bias1: (1.0 - (self.beta1 as f64).powf(t)) as f32,
            bias2: (1.0 - (self.beta2 as f64).powf(t)) as f32,
            eps: self.eps,
            sparse: self.sparse as u32,
        };
        let ctx = &*self.ctx;
        // One parameter block, rewritten each step (no buffer created per step).
        let params = match &self.params {
            Some(b) => {
                ctx.queue.write_buffer(b, 0, bytemuck::bytes_of(&u));
                b.clone()
            }
            None => ctx.uniform_buffer("adam_params", &u),
        };
        self.params = Some(params.clone());
        let _span = tracing::trace_span!("adam").entered();
        let bg = ctx.bind(
            &self.pipeline,
            &adam::Bindings {
                ap: &params,
                values: &map.params,
                grads: &map.grads,
                m1: &map.adam_m,
                m2: &map.adam_v,
                mean_rate: &map.mean_rate,
            },
        );
        let grid = grid_1d(NUM_PARAMS as u32 * map.capacity(), adam::WORKGROUP_SIZE[0]);
        dispatch(enc, &self.pipeline, &bg, grid);
        // After the update: this step used the rate it had (the reference code's order).
        if let Some(decay) = self.mean_rate_decay {
            let u = RateDecayParams {
                count: map.len() as u32,
                capacity: map.capacity(),
                decay,
                floor: MEAN_RATE_FLOOR,
            };
            let params = ctx.uniform_buffer("rate_decay_params", &u);
            let bg = ctx.bind(
                &self.decay,
                &adam_rate_decay::Bindings {
                    rp: &params,
                    grads: &map.grads,
                    mean_rate: &map.mean_rate,
                },
            );
            let grid = grid_1d(map.len() as u32, adam_rate_decay::WORKGROUP_SIZE[0]);
            dispatch(enc, &self.decay, &bg, grid);
        }
    }
}

/// Adam on a small vector on the CPU (pose tangent, exposure).
#[derive(Clone, Debug)]
pub struct CpuAdam<const N: usize> {
    pub lr: [f64; N],
    m: [f64; N],
    v: [f64; N],
    step: u32,
}

impl<const N: usize> CpuAdam<N> {
    pub fn new(lr: [f64; N]) -> Self {
        Self {
            lr,
            m: [0.0; N],
            v: [0.0; N],
            step: 0,
        }
    }

    /// The Adam increment for `grad` (to be subtracted), skipping non-finite gradients.
    pub fn delta(&mut self, grad: [f64; N]) -> [f64; N] {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        self.step += 1;
        let t = self.step as f64;
        let mut out = [0.0; N];
        for i in 0..N {
            let g = if grad[i].is_finite() { grad[i] } else { 0.0 };
            self.m[i] = B1 * self.m[i] + (1.0 - B1) * g;
            self.v[i] = B2 * self.v[i] + (1.0 - B2) * g * g;
            let mh = self.m[i] / (1.0 - B1.powf(t));
            let vh = self.v[i] / (1.0 - B2.powf(t));
            out[i] = self.lr[i] * mh / (vh.sqrt() + 1e-15);
        }
        out
    }
}

/// Per-view camera refinement: `T_cw ← Exp(−Δ)·T_cw` with Δ from Adam on dL/d(ρ, θ), and the
/// exposure (a gain (a, b) or a 3×4 affine, [`Exposure`]). Defaults: MonoGS's pose rates are
/// per component; the reference code uses 1e-4 for the pose and 5e-4 for exposure.
#[derive(Clone, Debug)]
pub struct ViewOptimizer {
    pose: CpuAdam<6>,
    gain: CpuAdam<2>,
    affine: CpuAdam<12>,
    depth_affine: CpuAdam<2>,
}

impl ViewOptimizer {
    pub fn new(pose_lr: f64, exposure_lr: f64) -> Self {
        Self {
            pose: CpuAdam::new([pose_lr; 6]),
            gain: CpuAdam::new([exposure_lr; 2]),
            affine: CpuAdam::new([exposure_lr; 12]),
            depth_affine: CpuAdam::new([0.0; 2]),
        }
    }

    /// The depth scale and offset's learning rate (Adam's moments kept).
    pub fn set_depth_affine_lr(&mut self, lr: f64) {
        self.depth_affine.lr = [lr; 2];
    }

    pub fn depth_affine_lr(&self) -> f64 {
        self.depth_affine.lr[0]
    }

    /// One Adam step of the target depth's scale and offset `(s, o)` from dL/d(s, o).
    pub fn step_depth_affine(&mut self, affine: (f32, f32), grad: [f64; 2]) -> (f32, f32) {
        let d = self.depth_affine.delta(grad);
        (affine.0 - d[0] as f32, affine.1 - d[1] as f32)
    }

    /// Changes the pose learning rate, keeping Adam's moments (a schedule, not a restart).
    pub fn set_pose_lr(&mut self, lr: f64) {
        self.pose.lr = [lr; 6];
    }

    pub fn step_pose(&mut self, t_cw: &Se3, grad: [f64; 6]) -> Se3 {
        let d = self.pose.delta(grad);
        Se3::exp(d.map(|x| -x)) * *t_cw
    }

    /// One Adam step of the exposure from dL/dE (`v_rows`, the loss's gradient of `E = [M | t]`
    /// row by row), in the exposure's own parameters.
    pub fn step_exposure(&mut self, exposure: Exposure, v_rows: &[f32; 12]) -> Exposure {
        match exposure {
            Exposure::Gain { a, b } => {
                let d = self.gain.delta(gain_gradient(a, v_rows));
                Exposure::Gain {
                    a: a - d[0] as f32,
                    b: b - d[1] as f32,
                }
            }
            Exposure::Affine(rows) => {
                let d = self.affine.delta(v_rows.map(|v| v as f64));
                Exposure::Affine(std::array::from_fn(|r| {
                    std::array::from_fn(|k| rows[r][k] - d[4 * r + k] as f32)
                }))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ExposureModel;
    use crate::gpu::test_util::gpu;
    use crate::splat::Gaussian;

    /// A map holding `gs` and the rates both Adam tests step it with (one per group, far
    /// apart so that a component read from the wrong group shows).
    fn map_and_rates(ctx: &Arc<GpuContext>, gs: &[Gaussian]) -> (GaussianMap, LearningRates) {
        let mut map = GaussianMap::new(ctx.clone(), 256);
        map.add(gs, 0);
        let lr = LearningRates {
            mean: 0.1,
            log_scale: 0.01,
            rotation: 0.001,
            color: 0.02,
            opacity: 0.3,
        };
        (map, lr)
    }

    #[test]
    fn gpu_adam_matches_cpu_adam_and_ignores_nan() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let n = 300;
        let gs: Vec<Gaussian> = (0..n)
            .map(|i| {
                let f = i as f32 * 0.01;
                Gaussian {
                    mean: [f, -f, 1.0],
                    log_scale: [-2.0; 3],
                    rotation: [0.0, 0.0, 0.0, 1.0],
                    color: [0.5; 3],
                    opacity_logit: 0.0,
                }
            })
            .collect();
        let (map, lr) = map_and_rates(&ctx, &gs);
        let mut adam = Adam::new(ctx.clone(), lr);
        let per: [f32; 16] = bytemuck::cast(per_component(&lr));
        let mut cpu: Vec<CpuAdam<14>> = (0..n)
            .map(|_| CpuAdam::new(std::array::from_fn(|c| per[c] as f64)))
            .collect();
        let mut expect: Vec<[f64; 14]> =
            gs.iter().map(|g| g.to_array().map(|v| v as f64)).collect();
        let cap = map.capacity() as usize;
        for step in 0..3 {
            let mut grads = vec![0f32; NUM_PARAMS * cap];
            for i in 0..n {
                for c in 0..NUM_PARAMS {
                    grads[c * cap + i] = ((i * 7 + c * 3 + step) % 11) as f32 - 5.0;
                }
            }
            grads[5 * cap + 7] = f32::NAN;
            ctx.queue
                .write_buffer(&map.grads, 0, bytemuck::cast_slice(&grads));
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            adam.encode(&mut enc, &map);
            ctx.queue.submit([enc.finish()]);
            for i in 0..n {
                let g: [f64; 14] = std::array::from_fn(|c| grads[c * cap + i] as f64);
                let d = cpu[i].delta(g);
                for c in 0..NUM_PARAMS {
                    expect[i][c] -= d[c];
                }
            }
        }
        let got = map.read().unwrap();
        for i in 0..n {
            let a = got[i].to_array();
            for c in 0..NUM_PARAMS {
                assert!(
                    (a[c] as f64 - expect[i][c]).abs() < 1e-5,
                    "i={i} c={c}: {} vs {}",
                    a[c],
                    expect[i][c]
                );
                assert!(a[c].is_finite());
            }
        }
    }

    /// Sparse Adam with the reference code's betas: Gaussians without a gradient in a step
    /// keep values and moments; the others follow Adam with the global step's bias correction
    /// (an f64 reference written out here).
    #[test]
    fn sparse_adam_leaves_gaussians_without_gradient_alone() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let n = 200;
        let gs: Vec<Gaussian> = (0..n)
            .map(|i| Gaussian {
                mean: [i as f32 * 0.01, 0.5, 2.0],
                log_scale: [-3.0; 3],
                rotation: [0.0, 0.0, 0.0, 1.0],
                color: [0.5; 3],
                opacity_logit: 0.0,
            })
            .collect();
        let (map, lr) = map_and_rates(&ctx, &gs);
        let mut adam = Adam::new(ctx.clone(), lr);
        (adam.beta1, adam.beta2, adam.sparse) = (0.5, 0.99, true);
        let per: [f32; 16] = bytemuck::cast(per_component(&lr));
        let (b1, b2) = (0.5f64, 0.99f64);
        let mut m = vec![[0f64; 14]; n];
        let mut v = vec![[0f64; 14]; n];
        let mut expect: Vec<[f64; 14]> =
            gs.iter().map(|g| g.to_array().map(|x| x as f64)).collect();
        let cap = map.capacity() as usize;
        // Gaussian i sits out step s when (i + s) % 3 == 0; Gaussian 1 only gets a NaN (no
        // gradient either).
        let sits_out = |i: usize, s: usize| (i + s) % 3 == 0 || i == 1;
        for step in 0..4 {
            let mut grads = vec![0f32; NUM_PARAMS * cap];
            for i in (0..n).filter(|&i| !sits_out(i, step)) {
                for c in 0..NUM_PARAMS {
                    grads[c * cap + i] = ((i * 5 + c * 3 + step) % 7) as f32 - 3.0;
                }
            }
            grads[2 * cap + 1] = f32::NAN;
            ctx.queue
                .write_buffer(&map.grads, 0, bytemuck::cast_slice(&grads));
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            adam.encode(&mut enc, &map);
            ctx.queue.submit([enc.finish()]);
            let t = (step + 1) as f64;
            for i in (0..n).filter(|&i| !sits_out(i, step)) {
                for c in 0..NUM_PARAMS {
                    let g = grads[c * cap + i] as f64;
                    m[i][c] = b1 * m[i][c] + (1.0 - b1) * g;
                    v[i][c] = b2 * v[i][c] + (1.0 - b2) * g * g;
                    let (mh, vh) = (m[i][c] / (1.0 - b1.powf(t)), v[i][c] / (1.0 - b2.powf(t)));
                    expect[i][c] -= per[c] as f64 * mh / (vh.sqrt() + 1e-15);
                }
            }
        }
        let got = map.read().unwrap();
        for i in 0..n {
            let a = got[i].to_array();
            for c in 0..NUM_PARAMS {
                assert!(
                    (a[c] as f64 - expect[i][c]).abs() < 1e-5,
                    "i={i} c={c}: {} vs {}",
                    a[c],
                    expect[i][c]
                );
            }
        }
        assert_eq!(got[1].to_array(), gs[1].to_array(), "never had a gradient");
    }

    #[test]
    fn view_optimizer_descends() {
        // Minimise ‖t‖² of a pose's translation through the left-perturbation gradient.
        let mut opt = ViewOptimizer::new(0.05, 0.05);
        let mut t = Se3::exp([0.5, -0.3, 0.2, 0.1, 0.0, 0.0]);
        let start = t.translation.length();
        for _ in 0..100 {
            // L = ½‖t‖²; with T ← Exp(δ)T, t ← t + ρ + θ × t, so ∂L/∂ρ = t, ∂L/∂θ = t × t = 0.
            let g = [
                t.translation.x,
                t.translation.y,
                t.translation.z,
                0.0,
                0.0,
                0.0,
            ];
            t = opt.step_pose(&t, g);
        }
        assert!(
            t.translation.length() < 0.1 * start,
            "{}",
            t.translation.length()
        );
        // dL/dM[c][c] = 1 and dL/dt[c] = −1: the gain falls, the offset rises; the affine's
        // entries move against their own gradients.
        let mut v = [0f32; 12];
        for c in 0..3 {
            v[4 * c + c] = 1.0;
            v[4 * c + 3] = -1.0;
        }
        let Exposure::Gain { a, b } = opt.step_exposure(Exposure::default(), &v) else {
            panic!("a gain stays a gain")
        };
        assert!(a < 0.0 && b > 0.0);
        let e = opt.step_exposure(Exposure::identity(ExposureModel::Affine), &v);
        let Exposure::Affine(rows) = e else {
            panic!("an affine stays affine")
        };
        assert!(rows[1][1] < 1.0 && rows[1][3] > 0.0 && rows[1][0] == 0.0);
    }

    /// The position-rate decay lowers the rate of the Gaussians that were seen, step by step
    /// down to the floor, and only theirs; it survives a removal and an addition, and the
    /// mean's step follows the lowered rate.
    #[test]
    fn seen_gaussians_position_rates_decay_to_the_floor() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let g = |x: f32| Gaussian {
            mean: [x, 0.0, 1.0],
            log_scale: [-2.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
            color: [0.5; 3],
            opacity_logit: 0.0,
        };
        let (mut map, lr) = map_and_rates(&ctx, &[g(0.0), g(1.0), g(2.0)]);
        let mut adam = Adam::new(ctx.clone(), lr);
        adam.sparse = true;
        adam.mean_rate_decay = Some(0.5);
        let cap = map.capacity() as usize;
        let mut grads = vec![0f32; NUM_PARAMS * cap];
        // Gaussians 0 and 2 get a gradient on the mean's x; 1 none.
        grads[PARAM_MEAN as usize * cap] = 1.0;
        grads[PARAM_MEAN as usize * cap + 2] = 1.0;
        let mut xs = vec![];
        for _ in 0..5 {
            ctx.queue
                .write_buffer(&map.grads, 0, bytemuck::cast_slice(&grads));
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            adam.encode(&mut enc, &map);
            ctx.queue.submit([enc.finish()]);
            xs.push(map.read().unwrap()[0].mean[0]);
        }
        let rates = map.read_mean_rates().unwrap();
        assert_eq!(rates, [MEAN_RATE_FLOOR, 1.0, MEAN_RATE_FLOOR]);
        // A constant gradient makes Adam's step the rate itself: 1, ½, ¼, ⅛ of lr, then the floor.
        let steps: Vec<f32> = std::iter::once(-xs[0])
            .chain(xs.windows(2).map(|w| w[0] - w[1]))
            .map(|d| d / lr.mean)
            .collect();
        for (got, want) in steps.iter().zip([1.0, 0.5, 0.25, 0.125, 0.1]) {
            assert!((got - want).abs() < 1e-3, "steps {steps:?}");
        }
        // Removal keeps each survivor's rate; an addition starts at 1.
        map.remove(&[true, false, false]).unwrap();
        map.add(&[g(3.0)], 1);
        assert_eq!(map.read_mean_rates().unwrap(), [1.0, MEAN_RATE_FLOOR, 1.0]);
    }

    /// A schedule changes the step size, not Adam's state: after the same gradients, a rate
    /// cut to a tenth gives exactly a tenth of the step the unchanged optimiser takes.
    #[test]
    fn pose_rate_changes_keep_adams_moments() {
        let (mut a, mut b) = (ViewOptimizer::new(1e-3, 0.0), ViewOptimizer::new(1e-3, 0.0));
        let g = [0.3, -0.1, 0.2, 0.0, 0.0, 0.0];
        for _ in 0..5 {
            a.step_pose(&Se3::IDENTITY, g);
            b.step_pose(&Se3::IDENTITY, g);
        }
        b.set_pose_lr(1e-4);
        let (ta, tb) = (
            a.step_pose(&Se3::IDENTITY, g),
            b.step_pose(&Se3::IDENTITY, g),
        );
        let ratio = tb.translation.length() / ta.translation.length();
        assert!((ratio - 0.1).abs() < 1e-9, "{ratio}");
        let lr = LearningRates::default().scaled(0.5);
        assert_eq!(lr.mean, LearningRates::default().mean * 0.5);
        assert_eq!(lr.opacity, LearningRates::default().opacity * 0.5);
    }
}
