//! The layering rule of ARCHITECTURE.md, kept by a test: a module of `src/` names only modules
//! of a lower layer (or its own). It reads the sources, so a forbidden `use` added anywhere in
//! `src/` fails here with the file, the line and the two layers.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The top-level modules of `src/` and their layers, lowest first. Modules of one layer do not
/// name each other (the protocols stay independent of the navigation, the configuration of
/// the kinematic simulator). A new top-level module must be placed here. The simulator sits
/// below the daemon, which flies it for one thing: the rehearsal before take-off.
const LAYERS: &[(&str, u32)] = &[
    ("addr", 0),
    ("math", 0),
    ("dwm", 1),
    ("mav", 1),
    ("nav", 1),
    ("planner", 2),
    ("mission", 3),
    ("config", 4),
    ("sim", 4),
    ("record", 5),
    ("daemon", 6),
    ("sitl", 7),
    ("tools", 8),
];

fn layer(module: &str) -> Option<u32> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|(_, l)| *l)
}

/// The top-level modules a source text names through `crate::` paths (grouped imports
/// included), with the line of each mention. Comment lines are skipped: a doc link is not a
/// dependency.
fn named_modules(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    for (k, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("//") {
            continue;
        }
        let mut rest = line;
        while let Some(at) = rest.find("crate::") {
            // `ganpd_crate::` or `$crate::` are not ours.
            let before = rest[..at].chars().next_back();
            rest = &rest[at + "crate::".len()..];
            if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$') {
                continue;
            }
            if let Some(group) = rest.strip_prefix('{') {
                // `crate::{a::b, c}`: the first identifier of each top-level item.
                let mut depth = 0usize;
                let mut item_start = true;
                let mut ident = String::new();
                for c in group.chars() {
                    match c {
                        '{' => depth += 1,
                        '}' if depth == 0 => break,
                        '}' => depth -= 1,
                        ',' if depth == 0 => item_start = true,
                        c if item_start && (c.is_alphanumeric() || c == '_') => ident.push(c),
                        _ => {
                            if !ident.is_empty() {
                                out.push((k + 1, std::mem::take(&mut ident)));
                            }
                            if !c.is_whitespace() {
                                item_start = false;
                            }
                        }
                    }
                }
                if !ident.is_empty() {
                    out.push((k + 1, ident));
                }
            } else {
                let ident: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_')
                    .collect();
                if !ident.is_empty() {
                    out.push((k + 1, ident));
                }
            }
        }
    }
    out
}

/// The violations of the rule in one file of `module`.
fn violations(module: &str, file: &str, text: &str) -> Vec<String> {
    let Some(own) = layer(module) else {
        return vec![format!(
            "{file}: top-level module `{module}` has no layer in tests/layering.rs LAYERS"
        )];
    };
    let mut out = Vec::new();
    for (line, named) in named_modules(text) {
        if named == module || named == "self" {
            continue;
        }
        match layer(&named) {
            Some(l) if l < own => {}
            Some(l) => out.push(format!(
                "{file}:{line}: `{module}` (layer {own}) names `crate::{named}` (layer {l}); \
                 a module may name only lower layers"
            )),
            None => out.push(format!(
                "{file}:{line}: names `crate::{named}`, which has no layer in LAYERS"
            )),
        }
    }
    out
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn no_module_of_src_names_a_higher_layer() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let mut modules = BTreeSet::new();
    let mut all = Vec::new();
    for f in &files {
        let rel = f.strip_prefix(&src).expect("under src");
        let first = rel.components().next().expect("a component");
        let module = first
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_string();
        // The crate root and the binary sit above every layer.
        if module == "lib" || module == "main" {
            continue;
        }
        modules.insert(module.clone());
        let text = std::fs::read_to_string(f).expect("readable source");
        all.extend(violations(&module, &rel.display().to_string(), &text));
    }
    assert!(all.is_empty(), "layering violations:\n{}", all.join("\n"));
    // Every layer of the table exists: a stale table would keep nothing.
    for (m, _) in LAYERS {
        assert!(modules.contains(*m), "LAYERS names `{m}`, not in src/");
    }
}

#[test]
fn the_checker_flags_upward_and_sideways_imports() {
    let text = "use crate::math::pdop;\nuse crate::daemon::core::Core;\n\
                // [`crate::sitl`] in a comment\nlet x = crate::{nav::fusion, record::Record};\n";
    let v = violations("mav", "src/mav/x.rs", text);
    assert_eq!(v.len(), 3, "{v:?}");
    assert!(
        v[0].starts_with("src/mav/x.rs:2:") && v[0].contains("crate::daemon"),
        "{v:?}"
    );
    // `nav` is mav's own layer: sideways is refused too; `record` is above it.
    assert!(
        v[1].starts_with("src/mav/x.rs:4:") && v[1].contains("crate::nav"),
        "{v:?}"
    );
    assert!(
        v[2].starts_with("src/mav/x.rs:4:") && v[2].contains("crate::record"),
        "{v:?}"
    );
    let v = violations(
        "mav",
        "src/mav/x.rs",
        "use crate::{nav::fusion, record::Record};",
    );
    assert_eq!(v.len(), 2, "{v:?}");
    assert!(violations("tools", "src/tools/x.rs", text).is_empty());
    assert_eq!(violations("gadgets", "src/gadgets.rs", "").len(), 1);
}
