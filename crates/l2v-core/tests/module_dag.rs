//! l2v-core's modules form a DAG: no module uses, directly or through others, a module that
//! uses it (an import cycle, such as bounds → paged → evaluator → bounds once was, ties
//! their code together so that neither can be understood, tested or moved alone).
//!
//! Reads every source file under `src/`, takes the `crate::a::b` paths of its non-test code
//! (comments and `#[cfg(test)] mod` blocks left out), resolves each to the longest module
//! path that exists, and checks the graph for cycles twice: between files (`search::store`),
//! and between the crate's top-level modules (`search`), where a use inside one module does
//! not count.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Module path of a source file: `src/search/store.rs` → `search::store`, `src/eval/mod.rs`
/// → `eval`, `src/lib.rs` → "" (the root, which only declares and re-exports).
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts.join("::")
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The file's code without comments and without `#[cfg(test)]` modules (tests may use
/// anything; only the library's own dependencies must form a DAG).
fn library_code(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < lines.len() {
        let t = lines[i].trim_start();
        if t.starts_with("#[cfg(test)]") {
            // Skip attributes, then the item: a `mod` block by its braces, else one line.
            let mut j = i + 1;
            while j < lines.len() && lines[j].trim_start().starts_with("#[") {
                j += 1;
            }
            if j < lines.len() && lines[j].contains("mod ") && lines[j].trim_end().ends_with('{') {
                let mut depth = 0i32;
                while j < lines.len() {
                    depth += lines[j].matches('{').count() as i32 - lines[j].matches('}').count() as i32;
                    j += 1;
                    if depth <= 0 {
                        break;
                    }
                }
            } else {
                j += 1;
            }
            i = j;
            continue;
        }
        let code = match t.find("//") {
            Some(c) => &t[..c],
            None => t,
        };
        out.push_str(code);
        out.push('\n');
        i += 1;
    }
    out
}

/// Every `crate::x::y…` path in `code`, as its segments (a `use crate::{a, b::c}` group
/// gives `a` and `b::c`).
fn crate_paths(code: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        let before_ok = rest[..at].chars().last().is_none_or(|c| !(c.is_alphanumeric() || c == '_'));
        rest = &rest[at + "crate::".len()..];
        if !before_ok {
            continue;
        }
        if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            for item in group[..end].split(',') {
                let segs = segments(item.trim());
                if !segs.is_empty() {
                    out.push(segs);
                }
            }
        } else {
            out.push(segments(rest));
        }
    }
    out
}

fn segments(s: &str) -> Vec<String> {
    let mut segs = Vec::new();
    let mut rest = s;
    loop {
        let end = rest.find(|c: char| !(c.is_alphanumeric() || c == '_')).unwrap_or(rest.len());
        if end == 0 {
            break;
        }
        segs.push(rest[..end].to_string());
        match rest[end..].strip_prefix("::") {
            Some(r) if !r.starts_with('{') => rest = r,
            _ => break,
        }
    }
    segs
}

/// A cycle in `graph`, if any (depth first, colouring nodes).
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(n: &str, g: &BTreeMap<String, BTreeSet<String>>, colour: &mut BTreeMap<String, u8>, stack: &mut Vec<String>) -> Option<Vec<String>> {
        colour.insert(n.to_string(), 1);
        stack.push(n.to_string());
        for m in g.get(n).into_iter().flatten() {
            match colour.get(m.as_str()).copied().unwrap_or(0) {
                1 => {
                    let from = stack.iter().position(|s| s == m).unwrap();
                    let mut c = stack[from..].to_vec();
                    c.push(m.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(m, g, colour, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        colour.insert(n.to_string(), 2);
        None
    }
    let mut colour = BTreeMap::new();
    for n in graph.keys() {
        if colour.get(n).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(n, graph, &mut colour, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

fn uses() -> BTreeMap<String, BTreeSet<String>> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut all = Vec::new();
    files(&src, &mut all);
    let modules: BTreeSet<String> = all.iter().map(|f| module_of(&src, f)).collect();
    let mut graph = BTreeMap::new();
    for f in &all {
        let m = module_of(&src, f);
        if m.is_empty() {
            continue;
        }
        let code = library_code(&std::fs::read_to_string(f).unwrap());
        let mut to = BTreeSet::new();
        for segs in crate_paths(&code) {
            // The longest prefix that is a module (`crate::bounds::BoxBounds` → bounds).
            if let Some(target) = (1..=segs.len()).rev().map(|n| segs[..n].join("::")).find(|p| modules.contains(p)) {
                if target != m {
                    to.insert(target);
                }
            }
        }
        graph.insert(m, to);
    }
    graph
}

fn top(m: &str) -> String {
    m.split("::").next().unwrap().to_string()
}

#[test]
fn no_import_cycle_between_files() {
    let g = uses();
    assert!(g.len() > 10, "read the sources: {:?}", g.keys());
    if let Some(c) = find_cycle(&g) {
        panic!("import cycle in l2v-core: {}", c.join(" -> "));
    }
}

#[test]
fn no_import_cycle_between_top_level_modules() {
    let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (m, to) in uses() {
        let e = g.entry(top(&m)).or_default();
        e.extend(to.iter().map(|t| top(t)).filter(|t| *t != top(&m)));
    }
    if let Some(c) = find_cycle(&g) {
        panic!("import cycle between l2v-core's modules: {}", c.join(" -> "));
    }
}

#[test]
fn the_checker_sees_cycles_and_paths() {
    assert_eq!(crate_paths("use crate::{a::B, c};\nlet x = crate::d::e::f();"), vec![vec!["a", "B"], vec!["c"], vec!["d", "e", "f"]]);
    assert!(library_code("use crate::a; // crate::b\n#[cfg(test)]\nmod tests {\n use crate::c;\n}\nuse crate::d;").contains("crate::d"));
    assert!(!library_code("#[cfg(test)]\nmod tests {\n use crate::c;\n}\n").contains("crate::c"));
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    g.insert("b".to_string(), BTreeSet::from(["c".to_string()]));
    g.insert("c".to_string(), BTreeSet::new());
    assert!(find_cycle(&g).is_none());
    g.get_mut("c").unwrap().insert("a".to_string());
    assert_eq!(find_cycle(&g).unwrap(), vec!["a", "b", "c", "a"]);
}
