//! Grow-only workspaces (issue 37): a stage that runs every optimisation step keeps its
//! buffers from one step to the next instead of creating some forty per view per step (each
//! a driver allocation and a zero fill on a real GPU).
//!
//! A pooled workspace hands out, for each label, the buffers it handed out in the previous
//! round, in the same order, growing one when a round asks for more bytes than it has; the
//! owner calls [`Workspace::recycle`] when a round's buffers are done with (the trainer at
//! the start of each step), and queue order makes the reuse safe on the device. A reused
//! buffer keeps its old contents: every kernel fed by a workspace writes what it reads or
//! clears it itself (in the library's unit tests a reused buffer is filled with 0xFF bytes,
//! so that a kernel relying on zeroed memory shows up as a changed result). A fresh
//! workspace creates every buffer anew (stages used outside an optimisation loop).

use std::collections::HashMap;
use std::sync::Mutex;

use super::GpuContext;

/// Where a stage's buffers come from: created anew, or kept across rounds.
pub struct Workspace {
    pool: Option<Mutex<Pool>>,
}

#[derive(Default)]
struct Pool {
    by_label: HashMap<&'static str, Slots>,
    created: u64,
}

/// The buffers of one label, in the order a round asks for them.
#[derive(Default)]
struct Slots {
    buffers: Vec<wgpu::Buffer>,
    next: usize,
}

impl Workspace {
    /// Every buffer created anew.
    pub fn fresh() -> Self {
        Self { pool: None }
    }

    /// Buffers kept across rounds ([`recycle`](Self::recycle)).
    pub fn pooled() -> Self {
        Self {
            pool: Some(Mutex::default()),
        }
    }

    fn pool(&self) -> Option<std::sync::MutexGuard<'_, Pool>> {
        self.pool
            .as_ref()
            .map(|p| p.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// Starts a new round: every buffer handed out so far may be handed out again (its
    /// users are done with it).
    pub fn recycle(&self) {
        if let Some(mut p) = self.pool() {
            for s in p.by_label.values_mut() {
                s.next = 0;
            }
        }
    }

    /// Buffers this workspace has created so far (a pooled one stops creating once its
    /// rounds repeat).
    pub fn created(&self) -> u64 {
        self.pool().map_or(0, |p| p.created)
    }

    /// A storage buffer of at least `bytes` (as [`GpuContext::storage_buffer`]; zeroed only
    /// when new).
    pub fn storage(&self, ctx: &GpuContext, label: &'static str, bytes: u64) -> wgpu::Buffer {
        let Some(mut p) = self.pool() else {
            return ctx.storage_buffer(label, bytes);
        };
        let want = bytes.max(16).next_multiple_of(4);
        let p = &mut *p;
        let slots = p.by_label.entry(label).or_default();
        let i = slots.next;
        slots.next += 1;
        if let Some(b) = slots.buffers.get(i).filter(|b| b.size() >= want) {
            let b = b.clone();
            #[cfg(test)]
            ctx.queue
                .write_buffer(&b, 0, &vec![0xFF; b.size() as usize]);
            return b;
        }
        // Grow by a quarter past what is asked, so that a slowly growing map does not
        // create a buffer every round.
        let size = match slots.buffers.get(i) {
            Some(old) => want.max(old.size() + old.size() / 4).next_multiple_of(4),
            None => want,
        };
        let b = ctx.storage_buffer(label, size);
        p.created += 1;
        if i < slots.buffers.len() {
            slots.buffers[i] = b.clone();
        } else {
            slots.buffers.push(b.clone());
        }
        b
    }

    /// A uniform buffer holding `value` (as [`GpuContext::uniform_buffer`]).
    pub fn uniform<T: bytemuck::Pod>(
        &self,
        ctx: &GpuContext,
        label: &'static str,
        value: &T,
    ) -> wgpu::Buffer {
        let Some(mut p) = self.pool() else {
            return ctx.uniform_buffer(label, value);
        };
        let p = &mut *p;
        let slots = p.by_label.entry(label).or_default();
        let i = slots.next;
        slots.next += 1;
        let bytes = bytemuck::bytes_of(value);
        if let Some(b) = slots.buffers.get(i) {
            ctx.queue.write_buffer(b, 0, bytes);
            return b.clone();
        }
        let b = ctx.uniform_buffer(label, value);
        p.created += 1;
        slots.buffers.push(b.clone());
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::test_util::gpu;

    /// A pooled workspace hands the same buffers out again after a recycle, grows the one
    /// that is asked for more, and a fresh one creates every time.
    #[test]
    fn a_pooled_workspace_reuses_and_grows() {
        let Some(ctx) = gpu(&Default::default()) else {
            return;
        };
        let ws = Workspace::pooled();
        let a = ws.storage(&ctx, "a", 64);
        let b = ws.storage(&ctx, "a", 64);
        let u = ws.uniform(&ctx, "u", &[1u32, 2, 3, 4]);
        assert_eq!(ws.created(), 3);
        ws.recycle();
        assert_eq!(ws.storage(&ctx, "a", 32), a);
        let grown = ws.storage(&ctx, "a", 128);
        assert!(grown != b && grown.size() >= 128);
        assert_eq!(ws.uniform(&ctx, "u", &[5u32, 6, 7, 8]), u);
        assert_eq!(ws.created(), 4);
        let fresh = Workspace::fresh();
        assert!(fresh.storage(&ctx, "a", 64) != fresh.storage(&ctx, "a", 64));
        assert_eq!(fresh.created(), 0);
    }
}
