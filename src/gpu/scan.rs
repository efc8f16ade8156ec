//! Exclusive prefix sum of u32 on the GPU (`shaders/scan_*.wgsl`).

use super::kernels::{scan_add, scan_blocks, scan_common::ScanParams};
use super::{dispatch, GpuContext, Workspace};

/// Elements per workgroup, one per invocation.
const BLOCK: u32 = scan_blocks::WORKGROUP_SIZE[0];
const _: () = assert!(BLOCK == scan_add::WORKGROUP_SIZE[0]);

/// Stage: in-place exclusive scan of `data[..n]`; also yields the total.
pub struct Scan {
    blocks: wgpu::ComputePipeline,
    add: wgpu::ComputePipeline,
}

impl Scan {
    pub fn new(ctx: &GpuContext) -> Self {
        Self {
            blocks: ctx.stage_pipeline(&scan_blocks::KERNEL),
            add: ctx.stage_pipeline(&scan_add::KERNEL),
        }
    }

    /// Records the scan; returns a buffer whose first u32 will hold Σ data[..n].
    pub fn encode(
        &self,
        ctx: &GpuContext,
        ws: &Workspace,
        enc: &mut wgpu::CommandEncoder,
        data: &wgpu::Buffer,
        n: u32,
    ) -> wgpu::Buffer {
        let _span = tracing::trace_span!("scan", n).entered();
        let blocks = n.div_ceil(BLOCK).max(1);
        let sums = ws.storage(ctx, "scan_sums", blocks as u64 * 4);
        let params = ws.uniform(
            ctx,
            "scan_params",
            &ScanParams {
                n,
                num_blocks: blocks,
                _pad1: 0,
                _pad2: 0,
            },
        );
        if n == 0 {
            return sums;
        }
        let grid = super::grid_1d(blocks, 1);
        let bg = ctx.bind(
            &self.blocks,
            &scan_blocks::Bindings {
                sp: &params,
                data,
                block_sums: &sums,
            },
        );
        dispatch(enc, &self.blocks, &bg, grid);
        if blocks == 1 {
            return sums;
        }
        let total = self.encode(ctx, ws, enc, &sums, blocks);
        let bg = ctx.bind(
            &self.add,
            &scan_add::Bindings {
                sp: &params,
                data,
                block_sums: &sums,
            },
        );
        dispatch(enc, &self.add, &bg, grid);
        total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;

    #[test]
    fn scan_matches_cpu_at_block_edges() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let scan = Scan::new(&ctx);
        for n in [0u32, 1, 255, 256, 257, 1000, 65_536 + 17, 300_001] {
            let data: Vec<u32> = (0..n)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 28) % 7)
                .collect();
            let buf = ctx.storage_buffer_init("data", &data);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let total = scan.encode(&ctx, &Workspace::fresh(), &mut enc, &buf, n);
            ctx.queue.submit([enc.finish()]);
            let got: Vec<u32> = ctx.read_buffer(&buf, n as usize).unwrap();
            let mut acc = 0u32;
            for (i, &x) in data.iter().enumerate() {
                assert_eq!(got[i], acc, "n={n} i={i}");
                acc += x;
            }
            assert_eq!(
                ctx.read_buffer::<u32>(&total, 1).unwrap()[0],
                acc,
                "total n={n}"
            );
        }
    }
}
