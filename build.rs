//! Two generators:
//!
//! - Protobuf: compiles `proto/geogs/v1/geogs.proto` and the Foxglove schemas under
//!   `proto/foxglove/` with protox (a Rust protobuf compiler, so no `protoc` has to be
//!   installed), generates the prost messages and the tonic service, and keeps the file
//!   descriptor set (with imports) for gRPC reflection and as the MCAP log's protobuf schemas.
//! - The GPU interface (`gpu::kernels`): composes every kernel of `shaders/` (a file with a
//!   `@compute` entry point) under every definition set the runtime can choose, validates each
//!   with naga, and writes the composed sources, workgroup sizes, constants, uniform structs
//!   and typed bindings as Rust. A shader that does not compose or validate fails the build
//!   with its `shaders/FILE.wgsl:LINE:COL`.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[path = "src/gpu/shader.rs"]
#[allow(dead_code)]
mod shader;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    if let Err(e) = kernels(&out) {
        // Cargo shows a failed build script's stderr: the message names the file and line.
        eprintln!("error: {e}");
        std::process::exit(1);
    }
    protos(&out)
}

fn protos(out: &Path) -> Result<(), Box<dyn std::error::Error>> {
    let mut files = vec!["proto/geogs/v1/geogs.proto".to_string()];
    for e in std::fs::read_dir("proto/foxglove")? {
        let p = e?.path();
        if p.extension().is_some_and(|x| x == "proto") {
            files.push(p.display().to_string());
        }
    }
    files.sort();
    println!("cargo:rerun-if-changed=proto");
    let mut compiler = protox::Compiler::new(["proto"])?;
    compiler.include_imports(true);
    compiler.open_files(&files)?;
    let fds = compiler.file_descriptor_set();
    std::fs::write(
        out.join("geogs_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}

/// An item of a module: its Rust text, and the file it was declared in.
struct Item {
    name: String,
    text: String,
}

/// What one file's module holds, gathered over every kernel and variant that composed it.
#[derive(Default)]
struct FileItems {
    /// By name: the text, or `None` when kernels or variants disagree (an `#ifdef`'d value).
    items: BTreeMap<String, Option<String>>,
}

impl FileItems {
    fn add(&mut self, item: Item) {
        self.items
            .entry(item.name)
            .and_modify(|t| {
                if t.as_deref() != Some(item.text.as_str()) {
                    *t = None;
                }
            })
            .or_insert(Some(item.text));
    }
}

/// One kernel's variants and what each declares.
struct KernelOut {
    name: String,
    defs: Vec<String>,
    /// (definitions, path of the composed source, workgroup size).
    variants: Vec<(Vec<String>, PathBuf, [u32; 3])>,
    /// binding → (name, kind as Rust text).
    slots: BTreeMap<u32, (String, String)>,
    /// The items it sees, by (file, name); the kernel's own file's items are emitted in it.
    seen: BTreeSet<(String, String)>,
}

fn kernels(out: &Path) -> Result<(), String> {
    println!("cargo:rerun-if-changed=shaders");
    println!("cargo:rerun-if-changed=src/gpu/shader.rs");
    println!("cargo:rerun-if-changed=build.rs");
    let mut files = BTreeMap::new();
    for e in std::fs::read_dir("shaders").map_err(|e| format!("shaders/: {e}"))? {
        let p = e.map_err(|e| e.to_string())?.path();
        if p.extension().is_some_and(|x| x == "wgsl") {
            println!("cargo:rerun-if-changed={}", p.display());
            let stem = p.file_stem().unwrap().to_string_lossy().into_owned();
            let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
            files.insert(stem, text);
        }
    }
    let lookup = |name: &str| files.get(name).map(String::as_str);
    let dir = out.join("shaders");
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;

    let mut per_file: BTreeMap<String, FileItems> = BTreeMap::new();
    let mut kernels = Vec::new();
    for name in files.keys() {
        // Which definitions its import tree tests, over every set the runtime can choose.
        let mut tested = BTreeSet::new();
        for defs in shader::DEF_SETS {
            let c = shader::compose(name, defs, &lookup).map_err(|e| e.to_string())?;
            tested.extend(c.tested);
        }
        let mut kernel = KernelOut {
            name: name.clone(),
            defs: tested.iter().cloned().collect(),
            variants: Vec::new(),
            slots: BTreeMap::new(),
            seen: BTreeSet::new(),
        };
        let mut is_kernel = None;
        for defs in shader::DEF_SETS {
            let defs: Vec<String> = defs
                .iter()
                .filter(|d| tested.contains(**d))
                .map(|d| d.to_string())
                .collect();
            if kernel.variants.iter().any(|v| v.0 == defs) {
                continue;
            }
            let refs: Vec<&str> = defs.iter().map(String::as_str).collect();
            let c = shader::compose(name, &refs, &lookup).map_err(|e| e.to_string())?;
            let (module, info) = c.check().map_err(|e| {
                if refs.is_empty() {
                    e
                } else {
                    format!("{e} (composed with {})", refs.join(" "))
                }
            })?;
            let compute = module
                .entry_points
                .iter()
                .any(|e| e.stage == naga::ShaderStage::Compute);
            match is_kernel {
                None => is_kernel = Some(compute),
                Some(k) if k != compute => {
                    return Err(format!(
                        "shaders/{name}.wgsl: a compute entry point in some variants only"
                    ))
                }
                _ => {}
            }
            if !compute {
                // A library: validated as far as it goes; its items come with the kernels.
                break;
            }
            let ep = match module.entry_points.as_slice() {
                [ep] if ep.name == "main" => ep,
                _ => {
                    return Err(format!(
                        "shaders/{name}.wgsl: a kernel needs exactly one entry point, `main`"
                    ))
                }
            };
            let file = dir.join(if defs.is_empty() {
                format!("{name}.wgsl")
            } else {
                format!("{name}.{}.wgsl", defs.join("."))
            });
            std::fs::write(&file, &c.source).map_err(|e| e.to_string())?;
            kernel
                .variants
                .push((defs.clone(), file, ep.workgroup_size));
            let mut here = Generated::default();
            generate(&module, &info, &c, name, &mut here, &mut kernel)?;
            for (file, item) in here.items {
                kernel.seen.insert((file.clone(), item.name.clone()));
                per_file.entry(file).or_default().add(item);
            }
        }
        if is_kernel == Some(true) {
            kernels.push(kernel);
        }
    }
    let rust = emit(&kernels, &per_file);
    std::fs::write(out.join("kernels.rs"), rust).map_err(|e| e.to_string())
}

#[derive(Default)]
struct Generated {
    /// (declaring file, item).
    items: Vec<(String, Item)>,
}

/// The constants, uniform structs and bindings of one composed variant.
fn generate(
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
    c: &shader::Composed,
    kernel_name: &str,
    out: &mut Generated,
    kernel: &mut KernelOut,
) -> Result<(), String> {
    let file_of = |span: naga::Span| {
        c.file_of(span)
            .map(str::to_string)
            .unwrap_or_else(|| kernel_name.to_string())
    };
    for (h, constant) in module.constants.iter() {
        let Some(name) = &constant.name else { continue };
        let literal = |e: naga::Handle<naga::Expression>| match module.global_expressions[e] {
            naga::Expression::Literal(l) => match l {
                naga::Literal::U32(v) => Some(("u32", v.to_string())),
                naga::Literal::I32(v) => Some(("i32", v.to_string())),
                naga::Literal::F32(v) => Some(("f32", format!("{v:?}"))),
                naga::Literal::Bool(v) => Some(("bool", v.to_string())),
                _ => None,
            },
            _ => None,
        };
        let (ty, value) = match &module.global_expressions[constant.init] {
            naga::Expression::Literal(_) => match literal(constant.init) {
                Some((ty, v)) => (ty.to_string(), v),
                None => continue,
            },
            // Arrays of scalars (filter taps, say); other composites stay in WGSL.
            naga::Expression::Compose { components, .. } => {
                let items: Option<Vec<(&str, String)>> =
                    components.iter().map(|&c| literal(c)).collect();
                match items.as_deref() {
                    Some([first, ..])
                        if matches!(
                            module.types[constant.ty].inner,
                            naga::TypeInner::Array { .. }
                        ) =>
                    {
                        let values: Vec<&str> =
                            items.iter().flatten().map(|i| i.1.as_str()).collect();
                        (
                            format!("[{}; {}]", first.0, values.len()),
                            format!("[{}]", values.join(", ")),
                        )
                    }
                    _ => continue,
                }
            }
            _ => continue,
        };
        out.items.push((
            file_of(module.constants.get_span(h)),
            Item {
                name: name.clone(),
                text: format!("pub const {name}: {ty} = {value};\n"),
            },
        ));
    }
    let layouter = {
        let mut l = naga::proc::Layouter::default();
        l.update(module.to_ctx()).map_err(|e| e.to_string())?;
        l
    };
    let ep = info.get_entry_point(0);
    let mut structs = BTreeSet::new();
    for (h, var) in module.global_variables.iter() {
        let Some(binding) = &var.binding else {
            continue;
        };
        if ep[h].is_empty() {
            continue;
        }
        let name = var.name.clone().unwrap_or_default();
        let at = file_of(module.global_variables.get_span(h));
        if binding.group != 0 {
            return Err(format!(
                "shaders/{at}.wgsl: `{name}` is in group {}; kernels bind group 0 only",
                binding.group
            ));
        }
        let kind = match var.space {
            naga::AddressSpace::Uniform => {
                uniform_structs(module, var.ty, &mut structs);
                "BufferKind::Uniform".to_string()
            }
            naga::AddressSpace::Storage { access } => format!(
                "BufferKind::Storage {{ read_only: {} }}",
                !access.contains(naga::StorageAccess::STORE)
            ),
            _ => {
                return Err(format!(
                    "shaders/{at}.wgsl: `{name}` is not a buffer; kernels bind buffers only"
                ))
            }
        };
        match kernel.slots.get(&binding.binding) {
            Some(prev) if *prev != (name.clone(), kind.clone()) => {
                return Err(format!(
                    "shaders/{kernel_name}.wgsl: binding {} is `{}` in one variant, `{name}` in another",
                    binding.binding, prev.0
                ))
            }
            _ => {
                kernel.slots.insert(binding.binding, (name, kind));
            }
        }
    }
    for h in structs {
        let ty = &module.types[h];
        let name = ty.name.clone().unwrap_or_default();
        let text = rust_struct(module, &layouter, h)?;
        out.items
            .push((file_of(module.types.get_span(h)), Item { name, text }));
    }
    Ok(())
}

/// Adds the struct `ty` and the structs it holds to `found`.
fn uniform_structs(
    module: &naga::Module,
    ty: naga::Handle<naga::Type>,
    found: &mut BTreeSet<naga::Handle<naga::Type>>,
) {
    match &module.types[ty].inner {
        naga::TypeInner::Struct { members, .. } if found.insert(ty) => {
            for m in members {
                uniform_structs(module, m.ty, found);
            }
        }
        naga::TypeInner::Array { base, .. } => uniform_structs(module, *base, found),
        _ => {}
    }
}

fn scalar(s: naga::Scalar) -> Result<&'static str, String> {
    match (s.kind, s.width) {
        (naga::ScalarKind::Float, 4) => Ok("f32"),
        (naga::ScalarKind::Uint, 4) => Ok("u32"),
        (naga::ScalarKind::Sint, 4) => Ok("i32"),
        _ => Err(format!("{s:?} in a uniform has no generated Rust type")),
    }
}

/// The Rust type of a uniform member, with the size it covers (padding is the caller's).
fn rust_type(
    module: &naga::Module,
    layouter: &naga::proc::Layouter,
    ty: naga::Handle<naga::Type>,
) -> Result<String, String> {
    Ok(match &module.types[ty].inner {
        naga::TypeInner::Scalar(s) => scalar(*s)?.to_string(),
        naga::TypeInner::Vector { size, scalar: s } => {
            format!("[{}; {}]", scalar(*s)?, *size as u8)
        }
        naga::TypeInner::Matrix {
            columns,
            rows,
            scalar: s,
        } => {
            // Columns are 8- or 16-byte aligned: a vec3 column takes four floats.
            let rows = if *rows as u8 == 3 { 4 } else { *rows as u8 };
            format!("[[{}; {rows}]; {}]", scalar(*s)?, *columns as u8)
        }
        naga::TypeInner::Array {
            base,
            size: naga::ArraySize::Constant(n),
            stride,
        } => {
            if layouter[*base].size != *stride {
                return Err(format!(
                    "an array of stride {stride} in a uniform has no generated Rust type"
                ));
            }
            format!("[{}; {n}]", rust_type(module, layouter, *base)?)
        }
        naga::TypeInner::Struct { .. } => module.types[ty].name.clone().unwrap_or_default(),
        other => return Err(format!("{other:?} in a uniform has no generated Rust type")),
    })
}

fn rust_struct(
    module: &naga::Module,
    layouter: &naga::proc::Layouter,
    h: naga::Handle<naga::Type>,
) -> Result<String, String> {
    let ty = &module.types[h];
    let name = ty.name.clone().unwrap_or_default();
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        unreachable!()
    };
    let mut s = String::new();
    let _ = writeln!(
        s,
        "/// WGSL `{name}` ({span} bytes), padded as naga lays it out.\n\
         #[repr(C)]\n\
         #[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]\n\
         pub struct {name} {{"
    );
    let mut at = 0;
    let mut pads = 0;
    let mut asserts = String::new();
    let mut pad = |s: &mut String, gap: u32| {
        let _ = writeln!(s, "    pub _layout{pads}: [u32; {}],", gap / 4);
        pads += 1;
    };
    for m in members {
        if m.offset > at {
            pad(&mut s, m.offset - at);
        }
        let field = m.name.clone().unwrap_or_default();
        let _ = writeln!(
            s,
            "    pub {field}: {},",
            rust_type(module, layouter, m.ty)?
        );
        let _ = writeln!(
            asserts,
            "const _: () = assert!(std::mem::offset_of!({name}, {field}) == {});",
            m.offset
        );
        at = m.offset + layouter[m.ty].size;
    }
    if *span > at {
        pad(&mut s, span - at);
    }
    let _ = writeln!(
        s,
        "}}\nconst _: () = assert!(std::mem::size_of::<{name}>() == {span});\n{asserts}"
    );
    Ok(s)
}

fn ident(name: &str) -> String {
    const KEYWORDS: &[&str] = &[
        "as", "break", "const", "continue", "crate", "else", "enum", "extern", "false", "fn",
        "for", "if", "impl", "in", "let", "loop", "match", "mod", "move", "mut", "pub", "ref",
        "return", "static", "struct", "super", "trait", "true", "type", "unsafe", "use", "where",
        "while", "async", "await", "dyn", "box", "gen",
    ];
    if KEYWORDS.contains(&name) {
        format!("r#{name}")
    } else {
        name.to_string()
    }
}

fn emit(kernels: &[KernelOut], per_file: &BTreeMap<String, FileItems>) -> String {
    let mut s = String::from("// Generated by build.rs from shaders/*.wgsl; do not edit.\n\n");
    let is_kernel = |f: &str| kernels.iter().any(|k| k.name == f);
    // Libraries: their agreed items.
    for (file, items) in per_file {
        if is_kernel(file) {
            continue;
        }
        let _ = writeln!(
            s,
            "/// Items declared in `shaders/{file}.wgsl` (a library), for the kernels that import it.\npub mod {file} {{"
        );
        for text in items.items.values().flatten() {
            s.push_str(text);
        }
        s.push_str("}\n\n");
    }
    for k in kernels {
        let name = &k.name;
        let _ = writeln!(
            s,
            "/// The kernel of `shaders/{name}.wgsl`.\npub mod {name} {{\n    #[allow(unused_imports)]\n    use super::{{Bindings as _, BufferKind, Kernel, Slot, Variant}};"
        );
        // Imported library items, one `use` each (only those that agree everywhere).
        for (file, item) in &k.seen {
            if file == name {
                continue;
            }
            if per_file
                .get(file)
                .and_then(|f| f.items.get(item))
                .is_some_and(Option::is_some)
            {
                let _ = writeln!(s, "    pub use super::{file}::{item};");
            }
        }
        if let Some(own) = per_file.get(name) {
            for text in own.items.values().flatten() {
                s.push_str(text);
            }
        }
        let sizes: BTreeSet<[u32; 3]> = k.variants.iter().map(|v| v.2).collect();
        if let [size] = sizes.iter().collect::<Vec<_>>()[..] {
            let _ = writeln!(
                s,
                "/// `@workgroup_size` of `main`.\npub const WORKGROUP_SIZE: [u32; 3] = {size:?};"
            );
        }
        let _ = writeln!(
            s,
            "pub static KERNEL: Kernel = Kernel {{\n    name: {name:?},\n    defs: &{:?},\n    variants: &[",
            k.defs
        );
        for (defs, path, size) in &k.variants {
            let _ = writeln!(
                s,
                "        Variant {{ defs: &{defs:?}, source: include_str!({:?}), workgroup_size: {size:?} }},",
                path.display().to_string()
            );
        }
        s.push_str("    ],\n    slots: &[\n");
        for (binding, (field, kind)) in &k.slots {
            let _ = writeln!(
                s,
                "        Slot {{ binding: {binding}, name: {field:?}, kind: {kind} }},"
            );
        }
        s.push_str("    ],\n};\n");
        s.push_str("/// Its buffers, each bound at the binding number of its WGSL name.\npub struct Bindings<'a> {\n");
        for (field, _) in k.slots.values() {
            let _ = writeln!(s, "    pub {}: &'a wgpu::Buffer,", ident(field));
        }
        s.push_str("}\nimpl super::Bindings for Bindings<'_> {\n    const KERNEL: &'static Kernel = &KERNEL;\n    fn entries(&self) -> Vec<(u32, &wgpu::Buffer)> {\n        vec![");
        for (binding, (field, _)) in &k.slots {
            let _ = write!(s, "({binding}, self.{}), ", ident(field));
        }
        s.push_str("]\n    }\n}\n}\n\n");
    }
    s.push_str("/// Every kernel of the crate.\npub static ALL: &[&Kernel] = &[\n");
    for k in kernels {
        let _ = writeln!(s, "    &{}::KERNEL,", k.name);
    }
    s.push_str("];\n");
    s
}
