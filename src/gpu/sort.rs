//! Stable radix sort of (u32 key, u32 value) pairs on the GPU (`shaders/sort_*.wgsl`).

use super::kernels::sort_common::{SortParams, RADIX, RADIX_BITS};
use super::kernels::{sort_count, sort_scatter};
use super::{dispatch, grid_1d, GpuContext, Scan, Workspace};

/// Keys per workgroup (sort_common.wgsl ranks them in 8-bit lanes: at most 256).
const BLOCK: u32 = sort_count::WORKGROUP_SIZE[0];
const _: () = assert!(BLOCK == sort_scatter::WORKGROUP_SIZE[0] && BLOCK <= 256);

/// Stage: sorts `keys[..n]`/`vals[..n]` by the low `bits` bits of the keys, stably.
pub struct RadixSort {
    count: wgpu::ComputePipeline,
    scatter: wgpu::ComputePipeline,
    scan: Scan,
}

/// Where the sorted pairs ended up after an odd or even number of passes.
pub enum Sorted {
    Input,
    Scratch,
}

impl RadixSort {
    pub fn new(ctx: &GpuContext) -> Self {
        Self {
            count: ctx.stage_pipeline(&sort_count::KERNEL),
            scatter: ctx.stage_pipeline(&sort_scatter::KERNEL),
            scan: Scan::new(ctx),
        }
    }

    /// Records the passes, ping-ponging between (`keys`, `vals`) and the scratch pair, which
    /// must hold at least `n` elements. Returns which pair holds the result.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        &self,
        ctx: &GpuContext,
        ws: &Workspace,
        enc: &mut wgpu::CommandEncoder,
        keys: &wgpu::Buffer,
        vals: &wgpu::Buffer,
        keys_scratch: &wgpu::Buffer,
        vals_scratch: &wgpu::Buffer,
        n: u32,
        bits: u32,
    ) -> Sorted {
        let _span = tracing::trace_span!("radix_sort", n, bits).entered();
        let passes = bits.div_ceil(RADIX_BITS).max(1);
        if n == 0 {
            return Sorted::Input;
        }
        let blocks = n.div_ceil(BLOCK);
        let hist = ws.storage(ctx, "sort_hist", (RADIX * blocks) as u64 * 4);
        let grid = grid_1d(blocks, 1);
        for pass in 0..passes {
            let (ki, vi, ko, vo) = if pass % 2 == 0 {
                (keys, vals, keys_scratch, vals_scratch)
            } else {
                (keys_scratch, vals_scratch, keys, vals)
            };
            let params = ws.uniform(
                ctx,
                "sort_params",
                &SortParams {
                    n,
                    shift: pass * RADIX_BITS,
                    num_blocks: blocks,
                    _pad: 0,
                },
            );
            let bg = ctx.bind(
                &self.count,
                &sort_count::Bindings {
                    sp: &params,
                    keys_in: ki,
                    hist: &hist,
                },
            );
            dispatch(enc, &self.count, &bg, grid);
            self.scan.encode(ctx, ws, enc, &hist, RADIX * blocks);
            let bg = ctx.bind(
                &self.scatter,
                &sort_scatter::Bindings {
                    sp: &params,
                    keys_in: ki,
                    vals_in: vi,
                    hist: &hist,
                    keys_out: ko,
                    vals_out: vo,
                },
            );
            dispatch(enc, &self.scatter, &bg, grid);
        }
        if passes % 2 == 0 {
            Sorted::Input
        } else {
            Sorted::Scratch
        }
    }
}

/// Number of key bits needed to represent values up to `max_key`.
pub fn bits_for(max_key: u32) -> u32 {
    32 - max_key.leading_zeros()
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::gpu::test_util::gpu;

    #[test]
    fn sort_is_stable_and_matches_cpu() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let sorter = RadixSort::new(&ctx);
        for (n, bits) in [(1u32, 4u32), (300, 9), (5000, 32), (70_001, 32), (4096, 3)] {
            let mask = if bits == 32 {
                u32::MAX
            } else {
                (1 << bits) - 1
            };
            // Few distinct keys so that stability is exercised; all 256 in a block alike too.
            let keys: Vec<u32> = (0..n)
                .map(|i| {
                    if i < 512 {
                        5 & mask
                    } else {
                        ((i.wrapping_mul(2_654_435_761) >> 7) % 97 * 44_000_011) & mask
                    }
                })
                .collect();
            let vals: Vec<u32> = (0..n).collect();
            let kb = ctx.storage_buffer_init("k", &keys);
            let vb = ctx.storage_buffer_init("v", &vals);
            let ks = ctx.storage_buffer("ks", n as u64 * 4);
            let vs = ctx.storage_buffer("vs", n as u64 * 4);
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            let which = sorter.encode(
                &ctx,
                &Workspace::fresh(),
                &mut enc,
                &kb,
                &vb,
                &ks,
                &vs,
                n,
                bits,
            );
            ctx.queue.submit([enc.finish()]);
            let (rk, rv) = match which {
                Sorted::Input => (&kb, &vb),
                Sorted::Scratch => (&ks, &vs),
            };
            let got_k: Vec<u32> = ctx.read_buffer(rk, n as usize).unwrap();
            let got_v: Vec<u32> = ctx.read_buffer(rv, n as usize).unwrap();
            let mut expect: Vec<(u32, u32)> =
                keys.iter().copied().zip(vals.iter().copied()).collect();
            expect.sort_by_key(|&(k, _)| k); // std's sort is stable
            let got: Vec<(u32, u32)> = got_k.into_iter().zip(got_v).collect();
            assert_eq!(got, expect, "n={n} bits={bits}");
        }
        assert_eq!(bits_for(0), 0);
        assert_eq!(bits_for(299), 9);
        assert_eq!(bits_for(u32::MAX), 32);
    }
}
