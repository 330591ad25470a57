//! The floors of docs/architecture.md, checked on the source: no import runs
//! up a floor, no circle of imports spans folders or files, nothing below
//! src/cli knows the command line, and no file in src grows past 700 lines.
//!
//! Imports are read from the source text: every path outside a comment or a
//! string (`crate::a::b`, `super::x`, `self::x`, a child module's `x::y`; in
//! `use` lines and inline), resolved to the file that defines it.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The floors, bottom up (docs/architecture.md). A module may import its own
/// floor and the floors below it.
const FLOORS: &[&[&str]] = &[
    &["control", "net", "plot"],
    &["can", "rt", "config"],
    &["closedloop"],
    &["sim", "daemon", "canopen"],
    &["demo", "bench"],
    &["cli"],
];

/// The limit on a source file's length (issue 15).
const MAX_FILE_LINES: usize = 700;

fn src_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// A file's module path below `crate`: src/a/b.rs and src/a/b/mod.rs → [a, b].
fn module_of(file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src_dir()).unwrap();
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().unwrap();
    let stem = last.trim_end_matches(".rs");
    if stem != "mod" && stem != "lib" && stem != "main" {
        parts.push(stem.to_string());
    }
    parts
}

/// Source text without comments and string literals (a doc comment may name
/// `crate::x` in a link; that is not an import).
fn code_only(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let b = text.as_bytes();
    let mut i = 0;
    let mut in_str = false;
    let mut block = 0usize;
    while i < b.len() {
        let c = b[i];
        let next = b.get(i + 1).copied();
        if block > 0 {
            if c == b'*' && next == Some(b'/') {
                block -= 1;
                i += 2;
            } else if c == b'/' && next == Some(b'*') {
                block += 1;
                i += 2;
            } else {
                if c == b'\n' {
                    out.push('\n');
                }
                i += 1;
            }
        } else if in_str {
            if c == b'\\' {
                i += 2;
            } else {
                if c == b'"' {
                    in_str = false;
                } else if c == b'\n' {
                    out.push('\n');
                }
                i += 1;
            }
        } else if c == b'/' && next == Some(b'/') {
            while i < b.len() && b[i] != b'\n' {
                i += 1;
            }
        } else if c == b'/' && next == Some(b'*') {
            block = 1;
            i += 2;
        } else if c == b'"' {
            in_str = true;
            i += 1;
        } else if c == b'\'' && i + 2 < b.len() && (b[i + 2] == b'\'' || b[i + 1] == b'\\') {
            // A char literal such as '"' or '\n' (lifetimes have no closing quote).
            let close = b[i + 1..].iter().position(|&x| x == b'\'').unwrap();
            i += close + 2;
        } else {
            out.push(c as char);
            i += 1;
        }
    }
    out
}

/// Every path `a::b::…` of two or more segments in the code, as its segments.
fn paths(code: &str) -> Vec<Vec<String>> {
    let ident = |c: char| c.is_alphanumeric() || c == '_';
    let mut out = Vec::new();
    let b = code.as_bytes();
    let mut i = 0;
    while i < b.len() {
        let c = b[i] as char;
        let starts = ident(c)
            && (i == 0 || !(ident(b[i - 1] as char) || b[i - 1] == b':' || b[i - 1] == b'$'));
        if !starts {
            i += 1;
            continue;
        }
        let mut segs = Vec::new();
        let mut j = i;
        loop {
            let s = j;
            while j < b.len() && ident(b[j] as char) {
                j += 1;
            }
            segs.push(code[s..j].to_string());
            if code[j..].starts_with("::") && code[j + 2..].starts_with(|c: char| ident(c)) {
                j += 2;
            } else {
                break;
            }
        }
        if segs.len() >= 2 {
            out.push(segs);
        }
        i = j.max(i + 1);
    }
    out
}

/// Absolute module path of `segs` used in the module `here`, if it names
/// something of this crate: `crate::…`, `super::…`, `self::…`, or a child
/// module of `here`.
fn resolve(
    here: &[String],
    segs: &[String],
    modules: &BTreeMap<Vec<String>, PathBuf>,
) -> Option<Vec<String>> {
    let mut base: Vec<String> = here.to_vec();
    let mut rest = segs;
    match rest[0].as_str() {
        "crate" => {
            base.clear();
            rest = &rest[1..];
        }
        "self" => rest = &rest[1..],
        "super" => {
            while rest.first().is_some_and(|s| s == "super") {
                base.pop()?;
                rest = &rest[1..];
            }
        }
        first => {
            let mut child = here.to_vec();
            child.push(first.to_string());
            if !modules.contains_key(&child) {
                return None;
            }
        }
    }
    base.extend(rest.iter().cloned());
    Some(base)
}

struct Tree {
    /// module path → file
    modules: BTreeMap<Vec<String>, PathBuf>,
    /// file → files it imports (resolved)
    imports: BTreeMap<PathBuf, BTreeSet<PathBuf>>,
}

fn tree() -> Tree {
    let mut files = Vec::new();
    rust_files(&src_dir(), &mut files);
    files.sort();
    let modules: BTreeMap<Vec<String>, PathBuf> =
        files.iter().map(|f| (module_of(f), f.clone())).collect();
    let mut imports = BTreeMap::new();
    for f in &files {
        let code = code_only(&std::fs::read_to_string(f).unwrap());
        let here = module_of(f);
        let mut to = BTreeSet::new();
        for segs in paths(&code)
            .iter()
            .filter_map(|p| resolve(&here, p, &modules))
        {
            // The longest prefix that is a module names the file.
            let target = (1..=segs.len())
                .rev()
                .find_map(|n| modules.get(&segs[..n]))
                .cloned();
            if let Some(t) = target
                && &t != f
            {
                to.insert(t);
            }
        }
        imports.insert(f.clone(), to);
    }
    Tree { modules, imports }
}

fn rel(p: &Path) -> String {
    p.strip_prefix(Path::new(env!("CARGO_MANIFEST_DIR")))
        .unwrap()
        .display()
        .to_string()
}

fn top_folder(tree: &Tree, f: &Path) -> Option<String> {
    let m = tree.modules.iter().find(|(_, p)| p.as_path() == f)?.0;
    m.first().cloned()
}

fn floor_of(folder: &str) -> Option<usize> {
    FLOORS.iter().position(|fl| fl.contains(&folder))
}

#[test]
fn every_top_level_module_has_a_floor() {
    let t = tree();
    let folders: BTreeSet<String> = t
        .modules
        .keys()
        .filter_map(|m| m.first().cloned())
        .collect();
    let missing: Vec<_> = folders.iter().filter(|f| floor_of(f).is_none()).collect();
    assert!(
        missing.is_empty(),
        "modules without a floor in tests/architecture.rs and docs/architecture.md: {missing:?}"
    );
}

#[test]
fn no_import_runs_up_a_floor() {
    let t = tree();
    let mut up = Vec::new();
    for (from, tos) in &t.imports {
        let Some(ff) = top_folder(&t, from) else {
            continue;
        };
        for to in tos {
            let Some(tf) = top_folder(&t, to) else {
                continue;
            };
            if let (Some(a), Some(b)) = (floor_of(&ff), floor_of(&tf))
                && b > a
            {
                up.push(format!(
                    "{} (floor {a}) imports {} (floor {b})",
                    rel(from),
                    rel(to)
                ));
            }
        }
    }
    assert!(
        up.is_empty(),
        "imports that run up a floor:\n  {}",
        up.join("\n  ")
    );
}

#[test]
fn nothing_below_cli_knows_the_command_line() {
    let t = tree();
    let bad: Vec<_> = t
        .imports
        .iter()
        .filter(|(f, _)| top_folder(&t, f).is_some_and(|m| m != "cli"))
        .flat_map(|(f, tos)| {
            tos.iter()
                .filter(|to| top_folder(&t, to).as_deref() == Some("cli"))
                .map(move |to| format!("{} imports {}", rel(f), rel(to)))
        })
        .collect();
    assert!(
        bad.is_empty(),
        "crate::cli imported below src/cli:\n  {}",
        bad.join("\n  ")
    );
}

#[test]
fn daemons_and_canopen_do_not_import_the_simulator() {
    let t = tree();
    let bad: Vec<_> = t
        .imports
        .iter()
        .filter(|(f, _)| top_folder(&t, f).is_some_and(|m| m == "daemon" || m == "canopen"))
        .flat_map(|(f, tos)| {
            tos.iter()
                .filter(|to| top_folder(&t, to).as_deref() == Some("sim"))
                .map(move |to| format!("{} imports {}", rel(f), rel(to)))
        })
        .collect();
    assert!(
        bad.is_empty(),
        "crate::sim imported by a runner:\n  {}",
        bad.join("\n  ")
    );
}

/// Strongly connected components of more than one node (Tarjan).
fn circles<N: Ord + Clone>(edges: &BTreeMap<N, BTreeSet<N>>) -> Vec<Vec<N>> {
    struct S<N> {
        index: BTreeMap<N, usize>,
        low: BTreeMap<N, usize>,
        stack: Vec<N>,
        on: BTreeSet<N>,
        out: Vec<Vec<N>>,
    }
    fn visit<N: Ord + Clone>(v: &N, e: &BTreeMap<N, BTreeSet<N>>, s: &mut S<N>) {
        let i = s.index.len();
        s.index.insert(v.clone(), i);
        s.low.insert(v.clone(), i);
        s.stack.push(v.clone());
        s.on.insert(v.clone());
        for w in e.get(v).into_iter().flatten() {
            if !s.index.contains_key(w) {
                visit(w, e, s);
                let lw = s.low[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(lw);
            } else if s.on.contains(w) {
                let iw = s.index[w];
                let lv = s.low.get_mut(v).unwrap();
                *lv = (*lv).min(iw);
            }
        }
        if s.low[v] == s.index[v] {
            let mut comp = Vec::new();
            loop {
                let w = s.stack.pop().unwrap();
                s.on.remove(&w);
                let done = &w == v;
                comp.push(w);
                if done {
                    break;
                }
            }
            if comp.len() > 1 {
                comp.sort();
                s.out.push(comp);
            }
        }
    }
    let mut s = S {
        index: BTreeMap::new(),
        low: BTreeMap::new(),
        stack: Vec::new(),
        on: BTreeSet::new(),
        out: Vec::new(),
    };
    for v in edges.keys() {
        if !s.index.contains_key(v) {
            visit(v, edges, &mut s);
        }
    }
    s.out
}

#[test]
fn no_import_circle_spans_folders() {
    let t = tree();
    let mut folders: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (from, tos) in &t.imports {
        let Some(ff) = top_folder(&t, from) else {
            continue;
        };
        let entry = folders.entry(ff.clone()).or_default();
        for to in tos {
            if let Some(tf) = top_folder(&t, to)
                && tf != ff
            {
                entry.insert(tf);
            }
        }
    }
    let c = circles(&folders);
    assert!(c.is_empty(), "import circles between folders: {c:?}");
}

/// Within a folder, files import each other without circles too. A file's
/// imports of its ancestor module files (a `mod.rs` holds the folder's shared
/// items and declares the file) do not count.
#[test]
fn no_import_circle_between_files() {
    let t = tree();
    let ancestors_of = |f: &Path| -> Vec<PathBuf> {
        let Some((m, _)) = t.modules.iter().find(|(_, p)| p.as_path() == f) else {
            return Vec::new();
        };
        (0..m.len())
            .filter_map(|n| t.modules.get(&m[..n]).cloned())
            .collect()
    };
    let mut edges: BTreeMap<PathBuf, BTreeSet<PathBuf>> = BTreeMap::new();
    for (from, tos) in &t.imports {
        let ancestors = ancestors_of(from);
        let keep: BTreeSet<PathBuf> = tos
            .iter()
            .filter(|to| !ancestors.contains(to))
            .cloned()
            .collect();
        edges.insert(from.clone(), keep);
    }
    let c: Vec<Vec<String>> = circles(&edges)
        .into_iter()
        .map(|comp| comp.iter().map(|p| rel(p)).collect())
        .collect();
    assert!(c.is_empty(), "import circles between files: {c:#?}");
}

#[test]
fn no_source_file_reaches_700_lines() {
    let mut files = Vec::new();
    rust_files(&src_dir(), &mut files);
    let mut long: Vec<(usize, String)> = files
        .iter()
        .map(|f| (std::fs::read_to_string(f).unwrap().lines().count(), rel(f)))
        .filter(|(n, _)| *n >= MAX_FILE_LINES)
        .collect();
    long.sort();
    assert!(
        long.is_empty(),
        "files of {MAX_FILE_LINES} lines or more: {long:?}"
    );
}

#[test]
fn the_import_reader_sees_what_it_should() {
    // The checks above are only as good as the parser; pin its behaviour.
    let code = code_only(
        "use crate::can::frame::Frame; // crate::cli\n/* crate::sim */ let s = \"crate::demo\";\n\
         let c = '\"'; x = crate::net::seed::mix(1);\nuse crate::{control};",
    );
    assert_eq!(
        paths(&code),
        vec![
            vec![
                "crate".to_string(),
                "can".into(),
                "frame".into(),
                "Frame".into()
            ],
            vec!["crate".into(), "net".into(), "seed".into(), "mix".into()],
        ],
        "parsed {code:?}"
    );
    let t = tree();
    let m = |s: &str| -> Vec<String> { s.split("::").map(String::from).collect() };
    let here = m("can::frame");
    assert_eq!(
        resolve(&here, &m("super::ids::CanId"), &t.modules),
        Some(m("can::ids::CanId"))
    );
    assert_eq!(resolve(&here, &m("std::io::Error"), &t.modules), None);
    assert_eq!(
        resolve(&m("cli"), &m("plant::run"), &t.modules),
        Some(m("cli::plant::run"))
    );
    // A grouped `crate::{…}` import is not read; the tree must not use one.
    let grouped: Vec<_> = t
        .imports
        .keys()
        .filter(|f| code_only(&std::fs::read_to_string(f).unwrap()).contains("crate::{"))
        .map(|f| rel(f))
        .collect();
    assert!(
        grouped.is_empty(),
        "write `crate::a::…` imports one path each: {grouped:?}"
    );
}

#[test]
fn docs_architecture_md_names_the_same_floors() {
    let doc = include_str!("../docs/architecture.md");
    let missing: Vec<String> = FLOORS
        .iter()
        .enumerate()
        .flat_map(|(f, mods)| mods.iter().map(move |m| format!("| {f} | `{m}` |")))
        .filter(|row| !doc.contains(row.as_str()))
        .collect();
    assert!(
        missing.is_empty(),
        "docs/architecture.md lacks the rows {missing:?}"
    );
}
