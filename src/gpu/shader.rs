//! WGSL composition: every shader is assembled from the files in `shaders/`, so that a shared
//! declaration lives in one file and a compile error names the file and line it is in.
//!
//! This file is compiled twice: into the crate and, through `#[path]`, into `build.rs`, which
//! composes and validates every kernel under every variant at build time and generates
//! [`crate::gpu::kernels`] from them. It may therefore use only `std` and `naga`.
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

use std::collections::{BTreeSet, HashSet};

/// The definition sets the runtime can choose (`GpuContext::defs`): float atomics where the
/// adapter has them, subgroup sums only on top of float atomics. A kernel is built for each
/// set restricted to the definitions its files test.
pub const DEF_SETS: &[&[&str]] = &[&[], &["FLOAT_ATOMICS"], &["FLOAT_ATOMICS", "SUBGROUPS"]];

/// The entry of [`DEF_SETS`] for an adapter's enabled features.
pub fn defs_for(float_atomics: bool, subgroups: bool) -> &'static [&'static str] {
    match (float_atomics, subgroups) {
        (true, true) => DEF_SETS[2],
        (true, false) => DEF_SETS[1],
        _ => DEF_SETS[0],
    }
}

/// What composition refuses: these are programming errors in the shaders, reported with the
/// file and line of the directive.
#[derive(Debug, PartialEq, Eq)]
pub enum ComposeError {
    UnknownFile {
        file: String,
        line: usize,
        name: String,
    },
    Directive {
        file: String,
        line: usize,
        message: String,
    },
    UnknownRoot(String),
}

impl std::fmt::Display for ComposeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::UnknownFile { file, line, name } => {
                write!(
                    f,
                    "shaders/{file}.wgsl:{line}: no shader file named `{name}`"
                )
            }
            Self::Directive {
                file,
                line,
                message,
            } => write!(f, "shaders/{file}.wgsl:{line}: {message}"),
            Self::UnknownRoot(name) => write!(f, "no shader file named `{name}`"),
        }
    }
}

impl std::error::Error for ComposeError {}

/// A composed shader: the WGSL text and, for each of its lines, the file and line it came from.
#[derive(Debug, Clone)]
pub struct Composed {
    pub source: String,
    /// `origin[i]` = (file name, 1-based line) of the source's line `i + 1`.
    origin: Vec<(String, usize)>,
    /// The definitions tested by `#ifdef`/`#ifndef` in the files composed (any branch).
    pub tested: BTreeSet<String>,
}

impl Composed {
    /// The file and 1-based line that the composed source's 1-based `line` came from.
    pub fn origin(&self, line: usize) -> Option<(&str, usize)> {
        line.checked_sub(1)
            .and_then(|i| self.origin.get(i))
            .map(|(f, l)| (f.as_str(), *l))
    }

    /// The file that a span of the composed source lies in.
    pub fn file_of(&self, span: naga::Span) -> Option<&str> {
        let loc = span.location(&self.source);
        self.origin(loc.line_number as usize).map(|(f, _)| f)
    }

    /// Parses and validates the source with naga (every capability allowed: the device checks
    /// its own features when it compiles), so that an error names `shaders/FILE.wgsl:LINE:COL`.
    pub fn check(&self) -> Result<(naga::Module, naga::valid::ModuleInfo), String> {
        let module = naga::front::wgsl::parse_str(&self.source).map_err(|e| {
            // The first label that marks some text (a few errors carry an empty one first).
            let at = e
                .labels()
                .find(|(span, _)| span.to_range().is_some_and(|r| !r.is_empty()))
                .map(|(span, _)| self.place(span.location(&self.source)))
                .unwrap_or_default();
            format!("{at}: {}", e.message())
        })?;
        let info = naga::valid::Validator::new(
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
        Ok((module, info))
    }

    fn place(&self, loc: naga::SourceLocation) -> String {
        match self.origin(loc.line_number as usize) {
            Some((file, line)) => format!("shaders/{file}.wgsl:{line}:{}", loc.line_position),
            None => format!("composed line {}", loc.line_number),
        }
    }
}

/// Composes `shaders/ROOT.wgsl` with the definitions `defs`, the files' text given by `files`
/// (their stem to their text: the build reads them from `shaders/`, tests give their own).
pub fn compose<'a>(
    root: &str,
    defs: &[&str],
    files: &dyn Fn(&str) -> Option<&'a str>,
) -> Result<Composed, ComposeError> {
    let text = files(root).ok_or_else(|| ComposeError::UnknownRoot(root.to_string()))?;
    let mut out = Composed {
        source: String::new(),
        origin: Vec::new(),
        tested: BTreeSet::new(),
    };
    let mut imported = HashSet::from([root.to_string()]);
    let defs: HashSet<&str> = defs.iter().copied().collect();
    append(root, text, &defs, files, &mut imported, &mut out)?;
    Ok(out)
}

fn append<'a>(
    name: &str,
    text: &str,
    defs: &HashSet<&str>,
    files: &dyn Fn(&str) -> Option<&'a str>,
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
                    out.tested.insert(def.to_string());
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
        let c = compose("root", &[], &test_files).unwrap();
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
        // What the build varies the kernel by: every definition its files test.
        assert!(c.tested.iter().eq(["FAST"]));
        let fast = compose("root", &["FAST"], &test_files).unwrap();
        assert_eq!(
            fast.source,
            "// base\nconst B: u32 = 3u;\nconst A: u32 = 1u;\nfn f() -> u32 { return A + B; }\n"
        );
    }

    /// An error in a file that imports another is reported at its own file and line, not at
    /// the line of the concatenated source.
    #[test]
    fn errors_name_the_file_and_line() {
        let c = compose("broken", &[], &test_files).unwrap();
        let err = c.check().unwrap_err();
        assert!(err.starts_with("shaders/broken.wgsl:3:12: "), "{err}");
        assert_eq!(
            compose("unclosed", &[], &test_files).unwrap_err(),
            ComposeError::Directive {
                file: "unclosed".into(),
                line: 2,
                message: "`#ifdef` without `#endif`".into()
            }
        );
        let missing = compose("missing", &[], &test_files).unwrap_err();
        assert_eq!(
            missing.to_string(),
            "shaders/missing.wgsl:2: no shader file named `nowhere`"
        );
    }
}
