//! The differentiable tile rasterizer (forward and backward), as a chain of WGSL stages:
//! project → depth sort → prefix sum of tile counts → intersections → stable tile sort →
//! tile ranges → rasterize; backward replays tiles back to front and then chains through the
//! projection to the raw parameters and the camera pose.

use std::sync::Arc;

use crate::geometry::{PinholeIntrinsics, Se3};
use crate::gpu::kernels::{
    common, gather_counts, intersections_common::IsectParams, map_intersections, project_backward,
    project_forward, rasterize, rasterize_backward, tile_ranges,
};
use crate::gpu::{
    bits_for, dispatch, grid_1d, GpuContext, GpuError, RadixSort, Reduce, Scan, Sorted, Workspace,
};

use super::map::GaussianMap;

pub const TILE_SIZE: u32 = common::TILE_SIZE;
/// Planes of the forward output: r, g, b, depth, alpha.
pub const RENDER_PLANES: u32 = common::RENDER_PLANES;
/// Planes of the backward input: dL/d r, g, b, depth.
pub const GRAD_PLANES: u32 = common::GRAD_PLANES;
/// Floats per intersection in the backward slot buffer.
const SLOT_STRIDE: u64 = common::SLOT_STRIDE as u64;
/// vec4s per projected Gaussian.
const PROJ_STRIDE: u64 = common::PROJ_STRIDE as u64;
/// Floats per Gaussian in the pose partials.
const POSE_STRIDE: u64 = common::POSE_STRIDE as u64;

/// A view to render: pose `T_cw`, intrinsics (their width/height is the image size) and the
/// background colour composited behind the Gaussians.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub t_cw: Se3,
    pub intrinsics: PinholeIntrinsics,
    pub background: [f32; 3],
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

    fn uniform(&self, num_gaussians: u32, capacity: u32, backdrop: bool) -> common::Camera {
        let k = &self.intrinsics;
        let m = self.t_cw.to_mat4().as_mat4();
        let (tx, ty) = self.tiles();
        common::Camera {
            viewmat: m.to_cols_array_2d(),
            focal: [k.fx as f32, k.fy as f32],
            principal: [k.cx as f32, k.cy as f32],
            img_size: [k.width, k.height],
            tile_bounds: [tx, ty],
            background: [
                self.background[0],
                self.background[1],
                self.background[2],
                if backdrop { 1.0 } else { 0.0 },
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
    /// u32 per pixel: the Gaussian of the largest blending weight, [`NO_GAUSSIAN`] where
    /// none blended (expansion's coarse-Gaussian replacement reads it).
    pub main_gaussian: wgpu::Buffer,
    pub num_intersections: u32,
    pub num_gaussians: u32,
    map_generation: u64,
    camera: wgpu::Buffer,
    /// The per-pixel background composited behind the map (a placeholder when none was given).
    backdrop: wgpu::Buffer,
    projected: wgpu::Buffer,
    tile_counts: wgpu::Buffer,
    first_isect_from_gaussian: wgpu::Buffer,
    isect_from_sorted: wgpu::Buffer,
    gaussian_from_isect: wgpu::Buffer,
    ranges: wgpu::Buffer,
    tiles: (u32, u32),
}

/// [`RenderOutput::main_gaussian`] where no Gaussian blended.
pub const NO_GAUSSIAN: u32 = u32::MAX;

impl RenderOutput {
    /// Each pixel's main contributor (see [`RenderOutput::main_gaussian`]).
    pub fn read_main_gaussians(&self, ctx: &GpuContext) -> Result<Vec<u32>, GpuError> {
        ctx.read_buffer(&self.main_gaussian, (self.width * self.height) as usize)
    }

    /// Reads the planes back (r, g, b, depth, alpha), for export and tests.
    pub fn read(&self, ctx: &GpuContext) -> Result<Vec<f32>, GpuError> {
        ctx.read_buffer(
            &self.render,
            (RENDER_PLANES * self.width * self.height) as usize,
        )
    }
}

/// Stage 1's output ([`Rasterizer::project`]): per Gaussian, in the map's order unless named.
struct Projection {
    num_gaussians: u32,
    camera: wgpu::Buffer,
    /// `PROJ_STRIDE` vec4 per Gaussian (common.wgsl).
    projected: wgpu::Buffer,
    /// Covered tiles, (x0 | y0 << 16, x1 | y1 << 16) inclusive.
    tile_rect: wgpu::Buffer,
    tile_counts: wgpu::Buffer,
    /// The depth sort's order: the Gaussian at each depth rank.
    gaussian_from_depth: wgpu::Buffer,
    /// By depth rank: the first intersection of that Gaussian (exclusive scan of the counts).
    isect_offsets: wgpu::Buffer,
    /// One u32: the number of intersections.
    total_isects: wgpu::Buffer,
}

/// Stage 2's output ([`Rasterizer::intersect`]), with the encoder it was recorded into.
struct Intersections {
    encoder: wgpu::CommandEncoder,
    /// The entry (= gradient slot) at each position of the tile-sorted list.
    isect_from_sorted: wgpu::Buffer,
    gaussian_from_isect: wgpu::Buffer,
    first_isect_from_gaussian: wgpu::Buffer,
    /// [start, end) of each tile in the sorted list.
    ranges: wgpu::Buffer,
}

/// A view projected by [`Rasterizer::project_many`], with its intersection count.
pub struct Projected {
    projection: Projection,
    m: u32,
}

/// Renders with at most this many intersections are checked in the library's unit tests (the
/// check reads the list back: cheap for test-sized images, not for benchmarks).
#[cfg(test)]
const DEBUG_CHECK_MAX_ISECTS: u32 = 1 << 16;

/// Unit tests (every render the library's tests make): the intersection list of a forward pass is well formed — the tile ranges
/// tile the sorted list in order (every entry in exactly one tile's range, tiles in
/// increasing order), `isect_from_sorted` is a permutation, and every entry names a Gaussian
/// of the map. A broken sort or scan would otherwise show up only as a wrong image.
#[cfg(test)]
fn debug_check(ctx: &GpuContext, out: &RenderOutput) -> Result<(), GpuError> {
    let m = out.num_intersections as usize;
    let tiles = (out.tiles.0 * out.tiles.1) as usize;
    let ranges: Vec<u32> = ctx.read_buffer(&out.ranges, 2 * tiles)?;
    let mut next = 0u32;
    for t in 0..tiles {
        let (start, end) = (ranges[2 * t], ranges[2 * t + 1]);
        if start == end {
            continue;
        }
        assert!(
            start == next && end > start,
            "tile {t}: range [{start}, {end}) does not follow {next}"
        );
        next = end;
    }
    assert_eq!(
        next as usize, m,
        "the tile ranges cover {next} of {m} intersections"
    );
    if m == 0 {
        return Ok(());
    }
    let isect_from_sorted: Vec<u32> = ctx.read_buffer(&out.isect_from_sorted, m)?;
    let mut seen = vec![false; m];
    for &e in &isect_from_sorted {
        assert!(
            (e as usize) < m && !std::mem::replace(&mut seen[e as usize], true),
            "isect_from_sorted is not a permutation (entry {e})"
        );
    }
    let gaussian_from_isect: Vec<u32> = ctx.read_buffer(&out.gaussian_from_isect, m)?;
    assert!(
        gaussian_from_isect.iter().all(|&g| g < out.num_gaussians),
        "an intersection names a Gaussian past the map's {}",
        out.num_gaussians
    );
    Ok(())
}

// One workgroup per tile, dispatched over the tile grid: rasterize.wgsl's 16×8 invocations
// draw two rows each.
const _: () = assert!(
    rasterize::WORKGROUP_SIZE[0] == TILE_SIZE && 2 * rasterize::WORKGROUP_SIZE[1] == TILE_SIZE
);

/// Stage set of the rasterizer; build once per device.
pub struct Rasterizer {
    ctx: Arc<GpuContext>,
    project: wgpu::ComputePipeline,
    gather: wgpu::ComputePipeline,
    map: wgpu::ComputePipeline,
    ranges: wgpu::ComputePipeline,
    raster: wgpu::ComputePipeline,
    /// Deterministic slot reduction, or the float-atomic variant where the adapter has it
    /// (with subgroup sums on top where those are enabled: `GpuContext::defs`).
    raster_bwd: wgpu::ComputePipeline,
    atomic_backward: bool,
    project_bwd: wgpu::ComputePipeline,
    sort: RadixSort,
    scan: Scan,
    reduce: Reduce,
    /// Where its buffers come from: fresh, or (the trainer's) kept across steps.
    ws: Workspace,
}

impl Rasterizer {
    /// A rasterizer that creates its buffers for each render.
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self::with_workspace(ctx, Workspace::fresh())
    }

    /// A rasterizer for an optimisation loop: its buffers are kept from one round to the
    /// next ([`recycle`](Self::recycle) starts a round; renders of the round before are then
    /// overwritten).
    pub fn pooled(ctx: Arc<GpuContext>) -> Self {
        Self::with_workspace(ctx, Workspace::pooled())
    }

    /// Starts a round of a pooled rasterizer: the renders it gave before are done with.
    pub fn recycle(&self) {
        self.ws.recycle();
    }

    /// Buffers its workspace has created (see [`Workspace::created`]).
    pub fn buffers_created(&self) -> u64 {
        self.ws.created()
    }

    fn with_workspace(ctx: Arc<GpuContext>, ws: Workspace) -> Self {
        Self {
            project: ctx.stage_pipeline(&project_forward::KERNEL),
            gather: ctx.stage_pipeline(&gather_counts::KERNEL),
            map: ctx.stage_pipeline(&map_intersections::KERNEL),
            ranges: ctx.stage_pipeline(&tile_ranges::KERNEL),
            raster: ctx.stage_pipeline(&rasterize::KERNEL),
            raster_bwd: ctx.stage_pipeline(&rasterize_backward::KERNEL),
            atomic_backward: ctx.defs().contains(&"FLOAT_ATOMICS"),
            project_bwd: ctx.stage_pipeline(&project_backward::KERNEL),
            sort: RadixSort::new(&ctx),
            scan: Scan::new(&ctx),
            reduce: Reduce::new(&ctx),
            ws,
            ctx,
        }
    }

    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Renders `map` from `camera`: [`project`](Self::project) (and depth sort),
    /// [`intersect`](Self::intersect) (the tile-sorted intersection list), then the tile
    /// rasterization. Waits once for the GPU, to size the intersection list ([`forward_many`]
    /// waits once for several views); in the unit tests,
    /// small renders also check the intersection list (`debug_check`).
    pub fn forward(&self, map: &GaussianMap, camera: &Camera) -> Result<RenderOutput, GpuError> {
        self.forward_over(map, camera, None)
    }

    /// As [`forward`](Self::forward), with a per-pixel background `backdrop` (planar r, g, b,
    /// `3 × H × W` f32, e.g. [`FarField::backdrop`](super::far::FarField::backdrop)) added to
    /// the camera's uniform one behind the map: C = Σ cᵢαᵢTᵢ + T·(background + backdrop). The
    /// backward pass of this render gives the Gaussians' gradients through it (the backdrop's
    /// own, T·dL/dC, is the far field's business: `FarField::accumulate`).
    pub fn forward_over(
        &self,
        map: &GaussianMap,
        camera: &Camera,
        backdrop: Option<&wgpu::Buffer>,
    ) -> Result<RenderOutput, GpuError> {
        let mut out = self.forward_many(map, &[(camera, backdrop)])?;
        Ok(out.pop().expect("one view, one render"))
    }

    /// [`forward_over`](Self::forward_over) for several views of one map, waiting for the GPU
    /// once for all their intersection counts (instead of once per view): every view is
    /// projected first, then each is intersected and rasterized. The renders are the ones
    /// `forward_over` gives each view.
    pub fn forward_many(
        &self,
        map: &GaussianMap,
        views: &[(&Camera, Option<&wgpu::Buffer>)],
    ) -> Result<Vec<RenderOutput>, GpuError> {
        self.project_many(map, views)?
            .into_iter()
            .zip(views)
            .map(|(p, (camera, backdrop))| self.rasterize(map, p, camera, *backdrop))
            .collect()
    }

    /// The first half of [`forward_many`](Self::forward_many): every view projected and its
    /// intersection count read, with one wait. [`rasterize`](Self::rasterize) finishes each
    /// view when its turn comes, so that only one view's intersection list and render exist
    /// at a time (an optimisation step's loss and backward pass consume each before the next).
    pub fn project_many(
        &self,
        map: &GaussianMap,
        views: &[(&Camera, Option<&wgpu::Buffer>)],
    ) -> Result<Vec<Projected>, GpuError> {
        let _span = tracing::trace_span!(
            "rasterize_forward",
            gaussians = map.len(),
            views = views.len()
        )
        .entered();
        let projections: Vec<Projection> = views
            .iter()
            .map(|(camera, backdrop)| self.project(map, camera, backdrop.is_some()))
            .collect();
        let counts: Vec<(&wgpu::Buffer, u64)> = projections
            .iter()
            .filter(|p| p.num_gaussians > 0)
            .map(|p| (&p.total_isects, 4))
            .collect();
        let mut counts =
            bytemuck::pod_collect_to_vec::<u8, u32>(&self.ctx.read_ranges(&counts)?).into_iter();
        Ok(projections
            .into_iter()
            .map(|projection| {
                let m = if projection.num_gaussians == 0 {
                    0
                } else {
                    counts.next().expect("a count per projected view")
                };
                Projected { projection, m }
            })
            .collect())
    }

    /// The rest of the forward pass of a view [`project_many`](Self::project_many) projected
    /// (the same camera and backdrop).
    pub fn rasterize(
        &self,
        map: &GaussianMap,
        projected: Projected,
        camera: &Camera,
        backdrop: Option<&wgpu::Buffer>,
    ) -> Result<RenderOutput, GpuError> {
        let Projected { projection, m } = projected;
        let ctx = &*self.ctx;
        let (w, h) = (camera.width(), camera.height());
        let isects = self.intersect(&projection, camera, m)?;

        let hw = (w * h) as u64;
        let render = self
            .ws
            .storage(ctx, "render", RENDER_PLANES as u64 * hw * 4);
        let final_t = self.ws.storage(ctx, "final_t", hw * 4);
        let last_contrib = self.ws.storage(ctx, "last_contrib", hw * 4);
        let main_gaussian = self.ws.storage(ctx, "main_gaussian", hw * 4);
        let backdrop = match backdrop {
            Some(b) => {
                if b.size() < 3 * hw * 4 {
                    return Err(GpuError::Validation(format!(
                        "the backdrop has {} bytes, a {w}x{h} view needs {}",
                        b.size(),
                        3 * hw * 4
                    )));
                }
                b.clone()
            }
            // Never read (background.w = 0), but every binding needs a buffer.
            None => self.ws.storage(ctx, "no_backdrop", 16),
        };
        let mut enc = isects.encoder;
        let (tiles_x, tiles_y) = camera.tiles();
        {
            let _span = tracing::trace_span!("rasterize").entered();
            let bg = ctx.bind(
                &self.raster,
                &rasterize::Bindings {
                    cam: &projection.camera,
                    ranges: &isects.ranges,
                    isect_from_sorted: &isects.isect_from_sorted,
                    gaussian_from_isect: &isects.gaussian_from_isect,
                    projected: &projection.projected,
                    render: &render,
                    final_t: &final_t,
                    last_contrib: &last_contrib,
                    backdrop: &backdrop,
                    main_gaussian: &main_gaussian,
                },
            );
            dispatch(&mut enc, &self.raster, &bg, (tiles_x, tiles_y, 1));
        }
        ctx.queue.submit([enc.finish()]);

        let out = RenderOutput {
            width: w,
            height: h,
            render,
            final_t,
            last_contrib,
            main_gaussian,
            num_intersections: m,
            num_gaussians: projection.num_gaussians,
            map_generation: map.generation(),
            camera: projection.camera,
            backdrop,
            projected: projection.projected,
            tile_counts: projection.tile_counts,
            first_isect_from_gaussian: isects.first_isect_from_gaussian,
            isect_from_sorted: isects.isect_from_sorted,
            gaussian_from_isect: isects.gaussian_from_isect,
            ranges: isects.ranges,
            tiles: (tiles_x, tiles_y),
        };
        // Three readbacks and a wait per forward pass: in the unit tests only, not in debug
        // binaries and the integration tests that spawn them.
        #[cfg(test)]
        if m <= DEBUG_CHECK_MAX_ISECTS {
            let mark = ctx.host_waits();
            debug_check(ctx, &out)?;
            ctx.forget_waits_since(mark);
        }
        Ok(out)
    }

    /// Stage 1: projects every Gaussian (2D mean, conic, colour, covered tile rectangle),
    /// sorts them by depth, gathers their tile counts in depth order and scans them into each
    /// Gaussian's first intersection. Submitted; the total count is read by the caller.
    fn project(&self, map: &GaussianMap, camera: &Camera, backdrop: bool) -> Projection {
        let ctx = &*self.ctx;
        let n = map.len() as u32;
        let (tiles_x, tiles_y) = camera.tiles();
        let camera_uniform =
            self.ws
                .uniform(ctx, "camera", &camera.uniform(n, map.capacity(), backdrop));
        let n64 = n.max(1) as u64;
        let projected = self.ws.storage(ctx, "projected", n64 * PROJ_STRIDE * 16);
        let tile_rect = self.ws.storage(ctx, "tile_rect", n64 * 8);
        let tile_counts = self.ws.storage(ctx, "tile_counts", n64 * 4);
        let depth_keys = self.ws.storage(ctx, "depth_keys", n64 * 4);
        let depth_ids = self.ws.storage(ctx, "depth_ids", n64 * 4);
        let keys_scratch = self.ws.storage(ctx, "depth_keys_scratch", n64 * 4);
        let ids_scratch = self.ws.storage(ctx, "depth_ids_scratch", n64 * 4);
        let isect_offsets = self.ws.storage(ctx, "isect_offsets", n64 * 4);

        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let _span = tracing::trace_span!("project_forward").entered();
            let bg = ctx.bind(
                &self.project,
                &project_forward::Bindings {
                    cam: &camera_uniform,
                    params: &map.params,
                    projected: &projected,
                    tile_rect: &tile_rect,
                    tile_counts: &tile_counts,
                    depth_keys: &depth_keys,
                    depth_ids: &depth_ids,
                },
            );
            let grid = grid_1d(n, project_forward::WORKGROUP_SIZE[0]);
            dispatch(&mut enc, &self.project, &bg, grid);
        }
        let gaussian_from_depth = match self.sort.encode(
            ctx,
            &self.ws,
            &mut enc,
            &depth_keys,
            &depth_ids,
            &keys_scratch,
            &ids_scratch,
            n,
            32,
        ) {
            Sorted::Input => depth_ids,
            Sorted::Scratch => ids_scratch,
        };
        let params = self.ws.uniform(
            ctx,
            "isect_params",
            &IsectParams {
                num_gaussians: n,
                num_isects: 0,
                tiles_x,
                num_tiles: tiles_x * tiles_y,
            },
        );
        {
            let _span = tracing::trace_span!("gather_counts").entered();
            let bg = ctx.bind(
                &self.gather,
                &gather_counts::Bindings {
                    ip: &params,
                    gaussian_from_depth: &gaussian_from_depth,
                    tile_counts: &tile_counts,
                    counts_sorted: &isect_offsets,
                },
            );
            let grid = grid_1d(n, gather_counts::WORKGROUP_SIZE[0]);
            dispatch(&mut enc, &self.gather, &bg, grid);
        }
        let total_isects = self.scan.encode(ctx, &self.ws, &mut enc, &isect_offsets, n);
        ctx.queue.submit([enc.finish()]);
        Projection {
            num_gaussians: n,
            camera: camera_uniform,
            projected,
            tile_rect,
            tile_counts,
            gaussian_from_depth,
            isect_offsets,
            total_isects,
        }
    }

    /// Stage 2: the `m` intersections (Gaussian × covered tile, in depth order), stably sorted
    /// by tile, and each tile's range of the sorted list. Recorded into the returned encoder,
    /// not submitted. Refuses an intersection count whose buffers the adapter cannot bind.
    fn intersect(
        &self,
        projection: &Projection,
        camera: &Camera,
        m: u32,
    ) -> Result<Intersections, GpuError> {
        let ctx = &*self.ctx;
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
        let n = projection.num_gaussians;
        let (tiles_x, tiles_y) = camera.tiles();
        let num_tiles = tiles_x * tiles_y;
        let m64 = m.max(1) as u64;
        let tile_from_isect = self.ws.storage(ctx, "tile_from_isect", m64 * 4);
        let isect_ids = self.ws.storage(ctx, "isect_ids", m64 * 4);
        let gaussian_from_isect = self.ws.storage(ctx, "gaussian_from_isect", m64 * 4);
        let keys_scratch = self.ws.storage(ctx, "tile_from_isect_scratch", m64 * 4);
        let ids_scratch = self.ws.storage(ctx, "isect_ids_scratch", m64 * 4);
        let first_isect_from_gaussian =
            self.ws
                .storage(ctx, "first_isect_from_gaussian", n.max(1) as u64 * 4);
        let ranges = self.ws.storage(ctx, "ranges", num_tiles as u64 * 8);

        let mut enc = ctx.device.create_command_encoder(&Default::default());
        // Tiles without intersections keep [0, 0): cleared explicitly, not by allocation.
        enc.clear_buffer(&ranges, 0, None);
        let params = self.ws.uniform(
            ctx,
            "isect_params",
            &IsectParams {
                num_gaussians: n,
                num_isects: m,
                tiles_x,
                num_tiles,
            },
        );
        {
            let _span = tracing::trace_span!("map_intersections").entered();
            let bg = ctx.bind(
                &self.map,
                &map_intersections::Bindings {
                    ip: &params,
                    gaussian_from_depth: &projection.gaussian_from_depth,
                    tile_counts: &projection.tile_counts,
                    isect_offsets: &projection.isect_offsets,
                    tile_rect: &projection.tile_rect,
                    tile_from_isect: &tile_from_isect,
                    isect_ids: &isect_ids,
                    gaussian_from_isect: &gaussian_from_isect,
                    first_isect_from_gaussian: &first_isect_from_gaussian,
                },
            );
            let grid = grid_1d(n, map_intersections::WORKGROUP_SIZE[0]);
            dispatch(&mut enc, &self.map, &bg, grid);
        }
        let tile_bits = bits_for(num_tiles.saturating_sub(1));
        // The sort carries each entry's own index, so its values become isect_from_sorted.
        let (tile_from_sorted, isect_from_sorted) = match self.sort.encode(
            ctx,
            &self.ws,
            &mut enc,
            &tile_from_isect,
            &isect_ids,
            &keys_scratch,
            &ids_scratch,
            m,
            tile_bits,
        ) {
            Sorted::Input => (tile_from_isect, isect_ids),
            Sorted::Scratch => (keys_scratch, ids_scratch),
        };
        {
            let _span = tracing::trace_span!("tile_ranges").entered();
            let bg = ctx.bind(
                &self.ranges,
                &tile_ranges::Bindings {
                    ip: &params,
                    tile_from_sorted: &tile_from_sorted,
                    ranges: &ranges,
                },
            );
            let grid = grid_1d(m, tile_ranges::WORKGROUP_SIZE[0]);
            dispatch(&mut enc, &self.ranges, &bg, grid);
        }
        Ok(Intersections {
            encoder: enc,
            isect_from_sorted,
            gaussian_from_isect,
            first_isect_from_gaussian,
            ranges,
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
        let slots = self.ws.storage(
            ctx,
            "slots",
            SLOT_STRIDE * fwd.num_intersections.max(1) as u64 * 4,
        );
        let pose_partials =
            self.ws
                .storage(ctx, "pose_partials", POSE_STRIDE * n.max(1) as u64 * 4);
        if fwd.num_intersections > 0 {
            let _span = tracing::trace_span!("rasterize_backward").entered();
            let bg = ctx.bind(
                &self.raster_bwd,
                &rasterize_backward::Bindings {
                    cam: &fwd.camera,
                    ranges: &fwd.ranges,
                    isect_from_sorted: &fwd.isect_from_sorted,
                    gaussian_from_isect: &fwd.gaussian_from_isect,
                    projected: &fwd.projected,
                    final_t: &fwd.final_t,
                    last_contrib: &fwd.last_contrib,
                    v_render,
                    slots: &slots,
                    backdrop: &fwd.backdrop,
                },
            );
            if self.atomic_backward {
                enc.clear_buffer(&slots, 0, None);
            }
            dispatch(enc, &self.raster_bwd, &bg, (fwd.tiles.0, fwd.tiles.1, 1));
        }
        {
            let _span = tracing::trace_span!("project_backward").entered();
            let bg = ctx.bind(
                &self.project_bwd,
                &project_backward::Bindings {
                    cam: &fwd.camera,
                    params: &map.params,
                    tile_counts: &fwd.tile_counts,
                    first_isect_from_gaussian: &fwd.first_isect_from_gaussian,
                    slots: &slots,
                    grads: &map.grads,
                    pose_partials: &pose_partials,
                },
            );
            let grid = grid_1d(n, project_backward::WORKGROUP_SIZE[0]);
            dispatch(enc, &self.project_bwd, &bg, grid);
        }
        Ok(self.reduce.encode(
            ctx,
            &self.ws,
            enc,
            &pose_partials,
            n.max(1),
            POSE_STRIDE as u32,
            6,
        ))
    }
}

#[cfg(test)]
mod tests {
    use crate::gpu::kernels::rasterize_backward::KERNEL;

    /// Each definition set gives its own accumulation (every set validated at build time).
    #[test]
    fn backward_variants_accumulate_as_named() {
        let variant = |defs: &[&str]| KERNEL.variant(defs).unwrap().source;
        let slots = variant(&[]);
        let atomic = variant(&["FLOAT_ATOMICS"]);
        let subgroup = variant(&["FLOAT_ATOMICS", "SUBGROUPS"]);
        assert!(!slots.contains("atomicAdd(&slots") && slots.contains("red2[lid] = sum"));
        assert!(atomic.contains("atomicAdd(&slots") && !atomic.contains("subgroupAdd("));
        assert!(subgroup.contains("subgroupAdd(") && subgroup.contains("sg_lane == 0u"));
    }
}
