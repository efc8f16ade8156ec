//! The differentiable tile rasterizer (forward and backward), as a chain of WGSL stages:
//! project → depth sort → prefix sum of tile counts → intersections → stable tile sort →
//! tile ranges → rasterize; backward replays tiles back to front and then chains through the
//! projection to the raw parameters and the camera pose.

use std::sync::Arc;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::{
    bits_for, dispatch, grid_1d, with_common, GpuContext, GpuError, RadixSort, Reduce, Scan, Sorted,
};

use super::map::GaussianMap;

pub const TILE_SIZE: u32 = 16;
/// Planes of the forward output: r, g, b, depth, alpha.
pub const RENDER_PLANES: u32 = 5;
/// Planes of the backward input: dL/d r, g, b, depth.
pub const GRAD_PLANES: u32 = 4;
/// Floats per intersection in the backward slot buffer (common.wgsl `SLOT_STRIDE`).
const SLOT_STRIDE: u64 = 10;
/// vec4s per projected Gaussian (common.wgsl `PROJ_STRIDE`).
const PROJ_STRIDE: u64 = 3;
/// Floats per Gaussian in the pose partials (common.wgsl `POSE_STRIDE`).
const POSE_STRIDE: u64 = 8;

/// A view to render: pose `T_cw`, intrinsics (their width/height is the image size) and the
/// background colour composited behind the Gaussians.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub t_cw: Se3,
    pub intrinsics: PinholeIntrinsics,
    pub background: [f32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct CameraUniform {
    viewmat: [f32; 16],
    focal: [f32; 2],
    principal: [f32; 2],
    img_size: [u32; 2],
    tile_bounds: [u32; 2],
    background: [f32; 4],
    clamp_lim: [f32; 2],
    num_gaussians: u32,
    capacity: u32,
}

impl Camera {
    pub fn width(&self) -> u32 {
        self.intrinsics.width
    }

    pub fn height(&self) -> u32 {
        self.intrinsics.height
    }

    pub fn tiles(&self) -> (u32, u32) {
        (
            self.width().div_ceil(TILE_SIZE),
            self.height().div_ceil(TILE_SIZE),
        )
    }

    fn uniform(&self, num_gaussians: u32, capacity: u32) -> CameraUniform {
        let k = &self.intrinsics;
        let m = self.t_cw.to_mat4().as_mat4();
        let (tx, ty) = self.tiles();
        CameraUniform {
            viewmat: m.to_cols_array(),
            focal: [k.fx as f32, k.fy as f32],
            principal: [k.cx as f32, k.cy as f32],
            img_size: [k.width, k.height],
            tile_bounds: [tx, ty],
            background: [
                self.background[0],
                self.background[1],
                self.background[2],
                0.0,
            ],
            // 3DGS clamps x/z and y/z to 1.3× the half field of view when building J.
            clamp_lim: [
                (1.3 * 0.5 * k.width as f64 / k.fx) as f32,
                (1.3 * 0.5 * k.height as f64 / k.fy) as f32,
            ],
            num_gaussians,
            capacity,
        }
    }
}

/// What a forward pass produced: the image planes plus everything the backward pass replays.
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// Planar f32: r, g, b, depth, alpha (`RENDER_PLANES × H × W`).
    pub render: wgpu::Buffer,
    pub final_t: wgpu::Buffer,
    pub last_contrib: wgpu::Buffer,
    pub num_intersections: u32,
    pub num_gaussians: u32,
    map_generation: u64,
    camera: wgpu::Buffer,
    projected: wgpu::Buffer,
    tile_counts: wgpu::Buffer,
    gaussian_offset: wgpu::Buffer,
    sorted_vals: wgpu::Buffer,
    isect_gid: wgpu::Buffer,
    ranges: wgpu::Buffer,
    tiles: (u32, u32),
}

impl RenderOutput {
    /// Reads the planes back (r, g, b, depth, alpha), for export and tests.
    pub fn read(&self, ctx: &GpuContext) -> Result<Vec<f32>, GpuError> {
        ctx.read_buffer(
            &self.render,
            (RENDER_PLANES * self.width * self.height) as usize,
        )
    }
}

/// Assembles one variant of the backward template: the part before the first `//#section`
/// with its `//@DECLS`, `//@ENTRY` and `//@ACCUMULATE` markers replaced by the variant's
/// sections.
fn backward_variant(template: &str, variant: &str) -> String {
    let (body, sections) = template
        .split_once("//#section")
        .expect("template has sections");
    let sections = format!("//#section{sections}");
    let section = |name: &str| -> String {
        let tag = format!("//#section {variant}.{name}\n");
        let start = sections
            .find(&tag)
            .unwrap_or_else(|| panic!("missing section {variant}.{name}"))
            + tag.len();
        let rest = &sections[start..];
        rest[..rest.find("//#section").unwrap_or(rest.len())].to_string()
    };
    body.replace("//@DECLS\n", &section("decls"))
        .replace("//@ENTRY\n", &section("entry"))
        .replace("//@ACCUMULATE\n", &section("accumulate"))
}

/// Stage set of the rasterizer; build once per device.
pub struct Rasterizer {
    ctx: Arc<GpuContext>,
    project: wgpu::ComputePipeline,
    gather: wgpu::ComputePipeline,
    map: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
    raster: wgpu::ComputePipeline,
    /// Deterministic slot reduction, or the float-atomic variant where the adapter has it.
    raster_bwd: wgpu::ComputePipeline,
    atomic_backward: bool,
    project_bwd: wgpu::ComputePipeline,
    sort: RadixSort,
    scan: Scan,
    reduce: Reduce,
}

impl Rasterizer {
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        let isect = with_common(include_str!("../../shaders/intersections.wgsl"));
        Self {
            project: ctx.compute_pipeline(
                "project",
                &with_common(include_str!("../../shaders/project_forward.wgsl")),
                "main",
            ),
            gather: ctx.compute_pipeline("gather_counts", &isect, "gather_counts"),
            map: ctx.compute_pipeline("map_intersections", &isect, "map_intersections"),
            ranges: ctx.compute_pipeline("tile_ranges", &isect, "tile_ranges"),
            raster: ctx.compute_pipeline(
                "rasterize",
                &with_common(include_str!("../../shaders/rasterize.wgsl")),
                "main",
            ),
            raster_bwd: {
                let variant = match (ctx.float_atomics, ctx.subgroups) {
                    (true, true) => "subgroup",
                    (true, false) => "atomic",
                    _ => "slots",
                };
                let src = backward_variant(
                    include_str!("../../shaders/rasterize_backward.wgsl"),
                    variant,
                );
                ctx.compute_pipeline(
                    &format!("rasterize_backward_{variant}"),
                    &with_common(&src),
                    "main",
                )
            },
            atomic_backward: ctx.float_atomics,
            project_bwd: ctx.compute_pipeline(
                "project_backward",
                &with_common(include_str!("../../shaders/project_backward.wgsl")),
                "main",
            ),
            sort: RadixSort::new(&ctx),
            scan: Scan::new(&ctx),
            reduce: Reduce::new(&ctx),
            ctx,
        }
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Renders `map` from `camera`. Waits once for the GPU, to size the intersection list.
    pub fn forward(&self, map: &GaussianMap, camera: &Camera) -> Result<RenderOutput, GpuError> {
        let ctx = &*self.ctx;
        let (w, h) = (camera.width(), camera.height());
        let n = map.len() as u32;
        let (tiles_x, tiles_y) = camera.tiles();
        let num_tiles = tiles_x * tiles_y;
        let cam = ctx.uniform_buffer("camera", &camera.uniform(n, map.capacity()));
        let n64 = n.max(1) as u64;
        let projected = ctx.storage_buffer("projected", n64 * PROJ_STRIDE * 16);
        let tile_rect = ctx.storage_buffer("tile_rect", n64 * 8);
        let tile_counts = ctx.storage_buffer("tile_counts", n64 * 4);
        let depth_keys = ctx.storage_buffer("depth_keys", n64 * 4);
        let depth_ids = ctx.storage_buffer("depth_ids", n64 * 4);
        let keys_scratch = ctx.storage_buffer("depth_keys_scratch", n64 * 4);
        let ids_scratch = ctx.storage_buffer("depth_ids_scratch", n64 * 4);
        let offsets = ctx.storage_buffer("offsets", n64 * 4);
        let gaussian_offset = ctx.storage_buffer("gaussian_offset", n64 * 4);

        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let bg = ctx.bind(
            &self.project,
            &[
                &cam,
                &map.params,
                &projected,
                &tile_rect,
                &tile_counts,
                &depth_keys,
                &depth_ids,
            ],
        );
        dispatch(&mut enc, &self.project, &bg, grid_1d(n, 256));
        let sorted_ids = match self.sort.encode(
            ctx,
            &mut enc,
            &depth_keys,
            &depth_ids,
            &keys_scratch,
            &ids_scratch,
            n,
            32,
        ) {
            Sorted::Input => &depth_ids,
            Sorted::Scratch => &ids_scratch,
        };
        let iparams = ctx.uniform_buffer("isect_params", &[n, 0u32, tiles_x, num_tiles]);
        let bg = ctx.bind_at(
            &self.gather,
            &[
                (0, &iparams),
                (1, sorted_ids),
                (2, &tile_counts),
                (3, &offsets),
            ],
        );
        dispatch(&mut enc, &self.gather, &bg, grid_1d(n, 256));
        let total = self.scan.encode(ctx, &mut enc, &offsets, n);
        ctx.queue.submit([enc.finish()]);
        let m = if n == 0 {
            0
        } else {
            ctx.read_buffer::<u32>(&total, 1)?[0]
        };

        // The largest buffers are per intersection (10 f32 gradient slots each); refuse
        // cleanly instead of letting the allocation fail validation.
        let limit = ctx
            .limits
            .max_storage_buffer_binding_size
            .min(ctx.limits.max_buffer_size);
        let largest = SLOT_STRIDE * 4 * m as u64;
        if largest > limit {
            return Err(GpuError::Validation(format!(
                "{m} tile intersections need a {largest}-byte buffer; the adapter allows {limit} \
                 (fewer or smaller Gaussians, or a smaller image)"
            )));
        }
        let m64 = m.max(1) as u64;
        let isect_keys = ctx.storage_buffer("isect_keys", m64 * 4);
        let isect_vals = ctx.storage_buffer("isect_vals", m64 * 4);
        let isect_gid = ctx.storage_buffer("isect_gid", m64 * 4);
        let keys_scratch = ctx.storage_buffer("isect_keys_scratch", m64 * 4);
        let vals_scratch = ctx.storage_buffer("isect_vals_scratch", m64 * 4);
        let ranges = ctx.storage_buffer("ranges", num_tiles as u64 * 8);
        let hw = (w * h) as u64;
        let render = ctx.storage_buffer("render", RENDER_PLANES as u64 * hw * 4);
        let final_t = ctx.storage_buffer("final_t", hw * 4);
        let last_contrib = ctx.storage_buffer("last_contrib", hw * 4);

        let mut enc = ctx.device.create_command_encoder(&Default::default());
        // Tiles without intersections keep [0, 0): cleared explicitly, not by allocation.
        enc.clear_buffer(&ranges, 0, None);
        let iparams = ctx.uniform_buffer("isect_params", &[n, m, tiles_x, num_tiles]);
        let bg = ctx.bind_at(
            &self.map,
            &[
                (0, &iparams),
                (1, sorted_ids),
                (2, &tile_counts),
                (3, &offsets),
                (4, &tile_rect),
                (5, &isect_keys),
                (6, &isect_vals),
                (7, &isect_gid),
                (8, &gaussian_offset),
            ],
        );
        dispatch(&mut enc, &self.map, &bg, grid_1d(n, 256));
        let tile_bits = bits_for(num_tiles.saturating_sub(1));
        let (sorted_keys, sorted_vals) = match self.sort.encode(
            ctx,
            &mut enc,
            &isect_keys,
            &isect_vals,
            &keys_scratch,
            &vals_scratch,
            m,
            tile_bits,
        ) {
            Sorted::Input => (isect_keys, isect_vals),
            Sorted::Scratch => (keys_scratch, vals_scratch),
        };
        let bg = ctx.bind_at(
            &self.ranges,
            &[(0, &iparams), (1, &sorted_keys), (2, &ranges)],
        );
        dispatch(&mut enc, &self.ranges, &bg, grid_1d(m, 256));
        let bg = ctx.bind(
            &self.raster,
            &[
                &cam,
                &ranges,
                &sorted_vals,
                &isect_gid,
                &projected,
                &render,
                &final_t,
                &last_contrib,
            ],
        );
        dispatch(&mut enc, &self.raster, &bg, (tiles_x, tiles_y, 1));
        ctx.queue.submit([enc.finish()]);

        Ok(RenderOutput {
            width: w,
            height: h,
            render,
            final_t,
            last_contrib,
            num_intersections: m,
            num_gaussians: n,
            map_generation: map.generation(),
            camera: cam,
            projected,
            tile_counts,
            gaussian_offset,
            sorted_vals,
            isect_gid,
            ranges,
            tiles: (tiles_x, tiles_y),
        })
    }

    /// Records the backward pass for `v_render` (planar dL/d r, g, b, depth). Adds the parameter
    /// gradients into the map's gradient table and returns a buffer whose first six floats will
    /// be dL/d(ρ, θ) of this view's `T_cw` (left perturbation `T ← Exp(δ)·T`). Submit `enc`
    /// before changing the map. Fails if the map changed since `fwd` was rendered.
    pub fn backward(
        &self,
        enc: &mut wgpu::CommandEncoder,
        map: &GaussianMap,
        fwd: &RenderOutput,
        v_render: &wgpu::Buffer,
    ) -> Result<wgpu::Buffer, GpuError> {
        let ctx = &*self.ctx;
        if fwd.map_generation != map.generation() {
            return Err(GpuError::Validation(
                "the map changed between the forward and the backward pass".into(),
            ));
        }
        let n = fwd.num_gaussians;
        let slots = ctx.storage_buffer(
            "slots",
            SLOT_STRIDE * fwd.num_intersections.max(1) as u64 * 4,
        );
        let pose_partials = ctx.storage_buffer("pose_partials", POSE_STRIDE * n.max(1) as u64 * 4);
        let bg = ctx.bind(
            &self.raster_bwd,
            &[
                &fwd.camera,
                &fwd.ranges,
                &fwd.sorted_vals,
                &fwd.isect_gid,
                &fwd.projected,
                &fwd.final_t,
                &fwd.last_contrib,
                v_render,
                &slots,
            ],
        );
        if fwd.num_intersections > 0 {
            if self.atomic_backward {
                enc.clear_buffer(&slots, 0, None);
            }
            dispatch(enc, &self.raster_bwd, &bg, (fwd.tiles.0, fwd.tiles.1, 1));
        }
        let bg = ctx.bind(
            &self.project_bwd,
            &[
                &fwd.camera,
                &map.params,
                &fwd.tile_counts,
                &fwd.gaussian_offset,
                &slots,
                &map.grads,
                &pose_partials,
            ],
        );
        dispatch(enc, &self.project_bwd, &bg, grid_1d(n, 256));
        Ok(self
            .reduce
            .encode(ctx, enc, &pose_partials, n.max(1), POSE_STRIDE as u32, 6))
    }
}

#[cfg(test)]
mod tests {
    use super::backward_variant;

    #[test]
    fn backward_template_assembles_every_variant() {
        let t = include_str!("../../shaders/rasterize_backward.wgsl");
        for v in ["slots", "atomic", "subgroup"] {
            let src = backward_variant(t, v);
            assert!(!src.contains("//@") && !src.contains("//#section"), "{v}");
            assert_eq!(src.matches("fn main(").count(), 1, "{v}");
        }
        assert!(backward_variant(t, "atomic").contains("atomicAdd(&slots"));
        assert!(!backward_variant(t, "slots").contains("atomicAdd(&slots"));
        assert!(backward_variant(t, "subgroup").contains("subgroupAdd"));
    }

    /// The Rust side of the rasterizer's GPU interface agrees with the WGSL side, read by naga
    /// from the shaders themselves: shared constants, and `CameraUniform` against `Camera`
    /// member by member (offset and size under WGSL's uniform layout rules).
    #[test]
    fn rust_and_wgsl_layouts_agree() {
        use super::{CameraUniform, POSE_STRIDE, PROJ_STRIDE, SLOT_STRIDE, TILE_SIZE};
        let module = naga::front::wgsl::parse_str(crate::gpu::COMMON_WGSL).unwrap();
        let constant = |name: &str| -> u64 {
            let (_, c) = module
                .constants
                .iter()
                .find(|(_, c)| c.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("common.wgsl has no const {name}"));
            match module.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => v as u64,
                ref e => panic!("{name} is not a u32 literal: {e:?}"),
            }
        };
        assert_eq!(constant("TILE_SIZE"), TILE_SIZE as u64);
        assert_eq!(constant("NUM_PARAMS"), crate::splat::NUM_PARAMS as u64);
        assert_eq!(constant("SLOT_STRIDE"), SLOT_STRIDE);
        assert_eq!(constant("PROJ_STRIDE"), PROJ_STRIDE);
        assert_eq!(constant("POSE_STRIDE"), POSE_STRIDE);

        let mut layouter = naga::proc::Layouter::default();
        layouter.update(module.to_ctx()).unwrap();
        let (handle, ty) = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some("Camera"))
            .expect("common.wgsl has struct Camera");
        let naga::TypeInner::Struct { members, span } = &ty.inner else {
            panic!("Camera is not a struct");
        };
        assert_eq!(layouter[handle].size, *span);
        assert_eq!(*span as usize, std::mem::size_of::<CameraUniform>());
        let rust: [(&str, usize); 9] = [
            ("viewmat", std::mem::offset_of!(CameraUniform, viewmat)),
            ("focal", std::mem::offset_of!(CameraUniform, focal)),
            ("principal", std::mem::offset_of!(CameraUniform, principal)),
            ("img_size", std::mem::offset_of!(CameraUniform, img_size)),
            (
                "tile_bounds",
                std::mem::offset_of!(CameraUniform, tile_bounds),
            ),
            (
                "background",
                std::mem::offset_of!(CameraUniform, background),
            ),
            ("clamp_lim", std::mem::offset_of!(CameraUniform, clamp_lim)),
            (
                "num_gaussians",
                std::mem::offset_of!(CameraUniform, num_gaussians),
            ),
            ("capacity", std::mem::offset_of!(CameraUniform, capacity)),
        ];
        let wgsl: Vec<(&str, usize)> = members
            .iter()
            .map(|m| (m.name.as_deref().unwrap(), m.offset as usize))
            .collect();
        assert_eq!(wgsl, rust.to_vec());
    }
}
