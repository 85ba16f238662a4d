//! The code's layout, as DESIGN.md states it: no import circle between the modules of any
//! crate, and no `Result<_, String>` in a library crate's public functions (typed errors,
//! thiserror). Read from the sources, so a change that breaks either fails here.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const CRATES: [&str; 7] = [
    "src",
    "lab/src",
    "world/src",
    "policies/src",
    "runtime/src",
    "record/src",
    "agents/src",
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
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

/// The code of a file without its tests and comments.
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    let text = text.split("#[cfg(test)]").next().unwrap();
    text.lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// A file's module path in its crate (`transport::ipc`; `lib`/`main` are the root).
fn module_of(src: &Path, path: &Path) -> String {
    let rel = path.strip_prefix(src).unwrap().with_extension("");
    let parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .filter(|c| c != "mod")
        .collect();
    parts.join("::")
}

/// The `crate::…` paths a piece of code names, braces of `use crate::{a::X, b}` expanded one
/// level (enough to find the module each names).
fn crate_paths(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(k) = rest.find("crate::") {
        let before = rest[..k].chars().last();
        rest = &rest[k + "crate::".len()..];
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
            continue; // `murmur_crate::` or the like
        }
        if let Some(group) = rest.strip_prefix('{') {
            let mut depth = 0;
            let mut item = String::new();
            for ch in group.chars() {
                match ch {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => {
                        out.push(split_path(&item));
                        item.clear();
                        continue;
                    }
                    _ => {}
                }
                item.push(ch);
            }
            out.push(split_path(&item));
        } else {
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .unwrap_or(rest.len());
            out.push(split_path(&rest[..end]));
        }
    }
    out
}

fn split_path(s: &str) -> Vec<String> {
    let s = s.split('{').next().unwrap();
    s.split("::")
        .map(|p| p.trim().to_string())
        .filter(|p| !p.is_empty())
        .collect()
}

/// module → the other modules of the crate it imports (parents and children not counted:
/// a module may re-export what its children define).
fn import_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mods: BTreeMap<String, String> = files
        .iter()
        .map(|f| (module_of(src, f), code(f)))
        .filter(|(m, _)| m != "lib" && m != "main")
        .collect();
    let mut g = BTreeMap::new();
    for (m, code) in &mods {
        let mut deps = BTreeSet::new();
        for path in crate_paths(code) {
            for k in (1..=path.len()).rev() {
                let cand = path[..k].join("::");
                if mods.contains_key(&cand) {
                    let related = cand == *m
                        || m.starts_with(&format!("{cand}::"))
                        || cand.starts_with(&format!("{m}::"));
                    if !related {
                        deps.insert(cand);
                    }
                    break;
                }
            }
        }
        g.insert(m.clone(), deps);
    }
    g
}

/// A cycle through `start`, if there is one.
fn cycle_from(g: &BTreeMap<String, BTreeSet<String>>, start: &str) -> Option<Vec<String>> {
    fn walk(
        g: &BTreeMap<String, BTreeSet<String>>,
        start: &str,
        at: &str,
        path: &mut Vec<String>,
        seen: &mut BTreeSet<String>,
    ) -> bool {
        for next in &g[at] {
            if next == start {
                return true;
            }
            if seen.insert(next.clone()) {
                path.push(next.clone());
                if walk(g, start, next, path, seen) {
                    return true;
                }
                path.pop();
            }
        }
        false
    }
    let mut path = vec![start.to_string()];
    let mut seen = BTreeSet::new();
    walk(g, start, start, &mut path, &mut seen).then_some(path)
}

#[test]
fn no_crate_has_an_import_circle() {
    let mut circles = Vec::new();
    let mut modules = 0;
    for krate in CRATES {
        let g = import_graph(&root().join(krate));
        modules += g.len();
        for m in g.keys() {
            if let Some(c) = cycle_from(&g, m) {
                circles.push(format!("{krate}: {} -> {m}", c.join(" -> ")));
            }
        }
    }
    assert!(modules > 40, "only {modules} modules found");
    assert!(
        circles.is_empty(),
        "import circles:\n{}",
        circles.join("\n")
    );
}

#[test]
fn the_circle_finder_finds_a_circle() {
    let g: BTreeMap<String, BTreeSet<String>> = [
        ("a", vec!["b"]),
        ("b", vec!["c"]),
        ("c", vec!["a"]),
        ("d", vec!["a"]),
    ]
    .into_iter()
    .map(|(m, d)| (m.to_string(), d.into_iter().map(String::from).collect()))
    .collect();
    assert_eq!(cycle_from(&g, "a").unwrap(), ["a", "b", "c"]);
    assert!(cycle_from(&g, "d").is_none());
    assert_eq!(
        crate_paths("use crate::{error::{Error, Setting}, spec::Mode};\nx = crate::a::b(1);"),
        [vec!["error"], vec!["spec", "Mode"], vec!["a", "b"]]
    );
}

#[test]
fn library_functions_return_typed_errors() {
    let mut files = Vec::new();
    for krate in CRATES {
        rust_files(&root().join(krate), &mut files);
    }
    // The root package's library, not its binary (src/main.rs, src/cli).
    let binary = |f: &PathBuf| f.starts_with(root().join("src/cli")) || f.ends_with("src/main.rs");
    let mut found = Vec::new();
    for f in files.iter().filter(|f| !binary(f)) {
        let code = code(f);
        // A public function's signature: from `pub fn` to its body's `{`.
        let mut rest = code.as_str();
        while let Some(k) = rest.find("pub fn ") {
            rest = &rest[k..];
            let end = rest.find('{').unwrap_or(rest.len());
            let sig: String = rest[..end].split_whitespace().collect::<Vec<_>>().join(" ");
            if sig.contains("Result<") && sig.contains(", String>") {
                found.push(format!("{}: {sig}", f.display()));
            }
            rest = &rest[end..];
        }
    }
    assert!(
        found.is_empty(),
        "string errors in a library's public API:\n{}",
        found.join("\n")
    );
}

/// The CLI stays thin (issue #14): what a program needs lives in the library crates, `src/`
/// holds clap, printing and progress bars only.
#[test]
fn the_command_line_stays_under_1500_lines() {
    let mut files = Vec::new();
    rust_files(&root().join("src"), &mut files);
    let lines: usize = files
        .iter()
        .map(|f| std::fs::read_to_string(f).unwrap().lines().count())
        .sum();
    assert!(lines < 1500, "src/ has {lines} lines");
}
