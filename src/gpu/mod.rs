//! The wgpu device shared by all GPU stages, buffer helpers and the kernels' pipelines.
//!
//! Runs on any Vulkan/Metal/DX12 adapter and on Mesa lavapipe. Optional features (float
//! atomics) are requested only when the adapter has them; every stage has a path without them.

use std::sync::Arc;

use wgpu::util::DeviceExt;

pub mod kernels;
pub mod profile;
mod reduce;
mod scan;
pub mod shader;
mod sort;
pub mod turns;
pub mod workspace;

pub use reduce::Reduce;
pub use scan::Scan;
pub use sort::{bits_for, RadixSort, Sorted};
pub use workspace::Workspace;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("no GPU adapter found (on a machine without a GPU install mesa-vulkan-drivers for lavapipe): {0}")]
    NoAdapter(String),
    #[error("cannot open the GPU device: {0}")]
    Device(String),
    #[error("GPU wait failed: {0}")]
    Poll(String),
    #[error("GPU buffer map failed: {0}")]
    Map(String),
    #[error("GPU validation error: {0}")]
    Validation(String),
    #[error("invalid input: {0}")]
    InvalidInput(String),
}

/// Options for picking the adapter.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Ignore float atomics even when the adapter offers them (to test the fallback path).
    pub disable_float_atomics: bool,
    /// Ignore subgroup operations even when the adapter offers them.
    pub disable_subgroups: bool,
    /// Use subgroup reductions even on CPU adapters, where they are slower than plain float
    /// atomics (lavapipe: BENCHMARKS.md, Rasterizer).
    pub force_subgroups: bool,
    /// How the device's users take turns (mapping slices, tracking first).
    pub turns: turns::TurnsConfig,
}

/// A device and queue plus what the stages need to know about the adapter.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    /// `SHADER_FLOAT32_ATOMIC` is enabled on the device.
    pub float_atomics: bool,
    /// `SUBGROUP` is enabled on the device and worth using: not on CPU adapters unless forced.
    pub subgroups: bool,
    pub limits: wgpu::Limits,
    /// Compiled pipelines by (shader file, definitions), shared by every user of the
    /// device: each session's stages would otherwise compile the same shaders again (on
    /// lavapipe an LLVM JIT compile each) while a long-running server's memory grew.
    pipelines: std::sync::Mutex<std::collections::HashMap<(String, String), wgpu::ComputePipeline>>,
    /// Turns of every session's mapping and tracking on this device.
    turns: turns::Turns,
    /// Times the host waited for the device (readbacks and [`wait`](Self::wait)): each is a
    /// round trip a real GPU idles through.
    host_waits: std::sync::atomic::AtomicU64,
}

impl GpuContext {
    pub fn new(opts: &GpuOptions) -> Result<Arc<Self>, GpuError> {
        pollster::block_on(Self::new_async(opts))
    }

    async fn new_async(opts: &GpuOptions) -> Result<Arc<Self>, GpuError> {
        let instance = wgpu::Instance::new(
            wgpu::InstanceDescriptor {
                // Vulkan/Metal/DX12 only: the GL backend adds nothing here and probes displays.
                backends: wgpu::Backends::PRIMARY,
                ..wgpu::InstanceDescriptor::new_without_display_handle()
            }
            .with_env(),
        );
        let adapter = instance
            .request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                ..Default::default()
            })
            .await
            .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let float_atomics = !opts.disable_float_atomics
            && adapter
                .features()
                .contains(wgpu::Features::SHADER_FLOAT32_ATOMIC);
        let subgroups = !opts.disable_subgroups
            && adapter.features().contains(wgpu::Features::SUBGROUP)
            && (info.device_type != wgpu::DeviceType::Cpu || opts.force_subgroups);
        let mut features = wgpu::Features::empty();
        if float_atomics {
            features |= wgpu::Features::SHADER_FLOAT32_ATOMIC;
        }
        if subgroups {
            features |= wgpu::Features::SUBGROUP;
        }
        // Kernel timing (gpu::profile) where offered; unused, it costs nothing.
        features |= adapter.features() & wgpu::Features::TIMESTAMP_QUERY;
        // Take the adapter's buffer and workgroup limits: maps of a few million Gaussians need
        // more than WebGPU's 128 MiB default binding size.
        let al = adapter.limits();
        // The widest kernel (rasterize_backward: nine) binds more storage buffers than the 8
        // WebGPU guarantees; Vulkan, Metal and D3D12 adapters offer more.
        let (widest, needed) = kernels::widest();
        if al.max_storage_buffers_per_shader_stage < needed {
            return Err(GpuError::Device(format!(
                "{} offers {} storage buffers per shader stage; {widest}.wgsl binds {needed}",
                info.name, al.max_storage_buffers_per_shader_stage
            )));
        }
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: al.max_storage_buffer_binding_size,
            max_buffer_size: al.max_buffer_size,
            max_storage_buffers_per_shader_stage: al.max_storage_buffers_per_shader_stage.min(16),
            max_compute_workgroup_storage_size: al.max_compute_workgroup_storage_size,
            max_compute_workgroups_per_dimension: al.max_compute_workgroups_per_dimension,
            ..wgpu::Limits::default()
        };
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("geogs"),
                required_features: features,
                required_limits: limits.clone(),
                ..Default::default()
            })
            .await
            .map_err(|e| GpuError::Device(e.to_string()))?;
        Ok(Arc::new(Self {
            device,
            queue,
            adapter_info: info,
            float_atomics,
            subgroups,
            limits,
            pipelines: Default::default(),
            turns: turns::Turns::new(opts.turns),
            host_waits: Default::default(),
        }))
    }

    /// Times the host has waited for this device so far.
    pub fn host_waits(&self) -> u64 {
        self.host_waits.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Forgets the waits since `mark` (a [`host_waits`](Self::host_waits) reading): the unit
    /// tests' own readbacks (the rasterizer's `debug_check`) are not the pipeline's.
    #[cfg(test)]
    pub(crate) fn forget_waits_since(&self, mark: u64) {
        self.host_waits
            .store(mark, std::sync::atomic::Ordering::Relaxed);
    }

    fn count_wait(&self) {
        self.host_waits
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// The device's turns: mapping slices wait on them, tracking holds them up.
    pub fn turns(&self) -> &turns::Turns {
        &self.turns
    }

    /// A one-line description of the adapter, for benchmark output.
    pub fn adapter_name(&self) -> String {
        format!(
            "{} ({:?}, {})",
            self.adapter_info.name, self.adapter_info.backend, self.adapter_info.driver_info
        )
    }

    pub fn storage_buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    pub fn storage_buffer_init<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        if data.is_empty() {
            return self.storage_buffer(label, 16);
        }
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::cast_slice(data),
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
            })
    }

    pub fn uniform_buffer<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::bytes_of(value),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            })
    }

    /// Copies byte ranges `(buffer, bytes)` into one staging buffer, back to back, and maps it
    /// with a single wait.
    pub fn read_ranges(&self, ranges: &[(&wgpu::Buffer, u64)]) -> Result<Vec<u8>, GpuError> {
        let total: u64 = ranges.iter().map(|(_, n)| n.next_multiple_of(4)).sum();
        if total == 0 {
            return Ok(Vec::new());
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: total,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        let mut off = 0;
        for (b, n) in ranges {
            let n = n.next_multiple_of(4);
            enc.copy_buffer_to_buffer(b, 0, &staging, off, n);
            off += n;
        }
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.count_wait();
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Poll(e.to_string()))?;
        rx.recv()
            .map_err(|e| GpuError::Map(e.to_string()))?
            .map_err(|e| GpuError::Map(e.to_string()))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Map(e.to_string()))?;
        let out = data.to_vec();
        drop(data);
        staging.unmap();
        Ok(out)
    }

    /// Copies `count` elements of `buffer` back to the CPU (waits for the GPU).
    pub fn read_buffer<T: bytemuck::Pod>(
        &self,
        buffer: &wgpu::Buffer,
        count: usize,
    ) -> Result<Vec<T>, GpuError> {
        let bytes = count * std::mem::size_of::<T>();
        let data = self.read_ranges(&[(buffer, bytes as u64)])?;
        Ok(bytemuck::pod_collect_to_vec(&data[..bytes]))
    }

    /// Reads the first `count` f32 of each buffer with a single wait: the few scalars an
    /// optimisation step needs (losses, pose and exposure gradients).
    pub fn read_scalars(
        &self,
        buffers: &[(&wgpu::Buffer, usize)],
    ) -> Result<Vec<Vec<f32>>, GpuError> {
        let ranges: Vec<(&wgpu::Buffer, u64)> =
            buffers.iter().map(|(b, n)| (*b, *n as u64 * 4)).collect();
        let data = self.read_ranges(&ranges)?;
        let all: Vec<f32> = bytemuck::pod_collect_to_vec(&data);
        let mut out = Vec::with_capacity(buffers.len());
        let mut i = 0;
        for (_, n) in buffers {
            out.push(all[i..i + n].to_vec());
            i += n;
        }
        Ok(out)
    }

    /// Blocks until all submitted work is done (for timing).
    pub fn wait(&self) -> Result<(), GpuError> {
        self.count_wait();
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Poll(e.to_string()))
    }

    /// The definitions the kernels are composed with on this device (`shader::DEF_SETS`).
    pub fn defs(&self) -> &'static [&'static str] {
        shader::defs_for(self.float_atomics, self.subgroups)
    }

    /// The compute pipeline of `kernel` in its variant for this device's features, compiled
    /// with the layout of its bindings once per device: later calls return the same pipeline.
    /// The build composed and validated every variant, so nothing here can name a shader error.
    pub fn stage_pipeline(&self, kernel: &'static kernels::Kernel) -> wgpu::ComputePipeline {
        let variant = kernel
            .variant(self.defs())
            .unwrap_or_else(|| panic!("{} has no variant for {:?}", kernel.name, self.defs()));
        let key = (kernel.name.to_string(), variant.defs.join(" "));
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return p.clone();
        }
        let label = if variant.defs.is_empty() {
            kernel.name.to_string()
        } else {
            format!("{} [{}]", kernel.name, variant.defs.join(" "))
        };
        let pipeline = self.compile_pipeline(&label, kernel, variant.source);
        self.pipelines
            .lock()
            .unwrap()
            .entry(key)
            .or_insert(pipeline)
            .clone()
    }

    /// Distinct pipelines compiled on this device so far.
    pub fn compiled_pipelines(&self) -> usize {
        self.pipelines.lock().unwrap().len()
    }

    fn compile_pipeline(
        &self,
        label: &str,
        kernel: &kernels::Kernel,
        source: &str,
    ) -> wgpu::ComputePipeline {
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(label),
                source: wgpu::ShaderSource::Wgsl(source.into()),
            });
        // An explicit layout (not one derived from `main`): every variant of a kernel then
        // takes the same bind group, whichever bindings it reads.
        let group = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(label),
                entries: &kernel.layout_entries(),
            });
        let layout = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &[Some(&group)],
                immediate_size: 0,
            });
        self.device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: Some(&layout),
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            })
    }

    /// The bind group of `pipeline` (compiled from `B::KERNEL`) with each buffer of `bindings`
    /// at its WGSL binding number.
    pub fn bind<B: kernels::Bindings>(
        &self,
        pipeline: &wgpu::ComputePipeline,
        bindings: &B,
    ) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = bindings
            .entries()
            .into_iter()
            .map(|(binding, b)| wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(B::KERNEL.name),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        })
    }
}

/// Records one dispatch of `pipeline` with `bind_group` over `groups` workgroups, splitting
/// large 1-D counts into 2-D grids (shaders rebuild the linear id from `num_workgroups`).
/// Timed by its caller's line while a [`profile::KernelProfile`] records on this thread.
#[track_caller]
pub fn dispatch(
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    bind_group: &wgpu::BindGroup,
    groups: (u32, u32, u32),
) {
    if groups.0 == 0 || groups.1 == 0 || groups.2 == 0 {
        return;
    }
    let timed = profile::pass_writes(std::panic::Location::caller());
    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
        label: None,
        timestamp_writes: timed
            .as_ref()
            .map(|(set, i)| wgpu::ComputePassTimestampWrites {
                query_set: set,
                beginning_of_pass_write_index: Some(*i),
                end_of_pass_write_index: Some(*i + 1),
            }),
    });
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, bind_group, &[]);
    pass.dispatch_workgroups(groups.0, groups.1, groups.2);
}

/// Workgroup grid for `n` items at `per_group` items per workgroup, as a 2-D grid when the
/// count exceeds the 65535 per-dimension limit.
pub fn grid_1d(n: u32, per_group: u32) -> (u32, u32, u32) {
    let groups = n.div_ceil(per_group);
    if groups <= 65535 {
        (groups, 1, 1)
    } else {
        let y = groups.div_ceil(65535);
        (groups.div_ceil(y), y, 1)
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::*;

    /// The test GPU for `opts`, one per test process (each new context would compile every
    /// shader again: naga at opt-level 0 plus lavapipe's JIT, seconds a test), or `None` with
    /// a message when the machine has no adapter at all.
    pub fn gpu(opts: &GpuOptions) -> Option<Arc<GpuContext>> {
        type Key = (bool, bool, bool);
        static SHARED: std::sync::Mutex<Vec<(Key, Arc<GpuContext>)>> =
            std::sync::Mutex::new(Vec::new());
        let key = (
            opts.disable_float_atomics,
            opts.disable_subgroups,
            opts.force_subgroups,
        );
        let mut shared = SHARED.lock().unwrap();
        if let Some((_, ctx)) = shared.iter().find(|(k, _)| *k == key) {
            return Some(ctx.clone());
        }
        let ctx = fresh_gpu(opts)?;
        shared.push((key, ctx.clone()));
        Some(ctx)
    }

    /// A context of its own, for a test that counts what a device compiled.
    pub fn fresh_gpu(opts: &GpuOptions) -> Option<Arc<GpuContext>> {
        // Tests in parallel share the device; they are not one server's sessions.
        let opts = &GpuOptions {
            turns: turns::TurnsConfig::unshared(),
            ..opts.clone()
        };
        match GpuContext::new(opts) {
            Ok(g) => Some(g),
            Err(e) => {
                if std::env::var("GEOGS_REQUIRE_GPU").as_deref() == Ok("1") {
                    panic!("GEOGS_REQUIRE_GPU=1 but {e}");
                }
                crate::skips::skipped(&e.to_string());
                None
            }
        }
    }
}
