//! Deterministic column sums of an f32 table on the GPU (`shaders/reduce.wgsl`).

use super::kernels::reduce::{self, ReduceParams};
use super::{dispatch, grid_1d, GpuContext, Workspace};

/// Rows per workgroup, one per invocation.
const BLOCK: u32 = reduce::WORKGROUP_SIZE[0];

/// Stage: sums the first `cols` columns of a `rows × stride` table.
pub struct Reduce {
    pipeline: wgpu::ComputePipeline,
}

impl Reduce {
    pub fn new(ctx: &GpuContext) -> Self {
        Self {
            pipeline: ctx.stage_pipeline(&reduce::KERNEL),
        }
    }

    /// Records the reduction; the returned buffer's first `cols` floats will be the sums.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        ws: &Workspace,
        enc: &mut wgpu::CommandEncoder,
        input: &wgpu::Buffer,
        rows: u32,
        stride: u32,
        cols: u32,
    ) -> wgpu::Buffer {
        let _span = tracing::trace_span!("reduce", rows).entered();
        let blocks = rows.div_ceil(BLOCK).max(1);
        let out = ws.storage(ctx, "reduce_out", (blocks * stride) as u64 * 4);
        let params = ws.uniform(
            ctx,
            "reduce_params",
            &ReduceParams {
                rows,
                stride,
                cols,
                num_blocks: blocks,
            },
        );
        let bg = ctx.bind(
            &self.pipeline,
            &reduce::Bindings {
                rp: &params,
                input,
                output: &out,
            },
        );
        dispatch(enc, &self.pipeline, &bg, grid_1d(blocks, 1));
        if blocks == 1 {
            out
        } else {
            self.encode(ctx, ws, enc, &out, blocks, stride, cols)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::gpu::test_util::gpu;

    #[test]
    fn column_sums_match_cpu() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let reduce = Reduce::new(&ctx);
        for rows in [1u32, 255, 256, 70_000] {
            let stride = 8u32;
            let data: Vec<f32> = (0..rows * stride)
                .map(|i| ((i % 13) as f32 - 6.0) * 0.25)
                .collect();
            let buf = ctx.storage_buffer_init("t", &data);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let out = reduce.encode(&ctx, &Workspace::fresh(), &mut enc, &buf, rows, stride, 6);
            ctx.queue.submit([enc.finish()]);
            let got: Vec<f32> = ctx.read_buffer(&out, 6).unwrap();
            for c in 0..6 {
                let want: f64 = (0..rows)
                    .map(|r| data[(r * stride + c) as usize] as f64)
                    .sum();
                assert!(
                    (got[c as usize] as f64 - want).abs() < 1e-3,
                    "rows={rows} c={c}: {} vs {want}",
                    got[c as usize]
                );
            }
        }
    }
}
