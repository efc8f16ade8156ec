//! Per-kernel GPU time, for finding where a step's time goes (`geogs bench raster --kernels`).
//!
//! While a [`KernelProfile`] records on a thread, every [`dispatch`](super::dispatch) that
//! thread encodes gets a timestamp at the start and end of its pass; [`KernelProfile::finish`]
//! reads them back and sums them by the source line that dispatched (the kernel's stage:
//! `splat/raster.rs:412`, …). Off, it costs a thread-local check per dispatch. Needs the
//! adapter's `TIMESTAMP_QUERY` (lavapipe and the usual GPUs have it).

use std::cell::RefCell;
use std::collections::HashMap;
use std::panic::Location;

use super::{GpuContext, GpuError};

/// At most this many dispatches are timed per recording (wgpu's query-set limit is 4096
/// queries, two per dispatch); later ones run untimed and are counted.
const MAX_DISPATCHES: u32 = 2048;

struct Recording {
    query_set: wgpu::QuerySet,
    sites: Vec<&'static Location<'static>>,
    untimed: usize,
}

thread_local! {
    static ACTIVE: RefCell<Option<Recording>> = const { RefCell::new(None) };
}

/// The timestamp writes for the pass of one dispatch at `site`, while this thread records.
pub(super) fn pass_writes(site: &'static Location<'static>) -> Option<(wgpu::QuerySet, u32)> {
    ACTIVE.with_borrow_mut(|active| {
        let r = active.as_mut()?;
        let i = r.sites.len() as u32;
        if i >= MAX_DISPATCHES {
            r.untimed += 1;
            return None;
        }
        r.sites.push(site);
        Some((r.query_set.clone(), 2 * i))
    })
}

/// One stage's share of a recording.
#[derive(Clone, Debug, serde::Serialize)]
pub struct KernelTime {
    /// `file:line` of the dispatch.
    pub site: String,
    pub dispatches: usize,
    pub ms: f64,
}

/// A recording on the calling thread (one at a time per thread).
pub struct KernelProfile {
    _not_send: std::marker::PhantomData<*const ()>,
}

impl KernelProfile {
    /// Starts timing this thread's dispatches.
    pub fn start(ctx: &GpuContext) -> Result<Self, GpuError> {
        if !ctx
            .device
            .features()
            .contains(wgpu::Features::TIMESTAMP_QUERY)
        {
            return Err(GpuError::Device(format!(
                "{} has no timestamp queries: kernels cannot be timed",
                ctx.adapter_name()
            )));
        }
        let query_set = ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
            label: Some("kernel profile"),
            ty: wgpu::QueryType::Timestamp,
            count: 2 * MAX_DISPATCHES,
        });
        ACTIVE.with_borrow_mut(|a| {
            *a = Some(Recording {
                query_set,
                sites: Vec::new(),
                untimed: 0,
            })
        });
        Ok(Self {
            _not_send: std::marker::PhantomData,
        })
    }

    /// Stops recording, waits for the recorded work and returns each dispatch site's total
    /// time, largest first, and the number of dispatches past the limit (untimed).
    pub fn finish(self, ctx: &GpuContext) -> Result<(Vec<KernelTime>, usize), GpuError> {
        let Some(r) = ACTIVE.with_borrow_mut(Option::take) else {
            return Ok((Vec::new(), 0));
        };
        let n = r.sites.len() as u32;
        if n == 0 {
            return Ok((Vec::new(), r.untimed));
        }
        let bytes = 16 * n as u64;
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("kernel profile resolve"),
            size: bytes,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.resolve_query_set(&r.query_set, 0..2 * n, &resolve, 0);
        ctx.queue.submit([enc.finish()]);
        let raw = ctx.read_ranges(&[(&resolve, bytes)])?;
        let ticks: Vec<u64> = raw
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        let period_ms = ctx.queue.get_timestamp_period() as f64 * 1e-6;
        let mut by_site: HashMap<String, (usize, f64)> = HashMap::new();
        for (i, site) in r.sites.iter().enumerate() {
            let (a, b) = (ticks[2 * i], ticks[2 * i + 1]);
            let e = by_site
                .entry(format!("{}:{}", site.file(), site.line()))
                .or_default();
            e.0 += 1;
            e.1 += b.saturating_sub(a) as f64 * period_ms;
        }
        let mut out: Vec<KernelTime> = by_site
            .into_iter()
            .map(|(site, (dispatches, ms))| KernelTime {
                site,
                dispatches,
                ms,
            })
            .collect();
        out.sort_by(|a, b| b.ms.total_cmp(&a.ms).then(a.site.cmp(&b.site)));
        Ok((out, r.untimed))
    }
}

impl Drop for KernelProfile {
    fn drop(&mut self) {
        ACTIVE.with_borrow_mut(|a| *a = None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;

    /// Two dispatch sites of the scan, timed: each appears with its count and a time ≥ 0, and
    /// nothing is recorded after `finish`.
    #[test]
    fn dispatches_are_timed_by_their_site() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        if !ctx
            .device
            .features()
            .contains(wgpu::Features::TIMESTAMP_QUERY)
        {
            return;
        }
        let scan = crate::gpu::Scan::new(&ctx);
        let n = 5000u32;
        let input = ctx.storage_buffer_init("ones", &vec![1u32; n as usize]);
        let profile = KernelProfile::start(&ctx).unwrap();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        let _out = scan.encode(&ctx, &crate::gpu::Workspace::fresh(), &mut enc, &input, n);
        ctx.queue.submit([enc.finish()]);
        let (times, untimed) = profile.finish(&ctx).unwrap();
        assert_eq!(untimed, 0);
        assert!(!times.is_empty());
        assert!(times
            .iter()
            .all(|t| t.site.contains("scan.rs") && t.ms >= 0.0));
        assert!(times.iter().map(|t| t.dispatches).sum::<usize>() >= 2);
        assert!(pass_writes(Location::caller()).is_none());
    }
}
