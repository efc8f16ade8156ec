//! WGSL composition: every shader is assembled here from the files in `shaders/`, so that a
//! shared declaration lives in one file and a compile error names the file and line it is in.
//!
//! Directives, each alone on a line starting with `#` (WGSL itself never starts a line so):
//! - `#import NAME` — the file `shaders/NAME.wgsl` in place, once per shader (a second import
//!   of the same file, directly or through another, adds nothing);
//! - `#ifdef DEF` / `#ifndef DEF` / `#else` / `#endif` — keep lines by the definitions the
//!   caller passes (adapter features choose variants this way), nesting allowed.
//!
//! [`compose`] returns the source with a line map; [`Composed::check`] parses and validates it
//! with naga and reports errors as `shaders/FILE.wgsl:LINE:COL`, which the GPU driver's own
//! messages (about the concatenated source) cannot.

use std::collections::HashSet;

/// Every WGSL file of the crate, by name (the file stem under `shaders/`).
const FILES: &[(&str, &str)] = &[
    ("adam", include_str!("../../shaders/adam.wgsl")),
    ("common", include_str!("../../shaders/common.wgsl")),
    ("dog_blur_h", include_str!("../../shaders/dog_blur_h.wgsl")),
    (
        "dog_combine",
        include_str!("../../shaders/dog_combine.wgsl"),
    ),
    ("dog_common", include_str!("../../shaders/dog_common.wgsl")),
    ("dog_v", include_str!("../../shaders/dog_v.wgsl")),
    (
        "far_accumulate",
        include_str!("../../shaders/far_accumulate.wgsl"),
    ),
    ("far_adam", include_str!("../../shaders/far_adam.wgsl")),
    (
        "far_backdrop",
        include_str!("../../shaders/far_backdrop.wgsl"),
    ),
    ("far_common", include_str!("../../shaders/far_common.wgsl")),
    (
        "gather_counts",
        include_str!("../../shaders/gather_counts.wgsl"),
    ),
    (
        "map_intersections",
        include_str!("../../shaders/map_intersections.wgsl"),
    ),
    (
        "intersections_common",
        include_str!("../../shaders/intersections_common.wgsl"),
    ),
    (
        "tile_ranges",
        include_str!("../../shaders/tile_ranges.wgsl"),
    ),
    (
        "loss_blur_products",
        include_str!("../../shaders/loss_blur_products.wgsl"),
    ),
    (
        "loss_blur_h",
        include_str!("../../shaders/loss_blur_h.wgsl"),
    ),
    (
        "loss_blur_v",
        include_str!("../../shaders/loss_blur_v.wgsl"),
    ),
    (
        "loss_common",
        include_str!("../../shaders/loss_common.wgsl"),
    ),
    (
        "loss_inputs",
        include_str!("../../shaders/loss_inputs.wgsl"),
    ),
    (
        "loss_gradient",
        include_str!("../../shaders/loss_gradient.wgsl"),
    ),
    (
        "loss_ssim_terms",
        include_str!("../../shaders/loss_ssim_terms.wgsl"),
    ),
    (
        "project_backward",
        include_str!("../../shaders/project_backward.wgsl"),
    ),
    (
        "project_forward",
        include_str!("../../shaders/project_forward.wgsl"),
    ),
    ("pyramid", include_str!("../../shaders/pyramid.wgsl")),
    ("rasterize", include_str!("../../shaders/rasterize.wgsl")),
    (
        "rasterize_backward",
        include_str!("../../shaders/rasterize_backward.wgsl"),
    ),
    ("reduce", include_str!("../../shaders/reduce.wgsl")),
    ("scan_add", include_str!("../../shaders/scan_add.wgsl")),
    (
        "scan_blocks",
        include_str!("../../shaders/scan_blocks.wgsl"),
    ),
    (
        "scan_common",
        include_str!("../../shaders/scan_common.wgsl"),
    ),
    (
        "sort_common",
        include_str!("../../shaders/sort_common.wgsl"),
    ),
    ("sort_count", include_str!("../../shaders/sort_count.wgsl")),
    (
        "sort_scatter",
        include_str!("../../shaders/sort_scatter.wgsl"),
    ),
];

/// The source of `shaders/NAME.wgsl`, as compiled into the crate.
pub fn file(name: &str) -> Option<&'static str> {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, s)| *s)
}

/// What composition refuses: these are programming errors in the shaders, reported with the
/// file and line of the directive.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ComposeError {
    #[error("shaders/{file}.wgsl:{line}: no shader file named `{name}`")]
    UnknownFile {
        file: String,
        line: usize,
        name: String,
    },
    #[error("shaders/{file}.wgsl:{line}: {message}")]
    Directive {
        file: String,
        line: usize,
        message: String,
    },
    #[error("no shader file named `{0}`")]
    UnknownRoot(String),
}

/// A composed shader: the WGSL text and, for each of its lines, the file and line it came from.
#[derive(Debug, Clone)]
pub struct Composed {
    pub source: String,
    /// `origin[i]` = (file name, 1-based line) of the source's line `i + 1`.
    origin: Vec<(String, usize)>,
}

impl Composed {
    /// The file and 1-based line that the composed source's 1-based `line` came from.
    pub fn origin(&self, line: usize) -> Option<(&str, usize)> {
        line.checked_sub(1)
            .and_then(|i| self.origin.get(i))
            .map(|(f, l)| (f.as_str(), *l))
    }

    /// Parses and validates the source with naga (every capability allowed: the device checks
    /// its own features when it compiles), so that an error names `shaders/FILE.wgsl:LINE:COL`.
    pub fn check(&self) -> Result<(), String> {
        let module = naga::front::wgsl::parse_str(&self.source).map_err(|e| {
            // The first label that marks some text (a few errors carry an empty one first).
            let at = e
                .labels()
                .find(|(span, _)| span.to_range().is_some_and(|r| !r.is_empty()))
                .map(|(span, _)| self.place(span.location(&self.source)))
                .unwrap_or_default();
            format!("{at}: {}", e.message())
        })?;
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .map_err(|e| {
            let at = e
                .spans()
                .next()
                .map(|(span, _)| self.place(span.location(&self.source)))
                .unwrap_or_default();
            let mut message = e.as_inner().to_string();
            let mut source: Option<&dyn std::error::Error> =
                std::error::Error::source(e.as_inner());
            while let Some(s) = source {
                message = format!("{message}: {s}");
                source = s.source();
            }
            format!("{at}: {message}")
        })?;
        Ok(())
    }

    fn place(&self, loc: naga::SourceLocation) -> String {
        match self.origin(loc.line_number as usize) {
            Some((file, line)) => format!("shaders/{file}.wgsl:{line}:{}", loc.line_position),
            None => format!("composed line {}", loc.line_number),
        }
    }
}

/// Composes `shaders/ROOT.wgsl` with the definitions `defs`.
pub fn compose(root: &str, defs: &[&str]) -> Result<Composed, ComposeError> {
    compose_with(root, defs, &file)
}

/// [`compose`] over any set of files (tests use their own).
pub fn compose_with(
    root: &str,
    defs: &[&str],
    files: &dyn Fn(&str) -> Option<&'static str>,
) -> Result<Composed, ComposeError> {
    let text = files(root).ok_or_else(|| ComposeError::UnknownRoot(root.to_string()))?;
    let mut out = Composed {
        source: String::new(),
        origin: Vec::new(),
    };
    let mut imported = HashSet::from([root.to_string()]);
    let defs: HashSet<&str> = defs.iter().copied().collect();
    append(root, text, &defs, files, &mut imported, &mut out)?;
    Ok(out)
}

fn append(
    name: &str,
    text: &str,
    defs: &HashSet<&str>,
    files: &dyn Fn(&str) -> Option<&'static str>,
    imported: &mut HashSet<String>,
    out: &mut Composed,
) -> Result<(), ComposeError> {
    // One entry per open #ifdef: (this branch is kept, the enclosing ones are kept).
    let mut stack: Vec<(bool, bool)> = Vec::new();
    let directive = |line: usize, message: &str| ComposeError::Directive {
        file: name.to_string(),
        line,
        message: message.to_string(),
    };
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let active = stack.last().is_none_or(|&(keep, outer)| keep && outer);
        let trimmed = raw.trim_start();
        if let Some(rest) = trimmed.strip_prefix('#') {
            let mut words = rest.split_whitespace();
            let word = words.next().unwrap_or("");
            let arg = words.next();
            if words.next().is_some() {
                return Err(directive(line, &format!("`#{word}` takes one argument")));
            }
            match (word, arg) {
                ("ifdef" | "ifndef", Some(def)) => {
                    stack.push(((word == "ifdef") == defs.contains(def), active));
                }
                ("else", None) => {
                    let top = stack
                        .last_mut()
                        .ok_or_else(|| directive(line, "`#else` without `#ifdef`"))?;
                    top.0 = !top.0;
                }
                ("endif", None) => {
                    stack
                        .pop()
                        .ok_or_else(|| directive(line, "`#endif` without `#ifdef`"))?;
                }
                ("import", Some(module)) => {
                    if active && imported.insert(module.to_string()) {
                        let body = files(module).ok_or_else(|| ComposeError::UnknownFile {
                            file: name.to_string(),
                            line,
                            name: module.to_string(),
                        })?;
                        append(module, body, defs, files, imported, out)?;
                    }
                }
                _ => return Err(directive(line, &format!("unknown directive `{trimmed}`"))),
            }
            continue;
        }
        if active {
            out.source.push_str(raw);
            out.source.push('\n');
            out.origin.push((name.to_string(), line));
        }
    }
    if !stack.is_empty() {
        return Err(directive(text.lines().count(), "`#ifdef` without `#endif`"));
    }
    Ok(())
}

/// The size and member offsets of struct `name` in the composed `file`, by WGSL's layout rules
/// (for the tests that hold each Rust uniform to its WGSL struct: [`assert_wgsl_layout`]).
#[cfg(test)]
pub(crate) fn struct_layout(file: &str, name: &str) -> (u32, Vec<(String, u32)>) {
    let source = compose(file, &[]).unwrap().source;
    let module = naga::front::wgsl::parse_str(&source).unwrap();
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    let (handle, ty) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("{file}.wgsl has no struct {name}"));
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        panic!("{name} is not a struct");
    };
    assert_eq!(layouter[handle].size, *span);
    let members = members
        .iter()
        .map(|m| (m.name.clone().unwrap_or_default(), m.offset))
        .collect();
    (*span, members)
}

/// Asserts that Rust struct `$rust` has the size of WGSL struct `$wgsl` in shaders/`$file`.wgsl
/// and each listed field the offset of the WGSL member of the same name, and that the list
/// names every WGSL member but padding (`_…`).
#[cfg(test)]
macro_rules! assert_wgsl_layout {
    ($rust:ty, $file:expr, $wgsl:expr, [$($field:ident),* $(,)?]) => {{
        let (size, members) = $crate::gpu::shader::struct_layout($file, $wgsl);
        assert_eq!(size as usize, ::std::mem::size_of::<$rust>(), "size of {}", $wgsl);
        let listed: Vec<&str> = vec![$(stringify!($field)),*];
        let named: Vec<&str> = members
            .iter()
            .map(|(n, _)| n.as_str())
            .filter(|n| !n.starts_with('_'))
            .collect();
        assert_eq!(listed, named, "members of {}", $wgsl);
        $(
            let offset = members
                .iter()
                .find(|(n, _)| n == stringify!($field))
                .unwrap()
                .1;
            assert_eq!(
                offset as usize,
                ::std::mem::offset_of!($rust, $field),
                "{}.{}",
                $wgsl,
                stringify!($field)
            );
        )*
    }};
}
#[cfg(test)]
pub(crate) use assert_wgsl_layout;

#[cfg(test)]
mod tests {
    use super::*;

    fn test_files(name: &str) -> Option<&'static str> {
        match name {
            "root" => Some("#import lib\n#import lib\n#ifdef FAST\nconst A: u32 = 1u;\n#else\nconst A: u32 = 2u;\n#endif\nfn f() -> u32 { return A + B; }\n"),
            "lib" => Some("#import base\nconst B: u32 = 3u;\n"),
            "base" => Some("// base\n#ifndef FAST\nconst SLOW: bool = true;\n#endif\n"),
            "broken" => Some("#import base\nfn g() -> u32 {\n    return undefined_name;\n}\n"),
            "unclosed" => Some("#ifdef X\nconst A: u32 = 1u;\n"),
            "missing" => Some("const A: u32 = 1u;\n#import nowhere\n"),
            _ => None,
        }
    }

    #[test]
    fn imports_once_and_keeps_the_defined_branch() {
        let c = compose_with("root", &[], &test_files).unwrap();
        assert_eq!(
            c.source,
            "// base\nconst SLOW: bool = true;\nconst B: u32 = 3u;\nconst A: u32 = 2u;\nfn f() -> u32 { return A + B; }\n"
        );
        assert_eq!(c.origin(1), Some(("base", 1)));
        assert_eq!(c.origin(2), Some(("base", 3)));
        assert_eq!(c.origin(3), Some(("lib", 2)));
        assert_eq!(c.origin(4), Some(("root", 6)));
        assert_eq!(c.origin(5), Some(("root", 8)));
        c.check().unwrap();
        let fast = compose_with("root", &["FAST"], &test_files).unwrap();
        assert_eq!(
            fast.source,
            "// base\nconst B: u32 = 3u;\nconst A: u32 = 1u;\nfn f() -> u32 { return A + B; }\n"
        );
    }

    /// An error in a file that imports another is reported at its own file and line, not at
    /// the line of the concatenated source.
    #[test]
    fn errors_name_the_file_and_line() {
        let c = compose_with("broken", &[], &test_files).unwrap();
        let err = c.check().unwrap_err();
        assert!(err.starts_with("shaders/broken.wgsl:3:12: "), "{err}");
        assert_eq!(
            compose_with("unclosed", &[], &test_files).unwrap_err(),
            ComposeError::Directive {
                file: "unclosed".into(),
                line: 2,
                message: "`#ifdef` without `#endif`".into()
            }
        );
        let missing = compose_with("missing", &[], &test_files).unwrap_err();
        assert_eq!(
            missing.to_string(),
            "shaders/missing.wgsl:2: no shader file named `nowhere`"
        );
    }

    /// Every shader of the crate composes and validates under every set of definitions its
    /// callers use (no GPU needed: this is naga's own front end and validator).
    #[test]
    fn every_crate_shader_composes_and_validates() {
        let libraries = [
            "common",
            "dog_common",
            "far_common",
            "intersections_common",
            "loss_blur_v",
            "loss_common",
            "loss_inputs",
            "scan_common",
            "sort_common",
        ];
        let variants: &[&[&str]] = &[&[], &["FLOAT_ATOMICS"], &["FLOAT_ATOMICS", "SUBGROUPS"]];
        for (name, _) in FILES {
            if libraries.contains(name) {
                continue;
            }
            for defs in variants {
                let c = compose(name, defs).unwrap();
                c.check()
                    .unwrap_or_else(|e| panic!("{name} with {defs:?}: {e}"));
                let module = naga::front::wgsl::parse_str(&c.source).unwrap();
                let entries: Vec<&str> = module
                    .entry_points
                    .iter()
                    .map(|e| e.name.as_str())
                    .collect();
                assert_eq!(entries, ["main"], "{name}: one entry point, named main");
            }
        }
    }
}
